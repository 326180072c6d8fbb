# SPDX-License-Identifier: GPL-3.0-or-later
"""The sidebar panels: registration, hierarchy, and what each panel draws.

The bpy module draws no UI, so each panel's ``draw`` runs against a recording layout that
checks every property it shows exists on its data and every button names a registered operator
(with existing operator properties) -- the mistakes that otherwise only show as a console
error when the panel is opened.
"""

from __future__ import annotations

import json
import re

import bpy
import pytest
from test_pipeline_ops import core_results_path, tiny_survey_path

MY_OPERATORS = ("load_demo", "material_add", "material_remove", "segment", "compute_normals",
                "show_normal_colours", "compute_brdf", "propose_materials", "open_report",
                "pick_reference")
SUB_PANELS = ("SPECTRAL_BRDF_PT_survey", "SPECTRAL_BRDF_PT_materials",
              "SPECTRAL_BRDF_PT_segmentation", "SPECTRAL_BRDF_PT_geometry",
              "SPECTRAL_BRDF_PT_brdf", "SPECTRAL_BRDF_PT_shading", "SPECTRAL_BRDF_PT_export")


def _operator_class(idname: str):
    module, _, name = idname.partition(".")
    return getattr(bpy.types, f"{module.upper()}_OT_{name}", None)


class _OperatorProps:
    """What ``layout.operator`` returns: only the operator's own properties may be set."""

    def __init__(self, idname, log):
        module, _, name = idname.partition(".")
        rna = getattr(getattr(bpy.ops, module), name).get_rna_type()
        object.__setattr__(self, "_names", set(rna.properties.keys()))
        object.__setattr__(self, "_log", log)

    def __setattr__(self, key, value):
        assert key in self._names, f"operator has no property '{key}'"
        self._log.append(("set", key, value))


class RecordingLayout:
    """A stand-in for bpy.types.UILayout that records and checks every call."""

    def __init__(self, log=None):
        self.log = [] if log is None else log
        self.enabled = True
        self.ui_units_x = 0.0

    def _child(self, *args, **kwargs):
        return RecordingLayout(self.log)

    row = column = box = split = _child

    def grid_flow(self, **kwargs):
        return RecordingLayout(self.log)

    def separator(self, **kwargs):
        pass

    def label(self, text="", icon="NONE", **kwargs):
        self.log.append(("label", text))

    def prop(self, data, name, **kwargs):
        assert name in data.bl_rna.properties.keys(), f"{data.bl_rna.identifier} has no '{name}'"
        self.log.append(("prop", data.bl_rna.identifier, name))

    def operator(self, idname, **kwargs):
        cls = _operator_class(idname)
        assert cls is not None, f"no operator {idname}"
        self.log.append(("operator", idname))
        self.log.append(("button", kwargs.get("text", cls.bl_label)))
        return _OperatorProps(idname, self.log)

    def template_list(self, listtype, list_id, data, propname, active_data, active_propname,
                      **kwargs):
        assert hasattr(bpy.types, listtype), listtype
        assert propname in data.bl_rna.properties.keys()
        assert active_propname in active_data.bl_rna.properties.keys()
        self.log.append(("list", listtype, propname))


def draw(panel_name: str, context) -> list:
    panel = getattr(bpy.types, panel_name)
    layout = RecordingLayout()
    fake = type("FakePanel", (), {"layout": layout})()
    panel.draw(fake, context)
    return layout.log


@pytest.fixture(scope="session")
def tiny_survey(tmp_path_factory):
    return tiny_survey_path(tmp_path_factory)


def test_register_unregister_twice_with_every_class():
    import spectral_brdf
    from spectral_brdf import blender_registration as reg

    names = [f"SPECTRAL_BRDF_OT_{op}" for op in MY_OPERATORS] + list(SUB_PANELS) + [
        "SPECTRAL_BRDF_PT_main", "SPECTRAL_BRDF_UL_materials"]
    assert set(names) <= {cls.__name__ for cls in reg.CLASSES}
    for _ in range(2):
        spectral_brdf.register()
        assert all(cls.is_registered for cls in reg.CLASSES)
        assert all(hasattr(bpy.types, n) for n in names)
        spectral_brdf.unregister()
        assert not any(hasattr(bpy.types, n) for n in names)
        assert not any(cls.is_registered for cls in reg.CLASSES)


def test_sub_panels_sit_in_the_sidebar_tab_in_order(registration):
    order = [cls.__name__ for cls in registration.CLASSES]
    assert [order.index(p) for p in SUB_PANELS] == sorted(order.index(p) for p in SUB_PANELS)
    assert order.index("SPECTRAL_BRDF_PT_main") < order.index(SUB_PANELS[0])
    for name in SUB_PANELS:
        panel = getattr(bpy.types, name)
        assert (panel.bl_space_type, panel.bl_region_type, panel.bl_category,
                panel.bl_parent_id) == ("VIEW_3D", "UI", "Spectral BRDF", "SPECTRAL_BRDF_PT_main")


def test_every_operator_has_a_tooltip_and_undo_where_it_changes_data(registration):
    for op in MY_OPERATORS:
        cls = getattr(bpy.types, f"SPECTRAL_BRDF_OT_{op}")
        tooltip = getattr(bpy.ops.spectral_brdf, op).get_rna_type().description
        assert 20 < len(tooltip) < 250 and "\n" not in tooltip and not tooltip.endswith("."), op
        assert "UNDO" in cls.bl_options, op  # open_report too: it makes a text datablock


def test_panels_draw_before_any_survey(registration):
    log = draw("SPECTRAL_BRDF_PT_main", bpy.context)
    assert ("label", "No survey: import one or load the demo") in log
    for name in SUB_PANELS:
        draw(name, bpy.context)
    survey = draw("SPECTRAL_BRDF_PT_survey", bpy.context)
    assert ("operator", "spectral_brdf.import_survey") in survey
    assert ("operator", "spectral_brdf.load_demo") in survey
    assert ("set", "size", "tiny") in survey
    assert not [e for e in draw("SPECTRAL_BRDF_PT_brdf", bpy.context) if e[0] == "label"]


def test_panels_draw_the_imported_survey_and_its_results(registration, tiny_survey,
                                                         tmp_path_factory):
    from spectral_brdf.operators.pipeline_ops import attach_results

    assert bpy.ops.spectral_brdf.import_survey(filepath=str(tiny_survey)) == {"FINISHED"}
    props = bpy.context.scene.spectral_brdf
    materials = draw("SPECTRAL_BRDF_PT_materials", bpy.context)
    assert ("list", "SPECTRAL_BRDF_UL_materials", "materials") in materials
    assert ("prop", "SPECTRAL_BRDF_PG_material", "spectrum") in materials  # a library reference
    assert ("operator", "spectral_brdf.pick_reference") in materials
    props.materials[0].reference_kind = "SWATH"
    assert ("prop", "SPECTRAL_BRDF_PG_material", "row") in draw("SPECTRAL_BRDF_PT_materials",
                                                                 bpy.context)
    for name in SUB_PANELS:
        draw(name, bpy.context)
    # The list rows.
    ui_list = bpy.types.SPECTRAL_BRDF_UL_materials
    layout = RecordingLayout()
    item = props.materials[1]
    ui_list.draw_item(None, bpy.context, layout, props, item, 0, props, "active_material_index")
    assert ("prop", "SPECTRAL_BRDF_PG_material", "threshold_rad") in layout.log
    assert ("label", "0 / 0") in layout.log

    out = core_results_path(tmp_path_factory)
    attach_results(bpy.context, out)
    log = draw("SPECTRAL_BRDF_PT_brdf", bpy.context)
    labels = [e[1] for e in log if e[0] == "label"]
    summary = json.loads((out / "summary.json").read_text())
    assert labels[:6] == ["Coverage of the BRDF grid, % of cells (Table 2)", "Material",
                          "0-20°", "20-40°", "40-60°", "60-80°"]
    assert labels[6] == "All"
    assert labels[7] == summary["materials"][0]["name"]
    export = draw("SPECTRAL_BRDF_PT_export", bpy.context)
    assert ("prop", "SPECTRAL_BRDF_PG_scene", "results_dir") in export
    assert ("set", "external", True) in export


def test_coverage_table_equals_the_report(tmp_path_factory):
    from spectral_brdf.panels.main import coverage_rows

    out = core_results_path(tmp_path_factory)
    summary = json.loads((out / "summary.json").read_text())
    titles, rows = coverage_rows(summary)
    assert titles == ["0-20°", "20-40°", "40-60°", "60-80°", "All"]
    report = (out / "report.md").read_text()
    table2 = report.split("## Table 2")[1].split("## Table 3")[0]
    expected = []
    for line in table2.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 7 and re.fullmatch(r"\d+", cells[0]):
            expected.append((cells[1], cells[2:]))
    assert rows == expected
    assert len(rows) == 8
