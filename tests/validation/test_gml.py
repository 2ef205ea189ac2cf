"""Gaussian ML: Bayes decisions, the chi^2 rejection threshold, singular covariances, agreement."""

import numpy as np
import pytest
from scipy import stats

from validation.gml import UNCLASSIFIED, confusion, gml_classify, gml_train, rejection_threshold


def _gauss(rng, n, mean, cov):
    return rng.multivariate_normal(mean, cov, size=n)


@pytest.mark.parametrize("p", [0.05, 0.2])
def test_threshold_rejects_fraction_p_of_gaussian_samples(p):
    rng = np.random.default_rng(0)
    B = 5
    A = rng.normal(size=(B, B))
    cov = A @ A.T + np.eye(B)
    X = _gauss(rng, 40000, np.zeros(B), cov)
    model = gml_train(X[:20000], np.zeros(20000, int))
    cls = gml_classify(model, X[20000:], threshold=p)
    frac = np.mean(cls == UNCLASSIFIED)
    assert abs(frac - p) < 4 * np.sqrt(p * (1 - p) / 20000) + 0.005


def test_threshold_is_chi2_quantile():
    assert np.isclose(rejection_threshold(0.05, 3), stats.chi2.ppf(0.95, 3))


def test_decisions_equal_direct_bayes_with_priors():
    rng = np.random.default_rng(1)
    B = 3
    m0, m1 = np.zeros(B), np.full(B, 1.0)
    c0, c1 = np.eye(B), np.diag([2.0, 0.5, 1.0])
    X = np.vstack([_gauss(rng, 500, m0, c0), _gauss(rng, 500, m1, c1)])
    lab = np.r_[np.zeros(500, int), np.ones(500, int)]
    pri = [0.8, 0.2]
    model = gml_train(X, lab, priors=pri)
    cls, rules = gml_classify(model, X, rule_images=True)
    # Direct Eq. 2.11-2.12 with the fitted statistics.
    post = np.stack([pri[k] * stats.multivariate_normal(model.means[k], model.covs[k]).pdf(X)
                     for k in range(2)], axis=1)
    assert np.array_equal(cls, np.argmax(post, axis=1))
    assert np.allclose(rules - rules.max(axis=1, keepdims=True),
                       np.log(post) - np.log(post).max(axis=1, keepdims=True), atol=1e-8)


def test_cube_input_and_unclassified_nan():
    rng = np.random.default_rng(2)
    cube = rng.normal(size=(10, 12, 4))
    cube[0, 0, 1] = np.nan
    roi = np.zeros((10, 12), int)
    model = gml_train(cube, roi)
    out = gml_classify(model, cube)
    assert out.shape == (10, 12) and out[0, 0] == UNCLASSIFIED and (out.ravel()[1:] == 0).all()


def test_singular_covariance_reported_and_regularised():
    rng = np.random.default_rng(3)
    B = 6
    few = rng.normal(size=(4, B))                           # fewer samples than bands
    const = np.tile(rng.normal(size=B), (50, 1))            # all equal: zero covariance
    sat = rng.normal(size=(60, B)); sat[:, 2] = 7.0          # one saturated band
    ok = rng.normal(size=(200, B))
    X = np.vstack([few, const, sat, ok])
    lab = np.r_[np.zeros(4), np.ones(50), np.full(60, 2), np.full(200, 3)].astype(int)
    model = gml_train(X, lab, names={0: "few", 1: "const", 2: "sat", 3: "ok"})
    rep = {r["name"]: r for r in model.report}
    assert rep["few"]["regularised"] and rep["few"]["rank"] == 3
    assert rep["const"]["regularised"] and rep["const"]["rank"] == 0
    assert rep["sat"]["regularised"] and rep["sat"]["rank"] == B - 1
    assert not rep["ok"]["regularised"] and rep["ok"]["rank"] == B
    cls = gml_classify(model, X)
    assert np.isfinite(model.logdet).all()
    assert np.mean(cls[-200:] == 3) > 0.5 and np.mean(cls[4:54] == 1) == 1.0


def test_confusion_agreement_and_kappa():
    a = np.array([0, 0, 1, 1, -1, 2])
    b = np.array([0, 1, 1, 1, -1, 0])
    c = confusion(a, b)
    assert c["labels"] == [-1, 0, 1, 2]
    assert c["matrix"] == [[1, 0, 0, 0], [0, 1, 1, 0], [0, 0, 2, 0], [0, 1, 0, 0]]
    assert np.isclose(c["agreement"], 4 / 6)
    po, pe = 4 / 6, (1 * 1 + 2 * 2 + 2 * 3 + 1 * 0) / 36
    assert np.isclose(c["kappa"], (po - pe) / (1 - pe))
