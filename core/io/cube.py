# SPDX-License-Identifier: GPL-3.0-or-later
"""The SpectralCube interface shared by the ENVI and GeoTIFF readers, and ``open_cube``.

Every cube is presented as (lines, samples, bands) = (rows, cols, bands) whatever the
interleave on disk. ``read_rows``/``iter_row_chunks``/``read_pixels`` return float32 in
physical units: ``raw / scale + offset``, with ``ignore_value`` (compared on the raw value)
and non-finite raw values kept as NaN. Only the rows and bands asked for are read.
"""

from __future__ import annotations

import os
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import InputError

__all__ = ["SpectralCube", "ArrayCube", "open_cube", "atomic_output", "GEOTIFF_SUFFIXES"]

GEOTIFF_SUFFIXES = (".tif", ".tiff", ".gtif")


class SpectralCube:
    """A lazily read hyperspectral cube (base class of EnviCube, GeoTiffCube, ArrayCube).

    Attributes
    ----------
    path : pathlib.Path
        The file the user named (ENVI: the header; GeoTIFF: the .tif).
    lines, samples, bands : int
    interleave : str
        Layout on disk: ``"bsq"``, ``"bil"`` or ``"bip"``.
    dtype : numpy.dtype
        Data type on disk (with its byte order).
    wavelengths_nm, fwhm_nm : ndarray of float64 (bands,) or None
    bad_bands : ndarray of bool (bands,) or None
        True marks a bad band (ENVI ``bbl`` = 0).
    scale : float or ndarray (bands,)
        Physical value = raw / scale + offset (ENVI ``reflectance scale factor``; GDAL
        ``SCALE`` is its reciprocal). A per-band array only when bands differ.
    offset : float or ndarray (bands,)
        Extension of the DESIGN interface; 0 unless the file gives offsets.
    ignore_value : float or None
        Raw value that means "no data"; read as NaN.
    transform : georef.Affine or None
    band_names : list of str or None
        Extension of the DESIGN interface.
    metadata : dict
        Everything else the reader saw (header fields, CRS, rules applied).
    raw : numpy.memmap or None
        The data in disk layout (bsq (B, L, S), bil (L, B, S), bip (L, S, B)); None when the
        file cannot be memory-mapped (compressed or scattered GeoTIFF segments).
    """

    path: Path
    lines: int
    samples: int
    bands: int
    interleave: str
    dtype: np.dtype
    wavelengths_nm: np.ndarray | None = None
    fwhm_nm: np.ndarray | None = None
    bad_bands: np.ndarray | None = None
    scale: float | np.ndarray = 1.0
    offset: float | np.ndarray = 0.0
    ignore_value: float | None = None
    transform = None
    band_names: list[str] | None = None
    raw: np.ndarray | None = None

    def __init__(self):
        self.metadata: dict = {}

    # -- shape -------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        """(lines, samples, bands)."""
        return (self.lines, self.samples, self.bands)

    @property
    def out_dtype(self) -> np.dtype:
        """float32, or complex64 for complex data (ENVI types 6 and 9)."""
        return np.dtype(np.complex64 if np.issubdtype(self.dtype, np.complexfloating)
                        else np.float32)

    def __repr__(self) -> str:
        return (f"<{type(self).__name__} {self.path} {self.lines}x{self.samples}x{self.bands} "
                f"{self.interleave} {self.dtype}>")

    # -- reading -----------------------------------------------------------------------
    def band_indices(self, bands=None) -> np.ndarray:
        """Normalise a band selection to an int array (None = all bands).

        ``bands`` may be None, an int, a slice, a sequence of ints (negative counts from
        the end) or a boolean mask of length ``bands``.
        """
        return self._band_sel(bands)[1]

    def _band_sel(self, bands):
        """(selector for numpy, int index array). The selector is a slice when possible."""
        nb = self.bands
        if bands is None:
            return slice(None), np.arange(nb)
        if isinstance(bands, slice):
            idx = np.arange(nb)[bands]
            return bands, idx
        arr = np.asarray(bands)
        if arr.dtype == bool:
            if arr.shape != (nb,):
                raise IndexError(f"band mask has shape {arr.shape}, the cube has {nb} bands")
            idx = np.flatnonzero(arr)
        else:
            if arr.size and not np.issubdtype(arr.dtype, np.integer):
                raise IndexError("band indices must be integers")
            idx = np.atleast_1d(arr).astype(np.intp).ravel()
            if idx.size and (idx.min() < -nb or idx.max() >= nb):
                raise IndexError(f"band index out of range for {nb} bands")
            idx = np.where(idx < 0, idx + nb, idx)
        return idx, idx

    def _check_rows(self, row0: int, row1: int) -> tuple[int, int]:
        row0, row1 = int(row0), int(row1)
        if not (0 <= row0 <= row1 <= self.lines):
            raise IndexError(f"rows [{row0}, {row1}) outside [0, {self.lines})")
        return row0, row1

    def _raw_rows(self, row0: int, row1: int, sel, idx) -> np.ndarray:
        """Raw values (rows, samples, nb) in disk dtype. Subclasses override."""
        return _layout_rows(self.raw, self.interleave, row0, row1, sel)

    def _raw_pixels(self, rows: np.ndarray, cols: np.ndarray, sel, idx) -> np.ndarray:
        """Raw values (N, nb). Subclasses without a memmap override."""
        return _layout_pixels(self.raw, self.interleave, rows, cols, idx)

    def _physical(self, raw: np.ndarray, idx: np.ndarray) -> np.ndarray:
        out = raw.astype(self.out_dtype)  # always a copy, native byte order
        if self.ignore_value is not None and not np.isnan(self.ignore_value):
            out[raw == self.ignore_value] = np.nan
        scale = self.scale[idx] if np.ndim(self.scale) else self.scale
        offset = self.offset[idx] if np.ndim(self.offset) else self.offset
        if np.any(np.asarray(scale) != 1.0):
            out /= np.asarray(scale, dtype=np.float32)
        if np.any(np.asarray(offset) != 0.0):
            out += np.asarray(offset, dtype=np.float32)
        return out

    def read_rows(self, row0: int, row1: int, bands=None) -> np.ndarray:
        """Rows ``[row0, row1)`` as float32 (rows, samples, nb) in physical units.

        Parameters
        ----------
        row0, row1 : int
            Half-open row range, ``0 <= row0 <= row1 <= lines``.
        bands : optional
            Band selection (see :meth:`band_indices`); None reads every band.
        """
        row0, row1 = self._check_rows(row0, row1)
        sel, idx = self._band_sel(bands)
        return self._physical(self._raw_rows(row0, row1, sel, idx), idx)

    def iter_row_chunks(self, rows_per_chunk: int, bands=None, row0: int = 0,
                        row1: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(row0, block)`` for consecutive row blocks of ``rows_per_chunk`` rows.

        ``row0``/``row1`` (extension) restrict the rows iterated over. Memory per step is
        one block, whatever the number of lines.
        """
        n = int(rows_per_chunk)
        if n < 1:
            raise ValueError("rows_per_chunk must be >= 1")
        stop = self.lines if row1 is None else int(row1)
        self._check_rows(row0, stop)
        sel, idx = self._band_sel(bands)
        for r in range(int(row0), stop, n):
            r1 = min(r + n, stop)
            yield r, self._physical(self._raw_rows(r, r1, sel, idx), idx)

    def read_pixels(self, rows, cols, bands=None) -> np.ndarray:
        """Spectra of pixels ``(rows[i], cols[i])`` as float32 (N, nb) in physical units."""
        rows = np.atleast_1d(np.asarray(rows)).astype(np.intp).ravel()
        cols = np.atleast_1d(np.asarray(cols)).astype(np.intp).ravel()
        if rows.shape != cols.shape:
            raise ValueError("rows and cols must have the same length")
        if rows.size and (rows.min() < 0 or rows.max() >= self.lines
                          or cols.min() < 0 or cols.max() >= self.samples):
            raise IndexError("pixel index outside the cube")
        sel, idx = self._band_sel(bands)
        if rows.size == 0:
            return np.empty((0, idx.size), self.out_dtype)
        return self._physical(self._raw_pixels(rows, cols, sel, idx), idx)

    def read_all(self, bands=None) -> np.ndarray:
        """The whole cube (lines, samples, nb); for small files and tests only."""
        return self.read_rows(0, self.lines, bands)

    # -- resources ---------------------------------------------------------------------
    def close(self) -> None:
        """Release the memory map / file handle (the cube is unusable afterwards)."""
        raw = self.raw
        self.raw = None
        mm = getattr(raw, "_mmap", None)
        if mm is not None:
            try:
                mm.close()
            except (BufferError, ValueError):  # another view still uses it
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _layout_rows(raw: np.ndarray, interleave: str, row0: int, row1: int, sel) -> np.ndarray:
    """Rows of a disk-layout array as (rows, samples, nb); only those rows/bands are touched."""
    if interleave == "bsq":  # (B, L, S): one band plane slice per band
        return raw[sel, row0:row1, :].transpose(1, 2, 0)
    if interleave == "bil":  # (L, B, S)
        return raw[row0:row1, sel, :].transpose(0, 2, 1)
    return raw[row0:row1, :, sel]  # bip (L, S, B)


def _layout_pixels(raw: np.ndarray, interleave: str, rows, cols, idx) -> np.ndarray:
    if interleave == "bsq":
        return raw[idx[:, None], rows[None, :], cols[None, :]].T
    if interleave == "bil":
        return raw[rows[:, None], idx[None, :], cols[:, None]]
    return raw[rows[:, None], cols[:, None], idx[None, :]]


class ArrayCube(SpectralCube):
    """An in-memory cube over a (lines, samples, bands) array (tests, synthetic data).

    Values are taken as physical already (scale 1, offset 0) unless given.
    """

    def __init__(self, array, wavelengths_nm=None, fwhm_nm=None, bad_bands=None,
                 transform=None, ignore_value=None, scale=1.0, offset=0.0, path="<array>",
                 band_names=None, metadata=None):
        super().__init__()
        a = np.asarray(array)
        if a.ndim == 2:
            a = a[:, :, None]
        if a.ndim != 3:
            raise ValueError("ArrayCube needs a (lines, samples, bands) array")
        self.raw = a
        self.path = Path(path)
        self.lines, self.samples, self.bands = a.shape
        self.interleave = "bip"
        self.dtype = a.dtype
        nb = self.bands
        self.wavelengths_nm = None if wavelengths_nm is None else _band_vector(wavelengths_nm, nb, "wavelengths_nm")
        self.fwhm_nm = None if fwhm_nm is None else _band_vector(fwhm_nm, nb, "fwhm_nm")
        self.bad_bands = None if bad_bands is None else _band_vector(bad_bands, nb, "bad_bands").astype(bool)
        self.transform = transform
        self.ignore_value = ignore_value
        self.scale = scale
        self.offset = offset
        self.band_names = band_names
        self.metadata = dict(metadata or {})

    def close(self) -> None:
        pass


def _band_vector(values, nb: int, name: str) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size != nb:
        raise ValueError(f"{name} has {v.size} values for {nb} bands")
    return v


def open_cube(path, **kwargs) -> SpectralCube:
    """Open an ENVI (.hdr or its data file) or GeoTIFF (.tif/.tiff) cube lazily.

    Extra keyword arguments go to :func:`envi.open_envi` / :func:`geotiff.open_geotiff`.

    Raises
    ------
    InputError
        If the file does not exist, is not a cube, or its header/metadata is wrong.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(p, "file does not exist")
    if p.is_dir():
        raise InputError(p, "is a folder, not a cube file")
    if p.suffix.lower() in GEOTIFF_SUFFIXES:
        from .geotiff import open_geotiff

        return open_geotiff(p, **kwargs)
    from .envi import open_envi

    return open_envi(p, **kwargs)


@contextmanager
def atomic_output(*paths):
    """Write to temporary files beside each target and rename them on success.

    Yields a list of temporary paths (same folder and suffix as each target). On a normal
    exit they are renamed onto the targets **in the given order** (put the file that marks
    completion, e.g. an ENVI .hdr, last); on an exception they are deleted. Shared by the
    writers of ``core.io``.

    Raises
    ------
    InputError
        If a target folder does not exist or a file cannot be written.
    """
    targets = [Path(p) for p in paths]
    for t in targets:
        if not t.parent.is_dir():
            raise InputError(t, "output folder does not exist")
    token = uuid.uuid4().hex[:8]
    tmps = [t.with_name(f".{t.stem}.tmp-{os.getpid()}-{token}{t.suffix}") for t in targets]
    try:
        yield tmps
        for tmp, t in zip(tmps, targets):
            os.replace(tmp, t)
    except OSError as exc:
        _remove_all(tmps)
        where = targets[0]
        if exc.filename is not None:
            failed = Path(exc.filename)
            where = targets[tmps.index(failed)] if failed in tmps else failed
        raise InputError(where, f"cannot write: {exc.strerror or exc}") from None
    except BaseException:
        _remove_all(tmps)
        raise


def _remove_all(paths) -> None:
    for p in paths:
        try:
            os.unlink(p)
        except FileNotFoundError:
            pass
