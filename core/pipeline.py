# SPDX-License-Identifier: GPL-3.0-or-later
"""The acquisition pipeline: from a survey to a spectral BRDF per material.

Stages (docs/PIPELINE.md), each in its own module:

1. band subset (:mod:`.bands`);
2. Spectral Angle Mapper segmentation (:mod:`.sam`), label rasters into ``labels/``;
3. a 3-D position (map x, y + the surface height, :mod:`.dsm`) and a kNN-PCA normal
   (:mod:`.normals`) for every labelled pixel;
4. the sun vector (:mod:`.solar`); 5. the view vector (:mod:`.sensor`);
6. validity: cast shadow (:mod:`.shadows`), grazing sun, facing away from the sensor;
7. the local BRDF frame (:mod:`.frames`); 8. BRDF values (:mod:`.radiometry`);
9. binning with mergeable accumulators (:mod:`.binning`);
10. the paper's statistics (:mod:`.statistics`, :mod:`.forecast`) and, for a synthetic
    survey, validation against its ground truth (:mod:`.validation`).

Swaths are streamed by row chunks; peak memory is bounded by the chunk size, the point cloud,
the label rasters (one byte a pixel) and a few float32 scalars per used sample. Per-sample BRDF
spectra go to a disk-backed :class:`.binning.SampleStore` for the trimmed statistics.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from . import bands as bands_mod
from . import binning, dsm, forecast, frames, normals, radiometry, sam, sensor, shadows, solar
from . import statistics, validation
from .brdf_models import model_from_dict
from .errors import InputError
from .io.cube import open_cube
from .io.pointcloud import read_point_cloud
from .io.spectra import read_csv_spectrum, read_envi_library
from .io.survey import Survey, load_survey, slug
from .results import ResultsWriter, report_markdown

# Reasons a segmented sample does not reach the BRDF grid (summary.json `discarded`).
DISCARD_REASONS = ("no_point_cloud", "shadow", "grazing_sun", "facing_away", "outside_grid", "nan")


class Cancelled(Exception):
    """Raised inside :func:`run_survey` when ``cancel()`` returns True; nothing is written."""


@dataclass(frozen=True)
class PipelineOptions:
    """Settings that are not part of the survey (defaults suit real swaths).

    Attributes
    ----------
    rows_per_chunk : int
        Swath rows processed at once (memory ~ rows x samples x bands x 4 bytes).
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
    """

    rows_per_chunk: int = 64
    grazing_limit_deg: float = 85.0
    trim_fraction: float = 0.1
    dsm_cell_m: float | None = None
    forecast_flights: tuple[int, ...] = (1, 2, 4)
    planar_window_px: int = 3


ProgressFn = Callable[[float, str], None]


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
    segmented: int = 0
    discarded: dict = field(default_factory=lambda: {r: 0 for r in DISCARD_REASONS})
    normals: list = field(default_factory=list)  # float32 (n, 3) world normals, for Table 4
    views: list = field(default_factory=list)  # float32 (n, 3) world w_o, for Table 4
    truth_acc: binning.BrdfAccumulator | None = None  # true BRDF of the validated samples
    pair_acc: binning.BrdfAccumulator | None = None  # measured BRDF of the same samples
    normal_err_planar: list = field(default_factory=list)
    normal_err_all: list = field(default_factory=list)

    @property
    def used(self) -> int:
        return int(self.acc.count.sum())


# --------------------------------------------------------------------------------------------
# References


@dataclass(frozen=True)
class _SourceSpectrum:
    wavelengths_nm: np.ndarray
    values: np.ndarray
    fwhm_nm: np.ndarray | None


def _reference_sources(survey: Survey, cubes: dict) -> list[_SourceSpectrum]:
    """Each material's reference spectrum on its own wavelengths (before resampling)."""
    out = []
    libraries: dict = {}
    for m in survey.materials:
        ref = m.reference
        where = f"{survey.path}: material '{m.name}'"
        if ref.kind == "library":
            lib = libraries.get(ref.library)
            if lib is None:
                lib = libraries[ref.library] = read_envi_library(ref.library)
            spec = lib.get(ref.spectrum)
            out.append(_SourceSpectrum(np.asarray(spec.wavelengths_nm, float),
                                       np.asarray(spec.reflectance, float),
                                       None if lib.fwhm_nm is None else np.asarray(lib.fwhm_nm)))
        elif ref.kind == "csv":
            spec = read_csv_spectrum(ref.csv)
            out.append(_SourceSpectrum(np.asarray(spec.wavelengths_nm, float),
                                       np.asarray(spec.reflectance, float), None))
        else:
            cube = cubes[ref.swath]
            values = sam.reference_from_pixels(cube, ref.row, ref.col, ref.radius_px,
                                               source=f"{where}: reference")
            if cube.wavelengths_nm is None:
                raise InputError(cube.path, "has no 'wavelength' list; a swath reference needs one")
            out.append(_SourceSpectrum(np.asarray(cube.wavelengths_nm, float),
                                       np.asarray(values, float), cube.fwhm_nm))
    return out


def _references_on_bands(survey: Survey, sources, wl_nm, fwhm_nm) -> np.ndarray:
    refs = np.empty((len(sources), wl_nm.size), dtype=np.float64)
    for i, (m, s) in enumerate(zip(survey.materials, sources)):
        same = s.wavelengths_nm.shape == wl_nm.shape and np.allclose(s.wavelengths_nm, wl_nm)
        if same:
            refs[i] = s.values
            continue
        refs[i] = bands_mod.resample_spectrum(
            s.wavelengths_nm, s.values, wl_nm, fwhm_nm,
            source=f"{survey.path}: material '{m.name}': reference")
    return refs


# --------------------------------------------------------------------------------------------
# Ground truth of a synthetic survey


@dataclass
class _Truth:
    models: dict  # label -> BrdfModel
    swaths: dict  # swath name -> dict of paths

    @classmethod
    def load(cls, path: Path) -> "_Truth":
        try:
            doc = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise InputError(path, f"cannot read the ground truth: {exc}") from None
        base = Path(path).parent
        models = {int(m["label"]): model_from_dict(m["model"], source=str(path))
                  for m in doc.get("materials", [])}
        swaths = {s["name"]: {k: base / v for k, v in s.items() if k in ("labels", "normals", "geometry")}
                  for s in doc.get("swaths", [])}
        return cls(models=models, swaths=swaths)

    def rasters(self, swath_name: str):
        entry = self.swaths.get(swath_name)
        if entry is None:
            return None
        labels = open_cube(entry["labels"]).read_all()[..., 0]
        n_true = open_cube(entry["normals"]).read_all()
        geom = open_cube(entry["geometry"]).read_all()
        return np.nan_to_num(labels).astype(np.int64), n_true, geom


def _planar_mask(n_true: np.ndarray, half: int, tol_deg: float = 0.5) -> np.ndarray:
    """Pixels whose true normal is the same (within tol) over a (2 half + 1)^2 window."""
    cos_tol = math.cos(math.radians(tol_deg))
    rows, cols, _ = n_true.shape
    ok = np.isfinite(n_true).all(axis=2)
    pad = np.pad(n_true, ((half, half), (half, half), (0, 0)), mode="edge")
    for dr in range(-half, half + 1):
        for dc in range(-half, half + 1):
            if dr == 0 and dc == 0:
                continue
            shifted = pad[half + dr:half + dr + rows, half + dc:half + dc + cols]
            ok &= np.einsum("ijk,ijk->ij", shifted, n_true) >= cos_tol
    return ok


def _local_vectors(theta_i_deg, theta_o_deg, phi_o_deg):
    ti, to, po = (np.radians(np.asarray(a, dtype=np.float64)) for a in (theta_i_deg, theta_o_deg, phi_o_deg))
    w_i = np.stack([np.sin(ti), np.zeros_like(ti), np.cos(ti)], axis=1)
    w_o = np.stack([np.sin(to) * np.cos(po), np.sin(to) * np.sin(po), np.cos(to)], axis=1)
    n = np.zeros_like(w_i)
    n[:, 2] = 1.0
    return w_i, w_o, n


# --------------------------------------------------------------------------------------------
# The run


def _sun_angles(flight, survey_path) -> tuple[float, float]:
    sun = flight.sun
    if sun.has_angles:
        el, az = float(sun.elevation_deg), float(sun.azimuth_deg)
    else:
        el, az = solar.solar_position(sun.time_utc, sun.latitude_deg, sun.longitude_deg,
                                      elevation_m=sun.site_elevation_m)
        el, az = float(el), float(az)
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


def swath_bands(survey: Survey, swath, cube) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Stage 1: the band indices a swath contributes (band range, bad bands), their
    wavelengths and FWHM (nm)."""
    where = f"{survey.path}: swath '{swath.name}'"
    band_idx = bands_mod.band_subset(cube.wavelengths_nm, survey.brdf.band_range_nm,
                                     _bad_bands(cube, survey.brdf.bad_bands),
                                     source=f"{where}: brdf.band_range_nm")
    wl = np.asarray(cube.wavelengths_nm, float)[band_idx]
    fwhm = None if cube.fwhm_nm is None else np.asarray(cube.fwhm_nm, float)[band_idx]
    return band_idx, wl, fwhm


def segment_swath(survey: Survey, swath, cube, sources=None, *, rows_per_chunk: int = 64,
                  progress=None):
    """Stage 2 for one swath: SAM labels against the survey's materials.

    Returns ``(SamResult, band_idx, wavelengths_nm)``; ``sources`` are the reference spectra
    (computed from the survey when None).
    """
    if sources is None:
        sources = _reference_sources(survey, {s.name: open_cube(s.path) for s in survey.swaths})
    band_idx, wl, fwhm = swath_bands(survey, swath, cube)
    refs = _references_on_bands(survey, sources, wl, fwhm)
    seg = sam.classify(cube, refs, [m.threshold_rad for m in survey.materials], bands=band_idx,
                       rows_per_chunk=rows_per_chunk, source=f"{survey.path}: swath '{swath.name}'",
                       material_names=[m.name for m in survey.materials], progress=progress)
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
    sources = _reference_sources(survey, cubes)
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
                                        rows_per_chunk=rows_per_chunk, progress=step)[0]
        done += cube.lines
    return out


def run_survey(survey: Survey | str | Path, out_dir, *, overwrite: bool = False,
               progress: ProgressFn | None = None, cancel: Callable[[], bool] | None = None,
               options: PipelineOptions = PipelineOptions(), log=None) -> dict:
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
    scratch = Path(tempfile.mkdtemp(prefix=".spectral-brdf-samples-", dir=writer.path.parent))
    try:
        summary = _run(survey, writer, scratch, options, report, say)
        summary["timing_s"] = round(time.perf_counter() - t_start, 3)
        writer.write_summary(summary)
        writer.write_report(report_markdown(summary))
        writer.commit()
    except BaseException:
        writer.abort()
        raise
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return summary


def _run(survey: Survey, writer: ResultsWriter, scratch: Path, opt: PipelineOptions, report,
         say) -> dict:
    brdf = survey.brdf
    report(0.0, "reading the point cloud")
    cloud = read_point_cloud(survey.point_cloud.path, origin="auto")
    origin = np.asarray(cloud.origin, dtype=np.float64)
    if cloud.count < brdf.knn:
        raise InputError(cloud.path, f"has {cloud.count} points, fewer than knn = {brdf.knn}")
    report(0.02, "indexing the point cloud")
    index = normals.build_neighbour_index(cloud.xyz)
    cloud_lo, cloud_hi = cloud.xyz.min(axis=0), cloud.xyz.max(axis=0)

    cubes = {s.name: open_cube(s.path) for s in survey.swaths}
    for s in survey.swaths:
        _check_cube(s, cubes[s.name])
    first = cubes[survey.swaths[0].name]
    gsd = min(abs(v) for v in first.transform.pixel_size_m)
    spacing = math.sqrt(max((cloud_hi[0] - cloud_lo[0]) * (cloud_hi[1] - cloud_lo[1]), 1e-6)
                        / cloud.count)
    cell = opt.dsm_cell_m or float(min(max(2.0 * spacing, 0.05), max(gsd, 0.05)))
    report(0.04, "building the surface model")
    dsm_grid, dsm_transform = dsm.rasterize_dsm(cloud.xyz, cell)

    sources = _reference_sources(survey, cubes)
    truth = _Truth.load(survey.truth.path) if survey.truth is not None else None

    grid = binning.BinGrid(tuple(brdf.theta_i_edges_deg), brdf.theta_o_bins, brdf.phi_o_bins)
    cos_grazing = math.cos(math.radians(opt.grazing_limit_deg))
    states: list[_MaterialState] | None = None
    wavelengths_used = None
    seg_true, seg_pred = [], []
    flights_out = []
    swaths_out = []
    n_total_rows = sum(c.lines for c in cubes.values())
    rows_done = 0

    for flight in survey.flights:
        el, az = _sun_angles(flight, survey.path)
        w_i = solar.sun_vector(el, az)
        cos_sun = float(w_i[2])
        flights_out.append({"name": flight.name, "sun_elevation_deg": el, "sun_azimuth_deg": az,
                            "sun_vector_enu": [float(v) for v in w_i]})
        for swath in flight.swaths:
            cube = cubes[swath.name]
            where = f"{survey.path}: swath '{swath.name}'"
            base = rows_done / n_total_rows
            share = cube.lines / n_total_rows
            report(0.05 + 0.8 * base, f"{swath.name}: segmenting")
            seg, band_idx, wl = segment_swath(
                survey, swath, cube, sources, rows_per_chunk=opt.rows_per_chunk,
                progress=lambda r, n: report(0.05 + 0.8 * (base + 0.3 * share * r / n),
                                             f"{swath.name}: segmenting"))
            if wavelengths_used is None:
                wavelengths_used = wl
                states = _new_states(survey, grid, wl.size, scratch, truth is not None)
            elif wl.shape != wavelengths_used.shape or not np.allclose(wl, wavelengths_used, atol=0.5):
                raise InputError(cube.path, "its bands differ from the first swath's; all swaths "
                                 "of a survey must share the sensor's bands")
            # A swath that misses the cloud is a user error; a partial overlap is normal (the
            # samples outside are discarded as "no_point_cloud").
            dsm.check_footprint_overlap(cube.path, cube.transform, (cube.lines, cube.samples),
                                        (cloud_lo[0] + origin[0], cloud_lo[1] + origin[1],
                                         cloud_hi[0] + origin[0], cloud_hi[1] + origin[1]),
                                        min_fraction=0.05)
            writer.write_label_raster(swath.name, seg.labels, transform=cube.transform,
                                      class_names=[m.name for m in survey.materials],
                                      class_colors=[m.display_color for m in survey.materials]
                                      if all(m.display_color for m in survey.materials) else None)
            for st, c in zip(states, seg.counts):
                st.segmented += int(c)

            truth_r = truth.rasters(swath.name) if truth is not None else None
            planar = None
            if truth_r is not None:
                t_labels, t_normals, t_geom = truth_r
                sunlit = t_geom[..., 5] > 0.5
                seg_true.append(t_labels[sunlit])
                seg_pred.append(seg.labels[sunlit].astype(np.int64))
                planar = _planar_mask(t_normals, opt.planar_window_px)

            sensor_spec = swath.sensor
            trajectory = None
            if hasattr(sensor_spec, "path"):
                trajectory = sensor.read_trajectory_csv(sensor_spec.path, n_rows=cube.lines) - origin

            for row0, block in cube.iter_row_chunks(opt.rows_per_chunk, bands=band_idx):
                rows = block.shape[0]
                lab = seg.labels[row0:row0 + rows]
                rr, cc = np.nonzero(lab)
                if rr.size:
                    _process_chunk(
                        states, rr, cc, row0, lab[rr, cc].astype(np.int64), block[rr, cc], cube,
                        origin, index, dsm_grid, dsm_transform, w_i, cos_sun, cos_grazing,
                        sensor_spec, trajectory, grid, brdf.knn, truth, truth_r, planar,
                        band_idx, where)
                report(0.05 + 0.8 * (base + share * (0.3 + 0.7 * (row0 + rows) / cube.lines)),
                       f"{swath.name}: BRDF samples")
            rows_done += cube.lines
            swaths_out.append({"name": swath.name, "flight": flight.name, "lines": cube.lines,
                               "samples": cube.samples, "bands_used": int(band_idx.size),
                               "masked_pixels": int(seg.n_masked),
                               "unlabelled_pixels": int(seg.n_unlabelled),
                               "segmented": [int(c) for c in seg.counts]})

    report(0.86, "statistics")
    materials_out = []
    for st in states:
        materials_out.append(_finish_material(st, survey, grid, wavelengths_used, writer, opt,
                                              flights=survey.flights, truth=truth))
        report(0.86 + 0.12 * len(materials_out) / len(states), f"{st.name}: written")

    summary = {
        "survey": {"name": survey.name, "path": str(survey.path), "crs": survey.crs},
        "grid": {"theta_i_edges_deg": [float(e) for e in grid.theta_i_edges_deg],
                 "theta_o_bins": grid.theta_o_bins, "phi_o_bins": grid.phi_o_bins},
        "bands": {"count": int(wavelengths_used.size),
                  "range_nm": [float(wavelengths_used[0]), float(wavelengths_used[-1])],
                  "report_band_nm": float(brdf.report_band_nm)},
        "point_cloud": {"path": str(cloud.path), "points": int(cloud.count),
                        "origin": [float(v) for v in origin], "dsm_cell_m": cell},
        "flights": flights_out,
        "swaths": swaths_out,
        "materials": materials_out,
    }
    if truth is not None:
        summary["validation"] = _overall_validation(states, seg_true, seg_pred, survey, grid, brdf)
    return summary


def _bad_bands(cube, survey_bad) -> np.ndarray | None:
    bad = np.zeros(cube.bands, dtype=bool)
    if cube.bad_bands is not None:
        bad |= np.asarray(cube.bad_bands, dtype=bool)
    for b in survey_bad:
        if not 0 <= int(b) < cube.bands:
            raise InputError(cube.path, f"bad band index {b} is outside 0-{cube.bands - 1}")
        bad[int(b)] = True
    return bad


def _new_states(survey, grid, n_bands, scratch, with_truth) -> list[_MaterialState]:
    out = []
    for m in survey.materials:
        out.append(_MaterialState(
            name=m.name, label=m.label, slug=m.slug,
            acc=binning.BrdfAccumulator(grid, n_bands),
            store=binning.SampleStore(scratch / m.slug, n_bands),
            normal_counts=np.zeros(grid.shape, dtype=np.int64),
            truth_acc=binning.BrdfAccumulator(grid, n_bands) if with_truth else None,
            pair_acc=binning.BrdfAccumulator(grid, n_bands) if with_truth else None))
    return out


def _process_chunk(states, rr, cc, row0, labels, reflectance, cube, origin, index, dsm_grid,
                   dsm_transform, w_i, cos_sun, cos_grazing, sensor_spec, trajectory, grid, knn,
                   truth, truth_r, planar, band_idx, where) -> None:
    """Geometry, validity, local angles, BRDF values and binning for one chunk's samples."""
    rows_abs = rr + row0
    x, y = cube.transform.pixel_to_map(cc + 0.5, rows_abs + 0.5)
    xy = np.column_stack([x - origin[0], y - origin[1]])
    z = dsm.sample_heights(dsm_grid, xy, dsm_transform)
    pos = np.column_stack([xy, z])
    n_samples = rr.size
    reason = np.full(n_samples, -1, dtype=np.int64)  # -1 = used

    def mark(mask, name):
        sel = (reason < 0) & mask
        reason[sel] = DISCARD_REASONS.index(name)

    has_geom = np.isfinite(z)
    mark(~has_geom, "no_point_cloud")
    n = np.full((n_samples, 3), np.nan, dtype=np.float64)
    if has_geom.any():
        n[has_geom] = normals.estimate_normals(index, pos[has_geom], k=knn)
    mark(~np.isfinite(n).all(axis=1), "no_point_cloud")
    ok = reason < 0
    shadow = np.zeros(n_samples, dtype=bool)
    if ok.any():
        shadow[ok] = shadows.cast_shadow_mask(dsm_grid, dsm_transform, w_i, pos[ok])
    mark(shadow, "shadow")
    cos_i = n @ w_i
    mark(~(cos_i >= cos_grazing), "grazing_sun")

    w_o = np.full((n_samples, 3), np.nan)
    ok = reason < 0
    if ok.any():
        if trajectory is not None:
            w_o[ok] = sensor.view_vectors_trajectory(pos[ok], rows_abs[ok], trajectory,
                                                     source=where, check=False)
        else:
            start = np.asarray(sensor_spec.line_start_xy, float) - origin[:2]
            end = np.asarray(sensor_spec.line_end_xy, float) - origin[:2]
            w_o[ok] = sensor.view_vectors_flight_line(pos[ok], start, end,
                                                      sensor_spec.altitude_m - origin[2],
                                                      source=where, check=False)
    cos_o = np.einsum("ij,ij->i", n, w_o)
    mark(~(cos_o > 0), "facing_away")

    ok = reason < 0
    ti = np.full(n_samples, np.nan)
    to = np.full(n_samples, np.nan)
    po = np.full(n_samples, np.nan)
    if ok.any():
        ti[ok], to[ok], po[ok] = frames.local_angles(np.broadcast_to(w_i, (int(ok.sum()), 3)),
                                                     w_o[ok], n[ok])
    cell = np.full(n_samples, -1, dtype=np.int64)
    cell[ok] = grid.cell_index(ti[ok], to[ok], po[ok])
    mark(cell < 0, "outside_grid")
    f = np.full(reflectance.shape, np.nan, dtype=np.float32)
    ok = reason < 0
    if ok.any():
        f[ok] = radiometry.brdf_from_reflectance(reflectance[ok], cos_sun, cos_i[ok])
    mark(~np.isfinite(f).all(axis=1), "nan")
    used = reason < 0

    for st in states:
        mine = labels == st.label
        if not mine.any():
            continue
        for k, name in enumerate(DISCARD_REASONS):
            st.discarded[name] += int(np.count_nonzero(mine & (reason == k)))
        sel = mine & used
        if not sel.any():
            continue
        st.acc.add(cell[sel], f[sel])
        st.store.append(cell[sel], f[sel])
        st.normal_counts += statistics.normal_counts(ti[sel], n[sel], grid)
        st.normals.append(n[sel].astype(np.float32))
        st.views.append(w_o[sel].astype(np.float32))
        if truth_r is not None:
            _truth_for_samples(st, truth, truth_r, planar, rows_abs[sel], cc[sel], n[sel],
                               cell[sel], f[sel], band_idx)


def _truth_for_samples(st, truth, truth_r, planar, rows, cols, n_est, cell, f_meas,
                       band_idx) -> None:
    t_labels, t_normals, t_geom = truth_r
    n_true = t_normals[rows, cols].astype(np.float64)
    err = validation.angle_errors_deg(n_est, n_true)
    st.normal_err_all.append(err.astype(np.float32))
    st.normal_err_planar.append(err[planar[rows, cols]].astype(np.float32))
    # The true BRDF of each sample: the model of its *true* material at its true local
    # geometry (the generator's angles, computed from the analytic scene). Samples whose true
    # material is not a listed one have no truth and are left out of both accumulators, so the
    # comparison is over the same samples.
    g = t_geom[rows, cols]
    true_label = t_labels[rows, cols]
    for label in np.unique(true_label):
        model = truth.models.get(int(label))
        if model is None:
            continue
        sel = true_label == label
        w_i, w_o, z = _local_vectors(g[sel, 2], g[sel, 3], g[sel, 4])
        f_true = model.evaluate(w_i, w_o, z)
        if f_true.shape[1] != band_idx.size:
            f_true = f_true[:, band_idx]
        st.truth_acc.add(cell[sel], f_true.astype(np.float64))
        st.pair_acc.add(cell[sel], f_meas[sel])


def _finish_material(st: _MaterialState, survey, grid, wl, writer, opt, flights, truth) -> dict:
    brdf = survey.brdf
    st.store.flush()
    count = st.acc.count
    mean = st.acc.mean().astype(np.float32)
    std = st.acc.std().astype(np.float32)
    t_count, t_mean, t_std = binning.trimmed_stats(st.store, grid, trim_fraction=opt.trim_fraction)
    writer.write_material_brdf(
        st.slug, wl, grid.theta_i_edges_deg, grid.theta_o_edges_deg, grid.phi_o_edges_deg,
        count, mean, std, trimmed_mean=t_mean, trimmed_std=t_std, trimmed_count=t_count,
        trim_fraction=opt.trim_fraction, material_name=st.name)
    writer.write_material_figures(st.slug, count, mean, wl, grid.theta_i_edges_deg,
                                  report_band_nm=brdf.report_band_nm, material_name=st.name)
    samples = {"segmented": st.segmented, "used": st.used, "discarded": dict(st.discarded)}
    ms = statistics.material_summary(st.acc, trimmed=(t_count, t_mean, t_std),
                                     normal_cell_counts=st.normal_counts, samples=samples,
                                     min_samples=brdf.min_cell_samples)
    fc = None
    if st.normals:
        n_all = np.concatenate(st.normals)
        wo_all = np.concatenate(st.views)
        plan = forecast.plan_flights_for_sun(flights[0].sun, n_flights=max(opt.forecast_flights))
        fc = forecast.forecast_occupation(n_all, wo_all, plan, grid,
                                          flight_counts=opt.forecast_flights)
    entry = {"id": st.label, "name": st.name, "slug": st.slug}
    entry.update(statistics.results_fields(ms, fc))
    entry.setdefault("forecast_coverage_pct", {str(c): None for c in opt.forecast_flights})
    if fc is not None:
        entry["forecast_flights"] = [f.to_dict() if hasattr(f, "to_dict") else f
                                     for f in forecast.plan_flights_for_sun(
                                         flights[0].sun, n_flights=max(opt.forecast_flights))]
    if truth is not None:
        entry["validation"] = _material_validation(st, brdf)
    return entry


def _material_validation(st: _MaterialState, brdf) -> dict:
    out = {}
    planar = np.concatenate(st.normal_err_planar) if st.normal_err_planar else np.zeros(0)
    every = np.concatenate(st.normal_err_all) if st.normal_err_all else np.zeros(0)
    out["normals"] = validation.summary_deg(planar)
    out["normals"]["all_samples"] = validation.summary_deg(every)
    if st.truth_acc is not None:
        out["brdf"] = validation.brdf_errors(st.pair_acc.mean(), st.truth_acc.mean(),
                                             st.truth_acc.count, min_samples=brdf.min_cell_samples)
    return out


def _overall_validation(states, seg_true, seg_pred, survey, grid, brdf) -> dict:
    t = np.concatenate(seg_true) if seg_true else np.zeros(0, np.int64)
    p = np.concatenate(seg_pred) if seg_pred else np.zeros(0, np.int64)
    labels = list(range(len(survey.materials) + 1))
    seg = validation.segmentation_scores(t, p, labels=labels)
    per_class = seg.get("per_class", {})
    planar = [e for st in states for e in st.normal_err_planar]
    every = [e for st in states for e in st.normal_err_all]
    normals_v = validation.summary_deg(np.concatenate(planar) if planar else np.zeros(0))
    normals_v["all_samples"] = validation.summary_deg(np.concatenate(every) if every else np.zeros(0))
    means, truths, counts = [], [], []
    for st in states:
        if st.truth_acc is None:
            continue
        means.append(st.pair_acc.mean())
        truths.append(st.truth_acc.mean())
        counts.append(st.truth_acc.count)
    brdf_v = validation.brdf_errors(np.concatenate([m.reshape(-1, m.shape[-1]) for m in means]),
                                    np.concatenate([m.reshape(-1, m.shape[-1]) for m in truths]),
                                    np.concatenate([c.reshape(-1) for c in counts]),
                                    min_samples=brdf.min_cell_samples) if means else None
    return {"segmentation": {"overall_accuracy": seg["overall_accuracy"], "kappa": seg["kappa"],
                             "mask": "truth sunlit pixels", "pixels": int(t.size),
                             "per_class": per_class},
            "normals": normals_v, "brdf": brdf_v}


# --------------------------------------------------------------------------------------------
# Command line


def print_tables(summary: dict, stream=None) -> None:
    """Print Tables 1-5 and the validation (the command line's view of the summary)."""
    stream = stream or sys.stdout
    print(report_markdown(summary), file=stream)


def run_survey_cli(survey_path, out, overwrite: bool = False) -> int:
    """``spectral-brdf run``: run, print the tables, return the exit status."""
    def progress(fraction, message, _last=[-1.0]):
        if fraction - _last[0] >= 0.1 or fraction >= 1.0:
            _last[0] = fraction
            print(f"[{fraction * 100:5.1f} %] {message}", file=sys.stderr)

    summary = run_survey(survey_path, out, overwrite=overwrite, progress=progress)
    print_tables(summary)
    print(f"results written to {Path(out).resolve()}")
    return 0
