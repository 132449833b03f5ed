"""Control under saturation and disturbance, in SITL flights (``gcs fly --sim --lockstep``), asserted
from the recording and the plant's truth.csv:

* motor saturation (a downward force beyond what the heavy airframe's rotors can lift: it is
  pushed to the floor) and a strong gust (8 m/s, severe turbulence): every command stays within
  the limits, the laws are fed the limited command and do not wind up (no overshoot when the
  disturbance ends), and the hover is regained;
* a geofence breach (the gust pushes the vehicle through a face of the box): no command points
  further out while it is at or beyond the face, it comes back inside and the flight completes.

Disturbance times are trajectory times (s since tracking started, ``gcs fly --disturb``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.test_fly_e2e import assert_landed_and_disarmed, read_samples, read_truth, run_fly

LIMITS = {"u_x": 1.0, "u_y": 1.0, "u_z": 0.7, "u_yaw": 1.0}  # the defaults of [limits]


def _track(s: dict[str, np.ndarray], t0: float, t1: float = np.inf) -> np.ndarray:
    out: np.ndarray = (s["phase"] == "track") & (s["t"] >= t0) & (s["t"] < t1)
    return out


def _commands_within_limits(s: dict[str, np.ndarray]) -> None:
    sent = s["output"] != "none"
    assert np.all(np.hypot(s["u_x"][sent], s["u_y"][sent]) <= LIMITS["u_x"] + 1e-9)
    assert np.all(np.abs(s["u_z"][sent]) <= LIMITS["u_z"] + 1e-9)
    assert np.all(np.abs(s["u_yaw"][sent]) <= LIMITS["u_yaw"] + 1e-9)
    assert np.all(np.isfinite(s["u_x"][sent]) & np.isfinite(s["u_z"][sent]))


def _metrics(rec: Path) -> dict[str, Any]:
    out: dict[str, Any] = json.loads((rec / "metrics.json").read_text())
    return out


@pytest.mark.e2e
@pytest.mark.parametrize("gains", ["paper", "tuned"])
def test_motor_saturation_and_a_strong_gust(tmp_path: Path, gains: str) -> None:
    """A 14 N downward push (the heavy airframe's rotors cannot hold it: it sinks to the floor) and a
    severe 8 m/s gust, with the commands at their limits. With the paper's gains the climb back
    never overshoots; the tuned laws arrive at the climb limit and brake behind the autopilot's lag,
    and their integral, which held the gust, takes a moment to let go: both stay bounded."""
    rec = tmp_path / "rec"
    proc = run_fly(rec, "--sim", "--lockstep", "--airframe", "heavy", "--traj", "hover", "--duration", "14",
                   "--disturb", "t=2 force z -14 1.5", "--disturb", "t=6 wind 8 0 2 severe", "--gains", gains)
    assert proc.returncode == 0, proc.stderr
    s, truth = read_samples(rec / "samples.parquet"), read_truth(rec / "truth.csv")
    _commands_within_limits(s)
    # Saturated: the laws asked for more than the limits, and the vehicle could not follow its
    # maximum climb command (rotors at their limit under the force).
    limits = _metrics(rec)["counters"]["limits"]
    assert limits.get("limit_z", 0) > 50 and limits.get("limit_xy", 0) > 20
    push = _track(s, 2.0, 3.5)
    assert float(np.max(s["u_raw_z"][push])) > LIMITS["u_z"] + 0.1
    assert float(np.min(s["z"][push])) < 0.5 and np.any(s["u_z"][push] == LIMITS["u_z"])
    gust = _track(s, 6.0, 8.0)
    assert float(np.min(s["u_raw_x"][gust])) < -LIMITS["u_x"]
    # No wind-up: once the force is gone the climb back does not overshoot the 1 m reference by
    # more than the braking from the climb limit takes, and after the gust the vehicle does not
    # swing far past the reference to the west.
    overshoot, swing = (0.05, 0.05) if gains == "paper" else (0.2, 0.25)
    assert float(np.max(s["z"][_track(s, 3.5)])) < 1.0 + overshoot
    assert float(np.min(s["x"][_track(s, 8.0)])) > -swing
    # And the hover is regained (true position).
    t_end = float(s["time_s"][s["phase"] == "track"].max())
    w = (truth["t"] > t_end - 1.0) & (truth["t"] < t_end)
    assert float(np.max(np.abs(truth["z"][w] - 1.0))) < 0.03 and float(np.max(np.abs(truth["x"][w]))) < 0.04
    assert_landed_and_disarmed(truth)


@pytest.mark.e2e
def test_geofence_breach_holds_at_the_boundary(tmp_path: Path) -> None:
    face = 0.15
    cfg = tmp_path / "fence.toml"
    cfg.write_text(f"[geofence]\nmin_enu_m = [-3.0, -3.0, 0.0]\nmax_enu_m = [{face}, 3.0, 2.5]\n")
    rec = tmp_path / "rec"
    proc = run_fly(rec, "--sim", "--lockstep", "--config", str(cfg), "--traj", "hover", "--duration", "10",
                   "--disturb", "t=2 wind 8 0 2 severe")
    assert proc.returncode == 0, proc.stderr
    s, truth = read_samples(rec / "samples.parquet"), read_truth(rec / "truth.csv")
    _commands_within_limits(s)
    sent = s["output"] != "none"
    beyond = sent & (s["x"] >= face)
    assert beyond.sum() > 60, "the gust did not push the vehicle through the face"
    # Never a command further out while at or beyond the face.
    assert np.all(s["u_x"][beyond] <= 0.0)
    # The breach is what the gust alone did, and the vehicle came back inside to stay.
    assert float(np.max(truth["x"])) < face + 0.35
    t_end = float(s["time_s"][s["phase"] == "track"].max())
    back = (truth["t"] > t_end - 3.0) & (truth["t"] < t_end)
    assert np.all(truth["x"][back] < face)
    assert_landed_and_disarmed(truth)
