"""``microscene emulate <device|all> [--json] [--seed N] [--fault DEV:KIND[=P]]... [--truth FILE]``.

Starts the protocol-level emulators (each its own process, bound to 127.0.0.1
or a pty), prints their addresses (with ``--json`` one JSON line) and serves
until SIGTERM / SIGINT. With ``--truth`` the spectrometer images the emulated
truth world holding that profile's effects; without it, a deterministic pattern.
"""

from __future__ import annotations

import functools
from pathlib import Path

from controller.config import config_path, load

DEVICES = ("turntable", "shutter", "weather", "spectrometer", "all")


def add_arguments(p) -> None:
    p.add_argument("device", choices=DEVICES, help="which emulator to run (all: the four, sharing one state)")
    p.add_argument("--json", action="store_true", help="print the addresses as one JSON line")
    p.add_argument("--seed", type=int, default=0, help="seed of the weather model and the sensor noise")
    p.add_argument("--fault", action="append", default=[], metavar="DEV:KIND[=P]",
                   help="a fault active from the start, e.g. turntable:stall, weather:exception=2, "
                        "spectrometer:frame_drop=5")
    p.add_argument("--truth", type=Path, default=None, help="truth profile TOML (configs/truth/*.toml)")
    p.add_argument("--full", action="store_true",
                   help="with --truth: the full MISI panorama (default: the quick sizes)")
    p.add_argument("--emulated-time", default=None, metavar="ISO|now",
                   help="the emulated world's clock at start (default: 2003-08-28T10:00-04:00)")


def device_configs():
    from drivers.emulators.launcher import load_configs

    return load_configs(load, functools.partial(config_path, "devices"))


def emulated_world(args):
    """Device configs on the emulated world's clock, and the spectrometer's scene source (None: its pattern)."""
    from controller.record import clock
    from controller.collection.collect import emulated_start, fair_weather, weather_clock

    cfgs = weather_clock(device_configs(), clock.set_emulated(emulated_start(args)))
    if args.truth is None:
        return cfgs, None
    cfgs = fair_weather(cfgs)  # the truth world is lit by one irradiance over its scan
    from controller.collection.collection_config import CollectionConfig
    from controller.collection.truth import truth_source_factory
    from sim.instrument import Instrument

    coll = load(config_path("collection", "hourly.toml"), CollectionConfig)
    inst = coll.instrument(load(config_path("sensors", "misi.toml"), Instrument), not args.full)
    return cfgs, truth_source_factory(args.truth, instrument=inst, collection=coll, quick=not args.full,
                                      device_configs=cfgs, when=clock.utcnow(), seed=args.seed)


def main(args) -> int:
    from drivers.emulators.launcher import serve

    cfgs, factory = emulated_world(args)
    return serve(args.device, cfgs, json_out=args.json, seed=args.seed, faults=args.fault,
                 scene_source_factory=factory)
