# SPDX-License-Identifier: GPL-3.0-or-later
"""The pipeline's own building blocks on analytic ground truth: edge-aware normals, the noise
floor, shadows on the DSM grid with their margin, the height-step mask, and the on-the-fly
reductions (normal-error histogram, forecast reducer) against the computations they replace."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spectral_brdf.core import dsm, forecast, normals, shadows
from spectral_brdf.core.binning import BinGrid
from spectral_brdf.core.pipeline import (AngleHistogram, ForecastReducer, PipelineOptions,
                                         geometry_rules, height_step_raster, refine_normals,
                                         shadow_raster)
from spectral_brdf.core.solar import sun_vector
from spectral_brdf.core.validation import angle_errors_deg, summary_deg


def _grid_cloud(height_fn, size_m=(8.0, 8.0), spacing=0.1, noise_m=0.0, seed=0):
    """A jittered grid of points over [0, sx] x [0, sy] on z = height_fn(x, y)."""
    rng = np.random.default_rng(seed)
    nx, ny = int(size_m[0] / spacing), int(size_m[1] / spacing)
    ii, jj = np.meshgrid(np.arange(nx), np.arange(ny))
    x = (ii.ravel() + rng.uniform(0, 1, ii.size)) * spacing
    y = (jj.ravel() + rng.uniform(0, 1, ii.size)) * spacing
    z = height_fn(x, y) + (rng.normal(0, noise_m, x.size) if noise_m else 0.0)
    return np.column_stack([x, y, z]), size_m[0] * size_m[1]


def _setup(height_fn, noise_m=0.0, **kw):
    pts, area = _grid_cloud(height_fn, noise_m=noise_m, **kw)
    index = normals.build_neighbour_index(pts)
    grid, transform = dsm.rasterize_dsm(pts, 0.1)
    rules = geometry_rules(index, pts.shape[0], area, 30)
    return index, grid, transform, rules


def _estimate(index, grid, transform, rules, x, y):
    z = dsm.sample_heights(grid, np.column_stack([x, y]), transform)
    pos = np.column_stack([x, y, z])
    n0, sv0 = normals.estimate_normals(index, pos, k=30, return_quality=True)
    n, sv, refined = refine_normals(index, grid, transform, pos, n0, sv0, rules)
    return n0, n, sv, refined


def test_noise_floor_and_knn_radius_of_a_noisy_plane():
    sigma = 0.02
    index, _, _, rules = _setup(lambda x, y: 0.1 * x, noise_m=sigma)
    assert rules.knn_radius_m == pytest.approx(math.sqrt(30 / (math.pi * 100.0)), rel=1e-9)
    # kNN PCA of a noisy disc: lambda0 ~ sigma^2 cos^2(slope), lambda1 + lambda2 ~ R^2 / 2
    predicted = 2 * (sigma * math.cos(math.atan(0.1))) ** 2 / rules.knn_radius_m ** 2
    assert rules.variation_floor == pytest.approx(predicted, rel=0.3)
    assert rules.refine_tolerance_m == pytest.approx(3 * sigma, rel=0.3)
    # a noise-free plane has no floor: the absolute terms decide
    _, _, _, clean = _setup(lambda x, y: 0.1 * x)
    assert clean.variation_floor < 1e-9
    assert clean.refine_trigger == pytest.approx(1e-4, rel=1e-3)
    assert clean.rough_max == pytest.approx(PipelineOptions().rough_variation, rel=1e-6)


@pytest.mark.parametrize("step_m", [0.04, 0.11, 0.15])
def test_refined_normals_at_a_kerb_are_vertical(step_m):
    """Two horizontal levels: the centred kNN plane tilts across the step, the refined one not."""
    index, grid, transform, rules = _setup(lambda x, y: np.where(x < 4.0, step_m, 0.0))
    x = np.repeat(np.arange(3.55, 4.5, 0.1), 20)
    y = np.tile(np.linspace(2.0, 6.0, 20), x.size // 20)
    n0, n, _, refined = _estimate(index, grid, transform, rules, x, y)
    up = np.tile([0.0, 0.0, 1.0], (x.size, 1))
    before, after = angle_errors_deg(n0, up), angle_errors_deg(n, up)
    assert before.max() > 3.0                      # the centred planes tilt across the step
    assert after.max() < 0.05
    assert refined[before > 0.1].all() and not refined[before < 1e-3].any()


def test_refined_normals_at_a_ridge_take_their_own_facet():
    slope = math.radians(30.0)
    index, grid, transform, rules = _setup(lambda x, y: 3.0 - np.abs(x - 4.0) * math.tan(slope))
    x = np.repeat(np.array([3.65, 3.75, 3.85, 3.95, 4.05, 4.15, 4.25, 4.35]), 10)
    y = np.tile(np.linspace(2.0, 6.0, 10), 8)
    n0, n, _, refined = _estimate(index, grid, transform, rules, x, y)
    left = np.tile([-math.sin(slope), 0.0, math.cos(slope)], (x.size, 1))
    right = left * [-1.0, 1.0, 1.0]
    own = np.where(x[:, None] < 4.0, left, right)
    before, after = angle_errors_deg(n0, own), angle_errors_deg(n, own)
    assert before.max() > 10.0                     # next to the ridge the planes blend
    clear = np.abs(x - 4.0) > 0.1
    assert after[clear].max() < 0.5 and np.median(after[clear]) < 0.01
    # half a pixel from the ridge either facet fits the DSM: a facet, never a blend
    either = np.minimum(angle_errors_deg(n, left), angle_errors_deg(n, right))
    assert either.max() < 0.5


def test_refinement_leaves_smooth_curved_surfaces_alone():
    """A dome of radius 6 m (a crown-like surface): refinement changes few normals and never
    makes the median error worse."""
    r = 6.0
    index, grid, transform, rules = _setup(
        lambda x, y: np.sqrt(np.maximum(r * r - (x - 4) ** 2 - (y - 4) ** 2, 0.0)) - r + 2.0)
    rng = np.random.default_rng(1)
    x, y = rng.uniform(2.5, 5.5, 400), rng.uniform(2.5, 5.5, 400)
    n0, n, _, refined = _estimate(index, grid, transform, rules, x, y)
    z = np.sqrt(r * r - (x - 4) ** 2 - (y - 4) ** 2)
    radial = np.column_stack([x - 4, y - 4, z]) / r
    assert refined.mean() < 0.1
    assert np.median(angle_errors_deg(n, radial)) <= np.median(angle_errors_deg(n0, radial)) + 1e-6


def _box_dsm(cell=0.1, size=20.0, box=(8.0, 12.0, 8.0, 12.0), height=3.0):
    n = int(size / cell)
    x = (np.arange(n) + 0.5) * cell
    xx, yy = np.meshgrid(x, x[::-1])
    inside = (xx > box[0]) & (xx < box[1]) & (yy > box[2]) & (yy < box[3])
    grid = np.where(inside, height, 0.0).astype(np.float32)
    from spectral_brdf.core.io.georef import Affine
    return grid, Affine(0.0, cell, 0.0, size, 0.0, -cell)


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
        direct = shadows.cast_shadow_mask(grid, transform, sun, pos).reshape(rows, cols)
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


def test_angle_histogram_matches_numpy_percentiles():
    rng = np.random.default_rng(3)
    e = np.abs(rng.normal(0, 2.0, 200_001))
    h = AngleHistogram()
    for part in np.array_split(e, 7):
        h.add(part)
    h.add(np.array([np.nan]))
    s, ref = h.summary(), summary_deg(e)
    assert s["count"] == ref["count"] == e.size
    assert s["median_deg"] == pytest.approx(ref["median_deg"], abs=1e-3)
    assert s["p95_deg"] == pytest.approx(ref["p95_deg"], abs=1e-3)
    other = AngleHistogram()
    other.add(e[:10])
    other.merge(h)
    assert other.summary()["count"] == e.size + 10
    assert math.isnan(AngleHistogram().summary()["median_deg"])


def test_forecast_reducer_keeps_the_occupation_exactly():
    grid = BinGrid((0.0, 20.0, 40.0, 60.0, 80.0), 16, 16)
    rng = np.random.default_rng(4)
    m = 60_000
    tilt = np.radians(rng.uniform(0, 50, m))
    az = rng.uniform(0, 2 * np.pi, m)
    n = np.column_stack([np.sin(tilt) * np.sin(az), np.sin(tilt) * np.cos(az), np.cos(tilt)])
    view_t = np.radians(rng.uniform(0, 20, m))
    view_a = rng.uniform(0, 2 * np.pi, m)
    w_o = np.column_stack([np.sin(view_t) * np.sin(view_a), np.sin(view_t) * np.cos(view_a),
                           np.cos(view_t)])
    n32, w32 = n.astype(np.float32), w_o.astype(np.float32)
    plan = forecast.plan_flights(54.62, 137.51, n_flights=4)
    reducer = ForecastReducer(grid, plan)
    for part in range(0, m, 7_000):
        reducer.add(n32[part:part + 7_000], w32[part:part + 7_000])
    kept_n, kept_w = reducer.samples()
    assert kept_n.shape[0] <= 2 * 4 * grid.n_cells
    assert kept_n.shape[0] < m / 5
    full = forecast.forecast_occupation(n32, w32, plan, grid)
    reduced = forecast.forecast_occupation(kept_n, kept_w, plan, grid)
    assert reduced["table4_occupation_pct"] == full["table4_occupation_pct"]
    assert reduced["occupation"] == full["occupation"]
    assert reduced["normal_coverage"] == full["normal_coverage"]


def test_bounded_trimming_equals_the_binning_rule(tmp_path):
    from spectral_brdf.core.binning import SampleStore, trimmed_stats
    from spectral_brdf.core.pipeline import trimmed_stats_bounded

    grid = BinGrid((0.0, 20.0, 40.0, 60.0, 80.0), 4, 4)
    rng = np.random.default_rng(7)
    store = SampleStore(tmp_path / "store", 5, chunk_rows=997)
    for _ in range(9):
        n = 1500
        cells = rng.choice(grid.n_cells, n, p=np.linspace(1, 3, grid.n_cells) / np.linspace(
            1, 3, grid.n_cells).sum())
        values = rng.lognormal(0, 0.5, (n, 5)).astype(np.float32)
        values[::97] *= 10.0                  # outliers
        values[5::50] = values[4::50][: values[5::50].shape[0]]  # ties
        store.append(cells, values)
    store.flush()
    ref = trimmed_stats(store, grid, trim_fraction=0.1)
    for max_group in (100, 2000, 10**9):
        got = trimmed_stats_bounded(store, grid, tmp_path / f"work-{max_group}",
                                    trim_fraction=0.1, max_group=max_group)
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_allclose(got[1], ref[1], rtol=1e-12, equal_nan=True)
        np.testing.assert_allclose(got[2], ref[2], rtol=1e-10, equal_nan=True)
    assert ref[0].sum() < len(store)
