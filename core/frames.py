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


def _columns(v, name: str):
    """The three float64 columns of a (3,) or (N, 3) array (a (3,) vector gives scalars)."""
    a = np.asarray(v, dtype=np.float64)
    if a.shape[-1:] != (3,) or a.ndim > 2:
        raise ValueError(f"{name} must be (3,) or (N, 3), got shape {a.shape}")
    if a.ndim == 2 and a.shape[0] > 1 and a.strides[0] == 0:  # one vector broadcast to rows
        a = a[0]
    if a.ndim == 1:
        return a[0], a[1], a[2]
    t = a.T.copy()  # contiguous columns
    return t[0], t[1], t[2]


def _dot3(a0, a1, a2, b0, b1, b2):
    # The order of np.einsum("ij,ij->i") on rows of 3 in numpy 1.26, whose einsum loops are
    # built for the baseline SIMD (x86-64: SSE2/3, two float64 lanes, no FMA): lanes
    # [p0 + p2, p1], summed, added to a zeroed output. tests/test_reducers_reference.py checks
    # it against np.einsum on the machine that runs the tests.
    return 0.0 + ((a0 * b0 + a2 * b2) + a1 * b1)


def _unit3(a0, a1, a2):
    # a / np.linalg.norm(a, axis=1, keepdims=True), same operations in the same order
    norm = np.sqrt((a0 * a0 + a1 * a1) + a2 * a2)
    return a0 / norm, a1 / norm, a2 / norm


def unit_columns(c0, c1, c2):
    """The columns of ``v / np.linalg.norm(v, axis=1, keepdims=True)`` (bit-identical)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return _unit3(c0, c1, c2)


def local_angles_columns(wi, wo, n, *, unit_n=None):
    """:func:`local_angles` on column triples: ``wi``, ``wo``, ``n`` are 3-tuples of (N,)
    float64 arrays or scalars (one vector for every sample).

    ``unit_n``, if given, is ``unit_columns(*n)`` computed by the caller (e.g. once for
    several suns); ``n`` is then not used.

    Bit-identical to :func:`local_angles` (the same floating-point operations in the same
    order, tested), but without the (N, 3) temporaries. Returns ``(theta_i_deg, theta_o_deg,
    phi_o_deg)``, (N,) float64.
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        wi0, wi1, wi2 = _unit3(*wi)
        z0, z1, z2 = _unit3(*n) if unit_n is None else unit_n
        d = _dot3(wi0, wi1, wi2, z0, z1, z2)
        x0, x1, x2 = wi0 - d * z0, wi1 - d * z1, wi2 - d * z2
        shape = np.broadcast_shapes(*(np.shape(c) for c in (*wi, *wo, z0, z1, z2)), (1,))
        x0, x1, x2 = (np.broadcast_to(c, shape) for c in (x0, x1, x2))
        z0, z1, z2 = (np.broadcast_to(c, shape) for c in (z0, z1, z2))
        norm = np.sqrt((x0 * x0 + x1 * x1) + x2 * x2)
        degenerate = norm < _DEGENERATE
        if np.any(degenerate):
            zd = np.column_stack([z0[degenerate], z1[degenerate], z2[degenerate]])
            fallback = np.array([0.0, 1.0, 0.0]) - zd[:, 1:2] * zd
            along_north = np.linalg.norm(fallback, axis=1) < _DEGENERATE
            fallback[along_north] = (np.array([1.0, 0.0, 0.0])
                                     - zd[along_north, 0:1] * zd[along_north])
            x0, x1, x2 = x0.copy(), x1.copy(), x2.copy()
            x0[degenerate], x1[degenerate], x2[degenerate] = fallback.T
            norm = np.sqrt((x0 * x0 + x1 * x1) + x2 * x2)
        x0, x1, x2 = x0 / norm, x1 / norm, x2 / norm
        # y = np.cross(z, x)
        y0 = z1 * x2 - z2 * x1
        y1 = z2 * x0 - z0 * x2
        y2 = z0 * x1 - z1 * x0
        r0, r1, r2 = wi  # the coordinates of w_i as given (not normalised), like to_local
        li0 = _dot3(r0, r1, r2, x0, x1, x2)
        li1 = _dot3(r0, r1, r2, y0, y1, y2)
        li2 = _dot3(r0, r1, r2, z0, z1, z2)
        o0, o1, o2 = wo
        lo0 = _dot3(o0, o1, o2, x0, x1, x2)
        lo1 = _dot3(o0, o1, o2, y0, y1, y2)
        lo2 = _dot3(o0, o1, o2, z0, z1, z2)
        theta_i = np.degrees(np.arctan2(np.hypot(li0, li1), li2))
        theta_o = np.degrees(np.arctan2(np.hypot(lo0, lo1), lo2))
        phi_o = np.degrees(np.arctan2(lo1, lo0))
    # np.mod(phi_o, 360) on [-180, 180] and NaN, bit for bit: + 360 below 0, -0.0 -> 0.0
    np.add(phi_o, 360.0, out=phi_o, where=phi_o < 0.0)
    phi_o += 0.0
    phi_o[phi_o >= 360.0] = 0.0
    return theta_i, theta_o, phi_o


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

    Notes
    -----
    Computed on columns (:func:`local_angles_columns`): the frame of :func:`local_frame` and
    the coordinates of :func:`to_local`, the same operations without (N, 3) temporaries, and
    a sun shared by every sample (a (3,) ``w_i`` or one broadcast to rows) normalised once.
    atan2 of (tangential, normal) components is accurate near 0 and 180 deg, unlike arccos,
    and independent of the vectors' lengths.
    """
    arrays = [np.asarray(v, dtype=np.float64) for v in (w_i, w_o, n)]
    for a, name in zip(arrays, ("w_i", "w_o", "n")):
        if a.shape[-1:] != (3,) or a.ndim > 2:
            raise ValueError(f"{name} must be (3,) or (N, 3), got shape {a.shape}")
    np.broadcast_shapes(*(np.atleast_2d(a).shape for a in arrays))  # ValueError if not
    return local_angles_columns(_columns(arrays[0], "w_i"), _columns(arrays[1], "w_o"),
                                _columns(arrays[2], "n"))
