# SPDX-License-Identifier: GPL-3.0-or-later
"""Refactors do not change results: the tiny demo's ``summary.json``, noisy and realistic,
equals the baseline in ``tests/data/summary-tiny*.json`` number for number.

The baselines were written by the code before the issue-11 redesign (stage code moved out of
``core/pipeline.py``). Counts, strings and booleans must be equal; floats agree to 1e-12
relative. ``timing_s`` and ``software`` are not compared, and absolute paths are compared by
file name. A change that is *meant* to change results regenerates the baselines (see
``_regenerate`` below) and says so in its commit.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from spectral_brdf.core.pipeline import run_survey
from spectral_brdf.core.synthetic.config import SurveyConfig
from spectral_brdf.core.synthetic.generate import generate_survey

DATA = Path(__file__).parent / "data"
REL = 1e-12
# Keys added since the baselines by features that report more without changing any number
# the baseline holds (each names the change).
ADDED_KEYS = {
    "summary/geometry/normals",  # issue 10: which normal method ran ("knn" is the baseline's)
    "summary/point_cloud/points_outside_dsm",  # issue 11: outliers do not size the DSM
    "summary/state",  # issue 10: the run's mergeable state in DIR/state/ (run id, bytes)
}


def comparable(summary: dict) -> dict:
    """The summary without timing and version, absolute paths reduced to their file names."""
    d = {k: v for k, v in summary.items() if k not in ("timing_s", "software")}

    def norm(x):
        if isinstance(x, dict):
            return {k: norm(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [norm(v) for v in x]
        if isinstance(x, str) and x.startswith("/"):
            return Path(x).name
        return x
    return norm(d)


def _regenerate(summary: dict, name: str) -> None:  # pragma: no cover - by hand only
    (DATA / f"summary-{name}.json").write_text(
        json.dumps(comparable(summary), separators=(",", ":"), sort_keys=True) + "\n")


def assert_identical(got, want, path="summary"):
    assert type(got) is type(want) or (isinstance(got, (int, float))
                                       and isinstance(want, (int, float))
                                       and not isinstance(got, bool)
                                       and not isinstance(want, bool)), \
        f"{path}: {type(got).__name__} != {type(want).__name__}"
    if isinstance(want, dict):
        extra = sorted(k for k in got if k not in want and f"{path}/{k}" not in ADDED_KEYS)
        assert not extra and all(k in got for k in want), \
            f"{path}: keys {sorted(got)} != {sorted(want)}"
        for k in want:
            assert_identical(got[k], want[k], f"{path}/{k}")
    elif isinstance(want, list):
        assert len(got) == len(want), f"{path}: length {len(got)} != {len(want)}"
        for i, (g, w) in enumerate(zip(got, want)):
            assert_identical(g, w, f"{path}/{i}")
    elif isinstance(want, float) or isinstance(got, float):
        if isinstance(want, int) and isinstance(got, int):
            assert got == want, f"{path}: {got} != {want}"
        elif math.isnan(want):
            assert math.isnan(got), f"{path}: {got} != nan"
        else:
            assert got == want or abs(got - want) <= REL * abs(want), f"{path}: {got!r} != {want!r}"
    else:
        assert got == want, f"{path}: {got!r} != {want!r}"


def _baseline(name: str) -> dict:
    return json.loads((DATA / f"summary-{name}.json").read_text())


def test_tiny_demo_summary_is_unchanged(tiny_run):
    on_disk = json.loads((tiny_run["out"] / "summary.json").read_text())
    assert_identical(comparable(on_disk), _baseline("tiny"))


@pytest.fixture(scope="module")
def realistic_summary(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("identical-realistic")
    generate_survey(root / "survey", SurveyConfig.preset("tiny", realistic=True))
    run_survey(root / "survey" / "survey.toml", root / "results")
    return json.loads((root / "results" / "summary.json").read_text())


def test_realistic_tiny_demo_summary_is_unchanged(realistic_summary):
    assert_identical(comparable(realistic_summary), _baseline("tiny-realistic"))


def test_the_comparison_catches_a_change():
    want = _baseline("tiny")
    got = json.loads(json.dumps(want))
    got["validation"]["brdf"]["median_relative_error"] *= 1 + 1e-9
    with pytest.raises(AssertionError, match="median_relative_error"):
        assert_identical(got, want)
    got = json.loads(json.dumps(want))
    got["materials"][0]["samples_used"] += 1
    with pytest.raises(AssertionError, match="samples_used"):
        assert_identical(got, want)
