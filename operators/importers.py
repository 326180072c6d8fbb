# SPDX-License-Identifier: GPL-3.0-or-later
"""Importers: point clouds, hyperspectral swaths and whole surveys as Blender objects.

Three operators (``spectral_brdf.import_point_cloud``, ``import_swath``, ``import_survey``),
their File > Import entries and their FileHandlers (drag and drop onto the 3D Viewport).

Each import runs in two phases. First everything is read and computed with the Blender-free
core (point cloud, swath previews, survey validation); a user's mistake raises
:class:`~..core.errors.InputError` there and is reported before any Blender data exists. Only
then are the objects built; if building fails (a bug), whatever was made is removed again, so
nothing half-built is left behind.

Coordinates: the scene's local origin (``scene.spectral_brdf.origin_m``, integer metres) is
fixed by the first import (a cloud's ``"auto"`` origin, the floor of its minimum; for a swath,
the floor of its footprint's minimum x, y and z = 0) and reused by every later import, so float32
vertices stay at centimetre precision. Re-importing a file replaces the object made from the same
file (same kind and source path); re-importing a survey replaces its collection.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

from . import mesh_data, node_groups
from ..blender_properties import object_metadata
from ..core.preview import srgb_to_linear
from .survey_data import (POINT_CLOUD_DROP_SUFFIXES, POINT_CLOUD_SUFFIXES, SURVEY_SUFFIXES,
                          SWATH_DROP_SUFFIXES, CloudStats, SwathData, auto_radius_m,
                          cloud_metadata, cloud_stats, read_cloud, read_survey, read_swath)

#: Beyond this distance from the origin (2^17 m) a float32 coordinate's step exceeds 7.8 mm.
FLOAT32_CM_LIMIT_M = 131072.0
SUN_STRENGTH_W_M2 = 4.0  # display irradiance of the Sun lamps (Blender units, W/m^2)
SUN_ANGLE_RAD = math.radians(0.53)  # apparent diameter of the sun
SURVEY_COLLECTION_KEY = "spectral_brdf_survey"
#: Each further swath plane sits this much higher, so overlapping swaths do not z-fight.
SWATH_STACK_STEP_M = 0.02
PREVIEW_MODES = (
    ("TRUE", "True colour", "CIE 1931 colour of the spectra under D65 (380-780 nm)"),
    ("FALSE", "False colour", "Colour-infrared composite: NIR, red, green bands as R, G, B"),
)


# --------------------------------------------------------------------------------------------
# Phase 2: Blender data


def _same_file(a: str, b) -> bool:
    return bool(a) and os.path.realpath(bpy.path.abspath(a)) == os.path.realpath(os.fspath(b))


def tagged_objects(kind: str, source_path=None) -> list:
    """Objects tagged ``kind`` (and imported from ``source_path`` when given)."""
    return [ob for ob in bpy.data.objects if ob.spectral_brdf.kind == kind
            and (source_path is None or _same_file(ob.spectral_brdf.source_path, source_path))]


def remove_objects(objects) -> None:
    """Delete objects with the data, swath materials and preview images only they used."""
    for ob in list(objects):
        data = ob.data
        mats = [m for m in getattr(data, "materials", ()) if m is not None]
        images = [n.image for m in mats if m.node_tree for n in m.node_tree.nodes
                  if n.type == "TEX_IMAGE" and n.image is not None]
        bpy.data.objects.remove(ob)
        if data is not None and data.users == 0:
            for kind, coll in ((bpy.types.Mesh, bpy.data.meshes), (bpy.types.Curve, bpy.data.curves),
                               (bpy.types.Light, bpy.data.lights)):
                if isinstance(data, kind):
                    coll.remove(data)
                    break
        for m in mats:
            if m.users == 0 and m.name != node_groups.POINT_MATERIAL:
                bpy.data.materials.remove(m)
        for im in images:
            if im.users == 0:
                bpy.data.images.remove(im)


class _Built:
    """The datablocks an import creates, removed again if the import fails half-way."""

    def __init__(self):
        self.objects = []
        self.collections = []

    def undo(self) -> None:
        remove_objects([ob for ob in self.objects if _alive(ob, bpy.data.objects)])
        for c in self.collections:
            if _alive(c, bpy.data.collections):
                bpy.data.collections.remove(c)


def _alive(block, collection) -> bool:
    try:
        return collection.get(block.name) == block
    except ReferenceError:  # already removed
        return False


def scene_origin(scene):
    """The scene's local origin as float64 (3,), or None while no import has fixed it."""
    s = scene.spectral_brdf
    return np.array(s.origin_m, dtype=np.float64) if s.origin_set else None


def fix_origin(scene, origin) -> None:
    s = scene.spectral_brdf
    if not s.origin_set:
        s.origin_m = [int(v) for v in np.asarray(origin)]
        s.origin_set = True


def _tag(ob, kind: str, source, name_in_survey: str = "", metadata: dict | None = None) -> None:
    t = ob.spectral_brdf
    t.kind = kind
    t.source_path = os.fspath(source)
    t.name_in_survey = name_in_survey
    t.metadata_json = json.dumps(metadata or {})


def _link(ob, collection, built: _Built) -> None:
    collection.objects.link(ob)
    built.objects.append(ob)


def build_cloud_object(cloud, collection, built: _Built, name: str, radius_m: float = 0.0):
    """The point cloud as a vertex-only mesh object with the points modifier.

    Returns
    -------
    (bpy.types.Object, CloudStats)
    """
    xyz32 = cloud.xyz.astype(np.float32)
    stats = cloud_stats(xyz32)
    radius = radius_m if radius_m > 0 else auto_radius_m(stats)
    mesh = mesh_data.point_mesh(name, xyz32, cloud.rgb, cloud.classification, cloud.normals)
    ob = bpy.data.objects.new(name, mesh)
    _link(ob, collection, built)
    meta = cloud_metadata(cloud, stats)
    meta["radius_m"] = radius
    _tag(ob, "POINT_CLOUD", cloud.path, metadata=meta)
    node_groups.add_points_modifier(ob, radius)
    return ob, stats


def build_swath_object(data: SwathData, origin, height_m: float, collection, built: _Built,
                       name: str | None = None):
    """A plane at the swath's footprint, ``height_m`` (world z), with the preview texture.

    The plane casts no shadow (it is a picture of the ground, not an occluder: it would darken
    the points below it and a coplanar swath).
    """
    name = name or data.name
    local = np.column_stack([data.corners_xy - origin[:2], np.full(4, height_m - origin[2])])
    centre = local.mean(axis=0)
    mesh = mesh_data.quad_mesh(name, local - centre, data.uvs)
    ob = bpy.data.objects.new(name, mesh)
    ob.location = centre.tolist()
    ob.visible_shadow = False
    _link(ob, collection, built)
    image = bpy.data.images.get(ob.name + " preview")
    if image is not None:
        bpy.data.images.remove(image)
    image = mesh_data.packed_image(ob.name + " preview", data.rgba8)
    mesh.materials.append(node_groups.swath_material(ob.name + " preview", image))
    meta = dict(data.metadata, height_m=float(height_m))
    _tag(ob, "SWATH", data.path, data.name, meta)
    return ob


def build_sun_object(flight: str, elevation_deg: float, azimuth_deg: float, w_i, target_local,
                     collection, built: _Built, source):
    """A Sun lamp shining along -w_i (a lamp shines along its local -Z; +Z is turned to w_i)."""
    from mathutils import Vector

    light = bpy.data.lights.new(f"Sun {flight}", "SUN")
    light.energy = SUN_STRENGTH_W_M2
    light.angle = SUN_ANGLE_RAD
    ob = bpy.data.objects.new(f"Sun {flight}", light)
    w = Vector(tuple(float(v) for v in w_i)).normalized()
    ob.rotation_mode = "QUATERNION"
    ob.rotation_quaternion = w.to_track_quat("Z", "Y")
    ob.location = (Vector(tuple(float(v) for v in target_local)) + 50.0 * w)
    _link(ob, collection, built)
    _tag(ob, "SUN", source, flight, {"elevation_deg": elevation_deg, "azimuth_deg": azimuth_deg,
                                      "w_i": [float(v) for v in w_i]})
    return ob


def build_flight_line_object(swath: str, points_world, origin, metadata, collection,
                             built: _Built, source):
    """The sensor's path of a swath (line or trajectory) as a curve at flight altitude."""
    curve = mesh_data.polyline_curve(f"Flight line {swath}", np.asarray(points_world) - origin)
    ob = bpy.data.objects.new(f"Flight line {swath}", curve)
    _link(ob, collection, built)
    _tag(ob, "FLIGHT_LINE", source, swath, metadata)
    return ob


def _far_from_origin(local_xyz) -> float:
    return float(np.abs(local_xyz).max()) if np.size(local_xyz) else 0.0


def _stats_far(stats: CloudStats) -> float:
    return float(max(np.abs(stats.lo).max(), np.abs(stats.hi).max()))


def _deselect_all(context) -> None:
    """Deselect the view layer's objects. Call it *before* removing any object: the view
    layer's object list is synced lazily, and iterating it after a removal touches freed
    objects (Blender 5.0 crashes)."""
    for other in context.view_layer.objects:
        other.select_set(False)


def _make_active(context, ob) -> None:
    view_layer = context.view_layer
    try:
        ob.select_set(True, view_layer=view_layer)
    except RuntimeError:  # its collection is excluded from the view layer: nothing to select
        return
    view_layer.objects.active = ob


def _target_collection(context):
    return context.view_layer.active_layer_collection.collection


def _replacement_collection(context, old):
    """Where a re-imported object goes: the collection of the object it replaces, else the
    active collection."""
    if old and old[0].users_collection:
        return old[0].users_collection[0]
    return _target_collection(context)


def replace_import(context, kind: str, path, build):
    """Build the object of one file in place of the one imported from it before.

    Removes the objects tagged ``kind`` from ``path``, then returns ``build(collection,
    built)``, where ``collection`` is the replaced object's collection (else the active one)
    and ``built`` a :class:`_Built`; if the build fails (a bug), what it made is removed.
    """
    _deselect_all(context)
    old = tagged_objects(kind, path)
    collection = _replacement_collection(context, old)
    remove_objects(old)
    built = _Built()
    try:
        return build(collection, built)
    except BaseException:
        built.undo()
        raise


def _cloud_height_m(scene, origin) -> float:
    """Mean world height of the scene's point clouds (the first found), else the origin's z."""
    for ob in scene.objects:
        if ob.spectral_brdf.kind == "POINT_CLOUD":
            mean = object_metadata(ob).get("mean_m")
            if mean:
                return float(mean[2])
    return float(origin[2])


def _precision_warning(op, path, distance_m: float) -> None:
    if distance_m > FLOAT32_CM_LIMIT_M:
        op.report({"WARNING"}, f"{path}: lies {distance_m / 1000:.0f} km from the scene origin; "
                               "float32 vertices lose centimetres there (import it into a new scene)")


def fill_scene_settings(scene, survey) -> None:
    """``scene.spectral_brdf``: survey path, materials (display colours sRGB -> linear, the
    property being a linear COLOR) and the [brdf] settings of the survey."""
    s = scene.spectral_brdf
    s.survey_path = str(survey.path)
    s.materials.clear()
    for m in survey.materials:
        item = s.materials.add()
        item.name = m.name
        if m.display_color is not None:
            item.display_color = srgb_to_linear(m.display_color).tolist()
        item.threshold_rad = m.threshold_rad
        ref = m.reference
        item.reference_kind = ref.kind.upper()
        item.library_path = str(ref.library or "")
        item.spectrum = ref.spectrum or ""
        item.csv_path = str(ref.csv or "")
        item.swath = ref.swath or ""
        item.row = ref.row or 0
        item.col = ref.col or 0
        item.radius_px = ref.radius_px
    s.active_material_index = 0
    b = survey.brdf
    if b.band_range_nm is not None:
        s.band_min_nm, s.band_max_nm = b.band_range_nm
    s.theta_i_edges_deg = ", ".join(f"{v:g}" for v in b.theta_i_edges_deg)
    s.theta_o_bins = b.theta_o_bins
    s.phi_o_bins = b.phi_o_bins
    s.knn = b.knn
    s.report_band_nm = b.report_band_nm
    s.sky = survey.radiometry.sky.upper()


def survey_collections(name: str) -> list:
    return [c for c in bpy.data.collections if c.name == name and c.get(SURVEY_COLLECTION_KEY)]


# --------------------------------------------------------------------------------------------
# Operators


def _glob(suffixes) -> str:
    """The file browser's filter ("*.las;*.laz")."""
    return ";".join("*" + s for s in suffixes)


class _ImportOperator:
    """Shared invoke: a path given (drag and drop, scripts) imports at once; else the browser."""

    filepath: StringProperty(name="File", subtype="FILE_PATH", options={"SKIP_SAVE"})

    def invoke(self, context, event):
        if self.filepath:
            return self.execute(context)
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def _read(self, read):
        """``(path, read(path))``, or None after reporting a user's mistake (InputError)."""
        from ..core.errors import InputError

        try:
            if not self.filepath:
                raise InputError(self.bl_label, "no file given: set filepath")
            path = Path(bpy.path.abspath(self.filepath))
            return path, read(path)
        except InputError as err:
            self.report({"ERROR"}, str(err))
            return None


class _PreviewOptions:
    """The colour preview of the swath planes (mixin of the swath and survey importers)."""

    preview: EnumProperty(name="Preview", items=PREVIEW_MODES, default="TRUE")
    max_preview_px: IntProperty(name="Preview size", default=1024, min=16, max=8192,
                                description="Longest side of each swath preview, pixels")


class SPECTRAL_BRDF_OT_import_point_cloud(_ImportOperator, bpy.types.Operator):
    """Import a survey point cloud (LAS, LAZ, PLY, XYZ, CSV) as points at the scene's local origin"""

    bl_idname = "spectral_brdf.import_point_cloud"
    bl_label = "Import Point Cloud"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: StringProperty(default=_glob(POINT_CLOUD_SUFFIXES), options={"HIDDEN"})
    radius_m: FloatProperty(name="Point radius", default=0.0, min=0.0, soft_max=10.0, unit="LENGTH",
                            description="Radius of the displayed points, metres (0: half the mean "
                                        "point spacing)")

    def execute(self, context):
        scene = context.scene
        got = self._read(lambda path: read_cloud(path, scene_origin(scene)))
        if got is None:
            return {"CANCELLED"}
        path, cloud = got
        ob, stats = replace_import(context, "POINT_CLOUD", path, lambda coll, built: (
            build_cloud_object(cloud, coll, built, path.stem, self.radius_m)))
        fix_origin(scene, cloud.origin)
        _make_active(context, ob)
        _precision_warning(self, path, _stats_far(stats))
        o = scene.spectral_brdf.origin_m
        self.report({"INFO"}, f"{path.name}: {cloud.count:,} points, origin {o[0]}, {o[1]}, {o[2]} m")
        return {"FINISHED"}


class SPECTRAL_BRDF_OT_import_swath(_ImportOperator, _PreviewOptions, bpy.types.Operator):
    """Import a georeferenced hyperspectral swath (ENVI or GeoTIFF) as a plane with a colour preview; the cube stays on disk"""

    bl_idname = "spectral_brdf.import_swath"
    bl_label = "Import Swath"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: StringProperty(default=_glob(SWATH_DROP_SUFFIXES), options={"HIDDEN"})
    use_height: BoolProperty(name="Set height", default=False,
                             description="Place the plane at the height below instead of the "
                                         "point cloud's mean height")
    height_m: FloatProperty(name="Height", default=0.0, unit="LENGTH",
                            description="World (map) height of the plane, metres")

    def execute(self, context):
        scene = context.scene
        got = self._read(lambda path: read_swath(path, None, self.preview.lower(),
                                                 self.max_preview_px))
        if got is None:
            return {"CANCELLED"}
        path, data = got
        origin = scene_origin(scene)
        if origin is None:
            origin = np.array([*np.floor(data.corners_xy.min(axis=0)), 0.0])
        height = self.height_m if self.use_height else _cloud_height_m(scene, origin)
        others = [o for o in scene.objects if o.spectral_brdf.kind == "SWATH"
                  and not _same_file(o.spectral_brdf.source_path, path)]
        height += SWATH_STACK_STEP_M * len(others)
        ob = replace_import(context, "SWATH", path, lambda coll, built: (
            build_swath_object(data, origin, height, coll, built)))
        fix_origin(scene, origin)
        _make_active(context, ob)
        _precision_warning(self, path, _far_from_origin(data.corners_xy - origin[:2]))
        m = data.metadata
        self.report({"INFO"}, f"{path.name}: {m['lines']} x {m['samples']} px x {m['bands']} bands; "
                              + m["preview"]["note"])
        return {"FINISHED"}


class SPECTRAL_BRDF_OT_import_survey(_ImportOperator, _PreviewOptions, bpy.types.Operator):
    """Import a survey (survey.toml): point cloud, swaths, sun and flight lines in one collection, and its materials"""

    bl_idname = "spectral_brdf.import_survey"
    bl_label = "Import Survey"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: StringProperty(default=_glob(SURVEY_SUFFIXES), options={"HIDDEN"})

    def execute(self, context):
        scene = context.scene
        got = self._read(lambda path: read_survey(path, scene_origin(scene), self.preview.lower(),
                                                  self.max_preview_px))
        if got is None:
            return {"CANCELLED"}
        data = got[1]
        survey, cloud = data.survey, data.cloud
        origin = cloud.origin
        # Replace the previous import: its collection (objects the user added are kept) and the
        # objects made from the same files elsewhere.
        _deselect_all(context)
        kept = []
        for old in survey_collections(survey.name):
            kept += [ob for ob in old.objects if ob.spectral_brdf.kind == "NONE"]
            remove_objects([ob for ob in old.objects if ob.spectral_brdf.kind != "NONE"])
            bpy.data.collections.remove(old)
        remove_objects(tagged_objects("POINT_CLOUD", survey.point_cloud.path))
        for sw in survey.swaths:
            remove_objects(tagged_objects("SWATH", sw.path))
        built = _Built()
        try:
            coll = bpy.data.collections.new(survey.name)
            built.collections.append(coll)
            coll[SURVEY_COLLECTION_KEY] = str(survey.path)
            scene.collection.children.link(coll)
            cloud_ob, stats = build_cloud_object(cloud, coll, built, survey.point_cloud.path.stem)
            height = float(stats.mean[2] + origin[2])
            for i, sw in enumerate(data.swaths):
                build_swath_object(sw, origin, height + i * SWATH_STACK_STEP_M, coll, built)
            centre = 0.5 * (stats.lo + stats.hi)
            for i, (flight, elevation, azimuth, w_i) in enumerate(data.suns):
                sun = build_sun_object(flight, elevation, azimuth, w_i, centre, coll, built, survey.path)
                sun.hide_render = sun.hide_viewport = i > 0  # one sun lights the scene
            for swath, _flight, pts, meta in data.flight_paths:
                build_flight_line_object(swath, pts, origin, meta, coll, built, survey.path)
            for ob in kept:
                coll.objects.link(ob)
        except BaseException:
            built.undo()
            for ob in kept:  # the user's objects of the old collection stay in the scene
                if not ob.users_collection:
                    scene.collection.objects.link(ob)
            raise
        fix_origin(scene, origin)
        fill_scene_settings(scene, survey)
        _make_active(context, cloud_ob)
        _precision_warning(self, survey.point_cloud.path, _stats_far(stats))
        self.report({"INFO"}, f"{survey.name}: {cloud.count:,} points, {len(data.swaths)} swaths, "
                              f"{len(survey.materials)} materials")
        return {"FINISHED"}


# --------------------------------------------------------------------------------------------
# Drag and drop (Blender 4.1+) and File > Import


class _DropOnViewport:
    """FileHandler mixin: files dropped onto a 3D Viewport go to ``bl_import_operator``."""

    @classmethod
    def poll_drop(cls, context):
        area = getattr(context, "area", None)
        return area is not None and area.type == "VIEW_3D"


class SPECTRAL_BRDF_FH_point_cloud(_DropOnViewport, bpy.types.FileHandler):
    bl_idname = "SPECTRAL_BRDF_FH_point_cloud"
    bl_label = "Spectral BRDF point cloud"
    bl_import_operator = SPECTRAL_BRDF_OT_import_point_cloud.bl_idname
    bl_file_extensions = ";".join(POINT_CLOUD_DROP_SUFFIXES)


class SPECTRAL_BRDF_FH_swath(_DropOnViewport, bpy.types.FileHandler):
    bl_idname = "SPECTRAL_BRDF_FH_swath"
    bl_label = "Spectral BRDF swath"
    bl_import_operator = SPECTRAL_BRDF_OT_import_swath.bl_idname
    bl_file_extensions = ";".join(SWATH_DROP_SUFFIXES)


class SPECTRAL_BRDF_FH_survey(_DropOnViewport, bpy.types.FileHandler):
    bl_idname = "SPECTRAL_BRDF_FH_survey"
    bl_label = "Spectral BRDF survey"
    bl_import_operator = SPECTRAL_BRDF_OT_import_survey.bl_idname
    bl_file_extensions = ";".join(SURVEY_SUFFIXES)


IMPORT_MENU_ENTRIES = (
    (SPECTRAL_BRDF_OT_import_survey.bl_idname, "Spectral BRDF Survey (.toml)"),
    (SPECTRAL_BRDF_OT_import_point_cloud.bl_idname, "Survey Point Cloud (.las/.laz/.ply/.xyz/.csv)"),
    (SPECTRAL_BRDF_OT_import_swath.bl_idname, "Hyperspectral Swath (.hdr/.tif)"),
)


def draw_import_menu(self, context):
    """File > Import entries (appended to TOPBAR_MT_file_import)."""
    for idname, label in IMPORT_MENU_ENTRIES:
        self.layout.operator(idname, text=label)


class SPECTRAL_BRDF_MT_import(bpy.types.Menu):
    """The three importers; registering this class also adds them to File > Import."""

    bl_idname = "SPECTRAL_BRDF_MT_import"
    bl_label = "Spectral BRDF"

    def draw(self, context):
        draw_import_menu(self, context)

    # bpy.utils.register_class / unregister_class call these: one line in the CLASSES list
    # then also manages the File > Import entries.
    @classmethod
    def register(cls):
        bpy.types.TOPBAR_MT_file_import.remove(draw_import_menu)
        bpy.types.TOPBAR_MT_file_import.append(draw_import_menu)

    @classmethod
    def unregister(cls):
        bpy.types.TOPBAR_MT_file_import.remove(draw_import_menu)


CLASSES = (
    SPECTRAL_BRDF_OT_import_point_cloud,
    SPECTRAL_BRDF_OT_import_swath,
    SPECTRAL_BRDF_OT_import_survey,
    SPECTRAL_BRDF_FH_point_cloud,
    SPECTRAL_BRDF_FH_swath,
    SPECTRAL_BRDF_FH_survey,
    SPECTRAL_BRDF_MT_import,
)
