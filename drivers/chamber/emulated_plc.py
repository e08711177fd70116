"""An emulated chamber PLC: the chamber's physics (:class:`ChamberModel`, stepped by time) behind
a real Modbus TCP server (:class:`EmulatedChamberPlc`, pymodbus) that serves the register map.

The physics is a first-order lag toward the set-point with the rate limited: a large step moves
at the heating or cooling rate until the remaining error is about rate * time constant, then
closes exponentially. With regulation off (not running, or any alarm) the air drifts to ambient
with a much longer time constant. The server serves only the map's registers (others answer
"illegal data address"), refuses writes to read-only registers and set-points outside the map's
range (Modbus exception 2 and 3), and serves any unit id.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from dataclasses import dataclass, field

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from core.validation import check_fields, in_range
from drivers.chamber.client import ChamberSetpoints
from drivers.chamber.register_map import RegisterMap, RegisterMapError, load_register_map

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 5020
STATES = ("stopped", "running", "alarm", "fault")  # the names the emulator reports
ALARMS = ("over_temperature", "door_open", "plc_fault")  # the alarms it can be told to raise


@dataclass(frozen=True)
class ChamberDynamics:
    """The emulated chamber's behaviour (the defaults are a mid-size climatic test chamber)."""

    heating_rate_k_per_min: float = 3.0
    cooling_rate_k_per_min: float = 2.0
    temperature_time_constant_s: float = 120.0  # first-order lag inside the rate limit
    humidity_rate_pct_per_min: float = 6.0
    humidity_time_constant_s: float = 60.0
    ambient_temperature_c: float = 23.0
    ambient_humidity_pct: float = 45.0
    idle_time_constant_s: float = 1800.0  # drift to ambient with regulation off
    heartbeat_period_s: float = 0.5  # the counter counts up once per period
    max_step_s: float = 1.0  # advance() integrates in steps no longer than this

    def __post_init__(self) -> None:
        check_fields(self, positive=("heating_rate_k_per_min", "cooling_rate_k_per_min",
                                     "temperature_time_constant_s", "humidity_rate_pct_per_min",
                                     "humidity_time_constant_s", "idle_time_constant_s",
                                     "heartbeat_period_s", "max_step_s"),
                     finite_fields=("ambient_temperature_c",),
                     ranges={"ambient_humidity_pct": (0.0, 100.0)})


def _approach(value: float, target: float, dt: float, time_constant: float,
              rate_up: float, rate_down: float) -> float:
    """One exact first-order step toward ``target``, the change limited to the rates (per s)."""
    change = (target - value) * -math.expm1(-dt / time_constant)
    return value + min(max(change, -rate_down * dt), rate_up * dt)


@dataclass
class ChamberModel:
    """The chamber's air, stepped by :meth:`advance`; no network, no threads, no clock."""

    dynamics: ChamberDynamics = field(default_factory=ChamberDynamics)
    temperature_c: float | None = None  # None: ambient
    humidity_pct: float | None = None
    time_s: float = 0.0
    heartbeat: int = 0
    heartbeat_running: bool = True
    alarms: set[str] = field(default_factory=set)
    setpoints: ChamberSetpoints | None = None  # None: ambient, not running
    _heartbeat_phase_s: float = 0.0

    def __post_init__(self) -> None:
        d = self.dynamics
        if self.temperature_c is None:
            self.temperature_c = d.ambient_temperature_c
        if self.humidity_pct is None:
            self.humidity_pct = d.ambient_humidity_pct
        if self.setpoints is None:
            self.setpoints = ChamberSetpoints(d.ambient_temperature_c, d.ambient_humidity_pct,
                                              run=False)

    @property
    def regulating(self) -> bool:
        """Heating, cooling and humidity control are on: running and no alarm."""
        return self.setpoints.run and not self.alarms

    @property
    def state(self) -> str:
        if "plc_fault" in self.alarms:
            return "fault"
        if self.alarms:
            return "alarm"
        return "running" if self.setpoints.run else "stopped"

    def advance(self, dt: float) -> None:
        """Let ``dt`` seconds pass."""
        remaining = in_range("dt", dt, 0.0, unit="s")
        while remaining > 0.0:
            step = min(remaining, self.dynamics.max_step_s)
            self._step(step)
            remaining -= step

    def _step(self, dt: float) -> None:
        d = self.dynamics
        if self.regulating:
            heat, cool = d.heating_rate_k_per_min / 60.0, d.cooling_rate_k_per_min / 60.0
            wet = d.humidity_rate_pct_per_min / 60.0
            self.temperature_c = _approach(self.temperature_c, self.setpoints.temperature_c, dt,
                                           d.temperature_time_constant_s, heat, cool)
            self.humidity_pct = _approach(self.humidity_pct, self.setpoints.humidity_pct, dt,
                                          d.humidity_time_constant_s, wet, wet)
        else:
            self.temperature_c = _approach(self.temperature_c, d.ambient_temperature_c, dt,
                                           d.idle_time_constant_s, math.inf, math.inf)
            self.humidity_pct = _approach(self.humidity_pct, d.ambient_humidity_pct, dt,
                                          d.idle_time_constant_s, math.inf, math.inf)
        self.humidity_pct = min(max(self.humidity_pct, 0.0), 100.0)
        self.time_s += dt
        if self.heartbeat_running:
            self._heartbeat_phase_s += dt
            ticks = int(self._heartbeat_phase_s // d.heartbeat_period_s)
            self._heartbeat_phase_s -= ticks * d.heartbeat_period_s
            self.heartbeat = (self.heartbeat + ticks) & 0xFFFF

    def inject_alarm(self, name: str) -> None:
        self.alarms.add(name)

    def clear_alarm(self, name: str) -> None:
        self.alarms.discard(name)


def check_map_for_emulator(register_map: RegisterMap) -> None:
    """The emulator reports the states and raises the alarms it knows by name: a map without
    them is refused, every missing name listed."""
    states = set(register_map["state"].states.values())
    bits = set(register_map["alarms"].bits.values())
    problems = [f"state: the emulator needs a state named {name!r}" for name in STATES
                if name not in states]
    problems += [f"alarms: the emulator needs a bit named {name!r}" for name in ALARMS
                 if name not in bits]
    if problems:
        raise RegisterMapError(register_map.source, problems)


class EmulatedChamberPlc:
    """A Modbus TCP server on ``host:port`` (0: a free port, see :attr:`port` after start())
    serving ``model`` through ``register_map``.

    ``realtime``: a task in the server's thread advances the model every ``tick_s`` by the wall
    time that passed; otherwise the model moves only through :meth:`advance` (virtual time).
    Every method is safe to call from any thread.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 register_map: RegisterMap | None = None, model: ChamberModel | None = None,
                 *, realtime: bool = True, tick_s: float = 0.1) -> None:
        self.host, self.port = host, int(in_range("port", port, 0, 65535))
        self.map = register_map if register_map is not None else load_register_map()
        check_map_for_emulator(self.map)
        self.model = model if model is not None else ChamberModel()
        self.realtime = realtime
        self.tick_s = in_range("tick_s", tick_s, 0.0, low_open=True, unit="s")
        self.lock = threading.Lock()  # guards the model
        self._exception: int | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._started = threading.Event()
        self._start_error: BaseException | None = None

    def __repr__(self) -> str:
        return f"EmulatedChamberPlc({self.host}:{self.port})"

    # --- life cycle ----------------------------------------------------------------------------

    def start(self) -> EmulatedChamberPlc:
        """Listen (returns once the port is open); OSError if it cannot."""
        self._started.clear()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._serve()),
                                        name=f"chamber-plc:{self.port}", daemon=True)
        self._thread.start()
        self._started.wait()
        if self._start_error is not None:
            self._thread.join()
            self._thread = None
            raise OSError(f"emulated chamber PLC: cannot listen on {self.host}:{self.port}: "
                          f"{self._start_error}")
        return self

    def stop(self) -> None:
        """Close the server and every connection; the thread has ended when this returns."""
        if self._thread is None:
            return
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join()
        self._thread = None

    def __enter__(self) -> EmulatedChamberPlc:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def wait(self) -> None:
        """Block until the server stops (the CLI's foreground run)."""
        while self._thread is not None and self._thread.is_alive():
            self._thread.join(0.2)

    # --- what a test or the virtual-time run does to the chamber --------------------------------

    def advance(self, dt: float) -> None:
        """Let ``dt`` seconds of model time pass (the virtual-time path)."""
        with self.lock:
            self.model.advance(dt)

    def inject_alarm(self, name: str) -> None:
        if name not in self.map["alarms"].bits.values():
            raise ValueError(f"alarm: {name!r} is not a bit of the map's alarm word")
        with self.lock:
            self.model.inject_alarm(name)

    def clear_alarm(self, name: str) -> None:
        with self.lock:
            self.model.clear_alarm(name)

    def stop_heartbeat(self) -> None:
        with self.lock:
            self.model.heartbeat_running = False

    def start_heartbeat(self) -> None:
        with self.lock:
            self.model.heartbeat_running = True

    def answer_with_exception(self, code: int | None) -> None:
        """Answer every request with Modbus exception ``code`` (e.g. 4, device failure) until
        called with None."""
        self._exception = None if code is None else int(ExcCodes(code))

    # --- the server ----------------------------------------------------------------------------

    def _simdata(self) -> list[SimData]:
        return [SimData(s.address, count=s.width, datatype=DataType.REGISTERS,
                        readonly=not s.writable) for s in self.map.signals]

    async def _serve(self) -> None:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        try:
            server = ModbusTcpServer(SimDevice(0, simdata=self._simdata(), action=self._action),
                                     address=(self.host, self.port))
            await server.serve_forever(background=True)
        except (RuntimeError, OSError) as exc:
            self._start_error = exc
            self._started.set()
            return
        self.port = server.transport.sockets[0].getsockname()[1]
        ticker = asyncio.create_task(self._tick()) if self.realtime else None
        self._started.set()
        await self._stop.wait()
        if ticker is not None:
            ticker.cancel()
        await server.shutdown()

    async def _tick(self) -> None:
        last = time.monotonic()
        while True:
            await asyncio.sleep(self.tick_s)
            now = time.monotonic()
            self.advance(now - last)
            last = now

    async def _action(self, function_code: int, start_address: int, address: int, count: int,
                      registers: list[int], written: list[int] | None) -> ExcCodes | None:
        """pymodbus calls this before it answers: fill the registers from the model, or take a
        write into the model's set-points."""
        if self._exception is not None:
            return ExcCodes(self._exception)
        with self.lock:
            if written is not None:
                refused = self._take_write(address, written)
                if refused is not None:
                    return refused
            self._fill(registers, start_address)
        return None

    def _fill(self, registers: list[int], start_address: int) -> None:
        model = self.model
        values = {**model.setpoints.as_signals(), "temperature": model.temperature_c,
                  "humidity": model.humidity_pct, "state": model.state,
                  "alarms": model.alarms, "heartbeat": model.heartbeat}
        for signal in self.map.signals:
            if signal.name in values:
                start = signal.address - start_address
                registers[start:start + signal.width] = signal.encode(values[signal.name])

    def _take_write(self, address: int, written: list[int]) -> ExcCodes | None:
        """Decode the set-points a write covers; a write that splits a signal or carries a value
        outside the map's range changes nothing."""
        end = address + len(written)
        changed = {}
        for signal in self.map.setpoints:
            if signal.end <= address or signal.address >= end:
                continue
            if signal.address < address or signal.end > end:
                return ExcCodes.ILLEGAL_ADDRESS
            start = signal.address - address
            try:
                changed[signal.name] = signal.decode(written[start:start + signal.width])
            except ValueError:
                return ExcCodes.ILLEGAL_VALUE
        current = self.model.setpoints.as_signals()
        current.update({k: v for k, v in changed.items() if k in current})
        self.model.setpoints = ChamberSetpoints(
            current["temperature_setpoint"], current["humidity_setpoint"],
            current["salt_spray"], current["sand_dust"], current["run"])
        return None
