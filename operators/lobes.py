# SPDX-License-Identifier: GPL-3.0-or-later
"""The BRDF lobe viewer: ``spectral_brdf.show_lobes`` (docs/BLENDER.md, "Lobe viewer").

For one acquired material, one mesh object per theta_i range holding samples: the hemisphere of
:mod:`..core.lobes` (one vertex per outgoing cell, quads between cells) and two arrows, the
incident direction (orange) and the mirror direction (cyan). The mesh stores every band's BRDF
as a point attribute ``sbrdf_f_<k>`` (and ``sbrdf_f_lum``); the Geometry Nodes modifier
"Spectral BRDF Lobe" places each vertex at its radius, picking the attribute of the band
nearest to its *Band (nm)* input, and colours it (viridis of radius / size, grey where the cell
is empty). Its inputs *Band (nm)*, *Luminance*, *Log* and *Shown Range* are driven by the scene's
``lobe_band_nm``, ``lobe_luminance``, ``lobe_log`` and ``lobe_theta_i_range``: scrubbing them
reshapes the lobes with no recomputation. The drivers have no expression (no Python).

The lobes stand in the local BRDF frame (z = normal, x toward the sun), next to the material's
preview object (else at the 3D cursor), turned about z so that their x axis points toward the
scene sun's azimuth. Everything is reused by name; a re-run replaces the lobes shown before.
"""

from __future__ import annotations

import math

import bpy
import numpy as np

from ..core.errors import InputError
from . import mesh_data, shader_nodes

LOBE_GROUP = "Spectral BRDF Lobe"
LOBE_MODIFIER = "Spectral BRDF Lobe"
LOBE_MATERIAL = "Spectral BRDF Lobe"
LOBE_COLLECTION = "Spectral BRDF Lobes"
LOBE_TAG = "spectral_brdf_lobes"
ATTR_DIRECTION = "sbrdf_dir"
ATTR_BAND = "sbrdf_f_"
ATTR_LUMINANCE = "sbrdf_f_lum"
ATTR_MEASURED = "sbrdf_measured"
ATTR_IS_LOBE = "sbrdf_lobe"
ATTR_ARROW_COLOUR = "sbrdf_arrow_colour"
ATTR_COLOUR = "sbrdf_lobe_colour"
INCIDENT_RGB = (1.0, 0.35, 0.0)
MIRROR_RGB = (0.0, 0.55, 1.0)
#: (input name, socket type, scene property driving it or None)
INPUTS = (("Band (nm)", "NodeSocketFloat", "lobe_band_nm"),
          ("Luminance", "NodeSocketBool", "lobe_luminance"),
          ("Log", "NodeSocketBool", "lobe_log"),
          ("Shown Range", "NodeSocketInt", "lobe_theta_i_range"),
          ("Range", "NodeSocketInt", None),
          ("First Band (nm)", "NodeSocketFloat", None),
          ("Band Step (nm)", "NodeSocketFloat", None),
          ("Bands", "NodeSocketInt", None),
          ("Scale (m sr)", "NodeSocketFloat", None),
          ("Log Floor (1/sr)", "NodeSocketFloat", None),
          ("Log Scale (m)", "NodeSocketFloat", None),
          ("Size (m)", "NodeSocketFloat", None))
_VERSION = 1
_VERSION_KEY = "spectral_brdf_version"
EMPTY_MODES = (("FIT", "Fit, grey", "Empty cells at the fit's value, drawn grey"),
               ("GAP", "Gaps", "Empty cells left out (holes in the lobe)"))


# --------------------------------------------------------------------------------------------
# The node group


def _link(tree, a, b):
    tree.links.new(a, b)


def _feed(tree, socket, value) -> None:
    """Link ``value`` into ``socket`` if it is a socket, else set it; None leaves it."""
    if value is None:
        return
    if isinstance(value, bpy.types.NodeSocket):
        _link(tree, value, socket)
    else:
        socket.default_value = value


def _math(tree, op, a, b=None, loc=(0, 0)):
    n = tree.nodes.new("ShaderNodeMath")
    n.operation = op
    n.location = loc
    for k, v in enumerate((a, b)):
        _feed(tree, n.inputs[k], v)
    return n.outputs[0]


def _switch(tree, kind, switch, false, true, loc=(0, 0)):
    n = tree.nodes.new("GeometryNodeSwitch")
    n.input_type = kind
    n.location = loc
    _link(tree, switch, n.inputs["Switch"])
    _feed(tree, n.inputs["False"], false)
    _feed(tree, n.inputs["True"], true)
    return n.outputs[0]


def _named(tree, name, data_type, loc=(0, 0)):
    n = tree.nodes.new("GeometryNodeInputNamedAttribute")
    n.data_type = data_type
    n.location = loc
    if isinstance(name, bpy.types.NodeSocket):
        _link(tree, name, n.inputs["Name"])
    else:
        n.inputs["Name"].default_value = name
    return n.outputs["Attribute"]


def lobe_node_group() -> bpy.types.GeometryNodeTree:
    """"Spectral BRDF Lobe": radius and colour of the lobe vertices from the band attributes."""
    from ..core.lobes import EMPTY_GREY, viridis_linear

    ng = bpy.data.node_groups.get(LOBE_GROUP)
    if ng is not None and ng.bl_idname != "GeometryNodeTree":
        ng.name = LOBE_GROUP + " (not Spectral BRDF)"
        ng = None
    if ng is not None and ng.get(_VERSION_KEY) == _VERSION:
        return ng
    if ng is None:
        ng = bpy.data.node_groups.new(LOBE_GROUP, "GeometryNodeTree")
    ng.nodes.clear()
    ng.interface.clear()
    ng.is_modifier = True
    ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    for name, socket_type, _prop in INPUTS:
        ng.interface.new_socket(name, in_out="INPUT", socket_type=socket_type)
    ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    t = ng
    gi = t.nodes.new("NodeGroupInput")
    gi.location = (-1400, 0)
    o = gi.outputs
    # band index k = clamp(floor((nm - first) / step + 0.5), 0, bands - 1) -> "sbrdf_f_<k>"
    k = _math(t, "FLOOR", _math(t, "ADD", _math(t, "DIVIDE", _math(
        t, "SUBTRACT", o["Band (nm)"], o["First Band (nm)"], (-1200, 300)), o["Band Step (nm)"],
        (-1050, 300)), 0.5, (-900, 300)), None, (-750, 300))
    k = _math(t, "MINIMUM", _math(t, "MAXIMUM", k, 0.0, (-600, 300)),
              _math(t, "SUBTRACT", o["Bands"], 1.0, (-600, 150)), (-450, 300))
    to_str = t.nodes.new("FunctionNodeValueToString")
    to_str.location = (-300, 300)
    _link(t, k, to_str.inputs["Value"])
    to_str.inputs["Decimals"].default_value = 0
    prefix = t.nodes.new("FunctionNodeInputString")
    prefix.string = ATTR_BAND
    prefix.location = (-300, 420)
    join = t.nodes.new("GeometryNodeStringJoin")
    join.location = (-120, 360)
    # a multi-input socket's order is not the order of linking in every version: check it
    for first, second in ((prefix, to_str), (to_str, prefix)):
        _link(t, first.outputs[0], join.inputs["Strings"])
        _link(t, second.outputs[0], join.inputs["Strings"])
        if [lk.from_node for lk in join.inputs["Strings"].links] == [prefix, to_str]:
            break
        for lk in list(join.inputs["Strings"].links):
            t.links.remove(lk)
    else:  # pragma: no cover
        raise RuntimeError("cannot order the Join Strings inputs")
    name = _switch(t, "STRING", o["Luminance"], join.outputs[0], ATTR_LUMINANCE, (50, 300))
    f = _named(t, name, "FLOAT", (220, 300))
    linear = _math(t, "MULTIPLY", _math(t, "MAXIMUM", f, 0.0, (400, 420)), o["Scale (m sr)"],
                   (550, 420))
    decades = _math(t, "LOGARITHM", _math(t, "DIVIDE", _math(t, "MAXIMUM", f, 1e-30, (400, 250)),
                                          o["Log Floor (1/sr)"], (550, 250)), 10.0, (700, 250))
    log = _math(t, "MULTIPLY", _math(t, "MAXIMUM", decades, 0.0, (850, 250)), o["Log Scale (m)"],
                (1000, 250))
    radius = _switch(t, "FLOAT", o["Log"], linear, log, (1150, 350))
    direction = _named(t, ATTR_DIRECTION, "FLOAT_VECTOR", (1150, 150))
    scale = t.nodes.new("ShaderNodeVectorMath")
    scale.operation = "SCALE"
    scale.location = (1320, 200)
    _link(t, direction, scale.inputs[0])
    _link(t, radius, scale.inputs["Scale"])
    is_lobe = _named(t, ATTR_IS_LOBE, "BOOLEAN", (1320, 0))
    set_pos = t.nodes.new("GeometryNodeSetPosition")
    set_pos.location = (1500, 0)
    _link(t, o["Geometry"], set_pos.inputs["Geometry"])
    _link(t, is_lobe, set_pos.inputs["Selection"])
    _link(t, scale.outputs[0], set_pos.inputs["Position"])
    # colour: viridis of radius / size where measured, grey where empty, the arrows' own
    ramp = t.nodes.new("ShaderNodeValToRGB")
    ramp.location = (1320, -250)
    stops = viridis_linear()
    elements = ramp.color_ramp.elements
    while len(elements) < len(stops):
        elements.new(0.5)
    for e, (pos, rgb) in zip(elements, zip(np.linspace(0.0, 1.0, len(stops)), stops)):
        e.position = float(pos)
        e.color = (*map(float, rgb), 1.0)
    ramp.color_ramp.interpolation = "LINEAR"
    ramp.color_ramp.color_mode = "RGB"
    _link(t, _math(t, "DIVIDE", radius, o["Size (m)"], (1150, -250)), ramp.inputs["Fac"])
    measured = _named(t, ATTR_MEASURED, "BOOLEAN", (1320, -450))
    lobe_colour = _switch(t, "RGBA", measured, (*EMPTY_GREY, 1.0), ramp.outputs["Color"],
                          (1550, -300))
    arrow_colour = _named(t, ATTR_ARROW_COLOUR, "FLOAT_COLOR", (1550, -500))
    colour = _switch(t, "RGBA", is_lobe, arrow_colour, lobe_colour, (1750, -300))
    store = t.nodes.new("GeometryNodeStoreNamedAttribute")
    store.data_type = "FLOAT_COLOR"
    store.domain = "POINT"
    store.location = (1950, 0)
    store.inputs["Name"].default_value = ATTR_COLOUR
    _link(t, set_pos.outputs["Geometry"], store.inputs["Geometry"])
    _link(t, colour, store.inputs["Value"])
    # the theta_i selector: shown when Shown Range < 0 or == Range
    every = t.nodes.new("FunctionNodeCompare")
    every.data_type = "INT"
    every.operation = "LESS_THAN"
    every.location = (1950, -300)
    _link(t, o["Shown Range"], every.inputs[2])
    every.inputs[3].default_value = 0
    this = t.nodes.new("FunctionNodeCompare")
    this.data_type = "INT"
    this.operation = "EQUAL"
    this.location = (1950, -480)
    _link(t, o["Shown Range"], this.inputs[2])
    _link(t, o["Range"], this.inputs[3])
    either = t.nodes.new("FunctionNodeBooleanMath")
    either.operation = "OR"
    either.location = (2150, -380)
    _link(t, every.outputs[0], either.inputs[0])
    _link(t, this.outputs[0], either.inputs[1])
    shown = _switch(t, "GEOMETRY", either.outputs[0], None, store.outputs["Geometry"], (2350, 0))
    go = t.nodes.new("NodeGroupOutput")
    go.location = (2550, 0)
    _link(t, shown, go.inputs[0])
    ng[_VERSION_KEY] = _VERSION
    return ng


def lobe_material() -> bpy.types.Material:
    """The lobes' material: the ``sbrdf_lobe_colour`` attribute, diffuse plus a faint glow
    (readable in any light)."""
    from .node_groups import material_nodes

    mat = bpy.data.materials.get(LOBE_MATERIAL) or bpy.data.materials.new(LOBE_MATERIAL)
    if mat.get(_VERSION_KEY) == _VERSION:
        return mat
    tree = material_nodes(mat)
    nodes, links = tree.nodes, tree.links
    nodes.clear()
    attr = nodes.new("ShaderNodeAttribute")
    attr.attribute_type = "GEOMETRY"
    attr.attribute_name = ATTR_COLOUR
    attr.location = (-500, 0)
    diffuse = nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.location = (-250, 100)
    glow = nodes.new("ShaderNodeEmission")
    glow.inputs["Strength"].default_value = 0.35
    glow.location = (-250, -100)
    add = nodes.new("ShaderNodeAddShader")
    add.location = (0, 0)
    out = nodes.new("ShaderNodeOutputMaterial")
    out.location = (200, 0)
    links.new(attr.outputs["Color"], diffuse.inputs["Color"])
    links.new(attr.outputs["Color"], glow.inputs["Color"])
    links.new(diffuse.outputs[0], add.inputs[0])
    links.new(glow.outputs[0], add.inputs[1])
    links.new(add.outputs[0], out.inputs["Surface"])
    mat.diffuse_color = (0.5, 0.5, 0.5, 1.0)
    mat[_VERSION_KEY] = _VERSION
    return mat


# --------------------------------------------------------------------------------------------
# Meshes


def fill_mesh(mesh, vertices, face_sizes, face_vertices) -> None:
    """Replace a mesh's geometry by these vertices and polygons (foreach_set, no loops)."""
    v = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
    sizes = np.asarray(face_sizes, dtype=np.int32)
    corners = np.ascontiguousarray(face_vertices, dtype=np.int32)
    mesh.clear_geometry()
    mesh.vertices.add(v.shape[0])
    mesh.vertices.foreach_set("co", v.ravel())
    mesh.loops.add(corners.size)
    mesh.loops.foreach_set("vertex_index", corners)
    mesh.polygons.add(sizes.size)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int32)
    mesh.polygons.foreach_set("loop_start", starts)
    if bpy.app.version < (3, 6, 0):  # pragma: no cover (older than the manifest allows)
        mesh.polygons.foreach_set("loop_total", sizes)
    mesh.update(calc_edges=True)


def _lobe_arrays(lobe_set, lobe, size_m: float):
    """Vertices, faces and per-vertex attributes of one lobe object: the hemisphere, then the
    incident and the mirror arrows."""
    from ..core.lobes import arrow_mesh, incident_direction, mirror_direction

    d = lobe_set.directions
    nv = d.shape[0]
    parts = [(d * 0.0, lobe.face_sizes, lobe.face_vertices)]
    colours = [np.zeros((nv, 3))]
    for direction, rgb in ((incident_direction(lobe.theta_i_deg), INCIDENT_RGB),
                           (mirror_direction(lobe.theta_i_deg), MIRROR_RGB)):
        v, fs, fv = arrow_mesh(direction, 1.15 * size_m, 0.012 * size_m)
        parts.append((v, fs, fv))
        colours.append(np.broadcast_to(rgb, v.shape))
    verts, sizes, corners, offset = [], [], [], 0
    for v, fs, fv in parts:
        verts.append(v)
        sizes.append(fs)
        corners.append(fv + offset)
        offset += v.shape[0]
    return np.vstack(verts), np.concatenate(sizes), np.concatenate(corners), np.vstack(colours), nv


def _object(name: str, mesh) -> bpy.types.Object:
    ob = bpy.data.objects.get(name)
    if ob is not None and ob.type != "MESH":
        ob.name = name + " (not Spectral BRDF)"
        ob = None
    if ob is None:
        ob = bpy.data.objects.new(name, mesh)
    else:
        ob.data = mesh
    return ob


def _collection(scene) -> bpy.types.Collection:
    coll = bpy.data.collections.get(LOBE_COLLECTION) or bpy.data.collections.new(LOBE_COLLECTION)
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    return coll


def _drive_input(ob, mod, identifier: str, scene, prop: str) -> None:
    path = f'modifiers["{mod.name}"]["{identifier}"]'
    ob.driver_remove(path)
    driver = ob.driver_add(path).driver
    driver.type = "AVERAGE"
    var = driver.variables.new()
    var.type = "SINGLE_PROP"
    var.targets[0].id_type = "SCENE"
    var.targets[0].id = scene
    var.targets[0].data_path = f"spectral_brdf.{prop}"


def lobe_object_name(material: str, lo_deg: float, hi_deg: float) -> str:
    return f"SBRDF Lobe {material} {lo_deg:g}-{hi_deg:g}°"


def remove_lobes() -> int:
    """Delete every lobe object (and its mesh) made before; the number removed."""
    gone = [ob for ob in bpy.data.objects if LOBE_TAG in ob]
    for ob in gone:
        mesh = ob.data
        bpy.data.objects.remove(ob)
        if mesh is not None and mesh.users == 0:
            bpy.data.meshes.remove(mesh)
    return len(gone)


def show_lobes(context, lobe_set, material: str, *, anchor=None, size_m: float = 1.0,
               yaw_rad: float = 0.0) -> list:
    """The lobe objects of a :class:`core.lobes.LobeSet`, replacing any shown before.

    Parameters
    ----------
    anchor : 3 floats, optional
        Where the first lobe's centre goes (default: the 3D cursor).
    yaw_rad : float
        Rotation about z of the local frame (its x axis toward the sun's azimuth).
    """
    from ..core.lobes import EMPTY_GREY, band_index, colormap, radii
    from .node_groups import input_identifier

    scene = context.scene
    remove_lobes()
    group = lobe_node_group()
    mat = lobe_material()
    coll = _collection(scene)
    props = scene.spectral_brdf
    wl = lobe_set.wavelengths_nm
    if not wl[0] - 0.5 * lobe_set.step_nm <= props.lobe_band_nm <= wl[-1] + 0.5 * lobe_set.step_nm:
        props.lobe_band_nm = float(wl[len(wl) // 2])
    band = band_index(props.lobe_band_nm, lobe_set.first_nm, lobe_set.step_nm, lobe_set.bands)
    base = np.asarray(anchor if anchor is not None else scene.cursor.location, dtype=np.float64)
    step = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])  # along the frames' x axis
    made = []
    for k, lobe in enumerate(lobe_set.lobes):
        name = lobe_object_name(material, *lobe.theta_i_range_deg)
        mesh = bpy.data.meshes.get(name) or bpy.data.meshes.new(name)
        verts, sizes, corners, arrow_rgb, nv = _lobe_arrays(lobe_set, lobe, size_m)
        value = lobe.luminance if props.lobe_luminance else lobe.values[:, band]
        r = radii(value, lobe_set, log=props.lobe_log)
        verts[:nv] = lobe_set.directions * r[:, None]  # the shape without the modifier
        fill_mesh(mesh, verts, sizes, corners)
        n = verts.shape[0]
        pad = np.zeros(n - nv)
        mesh_data.set_point_attribute(mesh, ATTR_DIRECTION, np.vstack(
            [lobe_set.directions, np.zeros((n - nv, 3))]), "FLOAT_VECTOR")
        for b in range(lobe_set.bands):
            mesh_data.set_point_attribute(mesh, f"{ATTR_BAND}{b}",
                                          np.concatenate([lobe.values[:, b], pad]), "FLOAT")
        mesh_data.set_point_attribute(mesh, ATTR_LUMINANCE, np.concatenate([lobe.luminance, pad]),
                                      "FLOAT")
        mesh_data.set_point_attribute(mesh, ATTR_MEASURED, np.concatenate(
            [lobe.measured, np.zeros(n - nv, bool)]), "BOOLEAN")
        mesh_data.set_point_attribute(mesh, ATTR_IS_LOBE, np.arange(n) < nv, "BOOLEAN")
        rgba = np.ones((n, 4))
        rgba[:, :3] = arrow_rgb
        rgba[:nv, :3] = np.where(lobe.measured[:, None], colormap(r / size_m),
                                 np.asarray(EMPTY_GREY))
        mesh_data.set_point_attribute(mesh, ATTR_ARROW_COLOUR, rgba, "FLOAT_COLOR")
        colour = mesh_data.set_point_attribute(mesh, ATTR_COLOUR, rgba, "FLOAT_COLOR")
        mesh.color_attributes.active_color = colour
        mesh.color_attributes.render_color_index = mesh.color_attributes.active_color_index
        mesh.polygons.foreach_set("use_smooth", np.ones(len(mesh.polygons), dtype=bool))
        mesh.materials.clear()
        mesh.materials.append(mat)
        ob = _object(name, mesh)
        for c in list(ob.users_collection):
            if c != coll:
                c.objects.unlink(ob)
        if ob.name not in coll.objects:
            coll.objects.link(ob)
        ob[LOBE_TAG] = lobe.range_index
        if hasattr(ob, "spectral_brdf"):
            ob.spectral_brdf.kind = "LOBES"
            ob.spectral_brdf.name_in_survey = material
            ob.spectral_brdf.metadata_json = (
                f'{{"theta_i_range_deg": [{lobe.theta_i_range_deg[0]:g}, '
                f'{lobe.theta_i_range_deg[1]:g}], "theta_i_deg": {lobe.theta_i_deg:.6g}}}')
        ob.location = tuple(base + k * 2.6 * size_m * step)
        ob.rotation_mode = "XYZ"
        ob.rotation_euler = (0.0, 0.0, yaw_rad)
        mod = ob.modifiers.get(LOBE_MODIFIER)
        if mod is None or mod.type != "NODES":
            mod = ob.modifiers.new(LOBE_MODIFIER, "NODES")
        mod.node_group = group
        values = {"Range": lobe.range_index, "First Band (nm)": lobe_set.first_nm,
                  "Band Step (nm)": lobe_set.step_nm, "Bands": lobe_set.bands,
                  "Scale (m sr)": lobe_set.scale_m_per_sr,
                  "Log Floor (1/sr)": lobe_set.log_floor_sr,
                  "Log Scale (m)": lobe_set.log_scale_m, "Size (m)": size_m}
        cast = {"NodeSocketInt": int, "NodeSocketBool": bool, "NodeSocketFloat": float}
        for input_name, socket_type, prop in INPUTS:
            key = input_identifier(group, input_name)
            value = getattr(props, prop) if prop is not None else values[input_name]
            mod[key] = cast[socket_type](value)
            if prop is not None:
                _drive_input(ob, mod, key, scene, prop)
        made.append(ob)
    return made


def _material_entry(context, folder, wanted: str):
    """The summary entry of the material to show: ``wanted`` (survey name or slug), else the
    active object's Spectral BRDF material, else the material list's active one, else the first
    with samples."""
    from ..core.results import read_summary

    entries = [m for m in read_summary(folder).get("materials") or []
               if int(m.get("samples_used") or 0) > 0]
    if not entries:
        raise InputError(folder, "no material has any sample: no lobe to show")
    by_key = {}
    for m in entries:
        by_key[str(m["name"])] = by_key[str(m["slug"])] = m
    if wanted:
        if wanted not in by_key:
            raise InputError(None, f"no acquired material '{wanted}' among "
                                   f"{', '.join(str(m['name']) for m in entries)}")
        return by_key[wanted]
    ob = getattr(context, "active_object", None)
    mat = getattr(ob, "active_material", None) if ob is not None else None
    slug = mat.get("spectral_brdf_slug") if mat is not None else None
    if slug in by_key:
        return by_key[slug]
    props = context.scene.spectral_brdf
    index = props.active_material_index
    if 0 <= index < len(props.materials) and props.materials[index].name in by_key:
        return by_key[props.materials[index].name]
    return entries[0]


def _placement(context, size_m: float):
    """(anchor, yaw): beside the preview object (else the 3D cursor), x toward the sun."""
    from .shading import PREVIEW_OBJECT

    sun = shader_nodes.find_sun(context.scene)
    yaw = 0.0
    if sun is not None:
        w_i = np.array(sun.matrix_world.col[2][:3])  # a lamp shines along its local -Z
        if math.hypot(w_i[0], w_i[1]) > 1e-6:
            yaw = math.atan2(w_i[1], w_i[0])
    preview = bpy.data.objects.get(PREVIEW_OBJECT)
    if preview is not None and preview.name in context.scene.objects:
        # the preview's radius is 1 m: the first lobe starts a lobe's width beyond it
        centre = np.array(preview.matrix_world.translation)
        anchor = centre + (1.0 + 1.6 * size_m) * np.array([math.cos(yaw), math.sin(yaw), 0.0])
    else:
        anchor = np.array(context.scene.cursor.location)
    return anchor, yaw


class SPECTRAL_BRDF_OT_show_lobes(bpy.types.Operator):
    """Show the measured BRDF of a material as lobes, one per incident range, beside its preview (band, log and range follow the BRDF panel's lobe settings)"""

    bl_idname = "spectral_brdf.show_lobes"
    bl_label = "Show Lobes"
    bl_options = {"REGISTER", "UNDO"}

    material: bpy.props.StringProperty(
        name="Material", default="",
        description="Acquired material (survey name); empty: the active object's Spectral BRDF "
                    "material, else the active one of the material list")
    empty: bpy.props.EnumProperty(name="Empty cells", items=EMPTY_MODES, default="FIT")
    size_m: bpy.props.FloatProperty(name="Size", default=1.0, min=0.01, subtype="DISTANCE",
                                    description="Length of the largest lobe, metres")

    def execute(self, context):
        from ..core.lobes import build_lobes
        from ..core.results import MATERIALS_DIR, read_material_brdf
        from .shading import material_fit, results_folder

        try:
            folder = results_folder(context)
            entry = _material_entry(context, folder, self.material)
            mfolder = folder / MATERIALS_DIR / str(entry["slug"])
            table = read_material_brdf(mfolder)
            fit = material_fit(mfolder) if self.empty == "FIT" else None
        except InputError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        lobe_set = build_lobes(table, fit.model if fit is not None else None,
                               fit_wavelengths_nm=fit.wavelengths_nm if fit is not None else None,
                               size_m=self.size_m, empty=self.empty.lower())
        anchor, yaw = _placement(context, self.size_m)
        made = show_lobes(context, lobe_set, str(entry["name"]), anchor=anchor,
                          size_m=self.size_m, yaw_rad=yaw)
        ranges = ", ".join(f"{lo.theta_i_range_deg[0]:g}-{lo.theta_i_range_deg[1]:g}°"
                           for lo in lobe_set.lobes)
        self.report({"INFO"}, f"Lobes of '{entry['name']}': {len(made)} incident range(s) "
                              f"({ranges}); 1 unit of BRDF (1/sr) = "
                              f"{lobe_set.scale_m_per_sr:.3g} m")
        return {"FINISHED"}
