# SPDX-License-Identifier: GPL-3.0-or-later
"""Validation metrics against hand-computed textbook values and brute-force loops."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spectral_brdf.core.validation import (AngleHistogram, angle_errors_deg, brdf_errors,
                                           segmentation_scores, summary_deg)


def labels_from_confusion(confusion, classes):
    """Truth/prediction pixel lists reproducing a confusion matrix (truth rows, pred cols)."""
    confusion = np.asarray(confusion)
    t, p = np.meshgrid(classes, classes, indexing="ij")
    return np.repeat(t.ravel(), confusion.ravel()), np.repeat(p.ravel(), confusion.ravel())


def test_two_rater_kappa_hand_computed():
    # Rater A (truth) x rater B: 20 yes/yes, 5 yes/no, 10 no/yes, 15 no/no (50 items).
    # p_o = 35/50 = 0.7; p_e = 25/50 * 30/50 + 25/50 * 20/50 = 0.5; kappa = 0.2/0.5 = 0.4.
    truth, pred = labels_from_confusion([[20, 5], [10, 15]], [1, 2])
    s = segmentation_scores(truth, pred)
    assert s["confusion"] == [[20, 5], [10, 15]]
    assert s["labels"] == [1, 2] and s["pixels"] == 50
    assert s["overall_accuracy"] == pytest.approx(0.7, abs=1e-15)
    assert s["kappa"] == pytest.approx(0.4, abs=1e-15)
    assert s["per_class"][1]["producer_accuracy"] == pytest.approx(20 / 25)
    assert s["per_class"][1]["user_accuracy"] == pytest.approx(20 / 30)
    # with two classes, one-versus-rest is the whole problem
    assert s["per_class"][2]["kappa"] == pytest.approx(0.4)
    assert s["per_class"][2]["overall_accuracy"] == pytest.approx(0.7)


def test_congalton_green_textbook_matrix():
    # Congalton & Green, "Assessing the Accuracy of Remotely Sensed Data": map classes (rows)
    # D, C, BA, SB against reference (columns); n = 434, diagonal 321.
    map_by_ref = np.array([[65, 4, 22, 24], [6, 81, 5, 8], [0, 11, 85, 19], [4, 7, 3, 90]])
    truth, pred = labels_from_confusion(map_by_ref.T, [1, 2, 3, 4])
    s = segmentation_scores(truth, pred)
    # p_o = 321/434 = 0.73963; p_e = (115*75 + 100*103 + 115*115 + 104*141) / 434^2
    #     = 46814/188356 = 0.24854; kappa = 0.49109/0.75146 = 0.6535 (the book: 0.65)
    assert s["overall_accuracy"] == pytest.approx(321 / 434)
    assert s["kappa"] == pytest.approx((321 / 434 - 46814 / 434**2) / (1 - 46814 / 434**2))
    assert s["kappa"] == pytest.approx(0.6535, abs=5e-5)
    # producer's accuracy of D = 65/75 (87 %), user's = 65/115 (57 %) as in the book
    assert s["per_class"][1]["producer_accuracy"] == pytest.approx(65 / 75)
    assert s["per_class"][1]["user_accuracy"] == pytest.approx(65 / 115)
    assert s["per_class"][4]["producer_accuracy"] == pytest.approx(90 / 141)
    assert s["per_class"][4]["user_accuracy"] == pytest.approx(90 / 104)
    assert s["confusion"] == map_by_ref.T.tolist()


def brute_force(truth, pred, classes):
    k = len(classes)
    conf = [[0] * k for _ in range(k)]
    for t, p in zip(truth.tolist(), pred.tolist()):
        conf[classes.index(t)][classes.index(p)] += 1
    n = sum(map(sum, conf))
    po = sum(conf[i][i] for i in range(k)) / n
    pe = sum(sum(conf[i]) * sum(conf[j][i] for j in range(k)) for i in range(k)) / n / n
    return conf, po, (po - pe) / (1 - pe)


def test_random_rasters_match_brute_force_with_mask():
    rng = np.random.default_rng(42)
    truth = rng.integers(0, 5, size=(30, 40))
    noisy = rng.random((30, 40)) < 0.35
    pred = np.where(noisy, rng.integers(0, 6, size=(30, 40)), truth)  # class 5 only predicted
    mask = rng.random((30, 40)) < 0.8
    s = segmentation_scores(truth, pred, mask=mask)
    classes = sorted(set(truth[mask].tolist()) | set(pred[mask].tolist()))
    conf, po, kappa = brute_force(truth[mask], pred[mask], classes)
    assert s["labels"] == classes and s["confusion"] == conf
    assert s["pixels"] == int(mask.sum())
    assert s["overall_accuracy"] == pytest.approx(po, rel=1e-12)
    assert s["kappa"] == pytest.approx(kappa, rel=1e-12)
    assert math.isnan(s["per_class"][5]["producer_accuracy"])  # never true: undefined
    assert s["per_class"][5]["user_accuracy"] == 0.0


def test_explicit_label_order_and_degenerate_cases():
    truth = np.array([0, 0, 1, 2, 2, 2])
    pred = np.array([0, 1, 1, 2, 2, 0])
    s = segmentation_scores(truth, pred, labels=[2, 0, 1, 3])
    assert s["labels"] == [2, 0, 1, 3]
    assert s["confusion"] == [[2, 1, 0, 0], [0, 1, 1, 0], [0, 0, 1, 0], [0, 0, 0, 0]]
    perfect = segmentation_scores(truth, truth)
    assert perfect["overall_accuracy"] == 1.0 and perfect["kappa"] == 1.0
    single = segmentation_scores(np.ones(5, int), np.ones(5, int))
    assert single["overall_accuracy"] == 1.0 and math.isnan(single["kappa"])  # p_e = 1
    with pytest.raises(ValueError, match="no pixels"):
        segmentation_scores(truth, pred, mask=np.zeros(6, bool))
    with pytest.raises(ValueError, match="not in labels"):
        segmentation_scores(truth, pred, labels=[0, 1])
    with pytest.raises(ValueError, match="shape"):
        segmentation_scores(truth, pred[:5])


def test_angle_errors_known_angles_and_small_angle_accuracy():
    angles = np.array([0.0, 1e-5, 0.01, 0.5, 30.0, 89.0, 90.0, 135.0, 179.9])
    a = np.radians(angles)
    est = np.stack([np.sin(a), np.zeros_like(a), np.cos(a)], axis=1) * 3.0  # not unit length
    true = np.tile([0.0, 0.0, 1.0], (len(a), 1))
    err = angle_errors_deg(est, true)
    np.testing.assert_allclose(err, angles, rtol=1e-10, atol=1e-12)
    unsigned = angle_errors_deg(est, true, unsigned=True)
    np.testing.assert_allclose(unsigned, np.minimum(angles, 180.0 - angles), rtol=1e-10, atol=1e-12)
    assert np.isnan(angle_errors_deg([0.0, 0.0, 0.0], [0.0, 0.0, 1.0]))


def test_angle_errors_match_arccos_on_random_vectors():
    rng = np.random.default_rng(7)
    u = rng.normal(size=(1000, 3))
    v = rng.normal(size=(1000, 3))
    cos = np.sum(u * v, 1) / np.linalg.norm(u, axis=1) / np.linalg.norm(v, axis=1)
    np.testing.assert_allclose(angle_errors_deg(u, v), np.degrees(np.arccos(cos)), atol=1e-6)


def test_summary_deg_percentiles():
    errors = np.concatenate([np.arange(1.0, 101.0), [np.nan, np.inf]])
    s = summary_deg(errors)
    # median of 1..100 = 50.5; linear 95th percentile = 1 + 0.95 * 99 = 95.05
    assert s == {"median_deg": pytest.approx(50.5), "p95_deg": pytest.approx(95.05), "count": 100}
    empty = summary_deg([np.nan])
    assert empty["count"] == 0 and math.isnan(empty["median_deg"])


def test_brdf_errors_scaled_truth_and_min_samples():
    rng = np.random.default_rng(3)
    shape = (2, 4, 5)
    truth = rng.uniform(0.05, 0.5, size=shape + (6,))
    r = rng.uniform(-0.3, 0.3, size=shape)
    est = truth * (1.0 + r[..., None])  # every band off by the same factor: error |r|
    counts = rng.integers(0, 20, size=shape)
    counts[0, 0, 0] = 9
    est[1, 1, 1] = np.nan  # a cell without an estimate is skipped
    counts[1, 1, 1] = 50
    out = brdf_errors(est, truth, counts, min_samples=10)
    keep = (counts >= 10)
    keep[1, 1, 1] = False
    expected = np.abs(r[keep])
    assert out["cells"] == int(keep.sum())
    assert out["median_relative_error"] == pytest.approx(np.median(expected), rel=1e-12)
    assert out["p95_relative_error"] == pytest.approx(np.percentile(expected, 95), rel=1e-12)


def test_brdf_errors_match_cell_loop():
    rng = np.random.default_rng(5)
    truth = rng.uniform(0.0, 0.4, size=(3, 3, 3, 4))
    est = truth + rng.normal(0, 0.03, size=truth.shape)
    counts = np.full((3, 3, 3), 12)
    rel = []
    for idx in np.ndindex(counts.shape):
        rel.append(math.sqrt(sum((est[idx][b] - truth[idx][b]) ** 2 for b in range(4)))
                   / math.sqrt(sum(truth[idx][b] ** 2 for b in range(4))))
    out = brdf_errors(est, truth, counts)
    assert out["cells"] == 27
    assert out["median_relative_error"] == pytest.approx(float(np.median(rel)), rel=1e-12)
    # without a band axis: plain |est - truth| / truth
    single = brdf_errors(est[..., 0], truth[..., 0], counts, min_samples=1)
    direct = np.abs(est[..., 0] - truth[..., 0]) / truth[..., 0]
    assert single["median_relative_error"] == pytest.approx(np.median(direct), rel=1e-12)
    none = brdf_errors(est, truth, counts, min_samples=13)
    assert none["cells"] == 0 and math.isnan(none["median_relative_error"])


def test_angle_histogram_matches_numpy_percentiles():
    rng = np.random.default_rng(3)
    e = np.abs(rng.normal(0, 2.0, 200_001))
    h = AngleHistogram()
    for part in np.array_split(e, 7):
        h.add(part)
    h.add(np.array([np.nan]))
    s, ref = h.summary(), summary_deg(e)
    assert s["count"] == ref["count"] == e.size
    assert s["median_deg"] == pytest.approx(ref["median_deg"], abs=1e-3)
    assert s["p95_deg"] == pytest.approx(ref["p95_deg"], abs=1e-3)
    other = AngleHistogram()
    other.add(e[:10])
    other.merge(h)
    assert other.summary()["count"] == e.size + 10
    assert math.isnan(AngleHistogram().summary()["median_deg"])


def test_paired_mean_leaves_out_the_samples_without_truth():
    """The measured mean that pairs with the true BRDF: all samples minus those of untrue_acc."""
    from types import SimpleNamespace

    from spectral_brdf.core.binning import BinGrid, BrdfAccumulator
    from spectral_brdf.core.truth import paired_mean

    grid = BinGrid((0.0, 40.0, 80.0), 2, 2)
    rng = np.random.default_rng(3)
    cells = rng.integers(0, grid.n_cells, 200)
    values = rng.uniform(0.05, 0.5, (200, 3))
    untrue = rng.random(200) < 0.3
    acc, no_truth = BrdfAccumulator(grid, 3), BrdfAccumulator(grid, 3)
    acc.add(cells, values)
    no_truth.add(cells[untrue], values[untrue])
    got = paired_mean(SimpleNamespace(acc=acc, untrue_acc=no_truth))
    want = BrdfAccumulator(grid, 3)
    want.add(cells[~untrue], values[~untrue])
    np.testing.assert_allclose(got, want.mean(), rtol=1e-12, equal_nan=True)
