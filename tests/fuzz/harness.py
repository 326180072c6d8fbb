# SPDX-License-Identifier: GPL-3.0-or-later
"""Run the command line in a child process under a memory cap and a time limit.

Every malformed input must end in one of two ways: the contract's single ``error:`` line on
stderr with exit status 2, naming the file, or a success. A hang (time limit), a memory
blow-up (``RLIMIT_AS``: MemoryError or a killed child) or a traceback fails the test.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
MEMORY_CAP_BYTES = 3 * 1024**3
TIME_LIMIT_S = 60.0
FUZZ_PROFILE = ["fuzz-ci"]  # set by tests/fuzz/conftest.py from --fuzz-long


def fuzz_settings(**overrides):
    """The hypothesis settings of a fuzz test: the active profile (CI or --fuzz-long); in CI
    ``ci_examples`` / ``long_examples`` (when given) replace the profile's example count."""
    from hypothesis import settings

    ci = overrides.pop("ci_examples", None)
    long = overrides.pop("long_examples", None)
    parent = settings.get_profile(FUZZ_PROFILE[0])
    if ci is not None and FUZZ_PROFILE[0] == "fuzz-ci":
        overrides["max_examples"] = ci
    if long is not None and FUZZ_PROFILE[0] == "fuzz-long":
        overrides["max_examples"] = long
    return settings(parent, **overrides)


@dataclass
class Outcome:
    returncode: int | None  # None: killed by the time limit
    stdout: str
    stderr: str

    @property
    def hung(self) -> bool:
        return self.returncode is None


def _limit(memory_bytes: int):
    def apply():
        resource.setrlimit(resource.RLIMIT_AS, (memory_bytes, memory_bytes))
    return apply


def run_cli(args, *, cwd=None, timeout_s: float = TIME_LIMIT_S,
            memory_bytes: int = MEMORY_CAP_BYTES, env=None) -> Outcome:
    """``python -m spectral_brdf.core.cli ARGS`` in a child with RLIMIT_AS and a timeout."""
    full_env = dict(os.environ)
    full_env.update(env or {})
    try:
        cp = subprocess.run([sys.executable, "-m", "spectral_brdf.core.cli", *map(str, args)],
                            cwd=cwd, capture_output=True, text=True, timeout=timeout_s,
                            preexec_fn=_limit(memory_bytes), env=full_env)
    except subprocess.TimeoutExpired as exc:
        return Outcome(None, exc.stdout or "", exc.stderr or "")
    return Outcome(cp.returncode, cp.stdout, cp.stderr)


def assert_clean_error(out: Outcome, name: str, *words: str) -> str:
    """Exit 2 and exactly one stderr line ``...: error: ...`` that names ``name``."""
    assert not out.hung, f"hung (time limit): {out.stderr[-2000:]}"
    err = out.stderr.strip("\n")
    assert "Traceback" not in err, err[-3000:]
    assert out.returncode == 2, (out.returncode, err[-3000:])
    lines = [ln for ln in err.split("\n") if ln.strip()]
    assert len(lines) == 1, err[-3000:]
    assert "error:" in lines[0] and name in lines[0], lines[0]
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def assert_clean(out: Outcome, name: str) -> None:
    """A success (exit 0, no traceback) or a clean one-line error."""
    assert not out.hung, f"hung (time limit): {out.stderr[-2000:]}"
    if out.returncode == 0:
        assert "Traceback" not in out.stderr, out.stderr[-3000:]
        return
    assert_clean_error(out, name)


class Worker:
    """A long-lived :mod:`tests.fuzz.worker` child under ``RLIMIT_AS``; a request that takes
    longer than ``timeout_s`` kills it (the outcome is ``hang``) and the next request starts a
    new one. Python's start-up (numpy, scipy) is paid once, not per example."""

    def __init__(self, memory_bytes: int = MEMORY_CAP_BYTES, timeout_s: float = 30.0):
        self.memory_bytes = memory_bytes
        self.timeout_s = timeout_s
        self.proc = None

    def _start(self):
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("worker.py"))],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL, text=True, bufsize=1,
                                     preexec_fn=_limit(self.memory_bytes))

    def request(self, **req) -> dict:
        import json
        import select

        if self.proc is None or self.proc.poll() is not None:
            self._start()
        self.proc.stdin.write(json.dumps({k: str(v) for k, v in req.items()}) + "\n")
        self.proc.stdin.flush()
        ready, _, _ = select.select([self.proc.stdout], [], [], self.timeout_s)
        if not ready:
            self.close()
            reply = {"outcome": "hang", "message": f"no answer within {self.timeout_s:g} s"}
            count(req.get("kind", "?"), reply)
            return reply
        line = self.proc.stdout.readline()
        if not line:
            code = self.proc.wait()
            self.proc = None
            return {"outcome": "crash", "message": f"the worker died (status {code}: killed by "
                                                   "the memory cap?)"}
        reply = json.loads(line)
        count(req.get("kind", "?"), reply)
        return reply

    def close(self):
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait()
            self.proc = None


OUTCOMES: dict = {}  # (kind, outcome) -> count, printed at the end of the session


def count(kind: str, reply: dict) -> None:
    key = (kind, reply["outcome"])
    OUTCOMES[key] = OUTCOMES.get(key, 0) + 1


def assert_contract(reply: dict, path) -> None:
    """A clean InputError naming the file (its stem), or a success that passed validation."""
    outcome, message = reply["outcome"], reply["message"]
    if outcome == "ok":
        return
    assert outcome == "error", f"{outcome} on {path}:\n{message}"
    assert "\n" not in message, message
    stem = Path(path).name.split(".")[0]
    assert stem in message, (stem, message)
