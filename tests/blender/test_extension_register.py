# SPDX-License-Identifier: GPL-3.0-or-later
"""Registering the add-on from the source tree: classes, sidebar panel, CLI command."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import bpy
import pytest

# What the core needs at work, none of which registering may import (Blender's start-up time).
HEAVY = ("scipy", "colour", "laspy", "lazrs", "spectral", "tifffile", "PIL", "OpenEXR",
         "plyfile", "imageio")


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
    for _ in range(2):  # the second run replaces its own earlier survey
        assert bpy.ops.spectral_brdf.generate_demo(directory=str(outdir), size="tiny") == \
            {"FINISHED"}
    survey = load_survey(outdir / "survey.toml")  # validates every path and value it names
    assert [s.name for s in survey.swaths] == ["swath-1", "swath-2"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo"]  # written atomically


def test_registering_imports_no_heavy_library():
    # A fresh interpreter: this test session has long imported them.
    script = textwrap.dedent(f"""
        import sys
        import bpy
        import spectral_brdf
        spectral_brdf.register()
        print(sorted({{m.split(".")[0] for m in sys.modules}} & set({HEAVY!r})))
        spectral_brdf.unregister()
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().splitlines()[-1] == "[]"


def test_a_failed_register_leaves_nothing_registered(monkeypatch):
    import spectral_brdf
    from spectral_brdf import blender_properties
    from spectral_brdf import blender_registration as reg

    def broken():
        raise RuntimeError("pointer registration failed")

    with monkeypatch.context() as m:
        m.setattr(blender_properties, "register_pointers", broken)
        with pytest.raises(RuntimeError, match="pointer registration failed"):
            spectral_brdf.register()
        assert not any(cls.is_registered for cls in reg.CLASSES)
        assert reg._cli_handle is None
    spectral_brdf.register()  # not refused as "already registered"
    try:
        assert all(cls.is_registered for cls in reg.CLASSES)
    finally:
        spectral_brdf.unregister()


def test_demo_operator_never_replaces_a_folder_of_other_files(registration, tmp_path):
    folder = tmp_path / "my-survey"
    folder.mkdir()
    (folder / "survey.toml").write_text("# the user's own survey\n")
    (folder / "cloud.laz").write_bytes(b"LASF")
    with pytest.raises(RuntimeError, match=r"my-survey: holds other files \(not a demo survey\)"):
        bpy.ops.spectral_brdf.generate_demo(directory=str(folder), size="tiny")
    assert sorted(p.name for p in folder.iterdir()) == ["cloud.laz", "survey.toml"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["my-survey"]  # no partial folder
