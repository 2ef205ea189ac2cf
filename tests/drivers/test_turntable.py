import asyncio

import pytest

from drivers.base import DeviceFault, DeviceTimeout, ProtocolError
from drivers.turntable import ZaberTurntable


@pytest.fixture
async def tt(emulators, configs):
    dev = ZaberTurntable(configs.turntable, url=emulators.addresses["turntable"])
    await dev.connect()
    yield dev
    await dev.close()


async def test_identity_and_settings(tt, configs):
    ident = await tt.identity()
    assert ident.serial == configs.turntable.emulator.serial
    assert ident.firmware == configs.turntable.emulator.firmware
    assert "30222" in ident.model
    r = await tt.command("get maxspeed")
    assert int(r.data) == round(configs.turntable.maxspeed_deg_s * tt.per * 1.6384)


async def test_home_move_and_encoder(tt, emulators):
    await tt.move_abs_deg(3.0)
    await tt.home()
    assert "WR" not in await tt.warnings()
    assert await tt.position_deg() == 0.0
    t0 = asyncio.get_running_loop().time()
    await tt.move_abs_deg(10.0)
    took = asyncio.get_running_loop().time() - t0
    # 10 deg at 20 deg/s max and 40 deg/s2: triangle-free trapezoid of 0.5 s + 0.5 s ramp = 1.0 s
    assert 0.9 < took < 2.0
    assert abs(await tt.position_deg() - 10.0) < 1.0 / tt.per
    assert abs(await tt.encoder_deg() - 10.0) < 5.0 / tt.per
    assert abs(emulators.true_angle_deg() - 10.0) < 1.0 / tt.per


async def test_move_no_wait_is_busy_then_idle(tt):
    await tt.move_abs_deg(0.0)
    await tt.move_abs_deg(5.0, wait=False)
    assert await tt.is_busy()
    await tt.wait_idle()
    assert not await tt.is_busy()


async def test_fly_and_stop(tt, emulators):
    await tt.move_abs_deg(0.0)
    await tt.fly(2.0)
    await asyncio.sleep(0.6)
    a = await tt.position_deg()
    await asyncio.sleep(0.5)
    b = await tt.position_deg()
    assert (b - a) / 0.5 == pytest.approx(2.0, rel=0.15)  # cruising at 2 deg/s
    await tt.stop()
    p = await tt.position_deg()
    await asyncio.sleep(0.1)
    assert await tt.position_deg() == p
    assert abs(emulators.true_angle_deg() - p) < 1.0 / tt.per


async def test_rejections(tt):
    with pytest.raises(DeviceFault, match="BADCOMMAND"):
        await tt.command("frobnicate")
    with pytest.raises(DeviceFault, match="outside the limits"):
        await tt.move_abs_deg(1000.0)
    with pytest.raises(DeviceFault, match="BADDATA"):
        await tt.command(f"move abs {10**9}")


@pytest.mark.parametrize("fault,flag", [("stall", "FS"), ("encoder", "FQ"), ("limit", "WL")])
async def test_axis_faults_then_recovery(tt, emulators, fault, flag):
    await tt.move_abs_deg(0.0)
    await tt.move_abs_deg(20.0, wait=False)
    await asyncio.sleep(0.2)
    emulators.inject("turntable", fault)
    await asyncio.sleep(0.05)
    with pytest.raises(DeviceFault, match=flag):
        await tt.wait_idle()
    stopped = await tt.position_deg()
    assert 0.0 < stopped < 20.0
    emulators.clear("turntable")
    await tt.move_abs_deg(1.0)
    assert abs(await tt.position_deg() - 1.0) < 1.0 / tt.per


@pytest.mark.parametrize("fault,error", [("mute", DeviceTimeout), ("drop", DeviceTimeout),
                                         ("corrupt", ProtocolError), ("slow", DeviceTimeout)])
async def test_line_faults_then_recovery(tt, emulators, fault, error):
    emulators.inject("turntable", fault, 0.4 if fault == "slow" else None)
    with pytest.raises(error) as e:
        await tt.position_deg(timeout=0.2)
    assert e.value.device == "turntable"
    emulators.clear("turntable")
    await asyncio.sleep(0.3)  # let a late reply of the slow fault arrive; the driver discards it
    assert isinstance(await tt.position_deg(), float)


async def test_slow_reply_within_timeout(tt, emulators):
    emulators.inject("turntable", "slow", 0.1)
    t0 = asyncio.get_running_loop().time()
    await tt.position_deg(timeout=1.0)
    assert asyncio.get_running_loop().time() - t0 >= 0.1
