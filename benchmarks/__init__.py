"""The performance benchmarks of issue 8 (``gcs bench``); not tests: they measure and report.

Each ``bench_<name>.py`` has ``NAME``, ``TITLE`` and ``run(ctx) -> BenchResult``;
:mod:`benchmarks.common` runs them, prints a table and writes ``<out>/<name>.json``.
See ``benchmarks/README.md``.
"""

from __future__ import annotations

#: The benchmarks in the order ``gcs bench`` runs them (issue 8's numbering).
NAMES: tuple[str, ...] = ("controllers", "pipeline", "jitter", "lockstep", "logging")
