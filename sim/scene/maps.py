"""Maps laid on facets through UV coordinates (thesis sec. 3.2.1): material, texture, bump.

A map is an image spanning a facet group's UV footprint ``repeat`` times;
``wrap`` chooses per map between tiling the image and clamping to its edge
texels. Lookups are nearest-texel. Image row 0 is the top (max v).

- material maps hold indices into the scene's material table, ``-1`` = NULL
  (rays pass through);
- texture maps hold z-scores (per band) that pick a reflectance curve out of a
  material's family (:func:`select_by_zscore`), as DIRSIG's texture maps do;
- bump maps hold heights whose gradient perturbs the shading normal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .config import MapConfig

NULL_INDEX = -1


@dataclass(frozen=True)
class MapStack:
    """Maps of one kind packed for vectorised lookup.

    ``data`` holds every map's texels (row-major, bands last) back to back;
    map ``k`` starts at ``offset[k]`` and has ``shape[k] = (rows, cols, bands)``.
    """

    names: tuple[str, ...]
    data: np.ndarray  # float32 (total,)
    offset: np.ndarray  # int64 (m,)
    shape: np.ndarray  # int64 (m, 3)
    repeat: np.ndarray  # float64 (m, 2)
    tile: np.ndarray  # bool (m,)
    strength: np.ndarray  # float64 (m,), bump maps only

    @classmethod
    def pack(cls, maps: list[tuple[str, np.ndarray, MapConfig]]) -> "MapStack":
        imgs = [np.asarray(img, np.float32).reshape(img.shape[0], img.shape[1], -1) for _, img, _ in maps]
        sizes = [im.size for im in imgs]
        return cls(
            names=tuple(n for n, _, _ in maps),
            data=np.concatenate([im.ravel() for im in imgs]) if imgs else np.zeros(0, np.float32),
            offset=np.cumsum([0] + sizes[:-1]).astype(np.int64) if imgs else np.zeros(0, np.int64),
            shape=np.array([im.shape for im in imgs], np.int64).reshape(-1, 3),
            repeat=np.array([c.repeat for _, _, c in maps], np.float64).reshape(-1, 2),
            tile=np.array([c.wrap == "tile" for _, _, c in maps], bool),
            strength=np.array([c.strength for _, _, c in maps], np.float64),
        )

    @property
    def max_bands(self) -> int:
        return int(self.shape[:, 2].max()) if len(self.shape) else 0

    def index(self, name: str) -> int:
        return self.names.index(name)

    def texel(self, map_id: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Row and column of the texel each (map_id, uv) falls on (map_id >= 0)."""
        rows, cols = self.shape[map_id, 0], self.shape[map_id, 1]
        s = uv[:, 0] * self.repeat[map_id, 0]
        t = uv[:, 1] * self.repeat[map_id, 1]
        tile = self.tile[map_id]
        s = np.where(tile, s - np.floor(s), np.clip(s, 0.0, 1.0))
        t = np.where(tile, t - np.floor(t), np.clip(t, 0.0, 1.0))
        col = np.minimum((s * cols).astype(np.int64), cols - 1)
        row = np.minimum(((1.0 - t) * rows).astype(np.int64), rows - 1)
        return row, col

    def lookup(self, map_id: np.ndarray, uv: np.ndarray, band: int = 0) -> np.ndarray:
        """Texel values (n,) of ``band`` where ``map_id >= 0``; NaN elsewhere."""
        map_id = np.asarray(map_id, np.int64)
        out = np.full(map_id.shape, np.nan, np.float32)
        m = map_id >= 0
        if m.any():
            k = map_id[m]
            row, col = self.texel(k, np.asarray(uv, np.float64)[m])
            nb = self.shape[k, 2]
            out[m] = self.data[self.offset[k] + (row * self.shape[k, 1] + col) * nb + np.minimum(band, nb - 1)]
        return out


def band_limited_noise(rows: int, cols: int, feature_px: float, rng: np.random.Generator, *, wrap: bool) -> np.ndarray:
    """Zero-mean, unit-variance Gaussian-filtered white noise with structure ``feature_px`` wide.

    ``wrap`` filters periodically so a tiled map has no seam.
    """
    n = rng.standard_normal((rows, cols))
    if feature_px > 0:
        n = ndimage.gaussian_filter(n, feature_px, mode="wrap" if wrap else "reflect")
    n -= n.mean()
    sd = n.std()
    return n / sd if sd > 0 else n


def fractal_noise(rows: int, cols: int, feature_px: float, rng: np.random.Generator, *, wrap: bool,
                  octaves: int = 4) -> np.ndarray:
    """Sum of band-limited noises at halving scales (a Perlin-cloud-like texture), unit variance."""
    acc = np.zeros((rows, cols))
    for k in range(octaves):
        acc += 0.5**k * band_limited_noise(rows, cols, max(feature_px / 2**k, 0.0), rng, wrap=wrap)
    acc -= acc.mean()
    return acc / acc.std() if acc.std() > 0 else acc


def grass_dirt_map(dirt_mask: np.ndarray, px_m: float, transition_m: float, feature_m: float,
                   rng: np.random.Generator) -> np.ndarray:
    """Boolean dirt map (True = dirt) with a spatially structured grass-dirt transition.

    The thesis thresholded a photograph of the transition (sec. 3.2.1, Fig. 3.9)
    because spray-brushed random dirt lacked its clumpy structure. Here the
    signed distance to the dirt area is perturbed by multi-scale noise and
    thresholded, which gives clumps and fingers of dirt that thin out with
    distance over ``transition_m``.
    """
    inside = ndimage.distance_transform_edt(dirt_mask) * px_m
    outside = ndimage.distance_transform_edt(~dirt_mask) * px_m
    signed = outside - inside  # > 0 in grass
    noise = fractal_noise(*dirt_mask.shape, feature_m / px_m, rng, wrap=False)
    return signed < transition_m * (0.5 + 0.6 * noise)


def texture_zscores(cfg: MapConfig, px_m: float, rng: np.random.Generator) -> np.ndarray:
    """A (rows, cols, bands) texture map already expressed as z-scores per band.

    Bands share the structure and differ by a partly independent component, as
    bands of a registered overhead image do.
    """
    wrap = cfg.wrap == "tile"
    common = fractal_noise(cfg.rows, cfg.cols, cfg.feature_m / px_m, rng, wrap=wrap)
    out = np.empty((cfg.rows, cfg.cols, cfg.bands), np.float32)
    for b in range(cfg.bands):
        own = fractal_noise(cfg.rows, cfg.cols, cfg.feature_m / px_m, rng, wrap=wrap)
        x = 0.85 * common + np.sqrt(1 - 0.85**2) * own if cfg.bands > 1 else common
        out[..., b] = (x - x.mean()) / x.std()
    return out


def bump_heights(cfg: MapConfig, px_m: float, rng: np.random.Generator) -> np.ndarray:
    """A Perlin-cloud-like height image (unit variance) for a bump map (sec. 3.2.1)."""
    return fractal_noise(cfg.rows, cfg.cols, cfg.feature_m / px_m, rng, wrap=cfg.wrap == "tile").astype(np.float32)


def bump_gradient(heights: np.ndarray, tile: bool) -> np.ndarray:
    """(rows, cols, 2) derivative of height per texel along +u (cols) and +v (up the image)."""
    mode = "wrap" if tile else "nearest"
    du = ndimage.correlate1d(heights, [-0.5, 0.0, 0.5], axis=1, mode=mode)
    dv = -ndimage.correlate1d(heights, [-0.5, 0.0, 0.5], axis=0, mode=mode)
    return np.stack([du, dv], -1).astype(np.float32)


def net_holes_map(cfg: MapConfig, net_material: int, texel_m: float, rng: np.random.Generator) -> np.ndarray:
    """Material map of a camouflage net: the net material with NULL holes (``hole_fraction`` of texels).

    Holes are the low parts of band-limited noise ``feature_m`` wide, so they
    come as irregular cut-outs like a garnished net's, not single texels.
    """
    noise = band_limited_noise(cfg.rows, cfg.cols, cfg.feature_m / texel_m, rng, wrap=cfg.wrap == "tile")
    thr = np.quantile(noise, cfg.hole_fraction) if cfg.hole_fraction > 0 else -np.inf
    return np.where(noise < thr, NULL_INDEX, net_material).astype(np.int32)


def select_by_zscore(texel_z: np.ndarray, family_z: np.ndarray) -> np.ndarray:
    """Index (n,) of the family member whose z-scores are nearest each texel's.

    ``texel_z`` (n, k) from a texture map, ``family_z`` (m, k) the z-scores of
    the family's curves integrated over the map's bands (the materials side
    computes those). NaN texel bands are ignored.
    """
    t = np.atleast_2d(np.asarray(texel_z, float))
    f = np.atleast_2d(np.asarray(family_z, float))
    k = min(t.shape[1], f.shape[1])
    d = (t[:, None, :k] - f[None, :, :k]) ** 2
    return np.argmin(np.nansum(d, axis=2), axis=1)


@dataclass(frozen=True)
class MaterialImage:
    """A material map before packing: indices into ``names`` (``-1`` = NULL) and how it is laid."""

    image: np.ndarray  # (rows, cols) int
    names: tuple[str, ...]
    cfg: MapConfig
