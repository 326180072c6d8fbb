# SPDX-License-Identifier: GPL-3.0-or-later
"""The BRDF lobe viewer (spectral_brdf.show_lobes) on the tiny demo's results: the evaluated
vertex radii against brdf.npz for the band, the luminance and the log radius, driven by the
scene's settings; the colours; the selector; re-runs; and one headless Cycles render kept in
tests/artifacts/lobes.png (gitignored)."""

from __future__ import annotations

import math
from pathlib import Path

import bpy
import numpy as np
import pytest
from test_shading import results  # noqa: F401  (the session fixture)

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
MATERIAL = "red roof tile"


def lobe_objects():
    return sorted((ob for ob in bpy.data.objects if "spectral_brdf_lobes" in ob),
                  key=lambda ob: ob["spectral_brdf_lobes"])


def evaluated(ob):
    """(positions (V, 3) in the object's frame, point attributes) after the modifier."""
    from spectral_brdf.operators.mesh_data import get_point_attribute

    dg = bpy.context.evaluated_depsgraph_get()
    ev = ob.evaluated_get(dg)
    mesh = ev.to_mesh()
    try:
        co = np.empty(len(mesh.vertices) * 3, np.float32)
        mesh.vertices.foreach_get("co", co)
        attrs = {name: get_point_attribute(mesh, name) for name in
                 ("sbrdf_lobe", "sbrdf_measured", "sbrdf_lobe_colour")} if len(mesh.vertices) else {}
        return co.reshape(-1, 3).astype(np.float64), attrs
    finally:
        ev.to_mesh_clear()


def modifier_input(ob, name):
    from spectral_brdf.operators.lobes import LOBE_MODIFIER
    from spectral_brdf.operators.node_groups import input_identifier

    mod = ob.modifiers[LOBE_MODIFIER]
    return mod[input_identifier(mod.node_group, name)]


@pytest.fixture
def shown(addon, results):  # noqa: F811
    from spectral_brdf.core.results import read_material_brdf

    scene = bpy.context.scene
    scene.spectral_brdf.results_dir = str(results)
    scene.spectral_brdf.lobe_band_nm = 661.0
    assert bpy.ops.spectral_brdf.show_lobes(material=MATERIAL) == {"FINISHED"}
    slug = MATERIAL.replace(" ", "-")
    return {"scene": scene, "table": read_material_brdf(results / "materials" / slug)}


def _cells(table, i):
    T, P = table["count"].shape[1:]
    ok = table["count"][i].reshape(-1) > 0
    return ok, table["mean"][i].reshape(T * P, -1).astype(np.float64)


def test_one_lobe_per_incident_range_with_the_table_radii(shown):
    table, scene = shown["table"], shown["scene"]
    wl = table["wavelengths_nm"]
    ranges = [i for i in range(table["count"].shape[0]) if table["count"][i].sum() > 0]
    obs = lobe_objects()
    assert [ob["spectral_brdf_lobes"] for ob in obs] == ranges and len(ranges) >= 2
    edges = table["theta_i_edges_deg"]
    assert [ob.name for ob in obs] == [f"SBRDF Lobe {MATERIAL} {edges[i]:g}-{edges[i + 1]:g}°"
                                       for i in ranges]
    assert all(ob.spectral_brdf.kind == "LOBES" for ob in obs)
    np.testing.assert_allclose(np.diff(wl), np.diff(wl)[0], rtol=1e-4)  # uniform: exact bands
    top = max(float(table["mean"][table["count"] > 0].max()), 0.0)
    checked = 0
    for band_nm in (661.0, float(wl[10]), float(wl[-3]) + 0.4 * (wl[1] - wl[0])):
        scene.spectral_brdf.lobe_band_nm = band_nm  # the slider: drivers, no recomputation
        k = int(np.argmin(np.abs(wl - band_nm)))
        for ob, i in zip(obs, ranges):
            ok, cells = _cells(table, i)
            pos, attrs = evaluated(ob)
            n = ok.size
            r = np.linalg.norm(pos[:n], axis=1)
            scale = modifier_input(ob, "Scale (m sr)")
            assert 0 < scale <= 1.0 / top * (1 + 1e-6)  # the largest value is at most 1 m
            np.testing.assert_allclose(r[ok], scale * cells[ok, k], rtol=1e-5, atol=1e-7)
            np.testing.assert_array_equal(attrs["sbrdf_measured"][:n], ok)
            checked += int(ok.sum())
    assert checked >= 3 * 9  # red roof tile: 9 measured cells


def test_luminance_and_log_radius(shown):
    from spectral_brdf.core.lobes import luminance

    table, props = shown["table"], shown["scene"].spectral_brdf
    wl = table["wavelengths_nm"]
    ob = lobe_objects()[0]
    i = ob["spectral_brdf_lobes"]
    ok, cells = _cells(table, i)
    scale = modifier_input(ob, "Scale (m sr)")
    props.lobe_luminance = True
    r = np.linalg.norm(evaluated(ob)[0][:ok.size], axis=1)
    np.testing.assert_allclose(r[ok], scale * luminance(cells[ok], wl), rtol=1e-5)
    props.lobe_log = True
    floor, per_decade = modifier_input(ob, "Log Floor (1/sr)"), modifier_input(ob, "Log Scale (m)")
    assert per_decade == pytest.approx(1.0 / 3.0, rel=1e-6)
    r = np.linalg.norm(evaluated(ob)[0][:ok.size], axis=1)
    expected = per_decade * np.maximum(np.log10(luminance(cells[ok], wl) / floor), 0.0)
    np.testing.assert_allclose(r[ok], expected, rtol=1e-4, atol=1e-6)
    props.lobe_luminance = props.lobe_log = False
    k = int(np.argmin(np.abs(wl - 661.0)))
    r = np.linalg.norm(evaluated(ob)[0][:ok.size], axis=1)
    np.testing.assert_allclose(r[ok], scale * cells[ok, k], rtol=1e-5)


def test_colours_are_the_colormap_and_empty_cells_grey(shown):
    from spectral_brdf.core.lobes import EMPTY_GREY, colormap

    ob = lobe_objects()[0]
    pos, attrs = evaluated(ob)
    lobe = attrs["sbrdf_lobe"]
    measured = attrs["sbrdf_measured"] & lobe
    empty = lobe & ~attrs["sbrdf_measured"]
    assert measured.sum() >= 3 and empty.sum() > 100
    colour = attrs["sbrdf_lobe_colour"][:, :3]
    r = np.linalg.norm(pos, axis=1)
    np.testing.assert_allclose(colour[measured], colormap(r[measured] / 1.0), atol=2e-3)
    np.testing.assert_allclose(colour[empty], np.broadcast_to(EMPTY_GREY, (int(empty.sum()), 3)))
    # empty cells are drawn (the fit's value), with faces: the lobe is a closed-looking shell
    assert np.all(r[empty] > 0)


def test_arrows_show_the_incident_and_mirror_directions(shown):
    import json

    ob = lobe_objects()[0]
    pos, attrs = evaluated(ob)
    arrows = pos[~attrs["sbrdf_lobe"]]
    theta_i = json.loads(ob.spectral_brdf.metadata_json)["theta_i_deg"]
    lo, hi = json.loads(ob.spectral_brdf.metadata_json)["theta_i_range_deg"]
    assert lo <= theta_i <= hi
    t = math.radians(theta_i)
    for direction in ((math.sin(t), 0.0, math.cos(t)), (-math.sin(t), 0.0, math.cos(t))):
        tip = arrows[np.argmax(arrows @ np.array(direction))]
        np.testing.assert_allclose(tip, 1.15 * np.array(direction), atol=1e-5)


def test_incident_range_selector_shows_one_lobe(shown):
    props = shown["scene"].spectral_brdf
    obs = lobe_objects()
    props.lobe_theta_i_range = obs[1]["spectral_brdf_lobes"]
    assert [len(evaluated(ob)[0]) > 0 for ob in obs] == [k == 1 for k in range(len(obs))]
    props.lobe_theta_i_range = -1
    assert all(len(evaluated(ob)[0]) > 0 for ob in obs)


def test_rerun_replaces_and_sits_beside_the_preview(shown):
    from test_pipeline_ops import data_counts

    first = data_counts()
    assert bpy.ops.spectral_brdf.show_lobes(material=MATERIAL) == {"FINISHED"}
    assert data_counts() == first
    assert bpy.ops.spectral_brdf.preview_material(shape="SPHERE", material=MATERIAL) == {"FINISHED"}
    preview = bpy.data.objects["Spectral BRDF Preview"]
    sun = next(ob for ob in bpy.data.objects if ob.type == "LIGHT")
    assert bpy.ops.spectral_brdf.show_lobes() == {"FINISHED"}  # the active list row / first
    assert bpy.ops.spectral_brdf.show_lobes(material="granite") == {"FINISHED"}
    obs = lobe_objects()
    assert obs and all(ob.spectral_brdf.name_in_survey == "granite" for ob in obs)
    names = [b.name for coll in (bpy.data.objects, bpy.data.meshes, bpy.data.materials,
                                 bpy.data.node_groups, bpy.data.collections) for b in coll]
    assert not [n for n in names if ".0" in n]
    first_lobe = obs[0]
    assert (first_lobe.location - preview.location).length == pytest.approx(2.6, abs=1e-4)
    w_i = np.array(sun.matrix_world.col[2][:3])
    x_axis = np.array(first_lobe.matrix_world.col[0][:3])
    np.testing.assert_allclose(x_axis[:2] / np.linalg.norm(x_axis[:2]),
                               w_i[:2] / np.linalg.norm(w_i[:2]), atol=1e-5)
    # Build Materials never gives the lobes a Spectral BRDF material
    for ob in obs:
        ob.select_set(True)
    assert bpy.ops.spectral_brdf.build_materials() == {"FINISHED"}
    assert all(ob.active_material.name == "Spectral BRDF Lobe" for ob in obs)


def test_show_lobes_reports_mistakes(addon, results):  # noqa: F811
    with pytest.raises(RuntimeError, match="No BRDF results yet: run Measure BRDFs first"):
        bpy.ops.spectral_brdf.show_lobes()
    bpy.context.scene.spectral_brdf.results_dir = str(results)
    with pytest.raises(RuntimeError, match="no acquired material 'marble' among"):
        bpy.ops.spectral_brdf.show_lobes(material="marble")
    assert not lobe_objects()


def test_lobes_render_headless(shown):
    """One Cycles CPU render of the lobes (the artifact tests/artifacts/lobes.png): lobe
    pixels in the colormap's colours over a black background."""
    from mathutils import Vector

    scene = shown["scene"]
    assert bpy.ops.spectral_brdf.show_lobes(material="vegetation") == {"FINISHED"}  # 156 cells
    scene.spectral_brdf.lobe_band_nm = 800.0  # near infrared: vegetation is bright (red: dark)
    obs = lobe_objects()
    centre = sum((ob.location for ob in obs), Vector()) / len(obs)
    cam_data = bpy.data.cameras.new("lobe camera")
    cam_data.type, cam_data.ortho_scale = "ORTHO", 2.6 * len(obs)
    cam = bpy.data.objects.new("lobe camera", cam_data)
    scene.collection.objects.link(cam)
    view = Vector((0.0, -1.0, 0.8)).normalized()
    cam.location = centre + Vector((0.0, 0.0, 0.4)) + 20.0 * view
    cam.rotation_mode = "QUATERNION"
    cam.rotation_quaternion = (-view).to_track_quat("-Z", "Y")
    scene.camera = cam
    light = bpy.data.lights.new("lobe light", "SUN")
    light.energy = 2.0
    lamp = bpy.data.objects.new("lobe light", light)
    lamp.rotation_euler = (0.6, 0.0, 0.4)
    scene.collection.objects.link(lamp)
    world = bpy.data.worlds.new("black")
    scene.world = world
    world.color = (0.0, 0.0, 0.0)
    if world.node_tree is not None:
        for node in world.node_tree.nodes:
            if node.type == "BACKGROUND":
                node.inputs["Strength"].default_value = 0.0
    r = scene.render
    r.engine = "CYCLES"
    r.resolution_x, r.resolution_y, r.resolution_percentage = 480, 160, 100
    r.threads_mode, r.threads = "FIXED", 2
    r.image_settings.file_format = "PNG"
    r.image_settings.color_mode = "RGB"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 8
    scene.cycles.use_denoising = False
    scene.view_settings.view_transform = "Standard"
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / "lobes.png"
    r.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    from PIL import Image

    px = np.asarray(Image.open(path).convert("RGB"), dtype=np.float64) / 255.0
    lit = px.max(axis=-1) > 0.05
    assert 0.02 < lit.mean() < 0.8, lit.mean()
    # viridis is never red-dominant; the arrows are orange (red) or blue, the empty cells grey
    colours = px[lit]
    greenish = (colours[:, 1] > colours[:, 0]) & (colours[:, 1] > 0.1)
    assert greenish.sum() > 50
