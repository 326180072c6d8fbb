# SPDX-License-Identifier: GPL-3.0-or-later
"""Sky-view factor of surface samples from the DSM: how much of an isotropic sky a facet sees.

For a facet with unit normal ``n`` under an isotropic sky of radiance ``E_s / pi`` (``E_s`` the
sky irradiance on an open horizontal surface), the sky irradiance it receives is ``V E_s`` with

    V = (1 / pi) * integral over the visible sky of max(0, n . w) dw

``V = 1`` on open horizontal ground, ``(1 + n_z) / 2`` on an unobstructed tilted facet, less next
to walls, under trees and in street canyons. The visible sky is the part of the upper hemisphere
above the local horizon, which :func:`horizon_elevations` finds on the DSM in ``n_azimuths``
compass directions; :func:`sky_view_factor` integrates over it, analytically in elevation and by
the midpoint rule in azimuth, so that open horizontal ground gives exactly 1.

The DSM holds the top surface: overhangs and tree crowns are solid, NaN cells (holes in the cloud)
never obstruct.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["dsm_normals", "horizon_elevations", "sky_view_factor"]


def horizon_elevations(dsm_grid, cell_m: float, *, n_azimuths: int = 16,
                       max_distance_m: float = 40.0, tolerance_m: float = 0.1,
                       step_growth: float = 1.05) -> np.ndarray:
    """Elevation of the local horizon of every DSM cell, in ``n_azimuths`` compass directions.

    The horizon toward azimuth ``a_k = k 360 / n_azimuths`` (clockwise from north) of a cell at
    height ``z`` is ``max_d atan((z(d) - z - tolerance_m) / d)`` over the cells at distance
    ``d`` along that direction, from one cell out to ``max_distance_m``; distances grow
    geometrically (``step_growth``), so the cost is ``O(n_azimuths log(max/cell))`` passes over
    the raster. ``tolerance_m`` keeps the height noise of the cloud from raising a horizon.

    Parameters
    ----------
    dsm_grid : (rows, cols) array
        Heights (m) of a north-up DSM (row 0 north), NaN = no data.
    cell_m : float
        Cell size (m).

    Returns
    -------
    (n_azimuths, rows, cols) float32
        Horizon elevation in radians, >= 0 (an open horizon is 0); NaN where the cell is NaN.
    """
    z = np.asarray(dsm_grid, dtype=np.float32)
    rows, cols = z.shape
    occluder = np.where(np.isfinite(z), z, -np.inf).astype(np.float32)
    max_cells = max(1.0, float(max_distance_m) / float(cell_m))
    radii = [1.0]
    while radii[-1] < max_cells:
        radii.append(min(max_cells, max(radii[-1] + 1.0, radii[-1] * step_growth)))
    out = np.zeros((n_azimuths, rows, cols), dtype=np.float32)
    for k in range(n_azimuths):
        az = 2.0 * math.pi * k / n_azimuths
        dc, dr = math.sin(az), -math.cos(az)  # rows grow southward
        best = np.zeros((rows, cols), dtype=np.float32)  # tan of the horizon, >= 0
        seen = set()
        for r in radii:
            oc, orow = int(round(r * dc)), int(round(r * dr))
            if (oc, orow) in seen or (oc == 0 and orow == 0):
                continue
            seen.add((oc, orow))
            if abs(oc) >= cols or abs(orow) >= rows:
                continue
            dist = math.hypot(oc, orow) * float(cell_m)
            # target[i, j] = occluder[i + orow, j + oc] where inside the raster
            r0, r1 = max(0, -orow), min(rows, rows - orow)
            c0, c1 = max(0, -oc), min(cols, cols - oc)
            shifted = occluder[r0 + orow:r1 + orow, c0 + oc:c1 + oc]
            with np.errstate(invalid="ignore"):
                rise = (shifted - z[r0:r1, c0:c1] - tolerance_m) / dist
            view = best[r0:r1, c0:c1]
            np.fmax(view, rise, out=view)
        out[k] = np.arctan(best)
    out[:, ~np.isfinite(z)] = np.nan
    return out


def sky_view_factor(normals, horizons_rad, block: int = 65536) -> np.ndarray:
    """Sky-view factor ``V`` of facets with the given normals and horizons.

    The integral over elevation is analytic: toward azimuth ``a`` the integrand is
    ``(p cos e + q sin e) cos e`` with ``p = n_h . u(a)``, ``q = n_z``; from the higher of the
    horizon ``h`` and the facet's own tangent plane ``e0 = atan2(max(0, -p), q)`` to the zenith
    it integrates to ``p (pi/4 - h'/2 - sin(2h')/4) + q cos^2(h') / 2``. The azimuth integral
    is the midpoint rule over the K horizon directions, so open horizontal ground gives
    exactly 1 (an unobstructed tilted facet (1 + n_z)/2 within 0.1 % at K = 16).

    Parameters
    ----------
    normals : (N, 3) array
        Unit normals (ENU), ``n_z >= 0``.
    horizons_rad : (N, K) array
        Horizon elevation per sample in the K directions of :func:`horizon_elevations`
        (azimuths ``k 360 / K``); NaN counts as an open horizon.

    Returns
    -------
    (N,) float64 in [0, 1]; NaN where the normal is not finite.
    """
    n = np.asarray(normals, dtype=np.float64)
    h_all = np.asarray(horizons_rad, dtype=np.float64)
    k = h_all.shape[1]
    az = 2.0 * math.pi * np.arange(k) / k
    u = np.stack([np.sin(az), np.cos(az)])                  # (2, K) horizontal unit vectors
    out = np.empty(n.shape[0])
    for s in range(0, n.shape[0], block):
        e = min(n.shape[0], s + block)
        p = n[s:e, :2] @ u                                    # (b, K)
        q = n[s:e, 2:3]
        h = np.nan_to_num(h_all[s:e], nan=0.0)
        with np.errstate(invalid="ignore"):
            h = np.maximum(h, np.arctan2(np.maximum(-p, 0.0), q))
        term = p * (math.pi / 4.0 - h / 2.0 - np.sin(2.0 * h) / 4.0) + q * np.cos(h) ** 2 / 2.0
        out[s:e] = term.sum(axis=1) * (2.0 / k)               # (1/pi) * dphi = 2 / K
    out[~np.isfinite(n).all(axis=1)] = np.nan
    return np.clip(out, 0.0, 1.0, out=out)


def dsm_normals(dsm_grid, cell_m: float) -> np.ndarray:
    """Unit normals (rows, cols, 3) ENU of a north-up DSM from its central differences.

    NaN where a cell or a neighbour it needs is NaN. Coarse next to steps (a wall foot reads
    as a steep slope): callers exclude height steps.
    """
    z = np.asarray(dsm_grid, dtype=np.float64)
    dz_drow, dz_dcol = np.gradient(z, float(cell_m))
    # rows grow southward: dz/dy = -dz/drow
    n = np.stack([-dz_dcol, dz_drow, np.ones_like(z)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return n.astype(np.float32)
