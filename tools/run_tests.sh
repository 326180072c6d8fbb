#!/usr/bin/env bash
# SPDX-License-Identifier: GPL-3.0-or-later
# The whole test run: set up the venvs, build the extension zips (dist/), then the core tests
# (no Blender in the process) and the Blender tests (bpy module). Extra arguments go to both
# pytest runs, e.g. tools/run_tests.sh -x -q. Exits non-zero if any step fails.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

bash tools/setup.sh
.venv/bin/python tools/build_extension.py

status=0
.venv/bin/python -m pytest tests --ignore=tests/blender "$@" || status=$?
.venv/bin/python -m pytest tests/blender "$@" || status=$((status ? status : $?))
exit "$status"
