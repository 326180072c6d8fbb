# SPDX-License-Identifier: GPL-3.0-or-later
"""spectral_brdf.import_swath: the real EnMAP GeoTIFF tiles (georeferenced) and the corn-kernel
ENVI cube (no map info: the error path)."""

from __future__ import annotations

import json

import bpy
import numpy as np
import pytest

from spectral_brdf.core import preview as pv
from spectral_brdf.core.io.cube import open_cube
from spectral_brdf.core.io.pointcloud import PointCloud, write_ply
from spectral_brdf.blender_properties import object_metadata

TILES = "enmap-potsdam-geotiff/images"
CORN = "corn-kernel-envi-bil/corn-kernel-hyperspectral.hdr"


def _import(path, **kw):
    return bpy.ops.spectral_brdf.import_swath(filepath=str(path), **kw)


def _swaths():
    return [ob for ob in bpy.data.objects if ob.spectral_brdf.kind == "SWATH"]


def _world_corners(ob) -> np.ndarray:
    """(4, 3) world (map) coordinates of a plane's vertices."""
    origin = np.array(bpy.context.scene.spectral_brdf.origin_m, dtype=np.float64)
    local = np.array([(ob.matrix_world @ v.co)[:] for v in ob.data.vertices], dtype=np.float64)
    return local + origin


def test_enmap_tile_plane_at_its_map_footprint(addon, shared_data):
    path = shared_data / TILES / "enmap_potsdam_tile_96_0.tif"
    assert _import(path) == {"FINISHED"}
    [ob] = _swaths()
    cube = open_cube(path)
    t = cube.transform
    assert t.to_gdal() == (365055.0, 30.0, 0.0, 5809965.0, 0.0, -30.0)
    scene = bpy.context.scene.spectral_brdf
    # no point cloud yet: the swath fixes the origin (floor of its footprint's minimum, z = 0)
    assert tuple(scene.origin_m) == (365055, 5809005, 0) and scene.origin_set
    corners = _world_corners(ob)
    x, y = t.pixel_to_map(np.array([0, 32, 32, 0]), np.array([0, 0, 32, 32]))
    expect = {(float(a), float(b)) for a, b in zip(x, y)}
    assert {(round(a, 3), round(b, 3)) for a, b in corners[:, :2]} == expect
    size = corners.max(axis=0) - corners.min(axis=0)
    assert size[:2].tolist() == [32 * 30.0, 32 * 30.0] and size[2] == 0.0
    assert np.all(corners[:, 2] == 0.0)  # no cloud: at the origin's height
    assert ob.data.polygons[0].normal.z == pytest.approx(1.0)  # faces up
    # UVs: the north-west corner shows the image's top-left (raster row 0, column 0)
    uv = ob.data.uv_layers["UVMap"].data
    nw = int(np.argmin(corners[:, 0] - corners[:, 1]))
    loop = next(i for i, lp in enumerate(ob.data.loops) if lp.vertex_index == nw)
    assert tuple(uv[loop].uv) == pytest.approx((0.0, 1.0))

    meta = json.loads(ob.spectral_brdf.metadata_json)
    assert (meta["lines"], meta["samples"], meta["bands"]) == (32, 32, 224)
    assert meta["wavelength_range_nm"] == pytest.approx([418.24, 2445.53])
    assert meta["transform"] == list(t.to_gdal())
    assert meta["preview"]["mode"] == "true" and meta["preview"]["factor"] == 1
    assert "380-418.24 nm held at the 418.24 nm band" in meta["preview"]["note"]
    assert ob.spectral_brdf.source_path == str(path)
    assert ob.spectral_brdf.name_in_survey == "enmap_potsdam_tile_96_0"


def test_preview_image_is_the_core_preview_packed(addon, shared_data):
    from spectral_brdf.operators import mesh_data

    path = shared_data / TILES / "enmap_potsdam_tile_96_0.tif"
    for mode in ("TRUE", "FALSE"):
        assert _import(path, preview=mode) == {"FINISHED"}
        [ob] = _swaths()
        [mat] = ob.data.materials
        [tex] = [n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeTexImage"]
        img = tex.image
        assert img.name == "enmap_potsdam_tile_96_0 preview" and img.packed_file is not None
        assert tuple(img.size) == (32, 32)
        expect = pv.encode_srgb8(pv.swath_preview(open_cube(path), mode.lower()).rgba)
        got = np.rint(mesh_data.image_pixels(img) * 255).astype(np.uint8)
        assert np.array_equal(got, expect)  # rows flipped back: row 0 is the north edge
    assert [i.name for i in bpy.data.images] == ["enmap_potsdam_tile_96_0 preview"]


def test_adjacent_tiles_share_an_edge(addon, shared_data):
    for name in ("enmap_potsdam_tile_96_0", "enmap_potsdam_tile_128_0"):
        assert _import(shared_data / TILES / f"{name}.tif") == {"FINISHED"}
    west, east = (bpy.data.objects[n] for n in ("enmap_potsdam_tile_96_0", "enmap_potsdam_tile_128_0"))
    w, e = _world_corners(west), _world_corners(east)
    assert w[:, 0].max() == e[:, 0].min() == 366015.0  # 32 px of 30 m apart
    assert sorted(set(w[:, 1])) == sorted(set(e[:, 1]))
    assert e[0, 2] - w[0, 2] == pytest.approx(0.02)  # the second plane is raised so they never z-fight


def test_plane_at_the_clouds_mean_height_or_a_given_height(addon, shared_data, tmp_path):
    rng = np.random.default_rng(1)
    xyz = np.column_stack([rng.uniform(365055, 366015, 200), rng.uniform(5809005, 5809965, 200),
                           rng.uniform(30.0, 50.0, 200)])
    write_ply(tmp_path / "ground.ply", PointCloud(xyz=xyz))
    assert bpy.ops.spectral_brdf.import_point_cloud(filepath=str(tmp_path / "ground.ply")) == {"FINISHED"}
    path = shared_data / TILES / "enmap_potsdam_tile_96_0.tif"
    assert _import(path) == {"FINISHED"}
    [ob] = _swaths()
    assert _world_corners(ob)[:, 2] == pytest.approx(np.full(4, xyz[:, 2].mean()), abs=1e-4)
    assert object_metadata(ob)["height_m"] == pytest.approx(xyz[:, 2].mean())
    assert _import(path, use_height=True, height_m=123.5) == {"FINISHED"}
    [ob] = _swaths()
    assert _world_corners(ob)[:, 2] == pytest.approx(np.full(4, 123.5), abs=1e-4)


def test_reimport_replaces_object_image_and_material(addon, shared_data):
    path = shared_data / TILES / "enmap_potsdam_tile_128_32.tif"
    for _ in range(3):
        assert _import(path) == {"FINISHED"}
    assert [ob.name for ob in _swaths()] == ["enmap_potsdam_tile_128_32"]
    assert [m.name for m in bpy.data.meshes] == ["enmap_potsdam_tile_128_32"]
    assert [m.name for m in bpy.data.materials] == ["enmap_potsdam_tile_128_32 preview"]
    assert [i.name for i in bpy.data.images] == ["enmap_potsdam_tile_128_32 preview"]
    assert _world_corners(_swaths()[0])[0, 2] == 0.0  # replaced, not stacked on itself


def test_cube_without_map_info_is_reported(addon, shared_data):
    path = shared_data / CORN
    assert open_cube(path).transform is None
    with pytest.raises(RuntimeError, match=r"corn-kernel-hyperspectral\.hdr: has no map info"):
        _import(path)
    assert len(bpy.data.objects) == len(bpy.data.images) == len(bpy.data.meshes) == 0
    assert not bpy.context.scene.spectral_brdf.origin_set


def test_wrong_file_types(addon, shared_data, tmp_path):
    with pytest.raises(RuntimeError, match=r"autzen_trim\.laz: not a hyperspectral cube"):
        _import(shared_data / "autzen-lidar-rgb/autzen_trim.laz")
    photo = tmp_path / "photo.tif"
    import tifffile

    tifffile.imwrite(photo, np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(RuntimeError, match=r"photo\.tif: has no map info"):
        _import(photo)
    with pytest.raises(RuntimeError, match=r"nothing\.hdr: cube file does not exist"):
        _import(tmp_path / "nothing.hdr")
    assert len(bpy.data.objects) == 0
