# SPDX-License-Identifier: GPL-3.0-or-later
"""The exporters' Principled mapping (core/export/principled.py, Blender-free) gives the same
numbers as Blender's Fitted mode (operators/shader_nodes.fitted_shading)."""

from __future__ import annotations

import numpy as np
import pytest

from spectral_brdf.core.brdf_models import RPV, DiffuseGGX, Lambertian
from spectral_brdf.core.errors import InputError
from spectral_brdf.core.export.principled import principled_parameters
from spectral_brdf.operators.shader_nodes import fitted_shading

WL = np.linspace(440.0, 900.0, 60)
_ALBEDO = 0.1 + 0.5 * np.exp(-0.5 * ((WL - 620.0) / 60.0) ** 2)


@pytest.mark.parametrize("model", [DiffuseGGX(_ALBEDO, 0.42, 0.04, 0.0), DiffuseGGX(_ALBEDO, 0.6, 0.06, 0.0),
                                   DiffuseGGX(_ALBEDO, 0.7, 0.04, 1.0), DiffuseGGX(_ALBEDO, 0.3, 0.0, 0.0),
                                   Lambertian(_ALBEDO)])
def test_same_numbers_as_blenders_fitted_mode(model):
    core = principled_parameters(model, WL)
    blender = fitted_shading(model, WL)
    assert core.base_colour == blender.base_colour
    assert core.albedo_colour == blender.albedo_colour
    assert (core.metallic, core.roughness, core.ior, core.specular_ior_level, core.model_name) == (
        blender.metallic, blender.roughness, blender.ior, blender.specular_ior_level, blender.model_name)


def test_rpv_has_no_principled_equivalent():
    with pytest.raises(InputError, match="no Principled BSDF equivalent"):
        principled_parameters(RPV(_ALBEDO, 0.8, -0.1, 0.7), WL)


def test_blender_cli_export_refuses_a_missing_results_folder(registration, tmp_path, capsys):
    # ``blender --command spectral_brdf export ...`` is core.cli's handler: one line, status 2.
    status = registration.cli_command(["export", str(tmp_path / "nothing"), "--format", "usd",
                                       "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.splitlines()
    assert status == 2 and len(err) == 1
    assert err[0].startswith("blender --command spectral_brdf: error: ") and "nothing" in err[0]
    assert not (tmp_path / "out").exists()
