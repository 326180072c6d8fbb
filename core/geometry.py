# SPDX-License-Identifier: GPL-3.0-or-later
"""Normal quality of a run: the cloud's noise-floor rules and edge-aware normal refinement.

:func:`geometry_rules` measures the point cloud's planar noise floor once and derives the
thresholds of :class:`GeometryRules`; :func:`refine_normals` re-fits the kNN-PCA normals
(:mod:`.normals`) of samples whose neighbourhood straddles an edge or a step, checking the
shifted fits against the DSM (:mod:`.dsm`). docs/GEOMETRY.md describes both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import dsm, gaps, normals


@dataclass(frozen=True)
class GeometryRules:
    """The normal-quality thresholds of one run, derived from the point cloud.

    Surface variation ``sv = lambda0 / (lambda0 + lambda1 + lambda2)`` of a kNN neighbourhood
    (:func:`.normals.estimate_normals`) is ~0 on a noise-free plane and ``~2 sigma^2 / R^2`` with
    height noise ``sigma`` and neighbourhood radius ``R``. The thresholds are multiples of the
    cloud's own planar noise floor (the median ``sv`` of a fixed subsample of cloud points),
    plus small absolute terms for noise-free clouds, so the same rules hold for a clean and a
    noisy cloud. The floor depends on the cloud alone: every swath of a survey, run alone or
    together, uses the same rules.

    Attributes
    ----------
    knn : int
    knn_radius_m : float
        ``sqrt(knn / (pi density))``, density = points / area of the cloud's bounding box.
    variation_floor : float
        Median surface variation at the cloud's points (the planar noise floor).
    refine_trigger : float
        Neighbourhoods rougher than this (``2 floor + 1e-4``) are candidates for refinement.
    refine_accept : float
        A shifted neighbourhood replaces the centred one only if its variation is at most this
        (``2 floor + refine_accept_variation``) and its excess over the floor at most
        ``refine_ratio`` times the centred one's.
    refine_tolerance_m : float
        ... and if its plane, drawn through the sample, meets the DSM at the shifted position
        within this height.
    shift_m : float
        Shift of the refinement neighbourhoods.
    rough_max : float
        Samples rougher than this after refinement are discarded (``rough_geometry``).
    refine_ratio : float
    max_asymmetry : float
        A sample whose centred kNN neighbourhood is more one-sided than this
        (:func:`.gaps.max_asymmetry`) has no measured normal (``no_point_cloud``).
    """

    knn: int
    knn_radius_m: float
    variation_floor: float
    refine_trigger: float
    refine_accept: float
    refine_tolerance_m: float
    shift_m: float
    rough_max: float
    refine_ratio: float = 0.1
    max_asymmetry: float = 1.0

    def to_dict(self) -> dict:
        return {k: (float(v) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def geometry_rules(index, n_points: int, area_m2: float, knn: int,
                   *, refine_accept_variation: float = 1e-3,
                   refine_shift_m: float | None = None, rough_variation: float = 0.02,
                   refine_ratio: float = 0.1, n_probe: int = 20000) -> GeometryRules:
    """The :class:`GeometryRules` of a cloud (see there).

    ``index`` is the cloud's :class:`.normals.NeighbourIndex`; the noise floor is measured at
    every ``ceil(n / n_probe)``-th point of its (Morton) order, so it is deterministic. The
    keywords are :class:`.pipeline.PipelineOptions`' fields of the same names.
    """
    density = n_points / max(float(area_m2), 1e-9)
    radius = math.sqrt(knn / (math.pi * density))
    step = max(1, -(-index.n_points // n_probe))
    probe = index.points_local[::step] + index.origin
    _, sv = normals.estimate_normals(index, probe, k=knn, return_quality=True)
    floor = float(np.nanmedian(sv)) if np.isfinite(sv).any() else 0.0
    # Planar noise: sv ~ 2 sigma^2 / R^2 -> sigma ~ R sqrt(sv / 2); three sigma of height noise
    # (at least 2 cm) tells "the same plane" from "another surface" at the shifted position.
    sigma = radius * math.sqrt(max(floor, 0.0) / 2.0)
    return GeometryRules(
        knn=int(knn), knn_radius_m=float(radius), variation_floor=floor,
        refine_trigger=2.0 * floor + 1e-4,
        refine_accept=2.0 * floor + float(refine_accept_variation),
        refine_tolerance_m=max(0.02, 3.0 * sigma),
        shift_m=float(refine_shift_m) if refine_shift_m else float(radius),
        rough_max=float(rough_variation) + 2.0 * floor, refine_ratio=float(refine_ratio),
        max_asymmetry=gaps.max_asymmetry(knn))


def refine_normals(index, dsm_grid, dsm_transform, positions, normals0, variation0,
                   rules: GeometryRules):
    """Edge-aware normals: fix kNN-PCA normals whose neighbourhood straddles an edge or step.

    A neighbourhood that spans two surfaces (a kerb, a roof ridge or eave, a wall foot) gives
    a plane tilted between them. For every sample rougher than ``rules.refine_trigger``, two
    neighbourhoods shifted by ``rules.shift_m`` along the horizontal direction of its normal's
    tilt (one toward the edge, one away from it) are fitted too. A shifted fit replaces the
    centred one when (a) it is planar (variation <= ``refine_accept``, and its excess over the
    noise floor at most ``refine_ratio`` of the centred one's) and (b) its plane, drawn
    through the sample, meets the DSM at the shifted position within
    ``rules.refine_tolerance_m`` plus one DSM cell times the candidate's slope (the "max"
    DSM's own bias on slopes): the shifted neighbourhood lies on the sample's own surface,
    not beyond the edge. Of two such fits the one nearer the DSM wins. Smooth curved surfaces
    (crowns, bumpy terrain) rarely pass (a), so their normals are kept.

    Parameters
    ----------
    index : NeighbourIndex of the cloud; dsm_grid, dsm_transform : the DSM
    positions : (N, 3) sample positions (the cloud's frame)
    normals0 : (N, 3), variation0 : (N,) the centred estimate
    rules : GeometryRules

    Returns
    -------
    normals (N, 3) float64, variation (N,) float64, refined (N,) bool
    """
    n = np.asarray(normals0, dtype=np.float64).copy()
    sv = np.asarray(variation0, dtype=np.float64).copy()
    refined = np.zeros(n.shape[0], dtype=bool)
    tilt = np.hypot(n[:, 0], n[:, 1])
    todo = np.nonzero(np.isfinite(sv) & (sv > rules.refine_trigger) & (tilt > 1e-6))[0]
    if todo.size == 0:
        return n, sv, refined
    direction = n[todo, :2] / tilt[todo, None]
    pos = np.asarray(positions, dtype=np.float64)[todo]
    offsets = np.concatenate([direction, -direction]) * rules.shift_m  # (2m, 2)
    xy = np.concatenate([pos[:, :2], pos[:, :2]]) + offsets
    z = dsm.sample_heights(dsm_grid, xy, dsm_transform)
    cand, cand_sv = normals.estimate_normals(index, np.column_stack([xy, z]), k=rules.knn,
                                             return_quality=True)
    sv_c = np.concatenate([sv[todo], sv[todo]])
    use, rows = choose_shifted(np.concatenate([pos[:, 2], pos[:, 2]]), offsets, z,
                               cand.astype(np.float64), cand_sv.astype(np.float64), sv_c,
                               rules, float(min(dsm_transform.pixel_size_m)))
    n[todo[use]] = cand[rows]
    sv[todo[use]] = cand_sv[rows]
    refined[todo[use]] = True
    return n, sv, refined


def choose_shifted(z0, offsets, z, cand, cand_sv, sv_c, rules: GeometryRules, cell_m: float):
    """The acceptance rules of :func:`refine_normals` for two shifted fits per sample.

    Parameters
    ----------
    z0 : (2m,) the samples' heights, twice (toward the edge, then away from it)
    offsets : (2m, 2) the horizontal shifts; z : (2m,) the DSM height at the shifted positions
    cand : (2m, 3) float64 the shifted fits' normals, cand_sv : (2m,) their variation
    sv_c : (2m,) the centred fit's variation, twice
    rules : GeometryRules; cell_m : the DSM cell (the slope allowance of the "max" DSM)

    Returns
    -------
    use : (m,) bool, a shifted fit replaces the centred one; rows : the rows of ``cand`` that
    replace it, for the samples ``use`` selects (the one nearer the DSM of two that pass).
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        # height of the candidate's plane through the sample, at the shifted position
        z_plane = z0 - (cand[:, 0] * offsets[:, 0] + cand[:, 1] * offsets[:, 1]) / cand[:, 2]
        # The "max" DSM reads a slope high by up to one cell x tan(slope): a plane that fits
        # the sample's own surface may miss the DSM by that much.
        tolerance = rules.refine_tolerance_m + cell_m * (
            np.hypot(cand[:, 0], cand[:, 1]) / cand[:, 2])
    floor = rules.variation_floor
    ok = (np.isfinite(z) & (np.abs(z - z_plane) <= tolerance)
          & (cand_sv <= rules.refine_accept)
          & (cand_sv - floor <= rules.refine_ratio * (sv_c - floor)))
    m = z0.shape[0] // 2
    score = np.where(ok, np.abs(z - z_plane), np.inf).reshape(2, m)
    pick = np.argmin(score, axis=0)
    best = score[pick, np.arange(m)]
    use = np.isfinite(best)
    rows = pick[use] * m + np.nonzero(use)[0]
    return use, rows
