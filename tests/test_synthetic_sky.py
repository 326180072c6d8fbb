# SPDX-License-Identifier: GPL-3.0-or-later
"""The synthetic survey's skies (core/synthetic/sky.py) against known answers: clear-sky
irradiance against pvlib's SPECTRL2 resampled with the project's band response, sky-view
factors of simple analytic scenes, and the reflectance of open horizontal Lambertian ground."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pvlib import atmosphere
from pvlib.spectrum import spectrl2

from spectral_brdf.core.bands import resample_spectrum
from spectral_brdf.core.synthetic.config import SurveyConfig
from spectral_brdf.core.synthetic.materials import PAVEMENT, RED_TILE
from spectral_brdf.core.synthetic.render import Renderer
from spectral_brdf.core.synthetic.scene import Building, FlatZone, Scene, SurfaceSample, Terrain
from spectral_brdf.core.synthetic.sky import hemisphere_quadrature, physical_sky, sky_view_block


def _flat_scene(cfg, objects=(), length=None, width=None):
    """Horizontal pavement everywhere (plus optional objects) on the config's grid."""
    L = float(length or cfg.block_length_m)
    W = float(width or cfg.scene_width_m)
    g = float(cfg.ground_z_m)
    return Scene(origin_e_m=cfg.origin_e_m, origin_n_m=cfg.origin_n_m, ground_z_m=g,
                 block_length_m=L, width_m=W, terrain=Terrain(g, ()),
                 zones=(FlatZone(-50.0, W + 50.0, g, PAVEMENT),), objects=tuple(objects),
                 low_z_max=g + 1e-6)


def _grid(scene, gsd, width):
    nv, nu = int(round(scene.block_length_m / gsd)), int(round(width / gsd))
    uu, vv = np.meshgrid((np.arange(nu) + 0.5) * gsd, (np.arange(nv) + 0.5) * gsd)
    surf = scene._surface_uv(uu.ravel(), vv.ravel())
    return uu, vv, surf


def test_physical_sky_is_spectrl2_resampled_with_the_band_response():
    cfg = SurveyConfig.preset("tiny", sky="physical")
    elevation = 48.0
    sky = physical_sky(cfg, elevation, day_of_year=200)
    zenith = 90.0 - elevation
    ref = spectrl2(zenith, zenith, 0.0, cfg.ground_albedo, atmosphere.alt2pres(cfg.ground_z_m),
                   atmosphere.get_relative_airmass(zenith, "kasten1966"),
                   cfg.precipitable_water_cm, cfg.ozone_atm_cm, cfg.aerosol_turbidity_500nm,
                   dayofyear=200)
    wl = np.asarray(ref["wavelength"])
    for got, key in ((sky.direct_normal, "dni"), (sky.diffuse_horizontal, "dhi")):
        want = resample_spectrum(wl, np.asarray(ref[key]).ravel(), cfg.wavelengths_nm,
                                 cfg.fwhm_array_nm)
        np.testing.assert_allclose(got, want, rtol=3e-5)
    cos_z = math.cos(math.radians(zenith))
    np.testing.assert_allclose(sky.total, sky.direct_normal * cos_z + sky.diffuse_horizontal)
    np.testing.assert_allclose(sky.fraction, sky.diffuse_horizontal / sky.total)
    # a clear sky is blue: its share falls from ~25 % at 440 nm to ~6 % at 900 nm
    assert 0.2 < sky.fraction[0] < 0.3 and 0.04 < sky.fraction[-1] < 0.08
    assert np.all(np.diff(sky.fraction[:60]) < 0)


def test_sky_quadrature_weights():
    az, edges, dirs, omega = hemisphere_quadrature(24, 8)
    assert dirs.shape == (24, 8, 3) and az.size == 24
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0)
    np.testing.assert_allclose(omega.sum() * 24, 2.0 * np.pi)


@pytest.fixture(scope="module")
def lone_building():
    """A hip roof alone on flat ground (block 40 m, rays cast to 15 m: the block's copies of
    the building are out of reach of the roof and of ground far from it)."""
    cfg = SurveyConfig.preset("tiny")
    b = Building(cu=30.0, cv=20.0, a=6.0, b=4.0, psi_rad=0.4, base_z=cfg.ground_z_m,
                 eave_h=4.0, slope_deg=35.0, hip=True, label=RED_TILE)
    scene = _flat_scene(cfg, [b], length=40.0, width=60.0)
    view = sky_view_block(scene, 0.25, 60.0, max_distance_m=15.0)
    uu, vv, surf = _grid(scene, 0.25, 60.0)
    return scene, b, view, uu, vv, surf


def test_sky_view_of_open_ground_is_one_and_of_a_free_facet_half_one_plus_nz(lone_building):
    scene, b, view, uu, vv, surf = lone_building
    n = surf.normal.reshape(uu.shape + (3,))
    roof = surf.part.reshape(uu.shape) == 0
    assert roof.sum() > 500 and n[roof][:, 2].min() < 0.82   # 35 deg facets
    expect = 0.5 * (1.0 + n[..., 2])
    np.testing.assert_allclose(view.values[roof], expect[roof], atol=1e-6)
    # ground farther than the ray reach from the footprint of every copy of the building
    u0, u1, v0, v1 = b.bbox
    far = np.ones(uu.shape, dtype=bool)
    for shift in (-40.0, 0.0, 40.0):
        du = np.maximum(np.maximum(u0 - uu, uu - u1), 0.0)
        dv = np.maximum(np.maximum(v0 + shift - vv, vv - v1 - shift), 0.0)
        far &= np.hypot(du, dv) > 15.5
    assert far.sum() > 1000
    np.testing.assert_allclose(view.values[far], 1.0, atol=1e-6)
    # the quadrature itself: (1/pi) int max(0, n.w) over the open sky = (1 + n_z)/2
    np.testing.assert_allclose(view.open_quadrature[roof], expect[roof], atol=5e-3)
    # ground beside the building sees less sky
    near = (~roof) & (np.hypot(uu - 30.0, vv - 20.0) < 8.0)
    assert view.values[near].min() < 0.7


def test_sky_view_beside_an_endless_wall_is_the_analytic_view_factor():
    """A building spanning the whole block along north repeats into an endless wall of height
    h; a horizontal point at distance d sees V = (1 + d / sqrt(d^2 + h^2)) / 2. The scene is
    sampled at cell centres, so the wall stands half a cell farther (d + gsd / 2)."""
    cfg = SurveyConfig.preset("tiny")
    gsd, h = 0.25, 4.0
    wall = Building(cu=30.0, cv=20.0, a=20.0, b=4.0, psi_rad=np.pi / 2, base_z=cfg.ground_z_m,
                    eave_h=h, slope_deg=10.0, label=RED_TILE)
    scene = _flat_scene(cfg, [wall], length=40.0, width=60.0)
    view = sky_view_block(scene, gsd, 60.0)
    for d in (1.125, 2.125, 4.125, 8.125):
        x = np.array([cfg.origin_e_m + 34.0 + d])
        got = view.at(x, np.array([cfg.origin_n_m + 10.125]))[0]
        de = d + 0.5 * gsd
        assert got == pytest.approx(0.5 * (1.0 + de / math.hypot(de, h)), abs=6e-3), d


@pytest.mark.parametrize("sky", ["mild", "physical", "none"])
def test_open_horizontal_lambertian_ground_reads_its_albedo_whatever_the_sky(sky):
    cfg = SurveyConfig.preset("tiny", noise=False, sky=sky)
    renderer = Renderer(cfg, scene=_flat_scene(cfg))
    pavement = renderer.materials[PAVEMENT - 1]
    assert pavement.spec.model_type == "Lambertian"
    if sky == "physical":
        np.testing.assert_allclose(renderer.sky_view.values, 1.0, atol=1e-6)
    for swath in renderer.swaths:
        chunk = renderer.render(swath, 0, 8, 0)
        assert np.all(chunk.geometry[..., 5] == 1.0)            # all sunlit
        np.testing.assert_allclose(chunk.clean, np.broadcast_to(pavement.albedo,
                                                                chunk.clean.shape),
                                   rtol=2e-6, atol=1e-7)


def test_shadowed_open_horizontal_lambertian_reads_albedo_times_sky_fraction():
    cfg = SurveyConfig.preset("tiny", noise=False, sky="physical")
    renderer = Renderer(cfg, scene=_flat_scene(cfg))   # the sky view is passed to reflectance
    pavement = renderer.materials[PAVEMENT - 1]
    n = 5
    surf = SurfaceSample(z=np.full(n, cfg.ground_z_m), dzdx=np.zeros(n), dzdy=np.zeros(n),
                         label=np.full(n, PAVEMENT, dtype=np.uint8), part=np.full(n, -1),
                         facet=np.zeros(n, dtype=np.int8))
    theta_o = np.linspace(0.0, 40.0, n)
    w_o = np.stack([np.sin(np.radians(theta_o)), np.zeros(n), np.cos(np.radians(theta_o))], -1)
    r = renderer.reflectance(surf, w_o, np.zeros(n, dtype=bool), np.full(n, 0.8), theta_o,
                             np.ones(n))
    np.testing.assert_allclose(r, np.outer(np.ones(n), renderer.sky_model.fraction
                                           * pavement.albedo), rtol=2e-6)
    # and with part of the sky hidden, in proportion to the sky-view factor
    r = renderer.reflectance(surf, w_o, np.zeros(n, dtype=bool), np.full(n, 0.8), theta_o,
                             np.full(n, 0.6))
    np.testing.assert_allclose(r, 0.6 * np.outer(np.ones(n), renderer.sky_model.fraction
                                                 * pavement.albedo), rtol=2e-6)
