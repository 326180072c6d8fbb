# SPDX-License-Identifier: GPL-3.0-or-later
"""ENVI cubes: real files against Spectral Python, every interleave/dtype round trip, streaming."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import spectral.io.envi as spy_envi

from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io import envi, georef
from spectral_brdf.core.io.cube import open_cube

CORN = "corn-kernel-envi-bil/corn-kernel-hyperspectral"
GAMS = "gamsberg-envi-cube-and-speclib/cubus_gamsberg_subset"


def _spy_corn(shared_data: Path, tmp_path: Path):
    """Spectral Python needs 'byte order', which the corn header omits: give it a copy of the
    header with the key added (in tmp_path) and the original data file."""
    hdr = shared_data / f"{CORN}.hdr"
    fixed = tmp_path / "corn_with_byte_order.hdr"
    fixed.write_text(hdr.read_text() + "\nbyte order = 0\n")
    return spy_envi.open(str(fixed), str(shared_data / f"{CORN}.raw"))


def test_corn_bil_equals_spectral_python(shared_data, tmp_path):
    cube = open_cube(shared_data / f"{CORN}.hdr")
    assert cube.shape == (31, 43, 580)
    assert cube.interleave == "bil" and cube.dtype == np.dtype("<u2")
    assert cube.header.byte_order == 0  # absent from the header: little-endian default
    assert cube.wavelengths_nm.size == 580
    assert cube.wavelengths_nm[0] == pytest.approx(366.551) and cube.wavelengths_nm[-1] == pytest.approx(1048.421)
    spy = _spy_corn(shared_data, tmp_path)
    ref = np.asarray(spy.read_subregion((0, 31), (0, 43)))
    assert ref.dtype == np.uint16
    mine = cube.read_all()
    assert mine.dtype == np.float32
    assert np.array_equal(mine, ref.astype(np.float32))
    assert int(ref.max()) == int(mine.max()) == 2887  # value range noted in SOURCE.txt
    assert np.array_equal(cube.raw.transpose(0, 2, 1), ref)  # raw is the disk layout
    assert np.allclose(cube.wavelengths_nm, spy.bands.centers)


def test_gamsberg_bsq_equals_spectral_python(shared_data):
    cube = open_cube(shared_data / f"{GAMS}.hdr")
    assert cube.shape == (25, 10, 189) and cube.interleave == "bsq"
    assert cube.dtype == np.dtype("<f4")
    spy = spy_envi.open(str(shared_data / f"{GAMS}.hdr"), str(shared_data / GAMS))
    ref = np.asarray(spy.load())
    assert np.array_equal(cube.read_all(), ref)
    # 'wavelength units = Unknown' with values > 100: nanometres by the documented rule
    assert "nanometres" in cube.metadata["wavelength_rule"]
    assert cube.wavelengths_nm[0] == pytest.approx(426.82) and cube.wavelengths_nm[-1] == pytest.approx(2324.91)
    assert np.allclose(cube.wavelengths_nm, spy.bands.centers)
    assert np.allclose(cube.fwhm_nm, spy.bands.bandwidths)
    assert len(cube.band_names) == 189
    # opened from the data file (no suffix) as well
    assert np.array_equal(open_cube(shared_data / GAMS).read_rows(3, 5), ref[3:5])


@pytest.mark.parametrize("name", [CORN, GAMS])
def test_chunks_pixels_and_band_subsets_equal_full_read(shared_data, name):
    cube = open_cube(shared_data / f"{name}.hdr")
    full = cube.read_all()
    blocks = list(cube.iter_row_chunks(7))
    assert [r for r, _ in blocks] == list(range(0, cube.lines, 7))
    assert np.array_equal(np.concatenate([b for _, b in blocks]), full)
    bands = [0, 5, cube.bands - 1, 2]
    sub = np.concatenate([b for _, b in cube.iter_row_chunks(4, bands=bands)])
    assert np.array_equal(sub, full[:, :, bands])
    assert np.array_equal(cube.read_rows(2, 9, bands=slice(10, 40, 3)), full[2:9, :, 10:40:3])
    mask = np.zeros(cube.bands, bool)
    mask[[1, 7]] = True
    assert np.array_equal(cube.read_rows(0, 3, bands=mask), full[:3][:, :, mask])
    rng = np.random.default_rng(0)
    rows, cols = rng.integers(0, cube.lines, 40), rng.integers(0, cube.samples, 40)
    assert np.array_equal(cube.read_pixels(rows, cols), full[rows, cols])
    assert np.array_equal(cube.read_pixels(rows, cols, bands=bands), full[rows, cols][:, bands])
    assert cube.read_rows(4, 4).shape == (0, cube.samples, cube.bands)
    with pytest.raises(IndexError):
        cube.read_rows(0, cube.lines + 1)
    with pytest.raises(IndexError):
        cube.read_rows(0, 1, bands=[cube.bands])


DTYPES = [np.uint8, np.int16, np.int32, np.float32, np.float64, np.complex64, np.complex128,
          np.uint16, np.uint32, np.int64, np.uint64]


@pytest.mark.parametrize("interleave", ["bsq", "bil", "bip"])
@pytest.mark.parametrize("byte_order", [0, 1])
def test_write_read_every_interleave_and_dtype(tmp_path, interleave, byte_order):
    rng = np.random.default_rng(3)
    for dt in DTYPES:
        a = (rng.integers(0, 200, size=(9, 5, 4)) * (1 + 1j if np.dtype(dt).kind == "c" else 1)).astype(dt)
        hdr = envi.write_envi(tmp_path / f"c_{np.dtype(dt).name}.hdr", a, interleave=interleave,
                              byte_order=byte_order)
        h = envi.read_header(hdr)
        assert (h.interleave, h.byte_order, h.dtype.newbyteorder("=")) == (interleave, byte_order, np.dtype(dt))
        assert h.data_type == {v: k for k, v in envi.ENVI_DTYPES.items()}[dt]
        cube = open_cube(hdr)
        back = cube.read_all()
        assert back.dtype == (np.complex64 if np.dtype(dt).kind == "c" else np.float32)
        assert np.array_equal(back, a.astype(back.dtype)), np.dtype(dt).name
        disk = np.dtype(dt).newbyteorder(">" if byte_order else "<")
        layout = {"bsq": (2, 0, 1), "bil": (0, 2, 1), "bip": (0, 1, 2)}[interleave]
        assert cube.data_path.read_bytes() == a.transpose(layout).astype(disk).tobytes()
        # the peer reads what we wrote
        spy = spy_envi.open(str(hdr), str(cube.data_path))
        assert np.array_equal(np.asarray(spy.read_subregion((0, 9), (0, 5))), a)


def test_write_header_fields_round_trip(tmp_path):
    rng = np.random.default_rng(5)
    raw = rng.integers(0, 10000, size=(6, 7, 3)).astype(np.int16)
    raw[1, 2, :] = -9999
    t = georef.Affine(612000.0, 0.1, 0.0, 4501000.0, 0.0, -0.1)
    hdr = envi.write_envi(
        tmp_path / "r.bil", raw, interleave="bil", wavelengths_nm=[450.5, 550.25, 650.0],
        fwhm_nm=[10, 11, 12], bad_bands=[False, True, False], transform=t,
        map_info_kwargs=dict(projection="UTM", zone=30, datum="WGS-84"),
        reflectance_scale_factor=10000, data_ignore_value=-9999, description="test cube",
        band_names=["blue", "green", "red"])
    assert hdr == tmp_path / "r.hdr" and (tmp_path / "r.bil").is_file()
    cube = open_cube(tmp_path / "r.bil")
    assert np.array_equal(cube.wavelengths_nm, [450.5, 550.25, 650.0])
    assert np.array_equal(cube.fwhm_nm, [10, 11, 12])
    assert cube.bad_bands.tolist() == [False, True, False]
    assert cube.transform.to_gdal() == t.to_gdal()
    assert cube.scale == 10000.0 and cube.ignore_value == -9999.0
    assert cube.band_names == ["blue", "green", "red"] and cube.header.description == "test cube"
    phys = cube.read_all()
    assert np.isnan(phys[1, 2]).all() and np.isnan(phys).sum() == 3
    ok = raw != -9999
    assert np.allclose(phys[ok], raw[ok] / np.float32(10000), rtol=1e-6)
    spy = spy_envi.open(str(hdr), str(tmp_path / "r.bil"))
    assert spy.metadata["map info"][0] == "UTM" and float(spy.metadata["reflectance scale factor"]) == 10000


def test_physical_encoding_and_generator_streaming(tmp_path):
    rng = np.random.default_rng(7)
    refl = rng.uniform(0, 1, size=(50, 8, 6)).astype(np.float32)
    refl[3, 4, 2] = np.nan

    def chunks():  # a swath produced row block by row block, length unknown to the writer
        for r in range(0, 50, 6):
            yield r, refl[r:r + 6]

    for interleave in ("bsq", "bil", "bip"):
        hdr = envi.write_envi(tmp_path / f"s_{interleave}.hdr", chunks(), interleave=interleave,
                              dtype=np.uint16, physical=True, reflectance_scale_factor=10000,
                              data_ignore_value=65535)
        cube = open_cube(hdr)
        assert cube.shape == (50, 8, 6)
        back = cube.read_all()
        assert np.isnan(back[3, 4, 2]) and np.isnan(back).sum() == 1
        good = np.isfinite(refl)
        assert np.max(np.abs(back[good] - refl[good])) <= 0.5e-4 + 1e-7
        assert int(cube.raw.max()) == 65535
    # BSQ with the line count known streams straight into place
    hdr = envi.write_envi(tmp_path / "known.hdr", chunks(), interleave="bsq", lines=50, dtype=np.float32)
    assert np.array_equal(open_cube(hdr).read_all(), refl, equal_nan=True)
    with pytest.raises(ValueError):
        envi.write_envi(tmp_path / "bad.hdr", chunks(), interleave="bsq", lines=40)


def test_writer_is_atomic(tmp_path):
    def failing():
        yield np.zeros((4, 3, 2), np.float32)
        raise RuntimeError("swath generator failed")

    for interleave in ("bsq", "bip"):
        with pytest.raises(RuntimeError):
            envi.write_envi(tmp_path / "x.hdr", failing(), interleave=interleave)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError):  # NaN cannot go to an integer type without an ignore value
        envi.write_envi(tmp_path / "y.hdr", np.full((2, 2, 2), np.nan), dtype=np.int16)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="output folder does not exist"):
        envi.write_envi(tmp_path / "no" / "z.hdr", np.zeros((2, 2, 2), np.float32))


def test_header_offset_micrometres_gain_and_data_file_search(tmp_path):
    a = np.arange(2 * 3 * 4, dtype=">f4").reshape(2, 4, 3)  # bil (lines, bands, samples)
    (tmp_path / "h.dat").write_bytes(b"\x00" * 128 + a.tobytes())
    (tmp_path / "h.hdr").write_text(
        "ENVI\nsamples = 3\nlines = 2\nbands = 4\nheader offset = 128\ndata type = 4\n"
        "interleave = BIL\nbyte order = 1\nwavelength = {0.45, 0.55, 0.65, 0.75}\n"
        "data gain values = {2, 2, 2, 2}\ndata offset values = {1, 1, 1, 1}\n")
    cube = open_cube(tmp_path / "h.hdr")
    assert cube.data_path.name == "h.dat"
    assert np.allclose(cube.wavelengths_nm, [450, 550, 650, 750])
    assert "micrometres" in cube.metadata["wavelength_rule"]
    assert np.array_equal(cube.read_all(), a.transpose(0, 2, 1).astype(np.float32) * 2 + 1)


def test_library_is_not_a_cube(shared_data):
    with pytest.raises(InputError, match="spectral library"):
        open_cube(shared_data / "berlin-urban-speclib/library_berlin.hdr")


@pytest.mark.parametrize("interleave", ["bsq", "bil", "bip"])
@pytest.mark.parametrize("factor_key", ["radiance scale factor", "reflectance scale factor",
                                        None])
def test_gain_offset_and_scale_factor_in_every_read_path(tmp_path, interleave, factor_key):
    """value = (raw * gain + offset) / scale factor per band, the same in read_rows,
    iter_row_chunks (positioned reads, piece by piece) and read_pixels (memory map)."""
    rng = np.random.default_rng(3)
    raw = rng.integers(0, 30000, size=(7, 5, 4)).astype(np.int16)  # (lines, samples, bands)
    gain = np.array([0.5, 0.01, 2.0, 1e-3])
    off = np.array([-1.0, 0.25, 3.0, 0.0])
    fields = {"data gain values": gain.tolist(), "data offset values": off.tolist()}
    div = 1.0
    if factor_key is not None:
        fields[factor_key] = 100.0
        div = 100.0
    hdr = envi.write_envi(tmp_path / f"g-{interleave}.hdr", raw, interleave=interleave,
                          wavelengths_nm=[450, 550, 650, 750], extra_fields=fields)
    expected = ((raw.astype(np.float64) * gain + off) / div).astype(np.float32)
    cube = open_cube(hdr)
    assert np.allclose(cube.read_rows(0, 7), expected, rtol=1e-6, atol=1e-6)
    chunks = np.concatenate([b for _, b in cube.iter_row_chunks(3, bands=[3, 1])])
    assert np.allclose(chunks, expected[..., [3, 1]], rtol=1e-6, atol=1e-6)
    rr, cc = np.array([0, 6, 3]), np.array([4, 0, 2])
    assert np.allclose(cube.read_pixels(rr, cc, bands=[0, 2]), expected[rr, cc][:, [0, 2]],
                       rtol=1e-6, atol=1e-6)
    if factor_key == "radiance scale factor":
        assert cube.metadata["radiance_scale_factor"] == 100.0


def test_both_scale_factors_refused(tmp_path):
    hdr = envi.write_envi(tmp_path / "two.hdr", np.zeros((2, 2, 2), np.int16),
                          extra_fields={"radiance scale factor": 100.0,
                                        "reflectance scale factor": 10000.0})
    with pytest.raises(InputError, match="both 'reflectance scale factor' and 'radiance"):
        open_cube(hdr)
    bad = envi.write_envi(tmp_path / "neg.hdr", np.zeros((2, 2, 2), np.int16),
                          extra_fields={"radiance scale factor": -1.0})
    with pytest.raises(InputError, match="'radiance scale factor' must be > 0"):
        open_cube(bad)
