"""gcs.core.fusion: checks and rejections, frames and offsets, multi-source combination, robustness."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.core.config import FusionConfig, SourceConfig
from gcs.core.fusion import BASELINE_MAX_S, BASELINE_S, RATE_BURST, Fusion, RejectReason
from gcs.wire import frames
from gcs.wire.cdr import encode_pose_stamped

DT = 1.0 / 120.0
IDENT = (0.0, 0.0, 0.0, 1.0)


def payload(stamp_s: float, pos: tuple[float, ...] | np.ndarray, quat: tuple[float, ...] | np.ndarray = IDENT) -> bytes:
    return encode_pose_stamped(stamp_s, [float(c) for c in pos], [float(c) for c in quat])


def src(key: str = "k", **kw: object) -> SourceConfig:
    return SourceConfig(key=key, **kw)  # type: ignore[arg-type]


def circle(t: float) -> np.ndarray:
    return np.array([1.8 * math.sin(0.4 * t), 1.8 * math.cos(0.4 * t), 1.0])


# --- one source ---------------------------------------------------------------------


def test_single_source_is_passed_through_without_delay() -> None:
    f = Fusion([src()], FusionConfig())
    assert f.fuse(0.0) is None and f.last_pose_age(0.0) == math.inf
    q = frames.euler_to_quat(0.05, -0.02, 0.7)
    assert f.add_sample(0, 10.0, payload(5000.25, (1.0, 2.0, 0.5), q)) is None
    p = f.fuse(10.03)
    assert p is not None
    assert p.pos_enu_m.tolist() == [1.0, 2.0, 0.5]  # exactly the sample: no extrapolation
    np.testing.assert_allclose(p.quat_enu_xyzw, q, atol=1e-12)
    assert p.yaw_rad == pytest.approx(0.7)
    assert (p.t_s, p.sources_used, p.seq) == (10.0, (0,), 1)
    assert p.stamp_s == pytest.approx(5000.25)
    assert p.age_s == pytest.approx(0.03)
    again = f.fuse(10.04)  # no new sample: same pose, same seq, older
    assert again is not None and again.seq == 1 and again.age_s == pytest.approx(0.04)
    f.add_sample(0, 10.01, payload(5000.26, (1.0, 2.0, 0.6), q))
    p2 = f.fuse(10.01)
    assert p2 is not None and p2.seq == 2 and p2.age_s == 0.0 and p2.pos_enu_m[2] == 0.6
    assert f.last_pose_age(10.02) == pytest.approx(0.01)


def test_stale_source_is_not_used() -> None:
    f = Fusion([src()], FusionConfig(stale_after_s=0.05))
    f.add_sample(0, 1.0, payload(0.0, (0, 0, 1)))
    assert f.fuse(1.049) is not None
    assert f.fuse(1.051) is None
    assert f.last_pose_age(1.5) == pytest.approx(0.5)
    (h,) = f.health(1.5)
    assert not h.healthy and h.age_s == pytest.approx(0.5) and h.accepted == 1


@pytest.mark.parametrize("frame", frames.SOURCE_FRAMES)
def test_each_source_frame_comes_out_in_enu(frame: str) -> None:
    # random poses far apart: no jump limit for this test
    f = Fusion([src(frame=frame)], FusionConfig(max_jump_m=100.0, max_yaw_jump_rad=math.pi))
    rng = np.random.default_rng(3)
    for k in range(50):
        p_enu = rng.uniform(-2, 2, 3)
        q_enu = frames.euler_to_quat(*rng.uniform([-0.3, -0.3, -3], [0.3, 0.3, 3]))
        p_src, q_src = frames.enu_to_source(p_enu, q_enu, frame)
        assert f.add_sample(0, k * 0.5, payload(k * 0.5, p_src, q_src)) is None
        pose = f.fuse(k * 0.5)
        assert pose is not None
        np.testing.assert_allclose(pose.pos_enu_m, p_enu, atol=1e-9)
        assert abs(abs(float(np.dot(pose.quat_enu_xyzw, q_enu))) - 1) < 1e-9
        assert frames.wrap_pi(pose.yaw_rad - frames.yaw_from_quat(q_enu)) == pytest.approx(0, abs=1e-9)


def test_offsets_align_the_source_world() -> None:
    # A second mocap system whose world is turned 90 degrees and shifted: it reports
    # p_src = Rz(-a) (p - off); the fusion must give back p.
    a, off = math.pi / 2, np.array([1.0, -0.5, 0.1])
    f = Fusion([src(offset_enu_m=tuple(off), yaw_offset_rad=a)], FusionConfig())
    p = np.array([0.3, 0.7, 1.2])
    rz_inv = np.array([[math.cos(a), math.sin(a), 0], [-math.sin(a), math.cos(a), 0], [0, 0, 1]])
    q_src = frames.euler_to_quat(0, 0, 0.2 - a)
    f.add_sample(0, 0.0, payload(0.0, rz_inv @ (p - off), q_src))
    pose = f.fuse(0.0)
    assert pose is not None
    np.testing.assert_allclose(pose.pos_enu_m, p, atol=1e-12)
    assert pose.yaw_rad == pytest.approx(0.2)


# --- rejections ---------------------------------------------------------------------------


def settle(f: Fusion, *, until_stamp_s: float, delay_s: float, idx: int = 0,
           pos: tuple[float, ...] = (0, 0, 1)) -> int:
    """Give source ``idx`` its timing baseline: 120 Hz samples at rest over BASELINE_S + 0.1 s of
    stamps ending before ``until_stamp_s``, each arriving ``delay_s`` after its stamp. Returns how many."""
    n = int((BASELINE_S + 0.1) * 120)
    for k in range(n):
        stamp = until_stamp_s - (n - k) * DT
        assert f.add_sample(idx, stamp + delay_s, payload(stamp, pos)) is None
    return n


def test_every_rejection_reason_is_returned_and_counted() -> None:
    f = Fusion([src()], FusionConfig())
    good = payload(1.0, (0, 0, 1))
    t = 0.0
    baseline = settle(f, until_stamp_s=0.95, delay_s=0.001 - 1.0)

    def add(data: bytes, stamp_step: bool = True) -> RejectReason | None:
        nonlocal t
        t += 0.001  # arrivals keep pace with the stamps (the delay must not grow: 'late')
        return f.add_sample(0, t, data)

    assert add(good) is None
    assert add(good[:30]) is RejectReason.TRUNCATED
    assert add(good + b"\x00" * 16) is RejectReason.OVERSIZED
    assert add(b"\x00\x02\x00\x00" + good[4:]) is RejectReason.BAD_ENCAPSULATION
    assert add(good[:12] + b"\x00\x00\x00\x00" + good[16:]) is RejectReason.BAD_STRING
    assert add(encode_pose_stamped(1.01, (0.0, 0.0, 1.0), IDENT, "map")) is RejectReason.FRAME_CHANGED
    assert add(payload(1.01, (math.nan, 0, 1))) is RejectReason.NONFINITE
    assert add(payload(1.01, (0, 0, 1), (0, 0, math.inf, 1))) is RejectReason.NONFINITE
    assert add(payload(1.01, (2e4, 0, 1))) is RejectReason.NONFINITE
    assert add(payload(1.01, (0, 0, 1), (0, 0, 0, 0))) is RejectReason.BAD_QUATERNION
    assert add(payload(1.01, (0, 0, 1), (0, 0, 0, 1.2))) is RejectReason.BAD_QUATERNION
    assert add(payload(1.01, (0, 0, 1), (0, 0, 1e300, 1e300))) is RejectReason.BAD_QUATERNION
    assert add(payload(1.0, (0, 0, 1))) is RejectReason.DUPLICATE
    assert add(payload(0.99, (0, 0, 1))) is RejectReason.OUT_OF_ORDER
    assert add(payload(1.01, (1.0, 0, 1))) is RejectReason.JUMP
    t += 0.2  # arrives 0.2 s later than its stamp says, while the source's delay was 0.01 s
    assert add(payload(1.015, (0, 0, 1))) is RejectReason.LATE
    t -= 0.2
    assert add(payload(1.02, (0, 0, 1), frames.euler_to_quat(0, 0, 1.0))) is RejectReason.JUMP  # yaw jump
    # a small norm error is normalised, not rejected
    assert add(payload(1.03, (0, 0, 1), (0, 0, 0, 1.02))) is None
    pose = f.fuse(t)
    assert pose is not None and np.linalg.norm(pose.quat_enu_xyzw) == pytest.approx(1.0)
    (h,) = f.health(t)
    assert h.accepted == baseline + 2 and h.settling == 0
    assert h.rejected == {
        "truncated": 1, "oversized": 1, "bad_encapsulation": 1, "bad_string": 1, "frame_changed": 1, "nonfinite": 3,
        "bad_quaternion": 3, "duplicate": 1, "out_of_order": 1, "jump": 2, "late": 1,
    }
    assert {r.value for r in RejectReason} == set(h.rejected) | {"rate", "settling"}


def test_bursts_above_max_rate_are_dropped() -> None:
    f = Fusion([src()], FusionConfig(max_rate_hz=1200.0))
    settle(f, until_stamp_s=1.0, delay_s=4.0)
    reasons = [f.add_sample(0, 5.0, payload(1.0 + i * 1e-4, (0, 0, 1))) for i in range(3 * RATE_BURST)]
    assert reasons[:RATE_BURST] == [None] * RATE_BURST
    assert set(reasons[RATE_BURST:]) == {RejectReason.RATE}
    # the bucket refills with time: 120 Hz traffic passes
    assert all(f.add_sample(0, 5.0 + k * DT, payload(2.0 + k * DT, (0, 0, 1))) is None for k in range(1, 100))
    assert f.health(6.0)[0].rejected == {"rate": 2 * RATE_BURST}


def test_late_and_bursty_samples_before_the_timing_baseline_are_not_rejections() -> None:
    """A station starting up gets its first samples in a burst and late: discarded while the source's
    baseline forms (settling), then judged like any other; payload faults are rejections at once."""
    f = Fusion([src()], FusionConfig(max_rate_hz=1200.0))
    reasons = [f.add_sample(0, 0.5, payload(i * 1e-4, (0, 0, 1))) for i in range(3 * RATE_BURST)]
    assert reasons[:RATE_BURST] == [None] * RATE_BURST
    assert set(reasons[RATE_BURST:]) == {RejectReason.SETTLING}
    assert f.add_sample(0, 0.8, payload(0.01, (0, 0, 1))) is RejectReason.SETTLING  # 0.3 s late: the burst
    assert f.add_sample(0, 0.8, payload(0.02, (math.nan, 0, 1))) is RejectReason.NONFINITE
    (h,) = f.health(0.8)
    assert h.settling == 2 * RATE_BURST + 1 and h.rejected == {"nonfinite": 1}
    # 120 Hz from then on: after BASELINE_S of accepted samples the baseline has formed ...
    k = 0
    while 0.8 + k * DT < 0.5 + BASELINE_S + DT:
        k += 1
        assert f.add_sample(0, 0.8 + k * DT, payload(0.3 + k * DT, (0, 0, 1))) is None
    # ... and a late sample is a rejection
    assert f.add_sample(0, 2.0, payload(0.3 + (k + 1) * DT, (0, 0, 1))) is RejectReason.LATE
    assert f.health(2.0)[0].rejected == {"nonfinite": 1, "late": 1} and f.health(2.0)[0].settling == 2 * RATE_BURST + 1


def test_a_source_late_from_its_first_sample_on_is_rejected_after_the_longest_settling() -> None:
    f = Fusion([src()], FusionConfig())
    assert f.add_sample(0, 0.0, payload(0.0, (0, 0, 1))) is None
    # every later sample 0.5 s later than the first one's delay: never a baseline of accepted samples
    assert f.add_sample(0, 1.0, payload(0.5, (0, 0, 1))) is RejectReason.SETTLING
    assert f.add_sample(0, BASELINE_MAX_S + 0.01, payload(BASELINE_MAX_S - 0.49, (0, 0, 1))) is RejectReason.LATE
    (h,) = f.health(BASELINE_MAX_S)
    assert h.settling == 1 and h.rejected == {"late": 1}


def test_jump_limit_grows_with_the_gap() -> None:
    f = Fusion([src()], FusionConfig(max_jump_m=0.5))
    f.add_sample(0, 0.0, payload(0.0, (0, 0, 1)))
    assert f.add_sample(0, 0.008, payload(0.008, (0.6, 0, 1))) is RejectReason.JUMP
    # 0.6 m after a 0.2 s gap is within 0.5 m per 100 ms
    assert f.add_sample(0, 0.2, payload(0.2, (0.6, 0, 1))) is None


def test_moving_vehicle_is_not_a_jump() -> None:
    # Accelerating at 8 m/s^2 to 8 m/s (6.7 cm per frame at the end): the limit of 2 cm
    # holds because the check is against the prediction from the estimated velocity.
    f = Fusion([src()], FusionConfig(max_jump_m=0.02))
    for k in range(120):
        t = k * DT
        assert f.add_sample(0, t, payload(t, (4.0 * t * t - 2, 0, 1))) is None, k


def test_single_outlier_is_rejected_and_does_not_reanchor() -> None:
    f = Fusion([src()], FusionConfig(reanchor_after=3))
    for k in range(100):
        spike = k % 2 == 1 and k > 10
        pos = (2.0 if spike else 0.0, 0.0, 1.0)
        r = f.add_sample(0, k * DT, payload(k * DT, pos))
        assert r is (RejectReason.JUMP if spike else None)
        pose = f.fuse(k * DT)
        assert pose is not None and pose.pos_enu_m[0] == 0.0
    assert f.health(1.0)[0].reanchors == 0


def test_relocation_reanchors_after_consistent_jumps() -> None:
    f = Fusion([src()], FusionConfig(reanchor_after=5))
    for k in range(10):
        f.add_sample(0, k * DT, payload(k * DT, (0, 0, 1)))
    results = [f.add_sample(0, k * DT, payload(k * DT, (1.5, 0, 1))) for k in range(10, 20)]
    assert results[:4] == [RejectReason.JUMP] * 4
    assert results[4:] == [None] * 6
    pose = f.fuse(19 * DT)
    assert pose is not None and pose.pos_enu_m[0] == 1.5
    h = f.health(19 * DT)[0]
    assert h.reanchors == 1 and h.rejected == {"jump": 4}


def test_mocap_clock_reset_recovers() -> None:
    f = Fusion([src()], FusionConfig(reanchor_after=5))
    for k in range(10):
        f.add_sample(0, k * DT, payload(1000.0 + k * DT, (0, 0, 1)))
    # the mocap system restarts: its stamps begin again near zero
    results = [f.add_sample(0, k * DT, payload(k * DT, (0, 0, 1))) for k in range(10, 20)]
    assert results[:4] == [RejectReason.OUT_OF_ORDER] * 4 and results[4:] == [None] * 6
    assert f.health(20 * DT)[0].reanchors == 1


def test_large_clock_offset_works() -> None:
    cfg = FusionConfig()
    f = Fusion([src("a"), src("b", sigma_m=0.002)], cfg)
    for k in range(240):
        t = 50.0 + k * DT
        p = circle(t)
        assert f.add_sample(0, t, payload(t + 1e6, p)) is None
        assert f.add_sample(1, t, payload(t - 5e5, p)) is None
        pose = f.fuse(t)
        assert pose is not None and pose.sources_used == (0, 1)
        np.testing.assert_allclose(pose.pos_enu_m, p, atol=1e-9)
        assert pose.stamp_s == pytest.approx(t + 1e6)  # the most trusted source's stamp


# --- several sources -------------------------------------------------------------------------


def rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e**2)))


def noisy_run(sigmas: tuple[float, ...], seed: int, n: int = 600, bias: tuple[float, ...] | None = None,
              use_sigma: tuple[float, ...] | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    trust = use_sigma or sigmas
    f = Fusion([src(f"s{i}", sigma_m=s) for i, s in enumerate(trust)], FusionConfig())
    fused_err: list[float] = []
    src_err: list[list[float]] = [[] for _ in sigmas]
    for k in range(n):
        t = k * DT
        truth = circle(t)
        for i, s in enumerate(sigmas):
            meas = truth + rng.normal(0, s, 3) + (np.array([bias[i], 0, 0]) if bias else 0.0)
            assert f.add_sample(i, t, payload(t, meas)) is None
            src_err[i].append(float(np.linalg.norm(meas - truth)))
        pose = f.fuse(t)
        assert pose is not None
        fused_err.append(float(np.linalg.norm(pose.pos_enu_m - truth)))
    return np.array(fused_err), [np.array(e) for e in src_err]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_two_noisy_sources_fuse_no_worse_than_the_better(seed: int) -> None:
    fused, (a, b) = noisy_run((0.002, 0.004), seed)
    assert rms(fused) < rms(a) < rms(b)
    # inverse-variance weighting: variance 1 / (1/s1^2 + 1/s2^2) -> sigma 0.00179 per axis
    assert rms(fused) == pytest.approx(math.sqrt(3) * 0.002 * 0.894, rel=0.1)


def test_biased_low_trust_source_is_bounded_by_its_weight() -> None:
    fused, (a, _) = noisy_run((0.001, 0.01), 4, bias=(0.0, 0.3))
    # weight ratio 100:1, so the 0.3 m bias moves the fused pose by 0.3/101 = 3 mm
    assert float(np.mean(fused)) < 0.005
    assert float(np.mean(fused)) < float(np.mean(a)) + 0.0035


def test_grossly_biased_source_is_excluded() -> None:
    fused, (a, _) = noisy_run((0.001, 0.001), 5, bias=(0.0, 1.0), use_sigma=(0.001, 0.002))
    assert float(np.max(fused)) == pytest.approx(float(np.max(a)), rel=1e-9)
    f = Fusion([src("a"), src("b", sigma_m=0.002)], FusionConfig())
    f.add_sample(0, 0.0, payload(0.0, (0, 0, 1)))
    f.add_sample(1, 0.0, payload(0.0, (1, 0, 1)))
    pose = f.fuse(0.0)
    assert pose is not None and pose.sources_used == (0,)
    assert f.health(0.0)[1].excluded == 1


def test_one_source_dropping_out_does_not_disturb() -> None:
    f = Fusion([src("a", sigma_m=0.002), src("b", sigma_m=0.002)], FusionConfig(stale_after_s=0.05))
    rng = np.random.default_rng(9)
    prev = None
    for k in range(600):
        t = k * DT
        truth = circle(t)
        f.add_sample(0, t, payload(t, truth + rng.normal(0, 0.002, 3)))
        if k < 300:
            f.add_sample(1, t, payload(t, truth + rng.normal(0, 0.002, 3)))
        pose = f.fuse(t)
        assert pose is not None
        assert np.linalg.norm(pose.pos_enu_m - truth) < 0.012
        if prev is not None:  # no step bigger than motion plus noise
            assert np.linalg.norm(pose.pos_enu_m - prev) < 0.6 * DT + 0.015
        prev = pose.pos_enu_m
        if k > 300 + 6:
            assert pose.sources_used == (0,)
    h = f.health(600 * DT)
    assert h[0].healthy and not h[1].healthy


def test_sources_are_aligned_in_time_by_extrapolation() -> None:
    # Constant velocity; source b's last sample is 4 ms older than a's. Fused at a's
    # arrival, b is extrapolated with its own velocity so both agree with the truth.
    v = np.array([1.0, -0.5, 0.2])
    f = Fusion([src("a"), src("b")], FusionConfig())
    for k in range(10):
        t = k * DT
        f.add_sample(0, t, payload(t, v * t))
        f.add_sample(1, t - 0.004, payload(t - 0.004, v * (t - 0.004)))
    now = 9 * DT
    pose = f.fuse(now)
    assert pose is not None and pose.sources_used == (0, 1)
    np.testing.assert_allclose(pose.pos_enu_m, v * now, atol=1e-9)
    assert pose.t_s == now


def test_quaternion_mean_is_sign_aligned_and_weighted() -> None:
    f = Fusion([src("a"), src("b")], FusionConfig())
    q = frames.euler_to_quat(0.1, 0.0, 2.0)
    f.add_sample(0, 0.0, payload(0.0, (0, 0, 1), q))
    f.add_sample(1, 0.0, payload(0.0, (0, 0, 1), -q))  # the same rotation
    pose = f.fuse(0.0)
    assert pose is not None and pose.sources_used == (0, 1)
    np.testing.assert_allclose(pose.quat_enu_xyzw, q, atol=1e-12)
    f2 = Fusion([src("a", sigma_m=0.001), src("b", sigma_m=0.001)], FusionConfig(max_yaw_jump_rad=3.0))
    f2.add_sample(0, 0.0, payload(0.0, (0, 0, 1), frames.euler_to_quat(0, 0, 0.0)))
    f2.add_sample(1, 0.0, payload(0.0, (0, 0, 1), frames.euler_to_quat(0, 0, 0.2)))
    pose = f2.fuse(0.0)
    assert pose is not None and pose.yaw_rad == pytest.approx(0.1)


def test_yaw_is_unwrapped_across_pi() -> None:
    f = Fusion([src()], FusionConfig())
    yaws = []
    for k in range(600):
        t = k * DT
        true_yaw = 2.5 + 1.0 * t  # passes pi, 2 pi, ...
        f.add_sample(0, t, payload(t, (0, 0, 1), frames.euler_to_quat(0, 0, true_yaw)))
        pose = f.fuse(t)
        assert pose is not None
        yaws.append(pose.yaw_rad)
    np.testing.assert_allclose(yaws, 2.5 + np.arange(600) * DT, atol=1e-9)


def test_health_reports_rate_and_names() -> None:
    f = Fusion([src("a/pose", name="opti"), src("b/pose")], FusionConfig())
    for k in range(240):
        f.add_sample(0, k * DT, payload(k * DT, (0, 0, 1)))
    h0, h1 = f.health(239 * DT)
    assert (h0.name, h0.key, h1.name, h1.key) == ("opti", "a/pose", "b/pose", "b/pose")
    assert h0.rate_hz == pytest.approx(120.0, rel=1e-6) and h0.healthy and h0.accepted == 240
    assert h1.rate_hz == 0.0 and h1.age_s == math.inf and not h1.healthy and h1.rejected == {}
    # the rate falls once samples stop
    assert f.health(239 * DT + 1.0)[0].rate_hz == pytest.approx(1.0)


def test_no_sources_is_an_error() -> None:
    with pytest.raises(ValueError, match="at least one source"):
        Fusion([], FusionConfig())


# --- property-based -------------------------------------------------------------------------


@settings(max_examples=400, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 1), st.floats(-1e3, 1e3), st.binary(max_size=120)), max_size=30))
def test_random_bytes_never_crash(samples: list[tuple[int, float, bytes]]) -> None:
    f = Fusion([src("a"), src("b", frame="ned")], FusionConfig())
    for idx, arrival, data in samples:
        r = f.add_sample(idx, arrival, data)
        assert r is None or isinstance(r, RejectReason)
        f.fuse(arrival)


finite_or_not = st.floats(allow_nan=True, allow_infinity=True)
coord = st.one_of(st.floats(-5, 5), finite_or_not, st.sampled_from([1e4, -1e4, 9999.0, 1e300]))


@settings(max_examples=300, deadline=None)
@given(st.lists(
    st.tuples(st.integers(0, 2), st.floats(0, 2), st.floats(-1e9, 1e9, allow_nan=False),
              st.tuples(coord, coord, coord), st.tuples(*[st.one_of(st.floats(-1, 1), finite_or_not)] * 4)),
    min_size=1, max_size=40))
def test_random_sample_sequences_never_produce_nan(
    samples: list[tuple[int, float, float, tuple[float, float, float], tuple[float, float, float, float]]],
) -> None:
    f = Fusion([src("a"), src("b", frame="yup", sigma_m=1e-6, yaw_offset_rad=1.0),
                src("c", frame="ned", sigma_m=3.0, offset_enu_m=(9000.0, 0, 0))], FusionConfig(reanchor_after=2))
    arrival = 0.0
    for idx, step, stamp, pos, quat in sorted(samples, key=lambda s: s[1]):
        arrival += step * 0.01
        try:
            data = encode_pose_stamped(stamp, pos, quat)
        except ValueError:
            continue
        f.add_sample(idx, arrival, data)
        pose = f.fuse(arrival)
        if pose is not None:
            assert np.all(np.isfinite(pose.pos_enu_m)) and np.all(np.isfinite(pose.quat_enu_xyzw))
            assert math.isfinite(pose.yaw_rad) and math.isfinite(pose.age_s)
            assert np.linalg.norm(pose.quat_enu_xyzw) == pytest.approx(1.0)
        for h in f.health(arrival):
            assert not math.isnan(h.rate_hz) and not math.isnan(h.age_s)
