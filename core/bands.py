# SPDX-License-Identifier: GPL-3.0-or-later
"""Band handling: choosing the sensor bands to work with and resampling spectra onto them.

Two functions, both pure numpy over arrays:

* :func:`band_subset` turns a wavelength range and a bad-band list into the index array of the
  bands to read (the paper keeps 200 of the sensor's 270 bands, 440-900 nm).
* :func:`resample_spectrum` brings library spectra (field or laboratory spectra, other sensors)
  onto the sensor's bands, so that they can be SAM references.

Resampling rule
---------------
The source spectrum is taken as the piecewise-linear curve through its samples (sorted by
wavelength; irregular spacing and gaps such as removed water-vapour bands are allowed).

* With a destination FWHM, each destination band is the mean of that curve weighted by a
  Gaussian spectral response function (SRF) centred on the band, ``sigma = FWHM / (2 sqrt(2
  ln 2))``. The integral of the piecewise-linear curve against the Gaussian is done in closed
  form segment by segment (erf and exp terms), so the result is exact for the piecewise-linear
  curve whatever the source spacing: a linear spectrum stays exactly linear under the symmetric
  SRF, and a source far coarser than the SRF degrades gracefully towards linear interpolation.
* Without a FWHM, destination values are the linear interpolation of the source.

Outside the source range the nearest source value is *held* (constant continuation, also for
the part of an SRF tail that sticks out). Holding is preferred over linear extrapolation
because the outermost samples of field spectra are the noisiest (detector edges), and a
slope fitted to them can run far outside 0-1. A destination band centre may lie at most
``max_extrapolation_nm`` (default 25 nm) outside the source range; beyond that the request
is an :class:`~.errors.InputError`, e.g. a library starting at 460 nm can feed a sensor
starting at 440 nm but not one starting at 418 nm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy.special import erf

from .errors import InputError

if TYPE_CHECKING:
    from .io.survey import Survey

#: Largest distance (nm) a destination band centre may lie outside the source range.
DEFAULT_MAX_EXTRAPOLATION_NM = 25.0

_SIGMA_PER_FWHM = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))
# The Gaussian SRF is integrated over centre +- this many sigma (the rest is < 1e-15).
_SRF_HALF_WIDTH_SIGMA = 8.5


def band_subset(wavelengths_nm, range_nm=None, bad_bands=None, *, source=None) -> np.ndarray:
    """Indices of the bands inside a wavelength range that are not bad.

    Parameters
    ----------
    wavelengths_nm : array_like, shape (B,)
        Band centres of the sensor in nm (``SpectralCube.wavelengths_nm``). May be None only
        when ``range_nm`` is None (then every band is a candidate).
    range_nm : (float, float) or None
        Inclusive ``(low, high)`` in nm; None keeps every band. A range that only partly
        overlaps the sensor keeps the bands inside it.
    bad_bands : array_like or None
        Either a boolean mask of shape (B,) with True = bad (``SpectralCube.bad_bands``), or
        integer 0-based indices of bands to drop (the survey's ``bad_bands`` list). An empty
        list drops nothing.
    source : str, optional
        The file or survey key named in an :class:`~.errors.InputError`.

    Returns
    -------
    numpy.ndarray of intp
        Ascending band indices.

    Raises
    ------
    InputError
        If the range is malformed, lies entirely outside the sensor's wavelengths, or nothing
        is left after removing the bad bands; if a bad-band index is out of range.
    """
    if wavelengths_nm is None:
        if range_nm is not None:
            raise InputError(source, "a wavelength range was given but the cube has no "
                                     "wavelength metadata")
        raise InputError(source, "the cube has no wavelength metadata, so its number of "
                                 "bands is unknown to band_subset")
    wl = np.asarray(wavelengths_nm, dtype=np.float64)
    if wl.ndim != 1 or wl.size == 0:
        raise InputError(source, f"wavelengths must be a non-empty 1-D list, got shape {wl.shape}")
    keep = np.ones(wl.size, dtype=bool)

    if range_nm is not None:
        try:
            low_nm, high_nm = (float(v) for v in range_nm)
        except (TypeError, ValueError):
            raise InputError(source, f"band range must be two numbers (low, high) in nm, "
                                     f"got {range_nm!r}") from None
        if not (math.isfinite(low_nm) and math.isfinite(high_nm) and low_nm < high_nm):
            raise InputError(source, f"band range must be finite with low < high, "
                                     f"got [{low_nm:g}, {high_nm:g}] nm")
        wl_min, wl_max = np.nanmin(wl), np.nanmax(wl)
        if high_nm < wl_min or low_nm > wl_max:
            raise InputError(source, f"band range [{low_nm:g}, {high_nm:g}] nm lies outside the "
                                     f"sensor's wavelengths [{wl_min:g}, {wl_max:g}] nm")
        keep &= (wl >= low_nm) & (wl <= high_nm)
        if not keep.any():
            raise InputError(source, f"band range [{low_nm:g}, {high_nm:g}] nm selects no band "
                                     f"(it falls between band centres)")

    if bad_bands is not None:
        bad = np.asarray(bad_bands)
        if bad.dtype == bool:
            if bad.shape != wl.shape:
                raise InputError(source, f"bad-band mask has {bad.size} entries for "
                                         f"{wl.size} bands")
            keep &= ~bad
        elif bad.size:
            if not np.issubdtype(bad.dtype, np.integer) or bad.ndim != 1:
                raise InputError(source, "bad bands must be a list of 0-based band indices "
                                         "or a boolean mask")
            out_of_range = bad[(bad < 0) | (bad >= wl.size)]
            if out_of_range.size:
                raise InputError(source, f"bad band index {int(out_of_range[0])} is outside "
                                         f"0..{wl.size - 1}")
            keep[bad] = False
        if not keep.any():
            raise InputError(source, "no band is left after removing the bad bands")
    return np.flatnonzero(keep)


def _sorted_source(src_wl_nm, src_values, source):
    wl = np.asarray(src_wl_nm, dtype=np.float64)
    values = np.asarray(src_values, dtype=np.float64)
    if wl.ndim != 1 or wl.size < 2:
        raise InputError(source, f"a source spectrum needs at least 2 wavelengths, "
                                 f"got shape {wl.shape}")
    if values.shape[-1] != wl.size or values.ndim not in (1, 2):
        raise InputError(source, f"source values of shape {values.shape} do not match "
                                 f"{wl.size} source wavelengths")
    if not np.isfinite(wl).all():
        raise InputError(source, "source wavelengths contain NaN or infinity")
    if not np.isfinite(values).all():
        raise InputError(source, "source spectrum contains NaN or infinity (mask or drop "
                                 "those bands before resampling)")
    order = np.argsort(wl, kind="stable")
    wl = wl[order]
    if np.any(np.diff(wl) <= 0):
        dup = wl[1:][np.diff(wl) <= 0][0]
        raise InputError(source, f"source wavelength {dup:g} nm appears twice")
    return wl, values[..., order]


def _check_destination(wl, dst, max_extrapolation_nm, source):
    if dst.ndim != 1 or dst.size == 0 or not np.isfinite(dst).all():
        raise InputError(source, "destination wavelengths must be a non-empty 1-D list of "
                                 "finite values")
    below = wl[0] - dst.min()
    above = dst.max() - wl[-1]
    if below > max_extrapolation_nm:
        raise InputError(source, f"destination band at {dst.min():g} nm is {below:g} nm below "
                                 f"the source spectrum's start ({wl[0]:g} nm); at most "
                                 f"{max_extrapolation_nm:g} nm can be extrapolated")
    if above > max_extrapolation_nm:
        raise InputError(source, f"destination band at {dst.max():g} nm is {above:g} nm above "
                                 f"the source spectrum's end ({wl[-1]:g} nm); at most "
                                 f"{max_extrapolation_nm:g} nm can be extrapolated")


def linear_weights(src_wl_nm, dst_wl_nm) -> np.ndarray:
    """Matrix ``W`` (B_dst, B_src) such that ``values @ W.T`` is linear interpolation.

    ``src_wl_nm`` must be strictly increasing; outside its range the end value is held
    (the same rule as ``numpy.interp``).
    """
    wl = np.asarray(src_wl_nm, dtype=np.float64)
    dst = np.asarray(dst_wl_nm, dtype=np.float64)
    x = np.clip(dst, wl[0], wl[-1])
    right = np.clip(np.searchsorted(wl, x, side="right"), 1, wl.size - 1)
    left = right - 1
    frac = (x - wl[left]) / (wl[right] - wl[left])
    weights = np.zeros((dst.size, wl.size))
    rows = np.arange(dst.size)
    np.add.at(weights, (rows, left), 1.0 - frac)
    np.add.at(weights, (rows, right), frac)
    return weights


def gaussian_weights(src_wl_nm, dst_wl_nm, dst_fwhm_nm) -> np.ndarray:
    """Matrix ``W`` (B_dst, B_src) such that ``values @ W.T`` is the Gaussian-SRF resampling.

    Each row integrates the piecewise-linear source curve (held constant beyond its ends)
    against a Gaussian of the band's FWHM, in closed form, and is normalised to sum to 1.
    ``src_wl_nm`` must be strictly increasing.
    """
    wl = np.asarray(src_wl_nm, dtype=np.float64)
    centre = np.asarray(dst_wl_nm, dtype=np.float64)[:, None]
    sigma = np.broadcast_to(np.asarray(dst_fwhm_nm, dtype=np.float64) * _SIGMA_PER_FWHM,
                            centre.shape[:1])[:, None]
    # Constant continuation beyond the ends: a pad node at each end carrying the end value, far
    # enough out that every SRF has vanished; its weight is folded back onto the end sample.
    overhang = max(wl[0] - float(centre.min()), float(centre.max()) - wl[-1], 0.0)
    pad = overhang + _SRF_HALF_WIDTH_SIGMA * float(sigma.max()) + 1.0
    nodes = np.concatenate(([wl[0] - pad], wl, [wl[-1] + pad]))
    a, b = nodes[:-1][None, :], nodes[1:][None, :]
    h = b - a
    ta, tb = (a - centre) / sigma, (b - centre) / sigma
    # Over a segment [a, b]: m0 = int g, q = int g (x - a) / h, with g the unit-peak Gaussian.
    m0 = sigma * math.sqrt(math.pi / 2.0) * (erf(tb / math.sqrt(2.0)) - erf(ta / math.sqrt(2.0)))
    m1 = sigma**2 * (np.exp(-0.5 * ta**2) - np.exp(-0.5 * tb**2))  # int g (x - centre)
    q = (m1 + (centre - a) * m0) / h
    node_w = np.zeros((centre.shape[0], nodes.size))
    node_w[:, :-1] += m0 - q
    node_w[:, 1:] += q
    weights = node_w[:, 1:-1].copy()
    weights[:, 0] += node_w[:, 0]
    weights[:, -1] += node_w[:, -1]
    weights /= weights.sum(axis=1, keepdims=True)
    return weights


def resample_spectrum(src_wl_nm, src_values, dst_wl_nm, dst_fwhm_nm=None, *,
                      max_extrapolation_nm: float = DEFAULT_MAX_EXTRAPOLATION_NM,
                      source=None) -> np.ndarray:
    """Resample one spectrum or a library of spectra onto other bands.

    Parameters
    ----------
    src_wl_nm : array_like, shape (B_src,)
        Source wavelengths in nm, any order, no duplicates, irregular spacing allowed.
    src_values : array_like, shape (B_src,) or (n, B_src)
        Source values (reflectance); finite.
    dst_wl_nm : array_like, shape (B_dst,)
        Destination band centres in nm.
    dst_fwhm_nm : float or array_like (B_dst,) or None
        Destination full widths at half maximum in nm. Given: Gaussian SRF per band (see the
        module docstring). None: linear interpolation.
    max_extrapolation_nm : float
        How far (nm) a destination band centre may lie outside the source range; values there
        hold the nearest source value.
    source : str, optional
        File or survey key named in an :class:`~.errors.InputError`.

    Returns
    -------
    numpy.ndarray of float64, shape (B_dst,) or (n, B_dst)

    Raises
    ------
    InputError
        NaN or duplicated source wavelengths, NaN values, a FWHM that is not positive, or a
        destination band farther than ``max_extrapolation_nm`` outside the source range.
    """
    wl, values = _sorted_source(src_wl_nm, src_values, source)
    dst = np.asarray(dst_wl_nm, dtype=np.float64)
    _check_destination(wl, dst, float(max_extrapolation_nm), source)
    if dst_fwhm_nm is None:
        weights = linear_weights(wl, dst)
    else:
        fwhm = np.asarray(dst_fwhm_nm, dtype=np.float64)
        if fwhm.ndim > 1 or (fwhm.ndim == 1 and fwhm.size != dst.size):
            raise InputError(source, f"{fwhm.size} FWHM values for {dst.size} destination bands")
        if not (np.isfinite(fwhm).all() and (fwhm > 0).all()):
            raise InputError(source, "every destination FWHM must be a positive number of nm")
        weights = gaussian_weights(wl, dst, fwhm)
    return values @ weights.T


def mostly_nan_bands(cube, band_idx, *, max_rows: int = 64, fraction: float = 0.5
                     ) -> np.ndarray:
    """Which of the bands ``band_idx`` of a cube are NaN in most of its pixels.

    A band is NaN where the cube's ``data ignore value`` (or a NaN on disk) is. Counted over
    up to ``max_rows`` rows spread evenly over the swath (the first and last included; every
    row of a shorter swath) and over the pixels that have at least one finite band among
    ``band_idx`` (the no-data border of an orthorectified swath does not count): a band NaN
    in more than ``fraction`` of those is "mostly NaN". Such a band would mask nearly every
    pixel for SAM (a pixel with a NaN in a used band is masked), so the pipeline drops it
    instead (docs/SEGMENTATION.md, "Bad bands").

    Returns
    -------
    bool (len(band_idx),)
    """
    idx = np.asarray(band_idx, dtype=np.intp)
    lines = int(cube.lines)
    rows = np.unique(np.linspace(0, lines - 1, min(int(max_rows), lines)).round().astype(int))
    nan_count = np.zeros(idx.size, dtype=np.int64)
    valid = 0
    for r in rows.tolist():
        block = cube.read_rows(r, r + 1, bands=idx)[0]  # (samples, nb)
        nan = np.isnan(block)
        some = ~nan.all(axis=1)
        valid += int(some.sum())
        nan_count += nan[some].sum(axis=0)
    if valid == 0:
        return np.zeros(idx.size, dtype=bool)
    return nan_count > float(fraction) * valid


# --------------------------------------------------------------------------------------------
# The bands of a survey (stage 1 of the pipeline)


@dataclass(frozen=True, eq=False)
class SurveyBands:
    """The bands a survey works on (:func:`survey_bands`).

    ``band_idx`` are the first swath's band indices, ``per_swath`` each swath's indices of
    the same wavelengths (within 0.5 nm), ``wavelengths_nm`` / ``fwhm_nm`` the first swath's.
    ``dropped`` (summary.json ``bands.dropped``): wavelengths (nm) inside the band range left
    out, ``bad_bands_nm`` (a header's ``bbl`` or ``[brdf] bad_bands``) and ``mostly_nan_nm``
    (swath name -> bands NaN in most of its pixels).
    """

    band_idx: np.ndarray
    wavelengths_nm: np.ndarray
    fwhm_nm: np.ndarray | None
    dropped: dict
    per_swath: dict = field(default_factory=dict)

    def for_swath(self, name: str) -> np.ndarray:
        return self.per_swath.get(name, self.band_idx)


def survey_bands(survey: Survey, cubes: dict) -> SurveyBands:
    """Stage 1: the bands every swath of ``cubes`` (name -> cube, the first one the reference)
    contributes.

    Every swath uses the same wavelengths: the first swath's bands inside ``[brdf]
    band_range_nm`` that no swath's header marks bad (``bbl`` = 0, the band of each swath
    nearest in wavelength), that ``[brdf] bad_bands`` (0-based indices of each swath's
    bands) does not list, and that are not NaN in most pixels of any swath
    (:func:`mostly_nan_bands`). So no result (SAM, references, BRDF tables, fits)
    holds a band a header marks bad, and the swaths' BRDF samples share their bands.

    Raises
    ------
    InputError
        A swath without a band within 0.5 nm of one of those wavelengths (the swaths must
        come from one sensor), a band range selecting nothing, nothing left.
    """
    names = list(cubes)
    first = cubes[names[0]]
    where = f"{survey.path}: swath '{names[0]}'"
    for cube in cubes.values():
        if cube.wavelengths_nm is None:
            raise InputError(cube.path, "has no 'wavelength' list; the pipeline needs band "
                                        "wavelengths")
    bad_first = _bad_bands(first, survey.brdf.bad_bands)
    ref = band_subset(first.wavelengths_nm, survey.brdf.band_range_nm, bad_first,
                                source=f"{where}: brdf.band_range_nm")
    in_range = band_subset(first.wavelengths_nm, survey.brdf.band_range_nm, None,
                                     source=f"{where}: brdf.band_range_nm")
    wl_all = np.asarray(first.wavelengths_nm, float)
    wl_ref = wl_all[ref]
    bad_nm = set(wl_all[in_range[bad_first[in_range]]].tolist())
    keep = np.ones(ref.size, dtype=bool)
    per = {names[0]: ref}
    for name in names[1:]:
        cube = cubes[name]
        wl_c = np.asarray(cube.wavelengths_nm, float)
        order = np.argsort(wl_c, kind="stable")
        pos = np.clip(np.searchsorted(wl_c[order], wl_ref), 1, max(wl_c.size - 1, 1))
        lo, hi = order[pos - 1], order[np.minimum(pos, wl_c.size - 1)]
        j = np.where(np.abs(wl_c[lo] - wl_ref) <= np.abs(wl_c[hi] - wl_ref), lo, hi)
        off = np.abs(wl_c[j] - wl_ref)
        if np.any(off > 0.5):
            k = int(np.argmax(off))
            raise InputError(cube.path, f"has no band within 0.5 nm of {wl_ref[k]:g} nm (swath "
                             f"'{names[0]}'); all swaths of a survey must share the sensor's "
                             "bands")
        bad_c = _bad_bands(cube, survey.brdf.bad_bands)[j]
        bad_nm.update(wl_ref[bad_c].tolist())
        keep &= ~bad_c
        per[name] = j
    mostly_nan = {}
    for name in names:
        nan = mostly_nan_bands(cubes[name], per[name]) & keep
        if nan.any():
            mostly_nan[name] = [float(w) for w in wl_ref[nan]]
        keep &= ~nan
    if not keep.any():
        raise InputError(first.path, "no band is left after the bad bands of every swath and "
                         "the bands NaN (the 'data ignore value') in most pixels")
    band_idx = ref[keep]
    check_band_count(band_idx.size, f"{where}: brdf")
    fwhm = None if first.fwhm_nm is None else np.asarray(first.fwhm_nm, float)[band_idx]
    dropped = {"bad_bands_nm": sorted(float(w) for w in bad_nm), "mostly_nan_nm": mostly_nan}
    return SurveyBands(band_idx, wl_all[band_idx], fwhm, dropped,
                       per_swath={n: np.asarray(idx)[keep] for n, idx in per.items()})


def swath_bands(survey: Survey, swath, cube) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Stage 1 for one swath alone: the band indices it contributes (band range, bad bands,
    mostly-NaN bands: :func:`survey_bands`), their wavelengths and FWHM (nm)."""
    b = survey_bands(survey, {swath.name: cube})
    return b.band_idx, b.wavelengths_nm, b.fwhm_nm


def _bad_bands(cube, survey_bad) -> np.ndarray | None:
    bad = np.zeros(cube.bands, dtype=bool)
    if cube.bad_bands is not None:
        bad |= np.asarray(cube.bad_bands, dtype=bool)
    for b in survey_bad:
        if not 0 <= int(b) < cube.bands:
            raise InputError(cube.path, f"bad band index {b} is outside 0-{cube.bands - 1}")
        bad[int(b)] = True
    return bad


MIN_BANDS = 10  # fewer bands do not separate materials by spectral angle (docs/SURVEY.md)


def check_band_count(n_bands: int, where) -> None:
    """Refuse a band selection too small for SAM segmentation and spectral BRDFs.

    With one band every spectrum has the same direction (SAM angle 0 to every reference:
    the demo's one-band run labelled 3 % of pixels right); a handful of bands is still below
    what separates the materials of a survey. ``where`` names the survey and swath.

    Raises
    ------
    InputError
    """
    if int(n_bands) < MIN_BANDS:
        raise InputError(where, f"the band selection (band_range_nm, bad_bands) leaves "
                                f"{int(n_bands)} band{'s' if n_bands != 1 else ''}; at least "
                                f"{MIN_BANDS} are needed to tell materials apart by their "
                                "spectra: widen band_range_nm")
