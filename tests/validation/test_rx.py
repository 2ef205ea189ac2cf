"""RX against SPy's windowed rx, a direct evaluation of Eq. 2.22 and its null law."""

import numpy as np
import pytest
import spectral

from validation.histograms import ks_1samp
from validation.rx import (count_detections, detections, rx_global, rx_local, rx_matched,
                           rx_null_cdf, rx_null_ppf, rx_two_step, target_vector)


@pytest.fixture(scope="module")
def cube():
    rng = np.random.default_rng(7)
    A = rng.normal(size=(5, 5)) + 2 * np.eye(5)
    c = rng.normal(size=(40, 44, 5)) @ A + 10.0
    c[20, 20] += 6
    return c


def direct_eq_2_22(cube, i, j, N, S, b=None):
    """Eq. 2.22 at one pixel from its definition, windows clipped at the border."""
    R, C, B = cube.shape
    h, t = N // 2, S // 2
    rows, cols = np.arange(max(0, i - h), min(R, i + h + 1)), np.arange(max(0, j - h), min(C, j + h + 1))
    X = cube[np.ix_(rows, cols)].reshape(-1, B).T                 # bands x n
    n = X.shape[1]
    Xb = X - X.mean(axis=1, keepdims=True)
    M = Xb @ Xb.T / n
    inT = (np.abs(rows - i) <= t)[:, None] & (np.abs(cols - j) <= t)[None, :]
    Sv = inT.ravel().astype(float)
    Sv /= np.linalg.norm(Sv)
    s = Xb @ Sv
    q = s @ np.linalg.solve(M, s)
    if b is None:
        return q / (1 - q / n)
    return (b @ np.linalg.solve(M, s)) ** 2 / ((1 - q / n) * (b @ np.linalg.solve(M, b)))


def test_spy_mode_equals_spectral_rx(cube):
    ours = rx_local(cube, window=15, target=3, mode="spy")
    spy = np.asarray(spectral.rx(cube, window=(3, 15)), float)
    rel = np.abs(ours - spy) / np.abs(spy).max()
    assert rel[8:32, 8:36].max() < 1e-4
    # SPy shifts its windows at the border; so does mode="spy".
    assert rel.max() < 1e-4


def test_spy_mode_other_window_pair(cube):
    ours = rx_local(cube[:30, :33], window=11, target=5, mode="spy")
    spy = np.asarray(spectral.rx(cube[:30, :33], window=(5, 11)), float)
    assert (np.abs(ours - spy) / np.abs(spy).max()).max() < 1e-4


@pytest.mark.parametrize("ij", [(20, 20), (12, 25), (26, 14), (0, 0), (3, 43), (39, 20)])
def test_thesis_mode_equals_direct_eq_2_22(cube, ij):
    ours = rx_local(cube, window=15, target=3)
    r = direct_eq_2_22(cube, *ij, 15, 3)
    assert abs(ours[ij] - r) <= 1e-8 * abs(r)


def test_matched_mode_equals_direct_and_reduces_to_anomaly(cube):
    rng = np.random.default_rng(1)
    b = rng.normal(size=5)
    mf = rx_matched(cube, b, window=13, target=3)
    for ij in [(20, 20), (5, 30), (33, 8)]:
        r = direct_eq_2_22(cube, *ij, 13, 3, b)
        assert abs(mf[ij] - r) <= 1e-8 * abs(r)
    # With b = XS at a pixel, Eq. 2.22 is the anomaly statistic there.
    s = target_vector(cube, 20, 20, 13, 3)
    assert np.isclose(rx_matched(cube, s, 13, 3)[20, 20], rx_local(cube, 13, 3)[20, 20], rtol=1e-10)


def test_anomaly_finds_the_planted_target(cube):
    r = rx_local(cube, window=15, target=1)
    assert np.unravel_index(np.nanargmax(r), r.shape) == (20, 20)
    ts = rx_two_step(cube, window=15, target=1)
    assert ts["peak"] == (20, 20)
    assert np.nanargmax(ts["matched"].image) == 20 * 44 + 20


def test_global_equals_spectral_rx(cube):
    assert np.allclose(rx_global(cube), spectral.rx(cube), rtol=1e-9, atol=1e-9)


def test_inversion_counts_well_posed_regularised_failed():
    rng = np.random.default_rng(4)
    c = rng.normal(size=(30, 30, 4))
    c[:, :12, 3] = 2.0 * c[:, :12, 0] - c[:, :12, 1]      # rank-deficient on the left
    c[:, 22:, :] = 1.0                                     # constant on the right
    res = rx_local(c, window=7, target=3, full_output=True)
    k = res.counts
    assert k["well_posed"] + k["regularised"] + k["failed"] == 900
    assert (res.status[:, :9] == 1).all()                  # window fully in the dependent part
    assert (res.status[:, 25:] == 2).all() and np.isnan(res.image[:, 25:]).all()
    assert (res.status[:, 14:19] == 0).all()
    assert np.isfinite(res.image[:, :9]).all()
    assert k["regularised"] >= 270 and k["failed"] >= 150


def test_null_distribution_is_covariance_free():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    c = rng.normal(size=(120, 120, 6)) @ A + 5
    for mode, n in (("thesis", 15 * 15), ("spy", 15 * 15 - 9)):
        r = rx_local(c, 15, 3, mode=mode)[8:-8:4, 8:-8:4].ravel()   # spaced samples, nearly independent
        ks = ks_1samp(r, lambda x: rx_null_cdf(x, 6, n, 9, mode))
        assert ks["pvalue"] > 1e-3, (mode, ks)
    thr = rx_null_ppf(0.01, 6, 225, 9)
    assert np.isclose(rx_null_cdf(thr, 6, 225, 9), 0.99)


def test_detection_list():
    img = np.zeros((20, 20))
    img[3:5, 3:5] = 5.0; img[4, 4] = 7.0
    img[15, 10] = 9.0
    lab = np.zeros((20, 20), int); lab[15, 10] = 3
    d = detections(img, 1.0, labels=lab, label_names={3: "tarp", 0: "grass"})
    assert [(x["row"], x["col"], x["pixels"]) for x in d] == [(15, 10, 1), (4, 4, 4)]
    assert d[0]["name"] == "tarp" and d[1]["name"] == "grass"
    assert count_detections(img, 6.0) == 2 and count_detections(img, 8.0) == 1
