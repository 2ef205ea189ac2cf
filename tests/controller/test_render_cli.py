"""``microscene render`` on records a user might hand it: a good one (the twin has the record's shape, the
same bits with 1 and 2 workers), and bad ones (one clear line naming the file, nothing written)."""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from spectral import envi as spy_envi

from controller.record import envi
from controller.collection.collection_config import CollectionConfig
from controller.config import config_path, load
from controller.record.records import RecordWriter
from sim.instrument import Instrument
from sim.pose import mount_pose
from sim.site import Site
from tests.conftest import microscene

ROOT = Path(__file__).resolve().parents[2]
T0 = dt.datetime(2003, 8, 28, 14, 0, tzinfo=dt.timezone.utc)


def make_record(folder: Path, *, lines=20, dark=6, samples=16) -> Path:
    site = load(config_path("site", "microscene.toml"), Site)
    coll = load(config_path("collection", "hourly.toml"), CollectionConfig)
    inst = load(config_path("sensors", "misi.toml"), Instrument).scaled(
        pixels_per_line=samples, lines_per_scan=lines, sweep_deg=lines * 0.2, scan_angle_start_deg=-20.0,
        dark_lines=dark)
    mount = coll.mount.mount(site)
    rng = np.random.default_rng(0)
    w = RecordWriter(folder, samples=samples, bands=inst.bands, wavelength_nm=inst.band_center_nm,
                     fwhm_nm=inst.band_fwhm_nm, bbl=inst.good_bands("all"),
                     start_doc={"site": dataclasses.asdict(site), "instrument": dataclasses.asdict(inst),
                                "mount": dataclasses.asdict(mount), "seed": 3})
    n = inst.total_lines
    for i in range(n):
        closed = i < dark or i >= n - dark
        angle = 40.0 + (i - dark) * inst.ifov_deg
        counts = rng.normal(inst.bias_counts, 2.0, (samples, inst.bands)) + (0 if closed else 300)
        w.append_line(counts.astype(np.uint16), utc=T0 + dt.timedelta(seconds=i / inst.line_rate_hz),
                      angle_deg=angle, shutter="closed" if closed else "open", pose=mount_pose(angle, mount))
    w.append_met({"dateTime": int(T0.timestamp()), "interval": 5, "outTemp": 22.0, "outHumidity": 55.0,
                  "pressure": 1001.0, "radiation": 600.0})
    w.close("success")
    return folder


def render(rec, *extra):
    return microscene("render", rec, *extra, timeout=600)


def test_twin_has_the_record_shape_and_the_same_bits_with_one_and_two_workers(tmp_path):
    a = make_record(tmp_path / "a")
    b = tmp_path / "b"
    shutil.copytree(a, b)
    assert render(a, "--workers", "1").returncode == 0
    r = render(b, "--workers", "2")
    assert r.returncode == 0, r.stderr
    raw = spy_envi.open(str(a / "raw.hdr"))
    s1, s2 = spy_envi.open(str(a / "sim" / "raw.hdr")).load(), spy_envi.open(str(b / "sim" / "raw.hdr")).load()
    assert s1.shape == raw.shape
    np.testing.assert_array_equal(np.asarray(s1), np.asarray(s2))
    truth = json.loads((a / "sim" / "truth.json").read_text())
    assert "grass_canopy" in truth["materials"].values()
    for img in ("material", "object", "shadow", "sky_view", "range_m", "radiance"):
        assert spy_envi.open(str(a / "sim" / f"{img}.hdr")).shape[:2] == raw.shape[:2]


def test_the_loops_renders_in_memory_are_the_twins_radiance_bit_for_bit(tmp_path):
    """The loop's renders with other draws are made in memory, radiance alone, on threads: with the twin's own
    seed they are the radiance ``microscene render`` writes."""
    from controller.processing import render as render_step
    from controller.record.records import read_record

    rec = make_record(tmp_path / "a")
    assert render(rec, "--workers", "2").returncode == 0
    ctx = render_step.build_context(read_record(rec))
    written = np.asarray(envi.open_cube(rec / "sim" / "radiance.hdr"))
    for workers in (1, 2):
        np.testing.assert_array_equal(render_step.render_radiance(ctx, workers=workers), written)
    other = render_step.render_radiance(dataclasses.replace(ctx, seed=ctx.seed + 1), workers=2)
    assert not np.array_equal(other, written) and other.dtype == np.float32


def test_with_the_sky_cache_the_twin_has_the_same_bits_with_one_and_two_workers_cold_or_warm(tmp_path):
    # Two sites (a record's cache is its site folder's): each casts its texels cold, one in this process, one
    # on two local workers that write their lines straight into the twin's files; then the second renders again
    # from the cache it wrote.
    a, b = make_record(tmp_path / "site1" / "rec"), tmp_path / "site2" / "rec"
    shutil.copytree(a, b)

    def twin(rec):  # sky_view is NaN where nothing was hit: read as stored, bits and all
        return {k: np.asarray(envi.open_cube(rec / "sim" / f"{k}.hdr")).tobytes()
                for k in ("raw", "radiance", "sky_view", "material")}

    assert render(a, "--workers", "1", "--sky-cache").returncode == 0
    r = render(b, "--workers", "2", "--sky-cache")
    assert r.returncode == 0, r.stderr
    cold = twin(b)
    assert twin(a) == cold
    def cache_files():  # the texels' packs and shards (a render packs what it cast: one table left)
        return sorted(p.name for p in (tmp_path / "site2" / "cache").glob("sky-*/*"))

    files = cache_files()
    assert len(files) == 1 and files[0].startswith("packed-")
    assert render(b, "--workers", "2", "--sky-cache").returncode == 0
    assert twin(b) == cold
    assert cache_files() == files   # nothing cast again


def _break_prf(rec: Path):
    lines = (rec / "profile.prf").read_text().splitlines()
    (rec / "profile.prf").write_text("\n".join(lines[:-1]) + "\n")


def _break_bands(rec: Path):
    m = json.loads((rec / "manifest.json").read_text())
    m["start"]["instrument"]["band_center_nm"][0] += 3.0  # 370 nm, not a good band
    (rec / "manifest.json").write_text(json.dumps(m))


def _unfinished(rec: Path):
    m = json.loads((rec / "manifest.json").read_text())
    del m["stop"]
    (rec / "manifest.json").write_text(json.dumps(m))


def _few_dark_lines(rec: Path):
    shutil.rmtree(rec)
    make_record(rec, dark=1, samples=16)


@pytest.mark.parametrize("breaker, names", [(_break_prf, "profile.prf"), (_break_bands, "raw.hdr"),
                                            (_unfinished, "incomplete"), (_few_dark_lines, "lines.csv")])
def test_bad_record_one_line_and_nothing_written(tmp_path, breaker, names):
    rec = make_record(tmp_path / "r")
    breaker(rec)
    r = render(rec, "--workers", "1")
    assert r.returncode == 1
    assert len(r.stderr.strip().splitlines()) == 1 and names in r.stderr and "Traceback" not in r.stderr
    assert not (rec / "sim").exists() and not any(p.name.startswith(".sim") for p in rec.iterdir())
