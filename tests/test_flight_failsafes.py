"""Failsafes of ``gcs fly``, end to end against the SITL plant; outcomes asserted from the plant's
ground truth (truth.csv), not from what the ground station believes."""

from __future__ import annotations

import os
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.helpers import reap, wait_for
from tests.test_fly_e2e import (
    assert_landed_and_disarmed,
    contains,
    events,
    fly_command,
    read_samples,
    read_truth,
    run_fly,
)


def _speed_xy(truth: dict[str, np.ndarray]) -> np.ndarray:
    out: np.ndarray = np.hypot(truth["vx"], truth["vy"])
    return out


def _at(truth: dict[str, np.ndarray], col: str, t0: float, t1: float) -> np.ndarray:
    sel = (truth["t"] >= t0) & (truth["t"] < t1)
    out: np.ndarray = truth[col][sel]
    return out


@pytest.mark.e2e
def test_mocap_cut_mid_flight_holds_then_lands(tmp_path: Path) -> None:
    # Every mocap sample from sim time 20 s on is lost (the circle is tracked from about 15.7 s).
    cut = 20.0
    cfg = tmp_path / "cut.toml"
    cfg.write_text(f'[[sim.sources]]\nkey = "vrpn_mocap/drone1/pose"\ndropouts = [[{cut}, 1000.0]]\n')
    rec = tmp_path / "rec"
    proc = run_fly(rec, "--sim", "--lockstep", "--config", str(cfg), "--traj", "circle", "--duration", "30")
    assert proc.returncode == 3, proc.stderr
    assert "mocap lost for more than 1 s: landed by the failsafe" in proc.stderr
    assert "Traceback" not in proc.stderr
    truth = read_truth(rec / "truth.csv")
    speed = _speed_xy(truth)
    # Flying the circle (0.72 m/s) when the mocap went.
    assert _at(truth, "t", cut - 0.5, cut).size and np.mean(speed[(truth["t"] > cut - 0.5) & (truth["t"] < cut)]) > 0.5
    # Hold (zero velocity) from 0.1 s after the cut: stopped at height well before the 1 s land deadline.
    hold = (truth["t"] > cut + 0.6) & (truth["t"] < cut + 1.0)
    assert np.all(speed[hold] < 0.15), f"still moving at {speed[hold].max():.2f} m/s during the hold"
    assert np.all(np.abs(truth["z"][hold] - 1.0) < 0.15)
    # Then the autopilot lands (NAV_LAND) where it stopped, and disarms.
    assert_landed_and_disarmed(truth)
    hold_xy = np.array([truth["x"][hold][-1], truth["y"][hold][-1]])
    assert np.hypot(*(np.array([truth["x"][-1], truth["y"][-1]]) - hold_xy)) < 0.3
    descending = (truth["t"] > cut + 1.5) & (truth["t"] < cut + 2.0)
    assert np.all(truth["vz"][descending] < -0.1)
    assert contains(list(truth["mode"][truth["t"] > cut + 1.2]), "AUTO.LAND")
    s = read_samples(rec / "samples.parquet")
    phases = list(dict.fromkeys(s["phase"]))
    assert phases[-4:] == ["hold", "failsafe_land", "landed", "done"]
    # No NaN ever left as a command, with or without a pose.
    sent = s["output"] != "none"
    assert np.all(np.isfinite(s["u_x"][sent])) and np.all(s["u_x"][s["phase"] == "hold"] == 0.0)


@pytest.mark.e2e
def test_no_heartbeat_is_a_clear_error(tmp_path: Path) -> None:
    cfg = tmp_path / "hb.toml"
    cfg.write_text("[mavlink]\nheartbeat_timeout_s = 1.0\n")
    rec = tmp_path / "rec"
    # No plant at all: nothing answers on the MAVLink port.
    proc = run_fly(rec, "--config", str(cfg), "--traj", "hover", timeout_s=60.0)
    assert proc.returncode == 3
    assert "error: no heartbeat from a vehicle within 1 s on udpin:127.0.0.1:" in proc.stderr
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    assert (rec / "events.jsonl").is_file()


@pytest.mark.e2e
def test_no_mocap_is_a_clear_error(tmp_path: Path) -> None:
    cfg = tmp_path / "nomocap.toml"
    cfg.write_text("[sim]\nsources = []\n")
    rec = tmp_path / "rec"
    proc = run_fly(rec, "--sim", "--lockstep", "--config", str(cfg), "--traj", "hover", timeout_s=120.0)
    assert proc.returncode == 3, proc.stderr
    assert "error: no healthy mocap within 5 s: source 'vrpn_mocap/drone1/pose': 0 samples accepted" in proc.stderr
    assert "Traceback" not in proc.stderr
    truth = read_truth(rec / "truth.csv")
    assert truth["armed"].max() == 0.0, "armed without mocap"


class Flying:
    """``gcs fly`` running in the background; always killed and reaped at the end."""

    def __init__(self, record: Path, *extra: str) -> None:
        self.record = record
        env = {**os.environ, "COLUMNS": "200"}
        self.proc = subprocess.Popen(fly_command(record, *extra), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     stdin=subprocess.DEVNULL, text=True, env=env)
        self.stdout = self.stderr = ""

    def wait_event(self, text: str, timeout_s: float) -> None:
        def seen() -> bool:
            assert self.proc.poll() is None, f"gcs fly exited early: {self.proc.poll()}"
            return any(text in e["text"] for e in events(self.record))

        wait_for(seen, timeout_s, f"event {text!r}", poll_s=0.05)

    def finish(self, timeout_s: float) -> int:
        out, err = self.proc.communicate(timeout=timeout_s)
        # Rich wraps long lines; compare sentences with the whitespace normalised.
        self.stdout, self.stderr = " ".join(out.split()), " ".join(err.split())
        return self.proc.returncode

    def plant_pid(self) -> int:
        children = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children").read_text().split()
        assert children, "gcs fly has no child process"
        return int(children[0])

    def close(self) -> None:
        reap(self.proc)


@pytest.fixture
def flying() -> Iterator[list[Flying]]:
    started: list[Flying] = []
    try:
        yield started
    finally:
        for f in started:
            f.close()


@pytest.mark.e2e
def test_ctrl_c_lands_and_disarms(tmp_path: Path, flying: list[Flying]) -> None:
    rec = tmp_path / "rec"
    f = Flying(rec, "--sim", "--lockstep", "--traj", "circle", "--duration", "60")
    flying.append(f)
    f.wait_event("approach -> track", 120.0)
    f.proc.send_signal(signal.SIGINT)
    code = f.finish(120.0)
    assert code == 130, f.stderr
    assert "Ctrl-C: landed before the trajectory ended" in f.stderr
    assert "Traceback" not in f.stderr
    truth = read_truth(rec / "truth.csv")
    assert_landed_and_disarmed(truth)
    s = read_samples(rec / "samples.parquet")
    track = s["phase"] == "track"
    assert 0 < track.sum() < 30 * 120, "the flight did not stop early"
    assert (rec / "metrics.json").is_file()
    kinds = [e["text"] for e in events(rec)]
    assert contains(kinds, "landing under control")


@pytest.mark.e2e
def test_second_ctrl_c_holds_position_and_exits(tmp_path: Path, flying: list[Flying]) -> None:
    rec = tmp_path / "rec"
    f = Flying(rec, "--sim", "--lockstep", "--traj", "hover", "--duration", "60")
    flying.append(f)
    f.wait_event("approach -> track", 120.0)
    f.proc.send_signal(signal.SIGINT)
    f.wait_event("landing under control", 30.0)
    f.proc.send_signal(signal.SIGINT)
    code = f.finish(60.0)
    assert code == 130, f.stderr
    assert "second Ctrl-C: asked the vehicle to hold position in AUTO.LOITER and exited" in f.stderr
    truth = read_truth(rec / "truth.csv")
    # Left in the air (the autopilot holds it), not landed by us.
    assert truth["armed"][-1] == 1.0 and truth["z"][-1] > 0.5


@pytest.mark.e2e
def test_lockstep_watchdog_when_the_plant_stops_ticking(tmp_path: Path, flying: list[Flying]) -> None:
    rec = tmp_path / "rec"
    f = Flying(rec, "--sim", "--lockstep", "--traj", "hover", "--duration", "60")
    flying.append(f)
    f.wait_event("approach -> track", 120.0)
    plant = f.plant_pid()
    os.kill(plant, signal.SIGSTOP)  # frozen: no more clock ticks
    try:
        code = f.finish(60.0)  # a deadline: it must end on its own
    finally:
        try:
            os.kill(plant, signal.SIGCONT)
        except ProcessLookupError:
            pass
    assert code == 3, f.stderr
    assert "the lockstep clock stopped: no tick from the plant on sim/drone1/clock for 5 s of wall time" in f.stderr
    # The ground station stopped its plant on the way out (SIGTERM, then SIGKILL for a frozen one).
    wait_for(lambda: not Path(f"/proc/{plant}").exists() or "Z" in Path(f"/proc/{plant}/stat").read_text().split()[2],
             20.0, "the plant to be gone")


def test_fly_options_that_do_not_fit_are_refused(tmp_path: Path) -> None:
    proc = run_fly(tmp_path / "r", "--lockstep", "--traj", "hover", timeout_s=60.0)
    assert proc.returncode == 2 and "--lockstep needs --sim" in proc.stderr
    proc = run_fly(tmp_path / "r", "--autopilot", "px4", "--traj", "hover", timeout_s=60.0)
    assert proc.returncode == 2 and "need --sim" in proc.stderr
    proc = run_fly(tmp_path / "r", "--traj", "hover", "--traj-param", "radius", timeout_s=60.0)
    assert proc.returncode == 2 and "NAME=VALUE" in proc.stderr
    proc = run_fly(tmp_path / "r", "--traj", "nosuch", timeout_s=60.0)
    assert proc.returncode == 2 and "nosuch" in proc.stderr and "Traceback" not in proc.stderr
    # A circle bigger than the geofence is refused before anything is sent.
    proc = run_fly(tmp_path / "r", "--traj", "circle", "--traj-param", "radius_m=5", timeout_s=60.0)
    assert proc.returncode == 3 and "outside the geofence" in proc.stderr


@pytest.mark.e2e
def test_signed_flight_and_a_wrong_key(tmp_path: Path) -> None:
    key, other = tmp_path / "lab.key", tmp_path / "other.key"
    key.write_text("ab" * 32 + "\n")
    other.write_text("a different lab\n")
    same = tmp_path / "same.toml"
    same.write_text(f'[mavlink]\nsigning_key = "{key}"\n')
    proc = run_fly(tmp_path / "ok", "--sim", "--lockstep", "--config", str(same), "--traj", "hover", "--duration", "2")
    assert proc.returncode == 0, proc.stderr
    # The plant signs with another key: nothing of ours is accepted, nothing of its is heard.
    wrong = tmp_path / "wrong.toml"
    wrong.write_text(f'[mavlink]\nsigning_key = "{key}"\nheartbeat_timeout_s = 2.0\n[sim]\nsigning_key = "{other}"\n')
    proc = run_fly(tmp_path / "lock", "--sim", "--lockstep", "--config", str(wrong), "--traj", "hover", timeout_s=90.0)
    assert proc.returncode == 3
    assert "the lockstep clock is stuck at step 0" in proc.stderr and "signing key" in proc.stderr
    proc = run_fly(tmp_path / "rt", "--sim", "--config", str(wrong), "--traj", "hover", timeout_s=90.0)
    assert proc.returncode == 3
    assert "no heartbeat from a vehicle within 2 s" in proc.stderr
    assert read_truth(tmp_path / "rt" / "truth.csv")["armed"].max() == 0.0


@pytest.mark.e2e
def test_ctrl_c_while_starting_stops_cleanly(tmp_path: Path, flying: list[Flying]) -> None:
    f = Flying(tmp_path / "rec", "--sim", "--lockstep", "--traj", "hover")

    def plant_started() -> bool:
        assert f.proc.poll() is None, "gcs fly exited early"
        return bool(Path(f"/proc/{f.proc.pid}/task/{f.proc.pid}/children").read_text().split())

    flying.append(f)
    wait_for(plant_started, 60.0, "the plant child process")
    plant = f.plant_pid()
    f.proc.send_signal(signal.SIGINT)
    code = f.finish(60.0)
    assert code == 130, f.stderr
    assert "Ctrl-C" in f.stderr and "Traceback" not in f.stderr
    wait_for(lambda: not Path(f"/proc/{plant}").exists() or "Z" in Path(f"/proc/{plant}/stat").read_text().split()[2],
             20.0, "the plant to be gone")


def test_an_internal_error_in_flight_asks_the_autopilot_to_land(tmp_path: Path) -> None:
    from gcs.core.config import load_config
    from gcs.core.control import CommandEnu
    from gcs.core.sequencer import MAV_CMD_NAV_LAND, Phase
    from gcs.runtime.flight import Flight
    from tests.helpers import free_tcp_port, free_udp_port
    from tests.test_flight_frames import FixedMocap, ScriptedPx4

    udp, tcp = free_udp_port(), free_tcp_port()
    ep, key = f"tcp/127.0.0.1:{tcp}", "vrpn_mocap/drone1/pose"
    mocap = FixedMocap(ep, key, "enu", (0.0, 0.0, 1.0), 0.0).start()
    veh = ScriptedPx4(udp).start()
    try:
        cfg = load_config(None, {"trajectory.name": "hover", "trajectory.duration_s": 30.0,
                                 "mavlink.connection": f"udpin:127.0.0.1:{udp}", "zenoh.connect": [ep],
                                 "flight.settle_s": 0.2})
        flight = Flight(cfg, record_dir=tmp_path / "rec")
        real_step = flight.core.step

        def step_then_fail(ref_pos: Any, ref_yaw: float, pos: Any, yaw: float, dt_s: float) -> CommandEnu:
            assert flight.seq is not None
            if flight.seq.phase is Phase.TRACK:
                raise RuntimeError("a bug in the loop")
            return real_step(ref_pos, ref_yaw, pos, yaw, dt_s)

        flight.core.step = step_then_fail  # type: ignore[method-assign,assignment]
        with pytest.raises(RuntimeError, match="a bug in the loop"):
            flight.run()
        wait_for(lambda: MAV_CMD_NAV_LAND in veh.commands, 5.0, "NAV_LAND at the vehicle")
        assert any("internal error RuntimeError" in e["text"] and "sent NAV_LAND" in e["text"]
                   for e in events(tmp_path / "rec"))
    finally:
        veh.stop()
        mocap.stop()
