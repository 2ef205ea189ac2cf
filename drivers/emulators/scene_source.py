"""Where the emulated spectrometer's counts come from.

A *scene source* turns one line's circumstances -- its index, the turntable's
TRUE angle, the UTC time and whether the shutter is open -- into raw counts
``(samples, bands)`` uint16. The emulator calls it once per line in its own
process; the truth-world issue plugs in a rendered scene through the
launcher's ``scene_source_factory``. :class:`PatternSource` is the built-in
deterministic source: a pattern that moves with the angle over the bias when
the shutter is open, bias plus noise when it is closed.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ..config import SpectrometerConfig


class SceneSource(Protocol):
    def line(self, index: int, true_angle_deg: float, utc_time_s: float, shutter_open: bool) -> np.ndarray:
        """Raw counts of one line, uint16 of shape (samples, bands), exposed at ``utc_time_s`` (seconds since the
        epoch on the emulated world's clock, ``SharedState.world_time``)."""


class SceneSourceFactory(Protocol):
    def __call__(self, *, bands: int, pixels: int, config: SpectrometerConfig, seed: int) -> SceneSource: ...


class PatternSource:
    """Deterministic given the seed: bias + noise, plus (shutter open) a pattern of
    stripes along the samples that shift with the true angle, with a smooth
    spectral shape. Noise comes from a seeded bank of frames (cheap at 500+ lines/s)."""

    _BANK = 16

    def __init__(self, *, bands: int, pixels: int, config: SpectrometerConfig, seed: int):
        emu = config.emulator
        rng = np.random.default_rng(seed)
        self.bias = float(emu.bias_counts)
        self.full = float(2 ** emu.bit_depth - 1)
        self.amplitude = 0.5 * (self.full - self.bias)
        self.noise = np.rint(rng.normal(0.0, emu.noise_sigma_counts, (self._BANK, pixels, bands))).astype(np.float32)
        wl = np.linspace(0.0, 1.0, bands, dtype=np.float32)
        self.spectrum = (0.4 + 0.6 * np.exp(-((wl - 0.55) / 0.35) ** 2)).astype(np.float32)
        self.samples = np.arange(pixels, dtype=np.float32)

    def line(self, index: int, true_angle_deg: float, utc_time_s: float, shutter_open: bool) -> np.ndarray:
        out = self.noise[(index * 7) % self._BANK] + self.bias
        if shutter_open:
            stripes = 0.55 + 0.45 * np.cos(2 * np.pi * (self.samples / 80.0 + true_angle_deg / 2.0))
            out = out + self.amplitude * stripes[:, None] * self.spectrum[None, :]
        return np.clip(out, 0, self.full).astype(np.uint16)


def pattern_source(*, bands: int, pixels: int, config: SpectrometerConfig, seed: int) -> SceneSource:
    return PatternSource(bands=bands, pixels=pixels, config=config, seed=seed)
