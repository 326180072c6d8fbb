# SPDX-License-Identifier: GPL-3.0-or-later
"""core/ is Blender-free: every module imports with bpy, mathutils, bmesh and gpu unavailable,
and no module mentions them in an import statement (not even inside a function)."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
CORE = REPO_ROOT / "core"
BLOCKED = ("bpy", "mathutils", "bmesh", "gpu", "_bpy")


def _core_modules() -> list[str]:
    names = []
    for path in sorted(CORE.rglob("*.py")):
        rel = path.relative_to(REPO_ROOT).with_suffix("")
        parts = ["spectral_brdf", *rel.parts]
        if parts[-1] == "__init__":
            parts.pop()
        names.append(".".join(parts))
    return names


_BLOCKER = textwrap.dedent(
    """
    import importlib, importlib.abc, json, sys, traceback

    BLOCKED = set(json.loads(sys.argv[1]))

    class BlockBlender(importlib.abc.MetaPathFinder):
        def find_spec(self, fullname, path=None, target=None):
            if fullname.split(".")[0] in BLOCKED:
                raise ImportError(f"{fullname} is blocked: core/ must not import Blender modules")
            return None

    sys.meta_path.insert(0, BlockBlender())
    failures = {}
    for name in json.loads(sys.argv[2]):
        try:
            importlib.import_module(name)
        except BaseException:
            failures[name] = traceback.format_exc(limit=-3)
    leaked = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
    print(json.dumps({"failures": failures, "leaked": leaked}))
    """
)


def test_core_package_has_modules():
    modules = _core_modules()
    assert "spectral_brdf.core.cli" in modules and "spectral_brdf.core.errors" in modules


def test_every_core_module_imports_without_blender():
    modules = _core_modules()
    proc = subprocess.run(
        [sys.executable, "-c", _BLOCKER, json.dumps(BLOCKED), json.dumps(modules)],
        capture_output=True, text=True, timeout=300, cwd=REPO_ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["failures"] == {}, "\n".join(f"{k}:\n{v}" for k, v in report["failures"].items())
    assert report["leaked"] == []


#: The bpy-free helper modules of operators/ (their pure functions are tested without Blender)
BPY_FREE_OPERATOR_MODULES = ["spectral_brdf.operators.survey_data"]


def test_bpy_free_operator_helpers_import_without_blender():
    proc = subprocess.run(
        [sys.executable, "-c", _BLOCKER, json.dumps(BLOCKED),
         json.dumps(BPY_FREE_OPERATOR_MODULES)],
        capture_output=True, text=True, timeout=300, cwd=REPO_ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["failures"] == {}, "\n".join(f"{k}:\n{v}" for k, v in report["failures"].items())
    assert report["leaked"] == []


def test_blocker_really_blocks():
    # The same harness must fail on a module that imports bpy, or the test above proves nothing.
    proc = subprocess.run(
        [sys.executable, "-c", _BLOCKER, json.dumps(BLOCKED), json.dumps(["bpy", "mathutils"])],
        capture_output=True, text=True, timeout=120,
    )
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(report["failures"]) == {"bpy", "mathutils"}
    assert "is blocked" in report["failures"]["bpy"]


@pytest.mark.parametrize("path", sorted(CORE.rglob("*.py")), ids=lambda p: str(p.relative_to(CORE)))
def test_no_blender_import_statement(path):
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    offending = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        elif (isinstance(node, ast.Call) and isinstance(node.func, (ast.Name, ast.Attribute))
              and getattr(node.func, "attr", getattr(node.func, "id", "")) in ("import_module", "__import__")
              and node.args and isinstance(node.args[0], ast.Constant)):
            names = [str(node.args[0].value)]
        else:
            continue
        offending += [f"line {node.lineno}: {n}" for n in names if n.split(".")[0] in BLOCKED]
    assert offending == []
