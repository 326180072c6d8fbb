# SPDX-License-Identifier: GPL-3.0-or-later
"""Streaming reads with positioned reads (os.preadv) instead of memory-map slices.

* Row reads equal the memory-map reads (the previous implementation, still used by
  ``read_pixels``) and Spectral Python, value for value and in memory order, for BSQ/BIL/BIP,
  every dtype, both byte orders, band subsets, ignore values, scale and offset.
* The read plan: one read per chunk for BIL/BIP, one per band for BSQ, band runs for thin
  BIL subsets (counted by wrapping ``os.preadv``).
* A ~400 MB BIL swath streamed in a child process leaves its peak RSS (VmHWM) flat, while
  the same pass over the memory map grows it by about the file size (the control that shows
  the measurement sees what the change removes).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import spectral.io.envi as spy_envi
import tifffile

from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io import cube as cube_mod
from spectral_brdf.core.io import envi
from spectral_brdf.core.io.cube import _layout_rows, open_cube

DTYPES = [np.uint8, np.int16, np.uint16, np.int32, np.uint32, np.int64, np.float32, np.float64,
          np.complex64]
L, S, B = 23, 9, 13
MASK = np.zeros(B, bool)
MASK[[0, 4, 5, 12]] = True
BAND_SELECTIONS = [None, slice(3, 9), slice(1, 12, 4), slice(None, None, -2), [11, 0, 5, 5, 6],
                   [2, 3, 4], MASK, 7, -1, []]


def _ignore_for(dt) -> float:
    dt = np.dtype(dt)
    if dt.kind == "u":
        return float(np.iinfo(dt).max) if dt.itemsize < 8 else 4095.0
    return -1.0 if dt.kind == "i" else -9999.0


def _cube_values(dt, rng) -> np.ndarray:
    """(L, S, B) raw values with ignore values and, for floats, a NaN."""
    a = rng.integers(0, 3000, size=(L, S, B))
    if np.dtype(dt).kind == "c":
        a = a * (1 + 0.5j)
    a = a.astype(dt)
    a[2, 3, :] = _ignore_for(dt)
    a[5, :, 1] = _ignore_for(dt)
    if np.dtype(dt).kind == "f":
        a[7, 8, 2] = np.nan
    return a


def _memmap_read(cube, row0, row1, bands):
    """What read_rows returned before: a slice of the memory map, converted."""
    sel, idx = cube._band_sel(bands)
    return cube._physical(_layout_rows(cube.raw, cube.interleave, row0, row1, sel), idx)


def _memory_order(a: np.ndarray) -> list:
    """Axes from the largest stride to the smallest (ties broken by axis)."""
    return sorted(range(a.ndim), key=lambda ax: (-abs(a.strides[ax]), ax))


def _same(got, want):
    assert got.dtype == want.dtype and got.shape == want.shape
    assert np.array_equal(got, want, equal_nan=True)
    if got.size and min(got.shape) > 1:
        assert _memory_order(got) == _memory_order(want)


@pytest.mark.parametrize("interleave", ["bsq", "bil", "bip"])
@pytest.mark.parametrize("byte_order", [0, 1])
def test_rows_equal_memmap_and_truth_every_dtype(tmp_path, interleave, byte_order, monkeypatch):
    rng = np.random.default_rng(11)
    for dt in DTYPES:
        a = _cube_values(dt, rng)
        ign = _ignore_for(dt)
        hdr = envi.write_envi(tmp_path / f"c_{np.dtype(dt).name}.hdr", a, interleave=interleave,
                              byte_order=byte_order, reflectance_scale_factor=100.0,
                              data_ignore_value=ign)
        cube = open_cube(hdr)
        assert cube._fd is not None
        assert cube.dtype.itemsize == 1 or cube.dtype.isnative == (byte_order == 0)
        for bands in BAND_SELECTIONS:
            idx = cube.band_indices(bands)
            # ground truth from the array written, same operations as the contract states
            raw = a[:, :, idx]
            want = raw.astype(cube.out_dtype)
            want[raw == ign] = np.nan
            want /= np.float32(100.0)
            for rows in (1, 5, 23, 100):
                got = list(cube.iter_row_chunks(rows, bands=bands))
                assert [r for r, _ in got] == list(range(0, L, rows))
                for r0, block in got:
                    _same(block, _memmap_read(cube, r0, min(r0 + rows, L), bands))
                assert np.array_equal(np.concatenate([b for _, b in got]), want, equal_nan=True)
            for piece_bytes in (1, 100, 1 << 19):  # one row (BSQ: band) a piece, a few, all
                monkeypatch.setattr(cube_mod, "_PIECE_BYTES", piece_bytes)
                _same(cube.read_rows(4, 17, bands), _memmap_read(cube, 4, 17, bands))
                _same(cube.read_rows(0, L, bands), _memmap_read(cube, 0, L, bands))
                assert cube.read_rows(6, 6, bands).shape == (0, S, idx.size)
        cube.close()


@pytest.mark.parametrize("interleave", ["bsq", "bil", "bip"])
def test_rows_equal_spectral_python_with_gain_offset(tmp_path, interleave):
    """Spectral Python (peer reader) on a big-endian int16 file with a header offset and
    ENVI gains/offsets; the map is set to None so only positioned reads can answer."""
    rng = np.random.default_rng(5)
    a = rng.integers(-2000, 3000, size=(L, S, B)).astype(np.int16)
    layout = {"bsq": (2, 0, 1), "bil": (0, 2, 1), "bip": (0, 1, 2)}[interleave]
    (tmp_path / "g.img").write_bytes(b"\x07" * 300 + a.transpose(layout).astype(">i2").tobytes())
    gains = ", ".join(str(1 + b / 10) for b in range(B))
    offsets = ", ".join(str(b - 5) for b in range(B))
    (tmp_path / "g.hdr").write_text(
        f"ENVI\nsamples = {S}\nlines = {L}\nbands = {B}\nheader offset = 300\ndata type = 2\n"
        f"interleave = {interleave}\nbyte order = 1\ndata gain values = {{{gains}}}\n"
        f"data offset values = {{{offsets}}}\n")
    spy = spy_envi.open(str(tmp_path / "g.hdr"), str(tmp_path / "g.img"))
    cube = open_cube(tmp_path / "g.hdr")
    gain = 1 + np.arange(B) / 10
    cube.raw = None  # the streaming path must not need the memory map
    for bands in ([0, 12, 3], slice(2, 11), None):
        idx = cube.band_indices(bands)
        ref = np.asarray(spy.read_subregion((3, 20), (0, S), list(idx)))
        assert np.array_equal(ref, a[3:20][:, :, idx])
        got = np.concatenate([b for _, b in cube.iter_row_chunks(4, bands, row0=3, row1=20)])
        assert np.allclose(got, ref * gain[idx] + (np.arange(B)[idx] - 5), rtol=1e-6, atol=1e-3)


def test_ignore_mask_in_raw_dtype_equals_numpy_comparison():
    """The ignore-value mask compared in the disk dtype equals numpy's own ``raw == value``
    (which casts the integers to float first) for values in and out of the dtype's range."""
    for dt in (np.uint8, np.int16, ">u2", np.int32, ">u4", np.float32, ">f8", np.int64,
               np.complex64):
        dt = np.dtype(dt)
        if dt.kind in "ui":
            info = np.iinfo(dt)
            raw = np.array([info.min, info.min + 1, 0, 1, 255, 9999, info.max - 1, info.max]
                           ).astype(dt)
        else:
            raw = np.array([-9999.1, -9999.0, 0.0, 1.5, 1e20, 65535.0, np.inf, np.nan],
                           np.float64).astype(dt)
        for ign in (-9999.1, -9999.0, -1.0, 0.0, 1.0, 1.5, 255.0, 9999.0, 65535.0, 1e20,
                    float(2 ** 31), float(2 ** 31 - 1), float(2 ** 32 - 1), -float(2 ** 31),
                    float("inf"), -float("inf")):
            mask = cube_mod._ignore_mask(raw, ign)
            want = raw == ign
            assert np.array_equal(np.zeros(raw.shape, bool) if mask is None else mask, want), \
                (dt, ign)


class _CountingPreadv:
    def __init__(self):
        self.calls = 0
        self.real = os.preadv

    def __call__(self, fd, buffers, offset):
        self.calls += 1
        return self.real(fd, buffers, offset)


def test_read_plan_counts_positioned_reads(tmp_path, monkeypatch):
    """640 samples x 200 bands uint16 (a push-broom line): one read per chunk for BIL/BIP,
    one per selected band for BSQ (runs merged only for full planes), band runs row by row
    for a thin BIL subset, the whole rows for a thick one."""
    rng = np.random.default_rng(2)
    a = rng.integers(0, 10000, size=(12, 640, 200)).astype(np.uint16)
    cubes = {il: open_cube(envi.write_envi(tmp_path / f"p_{il}.hdr", a, interleave=il))
             for il in ("bsq", "bil", "bip")}
    counter = _CountingPreadv()
    monkeypatch.setattr(os, "preadv", counter)
    monkeypatch.setattr(cube_mod, "_PIECE_BYTES", 1 << 40)  # the plan of one whole chunk

    def reads(il, bands, row0=2, row1=10, rows=None):
        counter.calls = 0
        if rows is None:
            got = cubes[il].read_rows(row0, row1, bands)
        else:
            got = np.concatenate([b for _, b in cubes[il].iter_row_chunks(rows, bands, row0, row1)])
        assert np.array_equal(got, a[row0:row1][:, :, cubes[il].band_indices(bands)])
        return counter.calls

    thin = [3, 4, 5, 100, 101]  # two runs of consecutive bands
    assert reads("bip", None) == 1 and reads("bip", thin) == 1
    assert reads("bil", None) == 1
    most = np.flatnonzero(np.arange(200) % 10 != 0)  # 180 bands in 20 runs
    assert reads("bil", most) == 1  # most bands in many runs: whole rows, then a take
    assert reads("bil", slice(0, 150)) == 8  # one long run: one read per row moves less
    assert reads("bil", thin) == 8 * 2  # 8 rows x 2 runs (10 of 200 bands)
    assert reads("bil", slice(3, 6)) == 8  # one run per row
    assert reads("bil", thin, rows=3) == 8 * 2
    assert reads("bsq", None) == 200 and reads("bsq", thin) == 5
    assert reads("bsq", thin, row0=0, row1=12) == 2  # full planes: runs are contiguous
    assert reads("bsq", None, row0=0, row1=12) == 1
    assert reads("bip", None, rows=3) == 3  # 8 rows in chunks of 3
    # pieces of about _PIECE_BYTES (512 KiB) are read and converted at a time
    monkeypatch.setattr(cube_mod, "_PIECE_BYTES", 512 << 10)
    assert reads("bip", None) == 4 and reads("bil", None) == 4  # 2 rows of 256 kB a piece
    assert reads("bil", thin) == 8 * 2  # 10 bands: 25.6 kB a row, all 8 rows in one piece
    assert reads("bsq", None) == 200  # 51 bands of 8 rows a piece, a read per band
    assert reads("bsq", None, row0=0, row1=12) == 6  # full planes: 34 bands a piece
    # the two BIL plans agree value for value and in memory order
    for bands in (thin, slice(3, 6), [7, 1, 1, 150], slice(10, 190, 45)):
        for cost in (0, 1 << 40):  # every subset by runs / every subset as whole rows
            monkeypatch.setattr(cube_mod, "_READ_CALL_BYTES", cost)
            _same(cubes["bil"].read_rows(1, 11, bands), _memmap_read(cubes["bil"], 1, 11, bands))


@pytest.mark.parametrize("fallback", ["pread", "seek"])
def test_platforms_without_preadv(tmp_path, monkeypatch, fallback):
    """Windows has neither os.preadv nor os.pread: seek + read under a lock; old macOS
    builds have os.pread only. Both give the same blocks as the memory map."""
    rng = np.random.default_rng(4)
    a = rng.integers(0, 60000, size=(30, 11, 7)).astype(np.uint16)
    monkeypatch.setattr(cube_mod, "_HAS_PREADV", False)
    if fallback == "seek":
        monkeypatch.delattr(os, "pread")
    for il in ("bsq", "bil", "bip"):
        cube = open_cube(envi.write_envi(tmp_path / f"w_{il}.hdr", a, interleave=il,
                                         data_ignore_value=7))
        for bands in (None, [6, 0, 1, 2], slice(1, 5)):
            for piece_bytes, call_bytes in ((1, 1 << 14), (1 << 19, 1 << 14), (1 << 19, 0)):
                monkeypatch.setattr(cube_mod, "_PIECE_BYTES", piece_bytes)
                monkeypatch.setattr(cube_mod, "_READ_CALL_BYTES", call_bytes)  # 0: BIL by runs
                for r0, block in cube.iter_row_chunks(8, bands):
                    _same(block, _memmap_read(cube, r0, min(r0 + 8, 30), bands))
        os.truncate(cube.data_path, 100)
        with pytest.raises(InputError, match="truncated"):
            cube.read_rows(0, 30)
        cube.close()


def test_next_chunk_is_prefetched(tmp_path, monkeypatch):
    """Before chunk k is converted, WILLNEED advice covers every byte chunk k+1 reads."""
    rng = np.random.default_rng(6)
    a = rng.integers(0, 10000, size=(20, 640, 40)).astype(np.uint16)
    advised, reads, current = {}, {}, [None]  # by chunk row0: byte ranges
    real_preadv, real_read_physical = os.preadv, cube_mod.SpectralCube._read_physical

    def advise(fd, off, n, advice):
        assert advice == os.POSIX_FADV_WILLNEED
        advised.setdefault(current[0], []).append((off, off + n))

    def preadv(fd, buffers, off):
        got = real_preadv(fd, buffers, off)
        reads.setdefault(current[0], []).append((off, off + got))
        return got

    def read_physical(self, row0, *args):
        current[0] = row0
        return real_read_physical(self, row0, *args)

    def covered(lo, hi, ranges):
        for a0, a1 in sorted(ranges):
            if a0 <= lo < a1:
                lo = a1
        return lo >= hi

    monkeypatch.setattr(os, "posix_fadvise", advise)
    monkeypatch.setattr(os, "preadv", preadv)
    monkeypatch.setattr(cube_mod.SpectralCube, "_read_physical", read_physical)
    for il in ("bsq", "bil", "bip"):
        cube = open_cube(envi.write_envi(tmp_path / f"f_{il}.hdr", a, interleave=il))
        for bands in (None, [3, 4, 30], slice(0, 40, 2)):
            for cost in (1 << 14, 0):  # 0: BIL subsets are read run by run
                monkeypatch.setattr(cube_mod, "_READ_CALL_BYTES", cost)
                advised.clear()
                reads.clear()
                current[0] = None
                blocks = list(cube.iter_row_chunks(6, bands))
                assert np.array_equal(np.concatenate([b for _, b in blocks]),
                                      a[:, :, cube.band_indices(bands)])
                # advice given before chunk 0 ran (key None) is for chunk 6, and so on
                assert sorted(reads) == [0, 6, 12, 18]
                assert set(advised) == {None, 0, 6}  # nothing after the last chunk
                for before, chunk in ((None, 6), (0, 12), (6, 18)):
                    for lo, hi in reads[chunk]:
                        assert covered(lo, hi, advised[before]), (il, bands, chunk, lo, hi)
        cube.close()


def test_buffer_is_reused_across_chunks(tmp_path, monkeypatch):
    a = np.arange(40 * 6 * 5, dtype=np.float32).reshape(40, 6, 5)
    cube = open_cube(envi.write_envi(tmp_path / "r.hdr", a, interleave="bil"))
    seen = []
    real = cube_mod.ReadBuffer.take

    def take(self, nbytes):
        out = real(self, nbytes)
        seen.append(out.__array_interface__["data"][0] if out.size else None)
        return out

    monkeypatch.setattr(cube_mod.ReadBuffer, "take", take)
    blocks = list(cube.iter_row_chunks(8))
    assert len(seen) == 5 and len(set(seen)) == 1  # one raw buffer for the five chunks
    assert np.array_equal(np.concatenate([b for _, b in blocks]), a)  # blocks are copies


@pytest.mark.parametrize("planar", ["contig", "separate"])
@pytest.mark.parametrize("byteorder", ["<", ">"])
def test_geotiff_memmappable_rows_use_positioned_reads(tmp_path, planar, byteorder, monkeypatch):
    rng = np.random.default_rng(8)
    a = rng.integers(0, 4000, size=(37, 45, 6)).astype(np.uint16)
    a[3, 4, :] = 9999
    data = a if planar == "contig" else a.transpose(2, 0, 1)
    path = tmp_path / "t.tif"
    tifffile.imwrite(path, data, photometric="minisblack", planarconfig=planar, rowsperstrip=8,
                     byteorder=byteorder, extratags=[(42113, "s", 0, "9999", True)])
    peer = tifffile.imread(path)
    cube = open_cube(path)
    assert cube.storage == "memmap" and cube._fd is not None
    counter = _CountingPreadv()
    monkeypatch.setattr(os, "preadv", counter)
    for bands in (None, [5, 0, 2], slice(1, 4)):
        idx = cube.band_indices(bands)
        want = np.where(a == 9999, np.nan, a.astype(np.float32))[:, :, idx]
        ref = peer if planar == "contig" else peer.transpose(1, 2, 0)
        assert np.array_equal(ref, a)
        counter.calls = 0
        blocks = list(cube.iter_row_chunks(10, bands))
        assert counter.calls == (4 if planar == "contig" else 4 * idx.size)
        for r0, block in blocks:
            _same(block, _memmap_read(cube, r0, min(r0 + 10, 37), bands))
        assert np.array_equal(np.concatenate([b for _, b in blocks]), want, equal_nan=True)
    cube.close()
    assert cube._fd is None
    with pytest.raises(ValueError):
        cube.read_rows(0, 2)


def test_truncated_file_and_closed_cube(tmp_path):
    a = np.ones((20, 8, 4), np.float32)
    hdr = envi.write_envi(tmp_path / "t.hdr", a, interleave="bil")
    cube = open_cube(hdr)
    assert cube.read_rows(18, 20).shape == (2, 8, 4)
    os.truncate(cube.data_path, 10 * 8 * 4 * 4)  # shrinks under the open cube
    with pytest.raises(InputError) as err:
        cube.read_rows(15, 20)
    assert str(err.value).startswith(str(cube.data_path)) and "truncated" in str(err.value)
    assert "\n" not in str(err.value)
    assert cube.read_rows(0, 10).shape == (10, 8, 4)  # the rows still there read fine
    cube.close()
    assert cube._fd is None and cube.raw is None
    with pytest.raises(ValueError, match="closed"):
        cube.read_rows(0, 1)
    with pytest.raises(ValueError, match="closed"):
        cube.read_pixels([0], [0])


# -- peak resident set of a streamed swath -------------------------------------------------
_CHILD = r"""
import json, sys
import numpy as np
from spectral_brdf.core.io.cube import open_cube

def hwm_kb():
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])

cube = open_cube(sys.argv[1])
rows = int(sys.argv[2])
start = hwm_kb()
total = 0.0
for _, block in cube.iter_row_chunks(rows):
    total += float(block.sum(dtype=np.float64))
streamed = hwm_kb()
mapped_total = 0.0
for r0 in range(0, cube.lines, rows):  # control: the same pass through the memory map
    mapped_total += float(cube.raw[r0:r0 + rows].sum(dtype=np.float64))
mapped = hwm_kb()
print(json.dumps(dict(start_kb=start, streamed_kb=streamed, mapped_kb=mapped, total=total,
                      mapped_total=mapped_total)))
"""


def test_streaming_a_400mb_swath_keeps_peak_rss_flat(tmp_path):
    lines, samples, bands, rows = 1600, 640, 200, 32  # 409.6 MB of uint16 BIL
    base = ((np.arange(samples)[:, None] * 3 + np.arange(bands)[None, :]) % 4096).astype(np.uint16)
    expected = 0

    def swath():
        nonlocal expected
        for r0 in range(0, lines, 64):
            shift = ((np.arange(r0, min(r0 + 64, lines)) * 7) % 4096).astype(np.uint16)
            block = (base[None] + shift[:, None, None]) & np.uint16(4095)
            expected += int(block.sum(dtype=np.int64))
            yield r0, block

    hdr = envi.write_envi(tmp_path / "swath.hdr", swath(), interleave="bil", dtype=np.uint16)
    data = hdr.with_suffix(".img")
    try:
        assert data.stat().st_size == lines * samples * bands * 2
        proc = subprocess.run([sys.executable, "-c", _CHILD, str(hdr), str(rows)],
                              capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr
        out = json.loads(proc.stdout.strip().splitlines()[-1])
    finally:
        data.unlink()
    assert out["total"] == expected and out["mapped_total"] == expected  # every value read
    stream_growth_mb = (out["streamed_kb"] - out["start_kb"]) / 1024  # MiB
    mapped_growth_mb = (out["mapped_kb"] - out["streamed_kb"]) / 1024
    print(f"peak RSS growth: streamed {stream_growth_mb:.1f} MiB, memory map {mapped_growth_mb:.1f} MiB")
    assert stream_growth_mb < 150  # two 16 MB float32 chunks (one held by the loop) + a piece
    assert mapped_growth_mb > 250  # the memory-map pass keeps the touched file pages resident
