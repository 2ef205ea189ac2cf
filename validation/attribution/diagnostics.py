"""What is left: the noise test, the residual's diagnostics by material, line and spectral shape, and the test for an
unexplained residual."""

from __future__ import annotations


import math
import warnings
from dataclasses import dataclass

import numpy as np
from scipy import ndimage, stats

from sim.dark_lines import distinct_dark_regions
from sim.effects import BLOCK_LINES, Context, line_blocks
from sim.sensor import covariance_from_dark
from validation.attribution.fit import _Problem, _corr_area
from validation.attribution.settings import _Z95


def _noise_test(prob: _Problem, measured, ctx, bic_threshold) -> dict | None:
    regions = distinct_dark_regions(ctx.shutter_closed)
    cov_m = covariance_from_dark([measured[r] for r in regions])
    bands = measured.shape[2]
    n_m = sum(len(r) for r in regions) * measured.shape[1] - len(regions)
    if ctx.noise_covariance is not None:
        ref, n_eff, against = np.asarray(ctx.noise_covariance, float), n_m, "declared"
    else:
        ref, n_eff, against = prob.cov_synth, n_m / 2.0, "synthetic dark lines"
    t = float(np.trace(np.linalg.solve(ref, cov_m))) / bands  # MLE of scale^2 in cov_m = scale^2 ref
    dlogl = 0.5 * n_eff * bands * (t - 1.0 - math.log(t))
    delta_bic = 2.0 * dlogl - math.log(n_eff * bands)
    se = t * math.sqrt(2.0 / (n_eff * bands))
    return {"scale": math.sqrt(t), "ci": [math.sqrt(max(t - _Z95 * se, 0.0)), math.sqrt(t + _Z95 * se)],
            "delta_bic": delta_bic, "against": against,
            "variance_ratio_by_band": (np.diag(cov_m) / np.diag(ref)).tolist()}


def _edge_distance(material: np.ndarray) -> np.ndarray:
    edge = np.zeros(material.shape, bool)
    edge[1:] |= material[1:] != material[:-1]
    edge[:-1] |= material[1:] != material[:-1]
    edge[:, 1:] |= material[:, 1:] != material[:, :-1]
    edge[:, :-1] |= material[:, 1:] != material[:, :-1]
    return ndimage.distance_transform_edt(~edge) if edge.any() else np.full(material.shape, np.inf)


def _diagnostics(resid: np.ndarray, w: np.ndarray, prob: _Problem, ctx: Context, valid: np.ndarray) -> dict:
    """chi2/dof of one residual by band, line, sample, shutter state, material, edge distance and range."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Mean of empty slice", RuntimeWarning)  # lines left out: NaN rows
        return _diagnostics_of(resid, w, prob, ctx, valid)


def _diagnostics_of(resid, w, prob, ctx, valid) -> dict:
    closed = ctx.shutter_closed
    sums = _residual_sums(resid, w, np.diag(prob.cov_resid), closed, valid)
    pix = sums.pixel_chi2
    open_ = ~closed

    def mean(total, n):
        return total / n if n else float("nan")

    with np.errstate(invalid="ignore", divide="ignore"):
        out = {"chi2_dof_by_band": sums.band_chi2[0] / sums.pixels[0],
               "chi2_dof_by_line": np.nanmean(pix, axis=1),
               "chi2_dof_by_sample": np.nanmean(pix[open_], axis=0),
               "chi2_dof_open": mean(sums.chi2[0], sums.pixels[0]) if open_.any() else None,
               "chi2_dof_closed": mean(sums.chi2[1], sums.pixels[1]) if closed.any() else None,
               "mean_residual_open_counts": sums.residual[0] / sums.pixels[0],
               "mean_residual_closed_counts": sums.residual[1] / sums.pixels[1] if closed.any() else None}
    sl = ctx.open_lines
    if ctx.material is not None:
        mats = {}
        for i in np.unique(ctx.material[sl]):
            m = (ctx.material[sl] == i) & valid[sl]
            if i >= 0 and m.any():
                mats[ctx.material_name(i)] = float(pix[sl][m].mean())
        out["chi2_dof_by_material"] = mats
        dist = _edge_distance(ctx.material[sl])
        bins = {"0-1px": dist <= 1, "1-2px": (dist > 1) & (dist <= 2), "2-4px": (dist > 2) & (dist <= 4),
                ">4px": dist > 4}
        out["chi2_dof_by_edge_distance"] = {k: float(pix[sl][b & valid[sl]].mean()) if (b & valid[sl]).any()
                                            else None for k, b in bins.items()}
    if ctx.range_m is not None:
        r = np.asarray(ctx.range_m, float)[sl]
        edges = np.nanpercentile(r, [0, 25, 50, 75, 100])
        out["chi2_dof_by_range"] = {f"{edges[i]:.1f}-{edges[i + 1]:.1f}m":
                                    float(pix[sl][(r >= edges[i]) & (r <= edges[i + 1]) & valid[sl]].mean())
                                    for i in range(4)}
    return out


@dataclass(frozen=True)
class _ResidualSums:
    """A residual's sums over its valid pixels, (open, closed) lines each: whitened squares (``chi2``), squares
    over each band's variance (``band_chi2``, per band), the residual per band, and the pixels counted; and
    each pixel's mean whitened square over the bands (``pixel_chi2``, NaN where not valid)."""

    chi2: tuple
    band_chi2: tuple
    residual: tuple
    pixels: tuple
    pixel_chi2: np.ndarray


def _residual_sums(resid, w, var, closed, valid, block_lines: int = BLOCK_LINES) -> _ResidualSums:
    """The sums a block of lines at a time, in float64 (at the full panorama each cube of the whole scan is
    0.3-0.7 GB, and the diagnostics once made eight)."""
    lines, samples, bands = w.shape
    pix = np.full((lines, samples), np.nan)
    chi2, band, res, n = np.zeros(2), np.zeros((2, bands)), np.zeros((2, bands)), np.zeros(2, int)
    for blk in line_blocks(lines, block_lines):
        e = np.asarray(w[blk], float) ** 2
        pix[blk] = np.where(valid[blk], e.mean(axis=2), np.nan)
        for k, state in enumerate((False, True)):
            use = valid[blk] & (closed[blk] == state)[:, None]
            if use.any():
                r = np.asarray(resid[blk][use], float)
                chi2[k] += e[use].sum()
                band[k] += (r * r / var).sum(axis=0)
                res[k] += r.sum(axis=0)
                n[k] += int(use.sum())
    return _ResidualSums(tuple(chi2 / bands), tuple(band), tuple(res), tuple(n), pix)


def _rms(resid, ctx, valid, gain=None) -> dict:
    """RMS of the residual over the open valid pixels, overall and by band (counts, or radiance with ``gain``)."""
    closed = ctx.shutter_closed
    # calibrated radiance: each cube's bias is its dark lines' mean, so the residual's is subtracted
    offset = resid[closed].mean(axis=(0, 1)) if gain is not None else 0.0
    scale = gain if gain is not None else 1.0
    squares, n = np.zeros(resid.shape[2]), 0
    for b in line_blocks(len(resid)):  # a block of lines at a time: no copy of the scan
        use = valid[b] & ~closed[b, None]
        x = scale * (np.asarray(resid[b][use], float) - offset)
        squares += (x * x).sum(axis=0)
        n += len(x)
    return {"rms": float(np.sqrt(squares.sum() / (n * resid.shape[2]))), "rms_by_band": np.sqrt(squares / n)}


def _spectral_shape(spectrum: np.ndarray, wavelength: np.ndarray) -> str:
    x = np.asarray(wavelength, float)
    x = (x - x.mean()) / (np.ptp(x) or 1.0)
    total = float(((spectrum - spectrum.mean()) ** 2).sum())
    if total == 0 or len(x) < 4:
        return "flat"
    fit = np.polyval(np.polyfit(x, spectrum, 2), x)
    smooth = 1.0 - float(((spectrum - fit) ** 2).sum()) / total
    if smooth > 0.8:
        return "smooth in wavelength"
    sign_changes = int((np.diff(np.sign(spectrum - fit)) != 0).sum())
    return f"structured band to band ({sign_changes} sign changes about a smooth trend, {smooth:.0%} smooth)"


def _where(profile: np.ndarray, offset: int = 0) -> str:
    p = np.nan_to_num(np.asarray(profile, float) - 1.0, nan=0.0)
    if p.max() <= 0:
        return "nowhere in particular"
    idx = np.flatnonzero(p >= 0.5 * p.max())
    return f"{idx.min() + offset}-{idx.max() + offset}"


def _unexplained(w_after, resid_after, chi2, ctx, valid, diag_after, bias_cov_white=None) -> dict:
    """``bias_cov_white``: ``(bands, bands)`` whitened covariance of the model's bias error, common to every
    pixel (so the mean residual spectrum does not average it away)."""
    closed = ctx.shutter_closed
    bands = w_after.shape[2]
    open_valid = valid & ~closed[:, None]
    n = int(valid.sum()) * bands
    tol = max(0.02, 5.0 * math.sqrt(2.0 / n))
    wo = w_after[open_valid]
    mean_w = wo.mean(axis=0)
    # Neighbouring residuals are correlated (the model's sampling error spreads over its PSF): their mean
    # varies as that of n / A independent ones, A the correlation area.
    tl, ts = _corr_area(np.where(open_valid[:, :, None], w_after, 0.0))
    var = max(1.0, tl * ts) * np.eye(bands) / max(len(wo), 1) + (0.0 if bias_cov_white is None else bias_cov_white)
    z2 = float(mean_w @ np.linalg.solve(var, mean_w))
    z2_limit = stats.chi2.isf(1e-6, bands) * max(1.0, chi2)
    flag = chi2 > 1.0 + tol or z2 > z2_limit
    if not flag:
        return {"flag": False, "description": f"chi2/dof {chi2:.3f} is within noise of 1; no mean residual "
                                              f"spectrum beyond noise in the open lines"}
    spectrum = resid_after[open_valid].mean(axis=0)
    by_band = np.asarray(diag_after["chi2_dof_by_band"], float)
    top = np.argsort(-np.nan_to_num(by_band))[:3]
    parts = [f"chi2/dof {chi2:.3f} after the chosen effects (open lines {diag_after['chi2_dof_open']:.3f}, "
             f"dark lines {diag_after['chi2_dof_closed']:.3f})" if diag_after["chi2_dof_closed"] is not None
             else f"chi2/dof {chi2:.3f} after the chosen effects"]
    parts.append(f"excess largest in lines {_where(diag_after['chi2_dof_by_line'])}, "
                 f"samples {_where(diag_after['chi2_dof_by_sample'])}, bands at "
                 + ", ".join(f"{ctx.wavelength_nm[i]:.0f} nm" for i in top))
    mats = diag_after.get("chi2_dof_by_material")
    if mats:
        worst = max(mats, key=mats.get)
        parts.append(f"material with the most excess: {worst} (chi2/dof {mats[worst]:.2f})")
    if z2 > z2_limit:
        parts.append(f"mean residual spectrum over the open lines {np.round(spectrum, 2).tolist()} counts, "
                     + _spectral_shape(spectrum, ctx.wavelength_nm))
    else:
        parts.append("no significant mean spectrum: the misfit changes sign across the scene")
    return {"flag": True, "description": "; ".join(parts), "mean_spectrum_counts": spectrum.tolist(),
            "chi2_dof": chi2}
