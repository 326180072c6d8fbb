# SPDX-License-Identifier: GPL-3.0-or-later
"""DSM rasterisation, surface heights of swath pixels, and swath footprint overlap."""

from __future__ import annotations

import numpy as np
import pytest

from spectral_brdf.core.dsm import (
    check_footprint_overlap,
    footprint_overlap,
    height_step_raster,
    rasterize_dsm,
    sample_dsm,
    sample_heights,
)
from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io.georef import Affine
from spectral_brdf.core.io.pointcloud import PointCloud, read_point_cloud
from box_dsm import box_dsm as _box_dsm

CLASSIFIED_LAS = "classified-lidar-las14/file_with_both_wkt_and_geotiff_vlrs.las"


def grid_points(spacing_m=0.1, size_m=40.0):
    """Points on a regular grid at (i + 1/2) * spacing: symmetric inside every 0.5 m cell."""
    g = (np.arange(int(round(size_m / spacing_m))) + 0.5) * spacing_m
    x, y = np.meshgrid(g, g)
    return x.ravel(), y.ravel()


def box_scene(height_m=5.0):
    """Flat ground at z = 0 with a 10 m x 10 m flat-roofed box (x, y in [15, 25]) of given height."""
    x, y = grid_points()
    inside = (x > 15) & (x < 25) & (y > 15) & (y < 25)
    return np.column_stack([x, y, np.where(inside, height_m, 0.0)])


def plane_z(x, y):
    return 100.0 + 0.3 * x + 0.1 * y


def test_dsm_of_a_box_gives_its_height_and_a_north_up_transform():
    dsm, transform = rasterize_dsm(box_scene(5.0), 0.5)
    assert transform == Affine(0.0, 0.5, 0.0, 40.0, 0.0, -0.5)
    assert dsm.dtype == np.float32 and dsm.shape == (80, 80)
    # The box covers cells 30..49 in both directions (x 15-25 m, y 25-15 m from the top).
    expected = np.zeros((80, 80), np.float32)
    expected[30:50, 30:50] = 5.0
    np.testing.assert_array_equal(dsm, expected)
    x, y = transform.pixel_centres(30, 30)
    assert (float(x), float(y)) == (15.25, 24.75)


def test_statistics_per_cell():
    pts = np.array([[0.2, 0.8, 1.0], [0.7, 0.6, 4.0], [0.4, 0.1, 2.0], [1.5, 0.5, 7.0]])
    bounds = (0.0, 0.0, 2.0, 1.0)
    for stat, first in (("max", 4.0), ("min", 1.0), ("mean", 7.0 / 3.0)):
        dsm, transform, count = rasterize_dsm(pts, 1.0, bounds, stat, return_count=True)
        np.testing.assert_allclose(dsm, [[first, 7.0]], rtol=1e-6)
        np.testing.assert_array_equal(count, [[3, 1]])
    with pytest.raises(ValueError, match="statistic"):
        rasterize_dsm(pts, 1.0, statistic="median")


def test_hole_filling_on_a_tilted_plane():
    x, y = grid_points()
    hole = (x > 10) & (x < 13) & (y > 20) & (y < 23)  # 6 x 6 cells without points
    pts = np.column_stack([x, y, plane_z(x, y)])[~hole]
    dsm_none, transform = rasterize_dsm(pts, 0.5, (0, 0, 40, 40), "mean", fill="none")
    assert np.isnan(dsm_none).sum() == 36
    cx, cy = transform.centre_grid(*dsm_none.shape)
    truth = plane_z(cx, cy)
    # A cell's mean over its symmetric 5 x 5 grid points is the plane at the cell centre.
    np.testing.assert_allclose(dsm_none[~np.isnan(dsm_none)], truth[~np.isnan(dsm_none)], atol=1e-4)
    # Linear interpolation is exact on a plane; nearest is off by at most slope x distance.
    dsm_lin, _ = rasterize_dsm(pts, 0.5, (0, 0, 40, 40), "mean", fill="linear")
    np.testing.assert_allclose(dsm_lin, truth, atol=1e-4)
    dsm_near, _ = rasterize_dsm(pts, 0.5, (0, 0, 40, 40), "mean", fill="nearest")
    err = np.abs(dsm_near - truth)[np.isnan(dsm_none)]
    assert 0.1 < err.max() <= np.hypot(0.3, 0.1) * 1.5 * np.sqrt(2) + 1e-4
    assert not np.isnan(dsm_near).any()


def test_sample_heights_exact_on_a_tilted_plane():
    x, y = grid_points()
    pts = np.column_stack([x, y, plane_z(x, y)])
    dsm, transform = rasterize_dsm(pts, 0.5, (0, 0, 40, 40), "mean")
    rng = np.random.default_rng(0)
    xy = rng.uniform(0.25, 39.75, (5000, 2))  # within the outermost cell centres
    np.testing.assert_allclose(sample_heights(dsm, xy, transform), plane_z(xy[:, 0], xy[:, 1]), atol=2e-4)
    # From the points: the highest of the 8 nearest within 0.2 m, high by at most |grad| * 0.2.
    z = sample_heights(pts, xy, k=8, radius_m=0.2)
    err = z - plane_z(xy[:, 0], xy[:, 1])
    assert err.max() <= np.hypot(0.3, 0.1) * 0.2 + 1e-9
    assert err.min() > -0.02 and np.median(err) > 0
    # Off the DSM, or no point within the radius: NaN.
    far = np.array([[-5.0, 10.0], [10.0, 45.0]])
    assert np.isnan(sample_heights(dsm, far, transform)).all()
    assert np.isnan(sample_heights(pts, far, radius_m=0.2)).all()


def test_heights_at_a_roof_edge_are_roof_or_ground_never_between():
    pts = box_scene(5.0)
    dsm, transform = rasterize_dsm(pts, 0.5)
    x = np.arange(10.0, 30.0, 0.05) + 0.01
    xy = np.column_stack([x, np.full_like(x, 20.0)])
    z = sample_heights(dsm, xy, transform)
    assert set(np.unique(np.round(z, 6))) == {0.0, 5.0}
    # The pixel takes the height of the cell it falls in: the edge is exact to the cell grid.
    np.testing.assert_array_equal(z, np.where((x > 15) & (x < 25), 5.0, 0.0))
    # Plain bilinear would put pixels on an invented slope down the wall.
    blended = sample_dsm(dsm, transform, xy[:, 0], xy[:, 1], edge_step_m=None)
    assert ((blended > 0.5) & (blended < 4.5)).sum() >= 8
    # From the points: roofs dilated by at most the radius.
    zp = sample_heights(pts, xy, k=8, radius_m=0.3)
    assert (zp[(x > 15) & (x < 25)] == 5.0).all()
    assert (zp[(x < 14.7) | (x > 25.3)] == 0.0).all()


def test_point_cloud_is_used_in_world_coordinates():
    pts = box_scene(5.0) + [600000.0, 4500000.0, 200.0]
    origin = np.array([600000.0, 4500000.0, 0.0])
    dsm_c, t_c = rasterize_dsm(PointCloud(xyz=pts - origin, origin=origin), 0.5)
    dsm_a, t_a = rasterize_dsm(pts, 0.5)
    assert t_c == t_a and t_a.x0 == 600000.0 and t_a.y0 == 4500040.0
    np.testing.assert_array_equal(dsm_c, dsm_a)


def test_footprint_overlap_fractions():
    swath = Affine(0.0, 1.0, 0.0, 10.0, 0.0, -1.0)  # 10 rows x 20 cols: x 0..20, y 0..10
    assert footprint_overlap(swath, (10, 20), (10.0, -5.0, 30.0, 20.0)) == pytest.approx(0.5)
    assert footprint_overlap(swath, (10, 20, 224), (-1.0, -1.0, 21.0, 11.0)) == 1.0
    assert footprint_overlap(swath, (10, 20), (100.0, 100.0, 200.0, 200.0)) == 0.0
    # A 10 m square rotated 45 deg, centred on the box corner: exactly a quarter inside.
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    x0, y0 = -5 * (c + s), -5 * (s - c)
    rotated = Affine(x0, c, s, y0, s, -c)
    assert footprint_overlap(rotated, (10, 10), (0.0, 0.0, 100.0, 100.0)) == pytest.approx(0.25)
    # Bounds from the points themselves.
    pts = np.array([[10.0, -5.0, 0.0], [30.0, 20.0, 1.0]])
    assert footprint_overlap(swath, (10, 20), pts) == pytest.approx(0.5)


def test_check_footprint_overlap_names_the_swath():
    swath = Affine(0.0, 1.0, 0.0, 10.0, 0.0, -1.0)
    assert check_footprint_overlap("a.hdr", swath, (10, 20), (10.0, -5.0, 30.0, 20.0)) == pytest.approx(0.5)
    with pytest.raises(InputError) as err:
        check_footprint_overlap("swath_03.hdr", swath, (10, 20), (5e5, 4e6, 5.1e5, 4.1e6))
    assert str(err.value).startswith("swath_03.hdr: swath footprint overlaps the point cloud by only 0.0 %")
    assert "\n" not in str(err.value)


def test_dsm_of_real_classified_lidar(shared_data):
    cloud = read_point_cloud(shared_data / CLASSIFIED_LAS, origin="auto")
    xyz = cloud.xyz + cloud.origin
    cls = cloud.classification
    dsm, transform, count = rasterize_dsm(cloud, 1.0, return_count=True)
    assert not np.isnan(dsm).any() and count.sum() == len(xyz)
    # Every point is at or below its cell's top, and the top is a point's height.
    col, row = transform.map_to_pixel(xyz[:, 0], xyz[:, 1])
    top = dsm[row.astype(int), col.astype(int)]
    assert (xyz[:, 2] <= top + 1e-3).all()
    assert dsm.max() == pytest.approx(xyz[:, 2].max(), abs=1e-3)
    # Ground points in cells with only ground: the DSM reads them back within the ground's
    # own relief in a 1 m cell; roofs stand metres above the ground around them.
    z_at = sample_heights(dsm, xyz[:, :2], transform)
    ground = cls == 2
    lin = row.astype(int) * dsm.shape[1] + col.astype(int)
    others = np.bincount(lin[~ground], minlength=dsm.size)
    open_ground = ground & (others[lin] == 0)  # under no tree or roof
    assert open_ground.sum() > 2000
    assert np.median(np.abs(z_at[open_ground] - xyz[open_ground, 2])) < 0.2
    assert np.median(z_at[cls == 6]) - np.median(xyz[ground, 2]) > 3.0
    # The cloud covers the DSM's own footprint.
    assert footprint_overlap(transform, dsm.shape, xyz) > 0.95


def test_linear_fill_of_collinear_cells_falls_back_to_nearest():
    """Filled cells on one line cannot be triangulated (Qhull's error): the holes get the
    nearest cell's height, exactly as fill="nearest" gives them."""
    # three points on a north-south line: one column of cells, three of them empty
    pts = np.array([[0.25, 0.25, 1.0], [0.25, 1.75, 3.0], [0.25, 2.75, 5.0]])
    bounds = (0.0, 0.0, 0.5, 3.0)
    linear, t = rasterize_dsm(pts, 0.5, bounds=bounds, fill="linear")
    nearest, _ = rasterize_dsm(pts, 0.5, bounds=bounds, fill="nearest")
    holes, _ = rasterize_dsm(pts, 0.5, bounds=bounds, fill="none")
    assert linear.shape == (6, 1) and np.isnan(holes).sum() == 3
    np.testing.assert_array_equal(linear, nearest)
    assert set(np.unique(linear).tolist()) == {1.0, 3.0, 5.0}




def test_height_step_raster_marks_one_cell_around_walls():
    grid, _ = _box_dsm()
    step = height_step_raster(grid, 0.5)
    roof = grid > 0
    from scipy import ndimage
    ring = np.ones((3, 3))
    wall = ndimage.binary_dilation(roof, ring) & ~ndimage.binary_erosion(roof, ring,
                                                                          border_value=1)
    np.testing.assert_array_equal(step, wall)
    assert not height_step_raster(grid, 5.0).any()


def test_gap_limited_fill_equals_scipy_distance_transform():
    """rasterize_dsm's one feature transform gives the fill of ``distance_transform_edt``'s
    indices and the gap distance of ``distance_transform_edt(sampling=cell)``, cell for cell."""
    from scipy import ndimage

    rng = np.random.default_rng(5)
    n = 40000
    xyz = np.column_stack([rng.uniform(0, 30, n), rng.uniform(0, 20, n), rng.normal(0, 1, n)])
    # holes of several sizes: a disc, a strip, and sparse points
    keep = (np.hypot(xyz[:, 0] - 10, xyz[:, 1] - 10) > 3.0) & ~((xyz[:, 0] > 20) & (xyz[:, 0] < 21.3))
    keep &= ~((xyz[:, 1] > 15) & (rng.uniform(size=n) < 0.97))
    xyz = xyz[keep]
    cell, gap = 0.2, 0.7
    got, transform = rasterize_dsm(xyz, cell, bounds=(0.0, 0.0, 30.0, 20.0),
                                   max_fill_distance_m=gap)
    bare, _ = rasterize_dsm(xyz, cell, bounds=(0.0, 0.0, 30.0, 20.0), fill="none")
    empty = np.isnan(bare)
    assert 0.05 < empty.mean() < 0.5
    ir, ic = ndimage.distance_transform_edt(empty, return_distances=False, return_indices=True)
    want = bare.copy()
    want[empty] = bare[ir[empty], ic[empty]]
    want[ndimage.distance_transform_edt(empty, sampling=cell) > gap] = np.nan
    assert np.isnan(got).any() and np.array_equal(got, want, equal_nan=True)


def test_height_step_raster_equals_the_float64_filters():
    from scipy import ndimage

    rng = np.random.default_rng(6)
    grid = (rng.normal(0, 0.3, (60, 50)) + 5 * (rng.uniform(size=(60, 50)) < 0.05)).astype(np.float32)
    grid[rng.uniform(size=grid.shape) < 0.1] = np.nan
    grid[0, :] = np.inf
    g = np.where(np.isfinite(grid), grid, np.nan).astype(np.float64)
    hi = ndimage.maximum_filter(np.where(np.isnan(g), -np.inf, g), size=3, mode="nearest")
    lo = ndimage.minimum_filter(np.where(np.isnan(g), np.inf, g), size=3, mode="nearest")
    with np.errstate(invalid="ignore"):
        want = (hi - lo) > 0.5
    for dsm in (grid, grid.astype(np.float64)):
        got = height_step_raster(dsm, 0.5)
        assert got.any() and np.array_equal(got, want)
