# SPDX-License-Identifier: GPL-3.0-or-later
"""Normals once per DSM cell from moment images, shared by every sample that falls there.

The per-sample normal (:func:`.normals.estimate_normals` + :func:`.geometry.refine_normals`)
costs a kNN search per sample; here every DSM cell gets its normal in O(cells) numpy, and a
sample takes the values of the cell it falls in (:func:`.dsm.cell_of`):

1. **Top-surface points.** The cloud points a nadir sensor sees: those within
   ``top_tolerance_m`` below the DSM ("max") height of their cell.
2. **Moment images.** Per cell the sums of 1, x, y, z, xx, xy, xz, yy, yz, zz of those points
   (``numpy.bincount``), the coordinates relative to the cell's own centre and DSM height
   (small numbers, stored per point in float32).
3. **Windows.** Box sums by summed-area tables (``cumsum``) over a square window whose area
   matches the kNN disc, ``pi R^2`` with ``R = rules.knn_radius_m`` (so it holds ``k`` points
   on average): a ``(2a + 1)^2``-cell box plus the ring to ``(2a + 3)^2`` at a fractional
   weight. Tiles of at most 256 x 256 cells, the moments moved to the tile's own frame first,
   so the tables' sums stay small and nothing cancels.
4. **PCA.** Covariance ``E[p p^T] - E[p] E[p]^T`` of the window, the smallest eigenvector by
   :func:`.normals.smallest_eigenvector_sym3`, oriented up; surface variation from the
   eigenvalues; asymmetry (:func:`.normals._asymmetry`) from the window centroid's offset to
   the cell centre at its DSM height, the query of the kNN path.
5. **The kNN path where a box is no kNN neighbourhood**: windows with fewer than
   ``min_points`` (``k / 2``) points (the cloud's edge, hole rims), rougher than
   ``rules.refine_trigger`` (edges, ridges, kerbs, vegetation: what the per-sample path would
   refine), tilted more than 60 deg, or spanning more DSM height than a 60-degree plane across
   their diagonal (a window over a wall holds two parallel layers, a near-vertical "plane" of
   low variation that a 3-D kNN never sees). Those cells get the exact path
   (:func:`.normals.estimate_normals` + :func:`.geometry.refine_normals`) at the cell centre
   and its DSM height, lazily: :meth:`CellNormals.lookup` computes a cell the first time a
   sample needs it and keeps it.

``box_refine=True`` first tries the two windows shifted by ``rules.shift_m`` along the tilt
(bilinear interpolation of the box sums: the window moved by a fraction of a cell), accepted
by the rules of :func:`.geometry.refine_normals` (:func:`.geometry.choose_shifted`); measured
to disagree with the kNN refinement more often, so off by default. docs/GEOMETRY.md, "Normals
per DSM cell", has the figures and the difference to the per-sample path.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from . import dsm, geometry, normals

__all__ = ["CellNormals", "cell_normals", "window_weights"]

_POINT_CHUNK = 1 << 20  # points binned at a time
_TILE = 256  # cells per tile side (summed-area tables over at most this plus the halo)
_STRIP_BYTES = 16 << 20  # the moment images of one strip of DSM rows
_MAX_SLOPE_DEG = 60.0  # windows tilted more, or spanning more DSM height than such a plane
_MIN_NZ = math.cos(math.radians(_MAX_SLOPE_DEG))  # (steps, walls), go to the kNN path


class CellNormals:
    """Normal, surface variation, asymmetry and refinement flag of every DSM cell.

    The moment-image cells are filled by :func:`cell_normals`; the cells it leaves to the kNN
    path (``pending``) are computed when a sample first looks them up (:meth:`lookup`) and
    kept, so a cell is computed once whichever swath or flight asks, and cells no sample
    reaches (height steps, shadows, outside the swaths) cost nothing.

    Attributes
    ----------
    normals_xy : (rows, cols, 2) float32, the normals' x and y (oriented up: ``z = sqrt(1 -
        x^2 - y^2)``, :attr:`normals`); NaN where the DSM is NaN or the cell is pending
    variation : (rows, cols) float32, ``lambda0 / (lambda0 + lambda1 + lambda2)``
    asymmetry : (rows, cols) float16, as :func:`.normals.estimate_normals`' ``return_support``
        (half precision: 16 bytes a cell in all, 2.4e-4 at the 0.5 bound)
    refined : (rows, cols) bool, the normal comes from a shifted neighbourhood
    pending : (rows, cols) bool, left to the kNN path and not computed yet
    knn_cells : cells computed by the kNN path so far
    pending_reasons : dict, why cells were left to the kNN path (each counted once, in this
        order): ``span`` (the window spans more DSM height than a 60-degree plane),
        ``few_points``, ``rough`` (variation above ``refine_trigger``), ``steep`` (tilt > 60 deg)
    window : (inner half-width a in cells, ring weight t), :func:`window_weights`
    """

    def __init__(self, normals_, variation, asymmetry, refined, pending, window, knn):
        self.normals_xy, self.variation, self.asymmetry = normals_, variation, asymmetry
        self.refined, self.pending, self.window = refined, pending, window
        self.knn_cells = 0
        self.pending_reasons: dict = {}
        self._knn = knn  # (points, index, dsm_grid, dsm_transform, rules, refine, workers)

    def lookup(self, rows, cols):
        """The values of cells ``(rows, cols)`` (:func:`.dsm.cell_of`), computing the pending
        ones among them: ``(normals (N, 3) float64, variation (N,) float64, asymmetry (N,)
        float64, refined (N,) bool)``."""
        rows = np.asarray(rows, dtype=np.int64)
        cols = np.asarray(cols, dtype=np.int64)
        todo = self.pending[rows, cols]
        if todo.any():
            shape = self.pending.shape
            self._fill(*np.divmod(np.unique(rows[todo] * shape[1] + cols[todo]), shape[1]))
        return (_unit(self.normals_xy[rows, cols]),
                self.variation[rows, cols].astype(np.float64),
                self.asymmetry[rows, cols].astype(np.float64), self.refined[rows, cols])

    def fill_all(self) -> None:
        """Compute every pending cell now."""
        self._fill(*np.nonzero(self.pending))

    def _fill(self, rr, cc) -> None:
        """The exact kNN path (estimate_normals + refine_normals) at the centres of cells
        ``(rr, cc)``, at their DSM height."""
        if rr.size == 0:
            return
        pts, index, grid, tr, rules, refine, workers = self._knn
        if index is None:
            index = normals.build_neighbour_index(pts, k=rules.knn)
            self._knn = (pts, index, grid, tr, rules, refine, workers)
        pos = np.column_stack([tr.x0 + (cc + 0.5) * tr.dx_col, tr.y0 + (rr + 0.5) * tr.dy_row,
                               grid[rr, cc].astype(np.float64)])
        n0, sv0, as0 = normals.estimate_normals(index, pos, k=rules.knn, workers=workers,
                                                return_quality=True, return_support=True)
        if refine:
            n1, sv1, ref1 = geometry.refine_normals(index, grid, tr, pos, n0, sv0, rules)
        else:
            n1, sv1, ref1 = n0, sv0, np.zeros(rr.size, bool)
        self.normals_xy[rr, cc] = n1[:, :2]
        self.variation[rr, cc] = sv1
        self.asymmetry[rr, cc] = as0
        self.refined[rr, cc] = ref1
        self.pending[rr, cc] = False
        self.knn_cells += int(rr.size)

    @property
    def normals(self) -> np.ndarray:
        """(rows, cols, 3) float64 unit normals (a new array)."""
        return _unit(self.normals_xy)

    @property
    def nbytes(self) -> int:
        return int(self.normals_xy.nbytes + self.variation.nbytes + self.asymmetry.nbytes
                   + self.refined.nbytes + self.pending.nbytes)


def _unit(xy: np.ndarray) -> np.ndarray:
    """Upward unit normals from their x, y (..., 2) float32."""
    x = xy[..., 0].astype(np.float64)
    y = xy[..., 1].astype(np.float64)
    return np.stack([x, y, np.sqrt(np.maximum(1.0 - x * x - y * y, 0.0))], axis=-1)


def window_weights(radius_m: float, cell_m: float) -> tuple[int, float]:
    """``(a, t)``: a ``(2a + 1)^2`` box plus the ring to ``(2a + 3)^2`` at weight ``t`` in
    (0, 1] has the area of a disc of ``radius_m`` (in cells: ``pi (R / cell)^2``)."""
    target = math.pi * (float(radius_m) / float(cell_m)) ** 2
    a = max(0, int(math.floor((math.sqrt(target) - 1.0) / 2.0)))
    inner, outer = (2 * a + 1) ** 2, (2 * a + 3) ** 2
    t = (target - inner) / (outer - inner)
    if t <= 0.0:  # the window is at most one cell
        return a, 0.0
    return a, float(min(t, 1.0))


def _box(table, a, h_out, w_out, off):
    """Box sums of half-width ``a`` centred on rows/cols ``off .. off + h_out/w_out`` of the
    array whose summed-area table (zero first row and column) is ``table`` (..., H+1, W+1)."""
    r0, r1 = off - a, off + a + 1
    return (table[..., r1:r1 + h_out, r1:r1 + w_out] - table[..., r0:r0 + h_out, r1:r1 + w_out]
            - table[..., r1:r1 + h_out, r0:r0 + w_out] + table[..., r0:r0 + h_out, r0:r0 + w_out])


def _pca(m):
    """Normals, variation, covariance, centroid and count of window moments ``m`` (10, ...)
    (sums of 1, x, y, z, xx, xy, xz, yy, yz, zz), flattened."""
    s1 = m[0].ravel()
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.where(s1 > 0, 1.0 / s1, np.nan)
    mx, my, mz = (m[i].ravel() * inv for i in (1, 2, 3))
    cov = [m[4].ravel() * inv - mx * mx, m[5].ravel() * inv - mx * my,
           m[6].ravel() * inv - mx * mz, m[7].ravel() * inv - my * my,
           m[8].ravel() * inv - my * mz, m[9].ravel() * inv - mz * mz]
    bad = ~(s1 > 0)
    cov = [np.where(bad, 0.0, c) for c in cov]
    vec, sv = normals._normals_from_covariance(cov)
    vec[bad] = np.nan
    sv[bad] = np.nan
    return vec, sv, cov, (mx, my, mz), s1


def _to_frame(local, xc, yc, dz):
    """Cell-local moment sums (10, H, W) to the tile frame: each cell's points moved by its
    centre ``(xc, yc)`` (W,), (H,) and height ``dz`` (H, W) (the moment sums of ``p + o``)."""
    s1, sx, sy, sz, sxx, sxy, sxz, syy, syz, szz = local
    a = xc[None, :]
    b = yc[:, None]
    d = dz
    return np.stack([
        s1, sx + a * s1, sy + b * s1, sz + d * s1,
        sxx + 2 * a * sx + a * a * s1,
        sxy + a * sy + b * sx + a * b * s1,
        sxz + a * sz + d * sx + a * d * s1,
        syy + 2 * b * sy + b * b * s1,
        syz + b * sz + d * sy + b * d * s1,
        szz + 2 * d * sz + d * d * s1])


def cell_normals(points, dsm_grid, dsm_transform, rules: geometry.GeometryRules, index=None,
                 *, refine: bool = True, top_tolerance_m: float | None = None,
                 min_points: int | None = None, box_refine: bool = False,
                 workers: int = -1) -> CellNormals:
    """Normals of every DSM cell by moment images (module docstring).

    Parameters
    ----------
    points : (N, 3) float64 cloud in the DSM's frame (the pipeline's local frame)
    dsm_grid, dsm_transform : the "max" DSM (:func:`.dsm.rasterize_dsm`), north-up
    rules : GeometryRules of the cloud (``knn``, ``knn_radius_m``, the refinement rules)
    index : the cloud's :class:`.normals.NeighbourIndex`, for the cells with too few points
        (built when None and needed)
    refine : apply the edge refinement (PipelineOptions.refine_normals)
    top_tolerance_m : a point counts if at most this far below its cell's DSM height;
        None: ``rules.knn_radius_m`` plus one cell
    min_points : fewer top-surface points in a window send its cell to the kNN path;
        None: ``k / 2``
    box_refine : refine rough windows by shifted windows of the moment images first (the
        kNN path only for those none fixes); off by default: it disagrees with the kNN
        refinement more often (docs/GEOMETRY.md, "Normals per DSM cell")
    workers : threads of the kNN path

    Returns
    -------
    CellNormals, the kNN-path cells pending (computed by :meth:`CellNormals.lookup`)
    """
    grid = np.asarray(dsm_grid)
    rows, cols = grid.shape
    tr = dsm_transform
    if not tr.is_north_up:
        raise ValueError("cell_normals needs a north-up DSM")
    cw, ch = float(tr.dx_col), float(-tr.dy_row)  # cell width, height (> 0)
    cell = min(cw, ch)
    a, t = window_weights(rules.knn_radius_m, cell)
    w = a + 1
    shift_cells = int(math.ceil(rules.shift_m / cell)) if refine else 0
    halo = w + shift_cells + 2
    tol = float(top_tolerance_m) if top_tolerance_m is not None else rules.knn_radius_m + cell
    min_pts = float(min_points) if min_points is not None else rules.knn / 2.0

    # 1. top-surface points, cell-local float32 offsets, sorted by cell (row-major)
    pts = np.asarray(points)
    idt = np.int32 if rows * cols < 2**31 else np.int64
    sels, keys = [], []
    for p0 in range(0, pts.shape[0], _POINT_CHUNK):  # a few MB of temporaries at a time
        p = pts[p0:p0 + _POINT_CHUNK]
        c = np.floor((p[:, 0] - tr.x0) / cw)
        r = np.floor((tr.y0 - p[:, 1]) / ch)
        inside = (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
        lin = (r * cols + c)[inside].astype(idt)
        idx = np.flatnonzero(inside)
        with np.errstate(invalid="ignore"):
            top_ok = p[idx, 2] >= grid.ravel()[lin] - tol
        sels.append((idx[top_ok] + p0).astype(np.int32 if pts.shape[0] < 2**31 else np.int64))
        keys.append(lin[top_ok])
    sel = np.concatenate(sels)
    lin = np.concatenate(keys)
    del sels, keys
    order = np.argsort(lin, kind="stable")
    sel = sel[order]
    key = lin[order]
    del lin, order
    top = grid.ravel()[key]  # float32, the DSM height of each point's cell
    off = np.empty((3, sel.size), dtype=np.float32)
    kc = (key % cols).astype(np.float64)
    off[0] = pts[sel, 0] - (tr.x0 + (kc + 0.5) * cw)
    kc[:] = key // cols
    off[1] = pts[sel, 1] - (tr.y0 - (kc + 0.5) * ch)
    del kc
    off[2] = pts[sel, 2] - top
    del top, sel

    out_n = np.full((rows, cols, 2), np.nan, dtype=np.float32)
    out_sv = np.full((rows, cols), np.nan, dtype=np.float32)
    out_as = np.full((rows, cols), np.nan, dtype=np.float16)
    out_ref = np.zeros((rows, cols), dtype=bool)
    span_m = (2 * w + 1) * math.hypot(cw, ch) * math.tan(math.radians(_MAX_SLOPE_DEG))
    sparse = np.zeros((rows, cols), dtype=bool)
    reasons = {"span": 0, "few_points": 0, "rough": 0, "steep": 0}
    wpad = cols + 2 * halo
    strip = int(min(_TILE, max(8, _STRIP_BYTES // (80 * wpad) - 2 * halo)))
    for r0 in range(0, rows, strip):
        r1 = min(rows, r0 + strip)
        e0, e1 = max(0, r0 - halo), min(rows, r1 + halo)
        i0, i1 = np.searchsorted(key, [e0 * cols, e1 * cols])
        k_loc = key[i0:i1] - e0 * cols
        n_cells = (e1 - e0) * cols
        o = off[:, i0:i1].astype(np.float64)
        prods = (None, o[0], o[1], o[2], o[0] * o[0], o[0] * o[1], o[0] * o[2], o[1] * o[1],
                 o[1] * o[2], o[2] * o[2])
        local = np.zeros((10, r1 - r0 + 2 * halo, wpad))
        pr = halo - (r0 - e0)  # padded row of DSM row e0
        for i, wgt in enumerate(prods):
            local[i, pr:pr + e1 - e0, halo:halo + cols] = np.bincount(
                k_loc, weights=wgt, minlength=n_cells).reshape(e1 - e0, cols)
        del o, prods, k_loc
        zs = np.full((r1 - r0 + 2 * halo, wpad), np.nan)
        zs[pr:pr + e1 - e0, halo:halo + cols] = grid[e0:e1]
        # windows spanning more DSM height than a plane of _MAX_SLOPE_DEG across their
        # diagonal (a wall, a step of metres): the kNN path
        core = zs[halo - w:halo + (r1 - r0) + w, halo - w:halo + cols + w]
        nan = np.isnan(core)
        hi = ndimage.maximum_filter(np.where(nan, -np.inf, core), size=2 * w + 1)
        lo = ndimage.minimum_filter(np.where(nan, np.inf, core), size=2 * w + 1)
        with np.errstate(invalid="ignore"):
            sparse[r0:r1] = ((hi - lo) > span_m)[w:w + r1 - r0, w:w + cols]
        del core, nan, hi, lo
        for c0 in range(0, cols, _TILE):
            c1 = min(cols, c0 + _TILE)
            _tile(local[:, :, c0:c1 + 2 * halo], zs[:, c0:c1 + 2 * halo], (r0, r1, c0, c1),
                  halo, a, t, cw, ch, rules, refine and box_refine, grid, tr, min_pts,
                  out_n, out_sv, out_as, out_ref, sparse, reasons)
        del local, zs

    # cells with too few points, rough or steep windows: the exact kNN path at the cell
    # centre, when a sample first needs them (CellNormals.lookup)
    sparse &= np.isfinite(grid)
    out_n[sparse] = np.nan
    out_sv[sparse] = np.nan
    out_as[sparse] = np.nan
    out_ref[sparse] = False
    out = CellNormals(out_n, out_sv, out_as, out_ref, sparse, (a, t),
                      (pts, index, grid, tr, rules, refine, workers))
    out.pending_reasons = reasons
    return out


def _tile(local, zs, core, halo, a, t, cw, ch, rules, refine, grid, tr, min_pts,
          out_n, out_sv, out_as, out_ref, sparse, reasons):
    """One tile: ``local`` (10, H, W) cell-local moments and ``zs`` (H, W) DSM heights of the
    tile and its halo (zeros / NaN beyond the raster); results into the ``out_*`` rasters."""
    r0, r1, c0, c1 = core
    hh, ww = zs.shape
    finite = np.isfinite(zs)
    zref = float(np.nanmean(zs)) if finite.any() else 0.0
    xc = (np.arange(ww) + 0.5) * cw
    yc = -(np.arange(hh) + 0.5) * ch
    dz = np.where(finite, zs - zref, 0.0)
    mom = _to_frame(local, xc, yc, dz)
    table = np.zeros((10, hh + 1, ww + 1))
    np.cumsum(mom, axis=1, out=table[:, 1:, 1:])
    np.cumsum(table[:, 1:, 1:], axis=2, out=table[:, 1:, 1:])
    del mom
    w = a + 1
    # box sums centred on padded rows/cols w .. H - w (everything the refinement may read)
    bh, bw = hh - 2 * w, ww - 2 * w
    box = _box(table, a, bh, bw, w)
    if t > 0.0:
        box *= 1.0 - t
        box += t * _box(table, w, bh, bw, w)
    del table
    # the core cells: padded rows halo .. halo + (r1 - r0) -> box rows halo - w ..
    nr, nc = r1 - r0, c1 - c0
    b0 = halo - w
    core_m = box[:, b0:b0 + nr, b0:b0 + nc]
    vec, sv, cov, means, count = _pca(core_m)
    zc = zs[halo:halo + nr, halo:halo + nc].ravel()
    xq = np.broadcast_to(xc[halo:halo + nc][None, :], (nr, nc)).ravel()
    yq = np.broadcast_to(yc[halo:halo + nr][:, None], (nr, nc)).ravel()
    rel = (means[0] - xq, means[1] - yq, means[2] - (zc - zref))
    asym = normals._asymmetry(vec, cov, rel)
    nan = ~np.isfinite(zc)
    few = ~(count >= min_pts)
    vec[nan] = np.nan
    sv[nan] = np.nan
    asym[nan] = np.nan
    refined = np.zeros(nr * nc, dtype=bool)
    if refine:
        tilt = np.hypot(vec[:, 0], vec[:, 1])
        todo = np.flatnonzero(np.isfinite(sv) & (sv > rules.refine_trigger) & (tilt > 1e-6)
                              & ~few)
        if todo.size:
            direction = vec[todo, :2] / tilt[todo, None]
            offsets = np.concatenate([direction, -direction]) * rules.shift_m  # (2m, 2) map
            ti, tj = np.divmod(todo, nc)
            # fractional box indices of the shifted windows (rows grow southward)
            fi = np.concatenate([ti, ti]) + b0 - offsets[:, 1] / ch
            fj = np.concatenate([tj, tj]) + b0 + offsets[:, 0] / cw
            i0 = np.clip(np.floor(fi).astype(np.int64), 0, bh - 2)
            j0 = np.clip(np.floor(fj).astype(np.int64), 0, bw - 2)
            u, v = fi - i0, fj - j0
            shifted = ((1 - u) * (1 - v) * box[:, i0, j0] + (1 - u) * v * box[:, i0, j0 + 1]
                       + u * (1 - v) * box[:, i0 + 1, j0] + u * v * box[:, i0 + 1, j0 + 1])
            cand, cand_sv, _, _, cand_count = _pca(shifted)
            cand_sv[~(cand_count >= min_pts)] = np.nan
            gr, gc = ti + r0, tj + c0
            x_map = tr.x0 + (gc + 0.5) * cw
            y_map = tr.y0 - (gr + 0.5) * ch
            xy = np.column_stack([np.concatenate([x_map, x_map]),
                                  np.concatenate([y_map, y_map])]) + offsets
            z = dsm.sample_heights(grid, xy, tr)
            z0 = np.concatenate([zc[todo], zc[todo]]).astype(np.float64)
            use, rows = geometry.choose_shifted(z0, offsets, z, cand, cand_sv,
                                                np.concatenate([sv[todo], sv[todo]]), rules,
                                                min(cw, ch))
            vec[todo[use]] = cand[rows]
            sv[todo[use]] = cand_sv[rows]
            refined[todo[use]] = True
    out_n[r0:r1, c0:c1] = vec.reshape(nr, nc, 3)[..., :2]
    out_sv[r0:r1, c0:c1] = sv.reshape(nr, nc)
    out_as[r0:r1, c0:c1] = asym.reshape(nr, nc)
    out_ref[r0:r1, c0:c1] = refined.reshape(nr, nc)
    # rough windows (edges, steps, vegetation) that no shifted window fixed: the kNN path
    # A window over a step of a few metres holds two parallel layers: a near-vertical "plane"
    # of low variation that a 3-D kNN (which never reaches the other layer) does not see.
    rough = ~refined & ~(sv <= rules.refine_trigger)
    steep = ~(vec[:, 2] >= _MIN_NZ)
    spans = sparse[r0:r1, c0:c1].ravel()
    finite = np.isfinite(zc)
    for name, m in (("span", spans), ("few_points", few & ~spans),
                    ("rough", rough & ~few & ~spans), ("steep", steep & ~rough & ~few & ~spans)):
        reasons[name] += int(np.count_nonzero(m & finite))
    sparse[r0:r1, c0:c1] |= (few | rough | steep).reshape(nr, nc)
