"""The per-pose path (gcs.wire.cdr.decode_pose_stamped and its fields, gcs.core.fusion.Fusion) on recorded inputs:
its rejections, exceptions and fused poses equal the recorded ones bit for bit.

``tests/data/fusion_golden.npz`` holds payload sequences (good poses of one to three sources in
three frames, every rejection, re-anchoring, stale and late samples, bursts; and malformed
payloads of every decoder verdict) and what the decoder and the fusion made of them, written by
``tests/data/make_fusion_golden.py`` (its docstring lists what the sequences hold).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs.core.config import FusionConfig, SourceConfig
from gcs.core.fusion import FusedPose, Fusion, RejectReason
from gcs.wire import cdr

GOLDEN = np.load(Path(__file__).parent / "data" / "fusion_golden.npz")
DT = 1.0 / 120.0


def _json(name: str) -> Any:
    return json.loads(GOLDEN[name].tobytes())


SETUPS: dict[str, dict[str, Any]] = _json("setups")
REASONS: list[str] = _json("reasons")


def _payloads(prefix: str) -> list[bytes]:
    blob, ends = GOLDEN[f"{prefix}payloads"].tobytes(), GOLDEN[f"{prefix}payload_end"].tolist()
    return [blob[a:b] for a, b in zip([0, *ends[:-1]], ends, strict=True)]


def _bits(values: Any) -> bytes:
    """Bit patterns, so that NaN == NaN and -0.0 != 0.0 in comparisons."""
    return np.asarray(values, dtype=np.float64).tobytes()


def test_the_recording_covers_every_outcome() -> None:
    """Every decoder verdict and every fusion verdict is in the recording, so that the replays below
    pin each branch."""
    assert set(GOLDEN["decoder_reason"].tolist()) == {-1, *range(len(cdr.DecodeReason))}
    assert REASONS == [r.value for r in RejectReason]
    for i in range(len(SETUPS)):
        assert set(GOLDEN[f"flight{i}_verdict"].tolist()) == {-1, *range(len(REASONS))}, i
        final = _json(f"flight{i}_health")[-1][1]
        assert sum(h["reanchors"] for h in json.loads(final)) > 0
        assert len(json.loads(final)) == 1 or sum(h["excluded"] for h in json.loads(final)) > 0


def test_decoder_gives_the_recorded_outcomes() -> None:
    text = _json("decoder_text")
    wrappers = (bytes, bytearray, memoryview)
    reasons = list(cdr.DecodeReason)
    for k, payload in enumerate(_payloads("decoder_")):
        wrapped = wrappers[int(GOLDEN["decoder_wrapper"][k])](payload)
        want = int(GOLDEN["decoder_reason"][k])
        try:
            msg = cdr.decode_pose_stamped(wrapped)
        except cdr.PoseDecodeError as exc:
            assert want >= 0 and exc.reason is reasons[want], (k, payload.hex(), exc)
            assert str(exc) == text["messages"][k], k
            continue
        assert want == -1, (k, payload.hex())
        assert (msg.stamp_sec, msg.stamp_nanosec) == tuple(GOLDEN["decoder_stamp"][k].tolist()), k
        assert msg.frame_id == text["frame_ids"][k], k
        assert _bits([*msg.position, *msg.orientation_xyzw]) == _bits(GOLDEN["decoder_values"][k]), k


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


def _fusion(setup: dict[str, Any]) -> Fusion:
    return Fusion([SourceConfig(**s) for s in setup["sources"]], FusionConfig(**setup["fusion"]))


def _pose_row(p: FusedPose) -> list[float]:
    return [p.t_s, p.stamp_s, *p.pos_enu_m.tolist(), *p.quat_enu_xyzw.tolist(), p.yaw_rad]


@pytest.mark.parametrize("index", range(len(SETUPS)), ids=list(SETUPS))
def test_fusion_gives_the_recorded_outputs_bit_for_bit(index: int) -> None:
    """Each verdict of add_sample, each fuse (seq, sources used, age, and the pose of each new seq),
    last_pose_age after each fuse, and health where it was recorded."""
    p = f"flight{index}_"
    fusion = _fusion(list(SETUPS.values())[index])
    verdicts, poses, seqs = GOLDEN[p + "verdict"], GOLDEN[p + "pose"], GOLDEN[p + "seq"]
    used, ages, last_ages = GOLDEN[p + "used"], GOLDEN[p + "age"], GOLDEN[p + "last_pose_age"]
    health = dict((k, h) for k, h in _json(p + "health"))
    n_add = n_fuse = n_pose = 0
    last_seq = -1
    sources, times = GOLDEN[p + "source"].tolist(), GOLDEN[p + "time"].tolist()
    for src, t, payload in zip(sources, times, _payloads(p), strict=True):
        if src >= 0:
            reason = fusion.add_sample(src, t, payload)
            want = int(verdicts[n_add])
            assert (-1 if reason is None else REASONS.index(reason.value)) == want, (n_add, t, payload.hex())
            assert reason is None or type(reason) is RejectReason
            n_add += 1
            continue
        pose, k = fusion.fuse(t), n_fuse
        n_fuse += 1
        if pose is None:
            assert seqs[k] == -1, (k, t)
        else:
            assert pose.seq == seqs[k], (k, t)
            if pose.seq != last_seq:
                assert _bits(_pose_row(pose)) == _bits(poses[n_pose]), (k, t, _pose_row(pose), poses[n_pose])
                n_pose += 1
            assert pose.sources_used == tuple(int(i) for i in used[k] if i >= 0), k
            assert _bits(pose.age_s) == _bits(ages[k]), k
            assert pose.pos_enu_m.shape == (3,) and pose.quat_enu_xyzw.shape == (4,)
            assert pose.pos_enu_m.dtype == pose.quat_enu_xyzw.dtype == np.float64
            last_seq = pose.seq
        assert _bits(fusion.last_pose_age(t)) == _bits(last_ages[k]), k
        if k in health:
            got = json.dumps([asdict(h) for h in fusion.health(t)], sort_keys=True)
            assert got == health[k], k
    assert (n_add, n_fuse, n_pose) == (len(verdicts), len(seqs), len(poses))


def test_payloads_that_are_not_bytes_are_decoded_from_their_bytes() -> None:
    """Transports hand over bytearray or memoryview; anything bytes() takes is decoded from its bytes
    (5 is five zero bytes: truncated), anything it refuses raises (a caller bug, not a payload)."""
    fusion = Fusion([SourceConfig(key="a")], FusionConfig())
    good = [cdr.encode_pose_stamped(k * DT, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0)) for k in range(1, 4)]
    odd: list[object] = [good[0], bytearray(good[1]), memoryview(good[2]), 5, list(good[2]), b"", bytearray(3)]
    verdicts = [fusion.add_sample(0, k * DT, payload) for k, payload in enumerate(odd)]  # type: ignore[arg-type]
    R = RejectReason
    assert verdicts == [None, None, None, R.TRUNCATED, R.DUPLICATE, R.TRUNCATED, R.TRUNCATED]
    for bad in (None, "text", 1.5):
        with pytest.raises(TypeError):
            fusion.add_sample(0, 1.0, bad)  # type: ignore[arg-type]
    (health,) = fusion.health(1.0)
    assert health.accepted == 3 and health.rejected == {"truncated": 3, "duplicate": 1}
