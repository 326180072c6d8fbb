# SPDX-License-Identifier: GPL-3.0-or-later
"""``blender --command spectral_brdf ...``: the registered callback runs core.cli.main.

The bpy module has no ``--command`` switch, so the tests call the callback that
blender_registration handed to ``bpy.utils.register_cli_command`` (it keeps the reference).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

CONSOLE_SCRIPT = Path(sys.executable).with_name("spectral-brdf")


def test_command_id_is_registered_and_removed(registration, cli_id_is_registered):
    assert cli_id_is_registered("spectral_brdf")
    import spectral_brdf

    spectral_brdf.unregister()
    try:
        assert not cli_id_is_registered("spectral_brdf")
    finally:
        spectral_brdf.register()  # the fixture unregisters at the end


def test_info_matches_console_script(registration, shared_data, capsys):
    path = shared_data / "corn-kernel-envi-bil" / "corn-kernel-hyperspectral.hdr"
    status = registration.cli_command(["info", str(path)])
    out = capsys.readouterr()
    assert status == 0, out.err
    console = subprocess.run([str(CONSOLE_SCRIPT), "info", str(path)],
                             capture_output=True, text=True, timeout=300)
    assert console.returncode == 0, console.stderr
    assert out.out == console.stdout
    assert "580" in out.out  # the cube's band count


def test_bad_path_is_one_line_and_status_2(registration, tmp_path, capsys):
    missing = tmp_path / "no_such_cube.hdr"
    status = registration.cli_command(["info", str(missing)])
    out = capsys.readouterr()
    assert status == 2
    lines = out.err.splitlines()
    assert len(lines) == 1, out.err
    assert lines[0].startswith("blender --command spectral_brdf: error: ")
    assert str(missing) in lines[0]
    assert out.out == ""


def test_usage_error_names_the_blender_prog(registration, capsys):
    status = registration.cli_command(["no-such-subcommand"])
    err = capsys.readouterr().err
    assert status == 2
    assert "blender --command spectral_brdf" in err
