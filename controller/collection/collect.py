"""``microscene collect``: one collection now, and the controller both it and ``schedule`` run.

:class:`Controller` owns the devices, the weather service (with the rain and
wind suspenders), the run engine, the control socket the TUI attaches to and
the station journal (``<out>/<site>/journal.jsonl``). On start it makes the
hardware safe first, then marks any record a killed run left without a stop
document as incomplete. :meth:`Controller.collect` refuses an hour the disk
cannot hold, then writes one record with the collection plan.

With ``--emulated`` the emulators start in their own processes (drivers'
launcher) and stop afterwards, also on an error or Ctrl-C; ``--quick`` uses the
``[quick]`` sizes of the collection config.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import dataclasses
import datetime as dt
import functools
import inspect
import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from controller.record import clock
from controller.record import records
from controller.record.files import append_line
from controller.collection.collection_config import CollectionConfig
from controller.config import ConfigError, config_path, file_hash, load
from controller.collection.control_socket import ControlServer, default_socket_path, emulated_socket_path
from controller.collection.engine import Outcome, RunEngine, Suspender, cancel_and_wait
from controller.collection.plans import (WEATHER_LIMITS, CollectionContext, Devices, Refused, check_disk,
                                         collection_plan, make_safe, reported_weather)
from controller.collection.weather_log import DayMetFile, WeatherService
from drivers.base import DeviceError
from sim.instrument import Instrument
from sim.site import Site

EVENTS_KEPT = 500


class Tracked:
    """A device seen through its replies: last answer time and last error, for the operator."""

    def __init__(self, device):
        self._device = device
        self.name = device.name
        self.last_ok: float | None = None
        self.error: str | None = None

    def __getattr__(self, key):
        attr = getattr(self._device, key)
        if key == "frames":
            return self._frames
        if inspect.iscoroutinefunction(attr):
            @functools.wraps(attr)
            async def tracked(*a, **kw):
                try:
                    result = await attr(*a, **kw)
                except DeviceError as e:
                    self.error = str(e)
                    raise
                self.last_ok, self.error = time.monotonic(), None
                return result
            return tracked
        return attr

    async def _frames(self, timeout=None):
        try:
            async for f in self._device.frames(timeout=timeout):
                self.last_ok, self.error = time.monotonic(), None
                yield f
        except DeviceError as e:
            self.error = str(e)
            raise

    def status(self) -> dict:
        age = None if self.last_ok is None else round(time.monotonic() - self.last_ok, 2)
        return {"state": "fault" if self.error else ("ok" if self.last_ok else "unknown"), "age_s": age,
                "error": self.error}


class Controller:
    def __init__(self, devices: Devices, *, config: CollectionConfig, config_file: Path, instrument: Instrument,
                 site: Site, out_root: Path, socket_path: Path | None, quick: bool, seed: int = 0,
                 truth: str | None = None):
        self.devices = Devices(*(Tracked(d) for d in devices.all()))
        if getattr(devices.turntable, "on_flag", False) is None:  # a warning or notice: journal it, go on
            devices.turntable.on_flag = lambda seen: self.event(
                "turntable_flag", flag=seen.flag.code, name=seen.flag.name, level=seen.flag.level,
                clears=seen.flag.clears, command=seen.command)
        self.seed, self.truth = seed, truth
        self.config, self.config_file, self.instrument, self.site = config, config_file, instrument, site
        self.out_root, self.socket_path, self.quick = Path(out_root), socket_path, quick
        self.site_dir = self.out_root / site.name
        self.mount = config.mount.mount(site)
        self.events: collections.deque[dict] = collections.deque(maxlen=EVENTS_KEPT)
        self._event_seq = 0
        self.record: records.RecordWriter | None = None
        self.context: CollectionContext | None = None
        self.homed = False
        self.last_outcome: dict | None = None
        self.scheduler = None
        self.engine = RunEngine(self._safe, on_event=self.event, max_suspend_s=config.schedule.misfire_grace_s)
        w = config.weather
        # A limit whose quantity the station's map does not report never trips: preflight journals it.
        for key, attr, units in WEATHER_LIMITS:
            self.engine.install_suspender(Suspender(key, getattr(w, attr), clear_for_s=w.clear_for_s, units=units))
        self.weather_reported = reported_weather(self.devices.weather)  # None: the station does not say
        s = config.schedule
        self.weather = WeatherService(self.devices.weather, poll_s=s.weather_poll_s, stale_s=s.weather_stale_s,
                                      interval_s=s.weather_interval_s, met_file=DayMetFile(self.site_dir / "met"),
                                      timeout_s=config.device_timeout_s, on_event=self.event)
        for sus in self.engine.suspenders:
            self.weather.listeners.append(sus.update)
        self._server = ControlServer(socket_path, self.handlers()) if socket_path else None
        self._tasks: list[asyncio.Task] = []

    # -- journal ----------------------------------------------------------------------
    def event(self, kind: str, **data) -> None:
        """Journal an event: the open record's events.jsonl, the station journal, the operator's log."""
        self._event_seq += 1
        rec = {"seq": self._event_seq, "time": records.utc_iso(clock.utcnow()), "kind": kind, **data}
        self.events.append(rec)
        if self.record is not None and not self.record.closed:
            self.record.event(kind, **data)
        try:
            self.site_dir.mkdir(parents=True, exist_ok=True)
            append_line(self.site_dir / "journal.jsonl", json.dumps(rec, default=str))
        except OSError:
            pass  # a full disk must not stop the safe pre-plan; the event stays in memory and the record

    # -- life -------------------------------------------------------------------------------
    async def _safe(self, park: bool) -> None:
        await make_safe(self.devices, park_angle_deg=self.config.park_angle_deg if park else None,
                        timeout=self.config.device_timeout_s)

    async def start(self) -> None:
        """Connect, make the hardware safe, then close what a killed run left; serve the socket and weather."""
        if self._server is not None:
            await self._server.start()
        for dev in self.devices.all():
            await dev.connect(timeout=self.config.device_timeout_s)
        try:
            await self._safe(park=False)
            self.event("safe", at="start-up")
        except DeviceError as e:
            self.event("unsafe", at="start-up", error=str(e))
        for folder in sorted(self.site_dir.glob("*/manifest.json")):
            try:
                if records.mark_incomplete(folder.parent, "the controller stopped while writing this record "
                                                          "(found at the next start)"):
                    self.event("marked_incomplete", record=str(folder.parent))
            except records.RecordError as e:
                self.event("bad_record", record=str(folder.parent), error=str(e))
        self._tasks.append(asyncio.ensure_future(self.weather.serve()))

    async def stop(self) -> None:
        await cancel_and_wait(*self._tasks)
        self._tasks = []
        if self._server is not None:
            await self._server.close()
        for dev in self.devices.all():
            with contextlib.suppress(Exception):
                await dev.close()

    # -- one collection -----------------------------------------------------------------------
    def start_doc(self) -> dict:
        ins = self.instrument
        return {"plan": "collection", "site": dataclasses.asdict(self.site), "quick": self.quick,
                "clock": clock.describe(), "seed": self.seed, "truth": self.truth,
                "config_hashes": {"collection": file_hash(self.config_file)},
                # The whole instrument as configured for this run (quick sizes included), so every derived
                # product is rebuilt from the record alone; two derived figures for a reader.
                "instrument": {**dataclasses.asdict(ins), "ifov_deg": ins.ifov_deg,
                               "angular_velocity_deg_s": ins.angular_velocity_deg_s},
                "mount": dataclasses.asdict(self.mount),
                "start_angle_deg": self.config.start_angle(self.quick),
                "timing": "line time: the spectrometer clock's zero mapped to the middle of the START round trip "
                          "on the host monotonic clock (moved earlier by any frame that arrives sooner than that "
                          "allows), monotonic to UTC once per run; angle: linear interpolation between encoder "
                          "readings, each stamped at the middle of the window the device can have read it in (the "
                          "round trip less the command's and the reply's wire time); the stop document's timing "
                          "gives the windows' half widths"}

    async def collect(self) -> tuple[Path | None, Outcome]:
        """One collection: refuse if the disk cannot hold it, else write one record."""
        if self.engine.state.value != "idle":
            return None, Outcome("abort", "refused: a run is already going")
        try:
            check_disk(self.site_dir, self.instrument, self.config.disk_min_free_mb)
        except Refused as e:
            self.event("refused", reason=str(e))
            self.last_outcome = {"exit_status": "refused", "reason": str(e), "record": None}
            return None, Outcome("abort", f"refused: {e}")
        now = clock.utcnow()
        ins = self.instrument
        folder = records.record_folder(self.out_root, self.site.name, now)
        self.record = records.RecordWriter(folder, samples=ins.pixels_per_line, bands=ins.bands,
                                           wavelength_nm=ins.band_center_nm, fwhm_nm=ins.band_fwhm_nm,
                                           bbl=ins.good_bands("all"), start_doc=self.start_doc())
        self.weather.record_sinks.append(self.record.append_met)
        self.context = CollectionContext(self.devices, self.record, self.config, ins, self.mount, self.weather,
                                         self.config.start_angle(self.quick), homed=self.homed, on_event=self.event)
        self.event("collection_start", record=str(folder))
        try:
            outcome = await self.engine.run(collection_plan(self.context))
        except asyncio.CancelledError:
            outcome = self.engine.last_outcome or Outcome("abort", "the controller was stopped")
            self._close_record(outcome)
            raise
        self.homed = self.context.homed
        self._close_record(outcome)
        return folder, outcome

    def _close_record(self, outcome: Outcome) -> None:
        self.weather.record_sinks.clear()
        rec, self.record = self.record, None
        acq = self.context.acquisition if self.context else None
        extra = dict(outcome.extra)
        if acq is not None:
            extra.update(dropped_lines=acq.dropped, dark_lines_start=acq.dark_start, open_lines=acq.open_lines,
                         dark_lines_end=acq.dark_end, timing=acq.timing_summary())
        rec.close(outcome.exit_status, outcome.reason, interruptions=list(outcome.interruptions), **extra)
        self.last_outcome = {"exit_status": outcome.exit_status, "reason": outcome.reason, "record": str(rec.folder)}
        self.event("collection_end", record=str(rec.folder), exit_status=outcome.exit_status, reason=outcome.reason)

    # -- the operator's view and commands (control socket handlers) -----------------------------
    def status(self) -> dict:
        eng, acq = self.engine, (self.context.acquisition if self.context else None)
        ins = self.instrument
        scan = {"record": str(self.record.folder) if self.record else None,
                "expected": {"dark_lines_start": ins.dark_lines_start, "lines_per_scan": ins.lines_per_scan,
                             "dark_lines_end": ins.dark_lines_end}}
        if acq is not None:
            scan.update(lines=acq.lines, dark_lines_start=acq.dark_start, open_lines=acq.open_lines,
                        dark_lines_end=acq.dark_end, dropped=acq.dropped,
                        line_rate_hz=None if acq.line_rate_hz is None else round(acq.line_rate_hz, 3))
        w = self.weather
        return {"engine": {"state": eng.state.value, "phase": eng.phase, "suspended_by": eng.suspended_by},
                "scan": scan,
                "devices": {d.name: d.status() for d in self.devices.all()},
                "weather": {"obs": w.latest, "age_s": None if w.age_s is None else round(w.age_s, 1),
                            "stale": w.stale, "stale_after_s": w.stale_s, "error": w.last_error,
                            "reported": None if self.weather_reported is None else sorted(self.weather_reported),
                            "tripped": [s.tripped for s in eng.suspenders if s.tripped]},
                "schedule": self.scheduler.status() if self.scheduler else None,
                "last_outcome": self.last_outcome,
                "events_seq": self._event_seq}

    def quicklook(self, width: int = 40, height: int = 16) -> dict | None:
        """The latest lines in the quick-look band: rows = samples (top looks highest), columns = lines."""
        acq = self.context.acquisition if self.context else None
        if acq is None or not acq.quicklook:
            return None
        img = np.stack(list(acq.quicklook)[-width:], axis=1).astype(float)  # (samples, lines)
        rows = np.array_split(np.arange(img.shape[0]), min(height, img.shape[0]))
        img = np.stack([img[r].mean(axis=0) for r in rows])
        lo, hi = np.percentile(img, 2), np.percentile(img, 98)
        scaled = np.clip((img - lo) / max(hi - lo, 1e-9) * 255, 0, 255).astype(int)
        return {"band_nm": float(self.instrument.band_center_nm[acq.band]), "lo": lo, "hi": hi,
                "image": scaled.tolist()}

    def events_since(self, since: int = 0) -> list[dict]:
        return [e for e in self.events if e["seq"] > since]

    def handlers(self) -> dict:
        def abort(confirm: bool, reason: str = "operator abort from the TUI"):
            return "aborting" if self.engine.abort(reason) else "nothing is running"

        def sched(name):
            def h():
                if self.scheduler is None:
                    raise RuntimeError("no schedule in this controller (run `microscene schedule`)")
                return getattr(self.scheduler, name)()
            return h

        return {"status": self.status, "quicklook": lambda width=40, height=16: self.quicklook(width, height),
                "events": self.events_since, "abort": abort,
                "pause": lambda: "pause at the next resumable phase" if self.engine.pause() else "nothing to pause",
                "resume": lambda: "resumed" if self.engine.resume() else "nothing to resume",
                "hold": sched("hold"), "release": sched("release"), "skip_next": sched("skip_next"),
                "run_now": sched("run_now")}


# -- building a controller from the command line -----------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    """``microscene collect``'s arguments (``schedule`` shares them)."""
    p.add_argument("--emulated", action="store_true", help="start the device emulators and stop them afterwards")
    p.add_argument("--quick", action="store_true",
                   help="the [quick] sizes: short sweep, short lines; emulated weather without rain (tests, demos)")
    p.add_argument("--out", type=Path, default=Path("runs"), help="records go to OUT/<site>/<YYYYMMDDTHHMM>/")
    p.add_argument("--truth", type=Path, help="truth profile the emulated spectrometer renders (with --emulated)")
    p.add_argument("--seed", type=int, default=0, help="seed of the emulators")
    p.add_argument("--config", type=Path, default=None,
                   help="collection config (TOML; default: collection/hourly.toml of the site or the package)")
    p.add_argument("--socket", type=Path, default=None,
                   help=f"control socket for the TUI (default {default_socket_path()}; an emulated run: "
                        "control-emulated-<pid>.sock beside it)")
    p.add_argument("--fault", action="append", default=[], metavar="DEVICE:KIND[=P]",
                   help="with --emulated: a fault the emulators play from the start (repeatable)")
    p.add_argument("--emulated-time", default=None, metavar="ISO|now",
                   help="with --emulated: the emulated world's clock at start (default: the thesis's "
                        "2003-08-28T10:00-04:00, so the emulated sun is up; 'now' for the host's UTC)")


def emulated_start(args) -> dt.datetime | None:
    """When the emulated world's clock starts (None: the host's UTC)."""
    from controller.collection.truth import DEFAULT_EMULATED_TIME

    text = getattr(args, "emulated_time", None)
    if text == "now":
        return None
    if text is None:
        return DEFAULT_EMULATED_TIME
    try:
        t = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise ValueError(f"--emulated-time {text!r}: not an ISO 8601 time") from None
    if t.tzinfo is None:
        raise ValueError(f"--emulated-time {text!r}: give a time zone (e.g. 2003-08-28T10:00-04:00)")
    return t


def fair_weather(cfgs):
    """Emulator configs whose weather never rains and whose sky is clear.

    Quick runs are tests and demos of the pipeline, which a rain shower would suspend for up to the misfire
    grace. A truth world, at any size, is lit by one irradiance over its scan: passing clouds would make the
    pyranometer disagree with it. At the full size (seed 5, cloudiness 0.3) the station read 465 and 474 W m-2
    108 s apart, 1 % of it cloud; the twin's turbidity, fitted to their mean, left the grass 2 counts too bright
    in the NIR and 0.9 too dark in the blue after the loop, which took it for a tilted stray light (7.30 counts,
    its interval [7.23, 7.81] missing the 7.0 injected)."""
    w = cfgs.weather
    return dataclasses.replace(cfgs, weather=dataclasses.replace(
        w, emulator=dataclasses.replace(w.emulator, rain_events_per_day=0.0, cloudiness=0.0)))


def device_configs():
    from drivers.emulators.launcher import load_configs

    return load_configs(load, functools.partial(config_path, "devices"))


def build_devices(cfgs, addresses: dict) -> Devices:
    """Drivers for the devices at *addresses* (the launcher's / ``emulate all --json`` shape)."""
    from drivers.shutter import SC10Shutter
    from drivers.spectrometer import LinkSpectrometer
    from drivers.turntable import ZaberTurntable
    from drivers.weather import ModbusWeatherStation
    from drivers.weather_ascii import AsciiWeatherStation

    host, _, port = addresses["spectrometer"].rpartition(":")
    w = addresses["weather"]
    if cfgs.weather.protocol == "ascii":
        weather = AsciiWeatherStation(cfgs.weather, port=w["ascii"])
    elif cfgs.weather.transport == "rtu":
        weather = ModbusWeatherStation(cfgs.weather, cfgs.weather_registers, transport="rtu", port=w["rtu"])
    else:
        whost, _, wport = w["tcp"].rpartition(":")
        weather = ModbusWeatherStation(cfgs.weather, cfgs.weather_registers, transport="tcp", host=whost,
                                       tcp_port=int(wport))
    return Devices(ZaberTurntable(cfgs.turntable, url=addresses["turntable"]),
                   SC10Shutter(cfgs.shutter, url=addresses["shutter"]), weather,
                   LinkSpectrometer(cfgs.spectrometer, host=host, port=int(port)))


def site_addresses(cfgs) -> dict:
    """The real devices' addresses from ``configs/devices/*.toml`` (``build_devices``' shape); every one left
    empty is named, with its file and key, in one error."""
    w = cfgs.weather
    wanted = [("turntable.toml", "url", cfgs.turntable.url, "the Zaber stage's serial port"),
              ("shutter.toml", "url", cfgs.shutter.url, "the SC10's serial port"),
              ("spectrometer.toml", "host", cfgs.spectrometer.host, "the acquisition link's host"),
              ("spectrometer.toml", "port", cfgs.spectrometer.port, "the acquisition link's TCP port")]
    if w.protocol == "ascii":
        wanted.append(("weather.toml", "port", w.port, "the station's serial port (ASCII protocol)"))
    elif w.transport == "rtu":
        wanted.append(("weather.toml", "port", w.port, "the station's RS-485 serial port"))
    else:
        wanted += [("weather.toml", "host", w.host, "the Modbus TCP gateway's host"),
                   ("weather.toml", "tcp_port", w.tcp_port, "the Modbus TCP gateway's port")]
    empty = [(f, k, what) for f, k, v, what in wanted if v in ("", 0)]
    if empty:
        f, k, _ = empty[0]
        raise ConfigError(config_path("devices", f), k, "empty: real hardware needs " + "; ".join(
            f"{what} ({ff}: {kk})" for ff, kk, what in empty) + " (or run with --emulated)")
    return {"turntable": cfgs.turntable.url, "shutter": cfgs.shutter.url,
            "spectrometer": f"{cfgs.spectrometer.host}:{cfgs.spectrometer.port}",
            "weather": {"rtu": w.port, "ascii": w.port, "tcp": f"{w.host}:{w.tcp_port}"}}


def weather_clock(cfgs, offset_s: float):
    """The device configs with the weather emulator's clock *offset_s* ahead of the host's (the emulated one)."""
    w = cfgs.weather
    return dataclasses.replace(cfgs, weather=dataclasses.replace(
        w, emulator=dataclasses.replace(w.emulator, clock_offset_s=offset_s)))


def station_configs(args, cfgs):
    """The device configs a collection runs with: fair weather for quick runs and under any truth world."""
    return fair_weather(cfgs) if args.quick or (args.emulated and getattr(args, "truth", None) is not None) else cfgs


@contextlib.contextmanager
def station(args):
    """(devices, emulators or None) for the command line's choice; the emulators stop on leaving."""
    cfgs = station_configs(args, device_configs())
    if not args.emulated:
        yield build_devices(cfgs, site_addresses(cfgs)), None
        return
    from drivers.emulators.launcher import start_all

    # One clock for the emulated world: the controller's stamps, the weather and the truth world's sun.
    start = emulated_start(args)
    cfgs = weather_clock(cfgs, clock.set_emulated(start))
    factory = None
    if args.truth is not None:
        from controller.collection.truth import truth_source_factory

        coll = load(collection_file(args), CollectionConfig)
        inst = coll.instrument(load(config_path("sensors", "misi.toml"), Instrument), args.quick)
        factory = truth_source_factory(args.truth, instrument=inst, collection=coll, quick=args.quick,
                                       device_configs=cfgs, when=clock.utcnow(), seed=args.seed)
    def anchored():
        # The truth world is rendered for `start`: start the clock again once its pre-render is done, so the
        # scan happens when its sun is (late by the pre-render, the sun had moved ~0.1 deg, a "gain").
        return weather_clock(cfgs, clock.set_emulated(start))

    emus = start_all(cfgs, seed=args.seed, scene_source_factory=factory, faults=args.fault,
                     configure_rest=anchored if factory is not None else None)
    try:
        yield build_devices(cfgs, emus.addresses), emus
    finally:
        emus.stop()


def control_socket_for(args) -> Path:
    """The TUI's socket: ``--socket``, else the default one for the field controller; an emulated run gets its
    own (``control-emulated-<pid>.sock`` beside it) so test runs and demos never collide with each other or
    with a real station's controller on the same machine."""
    if args.socket:
        return args.socket
    return emulated_socket_path(os.getpid()) if args.emulated else default_socket_path()


def collection_file(args) -> Path:
    """``--config``, else the lookup's collection/hourly.toml, resolved when the command runs (after
    ``--config-dir``, which a parser-time default would miss)."""
    return args.config or config_path("collection", "hourly.toml")


def make_controller(args, devices: Devices) -> Controller:
    config_file = collection_file(args)
    cfg = load(config_file, CollectionConfig)
    base = load(config_path("sensors", "misi.toml"), Instrument)
    site = load(config_path("site", "microscene.toml"), Site)
    return Controller(devices, config=cfg, config_file=config_file, instrument=cfg.instrument(base, args.quick),
                      site=site, out_root=args.out, socket_path=control_socket_for(args), quick=args.quick,
                      seed=getattr(args, "seed", 0),
                      truth=None if getattr(args, "truth", None) is None else str(args.truth))


def install_abort_signals(engine: RunEngine, stop: asyncio.Event | None = None) -> None:
    """SIGINT / SIGTERM abort the running plan (the record closes as aborted, the hardware goes safe)."""
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        def handler(sig=sig):
            engine.abort(f"interrupted by the operator ({signal.Signals(sig).name})")
            if stop is not None:
                stop.set()
        loop.add_signal_handler(sig, handler)


def main(args) -> int:
    """``microscene collect``: prints the record's path as its last line; 0 success, 1 abort/fail, 3 refused."""
    try:
        with station(args) as (devices, _emus):
            ctl = make_controller(args, devices)

            async def run():
                install_abort_signals(ctl.engine)
                await ctl.start()
                try:
                    return await ctl.collect()
                finally:
                    await ctl.stop()

            folder, outcome = asyncio.run(run())
    except (RuntimeError, OSError, DeviceError, ValueError) as e:
        print(f"microscene collect: {e}", file=sys.stderr)
        return 2
    if folder is None:
        print(f"microscene collect: {outcome.reason}", file=sys.stderr)
        return 3
    if outcome.exit_status != "success":
        print(f"microscene collect: {outcome.exit_status}: {outcome.reason}", file=sys.stderr)
    print(folder)
    return 0 if outcome.exit_status == "success" else 1
