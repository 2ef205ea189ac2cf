"""The spectrometer emulator's truth-world scene source (``sim.truth_world``).

The factory travels to the emulator process as a pickle; ``prepare()`` builds
the world (pre-renders its panorama) there before the emulator reports its
address, so no line is ever late for it. Each exposure is then imaged at the
turntable's true angle from the shared emulator state, lit by the sun of its
time on the emulated world's clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim.truth_world import TruthSpec, TruthWorld

from ..config import SpectrometerConfig


class TruthSource:
    def __init__(self, world: TruthWorld):
        self.world = world
        #: The world's time [s since the epoch, UTC]: what its panorama is lit for.
        self.t0 = float((world.spec.time_utc - np.datetime64(0, "us")) / np.timedelta64(1, "s"))

    def line(self, index: int, true_angle_deg: float, utc_time_s: float, shutter_open: bool) -> np.ndarray:
        """``utc_time_s``: when the line is exposed, on the emulated world's clock (the spec's ``time_utc`` is
        on it too)."""
        return self.world.line(index, true_angle_deg, shutter_open, t_s=utc_time_s - self.t0)


@dataclass
class TruthSourceFactory:
    spec: TruthSpec
    _world: TruthWorld | None = field(default=None, repr=False)

    #: pre-rendering takes a while: the launcher waits this long for the emulator to come up
    start_timeout_s: float = 600.0

    def prepare(self) -> None:
        if self._world is None:
            self._world = TruthWorld(self.spec)

    def __call__(self, *, bands: int, pixels: int, config: SpectrometerConfig, seed: int) -> TruthSource:
        self.prepare()
        w = self._world
        if (bands, pixels) != (w.bands, w.samples):
            raise ValueError(f"the truth world images {w.samples} pixels x {w.bands} bands, "
                             f"not the configured {pixels} x {bands}")
        return TruthSource(w)
