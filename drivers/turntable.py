"""Zaber rotary stage (X-RST120AK) over Zaber ASCII (115200 8N1), through a pyserial URL.

Source: the Zaber ASCII Protocol Manual, firmware 7 ("the manual"), sections
"Message Format" (commands, replies, message ids, checksums), "Warning Flags"
and "Reply Flags" / rejection reasons, and the settings ``maxspeed``, ``accel``,
``limit.min``, ``limit.max``, ``encoder.pos``, ``comm.checksum``. The flag codes
and names are those of zaber-motion's generated ``zaber_motion.ascii.WarningFlags``
(10.3.0; a test checks the two sets agree).

Commands ``/<device> <axis> [<id>] <command>[:<checksum>]`` + LF; replies
``@<dev> <axis> [<id>] <OK|RJ> <IDLE|BUSY> <flag> <data>[:<checksum>]`` + CR LF;
``!`` alerts and ``#`` info lines are skipped. Positions are microsteps,
converted with ``microsteps_per_deg`` from the config.

The reply's flag field shows the most urgent flag present (the manual lists
them in priority order, FLAGS below keeps that order). What the collection
does with each is ``ZaberFlag.level``: a ``fault`` raises DeviceFault (the
collection stops and makes the hardware safe), a ``warning`` is handed to
``on_flag`` to journal and the run goes on, a ``notice`` is only kept in
``flags_seen``. Flags that only ``warnings clear`` removes are cleared once
reported, so the next one shows.
"""

from __future__ import annotations

import asyncio
import collections
import itertools
import re
import time
from collections.abc import Callable
from dataclasses import dataclass

from .base import AngleSample, DeviceFault, DeviceTimeout, Identity, ProtocolError, TravelLimits, Turntable
from .config import TurntableConfig
from .serial_link import SerialLink

DEVICE = "turntable"
#: Manual, "Physical Units" / setting ``maxspeed``: velocity data = microsteps/s x 1.6384.
VELOCITY_DATA_PER_USTEP_S = 1.6384
#: Manual, setting ``accel``: acceleration data = microsteps/s^2 x 1.6384 / 10000.
ACCEL_DATA_PER_USTEP_S2 = 1.6384 / 10000.0
#: Manual, "Message IDs": an id is 0-99.
MESSAGE_IDS = 100
#: Bits on the wire per byte at 8N1: a start bit, eight data bits, a stop bit (the manual's 115200 8N1 link).
BITS_PER_BYTE = 10


@dataclass(frozen=True)
class Exchange:
    """When one command left and its reply was complete [host monotonic s], measured in the serial thread
    (not in the event loop, whose delays would move them), and the bytes each way."""

    t_write_s: float
    t_reply_s: float
    command_bytes: int
    reply_bytes: int

    def sample_window(self, baudrate: int) -> tuple[float, float]:
        """When the device read the value: after the command's last byte arrived, before its reply's first
        byte left. A link faster than its nominal rate (a pty) leaves the whole round trip."""
        lo = self.t_write_s + self.command_bytes * BITS_PER_BYTE / baudrate
        hi = self.t_reply_s - self.reply_bytes * BITS_PER_BYTE / baudrate
        return (lo, hi) if hi >= lo else (self.t_write_s, self.t_reply_s)


@dataclass(frozen=True)
class ZaberFlag:
    """One warning flag: ``level`` is what the collection does (fault: stop, warning: journal and go on,
    notice: keep); ``clears`` how the device clears it: "condition" (by itself once the cause is gone),
    or the command / event that must come ("warnings clear", "home", "driver enable", "activate", "reset")."""

    code: str
    name: str
    level: str
    clears: str

    @property
    def persists(self) -> bool:
        """Stays set after its cause is gone, until ``clears`` happens."""
        return self.clears != "condition"


def _flags(rows: str) -> dict[str, ZaberFlag]:
    out = {}
    for row in rows.strip().splitlines():
        code, level, clears, name = (c.strip() for c in row.split("|"))
        out[code] = ZaberFlag(code, name, level, clears)
    return out


#: Manual, "Warning Flags", in its priority order; names as zaber-motion's WarningFlags. F* are faults and
#: W* warnings there too, except WL: a move stopped short by a limit sensor stops the collection here.
#: ``clears`` follows the manual's description of each flag; only FS, FQ and WL are exercised (emulator).
FLAGS = _flags("""
FF | fault   | reset          | Critical System Error
FN | fault   | activate       | Peripheral Not Supported
FZ | fault   | activate       | Peripheral Inactive
FH | fault   | driver enable  | Hardware Emergency Stop Driver Disabled
FV | fault   | driver enable  | Overvoltage or Undervoltage Driver Disabled
FO | fault   | driver enable  | Driver Disabled on Startup or by Command
FC | fault   | driver enable  | Current Inrush Error
FM | fault   | driver enable  | Motor Temperature Error
FD | fault   | driver enable  | Driver Disabled (firmware 7.10 and lower)
FQ | fault   | warnings clear | Encoder Error
FI | fault   | warnings clear | Index Error
FA | fault   | home           | Analog Encoder Sync Error
FR | fault   | warnings clear | Overdrive Limit Exceeded
FS | fault   | warnings clear | Stalled and Stopped
FB | fault   | warnings clear | Stream/PVT Sequence Bounds Error
FP | fault   | warnings clear | Interpolated Path Deviation
FE | fault   | warnings clear | Limit Error
FT | fault   | warnings clear | Excessive Twist
WL | fault   | warnings clear | Unexpected Limit Trigger
WV | warning | condition      | Voltage Out of Range
WT | warning | condition      | Controller Temperature High
WS | warning | warnings clear | Stalled with Recovery
WM | warning | warnings clear | Displaced When Stationary
WP | warning | condition      | Invalid Calibration Type
WR | warning | home           | No Reference Position
WH | warning | home           | Device Not Homed
NC | notice  | condition      | Manual Control
NI | notice  | warnings clear | Movement Interrupted
ND | notice  | warnings clear | Stream/PVT Sequence Discontinuity
NR | notice  | warnings clear | Value Rounded
NT | notice  | warnings clear | Value Truncated
NU | notice  | condition      | Setting Update Pending
NJ | notice  | condition      | Joystick Calibrating
NB | notice  | condition      | Device in Firmware Update Mode (firmware 6)
""")
_LEVEL_BY_LETTER = {"F": "fault", "W": "warning", "N": "notice"}


def flag_info(code: str) -> ZaberFlag:
    """The table's row for *code*; a flag newer than the table is taken by its letter (F fault, W warning)."""
    if code in FLAGS:
        return FLAGS[code]
    return ZaberFlag(code, "unknown flag", _LEVEL_BY_LETTER.get(code[:1], "fault"), "warnings clear")


@dataclass(frozen=True)
class FlagSeen:
    """A flag the driver saw appear on a reply, and the command that brought it."""

    flag: ZaberFlag
    command: str


@dataclass(frozen=True)
class ZaberReply:
    device: int
    axis: int
    id: int | None
    ok: bool
    busy: bool
    flag: str
    data: str


def checksum(body: str) -> str:
    """Manual, "Checksum": the LRC of a message's bytes after its type character (``/ @ ! #``) and
    before the ``:``: the 2's complement of their sum's low byte, as two upper-case hex digits."""
    return f"{-sum(body.encode('ascii')) & 0xFF:02X}"


_REPLY = re.compile(r"@(\d{1,3}) (\d{1,2}) (?:(\d{1,2}) )?(OK|RJ) (IDLE|BUSY) (--|[A-Z]{2}) ?(.*)")
#: What is left of a reply line after its start was cut: only the characters replies are made of.
_TAIL = re.compile(rb"[0-9A-Za-z .:+-]*\r?\n")
_SUM = re.compile(r"(.*):([0-9A-F]{2})")


def _strip_checksum(text: str, line: bytes, need: bool) -> str:
    m = _SUM.fullmatch(text)
    if m is None:
        if ":" in text:
            raise ProtocolError(DEVICE, "reply has a ':' that is not a two-digit hex checksum", raw=line)
        if need:
            raise ProtocolError(DEVICE, "reply has no checksum (comm.checksum is on)", raw=line)
        return text
    body, got = m.groups()
    if checksum(body[1:]) != got:
        raise ProtocolError(DEVICE, f"reply checksum {got} does not match its bytes ({checksum(body[1:])})",
                            raw=line)
    return body


def parse_reply(line: bytes, *, need_checksum: bool = False) -> ZaberReply:
    """One ``@`` reply line (without or with its CR LF) -> ZaberReply; anything else -> ProtocolError."""
    try:
        text = line.decode("ascii").strip("\r\n")
    except UnicodeDecodeError:
        raise ProtocolError(DEVICE, "reply is not ASCII", raw=line) from None
    m = _REPLY.fullmatch(_strip_checksum(text, line, need_checksum))
    if m is None:
        raise ProtocolError(DEVICE, "reply is not '@dev axis [id] OK|RJ IDLE|BUSY flag data'", raw=line)
    dev, axis, mid, status, state, flag, data = m.groups()
    return ZaberReply(int(dev), int(axis), None if mid is None else int(mid), status == "OK",
                      state == "BUSY", flag, data)


def _int(reply: ZaberReply, what: str) -> int:
    try:
        return int(reply.data.split()[0])
    except (ValueError, IndexError):
        raise ProtocolError(DEVICE, f"{what}: data {reply.data!r} is not an integer") from None


class ZaberTurntable(Turntable):
    """*on_flag*: called with a FlagSeen for each warning or notice that appears (the controller journals it)."""

    def __init__(self, config: TurntableConfig, *, url: str | None = None,
                 on_flag: Callable[[FlagSeen], None] | None = None):
        self.config = config
        self.link = SerialLink(DEVICE, url or config.url, config.baudrate, config.reconnect)
        self.per = config.microsteps_per_deg
        self.on_flag = on_flag
        self.flags_seen: collections.deque[FlagSeen] = collections.deque(maxlen=100)
        self.has_encoder: bool | None = {"yes": True, "no": False}.get(config.encoder)
        self._ids = itertools.cycle(range(MESSAGE_IDS))
        self._sums = False  # replies carry checksums (comm.checksum 1 acknowledged)
        self._last_flag = "--"

    def _t(self, timeout):
        return self.config.timeout_s if timeout is None else timeout

    # transport ----------------------------------------------------------------
    def _line(self, ax: int, mid: int | None, cmd: str) -> str:
        body = " ".join(str(p) for p in (self.config.device, ax, mid, cmd) if p not in (None, ""))
        if self.config.checksum:
            body += ":" + checksum(body)
        return f"/{body}\n"

    def _read_reply(self, port, line: str, mid: int | None, t: float) -> tuple[bytes, Exchange]:
        """The reply to *line*: alerts, info lines and replies to other message ids are skipped."""
        port.reset_input_buffer()
        port.timeout = t
        t_write = time.monotonic()
        port.write(line.encode())
        deadline = t_write + t
        first = True
        while True:
            raw = port.readline()
            if not raw.endswith(b"\n"):
                raise DeviceTimeout(DEVICE, f"no complete reply to {line.strip()!r} in {t} s", raw=raw or None)
            tail = first and not raw.startswith((b"@", b"!", b"#")) and _TAIL.fullmatch(raw)
            first = False
            if tail:
                # The rest of a late reply whose start the input reset discarded (a reply's own characters,
                # no '@'): skipped, where a garbled reply (bytes no reply holds) is still one to report.
                continue
            if not raw.startswith((b"!", b"#")) and (mid is None or _reply_id(raw) in (mid, None)):
                # a line that does not parse is returned too: parse_reply says what is wrong
                return raw, Exchange(t_write, time.monotonic(), len(line), len(raw))
            port.timeout = max(0.001, deadline - time.monotonic())

    async def command(self, cmd: str, timeout: float | None = None, *, axis: int | None = None,
                      check: bool = True) -> ZaberReply:
        return (await self._exchange(cmd, timeout, axis=axis, check=check))[0]

    async def _exchange(self, cmd: str, timeout: float | None = None, *, axis: int | None = None,
                        check: bool = True) -> tuple[ZaberReply, Exchange]:
        ax = self.config.axis if axis is None else axis
        mid = next(self._ids) if self.config.message_ids else None
        line, t = self._line(ax, mid, cmd), self._t(timeout)
        raw, exchange = await self.link.run(lambda port: self._read_reply(port, line, mid, t))
        switch = cmd.startswith("set comm.checksum ")  # its reply may come either way
        reply = parse_reply(raw, need_checksum=self._sums and not switch)
        if (reply.device, reply.axis) != (self.config.device, ax) or reply.id != mid:
            raise ProtocolError(DEVICE, f"reply from device {reply.device} axis {reply.axis} id {reply.id}, "
                                        f"expected {self.config.device} {ax} {mid} for {cmd!r}", raw=raw)
        if check:
            await self._check(reply, cmd, raw)
        if switch and reply.ok:
            self._sums = cmd.split()[-1] == "1"
        return reply, exchange

    async def _check(self, reply: ZaberReply, cmd: str, raw: bytes) -> None:
        """Act on the reply's flag (see the module docstring), then on a rejection."""
        new, self._last_flag = reply.flag != self._last_flag, reply.flag
        if reply.flag != "--":
            flag = flag_info(reply.flag)
            if flag.level == "fault":
                await self._fault(flag, cmd, raw)
            if new:
                self._report(FlagSeen(flag, cmd))
                if flag.clears == "warnings clear":
                    await self._clear_warnings()
        if not reply.ok:
            raise DeviceFault(DEVICE, f"command {cmd!r} rejected: {reply.data}", raw=raw)

    async def _fault(self, flag: ZaberFlag, cmd: str, raw: bytes) -> None:
        self._last_flag = "--"
        what = f"{flag.name} ({flag.code}) after {cmd!r}"
        if flag.clears == "warnings clear":
            await self._clear_warnings()
            raise DeviceFault(DEVICE, f"{what}; warnings cleared", raw=raw)
        raise DeviceFault(DEVICE, f"{what}; it persists until {flag.clears!r} (not sent: find the cause first)",
                          raw=raw)

    def _report(self, seen: FlagSeen) -> None:
        self.flags_seen.append(seen)
        if self.on_flag is not None:
            self.on_flag(seen)

    async def _clear_warnings(self) -> None:
        try:
            await self.command("warnings clear", check=False)
        except (DeviceTimeout, ProtocolError):
            pass

    # interface ----------------------------------------------------------------
    async def connect(self, timeout: float | None = None) -> None:
        await self.link.open()
        self._sums, self._last_flag = False, "--"
        r = await self.command("", timeout, check=False)
        if r.flag != "--" and flag_info(r.flag).clears == "warnings clear":
            await self._clear_warnings()  # left over from before: the flags that only a clear removes
        if self.config.checksum:
            await self.command("set comm.checksum 1", timeout, axis=0)
        c = self.config
        await self.command(f"set maxspeed {round(c.maxspeed_deg_s * self.per * VELOCITY_DATA_PER_USTEP_S)}", timeout)
        await self.command(f"set accel {max(1, round(c.accel_deg_s2 * self.per * ACCEL_DATA_PER_USTEP_S2))}", timeout)
        if c.encoder != "no":
            await self._probe_encoder(timeout)

    async def _probe_encoder(self, timeout: float | None) -> None:
        """``get encoder.pos`` answered: an encoder; rejected with BADCOMMAND: an encoder-less variant."""
        r = await self.command("get encoder.pos", timeout, check=False)
        if not r.ok and not r.data.startswith("BADCOMMAND"):
            raise DeviceFault(DEVICE, f"get encoder.pos rejected: {r.data}")
        self.has_encoder = r.ok
        if self.config.encoder == "yes" and not r.ok:
            raise DeviceFault(DEVICE, 'encoder = "yes" in the config, but the stage rejects get encoder.pos '
                                      '(BADCOMMAND): an encoder-less variant? Set encoder = "no" or "auto"')

    async def close(self) -> None:
        await self.link.close()

    async def identity(self, timeout: float | None = None) -> Identity:
        dev = await self.command("get deviceid", timeout, axis=0)
        serial_no = await self.command("get system.serial", timeout, axis=0)
        fw = await self.command("get version", timeout, axis=0)
        enc = {True: "encoder", False: "no encoder", None: "encoder not probed"}[self.has_encoder]
        return Identity(kind=DEVICE, model=f"{self.config.model} (deviceid {dev.data}, {enc})",
                        serial=serial_no.data, firmware=fw.data, address=self.link.url)

    async def limits(self, timeout: float | None = None) -> TravelLimits:
        """The stage's own ``limit.min``, ``limit.max``, ``maxspeed`` and ``accel``, in degrees."""
        got = {}
        for name in ("limit.min", "limit.max", "maxspeed", "accel"):
            got[name] = _int(await self.command(f"get {name}", timeout), f"get {name}")
        return TravelLimits(min_deg=got["limit.min"] / self.per, max_deg=got["limit.max"] / self.per,
                            maxspeed_deg_s=got["maxspeed"] / VELOCITY_DATA_PER_USTEP_S / self.per,
                            accel_deg_s2=got["accel"] / ACCEL_DATA_PER_USTEP_S2 / self.per)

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
        """``encoder.pos`` where the stage has an encoder, else ``pos`` (the encoder-less variant)."""
        return (await self.encoder_sample(timeout)).angle_deg

    async def encoder_sample(self, timeout: float | None = None) -> AngleSample:
        """The encoder (or ``pos``) stamped at the middle of the window in which the device can have read it:
        the round trip less the command's and the reply's wire time at the configured baud rate, timed in
        the serial thread. The midpoint of the whole round trip would be late by half the difference of the
        two wire times (a reply is longer than its command) plus any delay in handing the reply over."""
        if self.has_encoder is None:
            await self._probe_encoder(timeout)
        cmd = "get encoder.pos" if self.has_encoder else "get pos"
        r, ex = await self._exchange(cmd, timeout)
        lo, hi = ex.sample_window(self.config.baudrate)
        return AngleSample(_int(r, cmd) / self.per, (lo + hi) / 2, (hi - lo) / 2, ex.t_reply_s - ex.t_write_s)

    async def warnings(self, timeout: float | None = None) -> list[str]:
        r = await self.command("warnings", timeout, check=False)
        return r.data.split()[1:]


def _reply_id(raw: bytes) -> int | None:
    """The message id of a reply line, None when it has none or does not parse (parse_reply says why)."""
    try:
        return parse_reply(raw).id
    except ProtocolError:
        return None
