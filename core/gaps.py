# SPDX-License-Identifier: GPL-3.0-or-later
"""Gaps in the point cloud: where the cloud supports geometry, and where it does not.

A photogrammetry or lidar cloud has holes: water and glass return nothing, a gap in the image
overlap leaves an area without points. A swath sample there has no measured height or normal,
and every estimate of one (a DSM filled across the hole, a kNN neighbourhood reaching over
it) is invented. The rules (docs/GEOMETRY.md, "Gaps in the point cloud"):

* **Gap distance.** A sample with no cloud point within ``max_point_gap_m`` (horizontal
  distance from its map position) has no geometry: ``no_point_cloud``. Unless the survey sets
  ``[geometry] max_point_gap_m``, the distance is measured on the cloud
  (:func:`measure_point_spacing`, :func:`derived_max_gap_m`): ``GAP_FACTOR`` (3) times the
  95th percentile of the cloud's local point spacing. The local spacing at a point is
  ``r_8 sqrt(pi / 8)``, ``r_8`` the horizontal distance to its 8th nearest neighbour: the mean
  spacing ``1 / sqrt(density)`` of a uniform cloud with that ``r_8`` (0.89 x the pitch of a
  square grid). The 95th percentile, not the mean, so that the sparse parts of an unevenly
  dense cloud (the far side of a flight line, a lidar's gaps between scan lines) are not
  taken for holes: on a cloud of scan lines 20 points apart the widest distance to a point is
  2.2 local spacings, below the factor 3.
* **The DSM** does not bridge holes: cells farther than the gap distance from every
  non-empty cell stay NaN (:func:`.dsm.rasterize_dsm`, ``max_fill_distance_m``).
* **Normals** whose kNN neighbourhood lies on one side of the sample (a sample at or beyond
  the edge of a hole) are not measured: :func:`max_asymmetry` bounds the neighbourhood
  asymmetry of :func:`.normals.estimate_normals` (``return_support``).
* **Shadows.** What a hole hides is unknown. For the cast-shadow test each interior hole of the
  DSM is taken as high as the highest cell on its rim (:func:`shadow_surface`), so a hole can
  hide the sun from a sample (a sample lost) but does not light a sample that the hidden
  surface, if no higher than its rim, would shade. Holes that touch the raster's border (the
  area outside the cloud's footprint) take the height of the nearest cell, as before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .errors import InputError

__all__ = [
    "GAP_FACTOR",
    "CloudSupport",
    "PointSpacing",
    "derived_max_gap_m",
    "max_asymmetry",
    "measure_point_spacing",
    "shadow_surface",
]

GAP_FACTOR = 3.0
_SPACING_K = 8


@dataclass(frozen=True)
class PointSpacing:
    """Local horizontal point spacing of a cloud, measured at a deterministic subsample.

    Attributes
    ----------
    median_m, p95_m : the median and 95th percentile of the local spacing
        ``r_k sqrt(pi / k)`` (``r_k`` the distance to the k-th nearest other point in x, y)
    k : int
    probes : int, the number of points it was measured at
    """

    median_m: float
    p95_m: float
    k: int
    probes: int


def measure_point_spacing(tree: cKDTree, n_probe: int = 20000, k: int = _SPACING_K) -> PointSpacing:
    """Measure the local point spacing of a cloud from its 2-D (x, y) k-d tree.

    The probes are every ``ceil(n / n_probe)``-th point of the tree's data (deterministic).
    Duplicated points (several returns at one spot) are not neighbours of each other: the
    distance to the k-th neighbour at a *different* position is used.
    """
    data = tree.data
    n = data.shape[0]
    if n < 2:
        raise ValueError("a point spacing needs at least two points")
    k = int(min(k, n - 1))
    step = max(1, -(-n // int(n_probe)))
    probe = data[::step]
    # Ask for a few more neighbours than k in case of duplicates at the probe itself.
    extra = min(n, k + 1 + 4)
    dist, _ = tree.query(probe, k=extra)
    dist = np.asarray(dist).reshape(probe.shape[0], -1)
    positive = np.where(dist > 0, dist, np.inf)
    positive.sort(axis=1)
    r_k = positive[:, k - 1]
    r_k = r_k[np.isfinite(r_k)]
    if r_k.size == 0:
        raise ValueError("every probed point coincides with its neighbours")
    spacing = r_k * math.sqrt(math.pi / k)
    return PointSpacing(median_m=float(np.median(spacing)),
                        p95_m=float(np.percentile(spacing, 95)), k=k, probes=int(probe.shape[0]))


def derived_max_gap_m(spacing: PointSpacing, factor: float = GAP_FACTOR) -> float:
    """The gap distance of a cloud: ``factor`` x its 95th-percentile local spacing."""
    return float(factor) * spacing.p95_m


def max_asymmetry(k: int) -> float:
    """Largest accepted neighbourhood asymmetry for ``k`` neighbours: ``max(0.5, 2.6/sqrt(k))``.

    The asymmetry of a query amid its neighbours is noise of rms ~ ``1 / sqrt(k)`` (a uniform
    random cloud; less on grids): the bound rejects 0.01-0.04 % of such queries for k = 10-50
    (measured on 100,000 queries).
    A query on the straight edge of a half-plane of points reads 0.6, one beyond it more; so
    for k >= 27 every sample beyond the edge of a hole is rejected, for fewer neighbours
    those some way beyond it.
    """
    return float(max(0.5, 2.6 / math.sqrt(max(int(k), 1))))


class CloudSupport:
    """Horizontal distance from map positions to the nearest cloud point (a 2-D k-d tree).

    Parameters
    ----------
    xy : (N, 2) or (N, 3) cloud coordinates (the x, y columns are used)
    max_gap_m : float or None
        The gap distance; None: derived from the cloud (:func:`derived_max_gap_m`)
    path : the cloud's file, named in the InputError of a cloud without a spacing

    Attributes
    ----------
    tree : cKDTree over the cloud's (x, y)
    spacing : PointSpacing
    max_gap_m : float
    source : "survey" or "cloud spacing"
    """

    def __init__(self, xy, max_gap_m: float | None = None, path=None):
        pts = np.asarray(xy, dtype=np.float64)[:, :2]
        # Only distances are read from this tree (the nearest point's, the k-th neighbour's),
        # which its shape does not change: large leaves build a third faster (0.54 s instead of
        # 0.81 s on 4.5 M points) and query as fast.
        self.tree = cKDTree(pts, leafsize=64, balanced_tree=False, compact_nodes=False)
        try:
            self.spacing = measure_point_spacing(self.tree)
        except ValueError as exc:
            raise InputError(path, f"has no measurable point spacing: {exc}") from None
        if max_gap_m is None:
            self.max_gap_m = derived_max_gap_m(self.spacing)
            self.source = "cloud spacing"
        else:
            self.max_gap_m = float(max_gap_m)
            self.source = "survey"
        self._cells = _point_cells(pts, self.max_gap_m)

    def unsupported(self, xy) -> np.ndarray:
        """True where no cloud point lies within ``max_gap_m`` of the (M, 2) positions (and
        where a position is not finite).

        A position in a square cell of side ``max_gap_m / sqrt(2)`` (less a safety margin)
        that holds a cloud point has that point within ``max_gap_m``: it is supported without
        a k-d tree query. Only the others (holes and their rims) are queried, so the answer is
        the tree's for every position.
        """
        q = np.asarray(xy, dtype=np.float64)
        out = np.ones(q.shape[0], dtype=bool)
        todo = np.isfinite(q).all(axis=1)
        if self._cells is not None and todo.any():
            x0, y0, side, occupied = self._cells
            with np.errstate(invalid="ignore"):
                ci = np.floor((q[:, 0] - x0) / side)
                cj = np.floor((q[:, 1] - y0) / side)
            inside = (todo & (ci >= 0) & (ci < occupied.shape[0])
                      & (cj >= 0) & (cj < occupied.shape[1]))
            hit = np.zeros(q.shape[0], dtype=bool)
            hit[inside] = occupied[ci[inside].astype(np.int64), cj[inside].astype(np.int64)]
            out[hit] = False
            todo &= ~hit
        if todo.any():
            dist, _ = self.tree.query(q[todo], k=1, distance_upper_bound=self.max_gap_m)
            out[todo] = ~(dist <= self.max_gap_m)
        return out

    def to_dict(self) -> dict:
        return {"max_point_gap_m": self.max_gap_m, "max_point_gap_source": self.source,
                "point_spacing_median_m": self.spacing.median_m,
                "point_spacing_p95_m": self.spacing.p95_m}


_MAX_SUPPORT_CELLS = 20_000_000
_CELL_MARGIN = 1e-6  # relative: far above the rounding of the cell arithmetic


def _point_cells(pts: np.ndarray, max_gap_m: float):
    """``(x0, y0, side, occupied)``: which cells of side ``max_gap_m / sqrt 2`` hold a point
    (any two positions in one cell are within ``max_gap_m``), or None when the raster would
    be too large (or the gap is not a positive finite distance)."""
    side = max_gap_m / math.sqrt(2.0) * (1.0 - _CELL_MARGIN)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if pts.shape[0] == 0 or not (math.isfinite(side) and side > 0.0):
        return None
    lo = pts.min(axis=0)
    extent = np.floor((pts.max(axis=0) - lo) / side) + 1.0
    if float(extent[0]) * float(extent[1]) > _MAX_SUPPORT_CELLS:
        return None
    shape = extent.astype(np.int64)
    occupied = np.zeros((int(shape[0]), int(shape[1])), dtype=bool)
    ij = np.floor((pts - lo) / side).astype(np.int64)
    occupied[np.minimum(ij[:, 0], shape[0] - 1), np.minimum(ij[:, 1], shape[1] - 1)] = True
    return float(lo[0]), float(lo[1]), side, occupied


def shadow_surface(dsm_grid: np.ndarray) -> np.ndarray:
    """The DSM the cast-shadow test marches over: holes filled as occluders (module docstring).

    Each connected NaN region that does not touch the raster's border is filled with the
    highest height on its rim (the cells 8-adjacent to it); regions touching the border take
    the height of the nearest cell. A raster without holes is returned unchanged (a copy).
    """
    grid = np.array(dsm_grid, dtype=np.float32, copy=True)
    hole = np.isnan(grid)
    if not hole.any() or hole.all():
        return grid
    eight = np.ones((3, 3), dtype=bool)
    lab, n = ndimage.label(hole, structure=eight)
    border = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    border = border[border > 0]
    # the label of the hole each rim cell touches (the largest one where it touches several)
    touching = ndimage.grey_dilation(lab, footprint=eight, mode="constant", cval=0)
    rim = ~hole & (touching > 0)
    rim_max = ndimage.maximum(np.where(rim, grid, -np.inf), labels=np.where(rim, touching, 0),
                              index=np.arange(1, n + 1))
    fill = np.full(n + 1, np.nan, dtype=np.float64)
    fill[1:] = np.where(np.isfinite(rim_max), rim_max, np.nan)
    fill[border] = np.nan
    grid[hole] = fill[lab[hole]].astype(np.float32)
    rest = np.isnan(grid)
    if rest.any() and not rest.all():
        ir, ic = ndimage.distance_transform_edt(rest, return_distances=False, return_indices=True)
        grid[rest] = grid[ir[rest], ic[rest]]
    return grid
