# SPDX-License-Identifier: GPL-3.0-or-later
"""Benchmark of the per-sample stage functions against their previous implementations.

Issue 10 (throughput): the per-chunk reducers of the pipeline. Each function is timed on
arrays like one chunk of the paper-scale survey (160,000 samples, 200 bands, 8 materials)
against the implementation it replaced, kept below as the baseline and measured in the same
run; the script prints both times (best of ``--repeat``, process CPU time, so that other
processes on a shared machine disturb it less), the ratio, and whether the results are
identical. The forecast reducer gains more the more chunks it has seen (most samples then
fall in occupied cells), so ``--chunks`` matters for it. OpenBLAS threads spin in process
time on a loaded machine; ``OPENBLAS_NUM_THREADS=1`` steadies the figures. Usage:

    .venv/bin/python bench/bench_reducers.py [--samples 160000] [--bands 200] [--repeat 5]
                                             [--chunks 8]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from spectral_brdf.core import binning, dsm, forecast, frames, gaps
from spectral_brdf.core.binning import BinGrid, BrdfAccumulator, SampleStore
from spectral_brdf.core.io.georef import Affine
from spectral_brdf.core.statistics import normal_angles

# --------------------------------------------------------------------------------------------
# The previous implementations (the baselines)
# --------------------------------------------------------------------------------------------


def old_local_angles(w_i, w_o, n):
    def unit_rows(v):
        a = np.atleast_2d(np.asarray(v, dtype=np.float64))
        with np.errstate(invalid="ignore", divide="ignore"):
            return a / np.linalg.norm(a, axis=1, keepdims=True)

    def rowdot(a, b):
        return np.einsum("ij,ij->i", a, b)

    w_i, w_o, n = np.broadcast_arrays(*(np.atleast_2d(np.asarray(v, dtype=np.float64))
                                        for v in (w_i, w_o, n)))
    wi, z = np.broadcast_arrays(unit_rows(w_i), unit_rows(n))
    x = wi - rowdot(wi, z)[:, None] * z
    norm = np.linalg.norm(x, axis=1)
    degenerate = norm < 1e-9
    if np.any(degenerate):
        zd = z[degenerate]
        fallback = np.array([0.0, 1.0, 0.0]) - zd[:, 1:2] * zd
        along_north = np.linalg.norm(fallback, axis=1) < 1e-9
        fallback[along_north] = np.array([1.0, 0.0, 0.0]) - zd[along_north, 0:1] * zd[along_north]
        x = x.copy()
        x[degenerate] = fallback
        norm = np.linalg.norm(x, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        x = x / norm[:, None]
    y = np.cross(z, x)
    z = np.array(z)

    def to_local(v):
        vv, xx, yy, zz = np.broadcast_arrays(v, x, y, z)
        return np.stack([rowdot(vv, xx), rowdot(vv, yy), rowdot(vv, zz)], axis=1)

    li, lo = to_local(w_i), to_local(w_o)
    theta_i = np.degrees(np.arctan2(np.hypot(li[:, 0], li[:, 1]), li[:, 2]))
    theta_o = np.degrees(np.arctan2(np.hypot(lo[:, 0], lo[:, 1]), lo[:, 2]))
    phi_o = np.mod(np.degrees(np.arctan2(lo[:, 1], lo[:, 0])), 360.0)
    phi_o[phi_o >= 360.0] = 0.0
    return theta_i, theta_o, phi_o


def old_cell_index(grid: BinGrid, theta_i_deg, theta_o_deg, phi_o_deg):
    ti, to, po = np.broadcast_arrays(np.asarray(theta_i_deg, dtype=np.float64),
                                     np.asarray(theta_o_deg, dtype=np.float64),
                                     np.asarray(phi_o_deg, dtype=np.float64))
    n_i, n_t, n_p = grid.shape
    i = np.searchsorted(np.asarray(grid.theta_i_edges_deg), ti, side="right") - 1
    t = np.minimum(np.searchsorted(grid.theta_o_edges_deg, to, side="right") - 1, n_t - 1)
    with np.errstate(invalid="ignore"):
        wrapped = np.mod(po, 360.0)
    wrapped = np.where(wrapped >= 360.0, 0.0, wrapped)
    p = np.minimum(np.searchsorted(grid.phi_o_edges_deg, wrapped, side="right") - 1, n_p - 1)
    inside = ((ti >= grid.theta_i_edges_deg[0]) & (ti < grid.theta_i_edges_deg[-1])
              & (to >= 0.0) & (to <= 90.0) & np.isfinite(wrapped))
    return np.where(inside, (i * n_t + t) * n_p + p, -1).astype(np.int64)


class OldForecastReducer(forecast.ForecastReducer):
    def add(self, normals32, views32):
        n = np.asarray(normals32, dtype=np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            nc = n / np.linalg.norm(n, axis=1, keepdims=True)
        wc = np.asarray(views32, dtype=np.float64)
        facing = (np.einsum("ij,ij->i", nc, wc) > 0) & np.isfinite(nc).all(axis=1)
        theta_n, phi_n = normal_angles(nc)
        keep = np.zeros(n.shape[0], dtype=bool)
        for f, s in enumerate(self.suns):
            idx = np.nonzero(facing & (nc @ s >= self.min_cos_i))[0]
            if idx.size == 0:
                continue
            theta_i, theta_o, phi_o = old_local_angles(s, wc[idx], nc[idx])
            for occ, cells in ((self.occupied[f],
                                old_cell_index(self.grid, theta_i, theta_o, phi_o)),
                               (self.normal_occupied[f],
                                old_cell_index(self.grid, theta_i, theta_n[idx], phi_n[idx]))):
                inside = cells >= 0
                c, who = cells[inside], idx[inside]
                new = ~occ[c]
                first_cells, first = np.unique(c[new], return_index=True)
                keep[who[new][first]] = True
                occ[first_cells] = True
        if keep.any():
            self.kept_normals.append(np.asarray(normals32)[keep])
            self.kept_views.append(np.asarray(views32)[keep])


def _old_one_hot(rows, n_rows):
    n = rows.shape[0]
    return sp.csc_matrix((np.ones(n), rows, np.arange(n + 1)), shape=(n_rows, n))


def _old_batch_moments(group, n_groups, values, block_rows=4096):
    n_rows, n_bands = values.shape
    discard = n_groups
    buf = np.empty((min(block_rows, n_rows), n_bands))
    total = np.zeros((n_groups + 1, n_bands))
    for r0 in range(0, n_rows, block_rows):
        rows = group[r0:r0 + block_rows]
        block = buf[:rows.shape[0]]
        np.copyto(block, values[r0:r0 + block_rows])
        rows[~np.isfinite(block.sum(axis=1))] = -1
        total += _old_one_hot(np.where(rows >= 0, rows, discard), n_groups + 1) @ block
    used = group >= 0
    count = np.bincount(group[used], minlength=n_groups).astype(np.int64)
    mean = total / np.maximum(np.append(count, 1), 1)[:, None]
    m2 = np.zeros((n_groups + 1, n_bands))
    for r0 in range(0, n_rows, block_rows):
        rows = np.where(group[r0:r0 + block_rows] >= 0, group[r0:r0 + block_rows], discard)
        dev = buf[:rows.shape[0]]
        np.take(mean, rows, axis=0, out=dev, mode="clip")
        with np.errstate(invalid="ignore", over="ignore"):
            np.subtract(values[r0:r0 + block_rows], dev, out=dev)
            np.square(dev, out=dev)
        m2 += _old_one_hot(rows, n_groups + 1) @ dev
    return count, mean[:n_groups], m2[:n_groups]


class OldAccumulator(BrdfAccumulator):
    def add(self, cell_index, values):
        cells = np.asarray(cell_index).reshape(-1)
        values = np.asarray(values)
        inside = cells >= 0
        if not inside.any():
            return 0
        present, compact = np.unique(cells[inside], return_inverse=True)
        group = np.full(cells.shape[0], -1, dtype=np.int64)
        group[inside] = compact.reshape(-1)
        n_b, mean_b, m2_b = _old_batch_moments(group, present.size, values)
        nonempty = n_b > 0
        self._merge_rows(present[nonempty], n_b[nonempty], mean_b[nonempty], m2_b[nonempty])
        return int(n_b.sum())


class OldStore(SampleStore):
    """The store without band means: append, flush and chunk writing as before."""

    def append(self, cell_index, values):
        cells = np.asarray(cell_index).reshape(-1)
        values = np.asarray(values)
        keep = (cells >= 0) & np.isfinite(values).all(axis=1)
        cells = cells[keep].astype(np.int32)
        values = values[keep].astype(np.float32)
        if cells.size:
            self._buffer_cells.append(cells)
            self._buffer_values.append(values)
            self._buffered += cells.size
            if self._buffered >= self.chunk_rows:
                self.flush()
        return int(cells.size)

    def flush(self):
        if not self._buffered:
            return
        cells = np.concatenate(self._buffer_cells)
        values = np.concatenate(self._buffer_values)
        self._buffer_cells, self._buffer_values, self._buffered = [], [], 0
        for r0 in range(0, cells.size, self.chunk_rows):
            k = self._next_chunk_number()
            np.save(self.directory / f"chunk_{k:06d}_values.npy", values[r0:r0 + self.chunk_rows])
            np.save(self.directory / f"chunk_{k:06d}_cells.npy", cells[r0:r0 + self.chunk_rows])


def old_trim_keep_mask(cells, band_mean, trim_fraction=0.1):
    cells = np.asarray(cells, dtype=np.int64).reshape(-1)
    a = np.asarray(band_mean, dtype=np.float64).reshape(-1)
    n_total = cells.size
    if n_total == 0:
        return np.zeros(0, dtype=bool)
    n_cells = int(cells.max()) + 1
    count = np.bincount(cells, minlength=n_cells)
    start = np.concatenate(([0], np.cumsum(count)[:-1]))
    a_sorted = a[np.lexsort((a, cells))]
    occupied = count > 0
    lo, hi = start + (count - 1) // 2, start + count // 2
    median = np.zeros(n_cells)
    median[occupied] = 0.5 * (a_sorted[lo[occupied]] + a_sorted[hi[occupied]])
    distance = np.abs(a - median[cells])
    order = np.lexsort((np.arange(n_total), distance, cells))
    n_drop = np.floor(trim_fraction * count + 1e-9).astype(np.int64)
    rank = np.empty(n_total, dtype=np.int64)
    rank[order] = np.arange(n_total)
    return (rank - start[cells]) < (count - n_drop)[cells]


def old_trimmed_stats_bounded(store, grid, work_dir, trim_fraction=0.1, max_group=1_000_000):
    """Three reads of the store: band means to work_dir, the groups, the final pass."""
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    counts = np.zeros(grid.n_cells, dtype=np.int64)
    parts = []
    for k, (cells, values) in enumerate(store.iter_chunks()):
        band_mean = np.empty(cells.shape[0], dtype=np.float32)
        for r0 in range(0, cells.shape[0], 8192):
            band_mean[r0:r0 + 8192] = np.mean(values[r0:r0 + 8192], axis=1, dtype=np.float64)
        np.save(work / f"band_mean_{k:06d}.npy", band_mean)
        counts += np.bincount(cells, minlength=grid.n_cells)
        parts.append(work / f"band_mean_{k:06d}.npy")
    acc = OldAccumulator(grid, store.n_bands)
    total = int(counts.sum())
    keep = np.lib.format.open_memmap(work / "keep.npy", mode="w+", dtype=bool, shape=(total,))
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
        sel_cells, sel_mean, sel_index, start = [], [], [], 0
        for (cells, _), path in zip(store.iter_chunks(), parts):
            where = np.nonzero((cells >= lo) & (cells < hi))[0]
            sel_cells.append(np.asarray(cells[where], dtype=np.int64))
            sel_mean.append(np.load(path, mmap_mode="r")[where])
            sel_index.append(where + start)
            start += cells.shape[0]
        kept = old_trim_keep_mask(np.concatenate(sel_cells), np.concatenate(sel_mean),
                                  trim_fraction)
        keep[np.concatenate(sel_index)[kept]] = True
    start = 0
    for cells, values in store.iter_chunks():
        stop = start + cells.shape[0]
        acc.add(np.where(keep[start:stop], cells, -1), values)
        start = stop
    return acc.count.copy(), acc.mean(), acc.std(1)


def old_unsupported(support: gaps.CloudSupport, xy):
    q = np.asarray(xy, dtype=np.float64)
    out = np.ones(q.shape[0], dtype=bool)
    finite = np.isfinite(q).all(axis=1)
    dist, _ = support.tree.query(q[finite], k=1, distance_upper_bound=support.max_gap_m)
    out[finite] = ~(dist <= support.max_gap_m)
    return out


def old_sample_dsm(grid, transform, x, y, edge_step_m=1.0):
    col, row = transform.map_to_pixel(x, y)
    rows, cols = grid.shape
    outside = ~((col >= 0) & (col <= cols) & (row >= 0) & (row <= rows))
    with np.errstate(invalid="ignore"):
        r0, r1, c0, c1, fu, fv = dsm._bilinear_weights(grid.shape, col, row)
        h00, h01 = grid[r0, c0].astype(np.float64), grid[r0, c1].astype(np.float64)
        h10, h11 = grid[r1, c0].astype(np.float64), grid[r1, c1].astype(np.float64)
        z = (h00 * (1 - fu) + h01 * fu) * (1 - fv) + (h10 * (1 - fu) + h11 * fu) * fv
        own = grid[np.clip(np.floor(row).astype(np.int64), 0, rows - 1),
                   np.clip(np.floor(col).astype(np.int64), 0, cols - 1)].astype(np.float64)
    use_own = np.isnan(z)
    hi = np.fmax(np.fmax(h00, h01), np.fmax(h10, h11))
    use_own |= hi - np.fmin(np.fmin(h00, h01), np.fmin(h10, h11)) > edge_step_m
    return np.where(outside, np.nan, np.where(use_own, own, z))


# --------------------------------------------------------------------------------------------
# Data like one chunk, and the runs
# --------------------------------------------------------------------------------------------


def _chunk(rng, n, n_bands, grid):
    """Normals near up, views from a flight line 120 m above, skewed cells, BRDF spectra."""
    normals = rng.normal(size=(n, 3)) * [0.35, 0.35, 1.0]
    normals[:, 2] = np.abs(normals[:, 2])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    across = rng.uniform(-60.0, 60.0, n)
    views = np.column_stack([across, rng.normal(0.0, 2.0, n), np.full(n, 120.0)])
    views /= np.linalg.norm(views, axis=1, keepdims=True)
    weights = rng.gamma(0.5, size=grid.n_cells)
    cells = rng.choice(grid.n_cells, n, p=weights / weights.sum())
    values = (rng.random((n, n_bands), dtype=np.float32) * 0.3 + 0.05).astype(np.float32)
    return normals, views, cells, values


def _best(fn, repeat):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t0)
    return best, out


def _same(a, b) -> bool:
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return bool(np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True))


def _row(name, t_old, t_new, same):
    print(f"  {name:40s} {t_old * 1e3:9.1f} ms {t_new * 1e3:9.1f} ms  {t_old / t_new:5.2f}x  "
          f"{'identical' if same else 'DIFFERENT'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=160_000, help="samples in one chunk")
    ap.add_argument("--bands", type=int, default=200)
    ap.add_argument("--materials", type=int, default=8)
    ap.add_argument("--chunks", type=int, default=4, help="chunks for the store and forecast")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    grid = BinGrid()
    n, nb, rep = args.samples, args.bands, args.repeat
    normals, views, cells, values = _chunk(rng, n, nb, grid)
    sun = np.asarray(forecast.plan_flights(54.62, 137.51, 1)[0].sun_vector)
    per_mat = n // args.materials
    print(f"{n} samples x {nb} bands per chunk, {args.materials} materials, grid "
          f"{grid.shape}; best of {rep}, process CPU time")
    print(f"  {'function':40s} {'before':>12s} {'after':>12s}  ratio")

    wi = np.broadcast_to(sun, (n, 3))
    t_o, r_o = _best(lambda: old_local_angles(wi, views, normals), rep)
    t_n, r_n = _best(lambda: frames.local_angles(wi, views, normals), rep)
    _row("frames.local_angles", t_o, t_n, _same(r_o, r_n))
    ti, to, po = r_n

    t_o, c_o = _best(lambda: old_cell_index(grid, ti, to, po), rep)
    t_n, c_n = _best(lambda: grid.cell_index(ti, to, po), rep)
    _row("BinGrid.cell_index", t_o, t_n, _same(c_o, c_n))

    t_o, r_o = _best(lambda: normal_angles(normals), rep)  # unchanged: for scale
    print(f"  {'statistics.normal_angles (unchanged)':40s} {t_o * 1e3:9.1f} ms")

    plan = forecast.plan_flights(54.62, 137.51, 4)
    batches = []
    for k in range(args.chunks):
        nk, vk, _, _ = _chunk(rng, n, 1, grid)
        batches += [(nk[m::args.materials].astype(np.float32),
                     vk[m::args.materials].astype(np.float32)) for m in range(args.materials)]

    def run_forecast(cls):
        red = cls(grid, plan)
        for nk, vk in batches:
            red.add(nk, vk)
        return red.occupied, red.normal_occupied, red.samples()

    t_o, r_o = _best(lambda: run_forecast(OldForecastReducer), max(1, rep // 2))
    t_n, r_n = _best(lambda: run_forecast(forecast.ForecastReducer), max(1, rep // 2))
    _row(f"ForecastReducer.add ({len(batches)} calls)", t_o, t_n, _same(r_o, r_n))

    def run_acc(cls):
        acc = cls(grid, nb)
        for m in range(args.materials):
            acc.add(cells[m * per_mat:(m + 1) * per_mat], values[m * per_mat:(m + 1) * per_mat])
        return acc.count, acc.mean_, acc.m2

    t_o, r_o = _best(lambda: run_acc(OldAccumulator), rep)
    t_n, r_n = _best(lambda: run_acc(BrdfAccumulator), rep)
    _row(f"BrdfAccumulator.add ({args.materials} calls)", t_o, t_n, _same(r_o, r_n))

    tmp = Path(tempfile.mkdtemp(prefix="bench_reducers_"))
    try:
        def fill(cls, name):
            store = cls(tmp / name, nb, chunk_rows=8192)
            for _ in range(args.chunks):
                for m in range(args.materials):
                    sl = slice(m * per_mat, (m + 1) * per_mat)
                    store.append(cells[sl], values[sl])
            store.flush()
            return store

        runs = {}
        for label, cls in (("old", OldStore), ("new", SampleStore)):
            best_fill = best_trim = best_groups = np.inf
            for k in range(max(1, rep // 2)):
                t0 = time.process_time()
                store = fill(cls, f"{label}{k}")
                t1 = time.process_time()
                if label == "old":
                    res = old_trimmed_stats_bounded(store, grid, tmp / f"t{label}{k}")
                    t2 = time.process_time()
                    res_g = old_trimmed_stats_bounded(store, grid, tmp / f"g{label}{k}",
                                                      max_group=n // 3)
                else:
                    res = binning.trimmed_stats_bounded(store, grid, tmp / f"t{label}{k}")
                    t2 = time.process_time()
                    res_g = binning.trimmed_stats_bounded(store, grid, tmp / f"g{label}{k}",
                                                          max_group=n // 3)
                t3 = time.process_time()
                best_fill = min(best_fill, t1 - t0)
                best_trim = min(best_trim, t2 - t1)
                best_groups = min(best_groups, t3 - t2)
                shutil.rmtree(tmp / f"{label}{k}")
            runs[label] = (best_fill, best_trim, best_groups, res, res_g)
        o, w = runs["old"], runs["new"]
        samples = args.chunks * args.materials * per_mat
        _row(f"SampleStore.append+flush ({samples} smp)", o[0], w[0], True)
        _row("trimmed_stats_bounded (one group)", o[1], w[1], _same(o[3], w[3]))
        _row("trimmed_stats_bounded (groups)", o[2], w[2], _same(o[4], w[4]))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    a = rng.random(n).astype(np.float32).astype(np.float64)
    t_o, r_o = _best(lambda: old_trim_keep_mask(cells, a), rep)
    t_n, r_n = _best(lambda: binning.trim_keep_mask(cells, a), rep)
    _row("trim_keep_mask", t_o, t_n, _same(r_o, r_n))

    cloud = rng.uniform(0.0, 150.0, (1_000_000, 2))
    cloud = cloud[~((cloud[:, 0] > 50) & (cloud[:, 0] < 60) & (cloud[:, 1] > 50)
                    & (cloud[:, 1] < 70))]  # a hole
    support = gaps.CloudSupport(cloud)
    side = int(np.sqrt(n))
    r, c = np.mgrid[0:side, 0:side]
    xy = np.column_stack([c.ravel() * 0.3 + 5.0, r.ravel() * 0.3 + 5.0])
    t_o, r_o = _best(lambda: old_unsupported(support, xy), rep)
    t_n, r_n = _best(lambda: support.unsupported(xy), rep)
    _row("CloudSupport.unsupported", t_o, t_n, _same(r_o, r_n))

    raster = (rng.random((1500, 1500)) * 3).astype(np.float32)
    raster[100:200, 300:400] = np.nan
    transform = Affine(0.0, 0.1, 0.0, 150.0, 0.0, -0.1)
    t_o, r_o = _best(lambda: old_sample_dsm(raster, transform, xy[:, 0], xy[:, 1]), rep)
    t_n, r_n = _best(lambda: dsm.sample_heights(raster, xy, transform), rep)
    _row("dsm.sample_heights", t_o, t_n, _same(r_o, r_n))


if __name__ == "__main__":
    main()
