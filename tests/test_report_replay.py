"""``gcs report``, ``gcs runs`` and ``gcs replay`` on flight folders written by the real recorder.

The folders are made by gcs.record.recorder.FlightRecorder with a gcs.record.rerun_log.RerunLog (the flight
loop's own writers); the commands run as the CLI does, in a subprocess.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rerun.chunk import RrdReader

from gcs.core.fusion import FusedPose
from gcs.core.trajectories import make_trajectory
from gcs.record import dashboard
from gcs.record.recorder import FlightRecorder
from gcs.record.rerun_log import RerunLog
from gcs.tools.replay import overlay_path, viewer_executable
from tests.helpers import free_tcp_port, wait_for

RATE_HZ = 120.0
DT = 1.0 / RATE_HZ
ENV = {**os.environ, "COLUMNS": "200", "NO_COLOR": "1"}


def make_flight(folder: Path, controller: str, lag_s: float, *, n_track: int = 600,
                disturb_tick: int | None = None) -> Path:
    """A flight folder as `gcs fly` writes it: 60 take-off ticks, ``n_track`` tracking ticks of a
    circle followed ``lag_s`` late, 60 landing ticks; samples, metrics, events and flight.rrd."""
    traj = make_trajectory("circle")
    meta = {"controller": controller, "trajectory": "circle", "rate_hz": RATE_HZ, "vehicle": "drone1"}
    log = RerunLog(folder / "flight.rrd", controller=controller, sources=("vicon",),
                   recording_id=folder.name)
    rec = FlightRecorder(folder, meta=meta, config={"controller": controller}, rerun=log)
    rec.open()
    log.log_reference_path(traj.path(n_track * DT))
    log.log_geofence((-3.0, -3.0, 0.0), (3.0, 3.0, 2.5))
    rec.log_event(-0.5, "phase", "track")
    for k, (t, phase) in enumerate(_timeline(n_track)):
        ref = traj.sample(max(0.0, t))
        seen = traj.sample(max(0.0, t - lag_s))
        p = np.asarray(seen.pos_enu_m, dtype=float)
        yaw = float(seen.yaw_rad)
        pose = FusedPose(t_s=t, stamp_s=t, pos_enu_m=p,
                         quat_enu_xyzw=np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]),
                         yaw_rad=yaw, age_s=0.0, sources_used=(0,), seq=k)
        u = {"x": float(ref.vel_enu_mps[0]), "y": float(ref.vel_enu_mps[1]), "z": 0.0, "yaw": 0.0}
        rec.log_tick({"t": t, "stamp": t, "x": p[0], "y": p[1], "z": p[2], "yaw": yaw,
                      "x_ref": ref.pos_enu_m[0], "y_ref": ref.pos_enu_m[1], "z_ref": ref.pos_enu_m[2],
                      "yaw_ref": ref.yaw_rad, "u_x": u["x"], "u_y": u["y"], "u_z": 0.0, "u_yaw": 0.0,
                      "phase": phase, "latency_ms": 0.5,
                      **({"disturbance": "impulse z -0.4 [cli]"} if k == disturb_tick else {})})
        log.log_tick(t, pose, ref, u)
        log.log_loop(t, 0.5, 0)
    rec.close()
    return folder


def _timeline(n_track: int) -> Iterator[tuple[float, str]]:
    for k in range(60):
        yield (k - 60) * DT, "takeoff"
    for k in range(n_track):
        yield k * DT, "track"
    for k in range(60):
        yield (n_track + k) * DT, "land"


def gcs(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gcs", *args], capture_output=True, text=True, timeout=timeout,
                          env=ENV)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("recordings")
    return {"hodfc": make_flight(root / "20260101T000000Z_hodfc_circle", "hodfc", 0.1),
            "pid": make_flight(root / "20260101T000100Z_pid_circle", "pid", 0.4),
            "hodfc2": make_flight(root / "20260101T000200Z_hodfc_circle", "hodfc", 0.2, n_track=300,
                                  disturb_tick=60 + 240)}


# --- report -----------------------------------------------------------------------------------------


def test_report_matches_metrics_json(runs: dict[str, Path], tmp_path: Path) -> None:
    run = runs["hodfc"]
    out, plots = tmp_path / "m.json", tmp_path / "plots"
    proc = gcs("report", str(run), "--json", str(out), "--plots", str(plots))
    assert proc.returncode == 0, proc.stderr
    saved = json.loads((run / "metrics.json").read_text())["metrics"]
    recomputed = json.loads(out.read_text())[str(run)]
    assert set(recomputed) == set(saved) == {"x", "y", "z", "yaw", "xy"}
    for ch in saved:
        for m in ("mae", "iae", "itae"):
            assert recomputed[ch][m] == pytest.approx(saved[ch][m], rel=1e-9), (ch, m)
    # The table shows what metrics.json holds, in the printed precision.
    assert f"{saved['xy']['mae']:.4g}" in proc.stdout
    assert sorted(p.name for p in plots.iterdir()) == ["x.png", "xy.png", "y.png", "yaw.png", "z.png"]
    assert all(p.stat().st_size > 10_000 for p in plots.iterdir())


def test_report_two_runs_prints_the_ratio(runs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "m.json"
    proc = gcs("report", str(runs["hodfc"]), str(runs["pid"]), "--json", str(out), "--no-plots")
    assert proc.returncode == 0, proc.stderr
    res = json.loads(out.read_text())
    ratio = res[str(runs["pid"])]["xy"]["mae"] / res[str(runs["hodfc"])]["xy"]["mae"]
    assert ratio > 2.0  # the late PID follower is worse
    assert "ratio pid/hodfc" in proc.stdout and f"{ratio:.4g}" in proc.stdout


def test_report_marks_the_disturbances(runs: dict[str, Path], tmp_path: Path) -> None:
    from gcs.tools.report import disturbance_marks, load_run

    run = load_run(runs["hodfc2"])
    marks = disturbance_marks(run)
    assert [text for _, text in marks] == ["impulse z -0.4 [cli]"] and marks[0][0] == pytest.approx(2.0)
    assert disturbance_marks(load_run(runs["hodfc"])) == []
    # The two tracked 5 s and 2.5 s: compared only with --force, and the table says so.
    refused = gcs("report", str(runs["hodfc"]), str(runs["hodfc2"]), "--plots", str(tmp_path))
    assert refused.returncode == 2 and "tracked 2.5 s" in refused.stderr and not any(tmp_path.iterdir())
    proc = gcs("report", str(runs["hodfc"]), str(runs["hodfc2"]), "--plots", str(tmp_path), "--force")
    assert proc.returncode == 0, proc.stderr
    assert "compared anyway (--force)" in proc.stdout
    assert f"disturbance at t = 2.000 s in {runs['hodfc2'].name}: impulse z -0.4 [cli]" in proc.stdout
    assert (tmp_path / "z.png").stat().st_size > 10_000


def test_runs_lists_the_recordings(runs: dict[str, Path]) -> None:
    proc = gcs("runs", str(runs["hodfc"].parent))
    assert proc.returncode == 0, proc.stderr
    for run in runs.values():
        assert run.name in proc.stdout
    mae = json.loads((runs["pid"] / "metrics.json").read_text())["metrics"]["xy"]["mae"]
    assert f"{mae:.4g}" in proc.stdout


# --- replay -----------------------------------------------------------------------------------------


def test_replay_command_opens_the_recording_with_the_blueprint(runs: dict[str, Path], tmp_path: Path) -> None:
    run = runs["hodfc"]
    out = tmp_path / "replay"
    proc = gcs("replay", str(run), "--out", str(out), "--print-command")
    assert proc.returncode == 0, proc.stderr
    cmd = proc.stdout.split()
    assert cmd == [viewer_executable(), str(run / "flight.rrd"), str(out / "dashboard.rbl")]
    assert os.access(cmd[0], os.X_OK)
    reader = RrdReader(out / "dashboard.rbl")
    assert reader.blueprints() and reader.blueprints()[0].application_id == "hodfc-gcs"
    # The recording itself carries the same blueprint (sent on the stream while flying).
    assert RrdReader(run / "flight.rrd").blueprints()


def test_replay_overlays_two_flights(runs: dict[str, Path], tmp_path: Path) -> None:
    a, b = runs["hodfc"], runs["pid"]
    proc = gcs("replay", str(a), str(b), "--out", str(tmp_path), "--print-command")
    assert proc.returncode == 0, proc.stderr
    overlay = tmp_path / f"overlay_{a.name}_vs_{b.name}.rrd"
    assert proc.stdout.split() == [viewer_executable(), str(overlay), str(tmp_path / "dashboard.rbl")]
    merged = _rows(overlay)
    for tag, run in (("a_hodfc", a), ("b_pid", b)):
        for entity, n in _rows(run / "flight.rrd").items():
            target = overlay_path(entity, tag)
            if target is None or target == "/world":
                continue
            assert merged.get(target) == n, (target, n, merged.get(target))
    assert "/channels/z/actual" not in merged  # every run is one level down
    # Each run has its own colour and name; the overlay's static styles win over the runs' own.
    assert _static(overlay, "/channels/x/actual/a_hodfc", "SeriesLines:names") == [["x hodfc A"]]
    assert _static(overlay, "/channels/x/actual/b_pid", "SeriesLines:names") == [["x pid B"]]
    ca = _static(overlay, "/channels/x/actual/a_hodfc", "SeriesLines:colors")
    cb = _static(overlay, "/channels/x/actual/b_pid", "SeriesLines:colors")
    assert ca != cb
    assert RrdReader(overlay).blueprints()


def test_overlay_of_one_controller_twice_uses_two_colours(runs: dict[str, Path], tmp_path: Path) -> None:
    a, b = runs["hodfc"], runs["hodfc2"]
    proc = gcs("replay", str(a), str(b), "--out", str(tmp_path), "--print-command")
    assert proc.returncode == 0, proc.stderr
    overlay = tmp_path / f"overlay_{a.name}_vs_{b.name}.rrd"
    ca = _static(overlay, "/world/a_hodfc/vehicle/heading", "Arrows3D:colors")
    cb = _static(overlay, "/world/b_hodfc/vehicle/heading", "Arrows3D:colors")
    assert ca and cb and ca != cb


def test_replay_separate_opens_both_recordings(runs: dict[str, Path], tmp_path: Path) -> None:
    a, b = runs["hodfc"], runs["pid"]
    proc = gcs("replay", str(a), str(b), "--separate", "--out", str(tmp_path), "--print-command")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split()[1:] == [str(a / "flight.rrd"), str(b / "flight.rrd"), str(tmp_path / "dashboard.rbl")]


@pytest.mark.parametrize(("setup", "message"), [
    ("missing", "does not exist"),
    ("empty", "is an empty folder, not a recording"),
    ("no_rrd", "has no flight.rrd: not a flight recording"),
    ("garbage", "cannot be read as a Rerun recording"),
])
def test_replay_refuses_what_is_not_a_recording(runs: dict[str, Path], tmp_path: Path, setup: str,
                                                message: str) -> None:
    import shutil

    folder = tmp_path / "run"
    if setup == "empty":
        folder.mkdir()
    elif setup in ("no_rrd", "garbage"):  # a recording whose Rerun file is gone or damaged
        shutil.copytree(runs["hodfc"], folder, ignore=shutil.ignore_patterns("replay", "report"))
        (folder / "flight.rrd").unlink()
        if setup == "garbage":
            (folder / "flight.rrd").write_bytes(b"not an rrd file at all" * 10)
    proc = gcs("replay", str(folder), "--print-command")
    assert proc.returncode == 2
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert not (folder / "replay").exists()


def test_replay_refuses_three_runs_or_one_twice(runs: dict[str, Path]) -> None:
    a = str(runs["hodfc"])
    proc = gcs("replay", a, a, "--print-command")
    assert proc.returncode == 2 and "is given twice" in proc.stderr
    proc = gcs("replay", a, str(runs["pid"]), str(runs["hodfc2"]), "--print-command")
    assert proc.returncode == 2 and "one or two flight folders" in proc.stderr


def test_replay_serve_hosts_the_web_viewer_on_loopback_only(runs: dict[str, Path], tmp_path: Path) -> None:
    web, grpc = free_tcp_port(), free_tcp_port()
    proc = subprocess.Popen([sys.executable, "-m", "gcs", "replay", str(runs["hodfc"]), "--serve", "--out",
                             str(tmp_path), "--web-port", str(web), "--grpc-port", str(grpc)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        assert proc.stdout is not None
        lines = [proc.stdout.readline() for _ in range(2)]
        url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
        assert lines[1].strip() == f"open {url} in a browser (Ctrl-C stops the server)"
        wait_for(lambda: bool(_listening(web)) and bool(_listening(grpc)), 30.0, "the web viewer and its server")
        assert _listening(web) == ["0100007F"] and _listening(grpc) == ["0100007F"]  # 127.0.0.1 only
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as resp:
            assert resp.status == 200 and b"<html" in resp.read().lower()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 0
        wait_for(lambda: not _listening(web) and not _listening(grpc), 10.0, "the viewer to stop with gcs replay")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


# --- helpers ----------------------------------------------------------------------------------------


def _rows(path: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for chunk in RrdReader(path).store().stream():
        if not chunk.is_static:
            counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts


def _static(path: Path, entity: str, component: str) -> list[Any]:
    out: list[Any] = []
    for chunk in RrdReader(path).store().stream():
        if chunk.entity_path == entity and chunk.is_static:
            rb = chunk.to_record_batch()
            out += [v for name in rb.schema.names if name.endswith(component) for v in rb.column(name).to_pylist()]
    return out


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


def test_dashboard_colours_are_fixed_per_controller() -> None:
    assert dashboard.controller_color("HODFC") == dashboard.CONTROLLER_COLORS["hodfc"]
    assert len(set(dashboard.CONTROLLER_COLORS.values())) == len(dashboard.CONTROLLER_COLORS)
