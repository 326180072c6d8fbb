# SPDX-License-Identifier: GPL-3.0-or-later
"""BRDF lobes of a measured table as hemisphere meshes (the geometry of the lobe viewer).

For one theta_i range of a material's table (``brdf.npz``, docs/RESULTS.md), a lobe is a
hemisphere mesh in the local BRDF frame of docs/DESIGN.md (``z = n``, ``w_i`` in the x-z plane at
``phi_i = 0``, backscatter at ``phi_o = 0``, mirror direction at ``phi_o = 180``): one vertex per
outgoing cell, at the centre direction of its (theta_o, phi_o) bin, plus one vertex at the zenith
closing the top ring, and quads between neighbouring cells (wrapping in phi_o), triangles around
the zenith. A vertex sits at the radius ``r = scale * f`` (linear) or
``r = log_scale * max(0, log10(f / floor))`` (log) of its cell's BRDF ``f`` (1/sr) at a band or
for the luminance, so the lobe's shape is the BRDF's, as Tekari draws it.

Empty cells (no sample) take the value of the fit when one is given (``empty="fit"``: drawn
grey by the viewer) or 0 and lose their faces (``empty="gap"``). The zenith vertex takes the
count-weighted mean of the measured top ring (the fit at the zenith, or 0, when none is).

The bands are put on the uniform grid of the table's first and last band with as many bands
(linear interpolation; a grid uniform to 0.1 % of its step, as the pipeline writes, is kept), so that a band's index
follows from its wavelength: ``k = round((nm - first_nm) / step_nm)``, as the shading atlas does.

Everything is arrays; nothing here knows Blender (operators/lobes.py turns it into meshes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

__all__ = ["VIRIDIS_SRGB", "EMPTY_GREY", "Lobe", "LobeSet", "hemisphere_grid", "build_lobes",
           "viridis_linear",
           "radii", "colormap", "luminance", "arrow_mesh", "incident_direction",
           "mirror_direction", "band_index"]

#: matplotlib's viridis (CC0) at 9 evenly spaced stops, sRGB-encoded 0-255.
VIRIDIS_SRGB = ((68, 1, 84), (72, 40, 120), (62, 73, 137), (49, 104, 142), (38, 130, 142),
                (31, 158, 137), (53, 183, 121), (110, 206, 88), (253, 231, 37))
#: Scene-linear colour of empty cells (``empty="fit"``).
EMPTY_GREY = (0.18, 0.18, 0.18)
_REC709_Y = np.array([0.2126, 0.7152, 0.0722])


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def viridis_linear() -> np.ndarray:
    """(9, 3) the colormap's stops as scene-linear Rec.709 (what a Color Ramp holds)."""
    return _srgb_to_linear(np.asarray(VIRIDIS_SRGB, dtype=np.float64) / 255.0)


def colormap(x) -> np.ndarray:
    """Scene-linear RGB (N, 3) of values 0-1 (clipped): viridis, linear between its stops in
    linear RGB (a Blender Color Ramp, RGB mode, Linear interpolation, on these stops)."""
    stops = viridis_linear()
    pos = np.linspace(0.0, 1.0, stops.shape[0])
    x = np.clip(np.asarray(x, dtype=np.float64).ravel(), 0.0, 1.0)
    return np.stack([np.interp(x, pos, stops[:, c]) for c in range(3)], axis=-1)


def hemisphere_grid(theta_o_edges_deg, phi_o_edges_deg):
    """The hemisphere mesh of a (theta_o, phi_o) grid.

    Returns
    -------
    directions : ndarray (T*P + 1, 3)
        Unit directions: cell ``(t, p)`` is vertex ``t * P + p`` (its bin centres), the zenith
        is the last vertex.
    face_sizes : ndarray (F,) int
        4 for the quads between rings, 3 for the triangles around the zenith.
    face_vertices : ndarray (sum of face_sizes,) int
        Counter-clockwise seen from outside (normals point away from the centre).
    """
    to = np.asarray(theta_o_edges_deg, dtype=np.float64)
    po = np.asarray(phi_o_edges_deg, dtype=np.float64)
    T, P = to.size - 1, po.size - 1
    tc, pc = np.radians(0.5 * (to[:-1] + to[1:])), np.radians(0.5 * (po[:-1] + po[1:]))
    t, p = np.meshgrid(tc, pc, indexing="ij")
    cells = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    directions = np.vstack([cells, [[0.0, 0.0, 1.0]]])
    idx = np.arange(T * P).reshape(T, P)
    nxt = np.roll(idx, -1, axis=1)  # phi_o wraps around
    # seen from outside, increasing phi is counter-clockwise and increasing theta goes down
    quads = np.stack([idx[:-1], idx[1:], nxt[1:], nxt[:-1]], -1).reshape(-1, 4)
    pole = np.full(P, T * P)
    tris = np.stack([pole, idx[0], nxt[0]], -1)
    face_sizes = np.concatenate([np.full(len(quads), 4), np.full(len(tris), 3)])
    face_vertices = np.concatenate([quads.ravel(), tris.ravel()])
    return directions, face_sizes.astype(np.int64), face_vertices.astype(np.int64)


def _uniform_bands(wl: np.ndarray) -> tuple[float, float, np.ndarray]:
    if wl.size == 1:
        return float(wl[0]), 1.0, wl.copy()
    step = (wl[-1] - wl[0]) / (wl.size - 1)
    return float(wl[0]), float(step), wl[0] + step * np.arange(wl.size)


def band_index(wavelength_nm: float, first_nm: float, step_nm: float, bands: int) -> int:
    """The band of a lobe set nearest to a wavelength (clamped to the grid)."""
    return int(min(max(math.floor((wavelength_nm - first_nm) / step_nm + 0.5), 0), bands - 1))


def luminance(values, wavelengths_nm) -> np.ndarray:
    """Rec.709 luminance Y (same units) of spectra (..., B): Y of their true colour
    (:func:`core.preview.true_colour_weights`)."""
    from .preview import spectra_to_rgb, true_colour_weights

    v = np.asarray(values, dtype=np.float64)
    rgb = spectra_to_rgb(v.reshape(-1, v.shape[-1]), true_colour_weights(wavelengths_nm))
    return (rgb @ _REC709_Y).reshape(v.shape[:-1])


def incident_direction(theta_i_deg: float) -> np.ndarray:
    """``w_i`` in the local frame: (sin, 0, cos) of theta_i (phi_i = 0)."""
    t = math.radians(theta_i_deg)
    return np.array([math.sin(t), 0.0, math.cos(t)])


def mirror_direction(theta_i_deg: float) -> np.ndarray:
    """The mirror direction of ``w_i``: theta_o = theta_i, phi_o = 180."""
    t = math.radians(theta_i_deg)
    return np.array([-math.sin(t), 0.0, math.cos(t)])


@dataclass(frozen=True)
class Lobe:
    """One theta_i range's lobe.

    Attributes
    ----------
    range_index : int
    theta_i_range_deg : (float, float)
    theta_i_deg : float
        Incidence of the range drawn (its samples' mean when the table has mean angles, else
        the range's centre): the incident and mirror arrows, and the fit's fill.
    values : ndarray (V, B) float64
        BRDF per vertex (1/sr) on the uniform band grid, measured or filled.
    luminance : ndarray (V,) float64
    measured : ndarray (V,) bool
    face_sizes, face_vertices : ndarray int
        The faces (:func:`hemisphere_grid`; ``empty="gap"`` drops those touching an empty vertex).
    """

    range_index: int
    theta_i_range_deg: tuple[float, float]
    theta_i_deg: float
    values: np.ndarray
    luminance: np.ndarray
    measured: np.ndarray
    face_sizes: np.ndarray
    face_vertices: np.ndarray


@dataclass(frozen=True)
class LobeSet:
    """The lobes of a material with what they share.

    Attributes
    ----------
    directions : ndarray (V, 3)
        Unit vertex directions (:func:`hemisphere_grid`).
    first_nm, step_nm : float
        The uniform band grid: band ``k`` is at ``first_nm + k * step_nm``.
    lobes : tuple of Lobe
        One per theta_i range holding samples.
    scale_m_per_sr : float
        Linear radius per unit BRDF: the largest value of any lobe (any band, the luminance)
        is ``size_m`` long.
    log_floor_sr : float
        Log radius: the value drawn at radius 0, ``decades`` below that largest value.
    log_scale_m : float
        Log radius per decade (``size_m / decades``).
    """

    directions: np.ndarray
    first_nm: float
    step_nm: float
    lobes: tuple
    scale_m_per_sr: float
    log_floor_sr: float
    log_scale_m: float

    @property
    def bands(self) -> int:
        return self.lobes[0].values.shape[1] if self.lobes else 0

    @property
    def wavelengths_nm(self) -> np.ndarray:
        return self.first_nm + self.step_nm * np.arange(self.bands)


def radii(values, lobe_set: LobeSet, log: bool = False) -> np.ndarray:
    """Vertex radii (m) of BRDF values (1/sr): linear ``scale * f`` or log
    ``log_scale * max(0, log10(f / floor))``."""
    f = np.asarray(values, dtype=np.float64)
    if not log:
        return lobe_set.scale_m_per_sr * np.maximum(f, 0.0)
    with np.errstate(divide="ignore"):
        decades = np.log10(np.maximum(f, 0.0) / lobe_set.log_floor_sr)
    return lobe_set.log_scale_m * np.maximum(decades, 0.0)


def build_lobes(table: Mapping[str, Any], fit_model=None, *, fit_wavelengths_nm=None,
                size_m: float = 1.0, empty: str = "fit", decades: float = 3.0) -> LobeSet:
    """The lobes of every theta_i range of a BRDF table that has samples.

    Parameters
    ----------
    table : mapping
        :func:`core.results.read_material_brdf`.
    fit_model : core.brdf_models.BrdfModel, optional
        Fills the empty cells (``empty="fit"``); without it they are 0.
    fit_wavelengths_nm : array_like, optional
        The bands of the fit's spectra (default: the table's).
    size_m : float
        Radius of the largest value drawn.
    empty : {"fit", "gap"}
        Empty cells: the fit's value (or 0) with their faces, or 0 without their faces.
    decades : float
        Range of the log radius.
    """
    if empty not in ("fit", "gap"):
        raise ValueError(f"empty must be 'fit' or 'gap', not {empty!r}")
    wl = np.asarray(table["wavelengths_nm"], dtype=np.float64)
    count = np.asarray(table["count"])
    mean = np.asarray(table["mean"], dtype=np.float64)
    ti_edges = np.asarray(table["theta_i_edges_deg"], dtype=np.float64)
    to_edges = np.asarray(table["theta_o_edges_deg"], dtype=np.float64)
    po_edges = np.asarray(table["phi_o_edges_deg"], dtype=np.float64)
    first, step, grid = _uniform_bands(wl)
    # a grid uniform to 0.1 % of its step (wavelengths are stored rounded) is taken as it is
    if wl.size > 1 and not np.all(np.abs(np.diff(wl) - step) <= 1e-3 * step):
        mean = np.apply_along_axis(lambda s: np.interp(grid, wl, s), -1, mean)
    directions, face_sizes, face_vertices = hemisphere_grid(to_edges, po_edges)
    T, P = to_edges.size - 1, po_edges.size - 1
    ti_mean = table.get("theta_i_mean_deg")
    lobes = []
    for i in range(ti_edges.size - 1):
        c = count[i].reshape(-1)
        if c.sum() == 0:
            continue
        ok = c > 0
        theta_i = 0.5 * (ti_edges[i] + ti_edges[i + 1])
        if ti_mean is not None:
            m = np.asarray(ti_mean[i], dtype=np.float64).reshape(-1)
            good = ok & np.isfinite(m)
            if good.any():
                theta_i = float(np.average(m[good], weights=c[good]))
        cells = mean[i].reshape(T * P, -1)
        values = np.zeros((T * P + 1, grid.size))
        values[:-1][ok] = cells[ok]
        ring = ok[:P]
        measured = np.concatenate([ok, [bool(ring.any())]])
        if ring.any():
            values[-1] = np.average(cells[:P][ring], axis=0, weights=c[:P][ring])
        if fit_model is not None and empty == "fit":
            w_i = np.broadcast_to(incident_direction(theta_i), directions.shape)
            n = np.broadcast_to([0.0, 0.0, 1.0], directions.shape)
            f = np.asarray(fit_model.evaluate(w_i, directions, n), dtype=np.float64)
            fit_wl = wl if fit_wavelengths_nm is None else np.asarray(fit_wavelengths_nm, np.float64)
            if f.shape[1] != grid.size or not np.array_equal(fit_wl, grid):
                f = np.stack([np.interp(grid, fit_wl, row) for row in f])
            values[~measured] = f[~measured]
        fs, fv = face_sizes, face_vertices
        if empty == "gap":
            starts = np.concatenate([[0], np.cumsum(fs)[:-1]])
            keep = np.minimum.reduceat(measured[fv].astype(np.int8), starts) > 0
            fs = face_sizes[keep]
            fv = fv[np.repeat(keep, face_sizes)]
        lobes.append(Lobe(i, (float(ti_edges[i]), float(ti_edges[i + 1])), float(theta_i),
                          values, luminance(values, grid), measured, fs, fv))
    top = max([float(np.max(lo.values)) for lo in lobes] + [float(np.max(lo.luminance)) for lo in lobes]
              + [0.0])
    top = top if top > 0 else 1.0
    return LobeSet(directions, first, step, tuple(lobes), size_m / top, top / 10.0 ** decades,
                   size_m / decades)


def arrow_mesh(direction, length_m: float, radius_m: float, segments: int = 12):
    """An arrow from the origin along ``direction``: a shaft (prism) and a cone head.

    Returns
    -------
    vertices : ndarray (V, 3)
    face_sizes, face_vertices : ndarray int
    """
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(d, helper)
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    a = 2.0 * np.pi * np.arange(segments) / segments
    ring = np.cos(a)[:, None] * u + np.sin(a)[:, None] * v
    head = 0.2 * length_m
    shaft = length_m - head
    verts = np.vstack([radius_m * ring, radius_m * ring + shaft * d, 2.5 * radius_m * ring + shaft * d,
                       [length_m * d], [np.zeros(3)]])
    k = np.arange(segments)
    n = (k + 1) % segments
    s = segments
    sides = np.stack([k, n, s + n, s + k], -1)
    collar = np.stack([s + k, s + n, 2 * s + n, 2 * s + k], -1)
    tip = np.stack([2 * s + k, 2 * s + n, np.full(s, 3 * s)], -1)
    base = np.stack([np.full(s, 3 * s + 1), n, k], -1)
    face_sizes = np.concatenate([np.full(2 * s, 4), np.full(2 * s, 3)])
    face_vertices = np.concatenate([sides.ravel(), collar.ravel(), tip.ravel(), base.ravel()])
    return verts, face_sizes.astype(np.int64), face_vertices.astype(np.int64)
