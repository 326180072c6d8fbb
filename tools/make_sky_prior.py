#!/usr/bin/env python3
# SPDX-License-Identifier: GPL-3.0-or-later
"""Regenerate core/data/sky/clear_sky_fraction.csv, the clear-sky prior of the sky estimate.

Usage (from the repository root)::

    .venv/bin/python tools/make_sky_prior.py [--check]

The table is the diffuse share of the horizontal irradiance, ``s = E_dhi / (E_dni cos z +
E_dhi)``, of pvlib's SPECTRL2 clear-sky model (Bird & Riordan 1986) for a standard atmosphere
(sea-level pressure, 1.42 cm precipitable water, 0.34 atm-cm ozone, aerosol optical depth 0.1 at
500 nm, ground albedo 0.2), every 5 nm from 350 to 1000 nm and every 5 deg of sun zenith from
0 to 85 deg. The pipeline uses only its *spectral shape* at the flight's sun zenith, as the
starting guess for labelling shadowed pixels (core/sky.py); the sky itself is measured from the
swath. Shipping the table keeps pvlib (and pandas) out of the Blender extension.
``--check`` compares with the shipped file instead of writing (exit 1 on a difference).
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TABLE = ROOT / "core" / "data" / "sky" / "clear_sky_fraction.csv"
WAVELENGTHS_NM = np.arange(350.0, 1001.0, 5.0)
ZENITHS_DEG = np.arange(0.0, 86.0, 5.0)


def make_table() -> str:
    import pvlib
    from pvlib.spectrum import spectrl2

    cols = []
    for zen in ZENITHS_DEG:
        out = spectrl2(apparent_zenith=zen, aoi=zen, surface_tilt=0.0, ground_albedo=0.2,
                       surface_pressure=101325.0,
                       relative_airmass=pvlib.atmosphere.get_relative_airmass(zen),
                       precipitable_water=1.42, ozone=0.34, aerosol_turbidity_500nm=0.1,
                       dayofyear=172)
        wl = np.asarray(out["wavelength"], float)
        dni = np.asarray(out["dni"], float).ravel()
        dhi = np.asarray(out["dhi"], float).ravel()
        s = dhi / (dni * np.cos(np.radians(zen)) + dhi)
        cols.append(np.interp(WAVELENGTHS_NM, wl, s))
    buf = io.StringIO()
    buf.write("wavelength_nm," + ",".join(f"zenith_{z:g}_deg" for z in ZENITHS_DEG) + "\n")
    for i, w in enumerate(WAVELENGTHS_NM):
        buf.write(f"{w:g}," + ",".join(f"{c[i]:.6f}" for c in cols) + "\n")
    return buf.getvalue()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true")
    args = parser.parse_args()
    text = make_table()
    if args.check:
        same = TABLE.is_file() and TABLE.read_text() == text
        print(f"{TABLE}: {'up to date' if same else 'DIFFERS'}")
        return 0 if same else 1
    TABLE.parent.mkdir(parents=True, exist_ok=True)
    tmp = TABLE.with_suffix(".tmp")
    tmp.write_text(text)
    tmp.replace(TABLE)
    print(f"wrote {TABLE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
