"""The mocap fusion and PoseStamped decoder as they were before the fast path (gcs/fusion.py and
gcs/cdr.py at commit d792937, copied verbatim but for the names), kept as the reference that
tests/test_fusion_fast.py compares the fast implementation with. Holds no tests.

Uses the unchanged shared pieces: ``gcs.frames``, ``gcs.cdr``'s exception and reason types, and
``gcs.config``.
"""

from __future__ import annotations

import enum
import math
import struct
import threading
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from gcs import cdr, frames
from gcs.config import FusionConfig, SourceConfig

Vec = NDArray[np.float64]
Pos3 = frames.Pos3
Quat4 = frames.Quat4

RATE_BURST = 8
MAX_ABS_POS_M = 1.0e4
MAX_SPEED_MPS = 10.0
MAX_YAW_RATE_RADPS = 10.0
# The jump limits are per this much stamp spacing.
JUMP_WINDOW_S = 0.1
# Velocity from two samples further apart than this (in stamp time) is not trusted.
MAX_VELOCITY_BASELINE_S = 0.5
# Velocity is the difference of the last sample and the newest one at least this much
# older (stamp time): over one 120 Hz frame, 1 mm of mocap noise would read as 0.17 m/s.
VELOCITY_BASELINE_S = 0.05
_HISTORY = 128
# A sample delayed by more than this beyond the smallest delay its source has shown is 'late', s.
MAX_LATENCY_GROWTH_S = 0.1
# EWMA weight of a new inter-arrival interval in the rate estimate.
RATE_EWMA_ALPHA = 0.1


class RejectReason(enum.StrEnum):
    """Why a sample was rejected; the value is the counter name in health reports and recordings."""

    TRUNCATED = "truncated"
    OVERSIZED = "oversized"
    BAD_ENCAPSULATION = "bad_encapsulation"
    BAD_STRING = "bad_string"
    FRAME_CHANGED = "frame_changed"
    NONFINITE = "nonfinite"
    LATE = "late"
    BAD_QUATERNION = "bad_quaternion"
    OUT_OF_ORDER = "out_of_order"
    DUPLICATE = "duplicate"
    JUMP = "jump"
    RATE = "rate"


#: What each rejection means, for the operator's event log (keyed by :class:`RejectReason` value).
REJECTION_TEXT: dict[str, str] = {
    RejectReason.TRUNCATED: "the payload ends before the PoseStamped does",
    RejectReason.OVERSIZED: "the payload is larger than any PoseStamped",
    RejectReason.BAD_ENCAPSULATION: "not CDR-encapsulated (wrong type or encoding)",
    RejectReason.BAD_STRING: "header.frame_id is not a valid string",
    RejectReason.FRAME_CHANGED: "header.frame_id differs from the source's first samples",
    RejectReason.NONFINITE: "NaN, inf or an absurd position",
    RejectReason.LATE: "its delay grew too far beyond the source's usual",
    RejectReason.BAD_QUATERNION: "zero or non-unit quaternion",
    RejectReason.OUT_OF_ORDER: "the stamp goes backwards",
    RejectReason.DUPLICATE: "the same stamp again",
    RejectReason.JUMP: "the pose jumped further than physically possible",
    RejectReason.RATE: "more samples per second than the source's rate limit",
}


_FROM_DECODE = {
    cdr.DecodeReason.TRUNCATED: RejectReason.TRUNCATED,
    cdr.DecodeReason.OVERSIZED: RejectReason.OVERSIZED,
    cdr.DecodeReason.BAD_ENCAPSULATION: RejectReason.BAD_ENCAPSULATION,
    cdr.DecodeReason.BAD_STRING: RejectReason.BAD_STRING,
}


@dataclass(frozen=True, slots=True)
class FusedPose:
    """One fused pose.

    * ``t_s``: arrival time (our clock) of the newest sample used;
    * ``stamp_s``: mocap stamp of the most trusted source's sample used (mocap clock);
    * ``pos_enu_m`` (3,), ``quat_enu_xyzw`` (4,, unit, x y z w, body FLU -> world ENU);
    * ``yaw_rad``: heading about +z from +x, unwrapped (continuous over time, not limited to +-pi);
    * ``age_s``: ``now_s - t_s`` at the ``fuse`` call that returned it;
    * ``sources_used``: indices of the sources combined, most trusted first;
    * ``seq``: increments with every new fused sample (a repeated ``fuse`` without
      new data returns the same ``seq`` with a larger ``age_s``).
    """

    t_s: float
    stamp_s: float
    pos_enu_m: Vec
    quat_enu_xyzw: Vec
    yaw_rad: float
    age_s: float
    sources_used: tuple[int, ...]
    seq: int


@dataclass(frozen=True, slots=True)
class SourceHealth:
    """One source's state at ``now_s``: rate of accepted samples (EWMA of their
    inter-arrival intervals, falling once samples stop), age of the last accepted
    sample (inf if none), counts, and ``healthy`` (it would be used by ``fuse``)."""

    name: str
    key: str
    rate_hz: float
    age_s: float
    accepted: int
    rejected: dict[str, int]
    healthy: bool
    reanchors: int = 0
    excluded: int = 0


# Per-sample state is plain floats: on 3- and 4-vectors numpy's per-call cost is most of the work
# (one pose: 65 -> ~25 us). Arrays are made only for the FusedPose handed out.
_ZERO3: Pos3 = (0.0, 0.0, 0.0)


@dataclass(slots=True)
class _Sample:
    arrival_s: float
    stamp_ns: int
    pos: Pos3  # ENU m
    quat: Quat4  # x y z w, unit
    yaw: float

    @property
    def stamp_s(self) -> float:
        return self.stamp_ns * 1e-9


@dataclass
class _Source:
    cfg: SourceConfig
    rot_cs: tuple[float, float]  # (cos, sin) of yaw_offset: Rz(yaw_offset)
    q_off: Quat4  # qz(yaw_offset), x y z w
    offset: Pos3
    weight: float
    aligned: bool  # no offset and no yaw offset: skip the alignment
    frame_id: str | None = None  # header.frame_id of the first accepted sample
    min_delay_s: float = math.inf  # smallest arrival - stamp of an accepted sample (clock offset + latency)
    vel: Pos3 = _ZERO3  # ENU m/s, from the history
    yaw_rate: float = 0.0  # rad/s
    last: _Sample | None = None
    history: deque[_Sample] = field(default_factory=lambda: deque(maxlen=_HISTORY))
    version: int = 0
    accepted: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    reanchors: int = 0
    excluded: int = 0
    candidates: list[_Sample] = field(default_factory=list)
    tokens: float = float(RATE_BURST)
    token_t: float | None = None
    ewma_dt: float | None = None


def quat_multiply(a: Vec, b: Vec) -> Vec:
    """Hamilton product ``a * b`` of quaternions in (x, y, z, w) order."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ])


def _qmul(a: Quat4, b: Quat4) -> Quat4:
    """:func:`quat_multiply` on plain floats."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def _qz(angle_rad: float) -> Quat4:
    return (0.0, 0.0, math.sin(angle_rad / 2.0), math.cos(angle_rad / 2.0))


def _yaw(q: Quat4) -> float:
    """As :func:`gcs.frames.yaw_from_quat`, on a tuple."""
    x, y, z, w = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class Fusion:
    """Fuses the mocap sources of one vehicle. See the module docstring for the rules."""

    def __init__(self, sources: Sequence[SourceConfig], cfg: FusionConfig) -> None:
        if not sources:
            raise ValueError("Fusion needs at least one source")
        self.cfg = cfg
        sigma_min = min(s.sigma_m for s in sources)
        self._src: list[_Source] = []
        for s in sources:
            c, sn = math.cos(s.yaw_offset_rad), math.sin(s.yaw_offset_rad)
            self._src.append(_Source(
                cfg=s,
                rot_cs=(c, sn),
                q_off=_qz(s.yaw_offset_rad),
                offset=(float(s.offset_enu_m[0]), float(s.offset_enu_m[1]), float(s.offset_enu_m[2])),
                # Relative weights in (0, 1]: 1/sigma^2 scaled so that tiny sigmas cannot overflow.
                weight=(sigma_min / s.sigma_m) ** 2,
                aligned=s.yaw_offset_rad == 0.0 and s.offset_enu_m == (0.0, 0.0, 0.0),
            ))
        # Most trusted first; ties keep the configured order.
        self._trust_order = sorted(range(len(self._src)), key=lambda i: (-self._src[i].weight, i))
        self._lock = threading.Lock()
        self._seq = 0
        self._last_key: tuple[tuple[int, int], ...] | None = None
        self._last_pose: FusedPose | None = None
        self._yaw_unwrapped: float | None = None

    @property
    def n_sources(self) -> int:
        return len(self._src)

    # --- input -------------------------------------------------------------------

    def add_sample(self, source_idx: int, arrival_s: float, payload: bytes) -> RejectReason | None:
        """Decode, check and store one payload of source ``source_idx`` that arrived at ``arrival_s``.

        Returns ``None`` if accepted, else the reason (also counted). Never raises for
        any payload; an out-of-range ``source_idx`` is an ``IndexError`` (a caller bug).
        """
        src = self._src[source_idx]
        with self._lock:
            reason = self._add(src, float(arrival_s), payload)
            if reason is not None:
                src.rejected[reason.value] += 1
            return reason

    def _add(self, src: _Source, arrival_s: float, payload: bytes) -> RejectReason | None:
        if not self._take_token(src, arrival_s):
            return RejectReason.RATE
        try:
            msg = _decode_reference(payload)
        except cdr.PoseDecodeError as exc:
            return _FROM_DECODE[exc.reason]
        if src.frame_id is not None and msg.frame_id != src.frame_id:
            return RejectReason.FRAME_CHANGED
        # Scalar checks in plain floats: numpy's per-call overhead dominates at this size.
        px, py, pz = msg.position
        qx, qy, qz, qw = msg.orientation_xyzw
        if not all(map(math.isfinite, (px, py, pz, qx, qy, qz, qw))):
            return RejectReason.NONFINITE
        if max(abs(px), abs(py), abs(pz)) > MAX_ABS_POS_M:
            return RejectReason.NONFINITE
        qmax = max(abs(qx), abs(qy), abs(qz), abs(qw))
        if qmax == 0.0 or qmax > 2.0:
            return RejectReason.BAD_QUATERNION
        norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if abs(norm - 1.0) > self.cfg.quat_norm_tol:
            return RejectReason.BAD_QUATERNION
        q_unit: Quat4 = (qx / norm, qy / norm, qz / norm, qw / norm)
        if src.cfg.frame == "enu":
            p_enu, q_enu = (px, py, pz), q_unit
        else:
            p_enu, q_enu = frames.source_to_enu_floats((px, py, pz), q_unit, src.cfg.frame)
        if src.aligned:
            pos, quat = p_enu, q_enu
        else:
            c, sn = src.rot_cs
            ox, oy, oz = src.offset
            ex, ey, ez = p_enu
            pos = (c * ex - sn * ey + ox, sn * ex + c * ey + oy, ez + oz)
            if max(abs(pos[0]), abs(pos[1]), abs(pos[2])) > MAX_ABS_POS_M:
                return RejectReason.NONFINITE
            rx, ry, rz, rw = _qmul(src.q_off, q_enu)
            n = math.sqrt(rx * rx + ry * ry + rz * rz + rw * rw)
            quat = (rx / n, ry / n, rz / n, rw / n)
        yaw = _yaw(quat)
        sample = _Sample(arrival_s, msg.stamp_sec * 1_000_000_000 + msg.stamp_nanosec, pos, quat, yaw)

        last = src.last
        if last is None:
            src.frame_id = msg.frame_id
            self._accept(src, sample)
            return None
        if sample.stamp_ns == last.stamp_ns:
            return RejectReason.DUPLICATE
        if sample.stamp_ns < last.stamp_ns:
            reason: RejectReason | None = RejectReason.OUT_OF_ORDER
        elif arrival_s - sample.stamp_s - src.min_delay_s > MAX_LATENCY_GROWTH_S:
            return RejectReason.LATE  # not a re-anchor candidate: a clock reset shows as out of order
        else:
            reason = self._jump(last, (src.vel, src.yaw_rate), sample)
        if reason is None:
            self._accept(src, sample)
            return None
        if self._candidate(src, sample):
            return None
        return reason

    def _take_token(self, src: _Source, arrival_s: float) -> bool:
        if src.token_t is not None:
            elapsed = max(0.0, arrival_s - src.token_t)
            src.tokens = min(float(RATE_BURST), src.tokens + elapsed * self.cfg.max_rate_hz)
        src.token_t = arrival_s if src.token_t is None else max(src.token_t, arrival_s)
        if src.tokens < 1.0:
            return False
        src.tokens -= 1.0
        return True

    def _limits(self, dt_s: float) -> tuple[float, float]:
        scale = max(1.0, dt_s / JUMP_WINDOW_S)
        return self.cfg.max_jump_m * scale, self.cfg.max_yaw_jump_rad * scale

    def _jump(self, ref: _Sample, velocity: tuple[Pos3, float] | None, s: _Sample) -> RejectReason | None:
        dt = (s.stamp_ns - ref.stamp_ns) * 1e-9
        vel, yaw_rate = velocity if velocity is not None else (_ZERO3, 0.0)
        horizon = min(dt, MAX_VELOCITY_BASELINE_S)
        lim_p, lim_yaw = self._limits(dt)
        (sx, sy, sz), (rx, ry, rz), (vx, vy, vz) = s.pos, ref.pos, vel
        dx, dy, dz = sx - (rx + vx * horizon), sy - (ry + vy * horizon), sz - (rz + vz * horizon)
        if math.sqrt(dx * dx + dy * dy + dz * dz) > lim_p:
            return RejectReason.JUMP
        if lim_yaw < math.pi and abs(frames.wrap_pi(s.yaw - (ref.yaw + yaw_rate * horizon))) > lim_yaw:
            return RejectReason.JUMP
        return None

    def _candidate(self, src: _Source, s: _Sample) -> bool:
        """Track consecutive, self-consistent rejections; True if ``s`` re-anchored the source."""
        cands = src.candidates
        if cands and (s.stamp_ns <= cands[-1].stamp_ns or self._jump(cands[-1], None, s) is not None):
            cands.clear()
        cands.append(s)
        if len(cands) < self.cfg.reanchor_after:
            return False
        consistent = list(cands)
        cands.clear()
        src.min_delay_s = math.inf  # a mocap clock reset moves the clock offset
        src.history.clear()
        src.history.extend(consistent[:-1])
        src.last = consistent[-2] if len(consistent) >= 2 else None
        self._accept(src, s)
        src.reanchors += 1
        return True

    def _accept(self, src: _Source, s: _Sample) -> None:
        if src.last is not None:
            interval = max(0.0, s.arrival_s - src.last.arrival_s)
            src.ewma_dt = interval if src.ewma_dt is None else (
                (1.0 - RATE_EWMA_ALPHA) * src.ewma_dt + RATE_EWMA_ALPHA * interval)
        src.last = s
        src.min_delay_s = min(src.min_delay_s, s.arrival_s - s.stamp_s)
        src.history.append(s)
        src.vel, src.yaw_rate = _velocity(src.history)
        src.candidates.clear()
        src.accepted += 1
        src.version += 1

    # --- output ------------------------------------------------------------------

    def fuse(self, now_s: float) -> FusedPose | None:
        """The fused pose at ``now_s``, or ``None`` if no source is healthy. See the module docstring."""
        with self._lock:
            return self._fuse(float(now_s))

    def _fuse(self, now_s: float) -> FusedPose | None:
        stale = self.cfg.stale_after_s
        healthy = [i for i in self._trust_order
                   if (s := self._src[i].last) is not None and now_s - s.arrival_s <= stale]
        if not healthy:
            return None
        key = tuple((i, self._src[i].version) for i in healthy)
        if key == self._last_key and self._last_pose is not None:
            return replace(self._last_pose, age_s=max(0.0, now_s - self._last_pose.t_s))

        primary = self._src[healthy[0]]
        assert primary.last is not None
        if len(healthy) == 1:
            used = [healthy[0]]
            pos, quat = primary.last.pos, primary.last.quat
            yaw = primary.last.yaw
            t_s = primary.last.arrival_s
        else:
            poses: list[tuple[int, Pos3, Quat4]] = []
            for i in healthy:
                src = self._src[i]
                last = src.last
                assert last is not None
                h = min(max(0.0, now_s - last.arrival_s), stale)
                q = _qmul(_qz(src.yaw_rate * h), last.quat) if src.yaw_rate and h else last.quat
                (lx, ly, lz), (vx, vy, vz) = last.pos, src.vel
                poses.append((i, (lx + vx * h, ly + vy * h, lz + vz * h), q))
            rx, ry, rz = poses[0][1]
            kept = [poses[0]]
            for entry in poses[1:]:
                ex, ey, ez = entry[1]
                if math.sqrt((ex - rx) ** 2 + (ey - ry) ** 2 + (ez - rz) ** 2) > self.cfg.max_jump_m:
                    self._src[entry[0]].excluded += 1
                else:
                    kept.append(entry)
            used = [i for i, _, _ in kept]
            wsum = px = py = pz = ax = ay = az = aw = 0.0
            q_ref = kept[0][2]
            for i, p, q in kept:
                w = self._src[i].weight
                wsum += w
                px, py, pz = px + w * p[0], py + w * p[1], pz + w * p[2]
                if q[0] * q_ref[0] + q[1] * q_ref[1] + q[2] * q_ref[2] + q[3] * q_ref[3] < 0.0:
                    w = -w  # q and -q are one attitude: average on q_ref's side
                ax, ay, az, aw = ax + w * q[0], ay + w * q[1], az + w * q[2], aw + w * q[3]
            pos = (px / wsum, py / wsum, pz / wsum)
            n = math.sqrt(ax * ax + ay * ay + az * az + aw * aw)
            quat = (ax / n, ay / n, az / n, aw / n)
            yaw = _yaw(quat)
            t_s = max(s.arrival_s for i in used if (s := self._src[i].last) is not None)

        if self._yaw_unwrapped is not None:
            yaw = self._yaw_unwrapped + frames.wrap_pi(yaw - self._yaw_unwrapped)
        self._yaw_unwrapped = yaw
        self._seq += 1
        pose = FusedPose(
            t_s=t_s,
            stamp_s=primary.last.stamp_s,
            pos_enu_m=np.array(pos),
            quat_enu_xyzw=np.array(quat),
            yaw_rad=yaw,
            age_s=max(0.0, now_s - t_s),
            sources_used=tuple(used),
            seq=self._seq,
        )
        self._last_key, self._last_pose = key, pose
        return pose

    def last_pose_age(self, now_s: float) -> float:
        """Seconds since the newest accepted sample of any source arrived (inf if none yet)."""
        with self._lock:
            arrivals = [s.last.arrival_s for s in self._src if s.last is not None]
        return max(0.0, now_s - max(arrivals)) if arrivals else math.inf

    def health(self, now_s: float) -> list[SourceHealth]:
        """Per-source health at ``now_s``, in the configured order."""
        out = []
        with self._lock:
            for s in self._src:
                age = math.inf if s.last is None else max(0.0, now_s - s.last.arrival_s)
                rate = 0.0
                if s.ewma_dt is not None and s.last is not None:
                    interval = max(s.ewma_dt, age)
                    rate = 1.0 / interval if interval > 0.0 else math.inf
                out.append(SourceHealth(
                    name=s.cfg.label, key=s.cfg.key, rate_hz=rate, age_s=age, accepted=s.accepted,
                    rejected={r.value: s.rejected[r.value] for r in RejectReason if s.rejected[r.value]},
                    healthy=s.last is not None and age <= self.cfg.stale_after_s,
                    reanchors=s.reanchors, excluded=s.excluded,
                ))
        return out


def _velocity(history: deque[_Sample]) -> tuple[Pos3, float]:
    """(vel_enu_mps, yaw_rate_radps) from the last sample and the newest one at least
    VELOCITY_BASELINE_S older (or the oldest kept), by stamp spacing; bounded; zero if unknown."""
    if len(history) < 2:
        return _ZERO3, 0.0
    last = history[-1]
    before = history[0]
    limit = last.stamp_ns - int(VELOCITY_BASELINE_S * 1e9)
    for cand in reversed(history):
        if cand.stamp_ns <= limit:
            before = cand
            break
    dt = (last.stamp_ns - before.stamp_ns) * 1e-9
    if not 0.0 < dt <= MAX_VELOCITY_BASELINE_S:
        return _ZERO3, 0.0
    (lx, ly, lz), (bx, by, bz) = last.pos, before.pos
    vx, vy, vz = (lx - bx) / dt, (ly - by) / dt, (lz - bz) / dt
    speed = math.sqrt(vx * vx + vy * vy + vz * vz)
    if speed > MAX_SPEED_MPS:
        k = MAX_SPEED_MPS / speed
        vx, vy, vz = vx * k, vy * k, vz * k
    vel = (vx, vy, vz)
    yaw_rate = frames.wrap_pi(last.yaw - before.yaw) / dt
    yaw_rate = max(-MAX_YAW_RATE_RADPS, min(MAX_YAW_RATE_RADPS, yaw_rate))
    return vel, yaw_rate

# --- the decoder of gcs/cdr.py at d792937 -------------------------------------------------------

_STRUCTS = {e: (struct.Struct(e + "iII"), struct.Struct(e + "7d")) for e in ("<", ">")}
_MAX_TRAILING_PAD = 8


def _pad8(n: int) -> int:
    return (n + 7) & ~7


def _decode_reference(payload: bytes | bytearray | memoryview) -> cdr.PoseStamped:
    """Parse a CDR PoseStamped (little- or big-endian). Raises :class:`PoseDecodeError`.

    Values are returned as found: finiteness and quaternion norm are checked by
    the fusion, which counts them under their own reasons.
    """
    buf = bytes(payload)
    if len(buf) < 4 + 12:
        raise cdr.PoseDecodeError(cdr.DecodeReason.TRUNCATED, f"{len(buf)} bytes is too short for a PoseStamped")
    encap = buf[:4]
    if encap == cdr.ENCAP_CDR_LE:
        end = "<"
    elif encap == cdr.ENCAP_CDR_BE:
        end = ">"
    else:
        raise cdr.PoseDecodeError(cdr.DecodeReason.BAD_ENCAPSULATION, f"encapsulation {encap.hex()} is not plain CDR")
    body = memoryview(buf)[4:]
    head, data = _STRUCTS[end]
    sec, nsec, slen = head.unpack_from(body, 0)
    if slen == 0 or slen > cdr.MAX_FRAME_ID_BYTES:
        raise cdr.PoseDecodeError(cdr.DecodeReason.BAD_STRING, f"frame_id length {slen} out of range 1..{cdr.MAX_FRAME_ID_BYTES}")
    if nsec >= 1_000_000_000:
        raise cdr.PoseDecodeError(cdr.DecodeReason.BAD_STRING, f"stamp nanosec {nsec} >= 1e9")
    str_end = 12 + slen
    data_at = _pad8(str_end)
    need = data_at + 56
    if len(body) < need:
        raise cdr.PoseDecodeError(cdr.DecodeReason.TRUNCATED, f"{len(buf)} bytes, a PoseStamped with this frame_id needs {need + 4}")
    if len(body) > need + _MAX_TRAILING_PAD:
        raise cdr.PoseDecodeError(cdr.DecodeReason.OVERSIZED, f"{len(buf)} bytes, a PoseStamped with this frame_id has {need + 4}")
    if any(body[need:]):
        # End padding is zeros. Non-zero bytes there are data of a longer message: a
        # TransformStamped with a short child_frame_id is exactly 8 bytes longer and would
        # otherwise decode as a "pose" (its translation shifted into the position).
        raise cdr.PoseDecodeError(cdr.DecodeReason.OVERSIZED, f"{len(buf)} bytes, of which the last {len(body) - need} "
                              "are not zero padding (another message type, e.g. TransformStamped?)")
    raw = bytes(body[12:str_end])
    if raw[-1:] != b"\x00":
        raise cdr.PoseDecodeError(cdr.DecodeReason.BAD_STRING, "frame_id is not NUL-terminated")
    try:
        frame_id = raw[:-1].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise cdr.PoseDecodeError(cdr.DecodeReason.BAD_STRING, "frame_id is not UTF-8") from exc
    px, py, pz, qx, qy, qz, qw = data.unpack_from(body, data_at)
    return cdr.PoseStamped(sec, nsec, frame_id, (px, py, pz), (qx, qy, qz, qw))
