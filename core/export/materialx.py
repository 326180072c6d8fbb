# SPDX-License-Identifier: GPL-3.0-or-later
"""MaterialX export: ``spectral_brdf_materials.mtlx``, one ``open_pbr_surface`` (OpenPBR
Surface 1.1, MaterialX 1.39 standard library) and one ``surfacematerial`` per material.

Document colour space ``lin_rec709`` (scene-linear Rec.709, the project's colour space).
Mapping from the fit's Principled parameters (:mod:`core.export.principled`):
``base_color`` = base colour, ``base_metalness`` = metallic, ``specular_roughness`` =
roughness (OpenPBR's GGX ``alpha = roughness**2``, as the fit), ``specular_ior`` = IOR,
``specular_weight`` = 2 x the Principled specular IOR level (1 for a dielectric with
``specular_f0 > 0``, 0 for none and for a Lambertian). Node names are
``SR_<slug>`` / ``M_<slug>`` (made valid MaterialX names); each node's ``doc`` names the
material and its fit. The written document passes MaterialX's ``validate()``.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..io.atomic import atomic_output
from ..results import _software_version
from . import common
from .principled import principled_parameters

__all__ = ["FILE_NAME", "build_document", "export"]

FILE_NAME = "spectral_brdf_materials.mtlx"


def import_materialx():
    """The optional dependency, or InputError naming the extra that installs it."""
    try:
        import MaterialX as mx
    except ImportError:
        raise InputError(None, "the materialx export needs the optional dependency 'materialx' "
                               "(pip install 'spectral-brdf-capture[export]')") from None
    return mx


def openpbr_inputs(p) -> dict:
    """OpenPBR input name -> value (floats and 3-tuples) of Principled parameters ``p``."""
    return {"base_color": p.base_colour, "base_metalness": p.metallic,
            "specular_roughness": p.roughness, "specular_ior": p.ior,
            "specular_weight": 2.0 * p.specular_ior_level}


def build_document(materials):
    """The MaterialX document (``MaterialX.Document``) of the materials' fits."""
    mx = import_materialx()
    doc = mx.createDocument()
    doc.setColorSpace("lin_rec709")
    doc.setDocString(f"Fitted BRDFs written by spectral-brdf {_software_version()}")
    used: set[str] = set()
    for m in materials:
        fit = m.fit
        p = principled_parameters(fit.model, fit.wavelengths_nm, m.source)
        base = mx.createValidName(m.slug.replace("-", "_"))
        name = base
        k = 2
        while name in used:
            name, k = f"{base}_{k}", k + 1
        used.add(name)
        shader = doc.addNode("open_pbr_surface", f"SR_{name}", "surfaceshader")
        for key, value in openpbr_inputs(p).items():
            if isinstance(value, tuple):
                shader.setInputValue(key, mx.Color3(*value), "color3")
            else:
                shader.setInputValue(key, float(value), "float")
        shader.setDocString(f"{m.name}: {fit.model_name} fit of {m.source}")
        material = doc.addMaterialNode(f"M_{name}", shader)
        material.setDocString(m.name)
    return doc


def export(materials, out_dir: Path, *, band_nm=None, progress) -> list[Path]:
    """Write one .mtlx with every material (module docstring)."""
    mx = import_materialx()
    doc = build_document(list(common.each_material(materials, progress)))
    lib = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), lib)
    check = doc.copy()
    check.importLibrary(lib)
    valid, message = check.validate()
    if not valid:  # a bug, not the user's input
        raise RuntimeError(f"the MaterialX document does not validate: {message}")
    path = out_dir / FILE_NAME
    with atomic_output(path) as (tmp,):
        tmp.write_text(mx.writeToXmlString(doc), encoding="utf-8")
    return [path]


import_dependency = import_materialx
