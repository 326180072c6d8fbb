# SPDX-License-Identifier: GPL-3.0-or-later
"""Tables 1, 2, 3 and 5 and the variability ratio on constructed and real inputs."""

from __future__ import annotations

import json

import laspy
import numpy as np
import pytest

from spectral_brdf.core.binning import BinGrid, BrdfAccumulator, SampleStore, trimmed_stats
from spectral_brdf.core.frames import local_angles
from spectral_brdf.core.normals import estimate_normals
from spectral_brdf.core.solar import sun_vector
from spectral_brdf.core.statistics import (
    material_summary,
    results_fields,
    max_trimmed_variation,
    normal_angles,
    normal_counts,
    normal_coverage_table,
    occupation_table,
    samples_table,
    variability_ratio,
)

GRID = BinGrid()


def _cell(i, t, p):
    return (i * 16 + t) * 16 + p


# ---- Table 1 -------------------------------------------------------------------------------


def test_samples_table():
    t = samples_table(56546, 50000, {"no_point_cloud": 1000, "shadow": 5000, "outside_grid": 546})
    assert t["segmented"] == 56546 and t["used"] == 50000 and t["discarded_total"] == 6546
    assert t["discarded"]["shadow"] == 5000
    assert t["used_pct"] == pytest.approx(100 * 50000 / 56546)
    assert samples_table(0, 0)["used_pct"] is None
    with pytest.raises(ValueError, match="segmented"):
        samples_table(100, 90, {"shadow": 5})
    with pytest.raises(ValueError):
        samples_table(10, -1, {"shadow": 11})


# ---- Table 2 -------------------------------------------------------------------------------


def test_occupation_of_8_cells_in_one_range_and_in_every_range():
    acc = BrdfAccumulator(GRID, 1)
    cells = [_cell(1, t, p) for t, p in [(0, 0), (0, 15), (3, 3), (7, 8), (15, 0), (15, 15),
                                          (9, 1), (2, 12)]]
    acc.add(np.repeat(cells, 3), np.ones((24, 1)))       # several samples per cell count once
    t = occupation_table(acc)
    assert t["per_range_occupation_pct"] == [0.0, 3.125, 0.0, 0.0]
    assert t["overall_occupation_pct"] == 3.125 / 4
    assert t["occupied_cells"] == 8 and t["total_cells"] == 1024 and t["cells_per_range"] == 256
    assert t["theta_i_ranges_deg"] == [[0.0, 20.0], [20.0, 40.0], [40.0, 60.0], [60.0, 80.0]]

    counts = np.zeros(GRID.shape, dtype=np.int64)
    counts[:, :4, :2] = 1                                # 8 of 256 cells in each range
    t = occupation_table(counts)
    assert t["per_range_occupation_pct"] == [3.125] * 4
    assert t["overall_occupation_pct"] == 3.125
    json.dumps(t, allow_nan=False)


def test_overall_occupation_is_the_mean_of_the_ranges_as_in_the_paper():
    # Paper, Table 2, red roof tile: 24, 38, 17, 7 per range and 21 overall: the mean of the
    # four (21.5), i.e. occupied cells over all I x T x P cells.
    rng = np.random.default_rng(0)
    counts = np.zeros(GRID.shape, dtype=np.int64)
    occupied = [62, 97, 44, 18]                          # 24.2, 37.9, 17.2, 7.0 %
    for i, k in enumerate(occupied):
        counts[i].reshape(-1)[rng.choice(256, k, replace=False)] = 5
    t = occupation_table(counts, GRID)
    assert [round(v) for v in t["per_range_occupation_pct"]] == [24, 38, 17, 7]
    assert t["overall_occupation_pct"] == pytest.approx(np.mean(t["per_range_occupation_pct"]))
    assert t["overall_occupation_pct"] == 100.0 * sum(occupied) / 1024    # 21.58 %


# ---- Table 3 -------------------------------------------------------------------------------


def _normals_from_angles(theta_deg, phi_compass_deg):
    th, ph = np.radians(theta_deg), np.radians(phi_compass_deg)
    return np.stack([np.sin(th) * np.sin(ph), np.sin(th) * np.cos(ph), np.cos(th)], axis=-1)


def test_normal_angles_conventions():
    theta, phi = normal_angles([[0, 0, 1], [1, 0, 1], [0, -2, 2], [-1, 0, 0], [0, 0, -1]])
    np.testing.assert_allclose(theta, [0, 45, 45, 90, 180], atol=1e-12)
    np.testing.assert_allclose(phi, [0, 90, 180, 270, 0], atol=1e-12)   # compass azimuth


def test_normal_coverage_of_evenly_spread_normals():
    t_centres = (np.arange(16) + 0.5) * 5.625
    p_centres = (np.arange(16) + 0.5) * 22.5
    tt, pp = np.meshgrid(t_centres, p_centres, indexing="ij")
    normals = _normals_from_angles(tt.ravel(), pp.ravel())          # one per T x P cell
    theta_i = np.full(256, 30.0)                                     # all in the second range
    counts = normal_counts(theta_i, normals, GRID)
    assert counts.sum() == 256 and counts[1].min() == 1
    t = normal_coverage_table(counts, GRID)
    assert t["per_range_coverage_pct"] == [0.0, 100.0, 0.0, 0.0]
    assert t["overall_coverage_pct"] == 25.0 and t["union_coverage_pct"] == 100.0
    # Spread the same normals over the four ranges: union still 100 %, overall 25 %.
    theta_i = np.repeat([10.0, 30.0, 50.0, 70.0], 64)
    t = normal_coverage_table(normal_counts(theta_i, normals, GRID))
    assert t["per_range_coverage_pct"] == [25.0] * 4 and t["union_coverage_pct"] == 100.0
    # Only the eastern half of the azimuths: 50 %; flat ground: one cell; pointing down: none.
    east = pp.ravel() < 180
    t = normal_coverage_table(normal_counts(np.full(east.sum(), 30.0), normals[east], GRID))
    assert t["per_range_coverage_pct"][1] == 50.0
    flat = normal_counts(np.full(10, 30.0), np.tile([0.0, 0.0, 1.0], (10, 1)), GRID)
    assert flat[1, 0, 0] == 10 and flat.sum() == 10
    assert normal_counts([30.0, 85.0], [[0, 0, -1.0], [0, 0, 1.0]], GRID).sum() == 0


def _real_normals(shared_data, las_class):
    las = laspy.read(shared_data / "classified-lidar-las14"
                     / "file_with_both_wkt_and_geotiff_vlrs.las")
    xyz = np.stack([las.x, las.y, las.z], axis=1)
    members = np.asarray(las.classification) == las_class
    return estimate_normals(xyz, xyz[members], k=20).astype(np.float64)


@pytest.mark.parametrize("las_class", [2, 6])   # ASPRS ground, building
def test_normal_coverage_of_real_normals_matches_numpy_histogram(shared_data, las_class):
    normals = _real_normals(shared_data, las_class)
    assert normals.shape[0] > 1000
    w_i = sun_vector(54.62, 137.51)                                  # the paper's flight
    theta_i, _, _ = local_angles(w_i, normals, normals)
    counts = normal_counts(theta_i, normals, GRID)
    table = normal_coverage_table(counts, GRID)
    # Peer: numpy's 2-D histogram of the normals per theta_i range.
    theta_n = np.degrees(np.arccos(np.clip(normals[:, 2], -1, 1)))
    phi_n = np.mod(np.degrees(np.arctan2(normals[:, 0], normals[:, 1])), 360.0)
    for i, (lo, hi) in enumerate(GRID.theta_i_ranges_deg):
        sel = (theta_i >= lo) & (theta_i < hi)
        hist, _, _ = np.histogram2d(theta_n[sel], phi_n[sel],
                                    bins=[GRID.theta_o_edges_deg, GRID.phi_o_edges_deg])
        np.testing.assert_array_equal(counts[i], hist.astype(np.int64))
        assert table["per_range_coverage_pct"][i] == 100.0 * (hist > 0).sum() / 256
    assert counts.sum() == np.count_nonzero(theta_i < 80)
    lit = theta_i < 80
    hist, _, _ = np.histogram2d(theta_n[lit], phi_n[lit],
                                bins=[GRID.theta_o_edges_deg, GRID.phi_o_edges_deg])
    assert table["union_coverage_pct"] == 100.0 * (hist > 0).sum() / 256


def test_real_roofs_cover_more_normal_directions_than_real_ground(shared_data):
    # The paper's point (Section 6.1): normal variability drives coverage.
    w_i = sun_vector(54.62, 137.51)
    tables = {}
    for las_class in (2, 6):
        normals = _real_normals(shared_data, las_class)
        theta_i, _, _ = local_angles(w_i, normals, normals)
        tables[las_class] = normal_coverage_table(normal_counts(theta_i, normals, GRID))
    ground, roofs = tables[2], tables[6]
    assert roofs["union_coverage_pct"] > 2 * ground["union_coverage_pct"]
    assert roofs["overall_coverage_pct"] > 2 * ground["overall_coverage_pct"]
    # Nearly flat ground under a 54.6 deg sun: theta_i near 35.4 deg, the second range.
    assert ground["per_range_coverage_pct"][1] == max(ground["per_range_coverage_pct"])


# ---- Table 5 and the variability ratio -----------------------------------------------------


def _samples_with_cv(rng, n, mean, cv):
    """n samples per band with exactly this mean and sample std / mean."""
    z = rng.standard_normal((n, len(mean)))
    z = (z - z.mean(axis=0)) / z.std(axis=0, ddof=1)
    return np.asarray(mean) * (1.0 + np.asarray(cv) * z)


def test_max_trimmed_variation_known_cells():
    rng = np.random.default_rng(2)
    acc = BrdfAccumulator(GRID, 3)
    a, b, c = _cell(0, 3, 4), _cell(2, 10, 1), _cell(3, 0, 0)
    acc.add(np.full(12, a), _samples_with_cv(rng, 12, [0.2, 0.3, 0.4], [0.10, 0.20, 0.30]))
    acc.add(np.full(40, b), _samples_with_cv(rng, 40, [0.1, 0.1, 0.1], [0.25, 0.25, 0.40]))
    acc.add(np.full(5, c), _samples_with_cv(rng, 5, [0.1, 0.1, 0.1], [0.9, 0.9, 0.9]))  # too few
    t = max_trimmed_variation(acc, min_samples=10)
    assert t["cells_evaluated"] == 2
    assert t["max_variation_pct"] == pytest.approx(30.0, rel=1e-12)      # cell b: (25+25+40)/3
    assert t["cell"] == [2, 10, 1] and t["cell_theta_i_range_deg"] == [40.0, 60.0]
    assert t["mean_variation_pct"] == pytest.approx((20.0 + 30.0) / 2, rel=1e-12)
    t = max_trimmed_variation(acc, min_samples=10, band_reduce="max")
    assert t["max_variation_pct"] == pytest.approx(40.0, rel=1e-12)
    t = max_trimmed_variation(acc, min_samples=5)
    assert t["max_variation_pct"] == pytest.approx(90.0, rel=1e-12) and t["cell"] == [3, 0, 0]
    assert max_trimmed_variation(acc, min_samples=100)["max_variation_pct"] is None
    json.dumps(t, allow_nan=False)


def test_trimming_removes_the_outliers_from_table5(tmp_path):
    rng = np.random.default_rng(8)
    cell = _cell(1, 5, 5)
    clean = _samples_with_cv(rng, 20, [0.3, 0.3], [0.1, 0.1])
    gross = np.array([[3.0, 3.0], [2.5, 2.5]])          # two wild samples (e.g. a glint)
    values = np.vstack([clean[:7], gross[:1], clean[7:], gross[1:]])
    store = SampleStore(tmp_path / "s", 2)
    store.append(np.full(22, cell), values)
    trimmed = trimmed_stats(store, GRID, 0.1)             # drops floor(2.2) = 2 samples
    assert trimmed[0].sum() == 20
    # float32 storage limits the agreement to ~1e-7.
    assert max_trimmed_variation(trimmed)["max_variation_pct"] == pytest.approx(10.0, rel=1e-5)
    untrimmed = BrdfAccumulator(GRID, 2)
    untrimmed.add(np.full(22, cell), values)
    raw_cv = values.std(axis=0, ddof=1) / values.mean(axis=0)          # 1.39 untrimmed
    assert max_trimmed_variation(untrimmed)["max_variation_pct"] == pytest.approx(
        100 * raw_cv.mean(), rel=1e-12)
    assert raw_cv.mean() > 10 * 0.1


def test_variability_ratio():
    rng = np.random.default_rng(3)
    acc = BrdfAccumulator(GRID, 2)
    acc.add(np.full(30, _cell(0, 1, 1)), _samples_with_cv(rng, 30, [0.2, 0.4], [0.18, 0.18]))
    acc.add(np.full(8, _cell(1, 1, 1)), _samples_with_cv(rng, 8, [0.2, 0.4], [0.20, 0.24]))
    acc.add(np.full(1, _cell(2, 1, 1)), np.array([[0.5, 0.5]]))      # no std: left out
    r = variability_ratio(acc)
    assert r["cells_evaluated"] == 2
    assert r["variability_ratio"] == pytest.approx((0.18 + 0.22) / 2, rel=1e-12)
    # The tuple form (count, mean, std) gives the same; bands with mean <= 0 are ignored.
    count, mean, std = acc.count, acc.mean(), acc.std()
    mean = mean.copy()
    mean[0, 1, 1, 1] = 0.0
    r2 = variability_ratio((count, mean, std))
    assert r2["variability_ratio"] == pytest.approx((0.18 + 0.22) / 2, rel=1e-12)
    assert variability_ratio(BrdfAccumulator(GRID, 2))["variability_ratio"] is None


def test_material_summary_is_json_ready(tmp_path):
    rng = np.random.default_rng(1)
    cells = rng.integers(0, 300, 2000)
    values = (0.3 + 0.05 * rng.standard_normal((2000, 4))).astype(np.float32)
    acc = BrdfAccumulator(GRID, 4)
    acc.add(cells, values)
    store = SampleStore(tmp_path / "s", 4)
    store.append(cells, values)
    normals = _normals_from_angles(rng.uniform(0, 40, 2000), rng.uniform(0, 360, 2000))
    summary = material_summary(acc, trimmed_stats(store, GRID),
                               normal_counts(rng.uniform(0, 80, 2000), normals, GRID),
                               samples={"segmented": 2100, "used": 2000,
                                        "discarded": {"shadow": 100}})
    text = json.dumps(summary, allow_nan=False)
    again = json.loads(text)
    assert set(again) == {"table1_samples", "table2_occupation", "table3_normal_coverage",
                          "table5_max_variation", "variability"}
    assert again["table2_occupation"]["occupied_cells"] == len(np.unique(cells))
    assert 0.1 < again["variability"]["variability_ratio"] < 0.25

    fields = results_fields(again, {"table4_occupation_pct": {"1": 21.0, "2": 35.0, "4": 63.0}})
    assert fields["samples_used"] == 2000 and fields["discarded"] == {"shadow": 100}
    assert fields["coverage_pct"]["overall"] == again["table2_occupation"]["overall_occupation_pct"]
    assert len(fields["normal_coverage_pct"]["by_theta_i"]) == 4
    assert fields["forecast_coverage_pct"] == {"1": 21.0, "2": 35.0, "4": 63.0}
    assert fields["max_trimmed_variance_pct"] == again["table5_max_variation"]["max_variation_pct"]
    assert fields["variability_ratio"] == again["variability"]["variability_ratio"]
