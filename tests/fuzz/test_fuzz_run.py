# SPDX-License-Identifier: GPL-3.0-or-later
"""Whole runs on survey variants that pass (or nearly pass) validation: a clean one-line error,
or a results folder that passes the results validator. Each run is a child process under a
3 GB memory cap and a time limit. CI runs a few examples (each is a pipeline run); the rest
under ``--fuzz-long``."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from hypothesis import given
from hypothesis import strategies as st

from .conftest import survey_variant
from .harness import assert_clean_error, fuzz_settings, run_cli

EDITS = st.fixed_dictionaries({}, optional={
    "knn": st.sampled_from((3, 8, 200)),
    "theta_o_bins": st.sampled_from((1, 9, 90)),
    "phi_o_bins": st.sampled_from((1, 12, 200)),
    "theta_i_edges_deg": st.sampled_from(([0.0, 90.0], [10.0, 30.0, 50.0], [0.0, 5.0, 85.0])),
    "band_range_nm": st.sampled_from(([440.0, 470.0], [600.0, 900.0], [300.0, 2000.0])),
    "min_cell_samples": st.sampled_from((1, 1000)),
    "threshold_rad": st.sampled_from((0.001, 0.3, 1.5)),
    "elevation_deg": st.sampled_from((1.0, 30.0, 90.0)),
    "altitude_m": st.sampled_from((300.0, 451.0, 460.0, 2000.0)),
    "memory_gb": st.sampled_from((0.05, 2.0)),
})


def _apply(doc, edits):
    doc["flight"][0]["swath"] = doc["flight"][0]["swath"][:1]  # one swath: half the time
    for k, v in edits.items():
        if k in ("threshold_rad",):
            doc["material"][0][k] = v
        elif k == "elevation_deg":
            doc["flight"][0]["sun"][k] = v
        elif k == "altitude_m":
            doc["flight"][0]["swath"][0]["sensor"][k] = v
        elif k == "memory_gb":
            doc["limits"] = {"memory_gb": v}
        else:
            doc["brdf"][k] = v


@fuzz_settings(ci_examples=4, long_examples=30)
@given(edits=EDITS)
def test_run_on_survey_variants(tiny_demo, edits):
    from spectral_brdf.core.results import check_results_layout, read_summary

    survey = survey_variant(tiny_demo, lambda doc: _apply(doc, edits))
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "res"
        result = run_cli(["run", survey, "--out", out], timeout_s=240)
        if result.returncode != 0:
            assert_clean_error(result, "", "")  # one line; the file named is checked below
            line = result.stderr.strip().splitlines()[-1]
            assert ": " in line.split("error: ", 1)[1], line
            assert not out.exists() and sorted(Path(d).iterdir()) == []
            return
        assert check_results_layout(out) >= 1
        summary = read_summary(out)
        assert sorted(p.name for p in Path(d).iterdir()) == ["res"]  # no scratch left
        n_bands = summary["bands"]["count"]
        assert n_bands >= 10
        for m in summary["materials"]:
            assert m["samples_used"] >= 0
        json.dumps(summary, allow_nan=False)
