# SPDX-License-Identifier: GPL-3.0-or-later
"""The fast per-sample reducers (issue 10) against plain reference code on random data.

Each reference is the straightforward formulation (row-wise vectors, searchsorted, lexsort,
a k-d tree query for every position); the production code computes the same numbers by a
cheaper route and must agree bit for bit (counts, cells, kept samples, angles), or to
rounding where a reduction order changed (accumulated means).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from spectral_brdf.core import binning, dsm, forecast, frames, gaps
from spectral_brdf.core.binning import BinGrid, BrdfAccumulator, SampleStore
from spectral_brdf.core.io.georef import Affine
from spectral_brdf.core.statistics import normal_angles


def _reference_local_angles(w_i, w_o, n):
    """local_frame + to_local on (N, 3) rows, as the module docstring defines them."""
    w_i, w_o, n = np.broadcast_arrays(*(np.atleast_2d(np.asarray(v, dtype=np.float64))
                                        for v in (w_i, w_o, n)))
    x, y, z = frames.local_frame(w_i, n)
    li, lo = frames.to_local(w_i, (x, y, z)), frames.to_local(w_o, (x, y, z))
    theta_i = np.degrees(np.arctan2(np.hypot(li[:, 0], li[:, 1]), li[:, 2]))
    theta_o = np.degrees(np.arctan2(np.hypot(lo[:, 0], lo[:, 1]), lo[:, 2]))
    phi_o = np.mod(np.degrees(np.arctan2(lo[:, 1], lo[:, 0])), 360.0)
    phi_o[phi_o >= 360.0] = 0.0
    return theta_i, theta_o, phi_o


def _reference_cell_index(grid, ti, to, po):
    ti, to, po = (np.asarray(a, dtype=np.float64) for a in (ti, to, po))
    n_i, n_t, n_p = grid.shape
    i = np.searchsorted(np.asarray(grid.theta_i_edges_deg), ti, side="right") - 1
    t = np.minimum(np.searchsorted(grid.theta_o_edges_deg, to, side="right") - 1, n_t - 1)
    with np.errstate(invalid="ignore"):
        wrapped = np.mod(po, 360.0)
    wrapped = np.where(wrapped >= 360.0, 0.0, wrapped)
    p = np.minimum(np.searchsorted(grid.phi_o_edges_deg, wrapped, side="right") - 1, n_p - 1)
    inside = ((ti >= grid.theta_i_edges_deg[0]) & (ti < grid.theta_i_edges_deg[-1])
              & (to >= 0.0) & (to <= 90.0) & np.isfinite(wrapped))
    return np.where(inside, (i * n_t + t) * n_p + p, -1)


def _normals_views(rng, n):
    normals = rng.normal(size=(n, 3)) * [0.4, 0.4, 1.0]
    normals[:, 2] = np.abs(normals[:, 2])
    views = rng.normal(size=(n, 3)) * [0.3, 0.3, 1.0]
    views[:, 2] = np.abs(views[:, 2])
    views /= np.linalg.norm(views, axis=1, keepdims=True)
    return normals, views


def _same(a, b):
    np.testing.assert_array_equal(np.signbit(a), np.signbit(b))
    np.testing.assert_array_equal(a, b)


def test_dot_products_in_the_order_of_einsum():
    """frames' column dot product sums as np.einsum("ij,ij->i") does (the bit-identity of
    local_angles rests on it)."""
    rng = np.random.default_rng(10)
    a, b = rng.normal(size=(100_000, 3)), rng.normal(size=(100_000, 3))
    a[:10] = -0.0
    _same(frames._dot3(*a.T, *b.T), np.einsum("ij,ij->i", a, b))
    with np.errstate(invalid="ignore"):  # the zero rows
        want = (a / np.linalg.norm(a, axis=1, keepdims=True)).T
    for got, w in zip(frames.unit_columns(*a.T), want):
        _same(got, w)


@pytest.mark.parametrize("sun", ["vector", "unit", "broadcast", "rows"])
def test_local_angles_bit_identical_to_row_reference(sun):
    rng = np.random.default_rng(11)
    n, w_o = _normals_views(rng, 20000)
    n[:50] = [0.0, 0.0, 1.0]  # w_i along n below: the degenerate frames
    n[50:60] = [0.0, 1.0, 0.0]
    n[60:70] = np.nan
    n[70:80] = 0.0
    w_o[80:90] = n[80:90] / np.linalg.norm(n[80:90], axis=1, keepdims=True)  # theta_o = 0
    s = np.array([0.3, -0.4, 0.8])
    w_i = {"vector": s, "unit": s / np.linalg.norm(s),
           "broadcast": np.broadcast_to(s, n.shape), "rows": rng.normal(size=n.shape)}[sun]
    if sun != "rows":
        w_i_rows = np.broadcast_to(w_i, n.shape)
        n[:50] = w_i_rows[:50] * 2.0
    with np.errstate(invalid="ignore", divide="ignore"):
        want = _reference_local_angles(w_i, w_o, n)
    got = frames.local_angles(w_i, w_o, n)
    for g, w in zip(got, want):
        assert g.shape == (n.shape[0],) and g.dtype == np.float64
        _same(g, w)


def test_local_angles_float32_inputs_and_one_row():
    rng = np.random.default_rng(12)
    n, w_o = _normals_views(rng, 3000)
    s = np.array([0.2, 0.5, 0.84])
    for args in ((s, w_o.astype(np.float32), n.astype(np.float32)), (s, w_o[:1], n),
                 (s, s, [0.0, 0.0, 1.0]), (s, np.zeros((0, 3)), np.zeros((0, 3)))):
        for g, w in zip(frames.local_angles(*args), _reference_local_angles(*args)):
            _same(g, w)


@pytest.mark.parametrize("edges, t_bins, p_bins", [((0, 20, 40, 60, 80), 16, 16),
                                                   ((0, 10, 30, 85), 7, 13),
                                                   ((5, 90), 1, 1),
                                                   ((0, 15, 30, 45, 60, 75, 90), 90, 360)])
def test_cell_index_equals_searchsorted_reference(edges, t_bins, p_bins):
    grid = BinGrid(edges, t_bins, p_bins)
    rng = np.random.default_rng(13)
    n = 200_000
    ti, to, po = rng.uniform(-5, 95, n), rng.uniform(-5, 95, n), rng.uniform(-400, 760, n)
    special = np.concatenate([grid.theta_o_edges_deg, grid.phi_o_edges_deg,
                              np.asarray(grid.theta_i_edges_deg)])
    special = np.concatenate([special, np.nextafter(special, -np.inf),
                              np.nextafter(special, np.inf),
                              [np.nan, np.inf, -np.inf, -0.0, -1e-20, 360.0, 720.0]])
    m = special.size
    ti[:m], to[m:2 * m], po[2 * m:3 * m] = special, special, special
    ti[3 * m:4 * m] = to[3 * m:4 * m] = po[3 * m:4 * m] = special
    np.testing.assert_array_equal(grid.cell_index(ti, to, po),
                                  _reference_cell_index(grid, ti, to, po))
    with np.errstate(invalid="ignore"):
        po_in = np.abs(po) % 360.0  # the fast path of angles already in [0, 360)
    np.testing.assert_array_equal(grid.cell_index(ti, to, po_in),
                                  _reference_cell_index(grid, ti, to, po_in))
    assert grid.cell_index(10.0, 20.0, 30.0).shape == ()
    assert grid.cell_index(ti.reshape(-1, 8), to.reshape(-1, 8), 5.0).shape == (n // 8, 8)


class _ReferenceForecast(forecast.ForecastReducer):
    """Every sample binned with the reference angles and cells (the rule of the class)."""

    def add(self, normals32, views32):
        n = np.asarray(normals32, dtype=np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            nc = n / np.linalg.norm(n, axis=1, keepdims=True)
            wc = np.asarray(views32, dtype=np.float64)
            facing = (np.einsum("ij,ij->i", nc, wc) > 0) & np.isfinite(nc).all(axis=1)
            theta_n, phi_n = normal_angles(nc)
        keep = np.zeros(n.shape[0], dtype=bool)
        for f, s in enumerate(self.suns):
            idx = np.nonzero(facing & (nc @ s >= self.min_cos_i))[0]
            if idx.size == 0:
                continue
            theta_i, theta_o, phi_o = _reference_local_angles(s, wc[idx], nc[idx])
            for occ, cells in ((self.occupied[f],
                                _reference_cell_index(self.grid, theta_i, theta_o, phi_o)),
                               (self.normal_occupied[f],
                                _reference_cell_index(self.grid, theta_i, theta_n[idx],
                                                      phi_n[idx]))):
                for j in np.nonzero(cells >= 0)[0]:  # sample by sample: the plain rule
                    if not occ[cells[j]]:
                        occ[cells[j]] = True
                        keep[idx[j]] = True
        if keep.any():
            self.kept_normals.append(np.asarray(normals32)[keep])
            self.kept_views.append(np.asarray(views32)[keep])


def _assert_same_forecast(fast, ref) -> None:
    """Same occupation tables and the same kept samples, in the same order."""
    np.testing.assert_array_equal(fast.occupied, ref.occupied)
    np.testing.assert_array_equal(fast.normal_occupied, ref.normal_occupied)
    for g, w in zip(fast.samples(), ref.samples()):
        np.testing.assert_array_equal(g, w)


def test_forecast_reducer_keeps_the_reference_samples():
    rng = np.random.default_rng(14)
    grid = BinGrid()
    plan = forecast.plan_flights(54.6, 137.5, 4)
    fast, ref = forecast.ForecastReducer(grid, plan), _ReferenceForecast(grid, plan)
    for k in range(6):
        n, w_o = _normals_views(rng, 4000)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        if k == 2:
            n[:5] = np.nan
        fast.add(n.astype(np.float32), w_o.astype(np.float32))
        ref.add(n.astype(np.float32), w_o.astype(np.float32))
    _assert_same_forecast(fast, ref)
    assert fast.occupied.sum() > 300 and fast.samples()[0].shape[0] > 300


def test_accumulator_matches_per_cell_numpy_with_bad_rows():
    rng = np.random.default_rng(15)
    grid = BinGrid((0, 30, 60), 4, 4)
    cells = rng.integers(-1, grid.n_cells, 9000)
    values = (rng.random((9000, 7)) + 1e3).astype(np.float32)
    values[5, 2] = np.nan
    values[77] = np.inf
    acc = BrdfAccumulator(grid, 7)
    for part in np.array_split(np.arange(9000), 3):
        acc.add(cells[part], values[part])
    good = (cells >= 0) & np.isfinite(values).all(axis=1)
    count = np.bincount(cells[good], minlength=grid.n_cells)
    np.testing.assert_array_equal(acc.count.reshape(-1), count)
    mean = acc.mean().reshape(grid.n_cells, 7)
    std = acc.std().reshape(grid.n_cells, 7)
    for c in np.nonzero(count > 1)[0]:
        x = values[good & (cells == c)].astype(np.float64)
        np.testing.assert_allclose(mean[c], x.mean(axis=0), rtol=1e-13)
        np.testing.assert_allclose(std[c], x.std(axis=0, ddof=1), rtol=1e-9)


def test_trim_keep_mask_equals_lexsort_reference():
    rng = np.random.default_rng(16)

    def reference(cells, a, f):
        cells = np.asarray(cells, dtype=np.int64)
        count = np.bincount(cells)
        start = np.concatenate(([0], np.cumsum(count)[:-1]))
        a_sorted = a[np.lexsort((a, cells))]
        occupied = count > 0
        median = np.zeros(count.size)
        median[occupied] = 0.5 * (a_sorted[(start + (count - 1) // 2)[occupied]]
                                  + a_sorted[(start + count // 2)[occupied]])
        order = np.lexsort((np.arange(cells.size), np.abs(a - median[cells]), cells))
        rank = np.empty(cells.size, dtype=np.int64)
        rank[order] = np.arange(cells.size)
        n_drop = np.floor(f * count + 1e-9).astype(np.int64)
        return (rank - start[cells]) < (count - n_drop)[cells]

    for trial in range(25):
        n = int(rng.integers(1, 4000))
        n_cells = int(rng.choice([3, 50, 1024, 40000]))  # 40000: beyond the int16 sort
        cells = rng.integers(0, n_cells, n)
        a = rng.integers(0, int(rng.choice([2, 5, 1000])), n).astype(np.float64) * 0.1  # ties
        f = float(rng.choice([0.0, 0.1, 0.25, 0.5]))
        np.testing.assert_array_equal(binning.trim_keep_mask(cells, a, f),
                                      reference(cells, a, f))


def test_store_band_means_and_single_read_trimming(tmp_path):
    rng = np.random.default_rng(17)
    grid = BinGrid((0, 40, 80), 3, 5)
    n_bands = 9
    store = SampleStore(tmp_path / "s", n_bands, chunk_rows=500)
    cells_all, values_all = [], []
    for k in range(7):
        cells = rng.integers(-1, grid.n_cells, 900)
        values = rng.random((900, n_bands), dtype=np.float32)
        values[rng.random(900) < 0.01, 3] = np.nan
        kept = store.append(cells, values)
        good = (cells >= 0) & np.isfinite(values).all(axis=1)
        assert kept == good.sum()
        cells_all.append(cells[good])
        values_all.append(values[good])
    cells_all, values_all = np.concatenate(cells_all), np.concatenate(values_all)
    means = np.concatenate([np.array(m) for _, m in store.iter_index()])
    np.testing.assert_array_equal(means, binning.band_means(values_all))
    np.testing.assert_allclose(means, values_all.astype(np.float64).mean(axis=1), rtol=1e-6)
    got = binning.trimmed_stats_bounded(store, grid, tmp_path / "t")
    grouped = binning.trimmed_stats_bounded(store, grid, tmp_path / "g", max_group=600)
    oracle = binning.trimmed_stats(store, grid)
    # a store written before the band means existed: they are computed from the spectra
    for path in (tmp_path / "s").glob("chunk_*_mean.npy"):
        path.unlink()
    old_format = binning.trimmed_stats_bounded(SampleStore(tmp_path / "s"), grid,
                                               tmp_path / "o")
    for result in (grouped, oracle, old_format):
        for g, w in zip(got, result):
            np.testing.assert_array_equal(g, w)
    # and the trimming is the rule on every sample at once
    keep = binning.trim_keep_mask(cells_all, binning.band_means(values_all))
    acc = BrdfAccumulator(grid, n_bands)
    acc.add(np.where(keep, cells_all, -1), values_all)
    np.testing.assert_array_equal(got[0], acc.count)
    np.testing.assert_allclose(got[1], acc.mean(), rtol=1e-12)


def test_cloud_support_equals_tree_query():
    rng = np.random.default_rng(18)
    pts = rng.uniform(0, 40, (60000, 2))
    pts = pts[~((pts[:, 0] > 10) & (pts[:, 0] < 14) & (pts[:, 1] > 10) & (pts[:, 1] < 20))]
    grid_pts = np.mgrid[0:60, 0:60].reshape(2, -1).T * 0.1  # points on cell-like edges
    q = np.vstack([rng.uniform(-3, 43, (50000, 2)), grid_pts + 0.05,
                   grid_pts + 0.1 / np.sqrt(2.0), [[np.nan, 1.0], [np.inf, 0.0]]])
    for cloud, gap in ((pts, None), (pts, 0.3), (grid_pts, 0.1), (pts, 1e-12), (pts, 1e9)):
        support = gaps.CloudSupport(cloud, gap)
        tree = cKDTree(cloud)
        finite = np.isfinite(q).all(axis=1)
        want = np.ones(q.shape[0], dtype=bool)
        dist, _ = tree.query(q[finite], k=1)
        want[finite] = ~(dist <= support.max_gap_m)
        np.testing.assert_array_equal(support.unsupported(q), want)


def test_sample_heights_on_a_view_equals_a_copy():
    rng = np.random.default_rng(19)
    raster = (rng.random((300, 200)) * 5).astype(np.float32)
    raster[50:60, 70:90] = np.nan
    transform = Affine(0.0, 0.5, 0.0, 150.0, 0.0, -0.5)
    xy = np.column_stack([rng.uniform(-5, 105, 20000), rng.uniform(-5, 155, 20000)])
    with np.errstate(invalid="ignore"):
        z = dsm.sample_heights(raster, xy, transform)
        z_view = dsm.sample_heights(np.asfortranarray(raster), xy, transform)
    np.testing.assert_array_equal(z, z_view)
    # without the edge rule: the plain bilinear blend wherever the four centres are cells
    col, row = transform.map_to_pixel(xy[:, 0], xy[:, 1])
    with np.errstate(invalid="ignore"):
        plain = dsm.bilinear_at_pixel(raster, col, row)
        z_blend = dsm.sample_heights(raster, xy, transform, edge_step_m=None)
    finite = np.isfinite(plain)
    assert finite.mean() > 0.8
    np.testing.assert_array_equal(z_blend[finite], plain[finite])


def test_store_owns_its_buffer_and_keeps_the_chunk_layout(tmp_path):
    rng = np.random.default_rng(20)
    store = SampleStore(tmp_path / "s", 3, chunk_rows=100)
    sizes, written = [30, 250, 40, 90, 130], []
    for n in sizes:
        cells = rng.integers(0, 10, n)
        values = rng.random((n, 3), dtype=np.float32)
        store.append(cells, values)
        written.append(values.copy())
        values[:] = -1.0  # the caller reuses its array: the store must not see it
    store.flush()
    got = np.concatenate([np.array(v) for _, v in store.iter_chunks()])
    np.testing.assert_array_equal(got, np.concatenate(written))
    # buffered until chunk_rows are reached, then written in chunks of at most chunk_rows
    assert [c.shape[0] for c, _ in store.iter_chunks()] == [100, 100, 80, 100, 30, 100, 30]


def test_reducers_in_two_threads_give_the_sequential_results():
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(21)
    grid = BinGrid()
    plan = forecast.plan_flights(40.0, 200.0, 4)
    support = gaps.CloudSupport(rng.uniform(0, 30, (20000, 2)))
    batches = []
    for _ in range(4):
        n, w_o = _normals_views(rng, 5000)
        batches.append((n.astype(np.float32), w_o.astype(np.float32),
                        rng.uniform(-2, 32, (5000, 2))))

    def work(batch):
        n, w_o, xy = batch
        red = forecast.ForecastReducer(grid, plan)
        red.add(n, w_o)
        angles = frames.local_angles(plan[0].sun_vector, w_o, n)
        return (red.occupied, red.samples()[0], grid.cell_index(*angles),
                support.unsupported(xy))

    sequential = [work(b) for b in batches]
    with ThreadPoolExecutor(2) as pool:
        threaded = list(pool.map(work, batches))
    for s, t in zip(sequential, threaded):
        for a, b in zip(s, t):
            np.testing.assert_array_equal(a, b)


def test_forecast_reducer_near_bin_edges_after_saturation():
    """Views built at given local angles on and around the bin edges (the cheap estimate of
    ForecastReducer must hand every uncertain sample to the exact binning)."""
    rng = np.random.default_rng(22)
    grid = BinGrid((0, 20, 40, 60, 80), 16, 16)
    plan = forecast.plan_flights(50.0, 150.0, 4)
    fast, ref = forecast.ForecastReducer(grid, plan), _ReferenceForecast(grid, plan)
    # Every other cell occupied (a checkerboard in theta_o, phi_o and theta_i), so that a
    # sample binned on the wrong side of an edge changes the result.
    i, t, p = np.indices(grid.shape)
    board = ((i + t + p) % 2 == 0).reshape(-1)
    for red in (fast, ref):
        red.occupied[:] = board
        red.normal_occupied[:] = board
    s = fast.suns[0]
    offsets = np.array([0.0, 1e-9, -1e-9, 1e-6, -1e-6, 5e-5, -5e-5, 2e-4, -2e-4, 0.3])
    for _ in range(4):
        m = 6000
        n, _ = _normals_views(rng, m)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        x, y, z = frames.local_frame(s, n)
        theta = rng.choice(grid.theta_o_edges_deg[1:-1], m) + rng.choice(offsets, m)
        phi = rng.choice(grid.phi_o_edges_deg[:-1], m) + rng.choice(offsets, m)
        near_normal = rng.random(m) < 0.05  # theta_o ~ 0: phi_o ill-defined
        theta[near_normal] = rng.choice([0.0, 1e-7, 1e-3], near_normal.sum())
        t, p = np.radians(theta)[:, None], np.radians(phi)[:, None]
        w_o = np.sin(t) * (np.cos(p) * x + np.sin(p) * y) + np.cos(t) * z
        # normals tilted so that theta_i sits on its edges too
        fast.add(n.astype(np.float32), w_o.astype(np.float32))
        ref.add(n.astype(np.float32), w_o.astype(np.float32))
    n = np.empty((0, 3))
    for e in (20.0, 40.0, 60.0):  # theta_i on the range edges: n tilted away from the sun
        axis = np.cross(s, [0.0, 0.0, 1.0])
        axis /= np.linalg.norm(axis)
        for d in offsets:
            a = np.radians(e + d)
            n = np.vstack([n, np.cos(a) * s + np.sin(a) * np.cross(axis, s)])
    n = np.repeat(n, 50, axis=0)
    _, w_o = _normals_views(rng, n.shape[0])
    w_o[np.einsum("ij,ij->i", w_o, n) <= 0] *= -1
    fast.add(n.astype(np.float32), w_o.astype(np.float32))
    ref.add(n.astype(np.float32), w_o.astype(np.float32))
    _assert_same_forecast(fast, ref)


def test_estimated_angles_agree_with_the_exact_ones_where_reliable():
    """The forecast's cheap estimate is within 1e-8 deg of local_angles wherever it says it
    is reliable (the edge margin it relies on is 1e-4 deg), also near the normal, near
    grazing and for the degenerate frame; and it does call near-degenerate cases unreliable."""
    rng = np.random.default_rng(23)
    s = np.array([0.3, -0.5, 0.8])
    s /= np.linalg.norm(s)
    n, w_o = _normals_views(rng, 60000)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    k = 6000
    w_o[:k] = n[:k] + rng.normal(size=(k, 3)) * rng.choice([1e-9, 1e-6, 1e-4, 1e-3], (k, 1))
    n[k:2 * k] = s + rng.normal(size=(k, 3)) * rng.choice([1e-9, 1e-6, 1e-4, 1e-3], (k, 1))
    n[k:2 * k] /= np.linalg.norm(n[k:2 * k], axis=1, keepdims=True)
    n[2 * k:2 * k + 10] = s  # w_i along n: the fallback frame
    n32, w32 = n.astype(np.float32), w_o.astype(np.float32)  # what the reducer receives
    z = frames.unit_columns(*frames.unit_columns(*n32.astype(np.float64).T))
    w = tuple(w32.astype(np.float64).T)
    ti, to, po, reliable = forecast.estimated_angles(s, w, z)
    exact = frames.local_angles(s, w32.astype(np.float64), np.column_stack(z))
    assert 0.7 < reliable.mean() < 0.99
    assert not reliable[2 * k:2 * k + 10].any()
    np.testing.assert_allclose(ti[reliable], exact[0][reliable], rtol=0, atol=1e-8)
    np.testing.assert_allclose(to[reliable], exact[1][reliable], rtol=0, atol=1e-8)
    d_phi = (po - exact[2] + 180.0) % 360.0 - 180.0
    assert np.abs(d_phi[reliable]).max() < 1e-8
