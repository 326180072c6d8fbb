# SPDX-License-Identifier: GPL-3.0-or-later
"""Shader node groups and materials that show the acquired BRDFs (docs/SHADING.md).

* ``"Spectral BRDF Sun"``: the scene's sun for the shaders. Outputs ``Direction`` (unit vector
  toward the sun, world space) and ``Strength`` (the lamp's irradiance, W/m^2), driven by the Sun
  lamp: the lamp's world rotation (a driver per Euler angle, ``TRANSFORMS`` variables, rotating
  +Z: a lamp shines along its local -Z) and its light's ``energy``. Drivers without an expression
  need no Python, so they work with auto-run scripts disabled and in background renders.
* ``"Spectral BRDF - <material>"``: one per acquired material. Inputs ``Mode`` (0 Fitted,
  1 Measured, 2 Band, 3 False colour, 4 Albedo, 5 Measured + fit), ``Band`` (nm), ``Exposure``
  (stops), ``Fill Tint`` (colour of the fit's part in Measured + fit); output
  ``Shader``.
* The material ``"Spectral BRDF - <material>"`` holds a group node of it and the output.

Every builder looks its datablock up by name and rebuilds it *in place* (never
"... .001"); a rebuild keeps the group's input sockets, so the values set on a material's
group node (the Mode, the Band) survive a rebuild with new results. A datablock of the wrong
type that has the name is renamed out of the way, never deleted.
"""

from __future__ import annotations

import bpy
import numpy as np

from . import mesh_data
from ..core.brdf_models import Principled

GROUP_PREFIX = "Spectral BRDF - "
SUN_GROUP = "Spectral BRDF Sun"
ATLAS_IMAGE_PREFIX = "Spectral BRDF Atlas - "
GROUP_NODE = "Spectral BRDF"
MODES = ("Fitted", "Measured", "Band", "False colour", "Albedo", "Measured + fit")
(MODE_FITTED, MODE_MEASURED, MODE_BAND, MODE_FALSE_COLOUR, MODE_ALBEDO,
 MODE_MEASURED_FIT) = range(len(MODES))
MODE_INPUT, BAND_INPUT, EXPOSURE_INPUT = "Mode", "Band", "Exposure"
FILL_TINT_INPUT = "Fill Tint"
_VERSION = 2
_VERSION_KEY = "spectral_brdf_version"
# Below this length the tangent projection of w_i counts as zero (sun along the normal).
_DEGENERATE = 1e-6


def mode_identifier(mode: str) -> str:
    """An enum identifier of a mode name: "Measured + fit" -> "MEASURED_FIT"."""
    import re

    return re.sub(r"[^A-Z0-9]+", "_", mode.upper())


#: What the Fitted and Albedo modes need of a material's fit (plain numbers): the model's
#: :meth:`core.brdf_models.BrdfModel.to_principled`.
FittedShading = Principled


def fitted_shading(model, wavelengths_nm) -> FittedShading:
    """Principled BSDF settings of a fitted model (its
    :meth:`core.brdf_models.BrdfModel.to_principled`; ValueError for a model with no Principled
    equivalent, an RPV fit)."""
    return model.to_principled(wavelengths_nm)


# --------------------------------------------------------------------------------------------
# Datablocks by name


def _claim(collection, name: str, wanted_type: str | None = None):
    """The datablock ``name`` of ``collection`` if it has the right type, else None (a block of
    the wrong type is renamed out of the way)."""
    block = collection.get(name)
    if block is not None and wanted_type is not None and block.bl_idname != wanted_type:
        block.name = name + " (not Spectral BRDF)"
        block = None
    return block


def _shader_group(name: str) -> bpy.types.ShaderNodeTree:
    ng = _claim(bpy.data.node_groups, name, "ShaderNodeTree")
    if ng is None:
        ng = bpy.data.node_groups.new(name, "ShaderNodeTree")
    return ng


def _ensure_socket(ng, name: str, in_out: str, socket_type: str):
    """The interface socket ``name``, created (at the end) if missing or of another type."""
    for item in ng.interface.items_tree:
        if item.item_type == "SOCKET" and item.in_out == in_out and item.name == name:
            if item.socket_type == socket_type:
                return item
            ng.interface.remove(item)
            break
    return ng.interface.new_socket(name, in_out=in_out, socket_type=socket_type)


class _Graph:
    """Small helpers to wire math nodes: arguments are sockets (linked) or constants."""

    def __init__(self, tree):
        self.tree = tree
        self.column = 0
        self.row = 0

    def next_column(self) -> None:
        self.column += 1
        self.row = 0

    def node(self, kind: str, name: str | None = None, **attrs):
        n = self.tree.nodes.new(kind)
        if name:
            n.name = n.label = name
        for key, value in attrs.items():
            setattr(n, key, value)
        n.location = (self.column * 200.0, -self.row * 170.0)
        self.row += 1
        return n

    def feed(self, socket, value) -> None:
        if isinstance(value, bpy.types.NodeSocket):
            self.tree.links.new(value, socket)
        else:
            socket.default_value = value

    def math(self, operation: str, a, b=0.0, c=0.0, name: str | None = None):
        n = self.node("ShaderNodeMath", name, operation=operation)
        for k, v in enumerate((a, b, c)):
            self.feed(n.inputs[k], v)
        return n.outputs[0]

    def vmath(self, operation: str, a, b=(0.0, 0.0, 0.0), scale=None, name: str | None = None):
        n = self.node("ShaderNodeVectorMath", name, operation=operation)
        self.feed(n.inputs[0], a)
        self.feed(n.inputs[1], b)
        if scale is not None:
            self.feed(n.inputs["Scale"], scale)
        if operation in ("DOT_PRODUCT", "LENGTH", "DISTANCE"):
            return n.outputs["Value"]
        return n.outputs["Vector"]

    def node_mix_colour(self, a, b, name: str | None = None):
        """The product of two colours (a Mix node, Multiply, factor 1)."""
        n = self.node("ShaderNodeMix", name, data_type="RGBA", blend_type="MULTIPLY")
        n.inputs["Factor"].default_value = 1.0
        self.feed(n.inputs[6], a)  # A (colour)
        self.feed(n.inputs[7], b)  # B (colour)
        return n.outputs[2]

    def combine(self, x, y, z, name: str | None = None):
        n = self.node("ShaderNodeCombineXYZ", name)
        for k, v in enumerate((x, y, z)):
            self.feed(n.inputs[k], v)
        return n.outputs[0]

    # shorthands
    def add(self, a, b):
        return self.math("ADD", a, b)

    def mul(self, a, b):
        return self.math("MULTIPLY", a, b)

    def madd(self, a, b, c):
        return self.math("MULTIPLY_ADD", a, b, c)


# --------------------------------------------------------------------------------------------
# The sun


def find_sun(scene, name: str = ""):
    """The Sun lamp the shaders follow: ``name`` if given, else the first object the importer
    tagged as a sun, else the first Sun lamp of the scene (None if there is none)."""
    if name:
        ob = scene.objects.get(name)
        return ob if ob is not None and ob.type == "LIGHT" and ob.data.type == "SUN" else None
    suns = [ob for ob in scene.objects if ob.type == "LIGHT" and ob.data.type == "SUN"]
    tagged = [ob for ob in suns if getattr(getattr(ob, "spectral_brdf", None), "kind", "") == "SUN"]
    return (tagged or suns or [None])[0]


def _drive(socket, target_id, *, transform: str | None = None, data_path: str = "",
           id_type: str = "OBJECT") -> None:
    """One driver on ``socket.default_value``: a single variable, no expression (no Python)."""
    socket.driver_remove("default_value")
    driver = socket.driver_add("default_value").driver
    driver.type = "AVERAGE"
    var = driver.variables.new()
    if transform is not None:
        var.type = "TRANSFORMS"
        target = var.targets[0]
        target.id = target_id
        target.transform_type = transform
        target.rotation_mode = "XYZ"
        target.transform_space = "WORLD_SPACE"
    else:
        var.type = "SINGLE_PROP"
        target = var.targets[0]
        target.id_type = id_type
        target.id = target_id
        target.data_path = data_path


def sun_node_group(sun=None) -> bpy.types.ShaderNodeTree:
    """"Spectral BRDF Sun", driven by the Sun lamp object ``sun`` (kept as is when None).

    Without any sun ever given, Direction is +Z (zenith) and Strength 1.
    """
    ng = _shader_group(SUN_GROUP)
    if ng.get(_VERSION_KEY) != _VERSION or not ng.nodes:
        ng.nodes.clear()
        _ensure_socket(ng, "Direction", "OUTPUT", "NodeSocketVector")
        _ensure_socket(ng, "Strength", "OUTPUT", "NodeSocketFloat")
        g = _Graph(ng)
        euler = g.node("ShaderNodeCombineXYZ", "Sun rotation")
        strength = g.node("ShaderNodeValue", "Sun strength")
        strength.outputs[0].default_value = 1.0
        g.next_column()
        rotate = g.node("ShaderNodeVectorRotate", "Sun direction", rotation_type="EULER_XYZ")
        rotate.inputs["Vector"].default_value = (0.0, 0.0, 1.0)
        g.feed(rotate.inputs["Rotation"], euler.outputs[0])
        g.next_column()
        out = g.node("NodeGroupOutput")
        g.feed(out.inputs["Direction"], rotate.outputs[0])
        g.feed(out.inputs["Strength"], strength.outputs[0])
        ng[_VERSION_KEY] = _VERSION
    if sun is not None:
        euler = ng.nodes["Sun rotation"]
        for k, axis in enumerate("XYZ"):
            _drive(euler.inputs[k], sun, transform=f"ROT_{axis}")
        _drive(ng.nodes["Sun strength"].outputs[0], sun.data, data_path="energy", id_type="LIGHT")
        ng["spectral_brdf_sun"] = sun.name
    return ng


def sun_target(ng) -> object | None:
    """The object the sun group's drivers follow (None without drivers)."""
    anim = ng.animation_data
    for fc in (anim.drivers if anim is not None else ()):
        for var in fc.driver.variables:
            if var.type == "TRANSFORMS" and var.targets[0].id is not None:
                return var.targets[0].id
    return None


# --------------------------------------------------------------------------------------------
# The atlas image


def atlas_image(slug: str, path, pack: bool = False) -> bpy.types.Image:
    """The atlas EXR of a material as an image datablock, reused by name and reloaded.

    Non-Color (the values are BRDFs, used as they are), channel-packed alpha (Blender never
    premultiplies the RGB of an empty cell by its alpha 0), full float precision.
    """
    img = mesh_data.file_image(ATLAS_IMAGE_PREFIX + slug, path, pack=pack)
    img.colorspace_settings.name = "Non-Color"
    img.alpha_mode = "CHANNEL_PACKED"
    if hasattr(img, "use_half_precision"):
        img.use_half_precision = False
    return img


# --------------------------------------------------------------------------------------------
# The material group


def _measured_colour(g: _Graph, group_in, sun_out, image, layout):
    """The Measured / Band / False-colour emission colour (docs/SHADING.md, "Node math")."""
    from ..core.atlas import FALSE_COLOUR_BLOCK, FIRST_BAND_BLOCK, FLAG_RGB

    geo = g.node("ShaderNodeNewGeometry", "Geometry")
    n, w_o = geo.outputs["Normal"], geo.outputs["Incoming"]
    w_i, strength = sun_out.outputs["Direction"], sun_out.outputs["Strength"]
    g.next_column()
    cos_i = g.vmath("DOT_PRODUCT", n, w_i, name="cos theta_i")
    cos_o = g.vmath("DOT_PRODUCT", n, w_o, name="cos theta_o")
    # x = normalise(w_i - (w_i.n) n); when the sun is along the normal, the projection of
    # north (0, 1, 0) instead, as core.frames.local_frame does.
    proj = g.vmath("SUBTRACT", w_i, g.vmath("SCALE", n, scale=cos_i))
    sin_i = g.vmath("LENGTH", proj)
    sin_o = g.vmath("LENGTH", g.vmath("SUBTRACT", w_o, g.vmath("SCALE", n, scale=cos_o)))
    degenerate = g.math("LESS_THAN", sin_i, _DEGENERATE)
    north_n = g.vmath("DOT_PRODUCT", n, (0.0, 1.0, 0.0))
    north = g.vmath("SUBTRACT", (0.0, 1.0, 0.0), g.vmath("SCALE", n, scale=north_n))
    g.next_column()
    x = g.vmath("NORMALIZE", g.vmath("ADD", proj, g.vmath("SCALE", north, scale=degenerate)),
                name="x axis")
    y = g.vmath("CROSS_PRODUCT", n, x, name="y axis")
    phi_rad = g.math("ARCTAN2", g.vmath("DOT_PRODUCT", w_o, y), g.vmath("DOT_PRODUCT", w_o, x))
    phi = g.math("WRAP", g.math("DEGREES", phi_rad), 360.0, 0.0, name="phi_o deg")  # [0, 360)
    # atan2 of the tangential and normal parts: accurate near 0 deg, unlike acos (core.frames)
    theta_i = g.math("DEGREES", g.math("ARCTAN2", sin_i, cos_i), name="theta_i deg")
    theta_o = g.math("DEGREES", g.math("ARCTAN2", sin_o, cos_o), name="theta_o deg")
    g.next_column()
    edges = layout.theta_i_edges_deg
    index_i = 0.0
    for edge in edges[1:-1]:  # theta_i range: the number of inner edges at or below theta_i
        index_i = g.add(index_i, g.math("SUBTRACT", 1.0, g.math("LESS_THAN", theta_i, edge)))
    inside = g.mul(g.math("SUBTRACT", 1.0, g.math("LESS_THAN", theta_i, edges[0])),
                   g.math("LESS_THAN", theta_i, edges[-1]))
    t = g.math("MINIMUM", g.math("FLOOR", g.math("DIVIDE", theta_o, 90.0 / layout.theta_o_bins)),
               layout.theta_o_bins - 1, name="theta_o bin")
    p = g.math("MINIMUM", g.math("FLOOR", g.math("DIVIDE", phi, 360.0 / layout.phi_o_bins)),
               layout.phi_o_bins - 1, name="phi_o bin")
    g.next_column()
    mode = group_in.outputs[MODE_INPUT]
    step = layout.band_step_nm if layout.band_step_nm > 0 else 1.0
    band = g.math("FLOOR", g.math("ADD", g.math("DIVIDE", g.math(
        "SUBTRACT", group_in.outputs[BAND_INPUT], layout.band_start_nm), step), 0.5))
    band = g.math("MINIMUM", g.math("MAXIMUM", band, 0.0), layout.band_count - 1, name="band")
    block = g.add(g.mul(g.math("COMPARE", mode, float(MODE_BAND), 0.5),
                        g.add(band, float(FIRST_BAND_BLOCK))),
                  g.mul(g.math("COMPARE", mode, float(MODE_FALSE_COLOUR), 0.5),
                        float(FALSE_COLOUR_BLOCK)))
    rows = float(layout.blocks_per_column)
    block_col = g.math("FLOOR", g.math("DIVIDE", block, rows))
    block_row = g.math("SUBTRACT", block, g.mul(block_col, rows))
    g.next_column()
    col = g.add(g.madd(block_col, float(layout.block_width_px),
                       g.madd(index_i, float(layout.theta_o_bins), t)), 0.5)
    row = g.add(g.madd(block_row, float(layout.block_height_px), p), 0.5)
    u = g.math("DIVIDE", col, float(layout.width_px))
    v = g.math("SUBTRACT", 1.0, g.math("DIVIDE", row, float(layout.height_px)))
    g.next_column()
    tex = g.node("ShaderNodeTexImage", "Atlas", interpolation="Closest", extension="EXTEND")
    tex.image = image
    g.feed(tex.inputs["Vector"], g.combine(u, v, 0.0, name="atlas uv"))
    g.next_column()
    valid = g.mul(tex.outputs["Alpha"], inside)
    exposure = g.math("POWER", 2.0, group_in.outputs[EXPOSURE_INPUT])
    scale = g.mul(g.mul(strength, g.math("MAXIMUM", cos_i, 0.0)), exposure)
    lit = g.vmath("SCALE", tex.outputs["Color"], scale=g.mul(scale, valid))
    flag = g.vmath("SCALE", tuple(FLAG_RGB), scale=g.math("SUBTRACT", 1.0, valid))
    front = g.mul(g.math("GREATER_THAN", cos_i, 0.0), g.math("GREATER_THAN", cos_o, 0.0))
    g.next_column()
    return g.vmath("SCALE", g.vmath("ADD", lit, flag), scale=front, name="measured radiance"), valid


def material_node_group(name: str, shading: FittedShading, image, layout,
                        band_nm: float | None = None) -> bpy.types.ShaderNodeTree:
    """"Spectral BRDF - <name>": rebuilt in place from a fit and an atlas.

    Parameters
    ----------
    name : str
        The material's survey name.
    shading : FittedShading
        The Fitted and Albedo modes.
    image : bpy.types.Image
        The material's atlas (:func:`atlas_image`).
    layout : core.atlas.AtlasLayout
        The atlas's layout (the node math's constants).
    band_nm : float, optional
        Default of the Band input (the middle band when None).
    """
    ng = _shader_group(GROUP_PREFIX + name)
    ng.nodes.clear()
    mode = _ensure_socket(ng, MODE_INPUT, "INPUT", "NodeSocketInt")
    mode.min_value, mode.max_value = 0, len(MODES) - 1
    mode.description = "; ".join(f"{k} {m}" for k, m in enumerate(MODES))
    band = _ensure_socket(ng, BAND_INPUT, "INPUT", "NodeSocketFloat")
    wl = layout.band_wavelengths_nm
    band.min_value, band.max_value = float(wl[0]), float(wl[-1])
    band.default_value = float(np.clip(band_nm if band_nm is not None else wl[len(wl) // 2],
                                       wl[0], wl[-1]))
    band.description = "Wavelength of the Band mode, nm (the nearest band of the table)"
    exposure = _ensure_socket(ng, EXPOSURE_INPUT, "INPUT", "NodeSocketFloat")
    exposure.description = "Stops applied to the Measured, Band and False colour modes"
    tint = _ensure_socket(ng, FILL_TINT_INPUT, "INPUT", "NodeSocketColor")
    tint.default_value = (1.0, 1.0, 1.0, 1.0)
    tint.description = ("Measured + fit mode: colour multiplying the fit where the grid has no "
                        "measurement (white: none)")
    _ensure_socket(ng, "Shader", "OUTPUT", "NodeSocketShader")

    g = _Graph(ng)
    group_in = g.node("NodeGroupInput", "Inputs")
    sun = g.node("ShaderNodeGroup", "Sun")
    sun.node_tree = sun_node_group()
    g.next_column()
    measured, valid = _measured_colour(g, group_in, sun, image, layout)
    emission = g.node("ShaderNodeEmission", "Measured emission")
    g.feed(emission.inputs["Color"], measured)
    emission.inputs["Strength"].default_value = 1.0
    principled = g.node("ShaderNodeBsdfPrincipled", "Fitted", distribution="GGX")
    inputs = principled.inputs
    inputs["Base Color"].default_value = (*shading.base_colour, 1.0)
    inputs["Metallic"].default_value = shading.metallic
    inputs["Roughness"].default_value = shading.roughness
    inputs["IOR"].default_value = shading.ior
    inputs["Specular IOR Level"].default_value = shading.specular_ior_level
    inputs["Specular Tint"].default_value = (1.0, 1.0, 1.0, 1.0)
    for key, value in (("Diffuse Roughness", 0.0), ("Coat Weight", 0.0), ("Sheen Weight", 0.0),
                       ("Subsurface Weight", 0.0), ("Transmission Weight", 0.0),
                       ("Emission Strength", 0.0), ("Alpha", 1.0)):
        if key in inputs:  # Diffuse Roughness is Blender 4.3+
            inputs[key].default_value = value
    # Measured + fit: the fit where no cell is measured, as a Principled of the same settings
    # whose base and specular colours are multiplied by the Fill Tint
    fill = g.node("ShaderNodeBsdfPrincipled", "Fit fill", distribution="GGX")
    for socket in principled.inputs:
        if socket.name in fill.inputs and hasattr(socket, "default_value") \
                and socket.name not in ("Base Color", "Specular Tint"):
            try:
                fill.inputs[socket.name].default_value = socket.default_value
            except (TypeError, AttributeError):
                pass
    g.feed(fill.inputs["Base Color"], g.node_mix_colour(
        (*shading.base_colour, 1.0), group_in.outputs[FILL_TINT_INPUT]))
    g.feed(fill.inputs["Specular Tint"], group_in.outputs[FILL_TINT_INPUT])
    albedo = g.node("ShaderNodeBsdfDiffuse", "Albedo")
    albedo.inputs["Color"].default_value = (*shading.albedo_colour, 1.0)
    albedo.inputs["Roughness"].default_value = 0.0
    light_path = g.node("ShaderNodeLightPath", "Light path")
    g.next_column()
    mode_value = group_in.outputs[MODE_INPUT]
    camera = light_path.outputs["Is Camera Ray"]
    emissive = g.mul(g.mul(g.math("GREATER_THAN", mode_value, MODE_FITTED + 0.5),
                           g.math("LESS_THAN", mode_value, MODE_FALSE_COLOUR + 0.5)), camera)
    is_albedo = g.math("COMPARE", mode_value, float(MODE_ALBEDO), 0.5)
    is_fill = g.math("COMPARE", mode_value, float(MODE_MEASURED_FIT), 0.5)
    measured_here = g.mul(valid, camera)
    g.next_column()
    mix_measured = g.node("ShaderNodeMixShader", "Fitted or measured")
    g.feed(mix_measured.inputs[0], emissive)
    g.feed(mix_measured.inputs[1], principled.outputs[0])
    g.feed(mix_measured.inputs[2], emission.outputs[0])
    mix_albedo = g.node("ShaderNodeMixShader", "Or albedo")
    g.feed(mix_albedo.inputs[0], is_albedo)
    g.feed(mix_albedo.inputs[1], mix_measured.outputs[0])
    g.feed(mix_albedo.inputs[2], albedo.outputs[0])
    mix_fill = g.node("ShaderNodeMixShader", "Measured or fit")
    g.feed(mix_fill.inputs[0], measured_here)
    g.feed(mix_fill.inputs[1], fill.outputs[0])
    g.feed(mix_fill.inputs[2], emission.outputs[0])
    g.next_column()
    mix_mode = g.node("ShaderNodeMixShader", "Or measured + fit")
    g.feed(mix_mode.inputs[0], is_fill)
    g.feed(mix_mode.inputs[1], mix_albedo.outputs[0])
    g.feed(mix_mode.inputs[2], mix_fill.outputs[0])
    g.next_column()
    out = g.node("NodeGroupOutput", "Output")
    g.feed(out.inputs["Shader"], mix_mode.outputs[0])
    ng[_VERSION_KEY] = _VERSION
    ng["spectral_brdf_model"] = shading.model_name
    return ng


def material(name: str, group, slug: str, shading: FittedShading) -> bpy.types.Material:
    """The material "Spectral BRDF - <name>" holding a group node of ``group``; reused by name,
    and its group node (with the Mode, Band and Exposure values set on it) kept."""
    full = GROUP_PREFIX + name
    mat = _claim(bpy.data.materials, full)
    if mat is None:
        mat = bpy.data.materials.new(full)
    if mat.node_tree is None:  # Blender < 5 (5.0 deprecates use_nodes: always on)
        mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    node = nodes.get(GROUP_NODE)
    if node is None or node.bl_idname != "ShaderNodeGroup":
        nodes.clear()
        node = nodes.new("ShaderNodeGroup")
        node.name = node.label = GROUP_NODE
        node.location = (0.0, 0.0)
    node.node_tree = group
    out = next((n for n in nodes if n.bl_idname == "ShaderNodeOutputMaterial"), None)
    if out is None:
        out = nodes.new("ShaderNodeOutputMaterial")
        out.location = (300.0, 0.0)
    out.is_active_output = True
    for link in list(out.inputs["Surface"].links):
        links.remove(link)
    links.new(node.outputs["Shader"], out.inputs["Surface"])
    mat.diffuse_color = (*shading.albedo_colour, 1.0)  # Solid-mode viewport colour
    mat.roughness = shading.roughness
    mat.metallic = shading.metallic
    cycles = getattr(mat, "cycles", None)
    if cycles is not None and hasattr(cycles, "emission_sampling"):
        # The measured emission is for camera rays only: not a light for the light tree.
        cycles.emission_sampling = "NONE"
    mat[_VERSION_KEY] = _VERSION
    mat["spectral_brdf_slug"] = slug
    mark_asset(mat, f"Measured spectral BRDF of '{name}' (Spectral BRDF Capture)")
    return mat


def mark_asset(block, description: str) -> None:
    """Mark a datablock as an asset (it shows in the Asset Browser's Current File library and,
    being an asset, survives saving with no user), with a description and tags."""
    if block.asset_data is None:
        block.asset_mark()
    data = block.asset_data
    data.description = description
    for tag in ("Spectral BRDF", "measured"):
        if tag not in data.tags:
            data.tags.new(tag)


def group_node(mat) -> bpy.types.Node | None:
    """The Spectral BRDF group node of a material built here (None otherwise)."""
    if mat is None or mat.node_tree is None:
        return None
    node = mat.node_tree.nodes.get(GROUP_NODE)
    return node if node is not None and node.bl_idname == "ShaderNodeGroup" else None
