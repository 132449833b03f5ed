"""Mocap faults in SITL flights (``gcs fly --sim --lockstep``), outcomes asserted from the plant's
truth.csv: dropouts of 50 ms (ride through), 300 ms (hold, then resume) and 2 s (land); one of two
sources lost; a source whose latency grows; bad payloads published into a live flight.

Hover flights: tracking starts 7-9.5 s of sim time after the plant starts (take-off, settle,
approach), so faults at 11 s fall in the tracking phase (each test checks that)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs.wire.cdr import encode_pose_stamped
from plant_sim.config import SourceConfig as PlantSource
from plant_sim.mocap import MocapEmulator
from tests.helpers import free_tcp_port, wait_for
from tests.test_flight_failsafes import Flying, flying  # noqa: F401  (fixture)
from tests.test_fly_e2e import assert_landed_and_disarmed, events, read_samples, read_truth, run_fly
from tests.test_fuzz_mocap import BAD_INPUTS

FAULT_AT_S = 11.0
KEY = "vrpn_mocap/drone1/pose"


def _config(tmp: Path, text: str) -> Path:
    path = tmp / "fault.toml"
    path.write_text(text)
    return path


def _window(truth: dict[str, np.ndarray], t0: float, t1: float) -> np.ndarray:
    out: np.ndarray = (truth["t"] >= t0) & (truth["t"] < t1)
    return out


def _hover_error_m(truth: dict[str, np.ndarray], t0: float, t1: float) -> float:
    w = _window(truth, t0, t1)
    return float(np.max(np.hypot(truth["x"][w], truth["y"][w]) + np.abs(truth["z"][w] - 1.0)))


def _runs(phases: np.ndarray) -> list[str]:
    """The phases in order, consecutive repeats collapsed (track, hold, track stays three entries)."""
    return [str(p) for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]


def _track_end_s(s: dict[str, np.ndarray]) -> float:
    return float(s["time_s"][s["phase"] == "track"].max())


def _metrics(rec: Path) -> dict[str, Any]:
    out: dict[str, Any] = json.loads((rec / "metrics.json").read_text())
    return out


def test_latency_growth_delays_exposure_by_the_growing_amount() -> None:
    src = PlantSource.model_validate({"rate_hz": 100.0, "latency_s": 0.01, "latency_growth_s_per_s": 0.05,
                                      "noise_pos_m": 0.0, "noise_att_rad": 0.0})
    emu = MocapEmulator([src], "drone1", 0, 0.01)
    stamps: dict[float, float] = {}
    for k in range(0, 1001):
        t = k * 0.01
        emu.record(t, np.array([t, 0.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0]))  # moving at 1 m/s east
        for _, payload in emu.deliveries(t):
            from gcs.wire.cdr import decode_pose_stamped

            p = decode_pose_stamped(payload)
            stamps[round(t, 6)] = p.stamp_s
            assert p.position[0] == pytest.approx(p.stamp_s, abs=1e-9)  # the pose is that of its exposure
    for d in (1.0, 5.0, 10.0):
        assert d - stamps[d] == pytest.approx(0.01 + 0.05 * d, abs=1e-9)


@pytest.mark.e2e
@pytest.mark.parametrize(("gap_s", "outcome"), [(0.05, "ride through"), (0.3, "hold"), (2.0, "land")])
def test_mocap_dropout(tmp_path: Path, gap_s: float, outcome: str) -> None:
    cfg = _config(tmp_path, f'[[sim.sources]]\nkey = "{KEY}"\ndropouts = [[{FAULT_AT_S}, {FAULT_AT_S + gap_s}]]\n')
    rec = tmp_path / "rec"
    proc = run_fly(rec, "--sim", "--lockstep", "--config", str(cfg), "--traj", "hover", "--duration", "6")
    assert "Traceback" not in proc.stderr
    truth, s = read_truth(rec / "truth.csv"), read_samples(rec / "samples.parquet")
    phases = _runs(s["phase"])
    track = s["phase"] == "track"
    assert s["time_s"][track].min() < FAULT_AT_S < s["time_s"][track].max(), "the dropout must hit the tracking phase"
    sent = s["output"] != "none"
    assert np.all(np.isfinite(s["u_x"][sent]) & np.isfinite(s["u_z"][sent])), "a NaN was commanded"
    counters = _metrics(rec)["counters"]
    if outcome == "ride through":
        assert proc.returncode == 0, proc.stderr
        assert "hold" not in phases
        # The fusion's 50 ms staleness passed for a tick or two: the last command was kept.
        assert counters["flight"].get("ride_through_ticks", 0) >= 1
        assert _hover_error_m(truth, FAULT_AT_S - 1.0, _track_end_s(s)) < 0.03
        assert_landed_and_disarmed(truth)
    elif outcome == "hold":
        assert proc.returncode == 0, proc.stderr
        assert phases[:6] == ["preflight", "arming", "takeoff", "approach", "track", "hold"]
        assert phases[6:] == ["track", "land", "landed", "done"]
        assert counters["sequencer"]["failsafe_hold"] == 1 and counters["sequencer"]["failsafe_resume"] == 1
        hold = s["phase"] == "hold"
        assert np.all(s["u_x"][hold] == 0.0) and np.all(s["u_z"][hold] == 0.0)
        # Held in place (zero velocity) and back on the reference after: never more than 3 cm off.
        assert _hover_error_m(truth, FAULT_AT_S - 1.0, _track_end_s(s)) < 0.03
        assert any("mocap back after" in e["text"] for e in events(rec))
        assert_landed_and_disarmed(truth)
    else:
        assert proc.returncode == 3, proc.stderr
        assert "mocap lost for more than 1 s: landed by the failsafe" in proc.stderr
        assert phases[-4:] == ["hold", "failsafe_land", "landed", "done"]
        assert "track" not in phases[phases.index("hold"):], "resumed tracking after the land decision"
        # Landed where it stopped, by the autopilot (AUTO.LAND), though the mocap came back mid-descent.
        assert_landed_and_disarmed(truth)
        assert "AUTO.LAND" in set(truth["mode"][truth["t"] > FAULT_AT_S + 1.1])
        assert math.hypot(truth["x"][-1], truth["y"][-1]) < 0.1


@pytest.mark.e2e
def test_one_of_two_sources_lost_for_good(tmp_path: Path) -> None:
    cfg = _config(tmp_path, f"""
[[sources]]
key = "{KEY}"
sigma_m = 0.001
[[sources]]
key = "optitrack/drone1/pose"
frame = "yup"
sigma_m = 0.002

[[sim.sources]]
key = "{KEY}"
dropouts = [[{FAULT_AT_S}, 1000.0]]
[[sim.sources]]
key = "optitrack/drone1/pose"
frame = "yup"
""")
    rec = tmp_path / "rec"
    proc = run_fly(rec, "--sim", "--lockstep", "--config", str(cfg), "--traj", "hover", "--duration", "4")
    assert proc.returncode == 0, proc.stderr
    s, truth = read_samples(rec / "samples.parquet"), read_truth(rec / "truth.csv")
    assert "hold" not in set(s["phase"])
    after = s["time_s"] > FAULT_AT_S + 0.1
    assert np.all(s["sources_used"][after & (s["output"] == "control")] == 1.0)
    assert _hover_error_m(truth, FAULT_AT_S - 1.0, _track_end_s(s)) < 0.03
    assert_landed_and_disarmed(truth)


@pytest.mark.e2e
def test_a_source_with_growing_latency_is_dropped_and_the_other_carries_on(tmp_path: Path) -> None:
    # The best source's delay grows by 20 ms per second: 0.1 s beyond its start after 5 s.
    # Its samples then describe the past and are rejected as 'late'; the second source flies on.
    cfg = _config(tmp_path, f"""
[[sources]]
key = "{KEY}"
sigma_m = 0.001
[[sources]]
key = "b/drone1/pose"
sigma_m = 0.002

[[sim.sources]]
key = "{KEY}"
latency_growth_s_per_s = 0.02
[[sim.sources]]
key = "b/drone1/pose"
""")
    rec = tmp_path / "rec"
    proc = run_fly(rec, "--sim", "--lockstep", "--config", str(cfg), "--traj", "circle", "--duration", "8")
    assert proc.returncode == 0, proc.stderr
    m = _metrics(rec)
    late = {src["key"]: src["rejected"].get("late", 0) for src in m["sources"]}
    assert late[KEY] > 1000 and late["b/drone1/pose"] == 0
    assert m["counters"]["flight"]["mocap_rejected_late"] == late[KEY]
    # Flown on the second source: the circle as well as with a clean one (tests/test_fly_e2e: < 0.6 m).
    assert m["metrics"]["xy"]["mae"] < 0.6
    assert_landed_and_disarmed(read_truth(rec / "truth.csv"))


@pytest.mark.e2e
def test_a_single_source_with_growing_latency_fails_safe(tmp_path: Path) -> None:
    # Without the 'late' check this flight would "complete" a circle metres off its reference,
    # flying on poses up to 0.6 s old. The source is dropped once 0.1 s late: hold, then land.
    cfg = _config(tmp_path, f'[[sim.sources]]\nkey = "{KEY}"\nlatency_growth_s_per_s = 0.01\n')
    rec = tmp_path / "rec"
    proc = run_fly(rec, "--sim", "--lockstep", "--config", str(cfg), "--traj", "hover", "--duration", "8")
    assert proc.returncode == 3, proc.stderr
    assert "mocap lost for more than 1 s: landed by the failsafe" in proc.stderr
    s, truth = read_samples(rec / "samples.parquet"), read_truth(rec / "truth.csv")
    assert "track" in set(s["phase"]) and _runs(s["phase"])[-4:] == ["hold", "failsafe_land", "landed", "done"]
    assert _metrics(rec)["counters"]["flight"]["mocap_rejected_late"] > 0
    assert_landed_and_disarmed(truth)
    assert float(np.max(np.hypot(truth["x"], truth["y"]))) < 0.1  # never wandered on stale poses


# --- bad payloads published into a live flight ---------------------------------------------------------

INJECTED = ("truncated", "oversized", "wrong_encapsulation_xcdr2", "wrong_type_transform_stamped",
            "nan_position", "inf_position", "zero_quaternion", "non_unit_quaternion", "absurd_jump_1km",
            "switched_frame_id")


def _rogue_payloads(stamp_s: float) -> list[tuple[str, bytes]]:
    """Each bad kind, built around a plausible stamp (mocap stamps here are sim time)."""
    out = []
    for name in INJECTED:
        data, _ = BAD_INPUTS[name]
        if name in ("nan_position", "inf_position", "zero_quaternion", "non_unit_quaternion", "absurd_jump_1km",
                    "switched_frame_id"):
            from gcs.wire.cdr import decode_pose_stamped

            p = decode_pose_stamped(data)
            data = encode_pose_stamped(stamp_s, p.position, p.orientation_xyzw, p.frame_id)
        out.append((name, data))
    # Stamps going backwards and duplicated frames: an old frame, re-sent.
    out.append(("stamp_backwards", encode_pose_stamped(1.0, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0))))
    return out


@pytest.mark.e2e
def test_bad_payloads_published_into_a_live_flight_are_counted_and_change_nothing(
        tmp_path: Path, flying: list[Flying]) -> None:  # noqa: F811
    from gcs.core.fusion import RejectReason
    from gcs.wire import simproto
    from gcs.wire.zenoh_conf import as_options, open_session

    rec = tmp_path / "rec"
    # Zenoh peers do not forward between peers: the rogue reaches the ground station through an
    # extra loopback listener of its own (as it would through a lab's router).
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    f = Flying(rec, "--sim", "--lockstep", "--traj", "hover", "--duration", "8", "--zenoh-listen", endpoint)
    flying.append(f)
    f.wait_event("approach -> track", 120.0)
    args = [str(a) for a in f.proc.args]  # type: ignore[union-attr]
    plant_endpoint = args[args.index("--zenoh-connect") + 1]
    session = open_session(as_options(connect=[endpoint, plant_endpoint]))
    ticks: list[int] = []
    clock = session.declare_subscriber(simproto.clock_key("drone1"), lambda _s: ticks.append(1))
    try:
        pub = session.declare_publisher(KEY)
        # A put before the ground station's subscriber is routed to us reaches nobody.
        wait_for(lambda: bool(pub.matching_status.matching), 30.0, "the ground station's mocap subscriber")
        sent: dict[str, int] = {}
        # A rogue publisher on the vehicle's own key: five rounds of every bad kind, one payload per
        # lockstep step (all at once they would land in one step and mostly be dropped, counted as
        # 'rate', before they are decoded: the source's burst budget is 8 samples).
        t_stamp = 12.0
        for _ in range(5):
            for name, data in _rogue_payloads(t_stamp):
                seen = len(ticks)
                wait_for(lambda seen=seen: len(ticks) > seen, 10.0, "the next lockstep tick")  # type: ignore[misc]
                pub.put(data)
                sent[name] = sent.get(name, 0) + 1
            t_stamp += 0.01
        pub.undeclare()
    finally:
        clock.undeclare()
        session.close()
    code = f.finish(120.0)
    assert code == 0, f.stderr
    m = _metrics(rec)
    flight = m["counters"]["flight"]
    for name in ("truncated", "oversized", "bad_encapsulation", "nonfinite", "bad_quaternion", "frame_changed"):
        assert flight.get(f"mocap_rejected_{name}", 0) >= 5, (name, flight)
    # The rest are plausible-looking frames from another clock or place: jump, out of order, late.
    others = sum(flight.get(f"mocap_rejected_{r.value}", 0) for r in (RejectReason.JUMP, RejectReason.OUT_OF_ORDER,
                                                                      RejectReason.LATE, RejectReason.DUPLICATE))
    assert others >= 10
    assert sum(v for k, v in flight.items() if k.startswith("mocap_rejected_")) >= sum(sent.values()) - 5
    truth, s = read_truth(rec / "truth.csv"), read_samples(rec / "samples.parquet")
    assert "hold" not in set(s["phase"])
    assert _hover_error_m(truth, 10.0, _track_end_s(s)) < 0.03
    assert_landed_and_disarmed(truth)


@pytest.mark.e2e
def test_mocap_rejections_are_shown_as_events(tmp_path: Path, flying: list[Flying]) -> None:  # noqa: F811
    from gcs.wire.zenoh_conf import as_options, open_session

    rec = tmp_path / "rec"
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    f = Flying(rec, "--sim", "--lockstep", "--traj", "hover", "--duration", "4", "--zenoh-listen", endpoint)
    flying.append(f)
    f.wait_event("approach -> track", 120.0)
    session = open_session(as_options(connect=[endpoint]))
    try:
        pub = session.declare_publisher(KEY)
        # A put before the ground station's subscriber is routed to us reaches nobody.
        wait_for(lambda: bool(pub.matching_status.matching), 30.0, "the ground station's mocap subscriber")
        pub.put(BAD_INPUTS["truncated"][0])
        pub.put(_rogue_payloads(9.0)[4][1])  # NaN position
        pub.undeclare()
    finally:
        session.close()
    assert f.finish(120.0) == 0, f.stderr
    texts = [e["text"] for e in events(rec)]
    assert any("truncated" in t and KEY in t for t in texts), texts
    assert any("nonfinite" in t and KEY in t for t in texts), texts
