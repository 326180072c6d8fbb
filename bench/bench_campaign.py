# SPDX-License-Identifier: GPL-3.0-or-later
"""Benchmark of a campaign: many swaths of several flights, serial against a Dask LocalCluster.

The campaign is synthetic (core.synthetic, seed 0): ``--flights`` flights (default 4) over the
same scene, each rendered under its own sun (the scene depends on the seed, not on the sun;
the campaign uses flight 0's point cloud, since the point noise draws differ between the
generated surveys), two swaths each, so the
default is 8 swaths of the ``--size`` preset (``demo``: 480 x 640 px x 200 bands). The surveys
are generated once under ``bench/results/campaign-<size>`` (gitignored) and joined into one
``survey.toml`` with one point cloud and every flight.

Each run is its own subprocess: ``serial`` first (the baseline), then each ``--scheduler``
(default ``processes:2``, a ``dask.distributed.LocalCluster`` of 2 worker processes, and
``threads:2``). It prints the wall time, the speed-up against the serial run of the same
invocation, the driver's peak RSS and, for a LocalCluster, the peak RSS of every worker
process (``ru_maxrss`` of the worker, asked over the client), and checks that every
scheduler's ``summary.json`` equals the serial one (counts equal, means within 1e-9
relative). Usage:

    .venv/bin/python bench/bench_campaign.py [--size demo] [--flights 4]
        [--scheduler processes:2 threads:2]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time
import tomllib
from pathlib import Path

HERE = Path(__file__).resolve().parent
CACHE = HERE / "results"

# (elevation, compass azimuth) of the flights: morning to afternoon of a summer day
SUNS_DEG = [(54.62, 137.51), (42.0, 110.0), (63.0, 175.0), (48.0, 230.0), (35.0, 95.0),
            (58.0, 200.0)]


def build_campaign(size: str, n_flights: int) -> Path:
    """Generate the flights (once) and write the campaign's survey.toml; return its path."""
    import tomli_w

    from spectral_brdf.core.synthetic.config import SurveyConfig
    from spectral_brdf.core.synthetic.generate import generate_survey

    root = CACHE / f"campaign-{size}"
    root.mkdir(parents=True, exist_ok=True)
    flights = []
    for k in range(n_flights):
        el, az = SUNS_DEG[k % len(SUNS_DEG)]
        folder = root / f"flight-{k}"
        if not (folder / "survey.toml").is_file():
            print(f"generating flight {k} (sun {el} / {az} deg) into {folder} ...", flush=True)
            cfg = SurveyConfig.preset(size, seed=0).replace(sun_elevation_deg=el,
                                                            sun_azimuth_deg=az)
            generate_survey(folder, cfg)
        flights.append(folder)
    headers = {(f / "swath-1.hdr").read_text().split("wavelength")[0] for f in flights}
    if len(headers) != 1:  # same footprints and sizes: the same scene
        raise SystemExit("the flights' swaths cover different ground: not one scene")
    doc = tomllib.loads((flights[0] / "survey.toml").read_text(encoding="utf-8"))
    doc["survey"]["name"] = f"synthetic campaign ({size}, {n_flights} flights)"
    doc["point_cloud"]["path"] = str((flights[0] / "cloud.laz").resolve())
    doc.pop("truth", None)  # the real-data path
    for m in doc["material"]:
        m["reference"]["library"] = str((flights[0] / m["reference"]["library"]).resolve())
    doc["flight"] = []
    for k, folder in enumerate(flights):
        f = tomllib.loads((folder / "survey.toml").read_text(encoding="utf-8"))["flight"][0]
        f["name"] = f"flight-{k}"
        for s in f["swath"]:
            s["name"] = f"f{k}-{s['name']}"
            s["path"] = str((folder / s["path"]).resolve())
        doc["flight"].append(f)
    survey = root / f"survey-{n_flights}.toml"
    survey.write_text(tomli_w.dumps(doc), encoding="utf-8")
    return survey


# --------------------------------------------------------------------------------------------
# Children: one run each, JSON on stdout


def _worker_peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _child(survey: str, out: str, spec: str) -> dict:
    from spectral_brdf.core import scheduler
    from spectral_brdf.core.pipeline import run_survey

    t0 = time.perf_counter()
    parsed = scheduler.parse_scheduler(spec)
    info: dict = {"scheduler": spec}
    workers_mb = None
    if parsed.kind == "processes":
        # our own cluster, so the workers' memory can be asked before it closes
        from dask.distributed import Client, LocalCluster

        with LocalCluster(n_workers=parsed.workers, threads_per_worker=1, processes=True,
                          dashboard_address=None, silence_logs=40) as cluster, \
                Client(cluster) as client:
            summary = run_survey(survey, out, overwrite=True,
                                 scheduler=scheduler.parse_scheduler(cluster.scheduler_address))
            workers_mb = sorted(client.run(_worker_peak_mb).values())
    else:
        summary = run_survey(survey, out, overwrite=True, scheduler=parsed)
    info["seconds"] = time.perf_counter() - t0
    info["driver_peak_rss_mb"] = _worker_peak_mb()
    info["worker_peak_rss_mb"] = workers_mb
    info["pixels"] = sum(s["lines"] * s["samples"] for s in summary["swaths"])
    info["swaths"] = len(summary["swaths"])
    return info


def _run(survey: Path, out: Path, spec: str) -> dict:
    cmd = [sys.executable, __file__, "--child", str(survey), str(out), spec]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        sys.stderr.write(res.stderr)
        raise SystemExit(f"child {spec} failed")
    return json.loads(res.stdout.strip().splitlines()[-1])


_NOT_COMPARED = ("timing_s", "path", "software", "state")  # per run: time, ids, sizes


def _compare(a: dict, b: dict, path: str = "") -> list[str]:
    """Differences between two summaries: counts exactly, floats within 1e-9 relative."""
    out = []
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k in _NOT_COMPARED or k not in a or k not in b:
                if k not in _NOT_COMPARED and (k not in a or k not in b):
                    out.append(f"{path}/{k}: missing on one side")
                continue
            out += _compare(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: lengths {len(a)} != {len(b)}"]
        for i, (x, y) in enumerate(zip(a, b)):
            out += _compare(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        if not (math.isnan(a) and math.isnan(b)) and abs(a - b) > 1e-9 * max(abs(a), abs(b)):
            out.append(f"{path}: {a!r} != {b!r}")
    elif a != b:
        out.append(f"{path}: {a!r} != {b!r}")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", default="demo", choices=("tiny", "demo"))
    p.add_argument("--flights", type=int, default=4, help="flights of 2 swaths each (>= 4 for "
                                                          "the issue's 8 swaths)")
    p.add_argument("--scheduler", nargs="+", default=["processes:2", "threads:2"])
    p.add_argument("--child", nargs=3, metavar=("SURVEY", "OUT", "SPEC"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(_child(*args.child)))
        return 0
    survey = build_campaign(args.size, args.flights)
    root = survey.parent
    runs = {}
    for spec in ["serial", *args.scheduler]:
        out = root / f"results-{spec.replace(':', '-')}"
        runs[spec] = (_run(survey, out, spec), out)
        print(json.dumps(runs[spec][0]), flush=True)
    base, base_out = runs["serial"]
    ref = json.loads((base_out / "summary.json").read_text())
    print(f"\nCampaign: {base['swaths']} swaths ({args.flights} flights x 2, {args.size} size, "
          f"{base['pixels']:,} pixels), one point cloud, {os.cpu_count()} cores")
    print(f"{'scheduler':>14} {'seconds':>8} {'speed-up':>9} {'driver MB':>10} "
          f"{'worker MB':>16} {'same summary':>13}")
    for spec, (info, out) in runs.items():
        diffs = [] if spec == "serial" else _compare(
            ref, json.loads((out / "summary.json").read_text()))
        workers = ("-" if not info["worker_peak_rss_mb"]
                   else "/".join(f"{w:.0f}" for w in info["worker_peak_rss_mb"]))
        print(f"{spec:>14} {info['seconds']:>8.1f} {base['seconds'] / info['seconds']:>8.2f}x "
              f"{info['driver_peak_rss_mb']:>10.0f} {workers:>16} "
              f"{'yes' if not diffs else 'NO: ' + diffs[0]:>13}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
