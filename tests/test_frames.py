# SPDX-License-Identifier: GPL-3.0-or-later
"""Local BRDF frame: hotspot/mirror positions, handedness, invariance, a Rodrigues reference."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from spectral_brdf.core.frames import local_angles, local_frame, to_local
from spectral_brdf.core.solar import sun_vector

SUN = sun_vector(54.62, 137.51)  # the paper's sun: theta_sun = 35.38 deg
UP = np.array([0.0, 0.0, 1.0])


def _circular_diff_deg(a, b):
    return (np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0


def _random_unit(rng, n, upper=True):
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    if upper:
        v[:, 2] = np.abs(v[:, 2])
    return v


def _random_cases(n, seed):
    """Normals within 60 deg of up; w_i and w_o in the facet's upper hemisphere."""
    rng = np.random.default_rng(seed)
    normals = Rotation.from_rotvec(
        _random_unit(rng, n) * rng.uniform(0, np.radians(60), (n, 1))).apply(UP)
    def above(v):
        flip = np.sum(v * normals, axis=1) < 0
        v[flip] -= 2 * np.sum(v[flip] * normals[flip], axis=1, keepdims=True) * normals[flip]
        return v
    return above(_random_unit(rng, n, upper=False)), above(_random_unit(rng, n, upper=False)), normals


def test_hotspot_and_mirror_on_flat_ground():
    theta_i, theta_o, phi_o = local_angles(SUN, SUN, UP)
    np.testing.assert_allclose(theta_i, 35.38, atol=1e-10)
    np.testing.assert_allclose(theta_o, 35.38, atol=1e-10)
    np.testing.assert_array_equal(phi_o, [0.0])
    mirror = SUN * [-1.0, -1.0, 1.0]
    theta_i, theta_o, phi_o = local_angles(SUN, mirror, UP)
    np.testing.assert_allclose(theta_o, theta_i, atol=1e-10)
    np.testing.assert_allclose(phi_o, 180.0, atol=1e-10)


def test_hotspot_and_mirror_on_random_facets():
    w_i, _, n = _random_cases(2000, seed=1)
    theta_i, theta_o, phi_o = local_angles(w_i, w_i, n)
    np.testing.assert_allclose(theta_o, theta_i, atol=1e-9)
    assert np.all((phi_o >= 0.0) & (phi_o < 360.0))
    np.testing.assert_allclose(_circular_diff_deg(phi_o, 0.0), 0.0, atol=1e-6)
    mirror = 2 * np.sum(w_i * n, axis=1, keepdims=True) * n - w_i
    theta_i, theta_m, phi_m = local_angles(w_i, mirror, n)
    np.testing.assert_allclose(theta_m, theta_i, atol=1e-9)
    np.testing.assert_allclose(phi_m, 180.0, atol=1e-6)


def test_left_of_the_sun_plane_is_phi_between_0_and_180():
    """Facing the sun (SE), the east is on the left: y = z cross x makes that phi_o in (0, 180)."""
    east_up = np.array([1.0, 0.0, 1.0]) / np.sqrt(2)
    _, theta_o, phi_o = local_angles(SUN, east_up, UP)
    np.testing.assert_allclose(theta_o, 45.0, atol=1e-10)
    np.testing.assert_allclose(phi_o, 137.51 - 90.0, atol=1e-10)  # compass az. turned the other way
    south_up = np.array([0.0, -1.0, 1.0]) / np.sqrt(2)              # right of the sun plane
    _, _, phi_south = local_angles(SUN, south_up, UP)
    np.testing.assert_allclose(phi_south, 360.0 - (180.0 - 137.51), atol=1e-10)
    # Generally: phi_o in (0, 180) iff w_o is on the +y (left) side, (x, y, z) right-handed.
    w_i, w_o, n = _random_cases(3000, seed=2)
    x, y, z = local_frame(w_i, n)
    np.testing.assert_allclose(np.einsum("ij,ij->i", np.cross(x, y), z), 1.0, atol=1e-12)
    _, _, phi = local_angles(w_i, w_o, n)
    left = np.einsum("ij,ij->i", np.cross(n, w_i), w_o) > 0  # (n x w_i) . w_o > 0
    np.testing.assert_array_equal((phi > 0) & (phi < 180), left)


def test_tilted_facet_toward_and_away_from_the_sun():
    tilt_deg = 20.0
    sun_az = np.radians(137.51)
    toward = np.array([np.sin(np.radians(tilt_deg)) * np.sin(sun_az),
                       np.sin(np.radians(tilt_deg)) * np.cos(sun_az), np.cos(np.radians(tilt_deg))])
    away = toward * [-1.0, -1.0, 1.0]
    normals = np.array([toward, away])
    theta_i, theta_o, phi_o = local_angles(SUN, UP, normals)
    np.testing.assert_allclose(theta_i, [35.38 - tilt_deg, 35.38 + tilt_deg], atol=1e-10)
    # Nadir view from a tilted facet: theta_o = tilt. The facet facing the sun leans toward it,
    # so the zenith is on the far side of its normal (phi_o = 180, the forward-scatter side);
    # for the facet facing away the zenith is on the sun's side (phi_o = 0, backscatter).
    np.testing.assert_allclose(theta_o, [tilt_deg, tilt_deg], atol=1e-10)
    np.testing.assert_allclose(_circular_diff_deg(phi_o, [180.0, 0.0]), 0.0, atol=1e-8)


def test_rotation_invariance():
    w_i, w_o, n = _random_cases(3000, seed=3)
    rot = Rotation.random(3000, random_state=7)
    reference = local_angles(w_i, w_o, n)
    rotated = local_angles(rot.apply(w_i), rot.apply(w_o), rot.apply(n))
    for a, b in zip(reference[:2], rotated[:2]):
        np.testing.assert_allclose(a, b, atol=1e-9)
    np.testing.assert_allclose(_circular_diff_deg(reference[2], rotated[2]), 0.0, atol=1e-7)


def _rodrigues(axis, angle):
    k = axis / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def _paper_rotation_angles(w_i, w_o, n):
    """Section 5.4 done literally, one sample at a time: rotate n onto +z (Rodrigues about
    n x z), then rotate about z so that w_i has phi = 0; read the spherical angles."""
    axis = np.cross(n, UP)
    r1 = np.eye(3) if np.linalg.norm(axis) < 1e-12 else _rodrigues(axis, np.arccos(n @ UP))
    wi1, wo1 = r1 @ w_i, r1 @ w_o
    r2 = _rodrigues(UP, -np.arctan2(wi1[1], wi1[0]))
    wi2, wo2 = r2 @ wi1, r2 @ wo1
    assert abs(wi2[1]) < 1e-12 and wi2[0] >= 0
    return (np.degrees(np.arccos(wi2[2])), np.degrees(np.arccos(wo2[2])),
            np.degrees(np.arctan2(wo2[1], wo2[0])) % 360.0)


def test_agrees_with_per_sample_rodrigues_rotations():
    w_i, w_o, n = _random_cases(400, seed=4)
    expected = np.array([_paper_rotation_angles(a, b, c) for a, b, c in zip(w_i, w_o, n)])
    theta_i, theta_o, phi_o = local_angles(w_i, w_o, n)
    np.testing.assert_allclose(theta_i, expected[:, 0], atol=1e-6)
    np.testing.assert_allclose(theta_o, expected[:, 1], atol=1e-6)
    np.testing.assert_allclose(_circular_diff_deg(phi_o, expected[:, 2]), 0.0, atol=1e-6)


def test_spherical_law_of_cosines_vectorised():
    """cos(w_i, w_o) = cos ti cos to + sin ti sin to cos phi_o, vectorised over 300,000 samples."""
    w_i, w_o, n = _random_cases(300_000, seed=5)
    theta_i, theta_o, phi_o = local_angles(w_i, w_o, n)
    ti, to, ph = np.radians(theta_i), np.radians(theta_o), np.radians(phi_o)
    predicted = np.cos(ti) * np.cos(to) + np.sin(ti) * np.sin(to) * np.cos(ph)
    np.testing.assert_allclose(predicted, np.sum(w_i * w_o, axis=1), atol=1e-12)
    assert theta_i.shape == (300_000,) and theta_i.dtype == np.float64


def test_to_local_and_unnormalised_inputs():
    w_i, w_o, n = _random_cases(100, seed=6)
    frame = local_frame(3.0 * w_i, 0.5 * n)
    local_i = to_local(w_i, frame)
    np.testing.assert_allclose(local_i[:, 1], 0.0, atol=1e-12)      # phi_i = 0
    assert np.all(local_i[:, 0] >= 0.0)
    np.testing.assert_allclose(np.linalg.norm(to_local(w_o, frame), axis=1), 1.0, atol=1e-12)
    a = local_angles(w_i, w_o, n)
    b = local_angles(7.0 * w_i, 0.2 * w_o, 3.0 * n)
    for u, v in zip(a, b):
        np.testing.assert_allclose(u, v, atol=1e-9)


def test_degenerate_sun_along_the_normal_uses_north_then_east():
    """Sun at the zenith over flat ground: x = north, y = up x north = west."""
    x, y, z = local_frame(UP, UP)
    np.testing.assert_allclose(x, [[0.0, 1.0, 0.0]], atol=1e-15)
    np.testing.assert_allclose(y, [[-1.0, 0.0, 0.0]], atol=1e-15)
    theta_i, theta_o, phi_o = local_angles(UP, np.array([1.0, 0.0, 1.0]), UP)
    np.testing.assert_allclose([theta_i[0], theta_o[0], phi_o[0]], [0.0, 45.0, 270.0], atol=1e-12)
    # A north-facing wall lit head-on: north cannot be projected, so x = east.
    north = np.array([0.0, 1.0, 0.0])
    x, y, z = local_frame(north, north)
    np.testing.assert_allclose(x, [[1.0, 0.0, 0.0]], atol=1e-15)
    np.testing.assert_allclose(y, [[0.0, 0.0, -1.0]], atol=1e-15)
