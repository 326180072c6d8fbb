# SPDX-License-Identifier: GPL-3.0-or-later
"""Digital surface model (DSM) from a point cloud, surface heights of swath pixels, footprints.

A swath pixel is an orthorectified patch seen from above, so its 3-D position is its map
``(x, y)`` plus the height of the *top* surface there. The DSM therefore keeps the highest
point per cell by default (``statistic="max"``) and is the model the shadow test marches over.

Height of a pixel (:func:`sample_heights`), the choice and why:

* on the DSM (default): bilinear between the four surrounding cell centres, which is exact on
  any plane (tilted roofs, slopes), *unless* those four heights differ by more than
  ``edge_step_m`` (a roof edge, a wall, a tree crown): then the height of the cell the pixel
  falls in, so no pixel is ever placed on the imaginary slope that blending a roof with the
  ground would invent (an edge is off by at most half a cell in position, never in height);
* on the points: the highest of the ``k`` nearest points in ``(x, y)`` within ``radius_m``,
  for clouds too sparse for a DSM; it dilates roofs by up to ``radius_m`` and reads a tilted
  plane high by at most ``tan(slope) * radius_m``.

Frames: a ``PointCloud`` is used in world coordinates (``xyz + origin``), the frame of the
swaths' transforms; arrays are used as given. Heights are float32 rasters (0.1 mm at 1,000 m).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .errors import InputError
from .limits import DSM_MARGIN_M
from .io.georef import Affine
from .normals import column_bounds, world_points

__all__ = [
    "DSM_MARGIN_M",
    "bilinear_at_pixel",
    "dsm_window",
    "check_footprint_overlap",
    "cloud_bounds",
    "footprint_overlap",
    "footprint_polygon",
    "rasterize_dsm",
    "sample_dsm",
    "sample_heights",
]

_STATISTICS = ("max", "min", "mean")
_FILLS = ("nearest", "linear", "none")


def cloud_bounds(points) -> tuple[float, float, float, float]:
    """``(xmin, ymin, xmax, ymax)`` of a PointCloud (world) or (N, 3) / (N, 2) array."""
    if hasattr(points, "xyz"):
        xy, _ = world_points(points)
    else:
        xy = np.asarray(points, dtype=np.float64)
    lo, hi = column_bounds(xy[:, :2])
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))




def dsm_window(xy, footprint, *, margin_m: float = DSM_MARGIN_M, quantile: float = 0.001):
    """The extent of the DSM: the cloud without its far outliers, near the swaths.

    The cloud's bounding box clipped to (a) its own ``quantile`` .. ``1 - quantile`` range in
    x and y, widened by ``margin_m`` (stray points far from the rest, such as a GNSS glitch,
    do not size the raster), and (b) the swath ``footprint`` ``(xmin, ymin, xmax, ymax)``
    widened by ``margin_m`` (kNN neighbourhoods, shadow casters and horizons just outside
    the swaths). Same frame as ``xy``.

    Returns
    -------
    (xmin, ymin, xmax, ymax), the box of the points inside the window, or None when nothing
    is clipped (the cloud's own box: a run of some of a survey's swaths then grids the cloud
    exactly as a run of all of them).
    """
    xy = np.asarray(xy)[:, :2]
    lo, hi = column_bounds(xy)
    # column by column: the values of np.quantile(xy, ..., axis=0), without its (N, 2) copy
    q = np.array([np.quantile(xy[:, i], [quantile, 1.0 - quantile]) for i in range(2)]).T
    q_lo, q_hi = q[0], q[1]
    f_lo = np.asarray(footprint[:2], float) - margin_m
    f_hi = np.asarray(footprint[2:], float) + margin_m
    w_lo = np.maximum(lo, np.maximum(q_lo - margin_m, f_lo))
    w_hi = np.minimum(hi, np.minimum(q_hi + margin_m, f_hi))
    if np.all(w_lo <= lo) and np.all(w_hi >= hi):
        return None
    # the box of the points kept: the raster of a cloud with a stray point added is the
    # raster of the cloud without it
    x, y = xy[:, 0], xy[:, 1]
    inside = (x >= w_lo[0]) & (x <= w_hi[0])
    inside &= y >= w_lo[1]
    inside &= y <= w_hi[1]
    if not inside.any():
        return float(w_lo[0]), float(w_lo[1]), float(w_hi[0]), float(w_hi[1])
    k_lo, k_hi = column_bounds(xy[inside])
    return float(k_lo[0]), float(k_lo[1]), float(k_hi[0]), float(k_hi[1])


def rasterize_dsm(
    points,
    cell_m: float,
    bounds=None,
    statistic: str = "max",
    *,
    fill: str = "nearest",
    return_count: bool = False,
    max_fill_distance_m: float | None = None,
):
    """Grid a point cloud into a north-up height raster.

    Parameters
    ----------
    points : PointCloud or (N, 3) array
    cell_m : float
        Cell size (map units, normally metres).
    bounds : (xmin, ymin, xmax, ymax) or None
        Extent of the raster. None: the cloud's extent, with the corner snapped down to a
        multiple of ``cell_m`` (so rasters of one survey share a grid). Points outside are
        ignored.
    statistic : "max" (top surface; default), "min" or "mean" of the heights in a cell.
    fill : how cells without points get a height:
        ``"nearest"`` the height of the nearest cell that has points (Euclidean distance
        transform; keeps edges sharp, default), ``"linear"`` Delaunay-linear interpolation
        between the centres of cells with points (nearest outside their convex hull), or
        ``"none"`` (NaN).
    return_count : also return the number of points per cell.
    max_fill_distance_m : float or None
        Fill only the empty cells whose centre lies within this distance of the centre of a
        cell with points; farther cells stay NaN, so the raster does not bridge holes in the
        cloud wider than about twice this (docs/GEOMETRY.md, "Gaps in the point cloud").
        None: fill every empty cell.

    Returns
    -------
    dsm : (rows, cols) float32
    transform : Affine, north-up, (x0, y0) the upper-left corner of the raster
    count : (rows, cols) int32, only if ``return_count``
    """
    if not cell_m > 0:
        raise ValueError(f"cell_m must be positive, got {cell_m}")
    if statistic not in _STATISTICS:
        raise ValueError(f"statistic must be one of {_STATISTICS}, got {statistic!r}")
    if fill not in _FILLS:
        raise ValueError(f"fill must be one of {_FILLS}, got {fill!r}")
    xyz, path = world_points(points)
    if xyz.shape[0] == 0:
        raise InputError(path, "point cloud is empty; a surface model needs points")
    if bounds is None:
        xmin, ymin, xmax, ymax = cloud_bounds(xyz)
        xmin = math.floor(xmin / cell_m) * cell_m
        ymax = math.ceil(ymax / cell_m) * cell_m
        cols = int(math.floor((xmax - xmin) / cell_m)) + 1
        rows = int(math.floor((ymax - ymin) / cell_m)) + 1
    else:
        xmin, ymin, xmax, ymax = (float(v) for v in bounds)
        if not (xmax > xmin and ymax > ymin):
            raise ValueError(f"bounds must be (xmin, ymin, xmax, ymax), max > min; got {bounds}")
        cols = max(1, int(math.ceil((xmax - xmin) / cell_m - 1e-9)))
        rows = max(1, int(math.ceil((ymax - ymin) / cell_m - 1e-9)))
    transform = Affine(xmin, cell_m, 0.0, ymax, 0.0, -cell_m)

    col = np.floor((xyz[:, 0] - xmin) / cell_m).astype(np.int64)
    row = np.floor((ymax - xyz[:, 1]) / cell_m).astype(np.int64)
    inside = (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
    if not inside.any():
        raise InputError(path, f"no point of the cloud lies inside the raster bounds {bounds}")
    lin = row[inside] * cols + col[inside]
    z = xyz[inside, 2]
    count = None
    if statistic == "mean" or return_count:
        count = np.bincount(lin, minlength=rows * cols)
    if statistic == "mean":
        flat = (np.bincount(lin, weights=z, minlength=rows * cols) / np.maximum(count, 1))
        flat = flat.astype(np.float32)
        empty = count == 0
    else:
        # float32 from the start (rounding is monotonic: the max of rounded heights is the
        # rounded max), so a large raster costs 4 bytes a cell.
        flat = np.full(rows * cols, -np.inf if statistic == "max" else np.inf, dtype=np.float32)
        (np.maximum if statistic == "max" else np.minimum).at(flat, lin, z.astype(np.float32))
        empty = np.isinf(flat)
    flat[empty] = np.nan
    dsm = flat.reshape(rows, cols)
    if fill != "none" and empty.any():
        empty2 = empty.reshape(rows, cols)
        nearest = None
        if fill == "nearest" or (max_fill_distance_m is not None and not empty2.all()):
            # one feature transform: the nearest non-empty cell of every empty cell, for the
            # fill and for the distance
            nearest = ndimage.distance_transform_edt(empty2, return_distances=False,
                                                     return_indices=True)
        dsm = _fill_holes(dsm, empty2, fill, nearest if fill == "nearest" else None)
        if max_fill_distance_m is not None and not empty2.all():
            far = _feature_distance(nearest, cell_m) > max_fill_distance_m
            dsm[far] = np.nan
    if return_count:
        return dsm, transform, count.reshape(rows, cols).astype(np.int32)
    return dsm, transform


def _feature_distance(nearest, cell_m: float) -> np.ndarray:
    """Distance (m) from each cell centre to the cell ``nearest`` = (rows, cols) index arrays
    points to: the arithmetic of ``ndimage.distance_transform_edt(..., sampling=cell_m)``
    (offsets times the sampling, squared, summed, square root) on one feature transform."""
    ir, ic = nearest
    rows, cols = ir.shape
    d = (ir - np.arange(rows, dtype=ir.dtype)[:, None]).astype(np.float64)
    d *= cell_m
    d *= d
    dc = (ic - np.arange(cols, dtype=ic.dtype)[None, :]).astype(np.float64)
    dc *= cell_m
    dc *= dc
    d += dc
    return np.sqrt(d, out=d)


def _fill_holes(dsm: np.ndarray, empty: np.ndarray, fill: str, nearest=None) -> np.ndarray:
    """``nearest``: the feature transform of ``empty`` (the indices of
    ``ndimage.distance_transform_edt``), if already known."""
    out = dsm.copy()
    if fill == "linear" and (~empty).sum() >= 3:
        from scipy.interpolate import LinearNDInterpolator
        from scipy.spatial import QhullError

        rr, cc = np.nonzero(~empty)
        try:
            interp = LinearNDInterpolator(np.column_stack([rr, cc]), dsm[rr, cc])
        except QhullError:  # collinear cell centres (a one-row cloud): no triangulation
            interp = None
        if interp is not None:
            hr, hc = np.nonzero(empty)
            out[hr, hc] = interp(np.column_stack([hr, hc]))
            empty = np.isnan(out)  # outside the convex hull: nearest below
    if empty.any():
        if nearest is None or fill != "nearest":
            nearest = ndimage.distance_transform_edt(empty, return_distances=False,
                                                     return_indices=True)
        ir, ic = nearest
        out[empty] = out[ir[empty], ic[empty]]
    return out


def _bilinear_weights(dsm_shape, col, row):
    """Indices and weights of the four cell centres around continuous pixel coords."""
    rows, cols = dsm_shape
    u = np.asarray(col, dtype=np.float64) - 0.5
    v = np.asarray(row, dtype=np.float64) - 0.5
    c0 = np.floor(u)
    r0 = np.floor(v)
    fu = u - c0
    fv = v - r0
    c0 = c0.astype(np.int64)
    r0 = r0.astype(np.int64)
    # Between the outer cell centres and the raster border the edge cells are replicated.
    c1 = np.clip(c0 + 1, 0, cols - 1)
    r1 = np.clip(r0 + 1, 0, rows - 1)
    c0 = np.clip(c0, 0, cols - 1)
    r0 = np.clip(r0, 0, rows - 1)
    return r0, r1, c0, c1, fu, fv


def bilinear_at_pixel(dsm: np.ndarray, col, row) -> np.ndarray:
    """Plain bilinear DSM height at continuous pixel coordinates; NaN outside the raster.

    Cell values sit at cell centres (c + 0.5, r + 0.5); between the outermost centres and the
    raster border the edge cells are replicated. NaN cells propagate.
    """
    dsm = np.asarray(dsm)
    rows, cols = dsm.shape
    col, row = np.broadcast_arrays(np.asarray(col, dtype=np.float64),
                                   np.asarray(row, dtype=np.float64))
    shape = col.shape
    col, row = col.ravel(), row.ravel()
    # The arithmetic of _bilinear_weights with flat gathers and in-place clipping (the shadow
    # sweep's inner loop): the same numbers, in about half the time.
    fu = col - 0.5
    fv = row - 0.5
    c0 = np.floor(fu)
    r0 = np.floor(fv)
    fu -= c0
    fv -= r0
    c0 = c0.astype(np.int64)
    r0 = r0.astype(np.int64)
    c1 = c0 + 1
    r1 = r0 + 1
    for a, top in ((c0, cols - 1), (c1, cols - 1), (r0, rows - 1), (r1, rows - 1)):
        np.maximum(a, 0, out=a)
        np.minimum(a, top, out=a)
    r0 *= cols
    r1 *= cols
    flat = dsm.ravel()
    gu = 1 - fu
    # (h00 (1 - fu) + h01 fu) (1 - fv) + (h10 (1 - fu) + h11 fu) fv, term by term in place
    z = flat.take(r0 + c0) * gu
    z += flat.take(r0 + c1) * fu
    z *= 1 - fv
    low = flat.take(r1 + c0) * gu
    low += flat.take(r1 + c1) * fu
    low *= fv
    z += low
    del low, gu, c0, c1, r0, r1
    outside = ~((col >= 0) & (col <= cols) & (row >= 0) & (row <= rows))
    return np.where(outside, np.nan, z).reshape(shape)


class _FlatView:
    """``take`` of flat indices on a non-contiguous 2-D raster (no copy of the raster)."""

    def __init__(self, grid: np.ndarray):
        self.grid = grid

    def take(self, index: np.ndarray) -> np.ndarray:
        return self.grid[np.divmod(index, self.grid.shape[1])]


def sample_dsm(dsm, transform, x, y, *, edge_step_m: float | None = 1.0):
    """Height of the DSM at map coordinates (vectorised).

    Parameters
    ----------
    dsm : (rows, cols) array; NaN cells count as missing
    transform : Affine of the DSM (any orientation)
    x, y : array_like map coordinates (same shape)
    edge_step_m : float or None
        Where the four cell centres around a point differ by more than this, the height of
        the cell the point falls in is used instead of the bilinear blend (see the module
        docstring). None: always bilinear.

    Returns
    -------
    z : float64 array of the shape of ``x``; NaN outside the raster or over NaN cells.
    """
    dsm = np.asarray(dsm)
    col, row = transform.map_to_pixel(x, y)
    rows, cols = dsm.shape
    outside = ~((col >= 0) & (col <= cols) & (row >= 0) & (row <= rows))
    r0, r1, c0, c1, fu, fv = _bilinear_weights(dsm.shape, col, row)
    # gathers from the flat raster (np.take on flat indices is faster than 2-D indexing)
    if dsm.flags.c_contiguous:
        flat = dsm.reshape(-1)
    else:  # a view: gather from it without copying the raster
        flat = _FlatView(dsm)
    r0 *= cols
    r1 *= cols
    h00 = flat.take(r0 + c0).astype(np.float64)
    h01 = flat.take(r0 + c1).astype(np.float64)
    h10 = flat.take(r1 + c0).astype(np.float64)
    h11 = flat.take(r1 + c1).astype(np.float64)
    gu = 1 - fu
    z = (h00 * gu + h01 * fu) * (1 - fv) + (h10 * gu + h11 * fu) * fv
    own_r = np.clip(np.floor(row).astype(np.int64), 0, rows - 1)
    own_c = np.clip(np.floor(col).astype(np.int64), 0, cols - 1)
    own_r *= cols
    own_r += own_c
    own = flat.take(own_r).astype(np.float64)
    use_own = np.isnan(z)
    if edge_step_m is not None:
        # fmax/fmin skip NaN corners: a hole next to a cell does not hide an edge.
        hi = np.fmax(np.fmax(h00, h01), np.fmax(h10, h11))
        step = hi - np.fmin(np.fmin(h00, h01), np.fmin(h10, h11))
        use_own |= step > edge_step_m
    z = np.where(use_own, own, z)
    return np.where(outside, np.nan, z)


def sample_heights(
    source,
    xy,
    transform: Affine | None = None,
    *,
    edge_step_m: float | None = 1.0,
    k: int = 8,
    radius_m: float | None = None,
):
    """Surface height under map positions: a swath pixel's 3-D position is ``(x, y, z)``.

    Parameters
    ----------
    source : a (rows, cols) DSM raster when ``transform`` is given, else a PointCloud or
        (N, 3) point array
    xy : (M, 2) map coordinates
    transform : the DSM's Affine; None means ``source`` is points
    edge_step_m : DSM only; see :func:`sample_dsm`
    k, radius_m : points only; the highest of the ``k`` nearest points in (x, y) that lie
        within ``radius_m`` (None: no limit)

    Returns
    -------
    z : (M,) float64, NaN where there is no surface (outside the DSM, or no point within
        ``radius_m``)
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"xy must be (M, 2), got shape {xy.shape}")
    if transform is not None:
        dsm = np.asarray(source)
        if dsm.ndim != 2:
            raise ValueError(f"a DSM is a 2-D raster, got shape {dsm.shape}")
        return sample_dsm(dsm, transform, xy[:, 0], xy[:, 1], edge_step_m=edge_step_m)
    xyz, _ = world_points(source)
    origin = xyz[:, :2].min(axis=0)
    tree = cKDTree(xyz[:, :2] - origin)
    k = min(int(k), xyz.shape[0])
    bound = np.inf if radius_m is None else float(radius_m)
    out = np.full(xy.shape[0], np.nan)
    finite = np.isfinite(xy).all(axis=1)
    dist, idx = tree.query(xy[finite] - origin, k=k, distance_upper_bound=bound)
    idx = idx.reshape(dist.shape[0], -1)
    found = idx < xyz.shape[0]
    heights = np.where(found, xyz[np.minimum(idx, xyz.shape[0] - 1), 2], -np.inf)
    top = heights.max(axis=1)
    out[finite] = np.where(np.isfinite(top), top, np.nan)
    return out


def footprint_polygon(transform: Affine, shape) -> np.ndarray:
    """Map corners (4, 2) of a raster of ``shape`` = (rows, cols[, bands]), in ring order."""
    rows, cols = int(shape[0]), int(shape[1])
    x, y = transform.pixel_to_map(np.array([0, cols, cols, 0]), np.array([0, 0, rows, rows]))
    return np.column_stack([x, y])


def _clip_polygon_to_box(poly: np.ndarray, xmin, ymin, xmax, ymax) -> np.ndarray:
    """Sutherland-Hodgman clipping of a convex polygon by an axis-aligned box (4 half-planes).

    A few lines instead of a geometry dependency: the footprint is always a parallelogram.
    """
    planes = ((0, xmin, False), (0, xmax, True), (1, ymin, False), (1, ymax, True))
    for axis, limit, keep_below in planes:
        if len(poly) == 0:
            break
        nxt = np.roll(poly, -1, axis=0)
        a, b = poly[:, axis] - limit, nxt[:, axis] - limit
        if keep_below:
            a, b = -a, -b
        inside_a, inside_b = a >= 0, b >= 0
        out = []
        for p, q, ia, ib, fa, fb in zip(poly, nxt, inside_a, inside_b, a, b):
            if ia:
                out.append(p)
            if ia != ib:
                out.append(p + (q - p) * (fa / (fa - fb)))
        poly = np.array(out).reshape(-1, 2)
    return poly


def _area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def footprint_overlap(transform: Affine, shape, cloud_bounds_xy) -> float:
    """Fraction (0-1) of a raster's ground footprint inside the cloud's (x, y) bounding box.

    Parameters
    ----------
    transform : the swath's Affine (any rotation)
    shape : (rows, cols) or (rows, cols, bands)
    cloud_bounds_xy : (xmin, ymin, xmax, ymax), or a PointCloud / point array (its bounds)
    """
    if hasattr(cloud_bounds_xy, "xyz") or np.ndim(cloud_bounds_xy) == 2:
        cloud_bounds_xy = cloud_bounds(cloud_bounds_xy)
    xmin, ymin, xmax, ymax = (float(v) for v in cloud_bounds_xy)
    poly = footprint_polygon(transform, shape)
    total = _area(poly)
    if total == 0.0:
        return 0.0
    return min(1.0, _area(_clip_polygon_to_box(poly, xmin, ymin, xmax, ymax)) / total)


def check_footprint_overlap(
    path, transform: Affine, shape, cloud_bounds_xy, min_fraction: float = 0.5
) -> float:
    """:func:`footprint_overlap`, raising InputError naming ``path`` below ``min_fraction``.

    Returns
    -------
    float, the overlap fraction (when it is enough)
    """
    frac = footprint_overlap(transform, shape, cloud_bounds_xy)
    if frac < min_fraction:
        raise InputError(
            path,
            f"swath footprint overlaps the point cloud by only {100 * frac:.1f} % "
            f"(at least {100 * min_fraction:.0f} % needed); are both in the same map CRS?",
        )
    return frac


def cell_of(dsm_transform, shape, x, y) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) of the DSM cell holding map points ``x, y``, clipped to the raster."""
    col, row = dsm_transform.map_to_pixel(x, y)
    r = np.clip(np.floor(row).astype(np.int64), 0, shape[0] - 1)
    c = np.clip(np.floor(col).astype(np.int64), 0, shape[1] - 1)
    return r, c


def height_step_raster(dsm_grid, step_m: float) -> np.ndarray:
    """True where the 3 x 3 DSM cells around a cell span more than ``step_m`` in height.

    A swath pixel next to a wall can take the other surface's height from the DSM (a "max"
    cell holding one roof point), and its normal from the roof; the pixels of such a cell and
    of its eight neighbours are not trusted (``height_step``).
    """
    grid = np.asarray(dsm_grid)
    if grid.dtype not in (np.float32, np.float64):
        grid = grid.astype(np.float64)
    # The extremes in the raster's own precision (a maximum is exact in any), the span in
    # float64.
    finite = np.isfinite(grid)
    hi = ndimage.maximum_filter(np.where(finite, grid, -np.inf), size=3, mode="nearest")
    lo = ndimage.minimum_filter(np.where(finite, grid, np.inf), size=3, mode="nearest")
    with np.errstate(invalid="ignore"):
        return (hi.astype(np.float64) - lo) > float(step_m)
