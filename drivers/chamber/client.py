"""Modbus TCP client of the chamber PLC (pymodbus, synchronous: the worker's loop is threaded).

Every failure is a :class:`ChamberError` whose message names the reason, so the caller can stop
the bench and record it: no connection or no answer (:class:`ChamberConnectionError`), a Modbus
exception response or bytes that are no Modbus answer (:class:`ChamberProtocolError`), a counter
that stopped (:class:`HeartbeatLost`). Bad set-points are a ValueError naming the signal, raised
before anything is sent.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from pymodbus.client import ModbusTcpClient
from pymodbus.constants import ExcCodes
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

from core.validation import in_range
from drivers.chamber.register_map import RegisterMap, Signal, Value, load_register_map

DEFAULT_PORT = 502


class ChamberError(Exception):
    """A chamber fault: the message names it."""


class ChamberConnectionError(ChamberError):
    """No connection to the PLC, or no answer within the time-out."""


class ChamberProtocolError(ChamberError):
    """The PLC answered with a Modbus exception, or with something that is not an answer."""


class HeartbeatLost(ChamberError):
    """The PLC's heartbeat counter did not change within the time allowed."""

    def __init__(self, message: str, reading: ChamberReading) -> None:
        super().__init__(message)
        self.reading = reading


@dataclass(frozen=True)
class ChamberSetpoints:
    """What the chamber is told to do."""

    temperature_c: float
    humidity_pct: float
    salt_spray: bool = False
    sand_dust: bool = False
    run: bool = True

    def as_signals(self) -> dict[str, Any]:
        """The set-points by their register-map names."""
        return {"temperature_setpoint": self.temperature_c,
                "humidity_setpoint": self.humidity_pct, "salt_spray": self.salt_spray,
                "sand_dust": self.sand_dust, "run": self.run}


@dataclass(frozen=True)
class ChamberReading:
    """One read of every signal, scaled to the map's units (°C, %)."""

    time_s: float  # the client's clock when the read completed
    temperature_c: float
    humidity_pct: float
    state: str
    alarms: frozenset[str]
    heartbeat: int
    setpoints: ChamberSetpoints  # as the PLC reports them
    values: Mapping[str, Value]  # every signal of the map by name, extras included

    @property
    def alarm_active(self) -> bool:
        return bool(self.alarms)


EXCEPTION_NAMES = {code.value: code.name.lower().replace("_", " ") for code in ExcCodes}


class ChamberClient:
    """The chamber PLC at ``host:port``, Modbus unit ``unit``, read and written through ``map``.

    Reconnects by itself: after a failure the next call tries again, but not before the back-off
    delay (``reconnect_delay`` doubling up to ``reconnect_delay_max``) has passed; until then calls
    fail at once, so a polling loop is never held up. The back-off runs on the wall clock (it is
    about the network); ``clock`` (seconds) times the heartbeat supervision and stamps readings:
    pass a virtual clock for a virtual-time run.
    """

    def __init__(self, host: str, port: int = DEFAULT_PORT, unit: int = 1,
                 register_map: RegisterMap | None = None, *, timeout: float = 1.0,
                 heartbeat_timeout: float = 5.0, reconnect_delay: float = 0.2,
                 reconnect_delay_max: float = 10.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.host, self.port = host, int(in_range("port", port, 0, 65535))
        self.unit = int(in_range("unit", unit, 0, 255))
        self.map = register_map if register_map is not None else load_register_map()
        self.timeout = in_range("timeout", timeout, 0.0, low_open=True, unit="s")
        self.heartbeat_timeout = in_range("heartbeat_timeout", heartbeat_timeout, 0.0,
                                          low_open=True, unit="s")
        self.reconnect_delay = in_range("reconnect_delay", reconnect_delay, 0.0, unit="s")
        self.reconnect_delay_max = in_range("reconnect_delay_max", reconnect_delay_max,
                                            self.reconnect_delay, unit="s")
        self.clock = clock
        self.reconnects = 0  # successful connects after the first
        self._modbus = ModbusTcpClient(host, port=self.port, timeout=self.timeout, retries=0,
                                       trace_packet=self._trace_packet)
        self._received = b""
        self._ever_connected = False
        self._delay = self.reconnect_delay
        self._next_attempt = float("-inf")
        self._last_error = ""
        self._heartbeat: int | None = None
        self._heartbeat_changed = 0.0

    def __repr__(self) -> str:
        return f"ChamberClient({self.host}:{self.port}, unit {self.unit}, map {self.map.source})"

    @property
    def connected(self) -> bool:
        return self._modbus.connected

    def connect(self) -> ChamberClient:
        """Connect now (whatever the back-off); ChamberConnectionError if the PLC is not there."""
        self._next_attempt = float("-inf")
        self._ensure_connected()
        return self

    def close(self) -> None:
        self._modbus.close()

    def __enter__(self) -> ChamberClient:
        return self.connect()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def write_setpoints(self, setpoints: ChamberSetpoints | Mapping[str, Any]) -> None:
        """Write set-points (all of a ChamberSetpoints, or some by signal name). Every value is
        checked against the map first: ValueError naming the signal, nothing sent."""
        values = setpoints.as_signals() if isinstance(setpoints, ChamberSetpoints) \
            else dict(setpoints)
        registers = {}
        for name, value in values.items():
            if name not in self.map:
                raise ValueError(f"{name}: not a signal of the register map {self.map.source}")
            signal = self.map[name]
            if not signal.writable:
                raise ValueError(f"{name}: read-only in the register map")
            registers[name] = signal.encode(value)
        for block in self.map.blocks(self.map[name] for name in registers):
            words = [word for signal in block for word in registers[signal.name]]
            self._request(f"write of {_names(block)}", lambda b=block, w=words:
                          self._modbus.write_registers(b[0].address, w, device_id=self.unit))

    def read(self) -> ChamberReading:
        """Read every signal. ChamberProtocolError for a value that is garbage (outside the map's
        range, an unknown state), HeartbeatLost (carrying the reading) when the counter has not
        changed for ``heartbeat_timeout``."""
        values: dict[str, Value] = {}
        for block in self.map.blocks():
            words = self._read_block(block)
            for signal in block:
                start = signal.address - block[0].address
                try:
                    values[signal.name] = signal.decode(words[start:start + signal.width])
                except ValueError as exc:
                    raise ChamberProtocolError(f"{self}: garbage from the PLC: {exc}") from None
        reading = _reading(self.clock(), values)
        self._supervise_heartbeat(reading)
        return reading

    # --- internals -----------------------------------------------------------------------------

    def _trace_packet(self, sending: bool, data: bytes) -> bytes:
        if not sending:
            self._received = data  # the receive buffer so far, kept to name garbage
        return data

    def _ensure_connected(self) -> None:
        if self._modbus.connected:
            return
        now = time.monotonic()
        if now < self._next_attempt:
            raise ChamberConnectionError(
                f"{self}: not connected, next attempt in {self._next_attempt - now:.2f} s "
                f"(last error: {self._last_error})")
        if not self._modbus.connect():
            self._next_attempt = now + self._delay
            self._delay = min(2 * self._delay, self.reconnect_delay_max)
            self._last_error = f"cannot connect to {self.host}:{self.port}"
            raise ChamberConnectionError(f"{self}: {self._last_error}")
        self.reconnects += self._ever_connected
        self._ever_connected = True
        self._delay = self.reconnect_delay

    def _fail(self, error: ChamberError) -> ChamberError:
        """Drop the connection (a late answer must not be taken for the next one's)."""
        self._modbus.close()
        self._last_error = str(error)
        self._next_attempt = time.monotonic() + self._delay
        self._delay = min(2 * self._delay, self.reconnect_delay_max)
        return error

    def _request(self, what: str, send: Callable[[], Any]) -> Any:
        self._ensure_connected()
        self._received = b""
        try:
            response = send()
        except ModbusIOException:
            if self._received:
                raise self._fail(ChamberProtocolError(
                    f"{self}: {what}: the PLC sent {len(self._received)} byte(s) that are no "
                    f"Modbus TCP answer: {self._received[:16].hex(' ')}")) from None
            raise self._fail(ChamberConnectionError(
                f"{self}: {what}: no answer within {self.timeout:g} s")) from None
        except ConnectionException:
            raise self._fail(ChamberConnectionError(
                f"{self}: {what}: connection lost")) from None
        except ModbusException as exc:
            raise self._fail(ChamberProtocolError(f"{self}: {what}: {exc}")) from None
        if response.isError():
            code = getattr(response, "exception_code", None)
            raise ChamberProtocolError(
                f"{self}: {what}: the PLC answered Modbus exception {code} "
                f"({EXCEPTION_NAMES.get(code, 'unknown')})")
        return response

    def _read_block(self, block: tuple[Signal, ...]) -> list[int]:
        start, count = block[0].address, block[-1].end - block[0].address
        what = f"read of registers {start}-{start + count - 1} ({_names(block)})"
        response = self._request(what, lambda: self._modbus.read_holding_registers(
            start, count=count, device_id=self.unit))
        words = list(getattr(response, "registers", []))
        if len(words) != count:
            raise self._fail(ChamberProtocolError(
                f"{self}: {what}: {len(words)} register(s) in the answer, {count} asked for"))
        return words

    def _supervise_heartbeat(self, reading: ChamberReading) -> None:
        if reading.heartbeat != self._heartbeat:
            self._heartbeat, self._heartbeat_changed = reading.heartbeat, reading.time_s
            return
        stuck = reading.time_s - self._heartbeat_changed
        if stuck > self.heartbeat_timeout:
            raise HeartbeatLost(f"{self}: heartbeat lost: the counter has stayed at "
                                f"{reading.heartbeat} for {stuck:.1f} s (limit "
                                f"{self.heartbeat_timeout:g} s)", reading)


def _names(block: tuple[Signal, ...]) -> str:
    return ", ".join(signal.name for signal in block)


def _reading(now: float, values: dict[str, Value]) -> ChamberReading:
    setpoints = ChamberSetpoints(values["temperature_setpoint"], values["humidity_setpoint"],
                                 values["salt_spray"], values["sand_dust"], values["run"])
    return ChamberReading(now, values["temperature"], values["humidity"], values["state"],
                          values["alarms"], values["heartbeat"], setpoints, values)
