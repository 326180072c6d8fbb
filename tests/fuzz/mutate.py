# SPDX-License-Identifier: GPL-3.0-or-later
"""Hypothesis strategies that damage real files: bytes, header text lines, TOML/JSON trees."""

from __future__ import annotations

import math
import re
import struct

from hypothesis import strategies as st

INTERESTING_INTS = (0, 1, 2, 3, 7, 255, 256, 65535, 65536, 2**31 - 1, 2**31, 2**32 - 1,
                    2**63 - 1)
INTERESTING_TOKENS = ("0", "-1", "1", "2", "3", "10", "99", "1e308", "-1e308", "nan", "inf",
                      "-inf", "4294967295", "18446744073709551615", "99999999999", "", "{",
                      "}", "{}", "{ 1, 2", "abc", "1.5", "\x00", "é", "0x10", ",", "  ",
                      "bsq", "bil", "bip", "12", "5", "4", "Micrometers", "nm", "Unknown")


def bytes_ops(header_bytes: int = 512):
    """A recipe of 1-3 byte operations for :func:`apply_bytes` (printed small on failure)."""
    pos = st.tuples(st.booleans(), st.integers(0, 2**24))  # (in the header?, position)
    op = st.one_of(
        st.tuples(st.just("truncate"), st.sampled_from((0, 1, 0.01, 0.1, 0.25, 0.5, 0.9, 0.999))),
        st.tuples(st.just("set"), pos, st.integers(0, 255)),
        st.tuples(st.just("int16"), pos, st.sampled_from(INTERESTING_INTS + ("n", "2n", "n/2"))),
        st.tuples(st.just("int32"), pos, st.sampled_from(INTERESTING_INTS + ("n", "2n", "n/2"))),
        st.tuples(st.just("insert"), pos, st.binary(min_size=1, max_size=16)),
        st.tuples(st.just("delete"), pos, st.integers(1, 64)),
    )
    return st.tuples(st.just(int(header_bytes)), st.lists(op, min_size=1, max_size=3))


def apply_bytes(data: bytes, recipe) -> bytes:
    """Apply a :func:`bytes_ops` recipe to ``data``."""
    header_bytes, ops = recipe
    out = bytearray(data)
    for op in ops:
        n = len(out)
        if n == 0:
            break
        if op[0] == "truncate":
            cut = op[1]
            out = out[:cut if isinstance(cut, int) else int(n * cut)]
            continue
        in_header, raw = op[1]
        pos = raw % (min(n, header_bytes) if in_header else n)
        if op[0] == "set":
            out[pos] = op[2]
        elif op[0] in ("int16", "int32"):
            fmt, size = ("<H", 2) if op[0] == "int16" else ("<I", 4)
            value = {"n": n, "2n": 2 * n, "n/2": n // 2}.get(op[2], op[2])
            value &= (1 << (8 * size)) - 1
            out[pos:pos + size] = struct.pack(fmt, value)[:max(0, n - pos)]
        elif op[0] == "insert":
            out[pos:pos] = op[2]
        else:
            del out[pos:pos + op[2]]
    return bytes(out)


_ADDED_LINES = ("garbage", "= 3", "lines = 0", "bands = 1", "samples = 99999999",
                "header offset = 1000000", "data type = 99", "byte order = 1",
                "element vertex 3", "end_header", "{", "ENVI")


def text_ops():
    """A recipe of 1-3 line operations for :func:`apply_text`."""
    line = st.integers(0, 2**16)
    op = st.one_of(
        st.tuples(st.just("value"), line, st.sampled_from(INTERESTING_TOKENS)),
        st.tuples(st.just("number"), line, st.integers(0, 16), st.sampled_from(INTERESTING_TOKENS)),
        st.tuples(st.just("delete"), line),
        st.tuples(st.just("duplicate"), line),
        st.tuples(st.just("add"), line, st.sampled_from(_ADDED_LINES)),
        st.tuples(st.just("key"), line, st.sampled_from(("x", "", "ENVI", "wavelength units"))),
    )
    return st.lists(op, min_size=1, max_size=3)


def apply_text(text: str, ops) -> str:
    """Apply a :func:`text_ops` recipe: a value or a number token replaced, a line deleted,
    duplicated or added, a key renamed."""
    lines = text.split("\n")
    for op in ops:
        if not lines:
            lines = [""]
        i = op[1] % len(lines)
        line = lines[i]
        if op[0] == "value" and "=" in line:
            lines[i] = f"{line.split('=', 1)[0]}= {op[2]}"
        elif op[0] == "number":
            nums = list(re.finditer(r"-?\d+(\.\d+)?([eE][-+]?\d+)?", line))
            if nums:
                m = nums[op[2] % len(nums)]
                lines[i] = line[:m.start()] + op[3] + line[m.end():]
        elif op[0] == "delete":
            del lines[i]
        elif op[0] == "duplicate":
            lines.insert(i, line)
        elif op[0] == "add":
            lines.insert(i, op[2])
        elif op[0] == "key" and line:
            lines[i] = op[2] + line[3:]
    return "\n".join(lines)


VALUE_POOL = (0, -1, 1, 2, 3, 10, 90, 91, 360, 361, 100000, 2**63 - 1, -(2**63), 1.5, -1e308,
              1e308, math.inf, -math.inf, math.nan, 0.0, True, False, "", "x", "a" * 300,
              "red roof tile", "swath-1", "swath-2", "../missing.laz", "cloud.laz", "/dev/zero",
              "2500-06-21T12:00:00Z", "9999-01-01T00:00:00", "1899-12-31T23:00:00Z", [], [0],
              [0, 1], [1, 0], list(range(91)), [440.0, 441.0], [0.0, 90.0], {}, {"a": 1},
              ["x", 1])


def _leaves(doc, path=()):
    """Every (path, value) of a TOML/JSON tree, containers included."""
    yield path, doc
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(doc, list):
        for k, v in enumerate(doc[:4]):
            yield from _leaves(v, path + (k,))


def _set(doc, path, value):
    node = doc
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value


def _delete(doc, path):
    node = doc
    for k in path[:-1]:
        node = node[k]
    del node[path[-1]]


@st.composite
def tree_mutation(draw, doc, pool=VALUE_POOL):
    """A deep copy of ``doc`` with 1-3 edits: a value replaced from ``pool``, a key or item
    deleted, an unknown key added, a list item duplicated."""
    import copy

    doc = copy.deepcopy(doc)
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p, _ in _leaves(doc) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        op = draw(st.sampled_from(("set", "set", "set", "delete", "add", "duplicate")))
        try:
            if op == "set":
                _set(doc, path, copy.deepcopy(draw(st.sampled_from(pool))))
            elif op == "delete":
                _delete(doc, path)
            elif op == "add":
                node = doc
                for k in path[:-1]:
                    node = node[k]
                if isinstance(node, dict):
                    node[draw(st.sampled_from(("extra", "knn", "name", "path", "label")))] = \
                        copy.deepcopy(draw(st.sampled_from(pool)))
            else:
                node = doc
                for k in path[:-1]:
                    node = node[k]
                if isinstance(node, list):
                    node.append(copy.deepcopy(node[path[-1]]))
        except (KeyError, IndexError, TypeError):
            pass
    return doc
