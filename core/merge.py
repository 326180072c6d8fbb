# SPDX-License-Identifier: GPL-3.0-or-later
"""Campaign merge: one results folder from several runs (``spectral-brdf merge``).

Every results folder keeps its run's reductions in ``state/`` (:mod:`.partials`,
docs/RESULTS.md). :func:`merge_results` loads them, checks that the runs are comparable (the
same BRDF grid, the same bands, the same material names, possibly after a renaming, the same
trimming and table settings), merges them in the order given and writes a complete results
folder with :func:`.finish.finish_run`, the code that ends a run: the merge of the folders of
two sets of swaths equals the run of the survey of both (docs/PIPELINE.md, "Campaign merge").
"""

from __future__ import annotations

import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from . import binning, finish, folders, forecast, partials, validation
from .errors import InputError
from .io.survey import slug as _slug
from .results import (LABELS_DIR, ResultsWriter, check_results_layout, json_ready,
                      report_markdown)

__all__ = ["merge_results", "parse_material_map"]


@dataclass(frozen=True)
class _FinishOptions:
    trim_fraction: float
    forecast_flights: tuple


def parse_material_map(items) -> dict:
    """``["old=new", ...]`` (the CLI's ``--material``) -> ``{"old": "new"}``; InputError for
    an item without ``=`` or with an empty side."""
    out = {}
    for item in items or ():
        old, sep, new = str(item).partition("=")
        old, new = old.strip(), new.strip()
        if not sep or not old or not new:
            raise InputError("--material", f"{item!r} is not OLD=NEW (a material name of a "
                                           "folder and the name to merge it under)")
        if old in out and out[old] != new:
            raise InputError("--material", f"'{old}' is mapped twice ({out[old]}, {new})")
        out[old] = new
    return out


def _difference(a, b) -> str | None:
    return None if a == b else f"{b} (the first folder has {a})"


def _check_compatible(first_dir, first: dict, folder, meta: dict, names: list,
                      first_names: list) -> None:
    """One-line InputError naming ``folder`` and the first difference from the first folder."""
    checks = (
        ("BRDF grid", first["grid"], meta["grid"]),
        ("band count", len(first["wavelengths_nm"]), len(meta["wavelengths_nm"])),
        ("band wavelengths (nm)", first["wavelengths_nm"], meta["wavelengths_nm"]),
        ("materials", sorted(first_names), sorted(names)),
        ("trim fraction", first["trim_fraction"], meta["trim_fraction"]),
        ("min_cell_samples", first["min_cell_samples"], meta["min_cell_samples"]),
        ("report band (nm)", first["report_band_nm"], meta["report_band_nm"]),
        ("forecast flight counts", first["forecast_flights"], meta["forecast_flights"]),
    )
    for what, a, b in checks:
        if a == b:
            continue
        if what == "band wavelengths (nm)":
            k = next(i for i, (x, y) in enumerate(zip(a, b)) if x != y)
            raise InputError(folder, f"cannot be merged with {first_dir}: band {k} is at "
                                     f"{b[k]:g} nm, not {a[k]:g} nm")
        if what == "materials":
            only_b = sorted(set(b) - set(a))
            only_a = sorted(set(a) - set(b))
            raise InputError(folder, f"cannot be merged with {first_dir}: materials differ "
                                     f"(only here: {', '.join(only_b) or 'none'}; only there: "
                                     f"{', '.join(only_a) or 'none'}); map names with "
                                     "--material OLD=NEW")
        raise InputError(folder, f"cannot be merged with {first_dir}: {what} "
                                 f"{_difference(a, b)}")


def _empty_like(template: partials.MaterialPartial, name: str, slug: str, grid, store_dir,
                suns, min_cos_i, with_truth: bool) -> partials.MaterialPartial:
    n_bands = template.acc.n_bands
    part = partials.MaterialPartial(
        name=name, label=template.label, slug=slug,
        acc=binning.BrdfAccumulator(grid, n_bands),
        store=binning.SampleStore(store_dir, n_bands, chunk_rows=template.store.chunk_rows),
        normal_counts=np.zeros(grid.shape, dtype=np.int64),
        angle_acc=binning.BrdfAccumulator(grid, 4),
        discarded={k: 0 for k in template.discarded})
    if suns is not None:
        fc = forecast.ForecastReducer(grid, list(suns))
        fc.suns = [np.array(s, dtype=np.float64) for s in suns]
        fc.min_cos_i = min_cos_i
        part.forecast = fc
    if with_truth:
        part.truth_acc = binning.BrdfAccumulator(grid, n_bands)
        part.normal_err_planar = validation.AngleHistogram(template.normal_err_planar.bin_deg)
        part.normal_err_all = validation.AngleHistogram(template.normal_err_all.bin_deg)
    return part


def _dedupe(items: list) -> list:
    out = []
    for it in items:
        if it not in out:
            out.append(it)
    return out


def merge_results(folders_in, out_dir, *, material_map: dict | None = None,
                  overwrite: bool = False,
                  progress: Callable[[float, str], None] | None = None) -> dict:
    """Merge the results folders ``folders_in`` (in that order) into ``out_dir``.

    Parameters
    ----------
    folders_in : sequence of paths
        At least two results folders with their ``state/`` (runs without ``--lean``, or
        earlier merges).
    out_dir : path
        The merged results folder, written atomically like a run's (it may be one of the
        inputs when ``overwrite``: it is replaced only once the merge is complete).
    material_map : dict, optional
        ``{name in a folder: name to merge it under}`` (the CLI's ``--material OLD=NEW``).
    overwrite : bool
        Replace an existing results folder.
    progress : callable(fraction, message), optional

    Returns
    -------
    dict
        The summary written to ``summary.json``; its ``merge`` key names the folders.

    Raises
    ------
    InputError
        One line naming the folder: not a results folder, no ``state/``, given twice, the
        same run twice, or a difference in grid, bands, materials or table settings.
    """
    report = progress or (lambda f, m: None)
    material_map = dict(material_map or {})
    paths = [Path(os.path.abspath(os.fspath(f))) for f in folders_in]
    if len(paths) < 2:
        raise InputError(paths[0] if paths else "merge", "merge needs at least two results "
                                                         "folders")
    seen: dict = {}
    for p in paths:
        check_results_layout(p, require_state=True)
        key = p.resolve()
        if key in seen:
            raise InputError(p, "is given twice; each run is merged once")
        seen[key] = p
    docs = []
    runs_seen: dict = {}
    for p in paths:  # state.json only: every refusal before any array is read
        doc = partials.read_state(p)
        meta = doc["meta"]
        for run in meta.get("runs") or [meta.get("run_id")]:
            if run in runs_seen:
                raise InputError(p, f"holds run {run}, which {runs_seen[run]} holds too (a "
                                    "copy of the same results?); each run is merged once")
            runs_seen[run] = p
        docs.append(doc)
    all_names = {str(d["name"]) for doc in docs for d in doc["materials"]}
    unknown = sorted(set(material_map) - all_names)
    if unknown:
        raise InputError("--material", f"no folder has a material '{unknown[0]}'")
    names_of = []
    for p, doc in zip(paths, docs):
        names = [material_map.get(str(d["name"]), str(d["name"])) for d in doc["materials"]]
        if len(set(names)) != len(names):
            raise InputError(p, "has two materials of one name after --material")
        names_of.append(names)
    first_dir, first_meta = paths[0], docs[0]["meta"]
    for p, doc, names in zip(paths[1:], docs[1:], names_of[1:]):
        _check_compatible(first_dir, first_meta, p, doc["meta"], names, names_of[0])
    # ResultsWriter refuses the target now; the folder appears only if the block ends normally
    with ResultsWriter(out_dir, overwrite=overwrite) as writer, \
            folders.scratch_folder(writer.path.parent, folders.SAMPLES_PREFIX) as scratch:
        metas = [doc["meta"] for doc in docs]
        # the forecast reducers' suns are the plan's: equal plans, equal suns
        same_plans = all(m.get("forecast_plan") == first_meta.get("forecast_plan")
                         for m in metas) and bool(first_meta.get("forecast_plan"))
        with_truth = all(bool(m.get("truth")) for m in metas)
        state_root = writer.path / partials.STATE_DIR / "materials"
        total = None
        # one folder in memory at a time (its accumulators; the stores stay on disk)
        for k, p in enumerate(paths):
            report(0.02 + 0.73 * k / len(paths), f"{p.name}: merging")
            _, part = partials.load_state(p)
            for m in part.materials:
                m.name = material_map.get(m.name, m.name)
                if not same_plans:
                    m.forecast = None
                if not with_truth:
                    m.drop_truth()
            if total is None:
                grid = finish.meta_grid(first_meta)
                merged = []
                for m in part.materials:
                    slug = _slug(m.name)
                    fc = m.forecast
                    merged.append(_empty_like(
                        m, m.name, slug, grid, state_root / slug / partials.SAMPLES_DIR,
                        fc.suns if fc is not None else None,
                        fc.min_cos_i if fc is not None else None, with_truth))
                total = partials.RunPartial(materials=merged,
                                            confusion=np.zeros_like(part.confusion))
            total.merge(part)
            del part
        loaded = list(zip(paths, metas))
        meta = _merged_meta(loaded, with_truth, same_plans)
        meta["materials"] = [dict(d, name=m.name, slug=m.slug)
                             for d, m in zip(first_meta["materials"], merged)]
        options = _FinishOptions(float(first_meta["trim_fraction"]),
                                 tuple(int(c) for c in first_meta["forecast_flights"]))
        summary = finish.finish_run(meta, total, writer, options, scratch=scratch,
                                    report=lambda f, msg: report(0.75 + (f - 0.86), msg))
        labels = _copy_labels(writer.path, paths)
        total.save(writer.path, meta)
        summary["merge"] = {
            "folders": [str(p) for p in paths],
            "runs": meta["runs"],
            "material_map": material_map,
            "forecast": "merged" if same_plans else
                        "not merged: the folders' forecast plans (the first flight's sun) "
                        "differ, so Table 4 of the merge is undefined",
            "validation": "merged" if with_truth else
                          ("not merged: not every folder has a ground truth"
                           if any(m.get("truth") for m in metas) else "no ground truth"),
            "labels": labels,
        }
        summary["state"] = partials.state_summary(writer.path, meta["run_id"])
        writer.write_summary(summary)
        writer.write_report(report_markdown(summary))
    report(1.0, "merged")
    return json_ready(summary)


def _merged_meta(loaded, with_truth: bool, same_plans: bool) -> dict:
    _, first = loaded[0]
    runs = []
    for _, meta in loaded:
        runs.extend(meta.get("runs") or [meta["run_id"]])
    meta = dict(first)
    meta.update(
        run_id=uuid.uuid4().hex, runs=runs, truth=bool(with_truth),
        forecast_plan=list(first["forecast_plan"]) if same_plans else [],
        flights=_dedupe([f for _, m in loaded for f in m["flights"]]),
        swaths=[s for _, m in loaded for s in m["swaths"]],
        merged_from=[{"folder": str(p), "run_id": m["run_id"], "survey": m["survey"]}
                     for p, m in loaded])
    return meta


def _copy_labels(target: Path, paths) -> dict:
    """Copy every folder's label rasters (hard links where possible); for a swath name in
    several folders the first folder's is kept. Returns ``{file stem: source folder}``."""
    out: dict = {}
    dest = target / LABELS_DIR
    for p in paths:
        src = p / LABELS_DIR
        if not src.is_dir():
            continue
        for f in sorted(src.iterdir()):
            stem = f.name.split(".")[0]
            if stem in out and out[stem] != str(p):
                continue
            out[stem] = str(p)
            dest.mkdir(parents=True, exist_ok=True)
            try:
                os.link(f, dest / f.name)
            except OSError:
                shutil.copyfile(f, dest / f.name)
    return out
