# SPDX-License-Identifier: GPL-3.0-or-later
"""Install the built linux-x64 zip the way a user does (Install from Disk) and use it.

Runs in a subprocess with a temporary BLENDER_USER_RESOURCES, so the user's Blender
configuration is never touched and the extension is imported as
``bl_ext.user_default.spectral_brdf`` with its bundled wheels extracted by Blender itself. Done
three times from the same zip: in bpy 4.2 (the oldest supported Blender), in bpy 5.0 (CPython
3.11, numpy 1.26: the cp311 wheels) and in bpy 5.1 (CPython 3.13, numpy 2: the cp313 wheels),
which shows the two wheel sets coexist in one package.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from packaging.utils import canonicalize_name

REPO_ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO_ROOT / "tools"))
import build_extension  # noqa: E402

INSTALL_SCRIPT = textwrap.dedent(
    r'''
    import json, os, sys, tempfile
    import bpy

    zip_path, user_dir = sys.argv[1], sys.argv[2]
    out = {"version": list(bpy.app.version)}
    module = "bl_ext.user_default.spectral_brdf"

    def stderr_of(fn):
        sys.stderr.flush()
        saved = os.dup(2)
        with tempfile.TemporaryFile() as cap:
            os.dup2(cap.fileno(), 2)
            try:
                fn()
            finally:
                os.dup2(saved, 2)
                os.close(saved)
            cap.seek(0)
            return cap.read().decode("utf-8", "replace")

    def cli_registered():
        handles = []
        err = stderr_of(lambda: handles.append(bpy.utils.register_cli_command("spectral_brdf", lambda a: 0)))
        bpy.utils.unregister_cli_command(handles[0])
        return 'duplicate command "spectral_brdf"' in err

    out["install"] = sorted(bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo="user_default", enable_on_install=True))
    out["enabled"] = module in bpy.context.preferences.addons.keys()
    out["operator"] = hasattr(bpy.types, "SPECTRAL_BRDF_OT_generate_demo") and \
        bpy.ops.spectral_brdf.generate_demo.idname() == "SPECTRAL_BRDF_OT_generate_demo"
    out["panel"] = hasattr(bpy.types, "SPECTRAL_BRDF_PT_main")
    reg = sys.modules[module + ".blender_registration"]
    out["registration_file"] = reg.__file__
    out["cli_handle"] = type(reg._cli_handle).__name__
    out["cli_registered"] = cli_registered()
    out["cli_help"] = reg.cli_command(["--help"])

    site = os.path.join(user_dir, "extensions", ".local", "lib",
                        "python%d.%d" % sys.version_info[:2], "site-packages")
    installed = {}
    for entry in sorted(os.listdir(site)):
        if entry.endswith(".dist-info"):
            with open(os.path.join(site, entry, "WHEEL")) as fh:
                tags = [l.split(":", 1)[1].strip() for l in fh if l.startswith("Tag:")]
            installed[entry[:-len(".dist-info")]] = tags
    out["installed"] = installed

    # The bundled wheels must work inside Blender against the numpy Blender ships.
    sys.path.insert(0, site)
    import numpy as np
    import scipy.spatial, OpenEXR, PIL.Image, laspy, lazrs, spectral, tifffile, colour
    import plyfile, tomli_w, imageio
    mods = (scipy, OpenEXR, PIL, laspy, lazrs, spectral, tifffile, colour, plyfile, tomli_w, imageio)
    out["bundled_from_site"] = {m.__name__: m.__file__.startswith(site) for m in mods}
    out["numpy"] = [np.__version__, np.__file__.startswith(site)]
    rng = np.random.default_rng(0)
    pts = rng.random((200, 3))
    dist, idx = scipy.spatial.cKDTree(pts).query(pts[:5], k=1)
    out["kdtree_self_distance"] = float(dist.max())
    work = tempfile.mkdtemp()
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales, header.offsets = np.full(3, 0.001), np.zeros(3)
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0] * 100, pts[:, 1] * 100, pts[:, 2] * 10
    las.write(os.path.join(work, "p.laz"), laz_backend=laspy.LazBackend.Lazrs)
    back = laspy.read(os.path.join(work, "p.laz"))
    out["laz_roundtrip_max_err"] = float(np.abs(np.asarray(back.x) - pts[:, 0] * 100).max())
    img = rng.random((4, 5, 3)).astype(np.float32)
    with OpenEXR.File({"type": OpenEXR.scanlineimage}, {"RGB": img}) as f:
        f.write(os.path.join(work, "i.exr"))
    with OpenEXR.File(os.path.join(work, "i.exr")) as f:
        out["exr_roundtrip_equal"] = bool(np.array_equal(f.channels()["RGB"].pixels, img))
    rgb8 = (img * 255).astype(np.uint8)
    PIL.Image.fromarray(rgb8).save(os.path.join(work, "i.png"))
    out["png_roundtrip_equal"] = bool(np.array_equal(np.asarray(PIL.Image.open(os.path.join(work, "i.png"))), rgb8))
    tifffile.imwrite(os.path.join(work, "c.tif"), img)
    out["tiff_roundtrip_equal"] = bool(np.array_equal(tifffile.imread(os.path.join(work, "c.tif")), img))
    out["srgb_white"] = [float(v) for v in colour.XYZ_to_sRGB(colour.xy_to_XYZ(colour.CCS_ILLUMINANTS[
        "CIE 1931 2 Degree Standard Observer"]["D65"]))]

    # The whole synthetic generator, run by the installed operator on the bundled wheels.
    demo_dir = os.path.join(work, "demo")
    out["demo"] = sorted(bpy.ops.spectral_brdf.generate_demo(directory=demo_dir, size="tiny"))
    out["demo_survey"] = os.path.isfile(os.path.join(demo_dir, "survey.toml"))
    out["core_from_extension"] = sys.modules[module + ".core.synthetic.generate"].__file__.startswith(user_dir)
    # ...and imported by the installed importer: point cloud, swaths, sun, flight lines.
    out["import_survey"] = sorted(bpy.ops.spectral_brdf.import_survey(
        filepath=os.path.join(demo_dir, "survey.toml")))
    out["imported_kinds"] = sorted(ob.spectral_brdf.kind for ob in bpy.data.objects
                                   if ob.spectral_brdf.kind != "NONE")
    cloud = [ob for ob in bpy.data.objects if ob.spectral_brdf.kind == "POINT_CLOUD"]
    out["cloud_vertices"] = len(cloud[0].data.vertices) if cloud else 0
    out["cloud_points_in_file"] = int(laspy.read(os.path.join(demo_dir, "cloud.laz")).header.point_count)
    # ...segmented: the label maps join the swath materials' nodes (on 4.x also where the user
    # switched the material's nodes off), the counts are the core's; normals, shown as colours.
    props = bpy.context.scene.spectral_brdf
    swath_mats = [ob.active_material for ob in bpy.data.objects if ob.spectral_brdf.kind == "SWATH"]
    if bpy.app.version < (5, 0, 0):
        swath_mats[0].use_nodes = False
    out["segment"] = sorted(bpy.ops.spectral_brdf.segment())
    core = sys.modules[module + ".core.pipeline"].segment_survey(props.survey_path)
    totals = [sum(int(r.counts[i]) for r in core.values()) for i in range(len(props.materials))]
    out["segment_equals_core"] = [m.samples_segmented for m in props.materials] == totals
    out["segmented_pixels"] = sum(totals)
    out["label_nodes"] = sorted({n.name for m in swath_mats for n in m.node_tree.nodes
                                 if n.name.startswith("SBRDF Label")})
    out["swath_nodes_on"] = bpy.app.version >= (5, 0, 0) or all(m.use_nodes for m in swath_mats)
    out["normals"] = sorted(bpy.ops.spectral_brdf.compute_normals(k=8))
    props.show_normals_colour = True
    out["shown_colour"] = cloud[0].data.color_attributes.active_color_name if cloud else ""

    bpy.ops.preferences.addon_disable(module=module)
    out["after_disable_operator"] = hasattr(bpy.types, "SPECTRAL_BRDF_OT_generate_demo")
    out["after_disable_cli_registered"] = cli_registered()
    print("RESULT " + json.dumps(out))
    '''
)


@pytest.fixture(scope="module")
def linux_zip(extension_zips) -> Path:
    return extension_zips["linux-x64"]


# (interpreter, expected Blender series, CPython tag, numpy major.minor prefix)
BLENDERS = {
    "bpy42-cp311": (REPO_ROOT / ".venv-bpy42" / "bin" / "python", (4, 2), "cp311", "1.26."),
    "bpy50-cp311": (Path(sys.executable), (5, 0), "cp311", "1.26."),
    "bpy51-cp313": (REPO_ROOT / ".venv-bpy51" / "bin" / "python", (5, 1), "cp313", "2."),
}


@pytest.fixture(scope="module", params=sorted(BLENDERS))
def installed(request, linux_zip, tmp_path_factory) -> dict:
    python, series, cp_tag, numpy_prefix = BLENDERS[request.param]
    assert python.is_file(), f"{python} missing: run tools/setup.sh"
    user_dir = tmp_path_factory.mktemp("blender_user")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["BLENDER_USER_RESOURCES"] = str(user_dir)
    proc = subprocess.run([str(python), "-c", INSTALL_SCRIPT, str(linux_zip), str(user_dir)],
                          capture_output=True, text=True, timeout=600, env=env, cwd=user_dir)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads(lines[-1][len("RESULT "):])
    result.update(user_dir=str(user_dir), series=series, cp_tag=cp_tag, numpy_prefix=numpy_prefix)
    return result


def test_install_enables_the_extension(installed):
    assert tuple(installed["version"][:2]) == installed["series"]
    assert installed["install"] == ["FINISHED"]
    assert installed["enabled"]
    assert installed["registration_file"].startswith(installed["user_dir"])
    assert installed["operator"] and installed["panel"]


def test_cli_command_registered_then_removed_on_disable(installed):
    assert installed["cli_handle"] == "PyCapsule"
    assert installed["cli_registered"]
    assert installed["cli_help"] == 0
    assert not installed["after_disable_operator"]
    assert not installed["after_disable_cli_registered"]


def test_blender_extracted_exactly_the_cp311_wheels(installed):
    pins = {(p.name, str(p.version)) for p in build_extension.read_pins()}
    got = set()
    for dist_info, tags in installed["installed"].items():
        name, version = dist_info.rsplit("-", 1)
        got.add((canonicalize_name(name), version))
        assert tags, dist_info
        for tag in tags:
            py, abi, plat = tag.split("-")
            assert py in (installed["cp_tag"], "py3") or abi == "abi3", tag
            assert plat == "any" or (plat.startswith("manylinux") and plat.endswith("x86_64")), tag
    assert got == pins
    assert not any(name == "numpy" for name, _ in got)


def test_bundled_wheels_work_with_blenders_numpy(installed):
    assert all(installed["bundled_from_site"].values()), installed["bundled_from_site"]
    version, numpy_bundled = installed["numpy"]
    assert version.startswith(installed["numpy_prefix"]) and not numpy_bundled
    assert installed["kdtree_self_distance"] == 0.0
    assert installed["laz_roundtrip_max_err"] <= 0.0005  # half the 1 mm LAS scale
    assert installed["exr_roundtrip_equal"]
    assert installed["png_roundtrip_equal"]
    assert installed["tiff_roundtrip_equal"]
    # D65 white is sRGB (1, 1, 1) within the 4-decimal rounding of the primaries.
    assert installed["srgb_white"] == pytest.approx([1.0, 1.0, 1.0], abs=2e-3)


def test_installed_operator_generates_the_demo_survey(installed):
    assert installed["demo"] == ["FINISHED"]
    assert installed["demo_survey"]
    assert installed["core_from_extension"]


def test_installed_extension_imports_the_demo_survey(installed):
    assert installed["import_survey"] == ["FINISHED"]
    assert installed["imported_kinds"] == ["FLIGHT_LINE", "FLIGHT_LINE", "POINT_CLOUD", "SUN",
                                           "SWATH", "SWATH"]
    assert installed["cloud_vertices"] == installed["cloud_points_in_file"] > 10000


def test_installed_extension_segments_and_computes_normals(installed):
    assert installed["segment"] == ["FINISHED"]
    assert installed["segment_equals_core"] and installed["segmented_pixels"] > 200_000
    assert installed["label_nodes"] == ["SBRDF Label Colour", "SBRDF Label Mix", "SBRDF Labels"]
    assert installed["swath_nodes_on"]
    assert installed["normals"] == ["FINISHED"]
    assert installed["shown_colour"] == "sbrdf_normal_colour"
