# SPDX-License-Identifier: GPL-3.0-or-later
"""Fixes found when the artist flow was tried as a new user would (issue 9, item 6): Build
Materials never assigns to the survey's own objects, and built materials survive saving (they
are assets)."""

from __future__ import annotations

import bpy
from test_pipeline_ops import tiny_survey_path
from test_shading import results, run  # noqa: F401  (the session fixture)


def test_build_never_assigns_to_the_survey_objects(addon, results, tmp_path_factory):  # noqa: F811
    """After Import Survey everything it made is selectable; with all of it selected, plus one
    user object, only the user object gets the material."""
    from spectral_brdf.operators.shading import SPECTRAL_BRDF_OT_build_materials

    scene = bpy.context.scene
    assert bpy.ops.spectral_brdf.import_survey(filepath=str(tiny_survey_path(tmp_path_factory))) \
        == {"FINISHED"}
    scene.spectral_brdf.results_dir = str(results)
    survey_objects = [ob for ob in scene.objects if ob.spectral_brdf.kind != "NONE"]
    kinds = {ob.spectral_brdf.kind for ob in survey_objects}
    assert {"POINT_CLOUD", "SWATH", "SUN", "FLIGHT_LINE"} <= kinds
    for ob in survey_objects:
        ob.select_set(True)
    # the selection a fresh Load Demo leaves: the point cloud alone
    status, reports = run(SPECTRAL_BRDF_OT_build_materials)
    assert status == {"FINISHED"}
    holders = [ob for ob in survey_objects if ob.type in {"MESH", "CURVE"}]
    assert holders and not [ob for ob in holders
                            if any(s.material is not None and s.material.name.startswith(
                                "Spectral BRDF - ") for s in ob.material_slots)]
    assert "survey's own" in reports.of("INFO")[0]
    roof = bpy.data.objects.new("my roof", bpy.data.meshes.new("my roof"))
    scene.collection.objects.link(roof)
    roof.select_set(True)
    status, reports = run(SPECTRAL_BRDF_OT_build_materials)
    assert roof.active_material.name.startswith("Spectral BRDF - ")
    assert reports.of("INFO")[0].endswith("to 1 selected object(s)")
    # the preview object is never assigned either
    assert bpy.ops.spectral_brdf.preview_material(shape="PLANE", material="grass") == {"FINISHED"}
    preview = bpy.data.objects["Spectral BRDF Preview"]
    preview.select_set(True)
    run(SPECTRAL_BRDF_OT_build_materials, material="granite")
    assert preview.active_material.name == "Spectral BRDF - grass"
    assert roof.active_material.name == "Spectral BRDF - granite"


def test_built_materials_are_assets_and_survive_saving(addon, results, tmp_path):  # noqa: F811
    """No object uses them, yet they are still in the file after save and reload, as assets
    with a description."""
    from spectral_brdf.operators.shading import build_materials

    bpy.context.scene.spectral_brdf.results_dir = str(results)
    built = build_materials(bpy.context).built
    names = sorted(b.material.name for b in built)
    assert len(names) == 8
    for b in built:
        assert b.material.users == 1 or b.material.use_fake_user  # nothing but the asset holds it
        assert b.material.asset_data is not None
    path = tmp_path / "saved.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    assert not [m for m in bpy.data.materials if m.name.startswith("Spectral BRDF - ")]
    bpy.ops.wm.open_mainfile(filepath=str(path))
    again = sorted(m.name for m in bpy.data.materials if m.name.startswith("Spectral BRDF - "))
    assert again == names
    mat = bpy.data.materials[names[0]]
    assert mat.asset_data is not None
    assert "Measured spectral BRDF" in mat.asset_data.description
    assert "Spectral BRDF" in mat.asset_data.tags
    # the group node still has its node group (the asset keeps its dependencies)
    assert mat.node_tree.nodes["Spectral BRDF"].node_tree.name == names[0]
