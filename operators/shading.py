# SPDX-License-Identifier: GPL-3.0-or-later
"""Operators that turn a results folder into Blender materials and preview them.

* ``spectral_brdf.build_materials``: one material per acquired material of the scene's
  results folder (``scene.spectral_brdf.results_dir``), built or updated in place
  (:mod:`.shader_nodes`), each with its shading atlas written next to its table
  (``materials/<slug>/shading_atlas.exr``, :mod:`..core.atlas`); one of them is assigned to the
  selected objects.
* ``spectral_brdf.preview_material``: a plane or a sphere with one of these materials at the 3D
  cursor, lit by the survey's sun.

The Fitted mode uses the material's diffuse + GGX fit: ``materials/<slug>/fit.json`` when the
fitting step wrote one, else a fit made here (:func:`core.fitting.fit_material`, kept in memory
for the session, nothing written).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path

import bpy

from ..core.errors import InputError
from . import shader_nodes

PREVIEW_OBJECT = "Spectral BRDF Preview"
PREVIEW_SUN = "Spectral BRDF Preview Sun"
FIT_MODEL = "diffuse_ggx"
PREVIEW_SHAPES = (("PLANE", "Plane", "A 2 m square facing up"),
                  ("SPHERE", "Sphere", "A smooth sphere of 1 m radius: every normal at once"))


def material_name(name: str) -> str:
    """The Blender material (and node group) name of an acquired material."""
    return shader_nodes.GROUP_PREFIX + name


@dataclass
class BuiltMaterial:
    name: str
    slug: str
    material: object
    fit: object
    atlas_path: Path


@dataclass
class BuildResult:
    """What :func:`build_materials` made and what it has to tell the user."""

    folder: Path
    built: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    sun: object = None


def results_folder(context, directory: str = "") -> Path:
    """The results folder to build from: ``directory`` or the scene's last run.

    Raises
    ------
    InputError
        No folder yet, or not a results folder of the current layout.
    """
    from ..core.results import check_results_layout

    value = directory or getattr(context.scene.spectral_brdf, "results_dir", "")
    if not value:
        raise InputError(None, "No BRDF results yet: run Measure BRDFs first")
    folder = Path(bpy.path.abspath(value))
    check_results_layout(folder)
    return folder


@functools.lru_cache(maxsize=64)
def _fit_file(npz: str, mtime_ns: int, size: int):
    # Keyed on the file's identity: a rerun of the pipeline replaces the npz, and the fit.
    from ..core.fitting import fit_material

    return fit_material(npz, FIT_MODEL)


def material_fit(folder: Path):
    """The diffuse + GGX fit of one ``materials/<slug>`` folder (fit.json's if it has one)."""
    from ..core import fitting
    from ..core.results import BRDF_NPZ

    fit_json = folder / fitting.FIT_JSON
    if fit_json.is_file():
        fits = fitting.read_fits(fit_json)
        if FIT_MODEL in fits:
            return fits[FIT_MODEL]
    npz = folder / BRDF_NPZ
    st = os.stat(npz)
    return _fit_file(str(npz), st.st_mtime_ns, st.st_size)


def build_materials(context, directory: str = "", sun_name: str = "",
                    pack_images: bool = False) -> BuildResult:
    """Build or update the material of every acquired material of a results folder.

    Parameters
    ----------
    directory : str
        The results folder; empty: ``scene.spectral_brdf.results_dir``.
    sun_name : str
        The Sun lamp the shaders follow; empty: the survey's first sun (:func:`find_sun`).
    pack_images : bool
        Pack the atlases into the .blend.

    Raises
    ------
    InputError
        No results folder, an older layout, a missing table, a sun name that is not a Sun
        lamp, or an atlas that cannot be written.
    """
    import numpy as np

    from ..core.atlas import atlas_path, build_atlas, write_atlas_exr
    from ..core.results import BRDF_NPZ, MATERIALS_DIR, read_material_brdf, read_summary

    folder = results_folder(context, directory)
    summary = read_summary(folder)
    result = BuildResult(folder=folder)
    sun = shader_nodes.find_sun(context.scene, sun_name)
    if sun_name and sun is None:
        raise InputError(None, f"no Sun lamp named '{sun_name}' in the scene")
    if sun is None:
        result.warnings.append("No Sun lamp in the scene: the Measured modes assume a sun at "
                               "the zenith of strength 1 (Preview Material adds one)")
    result.sun = sun
    shader_nodes.sun_node_group(sun)
    band_nm = (summary.get("bands") or {}).get("report_band_nm")
    for entry in summary.get("materials") or []:
        name, slug = str(entry["name"]), str(entry["slug"])
        mfolder = folder / MATERIALS_DIR / slug
        table = read_material_brdf(mfolder)
        if int(np.asarray(table["count"]).sum()) == 0:
            result.warnings.append(f"{name}: no samples in its BRDF table; no material built")
            continue
        fit = material_fit(mfolder)
        if fit.fallback:
            result.warnings.append(f"{name}: too few samples to fit; the Fitted mode shows a "
                                   f"Lambertian ({fit.reason})")
        shading = shader_nodes.fitted_shading(fit.model, fit.wavelengths_nm)
        atlas = build_atlas(table, material_name=name, source=mfolder / BRDF_NPZ)
        target = atlas_path(folder, slug)
        try:
            write_atlas_exr(target, atlas)
        except OSError as exc:
            raise InputError(target, f"cannot write the shading atlas ({exc.strerror or exc})") from None
        image = shader_nodes.atlas_image(slug, target, pack_images)
        group = shader_nodes.material_node_group(name, shading, image, atlas.layout, band_nm)
        mat = shader_nodes.material(name, group, slug, shading)
        result.built.append(BuiltMaterial(name, slug, mat, fit, target))
    return result


def _can_hold_material(ob) -> bool:
    return ob.type in {"MESH", "CURVE", "SURFACE", "META", "FONT", "CURVES", "POINTCLOUD",
                       "VOLUME"} and ob.data is not None


def is_survey_object(ob) -> bool:
    """True for the add-on's own objects (point cloud, swaths, sun, flight lines, previews,
    lobes): tagged with a ``spectral_brdf.kind``, or made by the preview / lobe viewer."""
    kind = getattr(getattr(ob, "spectral_brdf", None), "kind", "NONE")
    return kind != "NONE" or ob.name.startswith(PREVIEW_OBJECT) or "spectral_brdf_lobes" in ob


def assign_material(objects, mat) -> list:
    """Put ``mat`` in the active slot of each object (a first slot when it has none).

    The add-on's own objects (:func:`is_survey_object`) are never assigned: a fresh Load Demo
    leaves the point cloud selected.
    """
    done = []
    for ob in objects:
        if not _can_hold_material(ob) or is_survey_object(ob):
            continue
        if len(ob.material_slots) == 0:
            ob.data.materials.append(mat)
        else:
            ob.active_material = mat
        done.append(ob)
    return done


def _chosen(result: BuildResult, context, wanted: str):
    """The built material to assign: ``wanted`` (survey name or slug), else the scene list's
    active material, else the first built."""
    by_key = {}
    for b in result.built:
        by_key[b.name] = by_key[b.slug] = b
    if wanted:
        if wanted not in by_key:
            raise InputError(None, f"no acquired material '{wanted}' among "
                                   f"{', '.join(b.name for b in result.built) or 'none'}")
        return by_key[wanted]
    props = context.scene.spectral_brdf
    index = props.active_material_index
    if 0 <= index < len(props.materials) and props.materials[index].name in by_key:
        return by_key[props.materials[index].name]
    return result.built[0] if result.built else None


class SPECTRAL_BRDF_OT_build_materials(bpy.types.Operator):
    """Build or update one material per acquired material from the results folder and assign one to the selected objects"""

    bl_idname = "spectral_brdf.build_materials"
    bl_label = "Build Materials"
    bl_options = {"REGISTER", "UNDO"}

    directory: bpy.props.StringProperty(
        name="Results folder", subtype="DIR_PATH", default="",
        description="Results folder to build from; empty: the scene's last run")
    material: bpy.props.StringProperty(
        name="Assign", default="",
        description="Material assigned to the selected objects (survey name); empty: the "
                    "active one of the material list")
    sun: bpy.props.StringProperty(
        name="Sun", default="",
        description="Sun lamp object the measured modes follow; empty: the survey's first sun")
    pack_images: bpy.props.BoolProperty(
        name="Pack atlases", default=False,
        description="Pack the shading atlases into the .blend instead of linking the EXR files")

    def execute(self, context):
        try:
            result = build_materials(context, self.directory, self.sun, self.pack_images)
            chosen = _chosen(result, context, self.material)
        except InputError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        for message in result.warnings:
            self.report({"WARNING"}, message)
        if chosen is None:
            self.report({"ERROR"}, f"{result.folder}: no material has any sample; nothing built")
            return {"CANCELLED"}
        selected = list(getattr(context, "selected_objects", None) or [])
        assigned = assign_material(selected, chosen.material)
        built = f"Built {len(result.built)} materials"
        skipped = sum(1 for ob in selected if is_survey_object(ob))
        if assigned:
            self.report({"INFO"}, f"{built}; assigned '{chosen.material.name}' to "
                                  f"{len(assigned)} selected object(s)")
        elif skipped:
            self.report({"INFO"}, f"{built}; the selected objects are the survey's own (point "
                                  "cloud, swaths, sun, ...), so none was assigned: select your "
                                  "objects and build again")
        else:
            self.report({"INFO"}, f"{built}; no object selected, so none was assigned "
                                  "(select objects and build again, or use the material slots)")
        return {"FINISHED"}


def _preview_sun(context, summary: dict):
    """The survey's sun, or a Sun lamp made from the first flight of the summary."""
    import mathutils

    from ..core.solar import sun_vector
    from .importers import SUN_ANGLE_RAD, SUN_STRENGTH_W_M2

    sun = shader_nodes.find_sun(context.scene)
    if sun is not None:
        return sun, False
    flights = summary.get("flights") or [{}]
    elevation = float(flights[0].get("sun_elevation_deg", 90.0))
    azimuth = float(flights[0].get("sun_azimuth_deg", 180.0))
    ob = bpy.data.objects.get(PREVIEW_SUN)
    if ob is None or ob.type != "LIGHT" or ob.data.type != "SUN":
        light = bpy.data.lights.new(PREVIEW_SUN, "SUN")
        light.energy = SUN_STRENGTH_W_M2
        light.angle = SUN_ANGLE_RAD
        ob = bpy.data.objects.new(PREVIEW_SUN, light)
    if ob.name not in context.scene.collection.objects:
        context.scene.collection.objects.link(ob)
    w_i = mathutils.Vector(tuple(float(v) for v in sun_vector(elevation, azimuth)))
    ob.rotation_mode = "QUATERNION"
    ob.rotation_quaternion = w_i.to_track_quat("Z", "Y")
    ob.location = context.scene.cursor.location + 10.0 * w_i
    return ob, True


def _preview_mesh(shape: str) -> bpy.types.Mesh:
    import bmesh

    name = f"{PREVIEW_OBJECT} {shape.lower()}"
    mesh = bpy.data.meshes.get(name) or bpy.data.meshes.new(name)
    bm = bmesh.new()
    if shape == "SPHERE":
        bmesh.ops.create_uvsphere(bm, u_segments=64, v_segments=32, radius=1.0)
    else:
        bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=1.0)
    bm.to_mesh(mesh)
    bm.free()
    smooth = shape == "SPHERE"
    mesh.polygons.foreach_set("use_smooth", [smooth] * len(mesh.polygons))
    mesh.update()
    return mesh


_MODE_ITEMS = [("KEEP", "Keep", "Leave the material's Mode as it is")] + [
    (shader_nodes.mode_identifier(m), m, f"Set the material's Mode to {m}") for m in shader_nodes.MODES]


class SPECTRAL_BRDF_OT_preview_material(bpy.types.Operator):
    """Show one acquired material on a plane or a sphere at the 3D cursor, lit by the survey's sun"""

    bl_idname = "spectral_brdf.preview_material"
    bl_label = "Preview Material"
    bl_options = {"REGISTER", "UNDO"}

    shape: bpy.props.EnumProperty(name="Shape", items=PREVIEW_SHAPES, default="SPHERE")
    material: bpy.props.StringProperty(
        name="Material", default="",
        description="Acquired material to preview (survey name); empty: the active one of the "
                    "material list")
    mode: bpy.props.EnumProperty(
        name="Mode", default="KEEP",
        items=_MODE_ITEMS)

    def execute(self, context):
        from ..core.results import read_summary

        try:
            result = build_materials(context)
            chosen = _chosen(result, context, self.material)
            summary = read_summary(result.folder)
        except InputError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        if chosen is None:
            self.report({"ERROR"}, f"{result.folder}: no material has any sample; nothing to preview")
            return {"CANCELLED"}
        for message in result.warnings:
            if not message.startswith("No Sun lamp"):
                self.report({"WARNING"}, message)
        sun, made = _preview_sun(context, summary)
        shader_nodes.sun_node_group(sun)
        ob = bpy.data.objects.get(PREVIEW_OBJECT)
        mesh = _preview_mesh(self.shape)
        if ob is None or ob.type != "MESH":
            ob = bpy.data.objects.new(PREVIEW_OBJECT, mesh)
        else:
            ob.data = mesh
        if ob.name not in context.scene.collection.objects:
            context.scene.collection.objects.link(ob)
        ob.location = context.scene.cursor.location
        if hasattr(ob, "spectral_brdf"):
            ob.spectral_brdf.kind = "PREVIEW"
            ob.spectral_brdf.name_in_survey = chosen.name
        mesh.materials.clear()
        mesh.materials.append(chosen.material)
        if self.mode != "KEEP":
            node = shader_nodes.group_node(chosen.material)
            node.inputs[shader_nodes.MODE_INPUT].default_value = \
                [shader_nodes.mode_identifier(m) for m in shader_nodes.MODES].index(self.mode)
        lit = f"lit by the new '{sun.name}' (from the survey's sun)" if made else f"lit by '{sun.name}'"
        self.report({"INFO"}, f"Previewing '{chosen.material.name}' on a {self.shape.lower()}, {lit}")
        return {"FINISHED"}
