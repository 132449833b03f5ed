"""Writes fusion_golden.npz: the PoseStamped decoder and the mocap fusion on recorded payload sequences.

tests/test_fusion_fast.py holds ``gcs.wire.cdr.decode_pose_stamped`` and ``gcs.core.fusion.Fusion`` to these
outputs bit for bit, so that the fusion's code can be reshaped (its checks, its per-pose path)
while what it decides stays exactly as it is. Run it only when the fusion's rules themselves are
meant to change: ``python tests/data/make_fusion_golden.py``.

Inputs:

* the decoder: 1500 payloads, valid little- and big-endian PoseStamped and mutations of them
  (bytes flipped, cut, extended, the frame_id length and nanosec at and beyond their bounds, random
  bytes), some handed over as ``bytearray`` or ``memoryview``; every :class:`gcs.wire.cdr.DecodeReason`;
* the fusion: four set-ups (one source; two sources with a rate limit that lets 10 kHz bursts
  through; two sources, one NED, offset and rotated; three sources, Y-up, rotated and offset, a
  tight rate limit and staleness), each a 1000-frame flight of a vehicle circling and turning
  through +-pi, for one second faster than the velocity estimate's bounds, with faults: NaN, inf
  and absurd positions, zero and non-unit quaternions, outliers, yaw flips, changed frame_ids,
  big-endian messages, corrupted payloads, duplicates, reordered samples, samples late and just
  not late, late ones while the timing baseline forms, silences (stale sources), relocations and
  mocap clock resets (re-anchoring), bursts, and ``fuse`` calls with and without new data.

Outputs: every ``add_sample`` verdict; every ``fuse`` result (``seq``, ``sources_used``, ``age_s``,
and the pose's other fields once per new ``seq``) and ``last_pose_age``; ``health`` at about 3 %
of the ``fuse`` calls and at the end.
Positions and quaternion components are rounded to multiples of 2^-16 (15 µm) and times to
multiples of 2^-20 s (1 µs) before they are encoded, so that the file compresses; the fusion sees
them as any other doubles.
"""

from __future__ import annotations

import json
import math
import random
import struct
from collections.abc import Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from gcs.core.config import FusionConfig, SourceConfig
from gcs.core.fusion import FusedPose, Fusion, RejectReason
from gcs.wire import cdr, frames

OUT = Path(__file__).with_name("fusion_golden.npz")
DT = 1.0 / 120.0
FLIGHT_FRAMES = 1000
DECODER_PAYLOADS = 1500
#: The verdicts in the order their codes index (code -1: accepted).
REASONS = [r.value for r in RejectReason]
#: The set-ups as keyword arguments of SourceConfig (a list per set-up) and FusionConfig.
SETUPS: dict[str, dict[str, Any]] = {
    "one source": {"sources": [{"key": "a"}], "fusion": {}},
    # Bursts pass the rate limit: more samples within a velocity baseline than the history keeps
    # (a second source shows the velocity estimate in the fused pose, extrapolated).
    "two fast sources": {"sources": [{"key": "a"}, {"key": "b", "sigma_m": 0.002, "frame": "yup"}],
                         "fusion": {"max_rate_hz": 20000.0}},
    "two sources": {"sources": [{"key": "a", "sigma_m": 0.001},
                                {"key": "b", "sigma_m": 0.003, "frame": "ned", "offset_enu_m": [0.5, -0.2, 0.1],
                                 "yaw_offset_rad": 0.4}],
                    "fusion": {"reanchor_after": 3}},
    "three sources": {"sources": [{"key": "a", "sigma_m": 0.002, "frame": "yup"},
                                  {"key": "b", "sigma_m": 0.002, "yaw_offset_rad": -2.5},
                                  {"key": "c", "sigma_m": 0.001, "offset_enu_m": [1.0, 2.0, 0.0]}],
                      "fusion": {"reanchor_after": 2, "max_rate_hz": 300.0, "stale_after_s": 0.03}},
}


def build(setup: dict[str, Any]) -> Fusion:
    return Fusion([SourceConfig(**s) for s in setup["sources"]], FusionConfig(**setup["fusion"]))


def _grid(x: float, step: float = 2.0**-16) -> float:
    """``x`` rounded to a multiple of ``step`` (a power of two: exact); non-finite values as they are."""
    return round(x / step) * step if math.isfinite(x) else x


def _tgrid(t_s: float) -> float:
    return _grid(t_s, 2.0**-20)


# --- the decoder's inputs ------------------------------------------------------------------------


def _random_frame_id(rng: random.Random) -> str:
    if rng.random() < 0.5:
        return rng.choice(["world", "map", "", "mocap_origin", "x" * 7, "y" * 8, "é"])
    return "".join(rng.choice("abcXYZ_/0é\x00") for _ in range(rng.randrange(0, 40)))


def _random_value(rng: random.Random) -> float:
    if rng.random() < 0.85:
        return _grid(rng.uniform(-3.0, 3.0))
    return rng.choice([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e300, -1e300, 1e-310, 2.0, 1.0e4])


def _valid_payload(rng: random.Random) -> bytes:
    pos = tuple(_random_value(rng) for _ in range(3))
    quat = tuple(_random_value(rng) for _ in range(4))
    sec = rng.choice([0, 1, 7, 2**31 - 1, -(2**31), rng.randrange(-(2**31), 2**31)])
    nsec = rng.choice([0, 999_999_999, rng.randrange(0, 1_000_000_000)])
    fid = _random_frame_id(rng).encode() + b"\x00"
    end = rng.choice("<>")
    head = struct.pack(f"{end}iII", sec, nsec, len(fid)) + fid
    head += b"\x00" * (-len(head) % 8)
    encap = cdr.ENCAP_CDR_LE if end == "<" else cdr.ENCAP_CDR_BE
    return encap + head + struct.pack(f"{end}7d", *pos, *quat) + b"\x00" * rng.choice([0, 0, 0, 4, 8, 9])


def mutate(rng: random.Random, payload: bytes) -> bytes:
    buf = bytearray(payload)
    kind = rng.randrange(6)
    if kind == 0 and buf:  # flip bytes anywhere (encapsulation, stamp, length, string, doubles)
        for _ in range(rng.randrange(1, 4)):
            buf[rng.randrange(len(buf))] = rng.randrange(256)
    elif kind == 1:  # cut
        del buf[rng.randrange(len(buf) + 1):]
    elif kind == 2:  # extend with zeros or data
        buf += bytes(rng.randrange(256) if rng.random() < 0.5 else 0 for _ in range(rng.randrange(1, 20)))
    elif kind == 3:  # a frame_id length from anywhere in its range, and beyond
        struct.pack_into("<I", buf, 12, rng.choice([0, 1, 6, 255, 256, 257, 2**32 - 1, rng.randrange(300)]))
    elif kind == 4:  # nanosec at and around its bound
        struct.pack_into("<I", buf, 8, rng.choice([999_999_999, 1_000_000_000, 2**32 - 1]))
    else:
        buf = bytearray(rng.randbytes(rng.randrange(0, 120)))
    return bytes(buf)


def decoder_inputs() -> tuple[list[bytes], list[int]]:
    """(payloads, wrapper index per payload)."""
    rng = random.Random("decoder")
    payloads, wrappers = [], []
    for _ in range(DECODER_PAYLOADS):
        payload = _valid_payload(rng)
        if rng.random() < 0.6:
            payload = mutate(rng, payload)
        payloads.append(payload)
        wrappers.append(0 if rng.random() >= 0.2 else rng.choice([1, 2]))
    return payloads, wrappers


def wrap(payload: bytes, wrapper: int) -> bytes | bytearray | memoryview:
    """The payload as a transport may hand it over: 0 bytes, 1 bytearray, 2 memoryview."""
    return (bytes, bytearray, memoryview)[wrapper](payload)


# --- the fusion's inputs -------------------------------------------------------------------------


def _truth(t: float) -> tuple[np.ndarray, float]:
    """A vehicle flying circles and turning through +-pi, ENU position (m) and yaw (rad); from 4 s to
    5 s it dashes 8 m east (12 m/s at most) and turns at 13.3 rad/s, beyond the fusion's bounds on
    the velocity estimate."""
    dash = min(max(t - 4.0, 0.0), 1.0)
    return (np.array([1.5 * math.sin(0.7 * t) + 8.0 * dash * dash * (3.0 - 2.0 * dash),
                      1.5 * math.cos(0.7 * t), 1.0 + 0.3 * math.sin(2.1 * t)]),
            frames.wrap_pi(1.3 * t + 12.0 * dash))


class _Publisher:
    """One mocap source's payloads: its frame, world alignment and clock offset, then faults."""

    def __init__(self, cfg: SourceConfig, clock_offset_s: float, rng: random.Random) -> None:
        self.cfg, self.clock_offset_s, self.rng = cfg, clock_offset_s, rng
        self.bias = np.zeros(3)  # a relocation, for the re-anchoring
        self.frame_id = "world"
        self.last: bytes | None = None

    def pose(self, t: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        p, yaw = _truth(t)
        p = p + self.bias + np.array([self.rng.gauss(0.0, 0.002) for _ in range(3)])
        a = self.cfg.yaw_offset_rad
        rz_inv = np.array([[math.cos(a), math.sin(a), 0.0], [-math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        p_src_world = rz_inv @ (p - np.array(self.cfg.offset_enu_m))
        q = frames.euler_to_quat(0.02, -0.01, yaw - a)
        p_src, q_src = frames.enu_to_source(p_src_world, q, self.cfg.frame)
        return tuple(_grid(float(c)) for c in p_src), tuple(_grid(float(c)) for c in q_src)

    def payload(self, t: float, stamp_s: float) -> bytes:
        rng = self.rng
        pos, quat = self.pose(t)
        fault = rng.random()
        if fault < 0.02:
            pos = (rng.choice([math.nan, math.inf, 2e4, -1e300]), *pos[1:])
        elif fault < 0.04:
            quat = tuple(c * rng.choice([0.0, 1.01, 1.04, 1.2, 1e200]) for c in quat)
        elif fault < 0.05:
            pos = (_grid(pos[0] + rng.choice([-1.0, 1.0]) * rng.uniform(0.6, 3.0)), *pos[1:])  # an outlier
        elif fault < 0.055:
            quat = tuple(_grid(float(c)) for c in frames.euler_to_quat(0.0, 0.0, rng.uniform(-math.pi, math.pi)))
        frame_id = self.frame_id if rng.random() > 0.01 else rng.choice(["map", "", "world2"])
        data = cdr.encode_pose_stamped(stamp_s, list(pos), list(quat), frame_id)
        if rng.random() < 0.03:  # the same message, big-endian: decodes the same
            sec, nsec = cdr.stamp_from_seconds(stamp_s)
            fid = frame_id.encode() + b"\x00"
            head = struct.pack(">iII", sec, nsec, len(fid)) + fid
            data = cdr.ENCAP_CDR_BE + head + b"\x00" * (-len(head) % 8) + struct.pack(">7d", *pos, *quat)
        if rng.random() < 0.03:
            data = mutate(rng, data)
        self.last = data
        return data


def flight_events(rng: random.Random, pubs: list[_Publisher]) -> Iterator[tuple[int, float, bytes]]:
    """(source, arrival_s, payload) to add, and (-1, now_s, b"") to fuse, in a flight's order, with
    faults: duplicates, reordering, latency growth (once in the first second: settling), silence,
    relocations, clock resets and bursts of samples microseconds apart (their history outgrows its
    length within a velocity baseline)."""
    t = 0.0
    for frame in range(FLIGHT_FRAMES):
        t += DT * rng.choice([1.0, 1.0, 1.0, 0.5, 2.0, 0.97, 1.03])
        if rng.random() < 0.01:
            t += rng.uniform(0.05, 0.6)  # silence: stale sources, then a bigger jump limit
        for i, pub in enumerate(pubs):
            if rng.random() < 0.1:
                continue  # this source missed the frame
            stamp = t + pub.clock_offset_s
            event = rng.random()
            arrival = t + rng.uniform(0.0, 0.004)
            if event < 0.02 and pub.last is not None:
                yield i, _tgrid(arrival), pub.last  # duplicate
                continue
            if frame == 20:
                arrival += 0.2  # late while the source's timing baseline forms: settling, not rejected
            elif event < 0.04:
                stamp -= rng.uniform(0.01, 0.2)  # out of order
            elif event < 0.05:
                arrival += rng.uniform(0.06, 0.3)  # late, or just not (the limit is 0.1 s)
            elif event < 0.055:
                pub.bias = pub.bias + np.array([rng.uniform(-2.0, 2.0), rng.uniform(-2.0, 2.0), 0.0])
            elif event < 0.06:
                pub.clock_offset_s -= rng.uniform(1.0, 100.0)  # a mocap clock reset
                stamp = t + pub.clock_offset_s
            elif event < 0.062:
                for k in range(rng.randrange(10, 200)):  # a burst at 10 kHz of stamps 1 us apart
                    yield i, _tgrid(arrival + k * 1e-4), pub.payload(t, stamp + k * 1e-6)
                continue
            yield i, _tgrid(arrival), pub.payload(t, stamp)
        now = t + rng.choice([0.0, 0.0, 0.001, 0.004, 0.03, 0.08])
        yield -1, _tgrid(now), b""
        if rng.random() < 0.3:
            yield -1, _tgrid(now + rng.choice([0.0, 0.002])), b""  # no new data: the same seq


def stamp_ns(payload: bytes) -> int:
    """The payload's header.stamp, ns (-1 if it does not decode)."""
    try:
        sec, nsec, *_ = cdr.decode_pose_fields(payload)
    except cdr.PoseDecodeError:
        return -1
    return int(sec * 1_000_000_000 + nsec)


def flight_inputs(name: str) -> tuple[list[int], list[float], list[bytes]]:
    setup = SETUPS[name]
    rng = random.Random(f"golden/{name}")
    sources = [SourceConfig(**s) for s in setup["sources"]]
    pubs = [_Publisher(s, _tgrid(rng.uniform(-1e4, 1e4)) if i else 0.0, rng) for i, s in enumerate(sources)]
    events = list(flight_events(rng, pubs))
    if setup["fusion"].get("max_rate_hz", 0.0) > 10000.0:
        # A burst the rate limit lets through holds more samples within a velocity baseline than a
        # source's history keeps (its oldest one then stands in for the baseline's sample).
        ns = [stamp_ns(p) for s, _, p in events if s == 0]
        assert any(0 < ns[k + 129] - ns[k] < 50_000_000 for k in range(len(ns) - 129))
    return [e[0] for e in events], [e[1] for e in events], [e[2] for e in events]


# --- outputs -------------------------------------------------------------------------------------


def pose_row(p: FusedPose) -> list[float]:
    """t_s, stamp_s, pos_enu_m (3), quat_enu_xyzw (4), yaw_rad: what a ``seq`` stands for."""
    return [p.t_s, p.stamp_s, *p.pos_enu_m.tolist(), *p.quat_enu_xyzw.tolist(), p.yaw_rad]


def health_json(fusion: Fusion, now_s: float) -> str:
    """Every field of every source's health; floats as Python writes them (they read back exactly)."""
    return json.dumps([asdict(h) for h in fusion.health(now_s)], sort_keys=True)


def _text(obj: Any) -> np.ndarray:
    """JSON as UTF-8 bytes (read back with ``json.loads(array.tobytes())``)."""
    return np.frombuffer(json.dumps(obj).encode(), dtype=np.uint8)


def _blob(payloads: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
    ends = np.cumsum([len(p) for p in payloads], dtype=np.int64).astype(np.uint32)
    return ends, np.frombuffer(b"".join(payloads), dtype=np.uint8)


def record_decoder() -> dict[str, np.ndarray]:
    payloads, wrappers = decoder_inputs()
    reasons, messages, stamps, frame_ids, values = [], [], [], [], []
    for payload, w in zip(payloads, wrappers, strict=True):
        try:
            msg = cdr.decode_pose_stamped(wrap(payload, w))
        except cdr.PoseDecodeError as exc:
            reasons.append(list(cdr.DecodeReason).index(exc.reason))
            messages.append(str(exc))
            stamps.append((0, 0))
            frame_ids.append("")
            values.append([math.nan] * 7)
            continue
        reasons.append(-1)
        messages.append("")
        stamps.append((msg.stamp_sec, msg.stamp_nanosec))
        frame_ids.append(msg.frame_id)
        values.append([*msg.position, *msg.orientation_xyzw])
    # Every outcome, so that every branch of the decoder is pinned.
    assert set(reasons) == {-1, *range(len(cdr.DecodeReason))}, set(reasons)
    ends, blob = _blob(payloads)
    return {"decoder_payload_end": ends, "decoder_payloads": blob,
            "decoder_wrapper": np.array(wrappers, dtype=np.uint8),
            "decoder_reason": np.array(reasons, dtype=np.int8),
            "decoder_text": _text({"messages": messages, "frame_ids": frame_ids}),
            "decoder_stamp": np.array(stamps, dtype=np.int64),
            "decoder_values": np.array(values, dtype=np.float64)}


def record_flight(index: int, name: str) -> dict[str, np.ndarray]:
    sources, times, payloads = flight_inputs(name)
    fusion = build(SETUPS[name])
    n_src = fusion.n_sources
    hrng = random.Random(f"health/{name}")
    verdicts: list[int] = []
    poses: list[list[float]] = []  # one row per new seq
    seqs, used, ages, pose_ages, health = [], [], [], [], []
    last_seq = -1
    for src, t, payload in zip(sources, times, payloads, strict=True):
        if src >= 0:
            reason = fusion.add_sample(src, t, payload)
            verdicts.append(-1 if reason is None else REASONS.index(reason.value))
            continue
        pose = fusion.fuse(t)
        if pose is not None and pose.seq != last_seq:
            poses.append(pose_row(pose))
            last_seq = pose.seq
        seqs.append(-1 if pose is None else pose.seq)
        used.append([*(pose.sources_used if pose else ()), *[-1] * n_src][:n_src])
        pose_ages.append(math.nan if pose is None else pose.age_s)
        ages.append(fusion.last_pose_age(t))
        if hrng.random() < 0.03:
            health.append([len(seqs) - 1, health_json(fusion, t)])
    health.append([len(seqs) - 1, health_json(fusion, times[-1])])
    # The flight reached every verdict, re-anchors, the timing baseline and (several sources)
    # exclusions, so that every branch of the fusion is pinned.
    final = fusion.health(times[-1])
    assert set(verdicts) == {-1, *range(len(REASONS))}, sorted(set(verdicts))
    assert sum(h.reanchors for h in final) > 0 and sum(h.settling for h in final) > 0
    assert n_src == 1 or sum(h.excluded for h in final) > 0
    ends, blob = _blob(payloads)
    p = f"flight{index}_"
    return {p + "source": np.array(sources, dtype=np.int8), p + "time": np.array(times, dtype=np.float64),
            p + "payload_end": ends, p + "payloads": blob, p + "verdict": np.array(verdicts, dtype=np.int8),
            p + "pose": np.array(poses, dtype=np.float64), p + "seq": np.array(seqs, dtype=np.int64),
            p + "used": np.array(used, dtype=np.int8), p + "age": np.array(pose_ages, dtype=np.float64),
            p + "last_pose_age": np.array(ages, dtype=np.float64),
            p + "health": _text(health)}


def main() -> None:
    out: dict[str, np.ndarray] = {"setups": _text(SETUPS), "reasons": _text(REASONS)}
    out.update(record_decoder())
    for i, name in enumerate(SETUPS):
        out.update(record_flight(i, name))
    np.savez_compressed(OUT, **out)
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
