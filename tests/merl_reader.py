# SPDX-License-Identifier: GPL-3.0-or-later
"""A MERL .binary reader and lookup that follow the MERL database's BRDFRead.cpp
(Matusik et al. 2003): ``read_brdf``, ``std_coords_to_half_diff_coords`` (with
``rotate_vector``'s Rodrigues formula), ``theta_half_index``, ``theta_diff_index``,
``phi_diff_index`` and ``lookup_brdf_val``. Vectorised over direction pairs."""

from __future__ import annotations

import numpy as np

RES_TH, RES_TD, RES_PD = 90, 90, 360
RED_SCALE, GREEN_SCALE, BLUE_SCALE = 1.0 / 1500.0, 1.15 / 1500.0, 1.66 / 1500.0


def read_brdf(path) -> np.ndarray:
    raw = open(path, "rb").read()
    dims = np.frombuffer(raw[:12], dtype="<i4")
    n = int(np.prod(dims))
    if n != RES_TH * RES_TD * RES_PD // 2:
        raise ValueError(f"Dimensions don't match: {dims}")
    brdf = np.frombuffer(raw[12:], dtype="<f8")
    if brdf.size != 3 * n:
        raise ValueError(f"expected {3 * n} doubles, got {brdf.size}")
    return brdf


def _rotate_vector(v, axis, angle):
    axis = np.broadcast_to(np.asarray(axis, dtype=np.float64), v.shape)
    c, s = np.cos(angle)[..., None], np.sin(angle)[..., None]
    out = v * c
    temp = np.sum(axis * v, axis=-1, keepdims=True) * (1.0 - c)
    out = out + axis * temp
    return out + np.cross(axis, v) * s


def std_coords_to_half_diff_coords(theta_in, fi_in, theta_out, fi_out):
    def vec(t, f):
        return np.stack([np.sin(t) * np.cos(f), np.sin(t) * np.sin(f), np.cos(t)], axis=-1)

    v_in, v_out = vec(theta_in, fi_in), vec(theta_out, fi_out)
    half = v_in + v_out
    half = half / np.linalg.norm(half, axis=-1, keepdims=True)
    theta_half = np.arccos(np.clip(half[..., 2], -1, 1))
    fi_half = np.arctan2(half[..., 1], half[..., 0])
    temp = _rotate_vector(v_in, (0.0, 0.0, 1.0), -fi_half)
    diff = _rotate_vector(temp, (0.0, 1.0, 0.0), -theta_half)
    theta_diff = np.arccos(np.clip(diff[..., 2], -1, 1))
    fi_diff = np.arctan2(diff[..., 1], diff[..., 0])
    return theta_half, fi_half, theta_diff, fi_diff


def theta_half_index(theta_half):
    deg = (theta_half / (np.pi / 2.0)) * RES_TH
    idx = np.sqrt(np.maximum(deg * RES_TH, 0.0)).astype(np.int64)
    return np.where(theta_half <= 0.0, 0, np.clip(idx, 0, RES_TH - 1))


def theta_diff_index(theta_diff):
    return np.clip((theta_diff / (np.pi * 0.5) * RES_TD).astype(np.int64), 0, RES_TD - 1)


def phi_diff_index(phi_diff):
    phi_diff = np.where(phi_diff < 0.0, phi_diff + np.pi, phi_diff)
    return np.clip((phi_diff / np.pi * RES_PD / 2).astype(np.int64), 0, RES_PD // 2 - 1)


def lookup_index(theta_in, fi_in, theta_out, fi_out):
    th, _, td, pd = std_coords_to_half_diff_coords(theta_in, fi_in, theta_out, fi_out)
    return (phi_diff_index(pd) + theta_diff_index(td) * RES_PD // 2
            + theta_half_index(th) * RES_PD // 2 * RES_TD)


def lookup_brdf_val(brdf, theta_in, fi_in, theta_out, fi_out):
    """(..., 3) RGB BRDF in 1/sr at the given angles (radians)."""
    ind = lookup_index(theta_in, fi_in, theta_out, fi_out)
    n = RES_TH * RES_TD * RES_PD // 2
    return np.stack([brdf[ind] * RED_SCALE, brdf[ind + n] * GREEN_SCALE,
                     brdf[ind + 2 * n] * BLUE_SCALE], axis=-1)
