"""Gaussian maximum-likelihood classification (Richards 1999; thesis §2.3.2, §4.3).

The discriminant of class ``i`` for a pixel spectrum ``x`` (Eqs. 2.11-2.12,
with the class-independent ``p(x)`` dropped and logarithms taken) is

    g_i(x) = ln p(i) - 1/2 ln |S_i| - 1/2 (x - M_i)^T S_i^-1 (x - M_i)

and the pixel goes to the class with the largest ``g_i``.  ENVI's threshold
probability leaves a pixel unclassified when it is improbable under the
winning class: with ``B`` bands ``(x - M_i)^T S_i^-1 (x - M_i)`` is chi^2_B
distributed for the class's own pixels, so the pixel is rejected when it
exceeds ``chi^2_{1-p}(B)`` (the ``1 - p`` quantile), and a fraction ``p`` of a
class's own Gaussian pixels is rejected.

Class covariances that are singular or nearly so (fewer training pixels than
bands, a saturated or constant band) are reported and regularised by adding
``ridge * trace(S)/B`` to the diagonal, never crashed on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import linalg, stats

UNCLASSIFIED = -1


@dataclass
class GMLModel:
    """Class statistics for :func:`gml_classify`.

    Attributes
    ----------
    labels : list of int       class ids, in the order of the other arrays
    means : ndarray (K, B)
    covs : ndarray (K, B, B)   covariances as used (after any regularisation)
    chol : ndarray (K, B, B)   lower Cholesky factors of ``covs``
    logdet : ndarray (K,)
    priors : ndarray (K,)
    n_train : ndarray (K,)
    report : list of dict      per class: rank, condition, whether regularised
    names : dict id -> name
    """

    labels: list
    means: np.ndarray
    covs: np.ndarray
    chol: np.ndarray
    logdet: np.ndarray
    priors: np.ndarray
    n_train: np.ndarray
    report: list = field(default_factory=list)
    names: dict = field(default_factory=dict)

    @property
    def bands(self) -> int:
        return int(self.means.shape[1])


def _flatten(cube):
    X = np.asarray(cube, dtype=np.float64)
    if X.ndim == 3:
        return X.reshape(-1, X.shape[2]), X.shape[:2]
    if X.ndim == 2:
        return X, (X.shape[0],)
    raise ValueError("cube must be (rows, cols, bands) or (pixels, bands)")


def gml_train(cube, roi, classes=None, *, priors="equal", names=None,
              rcond: float = 1e-10, ridge: float = 1e-6) -> GMLModel:
    """Estimate class means and covariances from training ROIs.

    Parameters
    ----------
    cube : array_like (rows, cols, bands) or (pixels, bands)
    roi : int array (rows, cols) or (pixels,)
        Training class id per pixel; ids not in ``classes`` (e.g. -1) are ignored.
    classes : sequence of int, optional
        Classes to train (default: every id >= 0 present in ``roi``).
    priors : "equal" | "proportional" | sequence | dict id -> p
        ``p(i)`` of Eq. 2.12; "proportional" uses the training counts.
    rcond : float
        Eigenvalue ratio below which a covariance counts as singular.
    ridge : float
        Relative diagonal loading applied to singular covariances.

    Returns
    -------
    GMLModel
    """
    X, _ = _flatten(cube)
    lab = np.asarray(roi).reshape(-1)
    if lab.shape[0] != X.shape[0]:
        raise ValueError("roi must have one label per pixel")
    ok = np.isfinite(X).all(axis=1)
    if classes is None:
        classes = [int(c) for c in np.unique(lab[ok]) if c >= 0]
    B = X.shape[1]
    K = len(classes)
    means = np.zeros((K, B)); covs = np.zeros((K, B, B)); chol = np.zeros((K, B, B))
    logdet = np.zeros(K); n_train = np.zeros(K, np.int64); report = []
    for k, cid in enumerate(classes):
        Xi = X[ok & (lab == cid)]
        n = Xi.shape[0]
        n_train[k] = n
        entry = {"class": int(cid), "name": str((names or {}).get(cid, cid)), "n_train": int(n)}
        if n == 0:
            means[k] = np.nan
            S = np.eye(B)
            entry.update(rank=0, condition=float("inf"), regularised=True, empty=True)
        else:
            means[k] = Xi.mean(axis=0)
            D = Xi - means[k]
            S = D.T @ D / max(n - 1, 1)
            w = np.linalg.eigvalsh(S)
            wmax = max(float(w[-1]), 0.0)
            # Variances below ~1e-14 of the signal's mean square are rounding
            # noise of the mean removal, not spread: an all-constant band.
            floor = 1e-14 * float(np.mean(Xi * Xi))
            tol = max(rcond * wmax, floor)
            rank = int(np.sum(w > tol))
            cond = float(wmax / w[0]) if w[0] > floor else float("inf")
            singular = rank < B
            entry.update(rank=rank, condition=cond, regularised=bool(singular))
            if singular:
                lam = max(ridge * float(np.trace(S)) / B, 1e4 * floor, 1e-300)
                S = S + lam * np.eye(B)
                entry["ridge"] = lam
        covs[k] = S
        Lk = np.linalg.cholesky(S)
        chol[k] = Lk
        logdet[k] = 2.0 * np.sum(np.log(np.diag(Lk)))
        report.append(entry)
    if isinstance(priors, str):
        if priors == "equal":
            pr = np.full(K, 1.0 / max(K, 1))
        elif priors == "proportional":
            pr = n_train / max(n_train.sum(), 1)
        else:
            raise ValueError("priors must be 'equal', 'proportional' or explicit")
    elif isinstance(priors, dict):
        pr = np.array([float(priors[c]) for c in classes])
    else:
        pr = np.asarray(priors, dtype=np.float64)
    if pr.shape != (K,):
        raise ValueError("one prior per class")
    pr = pr / pr.sum()
    return GMLModel(list(map(int, classes)), means, covs, chol, logdet, pr, n_train,
                    report, dict(names or {}))


def mahalanobis2(model: GMLModel, cube, chunk: int = 262144) -> np.ndarray:
    """Squared Mahalanobis distance of every pixel to every class, ``(..., K)``."""
    X, shape = _flatten(cube)
    K = len(model.labels)
    out = np.empty((X.shape[0], K))
    for s in range(0, X.shape[0], chunk):
        Xs = X[s:s + chunk]
        for k in range(K):
            Y = linalg.solve_triangular(model.chol[k], (Xs - model.means[k]).T, lower=True,
                                        check_finite=False)
            out[s:s + chunk, k] = np.einsum("ij,ij->j", Y, Y)
    return out.reshape(*shape, K)


def rejection_threshold(p: float, bands: int) -> float:
    """``chi^2_{1-p}(B)``: the Mahalanobis^2 above which a pixel is left unclassified."""
    return float(stats.chi2.isf(float(p), int(bands)))


def gml_classify(model: GMLModel, cube, threshold: float | None = None, *,
                 rule_images: bool = False):
    """Classify pixels by the largest Gaussian ML discriminant (Eqs. 2.11-2.12).

    Parameters
    ----------
    model : GMLModel
    cube : array_like (rows, cols, bands) or (pixels, bands)
    threshold : float, optional
        ENVI-style probability threshold ``p`` in (0, 1): a pixel whose
        Mahalanobis^2 to its winning class exceeds ``chi^2_{1-p}(B)`` is
        unclassified (-1).  None or 0 classifies every pixel.
    rule_images : bool
        Also return the discriminants ``g_i`` (the rule images), ``(..., K)``.

    Returns
    -------
    class map (int, -1 unclassified; also for pixels with non-finite values),
    and the rule images if asked.
    """
    X, shape = _flatten(cube)
    d2 = mahalanobis2(model, X).reshape(-1, len(model.labels))
    with np.errstate(divide="ignore"):
        g = np.log(model.priors)[None, :] - 0.5 * model.logdet[None, :] - 0.5 * d2
    g[:, ~np.isfinite(model.means).all(axis=1)] = -np.inf
    win = np.argmax(g, axis=1)
    labels = np.asarray(model.labels, np.int64)
    cls = labels[win] if len(labels) else np.full(X.shape[0], UNCLASSIFIED)
    bad = ~np.isfinite(g[np.arange(g.shape[0]), win])
    if threshold:
        lim = rejection_threshold(threshold, model.bands)
        bad |= d2[np.arange(d2.shape[0]), win] > lim
    cls = np.where(bad, UNCLASSIFIED, cls).reshape(shape)
    if rule_images:
        return cls, g.reshape(*shape, len(model.labels))
    return cls


def confusion(a, b, labels=None, mask=None) -> dict:
    """Confusion between two class maps (rows: ``a``, columns: ``b``).

    Unclassified (-1) is a category of its own.  Returns the matrix, the
    label order, the overall agreement (fraction of pixels with the same
    label) and Cohen's kappa.
    """
    a = np.asarray(a).ravel(); b = np.asarray(b).ravel()
    if mask is not None:
        m = np.asarray(mask, bool).ravel()
        a, b = a[m], b[m]
    if labels is None:
        labels = sorted(set(np.unique(a).tolist()) | set(np.unique(b).tolist()))
    labels = [int(x) for x in labels]
    K = len(labels)
    keep = np.isin(a, labels) & np.isin(b, labels)
    ia = np.searchsorted(np.array(labels), a[keep]) if K else a[keep]
    ib = np.searchsorted(np.array(labels), b[keep]) if K else b[keep]
    cm = np.bincount(ia * K + ib, minlength=K * K).reshape(K, K) if K else np.zeros((0, 0), int)
    n = cm.sum()
    agree = float(np.trace(cm) / n) if n else float("nan")
    pe = float((cm.sum(0) * cm.sum(1)).sum() / n ** 2) if n else float("nan")
    kappa = float((agree - pe) / (1 - pe)) if n and pe < 1 else float("nan")
    return {"labels": labels, "matrix": cm.tolist(), "agreement": agree, "kappa": kappa,
            "pixels": int(n)}


def class_fractions(class_map, labels) -> dict:
    """Fraction of pixels in each class (and unclassified) of a map."""
    m = np.asarray(class_map).ravel()
    out = {int(l): float(np.mean(m == l)) for l in labels}
    out[UNCLASSIFIED] = float(np.mean(m == UNCLASSIFIED))
    return out
