"""Development entry until ``microscene emulate`` is wired:
``python -m drivers.emulators <turntable|shutter|weather|spectrometer|all> [--json] [--seed N] [--fault D:K[=P]]``.
"""

import argparse
import sys

from controller.config import config_path, load  # the CLI's loader; drivers themselves read no files

from .launcher import load_configs, serve

p = argparse.ArgumentParser(prog="python -m drivers.emulators")
p.add_argument("device", choices=["turntable", "shutter", "weather", "spectrometer", "all"])
p.add_argument("--json", action="store_true")
p.add_argument("--seed", type=int, default=0)
p.add_argument("--fault", action="append", default=[])
a = p.parse_args()
sys.exit(serve(a.device, load_configs(load, config_path("devices")), json_out=a.json, seed=a.seed, faults=a.fault))
