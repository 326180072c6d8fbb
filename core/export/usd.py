# SPDX-License-Identifier: GPL-3.0-or-later
"""Export to usd (docs/EXPORT.md)."""

from __future__ import annotations


def export(materials, out_dir, *, band_nm=None, progress):
    raise NotImplementedError("usd export is not implemented yet")
