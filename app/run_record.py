"""The run record (OpenHTF's TestRecord is the model): what ran, where, on what, by whom, when.

A record is a plain JSON dict:

- ``software``: ``{"name", "version", "git_commit"}`` (the commit only when run from a checkout),
- ``worker``: ``{"host", "pid"}`` of the process that ran the loop,
- ``bench``: ``{"name", "kind", "config", "files"}``, ``files`` the SHA-256 of each EDS/DBC file
  the bench uses (``{"eds": {"path", "sha256"}, ...}``),
- ``profile``: ``{"name", "version", "spec_sha256"}`` (the hash of the exact spec that ran),
- ``chamber``: the environmental chamber, ``{"emulated", "map", "map_sha256"}`` and for a real
  one ``host``, ``port``, ``unit`` (None: the run had none; app/chamber_run.py),
- ``operator``, ``queued_at``, ``started_at``, ``finished_at`` (ISO 8601, UTC), ``clock``
  (``"real time"`` or ``"virtual"``) and ``seed``.

The server stores the part known at the start with the run (``Run.record``) and fills in the
times from the run's columns when it hands the record out (``for_run``).
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
from datetime import datetime
from functools import lru_cache
from pathlib import Path
from typing import Any

import app
from app.chamber_run import chamber_record

REPOSITORY = Path(__file__).resolve().parent.parent
CAN_KINDS = ("can", "emulated-can")


@lru_cache(maxsize=1)
def git_commit() -> str | None:
    """The checkout's HEAD commit, or None when not run from a git checkout."""
    if not (REPOSITORY / ".git").exists():
        return None
    try:
        done = subprocess.run(["git", "-C", str(REPOSITORY), "rev-parse", "HEAD"],
                              capture_output=True, text=True, timeout=5, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() or None


def software() -> dict[str, Any]:
    return {"name": "trackbench", "version": app.__version__, "git_commit": git_commit()}


def this_worker() -> dict[str, Any]:
    return {"host": os.uname().nodename, "pid": os.getpid()}


def file_hash(path: str | Path) -> dict[str, Any]:
    """``{"path", "sha256"}`` of a file (sha256 None if it cannot be read)."""
    try:
        digest: str | None = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except (OSError, TypeError, ValueError):  # unreadable, or not a path: the record says so
        digest = None
    return {"path": str(path), "sha256": digest}


def bench_files(kind: str, config: dict[str, Any]) -> dict[str, Any]:
    """The EDS and DBC files a CAN bench uses (its config's, else the shipped defaults)."""
    if kind not in CAN_KINDS:
        return {}
    from drivers.can.protocol import DEFAULT_DBC, DEFAULT_EDS

    return {"eds": file_hash(config.get("eds") or DEFAULT_EDS),
            "dbc": file_hash(config.get("dbc") or DEFAULT_DBC)}


def spec_sha256(spec: dict[str, Any]) -> str:
    """SHA-256 of the canonical JSON of a profile spec (as app.storage.profiles.spec_hash)."""
    text = json.dumps(spec, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _utc(moment: datetime | None) -> str | None:
    return moment.isoformat() if moment is not None else None


def build(
    *,
    bench: dict[str, Any],
    profile_spec: dict[str, Any],
    profile_version: int | None,
    operator: str | None,
    realtime: bool,
    worker: dict[str, Any] | None = None,
    queued_at: datetime | None = None,
    started_at: datetime | None = None,
    finished_at: datetime | None = None,
) -> dict[str, Any]:
    """A run record. ``bench``: ``{"name", "kind", "config"}``; ``worker`` defaults to this
    process."""
    kind, config = bench.get("kind", "emulated"), dict(bench.get("config") or {})
    return {
        "software": software(),
        "worker": dict(worker) if worker else this_worker(),
        "bench": {"name": bench.get("name"), "kind": kind, "config": config,
                  "files": bench_files(kind, config)},
        "chamber": chamber_record(config, profile_spec, realtime),
        "profile": {"name": profile_spec.get("name"), "version": profile_version,
                    "spec_sha256": spec_sha256(profile_spec)},
        "operator": operator,
        "queued_at": _utc(queued_at),
        "started_at": _utc(started_at),
        "finished_at": _utc(finished_at),
        "clock": "real time" if realtime else "virtual",
        "seed": profile_spec.get("seed", 0),
    }


def at_start(run: Any, worker_info: dict[str, Any] | None) -> dict[str, Any]:
    """The record of a stored run (app.storage.models.Run) as it starts on its bench."""
    worker = None
    if worker_info and "host" in worker_info:
        worker = {"host": worker_info.get("host"), "pid": worker_info.get("pid")}
    return build(
        bench={"name": run.bench.name, "kind": run.bench.kind, "config": run.bench.config},
        profile_spec=dict(run.profile_version.spec),
        profile_version=run.profile_version.version,
        operator=run.created_by.name if run.created_by else None,
        realtime=bool(run.realtime),
        worker=worker or {"host": None, "pid": None},
        queued_at=run.created_at,
        started_at=run.started_at,
    )


def for_run(run: Any) -> dict[str, Any] | None:
    """A stored run's record with its times from the run's columns (None before it started)."""
    record = getattr(run, "record", None)
    if not record:
        return None
    return {**record, "queued_at": _utc(run.created_at), "started_at": _utc(run.started_at),
            "finished_at": _utc(run.finished_at)}


def as_text(record: dict[str, Any]) -> str:
    """The record as ``key: value`` lines (nested keys dotted), for file headers."""
    lines: list[str] = []

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, dict) and value:
            for key, inner in value.items():
                walk(f"{prefix}.{key}" if prefix else str(key), inner)
        else:
            lines.append(f"{prefix}: {json.dumps(value) if not isinstance(value, str) else value}")

    walk("", record)
    return "\n".join(lines)
