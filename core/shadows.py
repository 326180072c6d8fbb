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
"""

from __future__ import annotations

import numpy as np

from .dsm import bilinear_at_pixel
from .io.georef import Affine

__all__ = ["cast_shadow_mask"]

_BLOCK_ELEMENTS = 1 << 20  # samples x steps evaluated at once (bounds memory to ~50 MB)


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
