# SPDX-License-Identifier: GPL-3.0-or-later
"""Test helper: a copy of a survey with absolute paths and edits (tomllib + tomli_w)."""

from __future__ import annotations

import tomllib
from pathlib import Path

import tomli_w


def edited_survey(src: Path, dst: Path, edit=None) -> Path:
    """A copy of ``src/survey.toml`` in ``dst`` with absolute paths, changed by ``edit(doc)``."""
    doc = tomllib.loads((src / "survey.toml").read_text(encoding="utf-8"))

    def absolute(p):
        return str((src / p).resolve())

    doc["point_cloud"]["path"] = absolute(doc["point_cloud"]["path"])
    for flight in doc["flight"]:
        for swath in flight["swath"]:
            swath["path"] = absolute(swath["path"])
    for m in doc["material"]:
        if "library" in m["reference"]:
            m["reference"]["library"] = absolute(m["reference"]["library"])
    if "truth" in doc:
        doc["truth"]["path"] = absolute(doc["truth"]["path"])
    if edit is not None:
        edit(doc)
    dst.mkdir(parents=True, exist_ok=True)
    path = dst / "survey.toml"
    path.write_text(tomli_w.dumps(doc), encoding="utf-8")
    return path
