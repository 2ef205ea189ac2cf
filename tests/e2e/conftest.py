"""Collection configs for the end-to-end tests: ``configs/collection/hourly.toml`` itself, with its
``[quick]`` table (the last one in the file) replaced by a smaller view, so the tests follow the hourly
config as it changes."""

from __future__ import annotations

from pathlib import Path

import pytest

from controller.config import config_path

#: 64 lines + 2 x 12 dark lines at 20 Hz, 40 pixels a line, looking at the shed, the tarps and the panels.
TINY = {"pixels_per_line": 40, "lines_per_scan": 64, "sweep_deg": 12.0, "scan_angle_start_deg": -18.0,
        "dark_lines": 12, "start_angle_deg": 38.0}
#: The same, looking down at the near field where the truth world's rock lies (thesis sec. 4.5).
ROCK = {**TINY, "scan_angle_start_deg": -33.0, "start_angle_deg": 50.0}


def write_collection_config(path: Path, quick: dict) -> Path:
    head, sep, _ = config_path("collection", "hourly.toml").read_text().partition("\n[quick]\n")
    assert sep, "configs/collection/hourly.toml has no [quick] table"
    path.write_text(head + sep + "".join(f"{k} = {v!r}\n" for k, v in quick.items()))
    return path


@pytest.fixture(scope="session")
def tiny_config(tmp_path_factory) -> Path:
    return write_collection_config(tmp_path_factory.mktemp("configs") / "tiny_collection.toml", TINY)


@pytest.fixture(scope="session")
def rock_config(tmp_path_factory) -> Path:
    return write_collection_config(tmp_path_factory.mktemp("configs") / "rock_collection.toml", ROCK)
