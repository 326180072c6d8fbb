# SPDX-License-Identifier: GPL-3.0-or-later
"""The Shading sub-panel of the "Spectral BRDF" sidebar tab: materials from the measured BRDFs.

Buttons for ``spectral_brdf.build_materials`` and ``spectral_brdf.preview_material``, and the
Mode / Band / Exposure inputs of the active object's Spectral BRDF material (docs/SHADING.md).
"""

from __future__ import annotations

import bpy

from ..operators import shader_nodes


def active_group_node(context):
    """The Spectral BRDF group node of the active object's active material (or None)."""
    ob = getattr(context, "active_object", None)
    mat = getattr(ob, "active_material", None) if ob is not None else None
    return shader_nodes.group_node(mat)


class SPECTRAL_BRDF_PT_shading(bpy.types.Panel):
    """Materials from the measured BRDFs: build, preview, and the active material's mode"""

    bl_idname = "SPECTRAL_BRDF_PT_shading"
    bl_label = "Shading"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Spectral BRDF"
    bl_parent_id = "SPECTRAL_BRDF_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        props = getattr(context.scene, "spectral_brdf", None)
        if props is None:
            return
        col = layout.column(align=True)
        if not props.results_dir:
            col.label(text="Measure the BRDFs first", icon="INFO")
        col.operator("spectral_brdf.build_materials", icon="MATERIAL")
        row = col.row(align=True)
        op = row.operator("spectral_brdf.preview_material", text="Preview Sphere",
                          icon="MESH_UVSPHERE")
        op.shape = "SPHERE"
        op = row.operator("spectral_brdf.preview_material", text="Preview Plane", icon="MESH_PLANE")
        op.shape = "PLANE"
        node = active_group_node(context)
        if node is None:
            layout.label(text="Active object: no Spectral BRDF material")
            return
        box = layout.box()
        box.label(text=context.active_object.active_material.name, icon="MATERIAL")
        box.label(text="  ".join(f"{k} {m}" for k, m in enumerate(shader_nodes.MODES)))
        for name in (shader_nodes.MODE_INPUT, shader_nodes.BAND_INPUT,
                     shader_nodes.EXPOSURE_INPUT, shader_nodes.FILL_TINT_INPUT):
            box.prop(node.inputs[name], "default_value", text=name)
