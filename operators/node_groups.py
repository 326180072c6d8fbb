# SPDX-License-Identifier: GPL-3.0-or-later
"""Node groups and materials of the importers, built idempotently.

Every builder looks its datablock up by name and reuses it: a datablock built by the current
version of this module (``spectral_brdf_version`` custom property) is returned as is (edits the
user made to it are kept); one without the current stamp (older, or made by hand) is rebuilt
*in place* (same datablock, same name), so re-importing never makes "Spectral BRDF
Points.001". A datablock of the wrong type that happens to have the name is renamed out of the
way (never deleted: it may be the user's).
"""

from __future__ import annotations

import bpy

POINTS_GROUP = "Spectral BRDF Points"
POINTS_MODIFIER = "Spectral BRDF Points"
POINT_MATERIAL = "Spectral BRDF Point Colour"
RADIUS_INPUT = "Radius"
_VERSION = 1
_VERSION_KEY = "spectral_brdf_version"


def _claim(collection, name: str, wanted_type: str | None = None):
    """The datablock ``name`` of ``collection`` if it is ours and current; (datablock, fresh)."""
    block = collection.get(name)
    if block is not None and wanted_type is not None and block.bl_idname != wanted_type:
        block.name = name + " (not Spectral BRDF)"
        block = None
    return block, block is not None and block.get(_VERSION_KEY) == _VERSION


def material_nodes(mat: bpy.types.Material) -> bpy.types.ShaderNodeTree:
    """The node tree of ``mat``, with node shading switched on.

    Blender 4.x gives a new material no node tree and renders an existing one's only while
    ``use_nodes`` is on; Blender 5.0 always uses nodes and deprecates the switch (even reading
    it warns), so it is touched only before 5.0.
    """
    if bpy.app.version < (5, 0, 0) and not mat.use_nodes:
        mat.use_nodes = True
    return mat.node_tree


def point_colour_material() -> bpy.types.Material:
    """The material of point clouds: diffuse, coloured by the ``Col`` point attribute."""
    from .mesh_data import COLOUR_ATTRIBUTE

    mat, fresh = _claim(bpy.data.materials, POINT_MATERIAL)
    if fresh:
        return mat
    if mat is None:
        mat = bpy.data.materials.new(POINT_MATERIAL)
    tree = material_nodes(mat)
    nodes, links = tree.nodes, tree.links
    nodes.clear()
    attr = nodes.new("ShaderNodeAttribute")
    attr.attribute_type = "GEOMETRY"
    attr.attribute_name = COLOUR_ATTRIBUTE
    attr.location = (-400, 0)
    diffuse = nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.location = (-150, 0)
    out = nodes.new("ShaderNodeOutputMaterial")
    out.location = (100, 0)
    links.new(attr.outputs["Color"], diffuse.inputs["Color"])
    links.new(diffuse.outputs["BSDF"], out.inputs["Surface"])
    mat.diffuse_color = (0.6, 0.6, 0.6, 1.0)
    mat[_VERSION_KEY] = _VERSION
    return mat


def points_node_group() -> bpy.types.GeometryNodeTree:
    """"Spectral BRDF Points": mesh vertices -> points of a radius, with the point material.

    Inputs: Geometry, Radius (metres). Output: Geometry (a point cloud, drawn by the viewport
    and rendered as spheres by Cycles; attributes such as ``Col`` carry over to the points).
    """
    ng, fresh = _claim(bpy.data.node_groups, POINTS_GROUP, "GeometryNodeTree")
    if fresh:
        return ng
    if ng is None:
        ng = bpy.data.node_groups.new(POINTS_GROUP, "GeometryNodeTree")
    ng.nodes.clear()
    ng.interface.clear()
    ng.is_modifier = True
    ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    radius = ng.interface.new_socket(RADIUS_INPUT, in_out="INPUT", socket_type="NodeSocketFloat")
    radius.default_value = 0.05
    radius.min_value = 0.0
    if hasattr(radius, "subtype"):
        radius.subtype = "DISTANCE"
    radius.description = "Radius of the displayed points, metres"
    ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = ng.nodes, ng.links
    group_in = nodes.new("NodeGroupInput")
    group_in.location = (-500, 0)
    to_points = nodes.new("GeometryNodeMeshToPoints")
    to_points.mode = "VERTICES"
    to_points.location = (-250, 0)
    set_mat = nodes.new("GeometryNodeSetMaterial")
    set_mat.inputs["Material"].default_value = point_colour_material()
    set_mat.location = (0, 0)
    group_out = nodes.new("NodeGroupOutput")
    group_out.location = (250, 0)
    links.new(group_in.outputs[0], to_points.inputs["Mesh"])
    links.new(group_in.outputs[1], to_points.inputs["Radius"])
    links.new(to_points.outputs["Points"], set_mat.inputs["Geometry"])
    links.new(set_mat.outputs["Geometry"], group_out.inputs[0])
    ng[_VERSION_KEY] = _VERSION
    return ng


def input_identifier(group: bpy.types.NodeTree, name: str) -> str:
    """The modifier key (e.g. ``"Socket_1"``) of the group input called ``name``."""
    for item in group.interface.items_tree:
        if item.item_type == "SOCKET" and item.in_out == "INPUT" and item.name == name:
            return item.identifier
    raise KeyError(name)


def add_points_modifier(obj: bpy.types.Object, radius_m: float) -> bpy.types.NodesModifier:
    """Give ``obj`` the "Spectral BRDF Points" modifier (reused if present) with this radius."""
    group = points_node_group()
    mod = obj.modifiers.get(POINTS_MODIFIER)
    if mod is None or mod.type != "NODES":
        mod = obj.modifiers.new(POINTS_MODIFIER, "NODES")
    mod.node_group = group
    mod[input_identifier(group, RADIUS_INPUT)] = float(radius_m)
    return mod


def swath_material(name: str, image: bpy.types.Image) -> bpy.types.Material:
    """A swath's preview material: the image as diffuse colour, transparent where it has no data.

    Reused by name (re-import): its nodes are rebuilt and point to ``image``.
    """
    mat = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    tree = material_nodes(mat)
    nodes, links = tree.nodes, tree.links
    nodes.clear()
    tex = nodes.new("ShaderNodeTexImage")
    tex.image = image
    tex.interpolation = "Closest"  # one texel per preview pixel: shows the ground sampling
    tex.extension = "CLIP"
    tex.location = (-500, 0)
    diffuse = nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.location = (-200, 60)
    clear = nodes.new("ShaderNodeBsdfTransparent")
    clear.location = (-200, -100)
    mix = nodes.new("ShaderNodeMixShader")
    mix.location = (50, 0)
    out = nodes.new("ShaderNodeOutputMaterial")
    out.location = (280, 0)
    links.new(tex.outputs["Color"], diffuse.inputs["Color"])
    links.new(tex.outputs["Alpha"], mix.inputs["Fac"])
    links.new(clear.outputs["BSDF"], mix.inputs[1])
    links.new(diffuse.outputs["BSDF"], mix.inputs[2])
    links.new(mix.outputs["Shader"], out.inputs["Surface"])
    if hasattr(mat, "surface_render_method"):  # EEVEE (4.2+): alpha of the no-data pixels
        mat.surface_render_method = "DITHERED"
    mat[_VERSION_KEY] = _VERSION
    return mat
