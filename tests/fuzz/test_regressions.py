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
    with pytest.raises(InputError, match="LAZ chunk table offset 603,333 is outside the file"):
        read_point_cloud(p)
    # a LAZ written without a chunk table (streaming mode, offset -1) cut short: lazrs's error
    import struct

    data = bytearray(data)
    data[2144:2152] = struct.pack("<q", -1)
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
    from spectral_brdf.core.bands import swath_bands
    from spectral_brdf.core.io.cube import open_cube
    from spectral_brdf.core.io.survey import load_survey

    from .conftest import survey_variant

    survey = load_survey(survey_variant(tiny_demo, _brdf(band_range_nm=[599.0, 601.5])))
    with open_cube(survey.swaths[0].path) as cube:
        with pytest.raises(InputError, match="leaves 1 band; at least 10"):
            swath_bands(survey, survey.swaths[0], cube)


# -- nothing lost, nothing left ---------------------------------------------------------------
def _scratch(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def _start_run(survey, out):
    import subprocess
    import sys

    return subprocess.Popen([sys.executable, "-m", "spectral_brdf.core.cli", "run", str(survey),
                             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _wait_for_samples(proc, folder, limit_s=120.0):
    """Poll until the run has made its samples scratch (it is then mid-run)."""
    import time

    t0 = time.monotonic()
    while time.monotonic() - t0 < limit_s:
        if proc.poll() is not None:
            pytest.fail(f"the run ended before it could be killed: {proc.stderr.read()[-2000:]}")
        if any(folder.glob(".spectral-brdf-samples-*/*/chunk_*")):  # samples on disk
            return
        time.sleep(0.05)
    proc.kill()
    pytest.fail("no samples scratch appeared")


def test_sigkill_debris_is_removed_by_the_next_run(tiny_demo, tmp_path):
    import signal

    out = tmp_path / "res"
    proc = _start_run(tiny_demo / "survey.toml", out)
    _wait_for_samples(proc, tmp_path)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    debris = _scratch(tmp_path)
    assert any(n.startswith(".res.partial-") for n in debris), debris
    assert any(n.startswith(".spectral-brdf-samples-") for n in debris), debris
    assert not out.exists()
    proc = _start_run(tiny_demo / "survey.toml", out)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    assert _scratch(tmp_path) == []  # the killed run's folders are gone, the new run's too
    assert (out / "summary.json").is_file() and (out / ".spectral-brdf-results").is_file()


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_sigterm_and_sigint_clean_up_and_print_one_line(tiny_demo, tmp_path, sig):
    import signal

    out = tmp_path / "res"
    proc = _start_run(tiny_demo / "survey.toml", out)
    _wait_for_samples(proc, tmp_path)
    signum = getattr(signal, sig)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signum, err[-3000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
    last = err.strip().splitlines()[-1]
    assert last == f"spectral-brdf: interrupted ({sig}); stopped, temporary files removed"
    assert [ln for ln in err.splitlines() if not ln.startswith("[")] == [last]  # progress lines
    assert list(tmp_path.iterdir()) == []


def test_demo_refuses_a_users_survey_folder(tmp_path):
    folder = tmp_path / "my-survey"
    folder.mkdir()
    (folder / "survey.toml").write_text("# mine\n")
    (folder / "cloud.laz").write_bytes(b"mine")
    out = run_cli(["demo", folder, "--size", "tiny", "--generate-only"], timeout_s=120)
    line = assert_clean_error(out, "my-survey", "holds other files (not a demo survey)")
    assert "cloud.laz, survey.toml" in line
    assert (folder / "survey.toml").read_text() == "# mine\n"
    assert (folder / "cloud.laz").read_bytes() == b"mine"


def test_demo_replaces_an_earlier_demo(tmp_path):
    folder = tmp_path / "demo"
    for _ in range(2):
        out = run_cli(["demo", folder, "--size", "tiny", "--generate-only"], timeout_s=300)
        assert out.returncode == 0, out.stderr[-3000:]
    assert (folder / "survey.toml").is_file()


def test_disk_full_is_one_line(tiny_demo, tmp_path, monkeypatch, capsys):
    import errno

    from spectral_brdf.core import cli
    from spectral_brdf.core.results import ResultsWriter

    def full(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(self.path / "labels"))

    monkeypatch.setattr(ResultsWriter, "write_label_raster", full)
    out = tmp_path / "res"
    status = cli.main(["run", str(tiny_demo / "survey.toml"), "--out", str(out)])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if not ln.startswith("[")]
    assert status == 2 and len(lines) == 1, err
    assert "no space left on the disk" in lines[0] and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_too_little_free_disk_refused_before_the_run(tiny_demo, tmp_path, monkeypatch, capsys):
    import shutil

    from spectral_brdf.core import cli

    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=5 * 2**20))
    status = cli.main(["run", str(tiny_demo / "survey.toml"), "--out", str(tmp_path / "res")])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if not ln.startswith("[")]
    assert status == 2 and len(lines) == 1 and "of disk space" in lines[0], err
    assert "5 MB is free" in lines[0]
    assert list(tmp_path.iterdir()) == []


def test_empty_truth_json_is_one_line_before_heavy_work(tiny_demo, tmp_path):
    from .conftest import survey_variant

    (tiny_demo / "truth" / "empty.json").write_text("{}")

    def edit(doc):
        doc["truth"]["path"] = "truth/empty.json"

    out = run_cli(["run", survey_variant(tiny_demo, edit), "--out", tmp_path / "r"], timeout_s=60)
    assert_clean_error(out, "empty.json", "has no 'materials'")
    assert "reading the point cloud" not in out.stderr


def test_255_materials_refused_by_the_memory_budget(tiny_demo, tmp_path):
    from .conftest import survey_variant

    def edit(doc):
        first = doc["material"][0]
        doc["material"] = [dict(first, name=f"m-{k}", display_color=first["display_color"])
                           for k in range(255)]
        doc.pop("truth")
        doc["limits"] = {"memory_gb": 1.0}

    out = run_cli(["run", survey_variant(tiny_demo, edit), "--out", tmp_path / "r"], timeout_s=60)
    line = assert_clean_error(out, "variant-", "more than the budget of 1.00 GB")
    assert "largest: sample_buffers" in line and "fewer materials" in line  # 2.84 GB in all


def test_outlier_point_does_not_size_the_dsm_estimate(tiny_demo):
    """One point 10 km away: the DSM extent comes from the swath footprints, not the cloud."""
    from spectral_brdf.core import limits
    from spectral_brdf.core.io.cube import open_cube
    from spectral_brdf.core.io.survey import load_survey

    survey = load_survey(tiny_demo / "survey.toml")
    cubes = {s.name: open_cube(s.path) for s in survey.swaths}
    est = limits.estimate_run_memory(survey, cubes, 204_800,
                                     cloud_bounds=limits.las_header_bounds(survey.point_cloud.path))
    xmin, ymin, xmax, ymax = limits.footprint_bounds(cubes.values(), limits.DSM_MARGIN_M)
    assert (xmax - xmin) < 400 and (ymax - ymin) < 300  # the demo is 102.4 x 20 m
    assert est["dsm"] < 100 * 2**20
    import numpy as np

    xy = np.array([[xmin + 1, ymin + 1], [xmin + 10_000, ymin]])
    assert limits.count_outside(xy, (xmin, ymin, xmax, ymax)) == 1


# -- mmap -------------------------------------------------------------------------------------
def test_geotiff_strips_beyond_the_end_refused_before_the_memory_map(shared_data, tmp_path):
    data = _enmap(shared_data).read_bytes()
    p = tmp_path / "cut90.tif"
    p.write_bytes(data[: int(len(data) * 0.9)])
    with pytest.raises(InputError, match="the file is truncated"):
        open_cube(p)


def test_mmap_value_error_is_one_line(shared_data, tmp_path, monkeypatch):
    import numpy as np

    def refuse(*args, **kwargs):
        raise ValueError("mmap length is greater than file size")

    monkeypatch.setattr(np, "memmap", refuse)
    with pytest.raises(InputError, match="cannot map the data file .mmap length"):
        open_cube(shared_data / "corn-kernel-envi-bil" / "corn-kernel-hyperspectral.hdr")


# -- found by the fuzz suite (tests/fuzz/test_fuzz_readers.py) --------------------------------
def test_laz_chunk_table_count_damaged_refused_before_lazrs_allocates(shared_data, tmp_path):
    data = bytearray((shared_data / "autzen-lidar-rgb" / "autzen_trim.laz").read_bytes())
    del data[2152]  # shifts the chunk table by a byte: lazrs asked for 40 GB and aborted
    p = tmp_path / "shifted.laz"
    p.write_bytes(data)
    out = run_cli(["info", p], timeout_s=60)
    assert_clean_error(out, "shifted.laz", "LAZ chunk table counts 2,533,359,616 chunks")


def test_zero_wavelength_refused(shared_data, tmp_path):
    import re

    src = shared_data / "corn-kernel-envi-bil"
    text = (src / "corn-kernel-hyperspectral.hdr").read_text()
    text = re.sub(r"(wavelength\s*=\s*\{\s*)[0-9.]+", r"\g<1>0", text)
    (tmp_path / "c.hdr").write_text(text)
    os.symlink(src / "corn-kernel-hyperspectral.raw", tmp_path / "c.raw")
    with pytest.raises(InputError, match="'wavelength' of band 1 is 0; a band centre must be"):
        open_cube(tmp_path / "c.hdr")


def test_geotiff_width_zero_refused(shared_data, tmp_path):
    data = bytearray(_enmap(shared_data).read_bytes())
    import tifffile

    with tifffile.TiffFile(_enmap(shared_data)) as tif:
        tag = tif.pages[0].tags["ImageWidth"]
        offset = tag.valueoffset
    data[offset:offset + 2] = b"\0\0"
    p = tmp_path / "w0.tif"
    p.write_bytes(data)
    with pytest.raises(InputError):
        open_cube(p)


def test_ecostress_wavelength_overflow_refused(shared_data, tmp_path):
    lines = (shared_data / "ecostress-spectra" / "a.spectrum.txt").read_text(
        encoding="latin-1").splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.strip() and ln.split()[0][0].isdigit()
             and ":" not in ln)
    lines[k] = "1e308 " + lines[k].split()[1]
    p = tmp_path / "big.txt"
    p.write_text("\n".join(lines), encoding="latin-1")
    from spectral_brdf.core.io.spectra import read_spectrum

    with pytest.raises(InputError, match="is not a finite wavelength"):
        read_spectrum(p)


def test_duplicate_wavelength_refused(tmp_path):
    from spectral_brdf.core.io.spectra import read_csv_spectrum

    p = tmp_path / "dup.csv"
    p.write_text("wavelength_nm,reflectance\n400,0.1\n500,0.2\n500,0.3\n600,0.2\n")
    with pytest.raises(InputError, match="wavelength 500 nm appears twice"):
        read_csv_spectrum(p)


def test_point_coordinates_beyond_any_map_refused(tmp_path):
    p = tmp_path / "far.xyz"
    p.write_text("0 0 0\n1e300 0 0\n1 1 1\n")
    with pytest.raises(InputError, match="not a map coordinate"):
        read_point_cloud(p)


def test_truth_model_type_not_a_string(tiny_demo, tmp_path):
    from spectral_brdf.core.brdf_models import model_from_dict

    with pytest.raises(InputError, match="unknown BRDF model type"):
        model_from_dict({"type": ["RPV"], "albedo": [0.1]}, source="truth.json")


def test_geotiff_corrupted_compressed_strip_is_one_line(shared_data, tmp_path):
    """A strip that does not decode to its size: tifffile raises while rows are read."""
    import numpy as np
    import tifffile

    a = np.arange(32 * 32 * 12, dtype=np.uint16).reshape(32, 32, 12)
    p = tmp_path / "z.tif"
    tifffile.imwrite(p, a, photometric="minisblack", planarconfig="contig",
                     compression="zlib", rowsperstrip=4)
    data = bytearray(p.read_bytes())
    with tifffile.TiffFile(p) as tif:
        off, n = tif.pages[0].dataoffsets[0], tif.pages[0].databytecounts[0]
    data[off:off + n] = b"\x78\x9c" + b"\x03\x00" + b"\0" * (n - 4)  # a valid, empty zlib stream
    p.write_bytes(data)
    with open_cube(p) as cube:
        with pytest.raises(InputError, match="z.tif: not a readable TIFF file"):
            cube.read_rows(0, 4)


def test_las_scale_overflow_is_one_line(shared_data, tmp_path):
    """A LAS scale factor of ~1e304 (two bytes of the header changed): no RuntimeWarning, one
    line."""
    import warnings

    data = bytearray((shared_data / "autzen-lidar-rgb" / "simple.las").read_bytes())
    data[137:139] = struct.pack("<H", 0x7F00)  # high bytes of the x scale factor (float64 @131)
    p = tmp_path / "scale.las"
    p.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(InputError, match="scale.las: point cloud has non-finite coordinates"):
            read_point_cloud(p)


def test_survey_path_name_too_long_is_one_line(tiny_demo):
    from spectral_brdf.core.io.survey import load_survey

    from .conftest import survey_variant

    def edit(doc):
        doc["point_cloud"]["path"] = "a" * 300

    with pytest.raises(InputError, match="path 'a+' cannot be used: File name too long"):
        load_survey(survey_variant(tiny_demo, edit))


def test_ascii_ply_blank_lines_without_warning(tmp_path):
    import warnings

    p = tmp_path / "blank.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                 "property float z\nend_header\n\n1.5 2.5 3.5\n4.5 5.5 6.5\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(InputError, match="PLY header says 3 vertices, the file has 2"):
            read_point_cloud(p)


def test_geotiff_size_tag_with_two_values_is_one_line(tmp_path):
    import numpy as np
    import tifffile

    p = tmp_path / "two.tif"
    tifffile.imwrite(p, np.zeros((8, 8, 3), np.uint16), photometric="minisblack",
                     planarconfig="contig")
    data = bytearray(p.read_bytes())
    with tifffile.TiffFile(p) as tif:
        tag = tif.pages[0].tags["ImageWidth"]
        entry = tag.offset  # the IFD entry: code, type, count, value
    data[entry + 4:entry + 8] = struct.pack("<I", 2)  # ImageWidth with 2 values
    p.write_bytes(data)
    with pytest.raises(InputError, match="two.tif"):
        open_cube(p)


def test_library_read_with_the_wrong_data_type_is_one_line(shared_data, tmp_path):
    """float64 data read as float32 (data type 5 -> 4): NaN patterns, no RuntimeWarning."""
    import warnings

    src = shared_data / "berlin-urban-speclib"
    text = (src / "library_berlin.hdr").read_text(encoding="latin-1")
    (tmp_path / "lib.hdr").write_text(text.replace("data type = 5", "data type = 4"),
                                      encoding="latin-1")
    os.symlink(src / "library_berlin.sli", tmp_path / "lib.sli")
    from spectral_brdf.core.io.spectra import read_envi_library

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            lib = read_envi_library(tmp_path / "lib.hdr")
        except InputError as err:
            assert "lib" in str(err) and "\n" not in str(err)
        else:
            import numpy as np

            assert np.isfinite(lib.reflectance[np.isfinite(lib.reflectance)]).all()


def test_geotiff_damaged_geokey_directory_is_one_line(shared_data, tmp_path):
    data = bytearray(_enmap(shared_data).read_bytes())
    data[171] = 1  # the GeoKeyDirectory tag's count: tifffile's reshape fails
    p = tmp_path / "geokey.tif"
    p.write_bytes(data)
    with pytest.raises(InputError, match="geokey.tif"):
        open_cube(p)


def test_ascii_ply_with_no_vertices_without_warning(tmp_path):
    import warnings

    p = tmp_path / "none.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                 "property float z\nend_header\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(InputError, match="no points"):
            read_point_cloud(p)
