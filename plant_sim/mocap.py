"""The camera system emulator: true pose in, PoseStamped CDR payloads out (one stream per source).

Pure (no Zenoh): the runner hands it the true pose after every I/O step and publishes
what :meth:`MocapEmulator.deliveries` returns. Per source (``SourceConfig``):

* samples are exposed at ``s_n = n / rate_hz - latency_s`` and delivered at
  ``d_n = n / rate_hz`` (so a source at the I/O rate delivers exactly on the steps
  and the ground station measures exactly ``latency_s``); the pose at ``s_n`` is
  interpolated between the two I/O steps around it (linear position, normalised
  linear quaternion interpolation);
* ``header.stamp = s_n + clock_offset_s`` (the mocap system's own clock);
* white Gaussian noise: ``noise_pos_m`` per axis on position, ``noise_att_rad`` per
  axis as a small body-frame rotation on the attitude; plus a constant ``bias_enu_m``;
* no sample in any ``dropouts`` window, nor during random occlusion bursts (Poisson
  starts at ``occlusion_rate_hz``, exponential lengths of mean ``occlusion_mean_s``);
* output frame ``enu`` | ``ned`` | ``yup`` via :func:`gcs.frames.enu_to_source`.

Randomness comes from ``numpy.random.Generator`` streams derived from the plant seed
and the source index, so the same seed gives the same samples.

Quaternions are (x, y, z, w), active rotation body -> world.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from gcs.cdr import encode_pose_stamped
from gcs.frames import enu_to_source
from plant_sim.config import SourceConfig

_EPS_S = 1e-9


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (x, y, z, w) quaternions: ``a * b``."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def _rotvec_quat(rv: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) -> quaternion (x, y, z, w)."""
    angle = float(np.linalg.norm(rv))
    if angle < 1e-12:
        return np.array([0.5 * rv[0], 0.5 * rv[1], 0.5 * rv[2], 1.0]) / math.sqrt(1.0 + 0.25 * angle * angle)
    axis = rv / angle
    s = math.sin(0.5 * angle)
    return np.array([axis[0] * s, axis[1] * s, axis[2] * s, math.cos(0.5 * angle)])


@dataclass
class _Truth:
    t_s: float
    pos_enu_m: np.ndarray
    quat_enu_xyzw: np.ndarray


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

    def __post_init__(self) -> None:
        # First sample whose exposure is not before t = 0.
        self._n = max(0, math.ceil(self.cfg.latency_s * self.cfg.rate_hz - _EPS_S))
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
        while self._n / cfg.rate_hz <= t_s + _EPS_S:
            d = self._n / cfg.rate_hz
            s = d - cfg.latency_s
            self._n += 1
            if self._dropped(s):
                self.stats.dropped_dropout += 1
                continue
            if cfg.occlusion_rate_hz > 0.0 and self._occluded(s):
                self.stats.dropped_occlusion += 1
                continue
            pos, q = truth.at(s)
            noise = self.noise_rng.standard_normal(6)
            pos = pos + np.asarray(cfg.bias_enu_m) + cfg.noise_pos_m * noise[:3]
            if cfg.noise_att_rad > 0.0:
                q = _quat_mul(q, _rotvec_quat(cfg.noise_att_rad * noise[3:]))
                q /= np.linalg.norm(q)
            p_src, q_src = enu_to_source(pos, q, cfg.frame)
            out.append((d, encode_pose_stamped(
                    s + cfg.clock_offset_s,
                    (float(p_src[0]), float(p_src[1]), float(p_src[2])),
                    (float(q_src[0]), float(q_src[1]), float(q_src[2]), float(q_src[3])),
                    cfg.frame_id,
                )
            ))
            self.stats.published += 1
        return out


class _History:
    """Recent true poses at the I/O steps, for interpolation at exposure times."""

    def __init__(self, keep_s: float) -> None:
        self._keep_s = keep_s
        self._buf: deque[_Truth] = deque()

    def push(self, t_s: float, pos_enu_m: np.ndarray, quat_enu_xyzw: np.ndarray) -> None:
        self._buf.append(_Truth(t_s, np.array(pos_enu_m, dtype=np.float64), np.array(quat_enu_xyzw, dtype=np.float64)))
        while len(self._buf) > 2 and self._buf[1].t_s < t_s - self._keep_s:
            self._buf.popleft()

    def at(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        buf = self._buf
        if not buf:
            raise RuntimeError("no true pose recorded yet")
        if s <= buf[0].t_s:
            return buf[0].pos_enu_m.copy(), buf[0].quat_enu_xyzw.copy()
        if s >= buf[-1].t_s:
            return buf[-1].pos_enu_m.copy(), buf[-1].quat_enu_xyzw.copy()
        # Newest first: exposures are close to now.
        for i in range(len(buf) - 1, 0, -1):
            a, b = buf[i - 1], buf[i]
            if a.t_s <= s <= b.t_s:
                w = 0.0 if b.t_s == a.t_s else (s - a.t_s) / (b.t_s - a.t_s)
                pos = a.pos_enu_m + w * (b.pos_enu_m - a.pos_enu_m)
                qb = b.quat_enu_xyzw if float(np.dot(a.quat_enu_xyzw, b.quat_enu_xyzw)) >= 0 else -b.quat_enu_xyzw
                q = a.quat_enu_xyzw + w * (qb - a.quat_enu_xyzw)
                return pos, q / np.linalg.norm(q)
        return buf[0].pos_enu_m.copy(), buf[0].quat_enu_xyzw.copy()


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
        keep = max((c.latency_s for c in sources), default=0.0) + 2.0 * io_period_s
        self._history = _History(keep)

    def record(self, t_s: float, pos_enu_m: np.ndarray, quat_enu_xyzw: np.ndarray) -> None:
        """The true pose (ENU m, quaternion x, y, z, w) at sim time ``t_s``; times must increase."""
        self._history.push(t_s, pos_enu_m, quat_enu_xyzw)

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
