# SPDX-License-Identifier: GPL-3.0-or-later
"""The shading node math on the oldest and the newest Blender: bpy 4.2 LTS and bpy 5.1.

In a subprocess with each interpreter (.venv-bpy42, .venv-bpy51, made by tools/setup.sh; they
hold bpy and numpy only), a node group is built from an atlas of known random cells, a plane
is rendered with Cycles under a Sun lamp at random angles in every mode, and each pixel is
compared with the numpy twins (core.atlas.shade_measured, core.brdf_models). The same math on
the project's Blender 5.0 is tests/blender/test_shading_render.py.
"""

from __future__ import annotations

import json
import os
import subprocess
import textwrap
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]

SCRIPT = textwrap.dedent(
    r'''
    import json, math, sys
    sys.path.insert(0, sys.argv[1])
    import bpy
    import numpy as np
    from mathutils import Vector
    bpy.ops.wm.read_factory_settings(use_empty=True)
    import spectral_brdf
    spectral_brdf.register()
    from spectral_brdf.core.atlas import Atlas, AtlasLayout, shade_measured
    from spectral_brdf.core.brdf_models import DiffuseGGX
    from spectral_brdf.operators import shader_nodes

    out_dir = sys.argv[2]
    sc = bpy.context.scene
    lay = AtlasLayout((0.0, 20.0, 40.0, 60.0, 80.0), 6, 8, 500.0, 100.0, 3, 5)
    rng = np.random.default_rng(0)
    px = np.zeros((lay.height_px, lay.width_px, 4), np.float32)
    px[..., :3] = rng.uniform(0.01, 0.3, px[..., :3].shape)
    px[..., 3] = 1.0
    px[rng.uniform(size=px.shape[:2]) < 0.1] = (1.0, 0.0, 1.0, 0.0)
    h, w = px.shape[:2]
    img = bpy.data.images.new("atlas", w, h, float_buffer=True, alpha=True)
    img.colorspace_settings.name = "Non-Color"  # saved as it is
    img.pixels.foreach_set(px[::-1].ravel())  # Blender rows start at the bottom
    img.filepath_raw = out_dir + "/atlas.exr"
    img.file_format = "OPEN_EXR"
    img.save()
    atlas = Atlas(lay, px)
    light = bpy.data.lights.new("Sun", "SUN")
    light.energy, light.angle = 2.0, 0.0
    sun = bpy.data.objects.new("Sun", light)
    sc.collection.objects.link(sun)
    shader_nodes.sun_node_group(sun)
    image = shader_nodes.atlas_image("t", out_dir + "/atlas.exr")
    base = (0.3, 0.2, 0.1)
    metal = shader_nodes.FittedShading(base, 1.0, 0.6, 1.5, 0.5, (0.25, 0.5, 0.125), "diffuse_ggx")
    mat = shader_nodes.material("t", shader_nodes.material_node_group("t", metal, image, lay, 600.0),
                                "t", metal)
    mesh = bpy.data.meshes.new("p")
    s = 500.0
    mesh.from_pydata([(-s, -s, 0), (s, -s, 0), (s, s, 0), (-s, s, 0)], [], [(0, 1, 2, 3)])
    plane = bpy.data.objects.new("p", mesh)
    sc.collection.objects.link(plane)
    mesh.materials.append(mat)
    cam_data = bpy.data.cameras.new("C")
    cam_data.type, cam_data.ortho_scale, cam_data.clip_end = "ORTHO", 1.0, 1000.0
    cam = bpy.data.objects.new("C", cam_data)
    sc.collection.objects.link(cam)
    sc.camera = cam
    r = sc.render
    r.engine = "CYCLES"
    r.resolution_x = r.resolution_y = 4
    r.resolution_percentage = 100
    sc.cycles.samples = 1
    sc.cycles.use_denoising = False
    r.image_settings.file_format = "OPEN_EXR"
    r.image_settings.color_depth = "32"
    sc.view_settings.view_transform = "Standard"
    world = bpy.data.worlds.new("W")
    sc.world = world
    if world.node_tree is None:
        world.use_nodes = True
    for node in world.node_tree.nodes:
        if node.type == "BACKGROUND":
            node.inputs["Strength"].default_value = 0.0
    node = shader_nodes.group_node(mat)
    worst = {}
    for mode in (0, 1, 2, 3, 4, 5):
        node.inputs["Mode"].default_value = mode
        node.inputs["Band"].default_value = 640.0
        for k in range(6):
            ti, to, po = (math.radians(v) for v in (rng.uniform(2, 78), rng.uniform(2, 85),
                                                    rng.uniform(0, 360)))
            w_i = np.array([math.sin(ti), 0.0, math.cos(ti)])
            w_o = np.array([math.sin(to) * math.cos(po), math.sin(to) * math.sin(po), math.cos(to)])
            sun.rotation_mode = "QUATERNION"
            sun.rotation_quaternion = Vector(tuple(w_i)).to_track_quat("Z", "Y")
            cam.location = Vector(tuple(50.0 * w_o))
            cam.rotation_mode = "QUATERNION"
            cam.rotation_quaternion = Vector(tuple(-w_o)).to_track_quat("-Z", "Y")
            r.filepath = out_dir + "/render.exr"
            bpy.ops.render.render(write_still=True)
            rendered = bpy.data.images.load(r.filepath, check_existing=False)
            rendered.colorspace_settings.name = "Non-Color"
            got = np.array(rendered.pixels[:]).reshape(4, 4, 4)[0, 0, :3]
            bpy.data.images.remove(rendered)
            n = np.array([0.0, 0.0, 1.0])
            fit = DiffuseGGX(base, 0.6, 0.04, 1.0).evaluate(w_i, w_o, n)[0] * 2.0 * w_i[2]
            if mode == 0:
                expected = fit
            elif mode == 5:  # Measured + fit: the cell where it has data, else the fit
                expected = shade_measured(atlas, w_i, w_o, n, 2.0, 0)[0]
                if np.array_equal(expected, [1.0, 0.0, 1.0]):
                    expected = fit
            elif mode == 4:
                expected = np.array(metal.albedo_colour) / math.pi * 2.0 * w_i[2]
            else:
                block = {1: 0, 2: int(lay.band_block(640.0)), 3: 1}[mode]
                expected = shade_measured(atlas, w_i, w_o, n, 2.0, block)[0]
            rel = float(np.max(np.abs(got - expected) / np.maximum(np.abs(expected), 1e-4)))
            worst[str(mode)] = max(worst.get(str(mode), 0.0), rel)
    # an unused built material survives save and reload (it is an asset)
    mesh.materials.clear()
    name = mat.name
    bpy.ops.wm.save_as_mainfile(filepath=out_dir + "/saved.blend")
    bpy.ops.wm.open_mainfile(filepath=out_dir + "/saved.blend")
    kept = bpy.data.materials.get(name)
    asset = kept is not None and kept.asset_data is not None
    spectral_brdf.unregister()
    print("RESULT " + json.dumps({"version": list(bpy.app.version), "worst": worst,
                                  "asset_kept": asset}))
    '''
)


@pytest.mark.parametrize("venv, version", [(".venv-bpy42", [4, 2]), (".venv-bpy51", [5, 1])])
def test_node_math_on_other_blenders(tmp_path, venv, version):
    python = REPO_ROOT / venv / "bin" / "python"
    assert python.is_file(), f"{python} missing: run tools/setup.sh"
    (tmp_path / "spectral_brdf").symlink_to(REPO_ROOT, target_is_directory=True)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    proc = subprocess.run([str(python), "-c", SCRIPT, str(tmp_path), str(tmp_path)],
                          capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = json.loads(lines[-1][len("RESULT "):])
    assert out["version"][:2] == version
    # Measured, Band, False colour (exact table lookups), Albedo (Lambert), Fitted metal
    # (Schlick GGX, the model exactly) and Measured + fit: float32 rounding only
    assert set(out["worst"]) == {"0", "1", "2", "3", "4", "5"}
    assert out["asset_kept"]
    assert max(out["worst"].values()) < 1e-4, out["worst"]
