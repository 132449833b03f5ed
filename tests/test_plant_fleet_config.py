"""Fleet plant configs ([[vehicle]] entries): defaults per vehicle, one-sentence errors naming
``vehicle[i].key``, the TOML round trip, the CLI's overrides, and ``plant_config_for_fleet``."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import pytest

from gcs.core.config import config_from_dict
from gcs.io.sim_child import SimConfigError, plant_config_for_fleet, plant_config_for_flight
from plant_sim.cli import build_config_dict
from plant_sim.config import (
    PlantConfigError,
    fleet_to_toml,
    is_fleet,
    load_fleet_config,
    make_config,
    make_fleet_config,
)

DATA = Path(__file__).resolve().parents[1] / "plant_sim" / "data"


def _three(**top: Any) -> dict[str, Any]:
    return {
        **top,
        "vehicle": [
            {"vehicle": f"d{i}", "mavlink": f"udpout:127.0.0.1:{15000 + i}"} for i in range(3)
        ],
    }


def test_vehicle_defaults_seed_system_id_keys_and_truth_paths(tmp_path: Path) -> None:
    data = _three(seed=7, lockstep=True, truth_log=str(tmp_path / "truth_{vehicle}.csv"),
                  px4={"takeoff_alt_m": 2.0})
    data["vehicle"][1].update(seed=100, system_id=42, px4={"land_speed_mps": 0.4}, initial_pos_enu_m=[1.0, 2.0, 0.0])
    fleet = make_fleet_config(data)
    assert fleet.names == ["d0", "d1", "d2"]
    assert [v.seed for v in fleet.vehicles] == [7, 100, 9]  # base + index unless given
    assert [v.system_id for v in fleet.vehicles] == [1, 42, 3]  # index + 1 unless given
    assert [v.sources[0].resolved_key(v.vehicle) for v in fleet.vehicles] == [
        "vrpn_mocap/d0/pose", "vrpn_mocap/d1/pose", "vrpn_mocap/d2/pose"]
    assert [v.truth_log for v in fleet.vehicles] == [tmp_path / f"truth_d{i}.csv" for i in range(3)]
    assert all(v.lockstep for v in fleet.vehicles)
    # px4 merges key by key: the top level's takeoff altitude stays, the entry's land speed is added.
    assert fleet.vehicles[1].px4.takeoff_alt_m == 2.0 and fleet.vehicles[1].px4.land_speed_mps == 0.4
    assert fleet.vehicles[0].px4.land_speed_mps == make_config({}).px4.land_speed_mps
    assert fleet.vehicles[1].initial_pos_enu_m == (1.0, 2.0, 0.0)
    # Round trip through TOML (what SimChild hands the child process).
    assert make_fleet_config(tomllib.loads(fleet_to_toml(fleet))) == fleet


def test_single_vehicle_default_system_id_is_one() -> None:
    assert make_config({}).system_id == 1
    assert not is_fleet({"vehicle": "drone1"}) and is_fleet(_three())


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda d: d["vehicle"][2].update(foo=1), r"unknown key 'vehicle\[2\]\.foo' \(allowed here: vehicle, "),
        (lambda d: d["vehicle"][2].update(vehicle="d0"),
         r"vehicle\[2\]\.vehicle = 'd0' is not allowed: vehicle\[0\] \(d0\) has it too; each vehicle needs its own name"),
        (lambda d: d["vehicle"][2].update(mavlink="udpin:localhost:15001"),
         r"vehicle\[2\]\.mavlink = 'udpin:localhost:15001' is not allowed: vehicle\[1\] \(d1\) has it too; "
         r"each vehicle needs its own MAVLink host:port"),
        (lambda d: d["vehicle"][2].update(sources=[{"key": "vrpn_mocap/d1/pose"}]),
         r"vehicle\[2\]\.sources\[0\]\.key = 'vrpn_mocap/d1/pose' is not allowed: vehicle\[1\] \(d1\) has it too"),
        (lambda d: d.update(sources=[{"key": "vicon/shared"}]),
         r"vehicle\[1\]\.sources\[0\]\.key = 'vicon/shared' is not allowed: vehicle\[0\] \(d0\) has it too"),
        (lambda d: d.update(truth_log="truth.csv"),
         r"vehicle\[1\]\.truth_log = 'truth.csv' is not allowed: .*put \{vehicle\} in a shared path"),
        (lambda d: d["vehicle"][1].update(zenoh_listen=["tcp/127.0.0.1:7448"]),
         r"vehicle\[1\]\.zenoh_listen is not allowed per vehicle: the fleet shares one Zenoh session"),
        (lambda d: d["vehicle"][1].pop("vehicle"), r"vehicle\[1\] has no 'vehicle' name"),
        (lambda d: d["vehicle"][0].update(system_id=0),
         r"vehicle\[0\]\.system_id = 0 is not allowed: must be greater than or equal to 1"),
        (lambda d: d["vehicle"][1].update(mavlink="serial"), r"vehicle\[1\]\.mavlink = 'serial' is not allowed: must be"),
        (lambda d: d.update(rate_hz=-1), r"^plant config: rate_hz = -1 is not allowed"),  # top level: named once
        (lambda d: d.update(vehicle=[]), r"'vehicle' must be a non-empty array of tables"),
        (lambda d: d["vehicle"].append("d9"), r"vehicle\[3\] = 'd9' is not allowed: each \[\[vehicle\]\] must be a table"),
    ],
)
def test_config_errors_name_the_vehicle_key_value_and_what_is_allowed(mutate: Any, match: str) -> None:
    data = _three()
    mutate(data)
    with pytest.raises(PlantConfigError, match=match):
        make_fleet_config(data)


def test_example_fleet_file_loads() -> None:
    fleet = load_fleet_config(DATA / "fleet_three.toml")
    assert len(fleet.vehicles) == 3
    assert len({v.mavlink for v in fleet.vehicles}) == 3
    assert len({v.initial_pos_enu_m for v in fleet.vehicles}) == 3


def test_cli_overrides_hold_for_every_vehicle(tmp_path: Path) -> None:
    path = tmp_path / "fleet.toml"
    data = _three(seed=3)
    data["vehicle"][1]["seed"] = 50
    data["vehicle"][2]["lockstep"] = False
    path.write_text(fleet_to_toml(make_fleet_config(data)), encoding="utf-8")
    merged = build_config_dict(path, {"seed": 10, "lockstep": True, "duration_s": 2.0, "vehicle": None})
    fleet = make_fleet_config(merged)
    assert [v.seed for v in fleet.vehicles] == [10, 11, 12]
    assert all(v.lockstep and v.duration_s == 2.0 for v in fleet.vehicles)
    with pytest.raises(PlantConfigError, match="--vehicle names one vehicle"):
        build_config_dict(path, {"vehicle": "x"})
    with pytest.raises(PlantConfigError, match="--mavlink names one vehicle"):
        build_config_dict(path, {"mavlink": "udpout:127.0.0.1:1"})


def _flight(name: str, port: int, **extra: Any) -> Any:
    return config_from_dict({"vehicle": name, "mavlink": {"connection": f"udpin:127.0.0.1:{port}"}, **extra})


def test_plant_config_for_fleet_from_flight_configs(tmp_path: Path) -> None:
    flights = [
        _flight("drone1", 14550, sim={"initial_pos_enu_m": [0.0, 0.0, 0.0]}),
        _flight("drone2", 14551, sim={"initial_pos_enu_m": [2.0, 0.0, 0.0]}),
        _flight("drone3", 14552, sim={"initial_pos_enu_m": [4.0, 0.0, 0.0]}),
    ]
    truths = [tmp_path / n / "truth.csv" for n in ("drone1", "drone2", "drone3")]
    data = plant_config_for_fleet(flights, lockstep=True, truth_logs=truths, overrides={"autopilot": "ardupilot"})
    fleet = make_fleet_config(data)
    # Each vehicle's entry is what plant_config_for_flight gives, plus the fleet's system id and seed spread.
    single = make_config(plant_config_for_flight(flights[1], lockstep=True, truth_log=truths[1],
                                                 overrides={"autopilot": "ardupilot"}))
    assert fleet.vehicles[1] == single.model_copy(update={"system_id": 2, "seed": 1})
    assert [v.mavlink for v in fleet.vehicles] == [f"udpout:127.0.0.1:{p}" for p in (14550, 14551, 14552)]
    assert [v.system_id for v in fleet.vehicles] == [1, 2, 3]
    assert [v.seed for v in fleet.vehicles] == [0, 1, 2]
    assert [v.truth_log for v in fleet.vehicles] == truths
    assert {v.autopilot for v in fleet.vehicles} == {"ardupilot"}
    assert [v.initial_pos_enu_m[0] for v in fleet.vehicles] == [0.0, 2.0, 4.0]
    assert fleet.zenoh_listen == list(flights[0].zenoh.connect)
    # A seed override is spread too; distinct seeds from [sim] are kept; target_system fixes system_id.
    seeded = make_fleet_config(plant_config_for_fleet(flights, lockstep=True, truth_logs=[None] * 3,
                                                      overrides={"seed": 20}))
    assert [v.seed for v in seeded.vehicles] == [20, 21, 22]
    own = [_flight("a", 1, sim={"seed": 5}), _flight("b", 2, sim={"seed": 9},
                                                      mavlink={"connection": "udpin:127.0.0.1:2", "target_system": 7})]
    kept = make_fleet_config(plant_config_for_fleet(own, lockstep=False, truth_logs=[None, None]))
    assert [v.seed for v in kept.vehicles] == [5, 9] and [v.system_id for v in kept.vehicles] == [1, 7]


def test_plant_config_for_fleet_refusals(tmp_path: Path) -> None:
    a, b = _flight("a", 1), _flight("b", 2)
    with pytest.raises(SimConfigError, match="2 vehicles but 1 truth-log paths"):
        plant_config_for_fleet([a, b], lockstep=True, truth_logs=[None])
    with pytest.raises(SimConfigError, match="at least one vehicle"):
        plant_config_for_fleet([], lockstep=True, truth_logs=[])
    same_port = _flight("b", 1)
    with pytest.raises(SimConfigError, match=r"vehicle\[1\]\.mavlink = 'udpout:127.0.0.1:1' is not allowed"):
        plant_config_for_fleet([a, same_port], lockstep=True, truth_logs=[None, None])
    other_zenoh = _flight("b", 2, zenoh={"connect": ["tcp/127.0.0.1:7999"]})
    with pytest.raises(SimConfigError, match="shares one Zenoh session"):
        plant_config_for_fleet([a, other_zenoh], lockstep=True, truth_logs=[None, None])
    shared_truth = tmp_path / "truth.csv"
    with pytest.raises(SimConfigError, match=r"vehicle\[1\]\.truth_log"):
        plant_config_for_fleet([a, b], lockstep=True, truth_logs=[shared_truth, shared_truth])


@pytest.mark.parametrize("exe,args", [("gcs", ["sim", "--help"]), ("plant-sim", ["--help"])])
def test_help_says_both_forms(exe: str, args: list[str]) -> None:
    import os
    import subprocess
    import sys

    env = {**os.environ, "COLUMNS": "200", "TERM": "dumb", "NO_COLOR": "1"}
    res = subprocess.run([str(Path(sys.executable).parent / exe), *args], capture_output=True, text=True,
                         timeout=60, env=env)
    assert res.returncode == 0, res.stderr
    assert res.stdout.count("[[vehicle]]") >= 2 and "fleet" in res.stdout and "{vehicle}" in res.stdout
