# SPDX-License-Identifier: GPL-3.0-or-later
"""Tekari export: the files read back with a reader that follows Tekari's loader
(tests/tekari_reader.py) and match the measured table exactly."""

from __future__ import annotations

import numpy as np
import pytest

from export_demo import demo_results
from tekari_reader import read_tekari
from spectral_brdf.core.errors import InputError
from spectral_brdf.core.export import export_results
from spectral_brdf.core.export.common import cell_angles_deg, measured_mask
from spectral_brdf.core.preview import spectra_to_rgb, true_colour_weights
from spectral_brdf.core.results import read_material_brdf, read_summary


@pytest.fixture(scope="session")
def results(tmp_path_factory):
    return demo_results(tmp_path_factory)


@pytest.fixture(scope="session")
def tekari_out(results, tmp_path_factory):
    out = tmp_path_factory.mktemp("tekari")
    return out, export_results(results, "tekari", out)


def _cells(table, i):
    ok = measured_mask(table)[i]
    _, th_o, ph_o = cell_angles_deg(table)
    t, p = np.nonzero(ok)
    return t, p, th_o[i][t, p].astype(np.float32), ph_o[i][t, p].astype(np.float32)


def test_every_material_and_range_reads_back_exactly(results, tekari_out):
    out, written = tekari_out
    summary = read_summary(results)
    import colour

    # Y of linear BT.709 from colour-science's matrix (0.2126, 0.7152, 0.0722 unrounded).
    y_row = colour.RGB_COLOURSPACES["ITU-R BT.709"].matrix_RGB_to_XYZ[1]
    n_files = 0
    for entry in summary["materials"]:
        table = read_material_brdf(results / "materials" / entry["slug"])
        edges = table["theta_i_edges_deg"]
        weights = true_colour_weights(table["wavelengths_nm"])
        for i in range(len(edges) - 1):
            t, p, th, ph = _cells(table, i)
            stem = f"{entry['slug']}_theta_i_{i}_{edges[i]:g}-{edges[i + 1]:g}deg"
            spectral, lum = out / f"{stem}_spectral.txt", out / f"{stem}_luminance.txt"
            if t.size == 0:
                assert not spectral.exists() and not lum.exists()
                continue
            n_files += 2
            s = read_tekari(spectral)
            assert s.spectral and s.duplicates == 0 and s.sample_name == entry["name"]
            np.testing.assert_array_equal(s.wavelengths, table["wavelengths_nm"].astype(np.float32))
            assert s.points_in_file == t.size
            c = table["count"][i][t, p]
            inc = np.sum(c * table["theta_i_mean_deg"][i][t, p].astype(np.float64)) / c.sum()
            assert s.incident_angle[0] == pytest.approx(inc, abs=1e-5) and s.incident_angle[1] == 0
            assert edges[i] <= s.incident_angle[0] < edges[i + 1]
            # Each cell once, at its mean angles, with its float32 mean exactly.
            got = {(a, b): row for a, b, row in zip(s.theta.tolist(), s.phi.tolist(), s.values)}
            assert len(got) == t.size
            for a, b, tt, pp in zip(th.tolist(), ph.tolist(), t, p):
                np.testing.assert_array_equal(got[(a, b)], table["mean"][i, tt, pp])
            lum_data = read_tekari(lum)
            assert not lum_data.spectral and lum_data.points_in_file == t.size
            assert lum_data.incident_angle == s.incident_angle
            y = spectra_to_rgb(table["mean"][i][t, p].astype(np.float64), weights) @ y_row
            got_y = dict(zip(zip(lum_data.theta.tolist(), lum_data.phi.tolist()), lum_data.values))
            for a, b, yy in zip(th.tolist(), ph.tolist(), y):
                assert got_y[(a, b)] == np.float32(yy)  # the float32 Tekari reads, exactly
    assert n_files == len(written) > 0


def test_luminance_of_a_flat_spectrum_is_the_value():
    # The colour convention: white-balanced D65, so Y of a flat BRDF f is f (and a peer check of
    # the Y row against colour-science's BT.709 matrix).
    import colour

    weights = true_colour_weights(np.linspace(400, 700, 31))
    from spectral_brdf.core.export.common import rec709_luminance_row

    row = rec709_luminance_row()
    np.testing.assert_allclose(row, colour.RGB_COLOURSPACES["ITU-R BT.709"].matrix_RGB_to_XYZ[1])
    np.testing.assert_allclose(spectra_to_rgb(np.full(31, 0.25), weights) @ row, 0.25, rtol=1e-12)


def test_band_files_carry_one_band(results, tmp_path):
    written = export_results(results, "tekari", tmp_path, material="granite", band_nm=661)
    table = read_material_brdf(results / "materials" / "granite")
    b = int(np.argmin(np.abs(table["wavelengths_nm"] - 661)))
    bands = [p for p in written if p.name.endswith(f"_band_{table['wavelengths_nm'][b]:g}nm.txt")]
    assert bands and all(p.name.startswith("granite_") for p in written)
    for path in bands:
        i = int(path.name.split("_theta_i_")[1].split("_")[0])
        t, p, th, ph = _cells(table, i)
        d = read_tekari(path)
        got = dict(zip(zip(d.theta.tolist(), d.phi.tolist()), d.values))
        for a, bb, tt, pp in zip(th.tolist(), ph.tolist(), t, p):
            assert got[(a, bb)] == table["mean"][i, tt, pp, b]


def test_band_outside_the_table_is_refused(results, tmp_path):
    with pytest.raises(InputError, match="outside the table's bands"):
        export_results(results, "tekari", tmp_path, band_nm=1500)
    assert not list(tmp_path.iterdir())
