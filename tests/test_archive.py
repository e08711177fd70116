"""`trackbench runs archive`: a run that ended before the date gets its MF4 and its report
written, its trace chunks pruned, its record, measurements and events kept; the API says where
it went and answers 410 for its trace and export. On SQLite and on PostgreSQL."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import func, select

from app.storage import EventRow, Run, TraceRow, make_sessionmaker, session_scope
from app.storage.models import TraceChunk

# test_api's module-scoped server, on each backend
from tests.test_api import Api, api, api_database, finished_run_with_trace  # noqa: F401

pytestmark = pytest.mark.integration

OLD = datetime(2026, 1, 5, 12, 0, tzinfo=UTC)


def backdate(server: Api, run_id: int, finished: datetime) -> None:
    with session_scope(make_sessionmaker(server.engine)) as session:
        session.get(Run, run_id).finished_at = finished


def counts(server: Api, run_id: int) -> dict[str, int]:
    with make_sessionmaker(server.engine)() as session:
        trace_id = session.scalar(select(TraceRow.id).where(TraceRow.run_id == run_id))
        return {"traces": 0 if trace_id is None else 1,
                "chunks": session.scalar(select(func.count()).select_from(TraceChunk)
                                         .where(TraceChunk.trace_id == trace_id)),
                "events": session.scalar(select(func.count()).select_from(EventRow)
                                         .where(EventRow.run_id == run_id))}


def test_archive_writes_mf4_and_report_prunes_the_trace_keeps_the_record(
        api: Api, run_cli: Any, tmp_path: Path) -> None:  # noqa: F811
    from asammdf import MDF

    old, recent = finished_run_with_trace(api, 5.0), finished_run_with_trace(api, 2.0)
    queued = api.ok("POST", "/api/runs", "operator", json={"preset": "straight", "hold": True})
    backdate(api, old, OLD)
    before_old, before_recent = counts(api, old), counts(api, recent)
    assert before_old["chunks"] > 0 and before_old["events"] > 0
    run_before = api.ok("GET", f"/api/runs/{old}", "viewer")
    assert run_before["archived"] is None

    result = run_cli("runs", "archive", "--before", "2026-02-01", "--to", str(tmp_path),
                     "--database", str(api.engine.url.render_as_string(hide_password=False)))
    assert result.code == 0, result.err
    directory = (tmp_path / f"run-{old}").resolve()
    assert result.out == f"run {old}: 5000 samples -> {directory}\n"

    # the files: the full-rate trace with its spike, and the report
    with MDF(directory / f"run-{old}.mf4") as mdf:
        speed = mdf.get("speed_l")
        assert speed.samples.size == 5000 and speed.samples.max() == pytest.approx(1e4)
        assert np.allclose(speed.timestamps, np.arange(5000) / 1000.0)
    report = (directory / f"run-{old}-report.html").read_text()
    assert f"Run {old}:" in report and "rig-pc" in report  # its record

    # the database: the old run's trace is gone, the rest is kept; the others untouched
    assert counts(api, old) == {"traces": 0, "chunks": 0, "events": before_old["events"]}
    assert counts(api, recent) == before_recent
    run = api.ok("GET", f"/api/runs/{old}", "viewer")
    assert run["archived"]["path"] == str(directory)
    assert datetime.fromisoformat(run["archived"]["at"]) > OLD
    for key in ("state", "verdict", "metrics", "record", "measurements", "passed"):
        assert run[key] == run_before[key], key
    assert run["trace"] is None
    for path in (f"/api/runs/{old}/trace", f"/api/runs/{old}/export?format=csv"):
        answer = api.call("GET", path, "viewer")
        assert answer.status_code == 410, answer.text
        assert str(directory) in answer.json()["detail"]
    assert api.call("GET", f"/api/runs/{recent}/trace", "viewer").status_code == 200
    assert api.ok("GET", f"/api/runs/{recent}", "viewer")["archived"] is None
    assert api.ok("GET", f"/api/runs/{queued['id']}", "viewer")["archived"] is None

    # a second pass finds nothing more to archive
    again = run_cli("runs", "archive", "--before", "2026-02-01", "--to", str(tmp_path),
                    "--database", str(api.engine.url.render_as_string(hide_password=False)))
    assert (again.code, again.out) == (0, "")
    assert "0 run(s) archived" in again.err


def test_a_bad_date_names_the_option(run_cli: Any, tmp_path: Path) -> None:
    result = run_cli("runs", "archive", "--before", "last week", "--to", str(tmp_path),
                     "--database", f"sqlite:///{tmp_path / 'x.db'}")
    assert result.code == 2 and "--before" in result.err and "'last week'" in result.err
    assert not list(tmp_path.iterdir())
