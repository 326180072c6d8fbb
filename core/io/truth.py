# SPDX-License-Identifier: GPL-3.0-or-later
"""The ground truth of a synthetic survey (``truth.json``, docs/SURVEY.md "Ground truth"):
read and validated in one step, before any heavy work.

A truth file that does not follow the schema (``[]``, ``{}``, no ``materials``, a raster of
another size than its swath) is one :class:`~core.errors.InputError` line naming truth.json
and the key, instead of an AttributeError halfway through a run or a validation silently
dropped.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import InputError
from .guard import regular_file

__all__ = ["load_truth", "TRUTH_RASTERS"]

# raster key -> (smallest band count, what the bands are)
TRUTH_RASTERS = {
    "labels": (1, "uint8 label ids"),
    "normals": (3, "n_east, n_north, n_up"),
    "geometry": (6, "height_m, cos_theta_i, theta_i_deg, theta_o_deg, phi_o_deg, sunlit"),
}


def _kind(v) -> str:
    return {dict: "an object", list: "an array", str: "a string", bool: "a boolean",
            type(None): "null"}.get(type(v), "a number")


def load_truth(path, survey=None, check_rasters: bool = True) -> dict:
    """Read ``truth.json`` and check it against the documented schema.

    Parameters
    ----------
    path : path-like
        The truth file; raster paths inside it are relative to its folder.
    survey : core.io.survey.Survey, optional
        When given: every material label is one of the survey's materials, and
        (``check_rasters``) each truth raster of a swath of the survey has the lines and
        samples of that swath's cube (headers only are read). Truth swaths the survey does
        not use are checked for consistency among their own rasters.
    check_rasters : bool
        Open the truth rasters' headers and check their sizes and band counts.

    Returns
    -------
    dict
        The parsed document (unchanged).

    Raises
    ------
    InputError
        ``"<truth.json>: <key>: <problem>"``.
    """
    p = regular_file(path, "ground-truth file")
    try:
        doc = json.loads(p.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise InputError(p, "is not UTF-8 text (the ground truth is JSON)") from None
    except ValueError as exc:
        raise InputError(p, f"is not valid JSON ({exc})") from None
    except OSError as exc:
        raise InputError(p, f"cannot read: {exc.strerror or exc}") from None
    except RecursionError:
        raise InputError(p, "is nested too deeply to be a ground-truth file") from None
    if not isinstance(doc, dict):
        raise InputError(p, f"must be a JSON object with 'materials' and 'swaths', not "
                            f"{_kind(doc)}")
    for key in ("materials", "swaths"):
        if key not in doc:
            raise InputError(p, f"has no '{key}' (docs/SURVEY.md, \"Ground truth\")")
        if not isinstance(doc[key], list) or not doc[key]:
            raise InputError(p, f"'{key}' must be a non-empty array, not {_kind(doc[key])}"
                                + (" (empty)" if doc[key] == [] else ""))
    _check_materials(p, doc["materials"], survey)
    _check_swaths(p, doc["swaths"], survey, check_rasters)
    return doc


def _check_materials(p: Path, materials: list, survey) -> None:
    from ..brdf_models import model_from_dict

    n_survey = len(survey.materials) if survey is not None else 255
    seen = set()
    for k, m in enumerate(materials):
        where = f"materials[{k}]"
        if not isinstance(m, dict):
            raise InputError(p, f"{where} must be an object, not {_kind(m)}")
        label = m.get("label")
        if isinstance(label, bool) or not isinstance(label, int):
            raise InputError(p, f"{where}: 'label' must be an integer, not {_kind(label)}")
        if not 1 <= label <= n_survey:
            raise InputError(p, f"{where}: label {label} is not a material of the survey "
                                f"(1-{n_survey})")
        if label in seen:
            raise InputError(p, f"{where}: label {label} appears twice")
        seen.add(label)
        if "name" in m and not isinstance(m["name"], str):
            raise InputError(p, f"{where}: 'name' must be a string")
        if "model" not in m:
            raise InputError(p, f"{where}: has no 'model'")
        model_from_dict(m["model"], source=f"{p}: {where}: model")


def _check_swaths(p: Path, swaths: list, survey, check_rasters: bool) -> None:
    names = None if survey is None else [s.name for s in survey.swaths]
    seen = set()
    for k, s in enumerate(swaths):
        where = f"swaths[{k}]"
        if not isinstance(s, dict):
            raise InputError(p, f"{where} must be an object, not {_kind(s)}")
        name = s.get("name")
        if not isinstance(name, str) or not name:
            raise InputError(p, f"{where}: 'name' must be a non-empty string")
        where = f"swath '{name[:60]}'"
        if name in seen:
            raise InputError(p, f"{where} appears twice")
        seen.add(name)
        # a truth file may cover more swaths than a survey uses (a survey of one swath of the
        # demo): those are checked on their own, not against a swath
        rasters = {}
        for key in TRUTH_RASTERS:
            rel = s.get(key)
            if not isinstance(rel, str) or not rel:
                raise InputError(p, f"{where}: '{key}' must be the path of a raster, not "
                                    f"{_kind(rel)}")
            target = p.parent / rel
            if not target.exists():
                raise InputError(p, f"{where}: {key} '{rel}' does not exist (looked for "
                                    f"{target})")
            rasters[key] = regular_file(target, "truth raster")
        if check_rasters:
            _check_raster_shapes(p, where, rasters,
                                 survey.swath(name) if names and name in names else None)


def _check_raster_shapes(p: Path, where: str, rasters: dict, swath) -> None:
    from .cube import open_cube

    shape = None
    if swath is not None:
        cube = open_cube(swath.path)
        shape = (cube.lines, cube.samples)
        cube.close()
    for key, path in rasters.items():
        cube = open_cube(path)
        got, bands = (cube.lines, cube.samples), cube.bands
        cube.close()
        if shape is None:
            shape = got
        if got != shape:
            raise InputError(p, f"{where}: {key} raster {path.name} is {got[0]} x {got[1]}, the "
                                f"swath {shape[0]} x {shape[1]}")
        least, what = TRUTH_RASTERS[key]
        if bands < least:
            raise InputError(p, f"{where}: {key} raster {path.name} has {bands} bands, needs "
                                f"{least} ({what})")
