"""The life of one emulator process: attach the shared state, serve, report
the address to the launcher, stop cleanly on SIGTERM / SIGINT."""

from __future__ import annotations

import asyncio
import contextlib
import signal
from collections.abc import Awaitable, Callable

from .state import SharedState

#: serve(state, stop_event) -> awaitable that sends the address via announce() and serves until stop.
Serve = Callable[[SharedState, Callable[[object], None], asyncio.Event], Awaitable[None]]


async def tick_until(stop: asyncio.Event, tick: Callable[[], None], period_s: float = 0.01) -> None:
    """Call ``tick`` (a device's motion, delays, ...) every ``period_s`` until ``stop`` is set."""
    while not stop.is_set():
        tick()
        with contextlib.suppress(TimeoutError):  # the tick period elapsed
            async with asyncio.timeout(period_s):
                await stop.wait()


def run_emulator(serve: Serve, state_name: str, conn) -> None:
    """Process entry: *conn* is the launcher's pipe end; the address (or an error line) goes there."""
    state = SharedState.attach(state_name)

    def announce(address: object) -> None:
        conn.send(("ok", address))
        conn.close()

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        await serve(state, announce, stop)

    try:
        asyncio.run(main())
    except Exception as e:  # noqa: BLE001 - reported to the launcher as one line, then the process ends
        try:
            conn.send(("error", f"{type(e).__name__}: {e}"))
        except (OSError, ValueError):
            pass
        raise SystemExit(1) from None
    finally:
        state.close()
