"""ROI mean spectra and their errors (thesis §4.2, Figs. 4.3-4.6).

Each figure of the thesis overlays the measured and synthetic mean radiance
of one target's region of interest and captions it with the RMS error
between the two curves and the mean percent error of the synthetic against
the measured spectrum across the bands.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage, sparse


def roi_masks(labels, ids=None, *, erode: int = 0, min_pixels: int = 1) -> dict[int, np.ndarray]:
    """Boolean masks per region id from a label image.

    ``erode`` pixels are peeled off each region so that its mean is not mixed
    with its neighbours (the thesis chose unmixed control points); a region
    that would shrink below ``min_pixels`` keeps its full extent.
    """
    lab = np.asarray(labels)
    if ids is None:
        ids = [int(v) for v in np.unique(lab) if v >= 0]
    out = {}
    for i in ids:
        m = lab == i
        if erode > 0:
            e = ndimage.binary_erosion(m, iterations=int(erode))
            if e.sum() >= min_pixels:
                m = e
        if m.sum() >= min_pixels:
            out[int(i)] = m
    return out


def roi_spectra(cube, labels, ids=None) -> dict:
    """Mean and standard deviation spectrum of each labelled region.

    Parameters
    ----------
    cube : array_like (rows, cols, bands)
    labels : int array (rows, cols); regions are ids >= 0
    ids : sequence of int, optional  (default: all ids present)

    Returns
    -------
    dict with ``ids`` (list), ``mean`` (K, B), ``std`` (K, B), ``count`` (K,).
    Non-finite pixels are left out of the means.
    """
    X = np.asarray(cube, dtype=np.float64)
    R, C, B = X.shape
    lab = np.asarray(labels).reshape(-1)
    if ids is None:
        ids = [int(v) for v in np.unique(lab) if v >= 0]
    ids = list(map(int, ids))
    flat = X.reshape(-1, B)
    ok = np.isfinite(flat).all(axis=1)
    K = len(ids)
    idv = np.asarray(ids, np.int64)
    srt = np.argsort(idv)
    pos = np.clip(np.searchsorted(idv[srt], lab), 0, max(K - 1, 0))
    hit = ok & (idv[srt][pos] == lab) if K else np.zeros(lab.shape, bool)
    sub = flat[hit]
    # One sparse region-indicator product gives every region's sums at once.
    ind = sparse.csr_matrix((np.ones(sub.shape[0]), (srt[pos[hit]], np.arange(sub.shape[0]))),
                            shape=(K, sub.shape[0]))
    cnt = np.asarray(ind.sum(axis=1)).ravel()
    s1 = np.asarray(ind @ sub)
    s2 = np.asarray(ind @ (sub * sub))
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = s1 / cnt[:, None]
        var = np.maximum(s2 / cnt[:, None] - mean ** 2, 0.0)
    return {"ids": ids, "mean": mean, "std": np.sqrt(var), "count": cnt.astype(np.int64)}


def spectral_errors(measured, synthetic, bbl=None) -> dict:
    """RMS error and mean percent error of a synthetic spectrum against a measured one.

    ``rms = sqrt(mean_b (L_syn - L_meas)^2)`` and
    ``percent = mean_b 100 (L_syn - L_meas) / L_meas`` over the good bands
    (``bbl`` true), signed as in the thesis's captions (e.g. -26.64 %).
    Works on single spectra ``(B,)`` or stacks ``(K, B)``.
    """
    m = np.asarray(measured, dtype=np.float64)
    s = np.asarray(synthetic, dtype=np.float64)
    if bbl is not None:
        g = np.asarray(bbl, bool)
        m, s = m[..., g], s[..., g]
    d = s - m
    rms = np.sqrt(np.mean(d ** 2, axis=-1))
    with np.errstate(divide="ignore", invalid="ignore"):
        pct = np.mean(100.0 * d / m, axis=-1)
    return {"rms": rms, "percent": pct}


def compare_roi_spectra(measured, synthetic, labels, ids=None, bbl=None, names=None) -> dict:
    """Figs. 4.3-4.6 as numbers: per ROI mean spectra of both images and their errors.

    Returns a dict with ``rois`` (list of per-ROI dicts: id, name, pixels,
    measured/synthetic mean and std spectra, rms, percent) and the overall
    ``rms`` across ROIs.
    """
    a = roi_spectra(measured, labels, ids)
    b = roi_spectra(synthetic, labels, a["ids"])
    err = spectral_errors(a["mean"], b["mean"], bbl)
    rois = []
    for k, i in enumerate(a["ids"]):
        rois.append({
            "id": i, "name": str((names or {}).get(i, i)), "pixels": int(a["count"][k]),
            "measured": a["mean"][k], "synthetic": b["mean"][k],
            "measured_std": a["std"][k], "synthetic_std": b["std"][k],
            "rms": float(err["rms"][k]), "percent": float(err["percent"][k]),
        })
    finite = np.isfinite(err["rms"])
    overall = float(np.sqrt(np.mean(err["rms"][finite] ** 2))) if finite.any() else float("nan")
    return {"rois": rois, "rms": overall}
