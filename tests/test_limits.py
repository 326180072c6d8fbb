# SPDX-License-Identifier: GPL-3.0-or-later
"""Resource limits decided up front (core/limits.py) on the tiny demo and synthetic rasters."""

from __future__ import annotations

import struct
from types import SimpleNamespace

import numpy as np
import pytest

from spectral_brdf.core import limits
from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io.georef import Affine
from spectral_brdf.core.io.survey import load_survey


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from spectral_brdf.core.synthetic.generate import SurveyConfig, generate_survey

    folder = tmp_path_factory.mktemp("limits") / "tiny"
    paths = generate_survey(folder, SurveyConfig.preset("tiny", seed=0))
    return folder, load_survey(paths["survey"])


def _cube(x0, y0, lines, samples, gsd=0.1, bands=200):
    return SimpleNamespace(path="c", transform=Affine(x0, gsd, 0.0, y0, 0.0, -gsd), lines=lines,
                           samples=samples, bands=bands, dtype=np.dtype("<u2"))


def test_footprint_bounds_union_plus_margin():
    a = _cube(100.0, 50.0, lines=200, samples=300)  # x 100-130, y 30-50
    b = _cube(120.0, 60.0, lines=100, samples=100)  # x 120-130, y 50-60
    assert limits.footprint_bounds([a, b], margin_m=5.0) == pytest.approx((95.0, 25.0, 135.0, 65.0))


def test_count_outside():
    xy = np.array([[0.0, 0.0], [10.0, 10.0], [1000.0, 5.0], [5.0, -3.0]])
    assert limits.count_outside(xy, (-1.0, -1.0, 11.0, 11.0)) == 2


def test_sensor_above_surface():
    surface = np.r_[np.full(1000, 450.0), [460.0], np.nan]
    limits.check_sensor_above_surface(550.0, surface, "s.toml: swath 'a'")
    with pytest.raises(InputError, match=r"lowest at z = 100.00 m\) is not above the surface"):
        limits.check_sensor_above_surface(100.0, surface, "s.toml: swath 'a'")
    with pytest.raises(InputError, match="is not above the surface"):
        limits.check_sensor_above_surface(np.array([600.0, 449.0]), surface, "x")


def test_the_tiny_demo_fits_and_its_estimate_is_above_its_measured_peak(tiny):
    folder, survey = tiny
    out = limits.check_run(survey, folder.parent)
    est = out["memory"]
    # /usr/bin/time -v of `spectral-brdf run` on this survey: 431 MB maximum resident set;
    # the estimate must not be below it, nor wildly above (it is an upper bound, not a guess)
    assert 431 * 2**20 <= out["memory_total"] <= 3 * 431 * 2**20
    assert set(est) == {"base", "point_cloud", "neighbour_index", "dsm", "accumulators", "knn",
                        "chunk_buffers", "swath_rasters", "sample_buffers"}
    # accumulators: 8 materials x 1024 cells x 200 bands, float64 mean and m2 (+ truth)
    assert est["accumulators"] >= 8 * 1024 * 200 * 16 * 2
    # disk: the samples scratch holds at most every pixel of both swaths
    assert out["disk"] >= 2 * 200 * 640 * (4 + 4 * 200)


def test_budget_refusal_names_the_largest_item(tiny):
    folder, survey = tiny
    est = limits.check_run(survey, folder.parent)["memory"]
    with pytest.raises(InputError) as err:
        limits.check_budget(est, 100 * 2**20, "survey.toml")
    text = str(err.value)
    assert text.startswith("survey.toml: the run needs about") and "budget of 100 MB" in text
    assert "raise [limits] memory_gb" in text and "\n" not in text


def test_memory_gb_key(tiny, tmp_path):
    folder, _ = tiny
    text = (folder / "survey.toml").read_text()
    p = folder / "small-limit.toml"
    p.write_text(text + "\n[limits]\nmemory_gb = 0.1\n")
    survey = load_survey(p)
    assert survey.limits.memory_gb == 0.1
    with pytest.raises(InputError, match="more than the budget of 102 MB"):
        limits.check_run(survey, folder.parent)
    p.write_text(text + "\n[limits]\nmemory_gb = -1\n")
    with pytest.raises(InputError, match="memory_gb -1 must be a positive"):
        load_survey(p)
    p.write_text(text + "\n[limits]\nmemory = 4\n")
    with pytest.raises(InputError, match="unknown key 'memory'"):
        load_survey(p)


def test_default_budget_is_half_the_physical_memory():
    phys = limits.physical_memory_bytes()
    assert phys and limits.default_memory_budget_bytes() == int(0.5 * phys)
    assert limits.memory_budget_bytes(None) == int(0.5 * phys)


def test_disk_check(tmp_path, monkeypatch):
    import shutil

    usage = shutil.disk_usage(tmp_path)
    assert limits.check_disk(tmp_path / "not" / "yet", 1) == pytest.approx(usage.free, rel=0.1)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage._replace(free=10 * 2**20))
    with pytest.raises(InputError, match="needs about 1.00 GB of disk space .* 10 MB is free"):
        limits.check_disk(tmp_path, 2**30, "survey.toml")


def test_laz_point_count_beyond_memory_refused_before_reading(shared_data, tmp_path, monkeypatch):
    from spectral_brdf.core.io.pointcloud import read_point_cloud

    data = bytearray((shared_data / "autzen-lidar-rgb" / "autzen_trim.laz").read_bytes())
    data[107:111] = struct.pack("<I", 0xFFFFFFF0)
    p = tmp_path / "many.laz"
    p.write_bytes(data)
    monkeypatch.setattr(limits, "physical_memory_bytes", lambda: 8 * 2**30)
    with pytest.raises(InputError, match="reading its 4,294,967,280 points needs about"):
        read_point_cloud(p)


def test_sensor_below_the_demo_surface(tiny):
    """On the tiny demo's own DSM: the real altitude passes, one below the ground is refused."""
    from spectral_brdf.core import dsm
    from spectral_brdf.core.io.cube import open_cube
    from spectral_brdf.core.io.pointcloud import read_point_cloud

    folder, survey = tiny
    cloud = read_point_cloud(survey.point_cloud.path, origin="auto")
    grid, transform = dsm.rasterize_dsm(cloud.xyz, 0.2)
    swath = survey.swaths[0]
    with open_cube(swath.path) as cube:
        z = limits.swath_surface_heights(grid, transform, cube, cloud.origin)
    assert np.nanmin(z) > 440.0 and np.nanmax(z) < 480.0  # the demo's ground is at 450 m
    limits.check_sensor_above_surface(swath.sensor.altitude_m, z, "survey")
    with pytest.raises(InputError, match="is not above the surface"):
        limits.check_sensor_above_surface(100.0, z, "survey")  # above ground, wrong datum
