"""Where the sun is: NREL SPA through pvlib, and its direction in the scene frame.

Reda & Andreas (2004), "Solar position algorithm for solar radiation
applications", Solar Energy 76, 577-589, as ``pvlib.solarposition`` implements
it (``method='nrel_numpy'``). The apparent zenith includes SPA's refraction
correction for the given pressure and temperature; the defaults (the standard
pressure at the site's elevation, 12 degC) are pvlib's, and reproduce the
thesis's ``SUN_ANGLES`` zenith 53.318 deg for 28 Aug 2003 10:00 EDT.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass

import numpy as np
import pandas as pd
import pvlib

from sim.pose import look_direction
from sim.site import Site, true_to_scene_azimuth_deg


@dataclass(frozen=True)
class SolarPosition:
    """Sun angles [deg]: scalars for one time, arrays for several.

    ``zenith_deg`` and ``elevation_deg`` are apparent (refraction-corrected);
    ``true_zenith_deg`` is geometric; ``azimuth_deg`` is clockwise from true north.
    """

    zenith_deg: float | np.ndarray
    azimuth_deg: float | np.ndarray
    elevation_deg: float | np.ndarray
    true_zenith_deg: float | np.ndarray


def _as_utc_index(when) -> tuple[pd.DatetimeIndex, bool]:
    """A UTC DatetimeIndex and whether ``when`` was a single instant.

    Aware datetimes (or sequences of them) are converted; numpy ``datetime64``
    values carry no zone and are taken as UTC. A naive ``datetime`` is refused:
    guessing its zone would shift the sun by hours.
    """
    if isinstance(when, np.ndarray) and when.dtype.kind == "M":
        return pd.DatetimeIndex(when.astype("datetime64[ns]").ravel()).tz_localize("UTC"), False
    scalar = isinstance(when, (dt.datetime, np.datetime64))
    items = [when] if scalar else list(when)
    if not items:
        raise ValueError("when: no times given")
    out = []
    for t in items:
        if isinstance(t, np.datetime64):
            out.append(pd.Timestamp(t).tz_localize("UTC"))
        elif isinstance(t, dt.datetime):
            if t.tzinfo is None or t.tzinfo.utcoffset(t) is None:
                raise ValueError(f"when: {t.isoformat()} has no time zone (give an aware datetime or UTC datetime64)")
            out.append(pd.Timestamp(t).tz_convert("UTC"))
        else:
            raise ValueError(f"when: {t!r} is not a datetime")
    return pd.DatetimeIndex(out), scalar


def solar_position(when, latitude_deg: float, longitude_deg: float, elevation_m: float = 0.0, *,
                   pressure_hpa: float | None = None, temperature_c: float = 12.0) -> SolarPosition:
    """Sun position by NREL SPA for aware datetime(s) or UTC ``datetime64`` value(s).

    ``longitude_deg`` is east-positive. ``pressure_hpa`` and ``temperature_c``
    only enter the refraction correction; ``pressure_hpa`` defaults to the
    standard atmosphere at ``elevation_m`` (``pvlib.atmosphere.alt2pres``).
    """
    index, scalar = _as_utc_index(when)
    pressure_pa = pvlib.atmosphere.alt2pres(elevation_m) if pressure_hpa is None else 100.0 * pressure_hpa
    sp = pvlib.solarposition.get_solarposition(index, latitude_deg, longitude_deg, altitude=elevation_m,
                                               pressure=pressure_pa, temperature=temperature_c,
                                               method="nrel_numpy")
    cols = [sp[k].to_numpy(float) for k in ("apparent_zenith", "azimuth", "apparent_elevation", "zenith")]
    if scalar:
        cols = [float(c[0]) for c in cols]
    return SolarPosition(*cols)


def solar_position_at_site(when, site: Site, *, pressure_hpa: float | None = None,
                           temperature_c: float = 12.0) -> SolarPosition:
    """``solar_position`` at a configured site."""
    return solar_position(when, site.latitude_deg, site.longitude_deg, site.elevation_m,
                          pressure_hpa=pressure_hpa, temperature_c=temperature_c)


def sun_direction_scene(zenith_deg, azimuth_deg, site: Site) -> np.ndarray:
    """Unit vector(s) ``(..., 3)`` toward the sun in the scene frame.

    ``azimuth_deg`` is true (clockwise from north); the scene azimuth is
    ``azimuth - site.north_azimuth_deg`` and the vector is
    ``(sin a cos e, cos a cos e, sin e)`` (``sim.pose.look_direction``).
    """
    scene_az = true_to_scene_azimuth_deg(np.asarray(azimuth_deg, float), site)
    return look_direction(scene_az, 90.0 - np.asarray(zenith_deg, float))
