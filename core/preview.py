# SPDX-License-Identifier: GPL-3.0-or-later
"""Preview images of a swath computed from its spectra: true colour and NIR false colour.

Both previews are *linear* maps of the spectrum, so a pixel's colour is a matrix product
``rgb = spectrum[bands] @ weights`` and the mean colour of a block of pixels is the colour of
their mean spectrum. A preview is therefore streamed: the cube is read in row chunks (only the
bands with a non-zero weight), every chunk is turned into colours and box-averaged down to at
most ``max_size_px`` on the long side, and the memory needed is one chunk, whatever the swath's
length.

True colour (``"true"``)
------------------------
Reflectance -> CIE XYZ -> scene-linear Rec.709 (Blender's default scene-linear space), with
colour-science's data:

* CIE 1931 2 degree standard observer and CIE illuminant D65 (its 5 nm table interpolated to
  1 nm by colour-science), integrated over 380-780 nm in 1 nm steps, normalised so that the
  perfect reflecting diffuser has Y = 1;
* the reflectance between band centres is the piecewise-linear curve through the bands (bad
  bands and bands without a wavelength are left out); **outside the bands it holds the nearest
  band's value**: a swath covering 440-900 nm gives every wavelength of 380-440 nm the
  reflectance of its 440 nm band (constant continuation; extrapolating the slope of the noisy
  edge bands can leave 0-1). A cube with no band inside 380-780 nm still gets a grey of its
  nearest band;
* XYZ -> linear Rec.709 with the ITU-R BT.709 matrix (D65 white point x, y = 0.3127, 0.3290);
* **white balance**: each channel is divided by the colour of the perfect white (reflectance 1
  everywhere). The D65 integrated at 1 nm has chromaticity (0.31274, 0.32905), a hair off
  BT.709's rounded white point, so the unbalanced white is (1.00012, 1.00001, 0.99953); after
  the division a flat spectrum of reflectance ``r`` is exactly ``(r, r, r)``.

Negative channel values (spectra outside the Rec.709 gamut) are kept in the linear result and
clipped only by :func:`encode_srgb8`.

False colour (``"false"``)
--------------------------
The classic colour-infrared composite: red = NIR (band nearest 860 nm), green = red (650 nm),
blue = green (550 nm), the reflectance of each band taken as the linear channel value, no stretch.

Pixels with a NaN in any band used (``data ignore value``) carry no colour: their weight in the
box average is 0, and a preview pixel made only of such pixels has alpha 0 (else alpha 1).
Preview rows run like raster rows (row 0 = the first line of the swath, north for a north-up
raster); Blender images start at the bottom, so the Blender glue flips them.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = ["ColourWeights", "Preview", "VISIBLE_RANGE_NM", "FALSE_COLOUR_NM", "MAX_SIZE_PX",
           "true_colour_weights", "false_colour_weights", "colour_weights", "spectra_to_rgb",
           "preview_shape", "swath_preview", "encode_srgb8"]

#: The wavelength range of the colour integral (CIE 1931 tables are significant there), nm.
VISIBLE_RANGE_NM = (380.0, 780.0)
#: The bands of the false-colour composite, shown as (red, green, blue): NIR, red, green, nm.
FALSE_COLOUR_NM = (860.0, 650.0, 550.0)
#: Default longest side of a preview, pixels.
MAX_SIZE_PX = 1024
# Float32 input per chunk when the caller does not choose the rows per chunk.
_CHUNK_BYTES = 32 * 2**20
MODES = ("true", "false")


@dataclass(frozen=True, eq=False)
class ColourWeights:
    """A linear spectrum -> RGB map over a few bands of a cube.

    Attributes
    ----------
    bands : ndarray of intp (k,)
        Indices of the cube's bands used, ascending.
    matrix : ndarray of float64 (k, 3)
        ``rgb = spectrum[bands] @ matrix`` (scene-linear Rec.709).
    note : str
        What was assumed (held wavelengths, bands chosen), for the user and the metadata.
    """

    bands: np.ndarray
    matrix: np.ndarray
    note: str


@dataclass(frozen=True, eq=False)
class Preview:
    """A preview image of a swath.

    Attributes
    ----------
    rgba : ndarray of float32 (h, w, 4)
        Scene-linear Rec.709 colour and alpha (0 where no pixel had data). Row 0 is raster row 0.
    mode : str
        ``"true"`` or ``"false"``.
    factor : int
        Swath pixels per preview pixel along each axis (box average of factor x factor pixels).
    source_shape : tuple of int
        ``(lines, samples)`` of the swath.
    weights : ColourWeights
    """

    rgba: np.ndarray
    mode: str
    factor: int
    source_shape: tuple[int, int]
    weights: ColourWeights

    @property
    def covered_shape(self) -> tuple[int, int]:
        """(rows, cols) of swath pixels the preview spans: ``(h * factor, w * factor)``; the
        last row and column of blocks may reach past the swath's edge."""
        h, w = self.rgba.shape[:2]
        return (h * self.factor, w * self.factor)


def _import_colour():
    # colour-science warns at import time about optional plotting dependencies (matplotlib).
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    return colour


def _usable_bands(wavelengths_nm, bad_bands, source) -> tuple[np.ndarray, np.ndarray]:
    """(indices, wavelengths) of the bands with a finite wavelength that are not bad,
    sorted by wavelength (detectors may overlap, e.g. EnMAP's VNIR and SWIR)."""
    if wavelengths_nm is None:
        raise InputError(source, "has no band wavelengths; a colour preview needs them")
    wl = np.asarray(wavelengths_nm, dtype=np.float64).ravel()
    ok = np.isfinite(wl)
    if bad_bands is not None:
        bad = np.asarray(bad_bands, dtype=bool).ravel()
        if bad.shape != wl.shape:
            raise ValueError(f"bad_bands has {bad.size} values for {wl.size} bands")
        ok &= ~bad
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        raise InputError(source, "has no usable band (every band is bad or has no wavelength)")
    order = np.argsort(wl[idx], kind="stable")
    return idx[order], wl[idx[order]]


def _hold_interpolation(grid_nm: np.ndarray, wl_nm: np.ndarray) -> np.ndarray:
    """Matrix M (grid, bands) with ``M @ values`` = the piecewise-linear curve through
    ``(wl_nm, values)`` at ``grid_nm``, holding the end values outside (``numpy.interp``'s rule)."""
    n = wl_nm.size
    m = np.zeros((grid_nm.size, n))
    if n == 1:
        m[:, 0] = 1.0
        return m
    j = np.clip(np.searchsorted(wl_nm, grid_nm, side="right"), 1, n - 1)
    lo, hi = wl_nm[j - 1], wl_nm[j]
    span = hi - lo
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(span > 0, (grid_nm - lo) / np.where(span > 0, span, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    rows = np.arange(grid_nm.size)
    np.add.at(m, (rows, j - 1), 1.0 - t)
    np.add.at(m, (rows, j), t)
    return m


def _xyz_per_nm() -> tuple[np.ndarray, np.ndarray]:
    """(grid_nm (401,), K (401, 3)): CMF x D65 at 1 nm over 380-780 nm, with sum(K[:, 1]) = 1."""
    colour = _import_colour()
    shape = colour.SpectralShape(VISIBLE_RANGE_NM[0], VISIBLE_RANGE_NM[1], 1)
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(shape)
    d65 = colour.SDS_ILLUMINANTS["D65"].copy().align(shape)
    k = cmfs.values * d65.values[:, None]
    return np.asarray(cmfs.wavelengths, dtype=np.float64), k / k[:, 1].sum()


def _xyz_to_rec709() -> np.ndarray:
    colour = _import_colour()
    return np.asarray(colour.RGB_COLOURSPACES["ITU-R BT.709"].matrix_XYZ_to_RGB, dtype=np.float64)


def true_colour_weights(wavelengths_nm, bad_bands=None, *, source=None) -> ColourWeights:
    """The reflectance -> scene-linear Rec.709 map of a sensor's bands (module docstring).

    Parameters
    ----------
    wavelengths_nm : array_like (B,)
        Band centres, nm (any order).
    bad_bands : array_like of bool (B,), optional
        True marks a band to leave out.
    source : path-like, optional
        Named in an InputError.

    Returns
    -------
    ColourWeights
        Only the bands with a non-zero weight (those inside 380-780 nm and their neighbours).

    Raises
    ------
    InputError
        No wavelengths, or no usable band.
    """
    idx, wl = _usable_bands(wavelengths_nm, bad_bands, source)
    grid, k = _xyz_per_nm()
    xyz_w = _hold_interpolation(grid, wl).T @ k  # (bands, 3)
    rgb_w = xyz_w @ _xyz_to_rec709().T
    white = rgb_w.sum(axis=0)  # the interpolation rows sum to 1: a flat spectrum of 1
    rgb_w = rgb_w / white
    used = np.flatnonzero(np.any(rgb_w != 0.0, axis=1))
    notes = []
    if wl[0] > VISIBLE_RANGE_NM[0]:
        notes.append(f"{VISIBLE_RANGE_NM[0]:g}-{wl[0]:g} nm held at the {wl[0]:g} nm band")
    if wl[-1] < VISIBLE_RANGE_NM[1]:
        notes.append(f"{wl[-1]:g}-{VISIBLE_RANGE_NM[1]:g} nm held at the {wl[-1]:g} nm band")
    note = "true colour: CIE 1931 2 deg, D65, linear Rec.709, white-balanced"
    if notes:
        note += "; " + "; ".join(notes)
    order = np.argsort(idx[used])
    return ColourWeights(bands=idx[used][order], matrix=rgb_w[used][order], note=note)


def false_colour_weights(wavelengths_nm, bad_bands=None, targets_nm=FALSE_COLOUR_NM, *,
                         source=None) -> ColourWeights:
    """The colour-infrared composite: the bands nearest ``targets_nm`` as (red, green, blue).

    Returns
    -------
    ColourWeights
        One band per channel (a band may serve two channels when the sensor is narrow).
    """
    idx, wl = _usable_bands(wavelengths_nm, bad_bands, source)
    targets = np.asarray(targets_nm, dtype=np.float64).reshape(3)
    nearest = idx[np.argmin(np.abs(wl[None, :] - targets[:, None]), axis=1)]
    bands = np.unique(nearest)
    matrix = np.zeros((bands.size, 3))
    matrix[np.searchsorted(bands, nearest), np.arange(3)] = 1.0
    chosen = np.asarray(wavelengths_nm, dtype=np.float64)[nearest]
    note = ("false colour (NIR, red, green): bands at "
            + ", ".join(f"{w:g}" for w in chosen) + " nm as R, G, B")
    return ColourWeights(bands=bands, matrix=matrix, note=note)


def colour_weights(mode: str, wavelengths_nm, bad_bands=None, *, source=None) -> ColourWeights:
    """:func:`true_colour_weights` (``mode="true"``) or :func:`false_colour_weights` (``"false"``)."""
    if mode == "true":
        return true_colour_weights(wavelengths_nm, bad_bands, source=source)
    if mode == "false":
        return false_colour_weights(wavelengths_nm, bad_bands, source=source)
    raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


def spectra_to_rgb(spectra, weights: ColourWeights, *, band_axis_is_full: bool = True) -> np.ndarray:
    """Scene-linear RGB of spectra.

    Parameters
    ----------
    spectra : array_like (..., B) or (..., k)
        Reflectance spectra over every band of the sensor (``band_axis_is_full``), or over
        ``weights.bands`` only.
    weights : ColourWeights

    Returns
    -------
    ndarray of float64 (..., 3); NaN where a used band is NaN.
    """
    s = np.asarray(spectra)
    if band_axis_is_full:
        s = s[..., weights.bands]
    return s @ weights.matrix


def preview_shape(lines: int, samples: int, max_size_px: int = MAX_SIZE_PX) -> tuple[int, int, int]:
    """(factor, height, width): the smallest integer block size that fits ``max_size_px``."""
    if max_size_px < 1:
        raise ValueError("max_size_px must be >= 1")
    factor = max(1, math.ceil(max(lines, samples) / max_size_px))
    return factor, math.ceil(lines / factor), math.ceil(samples / factor)


def _box_sums(rgb: np.ndarray, valid: np.ndarray, f: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-block sums of valid colours and valid counts of a (n, S, 3) chunk, n a multiple of f
    (except at the swath's end)."""
    n, s = valid.shape
    nh = math.ceil(n / f)
    pad_r, pad_c = nh * f - n, width * f - s
    if pad_r or pad_c:
        rgb = np.pad(rgb, ((0, pad_r), (0, pad_c), (0, 0)))
        valid = np.pad(valid, ((0, pad_r), (0, pad_c)))
    sums = rgb.reshape(nh, f, width, f, 3).sum(axis=(1, 3))
    counts = valid.reshape(nh, f, width, f).sum(axis=(1, 3))
    return sums, counts


def swath_preview(cube, mode: str = "true", max_size_px: int = MAX_SIZE_PX,
                  rows_per_chunk: int | None = None) -> Preview:
    """The preview image of a cube, streamed by row chunks.

    Parameters
    ----------
    cube : SpectralCube
        Reflectance (0-1) cube; ``wavelengths_nm`` is needed.
    mode : {"true", "false"}
    max_size_px : int
        Longest side of the preview; the swath is box-averaged by the smallest integer factor
        that fits.
    rows_per_chunk : int, optional
        Rows read at a time (rounded up to a multiple of the factor); default about 32 MiB of
        float32 per chunk.

    Returns
    -------
    Preview

    Raises
    ------
    InputError
        The cube has no wavelengths or no usable band.
    """
    weights = colour_weights(mode, cube.wavelengths_nm, cube.bad_bands, source=cube.path)
    lines, samples = int(cube.lines), int(cube.samples)
    f, h, w = preview_shape(lines, samples, max_size_px)
    if rows_per_chunk is None:
        rows_per_chunk = max(1, _CHUNK_BYTES // max(1, samples * weights.bands.size * 4))
    rows = max(f, math.ceil(int(rows_per_chunk) / f) * f)
    sums = np.zeros((h, w, 3))
    counts = np.zeros((h, w), dtype=np.int64)
    for row0, block in cube.iter_row_chunks(rows, bands=weights.bands):
        rgb = spectra_to_rgb(block, weights, band_axis_is_full=False)
        valid = np.isfinite(rgb).all(axis=-1)
        rgb[~valid] = 0.0
        s, c = _box_sums(rgb, valid, f, w)
        r = row0 // f
        sums[r:r + s.shape[0]] = s
        counts[r:r + s.shape[0]] = c
    rgba = np.zeros((h, w, 4), dtype=np.float32)
    has = counts > 0
    rgba[has, :3] = sums[has] / counts[has][:, None]
    rgba[has, 3] = 1.0
    return Preview(rgba=rgba, mode=mode, factor=f, source_shape=(lines, samples), weights=weights)


def encode_srgb8(rgba) -> np.ndarray:
    """8-bit sRGB-encoded colour (IEC 61966-2-1 transfer function, colour-science) and 8-bit alpha.

    Parameters
    ----------
    rgba : array_like (..., 4)
        Scene-linear colour, alpha 0-1; colour is clipped to 0-1 before encoding.

    Returns
    -------
    ndarray of uint8 (..., 4)
    """
    colour = _import_colour()
    a = np.asarray(rgba, dtype=np.float64)
    out = np.empty(a.shape, dtype=np.uint8)
    encoded = colour.cctf_encoding(np.clip(a[..., :3], 0.0, 1.0), function="sRGB")
    out[..., :3] = np.rint(np.asarray(encoded) * 255.0)
    out[..., 3] = np.rint(np.clip(a[..., 3], 0.0, 1.0) * 255.0)
    return out


def linear_to_srgb(linear) -> np.ndarray:
    """Scene-linear 0-1 (Blender's COLOR properties) to sRGB-encoded 0-1 (IEC 61966-2-1)."""
    c = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.asarray(_import_colour().cctf_encoding(c, function="sRGB"), dtype=np.float64)


def srgb_to_linear(srgb) -> np.ndarray:
    """sRGB-encoded 0-1 (a survey's display colours) to scene-linear 0-1, the inverse."""
    c = np.clip(np.asarray(srgb, dtype=np.float64), 0.0, 1.0)
    return np.asarray(_import_colour().cctf_decoding(c, function="sRGB"), dtype=np.float64)
