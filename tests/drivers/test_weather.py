import asyncio
import dataclasses
import shutil
import struct
import subprocess
import time

import pytest

from controller.config import config_path, load
from drivers.base import DeviceFault, DeviceTimeout, NotConnected, ProtocolError
from drivers.config import RegisterMap
from drivers.emulators.launcher import start_all
from drivers.weather import ModbusWeatherStation

#: What the WXT530 map reports: table 3's wind speed and rain rows are not in it (see its header).
WXT = {"outTemp", "outHumidity", "pressure", "windDir", "radiation", "dewpoint"}
WEEWX = WXT | {"windSpeed", "windGust", "rain", "rainRate"}


def station(emulators, configs, transport, **kw):
    host, port = emulators.addresses["weather"]["tcp"].rsplit(":", 1)
    return ModbusWeatherStation(kw.pop("config", configs.weather), configs.weather_registers, transport=transport,
                                port=emulators.addresses["weather"]["rtu"], host=host, tcp_port=int(port), **kw)


@pytest.fixture(params=["tcp", "rtu"])
async def wx(request, emulators, configs):
    dev = station(emulators, configs, request.param)
    await dev.connect()
    yield dev
    await dev.close()


async def test_read_gives_weewx_names_in_range(wx):
    obs = await wx.read()
    assert set(obs) == WXT and obs.bad == ()
    assert -50 <= obs["outTemp"] <= 60 and 0 <= obs["outHumidity"] <= 100
    assert 900 <= obs["pressure"] <= 1100 and 0 <= obs["windDir"] < 360
    assert obs["radiation"] >= 0 and obs["dewpoint"] <= obs["outTemp"]
    ident = await wx.identity()
    assert "WXT" in ident.model and "model code 6" in ident.firmware and "SW ..86" in ident.firmware


def mbpoll(args):
    exe = shutil.which("mbpoll")
    if exe is None:
        pytest.skip("mbpoll (Debian package 'mbpoll') is not installed: apt-get install -y mbpoll")
    out = subprocess.run([exe, *args], capture_output=True, text=True, timeout=20).stdout
    return [int(line.split("]:")[1].split()[0]) for line in out.splitlines() if "]:" in line]


def mbpoll_input(emulators, transport, address, count):
    """Input registers [address, address + count) as int16, read by mbpoll (-0: PDU addresses)."""
    if transport == "tcp":
        host, port = emulators.addresses["weather"]["tcp"].rsplit(":", 1)
        where, target = ["-m", "tcp", "-p", port], host
    else:
        where = ["-m", "rtu", "-b", "19200", "-d", "8", "-P", "none", "-s", "1"]
        target = emulators.addresses["weather"]["rtu"]
    raw = mbpoll(where + ["-a", "1", "-t", "3", "-0", "-1", "-r", str(address), "-c", str(count), target])
    assert len(raw) == count, f"mbpoll read {raw} at {address}+{count} over {transport}"
    return [r - 65536 if r > 32767 else r for r in raw]


@pytest.mark.parametrize("transport", ["tcp", "rtu"])
async def test_mbpoll_reads_what_the_driver_reports(emulators, configs, transport):
    dev = station(emulators, configs, transport)
    await dev.connect()
    obs = await dev.read()
    await dev.close()
    for reg in (r for r in configs.weather_registers.registers if r.report):
        (raw,) = await asyncio.to_thread(mbpoll_input, emulators, transport, reg.address, 1)
        assert raw / reg.scale == pytest.approx(obs[reg.name], abs=1e-9), reg.name


async def test_mbpoll_reads_the_vendors_addresses(emulators):
    """M211840EN-G tables 2 and 3: 0x001F air temperature, 0x0027 wind chill (x10 degC, signed);
    0x000A..0x000D humidity (0..1000) over RTU 19200 8N1; 0x001F..0x0022 temperatures (-500..600)."""
    (t,) = await asyncio.to_thread(mbpoll_input, emulators, "tcp", 0x001F, 1)
    (wc,) = await asyncio.to_thread(mbpoll_input, emulators, "tcp", 0x0027, 1)
    assert -500 <= t <= 600 and -600 <= wc <= 700
    assert wc <= t + 5 and t - wc < 200          # wind chill: not above the air, and near it
    humidity = await asyncio.to_thread(mbpoll_input, emulators, "rtu", 10, 4)
    assert all(0 <= h <= 1000 for h in humidity)
    temps = await asyncio.to_thread(mbpoll_input, emulators, "tcp", 31, 4)
    assert all(-500 <= x <= 600 for x in temps) and temps[1] <= temps[3] <= temps[2]  # min <= avg <= max


async def test_exception_code_then_recovery(wx, emulators):
    emulators.inject("weather", "exception", 4)
    with pytest.raises(DeviceFault, match="exception code 4"):
        await wx.read()
    emulators.clear("weather")
    assert (await wx.read())["outTemp"] is not None


async def test_invalid_registers_become_none_each_named(wx, emulators):
    emulators.inject("weather", "invalid")
    obs = await wx.read()
    assert all(v is None for v in obs.values())
    assert {b.name for b in obs.bad} == WXT and all("invalid marker 32767" in b.reason for b in obs.bad)
    emulators.clear("weather")
    obs = await wx.read()
    assert all(v is not None for v in obs.values()) and obs.bad == ()


@pytest.mark.parametrize("fault,errors", [("mute", (DeviceTimeout,)), ("slow", (DeviceTimeout,)),
                                          ("corrupt", (DeviceTimeout, ProtocolError)),
                                          ("drop", (DeviceTimeout, NotConnected))])
async def test_link_faults_then_recovery(wx, emulators, fault, errors):
    timeout_s = 0.3
    # A slow reply must come after every try has given up: the driver sends the query again (config.retries),
    # and a reply late by less than all tries together may answer the last one, which is a good reading.
    slow_s = 4 * (wx.config.retries + 1) * timeout_s
    emulators.inject("weather", fault, slow_s if fault == "slow" else None)
    with pytest.raises(errors) as e:
        await wx.read(timeout=timeout_s)
    assert e.value.device == "weather"
    emulators.clear("weather")
    obs = await first_good_read(wx)
    assert obs["outTemp"] is not None


async def first_good_read(wx, within_s: float = 20.0):
    """Reads until one succeeds: the first reads after a fault may still meet stale (late) replies, and how
    many depends on the machine's load, not on the driver."""
    deadline = time.monotonic() + within_s
    while True:
        try:
            return await wx.read()
        except (DeviceTimeout, ProtocolError, NotConnected):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.1)


@pytest.mark.parametrize("transport", ["tcp", "rtu"])
async def test_a_query_without_answer_is_sent_again(emulators, configs, transport):
    """Vaisala's advice (M211840EN-G, "Modbus"): the master sends an unanswered query again.
    mute=1 swallows one reply and then answers: one retry gets the reading, none does not."""
    dev = station(emulators, configs, transport)
    await dev.connect()
    try:
        emulators.inject("weather", "mute", 1)
        # Each try has the whole timeout: 2 s, not 0.5, so that a loaded machine's late answer to the second
        # try still counts (a 0.5 s one timed out in a CI run with the hypervisor stealing time).
        assert (await dev.read(timeout=2.0))["outTemp"] is not None
    finally:
        await dev.close()
    once = station(emulators, configs, transport, config=dataclasses.replace(configs.weather, retries=0))
    await once.connect()
    try:
        emulators.inject("weather", "mute", 1)
        with pytest.raises(DeviceTimeout):
            await once.read(timeout=0.5)
        for _ in range(3):  # the swallowed query's late reply is not sent, but RTU may hold a partial frame
            try:
                assert (await once.read())["outTemp"] is not None
                break
            except (DeviceTimeout, ProtocolError):
                pass
        else:
            pytest.fail("no reading after the mute cleared")
    finally:
        await once.close()


async def test_maximet_report_layout(configs):
    """The MaxiMet map is built from its REPORT list; the emulator lays the same list out itself."""
    maximet = load(config_path("devices", "maximet_registers.toml"), RegisterMap)
    cfg = dataclasses.replace(configs, weather_registers=maximet)
    with start_all(cfg, seed=3, devices=["weather"]) as emus:
        host, port = emus.addresses["weather"]["tcp"].rsplit(":", 1)
        dev = ModbusWeatherStation(cfg.weather, maximet, transport="tcp", host=host, tcp_port=int(port),
                                   powered_at=-1e9)
        await dev.connect()
        obs = await dev.read()
        assert set(obs) == WEEWX and -50 < obs["outTemp"] < 60 and obs.bad == ()
        assert obs["windGust"] >= obs["windSpeed"] >= 0
        node = await dev.read_registers("holding", 0, 2)          # 40001-2: NODE first
        assert bytes(b for w in node for b in w.to_bytes(2, "big")).rstrip(b"\0") == b"Q"
        hi, lo = await dev.read_registers("holding", 20, 2)       # TEMP is the 11th field: 40021-22
        assert struct.unpack(">f", struct.pack(">HH", hi, lo))[0] == pytest.approx(obs["outTemp"])
        emus.inject("weather", "invalid")
        obs = await dev.read()
        assert all(v is None for v in obs.values()) and {b.name for b in obs.bad} == WEEWX
        assert all("0x7FFFFFFF" in b.reason for b in obs.bad)
        await dev.close()
