# SPDX-License-Identifier: GPL-3.0-or-later
"""The pipeline on the realistic synthetic survey (issue 8): radiance and reflectance int16 BIP
swaths in micrometres with bad bands holding garbage and ignored pixels, suns from the clock, a
trajectory, two flights, holes in the cloud and a physical sky (docs/SYNTHETIC.md). Targets:
OA >= 0.98 on sunlit pixels, planar normals <= 3 deg median, BRDF <= 3 % median (cells with
>= 10 samples) with the sky correction, holes rejected; and a held-out variant (other seed,
site, dates and sensor height) recovered within 5 % per material.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from spectral_brdf.core.io.cube import open_cube
from spectral_brdf.core.pipeline import run_survey
from spectral_brdf.core.synthetic.config import SurveyConfig
from spectral_brdf.core.synthetic.generate import generate_survey


def _in_holes(x, y, holes) -> np.ndarray:
    return ((x[..., None] >= holes[:, 0]) & (x[..., None] <= holes[:, 2])
            & (y[..., None] >= holes[:, 1]) & (y[..., None] <= holes[:, 3])).any(axis=-1)


def _run(root, config):
    """Generate, run with a sample hook; return the summary, the truth, the used samples
    inside the holes and the truly sunlit labelled pixels inside them."""
    generate_survey(root / "survey", config)
    truth_dir = root / "survey" / "truth"
    truth = json.loads((truth_dir / "truth.json").read_text())
    holes = np.asarray(truth["holes"], float).reshape(-1, 4)
    cubes = {s["name"]: open_cube(root / "survey" / f"{s['name']}.hdr") for s in truth["swaths"]}
    used_inside = {name: 0 for name in cubes}

    def hook(swath_name, samples):
        x, y = cubes[swath_name].transform.pixel_to_map(samples["col"] + 0.5,
                                                        samples["row"] + 0.5)
        used_inside[swath_name] += int(_in_holes(x, y, holes).sum())

    summary = run_survey(root / "survey" / "survey.toml", root / "results", sample_hook=hook)
    sunlit_inside = 0
    for s in truth["swaths"]:
        cube = cubes[s["name"]]
        rows, cols = np.mgrid[0:cube.lines, 0:cube.samples]
        x, y = cube.transform.pixel_to_map(cols + 0.5, rows + 0.5)
        geom = open_cube(truth_dir / s["geometry"]).read_rows(0, cube.lines)
        labels = open_cube(truth_dir / s["labels"]).read_rows(0, cube.lines)[..., 0]
        sunlit = (geom[..., 5] > 0.5) & (labels > 0)
        sunlit_inside += int((sunlit & _in_holes(x, y, holes)).sum())
    return summary, truth, sum(used_inside.values()), sunlit_inside


@pytest.fixture(scope="module")
def realistic(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("realistic"), SurveyConfig.preset("tiny", realistic=True))


def test_segmentation_normals_and_brdf_meet_the_targets(realistic):
    summary = realistic[0]
    v = summary["validation"]
    assert v["segmentation"]["overall_accuracy"] >= 0.98
    assert v["normals"]["median_deg"] <= 3.0
    assert v["brdf"]["median_relative_error"] <= 0.03
    assert v["brdf"]["cells"] >= 100


def test_the_sky_is_measured_in_every_swath_and_matches_the_truth(realistic):
    summary, truth = realistic[:2]
    flights = {f["name"]: f for f in truth["flights"]}
    for sw in summary["swaths"]:
        sky = sw["sky"]
        assert sky["mode"] == "estimate", sky["reason"]
        true = np.asarray(flights[sw["flight"]]["sky"]["fraction"], float)
        wl_true = np.asarray(truth["wavelengths_nm"], float)
        est = np.asarray(sky["sky_fraction"], float)
        true_on = np.interp(sky["wavelengths_nm"], wl_true, true)
        rel = np.abs(est / true_on - 1)
        assert np.median(rel) <= 0.1, (sw["name"], np.median(rel))


def test_the_sky_correction_beats_the_cosine_correction(realistic):
    summary = realistic[0]
    brdf = summary["validation"]["brdf"]
    without = brdf["without_sky_correction"]["median_relative_error"]
    assert brdf["median_relative_error"] < without
    by = brdf["by_theta_i"]
    assert len(by["with_sky_correction"]) == len(by["without_sky_correction"]) == 4


def test_report_shows_the_sky_and_the_error_with_and_without(realistic):
    summary = realistic[0]
    from spectral_brdf.core.results import report_markdown
    text = report_markdown(summary)
    assert "## Skylight" in text
    assert "without (cosine correction only)" in text


def test_samples_inside_the_holes_are_rejected(realistic):
    summary, _, used_inside, sunlit_inside = realistic
    assert sunlit_inside > 1000          # the holes hold sunlit surfaces of the materials
    assert used_inside <= 0.05 * sunlit_inside
    assert sum(m["discarded"]["no_point_cloud"] for m in summary["materials"]) >= 0.9 * (
        sunlit_inside - used_inside)


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    config = SurveyConfig.preset(
        "tiny", seed=7, realistic=True, site_latitude_deg=52.39, site_longitude_deg=13.06,
        flight_times_utc=("2022-05-20T08:10:00Z", "2022-05-20T11:30:00Z"))
    return _run(tmp_path_factory.mktemp("held-out"), config)


def test_a_held_out_survey_is_recovered_within_5_percent_per_material(held_out):
    summary = held_out[0]
    checked = 0
    for m in summary["materials"]:
        b = (m.get("validation") or {}).get("brdf") or {}
        if b.get("cells", 0) >= 5:
            assert b["median_relative_error"] <= 0.05, (m["name"], b)
            checked += 1
    assert checked >= 4
