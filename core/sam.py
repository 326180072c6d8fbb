# SPDX-License-Identifier: GPL-3.0-or-later
"""Spectral Angle Mapper (Kruse et al. 1993): material segmentation of hyperspectral swaths.

The paper (Jurado et al. 2021, Sect. 4) segments each material with SAM against one reference
spectrum and a threshold of 0.1-0.25 rad. The spectral angle between a pixel ``p`` and a
reference ``r`` is ``arccos(p . r / (|p| |r|))``; it ignores a pixel's brightness, so the
same material in sun and at a different slope keeps the same angle.

Classification rule (:func:`classify`), the usual SAM convention (as in ENVI's SAM
classifier): every valid pixel goes to the material of *smallest* angle; it keeps that label
only if the angle is within *that material's* threshold, otherwise it is 0 (none). A pixel is
never handed to a farther material whose threshold happens to be looser.

* Ties: equal cosines go to the lowest material index; an angle equal to the threshold is a
  match (``angle <= threshold``, both as float32, like the output raster).
* Masked pixels: a pixel with NaN in any selected band (the cube's ``data ignore value``) or
  all zeros has no direction; it gets label 0 and NaN angle and is counted in ``n_masked``.
* Precision: per chunk the cosines are float32 BLAS products (relative error up to ~8e-7
  measured for 200 bands), compared in float32. Away from 0 the angle error is about
  ``8e-7 / angle`` (1e-5 rad at 0.08 rad, so labels differ from a float64 SAM only for
  pixels that close to a threshold). ``arccos`` is ill-conditioned next to 0 (a 1e-7 error
  in the cosine is 5e-4 rad at angle 0), so pixels within 0.005 rad of their material get
  their angle from the chord, ``2 asin(|p/|p| - r/|r|| / 2)``, accurate to ~1e-7 rad: the
  best-angle raster is within 2e-4 rad everywhere, and a pixel against itself reads ~0.
  (:func:`spectral_angles` is float64 throughout for exact work.)

See docs/SEGMENTATION.md for the automatic mode and the measured speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .clustering import spherical_kmeans
from .errors import InputError

#: Cosines above which arccos loses precision and the chord formula is used instead: float64
#: (spectral_angles) below 0.0141 rad, float32 (classify) below 0.005 rad. The float32
#: chord needs the pixel again (a gather), so its zone is kept to near-identical spectra.
_NEAR_PARALLEL_COS = 0.9999
_NEAR_PARALLEL_COS32 = np.float32(math.cos(0.005))
#: Default streaming chunk: about this many bytes of float32 per chunk (cache friendly).
_CHUNK_BYTES = 4 * 1024 * 1024
_ANGLE_BLOCK = 32768  # pixels per float64 block in spectral_angles


def _chord_angles(unit_a: np.ndarray, unit_b: np.ndarray) -> np.ndarray:
    """Angles between pairs of unit vectors, accurate near 0 (float64)."""
    chord = np.linalg.norm(unit_a - unit_b, axis=-1)
    return 2.0 * np.arcsin(np.minimum(chord * 0.5, 1.0))


def spectral_angles(pixels, refs) -> np.ndarray:
    """Spectral angles between every pixel and every reference, in radians.

    Parameters
    ----------
    pixels : array_like, shape (N, B) (or (..., B))
    refs : array_like, shape (M, B)

    Returns
    -------
    numpy.ndarray of float64, shape (N, M) (or (..., M))
        Angles in [0, pi]. Rows of pixels (columns of references) that are all zero or
        contain NaN are NaN. Computed in float64; pairs closer than 0.0141 rad use the chord
        formula, so parallel and scaled spectra give ~1e-16 rather than arccos's ~1e-8.
    """
    pix = np.asarray(pixels)
    ref = np.asarray(refs, dtype=np.float64)
    if ref.ndim != 2 or pix.shape[-1] != ref.shape[1]:
        raise ValueError(f"pixels {pix.shape} and references {ref.shape} must share the band axis")
    lead = pix.shape[:-1]
    pix = pix.reshape(-1, pix.shape[-1])
    with np.errstate(invalid="ignore", divide="ignore"):
        ref_norm = np.linalg.norm(ref, axis=1)
        ref_unit = ref / ref_norm[:, None]
    ref_bad = ~(ref_norm > 0) | ~np.isfinite(ref_norm)
    out = np.empty((pix.shape[0], ref.shape[0]))
    for start in range(0, pix.shape[0], _ANGLE_BLOCK):
        p = pix[start:start + _ANGLE_BLOCK].astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            p_norm = np.linalg.norm(p, axis=1)
            p_unit = p / p_norm[:, None]
        cos = p_unit @ ref_unit.T
        ang = np.arccos(np.clip(cos, -1.0, 1.0))
        ii, jj = np.nonzero(cos > _NEAR_PARALLEL_COS)
        if ii.size:
            ang[ii, jj] = _chord_angles(p_unit[ii], ref_unit[jj])
        ang[~(p_norm > 0) | ~np.isfinite(p_norm)] = np.nan
        ang[:, ref_bad] = np.nan
        out[start:start + _ANGLE_BLOCK] = ang
    return out.reshape(*lead, ref.shape[0])


@dataclass(frozen=True, eq=False)
class SamResult:
    """Result of :func:`classify` over one swath.

    Attributes
    ----------
    labels : uint8 (lines, samples)
        0 = none (or masked), ``i + 1`` = material ``i``.
    best_angle_rad : float32 (lines, samples)
        Angle to the nearest reference, whether or not it passed its threshold; NaN where
        masked.
    counts : int64 (M,)
        Pixels labelled with each material.
    n_masked : int
        Pixels with NaN in a selected band or all zeros.
    thresholds_rad : float64 (M,)
        The thresholds used.
    n_unlabelled : int
        Valid pixels whose nearest material was beyond its threshold.
    """

    labels: np.ndarray
    best_angle_rad: np.ndarray
    counts: np.ndarray
    n_masked: int
    thresholds_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    n_unlabelled: int = 0


def _names(material_names, m):
    if material_names is None:
        return [f"material {i + 1}" for i in range(m)]
    return [str(n) for n in material_names]


def check_thresholds(thresholds_rad, m: int, *, source=None, material_names=None) -> np.ndarray:
    """Validate SAM thresholds: one per material (or one for all), each in (0, pi/2] rad.

    Raises
    ------
    InputError
        Naming ``source`` and the material, for a threshold that is not a number in
        (0, pi/2].
    """
    names = _names(material_names, m)
    try:
        thr = np.array(thresholds_rad, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(source, f"SAM thresholds must be numbers in radians, "
                                 f"got {thresholds_rad!r}") from None
    if thr.ndim == 0:
        thr = np.full(m, float(thr))
    if thr.shape != (m,):
        raise InputError(source, f"{thr.size} SAM thresholds for {m} reference spectra")
    for name, t in zip(names, thr):
        if not (math.isfinite(t) and 0.0 < t <= math.pi / 2):
            hint = " (radians, not degrees?)" if math.isfinite(t) and t > math.pi / 2 else ""
            raise InputError(source, f"SAM threshold of {name} is {t:g} rad; it must be in "
                                     f"(0, pi/2]{hint}")
    return thr


def _unit_references(refs, nb, source, material_names):
    ref = np.array(refs, dtype=np.float64, ndmin=2)
    m = ref.shape[0]
    names = _names(material_names, m)
    if ref.ndim != 2 or ref.shape[1] != nb:
        raise InputError(source, f"reference spectra have {ref.shape[-1]} bands but {nb} "
                                 f"bands of the cube are selected")
    if not 1 <= m <= 255:
        raise InputError(source, f"{m} reference spectra; a uint8 label raster holds 1-255")
    norm = np.linalg.norm(ref, axis=1)
    for name, n, row in zip(names, norm, ref):
        if not np.isfinite(row).all():
            raise InputError(source, f"reference spectrum of {name} contains NaN or infinity")
        if not n > 0:
            raise InputError(source, f"reference spectrum of {name} is all zeros")
    return ref / norm[:, None]


def _band_selection(cube, bands, source):
    if bands is None:
        return None, int(cube.bands)
    idx = np.asarray(bands)
    if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
        raise InputError(source, "band selection must be a non-empty list of band indices")
    outside = idx[(idx < 0) | (idx >= cube.bands)]
    if outside.size:
        raise InputError(source, f"band index {int(outside[0])} is outside 0..{cube.bands - 1} "
                                 f"of {cube.path}")
    return idx, int(idx.size)


def default_rows_per_chunk(samples: int, nb: int) -> int:
    """Rows per chunk so that a float32 chunk is about 4 MiB (stays in cache between passes)."""
    return max(1, _CHUNK_BYTES // max(1, 4 * samples * nb))


def _pad_rows(unit32: np.ndarray, multiple: int = 8) -> np.ndarray:
    """References padded with zero rows to a multiple of 8 (sgemm kernels run faster)."""
    m = unit32.shape[0]
    padded = np.zeros((-(-m // multiple) * multiple, unit32.shape[1]), dtype=np.float32)
    padded[:m] = unit32
    return padded


def _dot_planes(block: np.ndarray, unit32: np.ndarray, padded32: np.ndarray) -> list:
    """``block . unit32[j]`` for every reference j, as M (rows, samples) arrays (views).

    The readers hand out blocks in the memory order of the file (a transposed view of a BIL
    or BSQ memmap slice), so the product is taken in whichever order keeps BLAS on
    contiguous memory instead of copying the block: one BLAS call per chunk (BIP, BSQ) or
    per row (BIL).
    """
    rows, samples, nb = block.shape
    m = unit32.shape[0]
    if block.flags.c_contiguous:  # BIP: (N, nb) @ (nb, 8k)
        dots = block.reshape(-1, nb) @ padded32.T
        return [dots[:, j].reshape(rows, samples) for j in range(m)]
    band_first = block.transpose(2, 0, 1)
    if band_first.flags.c_contiguous:  # BSQ: (M, nb) @ (nb, N)
        dots = unit32 @ band_first.reshape(nb, -1)
        return [dots[j].reshape(rows, samples) for j in range(m)]
    band_middle = block.transpose(0, 2, 1)
    if band_middle.flags.c_contiguous:  # BIL: per row (M, nb) @ (nb, samples)
        dots = np.matmul(unit32, band_middle)
        return [dots[:, j, :] for j in range(m)]
    return _dot_planes(np.ascontiguousarray(block), unit32, padded32)


def _chunk_best(block: np.ndarray, unit32: np.ndarray, padded32: np.ndarray):
    """Nearest reference (uint8), its angle (float32, NaN if masked) and validity per pixel."""
    block = np.asarray(block)  # a plain view (readers may return np.memmap instances)
    planes = _dot_planes(block, unit32, padded32)
    best_dot = planes[0].copy()
    best = np.zeros(best_dot.shape, dtype=np.uint8)
    for j in range(1, len(planes)):  # running maximum over the M references
        better = planes[j] > best_dot  # strict: a tie keeps the lower index
        np.copyto(best, j, where=better)
        np.maximum(best_dot, planes[j], out=best_dot)
    norm2 = np.einsum("ijk,ijk->ij", block, block)
    valid = np.isfinite(norm2) & (norm2 > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        inv_norm = 1.0 / np.sqrt(norm2)
        cos = best_dot * inv_norm
    angle = np.arccos(np.clip(cos, -1.0, 1.0))
    near = valid & (cos > _NEAR_PARALLEL_COS32)
    if near.any():
        # chord |p/|p| - r| in float32: its rounding error is absolute (~1e-7), not 1e-7/angle
        p = block[near]
        p *= inv_norm[near][:, None]
        p -= unit32[best[near]]
        chord = np.sqrt(np.einsum("ij,ij->i", p, p))
        angle[near] = 2.0 * np.arcsin(np.minimum(chord * 0.5, 1.0))
    angle[~valid] = np.nan
    return best, angle, valid


def classify(cube, refs, thresholds_rad, bands=None, rows_per_chunk=None, *,
             source=None, material_names=None, progress=None, transform=None) -> SamResult:
    """Label every pixel of a swath with its SAM material, streaming the cube by row chunks.

    Parameters
    ----------
    cube : SpectralCube
        Anything with ``lines``, ``samples``, ``bands``, ``path`` and
        ``iter_row_chunks(rows_per_chunk, bands=...)`` yielding ``(row0, float32 block
        (rows, samples, nb))``.
    refs : array_like, shape (M, nb) or (nb,)
        Reference spectra on the selected bands (any scale: only their direction matters).
    thresholds_rad : float or array_like (M,)
        Largest angle for a match, per material, in (0, pi/2].
    bands : array_like of int or None
        Band indices to use (see :func:`.bands.band_subset`); None uses every band.
    rows_per_chunk : int or None
        Rows per read; None picks about 4 MiB of float32 per chunk. The result does not
        depend on it.
    source : str, optional
        Survey file or key named in InputErrors (default: the cube's path).
    material_names : sequence of str, optional
        Names used in error messages.
    progress : callable, optional
        Called as ``progress(rows_done, lines)`` after each chunk.
    transform : callable, optional
        ``transform(block) -> block`` applied to every chunk (rows, samples, nb) as read,
        before the angles: e.g. radiance to apparent reflectance
        (:meth:`.radiance.SwathRadiometry.reflectance`), a per-band factor that changes the
        angles. It must keep the shape; the result does not depend on the chunking as long
        as it works pixel by pixel.

    Returns
    -------
    SamResult

    Raises
    ------
    InputError
        A threshold outside (0, pi/2], references that are all zero, contain NaN or do not
        match the selected bands, band indices outside the cube.
    """
    src = source if source is not None else getattr(cube, "path", None)
    band_idx, nb = _band_selection(cube, bands, src)
    classifier = SamClassifier.build(refs, thresholds_rad, nb, source=src,
                                     material_names=material_names)
    m = classifier.n_materials
    lines, samples = int(cube.lines), int(cube.samples)
    if rows_per_chunk is None:
        rows_per_chunk = default_rows_per_chunk(samples, nb)
    labels = np.zeros((lines, samples), dtype=np.uint8)
    best_angle = np.full((lines, samples), np.nan, dtype=np.float32)
    n_masked = 0
    for row0, block in cube.iter_row_chunks(int(rows_per_chunk), bands=band_idx):
        rows = block.shape[0]
        if transform is not None:
            block = transform(block)
        label, angle, valid = classifier.label(block)
        labels[row0:row0 + rows] = label
        best_angle[row0:row0 + rows] = angle
        n_masked += int(valid.size - np.count_nonzero(valid))
        if progress is not None:
            progress(row0 + rows, lines)
    counts = np.bincount(labels.ravel(), minlength=m + 1)[1:].astype(np.int64)
    n_unlabelled = lines * samples - n_masked - int(counts.sum())
    return SamResult(labels=labels, best_angle_rad=best_angle, counts=counts,
                     n_masked=n_masked, thresholds_rad=classifier.thresholds_rad,
                     n_unlabelled=n_unlabelled)


@dataclass(frozen=True, eq=False)
class SamClassifier:
    """The references and thresholds of :func:`classify`, ready to label one block at a time
    (the pipeline's fused read pass labels each chunk it reads for the samples)."""

    unit32: np.ndarray
    padded32: np.ndarray
    thresholds_rad: np.ndarray

    @classmethod
    def build(cls, refs, thresholds_rad, nb: int, *, source=None,
              material_names=None) -> "SamClassifier":
        """Checked unit references on ``nb`` bands (InputError as in :func:`classify`)."""
        unit64 = _unit_references(refs, nb, source, material_names)
        thr = check_thresholds(thresholds_rad, unit64.shape[0], source=source,
                               material_names=material_names)
        unit32 = unit64.astype(np.float32)
        return cls(unit32, _pad_rows(unit32), thr)

    @property
    def n_materials(self) -> int:
        return int(self.unit32.shape[0])

    def label(self, block) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Labels (uint8, 0 = none), nearest angle (float32, NaN masked), validity of a
        (rows, samples, nb) block."""
        best, angle, valid = _chunk_best(block, self.unit32, self.padded32)
        label = best + np.uint8(1)
        # compared with the float32 angle raster; False for NaN (masked)
        label *= angle <= self.thresholds_rad.astype(np.float32)[best]
        return label, angle, valid


def _valid_rows(pixels: np.ndarray) -> np.ndarray:
    norm2 = np.einsum("ij,ij->i", pixels, pixels)
    return (norm2 > 0) & np.isfinite(norm2)


def reference_from_pixels(cube, row, col, radius_px=0.0, bands=None, *, source=None,
                          transform=None) -> np.ndarray:
    """Mean spectrum of the swath pixels within a disk, as a SAM reference.

    The disk holds the pixels whose centres lie within Euclidean distance ``radius_px`` (in
    pixels) of pixel ``(row, col)``: radius 0 is the pixel alone, 1 adds its 4 edge
    neighbours (5 pixels), 1.5 the 8 neighbours (9 pixels), 2 gives 13 pixels. The disk is
    clipped at the swath edges; masked pixels (NaN in a selected band, or all zero) are left
    out of the mean.

    Parameters
    ----------
    cube : SpectralCube
    row, col : int
        0-based pixel (line, sample).
    radius_px : float
        Disk radius in pixels, >= 0.
    bands : array_like of int or None
        Band indices (None: every band).
    source : str, optional
        Survey key named in InputErrors (default: the cube's path).
    transform : callable, optional
        Applied to the pixels' spectra as read (as in :func:`classify`), before the mean.

    Returns
    -------
    numpy.ndarray of float64, shape (nb,)

    Raises
    ------
    InputError
        The pixel lies outside the swath, the radius is negative, or every pixel of the disk
        is masked.
    """
    src = source if source is not None else getattr(cube, "path", None)
    band_idx, nb = _band_selection(cube, bands, src)
    lines, samples = int(cube.lines), int(cube.samples)
    try:
        row, col, radius = int(row), int(col), float(radius_px)
    except (TypeError, ValueError):
        raise InputError(src, f"reference pixel row={row!r}, col={col!r}, radius_px="
                              f"{radius_px!r} must be numbers") from None
    if not (0 <= row < lines and 0 <= col < samples):
        raise InputError(src, f"reference pixel (row {row}, col {col}) lies outside the swath "
                              f"of {lines} rows x {samples} columns")
    if not (math.isfinite(radius) and radius >= 0):
        raise InputError(src, f"reference radius_px must be >= 0, got {radius_px!r}")
    reach = int(math.floor(radius))
    r0, r1 = max(0, row - reach), min(lines, row + reach + 1)
    c0, c1 = max(0, col - reach), min(samples, col + reach + 1)
    block = cube.read_rows(r0, r1, bands=band_idx)[:, c0:c1]
    if transform is not None:
        block = transform(block)
    dr = np.arange(r0, r1)[:, None] - row
    dc = np.arange(c0, c1)[None, :] - col
    pixels = block[dr**2 + dc**2 <= radius**2].astype(np.float64)
    pixels = pixels[_valid_rows(pixels)]
    if pixels.shape[0] == 0:
        raise InputError(src, f"every pixel within {radius:g} px of (row {row}, col {col}) is "
                              f"masked (NaN or all zero)")
    return pixels.mean(axis=0)


@dataclass(frozen=True, eq=False)
class MaterialCandidate:
    """One spectral cluster proposed by :func:`propose_materials`.

    Attributes
    ----------
    mean_spectrum : float64 (nb,)
        Mean of the member pixels' spectra (a SAM reference).
    n_pixels : int
        Member pixels in the sample.
    fraction : float
        ``n_pixels`` over the valid sampled pixels (an estimate of the swath fraction).
    row, col : int
        The member pixel closest in angle to the cluster direction (a representative).
    spread_rad : float
        Median angle of the members to the cluster direction.
    p95_angle_rad : float
        95th percentile of that angle: a starting SAM threshold for the material.
    direction : float64 (nb,)
        Unit cluster direction (normalised sum of the members' unit spectra).
    """

    mean_spectrum: np.ndarray
    n_pixels: int
    fraction: float
    row: int
    col: int
    spread_rad: float
    p95_angle_rad: float
    direction: np.ndarray


#: A proposed material's SAM threshold is this many times its cluster's 95th-percentile angle
CANDIDATE_THRESHOLD_FACTOR = 1.5
#: ... kept within these bounds (radians): a positive threshold, at most a right angle
CANDIDATE_THRESHOLD_RANGE_RAD = (1e-3, math.pi / 2)


def candidate_threshold_rad(candidate: MaterialCandidate) -> float:
    """The SAM threshold (radians) a proposed material starts with.

    ``1.5 x`` the cluster's 95th-percentile angle to its direction: the cluster's own pixels
    pass with a margin (a pixel at the cluster's edge is ~1.5 times farther than most), while
    clusters farther apart than that stay apart; clipped to (1e-3 rad, pi/2).
    """
    lo, hi = CANDIDATE_THRESHOLD_RANGE_RAD
    return float(min(max(CANDIDATE_THRESHOLD_FACTOR * candidate.p95_angle_rad, lo), hi))


def _sample_pixels(cube, band_idx, nb, n_sample, rng, rows_per_chunk, transform=None):
    lines, samples = int(cube.lines), int(cube.samples)
    total = lines * samples
    flat = np.sort(rng.choice(total, size=min(int(n_sample), total), replace=False))
    rows, cols = np.divmod(flat, samples)
    out = np.empty((flat.size, nb), dtype=np.float64)
    if rows_per_chunk is None:
        rows_per_chunk = default_rows_per_chunk(samples, nb)
    for row0, block in cube.iter_row_chunks(int(rows_per_chunk), bands=band_idx):
        lo, hi = np.searchsorted(rows, [row0, row0 + block.shape[0]])
        if hi > lo:
            picked = block[rows[lo:hi] - row0, cols[lo:hi]]
            out[lo:hi] = picked if transform is None else transform(picked)
    return out, rows, cols


def propose_materials(cube, bands=None, n_max: int = 8, angle_rad: float = 0.1,
                      sample: int = 20000, *, seed: int = 0, rows_per_chunk=None,
                      max_iter: int = 100, source=None, transform=None) -> list[MaterialCandidate]:
    """Propose candidate materials by clustering the swath's spectra in angle space.

    A random subsample of ``sample`` pixels (seeded, drawn without replacement and read in
    one streamed pass) is unit-normalised, masked pixels dropped, and clustered with
    spherical k-means (k-means++ seeding, ``k = n_max``); clusters whose directions are
    closer than ``angle_rad`` are merged until every pair is at least ``angle_rad`` apart
    (see :mod:`.clustering`).

    Parameters
    ----------
    cube : SpectralCube
    bands : array_like of int or None
        Band indices (None: every band).
    n_max : int
        Most clusters returned.
    angle_rad : float
        Merge angle, in (0, pi/2]; about the SAM threshold one means to use.
    sample : int
        Pixels sampled (all pixels if the swath is smaller).
    seed : int
        Seed of the sampling and of k-means++.
    rows_per_chunk : int or None
        Streaming chunk (see :func:`classify`).
    max_iter : int
        Lloyd rounds per restart.
    source : str, optional
        Named in InputErrors (default: the cube's path).
    transform : callable, optional
        Applied to the sampled spectra as read (as in :func:`classify`), e.g. radiance to
        apparent reflectance.

    Returns
    -------
    list of MaterialCandidate
        Sorted by ``n_pixels``, largest first.

    Raises
    ------
    InputError
        Bad ``n_max``/``sample``/``angle_rad``, or every sampled pixel is masked.
    """
    src = source if source is not None else getattr(cube, "path", None)
    band_idx, nb = _band_selection(cube, bands, src)
    if int(n_max) < 1 or int(sample) < 1:
        raise InputError(src, f"n_max ({n_max}) and sample ({sample}) must be at least 1")
    check_thresholds(angle_rad, 1, source=src, material_names=["the merge angle"])
    rng = np.random.default_rng(seed)
    pixels, rows, cols = _sample_pixels(cube, band_idx, nb, sample, rng, rows_per_chunk,
                                        transform)
    keep = _valid_rows(pixels)
    pixels, rows, cols = pixels[keep], rows[keep], cols[keep]
    if pixels.shape[0] == 0:
        raise InputError(src, "every sampled pixel is masked (NaN or all zero)")
    unit = pixels / np.linalg.norm(pixels, axis=1, keepdims=True)
    centroids, assign = spherical_kmeans(unit, int(n_max), float(angle_rad), rng, max_iter)
    out = []
    for j in range(centroids.shape[0]):
        members = np.flatnonzero(assign == j)
        ang = _chord_angles(unit[members], centroids[j])
        rep = members[np.argmin(ang)]
        out.append(MaterialCandidate(
            mean_spectrum=pixels[members].mean(axis=0), n_pixels=int(members.size),
            fraction=members.size / pixels.shape[0], row=int(rows[rep]), col=int(cols[rep]),
            spread_rad=float(np.median(ang)), p95_angle_rad=float(np.percentile(ang, 95)),
            direction=centroids[j]))
    out.sort(key=lambda c: -c.n_pixels)
    return out
