"""A pyserial line used from asyncio: one transaction at a time, each in a
worker thread, with reconnect-with-backoff and errors typed for the device."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import TypeVar

import serial

from .base import NotConnected
from .config import Reconnect

T = TypeVar("T")


class SerialLink:
    def __init__(self, device: str, url: str, baudrate: int, reconnect: Reconnect):
        self.device, self.url, self.baudrate, self.reconnect_policy = device, url, baudrate, reconnect
        self.port: serial.SerialBase | None = None
        self.lock = asyncio.Lock()

    async def open(self) -> None:
        if not self.url:
            raise NotConnected(self.device, "no serial URL configured")
        last = None
        for d in [0.0, *self.reconnect_policy.delays()]:
            await asyncio.sleep(d)
            try:
                self.port = await asyncio.to_thread(serial.serial_for_url, self.url, baudrate=self.baudrate,
                                                    timeout=1.0, write_timeout=1.0)
                return
            except (serial.SerialException, OSError, ValueError) as e:
                last = e
        raise NotConnected(self.device, f"cannot open {self.url}: {last}")

    async def close(self) -> None:
        """Close the line once the exchange in flight, if any, has ended: a port closed under a reading thread
        leaves that thread reading a closed file (pyserial then fails with a TypeError, not a SerialException),
        and its reply half-read."""
        async with self.lock:
            await self._close_port()

    async def _close_port(self) -> None:
        if self.port is not None:
            port, self.port = self.port, None
            await asyncio.to_thread(port.close)

    async def _finish(self, fn: Callable[[serial.SerialBase], T]) -> T:
        """``fn(port)`` in a thread that keeps the line until it ends, even when the caller is cancelled (a
        suspension mid-exchange): a thread cannot be stopped, and the next command would share the line
        with its unread reply."""
        work = asyncio.ensure_future(asyncio.to_thread(fn, self.port))
        try:
            return await asyncio.shield(work)
        except asyncio.CancelledError:
            await asyncio.wait([work])
            raise

    async def run(self, fn: Callable[[serial.SerialBase], T]) -> T:
        """Run ``fn(port)`` in a thread under the lock; a lost port is reopened once (with backoff)."""
        async with self.lock:
            if self.port is None:
                await self.open()
            try:
                return await self._finish(fn)
            except (serial.SerialException, OSError) as e:
                await self._close_port()
                try:
                    await self.open()
                except NotConnected:
                    raise NotConnected(self.device, f"serial line {self.url} lost: {e}") from None
                raise NotConnected(self.device, f"serial line {self.url} was lost and reopened; retry: {e}") from None
