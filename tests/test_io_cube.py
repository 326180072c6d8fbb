# SPDX-License-Identifier: GPL-3.0-or-later
"""The SpectralCube contract shared by every reader, open_cube dispatch."""

from __future__ import annotations

import numpy as np
import pytest

from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io import envi
from spectral_brdf.core.io.cube import ArrayCube, open_cube
from spectral_brdf.core.io.envi import EnviCube
from spectral_brdf.core.io.geotiff import GeoTiffCube


def test_open_cube_dispatch(shared_data, tmp_path):
    assert isinstance(open_cube(shared_data / "corn-kernel-envi-bil/corn-kernel-hyperspectral.raw"), EnviCube)
    assert isinstance(open_cube(shared_data / "enmap-potsdam-geotiff/labels/enmap_potsdam_tile_96_0.tif"),
                      GeoTiffCube)
    with pytest.raises(InputError, match="does not exist"):
        open_cube(tmp_path / "missing.tif")
    (tmp_path / "lonely.img").write_bytes(b"\0" * 8)
    with pytest.raises(InputError, match=r"no ENVI header \(.hdr\)"):
        open_cube(tmp_path / "lonely.img")


def test_physical_units_contract(tmp_path):
    raw = np.array([[[1000, 2000], [-1, 5000]]], dtype=np.int16)  # (1, 2, 2)
    hdr = envi.write_envi(tmp_path / "p.hdr", raw, interleave="bip", reflectance_scale_factor=10000,
                          data_ignore_value=-1)
    cube = open_cube(hdr)
    out = cube.read_rows(0, 1)
    assert out.dtype == np.float32 and out.shape == (1, 2, 2)
    assert out[0, 0].tolist() == pytest.approx([0.1, 0.2])
    assert np.isnan(out[0, 1, 0]) and out[0, 1, 1] == pytest.approx(0.5)
    px = cube.read_pixels([0], [1], bands=[1])
    assert px.shape == (1, 1) and px[0, 0] == pytest.approx(0.5)
    assert cube.band_indices(-1).tolist() == [1]


def test_array_cube_matches_envi_cube(tmp_path):
    rng = np.random.default_rng(9)
    a = rng.uniform(0, 1, (12, 7, 5)).astype(np.float32)
    mem = ArrayCube(a, wavelengths_nm=[400, 500, 600, 700, 800])
    disk = open_cube(envi.write_envi(tmp_path / "a.hdr", a, interleave="bil", wavelengths_nm=mem.wavelengths_nm))
    for cube in (mem, disk):
        assert cube.shape == (12, 7, 5)
        assert np.array_equal(np.concatenate([b for _, b in cube.iter_row_chunks(5, bands=[3, 1])]), a[:, :, [3, 1]])
        assert np.array_equal(cube.read_pixels([0, 11], [6, 0]), a[[0, 11], [6, 0]])
        rows = [r for r, _ in cube.iter_row_chunks(4, row0=2, row1=10)]
        assert rows == [2, 6]
    with pytest.raises(ValueError):
        ArrayCube(a, wavelengths_nm=[1, 2])


def test_close_and_context_manager(shared_data):
    with open_cube(shared_data / "gamsberg-envi-cube-and-speclib/cubus_gamsberg_subset.hdr") as cube:
        first = cube.read_rows(0, 1)
    assert cube.raw is None and first.shape == (1, 10, 189)
    with open_cube(shared_data / "enmap-potsdam-geotiff/enmap_landcover_unstyled.tif") as tif:
        tif.read_rows(0, 2)
    with pytest.raises(ValueError):
        tif.read_rows(0, 2)
