# SPDX-License-Identifier: GPL-3.0-or-later
"""SAM on a real scene: 4 EnMAP L2A tiles over Potsdam against their land-cover labels.

Recomputes the figures of docs/SEGMENTATION.md ("A real scene: EnMAP over Potsdam") with
tools/enmap_segmentation.py (the project's GeoTIFF reader and SAM classifier) and pins them:
they are a measurement, not a target, so the bounds are tight around what was measured and a
change in the reader, the band selection or SAM shows up here.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

TOOL = Path(__file__).resolve().parents[1] / "tools" / "enmap_segmentation.py"


@pytest.fixture(scope="module")
def tool():
    spec = importlib.util.spec_from_file_location("enmap_segmentation", TOOL)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def scene(tool, shared_data):
    return tool.load_scene(shared_data / "enmap-potsdam-geotiff")


def test_bad_and_water_vapour_bands_are_excluded(tool, scene):
    cube = scene.cubes[0]
    assert cube.bad_bands is not None and int(cube.bad_bands.sum()) == 6  # the bbl of the file
    assert not cube.bad_bands[scene.band_idx].any()
    wl = scene.wavelengths_nm
    for lo, hi in tool.WATER_VAPOUR_NM:
        assert not ((wl >= lo) & (wl <= hi)).any()
    assert scene.band_idx.size == 210
    # the bands kept hold no nodata over the labelled pixels (the bad ones are all -32768)
    spectra, labels, _ = tool._pixels(scene)
    assert np.isfinite(spectra).all()
    assert labels.size == int((scene.labels > 0).sum()) == 2110  # every labelled pixel is valid
    block = cube.read_rows(0, cube.lines)
    assert np.isnan(block[..., cube.bad_bands]).all()


def test_label_ids_are_the_level_3_classes(tool, scene):
    """1 roof, 2 pavement, 3 low vegetation, 4 tree, 5 soil: the style's category order;
    checked on the spectra: the vegetation classes are green, trees the greenest and darkest
    in the red, roofs and pavement the least green."""
    idx = tool.class_indices(scene)
    assert set(idx) == {1, 2, 3, 4, 5}
    ndvi = {c: v["ndvi"] for c, v in idx.items()}
    assert ndvi[4] > ndvi[3] > ndvi[5] > max(ndvi[1], ndvi[2])
    assert idx[4]["red"] == min(v["red"] for v in idx.values())


def test_split_is_seeded_and_disjoint(tool, scene):
    _, labels, _ = tool._pixels(scene)
    a = tool.split_half(labels, 0)
    assert np.array_equal(a, tool.split_half(labels, 0))
    assert not np.array_equal(a, tool.split_half(labels, 1))
    for c in np.unique(labels):
        n = int((labels == c).sum())
        assert int((a & (labels == c)).sum()) == n // 2


def test_enmap_sam_figures(tool, scene, shared_data):
    r = tool.evaluate(shared_data / "enmap-potsdam-geotiff", 0, scene)
    print(tool.markdown(r))
    assert r["bands_used"] == 210
    assert np.isfinite(r["references"]).all()
    assert sum(map(sum, r["confusion"])) == 1057  # the scored half
    assert r["overall_accuracy"] == pytest.approx(0.4560, abs=0.002)
    assert r["kappa"] == pytest.approx(0.2711, abs=0.003)
    expected = {1: (0.500, 0.239), 2: (0.193, 0.209), 3: (0.379, 0.745), 4: (0.794, 0.650),
                5: (0.053, 0.005)}
    for c, (pa, ua) in expected.items():
        assert r["per_class"][c]["producer_accuracy"] == pytest.approx(pa, abs=0.005), c
        assert r["per_class"][c]["user_accuracy"] == pytest.approx(ua, abs=0.005), c
    # roof and pavement are nearly the same direction at 30 m (0.4 deg apart): SAM cannot
    # tell them apart; tree is the most distinct class
    from spectral_brdf.core.sam import spectral_angles
    ang = np.degrees(spectral_angles(r["references"], r["references"]))
    assert ang[0, 1] < 1.0
    assert ang[3].sum() == ang.sum(axis=1).max()


def test_enmap_sam_spread_over_seeds_and_level_2(tool, scene, shared_data):
    d = shared_data / "enmap-potsdam-geotiff"
    oa = [tool.evaluate(d, s, scene)["overall_accuracy"] for s in range(10)]
    assert 0.425 < min(oa) and max(oa) < 0.515
    l2 = tool.evaluate(d, 0, scene, tool.LEVEL_2)
    assert l2["overall_accuracy"] == pytest.approx(0.528, abs=0.003)
    assert l2["kappa"] == pytest.approx(0.354, abs=0.003)
    assert l2["per_class"][1]["producer_accuracy"] == pytest.approx(0.687, abs=0.005)
