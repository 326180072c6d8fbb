# SPDX-License-Identifier: GPL-3.0-or-later
"""`spectral-brdf export`: the command line and the user's mistakes (one line, exit 2)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from export_demo import demo_results
from spectral_brdf.core import cli
from spectral_brdf.core.export import FORMATS, export_results
from spectral_brdf.core.export.common import ExportMaterial, select_materials
from spectral_brdf.core.fitting import fit_material


@pytest.fixture(scope="session")
def results(tmp_path_factory):
    return demo_results(tmp_path_factory)


def _fails(capsys, argv, *needles):
    assert cli.main(argv) == cli.EXIT_INPUT_ERROR
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("spectral-brdf: error: "), err
    for n in needles:
        assert n in err, err
    return err


def test_export_prints_the_files_written(results, tmp_path, capsys):
    assert cli.main(["export", str(results), "--format", "tekari", "--material", "granite",
                     "--out", str(tmp_path / "new" / "dir")]) == 0
    printed = capsys.readouterr().out.split()
    assert printed and all((tmp_path / "new" / "dir").joinpath(p).is_file() for p in printed)
    assert sorted(p.name for p in (tmp_path / "new" / "dir").iterdir()) == sorted(
        p.split("/")[-1] for p in printed)  # nothing else, no temporary files left


def test_formats_are_the_documented_five():
    assert list(FORMATS) == ["tekari", "merl", "mitsuba", "materialx", "usd"]
    assert all(isinstance(v, str) and "\n" not in v for v in FORMATS.values())


def test_bad_inputs_are_one_line_and_exit_2(results, tmp_path, capsys):
    out = str(tmp_path / "out")
    _fails(capsys, ["export", str(tmp_path / "missing"), "--format", "tekari", "--out", out],
           "missing", "does not exist")
    (tmp_path / "empty").mkdir()
    _fails(capsys, ["export", str(tmp_path / "empty"), "--format", "tekari", "--out", out],
           "not a results folder")
    _fails(capsys, ["export", str(results), "--format", "obj", "--out", out], "unknown export format 'obj'")
    _fails(capsys, ["export", str(results), "--format", "merl", "--material", "marble", "--out", out],
           "no material 'marble'", "granite")
    _fails(capsys, ["export", str(results), "--format", "merl", "--band", "300", "--out", out],
           "band 300 nm is outside the table's bands (440-900 nm)")
    _fails(capsys, ["export", str(results), "--format", "tekari", "--band", "nan", "--out", out],
           "outside")
    _fails(capsys, ["export", str(results), "--format", "usd", "--band", "661", "--out", out],
           "--band applies to the tekari and merl formats")
    (tmp_path / "file").write_text("x")
    _fails(capsys, ["export", str(results), "--format", "tekari", "--out", str(tmp_path / "file")],
           "is not a folder")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("fmt,module,package", [("mitsuba", "mitsuba", "mitsuba"),
                                                ("materialx", "MaterialX", "materialx"),
                                                ("usd", "pxr", "usd-core")])
def test_a_missing_optional_dependency_is_an_input_error(results, tmp_path, capsys, monkeypatch,
                                                         fmt, module, package):
    monkeypatch.setitem(sys.modules, module, None)  # "import <module>" raises ImportError
    _fails(capsys, ["export", str(results), "--format", fmt, "--material", "granite",
                    "--out", str(tmp_path)], f"needs the optional dependency '{package}'")
    assert not list(tmp_path.iterdir())


def test_materials_by_slug_and_progress(results, tmp_path):
    calls = []
    written = export_results(results, "tekari", tmp_path, material="grey-pavement",
                             progress=lambda f, msg: calls.append((f, msg)))
    assert written and all(p.name.startswith("grey-pavement_") for p in written)
    assert calls[0] == (0.0, "grey pavement") and calls[-1][0] == 1.0


def test_without_fit_json_the_material_is_fitted_as_blender_does(results, tmp_path):
    m = select_materials(results, "granite")[0]
    fresh = ExportMaterial(m.name, m.slug, tmp_path, m.table)  # a folder without fit.json
    want = fit_material(m.table, "diffuse_ggx")
    assert fresh.fit.model == want.model
    np.testing.assert_array_equal(fresh.fit.model.albedo, want.model.albedo)
