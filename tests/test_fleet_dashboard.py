"""The fleet dashboard: every vehicle's RerunLog writes under ``/vehicles/<name>/...`` with one
shared recording id, so the viewer merges the vehicles' flight.rrd files into ONE recording laid out by
:func:`gcs.record.dashboard.fleet_blueprint`; read back from the files with rerun's chunk API."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rerun.chunk import ChunkStore, RrdReader

from gcs.core.fusion import FusedPose
from gcs.core.trajectories import make_trajectory
from gcs.record import dashboard
from gcs.record.rerun_log import RerunLog

DT = 1.0 / 120.0
FLEET_ID = "20260304T050607Z_fleet_circle"


def _fly(log: RerunLog, n: int, offset_enu_m: tuple[float, float, float]) -> None:
    """``n`` ticks of a circle shifted by ``offset_enu_m`` (the formation), events and health."""
    from types import SimpleNamespace

    traj = make_trajectory("circle")
    off = np.asarray(offset_enu_m)
    log.log_reference_path(traj.path(10.0) + off)
    log.log_geofence((-3.0, -3.0, 0.0), (3.0, 3.0, 2.5))
    log.log_event(0.0, "phase", "approach -> track")
    for k in range(n):
        t = k * DT
        ref = traj.sample(t)
        ref_shifted = SimpleNamespace(pos_enu_m=ref.pos_enu_m + off, yaw_rad=ref.yaw_rad)
        pose = FusedPose(t_s=t, stamp_s=t, pos_enu_m=ref.pos_enu_m + off + 0.01,
                         quat_enu_xyzw=np.array([0.0, 0.0, 0.0998, 0.995]), yaw_rad=0.2, age_s=0.0,
                         sources_used=(0,), seq=k)
        log.log_tick(t, pose, ref_shifted, {"x": 0.1, "y": -0.1, "z": 0.0, "yaw": 0.05})
        log.log_loop(t, 0.4, 0)
        if k % 12 == 0:
            log.log_health(t, [SimpleNamespace(name="vrpn", rate_hz=120.0, age_s=0.004, rejected={})])
    log.log_event(n * DT, "failsafe", "test warning")


@pytest.fixture
def two_vehicles(tmp_path: Path) -> dict[str, Any]:
    names = ["drone1", "drone2"]
    blueprint = dashboard.fleet_blueprint(names)
    logs = [RerunLog(tmp_path / FLEET_ID / v / "flight.rrd", recording_id=FLEET_ID, controller="hodfc",
                     sources=["vrpn"], entity_prefix=f"vehicles/{v}", blueprint=blueprint,
                     recording_name=f"fleet {FLEET_ID}", batch_s=0.02) for v in names]
    try:
        for log in logs:
            log.open()
        _fly(logs[0], 120, (0.0, 0.0, 0.0))
        _fly(logs[1], 90, (1.0, 0.0, 0.0))
    finally:
        for log in logs:
            log.close()
    return {"names": names, "logs": logs, "dir": tmp_path / FLEET_ID}


def _scalars(chunks: list[Any], entity: str) -> list[float]:
    out: list[float] = []
    for c in chunks:
        if c.entity_path != entity:
            continue
        rb = c.to_record_batch()
        for name in rb.schema.names:
            if name.endswith("Scalars:scalars"):
                out += [v[0] for v in rb.column(name).to_pylist() if v is not None]
    return out


def test_two_vehicles_share_one_recording_each_under_its_prefix(two_vehicles: dict[str, Any]) -> None:
    names, logs, root = two_vehicles["names"], two_vehicles["logs"], two_vehicles["dir"]
    for log in logs:
        assert log.errors == [] and log.failures == 0 and log.dropped == 0
    files = [root / v / "flight.rrd" for v in names]
    # The viewer keys recordings on (application id, recording id): the same in both files.
    entries = [RrdReader(f).recordings() for f in files]
    assert all(len(e) == 1 for e in entries)
    assert {(e[0].application_id, e[0].recording_id) for e in entries} == {("hodfc-gcs", FLEET_ID)}
    assert all(RrdReader(f).blueprints() for f in files)  # each carries the fleet layout
    per_file = [{str(p) for p in RrdReader(f).store().schema().entity_paths()} for f in files]
    for v, paths in zip(names, per_file, strict=True):
        mine = {p for p in paths if not p.startswith("/__properties")}
        assert mine and all(p.startswith(f"/vehicles/{v}/") for p in mine), sorted(mine)[:5]
    # Merged as the viewer merges them: one store, both vehicles' full layout.
    store = ChunkStore.from_chunks([c for f in files for c in RrdReader(f).store().stream()])
    merged = {str(p) for p in store.schema().entity_paths()}
    assert dashboard.vehicles_in(sorted(merged)) == names
    for v in names:
        for ch in dashboard.CHANNELS:
            for s in ("ref", "actual", "error", "cmd"):
                assert f"/vehicles/{v}/channels/{ch}/{s}" in merged
        assert {f"/vehicles/{v}/world/vehicle", f"/vehicles/{v}/world/path/actual", f"/vehicles/{v}/world/geofence",
                f"/vehicles/{v}/world/path/reference", f"/vehicles/{v}/events", f"/vehicles/{v}/loop/latency_ms",
                f"/vehicles/{v}/health/vrpn/rate_hz"} <= merged
    chunks = list(store.stream())
    assert len(_scalars(chunks, "/vehicles/drone1/channels/z/ref")) == 120
    assert len(_scalars(chunks, "/vehicles/drone2/channels/z/ref")) == 90
    # The formation offset is in the data: drone2 flies 1 m east of drone1.
    x1 = _scalars(chunks, "/vehicles/drone1/channels/x/ref")
    x2 = _scalars(chunks, "/vehicles/drone2/channels/x/ref")
    assert np.allclose(np.asarray(x2) - np.asarray(x1[:90]), 1.0)
    assert _scalars(chunks, "/vehicles/drone2/channels/x/error") == pytest.approx([-0.01] * 90)


def test_fleet_series_are_named_and_coloured_per_vehicle(two_vehicles: dict[str, Any]) -> None:
    root = two_vehicles["dir"]
    for v in two_vehicles["names"]:
        names: list[str] = []
        colors: list[int] = []
        for c in RrdReader(root / v / "flight.rrd").store().stream():
            if c.entity_path != f"/vehicles/{v}/channels/z/actual":
                continue
            rb = c.to_record_batch()
            for col in rb.schema.names:
                if col.endswith("SeriesLines:names"):
                    names += [x[0] for x in rb.column(col).to_pylist() if x]
                elif col.endswith("SeriesLines:colors"):
                    colors += [x[0] for x in rb.column(col).to_pylist() if x]
        assert names == [f"z {v} hodfc"]
        r, g, b = dashboard.vehicle_color(v)
        assert colors == [(r << 24) | (g << 16) | (b << 8) | 0xFF]
    assert dashboard.vehicle_color("drone1") != dashboard.vehicle_color("drone2")


def test_fleet_blueprint_and_prefix_validation() -> None:
    import rerun.blueprint as rrb

    assert isinstance(dashboard.fleet_blueprint(["a", "b-2", "c_3"]), rrb.Blueprint)
    with pytest.raises(ValueError, match="at least one"):
        dashboard.fleet_blueprint([])
    with pytest.raises(ValueError, match="unique"):
        dashboard.fleet_blueprint(["drone1", "drone1"])
    for bad in ("vehicles/drone 1", "vehicles//x", "a/b:c"):
        with pytest.raises(ValueError, match="entity_prefix"):
            RerunLog(Path("unused.rrd"), entity_prefix=bad)
    assert RerunLog(Path("unused.rrd"), entity_prefix="/vehicles/drone1/").entity_prefix == "vehicles/drone1"
    assert dashboard.vehicles_in(["/vehicles/a/world", "/channels/z/ref", "/vehicles/b/events",
                                  "/vehicles/a/events"]) == ["a", "b"]


def test_single_vehicle_layout_is_unchanged(tmp_path: Path) -> None:
    """No prefix: today's layout at the root, the single-vehicle blueprint."""
    log = RerunLog(tmp_path / "flight.rrd", recording_id="single", controller="pid")
    log.open()
    try:
        _fly(log, 30, (0.0, 0.0, 0.0))
    finally:
        log.close()
    paths = {str(p) for p in RrdReader(tmp_path / "flight.rrd").store().schema().entity_paths()}
    assert "/channels/z/ref" in paths and "/world/vehicle" in paths and "/events" in paths
    assert not [p for p in paths if p.startswith("/vehicles")]
