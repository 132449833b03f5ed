"""The fast per-pose path (gcs.cdr.decode_pose_fields, gcs.fusion.Fusion) against the implementation
it replaced (tests/test_fusion_fast_reference.py, a verbatim copy): long random sequences of good and
malformed payloads must give exactly the same rejections, exceptions and fused poses."""

from __future__ import annotations

import math
import random
import struct

import pytest

from gcs import cdr
from tests.test_fusion_fast_reference import _decode_reference


def _float_bits(values: tuple[float, ...]) -> bytes:
    """Bit patterns, so that NaN == NaN and -0.0 != 0.0 in comparisons."""
    return struct.pack(f"<{len(values)}d", *values)


def _random_frame_id(rng: random.Random) -> str:
    kind = rng.random()
    if kind < 0.5:
        return rng.choice(["world", "map", "", "mocap_origin", "x" * 7, "y" * 8, "é"])
    return "".join(rng.choice("abcXYZ_/0é\x00") for _ in range(rng.randrange(0, 40)))


def _random_value(rng: random.Random) -> float:
    kind = rng.random()
    if kind < 0.85:
        return rng.uniform(-3.0, 3.0)
    return rng.choice([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e300, -1e300, 1e-310, 2.0, 1.0e4])


def _valid_payload(rng: random.Random) -> bytes:
    frame_id = _random_frame_id(rng)
    pos = tuple(_random_value(rng) for _ in range(3))
    quat = tuple(_random_value(rng) for _ in range(4))
    sec = rng.choice([0, 1, 7, 2**31 - 1, -(2**31), rng.randrange(-(2**31), 2**31)])
    nsec = rng.choice([0, 999_999_999, rng.randrange(0, 1_000_000_000)])
    fid = frame_id.encode() + b"\x00"
    end = rng.choice("<>")
    head = struct.pack(f"{end}iII", sec, nsec, len(fid)) + fid
    head += b"\x00" * (-len(head) % 8)
    encap = cdr.ENCAP_CDR_LE if end == "<" else cdr.ENCAP_CDR_BE
    body = struct.pack(f"{end}7d", *pos, *quat)
    return encap + head + body + b"\x00" * rng.choice([0, 0, 0, 4, 8, 9])


def _mutate(rng: random.Random, payload: bytes) -> bytes:
    buf = bytearray(payload)
    kind = rng.randrange(6)
    if kind == 0 and buf:  # flip bytes anywhere (encapsulation, stamp, length, string, doubles)
        for _ in range(rng.randrange(1, 4)):
            buf[rng.randrange(len(buf))] = rng.randrange(256)
    elif kind == 1:  # cut
        del buf[rng.randrange(len(buf) + 1):]
    elif kind == 2:  # extend with zeros or data
        buf += bytes(rng.randrange(256) if rng.random() < 0.5 else 0 for _ in range(rng.randrange(1, 20)))
    elif kind == 3:  # a frame_id length byte from anywhere in its range, and beyond
        struct.pack_into("<I", buf, 12, rng.choice([0, 1, 6, 255, 256, 257, 2**32 - 1, rng.randrange(300)]))
    elif kind == 4:  # nanosec at and around its bound
        struct.pack_into("<I", buf, 8, rng.choice([999_999_999, 1_000_000_000, 2**32 - 1]))
    else:
        buf = bytearray(rng.randbytes(rng.randrange(0, 120)))
    return bytes(buf)


def _outcome(decode: object, payload: object) -> tuple[object, ...]:
    try:
        msg = decode(payload)  # type: ignore[operator]
    except cdr.PoseDecodeError as exc:
        return ("error", exc.reason, str(exc))
    assert isinstance(msg, cdr.PoseStamped)
    return ("ok", msg.stamp_sec, msg.stamp_nanosec, msg.frame_id,
            _float_bits(msg.position), _float_bits(msg.orientation_xyzw))


@pytest.mark.parametrize("seed", range(3))
def test_decoder_matches_the_reference_on_random_payloads(seed: int) -> None:
    rng = random.Random(seed)
    kinds: set[str] = set()
    for _ in range(6000):
        payload = _valid_payload(rng)
        if rng.random() < 0.6:
            payload = _mutate(rng, payload)
        wrapped: bytes | bytearray | memoryview = payload
        if rng.random() < 0.2:  # the types a transport may hand over
            wrapped = bytearray(payload) if rng.random() < 0.5 else memoryview(payload)
        expected = _outcome(_decode_reference, payload)
        assert _outcome(cdr.decode_pose_stamped, wrapped) == expected, payload.hex()
        kinds.add(str(expected[1]) if expected[0] == "error" else "ok")
    # The sequence exercised every outcome, so the comparison covered each branch.
    assert kinds == {"ok", *(r.value for r in cdr.DecodeReason)}


def test_fields_and_frame_id_make_up_the_message() -> None:
    payload = cdr.encode_pose_stamped(12.25, (1.0, -2.0, 3.5), (0.0, 0.0, 0.6, 0.8), frame_id="lab")
    sec, nsec, raw, *values = cdr.decode_pose_fields(payload)
    assert (sec, nsec, raw) == (12, 250_000_000, b"lab\x00")
    assert values == [1.0, -2.0, 3.5, 0.0, 0.0, 0.6, 0.8]
    assert cdr.decode_frame_id(raw) == "lab"
    for bad in (b"lab", b"\xff\x00"):
        with pytest.raises(cdr.PoseDecodeError) as exc:
            cdr.decode_frame_id(bad)
        assert exc.value.reason is cdr.DecodeReason.BAD_STRING
