# SPDX-License-Identifier: GPL-3.0-or-later
"""Sky-view factor of surface samples from the DSM: how much of an isotropic sky a facet sees.

For a facet with unit normal ``n`` under an isotropic sky of radiance ``E_s / pi`` (``E_s`` the
sky irradiance on an open horizontal surface), the sky irradiance it receives is ``V E_s`` with

    V = (1 / pi) * integral over the visible sky of max(0, n . w) dw

``V = 1`` on open horizontal ground, ``(1 + n_z) / 2`` on an unobstructed tilted facet, less next
to walls, under trees and in street canyons. The visible sky is the part of the upper hemisphere
above the local horizon, which :func:`horizon_elevations` finds on the DSM in ``n_azimuths``
compass directions; :func:`sky_view_factor` integrates over it with a fixed quadrature (azimuth
sectors x elevation rings, each ring counted by the fraction of it above the horizon), normalised
so that open horizontal ground gives exactly 1.

The DSM holds the top surface: overhangs and tree crowns are solid, NaN cells (holes in the cloud)
never obstruct.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["horizon_elevations", "sky_view_factor", "SkyQuadrature"]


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


class SkyQuadrature:
    """Directions and weights of the sky integral: ``n_azimuths`` sectors x ``n_rings`` rings.

    Sector ``k`` is centred on azimuth ``k 360 / n_azimuths`` (the directions of
    :func:`horizon_elevations`); rings are uniform in elevation. Weight of a cell: its solid
    angle ``dphi (sin e_hi - sin e_lo)``, divided by ``sum(weight sin e)`` so that open
    horizontal ground integrates to exactly 1.
    """

    def __init__(self, n_azimuths: int = 16, n_rings: int = 16):
        self.n_azimuths, self.n_rings = int(n_azimuths), int(n_rings)
        edges = np.linspace(0.0, math.pi / 2.0, self.n_rings + 1)
        self.ring_lo_rad, self.ring_hi_rad = edges[:-1], edges[1:]
        e = 0.5 * (edges[:-1] + edges[1:])
        az = 2.0 * math.pi * np.arange(self.n_azimuths) / self.n_azimuths
        dphi = 2.0 * math.pi / self.n_azimuths
        # directions (K, E, 3) in ENU
        self.directions = np.stack([np.cos(e)[None, :] * np.sin(az)[:, None],
                                    np.cos(e)[None, :] * np.cos(az)[:, None],
                                    np.broadcast_to(np.sin(e), (self.n_azimuths, self.n_rings))],
                                   axis=-1)
        w = dphi * (np.sin(edges[1:]) - np.sin(edges[:-1]))
        weights = np.broadcast_to(w, (self.n_azimuths, self.n_rings))
        self.weights = weights / float((weights * self.directions[..., 2]).sum())


def sky_view_factor(normals, horizons_rad, quadrature: SkyQuadrature | None = None,
                    block: int = 8192) -> np.ndarray:
    """Sky-view factor ``V`` of facets with the given normals and horizons.

    Parameters
    ----------
    normals : (N, 3) array
        Unit normals (ENU).
    horizons_rad : (N, K) array
        Horizon elevation per sample in the K directions of :func:`horizon_elevations` (its
        raster read at the samples' cells, transposed); NaN counts as an open horizon.
    quadrature : SkyQuadrature, optional
        Must have ``n_azimuths == K``.

    Returns
    -------
    (N,) float64 in [0, 1]; NaN where the normal is not finite.
    """
    n = np.asarray(normals, dtype=np.float64)
    h = np.asarray(horizons_rad, dtype=np.float64)
    q = quadrature or SkyQuadrature(n_azimuths=h.shape[1])
    if h.shape[1] != q.n_azimuths:
        raise ValueError(f"horizons have {h.shape[1]} directions, the quadrature "
                         f"{q.n_azimuths}")
    dirs = q.directions.reshape(-1, 3)                      # (K E, 3)
    weights = q.weights.reshape(1, q.n_azimuths, q.n_rings)
    span = q.ring_hi_rad - q.ring_lo_rad
    out = np.full(n.shape[0], np.nan)
    for s in range(0, n.shape[0], block):
        e = min(n.shape[0], s + block)
        hb = np.nan_to_num(h[s:e], nan=0.0)[:, :, None]     # (b, K, 1)
        visible = np.clip((q.ring_hi_rad[None, None, :] - hb) / span[None, None, :], 0.0, 1.0)
        facing = np.maximum(n[s:e] @ dirs.T, 0.0).reshape(e - s, q.n_azimuths, q.n_rings)
        out[s:e] = (visible * facing * weights).sum(axis=(1, 2))
    out[~np.isfinite(n).all(axis=1)] = np.nan
    return np.clip(out, 0.0, 1.0, out=out)
