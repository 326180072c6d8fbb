# SPDX-License-Identifier: GPL-3.0-or-later
"""The survey description (``survey.toml``): parsing and validation.

``load_survey(path)`` reads the file with :mod:`tomllib`, resolves every path relative to the
survey file, checks that the files exist, and validates every value it can check without
opening the data. A user's mistake raises :class:`~core.errors.InputError` naming the survey
file and the key, e.g. ``survey.toml: material 'red roof tile': threshold_rad 2.0 is outside
(0, pi/2]``. Checks that need the data opened (an unknown library spectrum, a reference pixel
outside its swath, a band range outside the sensor's, a footprint missing the cloud, a sun
given by time that is below the horizon) belong to the pipeline.

The format is documented in ``docs/SURVEY.md``.
"""

from __future__ import annotations

import datetime as _dt
import difflib
import math
import os
import re
import tomllib
import unicodedata
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..binning import BinGrid
from ..radiometry import DEFAULT_RADIANCE_UNIT, radiance_unit
from ..errors import InputError

QUANTITIES = ("reflectance", "radiance")
# A material's or swath's slug names a folder or file of the results (materials/<slug>/,
# labels/<slug>.tif) and of the scratch space; file systems refuse names over 255 bytes
# (ENAMETOOLONG), and suffixes and prefixes are added to them.
MAX_NAME_CHARS = 100
# Upper bounds of the [brdf] grid and kNN (docs/SURVEY.md, "Bounds"). The accumulators hold
# count, sum and sum of squares (float64) per cell, band and material, plus the truth and angle
# sums; 20,000 cells x 200 bands x 8 materials is ~0.8 GB of float64 already.
MAX_KNN = 200
MAX_THETA_I_EDGES = 19  # 18 incidence ranges: 5 deg wide over 0-90
MAX_GRID_CELLS = 20_000


def slug(name: str) -> str:
    """Folder-safe name: lowercase ASCII letters, digits and single hyphens.

    Accents are dropped (``"Tuile rouge é"`` -> ``"tuile-rouge-e"``); every run of other
    characters becomes one hyphen; leading and trailing hyphens are removed. The result may be
    empty for a name without letters or digits (``load_survey`` rejects such names).
    """
    ascii_name = unicodedata.normalize("NFKD", str(name)).encode("ascii", "ignore").decode("ascii")
    return re.sub(r"[^a-z0-9]+", "-", ascii_name.lower()).strip("-")


# --------------------------------------------------------------------------------------------
# The survey as frozen dataclasses


@dataclass(frozen=True)
class PointCloudSpec:
    """``[point_cloud]``: the photogrammetric cloud (.las .laz .ply .xyz .csv)."""

    path: Path


@dataclass(frozen=True)
class Sun:
    """A flight's sun position: angles, a time and place, or both (both are kept).

    ``elevation_deg`` / ``azimuth_deg`` (compass, clockwise from grid north) are None when only
    the time form is given; ``time_utc`` (timezone-aware, UTC), ``latitude_deg`` and
    ``longitude_deg`` are None when only the angle form is given.
    """

    elevation_deg: float | None = None
    azimuth_deg: float | None = None
    time_utc: _dt.datetime | None = None
    latitude_deg: float | None = None
    longitude_deg: float | None = None
    site_elevation_m: float = 0.0

    @property
    def has_angles(self) -> bool:
        return self.elevation_deg is not None

    @property
    def has_time(self) -> bool:
        return self.time_utc is not None

    def angles_deg(self) -> tuple[float, float]:
        """(elevation_deg, azimuth_deg): the given angles, else the position at ``time_utc``
        (``core.solar.solar_position``, refracted, at ``site_elevation_m``)."""
        if self.has_angles:
            return float(self.elevation_deg), float(self.azimuth_deg)
        from ..solar import solar_position

        elevation, azimuth = solar_position(self.time_utc, self.latitude_deg, self.longitude_deg,
                                            elevation_m=self.site_elevation_m)
        return float(elevation), float(azimuth)


@dataclass(frozen=True)
class SensorLine:
    """Straight flight line (paper Eq. 3 generalised): the sensor at ``altitude_m`` on the line."""

    line_start_xy: tuple[float, float]
    line_end_xy: tuple[float, float]
    altitude_m: float


@dataclass(frozen=True)
class SensorTrajectory:
    """One sensor position per swath row: CSV with header and columns ``row, x, y, z``."""

    path: Path


@dataclass(frozen=True)
class Swath:
    """``[[flight.swath]]``: one push-broom swath (ENVI or GeoTIFF cube)."""

    name: str
    path: Path
    quantity: str  # "reflectance" or "radiance"
    sensor: SensorLine | SensorTrajectory
    irradiance_csv: Path | None = None  # wavelength_nm, W m-2 nm-1 (required for radiance)
    flight: str = ""
    # radiance swaths: the canonical unit of the values (core.radiometry.RADIANCE_UNITS)
    radiance_unit: str | None = None

    @property
    def slug(self) -> str:
        return slug(self.name)


@dataclass(frozen=True)
class Flight:
    """``[[flight]]``: one sun position and its swaths."""

    name: str
    sun: Sun
    swaths: tuple[Swath, ...]


@dataclass(frozen=True)
class Reference:
    """A material's reference spectrum.

    ``kind`` is ``"library"`` (``library`` file + ``spectrum`` name), ``"csv"`` (``csv`` file
    with wavelength_nm, reflectance) or ``"swath"`` (mean of the pixels within ``radius_px`` of
    0-based ``row``, ``col`` of the swath named ``swath``). Unused fields are None.
    """

    kind: str
    library: Path | None = None
    spectrum: str | None = None
    csv: Path | None = None
    swath: str | None = None
    row: int | None = None
    col: int | None = None
    radius_px: int = 0


@dataclass(frozen=True)
class Material:
    """``[[material]]``; ``label`` is its 1-based position (the id in label rasters)."""

    name: str
    label: int
    threshold_rad: float
    reference: Reference
    display_color: tuple[float, float, float] | None = None

    @property
    def slug(self) -> str:
        return slug(self.name)


@dataclass(frozen=True)
class BrdfSettings:
    """``[brdf]``: band selection and the BRDF grid (defaults: the paper's 4 x 16 x 16)."""

    band_range_nm: tuple[float, float] | None = None  # None: every band of the sensor
    theta_i_edges_deg: tuple[float, ...] = (0.0, 20.0, 40.0, 60.0, 80.0)
    theta_o_bins: int = 16  # uniform over 0-90 deg
    phi_o_bins: int = 16  # uniform over 0-360 deg
    bad_bands: tuple[int, ...] = ()
    knn: int = 30
    report_band_nm: float = 661.0
    min_cell_samples: int = 10

    @property
    def grid(self) -> BinGrid:
        """The BRDF bin grid of these settings."""
        return BinGrid(self.theta_i_edges_deg, self.theta_o_bins, self.phi_o_bins)

    @property
    def theta_o_edges_deg(self) -> np.ndarray:
        return self.grid.theta_o_edges_deg

    @property
    def phi_o_edges_deg(self) -> np.ndarray:
        return self.grid.phi_o_edges_deg


@dataclass(frozen=True)
class GeometrySettings:
    """``[geometry]``: how far the point cloud's support reaches (docs/GEOMETRY.md, "Gaps").

    ``max_point_gap_m``: a swath sample with no cloud point within this horizontal distance
    has no geometry (discarded as ``no_point_cloud``), and the DSM does not bridge gaps wider
    than this. None: derived from the cloud's own spacing (:func:`core.gaps.derived_max_gap_m`).
    """

    max_point_gap_m: float | None = None


@dataclass(frozen=True)
class Limits:
    """``[limits]``: the resource budget of a run (``core.limits``).

    ``memory_gb`` None: half the physical memory (``core.limits.default_memory_budget_bytes``).
    """

    memory_gb: float | None = None


@dataclass(frozen=True)
class TruthSpec:
    """``[truth]``: ground truth of a synthetic survey (``truth.json``)."""

    path: Path


@dataclass(frozen=True)
class RadiometrySettings:
    """``[radiometry]``: how the sky's share of the light is handled (core/sky.py).

    ``sky`` is ``"estimate"`` (measure the sky term from shadowed pixels and remove it before
    the division by ``cos i``), ``"none"`` (direct sun only, the paper's Eq. 5) or ``"auto"``
    (the key left out: estimate where a swath has enough shadowed pixels, else none, and say
    so in summary.json). ``min_shadow_pixels``: shadowed pixels of a material a swath needs.
    """

    sky: str = "auto"
    min_shadow_pixels: int = 200


@dataclass(frozen=True)
class Survey:
    """A validated survey; every path is absolute and exists."""

    path: Path
    name: str
    crs: str | None
    point_cloud: PointCloudSpec
    flights: tuple[Flight, ...]
    materials: tuple[Material, ...]
    brdf: BrdfSettings
    truth: TruthSpec | None = None
    geometry: GeometrySettings = GeometrySettings()
    radiometry: RadiometrySettings = RadiometrySettings()
    limits: Limits = Limits()

    @property
    def swaths(self) -> tuple[Swath, ...]:
        """Every swath of every flight, in file order."""
        return tuple(s for f in self.flights for s in f.swaths)

    def swath(self, name: str) -> Swath:
        for s in self.swaths:
            if s.name == name:
                return s
        raise KeyError(name)

    def flight_of(self, swath_name: str) -> Flight:
        for f in self.flights:
            if any(s.name == swath_name for s in f.swaths):
                return f
        raise KeyError(swath_name)

    def material(self, name: str) -> Material:
        for m in self.materials:
            if m.name == name:
                return m
        raise KeyError(name)


# --------------------------------------------------------------------------------------------
# Validation helpers


class _Ctx:
    """Where we are in the survey: the file (for InputError) and a key prefix for messages."""

    def __init__(self, shown_path: str, base_dir: Path, prefix: str = ""):
        self.shown_path = shown_path
        self.base_dir = base_dir
        self.prefix = prefix

    def sub(self, label: str) -> "_Ctx":
        return _Ctx(self.shown_path, self.base_dir, f"{self.prefix}: {label}" if self.prefix else label)

    def error(self, problem: str) -> InputError:
        return InputError(self.shown_path, f"{self.prefix}: {problem}" if self.prefix else problem)


def _did_you_mean(word: str, choices) -> str:
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _check_keys(ctx: _Ctx, table: dict, allowed: tuple[str, ...], required: tuple[str, ...] = (),
                what: str = "key") -> None:
    for key in table:
        if key not in allowed:
            raise ctx.error(f"unknown {what} '{key}'{_did_you_mean(key, allowed)}; "
                            f"allowed: {', '.join(allowed)}")
    for key in required:
        if key not in table:
            raise ctx.error(f"missing key '{key}'")


def _table(ctx: _Ctx, value: Any, key: str) -> dict:
    if not isinstance(value, dict):
        raise ctx.error(f"{key} must be a table, e.g. {key} = {{ ... }}, not {_show(value)}")
    return value


def _array_of_tables(ctx: _Ctx, value: Any, key: str) -> list[dict]:
    if isinstance(value, dict) or not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        raise ctx.error(f"'{key}' must be an array of tables ([[{key}]])")
    return value


def _show(value: Any) -> str:
    return f"'{value}'" if isinstance(value, str) else repr(value)


def _number(ctx: _Ctx, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ctx.error(f"{key} must be a number, not {_show(value)}")
    if not math.isfinite(value):
        raise ctx.error(f"{key} must be a finite number, not {value}")
    return float(value)


def _integer(ctx: _Ctx, key: str, value: Any, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ctx.error(f"{key} must be an integer, not {_show(value)}")
    if minimum is not None and value < minimum:
        raise ctx.error(f"{key} {value} must be at least {minimum}")
    return int(value)


def _string(ctx: _Ctx, key: str, value: Any) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ctx.error(f"{key} must be a non-empty string, not {_show(value)}")
    return value


def _numbers(ctx: _Ctx, key: str, value: Any, length: int | None = None) -> tuple[float, ...]:
    if not isinstance(value, list):
        raise ctx.error(f"{key} must be a list of numbers, not {_show(value)}")
    if length is not None and len(value) != length:
        raise ctx.error(f"{key} must have {length} numbers, not {len(value)}")
    return tuple(_number(ctx, key, v) for v in value)


def _existing_path(ctx: _Ctx, key: str, value: Any) -> Path:
    text = _string(ctx, key, value)
    path = Path(os.path.expanduser(text))
    if not path.is_absolute():
        path = ctx.base_dir / path
    path = Path(os.path.normpath(path))
    try:
        os.stat(path)
    except FileNotFoundError:
        raise ctx.error(f"{key} '{text}' does not exist (looked for {path})") from None
    except OSError as exc:  # a name too long, a loop of links, no permission
        raise ctx.error(f"{key} '{text[:80]}' cannot be used: {exc.strerror or exc}") from None
    if path.is_dir():
        raise ctx.error(f"{key} '{text}' is a folder, not a file ({path})")
    if not path.is_file():
        raise ctx.error(f"{key} '{text}' is not a regular file (a FIFO or a device?): {path}")
    return path


# --------------------------------------------------------------------------------------------
# Sections

_TOP_KEYS = ("survey", "point_cloud", "flight", "material", "brdf", "radiometry", "truth",
             "geometry", "limits")
_GEOMETRY_KEYS = ("max_point_gap_m",)
_RADIOMETRY_KEYS = ("sky", "min_shadow_pixels")
SKY_MODES = ("none", "estimate")
_SURVEY_KEYS = ("name", "crs")
_FLIGHT_KEYS = ("name", "sun", "swath")
_SUN_KEYS = ("elevation_deg", "azimuth_deg", "time_utc", "latitude_deg", "longitude_deg",
             "site_elevation_m")
_SWATH_KEYS = ("name", "path", "quantity", "sensor", "irradiance", "radiance_unit")
_LINE_KEYS = ("line_start", "line_end", "altitude_m")
_SENSOR_KEYS = _LINE_KEYS + ("trajectory",)
_MATERIAL_KEYS = ("name", "threshold_rad", "reference", "display_color")
_REFERENCE_KEYS = ("library", "spectrum", "csv", "swath", "row", "col", "radius_px")
_LIMITS_KEYS = ("memory_gb",)
_BRDF_KEYS = ("band_range_nm", "theta_i_edges_deg", "theta_o_bins", "phi_o_bins", "bad_bands",
              "knn", "report_band_nm", "min_cell_samples")


def _parse_time_utc(ctx: _Ctx, value: Any) -> _dt.datetime:
    if isinstance(value, str):
        try:
            value = _dt.datetime.fromisoformat(value.strip())
        except ValueError:
            raise ctx.error(f"time_utc '{value}' is not an ISO 8601 date and time "
                            "(e.g. \"2021-07-14T11:20:00Z\")") from None
    if isinstance(value, _dt.date) and not isinstance(value, _dt.datetime):
        raise ctx.error(f"time_utc {value} has no time of day")
    if not isinstance(value, _dt.datetime):
        raise ctx.error(f"time_utc must be a date and time, not {_show(value)}")
    from ..solar import _VALID_YEARS

    if not _VALID_YEARS[0] <= value.year <= _VALID_YEARS[1]:
        raise ctx.error(f"time_utc {value.isoformat()} is in year {value.year}, outside "
                        f"{_VALID_YEARS[0]}-{_VALID_YEARS[1]} (the range of the solar position "
                        "algorithm; a typo?)")
    if value.tzinfo is None:  # the key says UTC: a time without offset is taken as UTC
        return value.replace(tzinfo=_dt.timezone.utc)
    return value.astimezone(_dt.timezone.utc)


def _parse_sun(ctx: _Ctx, value: Any) -> Sun:
    sun = _table(ctx, value, "sun")
    ctx = ctx.sub("sun")
    _check_keys(ctx, sun, _SUN_KEYS)
    has_angles = "elevation_deg" in sun or "azimuth_deg" in sun
    has_time = any(k in sun for k in ("time_utc", "latitude_deg", "longitude_deg"))
    if not has_angles and not has_time:
        raise ctx.error("give elevation_deg and azimuth_deg, or time_utc, latitude_deg and "
                        "longitude_deg")
    fields: dict[str, Any] = {}
    if has_angles:
        for key in ("elevation_deg", "azimuth_deg"):
            if key not in sun:
                raise ctx.error(f"missing key '{key}' (elevation_deg and azimuth_deg go together)")
        elevation = _number(ctx, "elevation_deg", sun["elevation_deg"])
        if elevation <= 0.0:
            raise ctx.error(f"elevation_deg {elevation:g} is not above 0: the sun is below the horizon")
        if elevation > 90.0:
            raise ctx.error(f"elevation_deg {elevation:g} is above 90")
        azimuth = _number(ctx, "azimuth_deg", sun["azimuth_deg"])
        if not -360.0 <= azimuth <= 360.0:
            raise ctx.error(f"azimuth_deg {azimuth:g} is outside -360 to 360")
        fields.update(elevation_deg=elevation, azimuth_deg=azimuth % 360.0)
    if has_time:
        for key in ("time_utc", "latitude_deg", "longitude_deg"):
            if key not in sun:
                raise ctx.error(f"missing key '{key}' (time_utc, latitude_deg and longitude_deg "
                                "go together)")
        latitude = _number(ctx, "latitude_deg", sun["latitude_deg"])
        if not -90.0 <= latitude <= 90.0:
            raise ctx.error(f"latitude_deg {latitude:g} is outside -90 to 90")
        longitude = _number(ctx, "longitude_deg", sun["longitude_deg"])
        if not -180.0 <= longitude <= 180.0:
            raise ctx.error(f"longitude_deg {longitude:g} is outside -180 to 180")
        fields.update(time_utc=_parse_time_utc(ctx, sun["time_utc"]), latitude_deg=latitude,
                      longitude_deg=longitude)
    if "site_elevation_m" in sun:
        fields["site_elevation_m"] = _number(ctx, "site_elevation_m", sun["site_elevation_m"])
    result = Sun(**fields)
    if not has_angles:
        from ..solar import solar_position

        elevation, _ = solar_position(result.time_utc, result.latitude_deg, result.longitude_deg,
                                      elevation_m=result.site_elevation_m,
                                      source=f"{ctx.shown_path}: {ctx.prefix}")
        if elevation <= 0.0:
            raise ctx.error(f"at time_utc {result.time_utc.isoformat()} the sun elevation is "
                            f"{float(elevation):.2f} deg: the sun is below the horizon")
    return result


def _parse_sensor(ctx: _Ctx, value: Any) -> SensorLine | SensorTrajectory:
    sensor = _table(ctx, value, "sensor")
    ctx = ctx.sub("sensor")
    _check_keys(ctx, sensor, _SENSOR_KEYS)
    if "trajectory" in sensor:
        extra = [k for k in _LINE_KEYS if k in sensor]
        if extra:
            raise ctx.error(f"give either trajectory or line_start/line_end/altitude_m, not both "
                            f"(found {', '.join(extra)})")
        return SensorTrajectory(_existing_path(ctx, "trajectory", sensor["trajectory"]))
    for key in _LINE_KEYS:
        if key not in sensor:
            raise ctx.error(f"missing key '{key}' (or give trajectory = \"file.csv\")")
    start = _numbers(ctx, "line_start", sensor["line_start"], 2)
    end = _numbers(ctx, "line_end", sensor["line_end"], 2)
    if start == end:
        raise ctx.error("line_start and line_end are the same point: the flight line has no "
                        "direction")
    altitude = _number(ctx, "altitude_m", sensor["altitude_m"])
    return SensorLine((start[0], start[1]), (end[0], end[1]), altitude)


def _parse_swath(ctx: _Ctx, value: dict, index: int, flight_name: str) -> Swath:
    _check_keys(ctx.sub(f"swath {index + 1}"), value, _SWATH_KEYS, ("path", "sensor"))
    path_ctx = ctx.sub(f"swath {index + 1}")
    if "name" in value:
        name = _string(path_ctx, "name", value["name"])
    else:
        name = Path(_string(path_ctx, "path", value["path"])).stem
    ctx = ctx.sub(f"swath '{name[:40]}{'...' if len(name) > 40 else ''}'")
    _check_name_length(ctx, name, "swath")
    if not slug(name):
        raise ctx.error("the name needs at least one letter or digit (it names the label raster)")
    path = _existing_path(ctx, "path", value["path"])
    quantity = value.get("quantity", "reflectance")
    if quantity not in QUANTITIES:
        raise ctx.error(f"quantity {_show(quantity)} is not one of 'reflectance', 'radiance'"
                        + (_did_you_mean(quantity, QUANTITIES) if isinstance(quantity, str) else ""))
    sensor = _parse_sensor(ctx, value["sensor"])
    irradiance = None
    if quantity == "reflectance":
        for key in ("irradiance", "radiance_unit"):
            if key in value:
                raise ctx.error(f"'{key}' is given for a reflectance swath; it applies to "
                                "quantity = \"radiance\" only")
    if "irradiance" in value:
        table = _table(ctx, value["irradiance"], "irradiance")
        _check_keys(ctx.sub("irradiance"), table, ("csv",), ("csv",))
        irradiance = _existing_path(ctx.sub("irradiance"), "csv", table["csv"])
    if quantity == "radiance" and irradiance is None:
        raise ctx.error("quantity 'radiance' needs the solar irradiance: add "
                        "irradiance = { csv = \"E.csv\" } (wavelength_nm, W m-2 nm-1)")
    unit = None
    if quantity == "radiance":
        unit = DEFAULT_RADIANCE_UNIT
        if "radiance_unit" in value:
            try:
                unit = radiance_unit(value["radiance_unit"])[0]
            except ValueError as exc:
                raise ctx.error(str(exc)) from None
    return Swath(name=name, path=path, quantity=quantity, sensor=sensor,
                 irradiance_csv=irradiance, flight=flight_name, radiance_unit=unit)


def _parse_flight(ctx: _Ctx, value: dict, index: int) -> Flight:
    first = ctx.sub(f"flight {index + 1}")
    _check_keys(first, value, _FLIGHT_KEYS, ("sun", "swath"))
    name = _string(first, "name", value["name"]) if "name" in value else f"flight-{index + 1}"
    ctx = ctx.sub(f"flight '{name[:40]}{'...' if len(name) > 40 else ''}'")
    _check_name_length(ctx, name, "flight")
    sun = _parse_sun(ctx, value["sun"])
    tables = _array_of_tables(ctx, value["swath"], "flight.swath")
    if not tables:
        raise ctx.error("has no [[flight.swath]]")
    swaths = tuple(_parse_swath(ctx, t, k, name) for k, t in enumerate(tables))
    return Flight(name=name, sun=sun, swaths=swaths)


def _parse_reference(ctx: _Ctx, value: Any, swath_names: list[str]) -> Reference:
    ref = _table(ctx, value, "reference")
    ctx = ctx.sub("reference")
    _check_keys(ctx, ref, _REFERENCE_KEYS)
    kinds = [k for k in ("library", "csv", "swath") if k in ref]
    if len(kinds) != 1:
        raise ctx.error("give exactly one of { library = ..., spectrum = ... }, { csv = ... } or "
                        "{ swath = ..., row = ..., col = ... }"
                        + (f" (found {', '.join(kinds)})" if kinds else ""))
    kind = kinds[0]
    allowed = {"library": ("library", "spectrum"), "csv": ("csv",),
               "swath": ("swath", "row", "col", "radius_px")}[kind]
    stray = [k for k in ref if k not in allowed]
    if stray:
        raise ctx.error(f"key '{stray[0]}' does not belong to a {kind} reference "
                        f"(a {kind} reference has {', '.join(allowed)})")
    if kind == "library":
        if "spectrum" not in ref:
            raise ctx.error("missing key 'spectrum' (the name of the spectrum in the library)")
        return Reference("library", library=_existing_path(ctx, "library", ref["library"]),
                         spectrum=_string(ctx, "spectrum", ref["spectrum"]))
    if kind == "csv":
        return Reference("csv", csv=_existing_path(ctx, "csv", ref["csv"]))
    swath = _string(ctx, "swath", ref["swath"])
    if swath not in swath_names:
        raise ctx.error(f"swath '{swath}' is not a swath of this survey{_did_you_mean(swath, swath_names)}"
                        f"; swaths: {', '.join(repr(s) for s in swath_names)}")
    for key in ("row", "col"):
        if key not in ref:
            raise ctx.error(f"missing key '{key}' (0-based pixel of the reference)")
    return Reference("swath", swath=swath, row=_integer(ctx, "row", ref["row"], 0),
                     col=_integer(ctx, "col", ref["col"], 0),
                     radius_px=_integer(ctx, "radius_px", ref.get("radius_px", 0), 0))


def _parse_material(ctx: _Ctx, value: dict, index: int, swath_names: list[str]) -> Material:
    first = ctx.sub(f"material {index + 1}")
    _check_keys(first, value, _MATERIAL_KEYS, ("name", "threshold_rad", "reference"))
    name = _string(first, "name", value["name"])
    ctx = ctx.sub(f"material '{name[:40]}{'...' if len(name) > 40 else ''}'")
    _check_name_length(ctx, name, "material")
    if not slug(name):
        raise ctx.error("the name needs at least one letter or digit (it names the results folder)")
    threshold = _number(ctx, "threshold_rad", value["threshold_rad"])
    if not 0.0 < threshold <= math.pi / 2:
        raise ctx.error(f"threshold_rad {threshold} is outside (0, pi/2]")
    reference = _parse_reference(ctx, value["reference"], swath_names)
    color = None
    if "display_color" in value:
        rgb = _numbers(ctx, "display_color", value["display_color"], 3)
        if not all(0.0 <= c <= 1.0 for c in rgb):
            raise ctx.error(f"display_color {list(rgb)} must be sRGB values within 0-1")
        color = (rgb[0], rgb[1], rgb[2])
    return Material(name=name, label=index + 1, threshold_rad=threshold, reference=reference,
                    display_color=color)


def _parse_brdf(ctx: _Ctx, value: Any) -> BrdfSettings:
    brdf = _table(ctx, value, "brdf")
    ctx = ctx.sub("brdf")
    _check_keys(ctx, brdf, _BRDF_KEYS)
    fields: dict[str, Any] = {}
    if "band_range_nm" in brdf:
        lo, hi = _numbers(ctx, "band_range_nm", brdf["band_range_nm"], 2)
        if not 0.0 < lo < hi:
            raise ctx.error(f"band_range_nm [{lo:g}, {hi:g}] must be two increasing positive "
                            "wavelengths")
        fields["band_range_nm"] = (lo, hi)
    if "theta_i_edges_deg" in brdf:
        edges = _numbers(ctx, "theta_i_edges_deg", brdf["theta_i_edges_deg"])
        shown = "[" + ", ".join(f"{e:g}" for e in edges) + "]"
        if len(edges) < 2:
            raise ctx.error(f"theta_i_edges_deg {shown} needs at least two edges (one range)")
        if any(b <= a for a, b in zip(edges, edges[1:])):
            raise ctx.error(f"theta_i_edges_deg {shown} is not increasing")
        if edges[0] < 0.0 or edges[-1] > 90.0:
            raise ctx.error(f"theta_i_edges_deg {shown} is outside 0-90")
        if len(edges) > MAX_THETA_I_EDGES:
            raise ctx.error(f"theta_i_edges_deg has {len(edges)} edges; at most "
                            f"{MAX_THETA_I_EDGES} (18 ranges of 5 deg): the sun moves little "
                            "during a flight, so more ranges stay empty and cost memory")
        fields["theta_i_edges_deg"] = edges
    for key in ("theta_o_bins", "phi_o_bins", "min_cell_samples"):
        if key in brdf:
            fields[key] = _integer(ctx, key, brdf[key], 1)
    # Finer than 1 deg is below any survey's angular resolution, and the per-cell moments
    # (count, mean, m2 in float64 per band and material) grow with the cells: a typo such as
    # 1600 would end in a MemoryError halfway through a run instead of a message here.
    for key, most in (("theta_o_bins", 90), ("phi_o_bins", 360)):
        if fields.get(key, 0) > most:
            raise ctx.error(f"{key} {fields[key]} is finer than 1 deg (at most {most})")
    n_ranges = len(fields.get("theta_i_edges_deg", BrdfSettings.theta_i_edges_deg)) - 1
    cells = (n_ranges * fields.get("theta_o_bins", BrdfSettings.theta_o_bins)
             * fields.get("phi_o_bins", BrdfSettings.phi_o_bins))
    if cells > MAX_GRID_CELLS:
        raise ctx.error(f"the BRDF grid has {n_ranges} x "
                        f"{fields.get('theta_o_bins', BrdfSettings.theta_o_bins)} x "
                        f"{fields.get('phi_o_bins', BrdfSettings.phi_o_bins)} = {cells:,} cells; "
                        f"at most {MAX_GRID_CELLS:,} (the per-cell sums grow with cells x bands "
                        "x materials): use fewer theta_o_bins / phi_o_bins or theta_i ranges")
    if "knn" in brdf:
        fields["knn"] = _integer(ctx, "knn", brdf["knn"], 3)
        if fields["knn"] > MAX_KNN:
            raise ctx.error(f"knn {fields['knn']} is above {MAX_KNN}: a normal from more "
                            "neighbours smooths the roof edges away, and the neighbour lists "
                            "grow with knn")
    if "bad_bands" in brdf:
        if not isinstance(brdf["bad_bands"], list):
            raise ctx.error(f"bad_bands must be a list of 0-based band indices, not "
                            f"{_show(brdf['bad_bands'])}")
        fields["bad_bands"] = tuple(sorted({_integer(ctx, "bad_bands", b, 0) for b in brdf["bad_bands"]}))
    if "report_band_nm" in brdf:
        band = _number(ctx, "report_band_nm", brdf["report_band_nm"])
        if band <= 0.0:
            raise ctx.error(f"report_band_nm {band:g} must be a positive wavelength")
        fields["report_band_nm"] = band
    return BrdfSettings(**fields)


def _positive_table(ctx: _Ctx, value: Any, section: str, units: dict[str, str], cls):
    """A table of optional positive numbers (``[geometry]``, ``[limits]``): ``units`` maps each
    allowed key to the words of its error message."""
    table = _table(ctx, value, section)
    ctx = ctx.sub(section)
    _check_keys(ctx, table, tuple(units))
    fields: dict[str, Any] = {}
    for key, unit in units.items():
        if key in table:
            number = _number(ctx, key, table[key])
            if not number > 0.0:
                raise ctx.error(f"{key} {number:g} must be a positive {unit}")
            fields[key] = number
    return cls(**fields)


def _parse_geometry(ctx: _Ctx, value: Any) -> GeometrySettings:
    return _positive_table(ctx, value, "geometry",
                           dict.fromkeys(_GEOMETRY_KEYS, "distance in metres"), GeometrySettings)


def _parse_limits(ctx: _Ctx, value: Any) -> Limits:
    return _positive_table(ctx, value, "limits", dict.fromkeys(_LIMITS_KEYS, "number of gigabytes"),
                           Limits)


def _check_name_length(ctx: _Ctx, name: str, what: str) -> None:
    if len(name) > MAX_NAME_CHARS or len(slug(name)) > MAX_NAME_CHARS:
        raise ctx.error(f"the {what} name is {len(name)} characters long; at most "
                        f"{MAX_NAME_CHARS} (it names a folder of the results)")


def _check_unique(ctx: _Ctx, what: str, names: list[str]) -> None:
    seen: dict[str, str] = {}
    for name in names:
        if name in seen.values():
            raise ctx.error(f"two {what}s are named '{name}'")
        key = slug(name)
        if key in seen:
            raise ctx.error(f"{what}s '{seen[key]}' and '{name}' share the folder name '{key}'; "
                            "rename one")
        seen[key] = name


def _parse_radiometry(ctx: _Ctx, value: Any) -> RadiometrySettings:
    table = _table(ctx, value, "radiometry")
    sub = ctx.sub("radiometry")
    _check_keys(sub, table, _RADIOMETRY_KEYS)
    out = {}
    if "sky" in table:
        sky = table["sky"]
        if sky not in SKY_MODES:
            raise sub.error(f"sky must be one of {', '.join(repr(m) for m in SKY_MODES)}, not "
                            f"{_show(sky)}")
        out["sky"] = sky
    if "min_shadow_pixels" in table:
        out["min_shadow_pixels"] = _integer(sub, "min_shadow_pixels",
                                            table["min_shadow_pixels"], minimum=10)
    return RadiometrySettings(**out)


def load_survey(path: str | os.PathLike) -> Survey:
    """Read and validate a ``survey.toml``.

    Parameters
    ----------
    path : str or os.PathLike
        The survey file. Relative paths inside it are relative to its folder.

    Returns
    -------
    Survey
        Frozen dataclasses; every path absolute and existing.

    Raises
    ------
    InputError
        ``"<path>: <key>: <problem>"`` for any mistake the user can fix.
    """
    shown = os.fspath(path)
    survey_path = Path(os.path.abspath(os.path.expanduser(shown)))
    if survey_path.exists() and not survey_path.is_dir() and not survey_path.is_file():
        raise InputError(shown, "is not a regular file (a FIFO or a device?); give survey.toml")
    try:
        with open(survey_path, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise InputError(shown, "the survey file does not exist") from None
    except IsADirectoryError:
        raise InputError(shown, "is a folder, not a survey file") from None
    except OSError as exc:
        raise InputError(shown, f"cannot be read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise InputError(shown, "is not UTF-8 text (a survey file is TOML)") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(shown, f"is not valid TOML: {exc}") from None

    ctx = _Ctx(shown, survey_path.parent)
    _check_keys(ctx, doc, _TOP_KEYS, what="section")
    for key in ("point_cloud", "flight", "material"):
        if key not in doc:
            example = {"point_cloud": "[point_cloud]", "flight": "[[flight]]",
                       "material": "[[material]]"}[key]
            raise ctx.error(f"missing section {example}")

    name, crs = survey_path.stem, None
    if "survey" in doc:
        table = _table(ctx, doc["survey"], "survey")
        _check_keys(ctx.sub("survey"), table, _SURVEY_KEYS)
        if "name" in table:
            name = _string(ctx.sub("survey"), "name", table["name"])
        if "crs" in table:
            crs = _string(ctx.sub("survey"), "crs", table["crs"])

    table = _table(ctx, doc["point_cloud"], "point_cloud")
    _check_keys(ctx.sub("point_cloud"), table, ("path",), ("path",))
    cloud = PointCloudSpec(_existing_path(ctx.sub("point_cloud"), "path", table["path"]))

    flight_tables = _array_of_tables(ctx, doc["flight"], "flight")
    if not flight_tables:
        raise ctx.error("missing section [[flight]]")
    flights = tuple(_parse_flight(ctx, t, k) for k, t in enumerate(flight_tables))
    _check_unique(ctx, "flight", [f.name for f in flights])
    swath_names = [s.name for f in flights for s in f.swaths]
    _check_unique(ctx, "swath", swath_names)

    material_tables = _array_of_tables(ctx, doc["material"], "material")
    if not material_tables:
        raise ctx.error("missing section [[material]]")
    if len(material_tables) > 255:
        raise ctx.error(f"{len(material_tables)} materials: label rasters hold at most 255")
    materials = tuple(_parse_material(ctx, t, k, swath_names) for k, t in enumerate(material_tables))
    _check_unique(ctx, "material", [m.name for m in materials])

    brdf = _parse_brdf(ctx, doc["brdf"]) if "brdf" in doc else BrdfSettings()
    geometry = _parse_geometry(ctx, doc["geometry"]) if "geometry" in doc else GeometrySettings()

    radiometry = _parse_radiometry(ctx, doc["radiometry"]) if "radiometry" in doc \
        else RadiometrySettings()

    truth = None
    if "truth" in doc:
        table = _table(ctx, doc["truth"], "truth")
        _check_keys(ctx.sub("truth"), table, ("path",), ("path",))
        truth = TruthSpec(_existing_path(ctx.sub("truth"), "path", table["path"]))

    limits = _parse_limits(ctx, doc["limits"]) if "limits" in doc else Limits()

    return Survey(path=survey_path, name=name, crs=crs, point_cloud=cloud, flights=flights,
                  materials=materials, brdf=brdf, truth=truth, geometry=geometry,
                  radiometry=radiometry, limits=limits)
