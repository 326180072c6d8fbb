# SPDX-License-Identifier: GPL-3.0-or-later
"""Fixtures of the fuzz and regression suite: the tiny demo, survey variants."""

from __future__ import annotations

import itertools
import tomllib
from pathlib import Path

import pytest

_counter = itertools.count()


@pytest.fixture(scope="session")
def tiny_demo(tmp_path_factory) -> Path:
    """The tiny synthetic demo survey (generated once per session; never modified)."""
    from spectral_brdf.core.synthetic.generate import SurveyConfig, generate_survey

    out = tmp_path_factory.mktemp("fuzz-tiny") / "tiny"
    generate_survey(out, SurveyConfig.preset("tiny", seed=0, noise=True))
    return out


def survey_variant(demo: Path, edit=None, text: str | None = None) -> Path:
    """A new survey file *inside* the demo folder (relative paths resolve), made by
    ``edit(doc)`` on the demo's survey, or given as raw ``text``."""
    import tomli_w

    path = demo / f"variant-{next(_counter)}.toml"
    if text is None:
        doc = tomllib.loads((demo / "survey.toml").read_text(encoding="utf-8"))
        if edit is not None:
            edit(doc)
        text = tomli_w.dumps(doc)
    path.write_text(text, encoding="utf-8")
    return path
