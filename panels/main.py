# SPDX-License-Identifier: GPL-3.0-or-later
"""The "Spectral BRDF" tab of the 3D Viewport sidebar (N panel).

One parent panel and one sub-panel per step, top to bottom in the order of the work: Survey,
Materials, Segmentation, Geometry, BRDF, Shading (:mod:`.shading`), Export. Panels only draw;
every button is an operator of ``bpy.ops.spectral_brdf`` usable from scripts too, and a button
whose inputs are missing is greyed out by its operator's poll(), with the reason as its tooltip.
"""

from __future__ import annotations

import bpy

from ..blender_properties import scene_summary
from ..operators.demo import SPECTRAL_BRDF_OT_generate_demo
from ..operators.pipeline_ops import NORMAL_COLOUR_ATTRIBUTE, point_cloud_object

_SPACE, _REGION, _CATEGORY = "VIEW_3D", "UI", "Spectral BRDF"


def _props(context):
    return getattr(context.scene, "spectral_brdf", None)


def coverage_rows(summary: dict) -> tuple[list[str], list[tuple[str, list[str]]]]:
    """Table 2 from a summary: the column titles and, per material, the cells as text.

    Columns: one per theta_i range ("0-20°") and "All"; cells are percentages with one decimal
    ("n/a" when undefined), as in report.md.
    """
    edges = summary.get("grid", {}).get("theta_i_edges_deg", [])
    titles = [f"{lo:g}-{hi:g}°" for lo, hi in zip(edges, edges[1:])] + ["All"]
    rows = []
    for entry in summary.get("materials", []):
        cov = entry.get("coverage_pct") or {}
        values = list(cov.get("by_theta_i") or [None] * (len(titles) - 1)) + [cov.get("overall")]
        rows.append((str(entry.get("name", "?")),
                     ["n/a" if v is None else f"{float(v):.1f}" for v in values]))
    return titles, rows


class SPECTRAL_BRDF_UL_materials(bpy.types.UIList):
    """The material list: name, colour, threshold, reference source, sample counts."""

    bl_idname = "SPECTRAL_BRDF_UL_materials"

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname,
                  index=0, flt_flag=0):
        icons = {"LIBRARY": "ASSET_MANAGER", "CSV": "FILE_TEXT", "SWATH": "EYEDROPPER"}
        row = layout.row(align=True)
        swatch = row.row()
        swatch.ui_units_x = 1.0
        swatch.prop(item, "display_color", text="")
        row.prop(item, "name", text="", emboss=False)
        row.prop(item, "threshold_rad", text="")
        row.label(text="", icon=icons.get(item.reference_kind, "QUESTION"))
        row.label(text=f"{item.samples_segmented:,} / {item.samples_used:,}")


class _Sub:
    """A sub-panel of the tab; drawn only while the scene has the add-on's settings."""

    bl_space_type = _SPACE
    bl_region_type = _REGION
    bl_category = _CATEGORY
    bl_parent_id = "SPECTRAL_BRDF_PT_main"

    @classmethod
    def poll(cls, context):
        return _props(context) is not None


class SPECTRAL_BRDF_PT_main(bpy.types.Panel):
    """Spectral BRDF Capture: survey, pipeline and results."""

    bl_idname = "SPECTRAL_BRDF_PT_main"
    bl_label = "Spectral BRDF Capture"
    bl_space_type = _SPACE
    bl_region_type = _REGION
    bl_category = _CATEGORY

    def draw(self, context):
        props = _props(context)
        layout = self.layout
        if props is None:
            layout.label(text="The add-on's scene data is missing", icon="ERROR")
            return
        if props.survey_path:
            layout.label(text=bpy.path.basename(props.survey_path), icon="FILE")
        else:
            layout.label(text="No survey: import one or load the demo", icon="INFO")


class SPECTRAL_BRDF_PT_survey(_Sub, bpy.types.Panel):
    """Import a survey.toml, or load the synthetic demo; the scene's local origin."""

    bl_idname = "SPECTRAL_BRDF_PT_survey"
    bl_label = "Survey"

    def draw(self, context):
        props = _props(context)
        layout = self.layout
        col = layout.column(align=True)
        col.operator("spectral_brdf.import_survey", text="Import Survey", icon="IMPORT")
        row = col.row(align=True)
        op = row.operator("spectral_brdf.load_demo", text="Load Demo (tiny)", icon="SCENE_DATA")
        op.size = "tiny"
        op = row.operator("spectral_brdf.load_demo", text="Demo", icon="SCENE_DATA")
        op.size = "demo"
        col.operator(SPECTRAL_BRDF_OT_generate_demo.bl_idname, icon="FILE_NEW")
        layout.prop(props, "survey_path")
        box = layout.box()
        box.label(text="Local origin (world = scene + origin), m")
        row = box.row()
        row.enabled = False  # fixed by the first import; changing it would move the data
        row.prop(props, "origin_m", text="")


class SPECTRAL_BRDF_PT_materials(_Sub, bpy.types.Panel):
    """The materials to segment and measure, and the active one's reference spectrum."""

    bl_idname = "SPECTRAL_BRDF_PT_materials"
    bl_label = "Materials"

    def draw(self, context):
        props = _props(context)
        layout = self.layout
        row = layout.row()
        row.template_list("SPECTRAL_BRDF_UL_materials", "", props, "materials", props,
                          "active_material_index", rows=4)
        side = row.column(align=True)
        side.operator("spectral_brdf.material_add", text="", icon="ADD")
        side.operator("spectral_brdf.material_remove", text="", icon="REMOVE")
        layout.label(text="Counts: segmented / used")
        index = props.active_material_index
        if not 0 <= index < len(props.materials):
            return
        item = props.materials[index]
        col = layout.column()
        col.prop(item, "name")
        col.prop(item, "display_color")
        col.prop(item, "threshold_rad")
        col.prop(item, "reference_kind")
        if item.reference_kind == "LIBRARY":
            col.prop(item, "library_path")
            col.prop(item, "spectrum")
        elif item.reference_kind == "CSV":
            col.prop(item, "csv_path")
        else:
            col.prop(item, "swath")
            row = col.row(align=True)
            row.prop(item, "row")
            row.prop(item, "col")
            col.prop(item, "radius_px")
        col.operator("spectral_brdf.pick_reference", icon="EYEDROPPER")
        row = col.row()
        row.label(text=f"Segmented: {item.samples_segmented:,}")
        row.label(text=f"Used: {item.samples_used:,}")


class SPECTRAL_BRDF_PT_segmentation(_Sub, bpy.types.Panel):
    """Spectral Angle Mapper segmentation of the swaths; automatic candidates."""

    bl_idname = "SPECTRAL_BRDF_PT_segmentation"
    bl_label = "Segmentation"

    def draw(self, context):
        props = _props(context)
        layout = self.layout
        row = layout.row(align=True)
        row.prop(props, "band_min_nm")
        row.prop(props, "band_max_nm")
        layout.operator("spectral_brdf.segment", icon="IMAGE_RGB")
        box = layout.box()
        box.label(text="Candidates (automatic mode)")
        row = box.row(align=True)
        row.prop(props, "auto_candidates")
        row.operator("spectral_brdf.propose_materials", text="Propose", icon="LIGHTPROBE_GRID")


class SPECTRAL_BRDF_PT_geometry(_Sub, bpy.types.Panel):
    """Normals of the point cloud (kNN PCA) and their display."""

    bl_idname = "SPECTRAL_BRDF_PT_geometry"
    bl_label = "Geometry"

    def draw(self, context):
        props = _props(context)
        layout = self.layout
        layout.prop(props, "knn")
        layout.operator("spectral_brdf.compute_normals", icon="NORMALS_VERTEX")
        # The checkbox switches the view at once (its update callback); greyed, but still
        # settable for the next Compute Normals, while the point cloud has no normals.
        cloud = point_cloud_object(context)
        row = layout.row()
        row.active = cloud is not None and NORMAL_COLOUR_ATTRIBUTE in cloud.data.color_attributes
        row.prop(props, "show_normals_colour")


class SPECTRAL_BRDF_PT_brdf(_Sub, bpy.types.Panel):
    """The BRDF grid, the measurement, and the coverage per material (Table 2)."""

    bl_idname = "SPECTRAL_BRDF_PT_brdf"
    bl_label = "BRDF"

    def draw(self, context):
        props = _props(context)
        layout = self.layout
        col = layout.column(align=True)
        col.prop(props, "theta_i_edges_deg")
        row = col.row(align=True)
        row.prop(props, "theta_o_bins")
        row.prop(props, "phi_o_bins")
        col.prop(props, "report_band_nm")
        col.prop(props, "sky")
        row = layout.row(align=True)
        row.operator("spectral_brdf.compute_brdf", icon="PLAY")
        row.prop(props, "add_to_results", text="", icon="ADD")
        summary = scene_summary(context.scene)
        if not summary.get("materials"):
            if props.results_dir:
                _draw_lobes(layout, props)
            return
        titles, rows = coverage_rows(summary)
        box = layout.box()
        box.label(text="Coverage of the BRDF grid, % of cells (Table 2)")
        grid = box.grid_flow(row_major=True, columns=len(titles) + 1, even_columns=False,
                             align=True)
        grid.label(text="Material")
        for title in titles:
            grid.label(text=title)
        for name, cells in rows:
            grid.label(text=name)
            for cell in cells:
                grid.label(text=cell)
        _draw_lobes(layout, props)


def _draw_lobes(layout, props):
    """The lobe viewer's button and its driven settings (BRDF panel, once there are results)."""
    box = layout.box()
    box.label(text="Lobe viewer (the active material)")
    box.operator("spectral_brdf.show_lobes", icon="SPHERE")
    col = box.column(align=True)
    col.prop(props, "lobe_band_nm")
    row = col.row(align=True)
    row.prop(props, "lobe_luminance")
    row.prop(props, "lobe_log")
    col.prop(props, "lobe_theta_i_range")


class SPECTRAL_BRDF_PT_export(_Sub, bpy.types.Panel):
    """The results folder of the last run, its report, and the exports to other tools."""

    bl_idname = "SPECTRAL_BRDF_PT_export"
    bl_label = "Export"

    def draw(self, context):
        props = _props(context)
        layout = self.layout
        layout.prop(props, "results_dir")
        row = layout.row(align=True)
        row.operator("spectral_brdf.open_report", icon="TEXT")
        op = row.operator("spectral_brdf.open_report", text="Open Externally", icon="URL")
        op.external = True
        from ..operators.export import FORMAT_ITEMS

        box = layout.box()
        box.label(text="Export the measured BRDFs (choose a folder)")
        grid = box.grid_flow(row_major=True, columns=2, even_columns=True, align=True)
        for identifier, label, _description in FORMAT_ITEMS:
            op = grid.operator("spectral_brdf.export_results", text=f"Export {label}",
                               icon="EXPORT")
            op.format = identifier
