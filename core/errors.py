# SPDX-License-Identifier: GPL-3.0-or-later
"""The one exception type for a user's mistake."""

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
