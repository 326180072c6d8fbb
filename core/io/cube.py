# SPDX-License-Identifier: GPL-3.0-or-later
"""The SpectralCube interface shared by the ENVI and GeoTIFF readers, and ``open_cube``.

Every cube is presented as (lines, samples, bands) = (rows, cols, bands) whatever the
interleave on disk. ``read_rows``/``iter_row_chunks``/``read_pixels`` return float32 in
physical units: ``raw / scale + offset``, with ``ignore_value`` (compared on the raw value)
and non-finite raw values kept as NaN. Only the rows and bands asked for are read.

Row reads of file-backed cubes (ENVI, uncompressed GeoTIFF) use positioned reads
(``os.preadv``; ``os.pread`` or seek + read where the platform lacks it, as Windows does) on
a file descriptor the cube keeps open, into a small buffer reused from piece to piece and
chunk to chunk, instead of slicing the memory map: pages of a memory map that have been
touched stay in the process's resident set until the kernel reclaims them, so a pass over a
multi-gigabyte swath through the map makes peak RSS grow with the swath, while pages read
with ``pread`` stay in the page cache only. ``read_pixels`` (few pixels) and ``raw`` still
use the memory map. Figures: ``bench/bench_read.py`` and docs/FORMATS.md, "Streaming".
"""

from __future__ import annotations

import os
import threading
import weakref
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import InputError

__all__ = ["SpectralCube", "ArrayCube", "open_cube", "GEOTIFF_SUFFIXES", "ENVI_DATA_SUFFIXES",
           "CUBE_SUFFIXES",
           "ReadBuffer", "pread_rows", "prefetch_rows"]

# The suffixes open_cube reads (lower case); everything else imports these.
GEOTIFF_SUFFIXES = (".tif", ".tiff", ".gtif")
#: ENVI binary data files, in the order a header's data file is looked for (.sli: a spectral
#: library's, read by core.io.spectra)
ENVI_DATA_SUFFIXES = (".img", ".raw", ".bil", ".bsq", ".bip", ".dat", ".sli", ".bin", ".hyspex")
#: What a swath file may be called: an ENVI header or data file, or a GeoTIFF
CUBE_SUFFIXES = ((".hdr",) + GEOTIFF_SUFFIXES
                 + tuple(s for s in ENVI_DATA_SUFFIXES if s != ".sli"))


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

    A file-backed subclass calls :meth:`_open_positioned` so that row reads bypass ``raw``.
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
    # positioned-read source (see _open_positioned); None: rows are sliced from ``raw``
    _fd: int | None = None
    _fd_close = None  # weakref.finalize closing _fd (also when the cube is garbage collected)
    _data_file: Path | None = None
    _data_offset: int = 0
    _disk_dtype: np.dtype | None = None

    def __init__(self):
        self.metadata: dict = {}

    def _open_positioned(self, data_file, offset: int, disk_dtype) -> None:
        """Read rows with ``os.preadv`` from ``data_file``, whose image data starts at byte
        ``offset`` in the layout ``self.interleave`` with elements ``disk_dtype`` (with its
        byte order). The file stays open until :meth:`close`.

        Raises
        ------
        InputError
            If the file cannot be opened.
        """
        data_file = Path(data_file)
        try:
            fd = os.open(data_file, os.O_RDONLY | getattr(os, "O_BINARY", 0))
        except OSError as exc:
            raise InputError(data_file, f"cannot read: {exc.strerror or exc}") from None
        # a plain descriptor closed by a finalizer: an unclosed cube is not a ResourceWarning
        self._fd, self._fd_close = fd, weakref.finalize(self, os.close, fd)
        self._data_file = data_file
        self._data_offset = int(offset)
        self._disk_dtype = np.dtype(disk_dtype)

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

    def _raw_rows(self, row0: int, row1: int, sel, idx, buffer: "ReadBuffer | None" = None
                  ) -> np.ndarray:
        """Raw values (rows, samples, nb) in disk dtype. Subclasses override.

        With a positioned-read source the values are read with ``os.preadv`` into
        ``buffer`` (reused by the caller across calls; a fresh one when None), else sliced
        from ``raw``. The result may be a view of ``buffer``: convert it before the next call.
        """
        if self._fd is not None:
            return pread_rows(self._fd, self._data_offset, self._disk_dtype,
                              self.interleave, self.shape, row0, row1, sel, idx,
                              buffer=buffer, path=self._data_file)
        if self.raw is None:
            raise ValueError(f"{self.path}: the cube is closed")
        return _layout_rows(self.raw, self.interleave, row0, row1, sel)

    def _raw_pixels(self, rows: np.ndarray, cols: np.ndarray, sel, idx) -> np.ndarray:
        """Raw values (N, nb). Subclasses without a memmap override."""
        if self.raw is None:
            raise ValueError(f"{self.path}: the cube is closed")
        return _layout_pixels(self.raw, self.interleave, rows, cols, idx)

    def _physical(self, raw: np.ndarray, idx: np.ndarray) -> np.ndarray:
        out = raw.astype(self.out_dtype)  # always a copy, native byte order
        self._to_physical(raw, idx, out)
        return out

    def _to_physical(self, raw: np.ndarray, idx: np.ndarray, out: np.ndarray) -> None:
        """Turn ``out`` (raw values already cast to ``out_dtype``) into physical units in
        place: ignore value (compared on ``raw``) -> NaN, ``/ scale``, ``+ offset``."""
        if self.ignore_value is not None and not np.isnan(self.ignore_value):
            mask = _ignore_mask(raw, self.ignore_value)
            if mask is not None:
                np.copyto(out, np.nan, where=mask)
        scale = self.scale[idx] if np.ndim(self.scale) else self.scale
        offset = self.offset[idx] if np.ndim(self.offset) else self.offset
        # stored values may be NaN or infinite (a damaged or float file): they stay so, quietly
        with np.errstate(invalid="ignore", over="ignore"):
            if np.any(np.asarray(scale) != 1.0):
                out /= np.asarray(scale, dtype=np.float32)
            if np.any(np.asarray(offset) != 0.0):
                out += np.asarray(offset, dtype=np.float32)

    def _read_physical(self, row0: int, row1: int, sel, idx, buffer: "ReadBuffer") -> np.ndarray:
        """Positioned reads converted to physical units piece by piece.

        The result has the shape and memory order of ``_physical(_raw_rows(...))`` (and the
        same values), but the rows (BIL, BIP) or bands (BSQ) are read into ``buffer`` and
        converted into the result in pieces of about ``_PIECE_BYTES`` of raw data, so the
        raw buffer is one piece, not one chunk.
        """
        n, nb = row1 - row0, idx.size
        ns, il = self.samples, self.interleave
        # memory order of the memory-map slice it replaces (a fancy-indexed band axis first)
        if il == "bsq" or (il in ("bil", "bip") and not isinstance(sel, slice)):
            out = np.empty((nb, n, ns), self.out_dtype).transpose(1, 2, 0)
        elif il == "bil":
            out = np.empty((n, nb, ns), self.out_dtype).transpose(0, 2, 1)
        else:
            out = np.empty((n, ns, nb), self.out_dtype)
        if out.size == 0:
            return out
        isz = self._disk_dtype.itemsize
        if il == "bsq":  # pieces of bands, every row of the chunk
            step = max(1, _PIECE_BYTES // (n * ns * isz))
            for k in range(0, nb, step):
                part = idx[k:k + step]
                raw = self._raw_rows(row0, row1, part, part, buffer=buffer)
                o = out[:, :, k:k + step]
                np.copyto(o, raw, casting="unsafe")
                self._to_physical(raw, part, o)
            return out
        per_row = ns * isz * (nb if il == "bil" and _bil_by_runs(idx, ns * isz, self.bands)
                              else self.bands)  # bytes read per row
        step = max(1, _PIECE_BYTES // per_row)  # pieces of rows
        for r in range(row0, row1, step):
            r1 = min(r + step, row1)
            raw = self._raw_rows(r, r1, sel, idx, buffer=buffer)
            o = out[r - row0:r1 - row0]
            np.copyto(o, raw, casting="unsafe")
            self._to_physical(raw, idx, o)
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
        if self._fd is not None:
            return self._read_physical(row0, row1, sel, idx, ReadBuffer())
        return self._physical(self._raw_rows(row0, row1, sel, idx), idx)

    def iter_row_chunks(self, rows_per_chunk: int, bands=None, row0: int = 0,
                        row1: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(row0, block)`` for consecutive row blocks of ``rows_per_chunk`` rows.

        ``row0``/``row1`` (extension) restrict the rows iterated over. Memory per step is
        one block, whatever the number of lines: file-backed cubes read each block with
        positioned reads, piece by piece, into one small raw buffer reused for every block
        (each yielded float32 block is a new array the caller may keep).
        """
        n = int(rows_per_chunk)
        if n < 1:
            raise ValueError("rows_per_chunk must be >= 1")
        stop = self.lines if row1 is None else int(row1)
        self._check_rows(row0, stop)
        sel, idx = self._band_sel(bands)
        buffer = ReadBuffer() if self._fd is not None else None
        for r in range(int(row0), stop, n):
            r1 = min(r + n, stop)
            if buffer is None:
                yield r, self._physical(self._raw_rows(r, r1, sel, idx), idx)
                continue
            if r1 < stop:  # the disk reads the next chunk while this one is converted
                prefetch_rows(self._fd, self._data_offset, self._disk_dtype, self.interleave,
                              self.shape, r1, min(r1 + n, stop), idx)
            yield r, self._read_physical(r, r1, sel, idx, buffer)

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
        if self._fd_close is not None:
            close, self._fd, self._fd_close = self._fd_close, None, None
            close()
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


def _ignore_mask(raw: np.ndarray, ignore: float) -> np.ndarray | None:
    """``raw == ignore`` (None when no value can match), compared in the raw dtype when that
    gives the same answer: numpy would otherwise cast every integer to float first."""
    dt = raw.dtype
    if dt.kind in "ui" and dt.itemsize <= 4:
        # exact in the float numpy compares in; equal only to an integer in the dtype's range
        info = np.iinfo(dt)
        if not (np.isfinite(ignore) and ignore == int(ignore) and info.min <= ignore <= info.max):
            return None
        return raw == dt.type(int(ignore))
    if dt.kind == "f":  # numpy compares a float array with a Python float in the array's type
        return raw == dt.type(ignore)
    return raw == ignore


def _layout_rows(raw: np.ndarray, interleave: str, row0: int, row1: int, sel) -> np.ndarray:
    """Rows of a disk-layout array as (rows, samples, nb); only those rows/bands are touched."""
    if interleave == "bsq":  # (B, L, S): one band plane slice per band
        return raw[sel, row0:row1, :].transpose(1, 2, 0)
    if interleave == "bil":  # (L, B, S)
        return raw[row0:row1, sel, :].transpose(0, 2, 1)
    return raw[row0:row1, :, sel]  # bip (L, S, B)


class ReadBuffer:
    """A byte buffer that grows to the largest read asked of it and is then reused, so a
    stream of equal chunks allocates (and faults in) its raw buffer once."""

    def __init__(self):
        self._bytes = np.empty(0, np.uint8)

    def take(self, nbytes: int) -> np.ndarray:
        """A uint8 array of ``nbytes`` (a view of the buffer; its content is undefined)."""
        if self._bytes.size < nbytes:
            self._bytes = np.empty(nbytes, np.uint8)
        return self._bytes[:nbytes]


# Raw bytes read and converted at a time by the streaming path: the raw buffer is one piece,
# not one chunk (bench/bench_read.py: 4 MiB pieces cost no more CPU than whole 16 MB chunks;
# 512 KiB pieces, small enough for a core's L2 cache, cost about 10 % more).
_PIECE_BYTES = 4 << 20
# A positioned read costs about as much as copying this many bytes from the page cache
# (a syscall of a few microseconds): BIL band subsets are read band run by band run only
# when that saves more than the extra calls cost.
_READ_CALL_BYTES = 16 << 10
# Linux accepts at most this many buffers in one preadv call (IOV_MAX).
_IOV_MAX = 1024


def _runs(idx: np.ndarray, contiguous: bool = True,
          max_len: int | None = None) -> list[tuple[int, int, int]]:
    """Split a band index list into runs of consecutive bands, as (k0, k1, band0) with
    ``idx[k0:k1] == band0 + arange(k1 - k0)``; ``contiguous=False`` gives one run per band,
    ``max_len`` splits longer runs."""
    if idx.size == 0:
        return []
    if contiguous:
        breaks = np.flatnonzero(np.diff(idx) != 1) + 1
    else:
        breaks = np.arange(1, idx.size)
    starts = np.concatenate(([0], breaks))
    stops = np.concatenate((breaks, [idx.size]))
    runs = []
    for k0, k1 in zip(starts.tolist(), stops.tolist()):
        step = (k1 - k0) if max_len is None else max_len
        for j in range(k0, k1, step):
            runs.append((j, min(j + step, k1), int(idx[k0]) + (j - k0)))
    return runs


def _bil_by_runs(idx: np.ndarray, line_bytes: int, bands: int, runs=None) -> bool:
    """Whether a BIL band subset is cheaper read run of bands by run, row by row, than as
    whole rows: each read costs ``_READ_CALL_BYTES`` on top of the bytes it moves."""
    runs = _runs(idx, max_len=_IOV_MAX) if runs is None else runs
    return idx.size * line_bytes + len(runs) * _READ_CALL_BYTES < bands * line_bytes


_HAS_PREADV = hasattr(os, "preadv")  # Linux, BSD, recent macOS; not Windows
_SEEK_LOCK = threading.Lock()


def _read_at(fd: int, views: list, offset: int) -> int:
    """Read the file range at ``offset`` into ``views`` (byte memoryviews); bytes read.

    ``os.preadv`` where the platform has it; else ``os.pread`` (one bytes object, copied
    into the views) or, on Windows, ``lseek`` + ``read`` under a lock (no positioned read).
    """
    if _HAS_PREADV:
        return os.preadv(fd, views, offset)
    total = sum(len(v) for v in views)
    if hasattr(os, "pread"):
        data = os.pread(fd, total, offset)
    else:
        with _SEEK_LOCK:  # the file position is shared by every user of the descriptor
            os.lseek(fd, offset, os.SEEK_SET)
            data = os.read(fd, total)
    pos = 0
    for v in views:
        k = min(len(v), len(data) - pos)
        if k <= 0:
            break
        v[:k] = data[pos:pos + k]
        pos += k
    return len(data)


def _pread_segments(fd: int, buf: np.ndarray, segments, path) -> None:
    """Fill parts of ``buf`` (uint8) from the file with positioned reads.

    ``segments`` yields ``(file_offset, pieces)``: the contiguous file range starting at
    ``file_offset`` is scattered, in order, into the ``(buf_offset, length)`` pieces of the
    buffer (at most ``_IOV_MAX``). Short reads are continued.
    """
    mv = memoryview(buf)
    for off, pieces in segments:
        views = [mv[at:at + n] for at, n in pieces]
        total = sum(n for _, n in pieces)
        done = 0
        while True:
            got = _read_at(fd, views, off + done)
            done += got
            if done >= total:
                break
            if got == 0:
                raise InputError(path, f"data file ends at byte {off + done}, before the "
                                       f"end of the {total}-byte block at {off} "
                                       "(was it truncated?)")
            while got >= len(views[0]):  # drop the buffers filled, trim the partial one
                got -= len(views.pop(0))
            views[0] = views[0][got:]


def prefetch_rows(fd: int, offset: int, dtype, interleave: str, shape, row0: int, row1: int,
                  idx: np.ndarray) -> None:
    """Ask the kernel to start reading what :func:`pread_rows` will read for rows
    ``[row0, row1)`` (``posix_fadvise(WILLNEED)``: asynchronous, into the page cache, so it
    does not count in the resident set). A no-op where the platform has no
    ``posix_fadvise`` (macOS, Windows); errors are ignored (it is advice).

    Without it a stream alternates between waiting for the disk and converting: the
    kernel's own read-ahead window (128 KiB by default) is far smaller than a chunk.
    """
    if not hasattr(os, "posix_fadvise") or row1 <= row0 or idx.size == 0:
        return
    lines, samples, bands = (int(v) for v in shape)
    line_bytes = samples * np.dtype(dtype).itemsize
    n = row1 - row0
    if interleave == "bsq":
        ranges = [(offset + (b * lines + row0) * line_bytes, n * line_bytes)
                  for b in np.unique(idx).tolist()]
    elif interleave == "bil" and _bil_by_runs(idx, line_bytes, bands):
        runs = _runs(np.unique(idx))
        if n * len(runs) > 4096:
            return
        ranges = [(offset + ((row0 + i) * bands + b0) * line_bytes, (k1 - k0) * line_bytes)
                  for i in range(n) for k0, k1, b0 in runs]
    else:
        ranges = [(offset + row0 * bands * line_bytes, n * bands * line_bytes)]
    try:
        for off, length in ranges:
            os.posix_fadvise(fd, off, length, os.POSIX_FADV_WILLNEED)
    except OSError:
        pass


def pread_rows(fd: int, offset: int, dtype, interleave: str, shape, row0: int, row1: int,
               sel, idx: np.ndarray, buffer: ReadBuffer | None = None,
               path=None) -> np.ndarray:
    """Rows ``[row0, row1)`` of a raw cube file as (rows, samples, nb), with positioned reads.

    Parameters
    ----------
    fd : int
        An open file descriptor of the data file.
    offset : int
        Byte offset of the image data in the file (ENVI ``header offset``).
    dtype : numpy.dtype
        Element type on disk, with its byte order.
    interleave : {"bsq", "bil", "bip"}
        Layout on disk: bsq (B, L, S), bil (L, B, S), bip (L, S, B).
    shape : (lines, samples, bands)
    row0, row1 : int
        Half-open row range (checked by the caller).
    sel, idx
        The band selection as ``SpectralCube._band_sel`` returns it: ``idx`` the band
        indices (any order, repeats allowed), ``sel`` the same as a slice, or ``idx``.
    buffer : ReadBuffer, optional
        Where the bytes go (reused across calls); a fresh buffer when None.
    path : optional
        The file named in the error if the file turns out shorter than its header says.

    Returns
    -------
    ndarray
        Disk dtype, a view of the buffer with the same shape **and memory order** as the
        memory-map slice ``raw[...sel...]`` it replaces (numpy puts a fancy-indexed band axis
        first in memory; consumers such as ``sam`` pick their BLAS layout from it).

    Notes
    -----
    BIL and BIP: the row range is one contiguous byte range (one read); the bands are then
    taken out of it, except that a BIL subset of few bands is read run of consecutive bands
    by run, row by row, when that moves fewer bytes (see ``_READ_CALL_BYTES``). BSQ: one read
    per selected band (its rows are contiguous); runs of consecutive bands become one read
    when every row is asked for.
    """
    dtype = np.dtype(dtype)
    lines, samples, bands = (int(v) for v in shape)
    isz = dtype.itemsize
    n = int(row1) - int(row0)
    nb = int(idx.size)
    buffer = buffer if buffer is not None else ReadBuffer()
    line_bytes = samples * isz  # one band of one row
    row_bytes = bands * line_bytes
    if interleave == "bsq":
        plane = n * line_bytes  # one band's rows in the buffer
        buf = buffer.take(nb * plane)
        _pread_segments(fd, buf, [
            (offset + (b0 * lines + row0) * line_bytes, [(k0 * plane, (k1 - k0) * plane)])
            for k0, k1, b0 in _runs(idx, contiguous=(n == lines))], path)
        return buf.view(dtype).reshape(nb, n, samples).transpose(1, 2, 0)
    if interleave not in ("bil", "bip"):
        raise ValueError(f"unknown interleave {interleave!r}")
    runs = _runs(idx, max_len=_IOV_MAX)
    by_runs = interleave == "bil" and n > 0 and _bil_by_runs(idx, line_bytes, bands, runs)
    if not by_runs:
        buf = buffer.take(n * row_bytes)
        _pread_segments(fd, buf, [(offset + row0 * row_bytes, [(0, buf.size)])], path)
        if interleave == "bip":
            return buf.view(dtype).reshape(n, samples, bands)[:, :, sel]
        return buf.view(dtype).reshape(n, bands, samples)[:, sel, :].transpose(0, 2, 1)
    buf = buffer.take(n * nb * line_bytes)
    band_first = not isinstance(sel, slice)  # the memory order raw[rows, idx, :] has
    segments = []
    for i in range(n):
        file_row = offset + (row0 + i) * row_bytes
        for k0, k1, b0 in runs:
            if band_first:  # (nb, rows, samples): one buffer per band of the run
                pieces = [((k * n + i) * line_bytes, line_bytes) for k in range(k0, k1)]
            else:  # (rows, nb, samples): the run is contiguous in the buffer too
                pieces = [((i * nb + k0) * line_bytes, (k1 - k0) * line_bytes)]
            segments.append((file_row + b0 * line_bytes, pieces))
    _pread_segments(fd, buf, segments, path)
    if band_first:
        return buf.view(dtype).reshape(nb, n, samples).transpose(1, 2, 0)
    return buf.view(dtype).reshape(n, nb, samples).transpose(0, 2, 1)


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
    from .guard import regular_file

    p = regular_file(path, "cube file")
    if p.suffix.lower() in GEOTIFF_SUFFIXES:
        from .geotiff import open_geotiff

        return open_geotiff(p, **kwargs)
    from .envi import open_envi

    return open_envi(p, **kwargs)
