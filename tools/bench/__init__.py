"""Benchmarks of issue 10, each figure against its baseline in the same process tree (never a test).

    python -m tools.bench [--json] [--quick] [--only NAME ...]        # in-process speed (targets 3, 4)
    python -m tools.bench.realtime [--json] [--duration S] [--repeat N]  # real-time baselines (target 5)

See `tools.bench.__main__` and `tools.bench.realtime` for what each row measures.
"""
