# SPDX-License-Identifier: GPL-3.0-or-later
"""USD export: ``spectral_brdf_materials.usda`` (usd-core), one ``UsdShade.Material`` per
material under ``/Materials``, and a unit preview sphere per material under ``/Preview``
bound to it (``UsdShade.MaterialBindingAPI``), so the stage shows the materials as opened.

Each material has two surface outputs:

* ``outputs:mtlx:surface``: a MaterialX ``open_pbr_surface`` shader (``info:id =
  ND_open_pbr_surface_surfaceshader``, the usdMtlx convention; inputs as in
  :mod:`core.export.materialx`), for renderers with MaterialX (Houdini, Maya, Omniverse);
* ``outputs:surface``: a ``UsdPreviewSurface`` fallback: ``diffuseColor`` = base colour,
  ``metallic``, ``roughness`` (both ``alpha = roughness**2`` conventions), ``ior`` in the
  metallic workflow (``useSpecularWorkflow = 0``: F0 = ((ior - 1)/(ior + 1))**2); a fit
  without specular (f0 = 0, or a Lambertian) uses the specular workflow with
  ``specularColor = (0, 0, 0)``.

Colours are scene-linear Rec.709 (``color3f``); prim names are the slugs made valid USD
identifiers; ``customData`` ``spectral_brdf`` holds the material ``name``, its ``slug``, the
fit's ``model`` and ``specular_f0``. The stage has ``upAxis = Z`` and ``metersPerUnit = 1``.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..io.atomic import atomic_output
from ..results import _software_version
from . import common
from .materialx import openpbr_inputs
from .principled import principled_parameters

__all__ = ["FILE_NAME", "build_stage", "export"]

FILE_NAME = "spectral_brdf_materials.usda"
OPENPBR_ID = "ND_open_pbr_surface_surfaceshader"


def import_pxr():
    """The optional dependency, or InputError naming the extra that installs it."""
    try:
        from pxr import Gf, Sdf, Tf, Usd, UsdGeom, UsdShade
    except ImportError:
        raise InputError(None, "the usd export needs the optional dependency 'usd-core' "
                               "(pip install 'spectral-brdf-capture[export]')") from None
    return Gf, Sdf, Tf, Usd, UsdGeom, UsdShade


def preview_surface_inputs(p) -> dict:
    """UsdPreviewSurface input name -> value of Principled parameters ``p``."""
    d = {"diffuseColor": p.base_colour, "metallic": p.metallic, "roughness": p.roughness,
         "ior": p.ior, "useSpecularWorkflow": 0}
    if p.specular_ior_level == 0.0 and p.metallic < 1.0:
        d.update(useSpecularWorkflow=1, specularColor=(0.0, 0.0, 0.0))
    return d


def build_stage(materials):
    """An in-memory ``Usd.Stage`` with the materials (module docstring)."""
    Gf, Sdf, Tf, Usd, UsdGeom, UsdShade = import_pxr()
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.GetRootLayer().documentation = f"Fitted BRDFs written by spectral-brdf {_software_version()}"
    UsdGeom.Scope.Define(stage, "/Materials")
    UsdGeom.Scope.Define(stage, "/Preview")

    def value(v):
        return Gf.Vec3f(*v) if isinstance(v, tuple) else v

    def type_of(v):
        if isinstance(v, tuple):
            return Sdf.ValueTypeNames.Color3f
        return Sdf.ValueTypeNames.Int if isinstance(v, int) else Sdf.ValueTypeNames.Float

    used: set[str] = set()
    for k, m in enumerate(materials):
        fit = m.fit
        p = principled_parameters(fit.model, fit.wavelengths_nm, m.source)
        name = Tf.MakeValidIdentifier(m.slug)
        while name in used:
            name += "_"
        used.add(name)
        mat = UsdShade.Material.Define(stage, f"/Materials/{name}")
        mat.GetPrim().SetCustomDataByKey("spectral_brdf", {
            "name": m.name, "slug": m.slug, "model": fit.model_name,
            "specular_f0": float(p.specular_f0)})
        preview = UsdShade.Shader.Define(stage, f"/Materials/{name}/PreviewSurface")
        preview.CreateIdAttr("UsdPreviewSurface")
        for key, v in preview_surface_inputs(p).items():
            preview.CreateInput(key, type_of(v)).Set(value(v))
        mat.CreateSurfaceOutput().ConnectToSource(
            preview.CreateOutput("surface", Sdf.ValueTypeNames.Token))
        openpbr = UsdShade.Shader.Define(stage, f"/Materials/{name}/OpenPBRSurface")
        openpbr.CreateIdAttr(OPENPBR_ID)
        for key, v in openpbr_inputs(p).items():
            openpbr.CreateInput(key, type_of(float(v) if not isinstance(v, tuple) else v)).Set(
                value(float(v) if not isinstance(v, tuple) else v))
        mat.CreateSurfaceOutput("mtlx").ConnectToSource(
            openpbr.CreateOutput("out", Sdf.ValueTypeNames.Token))
        sphere = UsdGeom.Sphere.Define(stage, f"/Preview/{name}")
        sphere.CreateRadiusAttr(1.0)
        UsdGeom.XformCommonAPI(sphere).SetTranslate(Gf.Vec3d(2.5 * k, 0.0, 1.0))
        UsdShade.MaterialBindingAPI.Apply(sphere.GetPrim()).Bind(mat)
    return stage


def export(materials, out_dir: Path, *, band_nm=None, progress) -> list[Path]:
    """Write one .usda with every material (module docstring)."""
    stage = build_stage(list(common.each_material(materials, progress)))
    path = out_dir / FILE_NAME
    with atomic_output(path) as (tmp,):
        if not stage.GetRootLayer().Export(str(tmp)):
            raise InputError(path, "cannot write the USD stage")
    return [path]


import_dependency = import_pxr
