"""gcs.runtime.fleet without a network: how a FleetFlight is put together (viewer, dashboard, plans), its
compact progress line, its verdict and fleet.json. Nothing is opened: Flight and FleetFlight build
without sockets."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gcs.core.config import build_fleet, load_config
from gcs.runtime.fleet import FleetFlight, FleetResult, VehicleResult, read_fleet_json, write_fleet_json
from gcs.runtime.flight import FlightInterrupted
from gcs.wire.errors import FlightAborted


def _fleet(n: int, **overrides: object) -> list:  # type: ignore[type-arg]
    return build_fleet(load_config(None, {"trajectory.duration_s": 5.0, **overrides}), n)


def test_one_viewer_for_the_fleet_every_vehicle_under_its_own_entity_root(tmp_path: Path) -> None:
    ff = FleetFlight(_fleet(3, viewer="spawn", viewer_url="rerun+http://127.0.0.1:9999/proxy"),
                     record_dir=tmp_path / "myfleet")
    assert [f.cfg.viewer for f in ff.flights] == ["spawn", "connect", "connect"]
    assert {f.cfg.viewer_url for f in ff.flights} == {"rerun+http://127.0.0.1:9999/proxy"}
    assert [f.entity_prefix for f in ff.flights] == ["vehicles/drone1", "vehicles/drone2", "vehicles/drone3"]
    assert {f.recording_id for f in ff.flights} == {"myfleet"}
    assert ff.blueprint is not None and all(f.blueprint is ff.blueprint for f in ff.flights)
    assert [f.record_dir for f in ff.flights] == [tmp_path / "myfleet" / f"drone{i}" for i in (1, 2, 3)]
    assert [f.cfg.record.dir for f in ff.flights] == [f.record_dir for f in ff.flights]
    # Each flight flies its own place: the formation offset is in its trajectory.
    starts = [tuple(round(float(c), 6) for c in f.traj.start_pose()[0]) for f in ff.flights]
    assert starts == [(-1.0, 0.0, 1.0), (0.0, 0.0, 1.0), (1.0, 0.0, 1.0)]
    # A fleet of one keeps the single-vehicle layout.
    one = FleetFlight(_fleet(1), record_dir=tmp_path / "one")
    assert one.flights[0].entity_prefix == "" and one.blueprint is None


def test_a_fleet_refuses_duplicate_names_and_names_the_vehicle_whose_plan_fails(tmp_path: Path) -> None:
    fleet = _fleet(2)
    with pytest.raises(FlightAborted, match="vehicle names must be unique"):
        FleetFlight([fleet[0], fleet[0]], record_dir=tmp_path / "r")
    # A plan check the config cannot make (built by hand past load_fleet): the vehicle is named.
    bad = fleet[1].model_copy(update={"flight": fleet[1].flight.model_copy(update={"takeoff_height_m": 3.0})})
    with pytest.raises(FlightAborted, match=r"^vehicle 'drone2': flight.takeoff_height_m = 3 m is outside"):
        FleetFlight([fleet[0], bad], record_dir=tmp_path / "r")


def test_the_progress_line_shows_every_vehicle_compactly(tmp_path: Path) -> None:
    lines: list[str] = []
    ff = FleetFlight(_fleet(2), record_dir=tmp_path / "r", progress=lines.append)
    p1, p2 = ff.flights[0].progress, ff.flights[1].progress
    assert p1 is not None and p2 is not None
    p1("track          3.2 s left  err xy   1.0 cm  z  +0.1 cm  yaw  +0.0 deg  x2.0 real time")
    assert lines[-1] == "drone1 track 3.2 s left xy 1.0 cm | drone2 starting"
    ff._last_progress = -1e9  # the next update is not rate-limited away
    p2("approach       t    -1.5 s  no pose")
    assert lines[-1] == "drone1 track 3.2 s left xy 1.0 cm | drone2 approach t -1.5 s"


def _result(tmp_path: Path, *outcomes: str) -> FleetResult:
    vs = [VehicleResult(f"d{i}", tmp_path / f"d{i}", o, f"why {i}",
                        {"metrics": {"xy": {"mae": 0.01 * (i + 1)}}, "loop": {"ticks": 100 + i}, "duration_s": 5.0})
          for i, o in enumerate(outcomes)]
    return FleetResult(tmp_path, vs)


def test_the_verdict_names_every_vehicle_that_did_not_complete(tmp_path: Path) -> None:
    _result(tmp_path, "completed", "completed").raise_if_not_completed()
    with pytest.raises(FlightAborted, match=r"^1 of 3 vehicles did not complete: d1 aborted \(why 1\)$") as info:
        _result(tmp_path, "completed", "aborted", "completed").raise_if_not_completed()
    assert not isinstance(info.value, FlightInterrupted) and info.value.exit_code == 3
    with pytest.raises(FlightInterrupted) as intr:
        _result(tmp_path, "interrupted", "failsafe").raise_if_not_completed()
    assert intr.value.exit_code == 130 and "2 of 2 vehicles" in str(intr.value)


def test_fleet_json_holds_each_vehicles_outcome_and_headline(tmp_path: Path) -> None:
    res = _result(tmp_path, "completed", "aborted")
    path = write_fleet_json(res)
    assert path == tmp_path / "fleet.json"
    data = read_fleet_json(tmp_path)
    assert data == json.loads(path.read_text())
    assert data["vehicles"] == ["d0", "d1"] and data["completed"] is False
    assert data["results"]["d0"] == {"outcome": "completed", "message": "why 0", "record_dir": "d0",
                                     "mae": {"x": None, "y": None, "z": None, "yaw": None, "xy": 0.01},
                                     "ticks": 100, "duration_s": 5.0}
    assert data["results"]["d1"]["outcome"] == "aborted"
