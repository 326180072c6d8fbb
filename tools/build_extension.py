#!/usr/bin/env python3
# SPDX-License-Identifier: GPL-3.0-or-later
"""Build the installable Blender extension in one command.

1. Download, with ``pip download --only-binary=:all: --no-deps``, the wheels pinned in
   ``tools/extension-wheels.txt`` for every platform of ``blender_manifest.toml`` and for both
   Python versions Blender uses: CPython 3.11 (Blender 4.2-5.0, numpy 1.26) and CPython 3.13
   (Blender 5.1+, numpy 2). Wheels already in ``wheels/`` are reused, so a second run is offline.
2. Check each selected wheel's ``Requires-Dist``: the pinned set must be closed under runtime
   dependencies, every numpy requirement must admit the numpy that Blender bundles, and no numpy
   wheel is ever bundled.
3. Write the wheel list into the ``# BEGIN wheels`` block of ``blender_manifest.toml`` (the
   committed manifest is the record of what ships; the list only changes when the pins do).
4. Validate with Blender's own tool (``blender_ext.py validate``, with Blender's tag list) and
   build one zip per platform (``blender_ext.py build --split-platforms``) into ``dist/``.

How the 3.11 and 3.13 wheels coexist in one package: when Blender installs or enables an
extension it keeps only the wheels whose platform tag matches the machine and whose python tag
matches its interpreter exactly (or an older ``abi3`` wheel), then de-duplicates by distribution
name keeping the newest version (``bl_pkg/bl_extension_ops.py`` ``pkg_wheel_filter`` and
``_bpy_internal/extensions/wheel_manager.py``). So ``cp311`` and ``cp313`` builds of one pinned
version never compete, and pure wheels are shared; the same version is pinned for both Pythons so
that a pure wheel cannot shadow another version of itself.

Run with the project venv: ``.venv/bin/python tools/build_extension.py``. Needs ``bpy`` (for
Blender's builder, found inside the bpy wheel) and ``packaging`` in that environment.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import os
import re
import subprocess
import sys
import tempfile
import tomllib
import zipfile
from email.parser import BytesHeaderParser
from pathlib import Path

from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.tags import Tag, compatible_tags, cpython_tags, mac_platforms
from packaging.utils import canonicalize_name, parse_wheel_filename
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
PINS_PATH = ROOT / "tools" / "extension-wheels.txt"
MANIFEST_PATH = ROOT / "blender_manifest.toml"
WHEELS_DIR = ROOT / "wheels"
DIST_DIR = ROOT / "dist"

# The Python of each supported Blender series, with the lowest numpy that series bundles or that
# its bpy module accepts (bpy 4.2-5.0: numpy 1.26.4; bpy 5.1: numpy >= 2.2).
PYTHONS: dict[str, Version] = {"3.11": Version("1.26.4"), "3.13": Version("2.2.0")}

# The oldest OS each platform of Blender 4.2 supports: glibc 2.28, macOS 11.2. On Apple Silicon
# the floor is macOS 12: no scipy release has macOS 11 arm64 wheels.
_MANYLINUX_X64 = [f"manylinux_2_{minor}_x86_64" for minor in range(28, 4, -1)] + [
    "manylinux2014_x86_64", "manylinux2010_x86_64", "manylinux1_x86_64"]
_MACOS_MIN = {"macos-x64": ((11, 0), "x86_64"), "macos-arm64": ((12, 0), "arm64")}

# Marker environment of each Blender platform, for evaluating Requires-Dist markers.
_PLATFORM_MARKERS = {
    "linux-x64": {"sys_platform": "linux", "platform_system": "Linux",
                  "platform_machine": "x86_64", "os_name": "posix"},
    "windows-x64": {"sys_platform": "win32", "platform_system": "Windows",
                    "platform_machine": "AMD64", "os_name": "nt"},
    "macos-x64": {"sys_platform": "darwin", "platform_system": "Darwin",
                  "platform_machine": "x86_64", "os_name": "posix"},
    "macos-arm64": {"sys_platform": "darwin", "platform_system": "Darwin",
                    "platform_machine": "arm64", "os_name": "posix"},
}

BEGIN_MARK = "# BEGIN wheels"
END_MARK = "# END wheels"


class BuildError(Exception):
    """Something the person building can fix (one line, printed without a traceback)."""


@dataclasses.dataclass(frozen=True)
class Target:
    """One (Python version, Blender platform) pair the extension ships wheels for."""

    python: str  # "3.11"
    platform: str  # Blender's name: "linux-x64", "windows-x64", "macos-x64", "macos-arm64"

    @property
    def version_tuple(self) -> tuple[int, int]:
        major, minor = self.python.split(".")
        return int(major), int(minor)

    @property
    def abi(self) -> str:
        return "cp{}{}".format(*self.version_tuple)

    def platform_tags(self) -> list[str]:
        """Wheel platform tags this target accepts, best first."""
        if self.platform == "linux-x64":
            return list(_MANYLINUX_X64)
        if self.platform == "windows-x64":
            return ["win_amd64"]
        if self.platform in _MACOS_MIN:
            version, arch = _MACOS_MIN[self.platform]
            # Blender only accepts the machine's own architecture or universal2 on macOS.
            return [p for p in mac_platforms(version, arch) if p.endswith(("_" + arch, "_universal2"))]
        raise BuildError(f"{MANIFEST_PATH}: platform {self.platform!r} is not one this script can build")

    def tag_priority(self) -> dict[Tag, int]:
        """Supported wheel tags mapped to their rank (0 = best), the order pip uses."""
        plats = self.platform_tags()
        tags = [*cpython_tags(self.version_tuple, abis=[self.abi], platforms=plats),
                *compatible_tags(self.version_tuple, interpreter=self.abi, platforms=plats)]
        priority: dict[Tag, int] = {}
        for rank, tag in enumerate(tags):
            priority.setdefault(tag, rank)
        return priority

    def marker_environment(self) -> dict[str, str]:
        return {**_PLATFORM_MARKERS[self.platform], "python_version": self.python,
                "python_full_version": self.python + ".0", "implementation_name": "cpython",
                "platform_python_implementation": "CPython", "extra": ""}

    def __str__(self) -> str:
        return f"CPython {self.python} {self.platform}"


@dataclasses.dataclass(frozen=True)
class Pin:
    name: str  # canonical distribution name
    version: Version
    line: str


def read_pins(path: Path = PINS_PATH) -> list[Pin]:
    """The pinned ``name==version`` lines of the wheel list (comments and blanks ignored).

    Parsed here rather than by pip because pip's requirements-file parser is not a public API and
    only exact pins are allowed (each line is still checked by ``packaging.Requirement``).
    """
    pins = []
    for lineno, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        req = Requirement(line)
        specs = list(req.specifier)
        if len(specs) != 1 or specs[0].operator != "==" or req.marker or req.extras:
            raise BuildError(f"{path}:{lineno}: expected a plain 'name==version' pin, found {line!r}")
        name = canonicalize_name(req.name)
        if name == "numpy":
            raise BuildError(f"{path}:{lineno}: numpy must never be bundled (Blender ships it)")
        pins.append(Pin(name, Version(specs[0].version), line))
    if not pins:
        raise BuildError(f"{path}: no pinned wheels")
    return pins


def manifest_targets(manifest_path: Path = MANIFEST_PATH) -> list[Target]:
    with open(manifest_path, "rb") as fh:
        manifest = tomllib.load(fh)
    platforms = manifest.get("platforms")
    if not platforms:
        raise BuildError(f"{manifest_path}: 'platforms' must list the platforms to build")
    return [Target(py, plat) for plat in platforms for py in PYTHONS]


def _local_wheels(wheels_dir: Path) -> dict[tuple[str, Version], list[tuple[Path, frozenset[Tag]]]]:
    found: dict[tuple[str, Version], list[tuple[Path, frozenset[Tag]]]] = {}
    if wheels_dir.is_dir():
        for path in sorted(wheels_dir.glob("*.whl")):
            name, version, _build, tags = parse_wheel_filename(path.name)
            found.setdefault((canonicalize_name(name), version), []).append((path, tags))
    return found


def select_wheels(target: Target, pins: list[Pin], wheels_dir: Path = WHEELS_DIR
                  ) -> tuple[dict[str, Path], list[Pin]]:
    """For each pin, the best local wheel for ``target``; and the pins with no local wheel."""
    priority = target.tag_priority()
    local = _local_wheels(wheels_dir)
    selected: dict[str, Path] = {}
    missing: list[Pin] = []
    for pin in pins:
        ranked = []
        for path, tags in local.get((pin.name, pin.version), []):
            ranks = [priority[t] for t in tags if t in priority]
            if ranks:
                ranked.append((min(ranks), path.name, path))
        if ranked:
            selected[pin.name] = min(ranked)[2]
        else:
            missing.append(pin)
    return selected, missing


def download(target: Target, pins: list[Pin], wheels_dir: Path = WHEELS_DIR) -> None:
    """``pip download`` the given pins for one target (binary wheels only, no dependencies)."""
    wheels_dir.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "pip", "download", "--disable-pip-version-check", "--quiet",
           "--only-binary=:all:", "--no-deps", "--dest", str(wheels_dir),
           "--implementation", "cp", "--python-version", target.python, "--abi", target.abi]
    for plat in target.platform_tags():
        cmd += ["--platform", plat]
    cmd += [pin.line for pin in pins]
    print(f"build_extension: downloading {len(pins)} wheel(s) for {target}", flush=True)
    if subprocess.run(cmd).returncode != 0:
        raise BuildError(f"{PINS_PATH}: pip could not download {', '.join(p.line for p in pins)} "
                         f"for {target} (is there a binary wheel for it?)")


def _wheel_metadata(path: Path):
    with zipfile.ZipFile(path) as zf:
        names = [n for n in zf.namelist() if n.count("/") == 1 and n.endswith(".dist-info/METADATA")]
        if len(names) != 1:
            raise BuildError(f"{path}: expected one .dist-info/METADATA, found {len(names)}")
        return BytesHeaderParser().parsebytes(zf.read(names[0]))


def check_closure(target: Target, selected: dict[str, Path]) -> list[str]:
    """Problems with the selected wheels of one target (empty when they are self-sufficient)."""
    env = target.marker_environment()
    numpy_version = PYTHONS[target.python]
    problems = []
    versions = {name: parse_wheel_filename(path.name)[1] for name, path in selected.items()}
    for name, path in sorted(selected.items()):
        meta = _wheel_metadata(path)
        requires_python = meta.get("Requires-Python")
        if requires_python and not SpecifierSet(requires_python).contains(env["python_full_version"]):
            problems.append(f"{path.name}: Requires-Python {requires_python} excludes {target}")
        for text in meta.get_all("Requires-Dist") or []:
            req = Requirement(text)
            if req.marker is not None and not req.marker.evaluate(env):
                continue
            dep = canonicalize_name(req.name)
            if dep == "numpy":
                if not req.specifier.contains(numpy_version, prereleases=True):
                    problems.append(f"{path.name}: requires {req}, which excludes numpy "
                                    f"{numpy_version} bundled with Blender for {target}")
            elif dep not in versions:
                problems.append(f"{path.name}: requires {req}, which is not pinned in {PINS_PATH.name}")
            elif not req.specifier.contains(versions[dep], prereleases=True):
                problems.append(f"{path.name}: requires {req}, but {dep}=={versions[dep]} is pinned")
    return problems


def resolve(pins: list[Pin], targets: list[Target], offline: bool) -> dict[Target, dict[str, Path]]:
    """Select (downloading what is missing) and check the wheels of every target."""
    result = {}
    problems = []
    for target in targets:
        selected, missing = select_wheels(target, pins)
        if missing and not offline:
            download(target, missing)
            selected, missing = select_wheels(target, pins)
        if missing:
            problems.append(f"{target}: no wheel in {WHEELS_DIR} for " + ", ".join(p.line for p in missing))
            continue
        if any(canonicalize_name(parse_wheel_filename(p.name)[0]) == "numpy" for p in selected.values()):
            problems.append(f"{target}: a numpy wheel was selected")
        problems += [f"{target}: {msg}" for msg in check_closure(target, selected)]
        result[target] = selected
    if problems:
        raise BuildError("; ".join(problems))
    return result


def manifest_wheel_paths(selection: dict[Target, dict[str, Path]]) -> list[str]:
    files = {path.name for per_target in selection.values() for path in per_target.values()}
    return [f"./wheels/{name}" for name in sorted(files)]


def render_wheels_block(paths: list[str]) -> str:
    return "wheels = [\n" + "".join(f'    "{p}",\n' for p in paths) + "]\n"


def write_manifest_wheels(paths: list[str], manifest_path: Path = MANIFEST_PATH) -> bool:
    """Replace the generated wheels block of the manifest (atomically); True if it changed."""
    text = manifest_path.read_text(encoding="utf-8")
    pattern = re.compile(rf"(^{re.escape(BEGIN_MARK)}[^\n]*\n)(.*?)(^{re.escape(END_MARK)})",
                         re.DOTALL | re.MULTILINE)
    match = pattern.search(text)
    if match is None:
        raise BuildError(f"{manifest_path}: missing the '{BEGIN_MARK}' ... '{END_MARK}' block")
    new_text = text[:match.start(2)] + render_wheels_block(paths) + text[match.end(2):]
    if new_text == text:
        return False
    fd, tmp = tempfile.mkstemp(prefix=".blender_manifest.", suffix=".tmp", dir=manifest_path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(new_text)
        os.replace(tmp, manifest_path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return True


def blender_tools() -> tuple[Path, Path]:
    """Blender's extension command line tool and its tag list, from the installed bpy wheel."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise BuildError(f"{sys.executable}: bpy is not installed (run tools/setup.sh)")
    bpy_dir = Path(list(spec.submodule_search_locations)[0])
    for scripts in sorted(bpy_dir.glob("*/scripts"), reverse=True):
        tool = scripts / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
        tags = scripts / "modules" / "_bpy_internal" / "extensions" / "tags.py"
        if tool.is_file() and tags.is_file():
            return tool, tags
    raise BuildError(f"{bpy_dir}: Blender's blender_ext.py not found in the bpy module")


def run_blender_ext(*args: str) -> None:
    tool, _tags = blender_tools()
    proc = subprocess.run([sys.executable, str(tool), *args], capture_output=True, text=True)
    if proc.returncode != 0:
        out = " ".join((proc.stdout + proc.stderr).split())
        raise BuildError(f"{MANIFEST_PATH}: blender_ext.py {args[0]} failed: {out}")


def validate(path: Path) -> None:
    _tool, tags = blender_tools()
    run_blender_ext("validate", str(path), "--valid-tags", str(tags))


def build(dist_dir: Path = DIST_DIR) -> list[Path]:
    """Validate the source tree and build one zip per manifest platform into ``dist_dir``."""
    with open(MANIFEST_PATH, "rb") as fh:
        manifest = tomllib.load(fh)
    _tool, tags = blender_tools()
    validate(ROOT)
    dist_dir.mkdir(parents=True, exist_ok=True)
    run_blender_ext("build", "--source-dir", str(ROOT), "--output-dir", str(dist_dir),
                    "--split-platforms", "--valid-tags", str(tags))
    zips = [dist_dir / "{}-{}-{}.zip".format(manifest["id"], manifest["version"], plat.replace("-", "_"))
            for plat in manifest["platforms"]]
    for path in zips:
        if not path.is_file():
            raise BuildError(f"{path}: Blender's builder did not write it")
        validate(path)
    return zips


def describe_zip(path: Path) -> str:
    with zipfile.ZipFile(path) as zf:
        infos = zf.infolist()
    wheels = [i for i in infos if i.filename.startswith("wheels/") and i.filename.endswith(".whl")]
    by_python: dict[str, int] = {}
    for info in wheels:
        _name, _version, _build, tags = parse_wheel_filename(os.path.basename(info.filename))
        key = sorted({t.interpreter for t in tags})[0]
        by_python[key] = by_python.get(key, 0) + 1
    wheel_mb = sum(i.file_size for i in wheels) / 1e6
    other = len(infos) - len(wheels)
    pythons = ", ".join(f"{k}: {v}" for k, v in sorted(by_python.items()))
    return (f"{path.name}: {path.stat().st_size / 1e6:.1f} MB, {other} source files, "
            f"{len(wheels)} wheels ({wheel_mb:.1f} MB; {pythons})")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="build_extension.py",
        description="Download the bundled wheels, update the manifest and build the extension zips.")
    parser.add_argument("--offline", action="store_true",
                        help="do not download: fail if a pinned wheel is missing from wheels/")
    parser.add_argument("--no-build", action="store_true",
                        help="only download, check and write the manifest's wheel list")
    parser.add_argument("--dist", type=Path, default=DIST_DIR, help="output folder (default dist/)")
    args = parser.parse_args(argv)
    try:
        pins = read_pins()
        targets = manifest_targets()
        selection = resolve(pins, targets, offline=args.offline)
        paths = manifest_wheel_paths(selection)
        changed = write_manifest_wheels(paths)
        print(f"build_extension: {len(paths)} wheels for {len(targets)} targets; manifest "
              + ("updated" if changed else "unchanged"), flush=True)
        if not args.no_build:
            for path in build(args.dist):
                print("build_extension: " + describe_zip(path), flush=True)
    except BuildError as err:
        print(f"build_extension.py: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
