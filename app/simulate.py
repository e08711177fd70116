"""Headless test runs: a profile against the emulated bench in virtual time, with its files.

``trackbench simulate PRESET_OR_FILE`` calls ``simulate``; ``trackbench reproduce`` and the
tests use ``run_headless`` directly. A run writes into its directory

- ``trace.csv`` and ``trace.parquet``: every recorded channel at the lower-layer rate (units in
  the Parquet schema's metadata and in the CSV header),
- ``speeds.png``, ``torques.png``, ``sync.png``: what a test engineer looks at first,
- ``metrics.json`` (with the ``verdict`` and ``measurements``), ``events.json``,
  ``profile.json`` (the exact profile that ran) and ``record.json`` (the run record),
- ``report.html`` and ``report.pdf``: the test report (app.report).
"""

from __future__ import annotations

import getpass
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from tqdm import tqdm

from app import run_record
from app.chamber_run import chamber_for_run
from app.report import RunReport, run_html, run_pdf
from core.bench_interface import VirtualClock
from core.loop import (
    CHANNEL_UNITS,
    TRACE_COLUMNS,
    LoopEvent,
    LoopResult,
    TraceArrays,
    rows_to_trace,
    run_loop,
)
from core.metrics import json_safe, run_metrics, table1_rows
from core.profiles import TestProfile, load_profile, preset, preset_names
from drivers.profile_bench import emulated_bench_for


@dataclass
class HeadlessRun:
    profile: TestProfile  # as run (cross-coupling switch applied)
    result: LoopResult
    metrics: dict[str, Any]
    record: dict[str, Any] = field(default_factory=dict)

    @property
    def trace(self) -> TraceArrays:
        assert self.result.trace is not None
        return self.result.trace


def resolve_profile(name_or_file: str) -> TestProfile:
    """A preset by name, or a profile file (JSON or YAML)."""
    if name_or_file in preset_names():
        return preset(name_or_file)
    path = Path(name_or_file)
    if not path.exists():
        raise ValueError(
            f"profile: {name_or_file!r} is neither a preset ({', '.join(preset_names())}) "
            "nor an existing file"
        )
    return load_profile(path)


def run_headless(
    profile: TestProfile,
    *,
    cross_coupling: bool | None = None,
    progress: Callable[[float], None] | None = None,
) -> HeadlessRun:
    """Run ``profile`` on a fresh emulated bench in virtual time; metrics include wall time."""
    if cross_coupling is not None:
        profile = profile.replace(control=profile.control.replace(cross_coupling=cross_coupling))
    clock = VirtualClock()
    bench = emulated_bench_for(profile, clock)
    started_at = datetime.now(UTC)
    started = time.perf_counter()
    result = _run_with_chamber(profile, bench, clock, progress)
    wall = time.perf_counter() - started
    metrics = run_metrics(result.trace, profile, result.status)
    metrics["wall_time_s"] = wall
    metrics["realtime_factor"] = metrics["simulated_time_s"] / wall if wall > 0 else None
    record = run_record.build(
        bench={"name": "headless", "kind": "emulated", "config": {}},
        profile_spec=profile.to_dict(), profile_version=None, operator=_operator(),
        realtime=False, queued_at=started_at, started_at=started_at,
        finished_at=datetime.now(UTC))
    return HeadlessRun(profile, result, metrics, record)


def _run_with_chamber(profile: TestProfile, bench: Any, clock: VirtualClock,
                      progress: Callable[[float], None] | None) -> LoopResult:
    """The loop, after conditioning an emulated chamber in virtual time if the profile has an
    ``environment`` (app/chamber_run.py)."""
    events: list[LoopEvent] = []

    def emit(kind: str, message: str) -> None:
        events.append(LoopEvent(0.0, kind, message))

    with chamber_for_run(None, profile, False, None, emit) as chamber:
        if chamber.ended is not None:
            return LoopResult(chamber.ended[0], 0.0, events, rows_to_trace([]))
        chamber.start()
        result = run_loop(profile, bench, clock, progress=progress,
                          stop_request=chamber.stop_request, environment=chamber.environment)
    result.events[:0] = events
    return result


def _operator() -> str | None:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return None


def report(run: HeadlessRun) -> RunReport:
    """The test report of a headless run."""
    ccc = "with" if run.profile.control.cross_coupling else "without"
    return RunReport(
        title=f"{run.profile.name}, {ccc} cross-coupling (headless, emulated bench)",
        verdict=run.metrics["verdict"], state=run.result.status,
        measurements=run.metrics["measurements"],
        table1=table1_rows(run.trace, run.profile.stable_window), trace=run.trace,
        events=[{"time": f"{e.time:.3f} s", "kind": e.kind, "message": e.message}
                for e in run.result.events],
        record=run.record, stable_phase=run.profile.stable_window)


def simulate(
    name_or_file: str,
    out_dir: Path | None = None,
    *,
    cross_coupling: bool | None = None,
    show_progress: bool = True,
) -> tuple[HeadlessRun, list[Path]]:
    """Run a preset or a profile file headless and write its files (``out/<name>`` by default)."""
    profile = resolve_profile(name_or_file)
    out_dir = out_dir if out_dir is not None else Path("out") / profile.name
    with tqdm(total=profile.duration, unit="s", disable=not show_progress, leave=False,
              desc=profile.name, bar_format="{l_bar}{bar}| {n:.1f}/{total:.0f} s") as bar:
        def progress(t: float) -> None:
            if t - bar.n >= 0.5:
                bar.update(t - bar.n)

        run = run_headless(profile, cross_coupling=cross_coupling, progress=progress)
    return run, write_run(run, out_dir)


def write_run(run: HeadlessRun, out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [write_csv(run.trace, out_dir / "trace.csv"),
             write_parquet(run.trace, out_dir / "trace.parquet")]
    paths += write_plots(run, out_dir)
    for name, content in (
        ("metrics.json", run.metrics),
        ("events.json", [asdict(e) for e in run.result.events]),
        ("profile.json", run.profile.to_dict()),
        ("record.json", run.record),
    ):
        path = out_dir / name
        path.write_text(json.dumps(json_safe(content), indent=2) + "\n")
        paths.append(path)
    test_report = report(run)
    paths.append(out_dir / "report.html")
    paths[-1].write_text(run_html(test_report), encoding="utf-8")
    paths.append(out_dir / "report.pdf")
    paths[-1].write_bytes(run_pdf(test_report))
    return paths


def write_csv(trace: TraceArrays, path: Path) -> Path:
    """All channels, header ``name [unit]``; full float precision."""
    header = ",".join(f"{name} [{CHANNEL_UNITS[name]}]" for name in TRACE_COLUMNS)
    table = np.column_stack([trace[name] for name in TRACE_COLUMNS])
    np.savetxt(path, table, delimiter=",", header=header, comments="", fmt="%.9g")
    return path


def write_parquet(trace: TraceArrays, path: Path) -> Path:
    """All channels as float64 columns; each field's metadata holds its unit."""
    fields = [pa.field(name, pa.float64(), metadata={"unit": CHANNEL_UNITS[name]})
              for name in TRACE_COLUMNS]
    table = pa.table([pa.array(trace[name]) for name in TRACE_COLUMNS],
                     schema=pa.schema(fields))
    pq.write_table(table, path)
    return path


def read_parquet(path: Path) -> TraceArrays:
    table = pq.read_table(path)
    return {name: table.column(name).to_numpy() for name in table.column_names}


def write_plots(run: HeadlessRun, out_dir: Path) -> list[Path]:
    trace, t = run.trace, run.trace["time"]
    panels = {
        "speeds.png": ("sprocket speed (rad/s)", [
            ("target_speed_l", "left target ω*"), ("speed_l", "left measured"),
            ("target_speed_r", "right target ω*"), ("speed_r", "right measured")]),
        "torques.png": ("torque (N·m)", [
            ("road_load_l", "left road load T_l"), ("torque_l", "left drive torque T_e"),
            ("road_load_r", "right road load T_l"), ("torque_r", "right drive torque T_e"),
            ("command_l", "left load-motor command"), ("command_r", "right load-motor command")]),
        "sync.png": ("rad/s", [("sync_error", "sync error"), ("correction", "CCC correction")]),
    }
    paths = []
    for name, (ylabel, curves) in panels.items():
        figure = Figure(figsize=(9, 4.5), layout="constrained")
        axes = figure.add_subplot()
        for channel, label in curves:
            axes.plot(t, trace[channel], label=label, linewidth=0.8)
        axes.set_xlabel("time (s)")
        axes.set_ylabel(ylabel)
        axes.grid(True, alpha=0.3)
        axes.legend(fontsize=8)
        ccc = "with" if run.profile.control.cross_coupling else "without"
        axes.set_title(f"{run.profile.name}, {ccc} cross-coupling")
        path = out_dir / name
        FigureCanvasAgg(figure).print_png(str(path))
        paths.append(path)
    return paths
