"""Fleet configuration ([[vehicle]], gcs.core.config.load_fleet / build_fleet) and the formation
trajectories (gcs.core.trajectories.Formation, formation_slots): pure, no network."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from gcs.core.config import ConfigError, build_fleet, fleet_from_dict, load_config, load_fleet
from gcs.core.trajectories import (
    Formation,
    FormationError,
    formation_slots,
    in_formation,
    make_trajectory,
    period_s,
)


def _problems(data: dict[str, object]) -> list[str]:
    with pytest.raises(ConfigError) as info:
        fleet_from_dict(data)
    return info.value.problems


def _two(**extra: object) -> dict[str, object]:
    return {"vehicle": [{"name": "a", "mavlink": {"connection": "udpin:127.0.0.1:15000"}},
                        {"name": "b", "mavlink": {"connection": "udpin:127.0.0.1:15001"}, **extra}]}


def test_formation_moves_and_shifts_the_reference_with_the_same_derivatives() -> None:
    base = make_trajectory("circle", {"radius_m": 1.0, "omega_radps": 0.5})
    f = Formation(base, (0.5, -0.25, 0.1), 2.0)
    for t in (0.0, 1.3, 7.0):
        s, b = f.sample(t), base.sample(t + 2.0)
        assert np.allclose(s.pos_enu_m, b.pos_enu_m + [0.5, -0.25, 0.1])
        assert np.allclose(s.vel_enu_mps, b.vel_enu_mps) and np.allclose(s.acc_enu_mps2, b.acc_enu_mps2)
        assert s.t_s == t and s.yaw_rad == b.yaw_rad
    assert np.allclose(f.start_pose()[0], base.sample(2.0).pos_enu_m + [0.5, -0.25, 0.1])
    # A step trajectory hovers elsewhere than sample(0) before t = 0: kept, moved.
    step = make_trajectory("step-z")
    assert np.allclose(in_formation(step, (1.0, 0.0, 0.0)).start_pose()[0], step.start_pose()[0] + [1, 0, 0])
    assert in_formation(step) is step
    assert period_s(base) == pytest.approx(4 * math.pi) and period_s(step) is None


@pytest.mark.parametrize("offset, shift", [((math.nan, 0.0, 0.0), 0.0), ((0.0, 0.0, 0.0), -1.0),
                                           ((0.0, 0.0, 0.0), math.inf)])
def test_formation_refuses_non_finite_offsets_and_negative_shifts(offset: tuple[float, float, float],
                                                                  shift: float) -> None:
    with pytest.raises(ValueError):
        Formation(make_trajectory("hover"), offset, shift)


@pytest.mark.parametrize("name, n", [("hover", 1), ("hover", 3), ("hover", 12), ("step-z", 4), ("sine-yaw", 5),
                                     ("circle", 2), ("circle", 6), ("figure8", 2), ("figure8", 3), ("helix", 3)])
def test_formation_slots_fit_the_box_and_keep_the_clearance(name: str, n: int) -> None:
    traj = make_trajectory(name)
    dur = traj.default_duration_s
    box_lo, box_hi = (-3.0, -3.0, 0.0), (3.0, 3.0, 2.5)
    slots = formation_slots(traj, dur, n, box_lo, box_hi, 1.0)
    assert len(slots) == n
    paths = []
    for off, shift in slots:
        f = in_formation(traj, off, shift)
        lo, hi = f.extent(dur)
        assert np.all(lo >= np.array(box_lo) - 1e-9) and np.all(hi <= np.array(box_hi) + 1e-9), (off, shift)
        ts = np.arange(0.0, min(dur, 40.0), 0.05)
        paths.append(np.array([f.sample(float(t)).pos_enu_m for t in ts]))
    for i in range(n):
        for j in range(i + 1, n):
            # Vehicles flying at once never come closer than the clearance asked for.
            assert float(np.min(np.linalg.norm(paths[i] - paths[j], axis=1))) >= 1.0 - 1e-6, (i, j)


def test_formation_slots_say_when_the_vehicles_do_not_fit() -> None:
    traj = make_trajectory("figure8")
    with pytest.raises(FormationError, match=r"4 vehicles flying figure8 1 m apart do not fit in the geofence"):
        formation_slots(traj, 31.4, 4, (-3.0, -3.0, 0.0), (3.0, 3.0, 2.5), 1.0)
    with pytest.raises(FormationError, match="spacing"):
        formation_slots(traj, 31.4, 2, (-3.0, -3.0, 0.0), (3.0, 3.0, 2.5), 0.0)


def test_a_fleet_file_gives_one_config_per_vehicle_with_shared_keys(tmp_path: Path) -> None:
    path = tmp_path / "fleet.toml"
    path.write_text("""
controller = "pid"
[trajectory]
name = "hover"
[mavlink]
command_retries = 5
[sim]
seed = 7
[[vehicle]]
name = "left"
offset_enu_m = [-1.0, 0.0, 0.0]
mavlink = { connection = "udpin:127.0.0.1:15010" }
[[vehicle]]
name = "right"
offset_enu_m = [1.0, 0.0, 0.0]
time_shift_s = 2.0
mavlink = { connection = "udpin:127.0.0.1:15011", source_system = 246 }
sources = [{ key = "mocap/right", sigma_m = 0.002 }]
sim = { initial_pos_enu_m = [1.0, 0.5, 0.0] }
""")
    left, right = load_fleet(path, {"loop.rate_hz": 100})
    assert (left.vehicle, right.vehicle) == ("left", "right")
    assert left.controller == right.controller == "pid" and left.loop.rate_hz == right.loop.rate_hz == 100
    assert left.mavlink.command_retries == right.mavlink.command_retries == 5
    assert right.mavlink.source_system == 246 and left.mavlink.source_system == 245
    assert [s.key for s in left.sources] == ["vrpn_mocap/left/pose"]
    assert [(s.key, s.sigma_m) for s in right.sources] == [("mocap/right", 0.002)]
    assert left.trajectory.offset_enu_m == (-1.0, 0.0, 0.0) and right.trajectory.time_shift_s == 2.0
    # Each plant vehicle starts under its own start point unless its sim table says where.
    assert left.sim == {"seed": 7, "initial_pos_enu_m": [-1.0, 0.0, 0.0]}
    assert right.sim == {"seed": 7, "initial_pos_enu_m": [1.0, 0.5, 0.0]}
    # A single-vehicle file is a fleet of one; load_config refuses a fleet file with a pointer.
    single = tmp_path / "one.toml"
    single.write_text('vehicle = "solo"\n')
    assert [c.vehicle for c in load_fleet(single)] == ["solo"]
    with pytest.raises(ConfigError, match=r"\[\[vehicle\]\] tables make this a fleet configuration"):
        load_config(path)


def test_fleet_problems_name_the_vehicle_key_value_and_what_is_allowed() -> None:
    p = _problems(_two(mavlink={"connection": "udpin:127.0.0.1:15000"}))
    assert p == ["config: vehicle[1].mavlink.connection = 'udpin:127.0.0.1:15000': the connection of vehicle[0] "
                 "('a') already; every vehicle needs its own"]
    p = _problems({"vehicle": [{"name": "a"}, {"name": "a", "mavlink": {"connection": "udpin:127.0.0.1:1"}}]})
    assert p[0] == "config: vehicle[1].name = 'a': the name of vehicle[0] already; names must be unique"
    p = _problems(_two(sources=[{"key": "vrpn_mocap/a/pose"}]))
    assert p[0].startswith("config: vehicle[1].sources key = 'vrpn_mocap/a/pose': also a mocap source of vehicle[0]")
    p = _problems(_two(sources=[{"key": "vrpn_mocap/*/pose"}]))
    assert "also a mocap source of vehicle[0]" in p[0]
    p = _problems(_two(mavlink={"connection": "bogus"}))
    assert p[0].startswith("config: vehicle[1].mavlink.connection = 'bogus': must be a pymavlink connection string")
    assert p[0].endswith("(vehicle 'b')")
    p = _problems(_two(colour="red"))
    assert p[0].startswith("config: unknown key 'vehicle[1].colour' (known: name, offset_enu_m, time_shift_s")
    p = _problems({"vehicle": [{"name": "bad name!"}]})
    assert p[0].startswith("config: vehicle[0].name = 'bad name!': must match")
    assert len(fleet_from_dict(_two(offset_enu_m=[2.5, 0.0, 0.0]))) == 2  # inside the +-3 m box
    p = _problems(_two(offset_enu_m=[0.0, -3.5, 0.0]))
    assert p == ["config: vehicle[1].offset_enu_m = [0.0, -3.5, 0.0]: vehicle 'b' would fly hover over y = "
                 "-3.50..-3.50 m, outside the geofence -3..3 m (geofence.min_enu_m / max_enu_m)"]
    p = _problems({**_two(offset_enu_m=[3.5, 0.0, 0.0]), "trajectory": {"name": "circle"}})
    assert len(p) == 1 and p[0].startswith("config: vehicle[1].offset_enu_m = [3.5, 0.0, 0.0]: vehicle 'b' would "
                                           "fly circle over x = 1.70..5.30 m, outside the geofence -3..3 m")
    # A shared problem is said once, not once per vehicle; top-level sources are refused in a fleet.
    p = _problems({**_two(), "loop": {"rate_hz": 1}, "sources": [{"key": "k"}]})
    assert len(p) == 2 and any(s.startswith("config: loop.rate_hz = 1: must be >= 20") for s in p)
    assert any("mocap sources are per vehicle" in s for s in p)
    assert _problems({"vehicle": []})[0].startswith("config: vehicle must be a string (one vehicle) or [[vehicle]]")


def test_build_fleet_makes_named_vehicles_on_consecutive_ports_inside_the_geofence() -> None:
    base = load_config(None, {"trajectory.name": "circle", "trajectory.duration_s": 10.0, "sim.seed": 3})
    fleet = build_fleet(base, 3)
    assert [f.vehicle for f in fleet] == ["drone1", "drone2", "drone3"]
    assert [f.mavlink.connection for f in fleet] == [f"udpin:127.0.0.1:{p}" for p in (14550, 14551, 14552)]
    assert [[s.key for s in f.sources] for f in fleet] == [[f"vrpn_mocap/drone{i}/pose"] for i in (1, 2, 3)]
    lap = 2 * math.pi / 0.4
    assert [f.trajectory.time_shift_s for f in fleet] == pytest.approx([0.0, lap / 3, 2 * lap / 3])
    assert [f.sim["seed"] for f in fleet] == [3, 4, 5]
    for f in fleet:
        start = f.trajectory.build().start_pose()[0]
        assert f.sim["initial_pos_enu_m"] == pytest.approx([start[0], start[1], 0.0])
    hover = build_fleet(load_config(None, {"mavlink.connection": "udpin:127.0.0.1:15500"}), 2, spacing_m=2.0)
    assert [f.trajectory.offset_enu_m for f in hover] == [(-1.0, 0.0, 0.0), (1.0, 0.0, 0.0)]
    assert hover[1].mavlink.connection == "udpin:127.0.0.1:15501"
    custom = load_config(None, {"vehicle": "drone1", "sources": [{"key": "mocap/drone1/body", "frame": "yup"}]})
    assert [(s.key, s.frame) for s in build_fleet(custom, 2)[1].sources] == [("mocap/drone2/body", "yup")]
    with pytest.raises(ConfigError, match=r"--vehicles 4: 4 vehicles flying figure8 1 m apart do not fit"):
        build_fleet(load_config(None, {"trajectory.name": "figure8"}), 4)
    with pytest.raises(ConfigError, match=r"--vehicles 0: must be 1\.\.64"):
        build_fleet(base, 0)
    with pytest.raises(ConfigError, match=r"--vehicles 65: must be 1\.\.64"):
        build_fleet(base, 65)
    # 50 hovering on a grid fit the default 6 x 6 m geofence 0.8 m apart (49 would at 1 m); each has
    # its own port and keys.
    fifty = build_fleet(load_config(None, {"mavlink.connection": "udpin:127.0.0.1:15500"}), 50, spacing_m=0.8)
    assert len({f.mavlink.connection for f in fifty}) == 50 and fifty[49].vehicle == "drone50"
    assert len({f.sources[0].key for f in fifty}) == 50
    with pytest.raises(ConfigError, match="not a serial device"):
        build_fleet(load_config(None, {"mavlink.connection": "/dev/ttyACM0,921600"}), 2)
