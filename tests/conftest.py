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
