# SPDX-License-Identifier: GPL-3.0-or-later
"""The shading atlas (core.atlas): layout, flags, bands, EXR round trip and the lookup.

Tables here are analytic: an RPV model evaluated at the cell centres of a grid (every cell
value known), with chosen cells emptied.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from spectral_brdf.core import atlas as at
from spectral_brdf.core.brdf_models import RPV
from spectral_brdf.core.errors import InputError
from spectral_brdf.core.frames import local_angles
from spectral_brdf.core.preview import false_colour_weights, spectra_to_rgb, true_colour_weights

TI_EDGES = np.array([0.0, 20.0, 40.0, 60.0, 80.0])
T_BINS, P_BINS = 6, 8


def analytic_table(wl_nm, ti_edges=TI_EDGES, t_bins=T_BINS, p_bins=P_BINS, empty=()):
    """A BRDF table of an RPV model at the cell centres; ``empty`` cells have count 0."""
    wl = np.asarray(wl_nm, dtype=np.float64)
    albedo = 0.05 + 0.4 * (wl - wl[0]) / max(wl[-1] - wl[0], 1.0)
    model = RPV(albedo, k=0.8, theta_hg=-0.1, rho_c=0.7)
    to_edges = np.linspace(0, 90, t_bins + 1)
    po_edges = np.linspace(0, 360, p_bins + 1)
    ti, to, po = np.meshgrid(0.5 * (ti_edges[:-1] + ti_edges[1:]), 0.5 * (to_edges[:-1] + to_edges[1:]),
                             0.5 * (po_edges[:-1] + po_edges[1:]), indexing="ij")
    r = np.radians
    w_i = np.stack([np.sin(r(ti)), 0 * ti, np.cos(r(ti))], -1).reshape(-1, 3)
    w_o = np.stack([np.sin(r(to)) * np.cos(r(po)), np.sin(r(to)) * np.sin(r(po)),
                    np.cos(r(to))], -1).reshape(-1, 3)
    mean = model.evaluate(w_i, w_o, np.array([0.0, 0.0, 1.0])).reshape(*ti.shape, wl.size)
    count = np.full(ti.shape, 7, dtype=np.int64)
    for cell in empty:
        count[cell] = 0
    mean = mean.astype(np.float32)
    mean[count == 0] = np.nan
    return {"wavelengths_nm": wl, "theta_i_edges_deg": np.asarray(ti_edges, dtype=np.float64),
            "theta_o_edges_deg": to_edges, "phi_o_edges_deg": po_edges, "count": count,
            "mean": mean, "std": np.zeros_like(mean)}


@pytest.fixture(scope="module")
def wl_uniform():
    return np.linspace(440.0, 900.0, 41)


@pytest.fixture(scope="module")
def table(wl_uniform):
    return analytic_table(wl_uniform, empty=[(0, 1, 2), (3, 5, 7)])


@pytest.fixture(scope="module")
def atlas(table):
    return at.build_atlas(table, material_name="rpv test")


def test_layout_sizes_and_block_origins(atlas, wl_uniform):
    lay = atlas.layout
    assert (lay.theta_i_ranges, lay.theta_o_bins, lay.phi_o_bins) == (4, T_BINS, P_BINS)
    assert lay.blocks == 2 + wl_uniform.size
    assert (lay.block_width_px, lay.block_height_px) == (4 * T_BINS, P_BINS)
    assert lay.blocks_per_column == lay.blocks  # 43 blocks x 8 rows fit in one column
    assert atlas.pixels.shape == (lay.blocks * P_BINS, 4 * T_BINS, 4)
    assert atlas.pixels.dtype == np.float32
    assert lay.block_origin_px(5) == (0, 5 * P_BINS)
    np.testing.assert_allclose(lay.band_wavelengths_nm, wl_uniform)
    assert not atlas.resampled


def test_every_cell_of_every_block_holds_its_value(atlas, table, wl_uniform):
    mean = table["mean"].astype(np.float64)
    valid = table["count"] > 0
    true_rgb = spectra_to_rgb(np.nan_to_num(mean), true_colour_weights(wl_uniform))
    false_rgb = spectra_to_rgb(np.nan_to_num(mean), false_colour_weights(wl_uniform))
    np.testing.assert_allclose(atlas.block_image(at.TRUE_COLOUR_BLOCK)[valid, :3], true_rgb[valid],
                               rtol=1e-6)
    np.testing.assert_allclose(atlas.block_image(at.FALSE_COLOUR_BLOCK)[valid, :3],
                               false_rgb[valid], rtol=1e-6)
    # false colour = the bands nearest 860, 650, 550 nm as R, G, B
    nearest = [int(np.argmin(np.abs(wl_uniform - w))) for w in (860, 650, 550)]
    np.testing.assert_array_equal(atlas.block_image(at.FALSE_COLOUR_BLOCK)[valid, :3],
                                  table["mean"][valid][:, nearest])
    for b in (0, 17, wl_uniform.size - 1):
        img = atlas.block_image(at.FIRST_BAND_BLOCK + b)
        for c in range(3):  # grey: the band's BRDF in R, G and B, bit-identical (float32)
            np.testing.assert_array_equal(img[valid, c], table["mean"][valid, b])
        assert np.all(img[valid, 3] == 1.0)


def test_empty_cells_carry_the_flag_and_zero_alpha(atlas, table):
    for k in (at.TRUE_COLOUR_BLOCK, at.FALSE_COLOUR_BLOCK, at.FIRST_BAND_BLOCK + 3):
        img = atlas.block_image(k)
        for cell in [(0, 1, 2), (3, 5, 7)]:
            np.testing.assert_array_equal(img[cell], [1.0, 0.0, 1.0, 0.0])
        assert int((img[..., 3] == 0).sum()) == 2


def test_min_count_and_nan_cells_are_flagged(wl_uniform):
    tab = analytic_table(wl_uniform)
    tab["count"][1, 2, 3] = 2
    tab["mean"][2, 0, 0, 5] = np.nan  # one NaN band makes the cell unusable
    a = at.build_atlas(tab, min_count=3)
    img = a.block_image(at.FIRST_BAND_BLOCK)
    assert img[1, 2, 3, 3] == 0.0 and img[2, 0, 0, 3] == 0.0
    assert int((img[..., 3] == 0).sum()) == 2
    assert at.build_atlas(tab).block_image(at.FIRST_BAND_BLOCK)[1, 2, 3, 3] == 1.0


def test_a_spectrally_flat_brdf_is_grey_in_true_colour(wl_uniform):
    tab = analytic_table(wl_uniform)
    tab["mean"][:] = 0.1
    rgb = at.build_atlas(tab).block_image(at.TRUE_COLOUR_BLOCK)[..., :3]
    np.testing.assert_allclose(rgb, 0.1, rtol=1e-6)


def test_uv_of_every_cell_lands_on_its_pixel_with_nearest_sampling(atlas):
    """Blender's Closest interpolation reads pixel (floor(u W), floor(v H)) counted from the
    bottom; the cell's UV must hit the pixel ``cell_pixel`` names (rows from the top)."""
    lay = atlas.layout
    i, t, p = (a.ravel() for a in np.meshgrid(range(4), range(T_BINS), range(P_BINS), indexing="ij"))
    for block in (0, 1, 2, lay.blocks - 1):
        u, v = lay.cell_uv(i, t, p, block)
        col_blender = np.floor(np.float32(u) * lay.width_px).astype(int)
        row_bottom = np.floor(np.float32(v) * lay.height_px).astype(int)
        col, row = lay.cell_pixel(i, t, p, block)
        np.testing.assert_array_equal(col_blender, col)
        np.testing.assert_array_equal(lay.height_px - 1 - row_bottom, row)


def test_band_block_is_the_nearest_band_clamped(atlas, wl_uniform):
    lay = atlas.layout
    targets = np.array([300.0, 440.0, 451.4, 451.6, 661.0, 899.0, 2000.0])
    expected = np.clip([int(np.argmin(np.abs(wl_uniform - w))) for w in targets], 0, None)
    np.testing.assert_array_equal(lay.band_block(targets), at.FIRST_BAND_BLOCK + expected)


def test_non_uniform_bands_are_interpolated_onto_a_uniform_grid():
    wl = np.array([440.0, 450.0, 470.0, 500.0, 540.0, 600.0, 700.0, 860.0, 900.0])
    tab = analytic_table(wl)
    a = at.build_atlas(tab)
    assert a.resampled
    grid = a.layout.band_wavelengths_nm
    np.testing.assert_allclose(grid, np.linspace(440, 900, wl.size))
    cells = [(0, 0, 0), (2, 3, 4), (3, 5, 7)]
    for cell in cells:
        expected = np.interp(grid, wl, tab["mean"][cell].astype(np.float64))
        got = [a.block_image(at.FIRST_BAND_BLOCK + b)[cell][0] for b in range(wl.size)]
        np.testing.assert_allclose(got, expected, rtol=1e-6)


def test_many_bands_wrap_into_columns_of_blocks():
    wl = np.linspace(400.0, 2500.0, 2100)
    tab = analytic_table(wl, t_bins=4, p_bins=16)
    a = at.build_atlas(tab)
    lay = a.layout
    assert lay.blocks_per_column == at.MAX_SIDE_PX // 16
    assert lay.block_columns == math.ceil(2102 / lay.blocks_per_column) == 3
    assert lay.height_px <= at.MAX_SIDE_PX and lay.width_px == 3 * 4 * 4
    b = 1500
    col0, row0 = lay.block_origin_px(at.FIRST_BAND_BLOCK + b)
    assert (col0, row0) == ((1502 // 1024) * 16, (1502 % 1024) * 16)
    np.testing.assert_array_equal(a.block_image(at.FIRST_BAND_BLOCK + b)[..., 0], tab["mean"][..., b])


def test_exr_round_trip_is_bit_exact(atlas, tmp_path):
    path = at.write_atlas_exr(tmp_path / "materials" / "x" / at.ATLAS_NAME, atlas)
    assert path == at.atlas_path(tmp_path, "x")
    assert [p.name for p in path.parent.iterdir()] == [at.ATLAS_NAME]  # no temporary left
    back = at.read_atlas_exr(path)
    np.testing.assert_array_equal(back.pixels, atlas.pixels)
    assert back.layout == atlas.layout
    assert back.material_name == "rpv test" and back.min_count == 1

    import OpenEXR

    exr = OpenEXR.File(str(path), separate_channels=True)
    assert sorted(exr.channels()) == ["A", "B", "G", "R"]
    assert {c.pixels.dtype for c in exr.channels().values()} == {np.dtype("float32")}
    meta = json.loads(exr.header()["spectralBrdfAtlas"])
    assert meta["blocks"] == {"true_colour": 0, "false_colour": 1, "first_band": 2}
    assert meta["units"] == "1/sr"


def test_reading_something_else_is_an_input_error(tmp_path, atlas):
    with pytest.raises(InputError, match="does not exist"):
        at.read_atlas_exr(tmp_path / "none.exr")
    junk = tmp_path / "junk.exr"
    junk.write_bytes(b"not an exr")
    with pytest.raises(InputError, match="cannot be read as OpenEXR"):
        at.read_atlas_exr(junk)
    import OpenEXR

    plain = tmp_path / "plain.exr"
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"RGBA": np.zeros((2, 2, 4), np.float32)}).write(str(plain))
    with pytest.raises(InputError, match="is not a shading atlas"):
        at.read_atlas_exr(plain)


def test_non_uniform_theta_o_edges_are_refused(wl_uniform):
    tab = analytic_table(wl_uniform)
    tab["theta_o_edges_deg"] = np.array([0, 10, 30, 45, 60, 75, 90.0])
    with pytest.raises(InputError, match="theta_o_edges_deg must be uniform from 0 to 90"):
        at.build_atlas(tab, source="brdf.npz")


def test_lookup_reads_the_cell_of_the_angles(atlas, table):
    rng = np.random.default_rng(3)
    ti = rng.uniform(0, 90, 500)
    to = rng.uniform(0, 90, 500)
    po = rng.uniform(0, 360, 500)
    got = at.lookup(atlas, ti, to, po, at.FIRST_BAND_BLOCK + 4)
    i = np.clip(np.searchsorted(TI_EDGES, ti, side="right") - 1, 0, 3)
    t = (to // (90 / T_BINS)).astype(int)
    p = (po // (360 / P_BINS)).astype(int)
    inside = ti < 80
    valid = inside & (table["count"][i, t, p] > 0)
    np.testing.assert_array_equal(got[valid, 0], table["mean"][i, t, p, 4][valid])
    np.testing.assert_array_equal(got[~valid], np.tile([1.0, 0.0, 1.0, 0.0], ((~valid).sum(), 1)))
    assert (~inside).sum() > 30


def test_shade_measured_is_table_times_strength_times_cos(atlas, table):
    """The Measured mode's numbers: f x E x cos(theta_i) on tilted facets seen from anywhere."""
    rng = np.random.default_rng(11)
    n = rng.normal(size=(400, 3))
    n[:, 2] = np.abs(n[:, 2]) + 0.5
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    w_i = np.array([0.3, -0.2, 0.9]) / np.linalg.norm([0.3, -0.2, 0.9])
    w_o = rng.normal(size=(400, 3))
    w_o[:, 2] = np.abs(w_o[:, 2])
    w_o /= np.linalg.norm(w_o, axis=1, keepdims=True)
    out = at.shade_measured(atlas, w_i, w_o, n, 2.5, at.TRUE_COLOUR_BLOCK, exposure_stops=1.0)
    ti, to, po = local_angles(w_i, w_o, n)
    cos_i, cos_o = n @ w_i, np.einsum("ij,ij->i", n, w_o)
    front = (cos_i > 0) & (cos_o > 0)
    i = np.clip(np.searchsorted(TI_EDGES, ti, side="right") - 1, 0, 3)
    t = np.clip((to // (90 / T_BINS)).astype(int), 0, T_BINS - 1)
    p = (po // (360 / P_BINS)).astype(int) % P_BINS
    has = front & (ti < 80) & (table["count"][i, t, p] > 0)
    rgb = spectra_to_rgb(table["mean"][i, t, p].astype(np.float64),
                         true_colour_weights(table["wavelengths_nm"]))
    np.testing.assert_allclose(out[has], rgb[has] * (2.5 * 2.0 * cos_i[has])[:, None], rtol=1e-6)
    np.testing.assert_array_equal(out[~front], 0.0)
    flagged = front & ~has
    np.testing.assert_array_equal(out[flagged], np.tile([1.0, 0.0, 1.0], (flagged.sum(), 1)))
    assert has.sum() > 100 and (~front).sum() > 10 and flagged.sum() > 10
