# SPDX-License-Identifier: GPL-3.0-or-later
"""The synthetic campus without writing files: scene geometry, shadows, noise, materials."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import spectral

from spectral_brdf.core.brdf_models import directional_hemispherical_reflectance
from spectral_brdf.core.io.spectra import read_csv_spectrum
from spectral_brdf.core.synthetic import materials as mats
from spectral_brdf.core.synthetic.config import SurveyConfig
from spectral_brdf.core.synthetic.noise import NoiseModel, quantise
from spectral_brdf.core.synthetic.scene import (Building, Scene, Terrain, Tree, build_scene)

TINY = SurveyConfig.preset("tiny", seed=0)


def _one_building_scene(eave_h=6.0, slope_deg=30.0, hip=False, psi=0.3):
    b = Building(cu=30.0, cv=20.0, a=5.0, b=3.5, psi_rad=psi, base_z=450.0, eave_h=eave_h,
                 slope_deg=slope_deg, hip=hip, label=mats.RED_TILE)
    return Scene(origin_e_m=600_000.0, origin_n_m=4_500_000.0, ground_z_m=450.0,
                 block_length_m=40.0, width_m=60.0, terrain=Terrain(450.0, ()), zones=(),
                 objects=(b,), low_z_max=450.0 + 1e-6), b


def test_roof_gradient_matches_finite_differences_and_facet_geometry():
    scene, b = _one_building_scene(slope_deg=27.0, hip=True, psi=1.1)
    rng = np.random.default_rng(0)
    s = rng.uniform(-0.95, 0.95, 400) * b.a
    t = rng.uniform(-0.95, 0.95, 400) * b.b
    c, sn = np.cos(b.psi_rad), np.sin(b.psi_rad)
    x = scene.origin_e_m + b.cu + s * c - t * sn
    y = scene.origin_n_m + b.cv + s * sn + t * c
    surf = scene.surface(x, y)
    h = 1e-3  # facets are planes: central differences are exact up to rounding at 6e5 m
    gx = (scene.surface(x + h, y).z - scene.surface(x - h, y).z) / (2 * h)
    gy = (scene.surface(x, y + h).z - scene.surface(x, y - h).z) / (2 * h)
    keep = (np.abs(surf.dzdx - gx) < 0.1) & (np.abs(surf.dzdy - gy) < 0.1)  # not on a hip edge
    assert keep.mean() > 0.97
    np.testing.assert_allclose(surf.dzdx[keep], gx[keep], atol=1e-7)
    np.testing.assert_allclose(surf.dzdy[keep], gy[keep], atol=1e-7)
    # every facet: slope 27 deg, downslope azimuth from the rectangle's own axes
    for fid in b.facets:
        m = surf.facet == fid
        az, slope = b.facet_downslope(fid)
        n = surf.normal[m]
        np.testing.assert_allclose(np.degrees(np.arccos(n[:, 2])), slope, atol=1e-9)
        got_az = np.degrees(np.arctan2(n[:, 0], n[:, 1])) % 360.0
        np.testing.assert_allclose(got_az, az, atol=1e-9)


def test_ray_marched_shadow_matches_the_analytic_shadow_of_a_box():
    """Flat roof (slope ~0) box of height H: a ground point is shadowed iff the ray toward
    the sun crosses the footprint below H, which the slab intersection gives exactly."""
    scene, b = _one_building_scene(eave_h=6.0, slope_deg=0.0, psi=0.3)
    sun = TINY.sun_vector
    xs, ys = np.meshgrid(np.arange(10.0, 50.0, 0.1), np.arange(5.0, 35.0, 0.1))
    x, y = scene.origin_e_m + xs.ravel(), scene.origin_n_m + ys.ravel()
    surf = scene.surface(x, y)
    ground = surf.part < 0
    shadow = scene.cast_shadow(x[ground], y[ground], surf.z[ground], sun)
    d = sun[:2] / np.hypot(*sun[:2])
    tan_e = sun[2] / np.hypot(*sun[:2])
    lo, hi = b.ray_interval(xs.ravel()[ground], ys.ravel()[ground], d[0], d[1])
    exact = (lo <= hi) & (hi > 0) & (np.maximum(lo, 0.0) * tan_e < b.eave_h)
    assert exact.sum() > 2000  # a real shadow (about 6 m / tan(54.6 deg) = 4.3 m long)
    disagree = shadow != exact
    # marching in 5 cm steps can only miss rays that clip a corner by less than a step
    assert disagree.sum() <= 0.01 * exact.sum()
    # all shadow lies on the side away from the sun
    rel = np.stack([xs.ravel()[ground][shadow] - b.cu, ys.ravel()[ground][shadow] - b.cv], -1)
    assert np.all(rel @ d < 0.5 * np.hypot(b.a, b.b))
    assert np.mean(rel @ d) < -2.0


def test_tree_crown_gradient_is_analytic():
    t = Tree(cu=5.0, cv=5.0, radius=3.0, base_z=453.0, crown_h=1.6,
             bumps=((4.0, 1.5, 0.3, 0.04), (-2.0, 5.0, 1.0, 0.03)))
    rng = np.random.default_rng(1)
    u, v = 5.0 + rng.uniform(-2, 2, 300), 5.0 + rng.uniform(-2, 2, 300)
    inside, z, gu, gv, _ = t.evaluate(u, v)
    h = 1e-6
    fu = (t.evaluate(u + h, v)[1] - t.evaluate(u - h, v)[1]) / (2 * h)
    fv = (t.evaluate(u, v + h)[1] - t.evaluate(u, v - h)[1]) / (2 * h)
    np.testing.assert_allclose(gu, fu, atol=1e-6)
    np.testing.assert_allclose(gv, fv, atol=1e-6)


def test_layout_is_seeded_and_blocks_repeat():
    a, b = build_scene(TINY), build_scene(TINY)
    c = build_scene(TINY.replace(seed=1))
    assert [repr(o) for o in a.objects] == [repr(o) for o in b.objects]
    assert [repr(o) for o in a.objects] != [repr(o) for o in c.objects]
    rng = np.random.default_rng(2)
    x = TINY.origin_e_m + rng.uniform(0, TINY.scene_width_m, 5000)
    y = TINY.origin_n_m + rng.uniform(0, TINY.block_length_m, 5000)
    s0, s1 = a.surface(x, y), a.surface(x, y + 3 * TINY.block_length_m)
    np.testing.assert_allclose(s1.z, s0.z, atol=1e-9)
    assert np.array_equal(s0.label, s1.label)
    # every material of the demo is present in the tiny block, on a large-coordinate CRS
    assert set(np.unique(s0.label)) == set(range(1, 9))
    assert s0.z.min() > 449.0 and s0.z.max() < 470.0
    roofs = [o for o in a.objects if isinstance(o, Building)]
    assert all(10.0 <= r.slope_deg <= 45.0 for r in roofs)
    assert {r.label for r in roofs} == {mats.RED_TILE, mats.CERAMIC, mats.METAL}


def test_terrain_cannot_shadow_itself_at_the_paper_sun():
    scene = build_scene(SurveyConfig.preset("demo"))
    sun = SurveyConfig().sun_vector
    assert scene.terrain.max_slope < sun[2] / np.hypot(sun[0], sun[1])
    # the grass still has normal variety: up to ~10-20 degrees
    rng = np.random.default_rng(3)
    s = scene.terrain.evaluate(rng.uniform(0, 100, 20000), rng.uniform(0, 48, 20000))
    tilt = np.degrees(np.arctan(np.hypot(s[1], s[2])))
    assert 8.0 < tilt.max() < 25.0


def test_noise_statistics_match_the_model():
    cfg = TINY.replace(samples=64, bands=200)
    model = NoiseModel.for_swath(cfg, 0)
    r = np.full((400, cfg.samples, cfg.bands), 0.2, dtype=np.float32)
    out = model.apply(r, np.random.default_rng(5))
    mean, var = out.mean(axis=0), out.var(axis=0, ddof=1)
    expect_mean = model.gain * 0.2
    expect_sd = model.sigma(np.full(cfg.bands, 0.2), cols=np.arange(cfg.samples))
    # per (column, band), 12,800 cells: mean within 5 standard errors, variance within 5
    # standard deviations of the sample variance (chance of any false alarm ~1 %)
    assert np.all(np.abs(mean - expect_mean) < 5 * expect_sd / np.sqrt(400))
    ratio = var / expect_sd ** 2
    assert np.all(np.abs(ratio - 1.0) < 5 * np.sqrt(2.0 / 399))
    assert abs(ratio.mean() - 1.0) < 0.01
    # column gains: the configured 0.5 % non-uniformity, fixed per swath, new per swath
    assert model.gain.std() == pytest.approx(cfg.column_gain_sd, rel=0.1)
    assert not np.array_equal(model.gain, NoiseModel.for_swath(cfg, 1).gain)
    # SNR is lower at the band edges than in the middle (band-dependent response)
    snr = model.snr(0.2)
    mid = int(np.argmin(np.abs(cfg.wavelengths_nm - 640.0)))
    assert snr[mid] > 1.5 * snr[0] and snr[mid] > 1.5 * snr[-1]
    assert 200 < snr[mid] < 300
    # the renderer's fused path gives the same digital numbers (up to a rounding tie)
    dn = model.apply_dn(r[:50], np.random.default_rng(9))
    ref = quantise(model.apply(r[:50], np.random.default_rng(9)))
    assert np.max(np.abs(dn.astype(np.int64) - ref)) <= 1 and np.mean(dn != ref) < 1e-3
    # noise off: exact, only the uint16 quantisation
    off = NoiseModel.for_swath(cfg.replace(noise=False), 0)
    assert np.array_equal(off.apply(r, np.random.default_rng(5)), r)
    np.testing.assert_array_equal(quantise(np.array([0.12344, 0.12346, -0.1, 7.0])),
                                  [1234, 1235, 0, 65535])


def test_material_spectra_resampling_and_models():
    wl, fwhm = TINY.wavelengths_nm, TINY.fwhm_array_nm
    materials = mats.load_materials(wl, fwhm)
    assert [m.label for m in materials] == list(range(1, 9))
    for m in materials:
        src = read_csv_spectrum(mats.SPECTRA_DIR / m.spec.csv)
        assert src.wavelengths_nm[0] == 440.0 and src.wavelengths_nm[-1] == 900.0
        # Gaussian 6 nm bands: agrees with Spectral Python's BandResampler (peer)
        peer = spectral.BandResampler(src.wavelengths_nm, wl, None, fwhm)(src.reflectance)
        assert np.max(np.abs(m.albedo - peer)) < 0.002
        assert m.model.albedo.shape == (200,)
        # energy: directional-hemispherical reflectance of every truth model below 1
        rho = directional_hemispherical_reflectance(m.model, np.array([0.0, 40.0, 80.0]),
                                                    n_mu=64, n_phi=96)
        assert np.all(rho < 1.0) and np.all(rho > 0.0)
        # the renderer's affine-in-albedo shortcut equals the model itself
        rng = np.random.default_rng(m.label)
        n = np.array([0.0, 0.0, 1.0])
        w_o = rng.normal(size=(50, 3))
        w_o[:, 2] = np.abs(w_o[:, 2]) + 0.3
        w_o /= np.linalg.norm(w_o, axis=1, keepdims=True)
        np.testing.assert_allclose(m.brdf(TINY.sun_vector, w_o, n),
                                   m.model.evaluate(TINY.sun_vector, w_o, n), rtol=2e-6,
                                   atol=1e-9)
        # sky table: Lambertian pavement reflects its albedo under a uniform sky
        if m.spec.model_type == "Lambertian":
            np.testing.assert_allclose(m.sky_reflectance(np.array([0.0, 30.0])),
                                       np.stack([m.albedo] * 2), rtol=1e-9)


def test_display_colours_are_colour_science_srgb():
    """The shipped colours equal colour-science's D65 sRGB of the shipped spectra."""
    assert importlib.util.find_spec("colour") is not None
    import warnings

    shipped = mats.display_colors()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # colour-science: no matplotlib, aligning shapes
        import colour

        for spec in mats.MATERIALS:
            s = read_csv_spectrum(mats.SPECTRA_DIR / spec.csv)
            sd = colour.SpectralDistribution(dict(zip(s.wavelengths_nm, s.reflectance)))
            sd = sd.copy().align(colour.SpectralShape(380, 780, 5),
                                 extrapolator_kwargs={"method": "Constant"})
            xyz = colour.sd_to_XYZ(sd, illuminant=colour.SDS_ILLUMINANTS["D65"]) / 100.0
            np.testing.assert_allclose(shipped[spec.csv],
                                       np.clip(colour.XYZ_to_sRGB(xyz), 0, 1), atol=6e-5)
    # and they look like their materials: red tile red, vegetation green-dominant over blue
    red = shipped["red_roof_tile.csv"]
    veg = shipped["vegetation.csv"]
    assert red[0] > red[1] > red[2]
    assert veg[1] > veg[2]


def test_shipped_spectra_regenerate_from_the_shared_libraries(shared_data):
    spec = importlib.util.spec_from_file_location(
        "make_demo_spectra", mats.SPECTRA_DIR.parents[2] / "tools" / "make_demo_spectra.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    built = tool.build(shared_data)
    assert len(built) == len(mats.MATERIALS)
    for m in mats.MATERIALS:
        stem = m.csv[:-4]
        shipped = read_csv_spectrum(mats.SPECTRA_DIR / m.csv)
        assert built[stem].name == m.library_name
        np.testing.assert_allclose(shipped.reflectance, built[stem].reflectance, atol=1e-9)
    # Berlin red clay tile 1 at 500 nm (x10000 in the library): interpolated, not invented
    from spectral_brdf.core.io.spectra import read_envi_library

    lib = read_envi_library(shared_data / "berlin-urban-speclib" / "library_berlin.hdr")
    src = lib.get("red clay tile 1")
    i = int(np.argmin(np.abs(src.wavelengths_nm - 503.0)))
    got = read_csv_spectrum(mats.SPECTRA_DIR / "red_roof_tile.csv")
    assert got.reflectance[503 - 440] == pytest.approx(src.reflectance[i], abs=1e-6)
