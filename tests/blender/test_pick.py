# SPDX-License-Identifier: GPL-3.0-or-later
"""Picking a reference pixel: ray cast onto a swath plane -> map coordinates -> row, column.

The expected row and column come from the core's map transform of the swath file
(``Affine.pixel_to_map`` of pixel centres), independent of the importer's plane geometry.
"""

from __future__ import annotations

import bpy
import numpy as np
import pytest
from test_pipeline_ops import Reports, tiny_survey_path


@pytest.fixture(scope="session")
def tiny_survey(tmp_path_factory):
    return tiny_survey_path(tmp_path_factory)


@pytest.fixture
def imported(addon, tiny_survey):
    assert bpy.ops.spectral_brdf.import_survey(filepath=str(tiny_survey)) == {"FINISHED"}
    return bpy.context


def pixel_centre_local(context, survey_path, swath: str, row: int, col: int):
    """Scene (local) x, y of a pixel centre, from the core's reading of the swath header."""
    from spectral_brdf.core.io.cube import open_cube
    from spectral_brdf.core.io.survey import load_survey

    with open_cube(load_survey(survey_path).swath(swath).path) as cube:
        x, y = cube.transform.pixel_to_map(col + 0.5, row + 0.5)
    origin = np.asarray(context.scene.spectral_brdf.origin_m, dtype=np.float64)
    return float(x) - origin[0], float(y) - origin[1]


def plane_height(context, swath: str) -> float:
    ob = next(o for o in context.scene.objects if o.spectral_brdf.name_in_survey == swath
              and o.spectral_brdf.kind == "SWATH")
    return float(ob.matrix_world.translation.z)


# Pixels (and their right neighbours) outside the two swaths' overlap, corners included:
# swath-1 columns 384-639 and swath-2 columns 0-255 cover the same ground at the same height.
PIXELS = [("swath-1", 0, 0), ("swath-1", 199, 382), ("swath-1", 57, 121),
          ("swath-2", 0, 639), ("swath-2", 199, 256), ("swath-2", 140, 500)]


@pytest.mark.parametrize("swath, row, col", PIXELS)
def test_vertical_ray_gives_the_transform_pixel(imported, tiny_survey, swath, row, col):
    from spectral_brdf.operators.pick import pick_below

    x, y = pixel_centre_local(imported, tiny_survey, swath, row, col)
    pick = pick_below(imported, (x, y, 0.0))
    assert (pick.swath, pick.row, pick.col) == (swath, row, col)
    # A quarter pixel off the centre is still the same pixel; a pixel step is the next one.
    assert pick_below(imported, (x + 0.025, y - 0.025, 0.0)).col == col
    if col + 1 < 640:
        assert pick_below(imported, (x + 0.1, y, 0.0)).col == col + 1


def test_outside_every_swath_is_no_pick(imported):
    from spectral_brdf.operators.pick import pick_below

    assert pick_below(imported, (-500.0, -500.0, 0.0)) is None
    with pytest.raises(RuntimeError, match="No swath plane below"):
        bpy.ops.spectral_brdf.pick_reference(location=(-500.0, -500.0, 0.0))


def test_operator_sets_the_active_reference_and_reports_its_mean(imported, tiny_survey):
    from spectral_brdf.core.io.cube import open_cube
    from spectral_brdf.core.io.survey import load_survey
    from spectral_brdf.core.sam import reference_from_pixels
    from spectral_brdf.operators.pick import Pick, apply_pick

    props = imported.scene.spectral_brdf
    props.active_material_index = 3
    props.materials[3].radius_px = 2
    x, y = pixel_centre_local(imported, tiny_survey, "swath-1", 57, 121)
    assert bpy.ops.spectral_brdf.pick_reference(location=(x, y, 3.0)) == {"FINISHED"}
    item = props.materials[3]
    assert (item.reference_kind, item.swath, item.row, item.col) == ("SWATH", "swath-1", 57, 121)
    assert props.materials[0].reference_kind == "LIBRARY"  # only the active one changed
    with open_cube(load_survey(tiny_survey).swath("swath-1").path) as cube:
        mean = float(np.nanmean(reference_from_pixels(cube, 57, 121, 2)))
        bands = cube.bands
    ob_name = next(o.name for o in imported.scene.objects
                   if o.spectral_brdf.name_in_survey == "swath-1")
    message = apply_pick(imported, Pick(ob_name, "swath-1", 57, 121))
    assert message == (f"artificial grass: reference swath-1 row 57, col 121 (radius 2 px), "
                       f"spectrum mean {mean:.4f} over {bands} bands")
    # The picked reference runs through the pipeline's reader unchanged.
    from spectral_brdf.operators.pipeline_ops import scene_survey

    ref = scene_survey(imported).materials[3].reference
    assert (ref.kind, ref.swath, ref.row, ref.col, ref.radius_px) == \
        ("swath", "swath-1", 57, 121, 2)


def test_modal_session_through_the_viewport(imported, tiny_survey):
    """The modal path with the screen's real 3D Viewport region and view matrices."""
    from bpy_extras import view3d_utils

    from spectral_brdf.operators.pick import PickSession

    area = next(a for a in imported.screen.areas if a.type == "VIEW_3D")
    region = next(r for r in area.regions if r.type == "WINDOW")
    rv3d = area.spaces.active.region_3d
    x, y = pixel_centre_local(imported, tiny_survey, "swath-1", 100, 50)
    target = (x, y, plane_height(imported, "swath-1"))
    xy = view3d_utils.location_3d_to_region_2d(region, rv3d, target)
    assert xy is not None  # in front of the default view
    away = view3d_utils.location_3d_to_region_2d(region, rv3d, (x, y + 500.0, target[2]))
    props = imported.scene.spectral_brdf
    before = (props.materials[0].reference_kind, props.materials[0].row)
    reports = Reports()
    session = PickSession(reports)
    with imported.temp_override(area=area, region=region):
        ctx = bpy.context
        assert session.handle(ctx, "MOUSEMOVE", "NOTHING", region, rv3d, xy) == {"RUNNING_MODAL"}
        assert session.handle(ctx, "MIDDLEMOUSE", "PRESS", region, rv3d, xy) == {"PASS_THROUGH"}
        assert session.handle(ctx, "LEFTMOUSE", "PRESS", region, rv3d, away) == {"RUNNING_MODAL"}
        assert reports.of("WARNING") == ["No swath under the cursor: click on a swath plane"]
        assert (props.materials[0].reference_kind, props.materials[0].row) == before
        assert session.handle(ctx, "LEFTMOUSE", "PRESS", region, rv3d, xy) == {"FINISHED"}
    assert (session.last.swath, session.last.row, session.last.col) == ("swath-1", 100, 50)
    item = props.materials[0]
    assert (item.reference_kind, item.swath, item.row, item.col) == ("SWATH", "swath-1", 100, 50)
    assert reports.of("INFO")[0].startswith("red roof tile: reference swath-1 row 100, col 50")


def test_escape_cancels_without_changing_the_material(imported):
    from spectral_brdf.operators.pick import PickSession

    props = imported.scene.spectral_brdf
    reports = Reports()
    session = PickSession(reports)
    assert session.handle(bpy.context, "ESC", "PRESS", None, None, (0, 0)) == {"CANCELLED"}
    assert reports.of("INFO") == ["Pick reference: cancelled"]
    assert props.materials[0].reference_kind == "LIBRARY"


def test_poll_needs_materials_and_a_swath(addon):
    props = bpy.context.scene.spectral_brdf
    assert not bpy.ops.spectral_brdf.pick_reference.poll()
    props.materials.add().name = "roof"
    with pytest.raises(RuntimeError, match="Import a swath first"):
        bpy.ops.spectral_brdf.pick_reference(location=(0.0, 0.0, 0.0))


def test_overlap_prefers_the_active_swath(imported, tiny_survey):
    from spectral_brdf.operators.pick import pick_below

    # swath-1 column 500 lies in the overlap: the same ground is swath-2 column 116.
    x, y = pixel_centre_local(imported, tiny_survey, "swath-1", 80, 500)
    planes = {o.spectral_brdf.name_in_survey: o for o in imported.scene.objects
              if o.spectral_brdf.kind == "SWATH"}
    for name, col in (("swath-2", 116), ("swath-1", 500)):
        imported.view_layer.objects.active = planes[name]
        pick = pick_below(imported, (x, y, 0.0))
        assert (pick.swath, pick.row, pick.col) == (name, 80, col)


def _viewport(context):
    area = next(a for a in context.screen.areas if a.type == "VIEW_3D")
    return area, next(r for r in area.regions if r.type == "WINDOW")


def test_the_main_region_is_found_under_the_mouse(addon):
    """From a sidebar button the modal context region is the sidebar: the picker looks the
    viewport region up from the window position, and not through the overlapping regions."""
    from spectral_brdf.operators.pick import viewport_region_at

    area, main = _viewport(bpy.context)
    x, y = main.x + main.width // 2, main.y + main.height // 2
    region, region_3d, xy = viewport_region_at(area, x, y)
    assert region == main and xy == (main.width // 2, main.height // 2)
    assert region_3d == area.spaces.active.region_3d
    header = next(r for r in area.regions if r.type == "HEADER")
    tools = next(r for r in area.regions if r.type == "TOOLS")
    assert tools.width > 1 and header.height > 1  # both drawn over the main region
    assert viewport_region_at(area, header.x + 5, header.y + header.height // 2) is None
    assert viewport_region_at(area, tools.x + tools.width // 2, tools.y + 5) is None
    assert viewport_region_at(area, area.x + area.width + 5, y) is None
    other = next(a for a in bpy.context.screen.areas if a.type != "VIEW_3D")
    assert viewport_region_at(other, other.x + 5, other.y + 5) is None


def test_mouse_over_the_header_keeps_picking_and_passes_clicks(imported):
    from spectral_brdf.operators.pick import PickSession

    reports = Reports()
    session = PickSession(reports)
    assert session.handle(imported, "MOUSEMOVE", "NOTHING", None, None, None) == {"RUNNING_MODAL"}
    assert session.handle(imported, "LEFTMOUSE", "PRESS", None, None, None) == {"PASS_THROUGH"}
    assert reports.items == [] and session.last is None


def test_a_swath_file_gone_ends_picking_with_one_line(imported, tmp_path):
    """The cube moved away after the import: the picker reports it, not a traceback."""
    from bpy_extras import view3d_utils

    from spectral_brdf.operators.pick import PickSession

    gone = tmp_path / "moved.hdr"
    for ob in imported.scene.objects:
        if ob.spectral_brdf.kind == "SWATH":
            ob.spectral_brdf.source_path = str(gone)
    area, region = _viewport(imported)
    rv3d = area.spaces.active.region_3d
    target = (*pixel_centre_local(imported, imported.scene.spectral_brdf.survey_path, "swath-1",
                                  100, 50), plane_height(imported, "swath-1"))
    xy = view3d_utils.location_3d_to_region_2d(region, rv3d, target)
    reports = Reports()
    with imported.temp_override(area=area, region=region):
        assert PickSession(reports).handle(bpy.context, "MOUSEMOVE", "NOTHING", region, rv3d,
                                           xy) == {"CANCELLED"}
    [message] = reports.of("ERROR")
    assert message.startswith(f"{gone}: ") and "\n" not in message
    assert imported.scene.spectral_brdf.materials[0].reference_kind == "LIBRARY"


def test_one_picker_at_a_time_and_unregister_ends_it(imported, addon):
    from spectral_brdf.operators import jobs
    from spectral_brdf.operators.pick import PickSession

    session = PickSession(Reports())
    jobs.begin_modal(imported, PickSession.kind, session)
    with pytest.raises(RuntimeError, match="Already picking"):
        bpy.ops.spectral_brdf.pick_reference(location=(0.0, 0.0, 0.0))
    addon.unregister()
    try:
        assert not jobs.modal_running(PickSession.kind)
    finally:
        addon.register()
    assert bpy.ops.spectral_brdf.pick_reference.poll()
