"""Multi-source mocap fusion: raw PoseStamped payloads in, one ENU pose per tick out.

Pure: no I/O, no clock reads. Every call takes the arrival time from the caller's
clock (``arrival_s``, ``now_s``: seconds, any epoch, the same clock for all
calls; in lockstep the plant's sim time). Mocap stamps (``header.stamp``) come
from the mocap system's clock, which may be offset from ours by any amount: they
are used only for ordering and for the spacing of samples; staleness is judged
by arrival time.

Per source, :meth:`Fusion.add_sample` runs these checks in order; the first that
fails rejects the sample and counts it under its :class:`RejectReason`:

1. ``rate`` - burst protection: a token bucket refilled at ``max_rate_hz`` holding
   at most :data:`RATE_BURST` samples (several samples delivered in one lockstep
   step pass; a sustained flood above ``max_rate_hz`` is dropped before decoding);
2. ``truncated`` / ``oversized`` / ``bad_encapsulation`` / ``bad_string`` - the CDR
   decoder (:mod:`gcs.wire.cdr`);
3. ``frame_changed`` - the header's ``frame_id`` differs from the one of the source's first
   accepted sample (the source switched frames, or another publisher shares its key); such a
   sample never re-anchors the source;
4. ``nonfinite`` - NaN or inf anywhere, or a coordinate beyond
   :data:`MAX_ABS_POS_M` (no lab is that large; it keeps the arithmetic finite);
5. ``bad_quaternion`` - norm zero or off 1 by more than ``quat_norm_tol``
   (smaller deviations are normalised);
6. ``duplicate`` (the stamp equals the last accepted one) / ``out_of_order``
   (the stamp is older);
7. ``late`` - the sample's delay (arrival time minus stamp) exceeds the smallest delay this source
   has shown by more than :data:`MAX_LATENCY_GROWTH_S`: its latency is growing (a congested
   network, an overloaded mocap PC) and its poses describe the past. Both clocks may be
   offset by any amount; only the growth of their difference counts (a re-anchor starts over);
8. ``jump`` - the position differs from the one predicted from the last accepted
   sample (last position + estimated velocity x stamp spacing) by more than
   ``max_jump_m * max(1, dt / 0.1 s)``, or the yaw likewise by more than
   ``max_yaw_jump_rad * max(1, dt / 0.1 s)``: the limits are per 100 ms of stamp
   spacing, so a source that was silent for a while may come back further away.

The timing baseline: ``late`` and ``rate`` judge a sample against what its source has shown (its
smallest delay, its arrival rhythm), which is meaningless until the source has shown something. Until
its accepted samples span :data:`BASELINE_S` of arrival time (or :data:`BASELINE_MAX_S` after its
first sample, whatever it sent) a sample failing one of those two checks is not a rejection: it is
discarded as :attr:`RejectReason.SETTLING` and counted in :attr:`SourceHealth.settling`, not in
``rejected``. (A station starting up delivers its first samples in bursts, late: its own imports
and threads hold the interpreter while the mocap already flows.) A payload fault is a rejection
from the first sample on.

Re-anchoring: ``reanchor_after`` consecutive samples rejected as ``jump`` or
``out_of_order`` that agree with each other (increasing stamps, each within the
jump limits of the previous one) are a real relocation or a mocap clock reset,
not an outlier: the last of them is accepted and becomes the new reference
(counted in :attr:`SourceHealth.reanchors`). A single outlier, or noise that
does not agree with itself, never re-anchors.

Accepted samples are converted to ENU (:func:`gcs.wire.frames.source_to_enu`), then
aligned by the source's offsets: ``p = Rz(yaw_offset_rad) p_src + offset_enu_m``,
``q = qz(yaw_offset_rad) * q_src``. Quaternions are (x, y, z, w) throughout.

:meth:`Fusion.fuse` combines the healthy sources (last accepted sample not older
than ``stale_after_s`` by arrival). With one, its latest sample is returned as
is: no extrapolation, no delay. With several, each is extrapolated to ``now_s``
with its own velocity estimate (its last sample minus the newest one at least
:data:`VELOCITY_BASELINE_S` older, over their stamp spacing - a one-frame
difference would turn millimetres of mocap noise into decimetres per second -
bounded by :data:`MAX_SPEED_MPS` / :data:`MAX_YAW_RATE_RADPS`; horizon at most
``stale_after_s``); a source further than ``max_jump_m`` from the most trusted
one is left out of that fused sample (it is biased or lost its body; counted in
:attr:`SourceHealth.excluded`); the rest are averaged with weights
``1 / sigma_m**2``, the attitude by a sign-aligned weighted quaternion mean.
The yaw handed to the controller is unwrapped (continuous across +-pi over time).

The methods take a lock, so ``add_sample`` may be called from a transport thread
while the control loop calls ``fuse``.
"""

from __future__ import annotations

import enum
import math
import threading
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import numpy as np
from numpy.typing import NDArray

from controllers.angles import wrap_pi
from gcs.core.config import FusionConfig, SourceConfig
from gcs.wire import cdr, frames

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
#: A source's timing baseline forms over this much arrival time of accepted samples, s ...
BASELINE_S = 1.0
#: ... or at the latest this long after its first sample, s (a source that is late from its first
#: sample on is then rejected as late like any other).
BASELINE_MAX_S = 5.0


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
    #: Not a rejection: discarded by the ``late`` or ``rate`` check before the source's timing baseline
    #: formed (see the module docstring); counted in :attr:`SourceHealth.settling`.
    SETTLING = "settling"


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
    RejectReason.SETTLING: "discarded while the source's timing baseline forms (not a rejection)",
}
#: The checks that judge a sample by its source's history of arrivals (see BASELINE_S).
_TIMING_CHECKS = frozenset({RejectReason.LATE, RejectReason.RATE})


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
    #: Samples discarded before the source's timing baseline formed (not rejections).
    settling: int = 0


# Per-sample state is plain floats and tuples: on 3- and 4-vectors numpy's per-call cost is most of
# the work, and a station flying 50 vehicles runs this 50 x 120 times a second. Arrays are made
# only for the FusedPose handed out.
_ZERO3: Pos3 = (0.0, 0.0, 0.0)

# One accepted sample, a plain tuple because one is built per pose (far cheaper than a dataclass
# instance): (arrival_s: our clock, s; stamp_ns: mocap clock, ns; stamp_s: the same, s; pos: ENU m;
# quat: x y z w, unit, body FLU -> world ENU; yaw: rad in (-pi, pi]).
_Sample = tuple[float, int, float, Pos3, Quat4, float]

_BURST = float(RATE_BURST)
_EWMA_KEEP = 1.0 - RATE_EWMA_ALPHA
_VELOCITY_BASELINE_NS = int(VELOCITY_BASELINE_S * 1e9)
# A speed above MAX_SPEED_MPS is a squared speed above this: sqrt is monotonic and exact here, so
# the bound needs no square root for speeds within it.
_MAX_SPEED2 = MAX_SPEED_MPS * MAX_SPEED_MPS
assert math.sqrt(_MAX_SPEED2) == MAX_SPEED_MPS


@dataclass(slots=True)
class _Source:
    cfg: SourceConfig
    rot_cs: tuple[float, float]  # (cos, sin) of yaw_offset: Rz(yaw_offset)
    q_off: Quat4  # qz(yaw_offset), x y z w
    offset: Pos3
    weight: float
    aligned: bool  # no offset and no yaw offset: skip the alignment
    plain: bool  # frame "enu" and aligned: the pose is used as it arrives (after normalising)
    frame_id: str | None = None  # header.frame_id of the first accepted sample
    frame_raw: bytes | None = None  # the same as in the payload (NUL included): compared, not decoded
    min_delay_s: float = math.inf  # smallest arrival - stamp of an accepted sample (clock offset + latency)
    vel: Pos3 = _ZERO3  # ENU m/s, from the last sample and before
    yaw_rate: float = 0.0  # rad/s
    last: _Sample | None = None
    # The velocity's two samples: the last and ``before``, the newest accepted one at least
    # VELOCITY_BASELINE_S older (stamps), among the last _HISTORY accepted (else the oldest of them).
    # ``recent`` holds the accepted samples after ``before`` (the last _HISTORY at most); with stamps
    # strictly increasing (only later stamps are accepted; a re-anchor starts over), ``before``
    # follows the last by popping the front of ``recent``, instead of a search every sample.
    before: _Sample | None = None
    recent: deque[_Sample] = field(default_factory=lambda: deque(maxlen=_HISTORY))
    version: int = 0
    accepted: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    reanchors: int = 0
    excluded: int = 0
    candidates: list[_Sample] = field(default_factory=list)
    tokens: float = _BURST
    token_t: float | None = None
    ewma_dt: float | None = None
    # The timing baseline (see BASELINE_S): first sample seen, first accepted (arrival s), formed yet.
    first_seen_s: float | None = None
    first_accepted_s: float | None = None
    baseline: bool = False
    settling: int = 0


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
    """As :func:`gcs.wire.frames.yaw_from_quat`, on a tuple."""
    x, y, z, w = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


# FusedPose without its generated __init__: a frozen dataclass sets each field through
# object.__setattr__, and the slots' own setters cost half of that. Same object, same values: the
# generated __init__ does nothing else (no defaults, no __post_init__).
_new_object = object.__new__
(_set_t, _set_stamp, _set_pos, _set_quat, _set_yaw, _set_age, _set_used, _set_seq) = (
    FusedPose.__dict__[name].__set__ for name in (
        "t_s", "stamp_s", "pos_enu_m", "quat_enu_xyzw", "yaw_rad", "age_s", "sources_used", "seq"))
assert len(fields(FusedPose)) == 8  # a new field needs its setter here


def _new_pose(t_s: float, stamp_s: float, pos_enu_m: Vec, quat_enu_xyzw: Vec, yaw_rad: float, age_s: float,
              sources_used: tuple[int, ...], seq: int) -> FusedPose:
    """``FusedPose(t_s, stamp_s, ...)``, faster (see above)."""
    pose: FusedPose = _new_object(FusedPose)
    _set_t(pose, t_s)
    _set_stamp(pose, stamp_s)
    _set_pos(pose, pos_enu_m)
    _set_quat(pose, quat_enu_xyzw)
    _set_yaw(pose, yaw_rad)
    _set_age(pose, age_s)
    _set_used(pose, sources_used)
    _set_seq(pose, seq)
    return pose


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
            aligned = s.yaw_offset_rad == 0.0 and s.offset_enu_m == (0.0, 0.0, 0.0)
            self._src.append(_Source(
                cfg=s,
                rot_cs=(c, sn),
                q_off=_qz(s.yaw_offset_rad),
                offset=(float(s.offset_enu_m[0]), float(s.offset_enu_m[1]), float(s.offset_enu_m[2])),
                # Relative weights in (0, 1]: 1/sigma^2 scaled so that tiny sigmas cannot overflow.
                weight=(sigma_min / s.sigma_m) ** 2,
                aligned=aligned,
                plain=aligned and s.frame == "enu",
            ))
        # Most trusted first; ties keep the configured order.
        self._trust_order = sorted(range(len(self._src)), key=lambda i: (-self._src[i].weight, i))
        self._trusted = [self._src[i] for i in self._trust_order]
        self._none_healthy = (-1,) * len(self._src)
        # The configuration read once: attribute look-ups on the per-pose path add up.
        self._rate_hz = float(cfg.max_rate_hz)
        # FusionConfig keeps this below 1, so that a zero quaternion (norm 0) and any one with a
        # component beyond 2 (norm > 2, squares never overflow) fail the norm check on their own.
        self._quat_tol = float(cfg.quat_norm_tol)
        self._max_jump_m = float(cfg.max_jump_m)
        self._max_yaw_jump_rad = float(cfg.max_yaw_jump_rad)
        self._stale_s = float(cfg.stale_after_s)
        self._one = len(self._src) == 1
        self._lock = threading.Lock()
        self._acquire, self._release = self._lock.acquire, self._lock.release
        self._seq = 0
        self._last_key: object = None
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
        arrival_s = float(arrival_s)
        # acquire/release rather than `with`: a third of the cost, on every pose.
        self._acquire()
        try:
            reason = self._add(src, arrival_s, payload)
            if not src.baseline:
                reason = self._settle(src, arrival_s, reason)
            if reason is not None and reason is not RejectReason.SETTLING:
                src.rejected[reason.value] += 1
            return reason
        finally:
            self._release()

    @staticmethod
    def _settle(src: _Source, arrival_s: float, reason: RejectReason | None) -> RejectReason | None:
        """Before the source's timing baseline formed: note its progress, and turn a ``late`` or ``rate``
        verdict into :attr:`RejectReason.SETTLING` (counted in ``src.settling``)."""
        if src.first_seen_s is None:
            src.first_seen_s = arrival_s
        if reason is None:
            if src.first_accepted_s is None:
                src.first_accepted_s = arrival_s
            elif arrival_s - src.first_accepted_s >= BASELINE_S:
                src.baseline = True
            return None
        if arrival_s - src.first_seen_s >= BASELINE_MAX_S:
            src.baseline = True
        elif reason in _TIMING_CHECKS:
            src.settling += 1
            return RejectReason.SETTLING
        return reason

    def _add(self, src: _Source, arrival_s: float, payload: bytes) -> RejectReason | None:
        """The checks of the module docstring, in its order; a sample that passes them is accepted."""
        if not self._take_token(src, arrival_s):  # 1. before decoding, so that a flood costs little
            return RejectReason.RATE
        try:  # 2.
            sec, nsec, raw, px, py, pz, qx, qy, qz, qw = cdr.decode_pose_fields(payload)
        except cdr.PoseDecodeError as exc:
            return _FROM_DECODE[exc.reason]
        if raw != src.frame_raw:  # 3. (bytes equal to the first accepted sample's are its valid frame_id)
            reason = _frame_verdict(src, raw)
            if reason is not None:
                return reason
        # 4. finite and in range; 5. unit quaternion. NaN fails every comparison, so the range test
        # also finds non-finite coordinates, and a non-finite quaternion component fails the norm
        # test: only then is it told apart. A zero quaternion and any with a component beyond 2
        # fail the norm test too (see _quat_tol).
        if not (-MAX_ABS_POS_M <= px <= MAX_ABS_POS_M and -MAX_ABS_POS_M <= py <= MAX_ABS_POS_M
                and -MAX_ABS_POS_M <= pz <= MAX_ABS_POS_M):
            return RejectReason.NONFINITE
        norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if not abs(norm - 1.0) <= self._quat_tol:
            if not (math.isfinite(qx) and math.isfinite(qy) and math.isfinite(qz) and math.isfinite(qw)):
                return RejectReason.NONFINITE
            return RejectReason.BAD_QUATERNION
        pos: Pos3 = (px, py, pz)
        quat: Quat4 = (qx / norm, qy / norm, qz / norm, qw / norm)
        if not src.plain:
            world = self._to_world(src, pos, quat)
            if world is None:
                return RejectReason.NONFINITE
            pos, quat = world
        stamp_ns = sec * 1_000_000_000 + nsec
        sample: _Sample = (arrival_s, stamp_ns, stamp_ns * 1e-9, pos, quat, _yaw(quat))

        last = src.last
        if last is None:
            src.frame_raw, src.frame_id = raw, cdr.decode_frame_id(raw)
            _accept(src, sample)
            return None
        # 6. duplicate / out of order; 7. late; 8. jump.
        if stamp_ns == last[1]:
            return RejectReason.DUPLICATE
        if stamp_ns < last[1]:
            reason = RejectReason.OUT_OF_ORDER
        elif arrival_s - sample[2] - src.min_delay_s > MAX_LATENCY_GROWTH_S:
            return RejectReason.LATE  # not a re-anchor candidate: a clock reset shows as out of order
        else:
            reason = self._jump(last, src.vel, src.yaw_rate, sample)
        if reason is None:
            _accept(src, sample)
            return None
        return None if self._candidate(src, sample) else reason

    def _take_token(self, src: _Source, arrival_s: float) -> bool:
        """Check 1, the token bucket: True (and one token taken) if the sample may pass."""
        tokens = src.tokens
        if src.token_t is None:
            src.token_t = arrival_s
        else:
            elapsed = arrival_s - src.token_t
            if elapsed > 0.0:  # a clock going backwards (or NaN) refills nothing and stays behind
                tokens += elapsed * self._rate_hz
                if not tokens < _BURST:
                    tokens = _BURST
                src.token_t = arrival_s
        if tokens < 1.0:
            src.tokens = tokens
            return False
        src.tokens = tokens - 1.0
        return True

    def _to_world(self, src: _Source, p_src: Pos3, q_src: Quat4) -> tuple[Pos3, Quat4] | None:
        """The source's frame to ENU, then its alignment; None if the result is out of range."""
        if src.cfg.frame == "enu":
            p_enu, q_enu = p_src, q_src
        else:
            p_enu, q_enu = frames.source_to_enu_floats(p_src, q_src, src.cfg.frame)
        if src.aligned:
            return p_enu, q_enu
        c, sn = src.rot_cs
        ox, oy, oz = src.offset
        ex, ey, ez = p_enu
        pos = (c * ex - sn * ey + ox, sn * ex + c * ey + oy, ez + oz)
        if max(abs(pos[0]), abs(pos[1]), abs(pos[2])) > MAX_ABS_POS_M:
            return None
        rx, ry, rz, rw = _qmul(src.q_off, q_enu)
        n = math.sqrt(rx * rx + ry * ry + rz * rz + rw * rw)
        return pos, (rx / n, ry / n, rz / n, rw / n)

    def _jump(self, ref: _Sample, vel: Pos3, yaw_rate: float, s: _Sample) -> RejectReason | None:
        """Check 8: ``s`` against ``ref`` moved on by ``vel`` (ENU m/s) and ``yaw_rate`` (rad/s) over
        their stamp spacing (at most MAX_VELOCITY_BASELINE_S of it), within the limits per
        JUMP_WINDOW_S of that spacing."""
        dt = (s[1] - ref[1]) * 1e-9
        horizon = dt if dt < MAX_VELOCITY_BASELINE_S else MAX_VELOCITY_BASELINE_S
        scale = dt / JUMP_WINDOW_S if dt > JUMP_WINDOW_S else 1.0
        (sx, sy, sz), (rx, ry, rz), (vx, vy, vz) = s[3], ref[3], vel
        dx, dy, dz = sx - (rx + vx * horizon), sy - (ry + vy * horizon), sz - (rz + vz * horizon)
        if math.sqrt(dx * dx + dy * dy + dz * dz) > self._max_jump_m * scale:
            return RejectReason.JUMP
        lim_yaw = self._max_yaw_jump_rad * scale
        if lim_yaw < math.pi and abs(wrap_pi(s[5] - (ref[5] + yaw_rate * horizon))) > lim_yaw:
            return RejectReason.JUMP
        return None

    def _candidate(self, src: _Source, s: _Sample) -> bool:
        """Track consecutive, self-consistent rejections; True if ``s`` re-anchored the source."""
        cands = src.candidates
        if cands and (s[1] <= cands[-1][1] or self._jump(cands[-1], _ZERO3, 0.0, s) is not None):
            cands.clear()
        cands.append(s)
        if len(cands) < self.cfg.reanchor_after:
            return False
        consistent = list(cands)
        cands.clear()
        src.min_delay_s = math.inf  # a mocap clock reset moves the clock offset
        src.before = None
        src.recent.clear()
        src.recent.extend(consistent[:-1])
        src.last = consistent[-2] if len(consistent) >= 2 else None
        _accept(src, s)
        src.reanchors += 1
        return True

    # --- output ------------------------------------------------------------------

    def fuse(self, now_s: float) -> FusedPose | None:
        """The fused pose at ``now_s``, or ``None`` if no source is healthy. See the module docstring."""
        now_s = float(now_s)
        self._acquire()
        try:
            stale = self._stale_s
            key: object
            if self._one:
                last = self._src[0].last
                if last is None or not now_s - last[0] <= stale:
                    return None
                key = self._src[0].version
                healthy = self._trust_order
            else:
                # Per source in trust order, its version if healthy, else -1: equal keys, equal
                # healthy sources with the same samples (versions start at 1 with the first sample).
                key = tuple([s.version if (last := s.last) is not None and now_s - last[0] <= stale else -1
                             for s in self._trusted])
                if key == self._none_healthy:
                    return None
                healthy = [i for i, v in zip(self._trust_order, key, strict=True) if v >= 0]
            cached = self._last_pose
            if cached is not None and key == self._last_key:
                # Nothing new: the same pose, older. Handed out again as it is if even its age is unchanged.
                age_s = now_s - cached.t_s
                if not age_s > 0.0:
                    age_s = 0.0
                if age_s == cached.age_s:
                    return cached
                return _new_pose(cached.t_s, cached.stamp_s, cached.pos_enu_m, cached.quat_enu_xyzw, cached.yaw_rad,
                                 age_s, cached.sources_used, cached.seq)

            primary = self._src[healthy[0]].last
            assert primary is not None
            if len(healthy) == 1:
                used: tuple[int, ...] = (healthy[0],)
                t_s, _, _, pos, quat, yaw = primary
            else:
                used, t_s, pos, quat, yaw = self._combine(now_s, healthy)

            prev = self._yaw_unwrapped
            if prev is not None:
                yaw = prev + wrap_pi(yaw - prev)
            self._yaw_unwrapped = yaw
            self._seq += 1
            age_s = now_s - t_s
            if not age_s > 0.0:
                age_s = 0.0
            pose = _new_pose(t_s, primary[2], np.array(pos), np.array(quat), yaw, age_s, used, self._seq)
            self._last_key, self._last_pose = key, pose
            return pose
        finally:
            self._release()

    def _combine(self, now_s: float, healthy: list[int]) -> tuple[tuple[int, ...], float, Pos3, Quat4, float]:
        """Several healthy sources (most trusted first) -> (used, t_s, pos, quat, yaw): extrapolated to
        ``now_s``, the outliers left out, the rest averaged (module docstring). One pass: the most
        trusted source is always used, and each other one is compared with it as it comes."""
        stale = self._stale_s
        max_jump_m = self._max_jump_m
        used: list[int] = []
        wsum = px = py = pz = ax = ay = az = aw = 0.0
        t_s = rx = ry = rz = 0.0
        q_ref: Quat4 = (0.0, 0.0, 0.0, 1.0)
        for i in healthy:
            src = self._src[i]
            last = src.last
            assert last is not None
            arrival_s = last[0]
            h = now_s - arrival_s
            if not h > 0.0:
                h = 0.0
            if stale < h:
                h = stale
            q = _qmul(_qz(src.yaw_rate * h), last[4]) if src.yaw_rate and h else last[4]
            (lx, ly, lz), (vx, vy, vz) = last[3], src.vel
            ex, ey, ez = lx + vx * h, ly + vy * h, lz + vz * h
            if used:
                if math.sqrt((ex - rx) ** 2 + (ey - ry) ** 2 + (ez - rz) ** 2) > max_jump_m:
                    src.excluded += 1
                    continue
                if arrival_s > t_s:  # as max() over the used ones, in their order
                    t_s = arrival_s
            else:
                rx, ry, rz, q_ref, t_s = ex, ey, ez, q, arrival_s
            used.append(i)
            w = src.weight
            wsum += w
            px, py, pz = px + w * ex, py + w * ey, pz + w * ez
            if q[0] * q_ref[0] + q[1] * q_ref[1] + q[2] * q_ref[2] + q[3] * q_ref[3] < 0.0:
                w = -w  # q and -q are one attitude: average on q_ref's side
            ax, ay, az, aw = ax + w * q[0], ay + w * q[1], az + w * q[2], aw + w * q[3]
        n = math.sqrt(ax * ax + ay * ay + az * az + aw * aw)
        quat = (ax / n, ay / n, az / n, aw / n)
        return tuple(used), t_s, (px / wsum, py / wsum, pz / wsum), quat, _yaw(quat)

    def last_pose_age(self, now_s: float) -> float:
        """Seconds since the newest accepted sample of any source arrived (inf if none yet)."""
        with self._lock:
            arrivals = [s.last[0] for s in self._src if s.last is not None]
        return max(0.0, now_s - max(arrivals)) if arrivals else math.inf

    def health(self, now_s: float) -> list[SourceHealth]:
        """Per-source health at ``now_s``, in the configured order."""
        out = []
        with self._lock:
            for s in self._src:
                age = math.inf if s.last is None else max(0.0, now_s - s.last[0])
                rate = 0.0
                if s.ewma_dt is not None and s.last is not None:
                    interval = max(s.ewma_dt, age)
                    rate = 1.0 / interval if interval > 0.0 else math.inf
                out.append(SourceHealth(
                    name=s.cfg.label, key=s.cfg.key, rate_hz=rate, age_s=age, accepted=s.accepted,
                    rejected={r.value: s.rejected[r.value] for r in RejectReason if s.rejected[r.value]},
                    healthy=s.last is not None and age <= self.cfg.stale_after_s,
                    reanchors=s.reanchors, excluded=s.excluded, settling=s.settling,
                ))
        return out


def _frame_verdict(src: _Source, raw: bytes) -> RejectReason | None:
    """Check 3 for frame_id bytes other than the source's: a string the decoder would refuse is
    ``bad_string``; a valid one is another frame unless the source has none yet."""
    try:
        cdr.decode_frame_id(raw)
    except cdr.PoseDecodeError:
        return RejectReason.BAD_STRING
    return None if src.frame_raw is None else RejectReason.FRAME_CHANGED


def _accept(src: _Source, s: _Sample) -> None:
    """Store ``s`` as the source's last sample: its arrival rhythm (``ewma_dt``), its smallest delay,
    and its velocity: ``vel`` (ENU m/s) and ``yaw_rate`` (rad/s) from ``s`` and the newest sample at
    least VELOCITY_BASELINE_S older (or the oldest of the last _HISTORY), by stamp spacing; bounded;
    zero if unknown."""
    arrival_s, stamp_ns = s[0], s[1]
    last = src.last
    if last is not None:
        interval = arrival_s - last[0]
        if not interval > 0.0:
            interval = 0.0
        ewma = src.ewma_dt
        src.ewma_dt = interval if ewma is None else _EWMA_KEEP * ewma + RATE_EWMA_ALPHA * interval
    src.last = s
    delay = arrival_s - s[2]
    if delay < src.min_delay_s:
        src.min_delay_s = delay
    if src.candidates:
        src.candidates.clear()
    src.accepted += 1
    src.version += 1

    recent = src.recent
    recent.append(s)
    limit = stamp_ns - _VELOCITY_BASELINE_NS
    before = src.before
    while recent[0][1] <= limit:  # never ``s`` itself: its stamp is above the limit
        before = recent.popleft()
    src.before = before
    if before is None or len(recent) == _HISTORY:
        before = recent[0]  # none old enough among the last _HISTORY: the oldest of them
    dt = (stamp_ns - before[1]) * 1e-9
    if not 0.0 < dt <= MAX_VELOCITY_BASELINE_S:
        src.vel, src.yaw_rate = _ZERO3, 0.0
        return
    (lx, ly, lz), (bx, by, bz) = s[3], before[3]
    vx, vy, vz = (lx - bx) / dt, (ly - by) / dt, (lz - bz) / dt
    speed2 = vx * vx + vy * vy + vz * vz
    if speed2 > _MAX_SPEED2:
        f = MAX_SPEED_MPS / math.sqrt(speed2)
        vx, vy, vz = vx * f, vy * f, vz * f
    yaw_rate = wrap_pi(s[5] - before[5]) / dt
    if not yaw_rate < MAX_YAW_RATE_RADPS:
        yaw_rate = MAX_YAW_RATE_RADPS
    elif not yaw_rate > -MAX_YAW_RATE_RADPS:
        yaw_rate = -MAX_YAW_RATE_RADPS
    src.vel, src.yaw_rate = (vx, vy, vz), yaw_rate
