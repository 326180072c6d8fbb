# SPDX-License-Identifier: GPL-3.0-or-later
"""Pick a material's reference spectrum by clicking a swath pixel in the 3D Viewport.

A click casts a ray from the view through the mouse onto the swath planes
(``object.spectral_brdf.kind == "SWATH"``; anything else in front, such as point-cloud
instances, is looked through). The first plane hit gives a scene location; plus the scene's
local origin that is a map coordinate, which the swath's map transform (read from its cube's
header) turns into a 0-based raster row and column. The active material then references that pixel
(``reference_kind = "SWATH"``), and the report gives the row, column and the mean of the
reference spectrum (the pixels within the material's radius).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import bpy
import numpy as np
from mathutils import Vector

from ..core.errors import InputError

@dataclass(frozen=True)
class Pick:
    """A picked swath pixel: the plane's object name, the survey swath name, row, column."""

    object_name: str
    swath: str
    row: int
    col: int


def swath_transform(ob):
    """``(Affine, lines, samples)`` of a swath object, from its cube's header on disk."""
    from ..core.io.cube import open_cube

    tag = ob.spectral_brdf
    path = bpy.path.abspath(tag.source_path)
    if not tag.source_path:
        raise InputError(ob.name, "the swath object has no source file")
    with open_cube(path) as cube:
        if cube.transform is None:
            raise InputError(path, "has no 'map info': cannot convert a click to a pixel")
        return cube.transform, int(cube.lines), int(cube.samples)


def location_to_pixel(context, ob, location, cache: dict | None = None) -> tuple[int, int] | None:
    """0-based (row, col) of the swath pixel under a scene location, None outside the swath.

    Scene coordinates are local: map = local + ``scene.spectral_brdf.origin_m``.
    """
    geo = None if cache is None else cache.get(ob.name)
    if geo is None:
        geo = swath_transform(ob)
        if cache is not None:
            cache[ob.name] = geo
    transform, lines, samples = geo
    origin = np.asarray(context.scene.spectral_brdf.origin_m, dtype=np.float64)
    x = float(location[0]) + origin[0]
    y = float(location[1]) + origin[1]
    col, row = transform.map_to_pixel(x, y)
    r, c = int(math.floor(float(row))), int(math.floor(float(col)))
    if 0 <= r < lines and 0 <= c < samples:
        return r, c
    return None


def pick_from_ray(context, origin, direction, cache: dict | None = None) -> Pick | None:
    """The swath pixel a ray (scene coordinates) meets first, or None.

    Only visible swath planes are tested (point-cloud instances or anything else in front are
    looked through). Where swaths overlap, the active object wins, then a selected one, then
    the nearest plane along the ray.
    """
    depsgraph = context.evaluated_depsgraph_get()
    start = Vector(origin)
    ray = Vector(direction).normalized()
    hits = []
    for ob in context.scene.objects:
        if ob.spectral_brdf.kind != "SWATH" or ob.type != "MESH" or not ob.visible_get():
            continue
        to_local = ob.matrix_world.inverted()
        ok, location, _normal, _index = ob.ray_cast(to_local @ start, to_local.to_3x3() @ ray,
                                                    depsgraph=depsgraph)
        if not ok:
            continue
        world = ob.matrix_world @ location
        rc = location_to_pixel(context, ob, world, cache)
        if rc is not None:
            hits.append(((world - start).length, ob, rc))
    if not hits:
        return None
    active = context.view_layer.objects.active
    hits.sort(key=lambda h: (h[1] != active, not h[1].select_get(), h[0]))
    _dist, ob, (row, col) = hits[0]
    return Pick(ob.name, ob.spectral_brdf.name_in_survey or ob.name, row, col)


def pick_below(context, location, cache: dict | None = None) -> Pick | None:
    """The swath pixel straight below (or above) a scene location: a vertical ray cast."""
    x, y = float(location[0]), float(location[1])
    top = max([float(location[2])] + [max((ob.matrix_world @ Vector(c)).z for c in ob.bound_box)
                                      for ob in context.scene.objects if ob.type == "MESH"])
    return pick_from_ray(context, (x, y, top + 1.0), (0.0, 0.0, -1.0), cache)


def reference_mean(context, pick: Pick, radius_px: int) -> tuple[float, int]:
    """Mean reflectance and band count of the reference spectrum at a picked pixel.

    Raises InputError when every pixel within the radius is masked (a useless reference).
    """
    from ..core.io.cube import open_cube
    from ..core.sam import reference_from_pixels

    ob = bpy.data.objects[pick.object_name]
    path = bpy.path.abspath(ob.spectral_brdf.source_path)
    with open_cube(path) as cube:
        # the header's bad bands (bbl) are left out, as the pipeline does
        good = None if cube.bad_bands is None else np.flatnonzero(~np.asarray(cube.bad_bands))
        spectrum = reference_from_pixels(cube, pick.row, pick.col, radius_px, bands=good,
                                         source=f"{path}: picked reference")
    return float(np.nanmean(spectrum)), int(spectrum.size)


def apply_pick(context, pick: Pick) -> str:
    """Set the active material's reference to the picked pixel; returns the report line."""
    props = context.scene.spectral_brdf
    index = props.active_material_index
    if not 0 <= index < len(props.materials):
        raise InputError("Spectral BRDF settings", "no active material: add or select one first")
    item = props.materials[index]
    mean, bands = reference_mean(context, pick, int(item.radius_px))
    item.reference_kind = "SWATH"
    item.swath = pick.swath
    item.row, item.col = pick.row, pick.col
    return (f"{item.name}: reference {pick.swath} row {pick.row}, col {pick.col} "
            f"(radius {item.radius_px} px), spectrum mean {mean:.4f} over {bands} bands")


def viewport_region_at(area, x: int, y: int):
    """The 3D Viewport region under a window position: ``(region, region_3d, (x, y) in it)``.

    A modal operator started from a sidebar button keeps the sidebar as its context region, so
    the main region (one of four in quad view) is looked up from the mouse position. None when
    the mouse is over the header, a toolbar, the sidebar (drawn over the main region when
    regions overlap) or outside the area. Hidden regions are one pixel wide and count as absent.
    """
    if area is None or area.type != "VIEW_3D":
        return None

    def inside(region):
        return region.x <= x < region.x + region.width and region.y <= y < region.y + region.height

    main = None
    for region in area.regions:
        if not inside(region):
            continue
        if region.type != "WINDOW":
            if region.width > 1 and region.height > 1:
                return None
        elif main is None:
            main = region
    if main is None:
        return None
    # Region.data is the region's RegionView3D (one per quad view region); the bpy module
    # leaves it unset, where the space's main view is the one there is.
    region_3d = main.data or area.spaces.active.region_3d
    return main, region_3d, (x - main.x, y - main.y)


class PickSession:
    """The modal part of *pick_reference*, free of the operator so it can be driven directly.

    ``handle(context, event_type, event_value, region, region_3d, (x, y))`` returns the
    operator result set (``region`` None: the mouse is not over the viewport); ``report``
    receives the messages. ``start``/``stop`` set and restore the eyedropper cursor and the
    area's header text.
    """

    kind = "pick"

    def __init__(self, report):
        self.report = report
        self.cache: dict = {}
        self.last: Pick | None = None
        self._window = None
        self._area = None

    def start(self, context) -> None:
        self._window, self._area = context.window, context.area
        if self._window is not None:
            self._window.cursor_modal_set("EYEDROPPER")
        if self._area is not None:
            self._area.header_text_set("Click a swath pixel (Esc cancels)")

    def stop(self, context) -> None:
        """Restore the cursor and the header (idempotent; safe after the area was closed)."""
        window, area, self._window, self._area = self._window, self._area, None, None
        wm = context.window_manager  # None only while Blender quits
        if wm is None or window is None:
            return
        for w in wm.windows:  # only a window and an area that still exist
            if w == window:
                w.cursor_modal_restore()
                for a in w.screen.areas:
                    if area is not None and a == area:
                        a.header_text_set(None)

    def ray(self, region, region_3d, xy):
        from bpy_extras import view3d_utils

        origin = view3d_utils.region_2d_to_origin_3d(region, region_3d, xy)
        direction = view3d_utils.region_2d_to_vector_3d(region, region_3d, xy)
        return origin, direction

    def handle(self, context, event_type, event_value, region, region_3d, xy) -> set:
        if event_type in {"ESC", "RIGHTMOUSE"} and event_value == "PRESS":
            self.report({"INFO"}, "Pick reference: cancelled")
            return {"CANCELLED"}
        picking = event_type == "LEFTMOUSE" and event_value == "PRESS"
        if event_type != "MOUSEMOVE" and not picking:
            return {"PASS_THROUGH"}  # navigation keeps working while picking
        if region is None:  # over the header or the sidebar: their buttons keep working
            return {"RUNNING_MODAL"} if event_type == "MOUSEMOVE" else {"PASS_THROUGH"}
        try:
            pick = pick_from_ray(context, *self.ray(region, region_3d, xy), self.cache)
        except InputError as err:  # a swath's cube moved away or lost its map info
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        if not picking:
            area = context.area
            if area is not None:
                area.header_text_set(
                    f"{pick.swath}: row {pick.row}, col {pick.col} (click to pick, Esc cancels)"
                    if pick else "Click a swath pixel (Esc cancels)")
            return {"RUNNING_MODAL"}
        if pick is None:
            self.report({"WARNING"}, "No swath under the cursor: click on a swath plane")
            return {"RUNNING_MODAL"}
        try:
            message = apply_pick(context, pick)
        except InputError as err:  # e.g. only masked pixels there: another click may do
            self.report({"ERROR"}, str(err))
            return {"RUNNING_MODAL"}
        self.last = pick
        self.report({"INFO"}, message)
        return {"FINISHED"}


class SPECTRAL_BRDF_OT_pick_reference(bpy.types.Operator):
    """Click a swath pixel in the 3D Viewport to make it the active material's reference.

    From a script, the pixel straight below ``location`` (scene coordinates) is picked. Esc or
    right click cancels
    """

    bl_idname = "spectral_brdf.pick_reference"
    bl_description = ("Click a swath pixel in the 3D Viewport to make it the active material's "
                      "reference spectrum. Esc or right click cancels")
    bl_label = "Pick Reference Pixel"
    bl_options = {"REGISTER", "UNDO"}

    location: bpy.props.FloatVectorProperty(
        name="Location", size=3, subtype="XYZ", unit="LENGTH",
        description="Scripts: scene point above or on a swath plane (the ray goes straight down)")

    @classmethod
    def poll(cls, context):
        from .jobs import modal_running

        props = getattr(context.scene, "spectral_brdf", None)
        if props is None or not len(props.materials):
            cls.poll_message_set("Import a survey (or add a material) first")
            return False
        if not any(ob.spectral_brdf.kind == "SWATH" for ob in context.scene.objects):
            cls.poll_message_set("Import a swath first")
            return False
        if modal_running(PickSession.kind):
            cls.poll_message_set("Already picking: click a swath pixel, or Esc")
            return False
        return True

    def execute(self, context):
        try:
            pick = pick_below(context, self.location)
            if pick is None:
                where = tuple(round(v, 3) for v in self.location)
                self.report({"ERROR"}, f"No swath plane below {where}")
                return {"CANCELLED"}
            self.report({"INFO"}, apply_pick(context, pick))
        except InputError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        return {"FINISHED"}

    def invoke(self, context, event):
        from .jobs import begin_modal

        if context.area is None or context.area.type != "VIEW_3D":
            self.report({"ERROR"}, "Pick Reference runs in a 3D Viewport")
            return {"CANCELLED"}
        self._session = PickSession(self.report)
        begin_modal(context, PickSession.kind, self._session)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        region, rv3d, xy = viewport_region_at(context.area, event.mouse_x, event.mouse_y) or \
            (None, None, None)
        try:
            result = self._session.handle(context, event.type, event.value, region, rv3d, xy)
        except BaseException:
            self._end(context)
            raise
        if "RUNNING_MODAL" not in result and "PASS_THROUGH" not in result:
            self._end(context)
        return result

    def _end(self, context):
        from .jobs import end_modal

        self._session.stop(context)
        end_modal(PickSession.kind, self._session)

    def cancel(self, context):
        self._end(context)
