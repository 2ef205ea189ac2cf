"""A missing object's patch carried to another hour: relit as the scene around it is."""

from __future__ import annotations

import numpy as np

from sim.object_patch import object_patch, relit


def _scene(illumination: np.ndarray, ground: float, shape=(12, 10)) -> np.ndarray:
    return np.broadcast_to(ground * illumination, (*shape, len(illumination))).copy()


def test_an_object_of_fixed_reflectance_is_relit_exactly_under_another_sun():
    """Ground of reflectance g, an object of reflectance rho covering c of its pixels: under illumination E its
    patch is c (rho - g) E; found under E and carried to E', it must be c (rho - g) E'."""
    g, rho = 0.2, 0.6
    e1, e2 = np.array([800.0, 400.0, 50.0]), np.array([500.0, 450.0, 20.0])
    cover = np.zeros((12, 10))
    cover[4:7, 3:6] = [[0.3, 0.8, 0.3], [0.8, 1.0, 0.8], [0.3, 0.8, 0.3]]
    region = np.zeros((12, 10), bool)
    region[2:9, 1:8] = True
    patch1 = cover[:, :, None] * (rho - g) * e1
    p = object_patch(patch1, region, _scene(e1, g))
    assert (p.line0, p.sample0, p.counts.shape) == (2, 1, (7, 7, 3))
    want = (cover[:, :, None] * (rho - g) * e2)[p.box]
    np.testing.assert_allclose(relit(p, _scene(e2, g)), want, rtol=1e-5)


def test_a_band_too_dark_when_found_keeps_its_counts():
    region = np.ones((4, 4), bool)
    patch = np.ones((4, 4, 2))
    p = object_patch(patch, region, _scene(np.array([100.0, 0.5]), 1.0, (4, 4)))
    out = relit(p, _scene(np.array([50.0, 300.0]), 1.0, (4, 4)))
    np.testing.assert_allclose(out[..., 0], 0.5)
    np.testing.assert_allclose(out[..., 1], 1.0)
