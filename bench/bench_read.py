# SPDX-License-Identifier: GPL-3.0-or-later
"""Benchmark of streaming row reads of a big ENVI cube (core/io/cube.py), baseline in the run.

A push-broom swath of 640 samples x N lines x 200 bands, uint16 BIL (N from the command line,
default 4000: 1.02 GB, the paper's 10,000 lines are 2.56 GB), is written to a temporary folder
with ``core.io.envi.write_envi`` from row chunks. Each pass reads the whole file in a fresh
child process (so that its peak RSS is its own) and prints the time and the peak RSS:

(a) raw:        ``os.read`` of the file bytes in 8 MB blocks (the baseline: the page cache or
                the disk, nothing else);
(b) memmap:     the previous ``iter_row_chunks``: memory-map slices converted to float32;
(c) madvise:    (b), then ``madvise(MADV_DONTNEED)`` on the pages of each chunk once converted;
(d) pread:      the current ``iter_row_chunks`` (positioned reads of 4 MiB pieces into a
                reused buffer, each converted to float32 into the chunk; WILLNEED advice
                for the next chunk before converting this one);
(e) pread-raw:  positioned reads of whole chunks into a reused buffer with the same advice,
                not converted (the I/O part of (d)).

The header is the usual sensor one: reflectance scale factor 10000 and a data ignore value
(one sample per line), so (b)-(d) cast, mask and scale every value.

Passes are interleaved over ``--repeat`` rounds after the write (which leaves the file in the
page cache when memory allows: the figures are page-cache bandwidth, not disk bandwidth); the
median time is reported, with the median CPU time of the process (user + system, less
sensitive to other load on a shared machine). MB/s are file bytes (1e6) per second; "x raw"
is the time of a pass over the time of (a); "growth" is the peak RSS of the pass minus the
RSS after imports and ``open_cube``. ``--cold`` evicts the file from the page cache before
each pass (``posix_fadvise(DONTNEED)``), so that the reads come from the disk. No assertion:
this prints figures and ratios.

    .venv/bin/python bench/bench_read.py 4000 --rows 64 --repeat 5 [--cold]
"""

from __future__ import annotations

import argparse
import json
import mmap
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SAMPLES, BANDS = 640, 200
IGNORE = 65535
MODES = ("raw", "memmap", "madvise", "pread", "pread-raw")


def _hwm_kb() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    return 0


def swath(lines: int, rows: int = 64):
    """uint16 (rows, 640, 200) blocks of a smooth pattern (cheap to make, not constant);
    the first sample of every line is the no-data value."""
    base = ((np.arange(SAMPLES)[:, None] * 3 + np.arange(BANDS)[None, :] * 11) % 4096
            ).astype(np.uint16)
    for r0 in range(0, lines, rows):
        shift = ((np.arange(r0, min(r0 + rows, lines)) * 7) % 4096).astype(np.uint16)
        block = (base[None] + shift[:, None, None]) & np.uint16(4095)
        block[:, 0, :] = IGNORE
        yield block


def child(mode: str, hdr: str, rows: int, cold: bool = False) -> dict:
    """One pass over the cube in this process; returns seconds and peak-RSS figures (VmHWM:
    ``ru_maxrss`` would also count the parent's resident set copied at fork)."""
    from spectral_brdf.core.io.cube import (ReadBuffer, _layout_rows, open_cube,
                                            prefetch_rows, pread_rows)

    cube = open_cube(hdr)
    nbytes = cube.data_path.stat().st_size
    lines = cube.lines
    sel, idx = cube._band_sel(None)
    row_bytes = cube.samples * cube.bands * cube.dtype.itemsize

    def memmap_chunks(release: bool):
        """The previous iter_row_chunks: memory-map slices, converted; optionally the
        chunk's pages are dropped from the resident set once converted."""
        mm = cube.raw._mmap  # the mmap object under the np.memmap (header offset 0 here)
        page = mmap.PAGESIZE
        for r in range(0, lines, rows):
            r1 = min(r + rows, lines)
            block = cube._physical(_layout_rows(cube.raw, cube.interleave, r, r1, sel), idx)
            if release:
                first = (r * row_bytes) // page * page
                mm.madvise(mmap.MADV_DONTNEED, first, r1 * row_bytes - first)
            yield r, block

    if cold:  # drop the file from the page cache (clean pages only: the parent fsynced it)
        fd = os.open(cube.data_path, os.O_RDONLY)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        os.close(fd)
    start_kb = _hwm_kb()
    t0 = time.perf_counter()
    c0 = time.process_time()
    if mode == "raw":
        fd = os.open(cube.data_path, os.O_RDONLY)
        try:
            while os.read(fd, 8 << 20):
                pass
        finally:
            os.close(fd)
    elif mode in ("memmap", "madvise"):
        for _ in memmap_chunks(mode == "madvise"):  # a consumer holds the previous block
            pass
    elif mode == "pread":
        for _ in cube.iter_row_chunks(rows):
            pass
    elif mode == "pread-raw":
        buf = ReadBuffer()
        for r in range(0, lines, rows):
            r1 = min(r + rows, lines)
            if r1 < lines:
                prefetch_rows(cube._fd, 0, cube.dtype, cube.interleave, cube.shape, r1,
                              min(r1 + rows, lines), idx)
            pread_rows(cube._fd, 0, cube.dtype, cube.interleave, cube.shape, r, r1, sel, idx,
                       buffer=buf)
    else:
        raise ValueError(mode)
    seconds = time.perf_counter() - t0
    cpu_seconds = time.process_time() - c0
    peak_kb = _hwm_kb()
    cube.close()
    return dict(mode=mode, seconds=seconds, cpu_seconds=cpu_seconds, bytes=nbytes,
                start_kb=start_kb, peak_kb=peak_kb)


def run_child(mode: str, hdr: Path, rows: int, cold: bool) -> dict:
    proc = subprocess.run([sys.executable, __file__, "--child", mode, str(hdr), str(rows),
                           str(int(cold))],
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"child {mode} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("lines", nargs="?", type=int, default=4000, help="swath lines N (default 4000)")
    ap.add_argument("--rows", type=int, default=64, help="rows per chunk (default 64, the pipeline's)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--cold", action="store_true",
                    help="evict the file from the page cache before each pass (disk reads)")
    ap.add_argument("--dir", default=None, help="folder for the temporary cube (default: system temp)")
    ap.add_argument("--child", nargs=4, metavar=("MODE", "HDR", "ROWS", "COLD"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        mode, hdr, rows, cold = args.child
        print(json.dumps(child(mode, hdr, int(rows), cold == "1")))
        return

    from spectral_brdf.core.io.envi import write_envi

    with tempfile.TemporaryDirectory(prefix="bench_read_", dir=args.dir) as tmp:
        hdr = Path(tmp) / "swath.hdr"
        t0 = time.perf_counter()
        write_envi(hdr, swath(args.lines), interleave="bil", dtype=np.uint16, lines=args.lines,
                   reflectance_scale_factor=10000.0, data_ignore_value=IGNORE)
        data = hdr.with_suffix(".img")
        size = data.stat().st_size
        fd = os.open(data, os.O_RDONLY)
        os.fsync(fd)  # clean pages, so that --cold can evict them
        os.close(fd)
        print(f"cube 640 x {args.lines} x 200 uint16 BIL, {size / 1e6:.0f} MB, written in "
              f"{time.perf_counter() - t0:.1f} s; {args.rows} rows per chunk "
              f"({args.rows * SAMPLES * BANDS * 2 / 1e6:.1f} MB raw, "
              f"{args.rows * SAMPLES * BANDS * 4 / 1e6:.1f} MB float32); "
              f"median of {args.repeat}, {'cold (disk)' if args.cold else 'warm (page cache)'}")
        results = {m: [] for m in MODES}
        for _ in range(args.repeat):
            for m in MODES:
                results[m].append(run_child(m, hdr, args.rows, args.cold))
    base = statistics.median(r["seconds"] for r in results["raw"])
    print(f"{'pass':<10} {'MB/s':>7} {'x raw':>6} {'CPU MB/s':>9} {'peak RSS MiB':>13} "
          f"{'growth MiB':>11}")
    for m in MODES:
        t = statistics.median(r["seconds"] for r in results[m])
        cpu = statistics.median(r["cpu_seconds"] for r in results[m])
        peak = max(r["peak_kb"] for r in results[m]) / 1024
        growth = max(r["peak_kb"] - r["start_kb"] for r in results[m]) / 1024
        print(f"{m:<10} {size / 1e6 / t:7.0f} {t / base:6.2f} {size / 1e6 / cpu:9.0f} "
              f"{peak:13.0f} {growth:11.0f}")


if __name__ == "__main__":
    main()
