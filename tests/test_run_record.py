"""The run record: what ran, where, on what files, from which exact spec."""

from __future__ import annotations

import hashlib
import os
import subprocess
from pathlib import Path

import pytest

from app import __version__, run_record
from app.storage.profiles import spec_hash
from core.profiles import preset
from drivers.can.protocol import DEFAULT_DBC, DEFAULT_EDS

pytestmark = pytest.mark.integration


def test_a_can_bench_record_hashes_its_files_and_the_exact_spec(tmp_path: Path) -> None:
    eds = tmp_path / "drive.eds"
    eds.write_bytes(b"[DeviceInfo]\nVendorName=test\n")
    spec = preset("ramp-steering").to_dict()
    record = run_record.build(bench={"name": "rig 1", "kind": "can", "config": {"eds": str(eds)}},
                              profile_spec=spec, profile_version=3, operator="alice",
                              realtime=True)
    files = record["bench"]["files"]
    assert files["eds"] == {"path": str(eds), "sha256": hashlib.sha256(eds.read_bytes())
                            .hexdigest()}
    assert files["dbc"]["sha256"] == hashlib.sha256(DEFAULT_DBC.read_bytes()).hexdigest()
    assert record["profile"] == {"name": "ramp-steering", "version": 3,
                                 "spec_sha256": spec_hash(spec)}
    assert record["worker"] == {"host": os.uname().nodename, "pid": os.getpid()}
    assert (record["operator"], record["clock"], record["seed"]) == ("alice", "real time", 0)
    assert record["software"]["version"] == __version__
    changed = run_record.build(bench={"name": "rig 1", "kind": "can", "config": {}},
                               profile_spec={**spec, "seed": 1}, profile_version=3,
                               operator=None, realtime=False)
    assert changed["profile"]["spec_sha256"] != record["profile"]["spec_sha256"]
    assert changed["bench"]["files"]["eds"]["path"] == str(DEFAULT_EDS)


def test_an_emulated_bench_has_no_files_and_the_commit_is_the_checkouts() -> None:
    record = run_record.build(bench={"name": "emulated", "kind": "emulated"},
                              profile_spec=preset("straight").to_dict(), profile_version=None,
                              operator=None, realtime=False)
    assert record["bench"]["files"] == {} and record["clock"] == "virtual"
    head = None  # not a checkout (an unpacked source tree): no commit to name
    if (run_record.REPOSITORY / ".git").exists():
        head = subprocess.run(["git", "-C", str(run_record.REPOSITORY), "rev-parse", "HEAD"],
                              capture_output=True, text=True, check=True).stdout.strip()
    assert record["software"]["git_commit"] == head
    lines = run_record.as_text(record).splitlines()
    assert "bench.name: emulated" in lines and "clock: virtual" in lines
    assert f"software.git_commit: {head or 'null'}" in lines
