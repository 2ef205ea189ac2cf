"""Choosing effects: the lines a large scan is fitted on, delta BIC, cross-validated gain and the forward and backward
search."""

from __future__ import annotations


import math
import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from threadpoolctl import threadpool_limits

from sim.effects import apply_all, material_weight
from validation.attribution.fit import _Fit, _Problem, _corr_area, _fit, _joint, delta_bic, split_chain
from validation.attribution.settings import SearchSettings


#: Above this many usable open pixels the global effects are searched, refitted and given their intervals on a
#: subset of whole lines (``fit_lines``): blocks spread over the scan that hold about this many usable open
#: pixels, and some of each dark region's lines. The localised misfits and the residual's report still see every
#: pixel. Each fit evaluates the whole chain of effects on its cube some tens of times a candidate and round, so
#: at the full panorama's size (1.3 M pixels) a search over every pixel takes most of an hour, while a tenth of
#: them holds the power the fits need (the thesis's effects stand out at delta BIC 1e3 to 1e5 on the quick
#: size's 40 000 pixels).
FIT_PX = 60_000


FIT_BLOCK_LINES = 48


#: Lines kept on each side of a block but left out of its fit: as far as an operator reaches along the lines (a
#: pose lag at its bound, 1 s, is 20 lines at 20 Hz; the widest blur's kernel reaches 17), so the seams between
#: blocks never enter a residual.
FIT_MARGIN_LINES = 20


#: Dark lines kept of each dark region, evenly spaced over it: enough for the band covariance (60 x 60 from
#: 16 000 pixels at 800 samples a line), and the drift's line variable still spans the region.
FIT_DARK_LINES = 20


def fit_lines(closed: np.ndarray, valid: np.ndarray):
    """``(line indices to keep, (kept lines,) bool: fitted there)`` for a large scan, or None to use every line."""
    target_px, block, margin = FIT_PX, FIT_BLOCK_LINES, FIT_MARGIN_LINES
    open_idx = np.flatnonzero(~closed)
    usable = int(valid[open_idx].sum()) if len(open_idx) else 0
    if usable <= target_px:
        return None
    k = int(np.ceil(target_px / (usable / len(open_idx) * block)))
    if k * (block + 2 * margin) > 0.5 * len(open_idx):
        return None  # hardly less than the whole scan
    a, b = int(open_idx[0]), int(open_idx[-1]) + 1
    keep = np.zeros(len(closed), bool)
    for region in (np.flatnonzero(closed[:a]), b + np.flatnonzero(closed[b:])):
        take = np.unique(np.round(np.linspace(0, len(region) - 1, min(FIT_DARK_LINES, len(region)))).astype(int))
        keep[region[take]] = True
    fitted = keep.copy()
    for s0 in np.round(a + (np.arange(k) + 0.5) * (b - a) / k - block / 2).astype(int):  # centred in k equal parts
        keep[max(a, s0 - margin):min(b, s0 + block + margin)] = True
        fitted[s0:s0 + block] = True
    idx = np.flatnonzero(keep)
    return idx, fitted[idx]


def parallel_map(fn, items: list, workers: int) -> list:
    """``[fn(i) for i in items]`` on ``workers`` threads, in order. Each candidate's fit is independent of the
    others', and its work (numpy, scipy.ndimage, one-thread BLAS) releases the GIL."""
    if workers <= 1 or len(items) <= 1:
        return [fn(i) for i in items]
    with threadpool_limits(limits=1, user_api="blas"), ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(fn, items))


def _one_blas_thread(fn, item, shared: dict):
    with threadpool_limits(limits=1, user_api="blas"):  # the local threads' sums, so the same bits
        return fn(item, **shared)


class FitPool:
    """Where a round's independent fits run: ``workers`` threads here, or a Dask cluster's workers (``client``).

    On a cluster the round's shared inputs (the fit problem, the chain, its cubes) are scattered to every worker
    once and each candidate is one task; each worker sums on one BLAS thread, as the local threads do, so the
    fits are the same bits wherever they run."""

    def __init__(self, workers: int, client=None):
        self.workers, self.client = workers, client

    def map(self, fn, items: list, **shared) -> list:
        """``[fn(i, **shared) for i in items]``, in order; ``fn`` a module-level function (it travels by name)."""
        if self.client is None or len(items) <= 1:
            return parallel_map(lambda i: fn(i, **shared), items, self.workers)
        [ref] = self.client.scatter([shared], broadcast=True, hash=False)
        futures = self.client.map(_one_blas_thread, [fn] * len(items), items, [ref] * len(items), pure=False)
        try:
            return self.client.gather(futures)
        finally:
            self.client.cancel(futures + [ref])


def _fit_scored(cand, *, prob: _Problem, chain, pres: dict, mask, r_neutral, ssr0: float, k_before: int) -> _Fit:
    """One candidate fitted after the chain's effects before it (``pres``, by the chain part's repr) and scored."""
    before = tuple(split_chain(chain, cand.name)[0])
    fit = _fit(prob, chain, cand, mask, pre=pres[repr(before)], r_neutral=r_neutral)
    _score(prob, chain, fit, ssr0, mask, k_before)
    return fit


def _score(prob: _Problem, chain, fit: _Fit, ssr0: float, mask, k_before: int) -> None:
    bands = prob.m.shape[2]
    n = int(mask.sum()) * bands
    if fit.resid is not None:  # the fit's own residual: no need to evaluate the model again
        ssr1, sd = fit.ssr, 0.0
        w = np.zeros(prob.m.shape)
        w[mask] = fit.resid.reshape(-1, bands)
    else:
        ssr1, sd, w = prob.ssr(chain + [fit.pair], mask)
    k = len(fit.x)
    fit.ssr, fit.extra = ssr1, 3.0 * sd
    fit.delta_ssr = ssr0 - ssr1
    fit.phi = max(1.0, ssr1 / max(n - k - k_before, 1))
    tl, ts = _corr_area(w if fit.resid is not None else np.where(mask[:, :, None], w, 0.0))
    fit.area = max(1.0, tl * ts)
    fit.delta_bic = delta_bic(fit.delta_ssr - fit.extra, fit.phi, fit.area, k, n)


def _folds(shape, mask, block: int) -> list[np.ndarray]:
    li = (np.arange(shape[0]) // block)[:, None]
    si = (np.arange(shape[1]) // block)[None, :]
    checker = ((li + si) % 2).astype(bool)
    return [mask & ~checker, mask & checker]


class _Selector:
    def __init__(self, prob: _Problem, cands, settings: SearchSettings, negligible=None, log=None, pool=None):
        self.log = log or (lambda m: None)
        self.prob, self.cands, self.stop_at_noise = prob, cands, settings.stop_at_noise
        self.negligible, self.relevance = negligible, settings.relevance
        self.bic_threshold, self.min_chi2_gain = settings.bic_threshold, settings.min_chi2_gain
        self.max_effects = settings.max_effects
        self.workers = settings.workers or os.cpu_count() or 1
        self.pool = pool or FitPool(self.workers)

    def _pres(self, todo) -> dict[str, np.ndarray]:
        """The chain's effects before each candidate applied to the model's cube, once for each distinct part."""
        parts = {repr(tuple(b)): b for b in (split_chain(self.chain, c.name)[0] for c in todo)}
        made = parallel_map(lambda b: apply_all(b, self.prob.base, self.prob.ctx), list(parts.values()),
                            self.workers)
        return dict(zip(parts, made))

    def _relevant(self, fit: _Fit, ssr0: float, mask) -> bool:
        """Practical relevance: a global effect removes ``min_chi2_gain`` of chi2/dof and explains
        ``min_rel_gain`` of the weighted residual; a material's change does both on the pixels it covers, and
        covers ``min_material_px`` pixels at least half (a material seen only in mixed pixels is fitted to the
        model's sampling there)."""
        rel, bands = self.relevance, self.prob.m.shape[2]

        def enough(pixels, ssr) -> bool:
            return (fit.delta_ssr >= self.min_chi2_gain * int(pixels.sum()) * bands
                    and fit.delta_ssr >= rel.min_rel_gain * ssr)

        if fit.cand.name != "material_scale":
            return enough(mask, ssr0)
        w = material_weight(self.prob.ctx, fit.cand.fixed["material"])
        if int((mask & (w >= 0.5)).sum()) < rel.min_material_px:
            return False
        own = mask & (w > 0)
        return enough(own, self.prob.ssr(self.chain, own)[0])

    def _cv(self, fit: _Fit, mask) -> float:
        """Held-out gain: fit on one half of a checkerboard of blocks, score on the other, both ways."""
        prob = self.prob
        block = max(4, min(prob.m.shape[0], prob.m.shape[1]) // 6)
        gain = 0.0
        folds = _folds(prob.m.shape[:2], mask, block)
        for train, test in (folds, folds[::-1]):
            if not train.any() or not test.any():
                return float("nan")
            f = _fit(prob, self.chain, fit.cand, train, max_iter=4)
            gain += prob.ssr(self.chain, test)[0] - prob.ssr(self.chain + [f.pair], test)[0]
        return gain

    def run(self, mask, start: list[_Fit] = ()) -> tuple[list[_Fit], list[dict]]:
        """Greedy forward selection from the effects ``start`` (refit on ``mask``), then backward elimination."""
        prob = self.prob
        bands = prob.m.shape[2]
        n = int(mask.sum()) * bands
        self.fits: list[_Fit] = _joint(prob, list(start), mask) if start else []
        self.chain = [f.pair for f in self.fits]
        table = []
        for rnd in range(self.max_effects):
            k_before = sum(len(f.x) for f in self.fits)
            ssr0, _, w0 = prob.ssr(self.chain, mask)
            r_neutral = w0[mask].ravel()
            del w0
            chi2 = ssr0 / max(n - k_before, 1)
            if self.stop_at_noise and chi2 <= 1.0 + 3.0 * math.sqrt(2.0 / n):
                break
            t0 = time.perf_counter()
            chosen = {f.cand.label for f in self.fits}
            todo = [c for c in self.cands if c.label not in chosen and (
                c.name == "material_scale" or c.name not in {f.cand.name for f in self.fits})]

            pres = self._pres(todo)

            scored = self.pool.map(_fit_scored, todo, prob=prob, chain=self.chain, pres=pres, mask=mask,
                                   r_neutral=r_neutral, ssr0=ssr0, k_before=k_before)
            pres.clear()  # the cubes go before the winner's refits
            scored.sort(key=lambda f: -f.delta_bic)
            winner = None
            for fit in scored:
                if fit.delta_bic <= self.bic_threshold:
                    break
                if not self._relevant(fit, ssr0, mask):
                    continue
                if self.negligible is not None and self.negligible(fit.cand.name, fit.cand.params(fit.x)):
                    fit.negligible = True  # never chosen, so never applied: the next candidate may win
                    continue
                fit.cv_gain = self._cv(fit, mask)
                if fit.cv_gain > 0:
                    winner = fit
                    break
            for fit in scored:
                table.append({"round": rnd, "candidate": fit.cand.label, "params": fit.cand.params(fit.x),
                              "delta_ssr": fit.delta_ssr, "delta_bic": fit.delta_bic, "cv_gain": fit.cv_gain,
                              "phi": fit.phi, "corr_area_px": fit.area, "chosen": fit is winner,
                              "negligible": fit.negligible})
            self.log(f"attribution: round {rnd}: {winner.cand.label if winner else 'nothing'} chosen of "
                     f"{len(scored)} candidates (chi2/dof {chi2:.3f} before it; {time.perf_counter() - t0:.0f} s)")
            if winner is None:
                break
            self.fits.append(winner)
            self.fits = _joint(prob, self.fits, mask)
            self.chain = [f.pair for f in self.fits]
        self._backward(mask)
        return self.fits, table

    def _backward(self, mask) -> None:
        """Drop-one delta BIC of each chosen effect (the others at their joint values); drop those that fail."""
        prob = self.prob
        bands = prob.m.shape[2]
        n = int(mask.sum()) * bands
        while self.fits:
            ssr_full, sd_full, w = prob.ssr(self.chain, mask)
            k_all = sum(len(f.x) for f in self.fits)
            phi = max(1.0, ssr_full / max(n - k_all, 1))
            tl, ts = _corr_area(np.where(mask[:, :, None], w, 0.0))
            area = max(1.0, tl * ts)
            worst = None
            for i, f in enumerate(self.fits):
                rest = [g.pair for j, g in enumerate(self.fits) if j != i]
                ssr_rest, sd_rest, _ = prob.ssr(rest, mask)
                extra = 3.0 * max(sd_full, sd_rest)
                f.delta_ssr = ssr_rest - ssr_full
                f.delta_bic = delta_bic(f.delta_ssr - extra, phi, area, len(f.x), n)
                f.phi, f.area = phi, area
                if f.delta_bic <= self.bic_threshold and (worst is None or f.delta_bic < worst.delta_bic):
                    worst = f
            if worst is None:
                return
            self.fits = [f for f in self.fits if f is not worst]
            if self.fits:
                self.fits = _joint(prob, self.fits, mask)
            self.chain = [f.pair for f in self.fits]
