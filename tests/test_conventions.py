# SPDX-License-Identifier: GPL-3.0-or-later
"""The three known errors of Jurado et al. (2021), each pinned (docs/CONVENTIONS.md)."""

from __future__ import annotations

import numpy as np

from spectral_brdf.core.frames import local_angles
from spectral_brdf.core.radiometry import brdf_from_reflectance
from spectral_brdf.core.solar import daylight_times, solar_position, sun_vector

PAPER_ELEVATION_DEG, PAPER_AZIMUTH_DEG = 54.62, 137.51
# The worked example of docs/CONVENTIONS.md.
PAPER_SUN = np.array([0.391090, -0.426949, 0.815330])


def paper_eq2(theta_deg, phi_deg):
    """Eq. (2) as printed: (sin t cos p, sin t sin p, cos t), with t named the elevation."""
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


# --- (1) Eq. (2) uses the zenith angle's sines and cosines but is fed the elevation ------------

def test_sun_vector_uses_the_elevation_as_an_elevation():
    w_i = sun_vector(PAPER_ELEVATION_DEG, PAPER_AZIMUTH_DEG)
    np.testing.assert_allclose(w_i, PAPER_SUN, atol=5e-7)
    np.testing.assert_allclose(w_i[2], np.sin(np.radians(PAPER_ELEVATION_DEG)), atol=1e-15)
    assert abs(np.degrees(np.arcsin(w_i[2])) - 54.62) < 1e-10
    literal = paper_eq2(PAPER_ELEVATION_DEG, PAPER_AZIMUTH_DEG)
    np.testing.assert_allclose(literal[2], 0.578997, atol=1e-6)   # cos(54.62): the sun at 35.38 deg
    assert abs(np.degrees(np.arcsin(literal[2])) - 35.38) < 1e-10
    # The literal Eq. (2) sun is 89.9 deg away from the real one (wrong height and quadrant).
    np.testing.assert_allclose(np.degrees(np.arccos(literal @ w_i)), 89.896, atol=1e-3)


# --- (2) a compass azimuth gives (sin a, cos a) horizontally, not (cos a, sin a) -------------

def test_compass_azimuth_east_is_plus_x_north_is_plus_y():
    np.testing.assert_allclose(sun_vector(0.0, 90.0), [1.0, 0.0, 0.0], atol=1e-15)   # east
    np.testing.assert_allclose(sun_vector(0.0, 0.0), [0.0, 1.0, 0.0], atol=1e-15)    # north
    w_i = sun_vector(PAPER_ELEVATION_DEG, PAPER_AZIMUTH_DEG)
    assert w_i[0] > 0.0 and w_i[1] < 0.0                                            # south-east
    # Even with the zenith put right, Eq. (2)'s (cos a, sin a) swaps east and north: its sun
    # would stand in the north-west, the mirror image about the NE diagonal.
    zenith_fixed = paper_eq2(90.0 - PAPER_ELEVATION_DEG, PAPER_AZIMUTH_DEG)
    np.testing.assert_allclose(zenith_fixed, w_i[[1, 0, 2]], atol=1e-15)
    assert zenith_fixed[0] < 0.0 and zenith_fixed[1] > 0.0


def test_the_morning_sun_is_in_the_east():
    """Physical anchor: the paper's morning flight at Vila Real has the sun east of the meridian,
    and at the equinox the sun rises due east (azimuth 90 -> +x)."""
    e, a = solar_position("2021-07-14T09:00:00Z", 41.29, -7.74)
    assert 60.0 < a < 120.0 and sun_vector(e, a)[0] > 0.5
    rise = daylight_times("2021-03-20", 41.29, -7.74, 0.0).start_utc
    e, a = solar_position(rise, 41.29, -7.74)
    assert abs(a - 90.0) < 1.5
    np.testing.assert_allclose(sun_vector(e, a), [1.0, 0.0, 0.0], atol=0.03)


# --- (3) Eq. (5) is for radiance; reflectance needs cos(theta_sun) / pi --------------------

def test_flat_lambertian_brdf_is_albedo_over_pi_not_eq5_on_reflectance():
    albedo = np.array([[0.05, 0.3, 0.9]])
    cos_sun = sun_vector(PAPER_ELEVATION_DEG, PAPER_AZIMUTH_DEG)[2]
    cos_i = np.array([cos_sun])             # horizontal facet: w_i . n = cos(theta_sun)
    reflectance = albedo                    # the empirical line's defining property
    f = brdf_from_reflectance(reflectance, cos_sun, cos_i)
    np.testing.assert_allclose(f, albedo / np.pi, rtol=1e-6)
    eq5_on_reflectance = reflectance / cos_i[:, None]   # Eq. (5) with R for L_o / (L_i dw)
    np.testing.assert_allclose(eq5_on_reflectance / f, np.pi / cos_sun, rtol=1e-6)
    np.testing.assert_allclose(np.pi / cos_sun, 3.8532, atol=1e-4)
    # Energy: the directional-hemispherical reflectance of a Lambertian f is pi f. The project's
    # gives back the albedo; Eq. (5) on reflectance would reflect 3.5x the light it receives.
    np.testing.assert_allclose(np.pi * f, albedo, rtol=1e-6)
    assert np.pi * eq5_on_reflectance[0, 2] > 3.0


def test_local_frame_convention_pins():
    """Hotspot at phi_o = 0, mirror at phi_o = 180 (DESIGN.md): the sun's side is phi = 0."""
    w_i = sun_vector(PAPER_ELEVATION_DEG, PAPER_AZIMUTH_DEG)
    up = np.array([0.0, 0.0, 1.0])
    _, theta_hot, phi_hot = local_angles(w_i, w_i, up)
    _, theta_mir, phi_mir = local_angles(w_i, w_i * [-1, -1, 1], up)
    np.testing.assert_allclose([theta_hot[0], phi_hot[0], theta_mir[0], phi_mir[0]],
                               [35.38, 0.0, 35.38, 180.0], atol=1e-9)
