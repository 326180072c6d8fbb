# SPDX-License-Identifier: GPL-3.0-or-later
"""The sensor: view vectors ``w_o`` (from the sample toward the sensor) of push-broom swaths.

Two models (docs/SURVEY.md):

* **flight line** - the paper's Eq. (3) generalised to any straight line: the sensor is on the
  (infinite) line through ``line_start_xy`` and ``line_end_xy`` at the height ``altitude_m``
  (same vertical datum as the point cloud), at the foot of the perpendicular dropped from the
  sample onto that line. A push-broom line is recorded perpendicular to the flight direction, so
  each sample is seen from straight across the track: the along-track component of ``w_o`` is 0.
  Samples beyond the ends of the segment are seen from the line's extension: the ends only give
  the direction, the swath's rows decide where the drone really was.
* **trajectory** - one sensor position per swath row (``row, x, y, z`` CSV); each sample is seen
  from the position of the row it was recorded in.
"""

from __future__ import annotations

import csv
import os

import numpy as np

from .errors import InputError

TRAJECTORY_COLUMNS = ("row", "x", "y", "z")


def _unit(v: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _positions(positions) -> np.ndarray:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"positions must be (N, 3), got shape {p.shape}")
    return p


def sensor_below_sample(positions, sensor_xyz) -> np.ndarray:
    """Mask of samples that are not strictly below their sensor position.

    Parameters
    ----------
    positions : (N, 3) array_like
        Sample positions (x, y, z).
    sensor_xyz : (3,) or (N, 3) array_like
        The sensor position for every sample (or one for all).

    Returns
    -------
    (N,) bool
        True where the sensor is at or below the sample (z_sensor <= z_sample): such a sample
        cannot have been seen from above; usually ``altitude_m`` was given above ground instead
        of in the point cloud's datum. NaN positions are False.
    """
    p = _positions(positions)
    s = np.broadcast_to(np.asarray(sensor_xyz, dtype=np.float64), p.shape)
    return s[:, 2] <= p[:, 2]


def _check_above(positions, sensor_xyz, source, what):
    below = sensor_below_sample(positions, sensor_xyz)
    if np.any(below):
        p = _positions(positions)
        n_bad = int(np.count_nonzero(below))
        z_top = float(np.nanmax(p[below, 2]))
        z_sensor = float(np.min(np.broadcast_to(np.asarray(sensor_xyz, float), p.shape)[below, 2]))
        raise InputError(source, f"{what} z {z_sensor:.2f} m is not above {n_bad} of "
                                 f"{p.shape[0]} samples (highest {z_top:.2f} m); the sensor "
                                 "height must be in the point cloud's vertical datum, not above "
                                 "ground")


def flight_line_sensor_positions(positions, line_start_xy, line_end_xy, altitude_m, *,
                                 source=None) -> np.ndarray:
    """Sensor position for each sample under the flight-line model.

    Returns
    -------
    (N, 3) float64
        ``(foot_x, foot_y, altitude_m)`` with the foot of the perpendicular from the sample's
        (x, y) onto the infinite line through the two points.

    Raises
    ------
    InputError
        When the two line points coincide (no flight direction).
    """
    p = _positions(positions)
    start = np.asarray(line_start_xy, dtype=np.float64).reshape(-1)[:2]
    end = np.asarray(line_end_xy, dtype=np.float64).reshape(-1)[:2]
    along = end - start
    length_m = float(np.hypot(*along))
    if not np.isfinite(length_m) or length_m <= 1e-6 * max(1.0, float(np.abs(start).max())):
        raise InputError(source, "sensor line_start and line_end are the same point: "
                                 "the flight line has no direction")
    along = along / length_m
    t = (p[:, :2] - start) @ along
    foot = start + t[:, None] * along
    return np.column_stack([foot, np.full(p.shape[0], float(altitude_m))])


def view_vectors_flight_line(positions, line_start_xy, line_end_xy, altitude_m, *,
                             source=None, check=True) -> np.ndarray:
    """Unit vectors from each sample toward the sensor on a straight flight line.

    The paper's Eq. (3), ``w_o = (0, ccd/2 gsd - py gsd, h - pz)`` for a flight along x at
    across-track position ``ccd/2 gsd``, generalised to any line direction: the sensor is at the
    foot of the perpendicular from the sample onto the infinite line, at ``z = altitude_m``.

    Parameters
    ----------
    positions : (N, 3) array_like
        Sample positions in the world (or local) frame, metres.
    line_start_xy, line_end_xy : (2,) array_like
        Two points of the flight line in the same frame (only the line matters, not the order or
        the segment's ends: swapping them gives the same vectors).
    altitude_m : float
        Sensor height in the same vertical datum as ``positions`` (not above ground).
    source : optional
        File or survey key named in an :class:`InputError`.
    check : bool
        Raise :class:`InputError` if any sample is not below the sensor (default). With
        ``check=False`` such samples get ``w_o.z <= 0`` and the caller must drop them.

    Returns
    -------
    (N, 3) float64
        Unit vectors; NaN rows for NaN positions.
    """
    p = _positions(positions)
    sensor = flight_line_sensor_positions(p, line_start_xy, line_end_xy, altitude_m,
                                          source=source)
    if check:
        _check_above(p, sensor, source, "sensor altitude_m")
    return _unit(sensor - p)


def view_vectors_trajectory(positions, rows, trajectory, *, source=None,
                            check=True) -> np.ndarray:
    """Unit vectors from each sample toward the sensor position of its swath row.

    Parameters
    ----------
    positions : (N, 3) array_like
        Sample positions, same frame as the trajectory.
    rows : (N,) array_like of int
        0-based swath row (line) of each sample.
    trajectory : (R, 3) array_like
        Sensor position of each row, as returned by :func:`read_trajectory_csv`.
    source : optional
        The trajectory file, named in an :class:`InputError`.
    check : bool
        Raise :class:`InputError` if a sample is not below its sensor position.

    Returns
    -------
    (N, 3) float64 unit vectors.

    Raises
    ------
    InputError
        A row outside the trajectory (the trajectory is shorter than the swath), or a sensor
        position not above its sample.
    """
    p = _positions(positions)
    traj = np.asarray(trajectory, dtype=np.float64)
    if traj.ndim != 2 or traj.shape[1] != 3:
        raise ValueError(f"trajectory must be (R, 3), got shape {traj.shape}")
    r = np.asarray(rows)
    if r.shape != (p.shape[0],) or not np.issubdtype(r.dtype, np.integer):
        raise ValueError("rows must be an (N,) integer array matching positions")
    outside = (r < 0) | (r >= traj.shape[0])
    if np.any(outside):
        raise InputError(source, f"trajectory has {traj.shape[0]} rows but the swath has a "
                                 f"sample in row {int(r[outside][0])}")
    sensor = traj[r]
    if check:
        _check_above(p, sensor, source, "trajectory")
    return _unit(sensor - p)


def read_trajectory_csv(path, n_rows=None) -> np.ndarray:
    """Read a sensor trajectory CSV (header ``row,x,y,z``; docs/SURVEY.md).

    Parsed with the standard ``csv`` module (a four-column table does not need a dataframe
    library, and the module lets every error name its line). Columns are found by header name
    (case-insensitive, any order; extra columns are ignored). Rows are 0-based swath lines, in
    any order, each exactly once, covering ``0 .. R-1``.

    Parameters
    ----------
    path : str or os.PathLike
    n_rows : int, optional
        The swath's number of lines; when given, the trajectory must have exactly that many rows.

    Returns
    -------
    (R, 3) float64
        Sensor ``(x, y, z)`` indexed by row.

    Raises
    ------
    InputError
        Missing file, missing header column, non-numeric or non-finite value, ragged line,
        fractional, duplicate, negative or missing row numbers, wrong row count.
    """
    path = os.fspath(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            table, line_numbers = [], []
            for line in reader:
                if any(c.strip() for c in line):
                    table.append(line)
                    line_numbers.append(reader.line_num)
    except FileNotFoundError:
        raise InputError(path, "trajectory file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(path, f"cannot read the trajectory file ({err})") from None
    if not table:
        raise InputError(path, "trajectory file is empty (expected a header row,x,y,z)")
    header = [c.strip().lower() for c in table[0]]
    missing = [c for c in TRAJECTORY_COLUMNS if c not in header]
    if missing:
        raise InputError(path, f"trajectory header {','.join(table[0])!r} lacks column(s) "
                               f"{','.join(missing)} (expected row,x,y,z)")
    cols = [header.index(c) for c in TRAJECTORY_COLUMNS]
    body = table[1:]
    numbers = line_numbers[1:]
    if not body:
        raise InputError(path, "trajectory has a header but no positions")
    for k, line in enumerate(body):
        if len(line) != len(header):
            raise InputError(path, f"line {numbers[k]} has {len(line)} fields, the header has "
                                   f"{len(header)}")
    text = np.array(body, dtype=object)[:, cols]
    try:
        values = text.astype(np.float64)
    except ValueError:
        for k, line in enumerate(text):
            for name, cell in zip(TRAJECTORY_COLUMNS, line):
                try:
                    float(cell)
                except ValueError:
                    raise InputError(path, f"line {numbers[k]}: {name} {cell.strip()!r} is not a "
                                           "number") from None
        raise
    bad = ~np.isfinite(values).all(axis=1)
    if np.any(bad):
        k = int(np.flatnonzero(bad)[0])
        raise InputError(path, f"line {numbers[k]} has a non-finite value")
    row_f = values[:, 0]
    rows = row_f.astype(np.int64)
    if np.any(rows != row_f):
        k = int(np.flatnonzero(rows != row_f)[0])
        raise InputError(path, f"line {numbers[k]}: row {row_f[k]:g} is not a whole number")
    if rows.min() < 0:
        raise InputError(path, f"row {int(rows.min())} is negative (rows are 0-based)")
    order = np.argsort(rows, kind="stable")
    sorted_rows = rows[order]
    dup = np.flatnonzero(np.diff(sorted_rows) == 0)
    if dup.size:
        raise InputError(path, f"row {int(sorted_rows[dup[0]])} appears more than once")
    if sorted_rows[-1] != sorted_rows.size - 1:
        gap = int(np.flatnonzero(sorted_rows != np.arange(sorted_rows.size))[0])
        raise InputError(path, f"row {gap} is missing (rows must cover 0..{int(sorted_rows[-1])} "
                               "once each)")
    if n_rows is not None and sorted_rows.size != int(n_rows):
        raise InputError(path, f"trajectory has {sorted_rows.size} rows, the swath has "
                               f"{int(n_rows)} lines")
    return np.ascontiguousarray(values[order, 1:])
