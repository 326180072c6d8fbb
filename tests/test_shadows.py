# SPDX-License-Identifier: GPL-3.0-or-later
"""Cast shadows over a DSM: shadow lengths h / tan(e), the azimuth convention, no false shadows."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spectral_brdf.core.dsm import rasterize_dsm, sample_heights
from spectral_brdf.core.io.georef import Affine
from spectral_brdf.core.shadows import cast_shadow_mask, shadow_raster
from spectral_brdf.core.solar import sun_vector
from box_dsm import box_dsm as _box_dsm

CELL_M = 0.25
BOX = (25.0, 35.0, 25.0, 35.0)  # xmin, xmax, ymin, ymax
HEIGHT_M = 6.0


def sun(elevation_deg, azimuth_deg):
    """DESIGN.md: w_i = (cos e sin a, cos e cos a, sin e), compass azimuth clockwise from north."""
    e, a = np.radians(elevation_deg), np.radians(azimuth_deg)
    return np.array([np.cos(e) * np.sin(a), np.cos(e) * np.cos(a), np.sin(e)])


def box_dsm(height_m=HEIGHT_M, size_m=60.0):
    """North-up DSM over x, y in [0, 60] m: flat ground at 0 and a box on cells inside BOX."""
    n = int(size_m / CELL_M)
    transform = Affine(0.0, CELL_M, 0.0, size_m, 0.0, -CELL_M)
    x, y = transform.centre_grid(n, n)
    xmin, xmax, ymin, ymax = BOX
    inside = (x > xmin) & (x < xmax) & (y > ymin) & (y < ymax)
    return np.where(inside, height_m, 0.0).astype(np.float32), transform


def ground_line(axis, start, stop):
    """Ground samples every 5 cm through the box's middle, along x (axis 0) or y (axis 1)."""
    t = np.arange(start, stop, 0.05) + 0.01
    mid = np.full_like(t, 30.0)
    xy = np.column_stack([t, mid]) if axis == 0 else np.column_stack([mid, t])
    return t, np.column_stack([xy, np.zeros_like(t)])


@pytest.mark.parametrize("elevation_deg", [20.0, 30.0, 45.0, 60.0])
@pytest.mark.parametrize(
    "azimuth_deg,axis,side",
    [(90.0, 0, "west"), (270.0, 0, "east"), (180.0, 1, "north"), (0.0, 1, "south")],
)
def test_shadow_length_is_h_over_tan_e_away_from_the_sun(elevation_deg, azimuth_deg, axis, side):
    dsm, transform = box_dsm()
    length_m = HEIGHT_M / np.tan(np.radians(elevation_deg))
    tol_m = 0.1
    w_i = sun(elevation_deg, azimuth_deg)
    # Samples from wall to 25 m out, on the side away from the sun, and on the sun's side.
    if side in ("west", "south"):
        t, away = ground_line(axis, 0.0, 25.0)
        dist_away = 25.0 - t
        t2, toward = ground_line(axis, 35.0, 60.0)
    else:
        t, away = ground_line(axis, 35.0, 60.0)
        dist_away = t - 35.0
        t2, toward = ground_line(axis, 0.0, 25.0)
    mask = cast_shadow_mask(dsm, transform, w_i, away, tolerance_m=tol_m)
    # The shadow is one connected band from the wall out, as long as h / tan(e) (less the
    # tolerance) to within half a cell (the bilinear wall) plus one march step (half a cell).
    assert mask[np.argmin(dist_away)]
    measured_m = dist_away[mask].max()
    expected_m = (HEIGHT_M - tol_m) / np.tan(np.radians(elevation_deg))
    assert abs(measured_m - expected_m) <= CELL_M + 0.02, (measured_m, expected_m, length_m)
    assert mask[dist_away < measured_m - 0.05].all()
    assert not cast_shadow_mask(dsm, transform, w_i, toward, tolerance_m=tol_m).any()


def test_diagonal_sun_matches_the_analytic_shadow_polygon():
    dsm, transform = box_dsm()
    elevation_deg, azimuth_deg = 40.0, 135.0  # south-east sun: the shadow falls north-west
    w_i = sun(elevation_deg, azimuth_deg)
    rng = np.random.default_rng(0)
    xy = rng.uniform(10.0, 50.0, (20000, 2))
    xmin, xmax, ymin, ymax = BOX
    on_box = (xy[:, 0] > xmin) & (xy[:, 0] < xmax) & (xy[:, 1] > ymin) & (xy[:, 1] < ymax)
    pos = np.column_stack([xy, np.where(on_box, HEIGHT_M, 0.0)])
    mask = cast_shadow_mask(dsm, transform, w_i, pos)
    # Truth: a ground point is shadowed when its ray toward the sun enters the box's footprint
    # (slab intersection) while still below the roof.
    u = w_i[:2] / np.hypot(*w_i[:2])
    tan_e = np.tan(np.radians(elevation_deg))

    def analytic(grow_m, top_m):
        lo = np.array([xmin, ymin]) - grow_m
        hi = np.array([xmax, ymax]) + grow_m
        t1, t2 = (lo - xy) / u, (hi - xy) / u
        t_in = np.minimum(t1, t2).max(axis=1)
        t_out = np.maximum(t1, t2).min(axis=1)
        return ~on_box & (t_in <= t_out) & (t_out > 0) & (np.maximum(t_in, 0) * tan_e < top_m)

    truth = analytic(0.0, HEIGHT_M - 0.1)
    assert truth.sum() > 1000
    # Measured 99.7 % agreement; every disagreement is within a cell of the outline: the mask
    # contains the shadow of the box shrunk by one cell and lies within that of it grown by one.
    assert np.mean(mask == truth) > 0.99
    assert (mask >= analytic(-CELL_M, HEIGHT_M - 0.1 - CELL_M * tan_e)).all()
    assert (mask <= analytic(CELL_M, HEIGHT_M)).all()
    # The shadow lies north-west of the box, never south-east of it.
    assert not mask[(xy[:, 0] > xmax) & (xy[:, 1] < ymin)].any()
    assert mask[(xy[:, 0] < xmin) & (xy[:, 1] > ymax)].any()


def test_no_shadow_on_open_ground_flat_tilted_or_rough():
    rng = np.random.default_rng(1)
    n = 240
    transform = Affine(500000.0, CELL_M, 0.0, 4500060.0, 0.0, -CELL_M)
    x, y = transform.centre_grid(n, n)
    flat = np.full((n, n), 312.0, np.float32)
    # A slope rising 20 deg toward the sun (azimuth 135), sun at 30 deg: sunlit, no self-shadow.
    slope = np.tan(np.radians(20.0))
    u = np.array([np.sin(np.radians(135)), np.cos(np.radians(135))])
    tilted = (312.0 + slope * ((x - 500000.0) * u[0] + (y - 4500000.0) * u[1])).astype(np.float32)
    rough = flat + rng.normal(0.0, 0.02, (n, n)).astype(np.float32)
    xy = np.column_stack([rng.uniform(500000.0, 500060.0, 5000), rng.uniform(4500000.0, 4500060.0, 5000)])
    for dsm in (flat, tilted, rough):
        z = sample_heights(dsm, xy, transform)
        mask = cast_shadow_mask(dsm, transform, sun(30.0, 135.0), np.column_stack([xy, z]))
        assert not mask.any()
    # The same slope steeper than the sun (40 deg > 30 deg) faces away from it: the roof
    # behind shadows it (this is the attached shadow, which reads as shadowed too).
    steep = (312.0 + np.tan(np.radians(40.0)) * ((x - 500000.0) * u[0] + (y - 4500000.0) * u[1])).astype(np.float32)
    inner = (xy[:, 0] < 500050.0) & (xy[:, 1] > 4500010.0)  # not at the raster's sunward edge
    z = sample_heights(steep, xy, transform)
    assert cast_shadow_mask(steep, transform, sun(30.0, 135.0), np.column_stack([xy, z]))[inner].all()


def test_roof_samples_and_special_suns():
    dsm, transform = box_dsm()
    rng = np.random.default_rng(2)
    roof = np.column_stack([rng.uniform(25.1, 34.9, (500, 2)), np.full(500, HEIGHT_M)])
    for e, a in ((10.0, 0.0), (30.0, 200.0), (70.0, 300.0)):
        assert not cast_shadow_mask(dsm, transform, sun(e, a), roof).any()
    ground = np.array([[20.0, 30.0, 0.0], [50.0, 50.0, 0.0], [np.nan, 1.0, 0.0]])
    np.testing.assert_array_equal(cast_shadow_mask(dsm, transform, sun(-5.0, 90.0), ground), [True, True, False])
    np.testing.assert_array_equal(cast_shadow_mask(dsm, transform, [0.0, 0.0, 2.0], ground), [False] * 3)
    # max_distance_m cuts the march: 5 m from the wall under a 20 deg sun (shadow 16.5 m).
    p = np.array([[20.0, 30.0, 0.0]])
    assert cast_shadow_mask(dsm, transform, sun(20.0, 90.0), p)[0]
    assert not cast_shadow_mask(dsm, transform, sun(20.0, 90.0), p, max_distance_m=4.0)[0]


def test_chunking_does_not_change_the_mask():
    dsm, transform = box_dsm()
    rng = np.random.default_rng(3)
    pos = np.column_stack([rng.uniform(0, 60, (3000, 2)), np.zeros(3000)])
    ref = cast_shadow_mask(dsm, transform, sun(25.0, 250.0), pos)
    assert 100 < ref.sum() < 2900
    np.testing.assert_array_equal(cast_shadow_mask(dsm, transform, sun(25.0, 250.0), pos, chunk_size=7), ref)


def test_shadows_from_a_rasterized_point_cloud_box():
    """End to end: points -> DSM -> heights -> shadows, sun in the south at 35 deg."""
    g = (np.arange(600) + 0.5) * 0.1
    x, y = (v.ravel() for v in np.meshgrid(g, g))
    xmin, xmax, ymin, ymax = BOX
    inside = (x > xmin) & (x < xmax) & (y > ymin) & (y < ymax)
    pts = np.column_stack([x, y, np.where(inside, HEIGHT_M, 0.0)])
    dsm, transform = rasterize_dsm(pts, 0.5)
    t = np.arange(35.0, 60.0, 0.05) + 0.01  # north of the box
    xy = np.column_stack([np.full_like(t, 30.0), t])
    pos = np.column_stack([xy, sample_heights(dsm, xy, transform)])
    mask = cast_shadow_mask(dsm, transform, sun(35.0, 180.0), pos)
    expected_m = (HEIGHT_M - 0.1) / np.tan(np.radians(35.0))
    assert abs((t[mask] - 35.0).max() - expected_m) <= 0.5




def _box_and_bumps(cell=0.1, size=20.0):
    """Two boxes, a pyramid and a cylinder on a tilted plane, north-up, square cells."""
    n = int(size / cell)
    x = (np.arange(n) + 0.5) * cell
    xx, yy = np.meshgrid(x, x[::-1])
    z = 0.05 * xx + 0.02 * yy
    z = np.where((xx > 8) & (xx < 12) & (yy > 8) & (yy < 12), 3.0, z)
    z = np.where((xx > 3) & (xx < 4) & (yy > 14) & (yy < 18), 5.0, z)
    z = np.maximum(z, 2.5 - 1.2 * np.maximum(np.abs(xx - 15), np.abs(yy - 5)))
    z = np.where(np.hypot(xx - 5, yy - 5) < 1.0, 4.0, z)
    from spectral_brdf.core.io.georef import Affine
    return z.astype(np.float32), Affine(600000.0, cell, 0.0, 4500000.0 + size, 0.0, -cell)


def test_shadow_raster_is_the_ray_test_at_cell_centres():
    grid, transform = _box_and_bumps()
    rows, cols = grid.shape
    cc, rr = np.meshgrid(np.arange(cols) + 0.5, np.arange(rows) + 0.5)
    x, y = transform.pixel_to_map(cc.ravel(), rr.ravel())
    pos = np.column_stack([x, y, grid.ravel()])
    from scipy import ndimage
    for el, az in ((54.62, 137.51), (30.0, 45.0), (40.0, 0.0), (60.0, 270.0), (20.0, 200.0)):
        sun = sun_vector(el, az)
        direct = cast_shadow_mask(grid, transform, sun, pos).reshape(rows, cols)
        np.testing.assert_array_equal(shadow_raster(grid, transform, sun, method="march"), direct)
        sweep = shadow_raster(grid, transform, sun)
        assert direct.mean() > 0.02
        diff = sweep != direct
        if az % 90 == 0:    # lines through the cell centres: the same samples as the march
            assert not diff.any()
        assert diff.mean() < 0.005
        outline = ndimage.binary_dilation(direct, np.ones((3, 3))) & ~ndimage.binary_erosion(
            direct, np.ones((3, 3)), border_value=1)
        assert not (diff & ~outline).any()
    # degenerate suns: at the zenith nothing, below the horizon everything
    assert not shadow_raster(grid, transform, [0.0, 0.0, 1.0]).any()
    assert shadow_raster(grid, transform, [1.0, 0.0, -0.1]).all()


def test_shadow_margin_is_a_disc_dilation():
    grid, transform = _box_dsm()
    sun = sun_vector(40.0, 135.0)
    base = shadow_raster(grid, transform, sun, 0.0)
    wide = shadow_raster(grid, transform, sun, 0.2)
    assert (wide >= base).all()
    from scipy import ndimage
    dist_cells = ndimage.distance_transform_edt(~base)
    added = wide & ~base
    assert added.any()
    assert dist_cells[added].max() <= 2.0 + 1e-9        # within 0.2 m (2 cells)
    assert (wide[dist_cells <= 2.0]).all()                # and everything within 0.2 m
    # the margin covers the shadow the ray test finds short (docs/GEOMETRY.md: ~half a cell
    # plus tolerance / tan(e)): the analytic shadow of the box lies inside the widened mask
    rows, cols = grid.shape
    cc, rr = np.meshgrid(np.arange(cols) + 0.5, np.arange(rows) + 0.5)
    x, y = transform.pixel_to_map(cc, rr)
    u = sun[:2] / np.linalg.norm(sun[:2])
    length = 3.0 / math.tan(math.radians(40.0))
    analytic = np.zeros_like(base)
    for t in np.linspace(0.0, length, 200):   # the box swept away from the sun
        xs, ys = x + t * u[0], y + t * u[1]
        analytic |= (xs > 8.0) & (xs < 12.0) & (ys > 8.0) & (ys < 12.0)
    analytic &= grid == 0
    assert np.mean(wide[analytic]) > 0.999
    assert np.mean(base[analytic]) < 0.99


def test_sweep_blocks_on_threads_give_the_serial_raster(monkeypatch):
    """The sweep's blocks run on two threads: the same raster as one thread, for blocks small
    enough that each phase has many; ``poll`` is called in block order up to 1."""
    from spectral_brdf.core import shadows

    grid, transform = _box_and_bumps()
    for el, az in ((54.62, 137.51), (30.0, 45.0), (25.0, 300.0)):
        sun = sun_vector(el, az)
        runs = {}
        for threads in (1, 2):
            monkeypatch.setattr(shadows, "_THREADS", threads)
            polls = []
            u = sun / np.linalg.norm(sun)
            runs[threads] = shadows._shadow_sweep(grid, float(transform.dx_col), u,
                                                  float(np.hypot(u[0], u[1])), 0.1,
                                                  polls.append, max_block=2048)
            assert len(polls) > 20 and polls == sorted(polls) and polls[-1] == 1.0
        assert runs[1].mean() > 0.02 and np.array_equal(runs[1], runs[2])
