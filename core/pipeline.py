# SPDX-License-Identifier: GPL-3.0-or-later
"""The acquisition pipeline: from a survey to a spectral BRDF per material.

Stages (docs/PIPELINE.md), each in its own module:

1. band subset (:mod:`.bands`);
2. Spectral Angle Mapper segmentation (:mod:`.sam`), label rasters into ``labels/``;
3. a 3-D position (map x, y + the surface height, :mod:`.dsm`) and a kNN-PCA normal
   (:mod:`.normals`) for every labelled pixel, refined next to edges and steps
   (:mod:`.geometry`);
4. the sun vector (:mod:`.solar`); 5. the view vector (:mod:`.sensor`);
6. validity: cast shadow (:mod:`.shadows`, on the DSM grid with a safety margin), height
   step (:mod:`.dsm`), rough geometry, grazing sun, facing away from the sensor;
7. the local BRDF frame (:mod:`.frames`); 8. BRDF values (:mod:`.radiometry`);
9. binning with mergeable accumulators (:mod:`.binning`);
10. the paper's statistics (:mod:`.statistics`, :mod:`.forecast`) and, for a synthetic
    survey, validation against its ground truth (:mod:`.truth`, :mod:`.validation`).

The materials' reference spectra come from :mod:`.references`. This module only orchestrates:
it opens the inputs, runs the stages in order over row chunks, and keeps the per-material
reductions; each stage's code lives in the module named above.

Swaths are streamed by row chunks. Peak memory is bounded by the chunk size, the point cloud
and its DSM, the label raster of one swath (one byte a pixel, plus SAM's float32 angle raster)
and the trimming of the largest material (a few scalars per sample, docs/PIPELINE.md); every
other per-sample quantity is reduced on the fly (BRDF accumulators, the forecast's occupied
cells, confusion matrices, normal-error histograms). Per-sample BRDF spectra go to a
disk-backed :class:`.binning.SampleStore` for the trimmed statistics.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from . import bands as bands_mod
from . import binning, dsm, forecast, frames, gaps, geometry, normals, radiance, references, sam
from . import sensor, shadows, skyview, solar
from . import sky as sky_mod
from . import folders, limits, statistics, validation
from . import truth as truth_mod
from .errors import InputError
from .io.cube import open_cube
from .io.pointcloud import read_point_cloud
from .io.survey import SensorTrajectory, Survey, load_survey
from .results import ResultsWriter, report_markdown
from .scene import SceneContext

# Reasons a segmented sample does not reach the BRDF grid (summary.json `discarded`), in the
# order they are tested: each sample is counted under the first one it fails.
DISCARD_REASONS = ("no_point_cloud", "shadow", "height_step", "rough_geometry", "grazing_sun",
                   "facing_away", "outside_grid", "nan")


class Cancelled(Exception):
    """Raised inside :func:`run_survey` when ``cancel()`` returns True; nothing is written."""


@dataclass(frozen=True)
class PipelineOptions:
    """Settings that are not part of the survey (defaults suit real swaths; docs/PIPELINE.md).

    Attributes
    ----------
    rows_per_chunk : int
        Swath rows processed at once (memory ~ rows x samples x bands x 4 bytes). The results
        do not depend on it.
    grazing_limit_deg : float
        Samples lit more obliquely than this incidence angle are discarded (paper: 85 deg).
    trim_fraction : float
        Fraction of outliers dropped per cell for the trimmed statistics (paper: 10 %).
    dsm_cell_m : float or None
        DSM cell for heights and shadows; None: twice the cloud's mean point spacing, at most
        the swath GSD.
    forecast_flights : tuple of int
        Table 4 columns.
    planar_window_px : int
        Half-width of the window over which the *true* normal must be constant for a pixel to
        count as a planar facet in the normal validation.
    shadow_margin_m : float
        Safety margin of the cast shadows: DSM cells within this distance of a cell the sun
        ray test finds shadowed count as shadowed too. The ray test on a DSM finds shadows
        short by about half a cell plus ``tolerance / tan(elevation)`` (docs/GEOMETRY.md), and
        a sky-lit pixel taken as sunlit biases its cell's mean low by ~90 %. 0 disables it.
    refine_normals : bool
        Re-estimate normals next to edges and steps from shifted neighbourhoods
        (:func:`refine_normals`).
    refine_shift_m : float or None
        How far the shifted neighbourhoods are moved; None: the kNN radius of the cloud,
        ``sqrt(knn / (pi density))``.
    rough_variation : float
        A sample whose (refined) neighbourhood has a surface variation above ``rough_variation
        + 2 x`` the cloud's planar noise floor is discarded as ``rough_geometry``.
    refine_ratio : float
        A shifted neighbourhood replaces the centred one only if its variation in excess of
        the noise floor is at most this fraction of the centred one's.
    refine_accept_variation : float
        ... and its variation at most this plus twice the noise floor (nearly planar: 1e-3 is
        ~7 mm rms off the plane over a 0.3 m neighbourhood).
    height_step_m : float or None
        A sample whose DSM cell and its 8 neighbours differ by more than this stands at a
        wall: its height (and so its neighbourhood) may be the other surface's; discarded as
        ``height_step`` (:func:`height_step_raster`). None disables the test.
    support_checks : bool
        Gaps in the point cloud (:mod:`.gaps`, docs/GEOMETRY.md): samples farther than the gap
        distance from every point and samples with a one-sided kNN neighbourhood are
        ``no_point_cloud``, the DSM does not bridge holes, holes occlude at their rim's
        height. False restores the old behaviour (geometry invented across holes), for
        comparisons only.
    """

    rows_per_chunk: int = 64
    grazing_limit_deg: float = 85.0
    trim_fraction: float = 0.1
    dsm_cell_m: float | None = None
    forecast_flights: tuple[int, ...] = (1, 2, 4)
    planar_window_px: int = 3
    shadow_margin_m: float = 0.2
    refine_normals: bool = True
    refine_shift_m: float | None = None
    rough_variation: float = 0.02
    refine_ratio: float = 0.1
    refine_accept_variation: float = 1e-3
    height_step_m: float | None = 0.5
    support_checks: bool = True


ProgressFn = Callable[[float, str], None]


# --------------------------------------------------------------------------------------------
# Geometry of the samples: normal refinement, noise floor, shadows on the DSM grid


# --------------------------------------------------------------------------------------------
# On-the-fly reductions (memory does not grow with the swath length)


# --------------------------------------------------------------------------------------------
# Per-material state


@dataclass
class _MaterialState:
    name: str
    label: int
    slug: str
    acc: binning.BrdfAccumulator
    store: binning.SampleStore
    normal_counts: np.ndarray
    forecast: forecast.ForecastReducer | None = None
    segmented: int = 0
    refined: int = 0
    discarded: dict = field(default_factory=lambda: {r: 0 for r in DISCARD_REASONS})
    truth_acc: binning.BrdfAccumulator | None = None  # true BRDF of the validated samples
    untrue_acc: binning.BrdfAccumulator | None = None  # measured BRDF of samples with no truth
    # With a truth and a sky correction: the BRDF without it (the naive cosine correction), and
    # the untrue samples' share of it, for the with/without comparison of the validation.
    naive_acc: binning.BrdfAccumulator | None = None
    naive_untrue_acc: binning.BrdfAccumulator | None = None
    normal_err_planar: validation.AngleHistogram | None = None
    normal_err_all: validation.AngleHistogram | None = None
    # Per cell: mean theta_i, theta_o, cos phi_o, sin phi_o of the used samples (brdf.npz's
    # mean-angle keys: fitting evaluates models there, not at the cell centre).
    angle_acc: binning.BrdfAccumulator | None = None

    @property
    def used(self) -> int:
        return int(self.acc.count.sum())


# --------------------------------------------------------------------------------------------
# References


# --------------------------------------------------------------------------------------------
# Ground truth of a synthetic survey


# --------------------------------------------------------------------------------------------
# Checks and the segmentation stage (also used by the Blender operators)


def _sun_angles(flight, survey_path) -> tuple[float, float]:
    """The flight's sun (:meth:`.io.survey.Sun.angles_deg`), refused below the horizon."""
    el, az = flight.sun.angles_deg()
    solar.check_sun_above_horizon(el, source=f"{survey_path}: flight '{flight.name}': sun")
    return el, az


def _check_cube(swath, cube) -> None:
    if cube.transform is None:
        raise InputError(cube.path, "has no 'map info': the swath must be orthorectified and "
                         "georeferenced (north-up)")
    if not cube.transform.is_north_up:
        raise InputError(cube.path, "map info is rotated; only north-up swaths are supported")
    if cube.wavelengths_nm is None:
        raise InputError(cube.path, "has no 'wavelength' list; the pipeline needs band wavelengths")


def swath_radiometries(survey: Survey, cubes: dict, bands, suns=None) -> dict:
    """Swath name -> :class:`.radiance.SwathRadiometry` on its bands, for the swaths in
    ``cubes``. ``bands``: a :class:`bands_mod.SurveyBands` or one index array for every swath;
    ``suns``: (elevation, azimuth) per flight, computed when None."""
    out, cache = {}, {}
    for k, flight in enumerate(survey.flights):
        todo = [s for s in flight.swaths if s.name in cubes]
        if not todo:
            continue
        el, az = suns[k] if suns is not None else _sun_angles(flight, survey.path)
        cos_sun = float(solar.sun_vector(el, az)[2])
        for s in todo:
            idx = bands.for_swath(s.name) if isinstance(bands, bands_mod.SurveyBands) else bands
            out[s.name] = radiance.swath_radiometry(s, cubes[s.name], idx, cos_sun,
                                                    cache=cache)
    return out


def segment_swath(survey: Survey, swath, cube, sources=None, *, rows_per_chunk: int = 64,
                  progress=None, bands: bands_mod.SurveyBands | None = None,
                  radiometry: radiance.SwathRadiometry | None = None):
    """Stage 2 for one swath: SAM labels against the survey's materials.

    Returns ``(SamResult, band_idx, wavelengths_nm)``; ``sources`` are the reference spectra,
    ``bands`` the survey's bands (:func:`survey_bands`) and ``radiometry`` the swath's
    (:func:`swath_radiometries`; SAM runs on apparent reflectance for a radiance swath), each
    computed from the survey when None.
    """
    if bands is None:
        bands = bands_mod.survey_bands(survey, {swath.name: cube})
    band_idx, wl, fwhm = bands.for_swath(swath.name), bands.wavelengths_nm, bands.fwhm_nm
    if radiometry is None:
        radiometry = swath_radiometries(survey, {swath.name: cube}, band_idx)[swath.name]
    if sources is None:
        all_cubes = {s.name: open_cube(s.path) for s in survey.swaths}
        all_bands = bands_mod.survey_bands(survey, all_cubes)
        sources = references.reference_sources(survey, all_cubes, all_bands,
                                               swath_radiometries(survey, all_cubes, all_bands))
    refs = references.references_on_bands(survey, sources, wl, fwhm)
    seg = sam.classify(cube, refs, [m.threshold_rad for m in survey.materials], bands=band_idx,
                       rows_per_chunk=rows_per_chunk, source=f"{survey.path}: swath '{swath.name}'",
                       material_names=[m.name for m in survey.materials], progress=progress,
                       transform=radiometry.reflectance if radiometry.is_radiance else None)
    return seg, band_idx, wl


def segment_survey(survey: Survey | str | Path, *, progress: ProgressFn | None = None,
                   cancel: Callable[[], bool] | None = None, rows_per_chunk: int = 64) -> dict:
    """Stage 2 for every swath (what the Blender *segment* operator shows): writes nothing.

    Returns
    -------
    dict
        swath name -> :class:`.sam.SamResult`.
    """
    if not isinstance(survey, Survey):
        survey = load_survey(survey)
    cubes = {s.name: open_cube(s.path) for s in survey.swaths}
    for s in survey.swaths:
        _check_cube(s, cubes[s.name])
    bands = bands_mod.survey_bands(survey, cubes)
    rads = swath_radiometries(survey, cubes, bands)
    sources = references.reference_sources(survey, cubes, bands, rads)
    total = sum(c.lines for c in cubes.values())
    done = 0
    out = {}
    for swath in survey.swaths:
        cube = cubes[swath.name]

        def step(rows, lines, _done=done, _name=swath.name):
            if cancel is not None and cancel():
                raise Cancelled("cancelled")
            if progress is not None:
                progress((_done + rows) / total, f"{_name}: segmenting")

        out[swath.name] = segment_swath(survey, swath, cube, sources,
                                        rows_per_chunk=rows_per_chunk, progress=step,
                                        bands=bands, radiometry=rads[swath.name])[0]
        done += cube.lines
    return out


# --------------------------------------------------------------------------------------------
# The run


def run_survey(survey: Survey | str | Path, out_dir, *, overwrite: bool = False,
               progress: ProgressFn | None = None, cancel: Callable[[], bool] | None = None,
               options: PipelineOptions = PipelineOptions(), log=None,
               accumulators_out=None, sample_hook=None) -> dict:
    """Run the whole pipeline on a survey and write its results folder atomically.

    Parameters
    ----------
    survey : Survey or path to survey.toml
    out_dir : path
        Results folder (docs/RESULTS.md); it appears only when the run succeeds.
    overwrite : bool
        Replace an existing results folder.
    progress : callable(fraction, message), optional
    cancel : callable() -> bool, optional
        Polled between chunks; True aborts with :class:`Cancelled` and writes nothing.
    options : PipelineOptions
    log : callable(str), optional
        Receives a line per stage.
    accumulators_out : path, optional
        Also save each material's :class:`.binning.BrdfAccumulator` (float64 sums) as
        ``<slug>.npz`` in this folder (created), for merging runs of single swaths
        (:meth:`.binning.BrdfAccumulator.combine_files`). Not part of the results layout.
    sample_hook : callable(swath_name, samples), optional
        Called for every chunk with the samples that reached the grid: a dict of arrays
        ``row``, ``col`` (swath pixel), ``label``, ``theta_i_deg``, ``theta_o_deg``,
        ``phi_o_deg``, ``cell`` (flat grid index), ``normal``, ``w_o`` (world, ENU) and
        ``brdf`` (N, B) 1/sr. For inspection and tests; the arrays are the caller's to keep.

    Returns
    -------
    dict
        The summary written to ``summary.json``.
    """
    if not isinstance(survey, Survey):
        survey = load_survey(survey)
    say = log or (lambda msg: None)
    t_start = time.perf_counter()

    def report(fraction: float, message: str) -> None:
        if cancel is not None and cancel():
            raise Cancelled("cancelled")
        if progress is not None:
            progress(float(min(max(fraction, 0.0), 1.0)), message)

    writer = ResultsWriter(out_dir, overwrite=overwrite)
    writer.open()
    scratch = folders.make_scratch(writer.path.parent, folders.SAMPLES_PREFIX)  # with a lock
    try:
        summary, states = _run(survey, writer, scratch, options, report, say, sample_hook)
        summary["timing_s"] = round(time.perf_counter() - t_start, 3)
        writer.write_summary(summary)
        writer.write_report(report_markdown(summary))
        if accumulators_out is not None:
            folder = Path(accumulators_out)
            folder.mkdir(parents=True, exist_ok=True)
            for st in states:
                st.acc.save_npz(folder / f"{st.slug}.npz")
        writer.commit()
    except BaseException:
        writer.abort()
        raise
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return summary


@dataclass
class _SwathJob:
    swath: object
    flight: object
    cube: object
    band_idx: np.ndarray
    wavelengths_nm: np.ndarray
    fwhm_nm: np.ndarray | None
    trajectory: np.ndarray | None = None
    radiometry: radiance.SwathRadiometry | None = None


def _preflight(survey: Survey, cubes: dict,
               cloud_bounds_world) -> tuple[list, list, bands_mod.SurveyBands]:
    """Every check that needs the data opened, before any heavy work (docs/PIPELINE.md)."""
    suns = [_sun_angles(f, survey.path) for f in survey.flights]
    jobs = []
    for swath in survey.swaths:
        _check_cube(swath, cubes[swath.name])
    bands = bands_mod.survey_bands(survey, cubes)
    wl, fwhm = bands.wavelengths_nm, bands.fwhm_nm
    rads = swath_radiometries(survey, cubes, bands, suns)
    for flight in survey.flights:
        for swath in flight.swaths:
            cube = cubes[swath.name]
            # A swath that misses the cloud is a user error; a partial overlap is normal (the
            # samples outside are discarded as "no_point_cloud").
            dsm.check_footprint_overlap(cube.path, cube.transform, (cube.lines, cube.samples),
                                        cloud_bounds_world, min_fraction=0.05)
            job = _SwathJob(swath, flight, cube, bands.for_swath(swath.name), wl, fwhm,
                            radiometry=rads[swath.name])
            if isinstance(swath.sensor, SensorTrajectory):
                job.trajectory = sensor.read_trajectory_csv(swath.sensor.path, n_rows=cube.lines)
            jobs.append(job)
    return suns, jobs, bands


def prepare_scene(survey: Survey, options: PipelineOptions, report, say, *,
                  preflight=None) -> SceneContext:
    """The cloud baseline of a run: everything the pipeline derives from the point cloud once.

    Reads the cloud, builds its neighbour index, the DSM over the swaths' footprint, the gap
    rules, the normal-quality rules, the height-step raster and (``[radiometry] sky`` not
    "none") the sky-view rasters. The cast shadows, one per sun, are :func:`flight_shadows`.
    The two k-d trees (and the rules after the index) are built on two worker threads while
    this one grids the DSM; nothing depends on the threads (docs/PIPELINE.md, "The cloud
    baseline"). ``report`` and ``say`` are called from the calling thread only.

    Parameters
    ----------
    survey : Survey
    options : PipelineOptions
    report : callable(fraction, message), progress (and cancellation) of the run
    say : callable(str), the log
    preflight : callable(cubes, cloud_bounds_world), optional
        Called once the cloud is read and the swaths opened, before the heavy work: the run's
        checks that need the data opened (:func:`_preflight`).

    Returns
    -------
    SceneContext
    """
    opt = options
    brdf = survey.brdf
    timings: dict = {}
    clock = [time.perf_counter()]

    def lap(name):
        now = time.perf_counter()
        timings[name] = round(now - clock[0], 4)
        clock[0] = now

    report(0.0, "reading the point cloud")
    cloud = read_point_cloud(survey.point_cloud.path, origin="auto", attributes=False)
    origin = np.asarray(cloud.origin, dtype=np.float64)
    if cloud.count < brdf.knn:
        raise InputError(cloud.path, f"has {cloud.count} points, fewer than knn = {brdf.knn}")
    cloud_lo, cloud_hi = normals.column_bounds(cloud.xyz)
    lap("read_cloud")
    cubes = {s.name: open_cube(s.path) for s in survey.swaths}
    if preflight is not None:
        preflight(cubes, (cloud_lo[0] + origin[0], cloud_lo[1] + origin[1],
                          cloud_hi[0] + origin[0], cloud_hi[1] + origin[1]))
    swath_cubes = [cubes[s.name] for s in survey.swaths]
    lap("preflight")

    report(0.01, "indexing the point cloud")
    # The k-d tree builds and most numpy work release the GIL: the neighbour index (3-D tree)
    # and the gap support (2-D tree, point spacing) are built on two threads while this one
    # windows and grids the DSM. The results do not depend on the threads.
    with ThreadPoolExecutor(2) as pool:
        index_job = pool.submit(_timed, timings, "neighbour_index (thread)",
                                normals.build_neighbour_index, cloud.xyz)
        support_job = pool.submit(_timed, timings, "support (thread)", gaps.CloudSupport,
                                  cloud.xyz, survey.geometry.max_point_gap_m, path=cloud.path)
        gsd = min(abs(v) for v in swath_cubes[0].transform.pixel_size_m)
        # The DSM covers the cloud near the swaths: far outliers do not size it (they are
        # counted in summary.json; dsm.dsm_window).
        fp = limits.footprint_bounds(swath_cubes, 0.0)
        dsm_bounds = dsm.dsm_window(cloud.xyz, (fp[0] - origin[0], fp[1] - origin[1],
                                                fp[2] - origin[0], fp[3] - origin[1]))
        points_outside = (0 if dsm_bounds is None
                          else limits.count_outside(cloud.xyz, dsm_bounds))
        lo, hi = ((cloud_lo, cloud_hi) if dsm_bounds is None
                  else (dsm_bounds[:2], dsm_bounds[2:]))
        area = max((hi[0] - lo[0]) * (hi[1] - lo[1]), 1e-6)
        spacing = math.sqrt(area / max(cloud.count - points_outside, 1))
        cell = opt.dsm_cell_m or float(min(max(2.0 * spacing, 0.05), max(gsd, 0.05)))
        lap("dsm_window")
        # the noise floor of the rules, on a worker as soon as the index is there
        rules_job = pool.submit(lambda: _timed(
            timings, "geometry_rules (thread)", geometry.geometry_rules,
            index_job.result(), cloud.count, area, brdf.knn,
            refine_accept_variation=opt.refine_accept_variation,
            refine_shift_m=opt.refine_shift_m, rough_variation=opt.rough_variation,
            refine_ratio=opt.refine_ratio))
        report(0.02, "building the surface model")
        support = support_job.result()
        lap("wait_support")
        checks = bool(opt.support_checks)
        dsm_grid, dsm_transform = dsm.rasterize_dsm(
            cloud.xyz, cell, max_fill_distance_m=support.max_gap_m if checks else None,
            bounds=dsm_bounds)
        lap("rasterize_dsm")
        shadow_dsm = gaps.shadow_surface(dsm_grid) if checks else dsm_grid
        lap("shadow_surface")
        step_grid = (None if opt.height_step_m is None
                     else dsm.height_step_raster(dsm_grid, opt.height_step_m))
        lap("height_step")
        index = index_job.result()
        rules = rules_job.result()
        if not checks:
            rules = dataclasses.replace(rules, max_asymmetry=2.0)  # above any asymmetry (<= 1)
        lap("wait_index_and_rules")
    say(f"point cloud: {cloud.count} points, DSM {dsm_grid.shape[0]} x {dsm_grid.shape[1]} "
        f"cells of {cell:g} m, kNN radius {rules.knn_radius_m:.3f} m, surface variation floor "
        f"{rules.variation_floor:.2e}, point spacing {support.spacing.median_m:.3f} m "
        f"(p95 {support.spacing.p95_m:.3f} m), gap distance {support.max_gap_m:.3f} m "
        f"({support.source})")

    sky_mode = survey.radiometry.sky
    horizon = dsm_up = None
    if sky_mode != "none":
        report(0.03, "sky view of the surface model")
        horizon = skyview.horizon_elevations(shadow_dsm, cell)
        dsm_up = skyview.dsm_normals(dsm_grid, cell)
        lap("sky_view")
    return SceneContext(
        cloud=cloud, origin=origin, cloud_lo=cloud_lo, cloud_hi=cloud_hi, cubes=cubes,
        index=index, support=support, checks=checks, dsm_bounds=dsm_bounds,
        points_outside=int(points_outside), area=float(area), cell=float(cell),
        dsm_grid=dsm_grid, dsm_transform=dsm_transform, shadow_dsm=shadow_dsm, rules=rules,
        step_grid=step_grid, sky_mode=sky_mode, horizon=horizon, dsm_up=dsm_up,
        timings_s=timings)


def _timed(timings: dict, name: str, fn, *args, **kwargs):
    """``fn(*args, **kwargs)``, its seconds stored in ``timings[name]``."""
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    timings[name] = round(time.perf_counter() - t0, 4)
    return out


def flight_shadows(scene: SceneContext, w_i, options: PipelineOptions, sky_mode: str,
                   poll=None) -> tuple[np.ndarray, np.ndarray | None]:
    """The cast shadows of one sun ``w_i`` on the scene's DSM grid.

    Returns
    -------
    shadow_grid : (rows, cols) bool, the ray test's shadow dilated by
        ``options.shadow_margin_m`` (the samples discarded as ``shadow``)
    shadow_core : (rows, cols) bool or None, the cells shadowed a full cell beyond that margin
        from any sunlit cell (the sky measurement's shadowed pixels); None when ``sky_mode``
        is "none"
    """
    raw = shadows.shadow_raster(scene.shadow_dsm, scene.dsm_transform, w_i, 0.0, poll=poll)
    margin_cells = options.shadow_margin_m / scene.cell
    return (shadows.dilate_disc(raw, margin_cells),
            ~shadows.dilate_disc(~raw, margin_cells + 1.0) if sky_mode != "none" else None)


def _run(survey: Survey, writer: ResultsWriter, scratch: Path, opt: PipelineOptions, report,
         say, sample_hook=None) -> tuple[dict, list]:
    brdf = survey.brdf
    # issue 11: truth schema, memory budget and disk space, decided before any heavy work
    limits.check_run(survey, writer.path.parent, rows_per_chunk=opt.rows_per_chunk,
                     dsm_cell_m=opt.dsm_cell_m)
    prep: dict = {}

    def preflight(cubes, cloud_bounds_world):
        prep["suns"], prep["jobs"], prep["bands"] = _preflight(survey, cubes, cloud_bounds_world)
        prep["sources"] = references.reference_sources(
            survey, cubes, prep["bands"], {j.swath.name: j.radiometry for j in prep["jobs"]})
        prep["truth"] = (truth_mod.Truth.load(survey.truth.path)
                         if survey.truth is not None else None)

    scene = prepare_scene(survey, opt, report, say, preflight=preflight)
    suns, jobs, bands = prep["suns"], prep["jobs"], prep["bands"]
    sources, truth = prep["sources"], prep["truth"]
    grid = binning.BinGrid(tuple(brdf.theta_i_edges_deg), brdf.theta_o_bins, brdf.phi_o_bins)
    wavelengths_used = jobs[0].wavelengths_nm
    cloud, origin, index, support = scene.cloud, scene.origin, scene.index, scene.support
    dsm_grid, dsm_transform, cell = scene.dsm_grid, scene.dsm_transform, scene.cell
    rules, step_grid, checks = scene.rules, scene.step_grid, scene.checks
    points_outside, horizon, dsm_up = scene.points_outside, scene.horizon, scene.dsm_up
    sky_mode = scene.sky_mode
    for job in jobs:  # a sensor below the surface it looks at (e.g. altitude above ground)
        limits.check_sensor_above_surface(
            job.trajectory[:, 2] if job.trajectory is not None else job.swath.sensor.altitude_m,
            limits.swath_surface_heights(dsm_grid, dsm_transform, job.cube, origin),
            f"{survey.path}: swath '{job.swath.name}'")

    plan = forecast.plan_flights_for_sun(survey.flights[0].sun,
                                         n_flights=max(opt.forecast_flights))
    states = _new_states(survey, grid, wavelengths_used.size, scratch, truth is not None, plan,
                         with_naive=truth is not None and sky_mode != "none")
    n_classes = len(survey.materials) + 1
    confusion = np.zeros((n_classes, n_classes), dtype=np.int64)
    cos_grazing = math.cos(math.radians(opt.grazing_limit_deg))
    flights_out, swaths_out = [], []
    n_total_rows = sum(j.cube.lines for j in jobs)
    rows_done = 0
    shadow_cache: dict = {}

    for job in jobs:
        swath, flight, cube = job.swath, job.flight, job.cube
        el, az = suns[survey.flights.index(flight)]
        w_i = solar.sun_vector(el, az)
        cos_sun = float(w_i[2])
        if flight.name not in shadow_cache:
            flights_out.append({"name": flight.name, "sun_elevation_deg": el,
                                "sun_azimuth_deg": az, "sun_vector_enu": [float(v) for v in w_i]})
            base0 = rows_done / n_total_rows
            shadow_cache[flight.name] = flight_shadows(
                scene, w_i, opt, sky_mode,
                poll=lambda f: report(0.05 + 0.8 * base0, f"{flight.name}: casting shadows "
                                                          f"({100 * f:.0f} %)"))
        shadow_grid, shadow_core = shadow_cache[flight.name]
        where = f"{survey.path}: swath '{swath.name}'"
        base = rows_done / n_total_rows
        share = cube.lines / n_total_rows
        report(0.05 + 0.8 * base, f"{swath.name}: segmenting")
        seg, _, _ = segment_swath(
            survey, swath, cube, sources, rows_per_chunk=opt.rows_per_chunk,
            progress=lambda r, n: report(0.05 + 0.8 * (base + 0.3 * share * r / n),
                                         f"{swath.name}: segmenting"),
            bands=bands, radiometry=job.radiometry)
        writer.write_label_raster(swath.name, seg.labels, transform=cube.transform,
                                  class_names=[m.name for m in survey.materials],
                                  class_colors=[m.display_color for m in survey.materials]
                                  if all(m.display_color for m in survey.materials) else None)
        for st, c in zip(states, seg.counts):
            st.segmented += int(c)
        sky_est = sky_mod.SkyEstimate.none(len(survey.materials), job.band_idx.size,
                                           "[radiometry] sky = \"none\"")
        if sky_mode != "none":
            sky_est = _swath_sky(survey, job, seg.labels, sources, sky_mod.SkyGeometry(
                dsm_transform=dsm_transform, origin=origin, shadow=shadow_grid,
                shadow_core=shadow_core, horizon=horizon, normals=dsm_up, step=step_grid,
                w_i=w_i), opt, lambda r, n: report(0.05 + 0.8 * (base + 0.1 * share * r / n),
                                                   f"{swath.name}: measuring the sky"))
        truth_sw = truth.open_swath(swath.name, (cube.lines, cube.samples)) \
            if truth is not None else None
        ctx = _ChunkContext(
            cube=cube, origin=origin, index=index, dsm_grid=dsm_grid, dsm_transform=dsm_transform,
            shadow_grid=shadow_grid, step_grid=step_grid, rules=rules, options=opt,
            support=support, w_i=w_i,
            cos_sun=cos_sun, cos_grazing=cos_grazing, sensor_spec=swath.sensor,
            trajectory=None if job.trajectory is None else job.trajectory - origin,
            grid=grid, truth=truth, band_idx=job.band_idx, where=where, swath_name=swath.name,
            sample_hook=sample_hook, radiometry=job.radiometry, sky=sky_est,
            horizon=horizon)
        for row0, block in cube.iter_row_chunks(opt.rows_per_chunk, bands=job.band_idx):
            rows = block.shape[0]
            lab = seg.labels[row0:row0 + rows]
            truth_rows = None
            if truth_sw is not None:
                truth_rows = truth_sw.rows(row0, row0 + rows, opt.planar_window_px)
                t_labels, geom = truth_rows[0], truth_rows[2]
                # scored over the truly sunlit pixels (theta_i < 80 deg: the grid's range)
                # whose true class is a survey material
                with np.errstate(invalid="ignore"):
                    sunlit = ((geom[..., 5] > 0.5) & (geom[..., 2] < 80.0) & (t_labels >= 0)
                              & (t_labels < n_classes))
                confusion += np.bincount(
                    t_labels[sunlit] * n_classes + lab[sunlit].astype(np.int64),
                    minlength=n_classes * n_classes).reshape(n_classes, n_classes)
            rr, cc = np.nonzero(lab)
            if rr.size:
                _process_chunk(ctx, states, rr, cc, row0, lab[rr, cc].astype(np.int64),
                               block[rr, cc], truth_rows)
            report(0.05 + 0.8 * (base + share * (0.3 + 0.7 * (row0 + rows) / cube.lines)),
                   f"{swath.name}: BRDF samples")
        rows_done += cube.lines
        swaths_out.append({"name": swath.name, "flight": flight.name, "lines": cube.lines,
                           "samples": cube.samples, **job.radiometry.to_dict(),
                           "bands_used": int(job.band_idx.size),
                           "masked_pixels": int(seg.n_masked),
                           "unlabelled_pixels": int(seg.n_unlabelled),
                           "segmented": [int(c) for c in seg.counts],
                           "sky": sky_est.to_dict(job.wavelengths_nm)})
        del seg

    report(0.86, "statistics")
    materials_out = []
    for st in states:
        materials_out.append(_finish_material(st, survey, grid, wavelengths_used, writer, opt,
                                              plan=plan, truth=truth))
        report(0.86 + 0.12 * len(materials_out) / len(states), f"{st.name}: written")

    summary = {
        "survey": {"name": survey.name, "path": str(survey.path), "crs": survey.crs},
        "grid": {"theta_i_edges_deg": [float(e) for e in grid.theta_i_edges_deg],
                 "theta_o_bins": grid.theta_o_bins, "phi_o_bins": grid.phi_o_bins},
        "bands": {"count": int(wavelengths_used.size),
                  "range_nm": [float(wavelengths_used[0]), float(wavelengths_used[-1])],
                  "report_band_nm": float(brdf.report_band_nm), "dropped": bands.dropped},
        "point_cloud": {"path": str(cloud.path), "points": int(cloud.count),
                        "points_outside_dsm": int(points_outside),
                        "origin": [float(v) for v in origin], "dsm_cell_m": cell},
        "geometry": {**rules.to_dict(), **support.to_dict(), "support_checks": checks,
                     "shadow_margin_m": float(opt.shadow_margin_m),
                     "height_step_m": opt.height_step_m, "refine_normals": bool(opt.refine_normals),
                     "normals_refined": int(sum(st.refined for st in states))},
        "flights": flights_out,
        "swaths": swaths_out,
        "materials": materials_out,
    }
    if truth is not None:
        summary["validation"] = truth_mod.overall_validation(states, confusion, survey, brdf)
    return summary, states


def _swath_sky(survey: Survey, job: "_SwathJob", labels, sources, sky_geometry, opt,
               progress) -> "sky_mod.SkyEstimate":
    """The sky of one swath (core/sky.py): measured, or none with the reason.

    ``[radiometry] sky`` left out ("auto"): measured where the swath has enough shadowed pixels,
    else none (said in summary.json). ``sky = "estimate"`` and too few pixels: an InputError.
    """
    n_mat = len(survey.materials)
    refs = references.references_on_bands(survey, sources, job.wavelengths_nm, job.fwhm_nm)
    sun_zenith_deg = math.degrees(math.acos(float(np.clip(sky_geometry.w_i[2], -1.0, 1.0))))
    options = sky_mod.SkyOptions(min_shadow_pixels=survey.radiometry.min_shadow_pixels)
    acc = sky_mod.measure_swath_sky(
        job.cube, job.band_idx, labels, sky_geometry, refs,
        [m.threshold_rad for m in survey.materials],
        sky_mod.prior_sky_fraction(job.wavelengths_nm, sun_zenith_deg),
        rows_per_chunk=opt.rows_per_chunk, options=options, progress=progress,
        to_apparent=job.radiometry.reflectance if job.radiometry.is_radiance else None)
    est = sky_mod.estimate_sky(acc, [m.name for m in survey.materials],
                               radiance=job.radiometry.is_radiance, options=options)
    if est is not None:
        sky_mod.check_sky_fraction(est, f"{survey.path}: swath '{job.swath.name}'")
        return est
    counts = ", ".join(f"{m.name} {int(acc.shadow.count[k].sum())}"
                       for k, m in enumerate(survey.materials))
    reason = (f"too few shadowed pixels to measure the sky (need {options.min_shadow_pixels} "
              f"of a material also seen sunlit; found: {counts})")
    if survey.radiometry.sky == "estimate":
        raise InputError(survey.path, f"[radiometry] sky = \"estimate\", but swath "
                         f"'{job.swath.name}' has {reason}; set sky = \"none\" or lower "
                         "min_shadow_pixels")
    return sky_mod.SkyEstimate.none(n_mat, job.band_idx.size, reason)


def _new_states(survey, grid, n_bands, scratch, with_truth, plan,
                with_naive: bool = False) -> list[_MaterialState]:
    out = []
    for m in survey.materials:
        out.append(_MaterialState(
            name=m.name, label=m.label, slug=m.slug,
            acc=binning.BrdfAccumulator(grid, n_bands),
            # 8192 buffered spectra per material (6.6 MB at 200 bands) before a chunk file
            store=binning.SampleStore(scratch / m.slug, n_bands, chunk_rows=8192),
            normal_counts=np.zeros(grid.shape, dtype=np.int64),
            angle_acc=binning.BrdfAccumulator(grid, 4),
            forecast=forecast.ForecastReducer(grid, plan),
            truth_acc=binning.BrdfAccumulator(grid, n_bands) if with_truth else None,
            naive_acc=binning.BrdfAccumulator(grid, n_bands) if with_naive else None,
            normal_err_planar=validation.AngleHistogram() if with_truth else None,
            normal_err_all=validation.AngleHistogram() if with_truth else None))
    return out


@dataclass(frozen=True, eq=False)
class _ChunkContext:
    """What every chunk of one swath needs (read-only)."""

    cube: object
    origin: np.ndarray
    index: object
    dsm_grid: np.ndarray
    dsm_transform: object
    shadow_grid: np.ndarray
    step_grid: np.ndarray | None
    rules: geometry.GeometryRules
    options: PipelineOptions
    support: gaps.CloudSupport
    w_i: np.ndarray
    cos_sun: float
    cos_grazing: float
    sensor_spec: object
    trajectory: np.ndarray | None
    grid: binning.BinGrid
    truth: truth_mod.Truth | None
    band_idx: np.ndarray
    where: str
    swath_name: str = ""
    sample_hook: Callable | None = None
    # how the values read become BRDF values (radiance or reflectance; core/radiance.py)
    radiometry: radiance.SwathRadiometry | None = None
    sky: sky_mod.SkyEstimate | None = None
    horizon: np.ndarray | None = None


def _process_chunk(ctx: _ChunkContext, states, rr, cc, row0, labels, reflectance,
                   truth_rows) -> None:
    """Geometry, validity, local angles, BRDF values and binning for one chunk's samples.

    ``reflectance`` holds the samples' values as read: reflectance, or radiance for a
    radiance swath (``ctx.radiometry``)."""
    opt, origin = ctx.options, ctx.origin
    rows_abs = rr + row0
    x, y = ctx.cube.transform.pixel_to_map(cc + 0.5, rows_abs + 0.5)
    xy = np.column_stack([x - origin[0], y - origin[1]])
    z = dsm.sample_heights(ctx.dsm_grid, xy, ctx.dsm_transform)
    pos = np.column_stack([xy, z])
    n_samples = rr.size
    reason = np.full(n_samples, -1, dtype=np.int64)  # -1 = used

    def mark(mask, name):
        sel = (reason < 0) & mask
        reason[sel] = DISCARD_REASONS.index(name)

    mark(~np.isfinite(z), "no_point_cloud")
    if ctx.options.support_checks:
        mark(ctx.support.unsupported(xy), "no_point_cloud")
    sr, sc = dsm.cell_of(ctx.dsm_transform, ctx.dsm_grid.shape, xy[:, 0], xy[:, 1])
    mark(ctx.shadow_grid[sr, sc], "shadow")
    if ctx.step_grid is not None:
        mark(ctx.step_grid[sr, sc], "height_step")
    n = np.full((n_samples, 3), np.nan, dtype=np.float64)
    sv = np.full(n_samples, np.nan)
    refined = np.zeros(n_samples, dtype=bool)
    ok = np.nonzero(reason < 0)[0]
    if ok.size:
        n0, sv0, asym0 = normals.estimate_normals(ctx.index, pos[ok], k=ctx.rules.knn,
                                                  return_quality=True, return_support=True)
        if opt.refine_normals:
            n[ok], sv[ok], refined[ok] = geometry.refine_normals(ctx.index, ctx.dsm_grid,
                                                        ctx.dsm_transform, pos[ok], n0, sv0,
                                                        ctx.rules)
        else:
            n[ok], sv[ok] = n0, sv0
        # a neighbourhood on one side of the sample (the edge of a hole): no measured normal
        n[ok[~(asym0 <= ctx.rules.max_asymmetry)]] = np.nan
    mark(~np.isfinite(n).all(axis=1), "no_point_cloud")
    mark(~(sv <= ctx.rules.rough_max), "rough_geometry")
    cos_i = n @ ctx.w_i
    mark(~(cos_i >= ctx.cos_grazing), "grazing_sun")

    w_o = np.full((n_samples, 3), np.nan)
    ok = reason < 0
    if ok.any():
        if ctx.trajectory is not None:
            w_o[ok] = sensor.view_vectors_trajectory(pos[ok], rows_abs[ok], ctx.trajectory,
                                                     source=ctx.where, check=False)
        else:
            spec = ctx.sensor_spec
            start = np.asarray(spec.line_start_xy, float) - origin[:2]
            end = np.asarray(spec.line_end_xy, float) - origin[:2]
            w_o[ok] = sensor.view_vectors_flight_line(pos[ok], start, end,
                                                      spec.altitude_m - origin[2],
                                                      source=ctx.where, check=False)
    cos_o = np.einsum("ij,ij->i", n, w_o)
    mark(~(cos_o > 0), "facing_away")

    ok = reason < 0
    theta_i_deg = np.full(n_samples, np.nan)
    theta_o_deg = np.full(n_samples, np.nan)
    phi_o_deg = np.full(n_samples, np.nan)
    if ok.any():
        theta_i_deg[ok], theta_o_deg[ok], phi_o_deg[ok] = frames.local_angles(
            np.broadcast_to(ctx.w_i, (int(ok.sum()), 3)), w_o[ok], n[ok])
    cell = np.full(n_samples, -1, dtype=np.int64)
    cell[ok] = ctx.grid.cell_index(theta_i_deg[ok], theta_o_deg[ok], phi_o_deg[ok])
    mark(cell < 0, "outside_grid")
    f = np.full(reflectance.shape, np.nan, dtype=np.float32)
    f_naive = None
    ok = reason < 0
    if ok.any():
        rad = ctx.radiometry or radiance.SwathRadiometry("reflectance", ctx.cos_sun)
        if ctx.sky is None or ctx.sky.mode == "none":
            f[ok] = rad.brdf(reflectance[ok], cos_i[ok])
        else:
            view = skyview.sky_view_factor(n[ok], ctx.horizon[:, sr[ok], sc[ok]].T)
            f[ok] = rad.brdf(reflectance[ok], cos_i[ok],
                             sky_apparent=ctx.sky.term(labels[ok], view),
                             direct_share=ctx.sky.direct_share)
            if ctx.truth is not None:
                f_naive = np.full(reflectance.shape, np.nan, dtype=np.float32)
                f_naive[ok] = rad.brdf(reflectance[ok], cos_i[ok])
    mark(~np.isfinite(f).all(axis=1), "nan")
    used = reason < 0
    if ctx.sample_hook is not None and used.any():
        ctx.sample_hook(ctx.swath_name, {
            "row": rows_abs[used], "col": cc[used], "label": labels[used],
            "theta_i_deg": theta_i_deg[used], "theta_o_deg": theta_o_deg[used],
            "phi_o_deg": phi_o_deg[used],
            "cell": cell[used], "normal": n[used], "w_o": w_o[used], "brdf": f[used]})

    for st in states:
        mine = labels == st.label
        if not mine.any():
            continue
        counts = np.bincount(reason[mine] + 1, minlength=len(DISCARD_REASONS) + 1)
        for k, name in enumerate(DISCARD_REASONS):
            st.discarded[name] += int(counts[k + 1])
        sel = np.nonzero(mine & used)[0]
        if not sel.size:
            continue
        st.refined += int(np.count_nonzero(refined[sel]))
        f_sel = f[sel]
        st.acc.add(cell[sel], f_sel)
        phi_rad = np.radians(phi_o_deg[sel])
        st.angle_acc.add(cell[sel], np.column_stack([theta_i_deg[sel], theta_o_deg[sel],
                                                     np.cos(phi_rad), np.sin(phi_rad)]))
        st.store.append(cell[sel], f_sel)
        st.normal_counts += statistics.normal_counts(theta_i_deg[sel], n[sel], ctx.grid)
        st.forecast.add(n[sel].astype(np.float32), w_o[sel].astype(np.float32))
        if st.naive_acc is not None and f_naive is not None:
            st.naive_acc.add(cell[sel], f_naive[sel])
        if truth_rows is not None:
            truth_mod.truth_for_samples(st, ctx.truth, truth_rows, rr[sel], cc[sel], n[sel],
                                        cell[sel], f_sel, ctx.band_idx,
                                        None if f_naive is None else f_naive[sel])


def _mean_angles_deg(angle_acc: binning.BrdfAccumulator) -> dict:
    m = angle_acc.mean()
    return {"theta_i_mean_deg": m[..., 0], "theta_o_mean_deg": m[..., 1],
            "phi_o_mean_deg": np.degrees(np.arctan2(m[..., 3], m[..., 2])) % 360.0}


def _finish_material(st: _MaterialState, survey, grid, wl, writer, opt, plan, truth) -> dict:
    brdf = survey.brdf
    st.store.flush()
    count = st.acc.count
    mean = st.acc.mean().astype(np.float32)
    std = st.acc.std().astype(np.float32)
    t_count, t_mean, t_std = binning.trimmed_stats_bounded(
        st.store, grid, st.store.directory.parent / f"{st.slug}.trim",
        trim_fraction=opt.trim_fraction)
    writer.write_material_brdf(
        st.slug, wl, grid.theta_i_edges_deg, grid.theta_o_edges_deg, grid.phi_o_edges_deg,
        count, mean, std, trimmed_mean=t_mean, trimmed_std=t_std, trimmed_count=t_count,
        trim_fraction=opt.trim_fraction, material_name=st.name,
        mean_angles_deg=_mean_angles_deg(st.angle_acc))
    writer.write_material_figures(st.slug, count, mean, wl, grid.theta_i_edges_deg,
                                  report_band_nm=brdf.report_band_nm, material_name=st.name)
    samples = {"segmented": st.segmented, "used": st.used, "discarded": dict(st.discarded)}
    ms = statistics.material_summary(st.acc, trimmed=(t_count, t_mean, t_std),
                                     normal_cell_counts=st.normal_counts, samples=samples,
                                     min_samples=brdf.min_cell_samples)
    fc = None
    if st.used:
        n_kept, wo_kept = st.forecast.samples()
        fc = forecast.forecast_occupation(n_kept, wo_kept, plan, grid,
                                          flight_counts=opt.forecast_flights)
    entry = {"id": st.label, "name": st.name, "slug": st.slug}
    entry.update(statistics.results_fields(ms, fc))
    entry.setdefault("forecast_coverage_pct", {str(c): None for c in opt.forecast_flights})
    entry["samples_refined"] = int(st.refined)
    if fc is not None:
        entry["forecast_flights"] = [f.to_dict() if hasattr(f, "to_dict") else f for f in plan]
    if truth is not None:
        entry["validation"] = truth_mod.material_validation(st, brdf)
    return entry


# --------------------------------------------------------------------------------------------
# Command line

