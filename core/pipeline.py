# SPDX-License-Identifier: GPL-3.0-or-later
"""The acquisition pipeline: from a survey to a spectral BRDF per material.

Stages (docs/PIPELINE.md), each in its own module:

1. band subset (:mod:`.bands`);
2. Spectral Angle Mapper segmentation (:mod:`.sam`), label rasters into ``labels/``;
3. a 3-D position (map x, y + the surface height, :mod:`.dsm`) and a kNN-PCA normal
   (:mod:`.normals`) for every labelled pixel, refined next to edges and steps
   (:func:`refine_normals`);
4. the sun vector (:mod:`.solar`); 5. the view vector (:mod:`.sensor`);
6. validity: cast shadow (:mod:`.shadows`, on the DSM grid with a safety margin), height
   step, rough geometry, grazing sun, facing away from the sensor;
7. the local BRDF frame (:mod:`.frames`); 8. BRDF values (:mod:`.radiometry`);
9. binning with mergeable accumulators (:mod:`.binning`);
10. the paper's statistics (:mod:`.statistics`, :mod:`.forecast`) and, for a synthetic
    survey, validation against its ground truth (:mod:`.validation`).

Swaths are streamed by row chunks. Peak memory is bounded by the chunk size, the point cloud
and its DSM, the label raster of one swath (one byte a pixel, plus SAM's float32 angle raster)
and the trimming of the largest material (a few scalars per sample, docs/PIPELINE.md); every
other per-sample quantity is reduced on the fly (BRDF accumulators, the forecast's occupied
cells, confusion matrices, normal-error histograms). Per-sample BRDF spectra go to a
disk-backed :class:`.binning.SampleStore` for the trimmed statistics.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from scipy import ndimage

from . import bands as bands_mod
from . import binning, dsm, forecast, frames, normals, radiometry, sam, sensor, shadows, solar
from . import folders, limits, statistics, validation
from .brdf_models import model_from_dict
from .errors import InputError
from .io.cube import open_cube
from .io.pointcloud import read_point_cloud
from .io.spectra import read_csv_spectrum, read_envi_library
from .io.survey import Survey, load_survey
from .io.truth import load_truth
from .results import ResultsWriter, report_markdown

# Reasons a segmented sample does not reach the BRDF grid (summary.json `discarded`), in the
# order they are tested: each sample is counted under the first one it fails.
DISCARD_REASONS = ("no_point_cloud", "shadow", "height_step", "rough_geometry", "grazing_sun",
                   "facing_away", "outside_grid", "nan")


class Cancelled(Exception):
    """Raised inside :func:`run_survey` when ``cancel()`` returns True; nothing is written."""


@dataclass(frozen=True)
class PipelineOptions:
    """Settings that are not part of the survey (defaults suit real swaths; docs/PIPELINE.md).

    Attributes
    ----------
    rows_per_chunk : int
        Swath rows processed at once (memory ~ rows x samples x bands x 4 bytes). The results
        do not depend on it.
    grazing_limit_deg : float
        Samples lit more obliquely than this incidence angle are discarded (paper: 85 deg).
    trim_fraction : float
        Fraction of outliers dropped per cell for the trimmed statistics (paper: 10 %).
    dsm_cell_m : float or None
        DSM cell for heights and shadows; None: twice the cloud's mean point spacing, at most
        the swath GSD.
    forecast_flights : tuple of int
        Table 4 columns.
    planar_window_px : int
        Half-width of the window over which the *true* normal must be constant for a pixel to
        count as a planar facet in the normal validation.
    shadow_margin_m : float
        Safety margin of the cast shadows: DSM cells within this distance of a cell the sun
        ray test finds shadowed count as shadowed too. The ray test on a DSM finds shadows
        short by about half a cell plus ``tolerance / tan(elevation)`` (docs/GEOMETRY.md), and
        a sky-lit pixel taken as sunlit biases its cell's mean low by ~90 %. 0 disables it.
    refine_normals : bool
        Re-estimate normals next to edges and steps from shifted neighbourhoods
        (:func:`refine_normals`).
    refine_shift_m : float or None
        How far the shifted neighbourhoods are moved; None: the kNN radius of the cloud,
        ``sqrt(knn / (pi density))``.
    rough_variation : float
        A sample whose (refined) neighbourhood has a surface variation above ``rough_variation
        + 2 x`` the cloud's planar noise floor is discarded as ``rough_geometry``.
    refine_ratio : float
        A shifted neighbourhood replaces the centred one only if its variation in excess of
        the noise floor is at most this fraction of the centred one's.
    refine_accept_variation : float
        ... and its variation at most this plus twice the noise floor (nearly planar: 1e-3 is
        ~7 mm rms off the plane over a 0.3 m neighbourhood).
    height_step_m : float or None
        A sample whose DSM cell and its 8 neighbours differ by more than this stands at a
        wall: its height (and so its neighbourhood) may be the other surface's; discarded as
        ``height_step`` (:func:`height_step_raster`). None disables the test.
    """

    rows_per_chunk: int = 64
    grazing_limit_deg: float = 85.0
    trim_fraction: float = 0.1
    dsm_cell_m: float | None = None
    forecast_flights: tuple[int, ...] = (1, 2, 4)
    planar_window_px: int = 3
    shadow_margin_m: float = 0.2
    refine_normals: bool = True
    refine_shift_m: float | None = None
    rough_variation: float = 0.02
    refine_ratio: float = 0.1
    refine_accept_variation: float = 1e-3
    height_step_m: float | None = 0.5


ProgressFn = Callable[[float, str], None]


# --------------------------------------------------------------------------------------------
# Geometry of the samples: normal refinement, noise floor, shadows on the DSM grid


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

    def to_dict(self) -> dict:
        return {k: (float(v) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def geometry_rules(index, n_points: int, area_m2: float, knn: int,
                   options: "PipelineOptions" = None, n_probe: int = 20000) -> GeometryRules:
    """The :class:`GeometryRules` of a cloud (see there).

    ``index`` is the cloud's :class:`.normals.NeighbourIndex`; the noise floor is measured at
    every ``ceil(n / n_probe)``-th point of its (Morton) order, so it is deterministic.
    """
    opt = options or PipelineOptions()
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
        refine_accept=2.0 * floor + float(opt.refine_accept_variation),
        refine_tolerance_m=max(0.02, 3.0 * sigma),
        shift_m=float(opt.refine_shift_m) if opt.refine_shift_m else float(radius),
        rough_max=float(opt.rough_variation) + 2.0 * floor, refine_ratio=float(opt.refine_ratio))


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
    cand = cand.astype(np.float64)
    cand_sv = cand_sv.astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        # height of the candidate's plane through the sample, at the shifted position
        z_plane = np.concatenate([pos[:, 2], pos[:, 2]]) - (
            cand[:, 0] * offsets[:, 0] + cand[:, 1] * offsets[:, 1]) / cand[:, 2]
        # The "max" DSM reads a slope high by up to one cell x tan(slope): a plane that fits
        # the sample's own surface may miss the DSM by that much.
        tolerance = rules.refine_tolerance_m + float(min(dsm_transform.pixel_size_m)) * (
            np.hypot(cand[:, 0], cand[:, 1]) / cand[:, 2])
    sv_c = np.concatenate([sv[todo], sv[todo]])
    floor = rules.variation_floor
    ok = (np.isfinite(z) & (np.abs(z - z_plane) <= tolerance)
          & (cand_sv <= rules.refine_accept)
          & (cand_sv - floor <= rules.refine_ratio * (sv_c - floor)))
    m = todo.size
    score = np.where(ok, np.abs(z - z_plane), np.inf).reshape(2, m)
    pick = np.argmin(score, axis=0)
    best = score[pick, np.arange(m)]
    use = np.isfinite(best)
    rows = pick[use] * m + np.nonzero(use)[0]
    n[todo[use]] = cand[rows]
    sv[todo[use]] = cand_sv[rows]
    refined[todo[use]] = True
    return n, sv, refined


def shadow_raster(dsm_grid, dsm_transform, sun_vector, margin_m: float = 0.0, *,
                  method: str = "sweep", tolerance_m: float = 0.1, block_cells: int = 65536,
                  poll=None) -> np.ndarray:
    """Cast shadow of every DSM cell centre, dilated by a safety margin.

    Each cell centre, at its own DSM height, is shadowed when the bilinear DSM rises more than
    ``tolerance_m`` above its ray toward the sun anywhere from 1.5 cells away to the raster's
    edge (the test of :func:`.shadows.cast_shadow_mask`, whose defaults this follows). Cells
    within ``margin_m`` (a disc) of a shadowed cell are shadowed too
    (:attr:`PipelineOptions.shadow_margin_m`). Computed once per flight for all its swaths, so
    a sample's shadow depends neither on the chunking nor on which swaths are run.

    Parameters
    ----------
    method : "sweep" or "march"
        ``"march"`` calls :func:`.shadows.cast_shadow_mask` for every cell centre (~10 us a
        cell). ``"sweep"`` (default, 20x faster or more) evaluates the same test along lines
        parallel to the sun's azimuth, sampled every half cell along and across them: with
        ``G(s) = H(s) - s tan(e)`` along a line (``s`` the distance toward the sun), a cell at
        ``s_p`` is shadowed iff ``max_{s >= s_p + 1.5 cells} G > z_p - s_p tan(e) +
        tolerance``, a suffix maximum (``numpy.maximum.accumulate``). Each cell reads the line
        nearest its own ray (at most a quarter cell to the side; for suns along the grid axes
        the lines run through the cell centres), so the two methods differ only on shadow
        outlines (tested: > 99.5 % agreement, every difference next to an outline, none for
        axis-aligned suns).

    Returns
    -------
    (rows, cols) bool, True = shadowed. NaN cells never occlude and are never shadowed.
    """
    dsm_grid = np.asarray(dsm_grid, dtype=np.float32)
    rows, cols = dsm_grid.shape
    sun = np.asarray(sun_vector, dtype=np.float64).reshape(3)
    sun = sun / np.linalg.norm(sun)
    horizontal = float(np.hypot(sun[0], sun[1]))
    if method == "march":
        out = np.zeros(rows * cols, dtype=bool)
        flat = dsm_grid.ravel().astype(np.float64)
        for start in range(0, flat.size, block_cells):
            stop = min(start + block_cells, flat.size)
            k = np.arange(start, stop)
            x, y = dsm_transform.pixel_to_map(k % cols + 0.5, k // cols + 0.5)
            pos = np.column_stack([x, y, flat[start:stop]])
            out[start:stop] = shadows.cast_shadow_mask(dsm_grid, dsm_transform, sun, pos,
                                                       tolerance_m=tolerance_m)
            if poll is not None:
                poll(stop / flat.size)
        out = out.reshape(rows, cols)
    elif method == "sweep":
        if not dsm_transform.is_north_up or abs(abs(dsm_transform.dx_col)
                                                - abs(dsm_transform.dy_row)) > 1e-9:
            raise ValueError("the sweep needs a north-up DSM with square cells")
        if sun[2] <= 0:
            out = np.isfinite(dsm_grid)
        elif horizontal < 1e-12:
            out = np.zeros((rows, cols), dtype=bool)
        else:
            out = _shadow_sweep(dsm_grid, float(dsm_transform.dx_col), sun, horizontal,
                                float(tolerance_m), poll)
    else:
        raise ValueError(f"method must be 'sweep' or 'march', got {method!r}")
    cell = float(min(dsm_transform.pixel_size_m))
    r = float(margin_m) / cell
    if r >= 1.0 and out.any():
        half = int(math.floor(r))
        yy, xx = np.mgrid[-half:half + 1, -half:half + 1]
        out = ndimage.binary_dilation(out, structure=(xx * xx + yy * yy) <= r * r + 1e-9)
    return out


def _shadow_sweep(dsm_grid, cell_m, sun, horizontal, tolerance_m, poll,
                  max_block: int = 1 << 20) -> np.ndarray:
    """The "sweep" of :func:`shadow_raster`, in pixel units (one unit = one cell)."""
    rows, cols = dsm_grid.shape
    # Unit direction toward the sun in (col, row) space (rows grow southward), its normal,
    # and the rise of the ray per cell travelled.
    a = np.array([sun[0], -sun[1]]) / horizontal
    b = np.array([-a[1], a[0]])
    rise = cell_m * sun[2] / horizontal
    ds, dt, start = 0.5, 0.5, 1.5
    corners = np.array([[0, 0], [cols, 0], [0, rows], [cols, rows]], dtype=np.float64)
    t_min, t_hi = (corners @ b).min(), (corners @ b).max()
    # lines through the cell centre (0.5, 0.5): an axis-aligned sun reads cell centres exactly
    t_centre = 0.5 * (b[0] + b[1])
    t_lo = t_centre + dt * math.floor((t_min - t_centre) / dt)
    n_lines = int(math.ceil((t_hi - t_lo) / dt)) + 1
    t_line = t_lo + dt * np.arange(n_lines)
    # s-interval of each line inside the raster rectangle [0, cols] x [0, rows] (slabs)
    s_lo = np.full(n_lines, -np.inf)
    s_hi = np.full(n_lines, np.inf)
    for axis, size in ((0, cols), (1, rows)):
        p0 = t_line * b[axis]
        if abs(a[axis]) < 1e-12:
            inside = (p0 >= 0) & (p0 <= size)
            s_lo[~inside], s_hi[~inside] = np.inf, -np.inf
            continue
        e1, e2 = (0.0 - p0) / a[axis], (size - p0) / a[axis]
        s_lo = np.maximum(s_lo, np.minimum(e1, e2))
        s_hi = np.minimum(s_hi, np.maximum(e1, e2))
    empty = ~(s_lo <= s_hi)
    k_lo = np.ceil(np.where(empty, 0.0, s_lo) / ds).astype(np.int64)
    k_hi = np.floor(np.where(empty, 0.0, s_hi) / ds).astype(np.int64)
    k_hi[empty] = k_lo[empty] - 1
    length = np.maximum(k_hi - k_lo + 1, 0)
    offset = np.concatenate([[0], np.cumsum(length)])
    suffix = np.full(int(offset[-1]), -np.inf, dtype=np.float32)
    j = 0
    while j < n_lines:
        # a block of lines as one padded rectangle
        j1 = j + 1
        k0, k1 = k_lo[j], k_hi[j]
        while j1 < n_lines:
            if not length[j1]:
                j1 += 1
                continue
            nk0, nk1 = (k_lo[j1], k_hi[j1]) if k1 < k0 else (min(k0, k_lo[j1]),
                                                             max(k1, k_hi[j1]))
            if (j1 + 1 - j) * (nk1 - nk0 + 1) > max_block:
                break
            k0, k1 = nk0, nk1
            j1 += 1
        if k1 >= k0:
            s = ds * np.arange(k0, k1 + 1, dtype=np.float64)
            pc = s[None, :] * a[0] + t_line[j:j1, None] * b[0]
            pr = s[None, :] * a[1] + t_line[j:j1, None] * b[1]
            h = dsm.bilinear_at_pixel(dsm_grid, pc, pr).astype(np.float64)
            g = np.where(np.isfinite(h), h - s[None, :] * rise, -np.inf)
            m = np.maximum.accumulate(g[:, ::-1], axis=1)[:, ::-1]
            for i in range(j, j1):
                if length[i]:
                    suffix[offset[i]:offset[i + 1]] = m[i - j, k_lo[i] - k0:k_hi[i] - k0 + 1]
        if poll is not None:
            poll(0.5 * j1 / n_lines)
        j = j1
    out = np.zeros((rows, cols), dtype=bool)
    block = max(1, max_block // max(cols, 1))
    cc = np.arange(cols) + 0.5
    for r0 in range(0, rows, block):
        r1 = min(rows, r0 + block)
        rr = (np.arange(r0, r1) + 0.5)[:, None]
        sp = cc[None, :] * a[0] + rr * a[1]
        line = np.rint((cc[None, :] * b[0] + rr * b[1] - t_lo) / dt).astype(np.int64)
        line = np.clip(line, 0, n_lines - 1)
        k = np.ceil((sp + start) / ds - 1e-9).astype(np.int64)
        inside = (k >= k_lo[line]) & (k <= k_hi[line])
        idx = np.where(inside, offset[line] + k - k_lo[line], 0)
        best = np.where(inside, suffix[idx], -np.inf)
        z = dsm_grid[r0:r1].astype(np.float64)
        with np.errstate(invalid="ignore"):
            out[r0:r1] = best > z - sp * rise + tolerance_m
        if poll is not None:
            poll(0.5 + 0.5 * r1 / rows)
    return out


def _cell_of(dsm_transform, shape, x, y):
    col, row = dsm_transform.map_to_pixel(x, y)
    r = np.clip(np.floor(row).astype(np.int64), 0, shape[0] - 1)
    c = np.clip(np.floor(col).astype(np.int64), 0, shape[1] - 1)
    return r, c


def height_step_raster(dsm_grid, step_m: float) -> np.ndarray:
    """True where the 3 x 3 DSM cells around a cell span more than ``step_m`` in height.

    A swath pixel next to a wall can take the other surface's height from the DSM (a "max"
    cell holding one roof point), and its normal from the roof; the pixels of such a cell and
    of its eight neighbours are not trusted (``height_step``).
    """
    grid = np.where(np.isfinite(dsm_grid), dsm_grid, np.nan).astype(np.float64)
    hi = ndimage.maximum_filter(np.where(np.isnan(grid), -np.inf, grid), size=3, mode="nearest")
    lo = ndimage.minimum_filter(np.where(np.isnan(grid), np.inf, grid), size=3, mode="nearest")
    with np.errstate(invalid="ignore"):
        return (hi - lo) > float(step_m)


# --------------------------------------------------------------------------------------------
# On-the-fly reductions (memory does not grow with the swath length)


class AngleHistogram:
    """Angle errors reduced to a histogram of ``bin_deg`` bins over 0-180 deg.

    :meth:`summary` gives :func:`.validation.summary_deg`'s keys; the median and the 95th
    percentile (numpy's linear rule on the ranks) are exact to within one bin (1e-3 deg), and
    ``count`` exactly. 180,001 int64 bins (1.4 MB) replace 4 bytes per sample.
    """

    def __init__(self, bin_deg: float = 1e-3):
        self.bin_deg = float(bin_deg)
        self.counts = np.zeros(int(round(180.0 / self.bin_deg)) + 1, dtype=np.int64)

    def add(self, errors_deg) -> None:
        e = np.asarray(errors_deg, dtype=np.float64).ravel()
        e = e[np.isfinite(e)]
        if e.size:
            k = np.clip((e / self.bin_deg).astype(np.int64), 0, self.counts.size - 1)
            self.counts += np.bincount(k, minlength=self.counts.size)

    def merge(self, other: "AngleHistogram") -> None:
        self.counts += other.counts

    def quantile(self, q: float) -> float:
        n = int(self.counts.sum())
        if n == 0:
            return float("nan")
        rank = q * (n - 1)
        cum = np.cumsum(self.counts)

        def value(r):  # the r-th smallest value (0-based), placed evenly inside its bin
            b = int(np.searchsorted(cum, r, side="right"))
            before = cum[b - 1] if b else 0
            return (b + (r - before + 0.5) / self.counts[b]) * self.bin_deg

        lo = math.floor(rank)
        hi = min(lo + 1, n - 1)
        return float(value(lo) + (rank - lo) * (value(hi) - value(lo)))

    def summary(self) -> dict:
        n = int(self.counts.sum())
        return {"median_deg": self.quantile(0.5), "p95_deg": self.quantile(0.95), "count": n}


class ForecastReducer:
    """Keeps the few samples that decide Table 4, so the forecast needs no per-sample lists.

    :func:`.forecast.forecast_occupation` reports which cells (BRDF cells and normal cells)
    the samples occupy under each planned sun. A sample matters only if it is the first to
    occupy some (flight, cell): this reducer bins every chunk exactly as the forecast does and
    keeps those samples, at most ``2 x flights x cells`` per material (8,192 for the default
    grid), so running the forecast on the kept samples gives the same occupation tables as on
    all of them. The float32 normals and views are what the forecast receives in either case.
    """

    def __init__(self, grid: binning.BinGrid, plan, max_incidence_deg=forecast.MAX_INCIDENCE_DEG):
        self.grid = grid
        suns = [np.asarray(p.sun_vector if hasattr(p, "sun_vector") else p, dtype=np.float64)
                .reshape(3) for p in plan]
        self.suns = [s / np.linalg.norm(s) for s in suns]
        self.min_cos_i = np.cos(np.radians(max_incidence_deg))
        self.occupied = np.zeros((len(self.suns), grid.n_cells), dtype=bool)
        self.normal_occupied = np.zeros_like(self.occupied)
        self.kept_normals: list = []
        self.kept_views: list = []

    def add(self, normals32: np.ndarray, views32: np.ndarray) -> None:
        n = np.asarray(normals32, dtype=np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            nc = n / np.linalg.norm(n, axis=1, keepdims=True)
        wc = np.asarray(views32, dtype=np.float64)
        facing = (np.einsum("ij,ij->i", nc, wc) > 0) & np.isfinite(nc).all(axis=1)
        theta_n, phi_n = statistics.normal_angles(nc)
        keep = np.zeros(n.shape[0], dtype=bool)
        for f, s in enumerate(self.suns):
            idx = np.nonzero(facing & (nc @ s >= self.min_cos_i))[0]
            if idx.size == 0:
                continue
            theta_i, theta_o, phi_o = frames.local_angles(s, wc[idx], nc[idx])
            for occ, cells in ((self.occupied[f], self.grid.cell_index(theta_i, theta_o, phi_o)),
                               (self.normal_occupied[f],
                                self.grid.cell_index(theta_i, theta_n[idx], phi_n[idx]))):
                inside = cells >= 0
                c, who = cells[inside], idx[inside]
                new = ~occ[c]
                first_cells, first = np.unique(c[new], return_index=True)
                keep[who[new][first]] = True
                occ[first_cells] = True
        if keep.any():
            self.kept_normals.append(np.asarray(normals32)[keep])
            self.kept_views.append(np.asarray(views32)[keep])

    def samples(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.kept_normals:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
        return np.concatenate(self.kept_normals), np.concatenate(self.kept_views)


def trimmed_stats_bounded(store: binning.SampleStore, grid: binning.BinGrid, work_dir,
                          trim_fraction: float = 0.1, max_group: int = 1_000_000, ddof: int = 1):
    """:func:`.binning.trimmed_stats` with memory bounded by ``max_group`` samples.

    The same rule and the same result (tested equal): the store's chunks are read three
    times; the band average of every sample and the keep mask go to ``work_dir`` on disk, and
    the cells are trimmed in groups of consecutive cells holding at most ``max_group``
    samples (a cell with more is a group of its own), each group with
    :func:`.binning.trim_keep_mask` on its samples in store order. Memory: one chunk, plus
    ~50 bytes x the largest group, instead of ~50 bytes x every sample of the material.

    Returns
    -------
    count_kept (I, T, P) int64, mean and std (I, T, P, B) float64 (NaN where undefined)
    """
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    counts = np.zeros(grid.n_cells, dtype=np.int64)
    parts = []
    for k, (cells, values) in enumerate(store.iter_chunks()):
        band_mean = np.empty(cells.shape[0], dtype=np.float32)
        for r0 in range(0, cells.shape[0], 8192):
            band_mean[r0:r0 + 8192] = np.mean(values[r0:r0 + 8192], axis=1, dtype=np.float64)
        path = work / f"band_mean_{k:06d}.npy"
        np.save(path, band_mean)
        counts += np.bincount(cells, minlength=grid.n_cells)
        parts.append(path)
    acc = binning.BrdfAccumulator(grid, store.n_bands)
    total = int(counts.sum())
    if total == 0:
        return acc.count.copy(), acc.mean(), acc.std(ddof)
    keep = np.lib.format.open_memmap(work / "keep.npy", mode="w+", dtype=bool, shape=(total,))
    # groups of consecutive cells of at most max_group samples
    bounds, c0, running = [], 0, 0
    for c in range(grid.n_cells):
        if running and running + counts[c] > max_group:
            bounds.append((c0, c))
            c0, running = c, 0
        running += int(counts[c])
    bounds.append((c0, grid.n_cells))
    for lo, hi in bounds:
        if not counts[lo:hi].any():
            continue
        sel_cells, sel_mean, sel_index = [], [], []
        start = 0
        for (cells, _), path in zip(store.iter_chunks(), parts):
            mask = (cells >= lo) & (cells < hi)
            where = np.nonzero(mask)[0]
            sel_cells.append(np.asarray(cells[where], dtype=np.int64))
            sel_mean.append(np.load(path, mmap_mode="r")[where])
            sel_index.append(where + start)
            start += cells.shape[0]
        g_cells = np.concatenate(sel_cells)
        kept = binning.trim_keep_mask(g_cells, np.concatenate(sel_mean), trim_fraction)
        keep[np.concatenate(sel_index)[kept]] = True
        del g_cells, kept, sel_cells, sel_mean, sel_index
    start = 0
    for cells, values in store.iter_chunks():
        stop = start + cells.shape[0]
        acc.add(np.where(keep[start:stop], cells, -1), values)
        start = stop
    del keep
    return acc.count.copy(), acc.mean(), acc.std(ddof)


# --------------------------------------------------------------------------------------------
# Per-material state


@dataclass
class _MaterialState:
    name: str
    label: int
    slug: str
    acc: binning.BrdfAccumulator
    store: binning.SampleStore
    normal_counts: np.ndarray
    forecast: ForecastReducer | None = None
    segmented: int = 0
    refined: int = 0
    discarded: dict = field(default_factory=lambda: {r: 0 for r in DISCARD_REASONS})
    truth_acc: binning.BrdfAccumulator | None = None  # true BRDF of the validated samples
    untrue_acc: binning.BrdfAccumulator | None = None  # measured BRDF of samples with no truth
    normal_err_planar: AngleHistogram | None = None
    normal_err_all: AngleHistogram | None = None
    # Per cell: mean theta_i, theta_o, cos phi_o, sin phi_o of the used samples (brdf.npz's
    # mean-angle keys: fitting evaluates models there, not at the cell centre).
    angle_acc: binning.BrdfAccumulator | None = None

    @property
    def used(self) -> int:
        return int(self.acc.count.sum())


# --------------------------------------------------------------------------------------------
# References


@dataclass(frozen=True)
class _SourceSpectrum:
    wavelengths_nm: np.ndarray
    values: np.ndarray
    fwhm_nm: np.ndarray | None


def _reference_sources(survey: Survey, cubes: dict) -> list[_SourceSpectrum]:
    """Each material's reference spectrum on its own wavelengths (before resampling)."""
    out = []
    libraries: dict = {}
    for m in survey.materials:
        ref = m.reference
        where = f"{survey.path}: material '{m.name}'"
        if ref.kind == "library":
            lib = libraries.get(ref.library)
            if lib is None:
                lib = libraries[ref.library] = read_envi_library(ref.library)
            spec = lib.get(ref.spectrum)
            out.append(_SourceSpectrum(np.asarray(spec.wavelengths_nm, float),
                                       np.asarray(spec.reflectance, float),
                                       None if lib.fwhm_nm is None else np.asarray(lib.fwhm_nm)))
        elif ref.kind == "csv":
            spec = read_csv_spectrum(ref.csv)
            out.append(_SourceSpectrum(np.asarray(spec.wavelengths_nm, float),
                                       np.asarray(spec.reflectance, float), None))
        else:
            cube = cubes[ref.swath]
            values = sam.reference_from_pixels(cube, ref.row, ref.col, ref.radius_px,
                                               source=f"{where}: reference")
            if cube.wavelengths_nm is None:
                raise InputError(cube.path, "has no 'wavelength' list; a swath reference needs one")
            out.append(_SourceSpectrum(np.asarray(cube.wavelengths_nm, float),
                                       np.asarray(values, float), cube.fwhm_nm))
    return out


def _references_on_bands(survey: Survey, sources, wl_nm, fwhm_nm) -> np.ndarray:
    refs = np.empty((len(sources), wl_nm.size), dtype=np.float64)
    for i, (m, s) in enumerate(zip(survey.materials, sources)):
        same = s.wavelengths_nm.shape == wl_nm.shape and np.allclose(s.wavelengths_nm, wl_nm)
        if same:
            refs[i] = s.values
            continue
        refs[i] = bands_mod.resample_spectrum(
            s.wavelengths_nm, s.values, wl_nm, fwhm_nm,
            source=f"{survey.path}: material '{m.name}': reference")
    return refs


# --------------------------------------------------------------------------------------------
# Ground truth of a synthetic survey


@dataclass
class _Truth:
    models: dict  # label -> BrdfModel
    swaths: dict  # swath name -> dict of paths

    @classmethod
    def load(cls, path: Path) -> "_Truth":
        doc = load_truth(path, check_rasters=False)  # schema checked: core/io/truth.py
        base = Path(path).parent
        models = {int(m["label"]): model_from_dict(m["model"], source=str(path))
                  for m in doc.get("materials", [])}
        swaths = {s["name"]: {k: base / v for k, v in s.items()
                              if k in ("labels", "normals", "geometry")}
                  for s in doc.get("swaths", [])}
        return cls(models=models, swaths=swaths)

    def open_swath(self, swath_name: str, shape) -> "_TruthSwath | None":
        entry = self.swaths.get(swath_name)
        if entry is None:
            return None
        cubes = {k: open_cube(entry[k]) for k in ("labels", "normals", "geometry")}
        for k, c in cubes.items():
            if (c.lines, c.samples) != tuple(shape):
                raise InputError(c.path, f"truth raster is {c.lines} x {c.samples}, the swath "
                                         f"{shape[0]} x {shape[1]}")
        return _TruthSwath(cubes["labels"], cubes["normals"], cubes["geometry"])


@dataclass
class _TruthSwath:
    """The truth rasters of one swath, read chunk by chunk like the swath."""

    labels: object
    normals: object
    geometry: object

    def rows(self, row0: int, row1: int, half: int):
        """Labels (int64), true normals, geometry and the planar mask of rows row0:row1."""
        lines = self.labels.lines
        labels = np.nan_to_num(self.labels.read_rows(row0, row1)[..., 0]).astype(np.int64)
        geom = self.geometry.read_rows(row0, row1)
        h0, h1 = max(0, row0 - half), min(lines, row1 + half)
        n_win = self.normals.read_rows(h0, h1)
        # Edge rows are replicated only at the ends of the raster, so the mask of a row does
        # not depend on the chunking.
        n_win = np.pad(n_win, ((half - (row0 - h0), half - (h1 - row1)), (0, 0), (0, 0)),
                       mode="edge")
        planar = _planar_mask(n_win, half)[half:half + (row1 - row0)]
        return labels, n_win[half:half + (row1 - row0)], geom, planar


def _planar_mask(n_true: np.ndarray, half: int, tol_deg: float = 0.5) -> np.ndarray:
    """Pixels whose true normal is the same (within tol) over a (2 half + 1)^2 window."""
    cos_tol = math.cos(math.radians(tol_deg))
    rows, cols, _ = n_true.shape
    ok = np.isfinite(n_true).all(axis=2)
    pad = np.pad(n_true, ((half, half), (half, half), (0, 0)), mode="edge")
    for dr in range(-half, half + 1):
        for dc in range(-half, half + 1):
            if dr == 0 and dc == 0:
                continue
            shifted = pad[half + dr:half + dr + rows, half + dc:half + dc + cols]
            ok &= np.einsum("ijk,ijk->ij", shifted, n_true) >= cos_tol
    return ok


def _local_vectors(theta_i_deg, theta_o_deg, phi_o_deg):
    ti, to, po = (np.radians(np.asarray(a, dtype=np.float64))
                  for a in (theta_i_deg, theta_o_deg, phi_o_deg))
    w_i = np.stack([np.sin(ti), np.zeros_like(ti), np.cos(ti)], axis=1)
    w_o = np.stack([np.sin(to) * np.cos(po), np.sin(to) * np.sin(po), np.cos(to)], axis=1)
    n = np.zeros_like(w_i)
    n[:, 2] = 1.0
    return w_i, w_o, n


# --------------------------------------------------------------------------------------------
# Checks and the segmentation stage (also used by the Blender operators)


def _sun_angles(flight, survey_path) -> tuple[float, float]:
    sun = flight.sun
    if sun.has_angles:
        el, az = float(sun.elevation_deg), float(sun.azimuth_deg)
    else:
        el, az = solar.solar_position(sun.time_utc, sun.latitude_deg, sun.longitude_deg,
                                      elevation_m=sun.site_elevation_m)
        el, az = float(el), float(az)
    solar.check_sun_above_horizon(el, source=f"{survey_path}: flight '{flight.name}': sun")
    return el, az


def _check_cube(swath, cube) -> None:
    if cube.transform is None:
        raise InputError(cube.path, "has no 'map info': the swath must be orthorectified and "
                         "georeferenced (north-up)")
    if not cube.transform.is_north_up:
        raise InputError(cube.path, "map info is rotated; only north-up swaths are supported")
    if cube.wavelengths_nm is None:
        raise InputError(cube.path, "has no 'wavelength' list; the pipeline needs band wavelengths")


def swath_bands(survey: Survey, swath, cube) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Stage 1: the band indices a swath contributes (band range, bad bands), their
    wavelengths and FWHM (nm)."""
    where = f"{survey.path}: swath '{swath.name}'"
    band_idx = bands_mod.band_subset(cube.wavelengths_nm, survey.brdf.band_range_nm,
                                     _bad_bands(cube, survey.brdf.bad_bands),
                                     source=f"{where}: brdf.band_range_nm")
    bands_mod.check_band_count(band_idx.size, f"{where}: brdf")  # issue 11: >= 10 bands
    wl = np.asarray(cube.wavelengths_nm, float)[band_idx]
    fwhm = None if cube.fwhm_nm is None else np.asarray(cube.fwhm_nm, float)[band_idx]
    return band_idx, wl, fwhm


def segment_swath(survey: Survey, swath, cube, sources=None, *, rows_per_chunk: int = 64,
                  progress=None):
    """Stage 2 for one swath: SAM labels against the survey's materials.

    Returns ``(SamResult, band_idx, wavelengths_nm)``; ``sources`` are the reference spectra
    (computed from the survey when None).
    """
    if sources is None:
        sources = _reference_sources(survey, {s.name: open_cube(s.path) for s in survey.swaths})
    band_idx, wl, fwhm = swath_bands(survey, swath, cube)
    refs = _references_on_bands(survey, sources, wl, fwhm)
    seg = sam.classify(cube, refs, [m.threshold_rad for m in survey.materials], bands=band_idx,
                       rows_per_chunk=rows_per_chunk, source=f"{survey.path}: swath '{swath.name}'",
                       material_names=[m.name for m in survey.materials], progress=progress)
    return seg, band_idx, wl


def segment_survey(survey: Survey | str | Path, *, progress: ProgressFn | None = None,
                   cancel: Callable[[], bool] | None = None, rows_per_chunk: int = 64) -> dict:
    """Stage 2 for every swath (what the Blender *segment* operator shows): writes nothing.

    Returns
    -------
    dict
        swath name -> :class:`.sam.SamResult`.
    """
    if not isinstance(survey, Survey):
        survey = load_survey(survey)
    cubes = {s.name: open_cube(s.path) for s in survey.swaths}
    for s in survey.swaths:
        _check_cube(s, cubes[s.name])
    sources = _reference_sources(survey, cubes)
    total = sum(c.lines for c in cubes.values())
    done = 0
    out = {}
    for swath in survey.swaths:
        cube = cubes[swath.name]

        def step(rows, lines, _done=done, _name=swath.name):
            if cancel is not None and cancel():
                raise Cancelled("cancelled")
            if progress is not None:
                progress((_done + rows) / total, f"{_name}: segmenting")

        out[swath.name] = segment_swath(survey, swath, cube, sources,
                                        rows_per_chunk=rows_per_chunk, progress=step)[0]
        done += cube.lines
    return out


# --------------------------------------------------------------------------------------------
# The run


def run_survey(survey: Survey | str | Path, out_dir, *, overwrite: bool = False,
               progress: ProgressFn | None = None, cancel: Callable[[], bool] | None = None,
               options: PipelineOptions = PipelineOptions(), log=None,
               accumulators_out=None, sample_hook=None) -> dict:
    """Run the whole pipeline on a survey and write its results folder atomically.

    Parameters
    ----------
    survey : Survey or path to survey.toml
    out_dir : path
        Results folder (docs/RESULTS.md); it appears only when the run succeeds.
    overwrite : bool
        Replace an existing results folder.
    progress : callable(fraction, message), optional
    cancel : callable() -> bool, optional
        Polled between chunks; True aborts with :class:`Cancelled` and writes nothing.
    options : PipelineOptions
    log : callable(str), optional
        Receives a line per stage.
    accumulators_out : path, optional
        Also save each material's :class:`.binning.BrdfAccumulator` (float64 sums) as
        ``<slug>.npz`` in this folder (created), for merging runs of single swaths
        (:meth:`.binning.BrdfAccumulator.combine_files`). Not part of the results layout.
    sample_hook : callable(swath_name, samples), optional
        Called for every chunk with the samples that reached the grid: a dict of arrays
        ``row``, ``col`` (swath pixel), ``label``, ``theta_i_deg``, ``theta_o_deg``,
        ``phi_o_deg``, ``cell`` (flat grid index), ``normal``, ``w_o`` (world, ENU) and
        ``brdf`` (N, B) 1/sr. For inspection and tests; the arrays are the caller's to keep.

    Returns
    -------
    dict
        The summary written to ``summary.json``.
    """
    if not isinstance(survey, Survey):
        survey = load_survey(survey)
    say = log or (lambda msg: None)
    t_start = time.perf_counter()

    def report(fraction: float, message: str) -> None:
        if cancel is not None and cancel():
            raise Cancelled("cancelled")
        if progress is not None:
            progress(float(min(max(fraction, 0.0), 1.0)), message)

    writer = ResultsWriter(out_dir, overwrite=overwrite)
    writer.open()
    scratch = folders.make_scratch(writer.path.parent, folders.SAMPLES_PREFIX)  # with a lock
    try:
        summary, states = _run(survey, writer, scratch, options, report, say, sample_hook)
        summary["timing_s"] = round(time.perf_counter() - t_start, 3)
        writer.write_summary(summary)
        writer.write_report(report_markdown(summary))
        if accumulators_out is not None:
            folder = Path(accumulators_out)
            folder.mkdir(parents=True, exist_ok=True)
            for st in states:
                st.acc.save_npz(folder / f"{st.slug}.npz")
        writer.commit()
    except BaseException:
        writer.abort()
        raise
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return summary


@dataclass
class _SwathJob:
    swath: object
    flight: object
    cube: object
    band_idx: np.ndarray
    wavelengths_nm: np.ndarray
    fwhm_nm: np.ndarray | None
    trajectory: np.ndarray | None = None


def _preflight(survey: Survey, cubes: dict, cloud_bounds_world) -> tuple[list, list]:
    """Every check that needs the data opened, before any heavy work (docs/PIPELINE.md)."""
    suns = [_sun_angles(f, survey.path) for f in survey.flights]
    jobs = []
    first_wl = None
    for flight in survey.flights:
        for swath in flight.swaths:
            cube = cubes[swath.name]
            _check_cube(swath, cube)
            band_idx, wl, fwhm = swath_bands(survey, swath, cube)
            if first_wl is None:
                first_wl = wl
            elif wl.shape != first_wl.shape or not np.allclose(wl, first_wl, atol=0.5):
                raise InputError(cube.path, "its bands differ from the first swath's; all swaths "
                                 "of a survey must share the sensor's bands")
            # A swath that misses the cloud is a user error; a partial overlap is normal (the
            # samples outside are discarded as "no_point_cloud").
            dsm.check_footprint_overlap(cube.path, cube.transform, (cube.lines, cube.samples),
                                        cloud_bounds_world, min_fraction=0.05)
            job = _SwathJob(swath, flight, cube, band_idx, wl, fwhm)
            if hasattr(swath.sensor, "path"):
                job.trajectory = sensor.read_trajectory_csv(swath.sensor.path, n_rows=cube.lines)
            jobs.append(job)
    return suns, jobs


def _run(survey: Survey, writer: ResultsWriter, scratch: Path, opt: PipelineOptions, report,
         say, sample_hook=None) -> tuple[dict, list]:
    brdf = survey.brdf
    # issue 11: truth schema, memory budget and disk space, decided before any heavy work
    limits.check_run(survey, writer.path.parent, rows_per_chunk=opt.rows_per_chunk,
                     dsm_cell_m=opt.dsm_cell_m)
    report(0.0, "reading the point cloud")
    cloud = read_point_cloud(survey.point_cloud.path, origin="auto")
    origin = np.asarray(cloud.origin, dtype=np.float64)
    if cloud.count < brdf.knn:
        raise InputError(cloud.path, f"has {cloud.count} points, fewer than knn = {brdf.knn}")
    cloud_lo, cloud_hi = cloud.xyz.min(axis=0), cloud.xyz.max(axis=0)
    cubes = {s.name: open_cube(s.path) for s in survey.swaths}
    suns, jobs = _preflight(survey, cubes, (cloud_lo[0] + origin[0], cloud_lo[1] + origin[1],
                                            cloud_hi[0] + origin[0], cloud_hi[1] + origin[1]))
    sources = _reference_sources(survey, cubes)
    truth = _Truth.load(survey.truth.path) if survey.truth is not None else None
    grid = binning.BinGrid(tuple(brdf.theta_i_edges_deg), brdf.theta_o_bins, brdf.phi_o_bins)
    wavelengths_used = jobs[0].wavelengths_nm

    report(0.01, "indexing the point cloud")
    index = normals.build_neighbour_index(cloud.xyz)
    gsd = min(abs(v) for v in jobs[0].cube.transform.pixel_size_m)
    area = max((cloud_hi[0] - cloud_lo[0]) * (cloud_hi[1] - cloud_lo[1]), 1e-6)
    spacing = math.sqrt(area / cloud.count)
    cell = opt.dsm_cell_m or float(min(max(2.0 * spacing, 0.05), max(gsd, 0.05)))
    report(0.02, "building the surface model")
    dsm_grid, dsm_transform = dsm.rasterize_dsm(cloud.xyz, cell)
    rules = geometry_rules(index, cloud.count, area, brdf.knn, opt)
    step_grid = None if opt.height_step_m is None else height_step_raster(dsm_grid,
                                                                         opt.height_step_m)
    say(f"point cloud: {cloud.count} points, DSM {dsm_grid.shape[0]} x {dsm_grid.shape[1]} "
        f"cells of {cell:g} m, kNN radius {rules.knn_radius_m:.3f} m, surface variation floor "
        f"{rules.variation_floor:.2e}")

    plan = forecast.plan_flights_for_sun(survey.flights[0].sun,
                                         n_flights=max(opt.forecast_flights))
    states = _new_states(survey, grid, wavelengths_used.size, scratch, truth is not None, plan)
    n_classes = len(survey.materials) + 1
    confusion = np.zeros((n_classes, n_classes), dtype=np.int64)
    cos_grazing = math.cos(math.radians(opt.grazing_limit_deg))
    flights_out, swaths_out = [], []
    n_total_rows = sum(j.cube.lines for j in jobs)
    rows_done = 0
    shadow_cache: dict = {}

    for job in jobs:
        swath, flight, cube = job.swath, job.flight, job.cube
        el, az = suns[survey.flights.index(flight)]
        w_i = solar.sun_vector(el, az)
        cos_sun = float(w_i[2])
        if flight.name not in shadow_cache:
            flights_out.append({"name": flight.name, "sun_elevation_deg": el,
                                "sun_azimuth_deg": az, "sun_vector_enu": [float(v) for v in w_i]})
            base0 = rows_done / n_total_rows
            shadow_cache[flight.name] = shadow_raster(
                dsm_grid, dsm_transform, w_i, opt.shadow_margin_m,
                poll=lambda f: report(0.05 + 0.8 * base0, f"{flight.name}: casting shadows "
                                                          f"({100 * f:.0f} %)"))
        shadow_grid = shadow_cache[flight.name]
        where = f"{survey.path}: swath '{swath.name}'"
        base = rows_done / n_total_rows
        share = cube.lines / n_total_rows
        report(0.05 + 0.8 * base, f"{swath.name}: segmenting")
        seg, _, _ = segment_swath(
            survey, swath, cube, sources, rows_per_chunk=opt.rows_per_chunk,
            progress=lambda r, n: report(0.05 + 0.8 * (base + 0.3 * share * r / n),
                                         f"{swath.name}: segmenting"))
        writer.write_label_raster(swath.name, seg.labels, transform=cube.transform,
                                  class_names=[m.name for m in survey.materials],
                                  class_colors=[m.display_color for m in survey.materials]
                                  if all(m.display_color for m in survey.materials) else None)
        for st, c in zip(states, seg.counts):
            st.segmented += int(c)
        truth_sw = truth.open_swath(swath.name, (cube.lines, cube.samples)) \
            if truth is not None else None
        ctx = _ChunkContext(
            cube=cube, origin=origin, index=index, dsm_grid=dsm_grid, dsm_transform=dsm_transform,
            shadow_grid=shadow_grid, step_grid=step_grid, rules=rules, options=opt, w_i=w_i,
            cos_sun=cos_sun, cos_grazing=cos_grazing, sensor_spec=swath.sensor,
            trajectory=None if job.trajectory is None else job.trajectory - origin,
            grid=grid, truth=truth, band_idx=job.band_idx, where=where, swath_name=swath.name,
            sample_hook=sample_hook)
        for row0, block in cube.iter_row_chunks(opt.rows_per_chunk, bands=job.band_idx):
            rows = block.shape[0]
            lab = seg.labels[row0:row0 + rows]
            truth_rows = None
            if truth_sw is not None:
                truth_rows = truth_sw.rows(row0, row0 + rows, opt.planar_window_px)
                t_labels, geom = truth_rows[0], truth_rows[2]
                # scored over the truly sunlit pixels whose true class is a survey material
                sunlit = (geom[..., 5] > 0.5) & (t_labels >= 0) & (t_labels < n_classes)
                confusion += np.bincount(
                    t_labels[sunlit] * n_classes + lab[sunlit].astype(np.int64),
                    minlength=n_classes * n_classes).reshape(n_classes, n_classes)
            rr, cc = np.nonzero(lab)
            if rr.size:
                _process_chunk(ctx, states, rr, cc, row0, lab[rr, cc].astype(np.int64),
                               block[rr, cc], truth_rows)
            report(0.05 + 0.8 * (base + share * (0.3 + 0.7 * (row0 + rows) / cube.lines)),
                   f"{swath.name}: BRDF samples")
        rows_done += cube.lines
        swaths_out.append({"name": swath.name, "flight": flight.name, "lines": cube.lines,
                           "samples": cube.samples, "bands_used": int(job.band_idx.size),
                           "masked_pixels": int(seg.n_masked),
                           "unlabelled_pixels": int(seg.n_unlabelled),
                           "segmented": [int(c) for c in seg.counts]})
        del seg

    report(0.86, "statistics")
    materials_out = []
    for st in states:
        materials_out.append(_finish_material(st, survey, grid, wavelengths_used, writer, opt,
                                              plan=plan, truth=truth))
        report(0.86 + 0.12 * len(materials_out) / len(states), f"{st.name}: written")

    summary = {
        "survey": {"name": survey.name, "path": str(survey.path), "crs": survey.crs},
        "grid": {"theta_i_edges_deg": [float(e) for e in grid.theta_i_edges_deg],
                 "theta_o_bins": grid.theta_o_bins, "phi_o_bins": grid.phi_o_bins},
        "bands": {"count": int(wavelengths_used.size),
                  "range_nm": [float(wavelengths_used[0]), float(wavelengths_used[-1])],
                  "report_band_nm": float(brdf.report_band_nm)},
        "point_cloud": {"path": str(cloud.path), "points": int(cloud.count),
                        "origin": [float(v) for v in origin], "dsm_cell_m": cell},
        "geometry": {**rules.to_dict(), "shadow_margin_m": float(opt.shadow_margin_m),
                     "height_step_m": opt.height_step_m, "refine_normals": bool(opt.refine_normals),
                     "normals_refined": int(sum(st.refined for st in states))},
        "flights": flights_out,
        "swaths": swaths_out,
        "materials": materials_out,
    }
    if truth is not None:
        summary["validation"] = _overall_validation(states, confusion, survey, brdf)
    return summary, states


def _bad_bands(cube, survey_bad) -> np.ndarray | None:
    bad = np.zeros(cube.bands, dtype=bool)
    if cube.bad_bands is not None:
        bad |= np.asarray(cube.bad_bands, dtype=bool)
    for b in survey_bad:
        if not 0 <= int(b) < cube.bands:
            raise InputError(cube.path, f"bad band index {b} is outside 0-{cube.bands - 1}")
        bad[int(b)] = True
    return bad


def _new_states(survey, grid, n_bands, scratch, with_truth, plan) -> list[_MaterialState]:
    out = []
    for m in survey.materials:
        out.append(_MaterialState(
            name=m.name, label=m.label, slug=m.slug,
            acc=binning.BrdfAccumulator(grid, n_bands),
            # 8192 buffered spectra per material (6.6 MB at 200 bands) before a chunk file
            store=binning.SampleStore(scratch / m.slug, n_bands, chunk_rows=8192),
            normal_counts=np.zeros(grid.shape, dtype=np.int64),
            angle_acc=binning.BrdfAccumulator(grid, 4),
            forecast=ForecastReducer(grid, plan),
            truth_acc=binning.BrdfAccumulator(grid, n_bands) if with_truth else None,
            normal_err_planar=AngleHistogram() if with_truth else None,
            normal_err_all=AngleHistogram() if with_truth else None))
    return out


@dataclass(frozen=True, eq=False)
class _ChunkContext:
    """What every chunk of one swath needs (read-only)."""

    cube: object
    origin: np.ndarray
    index: object
    dsm_grid: np.ndarray
    dsm_transform: object
    shadow_grid: np.ndarray
    step_grid: np.ndarray | None
    rules: GeometryRules
    options: PipelineOptions
    w_i: np.ndarray
    cos_sun: float
    cos_grazing: float
    sensor_spec: object
    trajectory: np.ndarray | None
    grid: binning.BinGrid
    truth: _Truth | None
    band_idx: np.ndarray
    where: str
    swath_name: str = ""
    sample_hook: Callable | None = None


def _process_chunk(ctx: _ChunkContext, states, rr, cc, row0, labels, reflectance,
                   truth_rows) -> None:
    """Geometry, validity, local angles, BRDF values and binning for one chunk's samples."""
    opt, origin = ctx.options, ctx.origin
    rows_abs = rr + row0
    x, y = ctx.cube.transform.pixel_to_map(cc + 0.5, rows_abs + 0.5)
    xy = np.column_stack([x - origin[0], y - origin[1]])
    z = dsm.sample_heights(ctx.dsm_grid, xy, ctx.dsm_transform)
    pos = np.column_stack([xy, z])
    n_samples = rr.size
    reason = np.full(n_samples, -1, dtype=np.int64)  # -1 = used

    def mark(mask, name):
        sel = (reason < 0) & mask
        reason[sel] = DISCARD_REASONS.index(name)

    mark(~np.isfinite(z), "no_point_cloud")
    sr, sc = _cell_of(ctx.dsm_transform, ctx.dsm_grid.shape, xy[:, 0], xy[:, 1])
    mark(ctx.shadow_grid[sr, sc], "shadow")
    if ctx.step_grid is not None:
        mark(ctx.step_grid[sr, sc], "height_step")
    n = np.full((n_samples, 3), np.nan, dtype=np.float64)
    sv = np.full(n_samples, np.nan)
    refined = np.zeros(n_samples, dtype=bool)
    ok = np.nonzero(reason < 0)[0]
    if ok.size:
        n0, sv0 = normals.estimate_normals(ctx.index, pos[ok], k=ctx.rules.knn,
                                           return_quality=True)
        if opt.refine_normals:
            n[ok], sv[ok], refined[ok] = refine_normals(ctx.index, ctx.dsm_grid,
                                                        ctx.dsm_transform, pos[ok], n0, sv0,
                                                        ctx.rules)
        else:
            n[ok], sv[ok] = n0, sv0
    mark(~np.isfinite(n).all(axis=1), "no_point_cloud")
    mark(~(sv <= ctx.rules.rough_max), "rough_geometry")
    cos_i = n @ ctx.w_i
    mark(~(cos_i >= ctx.cos_grazing), "grazing_sun")

    w_o = np.full((n_samples, 3), np.nan)
    ok = reason < 0
    if ok.any():
        if ctx.trajectory is not None:
            w_o[ok] = sensor.view_vectors_trajectory(pos[ok], rows_abs[ok], ctx.trajectory,
                                                     source=ctx.where, check=False)
        else:
            spec = ctx.sensor_spec
            start = np.asarray(spec.line_start_xy, float) - origin[:2]
            end = np.asarray(spec.line_end_xy, float) - origin[:2]
            w_o[ok] = sensor.view_vectors_flight_line(pos[ok], start, end,
                                                      spec.altitude_m - origin[2],
                                                      source=ctx.where, check=False)
    cos_o = np.einsum("ij,ij->i", n, w_o)
    mark(~(cos_o > 0), "facing_away")

    ok = reason < 0
    ti = np.full(n_samples, np.nan)
    to = np.full(n_samples, np.nan)
    po = np.full(n_samples, np.nan)
    if ok.any():
        ti[ok], to[ok], po[ok] = frames.local_angles(np.broadcast_to(ctx.w_i, (int(ok.sum()), 3)),
                                                     w_o[ok], n[ok])
    cell = np.full(n_samples, -1, dtype=np.int64)
    cell[ok] = ctx.grid.cell_index(ti[ok], to[ok], po[ok])
    mark(cell < 0, "outside_grid")
    f = np.full(reflectance.shape, np.nan, dtype=np.float32)
    ok = reason < 0
    if ok.any():
        f[ok] = radiometry.brdf_from_reflectance(reflectance[ok], ctx.cos_sun, cos_i[ok])
    mark(~np.isfinite(f).all(axis=1), "nan")
    used = reason < 0
    if ctx.sample_hook is not None and used.any():
        ctx.sample_hook(ctx.swath_name, {
            "row": rows_abs[used], "col": cc[used], "label": labels[used],
            "theta_i_deg": ti[used], "theta_o_deg": to[used], "phi_o_deg": po[used],
            "cell": cell[used], "normal": n[used], "w_o": w_o[used], "brdf": f[used]})

    for st in states:
        mine = labels == st.label
        if not mine.any():
            continue
        counts = np.bincount(reason[mine] + 1, minlength=len(DISCARD_REASONS) + 1)
        for k, name in enumerate(DISCARD_REASONS):
            st.discarded[name] += int(counts[k + 1])
        sel = np.nonzero(mine & used)[0]
        if not sel.size:
            continue
        st.refined += int(np.count_nonzero(refined[sel]))
        f_sel = f[sel]
        st.acc.add(cell[sel], f_sel)
        phi_rad = np.radians(po[sel])
        st.angle_acc.add(cell[sel], np.column_stack([ti[sel], to[sel], np.cos(phi_rad),
                                                     np.sin(phi_rad)]))
        st.store.append(cell[sel], f_sel)
        st.normal_counts += statistics.normal_counts(ti[sel], n[sel], ctx.grid)
        st.forecast.add(n[sel].astype(np.float32), w_o[sel].astype(np.float32))
        if truth_rows is not None:
            _truth_for_samples(st, ctx.truth, truth_rows, rr[sel], cc[sel], n[sel], cell[sel],
                               f_sel, ctx.band_idx)


def _truth_for_samples(st, truth, truth_rows, rows, cols, n_est, cell, f_meas,
                       band_idx) -> None:
    """``rows`` are relative to the chunk (the rows of ``truth_rows``)."""
    t_labels, t_normals, t_geom, planar = truth_rows
    n_true = t_normals[rows, cols].astype(np.float64)
    err = validation.angle_errors_deg(n_est, n_true)
    st.normal_err_all.add(err)
    st.normal_err_planar.add(err[planar[rows, cols]])
    # The true BRDF of each sample: the model of its *true* material at its true local
    # geometry (the generator's angles, computed from the analytic scene). Samples whose true
    # material is not a listed one have no truth and are left out of both means, so the
    # comparison is over the same samples.
    g = t_geom[rows, cols]
    true_label = t_labels[rows, cols]
    for label in np.unique(true_label):
        model = truth.models.get(int(label))
        sel = true_label == label
        if model is None:
            if st.untrue_acc is None:
                st.untrue_acc = binning.BrdfAccumulator(st.acc.grid, f_meas.shape[1])
            st.untrue_acc.add(cell[sel], f_meas[sel])
            continue
        w_i, w_o, z = _local_vectors(g[sel, 2], g[sel, 3], g[sel, 4])
        f_true = model.evaluate(w_i, w_o, z)
        if f_true.shape[1] != band_idx.size:
            f_true = f_true[:, band_idx]
        st.truth_acc.add(cell[sel], f_true.astype(np.float64))


def _paired_mean(st: _MaterialState) -> np.ndarray:
    """Mean measured BRDF per cell over the samples that have a truth (all used samples but
    those in ``untrue_acc``), so that it pairs with ``truth_acc``."""
    if st.untrue_acc is None:
        return st.acc.mean()
    count = st.acc.count - st.untrue_acc.count
    total = st.acc.sum() - st.untrue_acc.sum()
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count[..., None] > 0, total / count[..., None], np.nan)


def _mean_angles_deg(angle_acc: binning.BrdfAccumulator) -> dict:
    m = angle_acc.mean()
    return {"theta_i_mean_deg": m[..., 0], "theta_o_mean_deg": m[..., 1],
            "phi_o_mean_deg": np.degrees(np.arctan2(m[..., 3], m[..., 2])) % 360.0}


def _finish_material(st: _MaterialState, survey, grid, wl, writer, opt, plan, truth) -> dict:
    brdf = survey.brdf
    st.store.flush()
    count = st.acc.count
    mean = st.acc.mean().astype(np.float32)
    std = st.acc.std().astype(np.float32)
    t_count, t_mean, t_std = trimmed_stats_bounded(st.store, grid, st.store.directory.parent
                                                   / f"{st.slug}.trim",
                                                   trim_fraction=opt.trim_fraction)
    writer.write_material_brdf(
        st.slug, wl, grid.theta_i_edges_deg, grid.theta_o_edges_deg, grid.phi_o_edges_deg,
        count, mean, std, trimmed_mean=t_mean, trimmed_std=t_std, trimmed_count=t_count,
        trim_fraction=opt.trim_fraction, material_name=st.name,
        mean_angles_deg=_mean_angles_deg(st.angle_acc))
    writer.write_material_figures(st.slug, count, mean, wl, grid.theta_i_edges_deg,
                                  report_band_nm=brdf.report_band_nm, material_name=st.name)
    samples = {"segmented": st.segmented, "used": st.used, "discarded": dict(st.discarded)}
    ms = statistics.material_summary(st.acc, trimmed=(t_count, t_mean, t_std),
                                     normal_cell_counts=st.normal_counts, samples=samples,
                                     min_samples=brdf.min_cell_samples)
    fc = None
    if st.used:
        n_kept, wo_kept = st.forecast.samples()
        fc = forecast.forecast_occupation(n_kept, wo_kept, plan, grid,
                                          flight_counts=opt.forecast_flights)
    entry = {"id": st.label, "name": st.name, "slug": st.slug}
    entry.update(statistics.results_fields(ms, fc))
    entry.setdefault("forecast_coverage_pct", {str(c): None for c in opt.forecast_flights})
    entry["samples_refined"] = int(st.refined)
    if fc is not None:
        entry["forecast_flights"] = [f.to_dict() if hasattr(f, "to_dict") else f for f in plan]
    if truth is not None:
        entry["validation"] = _material_validation(st, brdf)
    return entry


def _material_validation(st: _MaterialState, brdf) -> dict:
    out = {"normals": st.normal_err_planar.summary()}
    out["normals"]["all_samples"] = st.normal_err_all.summary()
    out["brdf"] = validation.brdf_errors(_paired_mean(st), st.truth_acc.mean(),
                                         st.truth_acc.count, min_samples=brdf.min_cell_samples)
    return out


def _overall_validation(states, confusion, survey, brdf) -> dict:
    labels = list(range(len(survey.materials) + 1))
    if confusion.sum():
        seg = validation.scores_from_confusion(confusion, labels)
    else:
        seg = {"overall_accuracy": float("nan"), "kappa": float("nan"), "per_class": {}}
    planar, every = AngleHistogram(), AngleHistogram()
    for st in states:
        planar.merge(st.normal_err_planar)
        every.merge(st.normal_err_all)
    normals_v = planar.summary()
    normals_v["all_samples"] = every.summary()
    means = [_paired_mean(st) for st in states]
    truths = [st.truth_acc.mean() for st in states]
    counts = [st.truth_acc.count for st in states]
    brdf_v = validation.brdf_errors(np.concatenate([m.reshape(-1, m.shape[-1]) for m in means]),
                                    np.concatenate([m.reshape(-1, m.shape[-1]) for m in truths]),
                                    np.concatenate([c.reshape(-1) for c in counts]),
                                    min_samples=brdf.min_cell_samples)
    brdf_v["min_samples"] = int(brdf.min_cell_samples)
    return {"segmentation": {"overall_accuracy": seg["overall_accuracy"], "kappa": seg["kappa"],
                             "mask": "truth sunlit pixels", "pixels": int(confusion.sum()),
                             "per_class": seg.get("per_class", {}),
                             "confusion": confusion.tolist()},
            "normals": normals_v, "brdf": brdf_v}


# --------------------------------------------------------------------------------------------
# Command line


def print_tables(summary: dict, stream=None) -> None:
    """Print Tables 1-5 and the validation (the command line's view of the summary)."""
    stream = stream or sys.stdout
    print(report_markdown(summary), file=stream)
    if summary.get("validation"):
        print(validation_text(summary), file=stream)


def _pct(v) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{100.0 * v:.2f} %"


def _deg(v) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.2f} deg"


def validation_text(summary: dict) -> str:
    """The validation against the ground truth as plain text (overall, then per material)."""
    v = summary.get("validation") or {}
    seg, nor, brdf = v.get("segmentation") or {}, v.get("normals") or {}, v.get("brdf") or {}
    acc, kappa = seg.get("overall_accuracy"), seg.get("kappa")
    lines = ["Validation against the ground truth",
             f"  segmentation: overall accuracy "
             f"{'n/a' if acc is None else f'{acc:.5f}'}, kappa "
             f"{'n/a' if kappa is None else f'{kappa:.4f}'} over {seg.get('pixels', 0):,} "
             "truly sunlit pixels",
             f"  normals on planar facets: median {_deg(nor.get('median_deg'))}, p95 "
             f"{_deg(nor.get('p95_deg'))} ({nor.get('count', 0):,} samples); all samples: "
             f"median {_deg((nor.get('all_samples') or {}).get('median_deg'))}",
             f"  BRDF cells (>= {brdf.get('min_samples', 10)} samples): median relative "
             f"error {_pct(brdf.get('median_relative_error'))}, p95 "
             f"{_pct(brdf.get('p95_relative_error'))} over {brdf.get('cells', 0):,} cells",
             "  per material:        normals median / p95      BRDF median / p95        cells"]
    per_class = seg.get("per_class") or {}
    for m in summary.get("materials") or []:
        mv = m.get("validation") or {}
        mn, mb = mv.get("normals") or {}, mv.get("brdf") or {}
        pc = per_class.get(str(m["id"])) or per_class.get(m["id"]) or {}
        pa = pc.get("producer_accuracy")
        lines.append(f"    {m['id']:>2} {m['name'][:18]:18s} {_deg(mn.get('median_deg')):>10} / "
                     f"{_deg(mn.get('p95_deg')):>10}   {_pct(mb.get('median_relative_error')):>8}"
                     f" / {_pct(mb.get('p95_relative_error')):>8}   {mb.get('cells', 0):>5}"
                     f"   (producer's accuracy {'n/a' if pa is None else f'{pa:.4f}'})")
    return "\n".join(lines)


def run_survey_cli(survey_path, out, overwrite: bool = False) -> int:
    """``spectral-brdf run``: run, print the tables and the validation, return the status."""
    def progress(fraction, message, _last=[-1.0]):
        if fraction - _last[0] >= 0.1 or fraction >= 1.0:
            _last[0] = fraction
            print(f"[{fraction * 100:5.1f} %] {message}", file=sys.stderr)

    summary = run_survey(survey_path, out, overwrite=overwrite, progress=progress)
    print_tables(summary)
    print(f"results written to {Path(out).resolve()}")
    return 0
