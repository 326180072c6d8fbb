# SPDX-License-Identifier: GPL-3.0-or-later
"""truth.json schema checks (core/io/truth.py) on the tiny demo's real truth file."""

from __future__ import annotations

import json
import shutil

import pytest

from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io.survey import load_survey
from spectral_brdf.core.io.truth import load_truth


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from spectral_brdf.core.synthetic.generate import SurveyConfig, generate_survey

    folder = tmp_path_factory.mktemp("truth") / "tiny"
    paths = generate_survey(folder, SurveyConfig.preset("tiny", seed=0))
    return load_survey(paths["survey"]), paths["truth"]


def _write(tmp_path, truth_path, doc):
    """A truth.json beside the real one (so that its relative raster paths resolve)."""
    p = truth_path.parent / f"t-{tmp_path.name}.json"
    p.write_text(json.dumps(doc))
    return p


def test_the_demo_truth_passes(tiny):
    survey, truth = tiny
    doc = load_truth(truth, survey)
    assert [m["label"] for m in doc["materials"]] == list(range(1, 9))
    assert {s["name"] for s in doc["swaths"]} == {"swath-1", "swath-2"}


@pytest.mark.parametrize("doc, words", [
    ([], "must be a JSON object with 'materials' and 'swaths', not an array"),
    ({}, "has no 'materials'"),
    ({"swaths": []}, "has no 'materials'"),
    ({"materials": [], "swaths": []}, "'materials' must be a non-empty array"),
    ({"materials": {}, "swaths": []}, "'materials' must be a non-empty array, not an object"),
    ({"materials": [1], "swaths": [{}]}, "materials[0] must be an object"),
    ({"materials": [{"label": "1", "model": {}}], "swaths": [{}]}, "'label' must be an integer"),
    ({"materials": [{"label": 9, "model": {}}], "swaths": [{}]},
     "label 9 is not a material of the survey (1-8)"),
    ({"materials": [{"label": 1}], "swaths": [{}]}, "has no 'model'"),
    ({"materials": [{"label": 1, "model": {"type": "Nope"}}], "swaths": [{}]},
     "unknown BRDF model type"),
])
def test_schema_errors_are_one_line(tiny, tmp_path, doc, words):
    survey, truth = tiny
    p = _write(tmp_path, truth, doc)
    with pytest.raises(InputError) as err:
        load_truth(p, survey)
    text = str(err.value)
    assert words in text and str(p) in text and "\n" not in text


def test_swath_errors(tiny, tmp_path):
    survey, truth = tiny
    real = json.loads(truth.read_text())
    # a truth swath the survey does not use is accepted (a survey of part of the demo)
    doc = dict(real, swaths=[dict(real["swaths"][0], name="swath-9")])
    assert load_truth(_write(tmp_path, truth, doc), survey)["swaths"][0]["name"] == "swath-9"
    doc = dict(real, swaths=[dict(real["swaths"][0], normals="swath-1_labels.hdr")])
    with pytest.raises(InputError, match="normals raster swath-1_labels.hdr has 1 bands, needs 3"):
        load_truth(_write(tmp_path, truth, doc), survey)
    doc = dict(real, swaths=[dict(real["swaths"][0], normals="missing.hdr")])
    with pytest.raises(InputError, match="normals 'missing.hdr' does not exist"):
        load_truth(_write(tmp_path, truth, doc), survey)
    doc = dict(real, swaths=[{k: v for k, v in real["swaths"][0].items() if k != "labels"}])
    with pytest.raises(InputError, match="'labels' must be the path of a raster, not null"):
        load_truth(_write(tmp_path, truth, doc), survey)


def test_raster_of_the_wrong_shape(tiny, tmp_path):
    survey, truth = tiny
    real = json.loads(truth.read_text())
    folder = truth.parent
    hdr = (folder / "swath-1_labels.hdr").read_text()
    import re

    lines = int(re.search(r"lines\s*=\s*(\d+)", hdr).group(1))
    shutil.copy(folder / "swath-1_labels.img", folder / "short_labels.img")
    (folder / "short_labels.hdr").write_text(re.sub(r"lines\s*=\s*\d+", f"lines = {lines - 1}", hdr))
    doc = dict(real, swaths=[dict(real["swaths"][0], labels="short_labels.hdr")])
    with pytest.raises(InputError, match=f"labels raster short_labels.hdr is {lines - 1} x"):
        load_truth(_write(tmp_path, truth, doc), survey)


def test_not_json(tiny, tmp_path):
    survey, truth = tiny
    p = truth.parent / "bad.json"
    p.write_bytes(b"{\"materials\": [")
    with pytest.raises(InputError, match="is not valid JSON"):
        load_truth(p, survey)
    p.write_bytes(b"\xff\xfe")
    with pytest.raises(InputError, match="not UTF-8"):
        load_truth(p, survey)
