# SPDX-License-Identifier: GPL-3.0-or-later
"""Benchmark: importing a 5,000,000-point PLY, ours against Blender's built-in PLY importer.

Writes one binary PLY (x, y, z as float32 local coordinates with a ``comment origin`` line, or
``--double`` for float64 map coordinates; uchar red, green, blue; uchar classification) into a
temporary folder, then in the same run imports it alternately with ``bpy.ops.wm.ply_import``
and with ``bpy.ops.spectral_brdf.import_point_cloud`` (each from a factory-empty scene), and
prints the median times and the ratio ours / Blender (after one untimed warm-up of each, in
alternating order). The task's target is a ratio <= 1.5.

Ours does more than Blender's importer: a local origin (the floor of the minimum), the colour
as a BYTE_COLOR attribute, the classification as INT, and the Geometry Nodes points modifier.
Both are timed through ``bpy.ops``, which updates the view layer after the call: for ours that
includes evaluating the points modifier (Mesh to Points, about 0.05 s for 5 M points). The wall
clock of a shared machine includes waiting for a core, so the process's CPU time is printed too.
No assertions: it prints throughputs and the ratio.

Run: ``.venv/bin/python bench/bench_import_points.py [--points 5000000] [--repeats 3] [--double]``
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def write_cloud(path: Path, n: int, double: bool) -> None:
    from spectral_brdf.core.io.pointcloud import PointCloud, write_ply

    rng = np.random.default_rng(0)
    xyz = rng.uniform(0.0, 400.0, (n, 3))
    xyz[:, 2] *= 0.05
    xyz += (601000.0, 4571000.0, 450.0)
    rgb = rng.uniform(0.0, 1.0, (n, 3)).astype(np.float32)
    cls = rng.integers(1, 7, n).astype(np.uint8)
    write_ply(path, PointCloud(xyz=xyz, rgb=rgb, classification=cls), binary=True, local=not double)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=5_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--double", action="store_true", help="float64 map coordinates in the file")
    args = parser.parse_args(argv)

    import bpy

    import spectral_brdf

    with tempfile.TemporaryDirectory(prefix="bench_import_points-") as tmp:
        path = Path(tmp) / "cloud.ply"
        t0 = time.perf_counter()
        write_cloud(path, args.points, args.double)
        print(f"wrote {path.name}: {args.points:,} points, {path.stat().st_size / 1e6:.0f} MB "
              f"({'float64' if args.double else 'float32'} xyz) in {time.perf_counter() - t0:.1f} s")

        def blender():
            bpy.ops.wm.ply_import(filepath=str(path))

        def ours():
            bpy.ops.spectral_brdf.import_point_cloud(filepath=str(path))

        times = {"blender": [], "ours": []}
        cpu = {"blender": [], "ours": []}
        registered = False
        # One untimed warm-up of each (module imports, page cache), then the timed runs in
        # alternating order (A B, B A, ...): whichever import follows the other's 5 M points
        # pays for freeing them, so a fixed order would bias the ratio.
        order = [("blender", blender), ("ours", ours)]
        for rep in range(-1, args.repeats):
            for name, run in (order if rep % 2 == 0 else order[::-1]):
                if registered:
                    spectral_brdf.unregister()
                    registered = False
                bpy.ops.wm.read_factory_settings(use_empty=True)
                spectral_brdf.register()
                registered = True
                t, c = time.perf_counter(), time.process_time()
                run()
                if rep >= 0:
                    times[name].append(time.perf_counter() - t)
                    cpu[name].append(time.process_time() - c)
                ob = bpy.context.view_layer.objects.active or bpy.context.selected_objects[0]
                assert len(ob.data.vertices) == args.points
        spectral_brdf.unregister()

    med = {k: statistics.median(v) for k, v in times.items()}
    med_cpu = {k: statistics.median(v) for k, v in cpu.items()}
    for name in ("blender", "ours"):
        runs = ", ".join(f"{t:.3f}" for t in times[name])
        print(f"{name:8s} median {med[name]:.3f} s wall, {med_cpu[name]:.3f} s CPU "
              f"({args.points / med[name] / 1e6:.1f} M points/s; wall runs {runs})")
    # On a shared machine the wall clock includes waiting for a core; the CPU time (all threads
    # of the process) is printed beside it.
    print(f"ratio ours / Blender's PLY importer: {med['ours'] / med['blender']:.2f} wall, "
          f"{med_cpu['ours'] / med_cpu['blender']:.2f} CPU (target <= 1.5)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
