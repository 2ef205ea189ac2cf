"""The closed loop's error budget: the twin's sampling error from its draws, and the pixels the loop fits."""

import numpy as np
import pytest

from validation import error_budget
from validation.error_budget import sampling_error, scene_pixels, sky_residual


def _draws(k=3, lines=37, samples=11, bands=5, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.uniform(10, 50, (lines, samples, bands))
    return [(base + rng.normal(0, 0.5 + 0.1 * j, base.shape)).astype(np.float32) for j in range(k)]


def test_the_sampling_error_does_not_depend_on_how_many_lines_are_taken_at_a_time(monkeypatch):
    """The draws' deviations are made block by block of lines (bounded memory at the full panorama): every
    figure is the one of the whole stack at once."""
    draws, closed = _draws(), np.zeros(41, bool)
    closed[:2] = closed[-2:] = True
    gain, bbl, cov = np.linspace(0.1, 0.2, 5), np.array([1, 1, 0, 1, 1], bool), np.eye(5) * 4.0
    monkeypatch.setattr(error_budget, "SAMPLING_BLOCK_LINES", 1000)
    whole = sampling_error(draws, ~closed, (41, 11), gain, bbl, cov)
    monkeypatch.setattr(error_budget, "SAMPLING_BLOCK_LINES", 4)
    blocks = sampling_error(draws, ~closed, (41, 11), gain, bbl, cov)
    assert np.allclose(blocks.pixel_variance, whole.pixel_variance, rtol=1e-12)
    assert np.allclose(blocks.band_shape, whole.band_shape, rtol=1e-12)
    assert blocks.floor_variance_rad2 == pytest.approx(whole.floor_variance_rad2, rel=1e-12)
    assert blocks.median_over_noise == pytest.approx(whole.median_over_noise, rel=1e-12)
    # One render's variance from k = 3 draws of known spread: the floor's radiance variance is their mean.
    stack = np.stack(draws).astype(np.float64)[..., bbl]
    assert whole.floor_variance_rad2 == pytest.approx(float(stack.var(axis=0, ddof=1).mean()), rel=1e-6)


def test_the_fit_keeps_the_dark_lines_and_the_scene_but_not_the_sky():
    """The sky (material -1 on an open line) is the atmosphere model's light, no effect's: left out. The dark
    lines, whose truth image says -1 as they see no scene, stay: they tell the bias and stray light."""
    material = np.array([[-1, -1], [3, -1], [0, 2], [-1, -1]])
    closed = np.array([True, False, False, True])
    assert scene_pixels(material, closed).tolist() == [[True, True], [True, False], [True, True], [True, True]]


def test_the_sky_left_out_is_reported_with_its_ratio_to_the_twin():
    material = np.array([[-1, 0], [-1, -1]])
    measured = np.full((2, 2, 3), 10.0)
    synthetic = np.full((2, 2, 3), 8.0)
    valid = np.array([[True, True], [False, True]])      # one sky pixel saturated
    out = sky_residual(measured, synthetic, material, valid, np.array([True, True]), np.array([True, False, True]))
    assert out["sky_px"] == 3 and out["unsaturated_px"] == 2
    assert out["ratio_by_band"] == pytest.approx([1.25, 1.25])
    assert sky_residual(measured, synthetic, np.zeros((2, 2)), valid, np.array([True, True]),
                        np.array([True, True, True]))["ratio_by_band"] is None


def test_the_floor_is_the_mean_over_the_pixels_the_error_is_taken_over():
    """A pixel left out of the error (the sky, a saturated one) is left out of its floor too."""
    draws, closed = _draws(lines=8, samples=4, bands=3), np.zeros(8, bool)
    draws[1][2, 3] += 100.0                                   # one pixel whose draws disagree wildly
    valid = np.ones((8, 4), bool)
    valid[2, 3] = False
    args = (~closed, (8, 4), np.ones(3), np.ones(3, bool), np.eye(3))
    every = sampling_error(draws, *args)
    some = sampling_error(draws, *args, valid=valid)
    stack = np.stack(draws).astype(np.float64)
    assert some.floor_variance_rad2 == pytest.approx(float(stack.var(axis=0, ddof=1)[valid].mean()), rel=1e-6)
    assert every.floor_variance_rad2 > 100 * some.floor_variance_rad2
