# SPDX-License-Identifier: GPL-3.0-or-later
"""``spectral_brdf_measured``: a Mitsuba 3 BSDF plugin (Python) that renders a measured
spectral BRDF table itself (docs/EXPORT.md).

Register it, then load scenes that use it::

    import mitsuba as mi
    mi.set_variant("scalar_spectral")
    from spectral_brdf.core.export import mitsuba_measured
    mitsuba_measured.register()
    scene = mi.load_file("spectral_brdf_measured.xml")

``<bsdf type="spectral_brdf_measured"><string name="filename" value="<slug>.measured.npz"/>
</bsdf>``; the file (written by ``spectral-brdf export --format mitsuba``) holds the table
with every empty cell filled from the fit (:func:`measured_table`).

* **Evaluation**: trilinear interpolation of the filled table between the cell centres in
  (theta_i, theta_o, phi_o) (clamped to the first and last centre in theta, periodic in
  phi_o), then linear interpolation between bands at the path's wavelengths (the end bands
  held outside the table's range, as the project's colour conversion does). At a cell centre
  the value is the cell's mean (or the fit there, for an empty cell). Zero below the horizon.
* **Directions**: Mitsuba's ``si.wi`` (toward the camera) is the table's ``w_o`` (toward the
  sensor) and the BSDF's ``wo`` (toward the light) is the table's ``w_i`` (toward the sun), in
  the shading frame (``phi_o`` is measured from the light's azimuth); radiance transport.
* **Sampling** from the fit: a one-sample mixture of the fit's GGX lobe (visible normals of
  ``alpha = roughness**2`` from ``si.wi``, mirrored; Mitsuba's ``MicrofacetDistribution``)
  with probability ``q`` and a cosine-weighted hemisphere otherwise; ``pdf = q pdf_GGX +
  (1 - q) cos/pi`` and the weight is ``f cos / pdf`` (unbiased for any table). ``q`` is the
  fit's specular share at normal incidence, ``f0 / (f0 + (1 - metallic)(1 - f0) albedo)``
  (band means), kept in [0.05, 0.95] so the cosine part covers what the table holds beyond
  the fit; 0 for a Lambertian or RPV fit (cosine sampling only). :func:`sampling_lobe`.
* Works in every variant whose spectra are 4 wavelengths (``scalar_spectral``) or RGB
  (``scalar_rgb``: the table is then evaluated at 612, 549 and 465 nm, Rec.709 primaries'
  dominant wavelengths: a rough preview only). Scalar variants only (per-call numpy).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["PLUGIN_NAME", "measured_table", "write_measured_table", "MeasuredTable", "sampling_lobe",
           "register"]

PLUGIN_NAME = "spectral_brdf_measured"
_RGB_NM = (612.0, 549.0, 465.0)


def measured_table(table, model) -> dict:
    """The plugin's arrays of a brdf.npz table and its fitted ``model``: ``brdf`` (I, T, P, B)
    float32, the cell mean where measured (samples and a finite mean) and the model at the
    cell centre elsewhere; ``measured`` (I, T, P); the cell-centre nodes in degrees."""
    from .common import local_direction, measured_mask

    ti = np.asarray(table["theta_i_edges_deg"], dtype=np.float64)
    to = np.asarray(table["theta_o_edges_deg"], dtype=np.float64)
    po = np.asarray(table["phi_o_edges_deg"], dtype=np.float64)
    ci, co, cp = (0.5 * (e[1:] + e[:-1]) for e in (ti, to, po))
    ok = measured_mask(table)
    gi, go, gp = np.meshgrid(np.radians(ci), np.radians(co), np.radians(cp), indexing="ij")
    w_i = local_direction(gi, np.zeros_like(gi)).reshape(-1, 3)
    w_o = local_direction(go, gp).reshape(-1, 3)
    fit = model.evaluate(w_i, w_o, np.array([0.0, 0.0, 1.0])).reshape(ok.shape + (-1,))
    brdf = np.where(ok[..., None], np.asarray(table["mean"], dtype=np.float64), fit)
    return {"wavelengths_nm": np.asarray(table["wavelengths_nm"], dtype=np.float64),
            "theta_i_nodes_deg": ci, "theta_o_nodes_deg": co, "phi_o_nodes_deg": cp,
            "brdf": brdf.astype(np.float32), "measured": ok}


def write_measured_table(path, arrays: dict, *, material_name: str, model) -> None:
    """Write the plugin's ``.measured.npz`` atomically (no pickles)."""
    from ..io.atomic import atomic_output

    with atomic_output(path) as (tmp,):
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays, material_name=np.array(material_name),
                                fit_model=np.array(json.dumps(model.to_dict())),
                                units=np.array("brdf: 1/sr; angles: degrees; wavelengths: nm"))


class MeasuredTable:
    """A loaded ``.measured.npz``: ``value(theta_i_rad, theta_o_rad, phi_o_rad, wavelengths_nm)``."""

    def __init__(self, path):
        p = Path(path)
        try:
            with np.load(p, allow_pickle=False) as z:
                self.wavelengths_nm = np.asarray(z["wavelengths_nm"], dtype=np.float64)
                self.nodes = [np.radians(np.asarray(z[k], dtype=np.float64)) for k in
                              ("theta_i_nodes_deg", "theta_o_nodes_deg", "phi_o_nodes_deg")]
                self.brdf = np.asarray(z["brdf"], dtype=np.float64)
                self.measured = np.asarray(z["measured"], dtype=bool)
                self.material_name = str(z["material_name"])
                self.fit_model = json.loads(str(z["fit_model"])) if "fit_model" in z.files else None
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(p, f"is not a spectral_brdf_measured table ({exc})") from None

    @staticmethod
    def _clamped(nodes, x):
        """(lo index, hi index, weight of hi) of linear interpolation, clamped at the ends."""
        if x <= nodes[0]:
            return 0, 0, 0.0
        if x >= nodes[-1]:
            n = nodes.size - 1
            return n, n, 0.0
        k = int(np.searchsorted(nodes, x, side="right")) - 1
        return k, k + 1, float((x - nodes[k]) / (nodes[k + 1] - nodes[k]))

    def _periodic(self, x):
        nodes = self.nodes[2]
        n = nodes.size
        step = 2.0 * math.pi / n
        u = (x % (2.0 * math.pi) - nodes[0]) / step  # uniform phi_o bins
        k = int(math.floor(u))
        return k % n, (k + 1) % n, float(u - k)

    def spectrum(self, theta_i, theta_o, phi_o) -> np.ndarray:
        """The interpolated BRDF (B,) at the table's bands, 1/sr."""
        i0, i1, wi = self._clamped(self.nodes[0], theta_i)
        t0, t1, wt = self._clamped(self.nodes[1], theta_o)
        p0, p1, wp = self._periodic(phi_o)
        out = np.zeros(self.wavelengths_nm.size)
        for i, a in ((i0, 1.0 - wi), (i1, wi)):
            for t, b in ((t0, 1.0 - wt), (t1, wt)):
                for p, c in ((p0, 1.0 - wp), (p1, wp)):
                    w = a * b * c
                    if w:
                        out += w * self.brdf[i, t, p]
        return out

    def value(self, theta_i, theta_o, phi_o, wavelengths_nm) -> np.ndarray:
        """The BRDF at the given wavelengths (nm), 1/sr (linear between bands, ends held)."""
        return np.interp(np.asarray(wavelengths_nm, dtype=np.float64), self.wavelengths_nm,
                         self.spectrum(theta_i, theta_o, phi_o))


def sampling_lobe(model_dict) -> tuple[float, float]:
    """(q, alpha): the GGX share of the plugin's sampling mixture and the lobe's width, from
    the fit's ``to_dict()`` (module docstring); (0, 1) without a GGX lobe."""
    from ..brdf_models import DiffuseGGX, model_class

    if not model_dict or model_class(model_dict.get("type")) is not DiffuseGGX:
        return 0.0, 1.0
    albedo = float(np.mean(model_dict["albedo"]))
    metallic = float(model_dict.get("metallic", 0.0))
    f0_dielectric = float(model_dict.get("specular_f0", 0.04))
    f0 = (1.0 - metallic) * f0_dielectric + metallic * albedo
    diffuse = (1.0 - metallic) * (1.0 - f0_dielectric) * albedo
    if f0 <= 0.0:
        return 0.0, 1.0
    q = min(0.95, max(0.05, f0 / (f0 + diffuse))) if f0 + diffuse > 0 else 0.95
    return q, max(1e-3, float(model_dict["roughness"]) ** 2)


def register() -> None:
    """Register ``spectral_brdf_measured`` with Mitsuba 3 (a variant must be set first)."""
    import mitsuba as mi

    if mi.variant() is None:
        raise RuntimeError("set a Mitsuba variant (mi.set_variant('scalar_spectral')) first")

    class SpectralBrdfMeasured(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            name = props["filename"]
            resolver = mi.file_resolver() if hasattr(mi, "file_resolver") else mi.Thread.thread().file_resolver()
            resolved = resolver.resolve(str(name))
            self.table = MeasuredTable(str(resolved))
            self.m_flags = mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide
            self.m_components = [self.m_flags]
            self._spectral = mi.is_spectral
            self.q, alpha = sampling_lobe(self.table.fit_model)
            self.lobe = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, alpha, True)

        def _f(self, si, wo):
            # si.wi: toward the camera = the table's w_o; wo: toward the light = its w_i.
            cam, light = si.wi, wo
            if cam[2] <= 0.0 or light[2] <= 0.0:
                return None, 0.0
            theta_i = math.acos(min(1.0, float(light[2])))
            theta_o = math.acos(min(1.0, float(cam[2])))
            phi_o = math.atan2(float(cam[1]), float(cam[0])) - math.atan2(float(light[1]), float(light[0]))
            wl = [float(w) for w in si.wavelengths] if self._spectral else _RGB_NM
            return self.table.value(theta_i, theta_o, phi_o, wl), float(light[2])

        def eval(self, ctx, si, wo, active=True):
            f, cos_light = self._f(si, wo)
            return mi.Spectrum(*(f * cos_light).tolist()) if cos_light > 0 else mi.Spectrum(0.0)

        def pdf(self, ctx, si, wo, active=True):
            if si.wi[2] <= 0.0 or wo[2] <= 0.0:
                return 0.0
            p = (1.0 - self.q) * mi.warp.square_to_cosine_hemisphere_pdf(wo)
            if self.q > 0.0:
                h = si.wi + wo
                norm = math.sqrt(float(h[0]) ** 2 + float(h[1]) ** 2 + float(h[2]) ** 2)
                if norm > 0.0:
                    h = h / norm
                    cos_oh = float(wo[0] * h[0] + wo[1] * h[1] + wo[2] * h[2])
                    if cos_oh > 0.0:
                        p += self.q * float(self.lobe.pdf(si.wi, h)) / (4.0 * cos_oh)
            return float(p)

        def eval_pdf(self, ctx, si, wo, active=True):
            return self.eval(ctx, si, wo, active), self.pdf(ctx, si, wo, active)

        def sample(self, ctx, si, sample1, sample2, active=True):
            bs = mi.BSDFSample3f()
            if si.wi[2] <= 0.0:
                return bs, mi.Spectrum(0.0)
            if sample1 < self.q:
                m, _ = self.lobe.sample(si.wi, sample2)
                wo = mi.reflect(si.wi, m)
            else:
                wo = mi.warp.square_to_cosine_hemisphere(sample2)
            bs.wo = wo
            bs.eta = 1.0
            bs.sampled_type = int(mi.BSDFFlags.GlossyReflection)
            bs.sampled_component = 0
            bs.pdf = self.pdf(ctx, si, wo)
            if bs.pdf <= 0.0 or wo[2] <= 0.0:
                bs.pdf = 0.0
                return bs, mi.Spectrum(0.0)
            f, cos_light = self._f(si, wo)
            return bs, mi.Spectrum(*(f * cos_light / bs.pdf).tolist())

        def traverse(self, callback):
            pass

        def to_string(self):
            return f"SpectralBrdfMeasured[{self.table.material_name}]"

    mi.register_bsdf(PLUGIN_NAME, lambda props: SpectralBrdfMeasured(props))
