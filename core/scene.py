# SPDX-License-Identifier: GPL-3.0-or-later
"""The scene of a run: the point cloud and every raster derived from it once per survey.

:func:`.pipeline.prepare_scene` builds it (the cloud baseline, docs/PIPELINE.md "Performance")
and :func:`.pipeline.flight_shadows` adds the cast shadows of one sun to it; nothing in it
depends on the swaths' pixels, so the per-swath loop only reads it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class SceneContext:
    """The cloud, its neighbour index and surface model, and the rules derived from them.

    Attributes
    ----------
    cloud : io.pointcloud.PointCloud, in local coordinates ``world - origin``
    origin : (3,) float64
    cloud_lo, cloud_hi : (3,) float64, the cloud's bounding box (local frame)
    cubes : dict, swath name -> opened SpectralCube
    index : normals.NeighbourIndex of the cloud
    support : gaps.CloudSupport (2-D tree, point spacing, gap distance)
    checks : bool, ``PipelineOptions.support_checks``
    dsm_bounds : (xmin, ymin, xmax, ymax) or None, the DSM window (``dsm.dsm_window``)
    points_outside : int, cloud points outside that window
    area : float, m^2 of the cloud's (windowed) bounding box
    cell : float, the DSM cell (m)
    dsm_grid : (rows, cols) float32 DSM; dsm_transform : its Affine (local frame)
    shadow_dsm : the DSM the shadow test marches over (``gaps.shadow_surface``)
    rules : geometry.GeometryRules
    step_grid : (rows, cols) bool or None, ``dsm.height_step_raster``
    sky_mode : str, ``[radiometry] sky``
    horizon, dsm_up : sky-view rasters (``skyview``), None when ``sky_mode == "none"``
    cell_normals : cell_normals.CellNormals or None, ``PipelineOptions.normals == "cells"``
    timings_s : dict, seconds per step (for bench/bench_pipeline.py)
    """

    cloud: object
    origin: np.ndarray
    cloud_lo: np.ndarray
    cloud_hi: np.ndarray
    cubes: dict
    index: object
    support: object
    checks: bool
    dsm_bounds: tuple | None
    points_outside: int
    area: float
    cell: float
    dsm_grid: np.ndarray
    dsm_transform: object
    shadow_dsm: np.ndarray
    rules: object
    step_grid: np.ndarray | None
    sky_mode: str
    horizon: np.ndarray | None = None
    dsm_up: np.ndarray | None = None
    timings_s: dict | None = None
    cell_normals: object | None = None
