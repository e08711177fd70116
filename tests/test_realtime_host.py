"""The worker's check of its computer before a real-time run (app/realtime_host.py)."""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import pytest

from app.realtime_host import HostFacts, host_warnings, parse_cpu_list, read_host_facts

pytestmark = pytest.mark.unit

READY = HostFacts(
    kernel_version="#1 SMP PREEMPT_RT", realtime_kernel=True,
    governors={0: "powersave", 2: "performance", 3: "performance"},
    isolated_cpus=frozenset({2, 3}), affinity=frozenset({2, 3}),
    can_fifo=True, can_lock_memory=True,
)  # fmt: skip


def test_a_computer_set_up_for_real_time_gives_no_warning():
    # CPU 0's governor does not matter: the worker does not run there
    assert host_warnings(READY) == []


def test_each_missing_piece_is_one_warning_that_names_it():
    cases = {
        "PREEMPT_RT": replace(READY, realtime_kernel=False, kernel_version="#1 SMP"),
        "governor powersave on CPU 3": replace(READY, governors={2: "performance",
                                                                 3: "powersave"}),
        "no isolated CPUs": replace(READY, isolated_cpus=frozenset()),
        "may run on CPU 0,1, outside the isolated CPU 2,3": replace(
            READY, affinity=frozenset({0, 1, 2, 3}), governors={}),  # no cpufreq: not judged
        "SCHED_FIFO": replace(READY, can_fifo=False),
        "lock memory": replace(READY, can_lock_memory=False),
    }
    for words, facts in cases.items():
        warnings = host_warnings(facts)
        assert len(warnings) == 1 and words in warnings[0], (words, warnings)


def test_cpu_lists_as_the_kernel_writes_them():
    assert parse_cpu_list("") == set()
    assert parse_cpu_list("0-3,6\n") == {0, 1, 2, 3, 6}
    assert parse_cpu_list("5") == {5}


def test_facts_are_read_from_sys(tmp_path: Path):
    cpu = tmp_path / "devices" / "system" / "cpu"
    for n, governor in ((0, "schedutil"), (1, "performance")):
        (cpu / f"cpu{n}" / "cpufreq").mkdir(parents=True)
        (cpu / f"cpu{n}" / "cpufreq" / "scaling_governor").write_text(governor + "\n")
    (cpu / "isolated").write_text("1\n")
    (tmp_path / "kernel").mkdir()
    (tmp_path / "kernel" / "realtime").write_text("1\n")
    facts = read_host_facts(sys_root=tmp_path, proc_root=tmp_path / "no-proc")
    assert facts.realtime_kernel and facts.isolated_cpus == {1}
    assert facts.governors == {0: "schedutil", 1: "performance"}
    assert facts.affinity == frozenset(os.sched_getaffinity(0))
