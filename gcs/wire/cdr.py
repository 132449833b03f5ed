"""ROS 2 ``geometry_msgs/msg/PoseStamped`` in CDR, as zenoh-bridge-ros2dds and rmw_zenoh carry it.

Hand-written with ``struct`` because the message is fixed-shape: it is about
five times faster than a general CDR library and adds no dependency. The tests
cross-check it byte for byte against ``rosbags`` and a hand-computed buffer.

:func:`decode_pose_stamped` returns a :class:`PoseStamped`; the fusion's per-pose path uses
:func:`decode_pose_fields` (the same checks, a flat tuple, no objects), whose common case, a
little-endian message without end padding, is one unpack of :func:`whole_le_layout`'s struct.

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


def _pad8(n: int) -> int:
    return (n + 7) & ~7


# Compiled once, because the decoder runs for every pose of every source: the fixed head
# (encapsulation, stamp, frame_id length) and, per frame_id length, the rest in one unpack
# (the string with its NUL, the padding, position and orientation). Offsets are from the start
# of the payload, i.e. 4 + the CDR offset.
_HEAD_LE = struct.Struct("<4siII")
_HEAD_BE = struct.Struct(">iII")


def _tail(end: str, slen: int) -> struct.Struct:
    return struct.Struct(f"{end}{slen}s{_pad8(12 + slen) - 12 - slen}x7d")


_TAIL_LE = [_tail("<", n) for n in range(MAX_FRAME_ID_BYTES + 1)]
_TAIL_BE = [_tail(">", n) for n in range(MAX_FRAME_ID_BYTES + 1)]
#: The whole payload's length (encapsulation included) of a PoseStamped with a frame_id of n bytes + NUL.
_SIZE = [4 + _pad8(12 + n) + 56 for n in range(MAX_FRAME_ID_BYTES + 1)]
#: The common case in one unpack: a little-endian message without end padding, indexed by the low
#: byte of its frame_id length (so 0 stands for 256), from the encapsulation to the orientation.
_WHOLE_LE = [struct.Struct(f"<4siII{n}s{_pad8(12 + n) - 12 - n}x7d") for n in (256, *range(1, 256))]
assert all(_WHOLE_LE[n % 256].size == _SIZE[n] for n in range(1, MAX_FRAME_ID_BYTES + 1))

def whole_le_layout(frame_id_bytes: int) -> struct.Struct:
    """The whole little-endian PoseStamped whose frame_id has ``frame_id_bytes`` bytes (its NUL
    included, 1..MAX_FRAME_ID_BYTES), without end padding, as one precompiled struct: ``unpack``
    gives (encapsulation bytes, sec, nanosec, frame_id length, frame_id bytes, x, y, z, qx, qy, qz,
    qw) and ``size`` is the payload's length. For a caller that expects one frame_id: a payload
    of that size whose encapsulation is :data:`ENCAP_CDR_LE`, whose length field equals
    ``frame_id_bytes`` and whose nanosec is below 1e9 is what :func:`decode_pose_fields` would
    return; anything else must go through it."""
    if not 1 <= frame_id_bytes <= MAX_FRAME_ID_BYTES:
        raise ValueError(f"frame_id length {frame_id_bytes} out of range 1..{MAX_FRAME_ID_BYTES}")
    return _WHOLE_LE[frame_id_bytes % 256]


#: What :func:`decode_pose_fields` returns: stamp sec, stamp nanosec, the frame_id's bytes with
#: their terminating NUL (not yet checked: see :func:`decode_frame_id`), position x y z (m),
#: orientation x y z w, all as found in the payload.
PoseFields = tuple[int, int, bytes, float, float, float, float, float, float, float]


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


def decode_pose_fields(payload: bytes | bytearray | memoryview) -> PoseFields:
    """The fields of a CDR PoseStamped (little- or big-endian), without building objects: the
    fusion's per-pose path. Raises :class:`PoseDecodeError` for every malformed payload, in the
    order and with the reasons of :func:`decode_pose_stamped`, except the frame_id's own checks
    (NUL terminator, UTF-8), which are the last there and are left to :func:`decode_frame_id`:
    a caller that has seen these bytes before need not check them again.
    """
    if type(payload) is not bytes:
        payload = bytes(payload)
    n = len(payload)
    if n > 12:
        whole = _WHOLE_LE[payload[12]]
        if n == whole.size:
            encap, sec, nsec, slen, raw, px, py, pz, qx, qy, qz, qw = whole.unpack(payload)
            # The length byte read was the low byte of a valid length, and the size fits it exactly:
            # then only the encapsulation and the nanoseconds are left to check. Anything else
            # takes the general path below, which finds what is wrong in the documented order.
            if encap == ENCAP_CDR_LE and 0 < slen <= MAX_FRAME_ID_BYTES:
                if nsec >= 1_000_000_000:
                    raise PoseDecodeError(DecodeReason.BAD_STRING, f"stamp nanosec {nsec} >= 1e9")
                return sec, nsec, raw, px, py, pz, qx, qy, qz, qw
    if n < 4 + 12:
        raise PoseDecodeError(DecodeReason.TRUNCATED, f"{n} bytes is too short for a PoseStamped")
    encap, sec, nsec, slen = _HEAD_LE.unpack_from(payload)
    tails = _TAIL_LE
    if encap != ENCAP_CDR_LE:
        if encap != ENCAP_CDR_BE:
            raise PoseDecodeError(DecodeReason.BAD_ENCAPSULATION, f"encapsulation {encap.hex()} is not plain CDR")
        sec, nsec, slen = _HEAD_BE.unpack_from(payload, 4)
        tails = _TAIL_BE
    if slen == 0 or slen > MAX_FRAME_ID_BYTES:
        raise PoseDecodeError(DecodeReason.BAD_STRING, f"frame_id length {slen} out of range 1..{MAX_FRAME_ID_BYTES}")
    if nsec >= 1_000_000_000:
        raise PoseDecodeError(DecodeReason.BAD_STRING, f"stamp nanosec {nsec} >= 1e9")
    size = _SIZE[slen]
    if n != size:
        if n < size:
            raise PoseDecodeError(DecodeReason.TRUNCATED, f"{n} bytes, a PoseStamped with this frame_id needs {size}")
        if n > size + _MAX_TRAILING_PAD:
            raise PoseDecodeError(DecodeReason.OVERSIZED, f"{n} bytes, a PoseStamped with this frame_id has {size}")
        if any(payload[size:]):
            # End padding is zeros. Non-zero bytes there are data of a longer message: a
            # TransformStamped with a short child_frame_id is exactly 8 bytes longer and would
            # otherwise decode as a "pose" (its translation shifted into the position).
            raise PoseDecodeError(DecodeReason.OVERSIZED, f"{n} bytes, of which the last {n - size} "
                                  "are not zero padding (another message type, e.g. TransformStamped?)")
    return (sec, nsec, *tails[slen].unpack_from(payload, 16))


def decode_frame_id(raw: bytes) -> str:
    """The frame_id from its CDR bytes (terminating NUL included, as :func:`decode_pose_fields`
    returns them). Raises :class:`PoseDecodeError` (``bad_string``) if they are not NUL-terminated
    UTF-8."""
    if raw[-1:] != b"\x00":
        raise PoseDecodeError(DecodeReason.BAD_STRING, "frame_id is not NUL-terminated")
    try:
        return raw[:-1].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise PoseDecodeError(DecodeReason.BAD_STRING, "frame_id is not UTF-8") from exc


def decode_pose_stamped(payload: bytes | bytearray | memoryview) -> PoseStamped:
    """Parse a CDR PoseStamped (little- or big-endian). Raises :class:`PoseDecodeError`.

    Values are returned as found: finiteness and quaternion norm are checked by
    the fusion, which counts them under their own reasons.
    """
    sec, nsec, raw, px, py, pz, qx, qy, qz, qw = decode_pose_fields(payload)
    return PoseStamped(sec, nsec, decode_frame_id(raw), (px, py, pz), (qx, qy, qz, qw))
