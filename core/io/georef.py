# SPDX-License-Identifier: GPL-3.0-or-later
"""Affine pixel-to-map transforms (GDAL order) and their ENVI ``map info`` form.

Convention (docs/DESIGN.md): ``x = x0 + col*dx_col + row*dx_row``,
``y = y0 + col*dy_col + row*dy_row`` with (col, row) continuous pixel coordinates whose
(0, 0) is the upper-left *corner* of the upper-left pixel; pixel centres are at
(c + 0.5, r + 0.5). ENVI ``map info`` is 1-based: its reference pixel (px, py) has its
upper-left corner at (E, N), i.e. the corner of 0-based pixel (px - 1, py - 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = [
    "Affine",
    "from_envi_map_info",
    "to_envi_map_info",
    "from_gdal",
    "parse_envi_map_info",
    "check_invertible",
]


@dataclass(frozen=True)
class Affine:
    """Pixel-to-map affine transform in GDAL geotransform order.

    Parameters
    ----------
    x0, y0 : float
        Map coordinates of the upper-left corner of pixel (0, 0).
    dx_col, dy_col : float
        Map displacement for one column step (+1 in ``col``).
    dx_row, dy_row : float
        Map displacement for one row step (+1 in ``row``); north-up rasters have
        ``dx_row = dy_col = 0`` and ``dy_row < 0``.
    """

    x0: float
    dx_col: float
    dx_row: float
    y0: float
    dy_col: float
    dy_row: float

    def __post_init__(self):
        for name in ("x0", "dx_col", "dx_row", "y0", "dy_col", "dy_row"):
            object.__setattr__(self, name, float(getattr(self, name)))

    # -- conversions -------------------------------------------------------------------
    @classmethod
    def from_gdal(cls, geotransform: Sequence[float]) -> "Affine":
        """Build from a GDAL geotransform ``(x0, dx_col, dx_row, y0, dy_col, dy_row)``."""
        gt = tuple(float(v) for v in geotransform)
        if len(gt) != 6:
            raise ValueError(f"a GDAL geotransform has 6 numbers, got {len(gt)}")
        return cls(*gt)

    def to_gdal(self) -> tuple[float, float, float, float, float, float]:
        """The GDAL geotransform tuple ``(x0, dx_col, dx_row, y0, dy_col, dy_row)``."""
        return (self.x0, self.dx_col, self.dx_row, self.y0, self.dy_col, self.dy_row)

    @classmethod
    def from_envi_map_info(cls, value, rotation_deg: float | None = None) -> "Affine":
        """See :func:`from_envi_map_info`."""
        return from_envi_map_info(value, rotation_deg=rotation_deg)

    def to_envi_map_info(self, **kwargs) -> str:
        """See :func:`to_envi_map_info`."""
        return to_envi_map_info(self, **kwargs)

    # -- geometry ----------------------------------------------------------------------
    @property
    def determinant(self) -> float:
        return self.dx_col * self.dy_row - self.dx_row * self.dy_col

    @property
    def is_north_up(self) -> bool:
        """True when columns run east and rows run south without rotation."""
        return self.dx_row == 0.0 and self.dy_col == 0.0 and self.dx_col > 0 and self.dy_row < 0

    @property
    def pixel_size_m(self) -> tuple[float, float]:
        """Ground size of one pixel along a row and along a column (map units, > 0)."""
        return (math.hypot(self.dx_col, self.dy_col), math.hypot(self.dx_row, self.dy_row))

    @property
    def rotation_deg(self) -> float:
        """Counter-clockwise angle of the column axis from map east (0 when north-up)."""
        return math.degrees(math.atan2(self.dy_col, self.dx_col))

    def pixel_to_map(self, col, row):
        """Map coordinates of continuous pixel coordinates (vectorised, broadcasting).

        Parameters
        ----------
        col, row : array_like
            Continuous pixel coordinates; (0, 0) is the upper-left corner of the raster,
            (c + 0.5, r + 0.5) the centre of pixel (r, c).

        Returns
        -------
        x, y : ndarray of float64
        """
        col = np.asarray(col, dtype=np.float64)
        row = np.asarray(row, dtype=np.float64)
        x = self.x0 + col * self.dx_col + row * self.dx_row
        y = self.y0 + col * self.dy_col + row * self.dy_row
        return x, y

    def map_to_pixel(self, x, y):
        """Continuous pixel coordinates ``(col, row)`` of map coordinates (vectorised).

        Raises
        ------
        ValueError
            If the transform is singular.
        """
        det = self.determinant
        if det == 0.0:
            raise ValueError("singular pixel-to-map transform")
        dx = np.asarray(x, dtype=np.float64) - self.x0
        dy = np.asarray(y, dtype=np.float64) - self.y0
        col = (self.dy_row * dx - self.dx_row * dy) / det
        row = (-self.dy_col * dx + self.dx_col * dy) / det
        return col, row

    def pixel_centres(self, rows, cols):
        """Map coordinates of the centres of pixels ``(rows, cols)`` (integer indices).

        ``rows`` and ``cols`` broadcast against each other, so
        ``pixel_centres(np.arange(h)[:, None], np.arange(w)[None, :])`` gives the (h, w)
        grids; see :meth:`centre_grid` for that shortcut.

        Returns
        -------
        x, y : ndarray of float64, the broadcast shape of ``rows`` and ``cols``
        """
        rows = np.asarray(rows, dtype=np.float64)
        cols = np.asarray(cols, dtype=np.float64)
        return self.pixel_to_map(cols + 0.5, rows + 0.5)

    def centre_grid(self, lines: int, samples: int):
        """``(x, y)`` of every pixel centre of a ``lines`` x ``samples`` raster, each (lines, samples)."""
        return self.pixel_centres(np.arange(lines)[:, None], np.arange(samples)[None, :])

    def shifted(self, row0: float = 0.0, col0: float = 0.0) -> "Affine":
        """The transform of the window whose pixel (0, 0) is pixel (row0, col0) of this one."""
        x0, y0 = self.pixel_to_map(col0, row0)
        return Affine(float(x0), self.dx_col, self.dx_row, float(y0), self.dy_col, self.dy_row)


def check_invertible(transform: Affine) -> Affine:
    """Return ``transform`` if its six numbers are finite and its pixels have an area.

    Readers call it on every transform they build from a file, so that a zero or NaN pixel
    size is reported where it is read instead of surfacing later as a singular matrix.

    Raises
    ------
    ValueError
        Non-finite numbers or a zero determinant (callers turn it into an InputError naming
        the file).
    """
    gt = transform.to_gdal()
    if not all(math.isfinite(v) for v in gt):
        raise ValueError(f"the pixel-to-map transform {gt} has a number that is not finite")
    if transform.determinant == 0.0:
        sx, sy = transform.pixel_size_m
        raise ValueError(f"the pixels have no area (pixel size {sx:g} x {sy:g} map units)")
    return transform


def from_gdal(geotransform: Sequence[float]) -> Affine:
    """Build an :class:`Affine` from a GDAL geotransform tuple."""
    return Affine.from_gdal(geotransform)


def parse_envi_map_info(value) -> dict:
    """Split an ENVI ``map info`` value into its fields.

    Parameters
    ----------
    value : str or sequence of str
        The header value, with or without braces, or the list Spectral Python's
        ``read_envi_header`` returns.

    Returns
    -------
    dict
        ``projection``, ``ref_px``, ``ref_py`` (1-based), ``easting``, ``northing``,
        ``pixel_x``, ``pixel_y``, ``extra`` (the positional fields after them, e.g. UTM zone,
        hemisphere, datum) and ``named`` (``units=``/``rotation=`` items, lower-case keys).

    Raises
    ------
    ValueError
        If fewer than seven fields are present or a number does not parse.
    """
    if isinstance(value, str):
        fields = [f.strip() for f in value.strip().strip("{}").split(",")]
    else:
        fields = [str(f).strip() for f in value]
    fields = [f for f in fields if f != ""]
    if len(fields) < 7:
        raise ValueError(f"map info needs at least 7 fields, got {len(fields)}")
    named = {}
    extra = []
    for f in fields[7:]:
        if "=" in f:
            k, _, v = f.partition("=")
            named[k.strip().lower()] = v.strip()
        else:
            extra.append(f)
    try:
        nums = [float(f) for f in fields[1:7]]
    except ValueError as exc:
        raise ValueError(f"map info fields 2-7 must be numbers: {exc}") from None
    return {
        "projection": fields[0],
        "ref_px": nums[0],
        "ref_py": nums[1],
        "easting": nums[2],
        "northing": nums[3],
        "pixel_x": nums[4],
        "pixel_y": nums[5],
        "extra": extra,
        "named": named,
    }


def from_envi_map_info(value, rotation_deg: float | None = None) -> Affine:
    """The pixel-to-map transform of an ENVI ``map info`` value.

    Parameters
    ----------
    value : str or sequence of str
        ``{proj, ref_px, ref_py, E, N, size_x, size_y, [zone, hemisphere,] [datum,]
        [units=...,] [rotation=deg]}``. The reference pixel is 1-based and (E, N) is the
        upper-left corner of that pixel.
    rotation_deg : float, optional
        Overrides a ``rotation=`` item. ENVI's rotation is the counter-clockwise angle of the
        pixel grid from north-up (the column axis points ``rotation`` degrees north of east),
        the same sense GDAL's ENVI driver reads. Exactly +-180 means south-up (rows run
        north, columns east), as in GDAL.

    Returns
    -------
    Affine

    Raises
    ------
    ValueError
        If the value is malformed or the pixel size is zero or not finite (callers turn this
        into an InputError naming the file).
    """
    info = parse_envi_map_info(value)
    if rotation_deg is None:
        rot = info["named"].get("rotation")
        rotation_deg = float(rot) if rot is not None else 0.0
    sx, sy = info["pixel_x"], info["pixel_y"]
    if rotation_deg == 0.0:
        dx_col, dy_col, dx_row, dy_row = sx, 0.0, 0.0, -sy
    elif abs(rotation_deg) == 180.0:
        # GDAL's ENVI driver reads exactly 180 as a south-up raster (rows run north,
        # columns still east), not as a half turn; follow it for interoperability.
        dx_col, dy_col, dx_row, dy_row = sx, 0.0, 0.0, sy
    else:
        r = math.radians(rotation_deg)
        c, s = math.cos(r), math.sin(r)
        # column axis: east rotated CCW by r; row axis: south rotated CCW by r
        dx_col, dy_col = c * sx, s * sx
        dx_row, dy_row = s * sy, -c * sy
    # (E, N) is the corner of 0-based pixel (ref_px - 1, ref_py - 1)
    pc, pr = info["ref_px"] - 1.0, info["ref_py"] - 1.0
    x0 = info["easting"] - (pc * dx_col + pr * dx_row)
    y0 = info["northing"] - (pc * dy_col + pr * dy_row)
    return check_invertible(Affine(x0, dx_col, dx_row, y0, dy_col, dy_row))


def to_envi_map_info(
    transform: Affine,
    projection: str = "Arbitrary",
    zone: int | None = None,
    hemisphere: str | None = None,
    datum: str | None = None,
    units: str | None = "Meters",
) -> str:
    """Format a transform as an ENVI ``map info`` value (with braces).

    Parameters
    ----------
    transform : Affine
        The column and row axes must be perpendicular with rows 90 degrees clockwise of
        columns (every north-up or ENVI-rotated raster), or south-up (``rotation=180``).
    projection : str
        ENVI projection name, e.g. ``"UTM"``, ``"Geographic Lat/Lon"``, ``"Arbitrary"``.
    zone, hemisphere : optional
        UTM zone number and ``"North"``/``"South"`` (written for UTM only).
    datum : str, optional
        ENVI datum name, e.g. ``"WGS-84"``.
    units : str, optional
        ``units=`` item (``"Meters"`` by default, None to omit).

    Returns
    -------
    str
        e.g. ``"{UTM, 1, 1, 365055, 5809965, 30, 30, 33, North, WGS-84, units=Meters}"``;
        a ``rotation=`` item is added when the grid is rotated. The reference pixel is (1, 1).

    Raises
    ------
    ValueError
        If the transform shears or mirrors (ENVI ``map info`` cannot express it).
    """
    sx, sy = transform.pixel_size_m
    if sx == 0 or sy == 0:
        raise ValueError("degenerate transform (zero pixel size)")
    t = transform
    south_up = t.dx_row == 0.0 and t.dy_col == 0.0 and t.dx_col > 0 and t.dy_row > 0
    rot = 180.0 if south_up else transform.rotation_deg
    # row axis must be the column axis rotated 90 degrees clockwise, lengths free
    r = math.radians(rot)
    expect_row = (0.0, sy) if south_up else (math.sin(r) * sy, -math.cos(r) * sy)
    tol = 1e-9 * max(sx, sy)
    if abs(expect_row[0] - t.dx_row) > tol or abs(expect_row[1] - t.dy_row) > tol:
        raise ValueError("the transform shears or mirrors; ENVI map info cannot express it")
    fields = [projection, "1", "1", repr(transform.x0), repr(transform.y0), repr(sx), repr(sy)]
    if projection.upper().startswith("UTM"):
        if zone is None:
            raise ValueError("a UTM map info needs the zone")
        fields += [str(int(zone)), hemisphere or "North"]
    if datum:
        fields.append(datum)
    if units:
        fields.append(f"units={units}")
    if abs(rot) > 1e-12:
        fields.append(f"rotation={rot!r}")
    return "{" + ", ".join(fields) + "}"
