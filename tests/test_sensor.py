# SPDX-License-Identifier: GPL-3.0-or-later
"""View vectors: the paper's Eq. (3) as a special case, oblique lines, trajectories, the CSV."""

from __future__ import annotations

import numpy as np
import pytest

from spectral_brdf.core.errors import InputError
from spectral_brdf.core.sensor import (
    flight_line_sensor_positions,
    read_trajectory_csv,
    sensor_below_sample,
    view_vectors_flight_line,
    view_vectors_trajectory,
)

CCD_PX = 640     # the paper's line length
GSD_M = 0.1      # the paper's pixel size
H_M = 100.0      # drone height (the paper's ~100 m flight)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_paper_eq3_special_case():
    """Flight along x at across-track position ccd/2*gsd: w_o ~ (0, ccd/2 gsd - py gsd, h - pz)."""
    rng = np.random.default_rng(0)
    px = rng.integers(0, 2000, 1000).astype(float)
    py = rng.integers(0, CCD_PX, 1000).astype(float)
    pz = rng.uniform(0.0, 20.0, 1000)
    positions = np.column_stack([px * GSD_M, py * GSD_M, pz])
    y_line = CCD_PX / 2 * GSD_M
    w_o = view_vectors_flight_line(positions, (0.0, y_line), (CCD_PX * GSD_M, y_line), H_M)
    eq3 = np.column_stack([np.zeros_like(py), CCD_PX / 2 * GSD_M - py * GSD_M, H_M - pz])
    np.testing.assert_allclose(w_o, _unit(eq3), atol=1e-14)
    assert w_o.dtype == np.float64 and w_o.shape == (1000, 3)


def test_nadir_sample_sees_straight_up():
    w_o = view_vectors_flight_line([[25.0, 32.0, 3.0], [-400.0, 32.0, 0.0]], (0, 32), (64, 32), 100)
    np.testing.assert_allclose(w_o, [[0.0, 0.0, 1.0]] * 2, atol=1e-15)


def test_oblique_line_geometry():
    """A line at 30 deg from east: zero along-track component, across-track = perpendicular."""
    heading = np.radians(30.0)
    along = np.array([np.cos(heading), np.sin(heading)])
    left = np.array([-along[1], along[0]])
    start = np.array([600010.0, 4500020.0])        # large map coordinates stay exact
    rng = np.random.default_rng(1)
    s = rng.uniform(-300.0, 300.0, 500)             # beyond the segment's ends too
    d = rng.uniform(-40.0, 40.0, 500)               # signed distance to the left of the line
    z = rng.uniform(400.0, 420.0, 500)
    xy = start + s[:, None] * along + d[:, None] * left
    positions = np.column_stack([xy, z])
    altitude = 560.0
    w_o = view_vectors_flight_line(positions, start, start + 80.0 * along, altitude)
    expected = _unit(np.column_stack([-d[:, None] * left, altitude - z]))
    np.testing.assert_allclose(w_o, expected, atol=1e-9)
    np.testing.assert_allclose(w_o[:, :2] @ along, 0.0, atol=1e-9)
    # Only the line matters: swapped or shifted end points give the same vectors.
    swapped = view_vectors_flight_line(positions, start + 80.0 * along, start, altitude)
    shifted = view_vectors_flight_line(positions, start - 500 * along, start + 7 * along, altitude)
    np.testing.assert_allclose(swapped, w_o, atol=1e-9)
    np.testing.assert_allclose(shifted, w_o, atol=1e-9)
    # View zenith = atan(|d| / (h - z)).
    theta_o = np.degrees(np.arccos(w_o[:, 2]))
    np.testing.assert_allclose(theta_o, np.degrees(np.arctan2(np.abs(d), altitude - z)), atol=1e-7)


def test_rotating_the_scene_rotates_the_vectors():
    rng = np.random.default_rng(2)
    positions = np.column_stack([rng.uniform(-50, 50, (200, 2)), rng.uniform(0, 10, 200)])
    a, b = np.array([-60.0, 5.0]), np.array([60.0, -3.0])
    w_o = view_vectors_flight_line(positions, a, b, 120.0)
    angle = np.radians(123.0)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    rotated = np.column_stack([positions[:, :2] @ rot.T, positions[:, 2]])
    w_rot = view_vectors_flight_line(rotated, rot @ a, rot @ b, 120.0)
    np.testing.assert_allclose(w_rot[:, :2], w_o[:, :2] @ rot.T, atol=1e-12)
    np.testing.assert_allclose(w_rot[:, 2], w_o[:, 2], atol=1e-12)


def test_sensor_positions_are_feet_of_perpendiculars():
    sensor = flight_line_sensor_positions([[3.0, 4.0, 1.0], [10.0, 0.0, 2.0]], (0, 0), (1, 1), 50.0)
    np.testing.assert_allclose(sensor, [[3.5, 3.5, 50.0], [5.0, 5.0, 50.0]], atol=1e-12)


def test_sensor_below_samples_is_an_input_error():
    """altitude_m given above ground (100 m) for a roof at 500 m: a user mistake."""
    positions = np.array([[0.0, 10.0, 480.0], [5.0, -10.0, 520.0], [9.0, 0.0, 90.0]])
    with pytest.raises(InputError) as err:
        view_vectors_flight_line(positions, (0, 0), (10, 0), 100.0, source="survey.toml swath-1")
    message = str(err.value)
    assert message.startswith("survey.toml swath-1: ") and "\n" not in message
    assert "2 of 3 samples" in message and "520.00" in message
    w_o = view_vectors_flight_line(positions, (0, 0), (10, 0), 100.0, check=False)
    assert np.all(w_o[:2, 2] < 0.0) and w_o[2, 2] > 0.0
    sensors = flight_line_sensor_positions(positions, (0, 0), (10, 0), 100.0)
    np.testing.assert_array_equal(sensor_below_sample(positions, sensors), [True, True, False])


def test_degenerate_line_is_an_input_error():
    with pytest.raises(InputError, match="same point"):
        view_vectors_flight_line([[0.0, 0.0, 0.0]], (600010.0, 4500020.0), (600010.0, 4500020.0),
                                 560.0, source="survey.toml")


def test_trajectory_matches_flight_line_when_on_the_line():
    """A trajectory whose row positions are the perpendicular feet reproduces the line model."""
    rng = np.random.default_rng(4)
    rows_total = 300
    along = _unit(np.array([1.0, 0.4]))
    start = np.array([1000.0, 2000.0])
    trajectory = np.column_stack([start + np.arange(rows_total)[:, None] * 0.1 * along,
                                  np.full(rows_total, 150.0)])
    rows = rng.integers(0, rows_total, 800)
    across = rng.uniform(-30, 30, 800)
    left = np.array([-along[1], along[0]])
    positions = np.column_stack([trajectory[rows, :2] + across[:, None] * left,
                                 rng.uniform(0, 5, 800)])
    w_traj = view_vectors_trajectory(positions, rows, trajectory)
    w_line = view_vectors_flight_line(positions, start, start + along, 150.0)
    np.testing.assert_allclose(w_traj, w_line, atol=1e-9)


def test_trajectory_real_sensor_positions():
    """Each sample is seen from its own row's position, wherever that is."""
    trajectory = np.array([[0.0, 0.0, 100.0], [10.0, 5.0, 110.0], [20.0, -5.0, 90.0]])
    positions = np.array([[0.0, 0.0, 0.0], [10.0, 15.0, 10.0], [20.0, -5.0, 0.0]])
    w_o = view_vectors_trajectory(positions, np.array([0, 1, 2]), trajectory)
    np.testing.assert_allclose(w_o, _unit(trajectory - positions), atol=1e-15)
    with pytest.raises(InputError, match="3 rows"):
        view_vectors_trajectory(positions, np.array([0, 1, 3]), trajectory, source="traj.csv")
    with pytest.raises(InputError, match="not above"):
        view_vectors_trajectory(positions + [0, 0, 95.0], np.array([0, 1, 2]), trajectory,
                                source="traj.csv")


def test_real_lidar_tile(shared_data):
    """110,000 real Autzen LiDAR points (feet): unit vectors perpendicular to the line."""
    import laspy

    las = laspy.read(shared_data / "autzen-lidar-rgb" / "autzen_trim.laz")
    positions = np.column_stack([las.x, las.y, las.z]).astype(np.float64)
    start = positions[:, :2].min(axis=0)
    end = positions[:, :2].max(axis=0)
    altitude = float(positions[:, 2].max()) + 300.0
    w_o = view_vectors_flight_line(positions, start, end, altitude)
    along = _unit(end - start)
    np.testing.assert_allclose(np.linalg.norm(w_o, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(w_o[:, :2] @ along, 0.0, atol=1e-9)
    # Distance from the line recovered from the vectors equals the 2D point-line distance.
    dist = np.abs(np.cross(np.broadcast_to(along, positions[:, :2].shape), positions[:, :2] - start))
    horiz = np.hypot(w_o[:, 0], w_o[:, 1]) / w_o[:, 2] * (altitude - positions[:, 2])
    np.testing.assert_allclose(horiz, dist, rtol=1e-9, atol=1e-6)


# --- read_trajectory_csv ---------------------------------------------------------------------

def test_read_trajectory_csv(tmp_path):
    path = tmp_path / "swath1_trajectory.csv"
    path.write_text(" Row , X ,y,z,gps_time\n"
                    "2, 600020.5, 4500020.0, 560.2, 3.0\n"
                    "0, 600000.5, 4500020.0, 560.0, 1.0\n"
                    "\n"
                    "1, 600010.5, 4500020.0, 560.1, 2.0\n")
    trajectory = read_trajectory_csv(path, n_rows=3)
    np.testing.assert_array_equal(trajectory, [[600000.5, 4500020.0, 560.0],
                                               [600010.5, 4500020.0, 560.1],
                                               [600020.5, 4500020.0, 560.2]])
    assert trajectory.dtype == np.float64


@pytest.mark.parametrize("text, problem", [
    ("", "empty"),
    ("row,x,y\n0,1,2\n", "lacks column(s) z"),
    ("row,x,y,z\n", "no positions"),
    ("row,x,y,z\n0,1,2,3\n1,1,2\n", "line 3 has 3 fields"),
    ("row,x,y,z\n0,1,2,3\n1,1,north,3\n", "line 3: y 'north' is not a number"),
    ("row,x,y,z\n0,1,2,nan\n", "line 2 has a non-finite value"),
    ("row,x,y,z\n0,1,2,3\n0.5,1,2,3\n", "row 0.5 is not a whole number"),
    ("row,x,y,z\n0,1,2,3\n0,1,2,3\n", "row 0 appears more than once"),
    ("row,x,y,z\n0,1,2,3\n2,1,2,3\n", "row 1 is missing"),
    ("row,x,y,z\n-1,1,2,3\n0,1,2,3\n", "row -1 is negative"),
])
def test_malformed_trajectory_is_an_input_error(tmp_path, text, problem):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        read_trajectory_csv(path)
    message = str(err.value)
    assert message.startswith(f"{path}: ") and "\n" not in message
    assert problem in message


def test_trajectory_file_problems(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_trajectory_csv(tmp_path / "missing.csv")
    path = tmp_path / "short.csv"
    path.write_text("row,x,y,z\n0,1,2,3\n1,1,2,3\n")
    with pytest.raises(InputError, match="2 rows, the swath has 5 lines"):
        read_trajectory_csv(path, n_rows=5)
