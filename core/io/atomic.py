# SPDX-License-Identifier: GPL-3.0-or-later
"""Atomic writes: a file appears complete under its name, or not at all (docs/DESIGN.md).

Every writer writes to a temporary name in the target's own folder (so the rename stays on
one file system), then renames it onto the target with :func:`os.replace`; on any error the
temporary files are removed and the target is untouched. :func:`atomic_output` does it for
one or several files (renamed in order: the one that marks completion last);
:func:`replace_atomically` for one file written by a callback, creating its folder.
"""

from __future__ import annotations

import os
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

from ..errors import InputError

__all__ = ["atomic_output", "replace_atomically"]


@contextmanager
def atomic_output(*paths):
    """Write to temporary files beside each target and rename them on success.

    Yields a list of temporary paths (same folder and suffix as each target). On a normal
    exit they are renamed onto the targets **in the given order** (put the file that marks
    completion, e.g. an ENVI .hdr, last); on an exception they are deleted. Every writer of the
    project uses it (directly or through :func:`replace_atomically`).

    Raises
    ------
    InputError
        If a target folder does not exist or a file cannot be written.
    """
    targets = [Path(p) for p in paths]
    for t in targets:
        if not t.parent.is_dir():
            raise InputError(t, "output folder does not exist")
    token = uuid.uuid4().hex[:8]
    tmps = [t.with_name(f".{t.stem}.tmp-{os.getpid()}-{token}{t.suffix}") for t in targets]
    try:
        yield tmps
        for tmp, t in zip(tmps, targets):
            os.replace(tmp, t)
    except OSError as exc:
        _remove_all(tmps)
        where = targets[0]
        if exc.filename is not None:
            failed = Path(exc.filename)
            where = targets[tmps.index(failed)] if failed in tmps else failed
        raise InputError(where, f"cannot write: {exc.strerror or exc}") from None
    except BaseException:
        _remove_all(tmps)
        raise


def replace_atomically(path, write: Callable[[Path], object]) -> None:
    """``write(tmp)`` to a temporary name beside ``path`` (same suffix: numpy insists on
    .npz / .npy), then rename it onto ``path``; the parent folders are created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path) as (tmp,):
        write(tmp)


def _remove_all(paths) -> None:
    for p in paths:
        try:
            os.unlink(p)
        except FileNotFoundError:
            pass
