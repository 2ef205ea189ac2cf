"""Weather station over Modbus RTU (serial) or Modbus TCP, through pymodbus 3.16.

The register map is data (:class:`~drivers.config.RegisterMap`, from
``configs/devices/*_registers.toml``): the driver reads the reported
registers in as few requests as the map allows, decodes int16 / uint16
(scaled) and float32 (two registers, word order from the map) with
``client.convert_from_registers``, turns the station's invalid marker into
``None``, and returns weewx names in METRICWX units. ``rain`` is the
accumulation since the previous read (None on the first), as weewx drivers
report it. One asyncio lock serialises the calls on the client.
"""

from __future__ import annotations

import asyncio
import math

from pymodbus.client import AsyncModbusSerialClient, AsyncModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

from .base import DeviceFault, DeviceTimeout, Identity, NotConnected, ProtocolError, WeatherStation
from .config import Register, RegisterMap, WeatherConfig

DEVICE = "weather"
_MAX_SPAN = 100
_MAX_GAP = 8


def spans(registers: list[Register]) -> list[tuple[str, int, int, list[Register]]]:
    """Group registers into (table, start, count, members) requests."""
    out: list[tuple[str, int, int, list[Register]]] = []
    for r in sorted(registers, key=lambda r: (r.table, r.address)):
        if out:
            table, start, count, members = out[-1]
            end = r.address + r.count
            if table == r.table and r.address <= start + count + _MAX_GAP and end - start <= _MAX_SPAN:
                out[-1] = (table, start, max(count, end - start), members + [r])
                continue
        out.append((r.table, r.address, r.count, [r]))
    return out


def decode(reg: Register, words: list[int], client_cls=AsyncModbusTcpClient) -> float | None:
    """Raw registers of *reg* -> value in its units, None if invalid; ProtocolError if out of range."""
    if len(words) != reg.count or any(not 0 <= w <= 0xFFFF for w in words):
        raise ProtocolError(DEVICE, f"{reg.name}: got registers {words!r}")
    dt = client_cls.DATATYPE
    if reg.type == "float32":
        ordered = words if reg.word_order == "big" else words[::-1]
        if (ordered[0] << 16 | ordered[1]) == (reg.invalid & 0xFFFFFFFF):
            return None
        value = float(client_cls.convert_from_registers(words, data_type=dt.FLOAT32, word_order=reg.word_order))
        if not math.isfinite(value):
            return None
    else:
        if words[0] == (reg.invalid & 0xFFFF):
            return None
        raw = client_cls.convert_from_registers(words, data_type=dt.INT16 if reg.type == "int16" else dt.UINT16)
        value = raw / reg.scale
    if not reg.minimum <= value <= reg.maximum:
        raise ProtocolError(DEVICE, f"{reg.name} = {value:g} {reg.units} is outside "
                                    f"[{reg.minimum:g}, {reg.maximum:g}] (register {reg.address})",
                            raw=bytes(b for w in words for b in w.to_bytes(2, "big")))
    return value


class ModbusWeatherStation(WeatherStation):
    def __init__(self, config: WeatherConfig, registers: RegisterMap, *, transport: str | None = None,
                 port: str | None = None, host: str | None = None, tcp_port: int | None = None):
        self.config, self.map = config, registers
        self.transport = transport or config.transport
        self.port = port or config.port
        self.host = host or config.host or "127.0.0.1"
        self.tcp_port = tcp_port or config.tcp_port
        self.client: AsyncModbusTcpClient | AsyncModbusSerialClient | None = None
        self.lock = asyncio.Lock()
        self._reported = [r for r in registers.registers if r.report]
        self._spans = spans(self._reported)
        self._last_rain: float | None = None

    @property
    def address(self) -> str:
        return f"{self.host}:{self.tcp_port}" if self.transport == "tcp" else self.port

    def _t(self, timeout):
        return self.config.timeout_s if timeout is None else timeout

    def _new_client(self, timeout: float):
        if self.transport == "tcp":
            return AsyncModbusTcpClient(self.host, port=self.tcp_port, timeout=timeout, retries=0,
                                        reconnect_delay=0)
        if not self.port:
            raise NotConnected(DEVICE, "no serial port configured for Modbus RTU")
        return AsyncModbusSerialClient(self.port, baudrate=self.config.baudrate, parity=self.config.parity,
                                       timeout=timeout, retries=0, reconnect_delay=0)

    async def connect(self, timeout: float | None = None) -> None:
        async with self.lock:
            await self._connect(self._t(timeout))

    async def _connect(self, timeout: float) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        last = "refused"
        for d in [0.0, *self.config.reconnect.delays()]:
            await asyncio.sleep(d)
            client = self._new_client(timeout)
            try:
                async with asyncio.timeout(timeout + 0.5):
                    ok = await client.connect()
            except (TimeoutError, OSError, ModbusException) as e:
                ok, last = False, str(e) or type(e).__name__
            if ok:
                self.client = client
                return
            client.close()
        raise NotConnected(DEVICE, f"cannot connect to {self.address} ({self.transport}): {last}")

    async def close(self) -> None:
        async with self.lock:
            if self.client is not None:
                self.client.close()
                self.client = None

    async def read_registers(self, table: str, address: int, count: int, timeout: float | None = None) -> list[int]:
        async with self.lock:
            return await self._read(table, address, count, self._t(timeout))

    async def _read(self, table: str, address: int, count: int, timeout: float) -> list[int]:
        if self.client is None or not self.client.connected:
            await self._connect(timeout)
        fn = self.client.read_input_registers if table == "input" else self.client.read_holding_registers
        try:
            async with asyncio.timeout(timeout):
                rr = await fn(address, count=count, device_id=self.config.unit_id)
        except (TimeoutError, ModbusIOException) as e:
            raise DeviceTimeout(DEVICE, f"no valid reply reading {table} {address}+{count} in {timeout} s "
                                        f"({e or 'timeout'})") from None
        except ConnectionException as e:
            self.client.close()
            self.client = None
            raise NotConnected(DEVICE, f"connection to {self.address} lost: {e}") from None
        except ModbusException as e:
            raise ProtocolError(DEVICE, f"bad reply reading {table} {address}+{count}: {e}") from None
        if rr.isError():
            code = getattr(rr, "exception_code", None)
            raise DeviceFault(DEVICE, f"Modbus exception code {code} reading {table} {address}+{count}")
        regs = list(getattr(rr, "registers", []))
        if len(regs) != count:
            raise ProtocolError(DEVICE, f"asked {count} registers at {address}, got {len(regs)}")
        return regs

    async def read(self, timeout: float | None = None) -> dict[str, float | None]:
        t = self._t(timeout)
        out: dict[str, float | None] = {}
        async with self.lock:
            for table, start, count, members in self._spans:
                regs = await self._read(table, start, count, t)
                for r in members:
                    out[r.name] = decode(r, regs[r.address - start: r.address - start + r.count])
        if "rain" in out:
            total = out["rain"]
            if total is None or self._last_rain is None:
                out["rain"] = None
            else:
                out["rain"] = total - self._last_rain if total >= self._last_rain else total  # counter reset
            self._last_rain = total if total is not None else self._last_rain
        return out

    async def identity(self, timeout: float | None = None) -> Identity:
        ident = [r for r in self.map.registers if r.quantity == "device_id"]
        firmware = "?"
        if ident:
            r = ident[0]
            word = (await self.read_registers(r.table, r.address, 1, timeout))[0]
            firmware = f"SW ..{word & 0xFF} (model code {word >> 8})"
        return Identity(kind=DEVICE, model=f"{self.map.station} ({self.config.model})",
                        serial="n/a (not in the Modbus map)", firmware=firmware, address=self.address)
