# SPDX-License-Identifier: GPL-3.0-or-later
"""Mitsuba 3 export (docs/EXPORT.md): two scene files and one table per material.

* ``spectral_brdf_fitted.xml``: every material as a native spectral BSDF from its fit
  (``diffuse_ggx``, fit.json's or fitted now), ``id`` = its slug:

  - DiffuseGGX -> ``principled`` with ``base_color`` a spectrum, ``roughness`` (Mitsuba's
    ``alpha = roughness**2``, as the fit), ``metallic`` and ``specular = specular_f0 / 0.08``
    (Mitsuba's ``eta = 2 / (1 - sqrt(0.08 specular)) - 1``: f0 0.04 <-> 0.5 <-> IOR 1.5;
    0.5 for a metal, whose Fresnel does not depend on it; 0 would drop the lobe). A
    metal's ``base_color`` is its albedo (f0, Schlick's Fresnel as in the fit); a dielectric's
    is its diffuse albedo ``(1 - specular_f0) albedo``: Mitsuba's principled diffuse lobe is
    Disney's, which at normal incidence and view is ``base_color / pi`` with no Fresnel
    transmission, while the fit's Lambertian lobe is weighted by ``(1 - F(cos_i))(1 - F(cos_o))
    / (1 - f0)``. Both then agree within 1 % for sun zeniths up to 45 deg seen from nadir; the
    Disney retro-reflection and the exact dielectric Fresnel make Mitsuba up to ~4 % brighter
    at 60 deg and near the mirror direction.
  - Lambertian (a fallback fit) -> ``diffuse`` with ``reflectance`` its albedo (exact).

  Spectra are ``"wavelength:value, ..."`` (nm) over the table's bands, with the end values
  repeated at 360 and 830 nm (Mitsuba's spectral range) when the bands do not reach them
  (Mitsuba's irregular spectra are 0 outside their points; the project's colour conversion
  holds the end bands, and so does this).
  The scene renders as is: a rectangle of 1 m x 1 m per material in a row along x, a
  directional sun at 30 deg zenith in the x-z plane of irradiance ``pi / cos(30 deg)`` (so a
  Lambertian albedo ``a`` renders near ``a``; the flat sun spectrum is illuminant E, not
  D65), an orthographic nadir camera, the ``path`` integrator and an ``hdrfilm``.

* ``spectral_brdf_measured.xml``: the same scene with ``spectral_brdf_measured`` BSDFs (the
  Python plugin of :mod:`core.export.mitsuba_measured`; register it before loading), each
  reading ``<slug>.measured.npz`` beside the XML: the measured table, empty cells filled from
  the fit.
"""

from __future__ import annotations

from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from ..brdf_models import DiffuseGGX, Lambertian
from ..errors import InputError
from ..io.atomic import atomic_output
from ..results import _software_version
from . import common
from .mitsuba_measured import PLUGIN_NAME, measured_table, write_measured_table

__all__ = ["FITTED_XML", "MEASURED_XML", "spectrum_text", "fitted_bsdf_xml", "export"]

FITTED_XML = "spectral_brdf_fitted.xml"
MEASURED_XML = "spectral_brdf_measured.xml"
MITSUBA_RANGE_NM = (360.0, 830.0)


def import_mitsuba():
    """The optional dependency, or InputError naming the extra that installs it."""
    try:
        import mitsuba  # noqa: F401
    except ImportError:
        raise InputError(None, "the mitsuba export needs the optional dependency 'mitsuba' "
                               "(pip install 'spectral-brdf-capture[export]')") from None


def spectrum_text(wavelengths_nm, values) -> str:
    """``"wl:value, ..."`` with the end values held out to Mitsuba's 360-830 nm."""
    wl = [float(w) for w in wavelengths_nm]
    v = [float(x) for x in values]
    if wl[0] > MITSUBA_RANGE_NM[0]:
        wl, v = [MITSUBA_RANGE_NM[0]] + wl, [v[0]] + v
    if wl[-1] < MITSUBA_RANGE_NM[1]:
        wl, v = wl + [MITSUBA_RANGE_NM[1]], v + [v[-1]]
    return ", ".join(f"{a:.6g}:{b:.9g}" for a, b in zip(wl, v))


def fitted_bsdf_xml(bsdf_id: str, model, wavelengths_nm, indent: str = "    ") -> str:
    """The ``<bsdf>`` element of a fitted model (module docstring)."""
    i2 = indent + "    "
    if isinstance(model, Lambertian):
        return (f'{indent}<bsdf type="diffuse" id={quoteattr(bsdf_id)}>\n'
                f'{i2}<spectrum name="reflectance" value="{spectrum_text(wavelengths_nm, model.albedo)}"/>\n'
                f'{indent}</bsdf>')
    if isinstance(model, DiffuseGGX):
        metal = model.metallic >= 1.0
        base = model.albedo if metal else (1.0 - model.specular_f0) * model.albedo
        # A metal's Fresnel is Schlick's of base_color whatever `specular` is, but Mitsuba
        # drops the specular lobe altogether at specular 0 (eta 1): keep the default 0.5.
        specular = 0.5 if metal else model.specular_f0 / 0.08
        return (f'{indent}<bsdf type="principled" id={quoteattr(bsdf_id)}>\n'
                f'{i2}<spectrum name="base_color" value="{spectrum_text(wavelengths_nm, base)}"/>\n'
                f'{i2}<float name="roughness" value="{model.roughness:.9g}"/>\n'
                f'{i2}<float name="metallic" value="{model.metallic:.9g}"/>\n'
                f'{i2}<float name="specular" value="{specular:.9g}"/>\n'
                f'{indent}</bsdf>')
    raise InputError(None, f"no Mitsuba BSDF for a {type(model).__name__} fit")


def _scene(bsdfs: list[str], ids: list[str], title: str) -> str:
    n = len(ids)
    half = 0.6 * n + 0.2
    sun = np.radians(30.0)
    lines = ['<?xml version="1.0" encoding="utf-8"?>',
             f"<!-- {title}, written by spectral-brdf {_software_version()} (docs/EXPORT.md) -->",
             '<scene version="3.0.0">',
             '    <integrator type="path"><integer name="max_depth" value="3"/></integrator>',
             '    <sensor type="orthographic">',
             '        <transform name="to_world">',
             f'            <scale x="{half:g}" y="{half:g}" z="1"/>',
             f'            <lookat origin="{0.6 * (n - 1):g}, 0, 5" target="{0.6 * (n - 1):g}, 0, 0" up="0, 1, 0"/>',
             '        </transform>',
             '        <sampler type="independent"><integer name="sample_count" value="16"/></sampler>',
             f'        <film type="hdrfilm"><integer name="width" value="{64 * n}"/>'
             '<integer name="height" value="64"/><rfilter type="box"/></film>',
             '    </sensor>',
             '    <emitter type="directional">',
             f'        <vector name="direction" x="{-np.sin(sun):.9g}" y="0" z="{-np.cos(sun):.9g}"/>',
             f'        <spectrum name="irradiance" value="{np.pi / np.cos(sun):.9g}"/>',
             '    </emitter>']
    lines += bsdfs
    for k, bid in enumerate(ids):
        lines += ['    <shape type="rectangle">',
                  '        <transform name="to_world">',
                  f'            <scale x="0.5" y="0.5" z="1"/><translate x="{1.2 * k:g}" y="0" z="0"/>',
                  '        </transform>',
                  f'        <ref id={quoteattr(bid)}/>',
                  '    </shape>']
    lines.append("</scene>")
    return "\n".join(lines) + "\n"


def export(materials, out_dir: Path, *, band_nm=None, progress) -> list[Path]:
    """Write the two scenes and the measured tables (module docstring)."""
    import_mitsuba()
    fitted, measured, ids, tables = [], [], [], []
    for m in common.each_material(materials, progress):
        fit = m.fit
        ids.append(m.slug)
        fitted.append(fitted_bsdf_xml(m.slug, fit.model, fit.wavelengths_nm))
        name = f"{m.slug}.measured.npz"
        measured.append(f'    <bsdf type="{PLUGIN_NAME}" id={quoteattr(m.slug)}>\n'
                        f'        <string name="filename" value={quoteattr(name)}/>\n'
                        '    </bsdf>')
        tables.append((out_dir / name, measured_table(m.table, fit.model), m.name, fit.model))
    written = []
    for path, arrays, name, model in tables:
        write_measured_table(path, arrays, material_name=name, model=model)
        written.append(path)
    for file_name, bsdfs, title in ((FITTED_XML, fitted, "fitted spectral BSDFs"),
                                    (MEASURED_XML, measured, "measured spectral BRDF tables")):
        path = out_dir / file_name
        with atomic_output(path) as (tmp,):
            tmp.write_text(_scene(bsdfs, ids, title), encoding="utf-8")
        written.append(path)
    return written


import_dependency = import_mitsuba
