# SPDX-License-Identifier: GPL-3.0-or-later
"""BinGrid edges, BrdfAccumulator against numpy, exact merging, the sample store and the
trimmed statistics against a brute-force implementation of the documented rule."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from spectral_brdf.core.binning import (
    BinGrid,
    BrdfAccumulator,
    SampleStore,
    merge_stores,
    trim_keep_mask,
    trimmed_stats,
    trimmed_stats_bounded,
)
from spectral_brdf.core.errors import InputError

GRID = BinGrid()


# ---- the grid ------------------------------------------------------------------------------


def test_default_grid_shape_and_edges():
    assert GRID.shape == (4, 16, 16)
    assert GRID.n_cells == 1024
    assert GRID.theta_i_ranges_deg == [(0.0, 20.0), (20.0, 40.0), (40.0, 60.0), (60.0, 80.0)]
    np.testing.assert_array_equal(GRID.theta_o_edges_deg, np.arange(17) * 5.625)
    np.testing.assert_array_equal(GRID.phi_o_edges_deg, np.arange(17) * 22.5)


@pytest.mark.parametrize("theta_i, theta_o, phi_o, cell", [
    (0.0, 0.0, 0.0, (0, 0, 0)),
    (19.999, 2.0, 1.0, (0, 0, 0)),
    (20.0, 0.0, 0.0, (1, 0, 0)),          # exactly 20 deg: second range
    (40.0, 5.625, 22.5, (2, 1, 1)),       # edges belong to the upper bin
    (79.999, 89.9, 359.9, (3, 15, 15)),
    (10.0, 90.0, 0.0, (0, 15, 0)),        # grazing view: last theta_o bin
    (10.0, 3.0, 360.0, (0, 0, 0)),        # 360 wraps to 0
    (10.0, 3.0, -10.0, (0, 0, 15)),       # -10 wraps to 350
    (10.0, 3.0, 750.0, (0, 0, 1)),        # 750 = 30 mod 360
    (10.0, 3.0, -1e-20, (0, 0, 0)),       # rounds to 360 under mod: first bin
])
def test_cell_index_known_cells(theta_i, theta_o, phi_o, cell):
    i, t, p = cell
    assert int(GRID.cell_index(theta_i, theta_o, phi_o)) == (i * 16 + t) * 16 + p


@pytest.mark.parametrize("theta_i, theta_o, phi_o", [
    (80.0, 10.0, 10.0),     # theta_i >= 80 outside
    (85.0, 10.0, 10.0),
    (-0.5, 10.0, 10.0),
    (10.0, 90.001, 10.0),   # seen from below the facet
    (10.0, -1.0, 10.0),
    (np.nan, 10.0, 10.0),
    (10.0, np.nan, 10.0),
    (10.0, 10.0, np.nan),
    (10.0, 10.0, np.inf),
])
def test_cell_index_outside(theta_i, theta_o, phi_o):
    assert int(GRID.cell_index(theta_i, theta_o, phi_o)) == -1


def test_cell_index_agrees_with_numpy_histogramdd():
    rng = np.random.default_rng(3)
    n = 20000
    ti, to, po = rng.uniform(0, 80, n), rng.uniform(0, 90, n), rng.uniform(0, 360, n)
    grid = BinGrid((0.0, 15.0, 35.0, 80.0), theta_o_bins=9, phi_o_bins=12)
    cells = grid.cell_index(ti, to, po)
    assert (cells >= 0).all()
    ours = np.bincount(cells, minlength=grid.n_cells).reshape(grid.shape)
    ref, _ = np.histogramdd(np.stack([ti, to, po], axis=1),
                            bins=[np.asarray(grid.theta_i_edges_deg), grid.theta_o_edges_deg,
                                  grid.phi_o_edges_deg])
    np.testing.assert_array_equal(ours, ref.astype(np.int64))
    i, t, p = grid.unravel(cells)
    np.testing.assert_array_equal(i, np.searchsorted(grid.theta_i_edges_deg, ti, "right") - 1)
    np.testing.assert_array_equal(t, np.floor(to / 10.0).astype(int))
    np.testing.assert_array_equal(p, np.floor(po / 30.0).astype(int))


@pytest.mark.parametrize("kwargs", [
    {"theta_i_edges_deg": (0, 40, 20)},
    {"theta_i_edges_deg": (0, 20, 95)},
    {"theta_i_edges_deg": (10,)},
    {"theta_i_edges_deg": ("a", "b")},
    {"theta_o_bins": 0},
    {"phi_o_bins": 2.5},
])
def test_bad_grid_is_an_input_error(kwargs):
    with pytest.raises(InputError) as err:
        BinGrid(**kwargs)
    assert str(err.value).startswith("brdf.") and "\n" not in str(err.value)


def test_grid_from_lists_is_hashable_and_equal():
    assert BinGrid([0, 20, 40, 60, 80], 16, 16) == GRID
    assert hash(BinGrid([0, 20, 40, 60, 80])) == hash(GRID)


# ---- accumulator ---------------------------------------------------------------------------


def _random_samples(rng, n, n_bands, grid=GRID, n_used_cells=40, offset=0.3):
    cell_pool = rng.choice(grid.n_cells, n_used_cells, replace=False)
    cells = rng.choice(np.append(cell_pool, -1), n)
    values = (offset + 0.1 * rng.standard_normal((n, n_bands))).astype(np.float32)
    return cells, values


def _numpy_reference(cells, values, grid, ddof=1):
    count = np.zeros(grid.n_cells, dtype=np.int64)
    mean = np.full((grid.n_cells, values.shape[1]), np.nan)
    std = np.full((grid.n_cells, values.shape[1]), np.nan)
    finite = np.isfinite(values).all(axis=1)
    for c in np.unique(cells[cells >= 0]):
        x = values[(cells == c) & finite].astype(np.float64)
        count[c] = x.shape[0]
        if x.shape[0]:
            mean[c] = x.mean(axis=0)
        if x.shape[0] > ddof:
            std[c] = x.std(axis=0, ddof=ddof)
    shape = grid.shape
    return count.reshape(shape), mean.reshape(shape + (-1,)), std.reshape(shape + (-1,))


def test_accumulator_matches_numpy_per_cell():
    rng = np.random.default_rng(0)
    cells, values = _random_samples(rng, 6000, 7)
    values[::97, 3] = np.nan          # a sample with a bad band is skipped whole
    values[5::311, 0] = np.inf
    acc = BrdfAccumulator(GRID, 7)
    used = acc.add(cells, values)
    count, mean, std = _numpy_reference(cells, values, GRID)
    assert used == count.sum()
    np.testing.assert_array_equal(acc.count, count)
    np.testing.assert_allclose(acc.mean(), mean, rtol=1e-13, atol=0)
    np.testing.assert_allclose(acc.std(), std, rtol=1e-12, atol=0)
    _, _, std0 = _numpy_reference(cells, values, GRID, ddof=0)
    np.testing.assert_allclose(acc.std(ddof=0), std0, rtol=1e-12, atol=0)
    empty = acc.count == 0
    assert np.isnan(acc.mean()[empty]).all() and np.isnan(acc.std()[acc.count < 2]).all()
    occupied = acc.count > 0
    x = values[np.isfinite(values).all(axis=1) & (cells >= 0)].astype(np.float64)
    np.testing.assert_allclose(acc.sum[occupied].sum(axis=0), x.sum(axis=0), rtol=1e-12)
    np.testing.assert_allclose(acc.sum_sq[occupied].sum(axis=0), (x**2).sum(axis=0), rtol=1e-12)
    fin = acc.finalize()
    np.testing.assert_array_equal(fin["count"], count)
    np.testing.assert_allclose(fin["std"], std, rtol=1e-12)


def test_add_angles_and_bad_shapes():
    acc = BrdfAccumulator(GRID, 2)
    n = acc.add_angles([20.0, 80.0, 10.0], [3.0, 3.0, 3.0], [360.0, 0.0, 45.0],
                       np.array([[1.0, 2.0], [5.0, 5.0], [3.0, 4.0]]))
    assert n == 2
    assert acc.count[1, 0, 0] == 1 and acc.count[0, 0, 2] == 1 and acc.count.sum() == 2
    with pytest.raises(ValueError):
        acc.add([0, 1], np.zeros((2, 3)))
    with pytest.raises(ValueError):
        acc.add([GRID.n_cells], np.zeros((1, 2)))


def _split_randomly(rng, n, n_parts):
    order = rng.permutation(n)
    cuts = np.sort(rng.choice(np.arange(1, n), n_parts - 1, replace=False))
    return np.split(order, cuts)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_merge_across_random_chunkings_equals_one_pass(seed):
    rng = np.random.default_rng(seed)
    # A large offset relative to the spread is the hard case for moment merging.
    cells, values = _random_samples(rng, 20000, 5, n_used_cells=25, offset=50.0)
    one = BrdfAccumulator(GRID, 5)
    one.add(cells, values)
    parts = _split_randomly(rng, cells.size, int(rng.integers(5, 40)))
    partials = []
    for idx in parts:                           # "machines": one accumulator per chunk
        acc = BrdfAccumulator(GRID, 5)
        acc.add(cells[idx], values[idx])
        partials.append(acc)
    while len(partials) > 1:                    # merge in a random tree order
        a = partials.pop(int(rng.integers(len(partials))))
        b = partials.pop(int(rng.integers(len(partials))))
        partials.append(a.merge(b))
    merged = partials[0]
    sequential = BrdfAccumulator(GRID, 5)       # "swaths": batches into one accumulator
    for idx in parts:
        sequential.add(cells[idx], values[idx])
    for acc in (merged, sequential):
        np.testing.assert_array_equal(acc.count, one.count)
        np.testing.assert_allclose(acc.mean_, one.mean_, rtol=1e-12, atol=0)
        np.testing.assert_allclose(acc.m2, one.m2, rtol=1e-12, atol=0)
        np.testing.assert_allclose(acc.std(), one.std(), rtol=1e-12)
    _, mean_ref, std_ref = _numpy_reference(cells, values, GRID)
    np.testing.assert_allclose(merged.std(), std_ref, rtol=1e-11)
    np.testing.assert_allclose(merged.mean(), mean_ref, rtol=1e-13)


def test_merge_with_empty_and_mismatched():
    rng = np.random.default_rng(5)
    cells, values = _random_samples(rng, 500, 3)
    acc = BrdfAccumulator(GRID, 3)
    acc.add(cells, values)
    before = acc.copy()
    acc.merge(BrdfAccumulator(GRID, 3))
    np.testing.assert_array_equal(acc.mean_, before.mean_)   # bit for bit
    fresh = BrdfAccumulator(GRID, 3).merge(before)
    np.testing.assert_array_equal(fresh.m2, before.m2)
    with pytest.raises(ValueError):
        acc.merge(BrdfAccumulator(GRID, 4))
    with pytest.raises(ValueError):
        acc.merge(BrdfAccumulator(BinGrid(theta_o_bins=8), 3))


def test_serialisation_round_trip_and_combining_files(tmp_path):
    rng = np.random.default_rng(7)
    cells, values = _random_samples(rng, 3000, 4)
    one = BrdfAccumulator(GRID, 4)
    one.add(cells, values)
    paths = []
    for k, idx in enumerate(_split_randomly(rng, cells.size, 3)):
        part = BrdfAccumulator(GRID, 4)
        part.add(cells[idx], values[idx])
        np.savez(tmp_path / f"raw{k}.npz", **part.to_arrays())
        with np.load(tmp_path / f"raw{k}.npz") as data:
            again = BrdfAccumulator.from_arrays(data)
        np.testing.assert_array_equal(again.m2, part.m2)
        paths.append(tmp_path / f"part{k}.npz")
        part.save_npz(paths[-1])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [f"raw{k}.npz" for k in range(3)] + [f"part{k}.npz" for k in range(3)])  # no temp left
    total = BrdfAccumulator.combine_files(paths)
    np.testing.assert_array_equal(total.count, one.count)
    np.testing.assert_allclose(total.mean_, one.mean_, rtol=1e-12)
    np.testing.assert_allclose(total.m2, one.m2, rtol=1e-12)

    other = tmp_path / "other.npz"
    BrdfAccumulator(BinGrid(phi_o_bins=8), 4).save_npz(other)
    with pytest.raises(InputError, match="other.npz"):
        BrdfAccumulator.combine_files(paths + [other])
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="junk.npz"):
        BrdfAccumulator.load_npz(junk)
    np.savez(tmp_path / "partial.npz", count=one.count)
    with pytest.raises(InputError, match="missing"):
        BrdfAccumulator.load_npz(tmp_path / "partial.npz")
    with pytest.raises(InputError, match="not found"):
        BrdfAccumulator.load_npz(tmp_path / "absent.npz")


# ---- sample store --------------------------------------------------------------------------


def test_sample_store_append_read_reopen_merge(tmp_path):
    rng = np.random.default_rng(11)
    cells, values = _random_samples(rng, 5000, 6)
    values[17, 2] = np.nan
    keep = (cells >= 0) & np.isfinite(values).all(axis=1)
    store = SampleStore(tmp_path / "a", 6, chunk_rows=700)
    kept = sum(store.append(cells[r:r + 333], values[r:r + 333]) for r in range(0, 5000, 333))
    assert kept == keep.sum() and len(store) == keep.sum()
    store.flush()
    assert all(c.shape[0] <= 700 for c, _ in store.iter_chunks())
    got_cells = np.concatenate([np.array(c) for c, _ in store.iter_chunks()])
    got_values = np.concatenate([np.array(v) for _, v in store.iter_chunks()])
    np.testing.assert_array_equal(got_cells, cells[keep])
    np.testing.assert_array_equal(got_values, values[keep])
    assert got_cells.dtype == np.int32 and got_values.dtype == np.float32

    reopened = SampleStore(tmp_path / "a")
    assert reopened.n_bands == 6 and len(reopened) == keep.sum()
    with pytest.raises(InputError, match="6 bands"):
        SampleStore(tmp_path / "a", 5)
    with pytest.raises(InputError, match="store.json"):
        SampleStore(tmp_path / "nothing")

    with SampleStore(tmp_path / "b", 6) as b:
        b.append(cells[:100], values[:100])
    merged = merge_stores(tmp_path / "ab", [reopened, SampleStore(tmp_path / "b")])
    assert len(merged) == keep.sum() + keep[:100].sum()
    all_values = np.concatenate([np.array(v) for _, v in merged.iter_chunks()])
    np.testing.assert_array_equal(all_values,
                                  np.concatenate([values[keep], values[:100][keep[:100]]]))


# ---- trimmed statistics --------------------------------------------------------------------


def _brute_force_trimmed(cells, values, grid, trim_fraction=0.1, ddof=1):
    """The documented rule, cell by cell, straight from its definition."""
    shape = grid.shape + (values.shape[1],)
    count = np.zeros(grid.n_cells, dtype=np.int64)
    mean = np.full((grid.n_cells, values.shape[1]), np.nan)
    std = np.full((grid.n_cells, values.shape[1]), np.nan)
    for c in np.unique(cells):
        members = np.flatnonzero(cells == c)
        x = values[members]
        a = x.mean(axis=1, dtype=np.float64).astype(np.float32).astype(np.float64)
        distance = np.abs(a - np.median(a))
        k = int(np.floor(trim_fraction * len(members) + 1e-9))
        ranked = sorted(range(len(members)), key=lambda j: (distance[j], j))
        kept = x[sorted(ranked[:len(members) - k])].astype(np.float64)
        count[c] = kept.shape[0]
        mean[c] = kept.mean(axis=0)
        if kept.shape[0] > ddof:
            std[c] = kept.std(axis=0, ddof=ddof)
    return count.reshape(grid.shape), mean.reshape(shape), std.reshape(shape)


def test_trimmed_stats_match_brute_force(tmp_path):
    rng = np.random.default_rng(21)
    n_bands = 9
    # Cells of many sizes around the thresholds (9, 10, 19, 20, 30 samples) and larger.
    sizes = [1, 2, 9, 10, 11, 19, 20, 29, 30, 31, 57, 200, 1234]
    cell_ids = rng.choice(GRID.n_cells, len(sizes), replace=False)
    cells = np.repeat(cell_ids, sizes)
    values = (0.2 + 0.02 * rng.standard_normal((cells.size, n_bands))).astype(np.float32)
    outliers = rng.random(cells.size) < 0.08
    values[outliers] *= rng.uniform(2, 5, outliers.sum())[:, None].astype(np.float32)
    order = rng.permutation(cells.size)         # samples arrive interleaved
    cells, values = cells[order], values[order]
    store = SampleStore(tmp_path / "s", n_bands, chunk_rows=128)
    for r in range(0, cells.size, 100):
        store.append(cells[r:r + 100], values[r:r + 100])
    count, mean, std = trimmed_stats(store, GRID, 0.1)
    ref_count, ref_mean, ref_std = _brute_force_trimmed(cells, values, GRID)
    np.testing.assert_array_equal(count, ref_count)
    expected_kept = {s: s - int(np.floor(0.1 * s + 1e-9)) for s in sizes}
    assert sorted(count[count > 0].tolist()) == sorted(expected_kept.values())
    assert expected_kept[9] == 9 and expected_kept[10] == 9 and expected_kept[30] == 27
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-12)
    np.testing.assert_allclose(std, ref_std, rtol=1e-11)
    # Trimming removed the injected outliers from the big cell: its spread is the noise's.
    big = np.unravel_index(cell_ids[-1], GRID.shape)
    assert np.all(std[big] < 0.03) and np.all(std[big] > 0.015)
    # Same answer in a single chunk, and with a different trim fraction vs brute force.
    single = SampleStore(tmp_path / "one", n_bands, chunk_rows=10**6)
    single.append(cells, values)
    np.testing.assert_array_equal(trimmed_stats(single, GRID, 0.1)[0], ref_count)
    c25, m25, _ = trimmed_stats(single, GRID, 0.25)
    r25 = _brute_force_trimmed(cells, values, GRID, 0.25)
    np.testing.assert_array_equal(c25, r25[0])
    np.testing.assert_allclose(m25, r25[1], rtol=1e-12)


def test_trim_rule_ties_drop_the_later_sample():
    # Ten samples, band means 5 x8, 4, 6: median 5, the 4 and the 6 tie at distance 1;
    # one sample is dropped (floor(0.1 * 10)), the later one (the 6).
    a = np.array([5, 5, 5, 5, 4, 5, 5, 5, 5, 6], dtype=np.float32)
    keep = trim_keep_mask(np.zeros(10, dtype=np.int32), a, 0.1)
    np.testing.assert_array_equal(keep, np.arange(10) != 9)
    a_swapped = a[::-1].copy()              # now the 6 comes first and the 4 last
    keep = trim_keep_mask(np.zeros(10, dtype=np.int32), a_swapped, 0.1)
    np.testing.assert_array_equal(keep, np.arange(10) != 5)
    assert trim_keep_mask(np.zeros(9, dtype=np.int32), np.arange(9.0), 0.1).all()
    with pytest.raises(ValueError):
        trim_keep_mask(np.zeros(3, dtype=np.int32), np.zeros(3), 1.0)


def test_trimmed_stats_reject_foreign_cells(tmp_path):
    store = SampleStore(tmp_path / "s", 2)
    store.append([5000], np.ones((1, 2)))
    with pytest.raises(InputError, match="outside the grid"):
        trimmed_stats(store, GRID)


def _peak_bytes_of_trimmed_stats(store):
    tracemalloc.start()
    try:
        trimmed_stats(store, GRID, 0.1)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_trimmed_stats_memory_grows_only_by_scalars_per_sample(tmp_path):
    # Each sample is 200 bands x 4 B = 800 B on disk; the streaming rule may only keep a few
    # scalars per sample in memory (cell, band mean, sort permutations: ~50 B).
    rng = np.random.default_rng(4)
    n_bands, n = 200, 20000
    peaks = []
    for k, size in enumerate((n, 3 * n)):
        store = SampleStore(tmp_path / f"s{k}", n_bands, chunk_rows=4096)
        for r in range(0, size, 5000):
            store.append(rng.integers(0, GRID.n_cells, 5000),
                         rng.random((5000, n_bands), dtype=np.float32))
        peaks.append(_peak_bytes_of_trimmed_stats(store))
    growth_per_sample = (peaks[1] - peaks[0]) / (2 * n)
    assert growth_per_sample < 100, f"{growth_per_sample:.0f} B per extra sample"


def test_bounded_trimming_equals_the_binning_rule(tmp_path):
    grid = BinGrid((0.0, 20.0, 40.0, 60.0, 80.0), 4, 4)
    rng = np.random.default_rng(7)
    store = SampleStore(tmp_path / "store", 5, chunk_rows=997)
    for _ in range(9):
        n = 1500
        cells = rng.choice(grid.n_cells, n, p=np.linspace(1, 3, grid.n_cells) / np.linspace(
            1, 3, grid.n_cells).sum())
        values = rng.lognormal(0, 0.5, (n, 5)).astype(np.float32)
        values[::97] *= 10.0                  # outliers
        values[5::50] = values[4::50][: values[5::50].shape[0]]  # ties
        store.append(cells, values)
    store.flush()
    ref = trimmed_stats(store, grid, trim_fraction=0.1)
    for max_group in (100, 2000, 10**9):
        got = trimmed_stats_bounded(store, grid, tmp_path / f"work-{max_group}",
                                    trim_fraction=0.1, max_group=max_group)
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_allclose(got[1], ref[1], rtol=1e-12, equal_nan=True)
        np.testing.assert_allclose(got[2], ref[2], rtol=1e-10, equal_nan=True)
    assert ref[0].sum() < len(store)
