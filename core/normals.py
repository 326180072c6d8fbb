# SPDX-License-Identifier: GPL-3.0-or-later
"""Surface normals of a point cloud by k-nearest-neighbour PCA, computed only where asked.

The normal at a query position is the eigenvector of the smallest eigenvalue of the covariance
of its ``k`` nearest cloud points (Hoppe et al. 1992), oriented up (``n.z >= 0``). The quality
figure is the *surface variation* ``lambda0 / (lambda0 + lambda1 + lambda2)`` (Pauly et al. 2002):
0 for a perfect plane, 1/3 for an isotropic blob.

The k nearest neighbours are **exact** (the sets of a k-d tree, up to exact ties at the k-th
distance) and are found, for nearly every query, by a vectorised search over a uniform grid of
cubic voxels, kept as a hash (sorted keys of the occupied voxels): drone and LiDAR clouds are
2.5-D, so most voxels are empty. The cloud is sorted by voxel, column by column, so a vertical run
of voxels is one contiguous slice. Queries are taken voxel by voxel: the candidates of a voxel's
queries are the points of the 3 x 3 x 3 voxels around it (9 slices), their squared distances come
out of one float32 BLAS product per voxel, and one sort per query finds the k nearest (each
distance's low mantissa bits replaced by its position in the row, so the sort returns both).
These are the k nearest points whenever the k-th candidate distance is shorter than the distance
from the query to the faces of the block, checked per query with a bound on the float32 rounding
that also sends every near tie to the tree. The queries left (2-12 %: sparse vegetation,
isolated points, far-away positions, dense clumps) are searched in scipy's ``cKDTree``.

The covariance is summed over the neighbours in ascending cloud order, relative to the query, so
a query's normal is bit-identical whichever path found its neighbours, whatever the chunking,
the threads or the other queries. Eigenvectors by a closed-form symmetric 3x3 solver
(:func:`smallest_eigenvector_sym3`, checked against ``numpy.linalg.eigh`` in the tests). Batches
of queries run on a thread pool (the numpy and BLAS loops release the GIL). Figures and the
benchmark against Open3D: docs/GEOMETRY.md.

Frames: a :class:`~spectral_brdf.core.io.pointcloud.PointCloud` is used in *world*
coordinates (``xyz + origin``) so that it shares the swaths' map frame; a plain ``(N, 3)``
array is used as given. ``query`` must be in the same frame. Internally every coordinate is
taken relative to a local origin in float64, so map coordinates of ~6e5 / 4.5e6 m lose nothing.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .errors import InputError

__all__ = [
    "NeighbourIndex",
    "VoxelGrid",
    "build_neighbour_index",
    "estimate_normals",
    "morton_order",
    "nearest_neighbours",
    "smallest_eigenvector_sym3",
    "world_points",
]

_MORTON_BITS = 21  # 3 x 21 bits fit one uint64 code

# Voxel edge = this percentile of the (estimated) k-th neighbour distance over a sample of the
# cloud: 88-96 % of the queries are then settled by their 3 x 3 x 3 block. Larger voxels settle
# more but sort more candidates per query; 85 was fastest on both benchmark clouds (75-90 tried).
_CELL_PERCENTILE = 85.0
# Queries per grid batch, and a cap on queries x candidates per batch (memory ~ 12 bytes x the
# cap per thread): smaller batches spend more time in Python, holding the GIL.
_CHUNK_QUERIES = 4096
_BATCH_ELEMENTS = 1 << 20
_MAX_CANDIDATES = 8192  # a block with more candidates (a dense clump) goes to the k-d tree
_SOLVE_ROWS = 16384  # queries per call of the eigen-solver
_FAR = 1e18  # the sentinel point's coordinates: far from anything, finite when squared in float32
_F32_ROUNDING = 2.0**-22  # 4 x float32's unit round-off, the margin of every float32 decision


def world_points(points) -> tuple[np.ndarray, str | None]:
    """Return ``(xyz float64 (N, 3) in world coordinates, source path or None)``.

    A ``PointCloud`` (anything with ``xyz`` and ``origin``) gives ``xyz + origin``; an array is
    taken as it is. Non-finite rows are a user's mistake (a broken file) and raise InputError.
    """
    path = None
    if hasattr(points, "xyz"):
        path = getattr(points, "path", None)
        xyz = np.asarray(points.xyz, dtype=np.float64)
        origin = getattr(points, "origin", None)
        if origin is not None:
            xyz = xyz + np.asarray(origin, dtype=np.float64).reshape(1, 3)
    else:
        xyz = np.asarray(points, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {xyz.shape}")
    if not np.isfinite(xyz).all():
        raise InputError(path, "point cloud has non-finite (NaN or infinite) coordinates")
    return xyz, None if path is None else str(path)


def column_bounds(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(a.min(axis=0), a.max(axis=0))`` of an (N, k) array, the same values computed column
    by column (5-8x faster on a C-ordered cloud than the reduction over axis 0)."""
    a = np.asarray(a)
    return (np.array([a[:, i].min() for i in range(a.shape[1])]),
            np.array([a[:, i].max() for i in range(a.shape[1])]))


def _spread_bits_3d(v: np.ndarray) -> np.ndarray:
    """Insert two zero bits between the low 21 bits of ``v`` (uint64), for 3-D Morton codes."""
    v = v & np.uint64(0x1FFFFF)
    v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)
    return v


def _morton_codes(xyz: np.ndarray, lo: np.ndarray, size: float) -> np.ndarray:
    scale = (2**_MORTON_BITS - 1) / size if size > 0 else 0.0
    cells = np.clip((xyz - lo) * scale, 0, 2**_MORTON_BITS - 1).astype(np.uint64)
    return (
        _spread_bits_3d(cells[:, 0])
        | (_spread_bits_3d(cells[:, 1]) << np.uint64(1))
        | (_spread_bits_3d(cells[:, 2]) << np.uint64(2))
    )


def morton_order(xyz: np.ndarray, lo=None, size=None) -> np.ndarray:
    """Permutation that sorts points along a 3-D Morton (Z-order) curve.

    Parameters
    ----------
    xyz : (N, 3) float64
    lo, size : optional grid corner (3,) and cube edge length; default: the points' bounding
        cube. Pass the cloud's grid to sort queries in the same order as the cloud.

    Returns
    -------
    (N,) intp permutation (stable for equal codes).
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    if lo is None:
        lo, hi = column_bounds(xyz)
        size = float((hi - lo).max())
    codes = _morton_codes(xyz, np.asarray(lo, dtype=np.float64), float(size))
    return np.argsort(codes, kind="stable")


@dataclass(frozen=True, eq=False)
class VoxelGrid:
    """The cloud sorted into the cubic cells (voxels) of a uniform 3-D grid.

    Voxel ``(ix, iy, iz)`` covers ``lo + [i, i + 1) * cell_m`` along each axis. Its key is
    ``(ix * ny + iy) * nz + iz``, so the voxels of one vertical column follow each other and a
    run of them is one contiguous slice of the sorted cloud. Only occupied voxels are stored
    (sorted keys, looked up by ``np.searchsorted``): a 2.5-D cloud, whose voxels are mostly
    empty, costs memory in proportion to its points.

    Attributes
    ----------
    cell_m : voxel edge length (local frame units)
    lo : (3,) float64 grid corner in the local frame
    nx, ny, nz : grid size in voxels
    keys : (V,) int64 occupied voxel keys, ascending
    offsets : (V + 1,) int64, the points of ``keys[i]`` are grid rows ``offsets[i]:offsets[i+1]``
    coords : (3, N + 1) float64 x, y, z of the grid rows (voxel order), then a sentinel point
        far away (1e18) that pads candidate lists
    rows : (N,) intp or None, the ``NeighbourIndex.points_local`` row of each grid row (None:
        the same order)
    knn_scale_m, k : the k-th neighbour distance the cell was sized for, and that ``k``
    """

    cell_m: float
    lo: np.ndarray
    nx: int
    ny: int
    nz: int
    keys: np.ndarray
    offsets: np.ndarray
    coords: np.ndarray
    rows: np.ndarray | None
    knn_scale_m: float
    k: int

    @property
    def n_points(self) -> int:
        return int(self.coords.shape[1] - 1)


@dataclass(frozen=True, eq=False)
class NeighbourIndex:
    """A cloud prepared once for many :func:`estimate_normals` / :func:`nearest_neighbours` calls.

    Attributes
    ----------
    origin : (3,) float64, the local origin subtracted from every coordinate
    points_local : (N, 3) float64, the cloud relative to ``origin``, sorted by voxel
        (``morton_sort=True``) or in the caller's order
    tree : scipy.spatial.cKDTree over ``points_local`` (for the queries the grid leaves over;
        None only in the index a single ``estimate_normals(points)`` call makes for itself)
    grid_lo, grid_size : the cloud's bounding cube (local frame), for :func:`morton_order`
    order : (N,) intp or None, the caller's index of each sorted row (None: not sorted)
    columns : (3, N) float64, ``points_local`` transposed (contiguous x, y, z for gathers)
    path : the cloud's file, for error messages, or None
    search_radius : dict, k -> the estimated 85th percentile of the k-th neighbour distance
    grid : :class:`VoxelGrid` or None (None: every query is searched in the k-d tree)
    """

    origin: np.ndarray
    points_local: np.ndarray
    tree: cKDTree
    grid_lo: np.ndarray
    grid_size: float
    order: np.ndarray | None = None
    columns: np.ndarray | None = None
    path: str | None = None
    search_radius: dict = field(default_factory=dict, repr=False)
    grid: VoxelGrid | None = None

    @property
    def n_points(self) -> int:
        return int(self.points_local.shape[0])


def _knn_scale(xyz: np.ndarray, origin: np.ndarray, k: int) -> float:
    """The ``_CELL_PERCENTILE`` percentile of the k-th neighbour distance, estimated cheaply.

    From a stride subsample of 1/s of the cloud: the distance to its ``k/s``-th nearest
    subsample point estimates the distance to the k-th nearest cloud point (the same expected
    count inside). Only the search's speed depends on this figure, never its result.
    """
    n = xyz.shape[0]
    stride = max(1, min(n // 50000, max(1, k // 4)))
    sub = xyz[::stride] - origin
    k_sub = int(min(sub.shape[0], max(1, round(k / stride))))
    probe = xyz[:: max(1, n // 4000)] - origin
    dist, _ = cKDTree(sub).query(probe, k=k_sub)
    dist = dist.reshape(probe.shape[0], -1)[:, -1]
    # Planar density: the radius holding k points grows as sqrt(k).
    return float(np.percentile(dist, _CELL_PERCENTILE) * np.sqrt(k / (k_sub * stride)))


def _voxel_cell(extent: float, scale_m: float) -> float:
    """A positive voxel size near ``scale_m`` that keeps the voxel keys in int64, for a cloud
    ``extent`` across."""
    cell = scale_m
    if not np.isfinite(cell) or cell <= 0.0:  # e.g. more than k copies of most points
        cell = extent / 1000.0 if extent > 0 else 1.0
    # At most 2^20 voxels along an axis (keys < 2^60), never below the coordinates' grain.
    return max(cell, extent / 2.0**20, 1e-9 * max(extent, 1.0))


def _build_grid(xyz: np.ndarray, origin: np.ndarray, scale_m: float, k: int, bounds=None):
    """Sort the cloud ``xyz`` (local frame ``xyz - origin``) into voxels. Returns
    ``(permutation, VoxelGrid fields but coords and rows)``. ``bounds``: ``column_bounds(xyz)``
    if already known."""
    # Local coordinates axis by axis (no full-size copy), with the arithmetic of _scaled on
    # ``points_local``, so the cloud and the queries agree on every voxel; min(fl(x - o)) is
    # fl(min(x) - o), rounding being monotonic.
    x_lo, x_hi = column_bounds(xyz) if bounds is None else bounds
    lo = x_lo - origin
    extent = float((x_hi - origin - lo).max())
    cell = _voxel_cell(extent, scale_m)
    cells = []
    for axis in range(3):
        t = xyz[:, axis] - origin[axis]
        t -= lo[axis]
        t *= 1.0 / cell
        cells.append(np.floor(t, out=t).astype(np.int64))
    nx, ny, nz = (int(c.max()) + 1 for c in cells)
    key = cells[0]
    key *= ny
    key += cells[1]
    key *= nz
    key += cells[2]
    del cells
    # Points of a voxel in the caller's order: a stable sort (timsort, fast on a cloud stored
    # in scan order; half the time of a quicksort of the keys made unique by the point index,
    # the same permutation).
    order = np.argsort(key, kind="stable")
    key = key[order]
    starts = np.flatnonzero(np.diff(key)) + 1
    keys = key[np.concatenate([[0], starts])]
    offsets = np.concatenate([[0], starts, [key.shape[0]]]).astype(np.int64)
    return order, dict(cell_m=cell, lo=lo, nx=nx, ny=ny, nz=nz, keys=keys, offsets=offsets,
                       knn_scale_m=float(scale_m), k=int(k))


def build_neighbour_index(
    points, *, morton_sort: bool = True, leafsize: int = 16, k: int = 30
) -> NeighbourIndex:
    """Prepare a cloud (``PointCloud`` or ``(N, 3)`` array) once for many searches.

    Parameters
    ----------
    points : PointCloud or (N, 3) array
    morton_sort : sort the cloud by voxel (the name is historical: it was a Z-order sort), so
        gathers from the cloud read nearby memory; False keeps the caller's order in
        ``points_local`` (the grid then holds its own sorted copy)
    leafsize : cKDTree leaf size
    k : the neighbour count the voxels are sized for (any ``k`` works, this one fastest)

    Raises
    ------
    InputError
        If the cloud has fewer than 3 points or non-finite coordinates.
    """
    return _build_index(points, morton_sort, k, leafsize=leafsize, with_tree=True)


def _build_index(points, morton_sort: bool, k: int, leafsize: int = 16,
                 with_tree: bool = True) -> NeighbourIndex:
    """:func:`build_neighbour_index`; without the tree (``tree=None``) for an index used by a
    single call, which builds a tree only if some query needs one."""
    xyz, path = world_points(points)
    n = xyz.shape[0]
    if n < 3:
        raise InputError(path, f"point cloud has {n} points; normals need at least 3")
    lo, hi = column_bounds(xyz)
    # Local origin: the bounding-box centre, so local coordinates are as small as they can be.
    origin = np.floor((lo + hi) / 2.0)
    grid_lo = lo - origin
    grid_size = float((hi - lo).max())
    k = int(min(max(k, 1), n))
    scale = _knn_scale(xyz, origin, k)
    perm, spec = _build_grid(xyz, origin, scale, k, bounds=(lo, hi))
    coords = np.empty((3, n + 1))
    coords[:, n] = _FAR
    if morton_sort:
        local = np.take(xyz, perm, axis=0)
        local -= origin
        coords[:, :n] = local.T
        order, rows, columns = perm, None, coords[:, :n]
    else:
        local = xyz - origin
        coords[:, :n] = local[perm].T
        order, rows, columns = None, perm, np.ascontiguousarray(local.T)
    grid = VoxelGrid(coords=coords, rows=rows, **spec)
    tree = None
    if with_tree:
        tree = cKDTree(local, leafsize=leafsize, balanced_tree=False, compact_nodes=False)
    index = NeighbourIndex(origin, local, tree, grid_lo, grid_size, order, columns, path,
                           grid=grid)
    index.search_radius[k] = scale
    return index


def smallest_eigenvector_sym3(a00, a01, a02, a11, a12, a22):
    """Closed-form smallest eigenpair of symmetric 3x3 matrices, vectorised.

    Eigenvalues by the trigonometric solution of the characteristic cubic (Smith 1961) on the
    matrix scaled by its largest entry; the eigenvector as the largest cross product of two
    rows of ``A - lambda0 I`` (those rows span the plane orthogonal to it).

    Parameters
    ----------
    a00, a01, a02, a11, a12, a22 : (M,) float64 upper-triangle entries

    Returns
    -------
    vec : (M, 3) float64 unit eigenvectors of the smallest eigenvalue (sign arbitrary).
        Where the smallest eigenvalue is double (a line-like neighbourhood), any vector of the
        2-D eigenspace is valid: the one closest to +z is returned. Where all three are equal
        (an isotropic or empty neighbourhood), +z.
    lam : (M, 3) float64 eigenvalues, ascending.
    """
    a = [np.asarray(v, dtype=np.float64) for v in (a00, a01, a02, a11, a12, a22)]
    scale = np.abs(a[0])
    for v in a[1:]:
        scale = np.maximum(scale, np.abs(v))
    zero = scale == 0.0
    inv = 1.0 / np.where(zero, 1.0, scale)
    b00, b01, b02, b11, b12, b22 = (v * inv for v in a)

    q = (b00 + b11 + b22) / 3.0
    c00, c11, c22 = b00 - q, b11 - q, b22 - q
    p1 = b01 * b01 + b02 * b02 + b12 * b12
    p = np.sqrt((c00 * c00 + c11 * c11 + c22 * c22 + 2.0 * p1) / 6.0)
    iso = p <= 1e-15
    pinv = 1.0 / np.where(iso, 1.0, p)
    det = (
        c00 * (c11 * c22 - b12 * b12)
        - b01 * (b01 * c22 - b12 * b02)
        + b02 * (b01 * b12 - c11 * b02)
    ) * pinv**3
    phi = np.arccos(np.clip(0.5 * det, -1.0, 1.0)) / 3.0
    lam_max = q + 2.0 * p * np.cos(phi)
    lam_min = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    lam_mid = 3.0 * q - lam_max - lam_min

    # Cross products of the rows of A - lambda0 I, written out per component.
    d0, d1, d2 = b00 - lam_min, b11 - lam_min, b22 - lam_min
    crosses = (
        (b01 * b12 - b02 * d1, b02 * b01 - d0 * b12, d0 * d1 - b01 * b01),  # r0 x r1
        (b01 * d2 - b02 * b12, b02 * b02 - d0 * d2, d0 * b12 - b01 * b02),  # r0 x r2
        (d1 * d2 - b12 * b12, b12 * b02 - b01 * d2, b01 * b12 - d1 * b02),  # r1 x r2
    )
    norms2 = [cx * cx + cy * cy + cz * cz for cx, cy, cz in crosses]
    use1 = norms2[1] > norms2[0]
    vx, vy, vz = (np.where(use1, crosses[1][i], crosses[0][i]) for i in range(3))
    n2 = np.maximum(norms2[0], norms2[1])
    use2 = norms2[2] > n2
    vx, vy, vz = (np.where(use2, crosses[2][i], v) for i, v in enumerate((vx, vy, vz)))
    n2 = np.maximum(n2, norms2[2])
    vec = np.stack([vx, vy, vz], axis=-1)

    # A double smallest eigenvalue makes A - lambda0 I rank 1 (all crosses vanish): its rows are
    # parallel to the remaining eigenvector, and any vector orthogonal to that one will do. The
    # threshold allows for the sqrt(eps) accuracy of the trigonometric solution at a double root.
    flat = iso | zero
    double = (n2 <= (1e-6 * p * p) ** 2) & ~flat
    if np.any(double):
        rows = np.stack([
            np.stack([d0, b01, b02], -1), np.stack([b01, d1, b12], -1), np.stack([b02, b12, d2], -1)
        ])[:, double]
        longest = np.argmax(np.einsum("cmi,cmi->cm", rows, rows), axis=0)
        rbest = rows[longest, np.arange(rows.shape[1])]
        rbest /= np.linalg.norm(rbest, axis=1, keepdims=True)
        cand = np.zeros_like(rbest)
        cand[:, 2] = 1.0
        cand -= rbest * rbest[:, 2:3]
        vertical = np.linalg.norm(cand, axis=1) < 1e-6
        if np.any(vertical):
            alt = np.zeros((int(vertical.sum()), 3))
            alt[:, 0] = 1.0
            alt -= rbest[vertical] * rbest[vertical, 0:1]
            cand[vertical] = alt
        vec[double] = cand
        n2 = np.where(double, np.einsum("mi,mi->m", vec, vec), n2)
    vec /= np.sqrt(np.where(flat, 1.0, n2))[:, None]
    vec[flat] = (0.0, 0.0, 1.0)

    lam = np.stack([lam_min, lam_mid, lam_max], axis=-1) * scale[:, None]
    lam[flat] = (q * scale)[flat, None]
    return vec, lam


# --- the exact k-NN search -----------------------------------------------------------------


def _scaled(grid: VoxelGrid, q: np.ndarray) -> np.ndarray:
    """Query rows ``q`` (local frame) in cell units from the grid corner, (3, M) float64."""
    t = q.T - grid.lo[:, None]
    t *= 1.0 / grid.cell_m
    return np.clip(t, -2.0**30, 2.0**30, out=t)  # a query 2^30 cells away is as far as any


def _cells_of(grid: VoxelGrid, q: np.ndarray) -> np.ndarray:
    """Voxel indices (int64, (3, M), may lie outside the grid) of query rows ``q``."""
    return np.floor(_scaled(grid, q)).astype(np.int64)


def _query_groups(grid: VoxelGrid, rows: np.ndarray, ijk: np.ndarray):
    """Voxel-sorted queries ``rows`` (voxels ``ijk``, (3, M)) as runs of one voxel:
    ``(rows, voxel of each run (3, U), first position of each run, run lengths)``."""
    change = np.any(ijk[:, 1:] != ijk[:, :-1], axis=0)
    first = np.concatenate([[0], np.flatnonzero(change) + 1])
    return rows, ijk[:, first], first, np.diff(np.append(first, ijk.shape[1]))


def _cloud_groups(grid: VoxelGrid):
    """The voxel-sorted cloud as its own queries, grouped by the grid's voxels."""
    iz = grid.keys % grid.nz
    column = grid.keys // grid.nz
    ijk = np.stack([column // grid.ny, column % grid.ny, iz])
    return np.arange(grid.n_points), ijk, grid.offsets[:-1], np.diff(grid.offsets)


def _sort_key(grid: VoxelGrid, ijk: np.ndarray) -> np.ndarray:
    """Voxel keys for ordering queries like the cloud; off-grid cells are clipped to one cell
    beyond the border (such queries only form more, smaller groups)."""
    i, j, k = (np.clip(v, -1, n) + 1 for v, n in zip(ijk, (grid.nx, grid.ny, grid.nz)))
    return (i * (grid.ny + 2) + j) * (grid.nz + 2) + k


def _block_ranges(grid: VoxelGrid, g: np.ndarray, w: int):
    """Grid-row ranges ``[start, stop)`` of the block of each group (voxel ``g``, (3, U)).

    The block is the ``(2w + 1)^3`` voxels around ``g``; in each of its ``(2w + 1)^2`` columns
    the ``2w + 1`` voxels (clipped to the grid) are one contiguous slice of the sorted cloud.
    Columns outside the grid give empty ranges. Returns two (U, (2w + 1)^2) arrays.
    """
    d = np.arange(-w, w + 1)
    cx = g[0][:, None] + d
    cy = g[1][:, None] + d
    in_x = (cx >= 0) & (cx < grid.nx)
    in_y = (cy >= 0) & (cy < grid.ny)
    z0 = np.clip(g[2] - w, 0, grid.nz - 1)[:, None, None]
    z1 = np.clip(g[2] + w, 0, grid.nz - 1)[:, None, None]
    z_ok = (g[2] + w >= 0) & (g[2] - w <= grid.nz - 1)
    ok = in_x[:, :, None] & in_y[:, None, :] & z_ok[:, None, None]
    column = np.where(in_x, cx, 0)[:, :, None] * grid.ny + np.where(in_y, cy, 0)[:, None, :]
    column *= grid.nz
    start = grid.offsets[np.searchsorted(grid.keys, (column + z0).ravel(), side="left")]
    stop = grid.offsets[np.searchsorted(grid.keys, (column + z1).ravel(), side="right")]
    ok = ok.ravel()
    shape = (g.shape[1], d.shape[0] ** 2)
    return np.where(ok, start, 0).reshape(shape), np.where(ok, stop, 0).reshape(shape)


def _safe_radius2(grid: VoxelGrid, ijk: np.ndarray, frac: np.ndarray, w: int) -> np.ndarray:
    """Squared distance from each query to the nearest face of its block beyond which the grid
    goes on (no point lies outside the grid, so faces on its border do not count): every point
    outside the block is at least this far."""
    h = grid.cell_m
    faces = []
    for i, f, n in zip(ijk, frac, (grid.nx, grid.ny, grid.nz)):
        faces.append(np.where(i - w > 0, (f + w) * h, np.inf))
        faces.append(np.where(i + w < n - 1, (1.0 - f + w) * h, np.inf))
    r = faces[0]
    for face in faces[1:]:
        r = np.minimum(r, face)
    return r * r


def _candidate_rows(start: np.ndarray, stop: np.ndarray, count: np.ndarray, width: int,
                    sentinel: int):
    """The block slices of each group (``count`` points in all) laid end to end in a row of
    ``width`` grid rows, padded with ``sentinel`` (the far-away point)."""
    n_groups = start.shape[0]
    length = (stop - start).ravel()
    total = int(length.sum())
    run = np.arange(total)
    src = np.repeat(start.ravel() - (np.cumsum(length) - length), length) + run
    dst = np.repeat(np.arange(n_groups) * width - (np.cumsum(count) - count), count) + run
    cand = np.full(n_groups * width, sentinel, dtype=np.int64)
    cand[dst] = src
    return cand.reshape(n_groups, width)


def _grid_batch(grid: VoxelGrid, q, g_ijk, start, stop, crowded, sizes, w: int, k: int,
                want_rel: bool = False):
    """Exact k nearest neighbours of queries from the candidates of their blocks.

    ``q`` (B, 3) local, in runs of one voxel: ``sizes`` (U,) queries per run, ``g_ijk`` (3, U)
    the voxels, ``start``, ``stop`` (U, R) their width-``w`` block ranges, ``crowded`` (U,)
    runs left to the tree.

    Returns
    -------
    done : (n,) intp rows of ``q`` settled here
    nb : (n, k) intp their neighbours as grid rows, ascending
    rel : (3, n, k) float64 the neighbours' coordinates relative to their query (if
        ``want_rel``, else None)
    left : (m,) intp rows left to the k-d tree
    """
    n_pts = grid.n_points
    n_groups = sizes.shape[0]
    inv = np.repeat(np.arange(n_groups), sizes)
    slot = np.arange(q.shape[0]) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    m_max = int(sizes.max())
    count_g = (stop - start).sum(axis=1)
    count = count_g[inv]
    ijk = g_ijk[:, inv]
    rs2 = _safe_radius2(grid, ijk, _scaled(grid, q) - ijk, w)
    width = max(int(count_g.max()), k + 1)
    cand = _candidate_rows(start, stop, count_g, width, n_pts)

    # float32 coordinates relative to each group's voxel centre (numbers of the block's size).
    # Squared distances |c|^2 + |q|^2 - 2 q.c come out of one BLAS product per group: the
    # candidates as rows (x, y, z, |c|^2, 1), the queries as (-2x, -2y, -2z, 1, |q|^2), unused
    # query slots all zero.
    h = grid.cell_m
    ref = grid.lo[:, None] + (g_ijk + 0.5) * h
    c5 = np.empty((n_groups, 5, width), dtype=np.float32)
    for axis in range(3):
        np.subtract(np.take(grid.coords[axis], cand), ref[axis][:, None], out=c5[:, axis],
                    casting="same_kind")
    np.einsum("uaw,uaw->uw", c5[:, :3], c5[:, :3], out=c5[:, 3])
    c5[:, 4] = 1.0
    q32 = (q - ref[:, inv].T).astype(np.float32)
    q_norm2 = np.einsum("ia,ia->i", q32, q32)
    q5 = np.zeros((n_groups * m_max, 5), dtype=np.float32)
    row = inv * m_max + slot  # each query's row of the distance matrix
    q5[row] = np.column_stack([-2.0 * q32, np.ones(q.shape[0], np.float32), q_norm2])
    d2 = np.matmul(q5.reshape(n_groups, m_max, 5), c5)
    np.maximum(d2, 0.0, out=d2)  # rounding can take a tiny distance below zero

    # One sort finds the k nearest and where they are: the low mantissa bits of each distance
    # are replaced by its position in the row (non-negative floats order like their bit
    # patterns), so a row sorts by (truncated distance, position). The truncation enters the
    # bounds below.
    nbits = np.frexp(np.maximum(count_g - 1, 1).astype(np.float64))[1].astype(np.int32)
    low_g = (np.int32(1) << nbits) - 1
    packed = d2.view(np.int32)
    packed &= ~low_g[:, None, None]
    packed |= np.arange(width, dtype=np.int32)
    packed = packed.reshape(n_groups * m_max, width)
    packed.sort(axis=1)
    low = low_g[inv]

    # Bounds on the exact (float64) squared distances of the k-th and (k+1)-th candidates. With
    # |c| + |q| <= s, the float32 rounding of the coordinates and of the expanded square stays
    # below u (2 d s + 7 s^2), u the unit round-off; _F32_ROUNDING (2 d s + 5 s^2) is 4 times
    # as much.
    s_max = np.sqrt(3.0) * (w + 0.5) * h * 1.001 + np.sqrt(q_norm2.astype(np.float64)) * 1.001
    kth, after = packed[row, k - 1], packed[row, k]
    kth_hi = (kth | low).view(np.float32).astype(np.float64)
    after_lo = (after & ~low).view(np.float32).astype(np.float64)

    def err(v):
        return _F32_ROUNDING * (2.0 * np.sqrt(v) * s_max + 5.0 * s_max * s_max)

    kth_up = kth_hi + err(kth_hi)
    inside = (count == n_pts) | (kth_up < rs2 * (1.0 - 1e-12))  # a block of the whole cloud
    # Settled: k candidates, the k-th surely nearer than the (k+1)-th and than any point
    # outside the block. The rest (a k-th neighbour beyond the block's reach, near ties) go to
    # the k-d tree, whose float64 arithmetic decides them.
    sure = (count >= k) & ~crowded[inv] & inside & (after_lo - err(after_lo) > kth_up)
    done = np.flatnonzero(sure)

    # Neighbours in ascending grid row (= row position) order, the fixed order of every sum.
    cols = np.sort(packed[row[done], :k] & low[done, None], axis=1)
    nb = np.take(cand.ravel(), (inv[done] * width)[:, None] + cols)
    rel = None
    if want_rel:
        rel = _relative(grid.coords, nb, q[done])
    return done, nb, rel, np.flatnonzero(~sure)


def _plan(grid: VoxelGrid, groups, w: int, chunk: int, run_all=None):
    """Batches of queries given as ``groups`` (:func:`_query_groups`) for width-``w`` blocks.

    Runs of queries in one voxel are ordered by the (geometric) size class of their block's
    candidate count, then by their length, then by voxel, so that a batch's padded arrays waste
    little; a batch holds whole runs (longer ones are split), at most ``chunk`` queries and at
    most ``_BATCH_ELEMENTS`` query-candidate pairs. ``run_all(fn, jobs)``: runs the block
    look-ups on the thread pool.
    """
    rows, g_ijk, first, sizes = groups
    if np.any(sizes > chunk):  # split long runs into runs of at most ``chunk`` queries
        parts = -(-sizes // chunk)
        part = np.arange(parts.sum()) - np.repeat(np.cumsum(parts) - parts, parts)
        first = np.repeat(first, parts) + part * chunk
        sizes = np.minimum(np.repeat(sizes, parts) - part * chunk, chunk)
        g_ijk = np.repeat(g_ijk, parts, axis=1)
    n_groups = sizes.shape[0]
    if run_all is None or n_groups < 4 * _CHUNK_QUERIES:
        start, stop = _block_ranges(grid, g_ijk, w)
    else:
        cuts = np.linspace(0, n_groups, 9).astype(int)
        parts = run_all(lambda part: _block_ranges(grid, g_ijk[:, part[0] : part[1]], w),
                        list(zip(cuts[:-1], cuts[1:])))
        start = np.concatenate([a for a, _ in parts])
        stop = np.concatenate([b for _, b in parts])
    count = (stop - start).sum(axis=1)
    crowded = count > _MAX_CANDIDATES  # these go to the k-d tree; no candidates kept
    if crowded.any():
        stop[crowded] = start[crowded]
        count[crowded] = 0
    size_class = (np.log2(np.maximum(count, 1)) * 3.0).astype(np.int64)
    order = np.argsort(size_class * (chunk + 1) + sizes, kind="stable")
    if np.any(order[1:] < order[:-1]):
        sizes = sizes[order]
        run = np.arange(rows.shape[0]) - np.repeat(np.cumsum(sizes) - sizes, sizes)
        rows = rows[np.repeat(first[order], sizes) + run]
        g_ijk = g_ijk[:, order]
        start, stop, count, crowded = (v[order] for v in (start, stop, count, crowded))
    ends = np.cumsum(sizes)
    batches = []
    g0 = 0
    while g0 < n_groups:
        # Whole runs while the queries fit ``chunk`` and the padded arrays _BATCH_ELEMENTS.
        base = ends[g0] - sizes[g0]
        g1 = max(int(np.searchsorted(ends, base + chunk, side="right")), g0 + 1)
        padded = np.maximum.accumulate(count[g0:g1]) * np.maximum.accumulate(sizes[g0:g1])
        fits = np.flatnonzero(np.arange(1, g1 - g0 + 1) * padded <= _BATCH_ELEMENTS)
        g1 = g0 + (int(fits[-1]) + 1 if fits.size else 1)
        batches.append((rows[base : ends[g1 - 1]], g_ijk[:, g0:g1], start[g0:g1], stop[g0:g1],
                        crowded[g0:g1], sizes[g0:g1]))
        g0 = g1
    return batches


def _search(index: NeighbourIndex, q: np.ndarray, k: int, n_threads: int, chunk: int, handle,
            groups=None, want_rel: bool = False):
    """Exact k nearest cloud points of every row of ``q`` (local frame, voxel-sorted).

    ``handle(rows, nb, rel)`` receives rows of ``q``, their neighbours as ``(n, k)`` grid rows
    in ascending order and, if ``want_rel``, the neighbours' coordinates relative to their
    query, ``(3, n, k)`` float64 (from several threads at once; the rows never overlap).
    ``groups``: the queries' :func:`_query_groups`, if already known.
    """
    grid = index.grid
    m = q.shape[0]
    pool = ThreadPoolExecutor(n_threads) if n_threads > 1 else None

    def run_all(fn, jobs):
        if pool is not None and len(jobs) > 1:
            return list(pool.map(fn, jobs))
        return [fn(job) for job in jobs]

    # An index made for one call has no tree: build it alongside the grid search (the build
    # releases the GIL), as a few queries nearly always need it.
    tree, builder = index.tree, None
    if tree is None and m:
        def build_tree():
            return cKDTree(index.points_local, leafsize=32, balanced_tree=False,
                           compact_nodes=False)
        if n_threads > 1:
            builder = ThreadPoolExecutor(1)
            tree = builder.submit(build_tree)
    try:
        rest = np.arange(m)
        if grid is not None and m:
            # Blocks one voxel wide each way for the k the grid was sized for; wider for a
            # larger k (planar density: the k-th distance grows as sqrt(k)).
            scale = index.search_radius.get(grid.k, grid.knn_scale_m)
            w = max(1, int(round(scale * np.sqrt(k / grid.k) / grid.cell_m)))
            if groups is None:
                groups = _query_groups(grid, np.arange(m), _cells_of(grid, q))

            def grid_job(item):
                rows, g_ijk, start, stop, crowded, sizes = item
                done, nb, rel, left = _grid_batch(grid, q[rows], g_ijk, start, stop, crowded,
                                                  sizes, w, k, want_rel)
                if done.size:
                    handle(rows[done], nb, rel)
                return rows[left]

            rest = np.concatenate([np.zeros(0, np.intp)]
                                  + run_all(grid_job, _plan(grid, groups, w, chunk, run_all)))
        if rest.size:
            if builder is not None:
                tree = tree.result()
            elif tree is None:
                tree = build_tree()
            rest.sort()  # queries near each other query the tree one after the other
            coords = _coordinates(index)
            rank = None  # the grid row of each tree (points_local) row, if they differ
            if grid is not None and grid.rows is not None:
                rank = np.empty_like(grid.rows)
                rank[grid.rows] = np.arange(grid.rows.shape[0])

            def tree_job(rows):
                _, nb = tree.query(q[rows], k=k)
                nb = nb.reshape(rows.shape[0], k)
                if rank is not None:
                    nb = rank[nb]
                nb = np.sort(nb, axis=1)
                handle(rows, nb, _relative(coords, nb, q[rows]) if want_rel else None)

            run_all(tree_job, [rest[s : s + chunk] for s in range(0, rest.size, chunk)])
    finally:
        if pool is not None:
            pool.shutdown()
        if builder is not None:
            builder.shutdown()  # waits for a build no query needed


def _coordinates(index: NeighbourIndex) -> np.ndarray:
    """(3, >= N) coordinates addressed by the neighbour rows :func:`_search` hands out."""
    if index.grid is not None:
        return index.grid.coords
    return index.columns if index.columns is not None else np.ascontiguousarray(
        index.points_local.T)


def _relative(coords: np.ndarray, nb: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Neighbour coordinates relative to their query, (3, n, k): numbers of the size of the
    neighbourhood, so the one-pass covariance (mean of products minus product of means) does
    not cancel, even for a clump far smaller than a voxel. Every search path computes them
    alike, from the same ascending neighbour rows, so a query's normal is bit-identical
    whichever path found its neighbours."""
    rel = np.take(coords, nb, axis=1)
    rel -= q.T[:, :, None]
    return rel


def _covariance(rel: np.ndarray, k: int, with_means: bool = False):
    """The six covariance entries (xx, xy, xz, yy, yz, zz) of neighbourhoods ``rel`` (3, n, k)
    (:func:`_relative`): mean of products minus product of means; with ``with_means`` also
    the three entries of the neighbours' centroid relative to the query."""
    inv_k = 1.0 / k
    # einsum, not numpy's sum along a short axis (slow), nor a BLAS matrix-vector product
    # (OpenBLAS runs one that size on its own spinning threads).
    means = np.einsum("anj->an", rel) * inv_k
    cov = [np.einsum("ij,ij->i", rel[i], rel[j]) * inv_k - means[i] * means[j]
           for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))]
    return cov + [means[0], means[1], means[2]] if with_means else cov


def _asymmetry(vec, cov, means) -> np.ndarray:
    """How one-sided a neighbourhood is around its query, in the fitted plane (0-1).

    ``|m_t| / sqrt(E |r_t|^2)`` with ``r_t`` the neighbours' offsets from the query projected on
    the plane of normal ``vec`` and ``m_t`` their mean (Cauchy-Schwarz bounds it by 1). About 0
    for a query amid its neighbours (k uniform random points: rms ~ 1 / sqrt(k)),
    0.6 for a query on the straight edge of a half-plane of points, toward 1 for a query
    beyond the points (in a hole): docs/GEOMETRY.md, "Gaps in the point cloud".
    """
    cxx, cxy, cxz, cyy, cyz, czz = cov
    mx, my, mz = means
    nx, ny, nz = vec[:, 0], vec[:, 1], vec[:, 2]
    m_n = mx * nx + my * ny + mz * nz
    c_nn = (cxx * nx * nx + cyy * ny * ny + czz * nz * nz
            + 2.0 * (cxy * nx * ny + cxz * nx * nz + cyz * ny * nz))
    m_t2 = np.maximum(mx * mx + my * my + mz * mz - m_n * m_n, 0.0)
    second = np.maximum(cxx + cyy + czz - c_nn, 0.0) + m_t2  # E |r_t|^2
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(second > 0, np.sqrt(m_t2 / second), np.nan)


def _normals_from_covariance(cov):
    """Normals (oriented up) and surface variation from the six covariance entries."""
    vec, lam = smallest_eigenvector_sym3(*cov)
    vec[vec[:, 2] < 0] *= -1.0
    lam = np.maximum(lam, 0.0)
    total = lam[:, 0] + lam[:, 1] + lam[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        variation = np.where(total > 0, lam[:, 0] / total, np.nan)
    return vec, variation


def _prepare(points, query, k: int, morton_sort: bool, workers: int, chunk_size: int):
    """Shared front end: the index, the column-sorted finite queries and how to undo the sort."""
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    if isinstance(points, NeighbourIndex):
        index = points
    else:
        index = _build_index(points, morton_sort, max(int(k), 1), with_tree=False)
    k = min(int(k), index.n_points)
    finite = None
    if query is None:
        q_local = index.points_local
        caller = index.order  # caller's row of each (sorted) cloud row, None if unsorted
    else:
        qa = np.asarray(query, dtype=np.float64)
        if qa.ndim != 2 or qa.shape[1] != 3:
            raise ValueError(f"query must be (M, 3), got shape {qa.shape}")
        q_local = qa - index.origin
        finite = np.isfinite(q_local).all(axis=1)
        if finite.all():
            finite = None
        else:
            q_local = q_local[finite]
        caller = None
    groups = None
    grid = index.grid
    if grid is not None and q_local.shape[0] > 0:
        if query is None and grid.rows is None:
            groups = _cloud_groups(grid)  # the cloud itself, already in voxel order
        else:
            ijk = _cells_of(grid, q_local)
            key = _sort_key(grid, ijk)
            if np.any(key[1:] < key[:-1]):
                perm = np.argsort(key)
                q_local = q_local[perm]
                ijk = ijk[:, perm]
                caller = perm if caller is None else caller[perm]
            groups = _query_groups(grid, np.arange(q_local.shape[0]), ijk)
    n_threads = (os.cpu_count() or 1) if workers == -1 else max(1, int(workers))
    chunk = min(int(chunk_size), _CHUNK_QUERIES)
    return index, k, q_local, caller, finite, n_threads, chunk, groups


def _destinations(m: int, caller, finite):
    """Output row of each of the ``m`` (sorted, finite) query rows, or None if the same, and
    the number of output rows (non-finite query rows included)."""
    dest = caller
    if finite is not None:
        rows = np.flatnonzero(finite)
        dest = rows if dest is None else rows[dest]
        return dest, finite.shape[0]
    return dest, m


def nearest_neighbours(
    points, query=None, k: int = 30, *, workers: int = -1, chunk_size: int = 32768,
    morton_sort: bool = True,
) -> np.ndarray:
    """The exact ``k`` nearest cloud points of each query (the search behind the normals).

    Parameters
    ----------
    points : PointCloud, (N, 3) array or :class:`NeighbourIndex`
    query : (M, 3) array in the same frame, or None for every cloud point (itself included)
    k : neighbours per query, clamped to the cloud size
    workers, chunk_size, morton_sort : as in :func:`estimate_normals`

    Returns
    -------
    (M, k) intp rows of the cloud in the caller's order, each row ascending (a set: among
    points at exactly the k-th distance, which ones are taken is unspecified); -1 on
    non-finite query rows.
    """
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    index, k, q_local, caller, finite, n_threads, chunk, groups = _prepare(
        points, query, k, morton_sort, workers, chunk_size)
    dest, m_out = _destinations(q_local.shape[0], caller, finite)
    out = np.full((m_out, k), -1, dtype=np.intp)
    grid = index.grid
    # Rows handed out -> points_local rows -> the caller's rows.
    to_cloud = grid.rows if grid is not None else None
    if index.order is not None:
        to_cloud = index.order if to_cloud is None else index.order[to_cloud]

    def handle(rows, nb, rel):
        out[rows if dest is None else dest[rows]] = (
            nb if to_cloud is None else np.sort(to_cloud[nb], axis=1))

    _search(index, q_local, k, n_threads, chunk, handle, groups)
    return out


def estimate_normals(
    points,
    query=None,
    k: int = 30,
    *,
    chunk_size: int = 32768,
    workers: int = -1,
    morton_sort: bool = True,
    return_quality: bool = False,
    return_support: bool = False,
):
    """Unit normals by kNN PCA at the query positions, oriented up (``n.z >= 0``).

    Parameters
    ----------
    points : PointCloud, (N, 3) float64 array, or a :class:`NeighbourIndex` built once
        The cloud the neighbours come from (all of it, whatever the queries).
    query : (M, 3) array or None
        Where normals are wanted (e.g. the swath samples' 3-D positions), same frame as
        ``points``; None means every cloud point, in the cloud's order. Rows with non-finite
        coordinates get NaN normals.
    k : int
        Neighbours per query (clamped to the cloud size), at least 3.
    chunk_size : int
        At most this many queries per batch (and never more than 4096); a batch's arrays stay
        near ``2**20 * 12`` bytes per thread. Results do not depend on it.
    workers : int
        Threads working on batches in parallel (-1: all cores).
    morton_sort : bool
        Sort the cloud by voxel for nearby gathers (results unchanged, returned in the
        caller's order). A prebuilt index keeps the cloud order it was built with.
    return_quality : bool
        Also return the surface variation.
    return_support : bool
        Also return the asymmetry of each neighbourhood (:func:`_asymmetry`: ~0 when the query
        is amid its neighbours, 0.6 on the edge of a half-plane of points, toward 1 in a hole).

    Returns
    -------
    normals : (M, 3) float32
    variation : (M,) float32, only if ``return_quality``; lambda0 / sum of eigenvalues,
        NaN where the neighbourhood is a single repeated point.
    asymmetry : (M,) float32, only if ``return_support`` (after ``variation`` if both).
    """
    if k < 3:
        raise ValueError(f"k must be at least 3, got {k}")
    index, k, q_local, caller, finite, n_threads, chunk, groups = _prepare(
        points, query, k, morton_sort, workers, chunk_size)
    dest, m_out = _destinations(q_local.shape[0], caller, finite)
    fill = np.empty if finite is None else (lambda shape, dtype: np.full(shape, np.nan, dtype))
    normals = fill((m_out, 3), dtype=np.float32)
    variation = fill(m_out, dtype=np.float32)
    asymmetry = fill(m_out, dtype=np.float32) if return_support else None

    # Covariances per batch; eigenvectors in blocks of _SOLVE_ROWS queries (the closed-form
    # solver is some sixty numpy operations, cheaper on long arrays), one buffer per thread.
    buffers, mine, lock = [], threading.local(), threading.Lock()

    def solve(parts):
        at = np.concatenate([rows for rows, _ in parts])
        entries = [np.concatenate([cov[i] for _, cov in parts]) for i in range(len(parts[0][1]))]
        vec, var = _normals_from_covariance(entries[:6])
        normals[at] = vec
        variation[at] = var
        if asymmetry is not None:
            asymmetry[at] = _asymmetry(vec, entries[:6], entries[6:9])
        parts.clear()

    def handle(rows, nb, rel):
        if not hasattr(mine, "parts"):
            mine.parts, mine.rows = [], 0
            with lock:
                buffers.append(mine.parts)
        mine.parts.append((rows if dest is None else dest[rows],
                           _covariance(rel, k, with_means=return_support)))
        mine.rows += rows.shape[0]
        if mine.rows >= _SOLVE_ROWS:
            solve(mine.parts)
            mine.rows = 0

    _search(index, q_local, k, n_threads, chunk, handle, groups, want_rel=True)
    for parts in buffers:
        if parts:
            solve(parts)
    out = (normals,) + ((variation,) if return_quality else ()) + (
        (asymmetry,) if return_support else ())
    return out if len(out) > 1 else normals
