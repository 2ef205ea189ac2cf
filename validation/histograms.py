"""Histograms of RX images and their distances (thesis §4.5, Figs. 4.27-4.28).

The thesis found the measured and synthetic RX histograms "nearly identical",
which is why one threshold served both images.  Here that judgement is a
number: the two-sample Kolmogorov-Smirnov statistic and the Jensen-Shannon
distance between the histograms, each image also compared with the
covariance-free null distribution of the statistic (chi^2_B in the large
sample limit; the exact Beta / F laws of :func:`validation.rx.rx_null_cdf`).
"""

from __future__ import annotations

import numpy as np
from scipy import special

from .rx import rx_null_cdf


def _finite(x):
    x = np.asarray(x, dtype=np.float64).ravel()
    return x[np.isfinite(x)]


def ks_2samp(a, b) -> dict:
    """Two-sample Kolmogorov-Smirnov: ``D = sup |F_a - F_b|`` and its asymptotic p-value."""
    a = np.sort(_finite(a)); b = np.sort(_finite(b))
    na, nb = a.size, b.size
    if na == 0 or nb == 0:
        return {"statistic": float("nan"), "pvalue": float("nan")}
    v = np.concatenate([a, b])
    fa = np.searchsorted(a, v, side="right") / na
    fb = np.searchsorted(b, v, side="right") / nb
    d = float(np.max(np.abs(fa - fb)))
    en = np.sqrt(na * nb / (na + nb))
    return {"statistic": d, "pvalue": float(special.kolmogorov(en * d))}


def ks_1samp(a, cdf) -> dict:
    """One-sample KS of the sample ``a`` against a CDF callable."""
    a = np.sort(_finite(a))
    n = a.size
    if n == 0:
        return {"statistic": float("nan"), "pvalue": float("nan")}
    F = np.asarray(cdf(a), dtype=np.float64)
    i = np.arange(1, n + 1)
    d = float(max(np.max(i / n - F), np.max(F - (i - 1) / n)))
    return {"statistic": d, "pvalue": float(special.kolmogorov(np.sqrt(n) * d))}


def jensen_shannon(p, q, base: float = 2.0) -> float:
    """Jensen-Shannon distance (square root of the divergence) of two histograms.

    With ``base=2`` it lies in [0, 1]; equals ``scipy.spatial.distance.jensenshannon``.
    """
    p = np.asarray(p, dtype=np.float64); q = np.asarray(q, dtype=np.float64)
    p = p / p.sum(); q = q / q.sum()
    m = 0.5 * (p + q)

    def kl(a):
        nz = a > 0
        return np.sum(a[nz] * np.log(a[nz] / m[nz]))

    js = 0.5 * (kl(p) + kl(q)) / np.log(base)
    return float(np.sqrt(max(js, 0.0)))


def rx_histograms(rx_measured, rx_synthetic, *, bins: int = 100, upper: float | None = None,
                  quantile: float = 0.999, bands: int | None = None, n: int | None = None,
                  n_target: int = 1, null_mode: str = "thesis") -> dict:
    """Histograms of two RX images on common bins with their distances.

    Parameters
    ----------
    rx_measured, rx_synthetic : RX images (NaN ignored)
    bins : int
    upper : float, optional
        Top of the common range (default: the ``quantile`` of both images
        pooled; values above fall in an overflow count, not the histogram).
    bands, n, n_target, null_mode :
        Describe the null distribution (see :func:`validation.rx.rx_null_cdf`);
        with ``bands`` given, the expected histogram under H0 and the KS
        distance of each image to it are included, plus the chi^2_B curve.

    Returns
    -------
    dict: ``edges``, ``measured``, ``synthetic`` (counts), ``overflow``,
    ``ks`` (two-sample), ``js_distance``, and if ``bands``: ``expected``
    (null counts scaled to the measured sample), ``expected_chi2``,
    ``ks_measured_vs_null``, ``ks_synthetic_vs_null``.
    """
    a, b = _finite(rx_measured), _finite(rx_synthetic)
    both = np.concatenate([a, b])
    if upper is None:
        upper = float(np.quantile(both, quantile)) if both.size else 1.0
    lower = min(0.0, float(both.min())) if both.size else 0.0
    if not upper > lower:
        upper = lower + 1.0
    edges = np.linspace(lower, upper, bins + 1)
    ha, _ = np.histogram(a, edges)
    hb, _ = np.histogram(b, edges)
    out = {
        "edges": edges, "measured": ha, "synthetic": hb,
        "overflow": {"measured": int(np.sum(a > upper)), "synthetic": int(np.sum(b > upper))},
        "ks": ks_2samp(a, b),
        "js_distance": jensen_shannon(ha + 1e-300, hb + 1e-300) if ha.sum() and hb.sum() else float("nan"),
        "median": {"measured": float(np.median(a)) if a.size else float("nan"),
                   "synthetic": float(np.median(b)) if b.size else float("nan")},
    }
    if bands is not None:
        nn = n if n is not None else 10 ** 9
        cdf = (lambda r: rx_null_cdf(r, bands, nn, n_target, null_mode)) if null_mode != "chi2" \
            else (lambda r: rx_null_cdf(r, bands, 0, 0, "chi2"))
        out["expected"] = np.diff(cdf(edges)) * a.size
        out["expected_chi2"] = np.diff(rx_null_cdf(edges, bands, 0, 0, "chi2")) * a.size
        out["ks_measured_vs_null"] = ks_1samp(a, cdf)
        out["ks_synthetic_vs_null"] = ks_1samp(b, cdf)
        out["null"] = {"mode": null_mode, "bands": int(bands), "n": n, "n_target": int(n_target)}
    return out
