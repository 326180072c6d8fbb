# SPDX-License-Identifier: GPL-3.0-or-later
"""The exception type for a user's mistake, and the one for a run the user cancelled."""

from __future__ import annotations

import os


class InputError(Exception):
    """Bad input the user can fix: a missing file, a malformed header, a wrong value.

    ``str(err)`` is a single line, ``"<path>: <problem>"``, suitable for stderr or
    ``Operator.report``. Anything that is not the user's fault is *not* an InputError.

    Parameters
    ----------
    path : str or os.PathLike or None
        The file (or survey key) the problem is about.
    problem : str
        What is wrong, in one sentence, without a trailing full stop.
    """

    def __init__(self, path: str | os.PathLike | None, problem: str):
        self.path = None if path is None else os.fspath(path)
        self.problem = " ".join(str(problem).split())
        super().__init__(str(self))

    def __str__(self) -> str:
        return self.problem if self.path is None else f"{self.path}: {self.problem}"

    def __reduce__(self):
        # Pickled by its two fields (a dask worker sends a task's InputError back to the driver;
        # the default would call ``InputError(message)`` and fail for want of ``problem``).
        return (type(self), (self.path, self.problem))


class Cancelled(Exception):
    """The user asked to stop (a ``cancel()`` callback returned True); nothing is written.

    Raised by :func:`.scheduler.Executor.imap` and by the pipeline (``core.pipeline`` re-exports
    it), so one ``except Cancelled`` covers both.
    """
