# SPDX-License-Identifier: GPL-3.0-or-later
"""The sky term: measured from a swath's shadowed pixels and removed before dividing by cos i.

A sunlit facet receives the direct sun *and* the sky. With ``A`` the apparent reflectance of a
pixel (empirical-line reflectance ``R = pi L / E_tot``, or ``pi L / (E_d cos theta_sun)`` for a
radiance swath, docs/CONVENTIONS.md), an isotropic sky and a facet of BRDF ``f``, sky-view
factor ``V`` (:mod:`.skyview`) and hemispherical-directional reflectance ``rho``:

    A = pi f d cos i / cos theta_sun + sigma V rho

with, per band, ``sigma`` the sky irradiance on open horizontal ground in the units of ``A``
and ``d`` the direct sun's share:

* reflectance swaths (the panels see sun and sky): ``sigma = s = E_s / (E_d cos theta_sun +
  E_s)``, ``d = 1 - s``;
* radiance swaths (``A`` normalised by the direct sun alone): ``sigma = E_s / (E_d cos
  theta_sun)``, ``d = 1``, and ``s = sigma / (1 + sigma)``.

So ``f = (A - V C) cos theta_sun / (pi d cos i)`` with ``C = sigma rho`` the material's
sky-lit apparent reflectance per unit sky view. Dividing the whole of ``A`` by ``cos i`` (the
naive cosine correction, ``sky = "none"``) is biased by ``V C / (A - V C)``: most on slopes
turned away from the sun and at high theta_i, where the direct term is small.

Estimation (per swath, :class:`SkyAccumulator` then :func:`estimate_sky`):

* a shadowed pixel (inside a cast shadow by more than the shadow margin, or turned away from
  the sun) sees only the sky: ``A / V = C``. SAM does not label most of them: the sky's blue
  tilt moves a spectrum 0.25-0.4 rad from its sunlit self, so shadowed pixels are matched to
  the materials against their references multiplied by the spectral shape of a clear sky
  (a table made with pvlib's SPECTRL2, core/data/sky/SOURCE.md), with the materials'
  thresholds;
* ``C`` of a material is the robust mean of ``A / V`` over its shadowed pixels (pixels whose
  brightness is more than ``brightness_window`` from the median are dropped: sunlit pixels
  misplaced by the DSM, dark corners);
* ``sigma`` comes from materials seen both in shadow and sunlit on open horizontal ground
  (``cos i = cos theta_sun``, ``V ~ 1``): there ``A_h = rho (d + sigma V_h)`` for a
  Lambertian-like material and ``C = sigma rho``, solved per band. Materials without
  horizontal sunlit pixels use a least-squares albedo over all their sunlit pixels;
* a material with no shadowed pixels gets ``C = sigma rho``, its ``rho`` from its sunlit
  pixels.

The per-pixel geometry of the estimate is the DSM's (its normals and sky-view); the correction
of each sample uses the sample's own kNN normal.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import sam, skyview
from .errors import InputError

_PRIOR_TABLE = Path(__file__).resolve().parent / "data" / "sky" / "clear_sky_fraction.csv"


@functools.lru_cache(maxsize=1)
def _prior_table():
    data = np.loadtxt(_PRIOR_TABLE, delimiter=",", skiprows=1)
    with open(_PRIOR_TABLE) as fh:
        header = fh.readline().strip().split(",")[1:]
    zeniths = np.array([float(h.split("_")[1]) for h in header])
    return data[:, 0], zeniths, data[:, 1:]


def prior_sky_fraction(wavelengths_nm, sun_zenith_deg: float) -> np.ndarray:
    """The clear-sky diffuse share ``s`` at the given wavelengths and sun zenith (the prior).

    Linear in zenith and wavelength; held constant beyond the table (350-1000 nm, 0-85 deg).
    """
    wl, zen, table = _prior_table()
    z = float(np.clip(sun_zenith_deg, zen[0], zen[-1]))
    j = int(np.clip(np.searchsorted(zen, z) - 1, 0, zen.size - 2))
    t = (z - zen[j]) / (zen[j + 1] - zen[j])
    column = (1.0 - t) * table[:, j] + t * table[:, j + 1]
    return np.interp(np.asarray(wavelengths_nm, float), wl, column)


@dataclass(frozen=True)
class SkyOptions:
    """Rules of the sky estimate (defaults suit 5-30 cm swaths).

    Attributes
    ----------
    min_shadow_pixels : int
        Shadowed pixels of a material (after the robust selection) needed to measure its sky
        term; ``[radiometry] min_shadow_pixels``.
    min_view_factor : float
        Pixels that see less of the sky are not used (``A / V`` grows unstable).
    horizontal_deg : float
        A DSM normal within this of vertical is horizontal ground.
    open_view_factor : float
        ... and horizontal ground with at least this sky view is open.
    min_cos_i : float
        Sunlit pixels lit more obliquely are not used; pixels with ``cos i < -min_cos_i`` are
        turned away from the sun (shadowed).
    brightness_window : float
        Robust means keep pixels within this factor of the median brightness.
    """

    min_shadow_pixels: int = 200
    min_view_factor: float = 0.3
    horizontal_deg: float = 10.0
    open_view_factor: float = 0.9
    min_cos_i: float = 0.2
    brightness_window: float = 2.0


def _group_sum(index, values, n_groups: int) -> np.ndarray:
    """``out[g] = values[index == g].sum(axis=0)`` for (N, B) values, (n_groups, B) float64."""
    out = np.zeros((n_groups, values.shape[1]))
    if index.size == 0:
        return out
    order = np.argsort(index, kind="stable")
    idx = index[order]
    starts = np.concatenate([[0], np.nonzero(np.diff(idx))[0] + 1])
    out[idx[starts]] = np.add.reduceat(np.asarray(values, np.float64)[order], starts, axis=0)
    return out


class _BinnedMean:
    """Per material mean spectra with outliers dropped by brightness (mergeable, bounded).

    Pixels are binned by ``log10`` of their mean over bands (bins of 0.02 decades); the mean
    keeps the bins within ``window`` of the median pixel's brightness.
    """

    LOG_LO, LOG_HI, BINS = -4.0, 1.0, 250

    def __init__(self, n_materials: int, n_bands: int):
        self.count = np.zeros((n_materials, self.BINS), dtype=np.int64)
        self.sum = np.zeros((n_materials, self.BINS, n_bands), dtype=np.float64)
        self.extra = np.zeros((n_materials, self.BINS), dtype=np.float64)  # e.g. sum of V

    def add(self, material_idx, values, extra=None) -> None:
        if material_idx.size == 0:
            return
        with np.errstate(invalid="ignore", divide="ignore"):
            b = np.log10(np.nanmean(values, axis=1))
        ok = np.isfinite(b) & np.isfinite(values).all(axis=1)
        b = np.clip(((b[ok] - self.LOG_LO) / (self.LOG_HI - self.LOG_LO) * self.BINS)
                    .astype(np.int64), 0, self.BINS - 1)
        m = material_idx[ok]
        flat = m * self.BINS + b
        n_flat = self.count.size
        self.count += np.bincount(flat, minlength=n_flat).reshape(self.count.shape)
        self.sum += _group_sum(flat, values[ok], n_flat).reshape(self.sum.shape)
        if extra is not None:
            self.extra += np.bincount(flat, weights=np.asarray(extra, float)[ok],
                                      minlength=n_flat).reshape(self.count.shape)

    def merge(self, other: "_BinnedMean") -> None:
        self.count += other.count
        self.sum += other.sum
        self.extra += other.extra

    def result(self, m: int, window: float):
        """``(n, mean (B,), mean extra)`` of material index ``m``; n = 0 when empty."""
        c = self.count[m]
        total = int(c.sum())
        if total == 0:
            return 0, None, None
        median_bin = int(np.searchsorted(np.cumsum(c), (total + 1) // 2))
        half = int(math.ceil(math.log10(window) / (self.LOG_HI - self.LOG_LO) * self.BINS))
        lo, hi = max(0, median_bin - half), min(self.BINS, median_bin + half + 1)
        n = int(c[lo:hi].sum())
        mean = self.sum[m, lo:hi].sum(axis=0) / n
        return n, mean, float(self.extra[m, lo:hi].sum() / n)


class SkyAccumulator:
    """What one swath's pixels say about the sky, per material (see the module docstring)."""

    def __init__(self, n_materials: int, n_bands: int):
        self.n_materials, self.n_bands = int(n_materials), int(n_bands)
        self.shadow = _BinnedMean(n_materials, n_bands)       # A / V of shadowed pixels
        self.horizontal = _BinnedMean(n_materials, n_bands)   # A of open horizontal sunlit
        # least squares of A ~ rho (d c + sigma V) over all sunlit pixels, c = cos i / cos ts
        self.n_sunlit = np.zeros(n_materials, dtype=np.int64)
        self.sum_ac = np.zeros((n_materials, n_bands))
        self.sum_av = np.zeros((n_materials, n_bands))
        self.sum_cc = np.zeros(n_materials)
        self.sum_cv = np.zeros(n_materials)
        self.sum_vv = np.zeros(n_materials)

    def merge(self, other: "SkyAccumulator") -> "SkyAccumulator":
        """Fold another part of the same swath into this one (sums add: exact up to
        rounding) and return ``self``."""
        self.shadow.merge(other.shadow)
        self.horizontal.merge(other.horizontal)
        for name in ("n_sunlit", "sum_ac", "sum_av", "sum_cc", "sum_cv", "sum_vv"):
            getattr(self, name).__iadd__(getattr(other, name))
        return self

    def add_shadowed(self, labels, apparent, view) -> None:
        """Shadowed pixels: 1-based material labels (0 = none), A (N, B), V (N,)."""
        keep = labels > 0
        if keep.any():
            self.shadow.add(labels[keep] - 1, apparent[keep] / view[keep, None])

    def add_sunlit(self, labels, apparent, c, view, open_horizontal) -> None:
        """Sunlit pixels: labels, A (N, B), ``c = cos i / cos theta_sun``, V, a bool mask."""
        keep = (labels > 0) & np.isfinite(apparent).all(axis=1)
        if not keep.any():
            return
        m, a, c, v = labels[keep] - 1, apparent[keep].astype(np.float64), c[keep], view[keep]
        h = open_horizontal[keep]
        self.horizontal.add(m[h], a[h], extra=v[h])
        nm = self.n_materials
        self.n_sunlit += np.bincount(m, minlength=nm)
        self.sum_ac += _group_sum(m, a * c[:, None], nm)
        self.sum_av += _group_sum(m, a * v[:, None], nm)
        self.sum_cc += np.bincount(m, weights=c * c, minlength=nm)
        self.sum_cv += np.bincount(m, weights=c * v, minlength=nm)
        self.sum_vv += np.bincount(m, weights=v * v, minlength=nm)


@dataclass(frozen=True)
class SkyEstimate:
    """The sky of one swath and the correction it implies (see the module docstring).

    ``mode`` is ``"estimate"`` or ``"none"`` (then ``sigma`` and ``correction`` are 0, ``d``
    is 1 and :meth:`brdf` is the naive ``A cos theta_sun / (pi cos i)``). ``radiance``: the
    swath's ``A`` is normalised by the direct sun alone (``d = 1``).
    """

    mode: str
    reason: str
    sigma: np.ndarray            # (B,) the sky in units of A
    correction: np.ndarray       # (M, B) C per material (A units per unit sky view)
    radiance: bool = False
    materials: tuple = field(default_factory=tuple)  # per material: dict for summary.json

    @property
    def direct_share(self) -> np.ndarray:
        """``d`` (B,): the direct sun's share of the calibration irradiance."""
        return np.ones_like(self.sigma) if self.radiance else 1.0 - self.sigma

    @property
    def sky_fraction(self) -> np.ndarray:
        """``s = E_s / E_tot`` (B,)."""
        return self.sigma / (1.0 + self.sigma) if self.radiance else self.sigma.copy()

    @classmethod
    def none(cls, n_materials: int, n_bands: int, reason: str) -> "SkyEstimate":
        return cls("none", reason, np.zeros(n_bands), np.zeros((n_materials, n_bands)),
                   materials=tuple({"correction": "none"} for _ in range(n_materials)))

    def term(self, labels, view) -> np.ndarray:
        """The sky's part ``V C[label]`` (N, B) of samples, in apparent-reflectance units."""
        return (np.asarray(view, float)[:, None]
                * self.correction[np.asarray(labels) - 1]).astype(np.float32)

    def brdf(self, apparent, labels, view, cos_sun_zenith: float, cos_i) -> np.ndarray:
        """``f = (A - V C[label]) cos theta_sun / (pi d cos i)``, float32 (N, B); NaN where
        ``cos i <= 0``. ``labels`` are 1-based; ``view`` may be None in mode ``"none"``."""
        a = np.asarray(apparent, dtype=np.float64)
        if self.mode != "none":
            a = a - np.asarray(view, float)[:, None] * self.correction[np.asarray(labels) - 1]
        c = np.asarray(cos_i, dtype=np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            g = np.where(c > 0.0, cos_sun_zenith / (math.pi * c), np.nan)
        return (a * g[:, None] / self.direct_share[None, :]).astype(np.float32)

    def to_dict(self, wavelengths_nm) -> dict:
        return {"mode": self.mode, "reason": self.reason,
                "wavelengths_nm": [float(w) for w in wavelengths_nm],
                "sky_fraction": [float(v) for v in self.sky_fraction],
                "sky_fraction_median": float(np.median(self.sky_fraction)),
                "materials": list(self.materials)}


def _rho_of(acc: SkyAccumulator, m: int, opt: SkyOptions, radiance: bool):
    """A function sigma -> rho (B,) of material index m from its sunlit pixels, or None."""
    n_h, a_h, v_h = acc.horizontal.result(m, opt.brightness_window)
    if n_h >= opt.min_shadow_pixels:
        def rho(sigma):
            d = 1.0 if radiance else 1.0 - sigma
            return a_h / (d + sigma * v_h)
        return rho, "open horizontal sunlit pixels", n_h
    if acc.n_sunlit[m] >= opt.min_shadow_pixels and acc.sum_cc[m] > 0:
        def rho(sigma):
            d = 1.0 if radiance else 1.0 - sigma
            num = d * acc.sum_ac[m] + sigma * acc.sum_av[m]
            den = d * d * acc.sum_cc[m] + 2.0 * d * sigma * acc.sum_cv[m] + sigma ** 2 * acc.sum_vv[m]
            return num / den
        return rho, "least squares over sunlit pixels", int(acc.n_sunlit[m])
    return None, "too few sunlit pixels", int(acc.n_sunlit[m])


def _solve_sigma(c_shadow, rho, iterations: int = 50) -> np.ndarray:
    """Fixed point of ``sigma = C / rho(sigma)`` per band (a contraction: rho varies slowly)."""
    sigma = np.clip(c_shadow / rho(np.zeros_like(c_shadow)), 0.0, 0.95)
    for _ in range(iterations):
        sigma = np.clip(c_shadow / rho(sigma), 0.0, 0.95)
    return sigma


def estimate_sky(acc: SkyAccumulator, material_names, *, radiance: bool,
                 options: SkyOptions = SkyOptions()) -> SkyEstimate | None:
    """The swath's sky (``sigma``, ``s``, ``d``) and each material's correction ``C``.

    Returns None when no material has enough shadowed *and* sunlit pixels to measure the sky.
    """
    opt = options
    shadow = [acc.shadow.result(m, opt.brightness_window) for m in range(acc.n_materials)]
    rhos = [_rho_of(acc, m, opt, radiance) for m in range(acc.n_materials)]
    per_sigma, weights, horizontal_based = [], [], []
    for m in range(acc.n_materials):
        n_s, c_m, _ = shadow[m]
        rho, how, n_sun = rhos[m]
        if n_s >= opt.min_shadow_pixels and rho is not None:
            per_sigma.append(_solve_sigma(c_m, rho))
            weights.append(float(min(n_s, n_sun)))
            horizontal_based.append(how.startswith("open"))
    if not per_sigma:
        return None
    use = np.array(horizontal_based) if any(horizontal_based) else np.ones(len(per_sigma), bool)
    w = np.array(weights)[use]
    sigma = (np.array(per_sigma)[use] * w[:, None]).sum(axis=0) / w.sum()

    correction = np.zeros((acc.n_materials, acc.n_bands))
    info = []
    for m, name in enumerate(material_names):
        n_s, c_m, _ = shadow[m]
        rho, how, n_sun = rhos[m]
        entry = {"material": name, "shadowed_pixels": int(n_s), "sunlit_pixels": int(n_sun)}
        if n_s >= opt.min_shadow_pixels:
            correction[m] = c_m
            entry["correction"] = "shadowed pixels"
        elif rho is not None:
            correction[m] = sigma * rho(sigma)
            entry["correction"] = f"sky fraction x albedo ({how})"
        else:
            entry["correction"] = "none (too few pixels)"
        info.append(entry)
    reason = (f"measured from {int(use.sum())} material(s) seen in shadow and "
              f"{'on open horizontal ground' if any(horizontal_based) else 'sunlit'}")
    return SkyEstimate("estimate", reason, sigma, correction, radiance, tuple(info))


MAX_SKY_FRACTION = 0.5  # median over the bands; a clear sky gives 0.05-0.35 (SPECTRL2)


def check_sky_fraction(estimate: SkyEstimate, where) -> None:
    """Refuse a swath lit more by the sky than by the sun.

    With a sky fraction ``s`` the direct sun is ``1 - s`` of the light, and the BRDF divides
    by it: at ``s`` above :data:`MAX_SKY_FRACTION` (median over the bands: a hazy or overcast
    flight, or shadows that were not shadows) the measured BRDF is mostly the error of the sky
    term, so the run stops with one line instead of writing it.
    """
    if estimate.mode != "estimate":
        return
    median = float(np.median(estimate.sky_fraction))
    if median > MAX_SKY_FRACTION:
        raise InputError(where, f"the sky gives {100 * median:.0f} % of the light (median over "
                                f"the bands; a clear sky gives 5-35 %): the sun's direct beam "
                                "is too weak to measure a BRDF (a hazy or overcast flight?)")


def label_shadowed(apparent, references, thresholds_rad, sky_shape,
                   exponents=(0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5)) -> np.ndarray:
    """SAM labels (1-based, 0 = none) of shadowed pixels against sky-tinted references.

    A shadowed pixel's spectrum is its material's times the sky's (``C = sigma rho``). The sky
    of a real flight is bluer or greyer than the clear-sky prior, so each reference is tried
    with the tints ``sky_shape ** g`` for every ``g`` in ``exponents`` (0: no tint, 1: the
    prior); a pixel takes the material of its smallest angle if that is within the
    material's threshold.
    """
    refs = np.asarray(references, float)
    shape = np.clip(np.asarray(sky_shape, float), 1e-6, None)
    m = refs.shape[0]
    tinted = np.concatenate([refs * (shape ** g)[None, :] for g in exponents])
    angles = sam.spectral_angles(np.asarray(apparent, np.float32), tinted.astype(np.float32))
    if angles.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    angles = np.where(np.isfinite(angles), angles, np.inf).reshape(-1, len(exponents), m)
    per_material = angles.min(axis=1)
    best = np.argmin(per_material, axis=1)
    ok = per_material[np.arange(best.size), best] <= np.asarray(thresholds_rad, float)[best]
    return np.where(ok, best + 1, 0).astype(np.int64)


@dataclass(frozen=True, eq=False)
class SkyGeometry:
    """What the sky pass of one flight needs from the DSM (read-only).

    ``shadow`` is the pipeline's shadow mask (dilated by its margin), ``shadow_core`` the
    cells shadowed with the margin to spare (the raw mask eroded by margin + one cell), so
    neither set reaches across a shadow's outline. ``horizon`` is
    :func:`.skyview.horizon_elevations` of the DSM, ``normals`` :func:`.skyview.dsm_normals`.
    """

    dsm_transform: object
    origin: np.ndarray
    shadow: np.ndarray
    shadow_core: np.ndarray
    horizon: np.ndarray
    normals: np.ndarray
    step: np.ndarray | None
    w_i: np.ndarray

    def cells(self, x_local, y_local):
        col, row = self.dsm_transform.map_to_pixel(x_local, y_local)
        shape = self.shadow.shape
        inside = (row >= 0) & (row < shape[0]) & (col >= 0) & (col < shape[1])
        r = np.clip(np.floor(row).astype(np.int64), 0, shape[0] - 1)
        c = np.clip(np.floor(col).astype(np.int64), 0, shape[1] - 1)
        return r, c, inside

    def view_factor(self, r, c, normals) -> np.ndarray:
        """Sky view of samples in cells (r, c) with the given normals (N, 3)."""
        return skyview.sky_view_factor(normals, self.horizon[:, r, c].T)


def measure_swath_sky(cube, band_idx, labels, geometry: SkyGeometry, references,
                      thresholds_rad, sky_shape, *, rows_per_chunk: int = 64,
                      to_apparent=None, options: SkyOptions = SkyOptions(),
                      progress=None) -> SkyAccumulator:
    """One read pass over a swath: the sunlit and shadowed pixels of every material.

    ``labels`` is the swath's SAM label raster (sunlit pixels keep it); shadowed pixels are
    labelled by :func:`label_shadowed` with ``sky_shape``. ``to_apparent(block)`` turns a
    block into apparent reflectance (None for reflectance swaths). The pipeline calls
    :func:`add_sky_chunk` on the chunks of its own read pass instead.
    """
    acc = SkyAccumulator(np.asarray(references).shape[0], len(band_idx))
    for row0, block in cube.iter_row_chunks(rows_per_chunk, bands=band_idx):
        if to_apparent is not None:
            block = to_apparent(block)
        add_sky_chunk(acc, cube.transform, row0, block, labels[row0:row0 + block.shape[0]],
                      geometry, references, thresholds_rad, sky_shape, options)
        if progress is not None:
            progress(row0 + block.shape[0], cube.lines)
    return acc


def add_sky_chunk(acc: SkyAccumulator, swath_transform, row0: int, apparent, labels_rows,
                  geometry: SkyGeometry, references, thresholds_rad, sky_shape,
                  options: SkyOptions = SkyOptions()) -> None:
    """Add one chunk of a swath to ``acc``: rows ``row0:row0 + len(apparent)``, the chunk as
    apparent reflectance (rows, samples, B) and its SAM labels (rows, samples)."""
    opt = options
    refs = np.asarray(references, float)
    cos_sun = float(geometry.w_i[2])
    cos_h = math.cos(math.radians(opt.horizontal_deg))
    rows, cols = apparent.shape[:2]
    rr, cc = np.mgrid[row0:row0 + rows, 0:cols]
    x, y = swath_transform.pixel_to_map(cc.ravel() + 0.5, rr.ravel() + 0.5)
    r, c, inside = geometry.cells(x - geometry.origin[0], y - geometry.origin[1])
    n = geometry.normals[r, c].astype(np.float64)
    ok = inside & np.isfinite(n).all(axis=1)
    if geometry.step is not None:
        ok &= ~geometry.step[r, c]
    cos_i = n @ geometry.w_i
    lab = np.asarray(labels_rows).reshape(-1).astype(np.int64)
    a = apparent.reshape(-1, apparent.shape[2])
    sunlit = ok & ~geometry.shadow[r, c] & (cos_i >= opt.min_cos_i) & (lab > 0)
    shadowed = ok & (geometry.shadow_core[r, c] | (cos_i <= -opt.min_cos_i))
    pick = np.nonzero(sunlit | shadowed)[0]
    if not pick.size:
        return
    v = geometry.view_factor(r[pick], c[pick], n[pick])
    good = v >= opt.min_view_factor
    pick, v = pick[good], v[good]
    sun_sel = sunlit[pick]
    i_sun, i_sh = pick[sun_sel], pick[~sun_sel]
    horizontal = (n[i_sun, 2] >= cos_h) & (v[sun_sel] >= opt.open_view_factor)
    acc.add_sunlit(lab[i_sun], a[i_sun], cos_i[i_sun] / cos_sun, v[sun_sel], horizontal)
    if i_sh.size:
        sh_labels = label_shadowed(a[i_sh], refs, thresholds_rad, sky_shape)
        acc.add_shadowed(sh_labels, a[i_sh], v[~sun_sel])
