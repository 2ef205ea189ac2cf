"""Time the validation metrics on a full 1600 x 800 x 28 cube against their peers.

Peers (SPy's windowed rx, scikit-image's graycomatrix/graycoprops per window)
are timed in the same run on small crops and extrapolated per pixel, since
running them on the full image takes minutes to hours on this machine.
Prints ``name=value`` lines; the headline ratio is last.
"""

from __future__ import annotations

import os
import sys
import time

# Run as ``python benchmarks/validation.py`` this file's folder comes first on
# sys.path and its name would shadow the ``validation`` package.
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]
sys.path.insert(0, os.path.dirname(_HERE))

import numpy as np
from scipy import ndimage

ROWS, COLS, BANDS = 1600, 800, 28


def structured_cube(rows=ROWS, cols=COLS, bands=BANDS, seed=0):
    """Blocky materials with band-correlated noise and texture: random data with structure."""
    rng = np.random.default_rng(seed)
    field = ndimage.gaussian_filter(rng.normal(size=(rows // 4, cols // 4)), 6)
    field = np.kron(field, np.ones((4, 4)))
    mat = np.digitize(field, np.quantile(field, [1 / 6, 2 / 6, 3 / 6, 4 / 6, 5 / 6]))
    spectra = rng.uniform(5, 60, (6, bands))
    tex = ndimage.gaussian_filter(rng.normal(size=(rows, cols)), 1.0)
    cube = spectra[mat] * (1 + 0.1 * tex[..., None])
    A = np.eye(bands) + 0.05 * rng.normal(size=(bands, bands))
    cube += rng.normal(size=(rows, cols, bands)).astype(np.float64) @ A * 0.5
    return cube, mat


def timed(fn, *a, **k):
    t0 = time.perf_counter()
    out = fn(*a, **k)
    return out, time.perf_counter() - t0


def main():
    import spectral
    from skimage.feature import graycomatrix, graycoprops

    from validation.glcm import quantize, texture
    from validation.gml import gml_classify, gml_train
    from validation.histograms import rx_histograms
    from validation.rank import rank_order_correlation
    from validation.rx import rx_local
    from validation.spectra import compare_roi_spectra

    cube, mat = structured_cube()
    npix = ROWS * COLS
    lines = []

    def emit(name, value):
        lines.append(f"{name}={value:.4g}" if isinstance(value, float) else f"{name}={value}")
        print(lines[-1], flush=True)

    # numba compiles on first call; time steady state and report compile apart.
    _, t_compile = timed(lambda: (rx_local(cube[:50, :50], 45, 5), rx_local(cube[:50, :50], 45, 5, mode="spy"),
                                  texture(cube[:40, :40, 5], 31, 1, 0, 64)))
    emit("numba_compile_s", t_compile)

    # --- RX, 45 x 45 neighbourhood, 5 x 5 target, 28 bands
    rx_t, t_rx = timed(rx_local, cube, 45, 5)
    emit("rx_local_s", t_rx)
    _, t_rx_spy = timed(rx_local, cube, 45, 5, mode="spy")
    emit("rx_local_spy_mode_s", t_rx_spy)
    crop = np.ascontiguousarray(cube[200:260, 300:360])
    _, t_spy = timed(spectral.rx, crop, window=(5, 45))
    spy_per_px = t_spy / (crop.shape[0] * crop.shape[1])
    emit("spy_rx_us_per_pixel", spy_per_px * 1e6)
    emit("spy_rx_s_extrapolated", spy_per_px * npix)

    # --- GLCM: homogeneity, contrast, entropy of one band, one shift, 31 x 31, 64 levels
    band = cube[..., 7]
    _, t_glcm = timed(texture, band, 31, 1, 0, 64, features=("homogeneity", "contrast", "entropy"))
    emit("glcm_s", t_glcm)
    q = quantize(band, 64).astype(np.uint8)
    t0 = time.perf_counter()
    n_win = 0
    for r in range(400, 420):
        for c in range(100, 130):
            P = graycomatrix(q[r - 15:r + 16, c - 15:c + 16], [1], [0], levels=64, symmetric=True, normed=True)
            graycoprops(P, "homogeneity"); graycoprops(P, "contrast")
            p = P[:, :, 0, 0]
            -np.sum(p[p > 0] * np.log(p[p > 0]))
            n_win += 1
    sk_per_win = (time.perf_counter() - t0) / n_win
    emit("skimage_glcm_us_per_window", sk_per_win * 1e6)
    emit("skimage_glcm_s_extrapolated", sk_per_win * npix)

    # --- GML: six classes, 28 bands, threshold rejection
    roi = np.full(mat.shape, -1)
    rng = np.random.default_rng(1)
    for k in range(6):
        rr, cc = np.nonzero(mat == k)
        take = rng.permutation(rr.size)[:5000]
        roi[rr[take], cc[take]] = k
    t0 = time.perf_counter()
    model = gml_train(cube, roi)
    cls = gml_classify(model, cube, threshold=0.01)
    t_gml = time.perf_counter() - t0
    emit("gml_s", t_gml)
    emit("gml_unclassified_fraction", float(np.mean(cls == -1)))

    # --- the cheap ones
    syn = cube * 1.02
    sp, t_sp = timed(compare_roi_spectra, cube, syn, mat)
    emit("spectra_s", t_sp)
    _, t_rank = timed(rank_order_correlation, np.array([r["measured"] for r in sp["rois"]]),
                      np.array([r["synthetic"] for r in sp["rois"]]), [str(r["id"]) for r in sp["rois"]], [3, 10, 20])
    emit("rank_s", t_rank)
    _, t_h = timed(rx_histograms, rx_t, rx_t * 1.01, bands=BANDS, n=45 * 45, n_target=25)
    emit("histograms_s", t_h)

    emit("rx_local_thesis_ratio_vs_spy", spy_per_px * npix / t_rx)
    emit("glcm_ratio_vs_skimage", sk_per_win * npix / t_glcm)
    emit("goals_met", int(t_rx <= 30 and t_rx_spy <= 30 and t_glcm <= 3 and t_gml <= 10
                          and spy_per_px * npix / t_rx_spy >= 25 and sk_per_win * npix / t_glcm >= 100))
    # Headline: the same computation as SPy's (mode="spy") against SPy.
    emit("rx_local_ratio_vs_spy", spy_per_px * npix / t_rx_spy)


if __name__ == "__main__":
    main()
