# SPDX-License-Identifier: GPL-3.0-or-later
"""Radiance swaths (core/radiance.py, core/io/irradiance.py, docs/SURVEY.md, CONVENTIONS.md).

The pipeline test builds a radiance twin of the tiny synthetic survey: every swath's
reflectance R (the generator lights sunlit pixels by the sun alone, so an empirical-line
sensor reads R) becomes radiance ``L = R E cos(theta_sun) / pi`` for an irradiance ``E``
that is linear in wavelength (so its Gaussian-SRF band value is its value at the band
centre, a known answer). Swath 1 is float32 BIP in W m-2 sr-1 nm-1, swath 2 uint16 BIL in
uW cm-2 sr-1 nm-1 with ENVI ``data gain values`` / ``data offset values``. The two surveys
must give the same labels and the same BRDF.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from spectral_brdf.core import bands, pipeline, radiometry
from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io import envi
from spectral_brdf.core.io.cube import open_cube
from spectral_brdf.core.io.irradiance import read_irradiance_csv
from spectral_brdf.core.io.survey import load_survey
from spectral_brdf.core.radiance import irradiance_on_bands, swath_radiometry
from spectral_brdf.core.results import read_material_brdf, read_summary
from spectral_brdf.core.synthetic.config import SurveyConfig
from spectral_brdf.core.synthetic.generate import generate_survey
from survey_edit import edited_survey


# --------------------------------------------------------------------------------------------
# Formulas and units


def test_apparent_reflectance_brdf_is_the_radiance_brdf():
    """brdf_from_reflectance(pi L / (E cos ts), cos ts, cos i) == L / (E cos i)."""
    rng = np.random.default_rng(0)
    L = rng.uniform(0.01, 0.4, size=(50, 6))
    E = rng.uniform(0.5, 2.0, size=6)
    cos_sun = math.sin(math.radians(37.0))
    cos_i = rng.uniform(0.1, 1.0, size=50)
    A = radiometry.apparent_reflectance(L, E, cos_sun)
    assert np.allclose(A, np.pi * L / (E * cos_sun), rtol=1e-6)
    via_a = radiometry.brdf_from_reflectance(A, cos_sun, cos_i)
    direct = radiometry.brdf_from_radiance(L, E, cos_i)
    assert np.allclose(via_a, direct, rtol=2e-6)
    assert np.allclose(direct, L / (E[None, :] * cos_i[:, None]), rtol=1e-6)
    # a horizontal Lambertian facet of albedo a, lit by the sun: A = a
    a = np.array([0.1, 0.5])
    L_lamb = a * np.array([1.3, 0.9]) * cos_sun / np.pi
    assert np.allclose(radiometry.apparent_reflectance(L_lamb[None], [1.3, 0.9], cos_sun), a)


def test_swath_radiometry_brdf_uses_the_radiance_formula(tmp_path):
    """SwathRadiometry.brdf of a radiance swath in uW cm-2 sr-1 nm-1 is
    brdf_from_radiance(L in W m-2 sr-1 nm-1, E, cos i), and SAM sees pi L / (E cos ts)."""
    csv = tmp_path / "E.csv"
    csv.write_text("wavelength_nm,irradiance\n400,1.0\n500,1.5\n600,1.2\n")
    cube = envi.write_envi(tmp_path / "c.hdr", np.zeros((1, 1, 3), np.float32),
                           wavelengths_nm=[450, 500, 550], fwhm_nm=[10, 10, 10])
    swath = type("S", (), {"quantity": "radiance", "radiance_unit": "uW cm-2 sr-1 nm-1",
                           "irradiance_csv": csv})()
    cos_sun = 0.8
    rad = swath_radiometry(swath, open_cube(cube), np.array([0, 1, 2]), cos_sun)
    assert rad.unit_factor == pytest.approx(0.01)
    L_uw = np.array([[10.0, 20.0, 30.0], [1.0, 2.0, 3.0]], np.float32)
    cos_i = np.array([0.5, 0.9])
    e = rad.irradiance_nm
    assert np.allclose(rad.brdf(L_uw, cos_i), radiometry.brdf_from_radiance(L_uw * 0.01, e,
                                                                             cos_i), rtol=1e-6)
    assert np.allclose(rad.reflectance(L_uw), np.pi * L_uw * 0.01 / (e * cos_sun), rtol=1e-6)
    assert rad.to_dict() == {"quantity": "radiance", "radiance_unit": "uW cm-2 sr-1 nm-1",
                             "irradiance_csv": str(csv)}


@pytest.mark.parametrize("text, name, factor", [
    ("W m-2 sr-1 nm-1", "W m-2 sr-1 nm-1", 1.0),
    ("W/m2/sr/nm", "W m-2 sr-1 nm-1", 1.0),
    ("W/(m^2 sr nm)", "W m-2 sr-1 nm-1", 1.0),
    ("\u00b5W cm-2 sr-1 nm-1", "uW cm-2 sr-1 nm-1", 0.01),   # micro sign
    ("\u03bcW/cm2/sr/nm", "uW cm-2 sr-1 nm-1", 0.01),        # Greek mu
    ("uW cm^-2 sr^-1 nm^-1", "uW cm-2 sr-1 nm-1", 0.01),
    ("W m-2 sr-1 um-1", "W m-2 sr-1 um-1", 1e-3),
    ("mW cm-2 sr-1 um-1", "mW cm-2 sr-1 um-1", 1e-2),
])
def test_radiance_units(text, name, factor):
    # 1 uW cm-2 = 1e-6 W / 1e-4 m2 = 0.01 W m-2; 1 um-1 = 1e-3 nm-1
    assert radiometry.radiance_unit(text) == (name, pytest.approx(factor))


@pytest.mark.parametrize("text", ["W m-2 nm-1", "DN", "MW m-2 sr-1 nm-1", "", "W m-2 sr-1 nm-1 x"])
def test_other_radiance_units_are_refused_with_the_list(text):
    with pytest.raises(ValueError, match='use one of "W m-2 sr-1 nm-1".*"uW cm-2 sr-1 nm-1"'):
        radiometry.radiance_unit(text)


# --------------------------------------------------------------------------------------------
# The irradiance CSV


@pytest.mark.parametrize("body, needle", [
    ("wavelength_nm,irradiance\n400,1.2\n400,x\n", "line 3: '400,x': 'x' is not a number"),
    ("wavelength_nm,irradiance\n400,1.2\n500,-0.1\n", "line 3: irradiance -0.1 is negative"),
    ("400,1.2\n500,nan\n", "is not a finite number"),
    ("400,1.2,3\n500,1\n", "has 3 columns"),
    ("wavelength_nm,irradiance\n400,1.2\n", "at least 2 wavelengths"),
    ("400,1.2\n400,1.3\n", "wavelength 400 nm appears twice"),
])
def test_bad_irradiance_csv(tmp_path, body, needle):
    p = tmp_path / "E.csv"
    p.write_text(body)
    with pytest.raises(InputError) as err:
        read_irradiance_csv(p)
    assert needle in str(err.value)
    assert str(err.value).startswith(str(p)) and "\n" not in str(err.value)


def test_irradiance_csv_micrometres_and_comments(tmp_path):
    p = tmp_path / "E.csv"
    p.write_text("# direct normal\nwavelength_um;E\n0.5;1.5\n0.4;1.0\n")
    s = read_irradiance_csv(p)
    assert np.allclose(s.wavelengths_nm, [400, 500]) and np.allclose(s.irradiance, [1.0, 1.5])


def test_irradiance_per_micrometre_and_implausible_peaks(tmp_path):
    """A column named per micrometre is divided by 1000; a spectrum whose peak no solar
    spectrum in W m-2 nm-1 has (W m-2 um-1 or uW cm-2 nm-1 unlabelled) is refused."""
    p = tmp_path / "E.csv"
    p.write_text("wavelength_nm,E (W m-2 \u00b5m-1)\n400,1500\n500,1800\n")
    assert np.allclose(read_irradiance_csv(p).irradiance, [1.5, 1.8])
    for body in ("wavelength_nm,irradiance\n400,1500\n500,1800\n",   # W m-2 um-1
                 "wavelength_nm,irradiance\n400,150\n500,180\n",      # uW cm-2 nm-1
                 "wavelength_nm,irradiance\n400,1.5e-4\n500,1.8e-4\n"):  # W cm-2 nm-1
        p.write_text(body)
        with pytest.raises(InputError, match=r"E.csv: the irradiance peaks at .*convert it"):
            read_irradiance_csv(p)


def test_irradiance_must_cover_the_bands_and_be_nonzero(tmp_path):
    p = tmp_path / "E.csv"
    p.write_text("wavelength_nm,irradiance\n450,1\n800,1\n")
    s = read_irradiance_csv(p)
    with pytest.raises(InputError, match=r"covers 450-800 nm; the bands used span 440-900 nm"):
        irradiance_on_bands(s, [440.0, 600.0, 900.0])
    p.write_text("wavelength_nm,irradiance\n400,1\n599,1\n600,0\n601,1\n1000,1\n")
    s = read_irradiance_csv(p)
    with pytest.raises(InputError, match="irradiance is zero in the band at 600 nm"):
        irradiance_on_bands(s, [500.0, 600.0, 700.0])  # linear interpolation: exactly 0
    # with the band response a narrow dip is part of the band's mean (not zero)
    e = irradiance_on_bands(s, [500.0, 600.0, 700.0], [6.0, 6.0, 6.0])
    assert e[0] == pytest.approx(1.0) and 0.5 < e[1] < 1.0


def test_linear_irradiance_keeps_its_band_centre_values(tmp_path):
    """The Gaussian SRF of a linear spectrum is its value at the band centre (known answer)."""
    p = tmp_path / "E.csv"
    wl = np.arange(380, 1001)
    p.write_text("wavelength_nm,irradiance\n" + "\n".join(f"{w},{_e_linear(w)!r}" for w in wl))
    bands_nm = np.linspace(440, 900, 17)
    e = irradiance_on_bands(read_irradiance_csv(p), bands_nm, np.full(17, 6.0))
    assert np.allclose(e, _e_linear(bands_nm), rtol=1e-9)


def _e_linear(wl_nm):
    return 1.0 + 1e-3 * (np.asarray(wl_nm, dtype=np.float64) - 400.0)


# --------------------------------------------------------------------------------------------
# The survey keys


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tiny-radiance")
    generate_survey(out, SurveyConfig.preset("tiny", seed=0, noise=True))
    return out


def test_survey_radiance_keys(tiny, tmp_path):
    csv = tmp_path / "E.csv"
    csv.write_text("wavelength_nm,irradiance\n400,1\n1000,1\n")

    def irradiance_on_reflectance(doc):
        doc["flight"][0]["swath"][0]["irradiance"] = {"csv": str(csv)}

    path = edited_survey(tiny, tmp_path / "a", irradiance_on_reflectance)
    with pytest.raises(InputError) as err:
        load_survey(path)
    assert str(err.value).startswith(str(path)) and "swath 'swath-1'" in str(err.value)
    assert "'irradiance' is given for a reflectance swath" in str(err.value)

    def unit_on_reflectance(doc):
        doc["flight"][0]["swath"][0]["radiance_unit"] = "W m-2 sr-1 nm-1"

    with pytest.raises(InputError, match="'radiance_unit' is given for a reflectance swath"):
        load_survey(edited_survey(tiny, tmp_path / "b", unit_on_reflectance))

    def radiance(unit):
        def edit(doc):
            s = doc["flight"][0]["swath"][0]
            s.update(quantity="radiance", irradiance={"csv": str(csv)})
            if unit is not None:
                s["radiance_unit"] = unit
        return edit

    sv = load_survey(edited_survey(tiny, tmp_path / "c", radiance(None)))
    assert sv.swaths[0].radiance_unit == "W m-2 sr-1 nm-1"
    assert sv.swaths[0].irradiance_csv == csv
    sv = load_survey(edited_survey(tiny, tmp_path / "d", radiance("\u00b5W/cm2/sr/nm")))
    assert sv.swaths[0].radiance_unit == "uW cm-2 sr-1 nm-1"
    with pytest.raises(InputError, match=r"swath 'swath-1': radiance_unit 'counts' is not "
                                         r"supported; use one of"):
        load_survey(edited_survey(tiny, tmp_path / "e", radiance("counts")))


# --------------------------------------------------------------------------------------------
# Radiance and reflectance twins of one scene


def _reference_pixel(tiny: Path, label: int):
    """A sunlit pixel of the true material ``label`` whose 3 x 3 neighbourhood is sunlit and of
    the same material (the middle one of those, by raster order): (swath, row, col)."""
    for swath in ("swath-1", "swath-2"):
        lab = open_cube(tiny / "truth" / f"{swath}_labels.hdr").read_all()[..., 0]
        geom = open_cube(tiny / "truth" / f"{swath}_geometry.hdr").read_all()
        ok = (lab == label) & (geom[..., 5] > 0.5)
        inner = ok.copy()
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                inner[1:-1, 1:-1] &= ok[1 + dr:ok.shape[0] - 1 + dr, 1 + dc:ok.shape[1] - 1 + dc]
        inner[[0, -1], :] = False
        inner[:, [0, -1]] = False
        rr, cc = np.nonzero(inner)
        if rr.size >= 20:
            k = rr.size // 2
            return swath, int(rr[k]), int(cc[k])
    raise AssertionError(f"no reference pixel for label {label}")


def _write_radiance_twin(src_hdr: Path, dst: Path, e_bands, cos_sun, unit: str) -> Path:
    cube = open_cube(src_hdr)
    k = (e_bands * cos_sun / np.pi).astype(np.float64)  # L = R E cos(ts) / pi
    common = dict(wavelengths_nm=cube.wavelengths_nm, fwhm_nm=cube.fwhm_nm,
                  map_info=cube.metadata["map_info"], lines=cube.lines)
    if unit == "W m-2 sr-1 nm-1":
        chunks = ((r0, (b * k).astype(np.float32)) for r0, b in cube.iter_row_chunks(40))
        return envi.write_envi(dst, chunks, interleave="bip", dtype=np.float32, **common)
    gain, offset = 1e-3, -0.5  # uW cm-2 sr-1 nm-1 = raw * gain + offset
    chunks = ((r0, np.clip(np.rint((b * k * 100.0 - offset) / gain), 0, 65535).astype(np.uint16))
              for r0, b in cube.iter_row_chunks(40))
    nb = cube.bands
    return envi.write_envi(dst, chunks, interleave="bil", dtype=np.uint16,
                           extra_fields={"data gain values": [gain] * nb,
                                         "data offset values": [offset] * nb}, **common)


@pytest.fixture(scope="module")
def twins(tiny, tmp_path_factory):
    """Reflectance and radiance runs of the tiny survey; material 3 (grey pavement) takes its
    reference from swath pixels in both, so a radiance swath-pixel reference is tested too."""
    base = tmp_path_factory.mktemp("twins")
    survey = load_survey(tiny / "survey.toml")
    cube = open_cube(tiny / "swath-1.hdr")
    csv = base / "E.csv"
    wl = np.arange(380, 1001)
    csv.write_text("wavelength_nm,irradiance\n" + "\n".join(f"{w},{_e_linear(w)!r}" for w in wl))
    band_idx = bands.swath_bands(survey, survey.swaths[0], cube)[0]
    assert band_idx.size == cube.bands  # the twins use every band: E is needed on all of them
    e_bands = _e_linear(cube.wavelengths_nm)
    el = survey.flights[0].sun.elevation_deg
    cos_sun = math.sin(math.radians(el))
    units = {"swath-1": "W m-2 sr-1 nm-1", "swath-2": "uW cm-2 sr-1 nm-1"}
    paths = {name: _write_radiance_twin(tiny / f"{name}.hdr", base / f"{name}-L.hdr", e_bands,
                                        cos_sun, unit) for name, unit in units.items()}
    ref_swath, row, col = _reference_pixel(tiny, 3)

    def swath_reference(doc):
        doc["material"][2]["reference"] = {"swath": ref_swath, "row": row, "col": col,
                                           "radius_px": 1}

    def radiance(doc):
        swath_reference(doc)
        for s in doc["flight"][0]["swath"]:
            s.update(path=str(paths[s["name"]]), quantity="radiance",
                     irradiance={"csv": str(csv)}, radiance_unit=units[s["name"]])

    runs = {}
    for kind, edit in (("reflectance", swath_reference), ("radiance", radiance)):
        path = edited_survey(tiny, base / kind, edit)
        out = base / f"{kind}-results"
        runs[kind] = {"summary": pipeline.run_survey(path, out), "out": out, "survey": path}
    return runs


def test_radiance_twin_segments_the_same_pixels(twins):
    refl, rad = twins["reflectance"], twins["radiance"]
    for s_refl, s_rad in zip(refl["summary"]["swaths"], rad["summary"]["swaths"]):
        c_refl, c_rad = np.array(s_refl["segmented"]), np.array(s_rad["segmented"])
        assert c_refl.sum() > 100_000  # the reflectance run labels nearly every pixel
        assert np.abs(c_rad - c_refl).max() <= max(5, 1e-3 * c_refl.max()), (c_refl, c_rad)
        lab_refl = open_cube(refl["out"] / "labels" / f"{s_refl['name']}_labels.hdr").read_all()
        lab_rad = open_cube(rad["out"] / "labels" / f"{s_rad['name']}_labels.hdr").read_all()
        assert np.mean(lab_refl == lab_rad) > 0.999
    # the swath-pixel reference (grey pavement) finds its pixels in the radiance survey too
    pavement = [m for m in rad["summary"]["materials"] if m["name"] == "grey pavement"][0]
    assert pavement["samples_segmented"] > 20_000


def test_radiance_twin_gives_the_same_brdf(twins):
    refl, rad = twins["reflectance"], twins["radiance"]
    for m_refl, m_rad in zip(refl["summary"]["materials"], rad["summary"]["materials"]):
        if not m_refl["samples_used"]:
            continue
        a = read_material_brdf(refl["out"] / "materials" / m_refl["slug"] / "brdf.npz")
        b = read_material_brdf(rad["out"] / "materials" / m_rad["slug"] / "brdf.npz")
        assert np.array_equal(a["wavelengths_nm"], b["wavelengths_nm"])
        both = (a["count"] >= 10) & (b["count"] >= 10)
        assert both.sum() >= 5
        ma, mb = a["mean"][both], b["mean"][both]
        rel = np.abs(mb - ma) / np.abs(ma)
        assert np.median(rel) < 1e-3, m_refl["name"]
        # per material: the band-and-cell mean BRDF agrees within 0.5 %
        assert abs(mb.mean() / ma.mean() - 1.0) < 0.005, m_refl["name"]
    # against the truth, the radiance run is as good as the reflectance run
    e_refl = refl["summary"]["validation"]["brdf"]["median_relative_error"]
    e_rad = rad["summary"]["validation"]["brdf"]["median_relative_error"]
    assert e_rad < 0.02 and abs(e_rad - e_refl) < 0.002


def test_summary_records_the_radiometry(twins):
    s = read_summary(twins["radiance"]["out"])
    by_name = {w["name"]: w for w in s["swaths"]}
    assert by_name["swath-1"]["quantity"] == "radiance"
    assert by_name["swath-1"]["radiance_unit"] == "W m-2 sr-1 nm-1"
    assert by_name["swath-2"]["radiance_unit"] == "uW cm-2 sr-1 nm-1"
    assert Path(by_name["swath-2"]["irradiance_csv"]).name == "E.csv"
    r = read_summary(twins["reflectance"]["out"])
    assert r["swaths"][0]["quantity"] == "reflectance" and "radiance_unit" not in r["swaths"][0]


def test_segment_survey_converts_radiance(twins):
    """The Blender segment operator's stage sees the same labels as the run."""
    seg = pipeline.segment_survey(twins["radiance"]["survey"])
    for s in twins["radiance"]["summary"]["swaths"]:
        assert seg[s["name"]].counts.tolist() == s["segmented"]


@pytest.mark.parametrize("body, needle", [
    ("wavelength_nm,irradiance\n380,1.2\n400,x\n1000,1.0\n", "line 3: '400,x': 'x' is not a number"),
    ("wavelength_nm,irradiance\n380,1.2\n700,-1\n1000,1.0\n", "irradiance -1 is negative"),
    ("wavelength_nm,irradiance\n450,1.2\n1000,1.0\n", "covers 450-1000 nm; the bands used span 440-900 nm"),
    ("wavelength_nm,irradiance\n380,1.2\n639,1.2\n640,0\n690,0\n691,1.2\n1000,1.0\n",
     "the irradiance is zero in the band at 652.663 nm"),
])
def test_run_refuses_a_bad_irradiance_csv(tiny, tmp_path, body, needle):
    """The command line: exit 2, one line naming the CSV, no results folder."""
    import contextlib
    import io

    from spectral_brdf.core import cli

    csv = tmp_path / "E.csv"
    csv.write_text(body)

    def edit(doc):
        doc["flight"][0]["swath"] = doc["flight"][0]["swath"][:1]
        doc["flight"][0]["swath"][0].update(quantity="radiance", irradiance={"csv": str(csv)})

    survey = edited_survey(tiny, tmp_path / "s", edit)
    out = tmp_path / "results"
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        status = cli.main(["run", str(survey), "--out", str(out)])
    message = err.getvalue().strip().splitlines()[-1]
    assert status == 2 and "Traceback" not in err.getvalue()
    assert str(csv) in message and needle in message, message
    assert not out.exists()
