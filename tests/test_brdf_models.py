# SPDX-License-Identifier: GPL-3.0-or-later
"""The analytic BRDF models: values, reciprocity, frame independence, energy, lobe positions."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spectral_brdf.core import brdf_models
from spectral_brdf.core.brdf_models import (
    RPV,
    DiffuseGGX,
    Lambertian,
    directional_hemispherical_reflectance,
    model_from_dict,
)
from spectral_brdf.core.errors import InputError

ALBEDO = np.array([0.05, 0.2, 0.45, 0.8])

MODELS = [
    Lambertian(ALBEDO),
    DiffuseGGX(ALBEDO, roughness=0.35, specular_f0=0.04, metallic=0.0),
    DiffuseGGX(ALBEDO, roughness=0.5, specular_f0=0.04, metallic=1.0),
    DiffuseGGX(ALBEDO, roughness=0.6, specular_f0=0.05, metallic=0.3),
    RPV(ALBEDO, k=0.72, theta_hg=-0.18, rho_c=0.4),
    RPV(ALBEDO, k=1.15, theta_hg=0.12, rho_c=1.3),
]
IDS = ["lambert", "ggx-dielectric", "ggx-metal", "ggx-blend", "rpv-back", "rpv-forward"]


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _random_upper(rng, n, normal):
    """Random unit vectors in the hemisphere around ``normal`` (N, 3), away from grazing."""
    v = _unit(rng.normal(size=(n, 3)))
    v = np.where((v @ normal)[:, None] < 0, -v, v)
    v = _unit(v + 0.15 * normal)
    return v


def _local_dir(theta_deg, phi_deg):
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t) * np.ones_like(p)], -1)


def test_lambert_value_and_zero_below_horizon():
    m = Lambertian(ALBEDO)
    n = np.array([[0.0, 0.0, 1.0]] * 3)
    w_i = np.array([[0.3, 0.1, 0.9], [0.3, 0.1, 0.9], [0.3, 0.1, -0.2]])
    w_o = np.array([[-0.5, 0.2, 0.7], [0.0, 0.9, -0.1], [0.0, 0.0, 1.0]])
    f = m.evaluate(_unit(w_i), _unit(w_o), n)
    assert f.shape == (3, 4)
    np.testing.assert_allclose(f[0], ALBEDO / np.pi, rtol=0, atol=1e-15)
    assert np.all(f[1:] == 0.0)  # view below the surface; sun below the surface


@pytest.mark.parametrize("model", MODELS, ids=IDS)
def test_helmholtz_reciprocity(model):
    rng = np.random.default_rng(1)
    n = _unit(rng.normal(size=(500, 3)))
    w_i = np.array([_random_upper(rng, 1, nn)[0] for nn in n])
    w_o = np.array([_random_upper(rng, 1, nn)[0] for nn in n])
    f_io = model.evaluate(w_i, w_o, n)
    f_oi = model.evaluate(w_o, w_i, n)
    assert np.all(f_io > 0)
    np.testing.assert_allclose(f_io, f_oi, rtol=1e-12, atol=0)


@pytest.mark.parametrize("model", MODELS, ids=IDS)
def test_frame_independence(model):
    rng = np.random.default_rng(2)
    n = _unit(rng.normal(size=(400, 3)))
    w_i = np.array([_random_upper(rng, 1, nn)[0] for nn in n])
    w_o = np.array([_random_upper(rng, 1, nn)[0] for nn in n])
    rot = Rotation.random(random_state=7).as_matrix()
    f = model.evaluate(w_i, w_o, n)
    f_rot = model.evaluate(w_i @ rot.T, w_o @ rot.T, n @ rot.T)
    np.testing.assert_allclose(f_rot, f, rtol=1e-10, atol=1e-14)


def test_lambert_directional_hemispherical_reflectance_is_albedo():
    for theta in (0.0, 35.0, 70.0, 85.0):
        rho = directional_hemispherical_reflectance(Lambertian(ALBEDO), theta)
        np.testing.assert_allclose(rho, ALBEDO, rtol=1e-10)


@pytest.mark.parametrize("roughness", [0.2, 0.35, 0.6, 1.0])
@pytest.mark.parametrize("metallic", [0.0, 1.0])
def test_ggx_directional_hemispherical_reflectance_at_most_one(roughness, metallic):
    model = DiffuseGGX(np.ones(1), roughness=roughness, specular_f0=0.04, metallic=metallic)
    rho = np.array([directional_hemispherical_reflectance(model, t, n_mu=256, n_phi=256)[0]
                    for t in (0.0, 30.0, 60.0, 75.0, 85.0, 89.0)])
    assert np.all(rho <= 1.0), rho
    # Energy is not lost wholesale: a white dielectric reflects most light near normal incidence
    if metallic == 0.0:
        assert rho[0] > 0.9


def test_rpv_directional_hemispherical_reflectance_at_most_one_for_natural_parameters():
    # RPV is empirical and not energy-conserving for any albedo; with vegetation-like
    # parameters and a bright NIR canopy albedo (0.4) it stays below one up to 80 degrees
    # of incidence (at 89 degrees the k < 1 bowl term diverges).
    model = RPV(np.array([0.4]), k=0.72, theta_hg=-0.18, rho_c=0.4)
    rho = np.array([directional_hemispherical_reflectance(model, t)[0]
                    for t in (0.0, 30.0, 60.0, 80.0)])
    assert np.all(rho < 1.0), rho
    assert np.all(np.diff(rho) > 0)  # k < 1: brighter toward grazing incidence


def test_rpv_reduces_to_lambert():
    rng = np.random.default_rng(3)
    n = np.array([0.0, 0.0, 1.0])
    w_i = _random_upper(rng, 200, n)
    w_o = _random_upper(rng, 200, n)
    np.testing.assert_allclose(RPV(ALBEDO, 1.0, 0.0, 1.0).evaluate(w_i, w_o, n),
                               Lambertian(ALBEDO).evaluate(w_i, w_o, n), rtol=1e-14)


def test_ggx_peak_at_mirror_direction():
    model = DiffuseGGX(np.array([0.9]), roughness=0.25, specular_f0=0.04, metallic=1.0)
    theta_i = 40.0
    w_i = _local_dir(np.array(theta_i), np.array(0.0))
    th, ph = np.meshgrid(np.arange(0.0, 89.0, 0.25), np.arange(0.0, 360.0, 0.5), indexing="ij")
    w_o = _local_dir(th.ravel(), ph.ravel())
    f = model.evaluate(w_i, w_o, np.array([0.0, 0.0, 1.0]))[:, 0]
    k = int(np.argmax(f))
    assert ph.ravel()[k] == pytest.approx(180.0)
    assert th.ravel()[k] == pytest.approx(theta_i, abs=1.0)
    # Microfacet distribution alone peaks exactly where the half vector is the normal
    mirror = _local_dir(np.array(theta_i), np.array(180.0))
    off = _local_dir(np.array(theta_i + 10.0), np.array(180.0))
    assert model.evaluate(w_i, mirror, [0, 0, 1])[0, 0] > 3 * model.evaluate(w_i, off, [0, 0, 1])[0, 0]


def test_rpv_hotspot_at_backscatter_in_local_frame():
    """theta_hg < 0, rho_c < 1: the maximum is at w_o = w_i, i.e. phi_o = 0 of DESIGN.md."""
    model = RPV(np.array([0.3]), k=0.9, theta_hg=-0.2, rho_c=0.3)
    theta_i = 35.0
    # world vectors: a tilted normal and a sun; build the DESIGN.md local frame from them
    n = _unit(np.array([0.2, -0.3, 0.93]))
    e, a = np.radians(54.62), np.radians(137.51)
    w_i = np.array([np.cos(e) * np.sin(a), np.cos(e) * np.cos(a), np.sin(e)])
    x = _unit(w_i - (w_i @ n) * n)
    y = np.cross(n, x)
    theta_i = np.degrees(np.arccos(w_i @ n))
    th, ph = np.meshgrid(np.arange(0.0, 80.0, 0.5), np.arange(0.0, 360.0, 1.0), indexing="ij")
    loc = _local_dir(th.ravel(), ph.ravel())
    w_o = loc[:, :1] * x + loc[:, 1:2] * y + loc[:, 2:] * n
    f = model.evaluate(w_i, w_o, n)[:, 0]
    k = int(np.argmax(f))
    assert ph.ravel()[k] == 0.0
    assert th.ravel()[k] == pytest.approx(theta_i, abs=0.5)
    f_back = model.evaluate(w_i, w_i, n)[0, 0]
    f_mirror = model.evaluate(w_i, 2 * (w_i @ n) * n - w_i, n)[0, 0]
    assert f_back > 1.25 * f_mirror  # theta_i = 14.8 deg here: mirror is only 29.5 deg away
    # forward scattering (theta_hg > 0) moves the maximum to the forward side (phi_o = 180)
    fwd = RPV(np.array([0.3]), k=1.0, theta_hg=0.3, rho_c=1.0).evaluate(w_i, w_o, n)[:, 0]
    assert ph.ravel()[int(np.argmax(fwd))] == 180.0


def test_hand_computed_values():
    # GGX at normal incidence and view: h = n, D = 1/(pi alpha^2), Lambda = 0, F = f0;
    # roughness 0.5 -> alpha 0.25 -> D = 5.09296; spec = 0.04 D / 4 = 0.0509296;
    # diffuse = (1 - 0.04) 0.5 / pi = 0.1527887
    n = np.array([0.0, 0.0, 1.0])
    f = DiffuseGGX(np.array([0.5]), 0.5, 0.04, 0.0).evaluate(n, n, n)[0, 0]
    assert f == pytest.approx(0.0509296 + 0.1527887, abs=1e-7)
    # RPV from its angular form (Rahman et al. 1993): theta_i=30, theta_o=20, phi_o=60 (local)
    # M = (cos30 cos20 (cos30 + cos20))^(k-1), cos g = cos30 cos20 + sin30 sin20 cos60,
    # G^2 = tan^2 30 + tan^2 20 - 2 tan30 tan20 cos60.
    k, th, rc, rho0 = 0.8, -0.15, 0.6, 0.25
    ti, to, po = np.radians(30.0), np.radians(20.0), np.radians(60.0)
    m = (np.cos(ti) * np.cos(to) * (np.cos(ti) + np.cos(to))) ** (k - 1)
    cg = np.cos(ti) * np.cos(to) + np.sin(ti) * np.sin(to) * np.cos(po)
    hg = (1 - th ** 2) / (1 + 2 * th * cg + th ** 2) ** 1.5
    g = np.sqrt(np.tan(ti) ** 2 + np.tan(to) ** 2 - 2 * np.tan(ti) * np.tan(to) * np.cos(po))
    expected = rho0 / np.pi * m * hg * (1 + (1 - rc) / (1 + g))
    got = RPV(np.array([rho0]), k, th, rc).evaluate(
        _local_dir(np.array(30.0), np.array(0.0)), _local_dir(np.array(20.0), np.array(60.0)), n)
    assert got[0, 0] == pytest.approx(expected, rel=1e-12)
    # the same number worked by hand: M = 1.46953^-0.2 = 0.92591, cos g = 0.89930,
    # F_HG = 0.9775 / 0.75271^1.5 = 1.49684, G = 0.50564, H = 1 + 0.4 / 1.50564 = 1.26567,
    # f = 0.25/pi * 0.92591 * 1.49684 * 1.26567 = 0.13959
    assert got[0, 0] == pytest.approx(0.13959, abs=1e-5)


@pytest.mark.parametrize("model", MODELS, ids=IDS)
def test_dict_round_trip_through_json(model):
    d = json.loads(json.dumps(model.to_dict()))
    back = model_from_dict(d)
    assert type(back) is type(model)
    assert back == model
    rng = np.random.default_rng(4)
    n = np.array([0.0, 0.0, 1.0])
    w_i, w_o = _random_upper(rng, 50, n), _random_upper(rng, 50, n)
    np.testing.assert_array_equal(back.evaluate(w_i, w_o, n), model.evaluate(w_i, w_o, n))


def test_model_from_dict_errors_name_the_file():
    with pytest.raises(InputError, match=r"^truth.json: unknown BRDF model type 'Phong'"):
        model_from_dict({"type": "Phong", "albedo": [0.1]}, source="truth.json")
    with pytest.raises(InputError, match="missing k"):
        model_from_dict({"type": "RPV", "albedo": [0.1], "theta_hg": 0.0, "rho_c": 1.0},
                        source="truth.json")
    with pytest.raises(InputError, match="roughness"):
        model_from_dict({"type": "DiffuseGGX", "albedo": [0.1], "roughness": 0.0},
                        source="truth.json")


# --------------------------------------------------------------------------------------------
# The registry (core.brdf_models.MODELS): what every model carries


@pytest.mark.parametrize("key", list(brdf_models.MODELS))
def test_every_registered_model_carries_its_key_bounds_and_round_trip(key):
    cls = brdf_models.MODELS[key]
    assert cls.key == key and brdf_models.model_class(key) is cls
    assert brdf_models.model_class(cls.__name__) is cls  # older files: the class name
    names = [p.name for p in cls.shape_parameters]
    assert names == list(cls._scalar_fields)
    for p in cls.shape_parameters:
        assert p.lower < p.upper
        assert all(p.lower <= s <= p.upper for s in p.starts), p
    # the fit bounds are valid parameters of the model, and the JSON form names the key
    for corner in ("lower", "upper"):
        model = cls(albedo=[0.2, 0.4], **{p.name: getattr(p, corner)
                                          for p in cls.shape_parameters})
        d = json.loads(json.dumps(model.to_dict()))
        assert d["type"] == key
        assert model_from_dict(d) == model
        old = dict(d, type=cls.__name__)
        assert model_from_dict(old) == model


def test_registry_keys_are_the_fitters_and_unknown_names_are_refused():
    from spectral_brdf.core.fitting import MODEL_NAMES

    assert set(MODEL_NAMES) == {"diffuse_ggx", "rpv", "lambertian"} == set(brdf_models.MODELS)
    with pytest.raises(InputError, match=r"^fit.json: unknown BRDF model type 'phong' "
                                         r"\(expected one of lambertian, diffuse_ggx, rpv\)"):
        brdf_models.model_class("phong", source="fit.json")


def test_to_principled_of_each_model():
    wl = np.arange(400.0, 1000.0, 10.0)
    grey = np.full(wl.size, 0.3)
    # f0 = 0.04 is IOR 1.5 at Specular IOR Level 0.5: (1 + 0.2) / (1 - 0.2)
    p = DiffuseGGX(grey, roughness=0.5, specular_f0=0.04, metallic=0.0).to_principled(wl)
    assert p.model_name == "diffuse_ggx"
    assert (p.metallic, p.roughness, p.specular_ior_level) == (0.0, 0.5, 0.5)
    assert p.ior == pytest.approx(1.5, rel=1e-12)
    np.testing.assert_allclose(p.base_colour, 0.3, rtol=1e-12)
    # a grey Lambertian's hemispherical albedo is its albedo; no specular
    q = Lambertian(grey).to_principled(wl)
    assert (q.metallic, q.roughness, q.ior, q.specular_ior_level) == (0.0, 1.0, 1.5, 0.0)
    np.testing.assert_allclose(q.albedo_colour, 0.3, rtol=1e-9)
    assert DiffuseGGX(grey, 0.5, specular_f0=0.0).to_principled(wl).specular_ior_level == 0.0
    with pytest.raises(ValueError, match="no Principled BSDF equivalent of a RPV"):
        RPV(grey, 0.8, -0.1, 0.7).to_principled(wl)
