"""gcs.core.trajectories: the paper's formulas, analytic derivatives against finite differences, csv:PATH."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from gcs.core.config import GeofenceConfig
from gcs.core.trajectories import (
    TRAJECTORY_NAMES,
    RefSample,
    TrajectoryError,
    make_trajectory,
    trajectory_params,
)
from gcs.wire.errors import UserFacingError

ANALYTIC = [n for n in TRAJECTORY_NAMES if n != "csv:PATH"]
TIMES = [0.3, 1.0, 2.7, 7.9, 15.2, 31.0, 44.4]


def fd_check(traj_sample, t: float, h: float = 1e-4, tol: float = 2e-5) -> None:  # type: ignore[no-untyped-def]
    s, sp, sm = traj_sample(t), traj_sample(t + h), traj_sample(t - h)
    np.testing.assert_allclose(s.vel_enu_mps, (sp.pos_enu_m - sm.pos_enu_m) / (2 * h), atol=tol)
    np.testing.assert_allclose(s.acc_enu_mps2, (sp.vel_enu_mps - sm.vel_enu_mps) / (2 * h), atol=tol)
    assert s.yaw_rate_radps == pytest.approx((sp.yaw_rad - sm.yaw_rad) / (2 * h), abs=tol)
    assert s.yaw_acc_radps2 == pytest.approx((sp.yaw_rate_radps - sm.yaw_rate_radps) / (2 * h), abs=tol)


def test_names() -> None:
    assert set(ANALYTIC) == {"hover", "step-z", "step-yaw", "sine-z", "sine-yaw", "circle", "figure8", "helix"}


@pytest.mark.parametrize("name", ANALYTIC)
def test_analytic_derivatives_match_finite_differences(name: str) -> None:
    traj = make_trajectory(name)
    for t in TIMES:
        fd_check(traj.sample, t)


@pytest.mark.parametrize("name", ANALYTIC)
def test_samples_are_well_formed(name: str) -> None:
    traj = make_trajectory(name)
    assert traj.name == name and traj.default_duration_s > 0
    s = traj.sample(1.0)
    assert isinstance(s, RefSample) and s.t_s == 1.0
    for arr in (s.pos_enu_m, s.vel_enu_mps, s.acc_enu_mps2):
        assert arr.shape == (3,) and arr.dtype == np.float64 and np.all(np.isfinite(arr))
    assert s.channel("x") == s.pos_enu_m[0] and s.channel("z") == s.pos_enu_m[2] and s.channel("yaw") == s.yaw_rad
    # negative times are held at t = 0
    np.testing.assert_array_equal(traj.sample(-1.0).pos_enu_m, traj.sample(0.0).pos_enu_m)


@pytest.mark.parametrize("name", ANALYTIC)
def test_default_trajectories_fit_the_default_geofence(name: str) -> None:
    fence = GeofenceConfig()
    lo, hi = make_trajectory(name).extent()
    assert np.all(lo >= np.array(fence.min_enu_m) + 0.2) and np.all(hi <= np.array(fence.max_enu_m) - 0.2)


def test_paper_formulas() -> None:
    rng = np.random.default_rng(1)
    sz, sy, circ = make_trajectory("sine-z"), make_trajectory("sine-yaw"), make_trajectory("circle")
    for t in rng.uniform(0, 100, 50):
        s = sz.sample(t)
        assert s.pos_enu_m[2] == pytest.approx(1 + 0.3 * math.sin(0.4 * t))
        assert s.vel_enu_mps[2] == pytest.approx(0.3 * 0.4 * math.cos(0.4 * t))
        assert s.acc_enu_mps2[2] == pytest.approx(-0.3 * 0.16 * math.sin(0.4 * t))
        assert s.yaw_rad == 0.0
        s = sy.sample(t)
        assert s.yaw_rad == pytest.approx(0.25 * math.sin(0.5 * t))
        assert s.yaw_rate_radps == pytest.approx(0.125 * math.cos(0.5 * t))
        assert s.pos_enu_m[2] == 1.0
        s = circ.sample(t)
        np.testing.assert_allclose(s.pos_enu_m, [1.8 * math.sin(0.4 * t), 1.8 * math.cos(0.4 * t), 1.0])
        np.testing.assert_allclose(s.vel_enu_mps, [0.72 * math.cos(0.4 * t), -0.72 * math.sin(0.4 * t), 0.0])
        assert np.linalg.norm(s.acc_enu_mps2) == pytest.approx(1.8 * 0.16)  # centripetal r w^2
    assert circ.default_duration_s == 100.0 and sz.default_duration_s == 60.0


def test_steps_start_elsewhere() -> None:
    sz = make_trajectory("step-z")
    pos, yaw = sz.start_pose()
    assert pos.tolist() == [0.0, 0.0, 0.4] and yaw == 0.0
    assert sz.sample(0.0).pos_enu_m[2] == 0.7 and sz.sample(30.0).pos_enu_m[2] == 0.7
    sy = make_trajectory("step-yaw")
    pos, yaw = sy.start_pose()
    assert yaw == 0.0 and pos[2] == 1.0
    assert sy.sample(0.0).yaw_rad == 0.2
    assert make_trajectory("step-z", {"start_height_m": 0.5, "height_m": 1.2}).start_pose()[0][2] == 0.5
    # everything else starts where it is at t = 0
    c = make_trajectory("circle")
    np.testing.assert_array_equal(c.start_pose()[0], [0.0, 1.8, 1.0])
    assert make_trajectory("hover").start_pose()[0].tolist() == [0.0, 0.0, 1.0]


def test_figure8_and_helix_shapes() -> None:
    f8 = make_trajectory("figure8")
    w = 0.4
    period = 2 * math.pi / w
    # through the centre at t = 0 and half a lap; the lobes reach +-radius in x
    np.testing.assert_allclose(f8.sample(0.0).pos_enu_m[:2], [0, 0], atol=1e-12)
    np.testing.assert_allclose(f8.sample(period / 2).pos_enu_m[:2], [0, 0], atol=1e-12)
    assert f8.sample(period / 4).pos_enu_m[0] == pytest.approx(1.5)
    assert f8.default_duration_s == pytest.approx(2 * period)
    hx = make_trajectory("helix")
    zs = [hx.sample(t).pos_enu_m[2] for t in np.linspace(0, hx.default_duration_s, 400)]
    assert min(zs) == pytest.approx(0.7) and max(zs) == pytest.approx(1.7, abs=1e-4)
    assert np.linalg.norm(hx.sample(3.0).pos_enu_m[:2]) == pytest.approx(1.5)


def test_parameters_override_by_name() -> None:
    c = make_trajectory("circle", {"radius_m": 1.0, "omega_radps": 0.5, "height_m": 1.5, "center_x_m": 0.5})
    assert c.params["radius_m"] == 1.0
    np.testing.assert_allclose(c.sample(1.0).pos_enu_m, [0.5 + math.sin(0.5), math.cos(0.5), 1.5])
    assert trajectory_params("circle") == {"radius_m": 1.8, "omega_radps": 0.4, "height_m": 1.0,
                                           "center_x_m": 0.0, "center_y_m": 0.0, "yaw_rad": 0.0}
    assert make_trajectory("sine-z", {"amplitude_m": 2}).params["amplitude_m"] == 2.0  # ints are accepted


@pytest.mark.parametrize(
    ("name", "params", "message"),
    [
        ("square", {}, "unknown trajectory 'square' (known: hover, step-z, step-yaw, sine-z, sine-yaw, circle, "
                       "figure8, helix, csv:PATH)"),
        ("circle", {"radius": 1.0}, "trajectory circle: unknown parameter 'radius' (allowed: radius_m, omega_radps, "
                                    "height_m, center_x_m, center_y_m, yaw_rad)"),
        ("circle", {"radius_m": -1.0}, "trajectory circle: radius_m = -1.0: must be > 0"),
        ("hover", {"height_m": math.nan}, "trajectory hover: height_m = nan: must be finite"),
        ("hover", {"height_m": True}, "trajectory hover: height_m = True: must be a number"),
        ("csv:", {}, "trajectory csv:PATH needs a file path, e.g. csv:waypoints.csv"),
    ],
)
def test_errors(name: str, params: dict[str, float], message: str) -> None:
    with pytest.raises(TrajectoryError) as exc:
        make_trajectory(name, params)
    assert str(exc.value) == message
    assert isinstance(exc.value, UserFacingError) and isinstance(exc.value, ValueError)


# --- csv:PATH ---------------------------------------------------------------------------


def write(tmp_path: Path, text: str, name: str = "wp.csv") -> str:
    p = tmp_path / name
    p.write_text(text)
    return f"csv:{p}"


def test_csv_interpolates_through_the_rows(tmp_path: Path) -> None:
    name = write(tmp_path, "# lab waypoints\nt,x,y,z,yaw\n0,0,0,1,0\n2,1,0,1,0.5\n\n4,1,1,1.5,1.0\n7,0,1,1,0\n")
    traj = make_trajectory(name)
    assert traj.name == name and traj.default_duration_s == 7.0
    rows: list[tuple[float, list[float], float]] = [
        (0, [0, 0, 1], 0), (2, [1, 0, 1], 0.5), (4, [1, 1, 1.5], 1.0), (7, [0, 1, 1], 0.0)]
    for t, p, yaw in rows:
        s = traj.sample(t)
        np.testing.assert_allclose(s.pos_enu_m, p, atol=1e-12)
        assert s.yaw_rad == pytest.approx(yaw)
    # starts and ends at rest
    np.testing.assert_allclose(traj.sample(0.0).vel_enu_mps, 0.0)
    np.testing.assert_allclose(traj.sample(7.0).vel_enu_mps, 0.0)
    # interior tangents are the finite differences of the neighbours
    np.testing.assert_allclose(traj.sample(2.0).vel_enu_mps, [(1 - 0) / 4, (1 - 0) / 4, (1.5 - 1) / 4], atol=1e-9)
    for t in (0.5, 1.3, 2.5, 3.9, 5.0, 6.5):
        fd_check(traj.sample, t, h=1e-5, tol=1e-4)
    # velocity is continuous at the knots (C1)
    for t in (2.0, 4.0):
        np.testing.assert_allclose(traj.sample(t - 1e-9).vel_enu_mps, traj.sample(t + 1e-9).vel_enu_mps, atol=1e-6)
    pos, yaw = traj.start_pose()
    assert pos.tolist() == [0, 0, 1] and yaw == 0.0


def test_csv_is_held_after_the_last_row_and_before_the_first(tmp_path: Path) -> None:
    traj = make_trajectory(write(tmp_path, "t,x,y,z\n1,0,0,1\n3,2,0,1\n"))
    for t in (3.0, 3.5, 100.0):
        s = traj.sample(t)
        np.testing.assert_allclose(s.pos_enu_m, [2, 0, 1])
        np.testing.assert_allclose(s.vel_enu_mps, 0.0)
        np.testing.assert_allclose(s.acc_enu_mps2, 0.0)
    np.testing.assert_allclose(traj.sample(0.5).pos_enu_m, [0, 0, 1])
    assert traj.sample(2.0).yaw_rad == 0.0  # no yaw column: 0


def test_csv_yaw_is_unwrapped(tmp_path: Path) -> None:
    traj = make_trajectory(write(tmp_path, "t,x,y,z,yaw\n0,0,0,1,3.0\n1,0,0,1,-3.0\n"))
    # the short way round, through pi, not back through 0
    assert traj.sample(0.5).yaw_rad == pytest.approx(math.pi, abs=1e-9)
    assert traj.sample(1.0).yaw_rad == pytest.approx(2 * math.pi - 3.0)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("time,x,y,z\n0,0,0,1\n1,0,0,1\n", "line 1: header 'time,x,y,z' must be t,x,y,z or t,x,y,z,yaw"),
        ("t,x,y,z\n0,0,0,1\n0,1,0,1\n", "line 3: t = 0.0 is not after the previous t = 0.0"),
        ("t,x,y,z\n0,0,0,1\n2,1,0,1\n1,1,0,1\n", "line 4: t = 1.0 is not after the previous t = 2.0"),
        ("t,x,y,z\n0,0,0,1\n1,nan,0,1\n", "line 3: NaN or infinite value"),
        ("t,x,y,z\n0,0,0,1\n1,a,0,1\n", "line 3: '1,a,0,1' is not all numbers"),
        ("t,x,y,z\n0,0,0,1\n1,0,1\n", "line 3: 3 values, the header has 4"),
        ("t,x,y,z\n0,0,0,1\n", "needs at least two rows after the header, has 1"),
        ("t,x,y,z\n-1,0,0,1\n1,0,0,1\n", "line 2: t = -1.0 must be >= 0"),
        ("", "is empty"),
    ],
)
def test_csv_errors(tmp_path: Path, text: str, message: str) -> None:
    name = write(tmp_path, text)
    with pytest.raises(TrajectoryError) as exc:
        make_trajectory(name)
    assert message in str(exc.value)
    assert str(exc.value).startswith(f"trajectory {name}: ")


def test_csv_missing_file_and_params(tmp_path: Path) -> None:
    with pytest.raises(TrajectoryError, match="not found"):
        make_trajectory(f"csv:{tmp_path / 'nope.csv'}")
    name = write(tmp_path, "t,x,y,z\n0,0,0,1\n1,0,0,1\n")
    with pytest.raises(TrajectoryError, match=r"unknown parameter 'radius_m' \(allowed: none\)"):
        make_trajectory(name, {"radius_m": 1.0})
    assert trajectory_params(name) == {}


def test_path_and_extent() -> None:
    c = make_trajectory("circle")
    pts = c.path(10.0, dt_s=0.1)
    assert pts.shape == (101, 3)
    np.testing.assert_allclose(np.linalg.norm(pts[:, :2], axis=1), 1.8)
    lo, hi = c.extent()
    np.testing.assert_allclose(lo, [-1.8, -1.8, 1.0], atol=1e-3)
    np.testing.assert_allclose(hi, [1.8, 1.8, 1.0], atol=1e-3)
    lo, hi = make_trajectory("step-z").extent()
    assert lo[2] == 0.4 and hi[2] == 0.7  # the start pose counts
