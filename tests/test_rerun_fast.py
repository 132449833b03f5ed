"""The Rerun logging path (gcs.record.rerun_log): every tick's values read back from flight.rrd when the
writer flushes a dozen ticks at a time (120 Hz, batch_s 0.1 s), and malformed rows rejected and
counted. What logging costs per tick is measured by ``gcs bench logging`` (benchmarks/bench_logging.py).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from controllers import CHANNELS

RATE_HZ = 120.0
DT_S = 1.0 / RATE_HZ
SERIES = ("ref", "actual", "error", "cmd")


@dataclass
class Health:
    """The fields of gcs.core.fusion.SourceHealth that the dashboard reads."""

    name: str
    rate_hz: float
    age_s: float
    rejected: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class Tick:
    """One synthetic tick and what the recording must hold for it (ENU m, rad, m/s, rad/s)."""

    t_s: float
    ref_enu_m: tuple[float, float, float]
    ref_yaw_rad: float
    pos_enu_m: tuple[float, float, float] | None
    yaw_rad: float
    quat_enu_xyzw: tuple[float, float, float, float]
    u: dict[str, float]
    latency_ms: float
    overruns: int

    def expected(self, ch: str, series: str) -> float:
        ref = self.ref_yaw_rad if ch == "yaw" else self.ref_enu_m["xyz".index(ch)]
        if series == "ref":
            return ref
        if series == "cmd":
            return self.u[ch]
        if self.pos_enu_m is None:
            return math.nan
        actual = self.yaw_rad if ch == "yaw" else self.pos_enu_m["xyz".index(ch)]
        if series == "actual":
            return actual
        err = ref - actual
        return (err + math.pi) % (2.0 * math.pi) - math.pi if ch == "yaw" else err


def synthetic_ticks(n: int, *, missing: Callable[[int], bool] = lambda k: False,
                    no_latency: Callable[[int], bool] = lambda k: False) -> list[Tick]:
    """``n`` ticks at 120 Hz of a 1 m circle at 1 m height; the vehicle 2 cm east and yawing at 2 rad/s
    (so the yaw error wraps); ``missing(k)``: no pose at tick k; ``no_latency(k)``: NaN latency."""
    out = []
    for k in range(n):
        t = k * DT_S
        ref = (math.cos(0.5 * t), math.sin(0.5 * t), 1.0)
        yaw = 0.3 + 2.0 * t
        pos = None if missing(k) else (ref[0] + 0.02, ref[1], ref[2] - 0.01)
        out.append(Tick(t, ref, 0.5 * t, pos, yaw, (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)),
                        {"x": 0.1 * math.sin(t), "y": -0.1, "z": 0.01 * k, "yaw": 0.05},
                        math.nan if no_latency(k) else 0.4 + 0.001 * k, k // 100))
    return out


def feed(log: Any, ticks: list[Tick], *, per_flush: int | None = 12, health: list[Health] | None = None,
         wait: Callable[..., None] | None = None, combined: bool = False) -> None:
    """Feed ``log`` as the flight loop does (log_tick + log_loop every tick, log_health every 12th;
    ``combined``: the loop series passed to log_tick as ``loop=``).

    ``per_flush``: after every so many ticks wait (condition, deadline) until the writer has taken
    them, so that each flush holds that many ticks, as at 120 Hz with batch_s = per_flush / 120 s."""
    from gcs.core.fusion import FusedPose

    health = health or [Health("vicon", 120.0, 0.004, {"jump": 1}), Health("vrpn", 119.0, 0.005)]
    for k, tk in enumerate(ticks):
        pose = None if tk.pos_enu_m is None else FusedPose(
            t_s=tk.t_s, stamp_s=tk.t_s, pos_enu_m=np.array(tk.pos_enu_m), quat_enu_xyzw=np.array(tk.quat_enu_xyzw),
            yaw_rad=tk.yaw_rad, age_s=0.0, sources_used=(0,), seq=k)
        ref = SimpleNamespace(pos_enu_m=np.array(tk.ref_enu_m), yaw_rad=tk.ref_yaw_rad)
        if combined:
            log.log_tick(tk.t_s, pose, ref, tk.u, loop=(tk.latency_ms, tk.overruns))
        else:
            log.log_tick(tk.t_s, pose, ref, tk.u)
            log.log_loop(tk.t_s, tk.latency_ms, tk.overruns)
        if k % 12 == 0:
            log.log_health(tk.t_s, health)
        if per_flush and (k + 1) % per_flush == 0 and wait is not None:
            done = k + 1
            wait(lambda done=done: log.ticks_logged >= done or bool(getattr(log, "rejected", None)), 30.0,
                 f"the writer to take {done} ticks", poll_s=0.0005)


# --- reading the recording back -----------------------------------------------------------------


def entity_rows(path: Path) -> dict[str, dict[str, list[Any]]]:
    """Temporal rows per entity, sorted by flight time: {"flight_time": [ns], "wall_time": [ns], component: [..]}."""
    from gcs.record.rerun_log import read_rrd

    out: dict[str, dict[str, list[Any]]] = {}
    for chunk in read_rrd(path).stream():
        if chunk.is_static or chunk.entity_path == "/__properties":
            continue
        rb = chunk.to_record_batch()
        cols = out.setdefault(chunk.entity_path, {})
        for name in rb.schema.names:
            if name == "flight_time" or name == "wall_time" or ":" in name:
                values = rb.column(name).cast("int64").to_pylist() if name in ("flight_time", "wall_time") \
                    else rb.column(name).to_pylist()
                cols.setdefault(name, []).extend(values)
    for cols in out.values():
        order = np.argsort(np.asarray(cols["flight_time"]), kind="stable")
        for name in cols:
            cols[name] = [cols[name][i] for i in order]
    return out


def _same(got: list[float], want: list[float]) -> bool:
    g, w = np.asarray(got, dtype=np.float64), np.asarray(want, dtype=np.float64)
    return g.shape == w.shape and bool(np.all((np.isnan(g) & np.isnan(w)) | np.isclose(g, w, rtol=0, atol=1e-12)))


@pytest.mark.parametrize(("prefix", "pooled"), [("", False), ("vehicles/drone7", False), ("vehicles/drone8", True)])
def test_every_tick_reads_back_at_twelve_ticks_per_flush(tmp_path: Path, prefix: str, pooled: bool) -> None:
    """20 s at 120 Hz, a flush per 12 ticks (what batch_s 0.1 s gives): every value of every tick is in
    the file at its tick's flight time, the sparse entities only where they have data. The fleet
    vehicles pass their loop series with log_tick (``loop=``); one is flushed by a shared writer
    thread (gcs.record.writer_pool)."""
    from gcs.record import rerun_log
    from gcs.record.writer_pool import WriterPool
    from tests.helpers import wait_for

    n = 2400 if not prefix else 600
    ticks = synthetic_ticks(n, missing=lambda k: 500 <= k < 530 or k % 97 == 5, no_latency=lambda k: k % 6 == 1)
    path = tmp_path / "flight.rrd"
    pool = WriterPool("test-writers", duty=1.0) if pooled else None
    log = rerun_log.RerunLog(path, recording_id="fast", controller="hodfc", sources=["vicon", "vrpn"],
                             entity_prefix=prefix, batch_s=0.002, pool=pool)
    wall_open = time.time_ns()
    try:
        log.open()
        try:
            feed(log, ticks, per_flush=12, wait=wait_for, combined=bool(prefix))
        finally:
            log.close()
    finally:
        if pool is not None:
            pool.close()
    if pool is not None:
        assert pool.errors == []
    wall_closed = time.time_ns()
    assert log.errors == [] and log.failures == 0 and log.dropped == 0 and log.rejected == {}
    assert log.ticks_logged == n

    root = f"/{prefix}" if prefix else ""
    rows = entity_rows(path)
    t_ns = [round(tk.t_s * 1e9) for tk in ticks]
    for ch in CHANNELS:
        for s in SERIES:
            got = rows[f"{root}/channels/{ch}/{s}"]
            assert got["flight_time"] == t_ns, (ch, s)
            assert _same([v[0] for v in got["Scalars:scalars"]], [tk.expected(ch, s) for tk in ticks]), (ch, s)
    walls = rows[f"{root}/channels/z/ref"]["wall_time"]
    assert wall_open <= walls[0] and walls[-1] <= wall_closed and walls == sorted(walls)
    assert rows[f"{root}/loop/overruns"]["flight_time"] == t_ns
    assert [v[0] for v in rows[f"{root}/loop/overruns"]["Scalars:scalars"]] == [tk.overruns for tk in ticks]
    timed = [tk for tk in ticks if math.isfinite(tk.latency_ms)]
    lat = rows[f"{root}/loop/latency_ms"]
    assert lat["flight_time"] == [round(tk.t_s * 1e9) for tk in timed]
    assert _same([v[0] for v in lat["Scalars:scalars"]], [tk.latency_ms for tk in timed])

    posed = [tk for tk in ticks if tk.pos_enu_m is not None]
    posed_enu_m = [tk.pos_enu_m for tk in ticks if tk.pos_enu_m is not None]
    veh = rows[f"{root}/world/vehicle"]
    assert veh["flight_time"] == [round(tk.t_s * 1e9) for tk in posed]
    assert np.allclose([v[0] for v in veh["Transform3D:translation"]], posed_enu_m, atol=1e-6)
    assert np.allclose([v[0] for v in veh["Transform3D:quaternion"]], [tk.quat_enu_xyzw for tk in posed], atol=1e-6)

    # The reference marker at 10 Hz: the first tick, then the first tick at least 0.1 s after the last mark.
    marks, next_t = [], -math.inf
    for tk in ticks:
        if tk.t_s >= next_t:
            marks.append(tk)
            next_t = tk.t_s + 0.1
    ref_pt = rows[f"{root}/world/reference_point"]
    assert ref_pt["flight_time"] == [round(tk.t_s * 1e9) for tk in marks]
    assert np.allclose([v[0] for v in ref_pt["Points3D:positions"]], [tk.ref_enu_m for tk in marks], atol=1e-6)

    # The flown path: re-logged every 0.5 s of flight time, each strip the one before plus the new points,
    # the last one (written on close) holding the posed ticks decimated to 10 Hz.
    strips = rows[f"{root}/world/path/actual"]["LineStrips3D:strips"]
    assert len(strips) >= int(n * DT_S / 0.5)
    assert all(len(a[0]) <= len(b[0]) for a, b in zip(strips, strips[1:], strict=False))
    points: list[tuple[float, float, float]] = []
    next_t = -math.inf
    for tk, pos in zip(posed, posed_enu_m, strict=True):
        if tk.t_s >= next_t:
            points.append(pos)
            next_t = tk.t_s + 0.1
    assert np.allclose(strips[-1][0], points, atol=1e-6)

    health_t = [round(tk.t_s * 1e9) for k, tk in enumerate(ticks) if k % 12 == 0]
    for q, value in (("rate_hz", 120.0), ("age_ms", 4.0), ("rejected", 1.0)):
        got = rows[f"{root}/health/vicon/{q}"]
        assert got["flight_time"] == health_t
        assert _same([v[0] for v in got["Scalars:scalars"]], [value] * len(health_t))
    # Both timelines on every temporal chunk.
    assert all(set(cols) >= {"flight_time", "wall_time"} for cols in rows.values())


def test_malformed_rows_are_rejected_by_name_and_the_rest_kept(tmp_path: Path) -> None:
    from gcs.record import rerun_log

    ticks = synthetic_ticks(60)
    path = tmp_path / "flight.rrd"
    log = rerun_log.RerunLog(path, recording_id="bad", batch_s=0.002)
    log.open()
    try:
        feed(log, ticks[:30], per_flush=None)
        ref = SimpleNamespace(pos_enu_m=np.array([0.0, 0.0, 1.0]), yaw_rad=0.0)
        bad_pose = SimpleNamespace(pos_enu_m=("a", "b", "c"), quat_enu_xyzw=(0, 0, 0, 1), yaw_rad=0.0)
        log.log_tick(0.26, bad_pose, ref, {})             # not numbers
        log.log_tick(math.nan, None, ref, {})              # no flight time
        log.log_tick(0.27, None, SimpleNamespace(pos_enu_m=(1.0,), yaw_rad=0.0), {})  # no z: caught at once
        log.log_tick(0.28, None, ref, {"x": 0.1}, scalars={"battery_v": "low"})  # type: ignore[dict-item]
        log.log_loop(0.28, "slow", 0)  # type: ignore[arg-type]
        log.log_loop(math.inf, 1.0, 0)                     # no flight time
        log.log_tick(0.29, None, ref, {}, loop=(1.0,))  # type: ignore[arg-type]  # the tick kept, loop short
        log.log_tick(0.30, None, ref, {}, loop=5)  # type: ignore[arg-type]  # the tick kept, no loop tuple
        feed(log, ticks[30:], per_flush=None)
    finally:
        log.close()
    assert log.rejected == {"log_tick": 4, "log_loop": 4}, log.rejected
    assert len(log.errors) == 8 and all("bad input" in e for e in log.errors), log.errors
    assert log.failures == 0
    rows = entity_rows(path)
    assert len(rows["/channels/z/ref"]["flight_time"]) == 63  # 60 good ticks, the one with bad scalars, two loop
    assert round(0.28e9) in rows["/channels/x/cmd"]["flight_time"]
    assert "/telemetry/battery_v" not in rows
    assert len(rows["/loop/overruns"]["flight_time"]) == 60
    for cols in rows.values():
        for name, values in cols.items():
            if name.endswith("Scalars:scalars"):
                assert all(v is None or not math.isinf(v[0]) for v in values), name
