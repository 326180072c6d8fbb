# SPDX-License-Identifier: GPL-3.0-or-later
"""Mitsuba 3 export: the scene files loaded with mi.load_file and tiny scalar_spectral renders
of a plane under a directional sun (orthographic camera, a 1 nm spectral film band)."""

from __future__ import annotations

import numpy as np
import pytest

from export_demo import demo_fit, demo_results
from spectral_brdf.core.brdf_models import DiffuseGGX, Lambertian
from spectral_brdf.core.export import export_results
from spectral_brdf.core.export.mitsuba_measured import MeasuredTable
from spectral_brdf.core.results import read_material_brdf

mi = pytest.importorskip("mitsuba")  # an install without the export extra cannot run these

IRRADIANCE = 2.5  # W m^-2 nm^-1, flat


@pytest.fixture(scope="module")
def variant():
    mi.set_variant("scalar_spectral")
    from spectral_brdf.core.export import mitsuba_measured

    mitsuba_measured.register()
    return mi


@pytest.fixture(scope="session")
def results(tmp_path_factory):
    return demo_results(tmp_path_factory)


@pytest.fixture(scope="session")
def mitsuba_out(results, tmp_path_factory):
    out = tmp_path_factory.mktemp("mitsuba")
    return out, export_results(results, "mitsuba", out)


def _dir(theta_deg, phi_deg=0.0):
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


def _bsdfs(scene):
    return {s.bsdf().id(): s.bsdf() for s in scene.shapes()}


def _render(bsdf, theta_i_deg, w_o, band_nm):
    """Mean radiance (W m^-2 sr^-1 nm^-1) over an 8 x 8 image of a large plane, sun in the x-z
    plane at theta_i, orthographic camera looking along -w_o, film band [band - 0.5, band + 0.5]."""
    w_i = _dir(theta_i_deg)
    up = [0, 1, 0] if abs(w_o[2]) > 0.99 else [0, 0, 1]
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "direct"},
        "sensor": {"type": "orthographic",
                   "to_world": mi.ScalarTransform4f().look_at(origin=list(5 * w_o), target=[0, 0, 0], up=up)
                   @ mi.ScalarTransform4f().scale([0.05, 0.05, 1]),
                   "film": {"type": "specfilm", "width": 8, "height": 8, "rfilter": {"type": "box"},
                            "band": {"type": "spectrum",
                                     "value": [(band_nm - 0.5, 1.0), (band_nm + 0.5, 1.0)]}},
                   "sampler": {"type": "independent", "sample_count": 4}},
        "sun": {"type": "directional", "direction": list(-w_i),
                "irradiance": {"type": "spectrum", "value": IRRADIANCE}},
        "plane": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale([20, 20, 1]),
                  "bsdf": bsdf}})
    img = np.array(mi.render(scene, seed=1))
    return float(img.mean()) / 1.0  # the band's sensitivity integrates to 1 nm


@pytest.mark.parametrize("slug,kind", [("ceramic-tile", DiffuseGGX), ("metal-roof", DiffuseGGX),
                                       ("red-roof-tile", Lambertian)])
def test_fitted_bsdfs_render_the_numpy_model(variant, results, mitsuba_out, slug, kind):
    out, _ = mitsuba_out
    scene = mi.load_file(str(out / "spectral_brdf_fitted.xml"))
    bsdf = _bsdfs(scene)[slug]
    fit = demo_fit(results, slug)
    assert isinstance(fit.model, kind)
    if kind is DiffuseGGX:
        assert (fit.model.metallic == 1.0) == (slug == "metal-roof")
    wl = fit.wavelengths_nm
    b = int(np.argmin(np.abs(wl - 661.0)))
    # The drone's geometry: sun zenith 15-45 deg, camera at nadir (and one view off nadir).
    for theta_i, w_o in ((15, _dir(0)), (30, _dir(0)), (45, _dir(0)), (30, _dir(20, 120))):
        f = fit.model.evaluate(_dir(theta_i), w_o, np.array([0, 0, 1.0]))[0, b]
        expected = f * IRRADIANCE * np.cos(np.radians(theta_i))
        got = _render(bsdf, theta_i, w_o, wl[b])
        assert got == pytest.approx(expected, rel=0.02), (slug, theta_i, got / expected)


def test_measured_plugin_renders_the_table(variant, results, mitsuba_out):
    out, _ = mitsuba_out
    scene = mi.load_file(str(out / "spectral_brdf_measured.xml"))
    bsdf = _bsdfs(scene)["vegetation"]
    assert "vegetation" in str(bsdf)
    table = read_material_brdf(results / "materials" / "vegetation")
    wl = table["wavelengths_nm"]
    edges = [table[k] for k in ("theta_i_edges_deg", "theta_o_edges_deg", "phi_o_edges_deg")]
    centres = [0.5 * (e[1:] + e[:-1]) for e in edges]
    for i in (0, 1, 2):
        count = np.where(np.isfinite(table["mean"][i]).all(-1), table["count"][i], 0)
        t, p = np.unravel_index(np.argmax(count), count.shape)  # the best-sampled cell
        for band in (550.0, 661.0, 800.0):
            b = int(np.argmin(np.abs(wl - band)))
            expected = table["mean"][i, t, p, b] * IRRADIANCE * np.cos(np.radians(centres[0][i]))
            got = _render(bsdf, centres[0][i], _dir(centres[1][t], centres[2][p]), wl[b])
            assert got == pytest.approx(expected, rel=0.02), (i, t, p, band, got / expected)


def test_measured_table_interpolates_and_fills_from_the_fit(results, mitsuba_out):
    out, _ = mitsuba_out
    tab = MeasuredTable(out / "ceramic-tile.measured.npz")
    table = read_material_brdf(results / "materials" / "ceramic-tile")
    fit = demo_fit(results, "ceramic-tile")
    ci, co, cp = (np.radians(0.5 * (table[k][1:] + table[k][:-1]))
                  for k in ("theta_i_edges_deg", "theta_o_edges_deg", "phi_o_edges_deg"))
    measured = (table["count"] > 0) & np.isfinite(table["mean"]).all(-1)
    i, t, p = np.argwhere(measured)[0]
    np.testing.assert_allclose(tab.spectrum(ci[i], co[t], cp[p]), table["mean"][i, t, p], rtol=1e-6)
    i, t, p = np.argwhere(~measured)[0]
    f = fit.model.evaluate(_dir(np.degrees(ci[i])), _dir(np.degrees(co[t]), np.degrees(cp[p])),
                           np.array([0, 0, 1.0]))[0]
    np.testing.assert_allclose(tab.spectrum(ci[i], co[t], cp[p]), f, rtol=1e-6)
    # Half-way between two theta_o centres: the mean of the two; phi_o wraps around 360 deg.
    mid = tab.spectrum(ci[1], 0.5 * (co[3] + co[4]), cp[5])
    np.testing.assert_allclose(mid, 0.5 * (tab.brdf[1, 3, 5] + tab.brdf[1, 4, 5]), rtol=1e-6)
    wrap = tab.spectrum(ci[1], co[3], cp[-1] + 0.5 * (cp[1] - cp[0]))
    np.testing.assert_allclose(wrap, 0.5 * (tab.brdf[1, 3, -1] + tab.brdf[1, 3, 0]), rtol=1e-6)
    assert tab.value(ci[1], co[3], cp[5], [300.0])[0] == pytest.approx(tab.brdf[1, 3, 5, 0])


def _plugin_bsdf(out, slug):
    return mi.load_dict({"type": "spectral_brdf_measured",
                         "filename": str(out / f"{slug}.measured.npz")})


def test_measured_plugin_samples_from_the_fit_consistently(variant, results, mitsuba_out):
    from spectral_brdf.core.brdf_models import _hemisphere_quadrature
    from spectral_brdf.core.export.mitsuba_measured import sampling_lobe

    out, _ = mitsuba_out
    fit = demo_fit(results, "metal-roof")
    q, alpha = sampling_lobe(fit.model.to_dict())
    assert q == 0.95 and alpha == pytest.approx(fit.model.roughness ** 2)
    assert sampling_lobe(demo_fit(results, "red-roof-tile").model.to_dict())[0] == 0.0
    bsdf = _plugin_bsdf(out, "metal-roof")
    ctx = mi.BSDFContext()
    si = mi.SurfaceInteraction3f()
    si.wavelengths = mi.Spectrum(500.0, 600.0, 661.0, 800.0)
    rng = np.random.default_rng(3)
    dirs, weights = _hemisphere_quadrature(64, 64)
    for theta in (0.0, 35.0, 70.0):
        si.wi = mi.Vector3f(*_dir(theta, 40.0))
        for _ in range(50):  # sample(): its pdf is pdf(), its weight eval / pdf
            bs, w = bsdf.sample(ctx, si, float(rng.random()), mi.Point2f(*rng.random(2)))
            if bs.pdf == 0:
                continue
            assert bs.pdf == pytest.approx(bsdf.pdf(ctx, si, bs.wo), rel=1e-5)
            np.testing.assert_allclose(np.array(w) * bs.pdf, np.array(bsdf.eval(ctx, si, bs.wo)), rtol=1e-5)
        # The pdf integrates (Gauss-Legendre in cos theta) to the probability that a sample is
        # above the horizon: 1 - q + q P(mirrored visible normal above the horizon). At normal
        # incidence that is GGX's P(tan^2 theta_h < 1) = 1 / (1 + alpha^2); else counted.
        total = sum(wt * bsdf.pdf(ctx, si, mi.Vector3f(*d)) / d[2] for d, wt in zip(dirs, weights))
        if theta == 0.0:
            above = 1.0 / (1.0 + alpha ** 2)
        else:
            lobe = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, alpha, True)
            u = rng.random((20000, 2))
            above = np.mean([mi.reflect(si.wi, lobe.sample(si.wi, mi.Point2f(*x))[0])[2] > 0 for x in u])
        assert total == pytest.approx(1.0 - q + q * above, abs=0.01), theta


def test_measured_plugin_under_a_uniform_sky_by_bsdf_sampling(variant, results, mitsuba_out):
    # BSDF sampling only (no emitter sampling): the nadir radiance under a uniform sky of
    # radiance L is L times the table's hemispherical-directional reflectance.
    from spectral_brdf.core.brdf_models import _hemisphere_quadrature

    out, _ = mitsuba_out
    tab = MeasuredTable(out / "metal-roof.measured.npz")
    wl = tab.wavelengths_nm
    b = int(np.argmin(np.abs(wl - 661.0)))
    dirs, weights = _hemisphere_quadrature(48, 48)
    rho = sum(wt * tab.spectrum(np.arccos(d[2]), 0.0, -np.arctan2(d[1], d[0]))[b]
              for d, wt in zip(dirs, weights))
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "direct", "emitter_samples": 0, "bsdf_samples": 64},
        "sensor": {"type": "orthographic",
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0])
                   @ mi.ScalarTransform4f().scale([0.05, 0.05, 1]),
                   "film": {"type": "specfilm", "width": 4, "height": 4, "rfilter": {"type": "box"},
                            "band": {"type": "spectrum", "value": [(wl[b] - 0.5, 1.0), (wl[b] + 0.5, 1.0)]}},
                   "sampler": {"type": "independent", "sample_count": 16}},
        "sky": {"type": "constant", "radiance": {"type": "spectrum", "value": IRRADIANCE}},
        "plane": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale([50, 50, 1]),
                  "bsdf": _plugin_bsdf(out, "metal-roof")}})
    got = float(np.array(mi.render(scene, seed=2)).mean())
    assert got == pytest.approx(rho * IRRADIANCE, rel=0.02)
