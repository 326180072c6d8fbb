# SPDX-License-Identifier: GPL-3.0-or-later
"""numpy <-> Blender glue: meshes, curves and images from arrays, attributes in and out, and
the sRGB encoding of Blender's scene-linear colour properties.

Everything goes through ``foreach_set`` / ``foreach_get`` with arrays of the exact C type of the
property (float32, int32), which Blender copies as one buffer; nothing here loops over points
in Python. Positions are *local* (``world - scene origin``) float32, see docs/DESIGN.md.
"""

from __future__ import annotations

import bpy
import numpy as np

#: The point colour attribute (BYTE_COLOR: 8-bit sRGB-encoded, read as linear by shaders).
COLOUR_ATTRIBUTE = "Col"
#: Point classes (LAS/ASPRS codes), INT.
CLASS_ATTRIBUTE = "classification"
#: Per-point normals from the file (FLOAT_VECTOR); the same name for estimated ones.
NORMAL_ATTRIBUTE = "normal_est"

_ATTRIBUTE_FIELD = {"FLOAT": "value", "INT": "value", "BOOLEAN": "value", "INT8": "value",
                    "FLOAT_VECTOR": "vector", "FLOAT2": "vector", "FLOAT_COLOR": "color",
                    "BYTE_COLOR": "color"}
_ATTRIBUTE_WIDTH = {"FLOAT_VECTOR": 3, "FLOAT2": 2, "FLOAT_COLOR": 4, "BYTE_COLOR": 4}
_ATTRIBUTE_DTYPE = {"INT": np.int32, "INT8": np.int32, "BOOLEAN": bool}


def point_mesh(name: str, xyz_local, rgb=None, classification=None, normals=None) -> bpy.types.Mesh:
    """A vertex-only mesh of points with their attributes.

    Parameters
    ----------
    name : str
        Name of the new mesh datablock.
    xyz_local : array_like (N, 3)
        Local coordinates, metres (stored as float32).
    rgb : array_like (N, 3), optional
        sRGB-encoded colour 0-1 (as point cloud files store it): written to the BYTE_COLOR
        attribute ``Col`` through its ``color_srgb`` field, so shaders read it as linear.
    classification : array_like (N,), optional
        INT attribute ``classification``.
    normals : array_like (N, 3), optional
        FLOAT_VECTOR attribute ``normal_est``.

    Returns
    -------
    bpy.types.Mesh
    """
    xyz = np.ascontiguousarray(xyz_local, dtype=np.float32).reshape(-1, 3)
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(xyz.shape[0])
    mesh.attributes["position"].data.foreach_set("vector", xyz.ravel())
    if rgb is not None:
        rgba = np.ones((xyz.shape[0], 4), dtype=np.float32)
        rgba[:, :3] = rgb
        attr = mesh.color_attributes.new(COLOUR_ATTRIBUTE, "BYTE_COLOR", "POINT")
        attr.data.foreach_set("color_srgb", rgba.ravel())
        mesh.color_attributes.active_color = attr
        mesh.color_attributes.render_color_index = mesh.color_attributes.active_color_index
    if classification is not None:
        set_point_attribute(mesh, CLASS_ATTRIBUTE, classification, "INT")
    if normals is not None:
        set_point_attribute(mesh, NORMAL_ATTRIBUTE, normals, "FLOAT_VECTOR")
    mesh.update()
    return mesh


def set_point_attribute(mesh: bpy.types.Mesh, name: str, values, data_type: str):
    """Write a POINT-domain attribute (created, or replaced if its type differs).

    Parameters
    ----------
    mesh : bpy.types.Mesh
    name : str
    values : array_like (N,) or (N, k)
        One row per vertex; k = 3 for FLOAT_VECTOR, 4 for colours, 2 for FLOAT2.
    data_type : str
        A Blender attribute type: FLOAT, INT, BOOLEAN, FLOAT_VECTOR, FLOAT2, FLOAT_COLOR,
        BYTE_COLOR (BYTE_COLOR values are linear here; use :func:`point_mesh` for sRGB).

    Returns
    -------
    bpy.types.Attribute
    """
    attr = mesh.attributes.get(name)
    if attr is not None and (attr.data_type != data_type or attr.domain != "POINT"):
        mesh.attributes.remove(attr)
        attr = None
    if attr is None:
        attr = mesh.attributes.new(name, data_type, "POINT")
    dtype = _ATTRIBUTE_DTYPE.get(data_type, np.float32)
    width = _ATTRIBUTE_WIDTH.get(data_type, 1)
    arr = np.ascontiguousarray(values, dtype=dtype).reshape(len(mesh.vertices), width)
    attr.data.foreach_set(_ATTRIBUTE_FIELD[data_type], arr.ravel())
    return attr


def get_point_attribute(mesh: bpy.types.Mesh, name: str, field: str | None = None) -> np.ndarray:
    """A POINT-domain attribute as an array (N,) or (N, k).

    ``field`` chooses the value field; e.g. ``"color_srgb"`` for the encoded colour of a
    colour attribute (default: the attribute's natural field, ``color`` being linear).
    """
    attr = mesh.attributes[name]
    data_type = attr.data_type
    field = field or _ATTRIBUTE_FIELD[data_type]
    width = _ATTRIBUTE_WIDTH.get(data_type, 1)
    out = np.empty(len(attr.data) * width, dtype=_ATTRIBUTE_DTYPE.get(data_type, np.float32))
    attr.data.foreach_get(field, out)
    return out.reshape(-1, width) if width > 1 else out


def vertex_positions(mesh: bpy.types.Mesh) -> np.ndarray:
    """(N, 3) float32 local vertex positions."""
    return get_point_attribute(mesh, "position")


def quad_mesh(name: str, corners_local, uvs) -> bpy.types.Mesh:
    """One quad face with a UV map.

    Parameters
    ----------
    corners_local : array_like (4, 3)
        The corners in counter-clockwise order seen from above (the face normal points up).
    uvs : array_like (4, 2)
        UV of each corner.
    """
    corners = np.asarray(corners_local, dtype=np.float64).reshape(4, 3)
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(corners.tolist(), [], [(0, 1, 2, 3)])  # four vertices: no loop to avoid
    uv = mesh.uv_layers.new(name="UVMap")
    uv.data.foreach_set("uv", np.ascontiguousarray(uvs, dtype=np.float32).ravel())
    mesh.update()
    return mesh


def polyline_curve(name: str, points_local) -> bpy.types.Curve:
    """A 3-D curve with one poly spline through ``points_local`` (N, 3)."""
    pts = np.asarray(points_local, dtype=np.float32).reshape(-1, 3)
    curve = bpy.data.curves.new(name, type="CURVE")
    curve.dimensions = "3D"
    spline = curve.splines.new("POLY")
    spline.points.add(pts.shape[0] - 1)
    co = np.ones((pts.shape[0], 4), dtype=np.float32)  # x, y, z, w
    co[:, :3] = pts
    spline.points.foreach_set("co", co.ravel())
    return curve


def curve_points(curve: bpy.types.Curve) -> np.ndarray:
    """(N, 3) float32 points of the first spline of a curve."""
    pts = curve.splines[0].points
    co = np.empty(len(pts) * 4, dtype=np.float32)
    pts.foreach_get("co", co)
    return co.reshape(-1, 4)[:, :3]


def packed_image(name: str, rgba8) -> bpy.types.Image:
    """A new sRGB 8-bit image from a top-row-first array, packed into the .blend (as PNG).

    Parameters
    ----------
    name : str
        The name; the caller removes an older image of that name first (re-import).
    rgba8 : ndarray of uint8 (h, w, 4)
        Row 0 is the *top* of the picture (raster order); Blender's rows start at the bottom,
        so the rows are flipped here.
    """
    a = np.asarray(rgba8, dtype=np.uint8)
    h, w = a.shape[:2]
    img = bpy.data.images.new(name, w, h, alpha=True, float_buffer=False)
    img.colorspace_settings.name = "sRGB"
    img.alpha_mode = "STRAIGHT"
    img.pixels.foreach_set((a[::-1].astype(np.float32) / np.float32(255.0)).ravel())
    img.update()
    img.pack()
    return img


def file_image(name: str, path, pack: bool = False) -> bpy.types.Image:
    """The image ``name`` showing the file ``path``, reused by name and reloaded.

    A re-run never makes "name.001": the image of that name is pointed at ``path`` again (and
    unpacked first if it was packed). An image of that name not made from a file (generated,
    or the user's own) is renamed "<name> (not Spectral BRDF)" and kept.

    Parameters
    ----------
    pack : bool
        Pack the file into the .blend (batch mode: the .blend carries the figures).
    """
    img = bpy.data.images.get(name)
    if img is not None and img.source != "FILE":
        img.name = name + " (not Spectral BRDF)"
        img = None
    if img is None:
        img = bpy.data.images.load(str(path), check_existing=False)
        img.name = name
    else:
        if img.packed_file is not None:
            img.unpack(method="REMOVE")
        img.filepath = str(path)
        img.reload()
    if pack:
        img.pack()
    return img


def image_pixels(img: bpy.types.Image) -> np.ndarray:
    """(h, w, channels) float32 pixels of an image, row 0 at the *top* (raster order)."""
    w, h = img.size
    c = img.channels
    out = np.empty(w * h * c, dtype=np.float32)
    img.pixels.foreach_get(out)
    return out.reshape(h, w, c)[::-1]

