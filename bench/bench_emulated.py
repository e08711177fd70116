"""Benchmark: the per-period cost of the emulated bench and of the lower layer.

Run from the repository root: ``.venv/bin/python -m bench.bench_emulated``. A closed 1 kHz loop
is recorded once; then its commands are replayed into a fresh bench (clock step, read, write:
what core/loop.py asks of the bench every period) and its samples into a fresh lower layer
(``LowerLayer.cycle``: what the loop asks of it when no delay sits on a reference path). Each is
timed ``--repeats`` times, interleaved, after one warm-up (numba's compile or cache load stays
out), and the median and minimum µs per period are reported. The bare loop (clock step only) is
reported too and subtracted from the bench's figure. Targets: bench <= 5 µs, lower layer <= 2 µs
per period.

The loop recorded is, by default, the emulated bench with a simple stand-in driver against a
lower layer tracking a steady left turn, with a torque pulse: the emulator's own cost. With
``--preset NAME`` it is the first ``--periods`` of that profile's run (core/loop.py against
drivers/profile_bench.py): the bench's figure then includes the profile's driver model.

Times are CPU time of this thread (``time.thread_time``): on a shared machine wall time swings
by a factor of two with the neighbours' load, CPU time much less.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

from core.bench_interface import BenchSample, VirtualClock
from core.control import LowerLayer, LowerLayerConfig
from core.pair import Pair
from core.profiles import TorquePulse
from drivers.emulated import EmulatedBench

DT = 0.001  # s, the loop period
TURN = Pair(17.0, 17.6)  # rad/s, the default scenario's steady left turn
TARGET_BENCH_US = 5.0
TARGET_LOWER_US = 2.0


@dataclass
class Recording:
    """What a loop exchanged with the bench and the lower layer, period by period."""

    new_bench: Callable[[VirtualClock], object]
    lower_config: LowerLayerConfig
    targets: list[Pair]
    samples: list[BenchSample]
    commands: list[Pair]


def _turn_bench(clock: VirtualClock) -> EmulatedBench:
    speed = 0.286 * sum(TURN) / 2
    return EmulatedBench(
        clock,
        driver_input=lambda t, v: (speed, 0.1, TURN.right - TURN.left),
        feedforward=Pair(4_000.0, 6_000.0),
        disturbances=[TorquePulse(side="left", amplitude=2_000.0, start=5.0, duration=0.5)],
        initial_speed=TURN,
    )


def record_turn(periods: int) -> Recording:
    """The default scenario: ``periods`` periods of a steady turn."""
    clock = VirtualClock()
    bench, lower = _turn_bench(clock), LowerLayer()
    samples, commands = [], []
    for k in range(periods):
        clock.wait_until(k * DT)
        sample = bench.read()
        reference = lower.speed_references(TURN, sample.sprocket_speed)
        command = lower.torque_commands(reference, sample.sprocket_speed, sample.sprocket_torque)
        bench.write(command)
        samples.append(sample)
        commands.append(command)
    return Recording(_turn_bench, lower.config, [TURN] * periods, samples, commands)


def record_preset(name: str, periods: int) -> Recording:
    """The first ``periods`` periods of the profile's run through core/loop.py."""
    from core.loop import lower_layer_config, run_loop
    from core.profiles import preset
    from drivers.profile_bench import emulated_bench_for

    profile = preset(name)
    clock = VirtualClock()
    trace = run_loop(profile, emulated_bench_for(profile, clock), clock).trace
    assert trace is not None
    n = min(periods, len(trace["time"]))

    def pairs(left: str, right: str) -> list[Pair]:
        lefts, rights = trace[left][:n].tolist(), trace[right][:n].tolist()
        return [Pair(a, b) for a, b in zip(lefts, rights, strict=True)]

    speeds, torques = pairs("speed_l", "speed_r"), pairs("torque_l", "torque_r")
    times, angles = trace["time"][:n].tolist(), trace["steering_angle"][:n].tolist()
    samples = [
        BenchSample(t, speed, torque, angle)
        for t, speed, torque, angle in zip(times, speeds, torques, angles, strict=True)
    ]
    return Recording(
        lambda c: emulated_bench_for(profile, c),
        lower_layer_config(profile),
        pairs("target_speed_l", "target_speed_r"),
        samples,
        pairs("command_l", "command_r"),
    )


def time_bare(rec: Recording) -> float:
    clock = VirtualClock()
    wait = clock.wait_until
    started = time.thread_time()
    for k in range(len(rec.commands)):
        wait(k * DT)
    return (time.thread_time() - started) / len(rec.commands) * 1e6


def time_bench(rec: Recording) -> float:
    clock = VirtualClock()
    bench = rec.new_bench(clock)
    wait, read, write = clock.wait_until, bench.read, bench.write
    started = time.thread_time()
    for k, command in enumerate(rec.commands):
        wait(k * DT)
        read()
        write(command)
    return (time.thread_time() - started) / len(rec.commands) * 1e6


def time_lower(rec: Recording) -> float:
    cycle = LowerLayer(rec.lower_config).cycle
    started = time.thread_time()
    for target, sample in zip(rec.targets, rec.samples, strict=True):
        cycle(target, sample.sprocket_speed, sample.sprocket_torque)
    return (time.thread_time() - started) / len(rec.samples) * 1e6


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", help="replay this profile's run instead of the steady turn")
    parser.add_argument("--periods", type=int, default=5_000)
    parser.add_argument("--repeats", type=int, default=41)
    parser.add_argument("--check", action="store_true", help="exit 1 if a target is missed")
    args = parser.parse_args(argv)

    if args.preset:
        rec = record_preset(args.preset, args.periods)
    else:
        rec = record_turn(args.periods)
    time_bench(rec)  # warm-up: numba's compile or cache load, first-call costs
    runs: dict[str, list[float]] = {"bare": [], "bench": [], "lower": []}
    for _ in range(args.repeats):  # interleaved: a busy moment of the machine hits all three
        runs["bare"].append(time_bare(rec))
        runs["bench"].append(time_bench(rec))
        runs["lower"].append(time_lower(rec))
    bare = statistics.median(runs["bare"])
    bench = statistics.median(runs["bench"]) - bare
    lower = statistics.median(runs["lower"])
    scenario = args.preset or "steady turn"
    print(f"{scenario}: {len(rec.commands)} periods x {args.repeats} runs, "
          "µs of CPU per period (median / min)")  # fmt: skip
    print(f"bare loop (clock step):   {bare:6.2f} / {min(runs['bare']):6.2f}")
    print(f"bench read + write:       {bench:6.2f} / {min(runs['bench']) - bare:6.2f}"
          f"  (target <= {TARGET_BENCH_US:g}, bare loop subtracted)")  # fmt: skip
    print(f"lower layer:              {lower:6.2f} / {min(runs['lower']):6.2f}"
          f"  (target <= {TARGET_LOWER_US:g})")  # fmt: skip
    missed = bench > TARGET_BENCH_US or lower > TARGET_LOWER_US
    return 1 if args.check and missed else 0


if __name__ == "__main__":
    sys.exit(main())
