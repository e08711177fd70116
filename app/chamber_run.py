"""The chamber's part of a run, for the worker's ``run_test`` and headless ``simulate``.

``chamber_for_run`` opens the run's chamber (drivers/chamber/session.py), checks it has no alarm
and conditions it, and then gives the loop its ``environment`` (the chamber channels) and a
``stop_request`` that adds the chamber's interlocks to the caller's:

- a virtual-time run with an ``environment`` in its profile (or on a bench that names a chamber)
  gets an emulated PLC advanced in virtual time, through the same Modbus TCP driver;
- a real-time run on a bench that names a chamber talks to it; a real-time run whose profile
  has an ``environment`` on a bench without a chamber fails with the reason;
- otherwise there is no chamber: the channels are NaN.

The run's chamber record (which chamber, the map file and its hash) is ``ChamberRun.record``.
"""

from __future__ import annotations

import logging
import subprocess
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from app.settings import parse_address
from core.profiles import TestProfile
from drivers.chamber.client import ChamberError
from drivers.chamber.register_map import load_register_map
from drivers.chamber.session import (
    ChamberConfig,
    ChamberRunError,
    ChamberSession,
    alarm_reason,
    chamber_config,
    check_connection,
)

logger = logging.getLogger(__name__)
EMULATOR_PORT = 5020  # `trackbench chamber emulate`'s default

StopRequest = Callable[[], str | None]
Emit = Callable[[str, str], None]  # (event kind, message), at run time 0


@dataclass
class ChamberRun:
    """What the loop needs of the chamber; ``ended`` (status, reason) if the run must not
    start (the reason is already sent as an event)."""

    session: ChamberSession | None = None
    stop_request: StopRequest | None = None
    ended: tuple[str, str] | None = None

    @property
    def environment(self) -> Callable[[float], tuple[float, ...]] | None:
        return None if self.session is None else self.session.channels

    @property
    def record(self) -> dict[str, Any] | None:
        return None if self.session is None else self.session.describe()

    def start(self) -> None:
        if self.session is not None:
            self.session.start_run()


def chamber_record(config: dict[str, Any], profile_spec: dict[str, Any],
                   realtime: bool) -> dict[str, Any] | None:
    """The run record's ``chamber``: which chamber (emulated, or host, port, unit), the map
    file and its SHA-256; None for a run without one (as ``open_session`` decides)."""
    try:
        chamber = chamber_config(config["chamber"]) if config.get("chamber") else None
    except ValueError as exc:
        return {"error": str(exc)}
    if not realtime and (profile_spec.get("environment") or chamber is not None):
        register_map = (chamber.register_map if chamber else None) or load_register_map()
        return {"emulated": True, "map": register_map.source, "map_sha256": register_map.sha256}
    if realtime and chamber is not None:
        return {**chamber.describe(), "emulated": False}
    return None


def chamber_alarm(config: dict[str, Any], timeout: float = 1.0) -> str | None:
    """The alarm of a bench's chamber if it answers with one (None: no chamber, no alarm, or
    no answer: a run then fails with the reason when it starts)."""
    try:
        chamber = chamber_config(config["chamber"]) if config.get("chamber") else None
        if chamber is None:
            return None
        return alarm_reason(check_connection(chamber, timeout))
    except (ValueError, ChamberError):
        return None


def connection_problem(config: dict[str, Any], timeout: float = 1.0) -> str | None:
    """Why a bench's chamber cannot be read (None: it can, or there is none)."""
    try:
        chamber = chamber_config(config["chamber"]) if config.get("chamber") else None
        if chamber is not None:
            check_connection(chamber, timeout)
    except ChamberError as exc:
        return f"chamber: {exc}"
    return None


def default_chamber(setting: str | None) -> dict[str, Any] | None:
    """The default bench's ``chamber`` config from $TRACKBENCH_CHAMBER (app/settings.py)."""
    if not setting:
        return None
    if setting.startswith("emulate"):
        _, _, port = setting.partition(":")
        return {"host": "127.0.0.1", "port": int(port or EMULATOR_PORT)}
    host, port = parse_address(setting, "TRACKBENCH_CHAMBER")
    return {"host": host, "port": port}


def start_emulator(setting: str | None) -> subprocess.Popen | None:
    """``trackbench chamber emulate`` in a process of its own, for $TRACKBENCH_CHAMBER
    ``emulate[:PORT]`` (None otherwise)."""
    if not setting or not setting.startswith("emulate"):
        return None
    port = default_chamber(setting)["port"]
    logger.info("starting the emulated chamber PLC on 127.0.0.1:%d", port)
    return subprocess.Popen([sys.executable, "-m", "app.cli", "chamber", "emulate",
                             "--port", str(port)], stdout=subprocess.DEVNULL)


def stop_emulator(process: subprocess.Popen | None) -> None:
    if process is None:
        return
    process.terminate()
    try:
        process.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def _with_interlocks(stop_request: StopRequest | None, session: ChamberSession) -> StopRequest:
    def why() -> str | None:
        return (stop_request() if stop_request is not None else None) or session.stop_reason()

    return why


def open_session(chamber: ChamberConfig | None, profile: TestProfile,
                 realtime: bool) -> ChamberSession | None:
    """The run's chamber session (None: no chamber); ChamberRunError if it needs one it lacks."""
    if not realtime:
        if profile.environment is None and chamber is None:
            return None
        return ChamberSession.virtual(profile.environment, chamber)
    if chamber is None:
        if profile.environment is not None:
            raise ChamberRunError("failed", "the profile has an environment section but the "
                                            "bench names no chamber")
        return None
    return ChamberSession.real(chamber, profile.environment)


@contextmanager
def chamber_for_run(chamber: ChamberConfig | None, profile: TestProfile, realtime: bool,
                    stop_request: StopRequest | None, emit: Emit) -> Iterator[ChamberRun]:
    """The run's chamber, ready and conditioned (see the module's doc); closed on exit."""
    run = ChamberRun(stop_request=stop_request)
    try:
        run.session = open_session(chamber, profile, realtime)
    except (ChamberRunError, ChamberError, OSError) as exc:
        reason = exc.reason if isinstance(exc, ChamberRunError) else f"chamber: {exc}"
        emit("fault", reason)
        run.ended = ("failed", reason)
        yield run
        return
    try:
        if run.session is not None:
            run.session.check_ready()
            run.session.condition(stop_request, emit)
            run.stop_request = _with_interlocks(stop_request, run.session)
    except ChamberRunError as exc:
        emit("fault" if exc.status == "failed" else "abort", exc.reason)
        run.ended = (exc.status, exc.reason)
    try:
        yield run
    finally:
        if run.session is not None:
            run.session.close()
