# SPDX-License-Identifier: GPL-3.0-or-later
"""What the operators read and parse before any Blender data is touched (no bpy here, so the
core tests import it): the import's phase 1 (a point cloud, a swath's footprint and preview,
a whole survey) and the panel's values turned into survey values.

The suffixes are the readers' own (core.io.pointcloud, core.io.cube); the file browser and a
drop onto the viewport take the part of them named here: a swath is picked by its header (or
GeoTIFF), and the generic text suffix .txt is left to other importers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..core.io.cube import CUBE_SUFFIXES
from ..core.io.pointcloud import POINT_CLOUD_SUFFIXES

POINT_CLOUD_DROP_SUFFIXES = tuple(s for s in POINT_CLOUD_SUFFIXES if s != ".txt")
SWATH_SUFFIXES = CUBE_SUFFIXES
SWATH_DROP_SUFFIXES = (".hdr", ".tif", ".tiff")
SURVEY_SUFFIXES = (".toml",)
SETTINGS = "Spectral BRDF settings"  # the "file" named by InputErrors about panel values


@dataclass(frozen=True, eq=False)
class SwathData:
    """A swath ready to become a plane: its footprint, preview and metadata."""

    path: Path
    name: str
    corners_xy: np.ndarray  # (4, 2) world map coordinates, counter-clockwise seen from above
    uvs: np.ndarray  # (4, 2)
    rgba8: np.ndarray  # (h, w, 4) uint8 sRGB, row 0 = raster row 0
    metadata: dict = field(default_factory=dict)


def _check_suffix(path: Path, suffixes, what: str) -> None:
    from ..core.errors import InputError

    if path.suffix.lower() not in suffixes:
        raise InputError(path, f"not {what} (expected {', '.join(suffixes)})")


def read_cloud(path, origin):
    """Read a point cloud with ``origin`` (None: the cloud's own ``"auto"`` origin)."""
    from ..core.io.pointcloud import read_point_cloud

    p = Path(path)
    _check_suffix(p, POINT_CLOUD_SUFFIXES, "a point cloud file")
    return read_point_cloud(p, origin="auto" if origin is None else tuple(origin))


@dataclass(frozen=True, eq=False)
class CloudStats:
    """Bounds and mean of a cloud's local coordinates, computed once (float64 (3,) each)."""

    lo: np.ndarray
    hi: np.ndarray
    mean: np.ndarray
    count: int


def cloud_stats(xyz) -> CloudStats:
    """Min, max and mean per axis of (N, 3) points in one pass each.

    A reduction along axis 0 of an (N, 3) array runs numpy's slow strided loop (~0.15 s for 5 M
    points); viewing the rows as a (N / k, 3 k) block makes it an element-wise reduction over
    contiguous rows, then the (3 k,) result folds back to (3,).
    """
    a = np.ascontiguousarray(xyz).reshape(-1, 3)
    n = a.shape[0]
    k = 1024
    whole = (n // k) * k
    parts_lo, parts_hi, total = [], [], np.zeros(3)
    if whole:
        blocks = a[:whole].reshape(-1, 3 * k)
        parts_lo.append(blocks.min(axis=0).reshape(k, 3).min(axis=0))
        parts_hi.append(blocks.max(axis=0).reshape(k, 3).max(axis=0))
        total += blocks.sum(axis=0, dtype=np.float64).reshape(k, 3).sum(axis=0)
    if whole < n:
        rest = a[whole:]
        parts_lo.append(rest.min(axis=0))
        parts_hi.append(rest.max(axis=0))
        total += rest.sum(axis=0, dtype=np.float64)
    lo = np.min(parts_lo, axis=0).astype(np.float64)
    hi = np.max(parts_hi, axis=0).astype(np.float64)
    return CloudStats(lo=lo, hi=hi, mean=total / max(n, 1), count=n)


def auto_radius_m(stats: CloudStats) -> float:
    """Half the mean point spacing over the cloud's horizontal bounding box."""
    area = max(float((stats.hi[0] - stats.lo[0]) * (stats.hi[1] - stats.lo[1])), 1e-6)
    return float(0.5 * math.sqrt(area / max(stats.count, 1)))


def cloud_metadata(cloud, stats: CloudStats) -> dict:
    o = cloud.origin
    meta = {"points": int(cloud.count), "origin_m": o.tolist(),
            "bounds_min_m": (stats.lo + o).tolist(), "bounds_max_m": (stats.hi + o).tolist(),
            "mean_m": (stats.mean + o).tolist(),
            "has_colour": cloud.rgb is not None, "has_classes": cloud.classification is not None,
            "has_normals": cloud.normals is not None}
    for key in ("format", "rgb_rule", "point_format", "crs"):
        if key in cloud.metadata:
            meta[key] = cloud.metadata[key]
    return meta


def read_swath(path, name: str | None = None, mode: str = "true", max_size_px: int = 1024) -> SwathData:
    """Open a cube lazily, check its map transform and compute its preview (streamed).

    Raises
    ------
    InputError
        Not a cube, no ``map info``/geotransform, no wavelengths.
    """
    from ..core.errors import InputError
    from ..core.io.cube import open_cube
    from ..core.preview import encode_srgb8, swath_preview

    p = Path(path)
    _check_suffix(p, SWATH_SUFFIXES, "a hyperspectral cube (ENVI header or GeoTIFF)")
    with open_cube(p) as cube:
        t = cube.transform
        if t is None:
            raise InputError(p, "has no map info (no georeferencing): cannot place the swath "
                                "on the ground")
        if t.determinant == 0.0:
            raise InputError(p, "has a degenerate map transform")
        prev = swath_preview(cube, mode, max_size_px=max_size_px)
        rows, cols = prev.covered_shape
        pix = np.array([[0, 0], [cube.samples, 0], [cube.samples, cube.lines], [0, cube.lines]],
                       dtype=np.float64)
        x, y = t.pixel_to_map(pix[:, 0], pix[:, 1])
        uvs = np.column_stack([pix[:, 0] / cols, 1.0 - pix[:, 1] / rows])
        corners = np.column_stack([x, y])
        if t.determinant < 0:  # north-up: the pixel order runs clockwise seen from above
            corners, uvs = corners[::-1], uvs[::-1]
        wl = cube.wavelengths_nm
        meta = {"lines": int(cube.lines), "samples": int(cube.samples), "bands": int(cube.bands),
                "interleave": cube.interleave, "data_type": str(cube.dtype),
                "wavelength_range_nm": None if wl is None else [float(np.nanmin(wl)), float(np.nanmax(wl))],
                "transform": list(t.to_gdal()), "pixel_size_m": list(t.pixel_size_m),
                "footprint_m": [list(map(float, c)) for c in corners],
                "preview": {"mode": prev.mode, "factor": prev.factor,
                            "width": int(prev.rgba.shape[1]), "height": int(prev.rgba.shape[0]),
                            "note": prev.weights.note}}
        for key in ("epsg", "crs", "map info"):
            value = cube.metadata.get(key)
            if isinstance(value, (str, int, float)):
                meta[key] = value
        rgba8 = encode_srgb8(prev.rgba)
    return SwathData(path=p, name=name or p.stem, corners_xy=corners, uvs=uvs, rgba8=rgba8,
                     metadata=meta)


@dataclass(frozen=True, eq=False)
class SurveyData:
    survey: object  # core.io.survey.Survey
    cloud: object  # core.io.pointcloud.PointCloud (local to the origin used)
    swaths: tuple  # SwathData per swath, survey order
    flight_paths: tuple  # (swath name, flight name, (N, 3) world points, metadata) per swath
    suns: tuple  # (flight name, elevation_deg, azimuth_deg, w_i (3,)) per flight


def read_survey(path, origin, mode: str = "true", max_size_px: int = 1024) -> SurveyData:
    """Validate a survey and read everything it names (the cube stays on disk).

    Raises
    ------
    InputError
        Any mistake in the survey or the files it names.
    """
    from ..core.io.survey import SensorLine, load_survey
    from ..core.sensor import read_trajectory_csv
    from ..core.solar import sun_vector

    p = Path(path)
    _check_suffix(p, SURVEY_SUFFIXES, "a survey file")
    survey = load_survey(p)
    cloud = read_cloud(survey.point_cloud.path, origin)
    swaths, paths = [], []
    for flight in survey.flights:
        for sw in flight.swaths:
            swaths.append(read_swath(sw.path, sw.name, mode, max_size_px))
            s = sw.sensor
            if isinstance(s, SensorLine):
                pts = np.array([[*s.line_start_xy, s.altitude_m], [*s.line_end_xy, s.altitude_m]])
                meta = {"line_start": list(s.line_start_xy), "line_end": list(s.line_end_xy),
                        "altitude_m": float(s.altitude_m)}
            else:
                pts = read_trajectory_csv(s.path)
                meta = {"trajectory": str(s.path)}
            meta.update(flight=flight.name, swath=sw.name)
            paths.append((sw.name, flight.name, pts, meta))
    suns = []
    for flight in survey.flights:
        elevation, azimuth = flight.sun.angles_deg()
        suns.append((flight.name, elevation, azimuth, np.asarray(sun_vector(elevation, azimuth))))
    return SurveyData(survey=survey, cloud=cloud, swaths=tuple(swaths), flight_paths=tuple(paths),
                      suns=tuple(suns))


# --------------------------------------------------------------------------------------------
# Panel values


def parse_edges_deg(text: str) -> tuple[float, ...]:
    """The incident zenith edges of the panel ("0, 20, 40, 60, 80") as floats.

    Raises
    ------
    InputError
        Not numbers, fewer than two, not strictly increasing or outside 0-90 degrees.
    """
    parts = [p for p in text.replace(";", ",").replace(" ", ",").split(",") if p]
    try:
        edges = tuple(float(p) for p in parts)
    except ValueError:
        raise InputError(SETTINGS, f"incident zenith edges '{text}' are not numbers") from None
    if len(edges) < 2:
        raise InputError(SETTINGS, f"incident zenith edges '{text}': give at least two edges")
    if any(b <= a for a, b in zip(edges, edges[1:])):
        raise InputError(SETTINGS, f"incident zenith edges '{text}' must increase strictly")
    if edges[0] < 0.0 or edges[-1] > 90.0:
        raise InputError(SETTINGS, f"incident zenith edges '{text}' must lie within 0-90 degrees")
    return edges
