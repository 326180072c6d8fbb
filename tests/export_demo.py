# SPDX-License-Identifier: GPL-3.0-or-later
"""The tiny demo results folder shared by the export tests: generated and run once per test
session (a module-level cache, so every tests/test_export_*.py module reuses one run)."""

from __future__ import annotations

from pathlib import Path

from spectral_brdf.core import cli
from spectral_brdf.core.fitting import fit_results_dir, read_fit, write_fits

_CACHE: dict[str, Path] = {}


def demo_results(tmp_path_factory) -> Path:
    """``<tmp>/res``: the results of the tiny demo survey (seed 0); ``<tmp>/survey`` beside it."""
    if "res" not in _CACHE:
        root = tmp_path_factory.mktemp("export_demo")
        assert cli.main(["demo", str(root / "survey"), "--size", "tiny", "--generate-only"]) == 0
        assert cli.main(["run", str(root / "survey" / "survey.toml"), "--out", str(root / "res")]) == 0
        # The fits the exporters use (diffuse_ggx), written once as fit.json (the exporters
        # fit on the fly without it; tests/test_export_cli.py checks that path).
        fits = fit_results_dir(root / "res", models=("diffuse_ggx",))
        write_fits(root / "res", fits)
        _CACHE["res"] = root / "res"
    return _CACHE["res"]


def demo_fit(results: Path, slug: str):
    """The diffuse_ggx FitResult of a material of :func:`demo_results`."""
    return read_fit(results / "materials" / slug, "diffuse_ggx")
