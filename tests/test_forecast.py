# SPDX-License-Identifier: GPL-3.0-or-later
"""Table 4 forecast: flight plans, the union of occupations, and analytic cases."""

from __future__ import annotations

import datetime as dt
import json

import laspy
import numpy as np
import pytest

from spectral_brdf.core import forecast
from spectral_brdf.core.binning import BinGrid
from spectral_brdf.core.forecast import (
    ForecastReducer,
    PlannedFlight,
    fallback_azimuth_offsets_deg,
    forecast_occupation,
    plan_flights,
    plan_flights_for_sun,
)
from spectral_brdf.core.frames import local_angles
from spectral_brdf.core.io.survey import Sun
from spectral_brdf.core.normals import estimate_normals
from spectral_brdf.core.sensor import view_vectors_flight_line
from spectral_brdf.core.solar import solar_position, sun_vector
from spectral_brdf.core.statistics import occupation_table

GRID = BinGrid()
PAPER_SUN = sun_vector(54.62, 137.51)
# The example site and date of docs/SURVEY.md.
SITE = {"latitude_deg": 41.29, "longitude_deg": -7.74}
MORNING = dt.datetime(2021, 7, 14, 9, 20, tzinfo=dt.timezone.utc)


def _direction(theta_deg, compass_deg):
    th, az = np.radians(theta_deg), np.radians(compass_deg)
    return np.stack([np.sin(th) * np.sin(az), np.sin(th) * np.cos(az), np.cos(th)], axis=-1)


def _flat_ground_with_views_in_every_cell():
    """256 horizontal samples whose views hit the centre of every (theta_o, phi_o) cell for
    any sun whose compass azimuth is a multiple of 22.5 deg (phi_o = sun az - view az)."""
    t = (np.arange(16) + 0.5) * 5.625
    p = (np.arange(16) + 0.5) * 22.5
    tt, pp = np.meshgrid(t, p, indexing="ij")
    w_o = _direction(tt.ravel(), -pp.ravel())
    normals = np.tile([0.0, 0.0, 1.0], (256, 1))
    return normals, w_o


def test_flat_ground_uniform_views_fill_one_range_per_flight():
    normals, w_o = _flat_ground_with_views_in_every_cell()
    # Elevations 80, 60, 40, 20: theta_i 10, 30, 50, 70, one per incident range.
    suns = [sun_vector(80, 0), sun_vector(60, 90), sun_vector(40, 180), sun_vector(20, 270)]
    out = forecast_occupation(normals, w_o, suns, GRID)
    assert out["table4_occupation_pct"] == {"1": 25.0, "2": 50.0, "4": 100.0}
    assert out["occupation"]["1"]["per_range_occupation_pct"] == [100.0, 0.0, 0.0, 0.0]
    assert out["occupation"]["2"]["per_range_occupation_pct"] == [100.0, 100.0, 0.0, 0.0]
    assert out["occupation"]["4"]["per_range_occupation_pct"] == [100.0] * 4
    # Flat ground has one normal direction: one normal cell per range that is lit.
    assert out["normal_coverage"]["4"]["occupied_cells"] == 4
    assert out["normal_coverage"]["4"]["union_coverage_pct"] == 100.0 / 256
    assert [f["samples_binned"] for f in out["flights"]] == [256] * 4
    json.dumps(out, allow_nan=False)


def test_same_sun_repeated_changes_nothing_and_equals_table2():
    rng = np.random.default_rng(0)
    n = 5000
    normals = _direction(rng.uniform(0, 40, n), rng.uniform(0, 360, n))
    positions = np.column_stack([rng.uniform(0, 100, n), rng.uniform(-40, 40, n), np.zeros(n)])
    w_o = view_vectors_flight_line(positions, (0.0, 0.0), (100.0, 0.0), 100.0)
    out = forecast_occupation(normals, w_o, [PAPER_SUN] * 4, GRID)
    t4 = out["table4_occupation_pct"]
    assert t4["1"] == t4["2"] == t4["4"] > 0
    # Column 1 is Table 2 of the same samples binned the pipeline's way.
    keep = (normals @ PAPER_SUN >= np.cos(np.radians(85))) & (np.sum(normals * w_o, 1) > 0)
    cells = GRID.cell_index(*local_angles(PAPER_SUN, w_o[keep], normals[keep]))
    counts = np.bincount(cells[cells >= 0], minlength=GRID.n_cells).reshape(GRID.shape)
    table2 = occupation_table(counts)
    assert t4["1"] == table2["overall_occupation_pct"]
    assert out["occupation"]["1"]["per_range_occupation_pct"] == table2["per_range_occupation_pct"]


def test_more_flights_never_decrease_occupation():
    rng = np.random.default_rng(1)
    n = 4000
    normals = _direction(rng.uniform(0, 50, n), rng.uniform(0, 360, n))
    positions = np.column_stack([rng.uniform(0, 100, n), rng.uniform(-40, 40, n), np.zeros(n)])
    w_o = view_vectors_flight_line(positions, (0.0, 0.0), (100.0, 0.0), 100.0)
    plan = plan_flights(None, None, 6, time_utc=MORNING, **SITE)
    out = forecast_occupation(normals, w_o, plan, GRID, flight_counts=(1, 2, 3, 4, 5, 6))
    values = [out["table4_occupation_pct"][str(k)] for k in range(1, 7)]
    assert all(b >= a for a, b in zip(values, values[1:]))
    assert values[-1] > values[0]
    cover = [out["normal_coverage"][str(k)]["overall_coverage_pct"] for k in range(1, 7)]
    assert all(b >= a for a, b in zip(cover, cover[1:]))
    assert out["flights"][0]["kind"] == "survey" and out["flights"][1]["kind"] == "daylight"


def test_unlit_and_back_facing_samples_are_dropped():
    wall_east = np.array([[1.0, 0.0, 0.0]])
    w_o_east = np.array([_direction(60, 90)])              # sensor to the east: facing
    lit_east, west = sun_vector(10, 90), sun_vector(30, 270)
    out = forecast_occupation(wall_east, w_o_east, [west, lit_east], GRID, flight_counts=(1, 2))
    assert [f["samples_lit"] for f in out["flights"]] == [0, 1]
    assert out["table4_occupation_pct"] == {"1": 0.0, "2": 100.0 / 1024}
    behind = forecast_occupation(wall_east, np.array([_direction(60, 270)]), [lit_east], GRID,
                                 flight_counts=(1,))
    assert behind["flights"][0]["samples_lit"] == 0
    # The 85 deg rule on flat ground: a sun at 4 deg does not light it; at 6 deg it does, but
    # theta_i = 84 deg lies outside the 0-80 grid.
    flat, up = np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 1.0]])
    low = forecast_occupation(flat, up, [sun_vector(4, 0), sun_vector(6, 0)], GRID, (1, 2))
    assert [(f["samples_lit"], f["samples_binned"]) for f in low["flights"]] == [(0, 0), (1, 0)]
    with pytest.raises(ValueError, match="sun vectors"):
        forecast_occupation(flat, up, [PAPER_SUN], GRID, (1, 2))


def test_real_roof_normals_forecast(shared_data):
    las = laspy.read(shared_data / "classified-lidar-las14"
                     / "file_with_both_wkt_and_geotiff_vlrs.las")
    xyz = np.stack([las.x, las.y, las.z], axis=1)
    roofs = xyz[np.asarray(las.classification) == 6]
    normals = estimate_normals(xyz, roofs, k=20).astype(np.float64)
    centre = roofs.mean(axis=0)
    w_o = view_vectors_flight_line(roofs, centre[:2] - [50, 0], centre[:2] + [50, 0],
                                   centre[2] + 100.0)
    plan = plan_flights(54.62, 137.51, 4)                 # angles only: azimuth fallback
    out = forecast_occupation(normals, w_o, plan, GRID)
    t4 = out["table4_occupation_pct"]
    assert 0 < t4["1"] < t4["2"] <= t4["4"] < 100
    keep = (normals @ PAPER_SUN >= np.cos(np.radians(85))) & (np.sum(normals * w_o, 1) > 0)
    cells = GRID.cell_index(*local_angles(PAPER_SUN, w_o[keep], normals[keep]))
    counts = np.bincount(cells[cells >= 0], minlength=GRID.n_cells).reshape(GRID.shape)
    assert t4["1"] == occupation_table(counts)["overall_occupation_pct"]
    # The union of the four flights is at least the best single one and at most their sum.
    singles = [f["overall_occupation_pct"] for f in out["flights"]]
    assert max(singles) <= t4["4"] <= sum(singles)


# ---- flight plans --------------------------------------------------------------------------


def test_daylight_plan_spreads_flights_over_the_window():
    plan = plan_flights(None, None, 4, time_utc=MORNING, **SITE)
    assert [f.kind for f in plan] == ["survey", "daylight", "daylight", "daylight"]
    e, a = solar_position(MORNING, SITE["latitude_deg"], SITE["longitude_deg"])
    assert (plan[0].elevation_deg, plan[0].azimuth_deg) == (e, a)
    extra = sorted(plan[1:], key=lambda f: f.time_utc)
    # Both ends of the window have the sun at 20 deg; the middle is near solar noon.
    assert extra[0].elevation_deg == pytest.approx(20.0, abs=0.02)
    assert extra[2].elevation_deg == pytest.approx(20.0, abs=0.02)
    assert extra[0].azimuth_deg < 180 < extra[2].azimuth_deg
    assert extra[1].time_utc - extra[0].time_utc == extra[2].time_utc - extra[1].time_utc
    assert abs(extra[1].azimuth_deg - 180.0) < 5.0 and extra[1].elevation_deg > 65
    # Ordered by distance from the 09:20 flight: the afternoon end first, the morning end last.
    assert plan[1].time_utc == extra[2].time_utc and plan[3].time_utc == extra[0].time_utc
    two = plan_flights(None, None, 2, time_utc=MORNING, **SITE)
    assert two[1].time_utc == extra[2].time_utc
    np.testing.assert_allclose(plan[1].sun_vector, sun_vector(plan[1].elevation_deg,
                                                              plan[1].azimuth_deg))


def test_fallback_plan_rotates_the_azimuth():
    assert fallback_azimuth_offsets_deg(1) == [180.0]
    assert fallback_azimuth_offsets_deg(3) == [180.0, 90.0, 270.0]
    plan = plan_flights(54.62, 137.51, 4)
    assert [f.kind for f in plan] == ["survey"] + ["azimuth-offset"] * 3
    assert [f.azimuth_deg for f in plan] == pytest.approx([137.51, 317.51, 227.51, 47.51])
    assert {f.elevation_deg for f in plan} == {54.62}
    # Polar night: the sun never reaches 20 deg, so the fallback is used with a time too.
    arctic = plan_flights(5.0, 180.0, 2, time_utc="2021-12-21T11:00:00Z", latitude_deg=70.0,
                          longitude_deg=20.0)
    assert arctic[1].kind == "azimuth-offset" and arctic[1].azimuth_deg == 0.0


def test_plan_from_a_survey_sun():
    angles_only = Sun(elevation_deg=54.62, azimuth_deg=137.51)
    assert plan_flights_for_sun(angles_only)[1].kind == "azimuth-offset"
    timed = Sun(time_utc=MORNING, **SITE)
    plan = plan_flights_for_sun(timed, 4)
    assert [f.kind for f in plan] == ["survey"] + ["daylight"] * 3
    assert isinstance(plan[0], PlannedFlight) and plan[0].time_utc == MORNING
    assert plan_flights(None, None, 1, time_utc=MORNING, **SITE)[0].to_dict()["time_utc"] == \
        "2021-07-14T09:20:00+00:00"


def test_forecast_reducer_keeps_the_occupation_exactly():
    grid = BinGrid((0.0, 20.0, 40.0, 60.0, 80.0), 16, 16)
    rng = np.random.default_rng(4)
    m = 60_000
    tilt = np.radians(rng.uniform(0, 50, m))
    az = rng.uniform(0, 2 * np.pi, m)
    n = np.column_stack([np.sin(tilt) * np.sin(az), np.sin(tilt) * np.cos(az), np.cos(tilt)])
    view_t = np.radians(rng.uniform(0, 20, m))
    view_a = rng.uniform(0, 2 * np.pi, m)
    w_o = np.column_stack([np.sin(view_t) * np.sin(view_a), np.sin(view_t) * np.cos(view_a),
                           np.cos(view_t)])
    n32, w32 = n.astype(np.float32), w_o.astype(np.float32)
    plan = forecast.plan_flights(54.62, 137.51, n_flights=4)
    reducer = ForecastReducer(grid, plan)
    for part in range(0, m, 7_000):
        reducer.add(n32[part:part + 7_000], w32[part:part + 7_000])
    kept_n, kept_w = reducer.samples()
    assert kept_n.shape[0] <= 2 * 4 * grid.n_cells
    assert kept_n.shape[0] < m / 5
    full = forecast.forecast_occupation(n32, w32, plan, grid)
    reduced = forecast.forecast_occupation(kept_n, kept_w, plan, grid)
    assert reduced["table4_occupation_pct"] == full["table4_occupation_pct"]
    assert reduced["occupation"] == full["occupation"]
    assert reduced["normal_coverage"] == full["normal_coverage"]
