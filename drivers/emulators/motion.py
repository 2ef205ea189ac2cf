"""Trapezoidal motion of a stepper axis: plans as constant-acceleration phases.

A plan is a short list of :class:`Phase` (start time, position, velocity,
acceleration); the last phase holds (or cruises) forever. The turntable
emulator plans every move with these functions and publishes the plan in the
emulators' shared state, so the spectrometer evaluates the stage's *true*
position at its own line times without asking the turntable.
Units: microsteps, seconds (``time.monotonic``, system-wide on Linux).
"""

from __future__ import annotations

import math
from typing import NamedTuple


class Phase(NamedTuple):
    t: float
    x: float
    v: float
    a: float


def hold(t: float, x: float) -> list[Phase]:
    return [Phase(t, x, 0.0, 0.0)]


def evaluate(plan: list[Phase], t: float) -> tuple[float, float]:
    """Position and velocity of *plan* at time *t*."""
    k = 0
    while k + 1 < len(plan) and plan[k + 1].t <= t:
        k += 1
    p = plan[k]
    dt = max(0.0, t - p.t)
    if k + 1 < len(plan):
        dt = min(dt, plan[k + 1].t - p.t)
    return p.x + p.v * dt + 0.5 * p.a * dt * dt, p.v + p.a * dt


def end_time(plan: list[Phase]) -> float:
    """When the last phase starts (after it the axis holds or cruises)."""
    return plan[-1].t


def plan_move(t0: float, x0: float, v0: float, target: float, vmax: float, accel: float) -> list[Phase]:
    """From (x0, v0) at t0 to rest at *target*, speed limited to *vmax*, |acceleration| = *accel*."""
    d = target - x0
    if v0 != 0.0 and (math.copysign(1.0, v0) != math.copysign(1.0, d) or v0 * v0 / (2 * accel) > abs(d)):
        # Moving away from the target, or too fast to stop before it: stop first.
        ts = abs(v0) / accel
        stop = Phase(t0, x0, v0, -math.copysign(accel, v0))
        return [stop] + plan_move(t0 + ts, x0 + 0.5 * v0 * ts, 0.0, target, vmax, accel)
    if d == 0.0:
        return hold(t0, target)
    s = math.copysign(1.0, d)
    dist, u0 = abs(d), abs(v0)
    vp = min(vmax, math.sqrt(accel * dist + 0.5 * u0 * u0))
    t1 = abs(vp - u0) / accel
    d1 = 0.5 * (u0 + vp) * t1
    t3 = vp / accel
    d3 = 0.5 * vp * t3
    d2 = max(0.0, dist - d1 - d3)
    t2 = d2 / vp if vp > 0 else 0.0
    plan = []
    if t1 > 0:
        plan.append(Phase(t0, x0, s * u0, s * math.copysign(accel, vp - u0)))
    if t2 > 0:
        plan.append(Phase(t0 + t1, x0 + s * d1, s * vp, 0.0))
    plan.append(Phase(t0 + t1 + t2, x0 + s * (d1 + d2), s * vp, -s * accel))
    plan.append(Phase(t0 + t1 + t2 + t3, target, 0.0, 0.0))
    return plan


def plan_stop(t0: float, x0: float, v0: float, accel: float) -> list[Phase]:
    """Decelerate to rest from (x0, v0)."""
    if v0 == 0.0:
        return hold(t0, x0)
    ts = abs(v0) / accel
    return [Phase(t0, x0, v0, -math.copysign(accel, v0)), Phase(t0 + ts, x0 + 0.5 * v0 * ts, 0.0, 0.0)]
