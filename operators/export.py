# SPDX-License-Identifier: GPL-3.0-or-later
"""``spectral_brdf.export_results``: the scene's results folder in the formats other tools read.

Thin: the settings go to :func:`core.export.export_results` (one exporter module per format under
``core/export/``, docs/EXPORT.md), which writes atomically and raises
:class:`core.errors.InputError` for a bad input (no results folder, unknown material, band
outside the table); the operator reports the files written, or that one line.

It is in the Export sub-panel (a button per format) and in File > Export ("Spectral BRDF
(<format>)"); both open a folder browser for the output folder.
"""

from __future__ import annotations

from pathlib import Path

import bpy

from ..core.errors import InputError
from .pipeline_ops import poll_results

#: The formats, when core.export cannot be imported (the descriptions are core's otherwise).
_KNOWN_FORMATS = (
    ("tekari", "Tekari text: one file per material and incident range (spectral and luminance)"),
    ("merl", "MERL binary: the 90 x 90 x 180 RGB table, unmeasured directions from the fit"),
    ("mitsuba", "Mitsuba 3 scene: the fits as spectral BSDFs, the measured-table plugin"),
    ("materialx", "MaterialX document: one surface shader per material from its fit"),
    ("usd", "USD stage: a UsdShade material per material"),
)
FORMAT_LABELS = {"tekari": "Tekari", "merl": "MERL", "mitsuba": "Mitsuba", "materialx": "MaterialX",
                 "usd": "USD"}


def core_formats() -> dict:
    """``core.export.FORMATS`` (name -> description), or the known names if it is missing."""
    try:
        from ..core.export import FORMATS
    except ImportError:
        return dict(_KNOWN_FORMATS)
    return dict(FORMATS)


# Kept at module level: Blender needs the enum's strings to stay alive.
FORMAT_ITEMS = [(name.upper(), FORMAT_LABELS.get(name, name), description)
                for name, description in core_formats().items()]


def export_results(context, fmt: str, directory: str, material: str = "",
                   band_nm: float = 0.0) -> list:
    """Export the scene's results folder; the written paths.

    Parameters
    ----------
    fmt : str
        A name of ``core.export.FORMATS`` (any case).
    directory : str
        The output folder (absolute or ``//`` relative to the .blend).
    material : str
        A material's survey name or slug; empty: every material.
    band_nm : float
        The band of the formats that take one (Tekari's luminance, ...); 0: the format's
        default.

    Raises
    ------
    InputError
        No results folder, no output folder, or any bad input core refuses.
    """
    from .shading import results_folder

    folder = results_folder(context)
    if not directory:
        raise InputError(None, "choose an output folder for the export")
    from ..core.export import export_results as core_export

    out_dir = Path(bpy.path.abspath(directory))
    return list(core_export(folder, fmt.lower(), out_dir, material=material or None,
                            band_nm=band_nm if band_nm > 0 else None))


class SPECTRAL_BRDF_OT_export_results(bpy.types.Operator):
    """Export the measured BRDFs of the scene's results folder (Tekari, MERL, Mitsuba 3, MaterialX, USD)"""

    bl_idname = "spectral_brdf.export_results"
    bl_label = "Export Results"
    bl_options = {"REGISTER"}  # writes files only: nothing to undo

    format: bpy.props.EnumProperty(name="Format", items=FORMAT_ITEMS,
                                   default=FORMAT_ITEMS[0][0])
    material: bpy.props.StringProperty(
        name="Material", default="",
        description="Acquired material to export (survey name); empty: every material")
    band_nm: bpy.props.FloatProperty(
        name="Band", default=0.0, min=0.0,
        description="Band of the formats that take one, nm; 0: the format's default")
    directory: bpy.props.StringProperty(
        name="Folder", subtype="DIR_PATH", default="",
        description="Output folder (created if needed)")
    filter_folder: bpy.props.BoolProperty(default=True, options={"HIDDEN", "SKIP_SAVE"})

    @classmethod
    def poll(cls, context):
        return poll_results(cls, context)

    def invoke(self, context, event):
        if not self.directory:
            results = bpy.path.abspath(context.scene.spectral_brdf.results_dir).rstrip("/\\")
            self.directory = results + "-" + self.format.lower() + "/"
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        try:
            written = export_results(context, self.format, self.directory, self.material,
                                     self.band_nm)
        except InputError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        if not written:
            self.report({"WARNING"}, "Nothing exported")
            return {"FINISHED"}
        folder = Path(bpy.path.abspath(self.directory))
        names = ", ".join(str(Path(p).relative_to(folder)) if Path(p).is_relative_to(folder)
                          else str(p) for p in written[:6])
        more = f" and {len(written) - 6} more" if len(written) > 6 else ""
        self.report({"INFO"}, f"Exported {len(written)} file(s) to {folder}: {names}{more}")
        return {"FINISHED"}


def draw_export_menu(self, context):
    """File > Export entries (appended to TOPBAR_MT_file_export)."""
    for identifier, label, _description in FORMAT_ITEMS:
        op = self.layout.operator(SPECTRAL_BRDF_OT_export_results.bl_idname,
                                  text=f"Spectral BRDF ({label})")
        op.format = identifier


class SPECTRAL_BRDF_MT_export(bpy.types.Menu):
    """The exports; registering this class also adds them to File > Export."""

    bl_idname = "SPECTRAL_BRDF_MT_export"
    bl_label = "Spectral BRDF"

    def draw(self, context):
        draw_export_menu(self, context)

    @classmethod
    def register(cls):
        bpy.types.TOPBAR_MT_file_export.remove(draw_export_menu)
        bpy.types.TOPBAR_MT_file_export.append(draw_export_menu)

    @classmethod
    def unregister(cls):
        bpy.types.TOPBAR_MT_file_export.remove(draw_export_menu)
