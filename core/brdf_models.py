# SPDX-License-Identifier: GPL-3.0-or-later
"""Analytic BRDF models, evaluated from direction vectors in any common frame.

Every model is a frozen dataclass with a spectral ``albedo`` (B,) and scalar shape parameters;
``model.evaluate(w_i, w_o, n)`` takes (N, 3) unit vectors (toward the sun, toward the sensor,
surface normal; any frame, as long as all three share it) and returns the BRDF (N, B) in 1/sr.
It is zero wherever ``w_i . n <= 0`` or ``w_o . n <= 0``.

Models
------
``Lambertian(albedo)``
    ``f = albedo / pi``.
``DiffuseGGX(albedo, roughness, specular_f0=0.04, metallic=0.0)``
    The family Blender's Principled BSDF renders: a Lambertian diffuse lobe plus a
    GGX / Trowbridge-Reitz microfacet specular lobe with ``alpha = roughness**2``, the
    *height-correlated* Smith masking-shadowing term ``G2 = 1 / (1 + Lambda(w_i) + Lambda(w_o))``
    (Heitz 2014, Eq. 99; the form Cycles uses), and Schlick's Fresnel
    ``F = f0 + (1 - f0) (1 - w_i.h)**5``. ``f0 = (1 - metallic) specular_f0 + metallic albedo``
    (a dielectric's f0 is grey, 0.04 for IOR 1.5; a metal's is its albedo). The diffuse lobe
    is Lambertian, weighted by the dielectric Fresnel transmission in and out,
    ``(1 - metallic) albedo/pi (1 - F_d(cos_i)) (1 - F_d(cos_o)) / (1 - specular_f0)`` with
    ``F_d`` Schlick's term of ``specular_f0`` (no diffuse for a metal): symmetric in i and o,
    so reciprocal, equal to ``(1 - specular_f0) albedo/pi`` at normal incidence and view, and
    fading at grazing angles where the specular lobe takes the energy, which keeps the
    directional-hemispherical reflectance below 1.
``RPV(albedo, k, theta_hg, rho_c)``
    Rahman-Pinty-Verstraete (1993): ``f = albedo/pi * M * F_HG * H`` with the Minnaert-like
    term ``M = (cos_i cos_o (cos_i + cos_o))**(k - 1)``, the Henyey-Greenstein phase term
    ``F_HG = (1 - theta_hg**2) / (1 + 2 theta_hg cos g + theta_hg**2)**1.5`` of the *phase
    angle* g, ``cos g = w_i . w_o`` (g = 0 when the sensor looks along the sun: backscatter),
    and the hotspot factor ``H = 1 + (1 - rho_c) / (1 + G)``,
    ``G = |t_i - t_o|``, ``t = (w - (w.n) n) / (w.n)`` (the distance between the tangent-plane
    points of the two directions; ``G**2 = tan^2 th_i + tan^2 th_o - 2 tan th_i tan th_o cos phi_o``
    in the project's local frame). So ``theta_hg < 0`` scatters backward and ``rho_c < 1``
    gives a hotspot peak at ``w_o = w_i``, i.e. at ``phi_o = 0, theta_o = theta_i`` in the
    local BRDF frame of DESIGN.md. ``RPV(a, 1, 0, 1)`` is ``Lambertian(a)``.

``model_from_dict(d)`` and ``model.to_dict()`` are the JSON form used in truth.json.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Mapping

import numpy as np

from .errors import InputError

__all__ = [
    "BrdfModel",
    "Lambertian",
    "DiffuseGGX",
    "RPV",
    "model_from_dict",
    "directional_hemispherical_reflectance",
]


def _spectral(value: Any, name: str) -> np.ndarray:
    arr = np.array(value, dtype=np.float64).reshape(-1)
    if arr.size == 0:
        raise ValueError(f"{name} must have at least one band")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    arr.setflags(write=False)
    return arr


def _scalar(value: Any, name: str, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False) -> float:
    v = float(value)
    if not np.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ValueError(f"{name} must be {'>' if lo_open else '>='} {lo}, got {v}")
    if hi is not None and v > hi:
        raise ValueError(f"{name} must be <= {hi}, got {v}")
    return v


def _directions(w_i, w_o, n) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w_i, w_o, n = np.broadcast_arrays(np.asarray(w_i, dtype=np.float64),
                                      np.asarray(w_o, dtype=np.float64),
                                      np.asarray(n, dtype=np.float64))
    if w_i.shape[-1] != 3:
        raise ValueError(f"direction vectors must have 3 components, got shape {w_i.shape}")
    return (w_i.reshape(-1, 3), w_o.reshape(-1, 3), n.reshape(-1, 3))


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


class BrdfModel:
    """Base of the analytic models: ``evaluate``, ``to_dict``, ``albedo`` (B,)."""

    albedo: np.ndarray

    @property
    def bands(self) -> int:
        """Number of spectral bands of the albedo."""
        return int(self.albedo.size)

    def evaluate(self, w_i, w_o, n) -> np.ndarray:
        """BRDF (N, B) in 1/sr for unit vectors ``w_i``, ``w_o``, ``n`` of shape (N, 3).

        Vectors point away from the surface (toward the sun, toward the sensor). Inputs are
        broadcast against each other, so a single (3,) vector may be paired with (N, 3).
        """
        w_i, w_o, n = _directions(w_i, w_o, n)
        cos_i = _dot(w_i, n)
        cos_o = _dot(w_o, n)
        valid = (cos_i > 0.0) & (cos_o > 0.0)
        out = np.zeros((cos_i.size, self.bands), dtype=np.float64)
        if np.any(valid):
            out[valid] = self._evaluate_valid(w_i[valid], w_o[valid], n[valid],
                                              cos_i[valid], cos_o[valid])
        return out

    def _evaluate_valid(self, w_i, w_o, n, cos_i, cos_o) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def to_dict(self) -> dict:
        """JSON-ready dict: ``{"type": <class name>, "albedo": [...], <parameters>}``."""
        d: dict[str, Any] = {"type": type(self).__name__, "albedo": self.albedo.tolist()}
        for name in self._scalar_fields:
            d[name] = float(getattr(self, name))
        return d

    _scalar_fields: tuple[str, ...] = ()

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return self.to_dict() == other.to_dict()  # type: ignore[union-attr]

    def __hash__(self) -> int:
        return hash((type(self).__name__, self.albedo.tobytes(),
                     tuple(getattr(self, f) for f in self._scalar_fields)))


@dataclass(frozen=True, eq=False)
class Lambertian(BrdfModel):
    """Ideal diffuse reflector, ``f = albedo / pi``.

    Parameters
    ----------
    albedo : array_like (B,)
        Spectral albedo (directional-hemispherical reflectance), 0-1.
    """

    albedo: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "albedo", _spectral(self.albedo, "albedo"))

    def _evaluate_valid(self, w_i, w_o, n, cos_i, cos_o):
        return np.broadcast_to(self.albedo / np.pi, (cos_i.size, self.bands))


@dataclass(frozen=True, eq=False)
class DiffuseGGX(BrdfModel):
    """Lambertian diffuse plus GGX microfacet specular (Principled-BSDF family).

    Parameters
    ----------
    albedo : array_like (B,)
        Spectral base colour: diffuse albedo of a dielectric, f0 of a metal.
    roughness : float
        Perceptual roughness in (0, 1]; the GGX width is ``alpha = roughness**2``.
    specular_f0 : float
        Normal-incidence Fresnel reflectance of the dielectric coat (0.04 for IOR 1.5).
    metallic : float
        0 dielectric, 1 metal (f0 = albedo, no diffuse lobe); values between blend linearly.
    """

    albedo: np.ndarray
    roughness: float
    specular_f0: float = 0.04
    metallic: float = 0.0

    _scalar_fields = ("roughness", "specular_f0", "metallic")

    def __post_init__(self) -> None:
        object.__setattr__(self, "albedo", _spectral(self.albedo, "albedo"))
        object.__setattr__(self, "roughness",
                           _scalar(self.roughness, "roughness", 0.0, 1.0, lo_open=True))
        object.__setattr__(self, "specular_f0", _scalar(self.specular_f0, "specular_f0", 0.0, 1.0))
        object.__setattr__(self, "metallic", _scalar(self.metallic, "metallic", 0.0, 1.0))

    @property
    def alpha(self) -> float:
        """GGX width parameter, ``roughness**2``."""
        return self.roughness ** 2

    @property
    def f0(self) -> np.ndarray:
        """Spectral normal-incidence Fresnel reflectance (B,)."""
        return (1.0 - self.metallic) * self.specular_f0 + self.metallic * self.albedo

    @property
    def diffuse_albedo(self) -> np.ndarray:
        """Albedo of the diffuse lobe at normal incidence and view (B,)."""
        return (1.0 - self.metallic) * (1.0 - self.specular_f0) * self.albedo

    def _evaluate_valid(self, w_i, w_o, n, cos_i, cos_o):
        a2 = self.alpha ** 2
        h = w_i + w_o
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        cos_h = np.clip(_dot(n, h), 0.0, 1.0)
        cos_ih = np.clip(_dot(w_i, h), 0.0, 1.0)
        d = a2 / (np.pi * (1.0 + (a2 - 1.0) * cos_h ** 2) ** 2)

        def lam(c):
            return 0.5 * (np.sqrt(1.0 + a2 * (1.0 / (c * c) - 1.0)) - 1.0)

        g2 = 1.0 / (1.0 + lam(cos_i) + lam(cos_o))
        schlick = (1.0 - cos_ih) ** 5
        f0 = self.f0
        fresnel = f0[None, :] + (1.0 - f0)[None, :] * schlick[:, None]
        spec = fresnel * (d * g2 / (4.0 * cos_i * cos_o))[:, None]
        if self.metallic >= 1.0:
            return spec
        fd0 = self.specular_f0
        t_i = 1.0 - (fd0 + (1.0 - fd0) * (1.0 - cos_i) ** 5)
        t_o = 1.0 - (fd0 + (1.0 - fd0) * (1.0 - cos_o) ** 5)
        w_diffuse = t_i * t_o / (1.0 - fd0) if fd0 < 1.0 else np.zeros_like(t_i)
        diffuse = ((1.0 - self.metallic) / np.pi) * self.albedo
        return spec + w_diffuse[:, None] * diffuse[None, :]


@dataclass(frozen=True, eq=False)
class RPV(BrdfModel):
    """Rahman-Pinty-Verstraete model with Henyey-Greenstein phase and hotspot terms.

    Parameters
    ----------
    albedo : array_like (B,)
        Spectral amplitude rho_0 (the BRF of the model at k=1, theta_hg=0, rho_c=1).
    k : float
        Minnaert-like exponent (k < 1: bowl shape, brighter toward grazing; k > 1: bell).
    theta_hg : float
        Henyey-Greenstein asymmetry in (-1, 1); negative scatters backward (toward the sun).
    rho_c : float
        Hotspot parameter; ``rho_c < 1`` raises the BRDF by up to ``1 - rho_c`` relative at
        the backscatter direction ``w_o = w_i``.
    """

    albedo: np.ndarray
    k: float
    theta_hg: float
    rho_c: float

    _scalar_fields = ("k", "theta_hg", "rho_c")

    def __post_init__(self) -> None:
        object.__setattr__(self, "albedo", _spectral(self.albedo, "albedo"))
        object.__setattr__(self, "k", _scalar(self.k, "k", 0.0, lo_open=True))
        th = _scalar(self.theta_hg, "theta_hg")
        if not -1.0 < th < 1.0:
            raise ValueError(f"theta_hg must be in (-1, 1), got {th}")
        object.__setattr__(self, "theta_hg", th)
        object.__setattr__(self, "rho_c", _scalar(self.rho_c, "rho_c"))

    def _evaluate_valid(self, w_i, w_o, n, cos_i, cos_o):
        m = (cos_i * cos_o * (cos_i + cos_o)) ** (self.k - 1.0)
        cos_g = np.clip(_dot(w_i, w_o), -1.0, 1.0)
        th = self.theta_hg
        phase = (1.0 - th * th) / (1.0 + 2.0 * th * cos_g + th * th) ** 1.5
        t_i = (w_i - cos_i[:, None] * n) / cos_i[:, None]
        t_o = (w_o - cos_o[:, None] * n) / cos_o[:, None]
        big_g = np.linalg.norm(t_i - t_o, axis=1)
        hot = 1.0 + (1.0 - self.rho_c) / (1.0 + big_g)
        shape = m * phase * hot / np.pi
        return shape[:, None] * self.albedo[None, :]


_MODELS = {"Lambertian": Lambertian, "DiffuseGGX": DiffuseGGX, "RPV": RPV}


def model_from_dict(d: Mapping[str, Any], source: str | None = None) -> BrdfModel:
    """Build a model from its ``to_dict()`` form.

    Parameters
    ----------
    d : mapping
        ``{"type": "Lambertian" | "DiffuseGGX" | "RPV", "albedo": [...], ...}``.
    source : str, optional
        File the dict came from (e.g. truth.json), named in the error message.

    Raises
    ------
    InputError
        Unknown type, missing or invalid parameter.
    """
    if not isinstance(d, Mapping):
        raise InputError(source, f"a BRDF model must be a table, got {type(d).__name__}")
    kind = d.get("type")
    cls = _MODELS.get(kind) if isinstance(kind, str) else None  # type: ignore[arg-type]
    if cls is None:
        raise InputError(source, f"unknown BRDF model type {kind!r} "
                                 f"(expected one of {', '.join(_MODELS)})")
    names = ("albedo",) + cls._scalar_fields
    missing = [k for k in names if k not in d and not (cls is DiffuseGGX and k in
                                                        ("specular_f0", "metallic"))]
    if missing:
        raise InputError(source, f"{kind} model is missing {', '.join(missing)}")
    unknown = sorted(set(d) - set(names) - {"type"})
    if unknown:
        raise InputError(source, f"{kind} model has unknown keys {', '.join(unknown)}")
    try:
        return cls(**{k: d[k] for k in names if k in d})
    except (TypeError, ValueError) as exc:
        raise InputError(source, f"invalid {kind} model: {exc}") from None


@lru_cache(maxsize=8)
def _hemisphere_quadrature(n_mu: int, n_phi: int) -> tuple[np.ndarray, np.ndarray]:
    """Directions (n_mu * n_phi, 3) over the upper hemisphere and weights of
    ``integral g(w) cos(theta) dw``: Gauss-Legendre in mu = cos(theta), midpoint in phi."""
    x, w = np.polynomial.legendre.leggauss(n_mu)
    mu = 0.5 * (x + 1.0)
    w_mu = 0.5 * w
    phi = (np.arange(n_phi) + 0.5) * (2.0 * np.pi / n_phi)
    mu_g, phi_g = np.meshgrid(mu, phi, indexing="ij")
    s = np.sqrt(1.0 - mu_g ** 2)
    dirs = np.stack([s * np.cos(phi_g), s * np.sin(phi_g), mu_g], axis=-1).reshape(-1, 3)
    weights = (w_mu * mu)[:, None] * np.full((1, n_phi), 2.0 * np.pi / n_phi)
    dirs.setflags(write=False)
    return dirs, weights.reshape(-1)


def directional_hemispherical_reflectance(model: BrdfModel, theta_i_deg,
                                          n_mu: int = 192, n_phi: int = 192) -> np.ndarray:
    """Directional-hemispherical reflectance for incidence ``theta_i_deg``.

    ``rho(w_i) = integral over the hemisphere of f(w_i, w_o) cos(theta_o) dw_o``, by
    Gauss-Legendre quadrature in ``mu = cos(theta_o)`` and the midpoint rule in azimuth. By
    reciprocity it is also the hemispherical-directional reflectance seen from ``theta_i_deg``
    under a uniform sky.

    Returns (B,) for a scalar angle, (T, B) for an array of T angles.
    """
    dirs, weights = _hemisphere_quadrature(int(n_mu), int(n_phi))
    thetas = np.radians(np.atleast_1d(np.asarray(theta_i_deg, dtype=np.float64)))
    n = np.array([0.0, 0.0, 1.0])
    out = np.empty((thetas.size, model.bands))
    per_call = max(1, 400_000 // dirs.shape[0])  # incidence angles evaluated together
    for k0 in range(0, thetas.size, per_call):
        t = thetas[k0:k0 + per_call]
        w_i = np.repeat(np.stack([np.sin(t), np.zeros_like(t), np.cos(t)], axis=-1),
                        dirs.shape[0], axis=0)
        f = model.evaluate(w_i, np.tile(dirs, (t.size, 1)), n)
        out[k0:k0 + t.size] = np.einsum("j,kjb->kb", weights, f.reshape(t.size, -1, model.bands))
    return out[0] if np.ndim(theta_i_deg) == 0 else out
