# SPDX-License-Identifier: GPL-3.0-or-later
"""Gaps in the point cloud (core/gaps.py, docs/GEOMETRY.md "Gaps in the point cloud").

The tiny synthetic survey is run twice: as generated, and with the cloud's points removed
from three rectangles (a 4 x 3 m and a 12 x 6 m hole on the flat artificial grass, a 4 x 3 m
hole across the ridge of the red tile roof). Samples inside a hole must be rejected as
``no_point_cloud``; samples 1 m outside its edge must be used as often as without the hole.
"""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest
import tomli_w

from spectral_brdf.core import dsm, gaps, normals, pipeline
from spectral_brdf.core.io.georef import Affine
from spectral_brdf.core.shadows import shadow_raster
from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io.cube import open_cube
from spectral_brdf.core.io.pointcloud import PointCloud, read_point_cloud, write_las
from spectral_brdf.core.io.survey import load_survey

# (name, xmin, ymin, xmax, ymax) in map coordinates (UTM 29N) of the tiny survey
HOLES = (
    ("grass 4x3", 601241.0, 4571412.0, 601245.0, 4571415.0),
    ("grass 12x6", 601251.0, 4571403.0, 601263.0, 4571409.0),
    ("roof 4x3", 601210.0, 4571402.8, 601214.0, 4571405.8),
)


class Used:
    """The (row, col) of the samples each swath bins (``sample_hook``)."""

    def __init__(self):
        self.rc: dict[str, list] = {}

    def __call__(self, swath, samples):
        self.rc.setdefault(swath, []).append(np.column_stack([samples["row"], samples["col"]]))

    def mask(self, swath, shape) -> np.ndarray:
        out = np.zeros(shape, dtype=bool)
        rc = np.concatenate(self.rc[swath])
        out[rc[:, 0], rc[:, 1]] = True
        return out


def _absolute_survey(src, dst, edit):
    doc = tomllib.loads((src / "survey.toml").read_text(encoding="utf-8"))
    doc["point_cloud"]["path"] = str((src / doc["point_cloud"]["path"]).resolve())
    for flight in doc["flight"]:
        for swath in flight["swath"]:
            swath["path"] = str((src / swath["path"]).resolve())
    for m in doc["material"]:
        m["reference"]["library"] = str((src / m["reference"]["library"]).resolve())
    doc["truth"]["path"] = str((src / doc["truth"]["path"]).resolve())
    edit(doc)
    dst.mkdir(parents=True, exist_ok=True)
    (dst / "survey.toml").write_text(tomli_w.dumps(doc), encoding="utf-8")
    return dst / "survey.toml"


@pytest.fixture(scope="module")
def tiny_src(tiny):
    """The session's tiny demo survey (tests/conftest.py); read only here."""
    return tiny


@pytest.fixture(scope="module")
def runs(tiny_src, tmp_path_factory):
    base = tmp_path_factory.mktemp("gaps")
    src = tiny_src
    cloud = read_point_cloud(src / "cloud.laz")
    xy = cloud.xyz[:, :2] + cloud.origin[:2]
    keep = np.ones(cloud.count, dtype=bool)
    for _, x0, y0, x1, y1 in HOLES:
        keep &= ~((xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1))
    holed = PointCloud(xyz=cloud.xyz[keep], origin=cloud.origin,
                       rgb=None if cloud.rgb is None else cloud.rgb[keep],
                       classification=None if cloud.classification is None
                       else cloud.classification[keep], path=None)
    write_las(base / "holed.laz", holed)

    def with_cloud(doc):
        doc["point_cloud"]["path"] = str(base / "holed.laz")

    holed_survey = _absolute_survey(src, base / "holed", with_cloud)
    out = {}
    legacy = pipeline.PipelineOptions(support_checks=False)
    for name, survey, opt in (("base", src / "survey.toml", pipeline.PipelineOptions()),
                              ("holed", holed_survey, pipeline.PipelineOptions()),
                              ("legacy", src / "survey.toml", legacy)):
        used = Used()
        summary = pipeline.run_survey(survey, base / f"{name}-results", sample_hook=used,
                                      options=opt)
        out[name] = {"summary": summary, "used": used}
    out["src"] = src
    out["removed"] = int((~keep).sum())
    return out


def _pixel_centres(src, swath):
    cube = open_cube(src / f"{swath}.hdr")
    rows, cols = np.mgrid[0:cube.lines, 0:cube.samples]
    x, y = cube.transform.pixel_to_map(cols + 0.5, rows + 0.5)
    sunlit = open_cube(src / "truth" / f"{swath}_geometry.hdr").read_rows(0, cube.lines)[..., 5]
    return (cube.lines, cube.samples), x, y, sunlit > 0.5


def _distance_outside(x, y, x0, y0, x1, y1):
    """Distance from (x, y) to the rectangle (0 inside)."""
    dx = np.maximum(np.maximum(x0 - x, x - x1), 0.0)
    dy = np.maximum(np.maximum(y0 - y, y - y1), 0.0)
    return np.hypot(dx, dy)


def _hole_figures(runs):
    """Per hole: (sunlit samples inside used without the hole, of them used with it,
    ring samples used without / with the hole, ring sunlit pixels)."""
    figures = {}
    for name, *rect in HOLES:
        inside_base = inside_holed = ring_base = ring_holed = ring_px = 0
        for swath in ("swath-1", "swath-2"):
            shape, x, y, sunlit = _pixel_centres(runs["src"], swath)
            ub = runs["base"]["used"].mask(swath, shape)
            uh = runs["holed"]["used"].mask(swath, shape)
            d = _distance_outside(x, y, *rect)
            inside = (x >= rect[0]) & (x <= rect[2]) & (y >= rect[1]) & (y <= rect[3]) & sunlit
            ring = (d >= 1.0) & (d < 1.2) & sunlit
            inside_base += int((inside & ub).sum())
            inside_holed += int((inside & uh).sum())
            ring_base += int((ring & ub).sum())
            ring_holed += int((ring & uh).sum())
            ring_px += int(ring.sum())
        figures[name] = (inside_base, inside_holed, ring_base, ring_holed, ring_px)
    return figures


def test_samples_in_holes_are_rejected_and_neighbours_kept(runs):
    figures = _hole_figures(runs)
    for name, (inside_base, inside_holed, ring_base, ring_holed, ring_px) in figures.items():
        print(name, figures[name])
        assert inside_base > 1000, name  # the hole is where samples were used before
        assert inside_holed <= 0.05 * inside_base, (name, inside_holed, inside_base)
        # 1 m from the edge: used at the same rate as without the hole
        assert ring_base > 300 and ring_base > 0.8 * ring_px, name
        assert abs(ring_holed - ring_base) <= 0.01 * ring_base, (name, ring_holed, ring_base)


def test_holes_are_counted_as_no_point_cloud(runs):
    figures = _hole_figures(runs)
    lost_inside = sum(f[0] - f[1] for f in figures.values())

    def npc(summary):
        return sum(m["discarded"]["no_point_cloud"] for m in summary["materials"])

    grown = npc(runs["holed"]["summary"]) - npc(runs["base"]["summary"])
    assert grown >= 0.95 * lost_inside, (grown, lost_inside)
    geo = runs["holed"]["summary"]["geometry"]
    assert geo["max_point_gap_source"] == "cloud spacing"
    # the tiny cloud is a jittered 0.1 m grid: spacing ~0.1 m, gap 3 x its p95
    assert 0.09 < geo["point_spacing_median_m"] < 0.12
    assert geo["max_point_gap_m"] == pytest.approx(3.0 * geo["point_spacing_p95_m"])
    assert 0.3 < geo["max_point_gap_m"] < 0.4


def test_demo_figures_unchanged_without_holes(runs):
    """Against the same survey run without the support checks (the old behaviour): the
    samples now rejected (the one-sided neighbourhoods at the cloud's outer edge, ~1 %) do
    not move the validation figures (measured: 1.5945 vs 1.5947 deg, 1.0367 vs 1.0363 %)."""
    v = runs["base"]["summary"]["validation"]
    old = runs["legacy"]["summary"]["validation"]
    assert runs["legacy"]["summary"]["geometry"]["support_checks"] is False
    assert v["normals"]["median_deg"] <= 3.0 and v["brdf"]["median_relative_error"] <= 0.03
    assert v["normals"]["median_deg"] == pytest.approx(old["normals"]["median_deg"], abs=0.01)
    assert v["normals"]["p95_deg"] == pytest.approx(old["normals"]["p95_deg"], abs=0.02)
    assert v["brdf"]["median_relative_error"] == pytest.approx(
        old["brdf"]["median_relative_error"], abs=2e-4)
    assert v["segmentation"]["confusion"] == old["segmentation"]["confusion"]
    used = sum(m["samples_used"] for m in runs["base"]["summary"]["materials"])
    used_old = sum(m["samples_used"] for m in runs["legacy"]["summary"]["materials"])
    assert 0.985 * used_old <= used < used_old
    # the old behaviour never rejects for want of points
    assert all(m["discarded"]["no_point_cloud"] == 0
               for m in runs["legacy"]["summary"]["materials"])


def test_dsm_does_not_bridge_holes(runs):
    holed = read_point_cloud(runs["holed"]["summary"]["point_cloud"]["path"])
    support = gaps.CloudSupport(holed.xyz + holed.origin)
    grid, tr = dsm.rasterize_dsm(holed.xyz + holed.origin, 0.1,
                                 max_fill_distance_m=support.max_gap_m)
    _, x0, y0, x1, y1 = HOLES[1]
    cols, rows = tr.map_to_pixel(np.array([x0 + 0.5, x1 - 0.5]), np.array([y1 - 0.5, y0 + 0.5]))
    inner = grid[int(rows[0]):int(rows[1]), int(cols[0]):int(cols[1])]
    assert np.isnan(inner).all()
    # ... but fills the empty cells of the ordinary cloud (no NaN 1 m outside the hole)
    cols, rows = tr.map_to_pixel(np.array([x0 - 1.5, x0 - 1.0]), np.array([y1, y0]))
    assert np.isfinite(grid[int(rows[0]):int(rows[1]), int(cols[0]):int(cols[1])]).all()
    # the old fill, kept when no distance is given, bridges the hole
    filled, _ = dsm.rasterize_dsm(holed.xyz + holed.origin, 0.1)
    assert np.isfinite(filled).all()


def test_survey_gap_key_is_used_and_validated(tiny_src, tmp_path):
    src = tiny_src

    def gap(value):
        def edit(doc):
            doc["geometry"] = {"max_point_gap_m": value}
        return edit

    path = _absolute_survey(src, tmp_path / "ok", gap(0.5))
    assert load_survey(path).geometry.max_point_gap_m == 0.5
    survey = load_survey(src / "survey.toml")
    assert survey.geometry.max_point_gap_m is None
    for bad, words in ((0.0, "positive"), (-1.0, "positive"), ("1", "number"),
                       (float("inf"), "finite")):
        path = _absolute_survey(src, tmp_path / f"bad{abs(hash(str(bad)))}", gap(bad))
        with pytest.raises(InputError, match=f"geometry.*max_point_gap_m.*{words}"):
            load_survey(path)
    doc_path = _absolute_survey(src, tmp_path / "typo", lambda d: d.update(
        {"geometry": {"max_gap_m": 1.0}}))
    with pytest.raises(InputError, match="max_point_gap_m"):
        load_survey(doc_path)


def test_hole_in_a_roof_does_not_let_the_sun_through():
    """A building whose roof has lost its points up to its western edge still shades the
    ground west of it when the hole is taken as high as its rim."""
    cell = 0.1
    grid = np.zeros((200, 200), dtype=np.float32)
    grid[80:120, 80:120] = 5.0  # a 4 x 4 m, 5 m high building, x 8-12 m
    grid[85:115, 80:110] = np.nan  # its roof has no points from its west edge to x = 11 m
    tr = Affine(0.0, cell, 0.0, 20.0, 0.0, -cell)
    e = math.radians(60.0)
    sun = np.array([math.cos(e), 0.0, math.sin(e)])  # from the east, 60 deg up
    # ground west of the building: the roof's shadow reaches 5 / tan 60 = 2.9 m (x > 5.1 m)
    behind = (slice(95, 105), slice(55, 78))
    assert not shadow_raster(grid, tr, sun)[behind].any()  # the hole lets it through
    assert shadow_raster(gaps.shadow_surface(grid), tr, sun)[behind].all()


def test_shadow_surface_fills_interior_holes_at_rim_height():
    grid = np.zeros((20, 20), dtype=np.float32)
    grid[5:10, 5:10] = np.nan
    grid[4, 6] = 3.0  # the highest rim cell
    grid[0:2, 15:20] = np.nan  # touches the border: nearest
    out = gaps.shadow_surface(grid)
    assert np.all(out[5:10, 5:10] == 3.0)
    assert np.all(out[0:2, 15:20] == 0.0)
    assert np.isfinite(out).all()


def test_cloud_without_spacing_is_an_input_error():
    with pytest.raises(InputError, match="cloud.las: has no measurable point spacing"):
        gaps.CloudSupport(np.zeros((50, 3)), path="cloud.las")


def test_asymmetry_of_neighbourhoods():
    rng = np.random.default_rng(1)
    g = np.mgrid[0:100, 0:100].reshape(2, -1).T * 0.1
    pts = np.column_stack([g + rng.normal(0, 0.01, g.shape), rng.normal(0, 0.01, g.shape[0])])
    pts = pts[pts[:, 0] < 5.0]  # a half-plane of points, edge at x = 5
    q = np.array([[2.5, 5.0, 0.0], [5.0, 5.0, 0.0], [5.3, 5.0, 0.0]])
    _, asym = normals.estimate_normals(pts, q, k=30, return_support=True)
    assert asym[0] < 0.2
    assert asym[1] == pytest.approx(0.6, abs=0.08)  # a half-disc: 4 / (3 pi) / sqrt(1/2)
    assert asym[2] > 0.8
    assert gaps.max_asymmetry(30) == 0.5
    assert gaps.max_asymmetry(10) == pytest.approx(2.6 / math.sqrt(10))


def test_gap_distance_on_real_lidar(shared_data):
    """The derived gap distance follows the measured spacing of real airborne clouds."""
    for path, units in ((shared_data / "classified-lidar-las14"
                         / "file_with_both_wkt_and_geotiff_vlrs.las", "m"),
                        (shared_data / "autzen-lidar-rgb" / "autzen_trim.laz", "ft")):
        cloud = read_point_cloud(path, origin="auto")
        support = gaps.CloudSupport(cloud.xyz)
        sp = support.spacing
        xy = cloud.xyz[:, :2]
        nn, _ = support.tree.query(xy, k=2)
        print(path.name, support.to_dict(), "nn p50/p99", np.percentile(nn[:, 1], [50, 99]))
        # spacing in the range of the plain density estimate; p95 >= median; gap = 3 x p95
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        bbox_spacing = math.sqrt(float(np.prod(hi - lo)) / cloud.count)
        assert 0.5 * bbox_spacing < sp.median_m < 1.2 * bbox_spacing
        assert sp.median_m <= sp.p95_m < 2.5 * sp.median_m
        assert support.max_gap_m == pytest.approx(3.0 * sp.p95_m)
        # wider than almost every point's distance to its nearest neighbour
        assert support.max_gap_m > 2.0 * np.percentile(nn[:, 1], 99)
        if units == "m":
            # the LAS 1.4 tile covers its bounding box: nowhere a gap; spacing ~0.26 m, gap ~1.5 m
            gx, gy = np.meshgrid(np.arange(lo[0] + 1, hi[0] - 1, 0.25),
                                 np.arange(lo[1] + 1, hi[1] - 1, 0.25))
            assert support.unsupported(np.column_stack([gx.ravel(), gy.ravel()])).mean() < 0.001
            assert 0.2 < sp.median_m < 0.33 and 1.2 < support.max_gap_m < 1.8
        else:
            # Autzen is in feet: ~1.9 ft spacing, gap ~7 ft
            assert 1.6 < sp.median_m < 2.3 and 6.0 < support.max_gap_m < 8.5


def test_support_does_not_change_the_normals():
    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(0, 10, (5000, 2)), rng.normal(0, 0.02, 5000)])
    q = np.column_stack([rng.uniform(0, 10, (300, 2)), np.zeros(300)])
    q[5] = np.nan
    n0, sv0 = normals.estimate_normals(pts, q, k=20, return_quality=True)
    n1, sv1, a1 = normals.estimate_normals(pts, q, k=20, return_quality=True,
                                           return_support=True)
    np.testing.assert_array_equal(n0, n1)
    np.testing.assert_array_equal(sv0, sv1)
    assert np.isnan(a1[5]) and np.isfinite(np.delete(a1, 5)).all()
    assert ((a1[np.arange(300) != 5] >= 0) & (a1[np.arange(300) != 5] <= 1)).all()


def test_dsm_fill_distance_on_a_grid():
    """A 1 m grid of points (at x, y = i + 0.25) without the 6 x 6 points of x, y in 11-16
    (a hole from 10.25 to 17.25 m), 0.5 m cells, fill distance 1.2 m: the ordinary empty cells
    between the points are filled, the hole's cells farther than 1.2 m from its edge stay NaN."""
    g = np.mgrid[0:30, 0:30].reshape(2, -1).T.astype(float) + 0.25
    keep = ~((g[:, 0] > 10.5) & (g[:, 0] < 16.5) & (g[:, 1] > 10.5) & (g[:, 1] < 16.5))
    pts = np.column_stack([g[keep], np.ones(int(keep.sum()))])
    grid, tr = dsm.rasterize_dsm(pts, 0.5, max_fill_distance_m=1.2)
    rows, cols = np.mgrid[0:grid.shape[0], 0:grid.shape[1]]
    x, y = tr.pixel_to_map(cols + 0.5, rows + 0.5)
    inner = (x > 11.75) & (x < 15.75) & (y > 11.75) & (y < 15.75)
    outside = ~((x > 10.25) & (x < 17.25) & (y > 10.25) & (y < 17.25))
    assert inner.sum() == 49 and np.isnan(grid[inner]).all()
    assert np.all(grid[outside] == 1.0)
    # without the distance the old fill bridges the hole
    assert np.isfinite(dsm.rasterize_dsm(pts, 0.5)[0]).all()


def test_support_answers_do_not_depend_on_the_trees_leaf_size():
    """CloudSupport builds its 2-D tree with large leaves (faster); it reads only distances,
    so the gaps, the spacing and every distance equal those of scipy's default tree."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(8)
    xy = rng.uniform(0, 50, (60000, 2))
    xy = xy[np.hypot(xy[:, 0] - 25, xy[:, 1] - 25) > 4.0]  # a hole
    sup = gaps.CloudSupport(xy)
    ref = cKDTree(xy)
    assert sup.tree.leafsize > ref.leafsize
    assert sup.spacing == gaps.measure_point_spacing(ref)
    q = rng.uniform(-2, 52, (50000, 2))
    d_ref, _ = ref.query(q, k=1)
    d, _ = sup.tree.query(q, k=1)
    assert np.array_equal(d, d_ref)
    unsupported = sup.unsupported(q)
    assert unsupported.any() and np.array_equal(unsupported, ~(d_ref <= sup.max_gap_m))
