"""Sharding a fleet over Zenoh: ONE plant process simulating 4 vehicles, TWO ``gcs fly`` stations
each flying 2 of them, all joined through a Zenoh router process (each end a client of it, as
docs/FLEET.md describes). Every vehicle flies and lands (the plant's truth logs). A third station
asking for a vehicle that is already flown is refused before arming — the owner's liveliness token
``gcs/<vehicle>/owner/<zid>`` is alive — and the owner's flight goes on unaffected. Lockstep: each
plant vehicle runs on its own clock, answered by its own station."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from gcs.core.config import load_fleet
from gcs.io.sim_child import SimChild, plant_config_for_fleet
from tests.helpers import free_tcp_port, free_udp_port, wait_for
from tests.test_fault_zenoh import Router, routers  # noqa: F401  (fixture)
from tests.test_fleet_sitl import BackgroundFly, background  # noqa: F401  (fixture)
from tests.test_fly_e2e import assert_landed_and_disarmed, events, read_truth

pytestmark = pytest.mark.e2e

CLIENT = {"mode": "client"}


def station_toml(router: str, vehicles: list[tuple[str, int, float]], *, hover_s: float) -> str:
    lines = ['[trajectory]', 'name = "hover"', f"duration_s = {hover_s}", "[loop]", 'mode = "lockstep"',
             "[zenoh]", f'connect = ["{router}"]', "[zenoh.extra]", 'mode = "client"']
    for name, port, x in vehicles:
        lines += ["[[vehicle]]", f'name = "{name}"', f"offset_enu_m = [{x}, 0.0, 0.0]",
                  f'mavlink = {{ connection = "udpin:127.0.0.1:{port}" }}']
    return "\n".join(lines) + "\n"


@pytest.fixture
def plant_children() -> Iterator[list[SimChild]]:
    started: list[SimChild] = []
    try:
        yield started
    finally:
        for c in started:
            c.stop()


def test_two_stations_share_a_four_vehicle_plant_and_a_third_is_refused_an_owned_vehicle(
        tmp_path: Path, routers: list[Router], background: list[BackgroundFly],  # noqa: F811
        plant_children: list[SimChild]) -> None:
    router = f"tcp/127.0.0.1:{free_tcp_port()}"
    routers.append(Router(router))
    ports = {name: free_udp_port() for name in ("drone1", "drone2", "drone3", "drone4")}
    xs = {"drone1": -1.5, "drone2": -0.5, "drone3": 0.5, "drone4": 1.5}
    toml = {}
    for station, names in (("a", ["drone1", "drone2"]), ("b", ["drone3", "drone4"])):
        path = tmp_path / f"{station}.toml"
        path.write_text(station_toml(router, [(n, ports[n], xs[n]) for n in names], hover_s=6.0))
        toml[station] = path
    # The plant for all four, from the stations' own per-vehicle configs, a client of the router too.
    flights = load_fleet(toml["a"]) + load_fleet(toml["b"])
    truth = {f.vehicle: tmp_path / f"truth-{f.vehicle}.csv" for f in flights}
    plant_cfg = plant_config_for_fleet(flights, lockstep=True, truth_logs=[truth[f.vehicle] for f in flights])
    plant_cfg.update({"zenoh_listen": [], "zenoh_connect": [router], "zenoh_extra": CLIENT})
    plant = SimChild(plant_cfg)
    plant_children.append(plant)
    plant.start()

    rec = {s: tmp_path / f"rec-{s}" for s in ("a", "b", "c")}
    a = BackgroundFly("--config", str(toml["a"]), "--record", str(rec["a"]))
    background.append(a)
    b = BackgroundFly("--config", str(toml["b"]), "--record", str(rec["b"]))
    background.append(b)

    def flying(r: Path, name: str) -> bool:
        assert a.proc.poll() is None and b.proc.poll() is None, "a station ended early"
        return any("preflight -> arming" in e["text"] for e in events(r / name))

    # Station a holds drone1's token from before its first tick; once it is arming, ask again.
    wait_for(lambda: flying(rec["a"], "drone1") and flying(rec["b"], "drone3"), 120.0, "both stations arming",
             poll_s=0.1)
    c_cfg = tmp_path / "c.toml"
    c_cfg.write_text(f'[loop]\nmode = "lockstep"\n[zenoh]\nconnect = ["{router}"]\n[zenoh.extra]\nmode = "client"\n')
    c = BackgroundFly("--config", str(c_cfg), "--vehicle", "drone1", "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}",
                "--traj", "hover", "--duration", "2", "--disturb-endpoint", "none", "--record", str(rec["c"]))
    background.append(c)
    code_c = c.finish(120.0)
    assert code_c != 0
    assert "vehicle 'drone1' is already flown by another ground station" in c.err, c.err + c.out
    assert "gcs/drone1/owner/" in c.err and "refused before arming" in c.err
    assert a.proc.poll() is None, "the owner's flight ended before the third station was refused"

    assert a.finish(240.0) == 0, a.err + a.out
    assert b.finish(240.0) == 0, b.err + b.out
    plant.stop()
    for station, names in (("a", ["drone1", "drone2"]), ("b", ["drone3", "drone4"])):
        fleet: dict[str, Any] = json.loads((rec[station] / "fleet.json").read_text())
        assert fleet["vehicles"] == names and fleet["completed"] is True
    for name, x in xs.items():
        t = read_truth(truth[name])
        assert_landed_and_disarmed(t)
        flying_now = (t["armed"] == 1.0) & (t["z"] > 0.8)
        assert abs(float(t["x"][flying_now].mean()) - x) < 0.05, name  # each held its own place
    # The owner's flight was not disturbed: nothing but its ordinary sequence happened.
    kinds = {e["kind"] for e in events(rec["a"] / "drone1")}
    assert not kinds & {"error", "abort", "failsafe", "warning"}, kinds
    # The refused station recorded no flight: it stopped before its recording opened.
    assert not (rec["c"] / "samples.parquet").exists() and not (rec["c"] / "metrics.json").exists()
