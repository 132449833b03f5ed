"""The setpoint stream stops mid-flight: the ground station is killed (SIGKILL) or frozen (SIGSTOP).
The autopilot's own failsafe must take over, asserted from the plant's truth.csv:

* PX4: COM_OF_LOSS_T (1 s) without setpoints -> AUTO.LOITER, then after COM_FAIL_ACT_T (set to
  1 s here) AUTO.LAND, touchdown, disarm;
* ArduPilot: GUID_TIMEOUT (3 s) -> the vehicle stops and holds where it is (GUIDED).

For SIGKILL the plant runs as its own process (``gcs fly --sim``'s plant child is told to stop
when the ground station dies), in real time. A killed ground station also leaves its recording:
``gcs report`` reads it, and it reaches to about a second before the kill.
For SIGSTOP ``gcs fly --sim --lockstep`` runs with a short ``lockstep_timeout_s``: the plant
free-runs at real time once the frozen ground station stops answering (docs/PROTOCOL.md 5)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tests.helpers import wait_for
from tests.test_fault_tools import PlantProc, plants  # noqa: F401  (fixture)
from tests.test_flight_failsafes import Flying, flying  # noqa: F401  (fixture)
from tests.test_fly_e2e import events, read_truth


def _truth_rows(path: Path) -> dict[str, np.ndarray] | None:
    try:
        return read_truth(path)
    except (AssertionError, ValueError, FileNotFoundError):  # empty, or a row being written
        return None


def _landed_after(path: Path, t0: float) -> bool:
    truth = _truth_rows(path)
    if truth is None:
        return False
    sel = truth["t"] > t0
    return bool(np.any((truth["landed"][sel] == 1.0) & (truth["armed"][sel] == 0.0)))


def _mode_runs(truth: dict[str, np.ndarray], t0: float) -> list[tuple[str, float]]:
    """(mode, first sim time) of each run of modes after ``t0``."""
    sel = truth["t"] >= t0
    modes, t = truth["mode"][sel], truth["t"][sel]
    return [(str(modes[i]), float(t[i])) for i in range(len(modes)) if i == 0 or modes[i] != modes[i - 1]]


def _samples_rows(rec: Path) -> int:
    try:
        return int(pq.read_table(rec / "samples.parquet").num_rows)
    except (OSError, pa.ArrowInvalid):
        return 0


def _tracking(rec: Path) -> bool:
    return any("approach -> track" in e["text"] for e in events(rec))


@pytest.mark.e2e
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_ground_station_killed_mid_flight(tmp_path: Path, plants: list[PlantProc], autopilot: str) -> None:  # noqa: F811
    plant = PlantProc(tmp_path, {"autopilot": autopilot, "px4": {"hold_before_land_s": 1.0}})
    plants.append(plant)
    rec = tmp_path / "rec"
    cmd = [sys.executable, "-m", "gcs", "fly", "--mavlink", plant.gcs_mavlink, "--zenoh-connect", plant.zenoh_endpoint,
           "--viewer", "none", "--record", str(rec), "--quiet", "--traj", "circle", "--duration", "60"]
    gcs = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def tracking() -> bool:
        if gcs.poll() is not None:  # fail now, with its reason, rather than at the deadline
            assert gcs.stderr is not None
            raise AssertionError(f"gcs fly exited ({gcs.returncode}) before tracking: {gcs.stderr.read()}")
        return _tracking(rec)

    try:
        wait_for(tracking, 120.0, "the tracking phase", poll_s=0.1)
        at_track = _samples_rows(rec)
        # Recorded for a while in the tracking phase (two rewrites of samples.parquet), then killed.
        wait_for(lambda: _samples_rows(rec) > at_track + 150, 30.0, "samples being recorded", poll_s=0.05)
        gcs.send_signal(signal.SIGKILL)
        gcs.wait(30)
    finally:
        if gcs.poll() is None:
            gcs.kill()
            gcs.wait(30)
        assert gcs.stderr is not None
        gcs.stderr.close()
    kill_truth = _truth_rows(plant.truth)
    assert kill_truth is not None
    t_kill = float(kill_truth["t"][-1])  # flushed every sim second: the kill is at most 1 s later

    if autopilot == "px4":
        wait_for(lambda: _landed_after(plant.truth, t_kill), 60.0, "the PX4 failsafe to land and disarm", poll_s=0.2)
        plant.stop()
        truth = read_truth(plant.truth)
        runs = _mode_runs(truth, t_kill - 1.0)
        names = [m for m, _ in runs]
        assert names[:3] == ["OFFBOARD", "AUTO.LOITER", "AUTO.LAND"], runs
        t_loiter, t_land = runs[1][1], runs[2][1]
        assert t_kill - 0.1 < t_loiter < t_kill + 2.5  # COM_OF_LOSS_T = 1 s after the last setpoint
        assert t_land - t_loiter == pytest.approx(1.0, abs=0.1)  # COM_FAIL_ACT_T
        hold = (truth["t"] > t_loiter + 0.5) & (truth["t"] < t_land)
        assert np.all(np.hypot(truth["vx"][hold], truth["vy"][hold]) < 0.2), "not holding in AUTO.LOITER"
        assert truth["landed"][-1] == 1.0 and truth["armed"][-1] == 0.0 and truth["z"][-1] < 0.05
        at = int(np.searchsorted(truth["t"], t_loiter))
        assert np.hypot(truth["x"][-1] - truth["x"][at], truth["y"][-1] - truth["y"][at]) < 0.5
    else:
        # GUID_TIMEOUT = 3 s: stopped where it was, still flying in GUIDED.
        wait_for(lambda: (t := _truth_rows(plant.truth)) is not None and t["t"][-1] > t_kill + 7.0, 60.0,
                 "7 s of sim time after the kill", poll_s=0.2)
        plant.stop()
        truth = read_truth(plant.truth)
        later = truth["t"] > t_kill + 5.0
        assert np.all(np.hypot(truth["vx"][later], truth["vy"][later]) < 0.05), "still moving after GUID_TIMEOUT"
        assert np.all(truth["armed"][later] == 1.0) and np.all(np.abs(truth["z"][later] - 1.0) < 0.2)
        assert set(truth["mode"][later]) == {"GUIDED"}

    # The recording of the killed ground station: readable, still "in progress" (its station is gone:
    # readers show it as unfinished), ends near the kill.
    assert json.loads((rec / "metrics.json").read_text())["status"] == "in progress"
    stamps = pq.read_table(rec / "samples.parquet").column("stamp").to_numpy()
    last_stamp = float(np.nanmax(stamps))  # mocap stamps are the plant's sim time here
    assert last_stamp > t_kill - 2.5, f"the recording ends {t_kill - last_stamp:.1f} s before the kill"
    report = subprocess.run([sys.executable, "-m", "gcs", "report", str(rec), "--no-plots"], capture_output=True,
                            text=True, timeout=120, stdin=subprocess.DEVNULL, env={**os.environ, "COLUMNS": "200"})
    assert report.returncode == 0, report.stderr
    assert f"note: {rec} is unfinished: the flight did not finish (the station (pid {gcs.pid}) stopped without " \
        "closing it)" in " ".join(report.stdout.split())


@pytest.mark.e2e
def test_ground_station_frozen_mid_flight(tmp_path: Path, flying: list[Flying]) -> None:  # noqa: F811
    cfg = tmp_path / "frozen.toml"
    cfg.write_text("[sim]\nlockstep_timeout_s = 0.3\n[sim.px4]\nhold_before_land_s = 1.0\n")
    rec = tmp_path / "rec"
    f = Flying(rec, "--sim", "--lockstep", "--config", str(cfg), "--traj", "circle", "--duration", "60")
    flying.append(f)
    f.wait_event("approach -> track", 120.0)
    truth_path = rec / "truth.csv"
    os.kill(f.proc.pid, signal.SIGSTOP)
    try:
        before = _truth_rows(truth_path)
        assert before is not None
        t_stop = float(before["t"][-1])
        # The plant free-runs after 0.3 s of wall time without an answer; its PX4 failsafe lands it.
        wait_for(lambda: _landed_after(truth_path, t_stop), 60.0, "the PX4 failsafe to land and disarm", poll_s=0.2)
    finally:
        os.kill(f.proc.pid, signal.SIGCONT)
    code = f.finish(120.0)
    truth = read_truth(truth_path)
    names = [m for m, _ in _mode_runs(truth, t_stop - 1.0)]
    assert names[:3] == ["OFFBOARD", "AUTO.LOITER", "AUTO.LAND"], names
    assert truth["landed"][-1] == 1.0 and truth["armed"][-1] == 0.0
    # Thawed, the ground station sees what happened and ends; it never tries to fly again.
    assert code == 3, f.stderr
    assert "Traceback" not in f.stderr
    assert "without being asked" in f.stderr or "heartbeat" in f.stderr or "lockstep" in f.stderr, f.stderr
    landed_at = float(truth["t"][np.argmax((truth["t"] > t_stop) & (truth["landed"] == 1.0) & (truth["armed"] == 0.0))])
    assert np.all(truth["armed"][truth["t"] > landed_at] == 0.0), "armed again after the failsafe landing"


@pytest.mark.e2e
def test_ground_station_frozen_mid_flight_ardupilot(tmp_path: Path, flying: list[Flying]) -> None:  # noqa: F811
    # ArduPilot's failsafe for a silent GUIDED velocity stream: GUID_TIMEOUT (1.5 s here), then it
    # stops and holds where it is, still flying in GUIDED (it does not land by itself). The freeze
    # stays under the ground station's 5 s lockstep watchdog and heartbeat timeout, so on the thaw
    # it carries on: it must then fly the vehicle it finds, not the one it last saw.
    cfg = tmp_path / "frozen.toml"
    cfg.write_text("[sim]\nlockstep_timeout_s = 0.3\n[sim.ardupilot]\nguid_timeout_s = 1.5\n")
    rec = tmp_path / "rec"
    f = Flying(rec, "--sim", "--lockstep", "--autopilot", "ardupilot", "--config", str(cfg), "--traj", "circle",
               "--duration", "20")
    flying.append(f)
    f.wait_event("approach -> track", 120.0)
    truth_path = rec / "truth.csv"

    def on_the_circle() -> bool:  # about 0.4-0.6 m/s on the circle, 0 before it
        t = _truth_rows(truth_path)
        return t is not None and float(np.hypot(t["vx"][-1], t["vy"][-1])) > 0.3

    wait_for(on_the_circle, 60.0, "the vehicle flying the circle", poll_s=0.05)
    os.kill(f.proc.pid, signal.SIGSTOP)
    try:
        before = _truth_rows(truth_path)
        assert before is not None
        t_stop = float(before["t"][-1])  # flushed every sim second: the freeze is at most 1 s later
        # The plant free-runs at real time 0.3 s after the freeze: ~4 s of wall time in all.
        wait_for(lambda: (t := _truth_rows(truth_path)) is not None and t["t"][-1] > t_stop + 3.7, 60.0,
                 "3.7 s of free-running sim time after the freeze", poll_s=0.05)
    finally:
        os.kill(f.proc.pid, signal.SIGCONT)
    # The rest of the 20 s circle and the landing: seconds of wall time in lockstep (faster than real time).
    wait_for(lambda: f.proc.poll() is not None, 40.0, "the flight to end after the thaw", poll_s=0.1)
    code = f.finish(30.0)
    truth = read_truth(truth_path)
    assert float(np.hypot(before["vx"][-1], before["vy"][-1])) > 0.3, "not moving when frozen"
    # GUID_TIMEOUT after the last setpoint (+ at most 1 s to the freeze, + the stop) it held still,
    # in the air, in GUIDED.
    held = (truth["t"] > t_stop + 3.0) & (truth["t"] <= t_stop + 3.7)
    assert held.any()
    # The freeze comes up to 1 s after t_stop, so the window may still see the end of the stop.
    speed = np.hypot(truth["vx"][held], truth["vy"][held])
    assert speed[-1] < 0.05 and float(np.max(speed)) < 0.15, f"still moving after GUID_TIMEOUT: {speed}"
    assert np.all(truth["armed"][held] == 1.0) and np.all(np.abs(truth["z"][held] - 1.0) < 0.2)
    assert set(truth["mode"][held]) == {"GUIDED"}
    assert "Traceback" not in f.stderr
    # After the thaw: never driven into the ground. Until the vehicle is landed (LAND, or our
    # landing at the end) it stays in the air near the 1 m reference.
    after = truth["t"] > t_stop + 3.7
    flying_on = after & (truth["armed"] == 1.0) & (truth["mode"] == "GUIDED")
    assert float(np.min(truth["z"][flying_on])) > 0.5 or not flying_on.any(), (code, f.stderr)
    assert float(np.max(truth["z"][after])) < 1.5, (code, f.stderr)
    # How: the station skipped the ticks queued while it was stopped and answered the newest.
    flight_counters = json.loads((rec / "metrics.json").read_text())["counters"]["flight"]
    assert flight_counters.get("lockstep_backlog_ticks_skipped", 0) > 100, flight_counters
    assert code == 0, f.stderr  # and it went on to fly the rest of its circle and land
