# SPDX-License-Identifier: GPL-3.0-or-later
"""Spectral libraries and text spectra against Spectral Python and the libraries' own CSVs."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import spectral.io.envi as spy_envi
from spectral.database.ecostress import read_ecostress_file

from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io import spectra
from spectral_brdf.core.io.spectra import SpectralLibrary, Spectrum

BERLIN = "berlin-urban-speclib/library_berlin"
GAMS_LIB = "gamsberg-envi-cube-and-speclib/gamsberg_field_library"


def test_berlin_library_75_named_spectra_x10000(shared_data):
    lib = spectra.read_envi_library(shared_data / f"{BERLIN}.sli")
    with open(shared_data / f"{BERLIN}.csv", newline="") as fh:
        names = [row["spectra names"] for row in csv.DictReader(fh)]
    assert len(names) == 75 and lib.names == tuple(names)
    assert lib.reflectance.shape == (75, 177)
    assert lib.wavelengths_nm[0] == pytest.approx(460.0) and lib.wavelengths_nm[-1] == pytest.approx(2409.0)
    assert lib.fwhm_nm.shape == (177,)
    # the header does not give a scale factor; its z plot title says [*10000]
    assert "10000" in lib.scale_rule and "reflectance [*10000]" in lib.scale_rule
    spy = spy_envi.open(str(shared_data / f"{BERLIN}.hdr"), str(shared_data / f"{BERLIN}.sli"))
    assert np.array_equal(lib.reflectance, spy.spectra / 10000.0)
    assert np.allclose(lib.wavelengths_nm, np.asarray(spy.bands.centers) * 1000.0)
    assert 0.0 < lib.reflectance.min() and lib.reflectance.max() < 0.7  # 29..6786 / 10000
    tile = lib.get("red clay tile 1")
    assert isinstance(tile, Spectrum) and np.array_equal(tile.reflectance, lib.reflectance[0])
    # red clay tile: reflectance rises from blue to red
    wl = lib.wavelengths_nm
    assert tile.reflectance[np.argmin(abs(wl - 650))] > 2 * tile.reflectance[np.argmin(abs(wl - 470))]


def test_unknown_name_names_library_and_name(shared_data):
    lib = spectra.read_envi_library(shared_data / f"{BERLIN}.hdr")
    with pytest.raises(InputError) as err:
        lib.get("red roof tile")
    msg = str(err.value)
    assert "library_berlin.hdr" in msg and "'red roof tile'" in msg and "\n" not in msg


def test_gamsberg_library_27_spectra(shared_data):
    lib = spectra.read_envi_library(shared_data / f"{GAMS_LIB}.hdr")
    assert len(lib) == 27 and lib.reflectance.shape == (27, 2151)
    assert lib.wavelengths_nm[0] == 350.0 and lib.wavelengths_nm[-1] == 2500.0
    assert lib.scale_rule == "reflectance scale factor = 1"
    with open(shared_data / "gamsberg-envi-cube-and-speclib/gamesberg_field_library_color_mod.csv",
              newline="") as fh:
        names = [row["Name"] for row in csv.DictReader(fh)]
    assert lib.names == tuple(names)
    spy = spy_envi.open(str(shared_data / f"{GAMS_LIB}.hdr"), str(shared_data / GAMS_LIB))
    assert np.array_equal(lib.reflectance, spy.spectra)
    assert lib.reflectance.max() == pytest.approx(0.5859, abs=1e-4)


@pytest.mark.parametrize("name,n,first_nm,last_nm,title", [
    ("a", 561, 300.0, 15000.0, "Construction  Concrete"),
    ("b", 2151, 350.0, 2500.0, "lichen off trees"),
    ("c", 2151, 350.0, 2500.0, None),
])
def test_ecostress_against_spectral_python(shared_data, name, n, first_nm, last_nm, title):
    path = shared_data / f"ecostress-spectra/{name}.spectrum.txt"
    s = spectra.read_ecostress(path)
    peer = read_ecostress_file(str(path))
    assert s.wavelengths_nm.size == n == len(peer.x)
    assert s.wavelengths_nm[0] == pytest.approx(first_nm) and s.wavelengths_nm[-1] == pytest.approx(last_nm)
    assert np.allclose(s.wavelengths_nm, np.asarray(peer.x) * 1000.0)
    assert np.allclose(s.reflectance, np.asarray(peer.y) / 100.0)  # percent
    assert "percent" in s.scale_rule
    assert s.name == peer.sample["name"]
    if title:
        assert s.name == title
    assert 0.0 <= s.reflectance.min() and s.reflectance.max() < 1.0
    assert spectra.read_spectrum(path).name == s.name  # content dispatch


def test_maple_leaf_red_edge(shared_data):
    s = spectra.read_ecostress(shared_data / "ecostress-spectra/c.spectrum.txt")
    r = lambda nm: s.reflectance[np.argmin(abs(s.wavelengths_nm - nm))]  # noqa: E731
    assert "acer" in s.metadata.get("genus", "").lower() or "acer" in s.name.lower()
    assert r(850) > 3 * r(670)  # vegetation: NIR plateau far above red absorption


def test_envi_library_round_trip_and_peer(tmp_path, shared_data):
    src = spectra.read_envi_library(shared_data / f"{BERLIN}.hdr")
    sub = SpectralLibrary(src.names[:5], src.wavelengths_nm, src.reflectance[:5], src.fwhm_nm)
    hdr = spectra.write_envi_library(tmp_path / "mine.sli", sub)
    assert hdr == tmp_path / "mine.hdr"
    back = spectra.read_envi_library(tmp_path / "mine.sli")
    assert back.names == sub.names
    assert np.array_equal(back.reflectance, sub.reflectance)
    assert np.array_equal(back.wavelengths_nm, sub.wavelengths_nm)
    assert np.array_equal(back.fwhm_nm, sub.fwhm_nm)
    assert back.scale_rule == "reflectance scale factor = 1"
    peer = spy_envi.open(str(hdr), str(tmp_path / "mine.sli"))
    assert list(peer.names) == list(sub.names) and np.array_equal(peer.spectra, sub.reflectance)
    f32 = spectra.write_envi_library(tmp_path / "f32.hdr", sub, dtype=np.float32)
    assert np.allclose(spectra.read_envi_library(f32).reflectance, sub.reflectance, rtol=1e-7)


def test_csv_round_trip_and_rules(tmp_path):
    wl = np.linspace(400.0, 2500.0, 211)
    s = Spectrum("grey panel", wl, 0.25 + 0.1 * np.sin(wl / 300.0))
    path = spectra.write_csv_spectrum(tmp_path / "panel.csv", s)
    back = spectra.read_csv_spectrum(path)
    assert np.array_equal(back.wavelengths_nm, wl) and np.array_equal(back.reflectance, s.reflectance)
    assert back.name == "panel"
    # no header, micrometres and percent, whitespace separated, descending order
    (tmp_path / "um.txt").write_text("2.0 50\n1.0 25\n0.5 12.5\n")
    t = spectra.read_csv_spectrum(tmp_path / "um.txt")
    assert np.array_equal(t.wavelengths_nm, [500.0, 1000.0, 2000.0])
    assert np.array_equal(t.reflectance, [0.125, 0.25, 0.5]) and "percent" in t.scale_rule
    # header hints: nm column, x10000 column, semicolons
    (tmp_path / "h.csv").write_text("lambda_nm;refl x10000\n500;1200\n600;1300\n")
    h = spectra.read_csv_spectrum(tmp_path / "h.csv")
    assert np.array_equal(h.reflectance, [0.12, 0.13]) and "x10000" in h.scale_rule
    (tmp_path / "bad.csv").write_text("1,2,3\n4,5,6\n")
    with pytest.raises(InputError, match="2 columns"):
        spectra.read_csv_spectrum(tmp_path / "bad.csv")


def test_reflectance_scale_rules():
    assert spectra.reflectance_scale([0.1, 0.9])[0] == 1.0
    assert spectra.reflectance_scale([3.0, 60.0])[0] == 100.0
    assert spectra.reflectance_scale([29.0, 6786.0])[0] == 10000.0
    assert spectra.reflectance_scale([0.1], hint="reflectance [*10000]")[0] == 10000.0
    assert spectra.reflectance_scale([0.1], hint="Reflectance (percent)")[0] == 100.0
    assert spectra.reflectance_scale([5000.0], factor=1.0)[0] == 1.0
