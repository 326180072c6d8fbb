# SPDX-License-Identifier: GPL-3.0-or-later
"""core/preview.py: true colour against colour-science, white balance, false colour, streaming."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from spectral_brdf.core import preview as pv
from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io.cube import ArrayCube, open_cube
from spectral_brdf.core.io.spectra import read_envi_library

BERLIN = "berlin-urban-speclib/library_berlin.sli"
ENMAP_TILE = "enmap-potsdam-geotiff/images/enmap_potsdam_tile_96_0.tif"
DEMO_WL_NM = np.linspace(440.0, 900.0, 200)  # the synthetic survey's sensor (no band below 440)


def _colour():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    return colour


def _peer_rgb(wl_nm, reflectance):
    """colour-science's own path: linear interpolation, constant extrapolation, integration over
    380-780 nm, BT.709, divided by the same computation for the perfect white."""
    colour = _colour()
    shape = colour.SpectralShape(380, 780, 1)
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(shape)
    d65 = colour.SDS_ILLUMINANTS["D65"].copy().align(shape)

    def rgb(values):
        with warnings.catch_warnings():  # "not uniform, using minimum interval": as intended
            warnings.simplefilter("ignore")
            sd = colour.SpectralDistribution(dict(zip(wl_nm, values)))
            sd.interpolator = colour.LinearInterpolator
            sd.extrapolator_kwargs = {"method": "Constant", "left": None, "right": None}
            sd = sd.copy().align(shape)
        xyz = colour.sd_to_XYZ(sd, cmfs, d65, method="Integration") / 100.0
        return np.asarray(colour.RGB_COLOURSPACES["ITU-R BT.709"].matrix_XYZ_to_RGB) @ xyz

    return rgb(reflectance) / rgb(np.ones_like(reflectance))


@pytest.mark.parametrize("r", [0.0, 0.05, 0.37, 1.0])
def test_flat_spectrum_is_a_grey_of_its_reflectance(r, shared_data):
    enmap = open_cube(shared_data / ENMAP_TILE)  # real band centres, overlapping detectors, bad bands
    for wl, bad in ((DEMO_WL_NM, None), (enmap.wavelengths_nm, enmap.bad_bands)):
        w = pv.true_colour_weights(wl, bad)
        rgb = pv.spectra_to_rgb(np.full((3, wl.size), r), w)
        assert np.abs(rgb - r).max() < 1e-12  # well inside the required 1e-3
    assert "380-440 nm held at the 440 nm band" in pv.true_colour_weights(DEMO_WL_NM).note


def test_white_balance_is_the_documented_small_correction():
    colour = _colour()
    wl = np.arange(380.0, 781.0)
    peer_white = _peer_rgb(wl, np.ones_like(wl))  # 1 by construction; now the raw white:
    shape = colour.SpectralShape(380, 780, 1)
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(shape)
    d65 = colour.SDS_ILLUMINANTS["D65"].copy().align(shape)
    xyz_white = colour.sd_to_XYZ(colour.sd_ones(shape), cmfs, d65, method="Integration") / 100.0
    raw = np.asarray(colour.RGB_COLOURSPACES["ITU-R BT.709"].matrix_XYZ_to_RGB) @ xyz_white
    assert np.allclose(peer_white, 1.0)
    assert np.allclose(raw, [1.00012, 1.00001, 0.99953], atol=2e-5)  # the module docstring's numbers
    assert np.abs(raw - 1).max() < 1e-3


def test_true_colour_equals_colour_science_for_real_spectra(shared_data):
    lib = read_envi_library(shared_data / BERLIN)
    w = pv.true_colour_weights(lib.wavelengths_nm)
    assert "380-460 nm held at the 460 nm band" in w.note
    ours = pv.spectra_to_rgb(lib.reflectance, w)
    for name in ("red clay tile 1", "deciduous tree 1", "asphalt 4", "zinc"):
        i = lib.names.index(name)
        peer = _peer_rgb(lib.wavelengths_nm, lib.reflectance[i])
        assert np.allclose(ours[i], peer, rtol=1e-6, atol=1e-9), name
    clay = ours[lib.names.index("red clay tile 1")]
    assert clay[0] > 2.0 * clay[1] > 0 and clay[1] > clay[2] > 0  # red-dominant
    tree = ours[lib.names.index("deciduous tree 1")]
    assert tree[1] > tree[0] and tree[1] > tree[2]  # a leaf is green


def test_false_colour_picks_nir_red_green(shared_data):
    enmap = open_cube(shared_data / ENMAP_TILE)
    w = pv.false_colour_weights(enmap.wavelengths_nm, enmap.bad_bands)
    chosen = enmap.wavelengths_nm[w.bands[np.argmax(w.matrix, axis=0)]]
    for got, target in zip(chosen, pv.FALSE_COLOUR_NM):
        assert abs(got - target) == pytest.approx(np.min(np.abs(enmap.wavelengths_nm - target)))
    lib = read_envi_library(shared_data / BERLIN)
    tree = lib.reflectance[lib.names.index("deciduous tree 1")]
    rgb = pv.spectra_to_rgb(np.interp(enmap.wavelengths_nm, lib.wavelengths_nm, tree), w)
    assert rgb[0] > 3 * rgb[1]  # vegetation is bright red in a colour-infrared composite
    assert rgb.tolist() == pytest.approx(np.interp(chosen, lib.wavelengths_nm, tree).tolist())


def _expected_preview(cube, mode, max_px):
    """Whole-cube reference: every pixel's colour, then the block means by explicit slicing."""
    w = pv.colour_weights(mode, cube.wavelengths_nm, cube.bad_bands)
    rgb = pv.spectra_to_rgb(cube.read_all(), w)
    f, h, wd = pv.preview_shape(cube.lines, cube.samples, max_px)
    out = np.zeros((h, wd, 4))
    for i in range(h):
        for j in range(wd):
            block = rgb[i * f:(i + 1) * f, j * f:(j + 1) * f].reshape(-1, 3)
            ok = np.isfinite(block).all(axis=1)
            if ok.any():
                out[i, j, :3] = block[ok].mean(axis=0)
                out[i, j, 3] = 1
    return out


class _RecordingCube(ArrayCube):
    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.calls = []

    def iter_row_chunks(self, rows_per_chunk, bands=None, **kw):
        for row0, block in super().iter_row_chunks(rows_per_chunk, bands=bands, **kw):
            self.calls.append((row0, block.shape))
            yield row0, block


@pytest.mark.parametrize("mode", ["true", "false"])
def test_chunked_equals_whole_with_nodata(shared_data, mode):
    real = open_cube(shared_data / ENMAP_TILE).read_all()  # (32, 32, 224), 6 NaN bad bands
    wl = open_cube(shared_data / ENMAP_TILE).wavelengths_nm
    bad = open_cube(shared_data / ENMAP_TILE).bad_bands
    data = np.concatenate([real, real[:, :11]], axis=1)[:, :, :]  # 32 x 43: a ragged last block
    data[3:5, 7:20] = np.nan  # no-data pixels
    data[24:30, 36:42] = np.nan  # one whole 6 x 6 block without data (with f = 6, below)
    cube = _RecordingCube(data, wavelengths_nm=wl, bad_bands=bad)
    expect = _expected_preview(cube, mode, 8)
    results = []
    for rows in (None, 1, 5, 7, 32, 1000):
        cube.calls.clear()
        p = pv.swath_preview(cube, mode, max_size_px=8, rows_per_chunk=rows)
        assert p.factor == 6 and p.rgba.shape == (6, 8, 4) and p.covered_shape == (36, 48)
        assert all(r0 % 6 == 0 for r0, _ in cube.calls)
        assert all(shape[2] == p.weights.bands.size < 224 for _, shape in cube.calls)
        results.append(p.rgba)
    assert len({r.tobytes() for r in results}) == 1  # every chunking gives the same bits
    assert np.allclose(results[0], expect, rtol=1e-5, atol=1e-7)
    assert results[0][4, 6, 3] == 0 and results[0][0, 0, 3] == 1


def test_real_cube_preview_streams_by_rows(shared_data):
    cube = open_cube(shared_data / "corn-kernel-envi-bil/corn-kernel-hyperspectral.hdr")
    whole = pv.swath_preview(cube, "true", max_size_px=1024)
    assert whole.factor == 1 and whole.rgba.shape == (31, 43, 4)
    chunked = pv.swath_preview(cube, "true", max_size_px=1024, rows_per_chunk=4)
    assert np.array_equal(whole.rgba, chunked.rgba)
    assert np.allclose(whole.rgba, _expected_preview(cube, "true", 1024), rtol=1e-5)


def test_preview_shape():
    assert pv.preview_shape(200, 640) == (1, 200, 640)
    assert pv.preview_shape(5000, 640) == (5, 1000, 128)
    assert pv.preview_shape(1025, 10) == (2, 513, 5)
    with pytest.raises(ValueError):
        pv.preview_shape(10, 10, 0)


def test_no_wavelengths_is_an_input_error():
    cube = ArrayCube(np.zeros((4, 4, 3), np.float32), path="/data/photo.tif")
    with pytest.raises(InputError, match=r"^/data/photo.tif: has no band wavelengths"):
        pv.swath_preview(cube)
    with pytest.raises(InputError, match="no usable band"):
        pv.true_colour_weights([500.0, 600.0], [True, True], source="x.hdr")


def test_encode_srgb8_known_values():
    lin = np.array([[0.0, 0.5, 1.0, 1.0], [0.0031308, 2.0, -1.0, 0.5]])
    out = pv.encode_srgb8(lin)
    # sRGB: 12.92 x below 0.0031308, else 1.055 x^(1/2.4) - 0.055; 0.5 -> 0.7354 -> 188
    assert out.tolist() == [[0, 188, 255, 255], [10, 255, 0, 128]]
    assert out.dtype == np.uint8
