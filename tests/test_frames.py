"""gcs.wire.frames: every conversion round-trips and follows INTERFACES.md's conventions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.wire import frames

RNG = np.random.default_rng(7)


def random_quats(n: int) -> np.ndarray:
    q = RNG.normal(size=(n, 4))
    out: np.ndarray = q / np.linalg.norm(q, axis=1, keepdims=True)
    return out


def same_rotation(q1: np.ndarray, q2: np.ndarray, tol: float = 1e-9) -> bool:
    return abs(abs(float(np.dot(q1, q2))) - 1.0) < tol


# --- angles -------------------------------------------------------------------------

@pytest.mark.parametrize(
    ("a", "w"),
    [(0.0, 0.0), (math.pi, math.pi), (-math.pi, math.pi), (3 * math.pi, math.pi), (2 * math.pi, 0.0),
     (1.5 * math.pi, -0.5 * math.pi), (-1.5 * math.pi, 0.5 * math.pi), (100.0, 100.0 - 32 * math.pi)],
)
def test_wrap_pi(a: float, w: float) -> None:
    assert frames.wrap_pi(a) == pytest.approx(w, abs=1e-12)


def test_wrap_pi_range() -> None:
    for a in RNG.uniform(-50, 50, 1000):
        w = frames.wrap_pi(float(a))
        assert -math.pi < w <= math.pi
        assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
        assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)


# --- ENU <-> NED ----------------------------------------------------------------------

def test_enu_ned_axes() -> None:
    # x east -> e, y north -> n, z up -> -d: (n, e, d) = (y, x, -z)
    assert frames.enu_to_ned([1.0, 2.0, 3.0]).tolist() == [2.0, 1.0, -3.0]
    assert frames.ned_to_enu([2.0, 1.0, -3.0]).tolist() == [1.0, 2.0, 3.0]


def test_enu_ned_round_trip() -> None:
    for v in RNG.normal(size=(100, 3)):
        np.testing.assert_array_equal(frames.ned_to_enu(frames.enu_to_ned(v)), v)
        np.testing.assert_array_equal(frames.enu_to_ned(frames.ned_to_enu(v)), v)


@pytest.mark.parametrize(
    ("yaw_enu", "yaw_ned"),
    [
        (0.0, math.pi / 2),  # facing east
        (math.pi / 2, 0.0),  # facing north
        (math.pi, -math.pi / 2),  # facing west
        (-math.pi / 2, math.pi),  # facing south
    ],
)
def test_yaw_conventions(yaw_enu: float, yaw_ned: float) -> None:
    assert frames.yaw_enu_to_ned(yaw_enu) == pytest.approx(yaw_ned, abs=1e-12)
    assert frames.wrap_pi(frames.yaw_ned_to_enu(yaw_ned) - yaw_enu) == pytest.approx(0.0, abs=1e-12)


def test_yaw_round_trip_and_rate_sign() -> None:
    for y in RNG.uniform(-math.pi, math.pi, 200):
        back = frames.yaw_ned_to_enu(frames.yaw_enu_to_ned(float(y)))
        assert frames.wrap_pi(back - y) == pytest.approx(0.0, abs=1e-12)
    # counter-clockwise seen from above is positive in ENU (about +z up), negative in NED (about +z down)
    assert frames.yaw_rate_enu_to_ned(0.3) == -0.3
    assert frames.yaw_rate_ned_to_enu(-0.3) == 0.3
    # a heading advancing at +r in ENU recedes at -r in NED
    dt, r = 0.01, 0.5
    d_ned = frames.wrap_pi(frames.yaw_enu_to_ned(0.1 + r * dt) - frames.yaw_enu_to_ned(0.1)) / dt
    assert d_ned == pytest.approx(frames.yaw_rate_enu_to_ned(r))


# --- quaternions and matrices -----------------------------------------------------------

def test_quat_matrix_round_trip() -> None:
    for q in random_quats(500):
        r = frames.quat_to_matrix(q)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
        q2 = frames.matrix_to_quat(r)
        assert q2[3] >= 0.0
        assert np.linalg.norm(q2) == pytest.approx(1.0)
        assert same_rotation(q, q2)
        np.testing.assert_allclose(frames.quat_to_matrix(q2), r, atol=1e-12)


def test_quaternion_order_is_xyzw() -> None:
    # 90 degrees about +z: (x, y, z, w) = (0, 0, sin 45, cos 45); maps +x to +y
    q = np.array([0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
    np.testing.assert_allclose(frames.quat_to_matrix(q) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    assert frames.yaw_from_quat(q) == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(frames.euler_to_quat(0.0, 0.0, math.pi / 2), q, atol=1e-12)


def test_euler_round_trip() -> None:
    for roll, pitch, yaw in zip(RNG.uniform(-3, 3, 300), RNG.uniform(-1.5, 1.5, 300), RNG.uniform(-3, 3, 300),
                                strict=True):
        q = frames.euler_to_quat(roll, pitch, yaw)
        assert np.linalg.norm(q) == pytest.approx(1.0)
        r2, p2, y2 = frames.quat_to_euler(q)
        assert (r2, p2, y2) == pytest.approx((roll, pitch, yaw), abs=1e-9)
        assert frames.yaw_from_quat(q) == pytest.approx(yaw, abs=1e-9)
        # Z-Y-X: R = Rz(yaw) Ry(pitch) Rx(roll)
        cz, sz, cy, sy, cx, sx = (math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch),
                                  math.cos(roll), math.sin(roll))
        rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
        np.testing.assert_allclose(frames.quat_to_matrix(q), rz @ ry @ rx, atol=1e-12)


def test_matrix_to_quat_every_branch() -> None:
    # trace > 0, and each of the three diagonal-dominant branches (rotations by pi about x, y, z)
    for q in ([0, 0, 0, 1.0], [1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0.7, 0.7, 0.1, 0.1]):
        qn = np.array(q) / np.linalg.norm(q)
        assert same_rotation(frames.matrix_to_quat(frames.quat_to_matrix(qn)), qn)


def test_ned_frd_attitude_conversion() -> None:
    # Level, nose north: identity in NED/FRD is a heading of +pi/2 in ENU/FLU.
    q = frames.quat_ned_frd_to_enu_flu([0.0, 0.0, 0.0, 1.0])
    assert frames.yaw_from_quat(q) == pytest.approx(math.pi / 2)
    # Level attitudes: yaw_enu = pi/2 - yaw_ned.
    for yaw_ned in RNG.uniform(-math.pi, math.pi, 50):
        q_enu = frames.quat_ned_frd_to_enu_flu(frames.euler_to_quat(0.0, 0.0, float(yaw_ned)))
        assert frames.wrap_pi(frames.yaw_from_quat(q_enu) - (math.pi / 2 - yaw_ned)) == pytest.approx(0, abs=1e-9)
    # The same physical body axis, whatever the frames: forward is forward, FRD's down is FLU's -up.
    m_enu_from_ned = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]])
    for qn in random_quats(200):
        qe = frames.quat_ned_frd_to_enu_flu(qn)
        r_ned, r_enu = frames.quat_to_matrix(qn), frames.quat_to_matrix(qe)
        for b_frd, b_flu in (([1, 0, 0], [1, 0, 0]), ([0, 1, 0], [0, -1, 0]), ([0, 0, 1], [0, 0, -1])):
            np.testing.assert_allclose(m_enu_from_ned @ r_ned @ b_frd, r_enu @ b_flu, atol=1e-9)
        assert same_rotation(frames.quat_enu_flu_to_ned_frd(qe), qn)


# --- mocap source frames -------------------------------------------------------------------

WORLD_INTO_ENU = {
    "enu": np.eye(3),
    "ned": np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]]),
    "yup": np.array([[1, 0, 0], [0, 0, -1], [0, 1.0, 0]]),
}
BODY_INTO_FLU = {"enu": np.eye(3), "ned": np.diag([1.0, -1.0, -1.0]), "yup": WORLD_INTO_ENU["yup"]}


@pytest.mark.parametrize(
    ("frame", "p_src", "p_enu"),
    [
        ("enu", [1.0, 2.0, 3.0], [1.0, 2.0, 3.0]),
        ("ned", [2.0, 1.0, -3.0], [1.0, 2.0, 3.0]),  # 2 m north, 1 m east, 3 m up
        ("yup", [1.0, 3.0, -2.0], [1.0, 2.0, 3.0]),  # x_enu = x, y_enu = -z, z_enu = y
    ],
)
def test_source_positions(frame: str, p_src: list[float], p_enu: list[float]) -> None:
    p, _ = frames.source_to_enu(p_src, [0, 0, 0, 1.0], frame)
    np.testing.assert_allclose(p, p_enu)


def test_source_identity_attitudes() -> None:
    _, q = frames.source_to_enu([0, 0, 0], [0, 0, 0, 1.0], "enu")
    assert same_rotation(q, np.array([0, 0, 0, 1.0]))
    _, q = frames.source_to_enu([0, 0, 0], [0, 0, 0, 1.0], "yup")  # Motive's identity stays identity
    assert same_rotation(q, np.array([0, 0, 0, 1.0]))
    _, q = frames.source_to_enu([0, 0, 0], [0, 0, 0, 1.0], "ned")  # nose north
    assert frames.yaw_from_quat(q) == pytest.approx(math.pi / 2)


@pytest.mark.parametrize("frame", frames.SOURCE_FRAMES)
def test_source_frames_round_trip_and_physics(frame: str) -> None:
    w, b = WORLD_INTO_ENU[frame], BODY_INTO_FLU[frame]
    for q_src, p_src in zip(random_quats(100), RNG.normal(size=(100, 3)), strict=True):
        p_enu, q_enu = frames.source_to_enu(p_src, q_src, frame)
        np.testing.assert_allclose(p_enu, w @ p_src, atol=1e-12)
        # A body vector seen by the source ends up as the same physical world vector.
        r_src, r_enu = frames.quat_to_matrix(q_src), frames.quat_to_matrix(q_enu)
        for v in np.eye(3):
            np.testing.assert_allclose(w @ r_src @ v, r_enu @ (b @ v), atol=1e-9)
        p_back, q_back = frames.enu_to_source(p_enu, q_enu, frame)
        np.testing.assert_allclose(p_back, p_src, atol=1e-12)
        assert same_rotation(q_back, q_src)


@pytest.mark.parametrize("frame", frames.SOURCE_FRAMES)
def test_source_yaw_sign(frame: str) -> None:
    # A vehicle turned +0.3 rad counter-clockwise (seen from above) in ENU reads back as +0.3 from each source.
    q_enu = frames.euler_to_quat(0.0, 0.0, 0.3)
    p_src, q_src = frames.enu_to_source([1.0, 0.0, 1.0], q_enu, frame)
    p, q = frames.source_to_enu(p_src, q_src, frame)
    assert frames.yaw_from_quat(q) == pytest.approx(0.3)
    np.testing.assert_allclose(p, [1.0, 0.0, 1.0], atol=1e-12)


def test_unknown_frame() -> None:
    with pytest.raises(ValueError, match="unknown source frame 'zup'"):
        frames.source_to_enu([0, 0, 0], [0, 0, 0, 1], "zup")
    with pytest.raises(ValueError, match="allowed: enu, ned, yup"):
        frames.enu_to_source([0, 0, 0], [0, 0, 0, 1], "zup")


@pytest.mark.parametrize("frame", ["enu", "ned", "yup"])
def test_source_to_enu_floats_matches_the_array_version(frame: str) -> None:
    # The fusion's per-sample path uses the float version; it must be the same conversion.
    rng = np.random.default_rng(11)
    for _ in range(500):
        p = rng.normal(size=3) * 5.0
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        a_p, a_q = frames.source_to_enu(p, q, frame)
        b_p, b_q = frames.source_to_enu_floats(tuple(p.tolist()), tuple(q.tolist()), frame)
        np.testing.assert_allclose(b_p, a_p, atol=1e-12)
        # q and -q are one rotation
        assert min(np.abs(np.array(b_q) - a_q).max(), np.abs(np.array(b_q) + a_q).max()) < 1e-12
    with pytest.raises(ValueError, match="unknown source frame"):
        frames.source_to_enu_floats((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), "xyz")
