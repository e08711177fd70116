"""The reference traces of tests/test_loop_reference.py: headless preset runs recorded with the
loop as it was before the compiled upper step (issue 18), recorded again with the code just
before the compiled lower-layer periods after a venv reinstall moved a last bit (see
tests/test_loop_reference.py), kept small (every STRIDE-th row plus each channel's sum over the
whole run). Regenerate only on a deliberate change of behaviour, with the code before it:
``.venv/bin/python -m tests.trace_reference``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.bench_interface import VirtualClock
from core.loop import TRACE_COLUMNS, run_loop
from core.profiles import preset
from drivers.profile_bench import emulated_bench_for

REFERENCE_FILE = Path(__file__).parent / "data" / "loop_reference.npz"
REFERENCE_PRESETS = ("ramp-steering", "delay-disturbance")
STRIDE = 97  # rows kept: a stride prime to the 10-period upper step samples every phase of it


def record(name: str) -> tuple[np.ndarray, np.ndarray]:
    """(every STRIDE-th row, the column sums) of a headless run of preset ``name``."""
    profile = preset(name)
    clock = VirtualClock()
    result = run_loop(profile, emulated_bench_for(profile, clock), clock)
    table = np.column_stack([result.trace[column] for column in TRACE_COLUMNS])
    return table[::STRIDE], table.sum(axis=0)


def main() -> None:
    arrays = {}
    for name in REFERENCE_PRESETS:
        arrays[f"{name}/rows"], arrays[f"{name}/sums"] = record(name)
    np.savez_compressed(REFERENCE_FILE, columns=np.array(TRACE_COLUMNS), **arrays)
    print(f"wrote {REFERENCE_FILE} ({REFERENCE_FILE.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
