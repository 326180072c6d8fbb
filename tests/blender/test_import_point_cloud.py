# SPDX-License-Identifier: GPL-3.0-or-later
"""spectral_brdf.import_point_cloud: the real Autzen LiDAR, origins, attributes, re-import."""

from __future__ import annotations

import math

import bpy
import numpy as np
import pytest

from spectral_brdf.core.io.pointcloud import PointCloud, read_point_cloud, write_ply
from spectral_brdf.blender_properties import object_metadata

AUTZEN = "autzen-lidar-rgb/autzen_trim.laz"
AUTZEN_SUBSET = "autzen-lidar-rgb/simple.las"


def _import(path, **kw):
    return bpy.ops.spectral_brdf.import_point_cloud(filepath=str(path), **kw)


def _clouds():
    return [ob for ob in bpy.data.objects if ob.spectral_brdf.kind == "POINT_CLOUD"]


def test_autzen_laz_vertices_colours_classes_and_origin(addon, shared_data):
    from spectral_brdf.operators import mesh_data

    path = shared_data / AUTZEN
    assert _import(path) == {"FINISHED"}
    [ob] = _clouds()
    world = read_point_cloud(path)  # the core reader, world coordinates
    scene = bpy.context.scene.spectral_brdf
    assert scene.origin_set
    assert tuple(scene.origin_m) == tuple(int(v) for v in np.floor(world.xyz.min(axis=0)))
    assert tuple(scene.origin_m) == (636001, 848935, 406)
    assert ob.type == "MESH" and len(ob.data.vertices) == 110_000 and len(ob.data.polygons) == 0
    assert ob.spectral_brdf.source_path == str(path)
    assert ob.name == "autzen_trim" and bpy.context.view_layer.objects.active == ob

    pos = mesh_data.vertex_positions(ob.data).astype(np.float64)
    err_m = np.abs(pos - (world.xyz - np.array(scene.origin_m, dtype=np.float64))).max()
    assert err_m < 0.01  # measured 5.9e-5 m (float32 at ~1 km from the origin)

    col = ob.data.color_attributes["Col"]
    assert (col.data_type, col.domain) == ("BYTE_COLOR", "POINT")
    srgb = mesh_data.get_point_attribute(ob.data, "Col", "color_srgb")
    assert np.abs(srgb[:, :3] - world.rgb).max() < 1e-6  # 8-bit file colour: exact
    assert np.all(srgb[:, 3] == 1.0)
    cls = mesh_data.get_point_attribute(ob.data, "classification")
    assert np.array_equal(cls, world.classification.astype(np.int32))
    assert sorted(np.unique(cls).tolist()) == [1, 2]
    assert "normal_est" not in ob.data.attributes  # Autzen has no normals

    meta = object_metadata(ob)
    assert meta["points"] == 110_000 and meta["origin_m"] == [636001.0, 848935.0, 406.0]
    assert meta["mean_m"] == pytest.approx(world.xyz.mean(axis=0).tolist(), abs=1e-3)


def test_points_modifier_makes_a_coloured_point_cloud(addon, shared_data):
    from spectral_brdf.operators import node_groups

    assert _import(shared_data / AUTZEN) == {"FINISHED"}
    [ob] = _clouds()
    [mod] = ob.modifiers
    assert mod.type == "NODES" and mod.node_group.name == "Spectral BRDF Points"
    meta = object_metadata(ob)
    lo, hi = np.array(meta["bounds_min_m"]), np.array(meta["bounds_max_m"])
    spacing_m = math.sqrt((hi[0] - lo[0]) * (hi[1] - lo[1]) / 110_000)
    radius = mod[node_groups.input_identifier(mod.node_group, "Radius")]
    assert radius == pytest.approx(0.5 * spacing_m, rel=1e-6)
    geometry = ob.evaluated_get(bpy.context.evaluated_depsgraph_get()).evaluated_geometry()
    points = geometry.pointcloud
    assert points is not None and len(points.points) == 110_000  # what Cycles and the viewport draw
    assert {"Col", "classification", "radius"} <= {a.name for a in points.attributes}
    r = np.empty(110_000, np.float32)
    points.attributes["radius"].data.foreach_get("value", r)
    assert np.allclose(r, radius)
    [mat] = points.materials
    assert mat.name == "Spectral BRDF Point Colour"
    attr_nodes = [n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeAttribute"]
    assert [n.attribute_name for n in attr_nodes] == ["Col"]


def test_explicit_radius(addon, shared_data):
    from spectral_brdf.operators import node_groups

    assert _import(shared_data / AUTZEN, radius_m=0.25) == {"FINISHED"}
    mod = _clouds()[0].modifiers[0]
    assert mod[node_groups.input_identifier(mod.node_group, "Radius")] == pytest.approx(0.25)


def test_second_import_keeps_the_origin(addon, shared_data):
    from spectral_brdf.operators import mesh_data

    assert _import(shared_data / AUTZEN) == {"FINISHED"}
    origin = tuple(bpy.context.scene.spectral_brdf.origin_m)
    assert _import(shared_data / AUTZEN_SUBSET) == {"FINISHED"}
    assert tuple(bpy.context.scene.spectral_brdf.origin_m) == origin
    sub = bpy.data.objects["simple"]
    world = read_point_cloud(shared_data / AUTZEN_SUBSET)
    assert tuple(np.floor(world.xyz.min(axis=0)).astype(int)) != origin  # its own would differ
    pos = mesh_data.vertex_positions(sub.data).astype(np.float64)
    assert np.abs(pos - (world.xyz - np.array(origin, float))).max() < 0.01
    assert len(_clouds()) == 2


def test_reimport_replaces_the_object(addon, shared_data):
    path = shared_data / AUTZEN
    for _ in range(3):
        assert _import(path) == {"FINISHED"}
    assert [ob.name for ob in _clouds()] == ["autzen_trim"]
    assert [m.name for m in bpy.data.meshes] == ["autzen_trim"]
    assert [g.name for g in bpy.data.node_groups] == ["Spectral BRDF Points"]
    assert [m.name for m in bpy.data.materials] == ["Spectral BRDF Point Colour"]
    assert len(_clouds()[0].modifiers) == 1


def test_ply_with_normals_and_a_text_cloud(addon, tmp_path):
    from spectral_brdf.operators import mesh_data

    rng = np.random.default_rng(3)
    n = 500
    world = rng.uniform(0, 50, (n, 3)) + (601000.0, 4571000.0, 450.0)
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    rgb = (rng.integers(0, 256, (n, 3)) / 255.0).astype(np.float32)
    classes = rng.integers(0, 7, n).astype(np.uint8)
    ply = write_ply(tmp_path / "pts.ply", PointCloud(xyz=world, rgb=rgb, classification=classes,
                                                     normals=normals))
    assert _import(ply) == {"FINISHED"}
    ob = bpy.data.objects["pts"]
    origin = np.array(bpy.context.scene.spectral_brdf.origin_m, float)
    assert np.array_equal(origin, np.floor(world.min(axis=0)))
    assert np.abs(mesh_data.vertex_positions(ob.data) - (world - origin)).max() < 1e-4
    got = mesh_data.get_point_attribute(ob.data, "normal_est")
    assert ob.data.attributes["normal_est"].data_type == "FLOAT_VECTOR"
    assert np.array_equal(got, normals)
    assert np.abs(mesh_data.get_point_attribute(ob.data, "Col", "color_srgb")[:, :3] - rgb).max() < 1e-6
    assert np.array_equal(mesh_data.get_point_attribute(ob.data, "classification"), classes)

    xyz_file = tmp_path / "pts.xyz"
    np.savetxt(xyz_file, world[:100], fmt="%.3f")
    assert _import(xyz_file) == {"FINISHED"}
    text_ob = bpy.data.objects["pts.001"]  # another file with the same stem: another object
    assert text_ob.spectral_brdf.source_path == str(xyz_file)
    assert np.abs(mesh_data.vertex_positions(text_ob.data) - (np.round(world[:100], 3) - origin)).max() < 1e-4
    assert "Col" not in text_ob.data.attributes


def test_dropped_file_imports_without_a_file_browser(addon, shared_data):
    # A FileHandler drop calls invoke with the path set.
    path = str(shared_data / AUTZEN_SUBSET)
    assert bpy.ops.spectral_brdf.import_point_cloud("INVOKE_DEFAULT", filepath=path) == {"FINISHED"}
    assert [ob.name for ob in _clouds()] == ["simple"]


def test_errors_name_the_file_and_build_nothing(addon, shared_data, tmp_path):
    hdr = shared_data / "corn-kernel-envi-bil/corn-kernel-hyperspectral.hdr"
    with pytest.raises(RuntimeError, match=r"corn-kernel-hyperspectral\.hdr: not a point cloud file"):
        _import(hdr)
    with pytest.raises(RuntimeError, match=r"missing\.laz: file does not exist"):
        _import(tmp_path / "missing.laz")
    broken = tmp_path / "broken.laz"
    broken.write_bytes(b"not a las file at all")
    with pytest.raises(RuntimeError, match=r"broken\.laz: not a LAS/LAZ file"):
        _import(broken)
    assert len(bpy.data.objects) == 0 and len(bpy.data.meshes) == 0
    assert not bpy.context.scene.spectral_brdf.origin_set


def test_node_group_is_rebuilt_in_place_never_duplicated(addon, shared_data):
    foreign = bpy.data.node_groups.new("Spectral BRDF Points", "ShaderNodeTree")  # the user's
    stale = bpy.data.materials.new("Spectral BRDF Point Colour")  # hand-made, no version stamp
    assert _import(shared_data / AUTZEN_SUBSET) == {"FINISHED"}
    assert foreign.name == "Spectral BRDF Points (not Spectral BRDF)"  # renamed, not deleted
    group = bpy.data.node_groups["Spectral BRDF Points"]
    assert group.bl_idname == "GeometryNodeTree"
    assert {n.bl_idname for n in group.nodes} >= {"GeometryNodeMeshToPoints", "GeometryNodeSetMaterial"}
    assert bpy.data.materials["Spectral BRDF Point Colour"] == stale  # the same datablock, rebuilt
    assert any(n.bl_idname == "ShaderNodeAttribute" for n in stale.node_tree.nodes)
    group.nodes.clear()  # stamped: an edit of the user's is kept by later imports ...
    assert _import(shared_data / AUTZEN) == {"FINISHED"}
    assert len(group.nodes) == 0 and len(bpy.data.node_groups) == 2
    del group["spectral_brdf_version"]  # ... unless the stamp is gone
    assert _import(shared_data / AUTZEN) == {"FINISHED"}
    assert len(group.nodes) == 4 and sorted(g.name for g in bpy.data.node_groups) == [
        "Spectral BRDF Points", "Spectral BRDF Points (not Spectral BRDF)"]
