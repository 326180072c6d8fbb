# SPDX-License-Identifier: GPL-3.0-or-later
"""Affine transforms and the ENVI map info convention (1-based reference pixel corner)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spectral_brdf.core.io import georef
from spectral_brdf.core.io.georef import Affine


def test_north_up_map_info_reference_pixel_one_based():
    # reference pixel (1, 1) -> its upper-left corner is the raster corner
    t = georef.from_envi_map_info("{UTM, 1, 1, 365055.0, 5809965.0, 30.0, 30.0, 33, North, WGS-84}")
    assert t.to_gdal() == (365055.0, 30.0, 0.0, 5809965.0, 0.0, -30.0)
    assert t.is_north_up
    # reference pixel (11, 21): the corner of 0-based pixel (col 10, row 20) is at (E, N)
    t2 = georef.from_envi_map_info(["UTM", "11", "21", "1000.0", "2000.0", "2.0", "3.0", "33", "North"])
    assert t2.to_gdal() == (1000.0 - 10 * 2.0, 2.0, 0.0, 2000.0 + 20 * 3.0, 0.0, -3.0)
    x, y = t2.pixel_to_map(10.0, 20.0)
    assert (float(x), float(y)) == (1000.0, 2000.0)
    # a fractional reference pixel (1.5, 1.5) ties the *centre* of the first pixel
    t3 = georef.from_envi_map_info("{Arbitrary, 1.5, 1.5, 100.5, 199.5, 1, 1, 0, North}")
    assert t3.to_gdal() == (100.0, 1.0, 0.0, 200.0, 0.0, -1.0)


def test_pixel_centres_and_inverse():
    t = Affine(500000.0, 0.5, 0.0, 4500000.0, 0.0, -0.5)
    x, y = t.pixel_centres(0, 0)
    assert (float(x), float(y)) == (500000.25, 4499999.75)
    xs, ys = t.centre_grid(3, 4)
    assert xs.shape == (3, 4) and ys.shape == (3, 4)
    assert np.allclose(xs[0], 500000.25 + 0.5 * np.arange(4))
    assert np.allclose(ys[:, 0], 4499999.75 - 0.5 * np.arange(3))
    col, row = t.map_to_pixel(xs, ys)
    assert np.allclose(col, np.arange(4)[None, :] + 0.5) and np.allclose(row, np.arange(3)[:, None] + 0.5)


def test_rotation_matches_gdal_envi_driver_convention():
    # GDAL (frmts/raw/envidataset.cpp) reads rotation=r with square pixels p as
    # gt = (x0, cos r p, sin r p, y0, sin r p, -cos r p).
    r_deg, p = 30.0, 2.0
    t = georef.from_envi_map_info(f"{{UTM, 1, 1, 0, 0, {p}, {p}, 33, North, WGS-84, rotation={r_deg}}}")
    r = math.radians(r_deg)
    expect = (0.0, math.cos(r) * p, math.sin(r) * p, 0.0, math.sin(r) * p, -math.cos(r) * p)
    assert np.allclose(t.to_gdal(), expect, atol=1e-12)
    assert t.rotation_deg == pytest.approx(r_deg)
    assert t.pixel_size_m == pytest.approx((p, p))
    # the rotation keyword overrides the header item
    t0 = georef.from_envi_map_info(f"{{UTM, 1, 1, 0, 0, {p}, {p}, 33, North, rotation=30}}", rotation_deg=0.0)
    assert t0.is_north_up


def test_rotated_reference_pixel_is_a_corner():
    t = georef.from_envi_map_info("{Arbitrary, 5, 7, 1000, 2000, 1.5, 2.5, rotation=-20}")
    x, y = t.pixel_to_map(4.0, 6.0)  # 0-based corner of the 1-based reference pixel
    assert float(x) == pytest.approx(1000.0) and float(y) == pytest.approx(2000.0)


def test_map_info_round_trip():
    for t in (
        Affine(365055.0, 30.0, 0.0, 5809965.0, 0.0, -30.0),
        georef.from_envi_map_info("{UTM, 1, 1, 612345.125, 4512345.5, 0.1, 0.1, 30, North, rotation=12.5}"),
        georef.from_envi_map_info("{UTM, 1, 1, 10, 20, 1.0, 2.0, 30, North, rotation=-100}"),
        Affine(10.0, 1.0, 0.0, 20.0, 0.0, 1.0),  # south-up: ENVI rotation=180 (GDAL meaning)
    ):
        text = georef.to_envi_map_info(t, projection="UTM", zone=33, hemisphere="North", datum="WGS-84")
        back = georef.from_envi_map_info(text)
        assert np.allclose(back.to_gdal(), t.to_gdal(), rtol=0, atol=1e-9), text


def test_to_envi_rejects_shear_and_mirror():
    with pytest.raises(ValueError):
        georef.to_envi_map_info(Affine(0, 1.0, 0.3, 0, 0.0, -1.0))
    with pytest.raises(ValueError):
        georef.to_envi_map_info(Affine(0, -1.0, 0.0, 0, 0.0, -1.0))  # columns run west


def test_gdal_round_trip_and_random_inverse():
    gt = (612000.0, 0.25, 0.05, 4501000.0, 0.04, -0.26)
    t = georef.from_gdal(gt)
    assert t.to_gdal() == gt
    rng = np.random.default_rng(1)
    c, r = rng.uniform(0, 1000, 50), rng.uniform(0, 1000, 50)
    c2, r2 = t.map_to_pixel(*t.pixel_to_map(c, r))
    assert np.allclose(c2, c, atol=1e-6) and np.allclose(r2, r, atol=1e-6)


def test_shifted_window():
    t = Affine(100.0, 2.0, 0.0, 500.0, 0.0, -2.0)
    w = t.shifted(row0=10, col0=3)
    assert w.to_gdal() == (106.0, 2.0, 0.0, 480.0, 0.0, -2.0)


def test_malformed_map_info():
    with pytest.raises(ValueError):
        georef.from_envi_map_info("{UTM, 1, 1, 5, 6}")
    with pytest.raises(ValueError):
        georef.from_envi_map_info("{UTM, one, 1, 5, 6, 7, 8}")
