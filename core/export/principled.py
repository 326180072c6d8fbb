# SPDX-License-Identifier: GPL-3.0-or-later
"""The Principled-BSDF parameters of a fit, for the exporters (MaterialX, USD, Mitsuba).

The same numbers as Blender's Fitted mode (``operators/shader_nodes.fitted_shading``,
docs/SHADING.md), computed here without bpy: base colour = the fitted albedo spectrum as
scene-linear Rec.709 (:mod:`core.preview`), clipped to 0-1; metallic and roughness as fitted
(``alpha = roughness**2``); a dielectric's ``specular_f0`` as ``IOR = (1 + sqrt(f0)) /
(1 - sqrt(f0))`` at specular level 0.5 (f0 = 0.04 <-> IOR 1.5), level 0 (no specular) for
``f0 = 0`` and for a Lambertian (then roughness 1, IOR 1.5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..brdf_models import DiffuseGGX, Lambertian, directional_hemispherical_reflectance
from ..errors import InputError

__all__ = ["Principled", "principled_parameters"]


@dataclass(frozen=True)
class Principled:
    """Principled BSDF settings of a fit (see the module docstring).

    Attributes
    ----------
    base_colour : tuple of 3 float
        Scene-linear Rec.709, 0-1.
    metallic, roughness, ior, specular_ior_level : float
    specular_f0 : float
        The dielectric's normal-incidence Fresnel reflectance (0 when there is no specular).
    albedo_colour : tuple of 3 float
        Directional-hemispherical reflectance at normal incidence, linear Rec.709, 0-1.
    model_name : str
        ``"diffuse_ggx"`` or ``"lambertian"``.
    """

    base_colour: tuple[float, float, float]
    metallic: float
    roughness: float
    ior: float
    specular_ior_level: float
    specular_f0: float
    albedo_colour: tuple[float, float, float]
    model_name: str


def principled_parameters(model, wavelengths_nm, source=None) -> Principled:
    """Principled settings of a fitted DiffuseGGX or Lambertian model.

    Raises
    ------
    InputError
        Another model (an RPV fit has no Principled equivalent).
    """
    from ..preview import spectra_to_rgb, true_colour_weights

    weights = true_colour_weights(wavelengths_nm, source=source)

    def rgb(spectrum):
        return tuple(float(v) for v in np.clip(spectra_to_rgb(spectrum, weights), 0.0, 1.0))

    albedo = rgb(directional_hemispherical_reflectance(model, 0.0))
    if isinstance(model, DiffuseGGX):
        f0 = float(model.specular_f0)
        if f0 > 0.0:
            root = math.sqrt(min(f0, 0.999999))
            ior, level = (1.0 + root) / (1.0 - root), 0.5
        else:
            ior, level = 1.5, 0.0
        return Principled(rgb(model.albedo), float(model.metallic), float(model.roughness),
                          ior, level, f0 if level > 0 else 0.0, albedo, "diffuse_ggx")
    if isinstance(model, Lambertian):
        return Principled(rgb(model.albedo), 0.0, 1.0, 1.5, 0.0, 0.0, albedo, "lambertian")
    raise InputError(source, f"no Principled BSDF equivalent of a {type(model).__name__} model")
