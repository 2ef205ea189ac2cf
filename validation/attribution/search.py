"""The attribution itself: the inputs, the forward search, the nuisance refit, the findings with their intervals and
the residual report."""

from __future__ import annotations


import contextlib
import dataclasses
import math
import os
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from sim.effects import EFFECTS, Context, apply_all, line_blocks, linearise, spectral_values
from sim.object_patch import object_patch
from validation.findings import Finding
from validation.jsonable import jsonable
from validation.attribution.blobs import _blob_fill, _blobs
from validation.attribution.diagnostics import _diagnostics, _noise_test, _rms, _unexplained
from validation.attribution.fit import _Cand, _Fit, _Problem, _candidates, _fit, _floating, _joint, coregister
from validation.attribution.select import FitPool, _Selector, fit_lines
from validation.attribution.settings import ALL, AttributionResult, SearchSettings, _Z95


#: The model's own stated approximations, refitted beside the chosen effects: a sub-percent gain error in
#: every band is what the atmosphere estimated from the weather leaves, and a pose lag of a few ms the
#: stamps' own bound (controller.collection.plans). Too small to be reported as what the model lacks, they are what
#: the library does explain: the effects' intervals allow for them (an open-shutter offset trades against
#: a gain) and the test for an unexplained residual is made beside them.
NUISANCE = ("gain", "pose_lag")


def _with_nuisance(prob: _Problem, fits: list[_Fit], cands: list[_Cand], mask) -> list[_Fit] | None:
    """The chosen effects and the nuisance effects they do not already hold, refitted jointly (None: no
    nuisance candidate), the chosen ones first."""
    have = {f.cand.name for f in fits}
    extra = [c for c in cands if c.name in NUISANCE and c.name not in have]
    if not extra:
        return None
    added: list[_Fit] = []
    for cand in extra:
        added.append(_fit(prob, [f.pair for f in fits + added], cand, mask, max_iter=4))
    return _joint(prob, fits + added, mask)


def _sd(fit: _Fit) -> np.ndarray:
    """Each parameter's standard deviation: the model's (the noise, inflated by the chi2/dof left and the
    residual's correlation area), or the block-robust one where the residual's spread over the scene says more."""
    if fit.cov is None:
        return np.full(len(fit.x), np.inf)
    sd = np.sqrt(np.clip(np.diag(fit.cov), 0, None) * fit.phi * fit.area)
    if fit.cov_block is not None:
        sd = np.maximum(sd, np.sqrt(np.clip(np.diag(fit.cov_block), 0, None)))
    return sd


def _ci(fit: _Fit, alt: _Fit | None = None) -> dict:
    """95 % interval of each parameter: the statistical one (``_sd``), widened to hold the fit beside the
    nuisance effects (``alt``) with its own statistical interval."""
    out = {}
    for f in (fit,) if alt is None else (fit, alt):
        sd = _sd(f)
        for i, k in enumerate(f.cand.keys):
            lo = float(max(f.cand.lo[i], f.x[i] - _Z95 * sd[i]))
            hi = float(min(f.cand.hi[i], f.x[i] + _Z95 * sd[i]))
            out[k] = [min(lo, out[k][0]), max(hi, out[k][1])] if k in out else [lo, hi]
    return out


def _effect_entry(fit: _Fit, ctx: Context, alt: _Fit | None = None) -> Finding:
    params = fit.cand.params(fit.x)
    material = ctx.material_name(params.pop("material")) if "material" in params else None
    provenance = {"delta_ssr": fit.delta_ssr, "cv_gain": fit.cv_gain}
    if alt is not None:
        provenance["params_with_nuisance"] = {k: float(v) for k, v in zip(fit.cand.keys, alt.x)}
    spec = EFFECTS[fit.cand.name]
    spectral = [k for k in spec.params if f"{k}_p1" in spec.params]
    if spectral:
        provenance["per_band"] = {k: spectral_values(params, k, ctx.wavelength_nm, ctx.span_nm).tolist()
                                  for k in spectral}
    return Finding(fit.cand.name, params, interval=_ci(fit, alt), statistical_interval=_ci(fit),
                   delta_bic=fit.delta_bic, material=material, provenance=provenance)


def attribute(measured_counts, synthetic_counts, ctx: Context, *, candidates=ALL,
              settings: SearchSettings = SearchSettings(), rerender=None, rerender_step: dict | None = None,
              seed: int = 0, synthetic_noise=None, valid=None, bands=None, pixel_variance=None,
              pixel_covariance=None, negligible=None, bias_pixels: int | None = None, log=None) -> AttributionResult:
    """Find the effects of the library that the model lacks, or report the residual as unexplained.

    ``measured_counts``, ``synthetic_counts``: ``(lines, samples, bands)``
    counts, dark lines included. ``candidates``: effect names to consider.
    ``rerender(name, params) -> counts cube``: the model re-rendered with a
    scene effect (same noise seed), used to linearise ``sun_azimuth`` and to
    check that linearisation at the fitted value. ``synthetic_noise``: the
    noise [counts] the synthetic was rendered with (recommended: unbiased fits
    of blur and shifts). ``valid``: ``(lines, samples)`` pixels to use.
    ``settings``: the search's thresholds (``SearchSettings``, its ``Relevance`` gates). ``pixel_variance``
    ``(lines, samples)``: variance the model's own sampling adds per pixel; alone, in units of the noise and
    with its band shape, with ``pixel_covariance`` ``(bands, bands)`` [counts^2 per unit of v] its own band
    shape (each pixel whitened for ``noise + v * pixel_covariance``: the model's errors at
    mixed pixels are spectra of their own, not noise-shaped, and a fit weighted as if they were is biased:
    5 % gain found as 4.6 %).
    ``negligible(name, params) -> bool``: a fit statistically significant but physically nothing (a pose
    lag of a hundredth of a line) is not chosen; it stays in the candidate table, marked.
    ``bias_pixels``: how many dark pixels the model's bias was averaged from (with ``ctx.noise_covariance``):
    that bias's error is common to every pixel, so the test for a mean residual spectrum allows for it.
    ``bands``: the bands to fit on (indices or a boolean mask, e.g. the good-band
    list; default all); the effects found are applied to every band of
    ``model_counts_after``. ``log(message)``: the search's progress, a line a round.
    """
    inp = _inputs(measured_counts, synthetic_counts, ctx, candidates, settings.edge_lines, synthetic_noise,
                  valid, bands, pixel_variance, pixel_covariance)
    if rerender is not None and "sun_azimuth" in candidates:
        step = (rerender_step or {}).get("sun_azimuth", 2.0)
        inp = inp.linearised("sun_azimuth", linearise("sun_azimuth", rerender, step))
    prob = _Problem(inp.m, inp.s, inp.ctx, inp.noise, seed, inp.pixel_variance, inp.pixel_covariance)
    cands = _candidates(candidates, inp.ctx, inp.valid, inp.coreg["line_shift_px"])
    diagnostics = {"coregistration": inp.coreg, "fit_bands": inp.fit_bands.tolist(),
                   "edge_lines": int(settings.edge_lines)}
    with _pool(settings) as pool:
        found = _search(inp, prob, cands, settings, negligible, seed, "missing_object" in candidates, diagnostics,
                        log or (lambda m: None), pool)
    after = _after(inp, prob, found)
    beside = _with_nuisance(found.fit_prob, found.fits, cands, found.fit_mask)
    alts = beside[:len(found.fits)] if beside else [None] * len(found.fits)
    effects = [_effect_entry(f, inp.ctx_full, a) for f, a in zip(found.fits, alts)]
    effects += [_object_entry(b, fill) for b, fill in zip(found.blobs, after.fills)]
    if "noise" in candidates:
        nt = _noise_test(prob, inp.m, inp.ctx, settings.bic_threshold)
        diagnostics["noise_test"] = nt
        lo, hi = EFFECTS["noise"].bounds["scale"]
        if nt["delta_bic"] > settings.bic_threshold and lo <= nt["scale"] <= hi:
            effects.append(Finding("noise", {"scale": nt["scale"]}, interval={"scale": tuple(nt["ci"])},
                                   delta_bic=nt["delta_bic"], provenance={"against": nt["against"]}))
    if "sun_azimuth" in inp.ctx.linearisation and rerender is not None:
        checks = _linearisation_check(inp, found.fits, rerender)
        if checks:
            diagnostics["linearisation_check"] = checks
    unexplained = _residual_report(inp, prob, found, after, beside, bias_pixels, diagnostics)
    return AttributionResult(effects=effects, unexplained=jsonable(unexplained),
                             model_counts_after=after.model_after_full, chi2_dof_before=after.chi2_before,
                             chi2_dof_after=after.chi2_after, diagnostics=jsonable(diagnostics),
                             objects=after.objects)


@dataclass(frozen=True)
class _Inputs:
    """The checked cubes: on every band (``*_full``, ``ctx_full``) and on the fitted bands (``m``, ``s``,
    ``noise``, ``ctx``), the pixels used (``valid``: finite, past the edge lines) and the coregistration."""

    m_full: np.ndarray
    s_full: np.ndarray
    noise_full: np.ndarray | None
    fit_bands: np.ndarray
    m: np.ndarray
    s: np.ndarray
    noise: np.ndarray | None
    valid: np.ndarray
    ctx_full: Context
    ctx: Context
    pixel_variance: np.ndarray | None
    pixel_covariance: np.ndarray | None
    coreg: dict

    def linearised(self, name: str, derivative: np.ndarray) -> "_Inputs":
        """The same inputs with a scene effect's derivative cube (every band) in both contexts."""
        full = dataclasses.replace(self.ctx_full, linearisation={**self.ctx_full.linearisation, name: derivative})
        return dataclasses.replace(self, ctx_full=full, ctx=full.select_bands(self.fit_bands))


def _inputs(measured_counts, synthetic_counts, ctx: Context, candidates, edge_lines: int, synthetic_noise,
            valid, bands, pixel_variance, pixel_covariance) -> _Inputs:
    """``attribute``'s arguments checked (a ValueError naming the one that is wrong) and cut to the fitted bands."""
    m_full, s_full = _floating(measured_counts), _floating(synthetic_counts)
    noise_full = None if synthetic_noise is None else _floating(synthetic_noise)
    if m_full.shape != s_full.shape or m_full.ndim != 3:
        raise ValueError(f"measured {m_full.shape} and synthetic {s_full.shape} must be the same "
                         f"(lines, samples, bands)")
    if noise_full is not None and noise_full.shape != m_full.shape:
        raise ValueError(f"synthetic_noise: shape {noise_full.shape} is not the cubes' {m_full.shape}")
    fit_bands = np.arange(m_full.shape[2]) if bands is None else (
        np.flatnonzero(bands) if np.asarray(bands).dtype == bool else np.asarray(bands, int))
    if len(fit_bands) < 2:
        raise ValueError(f"bands: {len(fit_bands)} band(s) to fit on; need at least 2")
    unknown = [c for c in candidates if c not in EFFECTS]
    if unknown:
        raise ValueError(f"candidates: {unknown[0]!r} is not one of {', '.join(EFFECTS)}")
    if ctx.shutter_closed.shape != (m_full.shape[0],):
        raise ValueError(f"ctx.shutter_closed: {ctx.shutter_closed.shape} for {m_full.shape[0]} lines")
    m, s = m_full[:, :, fit_bands], s_full[:, :, fit_bands]
    valid = np.ones(m.shape[:2], bool) if valid is None else np.asarray(valid, bool)
    valid = valid & np.isfinite(m).all(axis=2) & np.isfinite(s).all(axis=2)
    sl = ctx.open_lines
    if edge_lines > 0:
        valid[sl.start:sl.start + edge_lines] = False
        valid[max(sl.stop - edge_lines, sl.start):sl.stop] = False
    if pixel_covariance is not None:
        pixel_covariance = np.asarray(pixel_covariance, float)
        if pixel_covariance.shape != (m_full.shape[2],) * 2:
            raise ValueError(f"pixel_covariance: shape {pixel_covariance.shape}, "
                             f"not ({m_full.shape[2]}, {m_full.shape[2]})")
        pixel_covariance = pixel_covariance[np.ix_(fit_bands, fit_bands)]
    return _Inputs(m_full, s_full, noise_full, fit_bands, m, s,
                   None if noise_full is None else noise_full[:, :, fit_bands], valid, ctx,
                   ctx.select_bands(fit_bands), None if pixel_variance is None else np.asarray(pixel_variance, float),
                   pixel_covariance, coregister(m[sl], s[sl]))


@dataclass(frozen=True)
class _Found:
    """What the search chose: the global effects' joint fits, the localised misfits (blobs), the pixels left
    for the global fits once the blobs are masked, and every candidate's row of every round. ``fit_prob`` and
    ``fit_mask``: the problem and pixels the global effects were fitted on (the whole scan's, or a large scan's
    ``fit_lines``)."""

    fits: list
    blobs: list
    used: np.ndarray
    table: list
    fit_prob: _Problem
    fit_mask: np.ndarray


def _search(inp: _Inputs, prob: _Problem, cands, settings: SearchSettings, negligible, seed: int,
            objects: bool, diagnostics: dict, log, pool: FitPool) -> _Found:
    """Forward selection and backward elimination of the global effects (on ``fit_lines`` for a large scan),
    then up to two rounds of localised misfits on every pixel, each masked and the selection redone from the
    effects already chosen."""
    rel, bands = settings.relevance, inp.m.shape[2]
    used = inp.valid.copy()
    lines = fit_lines(inp.ctx.shutter_closed, inp.valid)
    if lines is None:
        keep, fitted, fit_prob = slice(None), np.ones(len(inp.valid), bool), prob
    else:
        keep, fitted = lines
        fit_prob = _Problem(inp.m[keep], inp.s[keep], inp.ctx.take_lines(keep),
                            None if inp.noise is None else inp.noise[keep], seed,
                            None if inp.pixel_variance is None else inp.pixel_variance[keep], inp.pixel_covariance)
        diagnostics["fit_lines"] = {"lines": int(len(keep)), "of_lines": int(len(inp.ctx.shutter_closed)),
                                    "fitted_lines": int(fitted.sum()),
                                    "fitted_px": int((inp.valid[keep] & fitted[:, None]).sum()),
                                    "of_px": int(inp.valid.sum())}
        log(f"attribution: the global effects fitted on {len(keep)} of {len(inp.valid)} lines "
            f"({diagnostics['fit_lines']['fitted_px']} of {diagnostics['fit_lines']['of_px']} usable pixels)")
    selector = _Selector(fit_prob, cands, settings, negligible, log, pool)

    def fit_mask():
        return used[keep] & fitted[:, None]

    fits, table = selector.run(fit_mask())
    blobs: list = []
    for _ in range(2 if objects else 0):
        model = prob.model([f.pair for f in fits])
        w = prob.white_residual(model)
        phi = max(1.0, _sum_squares(w, used) / max(used.sum() * bands, 1))
        new = _blobs(prob, model, w, inp.ctx, used, phi, settings.bic_threshold, min_contrast=rel.min_contrast,
                     min_area_px=rel.min_area_px, min_sigma=rel.min_sigma)
        del model, w
        log(f"attribution: {len(new)} localised misfit(s) found on every pixel")
        if not new:
            break
        blobs += new
        before = fit_mask()
        for b in new:
            used &= ~ndimage.binary_dilation(b["mask"], iterations=2)
        if np.array_equal(fit_mask(), before):
            continue  # the misfits lie outside the fit lines: the global effects' problem is unchanged
        fits, rows = selector.run(fit_mask(), start=fits)
        table += rows
    return _Found(fits, blobs, used, table, fit_prob, fit_mask())


def _residual(m: np.ndarray, model: np.ndarray, bands) -> np.ndarray:
    """``m - model[:, :, bands]`` in ``m``'s dtype (float32 at the full panorama), a block of lines at a time."""
    out = np.empty(m.shape, m.dtype)
    for b in line_blocks(len(m)):
        out[b] = m[b] - model[b][:, :, bands]
    return out


def _sum_squares(w: np.ndarray, mask: np.ndarray) -> float:
    """Sum of the squares of ``w``'s ``mask`` pixels, in float64, a block of lines at a time (no copy of the scan)."""
    return float(sum((np.asarray(w[b][mask[b]], float) ** 2).sum() for b in line_blocks(len(w))))


@contextlib.contextmanager
def _pool(settings: SearchSettings):
    """The search's ``FitPool``: local threads, or the workers of ``settings.scheduler`` while the search runs."""
    workers = settings.workers or os.cpu_count() or 1
    if settings.scheduler is None:
        yield FitPool(workers)
        return
    from dask.distributed import Client

    with Client(settings.scheduler, timeout="30s") as client:
        yield FitPool(workers, client)


@dataclass(frozen=True)
class _After:
    """The twin with the chosen effects and the blobs' fills (``model_after_full``, every band), the fills as
    ``patches`` (each blob's region and the counts added there, every band), its whitened residual on the
    fitted bands, and chi2/dof before and after."""

    model_after_full: np.ndarray
    patches: list
    w_before: np.ndarray
    w_after: np.ndarray
    chi2_before: float
    chi2_after: float
    k_total: int
    fills: list
    objects: list


def _after(inp: _Inputs, prob: _Problem, found: _Found) -> _After:
    chain = [f.pair for f in found.fits]
    noise = inp.noise_full
    inp.ctx.forget_derived()  # the fitted bands' material light (0.6 GB at full size): made again if needed
    model = apply_all(chain, inp.s_full - noise if noise is not None else inp.s_full, inp.ctx_full)
    inp.ctx_full.forget_derived()  # the caller's context: it would hold a material's light of every band
    if noise is not None:
        model += noise
    fills, objects = [], []
    for b in found.blobs:  # each on the twin with the global effects alone
        fill = _blob_fill(b, inp.m_full, model, noise, inp.ctx_full)
        fill["model_counts"] = model[b["mask"]].mean(axis=0)
        fills.append(fill)
        objects.append(_object_of(b["region"], fill["values"], model, noise, inp.ctx_full))
    patches = [(b["region"], fill.pop("values")) for b, fill in zip(found.blobs, fills)]
    for region, values in patches:
        model[region] += values
    valid, bands = inp.valid, inp.m.shape[2]
    n_all = int(valid.sum()) * bands
    # The whitened residuals are kept in float32 (at the full panorama each is 0.3 GB so, 0.6 GB in float64).
    w_before = prob.white_residual(prob.model([]))
    ssr_before = _sum_squares(w_before, valid)
    w_after = prob.white_residual(model, inp.fit_bands)
    ssr_after = _sum_squares(w_after, valid) + prob.correction(chain, valid)[0]
    k_total = sum(len(f.x) for f in found.fits) + len(found.blobs) * (bands + 3)
    return _After(model, patches, w_before, w_after, float(ssr_before / n_all),
                  float(ssr_after / max(n_all - k_total, 1)), k_total, fills, objects)


def _object_of(region: np.ndarray, values: np.ndarray, model: np.ndarray, noise, ctx: Context):
    """A blob's patch on its bounding box (``sim.object_patch``), and the twin's signal there."""
    ls, ss = np.nonzero(region)
    box = (slice(int(ls.min()), int(ls.max()) + 1), slice(int(ss.min()), int(ss.max()) + 1))
    patch = np.zeros((box[0].stop - box[0].start, box[1].stop - box[1].start, values.shape[1]))
    patch[region[box]] = values
    lines, _, bands = model.shape
    bias = np.broadcast_to(ctx.bias_cube(lines), (lines, 1, bands))[box[0]]
    above = model[box] - (0.0 if noise is None else noise[box]) - bias
    found = object_patch(patch, region[box], above)
    return dataclasses.replace(found, line0=found.line0 + box[0].start, sample0=found.sample0 + box[1].start)


def _object_entry(b: dict, fill: dict) -> Finding:
    """A localised misfit's entry: where and how large, its fill's spectrum and its contrast to the model."""
    return Finding("missing_object",
                   params={"line": b["line"], "sample": b["sample"], "area_px": b["area_px"],
                           "radius_px": math.sqrt(b["area_px"] / math.pi), "contrast": b.get("contrast", 0.0),
                           "sigma": b.get("sigma", 0.0)},
                   interval={"line": (float(b["lines"][0]), float(b["lines"][1])),
                             "sample": (float(b["samples"][0]), float(b["samples"][1]))},
                   delta_bic=b["delta_bic"],
                   provenance={"kind": b["kind"], "spectrum_radiance": fill["spectrum"].tolist(),
                               "contrast_counts": (fill["counts"] - fill["model_counts"]).tolist()
                               if b["kind"] != "added" else fill["counts"].tolist()})


def _linearisation_check(inp: _Inputs, fits, rerender) -> dict:
    """How far the linearised scene effect is from the twin re-rendered at the fitted value (relative norm)."""
    checks = {}
    for f in fits:
        if f.cand.name == "sun_azimuth" and f.x[0] != 0:
            exact = np.asarray(rerender("sun_azimuth", {"d_phi_deg": float(f.x[0])}), float) - inp.s
            lin = float(f.x[0]) * inp.ctx.linearisation["sun_azimuth"]
            checks["sun_azimuth"] = {
                "relative_error": float(np.linalg.norm(exact - lin) / (np.linalg.norm(exact) or 1.0))}
    return checks


def _residual_report(inp: _Inputs, prob: _Problem, found: _Found, after: _After, beside, bias_pixels,
                     diagnostics: dict) -> dict:
    """The test for what is left unexplained (beside the nuisance effects, which the library does explain),
    and the before/after diagnostics written into ``diagnostics``."""
    m, ctx, valid = inp.m, inp.ctx, inp.valid
    n_all = int(valid.sum()) * m.shape[2]
    resid_before, resid_after = m - inp.s, _residual(m, after.model_after_full, inp.fit_bands)
    diag_before = _diagnostics(resid_before, after.w_before, prob, ctx, valid)
    diag_after = _diagnostics(resid_after, after.w_after, prob, ctx, valid)
    bias_cov_white = None
    if bias_pixels and ctx.noise_covariance is not None:
        bias_cov_white = prob.wt.T @ np.asarray(ctx.noise_covariance, float) @ prob.wt / bias_pixels
    w_test, chi2_test = after.w_after, after.chi2_after
    if beside:
        extra = beside[len(found.fits):]
        beside_model = prob.model([f.pair for f in beside])
        for region, values in after.patches:
            beside_model[region] += values[:, inp.fit_bands]
        w_test = prob.white_residual(beside_model)
        del beside_model
        chi2_test = _sum_squares(w_test, valid) / max(n_all - after.k_total - sum(len(f.x) for f in extra), 1)
        diagnostics["nuisance"] = [{"name": f.cand.name, "params": f.cand.params(f.x)} for f in extra]
    unexplained = _unexplained(w_test, resid_after, chi2_test, ctx, valid, diag_after, bias_cov_white)
    cov = prob.cov_resid
    diagnostics.update({
        "before": diag_before, "after": diag_after, "candidates": found.table,
        "rms_counts_before": _rms(resid_before, ctx, valid), "rms_counts_after": _rms(resid_after, ctx, valid),
        "rms_radiance_before": _rms(resid_before, ctx, valid, ctx.gain),
        "rms_radiance_after": _rms(resid_after, ctx, valid, ctx.gain),
        "noise_floor_counts": float(np.sqrt(np.diag(cov).mean())),
        "noise_floor_radiance": float(np.sqrt((ctx.gain ** 2 * np.diag(cov)).mean())),
        "n_samples": n_all, "exact_noise": prob.exact,
        "blobs_masked_px": int((valid & ~found.used).sum()),
    })
    return unexplained
