# SPDX-License-Identifier: GPL-3.0-or-later
"""Cycles renders of the Measured + fit mode (5): the measured cell where the grid has one, the
fitted Principled elsewhere, optionally tinted (same bench as tests/blender/test_shading_render.py)."""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
from test_shading_render import (STRENGTH_W_M2, _best_cells, _cell_geometry, aim_camera,  # noqa: F401
                                 aim_sun, bench, render, results, rgb_of, show,
                                 smooth_sphere)

MEASURED_FIT = 5


def _table(bench, b):
    from spectral_brdf.core.results import read_material_brdf

    return read_material_brdf(Path(bench["scene"].spectral_brdf.results_dir) / "materials" / b.slug)


def test_measured_cells_show_the_table_and_empty_cells_the_fit(bench, tmp_path):  # noqa: F811
    from spectral_brdf.operators.shader_nodes import MODES

    assert MODES[MEASURED_FIT] == "Measured + fit"
    measured = filled = 0
    worst = {"measured": 0.0, "filled": 0.0}
    for b in bench["built"]:
        table = _table(bench, b)
        wl = table["wavelengths_nm"]
        for i in range(3):
            if table["count"][i].max() >= 3:  # the most sampled cell: the table's value
                cell = _best_cells(table, (i,))[0]
                w_i, w_o = _cell_geometry(table, cell)
                aim_sun(bench["sun"], w_i)
                aim_camera(bench["cam"], w_o)
                show(bench, b, MEASURED_FIT)
                px = render(bench["scene"], tmp_path / "m.exr").mean(axis=(0, 1))
                expected = rgb_of(table["mean"][cell].astype(np.float64), wl) * STRENGTH_W_M2 * w_i[2]
                np.testing.assert_allclose(px, expected, rtol=1e-5, err_msg=f"{b.name} {cell}")
                worst["measured"] = max(worst["measured"], float(np.max(np.abs(px / expected - 1))))
                measured += 1
            empty = np.argwhere(table["count"][i] == 0)
            if len(empty) == 0:
                continue
            # an empty cell away from grazing views: the fitted render (the same Principled)
            t, p = min(empty.tolist(), key=lambda tp: (abs(tp[0] - 4), tp[1]))
            w_i, w_o = _cell_geometry(table, (i, t, p))
            aim_sun(bench["sun"], w_i)
            aim_camera(bench["cam"], w_o)
            show(bench, b, 0)
            fitted = render(bench["scene"], tmp_path / "f.exr").mean(axis=(0, 1))
            show(bench, b, MEASURED_FIT)
            px = render(bench["scene"], tmp_path / "mf.exr").mean(axis=(0, 1))
            assert np.all(fitted > 0) and not np.allclose(px, [1.0, 0.0, 1.0])
            np.testing.assert_allclose(px, fitted, rtol=1e-5, err_msg=f"{b.name} {(i, t, p)}")
            worst["filled"] = max(worst["filled"], float(np.max(np.abs(px / fitted - 1))))
            filled += 1
    assert measured >= 6 and filled >= 6
    print(f"Measured + fit: {measured} measured, {filled} filled cells; largest deviation", worst)


def test_fill_tint_colours_only_the_fit(bench, tmp_path):  # noqa: F811
    from spectral_brdf.operators.shader_nodes import group_node

    b = next(x for x in bench["built"] if (_table(bench, x)["count"][1] == 0).any()
             and _table(bench, x)["count"][1].max() >= 3)
    table = _table(bench, b)
    node = group_node(b.material)
    t, p = np.argwhere(table["count"][1] == 0)[0]
    w_i, w_o = _cell_geometry(table, (1, t, p))
    aim_sun(bench["sun"], w_i)
    aim_camera(bench["cam"], w_o)
    show(bench, b, MEASURED_FIT)
    plain = render(bench["scene"], tmp_path / "p.exr").mean(axis=(0, 1))
    node.inputs["Fill Tint"].default_value = (1.0, 0.25, 0.25, 1.0)
    tinted = render(bench["scene"], tmp_path / "t.exr").mean(axis=(0, 1))
    np.testing.assert_allclose(tinted[0], plain[0], rtol=0.02)
    assert np.all(tinted[1:] < 0.5 * plain[1:]), (plain, tinted)
    # a measured cell is not tinted
    cell = _best_cells(table, (1,))[0]
    w_i, w_o = _cell_geometry(table, cell)
    aim_sun(bench["sun"], w_i)
    aim_camera(bench["cam"], w_o)
    px = render(bench["scene"], tmp_path / "c.exr").mean(axis=(0, 1))
    expected = rgb_of(table["mean"][cell].astype(np.float64), table["wavelengths_nm"]) \
        * STRENGTH_W_M2 * w_i[2]
    np.testing.assert_allclose(px, expected, rtol=0.02)
    node.inputs["Fill Tint"].default_value = (1.0, 1.0, 1.0, 1.0)


def test_sphere_is_no_longer_mostly_magenta(bench, tmp_path):  # noqa: F811
    """The artist's view: a smooth sphere under the survey-like sun, Measured vs Measured + fit
    (kept as tests/artifacts/shading_sphere_measured.png and shading_sphere_measured_fit.png)."""
    from test_shading_render import ARTIFACTS, render_setup

    from spectral_brdf.operators.shader_nodes import group_node

    b = next(x for x in bench["built"] if x.name == "vegetation")
    scene = bench["scene"]
    bench["plane"].hide_render = True
    smooth_sphere(scene, b.material)
    aim_sun(bench["sun"], np.array([0.3, -0.4, 0.87]) / np.linalg.norm([0.3, -0.4, 0.87]))
    cam = bench["cam"]
    cam.data.ortho_scale = 2.2
    aim_camera(cam, np.array([0.0, -0.5, 0.87]) / np.linalg.norm([0.0, -0.5, 0.87]), distance=10.0)
    size = 96
    render_setup(scene, (size, size), samples=4)
    c = (np.arange(size) + 0.5) / size * 2.2 - 1.1
    u, v = np.meshgrid(c, -c)
    disc = u * u + v * v < 0.95 ** 2
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    magenta = {}
    for mode, label in ((1, "measured"), (MEASURED_FIT, "measured_fit")):
        group_node(b.material).inputs["Mode"].default_value = mode
        px = render(scene, tmp_path / f"{label}.exr")
        flagged = (px[..., 0] > 0.9) & (px[..., 1] < 0.05) & (px[..., 2] > 0.9)
        magenta[label] = float(flagged[disc].mean())
        scene.render.image_settings.file_format = "PNG"
        scene.render.image_settings.color_depth = "8"
        scene.render.filepath = str(ARTIFACTS / f"shading_sphere_{label}.png")
        bpy.ops.render.render(write_still=True)
        scene.render.image_settings.file_format = "OPEN_EXR"
        scene.render.image_settings.color_depth = "32"
    print("magenta fraction of the sphere:", magenta)
    assert magenta["measured"] > 0.5, magenta
    assert magenta["measured_fit"] == 0.0, magenta
