"""The WXT530 ASCII protocol: the manual's own examples (tests/drivers/fixtures/wxt_ascii_transcripts.toml,
sources cited there) parsed by the driver, the manual's CRCs, unit letters, and the driver against the
weather emulator's ASCII line in its own process."""

import ast
import asyncio
import calendar
import dataclasses
import functools
import time
import tomllib
from pathlib import Path

import pytest

from controller.config import ConfigError, config_path, load
from drivers.base import DeviceFault, DeviceTimeout, NotConnected, ProtocolError
from drivers.config import WeatherConfig
from drivers.emulators import weather_ascii as emu
from drivers.emulators.launcher import load_configs, start_all
from drivers.emulators.state import SharedState
from drivers.emulators.weather_model import WeatherModel
from drivers.weather import BadQuantity, ModbusWeatherStation
from drivers.weather_ascii import (FIELDS, AsciiWeatherStation, command_bytes, crc_text, decode_messages,
                                   parse_line, solar_scale)

FIXTURE = Path(__file__).parent / "fixtures" / "wxt_ascii_transcripts.toml"
GOLDEN = tomllib.loads(FIXTURE.read_text())
DEFAULTS = WeatherConfig()
#: A summer noon at the emulated site (longitude -77.6: local solar noon near 17:10 UTC), for a sun that shines.
NOON = float(calendar.timegm((2024, 6, 21, 17, 0, 0)))


def decode(line: str, crc: bool = False, gain: float = DEFAULTS.ascii_solar_gain,
           sensitivity_uv: float = DEFAULTS.ascii_solar_sensitivity_uv):
    return decode_messages([parse_line(line, crc=crc)], {"Sr": solar_scale(gain, sensitivity_uv)})


# --- the manual's examples ----------------------------------------------------------------------------

@pytest.mark.parametrize("t", GOLDEN["reply"], ids=lambda t: t["reply"][:3] + " " + t["source"][:24])
def test_the_manuals_messages_parse(t):
    obs = decode(t["reply"], t.get("crc", False), t.get("solar_gain", DEFAULTS.ascii_solar_gain),
                 t.get("solar_sensitivity_uv", DEFAULTS.ascii_solar_sensitivity_uv))
    want = {k: None if v == "none" else v for k, v in t["expect"].items()}
    assert set(obs) == set(want), t["source"]
    for k, v in want.items():
        assert obs[k] == (None if v is None else pytest.approx(v, abs=1e-9)), (k, t["source"])
    assert sorted(b.name for b in obs.bad) == sorted(t.get("bad", []))
    assert all(isinstance(b, BadQuantity) and "'#'" in b.reason for b in obs.bad)
    assert obs.heater == t.get("heater", obs.heater)


def test_each_data_message_of_the_manual_is_covered():
    idents = {parse_line(t["reply"], crc=t.get("crc", False)).ident.upper() for t in GOLDEN["reply"]}
    assert {"R0", "R1", "R2", "R3", "R4", "R5"} <= idents


def test_an_invalid_field_is_none_and_the_rest_is_kept():
    obs = decode("0R1,Dn=236D,Dm=283D,Dx=031D,Sn=0.0M,Sm=1.0#,Sx=2.2M")
    assert obs["windSpeed"] is None and obs["windDir"] == 283.0 and obs["windGust"] == 2.2
    (b,) = obs.bad
    assert (b.name, b.register, b.raw) == ("windSpeed", "0R1 Sm", ("Sm=1.0#",))
    assert b.describe().startswith("windSpeed (0R1 Sm='1.0#'): the station's invalid marker '#'")


@pytest.mark.parametrize("t", GOLDEN["crc"], ids=lambda t: t["text"][:12])
def test_the_manuals_crcs(t):
    if t.get("consistent", True):
        assert crc_text(t["text"]) == t["crc"], t["source"]
        assert emu.crc_chars(t["text"]) == t["crc"]          # the emulator's own copy agrees
    else:  # the manual's aR1 reply example: no CRC-16 of its text is LFj; the driver refuses that line
        assert crc_text(t["text"]) != t["crc"]
        with pytest.raises(ProtocolError, match="reply CRC 'LFj' is not") as e:
            parse_line(t["text"] + t["crc"] + "\r\n", crc=True)
        assert e.value.device == "weather"


@pytest.mark.parametrize("query,crc_form", [("R1", b"0r1Goe"), ("R2", b"0r2Gje"), ("R3", b"0r3Kid"),
                                            ("R5", b"0r5Kcd"), ("R", b"0rBVT"), ("R0", b"0r0Kld")])
def test_the_crc_commands_are_the_manuals(query, crc_form):
    assert command_bytes("0", query, crc=True) == crc_form + b"\r\n"
    assert command_bytes("0", query) == b"0" + query.encode() + b"\r\n"


@pytest.mark.parametrize("t", GOLDEN["text"], ids=lambda t: t["message"])
def test_the_manuals_text_messages(t):
    msg = parse_line(t["reply"], crc=t.get("crc", False))
    assert msg.is_text and msg.text == t["message"]


def test_the_manuals_settings_message():
    (t,) = GOLDEN["settings"]
    s = parse_line(t["reply"]).settings()
    assert (s["N"], s["V"], s["A"], s["B"]) == (t["name"], t["version"], "0", "19200")


# --- unit letters -------------------------------------------------------------------------------------

@pytest.mark.parametrize("field,m_s", [("Sm=36.0K", 10.0), ("Sm=10.0S", 4.4704), ("Sm=10.0N", 5.144444444444445),
                                       ("Sm=3.5M", 3.5)])
def test_wind_unit_letters_become_m_s(field, m_s):
    obs = decode(f"0R1,Dm=283D,{field},{field.replace('Sm', 'Sx')}")
    assert obs["windSpeed"] == pytest.approx(m_s, rel=1e-12) and obs["windGust"] == pytest.approx(m_s, rel=1e-12)
    assert obs.bad == ()


def test_an_unknown_unit_letter_is_refused_in_one_line_naming_the_field():
    obs = decode("0R1,Dm=283D,Sm=2.3X,Sx=2.9M")
    assert obs["windSpeed"] is None and obs["windDir"] == 283.0 and obs["windGust"] == 2.9
    (b,) = obs.bad
    line = b.describe()
    assert "\n" not in line and "Sm" in line and "'X'" in line and "wind speed average" in line
    assert "M (m/s), K (km/h), S (mph), N (knots)" in line


def test_other_unit_letters():
    obs = decode("0R0,Pa=29.92I,Rc=0.50I,Ri=1.0I,Hc=2.0H,Hi=0.0H,Ta=-40.0F")
    assert obs["pressure"] == pytest.approx(1013.207, abs=1e-3) and obs["rain"] == pytest.approx(12.7)
    assert obs["rainRate"] == pytest.approx(25.4) and obs["outTemp"] == pytest.approx(-40.0)
    assert {b.name for b in obs.bad} == {"hail", "hailRate"}  # hits per no area: no hits/cm2 to give


@pytest.mark.parametrize("raw", [b"\x00\xff~#@!%&*?\r\n", b"0Q9,Sm=1.0M\r\n", b"0R1,Sm=1.0M,garbage\r\n",
                                 b"0R1,Sm=a.bM\r\n", b"0R1,Sm=\r\n", "0R1,Sm=1.0M\u00e9\r\n".encode("latin-1")])
def test_garbage_is_a_protocol_error_naming_the_device(raw):
    with pytest.raises(ProtocolError) as e:
        decode_messages([parse_line(raw)])
    assert e.value.device == "weather" and str(e.value).startswith("weather: ")


@pytest.mark.parametrize("gain,sensitivity_uv,sr,w_m2", [
    (200000.0, 5.0, "812.345678V", 812.345678),    # [G-AIB]'s example: G = 1/(5 uV), Sr is W/m2
    (1.0, 5.0, "0.004062V", 812.4),                # gain 1: Sr the input voltage, 4062 uV / 5 uV per W/m2
    (1000.0, 10.5, "8.529627V", 812.345428571),    # Sr in mV, a 10.5 uV/(W/m2) pyranometer
])
def test_sr_is_volts_times_gain_converted_to_w_m2(gain, sensitivity_uv, sr, w_m2):
    obs = decode(f"0R4,Tr=13.2C,Ra=0.0M,Sl=0.0V,Sr={sr}", gain=gain, sensitivity_uv=sensitivity_uv)
    assert set(obs) == {"radiation"} and obs.bad == ()     # Tr, Ra and Sl are read, not reported
    assert obs["radiation"] == pytest.approx(w_m2, rel=1e-9)


def test_the_manuals_scaling_example_is_a_factor_of_one():
    """[G-AIB]: a 5 uV/(W/m2) sensor and G = 200 000 give W/m2; these are the config's defaults."""
    assert solar_scale(200000.0, 5.0) == 1.0
    assert (DEFAULTS.ascii_solar_gain, DEFAULTS.ascii_solar_sensitivity_uv) == (200000.0, 5.0)


def test_an_invalid_sr_is_a_bad_radiation_and_an_invalid_tr_is_no_concern():
    obs = decode("0R4,Tr=111.3#,Ra=0.0M,Sl=0.001208V,Sr=0.000029#")
    assert obs["radiation"] is None and "outTemp" not in obs
    (b,) = obs.bad
    assert (b.name, b.register, b.raw) == ("radiation", "0R4 Sr", ("Sr=0.000029#",))
    assert decode("0R4,Tr=0.0#,Sr=1.5V").bad == ()


def test_every_reported_field_has_a_weewx_name_in_the_config():
    from drivers.config import WEEWX_UNITS
    assert {f.name for f in FIELDS.values() if f.name} <= set(WEEWX_UNITS)


# --- the emulator on its own --------------------------------------------------------------------------

def test_the_emulator_does_not_import_the_driver():
    """It may use drivers/config.py and the other emulator modules, nothing else of drivers/."""
    tree = ast.parse(Path(emu.__file__).read_text())
    relative = {(n.level, n.module or "") for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level}
    absolute = {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and not n.level}
    absolute |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert all(level == 1 or (level, module) == (2, "config") for level, module in relative), relative
    assert not any(m.startswith("drivers") for m in absolute), absolute


@pytest.fixture
def station_emu():
    state = SharedState.create()
    cfg = WeatherConfig()
    try:
        yield emu.WxtAscii(cfg, WeatherModel(cfg.emulator, 7, 1.7e9), lambda: 1.7e9, state), state
    finally:
        state.close()


def test_the_emulator_answers_the_manuals_bytes(station_emu):
    st, _ = station_emu
    assert st.handle(b"0r1yyy") == b"0tX,Use chksum GoeIU~\r\n"   # G-CRC, the arbitrary-CRC example
    assert st.handle(b"0XP") == b"0TX,Unknown cmd error\r\n"      # G-ERR: "0XP!0TX,Unknown cmd error"
    assert st.handle(b"1XU") == b"0TX,Sync/address error\r\n"     # G-ERR: "1XU!0TX,Sync/address error"
    assert st.handle(b"?") == b"0\r\n"
    for query in ("R1", "R2", "R3", "R4", "R5", "R0"):
        plain = st.handle(("0" + query).encode())
        with_crc = st.handle(command_bytes("0", query, crc=True)[:-2])   # the pty line strips the CR LF
        assert parse_line(plain).ident == query and parse_line(with_crc, crc=True).ident == "r" + query[1], query
    assert len(st.handle(b"0R").splitlines()) == 4                 # aR: aR1, aR2, aR3 and aR5


def test_the_emulators_sr_is_the_models_radiation_through_gain_and_sensitivity():
    """The emulator gives Sr as input volts x gain, six decimals ([G-AIB]); the driver undoes it."""
    state = SharedState.create()
    try:
        for gain, sensitivity_uv, step in ((200000.0, 5.0, 1e-6), (1.0, 5.0, 0.2), (1000.0, 10.5, 1e-3 / 10.5)):
            cfg = dataclasses.replace(WeatherConfig(), ascii_solar_gain=gain, ascii_solar_sensitivity_uv=sensitivity_uv)
            model = WeatherModel(cfg.emulator, 7, NOON)
            line = emu.WxtAscii(cfg, model, lambda: NOON, state).handle(b"0R4")
            assert line.startswith(b"0R4,Tr=") and b",Sr=" in line and line.endswith(b"V\r\n")
            assert len(parse_line(line).settings()["Sr"].partition(".")[2]) == 7    # six decimals + letter
            obs = decode_messages([parse_line(line)], {"Sr": solar_scale(gain, sensitivity_uv)})
            assert model.radiation(NOON) > 100
            assert obs["radiation"] == pytest.approx(model.radiation(NOON), abs=step / 2 + 1e-9), gain
    finally:
        state.close()


def test_the_emulators_composite_message_has_sr_with_the_analog_input(station_emu):
    st, state = station_emu
    assert b"Sr=" not in st.handle(b"0R0")                 # the composite set as before
    analog = emu.WxtAscii(dataclasses.replace(WeatherConfig(), ascii_analog=True), st.model, st.clock, state)
    assert parse_line(analog.handle(b"0R0")).fields[-1][0] == "Sr"


def test_the_emulators_invalid_fault_marks_every_unit(station_emu):
    st, state = station_emu
    state.set_fault("weather", "invalid")
    obs = decode_messages([parse_line(st.handle(b"0R" + n)) for n in (b"1", b"2", b"3", b"4", b"5")])
    assert all(v is None for v in obs.values()) and {b.name for b in obs.bad} == set(obs)


# --- the driver against the emulator (its own process) --------------------------------------------------

@pytest.fixture(scope="module")
def configs():
    c = load_configs(load, functools.partial(config_path, "devices"))
    frozen = dataclasses.replace(c.weather.emulator, time_scale=0.0)
    return dataclasses.replace(c, weather=dataclasses.replace(c.weather, protocol="ascii", emulator=frozen))


@pytest.fixture(scope="module")
def emus(configs):
    with start_all(configs, seed=7, devices=["weather"]) as e:
        yield e


@pytest.fixture
async def wx(emus, configs):
    dev = AsciiWeatherStation(configs.weather, port=emus.addresses["weather"]["ascii"])
    await dev.connect()
    try:
        yield dev
    finally:
        emus.clear("weather")
        await dev.close()


async def good_read(dev, within_s: float = 10.0):
    """Reads until one succeeds: after a fault the line may still carry its late or garbled replies."""
    deadline = time.monotonic() + within_s
    while True:
        try:
            return await dev.read()
        except (DeviceTimeout, ProtocolError, NotConnected):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.05)


def test_the_weather_emulator_announces_its_ascii_line(emus):
    a = emus.addresses["weather"]
    assert set(a) == {"tcp", "rtu", "ascii"} and a["ascii"].startswith("/dev/pts/") and a["ascii"] != a["rtu"]


async def test_the_driver_reads_wind_and_rain(wx):
    first = await wx.read()
    assert first["rain"] is None and first["rainRate"] is not None   # rain: the amount since the last read
    obs = await wx.read()
    for k in ("windSpeed", "windGust", "windDir", "rain", "rainRate", "outTemp", "outHumidity", "pressure"):
        assert obs[k] is not None, k
    assert obs["windGust"] >= obs["windSpeed"] >= 0 and obs["rain"] >= 0 and obs.bad == ()
    assert obs.heater in ("on", "off") and obs["supplyVoltage"] == 12.0
    assert obs["radiation"] >= 0 and [line[:3] for line in obs.lines] == [b"0R1", b"0R2", b"0R3", b"0R5", b"0R4"]
    ident = await wx.identity()
    assert ident.model.startswith("WXT536") and ident.firmware == "3.86" and ident.kind == "weather"


async def test_modbus_and_ascii_report_the_same_weather(wx, emus, configs):
    mb = ModbusWeatherStation(dataclasses.replace(configs.weather, protocol="modbus"), configs.weather_registers,
                              transport="rtu", port=emus.addresses["weather"]["rtu"])
    await mb.connect()
    try:
        modbus = await mb.read()
    finally:
        await mb.close()
    obs = await wx.read()
    for k in ("outTemp", "outHumidity", "pressure"):           # both one decimal, from one frozen model
        assert obs[k] == pytest.approx(modbus[k], abs=0.11), k
    # Modbus: SF 10 (0.05 W/m2 rounding); Sr: six decimals of W/m2 with the site's gain and sensitivity
    assert obs["radiation"] == pytest.approx(modbus["radiation"], abs=0.05 + 1e-6)


@pytest.fixture(scope="module")
def noon_emus(configs):
    """The weather emulator frozen at a sunny noon, its station at gain 1 (Sr the input voltage) and
    without Sr in its composite message (aIU,R bit 11 not set)."""
    frozen = dataclasses.replace(configs.weather.emulator, clock_offset_s=NOON - time.time())
    weather = dataclasses.replace(configs.weather, emulator=frozen, ascii_analog=False, ascii_solar_gain=1.0)
    noon = dataclasses.replace(configs, weather=weather)
    with start_all(noon, seed=7, devices=["weather"]) as e:
        yield noon, e


async def read_ascii(config, port):
    dev = AsciiWeatherStation(config, port=port)
    await dev.connect()
    try:
        return await dev.read()
    finally:
        await dev.close()


async def test_ascii_and_modbus_tcp_agree_on_radiation_in_the_sun(noon_emus):
    noon, e = noon_emus
    host, port = e.addresses["weather"]["tcp"].rsplit(":", 1)
    mb = ModbusWeatherStation(dataclasses.replace(noon.weather, protocol="modbus"), noon.weather_registers,
                              transport="tcp", host=host, tcp_port=int(port))
    await mb.connect()
    try:
        modbus = await mb.read()
    finally:
        await mb.close()
    driver = dataclasses.replace(noon.weather, ascii_analog=True)
    messages = await read_ascii(driver, e.addresses["weather"]["ascii"])
    composite = await read_ascii(dataclasses.replace(driver, ascii_query="composite"), e.addresses["weather"]["ascii"])
    sr = parse_line(messages.lines[-1]).settings()["Sr"]
    assert messages.lines[-1].startswith(b"0R4,") and sr.endswith("V") and float(sr[:-1]) < 0.01   # volts
    assert modbus["radiation"] > 100 and modbus.bad == () and messages.bad == ()
    # Modbus rounds to 0.1 W/m2 (SF 10); Sr to 1 uV, 0.2 W/m2 with a 5 uV/(W/m2) sensor at gain 1
    for obs in (messages, composite):
        assert obs["radiation"] == pytest.approx(modbus["radiation"], abs=0.05 + 0.1 + 1e-6)
    # aR0 without Sr (the station's aIU,R bit 11 unset): the driver asks aR4 for it
    assert [line[:3] for line in composite.lines] == [b"0R0", b"0R4"]


async def test_without_the_analog_key_no_radiation_is_read(noon_emus):
    noon, e = noon_emus
    obs = await read_ascii(noon.weather, e.addresses["weather"]["ascii"])
    assert "radiation" not in obs and len(obs.lines) == 4


async def test_crc_polling(emus, configs):
    dev = AsciiWeatherStation(dataclasses.replace(configs.weather, crc=True), port=emus.addresses["weather"]["ascii"])
    await dev.connect()
    try:
        obs = await dev.read()
        assert obs["windSpeed"] is not None and all(line[1:2] == b"r" for line in obs.lines)
        assert (await dev.identity()).firmware == "3.86"
    finally:
        await dev.close()


async def test_composite_polling(emus, configs):
    dev = AsciiWeatherStation(dataclasses.replace(configs.weather, ascii_query="composite"),
                              port=emus.addresses["weather"]["ascii"])
    await dev.connect()
    try:
        obs = await dev.read()
        assert len(obs.lines) == 1 and obs.lines[0].startswith(b"0R0,")     # Sr in aR0 (aIU,R bit 11): no aR4
        assert obs["windGust"] is not None and obs["rainRate"] is not None and obs["radiation"] is not None
    finally:
        await dev.close()


async def test_invalid_fault_gives_none_each_named(wx, emus):
    emus.inject("weather", "invalid")
    obs = await wx.read()
    assert all(v is None for v in obs.values()) and {b.name for b in obs.bad} == set(obs)
    emus.clear("weather")
    assert (await wx.read()).bad == ()


async def test_a_muted_station_is_a_timeout_naming_weather(wx, emus):
    emus.inject("weather", "mute")
    with pytest.raises(DeviceTimeout, match=r"^weather: no reply to '0R1' in 0.3 s \(2 tries\)") as e:
        await wx.read(timeout=0.3)
    assert e.value.device == "weather"
    emus.clear("weather")
    assert (await good_read(wx))["windSpeed"] is not None


async def test_an_unanswered_query_is_sent_again(wx, emus):
    emus.inject("weather", "mute", 1)       # the next query goes unanswered, then the station answers
    assert (await wx.read(timeout=1.0))["windSpeed"] is not None


@pytest.mark.parametrize("fault,param,errors", [("slow", 1.0, (DeviceTimeout,)),
                                                ("corrupt", None, (ProtocolError, DeviceTimeout))])
async def test_link_faults_then_recovery(wx, emus, fault, param, errors):
    emus.inject("weather", fault, param)
    with pytest.raises(errors) as e:
        await wx.read(timeout=0.2)
    assert e.value.device == "weather"
    emus.clear("weather")
    assert (await good_read(wx))["outTemp"] is not None


async def test_the_stations_text_message_is_a_device_fault(wx):
    with pytest.raises(DeviceFault, match="weather: station answered 'XP' with its text message 'Unknown cmd error'"):
        await wx.query("XP")


async def test_wind_in_km_h_is_converted(configs):
    kmh = dataclasses.replace(configs, weather=dataclasses.replace(configs.weather, wind_unit="K"))
    with start_all(kmh, seed=7, devices=["weather"]) as e:
        dev = AsciiWeatherStation(kmh.weather, port=e.addresses["weather"]["ascii"])
        await dev.connect()
        try:
            obs = await dev.read()
        finally:
            await dev.close()
    wind = parse_line(obs.lines[0]).settings()
    assert wind["Sm"].endswith("K") and obs["windSpeed"] == pytest.approx(float(wind["Sm"][:-1]) / 3.6)


# --- configuration ------------------------------------------------------------------------------------

def test_the_site_reads_its_station_in_ascii_and_a_config_that_does_not_say_stays_modbus(configs):
    site = load(config_path("devices", "weather.toml"), WeatherConfig)
    assert site.protocol == "ascii" and WeatherConfig().protocol == "modbus"
    assert (site.ascii_address, site.crc, site.wind_unit, site.ascii_query) == ("0", False, "M", "messages")
    assert WeatherConfig().ascii_analog is False and site.ascii_analog is True     # the site's pyranometer
    assert solar_scale(site.ascii_solar_gain, site.ascii_solar_sensitivity_uv) == 1.0


def test_a_bad_ascii_address_is_refused(tmp_path):
    p = tmp_path / "weather.toml"
    p.write_text('protocol = "ascii"\nascii_address = "#"\n')
    with pytest.raises(ConfigError, match="ascii_address: '#' is not one of"):
        load(p, WeatherConfig)


class _Line:
    """A serial line that has already received *lines* (what read_until hands out, one at a time)."""

    def __init__(self, *lines: bytes):
        self.lines, self.timeout, self.sent, self.resets = list(lines), None, b"", 0

    def reset_input_buffer(self):
        self.resets += 1  # the late reply arrives after the reset: the race this test is about

    def write(self, b):
        self.sent += b

    def read_until(self, terminator):
        return self.lines.pop(0) if self.lines else b""


def test_a_late_reply_of_the_other_form_is_skipped_and_a_garbled_one_of_ours_refused():
    dev = AsciiWeatherStation(dataclasses.replace(WeatherConfig(), crc=True), port="unused")
    late = b"0R1,Dn=236D,Dm=283D,Dx=031D,Sn=0.0M,Sm=1.0M,Sx=2.2M\r\n"       # a reply without CRC to aR1
    text = "0r1,Dm=283D,Sm=1.0M"
    ours = (text + crc_text(text)).encode() + b"\r\n"
    assert dev._transact(_Line(late, ours), "R1", 1.0).raw.startswith(b"0r1")
    bad = (text + "AAA").encode() + b"\r\n"
    with pytest.raises(ProtocolError, match="CRC"):
        dev._transact(_Line(bad, ours), "R1", 1.0)


def test_a_crc_character_may_be_del():
    """The CRC's characters are 0x40 | 6 bits, so 0x7F (DEL) is one of them: CI's reply of the emulated station,
    refused once as "control characters" when the readings' values happened to give it."""
    line = b"0r5,Th=24.2C,Vh=12.0N,Vs=12.0V,Vr=3.500V,Id=HEL___O\x7fs\r\n"
    assert crc_text(line[:-5].decode()) == "O\x7fs"
    assert parse_line(line, crc=True).fields
    with pytest.raises(ProtocolError, match="control characters"):
        parse_line(b"0r5,Th=24.2C,\x7fVh=12.0N" + crc_text("0r5,Th=24.2C,\x7fVh=12.0N").encode() + b"\r\n", crc=True)
