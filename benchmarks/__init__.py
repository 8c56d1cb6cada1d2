"""Benchmarks (BENCHMARKS.md).  Those that import another benchmark module run from the repository
root as ``python -m benchmarks.NAME``; the others also as ``python benchmarks/NAME.py``."""
