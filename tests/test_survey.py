# SPDX-License-Identifier: GPL-3.0-or-later
"""survey.toml: parsing, path resolution, defaults and every validation message."""

from __future__ import annotations

import dataclasses
import datetime as dt
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest

from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io.survey import (BrdfSettings, SensorLine, SensorTrajectory, load_survey,
                                          slug)

REPO = Path(__file__).resolve().parents[1]

BASE = """\
[survey]
name = "campus demo"
crs = "EPSG:32629"

[point_cloud]
path = "cloud.laz"

[[flight]]
name = "morning"
sun = { elevation_deg = 54.62, azimuth_deg = 137.51 }

[[flight.swath]]
name = "swath-1"
path = "swath1.hdr"
quantity = "reflectance"
sensor = { line_start = [600010.0, 4500020.0], line_end = [600090.0, 4500020.0], altitude_m = 560.0 }

[[flight]]
name = "noon"
sun = { time_utc = "2021-07-14T11:20:00Z", latitude_deg = 41.29, longitude_deg = -7.74 }

[[flight.swath]]
name = "swath-2"
path = "data/swath2.hdr"
quantity = "radiance"
irradiance = { csv = "E.csv" }
sensor = { trajectory = "traj.csv" }

[[material]]
name = "red roof tile"
threshold_rad = 0.12
reference = { library = "speclib.sli", spectrum = "red clay tile 1" }
display_color = [0.55, 0.20, 0.12]

[[material]]
name = "ceramic tile"
threshold_rad = 0.2
reference = { csv = "tile.csv" }

[[material]]
name = "grey pavement"
threshold_rad = 0.25
reference = { swath = "swath-1", row = 120, col = 340, radius_px = 1 }

[brdf]
band_range_nm = [440.0, 900.0]
theta_i_edges_deg = [0, 20, 40, 60, 80]
theta_o_bins = 16
phi_o_bins = 16

[truth]
path = "truth/truth.json"
"""

DUMMY_FILES = ("cloud.laz", "swath1.hdr", "data/swath2.hdr", "E.csv", "traj.csv", "speclib.sli",
               "tile.csv", "truth/truth.json")


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    for name in DUMMY_FILES:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("x")
    return tmp_path


def write(folder: Path, text: str) -> str:
    path = folder / "survey.toml"
    path.write_text(text, encoding="utf-8")
    return str(path)


def edit(old: str, new: str, text: str = BASE) -> str:
    assert text.count(old) == 1, old
    return text.replace(old, new)


def error_of(folder: Path, text: str) -> str:
    path = write(folder, text)
    with pytest.raises(InputError) as info:
        load_survey(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: "), message
    return message[len(path) + 2:]


def test_full_survey_values_and_paths(folder: Path):
    s = load_survey(write(folder, BASE))
    assert s.path == folder / "survey.toml"
    assert (s.name, s.crs) == ("campus demo", "EPSG:32629")
    assert s.point_cloud.path == folder / "cloud.laz"
    assert [f.name for f in s.flights] == ["morning", "noon"]
    assert [w.name for w in s.swaths] == ["swath-1", "swath-2"]

    morning, noon = s.flights
    assert (morning.sun.elevation_deg, morning.sun.azimuth_deg) == (54.62, 137.51)
    assert morning.sun.time_utc is None and not morning.sun.has_time
    assert noon.sun.time_utc == dt.datetime(2021, 7, 14, 11, 20, tzinfo=dt.timezone.utc)
    assert noon.sun.elevation_deg is None and noon.sun.has_time

    line = s.swath("swath-1").sensor
    assert isinstance(line, SensorLine)
    assert line.line_start_xy == (600010.0, 4500020.0) and line.altitude_m == 560.0
    sw2 = s.swath("swath-2")
    assert sw2.path == folder / "data" / "swath2.hdr"  # relative to the survey file
    assert sw2.quantity == "radiance" and sw2.irradiance_csv == folder / "E.csv"
    assert isinstance(sw2.sensor, SensorTrajectory) and sw2.sensor.path == folder / "traj.csv"
    assert s.flight_of("swath-2").name == "noon" and sw2.flight == "noon"

    tile, ceramic, pavement = s.materials
    assert [m.label for m in s.materials] == [1, 2, 3]
    assert tile.slug == "red-roof-tile"
    assert tile.reference.kind == "library" and tile.reference.library == folder / "speclib.sli"
    assert tile.reference.spectrum == "red clay tile 1"
    assert tile.display_color == (0.55, 0.20, 0.12)
    assert ceramic.reference.kind == "csv" and ceramic.reference.csv == folder / "tile.csv"
    assert ceramic.display_color is None
    ref = pavement.reference
    assert (ref.kind, ref.swath, ref.row, ref.col, ref.radius_px) == ("swath", "swath-1", 120, 340, 1)
    assert s.material("grey pavement") is pavement

    assert s.brdf.band_range_nm == (440.0, 900.0)
    assert s.brdf.theta_i_edges_deg == (0.0, 20.0, 40.0, 60.0, 80.0)
    np.testing.assert_array_equal(s.brdf.theta_o_edges_deg, np.arange(17) * 5.625)
    np.testing.assert_array_equal(s.brdf.phi_o_edges_deg, np.arange(17) * 22.5)
    assert s.truth.path == folder / "truth" / "truth.json"

    with pytest.raises(dataclasses.FrozenInstanceError):
        s.name = "other"  # type: ignore[misc]


def test_time_sun_position_matches_hand_computation(folder: Path):
    """Noon flight: declination ~21.6 deg on 14 July; local solar noon at 7.74 W is ~12:37 UTC,
    so at 11:20 the hour angle is ~-19 deg and sin e = sin(41.29) sin(21.6) + cos(41.29)
    cos(21.6) cos(19) = 0.903, e = 64.6 deg, with the sun in the south-east (azimuth ~140)."""
    s = load_survey(write(folder, BASE))
    elevation, azimuth = s.flights[1].sun.angles_deg()
    assert abs(elevation - 64.6) < 1.0
    assert 120.0 < azimuth < 160.0
    assert s.flights[0].sun.angles_deg() == (54.62, 137.51)


def test_both_sun_forms_are_kept_and_toml_datetimes_accepted(folder: Path):
    text = edit('sun = { elevation_deg = 54.62, azimuth_deg = 137.51 }',
                'sun = { elevation_deg = 54.62, azimuth_deg = -30.0, '
                'time_utc = 2021-07-14T10:20:00+01:00, latitude_deg = 41.29, longitude_deg = -7.74 }')
    sun = load_survey(write(folder, text)).flights[0].sun
    assert sun.elevation_deg == 54.62 and sun.azimuth_deg == 330.0  # compass, modulo 360
    assert sun.time_utc == dt.datetime(2021, 7, 14, 9, 20, tzinfo=dt.timezone.utc)
    assert (sun.latitude_deg, sun.longitude_deg) == (41.29, -7.74)


def test_minimal_survey_defaults(folder: Path):
    text = """
[point_cloud]
path = "cloud.laz"
[[flight]]
sun = { elevation_deg = 30, azimuth_deg = 180 }
[[flight.swath]]
path = "swath1.hdr"
sensor = { line_start = [0, 0], line_end = [10, 0], altitude_m = 100 }
[[material]]
name = "Tuile rouge é"
threshold_rad = 0.1
reference = { swath = "swath1", row = 0, col = 0 }
"""
    s = load_survey(write(folder, text))
    assert s.name == "survey" and s.crs is None and s.truth is None
    assert s.flights[0].name == "flight-1"
    sw = s.swaths[0]
    assert sw.name == "swath1" and sw.quantity == "reflectance" and sw.irradiance_csv is None
    assert s.materials[0].reference.radius_px == 0
    assert s.materials[0].slug == "tuile-rouge-e"
    assert s.brdf == BrdfSettings()
    b = s.brdf
    assert (b.band_range_nm, b.theta_i_edges_deg, b.theta_o_bins, b.phi_o_bins) == \
        (None, (0.0, 20.0, 40.0, 60.0, 80.0), 16, 16)
    assert (b.bad_bands, b.knn, b.report_band_nm, b.min_cell_samples) == ((), 30, 661.0, 10)


def test_docs_survey_example_is_valid(tmp_path: Path):
    """The example in docs/SURVEY.md loads (with empty stand-ins for the files it names)."""
    doc = (REPO / "docs" / "SURVEY.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```toml\n(.*?)```", doc, flags=re.S)
    assert blocks, "docs/SURVEY.md has no toml example"
    for k, block in enumerate(blocks):
        folder = tmp_path / f"example{k}"
        folder.mkdir()
        for name in re.findall(r'\b(?:path|csv|library|trajectory)\s*=\s*"([^"]+)"', block):
            (folder / name).parent.mkdir(parents=True, exist_ok=True)
            (folder / name).write_text("x")
        s = load_survey(write(folder, block))
        assert s.materials and s.swaths


def test_real_data_files_resolved_relative_to_survey(tmp_path: Path, shared_data: Path):
    here = tmp_path / "project" / "surveys"
    here.mkdir(parents=True)

    def rel(p: Path) -> str:
        return os.path.relpath(p, here)

    cloud = shared_data / "autzen-lidar-rgb" / "autzen_trim.laz"
    cube = shared_data / "gamsberg-envi-cube-and-speclib" / "cubus_gamsberg_subset.hdr"
    lib = shared_data / "berlin-urban-speclib" / "library_berlin.sli"
    spectrum = shared_data / "ecostress-spectra" / "a.spectrum.txt"
    text = f"""
[point_cloud]
path = "{rel(cloud)}"
[[flight]]
name = "f"
sun = {{ elevation_deg = 54.62, azimuth_deg = 137.51 }}
[[flight.swath]]
name = "gamsberg"
path = "{rel(cube)}"
sensor = {{ line_start = [0, 0], line_end = [0, 100], altitude_m = 560 }}
[[material]]
name = "red clay tile"
threshold_rad = 0.12
reference = {{ library = "{rel(lib)}", spectrum = "red clay tile 1" }}
[[material]]
name = "concrete"
threshold_rad = 0.2
reference = {{ csv = "{rel(spectrum)}" }}
"""
    s = load_survey(write(here, text))
    assert s.point_cloud.path.samefile(cloud)
    assert s.swath("gamsberg").path.samefile(cube)
    assert s.materials[0].reference.library.samefile(lib)
    assert s.materials[1].reference.csv.samefile(spectrum)
    assert all(p.is_absolute() for p in (s.point_cloud.path, s.swath("gamsberg").path))


@pytest.mark.parametrize("old, new, expected", [
    # the brief's example, exactly
    ("threshold_rad = 0.12", "threshold_rad = 2.0",
     "material 'red roof tile': threshold_rad 2.0 is outside (0, pi/2]"),
    ("threshold_rad = 0.12", "threshold_rad = 0", "threshold_rad 0.0 is outside (0, pi/2]"),
    ("threshold_rad = 0.12", 'threshold_rad = "0.12"', "threshold_rad must be a number, not '0.12'"),
    ('path = "cloud.laz"', 'path = "missing.laz"', "point_cloud: path 'missing.laz' does not exist"),
    ('path = "swath1.hdr"', 'path = "nope.hdr"', "flight 'morning': swath 'swath-1': path 'nope.hdr' does not exist"),
    ('library = "speclib.sli"', 'library = "lib2.sli"', "material 'red roof tile': reference: library 'lib2.sli' does not exist"),
    ('csv = "tile.csv"', 'csv = "t2.csv"', "material 'ceramic tile': reference: csv 't2.csv' does not exist"),
    ('csv = "E.csv"', 'csv = "E2.csv"', "swath 'swath-2': irradiance: csv 'E2.csv' does not exist"),
    ('trajectory = "traj.csv"', 'trajectory = "t.csv"', "sensor: trajectory 't.csv' does not exist"),
    ('path = "truth/truth.json"', 'path = "truth/none.json"', "truth: path 'truth/none.json' does not exist"),
    # a folder where a file is meant fails here, not later in a reader
    ('path = "swath1.hdr"', 'path = "data"', "flight 'morning': swath 'swath-1': path 'data' is a folder, not a file"),
    ('path = "truth/truth.json"', 'path = "truth"', "truth: path 'truth' is a folder, not a file"),
    ('quantity = "reflectance"', 'quantitty = "reflectance"', "swath 1: unknown key 'quantitty' (did you mean 'quantity'?)"),
    ('quantity = "reflectance"', 'quantity = "reflektance"', "quantity 'reflektance' is not one of 'reflectance', 'radiance' (did you mean 'reflectance'?)"),
    ("[brdf]", "[brfd]", "unknown section 'brfd' (did you mean 'brdf'?)"),
    ("theta_o_bins = 16", "theta_o_bin = 16", "brdf: unknown key 'theta_o_bin' (did you mean 'theta_o_bins'?)"),
    ('spectrum = "red clay tile 1"', 'spectra = "red clay tile 1"', "reference: unknown key 'spectra' (did you mean 'spectrum'?)"),
    ("elevation_deg = 54.62,", "elevaton_deg = 54.62,", "sun: unknown key 'elevaton_deg' (did you mean 'elevation_deg'?)"),
    ("theta_i_edges_deg = [0, 20, 40, 60, 80]", "theta_i_edges_deg = [0, 40, 20, 60]", "brdf: theta_i_edges_deg [0, 40, 20, 60] is not increasing"),
    ("theta_i_edges_deg = [0, 20, 40, 60, 80]", "theta_i_edges_deg = [0, 20, 20, 60]", "is not increasing"),
    ("theta_i_edges_deg = [0, 20, 40, 60, 80]", "theta_i_edges_deg = [0, 45, 100]", "brdf: theta_i_edges_deg [0, 45, 100] is outside 0-90"),
    ("theta_i_edges_deg = [0, 20, 40, 60, 80]", "theta_i_edges_deg = [-10, 45]", "is outside 0-90"),
    ("theta_i_edges_deg = [0, 20, 40, 60, 80]", "theta_i_edges_deg = [45]", "needs at least two edges"),
    ("theta_o_bins = 16", "theta_o_bins = 0", "brdf: theta_o_bins 0 must be at least 1"),
    ("phi_o_bins = 16", "phi_o_bins = -4", "brdf: phi_o_bins -4 must be at least 1"),
    ("phi_o_bins = 16", "phi_o_bins = 16.5", "brdf: phi_o_bins must be an integer, not 16.5"),
    ("phi_o_bins = 16", "phi_o_bins = true", "brdf: phi_o_bins must be an integer, not True"),
    ("phi_o_bins = 16", "phi_o_bins = 1600", "brdf: phi_o_bins 1600 is finer than 1 deg (at most 360)"),
    ("theta_o_bins = 16", "theta_o_bins = 91", "brdf: theta_o_bins 91 is finer than 1 deg (at most 90)"),
    ("phi_o_bins = 16", "knn = 2", "brdf: knn 2 must be at least 3"),
    ("phi_o_bins = 16", "bad_bands = [3, -1]", "brdf: bad_bands -1 must be at least 0"),
    ("band_range_nm = [440.0, 900.0]", "band_range_nm = [900.0, 440.0]", "band_range_nm [900, 440] must be two increasing"),
    ("elevation_deg = 54.62", "elevation_deg = -5.0", "flight 'morning': sun: elevation_deg -5 is not above 0: the sun is below the horizon"),
    ("elevation_deg = 54.62", "elevation_deg = 0", "the sun is below the horizon"),
    ("elevation_deg = 54.62", "elevation_deg = 95", "elevation_deg 95 is above 90"),
    ("elevation_deg = 54.62, azimuth_deg = 137.51", "elevation_deg = 54.62", "sun: missing key 'azimuth_deg'"),
    ('time_utc = "2021-07-14T11:20:00Z"', 'time_utc = "2021-07-14T23:20:00Z"', "flight 'noon': sun: at time_utc 2021-07-14T23:20:00+00:00 the sun elevation is"),
    ('time_utc = "2021-07-14T11:20:00Z"', 'time_utc = "14/07/2021 11:20"', "time_utc '14/07/2021 11:20' is not an ISO 8601 date and time"),
    ("latitude_deg = 41.29", "latitude_deg = 141.29", "latitude_deg 141.29 is outside -90 to 90"),
    ('swath = "swath-1", row', 'swath = "swath_1", row', "material 'grey pavement': reference: swath 'swath_1' is not a swath of this survey (did you mean 'swath-1'?); swaths: 'swath-1', 'swath-2'"),
    ("row = 120,", "row = -1,", "reference: row -1 must be at least 0"),
    ('{ csv = "tile.csv" }', '{ csv = "tile.csv", spectrum = "x" }', "key 'spectrum' does not belong to a csv reference"),
    ('{ csv = "tile.csv" }', '{ csv = "tile.csv", library = "speclib.sli" }', "give exactly one of"),
    ('name = "ceramic tile"', 'name = "red roof tile"', "two materials are named 'red roof tile'"),
    ('name = "ceramic tile"', 'name = "Red Roof-Tile"', "materials 'red roof tile' and 'Red Roof-Tile' share the folder name 'red-roof-tile'"),
    ('name = "swath-2"', 'name = "swath-1"', "two swaths are named 'swath-1'"),
    ('name = "noon"', 'name = "morning"', "two flights are named 'morning'"),
    ('name = "ceramic tile"', 'name = "???"', "material '???': the name needs at least one letter or digit"),
    ('irradiance = { csv = "E.csv" }\n', "", "flight 'noon': swath 'swath-2': quantity 'radiance' needs the solar irradiance"),
    ('trajectory = "traj.csv"', 'trajectory = "traj.csv", altitude_m = 5', "give either trajectory or line_start/line_end/altitude_m, not both"),
    ("line_end = [600090.0, 4500020.0]", "line_end = [600010.0, 4500020.0]", "line_start and line_end are the same point"),
    ("line_end = [600090.0, 4500020.0], ", "", "sensor: missing key 'line_end'"),
    ("display_color = [0.55, 0.20, 0.12]", "display_color = [155, 20, 12]", "display_color [155.0, 20.0, 12.0] must be sRGB values within 0-1"),
    ("[[material]]\nname = \"grey", "[material]\nname = \"grey", "is not valid TOML"),
])
def test_validation_messages(folder: Path, old: str, new: str, expected: str):
    assert expected in error_of(folder, edit(old, new))


def test_threshold_message_exact(folder: Path):
    problem = error_of(folder, edit("threshold_rad = 0.12", "threshold_rad = 2.0"))
    assert problem == "material 'red roof tile': threshold_rad 2.0 is outside (0, pi/2]"


def test_structural_mistakes(folder: Path):
    assert error_of(folder, "[point_cloud]\npath = 'cloud.laz'\n") == "missing section [[flight]]"
    text = BASE.replace("[[material]]", "[material_]", 1)
    assert "unknown section 'material_' (did you mean 'material'?)" in error_of(folder, text)
    only_one = BASE.split("[[material]]")[0] + '[material]\nname = "x"\n'
    assert error_of(folder, only_one) == "'material' must be an array of tables ([[material]])"
    assert error_of(folder, BASE.replace("[survey]", "[survey]\ntitle = 'x'")) == \
        "survey: unknown key 'title'; allowed: name, crs"
    with pytest.raises(InputError, match="the survey file does not exist"):
        load_survey(folder / "nothing.toml")
    with pytest.raises(InputError, match="is a folder, not a survey file"):
        load_survey(folder)
    (folder / "bad.toml").write_bytes(b"\xff\xfe name = 1")
    with pytest.raises(InputError, match="not UTF-8|not valid TOML"):
        load_survey(folder / "bad.toml")


@pytest.mark.parametrize("name, expected", [
    ("red roof tile", "red-roof-tile"),
    ("Tuile rouge é", "tuile-rouge-e"),
    ("  Metal/Roof (zinc) #2 ", "metal-roof-zinc-2"),
    ("swath_1", "swath-1"),
    ("---", ""),
    ("Grüne Wiese", "grune-wiese"),
])
def test_slug(name: str, expected: str):
    assert slug(name) == expected
    assert re.fullmatch(r"([a-z0-9]+(-[a-z0-9]+)*)?", slug(name))


def test_pi_half_threshold_is_allowed(folder: Path):
    s = load_survey(write(folder, edit("threshold_rad = 0.12", f"threshold_rad = {math.pi / 2!r}")))
    assert s.materials[0].threshold_rad == math.pi / 2
