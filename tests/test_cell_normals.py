# SPDX-License-Identifier: GPL-3.0-or-later
"""Normals per DSM cell from moment images (core/cell_normals.py) on analytic ground truth:
the window size, planes of known normals with noise, a ridge, a kerb, a wall, a hole's edge,
and agreement with the per-sample kNN path (core/normals.py + core/geometry.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spectral_brdf.core import cell_normals as cn
from spectral_brdf.core import dsm, geometry, normals
from spectral_brdf.core.pipeline import PipelineOptions, run_survey
from spectral_brdf.core.validation import angle_errors_deg


def _grid_cloud(height_fn, size_m=8.0, spacing=0.1, noise_m=0.0, seed=0, keep=None):
    """A jittered grid of points over [0, size]^2 on z = height_fn(x, y)."""
    rng = np.random.default_rng(seed)
    n = int(size_m / spacing)
    ii, jj = np.meshgrid(np.arange(n), np.arange(n))
    x = (ii.ravel() + rng.uniform(0, 1, ii.size)) * spacing
    y = (jj.ravel() + rng.uniform(0, 1, ii.size)) * spacing
    z = height_fn(x, y) + (rng.normal(0, noise_m, x.size) if noise_m else 0.0)
    pts = np.column_stack([x, y, z])
    return pts if keep is None else pts[keep(x, y)]


def _both(pts, area_m2=64.0, cell_m=0.1, box_refine=False):
    """Cell normals, and the kNN path (estimate_normals + refine_normals) at every cell centre
    at its DSM height, as flat arrays, with the centres."""
    index = normals.build_neighbour_index(pts)
    grid, tr = dsm.rasterize_dsm(pts, cell_m)
    rules = geometry.geometry_rules(index, pts.shape[0], area_m2, 30)
    cells = cn.cell_normals(pts, grid, tr, rules, index, box_refine=box_refine)
    pending = cells.pending.ravel().copy()
    cells.fill_all()
    rr, cc = np.mgrid[0:grid.shape[0], 0:grid.shape[1]]
    pos = np.column_stack([tr.x0 + (cc.ravel() + 0.5) * cell_m,
                           tr.y0 - (rr.ravel() + 0.5) * cell_m, grid.ravel()])
    n0, sv0, as0 = normals.estimate_normals(index, pos, k=30, return_quality=True,
                                            return_support=True)
    n1, sv1, ref1 = geometry.refine_normals(index, grid, tr, pos, n0, sv0, rules)
    flat = dict(n=cells.normals.reshape(-1, 3),
                sv=cells.variation.ravel(), asym=cells.asymmetry.ravel().astype(np.float64),
                refined=cells.refined.ravel(), pending=pending)
    knn = dict(n=n1, sv=sv1, asym=as0, refined=ref1)
    return cells, flat, knn, pos, rules


def _inner(pos, margin=1.0, size=8.0):
    return ((pos[:, 0] > margin) & (pos[:, 0] < size - margin)
            & (pos[:, 1] > margin) & (pos[:, 1] < size - margin))


@pytest.mark.parametrize("radius_m, cell_m", [(0.309, 0.1), (0.5, 0.1), (0.27, 0.1),
                                              (0.31, 0.2)])
def test_window_has_the_area_of_the_knn_disc(radius_m, cell_m):
    a, t = cn.window_weights(radius_m, cell_m)
    area = (2 * a + 1) ** 2 + t * ((2 * a + 3) ** 2 - (2 * a + 1) ** 2)
    assert area == pytest.approx(math.pi * (radius_m / cell_m) ** 2, rel=1e-9)
    assert 0.0 < t <= 1.0


@pytest.mark.parametrize("gx, gy", [(0.0, 0.0), (0.3, 0.1), (-0.6, 0.4), (1.0, -1.2)])
def test_exact_planes_read_back(gx, gy):
    """Noise-free planes of slopes 0-57 deg: the cell normal is the plane's, every cell."""
    pts = _grid_cloud(lambda x, y: gx * x + gy * y)
    cells, flat, _, pos, _ = _both(pts)
    true = np.array([-gx, -gy, 1.0]) / math.sqrt(gx * gx + gy * gy + 1.0)
    err = angle_errors_deg(flat["n"], np.tile(true, (pos.shape[0], 1)))
    assert err.max() < 1e-3
    assert np.nanmax(flat["sv"]) < 1e-9
    assert not flat["refined"].any()
    assert cells.knn_cells < 0.05 * pos.shape[0]  # only the cloud's outer edge


@pytest.mark.parametrize("sigma_m", [0.005, 0.02])
def test_noisy_planes_as_accurate_as_knn(sigma_m):
    """Height noise on a tilted plane: the window holds k points on average, like the kNN
    disc, but reaches farther (its corners and the weighted outer ring lie 0.35-0.49 m out
    against the disc's 0.31 m), so its normal is less noisy than the kNN path's (which is
    1.05 x the least-squares prediction of a disc): measured 0.72 x the prediction."""
    gx, gy = 0.3, 0.1
    pts = _grid_cloud(lambda x, y: gx * x + gy * y, noise_m=sigma_m, seed=3)
    _, flat, knn, pos, rules = _both(pts)
    inner = _inner(pos)
    true = np.tile(np.array([-gx, -gy, 1.0]) / math.sqrt(gx * gx + gy * gy + 1.0),
                   (int(inner.sum()), 1))
    e_cells = np.median(angle_errors_deg(flat["n"][inner], true))
    e_knn = np.median(angle_errors_deg(knn["n"][inner], true))
    predicted = math.degrees(1.177 * 2 * sigma_m / (rules.knn_radius_m * math.sqrt(30)))
    assert e_knn == pytest.approx(predicted, rel=0.2)
    assert 0.6 * predicted <= e_cells <= 0.85 * e_knn
    # the same noise floor: the GeometryRules thresholds hold for both paths
    assert np.median(flat["sv"][inner]) == pytest.approx(np.median(knn["sv"][inner]), rel=0.2)


@pytest.mark.parametrize("box_refine", [False, True])
def test_ridge_cells_take_their_own_facet(box_refine):
    """A 30-degree gabled ridge: away from it every cell has its own facet's normal, at it
    a facet (a refined window or the kNN path), never a blend."""
    slope = math.radians(30.0)
    pts = _grid_cloud(lambda x, y: 3.0 - np.abs(x - 4.0) * math.tan(slope))
    _, flat, _, pos, _ = _both(pts, box_refine=box_refine)
    inner = _inner(pos)
    left = np.array([-math.sin(slope), 0.0, math.cos(slope)])
    right = left * [-1.0, 1.0, 1.0]
    own = np.where((pos[:, 0] < 4.0)[:, None], left, right)
    clear = inner & (np.abs(pos[:, 0] - 4.0) > 0.1)
    err = angle_errors_deg(flat["n"][clear], own[clear])
    assert err.max() < 0.5 and np.median(err) < 0.01
    near = inner & ~clear
    either = np.minimum(angle_errors_deg(flat["n"][near], np.tile(left, (near.sum(), 1))),
                        angle_errors_deg(flat["n"][near], np.tile(right, (near.sum(), 1))))
    assert either.max() < 1.0  # (the kNN path itself reads up to 0.8 deg at these cells)
    # the blended windows near the ridge were refined (shifted windows or kNN)
    assert flat["refined"][near].mean() > 0.9


@pytest.mark.parametrize("box_refine", [False, True])
@pytest.mark.parametrize("step_m", [0.11, 0.15])
def test_kerb_cells_are_vertical(step_m, box_refine):
    pts = _grid_cloud(lambda x, y: np.where(x < 4.0, step_m, 0.0))
    _, flat, _, pos, _ = _both(pts, box_refine=box_refine)
    inner = _inner(pos)
    up = np.tile([0.0, 0.0, 1.0], (int(inner.sum()), 1))
    assert angle_errors_deg(flat["n"][inner], up).max() < 0.05


def test_cells_next_to_a_wall_take_the_knn_path():
    """A 5 m step: a window over it holds two parallel layers whose PCA "plane" is a
    near-vertical one of low variation. Those cells take the kNN path, so they equal it."""
    pts = _grid_cloud(lambda x, y: np.where(x < 4.0, 5.0, 0.0))
    cells, flat, knn, pos, rules = _both(pts)
    inner = _inner(pos)
    near = inner & (np.abs(pos[:, 0] - 4.0) < 0.4)
    np.testing.assert_allclose(flat["n"][near], knn["n"][near], atol=1e-6)
    up = np.tile([0.0, 0.0, 1.0], (int(inner.sum()), 1))
    far = np.abs(pos[inner, 0] - 4.0) > 0.4
    assert angle_errors_deg(flat["n"][inner][far], up[far]).max() < 0.05


def test_hole_edge_is_one_sided():
    """A 3 x 3 m hole in a plane: cells beyond its edge are rejected by the asymmetry rule as
    on the kNN path, cells amid the points are not; on the straight edge ~0.6 (a half-window)."""
    def keep(x, y):
        return ~((x > 2.5) & (x < 5.5) & (y > 2.5) & (y < 5.5))
    pts = _grid_cloud(lambda x, y: 0.2 * x, keep=keep, noise_m=0.003)
    grid, tr = dsm.rasterize_dsm(pts, 0.1)  # no fill limit: the DSM bridges the hole
    index = normals.build_neighbour_index(pts)
    rules = geometry.geometry_rules(index, pts.shape[0], 64.0, 30)
    cells = cn.cell_normals(pts, grid, tr, rules, index)
    cells.fill_all()
    rows, cols = np.mgrid[0:grid.shape[0], 0:grid.shape[1]]
    x = tr.x0 + (cols + 0.5) * 0.1
    y = tr.y0 - (rows + 0.5) * 0.1
    mid = (y > 3.5) & (y < 4.5)
    asym = cells.asymmetry
    beyond = mid & (x > 2.6) & (x < 3.0)            # inside the hole, up to 0.5 m deep
    amid = mid & (x > 1.0) & (x < 2.0)              # >= 0.5 m from the edge
    edge = mid & (x > 2.4) & (x < 2.6)              # the two cells either side of the edge
    assert (asym[beyond] > rules.max_asymmetry).all()
    assert (asym[amid] < 0.2).all()
    assert np.median(asym[edge]) == pytest.approx(0.6, abs=0.1)


def test_agrees_with_the_knn_path_on_a_rough_scene():
    """Terrain with a kerb and noise: the two paths agree to a fraction of a degree."""
    pts = _grid_cloud(lambda x, y: 0.2 * np.sin(x) + 0.05 * y + np.where(x < 4.0, 0.12, 0.0),
                      noise_m=0.005, seed=5)
    _, flat, knn, pos, _ = _both(pts)
    inner = _inner(pos)
    d = angle_errors_deg(flat["n"][inner], knn["n"][inner])
    assert np.median(d) < 0.6 and np.percentile(d, 99) < 3.0
    both_ok = (flat["asym"][inner] <= 0.5) == (knn["asym"][inner] <= 0.5)
    assert both_ok.mean() > 0.999


def test_lookup_and_option_checks(tiny, tmp_path):
    """PipelineOptions(normals="cells") on the tiny demo meets the accuracy of the kNN path
    (docs/GEOMETRY.md: 1.24 vs 1.59 deg planar median, 0.97 vs 1.04 % BRDF median); an
    unknown value is refused."""
    s = run_survey(tiny / "survey.toml", tmp_path / "cells",
                   options=PipelineOptions(normals="cells"))
    v = s["validation"]
    assert s["geometry"]["normals"] == "cells"
    assert v["segmentation"]["overall_accuracy"] >= 0.98
    assert v["normals"]["median_deg"] <= 1.65
    assert v["normals"]["count"] > 140_000
    assert v["brdf"]["median_relative_error"] <= 0.0114
    assert v["brdf"]["cells"] >= 400
    with pytest.raises(ValueError, match="normals"):
        PipelineOptions(normals="x")


def test_knn_cells_are_computed_once_when_looked_up():
    """The kNN-path cells are pending until a sample asks; a lookup computes just those, the
    same values as computing all of them, and counts why each cell was left over."""
    pts = _grid_cloud(lambda x, y: np.where(x < 4.0, 5.0, 0.0) + 0.2 * np.sin(y),
                      noise_m=0.003)
    index = normals.build_neighbour_index(pts)
    grid, tr = dsm.rasterize_dsm(pts, 0.1)
    rules = geometry.geometry_rules(index, pts.shape[0], 64.0, 30)
    lazy = cn.cell_normals(pts, grid, tr, rules, index)
    full = cn.cell_normals(pts, grid, tr, rules, index)
    n_pending = int(lazy.pending.sum())
    assert sum(lazy.pending_reasons.values()) == n_pending
    assert lazy.pending_reasons["span"] > 0         # the cells next to the 5 m step
    rows, cols = np.nonzero(lazy.pending)
    ask = slice(0, rows.size, 3)
    # every asked cell three times over: computed once
    r3, c3 = np.tile(rows[ask], 3), np.tile(cols[ask], 3)
    n_lazy, sv_lazy, as_lazy, ref_lazy = lazy.lookup(r3, c3)
    assert lazy.knn_cells == rows[ask].size
    assert int(lazy.pending.sum()) == n_pending - rows[ask].size
    full.fill_all()
    n_full, sv_full, as_full, ref_full = full.lookup(r3, c3)
    np.testing.assert_array_equal(n_lazy, n_full)
    np.testing.assert_array_equal(sv_lazy, sv_full)
    np.testing.assert_array_equal(as_lazy, as_full)
    np.testing.assert_array_equal(ref_lazy, ref_full)
    assert np.isfinite(n_lazy).all()
