# SPDX-License-Identifier: GPL-3.0-or-later
"""Cycles renders of the Spectral BRDF materials: the pixels are the physics.

Cycles renders radiance: a surface of BRDF ``f`` (1/sr) under a Sun lamp of strength ``E``
(W/m^2, irradiance normal to the sun) at incidence ``theta_i`` has the pixel value
``f E cos(theta_i)`` with view transform Standard, look None, exposure 0, an opaque film and
a black world (``render_setup``). The geometry: a large plane (normal +Z) under a Sun lamp whose
+Z axis is ``w_i``, seen by an orthographic camera along ``-w_o``; in the local frame of
docs/DESIGN.md ``x`` is then world +X, so ``w_o = (sin to cos po, sin to sin po, cos to)``.

The materials come from the tiny demo's results (``spectral-brdf run``), built by the operator.
The render of the demo's roofs is kept in tests/artifacts/ (gitignored).
"""

from __future__ import annotations

import json
import math
import shutil
import warnings
from pathlib import Path

import bpy
import numpy as np
import OpenEXR
import pytest
from test_pipeline_ops import core_results_path, tiny_survey_path

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
STRENGTH_W_M2 = 3.0
# (theta_i, theta_o, phi_o) in degrees, one per theta_i range 0-20, 20-40, 40-60 of the demo
GEOMETRIES = [(10.0, 30.0, 180.0), (30.0, 40.0, 150.0), (50.0, 20.0, 90.0)]


@pytest.fixture(scope="session")
def results(tmp_path_factory) -> Path:
    out = tmp_path_factory.getbasetemp() / "shading-results"
    if not (out / "summary.json").is_file():
        shutil.copytree(core_results_path(tmp_path_factory), out)
    return out


def render_setup(scene, size=(4, 4), samples=1):
    r = scene.render
    r.engine = "CYCLES"
    r.resolution_x, r.resolution_y, r.resolution_percentage = size[0], size[1], 100
    r.threads_mode, r.threads = "FIXED", 2
    r.film_transparent = False
    r.image_settings.file_format = "OPEN_EXR"
    r.image_settings.color_depth = "32"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    scene.cycles.seed = 0
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    world = bpy.data.worlds.new("black")
    scene.world = world
    if world.node_tree is None:  # Blender < 5
        world.use_nodes = True
    for node in world.node_tree.nodes:
        if node.type == "BACKGROUND":
            node.inputs["Strength"].default_value = 0.0
    world.color = (0.0, 0.0, 0.0)


def render(scene, path: Path) -> np.ndarray:
    """The rendered scene-linear RGB (rows from the top), through a 32-bit float EXR."""
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    ch = OpenEXR.File(str(path), separate_channels=True).channels()
    return np.stack([ch[c].pixels for c in "RGB"], axis=-1).astype(np.float64)


def direction(theta_deg, phi_deg=0.0):
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])


def aim_sun(sun, w_i):
    from mathutils import Vector

    sun.rotation_mode = "QUATERNION"
    sun.rotation_quaternion = Vector(tuple(w_i)).to_track_quat("Z", "Y")


def smooth_sphere(scene, material, u_segments: int = 64, v_segments: int = 32):
    """A smooth-shaded unit UV sphere with ``material``, linked to ``scene``."""
    import bmesh

    mesh = bpy.data.meshes.new("sphere")
    bm = bmesh.new()
    bmesh.ops.create_uvsphere(bm, u_segments=u_segments, v_segments=v_segments, radius=1.0)
    bm.to_mesh(mesh)
    bm.free()
    mesh.polygons.foreach_set("use_smooth", [True] * len(mesh.polygons))
    sphere = bpy.data.objects.new("sphere", mesh)
    scene.collection.objects.link(sphere)
    mesh.materials.append(material)
    return sphere


def aim_camera(cam, w_o, distance=50.0):
    from mathutils import Vector

    v = Vector(tuple(w_o))
    cam.location = distance * v
    cam.rotation_mode = "QUATERNION"
    cam.rotation_quaternion = (-v).to_track_quat("-Z", "Y")


@pytest.fixture
def bench(addon, results):
    """A plane, a Sun lamp (angle 0, strength 3), an orthographic camera, the built materials."""
    from spectral_brdf.operators.shading import build_materials

    scene = bpy.context.scene
    light = bpy.data.lights.new("Sun", "SUN")
    light.energy = STRENGTH_W_M2
    light.angle = 0.0
    sun = bpy.data.objects.new("Sun", light)
    scene.collection.objects.link(sun)
    mesh = bpy.data.meshes.new("plane")
    s = 500.0
    mesh.from_pydata([(-s, -s, 0), (s, -s, 0), (s, s, 0), (-s, s, 0)], [], [(0, 1, 2, 3)])
    plane = bpy.data.objects.new("plane", mesh)
    scene.collection.objects.link(plane)
    cam_data = bpy.data.cameras.new("cam")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = 1.0
    cam_data.clip_end = 1000.0
    cam = bpy.data.objects.new("cam", cam_data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    render_setup(scene)
    scene.spectral_brdf.results_dir = str(results)
    built = build_materials(bpy.context)
    return {"scene": scene, "sun": sun, "plane": plane, "cam": cam, "built": built.built}


def show(bench, built_material, mode: int, band_nm: float | None = None, exposure: float = 0.0):
    from spectral_brdf.operators.shader_nodes import group_node

    mesh = bench["plane"].data
    mesh.materials.clear()
    mesh.materials.append(built_material.material)
    node = group_node(built_material.material)
    node.inputs["Mode"].default_value = mode
    node.inputs["Exposure"].default_value = exposure
    if band_nm is not None:
        node.inputs["Band"].default_value = band_nm


def rgb_of(spectra, wavelengths_nm):
    from spectral_brdf.core.preview import spectra_to_rgb, true_colour_weights

    return spectra_to_rgb(np.asarray(spectra, dtype=np.float64), true_colour_weights(wavelengths_nm))


def test_white_lambertian_renders_one_over_pi(bench, tmp_path):
    """The measured fact the other tests rest on: E = 1, normal incidence -> 1/pi."""
    mat = bpy.data.materials.new("white")
    nodes = mat.node_tree.nodes
    nodes.clear()
    diffuse = nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    out = nodes.new("ShaderNodeOutputMaterial")
    mat.node_tree.links.new(diffuse.outputs[0], out.inputs["Surface"])
    bench["plane"].data.materials.append(mat)
    bench["sun"].data.energy = 1.0
    aim_sun(bench["sun"], (0.0, 0.0, 1.0))
    aim_camera(bench["cam"], direction(35.0, 60.0))
    px = render(bench["scene"], tmp_path / "white.exr")
    np.testing.assert_allclose(px, 1.0 / math.pi, rtol=1e-5)


# --------------------------------------------------------------------------------------------
# Fitted mode


def test_fitted_mode_equals_the_fitted_model(bench, tmp_path):
    """Every built material, three incidence ranges: pixel = RGB(f_fit) E cos(theta_i), 3 %."""
    ratios = []
    for b in bench["built"]:
        show(bench, b, 0)
        for k, (ti, to, po) in enumerate(GEOMETRIES):
            w_i, w_o = direction(ti), direction(to, po)
            aim_sun(bench["sun"], w_i)
            aim_camera(bench["cam"], w_o)
            px = render(bench["scene"], tmp_path / f"{b.slug}-{k}.exr").mean(axis=(0, 1))
            f = b.fit.model.evaluate(w_i, w_o, np.array([0.0, 0.0, 1.0]))[0]
            expected = rgb_of(f, b.fit.wavelengths_nm) * STRENGTH_W_M2 * w_i[2]
            assert np.all(expected > 0), (b.name, expected)
            np.testing.assert_allclose(px, expected, rtol=0.03, err_msg=f"{b.name} at {ti, to, po}")
            ratios.append(px / expected)
    ratios = np.array(ratios)
    # the largest deviation measured (reported in docs/SHADING.md)
    assert np.abs(ratios - 1).max() < 0.03


def _fresnel_dielectric(cos, eta):
    """Unpolarised Fresnel reflectance of a dielectric interface (air -> eta)."""
    g2 = eta * eta - 1.0 + cos * cos
    g = np.sqrt(np.maximum(g2, 0.0))
    a = (g - cos) / (g + cos)
    b = (cos * (g + cos) - 1.0) / (cos * (g - cos) + 1.0)
    return 0.5 * a * a * (1.0 + b * b)


def cycles_principled_ggx(base_rgb, metallic, roughness, ior, w_i, w_o):
    """What Cycles' Principled BSDF (distribution GGX, specular tint white, IOR level 0.5, no
    coat/sheen/transmission) computes, per RGB channel, on a +Z facet (intern/cycles/kernel/svm/
    closure.h, closure/bsdf_microfacet.h):

    * metal: GGX, height-correlated Smith G2, F82-tint Fresnel, which with a white tint is
      Schlick's of f0 = base colour;
    * dielectric: the same GGX with the *exact* dielectric Fresnel of the IOR;
    * diffuse: Lambert times ``1 - E_s(w_o)``, ``E_s`` the directional albedo of the dielectric
      specular layer *seen from the viewer* (Cycles reads it from a table; here the average of
      the Fresnel over the visible-normal distribution of ``w_o``, by quadrature).
    """
    a2 = roughness ** 4
    n = np.array([0.0, 0.0, 1.0])
    ci, co = w_i @ n, w_o @ n

    def lam(c):
        return 0.5 * (np.sqrt(1.0 + a2 * (1.0 / (c * c) - 1.0)) - 1.0)

    def ggx_d(cos_h):
        return a2 / (math.pi * (1.0 + (a2 - 1.0) * cos_h ** 2) ** 2)

    h = (w_i + w_o) / np.linalg.norm(w_i + w_o)
    common = ggx_d(h @ n) / (4.0 * ci * co * (1.0 + lam(ci) + lam(co)))
    c_ih = w_i @ h
    base = np.asarray(base_rgb, dtype=np.float64)
    f_metal = base + (1.0 - base) * (1.0 - c_ih) ** 5
    f_diel = _fresnel_dielectric(c_ih, ior)
    # E_s(w_o): the Fresnel averaged over the specular lobe of w_o normalised to albedo 1 (the
    # table's assumption of an energy-preserving lobe), by quadrature over the light directions
    x, wq = np.polynomial.legendre.leggauss(96)
    mu = 0.5 * (x + 1.0)
    phi = (np.arange(192) + 0.5) * 2 * math.pi / 192
    mu_g, phi_g = np.meshgrid(mu, phi, indexing="ij")
    s = np.sqrt(1.0 - mu_g ** 2)
    light = np.stack([s * np.cos(phi_g), s * np.sin(phi_g), mu_g], -1)
    hs = light + w_o
    hs /= np.linalg.norm(hs, axis=-1, keepdims=True)
    lobe = ggx_d(hs[..., 2]) / (4.0 * co * (1.0 + lam(mu_g) + lam(co)))  # f cos(theta_light)
    weight = lobe * (0.5 * wq)[:, None]
    e_s = float((weight * _fresnel_dielectric(np.clip(hs @ w_o, 1e-9, 1.0), ior)).sum() / weight.sum())
    diffuse = base / math.pi * (1.0 - e_s)
    return metallic * f_metal * common + (1.0 - metallic) * (f_diel * common + diffuse)


def test_grazing_sun_residual_is_cycles_diffuse_layering(bench, tmp_path):
    """theta_i in 60-80 deg: Cycles' Principled departs from the fitted model (it weighs the
    diffuse by the specular albedo toward the viewer only, DiffuseGGX by the Fresnel
    transmission in and out); the render follows Cycles' own formula within 0.5 %."""
    from spectral_brdf.operators.shader_nodes import fitted_shading

    residuals = {}
    for b in bench["built"]:
        shading = fitted_shading(b.fit.model, b.fit.wavelengths_nm)
        show(bench, b, 0)
        for ti, to, po in [(70.0, 30.0, 180.0), (70.0, 60.0, 0.0), *GEOMETRIES]:
            w_i, w_o = direction(ti), direction(to, po)
            aim_sun(bench["sun"], w_i)
            aim_camera(bench["cam"], w_o)
            px = render(bench["scene"], tmp_path / "g.exr").mean(axis=(0, 1))
            level = shading.specular_ior_level
            cyc = cycles_principled_ggx(shading.base_colour, shading.metallic, shading.roughness,
                                        shading.ior if level > 0 else 1.0, w_i, w_o)
            np.testing.assert_allclose(px, cyc * STRENGTH_W_M2 * w_i[2], rtol=0.005,
                                       err_msg=f"{b.name} at {ti, to, po}")
            f = b.fit.model.evaluate(w_i, w_o, np.array([0.0, 0.0, 1.0]))[0]
            model = rgb_of(f, b.fit.wavelengths_nm) * STRENGTH_W_M2 * w_i[2]
            residuals[(b.name, ti, to, po)] = float(np.max(px / model - 1.0))
    grazing = [v for k, v in residuals.items() if k[1] == 70.0]
    assert max(grazing) > 0.03  # the documented residual exists (a dielectric is in the demo)
    assert max(abs(v) for k, v in residuals.items() if k[1] < 60.0) < 0.03


# --------------------------------------------------------------------------------------------
# Measured, Band and False colour modes


def _best_cells(table, ranges=(0, 1, 2)):
    """The most sampled cell of each theta_i range."""
    out = []
    for i in ranges:
        t, p = np.unravel_index(np.argmax(table["count"][i]), table["count"][i].shape)
        out.append((i, int(t), int(p)))
    return out


def _cell_geometry(table, cell):
    i, t, p = cell
    ti = 0.5 * (table["theta_i_edges_deg"][i] + table["theta_i_edges_deg"][i + 1])
    to = 0.5 * (table["theta_o_edges_deg"][t] + table["theta_o_edges_deg"][t + 1])
    po = 0.5 * (table["phi_o_edges_deg"][p] + table["phi_o_edges_deg"][p + 1])
    return direction(ti), direction(to, po)


def test_measured_modes_equal_the_table_cell(bench, tmp_path):
    """Measured (true colour of the cell's spectrum), Band (661 nm) and False colour: pixel =
    cell value x E x cos(theta_i), 2 %, for the most sampled cell of three theta_i ranges."""
    from spectral_brdf.core.preview import false_colour_weights, spectra_to_rgb
    from spectral_brdf.core.results import read_material_brdf

    checked = 0
    for b in bench["built"]:
        table = read_material_brdf(Path(bench["scene"].spectral_brdf.results_dir) / "materials" / b.slug)
        if not all(table["count"][i].max() >= 3 for i in range(3)):
            continue
        wl = table["wavelengths_nm"]
        band = int(np.argmin(np.abs(wl - 661.0)))
        for cell in _best_cells(table):
            w_i, w_o = _cell_geometry(table, cell)
            aim_sun(bench["sun"], w_i)
            aim_camera(bench["cam"], w_o)
            mean = table["mean"][cell].astype(np.float64)
            scale = STRENGTH_W_M2 * w_i[2]
            for mode, expected in ((1, rgb_of(mean, wl) * scale),
                                   (2, np.full(3, mean[band] * scale)),
                                   (3, spectra_to_rgb(mean, false_colour_weights(wl)) * scale)):
                show(bench, b, mode, band_nm=661.0)
                px = render(bench["scene"], tmp_path / "m.exr").mean(axis=(0, 1))
                np.testing.assert_allclose(px, expected, rtol=0.02, err_msg=f"{b.name} {cell} {mode}")
            checked += 1
    assert checked >= 6  # at least two materials x three ranges


def test_empty_cells_show_the_flag_and_exposure_scales(bench, tmp_path):
    from spectral_brdf.core.results import read_material_brdf

    b = next(x for x in bench["built"]
             if (read_material_brdf(Path(x.atlas_path).parent)["count"][1] == 0).any())
    table = read_material_brdf(Path(b.atlas_path).parent)
    t, p = np.argwhere(table["count"][1] == 0)[0]
    w_i, w_o = _cell_geometry(table, (1, t, p))
    aim_sun(bench["sun"], w_i)
    aim_camera(bench["cam"], w_o)
    show(bench, b, 1, exposure=3.0)
    np.testing.assert_allclose(render(bench["scene"], tmp_path / "e.exr"), np.broadcast_to(
        [1.0, 0.0, 1.0], (4, 4, 3)), atol=1e-6)  # magenta, not exposed
    ti, tp = np.unravel_index(np.argmax(table["count"][1]), table["count"][1].shape)
    w_i, w_o = _cell_geometry(table, (1, ti, tp))
    aim_sun(bench["sun"], w_i)
    aim_camera(bench["cam"], w_o)
    show(bench, b, 1, exposure=0.0)
    plain = render(bench["scene"], tmp_path / "x0.exr").mean(axis=(0, 1))
    show(bench, b, 1, exposure=2.0)
    exposed = render(bench["scene"], tmp_path / "x2.exr").mean(axis=(0, 1))
    np.testing.assert_allclose(exposed, 4.0 * plain, rtol=1e-5)
    assert np.all(plain > 0) and not np.allclose(plain, [1.0, 0.0, 1.0])


def test_node_math_on_a_sphere_equals_the_numpy_lookup(bench, tmp_path):
    """Every normal at once: a smooth sphere seen from above, each pixel against
    core.atlas.shade_measured at the pixel's normal (pixels within 1.5 deg of a cell boundary,
    or with theta_o below 4.5 deg where phi_o turns fast, are left out: the mesh's interpolated
    normals differ from the sphere's by a fraction of a degree)."""
    from spectral_brdf.core.atlas import read_atlas_exr, shade_measured
    from spectral_brdf.core.frames import local_angles

    b = max(bench["built"], key=lambda x: (read_atlas_exr(x.atlas_path).block_image(0)[..., 3] > 0).sum())
    atlas = read_atlas_exr(b.atlas_path)
    scene = bench["scene"]
    bench["plane"].hide_render = True
    smooth_sphere(scene, b.material, u_segments=256, v_segments=128)
    from spectral_brdf.operators.shader_nodes import group_node

    group_node(b.material).inputs["Mode"].default_value = 1
    w_i = np.array([0.35, -0.25, 0.9])
    w_i /= np.linalg.norm(w_i)
    aim_sun(bench["sun"], w_i)
    cam = bench["cam"]
    cam.data.ortho_scale = 2.0
    aim_camera(cam, (0.0, 0.0, 1.0), distance=10.0)
    size = 96
    render_setup(scene, (size, size), samples=1)
    scene.render.filter_size = 0.01  # no pixel filter: one normal per pixel
    px = render(scene, tmp_path / "sphere.exr")
    c = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    u, v = np.meshgrid(c, -c)  # image right and up (rows from the top)
    r2 = u * u + v * v
    inside = r2 < 0.97 ** 2
    right, up = (np.array(cam.matrix_world.col[k][:3]) for k in (0, 1))
    n = (u[..., None] * right + v[..., None] * up)[inside]
    n[:, 2] = np.sqrt(np.clip(1.0 - r2[inside], 0.0, None))
    w_o = np.array([0.0, 0.0, 1.0])
    expected = shade_measured(atlas, w_i, w_o, n, STRENGTH_W_M2, 0)
    ti, to, po = local_angles(w_i, w_o, n)
    lay = atlas.layout
    margin = 1.5
    ti_edges = np.asarray(lay.theta_i_edges_deg)
    far = (np.min(np.abs(ti[:, None] - ti_edges[None, :]), axis=1) > margin)
    far &= np.abs((to + margin) // (90 / lay.theta_o_bins) - (to - margin) // (90 / lay.theta_o_bins)) == 0
    dp = 360 / lay.phi_o_bins
    far &= ((po + margin) // dp == (po - margin) // dp) & (to > 3 * margin)
    got = px[inside]
    ok = np.all(np.abs(got - expected) <= 1e-4 + 1e-4 * np.abs(expected), axis=1)
    flagged = np.all(expected == [1.0, 0.0, 1.0], axis=1)
    assert far.sum() > 2000 and (far & ~flagged).sum() > 200
    assert ok[far].all(), f"{(~ok[far]).sum()} of {far.sum()} pixels differ"


# --------------------------------------------------------------------------------------------
# The demo's roofs


ROOFS = {1: "red roof tile", 2: "ceramic tile", 5: "metal roof"}
RENDER_M_PER_PX = 0.2


def _lab(rgb):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    cs = colour.RGB_COLOURSPACES["ITU-R BT.709"]
    return colour.XYZ_to_Lab(colour.RGB_to_XYZ(np.asarray(rgb), cs, apply_cctf_decoding=False),
                             cs.whitepoint)


def delta_e_2000(a, b) -> float:
    import colour

    return float(colour.delta_E(_lab(a), _lab(b), method="CIE 2000"))


def _roof_mesh(survey_dir: Path, origin_xy, z0):
    """A height-field mesh of the roofs from the generator's truth rasters: a quad between four
    pixel centres with the same roof label, at the true heights. Roof 2 (ceramic tile) is only
    in swath-2, roofs 1 and 5 only in swath-1. Returns (vertices, quads, labels, per swath
    (label raster quads, transform))."""
    from spectral_brdf.core.io.cube import open_cube

    verts, quads, labels, rasters, offset = [], [], [], [], 0
    for swath, wanted in (("swath-1", (1, 5)), ("swath-2", (2,))):
        lab_cube = open_cube(survey_dir / "truth" / f"{swath}_labels.hdr")
        geo = open_cube(survey_dir / "truth" / f"{swath}_geometry.hdr")
        lab = lab_cube.read_rows(0, lab_cube.lines)[:, :, 0].astype(np.int64)
        height = geo.read_rows(0, geo.lines)[:, :, 0].astype(np.float64)
        tr = lab_cube.transform
        rows, cols = lab.shape
        r, c = np.mgrid[0:rows, 0:cols]
        x, y = tr.pixel_to_map(c + 0.5, r + 0.5)
        v = np.stack([x - origin_xy[0], y - origin_xy[1], height - z0], -1).reshape(-1, 3)
        a = lab[:-1, :-1]
        quad = (a == lab[:-1, 1:]) & (a == lab[1:, 1:]) & (a == lab[1:, :-1]) & np.isin(a, wanted)
        rr, cc = np.nonzero(quad)
        k = rr * cols + cc
        f = np.stack([k + cols, k + cols + 1, k + 1, k], 1)  # counter-clockwise from above
        used = np.unique(f)
        remap = np.full(v.shape[0], -1)
        remap[used] = np.arange(used.size)
        verts.append(v[used])
        quads.append(remap[f] + offset)
        labels.append(a[rr, cc])
        rasters.append((np.where(quad, a, 0), tr))
        offset += used.size
    return np.concatenate(verts), np.concatenate(quads), np.concatenate(labels), rasters


@pytest.fixture(scope="module")
def roof_render(tmp_path_factory):
    """The tiny demo's three roofs, as built, rendered from above under a sun from above.

    Setup (docs/SHADING.md, "Validation"): a height-field mesh of the roofs at their true
    heights; a Sun lamp straight down (every facet of a height field is lit, none shadows
    another); direct light only; an orthographic camera looking down; the materials in the
    Albedo mode (a Lambertian of the fit's hemispherical albedo). The colour of a region is
    its render divided by the render of a white Lambertian in the same setup (a reflectance
    panel: the facet's cos(theta_i) and the sun's strength cancel), averaged over the region
    (1 px eroded). Returns {roof name: dict of colours (linear Rec.709) and Delta E 2000}.
    """
    import spectral_brdf
    from scipy import ndimage

    from spectral_brdf.core.brdf_models import directional_hemispherical_reflectance, model_from_dict
    from spectral_brdf.core.preview import spectra_to_rgb, true_colour_weights
    from spectral_brdf.operators.shader_nodes import group_node
    from spectral_brdf.operators.shading import build_materials

    survey_dir = tiny_survey_path(tmp_path_factory).parent
    results_dir = tmp_path_factory.getbasetemp() / "shading-results"
    if not (results_dir / "summary.json").is_file():
        shutil.copytree(core_results_path(tmp_path_factory), results_dir)
    truth = json.loads((survey_dir / "truth" / "truth.json").read_text())
    wl = np.asarray(truth["wavelengths_nm"])
    origin = truth["scene"]["origin_en_m"]
    z0 = float(truth["generator"]["config"]["ground_z_m"])
    width_m = float(truth["scene"]["width_m"])
    depth_m = float(truth["scene"]["block_length_m"])
    verts, quads, labels, rasters = _roof_mesh(survey_dir, origin, z0)

    bpy.ops.wm.read_factory_settings(use_empty=True)
    spectral_brdf.register()
    try:
        scene = bpy.context.scene
        mesh = bpy.data.meshes.new("roofs")
        mesh.from_pydata(verts.tolist(), [], quads.tolist())
        roofs = bpy.data.objects.new("roofs", mesh)
        scene.collection.objects.link(roofs)
        light = bpy.data.lights.new("Sun from above", "SUN")
        light.energy, light.angle = math.pi, 0.0
        sun = bpy.data.objects.new("Sun from above", light)  # no rotation: shines along -Z
        scene.collection.objects.link(sun)
        scene.spectral_brdf.results_dir = str(results_dir)
        built = {b.name: b for b in build_materials(bpy.context).built}
        for name in ROOFS.values():
            mesh.materials.append(built[name].material)
            group_node(built[name].material).inputs["Mode"].default_value = 4  # Albedo
        slot = {label: k for k, label in enumerate(ROOFS)}
        mesh.polygons.foreach_set("material_index", np.array([slot[x] for x in labels], np.int32))
        cam_data = bpy.data.cameras.new("top")
        cam_data.type, cam_data.ortho_scale, cam_data.clip_end = "ORTHO", width_m, 1000.0
        cam = bpy.data.objects.new("top", cam_data)
        cam.location = (width_m / 2, depth_m / 2, 100.0)
        scene.collection.objects.link(cam)
        scene.camera = cam
        w_px, h_px = round(width_m / RENDER_M_PER_PX), round(depth_m / RENDER_M_PER_PX)
        render_setup(scene, (w_px, h_px), samples=4)
        scene.cycles.max_bounces = 0  # direct light only: no light between facets
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        albedo_view = render(scene, ARTIFACTS / "shading_roofs_albedo.exr")
        white = bpy.data.materials.new("white panel")
        nodes = white.node_tree.nodes
        nodes.clear()
        d = nodes.new("ShaderNodeBsdfDiffuse")
        d.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
        white.node_tree.links.new(d.outputs[0], nodes.new("ShaderNodeOutputMaterial").inputs[0])
        scene.view_layers[0].material_override = white
        panel = render(scene, tmp_path_factory.mktemp("roofs") / "panel.exr")
        scene.view_layers[0].material_override = None
        # the kept picture: the same view as an sRGB PNG (Standard view transform)
        scene.render.image_settings.file_format = "PNG"
        scene.render.image_settings.color_depth = "8"
        scene.render.filepath = str(ARTIFACTS / "shading_roofs_albedo.png")
        bpy.ops.render.render(write_still=True)
        # two more pictures (not measured): the Fitted and the Measured modes under the
        # survey's sun, seen from straight above like the sensor
        from mathutils import Vector

        from spectral_brdf.core.solar import sun_vector

        flight = json.loads((results_dir / "summary.json").read_text())["flights"][0]
        w_i = sun_vector(flight["sun_elevation_deg"], flight["sun_azimuth_deg"])
        sun.rotation_mode = "QUATERNION"
        sun.rotation_quaternion = Vector(tuple(w_i)).to_track_quat("Z", "Y")
        for mode, label in ((0, "fitted"), (1, "measured")):
            for name in ROOFS.values():
                group_node(built[name].material).inputs["Mode"].default_value = mode
            scene.render.filepath = str(ARTIFACTS / f"shading_roofs_{label}.png")
            bpy.ops.render.render(write_still=True)
        built_rgb = {name: np.asarray(group_node(built[name].material).node_tree.nodes["Albedo"]
                                      .inputs["Color"].default_value[:3]) for name in ROOFS.values()}
    finally:
        spectral_brdf.unregister()

    # which roof each render pixel shows: the quad under the pixel centre
    jj, ii = np.mgrid[0:h_px, 0:w_px]
    x = origin[0] + (ii + 0.5) * RENDER_M_PER_PX
    y = origin[1] + depth_m - (jj + 0.5) * RENDER_M_PER_PX
    region = np.zeros((h_px, w_px), dtype=np.int64)
    for quad_labels, tr in rasters:
        col, row = tr.map_to_pixel(x, y)
        c, r = np.floor(col - 0.5).astype(int), np.floor(row - 0.5).astype(int)
        ok = (c >= 0) & (c < quad_labels.shape[1]) & (r >= 0) & (r < quad_labels.shape[0])
        lab = np.where(ok, quad_labels[np.clip(r, 0, quad_labels.shape[0] - 1),
                                       np.clip(c, 0, quad_labels.shape[1] - 1)], 0)
        region = np.where(lab > 0, lab, region)
    weights = true_colour_weights(wl)
    out = {}
    for label, name in ROOFS.items():
        mask = ndimage.binary_erosion(region == label, iterations=1) & (panel[..., 1] > 0.05)
        colour_rgb = (albedo_view[mask] / panel[mask]).mean(axis=0)
        entry = next(m for m in truth["materials"] if m["label"] == label)
        model = model_from_dict(entry["model"])
        hemispherical = spectra_to_rgb(directional_hemispherical_reflectance(model, 0.0), weights)
        albedo = spectra_to_rgb(model.albedo, weights)
        out[name] = {"pixels": int(mask.sum()), "rendered": colour_rgb, "built": built_rgb[name],
                     "truth_model": entry["model"]["type"],
                     "truth_hemispherical": hemispherical, "truth_albedo": albedo,
                     "dE_hemispherical": delta_e_2000(colour_rgb, hemispherical),
                     "dE_albedo": delta_e_2000(colour_rgb, albedo),
                     "dE_truth_albedo_vs_hemispherical": delta_e_2000(albedo, hemispherical)}
    (ARTIFACTS / "shading_roofs.json").write_text(json.dumps(
        {k: {a: (b.tolist() if isinstance(b, np.ndarray) else b) for a, b in v.items()}
         for k, v in out.items()}, indent=1))
    return out


def test_roof_render_shows_the_built_colours(roof_render):
    """The colour pipeline: each region's colour is the colour the material was built with."""
    assert (ARTIFACTS / "shading_roofs_albedo.png").stat().st_size > 1000
    for name, r in roof_render.items():
        assert r["pixels"] > 300, name
        np.testing.assert_allclose(r["rendered"], r["built"], rtol=0.01, err_msg=name)


# The metal roof passes since brdf.npz carries each cell's mean sample angles (core.fitting
# evaluates models there): fitted at cell centres its albedo came out 23 % too bright (3.45).
@pytest.mark.parametrize("name", ["red roof tile", "ceramic tile", "metal roof"])
def test_roof_colour_matches_the_truth(roof_render, name):
    """Delta E 2000 <= 3 against the colour of the truth BRDF's hemispherical albedo (its
    colour under diffuse light), and against the truth's albedo parameter where that parameter
    is the material's reflectance (its colour within 1 of the hemispherical albedo's: a
    dielectric); an RPV's rho_0 is an amplitude and a metal's albedo its f0, neither the light
    it reflects (docs/SHADING.md lists their distances)."""
    r = roof_render[name]
    assert r["dE_hemispherical"] <= 3.0
    if r["dE_truth_albedo_vs_hemispherical"] < 1.0:
        assert r["dE_albedo"] <= 3.0
