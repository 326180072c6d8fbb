# SPDX-License-Identifier: GPL-3.0-or-later
"""The realistic synthetic variant (``spectral-brdf demo DIR --realistic``, size "tiny"),
read back with the project's readers: every feature a real survey has is present, and the
physics of the physical sky holds in the files (known answers on horizontal pavement)."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
from pvlib import atmosphere
from pvlib.spectrum import spectrl2

from spectral_brdf.core import cli, frames
from spectral_brdf.core.bands import resample_spectrum
from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io.cube import open_cube
from spectral_brdf.core.io.envi import read_header
from spectral_brdf.core.io.pointcloud import read_point_cloud
from spectral_brdf.core.io.survey import load_survey
from spectral_brdf.core.sensor import read_trajectory_csv, view_vectors_trajectory
from spectral_brdf.core.synthetic.config import SurveyConfig
from spectral_brdf.core.synthetic.generate import (IGNORE_VALUE, RADIANCE_GAIN, bad_band_mask,
                                                   plan_flights)
from spectral_brdf.core.synthetic.materials import PAVEMENT, TURF


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    """The tiny realistic survey, noise off (so that the physics is exact), through the CLI."""
    out = tmp_path_factory.mktemp("tiny-realistic")
    assert cli.main(["demo", str(out), "--size", "tiny", "--realistic", "--no-noise",
                     "--generate-only"]) == 0
    return out


@pytest.fixture(scope="module")
def truth(real):
    return json.loads((real / "truth" / "truth.json").read_text(encoding="utf-8"))


def _cfg():
    return SurveyConfig.preset("tiny", realistic=True, noise=False)


def test_the_survey_loads_with_two_flights_timed_by_the_clock(real, truth):
    survey = load_survey(real / "survey.toml")
    assert [f.name for f in survey.flights] == ["morning", "midday"]
    suns = []
    for flight, t in zip(survey.flights, truth["flights"]):
        assert flight.sun.has_time and not flight.sun.has_angles
        assert flight.sun.time_utc.isoformat().startswith(t["time_utc"][:19])
        # the pipeline's sun (core.solar, NREL SPA) is the generator's (pvlib's SPA)
        elevation, azimuth = flight.sun.angles_deg()
        assert elevation == pytest.approx(t["sun"]["elevation_deg"], abs=0.003)
        e, a = math.radians(elevation), math.radians(azimuth)
        w_i = np.array([math.cos(e) * math.sin(a), math.cos(e) * math.cos(a), math.sin(e)])
        apart = math.degrees(math.acos(min(1.0, float(w_i @ np.asarray(t["sun"]["vector"])))))
        assert apart < 0.003, apart
        assert elevation > 30.0
        suns.append((elevation, azimuth))
    assert abs(suns[0][0] - suns[1][0]) > 10.0 and abs(suns[0][1] - suns[1][1]) > 40.0
    # each swath's truth geometry is lit by its own flight's sun: cos(theta_i) = n . w_i
    vectors = [np.asarray(t["sun"]["vector"]) for t in truth["flights"]]
    for k, swath in enumerate(survey.swaths):
        geo = open_cube(real / "truth" / f"{swath.name}_geometry.hdr").read_rows(0, 200)
        nrm = open_cube(real / "truth" / f"{swath.name}_normals.hdr").read_rows(0, 200)
        n = nrm.reshape(-1, 3).astype(np.float64)
        np.testing.assert_allclose(geo[..., 1].ravel(), n @ vectors[k], atol=2e-6)
        assert np.max(np.abs(geo[..., 1].ravel() - n @ vectors[1 - k])) > 0.1
    radiance, reflectance = survey.swaths
    assert radiance.quantity == "radiance" and radiance.radiance_unit == "uW cm-2 sr-1 nm-1"
    assert radiance.irradiance_csv.name == "irradiance_morning.csv"
    assert reflectance.quantity == "reflectance" and reflectance.irradiance_csv is None
    turf = survey.materials[TURF - 1]
    assert turf.reference.kind == "swath" and turf.reference.swath == "swath-2"


def test_swaths_are_int16_bip_in_micrometres_with_gain_bbl_garbage_and_ignored_pixels(real,
                                                                                     truth):
    cfg = _cfg()
    bad = bad_band_mask(cfg.wavelengths_nm)
    assert 5 <= bad.sum() <= 12
    for entry in truth["swaths"]:
        cube = open_cube(real / f"{entry['name']}.hdr")
        hdr = read_header(real / f"{entry['name']}.hdr")
        assert cube.interleave == "bip" and cube.dtype.kind == "i" and cube.dtype.itemsize == 2
        text = (real / f"{entry['name']}.hdr").read_text()
        assert "wavelength units = Micrometers" in text and "wavelength = { 0.44 ," in text
        np.testing.assert_allclose(cube.wavelengths_nm, cfg.wavelengths_nm, atol=1e-4)
        np.testing.assert_allclose(cube.fwhm_nm, 6.0)
        np.testing.assert_array_equal(cube.bad_bands, bad)
        assert cube.ignore_value == IGNORE_VALUE == hdr.ignore_value
        raw = np.asarray(cube.raw)                   # BIP on disk: (lines, samples, bands)
        garbage = raw[..., bad]
        kept = garbage[garbage != IGNORE_VALUE]
        assert kept.max() == 32767 and kept.min() < -30000 and np.mean(kept < 0) > 0.4
        data = cube.read_rows(0, cube.lines)
        ignored = np.all(np.isnan(data), axis=2)
        assert np.array_equal(ignored, np.any(np.isnan(data), axis=2))
        assert ignored.sum() == entry["product"]["ignored_pixels"] > 0
        assert np.all(raw[ignored] == IGNORE_VALUE)
        good = data[~ignored][:, ~bad]
        if entry["product"]["quantity"] == "radiance":
            assert "data gain values" in text
            np.testing.assert_allclose(np.asarray(cube.scale), 1.0 / RADIANCE_GAIN)
            # uW cm-2 sr-1 nm-1: 1-20 under a clear sky for reflectances of 0.05-0.5
            assert 0.0 <= good.min() and 1.0 < np.percentile(good, 50) < 20.0
            cols = entry["product"]["dead_columns"]
            assert len(cols) == 2 and np.all(ignored[:, cols])
        else:
            assert "reflectance scale factor = 10000" in text
            assert 0.0 <= good.min() and good.max() < 1.0
            frac = ignored.mean()
            assert 0.001 < frac < 0.004                 # random dropouts
            survey = load_survey(real / "survey.toml")
            ref = survey.materials[TURF - 1].reference
            assert not ignored[ref.row - 2:ref.row + 3, ref.col - 2:ref.col + 3].any()
            labels = open_cube(real / "truth" / "swath-2_labels.hdr").read_rows(0, 200)[..., 0]
            assert np.all(labels[ref.row - 1:ref.row + 2, ref.col - 1:ref.col + 2] == TURF)


def test_radiance_gain_is_what_the_reader_applies(real):
    cube = open_cube(real / "swath-1.hdr")
    raw = np.asarray(cube.raw[10, 20, :5], dtype=np.float64)
    np.testing.assert_allclose(cube.read_pixels(np.array([10]), np.array([20]))[0, :5],
                               raw * RADIANCE_GAIN, rtol=1e-6)


def test_irradiance_csv_is_the_direct_normal_irradiance_of_the_flight(real, truth):
    cfg = _cfg()
    path = real / "irradiance_morning.csv"
    assert path.read_text().splitlines()[0] == "wavelength_nm,irradiance_w_m2_nm"
    table = np.loadtxt(path, delimiter=",", skiprows=1)
    wl, e = table[:, 0], table[:, 1]
    assert np.max(np.diff(wl)) <= 1.0 and wl[0] <= 440.0 - 18.0 and wl[-1] >= 900.0 + 18.0
    flight = truth["flights"][0]
    sky = flight["sky"]
    assert sky["model"] == "physical"
    e_d = np.asarray(sky["direct_normal_w_m2_nm"])
    e_s = np.asarray(sky["diffuse_horizontal_w_m2_nm"])
    np.testing.assert_allclose(resample_spectrum(wl, e, cfg.wavelengths_nm, cfg.fwhm_array_nm),
                               e_d, rtol=3e-5)
    # pvlib's SPECTRL2 at the flight's sun and date, resampled with the project's band response
    zenith = 90.0 - flight["sun"]["elevation_deg"]
    ref = spectrl2(zenith, zenith, 0.0, cfg.ground_albedo, atmosphere.alt2pres(cfg.ground_z_m),
                   atmosphere.get_relative_airmass(zenith, "kasten1966"),
                   cfg.precipitable_water_cm, cfg.ozone_atm_cm, cfg.aerosol_turbidity_500nm,
                   dayofyear=195)
    for got, key in ((e_d, "dni"), (e_s, "dhi")):
        want = resample_spectrum(ref["wavelength"], np.asarray(ref[key]).ravel(),
                                 cfg.wavelengths_nm, cfg.fwhm_array_nm)
        np.testing.assert_allclose(got, want, rtol=3e-5)
    total = e_d * math.cos(math.radians(zenith)) + e_s
    np.testing.assert_allclose(sky["total_horizontal_w_m2_nm"], total, rtol=1e-12)
    np.testing.assert_allclose(sky["fraction"], e_s / total, rtol=1e-12)
    # the two flights have different skies (a higher sun: a smaller sky fraction)
    other = np.asarray(truth["flights"][1]["sky"]["fraction"])
    assert np.all(other < np.asarray(sky["fraction"]))


def test_the_rendering_uses_the_exact_trajectory_positions(real, truth):
    survey = load_survey(real / "survey.toml")
    swath = survey.swaths[0]
    cube = open_cube(swath.path)
    traj = read_trajectory_csv(swath.sensor.path, cube.lines)
    assert traj.shape == (cube.lines, 3)
    line_x = truth["swaths"][0]["line_start"][0]
    assert np.ptp(traj[:, 0]) > 1.2 and np.ptp(traj[:, 2]) > 0.5      # gently wavy
    assert np.max(np.abs(traj[:, 0] - line_x)) <= 0.8 + 1e-9
    geo = open_cube(real / "truth" / "swath-1_geometry.hdr").read_rows(0, cube.lines)
    nrm = open_cube(real / "truth" / "swath-1_normals.hdr").read_rows(0, cube.lines)
    cc, rr = np.meshgrid(np.arange(cube.samples) + 0.5, np.arange(cube.lines) + 0.5)
    x, y = cube.transform.pixel_to_map(cc, rr)
    p = np.stack([x.ravel(), y.ravel(), geo[..., 0].ravel().astype(np.float64)], -1)
    rows = np.repeat(np.arange(cube.lines), cube.samples)
    w_o = view_vectors_trajectory(p, rows, traj)
    n = nrm.reshape(-1, 3).astype(np.float64)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    elevation, azimuth = survey.flights[0].sun.angles_deg()
    e, a = math.radians(elevation), math.radians(azimuth)
    w_i = np.array([math.cos(e) * math.sin(a), math.cos(e) * math.cos(a), math.sin(e)])
    theta_i, theta_o, _ = frames.local_angles(np.broadcast_to(w_i, n.shape), w_o, n)
    g = geo.reshape(-1, 6)
    np.testing.assert_allclose(theta_o, g[:, 3], atol=2e-3)
    np.testing.assert_allclose(theta_i, g[:, 2], atol=2e-3)
    # the straight line would give other view angles
    d = np.stack([line_x - p[:, 0], np.zeros(len(p)), 550.0 - p[:, 2]], -1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    _, theta_line, _ = frames.local_angles(np.broadcast_to(w_i, n.shape), d, n)
    assert np.max(np.abs(theta_line - g[:, 3])) > 0.5


def test_the_cloud_has_holes_where_truth_lists_them(real, truth):
    cloud = read_point_cloud(real / "cloud.laz")
    world = cloud.xyz + cloud.origin
    holes = truth["holes"]
    assert 2 <= len(holes) <= 3
    normals = open_cube(real / "truth" / "swath-1_normals.hdr")
    nrm = normals.read_rows(0, normals.lines)
    flat_holes = 0
    for x0, y0, x1, y1 in holes:
        assert max(x1 - x0, y1 - y0) >= 4.0 and min(x1 - x0, y1 - y0) >= 3.0
        inside = ((world[:, 0] >= x0) & (world[:, 0] <= x1) & (world[:, 1] >= y0)
                  & (world[:, 1] <= y1))
        assert not inside.any()
        ring = ((world[:, 0] >= x0 - 1.0) & (world[:, 0] <= x1 + 1.0)
                & (world[:, 1] >= y0 - 1.0) & (world[:, 1] <= y1 + 1.0)) & ~inside
        area = (x1 - x0 + 2.0) * (y1 - y0 + 2.0) - (x1 - x0) * (y1 - y0)
        assert ring.sum() > 0.9 * area / 0.1 ** 2          # the cloud's density around it
        # is the hole on flat ground? (swath-1's truth normals over its footprint)
        c0, r0 = normals.transform.map_to_pixel(x0, y1)
        c1, r1 = normals.transform.map_to_pixel(x1, y0)
        block = nrm[max(int(r0), 0):int(r1), max(int(c0), 0):min(int(c1), normals.samples)]
        if block.size and np.all(block[..., 2] > 0.999999):
            flat_holes += 1
    assert flat_holes >= 1


def test_sky_truth_and_the_sky_view_rasters(real, truth):
    assert [f["sky"]["model"] for f in truth["flights"]] == ["physical", "physical"]
    for f in truth["flights"]:
        for key in ("direct_normal_w_m2_nm", "diffuse_horizontal_w_m2_nm", "fraction"):
            assert len(f["sky"][key]) == 200
    for entry in truth["swaths"]:
        sv = open_cube(real / "truth" / entry["skyview"])
        swath = open_cube(real / f"{entry['name']}.hdr")
        assert (sv.lines, sv.samples, sv.bands) == (swath.lines, swath.samples, 1)
        assert sv.transform == swath.transform
        v = sv.read_rows(0, sv.lines)[..., 0]
        n = open_cube(real / "truth" / entry["normals"]).read_rows(0, sv.lines)
        assert v.min() > 0.0 and np.all(v <= 0.5 * (1.0 + n[..., 2]) + 1e-6)
        labels = open_cube(real / "truth" / entry["labels"]).read_rows(0, sv.lines)[..., 0]
        assert np.median(v[labels == TURF]) > 0.85            # the open pitch
        assert np.percentile(v, 1) < 0.6                      # beside walls, under trees


def test_known_answers_on_horizontal_pavement(real, truth):
    """Noise off. Sunlit horizontal Lambertian pavement: R = a (1 - s (1 - V)); shadowed:
    R = a s V, with s the flight's sky fraction and V the truth sky-view factor. Swath-1 is
    radiance: R = pi L / (E_d cos(theta_sun) + E_s)."""
    albedo = np.asarray(truth["materials"][PAVEMENT - 1]["model"]["albedo"])
    bad = bad_band_mask(np.asarray(truth["wavelengths_nm"]))
    n_dark = 0
    for entry, flight in zip(truth["swaths"], truth["flights"]):
        cube = open_cube(real / f"{entry['name']}.hdr")
        data = cube.read_rows(0, cube.lines).astype(np.float64)
        if entry["product"]["quantity"] == "radiance":
            total = np.asarray(flight["sky"]["total_horizontal_w_m2_nm"])
            data = np.pi * data * 0.01 / total             # uW cm-2 -> W m-2, then R
            atol = 2e-4
        else:
            atol = 6e-5
        s = np.asarray(flight["sky"]["fraction"])
        v = open_cube(real / "truth" / entry["skyview"]).read_rows(0, cube.lines)[..., 0]
        n = open_cube(real / "truth" / entry["normals"]).read_rows(0, cube.lines)
        geo = open_cube(real / "truth" / entry["geometry"]).read_rows(0, cube.lines)
        lab = open_cube(real / "truth" / entry["labels"]).read_rows(0, cube.lines)[..., 0]
        ok = (lab == PAVEMENT) & (n[..., 2] > 0.999999) & ~np.isnan(data[..., 0])
        lit, dark = ok & (geo[..., 5] == 1), ok & (geo[..., 5] == 0)
        assert lit.sum() > 1000
        n_dark += dark.sum()
        want_lit = albedo[None, :] * (1.0 - s[None, :] * (1.0 - v[lit][:, None]))
        np.testing.assert_allclose(data[lit][:, ~bad], want_lit[:, ~bad], atol=atol)
        want_dark = albedo[None, :] * s[None, :] * v[dark][:, None]
        np.testing.assert_allclose(data[dark][:, ~bad], want_dark[:, ~bad], atol=atol)
    assert n_dark > 20


def test_every_pixel_is_the_rendered_reflectance(real):
    """Both encodings invert to the renderer's noise-free reflectance, every material."""
    flights = plan_flights(_cfg())
    bad = bad_band_mask(_cfg().wavelengths_nm)
    for fp in flights:
        swath = fp.renderer.swaths[0]
        clean = fp.renderer.render(swath, 64, 128, 1).clean.astype(np.float64)
        cube = open_cube(real / f"{swath.name}.hdr")
        data = cube.read_rows(64, 128).astype(np.float64)
        if swath.index == 0:
            data = np.pi * data * 0.01 / fp.renderer.sky_model.total
        ok = ~np.isnan(data[..., 0])
        assert ok.mean() > 0.99
        np.testing.assert_allclose(data[ok][:, ~bad], clean[ok][:, ~bad], atol=2e-4)


def test_realistic_noise_is_the_noise_model():
    cfg = SurveyConfig.preset("tiny", realistic=True)
    fp = plan_flights(cfg)[1]
    swath = fp.renderer.swaths[0]
    chunk = fp.renderer.render(swath, 0, 32, 0)
    noise = fp.renderer.noise[swath.index]
    z = (chunk.dn - chunk.clean * noise.gain[None]) / noise.sigma(chunk.clean,
                                                                  np.arange(swath.cols)[None, :])
    assert abs(float(np.mean(z))) < 0.01 and float(np.std(z)) == pytest.approx(1.0, abs=0.01)


def test_radiance_unit_is_validated(real, tmp_path):
    for f in real.iterdir():
        if f.is_file():
            shutil.copy(f, tmp_path / f.name)
    (tmp_path / "truth").mkdir()
    shutil.copy(real / "truth" / "truth.json", tmp_path / "truth" / "truth.json")
    text = (real / "survey.toml").read_text()
    assert load_survey(tmp_path / "survey.toml").swaths[0].radiance_unit == "uW cm-2 sr-1 nm-1"
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('radiance_unit = "uW cm-2 sr-1 nm-1"',
                                'radiance_unit = "W m-2 sr-1"'))
    with pytest.raises(InputError, match="radiance_unit 'W m-2 sr-1' is not supported"):
        load_survey(bad)
    bad.write_text(text.replace('quantity = "reflectance"',
                                'quantity = "reflectance"\nradiance_unit = "W m-2 sr-1 nm-1"'))
    with pytest.raises(InputError, match="'radiance_unit' is given for a reflectance swath"):
        load_survey(bad)
    plain = tmp_path / "plain.toml"
    plain.write_text(text.replace('radiance_unit = "uW cm-2 sr-1 nm-1"\n', ""))
    assert load_survey(plain).swaths[0].radiance_unit == "W m-2 sr-1 nm-1"


def test_sunlit_pixels_are_segmentable_with_spectral_python_sam(real, truth):
    """Spectral Python's SAM over the good bands, against the survey's references (library
    spectra interpolated to the bands; the 3 x 3 swath-pixel mean for the artificial grass)
    with the survey's thresholds: OA >= 0.98 on sunlit pixels (theta_i < 80 deg) of both
    swaths, the radiance swath taken as pi L / E_tot with the flight's truth irradiance."""
    import spectral

    from spectral_brdf.core.io.spectra import read_envi_library

    survey = load_survey(real / "survey.toml")
    lib = read_envi_library(real / "speclib.hdr")
    data = {}
    for entry, flight in zip(truth["swaths"], truth["flights"]):
        cube = open_cube(real / f"{entry['name']}.hdr")
        x = cube.read_rows(0, cube.lines).astype(np.float64)
        if entry["product"]["quantity"] == "radiance":
            x = np.pi * x * 0.01 / np.asarray(flight["sky"]["total_horizontal_w_m2_nm"])
        data[entry["name"]] = (cube, x)
    good = ~open_cube(survey.swaths[0].path).bad_bands
    refs = []
    for m in survey.materials:
        if m.reference.kind == "swath":
            cube, x = data[m.reference.swath]
            r, c = m.reference.row, m.reference.col
            refs.append(x[r - 1:r + 2, c - 1:c + 2].reshape(-1, x.shape[2]).mean(axis=0))
        else:
            refs.append(np.interp(cube.wavelengths_nm, lib.wavelengths_nm,
                                  lib.get(m.reference.spectrum).reflectance))
    refs = np.array(refs)[:, good]
    thr = np.array([m.threshold_rad for m in survey.materials])
    assert thr[4] == pytest.approx(0.14)                   # the zinc roof (see generate.py)
    for name, (cube, x) in data.items():
        lab = open_cube(real / "truth" / f"{name}_labels.hdr").read_rows(0, cube.lines)[..., 0]
        geo = open_cube(real / "truth" / f"{name}_geometry.hdr").read_rows(0, cube.lines)
        ok = ~np.isnan(x[..., 0])
        ang = spectral.spectral_angles(np.where(ok[..., None], x, 1.0)[..., good], refs)
        best = ang.argmin(axis=2)
        pred = np.where(np.take_along_axis(ang, best[..., None], 2)[..., 0] <= thr[best],
                        best + 1, 0)
        lit = ok & (geo[..., 5] == 1) & (geo[..., 2] < 80.0)
        oa = np.mean(pred[lit] == lab[lit])
        assert oa >= 0.98, (name, oa)


def test_without_pvlib_the_realistic_demo_is_one_line(tmp_path, monkeypatch, capsys):
    """pvlib is an optional extra (`synthetic`): without it `demo --realistic` says how to get
    it, exit 2, and writes nothing."""
    import sys

    from spectral_brdf.core import cli

    monkeypatch.setitem(sys.modules, "pvlib", None)      # `import pvlib` raises ImportError
    out = tmp_path / "demo"
    assert cli.main(["demo", str(out), "--realistic", "--size", "tiny"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs pvlib" in err[0] and "[synthetic]" in err[0]
    assert not out.exists()
