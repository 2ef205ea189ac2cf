"""``microscene emulate <device|all> [--json] [--seed N] [--fault DEV:KIND[=P]]... [--truth FILE]``.

Starts the protocol-level emulators (each its own process, bound to 127.0.0.1
or a pty), prints their addresses (with ``--json`` one JSON line) and serves
until SIGTERM / SIGINT. With ``--truth`` the spectrometer images the emulated
truth world holding that profile's effects; without it, a deterministic pattern.
"""

from __future__ import annotations

from pathlib import Path

from controller.config import config_path, load

DEVICES = ("turntable", "shutter", "weather", "spectrometer", "all")


def add_arguments(p) -> None:
    p.add_argument("device", choices=DEVICES, help="which emulator to run (all: the four, sharing one state)")
    p.add_argument("--json", action="store_true", help="print the addresses as one JSON line")
    p.add_argument("--seed", type=int, default=0, help="seed of the weather model and the sensor noise")
    p.add_argument("--fault", action="append", default=[], metavar="DEV:KIND[=P]",
                   help="a fault active from the start, e.g. turntable:stall, weather:exception=2, spectrometer:frame_drop=5")
    p.add_argument("--truth", type=Path, default=None, help="truth profile TOML (configs/truth/*.toml)")


def device_configs():
    from drivers.emulators.launcher import load_configs

    return load_configs(load, config_path("devices"))


def scene_source_factory(truth: Path | None, seed: int):
    """The spectrometer's scene source: the truth world for a profile, else the emulator's pattern."""
    if truth is None:
        return None
    from controller.truth import truth_source_factory

    return truth_source_factory(truth, seed=seed)


def main(args) -> int:
    from drivers.emulators.launcher import serve

    return serve(args.device, device_configs(), json_out=args.json, seed=args.seed, faults=args.fault,
                 scene_source_factory=scene_source_factory(args.truth, args.seed))
