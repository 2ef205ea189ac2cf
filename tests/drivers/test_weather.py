import asyncio
import dataclasses
import shutil
import subprocess

import pytest

from controller.config import config_path, load
from drivers.base import DeviceFault, DeviceTimeout, NotConnected, ProtocolError
from drivers.config import RegisterMap
from drivers.emulators.launcher import start_all
from drivers.weather import ModbusWeatherStation

WEEWX = {"outTemp", "outHumidity", "pressure", "windDir", "windSpeed", "windGust", "radiation", "rain",
         "rainRate", "dewpoint"}


def station(emulators, configs, transport):
    host, port = emulators.addresses["weather"]["tcp"].rsplit(":", 1)
    return ModbusWeatherStation(configs.weather, configs.weather_registers, transport=transport,
                                port=emulators.addresses["weather"]["rtu"], host=host, tcp_port=int(port))


@pytest.fixture(params=["tcp", "rtu"])
async def wx(request, emulators, configs):
    dev = station(emulators, configs, request.param)
    await dev.connect()
    yield dev
    await dev.close()


async def test_read_gives_weewx_names_in_range(wx):
    first = await wx.read()
    assert set(first) == WEEWX
    assert first["rain"] is None  # no previous accumulation to difference against
    obs = await wx.read()
    assert obs["rain"] == 0.0  # weather frozen: nothing fell between the reads
    assert -50 <= obs["outTemp"] <= 60 and 0 <= obs["outHumidity"] <= 100
    assert 900 <= obs["pressure"] <= 1100 and 0 <= obs["windDir"] < 360
    assert obs["windGust"] >= obs["windSpeed"] >= 0 and obs["radiation"] >= 0
    assert obs["dewpoint"] <= obs["outTemp"]
    ident = await wx.identity()
    assert "WXT" in ident.model and "model code 6" in ident.firmware


def mbpoll(args):
    exe = shutil.which("mbpoll")
    if exe is None:
        pytest.skip("mbpoll (Debian package 'mbpoll') is not installed: apt-get install -y mbpoll")
    out = subprocess.run([exe, *args], capture_output=True, text=True, timeout=20).stdout
    return [int(line.split("]:")[1].split()[0]) for line in out.splitlines() if "]:" in line]


@pytest.mark.parametrize("transport", ["tcp", "rtu"])
async def test_mbpoll_reads_what_the_driver_reports(emulators, configs, transport):
    dev = station(emulators, configs, transport)
    await dev.connect()
    obs = await dev.read()
    await dev.close()
    common = ["-a", "1", "-t", "3", "-0", "-1"]
    if transport == "tcp":
        host, port = emulators.addresses["weather"]["tcp"].rsplit(":", 1)
        where = ["-m", "tcp", "-p", port]
        target = host
    else:
        where = ["-m", "rtu", "-b", "19200", "-P", "none"]
        target = emulators.addresses["weather"]["rtu"]
    regs = {r.name: r for r in configs.weather_registers.registers if r.report and r.name != "rain"}
    for name, reg in regs.items():
        (raw,) = await asyncio.to_thread(mbpoll, where + common + ["-r", str(reg.address), "-c", "1", target])
        if reg.type == "int16" and raw > 32767:
            raw -= 65536
        assert raw / reg.scale == pytest.approx(obs[name], abs=1e-9), name


async def test_exception_code_then_recovery(wx, emulators):
    emulators.inject("weather", "exception", 4)
    with pytest.raises(DeviceFault, match="exception code 4"):
        await wx.read()
    emulators.clear("weather")
    assert (await wx.read())["outTemp"] is not None


async def test_invalid_registers_become_none(wx, emulators):
    emulators.inject("weather", "invalid")
    obs = await wx.read()
    assert all(v is None for v in obs.values())
    emulators.clear("weather")
    assert all(v is not None for k, v in (await wx.read()).items() if k != "rain")


@pytest.mark.parametrize("fault,errors", [("mute", (DeviceTimeout,)), ("slow", (DeviceTimeout,)),
                                          ("corrupt", (DeviceTimeout, ProtocolError)),
                                          ("drop", (DeviceTimeout, NotConnected))])
async def test_link_faults_then_recovery(wx, emulators, fault, errors):
    emulators.inject("weather", fault, 0.6 if fault == "slow" else None)
    await asyncio.sleep(0.05)
    with pytest.raises(errors) as e:
        await wx.read(timeout=0.3)
    assert e.value.device == "weather"
    emulators.clear("weather")
    await asyncio.sleep(0.5)
    for _ in range(3):  # the first read after a fault may still meet a stale reply
        try:
            obs = await wx.read()
            break
        except (DeviceTimeout, ProtocolError, NotConnected):
            await asyncio.sleep(0.2)
    assert obs["outTemp"] is not None


async def test_maximet_float32_map(configs):
    maximet = load(config_path("devices/maximet_registers.toml"), RegisterMap)
    cfg = dataclasses.replace(configs, weather_registers=maximet)
    with start_all(cfg, seed=3, devices=["weather"]) as emus:
        host, port = emus.addresses["weather"]["tcp"].rsplit(":", 1)
        dev = ModbusWeatherStation(cfg.weather, maximet, transport="tcp", host=host, tcp_port=int(port))
        await dev.connect()
        obs = await dev.read()
        assert set(obs) == WEEWX and -50 < obs["outTemp"] < 60
        (hi, lo) = await dev.read_registers("holding", 6, 2)
        import struct
        assert struct.unpack(">f", struct.pack(">HH", hi, lo))[0] == pytest.approx(obs["outTemp"])
        emus.inject("weather", "invalid")
        assert all(v is None for v in (await dev.read()).values())
        await dev.close()
