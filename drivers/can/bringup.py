"""The CAN bench's bring-up: from a closed bus to drives in OPERATION ENABLED under SYNC.

``CanBench.activate()`` runs it (construction touches no bus):

1. NMT reset communication of each drive, waiting for its boot-up message;
2. over SDO: device type (CiA 402) and identity (0x1000, 0x1018 vendor and product as in the
   EDS), supported drive modes, rated torque 0x6076, max torque
   0x6072, communication cycle 0x1006 and interpolation period 0x60C2, modes of operation
   (CST, PT, CSV or PV, read back from 0x6061), the PDO mapping (RPDO1 and TPDO1
   synchronous, the other PDOs disabled) and the heartbeat producer time 0x1017;
3. NMT start, then the CiA 402 state machine to OPERATION ENABLED through ``canopen``'s
   BaseNode402 (with SYNC and RPDO1 sent in the background meanwhile; a drive found in FAULT
   is reset when ``reset_faults``);
4. one SYNC cycle after another until every drive and sensor frame has answered;
5. until the loop's first command, SYNC and RPDO1 (enabled, zero torque) go on from a
   background thread (the *hold*), so the drives' own SYNC monitoring stays satisfied while
   the loop starts; the first command ends it and waits for its last frame, so no held frame
   follows a command.

canopen's helpers are used where they fit: its NMT master for commands and heartbeats, its PDO
maps (``add_variable``, ``save``) for RPDO1/TPDO1, BaseNode402 for the state machine. Where
they do not, the code says why (the boot-up race, the wait for OPERATIONAL, the disabled PDOs).

``BringUp`` is a part of CanBench (drivers/can/bench.py) split off to keep each concern in one
file; it works on the bench's ``config``, ``_network``, ``_drives`` and ``_frames``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.can import protocol as p
from drivers.can.config import interpolation_period
from drivers.can.unix_bus import connect
from drivers.can.watchdog import NMT_NAMES, NMT_OPERATIONAL, DriveView, FrameView

logger = logging.getLogger("drivers.can.bench")


SDO_RATE_SAMPLES = 20  # set-point cycles timed at bring-up (PT or PV by SDO)
SDO_SHARE = 0.5  # of a period the set-point SDOs may take


class CanBenchError(RuntimeError):
    """The bench could not be brought up: the text names the node, object and problem."""


def _first(*values: Any) -> Any:
    """The first value that is not None (an EDS's DeviceInfo before its 0x1018 default)."""
    return next((value for value in values if value is not None), None)


class _DropModeWarnings(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "Operation Mode" not in record.getMessage()


@contextmanager
def _quiet_mode_warnings() -> Iterator[None]:
    """canopen warns that 0x6060/0x6061 are not in a PDO: by design, the mode is set once over
    SDO at bring-up and never changes in the cycle."""
    log, drop = logging.getLogger("canopen.profiles.p402"), _DropModeWarnings()
    log.addFilter(drop)
    try:
        yield
    finally:
        log.removeFilter(drop)


class BringUp:
    """Bring-up steps of a CanBench (see the module docstring)."""

    config: Any
    _drives: tuple[DriveView, DriveView]
    _frames: dict[int, FrameView]

    def _bring_up(self) -> None:
        self._connect()
        for drive in self._drives:
            self._reset_communication(drive)
        for drive in self._drives:
            self._configure(drive)
        self._check_set_point_rate()
        for drive in self._drives:
            self._start_node(drive)
        self._enable()
        self._prime()
        self._hold()
        self._sync_at_start = self._sync_count
        self._running = True
        logger.info("CAN bench up: %s %s at %d kbit/s, %g Hz %s, expected bus load %.1f %%",
                    self.config.interface, self.config.channel, self.config.bitrate // 1000,
                    self.config.loop_rate, self.config.mode, 100 * self.bus_load)

    def _connect(self) -> None:
        for drive in self._drives:
            self._network.add_node(drive.node)
            drive.node.sdo.RESPONSE_TIMEOUT = self.config.sdo_timeout
            # canopen's 402 waits (0.4 s a transition, 0.8 s in all) are too tight for a busy
            # computer: a transition gets bringup_timeout, the whole way twice that
            drive.node.TIMEOUT_SWITCH_STATE_SINGLE = self.config.bringup_timeout
            drive.node.TIMEOUT_SWITCH_STATE_FINAL = 2 * self.config.bringup_timeout
            drive.node.TIMEOUT_CHECK_TPDO = self.config.bringup_timeout
            drive.node.nmt.add_heartbeat_callback(self._bind(self._on_heartbeat, drive))
            drive.node.emcy.add_callback(self._bind(self._on_emcy, drive))
        for frame_id in self._frames:
            self._network.subscribe(frame_id, self._on_frame)
        cfg = self.config
        try:
            connect(self._network, cfg.interface, cfg.channel, cfg.bitrate)
        except Exception as exc:  # noqa: BLE001 - python-can raises many kinds here
            raise CanBenchError(f"CAN bus: cannot open interface {cfg.interface!r} channel "
                                f"{cfg.channel!r} at {cfg.bitrate} bit/s: {exc}") from exc

    @staticmethod
    def _bind(method: Callable[..., None], drive: DriveView) -> Callable[..., None]:
        return lambda *args: method(drive, *args)

    def _reset_communication(self, drive: DriveView) -> None:
        # Not canopen's nmt.wait_for_bootup(): it listens only from its call on, and a drive
        # answers the reset within a millisecond, so its boot-up can come before the wait
        # starts (the boot-up race). The heartbeat callback sets ``booted`` whenever it comes.
        drive.booted = False
        drive.node.nmt.send_command(0x82)  # reset communication: PDOs back to the EDS defaults
        if not self._wait_for(lambda: drive.booted):
            raise CanBenchError(
                f"{drive.label}: no boot-up message within {self.config.bringup_timeout:g} s "
                f"after NMT reset communication; is the drive powered, on this bus "
                f"({self.config.channel}, {self.config.bitrate // 1000} kbit/s) and at node id "
                f"{drive.node.id}?")

    def _configure(self, drive: DriveView) -> None:
        device_type = self._sdo_read(drive, p.DEVICE_TYPE, None, "read 0x1000 device type")
        if device_type & 0xFFFF != p.CIA402_DEVICE_TYPE:
            raise CanBenchError(f"{drive.label}: not a CiA 402 drive (0x1000 device type = "
                                f"0x{device_type:08X})")
        self._check_identity(drive, device_type)
        mode = self.config.mode
        supported = self._sdo_read(drive, p.SUPPORTED_MODES, None, "read 0x6502 supported "
                                   "drive modes")
        if not supported & p.MODE_SUPPORT_BIT[mode]:
            raise CanBenchError(f"{drive.label}: does not support {p.MODE_NAMES[mode]} ({mode}):"
                                f" 0x6502 supported drive modes = 0x{supported:08X}")
        self._configure_torque(drive)
        self._configure_timing(drive)
        self._sdo_write(drive, p.MODES_OF_OPERATION, None, p.MODES[mode],
                        f"write 0x6060 modes of operation = {p.MODES[mode]} ({mode})")
        shown = self._sdo_read(drive, p.MODES_DISPLAY, None, "read 0x6061 modes of operation "
                               "display")
        if shown != p.MODES[mode]:
            raise CanBenchError(f"{drive.label}: 0x6061 modes of operation display = {shown} "
                                f"after writing {p.MODES[mode]} ({mode}) to 0x6060")
        self._map_pdos(drive)
        self._sdo_write(drive, p.HEARTBEAT_PRODUCER, None,
                        round(self.config.heartbeat_period * 1000),
                        "write 0x1017 producer heartbeat time")
        self._check_fault(drive)
        with _quiet_mode_warnings():
            drive.node.setup_402_state_machine(read_pdos=False)

    def _check_identity(self, drive: DriveView, device_type: int) -> None:
        """The drive is the one its EDS describes (0x1000, 0x1018 vendor and product): another
        drive's objects and units would be misread. Before any torque is applied."""
        od = drive.node.object_dictionary
        info = od.device_information
        checks = (  # (what, sub-index of 0x1018 or None for 0x1000, the EDS's value)
            ("0x1000 device type", None, od[p.DEVICE_TYPE].default),
            ("0x1018:01 vendor-ID", 1, _first(info.vendor_number, od[p.IDENTITY][1].default)),
            ("0x1018:02 product code", 2, _first(info.product_number,
                                                  od[p.IDENTITY][2].default)),
        )
        wrong = []
        for what, sub, eds_value in checks:
            if not isinstance(eds_value, int):
                continue  # the EDS does not say
            value = device_type if sub is None else self._sdo_read(drive, p.IDENTITY, sub,
                                                                   f"read {what}")
            if value != eds_value:
                wrong.append(f"{what} 0x{value:08X}, the EDS says 0x{eds_value:08X}")
        if wrong:
            raise CanBenchError(f"{drive.label}: not the drive the EDS {self.config.eds} "
                                f"describes: {'; '.join(wrong)}")

    def _configure_torque(self, drive: DriveView) -> None:
        rated = self._sdo_read(drive, p.RATED_TORQUE, None, "read 0x6076 motor rated torque")
        if rated <= 0:
            raise CanBenchError(f"{drive.label}: 0x6076 motor rated torque is {rated} mN·m")
        drive.rated = rated / 1000.0
        drive.max_raw = min(32767, math.ceil(1000.0 * self.config.max_torque / drive.rated))
        self._sdo_write(drive, p.MAX_TORQUE, None, drive.max_raw,
                        f"write 0x6072 max torque = {drive.max_raw} per mille")

    def _configure_timing(self, drive: DriveView) -> None:
        period_us = round(self._period * 1e6)
        self._sdo_write(drive, p.CYCLE_PERIOD, None, period_us,
                        f"write 0x1006 communication cycle period = {period_us} µs")
        value, exponent = interpolation_period(self._period)
        self._sdo_write(drive, p.INTERPOLATION_PERIOD, 1, value,
                        "write 0x60C2:01 interpolation time period value")
        self._sdo_write(drive, p.INTERPOLATION_PERIOD, 2, exponent,
                        "write 0x60C2:02 interpolation time index")

    def _map_pdos(self, drive: DriveView) -> None:
        node_id = drive.node.id
        # RPDO2-4 and TPDO2-4 off by their COB-ID's valid bit, one SDO each: canopen's
        # map.enabled = False + save() would rewrite their whole mapping too
        for n in range(1, 4):
            self._sdo_write(drive, 0x1400 + n, 1, 0x80000000 | (0x200 + 0x100 * n + node_id),
                            f"write 0x{0x1400 + n:04X}:01 (disable RPDO{n + 1})")
            self._sdo_write(drive, 0x1800 + n, 1, 0x80000000 | (0x180 + 0x100 * n + node_id),
                            f"write 0x{0x1800 + n:04X}:01 (disable TPDO{n + 1})")
        rpdo, tpdo = drive.node.rpdo[1], drive.node.tpdo[1]
        mode = self.config.mode
        mapping = p.RPDO_MAPPING[mode]
        index = p.SET_POINT[mode][0]
        target = drive.node.object_dictionary.get(index)
        if mode in p.PROFILE_MODES and target is not None and not target.pdo_mappable:
            mapping = tuple(entry for entry in mapping if entry[0] != index)  # it goes by SDO
            drive.sdo_target = True
        drive.vars = self._map(drive, rpdo, "RPDO1", 0x200 + node_id, mapping)
        drive.status_var = self._map(drive, tpdo, "TPDO1", 0x180 + node_id, p.TPDO_MAPPING)[0]
        tpdo.add_callback(self._bind(self._on_tpdo, drive))

    def _map(self, drive: DriveView, pdo_map: Any, name: str, cob_id: int,
             entries: tuple[tuple[int, int], ...]) -> list[Any]:
        pdo_map.clear()
        variables = []
        for index, bits in entries:
            var = pdo_map.add_variable(index, 0, bits)
            if var is None:
                raise CanBenchError(f"{drive.label}: the EDS {self.config.eds} has no object "
                                    f"0x{index:04X} to map into {name}")
            variables.append(var)
        pdo_map.cob_id, pdo_map.trans_type, pdo_map.enabled = cob_id, 1, True
        content = ", ".join(f"0x{i:04X} {v.name}" for (i, _), v in zip(entries, variables,
                                                                        strict=True))
        self._sdo(drive, f"configure {name} mapping ({content}) at COB-ID 0x{cob_id:03X}",
                  pdo_map.save)
        return variables

    def _check_set_point_rate(self) -> None:
        """PT or PV by SDO: time the set-point writes of a cycle; refuse a loop they cannot
        follow (they may take SDO_SHARE of a period, the rest is the cycle's)."""
        by_sdo = [d for d in self._drives if d.sdo_target]
        if not by_sdo:
            return
        mode = self.config.mode
        index, name = p.SET_POINT[mode]
        start = time.perf_counter()
        for _ in range(SDO_RATE_SAMPLES):
            for drive in by_sdo:
                self._sdo_write(drive, index, None, 0,
                                f"write 0x{index:04X} {name} (timing the set-point rate)")
        cycle = (time.perf_counter() - start) / SDO_RATE_SAMPLES
        self.set_point_rate = SDO_SHARE / cycle
        logger.info("CAN bench: %s set-points by SDO take %.2f ms a cycle: up to %.0f Hz",
                    mode, 1000 * cycle, self.set_point_rate)
        if self.set_point_rate < self.config.loop_rate:
            labels = ", ".join(d.label for d in by_sdo)
            raise CanBenchError(
                f"{labels}: {p.MODE_NAMES[mode]} with the {name} by SDO (0x{index:04X} cannot "
                f"be mapped into RPDO1): a cycle's set-points take {1000 * cycle:.2f} ms, so the "
                f"bench holds {self.set_point_rate:.0f} updates a second ({SDO_SHARE:.0%} of a "
                f"period for them); the profile's lower loop runs at "
                f"{self.config.loop_rate:g} Hz, which the drive cannot follow: lower "
                f"control.lower_rate_hz to {self.set_point_rate:.0f} Hz or less, or use a "
                f"drive that maps 0x{index:04X}")

    def _check_fault(self, drive: DriveView) -> None:
        statusword = self._sdo_read(drive, p.STATUSWORD, None, "read 0x6041 statusword")
        if not p.is_fault(statusword):
            return
        code = self._sdo_read(drive, p.ERROR_CODE, None, "read 0x603F error code")
        drive.error_code = code
        if not self.config.reset_faults:
            raise CanBenchError(f"{drive.label}: in FAULT (0x603F error code 0x{code:04X}) and "
                                f"reset_faults is off")
        logger.warning("%s: in FAULT (error code 0x%04X) at start-up, resetting", drive.label,
                       code)

    def _start_node(self, drive: DriveView) -> None:
        # nmt.wait_for_heartbeat() returns on the next heartbeat whatever it reports; this
        # waits for one that reports OPERATIONAL
        drive.node.nmt.send_command(0x01)  # start remote node
        if not self._wait_for(lambda: drive.heartbeat_state == NMT_OPERATIONAL):
            state = NMT_NAMES.get(drive.heartbeat_state, drive.heartbeat_state)
            raise CanBenchError(f"{drive.label}: no heartbeat reporting NMT OPERATIONAL within "
                                f"{self.config.bringup_timeout:g} s of NMT start (last: {state})")

    def _enable(self) -> None:
        """402 state machine to OPERATION ENABLED with SYNC and RPDO1 sent in the background."""
        self._hold(p.CW_DISABLE_VOLTAGE)
        try:
            for drive in self._drives:
                try:
                    drive.node.check_statusword()  # start from the state the drive is in
                    drive.node.state = "OPERATION ENABLED"
                except (RuntimeError, ValueError) as exc:
                    raise CanBenchError(self._enable_failure(drive, exc)) from exc
        finally:
            self._release_hold()

    def _enable_failure(self, drive: DriveView, exc: Exception) -> str:
        state = self._state_of(drive)
        text = f"{drive.label}: could not reach OPERATION ENABLED ({exc}); state {state}"
        if state == "FAULT":
            code = drive.error_code
            text += (f", error code 0x{code:04X}" if code is not None else "") + (
                " (the fault persists after fault reset)" if self.config.reset_faults else "")
        return text

    def _prime(self) -> None:
        """Cycles with zero torque until every drive and sensor frame has answered."""
        first = self._sync_count + 1
        end = time.monotonic() + self.config.bringup_timeout
        while time.monotonic() < end:
            self._send_cycle(p.CW_ENABLE_OPERATION, [0, 0])
            time.sleep(self._period)
            if self._missing(first) == []:
                return
        raise CanBenchError(f"no answer to SYNC within {self.config.bringup_timeout:g} s of "
                            f"start-up from: {', '.join(self._missing(first))}; are those "
                            f"nodes on the bus?")

    def _missing(self, since_sync: int) -> list[str]:
        missing = [d.label + " TPDO1" for d in self._drives if d.rx_sync < since_sync]
        return missing + [f.label for f in self._frames.values() if f.rx_sync < since_sync]

    def _wait_for(self, condition: Callable[[], bool]) -> bool:
        end = time.monotonic() + self.config.bringup_timeout
        while not condition():
            if time.monotonic() > end:
                return False
            time.sleep(0.001)
        return True

    def _sdo(self, drive: DriveView, what: str, action: Callable[[], Any]) -> Any:
        try:
            return action()
        except SdoAbortedError as exc:
            raise CanBenchError(f"{drive.label}: SDO {what} aborted by the drive: {exc}"
                                ) from exc
        except SdoCommunicationError as exc:
            raise CanBenchError(f"{drive.label}: SDO {what}: no valid response ({exc}); is the "
                                f"drive on the bus at node id {drive.node.id}?") from exc
        except KeyError as exc:
            raise CanBenchError(f"{drive.label}: SDO {what}: the EDS {self.config.eds} has no "
                                f"such object ({exc})") from exc

    def _sdo_entry(self, drive: DriveView, index: int, subindex: int | None) -> Any:
        entry = drive.node.sdo[index]
        return entry if subindex is None else entry[subindex]

    def _sdo_read(self, drive: DriveView, index: int, subindex: int | None, what: str) -> int:
        return self._sdo(drive, what, lambda: self._sdo_entry(drive, index, subindex).raw)

    def _sdo_write(self, drive: DriveView, index: int, subindex: int | None, value: int,
                   what: str) -> None:
        def write() -> None:
            self._sdo_entry(drive, index, subindex).raw = value
        self._sdo(drive, what, write)

    def _disconnect(self) -> None:
        try:
            if self._network.bus is not None:
                self._network.disconnect()
        except Exception as exc:  # noqa: BLE001 - leaving the bus must not mask the first error
            logger.warning("CAN bench: error while leaving the bus: %s", exc)
