"""The mocap emulator: PoseStamped bytes, rate, noise, latency, clock offset, frames, dropouts.

Byte layout is checked independently of ``gcs.wire.cdr``: against a buffer computed by hand
with ``struct`` and against rosbags' CDR deserialiser. Rate, noise, latency, frame and
clock offset are measured by a real Zenoh subscriber (the lockstep test driver).
"""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from gcs.wire.frames import euler_to_quat, quat_to_matrix, source_to_enu
from plant_sim.config import SourceConfig
from plant_sim.mocap import MocapEmulator
from tests.plant_driver import Pose, lockstep_plant

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
DT = 1.0 / 120.0


def _cdr(payload: bytes) -> Any:
    """rosbags' own parse of a PoseStamped payload."""
    return TYPESTORE.deserialize_cdr(payload, "geometry_msgs/msg/PoseStamped")


def _src(**kw: object) -> SourceConfig:
    return SourceConfig.model_validate(kw)


def _rotation_angle(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of R_a^T R_b, from the skew part (small angles)."""
    r = quat_to_matrix(q_a).T @ quat_to_matrix(q_b)
    return 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])


def test_payload_matches_hand_computed_bytes_and_rosbags() -> None:
    q = euler_to_quat(0.0, 0.0, 0.3)
    emu = MocapEmulator(
        [_src(noise_pos_m=0.0, noise_att_rad=0.0, latency_s=0.004, clock_offset_s=1000.0)], "drone1", 0, DT
    )
    pos = np.array([1.0, 2.0, 0.5])
    emu.record(0.0, pos, q)
    assert emu.deliveries(0.0) == []  # the first exposure is at 1/120 - 4 ms, delivered at 1/120
    emu.record(DT, pos, q)
    out = emu.deliveries(DT)
    assert [k for k, _ in out] == ["vrpn_mocap/drone1/pose"]
    payload = out[0][1]
    stamp = DT - 0.004 + 1000.0
    sec = int(stamp)
    nsec = round((stamp - sec) * 1e9)
    expected = (
        b"\x00\x01\x00\x00"  # CDR little-endian encapsulation
        + struct.pack("<i", sec)
        + struct.pack("<I", nsec)
        + struct.pack("<I", 6)
        + b"world\x00"
        + b"\x00" * 6  # 12 header bytes + 6 string bytes = 18, padded to 24 for the float64s
        + struct.pack("<3d", 1.0, 2.0, 0.5)
        + struct.pack("<4d", *q)
    )
    assert len(payload) == len(expected) == 84
    assert payload[:28] == expected[:28]
    # The doubles: the quaternion went through interpolation and normalisation, so allow an ulp or two.
    assert struct.unpack("<7d", payload[28:]) == pytest.approx(struct.unpack("<7d", expected[28:]), abs=1e-15)
    msg = _cdr(payload)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (sec, nsec, "world")
    assert (msg.pose.position.x, msg.pose.position.y, msg.pose.position.z) == (1.0, 2.0, 0.5)
    o = msg.pose.orientation
    assert (o.x, o.y, o.z, o.w) == pytest.approx(tuple(q), abs=1e-15)


def test_moving_vehicle_is_sampled_at_exposure_time() -> None:
    # 1 m/s east; a 200 Hz source with 7 ms latency between 120 Hz steps: linear interpolation is exact.
    emu = MocapEmulator([_src(rate_hz=200.0, noise_pos_m=0.0, noise_att_rad=0.0, latency_s=0.007,
                              clock_offset_s=5.0)], "drone1", 0, DT)
    q = np.array([0.0, 0.0, 0.0, 1.0])
    samples = []
    for k in range(240):
        t = k * DT
        emu.record(t, np.array([t, 0.0, 0.0]), q)
        samples += [p for _, p in emu.deliveries(t)]
    decoded = [_cdr(p) for p in samples]
    stamps = np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in decoded])
    xs = np.array([m.pose.position.x for m in decoded])
    # Deliveries at n / 200 s from the first exposure at or after t = 0 (n = 2) to the last step (239 / 120 s).
    assert len(decoded) == math.floor(239 / 120 * 200) - 2 + 1
    assert np.allclose(np.diff(stamps), 1 / 200, atol=2e-9)
    assert np.allclose(xs, stamps - 5.0, atol=1e-8)  # x = exposure time in sim seconds


def test_dropouts_and_occlusion_bursts() -> None:
    src = _src(dropouts=[[1.0, 1.5], [3.0, 3.25]], occlusion_rate_hz=2.0, occlusion_mean_s=0.1,
               noise_pos_m=0.0, noise_att_rad=0.0, clock_offset_s=0.0, latency_s=0.0)
    emu = MocapEmulator([src], "drone1", 7, DT)
    stamps = []
    n_steps = int(200 / DT)
    for k in range(n_steps):
        t = k * DT
        emu.record(t, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))
        for _, p in emu.deliveries(t):
            m = _cdr(p)
            stamps.append(m.header.stamp.sec + m.header.stamp.nanosec * 1e-9)
    s = np.array(stamps)
    assert not np.any((s >= 1.0) & (s < 1.5)) and not np.any((s >= 3.0) & (s < 3.25))
    st = emu.stats()["vrpn_mocap/drone1/pose"]
    assert st.dropped_dropout == 60 + 30
    assert st.published + st.dropped_dropout + st.dropped_occlusion == n_steps
    # Poisson bursts at 2 /s of mean 0.1 s hide about 2 * 0.1 / (1 + 2 * 0.1) = 1/6 of the samples...
    assert st.dropped_occlusion / n_steps == pytest.approx(1 / 6, abs=0.05)
    # ... in bursts (gaps of several samples), not scattered single losses.
    gaps = np.diff(s)[np.diff(s) > 1.5 * DT] / DT - 1
    gaps = gaps[(gaps < 55) | (gaps > 65)]  # without the two fixed dropouts
    assert np.mean(gaps) == pytest.approx(12.0, rel=0.3)


def test_same_seed_same_samples_other_seed_differs() -> None:
    def run(seed: int) -> list[bytes]:
        emu = MocapEmulator([_src(), _src(key="b/pose", occlusion_rate_hz=1.0)], "drone1", seed, DT)
        out = []
        for k in range(600):
            emu.record(k * DT, np.array([0.1 * k * DT, 0.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0]))
            out += [p for _, p in emu.deliveries(k * DT)]
        return out

    assert run(3) == run(3)
    assert run(3) != run(4)


def test_zenoh_subscriber_sees_rate_noise_latency_frames_and_offsets() -> None:
    yaw = 0.3
    start = (1.0, 2.0, 0.0)
    sources = [
        {"key": "vrpn_mocap/drone1/pose", "frame": "enu", "rate_hz": 120.0, "noise_pos_m": 0.001,
         "noise_att_rad": 0.004, "latency_s": 0.004, "clock_offset_s": 1000.0},
        {"key": "optitrack/drone1/pose", "frame": "yup", "rate_hz": 100.0, "noise_pos_m": 0.0,
         "noise_att_rad": 0.0, "latency_s": 0.010, "clock_offset_s": 50.0, "frame_id": "motive"},
        {"key": "vicon/drone1/pose", "frame": "ned", "rate_hz": 240.0, "noise_pos_m": 0.0,
         "noise_att_rad": 0.0, "latency_s": 0.0, "clock_offset_s": 0.0, "bias_enu_m": [0.01, -0.02, 0.0]},
    ]
    with lockstep_plant(sources=sources, initial_pos_enu_m=start, initial_yaw_rad=yaw) as (plant, d, _):
        d.run_for(10.0)
        truth_p = np.asarray(plant.vehicle.state.pos_enu_m)
        truth_q = np.asarray(plant.vehicle.state.quat_enu_xyzw)
    by_key: dict[str, list[Pose]] = {}
    for p in d.poses:
        by_key.setdefault(p.key, []).append(p)
    span = d.t_s

    # Source A: ENU, 120 Hz, 1 mm / 0.004 rad noise, 4 ms latency, stamps on a clock 1000 s ahead.
    a = by_key["vrpn_mocap/drone1/pose"]
    stamps = np.array([p.pose.stamp_s for p in a])
    assert len(a) == pytest.approx(120 * span, abs=2)
    assert np.allclose(np.diff(stamps), 1 / 120, atol=2e-9)
    latency = np.array([p.arrival_s for p in a]) - (stamps - 1000.0)
    assert np.max(np.abs(latency - 0.004)) < 2e-9
    pos = np.array([p.pose.position for p in a])
    assert np.std(pos, axis=0) == pytest.approx([0.001] * 3, rel=0.15)
    assert np.mean(pos, axis=0) == pytest.approx(truth_p, abs=2e-4)
    rv = np.array([_rotation_angle(truth_q, np.array(p.pose.orientation_xyzw)) for p in a])
    assert np.std(rv, axis=0) == pytest.approx([0.004] * 3, rel=0.15)
    assert np.allclose(np.linalg.norm([p.pose.orientation_xyzw for p in a], axis=1), 1.0, atol=1e-12)

    # Source B: Motive Y-up, 100 Hz: each sample arrives with the first tick at or after its delivery.
    b = by_key["optitrack/drone1/pose"]
    assert len(b) == pytest.approx(100 * span, abs=2)
    sb = np.array([p.pose.stamp_s for p in b])
    assert np.allclose(np.diff(sb), 0.01, atol=2e-9)
    lat_b = np.array([p.arrival_s for p in b]) - (sb - 50.0)
    assert np.all(lat_b >= 0.010 - 1e-9) and np.all(lat_b <= 0.010 + 1 / 120 + 1e-9)
    assert b[0].pose.frame_id == "motive"
    raw = np.array(b[-1].pose.position)
    assert raw == pytest.approx((truth_p[0], truth_p[2], -truth_p[1]), abs=1e-9)  # (x, z, -y): Y up
    p_enu, q_enu = source_to_enu(raw, b[-1].pose.orientation_xyzw, "yup")
    assert p_enu == pytest.approx(truth_p, abs=1e-9)
    assert np.linalg.norm(_rotation_angle(truth_q, q_enu)) < 1e-9

    # Source C: NED, 240 Hz, with a calibration bias (ENU).
    c = by_key["vicon/drone1/pose"]
    assert len(c) == pytest.approx(240 * span, abs=3)
    p_enu, q_enu = source_to_enu(c[-1].pose.position, c[-1].pose.orientation_xyzw, "ned")
    assert p_enu == pytest.approx(truth_p + np.array([0.01, -0.02, 0.0]), abs=1e-9)
    assert np.linalg.norm(_rotation_angle(truth_q, q_enu)) < 1e-9
    assert math.atan2(2 * (q_enu[3] * q_enu[2]), 1 - 2 * q_enu[2] ** 2) == pytest.approx(yaw, abs=1e-6)

    # Every payload is a well-formed CDR PoseStamped for an independent parser too.
    for p in (a[0], b[0], c[0]):
        m = _cdr(p.payload)
        assert m.pose.position.x == p.pose.position[0]
