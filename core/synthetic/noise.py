# SPDX-License-Identifier: GPL-3.0-or-later
"""Sensor noise of the synthetic push-broom swaths.

Model, per pixel and band, in photo-electrons (``e(b) = electrons_per_unit_reflectance *
response(b)``, ``response`` lower at the band edges):

* signal ``S = R e(b)``; shot noise Poisson, approximated by a Gaussian of variance ``S``
  (S is hundreds of electrons or more for every reflectance the scene has);
* detector gain non-uniformity ``g(col, b) ~ N(1, column_gain_sd)``, fixed for a swath (a
  push-broom line is one detector row, so each column-band element keeps its gain along the
  whole swath: faint stripes along track);
* read noise, Gaussian of ``read_noise_electrons``;
* back to reflectance, ``R' = (g S + sqrt(g^2 S + read^2) z) / e(b)``, then quantised to
  uint16 ``round(R' * 10000)`` clipped to 0..65535.

So ``E[R'] = g R`` and ``Var[R'] = (g^2 R e + read^2) / e^2``; the band-dependent SNR at
reflectance R is ``g R e / sqrt(g^2 R e + read^2)``. With ``noise=False`` only the
quantisation remains.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

REFLECTANCE_SCALE = 10000.0
DN_MAX = 65535


@dataclass(frozen=True, eq=False)
class NoiseModel:
    """Noise of one swath: ``electrons`` (B,), ``read_e``, ``gain`` (samples, B)."""

    electrons: np.ndarray
    read_e: float
    gain: np.ndarray
    enabled: bool = True

    @classmethod
    def for_swath(cls, config, swath_index: int) -> "NoiseModel":
        """The noise model of swath ``swath_index`` (its column gains drawn from the seed)."""
        electrons = config.electrons_per_unit_reflectance * config.response()
        rng = np.random.default_rng([int(config.seed), 0x6A1, int(swath_index)])
        gain = 1.0 + config.column_gain_sd * rng.standard_normal((config.samples, config.bands))
        return cls(electrons=electrons, read_e=float(config.read_noise_electrons), gain=gain,
                   enabled=bool(config.noise))

    def sigma(self, reflectance, cols=None) -> np.ndarray:
        """Standard deviation (reflectance units) of the noisy value of ``reflectance``
        (..., B) at detector columns ``cols`` (broadcast to its leading axes; None: gain 1)."""
        r = np.asarray(reflectance, dtype=np.float64)
        g = 1.0 if cols is None else self.gain[np.asarray(cols)]
        s = np.maximum(r, 0.0) * self.electrons
        return np.sqrt(g * g * s + self.read_e ** 2) / self.electrons

    def snr(self, reflectance) -> np.ndarray:
        """Signal-to-noise ratio per band (B,) at a reflectance (unit gain)."""
        s = float(reflectance) * self.electrons
        return s / np.sqrt(s + self.read_e ** 2)

    def apply_dn(self, reflectance: np.ndarray, rng: np.random.Generator,
                 buffers: dict | None = None) -> np.ndarray:
        """Noisy uint16 DN ``round(R' * 10000)`` of a non-negative (rows, samples, B) block,
        the same numbers as ``quantise(apply(...))`` with fewer passes over memory.
        ``buffers`` (a dict kept by the caller) lets consecutive chunks reuse scratch arrays.
        """
        r = np.asarray(reflectance, dtype=np.float32)
        if not self.enabled:
            return quantise(r)
        k = REFLECTANCE_SCALE
        g = self.gain
        gain_dn = (g * k).astype(np.float32)
        var_a = (g * g / self.electrons[None, :] * k * k).astype(np.float32)
        var_b = ((self.read_e / self.electrons) ** 2 * k * k).astype(np.float32)
        z = _scratch(buffers, "z", r.shape)
        rng.standard_normal(dtype=np.float32, out=z)
        t = _scratch(buffers, "t", r.shape)
        np.multiply(r, var_a, out=t)
        t += var_b
        np.sqrt(t, out=t)
        t *= z
        np.multiply(r, gain_dn, out=z)
        t += z
        t += np.float32(0.5)
        np.clip(t, 0.0, DN_MAX, out=t)
        return t.astype(np.uint16)

    def apply(self, reflectance: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy reflectance of a (rows, samples, B) block (float32). Identity when disabled."""
        r = np.asarray(reflectance, dtype=np.float32)
        if not self.enabled:
            return r
        g = self.gain.astype(np.float32)
        # in reflectance units: mean g R, variance g^2 R / e + (read / e)^2
        a = (g * g / self.electrons[None, :]).astype(np.float32)
        b = ((self.read_e / self.electrons) ** 2).astype(np.float32)
        var = np.maximum(r, np.float32(0.0)) * a
        var += b
        np.sqrt(var, out=var)
        var *= rng.standard_normal(r.shape, dtype=np.float32)
        out = r * g
        out += var
        return out


def _scratch(buffers: dict | None, key: str, shape) -> np.ndarray:
    if buffers is None:
        return np.empty(shape, dtype=np.float32)
    buf = buffers.get(key)
    if buf is None or buf.shape != tuple(shape):
        buf = buffers[key] = np.empty(shape, dtype=np.float32)
    return buf


def quantise(reflectance: np.ndarray) -> np.ndarray:
    """uint16 digital numbers ``round(R * 10000)`` (halves up), clipped to 0..65535."""
    dn = np.multiply(reflectance, np.float32(REFLECTANCE_SCALE), dtype=np.float32)
    dn += np.float32(0.5)
    np.clip(dn, 0.0, DN_MAX, out=dn)
    return dn.astype(np.uint16)
