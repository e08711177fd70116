"""Benchmark: numba's compile time for the steady-turn solver, uncached and from its cache.

Each measurement runs in a fresh interpreter with its own empty ``NUMBA_CACHE_DIR``, so the
project's ``__pycache__`` is neither used nor touched: the first process compiles everything
(what a fresh clone or CI pays once), the second loads the cache that the first one wrote (what
every later process pays). Times: the import of core.road_load, the first cold solve (the balance
and scipy's hybrid path) and the first warm solve (the compiled Broyden iteration).

Run from the repository root: ``.venv/bin/python -m bench.bench_compile``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

_PROBE = """
import json, time
t0 = time.perf_counter()
from core.params import PAPER_SOIL, PAPER_VEHICLE
from core.road_load import solve_steady_turn
t1 = time.perf_counter()
state = dict(slope=0.1, heading=0.2, speed=3.0, curvature=1 / 30)
cold = solve_steady_turn(PAPER_VEHICLE, PAPER_SOIL, **state)
t2 = time.perf_counter()
state["heading"] += 0.01
solve_steady_turn(PAPER_VEHICLE, PAPER_SOIL, initial=cold, **state)
t3 = time.perf_counter()
print(json.dumps(dict(imp=t1 - t0, cold=t2 - t1, warm=t3 - t2)))
"""


def probe(cache_dir: str) -> dict[str, float]:
    """Times (s) of one fresh interpreter using ``cache_dir`` as numba's cache."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    with tempfile.TemporaryDirectory() as cache_dir:
        runs = {"uncached (compiles)": probe(cache_dir), "cached (loads)": probe(cache_dir)}
    print(f"{'':20s} {'import s':>9} {'1st cold s':>11} {'1st warm s':>11} {'total s':>8}")
    for label, t in runs.items():
        total = t["imp"] + t["cold"] + t["warm"]
        print(f"{label:20s} {t['imp']:9.2f} {t['cold']:11.2f} {t['warm']:11.3f} {total:8.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
