"""Terrain from a DEM height image, as pgm2gdb facetised it (thesis sec. 3.2.1).

The thesis's DEM was a hand-smoothed 8-bit PGM of the surveyed site
(``pgm2gdb NewMicrosceneTerrain 10000 1 0 0 158 .288 .0157``: 0.288 m GSD,
0.0157 m per grey level above 158 m). sim reads no files, so the grey image is
generated from :class:`HillConfig` (the hill behind the shed and the excavated
cut to its left) or passed in; each DEM pixel is a vertex and each 2x2 block
two triangles. A flat plate continues the border out to ``extension_m``.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from .config import TerrainConfig


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def pixel_centers(cfg: TerrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """Scene x (cols,) and y (rows,) of the DEM's pixel centres (row 0 = north)."""
    x = cfg.origin_m[0] + np.arange(cfg.cols) * cfg.gsd_m
    y = cfg.origin_m[1] + (cfg.rows - 1 - np.arange(cfg.rows)) * cfg.gsd_m
    return x, y


def procedural_dem(cfg: TerrainConfig) -> np.ndarray:
    """The MicroScene DEM as an 8-bit grey image (rows, cols), uint8 like the PGM.

    A front slope rising behind the shed, a spur wrapping round its left side
    and a rectangular cut with steep walls where dirt was excavated; grey falls
    to 0 over ``border_taper_m`` at the border so the flat plate meets it.
    """
    h = cfg.hill
    x, y = pixel_centers(cfg)
    X, Y = np.meshgrid(x, y)
    grey = h.peak_grey * _smoothstep((X - h.start_x_m) / h.rise_m)
    r = np.hypot(X - h.spur_center_m[0], Y - h.spur_center_m[1])
    grey = np.maximum(grey, h.spur_grey * _smoothstep(1.0 - r / h.spur_radius_m))
    # The cut: distance inside the rectangle, ramped over the wall width.
    dx = np.minimum(X - h.cut_min_m[0], h.cut_max_m[0] - X)
    dy = np.minimum(Y - h.cut_min_m[1], h.cut_max_m[1] - Y)
    grey *= 1.0 - _smoothstep(np.minimum(dx, dy) / h.cut_edge_m)
    if cfg.border_taper_m > 0:
        edge = np.minimum.reduce([X - x[0], x[-1] - X, Y - y[-1], y[0] - Y])
        grey *= _smoothstep(edge / cfg.border_taper_m)
    if h.smooth_px > 0:
        grey = ndimage.gaussian_filter(grey, h.smooth_px, mode="nearest")
    grey = np.clip(np.rint(grey), 0, 255).astype(np.uint8)
    grey[0, :] = grey[-1, :] = grey[:, 0] = grey[:, -1] = 0
    return grey


def heights_m(dem: np.ndarray, cfg: TerrainConfig) -> np.ndarray:
    """Scene z [m] of each DEM pixel: base + grey * scale - datum (pgm2gdb's mapping)."""
    return (cfg.base_height_m + np.asarray(dem, float) * cfg.height_scale_m - cfg.datum_height_m)


def sample_height(z: np.ndarray, cfg: TerrainConfig, xq, yq) -> np.ndarray:
    """Terrain z [m] at scene points (bilinear in the DEM; the border height outside it)."""
    xq, yq = np.asarray(xq, float), np.asarray(yq, float)
    c = (xq - cfg.origin_m[0]) / cfg.gsd_m
    r = (cfg.rows - 1) - (yq - cfg.origin_m[1]) / cfg.gsd_m
    return ndimage.map_coordinates(z, [r.ravel(), c.ravel()], order=1, mode="nearest").reshape(xq.shape)


def dem_mesh(z: np.ndarray, cfg: TerrainConfig):
    """Vertices (rows*cols, 3), faces (2*(rows-1)*(cols-1), 3) and UVs of the DEM grid.

    UV spans the DEM footprint [0, 1]^2 with v up (north), so maps registered
    to the DEM line up with it.
    """
    rows, cols = z.shape
    x, y = pixel_centers(cfg)
    X, Y = np.meshgrid(x, y)
    V = np.stack([X, Y, z], -1).reshape(-1, 3)
    U = np.stack([(X - x[0]) / (x[-1] - x[0]), (Y - y[-1]) / (y[0] - y[-1])], -1).reshape(-1, 2)
    idx = np.arange(rows * cols).reshape(rows, cols)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, c, b], -1), np.stack([b, c, d], -1)])
    return V, F.astype(np.int64), U


def plate_mesh(cfg: TerrainConfig):
    """The flat extension: a square annulus from the DEM border out to +-extension_m at z = 0.

    Eight triangles; the DEM's border pixels are at grey 0, so the plate meets
    the DEM edge without a step.
    """
    x, y = pixel_centers(cfg)
    x0, x1, y0, y1 = x[0], x[-1], y[-1], y[0]
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    e = max(cfg.extension_m, abs(x0 - cx) + 1.0, abs(y1 - cy) + 1.0)
    inner = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    outer = [(cx - e, cy - e), (cx + e, cy - e), (cx + e, cy + e), (cx - e, cy + e)]
    z0 = cfg.base_height_m - cfg.datum_height_m
    V = np.array([(px, py, z0) for px, py in inner + outer], float)
    F = []
    for k in range(4):
        i0, i1, o0, o1 = k, (k + 1) % 4, 4 + k, 4 + (k + 1) % 4
        F += [(o0, o1, i1), (o0, i1, i0)]
    U = np.stack([(V[:, 0] - x0) / (x1 - x0), (V[:, 1] - y0) / (y1 - y0)], -1)
    return V, np.array(F, np.int64), U
