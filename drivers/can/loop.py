"""The two-layer loop (core/loop.py) over CAN: emulated nodes for a profile, the bench config.

``can_bench_for(profile, clock)`` is ``drivers.profile_bench.emulated_bench_for`` over CAN: the
same plant (stand-in driver, disturbances, start state, seed) behind the emulated CiA 402 drives
and sensor node on python-can's virtual bus, and a CanBench talking to them on ``clock``::

    clock = RealTimeClock(profile.control.lower_period)
    with can_bench_for(profile, clock) as (bench, nodes):
        with clock.run(reset_time=True):  # the loop counts its deadlines from t = 0
            result = run_loop(profile, bench, clock)

Clocks. The CAN bench timestamps on the loop's clock, which a run restarts at 0 (the bench
takes that, see drivers/can/bench.py). The plant has a clock of its own (PlantClock) that
reads 0 until the nodes process the SYNC of the loop's first command, and runs from then on:
the plant waits at the profile's start state (at speed, in equilibrium) while the nodes come
up and the bench holds the drives at zero torque, and, as in the in-process run, the loop's
first command acts from plant time 0. Starting it at that SYNC, not when the bench sends it,
matters: a held zero-torque SYNC still queued for the nodes would otherwise run the plant
against no load (at 16 kN·m of drive torque on 50 kg·m², 0.6 rad/s in 2 ms).

Plant timing. ``"realtime"`` (the default, for demos and the server's emulated-CAN bench): the
plant's time is real time, so a late cycle holds its command that much longer, as on a real
bench. ``"sync"``: each SYNC advances the plant by one communication cycle (the loop's period),
as a drive in a cyclic synchronous mode applies each set-point for one cycle; a stall of the
host then delays the run in wall time but not in the plant's. That isolates what the CAN path
itself does to a run (protocol, quantisation, one period of feedback delay) from the host's
scheduling jitter, which the loop's lateness statistics report: the comparison with the
in-process run uses it.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any, Literal

from core.bench_interface import Clock
from core.pair import Pair
from core.profiles import TestProfile
from drivers.can.bench import CanBench, CanBenchConfig
from drivers.can.emulated_nodes import EmulatedCanNodes, emulated_can_bench
from drivers.emulated import EmulatorParams
from drivers.profile_bench import emulated_bench_for

# set by the profile (one SYNC per lower-layer period), never by a bench's configuration
PROFILE_FIELDS = ("loop_rate",)


PlantTiming = Literal["realtime", "sync"]


class PlantClock:
    """Time of an emulated plant: 0 until it starts, then seconds of real time since; or, with
    ``sync_period``, ``sync_period`` per SYNC since (see the module docstring).

    ``start()`` starts it now; ``start_at_sync(n)`` at the nodes' n-th SYNC, which they report
    through ``on_sync`` as they process it (SYNCs still queued for them when the loop starts
    must not move the plant).
    """

    def __init__(self, sync_period: float | None = None) -> None:
        if sync_period is not None and not 0 < sync_period < 1.0:
            raise ValueError(f"sync_period: must be None or in (0, 1) s, got {sync_period!r}")
        self.sync_period = sync_period
        self._origin: float | None = None
        self._start_sync: int | None = None
        self._syncs = 0  # SYNCs since the start

    @property
    def started(self) -> bool:
        return self._origin is not None

    @property
    def armed(self) -> bool:
        return self._start_sync is not None or self.started

    def start(self) -> None:
        if self._origin is None:
            self._origin = time.perf_counter()

    def start_at_sync(self, number: int) -> None:
        if not self.armed:
            self._start_sync = number

    def on_sync(self, number: int) -> None:
        """The nodes process their ``number``-th SYNC (before reading the plant)."""
        if self._start_sync is None or number < self._start_sync:
            return
        self.start()
        self._syncs = number - self._start_sync

    def now(self) -> float:
        origin = self._origin
        if origin is None:
            return 0.0
        if self.sync_period is not None:
            return self._syncs * self.sync_period
        return time.perf_counter() - origin

    def wait_until(self, t: float) -> None:
        """For the Clock protocol: the plant never waits."""
        if not self.started:
            raise RuntimeError("PlantClock.wait_until: the clock has not started")
        time.sleep(max(0.0, t - self.now()))


class _LoopCanBench(CanBench):
    """A CanBench whose first write() starts the plant's clock at the SYNC it sends, so the
    plant integrates from t = 0 with that command and no held zero-torque cycle before it."""

    def __init__(self, config: CanBenchConfig, clock: Clock, plant_clock: PlantClock) -> None:
        self.plant_clock = plant_clock
        super().__init__(config, clock)

    def write(self, torque_command: Pair) -> None:
        if not self.plant_clock.armed:
            if self._holding:  # its SYNCs end here, so the next one sent is the write's
                self._release_hold()
            self.plant_clock.start_at_sync(self.syncs_sent + 1)
        super().write(torque_command)


def loop_config(profile: TestProfile, config: CanBenchConfig) -> CanBenchConfig:
    """``config`` with the loop rate of the profile's lower layer (one SYNC per period)."""
    return dataclasses.replace(config, loop_rate=profile.control.lower_rate_hz)


def config_from_dict(data: Mapping[str, Any]) -> CanBenchConfig:
    """A CanBenchConfig from a bench's JSON configuration (field names as in CanBenchConfig;
    the loop rate is a run's to set, see loop_config). An unknown field, a ``loop_rate`` or a
    bad value raise a ValueError naming the field."""
    if not isinstance(data, Mapping):
        raise ValueError(f"bench config: must be a JSON object, got {type(data).__name__}")
    known = {f.name for f in dataclasses.fields(CanBenchConfig)}
    for name in data:
        if name in PROFILE_FIELDS:
            raise ValueError(f"bench config: {name!r} is set by the test profile "
                             f"(control.lower_rate_hz), not by the bench")
        if name not in known:
            raise ValueError(f"bench config: unknown field {name!r}; known fields: "
                             f"{', '.join(sorted(known - set(PROFILE_FIELDS)))}")
    try:
        return CanBenchConfig(**data)
    except TypeError as exc:  # a value of a type the checks cannot compare
        raise ValueError(f"bench config: {exc}") from exc


@contextmanager
def can_bench_for(
    profile: TestProfile,
    clock: Clock,
    config: CanBenchConfig | None = None,
    *,
    params: EmulatorParams | None = None,
    seed: int | None = None,
    plant_timing: PlantTiming = "realtime",
    **node_options: Any,
) -> Iterator[tuple[CanBench, EmulatedCanNodes]]:
    """A CanBench on ``clock`` and emulated nodes backed by ``emulated_bench_for(profile,
    plant_clock, params, seed)``, ready for ``run_loop(profile, bench, clock)``; both closed on
    exit. The plant's clock is a PlantClock (``bench.plant_clock``) that the bench's first
    write() starts, running in real time or by SYNC (``plant_timing``, see the module
    docstring).

    ``config`` defaults to CanBenchConfig on the virtual interface (a fresh channel unless it
    names one); its loop rate is the profile's. ``node_options`` go to EmulatedCanNodes.
    """
    if plant_timing not in ("realtime", "sync"):
        raise ValueError(f"plant_timing: must be 'realtime' or 'sync', got {plant_timing!r}")
    config = loop_config(profile, config or CanBenchConfig(interface="virtual", channel=""))
    plant_clock = PlantClock(profile.control.lower_period if plant_timing == "sync" else None)
    plant = emulated_bench_for(profile, plant_clock, params, seed)
    factory = functools.partial(_LoopCanBench, plant_clock=plant_clock)
    node_options.setdefault("on_sync", plant_clock.on_sync)
    with emulated_can_bench(plant, clock, config, bench_factory=factory,
                            **node_options) as (bench, nodes):
        yield bench, nodes


def can_metrics(bench: CanBench) -> dict[str, float | int | bool]:
    """The CAN side of a run's metrics: round trip, lost and error frames, bus load, stop."""
    stats = bench.stats()
    metrics: dict[str, float | int | bool] = {
        f"can_{name}": value for name, value in dataclasses.asdict(stats).items()}
    report = bench.stop_report
    if report is not None:
        metrics["can_stop_duration"] = report.duration
        metrics["can_drives_disabled"] = all(report.disabled)
    return metrics
