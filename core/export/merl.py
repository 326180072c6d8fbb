# SPDX-License-Identifier: GPL-3.0-or-later
"""MERL binary BRDF tables (Matusik, Pfister, Brand and McMillan 2003, "A Data-Driven
Reflectance Model"; the layout of the MERL database's ``BRDFRead.cpp``).

``<slug>.binary``: three int32 dimensions ``90 90 180`` (theta_half, theta_diff, phi_diff),
then ``3 x 90 x 90 x 180`` float64, the red, green and blue blocks in that order, entry
``phi_d + 180 (theta_d + 90 theta_h)`` of a block; little-endian. A reader multiplies the red,
green and blue values by ``1/1500``, ``1.15/1500`` and ``1.66/1500`` to get the BRDF in 1/sr,
so the file stores the BRDF divided by those scales. BRDFRead.cpp's lookup, for a direction
pair in half/difference angles: ``theta_h`` index ``int(sqrt(theta_h / (pi/2)) * 90)``,
``theta_d`` index ``int(theta_d / (pi/2) * 90)``, ``phi_d`` index ``int(phi_d / pi * 180)``
after ``phi_d += pi`` for a negative ``phi_d`` (reciprocity), each clamped to the table.

Values are scene-linear Rec.709 RGB of the BRDF spectra through the project's colour
conversion (:mod:`core.preview`: CIE 1931 2 deg, D65, white-balanced), negative channels
(spectra outside the Rec.709 gamut) clipped to 0; with ``band_nm`` all three channels carry the
BRDF at that band (a grey table: every reader sees the same BRDF in R, G and B).

Filling: every entry is evaluated at the centre of its bin in index space (``theta_h =
((k + 0.5)/90)**2 pi/2``, ``theta_d = (j + 0.5)/90 pi/2``, ``phi_d = (l + 0.5)/180 pi``,
``phi_h = 0``: an isotropic table). Its two direction pairs, (in, out) and (out, in) (the same
entry by reciprocity), are put in the project's local frame (``phi_i = 0``) and looked up in
the measured grid (theta_i range, theta_o bin, phi_o bin). If either pair falls in a measured
cell (samples and a finite mean), the entry is that cell's mean (the pair whose cell has more
samples; ties: (in, out)). Otherwise it is the material's fit (``diffuse_ggx``, fit.json's or
fitted now) at the entry's direction. Entries with either direction at or below the horizon
are 0.

``<slug>.binary.mask.npy`` (numpy int32, shape (90, 90, 180), same indexing): where each entry
came from: ``>= 0`` measured, the flat index ``(i * T + t) * P + p`` of its cell in brdf.npz's
(I, T, P) grid; ``-1`` filled from the fit; ``-2`` below the horizon (0).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_output
from . import common

__all__ = ["RES_THETA_H", "RES_THETA_D", "RES_PHI_D", "SCALES", "FROM_FIT", "BELOW_HORIZON",
           "entry_directions", "merl_table", "write_merl", "export"]

RES_THETA_H, RES_THETA_D, RES_PHI_D = 90, 90, 180
#: Red, green, blue scale factors of BRDFRead.cpp: BRDF = stored value * scale.
SCALES = (1.0 / 1500.0, 1.15 / 1500.0, 1.66 / 1500.0)
FROM_FIT, BELOW_HORIZON = -1, -2


@lru_cache(maxsize=1)
def entry_directions() -> tuple[np.ndarray, np.ndarray]:
    """(w_in, w_out), each (90, 90, 180, 3): the direction pair at the centre of every MERL
    entry, ``phi_h = 0`` (BRDFRead.cpp's half/difference rotation, inverted)."""
    th = ((np.arange(RES_THETA_H) + 0.5) / RES_THETA_H) ** 2 * (np.pi / 2)
    td = (np.arange(RES_THETA_D) + 0.5) / RES_THETA_D * (np.pi / 2)
    pd = (np.arange(RES_PHI_D) + 0.5) / RES_PHI_D * np.pi
    th, td, pd = np.meshgrid(th, td, pd, indexing="ij")
    dx, dy, dz = np.sin(td) * np.cos(pd), np.sin(td) * np.sin(pd), np.cos(td)
    c, s = np.cos(th), np.sin(th)

    def rotate(x, y, z):  # about the binormal (y) by theta_h; phi_h = 0 needs no second turn
        return np.stack([x * c + z * s, y, z * c - x * s], axis=-1)

    w_in, w_out = rotate(dx, dy, dz), rotate(-dx, -dy, dz)
    w_in.setflags(write=False)
    w_out.setflags(write=False)
    return w_in, w_out


def _cell_of(table, w_i: np.ndarray, w_o: np.ndarray) -> np.ndarray:
    """Flat cell index (..,) of each pair in the table's grid, -1 outside it or below the horizon."""
    ti = np.asarray(table["theta_i_edges_deg"], dtype=np.float64)
    to = np.asarray(table["theta_o_edges_deg"], dtype=np.float64)
    po = np.asarray(table["phi_o_edges_deg"], dtype=np.float64)
    theta_i = np.degrees(np.arccos(np.clip(w_i[..., 2], -1.0, 1.0)))
    theta_o = np.degrees(np.arccos(np.clip(w_o[..., 2], -1.0, 1.0)))
    phi_o = np.degrees(np.arctan2(w_o[..., 1], w_o[..., 0]) - np.arctan2(w_i[..., 1], w_i[..., 0]))
    phi_o = np.mod(phi_o, 360.0)
    i = np.searchsorted(ti, theta_i, side="right") - 1
    t = np.searchsorted(to, theta_o, side="right") - 1
    p = np.searchsorted(po, phi_o, side="right") - 1
    n_i, n_t, n_p = ti.size - 1, to.size - 1, po.size - 1
    inside = ((i >= 0) & (i < n_i) & (t >= 0) & (t < n_t) & (p >= 0) & (p < n_p)
              & (w_i[..., 2] > 0) & (w_o[..., 2] > 0))
    return np.where(inside, (i * n_t + t) * n_p + p, -1)


def merl_table(m: common.ExportMaterial, band_nm: float | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """(brdf, source): the BRDF (3, 90, 90, 180) float64 in 1/sr (R, G, B; not yet divided by
    the scales) and the source mask (90, 90, 180) int32 (module docstring)."""
    table = m.table
    wl = np.asarray(table["wavelengths_nm"], dtype=np.float64)
    mean = np.asarray(table["mean"], dtype=np.float64)
    count = np.asarray(table["count"]).reshape(-1)
    ok = common.measured_mask(table).reshape(-1)
    if band_nm is None:
        weights = common.colour_weights(wl, m.source)
        cell_rgb = common.spectra_rgb(mean.reshape(-1, wl.size), weights)  # (cells, 3)
        albedo_rgb = common.spectra_rgb(m.fit.model.albedo, weights)
        white = weights.matrix.sum(axis=0)  # the colour of a flat spectrum 1: (1, 1, 1)
    else:
        b = common.band_index(wl, band_nm, m.source)
        cell_rgb = np.repeat(mean.reshape(-1, wl.size)[:, b:b + 1], 3, axis=1)
        albedo_rgb = np.full(3, m.fit.model.albedo[b])
        white = np.ones(3)
    w_in, w_out = entry_directions()
    cells = np.stack([_cell_of(table, w_in, w_out), _cell_of(table, w_out, w_in)])
    measured = np.where(cells >= 0, ok[np.maximum(cells, 0)], False)
    counts = np.where(measured, count[np.maximum(cells, 0)], -1)
    pick = (counts[1] > counts[0]).astype(np.intp)  # the pair whose cell has more samples
    chosen = np.take_along_axis(cells, pick[None], 0)[0]
    is_measured = np.take_along_axis(measured, pick[None], 0)[0]
    above = (w_in[..., 2] > 0) & (w_out[..., 2] > 0)
    source = np.where(is_measured, chosen, np.where(above, FROM_FIT, BELOW_HORIZON)).astype(np.int32)

    brdf = np.zeros((3,) + source.shape)
    sel = source >= 0
    brdf[:, sel] = cell_rgb[source[sel]].T
    fill = source == FROM_FIT
    if np.any(fill):
        c0, c1 = common.model_basis(m.fit.model, w_in[fill], w_out[fill])
        brdf[:, fill] = (c0[:, None] * white[None, :] + c1[:, None] * albedo_rgb[None, :]).T
    np.maximum(brdf, 0.0, out=brdf)
    return brdf, source


def write_merl(path, brdf: np.ndarray) -> None:
    """Write a (3, 90, 90, 180) BRDF (1/sr, R G B) as a MERL .binary file, atomically."""
    brdf = np.asarray(brdf, dtype=np.float64)
    if brdf.shape != (3, RES_THETA_H, RES_THETA_D, RES_PHI_D):
        raise ValueError(f"a MERL table is (3, 90, 90, 180), got {brdf.shape}")
    stored = brdf / np.asarray(SCALES)[:, None, None, None]
    with atomic_output(path) as (tmp,):
        with open(tmp, "wb") as f:
            f.write(np.array([RES_THETA_H, RES_THETA_D, RES_PHI_D], dtype="<i4").tobytes())
            f.write(np.ascontiguousarray(stored, dtype="<f8").tobytes())


def export(materials, out_dir: Path, *, band_nm=None, progress) -> list[Path]:
    """Write ``<slug>.binary`` and ``<slug>.binary.mask.npy`` per material."""
    written = []
    for m in common.each_material(materials, progress):
        brdf, source = merl_table(m, band_nm)
        suffix = "" if band_nm is None else \
            f"_band_{m.table['wavelengths_nm'][common.band_index(m.table['wavelengths_nm'], band_nm, m.source)]:g}nm"
        path = out_dir / f"{m.slug}{suffix}.binary"
        mask = out_dir / f"{m.slug}{suffix}.binary.mask.npy"
        with atomic_output(mask) as (tmp,):
            with open(tmp, "wb") as f:
                np.save(f, source, allow_pickle=False)
        write_merl(path, brdf)
        written += [path, mask]
    return written
