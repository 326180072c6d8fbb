# SPDX-License-Identifier: GPL-3.0-or-later
"""Fit parametric BRDF models to the measured BRDF tables of a results folder.

The measured table of a material (``materials/<slug>/brdf.npz``, docs/RESULTS.md) holds the
mean BRDF (1/sr) of every cell of the ``theta_i x theta_o x phi_o`` grid. :func:`fit_material`
fits one of the analytic models of :mod:`.brdf_models` to it: a spectral albedo (B,) and shape
parameters shared by every band (``DiffuseGGX``: roughness, specular_f0, metallic, the family
Blender's Principled BSDF renders; ``RPV``: k, theta_hg, rho_c; ``Lambertian``: none).

Method (docs/FITTING.md has the details and the measured accuracy):

* **Geometry of a cell.** A cell is represented by one direction pair: the centre of its
  theta_i range and of its theta_o and phi_o bins in the local frame of docs/DESIGN.md
  (``n = z``, ``w_i`` in the x-z plane, ``phi_o = 0`` backscatter). When the table carries
  per-cell mean sample angles (optional keys ``theta_i_mean_deg``, ``theta_o_mean_deg``,
  ``phi_o_mean_deg``, (I, T, P), NaN where unknown) those are used instead.
* **Separable structure (variable projection).** Every model is affine in its albedo:
  ``f_b(cell) = c0(cell; shape) + albedo_b c1(cell; shape)`` (``c0`` is the grey specular part
  of a dielectric GGX, zero for RPV and Lambert). For fixed shape parameters the best albedo
  of each band is a one-parameter weighted (robust) regression, solved in closed form; the
  shape parameters are searched on a coarse grid and then refined with
  :func:`scipy.optimize.least_squares` over the projected residual.
* **Weights.** ``weights="sem"`` (default): a cell's residual is divided by the standard
  error of its mean, ``std / sqrt(count)`` (std floored at ``std_floor`` times the mean), the
  textbook weighting of averaged samples. ``weights="count"``: residuals relative to the
  band's count-weighted mean BRDF, times ``sqrt(count)`` (every sample weighs the same).
  ``weights="uniform"``: relative residuals, one weight per cell.
* **Robustness.** The outer search uses ``least_squares``' robust ``loss`` (``soft_l1`` by
  default); the inner albedo solve uses the same loss through iteratively reweighted least
  squares, so a few outlying cells move neither the shape nor the albedo. The loss scale
  ``f_scale`` is by default twice a robust sigma (1.4826 MAD) of a plain least-squares fit.
* **GGX specifics.** ``metallic`` is fitted as a choice, 0 (dielectric) or 1 (metal), the
  lower robust cost winning; a dielectric's ``specular_f0`` has a Gaussian prior 0.04 +- 0.02
  (IOR 1.5) worth one cell of data, which decides only when the cells do not (a table with
  no sample near the mirror lobe trades f0 against roughness).
* **Fallback.** With fewer than ``min_cells`` cells holding ``min_cell_samples`` samples, the
  result is a Lambertian of the count-weighted mean albedo (``fallback=True`` and a reason).

Everything is deterministic (no random starts).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
from scipy.optimize import least_squares

from .brdf_models import MODELS, BrdfModel, Lambertian, model_from_dict
from .errors import InputError
from .io.atomic import replace_atomically
from .results import json_ready

__all__ = [
    "MODEL_NAMES",
    "DEFAULT_MIN_CELLS",
    "FitResult",
    "cell_geometry",
    "fit_material",
    "fit_results_dir",
    "write_fits",
    "read_fit",
    "read_fits",
    "FIT_JSON",
    "FIT_VERSION",
]

FIT_JSON = "fit.json"
FIT_VERSION = 1
DEFAULT_MIN_CELLS = 12
#: The models the fitter knows: the keys of the registry (core/brdf_models.py), which carries
#: each model's shape parameters, bounds, albedo limit and fit hooks
MODEL_NAMES = tuple(MODELS)
_LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")
_WEIGHTS = ("sem", "count", "uniform")


@dataclass(frozen=True, eq=False)
class FitResult:
    """One parametric fit of one material's measured BRDF table.

    Attributes
    ----------
    model_name : str
        The model actually fitted: ``"diffuse_ggx"``, ``"rpv"`` or ``"lambertian"``
        (``"lambertian"`` after a fallback).
    requested_model : str
        The model asked for.
    model : BrdfModel
        The fitted model (spectral albedo (B,), shared shape parameters).
    wavelengths_nm : numpy.ndarray (B,)
    rmse : numpy.ndarray (B,)
        Count-weighted root-mean-square residual per band over the cells used, 1/sr.
    r2 : numpy.ndarray (B,)
        Count-weighted coefficient of determination per band (1 - SS_res / SS_tot; NaN when
        the band has no variance across cells, e.g. a perfectly Lambertian table).
    rmse_overall, r2_overall : float
        The same pooled over every band (SS_tot about each band's own mean).
    median_relative_error : float
        Count-weighted median over the cells used (the median over samples) of the spectral
        relative misfit ``||f_fit - f_meas||_2 / ||f_meas||_2``.
    cells_used, samples_used : int
        Cells entering the fit (``count >= min_cell_samples``, finite mean) and their samples.
    fallback : bool
        True when the requested model could not be fitted and a Lambertian was returned.
    reason : str
        Why it fell back ("" when it did not).
    weights, loss : str
        The weighting and robust loss used.
    f_scale : float
        Soft margin between inlier and outlier residuals (in units of the weighted residual).
    angles : str
        ``"cell_centre"`` or ``"cell_mean"`` (the table carried mean sample angles).
    n_evaluations : int
        Model evaluations spent (grid search plus refinement).
    extra : mapping
        Details: ``min_cell_samples``, ``min_cells``, ``layer``, ``fixed``, the final robust
        ``cost`` and, for a metallic choice, ``cost_by_metallic`` (stored as fit.json's
        ``details``).
    """

    model_name: str
    requested_model: str
    model: BrdfModel
    wavelengths_nm: np.ndarray
    rmse: np.ndarray
    r2: np.ndarray
    rmse_overall: float
    r2_overall: float
    median_relative_error: float
    cells_used: int
    samples_used: int
    fallback: bool = False
    reason: str = ""
    weights: str = "sem"
    loss: str = "soft_l1"
    f_scale: float = 1.0
    angles: str = "cell_centre"
    n_evaluations: int = 0
    extra: Mapping[str, Any] = field(default_factory=dict)

    @property
    def shape_parameters(self) -> dict[str, float]:
        """The fitted scalar parameters (roughness ..., k ...), without the albedo."""
        d = self.model.to_dict()
        return {k: v for k, v in d.items() if k not in ("type", "albedo")}

    def quality(self) -> dict:
        """The JSON-ready quality summary (the ``fits`` entry of summary.json)."""
        return {
            "model": self.model_name,
            "requested_model": self.requested_model,
            "rmse": _finite_or_none(self.rmse_overall),
            "r2": _finite_or_none(self.r2_overall),
            "median_relative_error": _finite_or_none(self.median_relative_error),
            "cells": int(self.cells_used),
            "samples": int(self.samples_used),
            "fallback": bool(self.fallback),
            "reason": self.reason,
            **{k: float(v) for k, v in self.shape_parameters.items()},
        }

    def to_dict(self) -> dict:
        """JSON-ready dict of everything (the per-model entry of fit.json)."""
        return {
            "model_name": self.model_name,
            "requested_model": self.requested_model,
            "model": self.model.to_dict(),
            "wavelengths_nm": [float(x) for x in self.wavelengths_nm],
            "rmse": [_finite_or_none(x) for x in self.rmse],
            "r2": [_finite_or_none(x) for x in self.r2],
            "rmse_overall": _finite_or_none(self.rmse_overall),
            "r2_overall": _finite_or_none(self.r2_overall),
            "median_relative_error": _finite_or_none(self.median_relative_error),
            "cells_used": int(self.cells_used),
            "samples_used": int(self.samples_used),
            "fallback": bool(self.fallback),
            "reason": self.reason,
            "weights": self.weights,
            "loss": self.loss,
            "f_scale": float(self.f_scale),
            "angles": self.angles,
            "n_evaluations": int(self.n_evaluations),
            "details": json_ready(dict(self.extra)),
            "units": {"rmse": "1/sr", "brdf": "1/sr"},
        }


def _finite_or_none(x) -> float | None:
    v = float(x)
    return v if math.isfinite(v) else None


def _nan_if_none(x) -> float:
    return float("nan") if x is None else float(x)


# --------------------------------------------------------------------------------------------
# Geometry


def _local_direction(theta_deg: np.ndarray, phi_deg: np.ndarray) -> np.ndarray:
    t = np.radians(theta_deg)
    p = np.radians(phi_deg)
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1)


def cell_geometry(table: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """Local-frame angles of every cell of a BRDF table.

    Parameters
    ----------
    table : mapping
        As returned by :func:`core.results.read_material_brdf`.

    Returns
    -------
    theta_i_deg, theta_o_deg, phi_o_deg : numpy.ndarray (I, T, P)
        The centre of the cell's theta_i range and of its theta_o and phi_o bins, replaced by
        the table's mean sample angles (``theta_i_mean_deg`` ...) where it has finite ones.
    angles : str
        ``"cell_mean"`` if any mean angle was used, else ``"cell_centre"``.
    """
    edges = [np.asarray(table[k], dtype=np.float64)
             for k in ("theta_i_edges_deg", "theta_o_edges_deg", "phi_o_edges_deg")]
    centres = [0.5 * (e[:-1] + e[1:]) for e in edges]
    grids = list(np.meshgrid(*centres, indexing="ij"))
    angles = "cell_centre"
    for k, key in enumerate(("theta_i_mean_deg", "theta_o_mean_deg", "phi_o_mean_deg")):
        if key in table and table[key] is not None:
            mean = np.asarray(table[key], dtype=np.float64)
            if mean.shape != grids[k].shape:
                raise ValueError(f"{key} has shape {mean.shape}, the grid is {grids[k].shape}")
            ok = np.isfinite(mean)
            if ok.any():
                grids[k] = np.where(ok, mean, grids[k])
                angles = "cell_mean"
    return grids[0], grids[1], grids[2], angles


# --------------------------------------------------------------------------------------------
# Robust loss functions (scipy.optimize.least_squares' definitions, rho of z = r**2)


def _rho(loss: str, z: np.ndarray) -> np.ndarray:
    if loss == "linear":
        return z
    if loss == "soft_l1":
        return 2.0 * (np.sqrt(1.0 + z) - 1.0)
    if loss == "huber":
        return np.where(z <= 1.0, z, 2.0 * np.sqrt(z) - 1.0)
    if loss == "cauchy":
        return np.log1p(z)
    return np.arctan(z)  # arctan


def _rho_prime(loss: str, z: np.ndarray) -> np.ndarray:
    """d rho / d z: the weight of a residual in iteratively reweighted least squares."""
    if loss == "linear":
        return np.ones_like(z)
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z)
    if loss == "huber":
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    if loss == "cauchy":
        return 1.0 / (1.0 + z)
    return 1.0 / (1.0 + z * z)  # arctan


def _rho_second(loss: str, z: np.ndarray) -> np.ndarray:
    if loss == "linear":
        return np.zeros_like(z)
    if loss == "soft_l1":
        return -0.5 / (1.0 + z) ** 1.5
    if loss == "huber":
        return np.where(z <= 1.0, 0.0, -0.5 / np.maximum(z, 1.0) ** 1.5)
    if loss == "cauchy":
        return -1.0 / (1.0 + z) ** 2
    return -2.0 * z / (1.0 + z * z) ** 2  # arctan


def _partly_robust_loss(loss: str, n_robust: int):
    """A ``least_squares`` loss callable: ``loss`` on the first ``n_robust`` residuals (the
    data), plain squares on the rest (the priors, which must not be down-weighted)."""

    def rho(z: np.ndarray) -> np.ndarray:
        out = np.empty((3, z.size))
        data = z[:n_robust]
        out[0, :n_robust] = _rho(loss, data)
        out[1, :n_robust] = _rho_prime(loss, data)
        out[2, :n_robust] = _rho_second(loss, data)
        out[0, n_robust:] = z[n_robust:]
        out[1, n_robust:] = 1.0
        out[2, n_robust:] = 0.0
        return out

    return rho


# --------------------------------------------------------------------------------------------
# The separable least-squares problem


@dataclass(frozen=True, eq=False)
class _Problem:
    """The cells of one fit: directions, data, residual weights, loss."""

    model_name: str
    w_i: np.ndarray      # (N, 3) local frame
    w_o: np.ndarray      # (N, 3)
    n: np.ndarray        # (3,)
    y: np.ndarray        # (N, B) measured mean BRDF, 1/sr
    w: np.ndarray        # (N, B) residual weights (residual = w * (model - y))
    loss: str
    f_scale: float
    albedo_max: float
    irls_iterations: int
    prior: tuple[tuple[str, float, float], ...] = ()  # (parameter, centre, width)
    prior_scale: float = 0.0  # weighted-residual size of one prior width

    def basis(self, shape: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray]:
        """``c0, c1`` (N,) such that the model is ``c0 + albedo_b c1`` in every band.

        Evaluated through :mod:`.brdf_models` with a two-band albedo (0, 1), so the fit uses
        exactly the physics the renderer and the truth use.
        """
        cls = MODELS[self.model_name]
        model = cls(albedo=np.array([0.0, 1.0]), **shape)
        f = model.evaluate(self.w_i, self.w_o, self.n)
        return f[:, 0], f[:, 1] - f[:, 0]

    def albedo(self, c0: np.ndarray, c1: np.ndarray) -> np.ndarray:
        """Robust best albedo per band for a fixed basis (closed form, reweighted).

        Per band, ``min_a sum_c rho((w (c0 + a c1 - y) / f_scale)**2)`` by iteratively
        reweighted least squares (the weight of a residual is ``rho'``), each step the
        closed-form weighted regression through the origin of ``y - c0`` on ``c1``, clipped to
        the albedo bounds (the exact constrained minimum of a one-parameter quadratic).
        """
        target = self.y - c0[:, None]
        w2 = self.w * self.w
        w2t = w2 * target
        c1sq = c1 * c1
        with np.errstate(invalid="ignore", divide="ignore"):
            den = w2.T @ c1sq
            a = np.clip(np.where(den > 0, (w2t.T @ c1) / den, 0.0), 0.0, self.albedo_max)
            if self.loss == "linear":
                return a
            inv_f = 1.0 / self.f_scale
            for _ in range(self.irls_iterations):
                r = self.w * (c1[:, None] * a[None, :] - target)
                r *= inv_f
                omega = _rho_prime(self.loss, r * r)
                den = (omega * w2).T @ c1sq
                a_new = np.clip(np.where(den > 0, ((omega * w2t).T @ c1) / den, 0.0),
                                0.0, self.albedo_max)
                step = float(np.max(np.abs(a_new - a)))
                a = a_new
                if step <= 1e-9 * max(float(np.max(a)), 1e-12):
                    break
        return a

    def data_residuals(self, shape: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray]:
        """Weighted residuals (N, B) at the shape's best albedo, and that albedo (B,)."""
        c0, c1 = self.basis(shape)
        a = self.albedo(c0, c1)
        pred = c0[:, None] + c1[:, None] * a[None, :]
        return self.w * (pred - self.y), a

    def residuals(self, shape: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray]:
        """The residual vector of the outer search: the data residuals, then one residual
        per prior, ``prior_scale (value - centre) / width``; and the albedo (B,)."""
        r, a = self.data_residuals(shape)
        extra = [self.prior_scale * (shape[name] - centre) / width
                 for name, centre, width in self.prior if name in shape]
        return np.concatenate([r.ravel(), np.asarray(extra, dtype=np.float64)]), a

    @property
    def n_data(self) -> int:
        return int(self.y.size)

    def cost(self, r: np.ndarray) -> float:
        """``least_squares``' cost of a residual vector: ``0.5 sum f_scale**2 rho((r /
        f_scale)**2)`` over the data residuals plus ``0.5 sum r**2`` over the priors."""
        r = np.asarray(r).ravel()
        z = (r[:self.n_data] / self.f_scale) ** 2
        return float(0.5 * self.f_scale ** 2 * np.sum(_rho(self.loss, z))
                     + 0.5 * np.sum(r[self.n_data:] ** 2))

    def least_squares_loss(self):
        """The ``loss`` argument of ``least_squares`` matching :meth:`cost`."""
        if not self.prior or self.loss == "linear":
            return self.loss
        return _partly_robust_loss(self.loss, self.n_data)


def _fit_shape(problem: _Problem, free: Sequence[tuple[str, float, float, tuple[float, ...]]],
               fixed: Mapping[str, float], n_starts: int,
               extra_starts: Sequence[Mapping[str, float]] = ()) -> tuple[dict, np.ndarray, int]:
    """Grid search then ``least_squares`` refinement of the free shape parameters, from the
    ``n_starts`` best grid points and from ``extra_starts``; the lowest cost wins."""
    names = [p[0] for p in free]
    calls = [0]

    def shape_of(x) -> dict:
        return {**fixed, **{k: float(v) for k, v in zip(names, x)}}

    def evaluate(x) -> tuple[np.ndarray, np.ndarray]:
        calls[0] += 1
        return problem.residuals(shape_of(x))

    if not free:
        _, a = evaluate(())
        return dict(fixed), a, calls[0]

    grids = np.meshgrid(*[np.asarray(p[3], dtype=np.float64) for p in free], indexing="ij")
    candidates = np.stack([g.ravel() for g in grids], axis=-1)
    costs = np.array([problem.cost(evaluate(x)[0]) for x in candidates])
    order = np.argsort(costs, kind="stable")[:max(1, n_starts)]
    starts = [candidates[j] for j in order] + [np.array([st[k] for k in names])
                                               for st in extra_starts]
    lo = np.array([p[1] for p in free])
    hi = np.array([p[2] for p in free])
    best_x, best_cost = candidates[order[0]], costs[order[0]]
    for start in starts:
        x0 = np.clip(start, lo + 1e-9, hi - 1e-9)
        sol = least_squares(lambda x: evaluate(x)[0], x0, bounds=(lo, hi),
                            loss=problem.least_squares_loss(), f_scale=problem.f_scale,
                            method="trf",
                            x_scale=hi - lo, diff_step=1e-4, xtol=1e-8, ftol=1e-10, gtol=1e-10,
                            max_nfev=100)
        c = problem.cost(evaluate(sol.x)[0])
        if c < best_cost:
            best_x, best_cost = sol.x, c
    shape = shape_of(best_x)
    _, a = evaluate(best_x)
    return shape, a, calls[0]


# --------------------------------------------------------------------------------------------
# Quality measures


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    """The smallest value at which the cumulative weight reaches half the total (NaN if empty)."""
    if values.size == 0:
        return float("nan")
    order = np.argsort(values, kind="stable")
    cumulative = np.cumsum(np.asarray(weights, dtype=np.float64)[order])
    return float(values[order][np.searchsorted(cumulative, 0.5 * cumulative[-1])])


def _quality(pred: np.ndarray, y: np.ndarray, count: np.ndarray) -> dict:
    wts = count.astype(np.float64)[:, None]
    total = float(wts.sum())
    res = pred - y
    ss_res = np.sum(wts * res * res, axis=0)
    band_mean = np.sum(wts * y, axis=0) / total
    ss_tot = np.sum(wts * (y - band_mean) ** 2, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        r2 = np.where(ss_tot > 0, 1.0 - ss_res / ss_tot, np.nan)
        r2_all = 1.0 - ss_res.sum() / ss_tot.sum() if ss_tot.sum() > 0 else float("nan")
        rel = np.linalg.norm(res, axis=1) / np.linalg.norm(y, axis=1)
    ok = np.isfinite(rel)
    return {
        "rmse": np.sqrt(ss_res / total),
        "r2": r2,
        "rmse_overall": float(np.sqrt(ss_res.sum() / (total * y.shape[1]))),
        "r2_overall": float(r2_all),
        "median_relative_error": _weighted_median(rel[ok], count[ok]),
    }


# --------------------------------------------------------------------------------------------
# Public API


def _check_table(table: Mapping[str, Any], source) -> None:
    missing = [k for k in ("wavelengths_nm", "theta_i_edges_deg", "theta_o_edges_deg",
                           "phi_o_edges_deg", "count", "mean") if k not in table]
    if missing:
        raise InputError(source, f"is not a BRDF table: missing {', '.join(missing)}")
    shape = tuple(len(table[k]) - 1 for k in ("theta_i_edges_deg", "theta_o_edges_deg",
                                              "phi_o_edges_deg"))
    count = np.asarray(table["count"])
    mean = np.asarray(table["mean"])
    bands = len(np.asarray(table["wavelengths_nm"]).reshape(-1))
    if count.shape != shape or mean.shape != shape + (bands,):
        raise InputError(source, f"BRDF table arrays do not match its grid {shape} x {bands} "
                                 f"bands (count {count.shape}, mean {mean.shape})")


def _fallback(requested: str, wl: np.ndarray, count: np.ndarray, mean: np.ndarray, reason: str,
              angles: str, extra: dict) -> FitResult:
    """Lambertian of the count-weighted mean albedo over every cell with samples."""
    have = (count > 0) & np.all(np.isfinite(mean), axis=-1)
    c = count[have].astype(np.float64)
    y = mean[have]
    albedo = np.pi * (c[:, None] * y).sum(axis=0) / c.sum()
    q = _quality(np.broadcast_to(albedo / np.pi, y.shape), y, c)
    return FitResult(model_name="lambertian", requested_model=requested, model=Lambertian(albedo),
                     wavelengths_nm=wl, rmse=q["rmse"], r2=q["r2"],
                     rmse_overall=q["rmse_overall"], r2_overall=q["r2_overall"],
                     median_relative_error=q["median_relative_error"],
                     cells_used=int(have.sum()), samples_used=int(c.sum()), fallback=True,
                     reason=reason, weights="count", loss="linear", f_scale=float("nan"),
                     angles=angles, n_evaluations=0, extra=extra)


def _residual_weights(weights: str, c: np.ndarray, y: np.ndarray, s: np.ndarray,
                      std_floor: float) -> np.ndarray:
    """Residual weights (N, B): residual = weight * (model - measured)."""
    if weights == "sem":
        s_eff = np.maximum(np.nan_to_num(s, nan=0.0), std_floor * np.abs(y))
        s_eff = np.where(s_eff > 0, s_eff, np.finfo(np.float64).tiny)
        return np.sqrt(c)[:, None] / s_eff
    # Relative residuals: divided by the band's count-weighted mean BRDF, so every band
    # weighs alike in the shared shape parameters.
    band_scale = np.sum(c[:, None] * np.abs(y), axis=0) / c.sum()
    band_scale = np.where(band_scale > 0, band_scale, 1.0)
    per_cell = np.sqrt(c)[:, None] if weights == "count" else np.ones((c.size, 1))
    return per_cell / band_scale[None, :]


def fit_material(brdf_table: Mapping[str, Any] | str | os.PathLike, model: str = "diffuse_ggx",
                 *, min_cell_samples: int = 3, loss: str = "soft_l1", f_scale: float | None = None,
                 outlier_threshold: float = 2.0,
                 weights: str = "sem", std_floor: float = 0.02, min_cells: int = DEFAULT_MIN_CELLS,
                 layer: str = "mean", fixed: Mapping[str, float] | None = None,
                 metallic: str = "binary", f0_prior: tuple[float, float] | None = (0.04, 0.02),
                 n_starts: int = 2, irls_iterations: int = 15,
                 source: str | os.PathLike | None = None) -> FitResult:
    """Fit an analytic BRDF model to one material's measured table.

    Parameters
    ----------
    brdf_table : mapping or path
        The table as read by :func:`core.results.read_material_brdf` (or a path it reads).
    model : {"diffuse_ggx", "rpv", "lambertian"}
        The model family.
    min_cell_samples : int
        Cells with fewer samples are left out of the fit.
    loss : {"soft_l1", "linear", "huber", "cauchy", "arctan"}
        Robust loss of :func:`scipy.optimize.least_squares`, used by the shape search and the
        inner albedo solve alike.
    f_scale : float, optional
        Residual size (in weighted units: standard errors for ``weights="sem"``, relative
        error times sqrt(count) for ``"count"``, relative error for ``"uniform"``) beyond which
        the robust loss treats a residual as an outlier. Default: ``outlier_threshold`` times
        a robust sigma (1.4826 x the median absolute residual) of a plain least-squares fit.
    outlier_threshold : float
        Multiple of that robust sigma used as ``f_scale`` when it is not given.
    weights : {"sem", "count", "uniform"}
        Residual weighting (module docstring).
    std_floor : float
        For ``"sem"``: a cell's std is taken as at least ``std_floor`` times its mean BRDF (a
        cell of 3 near-identical samples would otherwise weigh without bound).
    min_cells : int
        Fewer usable cells than this gives the Lambertian fallback (12 by default: four times
        the three shape parameters).
    layer : {"mean", "trimmed_mean"}
        Which cell mean to fit (``trimmed_mean`` with ``trimmed_std`` and ``trimmed_count``).
    fixed : mapping, optional
        Shape parameters held at a given value, e.g. ``{"metallic": 0.0}``.
    metallic : {"binary", "continuous"}
        For ``diffuse_ggx``: fit a dielectric (metallic 0) and a metal (metallic 1) and keep
        the better (default; Principled materials are one or the other, and a partly metallic
        fit mostly trades specular_f0 against the diffuse lobe where the table lacks the
        mirror lobe), or search metallic in [0, 1].
    f0_prior : (centre, width) or None
        For a dielectric ``diffuse_ggx``: a Gaussian prior on specular_f0 (default 0.04 +-
        0.02, IOR 1.5, Blender's default), weighted like one cell of data; it settles f0 only
        when the cells cannot (the f0 / roughness trade-off away from the mirror lobe). None:
        no prior.
    n_starts : int
        Best grid points refined with ``least_squares``.
    irls_iterations : int
        Reweighting iterations of the robust albedo solve.
    source : path, optional
        Named in error messages.

    Returns
    -------
    FitResult

    Raises
    ------
    InputError
        Not a BRDF table, unknown model, loss or weights, or a table without any sample.
    """
    if isinstance(brdf_table, (str, os.PathLike)):
        from .results import read_material_brdf

        source = brdf_table if source is None else source
        brdf_table = read_material_brdf(brdf_table)
    if model not in MODELS:
        raise InputError(source, f"unknown BRDF model {model!r} (expected one of "
                                 f"{', '.join(MODEL_NAMES)})")
    if loss not in _LOSSES:
        raise InputError(source, f"unknown loss {loss!r} (expected one of {', '.join(_LOSSES)})")
    if weights not in _WEIGHTS:
        raise InputError(source, f"unknown weights {weights!r} (expected one of "
                                 f"{', '.join(_WEIGHTS)})")
    if layer not in ("mean", "trimmed_mean"):
        raise InputError(source, f"unknown layer {layer!r} (expected mean or trimmed_mean)")
    if metallic not in ("binary", "continuous"):
        raise InputError(source, f"unknown metallic search {metallic!r} (expected binary or "
                                 "continuous)")
    _check_table(brdf_table, source)
    if layer == "trimmed_mean" and "trimmed_mean" not in brdf_table:
        raise InputError(source, "has no trimmed_mean layer to fit")
    cls = MODELS[model]
    params = tuple((p.name, p.lower, p.upper, p.starts) for p in cls.shape_parameters)
    fixed = {k: float(v) for k, v in (fixed or {}).items()}
    unknown = sorted(set(fixed) - {p[0] for p in params})
    if unknown:
        raise InputError(source, f"{model} has no parameter {', '.join(unknown)} to fix")

    trimmed = layer == "trimmed_mean"
    wl = np.asarray(brdf_table["wavelengths_nm"], dtype=np.float64).reshape(-1)
    count_key = "trimmed_count" if trimmed and "trimmed_count" in brdf_table else "count"
    std_key = "trimmed_std" if trimmed else "std"
    count = np.asarray(brdf_table[count_key], dtype=np.int64)
    mean = np.asarray(brdf_table[layer], dtype=np.float64)
    std = (np.asarray(brdf_table[std_key], dtype=np.float64) if std_key in brdf_table
           else np.full(mean.shape, np.nan))
    theta_i, theta_o, phi_o, angles = cell_geometry(brdf_table)
    extra = {"min_cell_samples": int(min_cell_samples), "min_cells": int(min_cells),
             "layer": layer, "fixed": fixed}

    finite = np.all(np.isfinite(mean), axis=-1)
    if not np.any((count > 0) & finite):
        raise InputError(source, "the BRDF table has no samples; nothing to fit")
    use = (count >= max(1, int(min_cell_samples))) & finite
    n_use = int(use.sum())
    free = [p for p in params if p[0] not in fixed]
    needed = min_cells if free else 1
    if n_use < needed:
        reason = (f"only {n_use} cells have >= {min_cell_samples} samples and a {model} fit "
                  f"needs {needed}; fell back to a Lambertian of the count-weighted mean albedo")
        return _fallback(model, wl, count, mean, reason, angles, extra)

    c = count[use].astype(np.float64)
    y = mean[use]
    w_i = _local_direction(theta_i[use], np.zeros(n_use))
    w_o = _local_direction(theta_o[use], phi_o[use])
    problem = _Problem(model_name=model, w_i=w_i, w_o=w_o, n=np.array([0.0, 0.0, 1.0]), y=y,
                       w=_residual_weights(weights, c, y, std[use], std_floor), loss="linear",
                       f_scale=1.0, albedo_max=cls.albedo_max,
                       irls_iterations=int(irls_iterations))
    # The candidate families (the model's fit_variants: for diffuse_ggx with metallic free
    # and metallic="binary", a dielectric and a metal); the lower robust cost wins.
    variants = cls.fit_variants(fixed, metallic)
    evaluations = 0
    starts: list[list[dict]] = [[] for _ in variants]
    prior = ()
    if cls.prior_parameter is not None and cls.prior_parameter not in fixed \
            and f0_prior is not None:
        prior = ((cls.prior_parameter, float(f0_prior[0]), float(f0_prior[1])),)
    sigma = None if f_scale is None else float(f_scale) / outlier_threshold
    if sigma is None and (loss != "linear" or prior):
        # Robust scale from a plain least-squares fit: 1.4826 times the median absolute
        # weighted residual estimates a Gaussian sigma, and residuals beyond
        # outlier_threshold sigma count as outliers. It adapts to the misfit every real table
        # has (cell-centre geometry, normal errors) which a fixed scale in standard errors
        # would treat as outliers, down-weighting the best-sampled cells. One scale for all
        # variants (the smallest), so that their costs compare.
        sigmas = []
        for v, fx in enumerate(variants):
            free_v = [p for p in params if p[0] not in fx]
            shape0, _, n_eval = _fit_shape(problem, free_v, fx, 1)
            evaluations += n_eval
            r0, _ = problem.data_residuals(shape0)
            sigmas.append(1.4826 * float(np.median(np.abs(r0))))
            starts[v].append(shape0)
        sigma = min(sigmas)
    f_scale = 1.0 if sigma is None or not sigma > 0 else outlier_threshold * sigma
    if loss != "linear" or prior:
        # The prior on specular_f0 is a Gaussian of the given width: one width away costs as
        # much as every band of one cell one sigma off (the bands of a cell are strongly
        # correlated: about one independent observation per cell), so it decides only
        # where the cells do not (no sample near the mirror lobe).
        problem = replace(problem, loss=loss, f_scale=f_scale, prior=prior,
                          prior_scale=(sigma or 0.0) * np.sqrt(y.shape[1]))
    best = None
    variant_costs = []
    for v, fx in enumerate(variants):
        free_v = [p for p in params if p[0] not in fx]
        shape_v, albedo_v, n_eval = _fit_shape(problem, free_v, fx, n_starts, starts[v])
        evaluations += n_eval
        cost_v = problem.cost(problem.residuals(shape_v)[0])
        variant_costs.append(cost_v)
        if best is None or cost_v < best[0]:
            best = (cost_v, shape_v, albedo_v)
    cost, shape, albedo = best
    extra["cost"] = cost
    if len(variants) > 1:
        extra[f"cost_by_{cls.choice_parameter}"] = {str(fx[cls.choice_parameter]): cv
                                                   for fx, cv in zip(variants, variant_costs)}
    fitted = cls(albedo=albedo, **shape)
    q = _quality(fitted.evaluate(w_i, w_o, problem.n), y, c)
    return FitResult(model_name=model, requested_model=model, model=fitted, wavelengths_nm=wl,
                     rmse=q["rmse"], r2=q["r2"], rmse_overall=q["rmse_overall"],
                     r2_overall=q["r2_overall"], median_relative_error=q["median_relative_error"],
                     cells_used=n_use, samples_used=int(c.sum()), fallback=False, reason="",
                     weights=weights, loss=loss, f_scale=f_scale, angles=angles,
                     n_evaluations=evaluations, extra=extra)


# --------------------------------------------------------------------------------------------
# A results folder: fit every material, write and read fit.json


def _preferred(fits: Mapping[str, FitResult]) -> str | None:
    """The model with the lowest median relative error against the measured cells (ties:
    the first in order); fallbacks only when nothing else was fitted."""
    ranked = [(f.fallback, _sort_key(f.median_relative_error), k)
              for k, (name, f) in enumerate(fits.items())]
    if not ranked:
        return None
    return list(fits)[min(ranked)[2]]


def _sort_key(x: float) -> float:
    return float(x) if math.isfinite(float(x)) else math.inf


def fit_results_dir(results_dir: str | os.PathLike,
                    models: str | Sequence[str] = ("diffuse_ggx", "rpv"), *,
                    materials: Iterable[str] | None = None,
                    **fit_kwargs) -> dict[str, dict[str, FitResult]]:
    """Fit every material of a results folder.

    Parameters
    ----------
    results_dir : path
        A results folder (``spectral-brdf run``); its layout is checked.
    models : str or sequence of str
        Model names (:data:`MODEL_NAMES`) fitted to every material.
    materials : iterable of str, optional
        Slugs to fit (default: every material of summary.json).
    **fit_kwargs
        Passed to :func:`fit_material` (``min_cell_samples``, ``loss``, ``weights`` ...).

    Returns
    -------
    dict
        ``{slug: {model name: FitResult}}`` in survey order. A material without any sample
        maps to an empty dict (nothing can be fitted).
    """
    from .results import MATERIALS_DIR, read_material_brdf, read_summary

    root = Path(os.fspath(results_dir))
    summary = read_summary(root)
    names = [models] if isinstance(models, str) else list(models)
    for name in names:
        if name not in MODELS:
            raise InputError(None, f"unknown BRDF model {name!r} (expected one of "
                                   f"{', '.join(MODEL_NAMES)})")
    slugs = [m["slug"] for m in summary.get("materials") or []]
    if materials is not None:
        wanted = list(materials)
        missing = [s for s in wanted if s not in slugs]
        if missing:
            raise InputError(root, f"has no material {', '.join(missing)} "
                                   f"(materials: {', '.join(slugs)})")
        slugs = [s for s in slugs if s in wanted]
    out: dict[str, dict[str, FitResult]] = {}
    for slug in slugs:
        path = root / MATERIALS_DIR / slug
        table = read_material_brdf(path)
        count = np.asarray(table["count"])
        if count.sum() == 0:
            out[slug] = {}
            continue
        out[slug] = {name: fit_material(table, name, source=path / "brdf.npz", **fit_kwargs)
                     for name in names}
    return out


def _write_json_atomic(path: Path, obj: Any) -> None:
    text = json.dumps(json_ready(obj), indent=1, allow_nan=False) + "\n"
    replace_atomically(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def write_fits(results_dir: str | os.PathLike, fits: Mapping[str, Mapping[str, FitResult]], *,
               update_summary: bool = True) -> dict:
    """Write ``materials/<slug>/fit.json`` for every fitted material, atomically.

    Parameters
    ----------
    results_dir : path
        The results folder the fits came from.
    fits : mapping
        ``{slug: {model name: FitResult}}`` as returned by :func:`fit_results_dir`.
    update_summary : bool
        Also store the returned section as ``summary.json["fits"]`` (rewritten atomically;
        RESULTS.md allows extra keys).

    Returns
    -------
    dict
        The ``fits`` section of summary.json: ``{"fit_version", "models", "materials":
        {slug: {"file", "preferred", "models": {name: FitResult.quality()}}}}``; a material
        without samples has ``"file": None`` and a ``reason``.
    """
    from .results import MATERIALS_DIR, SUMMARY_NAME, check_results_layout

    root = Path(os.fspath(results_dir))
    check_results_layout(root)
    summary = json.loads((root / SUMMARY_NAME).read_text(encoding="utf-8"))
    names_by_slug = {m.get("slug"): m.get("name") for m in summary.get("materials") or []}
    section: dict[str, Any] = {"fit_version": FIT_VERSION, "models": [], "materials": {}}
    for slug, by_model in fits.items():
        if slug not in names_by_slug:
            raise InputError(root, f"has no material {slug!r} to write a fit for")
        for name in by_model:
            if name not in section["models"]:
                section["models"].append(name)
        if not by_model:
            section["materials"][slug] = {"file": None, "preferred": None, "models": {},
                                          "reason": "no samples"}
            continue
        preferred = _preferred(by_model)
        rel = f"{MATERIALS_DIR}/{slug}/{FIT_JSON}"
        _write_json_atomic(root / rel, {
            "fit_version": FIT_VERSION,
            "material": {"name": names_by_slug[slug], "slug": slug},
            "preferred": preferred,
            "fits": {name: f.to_dict() for name, f in by_model.items()},
        })
        section["materials"][slug] = {"file": rel, "preferred": preferred,
                                      "models": {name: f.quality() for name, f in by_model.items()}}
    if update_summary:
        summary["fits"] = section
        _write_json_atomic(root / SUMMARY_NAME, summary)
    return section


def _fit_from_dict(d: Mapping[str, Any], source: Path) -> FitResult:
    try:
        model = model_from_dict(d["model"], source=source)
        return FitResult(
            model_name=str(d["model_name"]), requested_model=str(d["requested_model"]),
            model=model,
            wavelengths_nm=np.asarray(d["wavelengths_nm"], dtype=np.float64),
            rmse=np.array([_nan_if_none(x) for x in d["rmse"]]),
            r2=np.array([_nan_if_none(x) for x in d["r2"]]),
            rmse_overall=_nan_if_none(d["rmse_overall"]),
            r2_overall=_nan_if_none(d["r2_overall"]),
            median_relative_error=_nan_if_none(d["median_relative_error"]),
            cells_used=int(d["cells_used"]), samples_used=int(d["samples_used"]),
            fallback=bool(d["fallback"]), reason=str(d["reason"]), weights=str(d["weights"]),
            loss=str(d["loss"]), f_scale=_nan_if_none(d["f_scale"]), angles=str(d["angles"]),
            n_evaluations=int(d["n_evaluations"]), extra=dict(d.get("details") or {}))
    except KeyError as exc:
        raise InputError(source, f"is not a fit.json of this version: missing {exc.args[0]}") from None
    except (TypeError, ValueError) as exc:
        raise InputError(source, f"has an invalid fit entry ({exc})") from None


def read_fits(path: str | os.PathLike) -> dict[str, FitResult]:
    """Every fit of a ``fit.json`` (or of a ``materials/<slug>`` folder): ``{model: FitResult}``."""
    p = Path(os.fspath(path))
    if p.is_dir():
        p = p / FIT_JSON
    if not p.is_file():
        raise InputError(p, "does not exist")
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(p, f"is not valid JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("fits"), dict):
        raise InputError(p, "is not a fit.json (no fits table)")
    version = data.get("fit_version")
    if version != FIT_VERSION:
        raise InputError(p, f"has fit_version {version!r}; this version reads {FIT_VERSION}")
    return {name: _fit_from_dict(d, p) for name, d in data["fits"].items()}


def read_fit(path: str | os.PathLike, model: str | None = None) -> FitResult:
    """One fit of a ``fit.json`` (or of a ``materials/<slug>`` folder).

    Parameters
    ----------
    path : path
    model : str, optional
        The model name; default the file's ``preferred`` fit.
    """
    p = Path(os.fspath(path))
    fits = read_fits(p)
    if model is None:
        if p.is_dir():
            p = p / FIT_JSON
        model = json.loads(p.read_text(encoding="utf-8")).get("preferred")
        if model not in fits:
            raise InputError(p, f"preferred fit {model!r} is not among its fits")
    if model not in fits:
        raise InputError(p, f"has no {model} fit (fits: {', '.join(fits)})")
    return fits[model]
