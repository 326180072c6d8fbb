# SPDX-License-Identifier: GPL-3.0-or-later
"""The pipeline's unit of work: a block of swath rows (docs/PIPELINE.md, "Work unit").

:func:`run_block` reads the rows of one block **once** and does everything the rows take
part in: SAM labels, and then either the sky measurement (the first pass of a swath whose
sky is estimated, :mod:`.sky`) or the samples (geometry, validity, local angles, BRDF
values and binning into fresh per-material partial reductions, :func:`process_chunk`). It
returns a :class:`BlockResult`; the driver (:mod:`.pipeline`) merges the results in block
order, so every scheduler (:mod:`.scheduler`) gives the serial run's numbers. Everything a
block needs that is not the block is in the read-only :class:`RunContext`, which is pickled
once per worker process when the scheduler is distributed; the cubes and truth rasters are
opened by path inside the task (workers read them from a shared path).
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from . import binning, dsm, frames, gaps, geometry, normals, radiance, sam, sensor, skyview
from . import sky as sky_mod
from . import statistics
from . import truth as truth_mod
from .io.cube import open_cube
from .partials import DISCARD_REASONS, new_material_partials



@dataclass(frozen=True, eq=False)
class SwathWork:
    """One swath as the blocks see it (read-only)."""

    index: int
    name: str
    cube_path: Path
    lines: int
    samples: int
    transform: object
    band_idx: np.ndarray
    radiometry: radiance.SwathRadiometry
    sensor_spec: object
    trajectory_local: np.ndarray | None
    w_i: np.ndarray
    shadow_grid: np.ndarray
    sky_geometry: sky_mod.SkyGeometry | None
    sky_shape: np.ndarray | None
    where: str


@dataclass(frozen=True, eq=False)
class RunContext:
    """What every block of a run needs (read-only; shared by threads, pickled once per worker
    process)."""

    swaths: tuple
    origin: np.ndarray
    index: object
    dsm_grid: np.ndarray
    dsm_transform: object
    step_grid: np.ndarray | None
    rules: geometry.GeometryRules
    support: gaps.CloudSupport
    horizon: np.ndarray | None
    cell_normals: object | None  # cell_normals.CellNormals (PipelineOptions.normals "cells")
    options: object  # PipelineOptions
    grid: binning.BinGrid
    classifier: sam.SamClassifier
    references: np.ndarray  # (M, nb) for the sky's shadowed-pixel labels
    thresholds_rad: np.ndarray
    sky_options: sky_mod.SkyOptions
    materials: tuple  # the survey's materials (name, label, slug)
    n_bands: int
    plan: tuple
    truth: truth_mod.Truth | None
    with_naive: bool
    scratch: Path
    cos_grazing: float
    sample_hook: Callable | None = None  # in-process schedulers only

    @property
    def material_labels(self) -> tuple:
        return tuple(m.label for m in self.materials)


@dataclass(frozen=True)
class Block:
    """Rows ``row0:row1`` of swath ``swath`` (an index into :attr:`RunContext.swaths`).

    ``phase`` is ``"sky"`` (labels and the sky measurement) or ``"samples"``; ``labels`` are
    the block's SAM labels when a sky pass made them already, ``sky`` the swath's sky
    estimate (None: no correction)."""

    swath: int
    row0: int
    row1: int
    phase: str = "samples"
    labels: np.ndarray | None = None
    sky: sky_mod.SkyEstimate | None = None


@dataclass
class BlockResult:
    """What one block gives back: its labels, and its partial reductions."""

    block: Block
    labels: np.ndarray  # uint8 (rows, samples)
    n_masked: int
    sky: sky_mod.SkyAccumulator | None = None
    states: list | None = None  # per-material partials (samples phase)
    confusion: np.ndarray | None = None


def plan_blocks(ctx: RunContext, phase: str, block_rows: int, labels=None, skies=None
                ) -> list[Block]:
    """Every block of every swath, in the order their results are merged."""
    out = []
    for sw in ctx.swaths:
        for r0 in range(0, sw.lines, block_rows):
            r1 = min(r0 + block_rows, sw.lines)
            out.append(Block(sw.index, r0, r1, phase,
                             None if labels is None else labels[sw.index][r0:r1],
                             None if skies is None else skies[sw.index]))
    return out


def run_block(ctx: RunContext, block: Block, on_chunk: Callable[[int], None] | None = None
              ) -> BlockResult:
    """Read the block's rows once and reduce them (see the module docstring).

    ``on_chunk(rows)`` is called after every chunk (in-process schedulers: progress and
    cancellation)."""
    sw = ctx.swaths[block.swath]
    opt = ctx.options
    rows_total = block.row1 - block.row0
    labels = np.zeros((rows_total, sw.samples), dtype=np.uint8) if block.labels is None \
        else np.asarray(block.labels, dtype=np.uint8)
    n_masked = 0
    sky_acc = states = confusion = chunk_ctx = truth_sw = None
    n_classes = len(ctx.material_labels) + 1
    if block.phase == "sky":
        sky_acc = sky_mod.SkyAccumulator(len(ctx.material_labels), sw.band_idx.size)
    else:
        # a folder of this attempt's own: a worker that died in the middle of a block may have
        # left part of its shard in another (removed with the run's scratch folder)
        scratch = ctx.scratch / f"block-{sw.index:04d}-{block.row0:09d}-{uuid.uuid4().hex[:12]}"
        states = new_material_partials(ctx, ctx.grid, ctx.n_bands, scratch,
                                       ctx.truth is not None, ctx.plan,
                                       with_naive=ctx.with_naive)
        confusion = np.zeros((n_classes, n_classes), dtype=np.int64)
        if ctx.truth is not None:
            truth_sw = ctx.truth.open_swath(sw.name, (sw.lines, sw.samples))
        chunk_ctx = ChunkContext(
            cube_transform=sw.transform, origin=ctx.origin, index=ctx.index,
            dsm_grid=ctx.dsm_grid, dsm_transform=ctx.dsm_transform,
            shadow_grid=sw.shadow_grid, step_grid=ctx.step_grid, rules=ctx.rules,
            options=opt, support=ctx.support, w_i=sw.w_i,
            cos_sun=sw.radiometry.cos_sun_zenith, cos_grazing=ctx.cos_grazing,
            sensor_spec=sw.sensor_spec, trajectory=sw.trajectory_local, grid=ctx.grid,
            truth=ctx.truth, band_idx=sw.band_idx, where=sw.where, swath_name=sw.name,
            sample_hook=ctx.sample_hook, radiometry=sw.radiometry,
            sky=block.sky, horizon=ctx.horizon, cell_normals=ctx.cell_normals)
    cube = open_cube(sw.cube_path)
    try:
        for row0, chunk in cube.iter_row_chunks(opt.rows_per_chunk, bands=sw.band_idx,
                                                row0=block.row0, row1=block.row1):
            rows = chunk.shape[0]
            at = slice(row0 - block.row0, row0 - block.row0 + rows)
            apparent = None
            if block.labels is None:
                apparent = sw.radiometry.reflectance(chunk)
                lab, _, valid = ctx.classifier.label(apparent)
                labels[at] = lab
                n_masked += int(valid.size - np.count_nonzero(valid))
            lab = labels[at]
            if sky_acc is not None:
                sky_mod.add_sky_chunk(sky_acc, sw.transform, row0, apparent, lab,
                                      sw.sky_geometry, ctx.references, ctx.thresholds_rad,
                                      sw.sky_shape, ctx.sky_options)
            else:
                truth_rows = None
                if truth_sw is not None:
                    truth_rows = truth_sw.rows(row0, row0 + rows, opt.planar_window_px)
                    confusion += _confusion(truth_rows, lab, n_classes)
                rr, cc = np.nonzero(lab)
                if rr.size:
                    process_chunk(chunk_ctx, states, rr, cc, row0,
                                  lab[rr, cc].astype(np.int64), chunk[rr, cc], truth_rows)
            if on_chunk is not None:
                on_chunk(rows)
    finally:
        cube.close()
        if truth_sw is not None:
            for raster in (truth_sw.labels, truth_sw.normals, truth_sw.geometry):
                raster.close()
    if states is not None:
        for st in states:
            st.store.flush()
    return BlockResult(block=block, labels=labels, n_masked=n_masked, sky=sky_acc,
                       states=states, confusion=confusion)


def _confusion(truth_rows, lab, n_classes: int) -> np.ndarray:
    """Confusion counts of one chunk, over the truly sunlit pixels (theta_i < 80 deg: the
    grid's range) whose true class is a survey material."""
    t_labels, geom = truth_rows[0], truth_rows[2]
    with np.errstate(invalid="ignore"):
        sunlit = ((geom[..., 5] > 0.5) & (geom[..., 2] < 80.0) & (t_labels >= 0)
                  & (t_labels < n_classes))
    return np.bincount(t_labels[sunlit] * n_classes + lab[sunlit].astype(np.int64),
                       minlength=n_classes * n_classes).reshape(n_classes, n_classes)


@dataclass(frozen=True, eq=False)
class ChunkContext:
    """What every chunk of one swath needs (read-only)."""

    cube_transform: object
    origin: np.ndarray
    index: object
    dsm_grid: np.ndarray
    dsm_transform: object
    shadow_grid: np.ndarray
    step_grid: np.ndarray | None
    rules: geometry.GeometryRules
    options: object  # PipelineOptions
    support: gaps.CloudSupport
    w_i: np.ndarray
    cos_sun: float
    cos_grazing: float
    sensor_spec: object
    trajectory: np.ndarray | None
    grid: binning.BinGrid
    truth: truth_mod.Truth | None
    band_idx: np.ndarray
    where: str
    swath_name: str = ""
    sample_hook: Callable | None = None
    # how the values read become BRDF values (radiance or reflectance; core/radiance.py)
    radiometry: radiance.SwathRadiometry | None = None
    sky: sky_mod.SkyEstimate | None = None
    horizon: np.ndarray | None = None
    cell_normals: object | None = None  # PipelineOptions.normals "cells"


def process_chunk(ctx: ChunkContext, states, rr, cc, row0, labels, reflectance,
                   truth_rows) -> None:
    """Geometry, validity, local angles, BRDF values and binning for one chunk's samples.

    ``reflectance`` holds the samples' values as read: reflectance, or radiance for a
    radiance swath (``ctx.radiometry``)."""
    opt, origin = ctx.options, ctx.origin
    rows_abs = rr + row0
    x, y = ctx.cube_transform.pixel_to_map(cc + 0.5, rows_abs + 0.5)
    xy = np.column_stack([x - origin[0], y - origin[1]])
    z = dsm.sample_heights(ctx.dsm_grid, xy, ctx.dsm_transform)
    pos = np.column_stack([xy, z])
    n_samples = rr.size
    reason = np.full(n_samples, -1, dtype=np.int64)  # -1 = used

    def mark(mask, name):
        sel = (reason < 0) & mask
        reason[sel] = DISCARD_REASONS.index(name)

    mark(~np.isfinite(z), "no_point_cloud")
    if ctx.options.support_checks:
        mark(ctx.support.unsupported(xy), "no_point_cloud")
    sr, sc = dsm.cell_of(ctx.dsm_transform, ctx.dsm_grid.shape, xy[:, 0], xy[:, 1])
    mark(ctx.shadow_grid[sr, sc], "shadow")
    if ctx.step_grid is not None:
        mark(ctx.step_grid[sr, sc], "height_step")
    n = np.full((n_samples, 3), np.nan, dtype=np.float64)
    sv = np.full(n_samples, np.nan)
    refined = np.zeros(n_samples, dtype=bool)
    ok = np.nonzero(reason < 0)[0]
    if ok.size and ctx.cell_normals is not None:  # normals = "cells": the sample's DSM cell
        n[ok], sv[ok], asym0, refined[ok] = ctx.cell_normals.lookup(sr[ok], sc[ok])
        n[ok[~(asym0 <= ctx.rules.max_asymmetry)]] = np.nan
    elif ok.size:
        n0, sv0, asym0 = normals.estimate_normals(ctx.index, pos[ok], k=ctx.rules.knn,
                                                  return_quality=True, return_support=True)
        if opt.refine_normals:
            n[ok], sv[ok], refined[ok] = geometry.refine_normals(ctx.index, ctx.dsm_grid,
                                                        ctx.dsm_transform, pos[ok], n0, sv0,
                                                        ctx.rules)
        else:
            n[ok], sv[ok] = n0, sv0
        # a neighbourhood on one side of the sample (the edge of a hole): no measured normal
        n[ok[~(asym0 <= ctx.rules.max_asymmetry)]] = np.nan
    mark(~np.isfinite(n).all(axis=1), "no_point_cloud")
    mark(~(sv <= ctx.rules.rough_max), "rough_geometry")
    cos_i = n @ ctx.w_i
    mark(~(cos_i >= ctx.cos_grazing), "grazing_sun")

    w_o = np.full((n_samples, 3), np.nan)
    ok = reason < 0
    if ok.any():
        if ctx.trajectory is not None:
            w_o[ok] = sensor.view_vectors_trajectory(pos[ok], rows_abs[ok], ctx.trajectory,
                                                     source=ctx.where, check=False)
        else:
            spec = ctx.sensor_spec
            start = np.asarray(spec.line_start_xy, float) - origin[:2]
            end = np.asarray(spec.line_end_xy, float) - origin[:2]
            w_o[ok] = sensor.view_vectors_flight_line(pos[ok], start, end,
                                                      spec.altitude_m - origin[2],
                                                      source=ctx.where, check=False)
    cos_o = np.einsum("ij,ij->i", n, w_o)
    mark(~(cos_o > 0), "facing_away")

    ok = reason < 0
    theta_i_deg = np.full(n_samples, np.nan)
    theta_o_deg = np.full(n_samples, np.nan)
    phi_o_deg = np.full(n_samples, np.nan)
    if ok.any():
        theta_i_deg[ok], theta_o_deg[ok], phi_o_deg[ok] = frames.local_angles(
            np.broadcast_to(ctx.w_i, (int(ok.sum()), 3)), w_o[ok], n[ok])
    cell = np.full(n_samples, -1, dtype=np.int64)
    cell[ok] = ctx.grid.cell_index(theta_i_deg[ok], theta_o_deg[ok], phi_o_deg[ok])
    mark(cell < 0, "outside_grid")
    f = np.full(reflectance.shape, np.nan, dtype=np.float32)
    f_naive = None
    ok = reason < 0
    if ok.any():
        rad = ctx.radiometry or radiance.SwathRadiometry("reflectance", ctx.cos_sun)
        if ctx.sky is None or ctx.sky.mode == "none":
            f[ok] = rad.brdf(reflectance[ok], cos_i[ok])
        else:
            view = skyview.sky_view_factor(n[ok], ctx.horizon[:, sr[ok], sc[ok]].T)
            f[ok] = rad.brdf(reflectance[ok], cos_i[ok],
                             sky_apparent=ctx.sky.term(labels[ok], view),
                             direct_share=ctx.sky.direct_share)
            if ctx.truth is not None:
                f_naive = np.full(reflectance.shape, np.nan, dtype=np.float32)
                f_naive[ok] = rad.brdf(reflectance[ok], cos_i[ok])
    mark(~np.isfinite(f).all(axis=1), "nan")
    used = reason < 0
    if ctx.sample_hook is not None and used.any():
        ctx.sample_hook(ctx.swath_name, {
            "row": rows_abs[used], "col": cc[used], "label": labels[used],
            "theta_i_deg": theta_i_deg[used], "theta_o_deg": theta_o_deg[used],
            "phi_o_deg": phi_o_deg[used],
            "cell": cell[used], "normal": n[used], "w_o": w_o[used], "brdf": f[used]})

    for st in states:
        mine = labels == st.label
        if not mine.any():
            continue
        counts = np.bincount(reason[mine] + 1, minlength=len(DISCARD_REASONS) + 1)
        for k, name in enumerate(DISCARD_REASONS):
            st.discarded[name] += int(counts[k + 1])
        sel = np.nonzero(mine & used)[0]
        if not sel.size:
            continue
        st.refined += int(np.count_nonzero(refined[sel]))
        f_sel = f[sel]
        st.acc.add(cell[sel], f_sel)
        phi_rad = np.radians(phi_o_deg[sel])
        st.angle_acc.add(cell[sel], np.column_stack([theta_i_deg[sel], theta_o_deg[sel],
                                                     np.cos(phi_rad), np.sin(phi_rad)]))
        st.store.append(cell[sel], f_sel)
        st.normal_counts += statistics.normal_counts(theta_i_deg[sel], n[sel], ctx.grid)
        st.forecast.add(n[sel].astype(np.float32), w_o[sel].astype(np.float32))
        if st.naive_acc is not None and f_naive is not None:
            st.naive_acc.add(cell[sel], f_naive[sel])
        if truth_rows is not None:
            truth_mod.truth_for_samples(st, ctx.truth, truth_rows, rr[sel], cc[sel], n[sel],
                                        cell[sel], f_sel, ctx.band_idx,
                                        None if f_naive is None else f_naive[sel])
