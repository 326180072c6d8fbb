# SPDX-License-Identifier: GPL-3.0-or-later
"""Reference spectra: ENVI spectral libraries, ECOSTRESS/ASTER text spectra, two-column CSV.

Inside the project wavelengths are nanometres and reflectance is 0-1. The scale rule each
reader applied is kept in ``scale_rule``:

1. an explicit ``reflectance scale factor`` in an ENVI header: divide by it;
2. otherwise a multiplier written in the text the file gives for its values (ENVI
   ``z plot titles`` such as ``reflectance [*10000]`` -- the Berlin library -- ECOSTRESS
   ``Y Units: Reflectance (percent)``, a CSV header ``reflectance_%``): divide by it
   (percent = 100);
3. otherwise from the values (:func:`reflectance_scale`): maximum <= 2 is already 0-1,
   <= 150 is percent, larger is x10000.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from . import envi
from .atomic import atomic_output

__all__ = [
    "Spectrum",
    "SpectralLibrary",
    "read_envi_library",
    "read_ecostress",
    "read_csv_spectrum",
    "read_spectrum",
    "write_envi_library",
    "write_csv_spectrum",
    "reflectance_scale",
]


@dataclass(frozen=True, eq=False)
class Spectrum:
    """One reflectance spectrum (0-1) on wavelengths in nm (ascending).

    ``fwhm_nm``, ``path``, ``scale_rule`` and ``metadata`` extend the DESIGN interface.
    """

    name: str
    wavelengths_nm: np.ndarray
    reflectance: np.ndarray
    fwhm_nm: np.ndarray | None = None
    path: Path | None = None
    scale_rule: str = ""
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        wl = np.asarray(self.wavelengths_nm, dtype=np.float64).ravel()
        r = np.asarray(self.reflectance, dtype=np.float64).ravel()
        if wl.shape != r.shape:
            raise ValueError(f"{wl.size} wavelengths but {r.size} reflectance values")
        object.__setattr__(self, "wavelengths_nm", wl)
        object.__setattr__(self, "reflectance", r)


@dataclass(frozen=True, eq=False)
class SpectralLibrary:
    """Named spectra on common wavelengths: ``reflectance`` is (n, B), 0-1.

    ``path``, ``scale_rule`` and ``metadata`` extend the DESIGN interface.
    """

    names: tuple[str, ...]
    wavelengths_nm: np.ndarray
    reflectance: np.ndarray
    fwhm_nm: np.ndarray | None = None
    path: Path | None = None
    scale_rule: str = ""
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        names = tuple(str(n) for n in self.names)
        wl = np.asarray(self.wavelengths_nm, dtype=np.float64).ravel()
        r = np.asarray(self.reflectance, dtype=np.float64)
        if r.ndim == 1:
            r = r[None, :]
        if r.shape != (len(names), wl.size):
            raise ValueError(f"reflectance shape {r.shape} != ({len(names)} names, {wl.size} wavelengths)")
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "wavelengths_nm", wl)
        object.__setattr__(self, "reflectance", r)
        if self.fwhm_nm is not None:
            object.__setattr__(self, "fwhm_nm", np.asarray(self.fwhm_nm, dtype=np.float64).ravel())

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        """Position of ``name``; raises InputError naming the library and the name."""
        try:
            return self.names.index(name)
        except ValueError:
            shown = ", ".join(repr(n) for n in self.names[:8])
            more = f" and {len(self.names) - 8} more" if len(self.names) > 8 else ""
            raise InputError(self.path if self.path is not None else "<spectral library>",
                             f"no spectrum named {name!r} (it has {shown}{more})") from None

    def get(self, name: str) -> Spectrum:
        """The spectrum called ``name`` (exact match)."""
        i = self.index(name)
        return Spectrum(self.names[i], self.wavelengths_nm, self.reflectance[i], self.fwhm_nm,
                        self.path, self.scale_rule, {"library": str(self.path)})

    def __iter__(self):
        return (self.get(n) for n in self.names)


# -- scale rules ---------------------------------------------------------------------------
_MULT_RE = re.compile(r"(?:\*|\bx|×)\s*(1(?:0+|e\+?\d+))\b", re.IGNORECASE)
_PERCENT_RE = re.compile(r"%|percent", re.IGNORECASE)


def _hint_scale(text: str | None) -> tuple[float, str] | None:
    if not text:
        return None
    m = _MULT_RE.search(text)
    if m:
        return float(m.group(1)), f"{text.strip()!r} says x{float(m.group(1)):g}"
    if _PERCENT_RE.search(text):
        return 100.0, f"{text.strip()!r} says percent"
    return None


def reflectance_scale(values, hint: str | None = None, factor: float | None = None
                      ) -> tuple[float, str]:
    """The divisor that brings reflectance to 0-1, and the rule that chose it.

    Parameters
    ----------
    values : array_like
        The stored values (used only when neither ``factor`` nor ``hint`` decides).
    hint : str, optional
        Text describing the values (ENVI ``z plot titles``, a unit line, a column name).
    factor : float, optional
        An explicit scale factor (ENVI ``reflectance scale factor``).
    """
    if factor is not None:
        return float(factor), f"reflectance scale factor = {factor:g}"
    h = _hint_scale(hint)
    if h is not None:
        return h
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    vmax = float(v.max()) if v.size else 0.0
    if vmax <= 2.0:
        return 1.0, f"values up to {vmax:.4g} (<= 2): already 0-1"
    if vmax <= 150.0:
        return 100.0, f"values up to {vmax:.4g} (2-150): percent"
    return 10000.0, f"values up to {vmax:.4g} (> 150): x10000"


def _sorted_by_wavelength(path: Path, wl_nm: np.ndarray, values: np.ndarray, fwhm_nm=None):
    """Wavelengths ascending (``values`` reordered on its last axis, ``fwhm_nm`` too), after
    checking that there are at least two and that each is a positive finite number."""
    if wl_nm.size < 2:
        raise InputError(path, f"a spectrum needs at least 2 wavelengths, this one has {wl_nm.size}")
    bad = ~(np.isfinite(wl_nm) & (wl_nm > 0))
    if bad.any():
        raise InputError(path, f"wavelength {wl_nm[bad][0]:g} nm (value {int(np.flatnonzero(bad)[0]) + 1}) "
                               "is not a positive number")
    order = np.argsort(wl_nm, kind="stable")
    wl_sorted = wl_nm[order]
    same = np.flatnonzero(np.diff(wl_sorted) == 0)
    if same.size:
        raise InputError(path, f"wavelength {wl_sorted[same[0]]:g} nm appears twice: a spectrum "
                               "has one value per wavelength")
    return wl_sorted, values[..., order], None if fwhm_nm is None else fwhm_nm[order]


# -- ENVI spectral library -----------------------------------------------------------------
def read_envi_library(path, scale: float | None = None) -> SpectralLibrary:
    """Read an ENVI spectral library (.sli/.hdr, one spectrum per line).

    Parameters
    ----------
    path : path-like
        The .hdr or the data file (.sli, or no suffix).
    scale : float, optional
        Force the divisor (overrides the module's scale rules).

    Raises
    ------
    InputError
        Not a library, more than one band, ``spectra names`` count different from the
        number of spectra, no wavelengths, bad header or short data file.
    """
    p = Path(path)
    header = envi.read_header(p)
    if not header.is_library and header.spectra_names is None:
        raise InputError(p, f"not an ENVI spectral library (file type = {header.file_type})")
    if header.bands != 1:
        raise InputError(header.path, f"spectral library with bands = {header.bands} is not "
                                      "supported (expected 1)")
    data_path = p if p.suffix.lower() != ".hdr" else envi.find_data_file(header.path)
    raw = envi.memmap_data(header, data_path)
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite values: refused below
        values = np.array(raw, dtype=np.float64).reshape(header.lines, header.samples)
    del raw
    bad = ~np.isfinite(values)
    if header.ignore_value is not None:
        ignored = values == header.ignore_value
        bad &= ~ignored
        values[ignored] = np.nan
    if bad.any():
        k = int(np.argwhere(bad)[0][0])
        raise InputError(data_path, f"spectrum {k + 1} holds non-finite values (NaN or infinity): "
                                    "a damaged file, or a wrong 'data type' / 'byte order' / "
                                    "'header offset' in the header")
    rule_factor = header.reflectance_scale_factor
    if "data gain values" in header.fields or "data offset values" in header.fields:
        # gains/offsets (and the reflectance scale factor) give physical values directly
        values = values / np.asarray(header.scale) + np.asarray(header.offset)
        rule_factor = 1.0
    if scale is not None:
        div, rule = float(scale), f"scale = {scale:g} given by the caller"
    else:
        z = header.fields.get("z plot titles")
        ztext = z[-1] if isinstance(z, list) and z else (z if isinstance(z, str) else None)
        div, rule = reflectance_scale(values, hint=ztext, factor=rule_factor)
    values /= div
    names = header.spectra_names
    if names is None:
        names = [f"spectrum {i + 1}" for i in range(header.lines)]
    elif len(names) != header.lines:
        raise InputError(header.path, f"'spectra names' has {len(names)} names but the library "
                                      f"has {header.lines} spectra")
    if header.wavelengths_nm is None:
        raise InputError(header.path, f"spectral library has no wavelengths ({header.wavelength_rule})")
    wl, values, fwhm = _sorted_by_wavelength(header.path, header.wavelengths_nm, values,
                                             header.fwhm_nm)
    return SpectralLibrary(
        names=tuple(names), wavelengths_nm=wl, reflectance=values, fwhm_nm=fwhm,
        path=header.path, scale_rule=rule,
        metadata={"format": "ENVI spectral library", "data_file": str(data_path),
                  "wavelength_rule": header.wavelength_rule, "description": header.description},
    )


def write_envi_library(path, lib: SpectralLibrary, dtype=np.float64) -> Path:
    """Write an ENVI spectral library atomically (data ``x.sli`` then header ``x.hdr``).

    Reflectance is written 0-1 with ``reflectance scale factor = 1``, wavelengths in nm.
    ``path`` may name the .sli or the .hdr. Returns the header path.
    """
    hdr_path, data_path = envi.envi_paths(path, data_suffix=".sli")
    disk = np.dtype(dtype).newbyteorder("<")
    refl = np.asarray(lib.reflectance)
    n, nb = refl.shape
    fields = {
        "description": f"Spectral library written by spectral_brdf ({n} spectra)",
        "samples": nb, "lines": n, "bands": 1, "header offset": 0,
        "file type": "ENVI Spectral Library",
        "data type": envi._DTYPE_TO_ENVI[np.dtype(dtype).newbyteorder("<")],
        "interleave": "bsq", "byte order": 0,
        "wavelength units": "Nanometers",
        "reflectance scale factor": 1.0,
        "z plot titles": ["Wavelength [nm]", "Reflectance"],
        "band names": ["Spectral Library"],
        "spectra names": list(lib.names),
        "wavelength": [float(w) for w in lib.wavelengths_nm],
    }
    if lib.fwhm_nm is not None:
        fields["fwhm"] = [float(w) for w in lib.fwhm_nm]
    with atomic_output(data_path, hdr_path) as (tmp_data, tmp_hdr):
        with open(tmp_data, "wb") as fh:
            fh.write(np.ascontiguousarray(refl, dtype=disk).tobytes())
        envi.write_header(tmp_hdr, fields, is_library=True)
    return hdr_path


# -- text spectra --------------------------------------------------------------------------
def _is_number_row(tokens: list[str]) -> bool:
    if len(tokens) < 2:
        return False
    try:
        float(tokens[0]), float(tokens[1])
    except ValueError:
        return False
    return True


_UM_RE = re.compile(r"(^|[^a-z])(um|µm|micro)", re.IGNORECASE)
_NM_RE = re.compile(r"(^|[^a-z])(nm|nano)", re.IGNORECASE)


def _x_to_nm(x: np.ndarray, units: str | None, path: Path) -> tuple[np.ndarray, str]:
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        nm, rule = _x_to_nm_raw(x, units, path)
    overflow = ~np.isfinite(nm) & np.isfinite(x)  # NaN input: reported by the caller
    if overflow.any():
        k = int(np.flatnonzero(overflow)[0])
        raise InputError(path, f"wavelength value {k + 1} ({x[k]:g}) is not a finite wavelength "
                               f"in nm ({rule})")
    return nm, rule


def _x_to_nm_raw(x: np.ndarray, units: str | None, path: Path) -> tuple[np.ndarray, str]:
    u = (units or "").lower()
    if "wavenumber" in u or "cm-1" in u or "cm^-1" in u:
        if np.any(x <= 0):
            raise InputError(path, "wavenumbers must be > 0")
        return 1.0e7 / x, f"X units {units!r}: 1e7 / wavenumber"
    if _UM_RE.search(u):
        return x * 1000.0, f"X units {units!r}: x1000"
    if _NM_RE.search(u):
        return x, f"X units {units!r}"
    f = 1000.0 if x.size and np.nanmax(x) < 100.0 else 1.0
    return x * f, ("no X units: values < 100 taken as micrometres" if f != 1.0
                   else "no X units: values >= 100 taken as nanometres")


def read_ecostress(path, scale: float | None = None) -> Spectrum:
    """Read an ECOSTRESS (or ASTER) library text spectrum.

    ``Key: value`` header lines, then two columns: wavelength (``X Units``, micrometres in
    the library; wavenumbers are converted) and reflectance (``Y Units``; percent -> /100).
    Wavelengths are returned ascending.

    The header is parsed here rather than with ``spectral.database.ecostress`` because that
    parser needs a ``Measurement`` line (ASTER files lack it), converts no units, and reads
    values with per-line Python loops; the numbers are read with ``numpy.loadtxt``.
    """
    p = Path(path)
    lines = _read_text_lines(p)
    meta: dict[str, str] = {}
    start = None
    for i, line in enumerate(lines):
        tokens = line.split()
        if _is_number_row(tokens):
            start = i
            break
        key, sep, value = line.partition(":")
        if sep:
            meta[key.strip().lower()] = value.strip()
    if start is None or not meta:
        raise InputError(p, "not an ECOSTRESS/ASTER spectrum (no 'Key: value' header followed "
                            "by two numeric columns)")
    try:
        data = np.loadtxt(lines[start:], dtype=np.float64, ndmin=2, usecols=(0, 1))
    except ValueError as exc:
        raise InputError(p, f"spectrum values are not two numeric columns ({exc})") from None
    x, y = data[:, 0], data[:, 1]
    wl, xrule = _x_to_nm(x, meta.get("x units"), p)
    div, yrule = (float(scale), f"scale = {scale:g} given by the caller") if scale is not None \
        else reflectance_scale(y, hint=meta.get("y units"))
    wl, y, _ = _sorted_by_wavelength(p, wl, y)
    return Spectrum(
        name=meta.get("name", p.stem), wavelengths_nm=wl, reflectance=y / div,
        path=p, scale_rule=yrule, metadata={"format": "ECOSTRESS", "wavelength_rule": xrule, **meta},
    )


def _read_text_lines(p: Path) -> list[str]:
    from .guard import regular_file

    regular_file(p)
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        text = p.read_text(encoding="iso-8859-1")  # the ECOSTRESS files are Latin-1
    except OSError as exc:
        raise InputError(p, f"cannot read: {exc.strerror or exc}") from None
    return [ln for ln in text.splitlines() if ln.strip()]


def read_csv_spectrum(path, name: str | None = None, scale: float | None = None) -> Spectrum:
    """Read a two-column spectrum (wavelength, reflectance), comma/semicolon/whitespace
    separated, with an optional header line.

    Wavelength units: a header naming ``nm`` or ``um``/micrometre decides; otherwise values
    below 100 mean micrometres. Reflectance: the module's scale rules (a header such as
    ``reflectance_%`` or ``x10000``, else the values).
    """
    p = Path(path)
    lines = [ln for ln in _read_text_lines(p) if not ln.lstrip().startswith("#")]
    if not lines:
        raise InputError(p, "empty spectrum file")
    first = lines[0]
    delim = "," if "," in first else (";" if ";" in first else None)
    tokens = [t.strip() for t in (first.split(delim) if delim else first.split())]
    header = None if _is_number_row(tokens) else tokens
    body = lines[1:] if header else lines
    if not body:
        raise InputError(p, "spectrum file has a header but no values")
    try:
        data = np.loadtxt(body, delimiter=delim, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise InputError(p, f"values are not numeric columns ({exc})") from None
    if data.shape[1] != 2:
        raise InputError(p, f"a spectrum CSV has 2 columns (wavelength, reflectance), "
                            f"this one has {data.shape[1]}")
    x, y = data[:, 0], data[:, 1]
    wl, xrule = _x_to_nm(x, header[0] if header else None, p)
    div, yrule = (float(scale), f"scale = {scale:g} given by the caller") if scale is not None \
        else reflectance_scale(y, hint=header[1] if header else None)
    wl, y, _ = _sorted_by_wavelength(p, wl, y)
    return Spectrum(
        name=name or p.stem, wavelengths_nm=wl, reflectance=y / div, path=p,
        scale_rule=yrule, metadata={"format": "CSV", "wavelength_rule": xrule,
                                    "columns": header},
    )


def read_spectrum(path, **kwargs) -> Spectrum:
    """ECOSTRESS/ASTER text (a ``Name:`` header) or two-column CSV, by content."""
    p = Path(path)
    lines = _read_text_lines(p)
    if lines and ":" in lines[0] and not _is_number_row(lines[0].replace(",", " ").split()):
        return read_ecostress(p, **kwargs)
    return read_csv_spectrum(p, **kwargs)


def write_csv_spectrum(path, s: Spectrum) -> Path:
    """Write ``wavelength_nm,reflectance`` (0-1) rows atomically; values round-trip exactly."""
    p = Path(path)
    wl = np.asarray(s.wavelengths_nm, dtype=np.float64)
    r = np.asarray(s.reflectance, dtype=np.float64)
    # repr() is the shortest text that reads back to the same float (spectra are small)
    rows = [f"{w!r},{v!r}" for w, v in zip(wl.tolist(), r.tolist())]
    with atomic_output(p) as (tmp,):
        tmp.write_text("wavelength_nm,reflectance\n" + "\n".join(rows) + "\n", encoding="utf-8")
    return p
