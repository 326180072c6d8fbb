# SPDX-License-Identifier: GPL-3.0-or-later
"""The materials' reference spectra (docs/SEGMENTATION.md): read from a spectral library, a
CSV file or swath pixels (:func:`reference_sources`), then put on the survey's bands
(:func:`references_on_bands`) for SAM and the sky estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import bands as bands_mod
from . import sam
from .bands import SurveyBands, survey_bands
from .errors import InputError
from .io.spectra import read_csv_spectrum, read_envi_library
from .io.survey import Survey


@dataclass(frozen=True)
class SourceSpectrum:
    """A material's reference spectrum on its own wavelengths (before resampling)."""

    wavelengths_nm: np.ndarray
    values: np.ndarray
    fwhm_nm: np.ndarray | None
    # True: the values are on the survey's bands (a swath-pixel reference read on the bands
    # used, :func:`.bands.survey_bands`), taken as they are, never resampled
    on_survey_bands: bool = False


def reference_sources(survey: Survey, cubes: dict, bands: SurveyBands | None = None,
                       radiometries=None) -> list[SourceSpectrum]:
    """Each material's reference spectrum on its own wavelengths (before resampling).

    A swath-pixel reference is the mean of its pixels on the survey's bands (``bands``, bad
    bands out: :func:`.bands.survey_bands`; None: its swath's own good bands), as apparent
    reflectance for a radiance swath (``radiometries``: swath name ->
    :class:`.radiance.SwathRadiometry` on those bands).
    """
    out = []
    libraries: dict = {}
    for m in survey.materials:
        ref = m.reference
        where = f"{survey.path}: material '{m.name}'"
        if ref.kind == "library":
            lib = libraries.get(ref.library)
            if lib is None:
                lib = libraries[ref.library] = read_envi_library(ref.library)
            spec = lib.get(ref.spectrum)
            out.append(SourceSpectrum(np.asarray(spec.wavelengths_nm, float),
                                       np.asarray(spec.reflectance, float),
                                       None if lib.fwhm_nm is None else np.asarray(lib.fwhm_nm)))
        elif ref.kind == "csv":
            spec = read_csv_spectrum(ref.csv)
            out.append(SourceSpectrum(np.asarray(spec.wavelengths_nm, float),
                                       np.asarray(spec.reflectance, float), None))
        else:
            cube = cubes[ref.swath]
            if cube.wavelengths_nm is None:
                raise InputError(cube.path, "has no 'wavelength' list; a swath reference needs one")
            if bands is None:
                bands = survey_bands(survey, {ref.swath: cube})
            idx = bands.for_swath(ref.swath)
            rad = (radiometries or {}).get(ref.swath)
            values = sam.reference_from_pixels(
                cube, ref.row, ref.col, ref.radius_px, bands=idx, source=f"{where}: reference",
                transform=None if rad is None else rad.reflectance)
            fwhm = None if cube.fwhm_nm is None else np.asarray(cube.fwhm_nm, float)[idx]
            out.append(SourceSpectrum(np.asarray(cube.wavelengths_nm, float)[idx],
                                       np.asarray(values, float), fwhm, on_survey_bands=True))
    return out


def references_on_bands(survey: Survey, sources, wl_nm, fwhm_nm) -> np.ndarray:
    """The references on the survey's bands (wavelengths ``wl_nm``): a swath-pixel reference
    is on them already (every swath uses the same bands, :func:`.bands.survey_bands`) and is taken
    as it is; any other source is resampled from its own samples with the bands' response."""
    refs = np.empty((len(sources), wl_nm.size), dtype=np.float64)
    for i, (m, s) in enumerate(zip(survey.materials, sources)):
        if s.on_survey_bands and s.values.shape == (wl_nm.size,):
            refs[i] = s.values
            continue
        same = s.wavelengths_nm.shape == wl_nm.shape and np.allclose(s.wavelengths_nm, wl_nm)
        if same:
            refs[i] = s.values
            continue
        refs[i] = bands_mod.resample_spectrum(
            s.wavelengths_nm, s.values, wl_nm, fwhm_nm,
            source=f"{survey.path}: material '{m.name}': reference")
    return refs
