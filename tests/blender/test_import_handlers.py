# SPDX-License-Identifier: GPL-3.0-or-later
"""Drag and drop (FileHandlers), File > Import entries, and files of the wrong type."""

from __future__ import annotations

from types import SimpleNamespace

import bpy
import pytest

HANDLERS = {
    "SPECTRAL_BRDF_FH_point_cloud": "spectral_brdf.import_point_cloud",
    "SPECTRAL_BRDF_FH_swath": "spectral_brdf.import_swath",
    "SPECTRAL_BRDF_FH_survey": "spectral_brdf.import_survey",
}


def _handler_for(suffix: str) -> list[str]:
    return [name for name in HANDLERS
            if suffix in getattr(bpy.types, name).bl_file_extensions.split(";")]


def test_file_handlers_route_each_suffix_to_its_importer(registration):
    for name, op in HANDLERS.items():
        cls = getattr(bpy.types, name)
        assert issubclass(cls, bpy.types.FileHandler) and cls.is_registered
        assert cls.bl_import_operator == op
        group, _, fn = op.partition(".")
        assert getattr(getattr(bpy.ops, group), fn).idname()  # the operator exists
    for suffix in (".las", ".laz", ".ply", ".xyz", ".csv"):
        assert _handler_for(suffix) == ["SPECTRAL_BRDF_FH_point_cloud"]
    for suffix in (".hdr", ".tif", ".tiff"):
        assert _handler_for(suffix) == ["SPECTRAL_BRDF_FH_swath"]
    assert _handler_for(".toml") == ["SPECTRAL_BRDF_FH_survey"]
    assert _handler_for(".blend") == [] and _handler_for(".png") == []


def test_drops_are_accepted_on_the_3d_viewport_only(registration):
    for name in HANDLERS:
        cls = getattr(bpy.types, name)
        assert cls.poll_drop(SimpleNamespace(area=SimpleNamespace(type="VIEW_3D")))
        assert not cls.poll_drop(SimpleNamespace(area=SimpleNamespace(type="IMAGE_EDITOR")))
        assert not cls.poll_drop(SimpleNamespace(area=None))


def test_dropping_each_type_imports_it(registration, shared_data):
    # What a drop does: invoke the handler's operator with the dropped path.
    drops = [("spectral_brdf.import_point_cloud", shared_data / "autzen-lidar-rgb/simple.las", "POINT_CLOUD"),
             ("spectral_brdf.import_swath",
              shared_data / "enmap-potsdam-geotiff/images/enmap_potsdam_tile_96_32.tif", "SWATH")]
    for op, path, kind in drops:
        group, _, fn = op.partition(".")
        assert getattr(getattr(bpy.ops, group), fn)("INVOKE_DEFAULT", filepath=str(path)) == {"FINISHED"}
        made = [ob for ob in bpy.data.objects if ob.spectral_brdf.source_path == str(path)]
        assert [ob.spectral_brdf.kind for ob in made] == [kind]


def test_file_import_menu_lists_the_three_importers(registration):
    from spectral_brdf.operators import importers

    funcs = bpy.types.TOPBAR_MT_file_import.draw._draw_funcs
    assert funcs.count(importers.draw_import_menu) == 1
    assert [op for op, _ in importers.IMPORT_MENU_ENTRIES] == [
        "spectral_brdf.import_survey", "spectral_brdf.import_point_cloud", "spectral_brdf.import_swath"]
    assert hasattr(bpy.types, "SPECTRAL_BRDF_MT_import")


def test_menu_entries_leave_with_the_add_on(addon):
    from spectral_brdf.operators import importers

    addon.unregister()
    try:
        assert importers.draw_import_menu not in bpy.types.TOPBAR_MT_file_import.draw._draw_funcs
        assert not hasattr(bpy.types, "SPECTRAL_BRDF_FH_swath")
    finally:
        addon.register()
    assert bpy.types.TOPBAR_MT_file_import.draw._draw_funcs.count(importers.draw_import_menu) == 1


def test_wrong_types_are_reported_with_the_file(registration, shared_data, tmp_path):
    laz = shared_data / "autzen-lidar-rgb/autzen_trim.laz"
    tif = shared_data / "enmap-potsdam-geotiff/images/enmap_potsdam_tile_96_0.tif"
    manifest = registration.__file__.replace("blender_registration.py", "blender_manifest.toml")
    cases = [
        (bpy.ops.spectral_brdf.import_survey, laz, r"autzen_trim\.laz: not a survey file"),
        (bpy.ops.spectral_brdf.import_survey, manifest, r"blender_manifest\.toml: unknown section"),
        (bpy.ops.spectral_brdf.import_point_cloud, tif,
         r"enmap_potsdam_tile_96_0\.tif: not a point cloud file"),
        (bpy.ops.spectral_brdf.import_swath, shared_data / "berlin-urban-speclib/library_berlin.hdr",
         r"library_berlin\.hdr: is an ENVI spectral library, not an image cube"),
    ]
    for op, path, message in cases:
        with pytest.raises(RuntimeError, match=message):
            op(filepath=str(path))
    bad = tmp_path / "survey.toml"
    bad.write_text("[point_cloud\n")
    with pytest.raises(RuntimeError, match=r"survey\.toml: "):
        bpy.ops.spectral_brdf.import_survey(filepath=str(bad))
    assert len(bpy.data.objects) == 0
