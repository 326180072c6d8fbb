# SPDX-License-Identifier: GPL-3.0-or-later
"""The paper's per-material statistics: Tables 1, 2, 3 and 5 and the variability ratio.

Jurado et al. (2021) report, per material: the number of samples (Table 1), the occupation of
the BRDF grid per incident range and overall (Table 2), the coverage of normal directions
(Table 3), the maximum variation after discarding 10 % outliers (Table 5) and the ratio between
standard deviation and mean over all cells (Section 6). Each is defined precisely in
docs/STATISTICS.md, with the paper's wording next to the definition used here. Table 4 (the
forecast for more flights) is in :mod:`.forecast`.

Every function takes arrays or accumulators and returns a plain dict of Python ints, floats,
lists and strings, ready for ``json.dump``; an undefined value (no qualifying cell) is None
(JSON null), never NaN.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from .binning import BinGrid

__all__ = [
    "samples_table",
    "occupation_table",
    "normal_angles",
    "normal_counts",
    "normal_coverage_table",
    "max_trimmed_variation",
    "variability_ratio",
    "material_summary",
    "results_fields",
]


def _counts_of(counts_or_acc) -> np.ndarray:
    counts = getattr(counts_or_acc, "count", counts_or_acc)
    counts = np.asarray(counts)
    if counts.ndim != 3:
        raise ValueError(f"cell counts must be (I, T, P), got shape {counts.shape}")
    return counts


def _grid_of(obj, grid):
    return grid if grid is not None else getattr(obj, "grid", None)


def _moments_of(stats, ddof: int):
    """``(count (I,T,P), mean (I,T,P,B), std (I,T,P,B))`` of an accumulator or a 3-tuple."""
    if hasattr(stats, "count") and callable(getattr(stats, "std", None)):
        return np.asarray(stats.count), stats.mean(), stats.std(ddof)
    count, mean, std = stats
    count = np.asarray(count)
    mean, std = np.asarray(mean, dtype=np.float64), np.asarray(std, dtype=np.float64)
    if count.ndim != 3 or mean.shape[:3] != count.shape or std.shape != mean.shape:
        raise ValueError(f"inconsistent shapes: count {count.shape}, mean {mean.shape}, "
                         f"std {std.shape}")
    return count, mean, std


# --------------------------------------------------------------------------------------------
# Table 1
# --------------------------------------------------------------------------------------------


def samples_table(segmented: int, used: int, discarded: Mapping[str, int] | None = None) -> dict:
    """Table 1: samples per material, and why the unused ones were dropped.

    Parameters
    ----------
    segmented : int
        Pixels the segmentation assigned to the material.
    used : int
        Samples that entered the BRDF grid.
    discarded : mapping of reason -> int
        Mutually exclusive reasons (each sample counted under the first reason it failed),
        e.g. ``{"no_point_cloud": .., "shadow": .., "facing_away": .., "outside_grid": ..}``.

    Returns
    -------
    dict
        ``segmented``, ``used``, ``discarded`` (reason -> count), ``discarded_total`` and
        ``used_pct`` (100 used / segmented, None when nothing was segmented).

    Raises
    ------
    ValueError
        If a count is negative or ``used + sum(discarded) != segmented``.
    """
    discarded = {str(k): int(v) for k, v in (discarded or {}).items()}
    segmented, used = int(segmented), int(used)
    if segmented < 0 or used < 0 or any(v < 0 for v in discarded.values()):
        raise ValueError("sample counts must be non-negative")
    total = sum(discarded.values())
    if used + total != segmented:
        raise ValueError(f"used ({used}) + discarded ({total}) != segmented ({segmented})")
    return {
        "segmented": segmented,
        "used": used,
        "discarded": discarded,
        "discarded_total": total,
        "used_pct": None if segmented == 0 else 100.0 * used / segmented,
    }


# --------------------------------------------------------------------------------------------
# Tables 2 and 3: occupation of a (I, T, P) grid
# --------------------------------------------------------------------------------------------


def _occupancy(counts: np.ndarray, grid: BinGrid | None, key: str) -> dict:
    occupied = counts > 0
    n_i, n_t, n_p = counts.shape
    per_range = occupied.reshape(n_i, -1).sum(axis=1)
    out = {
        f"per_range_{key}_pct": [100.0 * int(k) / (n_t * n_p) for k in per_range],
        f"overall_{key}_pct": 100.0 * int(per_range.sum()) / (n_i * n_t * n_p),
        "occupied_cells_per_range": [int(k) for k in per_range],
        "cells_per_range": n_t * n_p,
        "occupied_cells": int(per_range.sum()),
        "total_cells": n_i * n_t * n_p,
    }
    if grid is not None:
        out["theta_i_ranges_deg"] = [[lo, hi] for lo, hi in grid.theta_i_ranges_deg]
    return out


def occupation_table(counts_or_acc, grid: BinGrid | None = None) -> dict:
    """Table 2: percentage of BRDF cells holding at least one sample.

    Parameters
    ----------
    counts_or_acc : (I, T, P) int array or BrdfAccumulator
        Samples per cell.
    grid : BinGrid, optional
        Only for labelling the ranges (taken from an accumulator when not given).

    Returns
    -------
    dict
        ``per_range_occupation_pct`` (I floats: occupied / (T P) of each theta_i range),
        ``overall_occupation_pct`` (occupied / (I T P), i.e. the mean of the per-range values),
        the raw cell counts, and ``theta_i_ranges_deg`` when the grid is known.
    """
    return _occupancy(_counts_of(counts_or_acc), _grid_of(counts_or_acc, grid), "occupation")


def normal_angles(normals) -> tuple[np.ndarray, np.ndarray]:
    """Zenith and compass azimuth of world-frame (east, north, up) normals, in degrees.

    ``theta_n`` is measured from up (0-90 for the upper hemisphere, above 90 for a normal
    pointing down); ``phi_n`` clockwise from north in [0, 360), the sun-azimuth convention.
    Normals need not be unit length.
    """
    n = np.atleast_2d(np.asarray(normals, dtype=np.float64))
    if n.shape[-1] != 3 or n.ndim != 2:
        raise ValueError(f"normals must be (N, 3), got {n.shape}")
    theta = np.degrees(np.arctan2(np.hypot(n[:, 0], n[:, 1]), n[:, 2]))
    phi = np.mod(np.degrees(np.arctan2(n[:, 0], n[:, 1])), 360.0)
    phi[phi >= 360.0] = 0.0
    return theta, phi


def normal_counts(theta_i_deg, normals, grid: BinGrid) -> np.ndarray:
    """Samples per (theta_i range, theta_n bin, phi_n bin) cell, (I, T, P) int64.

    The samples' world-frame normals are binned on the same T x P grid as the outgoing
    directions (``theta_n`` 0-90, ``phi_n`` 0-360, same edge rules), split by the range of each
    sample's incident angle ``theta_i_deg``. Samples outside the theta_i ranges, and normals
    pointing below the horizon, are not counted. Counts add across chunks, swaths and flights.
    """
    theta_n, phi_n = normal_angles(normals)
    cells = grid.cell_index(np.asarray(theta_i_deg, dtype=np.float64).reshape(-1), theta_n, phi_n)
    return np.bincount(cells[cells >= 0], minlength=grid.n_cells).reshape(grid.shape)


def normal_coverage_table(counts, grid: BinGrid | None = None) -> dict:
    """Table 3: percentage of normal-direction cells holding at least one sample.

    Parameters
    ----------
    counts : (I, T, P) int array
        From :func:`normal_counts` (summed over chunks).
    grid : BinGrid, optional
        For labelling the ranges.

    Returns
    -------
    dict
        ``per_range_coverage_pct`` (I floats), ``overall_coverage_pct`` (occupied / (I T P)),
        ``union_coverage_pct`` (normal cells hit at any theta_i, / (T P)), raw cell counts.
    """
    counts = _counts_of(counts)
    out = _occupancy(counts, grid, "coverage")
    n_t, n_p = counts.shape[1:]
    out["union_coverage_pct"] = 100.0 * int((counts.sum(axis=0) > 0).sum()) / (n_t * n_p)
    return out


# --------------------------------------------------------------------------------------------
# Table 5 and the variability ratio
# --------------------------------------------------------------------------------------------


def _cell_band_cv(mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """std / mean per cell and band; NaN where the mean is not positive or either is NaN."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(mean > 0, std / np.where(mean > 0, mean, 1.0), np.nan)


def _reduce_bands(cv: np.ndarray, how: str) -> np.ndarray:
    valid = np.isfinite(cv)
    n_valid = valid.sum(axis=-1)
    filled = np.where(valid, cv, 0.0)
    if how == "mean":
        with np.errstate(divide="ignore", invalid="ignore"):
            out = filled.sum(axis=-1) / n_valid
    elif how == "max":
        out = np.where(valid, cv, -np.inf).max(axis=-1)
    else:
        raise ValueError(f"band_reduce must be 'mean' or 'max', got {how!r}")
    return np.where(n_valid > 0, out, np.nan)


def max_trimmed_variation(trimmed, min_samples: int = 10, band_reduce: str = "mean",
                          ddof: int = 1, grid: BinGrid | None = None) -> dict:
    """Table 5: the largest coefficient of variation over the cells, after trimming.

    Parameters
    ----------
    trimmed : (count, mean, std) tuple from :func:`.binning.trimmed_stats`, or the
        BrdfAccumulator of the kept samples (then ``std(ddof)`` is used).
    min_samples : int
        Only cells with at least this many kept samples are evaluated.
    band_reduce : {"mean", "max"}
        How a cell's per-band ``std / mean`` are reduced to one number: their average over the
        bands (default) or their maximum.
    grid : BinGrid, optional
        For labelling the cell (taken from an accumulator when not given).

    Returns
    -------
    dict
        ``max_variation_pct`` (100 x the maximum over evaluated cells; None if none), ``cell``
        ``[i, t, p]`` where it occurs, ``mean_variation_pct`` over the evaluated cells,
        ``cells_evaluated``, ``min_samples``, ``band_reduce``; with a grid also
        ``cell_theta_i_range_deg``.
    """
    count, mean, std = _moments_of(trimmed, ddof)
    grid = _grid_of(trimmed, grid)
    cell_cv = _reduce_bands(_cell_band_cv(mean, std), band_reduce)
    evaluated = (count >= max(int(min_samples), 1)) & np.isfinite(cell_cv)
    out = {"max_variation_pct": None, "cell": None, "mean_variation_pct": None,
           "cells_evaluated": int(evaluated.sum()), "min_samples": int(min_samples),
           "band_reduce": band_reduce}
    if evaluated.any():
        values = np.where(evaluated, cell_cv, -np.inf)
        where = np.unravel_index(int(np.argmax(values)), values.shape)
        out["max_variation_pct"] = 100.0 * float(values[where])
        out["cell"] = [int(k) for k in where]
        out["mean_variation_pct"] = 100.0 * float(cell_cv[evaluated].mean())
        if grid is not None:
            out["cell_theta_i_range_deg"] = list(grid.theta_i_ranges_deg[where[0]])
    return out


def variability_ratio(stats, min_samples: int = 2, ddof: int = 1) -> dict:
    """The paper's variability ratio: mean over cells of the band-averaged ``std / mean``.

    Parameters
    ----------
    stats : BrdfAccumulator or (count, mean, std)
        Usually the untrimmed accumulator ("all the BRDF samples in a given subspace").
    min_samples : int
        Cells with fewer samples are left out (the default 2 is the least for which the
        sample standard deviation exists).

    Returns
    -------
    dict
        ``variability_ratio`` (a plain ratio, not %; None if no cell qualifies),
        ``cells_evaluated``, ``min_samples``.
    """
    count, mean, std = _moments_of(stats, ddof)
    cell_cv = _reduce_bands(_cell_band_cv(mean, std), "mean")
    evaluated = (count >= max(int(min_samples), 1)) & np.isfinite(cell_cv)
    return {
        "variability_ratio": (float(cell_cv[evaluated].mean()) if evaluated.any() else None),
        "cells_evaluated": int(evaluated.sum()),
        "min_samples": int(min_samples),
    }


def material_summary(accumulator, trimmed=None, normal_cell_counts=None, samples=None,
                     min_samples: int = 10) -> dict:
    """All the tables of one material in one JSON-ready dict.

    Parameters
    ----------
    accumulator : BrdfAccumulator
        All used samples (Table 2, variability ratio).
    trimmed : tuple or BrdfAccumulator, optional
        Trimmed statistics (Table 5).
    normal_cell_counts : (I, T, P) array, optional
        From :func:`normal_counts` (Table 3).
    samples : mapping, optional
        Keyword arguments of :func:`samples_table` (Table 1).
    min_samples : int
        Table 5's minimum kept samples per cell (the survey's ``min_cell_samples``).
    """
    out = {"table2_occupation": occupation_table(accumulator),
           "variability": variability_ratio(accumulator)}
    if samples is not None:
        out["table1_samples"] = samples_table(**samples)
    if normal_cell_counts is not None:
        out["table3_normal_coverage"] = normal_coverage_table(normal_cell_counts,
                                                              accumulator.grid)
    if trimmed is not None:
        out["table5_max_variation"] = max_trimmed_variation(trimmed, min_samples=min_samples,
                                                            grid=accumulator.grid)
    return out


def results_fields(summary: Mapping, forecast: Mapping | None = None) -> dict:
    """The keys of a material entry of ``summary.json`` (docs/RESULTS.md) from our dicts.

    Parameters
    ----------
    summary : mapping
        :func:`material_summary` output (any of its tables may be missing).
    forecast : mapping, optional
        :func:`.forecast.forecast_occupation` output.

    Returns
    -------
    dict
        Those of ``samples_segmented``, ``samples_used``, ``discarded``, ``coverage_pct``
        (``by_theta_i``, ``overall``), ``normal_coverage_pct``, ``forecast_coverage_pct``,
        ``max_trimmed_variance_pct`` and ``variability_ratio`` that the inputs define.
    """
    out: dict = {}
    t1 = summary.get("table1_samples")
    if t1:
        out.update(samples_segmented=t1["segmented"], samples_used=t1["used"],
                   discarded=dict(t1["discarded"]))
    t2 = summary.get("table2_occupation")
    if t2:
        out["coverage_pct"] = {"by_theta_i": list(t2["per_range_occupation_pct"]),
                               "overall": t2["overall_occupation_pct"]}
    t3 = summary.get("table3_normal_coverage")
    if t3:
        out["normal_coverage_pct"] = {"by_theta_i": list(t3["per_range_coverage_pct"]),
                                      "overall": t3["overall_coverage_pct"]}
    if forecast:
        out["forecast_coverage_pct"] = dict(forecast["table4_occupation_pct"])
    t5 = summary.get("table5_max_variation")
    if t5:
        out["max_trimmed_variance_pct"] = t5["max_variation_pct"]
    if summary.get("variability"):
        out["variability_ratio"] = summary["variability"]["variability_ratio"]
    return out
