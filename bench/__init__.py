"""Benchmarks and reference models (not part of the installed package)."""
