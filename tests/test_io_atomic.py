# SPDX-License-Identifier: GPL-3.0-or-later
"""Atomic writes (core/io/atomic.py): the target appears complete or not at all."""

from __future__ import annotations

import numpy as np
import pytest

from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io.atomic import atomic_output, replace_atomically


def test_atomic_output(tmp_path):
    with atomic_output(tmp_path / "a.txt", tmp_path / "b.txt") as (ta, tb):
        ta.write_text("A")
        tb.write_text("B")
        assert not (tmp_path / "a.txt").exists()
    assert (tmp_path / "a.txt").read_text() == "A" and (tmp_path / "b.txt").read_text() == "B"
    with pytest.raises(KeyError):
        with atomic_output(tmp_path / "c.txt") as (tc,):
            tc.write_text("C")
            raise KeyError("fail")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]


def test_atomic_output_keeps_the_suffix_and_refuses_a_missing_folder(tmp_path):
    with atomic_output(tmp_path / "x.npy") as (tmp,):
        assert tmp.parent == tmp_path and tmp.suffix == ".npy" and tmp.name.startswith(".")
        np.save(tmp, np.arange(3))  # numpy adds no second suffix
    np.testing.assert_array_equal(np.load(tmp_path / "x.npy"), np.arange(3))
    with pytest.raises(InputError, match="output folder does not exist"):
        with atomic_output(tmp_path / "missing" / "y.txt"):
            pass


def test_replace_atomically_creates_folders_and_leaves_nothing_on_error(tmp_path):
    target = tmp_path / "a" / "b" / "c.json"
    replace_atomically(target, lambda p: p.write_text("{}"))
    assert target.read_text() == "{}"

    def failing(p):
        p.write_text("half")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        replace_atomically(target, failing)
    assert target.read_text() == "{}"
    assert [p.name for p in target.parent.iterdir()] == ["c.json"]
