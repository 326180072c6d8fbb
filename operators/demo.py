# SPDX-License-Identifier: GPL-3.0-or-later
"""Operator: write the synthetic ground-truth demo survey into a folder."""

from __future__ import annotations

import os

import bpy


class SPECTRAL_BRDF_OT_generate_demo(bpy.types.Operator):
    """Write the synthetic ground-truth survey (point cloud, hyperspectral swaths, survey.toml)"""

    bl_idname = "spectral_brdf.generate_demo"
    bl_label = "Generate Demo Survey"
    bl_options = {"REGISTER"}

    directory: bpy.props.StringProperty(
        name="Folder", subtype="DIR_PATH",
        description="Folder to write the demo survey into (created if missing)")
    size: bpy.props.EnumProperty(
        name="Size",
        items=(("tiny", "Tiny", "A few seconds; the size the tests use"),
               ("demo", "Demo", "The default demo survey"),
               ("paper", "Paper", "Table 1 scale of Jurado et al. 2021 (slow, gigabytes)")),
        default="demo")
    seed: bpy.props.IntProperty(name="Seed", default=0, min=0, description="Random seed")
    noise: bpy.props.BoolProperty(name="Noise", default=True,
                                  description="Simulate sensor and point-cloud noise")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        if not self.directory:
            self.report({"ERROR"}, "Choose a folder for the demo survey")
            return {"CANCELLED"}
        outdir = bpy.path.abspath(self.directory)
        if os.path.exists(outdir) and not os.path.isdir(outdir):
            self.report({"ERROR"}, f"{outdir}: is a file, not a folder")
            return {"CANCELLED"}
        # Heavy (numpy, scipy) and only needed now.
        from ..core.errors import InputError
        from ..core.synthetic.config import SurveyConfig
        from ..core.synthetic.generate import generate_survey

        config = SurveyConfig.preset(self.size, seed=self.seed, noise=self.noise)
        try:
            generate_survey(outdir, config)
        except InputError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Demo survey ({self.size}) written to {outdir}")
        return {"FINISHED"}
