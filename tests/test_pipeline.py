# SPDX-License-Identifier: GPL-3.0-or-later
"""The whole pipeline on the synthetic "tiny" survey (core/pipeline.py, docs/PIPELINE.md).

The survey is generated once per session (noise on, and noise off) and run once each; the
tests read the results folder back and compare with the generator's ground truth (its label,
normal and geometry rasters are computed from the analytic scene, not by the pipeline's code).
Bad inputs run the command line on edited copies of the survey in ``tmp_path``.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from spectral_brdf.core import cli, pipeline, radiometry
from spectral_brdf.core.binning import BrdfAccumulator
from spectral_brdf.core.io.cube import open_cube
from spectral_brdf.core.io.survey import slug
from spectral_brdf.core.results import (LAYOUT_VERSION, check_results_layout, read_material_brdf,
                                        read_summary)
from spectral_brdf.core.synthetic.config import SurveyConfig
from spectral_brdf.core.synthetic.generate import generate_survey
from spectral_brdf.core.truth import planar_mask
from survey_edit import edited_survey

MATERIALS = ("red roof tile", "ceramic tile", "grey pavement", "artificial grass", "metal roof",
             "vegetation", "granite", "grass")


# --------------------------------------------------------------------------------------------
# Session data: the tiny survey (noisy and noise-free) and its runs


@pytest.fixture(scope="session")
def tiny_clean(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tiny-clean")
    generate_survey(out, SurveyConfig.preset("tiny", seed=0, noise=False))
    return out


def only_swath(k: int):
    def edit(doc):
        doc["flight"][0]["swath"] = [doc["flight"][0]["swath"][k]]
    return edit


def _run(survey, out, **kwargs):
    acc = Path(str(out) + "-acc")
    summary = pipeline.run_survey(survey, out, accumulators_out=acc, **kwargs)
    return {"summary": summary, "out": Path(out), "acc": acc}


@pytest.fixture(scope="session")
def clean_run(tiny_clean, tmp_path_factory):
    base = tmp_path_factory.mktemp("tiny-clean-run")
    return _run(tiny_clean / "survey.toml", base / "results")


@pytest.fixture(scope="session")
def single_swath_runs(tiny, tmp_path_factory):
    """swath-1 alone (64 and 16 rows per chunk) and swath-2 alone."""
    base = tmp_path_factory.mktemp("single")
    s1 = edited_survey(tiny, base / "s1", only_swath(0))
    s2 = edited_survey(tiny, base / "s2", only_swath(1))
    return {"swath-1": _run(s1, base / "r1"), "swath-2": _run(s2, base / "r2"),
            "swath-1/16": _run(s1, base / "r1-16",
                               options=pipeline.PipelineOptions(rows_per_chunk=16))}


def _truth_raster(folder: Path, swath: str, kind: str) -> np.ndarray:
    return open_cube(folder / "truth" / f"{swath}_{kind}.hdr").read_all()


# --------------------------------------------------------------------------------------------
# The results folder


def test_results_layout_matches_docs(tiny_run):
    out, summary = tiny_run["out"], tiny_run["summary"]
    assert check_results_layout(out) == LAYOUT_VERSION
    names = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    expected = {"summary.json", "report.md", ".spectral-brdf-results"}
    for m in MATERIALS:
        for f in ("brdf.npz", "brdf.exr", "coverage.png", "brdf_band.png"):
            expected.add(f"materials/{slug(m)}/{f}")
    for s in ("swath-1", "swath-2"):
        expected |= {f"labels/{s}_labels.hdr", f"labels/{s}_labels.img"}
    # state/ (docs/RESULTS.md): the run's reductions and sample store, for spectral-brdf merge
    expected |= {"state/state.json", "state/run.npz"}
    for m in MATERIALS:
        expected |= {f"state/materials/{slug(m)}/reductions.npz",
                     f"state/materials/{slug(m)}/samples/store.json"}
    chunks = {n for n in names - expected if n.startswith("state/materials/")}
    assert chunks and all(re.fullmatch(r"state/materials/[a-z-]+/samples/chunk_\d{6}_"
                                       r"(cells|mean|values)\.npy", n) for n in chunks)
    assert names - chunks == expected
    # nothing left beside the results folder: no partial folder, no sample scratch
    assert sorted(p.name for p in out.parent.iterdir()) == ["results", "results-acc"]

    on_disk = read_summary(out)
    assert on_disk["layout_version"] == LAYOUT_VERSION
    for key in ("survey", "grid", "bands", "flights", "materials", "validation", "swaths",
                "point_cloud", "geometry"):
        assert key in on_disk
    assert on_disk["grid"] == {"theta_i_edges_deg": [0.0, 20.0, 40.0, 60.0, 80.0],
                               "theta_o_bins": 16, "phi_o_bins": 16}
    assert on_disk["bands"]["count"] == 200
    assert on_disk["flights"][0]["sun_elevation_deg"] == pytest.approx(54.62)
    assert [m["name"] for m in on_disk["materials"]] == list(MATERIALS)
    assert [m["samples_used"] for m in on_disk["materials"]] == \
        [m["samples_used"] for m in summary["materials"]]
    for m in on_disk["materials"]:
        for key in ("id", "slug", "samples_segmented", "samples_used", "discarded",
                    "coverage_pct", "normal_coverage_pct", "forecast_coverage_pct",
                    "max_trimmed_variance_pct", "variability_ratio", "validation"):
            assert key in m, key
        assert set(m["discarded"]) == set(pipeline.DISCARD_REASONS)
        # Table 1 adds up: every segmented pixel is used or discarded for one reason
        assert m["samples_used"] + sum(m["discarded"].values()) == m["samples_segmented"]
        assert set(m["forecast_coverage_pct"]) == {"1", "2", "4"}
        # Table 4's one-flight value is Table 2's overall coverage (same samples, same sun)
        assert m["forecast_coverage_pct"]["1"] == pytest.approx(m["coverage_pct"]["overall"])

    report = (out / "report.md").read_text(encoding="utf-8")
    assert "## Validation against the ground truth" in report
    for m in MATERIALS:
        assert f"materials/{slug(m)}/coverage.png" in report


def test_brdf_files_read_back(tiny_run):
    out, summary = tiny_run["out"], tiny_run["summary"]
    for m in summary["materials"]:
        folder = out / "materials" / m["slug"]
        npz = read_material_brdf(folder / "brdf.npz")
        exr = read_material_brdf(folder / "brdf.exr")
        assert npz["count"].shape == (4, 16, 16)
        assert npz["mean"].shape == (4, 16, 16, 200)
        assert int(npz["count"].sum()) == m["samples_used"]
        for key in ("count", "mean", "std", "trimmed_mean", "trimmed_count"):
            np.testing.assert_array_equal(npz[key], exr[key])
        # the saved float64 accumulator is the grid written to the results, to float32
        acc = BrdfAccumulator.load_npz(tiny_run["acc"] / f"{m['slug']}.npz")
        np.testing.assert_array_equal(acc.count, npz["count"])
        np.testing.assert_array_equal(acc.mean().astype(np.float32), npz["mean"])
        empty = npz["count"] == 0
        assert np.isnan(npz["mean"][empty]).all() and np.isfinite(npz["mean"][~empty]).all()


def test_label_rasters_are_the_segmentation(tiny, tiny_run):
    out = tiny_run["out"]
    for s in tiny_run["summary"]["swaths"]:
        labels = open_cube(out / "labels" / f"{s['name']}_labels.hdr").read_all()[..., 0]
        assert labels.shape == (200, 640)
        counts = np.bincount(labels.astype(np.int64).ravel(), minlength=9)[1:]
        assert counts.tolist() == s["segmented"]
        truth = _truth_raster(tiny, s["name"], "labels")[..., 0]
        # pixels SAM labels agree with the truth almost everywhere (shadows included)
        assert np.mean(labels == truth) > 0.98
        header = (out / "labels" / f"{s['name']}_labels.hdr").read_text()
        assert "ENVI Classification" in header and "red roof tile" in header


# --------------------------------------------------------------------------------------------
# Accuracy against the ground truth (the targets for the demo survey)


def test_validation_targets_with_noise(tiny_run):
    v = tiny_run["summary"]["validation"]
    assert v["segmentation"]["overall_accuracy"] >= 0.98
    assert v["segmentation"]["pixels"] > 200_000
    assert v["normals"]["median_deg"] <= 3.0
    assert v["normals"]["count"] > 100_000
    assert v["brdf"]["median_relative_error"] <= 0.03
    assert v["brdf"]["cells"] >= 300


def test_validation_targets_without_noise(clean_run):
    """Noise off: what is left is the pipeline's own geometry error (target 0.5 %)."""
    s = clean_run["summary"]
    v = s["validation"]
    assert v["segmentation"]["overall_accuracy"] >= 0.98
    assert v["normals"]["median_deg"] <= 0.1
    assert v["brdf"]["median_relative_error"] <= 0.005
    assert v["brdf"]["cells"] >= 250
    for m in s["materials"]:
        # no material is wiped out by the validity rules (vegetation is the roughest)
        assert m["samples_used"] >= 0.5 * m["samples_segmented"], m["name"]
        assert m["validation"]["brdf"]["median_relative_error"] <= 0.02, m["name"]
    # the flat Lambertian pavement reads its albedo: the error that remains is quantisation
    pave = next(m for m in s["materials"] if m["name"] == "grey pavement")
    assert pave["validation"]["brdf"]["median_relative_error"] <= 0.002


def test_local_angles_match_the_truth_geometry(tiny, tiny_run):
    """Conventions end to end: the pipeline's per-sample theta_i, theta_o, phi_o against the
    generator's (DESIGN.md local frame), on truly planar, sunlit pixels."""
    log = tiny_run["samples"]
    for name in ("swath-1", "swath-2"):
        s = log.swath(name)
        geom = _truth_raster(tiny, name, "geometry")
        normals = _truth_raster(tiny, name, "normals")
        planar = planar_mask(normals, 3)[s["row"], s["col"]]
        g = geom[s["row"], s["col"]]
        ok = planar & (g[:, 5] > 0.5) & (g[:, 3] > 5.0)
        assert ok.sum() > 30_000
        d_ti = s["theta_i_deg"][ok] - g[ok, 2]
        d_to = s["theta_o_deg"][ok] - g[ok, 3]
        d_po = (s["phi_o_deg"][ok] - g[ok, 4] + 180.0) % 360.0 - 180.0
        for d in (d_ti, d_to, d_po):
            assert abs(np.median(d)) < 0.1
        assert np.percentile(np.abs(d_ti), 90) < 3.0
        assert np.percentile(np.abs(d_to), 90) < 3.0
        # phi_o of a nearly nadir view moves ~ (normal error) / sin(theta_o): 1.6 deg of normal
        # noise at theta_o ~ 10 deg is ~9 deg of azimuth
        assert np.median(np.abs(d_po)) < 5.0
        assert np.percentile(np.abs(d_po), 90) < 20.0
        # a mirrored azimuth (phi_o -> 360 - phi_o) would not match: the views cover both sides
        mirrored = (360.0 - s["phi_o_deg"][ok] - g[ok, 4] + 180.0) % 360.0 - 180.0
        assert np.median(np.abs(mirrored)) > 20.0


def test_shadowed_and_edge_pixels_are_discarded(tiny, tiny_run):
    """Truly shadowed pixels (truth ``sunlit`` = 0) almost never reach the grid."""
    log = tiny_run["samples"]
    used_dark = used = 0
    for name in ("swath-1", "swath-2"):
        s = log.swath(name)
        sunlit = _truth_raster(tiny, name, "geometry")[..., 5][s["row"], s["col"]] > 0.5
        used += sunlit.size
        used_dark += int(np.count_nonzero(~sunlit))
    assert used_dark / used < 0.003  # occluders outside the point cloud are not seen
    disc = {k: sum(m["discarded"][k] for m in tiny_run["summary"]["materials"])
            for k in pipeline.DISCARD_REASONS}
    assert disc["shadow"] > 10_000 and disc["height_step"] > 0 and disc["rough_geometry"] > 0


# --------------------------------------------------------------------------------------------
# Independence of the chunking, exact merging of swaths


def _numbers(summary: dict) -> dict:
    """The summary's numbers that must not depend on the chunking."""
    out = {}
    for m in summary["materials"]:
        for key in ("samples_segmented", "samples_used", "samples_refined", "discarded",
                    "coverage_pct", "normal_coverage_pct", "forecast_coverage_pct",
                    "max_trimmed_variance_pct", "variability_ratio"):
            out[(m["name"], key)] = m[key]
        out[(m["name"], "validation")] = m["validation"]
    out["validation"] = {k: summary["validation"][k] for k in ("segmentation", "normals", "brdf")}
    return out


def _assert_same(a, b, path=""):
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            _assert_same(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-9, abs=1e-12), path
    else:
        assert a == b, path


def test_chunk_size_does_not_change_the_results(single_swath_runs):
    r64, r16 = single_swath_runs["swath-1"], single_swath_runs["swath-1/16"]
    _assert_same(_numbers(r64["summary"]), _numbers(r16["summary"]))
    for m in r64["summary"]["materials"]:
        a = read_material_brdf(r64["out"] / "materials" / m["slug"] / "brdf.npz")
        b = read_material_brdf(r16["out"] / "materials" / m["slug"] / "brdf.npz")
        np.testing.assert_array_equal(a["count"], b["count"])
        np.testing.assert_array_equal(a["trimmed_count"], b["trimmed_count"])
        np.testing.assert_allclose(a["mean"], b["mean"], rtol=1e-6)


def test_single_swath_runs_merge_to_the_combined_run(tiny_run, single_swath_runs):
    r1, r2 = single_swath_runs["swath-1"], single_swath_runs["swath-2"]
    for m in tiny_run["summary"]["materials"]:
        merged = BrdfAccumulator.combine_files([r1["acc"] / f"{m['slug']}.npz",
                                                r2["acc"] / f"{m['slug']}.npz"])
        combined = BrdfAccumulator.load_npz(tiny_run["acc"] / f"{m['slug']}.npz")
        np.testing.assert_array_equal(merged.count, combined.count)
        np.testing.assert_allclose(merged.mean(), combined.mean(), rtol=1e-12)
        np.testing.assert_allclose(merged.std(), combined.std(), rtol=1e-9)
    by_name = {m["name"]: m for m in tiny_run["summary"]["materials"]}
    for m1, m2 in zip(r1["summary"]["materials"], r2["summary"]["materials"]):
        m = by_name[m1["name"]]
        assert m1["samples_used"] + m2["samples_used"] == m["samples_used"]
        assert m1["samples_segmented"] + m2["samples_segmented"] == m["samples_segmented"]
        for reason in pipeline.DISCARD_REASONS:
            assert m1["discarded"][reason] + m2["discarded"][reason] == m["discarded"][reason]


# --------------------------------------------------------------------------------------------
# Atomicity and cancel


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_failure_mid_run_writes_nothing(tiny, tmp_path, monkeypatch):
    calls = {"n": 0}
    real = radiometry.brdf_from_reflectance

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("disk on fire")
        return real(*args, **kwargs)

    monkeypatch.setattr(radiometry, "brdf_from_reflectance", failing)
    out = tmp_path / "results"
    with pytest.raises(RuntimeError, match="disk on fire"):
        pipeline.run_survey(tiny / "survey.toml", out)
    assert calls["n"] == 3
    assert _leftovers(tmp_path) == []

    # an existing results folder survives a failed --overwrite run untouched
    from spectral_brdf.core.results import ResultsWriter

    with ResultsWriter(out) as w:
        w.write_summary({"old": True})
    old = (out / "summary.json").read_text()
    calls["n"] = 0
    with pytest.raises(RuntimeError, match="disk on fire"):
        pipeline.run_survey(tiny / "survey.toml", out, overwrite=True)
    assert _leftovers(tmp_path) == ["results"]
    assert (out / "summary.json").read_text() == old


def test_cancel_writes_nothing(tiny, tmp_path):
    seen = []

    def progress(fraction, message):
        seen.append((fraction, message))

    polls = {"n": 0}

    def cancel():
        polls["n"] += 1
        return any("BRDF samples" in m for _, m in seen)

    with pytest.raises(pipeline.Cancelled):
        pipeline.run_survey(tiny / "survey.toml", tmp_path / "results", progress=progress,
                            cancel=cancel)
    assert _leftovers(tmp_path) == []
    assert polls["n"] > 3
    fractions = [f for f, _ in seen]
    assert fractions == sorted(fractions) and 0.0 <= fractions[0] and fractions[-1] < 0.9


def test_segment_survey_cancel(tiny):
    with pytest.raises(pipeline.Cancelled):
        pipeline.segment_survey(tiny / "survey.toml", cancel=lambda: True)
    res = pipeline.segment_survey(tiny / "survey.toml")
    assert set(res) == {"swath-1", "swath-2"}
    assert res["swath-1"].labels.shape == (200, 640)


# --------------------------------------------------------------------------------------------
# Bad input: a clear one-line error, exit status 2, nothing written


def _run_cli(survey: Path, out: Path) -> tuple[int, str, str]:
    err, std = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
        status = cli.main(["run", str(survey), "--out", str(out)])
    return status, std.getvalue(), err.getvalue()


def _assert_refused(tmp_path, survey, *needles):
    out = tmp_path / "out" / "results"
    status, _, err = _run_cli(survey, out)
    assert status == 2
    message = err.strip().splitlines()[-1]
    assert message.startswith("spectral-brdf: error: ")
    for needle in needles:
        assert needle in message, message
    assert "Traceback" not in err
    assert not (tmp_path / "out").exists() or _leftovers(tmp_path / "out") == []
    return message


def test_missing_file(tiny, tmp_path):
    def edit(doc):
        doc["point_cloud"]["path"] = str(tmp_path / "no-such-cloud.laz")
    _assert_refused(tmp_path, edited_survey(tiny, tmp_path / "s", edit), "no-such-cloud.laz")


def test_unknown_library_spectrum(tiny, tmp_path):
    def edit(doc):
        doc["material"][2]["reference"]["spectrum"] = "asphalt 99"
    _assert_refused(tmp_path, edited_survey(tiny, tmp_path / "s", edit), "speclib", "asphalt 99")


@pytest.mark.parametrize("threshold", [0.0, -0.1, 1.6, 3.0])
def test_threshold_outside_range(tiny, tmp_path, threshold):
    def edit(doc):
        doc["material"][0]["threshold_rad"] = threshold
    _assert_refused(tmp_path, edited_survey(tiny, tmp_path / "s", edit), "threshold_rad",
                    "(0, pi/2]")


def test_swath_footprint_misses_the_cloud(tiny, tmp_path):
    # the same swath data under a header whose map info is 10 km east
    folder = tmp_path / "moved"
    folder.mkdir()
    text = (tiny / "swath-1.hdr").read_text()
    text = text.replace("map info = {UTM, 1, 1, 601200.0,", "map info = {UTM, 1, 1, 611200.0,")
    (folder / "swath-1.hdr").write_text(text)
    os.symlink(tiny / "swath-1.bil", folder / "swath-1.bil")

    def edit(doc):
        doc["flight"][0]["swath"][0]["path"] = str(folder / "swath-1.hdr")
    _assert_refused(tmp_path, edited_survey(tiny, tmp_path / "s", edit), "swath-1.hdr",
                    "footprint")


def test_sun_below_the_horizon(tiny, tmp_path):
    def edit(doc):
        doc["flight"][0]["sun"] = {"time_utc": "2021-07-14T02:00:00Z", "latitude_deg": 41.29,
                                   "longitude_deg": -7.74}
    _assert_refused(tmp_path, edited_survey(tiny, tmp_path / "s", edit), "below the horizon")


def test_band_range_outside_the_sensor(tiny, tmp_path):
    def edit(doc):
        doc["brdf"]["band_range_nm"] = [950.0, 1100.0]
    _assert_refused(tmp_path, edited_survey(tiny, tmp_path / "s", edit), "band_range_nm")


def test_reference_pixel_outside_its_swath(tiny, tmp_path):
    def edit(doc):
        doc["material"][1]["reference"] = {"swath": "swath-2", "row": 200, "col": 10}
    _assert_refused(tmp_path, edited_survey(tiny, tmp_path / "s", edit), "ceramic tile",
                    "outside the swath")


def test_masked_spectra_are_counted_not_fatal(tiny, tmp_path):
    """NaN (the header's data ignore value) and all-zero spectra: masked, counted, labelled 0."""
    folder = tmp_path / "masked"
    folder.mkdir()
    text = (tiny / "swath-1.hdr").read_text()
    (folder / "swath-1.hdr").write_text(text + "data ignore value = 65535\n")
    shutil.copyfile(tiny / "swath-1.bil", folder / "swath-1.bil")
    raw = np.memmap(folder / "swath-1.bil", dtype="<u2", mode="r+", shape=(200, 200, 640))
    raw[10:20, :, 100:110] = 65535         # 100 pixels: every band ignored (NaN)
    raw[50:55, :, 300:320] = 0             # 100 pixels: all zero
    raw[90, 17, 5:15] = 65535              # 10 pixels: one band NaN
    raw.flush()
    del raw
    def edit(doc):
        only_swath(0)(doc)
        doc["flight"][0]["swath"][0]["path"] = str(folder / "swath-1.hdr")
    survey = edited_survey(tiny, tmp_path / "s", edit)
    out = tmp_path / "results"
    status, printed, err = _run_cli(survey, out)
    assert status == 0, err
    summary = read_summary(out)
    assert summary["swaths"][0]["masked_pixels"] == 210
    labels = open_cube(out / "labels" / "swath-1_labels.hdr").read_all()[..., 0]
    assert not labels[10:20, 100:110].any() and not labels[50:55, 300:320].any()
    assert not labels[90, 5:15].any()
    # the command line prints the tables and the validation, overall and per material
    assert "## Table 1." in printed and "## Table 5." in printed
    assert "Validation against the ground truth" in printed
    for m in MATERIALS:
        assert f" {m[:18]}" in printed
    assert "median relative error" in printed


def test_existing_results_need_overwrite(tiny, tmp_path):
    out = tmp_path / "results"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    status, _, err = _run_cli(tiny / "survey.toml", out)
    assert status == 2 and "already exists" in err
    assert _leftovers(out) == ["keep.txt"]


def test_prepare_scene_is_the_runs_cloud_baseline(tiny, tiny_run):
    """prepare_scene and flight_shadows (what bench_pipeline.py's cloud child times) build the
    DSM, rules and gap support the run reports, and the shadows its samples are tested on."""
    from spectral_brdf.core import shadows, solar
    from spectral_brdf.core.io.survey import load_survey
    from spectral_brdf.core.normals import column_bounds

    survey = load_survey(tiny / "survey.toml")
    opt = pipeline.PipelineOptions()
    seen, steps = [], []
    scene = pipeline.prepare_scene(survey, opt, lambda f, m: steps.append(m), lambda m: None,
                                   preflight=lambda cubes, bounds: seen.append((steps[:],
                                                                                set(cubes))))
    summary = tiny_run["summary"]
    # the preflight runs once the cloud is read and the swaths opened, before the index
    assert seen == [(["reading the point cloud"], {s.name for s in survey.swaths})]
    assert summary["point_cloud"]["dsm_cell_m"] == scene.cell
    assert summary["point_cloud"]["points_outside_dsm"] == scene.points_outside
    assert summary["point_cloud"]["points"] == scene.cloud.count
    for key, value in {**scene.rules.to_dict(), **scene.support.to_dict()}.items():
        assert summary["geometry"][key] == value, key
    lo, hi = column_bounds(scene.cloud.xyz)
    assert np.array_equal(lo, scene.cloud.xyz.min(axis=0)) and np.array_equal(
        hi, scene.cloud.xyz.max(axis=0)) and np.array_equal(lo, scene.cloud_lo)
    assert scene.cloud.rgb is None  # the pipeline reads positions only
    el, az = survey.flights[0].sun.angles_deg()
    w_i = solar.sun_vector(el, az)
    grid, core = pipeline.flight_shadows(scene, w_i, opt, "auto")
    raw = shadows.shadow_raster(scene.shadow_dsm, scene.dsm_transform, w_i)
    margin = opt.shadow_margin_m / scene.cell
    assert raw.any() and np.array_equal(grid, shadows.dilate_disc(raw, margin))
    assert np.array_equal(core, ~shadows.dilate_disc(~raw, margin + 1.0))
    assert core.any() and pipeline.flight_shadows(scene, w_i, opt, "none")[1] is None
