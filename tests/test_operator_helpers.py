# SPDX-License-Identifier: GPL-3.0-or-later
"""The operators' pure helpers, without Blender (operators/survey_data.py, core/preview.py's
colour encodings): the import's phase 1 on the tiny demo, the panel's edges, sRGB."""

from __future__ import annotations

import numpy as np
import pytest

from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io.cube import open_cube
from spectral_brdf.core.io.survey import load_survey
from spectral_brdf.core.preview import linear_to_srgb, srgb_to_linear
from spectral_brdf.operators.survey_data import (cloud_stats, parse_edges_deg, read_survey,
                                                 read_swath)


def test_cloud_stats_equal_numpy_on_an_odd_length_cloud():
    rng = np.random.default_rng(0)
    xyz = rng.normal(0, 50, (5 * 1024 + 37, 3)).astype(np.float32)
    s = cloud_stats(xyz)
    np.testing.assert_array_equal(s.lo, xyz.min(axis=0))
    np.testing.assert_array_equal(s.hi, xyz.max(axis=0))
    np.testing.assert_allclose(s.mean, xyz.astype(np.float64).mean(axis=0), rtol=1e-12)
    assert s.count == xyz.shape[0]


def test_parse_edges_deg():
    assert parse_edges_deg("0, 20; 40 60,80") == (0.0, 20.0, 40.0, 60.0, 80.0)
    for bad, why in (("0, x", "not numbers"), ("10", "at least two"), ("0, 40, 20", "strictly"),
                     ("0, 95", "0-90")):
        with pytest.raises(InputError, match=why):
            parse_edges_deg(bad)


def test_srgb_encoding_known_values_and_round_trip():
    # IEC 61966-2-1: 1.055 x^(1/2.4) - 0.055 above 0.0031308, 12.92 x below
    np.testing.assert_allclose(linear_to_srgb([0.0, 0.002, 0.5, 1.0, 2.0]),
                               [0.0, 12.92 * 0.002, 1.055 * 0.5 ** (1 / 2.4) - 0.055, 1.0, 1.0],
                               rtol=1e-12)
    x = np.linspace(0, 1, 11)
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(x)), x, atol=1e-12)


def test_read_survey_and_swath_on_the_tiny_demo(tiny):
    survey = load_survey(tiny / "survey.toml")
    data = read_survey(tiny / "survey.toml", None, max_size_px=64)
    assert [s.name for s in data.swaths] == [s.name for s in survey.swaths]
    assert data.cloud.count > 0
    sw = survey.swaths[0]
    one = read_swath(sw.path, sw.name, max_size_px=64)
    with open_cube(sw.path) as cube:
        x, y = cube.transform.pixel_to_map(np.array([0.0, cube.samples]),
                                           np.array([0.0, cube.lines]))
        assert one.metadata["lines"] == cube.lines and one.metadata["samples"] == cube.samples
    corners = one.corners_xy
    np.testing.assert_allclose(sorted(corners[:, 0])[::3], sorted(x), rtol=1e-12)
    np.testing.assert_allclose(sorted(corners[:, 1])[::3], sorted(y), rtol=1e-12)
    assert max(one.rgba8.shape[:2]) <= 64 and one.rgba8.dtype == np.uint8
    assert [f[0] for f in data.suns] == [f.name for f in survey.flights]
    with pytest.raises(InputError, match="not a survey file"):
        read_survey(tiny / "cloud.laz", None)
