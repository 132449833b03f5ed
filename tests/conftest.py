"""Suite-wide hygiene: every test closes the files, pipes and sockets it opens.

A pipe or file left open is closed by the garbage collector whenever it next runs, which is usually
during some *later* test; with ``filterwarnings = error`` that later test then fails at random with
a ``ResourceWarning`` (seen in CI as ``PytestUnraisableExceptionWarning: Exception ignored in:
<_io.FileIO ...>``). :func:`_collect_what_the_test_left_open` runs the collector at the end of each
test, so a leak fails the test that leaked it, by name. Run with ``PYTHONTRACEMALLOC=20`` to get
where each leaked object was opened in the failure message.
"""

from __future__ import annotations

import gc
import tracemalloc
import warnings
from collections.abc import Iterator

import pytest


def _where_opened(source: object) -> str:
    if source is None or not tracemalloc.is_tracing():
        return "  (run with PYTHONTRACEMALLOC=20 to see where it was opened)"
    tb = tracemalloc.get_object_traceback(source)
    if tb is None:
        return "  (opened before tracing started)"
    return "\n".join("  " + line for line in tb.format())


def collect_leaked_files() -> list[str]:
    """Run the garbage collector; one text per file or socket it had to close (with where it was
    opened, when tracemalloc is on)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ResourceWarning)
        gc.collect()
    return [f"{w.message}\n{_where_opened(w.source)}" for w in caught if issubclass(w.category, ResourceWarning)]


@pytest.fixture(autouse=True)
def _collect_what_the_test_left_open() -> Iterator[None]:
    yield
    leaks = collect_leaked_files()
    if leaks:
        pytest.fail(f"the test left {len(leaks)} file(s) or socket(s) open (closed by the garbage collector):\n"
                    + "\n".join(leaks), pytrace=False)
