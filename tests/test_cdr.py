"""gcs.wire.cdr against a hand-computed buffer and an independent implementation (rosbags)."""

from __future__ import annotations

import math
import struct
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

from gcs.wire import cdr
from gcs.wire.cdr import (
    DecodeReason,
    PoseDecodeError,
    decode_pose_stamped,
    encode_pose_stamped,
    stamp_from_seconds,
)

TYPENAME = "geometry_msgs/msg/PoseStamped"
TS = get_typestore(Stores.ROS2_JAZZY)


def ros_msg(sec: int, nsec: int, frame_id: str, pos: tuple[float, ...], quat: tuple[float, ...]) -> object:
    t = TS.types
    return t[TYPENAME](
        header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                        frame_id=frame_id),
        pose=t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=pos[0], y=pos[1], z=pos[2]),
            orientation=t["geometry_msgs/msg/Quaternion"](x=quat[0], y=quat[1], z=quat[2], w=quat[3]),
        ),
    )


# The 84-byte message of RECIPES.md, by hand: stamp 1 s + 2 ns, frame "world",
# position (1, 2, 3), identity orientation.
HAND_84 = (
    b"\x00\x01\x00\x00"  # encapsulation: CDR little-endian
    + b"\x01\x00\x00\x00"  # stamp.sec = 1
    + b"\x02\x00\x00\x00"  # stamp.nanosec = 2
    + b"\x06\x00\x00\x00"  # string length incl. NUL
    + b"world\x00"  # 18 bytes so far (after the header)
    + b"\x00" * 6  # pad to 24 (8-byte alignment of the doubles)
    + struct.pack("<7d", 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0)
)


def test_hand_computed_buffer() -> None:
    assert len(HAND_84) == 84
    assert encode_pose_stamped(1.000000002, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0), "world") == HAND_84
    msg = decode_pose_stamped(HAND_84)
    assert (msg.stamp_sec, msg.stamp_nanosec, msg.frame_id) == (1, 2, "world")
    assert msg.position == (1.0, 2.0, 3.0)
    assert msg.orientation_xyzw == (0.0, 0.0, 0.0, 1.0)
    assert msg.stamp_s == pytest.approx(1.000000002, abs=1e-12)


def test_rosbags_serialises_the_same_84_bytes() -> None:
    ref = bytes(TS.serialize_cdr(ros_msg(1, 2, "world", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0)), TYPENAME))
    assert ref == HAND_84


@pytest.mark.parametrize("frame_id", ["", "w", "map", "world", "mocap_w", "optitrack", "a" * 17, "wörld", "x" * 255])
def test_matches_rosbags_for_every_padding(frame_id: str) -> None:
    pos, quat = (0.5, -1.25, 2.0), (0.1, -0.2, 0.3, math.sqrt(1 - 0.14))
    ours = encode_pose_stamped(12.5, pos, quat, frame_id)
    ref = bytes(TS.serialize_cdr(ros_msg(12, 500_000_000, frame_id, pos, quat), TYPENAME))
    assert ours == ref
    back: Any = TS.deserialize_cdr(ours, TYPENAME)
    assert back.header.frame_id == frame_id
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (12, 500_000_000)
    assert (back.pose.position.x, back.pose.position.y, back.pose.position.z) == pos
    dec = decode_pose_stamped(ref)
    assert dec.frame_id == frame_id and dec.position == pos and dec.orientation_xyzw == quat


def test_big_endian_from_rosbags_decodes() -> None:
    raw = bytes(TS.serialize_cdr(ros_msg(7, 9, "world", (1.5, 2.5, -3.5), (0.0, 0.0, 0.6, 0.8)), TYPENAME,
                                 little_endian=False))
    assert raw[:4] == cdr.ENCAP_CDR_BE
    msg = decode_pose_stamped(raw)
    assert (msg.stamp_sec, msg.stamp_nanosec) == (7, 9)
    assert msg.position == (1.5, 2.5, -3.5)
    assert msg.orientation_xyzw == (0.0, 0.0, 0.6, 0.8)


@pytest.mark.parametrize("n", [0, 1, 3, 4, 15, 16, 27, 28, 83])
def test_truncated(n: int) -> None:
    with pytest.raises(PoseDecodeError) as exc:
        decode_pose_stamped(HAND_84[:n])
    assert exc.value.reason is DecodeReason.TRUNCATED


def test_trailing_padding_is_accepted_but_more_is_oversized() -> None:
    assert decode_pose_stamped(HAND_84 + b"\x00" * 8).position == (1.0, 2.0, 3.0)
    with pytest.raises(PoseDecodeError) as exc:
        decode_pose_stamped(HAND_84 + b"\x00" * 9)
    assert exc.value.reason is DecodeReason.OVERSIZED


@pytest.mark.parametrize("encap", [b"\x00\x02\x00\x00", b"\x00\x03\x00\x00", b"\x01\x01\x00\x00", b"\xff\xff\xff\xff"])
def test_bad_encapsulation(encap: bytes) -> None:
    with pytest.raises(PoseDecodeError) as exc:
        decode_pose_stamped(encap + HAND_84[4:])
    assert exc.value.reason is DecodeReason.BAD_ENCAPSULATION


def _with_len(n: int) -> bytes:
    return HAND_84[:12] + struct.pack("<I", n) + HAND_84[16:]


@pytest.mark.parametrize(
    "payload",
    [
        _with_len(0),  # a CDR string always holds at least the NUL
        _with_len(cdr.MAX_FRAME_ID_BYTES + 1),
        HAND_84[:21] + b"d" + HAND_84[22:],  # "worldd": no NUL terminator
        HAND_84[:16] + b"w\xffrld\x00" + HAND_84[22:],  # not UTF-8
        HAND_84[:8] + struct.pack("<I", 1_000_000_000) + HAND_84[12:],  # nanosec out of range
    ],
    ids=["len0", "len-too-big", "no-nul", "not-utf8", "nanosec"],
)
def test_bad_string(payload: bytes) -> None:
    with pytest.raises(PoseDecodeError) as exc:
        decode_pose_stamped(payload)
    assert exc.value.reason is DecodeReason.BAD_STRING


def test_reason_values_are_the_counter_names() -> None:
    assert [r.value for r in DecodeReason] == ["truncated", "oversized", "bad_encapsulation", "bad_string"]
    err = PoseDecodeError(DecodeReason.TRUNCATED, "x")
    assert isinstance(err, ValueError) and str(err) == "truncated: x"


@pytest.mark.parametrize(
    ("t", "expected"),
    [(0.0, (0, 0)), (1.5, (1, 500_000_000)), (1.9999999999, (2, 0)), (-0.25, (-1, 750_000_000)),
     (1_700_000_000.123456789, (1_700_000_000, 123_456_716))],
)
def test_stamp_from_seconds(t: float, expected: tuple[int, int]) -> None:
    sec, nsec = stamp_from_seconds(t)
    assert 0 <= nsec < 1_000_000_000
    assert sec == expected[0]
    # float64 holds 1.7e9 s to about 0.2 us
    assert nsec == pytest.approx(expected[1], abs=300)


@pytest.mark.parametrize("t", [math.nan, math.inf, -math.inf, 2.0**31, -(2.0**31) - 1.0])
def test_unrepresentable_stamps_are_value_errors(t: float) -> None:
    # A ValueError naming the stamp, not struct.error or OverflowError from deep inside struct.
    with pytest.raises(ValueError, match="stamp"):
        encode_pose_stamped(t, (0, 0, 0), (0, 0, 0, 1))


def test_frame_id_too_long_is_refused() -> None:
    with pytest.raises(ValueError, match="frame_id"):
        encode_pose_stamped(0.0, (0, 0, 0), (0, 0, 0, 1), "x" * cdr.MAX_FRAME_ID_BYTES)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_only_raise_pose_decode_error(data: bytes) -> None:
    try:
        decode_pose_stamped(data)
    except PoseDecodeError as exc:
        assert exc.reason in DecodeReason


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-(2.0**31), 2.0**31 - 1, allow_nan=False),
    st.tuples(*[st.floats(allow_nan=True, allow_infinity=True, width=64)] * 3),
    st.tuples(*[st.floats(-1, 1)] * 4),
    st.text(max_size=40).filter(lambda s: "\x00" not in s and len(s.encode()) < cdr.MAX_FRAME_ID_BYTES),
)
def test_round_trip_and_agreement_with_rosbags(t: float, pos: tuple[float, float, float],
                                               quat: tuple[float, float, float, float], frame_id: str) -> None:
    raw = encode_pose_stamped(t, pos, quat, frame_id)
    msg = decode_pose_stamped(raw)
    assert msg.frame_id == frame_id
    assert struct.pack("<3d", *msg.position) == struct.pack("<3d", *pos)  # bit-exact, NaN included
    assert msg.orientation_xyzw == quat
    ref: Any = TS.deserialize_cdr(raw, TYPENAME)
    assert ref.header.frame_id == frame_id
    assert (ref.header.stamp.sec, ref.header.stamp.nanosec) == (msg.stamp_sec, msg.stamp_nanosec)
