# SPDX-License-Identifier: GPL-3.0-or-later
"""Rendering of the synthetic push-broom swaths, row chunk by row chunk.

For every pixel centre of an orthorectified north-up swath the analytic scene gives the
surface point p, its normal n and material; the sensor is on the swath's flight line at the
foot of the perpendicular from p, at ``altitude_m`` (absolute z), and ``w_o`` points to it.

* Sky ``"mild"`` (the plain demo's default, ``SurveyConfig.sky``). Sunlit pixels (``w_i . n
  > 0`` and no cast shadow): ``R = pi f(w_i, w_o, n) (w_i . n) / cos(theta_sun)``, the inverse
  of the project's reflectance-to-BRDF convention, so a horizontal Lambertian facet reads its
  albedo from any view. Shadowed pixels (cast shadow, or facing away from the sun) see only
  the sky: an isotropic sky whose horizontal irradiance is ``k(lambda) = sky_fraction_550
  (lambda / 550 nm) ** -sky_angstrom`` of the calibration irradiance, of which a tilted facet
  sees the fraction ``(1 + n_z) / 2``: ``R = k(lambda) (1 + n_z)/2 rho_hd(theta_o, lambda)``,
  with ``rho_hd`` the material's hemispherical-directional reflectance (by reciprocity its
  directional-hemispherical reflectance at the view angle; exact quadrature of the model).
  Sunlit pixels get no sky term.
* Sky ``"physical"`` (core.synthetic.sky): radiance ``L = f E_d (w_i . n) [sunlit] + rho_hd
  E_s V / pi`` with the clear-sky spectral irradiances of the flight and the sky-view factor
  V of the analytic scene; reflectance against horizontal open panels ``R = pi L / (E_d
  cos(theta_sun) + E_s) = (1 - s) pi f (w_i . n) / cos(theta_sun) [sunlit] + s V rho_hd``,
  ``s`` the sky fraction. Sky ``"none"``: the sunlit term only.
* A swath may be flown on a trajectory (one sensor position per row) instead of a line.
* Noise (core.synthetic.noise), then uint16 ``round(R * 10000)``; the realistic variant
  keeps the noisy reflectance as float32 and encodes it itself (``generate.Product``).

Truth per pixel (the generator's own geometry code, not the pipeline's): label, normal,
height, ``cos_theta_i``, ``theta_i``, ``theta_o``, ``phi_o`` in the DESIGN.md local frame
(x = projection of w_i on the tangent plane), sunlit flag, and with the physical sky the
sky-view factor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..io.georef import Affine
from .config import SurveyConfig
from .materials import load_materials
from .noise import NoiseModel
from .scene import build_scene
from .sky import Sky, SkyView, make_sky, sky_view_block

GEOMETRY_BANDS = ("height_m", "cos_theta_i", "theta_i_deg", "theta_o_deg", "phi_o_deg", "sunlit")


@dataclass(frozen=True)
class SwathSpec:
    """One swath: its flight line and raster grid."""

    index: int
    name: str
    heading: str                   # "north" or "south"
    line_start: tuple[float, float]
    line_end: tuple[float, float]
    altitude_m: float
    transform: Affine
    rows: int
    cols: int
    trajectory: np.ndarray | None = None   # (rows, 3) world sensor position per row, or None
    flight: int = 0                        # index of the flight (its sun and sky)


def swath_specs(config: SurveyConfig) -> tuple[SwathSpec, ...]:
    """The two swaths: swath-1 flown north along the west line, swath-2 south along the east
    line. Each raster is ``samples`` columns centred on its line, north-up, rows from north."""
    out = []
    y_s, y_n = config.origin_n_m, config.origin_n_m + config.length_m
    for k, (x, heading) in enumerate(zip(config.line_x_m, ("north", "south"))):
        start, end = ((x, y_s), (x, y_n)) if heading == "north" else ((x, y_n), (x, y_s))
        t = Affine(x - config.swath_width_m / 2.0, config.gsd_m, 0.0, y_n, 0.0, -config.gsd_m)
        out.append(SwathSpec(k, f"swath-{k + 1}", heading, start, end, config.altitude_m, t,
                             config.rows, config.samples))
    return tuple(out)


def sensor_positions(x, y, line_start, line_end, altitude_m) -> np.ndarray:
    """Sensor (N, 3) at the foot of the perpendicular from (x, y) onto the flight line."""
    p0 = np.asarray(line_start, dtype=np.float64)
    t = np.asarray(line_end, dtype=np.float64) - p0
    t /= np.linalg.norm(t)
    along = (x - p0[0]) * t[0] + (y - p0[1]) * t[1]
    return np.stack([p0[0] + along * t[0], p0[1] + along * t[1],
                     np.full(np.shape(x), float(altitude_m))], axis=-1)


def local_angles(w_i: np.ndarray, w_o: np.ndarray, n: np.ndarray):
    """(cos_theta_i, theta_i_deg, theta_o_deg, phi_o_deg) in the DESIGN.md local frame.

    ``phi_o`` is NaN where the sun is along the normal (the frame's x axis is undefined).
    """
    cos_i = np.einsum("ij,ij->i", np.broadcast_to(w_i, n.shape), n)
    cos_o = np.einsum("ij,ij->i", w_o, n)
    x = np.broadcast_to(w_i, n.shape) - cos_i[:, None] * n
    norm = np.linalg.norm(x, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        x = x / norm[:, None]
    y = np.cross(n, x)
    phi = np.degrees(np.arctan2(np.einsum("ij,ij->i", w_o, y), np.einsum("ij,ij->i", w_o, x)))
    phi = np.where(norm > 1e-12, np.mod(phi, 360.0), np.nan)
    theta_i = np.degrees(np.arccos(np.clip(cos_i, -1.0, 1.0)))
    theta_o = np.degrees(np.arccos(np.clip(cos_o, -1.0, 1.0)))
    return cos_i, theta_i, theta_o, phi


@dataclass(frozen=True, eq=False)
class Chunk:
    """Rows ``row0:row1`` of one swath, all as (rows, samples, bands)."""

    row0: int
    dn: np.ndarray          # uint16 reflectance x 10000 (realistic: float32 noisy reflectance)
    clean: np.ndarray       # float32 noise-free reflectance
    labels: np.ndarray      # uint8 (rows, samples, 1)
    normals: np.ndarray     # float32 (rows, samples, 3)
    geometry: np.ndarray    # float32 (rows, samples, 6), GEOMETRY_BANDS
    skyview: np.ndarray | None = None   # float32 (rows, samples, 1), physical sky only


def sun_vector(elevation_deg: float, azimuth_deg: float) -> np.ndarray:
    """Unit vector toward the sun, ``(cos e sin a, cos e cos a, sin e)`` (ENU)."""
    e, a = np.radians(elevation_deg), np.radians(azimuth_deg)
    return np.array([np.cos(e) * np.sin(a), np.cos(e) * np.cos(a), np.sin(e)])


class Renderer:
    """Scene, materials, sun, sky and noise of one configuration (or of one flight of it);
    renders row chunks of swaths.

    ``sun=(elevation_deg, azimuth_deg)`` overrides the configuration's sun (a flight of the
    realistic variant); ``scene``, ``materials``, ``sky_view`` and ``swaths`` let several
    flights share what does not depend on the sun; ``sky`` overrides the flight's sky.
    """

    def __init__(self, config: SurveyConfig, *, sun=None, scene=None, materials=None,
                 sky: Sky | None = None, sky_view: SkyView | None = None, swaths=None,
                 day_of_year: int | None = None):
        self.config = config
        self.scene = scene if scene is not None else build_scene(config)
        self.materials = (materials if materials is not None
                          else load_materials(config.wavelengths_nm, config.fwhm_array_nm))
        self.swaths = tuple(swaths) if swaths is not None else swath_specs(config)
        elevation, azimuth = (config.sun_elevation_deg, config.sun_azimuth_deg) if sun is None \
            else (float(sun[0]), float(sun[1]))
        self.sun_elevation_deg, self.sun_azimuth_deg = elevation, azimuth
        self.sun = config.sun_vector if sun is None else sun_vector(elevation, azimuth)
        self.cos_sun_zenith = float(self.sun[2])
        self.sky_model = sky if sky is not None else make_sky(config, elevation, day_of_year)
        self.sky = self.sky_model.fraction
        self._sky_view = sky_view
        self.noise = {s.index: NoiseModel.for_swath(config, s.index) for s in self.swaths}
        self._buffers: dict = {}

    @property
    def sky_view(self) -> SkyView | None:
        """Sky-view factors of the block (computed on first use; physical sky only)."""
        if self._sky_view is None and self.sky_model.uses_sky_view:
            self._sky_view = sky_view_block(
                self.scene, self.config.gsd_m, self.config.scene_width_m,
                n_azimuth=self.config.skyview_azimuths, n_elevation=self.config.skyview_elevations,
                max_distance_m=self.config.skyview_max_distance_m)
        return self._sky_view

    def pixel_centres(self, swath: SwathSpec, row0: int, row1: int):
        cols = np.arange(swath.cols) + 0.5
        rows = np.arange(row0, row1) + 0.5
        cc, rr = np.meshgrid(cols, rows)
        x, y = swath.transform.pixel_to_map(cc, rr)
        return np.ravel(x), np.ravel(y)

    def reflectance(self, surf, w_o: np.ndarray, sunlit: np.ndarray, cos_i: np.ndarray,
                    theta_o_deg: np.ndarray, skyview: np.ndarray | None = None) -> np.ndarray:
        """Noise-free reflectance (N, B) of surface samples (see the module docstring).

        ``skyview`` (N,) is the sky-view factor (physical sky only)."""
        n = surf.normal
        model = self.sky_model.model
        out = np.zeros((n.shape[0], self.config.bands), dtype=np.float32)
        s = self.sky.astype(np.float32)
        for mat in self.materials:
            m = surf.label == mat.label
            if not np.any(m):
                continue
            lit = np.nonzero(m & sunlit)[0]
            if lit.size:
                out[lit] = mat.brdf(self.sun, w_o[lit], n[lit],
                                    scale=np.pi * cos_i[lit] / self.cos_sun_zenith)
            if model == "physical":
                if lit.size:
                    out[lit] *= (np.float32(1.0) - s)[None, :]
                sel = np.nonzero(m)[0]
                out[sel] += (s[None, :] * skyview[sel, None].astype(np.float32)
                             * mat.sky_reflectance(theta_o_deg[sel]).astype(np.float32))
                continue
            dark = np.nonzero(m & ~sunlit)[0]
            if dark.size and model == "mild":
                view = 0.5 * (1.0 + n[dark, 2])
                out[dark] = (self.sky[None, :] * view[:, None]
                             * mat.sky_reflectance(theta_o_deg[dark]))
        return out

    def render(self, swath: SwathSpec, row0: int, row1: int, chunk_index: int) -> Chunk:
        """Render rows ``row0:row1`` of ``swath``."""
        rows, cols = row1 - row0, swath.cols
        x, y = self.pixel_centres(swath, row0, row1)
        surf = self.scene.surface(x, y)
        n = surf.normal
        p = np.stack([x, y, surf.z], axis=-1)
        if swath.trajectory is not None:
            w_o = np.repeat(swath.trajectory[row0:row1], cols, axis=0) - p
        else:
            w_o = sensor_positions(x, y, swath.line_start, swath.line_end, swath.altitude_m) - p
        w_o /= np.linalg.norm(w_o, axis=1, keepdims=True)
        cos_i, theta_i, theta_o, phi_o = local_angles(self.sun, w_o, n)
        facing = cos_i > 0.0
        shadow = np.zeros(x.shape, dtype=bool)
        idx = np.nonzero(facing)[0]
        shadow[idx] = self.scene.cast_shadow(x[idx], y[idx], surf.z[idx], self.sun)
        sunlit = facing & ~shadow
        view = self.sky_view.at(x, y) if self.sky_model.uses_sky_view else None
        clean = self.reflectance(surf, w_o, sunlit, cos_i, theta_o,
                                 view).reshape(rows, cols, -1)
        rng = np.random.Generator(np.random.SFC64([int(self.config.seed), 0x7E5, swath.index,
                                                   chunk_index]))
        if self.config.realistic:
            dn = self.noise[swath.index].apply(clean, rng)   # float32 noisy reflectance
        else:
            dn = self.noise[swath.index].apply_dn(clean, rng, self._buffers)
        geometry = np.stack([surf.z, cos_i, theta_i, theta_o, phi_o, sunlit.astype(np.float64)],
                            axis=-1).astype(np.float32).reshape(rows, cols, len(GEOMETRY_BANDS))
        return Chunk(row0=row0, dn=dn, clean=clean,
                     labels=surf.label.reshape(rows, cols, 1),
                     normals=n.astype(np.float32).reshape(rows, cols, 3), geometry=geometry,
                     skyview=None if view is None else
                     view.astype(np.float32).reshape(rows, cols, 1))

    def chunks(self, swath: SwathSpec):
        """All chunks of a swath, north to south."""
        step = int(self.config.rows_per_chunk)
        for k, row0 in enumerate(range(0, swath.rows, step)):
            yield self.render(swath, row0, min(row0 + step, swath.rows), k)
