# SPDX-License-Identifier: GPL-3.0-or-later
"""Skylight of the synthetic survey: the irradiance of a flight's sky and each surface
point's sky-view factor (the generator's own code; docs/SYNTHETIC.md, "Sky").

Three sky models (``SurveyConfig.sky``):

* ``"mild"`` (the plain demo's): sunlit pixels get the sun only; shadowed pixels an isotropic
  sky of ``k(lambda) = sky_fraction_550 (lambda / 550) ** -sky_angstrom`` of the calibration
  irradiance, of which a facet sees ``(1 + n_z) / 2``.
* ``"physical"``: spectral direct normal irradiance ``E_d`` and diffuse horizontal irradiance
  ``E_s`` of a clear sky from ``pvlib.spectrum.spectrl2`` (Bird & Riordan 1984) at the flight's
  sun, on every pixel: ``L = f E_d (w_i . n) [sunlit] + rho_hd(theta_o) E_s V / pi`` with ``V``
  the sky-view factor from the analytic scene (:func:`sky_view_block`).
* ``"none"``: the sun only; shadowed pixels are black.

Reflectance is what an empirical line against horizontal open Lambertian panels gives:
``R = pi L / E_tot`` with ``E_tot = E_d cos(theta_sun) + E_s``. With the sky fraction
``s = E_s / E_tot``: ``R = (1 - s) pi f (w_i . n) / cos(theta_sun) [sunlit] + s V rho_hd``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .materials import gaussian_resample


def require_pvlib() -> None:
    """The physical sky and the suns from the clock use pvlib (an optional extra of the console
    install, not bundled in the Blender extension): one line saying how to get it."""
    try:
        import pvlib  # noqa: F401
    except ImportError:
        raise InputError(None, "the physical sky of the synthetic survey (demo --realistic) "
                               "needs pvlib: pip install 'spectral-brdf-capture[synthetic]'"
                         ) from None

SKY_MODELS = ("mild", "physical", "none")
# The irradiance spectrum is kept on this grid: every node of spectrl2's 122 wavelengths lies
# on it, so its linear interpolation *is* the model's piecewise-linear curve.
FINE_STEP_NM = 0.1


@dataclass(frozen=True, eq=False)
class Sky:
    """The sky of one flight at the sensor bands.

    ``fraction`` (B,) is ``s = E_s / E_tot`` on horizontal open ground (for ``"mild"``, the
    sky irradiance as a fraction of the calibration irradiance). ``direct_normal`` and
    ``diffuse_horizontal`` (B,) are W m-2 nm-1 (None for ``"mild"`` and ``"none"``);
    ``fine_nm`` / ``fine_direct_normal`` / ``fine_diffuse_horizontal`` the same on a 0.1 nm
    grid (the irradiance CSV of a radiance swath is written from them).
    """

    model: str
    fraction: np.ndarray
    cos_sun_zenith: float
    direct_normal: np.ndarray | None = None
    diffuse_horizontal: np.ndarray | None = None
    fine_nm: np.ndarray | None = None
    fine_direct_normal: np.ndarray | None = None
    fine_diffuse_horizontal: np.ndarray | None = None
    inputs: dict | None = None

    @property
    def total(self) -> np.ndarray | None:
        """``E_tot = E_d cos(theta_sun) + E_s`` (B,) W m-2 nm-1 on horizontal open ground."""
        if self.direct_normal is None:
            return None
        return self.direct_normal * self.cos_sun_zenith + self.diffuse_horizontal

    @property
    def uses_sky_view(self) -> bool:
        return self.model == "physical"

    def to_dict(self) -> dict:
        """truth.json ``sky`` of a flight (docs/SURVEY.md)."""
        out = {"model": self.model, "fraction": self.fraction.tolist()}
        if self.model == "mild":
            out["description"] = ("isotropic; shadowed pixels only; horizontal irradiance "
                                  "fraction k of the calibration irradiance; a facet sees "
                                  "(1 + n_up)/2 of it")
        elif self.model == "none":
            out["description"] = "no sky: shadowed pixels are black"
        else:
            out.update(
                description="pvlib.spectrum.spectrl2 clear sky, isotropic sky radiance E_s/pi "
                            "weighted by the sky-view factor, sunlit and shadowed pixels; "
                            "fraction = E_s / (E_d cos(theta_sun) + E_s)",
                direct_normal_w_m2_nm=self.direct_normal.tolist(),
                diffuse_horizontal_w_m2_nm=self.diffuse_horizontal.tolist(),
                total_horizontal_w_m2_nm=self.total.tolist(),
                inputs=self.inputs)
        return out


def mild_sky(config, cos_sun_zenith: float) -> Sky:
    return Sky("mild", config.sky_fraction(), float(cos_sun_zenith))


def no_sky(config, cos_sun_zenith: float) -> Sky:
    return Sky("none", np.zeros(config.bands), float(cos_sun_zenith))


def spectrl2_irradiance(config, sun_elevation_deg: float, day_of_year: int):
    """``(wavelength_nm (122,), dni, dhi)`` from pvlib's SPECTRL2 for the survey's atmosphere:
    apparent zenith ``90 - elevation``, horizontal surface (tilt 0, aoi = zenith), pressure
    of the ground height (``pvlib.atmosphere.alt2pres``), Kasten (1966) relative air mass."""
    from pvlib import atmosphere
    from pvlib.spectrum import spectrl2

    zenith = 90.0 - float(sun_elevation_deg)
    out = spectrl2(apparent_zenith=zenith, aoi=zenith, surface_tilt=0.0,
                   ground_albedo=float(config.ground_albedo),
                   surface_pressure=float(atmosphere.alt2pres(config.ground_z_m)),
                   relative_airmass=float(atmosphere.get_relative_airmass(zenith, "kasten1966")),
                   precipitable_water=float(config.precipitable_water_cm),
                   ozone=float(config.ozone_atm_cm),
                   aerosol_turbidity_500nm=float(config.aerosol_turbidity_500nm),
                   dayofyear=int(day_of_year))
    return (np.asarray(out["wavelength"], dtype=np.float64),
            np.asarray(out["dni"], dtype=np.float64).ravel(),
            np.asarray(out["dhi"], dtype=np.float64).ravel())


def physical_sky(config, sun_elevation_deg: float, day_of_year: int | None = None) -> Sky:
    """The clear sky of a flight, resampled to the sensor bands (Gaussian responses)."""
    doy = int(config.day_of_year if day_of_year is None else day_of_year)
    wl, dni, dhi = spectrl2_irradiance(config, sun_elevation_deg, doy)
    lo, hi = config.band_range_nm
    margin = 4.0 * float(np.max(config.fwhm_array_nm))
    n_lo = math.floor((lo - margin) / 10.0) * 10.0
    n_hi = math.ceil((hi + margin) / 10.0) * 10.0
    fine = np.round(np.arange(n_lo, n_hi + 0.5 * FINE_STEP_NM, FINE_STEP_NM), 4)
    e_d, e_s = np.interp(fine, wl, dni), np.interp(fine, wl, dhi)
    centres, fwhm = config.wavelengths_nm, config.fwhm_array_nm
    b_d = gaussian_resample(fine, e_d, centres, fwhm)
    b_s = gaussian_resample(fine, e_s, centres, fwhm)
    cos_z = math.sin(math.radians(sun_elevation_deg))
    fraction = b_s / (b_d * cos_z + b_s)
    inputs = {"model": "pvlib.spectrum.spectrl2", "apparent_zenith_deg": 90.0 - sun_elevation_deg,
              "surface_tilt_deg": 0.0, "day_of_year": doy,
              "ground_albedo": config.ground_albedo,
              "surface_pressure_pa": float(_alt2pres(config.ground_z_m)),
              "relative_airmass_model": "kasten1966",
              "precipitable_water_cm": config.precipitable_water_cm,
              "ozone_atm_cm": config.ozone_atm_cm,
              "aerosol_turbidity_500nm": config.aerosol_turbidity_500nm,
              "band_response": "Gaussian of each band's FWHM over the curve on a 0.1 nm grid"}
    return Sky("physical", fraction, cos_z, direct_normal=b_d, diffuse_horizontal=b_s,
               fine_nm=fine, fine_direct_normal=e_d, fine_diffuse_horizontal=e_s,
               inputs=inputs)


def _alt2pres(z_m):
    from pvlib import atmosphere

    return atmosphere.alt2pres(z_m)


def make_sky(config, sun_elevation_deg: float, day_of_year: int | None = None) -> Sky:
    """The sky of ``config.sky`` for a sun elevation."""
    cos_z = math.sin(math.radians(sun_elevation_deg))
    if config.sky == "physical":
        return physical_sky(config, sun_elevation_deg, day_of_year)
    if config.sky == "none":
        return no_sky(config, cos_z)
    return mild_sky(config, cos_z)


# ---------------------------------------------------------------------------------------------
# Sky-view factor


def hemisphere_quadrature(n_azimuth: int, n_elevation: int):
    """Sky directions of a product quadrature: ``n_azimuth`` sectors (compass azimuth of the
    sector centres, clockwise from north) x ``n_elevation`` cells uniform in elevation.

    Returns ``(azimuth_rad (A,), elevation_edges_rad (E+1,), directions (A, E, 3) ENU at the
    cell midpoints, solid_angle (E,) sr of one cell)``; the solid angles sum to 2 pi.
    """
    az = (np.arange(n_azimuth) + 0.5) * (2.0 * np.pi / n_azimuth)
    edges = np.linspace(0.0, 0.5 * np.pi, n_elevation + 1)
    mid = 0.5 * (edges[:-1] + edges[1:])
    ce, se = np.cos(mid), np.sin(mid)
    d = np.stack([ce[None, :] * np.sin(az)[:, None], ce[None, :] * np.cos(az)[:, None],
                  np.broadcast_to(se[None, :], (n_azimuth, n_elevation))], axis=-1)
    omega = (2.0 * np.pi / n_azimuth) * (np.sin(edges[1:]) - np.sin(edges[:-1]))
    return az, edges, d, omega


def _offsets(direction_en, max_cells: int, linear_cells: int = 8, growth: float = 1.15):
    """Integer cell offsets (du, dv) along a horizontal direction: every cell up to
    ``linear_cells``, then distances growing by ``growth`` up to ``max_cells``."""
    steps = list(range(1, linear_cells + 1))
    s = float(linear_cells)
    while s < max_cells:
        s = min(s * growth, float(max_cells))
        steps.append(s)
    out = []
    for s in steps:
        o = (int(round(s * direction_en[0])), int(round(s * direction_en[1])))
        if o != (0, 0) and o not in out:
            out.append(o)
    return out


@dataclass(frozen=True, eq=False)
class SkyView:
    """Sky-view factors of one layout block on the swath grid (cell centres)."""

    origin_e_m: float
    origin_n_m: float
    block_length_m: float
    gsd_m: float
    values: np.ndarray          # (nv, nu) float32, row j at v = (j + 0.5) gsd (south to north)
    open_quadrature: np.ndarray  # (nv, nu) float32: (1/pi) sum max(0, n.w) Omega, unobstructed

    def at(self, x, y) -> np.ndarray:
        """V at map positions that are cell centres of the grid (swath pixel centres)."""
        u = np.asarray(x, dtype=np.float64) - self.origin_e_m
        v = np.mod(np.asarray(y, dtype=np.float64) - self.origin_n_m, self.block_length_m)
        nv, nu = self.values.shape
        i = np.floor(u / self.gsd_m).astype(np.int64)
        j = np.mod(np.floor(v / self.gsd_m).astype(np.int64), nv)
        if np.any((i < 0) | (i >= nu)):
            raise ValueError("position outside the sky-view grid")
        return self.values[j, i]


def sky_view_block(scene, gsd_m: float, width_m: float, n_azimuth: int = 24,
                   n_elevation: int = 8, max_distance_m: float = 60.0, pad_m: float = 5.0,
                   pixels_per_chunk: int = 8192) -> SkyView:
    """Sky-view factor ``V = (1/pi) int_visible-sky max(0, n . w) dw`` of every cell centre of
    one layout block (``width_m`` east of the scene origin, the block length north).

    Visibility by ray casting against the analytic height field, all elevations of an
    azimuth at once: the heights of the analytic surface at the cell centres are sampled
    along each sector's centre direction (every cell up to 8 cells, then at distances growing
    by 15 % up to ``max_distance_m``; the block repeats to the north, and ``pad_m`` of the
    surface is kept beyond the scene's east and west edges); the ray at elevation e is blocked
    when a sample rises above it, so a direction is visible when e exceeds the horizon angle
    ``H = max atan(dz / distance)``. Each quadrature cell counts the part of its elevation
    range above the horizon (and above the facet's own tangent plane). Without any
    obstruction the quadrature of the cosine over the sky is ``Q_open`` (``(1 + n_z)/2`` to
    quadrature precision); with it ``Q_vis``;
    ``V = (1 + n_z)/2 Q_vis / Q_open`` is therefore exactly 1 on open horizontal ground and
    ``(1 + n_z)/2`` on an unobstructed facet, and lower where buildings or trees hide sky.
    Heights are those of the cell centres, so a wall hides the sky as if it stood at the
    centre of the first cell behind it (half a cell, 5 cm at the demo's GSD, further away).
    """
    L = float(scene.block_length_m)
    nv = int(round(L / gsd_m))
    nu = int(round(width_m / gsd_m))
    npad = int(math.ceil(pad_m / gsd_m))
    max_cells = int(math.ceil(max_distance_m / gsd_m))
    u = (np.arange(-npad, nu + npad) + 0.5) * gsd_m
    v = (np.arange(nv) + 0.5) * gsd_m
    uu, vv = np.meshgrid(u, v)
    surf = scene._surface_uv(uu.ravel(), vv.ravel())
    z = (surf.z - scene.ground_z_m).reshape(nv, nu + 2 * npad).astype(np.float32)
    normal = surf.normal.reshape(nv, nu + 2 * npad, 3)[:, npad:npad + nu]
    gu = (surf.dzdx.reshape(nv, nu + 2 * npad)[:, npad:npad + nu] * gsd_m).astype(np.float32)
    gv = (surf.dzdy.reshape(nv, nu + 2 * npad)[:, npad:npad + nu] * gsd_m).astype(np.float32)
    # rows tiled periodically (the block repeats north) so every offset is a view
    reps = int(math.ceil(max_cells / nv))
    zt = np.concatenate([z] * (2 * reps + 1), axis=0)
    r0 = reps * nv
    zc = z[:, npad:npad + nu]

    az, edges, dirs, omega = hemisphere_quadrature(n_azimuth, n_elevation)
    # Per azimuth, the steepest rise of the surface above the receiver's own tangent plane
    # (so a plane never hides itself, whatever the rounding of the samples to cells), then
    # the horizon's tangent: the plane's slope along the azimuth plus that excess.
    tan_h = np.full((n_azimuth, nv, nu), -np.inf, dtype=np.float32)
    offsets = [_offsets((math.sin(a), math.cos(a)), max_cells) for a in az]
    rows_per_block = max(1, 32768 // max(nu, 1))       # a few arrays of this fit in cache
    for j0 in range(0, nv, rows_per_block):
        j1 = min(nv, j0 + rows_per_block)
        zc_b, gu_b, gv_b = zc[j0:j1], gu[j0:j1], gv[j0:j1]
        t = np.empty((j1 - j0, nu), dtype=np.float32)
        w = np.empty((j1 - j0, nu), dtype=np.float32)
        for a in range(n_azimuth):
            h = tan_h[a, j0:j1]
            for du, dv in offsets[a]:
                c0, c1 = max(0, -du - npad), min(nu, nu + npad - du)
                if c0 >= c1:
                    continue
                tt, ww = t[:, c0:c1], w[:, c0:c1]
                np.subtract(zt[r0 + j0 + dv:r0 + j1 + dv, npad + du + c0:npad + du + c1],
                            zc_b[:, c0:c1], out=tt)
                np.multiply(gu_b[:, c0:c1], np.float32(du), out=ww)
                tt -= ww
                np.multiply(gv_b[:, c0:c1], np.float32(dv), out=ww)
                tt -= ww
                tt *= np.float32(1.0 / (math.hypot(du, dv) * gsd_m))
                np.maximum(h[:, c0:c1], tt, out=h[:, c0:c1])
    for a in range(n_azimuth):
        tan_h[a] += (gu * np.float32(math.sin(az[a])) + gv * np.float32(math.cos(az[a]))) \
            / np.float32(gsd_m)
    horizon = np.arctan(tan_h)                              # (A, nv, nu), -pi/2 if nothing

    e_lo, e_hi = edges[:-1], edges[1:]
    n_flat = normal.reshape(-1, 3)
    hz = horizon.reshape(n_azimuth, -1)
    q_vis = np.empty(n_flat.shape[0])
    q_open = np.empty(n_flat.shape[0])
    d_flat = dirs.reshape(-1, 3)
    d_horiz = np.stack([np.sin(az), np.cos(az)], axis=-1)          # (A, 2)
    width = (e_hi - e_lo)[None, None, :]
    for k0 in range(0, n_flat.shape[0], pixels_per_chunk):
        k1 = min(k0 + pixels_per_chunk, n_flat.shape[0])
        nk = n_flat[k0:k1]
        cosw = np.clip(nk @ d_flat.T, 0.0, None).reshape(k1 - k0, n_azimuth, n_elevation)
        cosw *= omega[None, None, :]
        # the facet's own tangent plane is the horizon of an unobstructed facet
        plane = np.arctan2(-(nk[:, :2] @ d_horiz.T), nk[:, 2:3])[:, :, None]   # (N, A, 1)
        blocked = np.maximum(plane, hz[:, k0:k1].T[:, :, None])
        open_frac = np.clip((e_hi[None, None, :] - plane) / width, 0.0, 1.0)
        vis_frac = np.clip((e_hi[None, None, :] - blocked) / width, 0.0, 1.0)
        q_open[k0:k1] = (cosw * open_frac).sum(axis=(1, 2))
        q_vis[k0:k1] = (cosw * vis_frac).sum(axis=(1, 2))
    nz = n_flat[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        vals = np.where(q_open > 0.0, 0.5 * (1.0 + nz) * q_vis / q_open, 0.0)
    return SkyView(origin_e_m=float(scene.origin_e_m), origin_n_m=float(scene.origin_n_m),
                   block_length_m=L, gsd_m=float(gsd_m),
                   values=vals.reshape(nv, nu).astype(np.float32),
                   open_quadrature=(q_open / np.pi).reshape(nv, nu).astype(np.float32))


__all__ = ["SKY_MODELS", "Sky", "make_sky", "mild_sky", "no_sky", "physical_sky",
           "spectrl2_irradiance", "hemisphere_quadrature", "SkyView", "sky_view_block"]
