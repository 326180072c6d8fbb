# SPDX-License-Identifier: GPL-3.0-or-later
"""Benchmark: kNN-30 PCA normals on 1,000,000 points, ours against Open3D, in one run.

Both get the SAME points in the SAME order. Our time counts everything (local origin, voxel
sort, the grid search and its k-d tree fallback, covariance, eigen-solve, putting results back
in the caller's order). Open3D's ``estimate_normals(KDTreeSearchParamKNN(30))`` is also run on
Morton-sorted input for reference (the sort's time printed separately), and our own k-d-tree-only
search (the previous implementation's search: every query through scipy's cKDTree) is timed as
the in-run baseline of the grid search. Accuracy: angular error against the analytic normal of a
synthetic terrain with gabled roofs, sign folded for both (Open3D does not orient); on the real
Autzen LiDAR, tiled to 1e6 points, the two are compared with each other, and the grid search
with the k-d tree (they must agree exactly). No assertions: it prints throughputs and ratios.

Run: ``.venv/bin/python bench/bench_normals.py [--repeats 3] [--skip-autzen]`` (needs the
``bench`` extra: open3d; on Linux its wheel also needs the system library libusb-1.0).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import types
from pathlib import Path

import numpy as np

from spectral_brdf.core.normals import (
    build_neighbour_index,
    estimate_normals,
    morton_order,
    smallest_eigenvector_sym3,
)

N_POINTS = 1_000_000
K = 30


def import_open3d():
    """Import open3d; its visualisation module imports dash/plotly at import time although
    normal estimation needs neither, so stand-ins are registered when they are missing (this
    keeps dash's pytest plugin out of the project's environment)."""
    import importlib.util

    for name in ("dash", "plotly"):
        if importlib.util.find_spec(name) is None:
            stub = types.ModuleType(name)
            stub.html = stub.dcc = stub.Dash = stub.graph_objects = None
            sys.modules[name] = stub
            if name == "plotly":
                sys.modules["plotly.graph_objects"] = stub
    import open3d

    return open3d


def terrain_with_roofs(n: int, seed: int = 0, noise_m: float = 0.02):
    """Rolling terrain (320 m square, ~10 points/m2) with 64 gabled houses; analytic normals.

    Returns points (n, 3) float64 in map coordinates (UTM-sized offsets), true unit normals
    (n, 3) and a mask of points at least 1.5 m from any crease (roof edge or ridge).
    """
    rng = np.random.default_rng(seed)
    side_m = 320.0
    xy = rng.uniform(0.0, side_m, (n, 2))
    x, y = xy[:, 0], xy[:, 1]
    amp, lx, ly = 8.0, 40.0, 55.0
    z = amp * np.sin(x / lx) * np.cos(y / ly)
    grad = np.column_stack(
        [amp / lx * np.cos(x / lx) * np.cos(y / ly), -amp / ly * np.sin(x / lx) * np.sin(y / ly)]
    )
    normal = np.column_stack([-grad, np.ones(n)])
    clear = np.ones(n, dtype=bool)

    # 8 x 8 houses on a 40 m grid, 20 m x 12 m, eaves 5 m above the ground at their centre.
    cx = (np.floor(x / 40.0) + 0.5) * 40.0
    cy = (np.floor(y / 40.0) + 0.5) * 40.0
    cell = (np.floor(x / 40.0) + 8 * np.floor(y / 40.0)).astype(int)
    pitch_rad = np.radians(np.array([20.0, 30.0, 40.0, 35.0])[cell % 4])
    ridge_along_x = (cell // 4) % 2 == 0
    du, dv = np.where(ridge_along_x, x - cx, y - cy), np.where(ridge_along_x, y - cy, x - cx)
    half_len, half_w = 10.0, 6.0
    roof = (np.abs(du) < half_len) & (np.abs(dv) < half_w)
    base = amp * np.sin(cx / lx) * np.cos(cy / ly) + 5.0
    roof_z = base + (half_w - np.abs(dv)) * np.tan(pitch_rad)
    s, c = np.sin(pitch_rad), np.cos(pitch_rad)
    across = np.sign(dv) * s  # the facet falls away from the ridge
    roof_n = np.column_stack(
        [np.where(ridge_along_x, 0.0, across), np.where(ridge_along_x, across, 0.0), c]
    )
    z = np.where(roof, roof_z, z)
    normal = np.where(roof[:, None], roof_n, normal)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    near_edge = (np.abs(du) < half_len + 1.5) & (np.abs(dv) < half_w + 1.5)
    near_crease = near_edge & ~((np.abs(du) < half_len - 1.5) & (np.abs(dv) < half_w - 1.5)
                                & (np.abs(dv) > 1.5))
    clear &= ~near_crease
    z = z + rng.normal(0.0, noise_m, n)
    pts = np.column_stack([x + 600000.0, y + 4500000.0, z + 500.0])
    return pts, normal, clear


def autzen_tiled(n: int, path: Path, seed: int = 0):
    """The real Autzen LAZ (110,000 points) tiled 10x side by side, subsampled to exactly n."""
    import laspy

    las = laspy.read(str(path))
    xyz = np.column_stack([las.x, las.y, las.z])
    width = xyz[:, 0].max() - xyz[:, 0].min() + 1.0
    tiles = np.concatenate([xyz + [i * width, 0.0, 0.0] for i in range(10)])
    keep = np.sort(np.random.default_rng(seed).choice(len(tiles), n, replace=False))
    return tiles[keep]


def angle_folded_deg(a, b):
    dot = np.abs(np.sum(a * b, axis=1))
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    return np.degrees(np.arctan2(cross, dot))


def best_time(fn, repeats):
    """Best wall time of ``repeats`` runs, the CPU time (all threads) of that run, the output."""
    best, out = None, None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        if best is None or wall < best[0]:
            best = (wall, cpu)
    return best, out


def run_open3d(o3d, pts):
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(K))
    return np.asarray(cloud.normals)


def report_accuracy(label, normals, truth, mask):
    err = angle_folded_deg(np.asarray(normals, dtype=np.float64), truth)
    e_clear = err[mask]
    print(
        f"  {label:<22} all: median {np.median(err):6.3f} deg, p95 {np.percentile(err, 95):6.2f} deg"
        f" | away from creases: median {np.median(e_clear):6.3f}, p95 {np.percentile(e_clear, 95):6.3f},"
        f" < 5 deg {100 * np.mean(e_clear < 5):6.2f} %"
    )


def run_tree_only(pts):
    """Our normals with every query searched in the k-d tree (the grid switched off): the
    in-run baseline of the grid search (its index build includes the unused grid, ~0.1 s)."""
    index = dataclasses.replace(build_neighbour_index(pts, k=K), grid=None)
    return estimate_normals(index, k=K)


def bench_dataset(o3d, name, pts, repeats, truth=None, mask=None):
    n = len(pts)
    print(f"\n== {name}: {n:,} points, kNN {K}, best of {repeats} interleaved runs")
    order = morton_order(pts)
    sorted_pts = np.ascontiguousarray(pts[order])
    runs = {
        "ours": lambda: estimate_normals(pts, k=K),
        "o3d": lambda: run_open3d(o3d, pts),
        "sort": lambda: morton_order(pts),
        "o3d_sorted": lambda: run_open3d(o3d, sorted_pts),
        "tree": lambda: run_tree_only(pts),
    }
    # Interleaved repeats, best wall time of each: the cores are shared, so load comes and goes.
    best, outs = {}, {}
    for _ in range(repeats):
        for key, fn in runs.items():
            t, outs[key] = best_time(fn, 1)
            if key not in best or t[0] < best[key][0]:
                best[key] = t
    t_ours, t_o3d, t_sort, t_o3d_sorted, t_tree = (
        best[k] for k in ("ours", "o3d", "sort", "o3d_sorted", "tree"))
    ours, o3d_n, o3d_sorted = outs["ours"], outs["o3d"], outs["o3d_sorted"]
    o3d_sorted_back = np.empty_like(o3d_sorted)
    o3d_sorted_back[order] = o3d_sorted
    # Accuracy only: Open3D on coordinates relative to a local origin (is precision lost at
    # map coordinates?).
    _, o3d_local = best_time(lambda: run_open3d(o3d, pts - np.floor(pts.min(axis=0))), 1)

    rows = [
        ("ours (all included)", t_ours),
        ("ours, k-d tree only", t_tree),
        ("Open3D, same order", t_o3d),
        ("Open3D, Morton-sorted", t_o3d_sorted),
        ("  + its sort", tuple(a + b for a, b in zip(t_o3d_sorted, t_sort))),
    ]
    for label, (wall, cpu) in rows:
        print(f"  {label:<24} wall {wall:6.2f} s  {n / wall / 1e6:6.3f} M points/s   CPU {cpu:6.2f} s")
    sorted_plus = rows[4][1]
    print(f"  ratio ours/Open3D throughput, same input:  wall {t_o3d[0] / t_ours[0]:5.2f}x   "
          f"CPU {t_o3d[1] / t_ours[1]:5.2f}x")
    print(f"  ratio ours/Open3D on sorted input + sort:  wall {sorted_plus[0] / t_ours[0]:5.2f}x   "
          f"CPU {sorted_plus[1] / t_ours[1]:5.2f}x")
    print(f"  ratio grid search / k-d tree only:         wall {t_tree[0] / t_ours[0]:5.2f}x   "
          f"CPU {t_tree[1] / t_ours[1]:5.2f}x")
    tree_n = outs["tree"]
    same = angle_folded_deg(ours.astype(np.float64), tree_n.astype(np.float64))
    differ = int(np.sum(~(ours == tree_n).all(axis=1)))
    print(f"  grid vs k-d tree normals: {differ} of {n:,} not bit-identical (exact ties at the "
          f"k-th distance, where either point is right), max difference {same.max():.2e} deg")
    if truth is not None:
        report_accuracy("ours", ours, truth, mask)
        report_accuracy("Open3D", o3d_n, truth, mask)
        report_accuracy("Open3D sorted", o3d_sorted_back, truth, mask)
        report_accuracy("Open3D local coords", o3d_local, truth, mask)
    agree = angle_folded_deg(ours.astype(np.float64), o3d_n)
    print(
        f"  ours vs Open3D (sign folded): median {np.median(agree):.2e} deg, "
        f"p99.9 {np.percentile(agree, 99.9):.2e} deg, > 1 deg: {100 * np.mean(agree > 1):.3f} %"
    )


def bench_eigensolver(repeats):
    rng = np.random.default_rng(1)
    a = rng.normal(size=(N_POINTS, 3, 3))
    c = a @ a.transpose(0, 2, 1)
    parts = [np.ascontiguousarray(c[:, i, j]) for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))]
    (t_eigh, _), (w, v) = best_time(lambda: np.linalg.eigh(c), repeats)
    (t_ours, _), (vec, lam) = best_time(lambda: smallest_eigenvector_sym3(*parts), repeats)
    err = angle_folded_deg(vec, v[:, :, 0])
    print(f"\n== symmetric 3x3 smallest eigenpair, {N_POINTS:,} random SPD matrices")
    print(f"  numpy.linalg.eigh {t_eigh:6.3f} s | closed form {t_ours:6.3f} s | ratio {t_eigh / t_ours:4.1f}x")
    print(f"  max eigenvector difference {err.max():.1e} deg, max eigenvalue rel. diff "
          f"{np.abs(lam - w).max() / np.abs(w).max():.1e}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--skip-autzen", action="store_true", help="not the tiled real Autzen LAZ")
    parser.add_argument(
        "--shared-data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data"
    )
    args = parser.parse_args(argv)
    o3d = import_open3d()
    print(f"open3d {o3d.__version__}, numpy {np.__version__}")
    pts, truth, mask = terrain_with_roofs(N_POINTS)
    bench_dataset(o3d, "synthetic terrain + gabled roofs (noise 2 cm)", pts, args.repeats, truth, mask)
    if not args.skip_autzen:
        pts = autzen_tiled(N_POINTS, args.shared_data / "autzen-lidar-rgb" / "autzen_trim.laz")
        bench_dataset(o3d, "Autzen LiDAR tiled 10x (ft)", pts, args.repeats)
    bench_eigensolver(args.repeats)


if __name__ == "__main__":
    main()
