"""One run's environmental chamber: the bench's chamber config, conditioning before the drive
test, the set-points and read-backs during it, and the interlocks.

A :class:`ChamberSession` talks to the PLC only through :class:`ChamberClient` and the register
map. In a real-time run that is the bench's chamber over Modbus TCP, polled by a thread of its
own (the loop never waits on the network). In a virtual-time run it is an
:class:`EmulatedChamberPlc` on a free loopback port whose model the session advances in virtual
time, polled on the loop's thread: the same protocol, register map and driver code, and a −30 °C
soak takes seconds of wall time.

Interlocks, as stop reasons for the loop (core/loop.py ``StopRequest``): an alarm or a lost
heartbeat (no heartbeat change, or no answer, for the client's ``heartbeat_timeout``) is
``"abort: chamber ..."`` (the bench ramps down as for an e-stop, the run ends aborted); a Modbus
exception or garbage from the PLC is ``"fault: chamber ..."`` (the run ends failed).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from core.loop import CHAMBER_STATE_CODES, NO_ENVIRONMENT
from core.profiles import CHAMBER_HUMIDITY_PCT, CHAMBER_TEMPERATURE_C, Environment
from core.profiles.schema import EnvironmentSegment
from drivers.chamber.client import (
    DEFAULT_PORT,
    ChamberClient,
    ChamberConnectionError,
    ChamberError,
    ChamberReading,
    ChamberSetpoints,
    HeartbeatLost,
)
from drivers.chamber.emulated_plc import EmulatedChamberPlc
from drivers.chamber.register_map import RegisterMap, RegisterMapError, load_register_map

POLL_PERIOD = 1.0  # s between chamber reads during a run
CONDITIONING_POLL = 2.0  # s between reads while conditioning
DRY_HUMIDITY_PCT = 0.0  # the set-point for "humidity not regulated"
CONFIG_KEYS = {"host", "port", "unit", "map"}
StopRequest = Callable[[], str | None]
Emit = Callable[[str, str], None]  # (event kind, message)


class ChamberRunError(Exception):
    """The run cannot go on because of the chamber: ``status`` (failed, aborted) and why."""

    def __init__(self, status: str, reason: str) -> None:
        super().__init__(reason)
        self.status, self.reason = status, reason


@dataclass(frozen=True)
class ChamberConfig:
    """A bench's chamber: ``"chamber": {"host", "port", "unit", "map"}`` in its config."""

    host: str
    port: int = DEFAULT_PORT
    unit: int = 1
    map: str | None = None  # a register map file; None: the default map
    register_map: RegisterMap | None = field(default=None, repr=False, compare=False)  # loaded

    def describe(self) -> dict[str, Any]:
        """For the run record: which chamber, which map file and its hash."""
        register_map = self.register_map or load_register_map()
        return {"host": self.host, "port": self.port, "unit": self.unit,
                "map": register_map.source, "map_sha256": register_map.sha256}


def chamber_config(data: Any) -> ChamberConfig:
    """The bench config's ``chamber`` entry, checked; ValueError listing every problem."""
    if not isinstance(data, Mapping):
        raise ValueError("chamber: must be an object with host, port, unit, map")
    problems = [f"chamber: unknown key {key!r}" for key in sorted(set(data) - CONFIG_KEYS, key=str)]
    host = data.get("host")
    if not isinstance(host, str) or not host:
        problems.append("chamber.host: must be a non-empty host name or address")
    port, unit = data.get("port", DEFAULT_PORT), data.get("unit", 1)
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        problems.append(f"chamber.port: must be an integer 1..65535, got {port!r}")
    if isinstance(unit, bool) or not isinstance(unit, int) or not 0 <= unit <= 255:
        problems.append(f"chamber.unit: must be an integer 0..255, got {unit!r}")
    map_path, register_map = data.get("map"), None
    if map_path is not None and not isinstance(map_path, str):
        problems.append(f"chamber.map: must be a file path, got {map_path!r}")
    else:
        try:
            register_map = load_register_map(map_path)
            problems += [f"chamber.map: {p}" for p in range_problems(register_map)]
        except RegisterMapError as exc:
            problems += [f"chamber.map: {exc.source}: {p}" for p in exc.problems]
    if problems:
        raise ValueError("; ".join(problems))
    return ChamberConfig(host, port, unit, map_path, register_map)


def range_problems(register_map: RegisterMap) -> list[str]:
    """Profiles may ask for any set-point in core's CHAMBER_* ranges: the map must take them."""
    problems = []
    for name, (low, high) in (("temperature_setpoint", CHAMBER_TEMPERATURE_C),
                              ("humidity_setpoint", CHAMBER_HUMIDITY_PCT)):
        signal = register_map[name]
        if signal.min > low or signal.max < high:
            problems.append(f"{name}: the map's range {signal.min:g}..{signal.max:g} does not "
                            f"cover the profiles' {low:g}..{high:g}")
    return problems


def check_connection(config: ChamberConfig, timeout: float = 1.0) -> ChamberReading:
    """Connect and read every signal once; ChamberError naming what went wrong."""
    with ChamberClient(config.host, config.port, config.unit, config.register_map,
                       timeout=timeout) as client:
        return client.read()


def alarm_reason(reading: ChamberReading) -> str | None:
    """Why the chamber is not fit to run (an alarm or a fault), else None."""
    if reading.alarms or reading.state in ("alarm", "fault"):
        alarms = ", ".join(sorted(reading.alarms)) or "no alarm bit set"
        return f"chamber alarm: {alarms} (state {reading.state})"
    return None


def setpoints_for(segment: EnvironmentSegment) -> ChamberSetpoints:
    humidity = DRY_HUMIDITY_PCT if segment.humidity_pct is None else segment.humidity_pct
    return ChamberSetpoints(segment.temperature_c, humidity, segment.salt_spray,
                            segment.sand_dust, run=True)


class ChamberSession:
    """The chamber of one run. Use :meth:`virtual` or :meth:`real`, then
    :meth:`check_ready`, :meth:`condition`, :meth:`start_run` (``channels`` for the loop,
    ``stop_reason`` for its stop request), :meth:`close`."""

    def __init__(self, client: ChamberClient, environment: Environment | None,
                 plc: EmulatedChamberPlc | None, config: ChamberConfig | None,
                 poll_period: float = POLL_PERIOD) -> None:
        self.client, self.environment, self.plc = client, environment, plc
        self.config = config
        self.poll_period = poll_period
        self.time = 0.0  # virtual: the chamber's own time (s), advanced by the session
        self._run_offset = 0.0  # chamber time at the run's time 0
        self._last_poll = -math.inf
        self._last_good = 0.0
        self._written: ChamberSetpoints | None = None
        self._channels = NO_ENVIRONMENT
        self._fault: str | None = None
        self._run_time = 0.0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._poller: threading.Thread | None = None

    # --- opening -------------------------------------------------------------------------------

    @classmethod
    def virtual(cls, environment: Environment | None,
                config: ChamberConfig | None = None) -> ChamberSession:
        """An emulated PLC (the bench's map, else the default) advanced in virtual time."""
        register_map = config.register_map if config is not None else None
        logging.getLogger("pymodbus").setLevel(logging.WARNING)  # not a line per run's server
        plc = EmulatedChamberPlc("127.0.0.1", 0, register_map, realtime=False).start()
        session = cls(None, environment, plc, config)  # type: ignore[arg-type]
        # the client's heartbeat supervision runs on the session's virtual time
        session.client = ChamberClient("127.0.0.1", plc.port, 1, plc.map,
                                       clock=lambda: session.time)
        try:
            session.client.connect()
        except ChamberError:
            plc.stop()
            raise
        return session

    @classmethod
    def real(cls, config: ChamberConfig, environment: Environment | None,
             **client_options: Any) -> ChamberSession:
        """The bench's chamber over Modbus TCP, on the wall clock."""
        client = ChamberClient(config.host, config.port, config.unit, config.register_map,
                               **client_options)
        session = cls(client, environment, None, config)
        session.time = time.monotonic()
        session._last_good = session.time
        return session

    def describe(self) -> dict[str, Any]:
        """For the run record."""
        if self.config is not None:
            described = self.config.describe()
        else:
            described = {"map": self.client.map.source, "map_sha256": self.client.map.sha256}
        return {**described, "emulated": self.plc is not None}

    def close(self) -> None:
        self._stop.set()
        if self._poller is not None:
            self._poller.join(timeout=5.0)
        self.client.close()
        if self.plc is not None:
            self.plc.stop()

    # --- before the drive test -----------------------------------------------------------------

    def check_ready(self) -> ChamberReading:
        """Read the chamber; ChamberRunError (failed) if it cannot be read or is in alarm."""
        try:
            reading = self.client.read()
        except ChamberError as exc:
            raise ChamberRunError("failed", f"chamber not ready: {exc}") from None
        reason = alarm_reason(reading)
        if reason is not None:
            raise ChamberRunError("failed", f"cannot start: {reason}")
        self._last_good = self.time if self.plc is not None else time.monotonic()
        return reading

    def condition(self, stop_request: StopRequest | None, emit: Emit) -> float:
        """Hold the run until the chamber has been within the conditioning tolerances for the
        hold time; return the time it took (s). ChamberRunError: time-out (failed), an alarm or
        heartbeat loss (aborted), a PLC fault (failed), a stop request (aborted)."""
        spec = self.environment.conditioning if self.environment is not None else None
        if spec is None:
            return 0.0
        humidity = "" if spec.humidity_pct is None else f", {spec.humidity_pct:g} %"
        emit("conditioning", f"conditioning the chamber to {spec.temperature_c:g} °C{humidity} "
                             f"(hold {spec.hold_time:g} s, time-out {spec.timeout:g} s)")
        self._write(setpoints_for(self.environment.setpoints_at(0.0)))
        started = self._now()
        inside_since: float | None = None
        while True:
            if stop_request is not None and (reason := stop_request()):
                raise ChamberRunError("aborted", f"{reason} (while conditioning)")
            reading = self._interlocked_read()
            now = self._now()
            if reading is not None and _inside(reading, spec):
                inside_since = now if inside_since is None else inside_since
                if now - inside_since >= spec.hold_time:
                    emit("conditioned", f"chamber conditioned after {now - started:.0f} s: "
                                        f"{_describe(reading)}")
                    return now - started
            else:
                inside_since = None
            if now - started >= spec.timeout:
                seen = _describe(reading) if reading is not None else "no reading"
                raise ChamberRunError("failed", f"conditioning timed out after "
                                                f"{spec.timeout:g} s: {seen}, wanted "
                                                f"{spec.temperature_c:g} ± "
                                                f"{spec.temperature_tolerance_c:g} °C{humidity}")
            self._wait(CONDITIONING_POLL)

    # --- during the drive test -----------------------------------------------------------------

    def start_run(self) -> None:
        """The drive test starts now (run time 0): a real chamber is polled from a thread."""
        self._run_offset = self._now()
        self._last_poll = -math.inf
        if self.plc is None:
            self._poller = threading.Thread(target=self._poll_forever, name="chamber-poller",
                                            daemon=True)
            self._poller.start()

    def channels(self, t: float) -> tuple[float, ...]:
        """The loop's ``environment``: the chamber channels at run time ``t`` (s)."""
        if self.plc is None:
            self._run_time = t
        elif t - self._last_poll >= self.poll_period and self._fault is None:
            self.plc.advance(max(0.0, self._run_offset + t - self.time))
            self.time = self._run_offset + t
            self._last_poll = t
            self._poll(t)
        return self._channels

    def stop_reason(self) -> str | None:
        """The interlock's stop reason, once the chamber has one."""
        return self._fault

    def _poll_forever(self) -> None:
        while not self._stop.wait(self.poll_period):
            self._poll(self._run_time)
            if self._fault is not None:
                return

    def _poll(self, t: float) -> None:
        try:
            segment = self.environment.setpoints_at(t) if self.environment else None
            if segment is not None and setpoints_for(segment) != self._written:
                self._write(setpoints_for(segment))
            reading = self._interlocked_read()
        except ChamberRunError as exc:
            kind = "fault" if exc.status == "failed" else "abort"
            self._fault = f"{kind}: {exc.reason}"
            return
        if reading is not None:
            self._channels = _channels(reading)

    # --- internals -----------------------------------------------------------------------------

    def _now(self) -> float:
        return self.time if self.plc is not None else time.monotonic()

    def _wait(self, dt: float) -> None:
        if self.plc is not None:
            self.plc.advance(dt)
            self.time += dt
        else:
            time.sleep(dt)

    def _write(self, setpoints: ChamberSetpoints) -> None:
        try:
            self.client.write_setpoints(setpoints)
        except ValueError as exc:
            raise ChamberRunError("failed", f"chamber set-point refused: {exc}") from None
        except ChamberConnectionError:
            return  # the read supervises the link; written again on the next poll
        except ChamberError as exc:
            raise ChamberRunError("failed", str(exc)) from None
        self._written = setpoints

    def _interlocked_read(self) -> ChamberReading | None:
        """A reading (None: no answer this time); ChamberRunError for what stops the run."""
        now = self._now()
        try:
            reading = self.client.read()
        except HeartbeatLost as exc:
            raise ChamberRunError("aborted", f"chamber {exc}") from None
        except ChamberConnectionError as exc:
            silent = now - self._last_good
            if silent > self.client.heartbeat_timeout:
                raise ChamberRunError("aborted", f"chamber heartbeat lost: no answer for "
                                                 f"{silent:.1f} s ({exc})") from None
            return None
        except ChamberError as exc:
            raise ChamberRunError("failed", f"chamber fault: {exc}") from None
        self._last_good = now
        reason = alarm_reason(reading)
        if reason is not None:
            raise ChamberRunError("aborted", reason)
        return reading


def _inside(reading: ChamberReading, spec: Any) -> bool:
    if abs(reading.temperature_c - spec.temperature_c) > spec.temperature_tolerance_c:
        return False
    return spec.humidity_pct is None or \
        abs(reading.humidity_pct - spec.humidity_pct) <= spec.humidity_tolerance_pct


def _describe(reading: ChamberReading) -> str:
    return f"{reading.temperature_c:.1f} °C, {reading.humidity_pct:.1f} % ({reading.state})"


def _channels(reading: ChamberReading) -> tuple[float, ...]:
    """ENVIRONMENT_CHANNELS of a reading."""
    return (reading.temperature_c, reading.humidity_pct, reading.setpoints.temperature_c,
            reading.setpoints.humidity_pct, CHAMBER_STATE_CODES.get(reading.state, math.nan))

