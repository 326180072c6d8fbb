# SPDX-License-Identifier: GPL-3.0-or-later
"""ENVI raster cubes: header reading (Spectral Python's parser), lazy memory-mapped cubes,
and a streaming, atomic writer.

The header text is parsed by ``spectral.io.envi.read_envi_header``; everything after that
(mandatory-key checks, data types, units, scale, map info) is done here because Spectral
Python's own ``open`` raises its exceptions (not the project's one-line InputError), needs
``byte order`` (real files omit it), and does not convert units. The memory map is built
here so that only the rows and bands asked for are ever read.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from ..errors import InputError
from . import georef
from .atomic import atomic_output
from .cube import ENVI_DATA_SUFFIXES, ReadBuffer, SpectralCube, pread_rows

__all__ = [
    "EnviHeader",
    "EnviCube",
    "ENVI_DTYPES",
    "read_header",
    "open_envi",
    "write_envi",
    "find_header",
    "find_data_file",
    "wavelength_factor",
    "to_nanometres",
]

#: ENVI ``data type`` code -> numpy type (byte order applied separately).
ENVI_DTYPES = {
    1: np.uint8,
    2: np.int16,
    3: np.int32,
    4: np.float32,
    5: np.float64,
    6: np.complex64,
    9: np.complex128,
    12: np.uint16,
    13: np.uint32,
    14: np.int64,
    15: np.uint64,
}
_DTYPE_TO_ENVI = {np.dtype(v).newbyteorder("<"): k for k, v in ENVI_DTYPES.items()}

MANDATORY_KEYS = ("samples", "lines", "bands", "data type", "interleave")
INTERLEAVES = ("bsq", "bil", "bip")
# Data-file suffixes tried beside a header, in this order (also upper case).
DATA_SUFFIXES = ("",) + ENVI_DATA_SUFFIXES

_NM_UNITS = {"nm", "nanometers", "nanometer", "nanometres", "nanometre"}
_UM_UNITS = {"um", "µm", "micrometers", "micrometer", "micrometres", "micrometre",
             "microns", "micron"}
_MM_UNITS = {"mm", "millimeters", "millimeter", "millimetres", "millimetre"}
_UNKNOWN_UNITS = {"", "unknown", "none"}


@dataclass(frozen=True, eq=False)
class EnviHeader:
    """An ENVI header, validated, in project units.

    ``wavelengths_nm``/``fwhm_nm``/``bad_bands`` have one value per band (per *sample*
    for a spectral library, whose spectra run along the samples axis).
    ``scale``/``offset`` give physical = raw / scale + offset (see :func:`read_header`).
    ``fields`` holds every header key as Spectral Python parsed it.
    """

    path: Path
    samples: int
    lines: int
    bands: int
    data_type: int
    interleave: str
    byte_order: int
    header_offset: int
    dtype: np.dtype
    file_type: str = "ENVI Standard"
    description: str | None = None
    wavelengths_nm: np.ndarray | None = None
    fwhm_nm: np.ndarray | None = None
    bad_bands: np.ndarray | None = None
    wavelength_units: str | None = None
    wavelength_rule: str = "no wavelengths"
    scale: float | np.ndarray = 1.0
    offset: float | np.ndarray = 0.0
    reflectance_scale_factor: float | None = None
    ignore_value: float | None = None
    radiance_scale_factor: float | None = None
    transform: georef.Affine | None = None
    map_info: str | None = None
    band_names: list[str] | None = None
    spectra_names: list[str] | None = None
    fields: dict = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    @property
    def is_library(self) -> bool:
        return "library" in self.file_type.lower()

    @property
    def data_bytes(self) -> int:
        """Bytes of image data the header describes (without the header offset)."""
        return self.samples * self.lines * self.bands * self.dtype.itemsize


# -- locating files ------------------------------------------------------------------------
def find_header(path) -> Path:
    """The .hdr of an ENVI file given the header itself or its data file.

    Tries ``name.hdr`` (``cube.img.hdr``) then the same stem (``cube.hdr``), both cases.
    """
    from .guard import regular_file

    p = regular_file(path)
    if p.suffix.lower() == ".hdr":
        return p
    for cand in (p.with_name(p.name + ".hdr"), p.with_name(p.name + ".HDR"),
                 p.with_suffix(".hdr"), p.with_suffix(".HDR")):
        if cand.is_file() and cand != p:
            return cand
    raise InputError(p, "no ENVI header (.hdr) beside this file")


def find_data_file(hdr_path) -> Path:
    """The data file beside an ENVI header: same stem with no suffix or a known suffix."""
    hdr = Path(hdr_path)
    base = hdr.with_suffix("")
    tried = []
    for suf in DATA_SUFFIXES:
        for s in (suf, suf.upper()) if suf else (suf,):
            cand = base.with_name(base.name + s)
            tried.append(cand.name)
            if cand.is_file():
                return cand
    raise InputError(hdr, "no data file beside the header (looked for "
                          + ", ".join(dict.fromkeys(tried)) + ")")


# -- header --------------------------------------------------------------------------------
def _spy_read_header(hdr: Path) -> dict:
    from spectral.io import envi as spy_envi

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # SPy warns when it lower-cases keys
            return spy_envi.read_envi_header(str(hdr))
    except spy_envi.FileNotAnEnviHeader:
        raise InputError(hdr, "not an ENVI header (the first line must be 'ENVI')") from None
    except spy_envi.EnviHeaderParsingError:
        raise InputError(hdr, "malformed ENVI header (a '{' list is not closed?)") from None
    except UnicodeDecodeError:
        raise InputError(hdr, "not an ENVI header (binary content)") from None
    except OSError as exc:
        raise InputError(hdr, f"cannot read: {exc.strerror or exc}") from None


def _int_key(hdr: Path, fields: dict, key: str, default=None, minimum: int = 1) -> int:
    if key not in fields:
        if default is None:
            raise InputError(hdr, f"header has no '{key}' (mandatory)")
        return default
    raw = fields[key]
    try:
        value = int(str(raw).strip())
    except ValueError:
        raise InputError(hdr, f"'{key}' must be an integer, got {raw!r}") from None
    if value < minimum:
        raise InputError(hdr, f"'{key}' must be >= {minimum}, got {value}")
    return value


def _float_key(hdr: Path, fields: dict, key: str) -> float | None:
    if key not in fields:
        return None
    raw = fields[key]
    try:
        return float(str(raw).strip())
    except ValueError:
        raise InputError(hdr, f"'{key}' must be a number, got {raw!r}") from None


def _float_list(hdr: Path, fields: dict, key: str, count: int, what: str) -> np.ndarray | None:
    if key not in fields:
        return None
    raw = fields[key]
    items = [raw] if isinstance(raw, str) else list(raw)
    items = [str(v).strip() for v in items if str(v).strip() != ""]
    if not items:
        return None
    try:
        values = np.array([float(v) for v in items], dtype=np.float64)
    except ValueError as exc:
        raise InputError(hdr, f"'{key}' has a value that is not a number ({exc})") from None
    if not np.isfinite(values).all():
        k = int(np.flatnonzero(~np.isfinite(values))[0])
        raise InputError(hdr, f"'{key}' value {k + 1} is {items[k]!r}, not a finite number")
    if values.size != count:
        raise InputError(hdr, f"'{key}' has {values.size} values but the file has {count} {what}")
    return values


def wavelength_factor(units: str | None, values: np.ndarray | None) -> tuple[float | None, str]:
    """Factor to nanometres for an ENVI ``wavelength units`` value, and the rule used.

    Rules: nm-like units -> 1; micrometre-like -> 1000; millimetre -> 1e6; missing or
    "Unknown" -> decided by the values: all below 100 means micrometres (no sensor band
    centre in nm is below 100, none in um above it), otherwise nanometres. Other units
    ("Index", "Data Value", wavenumber, GHz...) are not wavelengths: factor None.
    """
    u = (units or "").strip().lower()
    if u in _NM_UNITS:
        return 1.0, f"units '{units}'"
    if u in _UM_UNITS:
        return 1000.0, f"units '{units}' (x1000 to nm)"
    if u in _MM_UNITS:
        return 1.0e6, f"units '{units}' (x1e6 to nm)"
    if u in _UNKNOWN_UNITS:
        what = "no wavelength units" if not u else f"units '{units}'"
        if values is not None and values.size and np.nanmax(values) < 100.0:
            return 1000.0, f"{what}: values < 100 taken as micrometres"
        return 1.0, f"{what}: values >= 100 taken as nanometres"
    return None, f"units '{units}' are not wavelengths (ignored)"


def to_nanometres(units: str | None, wavelengths_raw, fwhm_raw, source=None):
    """Band centres and widths in nm, from values in the file's ``units`` (the rules of
    :func:`wavelength_factor`). Shared by the ENVI and GeoTIFF readers; units that are not
    wavelengths drop both arrays.

    Returns
    -------
    (wavelengths_nm or None, fwhm_nm or None, rule)

    Raises
    ------
    InputError
        Naming ``source``: a FWHM that is not positive (a Gaussian band response needs a
        width; a zero is not "unknown").
    """
    if wavelengths_raw is None and fwhm_raw is None:
        return None, None, "no wavelengths"
    factor, rule = wavelength_factor(units, wavelengths_raw)
    if factor is None:
        return None, None, rule
    if fwhm_raw is not None and not np.all(fwhm_raw > 0):
        k = int(np.flatnonzero(~(fwhm_raw > 0))[0])
        raise InputError(source, f"'fwhm' of band {k + 1} is {fwhm_raw[k]:g}; band widths must "
                                 "be > 0 (leave the key out when they are unknown)")
    if wavelengths_raw is not None:
        wl_raw = np.asarray(wavelengths_raw, dtype=np.float64)
        with np.errstate(over="ignore"):
            wl_nm = wl_raw * factor
        bad = ~(np.isfinite(wl_nm) & (wl_nm > 0))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise InputError(source, f"'wavelength' of band {k + 1} is {wl_raw[k]:g}; a band "
                                     "centre must be a positive wavelength")
    return (None if wavelengths_raw is None else wavelengths_raw * factor,
            None if fwhm_raw is None else fwhm_raw * factor, rule)


def read_header(path) -> EnviHeader:
    """Read and validate an ENVI header (given the .hdr or its data file).

    Mandatory keys: samples, lines, bands, data type, interleave. ``byte order`` defaults to
    0 (little-endian) and ``header offset`` to 0. Wavelengths are converted to nm (see
    :func:`wavelength_factor`); ``bbl`` 0 marks a bad band. Physical values are
    ``(raw * gain + offset) / reflectance scale factor`` (or ``/ radiance scale factor``; a
    header giving both is refused) where gain/offset are the optional ``data gain
    values``/``data offset values`` (as GDAL applies them).

    Raises
    ------
    InputError
        Naming the header and the problem: missing or bad key, unknown data type or
        interleave, a per-band list whose length differs from the band count, unsupported
        frame offsets, a bad ``map info``.
    """
    hdr = find_header(path)
    f = _spy_read_header(hdr)
    for key in MANDATORY_KEYS:
        if key not in f:
            raise InputError(hdr, f"header has no '{key}' (mandatory)")
    samples = _int_key(hdr, f, "samples")
    lines = _int_key(hdr, f, "lines")
    bands = _int_key(hdr, f, "bands")
    data_type = _int_key(hdr, f, "data type")
    if data_type not in ENVI_DTYPES:
        codes = ", ".join(str(k) for k in ENVI_DTYPES)
        raise InputError(hdr, f"unknown data type {data_type} (ENVI types: {codes})")
    interleave = str(f["interleave"]).strip().lower()
    if interleave not in INTERLEAVES:
        raise InputError(hdr, f"unknown interleave {f['interleave']!r} (bsq, bil or bip)")
    byte_order = _int_key(hdr, f, "byte order", default=0, minimum=0)
    if byte_order not in (0, 1):
        raise InputError(hdr, f"'byte order' must be 0 or 1, got {byte_order}")
    header_offset = _int_key(hdr, f, "header offset", default=0, minimum=0)
    for key in ("major frame offsets", "minor frame offsets"):
        if key in f:
            vals = f[key] if isinstance(f[key], list) else [f[key]]
            if any(str(v).strip() not in ("", "0") for v in vals):
                raise InputError(hdr, f"'{key}' are not supported")
    dtype = np.dtype(ENVI_DTYPES[data_type]).newbyteorder(">" if byte_order else "<")
    file_type = str(f.get("file type", "ENVI Standard")).strip() or "ENVI Standard"
    is_library = "library" in file_type.lower()
    # a spectral library stores one spectrum per line, wavelengths along the samples
    n_spec, what = (samples, "samples (library wavelengths)") if is_library else (bands, "bands")

    wl = _float_list(hdr, f, "wavelength", n_spec, what)
    units = f.get("wavelength units")
    units = None if units is None else str(units).strip()
    fwhm = _float_list(hdr, f, "fwhm", n_spec, what)
    wl, fwhm, rule = to_nanometres(units, wl, fwhm, hdr)
    bbl = _float_list(hdr, f, "bbl", n_spec, what)
    if bbl is not None and not np.isin(bbl, (0.0, 1.0)).all():
        raise InputError(hdr, "'bbl' values must be 1 (good band) or 0 (bad band)")
    bad = None if bbl is None else (bbl == 0)

    rsf = _float_key(hdr, f, "reflectance scale factor")
    if rsf is not None and not (np.isfinite(rsf) and rsf > 0):
        raise InputError(hdr, f"'reflectance scale factor' must be > 0, got {rsf}")
    radsf = _float_key(hdr, f, "radiance scale factor")
    if radsf is not None and not (np.isfinite(radsf) and radsf > 0):
        raise InputError(hdr, f"'radiance scale factor' must be > 0, got {radsf}")
    if rsf is not None and radsf is not None:
        raise InputError(hdr, "gives both 'reflectance scale factor' and 'radiance scale "
                              "factor'; a cube holds one quantity")
    gain = _float_list(hdr, f, "data gain values", bands, "bands")
    off = _float_list(hdr, f, "data offset values", bands, "bands")
    r = rsf if rsf is not None else (1.0 if radsf is None else radsf)
    if gain is not None and np.any(gain == 0):
        raise InputError(hdr, "'data gain values' contains a zero gain")
    scale = r if gain is None else _maybe_scalar(r / gain)
    offset = 0.0 if off is None else _maybe_scalar(off / r)
    ignore = _float_key(hdr, f, "data ignore value")

    transform = None
    map_info = None
    if "map info" in f:
        mi = f["map info"]
        map_info = "{" + ", ".join(mi) + "}" if isinstance(mi, list) else str(mi)
        try:
            transform = georef.from_envi_map_info(mi)
        except ValueError as exc:
            raise InputError(hdr, f"bad 'map info': {exc}") from None

    notes = []
    band_names = _str_list(f.get("band names"))
    if band_names is not None and len(band_names) != bands:
        notes.append(f"'band names' has {len(band_names)} names for {bands} bands (ignored)")
        band_names = None
    spectra_names = _str_list(f.get("spectra names"))
    desc = f.get("description")
    return EnviHeader(
        path=hdr, samples=samples, lines=lines, bands=bands, data_type=data_type,
        interleave=interleave, byte_order=byte_order, header_offset=header_offset,
        dtype=dtype, file_type=file_type,
        description=None if desc is None else " ".join(str(desc).split()),
        wavelengths_nm=wl, fwhm_nm=fwhm, bad_bands=bad, wavelength_units=units,
        wavelength_rule=rule, scale=scale, offset=offset, reflectance_scale_factor=rsf,
        radiance_scale_factor=radsf, ignore_value=ignore, transform=transform, map_info=map_info, band_names=band_names,
        spectra_names=spectra_names, fields=dict(f), warnings=tuple(notes),
    )


def _maybe_scalar(v: np.ndarray):
    """A per-band array that is constant becomes a float."""
    v = np.asarray(v, dtype=np.float64)
    return float(v[0]) if v.size and np.all(v == v[0]) else v


def _str_list(value) -> list[str] | None:
    if value is None:
        return None
    items = [value] if isinstance(value, str) else list(value)
    items = [str(v).strip() for v in items]
    if items and items[-1] == "":  # a trailing comma before '}'
        items = items[:-1]
    return items or None


# -- cube ----------------------------------------------------------------------------------
def memmap_data(header: EnviHeader, data_path: Path) -> np.memmap:
    """Memory-map an ENVI data file in disk layout after checking its size.

    Layouts: bsq (bands, lines, samples), bil (lines, bands, samples), bip (lines, samples,
    bands).
    """
    L, S, B = header.lines, header.samples, header.bands
    shape = {"bsq": (B, L, S), "bil": (L, B, S), "bip": (L, S, B)}[header.interleave]
    need = header.header_offset + header.data_bytes
    from .guard import regular_file

    size = regular_file(data_path, "data file").stat().st_size
    if size < need:
        raise InputError(
            data_path,
            f"data file is {size} bytes but the header {header.path.name} needs {need} "
            f"({L} lines x {S} samples x {B} bands x {header.dtype.itemsize} bytes"
            f" + {header.header_offset} header offset)")
    try:
        return np.memmap(data_path, dtype=header.dtype, mode="r", offset=header.header_offset,
                         shape=shape)
    except (ValueError, OSError) as exc:  # mmap's "length greater than file size" and kin
        raise InputError(data_path, f"cannot map the data file ({exc})") from None


class EnviCube(SpectralCube):
    """A lazily read ENVI cube (see :class:`cube.SpectralCube`). ``header`` is the
    :class:`EnviHeader`, ``data_path`` the binary file.

    Rows (``read_rows``, ``iter_row_chunks``) are read with positioned reads on a file
    handle the cube keeps open, so streaming a swath does not grow the resident set;
    ``read_pixels`` and ``raw`` use the memory map.
    """

    def __init__(self, header: EnviHeader, data_path: Path, path: Path | None = None):
        super().__init__()
        self.header = header
        self.data_path = data_path
        self.path = Path(path) if path is not None else header.path
        self.lines, self.samples, self.bands = header.lines, header.samples, header.bands
        self.interleave = header.interleave
        self.dtype = header.dtype
        self.wavelengths_nm = header.wavelengths_nm
        self.fwhm_nm = header.fwhm_nm
        self.bad_bands = header.bad_bands
        self.scale = header.scale
        self.offset = header.offset
        self.ignore_value = header.ignore_value
        self.transform = header.transform
        self.band_names = header.band_names
        self.metadata = {
            "format": "ENVI",
            "header": str(header.path),
            "data_file": str(data_path),
            "file_type": header.file_type,
            "data_type": header.data_type,
            "byte_order": header.byte_order,
            "header_offset": header.header_offset,
            "wavelength_units": header.wavelength_units,
            "wavelength_rule": header.wavelength_rule,
            "reflectance_scale_factor": header.reflectance_scale_factor,
            "radiance_scale_factor": header.radiance_scale_factor,
            "map_info": header.map_info,
            "description": header.description,
            "warnings": list(header.warnings),
            "fields": header.fields,
        }
        self.raw = memmap_data(header, data_path)
        self._open_positioned(data_path, header.header_offset, header.dtype)


def open_envi(path) -> EnviCube:
    """Open an ENVI cube lazily from its .hdr or its data file.

    Raises
    ------
    InputError
        Bad header (see :func:`read_header`), missing or short data file, or a spectral
        library (use ``spectra.read_envi_library``).
    """
    p = Path(path)
    header = read_header(p)
    if header.is_library:
        raise InputError(p, "is an ENVI spectral library, not an image cube")
    data = p if p.suffix.lower() != ".hdr" else find_data_file(header.path)
    return EnviCube(header, data, path=p)


# -- writer --------------------------------------------------------------------------------
def envi_paths(path, data_suffix: str = ".img") -> tuple[Path, Path]:
    """(header, data) paths for a writer target: ``x.hdr`` -> ``x.img``; ``x.bsq`` -> ``x.hdr``;
    ``x`` (no suffix) -> data ``x`` and header ``x.hdr``."""
    p = Path(path)
    if p.suffix.lower() == ".hdr":
        return p, p.with_suffix(data_suffix)
    if p.suffix == "":
        return p.with_name(p.name + ".hdr"), p
    return p.with_suffix(".hdr"), p


def _format_header_value(v):
    if isinstance(v, (list, tuple, np.ndarray)):
        return [repr(float(x)) if isinstance(x, (float, np.floating)) else str(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    return v


def write_header(path, fields: dict, is_library: bool = False) -> None:
    """Write an ENVI header with Spectral Python's writer (not atomic by itself).

    Lists are written as ``{a, b}``; commas inside list items become '-' (ENVI lists cannot
    escape them).
    """
    from spectral.io import envi as spy_envi

    spy_envi.write_envi_header(str(path), {k: _format_header_value(v) for k, v in fields.items()
                                           if v is not None}, is_library=is_library)


def _chunks(data, rows_per_chunk: int = 256):
    """Yield (rows, samples, bands) blocks from an array or an iterable of blocks."""
    if isinstance(data, np.ndarray):
        a = data[:, :, None] if data.ndim == 2 else data
        if a.ndim != 3:
            raise ValueError("write_envi needs a (lines, samples, bands) array")
        for r in range(0, a.shape[0], rows_per_chunk):
            yield a[r:r + rows_per_chunk]
        return
    for item in data:
        if isinstance(item, tuple) and len(item) == 2 and np.ndim(item[0]) == 0:
            item = item[1]  # (row0, block) as iter_row_chunks yields
        b = np.asarray(item)
        if b.ndim == 2:
            b = b[:, :, None]
        if b.ndim != 3:
            raise ValueError("each chunk must be (rows, samples, bands)")
        yield b


def _encode(block: np.ndarray, disk: np.dtype, physical: bool, rsf, ignore) -> np.ndarray:
    """Block -> disk dtype. physical=True applies the scale factor, NaN -> ignore value and
    rounds/clips for integer types."""
    is_int = np.issubdtype(disk, np.integer)
    if physical:
        b = np.asarray(block, dtype=np.float64)
        if rsf is not None:
            b = b * rsf
        nan = ~np.isfinite(b)
        if is_int:
            info = np.iinfo(disk)
            b = np.clip(np.rint(np.where(nan, 0, b)), info.min, info.max)
        if nan.any():
            if ignore is None:
                if is_int:
                    raise ValueError("NaN in the data: give data_ignore_value for an integer type")
            else:
                b = np.where(nan, ignore, b)
        return b.astype(disk)
    if is_int and np.issubdtype(block.dtype, np.floating) and not np.all(np.isfinite(block)):
        raise ValueError("NaN/inf in the data for an integer type (use physical=True with "
                         "data_ignore_value)")
    return block.astype(disk, copy=False)


def write_envi(
    path,
    data,
    *,
    interleave: str = "bsq",
    dtype=None,
    byte_order: int = 0,
    wavelengths_nm=None,
    fwhm_nm=None,
    bad_bands=None,
    transform: georef.Affine | None = None,
    map_info: str | None = None,
    map_info_kwargs: dict | None = None,
    reflectance_scale_factor: float | None = None,
    data_ignore_value: float | None = None,
    description: str | None = None,
    band_names=None,
    lines: int | None = None,
    physical: bool = False,
    data_suffix: str = ".img",
    extra_fields: dict | None = None,
) -> Path:
    """Write an ENVI cube (data file + .hdr) atomically, from an array or row chunks.

    Parameters
    ----------
    path : path-like
        ``x.hdr`` (data ``x.img``, see ``data_suffix``), ``x.bsq``/``x.img``/... (header
        ``x.hdr``) or ``x`` without suffix (header ``x.hdr``).
    data : ndarray (lines, samples, bands) or iterable of (rows, samples, bands) blocks
        Blocks may also be ``(row0, block)`` pairs as ``SpectralCube.iter_row_chunks``
        yields, so a generator can stream a swath of any length; memory stays one block.
    interleave : {"bsq", "bil", "bip"}
    dtype : numpy dtype, optional
        Any ENVI type (uint8, int16, int32, float32, float64, complex64, complex128,
        uint16, uint32, int64, uint64). Default: the array's dtype, float32 for chunks.
    byte_order : {0, 1}
        0 little-endian, 1 big-endian.
    wavelengths_nm, fwhm_nm, bad_bands : optional, one value per band
        Written in nanometres (``wavelength units = Nanometers``); ``bbl`` = 0 for bad.
    transform : Affine, optional
        Written as ``map info`` (``map_info_kwargs`` go to ``georef.to_envi_map_info``,
        e.g. projection="UTM", zone=33, datum="WGS-84"); ``map_info`` gives the text itself.
    reflectance_scale_factor, data_ignore_value, description, band_names : optional
    lines : int, optional
        Total lines when streaming chunks into BSQ (avoids a scratch copy).
    physical : bool
        False (default): values are raw disk values. True: values are physical as
        ``read_rows`` returns them; they are multiplied by the reflectance scale factor,
        NaN become ``data_ignore_value`` and integer types are rounded and clipped.
    extra_fields : dict, optional
        More header keys written verbatim.

    Returns
    -------
    pathlib.Path
        The header path. The data file is renamed into place first, the .hdr last.
    """
    interleave = interleave.lower()
    if interleave not in INTERLEAVES:
        raise ValueError(f"interleave must be bsq, bil or bip, got {interleave!r}")
    if byte_order not in (0, 1):
        raise ValueError("byte_order must be 0 or 1")
    if dtype is None:
        dtype = data.dtype if isinstance(data, np.ndarray) else np.float32
    base = np.dtype(dtype).newbyteorder("<")
    if base not in _DTYPE_TO_ENVI:
        raise ValueError(f"dtype {np.dtype(dtype)} has no ENVI data type")
    disk = base.newbyteorder(">" if byte_order else "<")
    if isinstance(data, np.ndarray):
        lines = data.shape[0]
    hdr_path, data_path = envi_paths(path, data_suffix)

    with atomic_output(data_path, hdr_path) as (tmp_data, tmp_hdr):
        shape = _write_data(tmp_data, _chunks(data), disk, interleave, lines, physical,
                            reflectance_scale_factor, data_ignore_value)
        L, S, B = shape
        fields = {
            "description": description,
            "samples": S, "lines": L, "bands": B, "header offset": 0,
            "file type": "ENVI Standard", "data type": _DTYPE_TO_ENVI[base],
            "interleave": interleave, "byte order": byte_order,
        }
        if reflectance_scale_factor is not None:
            fields["reflectance scale factor"] = float(reflectance_scale_factor)
        if map_info is None and transform is not None:
            map_info = georef.to_envi_map_info(transform, **(map_info_kwargs or {}))
        fields["map info"] = map_info
        if wavelengths_nm is not None:
            fields["wavelength units"] = "Nanometers"
            fields["wavelength"] = _per_band(wavelengths_nm, B, "wavelengths_nm")
        if fwhm_nm is not None:
            fields["fwhm"] = _per_band(fwhm_nm, B, "fwhm_nm")
        if bad_bands is not None:
            fields["bbl"] = [0 if b else 1 for b in _per_band(bad_bands, B, "bad_bands", bool)]
        if data_ignore_value is not None:
            fields["data ignore value"] = float(data_ignore_value)
        if band_names is not None:
            names = [str(n) for n in band_names]
            if len(names) != B:
                raise ValueError(f"band_names has {len(names)} names for {B} bands")
            fields["band names"] = names
        fields.update(extra_fields or {})
        write_header(tmp_hdr, fields)
    return hdr_path


def _per_band(values, nb: int, name: str, kind=float) -> list:
    v = np.asarray(values).ravel()
    if v.size != nb:
        raise ValueError(f"{name} has {v.size} values for {nb} bands")
    return [kind(x) for x in v]


def _pwrite_all(fd: int, data: np.ndarray, offset: int) -> None:
    """Write a C-contiguous array's bytes at ``offset`` (continuing short writes)."""
    mv = memoryview(data.reshape(-1).view(np.uint8))
    done = 0
    while done < mv.nbytes:
        done += os.pwrite(fd, mv[done:], offset + done)


def _write_bsq_rows(fd: int, band_first: np.ndarray, row0: int, lines: int) -> None:
    """Write a (bands, rows, samples) block of a BSQ file with ``lines`` lines at ``row0``:
    one positioned write per band (its rows are contiguous in the band's plane)."""
    nb, n, samples = band_first.shape
    line_bytes = samples * band_first.dtype.itemsize
    for b in range(nb):
        _pwrite_all(fd, band_first[b], (b * lines + row0) * line_bytes)


def _write_data(tmp: Path, chunks: Iterable[np.ndarray], disk: np.dtype, interleave: str,
                lines: int | None, physical: bool, rsf, ignore) -> tuple[int, int, int]:
    """Stream chunks to ``tmp`` in the requested interleave; return (lines, samples, bands).

    Everything is written with file writes (BSQ: positioned writes per band), never through a
    writable memory map, whose dirty pages would stay in the resident set.
    """
    it = iter(chunks)
    first = next(it, None)
    if first is None:
        raise ValueError("write_envi got no data")
    S, B = first.shape[1], first.shape[2]

    def blocks():
        yield first
        for b in it:
            if b.shape[1:] != (S, B):
                raise ValueError(f"chunk shape {b.shape} does not match (rows, {S}, {B})")
            yield b

    if interleave == "bsq" and lines is not None:
        # band-sequential needs the total lines up front: size the file, write band by band
        with open(tmp, "wb") as fh:
            fd = fh.fileno()
            os.ftruncate(fd, B * lines * S * disk.itemsize)
            r = 0
            for b in blocks():
                if r + b.shape[0] > lines:
                    raise ValueError(f"more than lines={lines} rows in the chunks")
                enc = _encode(b, disk, physical, rsf, ignore)
                _write_bsq_rows(fd, np.ascontiguousarray(enc.transpose(2, 0, 1)), r, lines)
                r += b.shape[0]
        if r != lines:
            raise ValueError(f"chunks have {r} rows, lines={lines}")
        return lines, S, B

    target = tmp if interleave != "bsq" else tmp.with_name(tmp.name + ".bil")
    n = 0
    try:
        with open(target, "wb") as fh:
            for b in blocks():
                enc = _encode(b, disk, physical, rsf, ignore)
                if interleave == "bip":
                    fh.write(memoryview(np.ascontiguousarray(enc).reshape(-1).view(np.uint8)))
                else:  # bil, also the scratch layout for bsq of unknown length
                    fh.write(memoryview(np.ascontiguousarray(enc.transpose(0, 2, 1))
                                        .reshape(-1).view(np.uint8)))
                n += b.shape[0]
        if lines is not None and n != lines:
            raise ValueError(f"chunks have {n} rows, lines={lines}")
        if interleave == "bsq":
            step = max(1, (16 << 20) // max(1, B * S * disk.itemsize))
            buffer = ReadBuffer()
            every = np.arange(B)
            with open(target, "rb", buffering=0) as src, open(tmp, "wb") as dst:
                fd = dst.fileno()
                os.ftruncate(fd, B * n * S * disk.itemsize)
                for r in range(0, n, step):
                    r1 = min(r + step, n)
                    rows = pread_rows(src.fileno(), 0, disk, "bil", (n, S, B), r, r1,
                                      slice(None), every, buffer=buffer, path=target)
                    _write_bsq_rows(fd, np.ascontiguousarray(rows.transpose(2, 0, 1)), r, n)
    finally:
        if target != tmp:
            target.unlink(missing_ok=True)
    return n, S, B
