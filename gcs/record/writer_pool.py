"""One background thread flushing many writers in turn (a fleet's recorders, its Rerun logs).

Alone, a flight's :class:`gcs.record.recorder.FlightRecorder` and :class:`gcs.record.rerun_log.RerunLog` each
have a writer thread. Fifty vehicles in one process would be a hundred threads waking 10 to 20
times a second each, all contending for one GIL with the control loop: measured with 50 stand-in
vehicles, those wake-ups and the GIL hand-overs cost more than the flushing itself. A
:class:`WriterPool` runs every writer's ``flush`` on one thread, each when it is due, and caps
the thread's share of the CPU (``duty``): after a flush that took ``d`` seconds it rests
``d * (1 / duty - 1)``, so the writers together never take more than ``duty`` of a core from the
control loop; when they would need more, each writer is flushed less often (a recorder's file
lags further behind; a Rerun log's bounded queue drops and counts what it cannot take).

``flush()`` returns when it wants to be called next (s from now). Writers are independent: one
that raises is counted in ``errors`` and called again after its interval.
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

#: The writers' share of one core at most (the rest is the control loop's).
DEFAULT_DUTY = 0.3


@dataclass
class _Writer:
    name: str
    flush: Callable[[], float]
    interval_s: float
    flushes: int = 0
    busy_s: float = 0.0
    errors: list[str] = field(default_factory=list)


class WriterPool:
    """See the module docstring. :meth:`add` a writer, :meth:`remove` it (waits for a flush of it
    that is running), :meth:`close` the pool (idempotent; writers still added are not flushed
    again: their owners flush once more as they close)."""

    def __init__(self, name: str = "writers", *, duty: float = DEFAULT_DUTY) -> None:
        if not 0.0 < duty <= 1.0:
            raise ValueError(f"duty = {duty}: must be in (0, 1]")
        self.name = name
        self.duty = duty
        self._cond = threading.Condition()
        self._heap: list[tuple[float, int]] = []
        self._writers: dict[int, _Writer] = {}
        self._ids = itertools.count()
        self._busy: int | None = None
        self._stop = False
        self._thread: threading.Thread | None = None
        #: Time spent in flushes, s (all writers).
        self.busy_s = 0.0
        self.errors: list[str] = []

    def start(self) -> WriterPool:
        with self._cond:
            if self._thread is None and not self._stop:
                self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
                self._thread.start()
        return self

    def add(self, name: str, flush: Callable[[], float], interval_s: float) -> int:
        """Register ``flush`` (first call ``interval_s`` from now); returns its id for :meth:`remove`."""
        with self._cond:
            wid = next(self._ids)
            self._writers[wid] = _Writer(name, flush, float(interval_s))
            heapq.heappush(self._heap, (time.monotonic() + float(interval_s), wid))
            self._cond.notify_all()
        self.start()
        return wid

    def remove(self, wid: int) -> None:
        """Unregister a writer; returns once no flush of it is running (it is never called again)."""
        with self._cond:
            self._writers.pop(wid, None)
            while self._busy == wid:
                self._cond.wait(0.1)

    def close(self, timeout_s: float = 30.0) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)

    def _next(self, *, wait: bool) -> tuple[int, _Writer] | None:
        """The next due writer (with ``wait``: waits for one), or None (none due, or stopping)."""
        with self._cond:
            while not self._stop:
                while self._heap and self._heap[0][1] not in self._writers:
                    heapq.heappop(self._heap)
                now = time.monotonic()
                if self._heap and self._heap[0][0] <= now:
                    _, wid = heapq.heappop(self._heap)
                    self._busy = wid
                    return wid, self._writers[wid]
                if not wait:
                    return None
                self._cond.wait(self._heap[0][0] - now if self._heap else None)
            return None

    def _run(self) -> None:
        while True:
            nxt = self._next(wait=True)
            if nxt is None:
                return
            # Every writer due now, back to back, then one rest: a wake-up per flush (a fleet's
            # 100 writers) costs more than the flushes' own GIL hand-overs.
            took = 0.0
            while nxt is not None:
                took += self._flush(*nxt)
                nxt = self._next(wait=False)
            with self._cond:
                # The duty cap: rest in proportion to the work just done (woken early only to stop).
                until = time.monotonic() + took * (1.0 / self.duty - 1.0)
                while not self._stop and (left := until - time.monotonic()) > 0.0:
                    self._cond.wait(left)

    def _flush(self, wid: int, w: _Writer) -> float:
        """One writer's flush (marked busy by _next); rescheduled after its interval. Seconds taken."""
        started = time.perf_counter()
        try:
            interval = float(w.flush())
        except Exception as exc:  # one writer's failure is its own; the others go on
            interval = w.interval_s
            msg = f"{w.name}: {type(exc).__name__}: {exc}"
            if len(w.errors) < 20:
                w.errors.append(msg)
            if len(self.errors) < 100:
                self.errors.append(msg)
        took = time.perf_counter() - started
        w.flushes += 1
        w.busy_s += took
        self.busy_s += took
        with self._cond:
            self._busy = None
            if wid in self._writers:
                heapq.heappush(self._heap, (time.monotonic() + max(interval, 0.0), wid))
            self._cond.notify_all()
        return took
