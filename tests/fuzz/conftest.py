# SPDX-License-Identifier: GPL-3.0-or-later
"""Fixtures of the fuzz and regression suite: the tiny demo, survey variants."""

from __future__ import annotations

import itertools
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

_counter = itertools.count()

# CI: a fixed budget of examples chosen deterministically (derandomize), ~2 minutes for the
# suite; `pytest tests/fuzz --fuzz-long`: many more, random (the database keeps failures).
settings.register_profile("fuzz-ci", max_examples=16, derandomize=True, deadline=None,
                          database=None, print_blob=True,
                          suppress_health_check=list(HealthCheck))
settings.register_profile("fuzz-long", max_examples=3000, deadline=None, print_blob=True,
                          suppress_health_check=list(HealthCheck))


def pytest_configure(config):
    # per test (harness.fuzz_settings), not load_profile: other suites' hypothesis tests keep
    # their own defaults
    from . import harness

    harness.FUZZ_PROFILE[0] = "fuzz-long" if config.getoption("--fuzz-long") else "fuzz-ci"


@pytest.fixture(scope="session")
def worker():
    """The reader worker (tests/fuzz/worker.py) under a 3 GB memory cap, 30 s per file."""
    from .harness import Worker

    w = Worker(timeout_s=30.0)
    yield w
    w.close()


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


def pytest_terminal_summary(terminalreporter):
    from .harness import OUTCOMES

    if OUTCOMES:
        kinds = sorted({k for k, _ in OUTCOMES})
        parts = [f"{k}: " + ", ".join(f"{o} {n}" for (kk, o), n in sorted(OUTCOMES.items())
                                      if kk == k) for k in kinds]
        terminalreporter.write_line("fuzz outcomes: " + "; ".join(parts))
