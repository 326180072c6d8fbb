# SPDX-License-Identifier: GPL-3.0-or-later
"""Resource limits decided before a run starts (docs/PIPELINE.md, "Resource limits").

A run's memory is dominated by a few arrays whose sizes follow from the survey and the file
headers alone: the DSM (and its shadow and height-step rasters), the per-cell accumulators
(grid x bands x materials, float64), the kNN work of a batch of queries, the row-chunk buffers
and the label and angle rasters of one swath. :func:`estimate_run_memory` adds them up from
the headers (no pixel or point is read) and :func:`check_budget` refuses a run above the
budget (``[limits] memory_gb``, default half the physical memory) with one line that says what
to change. :func:`estimate_scratch_bytes` / :func:`check_disk` do the same for the disk space
the samples scratch and the results need beside ``--out``.

The geometry guards that belong to the same "decided up front" rule are here too, as plain
functions for the pipeline to call: :func:`footprint_bounds` (the DSM covers the swath
footprints plus a margin, so an outlier point 10 km away does not size it),
:func:`count_outside` and :func:`check_sensor_above_surface`.

:func:`check_run` is the one call the pipeline makes at the start of a run.
"""

from __future__ import annotations

import math
import os
import shutil
import struct
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["physical_memory_bytes", "default_memory_budget_bytes", "memory_budget_bytes",
           "cloud_point_count", "las_header_bounds", "estimate_run_memory", "check_budget", "estimate_scratch_bytes",
           "check_disk", "check_cloud_memory", "footprint_bounds", "count_outside",
           "check_sensor_above_surface", "swath_surface_heights", "check_run", "DEFAULT_MEMORY_FRACTION",
           "DSM_MARGIN_M", "BASE_BYTES"]

# How far beyond the swath footprints the DSM reaches (core.dsm.dsm_window): kNN
# neighbourhoods, shadow casters and the sky-view horizons (core/skyview.py look 40 m out).
DSM_MARGIN_M = 100.0
DEFAULT_MEMORY_FRACTION = 0.5  # of the physical memory, when [limits] memory_gb is not given
BASE_BYTES = 250 * 1024**2  # interpreter, numpy, scipy, laspy, tifffile loaded (measured ~230 MB)
GB = 1024**3

# Bytes per point while a cloud is read and indexed, on top of the file's own record:
# xyz float64 (24) + the reader's scaled x/y/z copies (24) + rgb float32 (12) + class (1) +
# normals float32 (12, when present; counted always).
_CLOUD_BYTES_PER_POINT = 73
# The neighbour index: coordinates (3 x float64) twice, the sort order and voxel keys (int64),
# the k-d tree's index array and nodes.
_INDEX_BYTES_PER_POINT = 112
# Per DSM cell: the float32 DSM, the distance transform's int32 indices (2) and float64
# distances of the gap fill, the count/sum of the rasterisation, and per flight the bool shadow
# raster plus the sweep's float32 work rows; the height-step raster (bool).
_DSM_BYTES_PER_CELL = 48
_DSM_BYTES_PER_CELL_PER_FLIGHT = 9
# ... and with a sky estimate (core/skyview.py): the horizons (16 x float32), the DSM normals
# (3 x float32), the sweep's two float32 work rasters, per flight the raw and core shadows.
_SKY_BYTES_PER_CELL = 84
_SKY_BYTES_PER_CELL_PER_FLIGHT = 2
# kNN: a batch of at most 4096 queries per thread; per neighbour its index (int64), distance
# (float64) and gathered coordinates (3 x float64), and the refinement's shifted searches.
_KNN_BATCH = 4096
_KNN_BYTES_PER_NEIGHBOUR = 2 * (8 + 8 + 24)


def physical_memory_bytes() -> int | None:
    """Physical memory (``os.sysconf``), None where the system does not say."""
    try:
        pages, page = os.sysconf("SC_PHYS_PAGES"), os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None
    if pages <= 0 or page <= 0:
        return None
    return int(pages) * int(page)


def default_memory_budget_bytes() -> int:
    """``DEFAULT_MEMORY_FRACTION`` of the physical memory (8 GB if it is unknown)."""
    phys = physical_memory_bytes()
    return int(DEFAULT_MEMORY_FRACTION * phys) if phys else 8 * GB


def memory_budget_bytes(survey=None) -> int:
    """The survey's ``[limits] memory_gb`` in bytes, else :func:`default_memory_budget_bytes`."""
    gb = None if survey is None else survey.limits.memory_gb
    return int(gb * GB) if gb is not None else default_memory_budget_bytes()


def _gb(n: float) -> str:
    return f"{n / GB:.2f} GB" if n >= GB else f"{n / 1024**2:.0f} MB"


# --------------------------------------------------------------------------------------------
# Point clouds: count from the header, without reading the points


def cloud_point_count(path) -> tuple[int, int]:
    """``(points, bytes per point on disk)`` from a cloud's header (text: an upper bound).

    LAS/LAZ: the public header's legacy or 1.4 point count and record length; PLY: the vertex
    element's count and the size of its fixed properties; XYZ/CSV/TXT: file size / 6 (the
    shortest possible line, ``0 0 0\\n``), with 8 bytes per column value assumed.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    size = p.stat().st_size
    if suffix in (".las", ".laz"):
        with open(p, "rb") as fh:
            head = fh.read(375)
        if len(head) < 227:
            return 0, 0
        record = struct.unpack_from("<H", head, 105)[0]
        n = struct.unpack_from("<I", head, 107)[0]
        if head[25] >= 4 and len(head) >= 255:
            n = max(n, struct.unpack_from("<Q", head, 247)[0])
        return int(n), int(record)
    if suffix == ".ply":
        import plyfile

        with open(p, "rb") as fh:
            try:
                ply = plyfile.PlyData._parse_header(fh)
            except Exception:  # the reader gives the message; here only a size is wanted
                return 0, 0
        for e in ply.elements:
            if e.name == "vertex":
                per = sum(np.dtype(q.dtype()).itemsize for q in e.properties
                          if not isinstance(q, plyfile.PlyListProperty))
                return int(e.count), int(per)
        return 0, 0
    return size // 6, 3 * 8


def las_header_bounds(path):
    """World ``(xmin, ymin, xmax, ymax)`` from a LAS/LAZ public header, or None (another
    format, a short or non-finite header): what bounds the DSM before the cloud is read."""
    p = Path(path)
    if p.suffix.lower() not in (".las", ".laz"):
        return None
    with open(p, "rb") as fh:
        head = fh.read(227)
    if len(head) < 227 or head[:4] != b"LASF":
        return None
    max_x, min_x, max_y, min_y = struct.unpack_from("<4d", head, 179)
    box = (min_x, min_y, max_x, max_y)
    if not all(math.isfinite(v) for v in box) or max_x < min_x or max_y < min_y:
        return None
    return box


def check_cloud_memory(path, n_points: int, record_bytes: int, budget_bytes: int | None = None,
                       where=None) -> int:
    """Refuse a cloud whose points alone exceed the budget, before they are read.

    Returns the estimate in bytes. ``budget_bytes`` None: :func:`default_memory_budget_bytes`.
    """
    need = int(n_points) * (int(record_bytes) + _CLOUD_BYTES_PER_POINT)
    budget = default_memory_budget_bytes() if budget_bytes is None else int(budget_bytes)
    if need > budget:
        raise InputError(where or path, f"reading its {int(n_points):,} points needs about "
                                        f"{_gb(need)} of memory, more than the budget of "
                                        f"{_gb(budget)}: thin or tile the point cloud, or raise "
                                        "[limits] memory_gb")
    return need


# --------------------------------------------------------------------------------------------
# Geometry decided up front


def footprint_bounds(cubes, margin_m: float = DSM_MARGIN_M) -> tuple[float, float, float, float]:
    """World ``(xmin, ymin, xmax, ymax)`` covering every swath footprint plus ``margin_m``.

    Parameters
    ----------
    cubes : iterable of SpectralCube (or objects with ``transform``, ``lines``, ``samples``)
        Georeferenced swaths; the corners of each raster are mapped with its transform.
    margin_m : float
        Added on every side (kNN neighbourhoods and shadow casters just outside a swath).

    Raises
    ------
    ValueError
        No cube, or one without a transform (the pipeline checks transforms first).
    """
    xs, ys = [], []
    for cube in cubes:
        if cube.transform is None:
            raise ValueError(f"{cube.path}: no map transform")
        col = np.array([0.0, cube.samples, 0.0, cube.samples])
        row = np.array([0.0, 0.0, cube.lines, cube.lines])
        x, y = cube.transform.pixel_to_map(col, row)
        xs.append(np.asarray(x, float))
        ys.append(np.asarray(y, float))
    if not xs:
        raise ValueError("footprint_bounds needs at least one swath")
    x, y = np.concatenate(xs), np.concatenate(ys)
    m = float(margin_m)
    return float(x.min() - m), float(y.min() - m), float(x.max() + m), float(y.max() + m)


def count_outside(xy, bounds) -> int:
    """Points (N, >=2) whose x, y fall outside ``(xmin, ymin, xmax, ymax)`` (same frame)."""
    xy = np.asarray(xy)
    xmin, ymin, xmax, ymax = bounds
    inside = ((xy[:, 0] >= xmin) & (xy[:, 0] <= xmax) & (xy[:, 1] >= ymin) & (xy[:, 1] <= ymax))
    return int(xy.shape[0] - np.count_nonzero(inside))


def swath_surface_heights(dsm_grid, dsm_transform, cube, origin=(0.0, 0.0, 0.0),
                          step_px: int = 8) -> np.ndarray:
    """World heights of the DSM under a subgrid of a swath's pixel centres (every
    ``step_px``-th row and column), for :func:`check_sensor_above_surface`; NaN off the DSM.

    ``dsm_grid``/``dsm_transform`` as made by ``dsm.rasterize_dsm`` on local coordinates
    ``world - origin``.
    """
    from .dsm import sample_heights

    rows = np.arange(0, cube.lines, max(1, int(step_px)), dtype=np.float64) + 0.5
    cols = np.arange(0, cube.samples, max(1, int(step_px)), dtype=np.float64) + 0.5
    cc, rr = np.meshgrid(cols, rows)
    x, y = cube.transform.pixel_to_map(cc.ravel(), rr.ravel())
    o = np.asarray(origin, dtype=np.float64)
    xy = np.column_stack([np.asarray(x) - o[0], np.asarray(y) - o[1]])
    return np.asarray(sample_heights(dsm_grid, xy, dsm_transform), dtype=np.float64) + o[2]


def check_sensor_above_surface(sensor_z_m, surface_z_m, where, quantile: float = 0.995) -> None:
    """Refuse a sensor that is not above the surface it looks at.

    Parameters
    ----------
    sensor_z_m : float or array
        The sensor's height(s) in the survey's vertical datum (flight line ``altitude_m``, or
        the trajectory's z per row).
    surface_z_m : array
        Heights of the surface inside the swath footprint (DSM cells or cloud points), same
        datum; NaN ignored.
    where : str
        Names the survey and swath in the message.
    quantile : float
        The surface height compared is this quantile of ``surface_z_m`` (0.995: a few noisy
        points above the roofs do not trigger it).

    Raises
    ------
    InputError
        The lowest sensor position is at or below the surface: every sample would face away.
    """
    z = np.asarray(surface_z_m, dtype=np.float64).ravel()
    z = z[np.isfinite(z)]
    if z.size == 0:
        return
    top = float(np.quantile(z, quantile))
    low = float(np.nanmin(np.asarray(sensor_z_m, dtype=np.float64)))
    if not low > top:
        raise InputError(where, f"the sensor (lowest at z = {low:.2f} m) is not above the surface "
                                f"it sees (up to z = {top:.2f} m in the swath footprint): "
                                "altitude_m / the trajectory z is in the point cloud's vertical "
                                "datum, not a height above ground; or the cloud is in another "
                                "datum")


# --------------------------------------------------------------------------------------------
# The memory estimate


def _knn_threads() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def estimate_run_memory(survey, cubes, n_points: int, *, record_bytes: int = 34,
                        bands_used: int | None = None, rows_per_chunk: int = 64,
                        dsm_cell_m: float | None = None,
                        margin_m: float = DSM_MARGIN_M,
                        cloud_bounds=None) -> dict[str, int]:
    """Bytes of the largest arrays of a run, by item, from the survey and the headers.

    Parameters
    ----------
    survey : core.io.survey.Survey
    cubes : dict swath name -> SpectralCube (opened lazily; only headers are used)
    n_points : int
        Points in the cloud (:func:`cloud_point_count`).
    record_bytes : int
        Bytes of one point record on disk (held while the reader converts).
    bands_used : int, optional
        Bands after the band range and bad bands (default: every band of the first cube).
    rows_per_chunk : int
        ``PipelineOptions.rows_per_chunk``.
    dsm_cell_m : float, optional
        The DSM cell; None: the pipeline's rule, ``min(max(2 x spacing, 0.05), GSD)``, with the
        point spacing of ``n_points`` over the footprints (an upper bound of the cells).
    margin_m : float
        DSM margin around the footprints (:func:`footprint_bounds`).
    cloud_bounds : (xmin, ymin, xmax, ymax), optional
        World box of the cloud (:func:`las_header_bounds`): the DSM is clipped to it.

    Returns
    -------
    dict
        ``base``, ``point_cloud``, ``neighbour_index``, ``dsm``, ``accumulators``, ``knn``,
        ``chunk_buffers``, ``swath_rasters`` and ``sample_buffers``, in bytes.
    """
    brdf = survey.brdf
    cube_list = [cubes[s.name] for s in survey.swaths]
    first = cube_list[0]
    nb = int(bands_used if bands_used is not None else first.bands)
    n_mat = len(survey.materials)
    n_flights = len(survey.flights)
    n_ranges = len(brdf.theta_i_edges_deg) - 1
    cells = n_ranges * int(brdf.theta_o_bins) * int(brdf.phi_o_bins)
    with_truth = getattr(survey, "truth", None) is not None

    est: dict[str, int] = {"base": BASE_BYTES}
    n = int(n_points)
    est["point_cloud"] = n * (int(record_bytes) + _CLOUD_BYTES_PER_POINT)
    est["neighbour_index"] = n * _INDEX_BYTES_PER_POINT

    xmin, ymin, xmax, ymax = footprint_bounds(cube_list, margin_m)
    if cloud_bounds is not None:  # the DSM never reaches beyond the cloud (dsm.dsm_window)
        xmin, ymin = max(xmin, cloud_bounds[0]), max(ymin, cloud_bounds[1])
        xmax, ymax = max(xmin, min(xmax, cloud_bounds[2])), max(ymin, min(ymax, cloud_bounds[3]))
    area = max((xmax - xmin) * (ymax - ymin), 1e-6)
    if dsm_cell_m is None:
        gsd = min(abs(v) for v in first.transform.pixel_size_m)
        spacing = math.sqrt(area / max(n, 1))
        dsm_cell_m = float(min(max(2.0 * spacing, 0.05), max(gsd, 0.05)))
    dsm_cells = math.ceil((xmax - xmin) / dsm_cell_m + 1) * math.ceil((ymax - ymin) / dsm_cell_m + 1)
    est["dsm"] = dsm_cells * (_DSM_BYTES_PER_CELL + _DSM_BYTES_PER_CELL_PER_FLIGHT * n_flights)
    if getattr(getattr(survey, "radiometry", None), "sky", "none") != "none":
        est["dsm"] += dsm_cells * (_SKY_BYTES_PER_CELL + _SKY_BYTES_PER_CELL_PER_FLIGHT * n_flights)

    # per material: BrdfAccumulator (count int64, mean and m2 float64 per band) for the measured
    # values, the true values (truth), the four mean angles, the normal counts (int64), and the
    # final statistics of one material at a time (about 6 cells x bands float64 arrays)
    per_acc = cells * (8 + 16 * nb)
    per_material = per_acc * (2 if with_truth else 1) + cells * (8 + 16 * 4) + cells * 8
    est["accumulators"] = n_mat * per_material + 6 * cells * nb * 8

    est["knn"] = _knn_threads() * _KNN_BATCH * int(brdf.knn) * _KNN_BYTES_PER_NEIGHBOUR

    widest = max(cube_list, key=lambda c: c.samples * c.bands)
    row_px = rows_per_chunk * widest.samples
    # the raw rows (all bands, disk type), the float32 rows of the used bands and two copies
    # (reflectance of the labelled pixels, BRDF values), the per-pixel geometry (~40 float64)
    est["chunk_buffers"] = row_px * (widest.bands * widest.dtype.itemsize + 3 * nb * 4 + 40 * 8)
    largest = max(cube_list, key=lambda c: c.lines * c.samples)
    # labels (uint8) and best angle (float32) of one swath, and the written label raster copy
    est["swath_rasters"] = largest.lines * largest.samples * (1 + 4 + 1)
    est["sample_buffers"] = n_mat * 8192 * (nb * 4 + 4)
    return est


def check_budget(estimate: dict, budget_bytes: int, where) -> int:
    """Refuse a run whose estimated memory exceeds ``budget_bytes``; return the total.

    The message names the total, the largest item and what to change for it.
    """
    total = int(sum(estimate.values()))
    if total <= budget_bytes:
        return total
    item = max((k for k in estimate if k != "base"), key=lambda k: estimate[k])
    advice = {
        "point_cloud": "thin or tile the point cloud",
        "neighbour_index": "thin or tile the point cloud",
        "dsm": "crop the point cloud and swaths to the survey area",
        "accumulators": "use fewer BRDF grid cells (theta_i_edges_deg, theta_o_bins, "
                        "phi_o_bins), a narrower [brdf] band_range_nm, or fewer materials",
        "knn": "lower [brdf] knn",
        "chunk_buffers": "use a narrower band_range_nm (or fewer rows per chunk)",
        "swath_rasters": "split the longest swath into shorter ones",
        "sample_buffers": "use fewer materials or a narrower band_range_nm",
    }.get(item, "reduce the survey")
    raise InputError(where, f"the run needs about {_gb(total)} of memory (largest: {item} "
                            f"{_gb(estimate[item])}), more than the budget of {_gb(budget_bytes)}: "
                            f"{advice}, or raise [limits] memory_gb")


# --------------------------------------------------------------------------------------------
# Disk


def estimate_scratch_bytes(survey, cubes, bands_used: int | None = None) -> int:
    """Disk bytes a run needs beside ``--out``: the samples scratch, the results folder.

    Upper bound: every pixel of every swath a sample (cell index int32 + float32 spectrum) in
    ``.spectral-brdf-samples-*``, and in the results the label rasters (uint8) and, per
    material, brdf.npz (about 8 cells x bands float64 arrays) and the figures (~1 MB).
    """
    brdf = survey.brdf
    cube_list = [cubes[s.name] for s in survey.swaths]
    nb = int(bands_used if bands_used is not None else cube_list[0].bands)
    pixels = sum(c.lines * c.samples for c in cube_list)
    cells = (len(brdf.theta_i_edges_deg) - 1) * brdf.theta_o_bins * brdf.phi_o_bins
    samples = pixels * (8 + 4 * nb)  # cell, band mean and spectrum per sample
    results = pixels + len(survey.materials) * (8 * cells * nb * 8 + 1024**2)
    return int(samples + results)


def check_disk(folder, need_bytes: int, where=None) -> int:
    """Refuse when the file system of ``folder`` has less than ``need_bytes`` free; returns the
    free bytes."""
    p = Path(folder)
    while not p.exists() and p != p.parent:
        p = p.parent
    free = shutil.disk_usage(p).free
    if need_bytes > free:
        raise InputError(where or folder, f"the run needs about {_gb(need_bytes)} of disk space "
                                          f"beside the results folder (samples scratch and "
                                          f"results), {_gb(free)} is free on {p}: free some "
                                          "space or choose another --out")
    return int(free)


# --------------------------------------------------------------------------------------------
# The one call of the pipeline


def check_run(survey, out_parent, *, rows_per_chunk: int = 64,
              dsm_cell_m: float | None = None) -> dict:
    """Every resource check before a run: truth.json schema, memory budget, disk space.

    Opens the swaths' headers and reads the cloud's header only. Returns
    ``{"memory": estimate dict, "memory_total": bytes, "budget": bytes, "disk": bytes}``.

    Raises
    ------
    InputError
        One line: the truth file does not match the schema, the run would exceed
        ``[limits] memory_gb``, or the disk beside ``out_parent`` is too small.
    """
    from . import bands as bands_mod
    from .io.cube import open_cube
    from .io.truth import load_truth

    where = f"{survey.path}"
    if getattr(survey, "truth", None) is not None:
        load_truth(survey.truth.path, survey)
    cubes = {s.name: open_cube(s.path) for s in survey.swaths}
    try:
        first = cubes[survey.swaths[0].name]
        bands_used = first.bands
        if first.wavelengths_nm is not None:
            try:
                bands_used = int(bands_mod.band_subset(first.wavelengths_nm,
                                                       survey.brdf.band_range_nm,
                                                       None).size)
            except InputError:
                pass  # the pipeline's preflight reports it with its own context
        if any(c.transform is None for c in cubes.values()):
            return {}  # the preflight refuses swaths without map info
        n_points, record = cloud_point_count(survey.point_cloud.path)
        budget = memory_budget_bytes(survey)
        check_cloud_memory(survey.point_cloud.path, n_points, record, budget)
        est = estimate_run_memory(survey, cubes, n_points, record_bytes=record,
                                  bands_used=bands_used, rows_per_chunk=rows_per_chunk,
                                  dsm_cell_m=dsm_cell_m,
                                  cloud_bounds=las_header_bounds(survey.point_cloud.path))
        total = check_budget(est, budget, where)
        need = estimate_scratch_bytes(survey, cubes, bands_used)
        free = check_disk(out_parent, need, where)
    finally:
        for c in cubes.values():
            c.close()
    return {"memory": est, "memory_total": total, "budget": budget, "disk": need,
            "disk_free": free}
