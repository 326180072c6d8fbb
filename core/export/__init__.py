# SPDX-License-Identifier: GPL-3.0-or-later
"""Export the measured BRDFs of a results folder to the formats other tools read (docs/EXPORT.md).

One module per format; every writer is atomic (temporary name + rename). The entry point for
the command line (``spectral-brdf export``) and for Blender's Export panel is
:func:`export_results`. Optional dependencies (Mitsuba 3, MaterialX, usd-core) are imported only
by their exporter; a missing one is an :class:`~core.errors.InputError`.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Callable

from ..errors import InputError

__all__ = ["FORMATS", "export_results"]

#: Format name -> one-line description (the CLI's ``--format`` and Blender's menu).
FORMATS: dict[str, str] = {
    "tekari": "Tekari text files: spectral and luminance, one per material and theta_i range",
    "merl": "MERL binary 90x90x180 RGB table (Matusik et al. 2003), unmeasured entries from the fit",
    "mitsuba": "Mitsuba 3 scene XML (fitted spectral BSDFs) and measured tables for the "
               "spectral_brdf_measured plugin",
    "materialx": "MaterialX document, one open_pbr_surface per material from its fit",
    "usd": "USD stage (.usda), one UsdShade material per material (UsdPreviewSurface + MaterialX)",
}

# Formats whose values depend on a wavelength choice (--band); the others refuse it.
BAND_FORMATS = ("tekari", "merl")


def export_results(results_dir, fmt: str, out_dir, *, material: str | None = None,
                   band_nm: float | None = None,
                   progress: Callable[[float, str], None] | None = None) -> list[Path]:
    """Write ``fmt`` files for every material (or one) of a results folder.

    Parameters
    ----------
    results_dir : path
        A results folder (``spectral-brdf run ... --out DIR``).
    fmt : str
        A key of :data:`FORMATS`.
    out_dir : path
        Folder to write into (created if missing, with its parents).
    material : str, optional
        One material, by survey name or slug; default every material with samples.
    band_nm : float, optional
        ``tekari``: the one-value files carry the BRDF at the band nearest ``band_nm`` instead
        of the luminance; ``merl``: a grey table of that band instead of RGB. Must lie inside
        the table's bands. Other formats refuse it.
    progress : callable, optional
        ``progress(fraction, message)`` with ``fraction`` in [0, 1], called per material.

    Returns
    -------
    list of pathlib.Path
        Every file written.

    Raises
    ------
    InputError
        No results folder, not a results folder, unknown format or material, a band outside
        the table, a missing optional dependency, an output folder that cannot be written.
    """
    if fmt not in FORMATS:
        raise InputError(None, f"unknown export format {fmt!r} (formats: {', '.join(FORMATS)})")
    if band_nm is not None and fmt not in BAND_FORMATS:
        raise InputError(None, f"--band applies to the {' and '.join(BAND_FORMATS)} formats, "
                               f"not to {fmt}")
    from . import common

    materials = common.select_materials(results_dir, material)
    if band_nm is not None:  # every bad input is refused before anything is created
        for m in materials:
            common.band_index(m.table["wavelengths_nm"], band_nm, m.source)
    module = importlib.import_module(f".{fmt}", __name__)
    if hasattr(module, "import_dependency"):
        module.import_dependency()
    out = common.prepare_out_dir(out_dir)
    return module.export(materials, out, band_nm=band_nm,
                         progress=progress or (lambda fraction, message: None))
