"""The serial line's close against an exchange in flight (pyserial's own loopback port, ``loop://``)."""

import asyncio
import threading

from drivers.config import Reconnect
from drivers.serial_link import SerialLink


async def test_close_waits_for_the_exchange_in_flight():
    # Closed under its reading thread, the port left that thread reading a closed file: pyserial raised a
    # TypeError from the thread, which the collection's shielded weather read never retrieved.
    link = SerialLink("test line", "loop://", 9600, Reconnect())
    await link.open()
    entered, release = threading.Event(), threading.Event()

    def exchange(port):
        entered.set()
        release.wait(10)
        port.write(b"R0\r\n")
        return port.read_until(b"\n")

    reply = asyncio.ensure_future(link.run(exchange))
    assert await asyncio.to_thread(entered.wait, 10)
    closing = asyncio.ensure_future(link.close())
    await asyncio.sleep(0)
    assert not closing.done() and link.port is not None  # held by the exchange, which cannot end yet
    release.set()
    assert await reply == b"R0\r\n"
    await closing
    assert link.port is None
