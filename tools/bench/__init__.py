"""Benchmarks of issue 10, each figure against its baseline in the same process tree (never a test).

    python -m tools.bench [--json] [--quick] [--only NAME ...]

See `tools.bench.__main__` for what each row measures.
"""
