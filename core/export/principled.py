# SPDX-License-Identifier: GPL-3.0-or-later
"""The Principled-BSDF parameters of a fit, for the exporters (MaterialX, USD, Mitsuba).

The same numbers as Blender's Fitted mode: the model's own
:meth:`core.brdf_models.BrdfModel.to_principled` (docs/SHADING.md), with a model that has no
Principled equivalent (RPV) reported as an :class:`InputError` naming the results file.
"""

from __future__ import annotations

from ..brdf_models import Principled
from ..errors import InputError

__all__ = ["Principled", "principled_parameters"]


def principled_parameters(model, wavelengths_nm, source=None) -> Principled:
    """Principled settings of a fitted model (:meth:`BrdfModel.to_principled`).

    Raises
    ------
    InputError
        A model with no Principled equivalent (an RPV fit).
    """
    try:
        return model.to_principled(wavelengths_nm)
    except ValueError as exc:
        raise InputError(source, str(exc)) from None
