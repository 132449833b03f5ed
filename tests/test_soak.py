"""Soak tests (``@pytest.mark.soak``, deselected by default; run them with ``pytest -m soak``):

* a 10-minute lockstep flight (circle) with continuous disturbances (an impulse, force or wind
  every 7 s) and one of two mocap sources flapping (out 1 s in every 6 s): it completes, no
  lockstep step is missed (every tick answered, one sample row per 1/120 s, no sync miss), and the
  ground station's memory (RSS from /proc, sampled every 2 s) grows by less than
  :data:`RSS_GROWTH_BOUND_MIB` after the first minute — the recording keeps every row in memory
  (about 14 MiB for 72 000 rows), the rest must be flat;
* a 2-minute real-time flight with the same faults: completes, overruns (ticks longer than a period)
  stay under 5 %, same memory bound.

What keeps the memory flat, and what these flights would catch: Rerun's file sink would keep the
RRD footer's manifest (some 450 B per chunk, about 200 chunks a second) in memory for the whole
flight, so the stream is written without a footer and compacted at the end, in a child process
(``rerun rrd optimize``); and a recorder copying every column once a second for its rewrite of
samples.parquet would grow with the flight, so the rows are immutable chunks read in place
(gcs/record/rerun_log.py, gcs/record/recorder.py)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.test_fault_tools import rss_kib
from tests.test_flight_failsafes import Flying, flying  # noqa: F401  (fixture)
from tests.test_fly_e2e import events, read_samples, read_truth

RSS_GROWTH_BOUND_MIB = 64.0
SAMPLE_EVERY_S = 2.0


def _config(tmp: Path, duration_s: float) -> tuple[Path, list[str]]:
    flaps = ", ".join(f"[{t:.1f}, {t + 1.0:.1f}]" for t in np.arange(20.0, duration_s + 40.0, 6.0))
    cfg = tmp / "soak.toml"
    cfg.write_text(f"""
[[sources]]
key = "vrpn_mocap/drone1/pose"
sigma_m = 0.001
[[sources]]
key = "optitrack/drone1/pose"
frame = "yup"
sigma_m = 0.002

[[sim.sources]]
key = "vrpn_mocap/drone1/pose"
[[sim.sources]]
key = "optitrack/drone1/pose"
frame = "yup"
dropouts = [{flaps}]
""")
    kinds = ["impulse x 0.3", "impulse z -0.3", "force y 1.0 2", "wind 2 45 3 light", "impulse yaw 0.3",
             "force x -1.0 2"]
    disturb = []
    for k, t in enumerate(np.arange(5.0, duration_s - 5.0, 7.0)):
        disturb += ["--disturb", f"t={t:.1f} {kinds[k % len(kinds)]}"]
    return cfg, disturb


def _soak(tmp: Path, flying: list[Flying], duration_s: float, lockstep: bool) -> tuple[dict[str, Any], list[int],  # noqa: F811
                                                                                       Path]:
    cfg, disturb = _config(tmp, duration_s)
    rec = tmp / "rec"
    f = Flying(rec, "--sim", *(["--lockstep"] if lockstep else []), "--config", str(cfg), "--traj", "circle",
               "--duration", f"{duration_s:g}", *disturb)
    flying.append(f)
    f.wait_event("approach -> track", 300.0)
    rss: list[int] = []
    started = time.monotonic()
    while f.proc.poll() is None:
        try:
            rss.append(rss_kib(f.proc.pid))
        except (FileNotFoundError, AssertionError):  # exiting
            break
        # Sampling pace, not a synchronisation: the loop ends when the flight does.
        time.sleep(SAMPLE_EVERY_S)
        assert time.monotonic() - started < 4 * duration_s + 300, "the soak flight did not end"
    code = f.finish(120.0)
    assert code == 0, f.stderr
    metrics: dict[str, Any] = json.loads((rec / "metrics.json").read_text())
    return metrics, rss, rec


def _check_memory(rss: list[int], period_s: float) -> float:
    after_first_minute = rss[int(60.0 / period_s):]
    assert len(after_first_minute) > 10
    growth_mib = (max(after_first_minute) - after_first_minute[0]) / 1024.0
    assert growth_mib < RSS_GROWTH_BOUND_MIB, f"RSS grew by {growth_mib:.1f} MiB after the first minute"
    return growth_mib


def _check_faults_were_there(rec: Path, metrics: dict[str, Any], n_disturbances: int) -> None:
    applied = [e for e in events(rec) if e["kind"] == "disturbance" and "applied by the plant" in e["text"]]
    assert len(applied) == n_disturbances, f"{len(applied)} of {n_disturbances} disturbances applied"
    s = read_samples(rec / "samples.parquet")
    track = s["phase"] == "track"
    # The flapping source was left out while it was gone, the flight never held.
    assert np.any(s["sources_used"][track] == 1.0) and np.any(s["sources_used"][track] == 2.0)
    assert "hold" not in set(s["phase"])
    truth = read_truth(rec / "truth.csv")
    assert truth["landed"][-1] == 1.0 and truth["armed"][-1] == 0.0


@pytest.mark.soak
@pytest.mark.timeout(3600)
def test_ten_minute_lockstep_soak(tmp_path: Path, flying: list[Flying]) -> None:  # noqa: F811
    duration = 600.0
    metrics, rss, rec = _soak(tmp_path, flying, duration, lockstep=True)
    # No missed tick: every step answered once, in order, no MAVLink drain gave up.
    s = read_samples(rec / "samples.parquet")
    assert metrics["loop"]["lockstep_sync_miss"] == 0
    assert np.allclose(s["dt_ms"][1:], 1000.0 / 120.0, atol=1e-6), "a lockstep step was skipped"
    assert metrics["loop"]["ticks"] == len(s["t"])
    assert float(s["t"][s["phase"] == "track"].max()) > duration - 0.1
    _check_faults_were_there(rec, metrics, len(np.arange(5.0, duration - 5.0, 7.0)))
    print(f"\nsoak lockstep: RSS samples (MiB) {[round(r / 1024) for r in rss[::15]]}")
    growth = _check_memory(rss, SAMPLE_EVERY_S)
    print(f"\nsoak lockstep: {metrics['loop']['ticks']} ticks, {metrics['loop'].get('speedup', 0):.1f}x real time, "
          f"RSS {rss[0] / 1024:.0f} -> {max(rss) / 1024:.0f} MiB, growth after 1 min {growth:.1f} MiB, "
          f"xy MAE {metrics['metrics']['xy']['mae']:.3f} m")


@pytest.mark.soak
@pytest.mark.timeout(1800)
def test_two_minute_real_time_soak(tmp_path: Path, flying: list[Flying]) -> None:  # noqa: F811
    duration = 120.0
    metrics, rss, rec = _soak(tmp_path, flying, duration, lockstep=False)
    ticks = metrics["loop"]["ticks"]
    assert metrics["loop"]["overruns"] < 0.05 * ticks, f"{metrics['loop']['overruns']} overruns in {ticks} ticks"
    _check_faults_were_there(rec, metrics, len(np.arange(5.0, duration - 5.0, 7.0)))
    print(f"\nsoak real time: RSS samples (MiB) {[round(r / 1024) for r in rss[::5]]}")
    growth = _check_memory(rss, SAMPLE_EVERY_S)
    print(f"\nsoak real time: {ticks} ticks, overruns {metrics['loop']['overruns']}, RSS {rss[0] / 1024:.0f} -> "
          f"{max(rss) / 1024:.0f} MiB, growth after 1 min {growth:.1f} MiB")
