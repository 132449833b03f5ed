"""Bad mocap input at the fusion (pure, deterministic): every kind a mocap source can send gets
its own named, counted rejection and never moves the fused pose; plus property tests that mix a
clean stream with adversarial payloads and flip bits in valid ones.

(tests/test_fusion.py has the one-of-each rejection table and random-bytes / random-sequence
properties; tests/test_fault_mocap.py injects these payloads into a live SITL flight.)"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.core.config import FusionConfig, SourceConfig
from gcs.core.fusion import RATE_BURST, Fusion, RejectReason
from gcs.wire import frames
from gcs.wire.cdr import ENCAP_CDR_LE, encode_pose_stamped

DT = 1.0 / 120.0
IDENT = (0.0, 0.0, 0.0, 1.0)
HOVER = (0.3, -0.2, 1.0)


def pose(stamp_s: float, pos: tuple[float, float, float] = HOVER, quat: tuple[float, ...] | list[float] = IDENT,
         frame_id: str = "world") -> bytes:
    return encode_pose_stamped(stamp_s, pos, [float(c) for c in quat], frame_id)


def transform_stamped(stamp_s: float, child: str, translation: tuple[float, float, float],
                      rotation_xyzw: tuple[float, float, float, float], frame_id: str = "world") -> bytes:
    """geometry_msgs/msg/TransformStamped as CDR LE, by rosbags (an independent serialiser)."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    t = ts.types
    sec = math.floor(stamp_s)
    msg = t["geometry_msgs/msg/TransformStamped"](
        header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](
            sec=sec, nanosec=round((stamp_s - sec) * 1e9)), frame_id=frame_id),
        child_frame_id=child,
        transform=t["geometry_msgs/msg/Transform"](
            translation=t["geometry_msgs/msg/Vector3"](x=translation[0], y=translation[1], z=translation[2]),
            rotation=t["geometry_msgs/msg/Quaternion"](x=rotation_xyzw[0], y=rotation_xyzw[1], z=rotation_xyzw[2],
                                                      w=rotation_xyzw[3])))
    return bytes(ts.serialize_cdr(msg, "geometry_msgs/msg/TransformStamped"))


def primed(**cfg: object) -> Fusion:
    """One ENU source that has accepted a hover sample at stamp 10 s, arrival 0 s."""
    f = Fusion([SourceConfig(key="k")], FusionConfig(**cfg))  # type: ignore[arg-type]
    assert f.add_sample(0, 0.0, pose(10.0)) is None
    return f


def fused_position(f: Fusion, now_s: float) -> list[float]:
    p = f.fuse(now_s)
    assert p is not None
    return [float(c) for c in p.pos_enu_m]


GOOD = pose(10.0 + DT)
# Each kind of bad input, as it arrives one frame after a good sample.
BAD_INPUTS: dict[str, tuple[bytes, RejectReason]] = {
    "truncated": (GOOD[:40], RejectReason.TRUNCATED),
    "empty": (b"", RejectReason.TRUNCATED),
    "oversized": (GOOD + b"\x00" * 64, RejectReason.OVERSIZED),
    "oversized_1MiB": (GOOD + bytes(1 << 20), RejectReason.OVERSIZED),
    "wrong_encapsulation_xcdr2": (b"\x00\x07\x00\x00" + GOOD[4:], RejectReason.BAD_ENCAPSULATION),
    "wrong_encapsulation_pl_cdr": (b"\x00\x03\x00\x00" + GOOD[4:], RejectReason.BAD_ENCAPSULATION),
    "wrong_type_transform_stamped": (transform_stamped(10.0 + DT, "drone1", HOVER, IDENT), RejectReason.OVERSIZED),
    "wrong_type_json": (b'{"x": 0.3, "y": -0.2, "z": 1.0, "qw": 1.0, "stamp": 10.0083333}    ' * 1,
                        RejectReason.BAD_ENCAPSULATION),
    "frame_id_not_terminated": (GOOD[:21] + b"X" + GOOD[22:], RejectReason.BAD_STRING),
    "nan_position": (pose(10.0 + DT, (math.nan, -0.2, 1.0)), RejectReason.NONFINITE),
    "inf_position": (pose(10.0 + DT, (0.3, math.inf, 1.0)), RejectReason.NONFINITE),
    "nan_quaternion": (pose(10.0 + DT, HOVER, (0.0, 0.0, math.nan, 1.0)), RejectReason.NONFINITE),
    "zero_quaternion": (pose(10.0 + DT, HOVER, (0.0, 0.0, 0.0, 0.0)), RejectReason.BAD_QUATERNION),
    "non_unit_quaternion": (pose(10.0 + DT, HOVER, (0.0, 0.0, 0.0, 0.5)), RejectReason.BAD_QUATERNION),
    "huge_quaternion": (pose(10.0 + DT, HOVER, (1e200, 0.0, 0.0, 1e200)), RejectReason.BAD_QUATERNION),
    "absurd_jump_1km": (pose(10.0 + DT, (1000.0, -0.2, 1.0)), RejectReason.JUMP),
    "absurd_position_1e6": (pose(10.0 + DT, (1e6, -0.2, 1.0)), RejectReason.NONFINITE),
    "yaw_flip": (pose(10.0 + DT, HOVER, tuple(frames.euler_to_quat(0.0, 0.0, math.pi))), RejectReason.JUMP),
    "stamp_backwards": (pose(10.0 - DT), RejectReason.OUT_OF_ORDER),
    "duplicate_frame": (pose(10.0), RejectReason.DUPLICATE),
    "switched_frame_id": (pose(10.0 + DT, frame_id="map"), RejectReason.FRAME_CHANGED),
}


@pytest.mark.parametrize("name", list(BAD_INPUTS))
def test_each_bad_input_has_a_named_counted_rejection_and_never_moves_the_pose(name: str) -> None:
    data, reason = BAD_INPUTS[name]
    f = primed()
    before = fused_position(f, DT)
    assert f.add_sample(0, DT, data) is reason
    (h,) = f.health(DT)
    assert h.rejected == {reason.value: 1} and h.accepted == 1
    assert fused_position(f, DT) == before
    # The source carries on with the next good frame.
    assert f.add_sample(0, 2 * DT, pose(10.0 + 2 * DT, (0.301, -0.2, 1.0))) is None
    assert fused_position(f, 2 * DT) == [0.301, -0.2, 1.0]


@pytest.mark.parametrize("child", ["b", "base", "drone1", "body_12", "base_link", "a_much_longer_child_frame"])
@pytest.mark.parametrize("rotation", [IDENT, (0.0, 0.0, 0.38268343, 0.92387953)])
def test_a_transform_stamped_is_never_taken_for_a_pose(child: str, rotation: tuple[float, float, float, float]) -> None:
    # Up to 8 characters of child_frame_id a TransformStamped is exactly 8 bytes longer than a
    # PoseStamped: before the decoder required its end padding to be zeros, it decoded as a pose
    # (translation shifted into the position, a flipped attitude) and was accepted.
    f = Fusion([SourceConfig(key="k")], FusionConfig())
    data = transform_stamped(5.0, child, (0.0, 0.7071, 0.7071), rotation)
    assert f.add_sample(0, 0.0, data) is RejectReason.OVERSIZED
    assert f.fuse(0.0) is None


def test_random_bytes_of_the_right_length_are_never_accepted() -> None:
    rng = np.random.default_rng(20240607)
    f = Fusion([SourceConfig(key="k")], FusionConfig())
    n = 0
    header = GOOD[:24]  # valid encapsulation, stamp and frame_id "world": only the 7 doubles are random
    for k in range(3000):
        body = rng.bytes(len(GOOD)) if k % 2 else header + rng.bytes(len(GOOD) - len(header))
        r = f.add_sample(0, k * DT, body)
        assert isinstance(r, RejectReason), f"random payload {body.hex()} was accepted"
        n += 1
    (h,) = f.health(3000 * DT)
    assert h.accepted == 0 and sum(h.rejected.values()) == n
    # The random doubles fail as non-finite / out of range or as a bad quaternion, the random
    # headers as encapsulation or string errors: each under its own name.
    assert {"bad_encapsulation", "nonfinite", "bad_quaternion"} <= set(h.rejected)


def test_random_doubles_with_a_unit_quaternion_are_caught_by_the_range_and_jump_checks() -> None:
    # The strongest "right length, right type" garbage: a valid header and a unit quaternion,
    # random 64-bit positions. Only physically possible positions near the last one pass.
    rng = np.random.default_rng(7)
    f = primed()
    for k in range(1, 2001):
        raw = rng.bytes(24)
        x, y, z = struct.unpack("<3d", raw)
        data = GOOD[:24] + raw + struct.pack("<4d", *IDENT)
        r = f.add_sample(0, k * DT, data)
        plausible = all(map(math.isfinite, (x, y, z))) and math.dist((x, y, z), HOVER) < 0.5
        assert (r is None) == plausible, (x, y, z, r)
    assert f.health(2001 * DT)[0].accepted == 1


def test_a_source_switching_frames_is_rejected_and_never_reanchors() -> None:
    f = primed(reanchor_after=3)
    for k in range(1, 50):
        # Consistent, plausible data in another frame: would re-anchor if it were only a jump.
        assert f.add_sample(0, k * DT, pose(10.0 + k * DT, (1.5, 0.5, 1.0), frame_id="odom")) is RejectReason.FRAME_CHANGED
    (h,) = f.health(49 * DT)
    assert h.rejected == {"frame_changed": 49} and h.reanchors == 0 and not h.healthy
    assert f.fuse(49 * DT) is None  # the source is stale now: the flight's hold/land failsafe decides


def test_a_burst_at_ten_times_the_rate_is_absorbed_and_a_flood_is_rate_limited() -> None:
    f = Fusion([SourceConfig(key="k")], FusionConfig())  # max_rate_hz 1200: 10x a 120 Hz system
    stamp, t = 10.0, 0.0
    for _ in range(120):  # one second at the normal rate
        stamp, t = stamp + DT, t + DT
        assert f.add_sample(0, t, pose(stamp)) is None
    # One second at 10x (1200 Hz) of fresh, consistent frames: within the cap, all used.
    for _ in range(1200):
        stamp, t = stamp + DT / 10, t + DT / 10
        assert f.add_sample(0, t, pose(stamp)) is None
    # One second at 100x (12 kHz): above the cap, the excess is dropped before decoding.
    accepted = 0
    for _ in range(12000):
        stamp, t = stamp + DT / 100, t + DT / 100
        accepted += f.add_sample(0, t, pose(stamp)) is None
    (h,) = f.health(t)
    assert accepted <= 1200 + RATE_BURST
    assert accepted >= 1100
    assert h.rejected == {"rate": 12000 - accepted}
    assert fused_position(f, t) == list(HOVER)


# --- properties ------------------------------------------------------------------------------------


def _truth(k: int) -> tuple[float, float, float]:
    """A vehicle flying a slow circle (0.2 m/s) at 1 m."""
    a = 0.2 * k * DT
    return (math.cos(a) - 1.0, math.sin(a), 1.0)


def _bad_maker(kind: str, n: int) -> Callable[[float, tuple[float, float, float]], bytes]:
    """A bad payload of ``kind`` for the good sample with ``stamp``/``pos``; ``n`` varies it so that
    consecutive bad samples never agree with each other (they must not re-anchor the source)."""
    sign = 1.0 if n % 2 else -1.0

    def make(stamp: float, pos: tuple[float, float, float]) -> bytes:
        far = (pos[0] + sign * (5.0 + n % 7), pos[1], pos[2])
        return {
            "truncated": lambda: pose(stamp + DT / 3, pos)[: 10 + n % 60],
            "oversized": lambda: pose(stamp + DT / 3, pos) + b"\x01" * (1 + n % 40),
            "encapsulation": lambda: bytes([0, 2 + n % 10, 0, 0]) + pose(stamp + DT / 3, pos)[4:],
            "transform": lambda: transform_stamped(stamp + DT / 3, "c" * (1 + n % 8), pos, IDENT),
            "nan": lambda: pose(stamp + DT / 3, (math.nan, pos[1], pos[2])),
            "inf_quat": lambda: pose(stamp + DT / 3, pos, (0.0, 0.0, -math.inf, 1.0)),
            "zero_quat": lambda: pose(stamp + DT / 3, pos, (0.0, 0.0, 0.0, 0.0)),
            "scaled_quat": lambda: pose(stamp + DT / 3, pos, (0.0, 0.0, 0.0, 1.5 + n % 3)),
            "jump": lambda: pose(stamp + DT / 3, far),
            "backwards": lambda: pose(stamp - DT * (1 + n % 5), far),
            "duplicate": lambda: pose(stamp, far),
            "frame": lambda: pose(stamp + DT / 3, pos, frame_id="odom"),
        }[kind]()

    return make


BAD_KINDS = ("truncated", "oversized", "encapsulation", "transform", "nan", "inf_quat", "zero_quat",
             "scaled_quat", "jump", "backwards", "duplicate", "frame")


@settings(max_examples=150, deadline=None)
@given(st.lists(st.lists(st.sampled_from(BAD_KINDS), max_size=4), min_size=5, max_size=60))
def test_adversarial_payloads_between_good_frames_never_change_the_fused_pose(bursts: list[list[str]]) -> None:
    f = Fusion([SourceConfig(key="k")], FusionConfig())
    expected: dict[str, int] = {}
    n = 0
    for k, bad in enumerate(bursts):
        stamp, pos, t = 100.0 + k * DT, _truth(k), k * DT
        assert f.add_sample(0, t, pose(stamp, pos)) is None
        for kind in bad:
            n += 1
            r = f.add_sample(0, t, _bad_maker(kind, n)(stamp, pos))
            assert r is not None, f"a {kind} payload was accepted"
            expected[r.value] = expected.get(r.value, 0) + 1
            p = f.fuse(t)
            assert p is not None and [float(c) for c in p.pos_enu_m] == list(pos)
    (h,) = f.health(len(bursts) * DT)
    assert h.accepted == len(bursts) and h.rejected == expected and h.reanchors == 0


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_bit_flips_truncation_and_extension_of_valid_payloads_never_crash_or_give_nan(data: st.DataObject) -> None:
    f = Fusion([SourceConfig(key="a"), SourceConfig(key="b", frame="yup", sigma_m=0.003)], FusionConfig())
    t = 0.0
    for k in range(data.draw(st.integers(1, 25))):
        t += DT
        buf = bytearray(pose(50.0 + k * DT, _truth(k)))
        for _ in range(data.draw(st.integers(0, 4))):
            i = data.draw(st.integers(0, len(buf) - 1))
            buf[i] ^= 1 << data.draw(st.integers(0, 7))
        cut = data.draw(st.one_of(st.none(), st.integers(0, len(buf))))
        if cut is not None:
            buf = buf[:cut]
        buf += data.draw(st.binary(max_size=12))
        r = f.add_sample(data.draw(st.integers(0, 1)), t, bytes(buf))
        assert r is None or isinstance(r, RejectReason)
        p = f.fuse(t)
        if p is not None:
            assert np.all(np.isfinite(p.pos_enu_m)) and np.all(np.isfinite(p.quat_enu_xyzw))
            assert abs(float(np.linalg.norm(p.quat_enu_xyzw)) - 1.0) < 1e-9 and math.isfinite(p.yaw_rad)


@settings(max_examples=200, deadline=None)
@given(st.binary(min_size=0, max_size=4), st.binary(max_size=300))
def test_any_encapsulation_and_body_is_a_named_rejection_or_a_finite_pose(encap: bytes, body: bytes) -> None:
    f = Fusion([SourceConfig(key="k")], FusionConfig())
    r = f.add_sample(0, 0.0, encap + body)
    if r is None:  # only a payload that decodes to a finite, unit-quaternion pose
        assert (encap + body)[:4] in (ENCAP_CDR_LE, b"\x00\x00\x00\x00")
        p = f.fuse(0.0)
        assert p is not None and np.all(np.isfinite(p.pos_enu_m))
    else:
        assert isinstance(r, RejectReason) and f.health(0.0)[0].rejected == {r.value: 1}
