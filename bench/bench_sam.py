# SPDX-License-Identifier: GPL-3.0-or-later
"""Benchmark of SAM classification (core/sam.py) against its own baselines, in one run.

A synthetic push-broom swath of 640 samples x N lines x 200 bands (440-900 nm), uint16 BIL,
reflectance x 10000 with a data ignore value, is written to a temporary folder with
``core.io.envi.write_envi`` and opened with ``core.io.cube.open_cube``. Seven reference
spectra; pixels are noisy, brightness-scaled, partly mixed versions of them (best angles
about 0.01-0.3 rad), 1 % are no-data. Three passes read the same file the same way
(``iter_row_chunks`` with the same rows per chunk):

(a) read:     read + convert to float32 only (the floor any streamed classifier pays);
(b) spectral: Spectral Python ``spectral_angles`` + argmin + per-material threshold;
(c) ours:     ``classify``.

Each pass runs ``--repeat`` times, interleaved, after one warm-up read (page cache); the
median time is reported (and the minimum). Both sides run under the same BLAS settings;
nothing here changes them. No assertion on time: this prints figures and ratios.

    .venv/bin/python bench/bench_sam.py --lines 1024 --repeat 5
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import spectral

from spectral_brdf.core.io.cube import open_cube
from spectral_brdf.core.io.envi import write_envi
from spectral_brdf.core.sam import classify, default_rows_per_chunk, spectral_angles

SAMPLES, BANDS, MATERIALS = 640, 200, 7
IGNORE = 65535


def reference_spectra(rng: np.random.Generator, wl_nm: np.ndarray) -> np.ndarray:
    """Seven smooth, positive, distinct spectra (0.03-0.6): a base, a slope, bumps and edges."""
    x = (wl_nm - wl_nm[0]) / (wl_nm[-1] - wl_nm[0])
    out = []
    for _ in range(MATERIALS):
        s = rng.uniform(0.05, 0.3) + rng.uniform(-0.1, 0.1) * x
        for _ in range(3):
            s += rng.uniform(-0.1, 0.2) * np.exp(-0.5 * ((x - rng.uniform(0, 1)) / rng.uniform(0.05, 0.3)) ** 2)
        s += rng.uniform(0, 0.3) / (1 + np.exp(-(x - rng.uniform(0.3, 0.8)) / 0.03))  # an edge
        out.append(np.clip(s, 0.03, 0.6))
    return np.array(out)


def swath_chunks(refs: np.ndarray, lines: int, seed: int, rows: int = 32):
    """Raw uint16 blocks (rows, 640, 200) of the synthetic swath."""
    rng = np.random.default_rng(seed)
    for row0 in range(0, lines, rows):
        n = min(rows, lines - row0)
        shape = (n, SAMPLES)
        # material patches along the track and across it
        label = ((np.arange(row0, row0 + n)[:, None] // 16 + np.arange(SAMPLES)[None, :] // 48)
                 % MATERIALS)
        other = rng.integers(0, MATERIALS, shape)
        frac = np.where(rng.random(shape) < 0.3, rng.uniform(0.0, 0.4, shape), 0.0)
        refl = (1 - frac)[..., None] * refs[label] + frac[..., None] * refs[other]
        refl *= rng.uniform(0.4, 1.2, shape)[..., None]  # slope / illumination
        refl *= 1 + rng.normal(0, 0.015, refl.shape)  # sensor noise
        raw = np.clip(np.rint(refl * 10000), 0, IGNORE - 1).astype(np.uint16)
        raw[rng.random(shape) < 0.01] = IGNORE
        yield raw


def read_pass(cube, rows_per_chunk):
    for _, block in cube.iter_row_chunks(rows_per_chunk):
        pass
    return None


def spectral_pass(cube, refs, thresholds_rad, rows_per_chunk):
    labels = np.zeros((cube.lines, cube.samples), dtype=np.uint8)
    with np.errstate(invalid="ignore", divide="ignore"):  # its no-data pixels give NaN
        for row0, block in cube.iter_row_chunks(rows_per_chunk):
            angles = spectral.spectral_angles(block, refs)
            nearest = np.argmin(angles, axis=2)
            best = np.take_along_axis(angles, nearest[..., None], axis=2)[..., 0]
            labels[row0:row0 + block.shape[0]] = np.where(best <= thresholds_rad[nearest],
                                                          nearest + 1, 0)
    return labels


def blas_description() -> str:
    try:
        from threadpoolctl import threadpool_info

        libs = [f"{i.get('internal_api')} {i.get('version')} {i.get('architecture')} "
                f"threads={i.get('num_threads')}" for i in threadpool_info()
                if i.get("user_api") == "blas"]
        if libs:
            return "; ".join(libs)
    except ImportError:
        pass
    try:
        blas = np.__config__.CONFIG["Build Dependencies"]["blas"]
        text = f"{blas.get('name')} {blas.get('version', '')}".strip()
    except (AttributeError, KeyError, TypeError):
        text = "unknown"
    return (f"{text} (OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE', 'unset')}, "
            f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}, "
            f"{os.cpu_count()} CPUs)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lines", type=int, default=1024, help="swath lines (default 1024)")
    parser.add_argument("--repeat", type=int, default=5, help="timed runs per pass (default 5)")
    parser.add_argument("--rows-per-chunk", type=int, default=None,
                        help="rows per read for all passes (default: classify's own, ~4 MiB)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    rng = np.random.default_rng(args.seed)
    wl_nm = np.linspace(440.0, 900.0, BANDS)
    refs = reference_spectra(rng, wl_nm)
    thresholds_rad = np.linspace(0.08, 0.20, MATERIALS)
    rows = args.rows_per_chunk or default_rows_per_chunk(SAMPLES, BANDS)
    n_px = args.lines * SAMPLES

    with tempfile.TemporaryDirectory(prefix="bench_sam_") as tmp:
        hdr = write_envi(Path(tmp) / "swath.hdr", swath_chunks(refs, args.lines, args.seed),
                         interleave="bil", dtype=np.uint16, reflectance_scale_factor=10000.0,
                         data_ignore_value=IGNORE, wavelengths_nm=wl_nm)
        cube = open_cube(hdr)
        size_mb = cube.raw.nbytes / 1e6
        print(f"swath: {cube.samples} x {cube.lines} lines x {cube.bands} bands uint16 "
              f"{cube.interleave.upper()} ({size_mb:.0f} MB), {MATERIALS} references, "
              f"{rows} rows per chunk")
        print(f"BLAS: {blas_description()}")

        read_pass(cube, rows)  # warm the page cache
        ours = classify(cube, refs, thresholds_rad, rows_per_chunk=rows)
        theirs = spectral_pass(cube, refs, thresholds_rad, rows)
        agree = float(np.mean(ours.labels == theirs))
        rows_d, cols_d = np.nonzero(ours.labels != theirs)
        margin = 0.0
        if rows_d.size:  # how close the disagreeing pixels are to a decision boundary: to
            # their threshold or to a tie between two materials (float64 angles)
            ang = np.sort(spectral_angles(cube.read_pixels(rows_d, cols_d), refs), axis=1)
            nearest = np.argmin(spectral_angles(cube.read_pixels(rows_d, cols_d), refs), axis=1)
            to_threshold = np.abs(ang[:, 0] - thresholds_rad[nearest])
            margin = float(np.max(np.minimum(to_threshold, ang[:, 1] - ang[:, 0])))
        finite = ours.best_angle_rad[np.isfinite(ours.best_angle_rad)]
        print(f"labels agree with Spectral Python on {100 * agree:.4f} % of pixels (the "
              f"{rows_d.size} others are within {margin:.1e} rad of a threshold or a tie); "
              f"{ours.n_masked} masked; best angle median {np.median(finite):.3f} rad, "
              f"{100 * np.mean(finite < 0.005):.2f} % below 0.005 rad (chord path)")

        passes = {
            "read": lambda: read_pass(cube, rows),
            "spectral": lambda: spectral_pass(cube, refs, thresholds_rad, rows),
            "ours": lambda: classify(cube, refs, thresholds_rad, rows_per_chunk=rows),
        }
        times = {name: [] for name in passes}
        for rep in range(args.repeat):
            order = list(passes)[rep % 3:] + list(passes)[:rep % 3]  # rotate the order
            for name in order:
                t0 = time.perf_counter()
                passes[name]()
                times[name].append(time.perf_counter() - t0)
        cube.close()

    med = {k: statistics.median(v) for k, v in times.items()}
    for name in passes:
        print(f"{name:>9}: median {med[name]:7.3f} s  min {min(times[name]):7.3f} s  "
              f"{n_px / med[name] / 1e6:7.2f} Mpx/s")
    print(f"speed-up ours vs spectral: {med['spectral'] / med['ours']:.2f}x (goal >= 3.5x)")
    print(f"ours / read pass: {med['ours'] / med['read']:.2f}x (goal <= 2.5x)")
    compute_s = (med['spectral'] - med['read']) / max(med['ours'] - med['read'], 1e-9)
    print(f"beyond the common read: spectral {med['spectral'] - med['read']:.3f} s, ours "
          f"{med['ours'] - med['read']:.3f} s ({compute_s:.1f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
