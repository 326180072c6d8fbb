# SPDX-License-Identifier: GPL-3.0-or-later
"""``spectral-brdf info``: what it prints for the real files, and one-line errors for bad input."""

from __future__ import annotations

import laspy
import numpy as np
import plyfile
import pytest
import tifffile

from spectral_brdf.core.cli import main
from spectral_brdf.core.io import envi


def _info(capsys, path):
    code = main(["info", str(path)])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("rel,expect", [
    ("corn-kernel-envi-bil/corn-kernel-hyperspectral.hdr",
     ["31 lines x 43 samples x 580 bands", "interleave: bil", "data type 12 (uint16)", "byte order 0",
      "366.551-1048.42 nm", "ignore value: none", "map transform: none"]),
    ("gamsberg-envi-cube-and-speclib/cubus_gamsberg_subset.hdr",
     ["25 lines x 10 samples x 189 bands", "interleave: bsq", "data type 4 (float32)",
      "426.82-2324.91 nm", "values >= 100 taken as nanometres"]),
    ("enmap-potsdam-geotiff/images/enmap_potsdam_tile_128_32.tif",
     ["32 lines x 32 samples x 224 bands", "418.24-2445.53 nm", "raw / 10000", "ignore value: -32768",
      "(366015, 30, 0, 5809005, 0, -30)", "pixel size: 30 x 30", "north-up", "EPSG:32633", "bad bands: 6 of 224"]),
    ("autzen-lidar-rgb/autzen_trim.laz",
     ["points: 110,000", "point format 3", "rgb", "8-bit values in 16-bit fields", "classes: 1 (83,893), 2 (26,107)"]),
    ("classified-lidar-las14/file_with_both_wkt_and_geotiff_vlrs.las",
     ["points: 25,408", "classes: 2 (9,808), 3 (158), 4 (724), 5 (10,956), 6 (3,737), 7 (25)"]),
    ("berlin-urban-speclib/library_berlin.hdr",
     ["spectral library", "spectra: 75 x 177 bands", "460-2409 nm", "red clay tile 1", "(67 more)", "x10000"]),
    ("gamsberg-envi-cube-and-speclib/gamsberg_field_library.hdr",
     ["spectra: 27 x 2151 bands", "350-2500 nm", "16_03_12_2_C1_mica_shist"]),
    ("ecostress-spectra/b.spectrum.txt", ["lichen off trees", "values: 2151", "350-2500 nm", "percent"]),
])
def test_info_real_files(shared_data, capsys, rel, expect):
    code, out, err = _info(capsys, shared_data / rel)
    assert code == 0 and err == ""
    for text in expect:
        assert text in out, (text, out)


def test_info_point_cloud_text_and_ply(tmp_path, capsys):
    np.savetxt(tmp_path / "p.xyz", np.array([[1.0, 2.0, 3.0], [4.0, 6.0, 8.0]]))
    code, out, _ = _info(capsys, tmp_path / "p.xyz")
    assert code == 0 and "points: 2" in out and "extent: 3.000 x 4.000 x 5.000" in out
    (tmp_path / "s.csv").write_text("wavelength_nm,reflectance\n500,0.2\n600,0.3\n")
    code, out, _ = _info(capsys, tmp_path / "s.csv")
    assert code == 0 and "values: 2" in out and "500-600 nm" in out


# -- bad input: exit status 2, one line on stderr naming the file and the problem ----------
def _hdr(tmp_path, drop=None, **over):
    fields = {"samples": "3", "lines": "2", "bands": "2", "header offset": "0", "data type": "4",
              "interleave": "bsq", "byte order": "0"}
    fields.update({k.replace("_", " "): v for k, v in over.items()})
    if drop:
        fields.pop(drop)
    text = "ENVI\n" + "".join(f"{k} = {v}\n" for k, v in fields.items())
    (tmp_path / "c.hdr").write_text(text)
    (tmp_path / "c.img").write_bytes(np.zeros(12, "<f4").tobytes())
    return tmp_path / "c.hdr"


def _assert_one_line_error(capsys, path, *words):
    code, out, err = _info(capsys, path)
    assert code == 2, (out, err)
    assert out == ""
    lines = err.strip("\n").split("\n")
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert str(path) in err or path.name in err
    for w in words:
        assert w in err, (w, err)
    return err


def test_short_data_file(tmp_path, capsys):
    hdr = _hdr(tmp_path)
    (tmp_path / "c.img").write_bytes(np.zeros(7, "<f4").tobytes())
    _assert_one_line_error(capsys, hdr, "c.img", "28 bytes", "needs 48")


@pytest.mark.parametrize("key", ["samples", "lines", "bands", "data type", "interleave"])
def test_missing_mandatory_key(tmp_path, capsys, key):
    _assert_one_line_error(capsys, _hdr(tmp_path, drop=key), f"'{key}'", "mandatory")


def test_unknown_data_type_and_interleave(tmp_path, capsys):
    _assert_one_line_error(capsys, _hdr(tmp_path, data_type="7"), "unknown data type 7")
    _assert_one_line_error(capsys, _hdr(tmp_path, interleave="bsx"), "unknown interleave 'bsx'")
    _assert_one_line_error(capsys, _hdr(tmp_path, byte_order="2"), "'byte order' must be 0 or 1")
    _assert_one_line_error(capsys, _hdr(tmp_path, samples="three"), "'samples' must be an integer")


def test_wavelength_count_differs(tmp_path, capsys):
    hdr = _hdr(tmp_path, wavelength="{500, 600, 700}")
    _assert_one_line_error(capsys, hdr, "'wavelength' has 3 values but the file has 2 bands")
    hdr = _hdr(tmp_path, fwhm="{10}")
    _assert_one_line_error(capsys, hdr, "'fwhm' has 1 values")


def test_other_header_problems(tmp_path, capsys):
    hdr = _hdr(tmp_path, map_info="{UTM, 1, 1, 5}")
    _assert_one_line_error(capsys, hdr, "bad 'map info'")
    (tmp_path / "c.hdr").write_text("NOT ENVI\nsamples = 3\n")
    _assert_one_line_error(capsys, tmp_path / "c.hdr", "not an ENVI header")
    (tmp_path / "c.hdr").write_text("ENVI\nsamples = 3\nwavelength = {1, 2,\n")
    _assert_one_line_error(capsys, tmp_path / "c.hdr", "malformed ENVI header")
    hdr = _hdr(tmp_path)
    (tmp_path / "c.img").unlink()
    _assert_one_line_error(capsys, hdr, "no data file beside the header")


def test_library_names_count(tmp_path, capsys):
    hdr = tmp_path / "lib.hdr"
    hdr.write_text("ENVI\nsamples = 3\nlines = 2\nbands = 1\ndata type = 5\ninterleave = bsq\n"
                   "file type = ENVI Spectral Library\nwavelength = {500, 600, 700}\n"
                   "spectra names = {a, b, c}\n")
    (tmp_path / "lib.sli").write_bytes(np.zeros(6, "<f8").tobytes())
    _assert_one_line_error(capsys, hdr, "'spectra names' has 3 names but the library has 2 spectra")


def test_las_without_points(tmp_path, capsys):
    path = tmp_path / "empty.laz"
    laspy.LasData(laspy.LasHeader(point_format=3, version="1.2")).write(str(path))
    _assert_one_line_error(capsys, path, "no points")


def test_ply_without_xyz(tmp_path, capsys):
    v = np.zeros(4, dtype=[("u", "f4"), ("v", "f4")])
    path = tmp_path / "uv.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")]).write(str(path))
    _assert_one_line_error(capsys, path, "no x, y, z")
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty floot x\nend_header\n")
    _assert_one_line_error(capsys, path, "not a readable PLY")


def test_missing_path_and_unknown_suffix(tmp_path, capsys):
    _assert_one_line_error(capsys, tmp_path / "nothing.hdr", "does not exist")
    _assert_one_line_error(capsys, tmp_path / "nothing.las", "does not exist")
    (tmp_path / "notes.docx").write_text("x")
    _assert_one_line_error(capsys, tmp_path / "notes.docx", "unknown file type '.docx'")


def test_bad_text_and_tiff(tmp_path, capsys):
    (tmp_path / "p.xyz").write_text("1 2 3\n4 five 6\n")
    _assert_one_line_error(capsys, tmp_path / "p.xyz", "not numeric")
    (tmp_path / "t.tif").write_bytes(b"II*\x00garbage")
    _assert_one_line_error(capsys, tmp_path / "t.tif", "not a readable TIFF")
    path = tmp_path / "w.tif"
    xml = ('<GDALMetadata><Item name="wavelength" sample="0">500</Item>'
           '<Item name="wavelength" sample="1">x</Item></GDALMetadata>')
    tifffile.imwrite(path, np.zeros((2, 2, 2), np.float32), photometric="minisblack",
                     planarconfig="contig", extratags=[(42112, "s", 0, xml, True)])
    _assert_one_line_error(capsys, path, "non-numeric")


def test_written_cube_is_described(tmp_path, capsys):
    hdr = envi.write_envi(tmp_path / "w.hdr", np.zeros((4, 5, 3), np.int16), interleave="bip",
                          byte_order=1, wavelengths_nm=[1, 2, 3], data_ignore_value=-1)
    code, out, _ = _info(capsys, hdr)
    assert code == 0
    assert "4 lines x 5 samples x 3 bands" in out and "byte order 1 (big-endian)" in out
    assert "ignore value: -1 (read as NaN)" in out


# -- values a reader used to pass on silently (numbers that are not physical) --------------
@pytest.mark.parametrize("over, words", [
    (dict(wavelength="{500, nan}"), ["'wavelength' value 2 is 'nan', not a finite number"]),
    (dict(fwhm="{10, inf}"), ["'fwhm' value 2 is 'inf'"]),
    (dict(wavelength="{500, 600}", fwhm="{10, 0}"), ["'fwhm' of band 2 is 0", "must be > 0"]),
    (dict(wavelength="{500, 600}", fwhm="{-5, 10}"), ["'fwhm' of band 1 is -5"]),
    (dict(bbl="{1, 0.5}"), ["'bbl' values must be 1 (good band) or 0 (bad band)"]),
    (dict(data_gain_values="{0.5, nan}"), ["'data gain values' value 2 is 'nan'"]),
    (dict(map_info="{UTM, 1, 1, 5, 6, 0, 0, 29, North}"), ["bad 'map info'", "no area"]),
    (dict(map_info="{UTM, 1, 1, 5, 6, 1, 1, 29, North, rotation=nan}"),
     ["bad 'map info'", "not finite"]),
])
def test_unphysical_envi_header_values(tmp_path, capsys, over, words):
    _assert_one_line_error(capsys, _hdr(tmp_path, **over), *words)


def test_unphysical_geotiff_georeferencing(tmp_path, capsys):
    a = np.zeros((2, 3, 2), np.float32)
    tie = (33922, "d", 6, (0.0, 0.0, 0.0, 100.0, 200.0, 0.0), True)
    cases = {"zero.tif": ((33550, "d", 3, (0.0, 0.0, 0.0), True), "no area"),
             "nan.tif": ((33550, "d", 3, (float("nan"), 1.0, 0.0), True), "not finite"),
             # one value where three are due: used to be a TypeError traceback
             "short.tif": ((33550, "d", 1, (1.0,), True), "ModelPixelScale tag must have 3")}
    for name, (scale, word) in cases.items():
        tifffile.imwrite(tmp_path / name, a, photometric="minisblack", planarconfig="contig",
                         extratags=[scale, tie])
        _assert_one_line_error(capsys, tmp_path / name, word)
    xml = ('<GDALMetadata><Item name="wavelength" sample="0">500</Item>'
           '<Item name="wavelength" sample="1">inf</Item></GDALMetadata>')
    tifffile.imwrite(tmp_path / "w.tif", a, photometric="minisblack", planarconfig="contig",
                     extratags=[(42112, "s", 0, xml, True)])
    _assert_one_line_error(capsys, tmp_path / "w.tif", "'wavelength' has a value that is not finite")


@pytest.mark.parametrize("text, words", [
    ("wavelength,reflectance\nnan,0.1\n600,0.2\n", ["wavelength nan nm", "not a positive number"]),
    ("wavelength,reflectance\n-500,0.1\n600,0.2\n", ["wavelength -500 nm"]),
    ("wavelength,reflectance\n500,0.1\n", ["at least 2 wavelengths"]),
])
def test_unphysical_spectrum_wavelengths(tmp_path, capsys, text, words):
    (tmp_path / "s.csv").write_text(text)
    _assert_one_line_error(capsys, tmp_path / "s.csv", *words)


@pytest.mark.parametrize("name, text, word", [
    # four columns without a header are x y z classification; an intensity there used to
    # wrap silently (300 -> 44)
    ("i.xyz", "1 2 3 300\n4 5 6 2\n", "classification 300 is not a whole number in 0-255"),
    ("n.xyz", "x y z class\n1 2 3 -1\n", "classification -1"),
    ("f.ply", "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
              "property float z\nproperty float class\nend_header\n1 2 3 2.5\n4 5 6 1\n",
     "classification 2.5"),
    # a header and no rows: one line, without numpy's UserWarning on stderr
    ("h.xyz", "x y z\n", "point cloud has no points"),
])
def test_bad_point_cloud_values(tmp_path, capsys, name, text, word):
    (tmp_path / name).write_text(text)
    _assert_one_line_error(capsys, tmp_path / name, word)


def test_whole_class_codes_are_kept(tmp_path, capsys):
    (tmp_path / "c.xyz").write_text("x y z class\n1 2 3 6\n4 5 6 2\n")
    code, out, _ = _info(capsys, tmp_path / "c.xyz")
    assert code == 0 and "points: 2" in out and "classes: 2 (1), 6 (1)" in out


def test_band_per_page_tiff_is_refused_overviews_are_not(tmp_path, capsys):
    stack = tmp_path / "stack.tif"  # 6 bands stored as 6 pages: page 0 alone would be 1 band
    tifffile.imwrite(stack, np.arange(120, dtype=np.float32).reshape(6, 4, 5),
                     photometric="minisblack")
    _assert_one_line_error(capsys, stack, "has 6 images of 4 x 5 px", "a band per page")
    ovr = tmp_path / "ovr.tif"  # a reduced-resolution page (NewSubfileType 1) is an overview
    with tifffile.TiffWriter(ovr) as w:
        w.write(np.ones((8, 10, 3), np.float32), photometric="minisblack", planarconfig="contig")
        w.write(np.ones((4, 5, 3), np.float32), photometric="minisblack", planarconfig="contig",
                subfiletype=1)
    code, out, _ = _info(capsys, ovr)
    assert code == 0 and "8 lines x 10 samples x 3 bands" in out


def test_closed_stdout_is_not_a_traceback(shared_data):
    """``spectral-brdf info FILE | head -0``: the pipe is closed before anything is printed."""
    import os
    import subprocess
    import sys

    read_end, write_end = os.pipe()
    os.close(read_end)  # nobody will read: the first write gets EPIPE
    try:
        proc = subprocess.run(
            [sys.executable, "-c", "import sys; from spectral_brdf.core.cli import main; "
                                   "sys.exit(main())",
             "info", str(shared_data / "corn-kernel-envi-bil" / "corn-kernel-hyperspectral.hdr")],
            stdout=write_end, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write_end)
    assert "Traceback" not in proc.stderr and "BrokenPipeError" not in proc.stderr, proc.stderr
    assert proc.returncode == 1
