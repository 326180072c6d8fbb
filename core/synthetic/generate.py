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

    truth/swath-K_skyview.hdr    float32 sky-view factor (physical sky only)

The realistic variant (``SurveyConfig.preset(size, realistic=True)``, ``demo --realistic``)
writes instead two flights at two times (suns from ``time_utc`` and the site), swath-1 as
int16 BIP radiance in uW cm-2 sr-1 nm-1 (``data gain values``) on a trajectory CSV with the
flight's irradiance CSV, swath-2 as int16 BIP reflectance x 10000; both with wavelengths in
micrometres, ``fwhm``, a ``bbl`` whose bad bands hold garbage and ``data ignore value``
pixels; a cloud with rectangular holes; the physical sky (docs/SYNTHETIC.md).

Swaths and truth rasters are streamed row chunk by row chunk (memory does not grow with the
swath length); every file is written atomically and survey.toml last.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import queue
import threading
import time
from pathlib import Path

import numpy as np
import tomli_w

from ..errors import InputError
from ..io.atomic import atomic_output
from ..io.envi import write_envi
from ..io.pointcloud import PointCloud, write_las, write_ply
from ..io.spectra import SpectralLibrary, write_envi_library
from .config import SurveyConfig
from .materials import METAL, TURF
from .render import GEOMETRY_BANDS, Renderer, swath_specs
from .scene import describe_scene
from .sky import no_sky

GENERATOR_VERSION = 2
IGNORE_VALUE = -9999
RADIANCE_GAIN = 0.002          # uW cm-2 sr-1 nm-1 per DN of the realistic radiance swath
RADIANCE_UNIT = "uW cm-2 sr-1 nm-1"
# SAM thresholds of the realistic variant that differ from the plain demo's: under the physical
# sky the zinc roof, whose light off the specular lobe is mostly reflected sky, lies 0.09-0.13
# rad from its library spectrum in the morning flight (its nearest other material, ceramic
# tile, is 0.22 rad away).
REALISTIC_THRESHOLDS_RAD = {METAL: 0.14}


def threshold_rad(config: SurveyConfig, material) -> float:
    """The SAM threshold a material gets in the survey of ``config``."""
    if config.realistic:
        return float(REALISTIC_THRESHOLDS_RAD.get(material.label, material.spec.threshold_rad))
    return float(material.spec.threshold_rad)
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


def _write_swath(renderer: Renderer, swath, outdir: Path, truth_dir: Path, counts: dict,
                 product: "Product | None" = None) -> dict:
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
    with_sky_view = renderer.sky_model.uses_sky_view
    if with_sky_view:
        paths["skyview"] = truth_dir / f"{swath.name}_skyview.hdr"
    lab_count = np.zeros(len(names) + 1, dtype=np.int64)
    lit_count = np.zeros(len(names) + 1, dtype=np.int64)
    ignored = [0]

    def produce():
        for k, chunk in enumerate(renderer.chunks(swath)):
            lab = chunk.labels[..., 0]
            lab_count[:] += np.bincount(lab.ravel(), minlength=lab_count.size)
            lit = chunk.geometry[..., 5] > 0.5
            lit_count[:] += np.bincount(lab[lit].ravel(), minlength=lit_count.size)
            if product is not None:
                data, n_ign = product.encode(chunk, k)
                ignored[0] += n_ign
                chunk = dataclasses.replace(chunk, dn=data)
            yield chunk

    common = dict(transform=transform, map_info_kwargs=mi, lines=swath.rows)
    if product is None:
        swath_writer = lambda it: write_envi(  # noqa: E731
            paths["swath"], it, interleave="bil", dtype=np.uint16, data_suffix=".bil",
            wavelengths_nm=cfg.wavelengths_nm, fwhm_nm=cfg.fwhm_array_nm,
            reflectance_scale_factor=10000.0,
            description=f"synthetic push-broom swath {swath.name} (spectral_brdf demo, "
                        f"{cfg.size}, seed {cfg.seed}, noise {'on' if cfg.noise else 'off'}); "
                        f"flown {swath.heading}", **common)
    else:
        swath_writer = lambda it: product.write(paths["swath"], it, common)  # noqa: E731
    consumers = {
        "swath": (lambda c: c.dn, swath_writer),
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
    if with_sky_view:
        consumers["skyview"] = (lambda c: c.skyview, lambda it: write_envi(
            paths["skyview"], it, interleave="bsq", dtype=np.float32, band_names=["sky_view"],
            description=f"true sky-view factor of {swath.name}: (1/pi) integral of "
                        "max(0, n.w) over the visible sky", **common))
    _tee(produce(), consumers)
    counts[swath.name] = {"pixels": {m.name: int(lab_count[m.label]) for m in renderer.materials},
                          "sunlit": {m.name: int(lit_count[m.label]) for m in renderer.materials},
                          "none": int(lab_count[0]), "ignored": int(ignored[0])}
    return paths


# ---------------------------------------------------------------------------------------------
# The realistic variant: how each swath is written, flights, trajectory, holes


def bad_band_mask(wavelengths_nm: np.ndarray) -> np.ndarray:
    """Bands the realistic headers mark bad (``bbl`` 0): the O2-A absorption (757-772 nm) and
    the last three bands (detector edge)."""
    wl = np.asarray(wavelengths_nm)
    bad = (wl >= 757.0) & (wl <= 772.0)
    bad[-3:] = True
    return bad


@dataclasses.dataclass(frozen=True, eq=False)
class Product:
    """How one swath of the realistic variant is written (ENVI int16 BIP)."""

    quantity: str                  # "reflectance" or "radiance"
    swath_index: int
    seed: int
    bad: np.ndarray                # (B,) bool
    total_irradiance: np.ndarray | None = None   # (B,) W m-2 nm-1, radiance only
    dead_columns: tuple[int, ...] = ()           # ignored in every row (a stripe)
    dropout_fraction: float = 0.0                # ignored pixels at random
    keep_clear: tuple[int, int, int] | None = None   # (row, col, radius): no dropouts there
    description: str = ""
    wavelengths_um: tuple = ()
    fwhm_um: tuple = ()

    def encode(self, chunk, chunk_index: int):
        """int16 DN (rows, samples, B) of a chunk's noisy reflectance; returns (dn, ignored)."""
        if self.quantity == "radiance":
            # L = R E_tot / pi in W m-2 sr-1 nm-1; x 100 in uW cm-2 sr-1 nm-1
            factor = (self.total_irradiance / np.pi * 100.0 / RADIANCE_GAIN).astype(np.float32)
        else:
            factor = np.full(self.bad.size, 10000.0, dtype=np.float32)
        value = np.multiply(chunk.dn, factor[None, None, :], dtype=np.float32)
        value += np.float32(0.5)
        np.floor(value, out=value)
        np.clip(value, -32768, 32767, out=value)
        dn = value.astype(np.int16)
        rng = np.random.default_rng([self.seed, 0xBAD, self.swath_index, chunk_index])
        rows, cols, _ = dn.shape
        nb = int(self.bad.sum())
        garbage = rng.integers(-32768, 32768, size=(rows, cols, nb)).astype(np.int16)
        garbage[:, ::7, :] = 32767                      # saturated
        garbage[garbage == IGNORE_VALUE] = -32000
        dn[:, :, self.bad] = garbage
        ignore = np.zeros((rows, cols), dtype=bool)
        if self.dead_columns:
            ignore[:, list(self.dead_columns)] = True
        if self.dropout_fraction > 0.0:
            ignore |= rng.random((rows, cols)) < self.dropout_fraction
        if self.keep_clear is not None:
            r0, c0, rad = self.keep_clear
            rr = np.arange(chunk.row0, chunk.row0 + rows)[:, None]
            cc = np.arange(cols)[None, :]
            ignore &= ~((np.abs(rr - r0) <= rad + 1) & (np.abs(cc - c0) <= rad + 1))
        dn[ignore] = IGNORE_VALUE
        return dn, int(ignore.sum())

    def write(self, path, blocks, common: dict) -> Path:
        extra = {"wavelength units": "Micrometers", "wavelength": list(self.wavelengths_um),
                 "fwhm": list(self.fwhm_um)}
        kwargs = {}
        if self.quantity == "radiance":
            extra["data gain values"] = [RADIANCE_GAIN] * self.bad.size
        else:
            kwargs["reflectance_scale_factor"] = 10000.0
        return write_envi(path, blocks, interleave="bip", dtype=np.int16, data_suffix=".bip",
                          bad_bands=self.bad, data_ignore_value=float(IGNORE_VALUE),
                          description=self.description, extra_fields=extra, **kwargs, **common)



def realistic_trajectory(config: SurveyConfig, swath) -> np.ndarray:
    """Sensor position (rows, 3) of each row of a swath: the flight line with a gentle
    sideways wave (0.8 m, 25 m period) and height wave (0.5 m, 30 m period), at the row's
    northing (roll-free: the line of sight of a row stays in its row). Rounded to 0.1 mm, as
    written to the CSV."""
    rows = np.arange(swath.rows)
    y = swath.transform.y0 + (rows + 0.5) * swath.transform.dy_row
    t = y - config.origin_n_m
    x = swath.line_start[0] + 0.8 * np.sin(2.0 * np.pi * t / 25.0)
    z = swath.altitude_m + 0.5 * np.sin(2.0 * np.pi * t / 30.0 + 0.7)
    return np.round(np.stack([x, y, z], axis=-1), 4)


def realistic_holes(config: SurveyConfig) -> list[list[float]]:
    """World rectangles [xmin, ymin, xmax, ymax] without cloud points (in the first block):
    5 x 4 m on the flat artificial-turf pitch (both swaths), 4 x 3 m across the road's east
    sidewalk and kerb (swath-1), 5 x 4 m in the park's trees (swath-2)."""
    f = config.scene_width_m / 102.4
    L = config.block_length_m
    e0, n0 = config.origin_e_m, config.origin_n_m
    boxes = [(44.0 * f, 0.35 * L, 49.0 * f, 0.35 * L + 4.0),
             (27.5 * f, 0.65 * L, 31.5 * f, 0.65 * L + 3.0),
             (74.0 * f, 0.15 * L, 79.0 * f, 0.15 * L + 4.0)]
    return [[e0 + a, n0 + b, e0 + c, n0 + d] for a, b, c, d in boxes]


def sun_from_time(time_utc: str, config: SurveyConfig) -> tuple[float, float]:
    """(apparent elevation, compass azimuth) in degrees at the site (pvlib's NREL SPA, at the
    ground height, 1013.25 hPa, 12 C, delta T 69 s)."""
    import pandas as pd
    from pvlib.solarposition import spa_python

    pos = spa_python(pd.DatetimeIndex([pd.Timestamp(time_utc)]), config.site_latitude_deg,
                     config.site_longitude_deg, altitude=config.ground_z_m, pressure=101325.0,
                     temperature=12.0, delta_t=69.0)
    return float(pos["apparent_elevation"].iloc[0]), float(pos["azimuth"].iloc[0])


def _day_of_year(time_utc: str) -> int:
    return _dt.datetime.fromisoformat(time_utc.replace("Z", "+00:00")).timetuple().tm_yday


@dataclasses.dataclass(frozen=True, eq=False)
class FlightPlan:
    name: str
    renderer: Renderer
    time_utc: str | None = None


def _reference_pixel(config: SurveyConfig, renderer: Renderer, swath) -> tuple[int, int]:
    """A pixel of ``swath`` on the turf pitch, 3 x 3 of turf (the realistic variant's
    swath-pixel reference of the artificial grass)."""
    f = config.scene_width_m / 102.4
    x = config.origin_e_m + 55.0 * f
    col = int(np.floor((x - swath.transform.x0) / swath.transform.dx_col))
    for row in range(swath.rows // 2, swath.rows):
        cc, rr = np.meshgrid(np.arange(col - 1, col + 2) + 0.5, np.arange(row - 1, row + 2) + 0.5)
        xs, ys = swath.transform.pixel_to_map(cc, rr)
        if np.all(renderer.scene.surface(xs, ys).label == TURF):
            return row, col
    raise RuntimeError("no turf pixel for the swath reference")  # the layout always has one


def plan_flights(config: SurveyConfig) -> list[FlightPlan]:
    """The flights and their renderers: one flight of both swaths (plain), or the realistic
    variant's two flights, "morning" (swath-1, on a trajectory) and "midday" (swath-2)."""
    if not config.realistic:
        return [FlightPlan("morning", Renderer(config))]
    base = Renderer(config, sky=no_sky(config, 1.0))   # only its scene, materials, swaths
    specs = swath_specs(config)
    s1 = dataclasses.replace(specs[0], flight=0)
    s1 = dataclasses.replace(s1, trajectory=realistic_trajectory(config, s1))
    s2 = dataclasses.replace(specs[1], flight=1)
    out = []
    view = None
    for k, (name, swath) in enumerate((("morning", s1), ("midday", s2))):
        t = config.flight_times_utc[k]
        sun = sun_from_time(t, config)
        r = Renderer(config, sun=sun, scene=base.scene, materials=base.materials,
                     swaths=[swath], sky_view=view, day_of_year=_day_of_year(t))
        view = r.sky_view
        out.append(FlightPlan(name, r, t))
    return out


def _products(config: SurveyConfig, flights: list[FlightPlan], ref_pixel) -> dict:
    if not config.realistic:
        return {}
    wl_um = tuple(round(float(w) / 1000.0, 7) for w in config.wavelengths_nm)
    fwhm_um = tuple(round(float(w) / 1000.0, 7) for w in config.fwhm_array_nm)
    bad = bad_band_mask(config.wavelengths_nm)
    out = {}
    for fp in flights:
        for s in fp.renderer.swaths:
            common = dict(swath_index=s.index, seed=int(config.seed), bad=bad,
                          wavelengths_um=wl_um, fwhm_um=fwhm_um)
            if s.index == 0:
                out[s.name] = Product(
                    "radiance", total_irradiance=fp.renderer.sky_model.total,
                    dead_columns=(int(0.78 * s.cols), int(0.78 * s.cols) + 1),
                    description=f"synthetic radiance swath {s.name} ({RADIANCE_UNIT}, DN x "
                                f"data gain values); flight {fp.name} {fp.time_utc}; on a "
                                "trajectory", **common)
            else:
                out[s.name] = Product(
                    "reflectance", dropout_fraction=0.002, keep_clear=(*ref_pixel, 1),
                    description=f"synthetic reflectance swath {s.name} (x 10000); flight "
                                f"{fp.name} {fp.time_utc}", **common)
    return out


def _write_irradiance_csv(path: Path, sky) -> Path:
    lines = ["wavelength_nm,irradiance_w_m2_nm"]
    lines += [f"{w:.1f},{e:.9g}" for w, e in zip(sky.fine_nm, sky.fine_direct_normal)]
    _write_text(path, "\n".join(lines) + "\n")
    return path


def _write_trajectory_csv(path: Path, trajectory: np.ndarray) -> Path:
    lines = ["row,x,y,z"] + [f"{k},{x:.4f},{y:.4f},{z:.4f}" for k, (x, y, z) in
                             enumerate(trajectory)]
    _write_text(path, "\n".join(lines) + "\n")
    return path


def remove_holes(cloud: PointCloud, holes, margin_m: float = 0.002) -> PointCloud:
    """The cloud without the points inside the world rectangles ``holes`` (grown by
    ``margin_m``, so that LAS's millimetre coordinates cannot round a point into a hole)."""
    world = cloud.xyz + cloud.origin
    keep = np.ones(world.shape[0], dtype=bool)
    m = float(margin_m)
    for x0, y0, x1, y1 in holes:
        keep &= ~((world[:, 0] >= x0 - m) & (world[:, 0] <= x1 + m)
                  & (world[:, 1] >= y0 - m) & (world[:, 1] <= y1 + m))
    return PointCloud(xyz=cloud.xyz[keep], origin=cloud.origin, rgb=cloud.rgb[keep],
                      classification=cloud.classification[keep])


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


def _swath_table(s, swath_paths: dict, extra: dict) -> dict:
    table = {"name": s.name, "path": swath_paths[s.name]["swath"].name}
    table.update(extra.get(s.name, {"quantity": "reflectance"}))
    if s.trajectory is not None:
        table["sensor"] = {"trajectory": extra[s.name + ":trajectory"]}
    else:
        table["sensor"] = {"line_start": [float(v) for v in s.line_start],
                           "line_end": [float(v) for v in s.line_end],
                           "altitude_m": float(s.altitude_m)}
    return table


def survey_document(renderer: Renderer | list, swath_paths: dict, extra: dict | None = None,
                    ref_pixel=None) -> dict:
    """The survey.toml content (docs/SURVEY.md) as a dict.

    ``renderer`` is one Renderer (the plain demo's single flight) or the list of
    :class:`FlightPlan` of the realistic variant; ``extra`` holds per swath name the keys that
    differ from a plain reflectance swath (quantity, radiance_unit, irradiance) and, under
    ``"<name>:trajectory"``, the trajectory CSV name.
    """
    flights = renderer if isinstance(renderer, list) else [FlightPlan("morning", renderer)]
    extra = extra or {}
    first = flights[0].renderer
    cfg = first.config
    flight_tables = []
    for fp in flights:
        r = fp.renderer
        if fp.time_utc is None:
            sun = {"elevation_deg": float(r.sun_elevation_deg),
                   "azimuth_deg": float(r.sun_azimuth_deg)}
        else:
            sun = {"time_utc": fp.time_utc, "latitude_deg": float(cfg.site_latitude_deg),
                   "longitude_deg": float(cfg.site_longitude_deg),
                   "site_elevation_m": float(cfg.ground_z_m)}
        flight_tables.append({"name": fp.name, "sun": sun,
                              "swath": [_swath_table(s, swath_paths, extra)
                                        for s in r.swaths]})
    materials = []
    for m in first.materials:
        ref = {"library": "speclib.sli", "spectrum": m.spec.library_name}
        if ref_pixel is not None and m.label == TURF:
            ref = {"swath": ref_pixel[0], "row": int(ref_pixel[1]), "col": int(ref_pixel[2]),
                   "radius_px": 1}
        materials.append({"name": m.name, "threshold_rad": threshold_rad(cfg, m),
                          "reference": ref,
                          "display_color": [float(c) for c in m.display_color]})
    kind = ", realistic" if cfg.realistic else ""
    doc = {
        "survey": {"name": f"synthetic campus ({cfg.size}, seed {cfg.seed}"
                           f"{'' if cfg.noise else ', no noise'}{kind})", "crs": cfg.crs},
        "point_cloud": {"path": "cloud.laz"},
        "flight": flight_tables,
        "material": materials,
        "brdf": {"band_range_nm": [float(v) for v in cfg.band_range_nm],
                 "theta_i_edges_deg": [0.0, 20.0, 40.0, 60.0, 80.0],
                 "theta_o_bins": 16, "phi_o_bins": 16, "bad_bands": [], "knn": 30,
                 "report_band_nm": 661.0, "min_cell_samples": 10},
        "truth": {"path": "truth/truth.json"},
    }
    if cfg.sky != "physical":
        # The mild sky lights shadowed pixels only (render.py), and "none" none at all: sunlit
        # pixels hold no sky term to remove, so the survey says so. With the physical sky the
        # key is left out: the pipeline's default measures the sky.
        doc["radiometry"] = {"sky": "none"}
    return doc


def truth_document(renderer: Renderer | list, swath_paths: dict, counts: dict,
                   products: dict | None = None, holes=None) -> dict:
    """The truth.json content (docs/SURVEY.md, plus the keys 'Written by the generator')."""
    flights = renderer if isinstance(renderer, list) else [FlightPlan("morning", renderer)]
    products = products or {}
    first = flights[0].renderer
    cfg = first.config
    config = {k: (list(v) if isinstance(v, tuple) else v)
              for k, v in dataclasses.asdict(cfg).items()}

    def sun_dict(r):
        return {"elevation_deg": r.sun_elevation_deg, "azimuth_deg": r.sun_azimuth_deg,
                "vector": r.sun.tolist()}

    def swath_dict(s):
        d = {"name": s.name,
             "labels": swath_paths[s.name]["labels"].name,
             "normals": swath_paths[s.name]["normals"].name,
             "geometry": swath_paths[s.name]["geometry"].name,
             "geometry_bands": list(GEOMETRY_BANDS)}
        if "skyview" in swath_paths[s.name]:
            d["skyview"] = swath_paths[s.name]["skyview"].name
        d.update({"heading": s.heading, "line_start": list(s.line_start),
                  "line_end": list(s.line_end), "altitude_m": s.altitude_m,
                  "transform_gdal": list(s.transform.to_gdal()),
                  "pixels_without_material": counts[s.name]["none"],
                  "flight": flights[s.flight].name if cfg.realistic else flights[0].name})
        prod = products.get(s.name)
        if prod is not None:
            d["product"] = {"quantity": prod.quantity, "dtype": "int16", "interleave": "bip",
                            "wavelength_units": "Micrometers",
                            "radiance_unit": RADIANCE_UNIT if prod.quantity == "radiance"
                            else None,
                            "bad_bands": np.flatnonzero(prod.bad).tolist(),
                            "ignore_value": IGNORE_VALUE,
                            "ignored_pixels": counts[s.name]["ignored"],
                            "dead_columns": list(prod.dead_columns),
                            "dropout_fraction": prod.dropout_fraction}
            d["trajectory"] = s.trajectory is not None
        return d

    all_swaths = [s for fp in flights for s in fp.renderer.swaths]
    first_sky = first.sky_model.to_dict()
    doc = {
        "generator": {"version": GENERATOR_VERSION, "seed": cfg.seed, "size": cfg.size,
                      "noise": cfg.noise, "realistic": cfg.realistic, "config": config},
        "wavelengths_nm": cfg.wavelengths_nm.tolist(),
        "fwhm_nm": cfg.fwhm_array_nm.tolist(),
        "sun": sun_dict(first),
        "sky": first_sky,
        "flights": [{"name": fp.name, "time_utc": fp.time_utc, "sun": sun_dict(fp.renderer),
                     "sky": fp.renderer.sky_model.to_dict(),
                     "swaths": [s.name for s in fp.renderer.swaths]} for fp in flights],
        "reflectance": {"mild": "sunlit: pi f (w_i.n) / cos(theta_sun); shadowed: "
                                "k (1 + n_up)/2 rho_hd(theta_o)",
                        "none": "sunlit: pi f (w_i.n) / cos(theta_sun); shadowed: 0",
                        "physical": "R = pi L / (E_d cos(theta_sun) + E_s), L = f E_d (w_i.n) "
                                    "[sunlit] + rho_hd(theta_o) E_s V / pi; = (1 - s) pi f "
                                    "(w_i.n) / cos(theta_sun) [sunlit] + s V rho_hd(theta_o)"
                        }[first.sky_model.model],
        "materials": [{"label": m.label, "name": m.name, "model": m.model.to_dict(),
                       "reference": {"library": "../speclib.sli", "spectrum": m.spec.library_name,
                                     "source": m.spec.source, "csv": m.spec.csv},
                       "threshold_rad": threshold_rad(cfg, m),
                       "display_color": list(m.display_color),
                       "pixels": {s: counts[s]["pixels"][m.name] for s in counts},
                       "sunlit_pixels": {s: counts[s]["sunlit"][m.name] for s in counts}}
                      for m in first.materials],
        "swaths": [swath_dict(s) for s in all_swaths],
        "scene": describe_scene(first.scene),
    }
    if holes is not None:
        doc["holes"] = [list(map(float, h)) for h in holes]
    return doc


def generate_survey(outdir, config: SurveyConfig | None = None, progress=None) -> dict:
    """Write the synthetic survey into ``outdir`` (created if missing).

    Parameters
    ----------
    outdir : path-like
    config : SurveyConfig, optional
        Default: ``SurveyConfig.preset("demo")``. ``config.realistic`` writes the realistic
        variant.
    progress : callable(str), optional
        Called with a short message before each step.

    Returns
    -------
    dict
        Name -> Path of everything written: ``survey``, ``speclib``, ``cloud_laz``,
        ``cloud_ply``, ``truth``, and per swath ``<swath>``, ``<swath>_labels``,
        ``<swath>_normals``, ``<swath>_geometry`` (ENVI headers), with the physical sky
        ``<swath>_skyview``; realistic: ``<swath>_trajectory``, ``irradiance_<flight>``.

    Raises
    ------
    InputError
        If ``outdir`` is an existing file or cannot be written.
    """
    config = config or SurveyConfig.preset("demo")
    if config.sky == "physical" or config.realistic:
        from .sky import require_pvlib
        require_pvlib()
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
    flights = plan_flights(config)
    first = flights[0].renderer
    if first.sky_model.uses_sky_view:
        say("sky-view factors of the scene")
        _ = first.sky_view
    paths: dict[str, Path] = {}

    lib = SpectralLibrary(names=tuple(m.spec.library_name for m in first.materials),
                          wavelengths_nm=first.materials[0].reference_nm,
                          reflectance=np.array([m.reference for m in first.materials]))
    paths["speclib"] = write_envi_library(outdir / "speclib.sli", lib)

    ref_pixel = None
    extra: dict = {}
    if config.realistic:
        s2 = flights[1].renderer.swaths[0]
        row, col = _reference_pixel(config, flights[1].renderer, s2)
        ref_pixel = (s2.name, row, col)
    products = _products(config, flights, None if ref_pixel is None else ref_pixel[1:])

    counts: dict = {}
    swath_paths = {}
    for fp in flights:
        r = fp.renderer
        for swath in r.swaths:
            say(f"rendering {swath.name} ({swath.rows} x {swath.cols} px, {config.bands} bands)")
            sp = _write_swath(r, swath, outdir, truth_dir, counts, products.get(swath.name))
            swath_paths[swath.name] = sp
            paths[swath.name] = sp["swath"]
            for key in ("labels", "normals", "geometry", "skyview"):
                if key in sp:
                    paths[f"{swath.name}_{key}"] = sp[key]
            prod = products.get(swath.name)
            if prod is not None and prod.quantity == "radiance":
                csv = _write_irradiance_csv(outdir / f"irradiance_{fp.name}.csv", r.sky_model)
                paths[f"irradiance_{fp.name}"] = csv
                extra[swath.name] = {"quantity": "radiance", "radiance_unit": RADIANCE_UNIT,
                                     "irradiance": {"csv": csv.name}}
            elif prod is not None:
                extra[swath.name] = {"quantity": "reflectance"}
            if swath.trajectory is not None:
                tp = _write_trajectory_csv(outdir / f"{swath.name}_trajectory.csv",
                                           swath.trajectory)
                paths[f"{swath.name}_trajectory"] = tp
                extra[swath.name + ":trajectory"] = tp.name

    say("sampling the point cloud")
    cloud = sample_point_cloud(first)
    holes = realistic_holes(config) if config.realistic else None
    if holes is not None:
        cloud = remove_holes(cloud, holes)
    paths["cloud_laz"] = write_las(outdir / "cloud.laz", cloud)
    paths["cloud_ply"] = write_ply(outdir / "cloud.ply", cloud)

    plan = flights if config.realistic else first
    truth = truth_document(plan, swath_paths, counts, products, holes)
    paths["truth"] = truth_dir / "truth.json"
    _write_text(paths["truth"], json.dumps(truth, indent=1) + "\n")

    survey = survey_document(plan, swath_paths, extra, ref_pixel)
    paths["survey"] = outdir / "survey.toml"
    header = ("# Synthetic ground-truth survey written by spectral_brdf (core.synthetic).\n"
              "# Format: docs/SURVEY.md. Truth: truth/truth.json.\n")
    _write_text(paths["survey"], header + tomli_w.dumps(survey))
    return paths


def run_demo(outdir, size: str = "demo", seed: int = 0, noise: bool = True,
             run_pipeline: bool = True, realistic: bool = False) -> int:
    """``spectral-brdf demo``: write the survey, print what was written, optionally run it.

    Returns the exit status (the pipeline's when it runs).
    """
    config = SurveyConfig.preset(size, seed=seed, noise=noise, realistic=realistic)
    t0 = time.perf_counter()
    paths = generate_survey(outdir, config, progress=lambda m: print(f"  {m} ..."))
    elapsed = time.perf_counter() - t0
    outdir = Path(outdir)
    print(f"Synthetic survey ({size}{', realistic' if realistic else ''}, seed {seed}, noise "
          f"{'on' if noise else 'off'}) written to "
          f"{outdir} in {elapsed:.1f} s:")
    for key, p in paths.items():
        files = [p] + ([p.with_suffix(s) for s in (".bil", ".bip", ".img", ".sli") if
                        p.suffix == ".hdr" and p.with_suffix(s).exists()])
        size_b = sum(f.stat().st_size for f in files if f.exists())
        print(f"  {key:18s} {p.relative_to(outdir)}  ({size_b / 1e6:.1f} MB)")
    truth = json.loads(paths["truth"].read_text(encoding="utf-8"))
    print("  pixels per material (all swaths):")
    for m in truth["materials"]:
        print(f"    {m['label']} {m['name']:18s} {sum(m['pixels'].values()):>10,d}")
    if not run_pipeline:
        return 0
    from ..cli import run_survey_cli

    return int(run_survey_cli(paths["survey"], outdir / "results", overwrite=True) or 0)
