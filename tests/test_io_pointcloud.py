# SPDX-License-Identifier: GPL-3.0-or-later
"""Point clouds: the real LAS/LAZ files, PLY and text variants, writer round trips."""

from __future__ import annotations

import laspy
import numpy as np
import plyfile
import pytest

from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io.pointcloud import PointCloud, read_point_cloud, write_las, write_ply

AUTZEN = "autzen-lidar-rgb/autzen_trim.laz"
SIMPLE = "autzen-lidar-rgb/simple.las"
LAS14 = "classified-lidar-las14/file_with_both_wkt_and_geotiff_vlrs.las"


def test_autzen_laz_count_rgb_classes(shared_data):
    path = shared_data / AUTZEN
    with laspy.open(str(path)) as f:
        header_count = f.header.point_count
    assert header_count == 110_000
    pc = read_point_cloud(path)
    assert pc.count == header_count
    assert np.array_equal(pc.origin, np.zeros(3))
    # colour: 8-bit values 40..236 (R) stored in the 16-bit fields
    assert pc.metadata["rgb_rule"].startswith("8-bit")
    rgb8 = np.rint(pc.rgb * 255).astype(int)
    assert (rgb8[:, 0].min(), rgb8[:, 0].max()) == (40, 236)
    assert (rgb8[:, 1].min(), rgb8[:, 1].max()) == (55, 228)
    assert (rgb8[:, 2].min(), rgb8[:, 2].max()) == (52, 219)
    assert pc.rgb.dtype == np.float32 and pc.rgb.max() <= 1.0
    classes, counts = np.unique(pc.classification, return_counts=True)
    assert classes.tolist() == [1, 2] and counts.sum() == 110_000
    las = laspy.read(str(path))
    assert np.array_equal(pc.xyz[:, 0], np.asarray(las.x)) and np.array_equal(pc.xyz[:, 2], np.asarray(las.z))
    lo, hi = pc.bounds_world()
    assert 406 < lo[2] < hi[2] < 521  # z 406..520 ft
    # point format 3 (not layered): attributes=False decompresses everything, keeps positions
    bare = read_point_cloud(path, origin="auto", attributes=False)
    assert bare.rgb is None and bare.classification is None
    assert np.array_equal(bare.xyz, pc.xyz - bare.origin)


def test_simple_las_and_local_origin(shared_data):
    path = shared_data / SIMPLE
    world = read_point_cloud(path)
    assert world.count == 1065
    auto = read_point_cloud(path, origin="auto")
    assert np.array_equal(auto.origin, np.floor(world.xyz.min(axis=0)))
    assert np.array_equal(auto.xyz, world.xyz - auto.origin)
    assert np.allclose(auto.world, world.xyz, rtol=0, atol=1e-9)
    assert auto.xyz.min() >= 0 and auto.xyz.min(axis=0).max() < 1.0
    given = read_point_cloud(path, origin=(635000.0, 848000.0, 0.0))
    assert np.array_equal(given.xyz, world.xyz - np.array([635000.0, 848000.0, 0.0]))
    with pytest.raises(ValueError):
        read_point_cloud(path, origin="centre")


def test_las14_classes(shared_data):
    pc = read_point_cloud(shared_data / LAS14)
    assert pc.count == 25_408 and pc.rgb is None and pc.normals is None
    classes, counts = np.unique(pc.classification, return_counts=True)
    assert classes.tolist() == [2, 3, 4, 5, 6, 7]  # ground, low/mid/high vegetation, building, noise
    assert pc.metadata["point_format"] == 6 and pc.metadata["version"] == "1.4"
    assert "PROJCS" in pc.metadata["crs"]
    lo, hi = pc.bounds_world()
    assert 1352 < lo[2] and hi[2] < 1404.1


def _cloud(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    world = np.column_stack([6.0e5 + rng.uniform(0, 800, n), 4.5e6 + rng.uniform(0, 600, n),
                             rng.uniform(100, 160, n)])
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    origin = np.floor(world.min(axis=0))
    return PointCloud(world - origin, origin, rgb=rng.uniform(0, 1, (n, 3)),
                      classification=rng.integers(0, 20, n), normals=nrm), world


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_laz_writer_keeps_mm_precision(tmp_path, suffix):
    pc, world = _cloud()
    path = write_las(tmp_path / f"c{suffix}", pc)
    assert list(tmp_path.iterdir()) == [path]
    back = read_point_cloud(path)
    assert np.max(np.abs(back.xyz - world)) <= 0.0005 + 1e-9
    assert np.max(np.abs(back.rgb - pc.rgb)) <= 0.5 / 65535 + 1e-7
    assert back.metadata["rgb_rule"].startswith("16-bit")
    assert np.array_equal(back.classification, pc.classification)
    assert np.array_equal(back.normals, pc.normals)
    las = laspy.read(str(path))
    assert las.header.scales.tolist() == [0.001] * 3 and las.header.offsets[1] == 4.5e6
    assert las.header.are_points_compressed == (suffix == ".laz")


@pytest.mark.parametrize("binary", [True, False])
def test_ply_round_trip(tmp_path, binary):
    pc, world = _cloud(500, seed=1)
    path = write_ply(tmp_path / "c.ply", pc, binary=binary)
    ply = plyfile.PlyData.read(str(path))
    assert ply.text is (not binary)
    back = read_point_cloud(path, origin=pc.origin)
    assert np.array_equal(back.world, pc.world) if binary else np.allclose(back.world, pc.world, atol=1e-6)
    assert np.array_equal(back.origin, pc.origin)
    assert np.max(np.abs(back.rgb - pc.rgb)) <= 0.5 / 255 + 1e-7
    assert np.array_equal(back.classification, pc.classification)
    assert np.allclose(back.normals, pc.normals, atol=1e-6)
    # local float32 coordinates for Blender, origin kept in a comment
    loc = write_ply(tmp_path / "local.ply", pc, binary=binary, local=True)
    lp = plyfile.PlyData.read(str(loc))
    assert lp["vertex"]["x"].dtype == np.float32
    assert any(c.startswith("origin ") for c in lp.comments)
    assert np.allclose(read_point_cloud(loc).xyz, pc.xyz, atol=1e-3)


@pytest.mark.parametrize("text", [False, True])
def test_ply_with_faces_and_leading_element_matches_plyfile(tmp_path, text):
    rng = np.random.default_rng(2)
    cam = np.array([(1.0, 2.0, 3.0)], dtype=[("px", "f4"), ("py", "f4"), ("pz", "f4")])
    v = np.empty(300, dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("red", "u1"),
                             ("green", "u1"), ("blue", "u1"), ("scalar_Classification", "u1")])
    for k in ("x", "y", "z"):
        v[k] = rng.uniform(-5, 5, 300)
    for k in ("red", "green", "blue"):
        v[k] = rng.integers(0, 256, 300)
    v["scalar_Classification"] = rng.integers(0, 7, 300)
    faces = np.empty(100, dtype=[("vertex_indices", "O")])
    faces["vertex_indices"] = [rng.integers(0, 300, 3).astype(np.int32) for _ in range(100)]
    els = [plyfile.PlyElement.describe(cam, "camera"), plyfile.PlyElement.describe(v, "vertex"),
           plyfile.PlyElement.describe(faces, "face")]
    path = tmp_path / "mesh.ply"
    plyfile.PlyData(els, text=text, byte_order=">").write(str(path))
    pc = read_point_cloud(path)
    ref = plyfile.PlyData.read(str(path))["vertex"].data
    assert np.array_equal(pc.xyz, np.column_stack([ref["x"], ref["y"], ref["z"]]).astype(np.float64))
    assert np.array_equal(np.rint(pc.rgb * 255).astype(int), np.column_stack([ref["red"], ref["green"], ref["blue"]]))
    assert np.array_equal(pc.classification, ref["scalar_Classification"])


def test_ply_float_colour_and_truncated(tmp_path):
    v = np.zeros(10, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("r", "f4"), ("g", "f4"), ("b", "f4")])
    v["r"] = np.linspace(0, 1, 10)
    path = tmp_path / "f.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")]).write(str(path))
    assert np.allclose(read_point_cloud(path).rgb[:, 0], v["r"])
    data = path.read_bytes()
    path.write_bytes(data[:-20])
    with pytest.raises(InputError, match="shorter than its header"):
        read_point_cloud(path)


def test_text_point_clouds(tmp_path):
    rng = np.random.default_rng(3)
    xyz = np.column_stack([6e5 + rng.uniform(0, 10, 20), 4.5e6 + rng.uniform(0, 10, 20), rng.uniform(0, 5, 20)])
    rgb = rng.integers(0, 256, (20, 3))
    nrm = np.tile([0.0, 0.0, 1.0], (20, 1))
    cls = rng.integers(1, 7, 20)
    # headerless, whitespace, x y z r g b nx ny nz classification
    np.savetxt(tmp_path / "a.xyz", np.column_stack([xyz, rgb, nrm, cls]), fmt="%.6f")
    a = read_point_cloud(tmp_path / "a.xyz")
    assert np.allclose(a.xyz, xyz, atol=5e-7) and np.allclose(a.rgb, rgb / 255.0)
    assert np.array_equal(a.normals, nrm.astype(np.float32)) and np.array_equal(a.classification, cls)
    # CloudCompare-style header in another order, comma separated, 0-1 colours
    with open(tmp_path / "b.csv", "w") as fh:
        fh.write("//Z,X,Y,Red,Green,Blue\n")
        np.savetxt(fh, np.column_stack([xyz[:, 2], xyz[:, 0], xyz[:, 1], rgb / 255.0]), fmt="%.9f", delimiter=",")
    b = read_point_cloud(tmp_path / "b.csv", origin="auto")
    assert np.allclose(b.world, xyz, atol=5e-9) and np.allclose(b.rgb, rgb / 255.0, atol=1e-8)
    assert b.metadata["rgb_rule"] == "0-1"
    np.savetxt(tmp_path / "c.txt", np.column_stack([xyz, xyz[:, :2]]))
    with pytest.raises(InputError, match="5 columns and no header"):
        read_point_cloud(tmp_path / "c.txt")


def test_empty_and_missing(tmp_path):
    header = laspy.LasHeader(point_format=3, version="1.2")
    laspy.LasData(header).write(str(tmp_path / "empty.las"))
    with pytest.raises(InputError, match="no points"):
        read_point_cloud(tmp_path / "empty.las")
    with pytest.raises(InputError, match="does not exist"):
        read_point_cloud(tmp_path / "nope.las")
    (tmp_path / "x.obj").write_text("v 0 0 0\n")
    with pytest.raises(InputError, match="unknown point cloud suffix"):
        read_point_cloud(tmp_path / "x.obj")


@pytest.mark.parametrize("suffix", [".laz", ".las", ".ply"])
def test_positions_only_read_gives_the_same_positions(tmp_path, suffix):
    """``attributes=False`` (the pipeline's read; a LAZ of point format 6-10 then decompresses
    only its x, y, z layers): bit-identical positions and origin, no attributes."""
    rng = np.random.default_rng(3)
    n = 5000
    world = np.column_stack([601000.0 + rng.uniform(0, 80, n), 4571000.0 + rng.uniform(0, 60, n),
                             440.0 + rng.uniform(0, 12, n)])
    cloud = PointCloud(xyz=world, rgb=rng.uniform(0, 1, (n, 3)).astype(np.float32),
                       classification=rng.integers(1, 7, n).astype(np.uint8))
    path = tmp_path / f"c{suffix}"
    (write_ply if suffix == ".ply" else write_las)(path, cloud)
    full = read_point_cloud(path, origin="auto")
    bare = read_point_cloud(path, origin="auto", attributes=False)
    assert full.rgb is not None
    assert bare.rgb is None and bare.classification is None and bare.normals is None
    assert np.array_equal(bare.xyz, full.xyz) and np.array_equal(bare.origin, full.origin)
    assert np.array_equal(bare.origin, np.floor(world.min(axis=0)))
    if suffix != ".ply":  # laspy's own scaling, X * scale + offset
        las = laspy.read(str(path))
        assert full.metadata["point_format"] == 7
        assert np.array_equal(bare.xyz, np.column_stack([las.x, las.y, las.z]) - bare.origin)
