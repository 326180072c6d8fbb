# SPDX-License-Identifier: GPL-3.0-or-later
"""Normal quality rules and edge-aware normals (core/geometry.py) on analytic ground truth:
the noise floor of a noisy plane, kerbs, ridges and smooth curved surfaces."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spectral_brdf.core import dsm, normals
from spectral_brdf.core.geometry import geometry_rules, refine_normals
from spectral_brdf.core.pipeline import PipelineOptions
from spectral_brdf.core.validation import angle_errors_deg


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
