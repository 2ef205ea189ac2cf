"""RX anomaly and matched-filter detection (Reed & Yu 1990; thesis §2.3.4, §3.2.8, §4.5).

Two local forms are provided by :func:`rx_local`:

* ``mode="thesis"`` (default) -- the Reed-Yu-Stocker CFAR statistic of
  Eq. 2.22 as the thesis implemented it: ``X`` the ``N x N`` neighbourhood of
  the pixel (``n = N**2`` spectra as columns), ``M = (X - Xbar)(X - Xbar)^T / n``
  its covariance, ``S`` the indicator of the central ``S x S`` target window
  normalised so ``S^T S = 1``, and ``XS`` taken on the mean-removed ``X``.
  In anomaly mode ``b = XS`` (Eq. 2.21) and Eq. 2.22 reduces to
  ``r = q / (1 - q / n)`` with ``q = (XS)^T M^-1 (XS)``.
* ``mode="spy"`` -- SPy's ``spectral.rx(X, window=(inner, outer))``: the
  squared Mahalanobis distance of the centre pixel from the mean and sample
  covariance (``n - 1`` normalisation) of the outer window minus the inner
  one.  Windows are shifted, not clipped, at the image border, as SPy does.

In the thesis form the windows are clipped at the border (``n`` and the
target count shrink accordingly).

Local means and covariances come from running sums: per row block, column
sums of ``x`` and of the upper triangle of ``x x^T`` over the window's rows are
updated by adding the row entering and subtracting the row leaving, and a
horizontal running sum over those column sums gives each window's moments.
Each pixel then costs one Cholesky factorisation of a ``bands x bands``
matrix.  A matrix whose Cholesky pivots are relatively tiny (some band is an
almost exact linear combination of the others, e.g. a saturated or too-stable
region, as the thesis met in its noiseless renders) is regularised with a
ridge; one that fails even then yields NaN.  The counts of well-posed,
regularised and failed inversions are returned, as the thesis's IDL code
printed them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy import ndimage, special, stats

from ._parallel import n_workers, row_blocks, run_blocks

WELL_POSED, REGULARISED, FAILED = 0, 1, 2


@dataclass
class RXResult:
    """An RX image with its inversion bookkeeping.

    Attributes
    ----------
    image : ndarray (rows, cols) float64, NaN where the inversion failed
    status : ndarray (rows, cols) int8: 0 well-posed, 1 regularised, 2 failed
    counts : dict with ``well_posed``, ``regularised``, ``failed``
    params : dict of the settings used
    """

    image: np.ndarray
    status: np.ndarray
    counts: dict
    params: dict = field(default_factory=dict)

    def __array__(self, dtype=None, copy=None):
        return self.image if dtype is None else self.image.astype(dtype)


# ----------------------------------------------------------------------------
# numba kernels

@njit(nogil=True, cache=False, inline="always")
def _span(i, n, size, shift):
    """[start, stop) of a window of ``size`` centred on ``i`` in ``range(n)``."""
    if shift:
        s = i - size // 2
        if s < 0:
            s = 0
        if s > n - size:
            s = n - size
        return s, s + size
    return max(0, i - size // 2), min(n, i + size // 2 + 1)


@njit(nogil=True, cache=False)
def _accum_row(X, rr, col1, col2, sgn, second):
    C = X.shape[1]
    B = X.shape[2]
    for c in range(C):
        for k in range(B):
            col1[c, k] += sgn * X[rr, c, k]
        if second:
            p = 0
            for k in range(B):
                xk = sgn * X[rr, c, k]
                for l in range(k, B):
                    col2[c, p] += xk * X[rr, c, l]
                    p += 1


@njit(nogil=True, cache=False)
def _accum_col(col1, col2, cc, s1, s2, sgn, second):
    B = s1.shape[0]
    for k in range(B):
        s1[k] += sgn * col1[cc, k]
    if second:
        for p in range(s2.shape[0]):
            s2[p] += sgn * col2[cc, p]


@njit(nogil=True, cache=False)
def _cholesky(A, L, B, rcond, floor):
    """L L^T = A.  0: fine, 1: a pivot below rcond * A_kk, 2: a pivot <= floor."""
    flag = 0
    for j in range(B):
        d = A[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not (d > floor):
            return 2
        if d < rcond * A[j, j]:
            flag = 1
        ljj = math.sqrt(d)
        L[j, j] = ljj
        for i in range(j + 1, B):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / ljj
    return flag


@njit(nogil=True, cache=False)
def _forward(L, v, y, B):
    for i in range(B):
        s = v[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]


@njit(nogil=True, cache=False)
def _factor(M, L, B, rcond, ridge, floor):
    """Factor M, regularising it if needed; returns the inversion status.

    ``floor`` is the variance below which a pivot is rounding noise (a
    constant window), which no ridge can make meaningful.
    """
    st = _cholesky(M, L, B, rcond, floor)
    if st == 0:
        return WELL_POSED
    tr = 0.0
    for k in range(B):
        tr += M[k, k]
    lam = ridge * tr / B
    if not (lam > floor) or not math.isfinite(lam):
        return FAILED
    for k in range(B):
        M[k, k] += lam
    st = _cholesky(M, L, B, 0.0, floor)
    return REGULARISED if st == 0 else FAILED


@njit(nogil=True, cache=False)
def _rx_rows(X, r_start, r_stop, wo, wi, spy, matched, bvec, rcond, ridge, floor, out, status):
    R, C, B = X.shape
    P = B * (B + 1) // 2
    # SPy needs the inner window's covariance too; the thesis form only its sum.
    inner2 = spy
    oc1 = np.zeros((C, B)); oc2 = np.zeros((C, P))
    ic1 = np.zeros((C, B)); ic2 = np.zeros((C, P if inner2 else 1))
    so1 = np.zeros(B); so2 = np.zeros(P)
    si1 = np.zeros(B); si2 = np.zeros(P if inner2 else 1)
    M = np.zeros((B, B)); L = np.zeros((B, B))
    mu = np.zeros(B); s = np.zeros(B); y = np.zeros(B); z = np.zeros(B)
    ova = 0; ovb = 0; iva = 0; ivb = 0
    first = True
    for r in range(r_start, r_stop):
        oa, ob = _span(r, R, wo, spy)
        ia, ib = _span(r, R, wi, spy)
        if first:
            ova = oa; ovb = oa; iva = ia; ivb = ia
            first = False
        # Vertical running sums: rows enter at the bottom, leave at the top.
        for rr in range(max(ovb, oa), ob):
            _accum_row(X, rr, oc1, oc2, 1.0, True)
        for rr in range(ova, min(oa, ovb)):
            _accum_row(X, rr, oc1, oc2, -1.0, True)
        ova = oa; ovb = ob
        for rr in range(max(ivb, ia), ib):
            _accum_row(X, rr, ic1, ic2, 1.0, inner2)
        for rr in range(iva, min(ia, ivb)):
            _accum_row(X, rr, ic1, ic2, -1.0, inner2)
        iva = ia; ivb = ib
        nrow_o = ob - oa
        nrow_i = ib - ia
        so1[:] = 0.0; so2[:] = 0.0; si1[:] = 0.0; si2[:] = 0.0
        oha = 0; ohb = 0; iha = 0; ihb = 0
        hfirst = True
        for c in range(C):
            ca, cb = _span(c, C, wo, spy)
            ja, jb = _span(c, C, wi, spy)
            if hfirst:
                oha = ca; ohb = ca; iha = ja; ihb = ja
                hfirst = False
            for cc in range(max(ohb, ca), cb):
                _accum_col(oc1, oc2, cc, so1, so2, 1.0, True)
            for cc in range(oha, min(ca, ohb)):
                _accum_col(oc1, oc2, cc, so1, so2, -1.0, True)
            oha = ca; ohb = cb
            for cc in range(max(ihb, ja), jb):
                _accum_col(ic1, ic2, cc, si1, si2, 1.0, inner2)
            for cc in range(iha, min(ja, ihb)):
                _accum_col(ic1, ic2, cc, si1, si2, -1.0, inner2)
            iha = ja; ihb = jb
            n_o = nrow_o * (cb - ca)
            n_i = nrow_i * (jb - ja)
            if spy:
                n = n_o - n_i
                if n < 2:
                    out[r, c] = np.nan; status[r, c] = FAILED
                    continue
                for k in range(B):
                    mu[k] = (so1[k] - si1[k]) / n
                p = 0
                for k in range(B):
                    for l in range(k, B):
                        v = ((so2[p] - si2[p]) - n * mu[k] * mu[l]) / (n - 1)
                        M[k, l] = v; M[l, k] = v
                        p += 1
                st = _factor(M, L, B, rcond, ridge, floor)
                status[r, c] = st
                if st == FAILED:
                    out[r, c] = np.nan
                    continue
                for k in range(B):
                    s[k] = X[r, c, k] - mu[k]
                _forward(L, s, y, B)
                q = 0.0
                for k in range(B):
                    q += y[k] * y[k]
                out[r, c] = q
            else:
                n = n_o
                for k in range(B):
                    mu[k] = so1[k] / n
                p = 0
                for k in range(B):
                    for l in range(k, B):
                        v = so2[p] / n - mu[k] * mu[l]
                        M[k, l] = v; M[l, k] = v
                        p += 1
                st = _factor(M, L, B, rcond, ridge, floor)
                if st == FAILED:
                    out[r, c] = np.nan; status[r, c] = FAILED
                    continue
                rt = math.sqrt(n_i)
                for k in range(B):
                    s[k] = (si1[k] - n_i * mu[k]) / rt     # XS on mean-removed X
                _forward(L, s, y, B)
                q = 0.0
                for k in range(B):
                    q += y[k] * y[k]
                den = 1.0 - q / n
                if not (den > 1e-12):
                    out[r, c] = np.nan; status[r, c] = FAILED
                    continue
                if matched:
                    _forward(L, bvec, z, B)
                    bmb = 0.0; bms = 0.0
                    for k in range(B):
                        bmb += z[k] * z[k]
                        bms += z[k] * y[k]
                    out[r, c] = bms * bms / (den * bmb)
                else:
                    out[r, c] = q / den
                status[r, c] = st


# ----------------------------------------------------------------------------
# public API

def _as_cube(cube):
    X = np.asarray(cube, dtype=np.float64)
    if X.ndim != 3:
        raise ValueError("cube must be (rows, cols, bands)")
    # Removing the global mean first keeps the running second moments well
    # conditioned; every statistic here is invariant to that shift.
    return np.ascontiguousarray(X - X.reshape(-1, X.shape[2]).mean(axis=0))


def _counts(status):
    cnt = np.bincount(status.ravel(), minlength=3)
    return {"well_posed": int(cnt[0]), "regularised": int(cnt[1]), "failed": int(cnt[2])}


def _run(cube, window, target, spy, b, rcond, ridge, n_threads):
    window, target = int(window), int(target)
    if window % 2 == 0 or target % 2 == 0 or target > window or target < 1:
        raise ValueError("window and target must be odd with 1 <= target <= window")
    X = _as_cube(cube)
    R, C, B = X.shape
    # Running sums round at ~1e-13 of the centred data's mean square.
    floor = 1e-12 * float(np.mean(X * X)) if X.size else 0.0
    if spy and (window > R or window > C):
        raise ValueError("mode='spy' needs the outer window to fit in the image")
    out = np.empty((R, C), np.float64)
    status = np.zeros((R, C), np.int8)
    matched = b is not None
    bvec = np.ascontiguousarray(np.zeros(B) if b is None else np.asarray(b, np.float64).ravel())
    if bvec.shape[0] != B:
        raise ValueError("target spectrum must have one value per band")
    nt = n_workers(n_threads)

    def work(r0, r1):
        _rx_rows(X, r0, r1, window, target, spy, matched, bvec, float(rcond), float(ridge),
                 floor, out, status)

    run_blocks(work, row_blocks(R, nt, max(16, window)), nt)
    return out, status


def rx_local(cube, window: int = 45, target: int = 5, mode: str = "thesis", *,
             rcond: float = 1e-10, ridge: float = 1e-6, n_threads: int | None = None,
             full_output: bool = False):
    """Local RX anomaly detector.

    ``mode="thesis"``: Eq. 2.22 in anomaly mode (``b = XS``, Eq. 2.21),

        r = q / (1 - q / n),   q = (XS)^T M^-1 (XS),

    with ``X`` the ``window x window`` neighbourhood (``n`` spectra),
    ``M = (X - Xbar)(X - Xbar)^T / n`` and ``S`` the normalised indicator of the
    central ``target x target`` window.  Under the Gaussian null
    ``q / n ~ (1 - n_t/n) Beta(B/2, (n-1-B)/2)``: the CFAR property, see
    :func:`rx_null_cdf`.

    ``mode="spy"``: ``(x - mu)^T Sigma^-1 (x - mu)`` with ``mu``, ``Sigma`` the
    mean and ``n - 1`` covariance of the outer ``window`` minus the inner
    ``target`` window, as ``spectral.rx(cube, window=(target, window))``.

    Parameters
    ----------
    cube : array_like (rows, cols, bands)
    window : int
        Odd neighbourhood side N (45 in the thesis).
    target : int
        Odd target side S (5 in the thesis); the SPy inner window.
    mode : {"thesis", "spy"}
    rcond : float
        A Cholesky pivot below ``rcond`` times its diagonal marks the matrix
        ill-posed; it is then regularised.
    ridge : float
        Regularisation ``M + ridge * trace(M)/B * I``.
    full_output : bool
        Return an :class:`RXResult` (image, status, counts) instead of the image.

    Returns
    -------
    ndarray (rows, cols) float64, or :class:`RXResult`.
    """
    if mode not in ("thesis", "spy"):
        raise ValueError("mode must be 'thesis' or 'spy'")
    img, st = _run(cube, window, target, mode == "spy", None, rcond, ridge, n_threads)
    if not full_output:
        return img
    return RXResult(img, st, _counts(st), {"mode": mode, "window": int(window),
                                           "target": int(target), "kind": "anomaly"})


def rx_matched(cube, target_spectrum, window: int = 45, target: int = 5, *,
               rcond: float = 1e-10, ridge: float = 1e-6, n_threads: int | None = None,
               full_output: bool = False):
    """RX with a known target signature ``b`` (Eq. 2.22).

        r = (b^T M^-1 XS)^2 / ([1 - (XS)^T M^-1 XS / n] [b^T M^-1 b])

    with ``X``, ``M``, ``S`` as in :func:`rx_local` (thesis mode).  ``b`` is
    used as given; ``b = XS`` at a pixel gives back the anomaly statistic there.
    """
    img, st = _run(cube, window, target, False, target_spectrum, rcond, ridge, n_threads)
    if not full_output:
        return img
    return RXResult(img, st, _counts(st), {"mode": "thesis", "window": int(window),
                                           "target": int(target), "kind": "matched"})


def target_vector(cube, row: int, col: int, window: int = 45, target: int = 5) -> np.ndarray:
    """``XS`` (Eq. 2.21) at one pixel: the ML estimate of the target signature.

    The mean-removed sum over the clipped target window divided by the square
    root of its pixel count, the ``b`` of the two-step use.
    """
    X = np.asarray(cube, dtype=np.float64)
    R, C, _ = X.shape
    h, t = window // 2, target // 2
    nb = X[max(0, row - h):row + h + 1, max(0, col - h):col + h + 1].reshape(-1, X.shape[2])
    tg = X[max(0, row - t):row + t + 1, max(0, col - t):col + t + 1].reshape(-1, X.shape[2])
    mu = nb.mean(axis=0)
    return (tg - mu).sum(axis=0) / math.sqrt(tg.shape[0])


def rx_two_step(cube, window: int = 45, target: int = 5, *, signature: str = "estimate",
                exclude=None, **kw):
    """Reed et al. (1989) two-step use: anomaly RX, then matched RX with the strongest pixel.

    Parameters
    ----------
    signature : {"estimate", "pixel"}
        ``b`` is ``XS`` at the strongest pixel (the RX estimate of the target
        signature, default) or that pixel's spectrum as it is.
    exclude : bool array (rows, cols), optional
        Pixels not eligible as the strongest one (e.g. sky).

    Returns
    -------
    dict with ``anomaly`` and ``matched`` (:class:`RXResult`), ``peak`` (row, col), ``b``.
    """
    an = rx_local(cube, window, target, full_output=True, **kw)
    score = np.where(np.isfinite(an.image), an.image, -np.inf)
    if exclude is not None:
        score = np.where(exclude, -np.inf, score)
    r, c = np.unravel_index(int(np.argmax(score)), score.shape)
    if signature == "estimate":
        b = target_vector(cube, r, c, window, target)
    elif signature == "pixel":
        b = np.asarray(cube, np.float64)[r, c].copy()
    else:
        raise ValueError("signature must be 'estimate' or 'pixel'")
    mf = rx_matched(cube, b, window, target, full_output=True, **kw)
    return {"anomaly": an, "matched": mf, "peak": (int(r), int(c)), "b": b}


def rx_global(cube, *, rcond: float = 1e-10, ridge: float = 1e-6, full_output: bool = False):
    """Global RX: ``(x - mu)^T Sigma^-1 (x - mu)`` with image-wide mean and covariance.

    Sigma is the ``n - 1`` sample covariance (as ``spectral.rx(cube)``), the
    "image-wide statistics" option of the thesis's RX dialog.  An ill-posed
    covariance is regularised as in :func:`rx_local`.
    """
    X = np.asarray(cube, dtype=np.float64)
    R, C, B = X.shape
    flat = X.reshape(-1, B)
    ok = np.isfinite(flat).all(axis=1)
    mu = flat[ok].mean(axis=0)
    D = flat - mu
    S = np.cov(D[ok], rowvar=False).reshape(B, B)
    L = np.zeros((B, B))
    Sf = np.array(S)
    st = _factor(Sf, L, B, rcond, ridge, 1e-12 * float(np.mean(D[ok] ** 2)))
    out = np.full(R * C, np.nan)
    if st != FAILED:
        from scipy.linalg import solve_triangular
        Y = solve_triangular(L, D[ok].T, lower=True)
        out[ok] = np.einsum("ij,ij->j", Y, Y)
    img = out.reshape(R, C)
    if not full_output:
        return img
    status = np.full((R, C), st, np.int8)
    status[~ok.reshape(R, C)] = FAILED
    return RXResult(img, status, _counts(status), {"mode": "global", "kind": "anomaly"})


# ----------------------------------------------------------------------------
# null distributions, thresholds and detections

def rx_null_cdf(r, bands: int, n: int, n_target: int = 1, mode: str = "thesis"):
    """CDF of the RX statistic under the Gaussian background hypothesis H0.

    * ``mode="thesis"`` (Eq. 2.22, anomaly): ``q/n = r / (n + r)`` is
      ``(1 - n_t/n) Beta(B/2, (n - 1 - B)/2)`` because ``q/n`` is the squared
      length of the projection of the (mean-removed) unit target vector on the
      uniformly random ``B``-dimensional row space of ``X - Xbar``.
    * ``mode="spy"``: a Hotelling T^2: ``r n/(n+1) (n-B)/(B(n-1)) ~ F(B, n-B)``
      with ``n`` background pixels.
    * ``mode="chi2"``: the large-sample limit ``chi^2_B`` (global RX).

    Neither depends on the background covariance: the CFAR property.
    """
    r = np.asarray(r, dtype=np.float64)
    B = int(bands)
    if mode == "chi2":
        return stats.chi2.cdf(r, B)
    if mode == "spy":
        n = int(n)
        return stats.f.cdf(r * n / (n + 1.0) * (n - B) / (B * (n - 1.0)), B, n - B)
    if mode == "thesis":
        n, nt = int(n), int(n_target)
        u = np.clip(r / (n + r) / (1.0 - nt / n), 0.0, 1.0)
        return special.betainc(B / 2.0, (n - 1.0 - B) / 2.0, u)
    raise ValueError("mode must be 'thesis', 'spy' or 'chi2'")


def rx_null_ppf(pfa: float, bands: int, n: int, n_target: int = 1, mode: str = "thesis") -> float:
    """Threshold ``r0`` with false-alarm probability ``pfa`` under H0 (inverse of :func:`rx_null_cdf`)."""
    B = int(bands)
    if mode == "chi2":
        return float(stats.chi2.isf(pfa, B))
    if mode == "spy":
        n = int(n)
        f = stats.f.isf(pfa, B, n - B)
        return float(f * B * (n - 1.0) / (n - B) * (n + 1.0) / n)
    u = special.betaincinv(B / 2.0, (n - 1.0 - B) / 2.0, 1.0 - pfa) * (1.0 - n_target / n)
    return float(n * u / (1.0 - u))


def detections(rx_image, threshold: float, *, labels=None, label_names=None,
               max_items: int | None = 100, connectivity: int = 2) -> list[dict]:
    """Threshold an RX image (H1 where ``r > r0``) and list the connected detections.

    Each detection: ``row``, ``col`` (peak), ``value`` (peak r), ``pixels``,
    ``centroid`` (row, col), and, if a truth ``labels`` image is given, the
    ``label`` (and ``name``) at the peak.  Sorted by peak value, strongest first.
    """
    img = np.asarray(rx_image, dtype=np.float64)
    hit = np.isfinite(img) & (img > threshold)
    struct = ndimage.generate_binary_structure(2, connectivity)
    lab, n = ndimage.label(hit, structure=struct)
    if n == 0:
        return []
    idx = np.arange(1, n + 1)
    vals = np.where(hit, img, -np.inf)
    peaks = ndimage.maximum(vals, lab, idx)
    pos = ndimage.maximum_position(vals, lab, idx)
    sizes = ndimage.sum_labels(hit, lab, idx)
    cents = ndimage.center_of_mass(hit, lab, idx)
    order = np.argsort(-np.asarray(peaks))
    if max_items is not None:
        order = order[:max_items]
    out = []
    for k in order:
        r, c = int(pos[k][0]), int(pos[k][1])
        d = {"row": r, "col": c, "value": float(peaks[k]), "pixels": int(sizes[k]),
             "centroid": [float(cents[k][0]), float(cents[k][1])]}
        if labels is not None:
            lv = int(np.asarray(labels)[r, c])
            d["label"] = lv
            if label_names is not None:
                d["name"] = str(label_names.get(lv, "none"))
        out.append(d)
    return out


def count_detections(rx_image, threshold: float, connectivity: int = 2) -> int:
    """Number of connected regions above ``threshold``."""
    img = np.asarray(rx_image, dtype=np.float64)
    hit = np.isfinite(img) & (img > threshold)
    return int(ndimage.label(hit, ndimage.generate_binary_structure(2, connectivity))[1])
