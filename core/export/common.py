# SPDX-License-Identifier: GPL-3.0-or-later
"""What every exporter needs of a results folder: the materials, their tables and fits, the
colour conversion, the band choice and the output folder."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from ..errors import InputError
from ..results import BRDF_NPZ, MATERIALS_DIR, read_material_brdf, read_summary

#: The model every fitted export uses: the Principled family (as Blender's Build Materials).
FIT_MODEL = "diffuse_ggx"


@dataclass(frozen=True, eq=False)
class ExportMaterial:
    """One material of a results folder, as the exporters read it.

    Attributes
    ----------
    name, slug : str
    folder : Path
        ``materials/<slug>``.
    table : dict
        :func:`core.results.read_material_brdf` of its ``brdf.npz``.
    fit_result : FitResult, optional
        The fit to use; default (None): found or made on first use (:attr:`fit`).
    """

    name: str
    slug: str
    folder: Path
    table: Mapping[str, Any]
    fit_result: Any = dataclasses.field(default=None, repr=False)

    @property
    def source(self) -> Path:
        return self.folder / BRDF_NPZ

    @property
    def fit(self):
        """The :class:`core.fitting.FitResult` of ``diffuse_ggx``: fit.json's when it has one,
        else fitted now (cached), as Blender's Build Materials does."""
        if self.fit_result is None:
            from .. import fitting

            fit = None
            if (self.folder / fitting.FIT_JSON).is_file():
                fit = fitting.read_fits(self.folder).get(FIT_MODEL)
            if fit is None:
                fit = fitting.fit_material(self.table, FIT_MODEL, source=self.source)
            object.__setattr__(self, "fit_result", fit)  # a cache: frozen otherwise
        return self.fit_result


def select_materials(results_dir, material: str | None = None) -> list[ExportMaterial]:
    """The materials of a results folder that have samples (or the one named, by name or slug).

    Raises
    ------
    InputError
        Not a results folder; unknown material; the material named has no samples; no
        material has samples.
    """
    d = Path(os.fspath(results_dir))
    if not d.exists():
        raise InputError(d, "does not exist (expected a results folder)")
    summary = read_summary(d)
    entries = [(str(m["name"]), str(m["slug"])) for m in summary.get("materials") or []]
    if material is not None:
        chosen = [e for e in entries if material in e]
        if not chosen:
            raise InputError(d, f"has no material {material!r} (materials: "
                                f"{', '.join(n for n, _ in entries) or 'none'})")
        entries = chosen[:1]
    out = []
    for name, slug in entries:
        folder = d / MATERIALS_DIR / slug
        table = read_material_brdf(folder)
        if int(np.asarray(table["count"]).sum()) == 0:
            if material is not None:
                raise InputError(folder / BRDF_NPZ, f"material {name!r} has no samples to export")
            continue
        out.append(ExportMaterial(name, slug, folder, table))
    if not out:
        raise InputError(d, "has no material with samples to export")
    return out


def prepare_out_dir(out_dir) -> Path:
    """The output folder, created (with parents) if missing."""
    p = Path(os.fspath(out_dir))
    if p.exists() and not p.is_dir():
        raise InputError(p, "is not a folder (expected the export output folder)")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(p, f"cannot create the output folder ({exc.strerror or exc})") from None
    return p


def band_index(wavelengths_nm, band_nm: float, source) -> int:
    """Index of the band nearest ``band_nm``; InputError if ``band_nm`` lies outside the
    table's bands by more than half a band spacing."""
    wl = np.asarray(wavelengths_nm, dtype=np.float64)
    b = float(band_nm)
    half = 0.5 * (float(np.min(np.diff(wl))) if wl.size > 1 else 0.0)
    if not np.isfinite(b) or b < wl[0] - half or b > wl[-1] + half:
        raise InputError(source, f"band {band_nm:g} nm is outside the table's bands "
                                 f"({wl[0]:g}-{wl[-1]:g} nm)")
    return int(np.argmin(np.abs(wl - b)))


def colour_weights(wavelengths_nm, source=None):
    """The project's reflectance -> scene-linear Rec.709 map (:mod:`core.preview`, D65,
    CIE 1931 2 deg, white-balanced so a flat spectrum r is (r, r, r))."""
    from ..preview import true_colour_weights

    return true_colour_weights(wavelengths_nm, source=source)


def rec709_luminance_row() -> np.ndarray:
    """Y of scene-linear Rec.709: the second row of BT.709's RGB -> XYZ matrix (0.2126,
    0.7152, 0.0722). With the white-balanced weights a flat spectrum r has Y = r."""
    from ..preview import _import_colour

    colour = _import_colour()
    return np.asarray(colour.RGB_COLOURSPACES["ITU-R BT.709"].matrix_RGB_to_XYZ[1], dtype=np.float64)


def spectra_rgb(spectra, weights) -> np.ndarray:
    """Linear Rec.709 RGB (..., 3) of spectra (..., B) (NaN where a used band is NaN)."""
    from ..preview import spectra_to_rgb

    return spectra_to_rgb(np.asarray(spectra, dtype=np.float64), weights)


def cell_angles_deg(table: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(theta_i, theta_o, phi_o) of every cell (I, T, P), degrees: the mean sample angles
    where the table has them (float32 as stored), else the cell centres."""
    ti = np.asarray(table["theta_i_edges_deg"], dtype=np.float64)
    to = np.asarray(table["theta_o_edges_deg"], dtype=np.float64)
    po = np.asarray(table["phi_o_edges_deg"], dtype=np.float64)
    shape = np.asarray(table["count"]).shape
    centres = np.meshgrid(0.5 * (ti[1:] + ti[:-1]), 0.5 * (to[1:] + to[:-1]),
                          0.5 * (po[1:] + po[:-1]), indexing="ij")
    out = []
    for key, c in zip(("theta_i_mean_deg", "theta_o_mean_deg", "phi_o_mean_deg"), centres):
        if key in table:
            m = np.asarray(table[key])
            out.append(np.where(np.isfinite(m), m, c.astype(m.dtype)))
        else:
            out.append(np.broadcast_to(c, shape))
    return tuple(out)  # type: ignore[return-value]


def measured_mask(table: Mapping[str, Any]) -> np.ndarray:
    """(I, T, P) bool: cells with samples and a finite mean in every band."""
    mean = np.asarray(table["mean"])
    return (np.asarray(table["count"]) > 0) & np.all(np.isfinite(mean), axis=-1)


def local_direction(theta_rad, phi_rad) -> np.ndarray:
    """Unit vectors (..., 3) of the local frame (z = n, phi = 0 along +x)."""
    theta_rad, phi_rad = np.broadcast_arrays(np.asarray(theta_rad, float), np.asarray(phi_rad, float))
    s = np.sin(theta_rad)
    return np.stack([s * np.cos(phi_rad), s * np.sin(phi_rad), np.cos(theta_rad)], axis=-1)


def model_basis(model, w_i, w_o, n=(0.0, 0.0, 1.0), chunk: int = 262_144) -> tuple[np.ndarray, np.ndarray]:
    """(c0, c1), each (N,): every model of :mod:`core.brdf_models` is affine in its albedo,
    ``f_b = c0 + albedo_b c1`` (docs/FITTING.md), so any linear map of the spectrum (colour,
    one band) is ``c0 * sum(weights) + c1 * map(albedo)``, without evaluating B bands."""
    probe = dataclasses.replace(model, albedo=np.array([0.0, 1.0]))
    w_i = np.asarray(w_i, dtype=np.float64).reshape(-1, 3)
    w_o = np.asarray(w_o, dtype=np.float64).reshape(-1, 3)
    c0 = np.empty(w_i.shape[0])
    c1 = np.empty(w_i.shape[0])
    for k in range(0, w_i.shape[0], chunk):
        f = probe.evaluate(w_i[k:k + chunk], w_o[k:k + chunk], np.asarray(n, dtype=np.float64))
        c0[k:k + chunk] = f[:, 0]
        c1[k:k + chunk] = f[:, 1] - f[:, 0]
    return c0, c1


def theta_i_label(edges, i: int) -> str:
    """``theta_i_<i>_<lo>-<hi>deg`` (the name of the range in brdf.exr and in file names)."""
    return f"theta_i_{i}_{edges[i]:g}-{edges[i + 1]:g}deg"


Progress = Callable[[float, str], None]


def each_material(materials: Sequence[ExportMaterial], progress: Progress) -> Iterator[ExportMaterial]:
    n = len(materials)
    for k, m in enumerate(materials):
        progress(k / n, m.name)
        yield m
    progress(1.0, "done")
