"""Benchmark 5: Rerun logging cost per tick, and the ground station's CPU share of one core at 120 Hz
for 1 and 50 vehicles.

* :class:`gcs.record.rerun_log.RerunLog` writing a file (viewer "none"), called as the flight loop calls it,
  paced at 120 Hz: ``log_tick`` every tick (the cost in the caller, per call), plus ``log_loop``
  every tick and ``log_health`` every 12th (the dashboard's loop and health series), and the
  background writer's time per tick (``RerunLog.write_s`` wall, ``write_cpu_s`` CPU: Arrow
  batches handed to Rerun), at ``batch_s`` 0.1 (the default) and 1.0 (a large fleet's); the
  caller's CPU also back to back (unpaced, as a fleet's vehicles are logged); and the whole
  process's CPU per tick (Rerun's own threads included) less that of the same feed into a log
  that keeps nothing;
* CPU share: ``gcs fly --sim --traj hover`` in real time (1 vehicle, mocap mode, 120 Hz); the user +
  system CPU time of the ground station process alone (all its threads; the plant is a separate
  child process) over its tracking phase (from the ``-> track`` event to ``track ->``), divided
  by the wall time of that phase.
* CPU share for many vehicles: one ``gcs fly`` process with a ``[[vehicle]]`` configuration flying
  1 and 50 stand-in vehicles (:func:`benchmarks.bench_pipeline.fleet_station_run`: scripted PX4-like
  vehicles on real MAVLink UDP and their pose streams at 120 Hz, served by this process; quick
  mode: 1 and 3), its CPU time over the window in which every vehicle tracks.
"""

from __future__ import annotations

import math
import subprocess
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from benchmarks.bench_pipeline import (
    FLEET_TRACK_S,
    QUICK_FLEET_TRACK_S,
    FleetRun,
    fleet_sizes,
    fleet_station_run,
    measurable_sizes,
    vehicles_text,
)
from benchmarks.common import BenchContext, BenchError, BenchResult, percentile, proc_cpu_s
from gcs.wire.ports import free_port

NAME = "logging"
TITLE = "Rerun logging per tick and the station's CPU share at 120 Hz (1 and 50 vehicles)"
RATE_HZ = 120.0


@dataclass(frozen=True)
class _Ref:
    pos_enu_m: tuple[float, float, float]
    yaw_rad: float


def _tick_inputs(k: int) -> tuple[float, Any, _Ref, dict[str, float]]:
    """Tick ``k``'s flight time, fused pose, reference and commands: a circle at 1 m, turning."""
    from gcs.core.fusion import FusedPose

    t = k / RATE_HZ
    pose = FusedPose(t, t, np.array([math.sin(0.4 * t), math.cos(0.4 * t), 1.0]),
                     np.array([0.0, 0.0, math.sin(0.1 * t), math.cos(0.1 * t)]), 0.2 * t, 0.004, (0,), k)
    return t, pose, _Ref((math.sin(0.4 * t), math.cos(0.4 * t), 1.0), 0.2 * t), {"x": 0.1, "y": -0.1, "z": 0.0,
                                                                                  "yaw": 0.01}


def rerun_costs(ctx: BenchContext, ticks: int, tag: str, *, batch_s: float = 0.1, paced: bool = True,
                log: Any = None) -> dict[str, Any]:
    """Per-call costs of the RerunLog calls of a tick, fed as the flight loop feeds them (s), the
    writer's wall and CPU time per tick (s) and the process's CPU time per tick over the feed and
    the close (s; Rerun's own threads included). ``paced``: real time at 120 Hz (a lone vehicle's
    loop sleeps between ticks); else back to back (a fleet's vehicles are logged one after the
    other). ``log``: a stand-in with RerunLog's calls, for the feed's own cost."""
    from gcs.core.config import load_config
    from gcs.core.fusion import Fusion
    from gcs.record.rerun_log import RerunLog

    cfg = load_config(None, {})
    health = Fusion(cfg.sources, cfg.fusion).health(0.0)
    if log is None:
        log = RerunLog(ctx.work_dir / f"bench-{tag}.rrd", mode="none", recording_id=f"bench-{tag}",
                       controller="hodfc", sources=[s.label for s in cfg.sources], compact_on_close=False,
                       batch_s=batch_s)
    log.open()
    tick_s, tick_cpu_s, other_s = [], [], []
    nxt = time.monotonic()
    p0 = time.process_time()
    try:
        for k in range(ticks):
            t, pose, ref, u = _tick_inputs(k)
            t0, c0 = time.perf_counter(), time.thread_time()
            log.log_tick(t, pose, ref, u, scalars={"latency_ms": 1.0})
            t1 = time.perf_counter()
            log.log_loop(t, 1.0, 0)
            c1 = time.thread_time()
            if k % 12 == 0:
                log.log_health(t, health)
            t2 = time.perf_counter()
            tick_s.append(t1 - t0)
            tick_cpu_s.append(c1 - c0)
            other_s.append(t2 - t1)
            if paced:
                nxt += 1.0 / RATE_HZ
                delay = nxt - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
    finally:
        log.close()
    process_s = (time.process_time() - p0) / ticks
    if log.dropped or log.failures:
        raise BenchError(f"RerunLog dropped {log.dropped} items, {log.failures} write failures: {log.errors[-1:]}")
    n = max(1, log.ticks_logged)
    return {"log_tick": tick_s, "log_tick_loop_cpu": tick_cpu_s, "others": other_s, "process_per_tick": process_s,
            "writer_per_tick": log.write_s / n, "writer_cpu_per_tick": log.write_cpu_s / n}


class _NullLog:
    """RerunLog's calls, keeping nothing: what feeding a log costs by itself."""

    dropped = failures = 0
    errors: list[str] = []
    write_s = write_cpu_s = 0.0

    def __init__(self) -> None:
        self.ticks_logged = 0

    def open(self) -> None:
        pass

    def log_tick(self, *_args: Any, **_kwargs: Any) -> None:
        self.ticks_logged += 1

    def log_loop(self, *_args: Any) -> None:
        pass

    def log_health(self, *_args: Any) -> None:
        pass

    def close(self) -> None:
        pass


def cpu_share(ctx: BenchContext, track_s: float, tag: str) -> dict[str, float]:
    """CPU share of one core of ``gcs fly`` (its own process) over the tracking phase of a real-time hover."""
    record = ctx.work_dir / f"fly-{tag}"
    cmd = [ctx.python, "-m", "gcs", "fly", "--sim", "--controller", "hodfc", "--traj", "hover",
           "--duration", f"{track_s:g}", "--mavlink", f"udpin:127.0.0.1:{free_port('udp')}",
           "--zenoh-connect", f"tcp/127.0.0.1:{free_port('tcp')}", "--viewer", "none",
           "--record", str(record), "--disturb-endpoint", "none"]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, env=ctx.env())
    marks: dict[str, tuple[float, float]] = {}

    def watch() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            if "track" not in line:
                continue
            key = "start" if "-> track" in line else "end" if "track ->" in line else None
            if key is not None and key not in marks:
                try:
                    marks[key] = (time.monotonic(), proc_cpu_s(proc.pid))
                except OSError:  # the process is gone
                    pass

    reader = threading.Thread(target=watch, name="fly-stderr", daemon=True)
    reader.start()
    try:
        proc.wait(timeout=track_s + 240.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)
        raise BenchError("gcs fly --sim (real time) did not finish in time") from None
    finally:
        reader.join(5.0)
        if proc.stderr is not None:
            proc.stderr.close()
    if proc.returncode != 0:
        raise BenchError(f"gcs fly --sim exited {proc.returncode}")
    if "start" not in marks or "end" not in marks:
        raise BenchError("did not see the tracking phase start and end in gcs fly's event log")
    (w0, c0), (w1, c1) = marks["start"], marks["end"]
    return {"share": (c1 - c0) / (w1 - w0), "wall_s": w1 - w0, "cpu_s": c1 - c0}


def run(ctx: BenchContext) -> BenchResult:
    res = BenchResult(NAME, TITLE)
    ticks = 240 if ctx.quick else 1200
    track_s = 2.0 if ctx.quick else 20.0
    costs = [rerun_costs(ctx, ticks, str(rep)) for rep in range(ctx.repeats)]
    slow = [rerun_costs(ctx, ticks, f"{rep}-1s", batch_s=1.0) for rep in range(ctx.repeats)]
    burst = [rerun_costs(ctx, ticks, f"{rep}-burst", paced=False) for rep in range(ctx.repeats)]
    feed = [rerun_costs(ctx, ticks, f"{rep}-null", log=_NullLog()) for rep in range(ctx.repeats)]
    shares = [cpu_share(ctx, track_s, str(rep)) for rep in range(ctx.repeats)]
    for label, q in (("p50", 50.0), ("p99", 99.0)):
        res.add("RerunLog.log_tick (caller)", label, "µs", [percentile(c["log_tick"], q) * 1e6 for c in costs])
    res.add("RerunLog.log_tick (caller)", "mean", "µs", [float(np.mean(c["log_tick"])) * 1e6 for c in costs])
    res.add("RerunLog.log_loop + log_health/12 (caller)", "mean", "µs",
            [float(np.mean(c["others"])) * 1e6 for c in costs])
    res.add("RerunLog.log_tick + log_loop (caller)", "CPU per tick, real time", "µs",
            [float(np.mean(c["log_tick_loop_cpu"])) * 1e6 for c in costs])
    res.add("RerunLog.log_tick + log_loop (caller)", "CPU per tick, back to back", "µs",
            [float(np.mean(c["log_tick_loop_cpu"])) * 1e6 for c in burst])
    res.add("RerunLog writer thread", "per tick", "µs", [c["writer_per_tick"] * 1e6 for c in costs])
    for batch, runs in (("0.1", costs), ("1.0", slow)):
        res.add(f"RerunLog writer thread, batch_s {batch}", "CPU per tick", "µs",
                [c["writer_cpu_per_tick"] * 1e6 for c in runs])
        res.add(f"RerunLog, batch_s {batch}, the whole process less the feed", "CPU per tick", "µs",
                [(c["process_per_tick"] - f["process_per_tick"]) * 1e6 for c, f in zip(runs, feed, strict=True)])
    total = [float(np.mean(c["log_tick"]) + np.mean(c["others"]) + c["writer_per_tick"]) for c in costs]
    res.add("Rerun logging, all of it", "share of one core at 120 Hz", "%", [100 * v * RATE_HZ for v in total])
    cpu = res.add("gcs fly --sim, hover, tracking phase", "CPU share of one core", "%",
                  [100 * s["share"] for s in shares])
    res.add("gcs fly --sim, hover, tracking phase", "CPU per tick", "µs",
            [1e6 * s["share"] / RATE_HZ for s in shares])
    res.notes.append(f"{ticks} ticks paced at 120 Hz per RerunLog run (batch_s 0.1 unless said; back to back: "
                     f"unpaced); 'the whole process less the feed': process CPU over the feed and the close, "
                     f"Rerun's own threads included, less the same feed into a log that keeps nothing; the CPU "
                     f"share over {track_s:g} s of tracking (the ground station process only; the plant is its "
                     f"child, not counted); {ctx.repeats} repeats")
    res.notes.append(f"gcs fly --sim's CPU share, best run: {cpu.best:.1f} % of one core (no target is set "
                     "for it)")
    fleet_cpu(ctx, res)
    return res


def fleet_cpu(ctx: BenchContext, res: BenchResult) -> None:
    """CPU share of one ``gcs fly`` process flying the stand-in fleets (the smallest and the largest size)."""
    asked = fleet_sizes(ctx.quick)
    sizes, refused = measurable_sizes(sorted({min(asked), max(asked)}))
    for n, why in refused.items():
        res.notes.append(f"CPU share with {vehicles_text(n)} (stand-in): NOT MEASURED: {why}")
    track_s = QUICK_FLEET_TRACK_S if ctx.quick else FLEET_TRACK_S
    for n in sizes:
        runs: list[FleetRun] = []
        for rep in range(ctx.repeats):
            try:
                runs.append(fleet_station_run(ctx, n, track_s, f"cpu-{n}-{rep}"))
            except BenchError as exc:  # said; the other repeats still count
                res.notes.append(f"CPU share with {vehicles_text(n)} (stand-in), repeat {rep + 1}: NOT MEASURED: {exc}")
        if not runs:
            continue
        case = f"gcs fly, {n} stand-in vehicle{'s' if n > 1 else ''}, tracking phase"
        share = res.add(case, "CPU share of one core", "%", [100 * r.cpu_share for r in runs])
        # Per setpoint actually sent: a station that falls behind sends fewer than 120 a second.
        res.add(case, "CPU per setpoint sent (all vehicles)", "µs",
                [1e6 * r.cpu_share / (n * r.mean_rate_hz) if r.mean_rate_hz > 0 else math.nan for r in runs])
        res.add(case, "mean setpoint rate per vehicle", "Hz", [r.mean_rate_hz for r in runs], better="higher")
        res.add(case, "slowest vehicle's setpoint rate", "Hz", [r.min_rate_hz for r in runs], better="higher")
        windows = "; ".join(f"{r.window_s:.1f} s of {r.window}" for r in runs)
        res.notes.append(f"{vehicles_text(n)} (stand-in): {share.best:.0f} % of one core (over 100 %: more than one core, "
                         f"the station's threads and Zenoh's); windows: {windows}; vehicles completed "
                         f"{', '.join(str(r.completed) for r in runs)} of {n}")
    res.notes.append(f"stand-in fleets of {' and '.join(str(n) for n in sizes)} vehicles"
                     + (" (quick mode: 3 instead of 50)" if ctx.quick else "")
                     + f", a hover tracked {track_s:g} s; vehicles and poses served by this measuring process, "
                     "which is not counted")
