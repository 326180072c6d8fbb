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
