# SPDX-License-Identifier: GPL-3.0-or-later
"""Every survey key is documented, accepted, and read by the code that acts on it.

A key that ``load_survey`` validates and then nothing reads is a silent path (it once was so for
``quantity = "radiance"``): the user's setting would change nothing. This test lists the keys of
``core/io/survey.py`` against docs/SURVEY.md and against the modules that consume the parsed
fields.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from spectral_brdf.core.io import survey as survey_mod

ROOT = Path(__file__).resolve().parents[1]
DOC = (ROOT / "docs" / "SURVEY.md").read_text()

# key -> the dataclass field(s) it fills, where the names differ
FIELD_OF = {
    "survey": ("name", "crs"), "flight": ("flights",), "material": ("materials",),
    "swath": ("swaths",), "line_start": ("line_start_xy",), "line_end": ("line_end_xy",),
    "irradiance": ("irradiance_csv",), "trajectory": ("path",), "point_cloud": ("point_cloud",),
    "site_elevation_m": ("site_elevation_m",),
}


def _key_tables() -> dict[str, tuple[str, ...]]:
    return {name: value for name, value in vars(survey_mod).items()
            if re.fullmatch(r"_[A-Z_]+_KEYS", name) and isinstance(value, tuple)}


def _all_keys() -> set[str]:
    return {k for keys in _key_tables().values() for k in keys}


def _consumer_sources() -> str:
    files = [p for d in ("core", "operators", "panels") for p in (ROOT / d).rglob("*.py")
             if p.resolve() != Path(survey_mod.__file__).resolve()]
    files.append(ROOT / "blender_properties.py")
    return "\n".join(p.read_text() for p in files if p.is_file())


def test_the_key_tables_are_found():
    tables = _key_tables()
    assert "_TOP_KEYS" in tables and "_BRDF_KEYS" in tables and len(tables) >= 8


@pytest.mark.parametrize("key", sorted(_all_keys()))
def test_every_accepted_key_is_documented(key):
    assert re.search(rf"(^|[\s\[{{`,]){re.escape(key)}([\s\]=`]|$)", DOC, re.M), \
        f"survey key '{key}' is accepted by load_survey but not documented in docs/SURVEY.md"


def _dataclass_methods() -> str:
    """survey.py's own methods that consumers call (``Sun.angles_deg`` reads the site keys):
    the lines that read ``self.<field>``."""
    text = Path(survey_mod.__file__).read_text()
    return "\n".join(line for line in text.splitlines() if "self." in line)


@pytest.mark.parametrize("key", sorted(_all_keys()))
def test_every_accepted_key_is_read_by_the_code(key):
    sources = _consumer_sources() + "\n" + _dataclass_methods()
    fields = FIELD_OF.get(key, (key,))
    assert any(re.search(rf"\.{re.escape(f)}\b", sources) for f in fields), \
        (f"survey key '{key}' (field {', '.join(fields)}) is validated by load_survey but no "
         "module reads it: use it or refuse it")


def _documented_keys() -> set[str]:
    block = DOC.split("```toml", 1)[1].split("```", 1)[0]
    keys = set()
    for line in block.splitlines():
        line = line.split("#", 1)[0].strip()
        if m := re.fullmatch(r"\[\[?([a-z_.]+)\]\]?", line):
            keys.add(m.group(1).split(".")[-1])
        elif m := re.match(r"([a-z_]+)\s*=", line):
            keys.add(m.group(1))
            keys.update(re.findall(r"[{,]\s*([a-z_]+)\s*=", line))
    return keys


def test_every_documented_key_is_accepted():
    missing = _documented_keys() - _all_keys()
    assert not missing, f"docs/SURVEY.md shows keys load_survey refuses: {sorted(missing)}"
