# SPDX-License-Identifier: GPL-3.0-or-later
"""Write the synthetic ground-truth survey (``spectral-brdf demo``).

``generate_survey(outdir, config)`` writes, into ``outdir``::

    survey.toml                  the survey (docs/SURVEY.md), with a [truth] section
    speclib.hdr / speclib.sli    ENVI spectral library of the eight reference spectra (1 nm)
    swath-1.hdr / .bil           ENVI BIL uint16 reflectance x 10000, north-up map info
    swath-2.hdr / .bil
    cloud.laz, cloud.ply         the photogrammetric point cloud (same points)
    truth/truth.json             models and parameters per material, scene layout, counts
    truth/swath-K_labels.hdr     uint8 material ids (ENVI classification), swath grid
    truth/swath-K_normals.hdr    float32 n_east, n_north, n_up
    truth/swath-K_geometry.hdr   float32 height_m, cos_theta_i, theta_i_deg, theta_o_deg,
                                 phi_o_deg, sunlit

Swaths and truth rasters are streamed row chunk by row chunk (memory does not grow with the
swath length); every file is written atomically and survey.toml last.
"""

from __future__ import annotations

import dataclasses
import json
import queue
import threading
import time
from pathlib import Path

import numpy as np
import tomli_w

from ..errors import InputError
from ..io.cube import atomic_output
from ..io.envi import write_envi
from ..io.pointcloud import PointCloud, write_las, write_ply
from ..io.spectra import SpectralLibrary, write_envi_library
from .config import SurveyConfig
from .render import GEOMETRY_BANDS, Renderer
from .scene import describe_scene

GENERATOR_VERSION = 1
_END = object()


def _map_info_kwargs(config: SurveyConfig) -> dict:
    return dict(projection="UTM", zone=int(config.utm_zone), hemisphere="North", datum="WGS-84")


def _tee(producer, consumers: dict):
    """Feed each item of ``producer`` to several streaming writers running in threads.

    ``consumers`` maps a name to ``(select, write)``: ``write(iterable)`` is called once in
    its own thread with an iterable of ``select(item)``. The first error (the producer's
    before any writer's) is re-raised after every thread has finished.
    """
    queues = {k: queue.Queue(maxsize=2) for k in consumers}
    errors: list[BaseException] = []

    def run(key, write):
        ended = False

        def items():
            nonlocal ended
            while True:
                item = queues[key].get()
                if item is _END:
                    ended = True
                    return
                yield item
        try:
            write(items())
        except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
            errors.append(exc)
        finally:
            while not ended:  # drain so that the producer never blocks on a dead writer
                ended = queues[key].get() is _END

    threads = [threading.Thread(target=run, args=(k, w), daemon=True)
               for k, (_, w) in consumers.items()]
    for t in threads:
        t.start()
    try:
        for item in producer:
            if errors:
                break
            for k, (select, _) in consumers.items():
                queues[k].put(select(item))
    finally:
        for q in queues.values():
            q.put(_END)
        for t in threads:
            t.join()
    if errors:
        raise errors[0]


def _write_swath(renderer: Renderer, swath, outdir: Path, truth_dir: Path, counts: dict) -> dict:
    cfg = renderer.config
    transform = swath.transform
    mi = _map_info_kwargs(cfg)
    names = [m.name for m in renderer.materials]
    colours = [m.display_color for m in renderer.materials]
    label_extra = {"file type": "ENVI Classification", "classes": len(names) + 1,
                   "class names": ["Unclassified", *names],
                   "class lookup": [0, 0, 0] + [int(round(255 * c)) for rgb in colours for c in rgb]}
    paths = {
        "swath": outdir / f"{swath.name}.hdr",
        "labels": truth_dir / f"{swath.name}_labels.hdr",
        "normals": truth_dir / f"{swath.name}_normals.hdr",
        "geometry": truth_dir / f"{swath.name}_geometry.hdr",
    }
    lab_count = np.zeros(len(names) + 1, dtype=np.int64)
    lit_count = np.zeros(len(names) + 1, dtype=np.int64)

    def produce():
        for chunk in renderer.chunks(swath):
            lab = chunk.labels[..., 0]
            lab_count[:] += np.bincount(lab.ravel(), minlength=lab_count.size)
            lit = chunk.geometry[..., 5] > 0.5
            lit_count[:] += np.bincount(lab[lit].ravel(), minlength=lit_count.size)
            yield chunk

    common = dict(transform=transform, map_info_kwargs=mi, lines=swath.rows)
    consumers = {
        "swath": (lambda c: c.dn, lambda it: write_envi(
            paths["swath"], it, interleave="bil", dtype=np.uint16, data_suffix=".bil",
            wavelengths_nm=cfg.wavelengths_nm, fwhm_nm=cfg.fwhm_array_nm,
            reflectance_scale_factor=10000.0,
            description=f"synthetic push-broom swath {swath.name} (spectral_brdf demo, "
                        f"{cfg.size}, seed {cfg.seed}, noise {'on' if cfg.noise else 'off'}); "
                        f"flown {swath.heading}", **common)),
        "labels": (lambda c: c.labels, lambda it: write_envi(
            paths["labels"], it, interleave="bsq", dtype=np.uint8, band_names=["label"],
            description=f"true material labels of {swath.name} (0 = none)",
            extra_fields=label_extra, **common)),
        "normals": (lambda c: c.normals, lambda it: write_envi(
            paths["normals"], it, interleave="bil", dtype=np.float32,
            band_names=["n_east", "n_north", "n_up"],
            description=f"true surface normals of {swath.name}", **common)),
        "geometry": (lambda c: c.geometry, lambda it: write_envi(
            paths["geometry"], it, interleave="bil", dtype=np.float32,
            band_names=list(GEOMETRY_BANDS),
            description=f"true geometry of {swath.name}: DESIGN.md local frame", **common)),
    }
    _tee(produce(), consumers)
    counts[swath.name] = {"pixels": {m.name: int(lab_count[m.label]) for m in renderer.materials},
                          "sunlit": {m.name: int(lit_count[m.label]) for m in renderer.materials},
                          "none": int(lab_count[0])}
    return paths


def sample_point_cloud(renderer: Renderer) -> PointCloud:
    """Points on the surface on a jittered grid of ``point_spacing_m`` over both swaths,
    with Gaussian position noise (unless noise is off), sRGB colour from the material's
    spectrum shaded by the sun (no cast shadows), and ASPRS classes."""
    cfg = renderer.config
    scene = renderer.scene
    sp = float(cfg.point_spacing_m)
    nx = int(round(cfg.scene_width_m / sp))
    ny = int(round(cfg.length_m / sp))
    colours = np.zeros((len(renderer.materials) + 1, 3))
    classes = np.ones(len(renderer.materials) + 1, dtype=np.uint8)
    for m in renderer.materials:
        srgb = np.asarray(m.display_color)
        colours[m.label] = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
        classes[m.label] = m.asprs_class
    origin = np.array([cfg.origin_e_m, cfg.origin_n_m, cfg.ground_z_m])
    xyz, rgb, cls = [], [], []
    rows_per_strip = max(1, 2_000_000 // max(nx, 1))
    for k, j0 in enumerate(range(0, ny, rows_per_strip)):
        j1 = min(ny, j0 + rows_per_strip)
        rng = np.random.default_rng([int(cfg.seed), 0xC10D, k])
        ii, jj = np.meshgrid(np.arange(nx), np.arange(j0, j1))
        x = cfg.origin_e_m + (ii.ravel() + rng.uniform(0.0, 1.0, ii.size)) * sp
        y = cfg.origin_n_m + (jj.ravel() + rng.uniform(0.0, 1.0, ii.size)) * sp
        surf = scene.surface(x, y)
        p = np.stack([x, y, surf.z], axis=-1)
        if cfg.noise:
            p[:, :2] += rng.normal(0.0, cfg.point_noise_xy_m, (p.shape[0], 2))
            p[:, 2] += rng.normal(0.0, cfg.point_noise_z_m, p.shape[0])
        shade = 0.3 + 0.7 * np.clip(surf.normal @ renderer.sun, 0.0, None) / renderer.cos_sun_zenith
        lin = np.clip(colours[surf.label] * shade[:, None], 0.0, 1.0)
        srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)
        xyz.append(p - origin)
        rgb.append(srgb.astype(np.float32))
        cls.append(classes[surf.label])
    return PointCloud(xyz=np.concatenate(xyz), origin=origin, rgb=np.concatenate(rgb),
                      classification=np.concatenate(cls))


def _write_text(path: Path, text: str) -> None:
    with atomic_output(path) as (tmp,):
        tmp.write_text(text, encoding="utf-8")


def survey_document(renderer: Renderer, swath_paths: dict) -> dict:
    """The survey.toml content (docs/SURVEY.md) as a dict."""
    cfg = renderer.config
    swaths = []
    for s in renderer.swaths:
        swaths.append({
            "name": s.name, "path": swath_paths[s.name]["swath"].name, "quantity": "reflectance",
            "sensor": {"line_start": [float(v) for v in s.line_start],
                       "line_end": [float(v) for v in s.line_end],
                       "altitude_m": float(s.altitude_m)}})
    materials = [{"name": m.name, "threshold_rad": float(m.spec.threshold_rad),
                  "reference": {"library": "speclib.sli", "spectrum": m.spec.library_name},
                  "display_color": [float(c) for c in m.display_color]}
                 for m in renderer.materials]
    return {
        "survey": {"name": f"synthetic campus ({cfg.size}, seed {cfg.seed}"
                           f"{'' if cfg.noise else ', no noise'})", "crs": cfg.crs},
        "point_cloud": {"path": "cloud.laz"},
        "flight": [{"name": "morning",
                    "sun": {"elevation_deg": float(cfg.sun_elevation_deg),
                            "azimuth_deg": float(cfg.sun_azimuth_deg)},
                    "swath": swaths}],
        "material": materials,
        "brdf": {"band_range_nm": [float(v) for v in cfg.band_range_nm],
                 "theta_i_edges_deg": [0.0, 20.0, 40.0, 60.0, 80.0],
                 "theta_o_bins": 16, "phi_o_bins": 16, "bad_bands": [], "knn": 30,
                 "report_band_nm": 661.0, "min_cell_samples": 10},
        # The demo's sky lights shadowed pixels only (render.py): sunlit pixels hold no sky
        # term to remove, so the survey says so.
        "radiometry": {"sky": "none"},
        "truth": {"path": "truth/truth.json"},
    }


def truth_document(renderer: Renderer, swath_paths: dict, counts: dict) -> dict:
    """The truth.json content (docs/SURVEY.md, plus the keys 'Written by the generator')."""
    cfg = renderer.config
    config = {k: (list(v) if isinstance(v, tuple) else v)
              for k, v in dataclasses.asdict(cfg).items()}
    return {
        "generator": {"version": GENERATOR_VERSION, "seed": cfg.seed, "size": cfg.size,
                      "noise": cfg.noise, "config": config},
        "wavelengths_nm": cfg.wavelengths_nm.tolist(),
        "fwhm_nm": cfg.fwhm_array_nm.tolist(),
        "sun": {"elevation_deg": cfg.sun_elevation_deg, "azimuth_deg": cfg.sun_azimuth_deg,
                "vector": renderer.sun.tolist()},
        "sky": {"model": "isotropic; horizontal irradiance fraction k = "
                         f"{cfg.sky_fraction_550} (wavelength/550)^-{cfg.sky_angstrom}; "
                         "a facet sees (1 + n_up)/2 of it",
                "fraction": renderer.sky.tolist()},
        "reflectance": "sunlit: pi f (w_i.n) / cos(theta_sun); shadowed: "
                       "k (1 + n_up)/2 rho_hd(theta_o)",
        "materials": [{"label": m.label, "name": m.name, "model": m.model.to_dict(),
                       "reference": {"library": "../speclib.sli", "spectrum": m.spec.library_name,
                                     "source": m.spec.source, "csv": m.spec.csv},
                       "threshold_rad": m.spec.threshold_rad,
                       "display_color": list(m.display_color),
                       "pixels": {s: counts[s]["pixels"][m.name] for s in counts},
                       "sunlit_pixels": {s: counts[s]["sunlit"][m.name] for s in counts}}
                      for m in renderer.materials],
        "swaths": [{"name": s.name,
                    "labels": swath_paths[s.name]["labels"].name,
                    "normals": swath_paths[s.name]["normals"].name,
                    "geometry": swath_paths[s.name]["geometry"].name,
                    "geometry_bands": list(GEOMETRY_BANDS),
                    "heading": s.heading, "line_start": list(s.line_start),
                    "line_end": list(s.line_end), "altitude_m": s.altitude_m,
                    "transform_gdal": list(s.transform.to_gdal()),
                    "pixels_without_material": counts[s.name]["none"]}
                   for s in renderer.swaths],
        "scene": describe_scene(renderer.scene),
    }


def generate_survey(outdir, config: SurveyConfig | None = None, progress=None) -> dict:
    """Write the synthetic survey into ``outdir`` (created if missing).

    Parameters
    ----------
    outdir : path-like
    config : SurveyConfig, optional
        Default: ``SurveyConfig.preset("demo")``.
    progress : callable(str), optional
        Called with a short message before each step.

    Returns
    -------
    dict
        Name -> Path of everything written: ``survey``, ``speclib``, ``cloud_laz``,
        ``cloud_ply``, ``truth``, and per swath ``<swath>``, ``<swath>_labels``,
        ``<swath>_normals``, ``<swath>_geometry`` (ENVI headers).

    Raises
    ------
    InputError
        If ``outdir`` is an existing file or cannot be written.
    """
    config = config or SurveyConfig.preset("demo")
    say = progress or (lambda msg: None)
    outdir = Path(outdir)
    if outdir.exists() and not outdir.is_dir():
        raise InputError(outdir, "is a file, not a folder for the demo survey")
    truth_dir = outdir / "truth"
    try:
        truth_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(outdir, f"cannot create the folder: {exc.strerror or exc}") from None

    say("building the scene and materials")
    renderer = Renderer(config)
    paths: dict[str, Path] = {}

    lib = SpectralLibrary(names=tuple(m.spec.library_name for m in renderer.materials),
                          wavelengths_nm=renderer.materials[0].reference_nm,
                          reflectance=np.array([m.reference for m in renderer.materials]))
    paths["speclib"] = write_envi_library(outdir / "speclib.sli", lib)

    counts: dict = {}
    swath_paths = {}
    for swath in renderer.swaths:
        say(f"rendering {swath.name} ({swath.rows} x {swath.cols} px, {config.bands} bands)")
        sp = _write_swath(renderer, swath, outdir, truth_dir, counts)
        swath_paths[swath.name] = sp
        paths[swath.name] = sp["swath"]
        for key in ("labels", "normals", "geometry"):
            paths[f"{swath.name}_{key}"] = sp[key]

    say("sampling the point cloud")
    cloud = sample_point_cloud(renderer)
    paths["cloud_laz"] = write_las(outdir / "cloud.laz", cloud)
    paths["cloud_ply"] = write_ply(outdir / "cloud.ply", cloud)

    truth = truth_document(renderer, swath_paths, counts)
    paths["truth"] = truth_dir / "truth.json"
    _write_text(paths["truth"], json.dumps(truth, indent=1) + "\n")

    survey = survey_document(renderer, swath_paths)
    paths["survey"] = outdir / "survey.toml"
    header = ("# Synthetic ground-truth survey written by spectral_brdf (core.synthetic).\n"
              "# Format: docs/SURVEY.md. Truth: truth/truth.json.\n")
    _write_text(paths["survey"], header + tomli_w.dumps(survey))
    return paths


def run_demo(outdir, size: str = "demo", seed: int = 0, noise: bool = True,
             run_pipeline: bool = True) -> int:
    """``spectral-brdf demo``: write the survey, print what was written, optionally run it.

    Returns the exit status (the pipeline's when it runs).
    """
    config = SurveyConfig.preset(size, seed=seed, noise=noise)
    t0 = time.perf_counter()
    paths = generate_survey(outdir, config, progress=lambda m: print(f"  {m} ..."))
    elapsed = time.perf_counter() - t0
    outdir = Path(outdir)
    print(f"Synthetic survey ({size}, seed {seed}, noise {'on' if noise else 'off'}) written to "
          f"{outdir} in {elapsed:.1f} s:")
    for key, p in paths.items():
        files = [p] + ([p.with_suffix(s) for s in (".bil", ".img", ".sli") if
                        p.suffix == ".hdr" and p.with_suffix(s).exists()])
        size_b = sum(f.stat().st_size for f in files if f.exists())
        print(f"  {key:18s} {p.relative_to(outdir)}  ({size_b / 1e6:.1f} MB)")
    truth = json.loads(paths["truth"].read_text(encoding="utf-8"))
    print("  pixels per material (all swaths):")
    for m in truth["materials"]:
        print(f"    {m['label']} {m['name']:18s} {sum(m['pixels'].values()):>10,d}")
    if not run_pipeline:
        return 0
    from ..pipeline import run_survey_cli

    return int(run_survey_cli(paths["survey"], outdir / "results", overwrite=True) or 0)
