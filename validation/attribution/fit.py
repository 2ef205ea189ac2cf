"""Fitting a chain of effects to the whitened residual: the candidates, the problem (its whitening from the dark lines
and the twin's own sampling), bounded Gauss-Newton fits, joint refits and block-robust covariances."""

from __future__ import annotations


import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy import optimize

from sim.dark_lines import distinct_dark_regions
from sim.effects import EFFECTS, ORDER, Context, apply_all, line_blocks
from sim.sensor import correlated_noise, covariance_from_dark
from validation.attribution.settings import _LAGS


def coregister(measured: np.ndarray, synthetic: np.ndarray, max_shift: int = 8) -> dict:
    """Shift (lines, samples) [px] that best maps ``synthetic`` onto ``measured``: measured(i) ~ synthetic(i + shift).

    FFT cross-correlation of the mean-removed band-mean images, the integer
    peak refined by a parabola through its neighbours on each axis.
    """
    a = np.asarray(measured, float).mean(axis=2)
    b = np.asarray(synthetic, float).mean(axis=2)
    a, b = a - a.mean(), b - b.mean()
    lines, samples = a.shape
    fa, fb = np.fft.rfft2(a, (2 * lines, 2 * samples)), np.fft.rfft2(b, (2 * lines, 2 * samples))
    xc = np.fft.irfft2(fa.conj() * fb, (2 * lines, 2 * samples))  # xc[d] = sum a(i) b(i + d)
    norm = np.sqrt((a * a).sum() * (b * b).sum()) or 1.0
    ml, ms = min(max_shift, lines - 1), min(max_shift, samples - 1)
    dl, ds = np.arange(-ml, ml + 1), np.arange(-ms, ms + 1)
    window = xc[np.ix_(dl % (2 * lines), ds % (2 * samples))]
    il, is_ = np.unravel_index(np.argmax(window), window.shape)

    def refine(v, i):
        if 0 < i < len(v) - 1:
            den = v[i - 1] - 2 * v[i] + v[i + 1]
            return 0.5 * (v[i - 1] - v[i + 1]) / den if den < 0 else 0.0
        return 0.0

    line_shift = dl[il] + refine(window[:, is_], il)
    sample_shift = ds[is_] + refine(window[il, :], is_)
    return {"line_shift_px": float(line_shift), "sample_shift_px": float(sample_shift),
            "peak_correlation": float(window[il, is_] / norm),
            "zero_shift_correlation": float(xc[0, 0] / norm)}


def _corr_area(w: np.ndarray) -> tuple[float, float]:
    """Integrated autocorrelation length along lines and along samples of a whitened residual (0 where unused)."""
    total = float(np.vdot(w, w)) or 1.0
    taus = []
    for a in (np.ascontiguousarray(w), np.ascontiguousarray(w.transpose(1, 0, 2))):
        tau = 1.0
        n = a.shape[0]
        for k in range(1, min(_LAGS, n - 1) + 1):
            rho = float(np.vdot(a[k:].ravel(), a[:-k].ravel())) / total  # contiguous slices: no copies
            if rho <= 0:
                break
            tau += 2.0 * rho
        taus.append(tau)
    return taus[0], taus[1]


@dataclass
class _Cand:
    label: str
    name: str
    keys: tuple
    fixed: dict
    starts: list
    lo: np.ndarray
    hi: np.ndarray

    def params(self, x) -> dict:
        return {**self.fixed, **{k: float(v) for k, v in zip(self.keys, x)}}


@dataclass
class _Fit:
    cand: _Cand
    x: np.ndarray
    cov: np.ndarray | None = None
    ssr: float = np.inf
    extra: float = 0.0
    delta_ssr: float = 0.0
    delta_bic: float = -np.inf
    cv_gain: float = float("nan")
    phi: float = 1.0
    area: float = 1.0
    resid: np.ndarray | None = None  #: whitened residual on the fit's mask (exact-noise fits), flattened
    negligible: bool = False  #: significant but physically too small to be what the model lacks
    cov_block: np.ndarray | None = None  #: block-robust covariance of ``x`` (``_block_cov``), joint fits only

    @property
    def pair(self):
        return (self.cand.name, self.cand.params(self.x))


def _candidates(names, ctx: Context, used_open: np.ndarray, line_guess: float) -> list[_Cand]:
    out = []
    for name in names:
        spec = EFFECTS[name]
        keys = tuple(k for k in spec.bounds)
        lo = np.array([spec.bounds[k][0] for k in keys])
        hi = np.array([spec.bounds[k][1] for k in keys])
        neutral = np.clip([spec.params[k] for k in keys], lo, hi)
        if name in ("noise", "missing_object"):
            continue  # tested on the dark lines / localised, not fitted as global parameters
        if name == "sun_azimuth" and "sun_azimuth" not in ctx.linearisation:
            continue
        if name == "specular" and ctx.lobe is None:
            continue
        if name == "material_scale":
            if ctx.material is None:
                continue
            sl = ctx.open_lines
            ids, n = np.unique(ctx.material[sl][used_open[sl]], return_counts=True)
            for i, c in zip(ids, n):
                if i < 0 or c < 8:
                    continue
                label = ctx.material_name(i)
                out.append(_Cand(f"material_scale[{label}]", name, ("factor",), {"material": int(i)},
                                 [np.array([1.0])], np.array([0.25]), np.array([4.0])))
            continue
        starts = [neutral]
        if name == "psf":
            starts = [np.array([s]) for s in (0.3, 0.7, 1.2, 2.0)]
        elif name == "defocus":
            starts = [np.array([s, o]) for s in (0.8, 2.0) for o in (0.1, 0.45, 0.75)]
        elif name == "pose_lag":
            rate = ctx.line_rate_hz
            starts = [np.array([np.clip((line_guess + d) / rate, lo[0], hi[0])]) for d in (-0.5, 0.0, 0.5)]
        out.append(_Cand(name, name, keys, {}, starts, lo, hi))
    return out


class _Problem:
    """The measured cube, the cube effects act on, the whitening and (without the synthetic's noise) a noise probe."""

    def __init__(self, measured, synthetic, ctx, synthetic_noise, seed, pixel_variance=None, pixel_covariance=None):
        self.ctx = ctx
        self.level = self.wts = None
        self.m = measured
        self.exact = synthetic_noise is not None
        # The noise as it was drawn (float32 at the full panorama: 0.3 GB less than float64, and exact); the
        # cube the effects act on in float64.
        self.noise = _floating(synthetic_noise) if self.exact else None
        self.base = np.subtract(synthetic, self.noise, dtype=float) if self.exact else synthetic
        closed = ctx.shutter_closed
        resid = measured - synthetic
        regions = distinct_dark_regions(closed)
        self.cov_resid = covariance_from_dark([resid[r] for r in regions])
        self.cov_synth = covariance_from_dark([synthetic[r] for r in regions])
        # The inverse of a sample covariance overestimates the true inverse by (n - 1) / (n - p - 2)
        # (Anderson 2003, sec. 7.2): undo it, or chi2/dof of pure noise sits above 1.
        n_dark = sum(len(r) for r in regions) * measured.shape[1] - len(regions)
        bands_ = measured.shape[2]
        self.cov_resid = self.cov_resid * (n_dark - 1) / max(n_dark - bands_ - 2, 1)
        chol = np.linalg.cholesky(self.cov_resid)
        self.wt = np.ascontiguousarray(np.linalg.inv(chol).T)  # row vector r -> r @ wt is whitened
        if pixel_variance is not None:  # without its band shape, the model's own error is taken noise-shaped
            shape = self.cov_resid if pixel_covariance is None else np.asarray(pixel_covariance, float)
            self.level, self.wts = _whitening_levels(self.cov_resid, shape, np.asarray(pixel_variance, float))
        lines, samples, bands = measured.shape
        self.bias = np.broadcast_to(np.asarray(ctx.bias_cube(lines), float), (lines, samples, bands))  # a view
        if not self.exact:
            z = correlated_noise((lines, samples, bands), self.cov_synth, np.random.default_rng(seed))
            self.probe = self.bias + z
            self.wz2 = ((z @ self.wt) ** 2).sum(axis=2)

    def model(self, chain) -> np.ndarray:
        out = apply_all(chain, self.base, self.ctx)  # a new array
        if self.exact:
            out += self.noise
        return out

    def white(self, cube, where=None) -> np.ndarray:
        """Whitened residuals: the dark-line band covariance, and per pixel the model's sampling variance.
        ``where``: the (lines, samples) mask that selected ``cube``'s rows, for a masked ``(n, bands)`` array, or
        ``(window, mask)``: a window of the scan (a pair of slices) and the mask within it, or a slice of lines
        for those lines' cube."""
        if self.wts is None:
            return cube @ self.wt
        if where is None:
            level = self.level
        elif isinstance(where, tuple):
            level = self.level[where[0]][where[1]]
        else:
            level = self.level[where]
        return self._white_levels(cube, level)

    def white_residual(self, model: np.ndarray, bands=None) -> np.ndarray:
        """The whitened residual ``measured - model`` [float32], a block of lines at a time: at the full panorama
        each float64 cube of the whole scan is 0.6 GB, and this needs none. ``bands``: the bands of ``model``
        that the measured cube holds (default all)."""
        out = np.empty(self.m.shape, np.float32)
        for lines in line_blocks(len(model)):
            mod = model[lines] if bands is None else model[lines][:, :, bands]
            out[lines] = self.white(self.m[lines] - mod, lines)
        return out

    def _white_levels(self, cube, level) -> np.ndarray:
        w = np.empty(cube.shape)
        for k, wt in enumerate(self.wts):
            rows = level == k
            if rows.any():
                w[rows] = cube[rows] @ wt
        return w

    def correction(self, chain, mask) -> tuple[float, float]:
        """Expected change of the noise term and its standard deviation (0, 0 when exact or additive)."""
        if self.exact or not any(EFFECTS[n].reshapes_noise for n, _ in chain):
            return 0.0, 0.0
        az = apply_all(chain, self.probe, self.ctx) - apply_all(chain, self.bias, self.ctx)
        d = (self.wz2 - (self.white(az) ** 2).sum(axis=2))[mask]
        return float(d.sum()), float(np.sqrt(2.0 * d.size) * d.std())

    def ssr(self, chain, mask) -> tuple[float, float, np.ndarray]:
        w = self.white(self.m - self.model(chain))
        c, sd = self.correction(chain, mask)
        return float((w[mask] ** 2).sum() + c), sd, w


def _floating(a) -> np.ndarray:
    """``a`` as float32 if it is float32 (a full panorama's cubes are held so; every fit works in float64 on
    copies), else as float64."""
    a = np.asarray(a)
    return a if a.dtype == np.float32 else a.astype(np.float64, copy=False)


def _whitening_levels(cov: np.ndarray, shape: np.ndarray, v: np.ndarray, levels: int = 24):
    """Per-pixel whitening for the covariance ``cov + v[pixel] * shape``, with ``v`` binned into geometric levels.

    ``cov``: ``(bands, bands)`` of the noise in the residual; ``shape``: ``(bands, bands)`` band covariance of the
    model's own error per unit of ``v`` (``(lines, samples)``). Returns ``(level (lines, samples) int, [wt])``,
    level 0 the noise alone. Neighbouring levels differ by a factor of about 1.5 in ``v``: weights, not fits,
    depend on it.
    """
    pos = v[v > 0]
    if pos.size == 0:
        return np.zeros(v.shape, int), [np.linalg.inv(np.linalg.cholesky(cov)).T]
    top = float(pos.max())
    edges = np.geomspace(max(float(pos.min()), 1e-4 * top), top * (1 + 1e-9), levels + 1)
    centres = np.concatenate([[0.0], np.sqrt(edges[:-1] * edges[1:])])
    level = np.clip(np.searchsorted(edges, v, side="right"), 0, levels)
    return level, [np.ascontiguousarray(np.linalg.inv(np.linalg.cholesky(cov + c * shape)).T) for c in centres]


def _bounded_step(A: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``d`` in ``[lo, hi]`` minimising ``d^T A d + 2 g^T d`` (the Gauss-Newton model ``|r + J d|^2``, A = J^T J,
    g = J^T r), as the k x k bounded least squares ``|L^T d + L^-1 g|^2`` with ``A = L L^T``."""
    k = len(g)
    scale = np.sqrt(np.clip(np.diag(A), 1e-300, None))
    a = A / np.outer(scale, scale) + 1e-10 * np.eye(k)  # scaled to unit diagonal: well conditioned for Cholesky
    L = np.linalg.cholesky(a)
    y = -np.linalg.solve(L, g / scale)
    res = optimize.lsq_linear(L.T, y, bounds=(lo * scale, hi * scale), method="bvls")
    return np.clip(res.x / scale, lo, hi)


def _gauss_newton(fun, x0, lo, hi, *, affine: bool, max_iter: int = 8, r0=None):
    """Bounded Gauss-Newton (Levenberg-damped) on the residual vector ``fun(x)``.

    The Jacobian is a forward difference, one evaluation per parameter; with
    ``affine`` (residual affine in ``x``) that Jacobian is exact and one step
    lands on the bounded optimum, whose residual is then ``r + J d`` without a
    further evaluation. Returns ``(x, residual, jacobian)``.
    """
    x = np.array(x0, float)
    h = 1e-3 * (hi - lo) if not affine else 0.1 * (hi - lo)
    r = fun(x) if r0 is None else r0
    f = float(r @ r)
    tol = max(0.5, 1e-7 * f)  # an SSR change below half a unit of whitened chi-square decides nothing
    J = np.zeros((len(r), len(x)))
    for _ in range(max_iter):
        for i in range(len(x)):
            step = h[i] if x[i] + h[i] <= hi[i] else -h[i]
            xi = x.copy()
            xi[i] += step
            J[:, i] = (fun(xi) - r) / step
        A, g = J.T @ J, J.T @ r
        if affine:
            d = _bounded_step(A, g, lo - x, hi - x)
            return np.clip(x + d, lo, hi), r + J @ d, J
        damping, moved = 0.0, False
        for _ in range(6):
            d = _bounded_step(A + damping * np.diag(np.diag(A)), g, lo - x, hi - x)
            if -(2.0 * g @ d + d @ A @ d) < tol:
                break  # the model promises nothing worth an evaluation: converged
            rn = fun(np.clip(x + d, lo, hi))
            fn = float(rn @ rn)
            if fn < f:
                moved = True
                break
            damping = 1e-2 if damping == 0 else 10.0 * damping
        if not moved:
            break
        x, r, gain, f = np.clip(x + d, lo, hi), rn, f - fn, fn
        if gain < tol:
            break
    return x, r, J


def split_chain(chain: list, name: str) -> tuple[list, list]:
    """The effects of ``chain`` applied before effect ``name`` (or at its place), and those applied after it."""
    pos = ORDER.index(name)
    return [e for e in chain if ORDER.index(e[0]) <= pos], [e for e in chain if ORDER.index(e[0]) > pos]


def _fit(prob: _Problem, chain: list, cand: _Cand, mask: np.ndarray, max_iter: int = 8,
         pre: np.ndarray | None = None, r_neutral: np.ndarray | None = None) -> _Fit:
    """Bounded least squares of ``cand``'s parameters on top of ``chain`` (held fixed), on ``mask`` pixels.
    ``pre``: the chain's effects before the candidate applied to ``prob.base``, when already made;
    ``r_neutral``: the chain's own whitened residual on ``mask`` (flattened), which a single start at the
    candidate's neutral values (where it changes nothing) would evaluate again."""
    before, after = split_chain(chain, cand.name)
    pre = apply_all(before, prob.base, prob.ctx) if pre is None else pre
    ctx = prob.ctx
    offset = 10.0 * float(prob.wz2[mask].sum()) if not prob.exact else 0.0
    reshapes = not prob.exact and EFFECTS[cand.name].reshapes_noise
    if reshapes:
        pre_probe = apply_all(before, prob.probe, ctx)
        pre_bias = apply_all(before, prob.bias, ctx)
    m_mask = prob.m[mask]

    def fun(x):
        p = (cand.name, cand.params(x))
        out = apply_all(after + [p], pre, ctx)
        if prob.exact:
            out += prob.noise
        r = prob.white(m_mask - out[mask], mask).ravel()
        if not reshapes:
            return r
        az = apply_all(after + [p], pre_probe, ctx) - apply_all(after + [p], pre_bias, ctx)
        c = float((prob.wz2[mask] - (prob.white(az[mask], mask) ** 2).sum(axis=-1)).sum())
        return np.append(r, np.sqrt(max(c + offset, 0.0)))

    # Starts strictly inside the bounds: a start on a bound can stall the iteration there.
    inset = 0.01 * (cand.hi - cand.lo)
    starts = [np.clip(x0, cand.lo + inset, cand.hi - inset) for x0 in cand.starts]
    neutral = np.array([EFFECTS[cand.name].params[k] for k in cand.keys], float)
    if r_neutral is not None and not reshapes and len(starts) == 1 and np.array_equal(starts[0], neutral):
        tried = [(starts[0], r_neutral)]
    else:
        tried = [(x0, fun(x0)) for x0 in starts]
    x0, r0 = min(tried, key=lambda t: float(t[1] @ t[1]))
    x, r, J = _gauss_newton(fun, x0, cand.lo, cand.hi, affine=EFFECTS[cand.name].linear and not reshapes,
                            max_iter=max_iter, r0=r0)
    fit = _Fit(cand, x)
    fit.ssr = float(r @ r) - offset
    fit.resid = None if reshapes else r
    fit.cov = np.linalg.pinv(J.T @ J)
    return fit


def _joint(prob: _Problem, fits: list[_Fit], mask) -> list[_Fit]:
    """Refit every chosen effect's parameters together (keeps the covariance for the intervals)."""
    sizes = [len(f.x) for f in fits]
    x0 = np.concatenate([f.x for f in fits])
    lo = np.concatenate([f.cand.lo for f in fits])
    hi = np.concatenate([f.cand.hi for f in fits])
    offset = 10.0 * float(prob.wz2[mask].sum()) if not prob.exact else 0.0
    m_mask = prob.m[mask]

    def chain(x):
        out, i = [], 0
        for f, n in zip(fits, sizes):
            out.append((f.cand.name, f.cand.params(x[i:i + n])))
            i += n
        return out

    def fun(x):
        ch = chain(x)
        r = prob.white(m_mask - prob.model(ch)[mask], mask).ravel()
        if prob.exact:
            return r
        c, _ = prob.correction(ch, mask)
        return np.append(r, np.sqrt(max(c + offset, 0.0)))

    x, r, J = _gauss_newton(fun, x0, lo, hi, affine=False, max_iter=4)
    cov = np.linalg.pinv(J.T @ J)
    robust = _block_cov(J, r, mask, prob.m.shape[2])
    out, i = [], 0
    for f, n in zip(fits, sizes):
        g = dataclasses.replace(f, x=x[i:i + n], cov=cov[i:i + n, i:i + n], resid=None,
                                cov_block=None if robust is None else robust[i:i + n, i:i + n])
        out.append(g)
        i += n
    return out


#: Side [px] of the square blocks whose residuals ``_block_cov`` takes as independent of each other: wider than
#: what couples a twin's errors (its sampling at an edge, the PSF's 7 px, a mixed pixel's neighbours), and
#: small enough that a quick scan holds hundreds.
BLOCK_PX = 16


#: Fewer blocks than this say too little of their spread: the model's interval stands alone.
MIN_BLOCKS = 30


def _block_cov(J: np.ndarray, r: np.ndarray, mask: np.ndarray, bands: int, block: int = BLOCK_PX):
    """Cluster-robust (sandwich) covariance of a least-squares fit, clustered on square blocks of pixels.

    ``J`` ``(n, k)`` and ``r`` ``(n,)``: the whitened residual's Jacobian and residual over ``mask``'s pixels
    (row-major, ``bands`` a pixel; rows past them, a noise correction, are left out). ``(J^T J)^-1 M
    (J^T J)^-1`` with ``M`` the sum over blocks of each block's score ``J_b^T r_b`` squared, and the small-sample
    factor ``G / (G - 1) (n - 1) / (n - k)`` (CR1; Liang and Zeger 1986, Cameron and Miller 2015, eq. 11-12).
    It holds what the model's noise does not: a twin's own errors that are correlated over neighbouring
    pixels or trade against a parameter in one part of the scene. None with fewer than ``MIN_BLOCKS``."""
    lines, samples = np.nonzero(mask)
    n = len(lines) * bands
    blocks = (lines // block) * (mask.shape[1] // block + 1) + samples // block
    ids, of_pixel = np.unique(blocks, return_inverse=True)
    g_count = len(ids)
    if g_count < MIN_BLOCKS:
        return None
    J, r = J[:n], r[:n]
    of_row = np.repeat(of_pixel, bands)
    score = np.stack([np.bincount(of_row, weights=J[:, c] * r, minlength=g_count) for c in range(J.shape[1])],
                     axis=1)
    bread = np.linalg.pinv(J.T @ J)
    k = J.shape[1]
    factor = g_count / (g_count - 1) * (n - 1) / max(n - k, 1)
    return factor * bread @ (score.T @ score) @ bread


def delta_bic(delta_ssr: float, phi: float, area: float, k: int, n: int) -> float:
    """BIC gain of ``k`` parameters that remove ``delta_ssr`` of whitened SSR from ``n`` values: the SSR in
    units of the chi2/dof left (``phi``) and counted on ``n / area`` independent values (``area`` the residual's
    correlation area [px])."""
    return delta_ssr / (phi * area) - k * math.log(n / area)
