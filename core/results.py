# SPDX-License-Identifier: GPL-3.0-or-later
"""The results folder of a pipeline run: writers, readers and the Markdown report.

The layout (documented field by field in ``docs/RESULTS.md``)::

    DIR/summary.json                     per-material statistics (Tables 1-5), validation
    DIR/report.md                        Tables 1-5 and the figures
    DIR/materials/<slug>/brdf.npz        the measured BRDF grid (the reference copy)
    DIR/materials/<slug>/brdf.exr        the same as a spectral OpenEXR, one part per theta_i range
    DIR/materials/<slug>/coverage.png    Figure 9
    DIR/materials/<slug>/brdf_band.png   Figure 10
    DIR/labels/<swath-slug>_labels.hdr   the segmentation label raster of each swath (ENVI uint8)

:class:`ResultsWriter` writes everything into a hidden temporary sibling of ``DIR`` and renames
it into place only when the run succeeds, so a failed or cancelled run leaves no partial
``DIR`` (and a previous ``DIR`` untouched).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np

from . import figures
from .errors import InputError
from .folders import LOCK_NAME, make_scratch, remove_stale_scratch
from .io.atomic import atomic_output, replace_atomically
from .io.survey import slug as _slug

LAYOUT_VERSION = 1
SUMMARY_NAME = "summary.json"
# Marks a folder the project wrote; lists its files (docs/RESULTS.md, "--overwrite").
MARKER_NAME = ".spectral-brdf-results"
# Files the project's other tools add to a results folder after the run (fitting, the shading
# atlas); a folder holding them is still the project's.
PROJECT_FILE_PATTERNS = ("fit.json", "materials/*/shading_atlas.exr", "materials/*/fit.json")
REPORT_NAME = "report.md"
MATERIALS_DIR = "materials"
LABELS_DIR = "labels"
BRDF_NPZ = "brdf.npz"
BRDF_EXR = "brdf.exr"
COVERAGE_PNG = "coverage.png"
BRDF_BAND_PNG = "brdf_band.png"

# The layers of brdf.npz / brdf.exr: name -> EXR channel prefix in front of "T.<wl>nm".
_SPECTRAL_LAYERS = {"mean": "", "std": "std.", "trimmed_mean": "trimmed_mean.",
                    "trimmed_std": "trimmed_std."}
_COUNT_LAYERS = ("count", "trimmed_count")
_EDGE_KEYS = ("theta_i_edges_deg", "theta_o_edges_deg", "phi_o_edges_deg")
# Fichet et al. 2021: "T.<number>nm" is a reflective spectral channel; the number's decimal
# separator is a comma (a dot would start a new OpenEXR layer). Our layers prefix it.
_CHANNEL_RE = re.compile(r"^(?:(?P<layer>[a-z_]+)\.)?T\.(?P<wl>\d+(?:,\d*)?(?:[eE][-+]?\d+)?)nm$")


def _software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("spectral-brdf-capture")
    except PackageNotFoundError:  # inside Blender the package is not pip-installed
        return "unknown"


# --------------------------------------------------------------------------------------------
# Small helpers


def json_ready(obj: Any) -> Any:
    """numpy -> Python, NaN/inf -> None, tuples -> lists, paths -> str, keys -> str."""
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if obj is None or isinstance(obj, str):
        return obj
    raise TypeError(f"cannot store {type(obj).__name__} in summary.json")


def _wavelength_text(wl_nm: float) -> str:
    """``661.0 -> "661,00"``; more digits only when two decimals would not round-trip."""
    text = f"{wl_nm:.2f}"
    if float(text) != wl_nm:
        text = repr(float(wl_nm))
    return text.replace(".", ",")


def exr_channel_name(wavelength_nm: float, layer: str = "mean") -> str:
    """EXR channel of one band of a layer: ``T.661,00nm`` (mean), ``std.T.661,00nm`` ..."""
    return f"{_SPECTRAL_LAYERS[layer]}T.{_wavelength_text(float(wavelength_nm))}nm"


def _check_grid(wavelengths_nm, edges, count, arrays: dict) -> None:
    wl = np.asarray(wavelengths_nm, dtype=np.float64)
    if wl.ndim != 1 or wl.size == 0 or np.any(np.diff(wl) <= 0) or not np.all(np.isfinite(wl)):
        raise ValueError("wavelengths_nm must be a non-empty, strictly increasing 1-D array")
    shape = tuple(len(e) - 1 for e in edges)
    if count.shape != shape:
        raise ValueError(f"count has shape {count.shape}, the edges give {shape}")
    for name, array in arrays.items():
        if array is None:
            continue
        want = shape if name in _COUNT_LAYERS else shape + (wl.size,)
        if array.shape != want:
            raise ValueError(f"{name} has shape {array.shape}, expected {want}")
    for name, e in zip(_EDGE_KEYS, edges):
        if e.ndim != 1 or e.size < 2 or np.any(np.diff(e) <= 0):
            raise ValueError(f"{name} must be strictly increasing with at least two edges")


# --------------------------------------------------------------------------------------------
# The writer


# Optional npz keys: each cell's mean sample angles (docs/RESULTS.md).
MEAN_ANGLE_KEYS = ("theta_i_mean_deg", "theta_o_mean_deg", "phi_o_mean_deg")


def _walk(folder: Path) -> tuple[list[str], list[str]]:
    """(files, folders) under ``folder``, relative POSIX paths, symlinks as files."""
    files, dirs = [], []
    for root, dirnames, filenames in os.walk(folder):
        rel = Path(root).relative_to(folder)
        for d in list(dirnames):
            if (Path(root) / d).is_symlink():
                dirnames.remove(d)
                files.append((rel / d).as_posix())
            else:
                dirs.append((rel / d).as_posix())
        files.extend((rel / f).as_posix() for f in filenames)
    return sorted(files), sorted(dirs)


def _write_marker(folder: Path) -> None:
    """Remove the scratch lock and write the marker listing every file of ``folder``."""
    (folder / LOCK_NAME).unlink(missing_ok=True)
    files, _ = _walk(folder)
    doc = {"program": "spectral-brdf-capture", "layout_version": LAYOUT_VERSION,
           "files": [f for f in files if f != MARKER_NAME]}
    (folder / MARKER_NAME).write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")


def foreign_files(folder) -> list[str] | None:
    """Files and folders inside a results folder that the project did not write (relative
    paths), or None if the folder has no valid marker.

    The project's files are those the marker lists, those matching
    :data:`PROJECT_FILE_PATTERNS`, and the folders that hold them.
    """
    import fnmatch

    folder = Path(folder)
    try:
        doc = json.loads((folder / MARKER_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or not isinstance(doc.get("files"), list):
        return None
    ours = {f for f in doc["files"] if isinstance(f, str)} | {MARKER_NAME}
    files, dirs = _walk(folder)
    extra_files = [f for f in files if f not in ours
                   and not any(fnmatch.fnmatchcase(f, pat) for pat in PROJECT_FILE_PATTERNS)]
    kept = set(files) - set(extra_files)
    parents = {p.as_posix() for f in kept for p in Path(f).parents if p != Path(".")}
    extra_dirs = [d for d in dirs if d not in parents
                  and not any(e.startswith(d + "/") for e in extra_files)]
    return sorted(extra_files + extra_dirs)


class ResultsWriter:
    """Write a results folder atomically.

    Use as a context manager::

        with ResultsWriter(out_dir, overwrite=False) as w:
            w.write_material_brdf("red-roof-tile", wl, ti, to, po, count, mean, std)
            w.write_summary(summary)
        # DIR appears here, complete; after an exception nothing is left behind.

    Parameters
    ----------
    out_dir : str or os.PathLike
        The results folder ``DIR`` to create. Its parent is created if needed.
    overwrite : bool
        Replace an existing ``DIR``. Only an empty folder or a results folder the project
        wrote (its ``.spectral-brdf-results`` marker lists its files) holding no other files
        is ever replaced; anything else raises InputError (listing the other files).
        Opening also removes the scratch folders of killed runs beside ``DIR``
        (:func:`core.folders.remove_stale_scratch`).

    While open, ``path`` is the temporary folder being written; every ``write_*`` method
    returns the written path relative to the results folder.
    """

    def __init__(self, out_dir: str | os.PathLike, overwrite: bool = False):
        self.out_dir = Path(os.path.abspath(os.fspath(out_dir)))
        self.overwrite = bool(overwrite)
        self._tmp: Path | None = None
        self._summary_written = False

    # -- lifecycle ----------------------------------------------------------------------------

    def _check_target(self) -> None:
        out = self.out_dir
        if not out.exists() and not out.is_symlink():
            return
        if not out.is_dir():
            raise InputError(out, "exists and is not a folder; choose another --out")
        if not self.overwrite:
            raise InputError(out, "already exists; pass --overwrite to replace it")
        if not any(out.iterdir()):
            return
        if not (out / SUMMARY_NAME).is_file():
            raise InputError(out, "is not a results folder (no summary.json); refusing to "
                             "replace it, choose another --out")
        foreign = foreign_files(out)
        if foreign is None:
            raise InputError(out, f"has no {MARKER_NAME} marker, so it was not written by this "
                             "version of spectral-brdf; refusing to replace it: remove it "
                             "yourself or choose another --out")
        if foreign:
            shown = ", ".join(foreign[:5]) + (f", ... ({len(foreign) - 5} more)"
                                              if len(foreign) > 5 else "")
            raise InputError(out, f"holds files spectral-brdf did not write ({shown}); "
                             "refusing to replace it: move them out or choose another --out")

    def open(self) -> "ResultsWriter":
        if self._tmp is not None:
            raise RuntimeError("ResultsWriter is already open")
        self._check_target()
        parent = self.out_dir.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            remove_stale_scratch(parent, self.out_dir.name)  # of runs killed before
            self._tmp = make_scratch(parent, f".{self.out_dir.name}.partial-")
        except OSError as exc:
            raise InputError(self.out_dir, f"cannot create the results folder: {exc.strerror}") from None
        self._summary_written = False
        return self

    @property
    def path(self) -> Path:
        if self._tmp is None:
            raise RuntimeError("ResultsWriter is not open")
        return self._tmp

    def abort(self) -> None:
        """Remove everything written so far."""
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def commit(self) -> Path:
        """Move the finished folder into place; returns ``out_dir``."""
        tmp = self.path
        if not self._summary_written:
            self.abort()
            raise RuntimeError("a results folder needs summary.json: call write_summary() first")
        try:
            self._check_target()
        except InputError:
            self.abort()
            raise
        try:
            _write_marker(tmp)
        except BaseException:
            self.abort()
            raise
        trash = None
        if self.out_dir.exists():
            trash = make_scratch(self.out_dir.parent, f".{self.out_dir.name}.old-")
            os.replace(self.out_dir, trash / "old")
        os.replace(tmp, self.out_dir)
        self._tmp = None
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True)
        return self.out_dir

    def __enter__(self) -> "ResultsWriter":
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.commit()
        else:
            self.abort()
        return False

    # -- writers ------------------------------------------------------------------------------

    def _target(self, relpath: str | os.PathLike) -> tuple[Path, Path]:
        rel = Path(relpath)
        if rel.is_absolute() or ".." in rel.parts:
            raise ValueError(f"{relpath} is not a path inside the results folder")
        return rel, self.path / rel

    def material_dir(self, slug: str) -> Path:
        """``materials/<slug>`` (relative); checks the slug is folder-safe."""
        if not slug or _slug(slug) != slug:
            raise ValueError(f"{slug!r} is not a slug (use core.io.survey.slug(name))")
        return Path(MATERIALS_DIR) / slug

    def write_material_brdf(self, slug: str, wavelengths_nm, theta_i_edges_deg, theta_o_edges_deg,
                            phi_o_edges_deg, count, mean, std, *, trimmed_mean=None,
                            trimmed_std=None, trimmed_count=None, trim_fraction: float | None = None,
                            material_name: str | None = None, mean_angles_deg=None
                            ) -> dict[str, Path]:
        """Write ``materials/<slug>/brdf.npz`` and ``brdf.exr``.

        Parameters
        ----------
        slug : str
            The material's folder name (``slug(material.name)``).
        wavelengths_nm : (B,) strictly increasing
        theta_i_edges_deg, theta_o_edges_deg, phi_o_edges_deg : (I+1,), (T+1,), (P+1,)
        count : (I, T, P) int
            Samples per cell.
        mean, std : (I, T, P, B)
            BRDF mean and standard deviation per cell and band, 1/sr. Stored as float32 and set
            to NaN where ``count == 0``.
        trimmed_mean, trimmed_std : (I, T, P, B), optional
            The same after discarding outliers (Table 5), with ``trimmed_count`` (I, T, P) and
            ``trim_fraction`` (the fraction of samples discarded, e.g. 0.1).
        material_name : str, optional
            Stored as an EXR attribute.
        mean_angles_deg : mapping, optional
            ``theta_i_mean_deg``, ``theta_o_mean_deg``, ``phi_o_mean_deg`` (I, T, P): the mean
            local angles of each cell's samples (phi a circular mean), stored in the npz only
            (NaN where ``count == 0``); fitting evaluates a model there instead of at the cell
            centre.

        Returns
        -------
        dict
            ``{"npz": relpath, "exr": relpath}``.
        """
        edges = [np.asarray(e, dtype=np.float64) for e in
                 (theta_i_edges_deg, theta_o_edges_deg, phi_o_edges_deg)]
        count = np.asarray(count)
        if not np.issubdtype(count.dtype, np.integer) or (count.size and count.min() < 0):
            raise ValueError("count must hold non-negative integers")
        arrays = {"mean": mean, "std": std, "trimmed_mean": trimmed_mean,
                  "trimmed_std": trimmed_std, "trimmed_count": trimmed_count}
        arrays = {k: None if v is None else np.asarray(v) for k, v in arrays.items()}
        _check_grid(wavelengths_nm, edges, count, arrays)
        if (arrays["trimmed_mean"] is None) != (arrays["trimmed_std"] is None):
            raise ValueError("give trimmed_mean and trimmed_std together")

        data: dict[str, np.ndarray] = {
            "wavelengths_nm": np.asarray(wavelengths_nm, dtype=np.float64),
            "theta_i_edges_deg": edges[0], "theta_o_edges_deg": edges[1],
            "phi_o_edges_deg": edges[2], "count": count.astype(np.int64),
        }
        empty = count == 0
        for name in ("mean", "std", "trimmed_mean", "trimmed_std"):
            if arrays[name] is not None:
                values = arrays[name].astype(np.float32, copy=True)
                values[empty] = np.nan
                data[name] = values
        if arrays["trimmed_count"] is not None:
            data["trimmed_count"] = arrays["trimmed_count"].astype(np.int64)
        for name in MEAN_ANGLE_KEYS:
            if mean_angles_deg is not None and mean_angles_deg.get(name) is not None:
                values = np.asarray(mean_angles_deg[name], dtype=np.float32).copy()
                if values.shape != count.shape:
                    raise ValueError(f"{name} must have the shape of count {count.shape}")
                values[empty] = np.nan
                data[name] = values
        if trim_fraction is not None:
            data["trim_fraction"] = np.float64(trim_fraction)
        data["layout_version"] = np.int64(LAYOUT_VERSION)

        folder = self.material_dir(slug)
        npz_rel = folder / BRDF_NPZ
        exr_rel = folder / BRDF_EXR
        replace_atomically(self.path / npz_rel, lambda p: np.savez_compressed(p, **data))
        replace_atomically(self.path / exr_rel,
                            lambda p: _write_brdf_exr(p, data, material_name or slug))
        return {"npz": npz_rel, "exr": exr_rel}

    def write_png(self, relpath: str | os.PathLike, image) -> Path:
        """Save a PIL image or a uint8 array (H, W, 3) / (H, W) as PNG."""
        from PIL import Image

        rel, target = self._target(relpath)
        if not isinstance(image, Image.Image):
            array = np.asarray(image)
            if array.dtype != np.uint8:
                raise ValueError("a PNG array must be uint8")
            image = Image.fromarray(array)
        replace_atomically(target, lambda p: image.save(p, format="PNG"))
        return rel

    def write_material_figures(self, slug: str, count, mean, wavelengths_nm, theta_i_edges_deg,
                               report_band_nm: float = 661.0, material_name: str | None = None
                               ) -> dict[str, Path]:
        """Figures 9 and 10 into ``materials/<slug>/coverage.png`` and ``brdf_band.png``."""
        folder = self.material_dir(slug)
        label = material_name or slug
        cov = figures.coverage_image(count, theta_i_edges_deg,
                                     title=f"{label}: samples per cell (0-10)")
        band_img, band, _ = figures.brdf_band_image(mean, count, wavelengths_nm, theta_i_edges_deg,
                                                    report_band_nm)
        return {"coverage": self.write_png(folder / COVERAGE_PNG, cov),
                "brdf_band": self.write_png(folder / BRDF_BAND_PNG, band_img)}

    def write_summary(self, summary: dict) -> Path:
        """``summary.json``; adds ``layout_version`` and ``software`` when absent."""
        data = dict(summary)
        version = data.setdefault("layout_version", LAYOUT_VERSION)
        if version != LAYOUT_VERSION:
            raise ValueError(f"summary layout_version {version} != {LAYOUT_VERSION}")
        data.setdefault("software", {"name": "spectral-brdf-capture",
                                     "version": _software_version()})
        text = json.dumps(json_ready(data), indent=2, allow_nan=False, ensure_ascii=False) + "\n"
        rel, target = self._target(SUMMARY_NAME)
        replace_atomically(target, lambda p: p.write_text(text, encoding="utf-8"))
        self._summary_written = True
        return rel

    def write_report(self, markdown: str) -> Path:
        """``report.md`` (see :func:`report_markdown`)."""
        rel, target = self._target(REPORT_NAME)
        replace_atomically(target, lambda p: p.write_text(markdown, encoding="utf-8"))
        return rel

    def write_label_raster(self, swath_name: str, labels, transform=None, class_names=None,
                           class_colors=None, **envi_kwargs) -> Path:
        """``labels/<swath-slug>_labels.hdr`` (+ ``.img``): uint8 labels, 0 none, k material k.

        Written with ``core.io.envi.write_envi`` (BSQ, one band). ``transform`` (an
        ``Affine``, the swath's) becomes the ENVI ``map info``. With ``class_names`` (the
        names of labels 1..K) the file is an ``ENVI Classification`` with ``classes``,
        ``class names`` (``Unclassified`` for 0) and, given ``class_colors`` (K sRGB triplets
        0-1), ``class lookup``. Other keyword arguments go to ``write_envi``.
        """
        from .io import envi

        labels = np.asarray(labels)
        if labels.ndim != 2:
            raise ValueError(f"a label raster is (lines, samples), not {labels.shape}")
        if labels.size and (labels.min() < 0 or labels.max() > 255):
            raise ValueError("labels must fit in uint8")
        name = _slug(swath_name)
        if not name:
            raise ValueError(f"swath name {swath_name!r} has no letters or digits")
        rel, target = self._target(Path(LABELS_DIR) / f"{name}_labels.hdr")
        target.parent.mkdir(parents=True, exist_ok=True)
        extra = dict(envi_kwargs.pop("extra_fields", None) or {})
        if class_names is not None:
            names = ["Unclassified", *(str(n) for n in class_names)]
            extra.update({"file type": "ENVI Classification", "classes": len(names),
                          "class names": names})
            if class_colors is not None:
                rgb = np.asarray(class_colors, dtype=np.float64).reshape(len(names) - 1, 3)
                lookup = np.vstack([[0.0, 0.0, 0.0], rgb]) * 255.0
                extra["class lookup"] = [int(v) for v in np.rint(np.clip(lookup, 0, 255)).ravel()]
        envi_kwargs.setdefault("description", f"segmentation labels of swath {swath_name}")
        envi.write_envi(target, labels.astype(np.uint8)[:, :, None], transform=transform,
                        extra_fields=extra, **envi_kwargs)
        return rel


def _write_brdf_exr(path: Path, data: dict, material_name: str) -> None:
    """One part per theta_i range; image width = theta_o bins, height = phi_o bins."""
    import OpenEXR

    wl = data["wavelengths_nm"]
    edges = {k: data[k] for k in _EDGE_KEYS}
    exact = {k: [float(x) for x in v] for k, v in edges.items()}
    exact["layout_version"] = int(LAYOUT_VERSION)
    if "trim_fraction" in data:
        exact["trim_fraction"] = float(data["trim_fraction"])
    exact_json = json.dumps(exact)  # EXR float attributes are float32: exact values here
    names = {layer: [exr_channel_name(w, layer) for w in wl] for layer in _SPECTRAL_LAYERS}
    ti = edges["theta_i_edges_deg"]
    parts = []
    for i in range(len(ti) - 1):
        channels: dict[str, np.ndarray] = {}
        for layer in _SPECTRAL_LAYERS:
            if layer not in data:
                continue
            cube = data[layer][i].transpose(1, 0, 2)  # (P, T, B): rows phi_o, columns theta_o
            for b, name in enumerate(names[layer]):
                channels[name] = np.ascontiguousarray(cube[:, :, b], dtype=np.float32)
        for layer in _COUNT_LAYERS:
            if layer in data:
                c = data[layer][i].T
                if c.size and c.max() > np.iinfo(np.uint32).max:
                    raise ValueError(f"{layer} does not fit in an EXR UINT channel")
                channels[layer] = np.ascontiguousarray(c, dtype=np.uint32)
        header = {
            "compression": OpenEXR.ZIP_COMPRESSION,
            "type": OpenEXR.scanlineimage,
            "spectralLayoutVersion": "1.0",
            "spectralBrdfLayoutVersion": int(LAYOUT_VERSION),
            "brdfUnits": "1/sr",
            "brdfQuantity": "mean BRDF per cell",
            "materialName": str(material_name),
            "thetaIIndex": int(i),
            "thetaIRangeDeg": np.array([ti[i], ti[i + 1]], dtype=np.float64),
            "thetaIEdgesDeg": [float(x) for x in edges["theta_i_edges_deg"]],
            "thetaOEdgesDeg": [float(x) for x in edges["theta_o_edges_deg"]],
            "phiOEdgesDeg": [float(x) for x in edges["phi_o_edges_deg"]],
            "spectralBrdf": exact_json,
            "imageAxes": "x (columns) = theta_o bin, y (rows, top to bottom) = phi_o bin",
        }
        if "trim_fraction" in data:
            header["trimFraction"] = float(data["trim_fraction"])
        parts.append(OpenEXR.Part(header, channels, f"theta_i_{i}_{ti[i]:g}-{ti[i + 1]:g}deg"))
    OpenEXR.File(parts).write(str(path))


# --------------------------------------------------------------------------------------------
# Readers


def _read_brdf_npz(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise InputError(path, f"is not a brdf.npz file ({exc})") from None
    missing = [k for k in ("wavelengths_nm", *_EDGE_KEYS, "count", "mean", "std") if k not in data]
    if missing:
        raise InputError(path, f"is not a brdf.npz of this layout: missing {', '.join(missing)}")
    for key in ("trim_fraction", "layout_version"):
        if key in data:
            data[key] = data[key].item()
    return data


def _read_brdf_exr(path: Path) -> dict:
    import OpenEXR

    try:
        exr = OpenEXR.File(str(path), separate_channels=True)
    except RuntimeError as exc:  # the binding's error for unreadable or corrupt files
        raise InputError(path, f"cannot be read as OpenEXR ({' '.join(str(exc).split())})") from None
    parts = list(exr.parts)
    if not parts or "spectralBrdf" not in parts[0].header:
        raise InputError(path, "is not a brdf.exr of this layout (no spectralBrdf attribute)")
    try:
        exact = json.loads(parts[0].header["spectralBrdf"])
        data: dict[str, Any] = {k: np.asarray(exact[k], dtype=np.float64) for k in _EDGE_KEYS}
        data["layout_version"] = int(exact["layout_version"])
    except (json.JSONDecodeError, TypeError, KeyError, ValueError) as exc:
        raise InputError(path, f"has a damaged spectralBrdf attribute ({type(exc).__name__}: "
                               f"{exc})") from None
    if "trim_fraction" in exact:
        data["trim_fraction"] = float(exact["trim_fraction"])
    n_i, n_t, n_p = (len(data[k]) - 1 for k in _EDGE_KEYS)
    if len(parts) != n_i:
        raise InputError(path, f"has {len(parts)} parts for {n_i} theta_i ranges")
    wavelengths = None
    layers: dict[str, np.ndarray] = {}
    for part in parts:
        i = int(part.header["thetaIIndex"])
        found: dict[str, dict[float, np.ndarray]] = {}
        for name, channel in part.channels.items():
            if name in _COUNT_LAYERS:
                layers.setdefault(name, np.zeros((n_i, n_t, n_p), dtype=np.int64))[i] = channel.pixels.T
                continue
            match = _CHANNEL_RE.match(name)
            if match is None:
                continue
            layer = (match.group("layer") or "mean")
            wl = float(match.group("wl").replace(",", "."))
            found.setdefault(layer, {})[wl] = channel.pixels
        for layer, by_wl in found.items():
            wl_sorted = np.array(sorted(by_wl))
            if wavelengths is None:
                wavelengths = wl_sorted
            elif not np.array_equal(wavelengths, wl_sorted):
                raise InputError(path, f"part {i} layer {layer} has different bands")
            cube = np.stack([by_wl[w] for w in wl_sorted], axis=-1)  # (P, T, B)
            layers.setdefault(layer, np.full((n_i, n_t, n_p, len(wl_sorted)), np.nan, np.float32))[i] = \
                cube.transpose(1, 0, 2)
    if wavelengths is None or "mean" not in layers or "count" not in layers:
        raise InputError(path, "is not a brdf.exr of this layout (no T.<wavelength>nm or count channels)")
    data["wavelengths_nm"] = wavelengths
    data.update(layers)
    return data


def read_material_brdf(path: str | os.PathLike) -> dict:
    """Read ``brdf.npz`` or ``brdf.exr`` (or a ``materials/<slug>`` folder: its npz).

    Returns
    -------
    dict
        ``wavelengths_nm`` (B,), ``theta_i_edges_deg``, ``theta_o_edges_deg``,
        ``phi_o_edges_deg`` (float64), ``count`` (I, T, P) int64, ``mean`` and ``std``
        (I, T, P, B) float32 in 1/sr; ``trimmed_*`` and ``trim_fraction`` when stored;
        ``layout_version``. The EXR and the npz of one material read back identical.
    """
    p = Path(os.fspath(path))
    if p.is_dir():
        p = p / BRDF_NPZ
    if not p.is_file():
        raise InputError(p, "does not exist")
    suffix = p.suffix.lower()
    if suffix == ".npz":
        return _read_brdf_npz(p)
    if suffix == ".exr":
        return _read_brdf_exr(p)
    raise InputError(p, "is neither a brdf.npz nor a brdf.exr")


def check_results_layout(results_dir: str | os.PathLike, *, require_state: bool = False) -> int:
    """Return the layout version of a results folder, or raise InputError if it is not one
    this version reads (no summary.json, no ``layout_version``, or another version).

    ``require_state``: also require a readable ``state/`` (docs/RESULTS.md, "state/"; what
    ``spectral-brdf merge`` needs; absent after ``run --lean``)."""
    d = Path(os.fspath(results_dir))
    if not d.is_dir():
        raise InputError(d, "is not a folder (expected a results folder)")
    summary_path = d / SUMMARY_NAME
    if not summary_path.is_file():
        raise InputError(d, "is not a results folder (no summary.json)")
    try:
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(summary_path, f"is not valid JSON ({exc})") from None
    if not isinstance(summary, dict) or "layout_version" not in summary:
        raise InputError(d, "was written by an older version of spectral-brdf (summary.json has no "
                         "layout_version); run the survey again")
    version = summary["layout_version"]
    if not isinstance(version, int) or isinstance(version, bool):
        raise InputError(summary_path, f"layout_version {version!r} is not an integer")
    if version < LAYOUT_VERSION:
        raise InputError(d, f"has results layout {version}, older than layout {LAYOUT_VERSION} "
                         "that this version reads; run the survey again")
    if version > LAYOUT_VERSION:
        raise InputError(d, f"has results layout {version}, newer than layout {LAYOUT_VERSION}; "
                         "update spectral-brdf")
    if require_state:
        from .partials import read_state

        read_state(d)
    return version


def read_summary(results_dir: str | os.PathLike) -> dict:
    """``summary.json`` of a results folder (layout checked)."""
    check_results_layout(results_dir)
    return json.loads((Path(os.fspath(results_dir)) / SUMMARY_NAME).read_text(encoding="utf-8"))


# --------------------------------------------------------------------------------------------
# The Markdown report

_NA = "n/a"


def _num(value) -> float | None:
    if value is None or isinstance(value, bool):
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _fmt(value, spec: str) -> str:
    v = _num(value)
    return _NA if v is None else format(v, spec)


def _fmt_int(value) -> str:
    v = _num(value)
    return _NA if v is None else f"{int(round(v)):,}"


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(_cell(h) for h in header) + " |",
             "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return lines


def _materials(summary: dict) -> list[dict]:
    mats = summary.get("materials") or []
    if isinstance(mats, dict):  # tolerate {name: entry}
        mats = [dict(entry, name=entry.get("name", name)) for name, entry in mats.items()]
    out = []
    for k, entry in enumerate(mats):
        entry = dict(entry)
        entry.setdefault("id", k + 1)
        entry.setdefault("name", f"material {k + 1}")
        entry.setdefault("slug", _slug(entry["name"]))
        out.append(entry)
    return out


def _theta_headers(summary: dict, materials: list[dict]) -> list[str]:
    edges = (summary.get("grid") or {}).get("theta_i_edges_deg")
    if edges:
        return [f"θ{k + 1} [{edges[k]:g}°, {edges[k + 1]:g}°]" for k in range(len(edges) - 1)]
    n = max((len((m.get("coverage_pct") or {}).get("by_theta_i") or []) for m in materials), default=0)
    return [f"θ{k + 1}" for k in range(n)]


def _by_theta_rows(materials: list[dict], key: str, n: int) -> list[list[str]]:
    rows = []
    for m in materials:
        block = m.get(key) or {}
        values = list(block.get("by_theta_i") or [])
        values += [None] * (n - len(values))
        rows.append([str(m["id"]), m["name"], *(_fmt(v, ".1f") for v in values[:n]),
                     _fmt(block.get("overall"), ".1f")])
    return rows


def _validation_row(scope: str, v: dict) -> list[str]:
    seg = v.get("segmentation") or {}
    nor = v.get("normals") or {}
    brdf = v.get("brdf") or {}
    return [scope, _fmt(seg.get("overall_accuracy"), ".3f"), _fmt(seg.get("kappa"), ".3f"),
            _fmt(nor.get("median_deg"), ".2f"), _fmt(nor.get("p95_deg"), ".2f"),
            _fmt(brdf.get("median_relative_error"), ".3f"),
            _fmt(brdf.get("p95_relative_error"), ".3f"), _fmt_int(brdf.get("cells"))]


_SKY_REPORT_NM = (450.0, 550.0, 650.0, 750.0, 850.0)


def _sky_section(summary: dict, thetas) -> list[str]:
    """The sky term per swath (docs/CONVENTIONS.md, "Skylight") and, with a truth, the BRDF
    error per incident range with and without its correction."""
    swaths = [s for s in summary.get("swaths") or [] if s.get("sky")]
    if not swaths:
        return []
    out = ["## Skylight", "",
           "Estimated share of the sky in the horizontal irradiance, s = E_sky / (E_sun cos "
           "theta_sun + E_sky), per band (core/sky.py).", ""]
    rows = []
    for sw in swaths:
        sky = sw["sky"]
        wl = np.asarray(sky.get("wavelengths_nm") or [], float)
        frac = np.asarray(sky.get("sky_fraction") or [], float)
        cells = []
        for nm in _SKY_REPORT_NM:
            inside = wl.size and wl[0] - 5 <= nm <= wl[-1] + 5
            cells.append(_fmt(float(np.interp(nm, wl, frac)), ".3f")
                         if inside and sky.get("mode") == "estimate" else "-")
        rows.append([sw["name"], sky.get("mode", ""), *cells, sky.get("reason", "")])
    out += _table(["Swath", "Sky", *(f"{nm:g} nm" for nm in _SKY_REPORT_NM), "How"], rows)
    out.append("")
    by = ((summary.get("validation") or {}).get("brdf") or {}).get("by_theta_i") or {}
    if by.get("without_sky_correction"):
        rows = []
        for key, label in (("with_sky_correction", "with the sky correction"),
                           ("without_sky_correction", "without (cosine correction only)")):
            rows.append([label, *(_fmt(_num(e.get("median_relative_error")) * 100
                                       if _num(e.get("median_relative_error")) is not None
                                       else None, ".2f") for e in by[key])])
        out += ["BRDF median relative error (%) against the ground truth per incident range:",
                ""]
        out += _table(["", *thetas], rows) + [""]
    return out


def report_markdown(summary: dict) -> str:
    """Render ``report.md`` from a summary dict: Tables 1-5 with the paper's columns (plus a
    few of ours), the validation table when there is ground truth, and the figures.

    Missing values print as ``n/a``; the function never fails on a partial summary.
    """
    materials = _materials(summary)
    survey = summary.get("survey") or {}
    grid = summary.get("grid") or {}
    out = [f"# Spectral BRDF report: {survey.get('name', 'survey')}", ""]
    facts = []
    if survey.get("path"):
        facts.append(f"Survey file: `{survey['path']}`")
    if grid:
        facts.append(f"BRDF grid: {max(len(grid.get('theta_i_edges_deg') or [0]) - 1, 0)} incident "
                     f"ranges x {grid.get('theta_o_bins', _NA)} theta_o x "
                     f"{grid.get('phi_o_bins', _NA)} phi_o cells")
    bands = summary.get("bands") or {}
    if bands:
        rng = bands.get("range_nm")
        facts.append(f"Bands: {bands.get('count', _NA)}"
                     + (f" ({rng[0]:g}-{rng[1]:g} nm)" if rng else ""))
    for f in summary.get("flights") or []:
        facts.append(f"Flight {f.get('name', '?')}: sun elevation "
                     f"{_fmt(f.get('sun_elevation_deg'), '.2f')}°, azimuth "
                     f"{_fmt(f.get('sun_azimuth_deg'), '.2f')}°")
    out += [f"- {x}" for x in facts] + ([""] if facts else [])

    out += ["## Table 1. Number of samples extracted from the hyperspectral data", ""]
    rows = []
    for m in materials:
        discarded = m.get("discarded") or {}
        reasons = ", ".join(f"{k} {_fmt_int(v)}" for k, v in discarded.items()) or "none"
        rows.append([str(m["id"]), m["name"], _fmt_int(m.get("samples_used")),
                     _fmt_int(m.get("samples_segmented")), reasons])
    out += _table(["ID", "Description", "Number of samples", "Segmented", "Discarded"], rows) + [""]

    thetas = _theta_headers(summary, materials)
    out += ["## Table 2. Occupation (%) of the BRDF per incident light range, and overall coverage", ""]
    out += _table(["ID", "Description", *thetas, "Coverage"],
                  _by_theta_rows(materials, "coverage_pct", len(thetas))) + [""]
    out += ["## Table 3. Coverage (%) of normal vectors per incident light range, and overall", ""]
    out += _table(["ID", "Description", *thetas, "Coverage"],
                  _by_theta_rows(materials, "normal_coverage_pct", len(thetas))) + [""]

    out += ["## Table 4. Forecast BRDF occupation (%) with more flights", ""]
    rows = []
    for m in materials:
        fc = m.get("forecast_coverage_pct") or {}
        rows.append([str(m["id"]), m["name"], *(_fmt(fc.get(k), ".1f") for k in ("1", "2", "4"))])
    out += _table(["ID", "Description", "1", "2", "4"], rows) + [""]

    out += ["## Table 5. Maximum variance (%) per material after discarding outliers", ""]
    rows = [[str(m["id"]), m["name"], _fmt(m.get("max_trimmed_variance_pct"), ".1f"),
             _fmt(m.get("variability_ratio"), ".2f")] for m in materials]
    out += _table(["ID", "Description", "Maximum variance (%)", "Variability ratio (std/mean)"],
                  rows) + [""]

    if summary.get("validation") or any(m.get("validation") for m in materials):
        out += ["## Validation against the ground truth", ""]
        rows = []
        if summary.get("validation"):
            rows.append(_validation_row("overall", summary["validation"]))
        rows += [_validation_row(f"{m['id']} {m['name']}", m["validation"])
                 for m in materials if m.get("validation")]
        out += _table(["Scope", "Overall accuracy", "Kappa", "Normal error median (°)",
                       "Normal error p95 (°)", "BRDF rel. error median", "BRDF rel. error p95",
                       "Cells"], rows) + [""]

    out += _sky_section(summary, thetas)

    band_nm = bands.get("report_band_nm")
    band_text = f" at {band_nm:g} nm" if _num(band_nm) is not None else ""
    out += ["## Figures", "",
            "Figure 9: samples per cell (0-10) for each incident range; Figure 10: mean BRDF"
            f"{band_text} (grey: no samples). x: theta_o 0-90°, y: phi_o 0-360° upward.", ""]
    for m in materials:
        base = f"{MATERIALS_DIR}/{m['slug']}"
        out += [f"### {m['id']}. {m['name']}", "",
                f"![coverage of {m['name']}]({base}/{COVERAGE_PNG})", "",
                f"![BRDF of {m['name']}]({base}/{BRDF_BAND_PNG})", ""]
    return "\n".join(out)


# --------------------------------------------------------------------------------------------
# Plain text for the command line


def print_tables(summary: dict, stream=None) -> None:
    """Print Tables 1-5 and the validation (the command line's view of the summary)."""
    stream = stream or sys.stdout
    print(report_markdown(summary), file=stream)
    if summary.get("validation"):
        print(validation_text(summary), file=stream)


def _pct_text(v) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{100.0 * v:.2f} %"


def _deg_text(v) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.2f} deg"


def validation_text(summary: dict) -> str:
    """The validation against the ground truth as plain text (overall, then per material)."""
    v = summary.get("validation") or {}
    seg, nor, brdf = v.get("segmentation") or {}, v.get("normals") or {}, v.get("brdf") or {}
    acc, kappa = seg.get("overall_accuracy"), seg.get("kappa")
    lines = ["Validation against the ground truth",
             f"  segmentation: overall accuracy "
             f"{'n/a' if acc is None else f'{acc:.5f}'}, kappa "
             f"{'n/a' if kappa is None else f'{kappa:.4f}'} over {seg.get('pixels', 0):,} "
             "truly sunlit pixels",
             f"  normals on planar facets: median {_deg_text(nor.get('median_deg'))}, p95 "
             f"{_deg_text(nor.get('p95_deg'))} ({nor.get('count', 0):,} samples); all samples: "
             f"median {_deg_text((nor.get('all_samples') or {}).get('median_deg'))}",
             f"  BRDF cells (>= {brdf.get('min_samples', 10)} samples): median relative "
             f"error {_pct_text(brdf.get('median_relative_error'))}, p95 "
             f"{_pct_text(brdf.get('p95_relative_error'))} over {brdf.get('cells', 0):,} cells",
             "  per material:        normals median / p95      BRDF median / p95        cells"]
    per_class = seg.get("per_class") or {}
    for m in summary.get("materials") or []:
        mv = m.get("validation") or {}
        mn, mb = mv.get("normals") or {}, mv.get("brdf") or {}
        pc = per_class.get(str(m["id"])) or per_class.get(m["id"]) or {}
        pa = pc.get("producer_accuracy")
        lines.append(f"    {m['id']:>2} {m['name'][:18]:18s} "
                     f"{_deg_text(mn.get('median_deg')):>10} / "
                     f"{_deg_text(mn.get('p95_deg')):>10}   "
                     f"{_pct_text(mb.get('median_relative_error')):>8}"
                     f" / {_pct_text(mb.get('p95_relative_error')):>8}   {mb.get('cells', 0):>5}"
                     f"   (producer's accuracy {'n/a' if pa is None else f'{pa:.4f}'})")
    return "\n".join(lines)
