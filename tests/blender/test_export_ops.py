# SPDX-License-Identifier: GPL-3.0-or-later
"""spectral_brdf.export_results: the Export panel's buttons and File > Export entries, the
operator's reports, and a Tekari export of the tiny demo's results through core.export.

``test_export_tekari_writes_the_core_files`` and ``test_export_refusals_are_one_line`` need
core/export (issue 9's exporters); the others only the operator.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import bpy
import pytest
from test_panels import RecordingLayout, draw
from test_shading import results, run  # noqa: F401  (the session fixture)


def test_formats_are_in_the_panel_and_in_file_export(addon, results):  # noqa: F811
    from spectral_brdf.operators import export

    names = [item[0] for item in export.FORMAT_ITEMS]
    assert names == ["TEKARI", "MERL", "MITSUBA", "MATERIALX", "USD"]
    bpy.context.scene.spectral_brdf.results_dir = str(results)
    log = draw("SPECTRAL_BRDF_PT_export", bpy.context)
    buttons = [e[1] for e in log if e[0] == "button"]
    assert [b for b in buttons if b.startswith("Export ")] == [
        "Export Tekari", "Export MERL", "Export Mitsuba", "Export MaterialX", "Export USD"]
    assert [e[2] for e in log if e[0] == "set" and e[1] == "format"] == names
    # File > Export: the draw function is appended while the add-on is registered
    assert export.draw_export_menu in bpy.types.TOPBAR_MT_file_export._dyn_ui_initialize()
    layout = RecordingLayout()
    export.draw_export_menu(SimpleNamespace(layout=layout), bpy.context)
    assert [e[1] for e in layout.log if e[0] == "button"] == [
        "Spectral BRDF (Tekari)", "Spectral BRDF (MERL)", "Spectral BRDF (Mitsuba)",
        "Spectral BRDF (MaterialX)", "Spectral BRDF (USD)"]


def test_file_export_entries_leave_with_the_add_on(addon):
    import spectral_brdf
    from spectral_brdf.operators import export

    spectral_brdf.unregister()
    try:
        assert export.draw_export_menu not in bpy.types.TOPBAR_MT_file_export._dyn_ui_initialize()
    finally:
        spectral_brdf.register()


def test_export_before_any_brdf_is_greyed_and_reported(addon, tmp_path):
    from spectral_brdf.operators.export import SPECTRAL_BRDF_OT_export_results

    assert not bpy.ops.spectral_brdf.export_results.poll()
    status, reports = run(SPECTRAL_BRDF_OT_export_results, directory=str(tmp_path))
    assert status == {"CANCELLED"}
    assert reports.of("ERROR") == ["No BRDF results yet: run Measure BRDFs first"]


def test_export_needs_a_folder(addon, results):  # noqa: F811
    from spectral_brdf.operators.export import SPECTRAL_BRDF_OT_export_results

    bpy.context.scene.spectral_brdf.results_dir = str(results)
    status, reports = run(SPECTRAL_BRDF_OT_export_results, directory="")
    assert status == {"CANCELLED"}
    assert reports.of("ERROR") == ["choose an output folder for the export"]


def test_export_tekari_writes_the_core_files(addon, results, tmp_path):  # noqa: F811
    """Needs core/export: the operator writes exactly what core.export.export_results writes."""
    from spectral_brdf.core.export import export_results

    bpy.context.scene.spectral_brdf.results_dir = str(results)
    out = tmp_path / "tekari"
    assert bpy.ops.spectral_brdf.export_results(format="TEKARI", directory=str(out)) == {"FINISHED"}
    written = sorted(p for p in out.rglob("*") if p.is_file())
    assert written and all(p.stat().st_size > 0 for p in written)
    assert all(p.read_text(encoding="utf-8").startswith("#") for p in written)  # Tekari headers
    expected = sorted(Path(p) for p in export_results(results, "tekari", tmp_path / "core"))
    assert [p.relative_to(out) for p in written] == [p.relative_to(tmp_path / "core") for p in expected]
    for a, b in zip(written, expected):
        assert a.read_bytes().splitlines()[1:] == b.read_bytes().splitlines()[1:]
    # one material only: a subset
    one = tmp_path / "one"
    status, reports = run(bpy.types.SPECTRAL_BRDF_OT_export_results, format="TEKARI",
                          directory=str(one), material="red roof tile")
    assert status == {"FINISHED"}
    some = sorted(p for p in one.rglob("*") if p.is_file())
    assert 0 < len(some) < len(written)
    assert reports.of("INFO")[0].startswith(f"Exported {len(some)} file(s) to {one}")


def test_export_refusals_are_one_line(addon, results, tmp_path):  # noqa: F811
    """Needs core/export: an unknown material and a band outside the table are one-line errors,
    and nothing is written."""
    from spectral_brdf.operators.export import SPECTRAL_BRDF_OT_export_results

    bpy.context.scene.spectral_brdf.results_dir = str(results)
    for props in ({"material": "marble"}, {"band_nm": 5000.0}):
        out = tmp_path / "bad"
        status, reports = run(SPECTRAL_BRDF_OT_export_results, format="TEKARI",
                              directory=str(out), **props)
        assert status == {"CANCELLED"}, props
        errors = reports.of("ERROR")
        assert len(errors) == 1 and "\n" not in errors[0], errors
        assert not out.exists() or not any(out.rglob("*"))
    with pytest.raises(RuntimeError, match="marble"):
        bpy.ops.spectral_brdf.export_results(format="TEKARI", directory=str(tmp_path / "x"),
                                             material="marble")
