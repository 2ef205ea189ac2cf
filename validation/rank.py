"""Rank-order correlation of ROI brightness (thesis §2.3.1, §4.2.4, Figs. 4.7-4.12).

Each control region is ranked by its brightness independently in the
measured and the synthetic image (rank 1 the darkest); Spearman's

    rho = 1 - 6 sum (R_i - R'_i)^2 / (n^3 - n)                (Eq. 2.10)

then says how well the synthetic image keeps the measured ordering, blind to
gain and bias.  Eq. 2.10 holds for distinct ranks; with ties the ranks are
averaged and rho is the Pearson correlation of the ranks, to which Eq. 2.10
reduces when there are none (the same definition as ``scipy.stats.spearmanr``).
"""

from __future__ import annotations

import numpy as np


def rankdata(x) -> np.ndarray:
    """Ranks 1..n, ties given the mean of the ranks they span."""
    x = np.asarray(x, dtype=np.float64).ravel()
    order = np.argsort(x, kind="mergesort")
    xs = x[order]
    # Runs of equal values share the average of their positions.
    start = np.r_[True, xs[1:] != xs[:-1]]
    run = np.cumsum(start) - 1
    first = np.flatnonzero(start)
    last = np.r_[first[1:], len(xs)] - 1
    avg = (first + last) / 2.0 + 1.0
    ranks = np.empty(len(x))
    ranks[order] = avg[run]
    return ranks


def spearman(x, y) -> float:
    """Spearman rank-order correlation coefficient rho (Eq. 2.10, ties averaged).

    Pairs where either value is non-finite are dropped.  Returns NaN for
    fewer than two pairs or a constant input.
    """
    x = np.asarray(x, dtype=np.float64).ravel()
    y = np.asarray(y, dtype=np.float64).ravel()
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    n = x.size
    if n < 2:
        return float("nan")
    rx, ry = rankdata(x), rankdata(y)
    if len(np.unique(rx)) == n and len(np.unique(ry)) == n:
        d = rx - ry
        return float(1.0 - 6.0 * np.sum(d * d) / (n ** 3 - n))
    a, b = rx - rx.mean(), ry - ry.mean()
    den = np.sqrt(np.sum(a * a) * np.sum(b * b))
    return float(np.sum(a * b) / den) if den > 0 else float("nan")


def rank_table(measured, synthetic, names) -> dict:
    """One ranked table (Figs. 4.7-4.12): ROIs ordered darkest to brightest in each image.

    Parameters
    ----------
    measured, synthetic : (K,) brightness of each ROI in one band
    names : sequence of K names

    Returns
    -------
    dict with ``rho``, ``rows`` (rank, measured name, synthetic name) and
    ``ranks`` (per ROI: name, measured rank, synthetic rank).
    """
    m = np.asarray(measured, dtype=np.float64)
    s = np.asarray(synthetic, dtype=np.float64)
    names = [str(n) for n in names]
    ok = np.isfinite(m) & np.isfinite(s)
    idx = np.flatnonzero(ok)
    rm, rs = rankdata(m[idx]), rankdata(s[idx])
    om = idx[np.argsort(m[idx], kind="mergesort")]
    os_ = idx[np.argsort(s[idx], kind="mergesort")]
    rows = [{"rank": k + 1, "measured": names[om[k]], "synthetic": names[os_[k]]}
            for k in range(len(idx))]
    ranks = [{"name": names[i], "measured": float(rm[k]), "synthetic": float(rs[k])}
             for k, i in enumerate(idx)]
    return {"rho": spearman(m[idx], s[idx]), "rows": rows, "ranks": ranks, "n": int(len(idx))}


def pick_bands(wavelength_nm, bbl=None, targets_nm=None, count: int = 3) -> list[int]:
    """Band indices for the rank tables: nearest good bands to ``targets_nm``,
    or ``count`` good bands spread evenly (the thesis used three per image)."""
    wl = np.asarray(wavelength_nm, dtype=np.float64)
    good = np.flatnonzero(np.ones(wl.shape, bool) if bbl is None else np.asarray(bbl, bool))
    if good.size == 0:
        return []
    if targets_nm is not None:
        out = [int(good[np.argmin(np.abs(wl[good] - t))]) for t in targets_nm]
    else:
        pos = np.linspace(0, good.size - 1, min(count, good.size) + 2)[1:-1]
        out = [int(good[int(round(p))]) for p in pos]
    return sorted(dict.fromkeys(out))


def rank_order_correlation(measured_means, synthetic_means, names, band_indices,
                           wavelength_nm=None) -> list[dict]:
    """Rank tables and rho for each chosen band from ROI mean spectra ``(K, B)``."""
    M = np.asarray(measured_means, dtype=np.float64)
    S = np.asarray(synthetic_means, dtype=np.float64)
    out = []
    for b in band_indices:
        t = rank_table(M[:, b], S[:, b], names)
        t["band"] = int(b)
        if wavelength_nm is not None:
            t["wavelength_nm"] = float(np.asarray(wavelength_nm)[b])
        out.append(t)
    return out
