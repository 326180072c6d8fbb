# SPDX-License-Identifier: GPL-3.0-or-later
"""SAM on a real scene: the EnMAP L2A Potsdam tiles of ../shared/data/enmap-potsdam-geotiff.

Usage (from the repository root, the package importable as ``spectral_brdf``)::

    python tools/enmap_segmentation.py [DATA_DIR] [--seed 0] [--seeds 10]

prints the tables of docs/SEGMENTATION.md ("A real scene: EnMAP over Potsdam");
``tests/test_enmap_segmentation.py`` recomputes and asserts them.

Method (docs/SEGMENTATION.md):

* the 4 tiles (32 x 32 px, 30 m, 224 bands) are read with the project's GeoTIFF reader
  (``core.io.cube.open_cube``: reflectance x 1e-4, nodata -32768 -> NaN, per-band ``bbl``);
* bands: every band that is not marked bad in ``bbl`` and lies outside the two water-vapour
  windows ``WATER_VAPOUR_NM`` (``core.bands.band_subset``);
* the labelled pixels (label 1-5; 0 is unlabelled) of the four tiles are pooled and split per
  class with ``numpy.random.default_rng(seed)``: a random half (the floor of n/2) gives the
  class's reference, the mean spectrum; the other half is scored;
* every tile is classified with ``core.sam.classify`` against the five references with no
  threshold (pi/2: the nearest reference wins), and the scored pixels give the confusion
  matrix, overall accuracy, Cohen's kappa and per-class producer's / user's accuracy
  (``core.validation.scores_from_confusion``).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spectral_brdf.core import bands as bands_mod
from spectral_brdf.core import sam, validation
from spectral_brdf.core.io.cube import open_cube

TILES = ("96_0", "128_0", "96_32", "128_32")
# Label ids of the tiles: the category order of the EnMAP-Box style
# enmapbox/exampledata/landcover_potsdam_polygon.level_3.qml (roof, pavement, low vegetation,
# tree, soil, water), which "Rasterize categorized vector layer" numbers from 1; 0 = unlabelled.
# Water (6) occurs only in the full map, not in these four tiles.
CLASSES = {1: "roof", 2: "pavement", 3: "low vegetation", 4: "tree", 5: "soil", 6: "water"}
# Water-vapour absorption (nm): EnMAP's 1331-1391 nm bands are nodata and marked bad in bbl;
# the bands left at the edges of both windows are dominated by the atmospheric correction.
WATER_VAPOUR_NM = ((1340.0, 1480.0), (1790.0, 1990.0))
# The readme's level 2: roof and pavement merged into "impervious" (label 1).
LEVEL_2 = {1: 1, 2: 1, 3: 3, 4: 4, 5: 5, 6: 6}


@dataclass(frozen=True)
class Scene:
    cubes: tuple
    labels: np.ndarray  # (tiles, rows, cols) int64
    band_idx: np.ndarray
    wavelengths_nm: np.ndarray


def load_scene(data_dir) -> Scene:
    """Open the tiles and their labels; choose the bands (bbl and the water-vapour windows)."""
    data_dir = Path(data_dir)
    cubes, labels = [], []
    for t in TILES:
        cube = open_cube(data_dir / "images" / f"enmap_potsdam_tile_{t}.tif")
        lab = open_cube(data_dir / "labels" / f"enmap_potsdam_tile_{t}.tif")
        if cube.transform != lab.transform or (cube.lines, cube.samples) != (lab.lines,
                                                                             lab.samples):
            raise ValueError(f"tile {t}: image and labels are not on one grid")
        cubes.append(cube)
        labels.append(np.nan_to_num(lab.read_rows(0, lab.lines)[..., 0]).astype(np.int64))
    wl = np.asarray(cubes[0].wavelengths_nm, dtype=np.float64)
    bad = np.zeros(wl.size, dtype=bool) if cubes[0].bad_bands is None else \
        np.asarray(cubes[0].bad_bands, dtype=bool).copy()
    for lo, hi in WATER_VAPOUR_NM:
        bad |= (wl >= lo) & (wl <= hi)
    band_idx = bands_mod.band_subset(wl, None, bad)
    return Scene(tuple(cubes), np.stack(labels), band_idx, wl[band_idx])


def _pixels(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Spectra (N, nb), labels (N,) and (tile, row, col) (N, 3) of the labelled valid pixels."""
    spectra, labels, where = [], [], []
    for k, cube in enumerate(scene.cubes):
        block = cube.read_rows(0, cube.lines, bands=scene.band_idx)
        lab = scene.labels[k]
        valid = (lab > 0) & np.isfinite(block).all(axis=2) & (np.abs(block).sum(axis=2) > 0)
        rr, cc = np.nonzero(valid)
        spectra.append(block[rr, cc].astype(np.float64))
        labels.append(lab[rr, cc])
        where.append(np.column_stack([np.full(rr.size, k), rr, cc]))
    return np.concatenate(spectra), np.concatenate(labels), np.concatenate(where)


def split_half(labels: np.ndarray, seed: int) -> np.ndarray:
    """True for the reference half of each class (floor(n/2) pixels drawn with ``seed``)."""
    rng = np.random.default_rng(seed)
    ref = np.zeros(labels.size, dtype=bool)
    for c in np.unique(labels):
        idx = np.nonzero(labels == c)[0]
        pick = rng.permutation(idx.size)[: idx.size // 2]
        ref[idx[pick]] = True
    return ref


def evaluate(data_dir, seed: int = 0, scene: Scene | None = None, groups: dict | None = None
             ) -> dict:
    """Segment the tiles with SAM against labelled-pixel references and score the other half.

    ``groups`` (label -> label) merges classes before the split (e.g. :data:`LEVEL_2`).

    Returns
    -------
    dict with ``overall_accuracy``, ``kappa``, ``per_class`` (label -> producer's / user's
    accuracy, reference and scored pixel counts), ``confusion`` (truth rows, prediction
    columns, in the order of ``classes``), ``classes``, ``bands_used``, ``seed``, and
    ``references`` (classes, nb) and ``wavelengths_nm``.
    """
    scene = scene or load_scene(data_dir)
    spectra, labels, where = _pixels(scene)
    if groups is not None:
        labels = np.array([groups[int(v)] for v in labels], dtype=np.int64)
    classes = [int(c) for c in np.unique(labels)]
    ref_mask = split_half(labels, seed)
    refs = np.stack([spectra[ref_mask & (labels == c)].mean(axis=0) for c in classes])
    predicted = np.zeros(labels.size, dtype=np.int64)
    for k, cube in enumerate(scene.cubes):
        result = sam.classify(cube, refs, np.full(len(classes), math.pi / 2),
                              bands=scene.band_idx, rows_per_chunk=cube.lines,
                              material_names=[str(c) for c in classes])
        mine = where[:, 0] == k
        lab = result.labels[where[mine, 1], where[mine, 2]].astype(np.int64)
        # SAM's label i + 1 is reference i, i.e. class classes[i]
        predicted[mine] = np.where(lab > 0, np.asarray(classes)[np.maximum(lab - 1, 0)], 0)
    test = ~ref_mask
    truth, pred = labels[test], predicted[test]
    index = {c: i for i, c in enumerate(classes)}
    k = len(classes)
    confusion = np.zeros((k, k), dtype=np.int64)
    pairs, counts = np.unique(np.column_stack([truth, pred]), axis=0, return_counts=True)
    for (t, p), n in zip(pairs, counts):
        confusion[index[int(t)], index[int(p)]] = n
    scores = validation.scores_from_confusion(confusion, classes)
    per_class = {}
    for c in classes:
        pc = scores["per_class"][c]
        name = "impervious" if groups is not None and c == 1 else CLASSES.get(c, str(c))
        per_class[c] = {"name": name,
                        "producer_accuracy": pc["producer_accuracy"],
                        "user_accuracy": pc["user_accuracy"],
                        "reference_pixels": int((ref_mask & (labels == c)).sum()),
                        "scored_pixels": int((test & (labels == c)).sum())}
    return {"seed": int(seed), "overall_accuracy": float(scores["overall_accuracy"]),
            "kappa": float(scores["kappa"]), "per_class": per_class,
            "confusion": confusion.tolist(), "classes": classes,
            "bands_used": int(scene.band_idx.size), "references": refs,
            "wavelengths_nm": scene.wavelengths_nm}


def class_indices(scene: Scene) -> dict:
    """Per class: mean NDVI (860 / 660 nm) and mean reflectance at 660 nm of its pixels; a
    plausibility check of the label ids (trees and low vegetation are green, roofs and
    pavement are not)."""
    spectra, labels, _ = _pixels(scene)
    wl = scene.wavelengths_nm
    red = int(np.argmin(np.abs(wl - 660.0)))
    nir = int(np.argmin(np.abs(wl - 860.0)))
    out = {}
    for c in np.unique(labels):
        s = spectra[labels == c]
        out[int(c)] = {"ndvi": float(np.mean((s[:, nir] - s[:, red]) / (s[:, nir] + s[:, red]))),
                       "red": float(np.mean(s[:, red]))}
    return out


def markdown(result: dict, spread: list[dict] | None = None) -> str:
    """The tables of docs/SEGMENTATION.md."""
    lines = [f"Seed {result['seed']}, {result['bands_used']} bands: overall accuracy "
             f"**{result['overall_accuracy']:.3f}**, Cohen's kappa **{result['kappa']:.3f}**"]
    if spread:
        oa = [r["overall_accuracy"] for r in spread]
        ka = [r["kappa"] for r in spread]
        lines[0] += (f" (seeds 0-{len(spread) - 1}: OA {min(oa):.3f}-{max(oa):.3f}, kappa "
                     f"{min(ka):.3f}-{max(ka):.3f})")
    lines += ["", "| class | reference px | scored px | producer's accuracy | user's accuracy |",
              "|---|---:|---:|---:|---:|"]
    for c, pc in result["per_class"].items():
        ua = pc["user_accuracy"]
        lines.append(f"| {c} {pc['name']} | {pc['reference_pixels']} | {pc['scored_pixels']} | "
                     f"{pc['producer_accuracy']:.3f} | "
                     f"{'n/a' if not np.isfinite(ua) else f'{ua:.3f}'} |")
    names = [f"{c} {result['per_class'][c]['name']}" for c in result["classes"]]
    lines += ["", "Confusion (rows: label, columns: SAM):", "",
              "| | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    for name, row in zip(names, result["confusion"]):
        lines.append(f"| {name} | " + " | ".join(str(v) for v in row) + " |")
    angles = np.degrees(sam.spectral_angles(result["references"], result["references"]))
    lines += ["", "Spectral angles between the references (deg):", "",
              "| | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    for name, row in zip(names, angles):
        lines.append(f"| {name} | " + " | ".join(f"{v:.1f}" for v in row) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("data_dir", nargs="?",
                        default=str(Path(__file__).resolve().parents[1].parent / "shared" / "data"
                                    / "enmap-potsdam-geotiff"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seeds", type=int, default=10, help="seeds for the spread")
    args = parser.parse_args(argv)
    scene = load_scene(args.data_dir)
    result = evaluate(args.data_dir, args.seed, scene)
    spread = [evaluate(args.data_dir, s, scene) for s in range(args.seeds)]
    print(markdown(result, spread))
    print("\nLevel 2 (roof + pavement = impervious):\n")
    print(markdown(evaluate(args.data_dir, args.seed, scene, LEVEL_2),
                   [evaluate(args.data_dir, s, scene, LEVEL_2) for s in range(args.seeds)]))
    print()
    for c, v in class_indices(scene).items():
        print(f"class {c} {CLASSES.get(c, c)}: mean NDVI {v['ndvi']:.3f}, R(660) {v['red']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
