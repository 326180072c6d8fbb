# SPDX-License-Identifier: GPL-3.0-or-later
"""Sun vector and solar position: the published SPA example and pvlib's SPA as a peer."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from spectral_brdf.core.errors import InputError
from spectral_brdf.core.solar import (
    check_sun_above_horizon,
    daylight_times,
    solar_position,
    sun_angles,
    sun_vector,
)



def _spa():
    """pvlib's NREL SPA (test-only dependency, pyproject's `test` extra)."""
    import pvlib.spa

    return pvlib.spa


def _separation_deg(e1, a1, e2, a2):
    dots = np.sum(sun_vector(e1, a1) * sun_vector(e2, a2), axis=-1)
    return np.degrees(np.arccos(np.clip(dots, -1.0, 1.0)))


# --- sun_vector ------------------------------------------------------------------------------

def test_sun_vector_cardinal_directions():
    np.testing.assert_allclose(sun_vector(0.0, 0.0), [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(sun_vector(0.0, 90.0), [1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(sun_vector(0.0, 180.0), [0.0, -1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(sun_vector(0.0, 270.0), [-1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(sun_vector(90.0, 123.0), [0.0, 0.0, 1.0], atol=1e-15)
    v = sun_vector(30.0, 45.0)
    np.testing.assert_allclose(v, [np.cos(np.pi / 6) / np.sqrt(2)] * 2 + [0.5], atol=1e-15)
    assert v.dtype == np.float64 and v.shape == (3,)


def test_sun_vector_broadcasts_and_inverts():
    rng = np.random.default_rng(3)
    e = rng.uniform(0.5, 89.5, 500)
    a = rng.uniform(0.0, 360.0, 500)
    v = sun_vector(e, a)
    assert v.shape == (500, 3)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-14)
    e2, a2 = sun_angles(v)
    np.testing.assert_allclose(e2, e, atol=1e-10)
    np.testing.assert_allclose((a2 - a + 180.0) % 360.0 - 180.0, 0.0, atol=1e-9)


@pytest.mark.parametrize("bad", [-5.0, 0.0, 95.0, float("nan")])
def test_sun_below_horizon_is_an_input_error(bad):
    with pytest.raises(InputError) as err:
        check_sun_above_horizon(bad, "survey.toml [flight morning] sun")
    message = str(err.value)
    assert message.startswith("survey.toml [flight morning] sun: ")
    assert "\n" not in message


def test_sun_above_horizon_passes():
    check_sun_above_horizon(54.62, "survey.toml")
    check_sun_above_horizon(np.array([0.1, 45.0, 90.0]), "survey.toml")


# --- solar_position --------------------------------------------------------------------------

SPA_EXAMPLE = dict(latitude_deg=39.742476, longitude_deg=-105.1786, elevation_m=1830.14,
                   pressure_hpa=820.0, temperature_c=11.0, delta_t_s=67.0)


def test_published_spa_example():
    """Reda & Andreas (2004) Table A4.1: 2003-10-17 12:30:30 local time at UTC-7."""
    elevation, azimuth = solar_position("2003-10-17T12:30:30-07:00", **SPA_EXAMPLE)
    # Measured: zenith off by 0.0009 deg, azimuth by 0.0055 deg.
    assert abs((90.0 - elevation) - 50.11162) < 0.005
    assert abs(azimuth - 194.34024) < 0.01


def test_time_forms_agree():
    forms = [
        "2003-10-17T12:30:30-07:00",
        "2003-10-17T19:30:30Z",
        "2003-10-17 19:30:30",
        dt.datetime(2003, 10, 17, 19, 30, 30),
        dt.datetime(2003, 10, 17, 12, 30, 30, tzinfo=dt.timezone(dt.timedelta(hours=-7))),
        np.datetime64("2003-10-17T19:30:30"),
    ]
    results = np.array([solar_position(t, **SPA_EXAMPLE) for t in forms])
    np.testing.assert_allclose(results - results[0], 0.0, atol=1e-9)
    arr = np.array(["2003-10-17T19:30:30", "2003-10-17T19:30:30"], dtype="datetime64[s]")
    e, a = solar_position(arr, **SPA_EXAMPLE)
    assert e.shape == (2,) and a.shape == (2,)
    np.testing.assert_allclose(e, results[0, 0], atol=1e-9)


def _random_cases(n, seed):
    rng = np.random.default_rng(seed)
    t0 = np.datetime64("1950-01-01T00:00:00", "s").astype(np.int64)
    t1 = np.datetime64("2050-12-31T23:59:59", "s").astype(np.int64)
    unix_s = rng.integers(t0, t1, n)
    return dict(
        unix_s=unix_s,
        lat=rng.uniform(-89.0, 89.0, n),
        lon=rng.uniform(-180.0, 180.0, n),
        height_m=rng.uniform(0.0, 4000.0, n),
        pressure_hpa=rng.uniform(600.0, 1050.0, n),
        temperature_c=rng.uniform(-30.0, 40.0, n),
    )


def _pvlib_reference(c, delta_t_s=67.0):
    theta, theta0, e, e0, phi, eot = _spa().solar_position_numpy(
        c["unix_s"].astype(np.float64), c["lat"], c["lon"], c["height_m"], c["pressure_hpa"],
        c["temperature_c"], delta_t_s, 0.5667, numthreads=1)
    return e, e0, phi


def test_against_pvlib_spa_1950_2050():
    c = _random_cases(20000, seed=11)
    e_ref, e0_ref, a_ref = _pvlib_reference(c)
    times = c["unix_s"].astype("datetime64[s]")
    e, a = solar_position(times, c["lat"], c["lon"], c["height_m"], c["pressure_hpa"],
                          c["temperature_c"], delta_t_s=67.0)
    # SPA switches refraction off below -0.8334 deg, a 0.6 deg step; a 0.01 deg difference in
    # the airless elevation can put the two implementations on opposite sides of it.
    away_from_switch = np.abs(e0_ref + 0.83337) > 0.02
    de = np.abs(e - e_ref)[away_from_switch]
    sep = _separation_deg(e, a, e_ref, a_ref)[away_from_switch]
    assert de.max() <= 0.05
    assert sep.max() <= 0.05
    assert de.max() < 0.01 and sep.max() < 0.01  # the module docstring's claim (measured 0.0096)
    # Azimuth: ill-defined near the zenith (error ~ separation / cos e); daytime below 75 deg.
    day = (e_ref > 0.0) & (e_ref < 75.0)
    da = np.abs((a - a_ref + 180.0) % 360.0 - 180.0)[day]
    assert da.max() <= 0.05
    # The airless (topocentric) elevation, everywhere including the night side.
    e_airless, _ = solar_position(times, c["lat"], c["lon"], c["height_m"], refraction=False,
                                  delta_t_s=67.0)
    assert np.abs(e_airless - e0_ref).max() < 0.01


def test_against_pvlib_on_a_site_grid():
    """Hourly over one day per decade at a few real places (incl. the paper's Vila Real)."""
    sites = np.array([[41.29, -7.74, 480.0],     # UTAD, Vila Real (the paper's survey)
                      [37.78, -3.79, 570.0],     # Jaen
                      [-33.87, 151.21, 20.0],    # Sydney
                      [64.14, -21.94, 30.0],     # Reykjavik
                      [0.0, 0.0, 0.0]])
    days = np.array([f"{y}-{m:02d}-15" for y in range(1950, 2051, 10) for m in (3, 6, 9, 12)],
                    dtype="datetime64[s]")
    hours = np.arange(24) * np.timedelta64(3600, "s")
    times = (days[:, None] + hours[None, :]).ravel()
    t, s = np.meshgrid(times, np.arange(len(sites)), indexing="ij")
    t, s = t.ravel(), s.ravel()
    c = dict(unix_s=t.astype(np.int64), lat=sites[s, 0], lon=sites[s, 1], height_m=sites[s, 2],
             pressure_hpa=np.full(t.size, 1013.25), temperature_c=np.full(t.size, 12.0))
    e_ref, e0_ref, a_ref = _pvlib_reference(c)
    e, a = solar_position(t, c["lat"], c["lon"], c["height_m"], delta_t_s=67.0)
    up = e0_ref > -0.8
    assert np.abs(e - e_ref)[up].max() <= 0.05
    assert _separation_deg(e, a, e_ref, a_ref)[up].max() <= 0.05


def test_solar_noon_is_due_south_in_the_north():
    """Physical anchor: at the June solstice noon in Vila Real the sun is south, ~72 deg up."""
    window = daylight_times("2021-06-21", 41.29, -7.74, 0.0)
    e, a = solar_position(window.highest_sun_utc, 41.29, -7.74)
    assert abs(a - 180.0) < 0.5
    # Noon elevation = 90 - latitude + declination (23.44) + refraction (~0.01).
    assert abs(e - (90.0 - 41.29 + 23.44)) < 0.1


@pytest.mark.parametrize("bad, kwargs", [
    ("yesterday", {}),
    ("1021-07-14T11:20:00Z", {}),
    ("2021-07-14T11:20:00Z", {"latitude_deg": 95.0}),
    ("2021-07-14T11:20:00Z", {"longitude_deg": 200.0}),
])
def test_bad_inputs_are_input_errors(bad, kwargs):
    args = {"latitude_deg": 41.29, "longitude_deg": -7.74} | kwargs
    with pytest.raises(InputError) as err:
        solar_position(bad, source="survey.toml [flight morning] sun", **args)
    assert str(err.value).startswith("survey.toml [flight morning] sun: ")
    assert "\n" not in str(err.value)


# --- daylight_times --------------------------------------------------------------------------

def test_daylight_window_edges_and_noon():
    lat, lon = 41.29, -7.74
    window = daylight_times(dt.date(2021, 7, 14), lat, lon, 30.0)
    assert window.start_utc < window.highest_sun_utc < window.end_utc
    for t in (window.start_utc, window.end_utc):
        e, _ = solar_position(t, lat, lon)
        assert abs(e - 30.0) < 0.01  # refined to a second: 0.004 deg at most
    e_noon, _ = solar_position(window.highest_sun_utc, lat, lon)
    assert abs(e_noon - window.max_elevation_deg) < 1e-3
    # An hour either side of noon the sun is lower.
    hour = dt.timedelta(hours=1)
    assert solar_position(window.highest_sun_utc - hour, lat, lon)[0] < e_noon
    assert solar_position(window.highest_sun_utc + hour, lat, lon)[0] < e_noon


def test_daylight_window_against_pvlib():
    """pvlib's SPA puts the sun at the asked elevation at our window edges and lower a minute
    either side of our highest sun; with -0.8333 deg airless, the edges are SPA's own sunrise and
    sunset (pvlib's routine, where it handles the UTC day: Vila Real, Reykjavik)."""
    import pandas as pd
    from pvlib.solarposition import spa_python, sun_rise_set_transit_spa

    for lat, lon, day, minimum, refraction in [
            (41.29, -7.74, "2021-07-14", 30.0, True), (-33.87, 151.21, "1987-01-03", 10.0, True),
            (64.14, -21.94, "2040-03-20", -0.8333, False), (41.29, -7.74, "1961-12-01", -0.8333, False)]:
        window = daylight_times(day, lat, lon, minimum, refraction=refraction)
        minute = dt.timedelta(minutes=1)
        t = pd.DatetimeIndex([window.start_utc, window.end_utc, window.highest_sun_utc - minute,
                              window.highest_sun_utc, window.highest_sun_utc + minute])
        ref = spa_python(t, lat, lon)
        e = (ref["apparent_elevation"] if refraction else ref["elevation"]).to_numpy()
        assert np.abs(e[:2] - minimum).max() < 0.015, (day, e)
        assert e[3] > e[2] and e[3] > e[4]
        if minimum == -0.8333:
            noon = pd.DatetimeIndex([pd.Timestamp(day, tz="UTC") + pd.Timedelta(hours=12 - lon / 15)])
            rst = sun_rise_set_transit_spa(noon, lat, lon)
            for ours, key in [(window.start_utc, "sunrise"), (window.end_utc, "sunset")]:
                theirs = rst[key].iloc[0]
                assert abs((pd.Timestamp(ours) - theirs).total_seconds()) < 5.0, (day, key)


def test_polar_day_and_night():
    day = daylight_times("2021-06-21", 78.22, 15.65, 0.0)   # Longyearbyen, midnight sun
    assert day.start_utc is not None and (day.end_utc - day.start_utc) >= dt.timedelta(hours=23)
    night = daylight_times("2021-12-21", 78.22, 15.65, 0.0)  # polar night
    assert night.start_utc is None and night.end_utc is None
    assert night.max_elevation_deg < 0.0
