# SPDX-License-Identifier: GPL-3.0-or-later
"""Fixtures for the tests that run inside the bpy module (Blender as a Python module).

Every test here starts from factory settings with an empty scene; ``addon`` registers the
extension from the source tree (the editable ``spectral_brdf`` package) and unregisters it after.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import bpy
import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
PLATFORMS = ("linux-x64", "windows-x64", "macos-x64", "macos-arm64")


@pytest.fixture(autouse=True)
def factory_empty_scene():
    """Reset Blender to factory settings with an empty scene before each test."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield


@pytest.fixture
def addon(factory_empty_scene):
    """The ``spectral_brdf`` package, registered with Blender for the duration of one test."""
    import spectral_brdf

    spectral_brdf.register()
    try:
        yield spectral_brdf
    finally:
        spectral_brdf.unregister()


@pytest.fixture
def registration(addon):
    """The registered add-on's ``blender_registration`` module (class list, CLI callback)."""
    from spectral_brdf import blender_registration

    return blender_registration


def _stderr_of(fn) -> str:
    """Run ``fn()`` and return what it wrote to the process's stderr (C level, fd 2)."""
    import os
    import sys
    import tempfile

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as capture:
        os.dup2(capture.fileno(), 2)
        try:
            fn()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        capture.seek(0)
        return capture.read().decode("utf-8", "replace")


@pytest.fixture
def cli_id_is_registered():
    """A probe: True if Blender's command registry already holds a command with this id.

    Blender keeps that registry in C; registering the same id a second time prints
    ``registered duplicate command`` on stderr. The probe's own registration is removed again.
    """

    def probe(command_id: str) -> bool:
        handles = []
        err = _stderr_of(lambda: handles.append(bpy.utils.register_cli_command(command_id, lambda argv: 0)))
        bpy.utils.unregister_cli_command(handles[0])
        return f'duplicate command "{command_id}"' in err

    return probe


@pytest.fixture(scope="session")
def extension_zips() -> dict[str, Path]:
    """The per-platform zips, freshly built from the working tree by tools/build_extension.py.

    The build reuses the wheels already in wheels/ (tools/run_tests.sh downloads them first), so
    it takes about two seconds; it always rebuilds so the zips match the sources under test.
    """
    proc = subprocess.run([sys.executable, str(REPO_ROOT / "tools" / "build_extension.py")],
                          capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    zips = {p: REPO_ROOT / "dist" / f"spectral_brdf-0.1.0-{p.replace('-', '_')}.zip" for p in PLATFORMS}
    assert all(path.is_file() for path in zips.values())
    return zips
