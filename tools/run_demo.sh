#!/usr/bin/env bash
# SPDX-License-Identifier: GPL-3.0-or-later
# Set up the project venv and run the synthetic demo: generate a ground-truth survey into DIR
# (default ./demo-out) and run the BRDF pipeline on it. Extra arguments go to `spectral-brdf demo`
# (e.g. --size tiny, --seed 3, --generate-only).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="${1:-demo-out}"
[[ $# -gt 0 ]] && shift

# The demo needs only the main venv, not the Blender 4.2 and 5.1 test ones.
SPECTRAL_BRDF_MAIN_VENV_ONLY=1 bash "$ROOT/tools/setup.sh"
exec "$ROOT/.venv/bin/spectral-brdf" demo "$OUT" "$@"
