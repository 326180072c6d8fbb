# SPDX-License-Identifier: GPL-3.0-or-later
"""The end of a run: from the reductions (:class:`.partials.RunPartial`) to the results folder.

:func:`finish_run` computes every material's statistics (Tables 1-5, the trimmed statistics
from the sample store, the forecast), writes ``materials/<slug>/`` and assembles the summary.
What it needs besides the reductions is a JSON-able description of the run, the *meta*
(:func:`run_meta`): the survey, grid, bands, options, forecast plan, materials and the
summary's parts that no reduction holds (point cloud, geometry, flights, swaths). A pipeline
run (:func:`.pipeline.run_survey`) and a merge of results folders (:func:`.merge.merge_results`)
both end here, so a merge's folder is computed by the same code as a run's.
"""

from __future__ import annotations

import shutil
import tempfile
import uuid
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from . import binning, forecast, statistics
from . import truth as truth_mod
from .partials import RunPartial

__all__ = ["META_FORMAT", "run_meta", "finish_run", "meta_grid", "mean_angles_deg"]

META_FORMAT = 1


def run_meta(survey, grid: binning.BinGrid, wavelengths_nm, bands_part: dict, plan, options,
             *, truth: bool, point_cloud: dict, geometry: dict, flights: list,
             swaths: list) -> dict:
    """The JSON-able description of a run that :func:`finish_run` needs besides its partial.

    ``geometry`` is the summary's ``geometry`` part without ``normals_refined`` (a reduction).
    The values are kept as given (numpy scalars, NaN); :meth:`.partials.RunPartial.save`
    stores them with :func:`.results.json_ready`, as summary.json does.
    """
    return {
        "format": META_FORMAT,
        "run_id": uuid.uuid4().hex,
        "survey": {"name": survey.name, "path": str(survey.path), "crs": survey.crs},
        "grid": {"theta_i_edges_deg": [float(e) for e in grid.theta_i_edges_deg],
                 "theta_o_bins": grid.theta_o_bins, "phi_o_bins": grid.phi_o_bins},
        "wavelengths_nm": [float(w) for w in np.asarray(wavelengths_nm)],
        "bands": bands_part,
        "report_band_nm": float(survey.brdf.report_band_nm),
        "min_cell_samples": int(survey.brdf.min_cell_samples),
        "trim_fraction": float(options.trim_fraction),
        "forecast_flights": [int(c) for c in options.forecast_flights],
        "forecast_plan": [f.to_dict() if hasattr(f, "to_dict") else
                          {"sun_vector": [float(v) for v in f]} for f in plan],
        "materials": [{"name": m.name, "label": int(m.label), "slug": m.slug,
                       "color": None if not m.display_color else
                       [float(c) for c in m.display_color]} for m in survey.materials],
        "truth": bool(truth),
        "point_cloud": point_cloud,
        "geometry": geometry,
        "flights": flights,
        "swaths": swaths,
    }


def meta_grid(meta: dict) -> binning.BinGrid:
    g = meta["grid"]
    return binning.BinGrid(tuple(float(e) for e in g["theta_i_edges_deg"]), int(g["theta_o_bins"]),
                           int(g["phi_o_bins"]))


def mean_angles_deg(angle_acc: binning.BrdfAccumulator) -> dict:
    """brdf.npz's mean-angle layers from the angle accumulator (theta_i, theta_o, cos, sin)."""
    m = angle_acc.mean()
    return {"theta_i_mean_deg": m[..., 0], "theta_o_mean_deg": m[..., 1],
            "phi_o_mean_deg": np.degrees(np.arctan2(m[..., 3], m[..., 2])) % 360.0}


def _finish_material(st, meta: dict, grid, wl, writer, options, plan_suns, scratch: Path) -> dict:
    brdf = SimpleNamespace(min_cell_samples=int(meta["min_cell_samples"]))
    st.store.flush()
    count = st.acc.count
    mean = st.acc.mean().astype(np.float32)
    std = st.acc.std().astype(np.float32)
    work = scratch / f"{st.slug}.trim"
    try:
        t_count, t_mean, t_std = binning.trimmed_stats_bounded(
            st.store, grid, work, trim_fraction=options.trim_fraction)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    writer.write_material_brdf(
        st.slug, wl, grid.theta_i_edges_deg, grid.theta_o_edges_deg, grid.phi_o_edges_deg,
        count, mean, std, trimmed_mean=t_mean, trimmed_std=t_std, trimmed_count=t_count,
        trim_fraction=options.trim_fraction, material_name=st.name,
        mean_angles_deg=mean_angles_deg(st.angle_acc))
    writer.write_material_figures(st.slug, count, mean, wl, grid.theta_i_edges_deg,
                                  report_band_nm=float(meta["report_band_nm"]),
                                  material_name=st.name)
    samples = {"segmented": st.segmented, "used": st.used, "discarded": dict(st.discarded)}
    ms = statistics.material_summary(st.acc, trimmed=(t_count, t_mean, t_std),
                                     normal_cell_counts=st.normal_counts, samples=samples,
                                     min_samples=brdf.min_cell_samples)
    fc = None
    if st.used and st.forecast is not None:
        n_kept, wo_kept = st.forecast.samples()
        fc = forecast.forecast_occupation(n_kept, wo_kept, plan_suns, grid,
                                          flight_counts=options.forecast_flights)
    entry = {"id": st.label, "name": st.name, "slug": st.slug}
    entry.update(statistics.results_fields(ms, fc))
    entry.setdefault("forecast_coverage_pct", {str(c): None for c in options.forecast_flights})
    entry["samples_refined"] = int(st.refined)
    if fc is not None:
        entry["forecast_flights"] = list(meta["forecast_plan"])
    if st.has_truth and meta.get("truth"):
        entry["validation"] = truth_mod.material_validation(st, brdf)
    return entry


def finish_run(meta: dict, partial: RunPartial, writer, options, *, scratch=None,
               report=None) -> dict:
    """Write every material's results into ``writer`` and return the summary.

    Parameters
    ----------
    meta : dict
        :func:`run_meta` (or a merge's).
    partial : RunPartial
        The run's reductions; each material's store is read for the trimmed statistics.
    writer : ResultsWriter
        Open; ``materials/<slug>/`` are written (the summary is the caller's to write).
    options
        Anything with ``trim_fraction`` and ``forecast_flights`` (a ``PipelineOptions``).
    scratch : path, optional
        Folder for the trimming's work files (removed after each material); default a
        temporary folder beside the writer's.
    report : callable(fraction, message), optional
        Called after each material with fractions 0.86-0.98 (the run's progress scale).
    """
    grid = meta_grid(meta)
    wl = np.asarray(meta["wavelengths_nm"], dtype=np.float64)
    plan_suns = [np.asarray(f["sun_vector"], dtype=np.float64) for f in meta["forecast_plan"]]
    own_scratch = scratch is None
    scratch = Path(tempfile.mkdtemp(prefix=".spectral-brdf-finish-", dir=writer.path.parent)
                   if own_scratch else scratch)
    states = partial.materials
    try:
        materials_out = []
        for st in states:
            materials_out.append(_finish_material(st, meta, grid, wl, writer, options,
                                                  plan_suns, scratch))
            if report is not None:
                report(0.86 + 0.12 * len(materials_out) / len(states), f"{st.name}: written")
    finally:
        if own_scratch:
            shutil.rmtree(scratch, ignore_errors=True)
    summary = {
        "survey": dict(meta["survey"]),
        "grid": dict(meta["grid"]),
        "bands": dict(meta["bands"]),
        "point_cloud": dict(meta["point_cloud"]),
        "geometry": {**meta["geometry"],
                     "normals_refined": int(sum(st.refined for st in states))},
        "flights": list(meta["flights"]),
        "swaths": list(meta["swaths"]),
        "materials": materials_out,
    }
    if meta.get("truth") and partial.has_truth:
        survey = SimpleNamespace(materials=meta["materials"])
        brdf = SimpleNamespace(min_cell_samples=int(meta["min_cell_samples"]))
        summary["validation"] = truth_mod.overall_validation(states, partial.confusion, survey,
                                                             brdf)
    return summary
