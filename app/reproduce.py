"""``trackbench reproduce``: the paper's closed-loop cases, ours beside the paper's numbers.

Runs the presets behind Figures 10A, 10B, 12 and 14 / Table 1 headless (with and without
cross-coupling where the paper compares the two), measures what the paper prints, and writes
``report.md`` with one PNG per case into the output directory. How each number is read off a
trace is said next to its table; why ours differ is said under it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from tqdm import tqdm

from app.simulate import HeadlessRun, run_headless
from core.bench_interface import VirtualClock
from core.control import LowerLayer
from core.loop import lower_layer_config
from core.metrics import relative_error_pct, step_response_times
from core.pair import Pair
from core.profiles import preset
from drivers.emulated import EmulatedBench
from drivers.profile_bench import emulator_params

KMH = 3.6  # km/h per m/s


def _window(run: HeadlessRun, start: float, end: float) -> np.ndarray:
    t = run.trace["time"]
    return (t >= start) & (t < end)


def _max_abs(run: HeadlessRun, channel: np.ndarray | str, start: float, end: float) -> float:
    values = run.trace[channel] if isinstance(channel, str) else channel
    return float(np.abs(values[_window(run, start, end)]).max())


def _tracking(run: HeadlessRun, side: str) -> np.ndarray:
    return run.trace[f"speed_{side}"] - run.trace[f"target_speed_{side}"]


def _mean_abs(run: HeadlessRun, channel: str, start: float, end: float) -> float:
    return float(np.abs(run.trace[channel][_window(run, start, end)]).mean())


# --- the cases -------------------------------------------------------------------------------


def figure_10a(runs: dict[bool, HeadlessRun]) -> list[tuple]:
    """Pulse on the left, 13.75-14.25 s: read over 13.75-15.25 s."""
    start, end = 13.75, 15.25
    return [
        ("sync deviation without CCC (rad/s)", "≈ 0.3",
         _max_abs(runs[False], "sync_error", start, end)),
        ("sync deviation with CCC (rad/s)", "0.04", _max_abs(runs[True], "sync_error", start, end)),
        ("speed fluctuation per side with CCC, left / right (rad/s)", "≈ 0.15",
         "{:.3f} / {:.3f}".format(*(_max_abs(runs[True], _tracking(runs[True], s), start, end)
                                    for s in ("l", "r")))),
    ]


def figure_10b(runs: dict[bool, HeadlessRun]) -> list[tuple]:
    """0.1 s delay on the left from 10 s, 1 m/s² from 10 to 16 s."""
    return [
        ("max sync deviation without CCC (rad/s)", "1.20",
         _max_abs(runs[False], "sync_error", 10.0, 20.0)),
        ("max sync deviation with CCC (rad/s)", "0.24",
         _max_abs(runs[True], "sync_error", 10.0, 20.0)),
        ("lasting deviation without CCC, mean over 14-16 s (rad/s)", "0.38",
         _mean_abs(runs[False], "sync_error", 14.0, 16.0)),
        ("lasting deviation with CCC, mean over 14-16 s (rad/s)", "→ 0",
         _mean_abs(runs[True], "sync_error", 14.0, 16.0)),
    ]


def figure_12(runs: dict[bool, HeadlessRun]) -> list[tuple]:
    """2000 N·m pulse on the inner (left) side at 30 s for 0.5 s: read over 30-32 s."""
    start, end = 30.0, 32.0
    return [
        ("inner speed fluctuation without CCC (rad/s)", "0.64",
         _max_abs(runs[False], _tracking(runs[False], "l"), start, end)),
        ("inner speed fluctuation with CCC (rad/s)", "0.28",
         _max_abs(runs[True], _tracking(runs[True], "l"), start, end)),
        ("sync deviation with CCC (rad/s)", "0.13", _max_abs(runs[True], "sync_error", start, end)),
        ("sync deviation without CCC (rad/s)", "—",
         _max_abs(runs[False], "sync_error", start, end)),
    ]


TABLE_1 = {  # paper: theoretical, measured, error %
    ("left", "speed"): (18.03, 17.77, 1.48),
    ("right", "speed"): (19.63, 19.52, 0.54),
    ("left", "torque"): (9.22, 9.43, 2.25),
    ("right", "torque"): (13.17, 13.29, 0.87),
}


def table_1(run: HeadlessRun) -> list[tuple]:
    """Stable phase: sprocket speeds as r·ω in km/h, torques in kN·m, errors as in Table 1."""
    inside = _window(run, *run.profile.stable_window)
    r = run.profile.vehicle.sprocket_radius
    rows = []
    for side, suffix in (("left", "_l"), ("right", "_r")):
        for quantity, theory, measured, scale in (
            ("speed", "target_speed", "speed", r * KMH),
            ("torque", "road_load", "torque", 1e-3),
        ):
            x_theory = run.trace[theory + suffix][inside]
            x_measured = run.trace[measured + suffix][inside]
            paper = TABLE_1[(side, quantity)]
            rows.append((
                f"{side} {quantity}",
                *paper,
                float(np.mean(x_theory)) * scale,
                float(np.mean(x_measured)) * scale,
                relative_error_pct(x_measured, x_theory),
            ))  # fmt: skip
    return rows


def response_verification(
    profile_name: str = "load-steering-test", steps: int = 40, hold: float = 0.25, seed: int = 0
) -> np.ndarray:
    """Response times (ms) of the bench's speed loop, verified as the paper does before Figure
    14: the emulated bench at the test's cruise speed, each side's speed reference stepped by
    ±0.5 or ±1 rad/s every ``hold`` s, while the vehicle's drive torque fluctuates (5 ± 3 kN·m
    at 1.3 Hz). A response time is the time to cover 63.2 % of a step (a first-order time
    constant); the loop and gains are the profile's."""
    profile = preset(profile_name)
    base = profile.segments[-1].speed / profile.vehicle.sprocket_radius
    clock = VirtualClock()
    bench = EmulatedBench(
        clock, emulator_params(profile),
        feedforward=lambda t: 5_000.0 + 3_000.0 * math.sin(2 * math.pi * 1.3 * t),
        initial_speed=base, seed=seed,
    )  # fmt: skip
    lower = LowerLayer(lower_layer_config(profile))
    dt = profile.control.lower_period
    pattern = [0.5, -0.5, 1.0, -1.0]
    n = round(steps * hold / dt)
    time, reference, measured = np.zeros(n), np.zeros((n, 2)), np.zeros((n, 2))
    for k in range(n):
        clock.wait_until(k * dt)
        sample = bench.read()
        offset = pattern[int(k * dt / hold) % len(pattern)]
        ref = Pair(base + offset, base - offset)
        bench.write(lower.torque_commands(ref, sample.sprocket_speed, sample.sprocket_torque))
        time[k], reference[k], measured[k] = k * dt, ref, sample.sprocket_speed
    times = [step_response_times(time, reference[:, i], measured[:, i]) for i in (0, 1)]
    return np.concatenate(times) * 1000


# --- running and writing ---------------------------------------------------------------------

CASES: dict[str, tuple[str, bool]] = {  # key -> (preset, compared with and without CCC)
    "fig10a": ("pulse-disturbance", True),
    "fig10b": ("delay-disturbance", True),
    "fig12": ("ramp-steering", True),
    "fig14": ("load-steering-test", False),
}


def run_cases(progress: Callable[[str], None] | None = None) -> dict[str, dict[bool, HeadlessRun]]:
    runs: dict[str, dict[bool, HeadlessRun]] = {}
    for key, (name, both) in CASES.items():
        runs[key] = {}
        for ccc in (False, True) if both else (True,):
            runs[key][ccc] = run_headless(preset(name), cross_coupling=ccc)
            if progress is not None:
                progress(f"{name} {'with' if ccc else 'without'} CCC")
    return runs


def _fmt(value: object) -> str:
    if isinstance(value, float):
        return "—" if math.isnan(value) else f"{value:.3f}"
    return str(value)


def _comparison_table(rows: list[tuple]) -> list[str]:
    lines = ["| quantity | paper | ours |", "|---|---|---|"]
    lines += [f"| {name} | {paper} | {_fmt(ours)} |" for name, paper, ours in rows]
    return lines


ZOOM = {"fig10a": (13.0, 16.5), "fig10b": (9.0, 20.0), "fig12": (29.5, 33.0), "fig14": (0.0, 40.0)}


def _plot_case(key: str, runs: dict[bool, HeadlessRun], out_dir: Path) -> Path:
    """Speeds over the whole run; tracking errors and sync error around the event."""
    figure = Figure(figsize=(10, 9), layout="constrained")
    speed_axes, error_axes, sync_axes = figure.subplots(3, 1)
    start, end = ZOOM[key]
    for ccc, run in sorted(runs.items()):
        label = "with CCC" if ccc else "without CCC"
        t = run.trace["time"]
        zoom = _window(run, start, end)
        for side, style, name in (("l", "-", "left"), ("r", "--", "right")):
            speed_axes.plot(t, run.trace[f"speed_{side}"], style, linewidth=0.8,
                            label=f"{name} measured, {label}")
            error_axes.plot(t[zoom], _tracking(run, side)[zoom], style, linewidth=0.8,
                            label=f"{name}, {label}")
        sync_axes.plot(t[zoom], run.trace["sync_error"][zoom], linewidth=0.8, label=label)
    any_run = next(iter(runs.values()))
    for side in ("l", "r"):
        speed_axes.plot(any_run.trace["time"], any_run.trace[f"target_speed_{side}"], ":",
                        color="black", linewidth=0.8)
    speed_axes.set_ylabel("sprocket speed (rad/s)\ndotted: target ω*")
    error_axes.set_ylabel("tracking error ω − ω* (rad/s)")
    sync_axes.set_ylabel("sync error (rad/s)")
    sync_axes.set_xlabel("time (s)")
    for axes in (speed_axes, error_axes, sync_axes):
        axes.grid(True, alpha=0.3)
        axes.legend(fontsize=7)
    speed_axes.set_title(f"{key}: {any_run.profile.name}")
    path = out_dir / f"{key}.png"
    FigureCanvasAgg(figure).print_png(str(path))
    return path


def write_report(out_dir: Path, progress: bool = True) -> list[Path]:
    """Run every case and write report.md and the PNGs into out_dir; returns the paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    total = sum(2 if both else 1 for _, both in CASES.values())
    with tqdm(total=total, disable=not progress, leave=False, desc="reproduce") as bar:
        runs = run_cases(lambda name: (bar.set_postfix_str(name), bar.update()))
    paths = [_plot_case(key, case_runs, out_dir) for key, case_runs in runs.items()]
    report = out_dir / "report.md"
    report.write_text("\n".join(report_lines(runs, response_verification())) + "\n")
    return [report, *paths]


def report_lines(runs: dict[str, dict[bool, HeadlessRun]], steps_ms: np.ndarray) -> list[str]:
    fig14 = runs["fig14"][True]
    response = fig14.metrics["response_time_ms"]
    window = fig14.profile.stable_window
    a, b = runs["fig10a"], runs["fig10b"]
    ratio_a = _max_abs(a[False], "sync_error", 13.75, 15.25) / _max_abs(
        a[True], "sync_error", 13.75, 15.25)
    ratio_b = _max_abs(b[False], "sync_error", 10.0, 20.0) / _max_abs(
        b[True], "sync_error", 10.0, 20.0)
    return [
        "# Closed-loop reproduction: Figures 10A, 10B, 12, 14 and Table 1",
        "",
        "Made by `trackbench reproduce --out DIR`: every number below is measured on a trace of",
        "the two-layer loop against the emulated bench in virtual time (1 kHz lower, 100 Hz upper",
        "layer), from the presets of the same names (`docs/test-runs.md`). CCC: cross-coupling",
        "compensation (Eq. 51). No gain or parameter was tuned to meet the paper's digits; the",
        "controller gains are argued in `core/control.py` from the bench's dynamics.",
        "",
        "## Figure 10A: 500 N·m pulse on the left (straight, 5 m/s)",
        "",
        *_comparison_table(figure_10a(runs["fig10a"])),
        "",
        f"Read over 13.75-15.25 s. Cross-coupling shrinks the sides' relative deviation "
        f"{ratio_a:.1f}×",
        "(paper: 7.5×). The size of both numbers depends on",
        "the bench (its inertia, the load motor's lag) and the tracker's gains, none of which the",
        "paper gives: our tracker answers with a 25 ms time constant and its disturbance observer",
        "is slow (1 Hz) so that the coupling, not each side alone, handles a one-sided pulse.",
        "",
        "![Figure 10A](fig10a.png)",
        "",
        "## Figure 10B: 0.1 s delay on the left from 10 s (1 m/s² from 10 to 16 s)",
        "",
        *_comparison_table(figure_10b(runs["fig10b"])),
        "",
        "The lasting deviation is the physics of the case: a side that tracks 0.1 s late on a",
        "1 m/s² ramp lags a·τ/r = 0.35 rad/s, and the paper reads 0.38. Cross-coupling drives it",
        f"to zero in both; the peak shrinks {ratio_b:.1f}× (paper: 5×). The paper's peak "
        "(1.20 rad/s) comes from its \"change of driving",
        "torque\", whose abruptness it does not give; our driver ramps its torque through a PI,",
        "so our peak is close to the lasting value.",
        "",
        "![Figure 10B](fig10b.png)",
        "",
        "## Figure 12: circular ramp, 2000 N·m pulse on the inner side at 30 s",
        "",
        *_comparison_table(figure_12(runs["fig12"])),
        "",
        "Read over 30-32 s. Cross-coupling lets the outer side move with the inner one, so the",
        "inner fluctuation and the deviation both shrink, as in the paper; ours are larger",
        "because a 2000 N·m pulse on our 50 kg·m² shaft is a harder push than on the paper's",
        "bench (its inertia is not given) and our slow observer leaves more of it to the",
        "coupling.",
        "",
        "![Figure 12](fig12.png)",
        "",
        f"## Table 1: load steering test, stable phase {window[0]:g}-{window[1]:g} s",
        "",
        "| | paper theoretical | paper measured | paper error % | ours theoretical "
        "| ours measured | ours error % |",
        "|---|---|---|---|---|---|---|",
        *("| " + " | ".join(_fmt(v) for v in row) + " |" for row in table_1(fig14)),
        "",
        "Speeds are r·ω in km/h, torques in kN·m; error = |mean measured − mean theoretical| /",
        "mean theoretical. Both stay under 2.5 %, as the paper claims. Ours are far smaller: the",
        "emulated sensors have noise but no bias, and noise averages out over 20 s; the paper",
        "puts its own errors down to the left sensors' sampling errors (a profile can add a",
        "`sensor-bias` to see that). The theoretical torques differ in kind: on the §3 clayey",
        "soil the model's compaction resistance is tiny (k_φ = 692.5 kN/m^(n+2) gives ~2 cm",
        "sinkage), so on a 50 m turn the steering moment dominates and the inner (left) track",
        "brakes while the outer drives. The paper's 9.2 / 13.2 kN·m, both driving, need a",
        "rolling resistance of about 0.29 of the weight: its test ground (not given) was not",
        "that soil.",
        "",
        "## Response time (Figure 14C)",
        "",
        "| | paper | ours: step verification | ours: lag during the test |",
        "|---|---|---|---|",
        f"| mean (ms) | 25.4 | {_fmt(float(np.nanmean(steps_ms)))} | {_fmt(response['mean'])} |",
        f"| max (ms) | 68 | {_fmt(float(np.nanmax(steps_ms)))} | {_fmt(response['max'])} |",
        "",
        f"Step verification: {steps_ms.size} steps of the speed reference (±0.5 and ±1 rad/s",
        "around the test's cruise speed, both sides) while the vehicle's drive torque fluctuates",
        "(5 ± 3 kN·m at 1.3 Hz); a response time is the time to 63.2 % of the step. It sits just",
        "above the tracker's 25 ms reach time (the load motor's 3 ms lag and 1 ms transport delay",
        "add to it); the paper's mean is 25.4 ms. Our maximum stays low because the emulated",
        "bench is linear: the paper's 68 ms come from \"periods of significant torque",
        "fluctuations\" on a real drive line. Lag during the test: the lag τ that best fits",
        f"ω(t) ≈ ω*(t − τ) over {response['windows']} half-second windows of the load steering",
        "test (`core/metrics.py`); it is small because on long ramps the tracker's integrator",
        "takes the lag out. The paper does not say how it measured its response time.",
        "",
        "![Figure 14](fig14.png)",
    ]
