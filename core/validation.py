# SPDX-License-Identifier: GPL-3.0-or-later
"""Validation metrics against ground truth: segmentation, normals, BRDF cells.

Plain numpy (no scikit-learn). Conventions:

* The confusion matrix has the *truth* on rows and the *prediction* on columns, so the
  producer's accuracy of class k is ``C[k, k] / C[k, :].sum()`` (omission) and the user's
  accuracy ``C[k, k] / C[:, k].sum()`` (commission), as in remote-sensing accuracy assessment.
* Undefined ratios (a class never present, kappa with chance agreement 1) are NaN; the results
  writer turns NaN into JSON ``null``.
"""

from __future__ import annotations

import math

import numpy as np


def _kappa(confusion: np.ndarray) -> tuple[float, float]:
    """Overall accuracy and Cohen's kappa of a square confusion matrix of counts."""
    n = confusion.sum()
    observed = np.trace(confusion) / n
    expected = float(confusion.sum(axis=1) @ confusion.sum(axis=0)) / (n * n)
    kappa = (observed - expected) / (1.0 - expected) if expected < 1.0 else float("nan")
    return float(observed), float(kappa)


def segmentation_scores(true_labels, pred_labels, mask=None, labels=None) -> dict:
    """Accuracy of a label raster against the truth.

    Parameters
    ----------
    true_labels, pred_labels : array_like of int, same shape
        Label rasters (0 = none of the materials, k = material k).
    mask : array_like of bool, optional
        True where pixels are scored (e.g. pixels inside the swath footprint).
    labels : sequence of int, optional
        The classes, in confusion-matrix order. Default: every label found in either raster.

    Returns
    -------
    dict
        ``overall_accuracy``, ``kappa`` (Cohen), ``confusion`` (list of lists, truth rows x
        predicted columns), ``labels`` (the class of each row/column), ``pixels`` (scored),
        ``per_class`` {label: {``producer_accuracy``, ``user_accuracy``, ``overall_accuracy``,
        ``kappa``, ``true_pixels``, ``predicted_pixels``}} where the last-but-two are the
        one-versus-rest (this class or not) scores.
    """
    truth = np.asarray(true_labels)
    pred = np.asarray(pred_labels)
    if truth.shape != pred.shape:
        raise ValueError(f"label rasters differ in shape: {truth.shape} vs {pred.shape}")
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != truth.shape:
            raise ValueError(f"mask shape {mask.shape} differs from the labels' {truth.shape}")
        truth, pred = truth[mask], pred[mask]
    truth, pred = truth.ravel(), pred.ravel()
    if truth.size == 0:
        raise ValueError("no pixels to score")
    if labels is None:
        classes = np.union1d(np.unique(truth), np.unique(pred))
    else:
        classes = np.asarray(labels)
        if np.unique(classes).size != classes.size:
            raise ValueError("labels has repeated classes")
        unknown = np.setdiff1d(np.union1d(truth, pred), classes)
        if unknown.size:
            raise ValueError(f"labels {unknown.tolist()} occur in the rasters but not in labels")
    order = np.argsort(classes, kind="stable")
    sorted_classes = classes[order]
    ti = order[np.searchsorted(sorted_classes, truth)]
    pi = order[np.searchsorted(sorted_classes, pred)]
    k = classes.size
    confusion = np.bincount(ti * k + pi, minlength=k * k).reshape(k, k).astype(np.int64)
    return scores_from_confusion(confusion, classes)


def scores_from_confusion(confusion, labels) -> dict:
    """The scores of :func:`segmentation_scores` from a confusion matrix of counts.

    For callers that accumulate the matrix chunk by chunk (the pipeline), so that the label
    rasters are never held whole.

    Parameters
    ----------
    confusion : (K, K) array_like of int
        Truth on rows, prediction on columns, in the order of ``labels``.
    labels : sequence of int (K,)
        The class of each row/column.

    Returns
    -------
    dict
        As :func:`segmentation_scores`.
    """
    confusion = np.asarray(confusion, dtype=np.int64)
    classes = np.asarray(labels)
    k = classes.size
    if confusion.shape != (k, k):
        raise ValueError(f"confusion {confusion.shape} does not match {k} labels")
    if confusion.sum() == 0:
        raise ValueError("no pixels to score")
    overall, kappa = _kappa(confusion)

    rows, cols = confusion.sum(axis=1), confusion.sum(axis=0)
    n = int(confusion.sum())
    per_class = {}
    with np.errstate(invalid="ignore", divide="ignore"):
        producer = np.diag(confusion) / rows
        user = np.diag(confusion) / cols
    for j, label in enumerate(classes.tolist()):
        tp = int(confusion[j, j])
        binary = np.array([[tp, rows[j] - tp], [cols[j] - tp, n - rows[j] - cols[j] + tp]])
        oa_j, kappa_j = _kappa(binary)
        per_class[int(label)] = {
            "producer_accuracy": float(producer[j]),
            "user_accuracy": float(user[j]),
            "overall_accuracy": oa_j,
            "kappa": kappa_j,
            "true_pixels": int(rows[j]),
            "predicted_pixels": int(cols[j]),
        }
    return {
        "overall_accuracy": overall,
        "kappa": kappa,
        "confusion": confusion.tolist(),
        "labels": [int(c) for c in classes.tolist()],
        "pixels": n,
        "per_class": per_class,
    }


def angle_errors_deg(n_est, n_true, unsigned: bool = False) -> np.ndarray:
    """Angle between estimated and true normals, in degrees.

    Uses ``atan2(|a x b|, a . b)``, accurate at small angles where ``arccos`` is not. Inputs
    need not be unit length; a zero or NaN vector gives NaN.

    Parameters
    ----------
    n_est, n_true : array_like (N, 3) or (3,)
    unsigned : bool
        Treat n and -n as the same axis (error in 0-90 deg).

    Returns
    -------
    numpy.ndarray (N,) float64
    """
    a = np.asarray(n_est, dtype=np.float64)
    b = np.asarray(n_true, dtype=np.float64)
    if a.shape[-1] != 3 or b.shape[-1] != 3:
        raise ValueError("normals must have 3 components on the last axis")
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    dot = np.einsum("...k,...k->...", a, b)
    if unsigned:
        dot = np.abs(dot)
    angle = np.degrees(np.arctan2(cross, dot))
    zero = (np.linalg.norm(a, axis=-1) == 0) | (np.linalg.norm(b, axis=-1) == 0)
    return np.where(zero, np.nan, angle)


def summary_deg(errors) -> dict:
    """Median and 95th percentile (numpy's linear interpolation) of angle errors, NaN ignored.

    Returns ``{"median_deg", "p95_deg", "count"}``; NaN values when there is nothing to count.
    """
    e = np.asarray(errors, dtype=np.float64).ravel()
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {"median_deg": float("nan"), "p95_deg": float("nan"), "count": 0}
    median, p95 = np.percentile(e, [50.0, 95.0])
    return {"median_deg": float(median), "p95_deg": float(p95), "count": int(e.size)}


def brdf_errors(cell_mean, truth_cell_mean, counts, min_samples: int = 10) -> dict:
    """Relative error of measured BRDF cells against the truth.

    The error of a cell is the spectral relative error
    ``||f_est - f_true||_2 / ||f_true||_2`` over the bands (robust to bands where the truth is
    near zero); only cells with at least ``min_samples`` samples and a finite estimate and
    truth with ``||f_true|| > 0`` are validated.

    Parameters
    ----------
    cell_mean, truth_cell_mean : array_like (I, T, P, B) or (I, T, P)
        Measured mean BRDF per cell and the truth's mean over the same samples, 1/sr.
    counts : array_like (I, T, P) int
    min_samples : int

    Returns
    -------
    dict
        ``median_relative_error``, ``p95_relative_error`` (NaN when no cell qualifies) and
        ``cells`` (how many cells were validated).
    """
    est = np.asarray(cell_mean, dtype=np.float64)
    true = np.asarray(truth_cell_mean, dtype=np.float64)
    counts = np.asarray(counts)
    if est.shape != true.shape:
        raise ValueError(f"cell_mean {est.shape} and truth_cell_mean {true.shape} differ in shape")
    if est.shape == counts.shape:
        est, true = est[..., None], true[..., None]
    elif est.shape[:-1] != counts.shape:
        raise ValueError(f"counts {counts.shape} do not match cell_mean {est.shape}")
    diff = np.linalg.norm(est - true, axis=-1)
    norm = np.linalg.norm(true, axis=-1)
    ok = (counts >= min_samples) & np.isfinite(diff) & np.isfinite(norm) & (norm > 0)
    rel = diff[ok] / norm[ok]
    if rel.size == 0:
        return {"median_relative_error": float("nan"), "p95_relative_error": float("nan"), "cells": 0}
    median, p95 = np.percentile(rel, [50.0, 95.0])
    return {"median_relative_error": float(median), "p95_relative_error": float(p95),
            "cells": int(rel.size)}


class AngleHistogram:
    """Angle errors reduced to a histogram of ``bin_deg`` bins over 0-180 deg.

    :meth:`summary` gives :func:`summary_deg`'s keys; the median and the 95th
    percentile (numpy's linear rule on the ranks) are exact to within one bin (1e-3 deg), and
    ``count`` exactly. 180,001 int64 bins (1.4 MB) replace 4 bytes per sample.
    """

    def __init__(self, bin_deg: float = 1e-3):
        self.bin_deg = float(bin_deg)
        self.counts = np.zeros(int(round(180.0 / self.bin_deg)) + 1, dtype=np.int64)

    def add(self, errors_deg) -> None:
        e = np.asarray(errors_deg, dtype=np.float64).ravel()
        e = e[np.isfinite(e)]
        if e.size:
            k = np.clip((e / self.bin_deg).astype(np.int64), 0, self.counts.size - 1)
            self.counts += np.bincount(k, minlength=self.counts.size)

    def merge(self, other: "AngleHistogram") -> None:
        self.counts += other.counts

    def quantile(self, q: float) -> float:
        n = int(self.counts.sum())
        if n == 0:
            return float("nan")
        rank = q * (n - 1)
        cum = np.cumsum(self.counts)

        def value(r):  # the r-th smallest value (0-based), placed evenly inside its bin
            b = int(np.searchsorted(cum, r, side="right"))
            before = cum[b - 1] if b else 0
            return (b + (r - before + 0.5) / self.counts[b]) * self.bin_deg

        lo = math.floor(rank)
        hi = min(lo + 1, n - 1)
        return float(value(lo) + (rank - lo) * (value(hi) - value(lo)))

    def summary(self) -> dict:
        n = int(self.counts.sum())
        return {"median_deg": self.quantile(0.5), "p95_deg": self.quantile(0.95), "count": n}
