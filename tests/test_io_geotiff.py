# SPDX-License-Identifier: GPL-3.0-or-later
"""GeoTIFF cubes: the real EnMAP tiles and label maps, and tifffile-written variants
(tiled, compressed, planar contig/separate, rotated, PixelIsPoint)."""

from __future__ import annotations

import numpy as np
import pytest
import tifffile

from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io.cube import open_cube
from spectral_brdf.core.io.geotiff import open_geotiff

ENMAP = "enmap-potsdam-geotiff"
TILES = ["96_0", "96_32", "128_0", "128_32"]


def test_enmap_tile_wavelengths_scale_nodata(shared_data):
    path = shared_data / ENMAP / "images/enmap_potsdam_tile_96_0.tif"
    cube = open_cube(path)
    assert cube.shape == (32, 32, 224) and cube.interleave == "bsq"
    assert cube.wavelengths_nm.size == 224
    assert cube.wavelengths_nm[0] == pytest.approx(418.24) and cube.wavelengths_nm[-1] == pytest.approx(2445.53)
    # EnMAP's VNIR (91 bands, to 993.08 nm) and SWIR (from 902.26 nm) detectors overlap
    steps = np.diff(cube.wavelengths_nm)
    assert np.flatnonzero(steps <= 0).tolist() == [90]
    assert cube.wavelengths_nm[90] == pytest.approx(993.083) and cube.wavelengths_nm[91] == pytest.approx(902.257)
    assert cube.fwhm_nm[0] == pytest.approx(6.99561)
    assert cube.scale == pytest.approx(10000.0)  # GDAL SCALE 0.0001
    assert cube.ignore_value == -32768.0
    assert cube.transform.to_gdal() == (365055.0, 30.0, 0.0, 5809965.0, 0.0, -30.0)
    assert cube.metadata["epsg"] == 32633
    # strips out of file order: not memory-mappable, read by segments
    assert cube.raw is None and cube.storage.startswith("strips")
    raw = tifffile.imread(path)  # (bands, rows, cols)
    expect = np.where(raw == -32768, np.nan, raw / np.float32(10000)).transpose(1, 2, 0)
    full = cube.read_all()
    assert np.allclose(full, expect, rtol=1e-6, equal_nan=True)
    # nodata is exactly the 6 bad bands (bbl = 0) of every pixel
    nan_bands = np.flatnonzero(np.isnan(full).all(axis=(0, 1)))
    assert np.array_equal(nan_bands, np.flatnonzero(cube.bad_bands)) and nan_bands.size == 6
    assert np.isnan(full).sum() == 6 * 32 * 32
    assert np.nanmax(full) == pytest.approx(raw.max() / 10000)
    # chunked reads, band subsets and pixels equal the full read
    chunks = np.concatenate([b for _, b in cube.iter_row_chunks(5, bands=[0, 100, 223])])
    assert np.array_equal(chunks, full[:, :, [0, 100, 223]], equal_nan=True)
    rows, cols = np.array([0, 31, 7, 7]), np.array([0, 31, 3, 30])
    assert np.array_equal(cube.read_pixels(rows, cols), full[rows, cols], equal_nan=True)


def test_enmap_tiles_labels_and_full_map_are_consistent(shared_data):
    full = open_cube(shared_data / ENMAP / "enmap_landcover_unstyled.tif")
    assert full.shape == (200, 330, 1)
    labels_map = full.read_all()[..., 0]
    assert np.array_equal(labels_map, tifffile.imread(shared_data / ENMAP / "enmap_landcover_unstyled.tif"))
    assert set(np.unique(labels_map)) == {0, 1, 2, 3, 4, 5, 6}
    origins = []
    for t in TILES:
        img = open_geotiff(shared_data / ENMAP / f"images/enmap_potsdam_tile_{t}.tif")
        lab = open_geotiff(shared_data / ENMAP / f"labels/enmap_potsdam_tile_{t}.tif")
        assert lab.shape == (32, 32, 1) and lab.wavelengths_nm is None
        assert lab.raw is not None  # one contiguous strip: memory-mapped
        assert lab.transform == img.transform
        col, row = full.transform.map_to_pixel(img.transform.x0, img.transform.y0)
        assert float(col).is_integer() and float(row).is_integer()
        c, r = int(col), int(row)
        # the label tile is the window of the full land-cover map at its georeferenced place
        assert np.array_equal(lab.read_all()[..., 0], labels_map[r:r + 32, c:c + 32])
        origins.append((r, c))
        assert np.array_equal(img.wavelengths_nm, open_geotiff(
            shared_data / ENMAP / "images/enmap_potsdam_tile_96_0.tif").wavelengths_nm)
    # the four tiles form a 64 x 64 block
    assert sorted(origins) == [(0, 96), (0, 128), (32, 96), (32, 128)]


def test_scattered_strips_chunked_equal_full(shared_data):
    cube = open_cube(shared_data / ENMAP / "enmap_landcover_unstyled.tif")
    full = cube.read_all()
    for n in (1, 5, 6, 13, 200):
        assert np.array_equal(np.concatenate([b for _, b in cube.iter_row_chunks(n)]), full)
    rng = np.random.default_rng(2)
    rows, cols = rng.integers(0, 200, 300), rng.integers(0, 330, 300)
    assert np.array_equal(cube.read_pixels(rows, cols), full[rows, cols])


def _gdal_xml(wl, units, per_band=True, scale=None):
    items = []
    if per_band:
        for i, w in enumerate(wl):
            items.append(f'<Item name="wavelength" sample="{i}">{w}</Item>')
            items.append(f'<Item name="wavelength_units" sample="{i}">{units}</Item>')
            items.append(f'<Item name="bbl" sample="{i}">{0 if i == 1 else 1}</Item>')
            if scale is not None:
                items.append(f'<Item name="SCALE" sample="{i}" role="scale">{scale}</Item>')
    else:
        items.append('<Item name="wavelength" domain="ENVI">{' + ", ".join(map(str, wl)) + "}</Item>")
        items.append(f'<Item name="wavelength_units" domain="ENVI">{units}</Item>')
    return "<GDALMetadata>" + "".join(items) + "</GDALMetadata>"


GEO = [(33550, "d", 3, (0.5, 0.5, 0.0), True), (33922, "d", 6, (0, 0, 0, 612000.0, 4501000.0, 0), True)]


@pytest.mark.parametrize("layout", ["contig-tiled-zlib", "separate-tiled-zlib", "contig-strips-zlib",
                                    "separate-strips-raw", "contig-strips-raw"])
def test_written_variants_equal_tifffile(tmp_path, layout):
    planar, seg, comp = layout.split("-")
    rng = np.random.default_rng(4)
    a = rng.integers(0, 4000, size=(37, 45, 5)).astype(np.uint16)  # (rows, cols, bands)
    a[0, 0, :] = 9999
    wl = [0.45, 0.5, 0.55, 0.6, 0.65]
    kw = dict(photometric="minisblack", planarconfig=planar,
              compression=None if comp == "raw" else "zlib",
              extratags=GEO + [(42112, "s", 0, _gdal_xml(wl, "Micrometers", scale=0.0001), True),
                               (42113, "s", 0, "9999", True)])
    if seg == "tiled":
        kw["tile"] = (16, 16)
    else:
        kw["rowsperstrip"] = 8
    data = a if planar == "contig" else a.transpose(2, 0, 1)
    path = tmp_path / "v.tif"
    tifffile.imwrite(path, data, **kw)
    cube = open_cube(path)
    assert cube.shape == (37, 45, 5)
    assert (cube.raw is not None) == (comp == "raw")  # uncompressed + contiguous: memmap
    assert np.allclose(cube.wavelengths_nm, [450, 500, 550, 600, 650])
    assert cube.bad_bands.tolist() == [False, True, False, False, False]
    assert cube.transform.to_gdal() == (612000.0, 0.5, 0.0, 4501000.0, 0.0, -0.5)
    expect = np.where(a == 9999, np.nan, a / np.float32(10000))
    full = cube.read_all()
    assert np.allclose(full, expect, rtol=1e-6, equal_nan=True)
    for n in (3, 16, 17):
        got = np.concatenate([b for _, b in cube.iter_row_chunks(n, bands=[4, 1])])
        assert np.array_equal(got, full[:, :, [4, 1]], equal_nan=True)
    rows, cols = rng.integers(0, 37, 50), rng.integers(0, 45, 50)
    assert np.array_equal(cube.read_pixels(rows, cols, bands=[2, 3]), full[rows, cols][:, [2, 3]],
                          equal_nan=True)
    cube.close()


def test_model_transformation_pixel_is_point_and_dataset_wavelengths(tmp_path):
    a = np.ones((4, 6, 3), np.float32)
    m = np.array([[0.8660254, -0.5, 0, 1000.0], [0.5, 0.8660254, 0, 2000.0], [0, 0, 0, 0], [0, 0, 0, 1]])
    path = tmp_path / "rot.tif"
    tifffile.imwrite(path, a, photometric="minisblack", planarconfig="contig", extratags=[
        (34264, "d", 16, tuple(m.ravel()), True),
        (42112, "s", 0, _gdal_xml([500, 600, 700], "nm", per_band=False), True)])
    cube = open_cube(path)
    assert cube.transform.to_gdal() == (1000.0, 0.8660254, -0.5, 2000.0, 0.5, 0.8660254)
    assert np.array_equal(cube.wavelengths_nm, [500, 600, 700])
    # PixelIsPoint: the tiepoint is the centre of pixel (0, 0) -> corner half a pixel up-left
    path2 = tmp_path / "point.tif"
    tifffile.imwrite(path2, a, photometric="minisblack", planarconfig="contig", extratags=GEO + [
        (34735, "H", 8, (1, 1, 0, 1, 1025, 0, 1, 2), True)])
    t = open_cube(path2).transform
    assert t.to_gdal() == (612000.0 - 0.25, 0.5, 0.0, 4501000.0 + 0.25, 0.0, -0.5)


def test_bad_geotiffs(tmp_path):
    bad = tmp_path / "garbage.tif"
    bad.write_bytes(b"this is not a tiff file at all")
    with pytest.raises(InputError, match="not a readable TIFF"):
        open_cube(bad)
    part = tmp_path / "partial.tif"
    xml = '<GDALMetadata><Item name="wavelength" sample="0">500</Item></GDALMetadata>'
    tifffile.imwrite(part, np.zeros((3, 3, 2), np.float32), photometric="minisblack",
                     planarconfig="contig", extratags=[(42112, "s", 0, xml, True)])
    with pytest.raises(InputError, match="'wavelength' for 1 of 2 bands"):
        open_cube(part)
