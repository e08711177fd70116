"""Virtual campaigns: the headless simulations of a campaign spec, in parallel on Dask.

``trackbench sweep SPEC.yaml --workers N [--scheduler tcp://HOST:PORT] --out DIR`` takes the
spec format of ``trackbench campaign run`` (a base profile and a ``sweep`` of dotted field paths
to lists of values; see docs/server.md), plus optional Monte Carlo draws::

    monte_carlo:
      count: 20          # draws per sweep point
      seed: 1            # optional (default 0): the same spec draws the same values
      draws:
        vehicle.mass: {distribution: normal, mean: 38000, std: 1000}
        soil.k_c: {distribution: uniform, low: 0.8, high: 1.2}

Every point (sweep point x draw) is applied to the base profile and validated before anything
runs; all invalid points are listed at once. Each point runs ``run_headless`` in a Dask worker
process; its row in ``DIR/results.parquet`` holds the point's parameters, the metrics exactly as
``trackbench simulate --json`` gives them (nested mappings flattened to dotted columns, lists as
JSON text), ``verdict`` and ``wall_time_s``. A point that raises is a row with its ``error``.
``--report FILE`` also writes app/report.py's campaign report of the rows. ``--server URL``
also stores each point, as it finishes, as a run of a virtual bench on that server (the
import API, app/api/run_import.py): its row then has the ``run_id`` (or ``upload_error``). See
docs/sweeps.md.
"""

from __future__ import annotations

import copy
import json
import logging
import signal
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from app.api.campaigns import SweepError, set_path, sweep_points
from app.client import ApiError, Client, load_campaign_spec
from app.report import CampaignReport, campaign_html, campaign_pdf
from app.simulate import resolve_profile, run_headless
from core.metrics import json_safe
from core.profiles import ProfileError, TestProfile, profile_from_dict
from core.validation import finite, in_range, one_of

RESULTS_FILE = "results.parquet"
INTERRUPTED = 130  # the shell's code for a run stopped by Ctrl-C
DISTRIBUTIONS = {"normal": ("mean", "std"), "uniform": ("low", "high")}
REPORT_VERDICTS = {"passed": "pass", "failed": "fail"}  # a row's verdict as reports spell it


@dataclass(frozen=True)
class SweepPoint:
    index: int
    parameters: dict[str, Any]  # sweep path -> value, drawn path -> value, and "draw"
    profile: dict[str, Any]  # the validated profile spec the point runs


# --- planning: every point built and validated before anything runs -------------------------


def base_profile(spec: Mapping[str, Any]) -> TestProfile:
    """The spec's ``profile``: a preset name or profile file already loaded, or inline."""
    profile = spec.get("profile")
    if isinstance(profile, str):
        return resolve_profile(profile)
    if isinstance(profile, Mapping):
        try:
            return profile_from_dict(dict(profile))
        except ProfileError as exc:
            raise ValueError("profile: " + "; ".join(f"{p}: {m}" for p, m in exc.errors)) from None
    raise ValueError("profile: missing (a preset name, a profile file or an inline profile)")


def _check_distribution(path: str, law: Any) -> tuple[str, float, float]:
    where = f"monte_carlo.draws.{path}"
    if not isinstance(law, Mapping):
        raise ValueError(f"{where}: must be a mapping with a distribution, got {law!r}")
    name = one_of(f"{where}.distribution", law.get("distribution"), DISTRIBUTIONS)
    first, second = DISTRIBUTIONS[name]
    a = finite(f"{where}.{first}", law.get(first))
    b = finite(f"{where}.{second}", law.get(second))
    if name == "normal":
        in_range(f"{where}.std", b, 0.0)
    elif b <= a:
        raise ValueError(f"{where}.high: must be > low ({a:g}), got {b!r}")
    return name, a, b


def monte_carlo_draws(section: Any) -> list[dict[str, float]]:
    """The draws of a ``monte_carlo`` section: ``count`` dicts of path -> value ([{}]: none)."""
    if section is None:
        return [{}]
    if not isinstance(section, Mapping):
        raise ValueError("monte_carlo: must be a mapping with count and draws")
    count = section.get("count")
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"monte_carlo.count: must be a whole number >= 1, got {count!r}")
    draws = section.get("draws")
    if not isinstance(draws, Mapping) or not draws:
        raise ValueError("monte_carlo.draws: must map field paths to distributions")
    seed = section.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"monte_carlo.seed: must be a whole number, got {seed!r}")
    laws = {path: _check_distribution(path, law) for path, law in draws.items()}
    rng = np.random.default_rng(seed)
    columns = {}
    for path, (name, a, b) in laws.items():
        values = rng.normal(a, b, count) if name == "normal" else rng.uniform(a, b, count)
        columns[path] = [float(v) for v in values]
    return [{path: columns[path][i] for path in laws} for i in range(count)]


def _point_profile(base: dict[str, Any], values: Mapping[str, Any]) -> dict[str, Any]:
    spec = copy.deepcopy(base)
    for path, value in values.items():
        set_path(spec, path, value)
    return profile_from_dict(spec).to_dict()


def plan_sweep(spec: Mapping[str, Any]) -> list[SweepPoint]:
    """Every point of the spec, validated; ValueError listing every invalid point at once."""
    base = base_profile(spec).to_dict()
    try:
        grid = sweep_points(spec.get("sweep") or {})
    except SweepError as exc:
        raise ValueError(f"sweep.{exc}" if exc.path else f"sweep: {exc}") from None
    draws = monte_carlo_draws(spec.get("monte_carlo"))
    points, problems = [], []
    for grid_point in grid:
        for draw_index, drawn in enumerate(draws):
            index = len(points) + len(problems)
            values = {**grid_point, **drawn}
            parameters = values if len(draws) == 1 and not drawn else {**values,
                                                                       "draw": draw_index}
            try:
                points.append(SweepPoint(index, parameters, _point_profile(base, values)))
            except SweepError as exc:
                problems.append(f"point {index} ({_shown(parameters)}): {exc}")
            except ProfileError as exc:
                reasons = "; ".join(f"{p}: {m}" for p, m in exc.errors)
                problems.append(f"point {index} ({_shown(parameters)}): {reasons}")
    if problems:
        raise ValueError(f"{len(problems)} invalid point(s) of {len(grid) * len(draws)}, "
                         "nothing ran:\n  " + "\n  ".join(problems))
    return points


def _shown(parameters: Mapping[str, Any]) -> str:
    return ", ".join(f"{p}={v!r}" for p, v in parameters.items()) or "the base profile"


# --- one point, in a worker -------------------------------------------------------------------


def simulate_point(profile: dict[str, Any]) -> dict[str, Any]:
    """The metrics of one headless run, as ``trackbench simulate --json`` prints them."""
    return json_safe(run_headless(profile_from_dict(profile)).metrics)


@dataclass
class PointRun:
    """A point's simulation as a server stores it (``--server``): the metrics, the trace, the
    end state and the loop's events."""

    metrics: dict[str, Any]
    trace: dict[str, np.ndarray]
    status: str
    events: list[dict[str, Any]]


def simulate_point_run(profile: dict[str, Any]) -> PointRun:
    """``simulate_point`` keeping the trace and events (sent back from the Dask worker)."""
    run = run_headless(profile_from_dict(profile))
    events = [{"time": e.time, "kind": e.kind, "message": e.message} for e in run.result.events]
    return PointRun(json_safe(run.metrics), dict(run.trace), run.result.status, events)


Simulate = Callable[[dict[str, Any]], "dict[str, Any] | PointRun"]


def run_point(point: SweepPoint, simulate: Simulate = simulate_point) -> dict[str, Any]:
    """The point's result row; an exception becomes the row's ``error``, never the sweep's."""
    return simulated_point(point, simulate)[0]


def simulated_point(point: SweepPoint, simulate: Simulate = simulate_point_run,
                    ) -> tuple[dict[str, Any], PointRun | None]:
    """The point's result row and, if ``simulate`` kept it, its run (None if it raised)."""
    started = time.perf_counter()
    run = None
    try:
        result = simulate(point.profile)
        run = result if isinstance(result, PointRun) else None
        metrics, error = (run.metrics if run is not None else result), None
    except Exception as exc:  # noqa: BLE001 - any failure of one point is that point's row
        metrics, error = {}, "".join(traceback.format_exception_only(exc)).strip()
    wall = time.perf_counter() - started
    return result_row(point, metrics, error, wall), run


def result_row(point: SweepPoint, metrics: Mapping[str, Any], error: str | None,
               wall: float) -> dict[str, Any]:
    row: dict[str, Any] = {"point": point.index, **point.parameters}
    row.update(flatten(metrics))
    # simulate's verdict (pass, fail, not judged); a point that raised has none
    row["verdict"] = "error" if error else metrics.get("verdict")
    row["error"] = error
    row.setdefault("wall_time_s", wall)
    return row


def flatten(metrics: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mappings as dotted keys; lists as JSON text (one Parquet column per key)."""
    flat: dict[str, Any] = {}
    for key, value in metrics.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten(value, f"{name}."))
        elif isinstance(value, (list, tuple)):
            flat[name] = json.dumps(value)
        else:
            flat[name] = value
    return flat


# --- the sweep ----------------------------------------------------------------------------------


@contextmanager
def dask_client(workers: int, scheduler: str | None) -> Iterator[Any]:
    """A client of the cluster at ``scheduler``, else of a local cluster of ``workers``
    single-threaded processes (the simulation holds the GIL)."""
    from distributed import Client, LocalCluster

    if scheduler:
        with Client(scheduler, timeout="10s") as client:
            yield client
        return
    with _workers_ignore_ctrl_c():
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR)
    with cluster, Client(cluster) as client:
        yield client


@contextmanager
def _workers_ignore_ctrl_c() -> Iterator[None]:
    """Processes started inside inherit an ignored SIGINT: Ctrl-C reaches only this process,
    which cancels the work and closes the cluster, instead of every worker dying mid-task."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def write_results(rows: list[dict[str, Any]], out_dir: Path) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / RESULTS_FILE
    ordered = sorted(rows, key=lambda row: row["point"])
    pq.write_table(pa.Table.from_pylist(ordered), path)
    return path


def sweep_report(title: str, rows: list[dict[str, Any]], points: list[SweepPoint],
                 ) -> CampaignReport:
    """app/report.py's campaign report of the sweep's rows: one line per point, its swept and
    drawn parameters, verdict and measurements (a point that raised: state ``error``)."""
    parameters = list(dict.fromkeys(path for point in points for path in point.parameters))
    runs = [{"id": row["point"],
             "parameters": {path: row.get(path) for path in parameters},
             "state": "error" if row["error"] else str(row.get("status") or "completed"),
             "verdict": None if row["error"] else REPORT_VERDICTS.get(row["verdict"],
                                                                      row["verdict"]),
             "measurements": json.loads(row.get("measurements") or "[]")}
            for row in sorted(rows, key=lambda row: row["point"])]
    return CampaignReport(title=f"Sweep: {title}", parameters=parameters, runs=runs)


def write_report(report: CampaignReport, path: Path) -> Path:
    """``path`` as PDF if it ends in .pdf, else as self-contained HTML."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".pdf":
        path.write_bytes(campaign_pdf(report))
    else:
        path.write_text(campaign_html(report), encoding="utf-8")
    return path


# --- storing the points on a server (--server) --------------------------------------------------


def check_server(server: Client, bench: str) -> None:
    """Before anything runs: the server answers, the token is valid, its user may store runs
    (operator) and ``bench`` is a virtual bench (created if missing and the user is an admin).
    ValueError naming the URL, the user or the bench."""
    try:
        user = server.me()
        try:
            found = server.bench(bench)
        except ApiError as exc:
            if exc.status_code != 404 or user.get("role") != "admin":
                raise ValueError(f"--bench: {exc}; an admin adds it: POST /api/benches "
                                 f'{{"name": "{bench}", "kind": "virtual"}}') from None
            found = server.post("/benches", {"name": bench, "kind": "virtual",
                                             "description": "runs simulated by sweeps"})
    except httpx.HTTPError as exc:
        raise ValueError(f"--server {server.base_url}: unreachable ({exc})") from None
    except ApiError as exc:
        raise ValueError(f"--server {server.base_url}: {exc}") from None
    if user.get("role") not in ("operator", "admin"):
        raise ValueError(f"--user: {user.get('name')!r} is a {user.get('role')}: storing runs "
                         "needs the operator role")
    if found["kind"] != "virtual":
        raise ValueError(f"--bench: bench {bench!r} is of kind {found['kind']!r}; a sweep "
                         "stores its runs on a bench of kind 'virtual'")


def _parameter(value: Any) -> Any:
    """A point's parameter as a run's parameters hold it: a scalar, else its JSON text."""
    return value if value is None or isinstance(value, (str, int, float, bool)) else \
        json.dumps(value)


def upload_point(server: Client, bench: str, sweep: str, point: SweepPoint,
                 run: PointRun | None) -> dict[str, Any]:
    """Store the point's run on the server: ``run_id`` and ``upload_error`` for its row. A
    point that raised has no run to store (``run_id`` None)."""
    if run is None:
        return {"run_id": None, "upload_error": None}
    parameters = {"sweep": sweep, "point": point.index,
                  **{path: _parameter(v) for path, v in point.parameters.items()}}
    try:
        stored = server.store_simulated_run(
            point.profile, run.trace, run.status, run.events, bench=bench,
            parameters=parameters, wall_time_s=run.metrics.get("wall_time_s"),
            realtime_factor=run.metrics.get("realtime_factor"))
    except (ApiError, httpx.HTTPError) as exc:
        return {"run_id": None, "upload_error": f"{type(exc).__name__}: {exc}"}
    return {"run_id": stored["id"], "upload_error": None}


def run_sweep(spec_path: str | Path, out_dir: Path, *, workers: int = 2,
              scheduler: str | None = None, progress: bool = True,
              simulate: Simulate | None = None, report: Path | None = None,
              server: Client | None = None, bench: str = "virtual") -> tuple[Path, int]:
    """Plan (ValueError for invalid points), run every point on Dask, write the results (and
    with ``report`` the campaign report of the points that ran: HTML, or PDF for ``.pdf``).
    With ``server``, each point is stored as a run of the virtual ``bench`` as it finishes
    (checked first: ValueError if the server cannot take them, before anything runs).

    Returns the results file and the exit code: 0 when every point ran (whatever its verdict),
    1 if a point raised or could not be stored, 130 if interrupted (the rows finished so far
    are written).
    """
    if workers < 1:
        raise ValueError(f"--workers: must be >= 1, got {workers}")
    if not Path(spec_path).is_file():
        raise ValueError(f"{spec_path}: no such file (the sweep's campaign spec)")
    spec = load_campaign_spec(spec_path)
    points = plan_sweep(spec)
    if server is not None:
        check_server(server, bench)
    simulate = simulate or (simulate_point_run if server is not None else simulate_point)
    rows: list[dict[str, Any]] = []
    code = 0
    with dask_client(workers, scheduler) as client, tqdm(
            total=len(points), unit="point", disable=not progress, leave=False,
            desc=str(spec["name"])) as bar:
        from distributed import as_completed

        futures = [client.submit(simulated_point, point, simulate, pure=False)
                   for point in points]
        pending = set(futures)
        try:
            for future in as_completed(futures):
                row, run = future.result()
                pending.discard(future)
                future.release()  # a kept trace leaves the cluster's memory once here
                rows.append(row)
                if server is not None:  # from here, not the workers: one client, one token
                    row.update(upload_point(server, bench, str(spec["name"]),
                                            points[row["point"]], run))
                bar.update(1)
                if row["error"] or row.get("upload_error"):
                    code = 1
        except KeyboardInterrupt:
            client.cancel(list(pending))
            code = INTERRUPTED
    results = write_results(rows, out_dir)
    if report is not None:
        write_report(sweep_report(str(spec["name"]), rows, points), report)
    return results, code
