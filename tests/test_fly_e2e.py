"""End to end: the ``gcs fly`` command as a subprocess against the SITL plant it starts (``--sim``),
over real Zenoh and real MAVLink on 127.0.0.1, checked from the recording and the plant's truth.csv.

Lockstep flights are deterministic and run faster than real time; one real-time flight checks the
README's main command path (``--sim`` without ``--lockstep``)."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest

from gcs.core.flight_metrics import compute_metrics
from tests.helpers import free_tcp_port, free_udp_port

FLY_TIMEOUT_S = 240.0


def fly_command(record: Path, *extra: str, quiet: bool = True) -> list[str]:
    """``gcs fly`` with free loopback endpoints, no viewer, recording into ``record``."""
    cmd = [sys.executable, "-m", "gcs", "fly",
           "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}",
           "--zenoh-connect", f"tcp/127.0.0.1:{free_tcp_port()}",
           "--viewer", "none", "--record", str(record)]
    if quiet:
        cmd.append("--quiet")
    return cmd + list(extra)


def run_fly(record: Path, *extra: str, timeout_s: float = FLY_TIMEOUT_S) -> subprocess.CompletedProcess[str]:
    """Run a flight to its end (killed, and the test failed, after ``timeout_s`` of wall time)."""
    env = {**os.environ, "COLUMNS": "200"}
    proc = subprocess.run(fly_command(record, *extra), capture_output=True, text=True, timeout=timeout_s, env=env,
                          stdin=subprocess.DEVNULL)
    # Rich wraps long lines; tests compare sentences with the whitespace normalised.
    return subprocess.CompletedProcess(proc.args, proc.returncode, " ".join(proc.stdout.split()),
                                       " ".join(proc.stderr.split()))


def read_truth(path: Path) -> dict[str, np.ndarray]:
    """truth.csv (docs/PROTOCOL.md 'Ground truth') as columns; ``mode`` stays text."""
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert rows, f"{path} is empty"
    out: dict[str, Any] = {}
    for key in rows[0]:
        vals = [r[key] for r in rows]
        out[key] = np.array(vals) if key == "mode" else np.array([float(v) for v in vals])
    return out


def read_samples(path: Path) -> dict[str, np.ndarray]:
    table = pq.read_table(path)
    return {name: np.asarray(table.column(name).to_numpy(zero_copy_only=False)) for name in table.column_names}


def truth_at(truth: dict[str, np.ndarray], t_s: np.ndarray, col: str) -> np.ndarray:
    out: np.ndarray = np.interp(t_s, truth["t"], truth[col])
    return out


def assert_landed_and_disarmed(truth: dict[str, np.ndarray]) -> None:
    assert truth["landed"][-1] == 1.0 and truth["armed"][-1] == 0.0, \
        f"plant ends with landed={truth['landed'][-1]}, armed={truth['armed'][-1]}, mode={truth['mode'][-1]}"
    assert truth["z"][-1] < 0.05
    assert truth["armed"].max() == 1.0 and truth["z"].max() > 0.5, "the vehicle never flew"


def check_recording(rec: Path, *, real_time: bool = False) -> dict[str, Any]:
    """The files exist; metrics.json's numbers are what samples.parquet gives (recomputed twice:
    with the project's function and independently here); returns metrics.json.

    Lockstep (default): a tick for every step of the tracking phase, each with a pose. ``real_time``:
    the loop ticks on mocap arrivals, so a busy machine coalesces late samples into fewer ticks and
    a tick can find no fresh pose (its row has NaN position; the metrics leave such rows out, as
    :func:`gcs.core.flight_metrics.compute_metrics` documents). Then the tracking phase must still cover
    the whole trajectory, and the independent recomputation uses the rows with a pose."""
    for name in ("metrics.json", "samples.parquet", "flight.rrd", "config.toml", "events.jsonl"):
        assert (rec / name).is_file(), f"{name} missing in {rec}"
    metrics: dict[str, Any] = json.loads((rec / "metrics.json").read_text())
    table = pq.read_table(rec / "samples.parquet")
    rate = metrics["rate_hz"]
    again = compute_metrics(table, rate)
    assert set(again) == set(metrics["metrics"]) == {"x", "y", "z", "yaw", "xy"}
    for ch, vals in again.items():
        assert vals == pytest.approx(metrics["metrics"][ch], rel=1e-12), ch
    s = read_samples(rec / "samples.parquet")
    track = s["phase"] == "track"
    dt = 1.0 / rate
    t_all = s["t"][track]
    assert t_all[0] == pytest.approx(0.0, abs=1e-9) and np.all(np.diff(t_all) > 0)
    if real_time:
        # The whole trajectory was tracked (to its last period), and most ticks had a pose.
        assert t_all[-1] > metrics["duration_s"] - 2 * dt, f"tracking ended at t = {t_all[-1]:.3f} s"
        posed = track & np.isfinite(s["x"]) & np.isfinite(s["y"]) & np.isfinite(s["z"]) & np.isfinite(s["yaw"])
        assert posed.sum() > 0.5 * track.sum(), f"{posed.sum()} of {track.sum()} tracking ticks had a pose"
        track = posed
    else:
        assert track.sum() > 0.9 * metrics["duration_s"] * rate
    t = s["t"][track]
    for ch in ("x", "y", "z"):
        e = np.abs(s[f"{ch}_ref"][track] - s[ch][track])
        m = metrics["metrics"][ch]
        assert m["mae"] == pytest.approx(float(np.mean(e)), rel=1e-9)
        assert m["iae"] == pytest.approx(float(np.sum(e) * dt), rel=1e-9)
        assert m["itae"] == pytest.approx(float(np.sum(t * e) * dt), rel=1e-9)
    exy = np.hypot(s["x_ref"][track] - s["x"][track], s["y_ref"][track] - s["y"][track])
    assert metrics["metrics"]["xy"]["mae"] == pytest.approx(float(np.mean(exy)), rel=1e-9)
    eyaw = np.abs((s["yaw_ref"][track] - s["yaw"][track] + math.pi) % (2 * math.pi) - math.pi)
    assert metrics["metrics"]["yaw"]["mae"] == pytest.approx(float(np.mean(eyaw)), rel=1e-9)
    lat = s["latency_ms"][np.isfinite(s["latency_ms"])]
    assert metrics["loop"]["latency_ms"]["p50"] == pytest.approx(float(np.percentile(lat, 50)))
    assert metrics["loop"]["latency_ms"]["max"] == pytest.approx(float(lat.max()))
    assert metrics["loop"]["ticks"] == len(s["t"])
    # Nothing non-finite was commanded, ever.
    for ch in ("u_x", "u_y", "u_z", "u_yaw"):
        u = s[ch]
        assert np.all(np.isfinite(u[s["output"] != "none"]))
    return metrics


def check_rrd(path: Path) -> None:
    from rerun.chunk import RrdReader

    paths = {str(p) for p in RrdReader(str(path)).store().schema().entity_paths()}
    for ch in ("x", "y", "z", "yaw"):
        for series in ("ref", "actual", "cmd"):
            assert f"/channels/{ch}/{series}" in paths, f"/channels/{ch}/{series} not in flight.rrd"
    assert "/world/vehicle" in paths


def fly_ok(rec: Path, *extra: str) -> tuple[dict[str, Any], dict[str, np.ndarray], subprocess.CompletedProcess[str]]:
    proc = run_fly(rec, *extra)
    assert proc.returncode == 0, f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    assert "Traceback" not in proc.stderr
    metrics = check_recording(rec)
    truth = read_truth(rec / "truth.csv")
    assert_landed_and_disarmed(truth)
    return metrics, truth, proc


def tracking_truth_error(samples: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> np.ndarray:
    """The *true* planar error to the reference during tracking (truth.csv against x_ref, y_ref)."""
    track = samples["phase"] == "track"
    t = samples["time_s"][track]
    out: np.ndarray = np.hypot(truth_at(truth, t, "x") - samples["x_ref"][track],
                               truth_at(truth, t, "y") - samples["y_ref"][track])
    return out


@pytest.mark.e2e
@pytest.mark.parametrize(("controller", "autopilot", "bound_m"), [
    ("hodfc", "px4", 0.6), ("pid", "px4", 1.2), ("adrc", "px4", 0.3), ("hodfc", "ardupilot", 0.6),
])
def test_lockstep_circle_flight(tmp_path: Path, controller: str, autopilot: str, bound_m: float) -> None:
    rec = tmp_path / "rec"
    metrics, truth, proc = fly_ok(rec, "--sim", "--lockstep", "--controller", controller, "--autopilot", autopilot,
                                  "--traj", "circle", "--duration", "12")
    check_rrd(rec / "flight.rrd")
    assert metrics["controller"] == controller and metrics["trajectory"] == "circle"
    assert metrics["flavour"] == autopilot and metrics["outcome"] == "completed"
    assert metrics["loop"]["mode"] == "lockstep" and metrics["loop"]["lockstep_sync_miss"] == 0
    xy = metrics["metrics"]["xy"]["mae"]
    # Honest bounds, loose enough for the laws as tuned (paper: HODFC 0.32 m, PID 0.72 m on this circle).
    assert 0.0 < xy < bound_m
    # The recorded pose is the true one (mocap noise and latency only): the metrics mean what they say.
    s = read_samples(rec / "samples.parquet")
    err = tracking_truth_error(s, truth)
    assert abs(float(np.mean(err)) - xy) < 0.05
    assert "completed" in proc.stdout and "xy (m)" in proc.stdout


@pytest.mark.e2e
def test_lockstep_is_deterministic(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    for rec in (a, b):
        fly_ok(rec, "--sim", "--lockstep", "--traj", "sine-z", "--duration", "3", "--seed", "7")
    sa, sb = read_samples(a / "samples.parquet"), read_samples(b / "samples.parquet")
    assert len(sa["t"]) == len(sb["t"])
    for col in ("x", "y", "z", "yaw", "u_x", "u_y", "u_z", "u_yaw"):
        assert np.array_equal(sa[col], sb[col], equal_nan=True), f"{col} differs between identical runs"


@pytest.mark.e2e
def test_real_time_sim_flight(tmp_path: Path) -> None:
    """The README's main command, shortened: `gcs fly --sim --controller hodfc --traj circle`."""
    rec = tmp_path / "rec"
    proc = run_fly(rec, "--sim", "--controller", "hodfc", "--traj", "circle", "--duration", "4")
    assert proc.returncode == 0, f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    assert "Traceback" not in proc.stderr
    # Real time on a shared machine: ticks follow mocap arrivals, so their number depends on the load
    # (not asserted); what the flight did is asserted from the plant's truth.
    metrics = check_recording(rec, real_time=True)
    truth = read_truth(rec / "truth.csv")
    assert_landed_and_disarmed(truth)
    assert metrics["loop"]["mode"] == "mocap" and metrics["outcome"] == "completed"
    assert metrics["metrics"]["xy"]["mae"] < 0.8
    # The recorded error is the true one: the planar error of the plant's own position (at the
    # pose's stamp, the plant's clock) to the reference, over the ticks with a pose, is the metric.
    s = read_samples(rec / "samples.parquet")
    posed = (s["phase"] == "track") & np.isfinite(s["x"]) & np.isfinite(s["stamp"])
    stamp = s["stamp"][posed]
    err = np.hypot(truth_at(truth, stamp, "x") - s["x_ref"][posed], truth_at(truth, stamp, "y") - s["y_ref"][posed])
    assert abs(float(np.mean(err)) - metrics["metrics"]["xy"]["mae"]) < 0.05


def _write_config(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


TWO_SOURCES = """
[[sources]]
key = "vrpn_mocap/drone1/pose"
sigma_m = 0.002
[[sources]]
key = "optitrack/drone1/pose"
frame = "yup"
sigma_m = 0.004

[[sim.sources]]
key = "vrpn_mocap/drone1/pose"
noise_pos_m = 0.002
[[sim.sources]]
key = "optitrack/drone1/pose"
frame = "yup"
noise_pos_m = 0.004
latency_s = 0.008
"""
# The better source alone: 2 mm per axis, 3.5 mm RMS in 3D (the worse one: 6.9 mm). Weighted by
# 1/sigma^2 the two give 1.79 mm per axis, 3.1 mm in 3D: about 10 % better than the better one.
BETTER_RMS_M = 0.002 * math.sqrt(3)


@pytest.fixture(scope="module")
def two_source_flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], float, float]:
    """One hover flight with two sources of different noise: (metrics, fused RMS error m, share fused)."""
    tmp = tmp_path_factory.mktemp("two_sources")
    cfg = _write_config(tmp / "two.toml", TWO_SOURCES)
    rec = tmp / "rec"
    metrics, truth, _ = fly_ok(rec, "--sim", "--lockstep", "--config", str(cfg), "--traj", "hover", "--duration", "6")
    s = read_samples(rec / "samples.parquet")
    track = s["phase"] == "track"
    t = s["time_s"][track]
    err = np.sqrt(sum((s[c][track] - truth_at(truth, t, c)) ** 2 for c in ("x", "y", "z")))
    return metrics, float(np.sqrt(np.mean(err**2))), float(np.mean(s["sources_used"][track] == 2))


@pytest.mark.e2e
def test_two_sources_with_different_noise_fly_fine(two_source_flight: tuple[dict[str, Any], float, float]) -> None:
    metrics, rms, fused_share = two_source_flight
    assert fused_share > 0.95, "both sources were not fused"
    assert all(src["accepted"] > 500 for src in metrics["sources"])
    # Far from the worse source (6.9 mm).
    assert rms < 1.5 * BETTER_RMS_M, f"fused RMS error {rms * 1000:.2f} mm"


@pytest.mark.e2e
def test_two_sources_fuse_no_worse_than_the_better(two_source_flight: tuple[dict[str, Any], float, float]) -> None:
    # In lockstep both samples of a step arrive at the step's time, so the fusion averages them
    # without extrapolating (extrapolating a full period on a two-sample velocity would be worse
    # than the better source alone).
    _, rms, _ = two_source_flight
    assert rms <= 0.97 * BETTER_RMS_M, f"fused RMS error {rms * 1000:.2f} mm, better source alone {BETTER_RMS_M * 1000:.2f} mm"


@pytest.mark.e2e
def test_a_source_dropping_out_and_a_biased_source_do_not_disturb(tmp_path: Path) -> None:
    # A (best) drops out for 1.5 s in the middle of tracking, B carries on; C is off by 1 m (a
    # mis-calibrated second system) and must be left out, also while A is gone.
    cfg = _write_config(tmp_path / "three.toml", """
[[sources]]
key = "a/drone1/pose"
sigma_m = 0.001
[[sources]]
key = "b/drone1/pose"
sigma_m = 0.002
[[sources]]
key = "c/drone1/pose"
sigma_m = 0.005

[[sim.sources]]
key = "a/drone1/pose"
noise_pos_m = 0.001
dropouts = [[11.0, 12.5]]
[[sim.sources]]
key = "b/drone1/pose"
noise_pos_m = 0.002
[[sim.sources]]
key = "c/drone1/pose"
noise_pos_m = 0.005
bias_enu_m = [1.0, 0.0, 0.0]
""")
    rec = tmp_path / "rec"
    metrics, truth, _ = fly_ok(rec, "--sim", "--lockstep", "--config", str(cfg), "--traj", "hover", "--duration", "8")
    s = read_samples(rec / "samples.parquet")
    track = s["phase"] == "track"
    t = s["time_s"][track]
    assert t.min() < 11.0 and t.max() > 12.5, "the dropout must fall in the tracking phase"
    assert "hold" not in set(s["phase"]), "a lost source must not trigger the mocap failsafe"
    err = tracking_truth_error(s, truth)
    assert err.max() < 0.05, f"true hover error reached {err.max():.3f} m"
    during = (t > 11.1) & (t < 12.4)
    assert np.all(s["sources_used"][track][during] == 1.0)
    src = {x["key"]: x for x in metrics["sources"]}
    assert src["c/drone1/pose"]["excluded"] > 0.9 * track.sum()


@pytest.mark.e2e
def test_large_mocap_clock_offset(tmp_path: Path) -> None:
    # The camera system stamps in Unix time (1.7e9 s), the flight clock is sim time from 0.
    cfg = _write_config(tmp_path / "offset.toml", """
[[sim.sources]]
key = "vrpn_mocap/drone1/pose"
clock_offset_s = 1.7e9
""")
    rec = tmp_path / "rec"
    fly_ok(rec, "--sim", "--lockstep", "--config", str(cfg), "--traj", "hover", "--duration", "3")
    s = read_samples(rec / "samples.parquet")
    stamps = s["stamp"][np.isfinite(s["stamp"])]
    assert stamps.min() > 1.7e9


def events(rec: Path) -> list[dict[str, Any]]:
    path = rec / "events.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def phases_of(rec: Path) -> list[str]:
    return [e["text"] for e in events(rec) if e["kind"] == "phase"]


def contains(texts: Sequence[str], part: str) -> bool:
    return any(part in t for t in texts)
