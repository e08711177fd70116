"""Benchmarks and reference models (not part of the installed package)."""

import os

# as app/__init__.py: no busy-waiting BLAS thread beside the code being timed
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
