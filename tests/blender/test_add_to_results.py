# SPDX-License-Identifier: GPL-3.0-or-later
"""Measure BRDFs with *Add to results* (issue 10, campaign merge): a second run of the tiny
survey is merged into the scene's results folder, so every count doubles, the means stay
(the same samples twice), and the folder is replaced atomically."""

from __future__ import annotations

import json
import shutil

import bpy
import numpy as np
import pytest

from test_pipeline_ops import core_results_path, tiny_survey_path


@pytest.fixture
def imported(addon, tmp_path_factory):
    survey = tiny_survey_path(tmp_path_factory)
    assert bpy.ops.spectral_brdf.import_survey(filepath=str(survey)) == {"FINISHED"}
    return bpy.context


def test_add_to_results_doubles_the_counts(imported, tmp_path, tmp_path_factory):
    from spectral_brdf.core.partials import load_state
    from spectral_brdf.core.results import read_material_brdf

    core = core_results_path(tmp_path_factory)
    out = tmp_path / "results"
    shutil.copytree(core, out)
    props = imported.scene.spectral_brdf
    props.results_dir = str(out)
    props.add_to_results = True
    one = json.loads((core / "summary.json").read_text())
    assert bpy.ops.spectral_brdf.compute_brdf() == {"FINISHED"}
    two = json.loads((out / "summary.json").read_text())
    assert props.results_dir == str(out)
    assert json.loads(props.summary_json) == two
    assert two["merge"]["folders"][0] == str(out) and len(two["merge"]["runs"]) == 2
    for a, b in zip(one["materials"], two["materials"], strict=True):
        assert b["samples_used"] == 2 * a["samples_used"] > 0
        assert b["samples_segmented"] == 2 * a["samples_segmented"]
        assert b["discarded"] == {k: 2 * v for k, v in a["discarded"].items()}
        # the same cells are occupied: coverage tables are unchanged
        assert b["coverage_pct"] == a["coverage_pct"]
        assert b["normal_coverage_pct"] == a["normal_coverage_pct"]
        assert b["forecast_coverage_pct"] == a["forecast_coverage_pct"]
        ga = read_material_brdf(core / "materials" / a["slug"])
        gb = read_material_brdf(out / "materials" / b["slug"])
        assert np.array_equal(gb["count"], 2 * ga["count"])
        ok = ga["count"] > 0
        np.testing.assert_allclose(gb["mean"][ok], ga["mean"][ok], rtol=1e-6)
    assert [m.samples_used for m in props.materials] == \
        [m["samples_used"] for m in two["materials"]]
    assert len(load_state(out)[1].material("grass").store) == \
        2 * one["materials"][-1]["samples_used"]
    # nothing left beside the folder: the run's temporary folder and the old folder are gone
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results"]
    props.add_to_results = False


def test_add_to_a_lean_folder_is_refused_before_running(imported, tmp_path, tmp_path_factory):
    out = tmp_path / "results"
    shutil.copytree(core_results_path(tmp_path_factory), out)
    shutil.rmtree(out / "state")
    old = (out / "summary.json").read_bytes()
    with pytest.raises(RuntimeError) as err:
        bpy.ops.spectral_brdf.compute_brdf(directory=str(out), add_to_results=True)
    assert str(err.value).strip() == (
        f"Error: {out}: has no state/ (a run with --lean, or an older version): it cannot be "
        "merged; run the survey again without --lean")
    assert (out / "summary.json").read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results"]


def test_blender_command_line_has_merge(registration, tmp_path, tmp_path_factory, capsys):
    """``blender --command spectral_brdf merge ...`` is the console script's merge."""
    core = core_results_path(tmp_path_factory)
    status = registration.cli_command(["merge", str(core), str(tmp_path / "nothing"),
                                       "--out", str(tmp_path / "m")])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert err == (f"blender --command spectral_brdf: error: {tmp_path / 'nothing'}: is not a "
                   "folder (expected a results folder)")
    assert not (tmp_path / "m").exists()
