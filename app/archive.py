"""``trackbench runs archive``: move the traces of old runs out of the database.

Each run that ended before a date gets a directory ``DIR/run-<id>/`` with its full-rate trace as
MDF4 (``run-<id>.mf4``, app/api/exports.py's writer, with the run's metadata and record) and its
test report (``run-<id>-report.html``, app/report.py's, plots and Table 1 from the trace). Then,
in one transaction, its trace chunks are pruned and the run notes where it went
(``archive_path``, ``archived_at``); its record, measurements, verdict and events stay. The
files are written before anything is deleted, so an archive that stops half-way loses nothing
(the run is archived again on the next call).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from sqlalchemy import Engine, select
from sqlalchemy.orm import sessionmaker

from app.api.exports import export_meta, write_mf4
from app.api.reports import stored_run_report
from app.report import run_html
from app.storage import (
    FINAL_STATES,
    Run,
    current_revision,
    head_revision,
    make_engine,
    make_sessionmaker,
    prune_trace,
    session_scope,
    trace_info,
    utcnow,
)


@dataclass(frozen=True)
class Archived:
    """One archived run: where its files went and how many samples left the database."""

    run_id: int
    directory: Path
    files: tuple[Path, ...]
    samples: int


def parse_before(text: str) -> datetime:
    """``--before``: an ISO date or date-time; without a zone it is UTC. ValueError naming it."""
    try:
        moment = datetime.fromisoformat(text.strip())
    except ValueError:
        raise ValueError(f"--before: expected an ISO date (2027-01-31) or date-time "
                         f"(2027-01-31T12:00), got {text!r}") from None
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=UTC)


def runs_to_archive(sessions: sessionmaker, before: datetime) -> list[int]:
    """The ids of the runs that ended before ``before`` and are not archived yet."""
    with sessions() as session:
        return list(session.scalars(
            select(Run.id).where(Run.state.in_(list(FINAL_STATES)), Run.finished_at < before,
                                 Run.archive_path.is_(None)).order_by(Run.id)))


def archive_run(engine: Engine, sessions: sessionmaker, run_id: int, to: Path) -> Archived:
    """Write run ``run_id``'s MF4 and report under ``to``, then prune its trace."""
    directory = (to / f"run-{run_id}").resolve()
    directory.mkdir(parents=True, exist_ok=True)
    with session_scope(sessions) as session:
        run = session.get(Run, run_id)
        files = []
        try:
            info = trace_info(engine, run_id)
        except ValueError:  # a run that stopped before its first frame: a report only
            info = None
        if info is not None:
            files.append(directory / f"run-{run_id}.mf4")
            write_mf4(engine, run_id, files[-1], export_meta(run, info))
        files.append(directory / f"run-{run_id}-report.html")
        files[-1].write_text(run_html(stored_run_report(engine, run)), encoding="utf-8")
        samples = prune_trace(session, run_id)
        run = session.get(Run, run_id)
        run.archive_path, run.archived_at = str(directory), utcnow()
    return Archived(run_id, directory, tuple(files), samples)


def archive_runs(url: str, before: datetime, to: Path) -> list[Archived]:
    """Archive every run of the database at ``url`` that ended before ``before`` into ``to``.
    ValueError if the database is not at the newest schema."""
    if current_revision(url) != head_revision():
        raise ValueError(f"--database: the database is at revision {current_revision(url)}, "
                         f"not {head_revision()}: run `trackbench db upgrade` first")
    engine = make_engine(url)
    try:
        sessions = make_sessionmaker(engine)
        return [archive_run(engine, sessions, run_id, to)
                for run_id in runs_to_archive(sessions, before)]
    finally:
        engine.dispose()
