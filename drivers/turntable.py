"""Zaber rotary stage over Zaber ASCII (115200 8N1, LF), through a pyserial URL.

Commands ``/<device> <axis> <command>``; replies ``@<dev> <axis> <OK|RJ>
<IDLE|BUSY> <flag> <data>``; ``!`` alerts and ``#`` info lines are skipped.
Positions are microsteps, converted with ``microsteps_per_deg`` from the
config. Speeds and accelerations go in Zaber data units: velocity data =
microsteps/s x 1.6384, acceleration data = microsteps/s^2 x 1.6384 / 10000
(Zaber ASCII protocol manual, ``maxspeed`` and ``accel``). Fault flags (``FS``
stall, ``FQ`` encoder, ``WL`` unexpected limit) raise DeviceFault after the
driver clears the warnings, so the next command finds the axis usable.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass

from .base import DeviceFault, DeviceTimeout, Identity, ProtocolError, Turntable
from .config import TurntableConfig
from .serial_link import SerialLink

VELOCITY_DATA_PER_USTEP_S = 1.6384
ACCEL_DATA_PER_USTEP_S2 = 1.6384 / 10000.0
DEVICE = "turntable"
FAULT_FLAGS = {"FS": "stalled and stopped (FS)", "FQ": "encoder error (FQ)", "WL": "unexpected limit (WL)",
               "FZ": "driver disabled (FZ)", "FD": "driver disabled (FD)"}


@dataclass(frozen=True)
class ZaberReply:
    device: int
    axis: int
    ok: bool
    busy: bool
    flag: str
    data: str


def parse_reply(line: bytes) -> ZaberReply:
    """One ``@`` reply line (without or with its CR LF) -> ZaberReply; anything else -> ProtocolError."""
    try:
        text = line.decode("ascii").strip()
    except UnicodeDecodeError:
        raise ProtocolError(DEVICE, "reply is not ASCII", raw=line) from None
    if ":" in text:  # optional checksum suffix
        text = text.rsplit(":", 1)[0]
    w = text.split(" ", 5)
    if len(w) < 6 or not w[0].startswith("@") or not w[0][1:].isdigit() or not w[1].isdigit():
        raise ProtocolError(DEVICE, "reply is not '@dev axis OK|RJ IDLE|BUSY flag data'", raw=line)
    if w[2] not in ("OK", "RJ") or w[3] not in ("IDLE", "BUSY"):
        raise ProtocolError(DEVICE, f"reply has status {w[2]!r} {w[3]!r}", raw=line)
    if not (w[4] == "--" or (len(w[4]) == 2 and w[4].isalpha() and w[4].isupper())):
        raise ProtocolError(DEVICE, f"reply has flag {w[4]!r}", raw=line)
    return ZaberReply(int(w[0][1:]), int(w[1]), w[2] == "OK", w[3] == "BUSY", w[4], w[5])


def _int(reply: ZaberReply, what: str, raw: bytes = b"") -> int:
    try:
        return int(reply.data.split()[0])
    except (ValueError, IndexError):
        raise ProtocolError(DEVICE, f"{what}: data {reply.data!r} is not an integer", raw=raw) from None


class ZaberTurntable(Turntable):
    def __init__(self, config: TurntableConfig, *, url: str | None = None):
        self.config = config
        self.link = SerialLink(DEVICE, url or config.url, config.baudrate, config.reconnect)
        self.per = config.microsteps_per_deg

    def _t(self, timeout):
        return self.config.timeout_s if timeout is None else timeout

    # transport ----------------------------------------------------------------
    async def command(self, cmd: str, timeout: float | None = None, *, axis: int | None = None,
                      check: bool = True) -> ZaberReply:
        ax = self.config.axis if axis is None else axis
        line = f"/{self.config.device} {ax} {cmd}".rstrip() + "\n"
        t = self._t(timeout)

        def transact(port) -> bytes:
            port.reset_input_buffer()
            port.timeout = t
            port.write(line.encode())
            deadline = time.monotonic() + t
            while True:
                raw = port.readline()
                if not raw.endswith(b"\n"):
                    raise DeviceTimeout(DEVICE, f"no complete reply to {line.strip()!r} in {t} s", raw=raw or None)
                if not raw.startswith((b"!", b"#")):  # alerts and info lines are not the reply
                    return raw
                port.timeout = max(0.001, deadline - time.monotonic())

        raw = await self.link.run(transact)
        reply = parse_reply(raw)
        if reply.device != self.config.device or reply.axis != ax:
            raise ProtocolError(DEVICE, f"reply from device {reply.device} axis {reply.axis}, expected "
                                        f"{self.config.device} {ax}", raw=raw)
        if check:
            if reply.flag in FAULT_FLAGS:
                await self._clear_warnings()
                raise DeviceFault(DEVICE, f"{FAULT_FLAGS[reply.flag]} after {cmd!r}; warnings cleared", raw=raw)
            if not reply.ok:
                raise DeviceFault(DEVICE, f"command {cmd!r} rejected: {reply.data}", raw=raw)
        return reply

    async def _clear_warnings(self) -> None:
        try:
            await self.command("warnings clear", check=False)
        except (DeviceTimeout, ProtocolError):
            pass

    # interface ----------------------------------------------------------------
    async def connect(self, timeout: float | None = None) -> None:
        await self.link.open()
        r = await self.command("", timeout, check=False)
        if r.flag in FAULT_FLAGS or r.flag in ("WS", "NI", "WH", "WL"):
            await self._clear_warnings()
        c = self.config
        await self.command(f"set maxspeed {round(c.maxspeed_deg_s * self.per * VELOCITY_DATA_PER_USTEP_S)}", timeout)
        await self.command(f"set accel {max(1, round(c.accel_deg_s2 * self.per * ACCEL_DATA_PER_USTEP_S2))}", timeout)

    async def close(self) -> None:
        await self.link.close()

    async def identity(self, timeout: float | None = None) -> Identity:
        dev = await self.command("get deviceid", timeout, axis=0)
        serial_no = await self.command("get system.serial", timeout, axis=0)
        fw = await self.command("get version", timeout, axis=0)
        return Identity(kind=DEVICE, model=f"{self.config.model} (deviceid {dev.data})", serial=serial_no.data,
                        firmware=fw.data, address=self.link.url)

    async def is_busy(self, timeout: float | None = None) -> bool:
        return (await self.command("", timeout)).busy

    async def wait_idle(self, timeout: float | None = None) -> None:
        limit = self.config.move_timeout_s if timeout is None else timeout
        deadline = time.monotonic() + limit
        while await self.is_busy():
            if time.monotonic() > deadline:
                raise DeviceTimeout(DEVICE, f"axis still moving after {limit} s")
            await asyncio.sleep(self.config.poll_interval_s)

    async def home(self, timeout: float | None = None) -> None:
        await self.command("home")
        await self.wait_idle(timeout)

    async def move_abs_deg(self, angle_deg: float, *, wait: bool = True, timeout: float | None = None) -> None:
        c = self.config
        if not c.limit_min_deg <= angle_deg <= c.limit_max_deg:
            raise DeviceFault(DEVICE, f"{angle_deg} deg is outside the limits [{c.limit_min_deg}, {c.limit_max_deg}]")
        await self.command(f"move abs {round(angle_deg * self.per)}")
        if wait:
            await self.wait_idle(timeout)

    async def fly(self, velocity_deg_s: float, timeout: float | None = None) -> None:
        await self.command(f"move vel {round(velocity_deg_s * self.per * VELOCITY_DATA_PER_USTEP_S)}", timeout)

    async def stop(self, timeout: float | None = None) -> None:
        await self.command("stop")
        await self.wait_idle(timeout)

    async def position_deg(self, timeout: float | None = None) -> float:
        r = await self.command("get pos", timeout)
        return _int(r, "get pos") / self.per

    async def encoder_deg(self, timeout: float | None = None) -> float:
        r = await self.command("get encoder.pos", timeout)
        return _int(r, "get encoder.pos") / self.per

    async def warnings(self, timeout: float | None = None) -> list[str]:
        r = await self.command("warnings", timeout, check=False)
        return r.data.split()[1:]
