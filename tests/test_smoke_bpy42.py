# SPDX-License-Identifier: GPL-3.0-or-later
"""Smoke test on the oldest supported Blender: bpy 4.2 LTS (CPython 3.11) in .venv-bpy42.

In a subprocess with that interpreter, the repository is made importable under the package name
(a temporary folder holding a ``spectral_brdf`` symlink to the repository root), then the add-on
is registered, its operator, panel and command-line command checked, and unregistered.
"""

from __future__ import annotations

import json
import os
import subprocess
import textwrap
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
BPY42_PYTHON = REPO_ROOT / ".venv-bpy42" / "bin" / "python"

SCRIPT = textwrap.dedent(
    r'''
    import json, sys
    sys.path.insert(0, sys.argv[1])
    import bpy
    out = {"version": list(bpy.app.version)}
    bpy.ops.wm.read_factory_settings(use_empty=True)
    import spectral_brdf
    out["package_file"] = spectral_brdf.__file__
    from spectral_brdf import blender_registration as reg
    for cycle in range(2):
        spectral_brdf.register()
        out[f"registered_{cycle}"] = [
            hasattr(bpy.types, "SPECTRAL_BRDF_OT_generate_demo"),
            bpy.ops.spectral_brdf.generate_demo.idname(),
            hasattr(bpy.types, "SPECTRAL_BRDF_PT_main"),
            type(reg._cli_handle).__name__,
        ]
        try:
            bpy.ops.spectral_brdf.generate_demo(directory="")
            out["empty_folder_error"] = None
        except RuntimeError as err:
            out["empty_folder_error"] = str(err)
        out["cli_help"] = reg.cli_command(["--help"])
        spectral_brdf.unregister()
        out[f"unregistered_{cycle}"] = [hasattr(bpy.types, "SPECTRAL_BRDF_OT_generate_demo"),
                                        hasattr(bpy.types, "SPECTRAL_BRDF_PT_main"),
                                        reg._cli_handle is None]
    print("RESULT " + json.dumps(out))
    '''
)


def test_register_on_blender_42(tmp_path):
    assert BPY42_PYTHON.is_file(), f"{BPY42_PYTHON} missing: run tools/setup.sh (it makes .venv-bpy42)"
    (tmp_path / "spectral_brdf").symlink_to(REPO_ROOT, target_is_directory=True)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    proc = subprocess.run([str(BPY42_PYTHON), "-c", SCRIPT, str(tmp_path)], capture_output=True,
                          text=True, timeout=600, env=env, cwd=tmp_path)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = json.loads(lines[-1][len("RESULT "):])
    assert out["version"][:2] == [4, 2]
    assert out["package_file"] == str(tmp_path / "spectral_brdf" / "__init__.py")
    for cycle in range(2):
        assert out[f"registered_{cycle}"] == [True, "SPECTRAL_BRDF_OT_generate_demo", True, "PyCapsule"]
        assert out[f"unregistered_{cycle}"] == [False, False, True]
    assert "Choose a folder" in out["empty_folder_error"]
    assert out["cli_help"] == 0
