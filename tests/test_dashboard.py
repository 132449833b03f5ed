"""The live dashboard's stream (gcs.record.rerun_log) and layout (gcs.record.dashboard), read back from flight.rrd.

A flight is fed to a real RerunLog the way the loop feeds it (log_tick and log_loop every tick at
120 Hz, log_health every 12th tick, events, geofence, reference path); the file is read back with
rerun's chunk API and checked entity by entity: sample counts, timelines, values, styles and the
blueprint stored in it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rerun.chunk import RrdReader

from controllers import CHANNELS
from gcs.core.fusion import FusedPose
from gcs.core.trajectories import make_trajectory
from gcs.record import dashboard
from gcs.record.rerun_log import MAX_QUEUED, RerunLog

RATE_HZ = 120.0
DT = 1.0 / RATE_HZ
SERIES = ("ref", "actual", "error", "cmd")


@dataclass
class Health:
    """The fields of gcs.core.fusion.SourceHealth that the dashboard reads."""

    name: str
    rate_hz: float
    age_s: float
    rejected: dict[str, int] = field(default_factory=dict)


def poses(n: int, without_pose: set[int] | None = None) -> Iterator[tuple[float, FusedPose | None, Any]]:
    traj = make_trajectory("circle")
    for k in range(n):
        t = k * DT
        ref = traj.sample(t)
        yaw = 0.3
        pose = None if without_pose and k in without_pose else FusedPose(
            t_s=t, stamp_s=t, pos_enu_m=ref.pos_enu_m + np.array([0.02, -0.01, 0.005]),
            quat_enu_xyzw=np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]), yaw_rad=yaw, age_s=0.0,
            sources_used=(0,), seq=k)
        yield t, pose, ref


def temporal_rows(path: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for chunk in RrdReader(path).store().stream():
        if not chunk.is_static:
            counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts


def columns(path: Path, entity: str, component: str, *, static: bool | None = None) -> list[Any]:
    """Every value of one component of one entity, in file order (static rows, temporal rows or both)."""
    out: list[Any] = []
    for chunk in RrdReader(path).store().stream():
        if chunk.entity_path != entity or (static is not None and chunk.is_static != static):
            continue
        rb = chunk.to_record_batch()
        for name in rb.schema.names:
            if name.endswith(component):
                out += rb.column(name).to_pylist()
    return out


def fly_fake(path: Path, n: int, *, missing: set[int] | None = None, controller: str = "hodfc",
             sources: tuple[str, ...] = ("vicon", "vrpn_mocap/drone1/pose")) -> tuple[RerunLog, float]:
    """Feed a RerunLog like the flight loop does; returns it (closed) and the caller's cost in s."""
    log = RerunLog(path, recording_id=f"dash-{controller}", controller=controller, sources=sources,
                   recording_name=f"{controller} circle (test)", batch_s=0.05)
    log.open()
    cost = 0.0
    try:
        log.log_reference_path(make_trajectory("circle").path(n * DT))
        log.log_geofence((-3.0, -3.0, 0.0), (3.0, 3.0, 2.5))
        log.log_event(-3.0, "connection", "heartbeat from system 1 (px4)")
        log.log_event(-1.0, "failsafe", "mocap lost")
        for k, (t, pose, ref) in enumerate(poses(n, missing)):
            started = time.perf_counter()
            log.log_tick(t, pose, ref, {"x": 0.1, "y": -0.1, "z": 0.02, "yaw": 0.0})
            log.log_loop(t, math.nan if k % 4 == 3 else 0.4, k // 100)
            if k % 12 == 0:
                log.log_health(t, [Health(sources[0], 120.0, 0.004, {"jump": k // 120}),
                                   Health(sources[1], 0.0, math.inf)])
            cost += time.perf_counter() - started
        log.log_event(1.0, "disturbance", "impulse z -0.4 m/s")
    finally:
        log.close()
    return log, cost


def test_stream_reads_back_entity_by_entity(tmp_path: Path) -> None:
    path = tmp_path / "flight.rrd"
    n, missing = 600, {10, 11, 12}
    log, cost = fly_fake(path, n, missing=missing)
    assert log.errors == [] and log.failures == 0 and log.dropped == 0
    print(f"\nRerun logging cost at {RATE_HZ:g} Hz: {cost / n * 1e6:.1f} us per tick in the control loop "
          f"(log_tick + log_loop, log_health every 12th tick); {log.write_s / n * 1e6:.1f} us per tick "
          "in the writer thread")

    counts = temporal_rows(path)
    for ch in CHANNELS:
        for s in SERIES:
            assert counts[f"/channels/{ch}/{s}"] == n, (ch, s)
    assert counts["/world/vehicle"] == n - len(missing)
    assert counts["/loop/overruns"] == n
    assert counts["/loop/latency_ms"] == n - n // 4  # NaN latency (no new pose) is not plotted
    health_calls = len(range(0, n, 12))
    for q in ("rate_hz", "age_ms", "rejected"):
        assert counts[f"/health/vicon/{q}"] == health_calls
    # A source never heard from has a rate (0) and a rejection count, but no age to plot.
    assert counts["/health/vrpn_mocap_drone1_pose/rate_hz"] == health_calls
    assert "/health/vrpn_mocap_drone1_pose/age_ms" not in counts
    assert counts["/events"] == 3
    assert 1 <= counts["/world/reference_point"] <= n * 10 / RATE_HZ + 1  # decimated to 10 Hz
    # The flown path is re-logged every 0.5 s of flight time, however the ticks were batched.
    assert counts["/world/path/actual"] >= int(n * DT / 0.5) - 1

    # Both timelines on every temporal chunk.
    for chunk in RrdReader(path).store().stream():
        if not chunk.is_static and chunk.entity_path != "/__properties":
            assert set(chunk.timeline_names) >= {"flight_time", "wall_time"}, chunk.entity_path

    # Values: error = ref - actual; health in the documented units; the event text and level.
    errs = [v[0] for v in columns(path, "/channels/x/error", "Scalars:scalars")]
    assert sum(math.isnan(e) for e in errs) == len(missing)
    assert [e for e in errs if not math.isnan(e)] == pytest.approx([-0.02] * (n - len(missing)))
    ages = [v[0] for v in columns(path, "/health/vicon/age_ms", "Scalars:scalars")]
    assert ages == pytest.approx([4.0] * health_calls)
    assert [v[0] for v in columns(path, "/health/vicon/rejected", "Scalars:scalars")][-1] == (n - 1) // 12 * 12 // 120
    texts = [v[0] for v in columns(path, "/events", "TextLog:text")]
    levels = [v[0] for v in columns(path, "/events", "TextLog:level")]
    assert texts == ["connection: heartbeat from system 1 (px4)", "failsafe: mocap lost",
                     "disturbance: impulse z -0.4 m/s"]
    assert levels == ["INFO", "WARN", "WARN"]


def test_static_world_and_styles(tmp_path: Path) -> None:
    path = tmp_path / "flight.rrd"
    fly_fake(path, 120, controller="pid")
    # The geofence box as configured (ENU m), the reference path as planned.
    assert columns(path, "/world/geofence", "Boxes3D:centers") == [[[0.0, 0.0, 1.25]]]
    assert columns(path, "/world/geofence", "Boxes3D:half_sizes") == [[[3.0, 3.0, 1.25]]]
    strip = columns(path, "/world/path/reference", "LineStrips3D:strips")[0][0]
    assert len(strip) > 10 and max(abs(p[2] - 1.0) for p in strip) < 1e-6
    # The vehicle: body axes, heading arrow along body +x, a body box — children of its transform.
    assert columns(path, "/world/vehicle/heading", "Arrows3D:vectors", static=True) == [
        [[pytest.approx(0.35), 0.0, 0.0]]]
    assert columns(path, "/world/vehicle/axes", "TransformAxes3D:axis_length", static=True)
    assert columns(path, "/world/vehicle/body", "Boxes3D:half_sizes", static=True)
    # Series styles: grey reference, the controller's colour for the flight's own series; names fixed.
    def rgba(rgb: tuple[int, int, int]) -> int:
        return (rgb[0] << 24) | (rgb[1] << 16) | (rgb[2] << 8) | 0xFF

    ref_colors = [c for c in columns(path, "/channels/z/ref", "SeriesLines:colors") if c is not None]
    act_colors = [c for c in columns(path, "/channels/z/actual", "SeriesLines:colors") if c is not None]
    assert ref_colors == [[rgba(dashboard.REFERENCE_COLOR)]]
    assert act_colors == [[rgba(dashboard.CONTROLLER_COLORS["pid"])]]
    names = [c for c in columns(path, "/channels/yaw/cmd", "SeriesLines:names") if c is not None]
    assert names == [["u_yaw pid"]]
    assert dashboard.controller_color("hodfc") != dashboard.controller_color("pid")
    health_names = columns(path, "/health/vrpn_mocap_drone1_pose/rate_hz", "SeriesLines:names", static=True)
    assert health_names == [["vrpn_mocap/drone1/pose"]]


def _views(path: Path) -> dict[str, dict[str, Any]]:
    """The blueprint's views stored in a .rrd/.rbl: uuid -> class, name, origin, queries."""
    reader = RrdReader(path)
    assert reader.blueprints(), f"{path} holds no blueprint"
    views: dict[str, dict[str, Any]] = {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        bits = chunk.entity_path.strip("/").split("/")
        if bits[0] != "view":
            continue
        v = views.setdefault(bits[1], {"queries": []})
        rb = chunk.to_record_batch()
        for name in rb.schema.names:
            if ":" not in name:  # the index columns
                continue
            vals = [x for x in rb.column(name).to_pylist() if x]
            if not vals:
                continue
            if name.endswith("ViewBlueprint:class_identifier"):
                v["class"] = vals[-1][0]
            elif name.endswith("ViewBlueprint:display_name"):
                v["name"] = vals[-1][0]
            elif name.endswith("ViewBlueprint:space_origin"):
                v["origin"] = vals[-1][0]
            elif name.endswith("ViewContents:query"):
                v["queries"] = vals[-1]
    return views


def _shown(entity: str, view: dict[str, Any]) -> bool:
    """Whether the view's contents include ``entity`` (the ``+ path`` / ``+ path/**`` rules used here)."""
    origin = view.get("origin", "/").rstrip("/")
    shown = False
    for q in view["queries"] or ["+ $origin/**"]:
        sign, rule = q.split(" ", 1) if " " in q else ("+", q)
        rule = rule.replace("$origin", origin) or "/"
        hit = entity == rule or (rule.endswith("/**") and (entity + "/").startswith(rule[:-2]))
        if hit:
            shown = sign == "+"
    return shown


def test_blueprint_in_the_file_shows_every_documented_entity(tmp_path: Path) -> None:
    path = tmp_path / "flight.rrd"
    fly_fake(path, 60, sources=("vicon", "optitrack"))
    views = _views(path)  # the blueprint sent on the stream survived the compaction on close
    by_name = {v.get("name"): v for v in views.values()}
    assert by_name["3D (ENU, m)"]["class"] == "3D" and by_name["events"]["class"] == "TextLog"
    for ch, title, cmd_title in dashboard.CHANNEL_TITLES:
        assert _shown(f"/channels/{ch}/ref", by_name[f"{title}: reference vs actual"])
        assert _shown(f"/channels/{ch}/actual", by_name[f"{title}: reference vs actual"])
        assert not _shown(f"/channels/{ch}/error", by_name[f"{title}: reference vs actual"])
        assert _shown(f"/channels/{ch}/cmd", by_name[cmd_title])
    assert _shown("/health/optitrack/age_ms", by_name["pose age [ms]"])
    assert not _shown("/health/optitrack/age_ms", by_name["mocap rate [Hz]"])
    # Every entity of the recording but the extra telemetry appears in some view; overlays
    # (one level down per run) too.
    entities = {str(p) for p in RrdReader(path).store().schema().entity_paths()}
    assert entities
    for e in entities:
        if e.startswith(("/telemetry", "/__properties")):
            continue
        for probe in (e, e + "/b_pid") if not e.startswith("/world") else (e,):
            assert any(_shown(probe, v) for v in views.values()), f"{probe} is in no view of the dashboard"
    assert len(views) == 3 * 4 + 3 + 2 + 2  # channels, health, loop, 3D + events


def test_blueprint_without_sources_has_one_health_view() -> None:
    import rerun.blueprint as rrb

    bp = dashboard.make_blueprint()
    assert isinstance(bp, rrb.Blueprint)
    assert dashboard.entity_part("vrpn_mocap/drone1/pose") == "vrpn_mocap_drone1_pose"
    assert dashboard.entity_part("///") == "source"
    assert dashboard.sources_in(["/health/a/rate_hz", "/health/b/age_ms/a_hodfc", "/health/a/age_ms",
                                 "/loop/latency_ms"]) == ["a", "b"]


def test_bad_input_is_counted_never_raised(tmp_path: Path) -> None:
    log = RerunLog(tmp_path / "f.rrd")
    log.log_health(0.0, [Health("a", 1.0, 0.0)])  # before open: dropped
    log.log_loop(0.0, 1.0, 0)
    assert log.dropped == 2
    log.open()
    log.log_geofence((0.0, 0.0, 0.0), (1.0, math.nan, 1.0))
    log.log_geofence((0.0, 0.0, 2.0), (1.0, 1.0, 1.0))
    log.log_health(0.0, [object()])  # type: ignore[list-item]
    log.log_loop(0.0, "slow", 0)  # type: ignore[arg-type]
    log.log_event(math.nan, "phase", "track")  # a NaN time is logged at 0, not lost
    log.close()
    assert len(log.errors) == 4, log.errors
    assert all("bad input" in e for e in log.errors)
    assert temporal_rows(tmp_path / "f.rrd")["/events"] == 1
    log.log_event(1.0, "phase", "land")  # after close: dropped
    assert log.dropped == 3


def test_queues_are_bounded_when_the_writer_falls_behind(tmp_path: Path) -> None:
    log = RerunLog(tmp_path / "f.rrd", batch_s=3600.0)  # a writer that never wakes on its own
    log.open()
    try:
        traj = make_trajectory("hover")
        ref = traj.sample(0.0)
        for k in range(MAX_QUEUED + 50):
            log.log_tick(k * DT, None, ref, {})
        assert log.dropped == 50
    finally:
        log.close()
    assert temporal_rows(tmp_path / "f.rrd")["/channels/z/ref"] == MAX_QUEUED


def _listening(port: int) -> list[str]:
    hosts = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as fh:
            for line in fh.readlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                addr, p = local.split(":")
                if state == "0A" and int(p, 16) == port:
                    hosts.append(addr)
    return hosts


def test_serve_hosts_the_web_viewer_for_a_browser_on_loopback(tmp_path: Path) -> None:
    import urllib.request

    from tests.helpers import free_tcp_port, wait_for

    grpc, web = free_tcp_port(), free_tcp_port()
    log = RerunLog(tmp_path / "f.rrd", mode="serve", url=f"rerun+http://127.0.0.1:{grpc}/proxy", web_port=web)
    log.open()
    try:
        assert log.web_url == (f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy")
        wait_for(lambda: bool(_listening(web)) and bool(_listening(grpc)), 20.0, "the web viewer and gRPC server")
        assert _listening(web) == ["0100007F"] and _listening(grpc) == ["0100007F"]
        with urllib.request.urlopen(log.web_url, timeout=10) as resp:
            assert resp.status == 200 and b"<html" in resp.read().lower()
    finally:
        log.close()
    assert log.errors == []
    wait_for(lambda: not _listening(web), 10.0, "the web viewer to stop on close")
