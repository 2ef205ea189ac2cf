"""``microscene``: the one command-line interface.

Each subcommand lives in its own controller module exposing
``add_arguments(parser)`` and ``main(args) -> int``; this file only wires them.
Errors a person can act on are printed as one line (``microscene <cmd>: ...``)
with a non-zero exit, never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

from controller.config import ConfigError

#: subcommand -> (module implementing it, one-line help)
SUBCOMMANDS = {
    "demo": ("controller.demo", "emulated hourly collection, synthetic twin, validation and the closed loop"),
    "emulate": ("controller.emulate", "run device emulators (turntable, shutter, weather, spectrometer, all)"),
    "collect": ("controller.collect", "run one collection now"),
    "schedule": ("controller.schedule", "run the hourly collection and 5-minute weather jobs"),
    "tui": ("controller.tui", "operator terminal UI attached to the running engine"),
    "render": ("controller.render", "render a record's synthetic twin"),
    "calibrate": ("controller.calibrate", "calibrate a record's measured (and synthetic) raw counts"),
    "validate": ("controller.validate", "compare measured and synthetic: metrics.json and report.html"),
    "loop": ("controller.loop", "close the loop: find, fit and add the effect the model lacks"),
    "check": ("controller.check", "check a collection record and print its summary"),
}


class NotBuilt(Exception):
    pass


def _load(name: str):
    module, _ = SUBCOMMANDS[name]
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name == module:
            return None
        raise
    return mod if hasattr(mod, "main") else None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="microscene", description="Hourly collection with a line-scanning imaging "
                                "spectrometer, its synthetic twin, validation and the closed loop.")
    sub = p.add_subparsers(dest="command", metavar="{" + ",".join(SUBCOMMANDS) + "}")
    for name, (_, help_) in SUBCOMMANDS.items():
        sp = sub.add_parser(name, help=help_, description=help_)
        mod = _load(name)
        if mod is not None and hasattr(mod, "add_arguments"):
            mod.add_arguments(sp)
        else:
            sp.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    mod = _load(args.command)
    if mod is None:
        print(f"microscene {args.command}: not built yet: {SUBCOMMANDS[args.command][1]}", file=sys.stderr)
        return 2
    try:
        return int(mod.main(args) or 0)
    except ConfigError as e:
        print(f"microscene {args.command}: bad configuration: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"microscene {args.command}: interrupted", file=sys.stderr)
        return 130


def print_json(obj) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


if __name__ == "__main__":
    sys.exit(main())
