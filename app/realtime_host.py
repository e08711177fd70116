"""What the worker checks about its computer before a real-time run (docs/realtime.md).

A 1 kHz loop keeps its period only on a computer set up for it: a PREEMPT_RT kernel, the loop's
CPU isolated from the rest of the system (``isolcpus``/``nohz_full``), permission for
SCHED_FIFO and for locking memory, and the CPU frequency governor at ``performance``. None of
these is required to run (a laptop or a CI VM runs the same loop, later), so nothing here stops
a run: ``host_warnings`` lists what is missing, the worker logs each line as a warning and sends
them as ``start`` events of the run, so they stay with the run's record.

``HostFacts`` is read from /sys and /proc by ``read_host_facts``; ``host_warnings`` is a plain
function of it (tests give it made-up facts).
"""

from __future__ import annotations

import os
import platform
import resource
from dataclasses import dataclass
from pathlib import Path

_CAP_SYS_NICE, _CAP_IPC_LOCK = 23, 14  # capability bits (linux/capability.h)


@dataclass(frozen=True)
class HostFacts:
    kernel_version: str  # uname -v: "#1 SMP PREEMPT_RT ..." on a real-time kernel
    realtime_kernel: bool  # /sys/kernel/realtime is 1, or PREEMPT_RT in the version
    governors: dict[int, str]  # CPU -> scaling_governor; empty where cpufreq is not exposed
    isolated_cpus: frozenset[int]  # /sys/devices/system/cpu/isolated
    affinity: frozenset[int]  # the CPUs this process may run on
    can_fifo: bool  # root, CAP_SYS_NICE or an RLIMIT_RTPRIO above 0
    can_lock_memory: bool  # root, CAP_IPC_LOCK or an unlimited RLIMIT_MEMLOCK


def host_warnings(facts: HostFacts) -> list[str]:
    """One line per thing that will cost the loop its period on this computer."""
    out = []
    if not facts.realtime_kernel:
        out.append(f"kernel is not PREEMPT_RT ({facts.kernel_version!r}): expect wake-ups "
                   "hundreds of µs late under load")
    slow = sorted(cpu for cpu in facts.affinity if facts.governors.get(cpu, "performance")
                  != "performance")  # fmt: skip
    if slow:
        governors = sorted({facts.governors[cpu] for cpu in slow})
        out.append(f"CPU frequency governor {'/'.join(governors)} on CPU {_cpus(slow)}, not "
                   "performance: clock changes stretch the loop's cycles")
    if not facts.isolated_cpus:
        out.append("no isolated CPUs (isolcpus= on the kernel command line): the loop shares "
                   "its CPU with everything else")
    elif not facts.affinity <= facts.isolated_cpus:
        out.append(f"the worker may run on CPU {_cpus(facts.affinity - facts.isolated_cpus)}, "
                   f"outside the isolated CPU {_cpus(facts.isolated_cpus)}: start it with "
                   "taskset")
    if not facts.can_fifo:
        out.append("no permission for SCHED_FIFO (RLIMIT_RTPRIO 0, no CAP_SYS_NICE): the loop "
                   "runs at normal priority")
    if not facts.can_lock_memory:
        out.append("no permission to lock memory (RLIMIT_MEMLOCK, no CAP_IPC_LOCK): page faults "
                   "can stall the loop")
    return out


def read_host_facts(sys_root: Path = Path("/sys"), proc_root: Path = Path("/proc")) -> HostFacts:
    """This computer's facts (Linux; elsewhere most read as missing)."""
    version = platform.uname().version
    realtime = _read(sys_root / "kernel" / "realtime") == "1" or "PREEMPT_RT" in version
    cpu_dir = sys_root / "devices" / "system" / "cpu"
    governors = {}
    for path in cpu_dir.glob("cpu[0-9]*/cpufreq/scaling_governor"):
        governor = _read(path)
        if governor:
            governors[int(path.parent.parent.name[3:])] = governor
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()
    caps = _effective_capabilities(proc_root / "self" / "status")
    root = hasattr(os, "geteuid") and os.geteuid() == 0
    rtprio = _limit("RLIMIT_RTPRIO")
    memlock = _limit("RLIMIT_MEMLOCK")
    return HostFacts(
        kernel_version=version,
        realtime_kernel=realtime,
        governors=governors,
        isolated_cpus=frozenset(parse_cpu_list(_read(cpu_dir / "isolated"))),
        affinity=frozenset(affinity),
        can_fifo=root or bool(caps >> _CAP_SYS_NICE & 1) or rtprio != 0,
        can_lock_memory=(root or bool(caps >> _CAP_IPC_LOCK & 1)
                         or memlock == resource.RLIM_INFINITY),  # fmt: skip
    )


def parse_cpu_list(text: str) -> set[int]:
    """A kernel CPU list ("0-3,6") as a set; "" is empty."""
    cpus: set[int] = set()
    for part in text.replace("\n", "").split(","):
        if not part.strip():
            continue
        low, _, high = part.partition("-")
        cpus.update(range(int(low), int(high or low) + 1))
    return cpus


def _cpus(cpus: set[int] | frozenset[int] | list[int]) -> str:
    return ",".join(str(cpu) for cpu in sorted(cpus))


def _read(path: Path) -> str:
    try:
        return path.read_text().strip()
    except OSError:
        return ""


def _limit(name: str) -> int:
    """The soft limit ``resource.<name>`` (0 where the platform has none)."""
    which = getattr(resource, name, None)
    return 0 if which is None else resource.getrlimit(which)[0]


def _effective_capabilities(status: Path) -> int:
    for line in _read(status).splitlines():
        if line.startswith("CapEff:"):
            return int(line.split()[1], 16)
    return 0
