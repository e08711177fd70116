"""trackbench app: processes, persistence and the network (server, scheduler, worker, CLI)."""

import os

# The one place the package version is written; pyproject.toml reads it from here.
__version__ = "0.1.0"

# The models' linear algebra is 3×3, so a threaded BLAS gains nothing; OpenBLAS's worker thread
# busy-waits for ~0.1 s after each call (measured: 10 % more CPU per headless run), on a core a
# real-time loop's I/O threads need. Only takes effect if numpy is not loaded yet; a value the
# user set is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
