"""A Python client for the trackbench server: REST calls, live frames, campaigns.

    from app.client import Client
    with Client.login("http://127.0.0.1:8000", "alice", "secret") as tb:
        run = tb.create_run(preset="straight", realtime=False)
        run = tb.wait_run(run["id"])
        trace = tb.trace(run["id"], channels=["speed_l", "speed_r"], points=1000)
        tb.export(run["id"], "parquet", "run.parquet")

Every method returns the server's JSON (dicts and lists) except ``trace`` (numpy arrays) and
``export`` (a path). An error answer raises ``ApiError`` with the status and the server's
``detail`` (a message, or for 422 the list of field errors).
"""

from __future__ import annotations

import asyncio
import io
import json
import time
from collections.abc import AsyncIterator, Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import yaml

FINAL_STATES = frozenset({"completed", "aborted", "failed", "interrupted"})
TRACE_BLOCK_BYTES = 768 * 1024  # float64 values per trace block: under the 1 MiB body limit


class ApiError(Exception):
    """An error answer: ``status_code`` and the server's ``detail``."""

    def __init__(self, status_code: int, detail: Any) -> None:
        self.status_code, self.detail = status_code, detail
        super().__init__(f"{status_code}: {format_detail(detail)}")


def format_detail(detail: Any) -> str:
    """A 422's error list as ``loc: msg`` lines; anything else as it is."""
    if isinstance(detail, list):
        lines = []
        for item in detail:
            if isinstance(item, dict):
                where = ".".join(str(part) for part in item.get("loc", []))
                lines.append(f"{where}: {item.get('msg', item)}")
            else:
                lines.append(str(item))
        return "; ".join(lines)
    return str(detail)


def _drop_none(values: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in values.items() if v is not None}


class Client:
    """A session with one server. ``token`` from ``login`` (or $TRACKBENCH_TOKEN)."""

    def __init__(self, base_url: str, token: str | None = None, *, timeout: float = 60.0,
                 http: httpx.Client | None = None) -> None:
        self.base_url = base_url.rstrip("/")
        self.token = token
        self.http = http if http is not None else httpx.Client(base_url=self.base_url,
                                                               timeout=timeout)

    @classmethod
    def login(cls, base_url: str, username: str, password: str, **options: Any) -> Client:
        client = cls(base_url, **options)
        client.authenticate(username, password)
        return client

    def authenticate(self, username: str, password: str) -> str:
        answer = self.http.post("/api/auth/token",
                                data={"username": username, "password": password})
        self.token = self._json(answer)["access_token"]
        return self.token

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_: Any) -> None:
        self.close()

    # -- plumbing ---------------------------------------------------------------------------

    def _headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    @staticmethod
    def _json(answer: httpx.Response) -> Any:
        if answer.is_error:
            try:
                detail = answer.json().get("detail", answer.text)
            except (ValueError, AttributeError):
                detail = answer.text
            raise ApiError(answer.status_code, detail)
        return answer.json() if answer.content else None

    def request(self, method: str, path: str, **options: Any) -> Any:
        """``method`` on ``/api`` + ``path``; the JSON answer, or ApiError."""
        answer = self.http.request(method, "/api" + path, headers=self._headers(), **options)
        return self._json(answer)

    def get(self, path: str, **params: Any) -> Any:
        return self.request("GET", path, params=_drop_none(params))

    def post(self, path: str, body: Mapping[str, Any] | None = None) -> Any:
        return self.request("POST", path, json=_drop_none(body or {}))

    # -- reading ---------------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        return self.get("/health")

    def me(self) -> dict[str, Any]:
        return self.get("/auth/me")

    def presets(self) -> list[dict[str, Any]]:
        return self.get("/presets")

    def benches(self) -> list[dict[str, Any]]:
        return self.get("/benches")

    def bench(self, name: str) -> dict[str, Any]:
        return self.get(f"/benches/{name}")

    def profiles(self, name: str | None = None) -> list[dict[str, Any]]:
        return self.get("/profiles", name=name)

    def profile(self, profile_id: int) -> dict[str, Any]:
        return self.get(f"/profiles/{profile_id}")

    def run(self, run_id: int) -> dict[str, Any]:
        return self.get(f"/runs/{run_id}")

    def runs(self, **filters: Any) -> dict[str, Any]:
        """``{"total", "items"}``; filters: state, bench, campaign_id, limit, offset."""
        return self.get("/runs", **filters)

    def events(self, run_id: int, **filters: Any) -> list[dict[str, Any]]:
        return self.get(f"/runs/{run_id}/events", **filters)

    def metrics(self, run_id: int) -> dict[str, Any]:
        return self.get(f"/runs/{run_id}/metrics")

    def campaign(self, campaign_id: int) -> dict[str, Any]:
        return self.get(f"/campaigns/{campaign_id}")

    def campaigns(self) -> list[dict[str, Any]]:
        return self.get("/campaigns")

    def trace(self, run_id: int, channels: list[str] | None = None, start: float | None = None,
              end: float | None = None, points: int | None = None) -> dict[str, Any]:
        """The trace query with ``time`` and each channel as float arrays (null → NaN)."""
        data = self.get(f"/runs/{run_id}/trace", channels=",".join(channels) if channels
                        else None, start=start, end=end, points=points)
        data["time"] = np.asarray(data["time"], dtype=float)
        data["channels"] = {name: np.array(values, dtype=float)
                            for name, values in data["channels"].items()}
        return data

    def export(self, run_id: int, format: str, path: str | Path) -> Path:
        """Download the run's full trace as csv, parquet, mat or mf4 into ``path``."""
        path = Path(path)
        with self.http.stream("GET", f"/api/runs/{run_id}/export", params={"format": format},
                              headers=self._headers()) as answer:
            if answer.is_error:
                answer.read()
                self._json(answer)
            with path.open("wb") as file:
                for chunk in answer.iter_bytes():
                    file.write(chunk)
        return path

    def report(self, kind: str, item_id: int, path: str | Path, format: str | None = None
               ) -> Path:
        """Download the test report of a run or campaign (``kind``: "runs" or "campaigns")
        as html or pdf (by default from ``path``'s suffix) into ``path``."""
        path = Path(path)
        format = format or ("pdf" if path.suffix.lower() == ".pdf" else "html")
        answer = self.http.get(f"/api/{kind}/{item_id}/report", params={"format": format},
                               headers=self._headers())
        if answer.is_error:
            self._json(answer)
        path.write_bytes(answer.content)
        return path

    # -- doing ---------------------------------------------------------------------------

    def create_profile(self, spec: Mapping[str, Any] | None = None, *, preset: str | None = None,
                       name: str | None = None, description: str | None = None) -> dict[str, Any]:
        return self.post("/profiles", {"spec": spec, "preset": preset, "name": name,
                                       "description": description})

    def add_version(self, profile_id: int, spec: Mapping[str, Any]) -> dict[str, Any]:
        return self.post(f"/profiles/{profile_id}/versions", {"spec": spec})

    def preview(self, **what: Any) -> dict[str, Any]:
        """``spec=``, ``preset=`` or ``profile_id=`` (+ ``version=``), and ``points=``."""
        return self.post("/profiles/preview", what)

    def create_run(self, preset: str | None = None, *, profile_id: int | None = None,
                   version: int | None = None, bench: str | None = None, realtime: bool = True,
                   hold: bool = False) -> dict[str, Any]:
        return self.post("/runs", {"preset": preset, "profile_id": profile_id,
                                   "version": version, "bench": bench, "realtime": realtime,
                                   "hold": hold})

    def start_run(self, run_id: int) -> dict[str, Any]:
        return self.post(f"/runs/{run_id}/start")

    def abort_run(self, run_id: int) -> dict[str, Any]:
        return self.post(f"/runs/{run_id}/abort")

    def estop(self, bench: str) -> dict[str, Any]:
        return self.post(f"/benches/{bench}/estop")

    def reset(self, bench: str) -> dict[str, Any]:
        """Release the e-stop latch; the bench's queue stays paused until ``resume``."""
        return self.post(f"/benches/{bench}/reset")

    def pause(self, bench: str) -> dict[str, Any]:
        return self.post(f"/benches/{bench}/pause")

    def resume(self, bench: str) -> dict[str, Any]:
        return self.post(f"/benches/{bench}/resume")

    def create_campaign(self, name: str, *, sweep: Mapping[str, list[Any]] | None = None,
                        **fields: Any) -> dict[str, Any]:
        """Fields: preset or profile_id (+ version), bench, realtime, hold, description."""
        return self.post("/campaigns", {"name": name, "sweep": dict(sweep or {}), **fields})

    def wait_run(self, run_id: int, timeout: float | None = None,
                 poll: float = 0.2) -> dict[str, Any]:
        """Poll until the run has ended; TimeoutError after ``timeout`` s."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            run = self.run(run_id)
            if run["state"] in FINAL_STATES:
                return run
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"run {run_id} still {run['state']} after {timeout} s")
            time.sleep(poll)

    def follow_campaign(self, campaign_id: int,
                        on_update: Callable[[dict[str, Any]], None] | None = None,
                        poll: float = 0.5, timeout: float | None = None) -> dict[str, Any]:
        """Poll until every run of the campaign has ended, calling ``on_update`` each time."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            campaign = self.campaign(campaign_id)
            if on_update is not None:
                on_update(campaign)
            if campaign["done"]:
                return campaign
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"campaign {campaign_id} not done after {timeout} s")
            time.sleep(poll)

    # -- runs simulated elsewhere (app/api/run_import.py) ------------------------------------

    def import_run(self, spec: Mapping[str, Any] | None = None, *, preset: str | None = None,
                   profile_id: int | None = None, version: int | None = None,
                   bench: str = "virtual", parameters: Mapping[str, Any] | None = None
                   ) -> dict[str, Any]:
        """Store a run simulated here on a virtual bench (``running`` until ``finish_import``);
        the record carries this machine's software version and host."""
        from app import run_record

        worker = run_record.this_worker()
        return self.post("/runs/import", {
            "spec": dict(spec) if spec is not None else None, "preset": preset,
            "profile_id": profile_id, "version": version, "bench": bench,
            "parameters": dict(parameters or {}), "software": run_record.software(),
            "host": worker["host"], "pid": worker["pid"]})

    def upload_trace(self, run_id: int, trace: Mapping[str, np.ndarray],
                     block_bytes: int = TRACE_BLOCK_BYTES) -> dict[str, Any] | None:
        """Send an imported run's trace (``time`` and every channel) in Parquet blocks of at
        most ``block_bytes`` of float64 values (halved while the server answers 413: its body
        limit is lower); the answer to the last block."""
        names = list(trace)
        n = len(trace[names[0]]) if names else 0
        rows = max(1, block_bytes // (8 * max(1, len(names))))
        answer, start = None, 0
        while start < n:
            block = pa.table({name: np.asarray(trace[name][start:start + rows], dtype=float)
                              for name in names})
            buffer = io.BytesIO()
            pq.write_table(block, buffer, compression="zstd")
            try:
                answer = self._json(self.http.post(
                    f"/api/runs/{run_id}/import/trace", content=buffer.getvalue(),
                    headers={**self._headers(), "Content-Type": "application/octet-stream"}))
            except ApiError as exc:
                if exc.status_code != 413 or rows == 1:
                    raise
                rows //= 2  # the server's body limit is lower than the default: halve
                continue
            start += rows
        return answer

    def finish_import(self, run_id: int, state: str, *, events: Sequence[Mapping[str, Any]] = (),
                      message: str = "", wall_time_s: float | None = None,
                      realtime_factor: float | None = None) -> dict[str, Any]:
        """End an imported run (``completed``, ``aborted``, ``failed`` or ``interrupted``)
        with its loop events (``time``, ``kind``, ``message``); the server computes its
        metrics and verdict from the uploaded trace. The run as stored."""
        return self.post(f"/runs/{run_id}/import/finish", {
            "state": state, "events": [dict(e) for e in events], "message": message,
            "wall_time_s": wall_time_s, "realtime_factor": realtime_factor})

    def store_simulated_run(self, spec: Mapping[str, Any], trace: Mapping[str, np.ndarray],
                            state: str, events: Sequence[Mapping[str, Any]], *,
                            bench: str = "virtual", parameters: Mapping[str, Any] | None = None,
                            wall_time_s: float | None = None,
                            realtime_factor: float | None = None,
                            block_bytes: int = TRACE_BLOCK_BYTES) -> dict[str, Any]:
        """``import_run``, ``upload_trace`` and ``finish_import`` of one headless run. If the
        upload fails midway (or is interrupted), the run is finished ``interrupted`` with an
        event saying why, keeping what was stored, and the error is raised."""
        run = self.import_run(spec, bench=bench, parameters=parameters)
        try:
            self.upload_trace(run["id"], trace, block_bytes)
        except BaseException as exc:
            self._end_interrupted(run["id"], events, exc)
            raise
        return self.finish_import(run["id"], state, events=events, wall_time_s=wall_time_s,
                                  realtime_factor=realtime_factor)

    def _end_interrupted(self, run_id: int, events: Sequence[Mapping[str, Any]],
                         exc: BaseException) -> None:
        why = f"upload interrupted: {type(exc).__name__}: {exc}".rstrip(": ")
        try:
            self.finish_import(run_id, "interrupted", message=why,
                               events=[*events, {"time": None, "kind": "fault", "message": why}])
        except (ApiError, httpx.HTTPError):
            pass  # the server is gone: it ends the import interrupted itself (run_import.py)

    # -- live ---------------------------------------------------------------------------

    def live_url(self, run_id: int, rate: float | None = None,
                 channels: list[str] | None = None) -> str:
        query = httpx.QueryParams(_drop_none({
            "token": self.token, "rate": rate,
            "channels": ",".join(channels) if channels else None}))
        ws_base = "ws" + self.base_url.removeprefix("http")
        return f"{ws_base}/api/runs/{run_id}/live?{query}"

    async def live(self, run_id: int, rate: float | None = None,
                   channels: list[str] | None = None) -> AsyncIterator[dict[str, Any]]:
        """The run's live messages (hello, frames, events, state, dropped, end) as they come,
        until the server closes the socket after the end. A refused request raises ApiError
        with the server's status and detail."""
        async for message in self.live_from(self.live_url(run_id, rate, channels)):
            yield message

    @staticmethod
    async def live_from(url: str) -> AsyncIterator[dict[str, Any]]:
        """The messages of a live WebSocket URL (see ``live_url``)."""
        from websockets.asyncio.client import connect
        from websockets.exceptions import InvalidStatus

        try:
            async with connect(url, max_size=2**24) as ws:
                async for text in ws:
                    yield json.loads(text)
        except InvalidStatus as exc:
            response = exc.response
            try:
                detail = json.loads(response.body or b"{}").get("detail")
            except ValueError:
                detail = (response.body or b"").decode(errors="replace")
            raise ApiError(response.status_code, detail) from None

    def watch(self, run_id: int, rate: float | None = None, channels: list[str] | None = None,
              timeout: float | None = None) -> list[dict[str, Any]]:
        """Every live message until the run ends (blocking; for scripts and tests)."""

        async def collect() -> list[dict[str, Any]]:
            return [message async for message in self.live(run_id, rate, channels)]

        return asyncio.run(asyncio.wait_for(collect(), timeout))


# --- campaigns from a spec file ------------------------------------------------------------------


def load_campaign_spec(path: str | Path) -> dict[str, Any]:
    """A campaign spec (YAML or JSON) as a dict; ``profile`` may name a preset, a profile
    file (relative to the spec) or hold a profile inline. ValueError naming the problem."""
    path = Path(path)
    spec = yaml.safe_load(path.read_text(encoding="utf-8"))
    if not isinstance(spec, dict):
        raise ValueError(f"{path}: a campaign spec is a mapping (name, profile, sweep, ...)")
    if "name" not in spec:
        raise ValueError(f"{path}: name: missing (the campaign's name)")
    profile = spec.get("profile")
    if isinstance(profile, str) and Path(profile).suffix.lower() in (".yaml", ".yml", ".json"):
        profile_path = path.parent / profile
        if not profile_path.exists():
            raise ValueError(f"{path}: profile: no file {profile_path}")
        spec["profile"] = yaml.safe_load(profile_path.read_text(encoding="utf-8"))
    return spec


def submit_campaign(client: Client, spec: Mapping[str, Any]) -> dict[str, Any]:
    """Create the campaign a spec describes (storing an inline profile first: a new profile,
    or a new version of the profile with that name) and return it."""
    body = {k: v for k, v in spec.items() if k != "profile"}
    profile = spec.get("profile")
    if isinstance(profile, str):
        body["preset"] = profile
    elif isinstance(profile, Mapping):
        existing = client.profiles(name=str(profile.get("name", "")))
        if existing:
            version = client.add_version(existing[0]["id"], profile)
            body |= {"profile_id": existing[0]["id"], "version": version["version"]}
        else:
            created = client.create_profile(profile)
            body |= {"profile_id": created["id"], "version": created["latest"]["version"]}
    elif profile is not None:
        raise ValueError("profile: a preset name, a profile file or an inline profile")
    return client.post("/campaigns", body)


TABLE_METRICS = (
    ("sync max", ("sync_deviation_max",), "{:.4f}"),
    ("speed err L %", ("speed_error_pct", "left"), "{:.2f}"),
    ("speed err R %", ("speed_error_pct", "right"), "{:.2f}"),
    ("torque err L %", ("torque_error_pct", "left"), "{:.2f}"),
    ("torque err R %", ("torque_error_pct", "right"), "{:.2f}"),
    ("response ms", ("response_time_ms", "max"), "{:.1f}"),
)


def _metric(metrics: Mapping[str, Any] | None, keys: tuple[str, ...], fmt: str) -> str:
    value: Any = metrics or {}
    for key in keys:
        value = value.get(key) if isinstance(value, Mapping) else None
    return fmt.format(value) if isinstance(value, (int, float)) else "-"


def metrics_table(campaign: Mapping[str, Any]) -> str:
    """One line per run: its sweep point, state, verdict and the main metrics."""
    params = list(campaign.get("sweep") or {})
    header = ["run", *params, "state", "passed", "verdict",
              *(name for name, _, _ in TABLE_METRICS)]
    rows = [header]
    for run in campaign["runs"]:
        verdict = {True: "yes", False: "NO", None: "-"}[run["passed"]]
        rows.append([str(run["id"]), *(str(run["parameters"].get(p)) for p in params),
                     run["state"], verdict, run.get("verdict") or "-",
                     *(_metric(run["metrics"], keys, fmt) for _, keys, fmt in TABLE_METRICS)])
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    return "\n".join("  ".join(cell.rjust(w) for cell, w in zip(row, widths, strict=True))
                     for row in rows)
