# SPDX-License-Identifier: GPL-3.0-or-later
"""The add-on's data in a .blend: scene settings, the material list, per-object tags.

Everything is a ``bpy.props`` property group, so it is saved with the file and takes part in
undo. Nothing here holds cube data: a swath object keeps its file path and a JSON summary of
its header; the cube stays on disk.

Large projected coordinates: Blender float properties are 32-bit, so the scene's local origin
is stored as *integer metres* (``origin_m``); world = local + origin everywhere (the core reads
point clouds with ``origin="auto"``, the floor of the minimum to 1 m, which is an integer).
"""

from __future__ import annotations

import json

import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty,
                       FloatVectorProperty, IntProperty, IntVectorProperty, PointerProperty,
                       StringProperty)

REFERENCE_KINDS = (
    ("LIBRARY", "Library", "A named spectrum of an ENVI spectral library (.sli)"),
    ("CSV", "CSV", "A two-column CSV spectrum (wavelength_nm, reflectance)"),
    ("SWATH", "Swath pixel", "The mean of swath pixels around a row and column"),
)

OBJECT_KINDS = (
    ("NONE", "None", "Not an object of the add-on"),
    ("POINT_CLOUD", "Point cloud", "The survey's photogrammetric point cloud"),
    ("SWATH", "Swath", "An orthorectified hyperspectral swath (the cube stays on disk)"),
    ("SUN", "Sun", "The sun of a flight"),
    ("FLIGHT_LINE", "Flight line", "A sensor flight line at flight altitude"),
    ("PREVIEW", "Preview", "A material preview object"),
    ("LOBES", "BRDF lobes", "A BRDF lobe of the lobe viewer (or one of its arrows)"),
)


# Update callbacks are module functions too (see the note on helpers below).
def _normals_colour_changed(props, _context) -> None:
    """Update of ``show_normals_colour``: recolour the point clouds of the property's scene."""
    from .operators.pipeline_ops import show_normal_colours_in_scene

    show_normal_colours_in_scene(props.id_data, props.show_normals_colour)


def _lobe_setting_changed(props, _context) -> None:
    """Update of the lobe viewer's settings: tag the scene, so the drivers of the lobes'
    modifier inputs see the new value (setting a property does not tag its scene)."""
    props.id_data.update_tag()


class SPECTRAL_BRDF_PG_material(bpy.types.PropertyGroup):
    """One material to segment and measure (a ``[[material]]`` of the survey)."""

    # ``name`` (the material's name) is the PropertyGroup's built-in name property.
    display_color: FloatVectorProperty(
        name="Colour", subtype="COLOR", size=3, min=0.0, max=1.0, default=(0.8, 0.8, 0.8),
        description="Colour of this material in label maps and point displays")
    threshold_rad: FloatProperty(
        name="Threshold", subtype="ANGLE", unit="ROTATION", min=1e-4, max=1.5707963267948966,
        default=0.1, description="Largest spectral angle of a match (Spectral Angle Mapper)")
    reference_kind: EnumProperty(name="Reference", items=REFERENCE_KINDS, default="LIBRARY")
    library_path: StringProperty(name="Library", subtype="FILE_PATH")
    spectrum: StringProperty(name="Spectrum", description="Spectrum name in the library")
    csv_path: StringProperty(name="CSV", subtype="FILE_PATH")
    swath: StringProperty(name="Swath", description="Swath name of a pixel reference")
    row: IntProperty(name="Row", min=0, description="0-based raster row of a pixel reference")
    col: IntProperty(name="Column", min=0, description="0-based raster column")
    radius_px: IntProperty(name="Radius", min=0, default=1, description="Pixels around it")
    samples_segmented: IntProperty(name="Segmented", min=0, description="Pixels SAM labelled")
    samples_used: IntProperty(name="Used", min=0, description="Samples in the BRDF grid")


class SPECTRAL_BRDF_PG_scene(bpy.types.PropertyGroup):
    """``scene.spectral_brdf``: the survey, the pipeline settings and the last results."""

    survey_path: StringProperty(name="Survey", subtype="FILE_PATH",
                                description="The survey.toml this scene was imported from")
    origin_m: IntVectorProperty(
        name="Local origin", size=3, default=(0, 0, 0),
        description="World (map) coordinates of the scene origin, whole metres")
    origin_set: BoolProperty(name="Origin set", default=False,
                             description="The local origin has been fixed by a first import")

    materials: CollectionProperty(type=SPECTRAL_BRDF_PG_material)
    active_material_index: IntProperty(name="Active material", default=0)

    # Segmentation
    band_min_nm: FloatProperty(name="From", default=440.0, min=0.0, subtype="NONE",
                               description="Shortest wavelength used, nm")
    band_max_nm: FloatProperty(name="To", default=900.0, min=0.0,
                               description="Longest wavelength used, nm")
    auto_candidates: IntProperty(name="Candidates", default=6, min=1, max=32,
                                 description="Automatic mode: most materials to propose")

    # Geometry
    knn: IntProperty(name="Neighbours (k)", default=30, min=3, max=500,
                     description="Neighbours per normal (kNN PCA on the point cloud)")
    show_normals_colour: BoolProperty(
        name="Colour by normal", default=False, update=_normals_colour_changed,
        description="Show the point clouds coloured by their estimated normals instead of their "
                    "own colours")

    # BRDF grid
    theta_i_edges_deg: StringProperty(name="Incident zenith edges", default="0, 20, 40, 60, 80",
                                      description="Edges of the theta_i ranges, degrees")
    theta_o_bins: IntProperty(name="Theta_o bins", default=16, min=1, max=90)
    phi_o_bins: IntProperty(name="Phi_o bins", default=16, min=1, max=360)
    sky: EnumProperty(
        name="Sky", default="AUTO",
        items=(("AUTO", "Auto", "Measure the sky's share of the light where a swath has enough "
                "shadowed pixels, else leave it ([radiometry] sky left out)"),
               ("ESTIMATE", "Estimate", "Measure the sky from shadowed pixels and remove it "
                "before the cosine correction; a swath without enough of them is an error"),
               ("NONE", "None", "Direct sun only: the whole signal is divided by cos i")),
        description="Skylight correction of the BRDF ([radiometry] sky, docs/CONVENTIONS.md)")
    report_band_nm: FloatProperty(name="Report band", default=661.0, min=0.0,
                                  description="Band of the BRDF band maps (Figure 10), nm")

    # BRDF lobe viewer (spectral_brdf.show_lobes): drivers of the lobes' modifier inputs
    lobe_band_nm: FloatProperty(
        name="Lobe band", default=661.0, min=0.0, update=_lobe_setting_changed,
        description="Band of the lobe viewer, nm (the nearest band of the table); scrubbing it "
                    "reshapes the lobes at once")
    lobe_luminance: BoolProperty(
        name="Luminance", default=False, update=_lobe_setting_changed,
        description="Lobes of the luminance instead of one band")
    lobe_log: BoolProperty(
        name="Log radius", default=False, update=_lobe_setting_changed,
        description="Radius by decades of the BRDF (3 decades) instead of linear in the BRDF")
    lobe_theta_i_range: IntProperty(
        name="Incident range", default=-1, min=-1, max=31, update=_lobe_setting_changed,
        description="The theta_i range shown (0: the first); -1: every range")

    # Results
    results_dir: StringProperty(name="Results", subtype="DIR_PATH",
                                description="Folder of the last pipeline run")
    add_to_results: BoolProperty(
        name="Add to results", default=False,
        description="Measure BRDFs adds the run to the scene's results folder (a campaign "
                    "merge: counts add up, the statistics are those of every run together) "
                    "instead of replacing it")
    summary_json: StringProperty(name="Summary", description="summary.json of the last run")


class SPECTRAL_BRDF_PG_object(bpy.types.PropertyGroup):
    """``object.spectral_brdf``: what the object stands for and where its data lives."""

    kind: EnumProperty(name="Kind", items=OBJECT_KINDS, default="NONE")
    source_path: StringProperty(name="Source", subtype="FILE_PATH",
                                description="The file this object was imported from")
    name_in_survey: StringProperty(name="Survey name", description="Swath or flight name")
    metadata_json: StringProperty(name="Metadata",
                                  description="JSON: dimensions, bands, map transform, ...")


# Helpers are module functions, not methods: a PropertyGroup class with methods crashes the
# Blender 4.2 Python module at interpreter exit (seen with bpy 4.2.23), and 4.2 is supported.


def _json_dict(text: str) -> dict:
    try:
        return json.loads(text) if text else {}
    except ValueError:
        return {}


def scene_origin(scene) -> tuple[float, float, float]:
    """The scene's local origin as floats (world = local + origin)."""
    return tuple(float(v) for v in scene.spectral_brdf.origin_m)


def scene_summary(scene) -> dict:
    """The last pipeline run's summary.json as a dict ({} when there is none)."""
    return _json_dict(scene.spectral_brdf.summary_json)


def object_metadata(ob) -> dict:
    """An add-on object's metadata (dimensions, bands, map transform, ...) as a dict."""
    return _json_dict(ob.spectral_brdf.metadata_json)


SCHEDULERS = (
    ("THREADS", "Threads", "Blocks of swath rows on threads of this Blender process (numpy and "
                           "scipy release the GIL)"),
    ("SERIAL", "Serial", "One block after the other (the reference for any other scheduler)"),
    ("DASK", "Dask scheduler", "An existing dask.distributed scheduler (tcp://host:port) whose "
                               "workers read the survey's files from a shared path; needs "
                               "dask[distributed] in Blender's Python, else threads are used"),
)


class SPECTRAL_BRDF_AP_preferences(bpy.types.AddonPreferences):
    """Where *Measure BRDFs* runs its blocks of swath rows (docs/PIPELINE.md, "Schedulers")."""

    bl_idname = __package__

    scheduler: EnumProperty(name="Run on", items=SCHEDULERS, default="THREADS")
    threads: IntProperty(name="Threads", default=0, min=0, max=256,
                         description="Threads for the blocks; 0: one per CPU core")
    dask_address: StringProperty(name="Scheduler address", default="tcp://127.0.0.1:8786",
                                 description="tcp://host:port of a running dask scheduler")

    def draw(self, _context):
        layout = self.layout
        layout.prop(self, "scheduler")
        if self.scheduler == "THREADS":
            layout.prop(self, "threads")
        elif self.scheduler == "DASK":
            layout.prop(self, "dask_address")


def scheduler_text(context) -> str:
    """The ``--scheduler`` text of the add-on's preferences (threads when unset)."""
    addon = context.preferences.addons.get(__package__)
    prefs = addon.preferences if addon is not None else None
    if prefs is None or prefs.scheduler == "THREADS":
        threads = 0 if prefs is None else prefs.threads
        return f"threads:{threads}" if threads else "threads"
    if prefs.scheduler == "SERIAL":
        return "serial"
    return prefs.dask_address.strip()


CLASSES = (SPECTRAL_BRDF_PG_material, SPECTRAL_BRDF_PG_scene, SPECTRAL_BRDF_PG_object,
           SPECTRAL_BRDF_AP_preferences)


def register_pointers() -> None:
    """Attach the groups to Scene and Object (after the classes are registered)."""
    bpy.types.Scene.spectral_brdf = PointerProperty(type=SPECTRAL_BRDF_PG_scene)
    bpy.types.Object.spectral_brdf = PointerProperty(type=SPECTRAL_BRDF_PG_object)


def unregister_pointers() -> None:
    del bpy.types.Object.spectral_brdf
    del bpy.types.Scene.spectral_brdf
