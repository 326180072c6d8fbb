# SPDX-License-Identifier: GPL-3.0-or-later
"""The mergeable reductions of a pipeline run (docs/PIPELINE.md, "Campaign merge").

A run reduces every sample on the fly into one :class:`MaterialPartial` per material (BRDF and
angle accumulators, normal-cell counts, the forecast's deciding samples, the normal-error
histograms and truth accumulators of a synthetic survey, the discard counts, and the
disk-backed sample store of the trimmed statistics) plus the confusion matrix of the
segmentation: a :class:`RunPartial`. Everything :func:`.finish.finish_run` computes the results
folder from is in it, and two partials merge *exactly*: the merge of the partials of two sets
of samples is the partial of their union, taken in order (counts add as integers, means and
squared deviations combine by Chan's formulas, the stores concatenate their chunks, the
forecast re-bins the other side's deciding samples, histograms add).

``run_survey`` saves the run's partial in ``DIR/state/`` (docs/RESULTS.md, "state/") so that
every results folder can be merged with another (:mod:`.merge`).
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import binning, forecast, validation
from .errors import InputError
from .io.atomic import replace_atomically

__all__ = ["DISCARD_REASONS", "MaterialPartial", "RunPartial", "new_material_partials",
           "STATE_DIR", "STATE_FORMAT", "save_state", "load_state", "state_size_bytes"]

# Reasons a segmented sample does not reach the BRDF grid (summary.json `discarded`), in the
# order they are tested: each sample is counted under the first one it fails.
DISCARD_REASONS = ("no_point_cloud", "shadow", "height_step", "rough_geometry", "grazing_sun",
                   "facing_away", "outside_grid", "nan")

STATE_DIR = "state"
STATE_FORMAT = "spectral-brdf-state-1"
STATE_JSON = "state.json"
REDUCTIONS_NPZ = "reductions.npz"
SAMPLES_DIR = "samples"
# the optional accumulators of a material, in the npz under "<name>.count" etc.
_OPTIONAL_ACCS = ("truth_acc", "untrue_acc", "naive_acc", "naive_untrue_acc")
_HISTOGRAMS = ("normal_err_planar", "normal_err_all")


@dataclass
class MaterialPartial:
    """Every reduction of one material's samples (the pipeline's per-material state)."""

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

    @property
    def has_truth(self) -> bool:
        return self.truth_acc is not None

    def merge(self, other: "MaterialPartial") -> "MaterialPartial":
        """Fold ``other`` (samples taken after this one's) into this partial, in place.

        Exact: the result is the partial of both sets of samples in order. The truth's
        reductions are kept only if both sides have them (a validation over part of the
        samples would not pair); a missing naive (no sky correction) accumulator counts as
        empty, as in a run whose swath had no sky measured. Raises ValueError when the grids,
        band counts or forecast plans differ (:mod:`.merge` checks them first, in one line).
        """
        if other.acc.grid != self.acc.grid or other.acc.n_bands != self.acc.n_bands:
            raise ValueError(f"material '{self.name}': grids or band counts differ")
        self.acc.merge(other.acc)
        if self.angle_acc is not None and other.angle_acc is not None:
            self.angle_acc.merge(other.angle_acc)
        self.normal_counts = self.normal_counts + other.normal_counts
        self.segmented += int(other.segmented)
        self.refined += int(other.refined)
        for k in set(self.discarded) | set(other.discarded):
            self.discarded[k] = int(self.discarded.get(k, 0)) + int(other.discarded.get(k, 0))
        if self.forecast is not None and other.forecast is not None:
            if not same_plan(self.forecast, other.forecast):
                raise ValueError(f"material '{self.name}': the forecast plans differ")
            merge_forecast(self.forecast, other.forecast)
        if self.has_truth and other.has_truth:
            self.truth_acc.merge(other.truth_acc)
            self.normal_err_planar.merge(other.normal_err_planar)
            self.normal_err_all.merge(other.normal_err_all)
            for name in ("untrue_acc", "naive_acc", "naive_untrue_acc"):
                mine, theirs = getattr(self, name), getattr(other, name)
                if theirs is None:
                    continue
                setattr(self, name, theirs.copy() if mine is None else mine.merge(theirs))
        else:
            self.drop_truth()
        self.store.extend(other.store)
        return self

    def drop_truth(self) -> None:
        for name in _OPTIONAL_ACCS + _HISTOGRAMS:
            setattr(self, name, None)

    # ---- serialisation ----------------------------------------------------------------------

    def to_arrays(self) -> dict:
        out = {}
        for name in ("acc", "angle_acc") + _OPTIONAL_ACCS:
            acc = getattr(self, name)
            if acc is not None:
                out[f"{name}.count"] = acc.count
                out[f"{name}.mean"] = acc.mean_
                out[f"{name}.m2"] = acc.m2
        out["normal_counts"] = self.normal_counts
        for name in _HISTOGRAMS:
            hist = getattr(self, name)
            if hist is not None:
                out[f"{name}.counts"] = hist.counts
                out[f"{name}.bin_deg"] = np.array(hist.bin_deg)
        if self.forecast is not None:
            fc = self.forecast
            n_kept, wo_kept = fc.samples()
            out.update({"forecast.suns": np.array(fc.suns, dtype=np.float64).reshape(-1, 3),
                        "forecast.min_cos_i": np.array(fc.min_cos_i, dtype=np.float64),
                        "forecast.occupied": fc.occupied,
                        "forecast.normal_occupied": fc.normal_occupied,
                        "forecast.kept_normals": n_kept, "forecast.kept_views": wo_kept})
        return out

    def describe(self) -> dict:
        return {"name": self.name, "label": int(self.label), "slug": self.slug,
                "n_bands": int(self.acc.n_bands), "segmented": int(self.segmented),
                "refined": int(self.refined),
                "discarded": {k: int(v) for k, v in self.discarded.items()}}

    @classmethod
    def from_arrays(cls, desc: dict, arrays, grid: binning.BinGrid, store, where) -> "MaterialPartial":
        def acc(name, n_bands):
            if f"{name}.count" not in arrays:
                return None
            out = binning.BrdfAccumulator(grid, n_bands)
            count, mean, m2 = (np.asarray(arrays[f"{name}.{k}"]) for k in ("count", "mean", "m2"))
            if count.shape != grid.shape or mean.shape != grid.shape + (n_bands,) \
                    or m2.shape != mean.shape:
                raise InputError(where, f"'{name}' does not fit the grid {grid.shape} x "
                                        f"{n_bands} bands")
            out.count[...], out.mean_[...], out.m2[...] = count, mean, m2
            return out

        n_bands = int(desc["n_bands"])
        part = cls(name=str(desc["name"]), label=int(desc["label"]), slug=str(desc["slug"]),
                   acc=acc("acc", n_bands), store=store,
                   normal_counts=np.array(arrays["normal_counts"], dtype=np.int64),
                   segmented=int(desc["segmented"]), refined=int(desc["refined"]),
                   discarded={k: int(v) for k, v in desc["discarded"].items()},
                   angle_acc=acc("angle_acc", 4))
        for name in _OPTIONAL_ACCS:
            setattr(part, name, acc(name, n_bands))
        for name in _HISTOGRAMS:
            if f"{name}.counts" in arrays:
                hist = validation.AngleHistogram(float(arrays[f"{name}.bin_deg"]))
                hist.counts[...] = arrays[f"{name}.counts"]
                setattr(part, name, hist)
        if "forecast.suns" in arrays:
            suns = np.asarray(arrays["forecast.suns"], dtype=np.float64)
            fc = forecast.ForecastReducer(grid, list(suns))
            fc.suns = [s.copy() for s in suns]  # already unit: kept bit for bit
            fc.min_cos_i = float(arrays["forecast.min_cos_i"])
            fc.occupied[...] = arrays["forecast.occupied"]
            fc.normal_occupied[...] = arrays["forecast.normal_occupied"]
            kn = np.asarray(arrays["forecast.kept_normals"], dtype=np.float32)
            kv = np.asarray(arrays["forecast.kept_views"], dtype=np.float32)
            if kn.shape[0]:
                fc.kept_normals, fc.kept_views = [kn], [kv]
            part.forecast = fc
        if part.acc is None:
            raise InputError(where, f"material '{part.name}' has no BRDF accumulator")
        return part


def same_plan(a: forecast.ForecastReducer, b: forecast.ForecastReducer) -> bool:
    """True if two forecast reducers bin under the same planned suns and incidence limit."""
    return (len(a.suns) == len(b.suns) and a.min_cos_i == b.min_cos_i
            and all(np.array_equal(x, y) for x, y in zip(a.suns, b.suns))
            and a.grid == b.grid)


def merge_forecast(a: forecast.ForecastReducer, b: forecast.ForecastReducer) -> None:
    """Fold ``b`` into ``a``: ``b``'s deciding samples are binned again after ``a``'s.

    A sample of ``b`` decides the combined forecast only if it was the first of ``b`` to
    occupy some (flight, cell), so ``b``'s kept samples are all the combined run can keep of
    it; re-adding them keeps exactly those that are new after ``a``, and the occupied cells
    become the OR of both (each occupied cell of ``b`` is occupied by one of its kept
    samples): the same kept samples, in the same order, as one reducer fed with both.
    """
    n_kept, wo_kept = b.samples()
    if n_kept.shape[0]:
        a.add(n_kept, wo_kept)


def new_material_partials(survey, grid, n_bands, scratch, with_truth, plan,
                          with_naive: bool = False) -> list[MaterialPartial]:
    """An empty :class:`MaterialPartial` per material of ``survey``, the stores in
    ``scratch/<slug>``."""
    out = []
    for m in survey.materials:
        out.append(MaterialPartial(
            name=m.name, label=m.label, slug=m.slug,
            acc=binning.BrdfAccumulator(grid, n_bands),
            # 8192 buffered spectra per material (6.6 MB at 200 bands) before a chunk file
            store=binning.SampleStore(Path(scratch) / m.slug, n_bands, chunk_rows=8192),
            normal_counts=np.zeros(grid.shape, dtype=np.int64),
            angle_acc=binning.BrdfAccumulator(grid, 4),
            forecast=forecast.ForecastReducer(grid, plan),
            truth_acc=binning.BrdfAccumulator(grid, n_bands) if with_truth else None,
            naive_acc=binning.BrdfAccumulator(grid, n_bands) if with_naive else None,
            normal_err_planar=validation.AngleHistogram() if with_truth else None,
            normal_err_all=validation.AngleHistogram() if with_truth else None))
    return out


@dataclass
class RunPartial:
    """The reductions of a run: one :class:`MaterialPartial` per material (in the survey's
    order, label k at index k - 1) and the segmentation's confusion matrix (true class x
    label, 0 = none; all zeros without a truth)."""

    materials: list
    confusion: np.ndarray

    @property
    def has_truth(self) -> bool:
        return bool(self.materials) and all(m.has_truth for m in self.materials)

    def material(self, name: str) -> MaterialPartial:
        for m in self.materials:
            if m.name == name:
                return m
        raise KeyError(name)

    def merge(self, other: "RunPartial") -> "RunPartial":
        """Fold ``other`` into this partial (in place), material by material by name.

        The other run's materials may be in another order: its confusion matrix is permuted
        to this run's labels. Raises ValueError when the material names differ.
        """
        names = [m.name for m in self.materials]
        if sorted(names) != sorted(m.name for m in other.materials):
            raise ValueError(f"materials differ: {names} vs {[m.name for m in other.materials]}")
        # other's label -> this run's label (0 = none stays 0)
        perm = np.zeros(len(other.materials) + 1, dtype=np.int64)
        for m in other.materials:
            perm[m.label] = self.material(m.name).label
        n = len(names) + 1
        conf = np.zeros((n, n), dtype=np.int64)
        np.add.at(conf, (perm[:, None], perm[None, :]), np.asarray(other.confusion, np.int64))
        keep_truth = self.has_truth and other.has_truth
        self.confusion = np.asarray(self.confusion, np.int64) + conf
        for m in other.materials:
            self.material(m.name).merge(m)
        if not keep_truth:
            for m in self.materials:
                m.drop_truth()
        return self

    # ---- the state/ folder ------------------------------------------------------------------

    def save(self, folder, meta: dict | None = None) -> Path:
        """Write ``folder/state/`` (created): ``state.json`` (``meta`` and the materials'
        counts), ``run.npz`` and ``materials/<slug>/reductions.npz`` and ``.../samples/``.

        The sample stores' chunk files are *moved* (renamed) into the folder, not copied, so
        it must be on the stores' file system (the run's scratch folder is a sibling of the
        results folder); each partial's store then points at its new place. Every file is
        written atomically; ``state.json`` last.
        """
        state = Path(folder) / STATE_DIR
        state.mkdir(parents=True, exist_ok=True)
        replace_atomically(state / "run.npz",
                           lambda p: np.savez_compressed(p, confusion=np.asarray(self.confusion)))
        for m in self.materials:
            mdir = state / "materials" / m.slug
            mdir.mkdir(parents=True, exist_ok=True)
            replace_atomically(mdir / REDUCTIONS_NPZ,
                               lambda p, m=m: np.savez_compressed(p, **m.to_arrays()))
            m.store = move_store(m.store, mdir / SAMPLES_DIR)
        from .results import json_ready

        doc = {"format": STATE_FORMAT, "meta": json_ready(meta or {}),
               "materials": [m.describe() for m in self.materials]}
        text = json.dumps(doc, indent=1, allow_nan=False) + "\n"
        replace_atomically(state / STATE_JSON, lambda p: p.write_text(text, encoding="utf-8"))
        return state

    @classmethod
    def load(cls, folder) -> "RunPartial":
        """The partial saved in ``folder/state/`` (see :func:`load_state` for the meta)."""
        return load_state(folder)[1]


def move_store(store: binning.SampleStore, directory) -> binning.SampleStore:
    """Move a store's chunk files into a new store in ``directory`` (renames, in order)."""
    store.flush()
    if Path(directory).resolve() == store.directory.resolve():
        return store  # already there (a merge writes its store in place)
    out = binning.SampleStore(directory, store.n_bands, chunk_rows=store.chunk_rows)
    if out.chunk_paths():
        raise ValueError(f"{directory} already holds a sample store")
    for k, (cells, values) in enumerate(store.chunk_paths()):
        # values (and band means) first, cells last: a chunk whose cells file exists is complete
        os.replace(values, out.directory / f"chunk_{k:06d}_values.npy")
        mean = binning.mean_path(cells)
        if mean.is_file():
            os.replace(mean, out.directory / f"chunk_{k:06d}_mean.npy")
        os.replace(cells, out.directory / f"chunk_{k:06d}_cells.npy")
    return out


def state_summary(folder, run_id: str, saved: bool = True) -> dict:
    """summary.json's ``state`` entry of a results folder being written."""
    return {"saved": bool(saved), "run_id": run_id, "bytes": state_size_bytes(folder)}


def save_state(folder, meta: dict, partial: RunPartial) -> Path:
    """:meth:`RunPartial.save` (the function form)."""
    return partial.save(folder, meta)


def read_state(folder) -> dict:
    """``state/state.json`` of a results folder (``format``, ``meta``, ``materials``: name,
    label, slug, band count and counts of each), checked; InputError (one line, naming the
    folder) when it has none or it is not readable. Reads no array."""
    folder = Path(folder)
    path = folder / STATE_DIR / STATE_JSON
    if not path.is_file():
        raise InputError(folder, "has no state/ (a run with --lean, or an older version): it "
                                 "cannot be merged; run the survey again without --lean")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        fmt = doc["format"]
        if not isinstance(doc["meta"], dict) or not isinstance(doc["materials"], list):
            raise TypeError("meta or materials of the wrong type")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(path, f"is not a readable run state ({exc})") from None
    if fmt != STATE_FORMAT:
        raise InputError(path, f"has state format {fmt!r}; this version reads {STATE_FORMAT!r}")
    return doc


def load_state(folder) -> tuple[dict, RunPartial]:
    """``(meta, partial)`` of a results folder's ``state/`` (:func:`read_state`, then the
    arrays); InputError naming the folder if it is missing or damaged. The stores are opened
    in place, for reading."""
    folder = Path(folder)
    state = folder / STATE_DIR
    doc = read_state(folder)
    meta, descs = doc["meta"], doc["materials"]
    try:
        g = meta["grid"]
        grid = binning.BinGrid(tuple(g["theta_i_edges_deg"]), int(g["theta_o_bins"]),
                               int(g["phi_o_bins"]))
        with np.load(state / "run.npz", allow_pickle=False) as run:
            confusion = np.array(run["confusion"], dtype=np.int64)
        materials = []
        for d in descs:
            mdir = state / "materials" / d["slug"]
            if not (mdir / SAMPLES_DIR / "store.json").is_file():  # never create one here
                raise InputError(mdir, "has no sample store (samples/store.json missing)")
            store = binning.SampleStore(mdir / SAMPLES_DIR, int(d["n_bands"]))
            with np.load(mdir / REDUCTIONS_NPZ, allow_pickle=False) as arrays:
                materials.append(MaterialPartial.from_arrays(d, arrays, grid, store, mdir))
    except InputError:
        raise
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(state, f"is damaged ({type(exc).__name__}: {exc})") from None
    return meta, RunPartial(materials=materials, confusion=confusion)


def state_size_bytes(folder) -> int:
    """Bytes on disk of a results folder's ``state/`` (0 without one)."""
    state = Path(folder) / STATE_DIR
    return sum(p.stat().st_size for p in state.rglob("*") if p.is_file()) if state.is_dir() else 0
