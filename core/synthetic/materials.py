# SPDX-License-Identifier: GPL-3.0-or-later
"""The demo's eight materials: real spectra (core/data/spectra), ground-truth BRDF models,
SAM thresholds, display colours.

Label ids are 1-based positions in this list (0 = none); the survey.toml lists the materials
in the same order. The spectra are shipped on a 1 nm grid over 440-900 nm (see
core/data/spectra/SOURCE.md) and resampled here to the sensor's bands with a Gaussian spectral
response of the band's FWHM (the generator's own code, independent of core/bands.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..brdf_models import BrdfModel, model_from_dict
from ..brdf_models import directional_hemispherical_reflectance as _dhr
from ..io.spectra import read_csv_spectrum

SPECTRA_DIR = Path(__file__).resolve().parents[1] / "data" / "spectra"

# label ids (positions in MATERIALS, 1-based)
RED_TILE, CERAMIC, PAVEMENT, TURF, METAL, VEGETATION, GRANITE, GRASS = range(1, 9)

# ASPRS LAS classes for the point cloud: 2 ground, 5 high vegetation, 6 building, 1 other
_ASPRS = {RED_TILE: 6, CERAMIC: 6, PAVEMENT: 2, TURF: 2, METAL: 6, VEGETATION: 5, GRANITE: 1,
          GRASS: 2}


@dataclass(frozen=True)
class MaterialSpec:
    """One material of the synthetic campus (before resampling to a sensor)."""

    label: int
    name: str               # the survey's material name (the paper's Table 1 names)
    csv: str                # file in core/data/spectra
    library_name: str       # the spectrum's name in its source library, and in speclib.sli
    source: str             # source library
    threshold_rad: float    # SAM threshold written to survey.toml
    model_type: str
    params: dict = field(default_factory=dict)


MATERIALS: tuple[MaterialSpec, ...] = (
    MaterialSpec(RED_TILE, "red roof tile", "red_roof_tile.csv", "red clay tile 1",
                 "Berlin urban gradient library", 0.06, "RPV",
                 dict(k=0.88, theta_hg=-0.08, rho_c=0.75)),
    MaterialSpec(CERAMIC, "ceramic tile", "ceramic_tile.csv", "white roof material (unknown) 3",
                 "Berlin urban gradient library", 0.07, "DiffuseGGX",
                 dict(roughness=0.55, specular_f0=0.04, metallic=0.0)),
    MaterialSpec(PAVEMENT, "grey pavement", "grey_pavement.csv", "asphalt 4",
                 "Berlin urban gradient library", 0.08, "Lambertian", {}),
    MaterialSpec(TURF, "artificial grass", "artificial_grass.csv", "artificial turf 1",
                 "Berlin urban gradient library", 0.08, "RPV",
                 dict(k=0.80, theta_hg=0.08, rho_c=0.9)),
    MaterialSpec(METAL, "metal roof", "metal_roof.csv", "zinc",
                 "Berlin urban gradient library", 0.10, "DiffuseGGX",
                 dict(roughness=0.6, specular_f0=0.04, metallic=1.0)),
    MaterialSpec(VEGETATION, "vegetation", "vegetation.csv", "deciduous tree 1",
                 "Berlin urban gradient library", 0.10, "RPV",
                 dict(k=0.70, theta_hg=-0.18, rho_c=0.45)),
    MaterialSpec(GRANITE, "granite", "granite.csv", "12_03_12_1_N7_swartberg_quartzite",
                 "Gamsberg field library", 0.06, "RPV",
                 dict(k=0.95, theta_hg=-0.04, rho_c=0.9)),
    MaterialSpec(GRASS, "grass", "grass.csv", "grass (extensively manicured)",
                 "Berlin urban gradient library", 0.08, "RPV",
                 dict(k=0.78, theta_hg=-0.12, rho_c=0.6)),
)


@dataclass(frozen=True, eq=False)
class Material:
    """A material resampled to one sensor: albedo (B,), model, colours, sky table."""

    spec: MaterialSpec
    albedo: np.ndarray            # (B,) at the sensor bands
    model: BrdfModel
    probe: BrdfModel              # the same model with albedo (0, 1): f = f0 + (f1 - f0) albedo
    reference_nm: np.ndarray      # the shipped 1 nm spectrum (for speclib.sli)
    reference: np.ndarray
    display_color: tuple[float, float, float]   # sRGB 0-1
    # reflectance under a uniform sky seen from theta_o: c0 + c1 * albedo (affine in albedo)
    sky_theta_deg: np.ndarray
    sky_c0: np.ndarray            # (T,)
    sky_c1: np.ndarray            # (T,)

    @property
    def label(self) -> int:
        return self.spec.label

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def asprs_class(self) -> int:
        return _ASPRS[self.spec.label]

    def brdf(self, w_i, w_o, n, scale=None) -> np.ndarray:
        """``scale * f(w_i, w_o, n)`` (N, B) float32, from the albedo-0 and albedo-1 probe
        (every model is affine in its albedo), costing one scalar evaluation per sample."""
        f = self.probe.evaluate(w_i, w_o, n)
        c0, c1 = f[:, 0], f[:, 1] - f[:, 0]
        if scale is not None:
            c0, c1 = c0 * scale, c1 * scale
        out = np.multiply(c1.astype(np.float32)[:, None], self.albedo.astype(np.float32)[None, :])
        if np.any(c0):
            out += c0.astype(np.float32)[:, None]
        return out

    def sky_reflectance(self, theta_o_deg: np.ndarray) -> np.ndarray:
        """Hemispherical-directional reflectance (N, B) under a uniform sky, seen from
        ``theta_o_deg`` (reciprocity: the directional-hemispherical reflectance there)."""
        c0 = np.interp(theta_o_deg, self.sky_theta_deg, self.sky_c0)
        c1 = np.interp(theta_o_deg, self.sky_theta_deg, self.sky_c1)
        return c0[:, None] + c1[:, None] * self.albedo[None, :]


def gaussian_resample(src_nm: np.ndarray, src: np.ndarray, centres_nm: np.ndarray,
                      fwhm_nm: np.ndarray) -> np.ndarray:
    """Band values for Gaussian spectral responses, from a finely sampled spectrum.

    The response of each band is truncated to the source's range and renormalised, so bands
    whose response reaches beyond it (the first and last few) average what is available.
    """
    sigma = np.asarray(fwhm_nm, dtype=np.float64) / (2.0 * np.sqrt(2.0 * np.log(2.0)))
    w = np.exp(-0.5 * ((src_nm[None, :] - centres_nm[:, None]) / sigma[:, None]) ** 2)
    w /= w.sum(axis=1, keepdims=True)
    return w @ np.asarray(src, dtype=np.float64)


def display_colors() -> dict[str, tuple[float, float, float]]:
    """sRGB 0-1 of each shipped spectrum (``display_colors.csv``: CIE 1931 2-degree XYZ under
    D65 by colour-science, computed by tools/make_demo_spectra.py), keyed by CSV file name."""
    import csv

    with open(SPECTRA_DIR / "display_colors.csv", newline="", encoding="utf-8") as fh:
        return {row["spectrum"] + ".csv": (float(row["red"]), float(row["green"]),
                                           float(row["blue"]))
                for row in csv.DictReader(fh)}


def _make_model(spec: MaterialSpec, albedo) -> BrdfModel:
    return model_from_dict({"type": spec.model_type, "albedo": list(np.atleast_1d(albedo)),
                            **spec.params})


def load_materials(wavelengths_nm: np.ndarray, fwhm_nm: np.ndarray) -> tuple[Material, ...]:
    """The eight materials resampled to a sensor's bands."""
    out = []
    colours = display_colors()
    theta = np.arange(0.0, 90.0, 2.0)
    for spec in MATERIALS:
        s = read_csv_spectrum(SPECTRA_DIR / spec.csv, name=spec.library_name)
        albedo = gaussian_resample(s.wavelengths_nm, s.reflectance, np.asarray(wavelengths_nm),
                                   np.asarray(fwhm_nm))
        # every model is affine in its albedo: evaluate once for albedo 0 and 1
        probe = _make_model(spec, [0.0, 1.0])
        rho = _dhr(probe, theta, n_mu=64, n_phi=96)
        out.append(Material(spec=spec, albedo=albedo, model=_make_model(spec, albedo), probe=probe,
                            reference_nm=s.wavelengths_nm, reference=s.reflectance,
                            display_color=colours[spec.csv],
                            sky_theta_deg=theta, sky_c0=rho[:, 0], sky_c1=rho[:, 1] - rho[:, 0]))
    return tuple(out)


__all__ = ["MATERIALS", "MaterialSpec", "Material", "load_materials", "gaussian_resample",
           "display_colors", "RED_TILE", "CERAMIC", "PAVEMENT", "TURF", "METAL", "VEGETATION",
           "GRANITE", "GRASS"]
