# SPDX-License-Identifier: GPL-3.0-or-later
"""The results layout: atomic writer, brdf.npz / brdf.exr round trip, summary, report, figures."""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
from PIL import Image

from spectral_brdf.core import figures
from spectral_brdf.core.errors import InputError
from spectral_brdf.core.results import (LAYOUT_VERSION, MARKER_NAME, ResultsWriter, check_results_layout,
                                        exr_channel_name, read_material_brdf, read_summary,
                                        report_markdown)

TI = np.array([0.0, 20.0, 40.0, 60.0, 80.0])
TO = np.linspace(0.0, 90.0, 17)
PO = np.linspace(0.0, 360.0, 17)
WL = np.array([440.0, 550.5, 661.0, 661.2345, 700.125, 899.99])


def grid(seed: int = 0, bands=WL):
    rng = np.random.default_rng(seed)
    count = rng.integers(0, 14, size=(4, 16, 16)).astype(np.int64)
    count[0, :3, :] = 0
    mean = rng.uniform(0.0, 0.8, size=(4, 16, 16, len(bands))).astype(np.float32)
    std = rng.uniform(0.0, 0.1, size=mean.shape).astype(np.float32)
    return count, mean, std


def test_npz_and_exr_hold_the_same_grid(tmp_path: Path):
    count, mean, std = grid()
    out = tmp_path / "res"
    with ResultsWriter(out) as w:
        paths = w.write_material_brdf("red-roof-tile", WL, TI, TO, PO, count, mean, std,
                                      trimmed_mean=mean * 0.9, trimmed_std=std * 0.5,
                                      trimmed_count=count * 9 // 10, trim_fraction=0.1,
                                      material_name="red roof tile")
        w.write_summary({"materials": []})
    assert paths == {"npz": Path("materials/red-roof-tile/brdf.npz"),
                     "exr": Path("materials/red-roof-tile/brdf.exr")}
    a = read_material_brdf(out / paths["npz"])
    b = read_material_brdf(out / paths["exr"])
    assert a["count"].dtype == np.int64 and a["mean"].dtype == np.float32
    assert a["std"].dtype == np.float32 and a["wavelengths_nm"].dtype == np.float64
    np.testing.assert_array_equal(a["count"], count)
    np.testing.assert_array_equal(a["theta_o_edges_deg"], TO)
    empty = count == 0
    assert np.isnan(a["mean"][empty]).all() and np.isnan(a["std"][empty]).all()
    np.testing.assert_array_equal(a["mean"][~empty], mean[~empty])
    assert a["trim_fraction"] == 0.1 and a["layout_version"] == LAYOUT_VERSION
    assert set(a) == set(b)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    # a material folder reads as its npz
    assert read_material_brdf(out / "materials" / "red-roof-tile")["count"].sum() == count.sum()


def test_npz_keeps_the_mean_sample_angles(tmp_path: Path):
    count, mean, std = grid(1)
    rng = np.random.default_rng(3)
    angles = {"theta_i_mean_deg": rng.uniform(0, 80, count.shape),
              "theta_o_mean_deg": rng.uniform(0, 90, count.shape),
              "phi_o_mean_deg": rng.uniform(0, 360, count.shape)}
    out = tmp_path / "res"
    with ResultsWriter(out) as w:
        paths = w.write_material_brdf("granite", WL, TI, TO, PO, count, mean, std,
                                      mean_angles_deg=angles)
        w.write_summary({"materials": []})
    a = read_material_brdf(out / paths["npz"])
    empty = count == 0
    for key, values in angles.items():
        assert a[key].dtype == np.float32 and np.isnan(a[key][empty]).all()
        np.testing.assert_allclose(a[key][~empty], values[~empty], rtol=1e-6)
    with pytest.raises(ValueError, match="shape of count"):
        with ResultsWriter(tmp_path / "bad") as w:
            w.write_material_brdf("granite", WL, TI, TO, PO, count, mean, std,
                                  mean_angles_deg={"theta_i_mean_deg": np.zeros(3)})


def test_exr_follows_the_spectral_openexr_layout(tmp_path: Path):
    """Read the EXR with the OpenEXR package itself and parse its channel names with
    colour-science's implementation of Fichet et al. (2021)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # colour warns that matplotlib is absent
        from colour.io.fichet2021 import PATTERN_FICHET2021, match_groups_to_nm
    count, mean, std = grid(1)
    out = tmp_path / "res"
    with ResultsWriter(out) as w:
        w.write_material_brdf("tile", WL, TI, TO, PO, count, mean, std)
        w.write_summary({})
    exr = OpenEXR.File(str(out / "materials/tile/brdf.exr"), separate_channels=True)
    assert len(exr.parts) == 4
    reflective = re.compile(rf"^T\.*{PATTERN_FICHET2021}$")
    for i, part in enumerate(exr.parts):
        header = part.header
        assert header["spectralLayoutVersion"] == "1.0"
        assert header["brdfUnits"] == "1/sr"
        np.testing.assert_array_equal(header["thetaIRangeDeg"], TI[i:i + 2])
        assert json.loads(header["spectralBrdf"])["phi_o_edges_deg"] == PO.tolist()
        assert (part.width(), part.height()) == (16, 16)
        spectral = {}
        for name, channel in part.channels.items():
            m = reflective.match(name)
            if m:
                spectral[match_groups_to_nm(m.group(1), m.group(3) or "", m.group(4))] = channel
        np.testing.assert_allclose(sorted(spectral), WL, rtol=0, atol=1e-9)
        assert "T.661,00nm" in part.channels and "std.T.661,00nm" in part.channels
        assert "T.661,2345nm" in part.channels
        band = int(np.flatnonzero(WL == 661.0)[0])
        pixels = part.channels["T.661,00nm"].pixels
        assert pixels.dtype == np.float32  # FLOAT, not HALF
        want = np.where(count[i] == 0, np.nan, mean[i, :, :, band]).T  # rows phi_o, cols theta_o
        np.testing.assert_array_equal(pixels, want)
        np.testing.assert_array_equal(part.channels["std.T.661,00nm"].pixels,
                                      np.where(count[i] == 0, np.nan, std[i, :, :, band]).T)
        counts = part.channels["count"].pixels
        assert counts.dtype == np.uint32
        np.testing.assert_array_equal(counts, count[i].T)
    assert exr_channel_name(661.0) == "T.661,00nm"
    assert exr_channel_name(1000.0, "std") == "std.T.1000,00nm"


def test_failed_run_leaves_nothing(tmp_path: Path):
    count, mean, std = grid()
    out = tmp_path / "res"
    with pytest.raises(ZeroDivisionError):
        with ResultsWriter(out) as w:
            w.write_material_brdf("tile", WL, TI, TO, PO, count, mean, std)
            w.write_summary({})
            assert w.path.parent == tmp_path and w.path.name.startswith(".res.partial-")
            1 / 0
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(RuntimeError, match="summary.json"):
        with ResultsWriter(out) as w:
            w.write_report("# nothing")
    assert list(tmp_path.iterdir()) == []


def test_existing_folder_rules(tmp_path: Path):
    out = tmp_path / "res"
    with ResultsWriter(out) as w:
        w.write_summary({"materials": [{"name": "old"}]})
        w.write_report("# old")
    with pytest.raises(InputError) as info:
        ResultsWriter(out).open()
    assert str(info.value) == f"{out}: already exists; pass --overwrite to replace it"
    with ResultsWriter(out, overwrite=True) as w:
        w.write_summary({"materials": [{"name": "a"}]})
    assert sorted(p.name for p in out.iterdir()) == [MARKER_NAME, "summary.json"]
    assert [p.name for p in tmp_path.iterdir()] == ["res"]  # no temporary siblings left
    assert read_summary(out)["materials"] == [{"name": "a"}]
    assert json.loads((out / MARKER_NAME).read_text())["files"] == ["summary.json"]

    # a summary.json without the project's marker: not replaced
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    (legacy / "summary.json").write_text('{"layout_version": 1}')
    with pytest.raises(InputError, match="has no .spectral-brdf-results marker"):
        ResultsWriter(legacy, overwrite=True).open()
    assert (legacy / "summary.json").is_file()

    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "thesis.tex").write_text("x")
    with pytest.raises(InputError, match="is not a results folder .* refusing to replace it"):
        ResultsWriter(precious, overwrite=True).open()
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="exists and is not a folder"):
        ResultsWriter(tmp_path / "file", overwrite=True).open()
    with ResultsWriter(tmp_path / "deep" / "er" / "res") as w:  # parents are created
        w.write_summary({})
    assert (tmp_path / "deep" / "er" / "res" / "summary.json").is_file()


def test_summary_json_types_and_layout_version(tmp_path: Path):
    out = tmp_path / "res"
    summary = {"materials": [{"name": "tile", "samples_used": np.int64(5),
                              "coverage_pct": {"by_theta_i": np.array([1.5, np.nan]),
                                               "overall": np.float32(0.75)},
                              "discarded": {"shadow": 2}}],
               "validation": {"segmentation": {"per_class": {1: {"kappa": float("nan")}}}}}
    with ResultsWriter(out) as w:
        w.write_summary(summary)
    text = (out / "summary.json").read_text()
    data = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON {c}"))
    assert data["layout_version"] == LAYOUT_VERSION == check_results_layout(out)
    assert data["software"]["name"] == "spectral-brdf-capture"
    m = data["materials"][0]
    assert m["samples_used"] == 5 and m["coverage_pct"] == {"by_theta_i": [1.5, None], "overall": 0.75}
    assert data["validation"]["segmentation"]["per_class"] == {"1": {"kappa": None}}


@pytest.mark.parametrize("content, message", [
    (None, "is not a results folder (no summary.json)"),
    ('{"materials": []}', "was written by an older version of spectral-brdf"),
    ('{"layout_version": 0}', "has results layout 0, older than layout 1"),
    ('{"layout_version": 7}', "has results layout 7, newer than layout 1; update spectral-brdf"),
    ('{"layout_version": "1"}', "layout_version '1' is not an integer"),
    ("{not json", "is not valid JSON"),
])
def test_check_results_layout_rejects_other_layouts(tmp_path: Path, content, message):
    d = tmp_path / "old"
    d.mkdir()
    if content is not None:
        (d / "summary.json").write_text(content)
    with pytest.raises(InputError) as info:
        read_summary(d)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_reader_errors(tmp_path: Path):
    with pytest.raises(InputError, match="does not exist"):
        read_material_brdf(tmp_path / "brdf.npz")
    (tmp_path / "x.txt").write_text("x")
    with pytest.raises(InputError, match="neither a brdf.npz nor a brdf.exr"):
        read_material_brdf(tmp_path / "x.txt")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(InputError, match="missing wavelengths_nm"):
        read_material_brdf(tmp_path / "other.npz")
    (tmp_path / "bad.exr").write_bytes(b"not an exr")
    with pytest.raises(InputError, match="cannot be read as OpenEXR"):
        read_material_brdf(tmp_path / "bad.exr")
    OpenEXR.File({}, {"Y": np.zeros((2, 2), np.float32)}).write(str(tmp_path / "plain.exr"))
    with pytest.raises(InputError, match="not a brdf.exr of this layout"):
        read_material_brdf(tmp_path / "plain.exr")


def test_writer_rejects_bad_grids(tmp_path: Path):
    count, mean, std = grid()
    with ResultsWriter(tmp_path / "r") as w:
        with pytest.raises(ValueError, match="mean has shape"):
            w.write_material_brdf("t", WL, TI, TO, PO, count, mean[..., :2], std)
        with pytest.raises(ValueError, match="strictly increasing"):
            w.write_material_brdf("t", WL[::-1], TI, TO, PO, count, mean, std)
        with pytest.raises(ValueError, match="not a slug"):
            w.write_material_brdf("Red Tile", WL, TI, TO, PO, count, mean, std)
        w.write_summary({})


# -- the report ------------------------------------------------------------------------------

PAPER = {  # Tables 1-5 of Jurado et al. (2021) for the first two materials
    "survey": {"name": "Jurado 2021"},
    "grid": {"theta_i_edges_deg": [0, 20, 40, 60, 80], "theta_o_bins": 16, "phi_o_bins": 16},
    "bands": {"count": 200, "range_nm": [440, 900], "report_band_nm": 661},
    "materials": [
        {"id": 1, "name": "Red roof tile", "slug": "red-roof-tile", "samples_used": 56546,
         "samples_segmented": 60000, "discarded": {"shadow": 3000, "no_normal": 454},
         "coverage_pct": {"by_theta_i": [24, 38, 17, 7], "overall": 21},
         "normal_coverage_pct": {"by_theta_i": [12, 27, 16, 5], "overall": 15},
         "forecast_coverage_pct": {"1": 21, "2": 35, "4": 63},
         "max_trimmed_variance_pct": 45, "variability_ratio": 0.2},
        {"id": 2, "name": "Ceramic tile", "slug": "ceramic-tile", "samples_used": 11214,
         "coverage_pct": {"by_theta_i": [0, 18, 14, 1.5], "overall": 8},
         "normal_coverage_pct": {"by_theta_i": [0.7, 14, 6, 1], "overall": 5.8},
         "forecast_coverage_pct": {"1": 8, "2": 9, "4": 24},
         "max_trimmed_variance_pct": 15, "variability_ratio": 0.11,
         "validation": {"segmentation": {"overall_accuracy": 0.98, "kappa": 0.91},
                        "normals": {"median_deg": 1.234, "p95_deg": 5.5},
                        "brdf": {"median_relative_error": 0.0412, "p95_relative_error": 0.2,
                                 "cells": 321}}},
    ],
    "validation": {"segmentation": {"overall_accuracy": 0.95, "kappa": 0.9}},
}


def test_report_tables_render_the_paper_values():
    md = report_markdown(PAPER)
    lines = md.splitlines()
    assert lines[0] == "# Spectral BRDF report: Jurado 2021"
    assert "| 1 | Red roof tile | 56,546 | 60,000 | shadow 3,000, no_normal 454 |" in lines
    assert "| 2 | Ceramic tile | 11,214 | n/a | none |" in lines
    assert "| ID | Description | θ1 [0°, 20°] | θ2 [20°, 40°] | θ3 [40°, 60°] | θ4 [60°, 80°] | Coverage |" in lines
    assert "| 1 | Red roof tile | 24.0 | 38.0 | 17.0 | 7.0 | 21.0 |" in lines  # Table 2
    assert "| 2 | Ceramic tile | 0.7 | 14.0 | 6.0 | 1.0 | 5.8 |" in lines  # Table 3
    assert "| 1 | Red roof tile | 21.0 | 35.0 | 63.0 |" in lines  # Table 4
    assert "| 2 | Ceramic tile | 15.0 | 0.11 |" in lines  # Table 5
    assert "| overall | 0.950 | 0.900 | n/a | n/a | n/a | n/a | n/a |" in lines
    assert "| 2 Ceramic tile | 0.980 | 0.910 | 1.23 | 5.50 | 0.041 | 0.200 | 321 |" in lines
    assert "![coverage of Red roof tile](materials/red-roof-tile/coverage.png)" in lines
    assert "![BRDF of Ceramic tile](materials/ceramic-tile/brdf_band.png)" in lines
    for n in range(1, 6):
        assert sum(1 for line in lines if line.startswith(f"## Table {n}.")) == 1


def test_report_tolerates_partial_summaries():
    md = report_markdown({"materials": {"a|b": {"samples_used": 3}}})
    assert "| 1 | a\\|b | 3 | n/a | none |" in md  # pipes escaped; dict form accepted
    assert "materials/a-b/coverage.png" in md
    assert "Validation" not in report_markdown({})


# -- figures ---------------------------------------------------------------------------------

def test_colormap_anchor_colours():
    np.testing.assert_array_equal(figures.colormap([0.0, 0.5, 1.0, 2.0, np.nan]),
                                  [[68, 1, 84], [33, 145, 140], [253, 231, 37], [253, 231, 37],
                                   [68, 1, 84]])


def test_coverage_png_cell_colours(tmp_path: Path):
    count = np.zeros((4, 16, 16), np.int64)
    count[0, 0, 0] = 5
    count[1, 15, 15] = 10
    count[2, 3, 7] = 25
    count[3, 8, 1] = 1
    out = tmp_path / "res"
    with ResultsWriter(out) as w:
        mean = np.full((4, 16, 16, 3), 0.1, np.float32)
        paths = w.write_material_figures("tile", count, mean, [500.0, 660.0, 700.0], TI)
        w.write_summary({})
    image = np.asarray(Image.open(out / paths["coverage"]).convert("RGB"))
    layout = figures.panel_layout(count.shape)
    assert image.shape == (layout.size[1], layout.size[0], 3)

    def cell(i, t, p):
        x0, y0, x1, y1 = layout.cell_box(i, t, p)
        block = image[y0:y1, x0:x1].reshape(-1, 3)
        assert (block == block[0]).all(), "a cell is one flat colour"
        return tuple(block[0])

    assert cell(0, 0, 0) == (33, 145, 140)  # 5 samples: the middle of the 0-10 scale
    assert cell(1, 15, 15) == (253, 231, 37)  # 10
    assert cell(2, 3, 7) == (253, 231, 37)  # 25 saturates
    assert cell(0, 1, 0) == (68, 1, 84)  # 0
    assert cell(3, 8, 1) == tuple(figures.colormap(0.1))
    # phi_o bin 0 is the bottom row, theta_o bin 0 the left column of the panel
    x0, y0 = layout.panel_origin(0)
    assert layout.cell_box(0, 0, 0) == (x0, y0 + 15 * 12, x0 + 12, y0 + 16 * 12)


def test_brdf_band_png_picks_the_nearest_band_and_flags_empty_cells():
    count = np.ones((4, 16, 16), np.int64)
    count[1, 2, 3] = 0
    wl = np.array([500.0, 659.5, 662.8, 700.0])
    mean = np.zeros((4, 16, 16, 4), np.float32)
    mean[..., 1] = 0.2
    mean[2, 5, 5, 1] = 0.4  # the maximum of band 1 (659.5 nm, nearest to 661)
    mean[0, 0, 0, 1] = 0.0
    mean[3, 4, 4, 1] = np.nan  # counted but no value: flagged too
    mean[1, 2, 3, 1] = 9.0  # an empty cell does not set the scale
    image, band, vmax = figures.brdf_band_image(mean, count, wl, TI, report_band_nm=661.0)
    assert band == 1 and vmax == pytest.approx(0.4)
    px = np.asarray(image)
    layout = figures.panel_layout(count.shape)

    def at(i, t, p):
        x, y = layout.cell_centre(i, t, p)
        return tuple(px[y, x])

    assert at(2, 5, 5) == (253, 231, 37)
    assert at(0, 1, 1) == (33, 145, 140)  # 0.2 / 0.4
    assert at(0, 0, 0) == (68, 1, 84)
    assert at(1, 2, 3) == figures.EMPTY_RGB
    assert at(3, 4, 4) == figures.EMPTY_RGB
    assert figures.EMPTY_RGB not in {tuple(c) for c in figures.colormap(np.linspace(0, 1, 1001))}


# -- label rasters ---------------------------------------------------------------------------

def test_label_raster_is_an_envi_classification(tmp_path: Path):
    import spectral

    from spectral_brdf.core.io import envi
    from spectral_brdf.core.io.georef import Affine

    labels = (np.arange(12 * 7).reshape(12, 7) % 4).astype(np.uint8)
    transform = Affine(600000.0, 0.1, 0.0, 4500100.0, 0.0, -0.1)
    out = tmp_path / "res"
    with ResultsWriter(out) as w:
        rel = w.write_label_raster("Swath 1", labels, transform=transform,
                                   class_names=["red roof tile", "ceramic tile", "pavement"],
                                   class_colors=[[1, 0, 0], [0, 1, 0], [0, 0, 1]])
        w.write_summary({})
    assert rel == Path("labels/swath-1_labels.hdr")
    cube = envi.open_envi(out / rel)  # the project's reader
    assert cube.shape == (12, 7, 1) and cube.transform == transform
    np.testing.assert_array_equal(cube.read_rows(0, 12)[..., 0], labels)
    peer = spectral.open_image(str(out / rel))  # Spectral Python
    np.testing.assert_array_equal(peer.read_band(0), labels)
    assert peer.metadata["file type"] == "ENVI Classification"
    assert peer.metadata["class names"] == ["Unclassified", "red roof tile", "ceramic tile", "pavement"]
    assert [int(v) for v in peer.metadata["class lookup"]] == [0, 0, 0, 255, 0, 0, 0, 255, 0, 0, 0, 255]


def test_overwrite_refuses_and_lists_a_users_file(tmp_path: Path):
    """Issue 11: --overwrite deleted a file the user had put inside the old results folder."""
    out = tmp_path / "res"
    with ResultsWriter(out) as w:
        w.write_summary({"materials": []})
        w.write_report("# old")
    (out / "my notes.txt").write_text("precious")
    (out / "materials").mkdir()
    (out / "materials" / "sketch.png").write_bytes(b"x")
    (out / "materials" / "a" ).mkdir()
    (out / "materials" / "a" / "fit.json").write_text("{}")  # the project's fitting output
    with pytest.raises(InputError) as info:
        ResultsWriter(out, overwrite=True).open()
    assert str(info.value) == (f"{out}: holds files spectral-brdf did not write (materials/"
                               "sketch.png, my notes.txt); refusing to replace it: move them "
                               "out or choose another --out")
    assert (out / "my notes.txt").read_text() == "precious"
    (out / "my notes.txt").unlink()
    (out / "materials" / "sketch.png").unlink()
    with ResultsWriter(out, overwrite=True) as w:  # only the project's files are left
        w.write_summary({"materials": [{"name": "new"}]})
    assert read_summary(out)["materials"] == [{"name": "new"}]


def test_stale_scratch_of_a_dead_process_is_removed(tmp_path: Path):
    import subprocess
    import sys

    from spectral_brdf.core import folders

    # a scratch folder locked by a process that has exited, one by this live process, one
    # without a lock (not provably the project's), and a user's folder with a similar name
    child = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                           capture_output=True, text=True, check=True)
    dead_pid = int(child.stdout)
    dead = tmp_path / ".res.partial-dead"
    dead.mkdir()
    (dead / folders.LOCK_NAME).write_text(json.dumps(
        {"program": "spectral-brdf", "host": __import__("socket").gethostname(),
         "pid": dead_pid, "start": "1"}))
    samples = tmp_path / ".spectral-brdf-samples-dead"
    samples.mkdir()
    (samples / folders.LOCK_NAME).write_text((dead / folders.LOCK_NAME).read_text())
    live = folders.make_scratch(tmp_path, ".res.partial-")
    reused = tmp_path / ".res.old-reused"  # this PID, but another start time: a reused PID
    reused.mkdir()
    (reused / folders.LOCK_NAME).write_text(json.dumps(
        {"program": "spectral-brdf", "host": __import__("socket").gethostname(),
         "pid": __import__("os").getpid(), "start": "0"}))
    unlocked = tmp_path / ".res.partial-nolock"
    unlocked.mkdir()
    mine = tmp_path / ".res.partial-user"
    mine.mkdir()
    (mine / "data.txt").write_text("x")
    with ResultsWriter(tmp_path / "res") as w:
        w.write_summary({})
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted(["res", live.name, unlocked.name, mine.name])
    assert folders.lock_is_live(folders.read_lock(live))
