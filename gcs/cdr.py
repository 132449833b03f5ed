"""ROS 2 ``geometry_msgs/msg/PoseStamped`` in CDR, as zenoh-bridge-ros2dds and rmw_zenoh carry it.

Hand-written with ``struct`` because the message is fixed-shape: it is about
five times faster than a general CDR library and adds no dependency. The tests
cross-check it byte for byte against ``rosbags`` and a hand-computed buffer.

Layout after the 4-byte encapsulation header (alignment is relative to the end
of the header, as CDR specifies)::

    0  int32   header.stamp.sec
    4  uint32  header.stamp.nanosec
    8  uint32  len(frame_id) + 1, then the bytes and a NUL
       pad to 8
       float64 x 3  pose.position (x, y, z)
       float64 x 4  pose.orientation (x, y, z, w)
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

ENCAP_CDR_LE = b"\x00\x01\x00\x00"
ENCAP_CDR_BE = b"\x00\x00\x00\x00"
MAX_FRAME_ID_BYTES = 256
# CDR writers may pad the end of a message; more than this is not a PoseStamped.
_MAX_TRAILING_PAD = 8


class DecodeReason(enum.StrEnum):
    """Why a payload was rejected; the value is the counter name used in health reports."""

    TRUNCATED = "truncated"
    OVERSIZED = "oversized"
    BAD_ENCAPSULATION = "bad_encapsulation"
    BAD_STRING = "bad_string"


class PoseDecodeError(ValueError):
    """A payload that is not a well-formed CDR PoseStamped."""

    def __init__(self, reason: DecodeReason, detail: str) -> None:
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason


@dataclass(frozen=True, slots=True)
class PoseStamped:
    """A decoded pose: stamp in the mocap system's clock, frame as the source reports it."""

    stamp_sec: int
    stamp_nanosec: int
    frame_id: str
    position: tuple[float, float, float]
    orientation_xyzw: tuple[float, float, float, float]

    @property
    def stamp_s(self) -> float:
        return self.stamp_sec + self.stamp_nanosec * 1e-9


def stamp_from_seconds(t_s: float) -> tuple[int, int]:
    """Seconds -> (sec, nanosec) as builtin_interfaces/Time holds it (nanosec in [0, 1e9)).

    Raises ``ValueError`` for NaN/inf or a time outside int32 seconds (the wire format's range).
    """
    if not math.isfinite(t_s):
        raise ValueError(f"stamp {t_s} s is not finite")
    sec = math.floor(t_s)
    nsec = round((t_s - sec) * 1e9)
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    if not -(2**31) <= sec < 2**31:
        raise ValueError(f"stamp {t_s} s is outside the int32 seconds of builtin_interfaces/Time")
    return int(sec), int(nsec)


# Compiled once: the decoder runs for every pose of every source.
_STRUCTS = {e: (struct.Struct(e + "iII"), struct.Struct(e + "7d")) for e in ("<", ">")}


def _pad8(n: int) -> int:
    return (n + 7) & ~7


def encode_pose_stamped(
    stamp_s: float,
    position: tuple[float, float, float] | list[float],
    orientation_xyzw: tuple[float, float, float, float] | list[float],
    frame_id: str = "world",
) -> bytes:
    """Serialise a PoseStamped as little-endian CDR with its encapsulation header."""
    fid = frame_id.encode("utf-8") + b"\x00"
    if len(fid) > MAX_FRAME_ID_BYTES:
        raise ValueError(f"frame_id longer than {MAX_FRAME_ID_BYTES - 1} bytes")
    sec, nsec = stamp_from_seconds(stamp_s)
    head = struct.pack("<iII", sec, nsec, len(fid)) + fid
    head += b"\x00" * (_pad8(len(head)) - len(head))
    body = struct.pack("<7d", *position, *orientation_xyzw)
    return ENCAP_CDR_LE + head + body


def decode_pose_stamped(payload: bytes | bytearray | memoryview) -> PoseStamped:
    """Parse a CDR PoseStamped (little- or big-endian). Raises :class:`PoseDecodeError`.

    Values are returned as found: finiteness and quaternion norm are checked by
    the fusion, which counts them under their own reasons.
    """
    buf = bytes(payload)
    if len(buf) < 4 + 12:
        raise PoseDecodeError(DecodeReason.TRUNCATED, f"{len(buf)} bytes is too short for a PoseStamped")
    encap = buf[:4]
    if encap == ENCAP_CDR_LE:
        end = "<"
    elif encap == ENCAP_CDR_BE:
        end = ">"
    else:
        raise PoseDecodeError(DecodeReason.BAD_ENCAPSULATION, f"encapsulation {encap.hex()} is not plain CDR")
    body = memoryview(buf)[4:]
    head, data = _STRUCTS[end]
    sec, nsec, slen = head.unpack_from(body, 0)
    if slen == 0 or slen > MAX_FRAME_ID_BYTES:
        raise PoseDecodeError(DecodeReason.BAD_STRING, f"frame_id length {slen} out of range 1..{MAX_FRAME_ID_BYTES}")
    if nsec >= 1_000_000_000:
        raise PoseDecodeError(DecodeReason.BAD_STRING, f"stamp nanosec {nsec} >= 1e9")
    str_end = 12 + slen
    data_at = _pad8(str_end)
    need = data_at + 56
    if len(body) < need:
        raise PoseDecodeError(DecodeReason.TRUNCATED, f"{len(buf)} bytes, a PoseStamped with this frame_id needs {need + 4}")
    if len(body) > need + _MAX_TRAILING_PAD:
        raise PoseDecodeError(DecodeReason.OVERSIZED, f"{len(buf)} bytes, a PoseStamped with this frame_id has {need + 4}")
    if any(body[need:]):
        # End padding is zeros. Non-zero bytes there are data of a longer message: a
        # TransformStamped with a short child_frame_id is exactly 8 bytes longer and would
        # otherwise decode as a "pose" (its translation shifted into the position).
        raise PoseDecodeError(DecodeReason.OVERSIZED, f"{len(buf)} bytes, of which the last {len(body) - need} "
                              "are not zero padding (another message type, e.g. TransformStamped?)")
    raw = bytes(body[12:str_end])
    if raw[-1:] != b"\x00":
        raise PoseDecodeError(DecodeReason.BAD_STRING, "frame_id is not NUL-terminated")
    try:
        frame_id = raw[:-1].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise PoseDecodeError(DecodeReason.BAD_STRING, "frame_id is not UTF-8") from exc
    px, py, pz, qx, qy, qz, qw = data.unpack_from(body, data_at)
    return PoseStamped(sec, nsec, frame_id, (px, py, pz), (qx, qy, qz, qw))
