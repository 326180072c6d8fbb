# SPDX-License-Identifier: GPL-3.0-or-later
"""core.lobes: the lobe viewer's geometry against a table of known values (no Blender)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spectral_brdf.core import lobes
from spectral_brdf.core.brdf_models import Lambertian

T, P = 6, 8
WL = np.linspace(500.0, 700.0, 5)


def table(seed=0, wl=WL):
    rng = np.random.default_rng(seed)
    count = (rng.uniform(size=(2, T, P)) < 0.4).astype(np.int64) * rng.integers(1, 9, (2, T, P))
    count[1] = 0
    count[1, 2, 3] = 5  # the second range: one cell
    mean = rng.uniform(0.01, 0.5, (2, T, P, wl.size)).astype(np.float32)
    mean[count == 0] = 0.0
    return {"wavelengths_nm": wl, "theta_i_edges_deg": np.array([0.0, 30.0, 60.0]),
            "theta_o_edges_deg": np.linspace(0.0, 90.0, T + 1),
            "phi_o_edges_deg": np.linspace(0.0, 360.0, P + 1), "count": count, "mean": mean}


def _edges(face_sizes, face_vertices):
    starts = np.concatenate([[0], np.cumsum(face_sizes)[:-1]])
    out = []
    for s, k in zip(starts, face_sizes):
        f = face_vertices[s:s + k]
        out += [(int(f[j]), int(f[(j + 1) % k])) for j in range(k)]
    return out


def test_grid_vertices_are_the_bin_centres_and_faces_point_out():
    d, fs, fv = lobes.hemisphere_grid(np.linspace(0, 90, T + 1), np.linspace(0, 360, P + 1))
    assert d.shape == (T * P + 1, 3)
    t, p = 3, 5
    theta, phi = math.radians(7.5 + 15 * t), math.radians(22.5 + 45 * p)
    np.testing.assert_allclose(d[t * P + p], [math.sin(theta) * math.cos(phi),
                                              math.sin(theta) * math.sin(phi), math.cos(theta)])
    np.testing.assert_allclose(d[-1], [0, 0, 1])
    assert list(fs) == [4] * ((T - 1) * P) + [3] * P
    edges = _edges(fs, fv)
    # consistently oriented: every directed edge once; inner edges also reversed
    assert len(set(edges)) == len(edges)
    boundary = [e for e in edges if (e[1], e[0]) not in set(edges)]
    assert len(boundary) == P and all(a // P == T - 1 and b // P == T - 1 for a, b in boundary)
    starts = np.concatenate([[0], np.cumsum(fs)[:-1]])
    for s, k in zip(starts, fs):
        q = d[fv[s:s + k]]
        normal = np.cross(q[1] - q[0], q[2] - q[0])
        assert normal @ q.mean(axis=0) > 0


def test_lobe_values_are_the_table_and_the_fit_fills_the_rest():
    tab = table()
    albedo = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    ls = lobes.build_lobes(tab, Lambertian(albedo), size_m=2.0)
    assert [lo.range_index for lo in ls.lobes] == [0, 1]
    assert ls.bands == 5 and ls.first_nm == 500.0 and ls.step_nm == 50.0
    lo = ls.lobes[0]
    ok = tab["count"][0].reshape(-1) > 0
    np.testing.assert_array_equal(lo.measured[:-1], ok)
    np.testing.assert_allclose(lo.values[:-1][ok], tab["mean"][0].reshape(-1, 5)[ok])
    np.testing.assert_allclose(lo.values[:-1][~ok], np.broadcast_to(albedo / math.pi, (int((~ok).sum()), 5)))
    ring = ok[:P]
    c = tab["count"][0, 0][ring]
    np.testing.assert_allclose(lo.values[-1], (tab["mean"][0, 0][ring] * c[:, None]).sum(0) / c.sum(),
                               rtol=1e-6)
    assert lo.theta_i_deg == 15.0 and ls.lobes[1].theta_i_range_deg == (30.0, 60.0)
    # the scale: the largest value (any band, or luminance) is size_m long
    top = max(max(x.values.max(), x.luminance.max()) for x in ls.lobes)
    assert ls.scale_m_per_sr == pytest.approx(2.0 / top)
    r = lobes.radii(lo.values[:, 2], ls)
    np.testing.assert_allclose(r, lo.values[:, 2] * 2.0 / top)
    rl = lobes.radii(lo.values[:, 2], ls, log=True)
    np.testing.assert_allclose(rl, (2.0 / 3.0) * np.maximum(np.log10(lo.values[:, 2] / (top / 1000)), 0))


def test_luminance_is_rec709_y_of_the_true_colour():
    from spectral_brdf.core.preview import spectra_to_rgb, true_colour_weights

    lo = lobes.build_lobes(table()).lobes[0]
    rgb = spectra_to_rgb(lo.values, true_colour_weights(WL))
    np.testing.assert_allclose(lo.luminance, rgb @ [0.2126, 0.7152, 0.0722])
    grey = np.full((1, 5), 0.3)
    assert lobes.luminance(grey, WL)[0] == pytest.approx(0.3, rel=0.02)


def test_gaps_drop_the_faces_of_empty_cells():
    tab = table()
    full = lobes.build_lobes(tab, Lambertian(np.full(5, 0.2)))
    gap = lobes.build_lobes(tab, Lambertian(np.full(5, 0.2)), empty="gap")
    lo, lg = full.lobes[0], gap.lobes[0]
    assert np.all(lg.values[~lg.measured] == 0)
    starts = np.concatenate([[0], np.cumsum(lo.face_sizes)[:-1]])
    expected = [tuple(lo.face_vertices[s:s + k]) for s, k in zip(starts, lo.face_sizes)
                if lo.measured[lo.face_vertices[s:s + k]].all()]
    starts = np.concatenate([[0], np.cumsum(lg.face_sizes)[:-1]])
    got = [tuple(lg.face_vertices[s:s + k]) for s, k in zip(starts, lg.face_sizes)]
    assert got == expected and 0 < len(got) < len(lo.face_sizes)
    assert len(gap.lobes[1].face_sizes) == 0  # one cell: no face
    with pytest.raises(ValueError):
        lobes.build_lobes(tab, empty="grey")


def test_mean_angles_and_non_uniform_bands():
    wl = np.array([500.0, 540.0, 610.0, 650.0, 700.0])
    tab = table(wl=wl)
    tab["theta_i_mean_deg"] = np.where(tab["count"] > 0, 20.0, np.nan)
    ls = lobes.build_lobes(tab)
    assert ls.lobes[0].theta_i_deg == pytest.approx(20.0)
    np.testing.assert_allclose(ls.wavelengths_nm, WL)
    ok = tab["count"][0].reshape(-1) > 0
    cells = tab["mean"][0].reshape(-1, 5)[ok].astype(np.float64)
    np.testing.assert_allclose(ls.lobes[0].values[:-1][ok][:, 1],
                               cells[:, 1] + (550 - 540) / 70 * (cells[:, 2] - cells[:, 1]), rtol=1e-6)
    assert lobes.band_index(661.0, 500.0, 50.0, 5) == 3
    assert lobes.band_index(100.0, 500.0, 50.0, 5) == 0 and lobes.band_index(1e4, 500.0, 50.0, 5) == 4


def test_arrows_and_directions():
    np.testing.assert_allclose(lobes.incident_direction(30.0), [0.5, 0, math.sqrt(3) / 2])
    np.testing.assert_allclose(lobes.mirror_direction(30.0), [-0.5, 0, math.sqrt(3) / 2])
    d = lobes.incident_direction(40.0)
    v, fs, fv = lobes.arrow_mesh(d, 1.5, 0.02)
    tip = v[np.argmax(v @ d)]
    np.testing.assert_allclose(tip, 1.5 * d, atol=1e-12)
    assert np.all(v @ d >= -1e-12)
    edges = _edges(fs, fv)
    assert len(set(edges)) == len(edges) and all((b, a) in set(edges) for a, b in edges)  # closed


def test_colormap_is_viridis_in_linear_rgb():
    c = lobes.colormap([0.0, 1.0, 0.5, -1.0, 2.0])
    stops = lobes.viridis_linear()
    np.testing.assert_allclose(c[0], stops[0])
    np.testing.assert_allclose(c[1], stops[-1])
    np.testing.assert_allclose(c[2], stops[4])
    np.testing.assert_allclose(c[3:], stops[[0, -1]])
    np.testing.assert_allclose(stops[-1], [0.982, 0.799, 0.018], atol=2e-3)  # #fde725
