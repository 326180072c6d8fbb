# SPDX-License-Identifier: GPL-3.0-or-later
"""The folders the project writes: which ones it may replace, and its scratch folders.

* Scratch folders (``.<DIR>.partial-*``, ``.<DIR>.old-*``, ``.spectral-brdf-samples-*``, the
  demo's ``.<folder>.partial-*``) are made by :func:`make_scratch`, which puts a lock file in
  them: the host, the PID and the process start time (``/proc/<pid>/stat`` field 22 on Linux;
  a PID alone is reused). :func:`remove_stale_scratch` removes, beside a new run's output,
  the scratch folders of killed runs: only folders whose name has one of the project's
  prefixes *and* whose lock names a process of this host that no longer runs (or a reused
  PID). A folder without a lock, or of another host, is left alone.
* :func:`check_demo_target`: the demo survey replaces only an empty folder or an earlier demo
  (its truth.json names the generator); shared by the CLI ``demo`` and the Blender operator.

docs/RESULTS.md, "Scratch folders", lists every scratch folder.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import tempfile
from pathlib import Path
from typing import Iterator

from .errors import InputError

__all__ = ["LOCK_NAME", "SAMPLES_PREFIX", "make_scratch", "scratch_folder", "write_lock", "read_lock",
           "lock_is_live", "process_start_time", "remove_stale_scratch", "scratch_prefixes",
           "demo_generator", "check_demo_target"]

LOCK_NAME = ".spectral-brdf-lock"
SAMPLES_PREFIX = ".spectral-brdf-samples-"


def process_start_time(pid: int) -> str | None:
    """The start time of process ``pid`` (clock ticks after boot, ``/proc/<pid>/stat`` field
    22) as text; None if there is no such process. Where ``/proc`` is missing, ``"?"`` for a
    live process (only the PID is then compared)."""
    try:
        with open(f"/proc/{int(pid)}/stat", "rb") as fh:
            stat = fh.read().decode("ascii", "replace")
    except FileNotFoundError:
        if os.path.isdir("/proc/self"):
            return None
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            return None
        except PermissionError:
            return "?"
        return "?"
    except OSError:
        return None
    # the command name (field 2) is in parentheses and may contain spaces: split after it
    fields = stat[stat.rfind(")") + 2:].split()
    return fields[19] if len(fields) > 19 else None


def write_lock(folder) -> Path:
    """Write ``folder/.spectral-brdf-lock`` naming this process."""
    p = Path(folder) / LOCK_NAME
    pid = os.getpid()
    p.write_text(json.dumps({"program": "spectral-brdf", "host": socket.gethostname(),
                             "pid": pid, "start": process_start_time(pid)}) + "\n",
                 encoding="utf-8")
    return p


def read_lock(folder) -> dict | None:
    """The lock of a scratch folder, None if it has none (or not one of the project's)."""
    try:
        doc = json.loads((Path(folder) / LOCK_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or doc.get("program") != "spectral-brdf" \
            or not isinstance(doc.get("pid"), int):
        return None
    return doc


def lock_is_live(lock: dict) -> bool:
    """True unless the lock's process is known to be gone (same host, PID not running or
    running with another start time)."""
    if lock.get("host") != socket.gethostname():
        return True  # cannot tell: leave it
    start = process_start_time(lock["pid"])
    if start is None:
        return False
    return start == "?" or lock.get("start") in (None, "?") or start == lock.get("start")


def make_scratch(parent, prefix: str) -> Path:
    """``tempfile.mkdtemp(prefix=prefix, dir=parent)`` with this process's lock inside."""
    path = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
    try:
        write_lock(path)
    except BaseException:
        shutil.rmtree(path, ignore_errors=True)
        raise
    return path


@contextlib.contextmanager
def scratch_folder(parent, prefix: str) -> Iterator[Path]:
    """:func:`make_scratch` for the duration of a ``with`` block, removed on every path."""
    path = make_scratch(parent, prefix)
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def scratch_prefixes(out_name: str) -> tuple[str, ...]:
    """Name prefixes of the scratch folders of a run into ``<parent>/<out_name>``."""
    return (f".{out_name}.partial-", f".{out_name}.old-", SAMPLES_PREFIX)


def remove_stale_scratch(parent, out_name: str) -> list[Path]:
    """Remove the project's scratch folders of killed runs beside ``parent/out_name``.

    Returns the removed folders. Only folders with one of :func:`scratch_prefixes` whose lock
    file names a dead process are removed.
    """
    parent = Path(parent)
    removed = []
    prefixes = scratch_prefixes(out_name)
    try:
        entries = list(os.scandir(parent))
    except OSError:
        return removed
    for entry in entries:
        if not entry.name.startswith(prefixes) or not entry.is_dir(follow_symlinks=False):
            continue
        lock = read_lock(entry.path)
        if lock is None or lock_is_live(lock):
            continue
        shutil.rmtree(entry.path, ignore_errors=True)
        removed.append(Path(entry.path))
    return removed


# --------------------------------------------------------------------------------------------
# The demo survey's target folder


def demo_generator(folder) -> dict | None:
    """The ``generator`` record of a demo survey folder's truth.json, None if it is not one."""
    folder = os.fspath(folder)
    try:
        with open(os.path.join(folder, "truth", "truth.json"), encoding="utf-8") as fh:
            generator = json.load(fh)["generator"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not isinstance(generator, dict) or not os.path.isfile(os.path.join(folder, "survey.toml")):
        return None
    return generator


def check_demo_target(folder) -> None:
    """Refuse a target the demo must not replace: a file, or a folder of other files.

    Only an empty folder or an earlier demo survey (its truth.json names the generator) is
    replaced, so a user's own survey folder is never overwritten.

    Raises
    ------
    InputError
    """
    folder = os.fspath(folder)
    if not os.path.exists(folder):
        return
    if not os.path.isdir(folder):
        raise InputError(folder, "is a file, not a folder for the demo survey")
    entries = sorted(os.listdir(folder))
    if entries and demo_generator(folder) is None:
        shown = ", ".join(entries[:5]) + (f", ... ({len(entries) - 5} more)" if len(entries) > 5
                                          else "")
        raise InputError(folder, f"holds other files (not a demo survey); refusing to replace "
                                 f"them, choose an empty or new folder (found: {shown})")
