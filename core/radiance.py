# SPDX-License-Identifier: GPL-3.0-or-later
"""Radiance swaths: the irradiance on the sensor's bands and the swath's radiometric rules.

A swath with ``quantity = "radiance"`` holds at-sensor radiance ``L`` in its
``radiance_unit`` (:data:`.radiometry.RADIANCE_UNITS`; ENVI gains, offsets and the
``radiance scale factor`` already applied by the reader). Its solar irradiance ``E``
(normal to the beam, W m-2 nm-1, :mod:`.io.irradiance`) is brought onto the bands used with
the bands' response (Gaussian SRF of the header's ``fwhm`` when known, else linear
interpolation; :func:`.bands.resample_spectrum`). Then (docs/CONVENTIONS.md):

* SAM and swath-pixel references see the apparent reflectance ``A = pi L / (E cos theta_s)``
  (:func:`.radiometry.apparent_reflectance`), so reflectance references match radiance swaths;
* the BRDF is ``f = L / (E cos i)`` (:func:`.radiometry.brdf_from_radiance`), which equals
  ``brdf_from_reflectance(A, cos theta_s, cos i)``.

A reflectance swath keeps ``f = R cos theta_s / (pi cos i)`` and is read as is.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import bands as bands_mod
from . import radiometry
from .errors import InputError
from .io.irradiance import IrradianceSpectrum, read_irradiance_csv


def irradiance_on_bands(spectrum: IrradianceSpectrum, wavelengths_nm, fwhm_nm=None
                        ) -> np.ndarray:
    """The irradiance of each band (W m-2 nm-1): the spectrum weighted by the band response.

    Raises
    ------
    InputError
        Naming the CSV: its wavelengths do not cover every band centre, or a band's
        irradiance is zero (below 1e-6 of the spectrum's peak).
    """
    wl = np.asarray(wavelengths_nm, dtype=np.float64).reshape(-1)
    src = spectrum.wavelengths_nm
    lo, hi = float(wl.min()), float(wl.max())
    if src[0] > lo or src[-1] < hi:
        raise InputError(spectrum.path, f"covers {src[0]:g}-{src[-1]:g} nm; the bands used span "
                                        f"{lo:g}-{hi:g} nm (every band needs the irradiance)")
    e = bands_mod.resample_spectrum(src, spectrum.irradiance, wl, fwhm_nm,
                                    max_extrapolation_nm=0.0, source=spectrum.path)
    # "zero": below 1e-6 of the spectrum's peak (the SRF's far tails are never exactly 0)
    zero = np.flatnonzero(~(e > 1e-6 * float(spectrum.irradiance.max())))
    if zero.size:
        raise InputError(spectrum.path, f"the irradiance is zero in the band at "
                                        f"{wl[zero[0]]:g} nm ({zero.size} band(s) used); mark "
                                        "such bands bad (bbl or [brdf] bad_bands)")
    return e


@dataclass(frozen=True, eq=False)
class SwathRadiometry:
    """How one swath's values become SAM input and BRDF values (see the module docstring).

    Attributes
    ----------
    quantity : "reflectance" or "radiance"
    cos_sun_zenith : float
        Of the swath's flight.
    radiance_unit : str or None
        Canonical unit of the values (radiance swaths).
    unit_factor : float
        W m-2 sr-1 nm-1 per unit of the values.
    irradiance_nm : (nb,) float64 or None
        ``E`` on the bands used, W m-2 nm-1 (radiance swaths).
    irradiance_path : Path or None
    """

    quantity: str
    cos_sun_zenith: float
    radiance_unit: str | None = None
    unit_factor: float = 1.0
    irradiance_nm: np.ndarray | None = None
    irradiance_path: Path | None = None

    @property
    def is_radiance(self) -> bool:
        return self.quantity == "radiance"

    def reflectance(self, values: np.ndarray) -> np.ndarray:
        """Apparent reflectance of values as read ((..., nb) on the bands used); a
        reflectance swath's values are returned unchanged."""
        if not self.is_radiance:
            return values
        gain = radiometry.apparent_reflectance_gain(self.irradiance_nm, self.cos_sun_zenith,
                                                    self.unit_factor)
        return np.multiply(values, gain, dtype=np.float32)

    def radiance_si(self, values: np.ndarray) -> np.ndarray:
        """Radiance values in W m-2 sr-1 nm-1."""
        if self.unit_factor == 1.0:
            return values
        return np.multiply(values, np.float32(self.unit_factor), dtype=np.float32)

    def brdf(self, values: np.ndarray, cos_i, *, sky_apparent=None,
             direct_share=None) -> np.ndarray:
        """BRDF (N, nb) in 1/sr of samples' values as read: ``L / (E cos i)`` (radiance) or
        ``R cos theta_s / (pi cos i)`` (reflectance).

        ``sky_apparent`` (N, nb), the sky's part of each sample in apparent-reflectance units
        (:meth:`.sky.SkyEstimate.term`), is removed first, and the result divided by the
        direct sun's share ``direct_share`` (nb,) of the calibration irradiance
        (docs/CONVENTIONS.md, section 7): for a radiance swath ``L - sky E cos theta_s / pi``
        goes to :func:`.radiometry.brdf_from_radiance` (its share is 1).
        """
        if self.is_radiance:
            radiance_si = self.radiance_si(values)
            if sky_apparent is not None:
                radiance_si = radiance_si - (np.asarray(sky_apparent) * self.irradiance_nm
                                             * (self.cos_sun_zenith / np.pi)).astype(np.float32)
            return radiometry.brdf_from_radiance(radiance_si, self.irradiance_nm, cos_i)
        if sky_apparent is not None:
            values = (values - np.asarray(sky_apparent)).astype(np.float32)
        f = radiometry.brdf_from_reflectance(values, self.cos_sun_zenith, cos_i)
        if direct_share is not None:
            f = (f / np.asarray(direct_share, np.float64)[None, :]).astype(np.float32)
        return f

    def to_dict(self) -> dict:
        """summary.json fields of the swath."""
        out = {"quantity": self.quantity}
        if self.is_radiance:
            out["radiance_unit"] = self.radiance_unit
            out["irradiance_csv"] = str(self.irradiance_path)
        return out


def swath_radiometry(swath, cube, band_idx, cos_sun_zenith: float, *, cache=None
                     ) -> SwathRadiometry:
    """The :class:`SwathRadiometry` of a survey swath on the bands ``band_idx`` of its cube.

    ``cache`` (a dict) keeps irradiance CSVs read already, by path.
    """
    quantity = getattr(swath, "quantity", "reflectance")
    if quantity != "radiance":
        return SwathRadiometry(quantity="reflectance", cos_sun_zenith=float(cos_sun_zenith))
    unit = getattr(swath, "radiance_unit", None) or radiometry.DEFAULT_RADIANCE_UNIT
    unit, factor = radiometry.radiance_unit(unit)
    path = Path(swath.irradiance_csv)
    cache = {} if cache is None else cache
    spectrum = cache.get(path)
    if spectrum is None:
        spectrum = cache[path] = read_irradiance_csv(path)
    idx = np.asarray(band_idx)
    if cube.wavelengths_nm is None:
        raise InputError(cube.path, "has no 'wavelength' list; a radiance swath needs one to "
                                    "resample the irradiance")
    wl = np.asarray(cube.wavelengths_nm, dtype=np.float64)[idx]
    fwhm = None if cube.fwhm_nm is None else np.asarray(cube.fwhm_nm, dtype=np.float64)[idx]
    e = irradiance_on_bands(spectrum, wl, fwhm)
    return SwathRadiometry(quantity="radiance", cos_sun_zenith=float(cos_sun_zenith),
                           radiance_unit=unit, unit_factor=float(factor), irradiance_nm=e,
                           irradiance_path=path)
