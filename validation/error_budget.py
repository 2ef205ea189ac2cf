"""The closed loop's error budget: the radiance error between a record and its twin, the pixels it is taken
over, and the floor that no fitted effect can go below (the sensor's noise and the twin's own sampling).

Pure functions on arrays; ``controller.processing.loop`` makes the re-renders and calls them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.nanmean(a ** 2)))


def radiance_error(measured: np.ndarray, synthetic: np.ndarray, open_lines: np.ndarray, bbl: np.ndarray,
                   valid: np.ndarray | None = None) -> dict:
    """RMS difference [W m-2 sr-1 um-1] over the open-shutter lines and good bands, overall and per band;
    ``valid`` ``(lines, samples)``: the pixels it is taken over (default all)."""
    d = (measured[open_lines] - synthetic[open_lines]).astype(np.float64)
    if valid is not None:
        d[~np.asarray(valid, bool)[open_lines]] = np.nan
    per_band = np.sqrt(np.nanmean(d ** 2, axis=(0, 1)))
    return {"rms": _rms(d[..., bbl]), "per_band": [None if not g else float(v) for v, g in zip(per_band, bbl)],
            "mean_bias": float(np.nanmean(d[..., bbl]))}


#: How far a saturated pixel's misfit reaches: the model's PSF and the largest defocus blur its neighbours.
SATURATION_MARGIN_PX = 2


def unsaturated(measured: np.ndarray, synthetic: np.ndarray, bit_depth: int) -> np.ndarray:
    """``(lines, samples)`` pixels at no band's ADC limit in either cube, nor beside one: a clipped pixel's
    counts do not say its radiance, so its misfit is no model's error."""
    top = 2 ** bit_depth - 1
    clipped = (np.asarray(measured) >= top).any(axis=2) | (np.asarray(synthetic) >= top).any(axis=2)
    return ~ndimage.binary_dilation(clipped, iterations=SATURATION_MARGIN_PX) if clipped.any() else ~clipped


def scene_pixels(material: np.ndarray, shutter_closed: np.ndarray) -> np.ndarray:
    """``(lines, samples)`` pixels of the dark lines (what the bias, noise and stray light are told from) and of
    the open ones whose twin sees a surface of the scene (its truth image's material >= 0), not the sky.

    The sky's radiance is the atmosphere model's (its angular shape and the turbidity fitted to the measured
    radiation), which no effect of the library describes: the full panorama looks above the horizon over a
    tenth of its pixels, and a fraction of a percent of sky light there would be fitted as a gain."""
    return (np.asarray(material) >= 0) | np.asarray(shutter_closed, bool)[:, None]


def sky_residual(measured: np.ndarray, synthetic: np.ndarray, material: np.ndarray, valid: np.ndarray,
                 open_lines: np.ndarray, bbl: np.ndarray) -> dict:
    """What the pixels left out as sky say: how many, how many of them unsaturated, and the measured over the
    twin's mean radiance over those, per good band (None where no sky is seen)."""
    sky = ~scene_pixels(material, ~np.asarray(open_lines, bool))
    ok = sky & np.asarray(valid, bool)
    out = {"sky_px": int(sky.sum()), "unsaturated_px": int(ok.sum()), "ratio_by_band": None}
    if ok.any():
        m = np.asarray(measured)[ok][:, bbl].astype(np.float64).mean(axis=0)
        s = np.asarray(synthetic)[ok][:, bbl].astype(np.float64).mean(axis=0)
        out["ratio_by_band"] = (m / np.where(s != 0, s, np.nan)).tolist()
    return out


@dataclass(frozen=True)
class SamplingError:
    """The twin's own Monte-Carlo sampling error, measured by renders with other draws.

    ``pixel_variance`` ``(lines, samples)`` [counts^2, mean over the good bands] and ``band_shape`` (its band
    covariance per unit) whiten the attribution; ``floor_variance_rad2`` [(W m-2 sr-1 um-1)^2] is its mean
    over the open lines and good bands, the part of the error floor that the twin's sampling sets."""

    pixel_variance: np.ndarray
    band_shape: np.ndarray
    floor_variance_rad2: float
    median_over_noise: float
    p90_over_noise: float


#: Open lines of the draws taken at a time: the deviations of every draw are made in float64 one block at a time.
SAMPLING_BLOCK_LINES = 64


def sampling_error(draws: list[np.ndarray], open_lines: np.ndarray, image_shape: tuple[int, int],
                   gain: np.ndarray, bbl: np.ndarray, noise_covariance: np.ndarray,
                   valid: np.ndarray | None = None) -> SamplingError:
    """The sampling error of one render from k + 1 renders of the open lines with other draws
    (``draws``: each ``(open lines, samples, bands)`` [W m-2 sr-1 um-1], as the counts see them; float32 will do).
    ``valid`` ``(lines, samples)``: the pixels the floor's variance is the mean over, those
    :func:`radiance_error` is taken over (default all), so that an error and its floor speak of the same pixels.

    The spread of the draws at a pixel is one render's sampling variance, which the residual against the world
    carries beyond the noise (the world itself is not sampled); its band shape is the difference of
    neighbouring materials' spectra, nothing like the noise's."""
    k = len(draws)
    g = np.asarray(gain, float)
    n_open, bands = draws[0].shape[0], draws[0].shape[-1]
    shape = np.zeros((bands, bands))
    v_open = np.zeros(draws[0].shape[:2])
    floor_sum, count = 0.0, 0
    use = (np.ones(image_shape, bool) if valid is None else np.asarray(valid, bool))[np.asarray(open_lines, bool)]
    for lo in range(0, n_open, SAMPLING_BLOCK_LINES):
        stack = np.stack([np.asarray(d[lo:lo + SAMPLING_BLOCK_LINES], np.float64) for d in draws])
        dev_rad = (stack - stack.mean(axis=0)) * np.sqrt(k / (k - 1))  # one render's error each
        e = dev_rad / g                                                 # [counts]
        flat = e.reshape(-1, bands)
        shape += flat.T @ flat
        v_open[lo:lo + SAMPLING_BLOCK_LINES] = (e[..., bbl] ** 2).mean(axis=(0, 3))
        here = use[lo:lo + SAMPLING_BLOCK_LINES]
        floor_sum += float((dev_rad[:, here][..., bbl] ** 2).sum())
        count += dev_rad[:, here][..., bbl].size
    shape /= k * v_open.size
    unit = float(np.diag(shape)[bbl].mean())
    v = np.zeros(image_shape)
    v[open_lines] = v_open
    # Still few draws a pixel: pool over the pixel's neighbours too (edges share their fate).
    v = ndimage.uniform_filter(v, size=3)
    noise = float(np.diag(noise_covariance)[bbl].mean())
    return SamplingError(v, shape / max(unit, 1e-12), floor_sum / max(count, 1),
                         float(np.median(v[open_lines]) / noise), float(np.percentile(v[open_lines], 90) / noise))


def error_floor(noise_covariance: np.ndarray, gain: np.ndarray, sampling: SamplingError, bbl: np.ndarray) -> dict:
    """The RMS error [W m-2 sr-1 um-1] a perfect model would still leave against this record: the measured
    and the twin's noise (each the dark lines' band variance ``noise_covariance`` [counts^2], times the gain
    squared) and the twin's own sampling error; the same pixels and bands as :func:`radiance_error`."""
    g = np.asarray(gain, float)[bbl]
    noise2 = float(np.mean(2.0 * np.diag(noise_covariance)[bbl] * g ** 2))
    return {"rms": float(np.sqrt(noise2 + sampling.floor_variance_rad2)), "noise_rms": float(np.sqrt(noise2)),
            "sampling_rms": float(np.sqrt(sampling.floor_variance_rad2)),
            "meaning": "the measured and the twin's noise (the dark lines' covariance) and the twin's own sampling "
                       "error (a second render with other draws); what no fitted effect can remove"}
