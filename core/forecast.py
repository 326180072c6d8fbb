# SPDX-License-Identifier: GPL-3.0-or-later
"""Table 4: how much of the BRDF grid more flights at other times of the day would fill.

Jurado et al. (2021), Table 4: "The estimation of the BRDF space occupation (%) by increasing
the number of flights [...] one, two and four flights", and Section 6.1: "consecutive flights
at different times of the day (sunrise, midday and sunset)". The paper does not say how it
estimated the numbers; this module simulates them from the real samples (docs/STATISTICS.md):

* the surveyed geometry is kept: each real sample's world-frame normal ``n`` and view vector
  ``w_o`` (the drone flies the same lines again);
* each planned flight only changes the sun: ``w_i`` is recomputed, samples the sun would not
  light (``w_i . n < cos 85 deg``) or that face away from the sensor (``w_o . n <= 0``) are
  dropped, the rest are binned with :func:`.frames.local_angles` and :meth:`.BinGrid.cell_index`;
* the n-flight occupation is that of the union of the occupied cells of the first n planned
  flights (the first is the real one, so the 1-flight value equals Table 2's overall value
  for the same samples and sun).

Cast shadows at the other times are ignored (the DSM is not re-traced), so the forecast is an
upper bound for sunlit samples; it also assumes the same samples are segmented again.

The flight plan (:func:`plan_flights`): with a time and site, the extra flights are spread
evenly over the part of the survey day when the sun is at least ``min_elevation_deg`` (20) high;
with only an elevation and azimuth, the fallback turns the sun's azimuth by fixed offsets at the
same elevation.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .binning import BinGrid
from .frames import local_angles, local_angles_columns, unit_columns
from .solar import daylight_times, solar_position, sun_vector
from .statistics import normal_angles, normal_coverage_table, occupation_table

__all__ = [
    "PlannedFlight",
    "plan_flights",
    "plan_flights_for_sun",
    "fallback_azimuth_offsets_deg",
    "forecast_occupation",
    "MAX_INCIDENCE_DEG",
    "MIN_FORECAST_ELEVATION_DEG",
]

MAX_INCIDENCE_DEG = 85.0  # a facet lit more obliquely than this counts as unlit
MIN_FORECAST_ELEVATION_DEG = 20.0  # planned flights only while the sun is at least this high
# ForecastReducer: estimated angles this close to a bin edge are binned exactly; the estimate
# is used once a flight's grid is this much occupied (before, most samples are new anyway)
_EDGE_MARGIN_DEG = 1e-4
_PREFILTER_OCCUPIED = 0.05


@dataclass(frozen=True)
class PlannedFlight:
    """One flight of the forecast plan.

    ``kind`` is ``"survey"`` (the real flight), ``"daylight"`` (a time on the survey day) or
    ``"azimuth-offset"`` (the elevation/azimuth fallback); ``time_utc`` is None for the
    fallback and for a real flight given by angles only.
    """

    elevation_deg: float
    azimuth_deg: float
    kind: str
    time_utc: _dt.datetime | None = None

    @property
    def sun_vector(self) -> np.ndarray:
        """``w_i`` toward the sun, east-north-up."""
        return np.asarray(sun_vector(self.elevation_deg, self.azimuth_deg), dtype=np.float64)

    def to_dict(self) -> dict:
        """JSON-ready description."""
        return {"kind": self.kind, "elevation_deg": float(self.elevation_deg),
                "azimuth_deg": float(self.azimuth_deg),
                "time_utc": None if self.time_utc is None else self.time_utc.isoformat(),
                "sun_vector": [float(v) for v in self.sun_vector]}


def fallback_azimuth_offsets_deg(n_extra: int) -> list[float]:
    """Azimuth offsets of the fallback plan: ``360 k / (n_extra + 1)``, k = 1..n_extra.

    Ordered by decreasing angular distance from the real sun (ties: smaller offset first), so
    that one extra flight is the sun from the opposite side (180) and three are 180, 90, 270.
    """
    offsets = [360.0 * k / (n_extra + 1) for k in range(1, n_extra + 1)]
    return sorted(offsets, key=lambda o: (-min(o, 360.0 - o), o))


def _order_by_distance(times: list[_dt.datetime], real: _dt.datetime) -> list[_dt.datetime]:
    return sorted(times, key=lambda t: (-abs((t - real).total_seconds()), t))


def plan_flights(elevation_deg: float | None, azimuth_deg: float | None, n_flights: int = 4, *,
                 time_utc=None, latitude_deg: float | None = None,
                 longitude_deg: float | None = None, elevation_m: float = 0.0,
                 min_elevation_deg: float = MIN_FORECAST_ELEVATION_DEG) -> list[PlannedFlight]:
    """The real flight followed by ``n_flights - 1`` planned ones, in forecast order.

    Parameters
    ----------
    elevation_deg, azimuth_deg : float or None
        The real flight's sun (compass azimuth). When None, computed from the time and site.
    n_flights : int
        Total number of flights in the plan (the largest forecast count, 4 for Table 4).
    time_utc, latitude_deg, longitude_deg, elevation_m
        The real flight's time and site, when known (see :func:`.solar.solar_position`).
    min_elevation_deg : float
        Lowest sun elevation of a planned flight.

    Returns
    -------
    list of PlannedFlight
        ``plan[0]`` is the real flight; the n-flight forecast uses ``plan[:n]``.

    Notes
    -----
    With a time and site: ``m = n_flights - 1`` times are spread evenly over the window of the
    survey day (the local mean solar day of the real flight) when the sun is at least
    ``min_elevation_deg`` high, both ends included (``m = 1``: the end of the window farther
    in time from the real flight, so a morning survey gets an afternoon flight). They are
    ordered by decreasing time distance from the real flight, so with the default plan the
    2-flight forecast adds the far end of the window and the 4-flight one adds both ends and
    the middle: the paper's "sunrise, midday and sunset" idea, but with the sun high enough to
    light most facets.

    Fallback (angles only, or a day when the sun never reaches ``min_elevation_deg``): the same
    elevation with the azimuth turned by :func:`fallback_azimuth_offsets_deg`, i.e. the sun
    from other compass directions. This is a geometric what-if, not a physical day.
    """
    n_flights = int(n_flights)
    if n_flights < 1:
        raise ValueError(f"n_flights must be at least 1, got {n_flights}")
    has_site = time_utc is not None and latitude_deg is not None and longitude_deg is not None
    real_time = None
    if has_site:
        real_time = _as_utc_datetime(time_utc)
        if elevation_deg is None or azimuth_deg is None:
            elevation_deg, azimuth_deg = solar_position(real_time, latitude_deg, longitude_deg,
                                                        elevation_m)
    if elevation_deg is None or azimuth_deg is None:
        raise ValueError("plan_flights needs the sun's elevation and azimuth or a time and site")
    plan = [PlannedFlight(float(elevation_deg), float(azimuth_deg) % 360.0, "survey", real_time)]
    m = n_flights - 1
    if m == 0:
        return plan
    window = None
    if has_site:
        local_day = (real_time + _dt.timedelta(hours=float(longitude_deg) / 15.0)).date()
        window = daylight_times(local_day, latitude_deg, longitude_deg, min_elevation_deg,
                                elevation_m=elevation_m)
    if window is not None and window.start_utc is not None:
        start, end = window.start_utc, window.end_utc
        if m == 1:
            times = _order_by_distance([start, end], real_time)[:1]
        else:
            step = (end - start) / (m - 1)
            times = [start + k * step for k in range(m)]
        times = _order_by_distance(times, real_time)
        elev, azim = solar_position(np.array([np.datetime64(t.replace(tzinfo=None), "ns")
                                              for t in times]),
                                    latitude_deg, longitude_deg, elevation_m)
        for t, e, a in zip(times, np.atleast_1d(elev), np.atleast_1d(azim)):
            plan.append(PlannedFlight(float(e), float(a), "daylight", t))
        return plan
    for offset in fallback_azimuth_offsets_deg(m):
        plan.append(PlannedFlight(float(elevation_deg), (float(azimuth_deg) + offset) % 360.0,
                                  "azimuth-offset", None))
    return plan


def plan_flights_for_sun(sun, n_flights: int = 4, **kwargs) -> list[PlannedFlight]:
    """:func:`plan_flights` for a survey flight's sun (``core.io.survey.Sun`` or alike).

    Uses the given angles for the real flight and, when present, ``time_utc``,
    ``latitude_deg``, ``longitude_deg`` and ``site_elevation_m`` for the day plan.
    """
    return plan_flights(getattr(sun, "elevation_deg", None), getattr(sun, "azimuth_deg", None),
                        n_flights, time_utc=getattr(sun, "time_utc", None),
                        latitude_deg=getattr(sun, "latitude_deg", None),
                        longitude_deg=getattr(sun, "longitude_deg", None),
                        elevation_m=float(getattr(sun, "site_elevation_m", 0.0) or 0.0), **kwargs)


def _as_utc_datetime(t) -> _dt.datetime:
    if isinstance(t, np.datetime64):
        t = t.astype("datetime64[us]").item()
    if isinstance(t, str):
        t = _dt.datetime.fromisoformat(t.strip().replace("Z", "+00:00"))
    if not isinstance(t, _dt.datetime):
        raise ValueError(f"time_utc must be a datetime, ISO string or datetime64, got {t!r}")
    if t.tzinfo is None:
        return t.replace(tzinfo=_dt.timezone.utc)
    return t.astimezone(_dt.timezone.utc)


def _unit(v: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)


def forecast_occupation(normals, w_o, sun_vectors: Sequence, grid: BinGrid,
                        flight_counts: Sequence[int] = (1, 2, 4), *,
                        max_incidence_deg: float = MAX_INCIDENCE_DEG,
                        rows_per_chunk: int = 262144) -> dict:
    """Table 4: BRDF occupation of the union of 1, 2, 4, ... flights over the real samples.

    Parameters
    ----------
    normals, w_o : (N, 3) array_like
        World-frame normals and view vectors (toward the sensor) of the material's real samples.
    sun_vectors : sequence of (3,) array_like or PlannedFlight
        The flights in forecast order, the real one first (:func:`plan_flights`). The n-flight
        value uses the first n; at least ``max(flight_counts)`` are needed.
    grid : BinGrid
    flight_counts : sequence of int
        The forecast columns.
    max_incidence_deg : float
        Samples lit more obliquely (``w_i . n < cos``) are dropped for that flight.
    rows_per_chunk : int
        Samples processed at a time (bounded memory).

    Returns
    -------
    dict
        ``table4_occupation_pct``: ``{"1": %, "2": %, "4": %}`` (overall occupation of the
        union, occupied / (I T P)); ``occupation``: per count the full
        :func:`.statistics.occupation_table` dict; ``normal_coverage``: per count the
        :func:`.statistics.normal_coverage_table` dict of the union (normals binned by each
        flight's theta_i range); ``flights``: per flight the sun vector, the samples it lights
        and binned, and its own overall occupation; ``samples``, ``max_incidence_deg``.
    """
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    wo = np.asarray(w_o, dtype=np.float64).reshape(-1, 3)
    if n.shape != wo.shape:
        raise ValueError(f"normals {n.shape} and w_o {wo.shape} must have the same shape")
    suns = [np.asarray(s.sun_vector if isinstance(s, PlannedFlight) else s, dtype=np.float64)
            .reshape(3) for s in sun_vectors]
    counts = sorted({int(c) for c in flight_counts})
    if not counts or counts[0] < 1:
        raise ValueError(f"flight counts must be positive, got {list(flight_counts)}")
    if len(suns) < counts[-1]:
        raise ValueError(f"{counts[-1]} flights forecast but only {len(suns)} sun vectors given")
    suns = [_unit(s) for s in suns[:counts[-1]]]
    min_cos_i = np.cos(np.radians(max_incidence_deg))
    n_cells = grid.n_cells
    occupied = np.zeros((len(suns), n_cells), dtype=bool)
    normal_occupied = np.zeros((len(suns), n_cells), dtype=bool)
    binned = np.zeros(len(suns), dtype=np.int64)
    lit_total = np.zeros(len(suns), dtype=np.int64)
    for r0 in range(0, n.shape[0], rows_per_chunk):
        nc = _unit(n[r0:r0 + rows_per_chunk])
        wc = wo[r0:r0 + rows_per_chunk]
        facing = (np.einsum("ij,ij->i", nc, wc) > 0) & np.isfinite(nc).all(axis=1)
        theta_n, phi_n = normal_angles(nc)
        for f, s in enumerate(suns):
            use = facing & (nc @ s >= min_cos_i)
            lit_total[f] += int(use.sum())
            if not use.any():
                continue
            theta_i, theta_o, phi_o = local_angles(s, wc[use], nc[use])
            cells = grid.cell_index(theta_i, theta_o, phi_o)
            inside = cells >= 0
            binned[f] += int(inside.sum())
            occupied[f, cells[inside]] = True
            ncells = grid.cell_index(theta_i, theta_n[use], phi_n[use])
            normal_occupied[f, ncells[ncells >= 0]] = True

    occupation, coverage, table4 = {}, {}, {}
    for c in counts:
        union = occupied[:c].any(axis=0).reshape(grid.shape).astype(np.int64)
        occupation[str(c)] = occupation_table(union, grid)
        table4[str(c)] = occupation[str(c)]["overall_occupation_pct"]
        nunion = normal_occupied[:c].any(axis=0).reshape(grid.shape).astype(np.int64)
        coverage[str(c)] = normal_coverage_table(nunion, grid)
    flights = []
    for f, s in enumerate(suns):
        flights.append({
            "sun_vector": [float(v) for v in s],
            "samples_lit": int(lit_total[f]),
            "samples_binned": int(binned[f]),
            "overall_occupation_pct": 100.0 * int(occupied[f].sum()) / n_cells,
        })
        if isinstance(sun_vectors[f], PlannedFlight):
            flights[-1].update(sun_vectors[f].to_dict())
    return {
        "table4_occupation_pct": table4,
        "occupation": occupation,
        "normal_coverage": coverage,
        "flights": flights,
        "samples": int(n.shape[0]),
        "max_incidence_deg": float(max_incidence_deg),
        "shadows": "ignored at the planned times",
    }


def estimated_angles(sun, w_o, z):
    """Cheap estimates of :func:`.frames.local_angles` for one sun, without the local frame.

    Parameters
    ----------
    sun : (3,) unit vector toward the sun
    w_o, z : 3-tuples of (N,) columns: views (any length) and unit normals

    Returns
    -------
    theta_i_deg, theta_o_deg, phi_o_deg : (N,) float64
        From the cosines ``s . z`` and ``w_o . z / |w_o|``, and ``phi_o`` as
        ``atan2(w_o . (z x s), w_o . s - (s . z)(w_o . z))`` (the local frame's y and x
        components of ``w_o``, both times ``|s_t|``).
    reliable : (N,) bool
        Where the tangential parts of the sun and the view (as a product of unit lengths) are
        above 1e-4: there the estimates agree with the exact angles to ~1e-10 deg
        (rounding errors of ~1e-15 divided by at most 1e-4 in arccos and atan2), far below
        the forecast's edge margin; elsewhere ``phi_o`` (or the frame) is ill-conditioned.
    """
    s0, s1, s2 = (float(v) for v in sun)
    o0, o1, o2 = w_o
    z0, z1, z2 = z
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_i = z0 * s0 + z1 * s1 + z2 * s2
        wz = o0 * z0 + o1 * z1 + o2 * z2
        w_len = np.sqrt(o0 * o0 + o1 * o1 + o2 * o2)
        py = o0 * (z1 * s2 - z2 * s1) + o1 * (z2 * s0 - z0 * s2) + o2 * (z0 * s1 - z1 * s0)
        px = (o0 * s0 + o1 * s1 + o2 * s2) - cos_i * wz
        theta_i = np.degrees(np.arccos(np.clip(cos_i, -1.0, 1.0)))
        theta_o = np.degrees(np.arccos(np.clip(wz / w_len, -1.0, 1.0)))
        phi_o = np.degrees(np.arctan2(py, px))
        reliable = (px * px + py * py) > (1e-4 * w_len) ** 2
    phi_o[phi_o < 0.0] += 360.0
    return theta_i, theta_o, phi_o, reliable


class ForecastReducer:
    """Keeps the few samples that decide Table 4, so the forecast needs no per-sample lists.

    :func:`forecast_occupation` reports which cells (BRDF cells and normal cells)
    the samples occupy under each planned sun. A sample matters only if it is the first to
    occupy some (flight, cell): this reducer bins every chunk exactly as the forecast does and
    keeps those samples, at most ``2 x flights x cells`` per material (8,192 for the default
    grid), so running the forecast on the kept samples gives the same occupation tables as on
    all of them. The float32 normals and views are what the forecast receives in either case.
    """

    def __init__(self, grid: BinGrid, plan, max_incidence_deg=MAX_INCIDENCE_DEG):
        self.grid = grid
        suns = [np.asarray(p.sun_vector if hasattr(p, "sun_vector") else p, dtype=np.float64)
                .reshape(3) for p in plan]
        self.suns = [s / np.linalg.norm(s) for s in suns]
        self.min_cos_i = np.cos(np.radians(max_incidence_deg))
        self.occupied = np.zeros((len(self.suns), grid.n_cells), dtype=bool)
        self.normal_occupied = np.zeros_like(self.occupied)
        self.kept_normals: list = []
        self.kept_views: list = []

    def add(self, normals32: np.ndarray, views32: np.ndarray) -> None:
        """Bin one batch of samples under every planned sun and keep the first occupants.

        The angles are :func:`.frames.local_angles` computed on columns
        (:func:`.frames.local_angles_columns`, bit-identical) and the normal cell's
        direction part is computed once for all suns, so the kept samples are exactly those
        of binning every sample with :func:`forecast_occupation`'s code. A sun whose BRDF and
        normal cells are all occupied already is skipped, and samples whose cells are
        certainly occupied already (:meth:`_settled`) are not binned.
        """
        n = np.asarray(normals32, dtype=np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            nc = n / np.linalg.norm(n, axis=1, keepdims=True)
        wc = np.asarray(views32, dtype=np.float64)
        facing = (np.einsum("ij,ij->i", nc, wc) > 0) & np.isfinite(nc).all(axis=1)
        keep = np.zeros(n.shape[0], dtype=bool)
        normal_dir = None
        for f, s in enumerate(self.suns):
            if self.occupied[f].all() and self.normal_occupied[f].all():
                continue
            idx = np.nonzero(facing & (nc @ s >= self.min_cos_i))[0]
            if idx.size == 0:
                continue
            if normal_dir is None:  # sun-independent: the normal's (theta_n, phi_n) bin
                normal_dir = self.grid.direction_index(*normal_angles(nc))
                # local_angles normalises the normals again (the last bits may change)
                z_cols = unit_columns(*np.ascontiguousarray(nc.T))
                w_cols = wc.T
            if self.occupied[f].mean() >= _PREFILTER_OCCUPIED:
                idx = idx[~self._settled(f, s, idx, z_cols, w_cols, normal_dir)]
                if idx.size == 0:
                    continue
            theta_i, theta_o, phi_o = local_angles_columns(
                (s[0], s[1], s[2]), tuple(c[idx] for c in w_cols), None,
                unit_n=tuple(c[idx] for c in z_cols))
            ranges = self.grid.range_index(theta_i)
            for occ, cells in ((self.occupied[f],
                                self.grid.combine_index(ranges,
                                                        self.grid.direction_index(theta_o, phi_o))),
                               (self.normal_occupied[f],
                                self.grid.combine_index(ranges, normal_dir[idx]))):
                inside = np.flatnonzero(cells >= 0)
                c = cells[inside]
                new = ~occ[c]
                if new.any():  # the first sample of each newly occupied cell is kept
                    first_cells, first = np.unique(c[new], return_index=True)
                    keep[idx[inside[new][first]]] = True
                    occ[first_cells] = True
        if keep.any():
            self.kept_normals.append(np.asarray(normals32)[keep])
            self.kept_views.append(np.asarray(views32)[keep])

    def _settled(self, f, s, idx, z_cols, w_cols, normal_dir) -> np.ndarray:
        """Which of the samples ``idx`` certainly occupy no new cell under sun ``f``.

        A sample is settled if its estimated angles (:func:`estimated_angles`) are reliable,
        each more than ``_EDGE_MARGIN_DEG`` from every bin edge (so its cells are the ones
        the exact angles give), and both its BRDF cell and its normal cell are occupied or
        outside the grid. Settled samples cannot change the occupation or the kept samples;
        the others are binned exactly.
        """
        grid = self.grid
        n_i, n_t, n_p = grid.shape
        theta_i, theta_o, phi_o, certain = estimated_angles(
            s, tuple(c[idx] for c in w_cols), tuple(c[idx] for c in z_cols))
        margin = _EDGE_MARGIN_DEG
        i = np.full(idx.size, -1, dtype=np.int64)
        for e in grid.theta_i_edges_deg:
            certain &= np.abs(theta_i - e) > margin
            i += theta_i >= e
        i[theta_i >= grid.theta_i_edges_deg[-1]] = -1
        bins = []
        for angle, n_bins, span in ((theta_o, n_t, 90.0), (phi_o, n_p, 360.0)):
            q = angle * (n_bins / span)
            b = np.floor(q)
            certain &= np.minimum(q - b, b + 1.0 - q) * (span / n_bins) > margin
            certain &= (angle > margin) & (angle < span - margin)
            with np.errstate(invalid="ignore"):
                bins.append(np.clip(b, 0, n_bins - 1).astype(np.int64))
        t, p = bins
        inside = i >= 0
        brdf_done = ~inside
        brdf_done[inside] = self.occupied[f][((i * n_t + t) * n_p + p)[inside]]
        nd = normal_dir[idx]
        normal_in = inside & (nd >= 0)
        normal_done = ~normal_in
        normal_done[normal_in] = self.normal_occupied[f][(i * (n_t * n_p) + nd)[normal_in]]
        return certain & brdf_done & normal_done

    def samples(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.kept_normals:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
        return np.concatenate(self.kept_normals), np.concatenate(self.kept_views)
