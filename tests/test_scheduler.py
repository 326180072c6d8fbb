# SPDX-License-Identifier: GPL-3.0-or-later
"""core/scheduler.py: --scheduler parsing, and one toy reduction under every scheduler.

The toy task sums integer blocks of a shared array (exact in float64 and int64), so the merged
answer is known exactly from numpy on the whole array, whatever the completion order. The dask
tests use real worker processes: a module-scoped LocalCluster for the ``tcp://`` path and
``processes:2`` clusters made by ``open_executor`` itself. The task functions are module-level
so that the workers can unpickle them.
"""

from __future__ import annotations

import importlib
import logging
import os
import pickle
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from spectral_brdf.core import cli, pipeline
from spectral_brdf.core.errors import Cancelled, InputError
from spectral_brdf.core.scheduler import (SchedulerError, SchedulerSpec, open_executor,
                                          parse_scheduler)

REPO_ROOT = Path(__file__).resolve().parents[1]
ROWS, COLS, BLOCK = 600, 7, 64


# --------------------------------------------------------------------------------------------
# Tasks (module level: pickled by reference to the dask workers)

def block_sums(shared, block):
    """Partial accumulator of rows [start, stop): column sums and a histogram of values."""
    start, stop = block[:2]
    rows = shared["data"][start:stop]
    return {"sum": rows.sum(axis=0), "hist": np.bincount(rows.ravel() % 11, minlength=11),
            "rows": stop - start}


def raise_input_error(shared, block):
    if block[0] == 2 * BLOCK:
        raise InputError("swath_3.hdr", f"rows {block[0]}-{block[1]} cannot be read")
    return block_sums(shared, block)


def die_once(shared, block):
    """Kills its worker process the first time it runs block 1 (a flag file remembers)."""
    start, stop, flag = block
    if start == BLOCK and not os.path.exists(flag):
        Path(flag).touch()
        os._exit(1)
    return block_sums(shared, block)


def die_always(shared, block):
    if block[0] == BLOCK:
        os._exit(1)
    return block_sums(shared, block)


def wait_for_release(shared, block):
    """Blocks 0 and 1 return at once; the others wait for the test's event (threads only)."""
    shared["started"].append(block[0])
    if block[0] >= 2 * BLOCK:
        shared["release"].wait(30)
    return block[0]


def blocks(extra=None):
    for start in range(0, ROWS, BLOCK):
        yield (start, min(start + BLOCK, ROWS)) if extra is None else (
            start, min(start + BLOCK, ROWS), extra)


def merge(results):
    """Merge partials (any order) into one accumulator; int64: exact."""
    total = {"sum": np.zeros(COLS, np.int64), "hist": np.zeros(11, np.int64), "rows": 0}
    seen = []
    for index, part in results:
        seen.append(index)
        for key in total:
            total[key] = total[key] + part[key]
    return total, seen


@pytest.fixture(scope="module")
def data():
    return np.random.default_rng(3).integers(0, 1000, size=(ROWS, COLS), dtype=np.int64)


def expected(data):
    return {"sum": data.sum(axis=0), "hist": np.bincount(data.ravel() % 11, minlength=11),
            "rows": ROWS}


N_BLOCKS = len(list(blocks()))


@pytest.fixture(scope="module")
def external_scheduler():
    """A dask scheduler with two worker processes, reached only through its tcp:// address."""
    import distributed  # the `console` extra, which the `test` extra includes

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None,
                                  scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                                  silence_logs=logging.CRITICAL) as cluster:
        yield cluster.scheduler_address


def run_toy(spec, data, fn=block_sums, items=None, **kwargs):
    lines = []
    with open_executor(spec, log=lines.append) as ex:
        shared = ex.share({"data": data})
        total, seen = merge(ex.imap(fn, blocks() if items is None else items, shared, **kwargs))
    return total, seen, lines


# --------------------------------------------------------------------------------------------
# Parsing

@pytest.mark.parametrize("text, kind, workers, address", [
    ("serial", "serial", None, None),
    (" serial ", "serial", None, None),
    ("threads", "threads", None, None),
    ("threads:3", "threads", 3, None),
    ("processes", "processes", None, None),
    ("processes:2", "processes", 2, None),
    ("tcp://10.0.0.5:8786", "address", None, "tcp://10.0.0.5:8786"),
    ("tcp://scheduler.lan:8786", "address", None, "tcp://scheduler.lan:8786"),
])
def test_parse_scheduler(text, kind, workers, address):
    spec = parse_scheduler(text)
    assert spec == SchedulerSpec(kind, workers, address)
    assert spec.needs_dask == (kind in ("processes", "address"))


@pytest.mark.parametrize("text, words", [
    ("", "empty scheduler"),
    ("threads:0", "positive whole number"),
    ("threads:x", "positive whole number"),
    ("threads:", "positive whole number"),
    ("processes:-1", "positive whole number"),
    ("processes:1.5", "positive whole number"),
    ("serial:2", "unknown scheduler"),
    ("dask", "unknown scheduler"),
    ("udp://10.0.0.5:8786", "only tcp://"),
    ("tcp://10.0.0.5", "needs a host and a port"),
    ("tcp://:8786", "needs a host and a port"),
    ("tcp://host:http", "port must be a number"),
    ("tcp://host:70000", "port must be a number"),
])
def test_parse_scheduler_refuses(text, words):
    with pytest.raises(InputError) as err:
        parse_scheduler(text, source="--scheduler")
    message = str(err.value)
    assert message.startswith("--scheduler: ") and "\n" not in message
    assert words in message
    assert "serial, threads[:N], processes[:N] or tcp://host:port" in message


def test_input_error_survives_pickling():
    err = pickle.loads(pickle.dumps(InputError("a.hdr", "bad header")))
    assert type(err) is InputError and (err.path, err.problem, str(err)) == (
        "a.hdr", "bad header", "a.hdr: bad header")


# --------------------------------------------------------------------------------------------
# One reduction, every scheduler

@pytest.mark.parametrize("spec", ["serial", "threads:2", "processes:2", "external"])
def test_same_answer_under_every_scheduler(spec, data, request):
    if spec == "external":
        spec = request.getfixturevalue("external_scheduler")
    lines = []
    with open_executor(spec, log=lines.append) as ex:
        shared = ex.share({"data": data})
        total, seen = merge(ex.imap(block_sums, blocks(), shared))
        ordered = list(ex.imap(block_sums, blocks(), shared, ordered=True))
    want = expected(data)
    for key in want:
        np.testing.assert_array_equal(total[key], want[key])
    assert sorted(seen) == list(range(N_BLOCKS))  # every block exactly once
    if spec == "serial":
        assert seen == list(range(N_BLOCKS))  # in order
    # ordered=True: in the order of the items, each the block's own partial
    assert [index for index, _ in ordered] == list(range(N_BLOCKS))
    for (index, part), block in zip(ordered, blocks()):
        np.testing.assert_array_equal(part["sum"], data[block[0]:block[1]].sum(axis=0))
    if spec.startswith(("processes", "tcp")):
        assert lines and lines[0].startswith("scheduler: ")


def slow_first(shared, block):
    """Block 0 finishes only after three later blocks have (threads only)."""
    if block[0] == 0:
        for _ in range(3000):
            if len(shared["done"]) >= 3:
                break
            threading.Event().wait(0.01)
        shared["pulled_when_0_ends"] = len(shared["pulled"])
    else:
        shared["done"].append(block[0])
    return block[0]


def test_ordered_holds_early_results_back_within_the_window():
    shared = {"done": [], "pulled": []}

    def items():
        for start in range(0, 12 * BLOCK, BLOCK):
            shared["pulled"].append(start)
            yield (start, start + BLOCK)

    with open_executor("threads:2") as ex:
        out = list(ex.imap(slow_first, items(), shared, ordered=True))
    assert out == [(i, i * BLOCK) for i in range(12)]
    assert shared["done"][:3] == [BLOCK, 2 * BLOCK, 3 * BLOCK]  # 1-3 finished before 0
    # Held-back results count in the window of 2 x 2: nothing more was read meanwhile.
    assert shared["pulled_when_0_ends"] == 4


def test_imap_reads_items_lazily_with_bounded_tasks_in_flight():
    pulled = []

    def items():
        for start in range(0, 40 * BLOCK, BLOCK):
            pulled.append(start)
            yield (start, start + BLOCK)

    release = threading.Event()
    shared = {"started": [], "release": release}
    with open_executor("threads:2") as ex:
        results = ex.imap(wait_for_release, items(), shared)
        first = [next(results), next(results)]
        # Two workers: at most 2 x 2 tasks submitted ahead, the others not even read yet.
        assert len(pulled) <= 4 + 2
        release.set()
        rest = list(results)
    assert sorted(i for i, _ in first) == [0, 1]
    assert sorted(i for i, _ in first + rest) == list(range(40))
    assert sorted(r for _, r in first + rest) == pulled


@pytest.mark.parametrize("spec", ["serial", "threads:2", "external"])
def test_input_error_in_a_task_reaches_the_caller_unchanged(spec, data, request):
    if spec == "external":
        spec = request.getfixturevalue("external_scheduler")
    with pytest.raises(InputError) as err:
        run_toy(spec, data, fn=raise_input_error)
    assert type(err.value) is InputError
    assert str(err.value) == f"swath_3.hdr: rows {2 * BLOCK}-{3 * BLOCK} cannot be read"


def test_a_worker_that_dies_once_is_replaced_and_the_block_run_again(data, tmp_path):
    flag = tmp_path / "died"
    total, seen, lines = run_toy("processes:2", data, fn=die_once, items=blocks(str(flag)),
                                 describe=lambda index, block: f"rows {block[0]}-{block[1]}")
    assert flag.exists()  # the worker really died once
    for key, want in expected(data).items():
        np.testing.assert_array_equal(total[key], want)
    assert sorted(seen) == list(range(N_BLOCKS))
    assert f"scheduler: a worker died on rows {BLOCK}-{2 * BLOCK}; running it again (1 of 2)" \
        in lines


def test_a_worker_that_keeps_dying_is_one_line(data):
    with pytest.raises(SchedulerError) as err:
        run_toy("processes:2", data, fn=die_always, retries=1)
    message = str(err.value)
    assert "\n" not in message
    assert message == ("scheduler: a worker died 2 times on block 1: it crashed or ran out of "
                       "memory; try fewer workers or --scheduler threads")
    assert isinstance(err.value, InputError)  # the CLI prints it in one line, exit 2


@pytest.mark.parametrize("spec", ["serial", "threads:2", "external"])
def test_cancel_stops_the_run(spec, data, request):
    if spec == "external":
        spec = request.getfixturevalue("external_scheduler")
    got = []
    with open_executor(spec) as ex:
        shared = ex.share({"data": data})
        with pytest.raises(Cancelled):
            for index, part in ex.imap(block_sums, blocks(), shared, cancel=lambda: bool(got)):
                got.append(index)
        # The executor is still usable after a cancel, and the cancelled tasks are gone.
        total, _ = merge(ex.imap(block_sums, blocks(), shared))
    assert len(got) == 1
    np.testing.assert_array_equal(total["sum"], expected(data)["sum"])


def _worker_processes():
    import psutil

    return {p for p in psutil.Process().children(recursive=True)
            if "spawn_main" in " ".join(p.cmdline())}


def test_ctrl_c_shuts_the_local_cluster_down(data):
    import psutil

    before = _worker_processes()
    started = []

    def ctrl_c_after_the_first_result():
        started.append(_worker_processes() - before)
        if len(started) > 1:
            raise KeyboardInterrupt
        return False

    with pytest.raises(KeyboardInterrupt):
        run_toy("processes:2", data, cancel=ctrl_c_after_the_first_result)
    assert len(started[0]) == 2  # the two worker processes of processes:2 were running
    gone, alive = psutil.wait_procs(started[0], timeout=30)
    assert alive == [] and _worker_processes() - before == set()


def test_a_tcp_scheduler_without_workers_is_one_line():
    import distributed

    with distributed.LocalCluster(n_workers=0, processes=False, protocol="tcp",
                                  dashboard_address=None,
                                  scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                                  silence_logs=logging.CRITICAL) as cluster:
        address = cluster.scheduler_address
        with pytest.raises(SchedulerError) as err:
            with open_executor(address, connect_timeout_s=0.5):
                pass
    assert str(err.value) == f"{address}: the dask scheduler has no workers (waited 0.5 s)"


def test_no_answer_from_a_tcp_scheduler_is_one_line():
    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    with pytest.raises(SchedulerError) as err:
        with open_executor(address, connect_timeout_s=1):
            pass
    assert str(err.value) == f"{address}: no dask scheduler answered within 1 s"


# --------------------------------------------------------------------------------------------
# Without dask (the Blender extension does not bundle it)

@pytest.fixture
def without_dask(monkeypatch):
    """dask and dask.distributed as if not installed (the Blender extension's case)."""
    for name in [m for m in sys.modules if m == "dask" or m.startswith(("dask.", "distributed"))]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "dask", None)  # `import dask` now raises ImportError
    monkeypatch.setitem(sys.modules, "distributed", None)


def test_without_dask_threads_run_and_dask_schedulers_say_what_to_install(data, without_dask):
    with pytest.raises(ImportError):
        importlib.import_module("distributed")
    total, _, _ = run_toy("threads:2", data)
    np.testing.assert_array_equal(total["sum"], expected(data)["sum"])
    for spec in ("processes:2", "tcp://127.0.0.1:8786"):
        with pytest.raises(SchedulerError) as err:
            with open_executor(spec):
                pass
        assert str(err.value) == (
            f"--scheduler: {spec} needs dask.distributed, which is not installed: install the "
            "console extra (pip install 'spectral-brdf-capture[console]') or use --scheduler "
            "threads")


def test_core_imports_without_importing_dask():
    code = ("import sys, spectral_brdf.core.scheduler, spectral_brdf.core.cli; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env={**os.environ})
    assert out.stdout.strip() == "[]"


def test_the_blender_extension_does_not_bundle_dask():
    pinned = (REPO_ROOT / "tools" / "extension-wheels.txt").read_text().splitlines()
    names = {line.split("#")[0].split("==")[0].strip().lower() for line in pinned}
    manifest = (REPO_ROOT / "blender_manifest.toml").read_text().lower()
    assert "scipy" in names and "scipy-" in manifest  # the lists are the ones that ship
    for dist in ("dask", "distributed", "tornado", "cloudpickle", "msgpack"):
        assert dist not in names
        assert f"/{dist}-" not in manifest


# --------------------------------------------------------------------------------------------
# The command line

def test_cli_refuses_a_bad_scheduler_before_reading_the_survey(tmp_path, capsys):
    status = cli.main(["run", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "r"),
                       "--scheduler", "threads:0"])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert err.startswith("spectral-brdf: error: --scheduler: 'threads:0': the number of "
                          "threads must be a positive whole number") and "\n" not in err
    assert not (tmp_path / "r").exists()


def test_cli_without_dask_says_what_to_install_before_reading_the_survey(tmp_path, capsys,
                                                                          without_dask):
    status = cli.main(["run", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "r"),
                       "--scheduler", "processes:2"])
    assert status == 2
    assert capsys.readouterr().err == (
        "spectral-brdf: error: --scheduler: processes:2 needs dask.distributed, which is not "
        "installed: install the console extra (pip install 'spectral-brdf-capture[console]') "
        "or use --scheduler threads\n")


@pytest.mark.parametrize("argv, want", [
    ([], SchedulerSpec("serial")),
    (["--scheduler", "processes:3"], SchedulerSpec("processes", 3)),
    (["--scheduler", "tcp://node7:8786"], SchedulerSpec("address", address="tcp://node7:8786")),
])
def test_cli_passes_the_scheduler_to_run_survey(argv, want, tmp_path, monkeypatch):
    calls = []

    def fake_run_survey(survey, out, **kwargs):
        calls.append(kwargs["scheduler"])
        raise InputError(survey, "stop here")

    monkeypatch.setattr(pipeline, "run_survey", fake_run_survey)
    status = cli.main(["run", str(tmp_path / "s.toml"), "--out", str(tmp_path / "r"), *argv])
    assert status == 2 and calls == [want]


def test_run_survey_checks_its_scheduler_argument(tmp_path):
    with pytest.raises(InputError, match=r"^scheduler: 'threads:x'"):
        pipeline.run_survey(tmp_path / "missing.toml", tmp_path / "r", scheduler="threads:x")


@pytest.mark.parametrize("argv, want", [([], "knn"), (["--normals", "cells"], "cells")])
def test_cli_passes_the_normal_method_to_run_survey(argv, want, tmp_path, monkeypatch):
    calls = []

    def fake_run_survey(survey, out, **kwargs):
        calls.append(kwargs["options"].normals)
        raise InputError(survey, "stop here")

    monkeypatch.setattr(pipeline, "run_survey", fake_run_survey)
    status = cli.main(["run", str(tmp_path / "s.toml"), "--out", str(tmp_path / "r"), *argv])
    assert status == 2 and calls == [want]


def test_cli_refuses_an_unknown_normal_method(tmp_path, capsys):
    status = cli.main(["run", str(tmp_path / "s.toml"), "--out", str(tmp_path / "r"),
                       "--normals", "pca"])
    assert status == 2
    assert "invalid choice: 'pca'" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
