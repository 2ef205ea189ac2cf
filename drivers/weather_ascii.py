"""Vaisala WXT530-series (the site's WXT536) in its own ASCII polled protocol, through a pyserial URL.

Source: Vaisala WXT530 Series User Guide M211840EN (revision G on docs.vaisala.com, revisions C-F
where G's pages could not be read), chapter "ASCII protocol". Each fact names its section; the pages
are listed with their addresses in ``tests/drivers/fixtures/wxt_ascii_transcripts.toml``.

* Commands and replies are ASCII lines ended by ``<cr><lf>``, both required (M211840EN-D Table 34
  "Data validation"). A command is the device address (aXU [A]: 0 ... 9, A ... Z, a ... z) and the
  query: ``aR1`` wind, ``aR2`` pressure, temperature and humidity, ``aR3`` precipitation, ``aR5``
  supervisor (heating and supply), ``aR4`` the analog inputs (with ``ascii_analog``), ``aR0`` the
  composite message, ``aXU`` the settings ("Wind data message (aR1)" ... "Composite data message query
  (aR0)"; "Analog input" > "Getting data messages"; "Checking the current communication settings
  (aXU)").
* A data reply echoes address and query, then ``,Key=value<unit letter>`` fields, e.g.
  ``0R1,Dn=236D,Dm=283D,Dx=031D,Sn=0.0M,Sm=1.0M,Sx=2.2M``; the parameter set is configurable, so the
  driver takes the fields that come. The letters (each message's legend, and): D degrees; wind M m/s,
  K km/h, S mph, N knots (wind "Setting fields" [U]; M211840EN-D Table 60 "Wind parameters", WU,U);
  C degC, F degF ("Automatic mode" example ``Ta=74.6F``); P %RH; pressure H hPa, P Pa, B bar, M mmHg,
  I inHg (Table 7 "Transducer table" of the WXT510 guide M210470EN-D: the WXT530 guide's pressure
  settings were not read); rain M mm, mm/h, I in, in/h; hail M hits/cm2, hits/cm2h, I hits/in2,
  H hits (precipitation "Setting fields" [U], [S]); s seconds; V volts; Vh's N "heating is off"
  ("Supervisor data message (aR5)").
* Invalid data: the unit letter is replaced by ``#`` (M211840EN-D Table 34 "Data validation": "the
  speed and direction units are replaced by a # sign"; "the direction unit is # for the wind speeds
  less than 0.05 m/s"). That quantity is None and a :class:`~drivers.weather.BadQuantity` in
  ``Reading.bad``; the rest of the reading stands (as in :mod:`drivers.weather`).
* An error is a text message ``aTX,<text>``: "Unable to measure error", "Sync/address error",
  "Unknown cmd error", "Use chksum xxx", ... ("Error messaging/text messages", Table 1). It raises
  :class:`~drivers.base.DeviceFault` with the text.
* CRC (``crc = true``): the first letter of the command in lower case and the 3-character CRC before
  ``<cr><lf>`` (``0r1Goe``); the reply carries its own 3 characters (``0r1,...,Sx=2.2MLFj``)
  ("Polling with CRC"). The CRC-16 is the manual's ("CRC-16 computation": zero start, each character
  from the address up to the ``<cr>`` XORed in, then 8 right shifts, each XORing 0xA001 when the bit
  shifted out is one), in 3 characters 0x40 | bits 15-12, 0x40 | bits 11-6, 0x40 | bits 5-0
  ("Encoding CRC as ASCII characters"). It gives the manual's command CRCs (Goe, Gje, Kid, Kcd, BVT,
  Kld, CCb) and reply CRCs (IU~, GOG, @Fn, Ilm, O]T), but not the ``LFj`` of its one aR1 reply
  example, which no form of that line gives: the test keeps the discrepancy visible.

* Analog inputs (``aR4``, M211840EN-D 8.1.6.5 "Getting Data Messages", example
  ``0R4,Tr=111.3C,Ra=0.0M,Sl=0.001208V,Sr=0.000029V``; M211840EN-C the same with the fields in another
  order): Tr the Pt1000 (C, F), Ra the aux rain gauge's accumulation (M mm), Sl the ultrasonic level
  sensor and Sr the solar radiation, both "V = volts at input * gain". Sr's gain is the station's aIB,G
  ("Solar radiation sensor settings [aIB]": "WXT reports the voltage at solar radiation input multiplied
  with gain [G]"; with a 5 uV/(W/m2) sensor and G = 200 000 "the solar radiation value reported by WXT is
  in W/m2"; "always with six decimals"), so the letter stays V whatever G makes of it: the driver divides
  by ``ascii_solar_gain`` x ``ascii_solar_sensitivity_uv`` (:func:`solar_scale`). Sr can be put in the
  composite message too (aIU,R bit 3 normal, bit 11 composite: same section). The SDI-12 order of the
  analog message also has Rt ("Tr Ra Sl Rt Sr", 8.1.6.10), whose unit letter the pages read do not give:
  it is skipped like any other field the driver does not know.

weewx names, METRICWX units: ``windDir`` Dm, ``windSpeed`` Sm, ``windGust`` Sx (the speed maximum,
or the 3 s gust with aWU,G=3: wind "Setting fields" [G]), ``outTemp`` Ta, ``outHumidity`` Ua,
``pressure`` Pa, ``rain`` the Rc accumulation since the previous read (None on the first, as the
Modbus driver and weewx drivers give it), ``rainRate`` Ri, ``hail`` / ``hailRate`` Hc / Hi (hits per
cm2, see ``WEEWX_UNITS``), and from aR5 ``heatingTemp`` Th, ``heatingVoltage`` Vh, ``supplyVoltage``
Vs, ``referenceVoltage`` Vr; the heater's state (Vh's letter) is ``Reading.heater``; from aR4
``radiation`` Sr in W/m2 (the Modbus map's "global radiation"). Dn, Dx, Sn, Rd, Hd, Rp, Hp, Id, Tr, Ra,
Sl and other sensors' fields are read but not reported.

A reply that does not parse (a wrong echo, a field that is no number and letter, a bad CRC) is a
:class:`~drivers.base.ProtocolError`; a query without an answer is sent again ``config.retries``
times, then :class:`~drivers.base.DeviceTimeout`. A line that answers another query (a late reply)
or comes from another address is skipped.
"""

from __future__ import annotations

import asyncio
import math
import re
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

from .base import DeviceFault, DeviceTimeout, Identity, ProtocolError, WeatherStation
from .config import WXT_ADDRESSES, WeatherConfig
from .serial_link import SerialLink
from .weather import BadQuantity, Reading

DEVICE = "weather"
TERMINATOR = b"\r\n"
#: The data messages a read polls ("messages"), and the one composite query ("composite").
MESSAGES = ("R1", "R2", "R3", "R5")
COMPOSITE = ("R0",)
#: The analog input message, polled as well with ``ascii_analog`` ("Getting data messages" of "Analog input").
ANALOG = "R4"


# --- CRC ("CRC-16 computation", "Encoding CRC as ASCII characters") -------------------------------------

def crc16(text: str | bytes) -> int:
    """The manual's CRC-16 of *text* (the characters from the address up to, not including, ``<cr>``)."""
    data = text.encode("ascii") if isinstance(text, str) else text
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def crc_text(text: str | bytes) -> str:
    """The 3 CRC characters of *text*: 0x40 OR bits 15-12, 0x40 OR bits 11-6, 0x40 OR bits 5-0."""
    crc = crc16(text)
    return "".join(chr(0x40 | c) for c in (crc >> 12, (crc >> 6) & 0x3F, crc & 0x3F))


def command_bytes(address: str, query: str, crc: bool = False) -> bytes:
    """``aR1<cr><lf>``, or with *crc* ``ar1`` + its CRC (``0r1Goe<cr><lf>``: "Polling with CRC")."""
    body = address + (query[0].lower() + query[1:] if crc else query)
    return (body + (crc_text(body) if crc else "")).encode("ascii") + TERMINATOR


def reply_ident(query: str, crc: bool = False) -> str:
    """The echo a reply to *query* starts with after the address (``R1``, or ``r1`` with the CRC)."""
    return query[0].lower() + query[1:] if crc else query


# --- the fields ("Abbreviations and units"; each message's legend) ----------------------------------

def _same(v: float) -> float:
    return v


@dataclass(frozen=True)
class Unit:
    """A unit letter: what it means and how a value in it becomes the reported unit (None: it cannot)."""

    meaning: str
    convert: Callable[[float], float] | None = _same


#: Exact factors: km/h and knots by definition (1 kn = 1852 m/h), mph = 0.44704 m/s, in = 25.4 mm,
#: inHg = 33.8638866667 hPa, mmHg = 1.33322387415 hPa, in2 = 6.4516 cm2.
DEGREES = {"D": Unit("degrees")}
WIND = {"M": Unit("m/s"), "K": Unit("km/h", lambda v: v / 3.6), "S": Unit("mph", lambda v: v * 0.44704),
        "N": Unit("knots", lambda v: v * 1852.0 / 3600.0)}
TEMPERATURE = {"C": Unit("degC"), "F": Unit("degF", lambda v: (v - 32.0) * 5.0 / 9.0)}
HUMIDITY = {"P": Unit("%RH")}
PRESSURE = {"H": Unit("hPa"), "P": Unit("Pa", lambda v: v / 100.0), "B": Unit("bar", lambda v: v * 1000.0),
            "M": Unit("mmHg", lambda v: v * 1.33322387415), "I": Unit("inHg", lambda v: v * 33.8638866667)}
RAIN = {"M": Unit("mm"), "I": Unit("in", lambda v: v * 25.4)}
RAIN_RATE = {"M": Unit("mm/h"), "I": Unit("in/h", lambda v: v * 25.4)}
HAIL = {"M": Unit("hits/cm2"), "I": Unit("hits/in2", lambda v: v / 6.4516),
        "H": Unit("hits, per no area (aRU,S=H)", None)}
HAIL_RATE = {"M": Unit("hits/cm2h"), "I": Unit("hits/in2h", lambda v: v / 6.4516),
             "H": Unit("hits/h, per no area (aRU,S=H)", None)}
SECONDS = {"s": Unit("s")}
VOLTS = {"V": Unit("V")}
#: Sl and Sr: "V = volts at input * gain" (aR4's legend); Sr's W/m2 is this divided by gain x sensitivity.
GAINED_VOLTS = {"V": Unit("V at the input x the station's gain")}
#: Vh's letter is the heater's state: N "heating is off" ("Supervisor data message (aR5)"). V, W and F
#: are the heater's other states in the WXT510 guide M210470EN (XDR transducer table: "V = volts (also
#: 50 % duty cycle for heating) ... F = 50% duty cycle for heating, W = full power for heating"); the
#: WXT530 guide's "Abbreviations and units" table that would confirm them could not be read.
HEATING = {"N": Unit("V, heating off"), "V": Unit("V, heating on"), "W": Unit("V, heating on at full power"),
           "F": Unit("V, heating on at 50 % duty cycle")}
HEATER_STATES = {"N": "off", "V": "on", "W": "on", "F": "on"}


@dataclass(frozen=True)
class Field:
    """A field of the data messages: the manual's legend, the weewx name it is reported under (None:
    read, not reported) and its unit letters."""

    key: str
    description: str
    name: str | None
    units: dict[str, Unit]
    #: An accumulation the driver reports as the amount since its previous read.
    accumulation: bool = False


FIELDS = {f.key: f for f in (
    Field("Dn", "wind direction minimum", None, DEGREES),
    Field("Dm", "wind direction average", "windDir", DEGREES),
    Field("Dx", "wind direction maximum", None, DEGREES),
    Field("Sn", "wind speed minimum", None, WIND),
    Field("Sm", "wind speed average", "windSpeed", WIND),
    Field("Sx", "wind speed maximum", "windGust", WIND),
    Field("Ta", "air temperature", "outTemp", TEMPERATURE),
    Field("Ua", "relative humidity", "outHumidity", HUMIDITY),
    Field("Pa", "air pressure", "pressure", PRESSURE),
    Field("Rc", "rain accumulation", "rain", RAIN, accumulation=True),
    Field("Rd", "rain duration", None, SECONDS),
    Field("Ri", "rain intensity", "rainRate", RAIN_RATE),
    Field("Hc", "hail accumulation", "hail", HAIL, accumulation=True),
    Field("Hd", "hail duration", None, SECONDS),
    Field("Hi", "hail intensity", "hailRate", HAIL_RATE),
    Field("Rp", "rain peak intensity", None, RAIN_RATE),
    Field("Hp", "hail peak intensity", None, HAIL_RATE),
    Field("Th", "heating temperature", "heatingTemp", TEMPERATURE),
    Field("Vh", "heating voltage", "heatingVoltage", HEATING),
    Field("Vs", "supply voltage", "supplyVoltage", VOLTS),
    Field("Vr", "3.5 V reference voltage", "referenceVoltage", VOLTS),
    Field("Tr", "Pt1000 temperature", None, TEMPERATURE),
    Field("Ra", "aux rain accumulation", None, RAIN),
    Field("Sl", "ultrasonic level sensor", None, GAINED_VOLTS),
    Field("Sr", "solar radiation", "radiation", GAINED_VOLTS),
)}
#: The field the pyranometer's reading comes in.
SOLAR = "Sr"
#: The fields of each data message, as the manual's message legends list them ("Wind data message (aR1)" ...).
MESSAGE_FIELDS = {"R1": ("Dn", "Dm", "Dx", "Sn", "Sm", "Sx"), "R2": ("Ta", "Ua", "Pa"),
                  "R3": ("Rc", "Rd", "Ri", "Hc", "Hd", "Hi", "Rp", "Hp"), "R4": ("Tr", "Ra", "Sl", "Sr"),
                  "R5": ("Th", "Vh", "Vs", "Vr")}


def solar_scale(gain: float, sensitivity_uv: float) -> float:
    """W/m2 per unit of Sr: Sr = input volts x *gain* (aIB,G) and input volts = W/m2 x *sensitivity_uv*
    x 1e-6, so W/m2 = Sr x 1e6 / (gain x sensitivity_uv); 1.0 with the manual's example (G = 200 000 for a
    5 uV/(W/m2) sensor: "Solar radiation sensor settings [aIB]")."""
    return 1e6 / (gain * sensitivity_uv)
#: Text fields (the supervisor's information field "Id"), never a number.
TEXT_FIELDS = ("Id",)
#: The station's invalid marker in place of the unit letter (M211840EN-D Table 34 "Data validation").
INVALID = "#"

_KEY = re.compile(r"[A-Za-z][A-Za-z0-9]?\Z")
_VALUE = re.compile(r"(?P<number>[-+]?(?:\d+\.?\d*|\.\d+))?(?P<unit>[^\d.+\-])\Z")
_IDENT = re.compile(r"(?:[Rr][0-5]?|[Xx]U)\Z")


@dataclass(frozen=True)
class Message:
    """One reply line: address, echo (``R1``, ``r1``, ``XU``, ``TX`` ...), its ``Key=value`` fields in
    order, or the text of a ``TX`` message."""

    address: str
    ident: str
    fields: tuple[tuple[str, str], ...] = ()
    text: str = ""
    raw: bytes = b""

    @property
    def is_text(self) -> bool:
        return self.ident in ("TX", "tX")

    def settings(self) -> dict[str, str]:
        return dict(self.fields)


def parse_line(raw: bytes | str, *, crc: bool = False) -> Message:
    """One reply line (with or without ``<cr><lf>``) -> :class:`Message`; ProtocolError if it is not one.

    Spaces around a field are tolerated (the manual prints ``Sm=1.0M, Sx=2.2M``); with *crc* the last 3
    characters before ``<cr><lf>`` must be the CRC of the rest."""
    data = raw.encode("latin-1") if isinstance(raw, str) else raw
    body = data[:-2] if data.endswith(TERMINATOR) else data.rstrip(b"\r\n")
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        raise ProtocolError(DEVICE, "reply is not ASCII", raw=data) from None
    # The CRC's 3 characters are 0x40 | 6 bits: 0x7F (DEL) is one of them, not a control character of the line.
    printable = text[:-3] if crc else text
    if any(not (" " <= c <= "~") for c in printable):
        raise ProtocolError(DEVICE, "reply has control characters", raw=data)
    if crc:
        if len(text) < 5:
            raise ProtocolError(DEVICE, "reply too short to carry its CRC", raw=data)
        text, got = text[:-3], text[-3:]
        want = crc_text(text)
        if got != want:
            raise ProtocolError(DEVICE, f"reply CRC {got!r} is not {want!r}, the CRC of the line", raw=data)
    if len(text) < 2 or text[0] not in WXT_ADDRESSES:
        raise ProtocolError(DEVICE, "reply does not start with a device address", raw=data)
    address, rest = text[0], text[1:]
    if rest[:3] in ("TX,", "tX,"):
        return Message(address, rest[:2], text=rest[3:], raw=data)
    ident, *parts = rest.split(",")
    if not _IDENT.match(ident):
        raise ProtocolError(DEVICE, f"reply echoes {ident!r}, not a query the station answers", raw=data)
    fields = []
    for part in parts:
        key, eq, value = part.strip().partition("=")
        if not eq or not _KEY.match(key) or not value:
            raise ProtocolError(DEVICE, f"{address}{ident}: {part!r} is not a Key=value field", raw=data)
        fields.append((key, value))
    return Message(address, ident, tuple(fields), raw=data)


@dataclass(frozen=True)
class AsciiBadQuantity(BadQuantity):
    """A bad quantity of the ASCII protocol: ``register`` is where it came from (``"0R1 Sm"``), ``raw``
    the field as the station sent it (``("Sm=1.0#",)``)."""

    def describe(self) -> str:
        return f"{self.name} ({self.register}={str(self.raw[0]).partition('=')[2]!r}): {self.reason}"


@dataclass(frozen=True)
class Decoded:
    value: float | None
    problem: str | None = None
    letter: str = ""


def decode_field(spec: Field, value: str, where: str = "") -> Decoded:
    """A field's value text (``1.0M``) -> its value in the reported unit, or None and why it is not one.
    ProtocolError when the text is no number followed by a unit letter (the line is garbled)."""
    m = _VALUE.match(value)
    if m is None or (m["number"] is None and m["unit"] != INVALID):
        raise ProtocolError(DEVICE, f"{where}{spec.key}={value!r} is not a number and a unit letter")
    letter = m["unit"]
    if letter == INVALID:
        return Decoded(None, "the station's invalid marker '#' in place of the unit "
                             "(M211840EN-D Table 34 \"Data validation\")", letter)
    unit = spec.units.get(letter)
    if unit is None:
        known = ", ".join(f"{k} ({u.meaning})" for k, u in spec.units.items())
        return Decoded(None, f"unknown unit letter {letter!r} for {spec.key} ({spec.description}); "
                             f"expected {known}", letter)
    if unit.convert is None:
        return Decoded(None, f"{spec.key} in {unit.meaning} cannot be given in the reported unit", letter)
    number = unit.convert(float(m["number"]))
    if not math.isfinite(number):
        return Decoded(None, f"not a finite number ({number})", letter)
    return Decoded(number, None, letter)


class AsciiReading(Reading):
    """A :class:`~drivers.weather.Reading` with the heater's state from the letter after Vh
    (``heater``: "off", "on" or None where the station sent no valid Vh; ``heater_code`` the letter)
    and the reply lines it was read from (``lines``)."""

    def __init__(self, values: dict[str, float | None], bad: Iterable[BadQuantity] = (),
                 heater_code: str | None = None, lines: Iterable[bytes] = ()):
        super().__init__(values, bad)
        self.heater_code = heater_code
        self.heater = HEATER_STATES.get(heater_code) if heater_code else None
        self.lines: tuple[bytes, ...] = tuple(lines)


def decode_messages(messages: Iterable[Message], scales: Mapping[str, float] | None = None) -> AsciiReading:
    """Data messages -> weewx-named values (accumulations as the station's totals), each bad quantity
    named. Fields the driver does not report are not checked beyond their shape. *scales*: a factor per
    field key applied after its unit letter's conversion (``{"Sr": solar_scale(...)}``; none: 1)."""
    scales = scales or {}
    values: dict[str, float | None] = {}
    bad: list[BadQuantity] = []
    heater: str | None = None
    messages = list(messages)
    for msg in messages:
        where = f"{msg.address}{msg.ident} "
        for key, text in msg.fields:
            spec = FIELDS.get(key)
            if spec is None or key in TEXT_FIELDS:
                continue  # another sensor's field, or the information text
            d = decode_field(spec, text, where)
            if spec.name is None:
                continue
            values[spec.name] = d.value if d.value is None else d.value * scales.get(key, 1.0)
            if d.problem is not None:
                bad.append(AsciiBadQuantity(spec.name, f"{msg.address}{msg.ident} {key}", (f"{key}={text}",),
                                            d.problem))
            elif key == "Vh":
                heater = d.letter
    return AsciiReading(values, bad, heater, [m.raw for m in messages])


def _late_reply(raw: bytes, want: str) -> bool:
    """Whether *raw*, which is not a valid reply in this link's form, is a well-formed reply to another query
    (the other form's: a reply without CRC on a CRC link, or the reverse), not a garbled one of ours."""
    for crc in (False, True):
        try:
            return parse_line(raw, crc=crc).ident != want
        except ProtocolError:
            continue
    return False


class AsciiWeatherStation(WeatherStation):
    """A WXT530-series station polled in the ASCII protocol (``config.protocol = "ascii"``) on
    ``port`` (a pyserial URL; default ``config.port``)."""

    def __init__(self, config: WeatherConfig, *, port: str | None = None):
        self.config = config
        self.port = port or config.port
        self.link = SerialLink(DEVICE, self.port, config.baudrate, config.reconnect)
        self.lock = asyncio.Lock()
        self._totals: dict[str, float | None] = {}

    @property
    def address(self) -> str:
        return self.port

    def _t(self, timeout: float | None) -> float:
        return self.config.timeout_s if timeout is None else timeout

    async def connect(self, timeout: float | None = None) -> None:
        await self.link.open()

    async def close(self) -> None:
        async with self.lock:  # after the reading in flight: its next query would reopen the line
            await self.link.close()

    async def query(self, query: str, timeout: float | None = None) -> Message:
        """Send *query* (``R1``, ``XU`` ...) and return its reply; an unanswered query is sent again
        ``config.retries`` times. DeviceFault for the station's text message (``TX``)."""
        t = self._t(timeout)
        tries = self.config.retries + 1
        for _ in range(tries - 1):
            try:
                return await self._query_once(query, t)
            except DeviceTimeout:
                continue  # no answer: the same query again
        try:
            return await self._query_once(query, t)
        except DeviceTimeout as e:
            raise DeviceTimeout(DEVICE, e.message + (f" ({tries} tries)" if tries > 1 else ""), raw=e.raw) from None

    async def _query_once(self, query: str, timeout: float) -> Message:
        msg = await self.link.run(lambda port: self._transact(port, query, timeout))
        if msg.is_text:
            raise DeviceFault(DEVICE, f"station answered {query!r} with its text message {msg.text!r}", raw=msg.raw)
        return msg

    def _transact(self, port, query: str, timeout: float) -> Message:
        """One exchange in the link's thread: the reply to *query* from our address, skipping lines
        that answer another query or come from another address (late replies, other stations)."""
        cfg = self.config
        want = reply_ident(query, cfg.crc)
        text_ident = "tX" if cfg.crc else "TX"
        cmd = command_bytes(cfg.ascii_address, query, cfg.crc)
        port.reset_input_buffer()
        port.write(cmd)
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            raw = b""
            if remaining > 0:
                port.timeout = remaining
                raw = port.read_until(TERMINATOR)
            if not raw.endswith(TERMINATOR):
                raise DeviceTimeout(DEVICE, f"no reply to {cmd.decode().strip()!r} in {timeout} s",
                                    raw=raw or None)
            try:
                msg = parse_line(raw, crc=cfg.crc)
            except ProtocolError:
                if _late_reply(raw, want):
                    continue  # a whole reply to another query (one a timed-out caller left on the line)
                raise
            if msg.ident == text_ident:
                return msg  # from any address: a wrong address is answered "Sync/address error" by the station
            if msg.address == cfg.ascii_address and msg.ident == want:
                return msg

    @property
    def reported(self) -> frozenset[str] | None:
        """The weewx names the polled messages carry; None with the composite aR0, whose fields are the
        station's own setting (aIU), not the driver's to know."""
        if self.config.ascii_query == "composite":
            return None
        queries = MESSAGES + ((ANALOG,) if self.config.ascii_analog else ())
        return frozenset(n for q in queries for k in MESSAGE_FIELDS[q] if (n := FIELDS[k].name) is not None)

    @property
    def scales(self) -> dict[str, float]:
        """Sr's W/m2 per unit from the configured gain and sensitivity (:func:`solar_scale`)."""
        return {SOLAR: solar_scale(self.config.ascii_solar_gain, self.config.ascii_solar_sensitivity_uv)}

    async def read(self, timeout: float | None = None) -> AsciiReading:
        """One reading: aR1, aR2, aR3, aR5 (and aR4 with ``ascii_analog``), or aR0 (and aR4 with
        ``ascii_analog`` where aR0 came without Sr)."""
        cfg = self.config
        t = self._t(timeout)
        composite = cfg.ascii_query == "composite"
        queries = COMPOSITE if composite else MESSAGES + ((ANALOG,) if cfg.ascii_analog else ())
        async with self.lock:
            messages = [await self.query(q, t) for q in queries]
            if composite and cfg.ascii_analog and not any(k == SOLAR for k, _ in messages[0].fields):
                messages.append(await self.query(ANALOG, t))
        reading = decode_messages(messages, self.scales)
        for spec in FIELDS.values():
            if spec.accumulation and spec.name is not None and spec.name in reading:
                self._difference(reading, spec.name)
        return reading

    def _difference(self, values: dict[str, float | None], name: str) -> None:
        """weewx ``rain`` (and ``hail``): the amount since the previous reading, from the station's total."""
        total, last = values[name], self._totals.get(name)
        if total is None or last is None:
            values[name] = None
        else:
            values[name] = total - last if total >= last else total  # the counter was reset
        if total is not None:
            self._totals[name] = total

    async def identity(self, timeout: float | None = None) -> Identity:
        """From ``aXU``: [N] the device name, [V] the software version (both read-only), [A] the address
        ("Checking the current communication settings (aXU)"); the settings report no serial number."""
        async with self.lock:
            msg = await self.query("XU", timeout)
        s = msg.settings()
        return Identity(kind=DEVICE, model=f"{s.get('N', '?')} ({self.config.model})",
                        serial="n/a (not in the ASCII settings aXU)", firmware=s.get("V", "?"),
                        address=f"{self.port} (address {s.get('A', msg.address)})")
