"""A small synthetic scene pair for the pipeline tests and the benchmark."""

import numpy as np
from scipy import ndimage


def scene_pair(rows=240, cols=120, bands=28, seed=0, n_materials=6):
    """Measured and synthetic radiance cubes of one blocky scene with textured materials.

    The synthetic cube is the measured scene's noiseless radiance with a small
    gain error; both carry band-correlated noise; a few small bright targets
    are planted for RX.
    """
    rng = np.random.default_rng(seed)
    wl = np.linspace(400.0, 1000.0, bands)
    # Material map: smoothed random field thresholded into n_materials regions, sky on top.
    field = ndimage.gaussian_filter(rng.normal(size=(rows, cols)), 8)
    q = np.quantile(field, np.linspace(0, 1, n_materials + 1)[1:-1])
    mat = np.digitize(field, q).astype(np.int64)
    mat[: rows // 10] = -1
    base = rng.uniform(5, 60, (n_materials, 1)) * (1 + 0.5 * np.sin(wl / rng.uniform(60, 200, (n_materials, 1))))
    sky = 80 * np.exp(-(wl - 400) / 300)
    L = np.where(mat[..., None] >= 0, base[np.clip(mat, 0, None)], sky)
    tex = ndimage.gaussian_filter(rng.normal(size=(rows, cols)), 1.2)
    L = L * (1 + 0.15 * tex[..., None] * (mat[..., None] % 3 + 1) / 3)
    for k in range(6):
        r, c = rng.integers(rows // 5, rows - 6), rng.integers(5, cols - 6)
        L[r:r + 3, c:c + 3] *= 1.8
    A = rng.normal(size=(bands, bands)) * 0.05 + np.eye(bands)
    noise = lambda: (rng.normal(size=(rows, cols, bands)) @ A) * 0.4
    measured = L + noise()
    synthetic = L * (1 + 0.03 * np.sin(wl / 90.0)) + noise()
    bbl = np.ones(bands, bool)
    bbl[-2:] = False
    names = {i: f"material {i}" for i in range(n_materials)}
    return measured, synthetic, wl, bbl, mat, names
