# SPDX-License-Identifier: GPL-3.0-or-later
"""The synthetic ground-truth survey as written to disk (size "tiny"), read back through the
project's readers and checked against the analytic scene and independent computations."""

from __future__ import annotations

import json

import numpy as np
import pytest
import spectral
from scipy.spatial import cKDTree

from spectral_brdf.core import cli
from spectral_brdf.core.brdf_models import model_from_dict
from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io.cube import open_cube
from spectral_brdf.core.io.pointcloud import read_point_cloud
from spectral_brdf.core.io.spectra import read_envi_library
from spectral_brdf.core.io.survey import load_survey
from spectral_brdf.core.synthetic import materials as mats
from spectral_brdf.core.synthetic.config import SurveyConfig
from spectral_brdf.core.synthetic.generate import generate_survey, sample_point_cloud
from spectral_brdf.core.synthetic.render import Renderer
from spectral_brdf.core.synthetic.scene import build_scene

SWATHS = ("swath-1", "swath-2")


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    """The tiny survey with noise, written through the command line (generate only)."""
    out = tmp_path_factory.mktemp("tiny-noise")
    assert cli.main(["demo", str(out), "--size", "tiny", "--seed", "0", "--generate-only"]) == 0
    return out


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """The same survey with every noise source off."""
    out = tmp_path_factory.mktemp("tiny-clean")
    generate_survey(out, SurveyConfig.preset("tiny", seed=0, noise=False))
    return out


def _read(path):
    cube = open_cube(path)
    return cube, cube.read_rows(0, cube.lines)


def _truth(folder):
    return json.loads((folder / "truth" / "truth.json").read_text(encoding="utf-8"))


def _pixel_centres(cube):
    cc, rr = np.meshgrid(np.arange(cube.samples) + 0.5, np.arange(cube.lines) + 0.5)
    return cube.transform.pixel_to_map(cc, rr)


def test_file_set_is_complete_and_readable(noisy):
    survey = load_survey(noisy / "survey.toml")
    truth = _truth(noisy)
    names = [m.name for m in mats.MATERIALS]
    assert [m.name for m in survey.materials] == names
    assert [m["name"] for m in truth["materials"]] == names
    assert [m["label"] for m in truth["materials"]] == [m.label for m in survey.materials]
    assert all(0.05 <= m.threshold_rad <= 0.25 for m in survey.materials)
    lib = read_envi_library(noisy / "speclib.hdr")
    for m in survey.materials:
        assert m.reference.kind == "library" and m.reference.library == noisy / "speclib.sli"
        spectrum = lib.get(m.reference.spectrum)
        assert spectrum.wavelengths_nm[0] == 440.0 and spectrum.wavelengths_nm[-1] == 900.0
    assert survey.truth.path == noisy / "truth" / "truth.json"
    flight = survey.flights[0]
    assert flight.sun.angles_deg() == (54.62, 137.51)
    cfg = SurveyConfig.preset("tiny")
    for swath, entry in zip(flight.swaths, truth["swaths"]):
        cube, data = _read(swath.path)
        assert cube.shape == (200, 640, 200)
        assert cube.interleave == "bil" and cube.dtype == np.uint16 and cube.scale == 10000.0
        np.testing.assert_allclose(cube.wavelengths_nm, np.linspace(440, 900, 200), atol=1e-4)
        np.testing.assert_allclose(cube.fwhm_nm, 6.0)
        t = cube.transform
        assert t.is_north_up and t.pixel_size_m == (0.1, 0.1)
        # the raster is centred on its flight line, at the paper's 100 m above ground
        assert t.x0 + 32.0 == pytest.approx(swath.sensor.line_start_xy[0])
        assert swath.sensor.altitude_m == cfg.ground_z_m + 100.0
        assert np.isfinite(data).all() and 0.0 <= data.min() and data.max() < 2.0
        for key, bands, dtype in (("labels", 1, np.uint8), ("normals", 3, np.float32),
                                  ("geometry", 6, np.float32)):
            tc = open_cube(noisy / "truth" / entry[key])
            assert tc.shape == (200, 640, bands) and tc.dtype == dtype
            assert tc.transform == t
    for name in ("cloud.laz", "cloud.ply"):
        cloud = read_point_cloud(noisy / name, origin="auto")
        assert cloud.count == 1024 * 200  # 10 cm spacing over 102.4 m x 20 m
        lo, hi = cloud.bounds_world()
        assert 601_199.9 < lo[0] and hi[0] < 601_302.5 and 4_571_399.9 < lo[1] < hi[1] < 4_571_420.1
        assert 440.0 < lo[2] and hi[2] < 470.0
        assert cloud.rgb is not None and cloud.rgb.max() <= 1.0
    for m in truth["materials"]:
        model = model_from_dict(m["model"], source="truth.json")
        assert model.albedo.shape == (200,)
        assert sum(m["pixels"].values()) > 1000  # every material is in the tiny survey


def test_horizontal_lambertian_facet_reads_its_albedo(noisy, clean):
    pavement = next(m for m in mats.MATERIALS if m.model_type == "Lambertian")
    albedo = np.array(model_from_dict(_truth(clean)["materials"][pavement.label - 1]["model"]).albedo)
    views = []
    for folder, exact in ((clean, True), (noisy, False)):
        for name in SWATHS:
            _, refl = _read(folder / f"{name}.hdr")
            _, lab = _read(folder / "truth" / f"{name}_labels.hdr")
            _, nrm = _read(folder / "truth" / f"{name}_normals.hdr")
            _, geo = _read(folder / "truth" / f"{name}_geometry.hdr")
            flat = (lab[..., 0] == pavement.label) & (nrm[..., 2] == 1.0) & (geo[..., 5] == 1.0)
            assert flat.sum() > 5000
            views.append(geo[..., 3][flat])
            r = refl[flat]
            if exact:
                # noise off: the albedo at every view, up to the uint16 quantisation
                assert np.max(np.abs(r - albedo)) <= 0.5e-4 + 1e-6
            else:
                # noise on: unbiased; the mean over N pixels within 5 standard errors
                # (per-pixel noise and the 0.5 % column gain non-uniformity)
                n = r.shape[0]
                n_cols = np.unique(np.nonzero(flat)[1]).size  # detector columns involved
                se = np.sqrt(r.var(axis=0) / n + (0.005 * albedo) ** 2 / n_cols)
                assert np.all(np.abs(r.mean(axis=0) - albedo) < 5 * se)
                assert np.mean(np.abs(r - albedo)) > 1e-4  # and noisy indeed
    views = np.concatenate(views)
    assert views.min() < 1.0 and views.max() > 16.0  # from nadir to the swath edge


def test_noise_in_the_swath_matches_the_model(noisy, clean):
    cfg = SurveyConfig.preset("tiny")
    from spectral_brdf.core.synthetic.noise import NoiseModel

    for k, name in enumerate(SWATHS):
        _, lab = _read(noisy / "truth" / f"{name}_labels.hdr")
        model = NoiseModel.for_swath(cfg, k)
        rows, cols = np.nonzero(lab[..., 0] == mats.TURF)
        pick = np.sort(np.random.default_rng(k).choice(rows.size, size=20000, replace=False))
        rows, cols = rows[pick], cols[pick]
        x = open_cube(noisy / f"{name}.hdr").read_pixels(rows, cols).astype(np.float64)
        x0 = open_cube(clean / f"{name}.hdr").read_pixels(rows, cols).astype(np.float64)
        g = model.gain[cols]
        sd = np.sqrt(model.sigma(x0, cols=cols) ** 2 + 2 * (0.5e-4) ** 2 / 3)  # + quantisation
        z = (x - g * x0) / sd
        assert abs(z.mean()) < 0.01
        assert z.std() == pytest.approx(1.0, abs=0.02)
        # and per band: the band-edge bands are noisier (lower SNR) than the middle ones
        rel = (x - g * x0).std(axis=0) / x0.mean(axis=0)
        mid = int(np.argmin(np.abs(cfg.wavelengths_nm - 640.0)))
        assert rel[0] > 1.3 * rel[mid] and rel[-1] > 1.3 * rel[mid]


def test_rendered_reflectance_is_the_truth_model(clean):
    """Sunlit pixels: R = pi f(w_i, w_o, n) cos_i / cos(theta_sun), recomputed here from
    truth.json, the truth rasters and the survey's flight line (foot of the perpendicular)."""
    truth = _truth(clean)
    survey = load_survey(clean / "survey.toml")
    models = {m["label"]: model_from_dict(m["model"]) for m in truth["materials"]}
    e, a = np.radians(54.62), np.radians(137.51)
    w_i = np.array([np.cos(e) * np.sin(a), np.cos(e) * np.cos(a), np.sin(e)])
    rng = np.random.default_rng(0)
    for swath in survey.flights[0].swaths:
        cube, refl = _read(swath.path)
        _, lab = _read(clean / "truth" / f"{swath.name}_labels.hdr")
        _, nrm = _read(clean / "truth" / f"{swath.name}_normals.hdr")
        _, geo = _read(clean / "truth" / f"{swath.name}_geometry.hdr")
        x, y = _pixel_centres(cube)
        for label, model in models.items():
            rr, cc = np.nonzero((lab[..., 0] == label) & (geo[..., 5] == 1.0))
            pick = rng.choice(rr.size, size=min(300, rr.size), replace=False)
            rr, cc = rr[pick], cc[pick]
            p = np.stack([x[rr, cc], y[rr, cc], geo[rr, cc, 0].astype(np.float64)], -1)
            # the sensor: same northing as the point (north-south line), at altitude_m
            s = np.stack([np.full(rr.size, swath.sensor.line_start_xy[0]), p[:, 1],
                          np.full(rr.size, swath.sensor.altitude_m)], -1)
            w_o = (s - p) / np.linalg.norm(s - p, axis=1, keepdims=True)
            n = nrm[rr, cc].astype(np.float64)
            n /= np.linalg.norm(n, axis=1, keepdims=True)
            expect = np.pi * model.evaluate(w_i, w_o, n) * (n @ w_i)[:, None] / w_i[2]
            # float32 heights and normals in the rasters, uint16 quantisation in the swath
            np.testing.assert_allclose(refl[rr, cc], expect, rtol=2e-4, atol=6e-5)
            # the geometry raster agrees with the same vectors
            np.testing.assert_allclose(geo[rr, cc, 1], n @ w_i, atol=2e-5)
            np.testing.assert_allclose(geo[rr, cc, 3], np.degrees(np.arccos(np.sum(w_o * n, 1))),
                                       atol=5e-3)


def test_roof_normals_match_their_slopes_and_azimuths(clean):
    truth = _truth(clean)
    cfg = SurveyConfig.preset("tiny", noise=False)
    scene = build_scene(cfg)
    checked = 0
    for name in SWATHS:
        cube, nrm = _read(clean / "truth" / f"{name}_normals.hdr")
        x, y = _pixel_centres(cube)
        surf = scene.surface(x.ravel(), y.ravel())
        part, facet = surf.part.reshape(x.shape), surf.facet.reshape(x.shape)
        for b in truth["scene"]["buildings"]:
            for f in b["facets"]:
                m = (part == b["object"]) & (facet == f["facet"])
                if m.sum() < 50:
                    continue
                s, az = np.radians(f["slope_deg"]), np.radians(f["downslope_azimuth_deg"])
                expect = np.array([np.sin(s) * np.sin(az), np.sin(s) * np.cos(az), np.cos(s)])
                ang = np.degrees(np.arccos(np.clip(nrm[m] @ expect, -1, 1)))
                assert ang.max() < 0.01, (b["object"], f)
                checked += 1
    assert checked >= 8
    slopes = [b["slope_deg"] for b in truth["scene"]["buildings"]]
    assert all(10.0 <= s <= 45.0 for s in slopes)
    azimuths = [f["downslope_azimuth_deg"] for b in truth["scene"]["buildings"] for f in b["facets"]]
    assert np.ptp(np.sin(np.radians(azimuths))) > 1.5  # facets face many directions


def test_map_transform_puts_each_roof_where_the_cloud_has_it(noisy):
    cloud = read_point_cloud(noisy / "cloud.laz")
    xyz = cloud.world
    tree = cKDTree(xyz[:, :2])
    roofs = (mats.RED_TILE, mats.CERAMIC, mats.METAL)
    for name in SWATHS:
        cube, lab = _read(noisy / "truth" / f"{name}_labels.hdr")
        _, geo = _read(noisy / "truth" / f"{name}_geometry.hdr")
        x, y = _pixel_centres(cube)
        roof = np.isin(lab[..., 0], roofs)
        assert roof.sum() > 1000
        d, i = tree.query(np.stack([x[roof], y[roof]], -1))
        assert np.percentile(d, 99) < 0.12  # the cloud covers every roof pixel
        dz = xyz[i, 2] - geo[..., 0][roof]
        # the cloud's height at the roof pixels is the roof's (2 cm noise + slope over the
        # < 10 cm offset to the nearest point), metres above the ground around it
        assert np.median(np.abs(dz)) < 0.05
        assert np.median(geo[..., 0][roof]) > 453.0
        # one pixel-row off along track would not do: the transform is not shifted
        d2, i2 = tree.query(np.stack([x[roof], y[roof] + 1.0], -1))
        assert np.median(np.abs(xyz[i2, 2] - geo[..., 0][roof])) > 2 * np.median(np.abs(dz))


def test_shadows_fall_on_the_side_away_from_the_sun(noisy):
    """Walk from each pixel over the truth height raster: a cast-shadow pixel has something
    above the ray toward the sun (and nothing toward the opposite side, usually); a sunlit
    pixel has nothing above it toward the sun."""
    truth = _truth(noisy)
    sun = np.array(truth["sun"]["vector"])
    d = sun[:2] / np.linalg.norm(sun[:2])
    tan_e = sun[2] / np.linalg.norm(sun[:2])
    s = np.arange(0.05, 12.0, 0.05)
    rng = np.random.default_rng(1)

    def blocked(cube, height, rows, cols, direction, tol):
        x, y = cube.transform.pixel_to_map(cols + 0.5, rows + 0.5)
        px = x[:, None] + s[None, :] * direction[0]
        py = y[:, None] + s[None, :] * direction[1]
        c, r = cube.transform.map_to_pixel(px, py)
        c, r = np.floor(c).astype(int), np.floor(r).astype(int)
        inside = (c >= 0) & (c < cube.samples) & (r >= 0) & (r < cube.lines)
        h = np.where(inside, height[np.clip(r, 0, cube.lines - 1), np.clip(c, 0, cube.samples - 1)],
                     -np.inf)
        ray = height[rows, cols][:, None] + s[None, :] * tan_e
        needed = ray < height.max()  # beyond that the ray is above everything
        return np.any(h > ray + tol, axis=1), np.all(inside | ~needed, axis=1)

    for name in SWATHS:
        cube, geo = _read(noisy / "truth" / f"{name}_geometry.hdr")
        height = geo[..., 0].astype(np.float64)
        cast = (geo[..., 5] == 0.0) & (geo[..., 1] > 0.0)  # facing the sun, yet unlit
        lit = geo[..., 5] == 1.0
        assert cast.sum() > 2000
        # raster heights are cell samples: a lit pixel on a sloping facet may see the next
        # cell up to slope x 10 cm higher, hence a 5 cm tolerance for lit pixels only
        for mask, want_toward, tol in ((cast, True, 0.0), (lit, False, 0.05)):
            rr, cc = np.nonzero(mask)
            k = rng.choice(rr.size, size=min(3000, rr.size), replace=False)
            toward, ok1 = blocked(cube, height, rr[k], cc[k], d, tol)
            away, ok2 = blocked(cube, height, rr[k], cc[k], -d, tol)
            ok = ok1 & ok2
            assert ok.sum() > 500
            if want_toward:
                assert toward[ok].mean() > 0.97        # the occluder is on the sun's side
                assert away[ok].mean() < 0.5 * toward[ok].mean()
            else:
                assert toward[ok].mean() < 0.01        # nothing between a lit pixel and sun


def test_segmentable_with_spectral_python_sam(noisy):
    """Spectral Python's SAM against the survey's library spectra (linearly interpolated to
    the bands) with the survey's thresholds gives an overall accuracy above 0.98."""
    survey = load_survey(noisy / "survey.toml")
    lib = read_envi_library(noisy / "speclib.hdr")
    for swath in survey.flights[0].swaths:
        cube, refl = _read(swath.path)
        _, lab = _read(noisy / "truth" / f"{swath.name}_labels.hdr")
        refs = np.array([np.interp(cube.wavelengths_nm, lib.wavelengths_nm,
                                   lib.get(m.reference.spectrum).reflectance)
                         for m in survey.materials])
        thr = np.array([m.threshold_rad for m in survey.materials])
        ang = spectral.spectral_angles(refl.astype(np.float64), refs)
        best = ang.argmin(axis=2)
        pred = np.where(np.take_along_axis(ang, best[..., None], 2)[..., 0] <= thr[best],
                        best + 1, 0)
        oa = np.mean(pred == lab[..., 0])
        assert oa > 0.98, (swath.name, oa)


def test_determinism_for_a_seed(noisy):
    cfg = SurveyConfig.preset("tiny", seed=0)
    renderer = Renderer(cfg)
    cube, data = _read(noisy / "swath-2.hdr")
    chunk = renderer.render(renderer.swaths[1], 64, 128, 1)
    np.testing.assert_array_equal(chunk.dn, cube.raw[64:128].transpose(0, 2, 1))
    cloud = read_point_cloud(noisy / "cloud.laz")
    again = sample_point_cloud(renderer)
    np.testing.assert_allclose(cloud.world, again.world, atol=0.0006)  # LAS stores mm
    other = Renderer(cfg.replace(seed=1)).render(renderer.swaths[1], 64, 128, 1)
    assert not np.array_equal(other.dn, chunk.dn)


def test_demo_into_a_file_is_an_input_error(tmp_path, capsys):
    target = tmp_path / "not-a-folder"
    target.write_text("x")
    with pytest.raises(InputError, match="is a file, not a folder"):
        generate_survey(target, SurveyConfig.preset("tiny"))
    assert cli.main(["demo", str(target), "--size", "tiny", "--generate-only"]) == 2
    assert "is a file" in capsys.readouterr().err


def test_generator_keeps_its_own_geometry():
    """The truth must not come from the pipeline's geometry modules (no import of them)."""
    import ast
    from pathlib import Path

    folder = Path(mats.__file__).parent
    forbidden = {"solar", "frames", "sensor", "normals", "shadows", "dsm", "bands", "sam"}
    for path in folder.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level >= 2:
                mod = (node.module or "").split(".")[0]
                names = {a.name for a in node.names} if not node.module else {mod}
                assert not (names & forbidden), (path.name, ast.dump(node))


def test_truth_geometry_agrees_with_the_pipeline_conventions(clean):
    """Peer check: the pipeline's sun, view and local-frame functions (written separately to
    the DESIGN.md conventions) reproduce the generator's truth angles."""
    from spectral_brdf.core import frames, sensor, solar

    survey = load_survey(clean / "survey.toml")
    w_i = solar.sun_vector(54.62, 137.51)
    for swath in survey.flights[0].swaths:
        cube = open_cube(swath.path)
        geo = open_cube(clean / "truth" / f"{swath.name}_geometry.hdr").read_rows(40, 60)
        nrm = open_cube(clean / "truth" / f"{swath.name}_normals.hdr").read_rows(40, 60)
        cc, rr = np.meshgrid(np.arange(cube.samples) + 0.5, np.arange(40, 60) + 0.5)
        x, y = cube.transform.pixel_to_map(cc, rr)
        p = np.stack([x.ravel(), y.ravel(), geo[..., 0].ravel().astype(np.float64)], -1)
        w_o = sensor.view_vectors_flight_line(p, swath.sensor.line_start_xy,
                                              swath.sensor.line_end_xy, swath.sensor.altitude_m)
        n = nrm.reshape(-1, 3).astype(np.float64)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        theta_i, theta_o, phi_o = frames.local_angles(np.broadcast_to(w_i, n.shape), w_o, n)
        g = geo.reshape(-1, 6)
        np.testing.assert_allclose(theta_i, g[:, 2], atol=1e-4)
        np.testing.assert_allclose(theta_o, g[:, 3], atol=1e-4)
        dphi = (phi_o - g[:, 4] + 180.0) % 360.0 - 180.0
        assert np.nanmax(np.abs(dphi)) < 0.01
