# SPDX-License-Identifier: GPL-3.0-or-later
"""A child process that opens fuzzed files with the project's readers, one request at a time.

Started by :class:`tests.fuzz.harness.Worker` under ``RLIMIT_AS`` (a memory cap); the parent
kills and restarts it when a request exceeds its time limit. One JSON line in, one out:

    {"kind": "cube", "path": "..."}  ->  {"outcome": "error" | "ok" | "invalid" | "traceback"
                                          | "memory", "message": "..."}

``ok`` means the reader succeeded *and* its result passed the checks of :func:`validate`
(the project's own invariants: shapes, dtypes, finite coordinates, values within bounds).
"""

from __future__ import annotations

import io
import json
import math
import sys
import traceback
import warnings

import numpy as np


def _cube(path):
    from spectral_brdf.core.io.cube import open_cube

    with open_cube(path) as cube:
        L, S, B = cube.shape
        assert L >= 1 and S >= 1 and B >= 1, cube.shape
        rows = min(L, 3)
        block = cube.read_rows(0, rows)
        assert block.shape == (rows, S, B) and block.dtype == np.float32, block.shape
        last = cube.read_rows(L - 1, L)
        assert last.shape == (1, S, B)
        if cube.wavelengths_nm is not None:
            wl = np.asarray(cube.wavelengths_nm)
            assert wl.shape == (B,) and np.isfinite(wl).all() and (wl > 0).all()
        if cube.transform is not None:
            x, y = cube.transform.pixel_to_map(np.array([0.0, S]), np.array([0.0, L]))
            assert np.isfinite(x).all() and np.isfinite(y).all()
        for chunk in cube.iter_row_chunks(max(1, min(L, 64))):
            break
    return f"{L}x{S}x{B}"


def _cloud(path):
    from spectral_brdf.core.io.pointcloud import read_point_cloud

    cloud = read_point_cloud(path, origin="auto")
    n = cloud.count
    assert n >= 1 and cloud.xyz.shape == (n, 3) and np.isfinite(cloud.xyz).all()
    if cloud.rgb is not None:
        assert cloud.rgb.shape == (n, 3)
        finite = cloud.rgb[np.isfinite(cloud.rgb)]
        assert finite.size == 0 or (finite.min() >= 0 and finite.max() <= 1.0 + 1e-6), \
            (finite.min(), finite.max())
    if cloud.classification is not None:
        assert cloud.classification.shape == (n,) and cloud.classification.dtype == np.uint8
    return f"{n} points"


def _library(path):
    from spectral_brdf.core.io.spectra import read_envi_library

    lib = read_envi_library(path)
    wl = np.asarray(lib.wavelengths_nm)
    assert lib.reflectance.shape == (len(lib.names), wl.size) and wl.size >= 1
    assert np.isfinite(wl).all() and (np.diff(wl) > 0).all()
    return f"{len(lib.names)} spectra"


def _spectrum(path):
    from spectral_brdf.core.io.spectra import read_spectrum

    s = read_spectrum(path)
    wl = np.asarray(s.wavelengths_nm)
    assert wl.ndim == 1 and wl.size >= 1 and s.reflectance.shape == wl.shape
    assert np.isfinite(wl).all() and (np.diff(wl) > 0).all() and (wl > 0).all()
    return f"{wl.size} values"


def _survey(path):
    from spectral_brdf.core import limits
    from spectral_brdf.core.io import survey as sv

    s = sv.load_survey(path)
    b = s.brdf
    assert 3 <= b.knn <= sv.MAX_KNN
    assert 2 <= len(b.theta_i_edges_deg) <= sv.MAX_THETA_I_EDGES
    cells = (len(b.theta_i_edges_deg) - 1) * b.theta_o_bins * b.phi_o_bins
    assert cells <= sv.MAX_GRID_CELLS
    assert 1 <= len(s.materials) <= 255
    for m in s.materials:
        assert 0 < m.threshold_rad <= math.pi / 2 and len(m.slug) <= sv.MAX_NAME_CHARS
    for f in s.flights:
        el, az = f.sun.angles_deg()
        assert 0 < el <= 90 and 0 <= az < 360
    out = limits.check_run(s, s.path.parent)
    if out:
        assert out["memory_total"] <= out["budget"]
    return f"{len(s.materials)} materials"


def _truth(path, survey_path):
    from spectral_brdf.core.io.survey import load_survey
    from spectral_brdf.core.io.truth import load_truth

    doc = load_truth(path, load_survey(survey_path))
    assert isinstance(doc, dict) and doc["materials"] and doc["swaths"]
    return f"{len(doc['materials'])} materials"


def _info(path):
    from spectral_brdf.core import cli

    out, err = io.StringIO(), io.StringIO()
    old = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = out, err
    try:
        rc = cli.main(["info", path])
    finally:
        sys.stdout, sys.stderr = old
    text = err.getvalue()
    if rc == 2:
        lines = text.strip("\n").split("\n")
        msg = lines[-1].split("error: ", 1)[-1]
        from spectral_brdf.core.errors import InputError

        if len(lines) != 1:
            raise AssertionError(f"more than one line on stderr: {text[-2000:]}")
        raise InputError(None, msg)
    assert rc == 0 and not text.strip(), (rc, text[-2000:])
    assert out.getvalue().strip()
    return "described"


KINDS = {"cube": _cube, "cloud": _cloud, "library": _library, "spectrum": _spectrum,
         "survey": _survey, "info": _info}


def handle(request: dict) -> dict:
    from spectral_brdf.core.errors import InputError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a reader's warning is not a clean outcome either
            if request["kind"] == "truth":
                summary = _truth(request["path"], request["survey"])
            else:
                summary = KINDS[request["kind"]](request["path"])
    except InputError as err:
        return {"outcome": "error", "message": str(err)}
    except AssertionError as exc:
        return {"outcome": "invalid", "message": f"{exc!r}\n{traceback.format_exc()[-3000:]}"}
    except MemoryError:
        return {"outcome": "memory", "message": traceback.format_exc()[-3000:]}
    except Warning as w:
        return {"outcome": "warning", "message": f"{type(w).__name__}: {w}\n"
                                                 f"{traceback.format_exc()[-3000:]}"}
    except BaseException:  # noqa: BLE001 - every other exception is a finding
        return {"outcome": "traceback", "message": traceback.format_exc()[-4000:]}
    return {"outcome": "ok", "message": summary}


def main() -> None:
    proto = sys.stdout
    sys.stdout = sys.stderr  # whatever a library prints does not mix with the replies
    for line in sys.stdin:
        reply = handle(json.loads(line))
        proto.write(json.dumps(reply) + "\n")
        proto.flush()


if __name__ == "__main__":
    main()
