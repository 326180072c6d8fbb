# SPDX-License-Identifier: GPL-3.0-or-later
"""Radiometry: BRDF values (1/sr) from calibrated reflectance or from radiance and irradiance.

Direct sunlight only (the paper's Eq. 5 simplification of the rendering equation): the sun is a
small source of irradiance ``E`` (W m-2 nm-1, measured normal to the beam), so a facet with
normal ``n`` receives ``E (w_i . n)`` and reflects radiance ``L = f E (w_i . n)``.

* From radiance: ``f = L / (E (w_i . n))``. Eq. (5) with ``L_i dw_sun = E``.
* From reflectance: the empirical line method calibrates each band against *horizontal*
  Lambertian panels, so ``R = pi L / (E cos theta_sun)`` (``R = a`` for a horizontal Lambertian
  surface of albedo ``a``, whatever the view). Eliminating ``L``:
  ``f = R cos(theta_sun) / (pi (w_i . n))``. Putting ``R`` for ``L`` in Eq. (5) instead (as the
  paper's pipeline suggests) is off by ``pi / cos(theta_sun)`` even on flat ground; see
  docs/CONVENTIONS.md.

``cos_i <= 0`` (the sun behind the facet, or grazing) gives NaN: there is no direct light to
measure a BRDF with. Results are float32 (the cube's precision); the per-sample geometric factor
is formed in float64 first.
"""

from __future__ import annotations

import re

import numpy as np

_UNIT_TOKEN = re.compile(r"\s*(?:(/)|(\()|(\))|([A-Za-z]+)\s*(-?\d+)?)")


def _geometric_factor(numerator, cos_i, n_samples: int) -> np.ndarray:
    """``numerator / cos_i`` per sample, NaN where ``cos_i <= 0`` or not finite; (N, 1)."""
    c = np.asarray(cos_i, dtype=np.float64).reshape(-1)
    if c.size != n_samples:
        raise ValueError(f"cos_i has {c.size} values for {n_samples} samples")
    num = np.broadcast_to(np.asarray(numerator, dtype=np.float64).reshape(-1), c.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(c > 0.0, num / c, np.nan)
    return g[:, None]


def _check_cos_sun(cos_sun_zenith, n_samples: int) -> np.ndarray:
    cs = np.asarray(cos_sun_zenith, dtype=np.float64)
    if cs.ndim not in (0, 1) or (cs.ndim == 1 and cs.size not in (1, n_samples)):
        raise ValueError("cos_sun_zenith must be a scalar or one value per sample")
    if not np.all(cs > 0.0) or not np.all(cs <= 1.0):
        raise ValueError("cos_sun_zenith must be in (0, 1]: the sun must be above the horizon "
                         "(check with solar.check_sun_above_horizon first)")
    return cs


def _samples(values, name: str) -> np.ndarray:
    v = np.asarray(values)
    if v.ndim != 2:
        raise ValueError(f"{name} must be (N, B), got shape {v.shape}")
    return v


def brdf_from_reflectance(reflectance, cos_sun_zenith, cos_i) -> np.ndarray:
    """BRDF from empirical-line reflectance: ``f = R cos(theta_sun) / (pi cos_i)``.

    Parameters
    ----------
    reflectance : (N, B) array_like
        Reflectance 0-1 calibrated against horizontal Lambertian panels.
    cos_sun_zenith : float or (N,) array_like
        Cosine of the sun's zenith angle (= sin of its elevation), in (0, 1].
    cos_i : (N,) array_like
        ``w_i . n`` per sample.

    Returns
    -------
    (N, B) float32
        BRDF in 1/sr; NaN rows where ``cos_i <= 0``; NaN reflectance stays NaN.
    """
    r = _samples(reflectance, "reflectance")
    cs = _check_cos_sun(cos_sun_zenith, r.shape[0])
    g = _geometric_factor(cs / np.pi, cos_i, r.shape[0])
    return (r * g.astype(np.float32)).astype(np.float32, copy=False)


def reflectance_from_brdf(brdf, cos_sun_zenith, cos_i) -> np.ndarray:
    """Inverse of :func:`brdf_from_reflectance`: ``R = f pi cos_i / cos(theta_sun)``.

    What an empirical-line calibrated sensor reads for a facet of BRDF ``f``; float32. Where
    ``cos_i <= 0`` the facet is unlit and reads 0 (direct light only).
    """
    f = _samples(brdf, "brdf")
    cs = _check_cos_sun(cos_sun_zenith, f.shape[0])
    c = np.clip(np.asarray(cos_i, dtype=np.float64).reshape(-1), 0.0, None)
    if c.size != f.shape[0]:
        raise ValueError(f"cos_i has {c.size} values for {f.shape[0]} samples")
    g = (np.pi * c / cs)[:, None]
    return (f * g).astype(np.float32)


def brdf_from_radiance(radiance, irradiance, cos_i) -> np.ndarray:
    """BRDF from at-surface radiance and solar irradiance: ``f = L / (E cos_i)``.

    Parameters
    ----------
    radiance : (N, B) array_like
        Reflected radiance toward the sensor, e.g. W m-2 sr-1 nm-1.
    irradiance : (B,) array_like
        Direct solar irradiance on a plane *normal to the sun beam*, same units without sr
        (W m-2 nm-1). Bands with ``E <= 0`` give NaN.
    cos_i : (N,) array_like
        ``w_i . n`` per sample.

    Returns
    -------
    (N, B) float32
        BRDF in 1/sr.
    """
    rad = _samples(radiance, "radiance")
    e = np.asarray(irradiance, dtype=np.float64).reshape(-1)
    if e.size != rad.shape[1]:
        raise ValueError(f"irradiance has {e.size} bands, radiance has {rad.shape[1]}")
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_e = np.where(e > 0.0, 1.0 / e, np.nan)
    g = _geometric_factor(1.0, cos_i, rad.shape[0])
    return (rad * (g * inv_e[None, :])).astype(np.float32)


def radiance_from_brdf(brdf, irradiance, cos_i) -> np.ndarray:
    """Inverse of :func:`brdf_from_radiance`: ``L = f E max(cos_i, 0)``; float32."""
    f = _samples(brdf, "brdf")
    e = np.asarray(irradiance, dtype=np.float64).reshape(-1)
    c = np.clip(np.asarray(cos_i, dtype=np.float64).reshape(-1), 0.0, None)
    return (f * (c[:, None] * e[None, :])).astype(np.float32)



def apparent_reflectance(radiance, irradiance_normal, cos_sun_zenith) -> np.ndarray:
    """Apparent (top-of-canopy) reflectance ``A = pi L / (E cos(theta_sun))``; float32.

    What a horizontal Lambertian panel calibration (the empirical line) would read for the
    same radiance: a horizontal Lambertian facet of albedo ``a`` lit by the sun alone gives
    ``A = a``. SAM runs on ``A`` for radiance swaths, so reflectance references match them,
    and ``brdf_from_reflectance(A, cos_sun, cos_i) == brdf_from_radiance(L, E, cos_i)``
    (the ``pi / cos(theta_sun)`` cancels).

    Parameters
    ----------
    radiance : (..., B) array_like
        Radiance in W m-2 sr-1 nm-1 (any leading shape: pixels, or rows x samples).
    irradiance_normal : (B,) array_like
        Solar irradiance normal to the beam, W m-2 nm-1; bands with ``E <= 0`` give NaN.
    cos_sun_zenith : float
        Cosine of the sun's zenith angle, in (0, 1].

    Returns
    -------
    (..., B) float32
    """
    cs = float(_check_cos_sun(cos_sun_zenith, 1))
    return np.asarray(radiance, dtype=np.float32) * apparent_reflectance_gain(
        irradiance_normal, cs)


def apparent_reflectance_gain(irradiance_normal, cos_sun_zenith, unit_factor=1.0) -> np.ndarray:
    """Per-band factor ``k = pi u / (E cos(theta_sun))`` (float32, NaN where ``E <= 0``):
    ``A = k L_file`` for radiance ``L_file`` in a unit worth ``u`` W m-2 sr-1 nm-1."""
    e = np.asarray(irradiance_normal, dtype=np.float64).reshape(-1)
    cs = float(_check_cos_sun(cos_sun_zenith, 1))
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.where(e > 0.0, np.pi * float(unit_factor) / (e * cs), np.nan)
    return k.astype(np.float32)


# --------------------------------------------------------------------------------------------
# Radiance units (the survey's ``radiance_unit``)

#: The radiance units a swath may be in, and what one of each is in W m-2 sr-1 nm-1 (the
#: project's unit). Other spellings of the same units are accepted (:func:`radiance_unit`).
RADIANCE_UNITS = {
    "W m-2 sr-1 nm-1": 1.0,
    "W m-2 sr-1 um-1": 1e-3,
    "mW m-2 sr-1 nm-1": 1e-3,
    "uW cm-2 sr-1 nm-1": 1e-2,  # Headwall, AVIRIS-NG (1 uW cm-2 = 0.01 W m-2)
    "mW cm-2 sr-1 um-1": 1e-2,
    "uW cm-2 sr-1 um-1": 1e-5,
}
DEFAULT_RADIANCE_UNIT = "W m-2 sr-1 nm-1"

def _unit_powers(text: str) -> dict | None:
    """``{"W": 1, "m": -2, "sr": -1, "nm": -1}`` for any of ``"W m-2 sr-1 nm-1"``,
    ``"W/m2/sr/nm"``, ``"W/(m^2 sr nm)"``, ``"W·m⁻²·sr⁻¹·nm⁻¹"``...; None if unreadable."""
    t = str(text).strip()
    for micro in ("\u00b5", "\u03bc"):  # micro sign, Greek mu
        t = t.replace(micro, "u")
    sup = str.maketrans("\u207b\u00b9\u00b2\u00b3", "-123")
    t = t.translate(sup).replace("^", "").replace("**", "")
    t = re.sub(r"[\u00b7\u22c5*.,]", " ", t)
    powers: dict = {}
    group, pos, after_slash = 1, 0, False
    while pos < len(t):
        m = _UNIT_TOKEN.match(t, pos)
        if m is None or m.end() == pos:
            if t[pos:].strip():
                return None
            break
        pos = m.end()
        if m.group(1):
            after_slash = True
            continue
        if m.group(2):
            group, after_slash = (-1 if after_slash else 1), False
            continue
        if m.group(3):
            group = 1
            continue
        name, exp = m.group(4), int(m.group(5) or 1)
        sign = -1 if after_slash else 1
        after_slash = False
        powers[name] = powers.get(name, 0) + exp * sign * group
    return {k: v for k, v in powers.items() if v != 0} or None


def radiance_unit(text) -> tuple[str, float]:
    """The canonical name of a radiance unit and its worth in W m-2 sr-1 nm-1.

    Accepts the names of :data:`RADIANCE_UNITS` and other spellings of them: ``µW`` or
    ``uW``, ``cm-2`` / ``cm^-2`` / ``/cm2``, ``W/(m2 sr nm)`` ...

    Raises
    ------
    ValueError
        With the list of supported units, for anything else (the caller names the file).
    """
    wanted = _unit_powers(text) if isinstance(text, str) else None
    if wanted is not None:
        for name, factor in RADIANCE_UNITS.items():
            if _unit_powers(name) == wanted:
                return name, factor
    listed = ", ".join(f'"{n}"' for n in RADIANCE_UNITS)
    raise ValueError(f"radiance_unit {text!r} is not supported; use one of {listed} "
                     "(u = micro)")
