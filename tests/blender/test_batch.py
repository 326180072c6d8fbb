# SPDX-License-Identifier: GPL-3.0-or-later
"""Batch mode: ``blender --background --command spectral_brdf run SURVEY --out DIR --blend FILE``.

The bpy module has no ``--command``; the registered callback gets the same argv list. Its
results must equal the console script handler's (``core.cli.main``) on the same survey, and
the saved .blend must open with the survey collection and the results attached.
"""

from __future__ import annotations

import json

import bpy
import pytest
from test_pipeline_ops import core_results_path, tiny_survey_path


@pytest.fixture(scope="session")
def tiny_survey(tmp_path_factory):
    return tiny_survey_path(tmp_path_factory)


def _numbers(summary: dict) -> dict:
    """The summary without what legitimately differs between two runs (the timing, the run's
    id in its state)."""
    out = {k: v for k, v in summary.items() if k != "timing_s"}
    out["state"] = {k: v for k, v in out["state"].items() if k != "run_id"}
    return out


def test_run_with_blend_equals_console_results_and_saves_the_scene(registration, tiny_survey,
                                                                   tmp_path, tmp_path_factory,
                                                                   capsys):
    from spectral_brdf.core.io.survey import load_survey
    from spectral_brdf.operators.pipeline_ops import LABEL_IMAGE_PREFIX

    out, blend = tmp_path / "results", tmp_path / "scene.blend"
    status = registration.cli_command(["run", str(tiny_survey), "--out", str(out),
                                       "--blend", str(blend)])
    captured = capsys.readouterr()
    assert status == 0, captured.err
    assert f"scene saved to {blend}" in captured.out
    mine = json.loads((out / "summary.json").read_text())
    console = json.loads((core_results_path(tmp_path_factory) / "summary.json").read_text())
    assert _numbers(mine) == _numbers(console)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results", "scene.blend"]

    bpy.ops.wm.read_homefile(use_empty=True)
    assert not bpy.data.collections and not bpy.context.scene.spectral_brdf.summary_json
    assert bpy.ops.wm.open_mainfile(filepath=str(blend)) == {"FINISHED"}
    survey = load_survey(tiny_survey)
    coll = bpy.data.collections[survey.name]
    kinds = sorted(ob.spectral_brdf.kind for ob in coll.objects)
    assert kinds.count("POINT_CLOUD") == 1 and kinds.count("SWATH") == 2
    props = bpy.context.scene.spectral_brdf
    assert props.results_dir == str(out)
    assert json.loads(props.summary_json) == mine
    assert [m.samples_used for m in props.materials] == \
        [m["samples_used"] for m in mine["materials"]]
    ours = [i for i in bpy.data.images if i.name.startswith("SBRDF ")]
    assert len(ours) == 2 * len(mine["materials"]) + len(survey.swaths)
    assert all(i.packed_file is not None for i in ours)  # the .blend is self-contained
    assert {f"{LABEL_IMAGE_PREFIX}{s.name}" for s in survey.swaths} <= {i.name for i in ours}


def test_bad_survey_is_status_2_and_one_stderr_line(registration, tiny_survey, tmp_path, capsys):
    bad = tmp_path / "survey.toml"
    text = tiny_survey.read_text().replace("threshold_rad = 0.06", "threshold_rad = 2.0", 1)
    for name in ("speclib.sli", "cloud.laz", "swath-1.hdr", "swath-2.hdr", "truth/truth.json"):
        text = text.replace(f'"{name}"', f'"{tiny_survey.parent / name}"')
    bad.write_text(text)
    status = registration.cli_command(["run", str(bad), "--out", str(tmp_path / "out"),
                                       "--blend", str(tmp_path / "scene.blend")])
    err = capsys.readouterr().err
    assert status == 2
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0] == (f"blender --command spectral_brdf: error: {bad}: material 'red roof "
                        "tile': threshold_rad 2.0 is outside (0, pi/2]")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["survey.toml"]


def test_hook_refuses_a_missing_folder(registration, tiny_survey, tmp_path, tmp_path_factory):
    from spectral_brdf.core.errors import InputError
    from spectral_brdf.operators.batch import save_blend

    target = tmp_path / "no-such-folder" / "scene.blend"
    with pytest.raises(InputError, match="the folder of the .blend does not exist"):
        save_blend(tiny_survey, core_results_path(tmp_path_factory), target)
    with pytest.raises(InputError, match="must end in .blend"):
        save_blend(tiny_survey, core_results_path(tmp_path_factory), tmp_path / "scene.txt")
    assert list(tmp_path.iterdir()) == []
