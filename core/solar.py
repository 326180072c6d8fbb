# SPDX-License-Identifier: GPL-3.0-or-later
"""The sun: its direction vector, its position for a time and place, and daylight windows.

Conventions (docs/DESIGN.md, docs/CONVENTIONS.md): east-north-up world frame, the sun vector
``w_i`` points from the surface toward the sun, elevation ``e`` above the horizon and compass
azimuth ``a`` clockwise from north, so ``w_i = (cos e sin a, cos e cos a, sin e)``.

Solar position algorithm
------------------------
``solar_position`` combines, written from the published equations:

* the low-accuracy solar coordinates of Meeus (1998), *Astronomical Algorithms*, 2nd ed.,
  ch. 25 (geometric mean longitude and anomaly, equation of the centre, radius vector), whose
  stated accuracy is 0.01 deg in the apparent longitude;
* the abridged nutation series of Meeus ch. 22 (four terms each for the nutation in longitude and
  obliquity, 0.5 arcsec) and the aberration constant, for the apparent longitude and obliquity;
* Greenwich mean sidereal time of Meeus eq. (12.4), made apparent with the equation of the
  equinoxes;
* the topocentric parallax correction and the atmospheric-refraction formula of the NREL Solar
  Position Algorithm (Reda & Andreas 2004, NREL/TP-560-34302, sections 3.12-3.14), so that the
  observer's height, pressure and temperature enter exactly as in SPA.

Against pvlib's implementation of the full SPA (0.0003 deg) the result stays within 0.01 deg in
elevation and in great-circle distance for 1950-2050 (tests/test_solar.py measures it: 0.0096
deg at most on 20,000 random cases), well inside the 0.05 deg this project needs (a bin of the
paper's 16 x 16 grid is 5.6 deg wide). Exception, shared with SPA itself: refraction is switched
off below -0.8334 deg, a 0.6 deg step, so within 0.01 deg of that elevation the two may differ
by the step. Times are accepted for 1900-2100 (anything else is taken for a typo).
"""

from __future__ import annotations

import datetime as _dt
from typing import NamedTuple

import numpy as np

from .errors import InputError

# SPA's atmospheric refraction at sunrise/sunset and the sun's apparent radius (deg): below
# -(radius + refraction) the refraction formula is not applied, as in Reda & Andreas (2004).
_SPA_ATMOS_REFRACT_DEG = 0.5667
_SUN_RADIUS_DEG = 0.26667
_EARTH_RADIUS_M = 6378140.0
_EARTH_FLATTENING_RATIO = 0.99664719  # 1 - f, polar / equatorial radius
_UNIX_EPOCH_JD = 2440587.5
_J2000_JD = 2451545.0
_VALID_YEARS = (1900, 2100)  # outside this range the time is almost certainly a typo


def sun_vector(elevation_deg, azimuth_deg) -> np.ndarray:
    """Unit vector from the surface toward the sun in the east-north-up frame.

    Parameters
    ----------
    elevation_deg : float or array_like
        Elevation above the horizon (not the zenith angle).
    azimuth_deg : float or array_like
        Compass azimuth, clockwise from (grid) north: 0 north, 90 east, 180 south.

    Returns
    -------
    numpy.ndarray
        ``(cos e sin a, cos e cos a, sin e)``, float64, shape ``(3,)`` for scalars or
        ``broadcast_shape + (3,)`` for arrays.
    """
    e = np.radians(np.asarray(elevation_deg, dtype=np.float64))
    a = np.radians(np.asarray(azimuth_deg, dtype=np.float64))
    e, a = np.broadcast_arrays(e, a)
    cos_e = np.cos(e)
    return np.stack([cos_e * np.sin(a), cos_e * np.cos(a), np.sin(e)], axis=-1)


def sun_angles(w_i) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`sun_vector`: ``(elevation_deg, azimuth_deg)`` of an ENU direction.

    The azimuth is in [0, 360); for a vertical vector it is 0.
    """
    w = np.asarray(w_i, dtype=np.float64)
    w = w / np.linalg.norm(w, axis=-1, keepdims=True)
    elevation = np.degrees(np.arcsin(np.clip(w[..., 2], -1.0, 1.0)))
    azimuth = np.mod(np.degrees(np.arctan2(w[..., 0], w[..., 1])), 360.0)
    azimuth = np.where(azimuth >= 360.0, 0.0, azimuth)
    return elevation, azimuth


def check_sun_above_horizon(elevation_deg, source=None) -> None:
    """Raise :class:`InputError` when the sun is not above the horizon (or not a real angle).

    Parameters
    ----------
    elevation_deg : float or array_like
        Sun elevation(s) in degrees.
    source : str or os.PathLike, optional
        The file or survey key the elevation came from, named in the message.
    """
    e = np.asarray(elevation_deg, dtype=np.float64)
    if not np.all(np.isfinite(e)):
        raise InputError(source, "sun elevation_deg is not a finite number")
    if np.any(e > 90.0):
        raise InputError(source, f"sun elevation_deg {float(np.max(e)):g} is above 90 deg; "
                                 "give the elevation above the horizon (0-90)")
    if np.any(e <= 0.0):
        raise InputError(source, f"sun elevation_deg {float(np.min(e)):g} is not above the "
                                 "horizon: a sunlit survey needs elevation > 0 (is it the zenith "
                                 "angle or a local time given as UTC?)")


def _check_years(years, source) -> None:
    """Refuse years outside ``_VALID_YEARS``, naming the first such year as given.

    Called *before* a conversion to ``datetime64[ns]``, whose range (1678-2262) would wrap a
    year such as 2500 into the valid range or name a wrong year in the message.
    """
    years = np.asarray(years, dtype=np.int64)
    bad = (years < _VALID_YEARS[0]) | (years > _VALID_YEARS[1])
    if np.any(bad):
        raise InputError(source, f"time in year {int(years[bad].ravel()[0])} is outside "
                                 f"{_VALID_YEARS[0]}-{_VALID_YEARS[1]}, the range of the solar "
                                 "position algorithm")


def _datetime64_years(values: np.ndarray) -> np.ndarray:
    """Calendar years of datetime64 values in their own unit (no ns wrap); NaT as 1970."""
    y = values.astype("datetime64[Y]")
    return np.where(np.isnat(y), 0, y.astype(np.int64)) + 1970


def _as_datetime64_utc(time_utc, source) -> np.ndarray:
    """Times as ``datetime64[ns]`` in UTC. Naive datetimes and strings are taken as UTC."""

    def one(t):
        if isinstance(t, str):
            text = t.strip()
            try:
                t = _dt.datetime.fromisoformat(text)
            except ValueError:
                raise InputError(source, f"time {text!r} is not an ISO 8601 date-time "
                                         "(e.g. 2021-07-14T11:20:00Z)") from None
        if isinstance(t, _dt.datetime):
            _check_years(t.year, source)
            if t.tzinfo is not None:
                t = t.astimezone(_dt.timezone.utc).replace(tzinfo=None)
                _check_years(t.year, source)
            return np.datetime64(t, "ns")
        if isinstance(t, _dt.date):
            _check_years(t.year, source)
            return np.datetime64(_dt.datetime(t.year, t.month, t.day), "ns")
        if isinstance(t, np.datetime64):
            _check_years(_datetime64_years(np.asarray(t)), source)
            return t.astype("datetime64[ns]")
        raise InputError(source, f"time {t!r} is not a date-time")

    if isinstance(time_utc, np.ndarray) and np.issubdtype(time_utc.dtype, np.datetime64):
        _check_years(_datetime64_years(time_utc), source)
        times = time_utc.astype("datetime64[ns]")
    elif isinstance(time_utc, (str, _dt.date, np.datetime64)):
        times = np.asarray(one(time_utc))
    else:
        items = np.asarray(time_utc, dtype=object)
        times = np.array([one(t) for t in items.ravel()], dtype="datetime64[ns]")
        times = times.reshape(items.shape)
    if np.any(np.isnat(times)):
        raise InputError(source, "time is missing (NaT)")
    _check_years(times.astype("datetime64[Y]").astype(np.int64) + 1970, source)
    return times


def _julian_day_ut(times: np.ndarray) -> np.ndarray:
    seconds = times.astype("datetime64[ns]").astype(np.int64) / 1e9
    return _UNIX_EPOCH_JD + seconds / 86400.0


def _check_site(latitude_deg, longitude_deg, pressure_hpa, temperature_c, source):
    lat = np.asarray(latitude_deg, dtype=np.float64)
    lon = np.asarray(longitude_deg, dtype=np.float64)
    if not (np.all(np.isfinite(lat)) and np.all(np.abs(lat) <= 90.0)):
        raise InputError(source, "latitude_deg must be within -90..90")
    if not (np.all(np.isfinite(lon)) and np.all(np.abs(lon) <= 180.0)):
        raise InputError(source, "longitude_deg must be within -180..180 (east positive)")
    if not np.all(np.asarray(pressure_hpa, dtype=np.float64) > 0.0):
        raise InputError(source, "pressure_hpa must be positive")
    if not np.all(np.asarray(temperature_c, dtype=np.float64) > -273.15):
        raise InputError(source, "temperature_c must be above absolute zero")
    return lat, lon


def solar_position(time_utc, latitude_deg, longitude_deg, elevation_m=0.0,
                   pressure_hpa=1013.25, temperature_c=12.0, refraction=True, *,
                   delta_t_s=69.0, source=None):
    """Topocentric sun elevation and compass azimuth for times and places.

    Parameters
    ----------
    time_utc : datetime, str, numpy.datetime64 or array of them
        Time(s) in UTC. Naive datetimes, ISO strings without an offset and datetime64 values
        are UTC; aware datetimes and strings with an offset (``...Z``, ``...-07:00``) are
        converted.
    latitude_deg, longitude_deg : float or array_like
        Geodetic latitude (north positive) and longitude (east positive); broadcast with time.
    elevation_m : float or array_like
        Observer height above sea level (topocentric parallax).
    pressure_hpa, temperature_c : float or array_like
        Local mean pressure and temperature for the refraction correction.
    refraction : bool
        Apply SPA's refraction correction (apparent elevation) when True; the airless
        topocentric elevation when False.
    delta_t_s : float
        TT - UT in seconds (29 s in 1950, 64 s in 2000, 69 s in 2020). It only moves the sun
        along the ecliptic (1 deg per day), so the default keeps errors below 0.001 deg over
        1950-2050.
    source : str or os.PathLike, optional
        File or survey key named in an :class:`InputError`.

    Returns
    -------
    elevation_deg, azimuth_deg : float or numpy.ndarray
        Elevation above the horizon and azimuth clockwise from north in [0, 360), float64, of
        the broadcast shape of the inputs (floats for scalar inputs).

    Raises
    ------
    InputError
        Unparseable time, a year outside 1900-2100, latitude/longitude out of range.

    Notes
    -----
    Algorithm and accuracy: see the module docstring (Meeus low-accuracy solar coordinates plus
    SPA's parallax and refraction; within 0.01 deg of NREL SPA over 1950-2050).
    """
    times = _as_datetime64_utc(time_utc, source)
    lat, lon = _check_site(latitude_deg, longitude_deg, pressure_hpa, temperature_c, source)
    jd = _julian_day_ut(times)
    height_m = np.asarray(elevation_m, dtype=np.float64)
    pressure = np.asarray(pressure_hpa, dtype=np.float64)
    temperature = np.asarray(temperature_c, dtype=np.float64)
    jd, lat, lon, height_m, pressure, temperature = np.broadcast_arrays(
        jd, lat, lon, height_m, pressure, temperature)

    t_ut = (jd - _J2000_JD) / 36525.0
    t = t_ut + delta_t_s / 86400.0 / 36525.0  # Julian centuries of terrestrial time

    # Meeus ch. 25, low accuracy: geometric mean longitude L0, mean anomaly M, eccentricity.
    l0 = 280.46646 + t * (36000.76983 + t * 0.0003032)
    m = np.radians(357.52911 + t * (35999.05029 - t * 0.0001537))
    ecc = 0.016708634 - t * (0.000042037 + t * 0.0000001267)
    centre = ((1.914602 - t * (0.004817 + t * 0.000014)) * np.sin(m)
              + (0.019993 - t * 0.000101) * np.sin(2 * m) + 0.000289 * np.sin(3 * m))
    true_longitude = l0 + centre
    anomaly = m + np.radians(centre)
    radius_au = 1.000001018 * (1 - ecc**2) / (1 + ecc * np.cos(anomaly))

    # Meeus ch. 22, abridged nutation (arcsec -> deg), moon's mean longitude l_moon.
    omega = np.radians(125.04452 - 1934.136261 * t)
    l_sun = np.radians(280.4665 + 36000.7698 * t)
    l_moon = np.radians(218.3165 + 481267.8813 * t)
    dpsi = (-17.20 * np.sin(omega) - 1.32 * np.sin(2 * l_sun) - 0.23 * np.sin(2 * l_moon)
            + 0.21 * np.sin(2 * omega)) / 3600.0
    deps = (9.20 * np.cos(omega) + 0.57 * np.cos(2 * l_sun) + 0.10 * np.cos(2 * l_moon)
            - 0.09 * np.cos(2 * omega)) / 3600.0
    eps0 = 23.0 + 26.0 / 60 + (21.448 - t * (46.8150 + t * (0.00059 - t * 0.001813))) / 3600.0
    eps = np.radians(eps0 + deps)
    # Apparent longitude: nutation plus annual aberration (20.4898 arcsec at 1 au).
    lam = np.radians(true_longitude + dpsi - 20.4898 / 3600.0 / radius_au)

    alpha = np.arctan2(np.cos(eps) * np.sin(lam), np.cos(lam))
    delta = np.arcsin(np.sin(eps) * np.sin(lam))

    # Apparent sidereal time at Greenwich (Meeus 12.4 + equation of the equinoxes), from UT.
    gmst = (280.46061837 + 360.98564736629 * (jd - _J2000_JD)
            + t_ut**2 * (0.000387933 - t_ut / 38710000.0))
    gast = gmst + dpsi * np.cos(eps)
    hour_angle = np.radians(np.mod(gast + lon, 360.0)) - alpha

    # SPA 3.12-3.13: topocentric right ascension shift and declination (equatorial parallax).
    phi = np.radians(lat)
    xi = np.radians(8.794 / 3600.0 / radius_au)
    u = np.arctan(_EARTH_FLATTENING_RATIO * np.tan(phi))
    x = np.cos(u) + height_m / _EARTH_RADIUS_M * np.cos(phi)
    y = _EARTH_FLATTENING_RATIO * np.sin(u) + height_m / _EARTH_RADIUS_M * np.sin(phi)
    denom = np.cos(delta) - x * np.sin(xi) * np.cos(hour_angle)
    d_alpha = np.arctan2(-x * np.sin(xi) * np.sin(hour_angle), denom)
    delta_topo = np.arctan2((np.sin(delta) - y * np.sin(xi)) * np.cos(d_alpha), denom)
    h_topo = hour_angle - d_alpha

    e0 = np.degrees(np.arcsin(np.clip(np.sin(phi) * np.sin(delta_topo)
                                      + np.cos(phi) * np.cos(delta_topo) * np.cos(h_topo),
                                      -1.0, 1.0)))
    if refraction:
        # SPA eq. 42 (Bennett's formula scaled for pressure and temperature), not applied when
        # the sun is well below the horizon where the formula diverges.
        lit = e0 >= -(_SUN_RADIUS_DEG + _SPA_ATMOS_REFRACT_DEG)
        arg = np.radians(e0 + 10.3 / (e0 + 5.11))
        with np.errstate(divide="ignore", invalid="ignore"):
            d_e = ((pressure / 1010.0) * (283.0 / (273.0 + temperature))
                   * 1.02 / (60.0 * np.tan(arg)))
        elevation = e0 + np.where(lit, d_e, 0.0)
    else:
        elevation = e0

    # Astronomers' azimuth (from south, westward) turned into a compass azimuth.
    gamma = np.arctan2(np.sin(h_topo),
                       np.cos(h_topo) * np.sin(phi) - np.tan(delta_topo) * np.cos(phi))
    azimuth = np.mod(np.degrees(gamma) + 180.0, 360.0)
    azimuth = np.where(azimuth >= 360.0, 0.0, azimuth)
    if elevation.ndim == 0:
        return float(elevation), float(azimuth)
    return elevation, azimuth


class DaylightWindow(NamedTuple):
    """The part of a day during which the sun is above a minimum elevation (UTC, tz-aware).

    ``highest_sun_utc`` is the time of the highest elevation; it differs from the meridian
    transit by up to about half a minute at high latitudes, where the declination changes
    during the day.
    """

    start_utc: _dt.datetime | None
    end_utc: _dt.datetime | None
    highest_sun_utc: _dt.datetime
    max_elevation_deg: float


def _as_date(date, source) -> _dt.date:
    if isinstance(date, _dt.datetime):
        return date.date()
    if isinstance(date, _dt.date):
        return date
    if isinstance(date, np.datetime64):
        return date.astype("datetime64[D]").item()
    if isinstance(date, str):
        try:
            return _dt.date.fromisoformat(date.strip()[:10])
        except ValueError:
            raise InputError(source, f"date {date!r} is not an ISO date (YYYY-MM-DD)") from None
    raise InputError(source, f"date {date!r} is not a date")


def daylight_times(date, latitude_deg, longitude_deg, min_elevation_deg=0.0, *,
                   elevation_m=0.0, refraction=True, source=None) -> DaylightWindow:
    """When the sun is above ``min_elevation_deg`` on one day (for planning other flights).

    The day is the solar day around the local mean noon of ``date`` (12:00 UTC minus
    ``longitude / 15`` hours), searched 12 hours either side. Crossings are located on a
    one-minute grid and refined to one second with Brent's method.

    Parameters
    ----------
    date : datetime.date, datetime, str (YYYY-MM-DD) or numpy.datetime64
        The calendar day at the site.
    latitude_deg, longitude_deg : float
        The site (east-positive longitude).
    min_elevation_deg : float
        The lowest usable sun elevation (e.g. 30 for a BRDF flight).
    elevation_m, refraction : see :func:`solar_position`.
    source : optional, named in an :class:`InputError`.

    Returns
    -------
    DaylightWindow
        ``(start_utc, end_utc, highest_sun_utc, max_elevation_deg)``, datetimes in UTC.
        ``start_utc`` and ``end_utc`` are None when the sun never reaches
        ``min_elevation_deg``; when it never drops below it (polar day) they are the ends of
        the 24-hour search window.
    """
    from scipy.optimize import brentq, minimize_scalar

    day = _as_date(date, source)
    lat = float(latitude_deg)
    lon = float(longitude_deg)
    _check_site(lat, lon, 1013.25, 12.0, source)
    mean_noon = np.datetime64(_dt.datetime(day.year, day.month, day.day, 12), "ns")
    mean_noon = mean_noon - np.timedelta64(int(round(lon / 15.0 * 3600e9)), "ns")

    def at(seconds):
        times = mean_noon + (np.asarray(seconds, dtype=np.float64) * 1e9).astype("timedelta64[ns]")
        e, _ = solar_position(times, lat, lon, elevation_m, refraction=refraction, source=source)
        return e

    grid_s = np.arange(-12 * 3600.0, 12 * 3600.0 + 1.0, 60.0)
    elev = np.asarray(at(grid_s))
    k = int(np.argmax(elev))
    lo, hi = grid_s[max(k - 1, 0)], grid_s[min(k + 1, grid_s.size - 1)]
    best = minimize_scalar(lambda s: -float(at(np.array([s]))[0]), bounds=(lo, hi),
                           method="bounded", options={"xatol": 1.0})
    noon_s = float(best.x)
    max_elevation = float(-best.fun)

    def to_datetime(seconds):
        t = mean_noon + np.timedelta64(int(round(seconds)), "s")
        return t.astype("datetime64[s]").item().replace(tzinfo=_dt.timezone.utc)

    above = elev >= min_elevation_deg
    if max_elevation < min_elevation_deg or not above.any():
        return DaylightWindow(None, None, to_datetime(noon_s), max_elevation)
    if np.all(above):
        return DaylightWindow(to_datetime(grid_s[0]), to_datetime(grid_s[-1]),
                              to_datetime(noon_s), max_elevation)

    def excess(s):
        return float(at(np.array([s]))[0]) - min_elevation_deg

    rising = np.flatnonzero(~above[:-1] & above[1:])
    setting = np.flatnonzero(above[:-1] & ~above[1:])
    if rising.size:
        i = rising[0]
        start = brentq(excess, grid_s[i], grid_s[i + 1], xtol=0.5)
    else:
        start = grid_s[0]
    if setting.size:
        j = setting[-1]
        end = brentq(excess, grid_s[j], grid_s[j + 1], xtol=0.5)
    else:
        end = grid_s[-1]
    return DaylightWindow(to_datetime(start), to_datetime(end), to_datetime(noon_s), max_elevation)
