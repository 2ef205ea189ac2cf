"""Test doubles of the device interfaces (drivers/base.py), in-process, for the engine's and the
plan's unit tests only. End-to-end tests use the real drivers against the emulators."""

from __future__ import annotations

import asyncio
import time

import numpy as np

from drivers import base


class DoubleTurntable(base.Turntable):
    def __init__(self):
        self.p0, self.t0, self.v = 0.0, time.monotonic(), 0.0
        self.lost = False
        self.calls: list[str] = []

    def _pos(self):
        return self.p0 + self.v * (time.monotonic() - self.t0)

    def _check(self):
        if self.lost:
            raise base.DeviceTimeout("turntable", "no reply in 0.1 s")

    async def connect(self, timeout=None): ...
    async def close(self): ...

    async def identity(self, timeout=None):
        self._check()
        return base.Identity("turntable", "double", "0", "0", "double")

    async def home(self, timeout=None):
        self._check(); self.calls.append("home"); self.p0, self.t0, self.v = 0.0, time.monotonic(), 0.0

    async def move_abs_deg(self, angle_deg, *, wait=True, timeout=None):
        self._check(); self.calls.append(f"move {angle_deg:g}")
        await asyncio.sleep(0.01)
        self.p0, self.t0, self.v = angle_deg, time.monotonic(), 0.0

    async def fly(self, velocity_deg_s, timeout=None):
        self._check(); self.calls.append("fly")
        self.p0, self.t0, self.v = self._pos(), time.monotonic(), velocity_deg_s

    async def stop(self, timeout=None):
        self._check(); self.calls.append("stop")
        self.p0, self.t0, self.v = self._pos(), time.monotonic(), 0.0

    async def position_deg(self, timeout=None):
        self._check()
        await asyncio.sleep(0.001)
        return self._pos()

    async def is_busy(self, timeout=None):
        self._check()
        return self.v != 0.0


class DoubleShutter(base.Shutter):
    def __init__(self):
        self.opened = False
        self.calls: list[str] = []

    async def connect(self, timeout=None): ...
    async def close(self): ...

    async def identity(self, timeout=None):
        return base.Identity("shutter", "double", "0", "0", "double")

    async def open(self, timeout=None):
        self.calls.append("open"); self.opened = True

    async def shut(self, timeout=None):
        self.calls.append("shut"); self.opened = False

    async def is_open(self, timeout=None):
        return self.opened


class DoubleWeather(base.WeatherStation):
    def __init__(self):
        self.obs = {"outTemp": 20.0, "outHumidity": 50.0, "pressure": 1005.0, "windSpeed": 2.0, "windGust": 3.0,
                    "windDir": 90.0, "rain": 0.0, "rainRate": 0.0, "radiation": 500.0}
        self.lost = False

    async def connect(self, timeout=None): ...
    async def close(self): ...

    async def identity(self, timeout=None):
        return base.Identity("weather", "double", "0", "0", "double")

    async def read(self, timeout=None):
        if self.lost:
            raise base.DeviceTimeout("weather", "no reply")
        return dict(self.obs)


class DoubleSpectrometer(base.Spectrometer):
    def __init__(self, shutter: DoubleShutter, *, lose_after: int | None = None):
        self.shutter, self.lose_after = shutter, lose_after
        self.running = False
        self.calls: list[str] = []

    async def connect(self, timeout=None): ...
    async def close(self): ...

    async def identity(self, timeout=None):
        return base.Identity("spectrometer", "double", "0", "0", "double")

    async def configure(self, *, bands, pixels, line_period_s, integration_s, timeout=None):
        self.bands, self.pixels, self.period = bands, pixels, line_period_s

    async def arm(self, timeout=None): self.calls.append("arm")

    async def start(self, timeout=None):
        self.calls.append("start"); self.running, self.t0 = True, time.monotonic()

    async def stop(self, timeout=None):
        self.calls.append("stop"); self.running = False

    async def frames(self, timeout=None):
        rng = np.random.default_rng(0)
        i = 0
        while self.running:
            t = self.t0 + i * self.period
            await asyncio.sleep(max(0.0, t - time.monotonic()))
            if self.lose_after is not None and i >= self.lose_after:
                raise base.DeviceTimeout("spectrometer", f"no line in {timeout} s")
            closed = not self.shutter.opened
            level = 190 if closed else 900
            counts = (level + rng.normal(0, 2, (self.pixels, self.bands))).astype(np.uint16)
            yield base.LineFrame(i, t, closed, counts)
            i += 1
