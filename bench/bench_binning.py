# SPDX-License-Identifier: GPL-3.0-or-later
"""Benchmark of BrdfAccumulator.add against other vectorised group-by reductions.

Every strategy computes the same exact two-pass per-cell, per-band count, mean and sum of
squared deviations (m2) of N samples x B bands in float64, over row blocks; the baselines are
measured in the same run and the script prints times and ratios, plus the agreement of the
results. It also times trimmed_stats on a disk store. Usage:

    .venv/bin/python bench/bench_binning.py [--samples 1000000] [--bands 200] [--store 200000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from spectral_brdf.core.binning import BinGrid, BrdfAccumulator, SampleStore, trimmed_stats

BLOCK = 4096


def _two_pass(cells, values, n_cells, reduce_block):
    n_bands = values.shape[1]
    count = np.bincount(cells, minlength=n_cells)
    total = np.zeros((n_cells, n_bands))
    for r0 in range(0, cells.size, BLOCK):
        total += reduce_block(cells[r0:r0 + BLOCK], values[r0:r0 + BLOCK].astype(np.float64),
                              n_cells)
    mean = total / np.maximum(count, 1)[:, None]
    m2 = np.zeros((n_cells, n_bands))
    for r0 in range(0, cells.size, BLOCK):
        c = cells[r0:r0 + BLOCK]
        dev = values[r0:r0 + BLOCK] - mean[c]
        m2 += reduce_block(c, dev * dev, n_cells)
    return count, mean, m2


def _bincount_block(c, x, n_cells):
    n_bands = x.shape[1]
    flat = (c[:, None] * n_bands + np.arange(n_bands)).ravel()
    sums = np.bincount(flat, weights=x.ravel(), minlength=n_cells * n_bands)
    return sums.reshape(n_cells, n_bands)


def _add_at_block(c, x, n_cells):
    out = np.zeros((n_cells, x.shape[1]))
    np.add.at(out, c, x)
    return out


def _sort_reduceat_block(c, x, n_cells):
    order = np.argsort(c, kind="stable")
    cs = c[order]
    starts = np.flatnonzero(np.r_[True, cs[1:] != cs[:-1]])
    out = np.zeros((n_cells, x.shape[1]))
    out[cs[starts]] = np.add.reduceat(x[order], starts, axis=0)
    return out


def _time(fn, repeat=2):
    best = np.inf
    result = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--bands", type=int, default=200)
    ap.add_argument("--store", type=int, default=200_000, help="samples for trimmed_stats")
    args = ap.parse_args()
    grid = BinGrid()
    rng = np.random.default_rng(0)
    cells = rng.integers(0, grid.n_cells, args.samples)
    values = rng.random((args.samples, args.bands), dtype=np.float32)
    print(f"{args.samples} samples x {args.bands} bands, {grid.n_cells} cells")

    def ours():
        acc = BrdfAccumulator(grid, args.bands)
        acc.add(cells, values)
        return (acc.count.reshape(-1), acc.mean_.reshape(grid.n_cells, -1),
                acc.m2.reshape(grid.n_cells, -1))

    t_ours, r_ours = _time(ours)
    print(f"  BrdfAccumulator.add (sparse one-hot)  {t_ours:7.2f} s   1.00x")
    for name, block in (("np.bincount, flat cell*B+band", _bincount_block),
                        ("argsort + np.add.reduceat", _sort_reduceat_block),
                        ("np.add.at", _add_at_block)):
        t, r = _time(lambda: _two_pass(cells, values, grid.n_cells, block), repeat=1)
        err = max(np.max(np.abs(r[1] - r_ours[1]) / np.abs(r_ours[1]).max()),
                  np.max(np.abs(r[2] - r_ours[2]) / np.abs(r_ours[2]).max()))
        print(f"  {name:36s}  {t:7.2f} s   {t / t_ours:4.2f}x slower   max rel diff {err:.1e}")

    with tempfile.TemporaryDirectory() as tmp:
        store = SampleStore(Path(tmp) / "s", args.bands)
        for r0 in range(0, args.store, 50_000):
            n = min(50_000, args.store - r0)
            store.append(cells[r0:r0 + n], values[r0:r0 + n])
        store.flush()
        t_trim, _ = _time(lambda: trimmed_stats(store, grid), repeat=1)
        t_add, _ = _time(lambda: BrdfAccumulator(grid, args.bands).add(cells[:args.store],
                                                                         values[:args.store]),
                         repeat=1)
        print(f"trimmed_stats on a {args.store}-sample store: {t_trim:.2f} s, "
              f"{t_trim / t_add:.2f}x one in-memory add of the same samples")


if __name__ == "__main__":
    main()
