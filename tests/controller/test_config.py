"""Typed configuration: the shipped files load; every class of bad config gives one line naming file and key."""

from __future__ import annotations

import pytest

from controller.config import ConfigError, config_path, load
from sim.instrument import Instrument
from sim.site import Site


def test_shipped_site_and_sensor_load():
    site = load(config_path("site", "microscene.toml"), Site)
    assert site.latitude_deg == pytest.approx(43.0844) and site.timezone == "America/New_York"
    misi = load(config_path("sensors", "misi.toml"), Instrument)
    assert (misi.pixels_per_line, misi.lines_per_scan, misi.line_rate_hz, misi.bands) == (800, 1600, 20.0, 70)
    assert (misi.dark_lines_start, misi.dark_lines_end, misi.sweep_deg) == (50, 50, 90.0)
    vis, nir = misi.good_bands("vis"), misi.good_bands("nir")
    assert vis.sum() == 28 and nir.sum() == 15 and not (vis & nir).any()
    c = misi.band_center_nm
    assert min(c[i] for i in vis.nonzero()[0]) >= 400 and max(c[i] for i in vis.nonzero()[0]) <= 700
    assert min(c[i] for i in nir.nonzero()[0]) >= 730 and max(c[i] for i in nir.nonzero()[0]) <= 990
    assert (misi.psf_sigma_x_px, misi.psf_sigma_y_px) == (0.871707, 0.864910)
    assert misi.angular_velocity_deg_s == pytest.approx(90 / 1600 * 20)


SITE = 'name = "x"\nlatitude_deg = 43.0\nlongitude_deg = -77.0\nelevation_m = 100.0\n'


@pytest.mark.parametrize("text, key, words", [
    (SITE + "colour = 3\n", "colour", "unknown key"),
    (SITE.replace("43.0", '"north"'), "latitude_deg", "expected a number"),
    (SITE.replace("43.0", "123.0"), "latitude_deg", "above the maximum"),
    (SITE.replace('name = "x"\n', ""), "name", "missing required key"),
    (SITE + 'timezone = "Mars/Olympus"\n', "timezone", "unknown time zone"),
    (SITE + "latitude_deg = 3\n", "", "not valid TOML"),
])
def test_bad_config_one_line(tmp_path, text, key, words):
    p = tmp_path / "site.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load(p, Site)
    msg = str(e.value)
    assert "\n" not in msg.strip() and msg.startswith(str(p)) and words in msg
    assert e.value.key == key


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load(tmp_path / "nope.toml", Site)


def test_sensor_cross_field_checks(tmp_path):
    text = config_path("sensors", "misi.toml").read_text().replace("gain = [0.", "gain = [0.1, 0.")
    p = tmp_path / "misi.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load(p, Instrument)
    assert e.value.key == "gain" and "71 values for 70 bands" in str(e.value)
