# SPDX-License-Identifier: GPL-3.0-or-later
"""kNN PCA normals: analytic planes and a sphere, invariances, real classified LiDAR, and the
exactness of the voxel-grid k-NN search against scipy's k-d tree."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io.pointcloud import read_point_cloud
from spectral_brdf.core.normals import (
    build_neighbour_index,
    estimate_normals,
    morton_order,
    nearest_neighbours,
    smallest_eigenvector_sym3,
)

CLASSIFIED_LAS = "classified-lidar-las14/file_with_both_wkt_and_geotiff_vlrs.las"
AUTZEN_LAZ = "autzen-lidar-rgb/autzen_trim.laz"


def angle_deg(a, b):
    """Angle between unit vectors, robust near 0 (atan2 of |cross| and dot, not arccos)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.broadcast_to(np.asarray(b, dtype=np.float64), a.shape)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def plane_normal(slope_deg, aspect_deg):
    """Upward normal of a plane of given slope whose downhill side faces compass ``aspect``."""
    s, a = np.radians(slope_deg), np.radians(aspect_deg)
    return np.array([np.sin(s) * np.sin(a), np.sin(s) * np.cos(a), np.cos(s)])


def plane_points(rng, slope_deg, aspect_deg, n=40000, side_m=20.0, sigma_m=0.0):
    """Uniform points on a 20 m square patch of the plane, noise along the normal."""
    nrm = plane_normal(slope_deg, aspect_deg)
    u = np.cross([0.0, 0.0, 1.0], nrm)
    u = u / np.linalg.norm(u) if np.linalg.norm(u) > 0 else np.array([1.0, 0.0, 0.0])
    w = np.cross(nrm, u)
    uv = rng.uniform(-side_m / 2, side_m / 2, (n, 2))
    pts = uv[:, :1] * u + uv[:, 1:] * w + rng.normal(0.0, sigma_m, (n, 1)) * nrm
    inner = (np.abs(uv) < side_m / 2 - 2.0).all(axis=1)  # away from the patch border
    return pts, nrm, inner


def read_las_xyz_class(path):
    """World xyz and ASPRS classes through the project's reader."""
    cloud = read_point_cloud(path)
    return cloud.xyz + cloud.origin, cloud.classification


# --- the closed-form eigen-solver against LAPACK ------------------------------------------


def _solve(c):
    return smallest_eigenvector_sym3(c[:, 0, 0], c[:, 0, 1], c[:, 0, 2], c[:, 1, 1], c[:, 1, 2], c[:, 2, 2])


def test_eigensolver_matches_eigh_on_random_spd():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(20000, 3, 3))
    c = a @ a.transpose(0, 2, 1)
    vec, lam = _solve(c)
    w, v = np.linalg.eigh(c)
    assert np.abs(lam - w).max() <= 1e-12 * np.abs(w).max()
    folded = vec * np.sign(np.sum(vec * v[:, :, 0], axis=1))[:, None]
    assert angle_deg(folded, v[:, :, 0]).max() < 1e-4


def test_eigensolver_near_planar_and_degenerate():
    rng = np.random.default_rng(1)
    # Near-planar neighbourhoods of random orientation: lambda0 ~ 1e-10 of lambda1.
    q, _ = np.linalg.qr(rng.normal(size=(5000, 3, 3)))
    lam_true = np.column_stack([np.full(5000, 1e-10), rng.uniform(0.5, 1, 5000), rng.uniform(1, 2, 5000)])
    c = q @ (lam_true[:, :, None] * q.transpose(0, 2, 1))
    vec, lam = _solve(c)
    w, v = np.linalg.eigh(c)
    folded = vec * np.sign(np.sum(vec * v[:, :, 0], axis=1))[:, None]
    assert angle_deg(folded, v[:, :, 0]).max() < 1e-6
    np.testing.assert_allclose(lam[:, 1:], w[:, 1:], rtol=1e-12)
    # Double smallest eigenvalue (a line along x): the answer is the +z perpendicular.
    line = np.zeros((1, 3, 3))
    line[0, 0, 0] = 2.0
    vec, lam = _solve(line)
    np.testing.assert_allclose(np.abs(vec[0]), [0.0, 0.0, 1.0], atol=1e-12)
    # A double root costs the trigonometric solution sqrt(eps) of relative accuracy.
    np.testing.assert_allclose(lam[0], [0.0, 0.0, 2.0], atol=1e-7)
    # A vertical line: +z is not perpendicular, so +x.
    vline = np.zeros((1, 3, 3))
    vline[0, 2, 2] = 3.0
    vec, _ = _solve(vline)
    np.testing.assert_allclose(np.abs(vec[0]), [1.0, 0.0, 0.0], atol=1e-12)
    # Isotropic and all-zero matrices: +z, all eigenvalues equal.
    vec, lam = _solve(np.stack([np.eye(3) * 4.0, np.zeros((3, 3))]))
    np.testing.assert_allclose(vec, [[0, 0, 1], [0, 0, 1]])
    np.testing.assert_allclose(lam, [[4, 4, 4], [0, 0, 0]])


# --- analytic surfaces ---------------------------------------------------------------------


@pytest.mark.parametrize("slope_deg,aspect_deg", [(0, 0), (15, 0), (30, 135), (45, 270), (70, 200)])
def test_planes_of_known_slope_and_aspect(slope_deg, aspect_deg):
    rng = np.random.default_rng(2)
    pts, nrm, inner = plane_points(rng, slope_deg, aspect_deg)
    n, variation = estimate_normals(pts, k=30, return_quality=True)
    assert n.dtype == np.float32 and n.shape == pts.shape
    err = angle_deg(n[inner], nrm)
    assert err.max() < 1e-3  # float32 output is the only error on an exact plane
    assert np.nanmax(variation[inner]) < 1e-9
    # Slope and compass aspect read back from the normal.
    slope = np.degrees(np.arccos(n[inner, 2].astype(np.float64)))
    np.testing.assert_allclose(np.median(slope), slope_deg, atol=1e-3)
    if slope_deg > 0:
        aspect = np.degrees(np.arctan2(n[inner, 0], n[inner, 1])) % 360.0
        np.testing.assert_allclose(np.median(aspect), aspect_deg, atol=1e-3)


def test_noise_error_follows_least_squares_prediction():
    """Median angular error vs noise sigma: PCA on k points in a disc of radius R.

    Each slope component of the fit has standard deviation sigma / (sqrt(k) * R / 2) for
    uniform points in a disc (second moment R^2 / 4), so the angle is Rayleigh-distributed
    with median 1.177 of that; R from the density: pi R^2 rho = k.
    """
    rng = np.random.default_rng(3)
    k, n_pts, side_m = 30, 40000, 20.0
    radius_m = np.sqrt(k / (np.pi * n_pts / side_m**2))
    ratios, medians = [], []
    for sigma_m in (0.002, 0.005, 0.01, 0.02):
        pts, nrm, inner = plane_points(rng, 30, 135, n=n_pts, side_m=side_m, sigma_m=sigma_m)
        err = angle_deg(estimate_normals(pts, k=k)[inner], nrm)
        predicted = np.degrees(2 * sigma_m / (radius_m * np.sqrt(k)) * np.sqrt(2 * np.log(2)))
        medians.append(np.median(err))
        ratios.append(np.median(err) / predicted)
    # Measured 1.05-1.07 (kNN discs are not exactly uniform; PCA has a small bias).
    assert all(0.9 < r < 1.2 for r in ratios), ratios
    assert np.all(np.diff(medians) > 0)


def test_sphere_normals_are_radial_and_up():
    rng = np.random.default_rng(4)
    d = rng.normal(size=(60000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    radius_m = 10.0
    centre = np.array([3.0, -2.0, 5.0])
    n = estimate_normals(centre + radius_m * d, k=30)
    assert (n[:, 2] >= 0).all()
    # Sign folded: at the equator the up-orientation of a horizontal normal is a coin toss.
    err = angle_deg(n * np.sign(np.sum(n * d, axis=1))[:, None], d)
    # The PCA plane is the tangent at the neighbourhood centroid, a few cm (R/sqrt(k), R = 0.45 m)
    # from the query on this 10 m sphere: a few tenths of a degree. Measured median 0.17 deg.
    assert np.median(err) < 0.3 and np.percentile(err, 99) < 1.0


def test_vertical_wall_and_orientation_up():
    rng = np.random.default_rng(5)
    wall = np.column_stack([rng.uniform(0, 10, 5000), np.zeros(5000), rng.uniform(0, 5, 5000)])
    n = estimate_normals(wall, k=20)
    assert (n[:, 2] >= 0).all()
    np.testing.assert_allclose(np.abs(n[:, 1]), 1.0, atol=1e-5)
    mess = rng.normal(size=(3000, 3))
    assert (estimate_normals(mess, k=10)[:, 2] >= 0).all()


# --- invariances ---------------------------------------------------------------------------


def terrain(rng, n=30000):
    xy = rng.uniform(0, 100, (n, 2))
    z = 2 * np.sin(xy[:, 0] / 7) + 1.5 * np.cos(xy[:, 1] / 5) + rng.normal(0, 0.01, n)
    return np.column_stack([xy, z])


def test_chunk_size_and_sorting_do_not_change_results():
    pts = terrain(np.random.default_rng(6))
    ref, var_ref = estimate_normals(pts, k=30, return_quality=True)
    for chunk in (777, 100000):
        n, var = estimate_normals(pts, k=30, chunk_size=chunk, return_quality=True)
        np.testing.assert_array_equal(n, ref)
        np.testing.assert_array_equal(var, var_ref)
    np.testing.assert_array_equal(estimate_normals(pts, pts[:200], k=30, chunk_size=1), ref[:200])
    unsorted = estimate_normals(pts, k=30, morton_sort=False)
    assert angle_deg(unsorted, ref).max() < 1e-3


def test_large_map_coordinates_give_the_same_normals():
    pts = terrain(np.random.default_rng(7))
    ref = estimate_normals(pts, k=30)
    shifted = estimate_normals(pts + [6e5, 4.5e6, 1200.0], k=30)
    assert angle_deg(shifted, ref).max() < 1e-3


def test_query_positions_and_prebuilt_index():
    rng = np.random.default_rng(8)
    pts = terrain(rng)
    full = estimate_normals(pts, k=30)
    sel = rng.choice(len(pts), 500, replace=False)
    np.testing.assert_array_equal(estimate_normals(pts, pts[sel], k=30), full[sel])
    index = build_neighbour_index(pts)
    np.testing.assert_array_equal(estimate_normals(index, pts[sel], k=30), full[sel])
    np.testing.assert_array_equal(estimate_normals(index, k=30), full)
    assert estimate_normals(index, np.zeros((0, 3))).shape == (0, 3)
    assert np.isnan(estimate_normals(index, np.full((2, 3), np.nan))).all()
    # Off-cloud positions (a swath sample 5 cm above a plane) get the plane's normal; NaN rows NaN.
    plane, nrm, inner = plane_points(rng, 20, 60, n=20000)
    q = plane[inner][:100] + 0.05 * nrm
    q[7] = np.nan
    n = estimate_normals(plane, q, k=30)
    assert np.isnan(n[7]).all()
    assert angle_deg(np.delete(n, 7, axis=0), nrm).max() < 1e-3


def test_morton_order_is_a_locality_permutation():
    rng = np.random.default_rng(9)
    pts = rng.uniform(0, 1, (10000, 3))
    order = morton_order(pts)
    np.testing.assert_array_equal(np.sort(order), np.arange(10000))
    step_sorted = np.linalg.norm(np.diff(pts[order], axis=0), axis=1).mean()
    step_random = np.linalg.norm(np.diff(pts, axis=0), axis=1).mean()
    assert step_sorted < step_random / 5


def test_user_mistakes_raise_input_error():
    with pytest.raises(InputError, match="at least 3"):
        estimate_normals(np.zeros((2, 3)))
    bad = terrain(np.random.default_rng(10), 100)
    bad[3, 2] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        estimate_normals(bad)
    # k larger than the cloud is clamped to the cloud.
    pts = plane_points(np.random.default_rng(11), 10, 0, n=20)[0]
    assert angle_deg(estimate_normals(pts, k=50), plane_normal(10, 0)).max() < 1e-3


# --- real LiDAR ----------------------------------------------------------------------------


def test_classified_las_ground_is_level_and_roofs_inclined(shared_data):
    xyz, cls = read_las_xyz_class(shared_data / CLASSIFIED_LAS)
    n, variation = estimate_normals(xyz, k=30, return_quality=True)
    tilt = angle_deg(n, [0.0, 0.0, 1.0])
    ground, roof, veg = tilt[cls == 2], tilt[cls == 6], cls == 5
    # Measured: 97.2 % of the 9,808 ground points within 10 deg of vertical, median 2.4 deg.
    assert (ground < 10).mean() >= 0.95
    assert np.median(ground) < 4
    # Roofs (3,737 points): pitched, median tilt 22.6 deg; planar (low surface variation).
    assert 15 < np.median(roof) < 35
    assert (roof > 10).mean() > 0.8
    assert np.median(variation[cls == 6]) < 0.02
    # High vegetation is not a surface: variation ~0.14, 20x the roofs'.
    assert np.median(variation[veg]) > 10 * np.median(variation[cls == 6])


def test_point_cloud_is_used_in_world_coordinates(shared_data):
    """A PointCloud with a local origin gives the normals of its world coordinates."""
    cloud = read_point_cloud(shared_data / CLASSIFIED_LAS, origin="auto")
    assert cloud.origin[0] > 2e6
    world = cloud.xyz + cloud.origin
    sel = np.arange(0, len(world), 50)
    np.testing.assert_array_equal(estimate_normals(cloud, world[sel]), estimate_normals(world, world[sel]))


def test_autzen_laz_runs_on_map_coordinates(shared_data):
    xyz, cls = read_las_xyz_class(shared_data / AUTZEN_LAZ)
    assert xyz.shape == (110000, 3)
    n = estimate_normals(xyz, k=30)
    assert np.isfinite(n).all() and (n[:, 2] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    tilt = angle_deg(n, [0.0, 0.0, 1.0])
    # Measured: ground median 1.8 deg, 88 % within 10 deg; unclassified (buildings, trees) rougher.
    assert np.median(tilt[cls == 2]) < 3
    assert (tilt[cls == 2] < 10).mean() > 0.85
    assert np.percentile(tilt[cls == 1], 90) > 3 * np.percentile(tilt[cls == 2], 90)


# --- the grid k-NN search is exact: the same neighbours as scipy's k-d tree ----------------


def kd_reference(pts, query, k):
    """The k nearest by scipy's cKDTree: sets (ascending rows), k-th distance, and where the
    k-th and (k+1)-th distances tie (then either point is a correct k-th neighbour)."""
    dist, idx = cKDTree(pts).query(query, k=k + 1)
    tie = dist[:, k] - dist[:, k - 1] <= 1e-9 * dist[:, k]
    return np.sort(idx[:, :k], axis=1), dist[:, k - 1], tie


def reference_normals(pts, query, k):
    """PCA normals of the cKDTree neighbourhoods by LAPACK (numpy.linalg.eigh), oriented up."""
    _, idx = cKDTree(pts).query(query, k=k)
    nb = pts[idx] - query[:, None, :]
    centred = nb - nb.mean(axis=1, keepdims=True)
    _, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred) / k)
    n = vec[:, :, 0]
    return n * np.where(n[:, 2:3] < 0, -1.0, 1.0)


def folded_angle_deg(a, b):
    """Angle between normals up to sign (a horizontal normal's orientation is arbitrary)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    return np.degrees(np.arctan2(cross, np.abs(np.sum(a * b, axis=1))))


def kth_distance(pts, query, sets):
    return np.linalg.norm(pts[sets] - query[:, None, :], axis=2).max(axis=1)


class CountingTree:
    """Delegates to a cKDTree and counts the queries sent to it (the grid's fallback)."""

    def __init__(self, tree):
        self.tree, self.queries = tree, 0

    def query(self, x, *args, **kwargs):
        self.queries += len(x)
        return self.tree.query(x, *args, **kwargs)


def counting_index(pts, **kwargs):
    index = build_neighbour_index(pts, **kwargs)
    counter = CountingTree(index.tree)
    return dataclasses.replace(index, tree=counter), counter


def clouds(rng):
    """A random 3-D box, a 2.5-D terrain at map coordinates, and a sphere."""
    box = rng.uniform(0, 10, (20000, 3))
    ground = terrain(rng, 40000) + [6e5, 4.5e6, 1200.0]
    d = rng.normal(size=(20000, 3))
    sphere = 5.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    return {"box": box, "terrain": ground, "sphere": sphere}


@pytest.mark.parametrize("name", ["box", "terrain", "sphere"])
def test_neighbour_sets_equal_the_kd_trees(name):
    pts = clouds(np.random.default_rng(20))[name]
    index, counter = counting_index(pts)
    ours = nearest_neighbours(index, k=30)
    ref, _, tie = kd_reference(pts, pts, 30)
    assert not tie.any()  # random float coordinates: no ties
    np.testing.assert_array_equal(ours, ref)
    # Most queries are settled by the grid; the rest (k-th neighbour beyond the block, near
    # ties) by the tree, and those are exact too.
    assert 0 < counter.queries < 0.25 * len(pts)
    # Positions off the cloud (half of them far outside it) and another k.
    far = pts.mean(axis=0) + np.random.default_rng(21).normal(0, 50, (500, 3))
    q = np.concatenate([pts[:500] + 0.05, far])
    np.testing.assert_array_equal(nearest_neighbours(index, q, k=12), kd_reference(pts, q, 12)[0])


def test_isolated_points_far_queries_and_a_crowded_voxel_are_exact():
    rng = np.random.default_rng(22)
    plane = np.column_stack([rng.uniform(0, 20, (30000, 2)), rng.normal(0, 0.01, 30000)])
    isolated = rng.uniform(-500, 500, (40, 3))  # far from everything and from each other
    # A clump of 9,000 points (> 8,192 candidates in one block: left to the tree).
    clump = np.full((9000, 3), [5.0, 5.0, 0.0]) + rng.normal(0, 1e-4, (9000, 3))
    pts = np.concatenate([plane, isolated, clump])
    index, counter = counting_index(pts)
    q = np.concatenate([pts, rng.uniform(-2000, 2000, (300, 3))])
    ours = nearest_neighbours(index, q, k=30)
    ref, dk, tie = kd_reference(pts, q, 30)
    assert tie.sum() == 0
    np.testing.assert_array_equal(ours, ref)
    assert counter.queries >= 9000 + 40 + 300 - 100  # the clump, the isolated, the far queries
    n = estimate_normals(index, q, k=30)
    assert folded_angle_deg(n, reference_normals(pts, q, 30)).max() < 1e-5  # measured 7.8e-6


def test_duplicated_points_give_the_reference_normals():
    rng = np.random.default_rng(23)
    base = terrain(rng, 8000)
    pts = np.repeat(base, 3, axis=0)  # every point three times: ties among the copies
    for k in (30, 31):
        ours = nearest_neighbours(pts, k=k)
        ref, dk, tie = kd_reference(pts, pts, k)
        # k = 30 takes whole triples (no tie); k = 31 one copy of a triple at the k-th place.
        assert tie.all() if k == 31 else not tie.any()
        # Whichever copies are taken, they are the k nearest: the same k-th distance ...
        np.testing.assert_allclose(kth_distance(pts, pts, ours), dk, rtol=1e-12, atol=0)
        np.testing.assert_array_equal(ours[~tie], ref[~tie])
        # ... and the same coordinates, so the same normals.
        n = estimate_normals(pts, k=k)
        assert folded_angle_deg(n, reference_normals(pts, pts, k)).max() < 1e-5


def test_near_ties_below_float32_resolution_are_decided_exactly():
    rng = np.random.default_rng(24)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # Distances 1 + i * 1e-10 from the query: far closer together than float32 can tell.
    shell = d * (1.0 + 1e-10 * rng.permutation(200))[:, None]
    pts = np.concatenate([shell, rng.uniform(-20, 20, (20000, 3)) * [1, 1, 0.2] + [0, 0, 30]])
    q = np.zeros((1, 3))
    np.testing.assert_array_equal(nearest_neighbours(pts, q, k=30), kd_reference(pts, q, 30)[0])


@pytest.mark.parametrize("path", [AUTZEN_LAZ, CLASSIFIED_LAS])
def test_real_lidar_neighbours_and_normals_equal_the_kd_trees(shared_data, path):
    xyz, _ = read_las_xyz_class(shared_data / path)
    ours = nearest_neighbours(xyz, k=30)
    ref, dk, tie = kd_reference(xyz, xyz, 30)
    # Coordinates on a 0.01 grid make some k-th distances tie exactly (measured: Autzen 7 of
    # 110,000, the LAS 1.4 tile 25 of 25,408).
    assert tie.mean() < 5e-3
    np.testing.assert_array_equal(ours[~tie], ref[~tie])
    np.testing.assert_allclose(kth_distance(xyz, xyz, ours), dk, rtol=1e-12, atol=0)
    # Measured: at most 2.7e-6 deg, the float32 rounding of the output.
    n = estimate_normals(xyz, k=30)
    assert folded_angle_deg(n[~tie], reference_normals(xyz, xyz, 30)[~tie]).max() < 1e-5


def test_any_k_unsorted_index_and_threads_give_the_same_neighbours():
    rng = np.random.default_rng(25)
    pts = terrain(rng, 30000)
    index = build_neighbour_index(pts, k=30)
    for k in (5, 64):
        np.testing.assert_array_equal(nearest_neighbours(index, k=k), kd_reference(pts, pts, k)[0])
    unsorted = build_neighbour_index(pts, morton_sort=False)
    q = pts[rng.choice(len(pts), 2000, replace=False)]
    np.testing.assert_array_equal(nearest_neighbours(unsorted, q, k=30),
                                  kd_reference(pts, q, 30)[0])
    np.testing.assert_array_equal(estimate_normals(index, q, workers=1),
                                  estimate_normals(index, q, workers=2))
    # The search with the grid switched off (k-d tree only) finds the same neighbourhoods.
    tree_only = dataclasses.replace(index, grid=None)
    assert folded_angle_deg(estimate_normals(tree_only, q), estimate_normals(index, q)).max() < 1e-5
    rows = nearest_neighbours(index, np.array([[np.nan, 0, 0], [1.0, 2.0, 0.0]]), k=3)
    assert (rows[0] == -1).all() and (rows[1] >= 0).all()
