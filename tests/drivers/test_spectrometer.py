import asyncio

import numpy as np
import pytest

from drivers.base import NotConnected, ProtocolError
from drivers.shutter import SC10Shutter
from drivers.spectrometer import LinkSpectrometer

BANDS, PIXELS, PERIOD = 8, 40, 0.005


@pytest.fixture
async def sp(emulators, configs):
    host, port = emulators.addresses["spectrometer"].rsplit(":", 1)
    dev = LinkSpectrometer(configs.spectrometer, host=host, port=int(port))
    await dev.connect()
    await dev.configure(bands=BANDS, pixels=PIXELS, line_period_s=PERIOD, integration_s=0.002)
    yield dev
    try:
        await dev.stop()
    except Exception:  # noqa: BLE001 - a test may have left the link dead
        pass
    await dev.close()


async def take(dev, n):
    out = []
    async for f in dev.frames():
        out.append(f)
        if len(out) == n:
            break
    return out


async def test_lines_in_order_at_the_line_rate(sp):
    ident = await sp.identity()
    assert ident.serial == "EMU-MISI-0001"
    await sp.arm()
    t0 = asyncio.get_running_loop().time()
    await sp.start()
    frames = await take(sp, 40)
    took = asyncio.get_running_loop().time() - t0
    last = await sp.stop()
    assert [f.index for f in frames] == list(range(40))
    assert frames[0].counts.shape == (PIXELS, BANDS) and frames[0].counts.dtype == np.uint16
    assert took >= 39 * PERIOD * 0.95
    assert frames[-1].device_time_s == pytest.approx(39 * PERIOD)
    assert last >= 39
    assert (await sp.status())["state"] == "configured"


async def test_shutter_state_reaches_the_frames(sp, emulators, configs):
    sh = SC10Shutter(configs.shutter, url=emulators.addresses["shutter"])
    await sh.connect()
    await sh.shut()
    await sp.arm()
    await sp.start()
    dark = await take(sp, 5)
    await sh.open()
    await asyncio.sleep(0.02)
    lit = [f for f in await take(sp, 12) if not f.shutter_closed]
    await sp.stop()
    await sh.shut()
    await sh.close()
    assert all(f.shutter_closed for f in dark) and lit
    bias = configs.spectrometer.emulator.bias_counts
    assert abs(np.mean([f.counts.mean() for f in dark]) - bias) < 2.0
    assert np.mean([f.counts.mean() for f in lit]) > bias + 500


async def test_frame_drop_is_reported_not_filled(sp, emulators):
    emulators.inject("spectrometer", "frame_drop", 10)
    await sp.arm()
    await sp.start()
    got = await take(sp, 9)
    with pytest.raises(ProtocolError, match="missing lines 9 "):
        await take(sp, 1)
    (after,) = await take(sp, 1)
    assert [f.index for f in got] == list(range(9)) and after.index == 10
    emulators.clear("spectrometer")
    await sp.stop()


async def test_corrupt_payload_is_a_protocol_error_then_recovery(sp, emulators):
    await sp.arm()
    await sp.start()
    await take(sp, 2)
    emulators.inject("spectrometer", "corrupt")
    with pytest.raises(ProtocolError, match="CRC"):
        await take(sp, 50)
    emulators.clear("spectrometer")
    await sp.stop()
    await sp.arm()
    await sp.start()
    assert [f.index for f in await take(sp, 3)] == [0, 1, 2]


async def test_drop_connection_then_reconnect(sp, emulators):
    await sp.arm()
    await sp.start()
    await take(sp, 2)
    emulators.inject("spectrometer", "drop")
    with pytest.raises(NotConnected):
        await take(sp, 1000)
    emulators.clear("spectrometer")
    await sp.reconnect()
    await sp.arm()
    await sp.start()
    assert len(await take(sp, 3)) == 3


async def test_refusals(sp):
    with pytest.raises(ProtocolError, match="cannot START"):
        await sp.start()
    with pytest.raises(ProtocolError, match="integration_us"):
        await sp.configure(bands=4, pixels=4, line_period_s=0.001, integration_s=0.01)
