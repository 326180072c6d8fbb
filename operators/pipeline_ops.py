# SPDX-License-Identifier: GPL-3.0-or-later
"""Pipeline operators: segmentation, point-cloud normals, BRDF measurement, candidates, report.

Every operator reads its inputs from the scene on the main thread (``scene_survey`` turns the
imported survey plus the panel's edits into a core :class:`~..core.io.survey.Survey`), runs the
Blender-free core, and builds Blender data only from the finished result, on the main thread.

From the UI, long work is *modal*: the core runs in a worker thread (the core never touches bpy,
so that is safe), a window-manager timer polls its progress into the progress bar and the status
bar, and Esc sets the cancel flag the core polls between row chunks. A cancelled job returns
before anything is built, so it leaves no partial object, image or results folder. ``execute()``
(scripts, ``--background``) runs the same job synchronously. Across modal ticks only names and
plain Python values are kept, never Blender data pointers, so an undo during a job is harmless.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import replace
from pathlib import Path

import bpy
import numpy as np

from ..core.errors import InputError
from . import mesh_data, node_groups
from ..core.preview import linear_to_srgb
from .jobs import Job, JobOperator, _cancelled
from .survey_data import SETTINGS, parse_edges_deg


# Names of the Blender data the operators create (reused by name on every run).
NORMAL_ATTRIBUTE = mesh_data.NORMAL_ATTRIBUTE  # the same name as normals read from a file
NORMAL_COLOUR_ATTRIBUTE = "sbrdf_normal_colour"
LABEL_IMAGE_PREFIX = "SBRDF labels "
LABEL_TEXTURE_NODE = "SBRDF Labels"
LABEL_EMISSION_NODE = "SBRDF Label Colour"
LABEL_MIX_NODE = "SBRDF Label Mix"
REPORT_TEXT = "Spectral BRDF report"
DEFAULT_RESULTS = "//spectral_brdf_results"
# Label maps larger than this (long side, pixels) are shown decimated (nearest neighbour).
LABEL_IMAGE_MAX_PX = 4096


def poll_survey(cls, context) -> bool:
    """poll() of the operators that need an imported survey (explains itself when not)."""
    props = getattr(context.scene, "spectral_brdf", None)
    if props is None or not props.survey_path:
        cls.poll_message_set("Import a survey (or load the demo) first")
        return False
    return True


def poll_results(cls, context) -> bool:
    """poll() of the operators that need a results folder (explains itself when not)."""
    props = getattr(context.scene, "spectral_brdf", None)
    if props is None or not props.results_dir:
        cls.poll_message_set("Measure the BRDFs first")
        return False
    return True


# --------------------------------------------------------------------------------------------
# The scene's survey: survey.toml plus the panel's edits


def scene_settings(context):
    return context.scene.spectral_brdf


def _same_float32(ui_value: float, core_value) -> bool:
    """True if a 32-bit Blender float property holds ``core_value`` (then keep the exact one)."""
    return core_value is not None and np.float32(ui_value) == np.float32(core_value)


def _ui_path(value: str, base: Path) -> Path:
    path = Path(bpy.path.abspath(value)) if value else Path()
    if value and not path.is_absolute():
        path = base / path
    return path


def _material_from_ui(survey, item, label: int, original):
    """A core Material from one row of the panel's material list."""
    from ..core.io.survey import Material, Reference, slug

    where = f"material '{item.name}'"
    if not slug(item.name):
        raise InputError(SETTINGS, f"{where}: the name needs at least one letter or digit")
    base = survey.path.parent
    kind = item.reference_kind
    if kind == "LIBRARY":
        lib = _ui_path(item.library_path, base)
        if not item.library_path or not lib.is_file():
            raise InputError(lib if item.library_path else SETTINGS,
                             f"{where}: the spectral library file does not exist")
        if not item.spectrum:
            raise InputError(lib, f"{where}: no spectrum name given")
        ref = Reference("library", library=lib, spectrum=item.spectrum)
    elif kind == "CSV":
        csv = _ui_path(item.csv_path, base)
        if not item.csv_path or not csv.is_file():
            raise InputError(csv if item.csv_path else SETTINGS,
                             f"{where}: the reference CSV file does not exist")
        ref = Reference("csv", csv=csv)
    else:
        names = [s.name for s in survey.swaths]
        if item.swath not in names:
            raise InputError(survey.path, f"{where}: reference swath '{item.swath}' is not a "
                             f"swath of this survey (swaths: {', '.join(names)})")
        ref = Reference("swath", swath=item.swath, row=int(item.row), col=int(item.col),
                        radius_px=int(item.radius_px))
    threshold = float(item.threshold_rad)
    if original is not None and _same_float32(threshold, original.threshold_rad):
        threshold = original.threshold_rad
    colour = tuple(float(c) for c in item.display_color)
    return Material(name=item.name, label=label, threshold_rad=threshold, reference=ref,
                    display_color=colour)


def scene_survey(context):
    """The scene's survey as the core sees it: ``survey.toml`` with the panel's edits applied.

    The panel's material list (names, thresholds, references, colours, in list order) replaces
    the file's materials; band range, BRDF grid, k and report band replace ``[brdf]``. Values
    a 32-bit Blender property holds exactly as the file's are taken from the file, so an
    unedited scene runs exactly the survey on disk.

    Raises
    ------
    InputError
        No survey imported, the survey file is invalid, or a panel value is.
    """
    from ..core.io.survey import load_survey

    props = scene_settings(context)
    if not props.survey_path:
        raise InputError(SETTINGS, "no survey: import a survey.toml (or load the demo) first")
    survey = load_survey(bpy.path.abspath(props.survey_path))
    by_name = {m.name: m for m in survey.materials}
    if len(props.materials):
        materials = tuple(_material_from_ui(survey, item, i + 1, by_name.get(item.name))
                          for i, item in enumerate(props.materials))
    else:
        materials = survey.materials
    seen: dict[str, str] = {}
    for m in materials:
        other = seen.setdefault(m.slug, m.name)
        if other != m.name:
            raise InputError(SETTINGS, f"materials '{other}' and '{m.name}' share the folder "
                             f"name '{m.slug}'; rename one")
    if len(materials) > 255:
        raise InputError(SETTINGS, f"{len(materials)} materials: label rasters hold at most 255")
    brdf = survey.brdf
    lo, hi = float(props.band_min_nm), float(props.band_max_nm)
    if brdf.band_range_nm is not None:
        if _same_float32(lo, brdf.band_range_nm[0]):
            lo = brdf.band_range_nm[0]
        if _same_float32(hi, brdf.band_range_nm[1]):
            hi = brdf.band_range_nm[1]
    if not 0.0 < lo < hi:
        raise InputError(SETTINGS, f"band range {lo:g}-{hi:g} nm must be two increasing "
                         "positive wavelengths")
    edges = parse_edges_deg(props.theta_i_edges_deg)
    report_nm = float(props.report_band_nm)
    if _same_float32(report_nm, brdf.report_band_nm):
        report_nm = brdf.report_band_nm
    brdf = replace(brdf, band_range_nm=(lo, hi), theta_i_edges_deg=edges,
                   theta_o_bins=int(props.theta_o_bins), phi_o_bins=int(props.phi_o_bins),
                   knn=int(props.knn), report_band_nm=report_nm)
    radiometry = replace(survey.radiometry, sky=str(props.sky).lower())
    return replace(survey, materials=materials, brdf=brdf, radiometry=radiometry)


def import_survey(filepath) -> None:
    """Run the importer (``spectral_brdf.import_survey``) on a survey file.

    The importer reports a user's mistake as an error, which ``bpy.ops`` raises as a
    RuntimeError; that becomes an InputError here. A Python traceback inside the importer is a
    bug and propagates.
    """
    try:
        bpy.ops.spectral_brdf.import_survey(filepath=str(filepath))
    except RuntimeError as exc:
        message = str(exc).strip()
        if "Traceback" in message:
            raise
        if message.startswith("Error: "):
            message = message[len("Error: "):]
        raise InputError(None, message) from None


def objects_of_kind(scene, kind: str) -> list:
    return [ob for ob in scene.objects if ob.spectral_brdf.kind == kind]


def swath_objects(scene, swath_name: str, swath_path=None) -> list:
    """The scene's swath planes showing a survey swath (by survey name, else by file)."""
    out = []
    for ob in objects_of_kind(scene, "SWATH"):
        tag = ob.spectral_brdf
        if tag.name_in_survey == swath_name:
            out.append(ob)
        elif not tag.name_in_survey and swath_path is not None and tag.source_path and \
                os.path.abspath(bpy.path.abspath(tag.source_path)) == os.path.abspath(swath_path):
            out.append(ob)
    return out


def point_cloud_object(context):
    """The point cloud to work on: the active object if it is one, else the scene's first."""
    active = context.active_object
    if active is not None and active.spectral_brdf.kind == "POINT_CLOUD" and active.type == "MESH":
        return active
    for ob in objects_of_kind(context.scene, "POINT_CLOUD"):
        if ob.type == "MESH":
            return ob
    return None


# --------------------------------------------------------------------------------------------
# Numpy <-> Blender data


def label_palette(props) -> np.ndarray:
    """(M + 1, 4) RGBA in 0-1, sRGB: index 0 (no material) transparent, k the k-th colour."""
    rgb = np.array([tuple(m.display_color) for m in props.materials],
                   dtype=np.float64).reshape(-1, 3)
    pal = np.zeros((rgb.shape[0] + 1, 4), dtype=np.float32)
    pal[1:, :3] = linear_to_srgb(rgb)
    pal[1:, 3] = 1.0
    return pal


def write_label_image(name: str, labels: np.ndarray, palette: np.ndarray,
                      max_px: int = LABEL_IMAGE_MAX_PX):
    """A packed 8-bit image of a label raster in its material colours (replaces ``name``).

    Row 0 of the raster (north) is the top of the image, as the swath is seen in a map.
    Rasters larger than ``max_px`` on a side are decimated (nearest neighbour).
    """
    labels = np.asarray(labels)
    step = max(1, int(math.ceil(max(labels.shape) / float(max_px))))
    view = labels[::step, ::step]
    top = int(view.max(initial=0))
    if top >= palette.shape[0]:  # labels beyond the material list: transparent
        palette = np.vstack([palette, np.zeros((top + 1 - palette.shape[0], 4), np.float32)])
    lut8 = np.rint(np.clip(palette, 0.0, 1.0) * 255.0).astype(np.uint8)
    old = bpy.data.images.get(name)
    if old is not None:
        bpy.data.images.remove(old)
    img = mesh_data.packed_image(name, lut8[view])
    img["spectral_brdf_decimation"] = step
    img.use_fake_user = True  # kept in a saved .blend even where no swath plane shows it
    return img


def _material_for_swath(ob):
    mat = ob.active_material
    if mat is None:
        mat = bpy.data.materials.get(f"SBRDF swath {ob.name}") or \
            bpy.data.materials.new(f"SBRDF swath {ob.name}")
        if ob.data.materials:
            ob.material_slots[ob.active_material_index].material = mat
        else:
            ob.data.materials.append(mat)
    node_groups.material_nodes(mat)
    return mat


def show_labels_on_object(ob, image) -> None:
    """Overlay a label image on a swath plane's material (idempotent).

    Surface = Mix Shader(factor = label alpha, the existing surface, Emission(label colour)):
    pixels without a material keep the swath preview; the nodes are found by name on re-runs.
    The label texture uses the same texture coordinates as an existing image texture (the
    preview) if there is one, else the default UV map.
    """
    mat = _material_for_swath(ob)
    nt = mat.node_tree
    nodes, links = nt.nodes, nt.links
    tex = nodes.get(LABEL_TEXTURE_NODE)
    if tex is None:
        tex = nodes.new("ShaderNodeTexImage")
        tex.name = tex.label = LABEL_TEXTURE_NODE
    tex.image = image
    tex.interpolation = "Closest"
    tex.extension = "CLIP"
    if not tex.inputs["Vector"].is_linked:
        for other in nodes:
            if other is not tex and other.bl_idname == "ShaderNodeTexImage" and \
                    other.inputs["Vector"].is_linked:
                links.new(other.inputs["Vector"].links[0].from_socket, tex.inputs["Vector"])
                break
    if nodes.get(LABEL_MIX_NODE) is not None:
        return
    out = nt.get_output_node("ALL")
    if out is None:
        out = nodes.new("ShaderNodeOutputMaterial")
    emission = nodes.new("ShaderNodeEmission")
    emission.name = emission.label = LABEL_EMISSION_NODE
    mix = nodes.new("ShaderNodeMixShader")
    mix.name = mix.label = LABEL_MIX_NODE
    surface = out.inputs["Surface"]
    previous = surface.links[0].from_socket if surface.is_linked else None
    links.new(tex.outputs["Color"], emission.inputs["Color"])
    links.new(tex.outputs["Alpha"], mix.inputs[0])
    if previous is not None:
        links.new(previous, mix.inputs[1])
    links.new(emission.outputs[0], mix.inputs[2])
    links.new(mix.outputs[0], surface)
    x, y = out.location
    tex.location = (x - 700, y - 300)
    emission.location = (x - 400, y - 300)
    mix.location = (x - 200, y)
    out.location = (x + 100, y)


def show_label_maps(context, survey, labels_by_swath: dict) -> list[str]:
    """Label images for every swath, overlaid on the swath planes; returns the image names."""
    props = scene_settings(context)
    palette = label_palette(props)
    names = []
    for swath in survey.swaths:
        labels = labels_by_swath.get(swath.name)
        if labels is None:
            continue
        img = write_label_image(LABEL_IMAGE_PREFIX + swath.name, labels, palette)
        names.append(img.name)
        for ob in swath_objects(context.scene, swath.name, swath.path):
            show_labels_on_object(ob, img)
    return names


def _tag_redraw(context) -> None:
    screen = getattr(context, "screen", None)
    if screen is None:
        return
    for area in screen.areas:
        area.tag_redraw()


# --------------------------------------------------------------------------------------------
# Segmentation


def segment_job(context):
    """(Job, finish) of the *segment* operator, inputs read from the scene now."""
    from ..core.pipeline import segment_survey

    survey = scene_survey(context)

    def work(progress, cancel):
        return segment_survey(survey, progress=progress, cancel=cancel)

    def finish(ctx, results):
        props = scene_settings(ctx)
        if [m.name for m in props.materials] != [m.name for m in survey.materials] and \
                len(props.materials):
            raise InputError(SETTINGS, "the material list changed while segmenting; run again")
        totals = np.zeros(len(survey.materials), dtype=np.int64)
        for res in results.values():
            totals += np.asarray(res.counts, dtype=np.int64)
        for item, n in zip(props.materials, totals):
            item.samples_segmented = int(n)
        show_label_maps(ctx, survey, {name: res.labels for name, res in results.items()})
        _tag_redraw(ctx)
        return totals

    return Job(work, "Segmenting"), finish


class SPECTRAL_BRDF_OT_segment(JobOperator, bpy.types.Operator):
    """Classify every swath pixel with the Spectral Angle Mapper against the material list.

    Shows each swath's label map on its plane (image "SBRDF labels <swath>") and writes the
    labelled pixel counts (Table 1, "Segmented") into the material list. Esc cancels
    """

    bl_idname = "spectral_brdf.segment"
    bl_description = ("Classify every swath pixel against the material list (Spectral Angle "
                      "Mapper), show the label maps on the swath planes and write the pixel "
                      "counts into the list. Esc cancels")
    bl_label = "Segment Swaths"
    bl_options = {"REGISTER", "UNDO"}
    job_kind = "segment"
    busy_message = "Segmentation is already running"

    @classmethod
    def poll(cls, context):
        return poll_survey(cls, context) and cls.poll_idle()

    def make_job(self, context):
        job, finish = segment_job(context)

        def done(ctx, totals):
            self.report({"INFO"}, f"Segmented: {int(totals.sum()):,} pixels labelled with "
                                  f"{int(np.count_nonzero(totals))} of {totals.size} materials")
            return {"FINISHED"}

        return job, lambda ctx, res: done(ctx, finish(ctx, res))


# --------------------------------------------------------------------------------------------
# Normals of the point cloud


def normals_job(context, k: int = 0, chunk_points: int = 65536):
    """(Job, finish) of *compute_normals* on the scene's point cloud object."""
    from ..core import normals as normals_mod

    ob = point_cloud_object(context)
    if ob is None:
        raise InputError(SETTINGS, "no point cloud: import a survey or a point cloud first")
    k = int(k) or int(scene_settings(context).knn)
    points = mesh_data.vertex_positions(ob.data).astype(np.float64)
    if points.shape[0] < 3:
        raise InputError(ob.spectral_brdf.source_path or ob.name,
                         f"the point cloud has {points.shape[0]} points; normals need at least 3")
    name = ob.name
    colour_view = bool(scene_settings(context).show_normals_colour)

    def work(progress, cancel):
        progress(0.0, "indexing the point cloud")
        index = normals_mod.build_neighbour_index(points)
        out = np.empty((points.shape[0], 3), dtype=np.float32)
        n = points.shape[0]
        for start in range(0, n, chunk_points):
            if cancel():
                raise _cancelled()("cancelled")
            stop = min(start + chunk_points, n)
            out[start:stop] = normals_mod.estimate_normals(index, points[start:stop], k=k)
            progress(stop / n, f"normals {stop:,} / {n:,}")
        return out

    def finish(ctx, normals):
        target = bpy.data.objects.get(name)
        if target is None or target.type != "MESH" or len(target.data.vertices) != normals.shape[0]:
            raise InputError(name, "the point cloud changed while its normals were computed; "
                             "run again")
        apply_normals(target, normals, colour_view)
        _tag_redraw(ctx)
        return normals

    return Job(work, "Normals"), finish


def apply_normals(ob, normals: np.ndarray, colour_view: bool) -> None:
    """Write the normal attribute and the "normal as colour" attribute; optionally show it."""
    mesh = ob.data
    mesh_data.set_point_attribute(mesh, NORMAL_ATTRIBUTE, normals, "FLOAT_VECTOR")
    rgba = np.ones((normals.shape[0], 4), dtype=np.float32)
    rgba[:, :3] = np.nan_to_num(0.5 * (normals + 1.0), nan=0.5)
    mesh_data.set_point_attribute(mesh, NORMAL_COLOUR_ATTRIBUTE, rgba, "FLOAT_COLOR")
    mesh.update()
    set_normal_colour_view(ob, colour_view)


def set_normal_colour_view(ob, enabled: bool) -> None:
    """Show the points coloured by normal (or back by their own colour).

    Sets the mesh's active and render colour attribute, and points the Attribute nodes of the
    object's materials that read a colour attribute at the chosen one.
    """
    mesh = ob.data
    colours = [a.name for a in mesh.color_attributes]
    if NORMAL_COLOUR_ATTRIBUTE not in colours:
        return
    others = [c for c in colours if c != NORMAL_COLOUR_ATTRIBUTE]
    if enabled:
        chosen = NORMAL_COLOUR_ATTRIBUTE
    elif others:
        chosen = others[0]
    else:
        chosen = None
    if chosen is not None:
        mesh.color_attributes.active_color_name = chosen
        mesh.color_attributes.render_color_index = colours.index(chosen)
    materials = [s.material for s in ob.material_slots if s.material is not None]
    for mod in ob.modifiers:
        group = getattr(mod, "node_group", None)
        if group is None:
            continue
        for node in group.nodes:
            mat = getattr(node, "material", None)
            if mat is None and "Material" in getattr(node, "inputs", {}):
                mat = getattr(node.inputs["Material"], "default_value", None)
            if mat is not None and mat not in materials:
                materials.append(mat)
    for mat in materials:
        if mat.node_tree is None:
            continue
        for node in mat.node_tree.nodes:
            if node.bl_idname == "ShaderNodeAttribute" and node.attribute_name in colours \
                    and chosen is not None:
                node.attribute_name = chosen
            elif node.bl_idname == "ShaderNodeVertexColor" and node.layer_name in colours \
                    and chosen is not None:
                node.layer_name = chosen


def show_normal_colours_in_scene(scene, enabled: bool) -> list[str]:
    """:func:`set_normal_colour_view` on every point cloud of ``scene`` that has normals.

    What the *Colour by normal* checkbox does when it changes. Returns the objects' names.
    """
    done = []
    for ob in objects_of_kind(scene, "POINT_CLOUD"):
        if ob.type == "MESH" and NORMAL_COLOUR_ATTRIBUTE in ob.data.color_attributes:
            set_normal_colour_view(ob, enabled)
            done.append(ob.name)
    return done


class SPECTRAL_BRDF_OT_compute_normals(JobOperator, bpy.types.Operator):
    """Estimate a normal per point of the point cloud (kNN PCA, oriented up).

    Writes the point attributes "normal_est" (FLOAT_VECTOR, object space) and
    "sbrdf_normal_colour" (normal mapped to RGB); with "Colour by normal" the points show it.
    Esc cancels
    """

    bl_idname = "spectral_brdf.compute_normals"
    bl_description = ("Estimate a normal per point of the point cloud (kNN PCA, oriented up) "
                      "into its 'normal_est' attribute, with a 'normal as colour' view. "
                      "Esc cancels")
    bl_label = "Compute Normals"
    bl_options = {"REGISTER", "UNDO"}
    job_kind = "normals"
    busy_message = "Normals are already being computed"

    k: bpy.props.IntProperty(name="Neighbours (k)", default=0, min=0, max=500,
                             description="Neighbours per normal; 0 uses the Geometry panel's k")

    @classmethod
    def poll(cls, context):
        if getattr(context.scene, "spectral_brdf", None) is None or \
                point_cloud_object(context) is None:
            cls.poll_message_set("Import a survey or a point cloud first")
            return False
        return cls.poll_idle()

    def make_job(self, context):
        job, finish = normals_job(context, self.k)

        def done(ctx, normals):
            finish(ctx, normals)
            self.report({"INFO"}, f"Normals of {normals.shape[0]:,} points written to "
                                  f"'{NORMAL_ATTRIBUTE}'")
            return {"FINISHED"}

        return job, done


class SPECTRAL_BRDF_OT_show_normal_colours(bpy.types.Operator):
    """Colour the point cloud by its estimated normals, or back by its own colours"""

    bl_idname = "spectral_brdf.show_normal_colours"
    bl_label = "Colour by Normal"
    bl_options = {"REGISTER", "UNDO"}

    enable: bpy.props.BoolProperty(name="Enable", default=True)

    @classmethod
    def poll(cls, context):
        ob = point_cloud_object(context)
        if ob is None or NORMAL_COLOUR_ATTRIBUTE not in ob.data.attributes:
            cls.poll_message_set("Compute the normals first")
            return False
        return True

    def execute(self, context):
        # The checkbox's update callback recolours every point cloud with normals.
        scene_settings(context).show_normals_colour = self.enable
        _tag_redraw(context)
        return {"FINISHED"}


# --------------------------------------------------------------------------------------------
# The BRDF measurement (the whole pipeline)


def default_results_dir(survey_name: str = "survey") -> str:
    """``//spectral_brdf_results`` next to a saved .blend, else a folder in the temp folder."""
    from ..core.io.survey import slug

    if bpy.data.filepath:
        return bpy.path.abspath(DEFAULT_RESULTS)
    return os.path.join(tempfile.gettempdir(), "spectral_brdf_results",
                        slug(survey_name) or "survey")


def _load_result_image(name: str, path: Path, pack: bool):
    img = mesh_data.file_image(name, path, pack)
    img.use_fake_user = True  # viewed in the Image Editor only: keep it in a saved .blend
    return img


def result_image_names(slug_name: str) -> dict[str, str]:
    return {"coverage": f"SBRDF {slug_name} coverage", "brdf_band": f"SBRDF {slug_name} brdf_band"}


def attach_results(context, out_dir, survey=None, pack_images: bool = False) -> dict:
    """Show a results folder in the scene: summary, counts, figures, label maps.

    Stores ``results_dir`` and ``summary_json``; writes each material's ``samples_segmented``
    and ``samples_used``; loads every material's coverage.png and brdf_band.png as images
    (reused by name); shows the label rasters on the swath planes when ``survey`` is given.

    Returns
    -------
    dict
        The summary (as read back from summary.json).
    """
    from ..core import results as results_mod
    from ..core.io.cube import open_cube
    from ..core.io.survey import slug

    out = Path(out_dir)
    summary = results_mod.read_summary(out)
    props = scene_settings(context)
    props.results_dir = str(out)
    props.summary_json = (out / results_mod.SUMMARY_NAME).read_text(encoding="utf-8")
    items = {item.name: item for item in props.materials}
    for entry in summary.get("materials", []):
        item = items.get(entry.get("name"))
        if item is not None:
            item.samples_segmented = int(entry.get("samples_segmented") or 0)
            item.samples_used = int(entry.get("samples_used") or 0)
        names = result_image_names(entry["slug"])
        folder = out / results_mod.MATERIALS_DIR / entry["slug"]
        for key, filename in (("coverage", results_mod.COVERAGE_PNG),
                              ("brdf_band", results_mod.BRDF_BAND_PNG)):
            if (folder / filename).is_file():
                _load_result_image(names[key], folder / filename, pack_images)
    if survey is not None:
        labels = {}
        for swath in survey.swaths:
            path = out / results_mod.LABELS_DIR / f"{slug(swath.name)}_labels.hdr"
            if path.is_file():
                with open_cube(path) as cube:
                    raster = np.nan_to_num(cube.read_all()[..., 0])
                labels[swath.name] = raster.astype(np.uint8)
        show_label_maps(context, survey, labels)
    return summary


def blender_scheduler(context):
    """The scheduler of *Measure BRDFs* from the add-on's preferences (threads by default).

    A Dask scheduler address without dask.distributed in Blender's Python (the extension
    does not bundle it) falls back to threads, said on the console; a malformed address is
    an InputError naming the preference."""
    from ..blender_properties import scheduler_text
    from ..core import scheduler as sched

    spec = sched.parse_scheduler(scheduler_text(context),
                                 source="Preferences > Add-ons > Spectral BRDF > Run on")
    if spec.needs_dask:
        try:
            sched.check_available(spec)
        except sched.SchedulerError:
            print(f"spectral_brdf: {spec}: dask.distributed is not installed in Blender's "
                  "Python; the blocks run on threads")
            spec = sched.parse_scheduler("threads")
    return spec


def brdf_job(context, directory: str = "", overwrite: bool = True, pack_images: bool = False,
             add: bool = False):
    """(Job, finish) of *compute_brdf*: ``run_survey`` into the results folder.

    ``add`` (*Add to results*): the run goes into a temporary folder beside the results folder
    (the scene's, when ``directory`` is empty) and is merged with it
    (``core.merge.merge_results``), which then replaces it atomically; with no results
    folder there yet, a plain run. A results folder without ``state/`` is refused at once.
    """
    from ..core.pipeline import run_survey

    survey = scene_survey(context)
    if directory.startswith("//") and not bpy.data.filepath:
        raise InputError(directory, "a folder relative to the .blend needs a saved .blend; "
                         "save it first or choose an absolute folder")
    scheduler = blender_scheduler(context)
    props = scene_settings(context)
    if directory:
        out = bpy.path.abspath(directory)
    elif add and props.results_dir:
        out = bpy.path.abspath(props.results_dir)
    else:
        out = default_results_dir(survey.name)
    out = os.path.abspath(out)
    add = bool(add) and os.path.isfile(os.path.join(out, "summary.json"))
    if add:
        from ..core.partials import read_state
        from ..core.results import check_results_layout

        check_results_layout(out)
        read_state(out)  # a --lean folder cannot take a run: say so before running

    def work(progress, cancel):
        if not add:
            return run_survey(survey, out, overwrite=overwrite, progress=progress, cancel=cancel,
                              scheduler=scheduler)
        from ..core.folders import scratch_folder
        from ..core.merge import merge_results

        # ".<DIR>.partial-" scratch: removed by the next run if this process is killed
        with scratch_folder(os.path.dirname(out), f".{os.path.basename(out)}.partial-add-") as tmp:
            run_survey(survey, os.path.join(tmp, "run"), progress=lambda f, m: progress(
                0.8 * f, m), cancel=cancel, scheduler=scheduler)
            if cancel():
                from ..core.pipeline import Cancelled
                raise Cancelled("cancelled")
            return merge_results([out, os.path.join(tmp, "run")], out, overwrite=True,
                                 progress=lambda f, m: progress(0.8 + 0.2 * f, f"adding: {m}"))

    def finish(ctx, _summary):
        summary = attach_results(ctx, out, survey, pack_images=pack_images)
        _tag_redraw(ctx)
        return summary

    return Job(work, "Measuring BRDFs"), finish, out


class SPECTRAL_BRDF_OT_compute_brdf(JobOperator, bpy.types.Operator):
    """Run the whole pipeline on the scene's survey and write a results folder.

    Stores the folder and its summary in the scene, writes the sample counts into the material
    list, loads every material's coverage.png and brdf_band.png as images ("SBRDF <material>
    coverage" / "brdf_band", for the Image Editor) and shows the label maps. Esc cancels; a
    cancelled run writes nothing
    """

    bl_idname = "spectral_brdf.compute_brdf"
    bl_description = ("Run the whole pipeline on the scene's survey into a results folder, "
                      "then load its summary, sample counts, figures and label maps. Esc "
                      "cancels; a cancelled run writes nothing")
    bl_label = "Measure BRDFs"
    bl_options = {"REGISTER", "UNDO"}
    job_kind = "brdf"
    busy_message = "The BRDF measurement is already running"

    directory: bpy.props.StringProperty(
        name="Results folder", subtype="DIR_PATH", default="",
        description="Where to write the results; empty: //spectral_brdf_results next to the "
                    ".blend, or a temporary folder for an unsaved file")
    overwrite: bpy.props.BoolProperty(
        name="Overwrite", default=True,
        description="Replace an existing results folder (only ever a results folder)")
    pack_images: bpy.props.BoolProperty(
        name="Pack images", default=False,
        description="Pack the figures into the .blend instead of linking the PNG files")
    add_to_results: bpy.props.BoolProperty(
        name="Add to results", default=False, options={"SKIP_SAVE"},
        description="Add this run to the results folder (a campaign merge) instead of "
                    "replacing it; also on when the scene's Add to results is")

    @classmethod
    def poll(cls, context):
        return poll_survey(cls, context) and cls.poll_idle()

    def make_job(self, context):
        add = self.add_to_results or scene_settings(context).add_to_results
        job, finish, out = brdf_job(context, self.directory, self.overwrite, self.pack_images,
                                    add=add)

        def done(ctx, summary):
            summary = finish(ctx, summary)
            used = sum(int(m.get("samples_used") or 0) for m in summary.get("materials", []))
            self.report({"INFO"}, f"BRDFs of {len(summary.get('materials', []))} materials "
                                  f"({used:,} samples) written to {out}")
            return {"FINISHED"}

        return job, done


# --------------------------------------------------------------------------------------------
# Candidate materials (automatic mode)


CANDIDATE_COLOURS = ((0.90, 0.10, 0.10), (0.10, 0.60, 0.90), (0.95, 0.75, 0.10),
                     (0.20, 0.75, 0.25), (0.65, 0.25, 0.85), (0.95, 0.45, 0.10),
                     (0.10, 0.85, 0.80), (0.85, 0.30, 0.60))


def propose_candidates(context, swath_name: str = "", count: int = 0, angle_rad: float = 0.1,
                       seed: int = 0) -> tuple[str, list]:
    """``core.sam.propose_materials`` on one swath of the scene's survey (band range applied).

    Returns ``(swath name, candidates)``.
    """
    from ..core.io.cube import open_cube
    from ..core.bands import swath_bands
    from ..core.pipeline import swath_radiometries
    from ..core.sam import propose_materials

    survey = scene_survey(context)
    names = [s.name for s in survey.swaths]
    if not swath_name:
        active = context.active_object
        if active is not None and active.spectral_brdf.kind == "SWATH" and \
                active.spectral_brdf.name_in_survey in names:
            swath_name = active.spectral_brdf.name_in_survey
        else:
            swath_name = names[0]
    if swath_name not in names:
        raise InputError(survey.path, f"swath '{swath_name}' is not a swath of this survey "
                         f"(swaths: {', '.join(names)})")
    swath = survey.swath(swath_name)
    n_max = int(count) or int(scene_settings(context).auto_candidates)
    with open_cube(swath.path) as cube:
        band_idx, _, _ = swath_bands(survey, swath, cube)
        rad = swath_radiometries(survey, {swath.name: cube}, band_idx)[swath.name]
        found = propose_materials(cube, bands=band_idx, n_max=n_max, angle_rad=angle_rad,
                                  seed=seed, source=f"{survey.path}: swath '{swath_name}'",
                                  transform=rad.reflectance if rad.is_radiance else None)
    return swath_name, found


class SPECTRAL_BRDF_OT_propose_materials(bpy.types.Operator):
    """Propose materials by clustering a swath's spectra (spherical k-means on angles).

    Adds one material per cluster, referenced by its most typical pixel (a swath reference)
    with 1.5 times the cluster's 95th-percentile angle as threshold
    (``core.sam.candidate_threshold_rad``)
    """

    bl_idname = "spectral_brdf.propose_materials"
    bl_description = ("Propose materials by clustering a swath's spectra; each becomes a "
                      "swath-pixel reference with a threshold from its cluster's spread")
    bl_label = "Propose Materials"
    bl_options = {"REGISTER", "UNDO"}

    swath: bpy.props.StringProperty(name="Swath", default="",
                                    description="Swath to cluster; empty: the active swath "
                                                "object, else the first swath")
    count: bpy.props.IntProperty(name="Candidates", default=0, min=0, max=32,
                                 description="Most materials proposed; 0 uses the panel's value")
    angle_rad: bpy.props.FloatProperty(name="Merge angle", subtype="ANGLE", default=0.1,
                                       min=1e-3, max=math.pi / 2,
                                       description="Clusters closer than this are merged")
    replace_list: bpy.props.BoolProperty(name="Replace list", default=False,
                                         description="Replace the material list instead of "
                                                     "appending to it")

    @classmethod
    def poll(cls, context):
        return poll_survey(cls, context)

    def execute(self, context):
        try:
            swath_name, found = propose_candidates(context, self.swath, self.count, self.angle_rad)
        except InputError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        from ..core.sam import candidate_threshold_rad

        props = scene_settings(context)
        if self.replace_list:
            props.materials.clear()
        taken = {m.name for m in props.materials}
        for i, cand in enumerate(found):
            n = 1
            while f"candidate {n}" in taken:
                n += 1
            item = props.materials.add()
            item.name = f"candidate {n}"
            taken.add(item.name)
            item.display_color = CANDIDATE_COLOURS[i % len(CANDIDATE_COLOURS)]
            item.threshold_rad = candidate_threshold_rad(cand)
            item.reference_kind = "SWATH"
            item.swath = swath_name
            item.row, item.col, item.radius_px = int(cand.row), int(cand.col), 1
        props.active_material_index = max(0, len(props.materials) - 1)
        self.report({"INFO"}, f"{len(found)} candidate materials from {swath_name}")
        return {"FINISHED"}


# --------------------------------------------------------------------------------------------
# The report


class SPECTRAL_BRDF_OT_open_report(bpy.types.Operator):
    """Open the last run's report.md: in Blender's Text Editor, or in the system's viewer"""

    bl_idname = "spectral_brdf.open_report"
    bl_label = "Open Report"
    bl_options = {"REGISTER", "UNDO"}  # makes or replaces the text datablock

    external: bpy.props.BoolProperty(name="External", default=False,
                                     description="Open with the system's application instead")

    @classmethod
    def poll(cls, context):
        return poll_results(cls, context)

    def execute(self, context):
        from ..core.results import REPORT_NAME

        folder = bpy.path.abspath(scene_settings(context).results_dir)
        path = os.path.join(folder, REPORT_NAME)
        if not os.path.isfile(path):
            self.report({"ERROR"}, f"{path}: the report does not exist (run Measure BRDFs again)")
            return {"CANCELLED"}
        if self.external:
            bpy.ops.wm.path_open(filepath=path)
            return {"FINISHED"}
        text = bpy.data.texts.get(REPORT_TEXT) or bpy.data.texts.new(REPORT_TEXT)
        text.clear()
        with open(path, encoding="utf-8") as fh:
            text.write(fh.read())
        screen = getattr(context, "screen", None)
        for area in (screen.areas if screen is not None else ()):
            if area.type == "TEXT_EDITOR":
                area.spaces.active.text = text
                break
        self.report({"INFO"}, f"Report loaded into the text '{REPORT_TEXT}'")
        return {"FINISHED"}


# --------------------------------------------------------------------------------------------
# The material list


class SPECTRAL_BRDF_OT_material_add(bpy.types.Operator):
    """Add a material to the list (set its reference, then segment)"""

    bl_idname = "spectral_brdf.material_add"
    bl_label = "Add Material"
    bl_options = {"REGISTER", "UNDO"}

    name: bpy.props.StringProperty(name="Name", default="material")

    @classmethod
    def poll(cls, context):
        if getattr(context.scene, "spectral_brdf", None) is None:
            cls.poll_message_set("The Spectral BRDF scene settings are missing")
            return False
        return True

    def execute(self, context):
        props = scene_settings(context)
        taken = {m.name for m in props.materials}
        name, n = self.name or "material", 1
        while name in taken:
            n += 1
            name = f"{self.name or 'material'} {n}"
        item = props.materials.add()
        item.name = name
        props.active_material_index = len(props.materials) - 1
        return {"FINISHED"}


class SPECTRAL_BRDF_OT_material_remove(bpy.types.Operator):
    """Remove the active material from the list"""

    bl_idname = "spectral_brdf.material_remove"
    bl_label = "Remove Material"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        props = getattr(context.scene, "spectral_brdf", None)
        if props is None or not 0 <= props.active_material_index < len(props.materials):
            cls.poll_message_set("Select a material in the list first")
            return False
        return True

    def execute(self, context):
        props = scene_settings(context)
        props.materials.remove(props.active_material_index)
        props.active_material_index = min(props.active_material_index, len(props.materials) - 1)
        props.active_material_index = max(props.active_material_index, 0)
        return {"FINISHED"}
