"""State the emulators share: the turntable's motion plan, the shutter blade,
the emulated world's clock, and the fault each emulator is told to play.

The launcher creates one ``multiprocessing.shared_memory`` block and hands
its name to every emulator process. The turntable publishes its plan (see
:mod:`drivers.emulators.motion`) under a sequence lock, the shutter its blade
state; the spectrometer reads both at each line, so its counts follow the
*true* angle and shutter, never what the controller believes. The fault table
is the emulators' control channel: :meth:`SharedState.set_fault` from any
process takes effect at the emulator's next command (or within ~20 ms).
"""

from __future__ import annotations

import time
from multiprocessing import shared_memory

import numpy as np

from .motion import Phase, evaluate

DEVICES = ("turntable", "shutter", "weather", "spectrometer")

#: Fault kinds; which apply to which device is in FAULTS_BY_DEVICE.
FAULT_KINDS = ("none", "drop", "mute", "slow", "corrupt", "stall", "encoder", "limit",
               "interlock", "exception", "invalid", "frame_drop")
_COMMON = ("drop", "mute", "slow", "corrupt")
FAULTS_BY_DEVICE = {
    "turntable": _COMMON + ("stall", "encoder", "limit"),
    "shutter": _COMMON + ("interlock",),
    "weather": _COMMON + ("exception", "invalid"),
    "spectrometer": _COMMON + ("frame_drop",),
}
#: Parameter used when a fault is given without one.
FAULT_DEFAULTS = {"slow": 0.5, "exception": 4.0, "frame_drop": 50.0}

_MAX_PHASES = 6
_SIZE = 4096


def parse_fault(spec: str) -> tuple[str, str, float]:
    """``device:kind[=param]`` -> (device, kind, param); raises ValueError with the reason."""
    dev, sep, rest = spec.partition(":")
    if not sep or dev not in DEVICES:
        raise ValueError(f"fault {spec!r}: expected DEVICE:KIND[=PARAM] with DEVICE one of {', '.join(DEVICES)}")
    kind, _, param = rest.partition("=")
    if kind not in FAULTS_BY_DEVICE[dev]:
        raise ValueError(f"fault {spec!r}: {dev} takes one of {', '.join(FAULTS_BY_DEVICE[dev])}")
    try:
        value = float(param) if param else FAULT_DEFAULTS.get(kind, 0.0)
    except ValueError:
        raise ValueError(f"fault {spec!r}: parameter {param!r} is not a number") from None
    return dev, kind, value


class SharedState:
    """A view on the shared block. Create it with :meth:`create`, open it elsewhere with :meth:`attach`."""

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool):
        self._shm, self._owner = shm, owner
        buf = shm.buf
        self._u = np.ndarray((16,), np.uint64, buf, offset=0)
        self._f = np.ndarray((64,), np.float64, buf, offset=128)
        self._fault_kind = np.ndarray((len(DEVICES),), np.uint64, buf, offset=1024)
        self._fault_param = np.ndarray((len(DEVICES),), np.float64, buf, offset=1088)
        self._fault_gen = np.ndarray((len(DEVICES),), np.uint64, buf, offset=1152)
        self._clock = np.ndarray((1,), np.float64, buf, offset=1280)

    @classmethod
    def create(cls) -> "SharedState":
        shm = shared_memory.SharedMemory(create=True, size=_SIZE)
        shm.buf[:_SIZE] = bytes(_SIZE)
        st = cls(shm, True)
        st.publish_plan([Phase(time.monotonic(), 0.0, 0.0, 0.0)], 1.0)
        return st

    @classmethod
    def attach(cls, name: str) -> "SharedState":
        # Spawned children share the launcher's resource tracker, which unlinks the
        # block only if the launcher dies without doing so itself.
        return cls(shared_memory.SharedMemory(name=name), False)

    @property
    def name(self) -> str:
        return self._shm.name

    def close(self) -> None:
        for a in ("_u", "_f", "_fault_kind", "_fault_param", "_fault_gen", "_clock"):
            setattr(self, a, None)
        self._shm.close()
        if self._owner:
            self._shm.unlink()

    # turntable ------------------------------------------------------------
    def publish_plan(self, plan: list[Phase], microsteps_per_deg: float) -> None:
        plan = plan[-_MAX_PHASES:]
        self._u[0] += 1  # odd: writing
        self._f[0] = len(plan)
        self._f[1] = microsteps_per_deg
        for k, p in enumerate(plan):
            self._f[2 + 4 * k: 6 + 4 * k] = p
        self._u[0] += 1

    def read_plan(self) -> tuple[list[Phase], float]:
        while True:
            s0 = int(self._u[0])
            if s0 % 2 == 0:
                n = int(self._f[0])
                per = float(self._f[1])
                vals = self._f[2: 2 + 4 * n].copy()
                if int(self._u[0]) == s0:
                    return [Phase(*map(float, vals[4 * k: 4 * k + 4])) for k in range(n)], per
            time.sleep(0)

    def true_angle_deg(self, t: float | None = None) -> float:
        """The stage's true angle at monotonic time *t* (now if None)."""
        plan, per = self.read_plan()
        x, _ = evaluate(plan, time.monotonic() if t is None else t)
        return x / per

    # shutter --------------------------------------------------------------
    @property
    def shutter_open(self) -> bool:
        return bool(self._u[1])

    @shutter_open.setter
    def shutter_open(self, value: bool) -> None:
        self._u[1] = 1 if value else 0

    # the world's clock ----------------------------------------------------
    @property
    def clock_offset_s(self) -> float:
        """The emulated world's UTC minus the host's [s] (0: the host's own clock)."""
        return float(self._clock[0])

    @clock_offset_s.setter
    def clock_offset_s(self, value: float) -> None:
        self._clock[0] = float(value)

    def world_time(self, t_monotonic: float | None = None) -> float:
        """The world's UTC [s since the epoch] at host monotonic time *t_monotonic* (now if None)."""
        now_m, now_w = time.monotonic(), time.time()
        return now_w + ((now_m if t_monotonic is None else t_monotonic) - now_m) + self.clock_offset_s

    # faults ---------------------------------------------------------------
    def set_fault(self, device: str, kind: str, param: float | None = None) -> None:
        i = DEVICES.index(device)
        if kind != "none" and kind not in FAULTS_BY_DEVICE[device]:
            raise ValueError(f"{device} has no fault {kind!r} (has {', '.join(FAULTS_BY_DEVICE[device])})")
        self._fault_param[i] = FAULT_DEFAULTS.get(kind, 0.0) if param is None else param
        self._fault_kind[i] = FAULT_KINDS.index(kind)
        self._fault_gen[i] += 1

    def clear_fault(self, device: str) -> None:
        self.set_fault(device, "none")

    def fault(self, device: str) -> tuple[str, float]:
        i = DEVICES.index(device)
        return FAULT_KINDS[int(self._fault_kind[i])], float(self._fault_param[i])

    def fault_generation(self, device: str) -> int:
        return int(self._fault_gen[DEVICES.index(device)])
