#!/usr/bin/env bash
# SPDX-License-Identifier: GPL-3.0-or-later
# Make (or refresh) the project's virtual environments. Idempotent: each venv carries a stamp
# keyed on the files that define it, and nothing is installed while the stamp still matches.
#
#   .venv/        Python 3.11, the project editable with its test extras (bpy 5.0.1), numpy < 2
#   .venv-bpy42/  Python 3.11, only the oldest supported bpy (tools/requirements-bpy42.txt), for
#                 the smoke test that registers the add-on on Blender 4.2
#   .venv-bpy51/  Python 3.13, bpy 5.1 (tools/requirements-bpy51.txt), to install the built
#                 extension into a CPython 3.13 Blender (its cp313 wheels, numpy 2)
#
# Environment: PYTHON (default python3.11), PYTHON313 (default: python3.13 if it runs, else the
# newest pyenv 3.13), SPECTRAL_BRDF_MAIN_VENV_ONLY=1 to skip the two Blender-only venvs.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

PYTHON="${PYTHON:-python3.11}"
if ! command -v "$PYTHON" >/dev/null 2>&1; then
    echo "setup.sh: $PYTHON not found: Blender 4.2-5.0 embed CPython 3.11, install it (or set PYTHON)" >&2
    exit 1
fi

export PIP_DISABLE_PIP_VERSION_CHECK=1

stamp_key() {
    # stamp_key PYTHON FILES...: the hash of the files that define a venv, plus the interpreter.
    local python="$1"
    shift
    { cat "$@"; "$python" -c 'import sys; print(sys.version)'; } | sha256sum | cut -d' ' -f1
}

ensure_venv() {
    # ensure_venv DIR PYTHON KEY PIP-ARGS...
    local dir="$1" python="$2" key="$3"
    shift 3
    local stamp="$dir/.spectral-brdf-stamp"
    if [[ -x "$dir/bin/python" && -f "$stamp" && "$(cat "$stamp")" == "$key" ]]; then
        echo "setup.sh: $dir is up to date"
        return 0
    fi
    if [[ ! -x "$dir/bin/python" ]]; then
        echo "setup.sh: creating $dir with $python"
        "$python" -m venv "$dir"
    fi
    echo "setup.sh: installing into $dir: $*"
    "$dir/bin/python" -m pip install --quiet "$@"
    printf '%s\n' "$key" >"$stamp.tmp"
    mv "$stamp.tmp" "$stamp"
}

find_python313() {
    if [[ -n "${PYTHON313:-}" ]]; then
        echo "$PYTHON313"
    elif python3.13 -c '' >/dev/null 2>&1; then
        echo python3.13
    else
        # pyenv installs every version but puts only one on the PATH.
        local root candidate=""
        root="$(pyenv root 2>/dev/null || echo "$HOME/.pyenv")"
        for candidate in "$root"/versions/3.13*/bin/python3.13; do :; done
        [[ -x "$candidate" ]] && echo "$candidate"
    fi
}

ensure_venv .venv "$PYTHON" "$(stamp_key "$PYTHON" pyproject.toml tools/constraints.txt)" \
    -c tools/constraints.txt -e ".[test]"

if [[ "${SPECTRAL_BRDF_MAIN_VENV_ONLY:-0}" != "1" ]]; then
    ensure_venv .venv-bpy42 "$PYTHON" \
        "$(stamp_key "$PYTHON" tools/requirements-bpy42.txt tools/constraints.txt)" \
        -c tools/constraints.txt -r tools/requirements-bpy42.txt
    PY313="$(find_python313 || true)"
    if [[ -z "$PY313" ]]; then
        echo "setup.sh: CPython 3.13 not found (set PYTHON313): the Blender 5.1 install test needs it" >&2
        exit 1
    fi
    ensure_venv .venv-bpy51 "$PY313" "$(stamp_key "$PY313" tools/requirements-bpy51.txt)" \
        -r tools/requirements-bpy51.txt
fi
