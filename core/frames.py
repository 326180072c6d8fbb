# SPDX-License-Identifier: GPL-3.0-or-later
"""Local BRDF frames: angles of the sun and the sensor relative to each sample's surface.

Convention (docs/DESIGN.md): ``z = n``; ``x`` is the projection of ``w_i`` (toward the sun) on
the tangent plane, so ``phi_i = 0``; ``y = z cross x`` (right-handed). ``theta`` is measured
from z, ``phi_o = atan2(w_o . y, w_o . x)`` in [0, 360). The backscatter hotspot (``w_o = w_i``)
is at ``phi_o = 0`` and the mirror direction at ``phi_o = 180``, ``theta_o = theta_i``.
Seen from above (z toward the viewer) ``phi_o`` grows counter-clockwise from the sun's side.

This is the paper's "align n with (0,0,1), then rotate about z so that phi_i = 0" (Section 5.4)
without building a rotation matrix per sample: the rotated coordinates of a vector are its dot
products with the frame axes.

Degenerate frame: when ``w_i`` is parallel (or antiparallel) to ``n`` the tangent projection of
``w_i`` vanishes and ``phi_o`` is undefined; ``x`` then falls back to the tangent projection of
world north (0, 1, 0), and to that of world east (1, 0, 0) when ``n`` is itself along north.
"""

from __future__ import annotations

import numpy as np

_DEGENERATE = 1e-9  # |tangent projection| below this (unit vectors) counts as parallel


def _unit_rows(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape[-1:] != (3,) or a.ndim > 2:
        raise ValueError(f"{name} must be (3,) or (N, 3), got shape {a.shape}")
    a = np.atleast_2d(a)
    with np.errstate(invalid="ignore", divide="ignore"):
        return a / np.linalg.norm(a, axis=1, keepdims=True)


def _rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def local_frame(w_i, n) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-sample orthonormal frame ``(x, y, z)`` with ``z = n`` and ``w_i`` in the x-z plane.

    Parameters
    ----------
    w_i : (3,) or (N, 3) array_like
        Direction toward the sun (any length; normalised here). One vector is broadcast.
    n : (3,) or (N, 3) array_like
        Surface normals (any length; normalised here).

    Returns
    -------
    x, y, z : (N, 3) float64
        ``x`` = normalised tangent projection of ``w_i`` (fallback: of north, then east, see the
        module docstring), ``y = z cross x``, ``z = n``. NaN rows for NaN or zero inputs.
    """
    wi = _unit_rows(w_i, "w_i")
    z = _unit_rows(n, "n")
    wi, z = np.broadcast_arrays(wi, z)
    x = wi - _rowdot(wi, z)[:, None] * z
    norm = np.linalg.norm(x, axis=1)
    degenerate = norm < _DEGENERATE
    if np.any(degenerate):
        zd = z[degenerate]
        fallback = np.array([0.0, 1.0, 0.0]) - zd[:, 1:2] * zd
        along_north = np.linalg.norm(fallback, axis=1) < _DEGENERATE
        fallback[along_north] = (np.array([1.0, 0.0, 0.0])
                                 - zd[along_north, 0:1] * zd[along_north])
        x = x.copy()
        x[degenerate] = fallback
        norm = np.linalg.norm(x, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        x = x / norm[:, None]
    y = np.cross(z, x)
    return x, y, np.array(z)


def to_local(v, frame) -> np.ndarray:
    """Coordinates of vectors in per-sample frames.

    Parameters
    ----------
    v : (3,) or (N, 3) array_like
        Vectors in the world frame.
    frame : tuple of three (N, 3) arrays
        ``(x, y, z)`` from :func:`local_frame`.

    Returns
    -------
    (N, 3) float64
        ``(v . x, v . y, v . z)`` per row.
    """
    vv = np.atleast_2d(np.asarray(v, dtype=np.float64))
    vv, x, y, z = np.broadcast_arrays(vv, *frame)
    return np.stack([_rowdot(vv, x), _rowdot(vv, y), _rowdot(vv, z)], axis=1)


def local_angles(w_i, w_o, n) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zenith angles of sun and sensor and the sensor's azimuth in the local BRDF frame.

    Parameters
    ----------
    w_i : (3,) or (N, 3) array_like
        Toward the sun.
    w_o : (3,) or (N, 3) array_like
        Toward the sensor.
    n : (3,) or (N, 3) array_like
        Surface normals.

    Returns
    -------
    theta_i_deg, theta_o_deg, phi_o_deg : (N,) float64
        ``theta`` from the normal in [0, 180] (above 90: behind the facet, for the caller to
        drop); ``phi_o`` in [0, 360), 0 toward the sun's side, 180 the mirror side.
    """
    w_i, w_o, n = np.broadcast_arrays(*(np.atleast_2d(np.asarray(v, dtype=np.float64))
                                        for v in (w_i, w_o, n)))
    frame = local_frame(w_i, n)
    # atan2 of (tangential, normal) components is accurate near 0 and 180 deg, unlike arccos,
    # and independent of the vectors' lengths.
    li = to_local(w_i, frame)
    lo = to_local(w_o, frame)
    theta_i = np.degrees(np.arctan2(np.hypot(li[:, 0], li[:, 1]), li[:, 2]))
    theta_o = np.degrees(np.arctan2(np.hypot(lo[:, 0], lo[:, 1]), lo[:, 2]))
    phi_o = np.mod(np.degrees(np.arctan2(lo[:, 1], lo[:, 0])), 360.0)
    phi_o[phi_o >= 360.0] = 0.0
    return theta_i, theta_o, phi_o
