"""Benchmark 3: timer jitter of the fixed-rate loop mode at 120 Hz, idle and with the other core loaded.

The loop is ``gcs fly``'s own timer mode: ``gcs.runtime.flight.Flight._wait_timer`` (``next += period``
on ``time.monotonic``, waiting on the flight's input queue with a timeout, skipping ahead when
more than a period behind), called on a real :class:`gcs.runtime.flight.Flight` built from the default
configuration with ``loop.mode = "timer"`` — the same code path, not a copy. Each tick does the
work of a tick's control step (``ControlCore.step`` with HODFC) so the loop is not empty.

Figures: the deviation of each interval between tick starts from the period,
``|t_k - t_{k-1} - 1/120 s|`` (p50 / p99 / max), and the lateness of each tick start behind its
schedule. "Loaded": one process spinning (``python -m benchmarks.peers busy``) to occupy the
other core of a 2-core machine. Both cases are measured again with the loop thread under
SCHED_FIFO (``os.sched_setscheduler``, priority 10) where the OS permits it: the timer's
lateness is then the kernel's wake-up latency, whatever else the machine runs.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from benchmarks.common import BenchContext, BenchResult, Helper, Target, busy_between, cpu_times, percentile

NAME = "jitter"
TITLE = "fixed-rate 120 Hz loop (gcs fly timer mode): deviation from the period"
RATE_HZ = 120.0
FIFO_PRIORITY = 10


def timer_run(seconds: float, record_dir: Path) -> dict[str, list[float]]:
    """Run ``gcs fly``'s timer loop for ``seconds``; interval deviations and lateness, s."""
    from gcs.core.config import load_config
    from gcs.core.control import ControlCore, RefPose
    from gcs.runtime.flight import Flight

    cfg = load_config(None, {"loop.mode": "timer", "loop.rate_hz": RATE_HZ, "trajectory.name": "hover"})
    flight = Flight(cfg, record_dir=record_dir)
    core = ControlCore.build("hodfc", cfg.gains_for("hodfc"), cfg.limits, cfg.geofence)
    period = 1.0 / RATE_HZ
    n = max(2, round(seconds * RATE_HZ))
    starts: list[float] = []
    late: list[float] = []
    flight._mono0 = time.monotonic()
    flight._next_timer_mono = time.monotonic() + period
    deadline = time.monotonic() + seconds + 5.0  # bounded even if ticks stop coming
    cpu0 = cpu_times()
    k = 0
    while len(starts) < n and time.monotonic() < deadline:
        scheduled = flight._next_timer_mono
        now = flight._wait_timer()
        if now is None:
            continue
        start = flight._mono0 + now
        starts.append(start)
        late.append(start - scheduled)
        k += 1
        t = k * period
        core.step(RefPose((math.sin(0.4 * t), math.cos(0.4 * t), 1.0), 0.0),
                  (math.sin(0.4 * t), math.cos(0.4 * t), 0.99), 0.0, period)
    busy = busy_between(cpu0, cpu_times())
    intervals = np.diff(np.asarray(starts))
    return {"deviation": np.abs(intervals - period).tolist(), "late": late, "overruns": [float(flight._overruns)],
            "busy": [busy]}


@contextmanager
def fifo_priority(priority: int = FIFO_PRIORITY) -> Iterator[bool]:
    """This thread under SCHED_FIFO at ``priority`` (True) while inside, if the OS permits it
    (Linux, root or CAP_SYS_NICE); False and unchanged otherwise. Restored on the way out."""
    if not hasattr(os, "sched_setscheduler"):
        yield False
        return
    try:
        old_policy, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError):
        yield False
        return
    try:
        yield True
    finally:
        os.sched_setscheduler(0, old_policy, old_param)


def run(ctx: BenchContext) -> BenchResult:
    res = BenchResult(NAME, TITLE)
    seconds = 1.0 if ctx.quick else 10.0
    fifo = f"SCHED_FIFO {FIFO_PRIORITY}"
    cases: dict[str, list[dict[str, list[float]]]] = {"idle": [], "other core loaded": [], f"idle, {fifo}": [],
                                                       f"other core loaded, {fifo}": []}
    permitted = True
    for rep in range(ctx.repeats):
        cases["idle"].append(timer_run(seconds, ctx.work_dir / f"idle{rep}"))
        with fifo_priority() as ok:
            permitted = permitted and ok
            if ok:
                cases[f"idle, {fifo}"].append(timer_run(seconds, ctx.work_dir / f"fifo{rep}"))
        busy_cmd = [ctx.python, "-m", "benchmarks.peers", "busy", "--seconds", str(2 * seconds + 30.0)]
        # The spinner starts (at normal priority) before this thread changes its own.
        with Helper(busy_cmd, "busy ready", ctx, name=f"busy{rep}"):
            time.sleep(0.2)  # let the spinner reach its core
            cases["other core loaded"].append(timer_run(seconds, ctx.work_dir / f"loaded{rep}"))
            with fifo_priority() as ok:
                if ok:
                    cases[f"other core loaded, {fifo}"].append(timer_run(seconds, ctx.work_dir / f"lfifo{rep}"))
    if not permitted:
        cases = {k: v for k, v in cases.items() if v}
        res.notes.append("SCHED_FIFO was not permitted here (needs root or CAP_SYS_NICE): those cases are left out")
    for case, runs in cases.items():
        for key, label in (("deviation", "|interval - period|"), ("late", "start behind schedule")):
            for q, name in ((50, "p50"), (99, "p99")):
                res.add(case, f"{label} {name}", "ms", [percentile(r[key], q) * 1e3 for r in runs])
            res.add(case, f"{label} max", "ms", [max(r[key]) * 1e3 for r in runs])
        res.add(case, "overruns", "ticks", [r["overruns"][0] for r in runs])
        # Both cores' busy share during the run: this loop and the spinner are at most ~50 %;
        # anything above is other work on the machine.
        res.add(case, "machine busy during the run", "%", [100 * r["busy"][0] for r in runs])
    p99 = res.find("idle", "|interval - period| p99")
    res.targets.append(Target("timer jitter p99, idle", p99.best, 0.2, "ms"))
    if f"idle, {fifo}" in cases:
        fp99 = res.find(f"idle, {fifo}", "|interval - period| p99")
        res.targets.append(Target(f"timer jitter p99, idle, {fifo}", fp99.best, 0.2, "ms",
                                  note="the loop thread at real-time priority, as a lab machine would run it"))
    res.notes.append(f"{round(seconds * RATE_HZ)} ticks per run, {ctx.repeats} runs; Flight._wait_timer of "
                     f"gcs/runtime/flight.py, Python {sys.version.split()[0]}; 'idle' shares the machine with whatever "
                     "else runs (see the load average)")
    return res
