"""A rehearsal of a run over CAN: a CAN bench against emulated nodes that play a profile's plant.

(This was drivers/can/loop.py: it builds a bench for a run, it is not a loop.)
``can_bench_for(profile, clock)`` is ``drivers.profile_bench.emulated_bench_for`` over CAN: the
same plant (stand-in driver, disturbances, start state, seed) behind the emulated CiA 402 drives
and sensor node on python-can's virtual bus, and a CanBench talking to them on ``clock``::

    clock = RealTimeClock(profile.control.lower_period)
    with can_bench_for(profile, clock) as (bench, nodes):  # activated: drives enabled
        with clock.run(reset_time=True):  # the loop counts its deadlines from t = 0
            result = run_loop(profile, bench, clock)

Clocks. The CAN bench timestamps on the loop's clock, which a run restarts at 0 (the bench
takes that, see drivers/can/bench.py). The plant has a clock of its own (PlantClock) that
reads 0 until the nodes process the SYNC of the loop's first command (the bench's
``first_command_sync``), and runs from then on:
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

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, Literal

from core.bench_interface import Clock
from core.profiles import TestProfile
from core.validation import one_of
from drivers.can.bench import CanDrives
from drivers.can.config import CanBenchConfig, loop_config
from drivers.can.emulated_nodes import EmulatedCanNodes, emulated_can_bench
from drivers.emulated import EmulatorParams
from drivers.profile_bench import emulated_bench_for

PlantTiming = Literal["realtime", "sync"]


class PlantClock:
    """Time of an emulated plant: 0 until it starts, then seconds of real time since; or, with
    ``sync_period``, ``sync_period`` per SYNC since (see the module docstring).

    ``start()`` starts it now; ``start_at_sync(n)`` at the nodes' n-th SYNC, which they report
    through ``on_sync`` as they process it (SYNCs still queued for them when the loop starts
    must not move the plant); ``start_sync`` asks for that number when none was given (a
    CanBench's ``first_command_sync``, None until its first command).
    """

    def __init__(self, sync_period: float | None = None,
                 start_sync: Callable[[], int | None] | None = None) -> None:
        if sync_period is not None and not 0 < sync_period < 1.0:
            raise ValueError(f"sync_period: must be None or in (0, 1) s, got {sync_period!r}")
        self.sync_period = sync_period
        self.start_sync = start_sync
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
        if self._start_sync is None and self.start_sync is not None:
            self._start_sync = self.start_sync()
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


@contextmanager
def can_bench_for(
    profile: TestProfile,
    clock: Clock,
    config: CanBenchConfig | None = None,
    *,
    params: EmulatorParams | None = None,
    seed: int | None = None,
    plant_timing: PlantTiming = "realtime",
    activate: bool = True,
    **node_options: Any,
) -> Iterator[tuple[CanDrives, EmulatedCanNodes]]:
    """A CanBench on ``clock`` and emulated nodes backed by ``emulated_bench_for(profile,
    plant_clock, params, seed)``, ready for ``run_loop(profile, bench, clock)``; both closed on
    exit. The plant's clock is a PlantClock that starts at the SYNC of
    the bench's first command, running in real time or by SYNC (``plant_timing``, see the
    module docstring). The bench is activated unless ``activate`` is False (then the caller
    activates it).

    ``config`` defaults to CanBenchConfig on the virtual interface (a fresh channel unless it
    names one); its loop rate is the profile's. ``node_options`` go to EmulatedCanNodes.
    """
    one_of("plant_timing", plant_timing, ("realtime", "sync"))
    config = loop_config(profile, config or CanBenchConfig(interface="virtual", channel=""))
    plant_clock = PlantClock(profile.control.lower_period if plant_timing == "sync" else None)
    plant = emulated_bench_for(profile, plant_clock, params, seed)
    node_options.setdefault("on_sync", plant_clock.on_sync)
    with emulated_can_bench(plant, clock, config, activate=False,
                            **node_options) as (bench, nodes):
        plant_clock.start_sync = lambda: bench.first_command_sync
        if activate:
            bench.activate()
        yield bench, nodes
