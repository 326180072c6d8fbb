# SPDX-License-Identifier: GPL-3.0-or-later
"""Bad bands everywhere (docs/SEGMENTATION.md, "Bad bands"; core/bands.py survey_bands).

The tiny synthetic swaths are copied with a ``bbl`` that marks bands bad (swath 1: 10 bands,
swath 2: those and 5 more) and garbage (uniform 0-6 reflectance) written into them, with and
without the header's ``fwhm``. Every material's reference is the mean of swath pixels (a
3 x 3 disc of a sunlit pixel of its true material). A band NaN in every pixel of swath 2
(its ``data ignore value``) is added for the full run.
"""

from __future__ import annotations

import re
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from spectral_brdf.core import fitting, pipeline
from spectral_brdf.core.io.cube import open_cube
from spectral_brdf.core.results import read_material_brdf, read_summary
from spectral_brdf.core.synthetic.config import SurveyConfig
from spectral_brdf.core.synthetic.generate import generate_survey

BAD = {"swath-1": list(range(20, 30)), "swath-2": list(range(20, 30)) + list(range(150, 155))}
NAN_BAND = 100  # NaN (ignore value) in every pixel of swath 2


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tiny-bad-bands")
    generate_survey(out, SurveyConfig.preset("tiny", seed=0, noise=True))
    return out


def _reference_pixels(tiny: Path) -> dict:
    """label -> (swath, row, col): the middle (raster order) sunlit pixel of that true
    material whose 3 x 3 neighbourhood is sunlit and of the same material."""
    out = {}
    for swath in ("swath-1", "swath-2"):
        lab = open_cube(tiny / "truth" / f"{swath}_labels.hdr").read_all()[..., 0]
        geom = open_cube(tiny / "truth" / f"{swath}_geometry.hdr").read_all()
        for label in range(1, 9):
            if label in out:
                continue
            ok = (lab == label) & (geom[..., 5] > 0.5)
            inner = np.zeros_like(ok)
            inner[1:-1, 1:-1] = True
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    inner[1:-1, 1:-1] &= ok[1 + dr:ok.shape[0] - 1 + dr,
                                            1 + dc:ok.shape[1] - 1 + dc]
            rr, cc = np.nonzero(inner)
            if rr.size >= 20:
                out[label] = (swath, int(rr[rr.size // 2]), int(cc[rr.size // 2]))
    assert sorted(out) == list(range(1, 9))
    return out


def _bad_copy(tiny: Path, folder: Path, name: str, *, fwhm: bool, nan_band: bool) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    text = (tiny / f"{name}.hdr").read_text()
    if not fwhm:
        text = re.sub(r"(?m)^fwhm = \{[^}]*\}\n", "", text)
        assert "fwhm" not in text
    bbl = [0 if b in BAD[name] else 1 for b in range(200)]
    text += "bbl = {" + ", ".join(str(v) for v in bbl) + "}\n"
    if nan_band:
        text += "data ignore value = 65535\n"
    (folder / f"{name}.hdr").write_text(text)
    shutil.copyfile(tiny / f"{name}.bil", folder / f"{name}.bil")
    raw = np.memmap(folder / f"{name}.bil", dtype="<u2", mode="r+", shape=(200, 200, 640))
    rng = np.random.default_rng(len(name) + 7)
    raw[:, BAD[name], :] = rng.integers(0, 60000, size=(200, len(BAD[name]), 640))
    if nan_band:
        raw[:, NAN_BAND, :] = 65535
    raw.flush()
    del raw
    return folder / f"{name}.hdr"


def _survey(tiny: Path, dst: Path, swaths: dict, refs: dict) -> Path:
    doc = tomllib.loads((tiny / "survey.toml").read_text(encoding="utf-8"))
    doc["point_cloud"]["path"] = str((tiny / doc["point_cloud"]["path"]).resolve())
    doc["truth"]["path"] = str((tiny / doc["truth"]["path"]).resolve())
    for s in doc["flight"][0]["swath"]:
        s["path"] = str(swaths[s["name"]])
    for k, m in enumerate(doc["material"]):
        if refs is None:  # the library references
            m["reference"]["library"] = str((tiny / m["reference"]["library"]).resolve())
            continue
        swath, row, col = refs[k + 1]
        m["reference"] = {"swath": swath, "row": row, "col": col, "radius_px": 1}
    dst.mkdir(parents=True, exist_ok=True)
    (dst / "survey.toml").write_text(tomli_w.dumps(doc), encoding="utf-8")
    return dst / "survey.toml"


@pytest.fixture(scope="module")
def surveys(tiny, tmp_path_factory):
    base = tmp_path_factory.mktemp("bad-band-surveys")
    refs = _reference_pixels(tiny)
    out = {}
    for kind, fwhm, nan_band in (("fwhm", True, False), ("no-fwhm", False, False),
                                 ("fwhm-nan", True, True)):
        swaths = {n: _bad_copy(tiny, base / kind / "data", n, fwhm=fwhm,
                               nan_band=nan_band and n == "swath-2")
                  for n in ("swath-1", "swath-2")}
        out[kind] = _survey(tiny, base / kind, swaths, refs)
        out[f"{kind}-library"] = _survey(tiny, base / f"{kind}-library", swaths, None)
    clean = {n: tiny / f"{n}.hdr" for n in ("swath-1", "swath-2")}
    out["clean"] = _survey(tiny, base / "clean", clean, refs)
    return out


def test_swath_references_with_garbage_in_bad_bands_find_their_pixels(surveys):
    """(a) fwhm in the header and garbage in the bbl bands: every swath-pixel reference still
    finds its material (the reference is taken on the good bands, not resampled), as many
    pixels as in the clean swaths within 1 %; and (b) the labels do not depend on fwhm."""
    with_fwhm = pipeline.segment_survey(surveys["fwhm"])
    without = pipeline.segment_survey(surveys["no-fwhm"])
    clean = pipeline.segment_survey(surveys["clean"])
    for name in ("swath-1", "swath-2"):
        assert np.array_equal(with_fwhm[name].labels, without[name].labels)
        c, ref = with_fwhm[name].counts, clean[name].counts
        assert np.all(np.abs(c - ref) <= 0.01 * ref + 5), (name, c, ref)
    total = sum(with_fwhm[n].counts for n in with_fwhm)
    assert np.all(total > 1000), total


def test_library_references_fwhm_on_off_give_the_same_labels(surveys):
    """Library references resampled with the Gaussian SRF (fwhm) or linearly (none): on the
    demo's 1 nm library and 6 nm bands, the same labels, bad bands holding garbage."""
    with_fwhm = pipeline.segment_survey(surveys["fwhm-library"])
    without = pipeline.segment_survey(surveys["no-fwhm-library"])
    for name in ("swath-1", "swath-2"):
        assert np.array_equal(with_fwhm[name].labels, without[name].labels)
        assert with_fwhm[name].counts.sum() > 100_000


@pytest.fixture(scope="module")
def bad_run(surveys, tmp_path_factory):
    out = tmp_path_factory.mktemp("bad-run") / "results"
    return pipeline.run_survey(surveys["fwhm-nan"], out), out, surveys["fwhm-nan"]


def test_results_never_hold_a_bad_band(bad_run):
    """(c) brdf.npz, brdf.exr and the fits: no band any header marks bad,
    no band listed in neither header but NaN in a whole swath."""
    summary, out, survey = bad_run
    swath_1 = tomllib.loads(survey.read_text())["flight"][0]["swath"][0]["path"]
    wl_all = open_cube(swath_1).wavelengths_nm
    bad_nm = set(np.round(wl_all[sorted(set(BAD["swath-1"]) | set(BAD["swath-2"]))], 4))
    nan_nm = round(float(wl_all[NAN_BAND]), 4)
    assert summary["bands"]["count"] == 200 - len(bad_nm) - 1
    assert set(np.round(summary["bands"]["dropped"]["bad_bands_nm"], 4)) == bad_nm
    assert summary["bands"]["dropped"]["mostly_nan_nm"] == {"swath-2": [float(wl_all[NAN_BAND])]}
    checked = 0
    for m in summary["materials"]:
        if m["samples_used"] < 500:
            continue
        folder = out / "materials" / m["slug"]
        for table in (read_material_brdf(folder / "brdf.npz"),
                      read_material_brdf(folder / "brdf.exr")):
            wl = set(np.round(table["wavelengths_nm"], 4))
            assert len(wl) == summary["bands"]["count"]
            assert not wl & bad_nm and nan_nm not in wl
            assert np.isfinite(table["mean"][table["count"] > 0]).all()
        fit = fitting.fit_material(folder / "brdf.npz", "lambertian")
        assert not set(np.round(fit.wavelengths_nm, 4)) & bad_nm
        checked += 1
    assert checked >= 4


def test_a_mostly_nan_band_is_dropped_not_masking_the_swath(bad_run):
    """Swath 2's band 100 is NaN everywhere: dropped (noted in summary.json), so its pixels
    still segment; without the rule every pixel would be masked."""
    summary = bad_run[0]
    s2 = [s for s in summary["swaths"] if s["name"] == "swath-2"][0]
    assert s2["masked_pixels"] == 0
    assert sum(s2["segmented"]) > 100_000
    v = summary["validation"]["segmentation"]
    assert v["overall_accuracy"] > 0.95


def test_swaths_with_other_band_counts_share_the_wavelengths(tiny, tmp_path):
    """Swath 1 cut to bands 5-199 (195 bands) and swath 2 whole (200): every swath uses the
    wavelengths of the first, matched by wavelength, not index; the labels are those of the
    whole swaths with the band range starting at band 5. A first swath with bands the others
    lack is refused, naming the other swath's file."""
    from spectral_brdf.core.errors import InputError
    from spectral_brdf.core.io import envi

    src = open_cube(tiny / "swath-1.hdr")
    cut = envi.write_envi(
        tmp_path / "swath-1-cut.hdr",
        ((r0, b) for r0, b in src.iter_row_chunks(50, bands=np.arange(5, 200))),
        interleave="bip", dtype=np.float32, wavelengths_nm=src.wavelengths_nm[5:],
        fwhm_nm=src.fwhm_nm[5:], map_info=src.metadata["map_info"], lines=src.lines)
    refs = _reference_pixels(tiny)
    swaths = {"swath-1": cut, "swath-2": tiny / "swath-2.hdr"}
    survey = _survey(tiny, tmp_path / "cut", swaths, refs)
    got = pipeline.segment_survey(survey)

    whole = _survey(tiny, tmp_path / "whole", {n: tiny / f"{n}.hdr" for n in swaths}, refs)
    doc = tomllib.loads(whole.read_text())
    doc["brdf"]["band_range_nm"] = [float(src.wavelengths_nm[5]), 900.0]
    whole.write_text(tomli_w.dumps(doc))
    expected = pipeline.segment_survey(whole)
    for name in swaths:
        assert np.array_equal(got[name].labels, expected[name].labels), name
        assert got[name].counts.sum() > 100_000

    doc = tomllib.loads(survey.read_text())
    doc["flight"][0]["swath"].reverse()  # the whole swath first: the cut one lacks 440 nm
    survey.write_text(tomli_w.dumps(doc))
    with pytest.raises(InputError, match=r"swath-1-cut.hdr: has no band within 0.5 nm of 440 nm"):
        pipeline.segment_survey(survey)
