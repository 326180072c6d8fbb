# SPDX-License-Identifier: GPL-3.0-or-later
"""The tiny demo results folder shared by the export tests: generated and run once per test
session (a module-level cache, so every tests/test_export_*.py module reuses one run)."""

from __future__ import annotations

from pathlib import Path

from spectral_brdf.core import cli

_CACHE: dict[str, Path] = {}


def demo_results(tmp_path_factory) -> Path:
    """``<tmp>/res``: the results of the tiny demo survey (seed 0); ``<tmp>/survey`` beside it."""
    if "res" not in _CACHE:
        root = tmp_path_factory.mktemp("export_demo")
        assert cli.main(["demo", str(root / "survey"), "--size", "tiny", "--generate-only"]) == 0
        assert cli.main(["run", str(root / "survey" / "survey.toml"), "--out", str(root / "res")]) == 0
        _CACHE["res"] = root / "res"
    return _CACHE["res"]
