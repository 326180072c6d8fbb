# SPDX-License-Identifier: GPL-3.0-or-later
"""Point clouds: LAS/LAZ (laspy + lazrs), PLY binary/ASCII (plyfile), XYZ/CSV text.

Positions are float64 and relative to a local origin (``local = world - origin``).
Colour is float32 0-1. Rules, per format:

* LAS/LAZ colour is 16-bit by the specification, but many writers store 8-bit values in
  the 16-bit fields. If every R, G and B value of the file is <= 255 the colour is taken as
  8-bit (divided by 255), otherwise as 16-bit (divided by 65535).
* PLY colour: integer properties are divided by their type's maximum (uchar 255, ushort
  65535); float colour is taken as 0-1 if it is <= 1, else as 0-255.
* Text colour: values all <= 1 are 0-1, all <= 255 are 8-bit, larger are 16-bit.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import atomic_output
from .guard import check_counts, las_header_check, library_errors, regular_file
from ..limits import cloud_point_count

__all__ = ["PointCloud", "read_point_cloud", "write_ply", "write_las", "POINT_CLOUD_SUFFIXES",
           "LAS_SUFFIXES", "PLY_SUFFIXES", "TEXT_POINT_CLOUD_SUFFIXES"]

# The suffixes read_point_cloud reads, by reader (lower case); everything else imports these.
LAS_SUFFIXES = (".las", ".laz")
PLY_SUFFIXES = (".ply",)
TEXT_POINT_CLOUD_SUFFIXES = (".xyz", ".csv", ".txt", ".pts")
POINT_CLOUD_SUFFIXES = LAS_SUFFIXES + PLY_SUFFIXES + TEXT_POINT_CLOUD_SUFFIXES
MAX_COORDINATE_M = 1.0e9  # 25 x the Earth's circumference: larger is no projected coordinate

_NORMAL_NAMES = (("normalx", "normaly", "normalz"), ("normal_x", "normal_y", "normal_z"),
                 ("nx", "ny", "nz"))
_CLASS_NAMES = ("classification", "class", "label", "scalar_classification")


@dataclass(frozen=True, eq=False)
class PointCloud:
    """Points in a local frame: world = ``xyz + origin``.

    Attributes
    ----------
    xyz : ndarray float64 (N, 3)
        Local coordinates, ``world - origin``.
    origin : ndarray float64 (3,)
    rgb : ndarray float32 (N, 3) in 0-1, or None
    classification : ndarray uint8 (N,), or None
    normals : ndarray float32 (N, 3), or None
    path : pathlib.Path or None
    metadata : dict
        Extension: format, point format, colour rule, CRS text, etc.
    """

    xyz: np.ndarray
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rgb: np.ndarray | None = None
    classification: np.ndarray | None = None
    normals: np.ndarray | None = None
    path: Path | None = None
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        xyz = np.asarray(self.xyz, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise ValueError(f"xyz must be (N, 3), got {xyz.shape}")
        n = xyz.shape[0]
        object.__setattr__(self, "xyz", xyz)
        object.__setattr__(self, "origin", np.asarray(self.origin, dtype=np.float64).reshape(3))
        for name, dt, shape in (("rgb", np.float32, (n, 3)), ("normals", np.float32, (n, 3)),
                                ("classification", np.uint8, (n,))):
            v = getattr(self, name)
            if v is not None:
                v = np.asarray(v, dtype=dt)
                if v.shape != shape:
                    raise ValueError(f"{name} must be {shape}, got {v.shape}")
                object.__setattr__(self, name, v)

    def __len__(self) -> int:
        return self.xyz.shape[0]

    @property
    def count(self) -> int:
        return self.xyz.shape[0]

    @property
    def world(self) -> np.ndarray:
        """World coordinates (N, 3) float64."""
        return self.xyz + self.origin

    def bounds_world(self) -> tuple[np.ndarray, np.ndarray]:
        """(min, max) world corner, each (3,)."""
        if self.count == 0:
            return np.full(3, np.nan), np.full(3, np.nan)
        return self.xyz.min(axis=0) + self.origin, self.xyz.max(axis=0) + self.origin


def _resolve_origin(xyz_world: np.ndarray, origin) -> np.ndarray:
    if origin is None:
        return np.zeros(3)
    if isinstance(origin, str):
        if origin != "auto":
            raise ValueError(f"origin must be None, 'auto' or 3 numbers, got {origin!r}")
        return np.floor(np.array([xyz_world[:, i].min() for i in range(3)]))
    o = np.asarray(origin, dtype=np.float64).ravel()
    if o.size != 3 or not np.all(np.isfinite(o)):
        raise ValueError("origin must have 3 finite numbers")
    return o


def _finish(path: Path, xyz_world: np.ndarray, origin, **kw) -> PointCloud:
    """Validate, shift to the local origin in place, wrap."""
    if xyz_world.shape[0] == 0:
        raise InputError(path, "point cloud has no points")
    if not np.isfinite(xyz_world).all():
        raise InputError(path, "point cloud has non-finite coordinates")
    lo = np.array([xyz_world[:, i].min() for i in range(3)])  # column by column: 8x faster
    hi = np.array([xyz_world[:, i].max() for i in range(3)])
    big = float(max(-lo.min(), hi.max()))  # = max |coordinate|
    if big > MAX_COORDINATE_M:
        raise InputError(path, f"a coordinate is {big:.3g}: beyond {MAX_COORDINATE_M:.0e}, not a "
                               "map coordinate in metres or feet (damaged file or wrong scale?)")
    o = np.floor(lo) if isinstance(origin, str) and origin == "auto" else _resolve_origin(
        xyz_world, origin)
    if np.any(o != 0):
        xyz_world -= o  # the array is ours (a fresh copy from the reader)
    return PointCloud(xyz=xyz_world, origin=o, path=path, **kw)


def _classes(path: Path, values) -> np.ndarray:
    """Classification codes as uint8, refusing values a uint8 cannot hold exactly (a cast
    would wrap 256 to 0 and -1 to 255, or truncate 2.5, without a word)."""
    v = np.asarray(values)
    if v.dtype == np.uint8:
        return v
    f = v.astype(np.float64)
    bad = ~((f >= 0) & (f <= 255) & (f == np.round(f)))
    if bad.any():
        raise InputError(path, f"classification {f[bad][0]:g} is not a whole number in 0-255 "
                               "(is that column an intensity or a scalar field?)")
    return f.astype(np.uint8)


def _columns(fields, dtype) -> np.ndarray:
    """Stack 1-D columns (e.g. structured-array fields) into a new (N, k) array of dtype."""
    out = np.empty((len(fields[0]), len(fields)), dtype=dtype)
    for i, f in enumerate(fields):
        out[:, i] = f
    return out


def read_point_cloud(path, origin=None, *, attributes: bool = True) -> PointCloud:
    """Read a LAS, LAZ, PLY or XYZ/CSV/TXT point cloud.

    Parameters
    ----------
    path : path-like
    origin : None, "auto" or 3 numbers
        None keeps world coordinates (origin 0); "auto" uses the floor of the minimum
        (to 1 m) of each axis; 3 numbers are used as given. ``xyz = world - origin``.
    attributes : bool
        False: positions only (``rgb``, ``classification`` and ``normals`` None). A LAZ of
        point format 6-10 then decompresses only its x, y and z layers (lazrs' selective
        decompression: the pipeline's read, ~25 % faster); positions are the same either way.

    Returns
    -------
    PointCloud

    Raises
    ------
    InputError
        Missing file, unknown suffix, unreadable or malformed file, no points, no x/y/z.
    """
    p = regular_file(path)
    suffix = p.suffix.lower()
    if suffix in LAS_SUFFIXES:
        las_header_check(p)  # counts against the file size
        _check_memory(p)  # a LAZ's points against the memory
    if suffix in LAS_SUFFIXES:
        return _read_las(p, origin, attributes)
    if suffix in PLY_SUFFIXES:
        return _positions_only(_read_ply(p, origin), attributes)
    if suffix in TEXT_POINT_CLOUD_SUFFIXES:
        return _positions_only(_read_text(p, origin), attributes)
    raise InputError(p, f"unknown point cloud suffix {p.suffix!r} (LAS, LAZ, PLY, XYZ, CSV, TXT)")


def _positions_only(cloud: PointCloud, attributes: bool) -> PointCloud:
    if attributes:
        return cloud
    return PointCloud(xyz=cloud.xyz, origin=cloud.origin, path=cloud.path,
                      metadata=cloud.metadata)


def _check_memory(p: Path) -> None:
    """Refuse a cloud whose header's point count cannot fit in the physical memory, before
    the library allocates it (a survey's smaller ``[limits] memory_gb`` is checked by the
    pipeline, ``core.limits.check_run``)."""
    from ..limits import check_cloud_memory, physical_memory_bytes

    n, record = cloud_point_count(p)
    phys = physical_memory_bytes()
    if phys:
        check_cloud_memory(p, n, record, budget_bytes=phys)


# -- LAS / LAZ -----------------------------------------------------------------------------
def _rgb_16bit(r, g, b) -> tuple[np.ndarray, str]:
    rgb = _columns([np.asarray(r), np.asarray(g), np.asarray(b)], np.float32)
    if rgb.size and float(rgb.max()) <= 255.0:
        rgb /= np.float32(255.0)
        return rgb, "8-bit values in 16-bit fields (/255)"
    rgb /= np.float32(65535.0)
    return rgb, "16-bit (/65535)"


def _read_las(p: Path, origin, attributes: bool = True) -> PointCloud:
    import laspy

    selection = (laspy.DecompressionSelection.all() if attributes
                 else laspy.DecompressionSelection.base().decompress_z())
    try:
        with library_errors(p, "LAS/LAZ file", parsing=True):
            las = laspy.read(str(p), decompression_selection=selection)
    except ValueError as exc:
        raise InputError(p, f"not a readable LAS/LAZ file ({exc})") from None
    h = las.header
    if len(las.points) == 0:
        raise InputError(p, "LAS file has no points")
    scales, offsets = np.asarray(h.scales, float), np.asarray(h.offsets, float)
    if not (np.isfinite(scales).all() and (scales != 0).all() and np.isfinite(offsets).all()):
        raise InputError(p, f"LAS header scales {scales.tolist()} / offsets {offsets.tolist()} "
                            "are not finite non-zero numbers (damaged header)")
    with np.errstate(over="ignore", invalid="ignore"):  # checked by _finish: one line
        # laspy's own scaling (X * scale + offset), written straight into the columns
        xyz = np.empty((len(las.points), 3), dtype=np.float64)
        for i, name in enumerate("XYZ"):
            np.multiply(np.asarray(las[name]), scales[i], out=xyz[:, i])
            xyz[:, i] += offsets[i]
    dims = set(las.point_format.dimension_names)
    meta = {"format": "LAZ" if p.suffix.lower() == ".laz" else "LAS",
            "version": str(h.version), "point_format": int(h.point_format.id),
            "scales": np.asarray(h.scales).tolist(), "offsets": np.asarray(h.offsets).tolist(),
            "fields": sorted(dims)}
    rgb = None
    if not attributes:
        return _finish(p, xyz, origin, metadata=meta)
    if {"red", "green", "blue"} <= dims:
        rgb, meta["rgb_rule"] = _rgb_16bit(las.red, las.green, las.blue)
    cls = np.asarray(las.classification, dtype=np.uint8) if "classification" in dims else None
    extra = {n.lower(): n for n in las.point_format.extra_dimension_names}
    normals = None
    for names in _NORMAL_NAMES:
        if all(n in extra for n in names):
            normals = _columns([np.asarray(las[extra[n]]) for n in names], np.float32)
            break
    for vlr in h.vlrs:  # the WKT text, without needing pyproj to parse it
        wkt = getattr(vlr, "string", None)
        if isinstance(wkt, str) and wkt.strip():
            meta["crs"] = wkt.strip().strip("\x00")
            break
    return _finish(p, xyz, origin, rgb=rgb, classification=cls, normals=normals, metadata=meta)


# -- PLY -----------------------------------------------------------------------------------
def _ply_vertex(p: Path):
    """(vertex structured array, comments, text flag) read fast.

    plyfile parses the header. The vertex element is then read directly: binary with
    numpy (plyfile would also decode every face list, slowly, when only vertices are needed),
    ASCII with ``numpy.loadtxt`` (plyfile parses ASCII line by line in Python, ~25 s for
    5 M points). Vertex elements with list properties fall back to plyfile's reader.
    """
    import plyfile

    try:
        with library_errors(p, "PLY file", parsing=True), open(p, "rb") as fh:
            ply = plyfile.PlyData._parse_header(fh)
            data_start = fh.tell()
    except (ValueError, IndexError, KeyError) as exc:
        raise InputError(p, f"not a readable PLY file ({exc})") from None
    names = [e.name for e in ply.elements]
    if "vertex" not in names:
        raise InputError(p, "PLY file has no 'vertex' element")
    k = names.index("vertex")
    vertex = ply.elements[k]
    before = ply.elements[:k]
    has_list = any(isinstance(q, plyfile.PlyListProperty) for e in [vertex, *before]
                   for q in e.properties)
    _check_ply_counts(p, ply, data_start)
    if has_list:
        try:
            with library_errors(p, "PLY file", parsing=True):
                full = plyfile.PlyData.read(str(p))
        except ValueError as exc:
            raise InputError(p, f"malformed PLY data ({exc})") from None
        return full["vertex"].data, list(ply.comments), ply.text
    n = vertex.count
    if ply.text:
        skip = sum(e.count for e in before)
        with open(p, "rb") as fh:
            fh.seek(data_start)
            text = io.TextIOWrapper(fh, encoding="ascii", errors="replace")
            try:
                with warnings.catch_warnings():
                    # blank lines: the row count below says what is missing, in one line
                    warnings.filterwarnings("ignore", "Input line", UserWarning)
                    warnings.filterwarnings("ignore", "loadtxt: input contained no data")
                    arr = np.loadtxt(text, dtype=vertex.dtype("="), skiprows=skip, max_rows=n,
                                     ndmin=1)
            except ValueError as exc:
                raise InputError(p, f"malformed ASCII PLY vertex data ({exc})") from None
        if arr.shape[0] != n:
            raise InputError(p, f"PLY header says {n} vertices, the file has {arr.shape[0]}")
        return arr, list(ply.comments), True
    dt = vertex.dtype(ply.byte_order)
    offset = data_start + sum(e.count * e.dtype(ply.byte_order).itemsize for e in before)
    need = offset + n * dt.itemsize
    size = p.stat().st_size
    if size < need:
        raise InputError(p, f"PLY data is shorter than its header says ({size} bytes, "
                            f"{n} vertices need {need})")
    arr = np.fromfile(p, dtype=dt, count=n, offset=offset)
    return arr, list(ply.comments), False


def _check_ply_counts(p: Path, ply, data_start: int) -> None:
    """Every element's count x its smallest record against the bytes after the header, before
    anything is allocated (binary: the fixed properties' bytes plus one count byte per list;
    ASCII: two characters, a digit and a separator, per value)."""
    import plyfile

    available = p.stat().st_size - data_start
    need = 0
    for e in ply.elements:
        if ply.text:
            per = 2 * len(e.properties)
        else:
            per = 0
            for q in e.properties:
                if isinstance(q, plyfile.PlyListProperty):
                    per += np.dtype(q.list_dtype()[0]).itemsize
                else:
                    per += np.dtype(q.dtype()).itemsize
        check_counts(p, e.count, per, available - need, f"'{e.name}' elements")
        need += e.count * per


def _read_ply(p: Path, origin) -> PointCloud:
    v, comments, text = _ply_vertex(p)
    names = {n.lower(): n for n in (v.dtype.names or ())}
    if not {"x", "y", "z"} <= set(names):
        raise InputError(p, "PLY vertex element has no x, y, z properties")
    xyz = _columns([v[names[c]] for c in "xyz"], np.float64)
    meta = {"format": "PLY ascii" if text else "PLY binary", "fields": list(v.dtype.names),
            "comments": comments}
    rgb = None
    for trio in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if all(c in names for c in trio):
            cols = [v[names[c]] for c in trio]
            dt = cols[0].dtype
            rgb = _columns(cols, np.float32)
            if np.issubdtype(dt, np.integer):
                div = float(np.iinfo(dt).max)
                meta["rgb_rule"] = f"{dt} colour (/{div:g})"
            else:
                div = 1.0 if rgb.size == 0 or float(np.nanmax(rgb)) <= 1.0 else 255.0
                meta["rgb_rule"] = "float colour " + ("0-1" if div == 1.0 else "0-255 (/255)")
            if div != 1.0:
                rgb /= np.float32(div)
            break
    normals = None
    for trio in _NORMAL_NAMES:
        if all(c in names for c in trio):
            normals = _columns([v[names[c]] for c in trio], np.float32)
            break
    cls = None
    for c in _CLASS_NAMES:
        if c in names:
            cls = _classes(p, v[names[c]])
            break
    return _finish(p, xyz, origin, rgb=rgb, classification=cls, normals=normals, metadata=meta)


# -- text ----------------------------------------------------------------------------------
_TEXT_LAYOUTS = {  # column count without a header -> names (x y z [r g b] [nx ny nz] [class])
    3: ("x", "y", "z"),
    4: ("x", "y", "z", "classification"),
    6: ("x", "y", "z", "r", "g", "b"),
    7: ("x", "y", "z", "r", "g", "b", "classification"),
    9: ("x", "y", "z", "r", "g", "b", "nx", "ny", "nz"),
    10: ("x", "y", "z", "r", "g", "b", "nx", "ny", "nz", "classification"),
}
_TEXT_ALIASES = {"red": "r", "green": "g", "blue": "b", "normal_x": "nx", "normal_y": "ny",
                 "normal_z": "nz", "normalx": "nx", "normaly": "ny", "normalz": "nz",
                 "class": "classification", "label": "classification",
                 "scalar_classification": "classification"}


def _read_text(p: Path, origin) -> PointCloud:
    """x y z [r g b] [nx ny nz] [classification], whitespace or comma separated; an optional
    first line names the columns (any order, CloudCompare's ``//X Y Z`` too)."""
    try:
        with open(p, "r", encoding="utf-8", errors="replace") as fh:
            first = ""
            skip = 0
            for line in fh:
                skip += 1
                if line.strip() and not line.lstrip().startswith("#"):
                    first = line
                    break
    except OSError as exc:
        raise InputError(p, f"cannot read: {exc.strerror or exc}") from None
    if not first:
        raise InputError(p, "point cloud has no points")
    delim = "," if "," in first else (";" if ";" in first else None)
    tokens = [t.strip() for t in (first.split(delim) if delim else first.split())]
    try:
        [float(t) for t in tokens]
        header = None
        skip -= 1
    except ValueError:
        header = [_TEXT_ALIASES.get(t.lstrip("/#").strip().lower(), t.lstrip("/#").strip().lower())
                  for t in tokens]
    try:
        with warnings.catch_warnings():
            # an empty body is reported below as "no points", not as numpy's UserWarning
            warnings.filterwarnings("ignore", "loadtxt: input contained no data")
            data = np.loadtxt(p, delimiter=delim, dtype=np.float64, skiprows=skip, ndmin=2,
                              comments="#")
    except ValueError as exc:
        raise InputError(p, f"point values are not numeric columns ({exc})") from None
    if data.shape[0] == 0:
        raise InputError(p, "point cloud has no points")
    ncol = data.shape[1]
    if header is None:
        if ncol not in _TEXT_LAYOUTS:
            raise InputError(p, f"{ncol} columns and no header line: expected 3, 4, 6, 7, 9 or 10 "
                                "(x y z [r g b] [nx ny nz] [classification]) or a header naming them")
        header = list(_TEXT_LAYOUTS[ncol])
    if len(header) != ncol:
        raise InputError(p, f"header names {len(header)} columns but the rows have {ncol}")
    col = {name: i for i, name in enumerate(header)}
    if not {"x", "y", "z"} <= set(col):
        raise InputError(p, "header does not name x, y and z columns")
    xyz = data[:, [col["x"], col["y"], col["z"]]]
    meta = {"format": "text", "fields": header}
    rgb = None
    if {"r", "g", "b"} <= set(col):
        c = data[:, [col["r"], col["g"], col["b"]]]
        m = float(np.nanmax(c)) if c.size else 0.0
        div = 1.0 if m <= 1.0 else (255.0 if m <= 255.0 else 65535.0)
        meta["rgb_rule"] = {1.0: "0-1", 255.0: "8-bit (/255)", 65535.0: "16-bit (/65535)"}[div]
        rgb = (c / div).astype(np.float32)
    normals = None
    if {"nx", "ny", "nz"} <= set(col):
        normals = data[:, [col["nx"], col["ny"], col["nz"]]].astype(np.float32)
    cls = _classes(p, data[:, col["classification"]]) if "classification" in col else None
    return _finish(p, xyz, origin, rgb=rgb, classification=cls, normals=normals, metadata=meta)


# -- writers -------------------------------------------------------------------------------
def _rgb8(rgb: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(np.asarray(rgb, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)


def write_ply(path, cloud: PointCloud, binary: bool = True, local: bool = False) -> Path:
    """Write a PLY point cloud atomically.

    Parameters
    ----------
    binary : bool
        Binary little-endian (default) or ASCII.
    local : bool
        False (default): world coordinates as double. True: local coordinates as float
        (for Blender), with the origin recorded in a ``comment origin X Y Z`` line.

    Colour is written as uchar 0-255, normals as float nx/ny/nz, classes as uchar.
    """
    import plyfile

    p = Path(path)
    n = cloud.count
    fields = [("x", "f4" if local else "f8"), ("y", "f4" if local else "f8"),
              ("z", "f4" if local else "f8")]
    if cloud.rgb is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if cloud.normals is not None:
        fields += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    if cloud.classification is not None:
        fields += [("classification", "u1")]
    v = np.empty(n, dtype=fields)
    xyz = cloud.xyz if local else cloud.world
    v["x"], v["y"], v["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if cloud.rgb is not None:
        c = _rgb8(cloud.rgb)
        v["red"], v["green"], v["blue"] = c[:, 0], c[:, 1], c[:, 2]
    if cloud.normals is not None:
        v["nx"], v["ny"], v["nz"] = cloud.normals[:, 0], cloud.normals[:, 1], cloud.normals[:, 2]
    if cloud.classification is not None:
        v["classification"] = cloud.classification
    comments = ["written by spectral_brdf"]
    if local:
        comments.append("origin " + " ".join(repr(float(o)) for o in cloud.origin))
    ply = plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")], text=not binary,
                          byte_order="<", comments=comments)
    with atomic_output(p) as (tmp,):
        with open(tmp, "wb") as fh:
            ply.write(fh)
    return p


def write_las(path, cloud: PointCloud, scale_m: float = 0.001) -> Path:
    """Write LAS 1.4 (``.las``) or LAZ (``.laz``, lazrs) atomically.

    Point format 7 (with RGB) or 6 (without). Coordinates are stored as integers of
    ``scale_m`` (1 mm) around offsets at the floor of the minimum (to 1 km), which keeps
    mm precision for coordinates such as 6e5 / 4.5e6 (plain int32 at 1 mm without an offset
    would overflow at 2.1e6 m); the scale grows by 10x only if the extent needs it.
    Colour is 16-bit (0-1 x 65535); normals go to NormalX/NormalY/NormalZ extra dims.
    """
    import laspy

    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in (".las", ".laz"):
        raise ValueError("write_las needs a .las or .laz path")
    world = cloud.world
    if world.shape[0] == 0:
        raise ValueError("cannot write a LAS file with no points")
    lo, hi = world.min(axis=0), world.max(axis=0)
    offsets = np.floor(lo / 1000.0) * 1000.0
    scale = float(scale_m)
    while np.max(hi - offsets) / scale > 2**31 - 2:
        scale *= 10.0
    pf = 7 if cloud.rgb is not None else 6
    header = laspy.LasHeader(point_format=pf, version="1.4")
    header.scales = np.array([scale] * 3)
    header.offsets = offsets
    if cloud.normals is not None:
        header.add_extra_dims([laspy.ExtraBytesParams(name=n, type=np.float32)
                               for n in ("NormalX", "NormalY", "NormalZ")])
    las = laspy.LasData(header)
    las.x, las.y, las.z = world[:, 0], world[:, 1], world[:, 2]
    if cloud.rgb is not None:
        c = np.clip(np.rint(np.asarray(cloud.rgb, dtype=np.float64) * 65535.0), 0, 65535)
        las.red, las.green, las.blue = (c[:, i].astype(np.uint16) for i in range(3))
    if cloud.classification is not None:
        las.classification = cloud.classification
    if cloud.normals is not None:
        las.NormalX, las.NormalY, las.NormalZ = (cloud.normals[:, i] for i in range(3))
    with atomic_output(p) as (tmp,):
        with open(tmp, "wb") as fh:
            las.write(fh, do_compress=suffix == ".laz",
                      laz_backend=laspy.LazBackend.Lazrs if suffix == ".laz" else None)
    return p
