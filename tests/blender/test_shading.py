# SPDX-License-Identifier: GPL-3.0-or-later
"""The Shading operators and node groups on the tiny demo's results (no rendering here:
tests/blender/test_shading_render.py checks the pixels).

Built from a private copy of the core's results folder of the tiny survey (the build writes
each material's shading atlas into it).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import bpy
import numpy as np
import pytest
from test_pipeline_ops import Reports, core_results_path, data_counts
from test_panels import draw

GROUP_SOCKETS = [("INPUT", "Mode", "NodeSocketInt"), ("INPUT", "Band", "NodeSocketFloat"),
                 ("INPUT", "Exposure", "NodeSocketFloat"), ("INPUT", "Fill Tint", "NodeSocketColor"),
                 ("OUTPUT", "Shader", "NodeSocketShader")]


@pytest.fixture(scope="session")
def results(tmp_path_factory) -> Path:
    """A copy of the tiny demo's results folder (``spectral-brdf run``)."""
    out = tmp_path_factory.getbasetemp() / "shading-results"
    if not (out / "summary.json").is_file():
        shutil.copytree(core_results_path(tmp_path_factory), out)
    return out


@pytest.fixture
def scene_with_results(addon, results):
    scene = bpy.context.scene
    scene.spectral_brdf.results_dir = str(results)
    light = bpy.data.lights.new("Sun morning", "SUN")
    sun = bpy.data.objects.new("Sun morning", light)
    scene.collection.objects.link(sun)
    return scene


def run(operator_cls, **props):
    """Run an operator's execute() with a stand-in ``self`` that records its reports."""
    reports = Reports()
    module, _, name = operator_cls.bl_idname.partition(".")
    rna = getattr(getattr(bpy.ops, module), name).get_rna_type().properties
    values = {k: rna[k].default for k in rna.keys() if k != "rna_type"}
    values.update(props)
    fake = SimpleNamespace(report=reports, **values)
    status = operator_cls.execute(fake, bpy.context)
    return status, reports


def summary_materials(results):
    return json.loads((results / "summary.json").read_text())["materials"]


def test_build_makes_a_material_and_a_group_per_acquired_material(scene_with_results, results):
    from spectral_brdf.core.atlas import ATLAS_NAME, read_atlas_exr
    from spectral_brdf.operators import shader_nodes
    from spectral_brdf.operators.shading import build_materials, material_fit

    result = build_materials(bpy.context)
    entries = [m for m in summary_materials(results) if m["samples_used"] > 0]
    assert [b.name for b in result.built] == [m["name"] for m in entries]
    assert len(entries) == 8
    for entry in entries:
        name = entry["name"]
        group = bpy.data.node_groups[f"Spectral BRDF - {name}"]
        sockets = [(s.in_out, s.name, s.socket_type) for s in group.interface.items_tree]
        assert sorted(sockets) == sorted(GROUP_SOCKETS)
        mat = bpy.data.materials[f"Spectral BRDF - {name}"]
        node = shader_nodes.group_node(mat)
        assert node.node_tree == group
        out = mat.node_tree.get_output_node("ALL")
        assert out.inputs["Surface"].links[0].from_node == node
        # The Fitted mode: the fit's Principled settings, single-scatter GGX
        fit = material_fit(results / "materials" / entry["slug"])
        expected = shader_nodes.fitted_shading(fit.model, fit.wavelengths_nm)
        p = group.nodes["Fitted"]
        assert p.distribution == "GGX"
        np.testing.assert_allclose(p.inputs["Base Color"].default_value[:3], expected.base_colour,
                                   rtol=1e-6)
        for key, value in (("Metallic", expected.metallic), ("Roughness", expected.roughness),
                           ("IOR", expected.ior), ("Specular IOR Level", expected.specular_ior_level)):
            assert p.inputs[key].default_value == pytest.approx(value, rel=1e-6), key
        np.testing.assert_allclose(group.nodes["Albedo"].inputs["Color"].default_value[:3],
                                   expected.albedo_colour, rtol=1e-6)
        # The atlas: written next to the table, loaded as raw float data
        path = results / "materials" / entry["slug"] / ATLAS_NAME
        atlas = read_atlas_exr(path)
        img = group.nodes["Atlas"].image
        assert img.name == f"Spectral BRDF Atlas - {entry['slug']}"
        assert Path(bpy.path.abspath(img.filepath)) == path
        assert tuple(img.size) == (atlas.layout.width_px, atlas.layout.height_px)
        assert (img.colorspace_settings.name, img.alpha_mode) == ("Non-Color", "CHANNEL_PACKED")
        assert img.use_half_precision is False
        assert group.nodes["Atlas"].interpolation == "Closest"
        assert group.nodes["Sun"].node_tree.name == shader_nodes.SUN_GROUP
        assert group.interface.items_tree["Band"].default_value == pytest.approx(
            json.loads((results / "summary.json").read_text())["bands"]["report_band_nm"])


def test_sun_group_is_driven_by_the_scene_sun(scene_with_results):
    from spectral_brdf.operators import shader_nodes
    from spectral_brdf.operators.shading import build_materials

    sun = scene_with_results.objects["Sun morning"]
    build_materials(bpy.context)
    ng = bpy.data.node_groups[shader_nodes.SUN_GROUP]
    assert shader_nodes.sun_target(ng) == sun
    drivers = {fc.data_path: fc.driver for fc in ng.animation_data.drivers}
    assert len(drivers) == 4
    for fc_path, driver in drivers.items():
        assert driver.type == "AVERAGE" and driver.is_valid, fc_path
        var = driver.variables[0]
        if var.type == "TRANSFORMS":
            assert (var.targets[0].id, var.targets[0].transform_space) == (sun, "WORLD_SPACE")
        else:
            assert (var.targets[0].id, var.targets[0].data_path) == (sun.data, "energy")
    # evaluated values follow the lamp (the depsgraph holds the groups of used materials)
    ob = bpy.data.objects.new("roof", bpy.data.meshes.new("roof"))
    ob.data.materials.append(bpy.data.materials["Spectral BRDF - grass"])
    scene_with_results.collection.objects.link(ob)
    sun.rotation_euler = (0.3, -0.2, 1.1)
    sun.data.energy = 2.75
    dg = bpy.context.evaluated_depsgraph_get()
    dg.update()
    ev = ng.evaluated_get(dg)
    np.testing.assert_allclose([s.default_value for s in ev.nodes["Sun rotation"].inputs],
                               (0.3, -0.2, 1.1), rtol=1e-6)
    assert ev.nodes["Sun strength"].outputs[0].default_value == pytest.approx(2.75)


def test_rebuild_is_idempotent_and_keeps_the_mode(scene_with_results):
    from spectral_brdf.operators import shader_nodes
    from spectral_brdf.operators.shading import build_materials

    build_materials(bpy.context)
    first = data_counts()
    mat = bpy.data.materials["Spectral BRDF - grass"]
    shader_nodes.group_node(mat).inputs["Mode"].default_value = 2
    shader_nodes.group_node(mat).inputs["Band"].default_value = 800.0
    build_materials(bpy.context)
    assert data_counts() == first
    names = [b.name for coll in (bpy.data.materials, bpy.data.node_groups, bpy.data.images)
             for b in coll]
    assert not [n for n in names if ".0" in n]
    assert bpy.data.materials["Spectral BRDF - grass"] == mat
    node = shader_nodes.group_node(mat)
    assert node.inputs["Mode"].default_value == 2
    assert node.inputs["Band"].default_value == pytest.approx(800.0)


def test_build_assigns_to_the_selected_objects(scene_with_results):
    from spectral_brdf.operators.shading import SPECTRAL_BRDF_OT_build_materials

    scene = scene_with_results
    props = scene.spectral_brdf
    item = props.materials.add()
    item.name = "metal roof"
    props.active_material_index = 0
    meshes = []
    for k in range(2):
        ob = bpy.data.objects.new(f"roof {k}", bpy.data.meshes.new(f"roof {k}"))
        scene.collection.objects.link(ob)
        ob.select_set(True)
        meshes.append(ob)
    scene.objects["Sun morning"].select_set(True)  # a lamp cannot hold a material
    status, reports = run(SPECTRAL_BRDF_OT_build_materials)
    assert status == {"FINISHED"}
    assert [ob.active_material.name for ob in meshes] == ["Spectral BRDF - metal roof"] * 2
    assert reports.of("INFO") == ["Built 8 materials; assigned 'Spectral BRDF - metal roof' to "
                                  "2 selected object(s)"]
    status, reports = run(SPECTRAL_BRDF_OT_build_materials, material="granite")
    assert [ob.active_material.name for ob in meshes] == ["Spectral BRDF - granite"] * 2
    assert [len(ob.material_slots) for ob in meshes] == [1, 1]  # replaced, not appended


def test_build_with_nothing_selected_says_so(scene_with_results):
    from spectral_brdf.operators.shading import SPECTRAL_BRDF_OT_build_materials

    for ob in scene_with_results.objects:
        ob.select_set(False)
    status, reports = run(SPECTRAL_BRDF_OT_build_materials)
    assert status == {"FINISHED"}
    assert reports.of("INFO") == ["Built 8 materials; no object selected, so none was assigned "
                                  "(select objects and build again, or use the material slots)"]


def test_building_before_any_brdf_is_reported(addon):
    assert bpy.context.scene.spectral_brdf.results_dir == ""
    with pytest.raises(RuntimeError, match="No BRDF results yet: run Measure BRDFs first"):
        bpy.ops.spectral_brdf.build_materials()
    assert not [m for m in bpy.data.materials if m.name.startswith("Spectral BRDF")]


def test_an_older_results_layout_is_reported(addon, results, tmp_path):
    old = tmp_path / "old-results"
    shutil.copytree(results, old)
    summary = json.loads((old / "summary.json").read_text())
    del summary["layout_version"]
    (old / "summary.json").write_text(json.dumps(summary))
    bpy.context.scene.spectral_brdf.results_dir = str(old)
    with pytest.raises(RuntimeError) as err:
        bpy.ops.spectral_brdf.build_materials()
    text = str(err.value).strip()
    assert text == (f"Error: {old}: was written by an older version of spectral-brdf (summary.json "
                    "has no layout_version); run the survey again")
    assert "Traceback" not in text


def test_a_material_with_too_few_samples_falls_back_to_lambertian(addon, results, tmp_path):
    from spectral_brdf.core.results import read_material_brdf
    from spectral_brdf.operators.shading import SPECTRAL_BRDF_OT_build_materials

    sparse = tmp_path / "sparse-results"
    shutil.copytree(results, sparse)
    (sparse / "materials" / "grass" / "fit.json").unlink(missing_ok=True)
    table = read_material_brdf(sparse / "materials" / "grass")
    keep = np.zeros(table["count"].shape, dtype=bool)
    keep.flat[np.argsort(table["count"], axis=None)[-5:]] = True  # the 5 best cells only
    for key in ("count", "trimmed_count"):
        if key in table:
            table[key] = np.where(keep, table[key], 0)
    for key in ("mean", "std", "trimmed_mean", "trimmed_std"):
        if key in table:
            table[key] = np.where(keep[..., None], table[key], np.nan).astype(np.float32)
    np.savez_compressed(sparse / "materials" / "grass" / "brdf.npz", **table)
    bpy.context.scene.spectral_brdf.results_dir = str(sparse)
    status, reports = run(SPECTRAL_BRDF_OT_build_materials)
    assert status == {"FINISHED"}
    warnings = [m for m in reports.of("WARNING") if m.startswith("grass:")]
    assert len(warnings) == 1
    assert warnings[0].startswith("grass: too few samples to fit; the Fitted mode shows a "
                                  "Lambertian (only 5 cells")
    p = bpy.data.node_groups["Spectral BRDF - grass"].nodes["Fitted"]
    assert (p.inputs["Metallic"].default_value, p.inputs["Specular IOR Level"].default_value) == (0, 0)
    assert bpy.data.node_groups["Spectral BRDF - grass"]["spectral_brdf_model"] == "lambertian"


def test_rpv_has_no_principled_equivalent():
    from spectral_brdf.core.brdf_models import RPV
    from spectral_brdf.operators.shader_nodes import fitted_shading

    with pytest.raises(ValueError, match="no Principled BSDF equivalent of a RPV model"):
        fitted_shading(RPV([0.2, 0.3], 0.8, -0.1, 0.7), [500.0, 600.0])


def test_principled_ior_gives_the_fitted_f0():
    from spectral_brdf.core.brdf_models import DiffuseGGX
    from spectral_brdf.operators.shader_nodes import fitted_shading

    for f0 in (0.02, 0.04, 0.25):
        s = fitted_shading(DiffuseGGX([0.3, 0.3], 0.5, f0, 0.0), [500.0, 600.0])
        assert ((s.ior - 1) / (s.ior + 1)) ** 2 == pytest.approx(f0)  # Cycles' F0_from_ior
        assert s.specular_ior_level == 0.5
    s = fitted_shading(DiffuseGGX([0.3, 0.3], 0.5, 0.0, 0.0), [500.0, 600.0])
    assert s.specular_ior_level == 0.0


def test_preview_makes_a_lit_object_and_reuses_it(addon, results):
    from mathutils import Vector

    from spectral_brdf.core.solar import sun_vector
    from spectral_brdf.operators import shader_nodes

    scene = bpy.context.scene
    scene.spectral_brdf.results_dir = str(results)
    scene.cursor.location = (3.0, -2.0, 1.0)
    assert bpy.ops.spectral_brdf.preview_material(shape="SPHERE", material="ceramic tile",
                                                  mode="MEASURED") == {"FINISHED"}
    ob = bpy.data.objects["Spectral BRDF Preview"]
    assert ob.spectral_brdf.kind == "PREVIEW" and tuple(ob.location) == (3.0, -2.0, 1.0)
    assert ob.active_material.name == "Spectral BRDF - ceramic tile"
    assert len(ob.data.polygons) > 1000 and ob.data.polygons[0].use_smooth
    assert shader_nodes.group_node(ob.active_material).inputs["Mode"].default_value == 1
    sun = bpy.data.objects["Spectral BRDF Preview Sun"]
    flight = json.loads((results / "summary.json").read_text())["flights"][0]
    w_i = sun_vector(flight["sun_elevation_deg"], flight["sun_azimuth_deg"])
    z_axis = sun.matrix_world.to_3x3() @ Vector((0.0, 0.0, 1.0))
    np.testing.assert_allclose(tuple(z_axis), w_i, atol=1e-6)
    assert shader_nodes.sun_target(bpy.data.node_groups[shader_nodes.SUN_GROUP]) == sun
    before = data_counts()
    assert bpy.ops.spectral_brdf.preview_material(shape="PLANE", material="ceramic tile") == {"FINISHED"}
    after = data_counts()
    assert after["objects"] == before["objects"]
    assert len(ob.data.polygons) == 1 and ob.data.name == "Spectral BRDF Preview plane"
    assert shader_nodes.group_node(ob.active_material).inputs["Mode"].default_value == 1  # kept


def test_preview_before_any_brdf_is_reported(addon):
    with pytest.raises(RuntimeError, match="No BRDF results yet: run Measure BRDFs first"):
        bpy.ops.spectral_brdf.preview_material()
    assert bpy.data.objects.get("Spectral BRDF Preview") is None


def test_operators_have_tooltips_and_undo(registration):
    assert "SPECTRAL_BRDF_PT_shading" in [c.__name__ for c in registration.CLASSES]
    assert bpy.types.SPECTRAL_BRDF_PT_shading.__module__.endswith("panels.shading")
    for op in ("build_materials", "preview_material"):
        cls = getattr(bpy.types, f"SPECTRAL_BRDF_OT_{op}")
        tooltip = getattr(bpy.ops.spectral_brdf, op).get_rna_type().description
        assert 20 < len(tooltip) < 250 and "\n" not in tooltip and not tooltip.endswith("."), op
        assert "UNDO" in cls.bl_options


def test_shading_panel_draws_before_and_after_building(scene_with_results, results):
    scene = scene_with_results
    scene.spectral_brdf.results_dir = ""
    log = draw("SPECTRAL_BRDF_PT_shading", bpy.context)
    assert ("label", "Measure the BRDFs first") in log
    assert ("operator", "spectral_brdf.build_materials") in log
    assert ("set", "shape", "PLANE") in log and ("set", "shape", "SPHERE") in log
    assert ("label", "Active object: no Spectral BRDF material") in log

    from spectral_brdf.operators.shading import build_materials

    scene.spectral_brdf.results_dir = str(results)
    build_materials(bpy.context)
    ob = bpy.data.objects.new("roof", bpy.data.meshes.new("roof"))
    scene.collection.objects.link(ob)
    ob.data.materials.append(bpy.data.materials["Spectral BRDF - metal roof"])
    bpy.context.view_layer.objects.active = ob
    log = draw("SPECTRAL_BRDF_PT_shading", bpy.context)
    assert ("label", "Spectral BRDF - metal roof") in log
    assert [e for e in log if e[0] == "prop"] == [("prop", "NodeSocketInt", "default_value"),
                                                  ("prop", "NodeSocketFloat", "default_value"),
                                                  ("prop", "NodeSocketFloat", "default_value"),
                                                  ("prop", "NodeSocketColor", "default_value")]
