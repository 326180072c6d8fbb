# SPDX-License-Identifier: GPL-3.0-or-later
"""The shading atlas: a material's binned BRDF table as one RGBA image for shader nodes.

Blender's shader nodes can read an image but not a four-dimensional spectral table, so the
Measured, Band and False-colour modes of the material node groups (docs/SHADING.md) look the
table up in an *atlas*: every cell ``(theta_i range i, theta_o bin t, phi_o bin p)`` of
``materials/<slug>/brdf.npz`` (docs/RESULTS.md) becomes one pixel, once per *block* (what the
pixel holds). This module builds the atlas from the table, writes and reads it as an OpenEXR
file (``materials/<slug>/shading_atlas.exr``) and evaluates the same lookup in numpy, the
reference the node math is tested against.

Layout (pixel rows counted from the top, as OpenEXR stores them and viewers show them)
--------------------------------------------------------------------------------------
* A **block** is ``I * T`` pixels wide and ``P`` pixels high: theta_i tile ``i`` occupies columns
  ``i*T .. i*T + T-1``; inside it column ``t`` is the theta_o bin and row ``p`` the phi_o bin
  (row 0 = phi_o bin 0, the backscatter side).
* Blocks: ``0`` the true colour of the mean BRDF spectrum, ``1`` the false-colour composite,
  ``2 + b`` band ``b`` of the atlas's uniform band grid (grey: R = G = B).
* Blocks are stacked top to bottom, ``blocks_per_column`` of them (as many as fit in
  :data:`MAX_SIDE_PX` rows), then continue in the next column of blocks to the right. Block
  ``k`` has its upper-left pixel at column ``(k // R) * I * T``, row ``(k % R) * P``.
* Channels: RGB in 1/sr (the BRDF, not a reflectance: a Lambertian albedo ``a`` reads
  ``a / pi``); A = 1 for a cell with at least ``min_count`` samples and a finite mean, else 0,
  and such an empty cell carries the flag colour :data:`FLAG_RGB` (magenta) in RGB. Every
  channel is 32-bit FLOAT (half floats lose the dark bands, docs/RESULTS.md), ZIP compressed.
  Pixels of the last column of blocks beyond the last block are 0.

Colour
------
True colour is :func:`core.preview.true_colour_weights` applied to the BRDF spectrum (CIE 1931
2 degree observer, D65, linear Rec.709, white-balanced: a spectrally flat BRDF ``f`` gives
``(f, f, f)``); the map is linear, so the RGB of a cell is the RGB of its mean spectrum, and the
wavelengths of 380-440 nm that a 440-900 nm sensor does not see are *held* at the 440 nm band
(core.preview's rule). False colour is :func:`core.preview.false_colour_weights`: NIR (860 nm),
red (650 nm), green (550 nm) as R, G, B.

Bands
-----
Shader nodes find a band block from a wavelength by arithmetic, ``b = round((wl - start) /
step)``, so the band blocks sit on a *uniform* grid. When the table's band centres are uniform
(every step within 1 % of the mean step) the blocks are the table's bands themselves; otherwise
the spectra are linearly interpolated onto ``B`` uniformly spaced wavelengths from the first to
the last band (``resampled = True``).

The layout, the band grid and the material name are stored in the EXR header attribute
``spectralBrdfAtlas`` (JSON), which :func:`read_atlas_exr` uses.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .errors import InputError
from .io.atomic import replace_atomically
from .preview import false_colour_weights, spectra_to_rgb, true_colour_weights

__all__ = ["ATLAS_NAME", "ATLAS_VERSION", "FLAG_RGB", "TRUE_COLOUR_BLOCK", "FALSE_COLOUR_BLOCK",
           "FIRST_BAND_BLOCK", "MAX_SIDE_PX", "AtlasLayout", "Atlas", "build_atlas",
           "write_atlas_exr", "read_atlas_exr", "atlas_path", "lookup", "shade_measured"]

#: File name of the atlas inside ``materials/<slug>/`` of a results folder.
ATLAS_NAME = "shading_atlas.exr"
ATLAS_VERSION = 1
#: RGB of a cell without data: magenta, far from the colour of any natural material.
FLAG_RGB = (1.0, 0.0, 1.0)
TRUE_COLOUR_BLOCK = 0
FALSE_COLOUR_BLOCK = 1
FIRST_BAND_BLOCK = 2
#: Largest image side: GPU texture limit of most drivers (and of Blender's GPU module).
MAX_SIDE_PX = 16384
_UNIFORM_RTOL = 0.01


@dataclass(frozen=True)
class AtlasLayout:
    """Where every cell of every block sits in the atlas image.

    Attributes
    ----------
    theta_i_edges_deg : tuple of float (I+1,)
        Incident zenith ranges of the table (any increasing edges).
    theta_o_bins, phi_o_bins : int
        ``T`` uniform bins over 0-90 deg and ``P`` uniform bins over 0-360 deg.
    band_start_nm, band_step_nm : float
        Wavelength of band block 0 and the spacing of the band blocks.
    band_count : int
        ``B`` band blocks.
    blocks_per_column : int
        ``R``: blocks stacked vertically before the next column of blocks.
    """

    theta_i_edges_deg: tuple[float, ...]
    theta_o_bins: int
    phi_o_bins: int
    band_start_nm: float
    band_step_nm: float
    band_count: int
    blocks_per_column: int

    @property
    def theta_i_ranges(self) -> int:
        return len(self.theta_i_edges_deg) - 1

    @property
    def block_width_px(self) -> int:
        return self.theta_i_ranges * self.theta_o_bins

    @property
    def block_height_px(self) -> int:
        return self.phi_o_bins

    @property
    def blocks(self) -> int:
        return FIRST_BAND_BLOCK + self.band_count

    @property
    def block_columns(self) -> int:
        return math.ceil(self.blocks / self.blocks_per_column)

    @property
    def width_px(self) -> int:
        return self.block_columns * self.block_width_px

    @property
    def height_px(self) -> int:
        return self.blocks_per_column * self.block_height_px

    @property
    def band_wavelengths_nm(self) -> np.ndarray:
        """(B,) wavelengths of the band blocks."""
        return self.band_start_nm + self.band_step_nm * np.arange(self.band_count)

    def band_block(self, wavelength_nm) -> np.ndarray:
        """Block of the band nearest ``wavelength_nm`` (clamped to the first and last band);
        the rounding the node math does."""
        wl = np.asarray(wavelength_nm, dtype=np.float64)
        step = self.band_step_nm if self.band_step_nm > 0 else 1.0
        b = np.clip(np.floor((wl - self.band_start_nm) / step + 0.5), 0, self.band_count - 1)
        return (FIRST_BAND_BLOCK + b).astype(np.int64)

    def block_origin_px(self, block) -> tuple[np.ndarray, np.ndarray]:
        """(column, row) of the upper-left pixel of a block."""
        k = np.asarray(block, dtype=np.int64)
        return ((k // self.blocks_per_column) * self.block_width_px,
                (k % self.blocks_per_column) * self.block_height_px)

    def cell_pixel(self, i, t, p, block) -> tuple[np.ndarray, np.ndarray]:
        """(column, row from the top) of cell ``(i, t, p)`` in ``block``."""
        col0, row0 = self.block_origin_px(block)
        return (col0 + np.asarray(i) * self.theta_o_bins + np.asarray(t), row0 + np.asarray(p))

    def cell_uv(self, i, t, p, block) -> tuple[np.ndarray, np.ndarray]:
        """Blender texture coordinates of the centre of a cell's pixel (v = 0 at the bottom)."""
        col, row = self.cell_pixel(i, t, p, block)
        return (col + 0.5) / self.width_px, 1.0 - (row + 0.5) / self.height_px

    def cell_index(self, theta_i_deg, theta_o_deg, phi_o_deg):
        """Cell of local angles: ``(i, t, p, inside)``; ``inside`` is False where theta_i is
        outside the table's ranges (theta_o and phi_o are clamped into the grid)."""
        ti = np.asarray(theta_i_deg, dtype=np.float64)
        edges = np.asarray(self.theta_i_edges_deg)
        inside = (ti >= edges[0]) & (ti < edges[-1])
        i = np.clip(np.searchsorted(edges, ti, side="right") - 1, 0, self.theta_i_ranges - 1)
        t = np.clip(np.floor(np.asarray(theta_o_deg) / (90.0 / self.theta_o_bins)),
                    0, self.theta_o_bins - 1).astype(np.int64)
        p = np.clip(np.floor(np.mod(np.asarray(phi_o_deg), 360.0) / (360.0 / self.phi_o_bins)),
                    0, self.phi_o_bins - 1).astype(np.int64)
        return i.astype(np.int64), t, p, inside

    def to_dict(self) -> dict:
        return {"theta_i_edges_deg": [float(x) for x in self.theta_i_edges_deg],
                "theta_o_bins": int(self.theta_o_bins), "phi_o_bins": int(self.phi_o_bins),
                "band_start_nm": float(self.band_start_nm),
                "band_step_nm": float(self.band_step_nm), "band_count": int(self.band_count),
                "blocks_per_column": int(self.blocks_per_column)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "AtlasLayout":
        return cls(theta_i_edges_deg=tuple(float(x) for x in d["theta_i_edges_deg"]),
                   theta_o_bins=int(d["theta_o_bins"]), phi_o_bins=int(d["phi_o_bins"]),
                   band_start_nm=float(d["band_start_nm"]), band_step_nm=float(d["band_step_nm"]),
                   band_count=int(d["band_count"]), blocks_per_column=int(d["blocks_per_column"]))


@dataclass(frozen=True, eq=False)
class Atlas:
    """An atlas image and its layout.

    Attributes
    ----------
    layout : AtlasLayout
    pixels : ndarray of float32 (height, width, 4)
        RGBA, row 0 the top row (module docstring).
    material_name : str
    min_count : int
        Cells with fewer samples are flagged as empty.
    resampled : bool
        The band blocks are interpolated onto a uniform grid (the table's bands were not).
    colour_note : str
        What the true-colour conversion assumed (held wavelengths), from core.preview.
    """

    layout: AtlasLayout
    pixels: np.ndarray
    material_name: str = ""
    min_count: int = 1
    resampled: bool = False
    colour_note: str = ""

    def block_image(self, block: int) -> np.ndarray:
        """(I, T, P, 4) view of one block, indexed like the table."""
        lay = self.layout
        col0, row0 = (int(v) for v in lay.block_origin_px(block))
        tile = self.pixels[row0:row0 + lay.block_height_px, col0:col0 + lay.block_width_px]
        return tile.reshape(lay.phi_o_bins, lay.theta_i_ranges, lay.theta_o_bins, 4).transpose(1, 2, 0, 3)


def _uniform_edges(edges: np.ndarray, lo: float, hi: float, name: str, source) -> int:
    n = edges.size - 1
    if n < 1 or not np.allclose(edges, np.linspace(lo, hi, n + 1), rtol=0, atol=1e-9 * hi):
        raise InputError(source, f"{name} must be uniform from {lo:g} to {hi:g} deg for the "
                                 "shading atlas")
    return n


def _band_grid(wl: np.ndarray) -> tuple[float, float, bool]:
    """(start, step, resampled) of the uniform band grid for the table's band centres."""
    if wl.size == 1:
        return float(wl[0]), 1.0, False
    step = (wl[-1] - wl[0]) / (wl.size - 1)
    uniform = bool(np.all(np.abs(np.diff(wl) - step) <= _UNIFORM_RTOL * step))
    return float(wl[0]), float(step), not uniform


def build_atlas(table: Mapping[str, Any], *, material_name: str = "", min_count: int = 1,
                layer: str = "mean", source=None) -> Atlas:
    """The shading atlas of one material's BRDF table.

    Parameters
    ----------
    table : mapping
        As returned by :func:`core.results.read_material_brdf` (``wavelengths_nm``, the three
        edge arrays, ``count`` (I, T, P), ``mean`` (I, T, P, B) in 1/sr).
    material_name : str
        Stored in the EXR header.
    min_count : int
        Cells with fewer samples are flagged empty (alpha 0, :data:`FLAG_RGB`).
    layer : {"mean", "trimmed_mean"}
        The cell values (``trimmed_mean`` goes with ``trimmed_count``).
    source : path, optional
        Named in errors.

    Returns
    -------
    Atlas

    Raises
    ------
    InputError
        theta_o / phi_o edges not uniform over 0-90 / 0-360 deg, a missing layer, or an atlas
        that would not fit :data:`MAX_SIDE_PX`.
    """
    if layer not in ("mean", "trimmed_mean"):
        raise ValueError(f"layer must be 'mean' or 'trimmed_mean', got {layer!r}")
    if layer not in table:
        raise InputError(source, f"the BRDF table has no {layer} layer")
    wl = np.asarray(table["wavelengths_nm"], dtype=np.float64).reshape(-1)
    ti_edges = np.asarray(table["theta_i_edges_deg"], dtype=np.float64)
    n_t = _uniform_edges(np.asarray(table["theta_o_edges_deg"], dtype=np.float64), 0.0, 90.0,
                         "theta_o_edges_deg", source)
    n_p = _uniform_edges(np.asarray(table["phi_o_edges_deg"], dtype=np.float64), 0.0, 360.0,
                         "phi_o_edges_deg", source)
    n_i = ti_edges.size - 1
    mean = np.asarray(table[layer], dtype=np.float64)
    count = np.asarray(table["trimmed_count" if layer == "trimmed_mean" else "count"])
    if mean.shape != (n_i, n_t, n_p, wl.size) or count.shape != (n_i, n_t, n_p):
        raise InputError(source, f"the BRDF table's {layer} has shape {mean.shape}, count "
                                 f"{count.shape}, for a grid of {(n_i, n_t, n_p)} and {wl.size} bands")
    start, step, resampled = _band_grid(wl)
    blocks = FIRST_BAND_BLOCK + wl.size
    per_column = max(1, min(blocks, MAX_SIDE_PX // n_p))
    layout = AtlasLayout(tuple(float(x) for x in ti_edges), n_t, n_p, start, step, wl.size,
                         per_column)
    if layout.width_px > MAX_SIDE_PX or layout.height_px > MAX_SIDE_PX:
        raise InputError(source, f"a shading atlas of {layout.width_px} x {layout.height_px} "
                                 f"pixels exceeds {MAX_SIDE_PX} (too many cells and bands)")

    valid = (count >= max(1, int(min_count))) & np.all(np.isfinite(mean), axis=-1)
    safe = np.where(valid[..., None], mean, 0.0)
    true_w = true_colour_weights(wl, source=source)
    false_w = false_colour_weights(wl, source=source)
    if resampled:
        grid = layout.band_wavelengths_nm
        # np.interp per cell would loop; the interpolation matrix applies to all cells at once.
        j = np.clip(np.searchsorted(wl, grid, side="right"), 1, wl.size - 1)
        frac = np.clip((grid - wl[j - 1]) / (wl[j] - wl[j - 1]), 0.0, 1.0)
        bands = safe[..., j - 1] * (1.0 - frac) + safe[..., j] * frac
    else:
        bands = safe
    values = np.empty((n_i, n_t, n_p, blocks, 3))
    values[..., TRUE_COLOUR_BLOCK, :] = spectra_to_rgb(safe, true_w)
    values[..., FALSE_COLOUR_BLOCK, :] = spectra_to_rgb(safe, false_w)
    values[..., FIRST_BAND_BLOCK:, :] = bands[..., None]
    values[~valid] = FLAG_RGB
    pixels = np.zeros((layout.height_px, layout.width_px, 4), dtype=np.float32)
    alpha = valid.astype(np.float32)
    for k in range(blocks):
        col0, row0 = (int(v) for v in layout.block_origin_px(k))
        tile = np.concatenate([values[..., k, :], alpha[..., None]], axis=-1)  # (I, T, P, 4)
        pixels[row0:row0 + n_p, col0:col0 + n_i * n_t] = \
            tile.transpose(2, 0, 1, 3).reshape(n_p, n_i * n_t, 4)
    return Atlas(layout=layout, pixels=pixels, material_name=str(material_name),
                 min_count=max(1, int(min_count)), resampled=resampled,
                 colour_note=true_w.note)


def atlas_path(results_dir, slug: str) -> Path:
    """``<results_dir>/materials/<slug>/shading_atlas.exr``."""
    return Path(os.fspath(results_dir)) / "materials" / slug / ATLAS_NAME


def write_atlas_exr(path, atlas: Atlas) -> Path:
    """Write the atlas as a single-part RGBA FLOAT OpenEXR, atomically (temporary name, rename).

    Returns
    -------
    Path
        The file written.
    """
    import OpenEXR

    target = Path(os.fspath(path))
    target.parent.mkdir(parents=True, exist_ok=True)
    meta = {"atlas_version": ATLAS_VERSION, "layout": atlas.layout.to_dict(),
            "material_name": atlas.material_name, "min_count": atlas.min_count,
            "resampled": atlas.resampled, "colour_note": atlas.colour_note,
            "flag_rgb": list(FLAG_RGB), "units": "1/sr",
            "blocks": {"true_colour": TRUE_COLOUR_BLOCK, "false_colour": FALSE_COLOUR_BLOCK,
                       "first_band": FIRST_BAND_BLOCK}}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
              "spectralBrdfAtlas": json.dumps(meta), "materialName": atlas.material_name,
              "brdfUnits": "1/sr"}
    image = OpenEXR.File(header, {"RGBA": np.ascontiguousarray(atlas.pixels, dtype=np.float32)})
    replace_atomically(target, lambda tmp: image.write(str(tmp)))
    return target


def read_atlas_exr(path) -> Atlas:
    """Read an atlas written by :func:`write_atlas_exr`.

    Raises
    ------
    InputError
        Missing, unreadable, or not a shading atlas.
    """
    import OpenEXR

    p = Path(os.fspath(path))
    if not p.is_file():
        raise InputError(p, "does not exist")
    try:
        exr = OpenEXR.File(str(p), separate_channels=True)
    except RuntimeError as exc:
        raise InputError(p, f"cannot be read as OpenEXR ({' '.join(str(exc).split())})") from None
    header = exr.header()
    if "spectralBrdfAtlas" not in header:
        raise InputError(p, "is not a shading atlas (no spectralBrdfAtlas attribute)")
    meta = json.loads(header["spectralBrdfAtlas"])
    if meta.get("atlas_version") != ATLAS_VERSION:
        raise InputError(p, f"is a shading atlas of version {meta.get('atlas_version')}, "
                            f"this software reads version {ATLAS_VERSION}")
    ch = exr.channels()
    pixels = np.stack([ch[c].pixels for c in ("R", "G", "B", "A")], axis=-1).astype(np.float32)
    return Atlas(layout=AtlasLayout.from_dict(meta["layout"]), pixels=pixels,
                 material_name=str(meta.get("material_name", "")),
                 min_count=int(meta.get("min_count", 1)), resampled=bool(meta.get("resampled")),
                 colour_note=str(meta.get("colour_note", "")))


def lookup(atlas: Atlas, theta_i_deg, theta_o_deg, phi_o_deg, block) -> np.ndarray:
    """RGBA of the cells of local angles in a block, as the nodes read it (nearest pixel).

    Angles outside the table's theta_i ranges read the flag colour with alpha 0.

    Returns
    -------
    ndarray of float32 (N, 4)
    """
    lay = atlas.layout
    i, t, p, inside = lay.cell_index(theta_i_deg, theta_o_deg, phi_o_deg)
    col, row = lay.cell_pixel(i, t, p, np.broadcast_to(block, np.shape(i)))
    out = atlas.pixels[row, col].reshape(-1, 4).copy()
    outside = ~np.asarray(inside).reshape(-1)
    out[outside, :3] = FLAG_RGB
    out[outside, 3] = 0.0
    return out


def shade_measured(atlas: Atlas, w_i, w_o, n, sun_strength: float, block,
                   exposure_stops: float = 0.0) -> np.ndarray:
    """Emitted colour of the Measured / Band / False-colour modes (the node math in numpy).

    ``f * strength * cos(theta_i) * 2**exposure`` for a cell with data, :data:`FLAG_RGB` for an
    empty cell or a theta_i outside the table, black where the sun or the viewer is behind the
    surface (``w_i . n <= 0`` or ``w_o . n <= 0``).

    Parameters
    ----------
    w_i, w_o, n : (3,) or (N, 3)
        Unit vectors toward the sun and the viewer, and the normal, in one frame.
    sun_strength : float
        Irradiance normal to the sun (Blender's Sun lamp strength, W/m^2).
    block : int or (N,) int
        :data:`TRUE_COLOUR_BLOCK`, :data:`FALSE_COLOUR_BLOCK` or a band block.

    Returns
    -------
    ndarray of float64 (N, 3)
    """
    from .frames import local_angles

    w_i, w_o, n = np.broadcast_arrays(*(np.atleast_2d(np.asarray(v, dtype=np.float64))
                                        for v in (w_i, w_o, n)))
    cos_i = np.einsum("ij,ij->i", w_i, n)
    cos_o = np.einsum("ij,ij->i", w_o, n)
    theta_i, theta_o, phi_o = local_angles(w_i, w_o, n)
    rgba = lookup(atlas, theta_i, theta_o, phi_o, block).astype(np.float64)
    scale = float(sun_strength) * np.clip(cos_i, 0.0, None) * 2.0 ** float(exposure_stops)
    out = np.where(rgba[:, 3:] > 0.5, rgba[:, :3] * scale[:, None], np.asarray(FLAG_RGB))
    out[(cos_i <= 0.0) | (cos_o <= 0.0)] = 0.0
    return out
