"""Spearman (Eq. 2.10), ROI spectra and errors, histogram distances against SciPy."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy import spatial, stats

from validation.histograms import jensen_shannon, ks_1samp, ks_2samp, rx_histograms
from validation.rank import pick_bands, rank_order_correlation, rank_table, rankdata, spearman
from validation.spectra import compare_roi_spectra, roi_masks, roi_spectra, spectral_errors


@pytest.mark.filterwarnings("ignore::scipy.stats.ConstantInputWarning")
@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 6), st.integers(0, 6)), min_size=3, max_size=30))
def test_spearman_equals_scipy_with_ties(pairs):
    x, y = map(np.array, zip(*pairs))
    want = stats.spearmanr(x, y).statistic
    got = spearman(x, y)
    if np.isnan(want):
        assert np.isnan(got)
    else:
        assert abs(got - want) < 1e-12


def test_spearman_eq_2_10_without_ties():
    x = np.array([3.0, 1.0, 4.0, 1.5, 9.0, 2.6])
    y = np.array([2.0, 0.5, 5.0, 1.0, 7.0, 3.0])
    rx, ry = rankdata(x), rankdata(y)
    n = 6
    assert spearman(x, y) == pytest.approx(1 - 6 * np.sum((rx - ry) ** 2) / (n ** 3 - n))
    assert spearman(x, -x) == pytest.approx(-1.0)


def test_rankdata_equals_scipy():
    x = np.array([2, 2, 1, 5, 5, 5, 0])
    assert np.array_equal(rankdata(x), stats.rankdata(x))


def test_rank_table_orders_darkest_first():
    t = rank_table([5.0, 1.0, 3.0], [4.0, 2.0, 1.0], ["a", "b", "c"])
    assert [r["measured"] for r in t["rows"]] == ["b", "c", "a"]
    assert [r["synthetic"] for r in t["rows"]] == ["c", "b", "a"]
    assert t["rho"] == pytest.approx(0.5)
    tabs = rank_order_correlation(np.eye(3), np.eye(3), ["a", "b", "c"], [0, 2], [400, 500, 600])
    assert [t["wavelength_nm"] for t in tabs] == [400, 600]


def test_pick_bands_only_good():
    wl = np.linspace(400, 700, 10)
    bbl = np.ones(10, bool); bbl[[0, 9]] = False
    assert pick_bands(wl, bbl, targets_nm=[400, 700]) == [1, 8]
    assert len(pick_bands(wl, bbl)) == 3


def test_roi_spectra_and_errors():
    rng = np.random.default_rng(0)
    cube = rng.normal(size=(8, 9, 4)) + 10
    lab = rng.integers(-1, 3, (8, 9))
    s = roi_spectra(cube, lab)
    for k, i in enumerate(s["ids"]):
        m = lab == i
        assert np.allclose(s["mean"][k], cube[m].mean(axis=0))
        assert np.allclose(s["std"][k], cube[m].std(axis=0))
        assert s["count"][k] == m.sum()
    meas, syn = np.array([10.0, 20.0, 40.0]), np.array([11.0, 18.0, 40.0])
    e = spectral_errors(meas, syn, bbl=[True, True, False])
    assert e["rms"] == pytest.approx(np.sqrt((1 + 4) / 2))
    assert e["percent"] == pytest.approx((10.0 - 10.0) / 2)
    c = compare_roi_spectra(cube, cube * 1.1, lab, names={0: "grass"})
    assert all(abs(r["percent"] - 10.0) < 1e-9 for r in c["rois"])
    assert c["rois"][0]["name"] == "grass"


def test_roi_masks_erode_keeps_small_regions():
    lab = np.zeros((10, 10), int); lab[:, 5:] = 1; lab[0, 0] = 2
    m = roi_masks(lab, erode=1, min_pixels=1)
    assert m[0].sum() < 50 and m[2].sum() == 1


def test_ks_and_js_equal_scipy():
    rng = np.random.default_rng(1)
    a, b = rng.chisquare(5, 3000), rng.chisquare(5.5, 2000)
    assert ks_2samp(a, b)["statistic"] == pytest.approx(stats.ks_2samp(a, b).statistic, abs=1e-12)
    ks1 = ks_1samp(a, lambda x: stats.chi2.cdf(x, 5))
    want = stats.kstest(a, stats.chi2(5).cdf)
    assert ks1["statistic"] == pytest.approx(want.statistic, abs=1e-12)
    p, q = rng.random(20), rng.random(20)
    assert jensen_shannon(p, q) == pytest.approx(spatial.distance.jensenshannon(p, q, base=2), abs=1e-12)


def test_rx_histograms_chi2_expectation():
    rng = np.random.default_rng(2)
    a, b = rng.chisquare(6, 20000), rng.chisquare(6, 20000)
    h = rx_histograms(a, b, bins=50, bands=6, null_mode="chi2")
    assert h["ks"]["pvalue"] > 1e-3 and h["js_distance"] < 0.05
    assert h["ks_measured_vs_null"]["pvalue"] > 1e-3
    assert np.sum(h["expected"]) == pytest.approx(np.sum(h["measured"]) + h["overflow"]["measured"], rel=0.01)
    hb = rx_histograms(a, 2 * b, bins=50)
    assert hb["ks"]["statistic"] > 0.2 and hb["js_distance"] > 0.2
