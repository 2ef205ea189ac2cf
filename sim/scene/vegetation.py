"""Vegetation: 3-D grass, conifers down to needle clusters, TreePlanter forests, deciduous trees.

Thesis sec. 3.2.2. Trees are instanced by copying one model per size class
(embreex has no instancing), so the triangle budget sets the detail.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import ConiferModel, DeciduousConfig, GrassConfig, TreeClass, TreePlanterConfig
from .mesh import Part, cylinder, merge


@dataclass(frozen=True)
class TreeInstances:
    """Trees planted by TreePlanter: one row per tree, in TreePlanter's output order."""

    x_m: np.ndarray
    y_m: np.ndarray
    z_m: np.ndarray
    scale_x: np.ndarray
    scale_y: np.ndarray
    height: np.ndarray  # z scale factor, jittered
    yaw_deg: np.ndarray  # integer degrees, as fix(randomu*360)
    col: np.ndarray  # pixel (xval) in the location image
    row: np.ndarray  # pixel (yval), row 0 at the top


def plant_trees(image: np.ndarray, cfg: TreePlanterConfig, tree: TreeClass, rng: np.random.Generator) -> TreeInstances:
    """TreePlanter (thesis Appendix B) on one tree-location layer.

    Every non-white (!= 255) pixel of ``image`` (rows, cols; row 0 at the top as
    the layer was drawn) is a tree at
    x = XLOCATION + (xval - XORIGIN) * XSCALE, y = YLOCATION + (YORIGIN - yval) * YSCALE,
    z = ZLOCATION, with x/y scale SCALESTRING, z scale HEIGHT + (u - 0.5) * 0.1
    (``height_jitter`` = 0.1, the thesis's "+-.1") and yaw fix(u * 360).
    The IDL code finds pixels in the vertically flipped image, so trees come
    out bottom row first.
    """
    img = np.asarray(image)
    flipped = img[::-1]
    idx = np.flatnonzero(flipped.ravel() != 255)
    rows, cols = img.shape
    xval = idx % cols
    yval = rows - 1 - idx // cols
    n = len(idx)
    u = rng.random((n, 2))
    x = cfg.xlocation + (xval - cfg.xorigin) * cfg.xscale
    y = cfg.ylocation + (cfg.yorigin - yval) * cfg.yscale
    return TreeInstances(
        x_m=x, y_m=y, z_m=np.full(n, cfg.zlocation), scale_x=np.full(n, tree.scale[0]),
        scale_y=np.full(n, tree.scale[1]), height=tree.height + (u[:, 0] - 0.5) * cfg.height_jitter,
        yaw_deg=np.floor(u[:, 1] * 360.0), col=xval, row=yval)


def location_image(cfg: TreePlanterConfig, tree: TreeClass, rng: np.random.Generator) -> np.ndarray:
    """A tree-location layer: white (255) with ``tree.count`` black pixels inside ``region_px``."""
    img = np.full((cfg.rows, cfg.cols), 255, np.uint8)
    c0, r0, c1, r1 = tree.region_px
    c0, c1 = max(0, min(c0, c1)), min(cfg.cols, max(c0, c1))
    r0, r1 = max(0, min(r0, r1)), min(cfg.rows, max(r0, r1))
    cells = (c1 - c0) * (r1 - r0)
    if tree.count and cells > 0:
        pick = rng.choice(cells, size=min(tree.count, cells), replace=False)
        img[r0 + pick // (c1 - c0), c0 + pick % (c1 - c0)] = 0
    return img


def conifer(m: ConiferModel, rng: np.random.Generator) -> Part:
    """A conifer: bark trunk and whorls of branches carrying needle clusters (tetrahedra).

    Branch length falls linearly up the crown (a cone); clusters in the top
    ``top_fraction`` of the crown use the pine-top material, the rest needles.
    """
    trunk = cylinder(m.trunk_radius_m, m.height_m * 0.97, m.bark_material, sides=8, top_radius=0.02, caps=False)
    k = np.arange(m.whorls)
    hz = m.crown_base_m + (m.height_m - m.crown_base_m) * (k + 0.5) / m.whorls
    frac = (hz - m.crown_base_m) / (m.height_m - m.crown_base_m)
    length = m.crown_radius_m * (1.0 - frac) + 0.15
    golden = np.pi * (3 - 5**0.5)
    az = (k[:, None] * golden + 2 * np.pi * np.arange(m.branches)[None, :] / m.branches
          + rng.uniform(-0.2, 0.2, (m.whorls, m.branches)))
    t = (np.arange(m.clusters) + 0.7) / m.clusters
    # Cluster centres (whorl, branch, cluster): along a slightly drooping branch.
    L = np.broadcast_to(length[:, None, None] * t[None, None, :], (m.whorls, m.branches, m.clusters))
    cx = L * np.cos(az)[..., None]
    cy = L * np.sin(az)[..., None]
    cz = hz[:, None, None] - 0.25 * L + rng.uniform(-0.1, 0.1, L.shape)
    size = m.cluster_m * (0.6 + 0.4 * (1 - frac))[:, None, None] * np.ones_like(L)
    centers = np.stack([cx, cy, cz], -1).reshape(-1, 3)
    size = size.ravel()
    top = np.broadcast_to(frac[:, None, None] >= 1 - m.top_fraction, L.shape).ravel()
    # A needle cluster: a randomly turned tetrahedron.
    tet = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float) / np.sqrt(3)
    q = rng.normal(size=(len(centers), 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = _quat_to_matrix(q)
    V = centers[:, None, :] + size[:, None, None] * np.einsum("nij,kj->nki", R, tet)
    base = 4 * np.arange(len(centers))[:, None, None]
    F = (base + np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])[None]).reshape(-1, 3)
    needles = Part(V.reshape(-1, 3), F, np.zeros((V.shape[0] * 4, 2)), (m.needle_material, m.top_material),
                   np.repeat(top.astype(np.int64), 4))
    return merge([trunk, needles])


def _quat_to_matrix(q):
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def instance(part: Part, x, y, z, sx, sy, sz, yaw_deg) -> Part:
    """Copies of ``part`` scaled (sx, sy, sz), turned clockwise by yaw and placed at (x, y, z)."""
    n = len(x)
    w = np.radians(np.asarray(yaw_deg, float))
    c, s = np.cos(w)[:, None], np.sin(w)[:, None]
    P = part.vertices[None] * np.stack([sx, sy, sz], -1)[:, None, :]
    X = c * P[..., 0] + s * P[..., 1] + np.asarray(x)[:, None]
    Y = -s * P[..., 0] + c * P[..., 1] + np.asarray(y)[:, None]
    Z = P[..., 2] + np.asarray(z)[:, None]
    V = np.stack([X, Y, Z], -1).reshape(-1, 3)
    F = (part.faces[None] + len(part.vertices) * np.arange(n)[:, None, None]).reshape(-1, 3)
    return Part(V, F, np.tile(part.uvs, (n, 1)), part.materials, np.tile(part.face_material, n))


def deciduous(cfg: DeciduousConfig, x, y, z, rng: np.random.Generator) -> Part:
    """Deciduous trees at (x, y, z): bark trunks and leaf triangles filling an ellipsoidal crown."""
    n = len(x)
    if n == 0:
        return merge([])
    h = cfg.height_m * rng.uniform(0.8, 1.2, n)
    trunk = cylinder(0.25, 1.0, cfg.bark_material, sides=8, top_radius=0.12, caps=False)
    trunks = instance(trunk, x, y, z, np.ones(n), np.ones(n), 0.7 * h, rng.uniform(0, 360, n))
    k = cfg.leaves
    d = rng.normal(size=(n, k, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    r = rng.random((n, k, 1)) ** (1 / 3)
    rad = cfg.crown_radius_m * np.array([1.0, 1.0, 1.3])
    centers = d * r * rad + np.stack([x, y, z + 0.65 * h], -1)[:, None, :]
    e1 = rng.normal(size=(n, k, 3))
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    e2 = np.cross(e1, rng.normal(size=(n, k, 3)))
    e2 /= np.linalg.norm(e2, axis=-1, keepdims=True)
    s = 0.5 * cfg.leaf_m
    V = np.stack([centers + s * e1, centers - 0.5 * s * e1 + 0.87 * s * e2, centers - 0.5 * s * e1 - 0.87 * s * e2], 2)
    V = V.reshape(-1, 3)
    F = np.arange(len(V)).reshape(-1, 3)
    leaves = Part(V, F, np.zeros((len(V), 2)), (cfg.leaf_material,), np.zeros(len(F), np.int64))
    return merge([trunks, leaves])


def grass_blades(cfg: GrassConfig, x, y, z, rng: np.random.Generator) -> Part:
    """One thin leaning triangle per blade rooted at (x, y, z) (sec. 3.2.2.1's Fiber-grown grass)."""
    n = len(x)
    h = rng.uniform(cfg.min_height_m, cfg.max_height_m, n)
    az = rng.uniform(0, 2 * np.pi, n)
    lean = np.radians(rng.uniform(0, cfg.lean_deg, n))
    d = np.stack([np.cos(az), np.sin(az)], -1)
    perp = np.stack([-d[:, 1], d[:, 0], np.zeros(n)], -1) * (0.5 * cfg.width_m)
    base = np.stack([x, y, z], -1)
    tip = base + h[:, None] * np.stack([np.sin(lean) * d[:, 0], np.sin(lean) * d[:, 1], np.cos(lean)], -1)
    V = np.stack([base - perp, base + perp, tip], 1).reshape(-1, 3)
    F = np.arange(3 * n).reshape(-1, 3)
    return Part(V, F, np.zeros((3 * n, 2)), (cfg.material,), np.zeros(n, np.int64))
