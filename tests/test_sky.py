# SPDX-License-Identifier: GPL-3.0-or-later
"""The sky term (core/sky.py, core/skyview.py): known answers on constructed scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spectral_brdf.core import sky, skyview


# --- sky-view factor -------------------------------------------------------------------------

@pytest.mark.parametrize("tilt_deg", [0.0, 10.0, 30.0, 60.0, 89.0])
def test_unobstructed_tilted_facet_sees_one_plus_nz_over_two(tilt_deg):
    t = math.radians(tilt_deg)
    n = np.array([[math.sin(t) * math.sin(0.7), math.sin(t) * math.cos(0.7), math.cos(t)]])
    v = skyview.sky_view_factor(n, np.zeros((1, 16)))
    assert v[0] == pytest.approx((1.0 + math.cos(t)) / 2.0, rel=2e-3)


def test_open_horizontal_ground_is_exactly_one():
    assert skyview.sky_view_factor(np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 16)))[0] == \
        pytest.approx(1.0, abs=1e-12)


def test_street_canyon_floor_matches_the_analytic_view_factor():
    # An infinite north-south canyon of width W between walls of height H: the floor's centre
    # sees V = 1 / sqrt(1 + (2H/W)^2) (integral of cos^2 of the horizon over azimuth / 2 pi).
    width, height, cell = 10.0, 5.0, 0.1
    wall = 50
    z = np.zeros((400, int(width / cell) + 2 * wall), dtype=np.float32)
    z[:, :wall] = height
    z[:, -wall:] = height
    hz = skyview.horizon_elevations(z, cell, max_distance_m=40.0, tolerance_m=0.0)
    assert hz.shape == (16,) + z.shape
    r, c = z.shape[0] // 2, z.shape[1] // 2
    assert hz[4, r, c] == pytest.approx(math.atan(height / (width / 2)), abs=0.01)  # east wall
    assert hz[0, r, c] == pytest.approx(0.0, abs=1e-6)                             # along it
    v = skyview.sky_view_factor(np.array([[0.0, 0.0, 1.0]]), hz[:, r, c][None, :])
    assert v[0] == pytest.approx(1.0 / math.sqrt(1.0 + (2 * height / width) ** 2), rel=0.015)


def test_nan_cells_never_obstruct():
    z = np.zeros((50, 50), dtype=np.float32)
    z[:, 30:] = np.nan
    hz = skyview.horizon_elevations(z, 0.2, tolerance_m=0.0)
    assert np.all(hz[:, :, :30] == 0.0)
    assert np.isnan(hz[:, :, 30:]).all()


# --- the estimate ----------------------------------------------------------------------------

def _scene(radiance: bool, n=4000, seed=1):
    """Two Lambertian materials, sunlit (tilted and horizontal) and shadowed pixels, an
    isotropic sky of known spectral fraction, apparent reflectance as the pipeline sees it."""
    rng = np.random.default_rng(seed)
    wl = np.linspace(440.0, 900.0, 60)
    s = 0.25 * (wl / 440.0) ** -2.0                          # E_s / E_tot
    rho = np.stack([0.05 + 0.3 * (wl - 440) / 460, np.full(wl.size, 0.2)])
    cos_ts = math.cos(math.radians(35.0))
    if radiance:  # A normalised by the direct sun: sigma = E_s / (E_d cos ts), d = 1
        sigma, d = s / (1 - s), np.ones_like(s)
    else:
        sigma, d = s, 1 - s
    labels = rng.integers(1, 3, n)
    tilt = np.where(rng.random(n) < 0.5, 0.0, rng.uniform(0, 40, n))
    cos_i = np.clip(np.cos(np.radians(35.0 - tilt * rng.choice([-1, 1], n))), 0.05, None)
    c = cos_i / cos_ts
    c[tilt == 0] = 1.0
    view = np.where(tilt == 0, rng.uniform(0.92, 1.0, n), (1 + np.cos(np.radians(tilt))) / 2)
    r = rho[labels - 1]
    sunlit = r * (d[None, :] * c[:, None] + sigma[None, :] * view[:, None])
    shadow_view = rng.uniform(0.4, 1.0, n)
    shadowed = r * sigma[None, :] * shadow_view[:, None]
    return dict(wl=wl, s=s, sigma=sigma, d=d, rho=rho, labels=labels, c=c, cos_i=cos_i,
                cos_ts=cos_ts, view=view, sunlit=sunlit, shadowed=shadowed,
                shadow_view=shadow_view, horizontal=(tilt == 0))


def _accumulate(sc, shadowed: bool = True) -> "sky.SkyAccumulator":
    """The scene's sunlit pixels (and its shadowed ones) in a SkyAccumulator."""
    acc = sky.SkyAccumulator(2, sc["wl"].size)
    acc.add_sunlit(sc["labels"], sc["sunlit"], sc["c"], sc["view"], sc["horizontal"])
    if shadowed:
        acc.add_shadowed(sc["labels"], sc["shadowed"], sc["shadow_view"])
    return acc


@pytest.mark.parametrize("radiance", [False, True])
def test_estimate_recovers_the_sky_fraction_and_removes_the_sky(radiance):
    sc = _scene(radiance)
    acc = _accumulate(sc)
    est = sky.estimate_sky(acc, ["a", "b"], radiance=radiance)
    assert est.mode == "estimate"
    np.testing.assert_allclose(est.sky_fraction, sc["s"], rtol=1e-6)
    np.testing.assert_allclose(est.correction, sc["rho"] * sc["sigma"][None, :], rtol=1e-6)
    f = est.brdf(sc["sunlit"], sc["labels"], sc["view"], sc["cos_ts"], sc["cos_i"])
    np.testing.assert_allclose(f, sc["rho"][sc["labels"] - 1] / math.pi, rtol=1e-5)
    naive = sky.SkyEstimate.none(2, sc["wl"].size, "test").brdf(
        sc["sunlit"], sc["labels"], None, sc["cos_ts"], sc["cos_i"])
    # without the correction the BRDF is off by sigma (V / c - 1) (reflectance) or
    # sigma V / c (radiance): high where the sun is grazing
    bias = naive / f - 1
    c = sc["c"][:, None]
    expected = sc["sigma"] * sc["view"][:, None] / c - (0.0 if radiance else sc["sigma"])
    np.testing.assert_allclose(bias, expected, rtol=1e-4, atol=1e-6)
    grazing = sc["cos_i"] < 0.3
    assert np.nanmedian(bias[grazing]) > 0.1


def test_outlier_pixels_do_not_move_the_shadow_mean():
    sc = _scene(False)
    acc = _accumulate(sc, shadowed=False)
    polluted = sc["shadowed"].copy()
    polluted[:200] = sc["sunlit"][:200] / sc["shadow_view"][:200, None]  # sunlit, misplaced
    acc.add_shadowed(sc["labels"], polluted, sc["shadow_view"])
    est = sky.estimate_sky(acc, ["a", "b"], radiance=False)
    np.testing.assert_allclose(est.sky_fraction, sc["s"], rtol=1e-6)


def test_no_shadow_means_no_estimate():
    sc = _scene(False)
    acc = _accumulate(sc, shadowed=False)
    assert sky.estimate_sky(acc, ["a", "b"], radiance=False) is None


def test_material_without_shadow_gets_sky_times_albedo():
    sc = _scene(False)
    acc = _accumulate(sc, shadowed=False)
    only_a = sc["labels"] == 1
    acc.add_shadowed(sc["labels"][only_a], sc["shadowed"][only_a], sc["shadow_view"][only_a])
    est = sky.estimate_sky(acc, ["a", "b"], radiance=False)
    assert est.materials[1]["correction"].startswith("sky fraction x albedo")
    np.testing.assert_allclose(est.correction[1], sc["rho"][1] * sc["sigma"], rtol=1e-6)


def test_shadowed_pixels_match_their_material_only_with_the_sky_tint():
    wl = np.linspace(440.0, 900.0, 100)
    s = sky.prior_sky_fraction(wl, 35.0)
    assert s[0] > 2.5 * s[-1] > 0          # the clear sky is blue
    refs = np.stack([np.full(wl.size, 0.3), 0.05 + 0.4 * (wl - 440) / 460])
    shadowed = refs * s[None, :] * 0.8
    plain = sky.label_shadowed(shadowed, refs, [0.15, 0.15], np.ones(wl.size))
    tinted = sky.label_shadowed(shadowed, refs, [0.15, 0.15], s)
    assert list(plain) == [0, 1]           # SAM alone misses one and mislabels the other
    assert list(tinted) == [1, 2]


@pytest.mark.parametrize("radiance", [False, True])
def test_the_pipeline_brdf_with_the_sky_term_equals_the_estimate_s(radiance):
    """SwathRadiometry.brdf(values, sky_apparent=..., direct_share=...) on the values as read
    (radiance in uW cm-2 sr-1 nm-1, or reflectance) equals SkyEstimate.brdf on A."""
    from spectral_brdf.core.radiance import SwathRadiometry

    sc = _scene(radiance)
    acc = _accumulate(sc)
    est = sky.estimate_sky(acc, ["a", "b"], radiance=radiance)
    e = np.linspace(1.2, 1.9, sc["wl"].size)                      # W m-2 nm-1, direct normal
    if radiance:
        rad = SwathRadiometry("radiance", sc["cos_ts"], "uW cm-2 sr-1 nm-1", 0.01, e)
        values = (sc["sunlit"] * e * sc["cos_ts"] / math.pi / 0.01).astype(np.float32)
        np.testing.assert_allclose(rad.reflectance(values), sc["sunlit"], rtol=1e-5)
    else:
        rad = SwathRadiometry("reflectance", sc["cos_ts"])
        values = sc["sunlit"].astype(np.float32)
    f = rad.brdf(values, sc["cos_i"], sky_apparent=est.term(sc["labels"], sc["view"]),
                 direct_share=est.direct_share)
    np.testing.assert_allclose(f, sc["rho"][sc["labels"] - 1] / math.pi, rtol=2e-4)


def test_a_swath_lit_mostly_by_the_sky_is_refused():
    from spectral_brdf.core.errors import InputError

    sc = _scene(False)
    acc = sky.SkyAccumulator(2, sc["wl"].size)
    hazy = sc["s"] * 0 + 0.7                                  # 70 % of the light is sky
    d, sigma = 1 - hazy, hazy
    r = sc["rho"][sc["labels"] - 1]
    sunlit = r * (d[None, :] * sc["c"][:, None] + sigma[None, :] * sc["view"][:, None])
    acc.add_sunlit(sc["labels"], sunlit, sc["c"], sc["view"], sc["horizontal"])
    acc.add_shadowed(sc["labels"], r * sigma * sc["shadow_view"][:, None], sc["shadow_view"])
    est = sky.estimate_sky(acc, ["a", "b"], radiance=False)
    np.testing.assert_allclose(est.sky_fraction, 0.7, rtol=1e-6)
    with pytest.raises(InputError, match=r"swath 'x': the sky gives 70 % of the light"):
        sky.check_sky_fraction(est, "swath 'x'")
    clear = sky.estimate_sky(_accumulate(_scene(False)), ["a", "b"], radiance=False)
    sky.check_sky_fraction(clear, "swath 'x'")                # 6-25 %: accepted
