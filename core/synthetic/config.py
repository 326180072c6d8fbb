# SPDX-License-Identifier: GPL-3.0-or-later
"""Configuration of the synthetic survey: size presets, sensor, sun, sky, noise.

``SurveyConfig.preset("tiny" | "demo" | "paper", seed=0, noise=True, realistic=False,
**overrides)`` gives the three sizes; every field can be overridden. All lengths in metres,
angles in degrees. ``realistic=True`` is the variant written as a real survey would be
(docs/SYNTHETIC.md, "The realistic variant"): physical sky, two flights whose suns come from
their times, radiance and reflectance int16 BIP swaths, a trajectory, holes in the cloud.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

SIZES = ("tiny", "demo", "paper")
SKIES = ("mild", "physical", "none")

# Along-track length of the repeated layout block and number of blocks per size. The paper's
# swaths are 640 x ~10,000 px (Table 1: 5,000-136,000 samples per material).
_SIZE_FIELDS = {
    "tiny": dict(block_length_m=20.0, blocks=1, point_spacing_m=0.1),
    "demo": dict(block_length_m=48.0, blocks=1, point_spacing_m=0.1),
    "paper": dict(block_length_m=50.0, blocks=20, point_spacing_m=0.15),
}


@dataclass(frozen=True)
class SurveyConfig:
    """Everything that defines one synthetic survey (with the seed, it fixes every byte).

    Scene: a projected CRS (UTM 29N, the paper's site) with large coordinates; the layout is
    one block of ``block_length_m`` along the flight (north), repeated ``blocks`` times.
    Sensor: a push-broom line of ``samples`` pixels of ``gsd_m`` across track, flown north
    (swath 1) and south (swath 2) along two parallel lines ``line_spacing_m`` apart, at
    ``altitude_agl_m`` above the ground level ``ground_z_m``.
    """

    size: str = "demo"
    seed: int = 0
    noise: bool = True
    # --- scene -------------------------------------------------------------------------
    origin_e_m: float = 601_200.0      # south-west corner of the survey (UTM 29N easting)
    origin_n_m: float = 4_571_400.0    # (northing), the paper's site is near Vila Real, PT
    ground_z_m: float = 450.0
    block_length_m: float = 48.0
    blocks: int = 1
    crs: str = "EPSG:32629"
    utm_zone: int = 29
    # --- sensor and flight -------------------------------------------------------------
    samples: int = 640
    gsd_m: float = 0.1
    altitude_agl_m: float = 100.0
    line_spacing_m: float = 38.4       # 40 % side overlap of the 64 m swaths
    bands: int = 200
    band_range_nm: tuple[float, float] = (440.0, 900.0)
    fwhm_nm: float = 6.0               # Gaussian spectral response of each band
    # --- sun and sky -------------------------------------------------------------------
    sun_elevation_deg: float = 54.62   # the paper's flight
    sun_azimuth_deg: float = 137.51    # compass, clockwise from north
    sky: str = "mild"                  # "mild" | "physical" | "none" (docs/SYNTHETIC.md)
    sky_fraction_550: float = 0.12     # mild sky: sky irradiance / calibration irradiance
    sky_angstrom: float = 0.15         # mild sky: spectral slope (wavelength / 550) ** -angstrom
    # physical sky: pvlib.spectrum.spectrl2 (Bird & Riordan 1984) clear-sky inputs
    day_of_year: int = 195             # 14 July (sun-earth distance), when no time is given
    precipitable_water_cm: float = 1.42
    ozone_atm_cm: float = 0.34
    aerosol_turbidity_500nm: float = 0.1
    ground_albedo: float = 0.2         # spectrally flat, for the ground-sky multiple scattering
    skyview_azimuths: int = 24         # sky-view quadrature: azimuth sectors x elevation cells
    skyview_elevations: int = 8
    skyview_max_distance_m: float = 60.0
    # --- the realistic variant ---------------------------------------------------------
    realistic: bool = False
    site_latitude_deg: float = 41.29   # near Vila Real, PT (the paper's site)
    site_longitude_deg: float = -7.74
    flight_times_utc: tuple[str, str] = ("2021-07-14T09:40:00Z", "2021-07-14T12:50:00Z")
    # --- noise (all off when noise=False) ----------------------------------------------
    electrons_per_unit_reflectance: float = 3.0e5   # at the most sensitive band
    read_noise_electrons: float = 40.0
    response_peak_nm: float = 640.0    # spectral response: floor + Gaussian around the peak
    response_width_nm: float = 120.0
    response_floor: float = 0.12
    column_gain_sd: float = 0.005      # detector column x band gain non-uniformity (1 sigma)
    # --- point cloud -------------------------------------------------------------------
    point_spacing_m: float = 0.1
    point_noise_xy_m: float = 0.01
    point_noise_z_m: float = 0.02
    # --- streaming ---------------------------------------------------------------------
    rows_per_chunk: int = 64

    def __post_init__(self):
        if self.size not in SIZES:
            raise ValueError(f"size must be one of {', '.join(SIZES)}, got {self.size!r}")
        if self.blocks < 1 or self.block_length_m <= 0:
            raise ValueError("blocks and block_length_m must be positive")
        if not 0.0 < self.sun_elevation_deg <= 90.0:
            raise ValueError("sun_elevation_deg must be in (0, 90]")
        if self.sky not in SKIES:
            raise ValueError(f"sky must be one of {', '.join(SKIES)}, got {self.sky!r}")
        if self.realistic and self.sky != "physical":
            raise ValueError("the realistic variant needs sky='physical' (its radiance swaths "
                             "are made with the spectral irradiance of that sky)")
        rows = self.block_length_m / self.gsd_m
        if abs(rows - round(rows)) > 1e-6:
            raise ValueError("block_length_m must be a whole number of pixels")
        spacing = self.line_spacing_m / self.gsd_m
        if abs(spacing - round(spacing)) > 1e-6:
            raise ValueError("line_spacing_m must be a whole number of pixels")

    @classmethod
    def preset(cls, size: str = "demo", seed: int = 0, noise: bool = True,
               realistic: bool = False, **overrides) -> "SurveyConfig":
        """The configuration of a named size, with optional field overrides.

        ``realistic=True`` also sets ``sky="physical"`` (unless overridden)."""
        if size not in SIZES:
            raise ValueError(f"size must be one of {', '.join(SIZES)}, got {size!r}")
        fields = dict(_SIZE_FIELDS[size], size=size, seed=int(seed), noise=bool(noise))
        if realistic:
            fields.update(realistic=True, sky="physical")
        fields.update(overrides)
        return cls(**fields)

    def replace(self, **changes) -> "SurveyConfig":
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    # --- derived quantities ------------------------------------------------------------
    @property
    def length_m(self) -> float:
        """Along-track length of the survey (both swaths)."""
        return self.block_length_m * self.blocks

    @property
    def rows(self) -> int:
        """Lines of each swath."""
        return int(round(self.length_m / self.gsd_m))

    @property
    def swath_width_m(self) -> float:
        return self.samples * self.gsd_m

    @property
    def scene_width_m(self) -> float:
        """East-west extent covered by the two swaths."""
        return self.swath_width_m + self.line_spacing_m

    @property
    def altitude_m(self) -> float:
        """Sensor height in the survey's vertical datum (the same z as the point cloud)."""
        return self.ground_z_m + self.altitude_agl_m

    @property
    def line_x_m(self) -> tuple[float, float]:
        """Eastings of the two flight lines (swath 1, swath 2)."""
        x1 = self.origin_e_m + self.swath_width_m / 2.0
        return (x1, x1 + self.line_spacing_m)

    @property
    def wavelengths_nm(self) -> np.ndarray:
        lo, hi = self.band_range_nm
        return np.round(np.linspace(lo, hi, self.bands), 4)

    @property
    def fwhm_array_nm(self) -> np.ndarray:
        return np.full(self.bands, float(self.fwhm_nm))

    @property
    def sun_vector(self) -> np.ndarray:
        """Unit vector toward the sun, ``(cos e sin a, cos e cos a, sin e)`` (ENU)."""
        e, a = np.radians(self.sun_elevation_deg), np.radians(self.sun_azimuth_deg)
        return np.array([np.cos(e) * np.sin(a), np.cos(e) * np.cos(a), np.sin(e)])

    def sky_fraction(self) -> np.ndarray:
        """Mild sky: sky irradiance on a horizontal surface / calibration irradiance (B,)."""
        return self.sky_fraction_550 * (self.wavelengths_nm / 550.0) ** (-self.sky_angstrom)

    def response(self) -> np.ndarray:
        """Relative spectral response (B,) in (0, 1]: low at the band edges."""
        wl = self.wavelengths_nm
        g = np.exp(-0.5 * ((wl - self.response_peak_nm) / self.response_width_nm) ** 2)
        return self.response_floor + (1.0 - self.response_floor) * g
