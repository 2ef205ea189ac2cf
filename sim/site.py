"""The test site: where it is and how the scene frame is oriented.

Convention (stated once for the whole ``sim`` package): the scene frame is
ENU-like, +x "scene east", +y "scene north", +z up, metres, origin at the shed
door handle at ground level. ``north_azimuth_deg`` is the true azimuth
(clockwise from true north) of the scene's +y axis; a true azimuth A maps to
the scene azimuth A - north_azimuth_deg.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Site:
    name: str
    latitude_deg: float = field(metadata={"min": -90.0, "max": 90.0, "units": "deg"})
    longitude_deg: float = field(metadata={"min": -180.0, "max": 180.0, "units": "deg, east positive"})
    elevation_m: float = field(metadata={"min": -500.0, "max": 9000.0, "units": "m above sea level"})
    timezone: str = "UTC"
    north_azimuth_deg: float = field(default=0.0, metadata={"min": -360.0, "max": 360.0, "units": "deg"})

    def __post_init__(self):
        from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

        try:
            ZoneInfo(self.timezone)
        except (ZoneInfoNotFoundError, ValueError):
            raise ValueError(f"timezone: unknown time zone {self.timezone!r}") from None


def true_to_scene_azimuth_deg(azimuth_true_deg, site: Site):
    """Scene-frame azimuth [deg, clockwise from scene +y] of a true azimuth."""
    return (azimuth_true_deg - site.north_azimuth_deg) % 360.0
