# SPDX-License-Identifier: GPL-3.0-or-later
"""Operator: write the synthetic ground-truth demo survey into a folder."""

from __future__ import annotations

import bpy


class SPECTRAL_BRDF_OT_generate_demo(bpy.types.Operator):
    """Write the synthetic ground-truth survey (point cloud, hyperspectral swaths, survey.toml)"""

    bl_idname = "spectral_brdf.generate_demo"
    bl_label = "Generate Demo Survey"
    bl_options = {"REGISTER"}

    directory: bpy.props.StringProperty(
        name="Folder", subtype="DIR_PATH",
        description="Folder to write the demo survey into (created if missing)")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        if not self.directory:
            self.report({"ERROR"}, "Choose a folder for the demo survey")
            return {"CANCELLED"}
        # Heavy (numpy, scipy) and only needed now.
        from ..core.errors import InputError
        from ..core.synthetic.generate import generate_survey

        outdir = bpy.path.abspath(self.directory)
        try:
            paths = generate_survey(outdir, None)
        except InputError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Demo survey written to {outdir} ({len(paths)} files)")
        return {"FINISHED"}
