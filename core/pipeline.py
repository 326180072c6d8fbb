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
import functools
import math
import shutil
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from . import bands as bands_mod
from . import cell_normals as cell_normals_mod
from . import binning, dsm, forecast, gaps, geometry, normals, radiance, references, sam
from . import sensor, shadows, skyview, solar
from . import sky as sky_mod
from . import finish, folders, limits, partials, work
from . import truth as truth_mod
from . import errors
from . import scheduler as scheduler_mod
from .errors import InputError
from .io.cube import open_cube
from .io.pointcloud import read_point_cloud
from .io.survey import SensorTrajectory, Survey, load_survey
from .results import ResultsWriter, report_markdown
from .scene import SceneContext

# Reasons a segmented sample does not reach the BRDF grid (summary.json `discarded`), in the
# order they are tested: each sample is counted under the first one it fails (core/partials.py).
DISCARD_REASONS = partials.DISCARD_REASONS


Cancelled = errors.Cancelled  # raised when ``cancel()`` returns True; nothing is written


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
    block_rows : int
        Swath rows per unit of work (:mod:`.work`): what a scheduler hands to a worker, and
        the order partial results are merged in. Any value gives the same counts; sums agree
        to rounding (about 1e-15).
    support_checks : bool
        Gaps in the point cloud (:mod:`.gaps`, docs/GEOMETRY.md): samples farther than the gap
        distance from every point and samples with a one-sided kNN neighbourhood are
        ``no_point_cloud``, the DSM does not bridge holes, holes occlude at their rim's
        height. False restores the old behaviour (geometry invented across holes), for
        comparisons only.
    normals : str
        ``"knn"``: a kNN-PCA normal per sample (:mod:`.normals`, :func:`.refine_normals`);
        ``"cells"``: one normal per DSM cell from moment images, looked up by the samples
        (:mod:`.cell_normals`, docs/GEOMETRY.md "Normals per DSM cell").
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
    block_rows: int = 512
    normals: str = "knn"

    def __post_init__(self):
        if self.normals not in ("knn", "cells"):
            raise ValueError(f"PipelineOptions.normals must be 'knn' or 'cells', "
                             f"not {self.normals!r}")


ProgressFn = Callable[[float, str], None]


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
               accumulators_out=None, sample_hook=None, scheduler=None,
               keep_state: bool = True) -> dict:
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
    scheduler : SchedulerSpec or str, optional
        Where the blocks of rows are computed (:func:`.scheduler.parse_scheduler`; None:
        ``serial``). Every scheduler gives the serial run's numbers (docs/PIPELINE.md, "Work
        unit"); ``sample_hook`` needs an in-process one (serial or threads).
    keep_state : bool
        Save the run's reductions and sample store in ``DIR/state/`` (docs/RESULTS.md), so
        that the folder can be merged with others (``spectral-brdf merge``). False
        (``--lean``): no ``state/``; the folder cannot be merged.

    Returns
    -------
    dict
        The summary written to ``summary.json``.
    """
    if scheduler is None:
        scheduler = scheduler_mod.SchedulerSpec()
    elif not isinstance(scheduler, scheduler_mod.SchedulerSpec):
        scheduler = scheduler_mod.parse_scheduler(scheduler, source="scheduler")
    if sample_hook is not None and scheduler.needs_dask:
        raise ValueError("sample_hook needs an in-process scheduler (serial or threads)")
    scheduler_mod.check_available(scheduler)
    if not isinstance(survey, Survey):
        survey = load_survey(survey)
    say = log or (lambda msg: None)
    t_start = time.perf_counter()

    def report(fraction: float, message: str) -> None:
        if cancel is not None and cancel():
            raise Cancelled("cancelled")
        if progress is not None:
            progress(float(min(max(fraction, 0.0), 1.0)), message)

    # the folder appears only if the block ends normally; the samples' scratch always goes
    with ResultsWriter(out_dir, overwrite=overwrite) as writer, \
            folders.scratch_folder(writer.path.parent, folders.SAMPLES_PREFIX) as scratch:
        summary, partial, meta = _run(survey, writer, scratch, options, report, say,
                                      sample_hook, scheduler, cancel)
        if keep_state:  # the stores' chunk files are moved from the scratch, not copied
            partial.save(writer.path, meta)
        summary["state"] = partials.state_summary(writer.path, meta["run_id"], keep_state)
        summary["timing_s"] = round(time.perf_counter() - t_start, 3)
        writer.write_summary(summary)
        writer.write_report(report_markdown(summary))
        if accumulators_out is not None:
            folder = Path(accumulators_out)
            folder.mkdir(parents=True, exist_ok=True)
            for st in partial.materials:
                st.acc.save_npz(folder / f"{st.slug}.npz")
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
    cells = None
    if opt.normals == "cells":  # one normal per DSM cell (core/cell_normals.py)
        cells = cell_normals_mod.cell_normals(cloud.xyz, dsm_grid, dsm_transform, rules, index,
                                              refine=opt.refine_normals)
        lap("cell_normals")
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
        timings_s=timings, cell_normals=cells)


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
         say, sample_hook=None, scheduler=None, cancel=None) -> tuple[dict, object, dict]:
    """The run inside :func:`run_survey`'s results writer: ``(summary, RunPartial, meta)``."""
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
    states = partials.new_material_partials(
        survey, grid, wavelengths_used.size, scratch, truth is not None, plan,
        with_naive=truth is not None and sky_mode != "none")
    n_classes = len(survey.materials) + 1
    confusion = np.zeros((n_classes, n_classes), dtype=np.int64)
    flights_out, shadow_cache = [], {}
    swath_work = []
    for job in jobs:
        flight = job.flight
        el, az = suns[survey.flights.index(flight)]
        w_i = solar.sun_vector(el, az)
        if flight.name not in shadow_cache:
            flights_out.append({"name": flight.name, "sun_elevation_deg": el,
                                "sun_azimuth_deg": az, "sun_vector_enu": [float(v) for v in w_i]})
            shadow_cache[flight.name] = flight_shadows(
                scene, w_i, opt, sky_mode,
                poll=lambda f, _n=flight.name: report(0.04, f"{_n}: casting shadows "
                                                            f"({100 * f:.0f} %)"))
        shadow_grid, shadow_core = shadow_cache[flight.name]
        sky_geometry = sky_shape = None
        if sky_mode != "none":
            sky_geometry = sky_mod.SkyGeometry(
                dsm_transform=dsm_transform, origin=origin, shadow=shadow_grid,
                shadow_core=shadow_core, horizon=horizon, normals=dsm_up, step=step_grid,
                w_i=w_i)
            sun_zenith_deg = math.degrees(math.acos(float(np.clip(w_i[2], -1.0, 1.0))))
            sky_shape = sky_mod.prior_sky_fraction(job.wavelengths_nm, sun_zenith_deg)
        swath_work.append(work.SwathWork(
            index=len(swath_work), name=job.swath.name, cube_path=Path(job.cube.path),
            lines=job.cube.lines, samples=job.cube.samples, transform=job.cube.transform,
            band_idx=job.band_idx, radiometry=job.radiometry, sensor_spec=job.swath.sensor,
            trajectory_local=None if job.trajectory is None else job.trajectory - origin,
            w_i=w_i, shadow_grid=shadow_grid, sky_geometry=sky_geometry, sky_shape=sky_shape,
            where=f"{survey.path}: swath '{job.swath.name}'"))
    refs = references.references_on_bands(survey, sources, wavelengths_used, jobs[0].fwhm_nm)
    thresholds = [m.threshold_rad for m in survey.materials]
    ctx = work.RunContext(
        swaths=tuple(swath_work), origin=origin, index=index, dsm_grid=dsm_grid,
        dsm_transform=dsm_transform, step_grid=step_grid, rules=rules, support=support,
        horizon=horizon, cell_normals=scene.cell_normals, options=opt, grid=grid,
        classifier=sam.SamClassifier.build(
            refs, thresholds, wavelengths_used.size, source=f"{survey.path}: references",
            material_names=[m.name for m in survey.materials]),
        references=refs, thresholds_rad=np.asarray(thresholds, float),
        sky_options=sky_mod.SkyOptions(min_shadow_pixels=survey.radiometry.min_shadow_pixels),
        materials=tuple(survey.materials), n_bands=int(wavelengths_used.size), plan=tuple(plan),
        truth=truth, with_naive=truth is not None and sky_mode != "none",
        scratch=scratch, cos_grazing=math.cos(math.radians(opt.grazing_limit_deg)),
        sample_hook=sample_hook)

    labels = [np.zeros((sw.lines, sw.samples), dtype=np.uint8) for sw in ctx.swaths]
    masked = [0] * len(ctx.swaths)
    skies = [sky_mod.SkyEstimate.none(len(survey.materials), sw.band_idx.size,
                                      "[radiometry] sky = \"none\"") for sw in ctx.swaths]
    total_rows = sum(sw.lines for sw in ctx.swaths)
    passes = 2 if sky_mode != "none" else 1
    done_rows, progress_lock = [0], threading.Lock()

    def run_pass(blocks, on_result, what: str, pass_no: int) -> None:
        """Every block through the scheduler, merged in block order (the serial order)."""
        def rows_done(rows: int) -> None:  # threads call it from their blocks
            with progress_lock:
                done_rows[0] += rows
            report(0.05 + 0.8 * (pass_no + done_rows[0] / total_rows) / passes, what)

        in_process = not executor.spec.needs_dask
        # in-process: progress and cancellation after every chunk; else after every block
        task = functools.partial(work.run_block, on_chunk=rows_done) if in_process \
            else work.run_block
        merged = 0
        for _, res in executor.imap(task, blocks, shared, ordered=True,
                                    cancel=cancel, describe=describe):
            if not in_process:
                rows_done(res.block.row1 - res.block.row0)
            on_result(res)
            merged += 1
        if merged != len(blocks):
            raise RuntimeError(f"the scheduler returned {merged} of {len(blocks)} blocks")

    def describe(_index, block) -> str:
        return (f"swath '{ctx.swaths[block.swath].name}' rows {block.row0}-{block.row1}")

    def take_labels(res: work.BlockResult) -> None:
        b = res.block
        if b.labels is None:
            labels[b.swath][b.row0:b.row1] = res.labels
            masked[b.swath] += res.n_masked

    with scheduler_mod.open_executor(scheduler, log=say) as executor:
        shared = executor.share(ctx)
        if sky_mode != "none":
            sky_accs = [sky_mod.SkyAccumulator(len(survey.materials), sw.band_idx.size)
                        for sw in ctx.swaths]

            def sky_result(res: work.BlockResult) -> None:
                take_labels(res)
                sky_accs[res.block.swath].merge(res.sky)

            run_pass(work.plan_blocks(ctx, "sky", opt.block_rows), sky_result,
                     "labels and the sky", 0)
            for job, sw in zip(jobs, ctx.swaths):
                skies[sw.index] = _swath_sky(survey, job, sky_accs[sw.index], ctx.sky_options)
            del sky_accs
            blocks = work.plan_blocks(ctx, "samples", opt.block_rows, labels=labels,
                                      skies=skies)
        else:
            blocks = work.plan_blocks(ctx, "samples", opt.block_rows)
        done_rows[0] = 0

        def sample_result(res: work.BlockResult) -> None:
            nonlocal confusion
            take_labels(res)
            confusion += res.confusion
            for st, part in zip(states, res.states):
                st.merge(part)  # exact, in block order (core/partials.py)
                shutil.rmtree(part.store.directory, ignore_errors=True)

        run_pass(blocks, sample_result, "BRDF samples", passes - 1)

    swaths_out = []
    for job, sw in zip(jobs, ctx.swaths):
        writer.write_label_raster(sw.name, labels[sw.index], transform=job.cube.transform,
                                  class_names=[m.name for m in survey.materials],
                                  class_colors=[m.display_color for m in survey.materials]
                                  if all(m.display_color for m in survey.materials) else None)
        counts = np.bincount(labels[sw.index].ravel(),
                             minlength=n_classes)[1:n_classes].astype(np.int64)
        for st, c in zip(states, counts):
            st.segmented += int(c)
        swaths_out.append({"name": sw.name, "flight": job.flight.name, "lines": sw.lines,
                           "samples": sw.samples, **job.radiometry.to_dict(),
                           "bands_used": int(sw.band_idx.size),
                           "masked_pixels": int(masked[sw.index]),
                           "unlabelled_pixels": int(sw.lines * sw.samples - masked[sw.index]
                                                    - counts.sum()),
                           "segmented": [int(c) for c in counts],
                           "sky": skies[sw.index].to_dict(job.wavelengths_nm)})
        labels[sw.index] = None

    report(0.86, "statistics")
    meta = finish.run_meta(
        survey, grid, wavelengths_used,
        {"count": int(wavelengths_used.size),
         "range_nm": [float(wavelengths_used[0]), float(wavelengths_used[-1])],
         "report_band_nm": float(brdf.report_band_nm), "dropped": bands.dropped},
        plan, opt, truth=truth is not None,
        point_cloud={"path": str(cloud.path), "points": int(cloud.count),
                     "points_outside_dsm": int(points_outside),
                     "origin": [float(v) for v in origin], "dsm_cell_m": cell},
        geometry={**rules.to_dict(), **support.to_dict(), "support_checks": checks,
                  "shadow_margin_m": float(opt.shadow_margin_m),
                  "height_step_m": opt.height_step_m, "refine_normals": bool(opt.refine_normals),
                  "normals": opt.normals},
        flights=flights_out, swaths=swaths_out)
    partial = partials.RunPartial(materials=states, confusion=confusion)
    summary = finish.finish_run(meta, partial, writer, opt, scratch=scratch, report=report)
    return summary, partial, meta


def _swath_sky(survey: Survey, job: "_SwathJob", acc: "sky_mod.SkyAccumulator",
               options: "sky_mod.SkyOptions") -> "sky_mod.SkyEstimate":
    """The sky of one swath from its measurement (core/sky.py), or none with the reason.

    ``[radiometry] sky`` left out ("auto"): measured where the swath has enough shadowed pixels,
    else none (said in summary.json). ``sky = "estimate"`` and too few pixels: an InputError.
    """
    n_mat = len(survey.materials)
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
