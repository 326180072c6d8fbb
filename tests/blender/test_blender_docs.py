# SPDX-License-Identifier: GPL-3.0-or-later
"""The artists' documentation against the code: README.md's panel walk-through and script
calls, and docs/BLENDER.md's operator table, name only buttons, operators and parameters that
exist."""

from __future__ import annotations

import re
from pathlib import Path

import bpy
import pytest
from test_panels import SUB_PANELS, draw
from test_pipeline_ops import core_results_path, tiny_survey_path

REPO_ROOT = Path(__file__).resolve().parents[2]
README = (REPO_ROOT / "README.md").read_text(encoding="utf-8")
BLENDER_MD = (REPO_ROOT / "docs" / "BLENDER.md").read_text(encoding="utf-8")


def _operator_properties(name: str) -> set[str]:
    op = getattr(bpy.ops.spectral_brdf, name)
    op.idname()  # raises if there is no such operator
    return set(op.get_rna_type().properties.keys()) - {"rna_type"}


def _panel_walkthrough() -> list[str]:
    """The numbered items under "The panel, in the order of the work"."""
    block = README.split("**The panel, in the order of the work:**", 1)[1].split("\n\n")[1]
    return re.split(r"\n(?=\d\. )", block.strip())


def test_readme_walks_through_the_sub_panels_in_order(registration):
    labels = [getattr(bpy.types, name).bl_label for name in SUB_PANELS]
    named = [re.match(r"\d\. \*([^*]+)\*:", item).group(1) for item in _panel_walkthrough()]
    assert named == labels == ["Survey", "Materials", "Segmentation", "Geometry", "BRDF",
                               "Shading", "Export"]


def test_readme_buttons_are_drawn_by_their_panels(registration, tmp_path_factory):
    from spectral_brdf.operators.pipeline_ops import attach_results

    survey = tiny_survey_path(tmp_path_factory)
    assert bpy.ops.spectral_brdf.import_survey(filepath=str(survey)) == {"FINISHED"}
    attach_results(bpy.context, core_results_path(tmp_path_factory))
    for name, item in zip(SUB_PANELS, _panel_walkthrough(), strict=True):
        log = draw(name, bpy.context)
        buttons = [e[1] for e in log if e[0] == "button"]
        props = {e[2] for e in log if e[0] == "prop"}
        for bold in re.findall(r"\*\*([^*]+)\*\*", item):
            assert any(b.startswith(bold) for b in buttons), (name, bold, buttons)
        for italic in re.findall(r"(?<!\*)\*([A-Z][^*]+)\*(?!\*)", item)[1:]:  # after the title
            rna = bpy.context.scene.spectral_brdf.bl_rna.properties
            texts = {rna[p].name for p in props if p in rna}
            assert italic in texts, (name, italic, texts)


def test_readme_script_calls_name_real_operators_and_parameters(registration):
    scripts = README.split("**Scripts.**", 1)[1].split("\n\n")[0]
    calls = re.findall(r"`(?:bpy\.ops\.spectral_brdf\.)?(\w+)\(([^`]*)\)`", scripts)
    assert len(calls) == 8
    for name, args in calls:
        used = set(re.findall(r"(\w+)=", args))
        assert used <= _operator_properties(name), (name, used)


def test_blender_md_table_lists_every_operator_with_its_parameters(registration):
    table = [line for line in BLENDER_MD.splitlines() if line.startswith("| `spectral_brdf.")]
    documented = set()
    for line in table:
        ops_cell, params_cell = line.split("|")[1:3]
        names = [n.split(".")[-1] for n in re.findall(r"`([\w.]+)`", ops_cell)]
        known = set().union(*(_operator_properties(n) for n in names))
        for param in re.findall(r"`(\w+)`", params_cell):
            assert param in known, (names, param)
        documented |= set(names)
    registered = {cls.bl_idname.split(".")[1] for cls in registration.CLASSES
                  if getattr(cls, "bl_idname", "").startswith("spectral_brdf.")}
    assert documented == registered


@pytest.mark.parametrize("key", ["materials", "band_min_nm", "band_max_nm", "knn",
                                 "theta_i_edges_deg", "theta_o_bins", "phi_o_bins",
                                 "report_band_nm", "sky", "show_normals_colour",
                                 "auto_candidates",
                                 "survey_path", "origin_m", "results_dir", "summary_json",
                                 "lobe_band_nm", "lobe_luminance", "lobe_log",
                                 "lobe_theta_i_range"])
def test_blender_md_settings_exist(registration, key):
    assert f"`{key}`" in BLENDER_MD
    assert key in bpy.context.scene.spectral_brdf.bl_rna.properties.keys()
