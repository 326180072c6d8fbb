#!/usr/bin/env python3
# SPDX-License-Identifier: GPL-3.0-or-later
"""Regenerate the demo's material spectra (core/data/spectra/*.csv) from the real libraries.

Usage (from the repository root)::

    .venv/bin/python tools/make_demo_spectra.py [--data ../shared/data] [--check]

Reads the Berlin urban spectral library (EnMAP-Box test data, Okujeni et al. 2016) and the
Gamsberg field library (EnGeoMAP test data, GFZ) with the project's own readers, resamples the
chosen spectra to a 1 nm grid over 440-900 nm and writes ``wavelength_nm,reflectance`` CSVs.
``--check`` compares with the shipped files instead of writing (exit 1 on a difference).
See core/data/spectra/SOURCE.md for the choices and rules.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT.parent))  # allow running without the editable install

try:
    from spectral_brdf.core.io.atomic import atomic_output
    from spectral_brdf.core.io.spectra import (Spectrum, read_csv_spectrum, read_envi_library,
                                               write_csv_spectrum)
except ImportError:  # pragma: no cover - only without the editable install
    raise SystemExit("install the project first (tools/setup.sh): spectral_brdf is not importable")

GRID_NM = np.arange(440.0, 901.0, 1.0)
EXTRAPOLATION_FIT_NM = (460.0, 480.0)

# (file stem, library folder, library header, spectrum name)
CHOICES = (
    ("red_roof_tile", "berlin-urban-speclib", "library_berlin.hdr", "red clay tile 1"),
    ("ceramic_tile", "berlin-urban-speclib", "library_berlin.hdr",
     "white roof material (unknown) 3"),
    ("grey_pavement", "berlin-urban-speclib", "library_berlin.hdr", "asphalt 4"),
    ("artificial_grass", "berlin-urban-speclib", "library_berlin.hdr", "artificial turf 1"),
    ("metal_roof", "berlin-urban-speclib", "library_berlin.hdr", "zinc"),
    ("vegetation", "berlin-urban-speclib", "library_berlin.hdr", "deciduous tree 1"),
    ("granite", "gamsberg-envi-cube-and-speclib", "gamsberg_field_library.hdr",
     "12_03_12_1_N7_swartberg_quartzite"),
    ("grass", "berlin-urban-speclib", "library_berlin.hdr", "grass (extensively manicured)"),
)


def resample_to_grid(wl_nm: np.ndarray, refl: np.ndarray) -> np.ndarray:
    """Linear interpolation onto GRID_NM; below the first source band, the straight line
    least-squares fitted to the source over 460-480 nm, clipped at 0 (documented in SOURCE.md).
    """
    out = np.interp(GRID_NM, wl_nm, refl)
    below = GRID_NM < wl_nm[0]
    if np.any(below):
        sel = (wl_nm >= EXTRAPOLATION_FIT_NM[0]) & (wl_nm <= EXTRAPOLATION_FIT_NM[1])
        slope, intercept = np.polyfit(wl_nm[sel], refl[sel], 1)
        out[below] = np.maximum(slope * GRID_NM[below] + intercept, 0.0)
    if GRID_NM[-1] > wl_nm[-1]:
        raise SystemExit(f"source ends at {wl_nm[-1]} nm, before {GRID_NM[-1]} nm")
    return out


def build(data_dir: Path) -> dict[str, Spectrum]:
    libs: dict[Path, object] = {}
    out = {}
    for stem, folder, header, name in CHOICES:
        path = data_dir / folder / header
        if path not in libs:
            libs[path] = read_envi_library(path)
        s = libs[path].get(name)
        values = np.round(resample_to_grid(s.wavelengths_nm, s.reflectance), 6)
        out[stem] = Spectrum(name=name, wavelengths_nm=GRID_NM, reflectance=values)
    return out


def display_colors(spectra: dict[str, Spectrum]) -> str:
    """CSV text ``spectrum,red,green,blue``: sRGB 0-1 of each spectrum under D65 (CIE 1931 2
    degree observer, colour-science), the spectrum extended below 440 nm with its first value.
    Shipped so that the generator does not import colour-science (seconds) at every run."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # colour warns that matplotlib is absent
        import colour

        rows = ["spectrum,red,green,blue"]
        for stem, s in spectra.items():
            sd = colour.SpectralDistribution(dict(zip(s.wavelengths_nm.tolist(),
                                                      s.reflectance.tolist())))
            sd = sd.copy().align(colour.SpectralShape(380, 780, 5),
                                 extrapolator_kwargs={"method": "Constant"})
            xyz = colour.sd_to_XYZ(sd, illuminant=colour.SDS_ILLUMINANTS["D65"]) / 100.0
            rgb = np.clip(colour.XYZ_to_sRGB(xyz), 0.0, 1.0)
            rows.append(f"{stem}," + ",".join(f"{c:.4f}" for c in rgb))
    return "\n".join(rows) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--out", type=Path, default=ROOT / "core" / "data" / "spectra")
    parser.add_argument("--check", action="store_true", help="compare, do not write")
    args = parser.parse_args(argv)
    spectra = build(args.data)
    args.out.mkdir(parents=True, exist_ok=True)
    bad = 0
    for stem, s in spectra.items():
        target = args.out / f"{stem}.csv"
        if args.check:
            shipped = read_csv_spectrum(target)
            same = (np.array_equal(shipped.wavelengths_nm, s.wavelengths_nm)
                    and np.allclose(shipped.reflectance, s.reflectance, rtol=0, atol=1e-9))
            print(f"{'ok  ' if same else 'DIFF'} {target.name}  <- {s.name}")
            bad += not same
        else:
            write_csv_spectrum(target, s)
            print(f"wrote {target.relative_to(ROOT)}  <- {s.name}")
    colours = display_colors(spectra)
    target = args.out / "display_colors.csv"
    if args.check:
        same = target.read_text(encoding="utf-8") == colours
        print(f"{'ok  ' if same else 'DIFF'} {target.name}")
        bad += not same
    else:
        with atomic_output(target) as (tmp,):
            tmp.write_text(colours, encoding="utf-8")
        print(f"wrote {target.relative_to(ROOT)}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
