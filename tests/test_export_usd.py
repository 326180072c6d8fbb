# SPDX-License-Identifier: GPL-3.0-or-later
"""USD export: the stage opened with usd-core (pxr.Usd.Stage.Open) and its values read back."""

from __future__ import annotations

import numpy as np
import pytest

from export_demo import demo_fit, demo_results
from spectral_brdf.core.export import export_results
from spectral_brdf.core.export.principled import principled_parameters
from spectral_brdf.core.results import read_summary

pxr = pytest.importorskip("pxr")  # an install without the export extra cannot run these


@pytest.fixture(scope="session")
def results(tmp_path_factory):
    return demo_results(tmp_path_factory)


def test_stage_opens_and_the_values_read_back(results, tmp_path):
    from pxr import Usd, UsdGeom, UsdShade

    (path,) = export_results(results, "usd", tmp_path)
    assert path.suffix == ".usda" and path.read_text().startswith("#usda 1.0")
    stage = Usd.Stage.Open(str(path))
    assert stage is not None
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    entries = read_summary(results)["materials"]
    mats = [UsdShade.Material(p) for p in stage.Traverse() if p.IsA(UsdShade.Material)]
    assert len(mats) == len(entries)
    for entry in entries:
        fit = demo_fit(results, entry["slug"])
        p = principled_parameters(fit.model, fit.wavelengths_nm)
        name = entry["slug"].replace("-", "_")
        mat = UsdShade.Material(stage.GetPrimAtPath(f"/Materials/{name}"))
        assert mat and mat.GetPrim().GetCustomDataByKey("spectral_brdf:name") == entry["name"]
        preview = mat.ComputeSurfaceSource()[0]
        assert preview.GetIdAttr().Get() == "UsdPreviewSurface"
        np.testing.assert_allclose(tuple(preview.GetInput("diffuseColor").Get()), p.base_colour, rtol=1e-6)
        assert preview.GetInput("metallic").Get() == pytest.approx(p.metallic, rel=1e-6)
        assert preview.GetInput("roughness").Get() == pytest.approx(p.roughness, rel=1e-6)
        if p.specular_ior_level > 0 or p.metallic == 1:
            assert preview.GetInput("useSpecularWorkflow").Get() == 0
            assert preview.GetInput("ior").Get() == pytest.approx(p.ior, rel=1e-6)
        else:  # no specular lobe (a Lambertian fallback)
            assert preview.GetInput("useSpecularWorkflow").Get() == 1
            assert tuple(preview.GetInput("specularColor").Get()) == (0, 0, 0)
        openpbr = mat.ComputeSurfaceSource("mtlx")[0]
        assert openpbr.GetIdAttr().Get() == "ND_open_pbr_surface_surfaceshader"
        np.testing.assert_allclose(tuple(openpbr.GetInput("base_color").Get()), p.base_colour, rtol=1e-6)
        assert openpbr.GetInput("specular_roughness").Get() == pytest.approx(p.roughness, rel=1e-6)
        assert openpbr.GetInput("specular_ior").Get() == pytest.approx(p.ior, rel=1e-6)
        assert openpbr.GetInput("base_metalness").Get() == pytest.approx(p.metallic)
        sphere = stage.GetPrimAtPath(f"/Preview/{name}")
        bound = UsdShade.MaterialBindingAPI(sphere).ComputeBoundMaterial()[0]
        assert bound.GetPath() == mat.GetPath()


def test_one_material_by_name(results, tmp_path):
    from pxr import Usd, UsdShade

    (path,) = export_results(results, "usd", tmp_path, material="grey pavement")
    stage = Usd.Stage.Open(str(path))
    mats = [p.GetName() for p in stage.Traverse() if p.IsA(UsdShade.Material)]
    assert mats == ["grey_pavement"]
