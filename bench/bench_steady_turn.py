"""Benchmark of core.road_load.solve_steady_turn: speed, and agreement with the adaptive reference.

For each operating point: the median time of a cold solve, of a warm-started solve (from the
solution half a degree of heading earlier, as consecutive 100 Hz states see it) and of the
reference (bench.reference_model: adaptive dblquad + fsolve), and the largest relative
difference in sprocket torque. Then a 60 s drive at 100 Hz, each state warm-started from the
one before, as the upper layer of the control loop will call it.

Run from the repository root: ``.venv/bin/python -m bench.bench_steady_turn`` (or
``.venv/bin/python bench/bench_steady_turn.py``). Always exits 0 (a report) unless ``--check``
is given, then 1 when a target is missed.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

if __package__ in (None, ""):  # run as a file: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.reference_model import reference_solve  # noqa: E402
from core.params import PAPER_SOIL, PAPER_VEHICLE  # noqa: E402
from core.road_load import SteadyTurn, solve_steady_turn  # noqa: E402

WARM_TARGET = 60e-6  # s, median warm-started solve: the whole upper step has 60 µs
AGREEMENT_TARGET = 0.005  # largest relative sprocket-torque difference to the reference
NEIGHBOUR = math.radians(0.5)  # heading change between consecutive states of the warm start
LOOP_RATE = 100.0  # Hz, the sweep's sampling
DEG = math.radians(1.0)


@dataclass(frozen=True)
class OperatingPoint:
    slope: float  # rad
    heading: float  # rad
    speed: float  # m/s
    curvature: float  # 1/m, + = left

    def state(self, heading_change: float = 0.0) -> dict[str, float]:
        return dict(
            slope=self.slope,
            heading=self.heading + heading_change,
            speed=self.speed,
            curvature=self.curvature,
        )

    def label(self) -> str:
        radius = "straight" if self.curvature == 0 else f"{1 / self.curvature:+.0f} m"
        return (
            f"{math.degrees(self.slope):4.0f}° {math.degrees(self.heading):5.0f}° "
            f"{self.speed:4.1f} {radius:>9}"
        )


def _point(slope_deg: float, heading_deg: float, speed: float, radius: float) -> OperatingPoint:
    """radius in m, signed (+ = left turn), math.inf for straight driving."""
    curvature = 0.0 if math.isinf(radius) else 1.0 / radius
    return OperatingPoint(slope_deg * DEG, heading_deg * DEG, speed, curvature)


# The paper's ranges (§3): slope 0–15°, heading 0–180°, speed 1–8 m/s, radius 20 m to straight.
# Large radii on a side slope are left out: core finds no steady state there (the turning
# centre runs off the contact patch).
OPERATING_POINTS = (
    _point(0, 0, 1.0, math.inf),
    _point(0, 0, 8.0, math.inf),
    _point(15, 0, 3.0, math.inf),  # climbing
    _point(15, 180, 5.0, math.inf),  # descending
    _point(10, 90, 3.0, math.inf),  # across the slope, crabbing
    _point(0, 0, 8.0, 200.0),
    _point(0, 0, 3.0, 20.0),
    _point(0, 0, 8.0, -20.0),
    _point(10, 10, 3.0, 30.0),  # paper §3.1
    _point(10, 10, 8.0, 50.0),  # paper §3.2
    _point(10, 90, 5.0, 50.0),  # circular ramp (paper Fig. 12)
    _point(15, 45, 3.0, -20.0),
    _point(5, 135, 8.0, 20.0),
    _point(15, 180, 1.0, 50.0),
    _point(5, 60, 3.0, 200.0),
)


@dataclass(frozen=True)
class PointResult:
    point: OperatingPoint
    converged: bool
    cold: float  # s, median
    warm: float  # s, median
    reference: float  # s, median; nan when not run
    torque: tuple[float, float]  # core's sprocket torques, N·m
    torque_difference: float  # relative, see torque_difference()
    unknowns_difference: float  # largest |z_core − z_ref|
    warm_cold_difference: float  # largest |z_warm − z_cold|: both must find the same root


def median_time(call: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``call`` in seconds."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter_ns()
        call()
        times.append(time.perf_counter_ns() - start)
    return statistics.median(times) * 1e-9


def torque_difference(core: tuple[float, float], reference: tuple[float, float]) -> float:
    """max_i |T_core,i − T_ref,i| / max(|T_ref,left|, |T_ref,right|).

    Relative to the larger of the two reference torques, so that a near-zero inner-track
    torque in a turn does not turn a few N·m into a large ratio.
    """
    scale = max(abs(reference[0]), abs(reference[1]))
    return max(abs(c - r) for c, r in zip(core, reference, strict=True)) / scale


def solve(state: dict[str, float], initial: SteadyTurn | None = None) -> SteadyTurn:
    return solve_steady_turn(PAPER_VEHICLE, PAPER_SOIL, initial=initial, **state)


def bench_point(
    point: OperatingPoint, cold_repeats: int, warm_repeats: int, reference_repeats: int
) -> PointResult:
    state = point.state()
    cold = solve(state)
    neighbour = solve(point.state(-NEIGHBOUR))
    warm = solve(state, neighbour)
    cold_time = median_time(lambda: solve(state), cold_repeats)
    warm_time = median_time(lambda: solve(state, neighbour), warm_repeats)
    torque = (cold.sprocket_torque.left, cold.sprocket_torque.right)
    warm_cold = max(abs(a - b) for a, b in zip(warm.unknowns, cold.unknowns, strict=True))
    reference_time = difference = unknowns_difference = math.nan
    if cold.converged and reference_repeats > 0:
        answers = []
        reference_time = median_time(
            lambda: answers.append(
                reference_solve(PAPER_VEHICLE, PAPER_SOIL, initial=cold.unknowns, **state)
            ),
            reference_repeats,
        )
        unknowns, left, right = answers[-1]
        difference = torque_difference(torque, (left, right))
        unknowns_difference = max(abs(a - b) for a, b in zip(cold.unknowns, unknowns, strict=True))
    return PointResult(
        point,
        cold.converged,
        cold_time,
        warm_time,
        reference_time,
        torque,
        difference,
        unknowns_difference,
        warm_cold,
    )


def sweep_states(duration: float, rate: float = LOOP_RATE) -> list[dict[str, float]]:
    """A drive sampled at ``rate``: left circles over a hill, slowing down on the way up.

    Speed 8 → 1 → 8 m/s while the slope goes 0 → 15° → 0, curvature held to 2 m/s² of
    lateral acceleration (radius 20 m at low speed, 32 m at 8 m/s); the heading turns with
    the yaw rate, so every state is a small step from the one before. (Driving fast on the
    steep part would meet headings where core finds no steady state; this phasing avoids them.)
    """
    states, heading = [], 0.0
    for k in range(round(duration * rate)):
        phase = k / (duration * rate)
        speed = 4.5 + 3.5 * math.cos(2 * math.pi * phase)
        curvature = min(1 / 20, 2.0 / speed**2)
        slope = 15 * DEG * math.sin(math.pi * phase) ** 2
        states.append(dict(slope=slope, heading=heading, speed=speed, curvature=curvature))
        heading = math.remainder(heading + curvature * speed / rate, 2 * math.pi)
    return states


@dataclass(frozen=True)
class SweepResult:
    times: list[float]  # s, per solve
    failures: int  # states without a converged steady turn


def bench_sweep(states: list[dict[str, float]]) -> SweepResult:
    times, failures, previous = [], 0, None
    for state in states:
        start = time.perf_counter_ns()
        result = solve(state, previous)
        times.append((time.perf_counter_ns() - start) * 1e-9)
        if result.converged:
            previous = result
        else:
            failures += 1
    return SweepResult(times, failures)


def percentile(values: list[float], fraction: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(fraction * len(ordered)))]


def print_header() -> None:
    print(
        f"{'slope':>5} {'head':>6} {'v m/s':>5} {'radius':>9}  {'cold µs':>8} {'warm µs':>8} "
        f"{'ref ms':>8}  {'T_L kN·m':>9} {'T_R kN·m':>9} {'ΔT %':>9} {'Δz':>8} {'warm−cold':>9}"
    )


def print_row(r: PointResult) -> None:
    flag = "" if r.converged else "  (no steady state: not compared)"
    print(
        f"{r.point.label()}  {r.cold * 1e6:8.0f} {r.warm * 1e6:8.0f} "
        f"{r.reference * 1e3:8.0f}  {r.torque[0] / 1e3:9.3f} {r.torque[1] / 1e3:9.3f} "
        f"{r.torque_difference * 100:9.2e} {r.unknowns_difference:8.1e} "
        f"{r.warm_cold_difference:9.1e}{flag}",
        flush=True,
    )


def summarize(results: list[PointResult], sweep: SweepResult) -> bool:
    """Print the summary; True when every target is met."""
    compared = [r for r in results if not math.isnan(r.torque_difference)]
    cold = statistics.median(r.cold for r in results)
    warm = statistics.median(r.warm for r in results)
    sweep_median = statistics.median(sweep.times)
    print()
    print(f"median cold solve             {cold * 1e6:9.0f} µs")
    print(f"median warm solve (neighbour) {warm * 1e6:9.0f} µs")
    print(
        f"median warm solve (sweep)     {sweep_median * 1e6:9.0f} µs   "
        f"(p99 {percentile(sweep.times, 0.99) * 1e6:.0f} µs, max {max(sweep.times) * 1e6:.0f} µs, "
        f"{len(sweep.times)} states, {sweep.failures} without a steady state)"
    )
    fast_enough = max(warm, sweep_median) <= WARM_TARGET
    checks = {f"warm median ≤ {WARM_TARGET * 1e6:.0f} µs (neighbour and sweep)": fast_enough}
    if compared:
        reference = statistics.median(r.reference for r in compared)
        worst = max(r.torque_difference for r in compared)
        print(f"median reference solve        {reference * 1e3:9.1f} ms")
        print(f"ratio reference / warm        {reference / warm:9.0f}")
        print(
            f"max relative torque diff      {worst * 100:9.2e} %   "
            f"({len(compared)} points; relative to the larger side's reference torque)"
        )
        checks[f"torque agreement ≤ {AGREEMENT_TARGET * 100:.1f} %"] = worst <= AGREEMENT_TARGET
    else:
        print("reference not run: torque agreement not checked")
    for target, met in checks.items():
        print(f"{'PASS' if met else 'FAIL'}: {target}")
    return all(checks.values())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 when a target is missed")
    parser.add_argument("--cold-repeats", type=int, default=20, metavar="N")
    parser.add_argument("--warm-repeats", type=int, default=200, metavar="N")
    parser.add_argument(
        "--reference-repeats", type=int, default=1, metavar="N", help="0 skips the reference"
    )
    parser.add_argument("--sweep-duration", type=float, default=60.0, metavar="S")
    args = parser.parse_args(argv)
    for name in ("cold_repeats", "warm_repeats"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')}: must be >= 1")
    if args.reference_repeats < 0 or args.sweep_duration * LOOP_RATE < 1:
        parser.error("--reference-repeats must be >= 0 and --sweep-duration >= 0.01 s")

    solve(OPERATING_POINTS[0].state())  # numba compiles (or loads its cache): not timed
    print(
        f"solve_steady_turn, PAPER_VEHICLE on PAPER_SOIL: medians of {args.cold_repeats} cold, "
        f"{args.warm_repeats} warm, {args.reference_repeats} reference solves per point"
    )
    print_header()
    results = []
    for point in OPERATING_POINTS:
        results.append(
            bench_point(point, args.cold_repeats, args.warm_repeats, args.reference_repeats)
        )
        print_row(results[-1])
    sweep = bench_sweep(sweep_states(args.sweep_duration))
    passed = summarize(results, sweep)
    return 0 if passed or not args.check else 1


if __name__ == "__main__":
    sys.exit(main())
