# SPDX-License-Identifier: GPL-3.0-or-later
"""MERL export: the .binary read back with BRDFRead.cpp's rules (tests/merl_reader.py)."""

from __future__ import annotations


import numpy as np
import pytest

import merl_reader
from export_demo import demo_fit, demo_results
from spectral_brdf.core.brdf_models import Lambertian
from spectral_brdf.core.export import export_results
from spectral_brdf.core.export.common import ExportMaterial, cell_angles_deg, measured_mask
from spectral_brdf.core.export.merl import FROM_FIT, BELOW_HORIZON, entry_directions, merl_table, write_merl
from spectral_brdf.core.preview import spectra_to_rgb, true_colour_weights
from spectral_brdf.core.results import read_material_brdf, read_summary


@pytest.fixture(scope="session")
def results(tmp_path_factory):
    return demo_results(tmp_path_factory)


@pytest.fixture(scope="session")
def merl_out(results, tmp_path_factory):
    out = tmp_path_factory.mktemp("merl")
    return out, export_results(results, "merl", out)


def _flat_table(albedo, bands=8):
    wl = np.linspace(450.0, 750.0, bands)
    shape = (9, 18, 36)  # theta_i 0-90 in 10 deg, theta_o 5 deg, phi_o 10 deg: every direction
    mean = np.broadcast_to(np.asarray(albedo, np.float32) / np.float32(np.pi), shape + (bands,))
    return {"wavelengths_nm": wl, "theta_i_edges_deg": np.linspace(0, 90, 10),
            "theta_o_edges_deg": np.linspace(0, 90, 19), "phi_o_edges_deg": np.linspace(0, 360, 37),
            "count": np.full(shape, 5, np.int64), "mean": mean.copy(), "std": np.zeros_like(mean)}


def test_a_fully_measured_grey_table_has_the_published_layout_and_scales(tmp_path):
    fit = type("Fit", (), {"model": Lambertian(np.full(8, 0.5))})()
    m = ExportMaterial("grey", "grey", tmp_path, _flat_table(np.full(8, 0.5)), fit_result=fit)
    brdf, source = merl_table(m)
    above = source != BELOW_HORIZON
    assert np.all(source[above] >= 0)  # every direction above the horizon is a measured cell
    w_in, w_out = entry_directions()
    np.testing.assert_array_equal(~above, (w_in[..., 2] <= 0) | (w_out[..., 2] <= 0))
    path = tmp_path / "grey.binary"
    write_merl(path, brdf)
    raw = path.read_bytes()
    assert len(raw) == 12 + 3 * 90 * 90 * 180 * 8
    np.testing.assert_array_equal(np.frombuffer(raw[:12], "<i4"), [90, 90, 180])
    stored = np.frombuffer(raw[12:], "<f8").reshape(3, 90, 90, 180)
    f = np.float64(np.float32(0.5) / np.float32(np.pi))
    for c, scale in enumerate((1 / 1500, 1.15 / 1500, 1.66 / 1500)):
        np.testing.assert_allclose(stored[c][above], f / scale, rtol=1e-12)
        assert np.all(stored[c][~above] == 0)
    # BRDFRead's lookup anywhere above the horizon: 0.5/pi in R, G and B.
    rng = np.random.default_rng(1)
    th_i, th_o = rng.uniform(0, 1.5, 500), rng.uniform(0, 1.5, 500)
    ph = rng.uniform(0, 2 * np.pi, 500)
    rgb = merl_reader.lookup_brdf_val(merl_reader.read_brdf(path), th_i, 0 * ph, th_o, ph)
    np.testing.assert_allclose(rgb, f, rtol=1e-12)


def test_lookups_at_the_measured_cells_mean_angles_give_the_tables_rgb(results, merl_out):
    out, written = merl_out
    own = total = from_fit = 0
    for entry in read_summary(results)["materials"]:
        path = out / f"{entry['slug']}.binary"
        if not path.exists():
            continue
        table = read_material_brdf(results / "materials" / entry["slug"])
        brdf = merl_reader.read_brdf(path)
        source = np.load(out / f"{entry['slug']}.binary.mask.npy").reshape(-1)
        ok = measured_mask(table)
        th_i, th_o, ph_o = (np.radians(np.asarray(a[ok], dtype=np.float64)) for a in cell_angles_deg(table))
        flat = np.flatnonzero(ok.reshape(-1))
        rgb_cells = np.maximum(spectra_to_rgb(np.asarray(table["mean"], dtype=np.float64).reshape(ok.size, -1),
                                              true_colour_weights(table["wavelengths_nm"])), 0.0)
        ind = merl_reader.lookup_index(th_i, 0 * th_i, th_o, ph_o)
        got = merl_reader.lookup_brdf_val(brdf, th_i, 0 * th_i, th_o, ph_o)
        src = source[ind]
        # A MERL entry is coarser than a cell near the pole and the mirror direction, and holds
        # both reciprocal pairs: the entry at a cell's mean angles holds this cell, or a
        # neighbour or the reciprocal pair's cell (the one with more samples), or, when its
        # centre falls in an empty neighbour, the fit. The value is its source's, within 1 %.
        measured = src >= 0
        ref = rgb_cells[src[measured]]
        np.testing.assert_allclose(got[measured], ref, rtol=0.01, atol=1e-6 * ref.max())
        own += int(np.sum(src == flat))
        from_fit += int(np.sum(src == FROM_FIT))
        total += flat.size
    # Measured on the tiny demo: 514 of 709 cells (72 %) are their own entry's source (the
    # vegetation 104 of 232: its reciprocal cells have more samples), 2 are filled.
    assert total > 500 and own / total > 0.7 and from_fit / total < 0.01, (own, from_fit, total)


def test_every_measured_entry_lies_in_its_cell_and_the_rest_is_the_fit(results, merl_out):
    out, _ = merl_out
    table = read_material_brdf(results / "materials" / "granite")
    brdf = merl_reader.read_brdf(out / "granite.binary").reshape(3, -1)
    source = np.load(out / "granite.binary.mask.npy").reshape(-1)
    w_in, w_out = (w.reshape(-1, 3) for w in entry_directions())
    i_edges, t_edges, p_edges = (table[k] for k in ("theta_i_edges_deg", "theta_o_edges_deg", "phi_o_edges_deg"))
    sel = np.flatnonzero(source >= 0)
    i, t, p = np.unravel_index(source[sel], table["count"].shape)
    assert np.all(table["count"][i, t, p] > 0)
    hits = np.zeros(sel.size, bool)
    for a, b in ((w_in, w_out), (w_out, w_in)):  # one of the two reciprocal pairs is in the cell
        th_a = np.degrees(np.arccos(a[sel, 2]))
        th_b = np.degrees(np.arccos(b[sel, 2]))
        ph = np.mod(np.degrees(np.arctan2(b[sel, 1], b[sel, 0]) - np.arctan2(a[sel, 1], a[sel, 0])), 360)
        hits |= ((i_edges[i] <= th_a) & (th_a < i_edges[i + 1]) & (t_edges[t] <= th_b)
                 & (th_b < t_edges[t + 1]) & (p_edges[p] <= ph) & (ph < p_edges[p + 1]))
    assert hits.all()
    # Filled entries: the diffuse_ggx fit at the entry's direction (R channel, exact model).
    fit = demo_fit(results, "granite")
    fill = np.flatnonzero(source == FROM_FIT)[::997]
    spectra = fit.model.evaluate(w_in[fill], w_out[fill], np.array([0.0, 0.0, 1.0]))
    rgb = np.maximum(spectra_to_rgb(spectra, true_colour_weights(table["wavelengths_nm"])), 0)
    scales = np.array([1 / 1500, 1.15 / 1500, 1.66 / 1500])
    np.testing.assert_allclose(brdf[:, fill].T * scales, rgb, rtol=1e-9, atol=1e-12)
    assert np.all(brdf[:, source == BELOW_HORIZON] == 0)


def test_band_table_is_grey(results, tmp_path):
    written = export_results(results, "merl", tmp_path, material="grass", band_nm=661)
    brdf = merl_reader.read_brdf(written[0]).reshape(3, -1)
    scales = np.array([1 / 1500, 1.15 / 1500, 1.66 / 1500])[:, None]
    np.testing.assert_allclose(brdf[0] * scales[0], brdf[2] * scales[2], rtol=1e-12)
    table = read_material_brdf(results / "materials" / "grass")
    source = np.load(written[1]).reshape(-1)
    b = int(np.argmin(np.abs(table["wavelengths_nm"] - 661)))
    sel = source >= 0
    np.testing.assert_allclose(brdf[1, sel] * scales[1],
                               table["mean"].reshape(-1, table["mean"].shape[-1])[source[sel], b].astype(np.float64),
                               rtol=1e-12)
