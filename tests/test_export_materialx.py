# SPDX-License-Identifier: GPL-3.0-or-later
"""MaterialX export: the document read back with MaterialX, validated against its standard
library, and its values equal to the fits' Principled parameters."""

from __future__ import annotations

import numpy as np
import pytest

from export_demo import demo_fit, demo_results
from spectral_brdf.core.brdf_models import DiffuseGGX, Lambertian
from spectral_brdf.core.export import export_results
from spectral_brdf.core.export.principled import principled_parameters
from spectral_brdf.core.results import read_summary

mx = pytest.importorskip("MaterialX")  # an install without the export extra cannot run these


@pytest.fixture(scope="session")
def results(tmp_path_factory):
    return demo_results(tmp_path_factory)


def test_document_validates_and_holds_every_fit(results, tmp_path):
    (path,) = export_results(results, "materialx", tmp_path)
    doc = mx.createDocument()
    mx.readFromXmlFile(doc, str(path))
    lib = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), lib)
    doc.importLibrary(lib)
    valid, message = doc.validate()
    assert valid, message
    assert doc.getColorSpace() == "lin_rec709"
    entries = read_summary(results)["materials"]
    materials = doc.getMaterialNodes()
    assert len(materials) == len(entries)
    seen_fallback = False
    for entry in entries:
        fit = demo_fit(results, entry["slug"])
        p = principled_parameters(fit.model, fit.wavelengths_nm)
        name = entry["slug"].replace("-", "_")
        material = doc.getNode(f"M_{name}")
        shader = mx.getShaderNodes(material)[0]
        assert shader.getCategory() == "open_pbr_surface" and shader.getName() == f"SR_{name}"
        assert shader.getNodeDef().getName() == "ND_open_pbr_surface_surfaceshader"
        np.testing.assert_allclose(shader.getInputValue("base_color").asTuple(), p.base_colour,
                                   rtol=1e-5, atol=1e-7)
        for key, want in (("base_metalness", p.metallic), ("specular_roughness", p.roughness),
                          ("specular_ior", p.ior), ("specular_weight", 2 * p.specular_ior_level)):
            assert shader.getInputValue(key) == pytest.approx(want, rel=1e-5), (entry["slug"], key)
        if isinstance(fit.model, Lambertian):
            seen_fallback = True
            assert shader.getInputValue("specular_weight") == 0
            assert shader.getInputValue("specular_roughness") == 1
        else:
            assert isinstance(fit.model, DiffuseGGX)
            f0 = ((shader.getInputValue("specular_ior") - 1) / (shader.getInputValue("specular_ior") + 1)) ** 2
            assert f0 == pytest.approx(fit.model.specular_f0, rel=1e-4)
    assert seen_fallback  # the red roof tile (11 cells) falls back to a Lambertian


def test_principled_mapping_known_answers():
    wl = np.linspace(400, 700, 31)
    p = principled_parameters(DiffuseGGX(np.full(31, 0.5), 0.4, 0.04, 0.0), wl)
    assert p.ior == pytest.approx(1.5) and p.specular_ior_level == 0.5
    np.testing.assert_allclose(p.base_colour, 0.5, rtol=1e-9)  # white-balanced: flat -> grey
    assert p.roughness == 0.4 and p.metallic == 0.0
    metal = principled_parameters(DiffuseGGX(np.full(31, 0.9), 0.3, 0.04, 1.0), wl)
    assert metal.metallic == 1.0 and metal.base_colour == pytest.approx((0.9, 0.9, 0.9))
    none = principled_parameters(DiffuseGGX(np.full(31, 0.5), 0.3, 0.0, 0.0), wl)
    assert none.specular_ior_level == 0.0 and none.specular_f0 == 0.0
