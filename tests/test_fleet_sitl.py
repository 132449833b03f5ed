"""Fleets end to end: ``gcs fly`` flying several vehicles of ONE SITL plant process, in lockstep, over
real Zenoh and real MAVLink on 127.0.0.1; checked from each vehicle's truth log (the plant's) and its
recording (``gcs report`` reads each one unchanged). Flights are short (a few seconds of tracking)."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from gcs.core.trajectories import in_formation, make_trajectory
from tests.helpers import free_tcp_port, free_udp_port, reap, wait_for
from tests.test_fly_e2e import (
    FLY_TIMEOUT_S,
    assert_landed_and_disarmed,
    events,
    read_samples,
    read_truth,
    truth_at,
)

pytestmark = pytest.mark.e2e


def consecutive_udp_ports(n: int) -> int:
    """The first of ``n`` consecutive free UDP ports on 127.0.0.1 (``gcs fly --vehicles`` counts up)."""
    for _ in range(50):
        first = free_udp_port()
        socks = []
        try:
            for p in range(first, first + n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", p))
            return first
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise AssertionError(f"no {n} consecutive free UDP ports")


def gcs_fly(*args: str, timeout_s: float = FLY_TIMEOUT_S) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "200"}
    proc = subprocess.run([sys.executable, "-m", "gcs", "fly", "--viewer", "none", "--quiet", *args],
                          capture_output=True, text=True, timeout=timeout_s, env=env, stdin=subprocess.DEVNULL)
    return subprocess.CompletedProcess(proc.args, proc.returncode, " ".join(proc.stdout.split()),
                                       " ".join(proc.stderr.split()))


def tracking_error_m(rec: Path, name: str, expected: object) -> float:
    """Largest 3-D distance between the vehicle's TRUE position (truth.csv) and ``expected`` (its
    formation trajectory, built here independently) over the tracking phase."""
    s = read_samples(rec / name / "samples.parquet")
    truth = read_truth(rec / name / "truth.csv")
    track = s["phase"] == "track"
    assert track.sum() > 100, f"{name} never tracked"
    t_sim = s["clock_s"][track]  # lockstep: the flight clock is the plant's sim time
    true = np.column_stack([truth_at(truth, t_sim, c) for c in ("x", "y", "z")])
    ref = np.array([expected.sample(float(t)).pos_enu_m for t in s["t"][track]])  # type: ignore[attr-defined]
    # The recorded reference is the formation's (offset and shift applied) ...
    assert np.allclose(ref, np.column_stack([s["x_ref"][track], s["y_ref"][track], s["z_ref"][track]]), atol=1e-9)
    return float(np.max(np.linalg.norm(true - ref, axis=1)))


def test_a_fleet_file_flies_two_vehicles_of_one_plant_each_to_its_place(tmp_path: Path) -> None:
    p1, p2, zen = free_udp_port(), free_udp_port(), free_tcp_port()
    cfg = tmp_path / "fleet.toml"
    cfg.write_text(f"""
[trajectory]
name = "hover"
duration_s = 3.0
[zenoh]
connect = ["tcp/127.0.0.1:{zen}"]
[[vehicle]]
name = "left"
offset_enu_m = [-0.8, 0.3, 0.0]
mavlink = {{ connection = "udpin:127.0.0.1:{p1}" }}
[[vehicle]]
name = "right"
offset_enu_m = [0.8, -0.3, 0.2]
mavlink = {{ connection = "udpin:127.0.0.1:{p2}" }}
sim = {{ seed = 5 }}
""")
    rec = tmp_path / "rec"
    r = gcs_fly("--config", str(cfg), "--sim", "--lockstep", "--record", str(rec))
    assert r.returncode == 0, r.stderr + r.stdout
    assert "left" in r.stdout and "right" in r.stdout and "all completed" in r.stdout
    fleet = json.loads((rec / "fleet.json").read_text())
    assert fleet["vehicles"] == ["left", "right"] and fleet["completed"] is True
    hover = make_trajectory("hover")
    for name, off in (("left", (-0.8, 0.3, 0.0)), ("right", (0.8, -0.3, 0.2))):
        assert fleet["results"][name]["outcome"] == "completed"
        truth = read_truth(rec / name / "truth.csv")
        assert_landed_and_disarmed(truth)
        # It took off from under its own place (the plant started it there) and held that place.
        assert (truth["x"][0], truth["y"][0]) == pytest.approx((off[0], off[1]), abs=1e-9)
        assert tracking_error_m(rec, name, in_formation(hover, off)) < 0.05
        metrics = json.loads((rec / name / "metrics.json").read_text())
        assert metrics["vehicle"] == name
        assert metrics["fleet"] == {"vehicles": ["left", "right"], "index": ["left", "right"].index(name)}
        assert metrics["sim"]["lockstep"] is True and metrics["sim"]["seed"] == (5 if name == "right" else 0)
        assert fleet["results"][name]["mae"]["xy"] == pytest.approx(metrics["metrics"]["xy"]["mae"])
        # The dashboard: everything under /vehicles/<name>/, one recording id for the whole fleet.
        from rerun.chunk import RrdReader

        reader = RrdReader(str(rec / name / "flight.rrd"))
        paths = {str(p) for p in reader.store().schema().entity_paths()}
        assert paths and all(p.startswith(f"/vehicles/{name}/") for p in paths), sorted(paths)[:5]
        assert f"/vehicles/{name}/channels/x/actual" in paths and f"/vehicles/{name}/world/vehicle" in paths
        assert [(e.application_id, e.recording_id) for e in reader.recordings()] == [("hodfc-gcs", rec.name)]
        # Each vehicle's folder is an ordinary recording: gcs report reads it unchanged.
        rep = subprocess.run([sys.executable, "-m", "gcs", "report", str(rec / name)], capture_output=True,
                             text=True, timeout=120, stdin=subprocess.DEVNULL)
        assert rep.returncode == 0, rep.stderr
        assert (rec / name / "report" / "xy.png").is_file()


def test_gcs_fly_vehicles_3_spreads_them_along_one_circle(tmp_path: Path) -> None:
    port, zen = consecutive_udp_ports(3), free_tcp_port()
    rec = tmp_path / "rec"
    r = gcs_fly("--sim", "--lockstep", "--vehicles", "3", "--traj", "circle", "--traj-param", "radius_m=1.0",
                "--traj-param", "omega_radps=0.4", "--duration", "4", "--mavlink", f"udpin:127.0.0.1:{port}",
                "--zenoh-connect", f"tcp/127.0.0.1:{zen}", "--record", str(rec))
    assert r.returncode == 0, r.stderr + r.stdout
    fleet = json.loads((rec / "fleet.json").read_text())
    assert fleet["vehicles"] == ["drone1", "drone2", "drone3"]
    circle = make_trajectory("circle", {"radius_m": 1.0, "omega_radps": 0.4})
    lap = 2 * math.pi / 0.4
    starts, tracks = [], []
    for i, name in enumerate(fleet["vehicles"]):
        assert fleet["results"][name]["outcome"] == "completed"
        cfg = (rec / name / "config.toml").read_text()
        assert f'connection = "udpin:127.0.0.1:{port + i}"' in cfg
        truth = read_truth(rec / name / "truth.csv")
        assert_landed_and_disarmed(truth)
        own = tracking_error_m(rec, name, in_formation(circle, (0.0, 0.0, 0.0), i * lap / 3))
        # Close to its own third of the lap, and nowhere near the others' (1.73 m away).
        assert own < 0.25
        for j in range(3):
            if j != i:
                other = in_formation(circle, (0.0, 0.0, 0.0), j * lap / 3)
                with pytest.raises(AssertionError):  # the recorded reference is not the other's ...
                    tracking_error_m(rec, name, other)
        starts.append(np.array([truth["x"][0], truth["y"][0]]))
        s = read_samples(rec / name / "samples.parquet")
        t_sim = s["clock_s"][s["phase"] == "track"]
        tracks.append(np.column_stack([truth_at(truth, t_sim[:400], c) for c in ("x", "y")]))
    # ... and the true vehicles stayed well apart while tracking.
    for i in range(3):
        for j in range(i + 1, 3):
            assert float(np.min(np.linalg.norm(tracks[i] - tracks[j], axis=1))) > 1.2
    # A third of a lap apart: the start points are 2 r sin(60 deg) = 1.73 m from each other.
    for i in range(3):
        assert float(np.linalg.norm(starts[i] - starts[(i + 1) % 3])) == pytest.approx(math.sqrt(3.0), abs=1e-6)


def test_a_vehicle_that_fails_fails_alone_and_the_fleet_exit_says_so(tmp_path: Path) -> None:
    p1, p2, zen = free_udp_port(), free_udp_port(), free_tcp_port()
    cfg = tmp_path / "fleet.toml"
    # The plant publishes no mocap for "blind": its station never sees it and refuses to arm it.
    cfg.write_text(f"""
[trajectory]
name = "hover"
duration_s = 2.0
[zenoh]
connect = ["tcp/127.0.0.1:{zen}"]
[mavlink]
heartbeat_timeout_s = 3.0
[[vehicle]]
name = "seeing"
offset_enu_m = [-0.6, 0.0, 0.0]
mavlink = {{ connection = "udpin:127.0.0.1:{p1}" }}
[[vehicle]]
name = "blind"
offset_enu_m = [0.6, 0.0, 0.0]
mavlink = {{ connection = "udpin:127.0.0.1:{p2}" }}
sim = {{ sources = [] }}
""")
    rec = tmp_path / "rec"
    r = gcs_fly("--config", str(cfg), "--sim", "--lockstep", "--record", str(rec))
    assert r.returncode != 0
    assert "1 of 2 vehicles did not complete: blind aborted" in r.stderr + r.stdout, r.stderr + r.stdout
    fleet = json.loads((rec / "fleet.json").read_text())
    assert fleet["completed"] is False
    assert fleet["results"]["seeing"]["outcome"] == "completed"
    assert fleet["results"]["blind"]["outcome"] == "aborted"
    assert "mocap" in fleet["results"]["blind"]["message"]
    assert_landed_and_disarmed(read_truth(rec / "seeing" / "truth.csv"))
    blind = read_truth(rec / "blind" / "truth.csv")
    assert blind["armed"].max() == 0.0 and blind["z"].max() < 0.01, "the blind vehicle was armed"


class BackgroundFly:
    """``gcs fly`` in the background; always killed and reaped at the end."""

    def __init__(self, *args: str) -> None:
        env = {**os.environ, "COLUMNS": "200"}
        self.proc = subprocess.Popen([sys.executable, "-m", "gcs", "fly", "--viewer", "none", "--quiet", *args],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env=env)
        self.out = self.err = ""

    def finish(self, timeout_s: float) -> int:
        out, err = self.proc.communicate(timeout=timeout_s)
        self.out, self.err = " ".join(out.split()), " ".join(err.split())
        return self.proc.returncode

    def close(self) -> None:
        reap(self.proc)


@pytest.fixture
def background() -> Iterator[list[BackgroundFly]]:
    started: list[BackgroundFly] = []
    try:
        yield started
    finally:
        for b in started:
            b.close()


@pytest.mark.parametrize("presses", [1, 2])
def test_ctrl_c_lands_every_vehicle_and_a_second_leaves_them_all_holding(
        tmp_path: Path, background: list[BackgroundFly], presses: int) -> None:
    port, zen = consecutive_udp_ports(2), free_tcp_port()
    rec = tmp_path / "rec"
    fly = BackgroundFly("--sim", "--lockstep", "--vehicles", "2", "--traj", "hover", "--duration", "60",
                      "--mavlink", f"udpin:127.0.0.1:{port}", "--zenoh-connect", f"tcp/127.0.0.1:{zen}",
                      "--record", str(rec))
    background.append(fly)

    def seen(text: str, *names: str) -> bool:
        assert fly.proc.poll() is None, "gcs fly ended early"
        return all(any(text in e["text"] for e in events(rec / n)) for n in names)

    wait_for(lambda: seen("approach -> track", "drone1", "drone2"), 120.0, "both vehicles tracking", poll_s=0.05)
    fly.proc.send_signal(signal.SIGINT)
    if presses == 2:
        wait_for(lambda: seen("landing under control", "drone1", "drone2"), 60.0, "both landing", poll_s=0.02)
        fly.proc.send_signal(signal.SIGINT)
    assert fly.finish(120.0) == 130, fly.err + fly.out
    fleet = json.loads((rec / "fleet.json").read_text())
    for name in ("drone1", "drone2"):
        truth = read_truth(rec / name / "truth.csv")
        if presses == 1:
            assert fleet["results"][name]["outcome"] == "interrupted"
            assert_landed_and_disarmed(truth)
        else:
            assert fleet["results"][name]["outcome"] == "held"
            # Each was asked to hold in the autopilot's own mode and left in the air, armed.
            assert any("asked the vehicle to hold position in AUTO.LOITER" in e["text"] for e in events(rec / name))
            assert truth["armed"][-1] == 1.0 and truth["z"][-1] > 0.5


def test_a_vehicle_losing_its_mocap_mid_flight_lands_by_its_failsafe_while_the_other_completes(
        tmp_path: Path) -> None:
    p1, p2, zen = free_udp_port(), free_udp_port(), free_tcp_port()
    cfg = tmp_path / "fleet.toml"
    # "cut"'s mocap stops for good at sim time 10 s, during its tracking phase (about 9.2..13.2 s).
    cfg.write_text(f"""
[trajectory]
name = "hover"
duration_s = 4.0
[zenoh]
connect = ["tcp/127.0.0.1:{zen}"]
[[vehicle]]
name = "steady"
offset_enu_m = [-0.6, 0.0, 0.0]
mavlink = {{ connection = "udpin:127.0.0.1:{p1}" }}
[[vehicle]]
name = "cut"
offset_enu_m = [0.6, 0.0, 0.0]
mavlink = {{ connection = "udpin:127.0.0.1:{p2}" }}
sim = {{ sources = [{{ key = "vrpn_mocap/cut/pose", dropouts = [[10.0, 1000.0]] }}] }}
""")
    rec = tmp_path / "rec"
    r = gcs_fly("--config", str(cfg), "--sim", "--lockstep", "--record", str(rec))
    assert r.returncode != 0
    fleet = json.loads((rec / "fleet.json").read_text())
    assert fleet["results"]["steady"]["outcome"] == "completed"
    assert fleet["results"]["cut"]["outcome"] == "failsafe", fleet["results"]["cut"]
    assert "1 of 2 vehicles did not complete: cut failsafe (mocap lost for more than 1 s" in r.stderr + r.stdout
    phases = [e["text"] for e in events(rec / "cut") if e["kind"] == "phase"]
    assert any(p.startswith("track -> hold") for p in phases) and any("failsafe_land" in p for p in phases), phases
    for name in ("steady", "cut"):
        assert_landed_and_disarmed(read_truth(rec / name / "truth.csv"))
    # The steady vehicle's flight did not notice: no hold, no failsafe, no warning.
    steady = events(rec / "steady")
    assert not {e["kind"] for e in steady} & {"error", "abort", "failsafe", "warning"}
    assert not any("hold" in e["text"] for e in steady if e["kind"] == "phase")


def test_a_real_time_fleet_takes_its_mocap_from_zenohs_channels_and_hovers_in_place(tmp_path: Path) -> None:
    """Real time (mocap mode, no lockstep): one loop for three vehicles of one plant, the poses taken
    from Zenoh's ring channels (gcs.runtime.fleet_loop.ChannelHub), the laws of all three in one batch."""
    port, zen = consecutive_udp_ports(3), free_tcp_port()
    rec = tmp_path / "rec"
    r = gcs_fly("--sim", "--vehicles", "3", "--traj", "hover", "--duration", "2", "--mavlink",
                f"udpin:127.0.0.1:{port}", "--zenoh-connect", f"tcp/127.0.0.1:{zen}", "--record", str(rec))
    assert r.returncode == 0, r.stderr + r.stdout
    fleet = json.loads((rec / "fleet.json").read_text())
    loop = fleet["loop"]
    accepted = 0
    for name in fleet["vehicles"]:
        assert fleet["results"][name]["outcome"] == "completed"
        metrics = json.loads((rec / name / "metrics.json").read_text())
        assert metrics["loop_mode"] == "mocap"
        accepted += sum(src["accepted"] for src in metrics["sources"])
        truth = read_truth(rec / name / "truth.csv")
        assert_landed_and_disarmed(truth)
        s = read_samples(rec / name / "samples.parquet")
        track = s["phase"] == "track"
        assert track.sum() > 50
        # Real time: the truth at each tracking tick's mocap stamp is within 5 cm of the hover point.
        ref = np.column_stack([s["x_ref"][track], s["y_ref"][track], s["z_ref"][track]])
        true = np.column_stack([truth_at(truth, s["stamp"][track], c) for c in ("x", "y", "z")])
        assert float(np.max(np.linalg.norm(true - ref, axis=1))) < 0.05
    # Every accepted pose came through the channels, and the three vehicles' ticks were batched.
    assert loop["channel_samples"] >= accepted > 0
    assert loop["ticks"] >= loop["passes"] > 0 and loop["law_batches"] > 0
    assert all(v is not None and v > 0 for v in loop["cpu_per_vehicle_tick"].values())
