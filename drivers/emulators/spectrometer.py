"""Emulated line scanner on TCP 127.0.0.1, speaking the link protocol of
:mod:`drivers.spectrometer`.

Lines are clocked at the configured period on an absolute schedule (no
drift); each line asks the scene source for counts at the turntable's TRUE
angle and the shutter blade's state at that instant, both read from the
emulators' shared state. If the host reads too slowly and more than
``buffer_lines`` lines are queued, the device overruns and drops lines (the
host sees the gap). Faults: ``frame_drop=N`` drops every N-th line,
``corrupt`` spoils payloads (CRC mismatch), ``slow=S`` delays replies,
``mute`` stops replies and lines, ``drop`` closes the connection.

Messages are packed here from the protocol's documentation -- README.md, "The
spectrometer link (TCP, version 1, little-endian)", and the byte table in the
protocol description of :mod:`drivers.spectrometer` -- not with the driver's
code, so a framing mistake on either side shows up as a disagreement.
"""

from __future__ import annotations

import asyncio
import contextlib
import struct
import time
import zlib

import numpy as np

from ..config import SpectrometerConfig
from .scene_source import SceneSourceFactory, pattern_source
from .state import SharedState

# The link, version 1 (README.md "The spectrometer link"; offsets from the protocol table).
REPLY_MAGIC = b"MSRP"  # + uint32 length + UTF-8 text
FRAME_MAGIC = b"MSLF"  # + the rest of the 40-byte header + counts
LINK_VERSION = 1
DTYPE_UINT16 = 1
FLAG_SHUTTER_CLOSED = 0x01  # flags bit 0
HEADER_BYTES = 40


def reply_message(text: str) -> bytes:
    """``MSRP``, the text's length (uint32 LE), the UTF-8 text."""
    data = text.encode("utf-8")
    return REPLY_MAGIC + len(data).to_bytes(4, "little") + data


def frame_message(index: int, device_time_s: float, shutter_closed: bool, counts: np.ndarray) -> bytes:
    """One line frame: the 40-byte header, then counts uint16 LE ``(samples, bands)`` C-order."""
    samples, bands = counts.shape
    payload = np.ascontiguousarray(counts, dtype="<u2").tobytes()
    head = bytearray(HEADER_BYTES)  # reserved bytes (7, 36-39) stay 0
    head[0:4] = FRAME_MAGIC
    head[4] = LINK_VERSION
    head[5] = FLAG_SHUTTER_CLOSED if shutter_closed else 0
    head[6] = DTYPE_UINT16
    head[8:16] = index.to_bytes(8, "little")
    head[16:24] = struct.pack("<d", device_time_s)
    head[24:26] = bands.to_bytes(2, "little")
    head[26:28] = samples.to_bytes(2, "little")
    head[28:32] = len(payload).to_bytes(4, "little")
    head[32:36] = zlib.crc32(payload).to_bytes(4, "little")
    return bytes(head) + payload


class LineScanner:
    def __init__(self, cfg: SpectrometerConfig, state: SharedState, seed: int, factory: SceneSourceFactory):
        self.cfg, self.state, self.seed, self.factory = cfg, state, seed, factory
        self.state_name = "idle"
        self.settings: dict[str, int] | None = None
        self.source = None
        self.sent = self.dropped = 0
        self.last = -1
        self.index = 0
        self._acq: asyncio.Task | None = None
        self._log = None
        self.writer: asyncio.StreamWriter | None = None

    async def handle(self, line: str) -> str:
        words = line.split()
        if not words:
            return "ERR empty command"
        cmd, args = words[0].upper(), words[1:]
        if cmd == "IDN?":
            e = self.cfg.emulator
            return f"OK model={e.model.replace(' ', '_')} serial={e.serial} firmware={e.firmware}"
        if cmd == "STATUS?":
            return f"OK state={self.state_name} sent={self.sent} dropped={self.dropped}"
        if cmd == "CONFIGURE":
            if self.state_name == "running":
                return "ERR busy: STOP first"
            try:
                kv = dict(a.split("=", 1) for a in args)
                s = {k: int(kv.pop(k)) for k in ("bands", "pixels", "line_period_us", "integration_us")}
            except (ValueError, KeyError):
                return "ERR CONFIGURE needs bands= pixels= line_period_us= integration_us= (integers)"
            if kv:
                return f"ERR unknown CONFIGURE key {sorted(kv)[0]}"
            if not (1 <= s["bands"] <= 4096 and 1 <= s["pixels"] <= 65535):
                return "ERR bands or pixels out of range"
            if not (100 <= s["line_period_us"] <= 10_000_000 and 1 <= s["integration_us"] <= s["line_period_us"]):
                return "ERR need 100 <= line_period_us <= 1e7 and 1 <= integration_us <= line_period_us"
            try:
                source = self.factory(bands=s["bands"], pixels=s["pixels"], config=self.cfg, seed=self.seed)
            except ValueError as e:
                return f"ERR {e}"
            self.settings, self.source = s, source
            self.state_name = "configured"
            return "OK"
        if cmd == "ARM":
            if self.state_name not in ("configured", "armed"):
                return f"ERR cannot ARM when {self.state_name}"
            self.index, self.last, self.sent, self.dropped = 0, -1, 0, 0
            self.state_name = "armed"
            return "OK"
        if cmd == "START":
            if self.state_name != "armed":
                return f"ERR cannot START when {self.state_name}"
            self.state_name = "running"
            # The clock starts when START is heard, not when the acquisition task first runs (after the
            # reply has left): the host maps device time 0 to the middle of the START round trip.
            self._acq = asyncio.create_task(self._acquire(time.monotonic()))
            return "OK"
        if cmd == "STOP":
            await self.halt()
            if self.state_name == "running":
                self.state_name = "configured"
            return f"OK last={self.last}"
        return f"ERR unknown command {cmd}"

    async def halt(self) -> None:
        if self._acq is not None:
            self._acq.cancel()
            try:
                await self._acq
            except asyncio.CancelledError:
                pass
            self._acq = None

    async def _acquire(self, t0: float) -> None:
        assert self.settings is not None and self.source is not None
        path = self.cfg.emulator.exposure_log
        self._log = open(path, "w", buffering=1) if path else None
        try:
            if self._log is not None:
                self._log.write("index,device_time_s,true_angle_deg,shutter_open\n")
            await self._exposures(t0)
        finally:
            if self._log is not None:
                self._log.close()
                self._log = None

    async def _exposures(self, t0: float) -> None:
        period = self.settings["line_period_us"] * 1e-6
        frame_bytes = self.settings["pixels"] * self.settings["bands"] * 2 + HEADER_BYTES
        while True:
            i = self.index
            due = t0 + i * period
            delay = due - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            elif i % 32 == 0:
                await asyncio.sleep(0)  # behind schedule: still let commands in
            self.index += 1
            kind, param = self.state.fault("spectrometer")
            w = self.writer
            if kind == "mute" or w is None or w.is_closing():
                self.dropped += 1
                continue
            if kind == "frame_drop" and param >= 1 and i % int(param) == int(param) - 1:
                self.dropped += 1
                continue
            if w.transport.get_write_buffer_size() > self.cfg.emulator.buffer_lines * frame_bytes:
                self.dropped += 1  # overrun: the host is not keeping up
                continue
            shutter_open = self.state.shutter_open
            true_deg = self.state.true_angle_deg(due)
            counts = self.source.line(i, true_deg, self.state.world_time(due), shutter_open)
            if self._log is not None:
                self._log.write(f"{i},{i * period:.6f},{true_deg:.7f},{int(shutter_open)}\n")
            frame = frame_message(i, i * period, not shutter_open, counts)
            if kind == "corrupt":
                b = bytearray(frame)
                b[-1] ^= 0xFF
                frame = bytes(b)
            w.write(frame)
            self.sent += 1
            self.last = i
            if w.transport.get_write_buffer_size() > 4 * frame_bytes:
                with contextlib.suppress(TimeoutError, ConnectionError):  # a slow reader loses lines, not the clock
                    async with asyncio.timeout(period):
                        await w.drain()


def serve(cfg: SpectrometerConfig, seed: int = 0, scene_source_factory: SceneSourceFactory | None = None):
    if hasattr(scene_source_factory, "prepare"):
        scene_source_factory.prepare()  # build the world before the address is announced: no line is late for it

    async def _serve(state: SharedState, announce, stop: asyncio.Event) -> None:
        scanner = LineScanner(cfg, state, seed, scene_source_factory or pattern_source)

        async def client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            if scanner.writer is not None and not scanner.writer.is_closing():
                scanner.writer.close()  # one host at a time: the newest wins
            scanner.writer = writer
            try:
                while True:
                    if state.fault("spectrometer")[0] == "drop":
                        break
                    try:
                        async with asyncio.timeout(0.05):
                            raw = await reader.readline()
                    except TimeoutError:
                        continue
                    if not raw:
                        break
                    kind, param = state.fault("spectrometer")
                    if kind == "drop":
                        break
                    if kind == "mute":
                        continue
                    reply = await scanner.handle(raw.decode("ascii", "replace").strip())
                    if kind == "slow":
                        await asyncio.sleep(param)
                    writer.write(reply_message(reply))
                    await writer.drain()
            except (ConnectionError, ValueError):
                pass
            finally:
                if scanner.writer is writer:
                    await scanner.halt()
                    if scanner.state_name == "running":
                        scanner.state_name = "configured"
                    scanner.writer = None
                writer.close()

        server = await asyncio.start_server(client, "127.0.0.1", cfg.port or 0, limit=1 << 16)
        announce(f"127.0.0.1:{server.sockets[0].getsockname()[1]}")
        try:
            await stop.wait()
        finally:
            await scanner.halt()
            server.close()
    return _serve
