# SPDX-License-Identifier: GPL-3.0-or-later
"""Benchmark of the normal stage alone: normals per DSM cell against the per-sample kNN path.

On the synthetic ``paper`` survey (cached under ``bench/results/paper`` by
bench/bench_pipeline.py; generated here if missing), with the pipeline's DSM (cell = the swath
GSD, over the swaths' footprints) and geometry rules, in the same run:

* ``cells``: :func:`core.cell_normals.cell_normals` (the moment images, O(cells)), then
  ``CellNormals.lookup`` for every swath pixel on a finite, step-free DSM cell (the lazy kNN
  path included), in chunks of 128,000 samples;
* ``knn``: ``estimate_normals(..., return_quality=True, return_support=True)`` +
  ``refine_normals`` per sample (the pipeline's default) on ``--knn-samples`` of those pixels,
  scaled to all of them.

Prints wall and CPU times, the share of cells left to the kNN path and why, the memory kept and
the transient peak of the precomputation (RSS polled), and the CPU ratio. docs/GEOMETRY.md,
"Normals per DSM cell", has the figures. Usage:

    .venv/bin/python bench/bench_cell_normals.py [--knn-samples 300000] [--survey DIR]
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _rss_mb() -> float:
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--knn-samples", type=int, default=300_000)
    p.add_argument("--survey", type=Path, default=HERE / "results" / "paper",
                   help="folder of the paper survey (made there if missing)")
    args = p.parse_args()
    from bench_pipeline import _ensure_survey
    from spectral_brdf.core import cell_normals, dsm, gaps, geometry, limits, normals
    from spectral_brdf.core.io.cube import open_cube
    from spectral_brdf.core.io.pointcloud import read_point_cloud
    from spectral_brdf.core.io.survey import load_survey

    survey = load_survey(_ensure_survey(args.survey, "paper"))
    cloud = read_point_cloud(survey.point_cloud.path, origin="auto")
    origin = cloud.origin
    cubes = [open_cube(s.path) for s in survey.swaths]
    index = normals.build_neighbour_index(cloud.xyz)
    # the DSM and rules as core/pipeline.py's _run makes them
    fp = limits.footprint_bounds(cubes, 0.0)
    bounds = dsm.dsm_window(cloud.xyz, (fp[0] - origin[0], fp[1] - origin[1],
                                        fp[2] - origin[0], fp[3] - origin[1]))
    outside = 0 if bounds is None else limits.count_outside(cloud.xyz, bounds)
    lo, hi = ((cloud.xyz.min(axis=0), cloud.xyz.max(axis=0)) if bounds is None
              else (bounds[:2], bounds[2:]))
    area = (hi[0] - lo[0]) * (hi[1] - lo[1])
    gsd = min(abs(v) for v in cubes[0].transform.pixel_size_m)
    spacing = (area / max(cloud.count - outside, 1)) ** 0.5
    cell = float(min(max(2.0 * spacing, 0.05), max(gsd, 0.05)))
    support = gaps.CloudSupport(cloud.xyz, survey.geometry.max_point_gap_m, path=cloud.path)
    grid, tr = dsm.rasterize_dsm(cloud.xyz, cell, max_fill_distance_m=support.max_gap_m,
                                 bounds=bounds)
    rules = geometry.geometry_rules(index, cloud.count, area, survey.brdf.knn)
    step = dsm.height_step_raster(grid, 0.5)
    cells, xys = [], []
    for cube in cubes:
        rr, cc = np.mgrid[0:cube.lines, 0:cube.samples]
        x, y = cube.transform.pixel_to_map(cc.ravel() + 0.5, rr.ravel() + 0.5)
        x, y = x - origin[0], y - origin[1]
        sr, sc = dsm.cell_of(tr, grid.shape, x, y)
        ok = np.isfinite(grid[sr, sc]) & ~step[sr, sc]
        cells.append((sr[ok], sc[ok]))
        xys.append(np.column_stack([x[ok], y[ok]]))
        del rr, cc, x, y, sr, sc, ok
    n_samples = sum(c[0].size for c in cells)
    print(f"{cloud.count:,} points, DSM {grid.shape[0]} x {grid.shape[1]} = {grid.size:,} cells "
          f"of {cell:g} m, kNN radius {rules.knn_radius_m:.3f} m, {n_samples:,} samples",
          flush=True)

    peak, stop = [0.0], [False]

    def poll():
        while not stop[0]:
            peak[0] = max(peak[0], _rss_mb())
            time.sleep(0.005)

    base = _rss_mb()
    watcher = threading.Thread(target=poll)
    watcher.start()
    t0, c0 = time.perf_counter(), time.process_time()
    cn = cell_normals.cell_normals(cloud.xyz, grid, tr, rules, index)
    pre_wall, pre_cpu = time.perf_counter() - t0, time.process_time() - c0
    stop[0] = True
    watcher.join()
    kept = _rss_mb() - base
    t0, c0 = time.perf_counter(), time.process_time()
    for sr, sc in cells:
        for s in range(0, sr.size, 128_000):
            cn.lookup(sr[s:s + 128_000], sc[s:s + 128_000])
    look_wall, look_cpu = time.perf_counter() - t0, time.process_time() - c0
    pending = sum(cn.pending_reasons.values())
    reasons = ", ".join(f"{k} {100 * v / grid.size:.1f} %" for k, v in cn.pending_reasons.items())
    print(f"cells: precomputation {pre_wall:.2f} s wall, {pre_cpu:.2f} s CPU "
          f"({1e6 * pre_cpu / grid.size:.2f} us a cell); left to the kNN path "
          f"{100 * pending / grid.size:.1f} % ({reasons}); memory kept {kept:.0f} MB "
          f"(arrays {cn.nbytes / 1e6:.0f} MB), transient +{peak[0] - base:.0f} MB over "
          f"{base:.0f} MB", flush=True)
    print(f"cells: lookups {look_wall:.2f} s wall, {look_cpu:.2f} s CPU ({cn.knn_cells:,} cells "
          f"by the kNN path); total {pre_cpu + look_cpu:.2f} s CPU, "
          f"{1e6 * (pre_cpu + look_cpu) / n_samples:.2f} s CPU per 1 M samples", flush=True)

    rng = np.random.default_rng(0)
    xy = np.concatenate(xys)
    xy = xy[rng.choice(xy.shape[0], min(args.knn_samples, xy.shape[0]), replace=False)]
    pos = np.column_stack([xy, dsm.sample_heights(grid, xy, tr)])
    t0, c0 = time.perf_counter(), time.process_time()
    n0, sv0, _ = normals.estimate_normals(index, pos, k=rules.knn, return_quality=True,
                                          return_support=True)
    geometry.refine_normals(index, grid, tr, pos, n0, sv0, rules)
    knn_wall, knn_cpu = time.perf_counter() - t0, time.process_time() - c0
    per_cpu = knn_cpu / pos.shape[0]
    print(f"knn: {1e6 * knn_wall / pos.shape[0]:.2f} us wall, {1e6 * per_cpu:.2f} us CPU a "
          f"sample ({pos.shape[0]:,} samples): {per_cpu * n_samples:.1f} s CPU for all")
    print(f"normal stage CPU, knn / cells: {per_cpu * n_samples / (pre_cpu + look_cpu):.2f}x")


if __name__ == "__main__":
    main()
