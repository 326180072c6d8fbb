# SPDX-License-Identifier: GPL-3.0-or-later
"""The ground truth of a synthetic survey (docs/SYNTHETIC.md), read chunk by chunk like the
swaths, and the per-sample comparison the pipeline's validation reduces (:mod:`.validation`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import binning, validation
from .brdf_models import model_from_dict
from .errors import InputError
from .io.cube import open_cube
from .io.truth import load_truth


@dataclass
class Truth:
    """A synthetic survey's ``truth.json`` (docs/SYNTHETIC.md): the true BRDF model of every
    label and the truth rasters of every swath."""

    models: dict  # label -> BrdfModel
    swaths: dict  # swath name -> dict of paths

    @classmethod
    def load(cls, path: Path) -> "Truth":
        doc = load_truth(path, check_rasters=False)  # schema checked: core/io/truth.py
        base = Path(path).parent
        models = {int(m["label"]): model_from_dict(m["model"], source=str(path))
                  for m in doc.get("materials", [])}
        swaths = {s["name"]: {k: base / v for k, v in s.items()
                              if k in ("labels", "normals", "geometry")}
                  for s in doc.get("swaths", [])}
        return cls(models=models, swaths=swaths)

    def open_swath(self, swath_name: str, shape) -> "TruthSwath | None":
        entry = self.swaths.get(swath_name)
        if entry is None:
            return None
        cubes = {k: open_cube(entry[k]) for k in ("labels", "normals", "geometry")}
        for k, c in cubes.items():
            if (c.lines, c.samples) != tuple(shape):
                raise InputError(c.path, f"truth raster is {c.lines} x {c.samples}, the swath "
                                         f"{shape[0]} x {shape[1]}")
        return TruthSwath(cubes["labels"], cubes["normals"], cubes["geometry"])


@dataclass
class TruthSwath:
    """The truth rasters of one swath, read chunk by chunk like the swath."""

    labels: object
    normals: object
    geometry: object

    def rows(self, row0: int, row1: int, half: int):
        """Labels (int64), true normals, geometry and the planar mask of rows row0:row1."""
        lines = self.labels.lines
        labels = np.nan_to_num(self.labels.read_rows(row0, row1)[..., 0]).astype(np.int64)
        geom = self.geometry.read_rows(row0, row1)
        h0, h1 = max(0, row0 - half), min(lines, row1 + half)
        n_win = self.normals.read_rows(h0, h1)
        # Edge rows are replicated only at the ends of the raster, so the mask of a row does
        # not depend on the chunking.
        n_win = np.pad(n_win, ((half - (row0 - h0), half - (h1 - row1)), (0, 0), (0, 0)),
                       mode="edge")
        planar = planar_mask(n_win, half)[half:half + (row1 - row0)]
        return labels, n_win[half:half + (row1 - row0)], geom, planar


def planar_mask(n_true: np.ndarray, half: int, tol_deg: float = 0.5) -> np.ndarray:
    """Pixels whose true normal is the same (within tol) over a (2 half + 1)^2 window."""
    cos_tol = math.cos(math.radians(tol_deg))
    rows, cols, _ = n_true.shape
    ok = np.isfinite(n_true).all(axis=2)
    pad = np.pad(n_true, ((half, half), (half, half), (0, 0)), mode="edge")
    for dr in range(-half, half + 1):
        for dc in range(-half, half + 1):
            if dr == 0 and dc == 0:
                continue
            shifted = pad[half + dr:half + dr + rows, half + dc:half + dc + cols]
            ok &= np.einsum("ijk,ijk->ij", shifted, n_true) >= cos_tol
    return ok


def local_vectors(theta_i_deg, theta_o_deg, phi_o_deg):
    """(w_i, w_o, n) in the local frame (z = n, phi_i = 0) of local angles in degrees."""
    theta_i_rad, theta_o_rad, phi_o_rad = (np.radians(np.asarray(a, dtype=np.float64))
                                           for a in (theta_i_deg, theta_o_deg, phi_o_deg))
    w_i = np.stack([np.sin(theta_i_rad), np.zeros_like(theta_i_rad), np.cos(theta_i_rad)],
                   axis=1)
    w_o = np.stack([np.sin(theta_o_rad) * np.cos(phi_o_rad),
                    np.sin(theta_o_rad) * np.sin(phi_o_rad), np.cos(theta_o_rad)], axis=1)
    n = np.zeros_like(w_i)
    n[:, 2] = 1.0
    return w_i, w_o, n


def truth_for_samples(st, truth, truth_rows, rows, cols, n_est, cell, f_meas,
                       band_idx, f_naive=None) -> None:
    """Add one material's samples to its validation accumulators (``st``: the pipeline's
    per-material state): normal errors against the true normals, the true BRDF at the true
    geometry. ``rows`` are relative to the chunk (the rows of ``truth_rows``)."""
    t_labels, t_normals, t_geom, planar = truth_rows
    n_true = t_normals[rows, cols].astype(np.float64)
    err = validation.angle_errors_deg(n_est, n_true)
    st.normal_err_all.add(err)
    st.normal_err_planar.add(err[planar[rows, cols]])
    # The true BRDF of each sample: the model of its *true* material at its true local
    # geometry (the generator's angles, computed from the analytic scene). Samples whose true
    # material is not a listed one have no truth and are left out of both means, so the
    # comparison is over the same samples.
    g = t_geom[rows, cols]
    true_label = t_labels[rows, cols]
    for label in np.unique(true_label):
        model = truth.models.get(int(label))
        sel = true_label == label
        if model is None:
            if st.untrue_acc is None:
                st.untrue_acc = binning.BrdfAccumulator(st.acc.grid, f_meas.shape[1])
            st.untrue_acc.add(cell[sel], f_meas[sel])
            if f_naive is not None:
                if st.naive_untrue_acc is None:
                    st.naive_untrue_acc = binning.BrdfAccumulator(st.acc.grid, f_meas.shape[1])
                st.naive_untrue_acc.add(cell[sel], f_naive[sel])
            continue
        w_i, w_o, z = local_vectors(g[sel, 2], g[sel, 3], g[sel, 4])
        f_true = model.evaluate(w_i, w_o, z)
        if f_true.shape[1] != band_idx.size:
            f_true = f_true[:, band_idx]
        st.truth_acc.add(cell[sel], f_true.astype(np.float64))


# --------------------------------------------------------------------------------------------
# The validation of a run, from the per-material reductions


def paired_mean(st, naive: bool = False) -> np.ndarray:
    """Mean measured BRDF per cell over the samples that have a truth (all used samples but
    those in ``untrue_acc``), so that it pairs with ``truth_acc``; ``naive``: the BRDF
    without the sky correction."""
    acc, untrue = (st.naive_acc, st.naive_untrue_acc) if naive else (st.acc, st.untrue_acc)
    if untrue is None:
        return acc.mean()
    count = acc.count - untrue.count
    total = acc.sum - untrue.sum
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count[..., None] > 0, total / count[..., None], np.nan)


def material_validation(st, brdf) -> dict:
    """summary.json ``materials[].validation`` of one material's state (``brdf``: the
    survey's ``[brdf]`` table, for ``min_cell_samples``)."""
    out = {"normals": st.normal_err_planar.summary()}
    out["normals"]["all_samples"] = st.normal_err_all.summary()
    out["brdf"] = validation.brdf_errors(paired_mean(st), st.truth_acc.mean(),
                                         st.truth_acc.count, min_samples=brdf.min_cell_samples)
    out["brdf_by_theta_i"] = errors_by_theta_i([st], brdf)
    return out


def errors_by_theta_i(states, brdf) -> dict:
    """BRDF error against the truth per theta_i range, with and (where a sky correction ran)
    without the sky correction: ``{"with_sky_correction": [...], "without": [...]}``."""
    def per_range(naive: bool) -> list:
        out = []
        n_ranges = states[0].truth_acc.count.shape[0]
        for i in range(n_ranges):
            means = np.concatenate([paired_mean(st, naive)[i].reshape(-1, st.acc.n_bands)
                                    for st in states])
            truths = np.concatenate([st.truth_acc.mean()[i].reshape(-1, st.acc.n_bands)
                                     for st in states])
            counts = np.concatenate([st.truth_acc.count[i].reshape(-1) for st in states])
            out.append(validation.brdf_errors(means, truths, counts,
                                              min_samples=brdf.min_cell_samples))
        return out

    result = {"theta_i_edges_deg": [float(e) for e in states[0].acc.grid.theta_i_edges_deg],
              "with_sky_correction": per_range(False)}
    if all(st.naive_acc is not None for st in states):
        result["without_sky_correction"] = per_range(True)
    return result


def overall_validation(states, confusion, survey, brdf) -> dict:
    """summary.json ``validation``: segmentation scores from the confusion matrix, normal
    errors and BRDF errors over every material's state."""
    labels = list(range(len(survey.materials) + 1))
    if confusion.sum():
        seg = validation.scores_from_confusion(confusion, labels)
    else:
        seg = {"overall_accuracy": float("nan"), "kappa": float("nan"), "per_class": {}}
    planar, every = validation.AngleHistogram(), validation.AngleHistogram()
    for st in states:
        planar.merge(st.normal_err_planar)
        every.merge(st.normal_err_all)
    normals_v = planar.summary()
    normals_v["all_samples"] = every.summary()
    means = [paired_mean(st) for st in states]
    truths = [st.truth_acc.mean() for st in states]
    counts = [st.truth_acc.count for st in states]
    brdf_v = validation.brdf_errors(np.concatenate([m.reshape(-1, m.shape[-1]) for m in means]),
                                    np.concatenate([m.reshape(-1, m.shape[-1]) for m in truths]),
                                    np.concatenate([c.reshape(-1) for c in counts]),
                                    min_samples=brdf.min_cell_samples)
    brdf_v["min_samples"] = int(brdf.min_cell_samples)
    brdf_v["by_theta_i"] = errors_by_theta_i(states, brdf)
    if all(st.naive_acc is not None for st in states):
        naive = [paired_mean(st, naive=True) for st in states]
        brdf_v["without_sky_correction"] = validation.brdf_errors(
            np.concatenate([m.reshape(-1, m.shape[-1]) for m in naive]),
            np.concatenate([m.reshape(-1, m.shape[-1]) for m in truths]),
            np.concatenate([c.reshape(-1) for c in counts]), min_samples=brdf.min_cell_samples)
    return {"segmentation": {"overall_accuracy": seg["overall_accuracy"], "kappa": seg["kappa"],
                             "mask": "truth sunlit pixels, theta_i < 80 deg",
                             "pixels": int(confusion.sum()),
                             "per_class": seg.get("per_class", {}),
                             "confusion": confusion.tolist()},
            "normals": normals_v, "brdf": brdf_v}
