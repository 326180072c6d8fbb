# SPDX-License-Identifier: GPL-3.0-or-later
"""Spectral BRDF Capture: measured spectral BRDFs from UAV hyperspectral surveys.

This file only registers and unregisters the Blender parts. Everything Blender-free lives
in :mod:`.core` and is importable without Blender.
"""

def register():
    from . import blender_registration

    blender_registration.register()


def unregister():
    from . import blender_registration

    blender_registration.unregister()
