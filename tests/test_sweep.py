"""`trackbench sweep`: a campaign spec's simulations on a local Dask cluster, one Parquet row per
point; invalid points listed before anything runs; a point that raises is an error row."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest
import yaml

from app.report import _number, campaign_rows
from app.storage.engine import REPO_ROOT
from app.sweep import plan_sweep, run_sweep, simulate_point, sweep_report
from tests.helpers import eventually

pytestmark = pytest.mark.integration

VERDICTS = ("pass", "fail", "not judged")

# Two seconds of virtual time: a point takes well under a second once compiled.
SHORT = {"name": "short", "duration": 2.0, "segments": [{"start": 0.0, "end": 2.0, "speed": 2.0}],
         "stable_phase": {"start": 1.0, "end": 2.0}}
GRID = {"control.cross_coupling": [True, False], "segments.0.speed": [1.0, 3.0]}


def spec_file(tmp_path: Path, **spec: Any) -> Path:
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump({"name": "sweep test", "profile": SHORT, **spec}))
    return path


def test_a_four_point_sweep_on_two_workers(tmp_path: Path, run_cli: Any) -> None:
    spec = spec_file(tmp_path, sweep=GRID)
    result = run_cli("sweep", str(spec), "--workers", "2", "--out", str(tmp_path / "out"),
                     "--no-progress")
    assert result.code == 0, result.err
    table = pq.read_table(tmp_path / "out" / "results.parquet").to_pylist()
    assert [row["point"] for row in table] == [0, 1, 2, 3]
    assert [(r["control.cross_coupling"], r["segments.0.speed"]) for r in table] == [
        (True, 1.0), (True, 3.0), (False, 1.0), (False, 3.0)]  # the last path varies fastest
    # The metrics are simulate --json's, flattened; here the same as one run in this process.
    alone = simulate_point(plan_sweep(yaml.safe_load(spec.read_text()))[3].profile)
    row = table[3]
    assert row["sync_deviation_max"] == alone["sync_deviation_max"]
    assert row["speed_error_pct.left"] == alone["speed_error_pct"]["left"]
    assert json.loads(row["failures"]) == alone["failures"]
    for row in table:
        assert row["error"] is None and row["verdict"] in VERDICTS
        assert row["passed"] == (row["verdict"] == "pass")
        assert row["wall_time_s"] > 0 and row["simulated_time_s"] == pytest.approx(2.0, abs=0.01)


def test_every_invalid_point_is_listed_and_nothing_runs(tmp_path: Path, run_cli: Any) -> None:
    sweep = {"vehicle.mass": [30000.0, 0.0], "control.lower_rate_hz": [1000.0, -5.0]}
    spec = spec_file(tmp_path, sweep=sweep)
    result = run_cli("sweep", str(spec), "--workers", "1", "--out", str(tmp_path / "out"))
    assert result.code == 2
    assert "3 invalid point(s) of 4, nothing ran" in result.err
    for index in (1, 2, 3):
        assert f"point {index} (" in result.err
    assert "point 0 (" not in result.err
    assert "vehicle.mass: Input should be greater than or equal to 100" in result.err
    assert not (tmp_path / "out").exists()
    missing = run_cli("sweep", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "out"))
    assert missing.code == 2 and "nope.yaml: no such file" in missing.err
    workers = run_cli("sweep", str(spec), "--workers", "0", "--out", str(tmp_path / "out"))
    assert workers.code == 2 and "--workers: must be >= 1, got 0" in workers.err


def fails_above_two_metres_per_second(profile: dict[str, Any]) -> dict[str, Any]:
    """A simulation that raises for one point (imported by the Dask workers from this module)."""
    if profile["segments"][0]["speed"] > 2.0:
        raise RuntimeError("the emulated bench fell over")
    return simulate_point(profile)


def test_a_failing_point_is_an_error_row(tmp_path: Path) -> None:
    spec = spec_file(tmp_path, sweep={"segments.0.speed": [1.0, 3.0, 2.0]})
    path, code = run_sweep(spec, tmp_path / "out", workers=1, progress=False,
                           simulate=fails_above_two_metres_per_second)
    assert code == 1  # a point raised; the others still ran
    rows = pq.read_table(path).to_pylist()
    assert [(r["segments.0.speed"], r["verdict"]) for r in rows] == [
        (1.0, rows[0]["verdict"]), (3.0, "error"), (2.0, rows[2]["verdict"])]
    assert rows[1]["error"] == "RuntimeError: the emulated bench fell over"
    assert rows[1]["sync_deviation_max"] is None
    assert rows[0]["error"] is rows[2]["error"] is None
    assert {rows[0]["verdict"], rows[2]["verdict"]} <= {"pass", "fail", "not judged"}


def test_the_report_lists_every_point_with_its_verdict_and_measurements(
        tmp_path: Path, run_cli: Any) -> None:
    spec = spec_file(tmp_path, sweep={"segments.0.speed": [1.0, 3.0]})
    result = run_cli("sweep", str(spec), "--workers", "1", "--out", str(tmp_path / "out"),
                     "--report", str(tmp_path / "sweep.html"), "--no-progress")
    assert result.code == 0, result.err
    rows = pq.read_table(tmp_path / "out" / "results.parquet").to_pylist()
    page = (tmp_path / "sweep.html").read_text()
    assert "<h1>Sweep: sweep test</h1>" in page and "segments.0.speed" in page
    header, lines = campaign_rows(sweep_report("sweep test", rows, plan_sweep(
        yaml.safe_load(spec.read_text()))))
    assert header[:4] == ["run", "segments.0.speed", "state", "verdict"]
    for line, row in zip(lines, rows, strict=True):
        assert line[:4] == [str(row["point"]), str(row["segments.0.speed"]), "completed",
                            {"passed": "pass", "failed": "fail"}.get(row["verdict"],
                                                                     row["verdict"])]
        measured = {m["name"]: m["value"] for m in json.loads(row["measurements"])}
        assert measured and line[header.index("sync_deviation_max")] == _number(
            measured["sync_deviation_max"])
    # a point that raised is in the report as an error, without a verdict
    _, code = run_sweep(spec, tmp_path / "out2", workers=1, progress=False,
                        simulate=fails_above_two_metres_per_second,
                        report=tmp_path / "sweep.pdf")
    assert code == 1 and (tmp_path / "sweep.pdf").read_bytes().startswith(b"%PDF")


def test_monte_carlo_draws_per_sweep_point() -> None:
    spec = {"name": "mc", "profile": SHORT, "sweep": {"segments.0.speed": [1.0, 2.0]},
            "monte_carlo": {"count": 50, "seed": 3, "draws": {
                "vehicle.mass": {"distribution": "uniform", "low": 30000, "high": 40000},
                "soil.n": {"distribution": "normal", "mean": 0.5, "std": 0.0}}}}
    points = plan_sweep(spec)
    assert len(points) == 100 and [p.index for p in points] == list(range(100))
    masses = [p.profile["vehicle"]["mass"] for p in points]
    assert all(30000 <= m < 40000 for m in masses) and len(set(masses[:50])) == 50
    assert masses[:50] == masses[50:]  # the same draws at every sweep point
    assert {p.profile["soil"]["n"] for p in points} == {0.5}  # std 0: the mean
    assert [p.parameters["draw"] for p in points[:3]] == [0, 1, 2]
    assert [p.profile["vehicle"]["mass"] for p in plan_sweep(spec)] == masses  # seeded


@pytest.mark.parametrize(("monte_carlo", "message"), [
    ({"count": 0, "draws": {"vehicle.mass": {}}}, "monte_carlo.count: must be a whole number"),
    ({"count": 2}, "monte_carlo.draws: must map field paths"),
    ({"count": 2, "draws": {"vehicle.mass": {"distribution": "gamma"}}},
     "monte_carlo.draws.vehicle.mass.distribution: must be one of"),
    ({"count": 2, "draws": {"vehicle.mass": {"distribution": "normal", "mean": 1, "std": -1}}},
     "monte_carlo.draws.vehicle.mass.std: must be >= 0"),
    ({"count": 2, "draws": {"vehicle.mass": {"distribution": "uniform", "low": 2, "high": 1}}},
     "monte_carlo.draws.vehicle.mass.high: must be > low"),
    ({"count": 2, "draws": {"vehicle.nope": {"distribution": "uniform", "low": 1, "high": 2}}},
     "point 1 (vehicle.nope=1.2697867137638703, draw=1): vehicle.nope: vehicle has no field"),
])  # fmt: skip
def test_bad_monte_carlo_sections_are_named(monte_carlo: dict, message: str) -> None:
    with pytest.raises(ValueError, match=re.escape(message)):
        plan_sweep({"name": "mc", "profile": SHORT, "monte_carlo": monte_carlo})


CTRL_C_CHILD = (
    "import signal, sys\n"
    "signal.signal(signal.SIGINT, signal.default_int_handler)  # even if started in background\n"
    "from app.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


def test_ctrl_c_stops_cleanly_and_keeps_the_finished_points(tmp_path: Path) -> None:
    speeds = [1.0 + 0.1 * i for i in range(40)]
    spec = spec_file(tmp_path, sweep={"segments.0.speed": speeds})
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    child = subprocess.Popen(
        [sys.executable, "-c", CTRL_C_CHILD, "sweep", str(spec), "--workers", "1",
         "--out", str(tmp_path / "out")],
        cwd=tmp_path, env=env, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    err: list[str] = []
    threading.Thread(target=lambda: err.extend(iter(lambda: child.stderr.read(1), "")),
                     daemon=True).start()
    try:
        eventually(lambda: re.search(r" [1-9]\d*/40 ", "".join(err)), 120,
                   message=lambda: "no point finished: " + "".join(err))
        os.killpg(child.pid, signal.SIGINT)  # Ctrl-C reaches the whole process group
        assert child.wait(60) == 130
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
    text = "".join(err)
    assert "interrupted: the points that finished are written" in text
    # distributed's workers may log a heartbeat to a scheduler that has just closed (its own
    # shutdown race); what must not appear is a traceback through trackbench or the Ctrl-C
    assert "KeyboardInterrupt" not in text
    assert not re.search(r'File ".*/(app|core|drivers)/', text), text
    rows = pq.read_table(tmp_path / "out" / "results.parquet").to_pylist()
    assert 1 <= len(rows) < 40 and all(row["error"] is None for row in rows)
    assert [row["segments.0.speed"] for row in rows] == [speeds[row["point"]] for row in rows]
