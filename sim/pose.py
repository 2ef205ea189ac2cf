"""Sensor poses: what ``profile.prf`` stores per line, and how the mount makes them.

Convention (our PRF, a DIRSIG_PRF file: ``time X Y Z roll pitch yaw`` in
s, m, m, m, deg, deg, deg): the sensor body frame has its boresight along body
+y, body +x to its right and body +z up when all angles are 0, i.e. looking
horizontally toward scene north. ``yaw`` turns the boresight clockwise seen from
above (a scene azimuth), ``pitch`` raises it (elevation), ``roll`` turns the
body about the boresight. MISI lies on its side, so its scan mirror sweeps in
the body y-z plane (vertical); the turntable changes only ``yaw``. DIRSIG saw
the same motion as a 90 deg pitch arc of a sensor flown on its side
(thesis sec. 3.2.4, USE_SCENE_PLATFORM_ANGLES with heading +y).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Pose:
    x_m: float
    y_m: float
    z_m: float
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class Mount:
    """Where the turntable stands in the scene and how its encoder maps to azimuth."""

    position_m: tuple[float, float, float] = field(metadata={"units": "m, scene frame, aperture"})
    turntable_zero_azimuth_deg: float = field(default=0.0, metadata={"units": "deg, scene azimuth at encoder 0"})
    pitch_deg: float = field(default=0.0, metadata={"min": -90.0, "max": 90.0, "units": "deg"})
    roll_deg: float = field(default=0.0, metadata={"min": -180.0, "max": 180.0, "units": "deg"})


def mount_pose(turntable_angle_deg: float, mount: Mount) -> Pose:
    """The sensor pose when the turntable encoder reads ``turntable_angle_deg``."""
    x, y, z = mount.position_m
    yaw = (mount.turntable_zero_azimuth_deg + turntable_angle_deg) % 360.0
    return Pose(x, y, z, mount.roll_deg, mount.pitch_deg, yaw)


def rotation_matrix(roll_deg, pitch_deg, yaw_deg) -> np.ndarray:
    """Body-to-scene rotation(s) ``(..., 3, 3)``: columns are body x, y (boresight), z in the scene frame.

    R = Rz(-yaw) @ Rx(pitch) @ Ry(roll): roll about the boresight first, then
    pitch about body x, then yaw clockwise about scene +z.
    """
    r, p, w = (np.radians(np.asarray(a, float)) for a in (roll_deg, pitch_deg, yaw_deg))
    r, p, w = np.broadcast_arrays(r, p, w)
    cr, sr, cp, sp, cw, sw = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(w), np.sin(w)
    one, zero = np.ones_like(r), np.zeros_like(r)
    ry = np.stack([np.stack([cr, zero, sr], -1), np.stack([zero, one, zero], -1), np.stack([-sr, zero, cr], -1)], -2)
    rx = np.stack([np.stack([one, zero, zero], -1), np.stack([zero, cp, -sp], -1), np.stack([zero, sp, cp], -1)], -2)
    rz = np.stack([np.stack([cw, sw, zero], -1), np.stack([-sw, cw, zero], -1), np.stack([zero, zero, one], -1)], -2)
    return rz @ rx @ ry


def look_direction(azimuth_deg, elevation_deg) -> np.ndarray:
    """Unit vectors ``(..., 3)`` in the scene frame for scene azimuth (clockwise from +y) and elevation."""
    a, e = np.radians(np.asarray(azimuth_deg, float)), np.radians(np.asarray(elevation_deg, float))
    a, e = np.broadcast_arrays(a, e)
    return np.stack([np.sin(a) * np.cos(e), np.cos(a) * np.cos(e), np.sin(e)], -1)
