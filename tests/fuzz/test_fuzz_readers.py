# SPDX-License-Identifier: GPL-3.0-or-later
"""Property-based fuzzing of every reader, from real files (../shared/data, the tiny demo).

Each example writes a damaged copy of a real file and opens it in the worker process (a 3 GB
memory cap, 30 s per file): the outcome must be a clean one-line InputError naming the file,
or a success whose result passes the worker's validation (shapes, dtypes, finite values,
bounds). CI runs a fixed, derandomized budget; ``--fuzz-long`` many more random examples.
"""

from __future__ import annotations

import itertools
import json
import os
import tempfile
import tomllib
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from .harness import assert_contract, fuzz_settings
from .mutate import apply_bytes, apply_text, bytes_ops, text_ops, tree_mutation

_n = itertools.count()


def _name() -> str:
    return f"fz{os.getpid()}x{next(_n)}"


def _check(worker, kind, path, **extra):
    reply = worker.request(kind=kind, path=path, **extra)
    assert_contract(reply, path)
    return reply


@pytest.fixture(scope="module")
def small_ply(tiny_demo, tmp_path_factory):
    """Binary and ASCII PLY of 2,000 demo points (the demo's PLY is 5.7 MB)."""
    from spectral_brdf.core.io.pointcloud import PointCloud, read_point_cloud, write_ply

    cloud = read_point_cloud(tiny_demo / "cloud.ply")
    sub = PointCloud(cloud.xyz[:2000], cloud.origin, rgb=cloud.rgb[:2000],
                     classification=cloud.classification[:2000])
    d = tmp_path_factory.mktemp("ply")
    return {"binary": write_ply(d / "b.ply", sub).read_bytes(),
            "ascii": write_ply(d / "a.ply", sub, binary=False).read_bytes()}


# -- ENVI cubes and libraries ---------------------------------------------------------------
ENVI_CUBES = {"corn": ("corn-kernel-envi-bil/corn-kernel-hyperspectral.hdr",
                       "corn-kernel-envi-bil/corn-kernel-hyperspectral.raw", ".raw"),
              "gamsberg": ("gamsberg-envi-cube-and-speclib/cubus_gamsberg_subset.hdr",
                           "gamsberg-envi-cube-and-speclib/cubus_gamsberg_subset", "")}


@fuzz_settings(ci_examples=360)
@given(which=st.sampled_from(sorted(ENVI_CUBES)), part=st.sampled_from(("header", "header", "data")),
       text=text_ops(), raw_ops=bytes_ops(4096))
def test_envi_cube(shared_data, worker, which, part, text, raw_ops):
    hdr_rel, raw_rel, suffix = ENVI_CUBES[which]
    hdr = (shared_data / hdr_rel).read_text(encoding="latin-1")
    raw = shared_data / raw_rel
    with tempfile.TemporaryDirectory() as d:
        name = _name()
        h, r = Path(d) / f"{name}.hdr", Path(d) / f"{name}{suffix}"
        if part == "header":
            h.write_text(apply_text(hdr, text), encoding="latin-1")
            os.symlink(raw, r)
        else:
            h.write_text(hdr, encoding="latin-1")
            r.write_bytes(apply_bytes(raw.read_bytes(), raw_ops))
        _check(worker, "cube", h)


LIBRARIES = {"berlin": ("berlin-urban-speclib/library_berlin.hdr",
                        "berlin-urban-speclib/library_berlin.sli", ".sli"),
             "gamsberg": ("gamsberg-envi-cube-and-speclib/gamsberg_field_library.hdr",
                          "gamsberg-envi-cube-and-speclib/gamsberg_field_library", "")}


@fuzz_settings(ci_examples=240)
@given(which=st.sampled_from(sorted(LIBRARIES)), part=st.sampled_from(("header", "data")),
       text=text_ops(), raw_ops=bytes_ops())
def test_envi_spectral_library(shared_data, worker, which, part, text, raw_ops):
    hdr_rel, sli_rel, suffix = LIBRARIES[which]
    hdr = (shared_data / hdr_rel).read_text(encoding="latin-1")
    with tempfile.TemporaryDirectory() as d:
        name = _name()
        h, s = Path(d) / f"{name}.hdr", Path(d) / f"{name}{suffix}"
        if part == "header":
            h.write_text(apply_text(hdr, text), encoding="latin-1")
            os.symlink(shared_data / sli_rel, s)
        else:
            h.write_text(hdr, encoding="latin-1")
            s.write_bytes(apply_bytes((shared_data / sli_rel).read_bytes(), raw_ops))
        _check(worker, "library", h)


# -- GeoTIFF --------------------------------------------------------------------------------
@fuzz_settings(ci_examples=300)
@given(region=st.sampled_from(("ifd", "xml", "anywhere")), text=text_ops(),
       ifd_ops=bytes_ops(4096), any_ops=bytes_ops(2**24))
def test_geotiff(shared_data, worker, region, text, ifd_ops, any_ops):
    src = sorted((shared_data / "enmap-potsdam-geotiff" / "images").glob("*.tif"))[0].read_bytes()
    if region == "xml":
        i = src.find(b"<GDALMetadata")
        j = src.find(b"</GDALMetadata>") + len(b"</GDALMetadata>")
        xml = src[i:j].decode("latin-1")
        new = apply_text(xml.replace("><", ">\n<"), text).replace(">\n<", "><")
        new_b = new.encode("latin-1", "replace")
        # same length, so the TIFF offsets stay valid: pad or cut
        new_b = (new_b + b" " * len(xml))[:len(xml)]
        damaged = src[:i] + new_b + src[j:]
    elif region == "ifd":
        damaged = apply_bytes(src, ifd_ops)
    else:
        damaged = apply_bytes(src, any_ops)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"{_name()}.tif"
        p.write_bytes(damaged)
        _check(worker, "cube", p)


# -- point clouds ---------------------------------------------------------------------------
LAS_FILES = ("autzen-lidar-rgb/simple.las", "autzen-lidar-rgb/autzen_trim.laz",
             "classified-lidar-las14/file_with_both_wkt_and_geotiff_vlrs.las")


@fuzz_settings(ci_examples=360)
@given(rel=st.sampled_from(LAS_FILES), ops=bytes_ops(375))
def test_las_laz(shared_data, worker, rel, ops):
    src = (shared_data / rel).read_bytes()
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"{_name()}{Path(rel).suffix}"
        p.write_bytes(apply_bytes(src, ops))
        _check(worker, "cloud", p)


@fuzz_settings(ci_examples=240)
@given(kind=st.sampled_from(("binary", "ascii")), part=st.sampled_from(("header", "body")),
       text=text_ops(), ops=bytes_ops(256))
def test_ply(small_ply, worker, kind, part, text, ops):
    src = small_ply[kind]
    end = src.index(b"end_header\n") + len(b"end_header\n")
    if part == "header":
        head = apply_text(src[:end].decode("ascii"), text)
        damaged = head.encode("utf-8") + src[end:]
    else:
        damaged = src[:end] + apply_bytes(src[end:], ops)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"{_name()}.ply"
        p.write_bytes(damaged)
        _check(worker, "cloud", p)


# -- text spectra ---------------------------------------------------------------------------
@fuzz_settings(ci_examples=240)
@given(which=st.sampled_from(("ecostress", "csv")), text=text_ops())
def test_csv_and_ecostress_spectra(shared_data, worker, which, text):
    if which == "ecostress":
        source = (shared_data / "ecostress-spectra" / "a.spectrum.txt").read_text(
            encoding="latin-1")
        suffix = ".txt"
    else:
        import spectral_brdf

        source = (Path(spectral_brdf.__file__).parent / "core" / "data" / "spectra" /
                  "red_roof_tile.csv").read_text(encoding="utf-8")
        suffix = ".csv"
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"{_name()}{suffix}"
        p.write_text(apply_text(source, text), encoding="utf-8")
        _check(worker, "spectrum", p)


# -- survey.toml and truth.json -------------------------------------------------------------
def _stems(folder: Path) -> set[str]:
    return {p.name.split(".")[0] for p in folder.rglob("*") if p.is_file()}


def _assert_survey_contract(reply, path, demo):
    outcome, message = reply["outcome"], reply["message"]
    if outcome == "ok":
        return
    assert outcome == "error", f"{outcome} on {path}:\n{message}"
    assert "\n" not in message, message
    names = _stems(demo) | {Path(path).stem}
    assert any(n in message for n in names) or "/dev/" in message, message


@fuzz_settings(ci_examples=360)
@given(data=st.data(), recipe=text_ops())
def test_survey_toml(tiny_demo, worker, data, recipe):
    import tomli_w

    doc = tomllib.loads((tiny_demo / "survey.toml").read_text(encoding="utf-8"))
    doc.pop("truth", None)  # truth.json has its own test
    new = data.draw(tree_mutation(doc))
    try:
        text = tomli_w.dumps(new)
    except (TypeError, ValueError):
        text = apply_text(tomli_w.dumps(doc), recipe)  # not TOML-able: damage the text
    p = tiny_demo / f"{_name()}.toml"
    p.write_text(text, encoding="utf-8")
    try:
        _assert_survey_contract(worker.request(kind="survey", path=p), p, tiny_demo)
    finally:
        p.unlink()


@fuzz_settings(ci_examples=240)
@given(data=st.data())
def test_truth_json(tiny_demo, worker, data):
    truth = tiny_demo / "truth" / "truth.json"
    doc = json.loads(truth.read_text(encoding="utf-8"))
    doc = {k: doc[k] for k in ("generator", "materials", "swaths")}
    for m in doc["materials"]:
        m.pop("pixels", None)
        m.pop("sunlit_pixels", None)
    pool = (0, -1, 1, 9, 256, 1.5, True, None, "", "x", "swath-1", "swath-3",
            "swath-2_normals.hdr", "swath-1_labels.hdr", "missing.hdr", "../survey.toml",
            "/dev/zero", [], {}, [1], {"type": "Lambertian", "albedo": [0.5]},
            {"type": "RPV"}, {"type": "Nope"})
    new = data.draw(tree_mutation(doc, pool=pool))
    p = truth.parent / f"{_name()}.json"
    p.write_text(json.dumps(new), encoding="utf-8")
    try:
        reply = worker.request(kind="truth", path=p, survey=tiny_demo / "survey.toml")
        _assert_survey_contract(reply, p, tiny_demo)
    finally:
        p.unlink()


# -- `info` on any damaged file ---------------------------------------------------------------
@fuzz_settings(ci_examples=240)
@given(rel=st.sampled_from(
    LAS_FILES[:1] + ("ecostress-spectra/b.spectrum.txt",
                     "enmap-potsdam-geotiff/enmap_landcover_unstyled.tif",
                     "berlin-urban-speclib/library_berlin.hdr")), ops=bytes_ops(1024))
def test_info_command(shared_data, worker, rel, ops):
    src = (shared_data / rel).read_bytes()
    with tempfile.TemporaryDirectory() as d:
        name = _name()
        p = Path(d) / f"{name}{Path(rel).suffix}"
        p.write_bytes(apply_bytes(src, ops))
        if p.suffix == ".hdr":
            os.symlink(shared_data / "berlin-urban-speclib" / "library_berlin.sli",
                       Path(d) / f"{name}.sli")
        _check(worker, "info", p)
