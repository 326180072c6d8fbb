# SPDX-License-Identifier: GPL-3.0-or-later
"""Issue 9, Mitsuba 3: the Cycles render of a fitted material agrees with the Mitsuba render of
its fitted export (``core.export`` format ``mitsuba``) within 5 % in linear RGB.

Needs core/export (the Mitsuba exporter). Setup, the same on both sides: a large plane (normal
+Z) under a directional light of irradiance E at incidence ``theta_i`` (local frame of
docs/DESIGN.md: w_i in the x-z plane), seen by an orthographic camera along ``-w_o``, direct
light only. Mitsuba renders in ``scalar_spectral`` (a D65 emitter, RGB film) in a subprocess
(drjit and the bpy module are kept apart); its BRDF in RGB is the material's pixel over the pixel
of a white Lambertian in the same scene, divided by pi, per channel (a reflectance panel: E and
cos(theta_i) cancel, and the ratio is the project's white-balanced D65 true colour,
core.preview.true_colour_weights). Cycles' is the pixel over E cos(theta_i)
(tests/blender/test_shading_render.py). Three incidence ranges below 60 deg, where Cycles'
Principled follows the fitted model within 3 % (docs/SHADING.md).
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from test_shading_render import (GEOMETRIES, STRENGTH_W_M2, aim_camera, aim_sun, bench,  # noqa: F401
                                 direction, render, results, show)

FITTED_TYPES = {"principled", "roughplastic", "roughconductor", "plastic", "conductor", "diffuse",
                "twosided", "blendbsdf"}

MITSUBA_SCRIPT = textwrap.dedent(
    r'''
    import json, math, sys
    import numpy as np
    import mitsuba as mi
    mi.set_variant("scalar_spectral")
    job = json.loads(sys.argv[1])

    def scene(bsdf_xml, w_i, w_o):
        up = "0, 0, 1" if abs(w_o[2]) < 0.99 else "0, 1, 0"
        origin = ", ".join(f"{50.0 * v:.9g}" for v in w_o)
        towards = ", ".join(f"{-v:.9g}" for v in w_i)
        return f"""<scene version="3.0.0">
          <integrator type="direct"/>
          <sensor type="orthographic">
            <transform name="to_world"><scale x="0.5" y="0.5"/>
              <lookat origin="{origin}" target="0, 0, 0" up="{up}"/></transform>
            <sampler type="independent"><integer name="sample_count" value="{job['spp']}"/></sampler>
            <film type="hdrfilm"><integer name="width" value="4"/><integer name="height" value="4"/>
              <rfilter type="box"/><string name="pixel_format" value="rgb"/></film>
          </sensor>
          <emitter type="directional"><vector name="direction" value="{towards}"/>
            <spectrum type="d65" name="irradiance"/></emitter>
          <shape type="rectangle"><transform name="to_world"><scale value="100"/></transform>
            {bsdf_xml}</shape>
        </scene>"""

    out = []
    white = '<bsdf type="diffuse"><spectrum name="reflectance" value="1"/></bsdf>'
    for w_i, w_o in job["geometries"]:
        row = []
        for bsdf in (job["bsdf"], white):
            path = job["folder"] + "/_cycles_check.xml"  # next to the export: relative paths
            with open(path, "w") as f:
                f.write(scene(bsdf, w_i, w_o))
            img = np.array(mi.render(mi.load_file(path)), dtype=np.float64)
            row.append(img[..., :3].mean(axis=(0, 1)).tolist())
        out.append(row)
    print("RESULT " + json.dumps(out))
    '''
)


def fitted_bsdf(xml_path: Path, slug: str, name: str) -> str:
    """The exported fitted BSDF of one material, as XML text."""
    root = ET.parse(xml_path).getroot()
    found = [e for e in root.iter("bsdf") if e.get("id") and e.get("type") in FITTED_TYPES]
    exact = [e for e in found if e.get("id") in (slug, name)]
    close = [e for e in found if slug in e.get("id") or name in e.get("id")]
    chosen = (exact or close or [None])[0]
    assert chosen is not None, (xml_path, slug, [(e.get("id"), e.get("type")) for e in found])
    return ET.tostring(chosen, encoding="unicode")


def mitsuba_brdf_rgb(xml_path: Path, bsdf_xml: str, geometries, spp: int = 256) -> np.ndarray:
    """(G, 3) Mitsuba's BRDF (1/sr) in linear RGB at each (w_i, w_o)."""
    import math

    job = {"folder": str(xml_path.parent), "bsdf": bsdf_xml, "spp": spp,
           "geometries": [[list(map(float, a)), list(map(float, b))] for a, b in geometries]}
    proc = subprocess.run([sys.executable, "-c", MITSUBA_SCRIPT, json.dumps(job)],
                          capture_output=True, text=True, timeout=900)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    pixels = np.asarray(json.loads(lines[-1][len("RESULT "):]))  # (G, 2, 3): material, white
    return pixels[:, 0] / pixels[:, 1] / math.pi


def test_cycles_fitted_render_agrees_with_the_mitsuba_export(bench, tmp_path):  # noqa: F811
    from spectral_brdf.core.export import export_results

    folder = Path(bench["scene"].spectral_brdf.results_dir)
    worst = {}
    for b in bench["built"]:
        out = tmp_path / b.slug
        written = [Path(p) for p in export_results(folder, "mitsuba", out, material=b.name)]
        xml = [p for p in written if p.suffix == ".xml"]
        assert xml, written
        bsdf = fitted_bsdf(xml[0], b.slug, b.name)
        geometries = [(direction(ti), direction(to, po)) for ti, to, po in GEOMETRIES]
        mitsuba = mitsuba_brdf_rgb(xml[0], bsdf, geometries)
        show(bench, b, 0)  # Fitted
        for k, (w_i, w_o) in enumerate(geometries):
            aim_sun(bench["sun"], w_i)
            aim_camera(bench["cam"], w_o)
            px = render(bench["scene"], tmp_path / f"{b.slug}-{k}.exr").mean(axis=(0, 1))
            cycles = px / (STRENGTH_W_M2 * w_i[2])
            np.testing.assert_allclose(cycles, mitsuba[k], rtol=0.05,
                                       err_msg=f"{b.name} at {GEOMETRIES[k]}")
            worst[b.name] = max(worst.get(b.name, 0.0), float(np.max(np.abs(cycles / mitsuba[k] - 1))))
    assert len(worst) == len(bench["built"]) >= 6
    print("Cycles / Mitsuba, largest deviation per material:", json.dumps(worst))
