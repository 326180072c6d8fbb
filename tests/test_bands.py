# SPDX-License-Identifier: GPL-3.0-or-later
"""Band subsets and spectral resampling (core/bands.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import spectral.io.envi as spy_envi
from scipy.integrate import quad

from spectral_brdf.core.bands import band_subset, resample_spectrum
from spectral_brdf.core.errors import InputError

SIGMA_PER_FWHM = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))


@pytest.fixture(scope="module")
def gamsberg_wavelengths_nm(shared_data):
    # Spectral Python reads the header here (peer reader); units say "Unknown" but are nm.
    hdr = shared_data / "gamsberg-envi-cube-and-speclib" / "cubus_gamsberg_subset.hdr"
    return np.asarray(spy_envi.read_envi_header(str(hdr))["wavelength"], dtype=np.float64)


@pytest.fixture(scope="module")
def berlin(shared_data):
    folder = shared_data / "berlin-urban-speclib"
    lib = spy_envi.open(str(folder / "library_berlin.hdr"), str(folder / "library_berlin.sli"))
    wl_nm = np.asarray(lib.bands.centers) * 1000.0  # the header says Micrometers
    return wl_nm, np.asarray(lib.spectra) / 10000.0, list(lib.names)


# ---------------------------------------------------------------- band_subset

def test_band_subset_range_on_real_wavelengths(gamsberg_wavelengths_nm):
    wl = gamsberg_wavelengths_nm
    idx = band_subset(wl, (440.0, 900.0))
    assert idx.tolist() == np.flatnonzero((wl >= 440.0) & (wl <= 900.0)).tolist()
    # 436.99 is out, 447.17 is the first band in; 894.88 the last one in
    assert idx[0] == 2 and wl[idx[0]] == pytest.approx(447.170013)
    assert wl[idx[-1]] == pytest.approx(894.880005) and wl[idx[-1] + 1] > 900.0
    assert band_subset(wl).tolist() == list(range(wl.size))
    # inclusive bounds on an exact band centre
    assert band_subset(wl, (wl[5], wl[7])).tolist() == [5, 6, 7]
    # a range that only partly overlaps keeps the bands inside
    assert band_subset(wl, (2300.0, 2600.0)).tolist() == np.flatnonzero(wl >= 2300).tolist()


def test_band_subset_bad_bands_mask_and_indices(gamsberg_wavelengths_nm):
    wl = gamsberg_wavelengths_nm
    mask = np.zeros(wl.size, dtype=bool)
    mask[[2, 3, 50]] = True
    in_range = np.flatnonzero((wl >= 440.0) & (wl <= 900.0))
    expected = [i for i in in_range if i not in (2, 3, 50)]
    assert band_subset(wl, (440.0, 900.0), mask).tolist() == expected
    assert band_subset(wl, (440.0, 900.0), [2, 3, 50]).tolist() == expected
    assert band_subset(wl, (440.0, 900.0), []).tolist() == in_range.tolist()


@pytest.mark.parametrize("kwargs, message", [
    ({"range_nm": (0.44, 0.9)}, "lies outside the sensor's wavelengths [426.82, 2324.91] nm"),
    ({"range_nm": (3000.0, 3100.0)}, "lies outside"),
    ({"range_nm": (430.0, 435.0)}, "selects no band"),
    ({"range_nm": (900.0, 440.0)}, "low < high"),
    ({"range_nm": (440.0,)}, "two numbers"),
    ({"range_nm": (440.0, 900.0), "bad_bands": list(range(2, 48))}, "no band is left"),
    ({"bad_bands": [189]}, "bad band index 189 is outside 0..188"),
    ({"bad_bands": np.zeros(10, dtype=bool)}, "10 entries for 189 bands"),
])
def test_band_subset_errors_name_the_source(gamsberg_wavelengths_nm, kwargs, message):
    with pytest.raises(InputError) as err:
        band_subset(gamsberg_wavelengths_nm, source="survey.toml [brdf]", **kwargs)
    text = str(err.value)
    assert text.startswith("survey.toml [brdf]: ") and message in text and "\n" not in text


def test_band_subset_without_wavelengths():
    with pytest.raises(InputError, match="no wavelength metadata"):
        band_subset(None, (440.0, 900.0), source="swath.hdr")


# ---------------------------------------------------------------- resample_spectrum

def test_linear_spectrum_stays_linear_under_symmetric_srf():
    rng = np.random.default_rng(3)
    src_wl = np.sort(rng.uniform(380.0, 1020.0, 257))  # irregular, unsorted input below
    lib = np.stack([0.05 + 4e-4 * (src_wl - 380.0), 0.6 - 2e-4 * (src_wl - 380.0),
                    np.full_like(src_wl, 0.25)])
    dst = np.linspace(440.0, 900.0, 200)
    fwhm = np.linspace(3.0, 12.0, 200)
    shuffle = rng.permutation(src_wl.size)
    out = resample_spectrum(src_wl[shuffle], lib[:, shuffle], dst, fwhm)
    expected = np.stack([0.05 + 4e-4 * (dst - 380.0), 0.6 - 2e-4 * (dst - 380.0),
                         np.full_like(dst, 0.25)])
    assert out.shape == (3, 200)
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-13)
    # the same with a source much coarser than the SRF (exact integration, not sampling)
    coarse = np.array([380.0, 500.0, 730.0, 1020.0])
    out = resample_spectrum(coarse, 0.05 + 4e-4 * (coarse - 380.0), dst, 5.0)
    np.testing.assert_allclose(out, expected[0], rtol=0, atol=1e-13)


def test_delta_feature_is_broadened_by_the_srf():
    # A one-sample spike on a 1 nm grid is a triangle of base 2 nm (area 1 nm); under a Gaussian
    # SRF its image is triangle * Gaussian: same area, centred, variance sigma^2 + h^2/6.
    src_wl = np.arange(400.0, 701.0, 1.0)
    spike = np.zeros_like(src_wl)
    spike[src_wl == 550.0] = 1.0
    fwhm = 8.0
    sigma = fwhm * SIGMA_PER_FWHM
    dst = np.arange(500.0, 600.0001, 0.25)
    out = resample_spectrum(src_wl, spike, dst, fwhm)

    def exact(c):
        tri = lambda x: max(0.0, 1.0 - abs(x - 550.0))  # noqa: E731
        g = lambda x: math.exp(-0.5 * ((x - c) / sigma) ** 2)  # noqa: E731
        val = quad(lambda x: tri(x) * g(x), 549.0, 551.0, points=[550.0])[0]
        return val / (sigma * math.sqrt(2.0 * math.pi))

    reference = np.array([exact(c) for c in dst[::8]])
    np.testing.assert_allclose(out[::8], reference, rtol=0, atol=1e-12)
    area = out.sum() * 0.25
    mean = (dst * out).sum() * 0.25 / area
    var = ((dst - mean) ** 2 * out).sum() * 0.25 / area
    assert area == pytest.approx(1.0, abs=1e-9)
    assert mean == pytest.approx(550.0, abs=1e-9)
    assert var == pytest.approx(sigma**2 + 1.0 / 6.0, rel=1e-6)
    assert dst[np.argmax(out)] == 550.0
    assert out.max() == pytest.approx(1.0 / (sigma * math.sqrt(2 * math.pi)), rel=0.01)


def test_linear_interpolation_without_fwhm_matches_numpy():
    rng = np.random.default_rng(5)
    src_wl = np.sort(rng.uniform(450.0, 950.0, 40))
    lib = rng.uniform(0.0, 1.0, (4, 40))
    dst = np.linspace(440.0, 960.0, 77)  # both ends held (10 nm each side at most)
    out = resample_spectrum(src_wl, lib, dst)
    expected = np.stack([np.interp(dst, src_wl, row) for row in lib])
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-14)


def test_extrapolation_holds_the_end_value_within_the_limit():
    src_wl = np.arange(460.0, 901.0, 5.0)
    ramp = 0.1 + 1e-3 * (src_wl - 460.0)
    out = resample_spectrum(src_wl, ramp, [440.0, 445.0, 459.0], 2.0)
    np.testing.assert_allclose(out[:2], 0.1, atol=1e-15)  # SRF wholly below 460 nm: held value
    # partly outside: the held half averages 0.1, the inside half the ramp
    assert 0.1 < out[2] < 0.1 + 1e-3 * 1.0
    with pytest.raises(InputError) as err:
        resample_spectrum(src_wl, ramp, [418.0, 500.0], 6.0, source="lib.sli")
    assert str(err.value) == ("lib.sli: destination band at 418 nm is 42 nm below the source "
                              "spectrum's start (460 nm); at most 25 nm can be extrapolated")
    with pytest.raises(InputError, match="above the source spectrum's end"):
        resample_spectrum(src_wl, ramp, [500.0, 930.0], None)
    resample_spectrum(src_wl, ramp, [418.0], 6.0, max_extrapolation_nm=45.0)


@pytest.mark.parametrize("args, message", [
    (([500.0, 500.0, 510.0], [0.1, 0.2, 0.3], [505.0], 5.0), "500 nm appears twice"),
    (([500.0, 505.0, 510.0], [0.1, np.nan, 0.3], [505.0], 5.0), "contains NaN"),
    (([500.0, 505.0, 510.0], [0.1, 0.2, 0.3], [505.0], 0.0), "positive"),
    (([500.0, 505.0, 510.0], [0.1, 0.2, 0.3], [505.0, 506.0], [5.0, 5.0, 5.0]), "3 FWHM values"),
    (([500.0, 505.0, 510.0], [0.1, 0.2], [505.0], 5.0), "do not match"),
])
def test_resample_errors(args, message):
    with pytest.raises(InputError, match=message):
        resample_spectrum(*args, source="tile.csv")


def test_berlin_library_onto_a_200_band_sensor(berlin):
    """The real Berlin urban library (460-2409 nm, irregular, water bands removed) onto the
    paper's 200-band 440-900 nm grid with a 6 nm FWHM (440-460 nm is held)."""
    src_wl, lib, names = berlin
    dst = np.linspace(440.0, 900.0, 200)
    out = resample_spectrum(src_wl, lib, dst, 6.0)
    assert out.shape == (75, 200)
    sigma = 6.0 * SIGMA_PER_FWHM
    # at 440 nm the SRF mass above 460 nm (7.8 sigma) is ~1e-15: the held first value
    held = dst < 460.0 - 7.5 * sigma
    assert held.sum() == 1
    np.testing.assert_allclose(out[:, held], lib[:, :1], rtol=1e-12, atol=0)
    # positive weights: each value lies within the source's range over the SRF support
    support = src_wl <= 900.0 + 8.5 * sigma
    assert (out >= lib[:, support].min(axis=1, keepdims=True) - 1e-12).all()
    assert (out <= lib[:, support].max(axis=1, keepdims=True) + 1e-12).all()
    # independent quadrature of the documented rule (piecewise-linear source, held ends)
    for name in ("red clay tile 1", "asphalt 1", "grass (dry) 1", "water1"):
        i = names.index(name)
        for j in (0, 11, 57, 123, 199):
            c = dst[j]
            curve = lambda x: np.interp(x, src_wl, lib[i])  # noqa: E731
            g = lambda x: math.exp(-0.5 * ((x - c) / sigma) ** 2)  # noqa: E731
            nodes = src_wl[(src_wl > c - 9 * sigma) & (src_wl < c + 9 * sigma)]
            num = quad(lambda x: curve(x) * g(x), c - 9 * sigma, c + 9 * sigma,
                       points=nodes, limit=200)[0]
            assert out[i, j] == pytest.approx(num / (sigma * math.sqrt(2 * math.pi)), abs=1e-10)
    # a real feature survives: the red edge of grass (NIR/red ratio) and the tile's red slope
    grass = out[names.index("grass (intensively manicured) 1")]
    assert grass[np.argmin(abs(dst - 850))] / grass[np.argmin(abs(dst - 670))] > 5.0
    tile = out[names.index("red clay tile 1")]
    assert tile[np.argmin(abs(dst - 700))] > 2.0 * tile[np.argmin(abs(dst - 480))]


def test_berlin_library_onto_real_enmap_bands(berlin, shared_data):
    """EnMAP L2A band centres and FWHM as the GeoTIFF reader gives them (418-2446 nm): the
    library (460-2409 nm) cannot cover 418 nm, but covers the bands from 440 nm on."""
    from spectral_brdf.core.io.cube import open_cube

    src_wl, lib, names = berlin
    tile = shared_data / "enmap-potsdam-geotiff" / "images" / "enmap_potsdam_tile_96_0.tif"
    cube = open_cube(tile)
    wl, fwhm = cube.wavelengths_nm, cube.fwhm_nm
    assert wl.size == 224 and fwhm is not None
    with pytest.raises(InputError) as err:
        resample_spectrum(src_wl, lib, wl, fwhm, source="library_berlin.sli")
    assert str(err.value) == ("library_berlin.sli: destination band at 418.24 nm is 41.76 nm "
                              "below the source spectrum's start (460 nm); at most 25 nm can "
                              "be extrapolated")
    bands = band_subset(wl, (440.0, 2400.0), cube.bad_bands, source=str(tile))
    assert bands.size == 206 and wl[bands[0]] > 440.0 and wl[bands[-1]] < 2400.0
    out = resample_spectrum(src_wl, lib, wl[bands], fwhm[bands])
    assert out.shape == (75, 206)
    i = names.index("concrete 1")
    for j in (0, 60, 150, 205):
        c, sigma = wl[bands[j]], fwhm[bands[j]] * SIGMA_PER_FWHM
        nodes = src_wl[(src_wl > c - 9 * sigma) & (src_wl < c + 9 * sigma)]
        num = quad(lambda x: np.interp(x, src_wl, lib[i]) * math.exp(-0.5 * ((x - c) / sigma) ** 2),
                   c - 9 * sigma, c + 9 * sigma, points=nodes, limit=200)[0]
        assert out[i, j] == pytest.approx(num / (sigma * math.sqrt(2 * math.pi)), abs=1e-10)
