# SPDX-License-Identifier: GPL-3.0-or-later
"""The lobe viewer's Geometry Nodes and drivers on the oldest and the newest Blender: bpy 4.2
LTS and bpy 5.1 (.venv-bpy42, .venv-bpy51; bpy and numpy only, so the lobes are made from a
hand-built core.lobes.LobeSet rather than a results folder). The evaluated radii follow the
driven band, luminance, log and range settings."""

from __future__ import annotations

import json
import os
import subprocess
import textwrap
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]

SCRIPT = textwrap.dedent(
    r'''
    import json, sys
    sys.path.insert(0, sys.argv[1])
    import bpy
    import numpy as np
    bpy.ops.wm.read_factory_settings(use_empty=True)
    import spectral_brdf
    spectral_brdf.register()
    from spectral_brdf.core import lobes
    from spectral_brdf.operators.lobes import show_lobes

    T, P, B = 4, 6, 5
    d, fs, fv = lobes.hemisphere_grid(np.linspace(0, 90, T + 1), np.linspace(0, 360, P + 1))
    rng = np.random.default_rng(1)
    made = []
    for i in range(2):
        values = rng.uniform(0.01, 0.4, (d.shape[0], B))
        measured = rng.uniform(size=d.shape[0]) < 0.6
        made.append(lobes.Lobe(i, (30.0 * i, 30.0 * i + 30), 30.0 * i + 15, values,
                               values.mean(axis=1), measured, fs, fv))
    top = max(max(x.values.max(), x.luminance.max()) for x in made)
    ls = lobes.LobeSet(d, 500.0, 50.0, tuple(made), 1.0 / top, top / 1000.0, 1.0 / 3.0)
    sc = bpy.context.scene
    props = sc.spectral_brdf
    props.lobe_band_nm = 600.0
    obs = show_lobes(bpy.context, ls, "t")

    def radii(ob):
        dg = bpy.context.evaluated_depsgraph_get()
        ev = ob.evaluated_get(dg)
        m = ev.to_mesh()
        co = np.empty(len(m.vertices) * 3, np.float32)
        m.vertices.foreach_get("co", co)
        ev.to_mesh_clear()
        return np.linalg.norm(co.reshape(-1, 3)[:d.shape[0]], axis=1)

    worst = 0.0
    def check(got, expected):
        global worst
        worst = max(worst, float(np.max(np.abs(got - expected))))

    for band_nm, k in ((600.0, 2), (520.0, 0), (690.0, 4)):
        props.lobe_band_nm = band_nm
        for ob, lo in zip(obs, made):
            check(radii(ob), lobes.radii(lo.values[:, k], ls))
    props.lobe_luminance = True
    check(radii(obs[1]), lobes.radii(made[1].luminance, ls))
    props.lobe_log = True
    check(radii(obs[1]), lobes.radii(made[1].luminance, ls, log=True))
    props.lobe_theta_i_range = 1
    hidden = [len(radii(ob)) for ob in obs]
    print("RESULT " + json.dumps({"version": list(bpy.app.version), "worst": worst,
                                  "hidden": hidden, "objects": len(obs)}))
    spectral_brdf.unregister()
    '''
)


@pytest.mark.parametrize("venv, version", [(".venv-bpy42", [4, 2]), (".venv-bpy51", [5, 1])])
def test_lobes_on_other_blenders(tmp_path, venv, version):
    python = REPO_ROOT / venv / "bin" / "python"
    assert python.is_file(), f"{python} missing: run tools/setup.sh"
    (tmp_path / "spectral_brdf").symlink_to(REPO_ROOT, target_is_directory=True)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    proc = subprocess.run([str(python), "-c", SCRIPT, str(tmp_path)], capture_output=True,
                          text=True, timeout=600, env=env, cwd=tmp_path)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = json.loads(lines[-1][len("RESULT "):])
    assert out["version"][:2] == version
    assert out["objects"] == 2
    assert out["worst"] < 1e-5, out
    assert out["hidden"][0] == 0 and out["hidden"][1] == 25  # T * P + 1 lobe vertices shown
