"""A truth world is lit by one irradiance over its scan, so the emulated sky it is collected under is clear."""

import argparse

from controller import emulate
from controller.collection.collect import device_configs, station_configs
from controller.config import config_path


def _args(**kw):
    base = dict(quick=False, emulated=True, truth=None, seed=5, emulated_time=None, full=True)
    return argparse.Namespace(**{**base, **kw})


def test_a_full_size_truth_world_is_collected_under_a_clear_sky():
    cfgs = device_configs()
    assert cfgs.weather.emulator.cloudiness > 0          # the site's own weather has passing clouds
    got = station_configs(_args(truth=config_path("truth", "thesis.toml")), cfgs).weather.emulator
    assert got.cloudiness == 0.0 and got.rain_events_per_day == 0.0


def test_without_a_truth_world_the_full_size_keeps_its_weather():
    cfgs = device_configs()
    assert station_configs(_args(), cfgs) is cfgs
    assert station_configs(_args(emulated=False, truth=config_path("truth", "thesis.toml")), cfgs) is cfgs


def test_emulate_with_a_truth_world_runs_its_weather_clear():
    cfgs, factory = emulate.emulated_world(_args(truth=config_path("truth", "thesis.toml")))
    assert factory is not None and cfgs.weather.emulator.cloudiness == 0.0
    cfgs, factory = emulate.emulated_world(_args())
    assert factory is None and cfgs.weather.emulator.cloudiness > 0
