"""Localised misfits: the missing objects (occluding, shaded or added) found as blobs of the whitened residual, with
their fill."""

from __future__ import annotations


import math

import numpy as np
from scipy import ndimage, stats

from sim.effects import Context, line_blocks
from validation.attribution.fit import _Problem


def _blobs(prob: _Problem, model: np.ndarray, w: np.ndarray, ctx: Context, valid: np.ndarray, phi: float,
           bic_threshold: float, pfa: float = 0.01, min_contrast: float = 0.0, min_area_px: float = 0.0,
           min_sigma: float = 0.0) -> list[dict]:
    """Compact groups of pixels whose whitened residual vectors stand out of the noise (open lines only).
    ``w``: the whitened residual of ``model`` (``prob.white_residual``; its open lines are overwritten).

    Each group is explained either as an object *occluding* the scene (one
    counts spectrum replacing the model's) or as light *added* to it (one
    residual spectrum on top), whichever fits better; its pixels are those
    that fit better with the object than without (three reassignments).
    """
    m = prob.m
    sl = ctx.open_lines
    bands = w.shape[2]
    n_pix = int(valid[sl].sum())
    if n_pix == 0:
        return []
    q = _local_chi2(w[sl], valid[sl], phi)
    hi = q > stats.chi2.isf(pfa / n_pix, bands)
    lo = q > stats.chi2.isf(0.05, bands)
    labels, _ = ndimage.label(lo, structure=np.ones((3, 3)))
    keep = np.unique(labels[hi & (labels > 0)])
    n_all = int(valid.sum()) * bands
    per_pixel = math.log(n_all)  # one coverage parameter per pixel
    typical = _typical_signal(prob, model, sl)
    # Without the synthetic's noise, covering a pixel drops part of that noise: its expected whitened share.
    dropped = 0.0 if prob.exact else float(np.trace(prob.wt.T @ prob.cov_synth @ prob.wt))
    closed = ctx.shutter_closed
    boxes = ndimage.find_objects(labels)
    out = []
    for lab in keep:
        # The component's box, 2 pixels wider (its region's dilation), in the scan's lines: each blob's work
        # is the size of the blob, not of the scan.
        box = boxes[lab - 1]
        win = (slice(max(box[0].start + sl.start - 2, sl.start), min(box[0].stop + sl.start + 2, sl.stop)),
               slice(max(box[1].start - 2, 0), min(box[1].stop + 2, valid.shape[1])))
        comp_w = (labels[win[0].start - sl.start:win[0].stop - sl.start, win[1]] == lab) & valid[win]
        if not comp_w.any() or comp_w.sum() > 0.1 * n_pix:
            continue
        region_w = ndimage.binary_dilation(comp_w, iterations=2) & valid[win] & ~closed[win[0], None]
        where = (win, region_w)
        signal = _signal(prob, model, win)
        r = (m[win] - model[win])[region_w]
        noise_r = model[win][region_w] - signal[region_w]
        wr = prob.white(r, where)
        best = None
        for kind in ("occluding", "added", "shaded"):
            fit = _blob_cover(kind, prob, comp_w[region_w], where, wr, r, m[win][region_w] - noise_r,
                              signal[region_w], prob.bias[win][region_w], per_pixel, dropped)
            if fit is not None and (best is None or fit[0] > best[0]):
                best = fit
        if best is None:
            continue
        delta_ssr, kind, spec, cover, d, bright = best
        n_px_params = (2 if kind == "shaded" else 1) * int((cover > 0).sum())
        delta_bic = delta_ssr / phi - (bands + 3) * math.log(n_all) - per_pixel * n_px_params
        if delta_bic <= bic_threshold or float(cover.sum()) < min_area_px:
            continue
        sigma = math.sqrt(max(delta_ssr, 0.0) / phi / (float(cover.sum()) * bands))
        # Practical relevance: an object differs from the scene it stands in by a visible fraction of it.
        above = np.abs(signal[region_w] - prob.bias[win][region_w])[cover > 0]
        # Against the scene's typical signal where the local one is faint (shadows, far forest): there a
        # few counts of sampling difference would otherwise look like a contrasting object.
        contrast = float(np.abs(d[cover > 0]).mean() / max(above.mean(), typical, 1e-9))
        if contrast < min_contrast or sigma < min_sigma:
            continue
        region = np.zeros(valid.shape, bool)
        region[win] = region_w
        member = np.zeros(valid.shape, bool)
        member[region] = cover > 0
        ls, ss = np.nonzero(member)
        wt = cover[cover > 0]
        out.append({"mask": member, "region": region, "cover": cover, "bright": bright, "kind": kind,
                    "delta_bic": delta_bic,
                    "contrast": contrast, "sigma": sigma,
                    "line": float((ls * wt).sum() / wt.sum()), "sample": float((ss * wt).sum() / wt.sum()),
                    "area_px": float(wt.sum()),
                    "lines": [int(ls.min()), int(ls.max())], "samples": [int(ss.min()), int(ss.max())]})
    return out


def _local_chi2(w_open: np.ndarray, valid_open: np.ndarray, phi: float) -> np.ndarray:
    """Each open pixel's chi2 of its 3 x 3 neighbourhood's mean whitened residual (unused pixels as 0), over
    ``phi``. ``w_open`` is overwritten."""
    w_open[~valid_open] = 0.0
    local = ndimage.uniform_filter(w_open, size=(3, 3, 1), mode="constant")
    local *= 3.0  # unit variance per component
    np.square(local, out=local)
    return local.sum(axis=2, dtype=float) / phi


def _signal(prob: _Problem, model: np.ndarray, window) -> np.ndarray:
    """The model's counts without the synthetic's noise, on a window of the scan."""
    return model[window] - prob.noise[window] if prob.exact else model[window]


def _typical_signal(prob: _Problem, model: np.ndarray, lines: slice) -> float:
    """The median over the open lines of the model's signal above the bias [counts], built a block of lines at
    a time into one float64 array (not four of the scan's size)."""
    a = np.empty((lines.stop - lines.start,) + model.shape[1:])
    for b in line_blocks(len(a)):
        win = slice(lines.start + b.start, lines.start + b.stop)
        np.abs(_signal(prob, model, win) - prob.bias[win], out=a[b])
    return float(np.median(a, overwrite_input=True))


def _blob_cover(kind, prob: _Problem, start, region, wr, r, clean, signal, bias, per_pixel: float, dropped: float):
    """One way of explaining a blob's residual ``r`` (its region's pixels): ``(delta_ssr, kind, spectrum, cover,
    per-pixel difference, brightness)`` or None. ``clean``: the measured counts less the model's noise.

    * ``occluding``: an object of one counts spectrum ``o`` covers a share ``c`` of each pixel,
      ``pixel = (1 - c) model + c o``;
    * ``added``: light of one spectrum ``a`` on top, ``pixel = model + c a``;
    * ``shaded``: an occluding object whose own light varies from pixel to pixel (its lit and shaded faces,
      its blurred edge): ``pixel = bias + (1 - c) S + b o'``, ``S`` the model's signal above the bias, two
      numbers a pixel (``c``, ``b``) and one spectrum ``o'``; it pays for both.

    Each pixel keeps its share only while it fits better with the object than without (four reassignments)."""
    cover = start.astype(float)
    bright = cover.copy() if kind == "shaded" else None
    gain_px = spec = d = None
    for _ in range(4):
        c2 = float((cover * cover).sum())
        if c2 == 0:
            return None
        if kind == "shaded":
            b2 = float((bright * bright).sum())
            if b2 == 0:
                return None
            above = signal - bias
            spec = (bright[:, None] * (r + cover[:, None] * above)).sum(axis=0) / b2
            cover, bright, gain_px = _shaded_shares(prob, region, wr, above, spec, per_pixel, dropped)
            d = (bright[:, None] * spec - cover[:, None] * above) / np.maximum(cover, 0.05)[:, None]
            continue
        if kind == "occluding":
            spec = (cover[:, None] * (clean - (1 - cover[:, None]) * signal)).sum(axis=0) / c2
            d = spec - signal
        else:
            spec = (cover[:, None] * r).sum(axis=0) / c2
            d = np.broadcast_to(spec, r.shape)
        wd = prob.white(d, region)
        dd = (wd * wd).sum(axis=1)
        cover = np.clip((wd * wr).sum(axis=1) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
        gain_px = 2 * cover * (wd * wr).sum(axis=1) - cover ** 2 * dd
        if kind == "occluding":
            gain_px -= (1 - (1 - cover) ** 2) * dropped
        cover = np.where(gain_px > per_pixel, cover, 0.0)
    if not cover.any():
        return None
    return float(gain_px[cover > 0].sum()), kind, spec, cover, d, bright


def _shaded_shares(prob: _Problem, region, wr, above, spec, per_pixel: float, dropped: float):
    """Per pixel, the least-squares ``(c, b)`` of ``r = -c S + b o'`` (whitened; ``c`` in [0, 1], ``b >= 0``),
    zero where the two numbers do not earn their ``2 per_pixel``. Returns ``(c, b, gain_px)``."""
    w1 = prob.white(-above, region)
    w2 = prob.white(np.broadcast_to(spec, above.shape), region)
    a11, a12, a22 = (w1 * w1).sum(axis=1), (w1 * w2).sum(axis=1), (w2 * w2).sum(axis=1)
    g1, g2 = (w1 * wr).sum(axis=1), (w2 * wr).sum(axis=1)
    det = a11 * a22 - a12 ** 2
    ok = det > 1e-12 * np.maximum(a11 * a22, 1e-300)
    c = np.clip(np.where(ok, (a22 * g1 - a12 * g2) / np.where(ok, det, 1.0), 0.0), 0.0, 1.0)
    b = np.clip((g2 - a12 * c) / np.where(a22 > 0, a22, 1.0), 0.0, None)
    gain = 2 * (c * g1 + b * g2) - (c * c * a11 + 2 * c * b * a12 + b * b * a22) - (1 - (1 - c) ** 2) * dropped
    keep = gain > 2 * per_pixel
    return np.where(keep, c, 0.0), np.where(keep, b, 0.0), gain


def _blob_fill(blob: dict, m: np.ndarray, model: np.ndarray, noise: np.ndarray | None, ctx: Context) -> dict:
    """The blob's spectrum and its patch on the model (``values``: the counts added at each of its region's
    pixels), on these cubes' bands (the coverage found stays). ``noise``: the model's noise (None: none)."""
    region, cover = blob["region"], blob["cover"]
    c = cover[:, None]
    c2 = float((cover * cover).sum())
    ls = np.nonzero(blob["mask"])[0]
    bias = ctx.bias_cube(m.shape[0])[ls, 0].mean(axis=0) if ctx.bias.ndim == 2 else ctx.bias
    model_r = np.asarray(model[region], float)
    signal_r = model_r - noise[region] if noise is not None else model_r
    m_r = np.asarray(m[region], float)
    if blob["kind"] == "shaded":  # pixel = bias + (1 - c) S + b o'
        b = blob["bright"][:, None]
        above = signal_r - np.broadcast_to(ctx.bias_cube(m.shape[0]), m.shape)[region]
        own = (b * (m_r - model_r + c * above)).sum(axis=0) / float((b * b).sum())
        level = float(blob["bright"].sum() / max(cover.sum(), 1e-12))  # the object's light per unit of cover
        return {"values": b * own - c * above, "counts": bias + level * own, "spectrum": ctx.gain * level * own}
    if blob["kind"] == "occluding":  # pixel = (1 - c) model + c o
        spec = (c * (m_r - (model_r - signal_r) - (1 - c) * signal_r)).sum(axis=0) / c2
        d = spec - signal_r
    else:  # pixel = model + c a
        spec = (c * (m_r - model_r)).sum(axis=0) / c2
        d = np.broadcast_to(spec, (int(region.sum()), m.shape[2]))
    spectrum = ctx.gain * (spec - bias) if blob["kind"] == "occluding" else ctx.gain * spec
    return {"values": c * d, "counts": spec, "spectrum": spectrum}
