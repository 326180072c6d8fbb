# SPDX-License-Identifier: GPL-3.0-or-later
"""The solar irradiance spectrum of a radiance swath (``irradiance = { csv = "E.csv" }``).

Two columns, comma, semicolon or whitespace separated, ``#`` comment lines and one optional
header line: ``wavelength_nm, irradiance`` with the irradiance in W m-2 nm-1, normal to the
sun's beam (what a pyrheliometer-type or a clear-sky model's *direct normal* spectrum gives).
A header naming ``um`` in the first column means micrometres; without a header, values
below 100 are taken as micrometres (the rule of :func:`.spectra.read_csv_spectrum`). A
second column whose name ends in ``um-1`` (``W m-2 um-1``, ``W/m2/um``) is per micrometre and
divided by 1000.

Plausibility: the sun's spectral irradiance at the top of the atmosphere peaks at about
2.1 W m-2 nm-1 (near 450-500 nm), so a spectrum peaking above :data:`MAX_PEAK_W_M2_NM` is
not in W m-2 nm-1 (W m-2 um-1 or uW cm-2 nm-1 read as such would make every BRDF 1000 or 100
times too small), and one peaking below :data:`MIN_PEAK_W_M2_NM` is not either; both are
refused with the peak found.

The file is parsed here (not with ``numpy.loadtxt``) so that a bad value is reported with
its line: ``E.csv: line 7: '400,x': 'x' is not a number``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

_UM = re.compile(r"(^|[^a-z])(um|\u00b5m|\u03bcm|micro)", re.IGNORECASE)
_PER_UM = re.compile(r"(?:u|\u00b5|\u03bc)m(?:\^?-1|\u207b\u00b9)|/\s*(?:u|\u00b5|\u03bc)m\b",
                     re.IGNORECASE)

#: Largest and smallest peak (W m-2 nm-1) an irradiance spectrum may have (the solar
#: spectrum at the top of the atmosphere peaks at ~2.1; a low sun through haze at ~0.01).
MAX_PEAK_W_M2_NM = 5.0
MIN_PEAK_W_M2_NM = 1e-3


@dataclass(frozen=True, eq=False)
class IrradianceSpectrum:
    """A solar irradiance spectrum, ascending wavelengths.

    Attributes
    ----------
    path : Path
    wavelengths_nm : float64 (n,)
    irradiance : float64 (n,)
        W m-2 nm-1, normal to the sun's beam, >= 0.
    """

    path: Path
    wavelengths_nm: np.ndarray
    irradiance: np.ndarray


def _split(line: str) -> list[str]:
    if "," in line:
        return [t.strip() for t in line.split(",")]
    if ";" in line:
        return [t.strip() for t in line.split(";")]
    return line.split()


def _number(token: str) -> float | None:
    try:
        v = float(token)
    except ValueError:
        return None
    return v


def read_irradiance_csv(path) -> IrradianceSpectrum:
    """Read and validate an irradiance CSV.

    Raises
    ------
    InputError
        Naming the file (and the line): unreadable file, no values, a row that is not two
        numbers, a non-finite, negative or duplicated value, fewer than two wavelengths.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(p, "is not a text file (a CSV of wavelength_nm, irradiance)") from None
    except OSError as exc:
        raise InputError(p, f"cannot read: {exc.strerror or exc}") from None
    rows, header = [], None
    for k, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        tokens = _split(line)
        values = [_number(t) for t in tokens]
        if not rows and header is None and len(tokens) >= 2 and values[0] is None:
            header = tokens
            continue
        if len(tokens) != 2:
            raise InputError(p, f"line {k}: {line!r} has {len(tokens)} columns; an "
                                "irradiance CSV has 2 (wavelength_nm, irradiance W m-2 nm-1)")
        for t, v in zip(tokens, values):
            if v is None:
                raise InputError(p, f"line {k}: {line!r}: {t!r} is not a number")
            if not math.isfinite(v):
                raise InputError(p, f"line {k}: {line!r}: {t!r} is not a finite number")
        if values[1] < 0:
            raise InputError(p, f"line {k}: irradiance {tokens[1]} is negative")
        rows.append(values)
    if len(rows) < 2:
        raise InputError(p, f"has {len(rows)} irradiance values; at least 2 wavelengths are "
                            "needed (wavelength_nm, irradiance W m-2 nm-1)")
    data = np.asarray(rows, dtype=np.float64)
    wl, e = data[:, 0], data[:, 1]
    if header is not None and _UM.search(header[0]):
        wl = wl * 1000.0
    elif header is None and wl.max() < 100.0:
        wl = wl * 1000.0
    if not (wl > 0).all():
        raise InputError(p, f"wavelength {wl[~(wl > 0)][0]:g} nm is not positive")
    if header is not None and _PER_UM.search(header[1]):
        e = e / 1000.0
    peak = float(e.max())
    if not MIN_PEAK_W_M2_NM <= peak <= MAX_PEAK_W_M2_NM:
        raise InputError(p, f"the irradiance peaks at {peak:g}; in W m-2 nm-1 (normal to the sun "
                            f"beam) it peaks between {MIN_PEAK_W_M2_NM:g} and "
                            f"{MAX_PEAK_W_M2_NM:g} (about 2 at the top of the atmosphere): "
                            "convert it (W m-2 um-1 / 1000, uW cm-2 nm-1 / 100)")
    order = np.argsort(wl, kind="stable")
    wl, e = wl[order], e[order]
    dup = np.flatnonzero(np.diff(wl) == 0)
    if dup.size:
        raise InputError(p, f"wavelength {wl[dup[0]]:g} nm appears twice")
    return IrradianceSpectrum(path=p, wavelengths_nm=wl, irradiance=e)
