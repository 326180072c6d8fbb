# SPDX-License-Identifier: GPL-3.0-or-later
"""Benchmark of the whole pipeline on paper-scale swaths: throughput and peak memory.

The survey is the synthetic ``paper`` size (core.synthetic: two swaths of 640 x 10,000 px x
200 bands, 2.56 GB each, and a 4.5-million-point cloud), generated once and cached under
``bench/results/paper`` (gitignored; ~2 minutes, 5.9 GB). Shorter swaths are the first
``--lines`` lines of the same files (an ENVI header with fewer lines over the same data, a BIL
file being line by line), over the *same* point cloud, so the runs differ only in the swath
length. Every measurement runs in its own subprocess and reports its peak resident memory
(``ru_maxrss``):

* ``cloud``: the baseline every run pays whatever the swath length, exactly the pipeline's:
  ``pipeline.prepare_scene`` (read the cloud, the neighbour index, the gap support, the DSM,
  the normal-quality rules, the height-step and sky-view rasters) and ``flight_shadows`` for
  every flight; it also reports the seconds of each step (``steps_s``) and the CPU seconds;
* ``read``: stream every swath once through ``iter_row_chunks`` (the I/O floor);
* ``pipeline``: ``run_survey`` on the survey (no ground truth: the real-data path), or with
  ``--truth`` the synthetic survey's validation too, once per ``--configs`` entry
  (``SCHEDULER/NORMALS``: a ``--scheduler`` spec and ``PipelineOptions.normals``).

It prints the times, the throughput in Mpx/s (swath pixels of all swaths per second), each
run's time as a multiple of the read floor measured in the same invocation (``x read``), the
cloud baseline, the peak memory, and the speed-up against the first configuration, for each
length. Usage:

    .venv/bin/python bench/bench_pipeline.py [--lines 5000 10000] [--truth]
        [--configs serial/knn threads:2/knn threads:2/cells] [--profile-demo]

``--profile-demo`` also runs cProfile over the pipeline on the default demo survey and prints
the functions with the most own time.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

HERE = Path(__file__).resolve().parent
CACHE = HERE / "results"


def _ensure_survey(folder: Path, size: str) -> Path:
    survey = folder / "survey.toml"
    if survey.is_file():
        return survey
    from spectral_brdf.core.synthetic.config import SurveyConfig
    from spectral_brdf.core.synthetic.generate import generate_survey

    print(f"generating the {size} survey into {folder} (once) ...", flush=True)
    t0 = time.perf_counter()
    generate_survey(folder, SurveyConfig.preset(size, seed=0), progress=lambda m: print("  " + m))
    print(f"  done in {time.perf_counter() - t0:.0f} s", flush=True)
    return survey


def _cut_survey(full: Path, lines: int, truth: bool) -> Path:
    """A survey over the first ``lines`` lines of every swath of ``full`` (same cloud)."""
    import tomli_w

    src = full.parent
    dst = CACHE / f"paper-{lines}{'-truth' if truth else ''}"
    dst.mkdir(parents=True, exist_ok=True)
    doc = tomllib.loads(full.read_text(encoding="utf-8"))
    doc["point_cloud"]["path"] = str((src / doc["point_cloud"]["path"]).resolve())
    for m in doc["material"]:
        m["reference"]["library"] = str((src / m["reference"]["library"]).resolve())

    def cut_header(hdr: Path, out_dir: Path) -> Path:
        text = hdr.read_text()
        old = next(line for line in text.splitlines() if line.startswith("lines"))
        out = out_dir / hdr.name
        out.write_text(text.replace(old, f"lines = {lines}"))
        for suffix in (".bil", ".img", ".bsq"):
            data = hdr.with_suffix(suffix)
            link = out.with_suffix(suffix)
            if data.exists() and not link.exists():
                os.symlink(data.resolve(), link)
        return out

    for flight in doc["flight"]:
        for swath in flight["swath"]:
            swath["path"] = str(cut_header(src / swath["path"], dst))
    if truth:
        tdir = dst / "truth"
        tdir.mkdir(exist_ok=True)
        tdoc = json.loads((src / doc["truth"]["path"]).read_text())
        tsrc = (src / doc["truth"]["path"]).parent
        for s in tdoc["swaths"]:
            for key in ("labels", "normals", "geometry"):
                cut_header(tsrc / s[key], tdir)
        (tdir / "truth.json").write_text(json.dumps(tdoc))
        doc["truth"]["path"] = str(tdir / "truth.json")
    else:
        doc.pop("truth", None)
    survey = dst / "survey.toml"
    survey.write_text(tomli_w.dumps(doc))
    return survey


# --------------------------------------------------------------------------------------------
# Children: one measurement each, JSON on stdout


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _child(mode: str, survey_path: str, out: str) -> dict:
    from spectral_brdf.core import pipeline, solar
    from spectral_brdf.core.io.cube import open_cube
    from spectral_brdf.core.io.survey import load_survey

    survey = load_survey(survey_path)
    t0 = time.perf_counter()
    info: dict = {"mode": mode}
    if mode == "cloud":
        cpu0 = time.process_time()
        opt = pipeline.PipelineOptions()
        scene = pipeline.prepare_scene(survey, opt, lambda f, m: None, lambda m: None)
        steps = dict(scene.timings_s or {})
        for flight in survey.flights:
            t = time.perf_counter()
            el, az = flight.sun.angles_deg()
            pipeline.flight_shadows(scene, solar.sun_vector(el, az), opt, scene.sky_mode)
            steps[f"shadows {flight.name}"] = round(time.perf_counter() - t, 4)
        info.update(points=int(scene.cloud.count), dsm_cells=int(scene.dsm_grid.size),
                    steps_s=steps, cpu_s=round(time.process_time() - cpu0, 3))
    elif mode == "read":
        n = 0
        for s in survey.swaths:
            cube = open_cube(s.path)
            for _, block in cube.iter_row_chunks(64):
                n += block.shape[0] * block.shape[1]
                float(block[0, 0, 0])
        info["pixels"] = n
    else:  # "pipeline/<scheduler>/<normals>"
        _, spec, normals = mode.split("/")
        summary = pipeline.run_survey(survey, out, overwrite=True, scheduler=spec,
                                      options=pipeline.PipelineOptions(normals=normals))
        info["pixels"] = sum(s["lines"] * s["samples"] for s in summary["swaths"])
        info["samples_used"] = sum(m["samples_used"] for m in summary["materials"])
        if summary.get("validation"):
            v = summary["validation"]
            info["validation"] = {"accuracy": v["segmentation"]["overall_accuracy"],
                                  "normal_median_deg": v["normals"]["median_deg"],
                                  "brdf_median": v["brdf"]["median_relative_error"],
                                  "cells": v["brdf"]["cells"]}
    info["seconds"] = time.perf_counter() - t0
    info["peak_rss_mb"] = _peak_mb()
    return info


def _measure(mode: str, survey: Path, out: Path) -> dict:
    shutil.rmtree(out, ignore_errors=True)  # not part of the measurement
    cmd = [sys.executable, __file__, "--child", mode, str(survey), str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        sys.stderr.write(res.stderr)
        raise SystemExit(f"child {mode} failed")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _profile_demo() -> None:
    import cProfile
    import pstats

    from spectral_brdf.core.pipeline import run_survey

    survey = _ensure_survey(CACHE / "demo", "demo")
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    run_survey(survey, CACHE / "demo-results", overwrite=True)
    prof.disable()
    print(f"\ncProfile of run_survey on the demo survey ({time.perf_counter() - t0:.1f} s with "
          "the profiler); most own time:")
    pstats.Stats(prof).sort_stats("tottime").print_stats(15)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--lines", type=int, nargs="+", default=[5000, 10000])
    p.add_argument("--truth", action="store_true", help="validate against the ground truth too")
    p.add_argument("--configs", nargs="+", default=["serial/knn", "threads:2/knn",
                                                    "threads:2/cells"],
                   metavar="SCHEDULER/NORMALS",
                   help="pipeline runs: a --scheduler spec and PipelineOptions.normals; the "
                        "first is the baseline of the 'vs serial' column")
    p.add_argument("--profile-demo", action="store_true")
    p.add_argument("--child", nargs=3, metavar=("MODE", "SURVEY", "OUT"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(_child(*args.child)))
        return 0

    CACHE.mkdir(exist_ok=True)
    full = _ensure_survey(CACHE / "paper", "paper")
    rows = []
    for lines in args.lines:
        survey = _cut_survey(full, lines, args.truth)
        out = survey.parent / "results"
        read = _measure("read", survey, out)
        cloud = _measure("cloud", survey, out)
        runs = {}
        for config in args.configs:
            runs[config] = _measure(f"pipeline/{config}", survey, out)
        rows.append((lines, cloud, read, runs))
        print(json.dumps({"lines": lines, "cloud": cloud, "read": read, "pipeline": runs}),
              flush=True)

    print(f"\nPipeline on the synthetic paper-scale survey (2 swaths x 640 px x L lines x 200 "
          f"bands, {rows[0][1]['points']:,} cloud points, {os.cpu_count()} cores); each "
          "ratio against the read floor and the cloud baseline measured in the same run")
    print(f"{'lines L':>8} {'scheduler/normals':>20} {'seconds':>8} {'Mpx/s':>7} {'read s':>7} "
          f"{'x read':>7} {'cloud s':>8} {'peak RSS MB':>12} {'vs serial':>10}")
    for lines, cloud, read, runs in rows:
        base = runs[args.configs[0]]["seconds"]
        for config, run in runs.items():
            print(f"{lines:>8} {config:>20} {run['seconds']:>8.1f} "
                  f"{run['pixels'] / run['seconds'] / 1e6:>7.3f} {read['seconds']:>7.2f} "
                  f"{run['seconds'] / read['seconds']:>7.1f} {cloud['seconds']:>8.2f} "
                  f"{run['peak_rss_mb']:>12.0f} {base / run['seconds']:>9.2f}x")
    if len(rows) > 1:
        (l0, _, _, a), (l1, _, _, b) = rows[0], rows[-1]
        for config in args.configs:
            print(f"{config}: peak RSS {l1} vs {l0} lines {b[config]['peak_rss_mb']:.0f} vs "
                  f"{a[config]['peak_rss_mb']:.0f} MB "
                  f"({b[config]['peak_rss_mb'] - a[config]['peak_rss_mb']:+.0f} MB for "
                  f"{l1 - l0:,} more lines per swath); time "
                  f"{b[config]['seconds'] / a[config]['seconds']:.2f}x")
    for lines, _, _, runs in rows:
        for config, run in runs.items():
            if "validation" in run:
                print(f"validation at {lines} lines, {config}: {run['validation']}")
    if args.profile_demo:
        _profile_demo()
    return 0


if __name__ == "__main__":
    sys.exit(main())
