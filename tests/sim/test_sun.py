"""The sun: NREL SPA against the thesis's SUN_ANGLES, and the scene-frame direction."""

import datetime as dt
from zoneinfo import ZoneInfo

import numpy as np
import pytest

from sim.site import Site
from sim.sun import solar_position, solar_position_at_site, sun_direction_scene

WHEN = dt.datetime(2003, 8, 28, 10, 0, tzinfo=ZoneInfo("America/New_York"))
RIT = (43.0844, -77.6749, 160.0)
SITE = Site("microscene", 43.0844, -77.6749, 160.0, "America/New_York", 45.99)


def test_thesis_sun_angles_at_ten():
    p = solar_position(WHEN, *RIT)
    # thesis sec. 3.2.1: SUN_ANGLES '53.318248 68.070033' (zenith, scene azimuth); SPA: 114.06 from true north
    assert abs(p.zenith_deg - 53.318248) < 0.005
    assert abs(p.azimuth_deg - 114.06) < 0.05
    assert p.elevation_deg == pytest.approx(90.0 - p.zenith_deg)
    assert p.true_zenith_deg > p.zenith_deg  # refraction lifts the apparent sun


def test_scene_direction_reproduces_the_thesis_scene_azimuth():
    p = solar_position_at_site(WHEN, SITE)
    d = sun_direction_scene(p.zenith_deg, p.azimuth_deg, SITE)
    assert np.linalg.norm(d) == pytest.approx(1.0)
    scene_az = np.degrees(np.arctan2(d[0], d[1])) % 360.0
    assert abs(scene_az - 68.070033) < 0.05
    assert np.degrees(np.arccos(d[2])) == pytest.approx(p.zenith_deg, abs=1e-9)


def test_utc_datetime64_and_arrays_agree_with_aware_datetimes():
    aware = [WHEN, WHEN + dt.timedelta(hours=8)]
    utc = np.array(["2003-08-28T14:00", "2003-08-28T22:00"], dtype="datetime64[m]")
    a, b = solar_position(aware, *RIT), solar_position(utc, *RIT)
    np.testing.assert_allclose(a.zenith_deg, b.zenith_deg, atol=1e-9)
    np.testing.assert_allclose(a.azimuth_deg, b.azimuth_deg, atol=1e-9)
    assert a.zenith_deg.shape == (2,) and 180 < a.azimuth_deg[1] < 300  # evening sun in the west
    d = sun_direction_scene(a.zenith_deg, a.azimuth_deg, SITE)
    assert d.shape == (2, 3)


def test_naive_datetime_is_refused():
    with pytest.raises(ValueError, match="no time zone"):
        solar_position(dt.datetime(2003, 8, 28, 10, 0), *RIT)
