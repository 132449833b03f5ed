"""Benchmark 1: controller step cost, µs per 120 Hz tick.

* scalar: the four channel laws (z, yaw, x, y) of one vehicle, ``update`` + ``applied`` each,
  as ``gcs.core.control.ControlCore`` drives them; and ``ControlCore.step`` itself (laws + limits +
  geofence), the ground station's per-tick control cost;
* batched: ``controllers.batch`` for N = 1, 10, 50 vehicles x 4 channels in one call;
* fusion: ``gcs.core.fusion.Fusion`` per vehicle per pose (CDR decode, checks, fuse), so that the
  target "controller + fusion for 50 vehicles under 10 % of the 8.33 ms period" can be read as
  batched control of 50 + 50 x one vehicle's fusion.

Figures are CPU time of the calling thread (``time.thread_time``) per call. Inputs are sinusoidal references and noisy measurements precomputed for every tick; the step
length is the fixed 1/120 s of a steady loop (the laws' discretisation caches hit, as in flight).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from benchmarks.common import BenchContext, BenchResult, Target
from controllers import CHANNELS

NAME = "controllers"
TITLE = "controller step, µs per 120 Hz tick (4 channels per vehicle)"
LAWS = ("hodfc", "pid", "adrc")
VEHICLES = (1, 10, 50)
PERIOD_S = 1.0 / 120.0


def _signals(ticks: int, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(ticks, n, 4) references and measurements (m, rad) of n vehicles flying the paper's circle."""
    rng = np.random.default_rng(seed)
    t = np.arange(ticks)[:, None] * PERIOD_S + np.arange(n)[None, :] * 0.7
    ref = np.stack([1.0 + 0.0 * t, 0.25 * np.sin(0.5 * t), 1.8 * np.sin(0.4 * t), 1.8 * np.cos(0.4 * t)], axis=2)
    meas = ref + rng.normal(0.0, 0.002, ref.shape)
    return ref, meas


def _time_per_call(step: Callable[[int], None], ticks: int, warmup: int) -> float:
    """CPU seconds of this thread per call of ``step(k)`` over ``ticks`` calls, after ``warmup``
    untimed ones. CPU time rather than wall time: the calls are pure computation, and other
    processes on the machine then inflate the figure much less (they still share caches)."""
    for k in range(warmup):
        step(k)
    t0 = time.thread_time()
    for k in range(warmup, warmup + ticks):
        step(k)
    return (time.thread_time() - t0) / ticks


def scalar_tick_us(law: str, ticks: int, warmup: int = 200) -> float:
    from controllers import make_law

    laws = [make_law(law, ch) for ch in CHANNELS]
    ref, meas = _signals(ticks + warmup, 1)
    r, m = ref[:, 0, :].tolist(), meas[:, 0, :].tolist()

    def step(k: int) -> None:
        rk, mk = r[k], m[k]
        for j, lw in enumerate(laws):
            u = lw.update(rk[j], mk[j], PERIOD_S)
            lw.applied(max(-1.0, min(1.0, u)))

    return _time_per_call(step, ticks, warmup) * 1e6


def control_core_tick_us(law: str, ticks: int, warmup: int = 200) -> float:
    from gcs.core.config import load_config
    from gcs.core.control import ControlCore, RefPose

    cfg = load_config(None, {"controller": law})
    core = ControlCore.build(law, cfg.gains_for(law), cfg.limits, cfg.geofence)
    ref, meas = _signals(ticks + warmup, 1)
    r, m = ref[:, 0, :].tolist(), meas[:, 0, :].tolist()

    def step(k: int) -> None:
        rk, mk = r[k], m[k]
        core.step(RefPose((rk[2], rk[3], rk[0]), rk[1]), (mk[2], mk[3], mk[0]), mk[1], PERIOD_S)

    return _time_per_call(step, ticks, warmup) * 1e6


def batch_tick_us(law: str, n: int, ticks: int, warmup: int = 200) -> float:
    from controllers.batch import make_batch

    batch = make_batch(law, n)
    ref, meas = _signals(ticks + warmup, n)

    def step(k: int) -> None:
        u = batch.update(ref[k], meas[k], PERIOD_S)
        batch.applied(np.clip(u, -1.0, 1.0))

    return _time_per_call(step, ticks, warmup) * 1e6


def fusion_pose_us(ticks: int, warmup: int = 200) -> float:
    """One vehicle, one source: ``add_sample`` (decode, checks) + ``fuse`` per pose, µs."""
    from gcs.core.config import load_config
    from gcs.core.fusion import Fusion
    from gcs.wire import cdr

    cfg = load_config(None, {})
    fusion = Fusion(cfg.sources, cfg.fusion)
    ref, meas = _signals(ticks + warmup, 1)
    payloads = []
    for k in range(ticks + warmup):
        z, yaw, x, y = meas[k, 0]
        payloads.append(cdr.encode_pose_stamped(k * PERIOD_S, (x, y, z), (0.0, 0.0, math.sin(yaw / 2),
                                                                          math.cos(yaw / 2))))

    def step(k: int) -> None:
        t = k * PERIOD_S
        fusion.add_sample(0, t, payloads[k])
        fusion.fuse(t)

    return _time_per_call(step, ticks, warmup) * 1e6


def run(ctx: BenchContext) -> BenchResult:
    res = BenchResult(NAME, TITLE)
    ticks = 300 if ctx.quick else 3000
    for law in LAWS:
        res.add(f"{law} scalar, 4 laws", "per tick", "µs", [scalar_tick_us(law, ticks) for _ in range(ctx.repeats)])
    for law in LAWS:
        res.add(f"{law} ControlCore.step (gcs fly)", "per tick", "µs",
                [control_core_tick_us(law, ticks) for _ in range(ctx.repeats)])
    for law in LAWS:
        for n in VEHICLES:
            runs = [batch_tick_us(law, n, ticks) for _ in range(ctx.repeats)]
            res.add(f"{law} batched N={n}", "per tick", "µs", runs)
            res.add(f"{law} batched N={n}", "per vehicle", "µs", [v / n for v in runs])
    fusion = res.add("fusion, 1 vehicle 1 source", "per pose", "µs",
                     [fusion_pose_us(ticks) for _ in range(ctx.repeats)])
    ctrl50 = res.find("hodfc batched N=50", "per tick")
    total = ctrl50.best + 50 * fusion.best
    res.add("hodfc batched N=50 + 50 x fusion", "per tick", "µs", [total])
    res.targets.append(Target("controller + fusion, 50 vehicles (HODFC)", total, 0.1 * PERIOD_S * 1e6, "µs",
                              note="batched control of 50 + 50 x one vehicle's fusion"))
    scalar50 = 50 * res.find("hodfc scalar, 4 laws", "per tick").best + 50 * fusion.best
    res.notes.append(f"50 vehicles with the scalar laws instead: {scalar50:,.0f} µs per tick "
                     f"({100 * scalar50 / (PERIOD_S * 1e6):.0f} % of the period)")
    res.notes.append(f"{ticks} ticks per run at dt = 1/120 s, {ctx.repeats} runs; CPU time per tick of the "
                     "calling thread; best = lowest")
    return res
