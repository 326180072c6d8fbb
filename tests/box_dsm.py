# SPDX-License-Identifier: GPL-3.0-or-later
"""Test helper: a flat DSM with one box-shaped building (heights in m, north-up)."""

from __future__ import annotations

import numpy as np

from spectral_brdf.core.io.georef import Affine


def box_dsm(cell=0.1, size=20.0, box=(8.0, 12.0, 8.0, 12.0), height=3.0):
    n = int(size / cell)
    x = (np.arange(n) + 0.5) * cell
    xx, yy = np.meshgrid(x, x[::-1])
    inside = (xx > box[0]) & (xx < box[1]) & (yy > box[2]) & (yy < box[3])
    grid = np.where(inside, height, 0.0).astype(np.float32)
    return grid, Affine(0.0, cell, 0.0, size, 0.0, -cell)
