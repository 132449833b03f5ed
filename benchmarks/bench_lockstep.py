"""Benchmark 4: lockstep SITL speed, simulated seconds per wall second, for the paper's 100 s circle.

* real transports: ``gcs fly --sim --lockstep --traj circle --duration 100`` as a subprocess
  (plant in its own process, Zenoh + MAVLink on 127.0.0.1); the figure is metrics.json's
  ``loop.speedup`` (sim time over wall time of the flight loop, take-off to landing);
* in-process: :func:`gcs.experiment.inprocess.fly_inprocess`, the same plant, fusion and control
  laws in one process without transports (tracking only);
* the transport ceiling, measured in the same run: a bare Python ping-pong (publish a
  PoseStamped on Zenoh, a separate process decodes it and answers one
  SET_POSITION_TARGET_LOCAL_NED over UDP, wait for it), ceiling = period / round trip.
"""

from __future__ import annotations

import json
import math
import statistics
import subprocess
import time

from benchmarks import transport
from benchmarks.common import BenchContext, BenchError, BenchResult, Target
from gcs.wire.ports import free_port

NAME = "lockstep"
TITLE = "lockstep SITL speed (sim s per wall s), circle, HODFC"
RATE_HZ = 120.0


def lockstep_flight(ctx: BenchContext, duration_s: float, tag: str) -> dict[str, float]:
    """One ``gcs fly --sim --lockstep`` circle; metrics.json's loop figures plus the process wall time."""
    record = ctx.work_dir / f"fly-{tag}"
    cmd = [ctx.python, "-m", "gcs", "fly", "--sim", "--lockstep", "--controller", "hodfc", "--traj", "circle",
           "--duration", f"{duration_s:g}", "--mavlink", f"udpin:127.0.0.1:{free_port('udp')}",
           "--zenoh-connect", f"tcp/127.0.0.1:{free_port('tcp')}", "--viewer", "none",
           "--record", str(record), "--quiet"]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=ctx.env(), stdin=subprocess.DEVNULL)
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        raise BenchError(f"gcs fly --sim --lockstep exited {proc.returncode}: {proc.stderr.strip()[-400:]}")
    loop = json.loads((record / "metrics.json").read_text(encoding="utf-8"))["loop"]
    return {"speedup": float(loop["speedup"]), "sim_s": float(loop["sim_time_s"]),
            "loop_wall_s": float(loop["wall_time_s"]), "process_wall_s": wall,
            "sync_miss": float(loop.get("lockstep_sync_miss", 0)), "overruns": float(loop.get("overruns", 0))}


def inprocess_flight(duration_s: float) -> dict[str, float]:
    from gcs.core.config import load_config
    from gcs.experiment.inprocess import fly_inprocess

    cfg = load_config(None, {"controller": "hodfc", "trajectory.name": "circle"})
    r = fly_inprocess(cfg, duration_s=duration_s)
    return {"speedup": r.speedup, "sim_s": r.sim_time_s, "wall_s": r.wall_time_s,
            "step_us": 1e6 * r.wall_time_s / r.steps}


def run(ctx: BenchContext) -> BenchResult:
    res = BenchResult(NAME, TITLE)
    duration = 5.0 if ctx.quick else 100.0
    pings = 300 if ctx.quick else 3000
    rtt_mean, rtt_p50, ceilings, lock, inproc = [], [], [], [], []
    for rep in range(ctx.repeats):
        with transport.echo_transport(ctx) as tr:
            rtts = transport.ping_pong(tr, pings)
        rtt_mean.append(statistics.fmean(rtts))
        rtt_p50.append(statistics.median(rtts))
        ceilings.append(transport.ceiling_speedup(rtt_mean[-1], RATE_HZ))
        lock.append(lockstep_flight(ctx, duration, str(rep)))
        inproc.append(inprocess_flight(duration))
    res.add("transport ping-pong (Zenoh pose -> UDP setpoint)", "round trip mean", "ms",
            [v * 1e3 for v in rtt_mean])
    res.add("transport ping-pong (Zenoh pose -> UDP setpoint)", "round trip p50", "ms", [v * 1e3 for v in rtt_p50])
    ceiling = res.add("transport ceiling", "period / round trip", "x real time", ceilings, better="higher")
    real = res.add("gcs fly --sim --lockstep (real transports)", "sim s / wall s", "x real time",
                   [r["speedup"] for r in lock], better="higher")
    res.add("gcs fly --sim --lockstep (real transports)", "wall per 120 Hz step", "ms",
            [1e3 / (RATE_HZ * r["speedup"]) for r in lock])
    res.add("gcs fly --sim --lockstep (real transports)", "sim time flown", "s", [r["sim_s"] for r in lock])
    res.add("gcs fly --sim --lockstep (real transports)", "process wall time", "s",
            [r["process_wall_s"] for r in lock])
    res.add("gcs fly --sim --lockstep (real transports)", "lockstep sync misses", "count",
            [r["sync_miss"] for r in lock])
    ratios = [r["speedup"] / c if c > 0 else math.nan for r, c in zip(lock, ceilings, strict=True)]
    ratio = res.add("real transports / ceiling (same repeat)", "ratio", "%", [100 * v for v in ratios],
                    better="higher")
    inp = res.add("in-process (gcs.experiment.inprocess, no transports)", "sim s / wall s", "x real time",
                  [r["speedup"] for r in inproc], better="higher")
    res.add("in-process (gcs.experiment.inprocess, no transports)", "wall per 120 Hz step", "ms",
            [r["step_us"] / 1e3 for r in inproc])
    res.targets.append(Target("lockstep with real transports / transport ceiling", ratio.best, 60.0, "%", kind="min",
                              note=f"{real.best:.1f}x of a {ceiling.best:.1f}x ceiling"))
    res.targets.append(Target("in-process speed", inp.best, 100.0, "x real time", kind="min"))
    res.notes.append(f"circle for {duration:g} s of tracking (the flight also takes off, approaches and lands); "
                     f"{pings} ping-pongs per ceiling; {ctx.repeats} repeats, each with its own ceiling")
    return res
