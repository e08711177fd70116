"""The bench kinds, in one table: what each is configured with and how it is opened for a run.

python-can's interface table is the model: a kind's name maps to its config model (parsed and
checked from the bench's JSON config, errors naming the field) and its factory (the bench for a
profile on a clock, configured but not yet activated: the caller activates it, see
core.bench_interface.Bench). The API's accepted kinds, the scheduler's local-worker rule and the
worker's construction all read this table, so adding a kind is one entry in ``KINDS``.

    spec = BenchSpec("emulated-can", {"bitrate": 500_000})  # ValueError naming a bad field
    with spec.open(profile, clock) as bench:  # configured
        bench.activate()  # brought up
        run_loop(profile, bench, clock)

Any kind's config may name the bench's environmental chamber, ``"chamber": {"host", "port",
"unit", "map"}`` (drivers/chamber/session.py checks it); the kind's own model sees the rest.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from contextlib import AbstractContextManager, closing, contextmanager
from dataclasses import dataclass, field
from typing import Any

from core.bench_interface import Bench, Clock
from core.profiles import TestProfile
from drivers.can.bench import CanBench, can_metrics
from drivers.can.config import CanBenchConfig, config_from_dict, loop_config
from drivers.can.file_check import FileCheckError, require_files
from drivers.can.rehearsal import can_bench_for
from drivers.can.safe_state import disable_drives
from drivers.chamber.session import ChamberConfig, chamber_config
from drivers.profile_bench import PLANT_DISTURBANCES, emulated_bench_for

Opener = Callable[[Any, TestProfile, Clock], AbstractContextManager[Bench]]


@dataclass(frozen=True)
class BenchKind:
    """One kind of bench: how to read its config and open it, and how it runs."""

    name: str
    description: str
    parse: Callable[[Mapping[str, Any]], Any]  # the bench's JSON config -> its config model
    open: Opener  # (config model, profile, clock) -> a context of the configured bench
    local_worker: bool  # the server spawns its worker on its own machine (no hardware)
    realtime_only: bool  # a run asked for as fast as possible runs in real time
    real_plant: bool  # real hardware: the profile's emulator disturbances are not applied
    metrics: Callable[[Bench], dict[str, Any]] = lambda bench: {}  # a run's bench metrics
    # the server's own way to the safe state once the worker is killed (None: the kill is it)
    safe_state: Callable[[Any], str] | None = None
    # False: the bench runs nothing, it only holds runs executed elsewhere (``virtual``)
    executes: bool = True


# --- the kinds -------------------------------------------------------------------------------


def _no_config(config: Mapping[str, Any]) -> None:
    if config:
        raise ValueError(f"bench config: the emulated bench takes none, got "
                         f"{', '.join(map(repr, config))}")


def _torque_config(config: Mapping[str, Any]) -> CanBenchConfig:
    """A CAN kind's config: the loop commands torque, so the drives run in CST (or PT, profile
    torque, on drives without CST). Its EDS and DBC
    are checked (drivers/can/file_check.py): a FileCheckError lists every problem."""
    parsed = config_from_dict(config)
    if parsed.mode not in CanBench.MODES:
        raise ValueError(f"CanBenchConfig.mode: a run's loop commands torque, so must be "
                         f"{' or '.join(map(repr, CanBench.MODES))}, got {parsed.mode!r} "
                         f"(CanVelocityBench drives CSV or PV outside runs)")
    require_files(parsed.eds, parsed.dbc, parsed.mode, parsed.node_ids)
    return parsed


def _open_emulated(_: None, profile: TestProfile, clock: Clock) -> AbstractContextManager:
    return closing(emulated_bench_for(profile, clock))


def _open_can(config: CanBenchConfig, profile: TestProfile, clock: Clock
              ) -> AbstractContextManager:
    return closing(CanBench(loop_config(profile, config), clock))  # no bus touched yet


EMULATED_CAN_INTERFACES = ("unix", "virtual")  # nodes in a process of their own / the worker's


def _emulated_can_config(config: Mapping[str, Any]) -> CanBenchConfig:
    """The emulated nodes in a process of their own on a ``unix`` bus (the default: the loop
    keeps its GIL, as with real drives), or in the worker's process on python-can's
    ``virtual`` bus; a fresh channel unless the config names one."""
    interface = config.get("interface", "unix")
    if interface not in EMULATED_CAN_INTERFACES:
        raise ValueError(f"bench config: interface of an emulated-can bench must be 'unix' "
                         f"(nodes in a process of their own) or 'virtual' (in the worker's), "
                         f"got {interface!r}")
    return _torque_config({"interface": "unix", "channel": "", **config})


def _emulated_can_safe_state(config: CanBenchConfig) -> str:
    """The server's own bus reaches the nodes of a named channel; a fresh channel's nodes are
    the worker's (in its process, or in a child that ends with it)."""
    if not config.channel:
        return ("emulated-can bench: its nodes ended with the worker (their channel is the "
                "worker's own)")
    return disable_drives(config)


@contextmanager
def _open_emulated_can(config: CanBenchConfig, profile: TestProfile, clock: Clock
                       ) -> Iterator[Bench]:
    with can_bench_for(profile, clock, config, activate=False) as (bench, _):
        yield bench


def _no_virtual_config(config: Mapping[str, Any]) -> None:
    if config:
        raise ValueError(f"bench config: a virtual bench takes none, got "
                         f"{', '.join(map(repr, config))}")


def _open_virtual(_: None, profile: TestProfile, clock: Clock) -> AbstractContextManager:
    raise ValueError(VIRTUAL_RUNS_NOTHING)


VIRTUAL_RUNS_NOTHING = ("a virtual bench runs nothing: it holds runs simulated elsewhere "
                        "(trackbench sweep --server, POST /api/runs/import)")


def _can_metrics(bench: Bench) -> dict[str, Any]:
    return can_metrics(bench)  # type: ignore[arg-type]


KINDS: dict[str, BenchKind] = {kind.name: kind for kind in (
    BenchKind("emulated", "the in-process emulated bench (drivers/emulated.py), either clock",
              _no_config, _open_emulated, local_worker=True, realtime_only=False,
              real_plant=False),
    BenchKind("can", "CiA 402 drives and DBC sensors on a real bus (drivers/can/)",
              _torque_config, _open_can, local_worker=False, realtime_only=True,
              real_plant=True, metrics=_can_metrics, safe_state=disable_drives),
    BenchKind("emulated-can", "the CAN bench against emulated nodes in a process of their own "
              "(drivers/can/rehearsal.py), for demos and CI",
              _emulated_can_config, _open_emulated_can, local_worker=True,
              realtime_only=True, real_plant=False, metrics=_can_metrics,
              safe_state=_emulated_can_safe_state),
    BenchKind("virtual", "no bench: holds runs simulated elsewhere (trackbench sweep "
              "--server), never a worker, never a queued run",
              _no_virtual_config, _open_virtual, local_worker=False, realtime_only=False,
              real_plant=False, executes=False),
)}  # fmt: skip


# --- reading the table -----------------------------------------------------------------------


def kind_names() -> tuple[str, ...]:
    """Every bench kind, in the table's order."""
    return tuple(KINDS)


def bench_kind(name: object) -> BenchKind:
    """The kind called ``name``; ValueError listing the kinds for any other."""
    kind = KINDS.get(name) if isinstance(name, str) else None
    if kind is None:
        raise ValueError(f"bench kind: must be one of {', '.join(KINDS)}, got {name!r}")
    return kind


def runs_local_worker(name: str) -> bool:
    """The server spawns this kind's worker itself (False for an unknown kind)."""
    kind = KINDS.get(name)
    return kind is not None and kind.local_worker


def executes_runs(name: str) -> bool:
    """A bench of this kind runs what is queued on it (False for ``virtual``; True for an
    unknown kind, which the table refuses elsewhere)."""
    kind = KINDS.get(name)
    return kind is None or kind.executes


def worker_kind_names() -> tuple[str, ...]:
    """The kinds a worker can drive (every kind that executes runs)."""
    return tuple(name for name, kind in KINDS.items() if kind.executes)


def put_in_safe_state(name: str, config: Mapping[str, Any]) -> str:
    """The server's stop of a bench whose worker was killed: the kind's own path (CAN: disable
    the drives over a bus of the server's, drivers/can/safe_state.py); what it did. Never
    raises: a stop path reports, it does not fail."""
    kind = KINDS.get(name)
    if kind is None or kind.safe_state is None:
        return f"{name} bench: no drives outside the worker, the kill stopped it"
    try:
        return kind.safe_state(kind.parse(config))
    except Exception as exc:  # a bad config, a missing bus: say it, the kill stands
        return f"{name} bench: safe state NOT reached ({type(exc).__name__}: {exc})"


@dataclass(frozen=True)
class BenchSpec:
    """The bench a worker drives: its ``kind`` (a KINDS name) and ``config`` (the bench's config
    JSON, checked by the kind's config model). ValueError naming the problem for a bad one."""

    kind: str = "emulated"
    config: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        bench_kind(self.kind)
        if not isinstance(self.config, Mapping):
            raise ValueError(f"bench config: must be a JSON object, got "
                             f"{type(self.config).__name__}")
        problems = []
        for check in (self.settings, self._chamber):  # fail now, not when a run starts
            try:
                check()
            except FileCheckError:  # the EDS/DBC's own list, each problem at its file
                raise
            except ValueError as exc:
                problems.append(str(exc))
        if problems:
            raise ValueError("; ".join(problems))

    @property
    def entry(self) -> BenchKind:
        return bench_kind(self.kind)

    def settings(self) -> Any:
        """The config model of the kind (a CanBenchConfig for a CAN kind, whose loop rate is a
        run's to set; None for ``emulated``)."""
        return self.entry.parse({k: v for k, v in self.config.items() if k != "chamber"})

    @property
    def chamber(self) -> ChamberConfig | None:
        """The bench's environmental chamber (None: it has none)."""
        return self._chamber()

    def _chamber(self) -> ChamberConfig | None:
        data = self.config.get("chamber")
        return None if data is None else chamber_config(data)

    def open(self, profile: TestProfile, clock: Clock) -> AbstractContextManager[Bench]:
        """A context of the bench set up for ``profile`` on ``clock``: configured, not
        activated; closed on exit."""
        return self.entry.open(self.settings(), profile, clock)

    def notes(self, profile: TestProfile, realtime: bool) -> list[str]:
        """What the operator should know about this bench and run before it starts."""
        entry, notes = self.entry, []
        if entry.realtime_only and not realtime:
            notes.append(f"{self.kind} bench: runs in real time only, not as fast as possible")
        if entry.real_plant and any(isinstance(d, PLANT_DISTURBANCES)
                                    for d in profile.disturbances):
            notes.append(f"{self.kind} bench: the profile's torque pulses and sensor biases are "
                         f"emulator disturbances and are not applied on a real bench")
        return notes

    @classmethod
    def from_info(cls, info: object, default: BenchSpec | None = None) -> BenchSpec:
        """The spec a server sent (``{"kind": ..., "config": {...}}``), else ``default``."""
        if isinstance(info, Mapping) and info.get("kind") is not None:
            return cls(info["kind"], info.get("config") or {})
        return default if default is not None else cls()
