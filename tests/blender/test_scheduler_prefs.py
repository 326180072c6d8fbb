# SPDX-License-Identifier: GPL-3.0-or-later
"""Where *Measure BRDFs* runs its blocks: the add-on's preferences (threads by default), and
threads when a Dask scheduler is asked for but dask is not in Blender's Python."""

from __future__ import annotations

from types import SimpleNamespace

import bpy
import pytest


def _context(scheduler=None, threads=0, address=""):
    """A stand-in for bpy.context with the add-on's preferences (or none: not enabled)."""
    from spectral_brdf import blender_properties

    addons = {}
    if scheduler is not None:
        prefs = SimpleNamespace(scheduler=scheduler, threads=threads, dask_address=address)
        addons[blender_properties.__package__] = SimpleNamespace(preferences=prefs)
    return SimpleNamespace(preferences=SimpleNamespace(addons=addons))


def test_the_preferences_class_is_registered_under_the_package_name(addon):
    from spectral_brdf import blender_properties

    cls = blender_properties.SPECTRAL_BRDF_AP_preferences
    assert cls.bl_idname == addon.__name__ == blender_properties.__package__
    assert cls.is_registered
    assert bpy.types.AddonPreferences in cls.__mro__


@pytest.mark.parametrize("prefs, text", [
    (dict(), "threads"),  # the add-on not enabled as such (or no preferences yet)
    (dict(scheduler="THREADS", threads=0), "threads"),
    (dict(scheduler="THREADS", threads=3), "threads:3"),
    (dict(scheduler="SERIAL"), "serial"),
    (dict(scheduler="DASK", address=" tcp://10.0.0.5:8786 "), "tcp://10.0.0.5:8786"),
])
def test_preferences_give_the_scheduler_spec(addon, prefs, text):
    from spectral_brdf.blender_properties import scheduler_text
    from spectral_brdf.operators.pipeline_ops import blender_scheduler

    ctx = _context(**prefs)
    assert scheduler_text(ctx) == text
    spec = blender_scheduler(ctx)
    assert str(spec) == text or spec.kind == "address"


def test_a_dask_address_without_dask_falls_back_to_threads(addon, monkeypatch):
    from spectral_brdf.core import scheduler
    from spectral_brdf.operators.pipeline_ops import blender_scheduler

    def absent(spec):
        raise scheduler.SchedulerError("--scheduler", "dask.distributed is not installed")

    monkeypatch.setattr(scheduler, "check_available", absent)
    spec = blender_scheduler(_context("DASK", address="tcp://127.0.0.1:8786"))
    assert spec.kind == "threads"


def test_a_malformed_address_names_the_preference(addon):
    from spectral_brdf.core.errors import InputError
    from spectral_brdf.operators.pipeline_ops import blender_scheduler

    with pytest.raises(InputError, match="Preferences > Add-ons > Spectral BRDF"):
        blender_scheduler(_context("DASK", address="udp://host:1"))
