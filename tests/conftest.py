# SPDX-License-Identifier: GPL-3.0-or-later
"""Shared fixtures. Core tests never import bpy; Blender tests live in tests/blender/."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
# Real data written by other people; present on every development machine and in CI, beside
# the repository (../shared/data). Never copied into the project.
SHARED_DATA = Path(os.environ.get("SPECTRAL_BRDF_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The folder of real test data; fails (does not skip) with a clear message if absent."""
    if not (SHARED_DATA / "README.md").is_file():
        pytest.fail(
            f"real test data not found at {SHARED_DATA}: these tests need ../shared/data beside "
            "the repository (or SPECTRAL_BRDF_SHARED_DATA pointing at it)",
            pytrace=False,
        )
    return SHARED_DATA


def pytest_addoption(parser):
    parser.addoption("--fuzz-long", action="store_true", default=False,
                     help="tests/fuzz: run many random examples (hypothesis profile 'long') "
                          "instead of CI's fixed, seeded budget")


# --------------------------------------------------------------------------------------------
# The tiny demo survey (noise on, seed 0: what ``spectral-brdf demo --size tiny`` writes) and
# its one run, shared by tests/test_pipeline.py, tests/test_fitting.py and
# tests/test_redesign_identical.py so the session generates and runs it once.


class SampleLog:
    """Collects the samples the pipeline bins (the run's ``sample_hook``)."""

    def __init__(self):
        self.parts: dict[str, list] = {}

    def __call__(self, swath_name, samples):
        self.parts.setdefault(swath_name, []).append(
            {k: samples[k] for k in ("row", "col", "label", "theta_i_deg", "theta_o_deg",
                                     "phi_o_deg", "cell")})

    def swath(self, name) -> dict:
        import numpy as np
        parts = self.parts[name]
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


@pytest.fixture(scope="session")
def tiny(tmp_path_factory) -> Path:
    """The tiny demo survey folder (``survey.toml``, cloud, swaths, ``truth/``)."""
    from spectral_brdf.core.synthetic.config import SurveyConfig
    from spectral_brdf.core.synthetic.generate import generate_survey
    out = tmp_path_factory.mktemp("tiny")
    generate_survey(out, SurveyConfig.preset("tiny", seed=0, noise=True))
    return out


@pytest.fixture(scope="session")
def tiny_run(tiny, tmp_path_factory) -> dict:
    """The tiny demo's run: ``summary``, results folder ``out``, accumulators ``acc`` and the
    binned ``samples`` (a :class:`SampleLog`)."""
    from spectral_brdf.core import pipeline
    log = SampleLog()
    base = tmp_path_factory.mktemp("tiny-run")
    out = base / "results"
    acc = base / "results-acc"
    summary = pipeline.run_survey(tiny / "survey.toml", out, accumulators_out=acc,
                                  sample_hook=log)
    return {"summary": summary, "out": out, "acc": acc, "samples": log}
