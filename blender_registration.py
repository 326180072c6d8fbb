# SPDX-License-Identifier: GPL-3.0-or-later
"""Everything the extension registers with Blender: its classes and its command-line command.

Adding a class is one line in ``CLASSES`` (order matters: property groups before the classes that
point to them, operators before the panels that draw their buttons). Imported lazily by the
package's ``register()``, so importing the package itself never needs bpy.
"""

from __future__ import annotations

import bpy

from . import blender_properties
from .operators import demo
from .operators import jobs, pick, pipeline_ops
from .operators import importers
from .panels import main as main_panel
from .operators import export, lobes, shading
from .panels import shading as shading_panel

CLASSES: tuple[type, ...] = (
    # property groups (blender_properties.py)
    *blender_properties.CLASSES,
    # operators
    demo.SPECTRAL_BRDF_OT_generate_demo,
    demo.SPECTRAL_BRDF_OT_load_demo,
    pipeline_ops.SPECTRAL_BRDF_OT_material_add,
    pipeline_ops.SPECTRAL_BRDF_OT_material_remove,
    pipeline_ops.SPECTRAL_BRDF_OT_segment,
    pipeline_ops.SPECTRAL_BRDF_OT_compute_normals,
    pipeline_ops.SPECTRAL_BRDF_OT_show_normal_colours,
    pipeline_ops.SPECTRAL_BRDF_OT_compute_brdf,
    pipeline_ops.SPECTRAL_BRDF_OT_propose_materials,
    pipeline_ops.SPECTRAL_BRDF_OT_open_report,
    pick.SPECTRAL_BRDF_OT_pick_reference,
    importers.SPECTRAL_BRDF_OT_import_point_cloud,
    importers.SPECTRAL_BRDF_OT_import_swath,
    importers.SPECTRAL_BRDF_OT_import_survey,
    importers.SPECTRAL_BRDF_FH_point_cloud,
    importers.SPECTRAL_BRDF_FH_swath,
    importers.SPECTRAL_BRDF_FH_survey,
    importers.SPECTRAL_BRDF_MT_import,
    shading.SPECTRAL_BRDF_OT_build_materials,
    shading.SPECTRAL_BRDF_OT_preview_material,
    lobes.SPECTRAL_BRDF_OT_show_lobes,
    export.SPECTRAL_BRDF_OT_export_results,
    export.SPECTRAL_BRDF_MT_export,
    # panels
    main_panel.SPECTRAL_BRDF_UL_materials,
    main_panel.SPECTRAL_BRDF_PT_main,
    main_panel.SPECTRAL_BRDF_PT_survey,
    main_panel.SPECTRAL_BRDF_PT_materials,
    main_panel.SPECTRAL_BRDF_PT_segmentation,
    main_panel.SPECTRAL_BRDF_PT_geometry,
    main_panel.SPECTRAL_BRDF_PT_brdf,
    shading_panel.SPECTRAL_BRDF_PT_shading,
    main_panel.SPECTRAL_BRDF_PT_export,
)

CLI_COMMAND = "spectral_brdf"
CLI_PROG = "blender --command " + CLI_COMMAND

_register_classes, _unregister_classes = bpy.utils.register_classes_factory(CLASSES)

# The handle of the registered command line command (None while unregistered).
_cli_handle = None


def cli_command(argv: list[str]) -> int:
    """``blender --background --command spectral_brdf ARGS``: the console script's handler.

    Parameters
    ----------
    argv : list of str
        The arguments after the command id.

    Returns
    -------
    int
        The exit status: 0 on success, 2 for a user's mistake (one line on stderr).
    """
    from .core.cli import main
    from .operators.batch import save_blend

    return main(list(argv), prog=CLI_PROG, hooks={"save_blend": save_blend})


def register() -> None:
    """Register the classes, the scene/object properties and the CLI command.

    All or nothing: if a step fails, the steps already done are undone before the error
    propagates, so enabling the add-on again is not refused with "already registered".
    """
    global _cli_handle
    _register_classes()
    try:
        blender_properties.register_pointers()
        try:
            # bpy.utils.register_cli_command exists since Blender 4.2, the oldest the manifest
            # allows.
            _cli_handle = bpy.utils.register_cli_command(CLI_COMMAND, cli_command)
        except BaseException:
            blender_properties.unregister_pointers()
            raise
    except BaseException:
        _unregister_classes()
        raise


def unregister() -> None:
    global _cli_handle
    # Blender frees running modal operators of unregistered classes without their cancel():
    # stop the jobs (worker, timer, progress) and the picker first.
    jobs.stop_all_modal(bpy.context)
    if _cli_handle is not None:
        bpy.utils.unregister_cli_command(_cli_handle)
        _cli_handle = None
    blender_properties.unregister_pointers()
    _unregister_classes()
