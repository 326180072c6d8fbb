# SPDX-License-Identifier: GPL-3.0-or-later
"""BRDF from reflectance and radiance against analytic surfaces with real spectra."""

from __future__ import annotations

import numpy as np
import pytest

from spectral_brdf.core.frames import local_angles
from spectral_brdf.core.radiometry import (
    brdf_from_radiance,
    brdf_from_reflectance,
    radiance_from_brdf,
    reflectance_from_brdf,
)
from spectral_brdf.core.sensor import view_vectors_flight_line
from spectral_brdf.core.solar import sun_vector

SUN_ELEVATION_DEG, SUN_AZIMUTH_DEG = 54.62, 137.51  # the paper's flight
W_I = sun_vector(SUN_ELEVATION_DEG, SUN_AZIMUTH_DEG)
COS_SUN = np.sin(np.radians(SUN_ELEVATION_DEG))


@pytest.fixture(scope="module")
def clay_tile_albedo(shared_data):
    """A real spectrum: 'red clay tile 1' of the Berlin urban library, read by Spectral Python."""
    import spectral

    folder = shared_data / "berlin-urban-speclib"
    lib = spectral.envi.open(str(folder / "library_berlin.hdr"), str(folder / "library_berlin.sli"))
    index = lib.names.index("red clay tile 1")
    albedo = np.asarray(lib.spectra[index], dtype=np.float64) / 10000.0
    assert albedo.shape == (177,) and 0.02 < albedo.min() < albedo.max() < 0.7
    return albedo


def _solar_irradiance(wavelengths_nm):
    """Direct irradiance at 1 au of a 5772 K black-body sun (W m-2 nm-1), normal to the beam."""
    h, c, k = 6.62607015e-34, 299792458.0, 1.380649e-23
    lam = np.asarray(wavelengths_nm) * 1e-9
    radiance = 2 * h * c**2 / lam**5 / np.expm1(h * c / (lam * k * 5772.0))  # W m-2 sr-1 m-1
    solid_angle_sr = np.pi * (6.957e8 / 1.496e11) ** 2
    return radiance * solid_angle_sr * 1e-9


def _panel_reflectance(radiance, irradiance, cos_sun):
    """Empirical line: the radiance of a horizontal white Lambertian panel is E cos(ts) / pi."""
    return radiance / (irradiance * cos_sun / np.pi)


def _flight_views(n):
    rng = np.random.default_rng(0)
    positions = np.column_stack([rng.uniform(0, 80, n), rng.uniform(-30, 30, n), np.zeros(n)])
    return view_vectors_flight_line(positions, (0.0, 0.0), (80.0, 0.0), 100.0)


def test_horizontal_lambertian_reads_its_albedo_and_gives_albedo_over_pi(clay_tile_albedo):
    wavelengths_nm = np.linspace(460.0, 2409.0, clay_tile_albedo.size)
    irradiance = _solar_irradiance(wavelengths_nm)
    n = np.tile([0.0, 0.0, 1.0], (300, 1))
    cos_i = n @ W_I
    f_true = np.tile(clay_tile_albedo / np.pi, (300, 1))
    radiance = radiance_from_brdf(f_true, irradiance, cos_i).astype(np.float64)
    reflectance = _panel_reflectance(radiance, irradiance, COS_SUN)
    # The defining property of the empirical line: flat Lambertian ground reads R = a, any view.
    np.testing.assert_allclose(reflectance, np.tile(clay_tile_albedo, (300, 1)), rtol=1e-6)
    f_refl = brdf_from_reflectance(reflectance, COS_SUN, cos_i)
    f_rad = brdf_from_radiance(radiance, irradiance, cos_i)
    assert f_refl.dtype == np.float32 and f_rad.dtype == np.float32 and f_refl.shape == (300, 177)
    np.testing.assert_allclose(f_refl, f_true, rtol=1e-6)
    np.testing.assert_allclose(f_rad, f_true, rtol=1e-6)
    # ...at any sun elevation as well.
    for elevation in (10.0, 35.0, 80.0):
        cos_sun = np.sin(np.radians(elevation))
        f = brdf_from_reflectance(np.tile(clay_tile_albedo, (3, 1)), cos_sun, np.full(3, cos_sun))
        np.testing.assert_allclose(f, np.tile(clay_tile_albedo / np.pi, (3, 1)), rtol=1e-6)


def test_tilted_lambertian_facets_give_albedo_over_pi(clay_tile_albedo):
    """R = a (w_i . n) / cos(theta_sun) on a tilted facet; f must still be a / pi."""
    rng = np.random.default_rng(1)
    tilt = np.radians(rng.uniform(0, 85, 500))  # up to near-vertical walls
    aspect = np.radians(rng.uniform(0, 360, 500))
    n = np.column_stack([np.sin(tilt) * np.sin(aspect), np.sin(tilt) * np.cos(aspect), np.cos(tilt)])
    cos_i = n @ W_I
    lit = cos_i > 0
    reflectance = clay_tile_albedo[None, :] * (np.clip(cos_i, 0, None) / COS_SUN)[:, None]
    f = brdf_from_reflectance(reflectance, COS_SUN, cos_i)
    np.testing.assert_allclose(f[lit], np.tile(clay_tile_albedo / np.pi, (lit.sum(), 1)), rtol=1e-6)
    np.testing.assert_array_equal(np.isnan(f).all(axis=1), ~lit)  # sun behind facet: no BRDF
    assert lit.sum() > 300 and (~lit).sum() > 10


def test_non_lambertian_round_trip_through_the_sensor():
    """A view-dependent analytic BRDF (Lambert + Blinn-Phong lobe) on tilted facets seen from a
    flight line: radiance -> panel reflectance -> f recovers the model, both ways."""
    rng = np.random.default_rng(2)
    n_samples = 400
    wavelengths_nm = np.linspace(440.0, 900.0, 50)
    irradiance = _solar_irradiance(wavelengths_nm)
    albedo = 0.1 + 0.3 * (wavelengths_nm - 440.0) / 460.0
    tilt = np.radians(rng.uniform(0, 30, n_samples))
    aspect = np.radians(rng.uniform(0, 360, n_samples))
    n = np.column_stack([np.sin(tilt) * np.sin(aspect), np.sin(tilt) * np.cos(aspect), np.cos(tilt)])
    w_o = _flight_views(n_samples)
    half = W_I + w_o
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    lobe = 0.8 * (40 + 2) / (8 * np.pi) * np.clip(np.sum(half * n, axis=1), 0, None) ** 40
    f_true = albedo[None, :] / np.pi + lobe[:, None] * np.ones_like(albedo)[None, :]
    cos_i = n @ W_I
    radiance = f_true * irradiance[None, :] * cos_i[:, None]
    reflectance = _panel_reflectance(radiance, irradiance, COS_SUN)
    np.testing.assert_allclose(brdf_from_reflectance(reflectance, COS_SUN, cos_i), f_true, rtol=1e-6)
    np.testing.assert_allclose(brdf_from_radiance(radiance, irradiance, cos_i), f_true, rtol=1e-6)
    np.testing.assert_allclose(reflectance_from_brdf(f_true, COS_SUN, cos_i), reflectance, rtol=1e-6)
    # The lobe makes it view dependent: the recovered f varies across the swath.
    assert np.ptp(lobe) > 0.1
    theta_i, _, _ = local_angles(W_I, w_o, n)
    np.testing.assert_allclose(np.cos(np.radians(theta_i)), cos_i, atol=1e-12)


def test_unusable_inputs():
    f = brdf_from_radiance(np.ones((2, 3)), [1.0, 0.0, 2.0], [0.5, -0.1])
    np.testing.assert_allclose(f[0], [2.0, np.nan, 1.0])
    assert np.isnan(f[1]).all()
    with pytest.raises(ValueError, match="cos_sun_zenith"):
        brdf_from_reflectance(np.ones((2, 3)), 0.0, [0.5, 0.5])
    with pytest.raises(ValueError, match="cos_i"):
        brdf_from_reflectance(np.ones((2, 3)), 0.5, [0.5, 0.5, 0.5])
    r = np.array([[0.2, np.nan]], dtype=np.float32)
    np.testing.assert_array_equal(np.isnan(brdf_from_reflectance(r, 0.5, [0.5])), [[False, True]])
