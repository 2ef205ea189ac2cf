"""The validation of one measured/synthetic pair: every metric of thesis ch. 4 and its figures.

:func:`validate_pair` is the single entry point the controller calls; it
returns the metrics (JSON-serialisable) and the figures (PNG bytes), and
:func:`render_report` turns them into the HTML page.  Nothing here reads or
writes files.
"""

from __future__ import annotations

import gc

from dataclasses import dataclass

import numpy as np

from . import glcm as _glcm
from . import gml as _gml
from . import histograms as _hist
from . import rank as _rank
from . import report as _report
from . import rx as _rx
from . import spectra as _spectra
from .report import render_report  # noqa: F401  (re-exported entry point)
from validation.jsonable import jsonable

__all__ = ["validate_pair", "render_report", "settings_for"]


def settings_for(quick: bool) -> dict:
    """Window sizes and limits; the full ones are the thesis's (§4.4, §4.5)."""
    if quick:
        return {"glcm_window": 11, "glcm_levels": 32, "rx_window": 15, "rx_target": 3,
                "gml_threshold": 0.01, "max_rois": 16, "max_classes": 6, "min_roi_pixels": 6,
                "train_per_class": 1500, "rx_quantile": 0.999, "max_detections": 40}
    return {"glcm_window": 31, "glcm_levels": 64, "rx_window": 45, "rx_target": 5,
            "gml_threshold": 0.01, "max_rois": 16, "max_classes": 6, "min_roi_pixels": 20,
            "train_per_class": 5000, "rx_quantile": 0.999, "max_detections": 100}


# The GLCM features and pixel shifts (§4.4); their order is the order of the texture bands and of the ROI means.
_FEATURES = ("homogeneity", "contrast", "entropy")
_SHIFTS = {"x": (1, 0), "y": (0, 1)}


def _nearest(wl, good, target):
    return int(good[np.argmin(np.abs(wl[good] - target))])


def _match_detections(a, b, radius):
    """How many detections of ``a`` have one of ``b`` within ``radius`` pixels."""
    if not a or not b:
        return 0
    pa = np.array([[d["row"], d["col"]] for d in a], float)
    pb = np.array([[d["row"], d["col"]] for d in b], float)
    d2 = ((pa[:, None, :] - pb[None, :, :]) ** 2).sum(-1)
    return int(np.sum(d2.min(axis=1) <= radius * radius))


@dataclass(frozen=True)
class _Pair:
    """The checked inputs every metric family reads; ``mg``/``sg`` are the good bands, contiguous for the kernels."""

    meas: np.ndarray
    syn: np.ndarray
    mg: np.ndarray
    sg: np.ndarray
    wl: np.ndarray
    good: np.ndarray
    good_mask: np.ndarray
    mat: np.ndarray
    names: dict[int, str]
    cfg: dict
    rng: np.random.Generator
    step: int
    shape: tuple[int, int, int]

    @property
    def bands(self) -> int:
        """The number of good bands (the dimension of every covariance)."""
        return int(self.good.size)


def validate_pair(measured, synthetic, wavelength_nm, bbl, material, material_names, *,
                  quick: bool = False, seed: int = 0):
    """Compare a measured and a synthetic radiance cube with the thesis's metrics.

    Parameters
    ----------
    measured, synthetic : float arrays (rows, cols, bands) [W m-2 sr-1 um-1]
    wavelength_nm : (bands,)
    bbl : (bands,) bool, good-band mask
    material : int (rows, cols), truth material id per pixel (-1 none / sky)
    material_names : {id: name}
    quick : bool
        Smaller windows (GLCM 11, RX 15/3) for fast runs on small cubes.
    seed : int
        Seeds the choice of training pixels.

    Returns
    -------
    (metrics, figures): a JSON-serialisable dict and {name: PNG bytes}.
    """
    metrics, figures = _validate(measured, synthetic, wavelength_nm, bbl, material, material_names, quick, seed)
    # matplotlib's mathtext parser (pyparsing) keeps the exceptions it raised, whose tracebacks hold the
    # metrics' frames and so the pair's float64 cubes: at the full panorama 2.3 GB stayed resident after this
    # returned, until the collector happened to run.
    gc.collect()
    return metrics, figures


def _validate(measured, synthetic, wavelength_nm, bbl, material, material_names, quick, seed):
    pair = _pair(measured, synthetic, wavelength_nm, bbl, material, material_names, quick, seed)
    figures: dict[str, bytes] = {}
    metrics: dict = {"input": _input_summary(pair), "settings": dict(pair.cfg, quick=bool(quick), seed=int(seed))}
    _images(pair, figures)
    metrics["spectra"], masks, roi_ids = _roi_spectra(pair, figures)
    metrics["rank"] = _rank_order(pair, metrics["spectra"], roi_ids, figures)
    classes, train, truth = _training(pair, masks, roi_ids)
    metrics["gml"] = _classification(pair, classes, train, truth, figures)
    tex, metrics["glcm"] = _texture(pair, classes, masks, figures)
    if len(classes) >= 2:
        spectral = metrics["gml"]["agreement"]["synthetic-trained: measured vs synthetic"] if metrics["gml"] else None
        metrics["glcm"]["gml_augmented"] = _texture_classification(pair, tex, classes, train, truth, spectral,
                                                                   figures)
    metrics["rx"] = _rx_metrics(pair, figures)
    metrics["summary"] = _summary(metrics)
    return jsonable(metrics), figures


def _pair(measured, synthetic, wavelength_nm, bbl, material, material_names, quick, seed) -> _Pair:
    # float32 cubes are held so (0.7 GB less for the full panorama's two); the metrics read float64 copies of
    # the good bands (mg, sg) and of the texture's band.
    meas, syn = (c if c.dtype == np.float32 else c.astype(np.float64) for c in map(np.asarray, (measured, synthetic)))
    if meas.shape != syn.shape or meas.ndim != 3:
        raise ValueError("measured and synthetic must be cubes (rows, cols, bands) of one shape")
    R, C, B = meas.shape
    wl = np.asarray(wavelength_nm, dtype=np.float64).ravel()
    good_mask = np.asarray(bbl, bool).ravel() if bbl is not None else np.ones(B, bool)
    if wl.shape != (B,) or good_mask.shape != (B,):
        raise ValueError("wavelength_nm and bbl need one entry per band")
    mat = np.asarray(material).astype(np.int64)
    if mat.shape != (R, C):
        raise ValueError("material must be (rows, cols)")
    names = {int(k): str(v) for k, v in (material_names or {}).items()}
    good = np.flatnonzero(good_mask)
    if good.size == 0:
        raise ValueError("no good bands")
    return _Pair(meas=meas, syn=syn, mg=np.ascontiguousarray(meas[..., good], dtype=np.float64),
                 sg=np.ascontiguousarray(syn[..., good], dtype=np.float64), wl=wl, good=good,
                 good_mask=good_mask, mat=mat,
                 names=names, cfg=settings_for(quick), rng=np.random.default_rng(seed),
                 step=_report.display_stride((R, C)), shape=(R, C, B))


def _input_summary(pair: _Pair) -> dict:
    R, C, B = pair.shape
    wl_good = pair.wl[pair.good]
    return {"rows": R, "cols": C, "bands": B, "good_bands": pair.bands,
            "wavelength_min_nm": float(wl_good.min()), "wavelength_max_nm": float(wl_good.max()),
            "finite_fraction": {"measured": float(np.isfinite(pair.meas).mean()),
                                "synthetic": float(np.isfinite(pair.syn).mean())}}


def _images(pair: _Pair, figures: dict) -> None:
    rgb = [_nearest(pair.wl, pair.good, t) for t in (640.0, 550.0, 460.0)]
    nir = _nearest(pair.wl, pair.good, 860.0)
    figures["images"] = _report.fig_images(pair.meas, pair.syn, rgb, nir, pair.wl, pair.step)


def _roi_spectra(pair: _Pair, figures: dict) -> tuple[dict, dict, list]:
    """ROI spectra (Figs. 4.3-4.6); also the ROI masks and ids (largest material first) the later families use."""
    mat, cfg = pair.mat, pair.cfg
    ids, counts = np.unique(mat[mat >= 0], return_counts=True)
    order = np.argsort(-counts)
    masks = _spectra.roi_masks(mat, [int(ids[k]) for k in order], erode=1, min_pixels=cfg["min_roi_pixels"])
    roi_ids = list(masks.keys())[: cfg["max_rois"]]
    roi_lab = np.full(mat.shape, -1, np.int64)
    for i in roi_ids:
        roi_lab[masks[i]] = i
    sp = _spectra.compare_roi_spectra(pair.meas, pair.syn, roi_lab, roi_ids, pair.good_mask, pair.names)
    if sp["rois"]:
        figures["spectra"] = _report.fig_spectra(sp["rois"], pair.wl, pair.good_mask)
    return sp, masks, roi_ids


def _rank_order(pair: _Pair, sp: dict, roi_ids: list, figures: dict) -> list:
    """Rank-order correlation of the ROI mean spectra (Eq. 2.10, Figs. 4.7-4.12); a ranking needs two ROIs."""
    rank_bands = _rank.pick_bands(pair.wl, pair.good_mask, count=3)
    if len(roi_ids) < 2:
        return []
    mm = np.array([r["measured"] for r in sp["rois"]])
    ss = np.array([r["synthetic"] for r in sp["rois"]])
    rank = _rank.rank_order_correlation(mm, ss, [r["name"] for r in sp["rois"]], rank_bands, pair.wl)
    figures["rank"] = _report.fig_rank(rank)
    return rank


def _training(pair: _Pair, masks: dict, roi_ids: list) -> tuple[list, np.ndarray, np.ndarray]:
    """The GML classes, their training pixels (drawn from ``pair.rng``) and the truth map restricted to them."""
    cfg = pair.cfg
    # A class needs twice as many pixels as bands for a stable covariance; with fewer than two such, take the
    # largest ROIs anyway so there is still something to compare.
    classes = [i for i in roi_ids if masks[i].sum() >= max(2 * pair.bands, cfg["min_roi_pixels"])][: cfg["max_classes"]]
    if len(classes) < 2:
        classes = roi_ids[: cfg["max_classes"]]
    train = np.full(pair.mat.shape, -1, np.int64)
    for i in classes:
        rr, cc = np.nonzero(masks[i])
        take = pair.rng.permutation(rr.size)[: cfg["train_per_class"]]
        train[rr[take], cc[take]] = i
    truth = np.where(np.isin(pair.mat, classes), pair.mat, -1)
    return classes, train, truth


def _accuracy(labels, truth):
    in_truth = truth >= 0
    return float(np.mean(labels[in_truth] == truth[in_truth])) if in_truth.any() else None


def _classification(pair: _Pair, classes, train, truth, figures: dict) -> dict:
    """GML (§4.3): synthetic- and measured-trained models, each image classified, compared with each other and truth."""
    if len(classes) < 1:
        return {}
    p, names, Bg = pair.cfg["gml_threshold"], pair.names, pair.bands
    mod_s = _gml.gml_train(pair.sg, train, classes, names=names)
    mod_m = _gml.gml_train(pair.mg, train, classes, names=names)
    maps = {"syn_on_meas": _gml.gml_classify(mod_s, pair.mg, p),
            "syn_on_syn": _gml.gml_classify(mod_s, pair.sg, p),
            "meas_on_meas": _gml.gml_classify(mod_m, pair.mg, p)}
    gml_m = {
        "classes": [{"id": i, "name": names.get(i, str(i))} for i in classes],
        "threshold": p, "bands": Bg, "chi2_limit": _gml.rejection_threshold(p, Bg),
        "covariance": {"trained_on_synthetic": mod_s.report, "trained_on_measured": mod_m.report},
        "agreement": {
            "synthetic-trained: measured vs synthetic": _gml.confusion(maps["syn_on_meas"], maps["syn_on_syn"]),
            "measured image: synthetic- vs measured-trained": _gml.confusion(maps["syn_on_meas"],
                                                                             maps["meas_on_meas"]),
        },
        "accuracy_vs_truth": {k: {"accuracy": _accuracy(v, truth),
                                  "unclassified": float(np.mean(v == _gml.UNCLASSIFIED))} for k, v in maps.items()},
        "fractions": {k: _gml.class_fractions(v, classes) for k, v in maps.items()},
    }
    figures["gml"] = _report.fig_class_maps(
        [truth, maps["syn_on_meas"], maps["syn_on_syn"], maps["meas_on_meas"]],
        ["truth classes", "measured, synthetic-trained", "synthetic, synthetic-trained",
         "measured, measured-trained"], classes, names, pair.step)
    return gml_m


def _texture(pair: _Pair, classes, masks: dict, figures: dict) -> tuple[dict, dict]:
    """GLCM texture (§4.4) of one green band; returns the feature planes and the metrics."""
    cfg = pair.cfg
    gb = _nearest(pair.wl, pair.good, 555.0)
    meas, syn = (np.asarray(c[..., gb], np.float64) for c in (pair.meas, pair.syn))  # (rows, cols) each
    # One grey scale for both images, so equal textures quantise to equal levels.
    both = np.concatenate([meas[np.isfinite(meas)], syn[np.isfinite(syn)]])
    vmin, vmax = (np.percentile(both, [0.5, 99.5]) if both.size else (0.0, 1.0))
    W, LV = cfg["glcm_window"], cfg["glcm_levels"]
    tex: dict = {"measured": {}, "synthetic": {}}
    for who, cube in (("measured", meas), ("synthetic", syn)):
        for sk, (dx, dy) in _SHIFTS.items():
            tex[who][sk] = _glcm.texture(cube, window=W, dx=dx, dy=dy, levels=LV,
                                         vmin=vmin, vmax=vmax, features=_FEATURES)
    keys = [f"{f}_{sk}" for sk in _SHIFTS for f in _FEATURES]
    roi_means = {"keys": keys, "rois": [_texture_means(pair, tex, i, masks[i]) for i in classes]}
    glcm_m = {"band": int(gb), "wavelength_nm": float(pair.wl[gb]), "window": W, "levels": LV,
              "grey_scale": [float(vmin), float(vmax)], "shifts": {k: list(v) for k, v in _SHIFTS.items()},
              "roi_means": roi_means}
    if roi_means["rois"]:
        mm = np.array([r["measured"] for r in roi_means["rois"]])
        ss = np.array([r["synthetic"] for r in roi_means["rois"]])
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = np.abs(ss - mm) / np.abs(mm)
        glcm_m["mean_relative_difference"] = {k: float(np.nanmean(rel[:, j])) for j, k in enumerate(keys)}
        figures["glcm_means"] = _report.fig_glcm_means(roi_means)
    figures["glcm"] = _report.fig_glcm(tex, pair.step)
    return tex, glcm_m


def _texture_means(pair: _Pair, tex: dict, i: int, mask) -> dict:
    row: dict = {"id": i, "name": pair.names.get(i, str(i)), "measured": [], "synthetic": []}
    for sk in _SHIFTS:
        for f in _FEATURES:
            row["measured"].append(float(np.nanmean(tex["measured"][sk][f][mask])))
            row["synthetic"].append(float(np.nanmean(tex["synthetic"][sk][f][mask])))
    return row


def _augment(cube, planes: dict) -> np.ndarray:
    """The good-band cube with the texture planes appended as bands (one image's ``tex[who]``)."""
    T = np.stack([planes[sk][f] for sk in _SHIFTS for f in _FEATURES], axis=-1)
    # A window with no pixel pair has NaN texture, which GML would leave unclassified; the median keeps it in.
    med = np.nanmedian(T.reshape(-1, T.shape[-1]), axis=0)
    T = np.where(np.isfinite(T), T, med)
    return np.concatenate([cube, T], axis=-1)


def _texture_classification(pair: _Pair, tex: dict, classes, train, truth, spectral, figures: dict) -> dict:
    """GML on spectra plus texture bands, synthetic-trained; ``spectral`` is the spectral-only agreement beside it."""
    am, asy = _augment(pair.mg, tex["measured"]), _augment(pair.sg, tex["synthetic"])
    mod_a = _gml.gml_train(asy, train, classes, names=pair.names)
    a_meas = _gml.gml_classify(mod_a, am, None)
    a_syn = _gml.gml_classify(mod_a, asy, None)
    figures["glcm_gml"] = _report.fig_class_maps(
        [a_meas, a_syn], ["measured + texture, synthetic-trained", "synthetic + texture, synthetic-trained"],
        classes, pair.names, pair.step)
    return {
        "texture_bands": [f"{f}_{sk}" for sk in _SHIFTS for f in _FEATURES],
        "agreement": {"synthetic-trained: measured vs synthetic": _gml.confusion(a_meas, a_syn),
                      "spectral only, same comparison": spectral},
        "accuracy_vs_truth": {"syn_on_meas": _accuracy(a_meas, truth), "syn_on_syn": _accuracy(a_syn, truth)},
        "covariance": mod_a.report,
    }


def _rx_metrics(pair: _Pair, figures: dict) -> dict:
    """RX (§4.5): the local anomaly detector, the two-step matched filter and the anomaly histograms."""
    R, C, _ = pair.shape
    Wn, St, Bg = pair.cfg["rx_window"], pair.cfg["rx_target"], pair.bands
    rx_m: dict = {"window": Wn, "target": St, "bands": Bg, "mode": "thesis (Eq. 2.22)"}
    n_win = min(Wn, R) * min(Wn, C)
    # The window's covariance cannot be inverted unless it holds more pixels than there are bands.
    if n_win <= Bg + 1:
        rx_m["skipped"] = "image smaller than the RX window needs for this many bands"
        return rx_m
    an_m, an_s, rx_m["anomaly"] = _rx_anomaly(pair, n_win)
    mf_m, mf_s, rx_m["matched"] = _rx_two_step(pair, an_m)
    h = _hist.rx_histograms(an_m.image, an_s.image, bands=Bg, n=n_win, n_target=St * St, null_mode="thesis")
    rx_m["histogram"] = h
    an, mf = rx_m["anomaly"], rx_m["matched"]
    figures["rx"] = _report.fig_rx(
        [an_m.image, an_s.image, mf_m.image, mf_s.image],
        ["anomaly, measured", "anomaly, synthetic", "matched (two-step), measured",
         "matched (two-step), synthetic"],
        [an["measured"]["detections"], an["synthetic"]["detections"],
         mf["measured"]["detections"], mf["synthetic"]["detections"]],
        an["threshold"], pair.step, 4.5)
    figures["rx_hist"] = _report.fig_rx_hist(h)
    return rx_m


def _quantile_threshold(image, q: float) -> float:
    finite = image[np.isfinite(image)]
    return float(np.quantile(finite, q)) if finite.size else float("inf")


def _rx_found(pair: _Pair, result, threshold: float) -> dict:
    return {"inversions": result.counts,
            "detections": _rx.detections(result.image, threshold, labels=pair.mat, label_names=pair.names,
                                         max_items=pair.cfg["max_detections"]),
            "count": _rx.count_detections(result.image, threshold)}


#: The measured image's RX results of the latest validations in this process, by the image's digest and the
#: detector's arguments: the closed loop validates its twin after against the same measured image, whose RX
#: (half the validation's time at the full panorama) is then not made again.
_MEASURED_RX: dict = {}
_MEASURED_RX_KEPT = 4


def _measured_rx(pair: _Pair, kind: str, make, *args):
    """``make()`` on the measured image, or what it returned for the same image and arguments before."""
    import hashlib

    key = (kind, hashlib.blake2b(memoryview(pair.mg).cast("B"), digest_size=16).hexdigest(), pair.mg.shape,
           *(hashlib.blake2b(np.ascontiguousarray(a).tobytes(), digest_size=16).hexdigest()
             if isinstance(a, np.ndarray) else a for a in args))
    hit = _MEASURED_RX.get(key)
    if hit is None:
        hit = _MEASURED_RX[key] = make()
        while len(_MEASURED_RX) > _MEASURED_RX_KEPT:
            _MEASURED_RX.pop(next(iter(_MEASURED_RX)))
    return hit


def _rx_anomaly(pair: _Pair, n_win: int):
    Wn, St, Bg = pair.cfg["rx_window"], pair.cfg["rx_target"], pair.bands
    an_m = _measured_rx(pair, "anomaly", lambda: _rx.rx_local(pair.mg, Wn, St, full_output=True), Wn, St)
    an_s = _rx.rx_local(pair.sg, Wn, St, full_output=True)
    # The measured image sets the threshold for both, so the counts compare like with like.
    thr = _quantile_threshold(an_m.image, pair.cfg["rx_quantile"])
    cfar = _rx.rx_null_ppf(1e-3, Bg, n_win, St * St)
    found_m, found_s = _rx_found(pair, an_m, thr), _rx_found(pair, an_s, thr)
    return an_m, an_s, {
        "threshold": thr, "threshold_rule": f"measured quantile {pair.cfg['rx_quantile']}, applied to both",
        "cfar_threshold_pfa_1e-3": cfar,
        "fraction_above_cfar": {"measured": float(np.nanmean(an_m.image > cfar)),
                                "synthetic": float(np.nanmean(an_s.image > cfar))},
        "measured": found_m, "synthetic": found_s,
        "matched_detections": _match_detections(found_m["detections"], found_s["detections"], Wn / 2),
    }


def _rx_two_step(pair: _Pair, an_m):
    """Two-step (Reed et al. 1989): the strongest measured anomaly's XS as b, for both images."""
    Wn, St = pair.cfg["rx_window"], pair.cfg["rx_target"]
    score = np.where(np.isfinite(an_m.image), an_m.image, -np.inf)
    pr, pc = np.unravel_index(int(np.argmax(score)), score.shape)
    b = _rx.target_vector(pair.mg, int(pr), int(pc), Wn, St)
    mf_m = _measured_rx(pair, "matched", lambda: _rx.rx_matched(pair.mg, b, Wn, St, full_output=True), b, Wn, St)
    mf_s = _rx.rx_matched(pair.sg, b, Wn, St, full_output=True)
    thr = _quantile_threshold(mf_m.image, pair.cfg["rx_quantile"])
    found_m, found_s = _rx_found(pair, mf_m, thr), _rx_found(pair, mf_s, thr)
    return mf_m, mf_s, {
        "signature_from": {"row": int(pr), "col": int(pc),
                           "material": pair.names.get(int(pair.mat[pr, pc]), "none")},
        "b": b, "threshold": thr, "measured": found_m, "synthetic": found_s,
        "matched_detections": _match_detections(found_m["detections"], found_s["detections"], Wn / 2),
    }


def _summary(metrics: dict) -> dict:
    """The headline numbers, from the families' metrics."""
    gml_m, glcm_m, rx_m = metrics["gml"], metrics["glcm"], metrics["rx"]
    summ = {"ROI spectra RMS error": metrics["spectra"].get("rms")}
    for t in metrics["rank"]:
        summ[f"Spearman rho at {t['wavelength_nm']:.0f} nm"] = t["rho"]
    if gml_m:
        summ["GML agreement, synthetic-trained, measured vs synthetic"] = \
            gml_m["agreement"]["synthetic-trained: measured vs synthetic"]["agreement"]
    if "gml_augmented" in glcm_m:
        summ["GML+GLCM agreement, measured vs synthetic"] = \
            glcm_m["gml_augmented"]["agreement"]["synthetic-trained: measured vs synthetic"]["agreement"]
    if "histogram" in rx_m:
        summ["RX histogram KS distance"] = rx_m["histogram"]["ks"]["statistic"]
        summ["RX histogram Jensen-Shannon distance"] = rx_m["histogram"]["js_distance"]
        summ["RX detections measured / synthetic"] = \
            f"{rx_m['anomaly']['measured']['count']} / {rx_m['anomaly']['synthetic']['count']}"
    return summ
