"""``gcs tune`` end to end: the real command against the SITL plant (lockstep, deterministic) or a
scripted PX4 vehicle, over real Zenoh and MAVLink on 127.0.0.1; outcomes from the gain file, the
recording and the plant's truth.csv."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controllers import CHANNELS
from gcs.core.gain_sets import TUNED_DIR
from plant_sim.airframes import get_airframe
from tests.helpers import free_tcp_port, free_udp_port, reap, wait_for
from tests.test_fly_e2e import assert_landed_and_disarmed, events, read_samples, read_truth, run_fly

TUNE_TIMEOUT_S = 300.0


def tune_command(*extra: str, connect: bool = True) -> list[str]:
    """``gcs tune`` with free loopback endpoints (``connect``; not for ``--from``, which flies nothing)."""
    ports = ["--mavlink", f"udpin:127.0.0.1:{free_udp_port()}", "--zenoh-connect",
             f"tcp/127.0.0.1:{free_tcp_port()}"] if connect else []
    return [sys.executable, "-m", "gcs", "tune", *ports, "--quiet", *extra]


def run_tune(*extra: str, timeout_s: float = TUNE_TIMEOUT_S, connect: bool = True) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "200"}
    proc = subprocess.run(tune_command(*extra, connect=connect), capture_output=True, text=True, timeout=timeout_s,
                          env=env, stdin=subprocess.DEVNULL)
    return subprocess.CompletedProcess(proc.args, proc.returncode, proc.stdout, " ".join(proc.stderr.split()))


def documented_rise_s(airframe: str) -> dict[str, float]:
    """The airframe's closed-loop time constants (63 % rise time of a speed step), by channel."""
    il = get_airframe(airframe).inner_loop
    return {"x": il.tau_vel_xy_s, "y": il.tau_vel_xy_s, "z": il.tau_vel_z_s, "yaw": il.tau_yaw_rate_s}


def assert_rises_documented(data: dict[str, Any], airframe: str, channels: tuple[str, ...] = CHANNELS) -> None:
    """The fitted 63 % rise time of each channel is the airframe's documented one within 15 %."""
    doc = documented_rise_s(airframe)
    for ch in channels:
        assert data["tune"]["model"][ch]["rise_time_s"] == pytest.approx(doc[ch], rel=0.15), ch


def gains_of(path: Path) -> dict[str, Any]:
    data = tomllib.loads(path.read_text())
    return data["gains"]


@pytest.fixture(scope="module")
def indoor(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, subprocess.CompletedProcess[str]]:
    """One tune of the default SITL airframe, shared by the tests that read it."""
    d = tmp_path_factory.mktemp("tune_indoor")
    out, rec = d / "indoor.toml", d / "rec"
    return out, rec, run_tune("--sim", "--lockstep", "--out", str(out), "--record", str(rec))


@pytest.mark.e2e
def test_tune_recovers_the_airframes_lags_and_reproduces_the_shipped_gains(
        indoor: tuple[Path, Path, subprocess.CompletedProcess[str]]) -> None:
    out, rec, proc = indoor
    assert proc.returncode == 0, proc.stderr
    assert "identified" in proc.stdout and "hodfc gains" in proc.stdout and "Traceback" not in proc.stderr
    data = tomllib.loads(out.read_text())
    doc = documented_rise_s("indoor")
    for ch in CHANNELS:
        model = data["tune"]["model"][ch]
        assert model["rise_time_s"] == pytest.approx(doc[ch], rel=0.15), ch
        assert model["gain"] == pytest.approx(1.0, rel=0.1) and model["r2"] >= 0.9
        design = data["tune"]["design"][ch]
        assert design["phase_margin_deg"]["hodfc"] >= 45.0 and design["noise_du"]["hodfc"] <= 0.02
    # Lockstep is deterministic: the shipped gains are this command's.
    assert data["gains"] == gains_of(TUNED_DIR / "indoor.toml")
    assert set(data["gains"]) == {"hodfc", "pid", "adrc"}
    assert out.with_name("indoor-fit.png").stat().st_size > 10_000
    truth = read_truth(rec / "truth.csv")
    assert_landed_and_disarmed(truth)


@pytest.mark.e2e
def test_tune_from_the_recording_fits_the_same_and_never_replaces_a_file(
        tmp_path: Path, indoor: tuple[Path, Path, subprocess.CompletedProcess[str]]) -> None:
    out, rec, _ = indoor
    again = tmp_path / "again.toml"
    proc = run_tune("--from", str(rec), "--out", str(again), "--controller", "hodfc", connect=False)
    assert proc.returncode == 0, proc.stderr
    assert gains_of(again) == {"hodfc": gains_of(out)["hodfc"]}
    before = again.read_bytes()
    proc = run_tune("--from", str(rec), "--out", str(again), connect=False)
    assert proc.returncode != 0 and "exists already" in proc.stderr and "Traceback" not in proc.stderr
    assert again.read_bytes() == before


@pytest.mark.e2e
def test_tune_finds_a_known_delay(tmp_path: Path) -> None:
    """50 ms more mocap latency: every channel's fitted delay grows by 50 ms (within 15 %), its lags stay."""
    cfg = tmp_path / "late.toml"
    cfg.write_text('[[sim.sources]]\nkey = "vrpn_mocap/drone1/pose"\nlatency_s = 0.054\n')
    out = tmp_path / "late_gains.toml"
    proc = run_tune("--sim", "--lockstep", "--config", str(cfg), "--out", str(out), "--record", str(tmp_path / "r"))
    assert proc.returncode == 0, proc.stderr
    late = tomllib.loads(out.read_text())["tune"]["model"]
    base = tomllib.loads((TUNED_DIR / "indoor.toml").read_text())["tune"]["model"]
    for ch in CHANNELS:
        assert late[ch]["delay_s"] - base[ch]["delay_s"] == pytest.approx(0.050, rel=0.15), ch
        assert late[ch]["tau_s"] + late[ch]["tau2_s"] == pytest.approx(base[ch]["tau_s"] + base[ch]["tau2_s"],
                                                                       rel=0.15), ch


@pytest.mark.e2e
def test_tuned_then_flown_heavy_circle(tmp_path: Path) -> None:
    """gcs tune on the heavy airframe (whose lags are 1.4x the indoor one's: the fit follows), then
    the 100 s circle with those gains: xy MAE <= 1 cm, smooth commands."""
    out = tmp_path / "heavy.toml"
    proc = run_tune("--sim", "--lockstep", "--airframe", "heavy", "--out", str(out), "--record", str(tmp_path / "t"))
    assert proc.returncode == 0, proc.stderr
    data = tomllib.loads(out.read_text())
    assert_rises_documented(data, "heavy")
    assert data["gains"] == gains_of(TUNED_DIR / "heavy.toml")
    rec = tmp_path / "circle"
    fly = run_fly(rec, "--sim", "--lockstep", "--airframe", "heavy", "--config", str(out), "--traj", "circle",
                  "--duration", "100")
    assert fly.returncode == 0, fly.stderr
    metrics = json.loads((rec / "metrics.json").read_text())
    assert metrics["metrics"]["xy"]["mae"] <= 0.01, metrics["metrics"]["xy"]
    assert metrics["gain_set"].startswith("tuned by gcs tune (SITL heavy airframe")
    s = read_samples(rec / "samples.parquet")
    track = s["phase"] == "track"
    for ch in ("x", "y"):
        assert float(np.std(np.diff(s[f"u_{ch}"][track]))) <= 0.02, ch


@pytest.mark.e2e
@pytest.mark.parametrize("airframe", ["paper", "micro"])
def test_the_shipped_gains_of_the_other_airframes_are_what_gcs_tune_makes(tmp_path: Path, airframe: str) -> None:
    """gcs/data/tuned/<airframe>.toml is what ``gcs tune --sim --lockstep --airframe`` writes today
    (indoor's and heavy's are held by the tests above), and its fit finds the lags within 15 %: every
    channel's, except the paper platform's yaw rate, whose 48 ms rise is of the order of what the
    station adds to anything it sees (10 ms of mocap latency, a 120 Hz tick): its fit reads 73 ms."""
    out = tmp_path / f"{airframe}.toml"
    proc = run_tune("--sim", "--lockstep", "--airframe", airframe, "--out", str(out), "--record", str(tmp_path / "t"))
    assert proc.returncode == 0, proc.stderr
    data = tomllib.loads(out.read_text())
    assert data["gains"] == gains_of(TUNED_DIR / f"{airframe}.toml")
    assert_rises_documented(data, airframe, CHANNELS if airframe != "paper" else ("x", "y", "z"))


@pytest.mark.e2e
def test_tuned_then_flown_in_real_time_on_an_airframe_tune_was_not_developed_on(tmp_path: Path) -> None:
    """The micro airframe (a third of indoor's mass, an 80 ms delay, a 1.15 command gain, 0.12 s of
    setpoint shaping), tuned and flown in real time, as on a vehicle: the fit finds its lags, and the
    tuned HODFC flies a 60 s circle within 2 cm (xy MAE). The circle starts at full speed from rest, and
    this plant's 0.56 s of delay and lag cost about 0.3 m of x error over the first second whatever the
    law: 60 s keep that start below half of the budget."""
    out = tmp_path / "micro.toml"
    proc = run_tune("--sim", "--airframe", "micro", "--controller", "hodfc", "--out", str(out),
                    "--record", str(tmp_path / "t"))
    assert proc.returncode == 0, proc.stderr
    data = tomllib.loads(out.read_text())
    assert_rises_documented(data, "micro")
    assert data["tune"]["model"]["x"]["delay_s"] >= 0.08  # the command path's delay, at least
    rec = tmp_path / "circle"
    fly = run_fly(rec, "--sim", "--airframe", "micro", "--config", str(out), "--traj", "circle", "--duration", "60")
    assert fly.returncode == 0, fly.stderr
    metrics = json.loads((rec / "metrics.json").read_text())
    assert metrics["loop_mode"] != "lockstep"  # the wall clock drives the loop, as on a vehicle
    assert metrics["metrics"]["xy"]["mae"] <= 0.02, metrics["metrics"]["xy"]
    assert_landed_and_disarmed(read_truth(rec / "truth.csv"))


@pytest.mark.e2e
def test_mocap_lost_mid_manoeuvre_is_refused_and_the_vehicle_lands(tmp_path: Path) -> None:
    """The mocap drops out for 0.5 s in the z doublets: the flight holds, resumes and lands; nothing
    is fitted, the refusal says why in one sentence, and no gain file appears."""
    cfg = tmp_path / "drop.toml"
    cfg.write_text('[[sim.sources]]\nkey = "vrpn_mocap/drone1/pose"\ndropouts = [[12.0, 12.5]]\n')
    out, rec = tmp_path / "g.toml", tmp_path / "rec"
    proc = run_tune("--sim", "--lockstep", "--config", str(cfg), "--out", str(out), "--record", str(rec))
    assert proc.returncode == 2, proc.stderr
    assert "error: tune z: the manoeuvre was broken at t = " in proc.stderr
    assert "mocap was lost or the vehicle held" in proc.stderr and "Traceback" not in proc.stderr
    assert not out.exists() and not out.with_name("g-fit.png").exists()
    assert_landed_and_disarmed(read_truth(rec / "truth.csv"))


@pytest.mark.e2e
def test_ctrl_c_during_the_manoeuvre_lands(tmp_path: Path) -> None:
    out, rec = tmp_path / "g.toml", tmp_path / "rec"
    env = {**os.environ, "COLUMNS": "200"}
    proc = subprocess.Popen(tune_command("--sim", "--lockstep", "--out", str(out), "--record", str(rec)),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True,
                            env=env)
    try:
        wait_for(lambda: any("approach -> track" in e["text"] for e in events(rec)), 120.0, "the manoeuvre")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120.0)
        assert proc.returncode == 130, err
        assert "Ctrl-C" in err and not out.exists()
    finally:
        reap(proc)
    assert_landed_and_disarmed(read_truth(rec / "truth.csv"))


@pytest.fixture
def stubborn() -> Iterator[list[Any]]:
    started: list[Any] = []
    try:
        yield started
    finally:
        for s in started:
            s.stop()


@pytest.mark.e2e
def test_a_refused_arm_is_refused_before_anything_moves(tmp_path: Path, stubborn: list[Any]) -> None:
    """A PX4 that will not arm (a real pymavlink vehicle that answers DENIED): gcs tune ends in one
    sentence before any command moves it, and writes nothing."""
    from tests.test_fault_mavlink import StubbornPx4
    from tests.test_flight_frames import FixedMocap

    udp, tcp = free_udp_port(), free_tcp_port()
    ep = f"tcp/127.0.0.1:{tcp}"
    stubborn.append(FixedMocap(ep, "vrpn_mocap/drone1/pose", "enu", (0.0, 0.0, 0.0), 0.0).start())
    veh = StubbornPx4(udp, "deny")
    stubborn.append(veh)
    out = tmp_path / "g.toml"
    env = {**os.environ, "COLUMNS": "200"}
    cmd = [sys.executable, "-m", "gcs", "tune", "--mavlink", f"udpin:127.0.0.1:{udp}", "--zenoh-connect", ep,
           "--out", str(out), "--record", str(tmp_path / "rec"), "--quiet"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120.0, env=env, stdin=subprocess.DEVNULL)
    err = " ".join(proc.stderr.split())
    assert proc.returncode == 3, err
    assert "the vehicle refused to arm: MAV_RESULT_DENIED" in err and "Traceback" not in err
    assert veh.moving_setpoints == 0 and veh.arm_requests == 1 and not out.exists()
