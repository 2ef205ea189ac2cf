"""Grey-level co-occurrence matrices and sliding-window texture (thesis §2.3.3, §4.4).

Conventions: images are ``(rows, cols)``; a shift ``(dx, dy)`` pairs the pixel
``(r, c)`` (the reference, GLCM row index ``i``) with ``(r + dy, c + dx)`` (the
neighbour, column index ``j``): ``dx`` runs along columns, ``dy`` along rows,
positive down, as numpy indexes.  ``(1, 0)`` is the thesis's 0° matrix,
``(0, 1)`` its 90°, ``(1, -1)`` its 45° (positive diagonal) and ``(1, 1)`` its
135°.

Two window conventions are offered by :func:`texture`:

* scikit-image (default): the GLCM of a window is ``graycomatrix`` of the
  window cut out of the image, i.e. only pairs with *both* pixels inside the
  window count; ``(w - |dy|) * (w - |dx|)`` pairs for a full window.
* ENVI (``envi_compatible=True``): ENVI pairs every pixel of the *base*
  window with the pixel ``(dx, dy)`` away, which may lie outside the window
  (the "shift window"), so a full window has ``w * w`` pairs; the matrix is
  not symmetrised; ``mean`` is the mean grey level of the base window.

Near the image border a window is clipped to the image and pairs whose
partner falls off the image are dropped.  Pixels quantised to ``-1`` (NaN in
a float image) take part in no pair.

The sliding window is computed with running updates: moving one column
removes one column of pairs and adds one, and the features are kept as exact
integer sums (counts, moments, the histogram of ``|i - j|``, ``sum C**2``)
plus one running ``sum C log C`` for the entropy -- never one matrix per
window.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._parallel import n_workers, row_blocks, run_blocks

FEATURES = ("homogeneity", "contrast", "entropy", "energy", "correlation", "mean", "variance")


def quantize(image, levels: int, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """Quantise an image to grey levels ``0 .. levels-1``.

    Integer images whose values already lie in ``[0, levels)`` are used as
    they are.  Otherwise values are scaled linearly between ``vmin`` and
    ``vmax`` (default: the finite range of the image) into ``levels`` equal
    bins, ``floor((x - vmin) / (vmax - vmin) * levels)`` clipped to the valid
    range, so ``vmax`` itself falls in the top bin.  Non-finite pixels become
    ``-1`` and are ignored by :func:`cooccurrence` and :func:`texture`.

    Parameters
    ----------
    image : array_like, shape (rows, cols)
    levels : int
        Number of grey levels (>= 2).
    vmin, vmax : float, optional
        Bounds of the linear scaling; useful to give two images the same
        grey scale.

    Returns
    -------
    ndarray of int32, shape (rows, cols)
    """
    a = np.asarray(image)
    if a.ndim != 2:
        raise ValueError("image must be 2-D (rows, cols)")
    levels = int(levels)
    if levels < 2:
        raise ValueError("levels must be >= 2")
    if np.issubdtype(a.dtype, np.integer) and vmin is None and vmax is None:
        if a.size == 0 or (a.min() >= 0 and a.max() < levels):
            return a.astype(np.int32)
    x = a.astype(np.float64)
    finite = np.isfinite(x)
    if vmin is None:
        vmin = float(x[finite].min()) if finite.any() else 0.0
    if vmax is None:
        vmax = float(x[finite].max()) if finite.any() else 1.0
    span = float(vmax) - float(vmin)
    if not span > 0:
        q = np.zeros(x.shape, np.int32)
    else:
        with np.errstate(invalid="ignore"):
            q = np.floor((x - vmin) * (levels / span))
        q = np.clip(np.nan_to_num(q, nan=0.0), 0, levels - 1).astype(np.int32)
    q[~finite] = -1
    return q


def _pair_slices(shape, dx: int, dy: int):
    rows, cols = shape
    r0, r1 = max(0, -dy), rows - max(0, dy)
    c0, c1 = max(0, -dx), cols - max(0, dx)
    ref = (slice(r0, r1), slice(c0, c1))
    nbr = (slice(r0 + dy, r1 + dy), slice(c0 + dx, c1 + dx))
    return ref, nbr


def cooccurrence(image, dx: int, dy: int, levels: int, symmetric: bool = True,
                 normed: bool = False) -> np.ndarray:
    """Grey-level co-occurrence matrix of a whole image (Haralick et al. 1973).

    ``P[i, j]`` counts the pixel pairs ``(r, c)``, ``(r + dy, c + dx)`` with
    grey levels ``i`` and ``j``.  With ``symmetric=True`` each pair is also
    counted backwards, ``P + P.T``, as in the thesis's Figs. 2.12-2.15 (the
    diagonal is then even).

    Parameters
    ----------
    image : array_like of int, shape (rows, cols)
        Grey levels in ``[0, levels)`` (see :func:`quantize`); ``-1`` marks a
        pixel to ignore.
    dx, dy : int
        Shift along columns and along rows (positive down).
    levels : int
    symmetric : bool
    normed : bool
        Divide by the number of counts, giving the thesis's ``p(i, j)``.

    Returns
    -------
    ndarray, shape (levels, levels): int64 counts, or float64 if ``normed``.
    """
    q = quantize(image, levels)
    ref, nbr = _pair_slices(q.shape, int(dx), int(dy))
    a = q[ref].ravel()
    b = q[nbr].ravel()
    ok = (a >= 0) & (b >= 0)
    a, b = a[ok].astype(np.int64), b[ok].astype(np.int64)
    P = np.bincount(a * levels + b, minlength=levels * levels).reshape(levels, levels)
    if symmetric:
        P = P + P.T
    if normed:
        total = P.sum()
        return P / total if total else P.astype(np.float64)
    return P


# ----------------------------------------------------------------------------
# sliding-window kernel

@njit(nogil=True, cache=False)
def _glcm_rows(q, r_start, r_stop, h, dx, dy, levels, envi, symmetric, xlogx, hom_w, out):
    R, C = q.shape
    cnt = np.zeros((levels, levels), np.int64)
    dh = np.zeros(levels, np.int64)
    # skimage: both pixels of a pair inside the window; ENVI: only the reference.
    if envi:
        alo_r = 0; ahi_r = 0; alo_c = 0; ahi_c = 0
    else:
        alo_r = max(0, -dy); ahi_r = max(0, dy); alo_c = max(0, -dx); ahi_c = max(0, dx)
    blo_r = max(0, -dy); bhi_r = R - max(0, dy)
    blo_c = max(0, -dx); bhi_c = C - max(0, dx)
    for r in range(r_start, r_stop):
        wr0 = max(0, r - h); wr1 = min(R, r + h + 1)
        ar0 = max(wr0 + alo_r, blo_r); ar1 = min(wr1 - ahi_r, bhi_r)
        cnt[:, :] = 0
        dh[:] = 0
        n = 0; sa = 0; sb = 0; saa = 0; sbb = 0; sab = 0; sq = 0
        ent = 0.0
        cur0 = 0; cur1 = 0
        first = True
        for c in range(C):
            wc0 = max(0, c - h); wc1 = min(C, c + h + 1)
            ac0 = max(wc0 + alo_c, blo_c); ac1 = max(ac0, min(wc1 - ahi_c, bhi_c))
            if first:
                cur0 = ac0; cur1 = ac0
                first = False
            # The anchor columns [cur0, cur1) move monotonically to [ac0, ac1):
            # each column enters once and leaves once per output row.
            for phase in range(2):
                if phase == 0:
                    lo = max(cur1, ac0); hi = ac1; sgn = 1
                else:
                    lo = cur0; hi = min(ac0, cur1); sgn = -1
                for pc in range(lo, hi):
                    for pr in range(ar0, ar1):
                        a = q[pr, pc]
                        b = q[pr + dy, pc + dx]
                        if a < 0 or b < 0:
                            continue
                        n += sgn
                        sa += sgn * a; sb += sgn * b
                        saa += sgn * a * a; sbb += sgn * b * b; sab += sgn * a * b
                        k = a - b
                        if k < 0:
                            k = -k
                        dh[k] += sgn
                        if symmetric:
                            if a == b:
                                n0 = cnt[a, a]
                                n1 = n0 + 2 * sgn
                                cnt[a, a] = n1
                                ent += xlogx[n1] - xlogx[n0]
                                sq += n1 * n1 - n0 * n0
                            else:
                                i = min(a, b); j = max(a, b)
                                n0 = cnt[i, j]
                                n1 = n0 + sgn
                                cnt[i, j] = n1
                                ent += 2.0 * (xlogx[n1] - xlogx[n0])
                                sq += 2 * (n1 * n1 - n0 * n0)
                        else:
                            n0 = cnt[a, b]
                            n1 = n0 + sgn
                            cnt[a, b] = n1
                            ent += xlogx[n1] - xlogx[n0]
                            sq += n1 * n1 - n0 * n0
            cur0 = ac0
            cur1 = ac1
            if n <= 0:
                for f in range(7):
                    out[f, r, c] = np.nan
                continue
            con = 0
            hom = 0.0
            for k in range(levels):
                if dh[k] != 0:
                    con += k * k * dh[k]
                    hom += hom_w[k] * dh[k]
            out[0, r, c] = hom / n
            out[1, r, c] = con / n
            if symmetric:
                N = 2 * n
                out[2, r, c] = math.log(N) - ent / N
                out[3, r, c] = math.sqrt(sq) / N
                s1 = sa + sb
                var_num = (saa + sbb) * N - s1 * s1      # var * N**2, exact
                cov_num = 2 * sab * N - s1 * s1          # cov * N**2, exact
                out[5, r, c] = s1 / N
                out[6, r, c] = var_num / (N * N)
                sd = math.sqrt(var_num) / N
                out[4, r, c] = 1.0 if sd < 1e-15 else cov_num / var_num
            else:
                out[2, r, c] = math.log(n) - ent / n
                out[3, r, c] = math.sqrt(sq) / n
                vi = saa * n - sa * sa
                vj = sbb * n - sb * sb
                cv = sab * n - sa * sb
                out[5, r, c] = sa / n
                out[6, r, c] = vi / (n * n)
                if math.sqrt(vi) / n < 1e-15 or math.sqrt(vj) / n < 1e-15:
                    out[4, r, c] = 1.0
                else:
                    out[4, r, c] = cv / math.sqrt(float(vi) * float(vj))


def texture(band, window: int = 31, dx: int = 1, dy: int = 0, levels: int = 64,
            envi_compatible: bool = False, *, vmin: float | None = None,
            vmax: float | None = None, symmetric: bool | None = None,
            features=None, n_threads: int | None = None) -> dict[str, np.ndarray]:
    """Sliding-window GLCM texture images (Eqs. 2.14-2.16 and Haralick 1973).

    For every pixel the GLCM ``p(i, j)`` of the ``window x window``
    neighbourhood is normalised and reduced to

    * ``homogeneity`` = sum p / (1 + (i - j)^2)            (Eq. 2.14)
    * ``contrast``    = sum p (i - j)^2                     (Eq. 2.15)
    * ``entropy``     = -sum p ln p                         (Eq. 2.16)
    * ``energy``      = sqrt(sum p^2)                       (scikit-image)
    * ``correlation`` = sum p (i - mu_i)(j - mu_j) / (sigma_i sigma_j), 1 when
      either sigma is below 1e-15                           (scikit-image)
    * ``mean``        = sum i p                             (mu_i)
    * ``variance``    = sum p (i - mu_i)^2

    By default these equal ``skimage.feature.graycoprops`` of
    ``graycomatrix(window_patch, ..., symmetric=True, normed=True)`` for the
    window cut out of the image (entropy as ``-sum p ln p``, natural log).
    ``envi_compatible=True`` pairs each pixel of the base window with its
    shifted partner even outside the window and does not symmetrise (see the
    module docstring); there ``mean`` is the mean grey level of the window.

    Parameters
    ----------
    band : array_like, shape (rows, cols)
        Integer grey levels or any real image (quantised by :func:`quantize`
        with ``levels``, ``vmin``, ``vmax``).
    window : int
        Odd window side in pixels (31 in the thesis).
    dx, dy : int
        Shift along columns and along rows (positive down).
    levels : int
    envi_compatible : bool
    vmin, vmax : float, optional
        Quantisation bounds (give two images the same ones to compare them).
    symmetric : bool, optional
        Default True for the scikit-image convention, False for ENVI.
    features : iterable of str, optional
        Subset of :data:`FEATURES` to return (all are computed; the cost is in
        the running sums, not the reduction).
    n_threads : int, optional

    Returns
    -------
    dict of name -> float64 array (rows, cols); NaN where a window has no pair.
    """
    window = int(window)
    if window < 1 or window % 2 == 0:
        raise ValueError("window must be a positive odd integer")
    q = quantize(band, levels, vmin, vmax)
    if symmetric is None:
        symmetric = not envi_compatible
    R, C = q.shape
    maxcount = 2 * window * window + 4
    nn = np.arange(maxcount + 1, dtype=np.float64)
    xlogx = np.zeros_like(nn)
    xlogx[1:] = nn[1:] * np.log(nn[1:])
    kk = np.arange(levels, dtype=np.float64)
    hom_w = 1.0 / (1.0 + kk * kk)
    out = np.empty((7, R, C), np.float64)
    nt = n_workers(n_threads)
    qc = np.ascontiguousarray(q, dtype=np.int64)

    def work(r0, r1):
        _glcm_rows(qc, r0, r1, window // 2, int(dx), int(dy), int(levels),
                   bool(envi_compatible), bool(symmetric), xlogx, hom_w, out)

    run_blocks(work, row_blocks(R, nt, 8), nt)
    names = FEATURES if features is None else tuple(features)
    bad = [f for f in names if f not in FEATURES]
    if bad:
        raise ValueError(f"unknown texture features {bad}; choose from {FEATURES}")
    return {f: out[FEATURES.index(f)] for f in names}


def texture_stack(band, shifts=((1, 0), (0, 1)), window: int = 31, levels: int = 64,
                  features=("homogeneity", "contrast", "entropy"), **kw):
    """Texture bands for several shifts, stacked ``(rows, cols, len(shifts)*len(features))``.

    The band order is shift-major; ``names`` gives ``"<feature>_dx<dx>_dy<dy>"``.
    """
    planes, names = [], []
    for dx, dy in shifts:
        t = texture(band, window=window, dx=dx, dy=dy, levels=levels, features=features, **kw)
        for f in features:
            planes.append(t[f])
            names.append(f"{f}_dx{dx}_dy{dy}")
    return np.stack(planes, axis=-1), names


def glcm_augmented_cube(cube, band_index: int, shifts=((1, 0), (0, 1)), window: int = 31,
                        levels: int = 64, features=("homogeneity", "contrast", "entropy"),
                        vmin=None, vmax=None, **kw):
    """Spectral bands with GLCM texture bands appended (thesis §4.4, Baraldi & Parmiggiani 1995).

    The texture of ``cube[..., band_index]`` for each shift is stacked after
    the spectral bands, so a spectral classifier (``validation.gml``) sees
    the neighbourhood's texture as extra "spectral" features.  NaN texture
    values (windows without pairs) are replaced by the band's median.

    Returns
    -------
    (augmented cube (rows, cols, bands + n_texture), texture band names)
    """
    cube = np.asarray(cube, dtype=np.float64)
    tex, names = texture_stack(cube[..., band_index], shifts=shifts, window=window,
                               levels=levels, features=features, vmin=vmin, vmax=vmax, **kw)
    for k in range(tex.shape[-1]):
        plane = tex[..., k]
        bad = ~np.isfinite(plane)
        if bad.any():
            plane[bad] = np.nanmedian(plane) if (~bad).any() else 0.0
    return np.concatenate([cube, tex], axis=-1), names
