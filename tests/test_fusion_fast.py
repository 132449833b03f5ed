"""The fast per-pose path (gcs.cdr.decode_pose_fields, gcs.fusion.Fusion) against the implementation
it replaced (tests/test_fusion_fast_reference.py, a verbatim copy): long random sequences of good and
malformed payloads must give exactly the same rejections, exceptions and fused poses."""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from gcs import cdr, frames
from gcs.config import FusionConfig, SourceConfig
from gcs.fusion import Fusion, RejectReason
from tests import test_fusion_fast_reference as reference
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


def test_whole_layout_unpacks_every_frame_id_length() -> None:
    for n in range(1, cdr.MAX_FRAME_ID_BYTES + 1):
        payload = cdr.encode_pose_stamped(3.5, (1.0, 2.0, 3.0), (0.0, 0.0, 0.6, 0.8), frame_id="f" * (n - 1))
        whole = cdr.whole_le_layout(n)
        assert whole.size == len(payload)
        encap, sec, nsec, slen, *fields = whole.unpack(payload)
        assert (encap, slen) == (cdr.ENCAP_CDR_LE, n)
        assert (sec, nsec, *fields) == cdr.decode_pose_fields(payload)
    for bad in (0, cdr.MAX_FRAME_ID_BYTES + 1):
        with pytest.raises(ValueError, match="out of range"):
            cdr.whole_le_layout(bad)


# --- the fusion --------------------------------------------------------------------------------

DT = 1.0 / 120.0


def _truth(t: float) -> tuple[np.ndarray, float]:
    """A vehicle flying circles and turning through +-pi: ENU position (m) and yaw (rad)."""
    return (np.array([1.5 * math.sin(0.7 * t), 1.5 * math.cos(0.7 * t), 1.0 + 0.3 * math.sin(2.1 * t)]),
            frames.wrap_pi(1.3 * t))


class _Publisher:
    """One mocap source's payloads: its frame, world alignment and clock offset, then faults."""

    def __init__(self, cfg: SourceConfig, clock_offset_s: float, rng: random.Random) -> None:
        self.cfg, self.clock_offset_s, self.rng = cfg, clock_offset_s, rng
        self.bias = np.zeros(3)  # a relocation, for the re-anchoring
        self.frame_id = "world"
        self.last: bytes | None = None
        self.last_stamp_s = 0.0

    def pose(self, t: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        p, yaw = _truth(t)
        p = p + self.bias + np.array([self.rng.gauss(0.0, 0.002) for _ in range(3)])
        a = self.cfg.yaw_offset_rad
        rz_inv = np.array([[math.cos(a), math.sin(a), 0.0], [-math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        p_src_world = rz_inv @ (p - np.array(self.cfg.offset_enu_m))
        q = frames.euler_to_quat(0.02, -0.01, yaw - a)
        p_src, q_src = frames.enu_to_source(p_src_world, q, self.cfg.frame)
        return tuple(float(c) for c in p_src), tuple(float(c) for c in q_src)

    def payload(self, t: float, stamp_s: float) -> bytes:
        rng = self.rng
        pos, quat = self.pose(t)
        fault = rng.random()
        if fault < 0.02:
            pos = (rng.choice([math.nan, math.inf, 2e4, -1e300]), *pos[1:])
        elif fault < 0.04:
            quat = tuple(c * rng.choice([0.0, 1.01, 1.04, 1.2, 1e200]) for c in quat)
        elif fault < 0.05:
            pos = (pos[0] + rng.choice([-1.0, 1.0]) * rng.uniform(0.6, 3.0), *pos[1:])  # an outlier
        elif fault < 0.055:
            quat = tuple(float(c) for c in frames.euler_to_quat(0.0, 0.0, rng.uniform(-math.pi, math.pi)))
        frame_id = self.frame_id if rng.random() > 0.01 else rng.choice(["map", "", "world2"])
        self.last_stamp_s = stamp_s
        data = cdr.encode_pose_stamped(stamp_s, list(pos), list(quat), frame_id)
        if rng.random() < 0.03:  # the same message, big-endian: decodes the same
            sec, nsec = cdr.stamp_from_seconds(stamp_s)
            fid = frame_id.encode() + b"\x00"
            head = struct.pack(">iII", sec, nsec, len(fid)) + fid
            data = cdr.ENCAP_CDR_BE + head + b"\x00" * (-len(head) % 8) + struct.pack(">7d", *pos, *quat)
        if rng.random() < 0.03:
            data = _mutate(rng, data)
        self.last = data
        return data


def _events(rng: random.Random, pubs: list[_Publisher], steps: int) -> Iterator[tuple[str, int, float, bytes]]:
    """("add", source, arrival_s, payload) and ("fuse", -1, now_s, b"") in a flight's order, with
    faults: duplicates, reordering, latency growth, silence, floods, relocations, clock resets and
    bursts of samples microseconds apart (their history outgrows its length within a baseline)."""
    t = 0.0
    for _ in range(steps):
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
                yield "add", i, arrival, pub.last  # duplicate
                continue
            if event < 0.04:
                stamp -= rng.uniform(0.01, 0.2)  # out of order
            elif event < 0.05:
                arrival += rng.uniform(0.11, 0.3)  # late
            elif event < 0.055:
                pub.bias = pub.bias + np.array([rng.uniform(-2.0, 2.0), rng.uniform(-2.0, 2.0), 0.0])
            elif event < 0.06:
                pub.clock_offset_s -= rng.uniform(1.0, 100.0)  # a mocap clock reset
                stamp = t + pub.clock_offset_s
            elif event < 0.065:
                for k in range(rng.randrange(10, 300)):  # a flood at 10 kHz of stamps 1 us apart
                    yield "add", i, arrival + k * 1e-4, pub.payload(t, stamp + k * 1e-6)
                continue
            yield "add", i, arrival, pub.payload(t, stamp)
        now = t + rng.choice([0.0, 0.0, 0.001, 0.004, 0.03, 0.08])
        yield "fuse", -1, now, b""
        if rng.random() < 0.3:
            yield "fuse", -1, now + rng.choice([0.0, 0.002]), b""  # no new data: the same seq


def _pose_tuple(p: Any) -> tuple[Any, ...] | None:
    if p is None:
        return None
    return (p.t_s, p.stamp_s, *p.pos_enu_m.tolist(), *p.quat_enu_xyzw.tolist(), p.yaw_rad, p.age_s,
            p.sources_used, p.seq, p.pos_enu_m.shape, p.quat_enu_xyzw.shape, p.pos_enu_m.dtype)


def _health_tuple(hs: list[Any]) -> list[tuple[Any, ...]]:
    """Health as the reference reports it: the samples the fast fusion discards while a source's
    timing baseline forms (``settling``; the reference, older, calls them 'late' or 'rate') are
    compared in one sum with those two rejections."""
    out = []
    for h in hs:
        rejected = {k: v for k, v in h.rejected.items() if k not in ("late", "rate")}
        timing = h.rejected.get("late", 0) + h.rejected.get("rate", 0) + getattr(h, "settling", 0)
        out.append((h.name, h.key, h.rate_hz, h.age_s, h.accepted, rejected, timing, h.healthy, h.reanchors,
                    h.excluded))
    return out


def _same_verdict(got: RejectReason | None, want: Any) -> bool:
    """The fast fusion's verdict is the reference's, or 'settling' where the reference said 'late' or
    'rate' (gcs.fusion's timing baseline, which the reference predates)."""
    if got is RejectReason.SETTLING:
        return want is not None and want.value in ("late", "rate")
    return (got and got.value) == (want and want.value)


def _close(a: tuple[Any, ...] | None, b: tuple[Any, ...] | None) -> bool:
    """Equal, floats to 1e-12 (today they agree bit for bit; the bound leaves room for a reordered sum)."""
    if a is None or b is None:
        return a is b
    return len(a) == len(b) and all(
        math.isclose(x, y, rel_tol=0.0, abs_tol=1e-12) if isinstance(x, float) else x == y
        for x, y in zip(a, b, strict=True))


SETUPS = {
    "one source": ([SourceConfig(key="a")], FusionConfig()),
    # Floods pass the rate limit: more samples within a velocity baseline than the history keeps.
    "one fast source": ([SourceConfig(key="a")], FusionConfig(max_rate_hz=20000.0)),
    "two sources": ([SourceConfig(key="a", sigma_m=0.001),
                     SourceConfig(key="b", sigma_m=0.003, frame="ned", offset_enu_m=(0.5, -0.2, 0.1),
                                  yaw_offset_rad=0.4)], FusionConfig(reanchor_after=3)),
    "three sources": ([SourceConfig(key="a", sigma_m=0.002, frame="yup"),
                       SourceConfig(key="b", sigma_m=0.002, yaw_offset_rad=-2.5),
                       SourceConfig(key="c", sigma_m=0.001, offset_enu_m=(1.0, 2.0, 0.0))],
                      FusionConfig(reanchor_after=2, max_rate_hz=300.0, stale_after_s=0.03)),
}


@pytest.mark.parametrize("setup", sorted(SETUPS))
@pytest.mark.parametrize("seed", range(2))
def test_fusion_matches_the_reference_on_random_flights(setup: str, seed: int) -> None:
    sources, fcfg = SETUPS[setup]
    rng = random.Random(f"{setup}/{seed}")
    fast, ref = Fusion(sources, fcfg), reference.Fusion(sources, fcfg)
    pubs = [_Publisher(s, rng.uniform(-1e4, 1e4) if i else 0.0, rng) for i, s in enumerate(sources)]
    reasons: set[str | None] = set()
    poses = 0
    for kind, idx, t, data in _events(rng, pubs, 3000):
        if kind == "add":
            got, want = fast.add_sample(idx, t, data), ref.add_sample(idx, t, data)
            assert _same_verdict(got, want), (idx, t, data.hex(), got, want)
            assert got is None or isinstance(got, RejectReason)
            reasons.add(got and got.value)
        else:
            got_pose, want_pose = _pose_tuple(fast.fuse(t)), _pose_tuple(ref.fuse(t))
            assert _close(got_pose, want_pose), (t, got_pose, want_pose)
            poses += want_pose is not None
            assert fast.last_pose_age(t) == ref.last_pose_age(t)
            if rng.random() < 0.05:
                assert _health_tuple(fast.health(t)) == _health_tuple(ref.health(t))
    assert _health_tuple(fast.health(t)) == _health_tuple(ref.health(t))
    # The flights reached every rejection, re-anchors and (with several sources) exclusions, so the
    # comparison covered each branch.
    assert reasons - {"settling"} == {None, *(r.value for r in RejectReason if r is not RejectReason.SETTLING)}
    health = ref.health(t)
    assert poses > 1000
    assert sum(h.reanchors for h in health) > 0
    assert len(sources) == 1 or sum(h.excluded for h in health) > 0


def test_payloads_that_are_not_bytes_are_handled_as_before() -> None:
    """Transports hand over bytearray or memoryview; anything bytes() takes is decoded from its bytes,
    anything it refuses raises as it did (a caller bug, not a payload)."""
    fast, ref = Fusion([SourceConfig(key="a")], FusionConfig()), reference.Fusion([SourceConfig(key="a")], FusionConfig())
    good = [cdr.encode_pose_stamped(k * DT, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0)) for k in range(1, 4)]
    odd: list[object] = [good[0], bytearray(good[1]), memoryview(good[2]), 5, list(good[2]), b"", bytearray(3)]
    for k, payload in enumerate(odd):
        got, want = fast.add_sample(0, k * DT, payload), ref.add_sample(0, k * DT, payload)  # type: ignore[arg-type]
        assert (got and got.value) == (want and want.value)
    for bad in (None, "text", 1.5):
        with pytest.raises(TypeError):
            ref.add_sample(0, 1.0, bad)  # type: ignore[arg-type]
        with pytest.raises(TypeError):
            fast.add_sample(0, 1.0, bad)  # type: ignore[arg-type]
    assert _health_tuple(fast.health(1.0)) == _health_tuple(ref.health(1.0))
