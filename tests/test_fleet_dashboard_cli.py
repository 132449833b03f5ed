"""``gcs report`` and ``gcs replay`` on a fleet recording: fleet.json plus one ordinary
recording per vehicle in ``<fleet>/<vehicle>/``, written by the real recorder and Rerun log (and
fleet.json by gcs.runtime.fleet's own writer); the commands run as the CLI does, in a subprocess."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from rerun.chunk import RrdReader

from gcs.core.fusion import FusedPose
from gcs.core.trajectories import make_trajectory
from gcs.record import dashboard
from gcs.record.recorder import FlightRecorder
from gcs.record.rerun_log import RerunLog
from gcs.runtime.fleet import FleetResult, VehicleResult, write_fleet_json, write_fleet_start
from gcs.tools.replay import viewer_executable

RATE_HZ = 120.0
DT = 1.0 / RATE_HZ
ENV = {**os.environ, "COLUMNS": "220", "NO_COLOR": "1"}
FLEET = "20260304T050607Z_hodfc_circle"


def gcs(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gcs", *args], capture_output=True, text=True, timeout=120,
                          env=ENV)


def fly_vehicle(fleet: Path, name: str, lag_s: float, n_track: int, *, prefixed: bool = True,
                finish: bool = True, offset_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
                vehicles: tuple[str, ...] = ("drone1", "drone2")) -> Path:
    """One vehicle's recording as a fleet flight writes it: ``n_track`` ticks of a circle shifted by
    ``offset_enu_m`` (its place in the formation), followed ``lag_s`` late. ``prefixed``: under
    ``/vehicles/<name>`` with the fleet's recording id (else the single-vehicle layout and its own id);
    ``finish=False``: killed before the end (no metrics.json)."""
    from types import SimpleNamespace

    folder = fleet / name
    traj = make_trajectory("circle")
    meta = {"controller": "hodfc", "trajectory": "circle", "rate_hz": RATE_HZ, "vehicle": name,
            "outcome": "completed"}
    kw: dict[str, Any] = ({"entity_prefix": f"vehicles/{name}", "recording_id": fleet.name,
                           "blueprint": dashboard.fleet_blueprint(vehicles)} if prefixed
                          else {"recording_id": f"{fleet.name}-{name}"})
    log = RerunLog(folder / "flight.rrd", controller="hodfc", sources=("vrpn",), **kw)
    rec = FlightRecorder(folder, meta=meta, config={"controller": "hodfc", "vehicle": name}, rerun=log,
                         flush_interval_s=0.05)
    rec.open()
    off = np.asarray(offset_enu_m, dtype=float)
    log.log_reference_path(traj.path(n_track * DT) + off)
    log.log_geofence((-3.0, -3.0, 0.0), (3.0, 3.0, 2.5))
    log.log_event(0.0, "phase", "approach -> track")
    for k in range(n_track):
        t = k * DT
        planned, seen = traj.sample(t), traj.sample(max(0.0, t - lag_s))
        ref = SimpleNamespace(pos_enu_m=planned.pos_enu_m + off, yaw_rad=planned.yaw_rad,
                              vel_enu_mps=planned.vel_enu_mps)
        p, yaw = np.asarray(seen.pos_enu_m, dtype=float) + off, float(seen.yaw_rad)
        pose = FusedPose(t_s=t, stamp_s=t, pos_enu_m=p,
                         quat_enu_xyzw=np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]),
                         yaw_rad=yaw, age_s=0.0, sources_used=(0,), seq=k)
        u = {"x": float(ref.vel_enu_mps[0]), "y": float(ref.vel_enu_mps[1]), "z": 0.0, "yaw": 0.0}
        rec.log_tick({"t": t, "stamp": t, "x": p[0], "y": p[1], "z": p[2], "yaw": yaw, "x_ref": ref.pos_enu_m[0],
                      "y_ref": ref.pos_enu_m[1], "z_ref": ref.pos_enu_m[2], "yaw_ref": ref.yaw_rad,
                      "u_x": u["x"], "u_y": u["y"], "u_z": 0.0, "u_yaw": 0.0, "phase": "track", "latency_ms": 0.5})
        log.log_tick(t, pose, ref, u)
    if finish:
        rec.close()
    else:
        assert rec.flush()
        log.close()
        rec.close()
        (folder / "metrics.json").unlink()  # as after kill -9: the end was never written
    return folder


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    root = tmp_path_factory.mktemp("fleet") / FLEET
    d1, d2 = fly_vehicle(root, "drone1", 0.1, 480), fly_vehicle(root, "drone2", 0.3, 360)
    metrics = [json.loads((d / "metrics.json").read_text()) for d in (d1, d2)]
    result = FleetResult(root, [VehicleResult("drone1", d1, "completed", "landed", metrics[0]),
                                VehicleResult("drone2", d2, "failsafe", "mocap lost", metrics[1])])
    write_fleet_json(result)
    return {"root": root, "metrics": dict(zip(("drone1", "drone2"), metrics, strict=True))}


def _row(stdout: str, name: str) -> list[str]:
    rows = [line for line in stdout.splitlines() if line.strip("│| ").startswith(name + " ")]
    assert rows, f"no fleet-table row for {name} in:\n{stdout}"
    return [c.strip() for c in rows[-1].replace("│", "|").split("|") if c.strip()]


def test_report_fleet_reports_each_vehicle_and_the_fleet_table(fleet: dict[str, Any], tmp_path: Path) -> None:
    out = tmp_path / "fleet.json"
    proc = gcs("report", str(fleet["root"]), "--no-plots", "--json", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "drone1: tracking metrics" in proc.stdout and "drone2: tracking metrics" in proc.stdout
    assert "Fleet of 2" in proc.stdout
    saved = json.loads(out.read_text())
    for name, outcome in (("drone1", "completed"), ("drone2", "failsafe")):
        m = fleet["metrics"][name]["metrics"]
        # recomputed from samples.parquet: what the recorder wrote in metrics.json
        assert saved[name]["outcome"] == outcome
        for ch in ("x", "y", "z", "yaw", "xy"):
            assert saved[name]["metrics"][ch]["mae"] == pytest.approx(m[ch]["mae"], rel=1e-12)
        row = _row(proc.stdout, name)
        assert row[:3] == [name, "hodfc", outcome]
        assert float(row[3]) == pytest.approx(m["xy"]["mae"], rel=1e-3)
        assert float(row[5]) == pytest.approx(m["yaw"]["mae"], rel=1e-3)
    # the vehicle that lagged more tracks worse
    assert saved["drone2"]["metrics"]["xy"]["mae"] > 2 * saved["drone1"]["metrics"]["xy"]["mae"]


def test_report_of_a_killed_fleet_reads_the_vehicles_its_fleet_json_names(fleet: dict[str, Any],
                                                                           tmp_path: Path) -> None:
    """A station killed mid-flight leaves fleet.json as the fleet started it (in progress, its vehicles
    in order) and a vehicle without metrics.json: reported as unfinished, its samples counted."""
    root = tmp_path / "killed_fleet"
    root.mkdir()
    write_fleet_start(root, ["drone2", "drone10"])
    fly_vehicle(root, "drone10", 0.1, 240)
    fly_vehicle(root, "drone2", 0.2, 240, finish=False)
    (root / "notes").mkdir()  # not a recording: ignored
    proc = gcs("report", str(root), "--plots", str(tmp_path / "plots"))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.index("drone2: tracking") < proc.stdout.index("drone10: tracking")  # fleet order
    assert _row(proc.stdout, "drone10")[2] == "completed"
    assert _row(proc.stdout, "drone2")[2] == "unfinished"
    assert "is unfinished: the flight did not finish" in proc.stdout
    assert (tmp_path / "plots" / "drone2" / "xy.png").is_file() and (tmp_path / "plots" / "drone10" / "z.png").is_file()


def test_report_refuses_what_is_not_a_recording_in_one_sentence(fleet: dict[str, Any], tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    bad_json = tmp_path / "bad_json"
    bad_json.mkdir()
    (bad_json / "fleet.json").write_text("{not json")
    no_names = tmp_path / "no_names"
    no_names.mkdir()
    (no_names / "fleet.json").write_text(json.dumps({"vehicles": "drone1"}))
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    pq.write_table(pa.table({"a": [1.0, 2.0]}), foreign / "samples.parquet")
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / "samples.parquet").write_bytes(b"no parquet here" * 20)
    only_broken = tmp_path / "only_broken"
    shutil.copytree(fleet["root"], only_broken)
    for v in ("drone1", "drone2"):
        (only_broken / v / "samples.parquet").write_bytes(b"damaged")
    cases = [(tmp_path / "missing", "does not exist"), (empty, "is an empty folder, not a recording"),
             (bad_json, "fleet.json cannot be read as JSON"), (no_names, 'has no "vehicles" list'),
             (foreign, "lacks the column(s) t, x"), (garbage, "cannot be read"),
             (only_broken, "none of its vehicles has readable samples"),
             (fleet["root"] / "drone1" / "samples.parquet", "is a file, not a folder")]
    for path, message in cases:
        proc = gcs("report", str(path), "--no-plots")
        assert proc.returncode == 2, (path, proc.stdout, proc.stderr)
        assert message in proc.stderr, (message, proc.stderr)
        assert "Traceback" not in proc.stderr
    proc = gcs("report", str(fleet["root"]), str(fleet["root"] / "drone1"), "--no-plots")
    assert proc.returncode == 2 and "give its folder alone" in proc.stderr


def test_replay_fleet_opens_every_vehicle_as_one_recording(fleet: dict[str, Any], tmp_path: Path) -> None:
    root = fleet["root"]
    proc = gcs("replay", str(root), "--print-command", "--out", str(tmp_path / "replay"))
    assert proc.returncode == 0, proc.stderr
    rbl = tmp_path / "replay" / "dashboard.rbl"
    assert proc.stdout.split() == [viewer_executable(), str(root / "drone1" / "flight.rrd"),
                                   str(root / "drone2" / "flight.rrd"), str(rbl)]
    assert RrdReader(rbl).blueprints() and not RrdReader(rbl).recordings()
    ids = {(e.application_id, e.recording_id) for v in ("drone1", "drone2")
           for e in RrdReader(root / v / "flight.rrd").recordings()}
    assert ids == {("hodfc-gcs", FLEET)}


def test_replay_fleet_merges_vehicles_recorded_separately(tmp_path: Path) -> None:
    root = tmp_path / "old_fleet"
    root.mkdir()
    write_fleet_start(root, ["drone1", "drone2"])
    fly_vehicle(root, "drone1", 0.1, 120, prefixed=False)
    fly_vehicle(root, "drone2", 0.1, 90, prefixed=False)
    proc = gcs("replay", str(root), "--print-command")
    assert proc.returncode == 0, proc.stderr
    merged = root / "replay" / "fleet.rrd"
    assert proc.stdout.split() == [viewer_executable(), str(merged), str(root / "replay" / "dashboard.rbl")]
    reader = RrdReader(merged)
    assert [(e.application_id, e.recording_id) for e in reader.recordings()] == [("hodfc-gcs", "old_fleet")]
    paths = {str(c.entity_path) for c in reader.stream()}
    assert dashboard.vehicles_in(sorted(paths)) == ["drone1", "drone2"]
    assert not [p for p in paths if not p.startswith(("/vehicles/", "/__properties"))]
    rows = {v: sum(c.num_rows for c in reader.stream() if c.entity_path == f"/vehicles/{v}/channels/z/ref")
            for v in ("drone1", "drone2")}
    assert rows == {"drone1": 120, "drone2": 90}


def test_replay_fleet_refuses_a_fleet_without_rerun_files(fleet: dict[str, Any], tmp_path: Path) -> None:
    root = tmp_path / "no_rrd"
    shutil.copytree(fleet["root"], root)
    for v in ("drone1", "drone2"):
        (root / v / "flight.rrd").unlink()
    proc = gcs("replay", str(root), "--print-command")
    assert proc.returncode == 2 and "none of its vehicles has a flight.rrd" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_runs_lists_each_vehicle_of_a_fleet(fleet: dict[str, Any]) -> None:
    proc = gcs("runs", str(fleet["root"].parent))
    assert proc.returncode == 0, proc.stderr
    for name in ("drone1", "drone2"):
        assert f"{FLEET}/{name}" in proc.stdout
        assert f"{fleet['metrics'][name]['metrics']['xy']['mae']:.4g}" in proc.stdout


def _blueprint_text(rbl: Path) -> str:
    """Every string column of a saved blueprint (view names, origins, contents queries), joined."""
    reader = RrdReader(rbl)
    out = []
    for chunk in reader.stream(store=reader.blueprints()[0]):
        rb = chunk.to_record_batch()
        for i, field in enumerate(rb.schema):
            if "string" in str(field.type) or "utf8" in str(field.type):
                out.append(str(rb.column(i).to_pylist()))
    return " ".join(out)


def test_replay_of_one_fleet_vehicle_and_an_overlay_of_two(fleet: dict[str, Any], tmp_path: Path) -> None:
    """``gcs replay FLEET/drone1``: its file as it is, on the fleet layout for that vehicle (its entities
    are under /vehicles/drone1/); two fleet vehicles overlaid: the prefix taken off, the runs one level
    down in the single-vehicle layout, as for any two flights."""
    root = fleet["root"]
    proc = gcs("replay", str(root / "drone1"), "--print-command", "--out", str(tmp_path / "one"))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split()[1:] == [str(root / "drone1" / "flight.rrd"), str(tmp_path / "one" / "dashboard.rbl")]
    text = _blueprint_text(tmp_path / "one" / "dashboard.rbl")
    assert "/vehicles/drone1/channels/z" in text and "/vehicles/drone2" not in text
    proc = gcs("replay", str(root / "drone1"), str(root / "drone2"), "--print-command", "--out", str(tmp_path / "two"))
    assert proc.returncode == 0, proc.stderr
    overlay = Path(proc.stdout.split()[1])
    paths = {str(c.entity_path) for c in RrdReader(overlay).stream()}
    assert {"/channels/z/actual/a_hodfc", "/channels/z/actual/b_hodfc", "/world/a_hodfc/vehicle",
            "/world/b_hodfc/vehicle", "/events/a_hodfc", "/events/b_hodfc"} <= paths
    assert not [p for p in paths if p.startswith("/vehicles")]
