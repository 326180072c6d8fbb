# SPDX-License-Identifier: GPL-3.0-or-later
"""Every case of issue 11 ("Hardening", part 1) as a named regression test.

The files are mutated from the real files in ../shared/data and from the tiny demo.
"""

from __future__ import annotations

import os
import struct

import pytest

from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io.cube import open_cube
from spectral_brdf.core.io.info import describe
from spectral_brdf.core.io.pointcloud import read_point_cloud

from .harness import assert_clean_error, run_cli


def _enmap(shared_data):
    return sorted((shared_data / "enmap-potsdam-geotiff" / "images").glob("*.tif"))[0]


# -- readers: library errors become one line -------------------------------------------------
def test_truncated_laz_is_one_line(shared_data, tmp_path):
    data = (shared_data / "autzen-lidar-rgb" / "autzen_trim.laz").read_bytes()
    p = tmp_path / "cut.laz"
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="not a readable LAS/LAZ file") as err:
        read_point_cloud(p)
    assert str(p) in str(err.value)


def test_las_minor_version_99_is_one_line(shared_data, tmp_path):
    data = bytearray((shared_data / "autzen-lidar-rgb" / "simple.las").read_bytes())
    data[25] = 99
    p = tmp_path / "v99.las"
    p.write_bytes(data)
    with pytest.raises(InputError, match="LAS version 1.99"):
        read_point_cloud(p)


def test_las_vlr_count_0xffffffff_refused_before_reading(shared_data, tmp_path):
    data = bytearray((shared_data / "autzen-lidar-rgb" / "simple.las").read_bytes())
    data[100:104] = struct.pack("<I", 0xFFFFFFFF)
    p = tmp_path / "vlrs.las"
    p.write_bytes(data)
    out = run_cli(["info", p], timeout_s=30, memory_bytes=1024**3)
    assert_clean_error(out, "vlrs.las", "4,294,967,295 variable-length records")


def test_las_point_count_beyond_file_refused(shared_data, tmp_path):
    data = bytearray((shared_data / "classified-lidar-las14" /
                      "file_with_both_wkt_and_geotiff_vlrs.las").read_bytes())
    data[247:255] = struct.pack("<Q", 10**12)
    p = tmp_path / "count.las"
    p.write_bytes(data)
    with pytest.raises(InputError, match="points need at least"):
        read_point_cloud(p)


def test_ply_vertex_count_beyond_file_refused(tmp_path):
    p = tmp_path / "big.ply"
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\n"
                  b"property float x\nproperty float y\nproperty float z\nend_header\n"
                  + b"\0" * 120)
    with pytest.raises(InputError, match="'vertex' elements need at least 48,000,000,000"):
        read_point_cloud(p)


def test_ascii_ply_vertex_count_beyond_file_refused(tmp_path):
    p = tmp_path / "big.ply"
    p.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 999999999\nproperty float x\n"
                  b"property float y\nproperty float z\nend_header\n1 2 3\n")
    with pytest.raises(InputError, match="shorter than its header"):
        read_point_cloud(p)


def test_geotiff_cut_to_a_quarter_is_one_line(shared_data, tmp_path):
    data = _enmap(shared_data).read_bytes()
    p = tmp_path / "cut.tif"
    p.write_bytes(data[: len(data) // 4])
    with pytest.raises(InputError, match="truncated"):
        open_cube(p)


def test_geotiff_1000_byte_stub_is_one_line_without_warnings(shared_data, tmp_path, capfd):
    p = tmp_path / "stub.tif"
    p.write_bytes(_enmap(shared_data).read_bytes()[:1000])
    out = run_cli(["info", p], timeout_s=60)
    line = assert_clean_error(out, "stub.tif", "not a readable TIFF file")
    assert "14 problems" in line


def test_gdal_xml_as_bytes_is_parsed_or_refused(shared_data):
    from spectral_brdf.core.io.geotiff import read_gdal_metadata

    # tifffile hands a non-ASCII tag over as bytes: parsed (UTF-8) instead of a TypeError
    ds, bands = read_gdal_metadata(b'<GDALMetadata><Item name="a">1</Item>'
                                   b'<Item name="wavelength" sample="0">500</Item></GDALMetadata>')
    assert ds == {"a": "1"} and bands == {0: {"wavelength": "500"}}
    with pytest.raises(UnicodeDecodeError):
        read_gdal_metadata(b"<GDALMetadata>\xff</GDALMetadata>")


def test_gdal_xml_one_byte_changed_is_one_line(shared_data, tmp_path):
    data = bytearray(_enmap(shared_data).read_bytes())
    i = data.find(b'<Item name="wavelength"')
    data[i + 10] = 0xFF
    p = tmp_path / "xml.tif"
    p.write_bytes(data)
    with pytest.raises(InputError, match="GDAL metadata"):
        open_cube(p)


def test_envi_data_shorter_than_header_is_one_line(shared_data, tmp_path):
    src = shared_data / "corn-kernel-envi-bil"
    (tmp_path / "c.hdr").write_bytes((src / "corn-kernel-hyperspectral.hdr").read_bytes())
    (tmp_path / "c.raw").write_bytes((src / "corn-kernel-hyperspectral.raw").read_bytes()[:5000])
    with pytest.raises(InputError, match="data file is 5000 bytes"):
        open_cube(tmp_path / "c.hdr")


def test_envi_huge_lines_refused_before_mapping(shared_data, tmp_path):
    src = shared_data / "corn-kernel-envi-bil"
    text = (src / "corn-kernel-hyperspectral.hdr").read_text()
    import re

    text = re.sub(r"lines\s*=\s*\d+", "lines = 4000000000", text)
    (tmp_path / "c.hdr").write_text(text)
    os.symlink(src / "corn-kernel-hyperspectral.raw", tmp_path / "c.raw")
    with pytest.raises(InputError, match="needs"):
        open_cube(tmp_path / "c.hdr")


@pytest.mark.parametrize("name", ["cloud.las", "swath.hdr", "image.tif", "s.csv", "x.ply"])
def test_fifo_refused_by_info_without_hanging(tmp_path, name):
    p = tmp_path / name
    os.mkfifo(p)
    out = run_cli(["info", p], timeout_s=30)
    assert_clean_error(out, name, "FIFO")


def test_fifo_refused_by_every_reader(tmp_path):
    p = tmp_path / "f.laz"
    os.mkfifo(p)
    with pytest.raises(InputError, match="FIFO"):
        read_point_cloud(p)
    with pytest.raises(InputError, match="FIFO"):
        describe(p)
    q = tmp_path / "f.tif"
    os.mkfifo(q)
    with pytest.raises(InputError, match="FIFO"):
        open_cube(q)


def test_device_refused():
    with pytest.raises(InputError, match="character device"):
        describe("/dev/zero")


# -- survey names ---------------------------------------------------------------------------
def _survey_with(tmp_path, text_edit):
    from spectral_brdf.core.synthetic.generate import SurveyConfig, generate_survey

    folder = tmp_path / "s"
    paths = generate_survey(folder, SurveyConfig.preset("tiny", seed=0))
    survey = paths["survey"]
    survey.write_text(text_edit(survey.read_text()))
    return survey


@pytest.mark.parametrize("what", ["material", "swath"])
def test_300_letter_name_refused_by_the_validator(tmp_path, what):
    from spectral_brdf.core.io.survey import load_survey

    old = 'name = "red roof tile"' if what == "material" else 'name = "swath-1"'
    long = "a" * 300
    survey = _survey_with(tmp_path, lambda t: t.replace(old, f'name = "{long}"').replace(
        'swath = "swath-1"', f'swath = "{long}"'))
    with pytest.raises(InputError, match=f"the {what} name is 300 characters long; at most 100"):
        load_survey(survey)


# -- validator bounds (docs/SURVEY.md, "Bounds") ---------------------------------------------
def _brdf(**kw):
    def edit(doc):
        doc["brdf"].update(kw)
    return edit


@pytest.mark.parametrize("kw, words", [
    ({"knn": 100000}, "knn 100000 is above 200"),
    ({"theta_i_edges_deg": list(range(91))}, "theta_i_edges_deg has 91 edges; at most 19"),
    ({"theta_o_bins": 90, "phi_o_bins": 360}, "= 129,600 cells; at most 20,000"),
])
def test_grid_and_knn_bounds(tiny_demo, kw, words):
    from spectral_brdf.core.io.survey import load_survey

    from .conftest import survey_variant

    with pytest.raises(InputError, match=None) as err:
        load_survey(survey_variant(tiny_demo, _brdf(**kw)))
    assert words in str(err.value)


@pytest.mark.parametrize("year", [1899, 2101, 2262, 2500, 9999])
def test_sun_year_outside_1900_2100_names_the_year(tiny_demo, year):
    from spectral_brdf.core.io.survey import load_survey

    from .conftest import survey_variant

    def edit(doc):
        doc["flight"][0]["sun"] = {"time_utc": f"{year}-06-21T12:00:00Z", "latitude_deg": 41.3,
                                   "longitude_deg": -7.7}

    with pytest.raises(InputError) as err:
        load_survey(survey_variant(tiny_demo, edit))
    assert f"year {year}" in str(err.value) and "1900-2100" in str(err.value)


@pytest.mark.parametrize("value", ["2500-06-21T12:00:00", "9999-06-21T12:00:00",
                                   "2262-06-21T12:00:00", "2262-04-12T00:00:00"])
def test_solar_position_year_without_datetime64_wrap(value):
    import numpy as np

    from spectral_brdf.core import solar

    year = value[:4]
    for t in (value, np.datetime64(value, "s"), np.array([value], dtype="datetime64[s]")):
        with pytest.raises(InputError, match=f"year {year} is outside 1900-2100"):
            solar.solar_position(t, 41.3, -7.7)


def test_one_band_range_refused(tiny_demo):
    from spectral_brdf.core.pipeline import swath_bands
    from spectral_brdf.core.io.cube import open_cube
    from spectral_brdf.core.io.survey import load_survey

    from .conftest import survey_variant

    survey = load_survey(survey_variant(tiny_demo, _brdf(band_range_nm=[599.0, 601.5])))
    with open_cube(survey.swaths[0].path) as cube:
        with pytest.raises(InputError, match="leaves 1 band; at least 10"):
            swath_bands(survey, survey.swaths[0], cube)
