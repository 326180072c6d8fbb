# SPDX-License-Identifier: GPL-3.0-or-later
"""Render the imported tiny demo survey headless with Cycles (CPU) and check the picture.

An orthographic camera looks straight down on swath-1, so every render pixel maps to a known
ground position and the generator's truth rasters (sunlit mask, heights, labels) say what it
shows. The PNG is kept as a test artifact in tests/artifacts/ (gitignored).
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
import pytest
from PIL import Image

from spectral_brdf.core.io.cube import open_cube
from spectral_brdf.blender_properties import object_metadata

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
RES_X, RES_Y = 256, 80  # 64 m x 20 m at 0.25 m per render pixel (2.5 swath pixels)


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    from spectral_brdf.core.synthetic.config import SurveyConfig
    from spectral_brdf.core.synthetic.generate import generate_survey

    folder = tmp_path_factory.getbasetemp() / "demo-parent" / "tiny-seed0"
    if not (folder / "survey.toml").is_file():
        generate_survey(folder, SurveyConfig.preset("tiny", seed=0))
    return folder / "survey.toml"


def _render_top_view(swath_ob, path: Path) -> np.ndarray:
    scene = bpy.context.scene
    meta = object_metadata(swath_ob)
    width_m = meta["samples"] * meta["pixel_size_m"][0]
    cam_data = bpy.data.cameras.new("top")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = width_m
    cam_data.clip_end = 1000.0
    cam = bpy.data.objects.new("top", cam_data)
    cam.location = (swath_ob.location.x, swath_ob.location.y, swath_ob.location.z + 60.0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    r = scene.render
    r.engine = "CYCLES"
    r.resolution_x, r.resolution_y, r.resolution_percentage = RES_X, RES_Y, 100
    r.threads_mode, r.threads = "FIXED", 2
    r.image_settings.file_format = "PNG"
    r.image_settings.color_mode = "RGB"
    r.filepath = str(path)
    scene.cycles.device = "CPU"
    scene.cycles.samples = 8
    scene.cycles.use_denoising = False
    scene.cycles.seed = 0
    scene.view_settings.view_transform = "Standard"
    bpy.ops.render.render(write_still=True)
    return np.asarray(Image.open(path).convert("RGB"), dtype=np.float64) / 255.0


def _ground_positions(swath_ob):
    """Map (x, y) of every render pixel centre, (RES_Y, RES_X) each, row 0 at the top (north)."""
    origin = np.array(bpy.context.scene.spectral_brdf.origin_m, dtype=np.float64)
    meta = object_metadata(swath_ob)
    width_m = meta["samples"] * meta["pixel_size_m"][0]
    px = width_m / RES_X
    u = (np.arange(RES_X) + 0.5) * px - width_m / 2
    v = (np.arange(RES_Y) + 0.5) * px - RES_Y * px / 2
    x = swath_ob.location.x + origin[0] + u[None, :]
    y = swath_ob.location.y + origin[1] - v[:, None]
    return np.broadcast_to(x, (RES_Y, RES_X)), np.broadcast_to(y, (RES_Y, RES_X))


def test_cycles_render_of_the_demo_survey(addon, demo):
    assert bpy.ops.spectral_brdf.import_survey(filepath=str(demo)) == {"FINISHED"}
    swath = bpy.data.objects["swath-1"]
    ARTIFACTS.mkdir(exist_ok=True)
    out = ARTIFACTS / "render_demo.png"
    rgb = _render_top_view(swath, out)
    assert rgb.shape == (RES_Y, RES_X, 3) and out.is_file()
    lum = rgb @ np.array([0.2126, 0.7152, 0.0722])  # of the sRGB-encoded values: a ranking only

    assert lum.mean() > 0.1  # not black
    assert lum.std() > 0.03 and np.unique(np.round(lum, 2)).size > 20  # not uniform

    # What each pixel shows, from the truth rasters of swath-1 (same grid as the swath).
    truth = demo.parent / "truth"
    geometry = open_cube(truth / "swath-1_geometry.hdr")
    labels = open_cube(truth / "swath-1_labels.hdr").read_all()[:, :, 0]
    g = geometry.read_all()
    height, sunlit = g[:, :, 0], g[:, :, 5]
    x, y = _ground_positions(swath)
    col, row = geometry.transform.map_to_pixel(x, y)
    # every swath pixel within the render pixel's footprint (2.5 px wide) must agree
    rr = np.clip(np.floor(row).astype(int)[..., None] + np.array([-1, 0, 1]), 0, geometry.lines - 1)
    cc = np.clip(np.floor(col).astype(int)[..., None] + np.array([-1, 0, 1]), 0, geometry.samples - 1)
    win = (rr[..., :, None], cc[..., None, :])
    ground = (height[win] < np.min(height) + 0.3).all(axis=(-1, -2))
    lit = (sunlit[win] == 1).all(axis=(-1, -2))
    shade = (sunlit[win] == 0).all(axis=(-1, -2))
    lab = labels[win]
    same = (lab == lab[..., :1, :1]).all(axis=(-1, -2))
    main_label = np.bincount(lab[..., 1, 1][ground & shade & same].astype(int)).argmax()
    mat = same & ground & (lab[..., 1, 1] == main_label)
    assert (mat & lit).sum() > 100 and (mat & shade).sum() > 20
    lit_mean, shade_mean = lum[mat & lit].mean(), lum[mat & shade].mean()
    # the swath shows the cast shadows it was measured with: same material, darker in shadow
    assert shade_mean < 0.7 * lit_mean

    # roofs are point-cloud points above the swath plane: lit by the Sun lamp, they are not black
    roofs = (height[win] > np.min(height) + 3.0).all(axis=(-1, -2))
    print(f"render: mean {lum.mean():.3f}, std {lum.std():.3f}; label {main_label}: sunlit "
          f"{lit_mean:.3f} ({(mat & lit).sum()} px), shadow {shade_mean:.3f} ({(mat & shade).sum()} px); "
          f"roofs {lum[roofs].mean():.3f} ({roofs.sum()} px)")
    assert roofs.sum() > 50 and lum[roofs].mean() > 0.1
