# SPDX-License-Identifier: GPL-3.0-or-later
"""Surface normals of a point cloud by k-nearest-neighbour PCA, computed only where asked.

The normal at a query position is the eigenvector of the smallest eigenvalue of the covariance
of its ``k`` nearest cloud points (Hoppe et al. 1992), oriented up (``n.z >= 0``). The quality
figure is the *surface variation* ``lambda0 / (lambda0 + lambda1 + lambda2)`` (Pauly et al. 2002):
0 for a perfect plane, 1/3 for an isotropic blob.

Speed comes from one scipy ``cKDTree`` over the Morton (Z-order) sorted cloud with a bounded
(but exact) k-NN search; queries sorted in the same order so consecutive queries touch the same
tree nodes and memory; chunks of queries on a thread pool (all cores); the covariance from six
vectorised float64 product sums per chunk; and a closed-form symmetric 3x3 eigen-solver
(:func:`smallest_eigenvector_sym3`, checked against ``numpy.linalg.eigh`` in the tests).
Results are returned in the caller's order. Figures: docs/GEOMETRY.md.

Frames: a :class:`~spectral_brdf.core.io.pointcloud.PointCloud` is used in *world*
coordinates (``xyz + origin``) so that it shares the swaths' map frame; a plain ``(N, 3)``
array is used as given. ``query`` must be in the same frame. Internally every coordinate is
taken relative to a local origin in float64, so map coordinates of ~6e5 / 4.5e6 m lose nothing.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .errors import InputError

__all__ = [
    "NeighbourIndex",
    "build_neighbour_index",
    "estimate_normals",
    "morton_order",
    "smallest_eigenvector_sym3",
    "world_points",
]

_MORTON_BITS = 21  # 3 x 21 bits fit one uint64 code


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
        lo = xyz.min(axis=0)
        size = float((xyz.max(axis=0) - lo).max())
    codes = _morton_codes(xyz, np.asarray(lo, dtype=np.float64), float(size))
    return np.argsort(codes, kind="stable")


@dataclass(frozen=True, eq=False)
class NeighbourIndex:
    """A k-d tree over a cloud, reusable across many :func:`estimate_normals` calls.

    Attributes
    ----------
    origin : (3,) float64, the local origin subtracted from every coordinate
    points_local : (N, 3) float64, Morton-sorted cloud relative to ``origin``
    tree : scipy.spatial.cKDTree over ``points_local``
    grid_lo, grid_size : the Morton grid (local frame), reused to sort queries
    order : (N,) intp or None, the caller's index of each sorted row (None: not sorted)
    columns : (3, N) float64, ``points_local`` transposed (contiguous x, y, z for gathers)
    path : the cloud's file, for error messages, or None
    search_radius : dict, k -> k-NN search bound, filled on first use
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

    @property
    def n_points(self) -> int:
        return int(self.points_local.shape[0])


def build_neighbour_index(
    points, *, morton_sort: bool = True, leafsize: int = 16
) -> NeighbourIndex:
    """Build the k-d tree once for a cloud (``PointCloud`` or ``(N, 3)`` array).

    Parameters
    ----------
    points : PointCloud or (N, 3) array
    morton_sort : sort the cloud along a Z-order curve first (faster queries and gathers)
    leafsize : cKDTree leaf size

    Raises
    ------
    InputError
        If the cloud has fewer than 3 points or non-finite coordinates.
    """
    xyz, path = world_points(points)
    if xyz.shape[0] < 3:
        raise InputError(path, f"point cloud has {xyz.shape[0]} points; normals need at least 3")
    lo = xyz.min(axis=0)
    hi = xyz.max(axis=0)
    # Local origin: the bounding-box centre, so local coordinates are as small as they can be.
    origin = np.floor((lo + hi) / 2.0)
    local = xyz - origin
    grid_lo = lo - origin
    grid_size = float((hi - lo).max())
    order = None
    if morton_sort:
        order = morton_order(local, grid_lo, grid_size)
        local = np.ascontiguousarray(local[order])
    tree = cKDTree(local, leafsize=leafsize, balanced_tree=False, compact_nodes=False)
    columns = np.ascontiguousarray(local.T)
    return NeighbourIndex(origin, local, tree, grid_lo, grid_size, order, columns, path)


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
    scale = np.max(np.abs(np.stack(a)), axis=0)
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


def _search_radius(index: NeighbourIndex, k: int) -> float:
    """A k-NN search bound that holds for nearly every cloud point (from a fixed sample).

    A bounded search prunes the tree sooner; queries with fewer than ``k`` points inside it are
    searched again unbounded, so the neighbours are exactly the k nearest either way.
    """
    if k not in index.search_radius:
        step = max(1, index.n_points // 2000)
        dist, _ = index.tree.query(index.points_local[::step], k=k)
        index.search_radius[k] = float(1.5 * np.percentile(dist[:, -1], 95))
    return index.search_radius[k]


def _knn(index: NeighbourIndex, q_local: np.ndarray, k: int, bound: float) -> np.ndarray:
    _, idx = index.tree.query(q_local, k=k, distance_upper_bound=bound)
    short = idx[:, -1] == index.n_points
    if np.any(short):
        _, idx[short] = index.tree.query(q_local[short], k=k)
    return idx


def _normals_chunk(index: NeighbourIndex, q_local: np.ndarray, k: int, bound: float):
    idx = _knn(index, q_local, k, bound)
    # Coordinates relative to each query point: neighbourhood-sized numbers, so the one-pass
    # covariance (mean of products minus product of means) does not cancel catastrophically.
    cols = []
    for axis in range(3):
        c = np.take(index.columns[axis], idx)
        c -= q_local[:, axis : axis + 1]
        cols.append(c)
    x, y, z = cols
    inv_k = 1.0 / k
    mx, my, mz = (c.sum(axis=1) * inv_k for c in cols)

    def cov(u, v, mu, mv):
        return np.einsum("ij,ij->i", u, v) * inv_k - mu * mv

    vec, lam = smallest_eigenvector_sym3(
        cov(x, x, mx, mx), cov(x, y, mx, my), cov(x, z, mx, mz),
        cov(y, y, my, my), cov(y, z, my, mz), cov(z, z, mz, mz),
    )
    vec[vec[:, 2] < 0] *= -1.0
    lam = np.maximum(lam, 0.0)
    total = lam.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        variation = np.where(total > 0, lam[:, 0] / total, np.nan)
    return vec, variation


def estimate_normals(
    points,
    query=None,
    k: int = 30,
    *,
    chunk_size: int = 32768,
    workers: int = -1,
    morton_sort: bool = True,
    return_quality: bool = False,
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
        Queries processed at once per thread; memory stays near
        ``threads * chunk_size * k * 40`` bytes. Results do not depend on it.
    workers : int
        Threads working on chunks in parallel (-1: all cores).
    morton_sort : bool
        Sort cloud and queries along a Z-order curve for cache locality (results unchanged,
        returned in the caller's order). A prebuilt index keeps the cloud order it was built
        with; the queries are still sorted.
    return_quality : bool
        Also return the surface variation.

    Returns
    -------
    normals : (M, 3) float32
    variation : (M,) float32, only if ``return_quality``; lambda0 / sum of eigenvalues,
        NaN where the neighbourhood is a single repeated point.
    """
    if k < 3:
        raise ValueError(f"k must be at least 3, got {k}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    index = points if isinstance(points, NeighbourIndex) else build_neighbour_index(
        points, morton_sort=morton_sort
    )
    k = min(int(k), index.n_points)
    if query is None:
        # The cloud itself, already in Morton order: undo the sort at the end.
        q_local = index.points_local
        inverse = index.order
        finite = None
    else:
        qa = np.asarray(query, dtype=np.float64)
        if qa.ndim != 2 or qa.shape[1] != 3:
            raise ValueError(f"query must be (M, 3), got shape {qa.shape}")
        q_local = qa - index.origin
        finite = np.isfinite(q_local).all(axis=1)
        if not finite.all():
            q_local = q_local[finite]
        inverse = None
        if morton_sort and q_local.shape[0] > 1:
            inverse = morton_order(q_local, index.grid_lo, index.grid_size)
            q_local = q_local[inverse]

    m = q_local.shape[0]
    normals = np.empty((m, 3), dtype=np.float32)
    variation = np.empty(m, dtype=np.float32)
    bound = _search_radius(index, k)

    def run(start):
        stop = min(start + chunk_size, m)
        vec, var = _normals_chunk(index, q_local[start:stop], k, bound)
        normals[start:stop] = vec
        variation[start:stop] = var

    starts = range(0, m, chunk_size)
    n_threads = (os.cpu_count() or 1) if workers == -1 else max(1, int(workers))
    if n_threads == 1 or len(starts) <= 1:
        for start in starts:
            run(start)
    else:
        # Chunks in parallel threads: the tree queries and numpy's loops release the GIL.
        with ThreadPoolExecutor(min(n_threads, len(starts))) as pool:
            list(pool.map(run, starts))

    if inverse is not None:
        # `inverse` holds, for each sorted row, its position in the caller's order.
        out_n = np.empty_like(normals)
        out_v = np.empty_like(variation)
        out_n[inverse] = normals
        out_v[inverse] = variation
        normals, variation = out_n, out_v
    if finite is not None and not finite.all():
        full_n = np.full((finite.shape[0], 3), np.nan, dtype=np.float32)
        full_v = np.full(finite.shape[0], np.nan, dtype=np.float32)
        full_n[finite] = normals
        full_v[finite] = variation
        normals, variation = full_n, full_v
    return (normals, variation) if return_quality else normals
