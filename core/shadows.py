# SPDX-License-Identifier: GPL-3.0-or-later
"""Cast shadows: is the sun hidden from a sample by the surface model (a horizon test)?

From each sample the test marches along the ray toward the sun, ``p + d * (u, tan e)`` with
``u`` the sun's horizontal unit direction, ``e`` its elevation and ``d`` the horizontal distance,
and reports a shadow where the DSM rises above the ray by more than ``tolerance_m`` anywhere in
``start_distance_m <= d <= max distance``. The DSM is read bilinearly (exact on planes, so a
sunlit slope never shadows itself through its own discretisation). Vectorised over samples in
chunks and over blocks of steps, dropping samples as soon as they are decided (shadowed, or the
ray is above the highest DSM cell, or it has left the raster).

The sample's own facet must not count as an occluder:

* the march starts ``start_distance_m`` away (default 1.5 cells), past the 2 x 2 cell centres
  that give the sample's own height;
* ``tolerance_m`` (default 0.1 m) absorbs the DSM's roughness and the sample height's own
  error (a "max" DSM sits above a sample placed on the mean surface by up to the roughness).

A facet turned away from the sun (``w_i . n <= 0``, an *attached* shadow) is not this test's
business: the caller drops it with the normal. Here that facet, if it is a roof slope steeper
than the sun, also reads as shadowed (the roof behind it blocks the sun), which is correct.

The sun vector is DESIGN.md's: ``w_i`` toward the sun, east-north-up, so the shadow of a wall
falls on the side away from the sun's azimuth. A sun at or below the horizon shadows everything;
a sun at the zenith shadows nothing (a DSM has no overhangs).

:func:`cast_shadow_mask` is that test for arbitrary samples, the slow reference;
:func:`shadow_raster` gives the same test for every cell centre of a whole DSM at once (a sweep
along sun-parallel lines with a suffix maximum), which is what the pipeline runs once per flight.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy import ndimage

from .dsm import bilinear_at_pixel
from .io.georef import Affine

__all__ = ["cast_shadow_mask"]

_BLOCK_ELEMENTS = 1 << 20  # samples x steps evaluated at once (bounds memory to ~50 MB)
_THREADS = 2  # blocks of the shadow_raster sweep evaluated at once


def cast_shadow_mask(
    dsm,
    transform: Affine,
    sun_vector,
    positions,
    *,
    step_m: float | None = None,
    max_distance_m: float | None = None,
    tolerance_m: float = 0.1,
    start_distance_m: float | None = None,
    chunk_size: int = 65536,
) -> np.ndarray:
    """True where a sample is in the cast shadow of the surface model.

    Parameters
    ----------
    dsm : (rows, cols) float array (NaN cells never occlude)
    transform : Affine of the DSM
    sun_vector : (3,) toward the sun, east-north-up (need not be unit length)
    positions : (N, 3) sample positions in the DSM's map frame (NaN rows: False)
    step_m : horizontal march step; default half a DSM cell
    max_distance_m : stop marching after this horizontal distance; default: until the ray is
        above the highest DSM cell or leaves the raster
    tolerance_m : the DSM must exceed the ray by more than this to occlude
    start_distance_m : the march starts this far away; default 1.5 DSM cells
    chunk_size : samples processed at once

    Returns
    -------
    (N,) bool
    """
    dsm = np.asarray(dsm, dtype=np.float32)
    if dsm.ndim != 2:
        raise ValueError(f"dsm must be 2-D, got shape {dsm.shape}")
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"positions must be (N, 3), got shape {pos.shape}")
    sun = np.asarray(sun_vector, dtype=np.float64).reshape(3)
    n = pos.shape[0]
    norm = np.linalg.norm(sun)
    if not norm > 0:
        raise ValueError("sun_vector must be non-zero")
    sun = sun / norm
    horizontal = float(np.hypot(sun[0], sun[1]))
    finite = np.isfinite(pos).all(axis=1)
    if sun[2] <= 0:
        return finite.copy()
    if horizontal < 1e-12 or n == 0:
        return np.zeros(n, dtype=bool)

    cell_m = float(min(transform.pixel_size_m))
    step_m = 0.5 * cell_m if step_m is None else float(step_m)
    start_m = 1.5 * cell_m if start_distance_m is None else float(start_distance_m)
    if not step_m > 0:
        raise ValueError(f"step_m must be positive, got {step_m}")
    tan_e = sun[2] / horizontal
    ux, uy = sun[0] / horizontal, sun[1] / horizontal
    # Pixel-space step per metre along the ray (the transform is affine).
    c_a, r_a = transform.map_to_pixel(0.0, 0.0)
    c_b, r_b = transform.map_to_pixel(ux, uy)
    dc, dr = float(c_b - c_a), float(r_b - r_a)
    rows, cols = dsm.shape
    top = float(np.nanmax(dsm)) if np.isfinite(dsm).any() else -np.inf

    shadow = np.zeros(n, dtype=bool)
    idx_all = np.nonzero(finite)[0]
    for start in range(0, idx_all.size, chunk_size):
        idx = idx_all[start : start + chunk_size]
        px, py, pz = pos[idx, 0], pos[idx, 1], pos[idx, 2]
        c0, r0 = transform.map_to_pixel(px, py)
        # Horizontal distance after which nothing can occlude: the ray is above the highest
        # cell, or has left the raster.
        with np.errstate(divide="ignore", invalid="ignore"):
            d_top = (top - tolerance_m - pz) / tan_e
            d_exit = np.minimum(_exit_distance(c0, dc, cols), _exit_distance(r0, dr, rows))
        d_end = np.minimum(d_top, d_exit)
        if max_distance_m is not None:
            d_end = np.minimum(d_end, float(max_distance_m))
        active = np.nonzero(d_end >= start_m)[0]
        hit = np.zeros(idx.size, dtype=bool)
        d_block0 = start_m
        while active.size:
            remaining = int(np.ceil((d_end[active].max() - d_block0) / step_m)) + 1
            n_steps = max(1, min(_BLOCK_ELEMENTS // active.size, remaining))
            d = d_block0 + step_m * np.arange(n_steps)
            a_c, a_r = c0[active, None], r0[active, None]
            h = bilinear_at_pixel(dsm, a_c + d * dc, a_r + d * dr)
            blocked = (h > pz[active, None] + d * tan_e + tolerance_m) & (d <= d_end[active, None])
            hit[active] = blocked.any(axis=1)
            d_block0 = d_block0 + step_m * n_steps
            active = active[~hit[active] & (d_end[active] >= d_block0)]
        shadow[idx] = hit
    return shadow


def _exit_distance(p0: np.ndarray, dp: float, size: int) -> np.ndarray:
    """Ray distance at which pixel coordinate ``p0 + d * dp`` leaves [0, size]."""
    if dp > 0:
        return (size - p0) / dp
    if dp < 0:
        return -p0 / dp
    return np.where((p0 >= 0) & (p0 <= size), np.inf, -np.inf)


# --------------------------------------------------------------------------------------------
# The fast raster of a whole DSM (the pipeline's; cast_shadow_mask above is its reference)


def shadow_raster(dsm_grid, dsm_transform, sun_vector, margin_m: float = 0.0, *,
                  method: str = "sweep", tolerance_m: float = 0.1, block_cells: int = 65536,
                  poll=None) -> np.ndarray:
    """Cast shadow of every DSM cell centre, dilated by a safety margin.

    Each cell centre, at its own DSM height, is shadowed when the bilinear DSM rises more than
    ``tolerance_m`` above its ray toward the sun anywhere from 1.5 cells away to the raster's
    edge (the test of :func:`cast_shadow_mask`, whose defaults this follows). Cells
    within ``margin_m`` (a disc) of a shadowed cell are shadowed too
    (:attr:`.pipeline.PipelineOptions.shadow_margin_m`). The pipeline computes it once per
    flight for all its swaths, so a sample's shadow depends neither on the chunking nor on
    which swaths are run.

    Parameters
    ----------
    method : "sweep" or "march"
        ``"march"`` calls :func:`cast_shadow_mask` for every cell centre (~10 us a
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
            out[start:stop] = cast_shadow_mask(dsm_grid, dsm_transform, sun, pos,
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
    return dilate_disc(out, float(margin_m) / float(min(dsm_transform.pixel_size_m)))


def dilate_disc(mask: np.ndarray, radius_cells: float) -> np.ndarray:
    """``mask`` dilated by a disc of ``radius_cells`` (no change below one cell)."""
    r = float(radius_cells)
    if r < 1.0 or not mask.any():
        return mask
    half = int(math.floor(r))
    yy, xx = np.mgrid[-half:half + 1, -half:half + 1]
    return ndimage.binary_dilation(mask, structure=(xx * xx + yy * yy) <= r * r + 1e-9)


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
    blocks = []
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
        blocks.append((j, j1, k0, k1))
        j = j1

    def sweep(block):
        j, j1, k0, k1 = block
        if k1 >= k0:
            s = ds * np.arange(k0, k1 + 1, dtype=np.float64)
            pc = s[None, :] * a[0] + t_line[j:j1, None] * b[0]
            pr = s[None, :] * a[1] + t_line[j:j1, None] * b[1]
            g = bilinear_at_pixel(dsm_grid, pc, pr)  # float64
            del pc, pr
            unknown = ~np.isfinite(g)
            g -= s[None, :] * rise
            g[unknown] = -np.inf
            del unknown
            m = np.maximum.accumulate(g[:, ::-1], axis=1)[:, ::-1]
            del g
            for i in range(j, j1):
                if length[i]:
                    suffix[offset[i]:offset[i + 1]] = m[i - j, k_lo[i] - k0:k_hi[i] - k0 + 1]
        return 0.5 * j1 / n_lines

    out = np.zeros((rows, cols), dtype=bool)
    block = max(1, max_block // max(cols, 1))
    cc = np.arange(cols) + 0.5

    def cast(r0):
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
        return 0.5 + 0.5 * r1 / rows

    # Two threads (numpy releases the GIL in the array work): the blocks write disjoint parts
    # of ``suffix`` and ``out``, so the raster does not depend on the threads; ``poll`` is
    # called from this thread, in block order.
    pool = ThreadPoolExecutor(_THREADS)
    try:
        for fn, jobs in ((sweep, blocks), (cast, range(0, rows, block))):
            for done in pool.map(fn, jobs):
                if poll is not None:
                    poll(done)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return out
