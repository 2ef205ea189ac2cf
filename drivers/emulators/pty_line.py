"""A serial line on a pseudo-terminal, served from an asyncio loop.

The emulator holds the pty master; the driver (or any serial program) opens
the slave path. The slave is put in raw mode and its fd kept open, so the
line keeps its settings and never hangs up between clients. Received bytes
are split at the device's terminator and handed to ``handler(line) -> reply``;
the line-level faults of the shared fault table are applied here:

* ``drop``/``mute``: the device hears nothing and says nothing (on a serial
  line a pulled cable and a hung device look the same to the host);
* ``slow=S``: every reply leaves S seconds late;
* ``corrupt``: the reply's bytes are garbled (terminator kept, so the host
  gets a whole but unparsable reply).
"""

from __future__ import annotations

import asyncio
import os
import random
import tty
from collections.abc import Callable

from .state import SharedState


class PtyLine:
    def __init__(self, device: str, terminator: bytes, handler: Callable[[bytes], bytes | None],
                 state: SharedState, seed: int = 0, reply_end: bytes = b"\r\n"):
        self.device, self.terminator, self.handler, self.state = device, terminator, handler, state
        self.reply_end = reply_end
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)
        self._buf = b""
        self._rng = random.Random(seed)
        self._loop: asyncio.AbstractEventLoop | None = None

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        loop.add_reader(self.master, self._readable)

    def close(self) -> None:
        if self._loop is not None:
            self._loop.remove_reader(self.master)
        os.close(self.master)
        os.close(self._slave)

    def _readable(self) -> None:
        try:
            data = os.read(self.master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return
        kind, param = self.state.fault(self.device)
        if kind in ("drop", "mute"):
            self._buf = b""
            return
        self._buf += data
        while self.terminator in self._buf:
            line, _, self._buf = self._buf.partition(self.terminator)
            reply = self.handler(line)
            if reply:
                self.send(reply, kind, param)
        if len(self._buf) > 4096:  # a runaway line without terminator: the device discards it
            self._buf = b""

    def send(self, reply: bytes, kind: str | None = None, param: float = 0.0) -> None:
        if kind is None:
            kind, param = self.state.fault(self.device)
        if kind in ("drop", "mute"):
            return
        if kind == "corrupt":
            reply = self._garble(reply)
        if kind == "slow":
            assert self._loop is not None
            self._loop.call_later(param, self._write, reply)
        else:
            self._write(reply)

    def _garble(self, reply: bytes) -> bytes:
        n = len(reply) - len(self.reply_end) if reply.endswith(self.reply_end) else len(reply)
        body = bytearray(reply[:n])
        for i in range(len(body)):
            if self._rng.random() < 0.5:
                body[i] = self._rng.choice(b"\x00\xff~#@!%&*?\x7f")
        return bytes(body) + reply[n:]

    def _write(self, data: bytes) -> None:
        try:
            os.write(self.master, data)
        except OSError:
            pass  # nobody reading and the pty buffer full: the bytes are lost, as on a real line
