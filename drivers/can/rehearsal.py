"""A rehearsal of a run over CAN: a CAN bench against emulated nodes that play a profile's plant.

(This was drivers/can/loop.py: it builds a bench for a run, it is not a loop.)
``can_bench_for(profile, clock)`` is ``drivers.profile_bench.emulated_bench_for`` over CAN: the
same plant (stand-in driver, disturbances, start state, seed) behind the emulated CiA 402 drives
and sensor node, and a CanBench talking to them on ``clock``. The config's interface places the
nodes: ``virtual`` (the default here) in this process on python-can's virtual bus; ``unix`` (the
``emulated-can`` kind's default) in a process of their own on the unix bus, as real nodes are
hardware of their own (drivers/can/node_process.py, drivers/can/unix_bus.py)::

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

import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from typing import Any

from core.bench_interface import Clock
from core.profiles import TestProfile
from core.validation import one_of
from drivers.can.bench import CanDrives, open_can_bench
from drivers.can.config import CanBenchConfig, loop_config
from drivers.can.emulated_nodes import EmulatedCanNodes, emulated_can_bench
from drivers.can.node_process import NodesProcess, NodesSpec
from drivers.can.plant_clock import PlantClock, PlantTiming
from drivers.can.unix_bus import INTERFACE as UNIX
from drivers.emulated import EmulatorParams
from drivers.profile_bench import emulated_bench_for

__all__ = ["PlantClock", "PlantTiming", "can_bench_for"]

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
) -> Iterator[tuple[CanDrives, EmulatedCanNodes | NodesProcess]]:
    """A CanBench on ``clock`` and emulated nodes backed by ``emulated_bench_for(profile,
    plant_clock, params, seed)``, ready for ``run_loop(profile, bench, clock)``; both closed on
    exit. The plant's clock is a PlantClock that starts at the SYNC of
    the bench's first command, running in real time or by SYNC (``plant_timing``, see the
    module docstring). The bench is activated unless ``activate`` is False (then the caller
    activates it).

    ``config`` defaults to CanBenchConfig on the virtual interface (a fresh channel unless it
    names one); its loop rate is the profile's. Its interface places the nodes: ``virtual``
    in this process (EmulatedCanNodes), ``unix`` in a process of their own (NodesProcess, see
    the module docstring). ``node_options`` go to EmulatedCanNodes (plain values only for
    ``unix``: they are pickled).
    """
    one_of("plant_timing", plant_timing, ("realtime", "sync"))
    config = loop_config(profile, config or CanBenchConfig(interface="virtual", channel=""))
    if config.interface == UNIX:
        with _nodes_in_a_process(profile, clock, config, params, seed, plant_timing, activate,
                                 node_options) as pair:
            yield pair
        return
    plant_clock = PlantClock(profile.control.lower_period if plant_timing == "sync" else None)
    plant = emulated_bench_for(profile, plant_clock, params, seed)
    node_options.setdefault("on_sync", plant_clock.on_sync)
    with emulated_can_bench(plant, clock, config, activate=False,
                            **node_options) as (bench, nodes):
        plant_clock.start_sync = lambda: bench.first_command_sync
        if activate:
            bench.activate()
        yield bench, nodes


@contextmanager
def _nodes_in_a_process(
    profile: TestProfile, clock: Clock, config: CanBenchConfig, params: EmulatorParams | None,
    seed: int | None, plant_timing: PlantTiming, activate: bool, node_options: dict[str, Any],
) -> Iterator[tuple[CanDrives, NodesProcess]]:
    """can_bench_for with the nodes in a child process on a ``unix`` channel (fresh unless
    named); the bench is configured first (its checks need no child)."""
    if not config.channel:
        config = replace(config, channel=f"trackbench-{uuid.uuid4().hex[:12]}")
    bench = open_can_bench(config, clock)
    # the plant's kernels, which the loop shares, compile (or load) here, as the in-process
    # nodes' construction does, not in the loop's first cycles
    warm = emulated_bench_for(profile, PlantClock(), params, seed)
    warm.true_state()
    warm.read()
    options = {"node_ids": config.node_ids, "eds": str(config.eds), "dbc": str(config.dbc),
               **node_options}
    spec = NodesSpec(profile.model_dump(mode="json"), config.channel, config.interface,
                     config.bitrate, params, seed, plant_timing, options)
    with NodesProcess(spec, on_exit=lambda text: bench.report_fault("nodes", text)) as nodes:
        # the plant starts at the first command's SYNC: the child is told just before it
        bench.on_first_command = lambda sync: nodes.tell("start_plant_at_sync", sync)
        try:
            if activate:
                bench.activate()
            yield bench, nodes
        finally:
            bench.close()
