# SPDX-License-Identifier: GPL-3.0-or-later
"""Checks every reader makes before it hands a file to a library.

* :func:`regular_file` refuses what is not a regular file (a FIFO would block ``open`` for
  ever, a device would be read without end) before anything opens it.
* :func:`check_counts` compares a header's element count x record size with the bytes the file
  holds, *before* a library allocates or loops over that count (a LAS header saying 0xFFFFFFFF
  VLRs makes laspy loop for minutes and grow by gigabytes).
* :func:`las_header_check` applies that to the fixed LAS header (VLRs, EVLRs, points).
* :func:`library_errors` turns the exceptions a reading library raises for a damaged file
  (``struct.error``, ``lazrs.LazrsError``, ``tifffile.TiffFileError``, ...) into the project's
  one-line :class:`~core.errors.InputError` naming the file. Only exception types that mean
  "this file is damaged" are caught; a bug in the project still gives a traceback.
* :func:`captured_log` collects what a library logs about a damaged file (tifffile logs
  instead of raising) so that the reader can refuse the file with one line.
"""

from __future__ import annotations

import logging
import os
import stat
import struct
from contextlib import contextmanager
from pathlib import Path

from ..errors import InputError

__all__ = ["regular_file", "check_counts", "las_header_check", "library_errors",
           "captured_log", "damage_exceptions"]

LAS_VLR_HEADER_BYTES = 54  # LAS 1.0-1.4: a VLR's header before its payload
LAS_EVLR_HEADER_BYTES = 60  # LAS 1.4 extended VLR header


def regular_file(path, what: str = "file") -> Path:
    """``path`` as a Path if it is an existing regular file (symlinks followed).

    Raises
    ------
    InputError
        Missing, a folder, or not a regular file (FIFO, socket, character/block device).
    """
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise InputError(p, f"{what} does not exist") from None
    except OSError as exc:
        raise InputError(p, f"cannot read: {exc.strerror or exc}") from None
    mode = st.st_mode
    if stat.S_ISDIR(mode):
        raise InputError(p, f"is a folder, not a {what}")
    if not stat.S_ISREG(mode):
        kind = ("a FIFO (named pipe)" if stat.S_ISFIFO(mode) else
                "a character device" if stat.S_ISCHR(mode) else
                "a block device" if stat.S_ISBLK(mode) else
                "a socket" if stat.S_ISSOCK(mode) else "not a regular file")
        raise InputError(p, f"is {kind}, not a regular {what}; give a file on disk")
    return p


def check_counts(path, count: int, record_bytes: int, available_bytes: int, what: str) -> None:
    """Refuse a header count whose records cannot fit in the bytes available.

    Parameters
    ----------
    count : int
        Number of records the header announces.
    record_bytes : int
        Smallest size of one record on disk.
    available_bytes : int
        Bytes of the file that can hold them.
    what : str
        E.g. ``"variable-length records"``; used in the message.
    """
    need = int(count) * int(record_bytes)
    if count < 0 or need > available_bytes:
        raise InputError(path, f"the file is shorter than its header says: {count:,} {what} "
                               f"need at least {need:,} bytes, the file has room for "
                               f"{max(int(available_bytes), 0):,} (damaged header or truncated "
                               "file)")


def las_header_check(path) -> None:
    """Check a LAS/LAZ public header's counts against the file size before laspy reads it.

    Checks: the file holds the header; ``number of VLRs`` x 54 bytes fits between the header and
    ``offset to point data``; the offset is inside the file; for LAS 1.4 the EVLRs fit after
    their start; for uncompressed LAS the points fit after the offset.
    """
    p = Path(path)
    size = p.stat().st_size
    with open(p, "rb") as fh:
        head = fh.read(375)
    if len(head) < 227 or head[:4] != b"LASF":
        raise InputError(p, "not a LAS/LAZ file (no 'LASF' signature or a header shorter than "
                            "227 bytes)")
    minor = head[25]
    header_size, = struct.unpack_from("<H", head, 94)
    offset_points, n_vlr = struct.unpack_from("<II", head, 96)
    point_format, record_len = head[104], struct.unpack_from("<H", head, 105)[0]
    n_points, = struct.unpack_from("<I", head, 107)
    if minor > 4:
        raise InputError(p, f"LAS version 1.{minor} is not a LAS version (1.0-1.4)")
    if header_size < 227 or header_size > size:
        raise InputError(p, f"header size {header_size} is outside 227-{size} bytes")
    if offset_points > size:
        raise InputError(p, f"offset to point data {offset_points:,} is beyond the end of the "
                            f"file ({size:,} bytes): truncated or damaged")
    check_counts(p, n_vlr, LAS_VLR_HEADER_BYTES, offset_points - header_size,
                 "variable-length records")
    if minor >= 4 and len(head) >= 375 and header_size >= 375:
        evlr_start, n_evlr = struct.unpack_from("<QI", head, 235)
        n_points, = struct.unpack_from("<Q", head, 247)
        if n_evlr:
            check_counts(p, n_evlr, LAS_EVLR_HEADER_BYTES, size - evlr_start,
                         "extended variable-length records")
    compressed = bool(point_format & 0x80) or p.suffix.lower() == ".laz"
    if not compressed and record_len:
        check_counts(p, n_points, record_len, size - offset_points, "points")
    if compressed:
        _laz_chunk_table_check(p, offset_points, n_points, size)


def _laz_chunk_table_check(p: Path, offset_points: int, n_points: int, size: int) -> None:
    """The LAZ chunk table (LASzip: an int64 offset at the start of the point data, then
    version and chunk count, uint32) must lie inside the file and count no more chunks than
    there are bytes of point data or points: lazrs allocates an entry per chunk before reading
    (a damaged count asked for 40 GB and aborted the interpreter)."""
    if offset_points + 8 > size:
        raise InputError(p, "LAZ point data is missing (the file ends at the chunk table offset)")
    with open(p, "rb") as fh:
        fh.seek(offset_points)
        table, = struct.unpack("<q", fh.read(8))
        if table == -1:
            return  # written in streaming mode: no table (lazrs reads chunk by chunk)
        if not offset_points + 8 <= table <= size - 8:
            raise InputError(p, f"LAZ chunk table offset {table:,} is outside the file "
                                f"({size:,} bytes): truncated or damaged")
        fh.seek(table)
        _version, n_chunks = struct.unpack("<II", fh.read(8))
    most = min(table - offset_points - 8, max(int(n_points), 1))
    if n_chunks > most:
        raise InputError(p, f"LAZ chunk table counts {n_chunks:,} chunks, more than the "
                            f"{most:,} the point data can hold: truncated or damaged")


def damage_exceptions() -> tuple[type[BaseException], ...]:
    """Exception types that the reading libraries raise for a damaged or foreign file."""
    import zlib

    types: list[type[BaseException]] = [struct.error, EOFError, UnicodeDecodeError, zlib.error]
    try:
        import lazrs

        types.append(lazrs.LazrsError)
    except ImportError:  # pragma: no cover - lazrs is a dependency
        pass
    try:
        import laspy

        types.append(laspy.errors.LaspyException)
    except ImportError:  # pragma: no cover
        pass
    try:
        import tifffile

        types.append(tifffile.TiffFileError)
    except ImportError:  # pragma: no cover
        pass
    try:
        import plyfile

        types.append(plyfile.PlyParseError)
        if hasattr(plyfile, "PlyElementParseError"):
            types.append(plyfile.PlyElementParseError)
        if hasattr(plyfile, "PlyHeaderParseError"):
            types.append(plyfile.PlyHeaderParseError)
    except ImportError:  # pragma: no cover
        pass
    try:
        from spectral.io import envi as spy_envi

        types += [spy_envi.FileNotAnEnviHeader, spy_envi.EnviHeaderParsingError]
    except ImportError:  # pragma: no cover
        pass
    return tuple(types)


# What a parsing library raises from deep inside when a file's bytes are not what its format
# says (a tag count used as a slice, a truncated table indexed): caught only around the
# library's own parse call (``library_errors(..., parsing=True)``), never around project code.
PARSE_ERRORS = (TypeError, ValueError, IndexError, KeyError, OverflowError, ZeroDivisionError)


@contextmanager
def library_errors(path, what: str, parsing: bool = False):
    """Turn a library's damaged-file exceptions into ``InputError(path, ...)``.

    ``what`` names the format (``"LAS/LAZ file"``). ``OSError`` becomes "cannot read: ...";
    an ``InputError`` raised inside passes unchanged. ``parsing=True`` (the block is a single
    call of the library that parses the file) also converts :data:`PARSE_ERRORS`.
    """
    caught = damage_exceptions() + (PARSE_ERRORS if parsing else ())
    try:
        yield
    except InputError:
        raise
    except caught as exc:
        text = " ".join(str(exc).split())[:200] or type(exc).__name__
        raise InputError(path, f"not a readable {what} ({text})") from None
    except MemoryError:
        raise InputError(path, f"not a readable {what}: its header asks for more memory than "
                               "there is (damaged header?)") from None
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror or exc}") from None


class _Collect(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(" ".join(record.getMessage().split()))


@contextmanager
def captured_log(name: str):
    """Collect the WARNING+ messages of logger ``name`` (not printed) into the yielded list."""
    log = logging.getLogger(name)
    handler = _Collect()
    old_propagate, old_level = log.propagate, log.level
    log.addHandler(handler)
    log.propagate = False
    log.setLevel(logging.WARNING)
    try:
        yield handler.messages
    finally:
        log.removeHandler(handler)
        log.propagate = old_propagate
        log.setLevel(old_level)
