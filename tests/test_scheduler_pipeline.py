# SPDX-License-Identifier: GPL-3.0-or-later
"""Every scheduler gives the serial run's numbers (issue 10, docs/PIPELINE.md "Work unit").

The tiny synthetic survey (plain: one read pass per block; realistic: the sky pass first) runs
with small blocks, so each swath is several work units, under ``serial``, ``threads:2`` and a
2-worker ``dask.distributed.LocalCluster``; ``summary.json`` and every material's ``brdf.npz``
must agree: counts equal and floats within 1e-9 relative; since the merge runs in block order,
the same blocks under any scheduler give bit-identical files. Another block size changes the
float64 sums in the last bits only, which may move a float32 value of ``brdf.npz`` by one
rounding step (2.4e-7 relative). A worker killed in the middle of a run is replaced and its
block run again: the same answer; nothing is left behind when a run fails.
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
from pathlib import Path

import numpy as np
import pytest

from spectral_brdf.core.pipeline import PipelineOptions, run_survey
from spectral_brdf.core.scheduler import parse_scheduler
from spectral_brdf.core.synthetic.config import SurveyConfig
from spectral_brdf.core.synthetic.generate import generate_survey

distributed = pytest.importorskip("distributed")  # the console extra; CI installs it

OPTIONS = PipelineOptions(block_rows=16)  # the tiny swaths: 3 blocks each
IGNORED = {"timing_s", "software", "state"}


def _numbers(a, b, path="summary"):
    """Differences: equal counts and strings, floats within 1e-9 relative."""
    if isinstance(a, dict):
        assert set(a) == set(b), f"{path}: keys differ"
        out = []
        for k in a:
            if k not in IGNORED:
                out += _numbers(a[k], b[k], f"{path}/{k}")
        return out
    if isinstance(a, list):
        assert len(a) == len(b), f"{path}: lengths differ"
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _numbers(x, y, f"{path}/{i}")]
    if isinstance(a, float) and isinstance(b, float):
        if math.isnan(a) and math.isnan(b):
            return []
        return [] if abs(a - b) <= 1e-9 * max(abs(a), abs(b)) else [f"{path}: {a} != {b}"]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def assert_same_results(out_a: Path, out_b: Path, exact: bool = True) -> None:
    sa = json.loads((out_a / "summary.json").read_text())
    sb = json.loads((out_b / "summary.json").read_text())
    diffs = _numbers(sa, sb)
    assert not diffs, diffs[:5]
    for m in sa["materials"]:
        with np.load(out_a / "materials" / m["slug"] / "brdf.npz") as fa, \
                np.load(out_b / "materials" / m["slug"] / "brdf.npz") as fb:
            assert set(fa.files) == set(fb.files)
            for key in fa.files:
                x, y = fa[key], fb[key]
                if exact or x.dtype.kind in "iub":
                    np.testing.assert_array_equal(x, y, err_msg=key)
                else:
                    rtol = 2.4e-7 if x.dtype == np.float32 else 1e-9
                    np.testing.assert_allclose(x, y, rtol=rtol, atol=0, equal_nan=True,
                                               err_msg=key)


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None, silence_logs=40) as c:
        yield c


@pytest.fixture(scope="module", params=["plain", "realistic"])
def survey_and_serial(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(f"sched-{request.param}")
    generate_survey(root / "survey", SurveyConfig.preset(
        "tiny", realistic=request.param == "realistic"))
    survey = root / "survey" / "survey.toml"
    run_survey(survey, root / "serial", options=OPTIONS)
    return survey, root / "serial"


def test_the_blocks_are_several_per_swath(survey_and_serial):
    summary = json.loads((survey_and_serial[1] / "summary.json").read_text())
    assert all(s["lines"] > 2 * OPTIONS.block_rows for s in summary["swaths"])


def test_block_size_changes_nothing_but_rounding(survey_and_serial, tmp_path):
    survey, serial = survey_and_serial
    run_survey(survey, tmp_path / "big-blocks", options=PipelineOptions(block_rows=4096))
    assert_same_results(serial, tmp_path / "big-blocks", exact=False)


def test_threads_give_the_serial_numbers(survey_and_serial, tmp_path):
    survey, serial = survey_and_serial
    run_survey(survey, tmp_path / "threads", options=OPTIONS,
               scheduler=parse_scheduler("threads:2"))
    assert_same_results(serial, tmp_path / "threads")


def test_a_local_cluster_gives_the_serial_numbers(survey_and_serial, cluster, tmp_path):
    survey, serial = survey_and_serial
    run_survey(survey, tmp_path / "dask", options=OPTIONS,
               scheduler=parse_scheduler(cluster.scheduler_address))
    assert_same_results(serial, tmp_path / "dask")


def test_processes_spec_makes_its_own_cluster(tiny, tiny_run, tmp_path):
    # the session's tiny run has one block per swath: this also checks the block size
    run_survey(tiny / "survey.toml", tmp_path / "processes", options=OPTIONS,
               scheduler=parse_scheduler("processes:2"))
    assert_same_results(tiny_run["out"], tmp_path / "processes", exact=False)


def test_a_worker_killed_mid_run_is_replaced_with_the_same_answer(survey_and_serial, cluster,
                                                                   tmp_path):
    survey, serial = survey_and_serial
    client = distributed.Client(cluster, set_as_default=False)
    try:
        pids = list(client.run(os.getpid).values())
    finally:
        client.close()
    killed = threading.Event()

    def progress(fraction, message):
        if "BRDF samples" in message and fraction > 0.2 and not killed.is_set():
            killed.set()
            os.kill(pids[0], signal.SIGKILL)  # the nanny starts a new worker

    run_survey(survey, tmp_path / "killed", options=OPTIONS, progress=progress,
               scheduler=parse_scheduler(cluster.scheduler_address))
    assert killed.is_set()
    assert_same_results(serial, tmp_path / "killed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["killed"]  # no scratch left
