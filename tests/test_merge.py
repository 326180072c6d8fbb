# SPDX-License-Identifier: GPL-3.0-or-later
"""Campaign merge (issue 10): the merge of the runs of two halves of the tiny demo equals the
run of the whole survey, and the merge refuses what it cannot merge, in one line.

Survey A is the tiny demo with only swath-1, survey B with only swath-2 (same flight, same
cloud, same truth); the full survey is the tiny demo itself (``tiny_run`` of conftest).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from spectral_brdf.core import binning, partials
from spectral_brdf.core.cli import main
from spectral_brdf.core.errors import InputError
from spectral_brdf.core.merge import merge_results
from spectral_brdf.core.pipeline import run_survey
from spectral_brdf.core.results import read_material_brdf

from survey_edit import edited_survey

REL = 1e-9


def _only_swath(name):
    def edit(doc):
        for flight in doc["flight"]:
            flight["swath"] = [s for s in flight["swath"] if s["name"] == name]
    return edit


@pytest.fixture(scope="module")
def halves(tiny, tmp_path_factory):
    """Results folders of survey A (swath-1) and B (swath-2), and their merge."""
    base = tmp_path_factory.mktemp("merge")
    out = {}
    for key, swath in (("a", "swath-1"), ("b", "swath-2")):
        survey = edited_survey(tiny, base / f"survey-{key}", _only_swath(swath))
        run_survey(survey, base / f"results-{key}")
        out[key] = base / f"results-{key}"
    out["merged"] = base / "merged"
    out["summary"] = merge_results([out["a"], out["b"]], out["merged"])
    out["base"] = base
    return out


def _close(got, want, rel=REL, scale=None):
    """Equal NaN pattern, then within ``rel`` relative, or ``rel x scale`` absolute (a
    standard deviation of equal values is rounding noise of ~1e-17 x the mean)."""
    got, want = np.asarray(got, dtype=np.float64), np.asarray(want, dtype=np.float64)
    assert got.shape == want.shape
    assert np.array_equal(np.isnan(got), np.isnan(want))
    ok = ~np.isnan(want)
    atol = 0.0 if scale is None else rel * scale
    np.testing.assert_allclose(got[ok], want[ok], rtol=rel, atol=atol)


def _assert_json_close(got, want, path="", rel=REL):
    if isinstance(want, dict):
        assert sorted(got) == sorted(want), f"{path}: keys {sorted(got)} != {sorted(want)}"
        for k in want:
            _assert_json_close(got[k], want[k], f"{path}/{k}", rel)
    elif isinstance(want, list):
        assert len(got) == len(want), path
        for i, (g, w) in enumerate(zip(got, want)):
            _assert_json_close(g, w, f"{path}/{i}", rel)
    elif isinstance(want, float) and not isinstance(want, bool):
        assert got == pytest.approx(want, rel=rel, abs=1e-12), path
    else:
        assert got == want, path


def test_merge_equals_the_full_run_grids(halves, tiny_run):
    full = json.loads((tiny_run["out"] / "summary.json").read_text())
    for entry in full["materials"]:
        want = read_material_brdf(tiny_run["out"] / "materials" / entry["slug"])
        got = read_material_brdf(halves["merged"] / "materials" / entry["slug"])
        assert np.array_equal(got["count"], want["count"]), entry["name"]
        assert np.array_equal(got["trimmed_count"], want["trimmed_count"]), entry["name"]
        assert got["count"].sum() == entry["samples_used"] > 0
        # float32 on disk: the float64 values agree to 1e-9, so the stored ones to one ulp
        scale = float(np.nanmax(np.abs(want["mean"])))
        for key in ("mean", "std", "trimmed_mean", "trimmed_std"):
            _close(got[key], want[key], rel=2 ** -23, scale=scale)
    a = partials.load_state(halves["a"])[1]
    b = partials.load_state(halves["b"])[1]
    full_state = partials.load_state(tiny_run["out"])[1]
    merged = partials.load_state(halves["merged"])[1]
    assert np.array_equal(merged.confusion, full_state.confusion)
    assert np.array_equal(merged.confusion, a.confusion + b.confusion)
    for m in full_state.materials:
        g = merged.material(m.name)
        # counts identical, float64 means and deviations within 1e-9
        for name in ("acc", "angle_acc", "truth_acc"):
            x, y = getattr(g, name), getattr(m, name)
            assert np.array_equal(x.count, y.count), (m.name, name)
            _close(x.mean(), y.mean())
            _close(x.std(), y.std(), scale=float(np.nanmax(np.abs(y.mean()))))
        assert np.array_equal(g.normal_counts, m.normal_counts)
        assert np.array_equal(g.normal_err_all.counts, m.normal_err_all.counts)
        assert np.array_equal(g.normal_err_planar.counts, m.normal_err_planar.counts)
        assert (g.segmented, g.refined, g.discarded) == (m.segmented, m.refined, m.discarded)
        # the store is the concatenation of A's and B's, i.e. the full run's samples in order
        assert len(g.store) == len(m.store) == len(a.material(m.name).store) + len(
            b.material(m.name).store)
        gc = np.concatenate([c for c, _ in g.store.iter_chunks()])
        mc = np.concatenate([c for c, _ in m.store.iter_chunks()])
        assert np.array_equal(gc, mc)
        gv = np.concatenate([v for _, v in g.store.iter_chunks()])
        mv = np.concatenate([v for _, v in m.store.iter_chunks()])
        assert np.array_equal(gv, mv)  # float32 spectra, bit for bit
        # the trimming on the merged store equals the full run's exactly (same rule, same order)
        t_got = binning.trimmed_stats(g.store, g.acc.grid)
        t_want = binning.trimmed_stats(m.store, m.acc.grid)
        assert np.array_equal(t_got[0], t_want[0])
        _close(t_got[1], t_want[1])
        _close(t_got[2], t_want[2], scale=float(np.nanmax(np.abs(t_want[1]))))
        # the forecast keeps the same deciding samples, in the same order
        assert np.array_equal(g.forecast.occupied, m.forecast.occupied)
        assert np.array_equal(g.forecast.normal_occupied, m.forecast.normal_occupied)
        for x, y in zip(g.forecast.samples(), m.forecast.samples()):
            assert np.array_equal(x, y)


def test_merge_equals_the_full_run_summary(halves, tiny_run):
    full = json.loads((tiny_run["out"] / "summary.json").read_text())
    got = json.loads((halves["merged"] / "summary.json").read_text())
    assert got == halves["summary"] | {"layout_version": got["layout_version"],
                                       "software": got["software"]}
    for key in ("grid", "bands", "flights", "swaths", "point_cloud", "geometry"):
        _assert_json_close(got[key], full[key], key)
    assert len(got["materials"]) == len(full["materials"]) == 8
    for g, w in zip(got["materials"], full["materials"]):
        _assert_json_close(g, w, f"materials/{w['name']}")
    assert sum(m["samples_used"] for m in got["materials"]) > 200_000
    _assert_json_close(got["validation"], full["validation"], "validation")
    assert got["merge"]["folders"] == [str(halves["a"]), str(halves["b"])]
    assert got["merge"]["forecast"] == "merged" and got["merge"]["validation"] == "merged"
    a = json.loads((halves["a"] / "summary.json").read_text())
    b = json.loads((halves["b"] / "summary.json").read_text())
    assert got["merge"]["runs"] == [a["state"]["run_id"], b["state"]["run_id"]]
    assert sorted(p.name for p in (halves["merged"] / "labels").iterdir()) == sorted(
        p.name for p in (tiny_run["out"] / "labels").iterdir())
    # the merged folder is mergeable again, and has the layout of a run's
    assert (halves["merged"] / "state" / "state.json").is_file()
    assert sorted(p.name for p in (halves["merged"] / "materials" / "grass").iterdir()) == \
        sorted(p.name for p in (tiny_run["out"] / "materials" / "grass").iterdir())
    # the inputs are untouched (the merge links their sample chunks, never moves them)
    assert len(partials.load_state(halves["a"])[1].material("grass").store) == \
        a["materials"][-1]["samples_used"]


def test_state_layout_and_size(tiny_run):
    out = tiny_run["out"]
    summary = json.loads((out / "summary.json").read_text())
    used = sum(m["samples_used"] for m in summary["materials"])
    n_bands = summary["bands"]["count"]
    size = partials.state_size_bytes(out)
    assert summary["state"]["saved"] is True and summary["state"]["bytes"] == size
    store = sum(p.stat().st_size for p in (out / "state").rglob("chunk_*.npy"))
    # the store: 4 bytes of cell, 4 of band mean + 4 x bands of spectrum per used sample,
    # plus .npy headers; every chunk keeps its band means (the trimming reads no spectrum)
    assert used * (8 + 4 * n_bands) <= store <= used * (8 + 4 * n_bands) + 450 * 128
    cells = sorted((out / "state").rglob("chunk_*_cells.npy"))
    assert cells and all(binning.mean_path(c).is_file() for c in cells)
    assert size - store < 40e6  # the reductions (compressed npz), a few MB per material
    marker = json.loads((out / ".spectral-brdf-results").read_text())
    assert "state/state.json" in marker["files"]


def test_lean_run_has_no_state_and_is_refused(halves, tiny, tmp_path, capsys):
    survey = edited_survey(tiny, tmp_path / "s", _only_swath("swath-1"))
    assert main(["run", str(survey), "--out", str(tmp_path / "lean"), "--lean"]) == 0
    assert not (tmp_path / "lean" / "state").exists()
    summary = json.loads((tmp_path / "lean" / "summary.json").read_text())
    assert summary["state"]["saved"] is False and summary["state"]["bytes"] == 0
    capsys.readouterr()
    assert main(["merge", str(halves["a"]), str(tmp_path / "lean"),
                 "--out", str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"spectral-brdf: error: {tmp_path / 'lean'}: has no state/ (a run with "
                   "--lean, or an older version): it cannot be merged; run the survey again "
                   "without --lean")
    assert not (tmp_path / "m").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def _copy_with_meta(src: Path, dst: Path, edit) -> Path:
    """A copy of a results folder whose state meta is changed by ``edit(meta)`` (a new run
    id: not the same run)."""
    shutil.copytree(src, dst)
    path = dst / "state" / "state.json"
    doc = json.loads(path.read_text())
    doc["meta"]["run_id"] = "0" * 32
    edit(doc)
    path.write_text(json.dumps(doc))
    return dst


def _refused(args, capsys) -> str:
    capsys.readouterr()
    assert main(["merge", *map(str, args)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if not line.startswith("[")]  # not progress
    assert len(errors) == 1, err
    return errors[0]


def test_refusals(halves, tmp_path, capsys):
    a, b = halves["a"], halves["b"]
    out = tmp_path / "m"

    def grid(doc):
        doc["meta"]["grid"]["theta_o_bins"] = 8
    other = _copy_with_meta(b, tmp_path / "grid", grid)
    err = _refused([a, other, "--out", out], capsys)
    assert err.startswith(f"spectral-brdf: error: {other}: cannot be merged with {a}: BRDF grid")

    def bands(doc):
        doc["meta"]["wavelengths_nm"][3] += 1.0
    other = _copy_with_meta(b, tmp_path / "bands", bands)
    err = _refused([a, other, "--out", out], capsys)
    assert err.startswith(f"spectral-brdf: error: {other}: cannot be merged with {a}: band 3 "
                          "is at")

    def fewer_bands(doc):
        del doc["meta"]["wavelengths_nm"][-1]
    other = _copy_with_meta(b, tmp_path / "fewer", fewer_bands)
    err = _refused([a, other, "--out", out], capsys)
    assert "band count 199 (the first folder has 200)" in err

    def rename(doc):
        doc["materials"][0]["name"] = "terracotta"
    other = _copy_with_meta(b, tmp_path / "renamed", rename)
    err = _refused([a, other, "--out", out], capsys)
    assert err == (f"spectral-brdf: error: {other}: cannot be merged with {a}: materials "
                   "differ (only here: terracotta; only there: red roof tile); map names with "
                   "--material OLD=NEW")
    # the same accepted with --material, and equal to the merge of the originals
    capsys.readouterr()
    assert main(["merge", str(a), str(other), "--out", str(out),
                 "--material", "terracotta=red roof tile"]) == 0
    got = read_material_brdf(out / "materials" / "red-roof-tile")
    want = read_material_brdf(halves["merged"] / "materials" / "red-roof-tile")
    assert np.array_equal(got["count"], want["count"]) and got["count"].sum() > 0
    assert json.loads((out / "summary.json").read_text())["merge"]["material_map"] == {
        "terracotta": "red roof tile"}
    err = _refused([a, other, "--out", tmp_path / "m2", "--material", "slate=red roof tile"],
                   capsys)
    assert err == "spectral-brdf: error: --material: no folder has a material 'slate'"
    err = _refused([a, b, "--out", tmp_path / "m2", "--material", "grass"], capsys)
    assert "'grass' is not OLD=NEW" in err

    # not a results folder, the same folder twice, a copy of the same run, one folder
    err = _refused([a, tmp_path / "grid" / "materials", "--out", tmp_path / "m2"], capsys)
    assert err.endswith("is not a results folder (no summary.json)")
    err = _refused([a, b, a, "--out", tmp_path / "m2"], capsys)
    assert err == f"spectral-brdf: error: {a}: is given twice; each run is merged once"
    shutil.copytree(a, tmp_path / "copy")
    err = _refused([a, tmp_path / "copy", "--out", tmp_path / "m2"], capsys)
    assert err.startswith(f"spectral-brdf: error: {tmp_path / 'copy'}: holds run ")
    assert err.endswith(f"which {a} holds too (a copy of the same results?); each run is "
                        "merged once")
    # a merge holds its runs: merging it with one of them again is refused too
    err = _refused([halves["merged"], b, "--out", tmp_path / "m2"], capsys)
    assert f"{b}: holds run" in err
    err = _refused([a, "--out", tmp_path / "m2"], capsys)
    assert err.endswith("merge needs at least two results folders")
    # an existing folder is not replaced without --overwrite; nothing half-written anywhere
    err = _refused([a, b, "--out", halves["merged"]], capsys)
    assert err.endswith("already exists; pass --overwrite to replace it")
    assert not (tmp_path / "m2").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_merge_into_an_input_adds_a_run(halves, tmp_path):
    """``merge A B --out A --overwrite``: A grows by B (Blender's "Add to results")."""
    a = tmp_path / "a"
    shutil.copytree(halves["a"], a)
    doc = json.loads((a / "state" / "state.json").read_text())
    doc["meta"]["run_id"] = "1" * 32  # a copy is the same run; this one plays a new one
    (a / "state" / "state.json").write_text(json.dumps(doc))
    summary = merge_results([a, halves["b"]], a, overwrite=True)
    want = json.loads((halves["merged"] / "summary.json").read_text())
    assert [m["samples_used"] for m in summary["materials"]] == \
        [m["samples_used"] for m in want["materials"]]
    assert np.array_equal(read_material_brdf(a / "materials" / "grass")["count"],
                          read_material_brdf(halves["merged"] / "materials" / "grass")["count"])
    assert len(partials.load_state(a)[1].material("grass").store) == \
        want["materials"][-1]["samples_used"]


def test_forecast_merge_is_exact_on_split_chunks(halves):
    """ForecastReducer: feeding A then B equals merging the reducers of A and B."""
    from spectral_brdf.core.forecast import ForecastReducer

    state = partials.load_state(halves["merged"])[1].material("grass")
    grid = state.acc.grid
    n, w = state.forecast.samples()
    rng = np.random.default_rng(1)
    n = np.concatenate([n, n + rng.normal(0, 0.05, n.shape).astype(np.float32)])
    w = np.concatenate([w, w])
    whole = ForecastReducer(grid, state.forecast.suns)
    whole.add(n[:300], w[:300])
    whole.add(n[300:], w[300:])
    left = ForecastReducer(grid, state.forecast.suns)
    left.add(n[:300], w[:300])
    right = ForecastReducer(grid, state.forecast.suns)
    right.add(n[300:], w[300:])
    partials.merge_forecast(left, right)
    assert np.array_equal(left.occupied, whole.occupied)
    for x, y in zip(left.samples(), whole.samples()):
        assert np.array_equal(x, y)


def test_load_state_is_one_line_for_a_damaged_state(halves, tmp_path):
    d = tmp_path / "d"
    shutil.copytree(halves["a"], d)
    (d / "state" / "materials" / "grass" / "reductions.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError) as err:
        partials.load_state(d)
    assert str(err.value).startswith(f"{d / 'state'}: is damaged")
    with pytest.raises(InputError):
        merge_results([d, halves["b"]], tmp_path / "m")
    assert not (tmp_path / "m").exists()


def test_different_forecast_plans_leave_table4_undefined(halves, tmp_path):
    """Another survey day plans its forecast from another sun: the deciding samples of one
    plan do not decide the other, so the merge says Table 4 is undefined (null), and merges
    everything else."""
    def plan(doc):
        doc["meta"]["forecast_plan"][1]["azimuth_deg"] += 10.0
    other = _copy_with_meta(halves["b"], tmp_path / "other-day", plan)
    summary = merge_results([halves["a"], other], tmp_path / "m")
    want = json.loads((halves["merged"] / "summary.json").read_text())
    assert summary["merge"]["forecast"].startswith("not merged: the folders' forecast plans")
    for g, w in zip(summary["materials"], want["materials"]):
        assert g["forecast_coverage_pct"] == {"1": None, "2": None, "4": None}
        assert "forecast_flights" not in g
        assert g["samples_used"] == w["samples_used"]
        assert g["coverage_pct"] == w["coverage_pct"]
    _assert_json_close(json.loads(json.dumps(summary["validation"])), want["validation"])


def test_materials_in_another_order_merge_by_name(halves, tmp_path):
    """A survey listing the materials in another order: merged by name, its confusion matrix
    permuted to the first survey's labels (RunPartial.merge; stores left empty here)."""
    def load(folder, key):
        part = partials.load_state(folder)[1]
        for m in part.materials:
            m.store = binning.SampleStore(tmp_path / key / m.slug, m.acc.n_bands)
        return part

    a, b = load(halves["a"], "a"), load(halves["b"], "b")
    want = load(halves["a"], "w").merge(load(halves["b"], "v"))
    # B as if its survey listed the materials reversed: label k -> K + 1 - k
    k = len(b.materials)
    perm = np.array([0] + [k + 1 - lab for lab in range(1, k + 1)])
    conf = np.zeros_like(b.confusion)
    conf[np.ix_(perm, perm)] = b.confusion
    for m in b.materials:
        m.label = int(perm[m.label])
    b.materials.reverse()
    b.confusion = conf
    a.merge(b)
    assert np.array_equal(a.confusion, want.confusion)
    for x, y in zip(a.materials, want.materials):
        assert x.name == y.name and x.label == y.label
        assert np.array_equal(x.acc.count, y.acc.count)
        assert np.array_equal(x.acc.mean_, y.acc.mean_)
    with pytest.raises(ValueError, match="materials differ"):
        b.materials[0].name = "slate"
        a.merge(b)
