# SPDX-License-Identifier: GPL-3.0-or-later
"""The built per-platform zips: what is in them, and which wheels Blender itself would pick.

The wheel choice is checked with Blender's own code (bl_pkg's platform/Python filter and the
wheel manager's de-duplication), run for every platform and for CPython 3.11 and 3.13, so the
cp311 and cp313 wheels are shown to coexist in one package.
"""

from __future__ import annotations

import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import bl_pkg.bl_extension_ops as bl_ops
import pytest
from _bpy_internal.extensions import wheel_manager
from packaging.tags import Tag
from packaging.utils import canonicalize_name, parse_wheel_filename

REPO_ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO_ROOT / "tools"))
import build_extension  # noqa: E402

PLATFORMS = ["linux-x64", "windows-x64", "macos-x64", "macos-arm64"]
# What sysconfig.get_platform() says inside an official Blender build of each platform.
SYSCONFIG_PLATFORM = {"linux-x64": "linux-x86_64", "windows-x64": "win-amd64",
                      "macos-x64": "macosx-11.2-x86_64", "macos-arm64": "macosx-11.2-arm64"}


@pytest.fixture(scope="module")
def zips(extension_zips) -> dict[str, Path]:
    return extension_zips


def _zip_manifest(path: Path) -> dict:
    with zipfile.ZipFile(path) as zf:
        return tomllib.loads(zf.read("blender_manifest.toml").decode("utf-8"))


def _blender_selection(wheels: list[str], platform: str, python: tuple[int, int], monkeypatch) -> list[str]:
    """The wheels Blender installs for this platform and Python, by Blender's own functions."""
    with monkeypatch.context() as m:
        m.setattr(sysconfig, "get_platform", lambda: SYSCONFIG_PLATFORM[platform])
        m.setattr(sys, "version_info", (*python, 0, "final", 0))
        compatible = bl_ops._extensions_wheel_filter_for_this_system(wheels)
    skip = wheel_manager.wheel_list_deduplicate_as_skip_set([("spectral_brdf", compatible)])
    return sorted(w for w in compatible if w not in skip)


def test_zip_contents(zips):
    for platform, path in zips.items():
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
        assert {"__init__.py", "blender_manifest.toml", "blender_registration.py",
                "operators/demo.py", "panels/main.py", "core/cli.py", "core/errors.py"} <= names
        for name in names:
            top = name.split("/")[0]
            assert top not in {"tests", "bench", "tools", "dist", "build", ".git", ".ci"}, name
            assert not top.startswith(".venv") and "__pycache__" not in name, name
            assert not name.endswith((".pyc", ".zip")) and name != "pyproject.toml", name
        listed = {w.removeprefix("./") for w in _zip_manifest(path)["build"]["generated"]["wheels"]}
        assert {n for n in names if n.startswith("wheels/")} == listed, platform


def test_manifest_lists_every_wheel_once_and_no_numpy(zips):
    with open(REPO_ROOT / "blender_manifest.toml", "rb") as fh:
        manifest = tomllib.load(fh)
    wheels = manifest["wheels"]
    assert len(wheels) == len(set(wheels))
    per_pin = {}
    for w in wheels:
        name, version, _build, tags = parse_wheel_filename(Path(w).name)
        per_pin.setdefault((canonicalize_name(name), version), set()).update(tags)
    assert set(per_pin) == {(p.name, p.version) for p in build_extension.read_pins()}
    for (name, _), tags in per_pin.items():
        pure = tags == {Tag("py3", "none", "any")}
        # a pure wheel once, else one per (Python, platform): 2 x 4
        assert pure or len([w for w in wheels if Path(w).name.startswith(name.replace("-", "_"))]) == 8, name
    assert all((REPO_ROOT / w).is_file() for w in wheels)
    assert not any(canonicalize_name(parse_wheel_filename(Path(w).name)[0]) == "numpy" for w in wheels)
    assert manifest["platforms"] == PLATFORMS
    assert manifest["blender_version_min"] == "4.2.0"
    assert set(manifest["permissions"]) == {"files"}


@pytest.mark.parametrize("platform", PLATFORMS)
@pytest.mark.parametrize("python", [(3, 11), (3, 13)], ids=["cp311", "cp313"])
def test_blender_picks_one_matching_wheel_per_pin(zips, platform, python, monkeypatch):
    wheels = _zip_manifest(zips[platform])["build"]["generated"]["wheels"]
    chosen = _blender_selection(wheels, platform, python, monkeypatch)
    pins = {p.name: p.version for p in build_extension.read_pins()}
    by_name = {}
    for wheel in chosen:
        name, version, _build, tags = parse_wheel_filename(Path(wheel).name)
        by_name.setdefault(canonicalize_name(name), []).append(version)
        interpreter = "cp%d%d" % python
        assert any(t.interpreter in (interpreter, "py3") or t.abi == "abi3" for t in tags), wheel
    assert {n: v[0] for n, v in by_name.items()} == pins
    assert all(len(v) == 1 for v in by_name.values())


def test_a_cp313_only_package_would_not_install_on_blender_42_python(monkeypatch):
    # The premise of the coexistence: Blender's filter drops wheels for the other Python.
    wheels = ["./wheels/scipy-1.17.1-cp313-cp313-manylinux_2_27_x86_64.manylinux_2_28_x86_64.whl"]
    assert _blender_selection(wheels, "linux-x64", (3, 11), monkeypatch) == []
    assert _blender_selection(wheels, "linux-x64", (3, 13), monkeypatch) == wheels


def test_oldest_blender_validates_the_packages(zips):
    tool = (REPO_ROOT / ".venv-bpy42" / "lib" / "python3.11" / "site-packages" / "bpy" / "4.2"
            / "scripts" / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py")
    assert tool.is_file(), f"{tool} missing: run tools/setup.sh (it makes .venv-bpy42)"
    tags = tool.parents[3] / "modules" / "_bpy_internal" / "extensions" / "tags.py"
    for path in zips.values():
        proc = subprocess.run([sys.executable, str(tool), "validate", str(path), "--valid-tags", str(tags)],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stdout + proc.stderr


def test_tag_priority_prefers_exact_cpython_over_abi3_and_pure():
    target = build_extension.Target("3.11", "linux-x64")
    prio = target.tag_priority()
    exact = Tag("cp311", "cp311", "manylinux_2_28_x86_64")
    abi3 = Tag("cp38", "abi3", "manylinux_2_28_x86_64")
    pure = Tag("py3", "none", "any")
    assert prio[exact] < prio[abi3] < prio[pure]
    assert Tag("cp313", "cp313", "manylinux_2_28_x86_64") not in prio
    assert Tag("cp311", "cp311", "manylinux_2_31_x86_64") not in prio  # newer than glibc 2.28


def _fake_wheel(tmp_path: Path, name: str, version: str, requires: list[str]) -> Path:
    path = tmp_path / f"{name}-{version}-py3-none-any.whl"
    meta = f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n" + "".join(
        f"Requires-Dist: {r}\n" for r in requires)
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr(f"{name}-{version}.dist-info/METADATA", meta)
    return path


def test_closure_check_catches_numpy2_and_missing_dependencies(tmp_path):
    target = build_extension.Target("3.11", "linux-x64")
    selected = {
        "needs_numpy2": _fake_wheel(tmp_path, "needs_numpy2", "1.0", ["numpy>=2.0"]),
        "needs_missing": _fake_wheel(tmp_path, "needs_missing", "1.0", ["not_pinned>=1"]),
        "needs_old": _fake_wheel(tmp_path, "needs_old", "1.0", ["fine<1"]),
        "fine": _fake_wheel(tmp_path, "fine", "1.0", ["numpy>=1.24", 'pytest; extra == "test"',
                                                      'win_only; sys_platform == "win32"']),
    }
    problems = build_extension.check_closure(target, selected)
    assert len(problems) == 3
    assert any("needs_numpy2" in p and "numpy 1.26.4" in p for p in problems)
    assert any("needs_missing" in p and "not pinned" in p for p in problems)
    assert any("needs_old" in p and "fine==1.0 is pinned" in p for p in problems)
    # The same win32-only requirement is a problem on Windows.
    win = build_extension.check_closure(build_extension.Target("3.11", "windows-x64"), {"fine": selected["fine"]})
    assert len(win) == 1 and "win_only" in win[0]


def test_pins_refuse_numpy(tmp_path):
    pins = tmp_path / "pins.txt"
    pins.write_text("scipy==1.17.1\nnumpy==1.26.4\n")
    with pytest.raises(build_extension.BuildError, match="numpy must never be bundled"):
        build_extension.read_pins(pins)
    pins.write_text("scipy>=1.17\n")
    with pytest.raises(build_extension.BuildError, match="plain 'name==version' pin"):
        build_extension.read_pins(pins)


def test_pins_cover_the_pyproject_runtime_dependencies():
    from packaging.requirements import Requirement

    with open(REPO_ROOT / "pyproject.toml", "rb") as fh:
        deps = [Requirement(d) for d in tomllib.load(fh)["project"]["dependencies"]]
    pins = {p.name: p.version for p in build_extension.read_pins()}
    target = build_extension.Target("3.11", "linux-x64")
    selected, missing = build_extension.select_wheels(target, build_extension.read_pins())
    assert missing == []
    for dep in deps:
        name = canonicalize_name(dep.name)
        if name == "numpy":
            assert dep.specifier.contains("1.26.4")
            continue
        assert name in pins, f"{dep} is not bundled"
        assert dep.specifier.contains(pins[name]), f"{dep} but {name}=={pins[name]} is bundled"
        for extra in dep.extras:  # e.g. laspy[lazrs]: the extra's requirements are bundled too
            meta = build_extension._wheel_metadata(selected[name])
            for text in meta.get_all("Requires-Dist") or []:
                req = Requirement(text)
                if req.marker is not None and req.marker.evaluate({**target.marker_environment(), "extra": extra}) \
                        and not req.marker.evaluate(target.marker_environment()):
                    assert canonicalize_name(req.name) in pins, f"{dep} needs {req}"
