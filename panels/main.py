# SPDX-License-Identifier: GPL-3.0-or-later
"""The "Spectral BRDF" tab of the 3D Viewport sidebar (N panel)."""

from __future__ import annotations

import bpy

from ..operators.demo import SPECTRAL_BRDF_OT_generate_demo


class SPECTRAL_BRDF_PT_main(bpy.types.Panel):
    """Spectral BRDF Capture: survey, pipeline and results."""

    bl_idname = "SPECTRAL_BRDF_PT_main"
    bl_label = "Spectral BRDF Capture"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Spectral BRDF"

    def draw(self, context):
        layout = self.layout
        col = layout.column(align=True)
        col.label(text="Synthetic ground-truth survey")
        col.operator(SPECTRAL_BRDF_OT_generate_demo.bl_idname, icon="FILE_NEW")
