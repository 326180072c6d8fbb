# SPDX-License-Identifier: GPL-3.0-or-later
"""spectral_brdf.import_survey on the tiny synthetic demo survey: collection contents, sun,
flight lines, swath placement, materials, re-import, failures, .blend size."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import bpy
import numpy as np
import pytest
import tomli_w

from spectral_brdf.core.io.cube import open_cube
from spectral_brdf.core.io.pointcloud import read_point_cloud
from spectral_brdf.core.io.survey import load_survey
from spectral_brdf.blender_properties import object_metadata

STEP_M = 0.02  # importers.SWATH_STACK_STEP_M: each further swath plane 2 cm higher


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    """survey.toml of the tiny demo (seed 0), generated once per session (the same folder as
    the other Blender test modules use)."""
    from spectral_brdf.core.synthetic.config import SurveyConfig
    from spectral_brdf.core.synthetic.generate import generate_survey

    folder = tmp_path_factory.getbasetemp() / "demo-parent" / "tiny-seed0"
    if not (folder / "survey.toml").is_file():
        generate_survey(folder, SurveyConfig.preset("tiny", seed=0))
    return folder / "survey.toml"


def _import(path):
    return bpy.ops.spectral_brdf.import_survey(filepath=str(path))


def _data_counts() -> dict:
    return {name: len(getattr(bpy.data, name)) for name in (
        "objects", "meshes", "curves", "lights", "images", "materials", "node_groups", "collections")}


def _variant(demo: Path, tmp_path: Path, edit) -> Path:
    """A copy of the demo survey in tmp_path (paths made absolute), changed by ``edit(doc)``."""
    doc = tomllib.loads(demo.read_text())
    base = demo.parent
    doc["point_cloud"]["path"] = str(base / doc["point_cloud"]["path"])
    doc["truth"]["path"] = str(base / doc["truth"]["path"])
    for flight in doc["flight"]:
        for sw in flight["swath"]:
            sw["path"] = str(base / sw["path"])
    for m in doc["material"]:
        m["reference"]["library"] = str(base / m["reference"]["library"])
    edit(doc)
    out = tmp_path / "survey.toml"
    out.write_text(tomli_w.dumps(doc))
    return out


def _srgb_to_linear(c):
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def test_collection_holds_cloud_swaths_sun_and_flight_lines(addon, demo):
    survey = load_survey(demo)
    assert _import(demo) == {"FINISHED"}
    [coll] = [c for c in bpy.data.collections]
    assert coll.name == survey.name == "synthetic campus (tiny, seed 0)"
    assert coll.name in bpy.context.scene.collection.children
    kinds = sorted((ob.spectral_brdf.kind, ob.name) for ob in coll.objects)
    assert kinds == [("FLIGHT_LINE", "Flight line swath-1"), ("FLIGHT_LINE", "Flight line swath-2"),
                     ("POINT_CLOUD", "cloud"), ("SUN", "Sun morning"),
                     ("SWATH", "swath-1"), ("SWATH", "swath-2")]
    cloud = bpy.data.objects["cloud"]
    assert len(cloud.data.vertices) == read_point_cloud(survey.point_cloud.path).count == 204_800
    assert cloud.spectral_brdf.source_path == str(survey.point_cloud.path)
    s = bpy.context.scene.spectral_brdf
    assert s.survey_path == str(demo)
    world = read_point_cloud(survey.point_cloud.path)
    assert tuple(s.origin_m) == tuple(int(v) for v in np.floor(world.xyz.min(axis=0)))


def test_sun_lamp_points_along_the_survey_sun(addon, demo):
    survey = load_survey(demo)
    assert _import(demo) == {"FINISHED"}
    sun = bpy.data.objects["Sun morning"]
    assert sun.type == "LIGHT" and sun.data.type == "SUN" and not sun.hide_render
    e, a = map(math.radians, (survey.flights[0].sun.elevation_deg, survey.flights[0].sun.azimuth_deg))
    assert (math.degrees(e), math.degrees(a)) == pytest.approx((54.62, 137.51))
    w_i = np.array([math.cos(e) * math.sin(a), math.cos(e) * math.cos(a), math.sin(e)])  # DESIGN.md
    shines = np.array(sun.matrix_world.to_3x3() @ __import__("mathutils").Vector((0, 0, -1)))
    assert np.allclose(shines, -w_i, atol=1e-6)
    assert shines[2] < 0 and shines[0] < 0 and shines[1] > 0  # sun in the south-east, light to the north-west
    meta = object_metadata(sun)
    assert meta["elevation_deg"] == 54.62 and meta["azimuth_deg"] == 137.51
    assert np.allclose(meta["w_i"], w_i, atol=1e-12)


def test_flight_lines_at_flight_altitude(addon, demo):
    from spectral_brdf.operators import mesh_data

    survey = load_survey(demo)
    assert _import(demo) == {"FINISHED"}
    origin = np.array(bpy.context.scene.spectral_brdf.origin_m, dtype=np.float64)
    for sw in survey.swaths:
        ob = bpy.data.objects[f"Flight line {sw.name}"]
        assert ob.type == "CURVE" and ob.spectral_brdf.name_in_survey == sw.name
        world = mesh_data.curve_points(ob.data).astype(np.float64) + origin
        expect = np.array([[*sw.sensor.line_start_xy, sw.sensor.altitude_m],
                           [*sw.sensor.line_end_xy, sw.sensor.altitude_m]])
        assert np.abs(world - expect).max() < 0.01
        assert world[:, 2].tolist() == [550.0, 550.0]


def test_a_trajectory_becomes_a_curve_through_its_positions(addon, demo, tmp_path):
    from spectral_brdf.operators import mesh_data

    rows = np.arange(200)
    track = np.column_stack([rows, np.full(200, 601232.0) + 0.01 * rows,
                             4571420.0 - 0.1 * rows, 550.0 + 0.002 * rows])
    csv = tmp_path / "swath-1_trajectory.csv"
    csv.write_text("row,x,y,z\n" + "\n".join(f"{int(r)},{x:.3f},{y:.3f},{z:.3f}" for r, x, y, z in track))

    def trajectory(doc):
        doc["flight"][0]["swath"][0]["sensor"] = {"trajectory": str(csv)}

    assert _import(_variant(demo, tmp_path, trajectory)) == {"FINISHED"}
    origin = np.array(bpy.context.scene.spectral_brdf.origin_m, dtype=np.float64)
    ob = bpy.data.objects["Flight line swath-1"]
    world = mesh_data.curve_points(ob.data).astype(np.float64) + origin
    assert world.shape == (200, 3) and np.abs(world - track[:, 1:]).max() < 0.01
    assert object_metadata(ob)["trajectory"] == str(csv)


def test_swath_planes_match_their_map_transforms(addon, demo):
    survey = load_survey(demo)
    assert _import(demo) == {"FINISHED"}
    origin = np.array(bpy.context.scene.spectral_brdf.origin_m, dtype=np.float64)
    mean_z = read_point_cloud(survey.point_cloud.path).xyz[:, 2].mean()
    for i, sw in enumerate(survey.swaths):
        ob = bpy.data.objects[sw.name]
        cube = open_cube(sw.path)
        x, y = cube.transform.pixel_to_map(np.array([0, cube.samples, cube.samples, 0]),
                                           np.array([0, 0, cube.lines, cube.lines]))
        world = np.array([(ob.matrix_world @ v.co)[:] for v in ob.data.vertices]) + origin
        got = {(round(a, 2), round(b, 2)) for a, b in world[:, :2]}
        assert got == {(round(float(a), 2), round(float(b), 2)) for a, b in zip(x, y)}
        assert np.allclose(world[:, 2], mean_z + i * STEP_M, atol=1e-3)
        meta = object_metadata(ob)
        assert meta["transform"] == list(cube.transform.to_gdal())
        assert (meta["lines"], meta["samples"], meta["bands"]) == (200, 640, 200)
        assert meta["wavelength_range_nm"] == [440.0, 900.0]
        assert ob.spectral_brdf.name_in_survey == sw.name and ob.spectral_brdf.source_path == str(sw.path)
        img = ob.data.materials[0].node_tree.nodes["Image Texture"].image
        assert tuple(img.size) == (640, 200) and img.packed_file is not None


def test_materials_and_brdf_settings_fill_the_scene(addon, demo):
    survey = load_survey(demo)
    assert _import(demo) == {"FINISHED"}
    s = bpy.context.scene.spectral_brdf
    assert [m.name for m in s.materials] == [m.name for m in survey.materials]
    assert len(s.materials) == 8
    for item, m in zip(s.materials, survey.materials):
        assert item.threshold_rad == pytest.approx(m.threshold_rad)
        assert item.reference_kind == "LIBRARY"
        assert item.library_path == str(m.reference.library) and item.spectrum == m.reference.spectrum
        # survey colours are sRGB; the property is a linear COLOR
        assert tuple(item.display_color) == pytest.approx(tuple(_srgb_to_linear(m.display_color)), abs=1e-6)
    assert (s.band_min_nm, s.band_max_nm) == (440.0, 900.0)
    assert s.theta_i_edges_deg == "0, 20, 40, 60, 80"
    assert (s.theta_o_bins, s.phi_o_bins, s.knn) == (16, 16, 30)
    assert s.report_band_nm == pytest.approx(661.0)


def test_reimport_replaces_everything(addon, demo):
    assert _import(demo) == {"FINISHED"}
    coll = bpy.data.collections[0]
    mine = bpy.data.objects.new("my note", None)  # the user's own object in the survey collection
    coll.objects.link(mine)
    before = _data_counts()
    names = {k: sorted(x.name for x in getattr(bpy.data, k)) for k in before}
    for _ in range(2):
        assert _import(demo) == {"FINISHED"}
    assert _data_counts() == before
    assert {k: sorted(x.name for x in getattr(bpy.data, k)) for k in before} == names
    assert not [x.name for k in before for x in getattr(bpy.data, k) if ".00" in x.name]
    assert len(bpy.context.scene.spectral_brdf.materials) == 8
    assert "my note" in bpy.data.collections[0].objects  # kept


def test_a_survey_naming_a_missing_file_builds_nothing(addon, demo, tmp_path):
    assert _import(demo) == {"FINISHED"}
    before = _data_counts()
    vertices = len(bpy.data.objects["cloud"].data.vertices)

    def missing(doc):
        doc["flight"][0]["swath"][1]["path"] = str(tmp_path / "missing.hdr")

    with pytest.raises(RuntimeError, match=r"survey\.toml: .*path '.*missing\.hdr' does not exist"):
        _import(_variant(demo, tmp_path, missing))
    assert _data_counts() == before
    assert len(bpy.data.objects["cloud"].data.vertices) == vertices


def test_a_failure_while_reading_leaves_the_previous_import_intact(addon, demo, tmp_path, shared_data):
    assert _import(demo) == {"FINISHED"}
    before = _data_counts()
    objects = sorted(ob.name for ob in bpy.data.collections[0].objects)
    corn = shared_data / "corn-kernel-envi-bil/corn-kernel-hyperspectral.hdr"

    def no_map_info(doc):  # same survey name, a swath that cannot be placed
        doc["flight"][0]["swath"][1]["path"] = str(corn)

    with pytest.raises(RuntimeError, match=r"corn-kernel-hyperspectral\.hdr: has no map info"):
        _import(_variant(demo, tmp_path, no_map_info))
    assert _data_counts() == before
    assert sorted(ob.name for ob in bpy.data.collections[0].objects) == objects
    assert bpy.context.scene.spectral_brdf.survey_path == str(demo)


def test_a_fresh_scene_failure_leaves_nothing(addon, demo, tmp_path):
    def bad_cloud(doc):
        doc["point_cloud"]["path"] = str(demo.parent / "swath-1.hdr")

    with pytest.raises(RuntimeError, match=r"swath-1\.hdr: not a point cloud file"):
        _import(_variant(demo, tmp_path, bad_cloud))
    assert all(v == 0 for v in _data_counts().values())
    s = bpy.context.scene.spectral_brdf
    assert not s.origin_set and len(s.materials) == 0 and s.survey_path == ""


def test_a_bug_while_building_removes_what_was_built(addon, demo, monkeypatch):
    from spectral_brdf.operators import importers

    def broken(*args, **kwargs):
        raise ZeroDivisionError("a bug in the flight lines")

    monkeypatch.setattr(importers, "build_flight_line_object", broken)
    with pytest.raises(RuntimeError, match="ZeroDivisionError: a bug in the flight lines"):
        _import(demo)  # a bug is a traceback, not a report
    counts = _data_counts()
    # nothing of the survey is left; only the shared node group and point material stay
    assert counts == {"objects": 0, "meshes": 0, "curves": 0, "lights": 0, "images": 0,
                      "materials": 1, "node_groups": 1, "collections": 0}
    assert bpy.data.materials[0].users == 1 and bpy.data.node_groups[0].users == 0


def test_a_bug_while_re_importing_keeps_the_users_objects_in_the_scene(addon, demo, monkeypatch):
    from spectral_brdf.operators import importers

    assert _import(demo) == {"FINISHED"}
    mine = bpy.data.objects.new("my note", None)
    bpy.data.collections[0].objects.link(mine)

    def broken(*args, **kwargs):
        raise ZeroDivisionError("a bug in the flight lines")

    monkeypatch.setattr(importers, "build_flight_line_object", broken)
    with pytest.raises(RuntimeError, match="ZeroDivisionError"):
        _import(demo)
    assert [ob.name for ob in bpy.context.scene.objects] == ["my note"]
    assert mine.users_collection[0] == bpy.context.scene.collection


def test_no_file_given_is_one_line(addon):
    for op, label in ((bpy.ops.spectral_brdf.import_survey, "Import Survey"),
                      (bpy.ops.spectral_brdf.import_point_cloud, "Import Point Cloud"),
                      (bpy.ops.spectral_brdf.import_swath, "Import Swath")):
        with pytest.raises(RuntimeError) as err:
            op()
        assert str(err.value).strip() == f"Error: {label}: no file given: set filepath"
    assert len(bpy.data.objects) == 0


def test_saved_blend_holds_no_cube(addon, demo, tmp_path):
    survey = load_survey(demo)
    cube_bytes = [(sw.path.with_suffix(".bil")).stat().st_size for sw in survey.swaths]
    assert cube_bytes == [51_200_000, 51_200_000]
    assert bpy.ops.spectral_brdf.import_swath(filepath=str(survey.swaths[0].path)) == {"FINISHED"}
    lone = tmp_path / "swath.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(lone), compress=False)
    # measured 0.51 MB (the packed 640 x 200 PNG preview and Blender's own data); the cube is 51 MB
    assert lone.stat().st_size < 1_000_000

    bpy.ops.wm.read_factory_settings(use_empty=True)
    assert _import(demo) == {"FINISHED"}
    whole = tmp_path / "survey.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(whole), compress=False)
    points_bytes = 204_800 * (12 + 4 + 4)  # float3 position, byte colour, int class: 4.1 MB
    # measured 5.0 MB: the points, two previews; either cube alone is 51 MB
    assert whole.stat().st_size < points_bytes + 2 * 1_000_000 < cube_bytes[0] / 8

    bpy.ops.wm.open_mainfile(filepath=str(whole))
    sw = bpy.data.objects["swath-1"]
    assert sw.spectral_brdf.kind == "SWATH" and sw.spectral_brdf.source_path == str(survey.swaths[0].path)
    assert object_metadata(sw)["lines"] == 200
    assert bpy.data.images["swath-1 preview"].packed_file is not None
