"""The performance benchmarks (``gcs bench``); not tests: they measure and report.

Each ``bench_<name>.py`` has ``NAME``, ``TITLE`` and ``run(ctx) -> BenchResult``;
:mod:`benchmarks.common` runs them, prints a table and writes ``<out>/<name>.json``.
See ``benchmarks/README.md``.
"""

from __future__ import annotations

#: The benchmarks in the order ``gcs bench`` runs them (their numbers in benchmarks/README.md).
NAMES: tuple[str, ...] = ("controllers", "pipeline", "jitter", "lockstep", "logging")
