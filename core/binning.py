# SPDX-License-Identifier: GPL-3.0-or-later
"""BRDF binning: the angular grid, mergeable per-cell moments, and a disk-backed sample store.

The BRDF domain of one material is discretised as in Jurado et al. (2021), Section 6.1: a few
ranges of the incident zenith angle ``theta_i`` (default 0-20-40-60-80 deg) times a uniform
``theta_o`` x ``phi_o`` grid of outgoing directions (default 16 x 16 over 0-90 x 0-360 deg).
Angles are those of the local frame of DESIGN.md (``phi_i = 0``, ``phi_o`` in [0, 360)).

Three pieces:

* :class:`BinGrid` maps angles to a flat cell index ``(i * T + t) * P + p`` (-1 = outside).
* :class:`BrdfAccumulator` keeps, per cell and band, the count, the mean and the sum of squared
  deviations (``m2``) in float64. Adding a batch is an exact two-pass computation over the
  batch; merging two accumulators uses the pairwise combination of Chan, Golub & LeVeque
  (1979), so an accumulator built from any split of the samples (chunks, swaths, flights,
  machines) equals the one-pass result up to floating-point rounding (tested to 1e-12).
* :class:`SampleStore` keeps every sample (cell index int32, spectrum float32, and its band
  average float32) on disk in ``.npy`` chunks so that trimmed statistics
  (:func:`trimmed_stats`, the paper's "we have discarded outliers, i.e., 10% of the samples")
  can be computed streaming, with memory that grows only by a few scalars per sample, and
  one read of the spectra.

Performance note (bench/bench_binning.py measures it in one run): for 1e6 samples x 200 bands
the two per-batch reductions are fastest as a sparse one-hot matrix product (scipy.sparse CSC
times the dense (n, B) float64 block) over blocks of 4096 rows through one reused buffer:
1.0-1.6 s on the shared development machine, against 2.2x for ``np.bincount`` over flattened
``cell * B + band`` indices, 3x for ``np.add.at`` and 4.6x for sorting + ``np.add.reduceat``
(measured again for issue 10 on 20,000 x 200 batches: sort + reduceat 2.4x, a bincount per band
2.5x slower). bench/bench_reducers.py times the cell index, the store and the trimming against
their previous implementations.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .io.atomic import atomic_output

__all__ = [
    "BinGrid",
    "BrdfAccumulator",
    "SampleStore",
    "merge_stores",
    "trim_keep_mask",
    "trimmed_accumulator",
    "trimmed_stats",
    "trimmed_stats_bounded",
    "band_means",
]

ACCUMULATOR_FORMAT = "spectral_brdf.BrdfAccumulator/1"
STORE_FORMAT = "spectral_brdf.SampleStore/1"

# Rows per block in the reductions: a (block, B) float64 block stays in cache-friendly sizes
# (4096 x 200 x 8 B = 6.5 MB); larger blocks were measured slower, smaller ones add overhead.
_BLOCK_ROWS = 4096


# --------------------------------------------------------------------------------------------
# The grid
# --------------------------------------------------------------------------------------------


def _uniform_bin(x: np.ndarray, width_total: float, edges: np.ndarray) -> np.ndarray:
    """``np.searchsorted(edges, x, side="right") - 1`` for the uniform ``edges`` over
    ``[0, width_total]``, exactly, for x in that range (other values give some bin in
    ``[-1, n]`` for the caller to mask).

    A first guess from the scaled value is off by at most one bin from the edge comparison
    (the edges are ``np.linspace`` values, within an ulp of ``k * width``); one comparison
    with each neighbouring edge makes it exact.
    """
    n = edges.size - 1
    q = x * (n / width_total)
    np.fmax(q, 0.0, out=q)  # NaN -> 0 (masked by the caller)
    np.fmin(q, n - 1, out=q)
    k = q.astype(np.int64)
    k -= x < edges[k]
    k += x >= edges[1:][k]
    return k


@dataclass(frozen=True)
class BinGrid:
    """The BRDF bin grid: ``theta_i`` ranges x uniform ``theta_o`` x uniform ``phi_o`` cells.

    Parameters
    ----------
    theta_i_edges_deg : sequence of float
        Edges of the incident-zenith ranges, strictly increasing, within [0, 90]. Range ``k`` is
        the half-open interval ``[edges[k], edges[k+1])``: exactly 20 deg belongs to the second
        default range, and ``theta_i >= edges[-1]`` (80 deg by default) is outside the grid.
    theta_o_bins : int
        Number of uniform outgoing-zenith bins over [0, 90] deg. Bins are half-open
        ``[lo, hi)`` except the last, which also holds exactly 90 deg; ``theta_o > 90`` (a view
        from below the surface) is outside.
    phi_o_bins : int
        Number of uniform outgoing-azimuth bins over [0, 360) deg. ``phi_o`` is wrapped modulo
        360 first, so 360 deg falls in the first bin and -10 deg in the last.

    Notes
    -----
    The flat cell index is ``(i * T + t) * P + p`` with ``(I, T, P) = grid.shape``; NaN angles
    map to -1 like any other outside sample.
    """

    theta_i_edges_deg: tuple = (0.0, 20.0, 40.0, 60.0, 80.0)
    theta_o_bins: int = 16
    phi_o_bins: int = 16

    def __post_init__(self):
        try:
            edges = tuple(float(e) for e in self.theta_i_edges_deg)
        except (TypeError, ValueError):
            raise InputError("brdf.theta_i_edges_deg", "must be a list of numbers") from None
        if len(edges) < 2:
            raise InputError("brdf.theta_i_edges_deg", "needs at least two edges (one range)")
        if not all(np.isfinite(edges)) or edges[0] < 0.0 or edges[-1] > 90.0:
            raise InputError("brdf.theta_i_edges_deg", f"edges {edges} must lie within 0-90 deg")
        if any(b <= a for a, b in zip(edges, edges[1:])):
            raise InputError("brdf.theta_i_edges_deg", f"edges {edges} must be strictly increasing")
        object.__setattr__(self, "theta_i_edges_deg", edges)
        for name in ("theta_o_bins", "phi_o_bins"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or int(value) < 1:
                raise InputError(f"brdf.{name}", f"must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(I, T, P)``: incident ranges, outgoing-zenith bins, outgoing-azimuth bins."""
        return (len(self.theta_i_edges_deg) - 1, self.theta_o_bins, self.phi_o_bins)

    @property
    def n_cells(self) -> int:
        """``I * T * P``."""
        i, t, p = self.shape
        return i * t * p

    @property
    def theta_o_edges_deg(self) -> np.ndarray:
        """The ``T + 1`` outgoing-zenith edges, uniform over [0, 90] deg."""
        return np.linspace(0.0, 90.0, self.theta_o_bins + 1)

    @property
    def phi_o_edges_deg(self) -> np.ndarray:
        """The ``P + 1`` outgoing-azimuth edges, uniform over [0, 360] deg."""
        return np.linspace(0.0, 360.0, self.phi_o_bins + 1)

    @property
    def theta_i_ranges_deg(self) -> list[tuple[float, float]]:
        """The ``I`` incident ranges as ``(low, high)`` pairs."""
        e = self.theta_i_edges_deg
        return list(zip(e[:-1], e[1:]))

    def cell_index(self, theta_i_deg, theta_o_deg, phi_o_deg) -> np.ndarray:
        """Flat cell index per sample (int64, broadcast shape of the inputs); -1 = outside.

        Parameters
        ----------
        theta_i_deg, theta_o_deg, phi_o_deg : array_like
            Local-frame angles in degrees (see the class notes for the edge rules).
        """
        ti, to, po = np.broadcast_arrays(np.asarray(theta_i_deg, dtype=np.float64),
                                         np.asarray(theta_o_deg, dtype=np.float64),
                                         np.asarray(phi_o_deg, dtype=np.float64))
        shape = ti.shape
        flat = self.direction_index(to.reshape(-1), po.reshape(-1))
        return self.combine_index(self.range_index(ti.reshape(-1)), flat).reshape(shape)

    def range_index(self, theta_i_deg) -> np.ndarray:
        """The ``theta_i`` range of each sample (int64), -1 outside ``[edges[0], edges[-1])``."""
        ti = np.asarray(theta_i_deg, dtype=np.float64)
        if ti.ndim != 1:
            return self.range_index(ti.reshape(-1)).reshape(ti.shape)
        edges = self.theta_i_edges_deg
        # i = number of inner edges <= ti (the searchsorted "right" rule); NaN compares False
        i = (ti >= edges[0]).astype(np.int64)
        inside = ti < edges[-1]
        for e in edges[1:-1]:
            i += ti >= e
        i -= 1
        i[~inside] = -1
        return i

    def direction_index(self, theta_o_deg, phi_o_deg) -> np.ndarray:
        """``t * P + p`` of each outgoing direction (int64), -1 outside (class notes)."""
        to, po = np.broadcast_arrays(np.asarray(theta_o_deg, dtype=np.float64),
                                     np.asarray(phi_o_deg, dtype=np.float64))
        if to.ndim != 1:
            return self.direction_index(to.reshape(-1), po.reshape(-1)).reshape(to.shape)
        n_t, n_p = self.theta_o_bins, self.phi_o_bins
        t = _uniform_bin(to, 90.0, self.theta_o_edges_deg)
        if to.size and np.min(po) >= 0.0 and np.max(po) < 360.0:  # NaN: the general path
            wrapped = po  # np.mod would return the same values (and -0.0 as 0.0, same bin)
            finite = True
        else:
            with np.errstate(invalid="ignore"):  # inf -> NaN -> outside
                wrapped = np.mod(po, 360.0)
            # np.mod(-1e-20, 360) rounds to 360.0; that direction belongs to the first bin.
            wrapped = np.where(wrapped >= 360.0, 0.0, wrapped)
            finite = np.isfinite(wrapped)
        p = _uniform_bin(wrapped, 360.0, self.phi_o_edges_deg)
        np.minimum(t, n_t - 1, out=t)
        np.minimum(p, n_p - 1, out=p)
        t *= n_p
        t += p
        inside = (to >= 0.0) & (to <= 90.0) & finite
        t[~inside] = -1
        return t

    def combine_index(self, range_index, direction_index) -> np.ndarray:
        """Flat cell from :meth:`range_index` and :meth:`direction_index` (-1 if either is)."""
        i = np.asarray(range_index, dtype=np.int64)
        d = np.asarray(direction_index, dtype=np.int64)
        flat = i * (self.theta_o_bins * self.phi_o_bins) + d
        return np.where((i < 0) | (d < 0), -1, flat)

    def unravel(self, flat) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(i, t, p)`` of flat cell indices (all >= 0)."""
        return np.unravel_index(np.asarray(flat), self.shape)

    def to_dict(self) -> dict:
        """JSON-ready description (the survey's ``[brdf]`` keys)."""
        return {"theta_i_edges_deg": list(self.theta_i_edges_deg),
                "theta_o_bins": self.theta_o_bins, "phi_o_bins": self.phi_o_bins}


# --------------------------------------------------------------------------------------------
# Mergeable moments
# --------------------------------------------------------------------------------------------


def _one_hot(rows: np.ndarray, n_rows: int) -> sp.csc_matrix:
    """The (n_rows, n) 0/1 matrix whose column j has a one in row ``rows[j]``."""
    n = rows.shape[0]
    return sp.csc_matrix((np.ones(n), rows, np.arange(n + 1)), shape=(n_rows, n))


def _batch_moments(group: np.ndarray, n_groups: int, values: np.ndarray):
    """Exact two-pass count, mean and m2 of ``values`` rows grouped by ``group``.

    ``group`` (N,) holds 0..n_groups-1, or -1 for rows to skip; it is updated in place to -1
    for rows with a non-finite value. Both passes walk the rows in blocks through one reused
    float64 buffer, so the working memory stays small whatever N and ``values`` is never
    copied whole. Skipped rows are routed to an extra "discard" group rather than removed, which
    avoids a copy per block.

    Rows with a non-finite value are looked for only when a group's sum is not finite (a
    float64 sum of float32 values is finite iff every value is): the usual batch, all finite,
    costs no extra pass, and the rare one is redone with those rows skipped.
    """
    n_rows, n_bands = values.shape
    discard = n_groups
    buf = np.empty((min(_BLOCK_ROWS, n_rows), n_bands))
    total = np.zeros((n_groups + 1, n_bands))
    routed = np.where(group >= 0, group, discard)
    for r0 in range(0, n_rows, _BLOCK_ROWS):
        rows = routed[r0:r0 + _BLOCK_ROWS]
        block = buf[:rows.shape[0]]
        np.copyto(block, values[r0:r0 + _BLOCK_ROWS])
        total += _one_hot(rows, n_groups + 1) @ block
    if not np.isfinite(total[:n_groups]).all():
        total[...] = 0.0
        for r0 in range(0, n_rows, _BLOCK_ROWS):
            rows = group[r0:r0 + _BLOCK_ROWS]
            block = buf[:rows.shape[0]]
            np.copyto(block, values[r0:r0 + _BLOCK_ROWS])
            # A row sum is non-finite iff a value is (float32 input cannot overflow float64).
            rows[~np.isfinite(block.sum(axis=1))] = -1
            total += _one_hot(np.where(rows >= 0, rows, discard), n_groups + 1) @ block
        routed = np.where(group >= 0, group, discard)
    used = group >= 0
    count = np.bincount(group[used], minlength=n_groups).astype(np.int64)
    mean = total / np.maximum(np.append(count, 1), 1)[:, None]
    m2 = np.zeros((n_groups + 1, n_bands))
    for r0 in range(0, n_rows, _BLOCK_ROWS):
        rows = routed[r0:r0 + _BLOCK_ROWS]
        dev = buf[:rows.shape[0]]
        np.take(mean, rows, axis=0, out=dev, mode="clip")  # mode="raise" would buffer out
        with np.errstate(invalid="ignore", over="ignore"):  # only the discard row sees inf
            np.subtract(values[r0:r0 + _BLOCK_ROWS], dev, out=dev)
            np.square(dev, out=dev)
        m2 += _one_hot(rows, n_groups + 1) @ dev
    return count, mean[:n_groups], m2[:n_groups]


def _combine(n_a, mean_a, m2_a, n_b, mean_b, m2_b):
    """Pairwise combination of two sets of moments (Chan, Golub & LeVeque 1979).

    ``n`` are (K,) integer counts, ``mean`` and ``m2`` (K, B). Where one side is empty the
    other side is returned unchanged (bit for bit), because empty cells hold mean 0.
    """
    n = n_a + n_b
    safe_n = np.maximum(n, 1).astype(np.float64)[:, None]
    delta = mean_b - mean_a
    mean = mean_a + delta * (n_b[:, None] / safe_n)
    m2 = m2_a + m2_b + delta * delta * (n_a[:, None].astype(np.float64) * n_b[:, None] / safe_n)
    return n, mean, m2


class BrdfAccumulator:
    """Per-cell, per-band count, mean and sum of squared deviations of BRDF samples.

    Parameters
    ----------
    grid : BinGrid
    n_bands : int

    Attributes
    ----------
    count : ndarray, int64 (I, T, P)
        Samples per cell.
    mean_ : ndarray, float64 (I, T, P, B)
        Running mean per cell and band (0 where the cell is empty; :meth:`mean` gives NaN).
    m2 : ndarray, float64 (I, T, P, B)
        Sum over the cell's samples of ``(x - mean)**2`` per band.

    Notes
    -----
    "Exact merge" means: counts add as integers; means and ``m2`` combine by the exact
    algebraic pairwise formulas (Chan et al.), and each :meth:`add` batch is reduced with an
    exact two-pass algorithm (mean first, then squared deviations from it). No information is
    lost by splitting, so any chunking of the same samples gives the one-pass values up to
    floating-point rounding (about 1e-15 relative; the tests require 1e-12). Results are not
    bit-identical across chunkings, since float addition is not associative.

    ``sum`` and ``sum_sq`` (the raw first two power sums) are available as derived properties
    for code that wants them, but they are not what is stored: power sums lose precision to
    cancellation when the spread is small relative to the mean.
    """

    def __init__(self, grid: BinGrid, n_bands: int):
        if int(n_bands) != n_bands or int(n_bands) < 1:
            raise ValueError(f"n_bands must be a positive integer, got {n_bands!r}")
        self.grid = grid
        self.n_bands = int(n_bands)
        self.count = np.zeros(grid.shape, dtype=np.int64)
        self.mean_ = np.zeros(grid.shape + (self.n_bands,))
        self.m2 = np.zeros(grid.shape + (self.n_bands,))

    # ---- accumulation -----------------------------------------------------------------------

    def add(self, cell_index, values) -> int:
        """Accumulate samples; return how many were used.

        Parameters
        ----------
        cell_index : array_like of int, (N,)
            Flat cell per sample from :meth:`BinGrid.cell_index`; -1 (outside) is skipped.
        values : array_like, (N, B)
            BRDF values in 1/sr (any float dtype; reduced in float64). Rows with a non-finite
            value in any band are skipped (a sample is used whole or not at all).
        """
        cells = np.asarray(cell_index).reshape(-1)
        values = np.asarray(values)
        if values.ndim != 2 or values.shape[0] != cells.shape[0] or values.shape[1] != self.n_bands:
            raise ValueError(f"values must be (N, {self.n_bands}) with N = {cells.shape[0]}, "
                             f"got {values.shape}")
        if cells.size and (cells.max() >= self.grid.n_cells or cells.min() < -1):
            raise ValueError(f"cell indices must lie in [-1, {self.grid.n_cells})")
        inside = cells >= 0
        if not inside.any():
            return 0
        # the occupied cells, in order, and each sample's rank among them (-1 outside)
        present = np.flatnonzero(np.bincount(cells[inside], minlength=self.grid.n_cells))
        lookup = np.full(self.grid.n_cells + 1, -1, dtype=np.int64)
        lookup[present] = np.arange(present.size)
        group = lookup[cells]  # cells == -1 reads the extra last entry
        n_b, mean_b, m2_b = _batch_moments(group, present.size, values)
        nonempty = n_b > 0
        self._merge_rows(present[nonempty], n_b[nonempty], mean_b[nonempty], m2_b[nonempty])
        return int(n_b.sum())

    def add_angles(self, theta_i_deg, theta_o_deg, phi_o_deg, values) -> int:
        """:meth:`add` with the cells computed from local angles by the grid."""
        return self.add(self.grid.cell_index(theta_i_deg, theta_o_deg, phi_o_deg), values)

    def _merge_rows(self, flat_cells, n_b, mean_b, m2_b) -> None:
        count = self.count.reshape(-1)
        mean = self.mean_.reshape(-1, self.n_bands)
        m2 = self.m2.reshape(-1, self.n_bands)
        n_a = count[flat_cells]
        mean_a = mean.take(flat_cells, axis=0)
        m2_a = m2.take(flat_cells, axis=0)
        # _combine's operations in its order, in place on the gathered rows (fewer (K, B)
        # temporaries; bit-identical)
        n = n_a + n_b
        safe_n = np.maximum(n, 1).astype(np.float64)[:, None]
        delta = mean_b - mean_a
        step = delta * (n_b[:, None] / safe_n)
        mean_a += step
        np.multiply(delta, delta, out=delta)
        delta *= n_a[:, None].astype(np.float64) * n_b[:, None] / safe_n
        m2_a += m2_b
        m2_a += delta
        count[flat_cells], mean[flat_cells], m2[flat_cells] = n, mean_a, m2_a

    def merge(self, other: "BrdfAccumulator") -> "BrdfAccumulator":
        """Fold ``other`` into this accumulator (in place) and return ``self``.

        Raises ValueError if the grids or band counts differ.
        """
        if other.grid != self.grid or other.n_bands != self.n_bands:
            raise ValueError(f"cannot merge accumulators with different grids or band counts: "
                             f"{self.grid}, {self.n_bands} bands vs {other.grid}, "
                             f"{other.n_bands} bands")
        rows = np.flatnonzero(other.count.reshape(-1))
        self._merge_rows(rows, other.count.reshape(-1)[rows],
                         other.mean_.reshape(-1, self.n_bands)[rows],
                         other.m2.reshape(-1, self.n_bands)[rows])
        return self

    def copy(self) -> "BrdfAccumulator":
        """An independent copy."""
        out = BrdfAccumulator(self.grid, self.n_bands)
        out.count[...] = self.count
        out.mean_[...] = self.mean_
        out.m2[...] = self.m2
        return out

    # ---- results ----------------------------------------------------------------------------

    def mean(self) -> np.ndarray:
        """Mean per cell and band, (I, T, P, B); NaN where the cell is empty."""
        return np.where(self.count[..., None] > 0, self.mean_, np.nan)

    def var(self, ddof: int = 1) -> np.ndarray:
        """Variance per cell and band, ``m2 / (n - ddof)``; NaN where ``n <= ddof``."""
        denom = (self.count - ddof).astype(np.float64)[..., None]
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(denom > 0, self.m2 / np.where(denom > 0, denom, 1.0), np.nan)

    def std(self, ddof: int = 1) -> np.ndarray:
        """Standard deviation per cell and band, (I, T, P, B).

        The default is the *sample* standard deviation (``ddof=1``, the square root of the
        unbiased variance), because the samples of a cell are a sample of the material's
        BRDF over that cell; it is NaN for cells with fewer than two samples. Pass ``ddof=0``
        for the population value (``numpy.std``'s default).
        """
        return np.sqrt(self.var(ddof))

    def finalize(self, ddof: int = 1) -> dict:
        """``{"count": (I,T,P) int64, "mean": (I,T,P,B), "std": (I,T,P,B)}``."""
        return {"count": self.count.copy(), "mean": self.mean(), "std": self.std(ddof)}

    @property
    def sum(self) -> np.ndarray:
        """Sum of the values per cell and band (derived: ``count * mean``)."""
        return self.count[..., None] * self.mean_

    @property
    def sum_sq(self) -> np.ndarray:
        """Sum of the squared values per cell and band (derived: ``m2 + count * mean**2``)."""
        return self.m2 + self.count[..., None] * self.mean_ ** 2

    # ---- serialisation ----------------------------------------------------------------------

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Everything needed to rebuild the accumulator, as a dict ready for ``np.savez``."""
        return {
            "format": np.array(ACCUMULATOR_FORMAT),
            "theta_i_edges_deg": np.asarray(self.grid.theta_i_edges_deg, dtype=np.float64),
            "theta_o_bins": np.array(self.grid.theta_o_bins, dtype=np.int64),
            "phi_o_bins": np.array(self.grid.phi_o_bins, dtype=np.int64),
            "count": self.count.copy(),
            "mean": self.mean_.copy(),
            "m2": self.m2.copy(),
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], path=None) -> "BrdfAccumulator":
        """Rebuild from :meth:`to_arrays` output (or an opened ``.npz``).

        Raises
        ------
        InputError
            Naming ``path`` (if given) when keys are missing or shapes are inconsistent.
        """
        where = path if path is not None else "accumulator arrays"
        keys = ("format", "theta_i_edges_deg", "theta_o_bins", "phi_o_bins", "count", "mean", "m2")
        missing = [k for k in keys if k not in arrays]
        if missing:
            raise InputError(where, f"not a BRDF accumulator (missing {', '.join(missing)})")
        if str(np.asarray(arrays["format"])) != ACCUMULATOR_FORMAT:
            fmt = str(np.asarray(arrays["format"]))
            raise InputError(where, f"unknown accumulator format {fmt!r}")
        grid = BinGrid(tuple(np.asarray(arrays["theta_i_edges_deg"]).tolist()),
                       int(arrays["theta_o_bins"]), int(arrays["phi_o_bins"]))
        count = np.asarray(arrays["count"])
        mean = np.asarray(arrays["mean"])
        m2 = np.asarray(arrays["m2"])
        if (count.shape != grid.shape or mean.ndim != 4 or mean.shape[:3] != grid.shape
                or m2.shape != mean.shape or not np.issubdtype(count.dtype, np.integer)):
            raise InputError(where, f"inconsistent accumulator arrays for grid shape {grid.shape}")
        out = cls(grid, mean.shape[3])
        out.count[...] = count
        out.mean_[...] = mean
        out.m2[...] = m2
        return out

    def save_npz(self, path) -> None:
        """Write :meth:`to_arrays` to ``path`` (.npz) atomically (temporary file + rename)."""
        with atomic_output(Path(path)) as (tmp,):
            np.savez(tmp, **self.to_arrays())

    @classmethod
    def load_npz(cls, path) -> "BrdfAccumulator":
        """Read an accumulator written by :meth:`save_npz`; InputError naming the file if bad."""
        try:
            with np.load(path, allow_pickle=False) as data:
                return cls.from_arrays(data, path=path)
        except FileNotFoundError:
            raise InputError(path, "accumulator file not found") from None
        except (OSError, ValueError) as exc:
            raise InputError(path, f"cannot read accumulator ({exc})") from None

    @classmethod
    def combine_files(cls, paths) -> "BrdfAccumulator":
        """Merge the accumulators saved in ``paths`` (partial results from many machines).

        Raises InputError naming the first file whose grid or band count differs.
        """
        paths = list(paths)
        if not paths:
            raise ValueError("combine_files needs at least one file")
        total = cls.load_npz(paths[0])
        for p in paths[1:]:
            part = cls.load_npz(p)
            if part.grid != total.grid or part.n_bands != total.n_bands:
                raise InputError(p, f"grid {part.grid.to_dict()} with {part.n_bands} bands does "
                                    f"not match {paths[0]} ({total.grid.to_dict()}, "
                                    f"{total.n_bands} bands)")
            total.merge(part)
        return total


# --------------------------------------------------------------------------------------------
# Disk-backed sample store
# --------------------------------------------------------------------------------------------

_CHUNK_RE = re.compile(r"^chunk_(\d{6,})_cells\.npy$")
_MEAN_BLOCK_ROWS = 8192


def band_means(values) -> np.ndarray:
    """Each sample's value averaged over the bands: float64 mean of the float32 values,
    stored as float32 (the trimming's ``a``, :func:`trimmed_stats`), (N,) float32."""
    values = np.asarray(values)
    out = np.empty(values.shape[0], dtype=np.float32)
    for r0 in range(0, values.shape[0], _MEAN_BLOCK_ROWS):
        out[r0:r0 + _MEAN_BLOCK_ROWS] = np.mean(values[r0:r0 + _MEAN_BLOCK_ROWS], axis=1,
                                                dtype=np.float64)
    return out


def mean_path(cells_path: Path) -> Path:
    """The band-mean file of a store chunk, named after its cells file."""
    return cells_path.with_name(cells_path.name.replace("_cells.", "_mean."))


class SampleStore:
    """Every sample of one material on disk: cell index (int32) and spectrum (float32).

    Samples are appended in memory and written as numbered chunks
    ``chunk_NNNNNN_values.npy`` (float32 (n, B)), ``chunk_NNNNNN_mean.npy`` (float32 (n,), the
    samples' :func:`band_means`) and ``chunk_NNNNNN_cells.npy`` (int32 (n,)) once
    ``chunk_rows`` samples are buffered (and on :meth:`flush`, ``close`` or leaving a ``with``
    block). Each file is written atomically, the cells file last, so a chunk whose cells file
    exists is complete (a chunk without a mean file, from an older store, is read too). ``store.json`` holds the format and the band count.
    Chunks are read back as memory maps. Stores combine by concatenating their chunks
    (:meth:`extend`, :func:`merge_stores`).

    Parameters
    ----------
    directory : str or PathLike
        Created if missing. An existing store there is opened and appended to.
    n_bands : int or None
        Bands per sample; None opens an existing store with its own band count.
    chunk_rows : int
        Samples per chunk file.

    Notes
    -----
    Only samples inside the grid (cell >= 0) whose values are finite in every band are
    stored; :meth:`append` returns how many that was.
    """

    def __init__(self, directory, n_bands: int | None = None, chunk_rows: int = 65536):
        self.directory = Path(directory)
        self.chunk_rows = int(chunk_rows)
        meta_path = self.directory / "store.json"
        if meta_path.is_file():
            try:
                meta = json.loads(meta_path.read_text())
                stored_bands = int(meta["n_bands"])
                fmt = meta["format"]
            except (ValueError, KeyError, TypeError):
                raise InputError(meta_path, "not a sample store description") from None
            if fmt != STORE_FORMAT:
                raise InputError(meta_path, f"unknown sample store format {fmt!r}")
            if n_bands is not None and int(n_bands) != stored_bands:
                raise InputError(self.directory, f"sample store holds {stored_bands} bands, "
                                                 f"not {int(n_bands)}")
            self.n_bands = stored_bands
        else:
            if n_bands is None:
                raise InputError(self.directory, "no sample store here (store.json missing)")
            if int(n_bands) != n_bands or int(n_bands) < 1:
                raise ValueError(f"n_bands must be a positive integer, got {n_bands!r}")
            self.n_bands = int(n_bands)
            self.directory.mkdir(parents=True, exist_ok=True)
            meta_path.write_text(json.dumps({"format": STORE_FORMAT, "n_bands": self.n_bands}))
        self._buffer_cells: list[np.ndarray] = []
        self._buffer_values: list[np.ndarray] = []
        self._buffered = 0

    # ---- writing ----------------------------------------------------------------------------

    def append(self, cell_index, values) -> int:
        """Buffer samples (cells (N,), values (N, B)); return how many were kept."""
        cells = np.asarray(cell_index).reshape(-1)
        values = np.asarray(values)
        if values.ndim != 2 or values.shape != (cells.shape[0], self.n_bands):
            raise ValueError(f"values must be (N, {self.n_bands}) with N = {cells.shape[0]}, "
                             f"got {values.shape}")
        if cells.size and cells.max() > np.iinfo(np.int32).max:
            raise ValueError("cell indices exceed int32")
        if values.dtype == np.float32:
            # a float64 row sum of float32 values is finite iff every value is
            finite = np.isfinite(np.add.reduce(values, axis=1, dtype=np.float64))
        else:
            finite = np.isfinite(values).all(axis=1)
        keep = (cells >= 0) & finite
        if keep.all():
            cells = cells.astype(np.int32)
            given = values
            values = np.asarray(values, dtype=np.float32)  # may be the caller's array
            owned = values is not given
        else:
            cells = cells[keep].astype(np.int32, copy=False)
            values = values[keep].astype(np.float32, copy=False)
            owned = True
        if not cells.size:
            return 0
        if not self._buffered and cells.size >= self.chunk_rows:
            # what buffering and flush() would write, without the buffer's copy
            for r0 in range(0, cells.size, self.chunk_rows):
                self._write_chunk(cells[r0:r0 + self.chunk_rows],
                                  values[r0:r0 + self.chunk_rows])
            return int(cells.size)
        self._buffer_cells.append(cells)
        self._buffer_values.append(values if owned else values.copy())
        self._buffered += cells.size
        if self._buffered >= self.chunk_rows:
            self.flush()
        return int(cells.size)

    def flush(self) -> None:
        """Write the buffered samples as chunk files (at most ``chunk_rows`` rows each)."""
        if not self._buffered:
            return
        if len(self._buffer_cells) == 1:
            cells, values = self._buffer_cells[0], self._buffer_values[0]
        else:
            cells = np.concatenate(self._buffer_cells)
            values = np.concatenate(self._buffer_values)
        self._buffer_cells, self._buffer_values, self._buffered = [], [], 0
        for r0 in range(0, cells.size, self.chunk_rows):
            self._write_chunk(cells[r0:r0 + self.chunk_rows], values[r0:r0 + self.chunk_rows])

    def _next_chunk_number(self) -> int:
        numbers = [int(m.group(1)) for m in map(_CHUNK_RE.match, os.listdir(self.directory)) if m]
        return max(numbers, default=-1) + 1

    def _write_chunk(self, cells: np.ndarray, values: np.ndarray) -> None:
        k = self._next_chunk_number()
        # values and band means first, cells last: a chunk whose cells file exists is complete
        with atomic_output(self.directory / f"chunk_{k:06d}_values.npy",
                           self.directory / f"chunk_{k:06d}_mean.npy",
                           self.directory / f"chunk_{k:06d}_cells.npy") as (tmp_v, tmp_m, tmp_c):
            np.save(tmp_v, values)
            np.save(tmp_m, band_means(values))
            np.save(tmp_c, cells)

    def close(self) -> None:
        """Flush; the store stays readable."""
        self.flush()

    def __enter__(self) -> "SampleStore":
        return self

    def __exit__(self, *exc) -> None:
        self.flush()

    # ---- reading ----------------------------------------------------------------------------

    def chunk_paths(self) -> list[tuple[Path, Path]]:
        """``(cells_path, values_path)`` of the complete chunks, in order."""
        found = sorted((int(m.group(1)), m.group(0))
                       for m in map(_CHUNK_RE.match, os.listdir(self.directory)) if m)
        return [(self.directory / name, self.directory / name.replace("_cells.", "_values."))
                for _, name in found]

    def iter_chunks(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Yield ``(cells int32 (n,), values float32 (n, B))`` memory maps, chunk by chunk.

        Buffered samples are flushed first.
        """
        self.flush()
        for cells_path, values_path in self.chunk_paths():
            cells = np.load(cells_path, mmap_mode="r")
            values = np.load(values_path, mmap_mode="r")
            if values.shape != (cells.shape[0], self.n_bands):
                raise InputError(values_path, f"chunk shape {values.shape} does not match "
                                              f"{cells.shape[0]} cells x {self.n_bands} bands")
            yield cells, values

    def iter_index(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Yield ``(cells int32 (n,), band_mean float32 (n,))`` chunk by chunk, without
        reading the spectra.

        ``band_mean`` is :func:`band_means` of the chunk's values, written beside them
        (``chunk_NNNNNN_mean.npy``); a chunk without that file (a store written before it
        existed) has it computed from its values. Buffered samples are flushed first.
        """
        self.flush()
        for cells_path, values_path in self.chunk_paths():
            cells = np.load(cells_path)  # small files: read whole, no memory map
            means_file = mean_path(cells_path)
            if means_file.is_file():
                band_mean = np.load(means_file)
            else:
                values = np.load(values_path, mmap_mode="r")
                if values.shape != (cells.shape[0], self.n_bands):
                    raise InputError(values_path, f"chunk shape {values.shape} does not match "
                                                  f"{cells.shape[0]} cells x {self.n_bands} bands")
                band_mean = band_means(values)
            if band_mean.shape != cells.shape:
                raise InputError(means_file, f"{band_mean.shape[0]} band means for "
                                            f"{cells.shape[0]} cells")
            yield cells, band_mean

    def __len__(self) -> int:
        total = self._buffered
        for cells_path, _ in self.chunk_paths():
            total += np.load(cells_path, mmap_mode="r").shape[0]
        return total

    # ---- combining --------------------------------------------------------------------------

    def extend(self, other: "SampleStore") -> int:
        """Append every chunk of ``other`` to this store (hard links where possible).

        Returns the number of samples added.
        """
        if other.n_bands != self.n_bands:
            raise InputError(other.directory, f"sample store holds {other.n_bands} bands, "
                                              f"not {self.n_bands}")
        if other.directory.resolve() == self.directory.resolve():
            raise ValueError("cannot extend a sample store with itself")
        self.flush()
        other.flush()
        added = 0
        for cells_path, values_path in other.chunk_paths():
            k = self._next_chunk_number()
            pairs = [(values_path, "values"), (cells_path, "cells")]
            if mean_path(cells_path).is_file():
                pairs.insert(1, (mean_path(cells_path), "mean"))
            for src, kind in pairs:
                dst = self.directory / f"chunk_{k:06d}_{kind}.npy"
                tmp = self.directory / f".{dst.name}.link.tmp"
                try:
                    os.link(src, tmp)
                except OSError:
                    shutil.copyfile(src, tmp)
                os.replace(tmp, dst)
            added += np.load(cells_path, mmap_mode="r").shape[0]
        return added


def merge_stores(directory, stores) -> SampleStore:
    """A new store in ``directory`` holding the samples of ``stores`` in order."""
    stores = list(stores)
    if not stores:
        raise ValueError("merge_stores needs at least one store")
    out = SampleStore(directory, stores[0].n_bands)
    for s in stores:
        out.extend(s)
    return out


# --------------------------------------------------------------------------------------------
# Trimmed statistics
# --------------------------------------------------------------------------------------------


def trim_keep_mask(cells: np.ndarray, band_mean: np.ndarray, trim_fraction: float = 0.1
                   ) -> np.ndarray:
    """Which samples survive the outlier trimming (the rule of :func:`trimmed_stats`).

    Parameters
    ----------
    cells : (N,) int
        Flat cell of each sample (all >= 0).
    band_mean : (N,) float
        Each sample's BRDF averaged over the bands.
    trim_fraction : float
        Fraction of each cell's samples to drop, in [0, 1).

    Returns
    -------
    keep : (N,) bool
    """
    if not 0.0 <= trim_fraction < 1.0:
        raise ValueError(f"trim_fraction must be in [0, 1), got {trim_fraction}")
    cells = np.asarray(cells, dtype=np.int64).reshape(-1)
    a = np.asarray(band_mean, dtype=np.float64).reshape(-1)
    n_total = cells.size
    if n_total == 0:
        return np.zeros(0, dtype=bool)
    n_cells = int(cells.max()) + 1
    count = np.bincount(cells, minlength=n_cells)
    start = np.concatenate(([0], np.cumsum(count)[:-1]))
    # Sorting by (cell, key) is a sort by key followed by a stable sort by cell (numpy sorts
    # 16-bit integers stably by radix in O(N)): the order of np.lexsort((key, cells)), at a
    # third of its cost.
    small_cells = cells.astype(np.int16) if n_cells <= np.iinfo(np.int16).max else cells
    # Median per cell: sort by (cell, value) and take the middle one or two.
    by_value = np.argsort(a)  # ties may come in any order: only the values are used
    a_sorted = a[by_value[np.argsort(small_cells[by_value], kind="stable")]]
    del by_value
    occupied = count > 0
    lo = start + (count - 1) // 2
    hi = start + count // 2
    median = np.zeros(n_cells)
    median[occupied] = 0.5 * (a_sorted[lo[occupied]] + a_sorted[hi[occupied]])
    del a_sorted
    distance = np.abs(a - median[cells])
    # Drop the k farthest of each cell; among equal distances the later sample goes first
    # (the stable sorts keep store order among ties, as np.lexsort((index, distance, cells))).
    by_distance = np.argsort(distance, kind="stable")
    del distance
    order = by_distance[np.argsort(small_cells[by_distance], kind="stable")]
    del by_distance
    # The tiny tolerance keeps e.g. 0.1 * 30 = 3.0000000000000004 from rounding the wrong way.
    n_drop = np.floor(trim_fraction * count + 1e-9).astype(np.int64)
    rank = np.empty(n_total, dtype=np.int64)
    rank[order] = np.arange(n_total)
    keep = (rank - start[cells]) < (count - n_drop)[cells]
    return keep


def _check_cells(store: SampleStore, grid: BinGrid, cells: np.ndarray) -> None:
    if cells.size and (cells.max() >= grid.n_cells or cells.min() < 0):
        raise InputError(store.directory, f"sample store holds cell indices outside the "
                                          f"grid of {grid.n_cells} cells")


def trimmed_accumulator(store: SampleStore, grid: BinGrid, trim_fraction: float = 0.1
                        ) -> BrdfAccumulator:
    """The :class:`BrdfAccumulator` of the samples kept by the trimming rule.

    The keep mask comes from each sample's cell and band-averaged value, stored beside the
    spectra (:meth:`SampleStore.iter_index`, 4 + 4 bytes per sample); then one streaming pass
    over the spectra adds the kept samples chunk by chunk. See :func:`trimmed_stats` for the
    rule.
    """
    cells_parts, mean_parts = [], []
    for cells, band_mean in store.iter_index():
        _check_cells(store, grid, cells)
        cells_parts.append(np.array(cells, dtype=np.int32))
        mean_parts.append(np.array(band_mean, dtype=np.float32))
    acc = BrdfAccumulator(grid, store.n_bands)
    if not cells_parts:
        return acc
    all_cells = np.concatenate(cells_parts)
    keep = trim_keep_mask(all_cells, np.concatenate(mean_parts), trim_fraction)
    del mean_parts, cells_parts
    r0 = 0
    for cells, values in store.iter_chunks():
        r1 = r0 + cells.shape[0]
        acc.add(np.where(keep[r0:r1], all_cells[r0:r1], -1), values)
        r0 = r1
    return acc


def trimmed_stats(store: SampleStore, grid: BinGrid, trim_fraction: float = 0.1, ddof: int = 1):
    """Per-cell, per-band statistics of a material's samples after dropping outliers.

    The rule (the paper only says "we have discarded outliers, i.e., 10% of the samples"):

    1. each sample's spectrum is reduced to its band average ``a`` (float64 mean of the
       float32 values, stored as float32);
    2. per cell, the median ``m`` of ``a`` over the cell's ``n`` samples is taken (the mean of
       the two middle values when ``n`` is even);
    3. the ``k = floor(trim_fraction * n)`` samples with the largest ``|a - m|`` are dropped
       whole (all bands); among equal distances the sample stored later is dropped first. With
       the default 0.1 a cell loses nothing below 10 samples, one sample at 10-19, and so on;
    4. the count, mean and standard deviation (``ddof``; 1 = sample std) of the kept samples
       are computed per cell and band.

    Memory: besides one chunk of the store, O(N) scalars (int32 cell, float32 band mean, and
    the int64 sort permutations of N samples); the spectra are never all in memory.

    Returns
    -------
    count_kept : (I, T, P) int64
    mean : (I, T, P, B) float64, NaN for empty cells
    std : (I, T, P, B) float64, NaN where ``count_kept <= ddof``
    """
    acc = trimmed_accumulator(store, grid, trim_fraction)
    return acc.count.copy(), acc.mean(), acc.std(ddof)


def trimmed_stats_bounded(store: SampleStore, grid: BinGrid, work_dir,
                          trim_fraction: float = 0.1, max_group: int = 1_000_000, ddof: int = 1):
    """:func:`trimmed_stats` with memory bounded by ``max_group`` samples.

    The same rule and the same result (tested equal). The keep mask is decided from each
    sample's cell and band average, which the store keeps beside the spectra
    (:meth:`SampleStore.iter_index`, 8 bytes per sample), so the spectra are read once, by
    the final pass that adds the kept samples. The cells are trimmed in groups of
    consecutive cells holding at most ``max_group`` samples (a cell with more is a group of
    its own), each group with :func:`.trim_keep_mask` on its samples in store order; the keep
    mask goes to ``work_dir`` on disk. Memory: one chunk, plus ~50 bytes x the largest group,
    instead of ~50 bytes x every sample of the material.

    Returns
    -------
    count_kept (I, T, P) int64, mean and std (I, T, P, B) float64 (NaN where undefined)
    """
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    counts = np.zeros(grid.n_cells, dtype=np.int64)
    index = []  # the cells and band means while they fit in one group (read once, then)
    for cells, band_mean in store.iter_index():
        _check_cells(store, grid, cells)
        counts += np.bincount(cells, minlength=grid.n_cells)
        if index is not None:
            index.append((cells, band_mean))
            if int(counts.sum()) > max_group:
                index = None
    acc = BrdfAccumulator(grid, store.n_bands)
    total = int(counts.sum())
    if total == 0:
        return acc.count.copy(), acc.mean(), acc.std(ddof)
    keep = np.lib.format.open_memmap(work / "keep.npy", mode="w+", dtype=bool, shape=(total,))
    # groups of consecutive cells of at most max_group samples
    bounds, c0, running = [], 0, 0
    for c in range(grid.n_cells):
        if running and running + counts[c] > max_group:
            bounds.append((c0, c))
            c0, running = c, 0
        running += int(counts[c])
    bounds.append((c0, grid.n_cells))
    for lo, hi in bounds:
        if not counts[lo:hi].any():
            continue
        sel_cells, sel_mean, sel_index = [], [], []
        start = 0
        for cells, band_mean in (index if index is not None else store.iter_index()):
            if lo == 0 and hi == grid.n_cells:  # one group: every sample
                where = np.arange(cells.shape[0])
            else:
                where = np.nonzero((cells >= lo) & (cells < hi))[0]
            sel_cells.append(np.asarray(cells[where], dtype=np.int64))
            sel_mean.append(np.asarray(band_mean[where]))
            sel_index.append(where + start)
            start += cells.shape[0]
        g_cells = np.concatenate(sel_cells)
        kept = trim_keep_mask(g_cells, np.concatenate(sel_mean), trim_fraction)
        keep[np.concatenate(sel_index)[kept]] = True
        del g_cells, kept, sel_cells, sel_mean, sel_index
    start = 0
    for cells, values in store.iter_chunks():
        stop = start + cells.shape[0]
        acc.add(np.where(keep[start:stop], cells, -1), values)
        start = stop
    del keep, index
    return acc.count.copy(), acc.mean(), acc.std(ddof)
