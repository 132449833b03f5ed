"""The camera system emulator: true pose in, PoseStamped CDR payloads out (one stream per source).

Pure (no Zenoh): the runner hands it the true pose after every I/O step and publishes
what :meth:`MocapEmulator.deliveries` returns. Per source (``SourceConfig``):

* samples are exposed at ``s_n = n / rate_hz - latency_s`` and delivered at
  ``d_n = n / rate_hz`` (so a source at the I/O rate delivers exactly on the steps
  and the ground station measures exactly ``latency_s``; with ``latency_growth_s_per_s`` > 0,
  a fault injection, the delay is ``latency_s + latency_growth_s_per_s * d_n``, at most
  :data:`MAX_GROWN_LATENCY_S`); the pose at ``s_n`` is
  interpolated between the two I/O steps around it (linear position, normalised
  linear quaternion interpolation);
* ``header.stamp = s_n + clock_offset_s`` (the mocap system's own clock), plus the wall time a
  real-time plant lost when it fell far behind and restarted its schedule
  (:meth:`MocapEmulator.add_clock_slip`): a camera system's clock does not stop when the plant does;
* white Gaussian noise: ``noise_pos_m`` per axis on position, ``noise_att_rad`` per
  axis as a small body-frame rotation on the attitude; plus a constant ``bias_enu_m``;
* no sample in any ``dropouts`` window, nor during random occlusion bursts (Poisson
  starts at ``occlusion_rate_hz``, exponential lengths of mean ``occlusion_mean_s``);
* output frame ``enu`` | ``ned`` | ``yup`` via :func:`gcs.wire.frames.enu_to_source`.

Randomness comes from ``numpy.random.Generator`` streams derived from the plant seed
and the source index, so the same seed gives the same samples.

Quaternions are (x, y, z, w), active rotation body -> world.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from gcs.wire.cdr import encode_pose_stamped
from gcs.wire.frames import enu_to_source
from plant_sim.config import SourceConfig

_EPS_S = 1e-9
#: A growing latency (``latency_growth_s_per_s``) stops growing here, s (bounds the pose history).
MAX_GROWN_LATENCY_S = 2.0


def _delay_s(cfg: SourceConfig, d_s: float) -> float:
    """Delivery delay of the sample delivered at sim time ``d_s``, s."""
    if cfg.latency_growth_s_per_s <= 0.0:
        return cfg.latency_s
    return min(cfg.latency_s + cfg.latency_growth_s_per_s * d_s, max(cfg.latency_s, MAX_GROWN_LATENCY_S))


Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


# Plain floats rather than numpy arrays: one sample is a handful of scalars, and numpy's
# per-call overhead would make the emulator the slowest part of a lockstep step.
def _quat_mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product of (x, y, z, w) quaternions: ``a * b``."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def _rotvec_quat(rx: float, ry: float, rz: float) -> Quat:
    """Rotation vector (rad) -> quaternion (x, y, z, w)."""
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-12:
        n = math.sqrt(1.0 + 0.25 * angle * angle)
        return (0.5 * rx / n, 0.5 * ry / n, 0.5 * rz / n, 1.0 / n)
    k = math.sin(0.5 * angle) / angle
    return (rx * k, ry * k, rz * k, math.cos(0.5 * angle))


def _normalised(q: Quat) -> Quat:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


@dataclass
class SourceStats:
    published: int = 0
    dropped_dropout: int = 0
    dropped_occlusion: int = 0


@dataclass
class MocapSource:
    """One emulated source. ``key`` is its resolved Zenoh key."""

    cfg: SourceConfig
    key: str
    noise_rng: np.random.Generator
    occlusion_rng: np.random.Generator
    stats: SourceStats = field(default_factory=SourceStats)
    clock_slip_s: float = 0.0  # wall time the plant lost; the mocap clock kept running

    def __post_init__(self) -> None:
        # First sample whose exposure is not before t = 0.
        self._n = max(0, math.ceil(self.cfg.latency_s * self.cfg.rate_hz / (1.0 - self.cfg.latency_growth_s_per_s)
                                   - _EPS_S))
        self._occl_start = math.inf
        self._occl_end = -math.inf
        if self.cfg.occlusion_rate_hz > 0.0:
            self._occl_start = float(self.occlusion_rng.exponential(1.0 / self.cfg.occlusion_rate_hz))
            self._occl_end = self._occl_start + float(self.occlusion_rng.exponential(self.cfg.occlusion_mean_s))

    @property
    def next_delivery_s(self) -> float:
        return self._n / self.cfg.rate_hz

    def _occluded(self, s: float) -> bool:
        # Advance the burst process past s (bursts are generated in time order).
        while s >= self._occl_end:
            gap = float(self.occlusion_rng.exponential(1.0 / self.cfg.occlusion_rate_hz))
            self._occl_start = self._occl_end + gap
            self._occl_end = self._occl_start + float(self.occlusion_rng.exponential(self.cfg.occlusion_mean_s))
        return self._occl_start <= s

    def _dropped(self, s: float) -> bool:
        return any(t0 <= s < t1 for t0, t1 in self.cfg.dropouts)

    def due(self, t_s: float, truth: _History) -> list[tuple[float, bytes]]:
        """(delivery time s, payload) of every sample due by sim time ``t_s`` not yet delivered."""
        out: list[tuple[float, bytes]] = []
        cfg = self.cfg
        bx, by, bz = cfg.bias_enu_m
        sp, sa = cfg.noise_pos_m, cfg.noise_att_rad
        while self._n / cfg.rate_hz <= t_s + _EPS_S:
            d = self._n / cfg.rate_hz
            s = d - _delay_s(cfg, d)
            self._n += 1
            if self._dropped(s):
                self.stats.dropped_dropout += 1
                continue
            if cfg.occlusion_rate_hz > 0.0 and self._occluded(s):
                self.stats.dropped_occlusion += 1
                continue
            (px, py, pz), q = truth.at(s)
            n = self.noise_rng.standard_normal(6).tolist()
            pos = (px + bx + sp * n[0], py + by + sp * n[1], pz + bz + sp * n[2])
            if sa > 0.0:
                q = _normalised(_quat_mul(q, _rotvec_quat(sa * n[3], sa * n[4], sa * n[5])))
            p_src, q_src = enu_to_source(pos, q, cfg.frame)
            payload = encode_pose_stamped(
                s + cfg.clock_offset_s + self.clock_slip_s,
                (float(p_src[0]), float(p_src[1]), float(p_src[2])),
                (float(q_src[0]), float(q_src[1]), float(q_src[2]), float(q_src[3])),
                cfg.frame_id,
            )
            out.append((d, payload))
            self.stats.published += 1
        return out


class _History:
    """Recent true poses at the I/O steps, for interpolation at exposure times."""

    def __init__(self, keep_s: float) -> None:
        self._keep_s = keep_s
        self._buf: deque[tuple[float, Vec3, Quat]] = deque()

    def push(self, t_s: float, pos_enu_m: np.ndarray, quat_enu_xyzw: np.ndarray) -> None:
        p = pos_enu_m.tolist() if isinstance(pos_enu_m, np.ndarray) else list(pos_enu_m)
        q = quat_enu_xyzw.tolist() if isinstance(quat_enu_xyzw, np.ndarray) else list(quat_enu_xyzw)
        self._buf.append((float(t_s), (p[0], p[1], p[2]), (q[0], q[1], q[2], q[3])))
        while len(self._buf) > 2 and self._buf[1][0] < t_s - self._keep_s:
            self._buf.popleft()

    def at(self, s: float) -> tuple[Vec3, Quat]:
        buf = self._buf
        if not buf:
            raise RuntimeError("no true pose recorded yet")
        if s <= buf[0][0]:
            return buf[0][1], buf[0][2]
        if s >= buf[-1][0]:
            return buf[-1][1], buf[-1][2]
        # Newest first: exposures are close to now.
        for i in range(len(buf) - 1, 0, -1):
            ta, pa, qa = buf[i - 1]
            tb, pb, qb = buf[i]
            if ta <= s <= tb:
                w = 0.0 if tb == ta else (s - ta) / (tb - ta)
                pos = (pa[0] + w * (pb[0] - pa[0]), pa[1] + w * (pb[1] - pa[1]), pa[2] + w * (pb[2] - pa[2]))
                if qa == qb:
                    return pos, qa
                sign = 1.0 if qa[0] * qb[0] + qa[1] * qb[1] + qa[2] * qb[2] + qa[3] * qb[3] >= 0.0 else -1.0
                q = tuple(a + w * (sign * b - a) for a, b in zip(qa, qb, strict=True))
                return pos, _normalised((q[0], q[1], q[2], q[3]))
        return buf[0][1], buf[0][2]


class MocapEmulator:
    """Every source of one vehicle. Call :meth:`record` after each step, then :meth:`deliveries`."""

    def __init__(self, sources: list[SourceConfig], vehicle: str, seed: int, io_period_s: float) -> None:
        root = np.random.SeedSequence([seed, 0x6D6F636170])  # "mocap": independent of the physics streams
        children = root.spawn(max(1, len(sources)))
        self.sources: list[MocapSource] = []
        for cfg, ss in zip(sources, children, strict=False):
            noise_ss, occl_ss = ss.spawn(2)
            self.sources.append(
                MocapSource(cfg, cfg.resolved_key(vehicle), np.random.default_rng(noise_ss), np.random.default_rng(occl_ss))
            )
        keep = max((_delay_s(c, math.inf) for c in sources), default=0.0) + 2.0 * io_period_s
        self._history = _History(keep)

    def record(self, t_s: float, pos_enu_m: np.ndarray, quat_enu_xyzw: np.ndarray) -> None:
        """The true pose (ENU m, quaternion x, y, z, w) at sim time ``t_s``; times must increase."""
        self._history.push(t_s, pos_enu_m, quat_enu_xyzw)

    def add_clock_slip(self, lost_s: float) -> None:
        """A real-time plant skipped ``lost_s`` of wall time (it fell behind and restarted its
        schedule): the mocap clock, which runs on wall time, is that much further ahead of sim time."""
        for src in self.sources:
            src.clock_slip_s += lost_s

    def deliveries(self, t_s: float) -> list[tuple[str, bytes]]:
        """(key, payload) of every sample due by sim time ``t_s``, in delivery-time order."""
        timed: list[tuple[float, int, str, bytes]] = []
        for i, src in enumerate(self.sources):
            for d, payload in src.due(t_s, self._history):
                timed.append((d, i, src.key, payload))
        timed.sort(key=lambda x: (x[0], x[1]))
        return [(k, p) for _, _, k, p in timed]

    def stats(self) -> dict[str, SourceStats]:
        return {s.key: s.stats for s in self.sources}
