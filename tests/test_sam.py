# SPDX-License-Identifier: GPL-3.0-or-later
"""Spectral Angle Mapper: angles, streamed classification, references, clustering (core/sam.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import spectral
import spectral.io.envi as spy_envi

from spectral_brdf.core.bands import band_subset, resample_spectrum
from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io.cube import ArrayCube, open_cube
from spectral_brdf.core.io.envi import write_envi
from spectral_brdf.core.sam import (SamResult, classify, propose_materials,
                                    reference_from_pixels, spectral_angles)


class TrackingCube(ArrayCube):
    """The project's in-memory cube, recording the row range of every read."""

    def __init__(self, array, **kwargs):
        super().__init__(np.asarray(array, dtype=np.float32), **kwargs)
        self.reads = []

    def _raw_rows(self, row0, row1, sel, idx):
        self.reads.append((row0, row1))
        return super()._raw_rows(row0, row1, sel, idx)


def _at_angle(ref_unit, perp_unit, angle_rad, scale):
    return scale * (math.cos(angle_rad) * ref_unit + math.sin(angle_rad) * perp_unit)


@pytest.fixture(scope="module")
def gamsberg(shared_data):
    """The real Gamsberg cube (25 x 10 x 189, reflectance x 10000) and the field library
    resampled onto its bands with its FWHM, both read by Spectral Python (peer reader)."""
    folder = shared_data / "gamsberg-envi-cube-and-speclib"
    img = spy_envi.open(str(folder / "cubus_gamsberg_subset.hdr"),
                        str(folder / "cubus_gamsberg_subset"))
    cube = np.asarray(img.load(), dtype=np.float32)
    lib = spy_envi.open(str(folder / "gamsberg_field_library.hdr"),
                        str(folder / "gamsberg_field_library"))
    refs = resample_spectrum(lib.bands.centers, lib.spectra, img.bands.centers,
                             img.bands.bandwidths, source=str(folder))
    return cube, np.asarray(img.bands.centers), refs, list(lib.names)


# ---------------------------------------------------------------- spectral_angles

def test_known_angles():
    e = np.eye(4)
    pixels = np.array([e[0], e[1], 7.3 * e[0] + 7.3 * e[1], -e[0], 3e-5 * e[0], np.zeros(4),
                       [1.0, np.nan, 0, 0]])
    refs = np.array([e[0], e[0] + e[1]])
    ang = spectral_angles(pixels, refs)
    assert ang.shape == (7, 2) and ang.dtype == np.float64
    np.testing.assert_allclose(ang[:5], [[0, math.pi / 4], [math.pi / 2, math.pi / 4],
                                         [math.pi / 4, 0], [math.pi, 3 * math.pi / 4],
                                         [0, math.pi / 4]], rtol=0, atol=1e-15)
    assert np.isnan(ang[5:]).all()  # zero and NaN pixels have no direction
    # leading axes are kept: (lines, samples, B) -> (lines, samples, M)
    assert spectral_angles(pixels[:4].reshape(2, 2, 4), refs).shape == (2, 2, 2)


def test_small_angles_and_scaled_spectra_are_accurate():
    rng = np.random.default_rng(0)
    r = rng.uniform(0.05, 0.6, 200)
    u = r / np.linalg.norm(r)
    perp = rng.normal(size=200)
    perp -= (perp @ u) * u
    perp /= np.linalg.norm(perp)
    angles = np.array([0.0, 1e-7, 1e-5, 1e-3, 0.01, 0.1, 0.25, 1.0])
    pixels = np.stack([_at_angle(u, perp, a, 0.37) for a in angles])
    got = spectral_angles(pixels, r[None, :] * 12.5)[:, 0]
    # arccos alone would be off by ~1e-8 rad near 0; the chord formula is exact to rounding
    np.testing.assert_allclose(got, angles, rtol=1e-9, atol=1e-15)


def test_spectral_angles_match_spectral_python_on_gamsberg(gamsberg):
    cube, _, lib_refs, _ = gamsberg
    refs = np.vstack([lib_refs, cube[3, 4], 2.0 * cube[10, 7], cube[24, 9]])
    ours = spectral_angles(cube.reshape(-1, cube.shape[2]), refs).reshape(25, 10, -1)
    # Spectral Python in float64 (its own norms of float32 input are float32, which costs it
    # up to 5e-4 rad next to angle 0; we compare where the peer itself is accurate)
    peer = spectral.spectral_angles(cube.astype(np.float64), refs)
    assert ours.shape == peer.shape == (25, 10, 30)
    assert np.abs(ours - peer).max() < 1e-5
    peer32 = spectral.spectral_angles(cube, refs)
    far = peer32 > 0.05
    assert far.mean() > 0.8 and np.abs(ours - peer32)[far].max() < 1e-5
    # a pixel against itself (and doubled) is 0
    assert ours[3, 4, 27] < 1e-12 and ours[10, 7, 28] < 1e-12 and ours[24, 9, 29] < 1e-12
    # real field spectra are 0.05-0.5 rad from these satellite pixels
    assert 0.05 < ours[..., :27].min() and ours[..., :27].max() < 0.6


# ---------------------------------------------------------------- classify

def _synthetic_swath():
    """A 9 x 8 x 50 swath with three materials, known angles, masked and boundary pixels."""
    rng = np.random.default_rng(11)
    q, _ = np.linalg.qr(rng.normal(size=(50, 6)))
    base = np.abs(q[:, :3]).T + 0.2  # three positive, non-parallel spectra
    unit = base / np.linalg.norm(base, axis=1, keepdims=True)
    thresholds = np.array([0.10, 0.15, 0.20])
    lines, samples = 9, 8
    cube = np.zeros((lines, samples, 50))
    labels = np.zeros((lines, samples), dtype=np.uint8)
    angle = np.full((lines, samples), np.nan)
    for r in range(lines):
        for c in range(samples):
            m = (r + c) % 3
            perp = rng.normal(size=50)
            perp -= (perp @ unit[m]) * unit[m]
            perp /= np.linalg.norm(perp)
            if c == 0:  # near-identical spectra (chord formula)
                a = rng.uniform(0.0, 0.004)
            elif c < 4:  # small angles well inside every threshold
                a = rng.uniform(0.0, 0.05)
            elif c == 4:  # just inside this material's threshold
                a = thresholds[m] - 1e-4
            elif c == 5:  # just outside
                a = thresholds[m] + 1e-4
            else:
                a = 0.02
            cube[r, c] = _at_angle(unit[m], perp, a, rng.uniform(0.1, 3.0))
            angle[r, c] = a
            labels[r, c] = m + 1 if c != 5 else 0
    # masked: all-NaN, one NaN band, all zero
    cube[0, 6] = np.nan
    cube[2, 7, 13] = np.nan
    cube[5, 6] = 0.0
    for r, c in [(0, 6), (2, 7), (5, 6)]:
        labels[r, c] = 0
        angle[r, c] = np.nan
    return cube.astype(np.float32), base * 0.8, thresholds, labels, angle


def test_classify_synthetic_known_labels():
    data, refs, thresholds, labels, angle = _synthetic_swath()
    cube = TrackingCube(data)
    res = classify(cube, refs, thresholds, rows_per_chunk=4, source="survey.toml")
    assert isinstance(res, SamResult)
    assert res.labels.dtype == np.uint8 and res.labels.shape == (9, 8)
    assert res.best_angle_rad.dtype == np.float32
    np.testing.assert_array_equal(res.labels, labels)
    assert res.n_masked == 3
    np.testing.assert_array_equal(res.counts, np.bincount(labels.ravel(), minlength=4)[1:])
    assert res.n_unlabelled == 9  # the c == 5 column, just outside the thresholds
    assert int(res.counts.sum()) + res.n_masked + res.n_unlabelled == 72
    np.testing.assert_array_equal(np.isnan(res.best_angle_rad), np.isnan(angle))
    ok = ~np.isnan(angle)
    # float32 cosines: error below 8e-7 / angle above 0.005 rad, chord formula below
    err = np.abs(res.best_angle_rad[ok] - angle[ok])
    assert (err <= 1e-6 / np.maximum(angle[ok], 0.005) + 2e-7).all()
    assert (angle[ok] < 0.005).sum() >= 9 and err[angle[ok] < 0.005].max() < 2e-7
    np.testing.assert_array_equal(res.thresholds_rad, thresholds)
    # streamed: never more than 4 rows read at once
    assert max(r1 - r0 for r0, r1 in cube.reads) == 4


def test_classify_threshold_boundary_and_ties():
    e = np.eye(3, dtype=np.float64)
    thr = 0.2
    refs = np.array([e[0], e[0]])  # duplicate references: the tie goes to the first
    pix = np.array([[_at_angle(e[0], e[1], thr + 1e-5, 1.0), _at_angle(e[0], e[1], thr - 1e-5, 2.0),
                     _at_angle(e[0], e[2], 0.3, 1.0)]])
    res = classify(ArrayCube(pix), refs, [thr, 0.5])
    # the tie goes to material 1 (lowest index) even though material 2 has the looser
    # threshold: a pixel beyond its nearest material's threshold is not handed to another
    assert res.labels.tolist() == [[0, 1, 0]]
    assert res.counts.tolist() == [1, 0] and res.n_unlabelled == 2
    # an angle equal to the threshold is a match (exact case: orthogonal at pi/2)
    res = classify(ArrayCube(np.array([[e[1], e[1] - 1e-3 * e[0]]])), [e[0]], math.pi / 2)
    assert res.labels.tolist() == [[1, 0]]
    assert res.best_angle_rad[0, 0] == np.float32(math.pi / 2)


def _mixed_swath(lines=23, samples=17, nb=60, seed=2):
    rng = np.random.default_rng(seed)
    refs = rng.uniform(0.05, 0.6, (7, nb))
    mix = rng.dirichlet(np.full(7, 0.3), size=(lines, samples))
    data = (mix @ refs) * rng.uniform(0.3, 1.5, (lines, samples, 1))
    data += rng.normal(0, 0.01, data.shape)
    return data, refs


def _peer_labels(data, refs, thr):
    """Nearest-then-threshold SAM labels from Spectral Python's angles (float64)."""
    with np.errstate(invalid="ignore", divide="ignore"):  # its NaN / zero pixels
        peer = spectral.spectral_angles(data.astype(np.float64), refs)
    invalid = np.isnan(peer).any(axis=2)
    peer = np.where(np.isnan(peer), np.inf, peer)
    best = peer.min(axis=2)
    labels = np.where(best <= thr[peer.argmin(axis=2)], peer.argmin(axis=2) + 1, 0)
    labels[invalid] = 0
    return labels, np.where(invalid, np.nan, best)


@pytest.mark.parametrize("interleave", ["memory", "bsq", "bil", "bip"])
def test_classify_is_independent_of_chunk_size_and_layout(interleave, tmp_path):
    data, refs = _mixed_swath()
    data[4, 5] = np.nan
    data[9, :3] = 0.0
    data = data.astype(np.float32)
    if interleave == "memory":
        cube = ArrayCube(data)
    else:  # real ENVI files: blocks come as views in the file's memory order
        cube = open_cube(write_envi(tmp_path / f"swath_{interleave}.hdr", data,
                                    interleave=interleave))
    bands = np.arange(2, 58)
    thr = np.linspace(0.15, 0.3, 7)
    want, best = _peer_labels(data[:, :, bands], refs[:, bands], thr)
    first = None
    for rows in (1, 2, 5, 7, 22, 23, 100, None):
        res = classify(cube, refs[:, bands], thr, bands=bands, rows_per_chunk=rows)
        np.testing.assert_array_equal(res.labels, want)
        assert res.n_masked == 4 and 150 < res.counts.sum() < 23 * 17 - 4
        if first is None:
            first = res
            valid = np.isfinite(best)
            np.testing.assert_array_equal(np.isnan(res.best_angle_rad), ~valid)
            np.testing.assert_allclose(res.best_angle_rad[valid], best[valid], rtol=0, atol=1e-5)
        # Labels and counts are identical; the float32 angles agree to float32 rounding only:
        # BLAS picks its sgemm kernel (and so the order of the sums) from the block's shape,
        # which the chunk size sets (2.4e-6 rad apart on some CPUs).
        np.testing.assert_array_equal(np.isnan(res.best_angle_rad),
                                      np.isnan(first.best_angle_rad))
        np.testing.assert_allclose(res.best_angle_rad, first.best_angle_rad, rtol=0, atol=1e-5)
        np.testing.assert_array_equal(res.counts, first.counts)


def test_classify_uint16_file_with_scale_and_ignore_value(tmp_path):
    """A BIL uint16 swath as a sensor writes it: reflectance x 10000, 65535 = no data."""
    data, refs = _mixed_swath(lines=31, samples=40, nb=50, seed=6)
    data = np.clip(data, 0, 1)
    data[3, :7] = np.nan  # written as the ignore value
    data[20, 20] = 0.0
    hdr = write_envi(tmp_path / "swath.hdr", data, interleave="bil", dtype=np.uint16,
                     reflectance_scale_factor=10000.0, data_ignore_value=65535,
                     wavelengths_nm=np.linspace(440, 900, 50), physical=True)
    cube = open_cube(hdr)
    thr = np.linspace(0.08, 0.2, 7)
    res = classify(cube, refs, thr, rows_per_chunk=6)
    quantised = cube.read_rows(0, cube.lines)  # what the sensor file holds
    want, best = _peer_labels(quantised, refs, thr)
    np.testing.assert_array_equal(res.labels, want)
    assert res.n_masked == 8
    np.testing.assert_array_equal(res.counts, np.bincount(want.ravel(), minlength=8)[1:])


def test_classify_gamsberg_file_matches_spectral_python(gamsberg, shared_data):
    """The real ENVI file through open_cube against Spectral Python on its own reading."""
    cube_array, wl, lib_refs, names = gamsberg
    cube = open_cube(shared_data / "gamsberg-envi-cube-and-speclib" / "cubus_gamsberg_subset.hdr")
    bands = band_subset(cube.wavelengths_nm, (440.0, 2300.0), cube.bad_bands)
    assert bands.size == 184
    pixels = cube_array[:, :, bands]

    # (a) the 27 resampled field spectra, 0.26-0.29 rad from every pixel of this scene
    refs = lib_refs[:, bands]
    progress = []
    res = classify(cube, refs, 0.265, bands=bands, rows_per_chunk=7,
                   progress=lambda done, total: progress.append((done, total)))
    assert progress == [(7, 25), (14, 25), (21, 25), (25, 25)]
    want, best = _peer_labels(pixels, refs, np.full(27, 0.265))
    assert np.abs(best - 0.265).min() > 5e-5  # no pixel closer to the threshold than our error
    np.testing.assert_array_equal(res.labels, want)
    assert np.abs(res.best_angle_rad - best).max() < 1e-5
    assert res.n_masked == 0 and res.counts.sum() == 20 and res.n_unlabelled == 230
    assert res.counts[names.index("13_03_12_2_N2_qz_magnetite")] == 20

    # (b) references picked in the swath (3 x 3-pixel disks), small angles
    spots = [(3, 3), (12, 6), (21, 2)]
    refs = np.stack([reference_from_pixels(cube, r, c, 1, bands) for r, c in spots])
    for (r, c), ref in zip(spots, refs):
        disk = pixels[[r, r - 1, r + 1, r, r], [c, c, c, c - 1, c + 1]].astype(np.float64)
        np.testing.assert_allclose(ref, disk.mean(axis=0), rtol=1e-6)
    res = classify(cube, refs, 0.0224, bands=bands, rows_per_chunk=4)
    want, best = _peer_labels(pixels, refs, np.full(3, 0.0224))
    assert np.abs(best - 0.0224).min() > 1e-4
    np.testing.assert_array_equal(res.labels, want)
    err = np.abs(res.best_angle_rad - best)
    assert (err <= 1e-6 / np.maximum(best, 0.005) + 2e-7).all() and err.max() < 2e-4
    assert res.counts.tolist() == np.bincount(want.ravel(), minlength=4)[1:].tolist()
    assert res.counts.sum() == 210
    # a pixel as its own reference reads ~0 (chord formula), not the ~5e-4 of float32 arccos
    own = reference_from_pixels(cube, 12, 6, 0, bands)
    res = classify(cube, own[None, :], 0.05, bands=bands)
    assert res.best_angle_rad[12, 6] < 2e-7 and res.labels[12, 6] == 1


@pytest.mark.parametrize("thresholds, message", [
    ([0.1, 0.0], "SAM threshold of metal roof is 0 rad; it must be in (0, pi/2]"),
    ([-0.1, 0.1], "SAM threshold of granite is -0.1 rad"),
    ([0.1, 1.6], "is 1.6 rad; it must be in (0, pi/2] (radians, not degrees?)"),
    ([12.0, 0.1], "(radians, not degrees?)"),
    ([0.1, float("nan")], "metal roof is nan rad"),
    ([0.1, 0.1, 0.1], "3 SAM thresholds for 2 reference spectra"),
    ("wide", "must be numbers in radians"),
])
def test_bad_thresholds_raise_input_error(thresholds, message):
    cube = ArrayCube(np.ones((2, 2, 3)))
    with pytest.raises(InputError) as err:
        classify(cube, np.eye(3)[:2], thresholds, source="survey.toml",
                 material_names=["granite", "metal roof"])
    assert str(err.value).startswith("survey.toml: ") and message in str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("refs, bands, message", [
    (np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]), None, "reference spectrum of material 2 is all zeros"),
    (np.array([[1.0, np.nan, 0.0]]), None, "reference spectrum of material 1 contains NaN"),
    (np.eye(3)[:1], [0, 1], "reference spectra have 3 bands but 2 bands of the cube are selected"),
    (np.eye(3)[:1, :2], [0, 3], "band index 3 is outside 0..2"),
])
def test_bad_references_raise_input_error(refs, bands, message):
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        classify(ArrayCube(np.ones((2, 2, 3))), refs, 0.1, bands=bands)
    assert classify(ArrayCube(np.ones((2, 2, 3))), np.ones((1, 3)), math.pi / 2).counts[0] == 4


# ---------------------------------------------------------------- reference_from_pixels

def test_reference_from_pixels_disk_mean_and_masking():
    rng = np.random.default_rng(4)
    data = rng.uniform(0.1, 0.9, (6, 7, 5)).astype(np.float32)
    cube = ArrayCube(data)
    np.testing.assert_allclose(reference_from_pixels(cube, 2, 3, 0), data[2, 3], rtol=1e-7)
    plus = data[[2, 1, 3, 2, 2], [3, 3, 3, 2, 4]].astype(np.float64).mean(axis=0)
    np.testing.assert_allclose(reference_from_pixels(cube, 2, 3, 1), plus, rtol=1e-12)
    np.testing.assert_allclose(reference_from_pixels(cube, 2, 3, 1.5),
                               data[1:4, 2:5].reshape(-1, 5).astype(np.float64).mean(0), rtol=1e-12)
    assert reference_from_pixels(cube, 2, 3, 2).shape == (5,)
    # clipped at the corner: (0,0), (1,0), (0,1)
    np.testing.assert_allclose(reference_from_pixels(cube, 0, 0, 1),
                               data[[0, 1, 0], [0, 0, 1]].astype(np.float64).mean(0), rtol=1e-12)
    # band subset
    np.testing.assert_allclose(reference_from_pixels(cube, 2, 3, 0, bands=[4, 1]),
                               data[2, 3, [4, 1]], rtol=1e-7)
    # masked pixels are left out of the mean
    data[1, 3] = np.nan
    data[3, 3] = 0.0
    data[2, 2, 0] = np.nan
    np.testing.assert_allclose(reference_from_pixels(ArrayCube(data), 2, 3, 1),
                               data[[2, 2], [3, 4]].astype(np.float64).mean(0), rtol=1e-12)


@pytest.mark.parametrize("row, col, radius, message", [
    (6, 0, 1, "reference pixel (row 6, col 0) lies outside the swath of 6 rows x 7 columns"),
    (0, -1, 1, "(row 0, col -1) lies outside"),
    (2, 2, -1, "radius_px must be >= 0"),
    (4, 4, 1, "every pixel within 1 px of (row 4, col 4) is masked"),
])
def test_reference_from_pixels_errors(row, col, radius, message):
    data = np.ones((6, 7, 5), dtype=np.float32)
    data[3:6, 3:6] = np.nan
    with pytest.raises(InputError) as err:
        reference_from_pixels(ArrayCube(data), row, col, radius, source="survey.toml [material roof]")
    assert str(err.value).startswith("survey.toml [material roof]: ") and message in str(err.value)


# ---------------------------------------------------------------- propose_materials

@pytest.fixture(scope="module")
def berlin_three(shared_data):
    folder = shared_data / "berlin-urban-speclib"
    lib = spy_envi.open(str(folder / "library_berlin.hdr"), str(folder / "library_berlin.sli"))
    names = list(lib.names)
    dst = np.linspace(440.0, 900.0, 200)
    picked = [names.index(n) for n in ("red clay tile 1", "grass (intensively manicured) 1",
                                       "asphalt 1")]
    spectra = resample_spectrum(np.asarray(lib.bands.centers) * 1000.0,
                                np.asarray(lib.spectra)[picked] / 10000.0, dst, 6.0)
    return spectra


def test_propose_materials_recovers_three_planted_spectra(berlin_three):
    planted = berlin_three
    rng = np.random.default_rng(8)
    lines, samples = 60, 50
    truth = rng.choice(3, size=(lines, samples), p=[0.5, 0.3, 0.2])
    brightness = rng.uniform(0.4, 1.3, (lines, samples, 1))  # illumination / slope
    data = planted[truth] * brightness * (1 + rng.normal(0, 0.02, (lines, samples, 200)))
    data[0, :10] = np.nan
    data[1, :5] = 0.0
    cube = ArrayCube(data)
    found = propose_materials(cube, n_max=8, angle_rad=0.1, sample=2000, seed=1)
    assert len(found) == 3
    sizes = [c.n_pixels for c in found]
    assert sizes == sorted(sizes, reverse=True)
    ang = spectral_angles(np.stack([c.mean_spectrum for c in found]), planted)
    order = np.argmin(ang, axis=1)
    assert sorted(order.tolist()) == [0, 1, 2]
    assert order.tolist() == [0, 1, 2]  # largest cluster is the 50 % material, etc.
    assert ang[np.arange(3), order].max() < 0.005
    for cand, truth_fraction in zip(found, (0.5, 0.3, 0.2)):
        assert abs(cand.fraction - truth_fraction) < 0.04  # 2000-pixel sample
        assert truth[cand.row, cand.col] == order[found.index(cand)]
        assert 0.0 < cand.spread_rad < cand.p95_angle_rad < 0.06
        assert cand.direction.shape == (200,)
    assert sum(c.n_pixels for c in found) <= 2000 - 0  # masked samples are dropped
    # the proposal feeds straight into classify with its suggested thresholds
    res = classify(cube, np.stack([c.mean_spectrum for c in found]),
                   [c.p95_angle_rad * 1.5 for c in found])
    agree = (res.labels - 1 == np.array(order)[truth]) | (res.labels == 0)
    assert agree.all() and res.n_masked == 15 and (res.labels > 0).mean() > 0.9


def test_propose_materials_is_seeded_and_validates():
    rng = np.random.default_rng(1)
    data = rng.uniform(0.1, 0.5, (10, 10, 8))
    a = propose_materials(ArrayCube(data), n_max=4, angle_rad=0.05, sample=50, seed=3)
    b = propose_materials(ArrayCube(data), n_max=4, angle_rad=0.05, sample=50, seed=3)
    assert [c.n_pixels for c in a] == [c.n_pixels for c in b]
    assert all(np.array_equal(x.mean_spectrum, y.mean_spectrum) for x, y in zip(a, b))
    assert 1 <= len(a) <= 4
    with pytest.raises(InputError, match="merge angle is 2 rad"):
        propose_materials(ArrayCube(data), angle_rad=2.0, source="swath.hdr")
    with pytest.raises(InputError, match="every sampled pixel is masked"):
        propose_materials(ArrayCube(np.zeros((3, 3, 4))), source="swath.hdr")


def test_a_proposed_materials_threshold_is_1_5_times_its_p95_angle_clipped():
    from spectral_brdf.core.sam import MaterialCandidate, candidate_threshold_rad

    def cand(p95):
        return MaterialCandidate(np.ones(3), 10, 0.5, 0, 0, p95 / 2, p95, np.ones(3) / 3 ** 0.5)

    assert candidate_threshold_rad(cand(0.04)) == pytest.approx(0.06, rel=1e-15)
    assert candidate_threshold_rad(cand(0.0)) == 1e-3
    assert candidate_threshold_rad(cand(2.0)) == math.pi / 2
