"""GLCM against the thesis's worked example, Haralick's 45° matrix and scikit-image."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from skimage.feature import graycomatrix, graycoprops

from validation.glcm import FEATURES, cooccurrence, glcm_augmented_cube, quantize, texture

FIG_2_10 = np.array([[0, 0, 1, 1], [0, 0, 1, 1], [0, 2, 2, 2], [2, 2, 3, 3]])


@pytest.mark.parametrize("dx,dy,want", [
    (1, 0, [[4, 2, 1, 0], [2, 4, 0, 0], [1, 0, 6, 1], [0, 0, 1, 2]]),     # Fig. 2.12, 0°
    (0, 1, [[6, 0, 2, 0], [0, 4, 2, 0], [2, 2, 2, 2], [0, 0, 2, 0]]),     # Fig. 2.13, 90°
    (1, 1, [[2, 1, 3, 0], [1, 2, 1, 0], [3, 1, 0, 2], [0, 0, 2, 0]]),     # Fig. 2.14, 135°
])
def test_thesis_figures_2_12_to_2_14(dx, dy, want):
    assert np.array_equal(cooccurrence(FIG_2_10, dx, dy, 4), np.array(want))
    # A symmetric matrix does not depend on the sign of the shift.
    assert np.array_equal(cooccurrence(FIG_2_10, -dx, -dy, 4), np.array(want))


def test_haralick_45_degrees_not_the_fig_2_15_typo():
    got = cooccurrence(FIG_2_10, 1, -1, 4)
    # Haralick et al. (1973) and a hand count: the last cell is 0 (Fig. 2.15 prints 2).
    assert np.array_equal(got, [[4, 1, 0, 0], [1, 2, 2, 0], [0, 2, 4, 1], [0, 0, 1, 0]])
    assert got[3, 3] == 0


def test_symmetric_diagonal_even_and_matrix_symmetric():
    P = cooccurrence(np.random.default_rng(0).integers(0, 5, (9, 11)), 2, -1, 5)
    assert np.array_equal(P, P.T)
    assert np.all(np.diag(P) % 2 == 0)


@pytest.mark.parametrize("dx,dy", [(1, 0), (0, 1), (1, -1), (1, 1), (2, -3), (-2, 1)])
@pytest.mark.parametrize("symmetric", [True, False])
def test_cooccurrence_equals_graycomatrix(dx, dy, symmetric):
    img = np.random.default_rng(abs(dx * 7 + dy) + 50).integers(0, 6, (13, 17)).astype(np.uint8)
    P = graycomatrix(img, [np.hypot(dx, dy)], [np.arctan2(dy, dx)], levels=6, symmetric=symmetric)
    assert np.array_equal(cooccurrence(img, dx, dy, 6, symmetric=symmetric), P[:, :, 0, 0])


def _skimage_features(patch, dx, dy, levels, symmetric):
    P = graycomatrix(patch, [np.hypot(dx, dy)], [np.arctan2(dy, dx)], levels=levels,
                     symmetric=symmetric, normed=True)
    out = {f: float(graycoprops(P, f)[0, 0]) for f in FEATURES if f != "entropy"}
    p = P[:, :, 0, 0]
    out["entropy"] = float(-np.sum(p[p > 0] * np.log(p[p > 0])))
    return out, P.sum() > 0


@pytest.mark.parametrize("dx,dy,symmetric", [(1, 0, True), (0, 1, True), (1, -1, True), (2, 1, True),
                                             (1, 0, False), (-1, 2, False)])
def test_texture_equals_skimage_every_window(dx, dy, symmetric):
    rng = np.random.default_rng(3)
    img = rng.integers(0, 8, (19, 23)).astype(np.uint8)
    w, h = 7, 3
    t = texture(img, window=w, dx=dx, dy=dy, levels=8, symmetric=symmetric)
    for r in range(img.shape[0]):          # every pixel, clipped border windows included
        for c in range(img.shape[1]):
            want, has = _skimage_features(img[max(0, r - h):r + h + 1, max(0, c - h):c + h + 1],
                                          dx, dy, 8, symmetric)
            for f in FEATURES:
                if has:
                    assert abs(t[f][r, c] - want[f]) <= 1e-9, (f, r, c)
                else:
                    assert np.isnan(t[f][r, c])


@settings(max_examples=20, deadline=None)
@given(rows=st.integers(6, 30), cols=st.integers(6, 30), half=st.integers(1, 4),
       dx=st.integers(-2, 2), dy=st.integers(-2, 2), levels=st.integers(2, 12),
       seed=st.integers(0, 10 ** 6))
def test_texture_equals_skimage_random(rows, cols, half, dx, dy, levels, seed):
    if dx == 0 and dy == 0:
        dx = 1
    rng = np.random.default_rng(seed)
    img = rng.integers(0, levels, (rows, cols)).astype(np.uint8)
    t = texture(img, window=2 * half + 1, dx=dx, dy=dy, levels=levels)
    for _ in range(6):
        r, c = int(rng.integers(rows)), int(rng.integers(cols))
        want, has = _skimage_features(img[max(0, r - half):r + half + 1, max(0, c - half):c + half + 1],
                                      dx, dy, levels, True)
        if not has:
            assert np.isnan(t["contrast"][r, c])
            continue
        for f in ("homogeneity", "contrast", "entropy", "energy", "correlation"):
            assert abs(t[f][r, c] - want[f]) <= 1e-9


def _envi_reference(img, r, c, h, dx, dy, levels):
    """ENVI's pairing by its definition: every base-window pixel with its shifted partner."""
    R, C = img.shape
    P = np.zeros((levels, levels))
    for pr in range(max(0, r - h), min(R, r + h + 1)):
        for pc in range(max(0, c - h), min(C, c + h + 1)):
            qr, qc = pr + dy, pc + dx
            if 0 <= qr < R and 0 <= qc < C:
                P[img[pr, pc], img[qr, qc]] += 1
    n = P.sum()
    p = P / n
    i, j = np.indices(P.shape)
    mu_i, mu_j = (i * p).sum(), (j * p).sum()
    var_i, var_j = (p * (i - mu_i) ** 2).sum(), (p * (j - mu_j) ** 2).sum()
    return {"homogeneity": (p / (1 + (i - j) ** 2)).sum(), "contrast": (p * (i - j) ** 2).sum(),
            "entropy": -(p[p > 0] * np.log(p[p > 0])).sum(), "energy": np.sqrt((p ** 2).sum()),
            "mean": mu_i, "variance": var_i,
            "correlation": (p * (i - mu_i) * (j - mu_j)).sum() / np.sqrt(var_i * var_j)}, n


def test_envi_option_pairs_the_base_window_with_the_shift_window():
    rng = np.random.default_rng(5)
    img = rng.integers(0, 6, (15, 16)).astype(np.uint8)
    w, h, dx, dy = 5, 2, 2, -1
    t = texture(img, window=w, dx=dx, dy=dy, levels=6, envi_compatible=True)
    for r, c in [(7, 7), (3, 10), (12, 4), (0, 0), (14, 15)]:
        want, n = _envi_reference(img, r, c, h, dx, dy, 6)
        for f, v in want.items():
            assert abs(t[f][r, c] - v) <= 1e-9, f
    # Interior windows have w*w pairs (ENVI) rather than (w-|dy|)(w-|dx|) (scikit-image).
    assert _envi_reference(img, 7, 7, h, dx, dy, 6)[1] == w * w
    # ENVI's mean is the mean grey level of the base window.
    assert abs(t["mean"][7, 7] - img[5:10, 5:10].mean()) < 1e-12


def test_quantize_integer_passthrough_and_linear_scaling():
    ints = np.array([[0, 3], [7, 2]])
    assert np.array_equal(quantize(ints, 8), ints)
    x = np.array([[0.0, 0.49], [0.5, 1.0]])
    assert np.array_equal(quantize(x, 2), [[0, 0], [1, 1]])         # vmax lands in the top bin
    assert np.array_equal(quantize(x, 4, vmin=0.0, vmax=2.0), [[0, 0], [1, 2]])
    assert quantize(np.array([[np.nan, 1.0], [2.0, 3.0]]), 4)[0, 0] == -1


def test_nan_pixels_take_part_in_no_pair():
    rng = np.random.default_rng(2)
    img = rng.integers(0, 4, (12, 12)).astype(float)
    img[5, 6] = np.nan
    q = quantize(img, 4, vmin=0, vmax=4)
    t = texture(img, window=5, dx=1, dy=0, levels=4, vmin=0, vmax=4)
    patch = q[3:8, 4:9]
    a, b = patch[:, :-1].ravel(), patch[:, 1:].ravel()
    ok = (a >= 0) & (b >= 0)
    assert abs(t["contrast"][5, 6] - np.mean((a[ok] - b[ok]) ** 2.0)) < 1e-12


def test_texture_separates_textures_and_augmented_classification():
    from validation.gml import gml_classify, gml_train
    rng = np.random.default_rng(0)
    rows, cols = 40, 60
    smooth = np.repeat(np.repeat(rng.normal(size=(rows // 4, cols // 4)), 4, 0), 4, 1)
    rough = rng.normal(size=(rows, cols))
    img = np.where(np.arange(cols)[None, :] < cols // 2, smooth, rough)
    cube = np.dstack([img, img * 0.5 + 0.01 * rng.normal(size=img.shape)])   # same spectra both halves
    truth = (np.arange(cols)[None, :] >= cols // 2).astype(int) * np.ones((rows, 1), int)
    aug, names = glcm_augmented_cube(cube, 0, window=7, levels=16)
    assert aug.shape == (rows, cols, 2 + 6) and len(names) == 6
    roi = np.full((rows, cols), -1)
    roi[5:35, 5:20] = 0
    roi[5:35, 40:55] = 1
    spectral_only = gml_classify(gml_train(cube, roi), cube)
    with_texture = gml_classify(gml_train(aug, roi), aug)
    inner = (slice(5, 35), np.r_[5:20, 40:55])
    acc = lambda m: np.mean(m[inner] == truth[inner])
    assert acc(with_texture) > 0.95
    assert acc(with_texture) > acc(spectral_only) + 0.2
