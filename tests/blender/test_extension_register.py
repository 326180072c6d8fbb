# SPDX-License-Identifier: GPL-3.0-or-later
"""Registering the add-on from the source tree: classes, sidebar panel, CLI command."""

from __future__ import annotations

import bpy
import pytest


def _operator_registered() -> bool:
    return hasattr(bpy.types, "SPECTRAL_BRDF_OT_generate_demo")


def test_register_unregister_twice_leaves_nothing_behind():
    import spectral_brdf
    from spectral_brdf import blender_registration as reg

    assert not _operator_registered()
    for _ in range(2):
        spectral_brdf.register()
        assert _operator_registered()
        assert bpy.ops.spectral_brdf.generate_demo.idname() == "SPECTRAL_BRDF_OT_generate_demo"
        assert hasattr(bpy.types, "SPECTRAL_BRDF_PT_main")
        assert type(reg._cli_handle).__name__ == "PyCapsule"
        spectral_brdf.unregister()
        assert not _operator_registered()
        assert not hasattr(bpy.types, "SPECTRAL_BRDF_PT_main")
        assert reg._cli_handle is None


def test_every_listed_class_is_registered(registration):
    assert len(registration.CLASSES) >= 2
    for cls in registration.CLASSES:
        assert cls.is_registered, cls.__name__


def test_sidebar_tab_shows_the_demo_button(registration):
    panel = bpy.types.SPECTRAL_BRDF_PT_main
    assert (panel.bl_space_type, panel.bl_region_type, panel.bl_category) == (
        "VIEW_3D", "UI", "Spectral BRDF")


def test_demo_operator_without_a_folder_reports_an_error(registration):
    with pytest.raises(RuntimeError, match="Choose a folder"):
        bpy.ops.spectral_brdf.generate_demo(directory="")


def test_demo_operator_refuses_a_file_as_folder(registration, tmp_path):
    not_a_folder = tmp_path / "file.txt"
    not_a_folder.write_text("x")
    with pytest.raises(RuntimeError, match="is a file, not a folder"):
        bpy.ops.spectral_brdf.generate_demo(directory=str(not_a_folder))


def test_demo_operator_writes_a_loadable_survey(registration, tmp_path):
    from spectral_brdf.core.io.survey import load_survey

    outdir = tmp_path / "demo"
    assert bpy.ops.spectral_brdf.generate_demo(directory=str(outdir), size="tiny") == {"FINISHED"}
    survey = load_survey(outdir / "survey.toml")  # validates every path and value it names
    assert survey is not None
