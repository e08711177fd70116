"""Emulated CAN nodes: the two load drives and the sensor node, backed by the emulated plant.

Everything the CAN bench (drivers/can/bench.py) talks to, on any python-can interface (normally
``virtual``, so the whole CAN path runs in CI with no hardware):

- two CiA 402 drives, each a ``canopen.LocalNode`` serving the configured EDS (the shipped
  ``trackbench_drive.eds`` by default: its objects, data types, mappability, supported modes
  0x6502, rated torque 0x6076, identity and PDO defaults are the drive's): NMT (boot-up,
  start, reset), SDO (with the checks a real drive makes on PDO mapping writes), the 402 state
  machine driven by the controlword, RPDOs applied on SYNC, TPDOs sent on SYNC, heartbeat and
  EMCY. In CST the target torque goes to the plant; in CSV a PI velocity loop in the drive
  makes the torque. Max torque 0x6072 limits both. A drive that is not in OPERATION ENABLED (or
  not NMT OPERATIONAL) makes no torque; one whose SYNC stops for ``sync_timeout`` while enabled
  goes to FAULT (error code 0x8100), as a drive's own communication watchdog does (the default
  0.25 s is generous: in one Python process a long GIL hold stalls the SYNC sender too);
- the sensor node broadcasting the frames of the configured DBC (ids, layout, scaling; the
  shipped ``trackbench_sensors.dbc`` by default) from the plant's
  sensor readings: the sprocket frames on every SYNC, the steering wheel every GenMsgCycleTime.

All of it runs on one ``canopen.Network`` (one bus, one receive thread). The plant only moves on
SYNC, so it sees the commands at the instants the drives would apply them.

Fault injection: ``silence`` (a node whose transmitter is dead: it still obeys what it receives
but sends nothing), ``inject_fault`` (a drive enters FAULT and sends EMCY), ``freeze_sensor``
(a stale frame: the same bytes again, counter stuck), ``override_sensor`` (a chosen value, e.g.
out of range or Valid = 0), ``bus_error`` (error frames, or a bus-off error frame). Construction
options make a drive differ from its EDS (``rated_torque``, ``supported_modes``, ``identity``
(vendor-ID, product code), ``device_type``) or make PDO configuration fail (``not_mappable``);
``sdo_delay`` (s) slows the drives' answers to SDO writes of the target torque 0x6071 and
the target velocity 0x60FF.

Sign conventions: the plant takes load torque (positive brakes forward rotation); a drive's
torque is positive forward (see the EDS header), so plant command = -drive torque.

One piece, though long: the drive nodes and the sensor node share one SYNC-clocked plant and
its timing; apart they would race on it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Collection, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import can
import canopen
import cantools
from canopen.sdo import SdoAbortedError

from core.bench_interface import BenchSample, Clock
from core.pair import Pair
from drivers.can import protocol as p
from drivers.can.bench import CanBenchConfig, CanDrives, open_can_bench
from drivers.can.unix_bus import connect
from drivers.emulated import EmulatedBench, TrueState

logger = logging.getLogger(__name__)

_STATUS_BITS = {  # statusword per state: CiA 402 pattern | voltage enabled (0x10) as applicable
    "NOT READY TO SWITCH ON": 0x00,
    "SWITCH ON DISABLED": 0x40,
    "READY TO SWITCH ON": 0x31,
    "SWITCHED ON": 0x33,
    "OPERATION ENABLED": 0x37,
    "QUICK STOP ACTIVE": 0x17,
    "FAULT": 0x08,
}
_REMOTE = 0x0200  # statusword bit 9: the drive follows the controlword
# objects whose value the drive makes up when read (the rest are cached as written)
_LIVE = {p.STATUSWORD, p.ERROR_CODE, 0x1001, p.TORQUE_ACTUAL, p.VELOCITY_ACTUAL, p.MODES_DISPLAY}
_NMT_OPERATIONAL = 5
_PDO_INVALID = 1 << 31

# abort codes (CiA 301)
_NOT_MAPPABLE = 0x06040041
_PDO_TOO_LONG = 0x06040042
_NO_OBJECT = 0x06020000
_VALUE_RANGE = 0x06090030
_DEVICE_STATE = 0x08000022
SYNC_LOSS_CODE = 0x8100  # EMCY / 0x603F of a drive whose SYNC stopped while enabled


class _NoTask:
    """Stand-in for a periodic send task of a silenced node."""

    def stop(self) -> None:
        pass

    def update(self, data: bytes) -> None:
        pass


class _RigNetwork(canopen.Network):
    """A canopen network whose sends from silenced COB-IDs go nowhere."""

    NOTIFIER_CYCLE = 0.1  # s: lets close() return quickly

    def __init__(self) -> None:
        super().__init__()
        self.muted: set[int] = set()

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        if can_id not in self.muted:
            super().send_message(can_id, data, remote)

    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False):
        if can_id in self.muted:
            return _NoTask()
        return super().send_periodic(can_id, data, period, remote)


class EmulatedDrive:
    """One CiA 402 load drive (see the module docstring). Called with the rig's lock held."""

    def __init__(
        self,
        network: _RigNetwork,
        node_id: int,
        side: str,
        eds: Path,
        values: Mapping[tuple[int, int], int],
        not_mappable: Collection[int],
        velocity_gains: tuple[float, float],
        lock: threading.RLock,
        sdo_delay: float = 0.0,
    ) -> None:
        od = canopen.import_od(str(eds), node_id)
        self._sdo_delay = sdo_delay
        for (index, subindex), value in values.items():  # where the drive differs from its EDS
            obj = od[index]
            if not isinstance(obj, canopen.objectdictionary.ODVariable):
                obj = obj[subindex]
            obj.default = value
        for index in not_mappable:
            od[index].pdo_mappable = False
        self.node = canopen.LocalNode(node_id, od)
        self.side = side
        self.index = p.SIDES.index(side)
        self._network = network
        self._lock = lock
        self._kp, self._ki = velocity_gains
        network.add_node(self.node)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        network.subscribe(0, self._on_nmt)  # after the NmtSlave's own handler
        self.state = "SWITCH ON DISABLED"
        self.error_code = 0
        self.fault_persists = False
        self.silent = False
        self.torque = 0.0  # N·m, drive sign, what the drive asks of the motor now
        self._feedback = (0.0, 0.0)  # (motor torque, speed) in drive sign, at the last SYNC
        self._cw = 0
        self._velocity_integral = 0.0
        self._rpdos: list[tuple[int, list[tuple[int, int, int]]]] = []  # (cob, [(i, s, bytes)])
        self._tpdos: list[tuple[int, int, list[tuple[int, int]]]] = []  # (cob, type, [(i, s)])
        self._rpdo_data: dict[int, bytes] = {}
        self._cache: dict[tuple[int, int], int] = {}  # decoded values, kept current by writes

    # object dictionary access

    def value(self, index: int, subindex: int = 0) -> int:
        key = (index, subindex)
        if key in self._cache:
            return self._cache[key]
        obj = self.node.object_dictionary[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[subindex]
        value = obj.decode_raw(self.node.get_data(index, subindex))
        if index not in _LIVE:
            self._cache[key] = value
        return value

    def statusword(self) -> int:
        return _STATUS_BITS[self.state] | _REMOTE

    @property
    def rated_torque(self) -> float:
        return self.value(p.RATED_TORQUE) / 1000.0

    def _on_read(self, index: int, subindex: int, od: object) -> int | None:
        with self._lock:
            if index == p.STATUSWORD:
                return self.statusword()
            if index == p.ERROR_CODE:
                return self.error_code
            if index == 0x1001:  # error register: generic error while in fault
                return 0x01 if self.state == "FAULT" else 0
            if index == p.TORQUE_ACTUAL:
                return p.torque_to_permille(self._feedback[0], self.rated_torque)
            if index == p.VELOCITY_ACTUAL:
                return round(self._feedback[1] / p.VELOCITY_UNIT)
            if index == p.MODES_DISPLAY:
                return self.value(p.MODES_OF_OPERATION)
        return None

    def _on_write(self, index: int, subindex: int, od: object, data: bytes) -> None:
        if index in (p.TARGET_TORQUE, p.TARGET_VELOCITY) and self._sdo_delay:
            time.sleep(self._sdo_delay)  # a slow SDO server (only PT or PV by SDO write them)
        with self._lock:
            value = od.decode_raw(data)
            if index == p.CONTROLWORD:
                self._controlword(value)
            elif index == p.MODES_OF_OPERATION:
                bit = {m: p.MODE_SUPPORT_BIT[name] for name, m in p.MODES.items()}.get(value)
                if bit is None or not self.value(p.SUPPORTED_MODES) & bit:
                    raise SdoAbortedError(_VALUE_RANGE)
            elif 0x1600 <= index <= 0x1603 or 0x1A00 <= index <= 0x1A03:
                self._check_mapping_write(index, subindex, value)
            self._cache[(index, subindex)] = value  # checks passed: the node stores it

    # PDO mapping, checked as a drive does

    def _check_mapping_write(self, index: int, subindex: int, value: int) -> None:
        com = index - 0x200  # 0x1600 -> 0x1400, 0x1A00 -> 0x1800
        if not self.value(com, 1) & _PDO_INVALID:
            raise SdoAbortedError(_DEVICE_STATE)  # the PDO must be disabled first
        receive = index < 0x1800
        if subindex == 0:
            bits = sum(self.value(index, s) & 0xFF for s in range(1, value + 1))
            if bits > 64:
                raise SdoAbortedError(_PDO_TOO_LONG)
            return
        if self.value(index, 0) != 0:
            raise SdoAbortedError(_DEVICE_STATE)  # entries change only while sub 0 is 0
        target, target_sub = value >> 16, (value >> 8) & 0xFF
        if target == 0:
            return
        od = self.node.object_dictionary
        if target not in od:
            raise SdoAbortedError(_NO_OBJECT)
        obj = od[target]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            if target_sub not in obj:
                raise SdoAbortedError(_NO_OBJECT)
            obj = obj[target_sub]
        allowed = obj.writable if receive else obj.readable
        if not obj.pdo_mappable or not allowed or (value & 0xFF) != len(obj):
            raise SdoAbortedError(_NOT_MAPPABLE)

    def _read_pdo_config(self) -> None:
        """The PDO set-up from the object dictionary, as NMT start applies it."""
        for cob, _ in self._rpdos:
            self._network.unsubscribe(cob, self._on_rpdo)
        self._rpdos, self._tpdos, self._rpdo_data = [], [], {}
        for n in range(4):
            entries = self._mapping(0x1600 + n)
            cob = self.value(0x1400 + n, 1)
            if not cob & _PDO_INVALID and entries:
                self._rpdos.append((cob & 0x7FF, [(i, s, b // 8) for i, s, b in entries]))
                self._network.subscribe(cob & 0x7FF, self._on_rpdo)
            entries = self._mapping(0x1A00 + n)
            cob = self.value(0x1800 + n, 1)
            if not cob & _PDO_INVALID and entries:
                kind = self.value(0x1800 + n, 2)
                self._tpdos.append((cob & 0x7FF, kind, [(i, s) for i, s, _ in entries]))

    def _mapping(self, index: int) -> list[tuple[int, int, int]]:
        values = [self.value(index, s) for s in range(1, self.value(index, 0) + 1)]
        return [(v >> 16, (v >> 8) & 0xFF, v & 0xFF) for v in values]

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self._rpdo_data[can_id] = bytes(data)

    # NMT

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        command, node_id = data[0], data[1]
        if node_id not in (0, self.node.id):
            return
        with self._lock:
            if command == 0x01:  # start remote node
                self._read_pdo_config()
            elif command in (0x02, 0x80):  # stop / enter pre-operational: no PDOs
                self._leave_operational()
            elif command in (0x81, 0x82):  # reset node / reset communication
                self._leave_operational()
                self._reset(application=command == 0x81)

    def _leave_operational(self) -> None:
        for cob, _ in self._rpdos:
            self._network.unsubscribe(cob, self._on_rpdo)
        self._rpdos, self._tpdos = [], []
        if self.state in ("OPERATION ENABLED", "QUICK STOP ACTIVE"):
            self.state = "SWITCH ON DISABLED"  # abort connection option code 0x6007 = 2

    def _reset(self, application: bool) -> None:
        """Back to the EDS defaults (communication objects only, or all), then boot up."""
        store = self.node.data_store
        for index in list(store):
            if application or index < 0x2000:
                del store[index]
        self._cache.clear()
        if application and not self.fault_persists:
            self.state, self.error_code = "SWITCH ON DISABLED", 0
        self.boot()

    def boot(self) -> None:
        """Boot-up message, then PRE-OPERATIONAL (heartbeat per 0x1017)."""
        self.node.nmt.state = "INITIALISING"
        self.node.nmt.state = "PRE-OPERATIONAL"

    @property
    def operational(self) -> bool:
        return self.node.nmt._state == _NMT_OPERATIONAL

    # CiA 402 state machine

    def _controlword(self, cw: int) -> None:
        reset_edge = cw & p.CW_FAULT_RESET and not self._cw & p.CW_FAULT_RESET
        self._cw = cw
        state = self.state
        if state == "FAULT":
            if reset_edge and not self.fault_persists:
                self.state, self.error_code = "SWITCH ON DISABLED", 0
                self.node.emcy.reset()
            return
        if not cw & 0x02:  # disable voltage
            new = "SWITCH ON DISABLED"
        elif not cw & 0x04:  # quick stop
            new = "QUICK STOP ACTIVE" if state == "OPERATION ENABLED" else "SWITCH ON DISABLED"
        elif cw & 0x07 == 0x06:  # shutdown
            new = "READY TO SWITCH ON"
        elif cw & 0x0F == 0x07:  # switch on / disable operation
            new = "SWITCHED ON" if state in ("READY TO SWITCH ON", "OPERATION ENABLED") else state
        elif cw & 0x0F == 0x0F:  # enable operation
            new = {"SWITCHED ON": "OPERATION ENABLED", "QUICK STOP ACTIVE": "OPERATION ENABLED",
                   "READY TO SWITCH ON": "SWITCHED ON"}.get(state, state)
        else:
            new = state
        if state == "SWITCH ON DISABLED" and new in ("SWITCHED ON", "OPERATION ENABLED"):
            new = state  # only shutdown leaves SWITCH ON DISABLED
        if new != "OPERATION ENABLED":
            self._velocity_integral = 0.0
        self.state = new

    def enter_fault(self, code: int, persistent: bool) -> None:
        self.state, self.error_code, self.fault_persists = "FAULT", code, persistent
        self.torque = 0.0
        register = 0x01 | {0x2: 0x02, 0x3: 0x04, 0x4: 0x08, 0x8: 0x10}.get(code >> 12, 0)
        self.node.emcy.send(code, register)

    # the cycle

    def apply_rpdos(self) -> None:
        """Synchronous RPDOs take effect on SYNC: write their objects (callbacks included)."""
        for cob, entries in self._rpdos:
            data = self._rpdo_data.get(cob)
            if data is None:
                continue
            offset = 0
            for index, subindex, size in entries:
                self.node.set_data(index, subindex, data[offset:offset + size])
                offset += size

    def command(self, feedback: TrueState, dt: float) -> float:
        """The torque (drive sign) the drive makes until the next SYNC."""
        if not self.operational or self.state != "OPERATION ENABLED":
            self.torque = 0.0
            return 0.0
        limit = self.value(p.MAX_TORQUE) * self.rated_torque / 1000.0
        mode = self.value(p.MODES_OF_OPERATION)
        if mode in (p.MODES["CST"], p.MODES["PT"]):  # PT: applied as it comes, on SYNC
            wanted = p.permille_to_torque(self.value(p.TARGET_TORQUE), self.rated_torque)
        elif mode in (p.MODES["CSV"], p.MODES["PV"]):  # PV: followed as it comes, on SYNC
            error = self.value(p.TARGET_VELOCITY) * p.VELOCITY_UNIT - feedback.speed[self.index]
            wanted = self._kp * error + self._ki * self._velocity_integral
            if abs(wanted) < limit:  # anti-windup: integrate only while not saturated
                self._velocity_integral += error * dt
        else:
            wanted = 0.0
        self.torque = max(-limit, min(limit, wanted))
        return self.torque

    def sample(self, state: TrueState) -> None:
        """Latch the actual values the TPDOs of this SYNC report."""
        self._feedback = (-state.motor_torque[self.index], state.speed[self.index])

    def send_tpdos(self, sync_count: int) -> None:
        if self.silent or not self.operational:
            return
        for cob, kind, entries in self._tpdos:
            if 1 <= kind <= 240 and sync_count % kind == 0:
                data = b"".join(self.node.get_data(i, s) for i, s in entries)
                self._network.send_message(cob, data)

    def silence(self) -> None:
        self.silent = True
        node_id = self.node.id
        self._network.muted.update(
            {0x80 + node_id, 0x580 + node_id, 0x700 + node_id}
            | {base + node_id for base in (0x180, 0x280, 0x380, 0x480)}
        )
        self.node.nmt.stop_heartbeat()


class EmulatedSensors:
    """The sensor node: DBC frames from the plant's sensor readings. Called under the lock."""

    def __init__(self, network: _RigNetwork, dbc: Path) -> None:
        self._network = network
        self.db = cantools.database.load_file(str(dbc))
        self.silent = False
        self._counters: dict[str, int] = {}
        self._last: dict[str, bytes] = {}
        self._frozen: set[str] = set()
        self._overrides: dict[str, dict[str, float]] = {}
        self._next_cyclic: dict[str, float] = {}

    def freeze(self, frame: str) -> None:
        self.db.get_message_by_name(frame)  # KeyError for an unknown frame
        self._frozen.add(frame)

    def override(self, frame: str, signal: str, value: float) -> None:
        self.db.get_message_by_name(frame).get_signal_by_name(signal)
        self._overrides.setdefault(frame, {})[signal] = value

    def send(self, sample: BenchSample) -> None:
        if self.silent:
            return
        for side in p.SIDES:
            i = p.SIDES.index(side)
            self._send(p.SPROCKET_FRAMES[side], {"Speed": sample.sprocket_speed[i],
                                                  "Torque": sample.sprocket_torque[i]})
        # the sensor's own timer, not the plant's time: a plant held at t = 0 until the loop
        # starts (drivers/can/rehearsal.py) must not silence it
        now = time.monotonic()
        steering = self.db.get_message_by_name(p.STEERING_FRAME)
        due = self._next_cyclic.get(p.STEERING_FRAME, -math.inf)
        if now >= due - 1e-6:
            cycle = (steering.cycle_time or 0) / 1000.0
            # keep to the cycle-time grid, unless SYNCs stopped for longer than a cycle
            self._next_cyclic[p.STEERING_FRAME] = due + cycle if due + cycle > now else now + cycle
            self._send(p.STEERING_FRAME, {"Angle": sample.steering_angle})

    def _send(self, frame: str, values: dict[str, float]) -> None:
        message = self.db.get_message_by_name(frame)
        if frame in self._frozen and frame in self._last:
            data = self._last[frame]
        else:
            count = self._counters.get(frame, -1) + 1 & 0xFF
            self._counters[frame] = count
            signals = {**values, "Valid": 1, "Counter": count, **self._overrides.get(frame, {})}
            for signal in message.signals:  # the sensor saturates at its raw range
                if signal.name in values:
                    low, high = _raw_range(signal)
                    signals[signal.name] = max(low, min(high, signals[signal.name]))
            data = message.encode(signals, strict=False)
            self._last[frame] = data
        self._network.send_message(message.frame_id, data)


def _drive_values(rated_torque: float | None, supported_modes: int | None,
                  identity: tuple[int, int] | None, device_type: int | None
                  ) -> dict[tuple[int, int], int]:
    """The object values in which the emulated drives differ from their EDS (None: the EDS's)."""
    values = {}
    if rated_torque is not None:
        if not (math.isfinite(rated_torque) and rated_torque > 0):
            raise ValueError(f"rated_torque: must be a finite number > 0, got {rated_torque!r}")
        values[(p.RATED_TORQUE, 0)] = round(rated_torque * 1000.0)  # mN·m
    if supported_modes is not None:
        values[(p.SUPPORTED_MODES, 0)] = supported_modes
    if identity is not None:
        values[(p.IDENTITY, 1)], values[(p.IDENTITY, 2)] = identity
    if device_type is not None:
        values[(p.DEVICE_TYPE, 0)] = device_type
    return values


def _raw_range(signal: cantools.database.can.Signal) -> tuple[float, float]:
    if signal.is_signed:
        low, high = -(1 << signal.length - 1), (1 << signal.length - 1) - 1
    else:
        low, high = 0, (1 << signal.length) - 1
    return low * signal.scale + signal.offset, high * signal.scale + signal.offset


class EmulatedCanNodes:
    """The bench's CAN nodes around an EmulatedBench plant (see the module docstring).

    ``plant`` runs on a real-time clock of its own or the CAN bench's (its time need not be the
    loop's: only its rate matters). ``on_sync(n)`` is called as the n-th SYNC since
    construction is processed, before the plant is read (a plant clock may start or move on
    there, see drivers/can/rehearsal.py). The nodes boot (boot-up message, PRE-OPERATIONAL) on
    construction; ``close()`` takes them off the bus.
    """

    def __init__(
        self,
        plant: EmulatedBench,
        *,
        channel: str,
        interface: str = "virtual",
        bitrate: int = 1_000_000,
        node_ids: tuple[int, int] = (1, 2),
        eds: str | Path = p.DEFAULT_EDS,
        dbc: str | Path = p.DEFAULT_DBC,
        rated_torque: float | None = None,
        supported_modes: int | None = None,
        identity: tuple[int, int] | None = None,
        device_type: int | None = None,
        not_mappable: Collection[int] = (),
        velocity_gains: tuple[float, float] = (2_000.0, 20_000.0),
        sync_timeout: float | None = 0.25,
        on_sync: Callable[[int], None] | None = None,
        sdo_delay: float = 0.0,
    ) -> None:
        values = _drive_values(rated_torque, supported_modes, identity, device_type)
        if sync_timeout is not None and not (math.isfinite(sync_timeout) and sync_timeout > 0):
            raise ValueError(f"sync_timeout: must be None or a number > 0, got {sync_timeout!r}")
        self.plant = plant
        self.sync_timeout = sync_timeout
        self._on_sync_hook = on_sync
        self._lock = threading.RLock()
        self._sync_count = 0
        self._last_sync_time: float | None = None
        self._last_sync_wall = time.monotonic()
        # (SYNC count, plant time the command acts from, drive torque left, right): for tests
        self.history: deque[tuple[int, float, float, float]] = deque(maxlen=200_000)
        self._closing = threading.Event()
        self._watchdog: threading.Thread | None = None
        self.network = _RigNetwork()
        connect(self.network, interface, channel, bitrate)
        try:
            self.drives = tuple(
                EmulatedDrive(self.network, node_id, side, Path(eds), values, not_mappable,
                              velocity_gains, self._lock, sdo_delay)
                for node_id, side in zip(node_ids, p.SIDES, strict=True)
            )
            self.sensors = EmulatedSensors(self.network, Path(dbc))
            self.network.subscribe(p.SYNC_COB_ID, self._on_sync)
            with self._lock:
                for drive in self.drives:
                    drive.boot()
        except Exception:
            self.network.disconnect()
            raise
        with self._lock:  # the plant's first calls may compile its kernels: not in a SYNC
            self.plant.true_state()
            self.plant.read()
        if sync_timeout is not None:
            self._watchdog = threading.Thread(target=self._watch_sync, daemon=True,
                                              name="emulated drives SYNC watchdog")
            self._watchdog.start()

    def close(self) -> None:
        self._closing.set()
        if self._watchdog is not None:
            self._watchdog.join()
        self.network.disconnect()

    def __enter__(self) -> EmulatedCanNodes:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # the cycle

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            self._sync_count += 1
            self._last_sync_wall = time.monotonic()
            if self._on_sync_hook is not None:
                self._on_sync_hook(self._sync_count)
            for drive in self.drives:
                drive.apply_rpdos()
            state = self.plant.true_state()
            dt = 0.0 if self._last_sync_time is None else state.time - self._last_sync_time
            self._last_sync_time = state.time
            for drive in self.drives:
                drive.command(state, dt)
            self._write_plant()
            # when the command acts: a real-time plant has moved on since ``state`` was taken
            self.history.append((self._sync_count, self.plant.integrated_time,
                                 self.drives[0].torque, self.drives[1].torque))
            sample = self.plant.read()  # the same instant: the new command has not acted yet
            for drive in self.drives:
                drive.sample(state)
                drive.send_tpdos(self._sync_count)
            self.sensors.send(sample)

    def _write_plant(self) -> None:
        """The drives' torques to the plant, in its load sign (+ brakes forward rotation)."""
        self.plant.write(Pair(-self.drives[0].torque, -self.drives[1].torque))

    def _watch_sync(self) -> None:
        """A drive's own safety: SYNC lost while enabled -> FAULT, torque off (as 0x6007)."""
        while not self._closing.wait(0.005):
            with self._lock:
                if time.monotonic() - self._last_sync_wall <= self.sync_timeout:
                    continue
                lost = [d for d in self.drives if d.state == "OPERATION ENABLED"]
                for drive in lost:
                    drive.enter_fault(SYNC_LOSS_CODE, persistent=False)
                if lost:
                    self._write_plant()

    # inspection

    def drive_state(self, side: str) -> str:
        """The CiA 402 state of that side's drive."""
        with self._lock:
            return self._drive(side).state

    def drive_torque(self, side: str) -> float:
        """The torque (N·m, drive sign: + forward) that side's drive asks of its motor now."""
        with self._lock:
            return self._drive(side).torque

    def true_state(self) -> TrueState:
        with self._lock:
            return self.plant.true_state()

    @property
    def sync_count(self) -> int:
        return self._sync_count

    # fault injection

    def silence(self, node: str) -> None:
        """'left' / 'right' (a drive) or 'sensors': the node's transmitter goes dead."""
        with self._lock:
            if node == "sensors":
                self.sensors.silent = True
            else:
                self._drive(node).silence()

    def inject_fault(self, side: str, code: int = 0x2310, persistent: bool = False) -> None:
        """That drive enters FAULT with error code ``code`` (EMCY sent, torque off). A
        persistent fault survives a fault reset (the cause is still there)."""
        if not 0 < code <= 0xFFFF:
            raise ValueError(f"code: must be a 16-bit error code > 0, got {code!r}")
        with self._lock:
            self._drive(side).enter_fault(code, persistent)
            self._write_plant()

    def freeze_sensor(self, frame: str) -> None:
        """That DBC frame is sent again unchanged (stale: its counter stops)."""
        with self._lock:
            self.sensors.freeze(frame)

    def override_sensor(self, frame: str, signal: str, value: float) -> None:
        """That signal of that frame reads ``value`` from now on (e.g. out of range)."""
        with self._lock:
            self.sensors.override(frame, signal, value)

    def bus_error(self, kind: str = "frame", count: int = 1) -> None:
        """Put error frames on the bus: 'frame' (a bit/stuff error) or 'bus_off'."""
        ids = {"frame": 0x0008, "bus_off": 0x0040}  # CAN_ERR_PROT, CAN_ERR_BUSOFF (SocketCAN)
        if kind not in ids:
            raise ValueError(f"kind: must be 'frame' or 'bus_off', got {kind!r}")
        for _ in range(count):
            self.network.bus.send(can.Message(arbitration_id=ids[kind], is_error_frame=True,
                                              is_extended_id=False, dlc=8, data=bytes(8)))

    def _drive(self, side: str) -> EmulatedDrive:
        if side not in p.SIDES:
            raise ValueError(f"side: must be 'left' or 'right', got {side!r}")
        return self.drives[p.SIDES.index(side)]


@contextmanager
def emulated_can_bench(
    plant: EmulatedBench,
    clock: Clock,
    config: CanBenchConfig | None = None,
    *,
    activate: bool = True,
    **node_options: Any,
) -> Iterator[tuple[CanDrives, EmulatedCanNodes]]:
    """A CAN bench on emulated nodes over python-can's virtual bus, for tests and demos.

    ``config`` defaults to CanBenchConfig on the virtual interface; its channel is replaced by
    a fresh one unless it is given explicitly (a virtual channel is shared by every bus of the
    process that names it). Its mode picks the class (CST, PT: CanBench; CSV, PV:
    CanVelocityBench).
    The bench is activated (brought up) unless ``activate`` is False, when that is the
    caller's to do. ``node_options`` go to EmulatedCanNodes (node_ids defaults to the
    config's). Both are closed on exit.
    """
    config = config or CanBenchConfig(interface="virtual", channel="")
    if config.interface != "virtual":
        raise ValueError(f"config.interface: must be 'virtual', got {config.interface!r}")
    if not config.channel:
        config = replace(config, channel=f"trackbench-{uuid.uuid4().hex[:12]}")
    node_options.setdefault("node_ids", config.node_ids)
    node_options.setdefault("eds", config.eds)  # the drives and the sensor node the user's files
    node_options.setdefault("dbc", config.dbc)  # describe, as on the real bench
    nodes = EmulatedCanNodes(plant, channel=config.channel, bitrate=config.bitrate,
                             **node_options)
    try:
        bench = open_can_bench(config, clock)
        try:
            if activate:
                bench.activate()
            yield bench, nodes
        finally:
            bench.close()
    finally:
        nodes.close()
