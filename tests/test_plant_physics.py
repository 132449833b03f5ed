"""The plant's rigid-body and rotor physics (plant_sim.dynamics) and the vehicle's ground, impulses and forces.

Open-loop tests drive the integrator with fixed rotor commands, so they check the physics
alone; the vehicle tests go through SimVehicle and its semi-autopilot.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gcs.wire.frames import enu_to_ned, euler_to_quat, quat_enu_flu_to_ned_frd, quat_to_euler, quat_to_matrix
from plant_sim.airframes import AIRFRAME_NAMES, GRAVITY_MPS2, Airframe, get_airframe
from plant_sim.dynamics import (
    MAX_BODY_RATE_RADPS,
    STATE_SIZE,
    ground_contact,
    make_derivative,
    make_stepper,
    rk4_step,
)
from plant_sim.vehicle import SimVehicle, VehicleState

H = 1.0 / 960.0


def make_state(
    af: Airframe,
    *,
    pos: tuple[float, float, float] = (0.0, 0.0, 10.0),
    vel: tuple[float, float, float] = (0.0, 0.0, 0.0),
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0),
    omega: tuple[float, float, float] = (0.0, 0.0, 0.0),
    rotors: tuple[float, float, float, float] | None = None,
) -> list[float]:
    w = af.hover_rotor_radps
    q = euler_to_quat(*rpy)
    rot = rotors if rotors is not None else (w, w, w, w)
    s = [*pos, *vel, *(float(c) for c in q), *omega, *rot]
    assert len(s) == STATE_SIZE
    return s


def run_open_loop(
    af: Airframe, s: list[float], cmd: tuple[float, float, float, float], t_s: float, **ext: float
) -> list[float]:
    """Integrate with rotor commands held (no controller, no ground) for ``t_s`` seconds."""
    step = make_stepper(af)
    u = (*cmd, ext.get("fx", 0.0), ext.get("fy", 0.0), ext.get("fz", 0.0), ext.get("tz", 0.0), 0.0, 0.0, 0.0)
    for _ in range(round(t_s / H)):
        s = step(s, u, H)
    return s


def hover_cmd(af: Airframe) -> tuple[float, float, float, float]:
    w = af.hover_rotor_radps
    return (w, w, w, w)


# --- airframes ---------------------------------------------------------------------------


def test_airframe_lookup_and_unknown_name() -> None:
    assert AIRFRAME_NAMES == ("indoor", "heavy", "paper", "micro")
    assert get_airframe().name == "indoor"
    for name in AIRFRAME_NAMES:
        af = get_airframe(name)
        assert af.name == name
        assert 1.2 < af.max_thrust_n / (af.mass_kg * GRAVITY_MPS2) < 6.0
        assert af.rotor_idle_radps < af.hover_rotor_radps < af.rotor_max_radps
    with pytest.raises(ValueError, match="indoor, heavy, paper"):
        get_airframe("racer")


def test_airframes_differ_in_every_model_term() -> None:
    a, b = get_airframe("indoor"), get_airframe("heavy")
    assert 0.5 <= a.mass_kg <= 0.6 and a.arm_length_m == pytest.approx(0.17)
    assert 1.5 <= b.mass_kg <= 2.0
    assert a.rotor_tau_s == pytest.approx(0.03) and b.rotor_tau_s == pytest.approx(0.08)
    for f in ("inertia_kgm2", "c_t", "c_m", "drag_lin", "drag_rot", "rotor_inertia_kgm2", "arm_length_m"):
        assert getattr(a, f) != getattr(b, f), f


def test_airframe_validation_names_the_field() -> None:
    af = get_airframe("indoor")
    with pytest.raises(ValueError, match="mass_kg"):
        dataclasses.replace(af, mass_kg=-1.0)
    with pytest.raises(ValueError, match="max thrust"):
        dataclasses.replace(af, mass_kg=5.0)
    with pytest.raises(ValueError, match="tilt_max_rad"):
        af.with_inner_loop(tilt_max_rad=float("nan"))


# --- open-loop physics: hover and frame signs ----------------------------------------------


@pytest.mark.parametrize("name", AIRFRAME_NAMES)
def test_hover_rotor_speed_holds_the_vehicle(name: str) -> None:
    af = get_airframe(name)
    s = run_open_loop(af, make_state(af), hover_cmd(af), 2.0)
    assert np.allclose(s[0:3], (0.0, 0.0, 10.0), atol=1e-6)
    assert np.allclose(s[3:6], 0.0, atol=1e-6)
    assert np.allclose(s[10:13], 0.0, atol=1e-9)


@pytest.mark.parametrize(
    ("rpy", "axis", "sign"),
    [
        ((0.1, 0.0, 0.0), 1, -1.0),  # roll about body x (FLU): thrust leans to -y (south)
        ((-0.1, 0.0, 0.0), 1, 1.0),
        ((0.0, 0.1, 0.0), 0, 1.0),  # pitch about body y (left): nose down, thrust leans to +x (east)
        ((0.0, -0.1, 0.0), 0, -1.0),
        ((0.0, 0.1, math.pi / 2), 1, 1.0),  # facing north, nose down: toward +y (north)
        ((0.1, 0.0, math.pi / 2), 0, 1.0),  # facing north, body y points west; roll leans to +x (east)
    ],
)
def test_small_tilt_accelerates_the_right_way_in_enu(
    rpy: tuple[float, float, float], axis: int, sign: float
) -> None:
    af = get_airframe("indoor")
    s = run_open_loop(af, make_state(af, rpy=rpy), hover_cmd(af), 0.5)
    vel = np.array(s[3:6])
    # Horizontal acceleration g tan(0.1) ~ 0.98 m/s^2 for 0.5 s, less a little drag.
    assert sign * vel[axis] > 0.4
    assert abs(vel[1 - axis]) < 1e-6
    assert vel[2] < 0.0  # the vertical share of the thrust is below the weight


def _rate_after(af: Airframe, cmd: tuple[float, float, float, float]) -> tuple[np.ndarray, list[float]]:
    s = run_open_loop(af, make_state(af), cmd, 0.2)
    return np.array(s[10:13]), s


def test_rotor_differentials_produce_torques_with_the_eq2_signs() -> None:
    af = get_airframe("indoor")
    w, d = af.hover_rotor_radps, 20.0
    # Left rotors (1 front-left, 4 rear-left) faster: positive roll about body x (left side up).
    rates, s = _rate_after(af, (w + d, w - d, w - d, w + d))
    assert rates[0] > 0.5 and abs(rates[1]) < 1e-6
    assert quat_to_euler(s[6:10])[0] > 0.0
    # Rear rotors (3, 4) faster: positive pitch about body y (nose down).
    rates, s = _rate_after(af, (w - d, w - d, w + d, w + d))
    assert rates[1] > 0.5 and abs(rates[0]) < 1e-6
    assert quat_to_euler(s[6:10])[1] > 0.0
    # Clockwise rotors (2, 4) faster: their reaction torque yaws the body counter-clockwise,
    # i.e. positive ENU yaw.
    rates, s = _rate_after(af, (w - d, w + d, w - d, w + d))
    assert rates[2] > 0.05 and abs(rates[0]) < 1e-6 and abs(rates[1]) < 1e-6
    assert quat_to_euler(s[6:10])[2] > 0.0


def test_external_world_yaw_torque_increases_enu_yaw() -> None:
    af = get_airframe("indoor")
    s = run_open_loop(af, make_state(af, rpy=(0.05, -0.05, 1.0)), hover_cmd(af), 0.5, tz=0.01)
    r_world = quat_to_matrix(s[6:10]) @ np.array(s[10:13])
    assert r_world[2] > 0.5  # 0.01 N m / 7.03e-3 kg m^2 for 0.5 s ~ 0.7 rad/s
    assert quat_to_euler(s[6:10])[2] > 1.1


# --- the model against the paper's eq. (1) and (2) in NED --------------------------------


def test_translational_dynamics_equal_paper_eq1_in_ned() -> None:
    af = get_airframe("indoor")
    assert af.drag_lin[0] == af.drag_lin[1]  # paper k1 (north) = our east/north drag for this check
    f = make_derivative(af)
    rng = np.random.default_rng(3)
    for _ in range(20):
        rpy = rng.uniform(-0.6, 0.6, 3) * (1.0, 1.0, 5.0)
        rot = tuple(rng.uniform(300.0, 700.0, 4))
        vel = tuple(rng.uniform(-2.0, 2.0, 3))
        s = make_state(af, rpy=tuple(rpy), vel=vel, rotors=rot)
        ds = f(s, (*rot, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        acc_ned = enu_to_ned(ds[3:6])
        phi, theta, psi = quat_to_euler(quat_enu_flu_to_ned_frd(s[6:10]))
        thrust = af.c_t * sum(w * w for w in rot)
        vn, ve, vd = enu_to_ned(vel)
        k1, k2, k3 = af.drag_lin[1], af.drag_lin[0], af.drag_lin[2]
        m = af.mass_kg
        c, sn = math.cos, math.sin
        # Eq. (1), with the drag written as a resistance (-k v).
        xdd = (-(c(phi) * sn(theta) * c(psi) + sn(phi) * sn(psi)) * thrust - k1 * vn) / m
        ydd = (-(c(phi) * sn(theta) * sn(psi) - sn(phi) * c(psi)) * thrust - k2 * ve) / m
        zdd = (-(c(phi) * c(theta)) * thrust + m * GRAVITY_MPS2 - k3 * vd) / m
        assert np.allclose(acc_ned, (xdd, ydd, zdd), atol=1e-9)


def test_rotor_torques_equal_paper_eq2_in_frd() -> None:
    af = dataclasses.replace(get_airframe("heavy"), drag_rot=(0.0, 0.0, 0.0))
    f = make_derivative(af)
    ix, iy, iz = af.inertia_kgm2
    a = math.sqrt(2.0) / 2.0 * af.arm_length_m
    rng = np.random.default_rng(4)
    for _ in range(20):
        rot = tuple(rng.uniform(200.0, 900.0, 4))
        s = make_state(af, rotors=rot)
        # Commands equal to the speeds: no rotor acceleration, so only eq. (2) acts.
        ds = f(s, (*rot, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        w1, w2, w3, w4 = (w * w for w in rot)
        tau_x = a * af.c_t * (w1 - w2 - w3 + w4)
        tau_y = a * af.c_t * (w1 + w2 - w3 - w4)
        tau_z = af.c_m * (w1 - w2 + w3 - w4)
        # FRD angular acceleration = (p_dot, -q_dot, -r_dot) of the FLU one.
        assert np.allclose(
            (ds[10] * ix, -ds[11] * iy, -ds[12] * iz), (tau_x, tau_y, tau_z), rtol=1e-12, atol=1e-15
        )


# --- gyroscopic coupling and rotor model ----------------------------------------------------


def test_torque_free_rotation_conserves_angular_momentum_and_energy() -> None:
    af = dataclasses.replace(
        get_airframe("indoor"), drag_rot=(0.0, 0.0, 0.0), inertia_kgm2=(3.0e-3, 4.5e-3, 7.0e-3)
    )
    inertia = np.array(af.inertia_kgm2)
    omega0 = np.array([1.0, 0.5, 2.0])
    s = make_state(af, omega=tuple(omega0), rotors=(0.0, 0.0, 0.0, 0.0), rpy=(0.2, -0.1, 0.4))

    def momentum(st: list[float]) -> np.ndarray:
        out: np.ndarray = quat_to_matrix(st[6:10]) @ (inertia * np.array(st[10:13]))
        return out

    l0 = momentum(s)
    e0 = 0.5 * float(inertia @ omega0**2)
    s = run_open_loop(af, s, (0.0, 0.0, 0.0, 0.0), 2.0)
    omega = np.array(s[10:13])
    assert np.abs(omega - omega0).max() > 0.1  # the w x Iw coupling really moved the rates
    assert np.allclose(momentum(s), l0, rtol=1e-7, atol=1e-9)
    assert 0.5 * float(inertia @ omega**2) == pytest.approx(e0, rel=1e-7)


def test_rotor_gyroscopic_term_has_the_right_sign_and_size() -> None:
    af = get_airframe("indoor")
    rot = (600.0, 400.0, 600.0, 400.0)  # no roll/pitch torque, net rotor momentum about +z
    s = make_state(af, omega=(0.0, 1.0, 0.0), rotors=rot)
    u = (*rot, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    h = af.rotor_inertia_kgm2 * (600.0 - 400.0 + 600.0 - 400.0)
    p_dot = make_derivative(af)(s, u)[10]
    # Rigid-body terms vanish for a pure pitch rate; w x h = (q h, 0, 0) gives p_dot = -q h / I_x.
    assert p_dot == pytest.approx(-h / af.inertia_kgm2[0], rel=1e-12)
    assert make_derivative(dataclasses.replace(af, rotor_inertia_kgm2=0.0))(s, u)[10] == 0.0


@pytest.mark.parametrize("name", AIRFRAME_NAMES)
def test_rotor_speed_is_a_first_order_lag(name: str) -> None:
    af = get_airframe(name)
    w0, wc = 300.0, 700.0
    s = make_state(af, rotors=(w0, w0, w0, w0))
    s = run_open_loop(af, s, (wc, wc, wc, wc), round(af.rotor_tau_s / H) * H)
    t = round(af.rotor_tau_s / H) * H
    assert s[13] == pytest.approx(wc + (w0 - wc) * math.exp(-t / af.rotor_tau_s), rel=1e-12)


def test_fast_stepper_matches_rk4_on_the_full_state() -> None:
    af = get_airframe("heavy")
    f = make_derivative(af)
    step = make_stepper(af)
    rng = np.random.default_rng(5)
    ref = fast = make_state(af, rpy=(0.1, -0.2, 0.3), omega=(0.3, -0.2, 0.5), vel=(0.5, -0.3, 0.2))
    for k in range(960):
        if k % 96 == 0:
            cmd = tuple(rng.uniform(500.0, 900.0, 4))
            u = (*cmd, 0.3, -0.2, 0.1, 0.01, 1.0, 0.5, 0.0)
        ref = rk4_step(f, ref, u, H)
        fast = step(fast, u, H)
    assert np.abs(np.array(ref) - np.array(fast)).max() < 1e-6
    assert math.sqrt(sum(c * c for c in fast[6:10])) == pytest.approx(1.0, abs=1e-12)


# --- ground contact -------------------------------------------------------------------------


def test_ground_contact_rests_or_lifts_off() -> None:
    af = get_airframe("indoor")
    s = make_state(
        af, pos=(1.0, 2.0, -0.01), vel=(0.5, 0.1, -1.0), rpy=(0.2, 0.1, 0.7), omega=(1.0, 2.0, 3.0)
    )
    s[13:17] = [0.0] * 4
    assert ground_contact(af, s, (0.0,) * 11)
    assert s[2] == 0.0 and s[3:6] == [0.0, 0.0, 0.0] and s[10:13] == [0.0, 0.0, 0.0]
    roll, pitch, yaw = quat_to_euler(s[6:10])
    assert roll == 0.0 and pitch == 0.0 and yaw == pytest.approx(0.7)
    # Thrust above the weight: a lift-off keeps its motion, only the floor clamp applies.
    s = make_state(af, pos=(0.0, 0.0, -0.001), vel=(0.2, 0.0, -0.1), rotors=(600.0,) * 4)
    assert not ground_contact(af, s, (0.0,) * 11)
    assert s[2] == 0.0 and s[5] == 0.0 and s[3] == 0.2


def test_disarmed_vehicle_stays_on_the_floor() -> None:
    veh = SimVehicle(get_airframe("indoor"))
    veh.reset((1.0, -2.0, 0.0), 0.5)
    for _ in range(240):
        veh.step(1.0 / 120.0)
        st = veh.state
        assert st.pos_enu_m[2] == 0.0
        assert veh.landed and not veh.armed
    assert np.array_equal(st.pos_enu_m, (1.0, -2.0, 0.0))
    assert np.array_equal(st.rotor_radps, np.zeros(4))


@pytest.mark.parametrize("name", AIRFRAME_NAMES)
def test_disarmed_in_the_air_falls_and_rests_without_going_through(name: str) -> None:
    veh = SimVehicle(get_airframe(name))
    veh.reset((0.0, 0.0, 1.5), 0.3, hovering=True)
    veh.set_setpoint((1.0, 0.0, 0.0), 0.5)
    veh.step(0.5)
    veh.disarm()
    for _ in range(3 * 120):
        veh.step(1.0 / 120.0)
        assert veh.state.pos_enu_m[2] >= 0.0
    st = veh.state
    assert veh.landed and st.pos_enu_m[2] == 0.0
    assert np.array_equal(st.vel_enu_mps, np.zeros(3)) and np.array_equal(st.omega_body_radps, np.zeros(3))
    roll, pitch, _ = veh.euler_rad
    assert roll == 0.0 and pitch == 0.0
    assert np.all(st.rotor_radps < 1.0)  # spun down


# --- impulses and forces --------------------------------------------------------------------


def hovering(name: str = "indoor", seed: int = 0) -> SimVehicle:
    veh = SimVehicle(get_airframe(name), seed=seed)
    veh.reset((0.0, 0.0, 1.0), 0.0, hovering=True)
    veh.step(0.25)
    return veh


@pytest.mark.parametrize(("axis", "value"), [("x", 0.4), ("y", -0.3), ("z", -0.4), ("z", 0.5)])
def test_impulse_changes_velocity_by_the_commanded_amount_at_once(axis: str, value: float) -> None:
    veh = hovering()
    before = veh.state.vel_enu_mps
    veh.apply_impulse(axis, value)
    after = veh.state.vel_enu_mps
    expected = before.copy()
    expected["xyz".index(axis)] += value
    assert np.array_equal(after, expected)
    veh.step(4.0)  # the semi-autopilot brings the velocity back to its zero setpoint
    assert np.abs(veh.state.vel_enu_mps).max() < 0.05


def test_yaw_impulse_changes_world_yaw_rate_at_once() -> None:
    veh = hovering()
    veh.set_setpoint((0.0, 0.0, 0.0), 0.0)

    def world_rate(st: VehicleState) -> float:
        return float((quat_to_matrix(st.quat_enu_xyzw) @ st.omega_body_radps)[2])

    r0 = world_rate(veh.state)
    veh.apply_impulse("yaw", 1.5)
    assert world_rate(veh.state) == pytest.approx(r0 + 1.5, abs=1e-12)
    veh.step(1.0 / 120.0)
    assert veh.euler_rad[2] > 0.005
    veh.step(3.0)  # the attitude loop holds the yaw setpoint: the kick is undone
    assert abs(veh.euler_rad[2]) < 0.01


def test_force_deflects_for_its_duration_and_then_stops() -> None:
    short, long_ = hovering(), hovering()
    short.add_force("x", 0.5, 0.5)
    long_.add_force("x", 0.5, 5.0)
    assert short.active_disturbances == [{"kind": "force", "axis": "x", "value": 0.5, "remaining_s": 0.5}]
    for veh in (short, long_):
        veh.step(0.5)
    a, b = short.state, long_.state
    assert a.pos_enu_m[0] > 0.005 and a.vel_enu_mps[0] > 0.02  # pushed downstream of the force
    assert np.array_equal(a.pos_enu_m, b.pos_enu_m) and np.array_equal(a.vel_enu_mps, b.vel_enu_mps)
    assert short.active_disturbances == []
    assert len(long_.active_disturbances) == 1
    for veh in (short, long_):
        veh.step(0.5)
    assert long_.state.vel_enu_mps[0] > short.state.vel_enu_mps[0] + 0.02


def test_overlapping_forces_add() -> None:
    one, two = hovering(), hovering()
    one.add_force("y", -1.0, 1.0)
    two.add_force("y", -0.5, 1.0)
    two.add_force("y", -0.5, 1.0)
    one.step(1.0)
    two.step(1.0)
    assert np.array_equal(one.state.pos_enu_m, two.state.pos_enu_m)
    assert one.state.pos_enu_m[1] < -0.01


def test_yaw_torque_turns_the_vehicle_counter_clockwise() -> None:
    veh = hovering()
    veh.add_force("yaw", 0.02, 1.0)
    veh.step(0.3)
    assert veh.euler_rad[2] > 0.003  # the yaw loop resists, but the torque gets through first
    veh.step(4.0)
    assert abs(veh.euler_rad[2]) < 0.002
    veh.add_force("yaw", -0.02, 10.0)
    veh.add_force("z", 0.3, 10.0)
    veh.clear_disturbances()
    assert veh.active_disturbances == []
    veh.step(0.3)
    assert abs(veh.euler_rad[2]) < 0.002


# --- stepping and validation ------------------------------------------------------------------


def test_step_needs_no_multiple_of_the_physics_step() -> None:
    a, b = hovering(), hovering()
    a.set_setpoint((0.5, 0.0, 0.2), 0.3)
    b.set_setpoint((0.5, 0.0, 0.2), 0.3)
    t0 = a.t_s
    a.step(0.0123)
    assert a.t_s == pytest.approx(t0 + 0.0123, abs=1e-15)
    for _ in range(8):
        b.step(1.0 / 960.0)
    c = hovering()
    c.set_setpoint((0.5, 0.0, 0.2), 0.3)
    c.step(1.0 / 120.0)
    assert np.allclose(b.state.pos_enu_m, c.state.pos_enu_m, atol=1e-12)
    assert np.allclose(b.state.quat_enu_xyzw, c.state.quat_enu_xyzw, atol=1e-12)


def test_bad_input_is_a_value_error_and_never_applied() -> None:
    veh = hovering()
    veh.set_setpoint((0.3, 0.0, 0.0), 0.1)
    for bad in ((float("nan"), 0.0, 0.0), (0.0, float("inf"), 0.0), (0.0, 0.0), "abc", (0.0, 0.0, True)):
        with pytest.raises(ValueError):
            veh.set_setpoint(bad, 0.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="yaw_rate_radps"):
        veh.set_setpoint((0.0, 0.0, 0.0), float("nan"))
    assert veh.setpoint.vel_enu_mps == (0.3, 0.0, 0.0) and veh.setpoint.yaw_rate_radps == 0.1
    with pytest.raises(ValueError, match="axis"):
        veh.apply_impulse("w", 1.0)
    with pytest.raises(ValueError, match="value"):
        veh.apply_impulse("x", float("nan"))
    with pytest.raises(ValueError, match="duration_s"):
        veh.add_force("x", 1.0, -1.0)
    with pytest.raises(ValueError, match="turbulence"):
        veh.set_wind(1.0, 0.0, "hurricane", None)
    with pytest.raises(ValueError, match="speed_mps"):
        veh.set_wind(-1.0, 0.0, "none", None)
    for dt in (0.0, -0.01, float("nan")):
        with pytest.raises(ValueError, match="dt_s"):
            veh.step(dt)
    with pytest.raises(ValueError, match="physics_rate_hz"):
        SimVehicle(get_airframe("indoor"), physics_rate_hz=100.0)
    with pytest.raises(ValueError, match="z"):
        veh.reset((0.0, 0.0, -1.0), 0.0)
    assert veh.active_disturbances == []
    assert np.all(np.isfinite(veh.state.pos_enu_m))


def test_setpoint_is_limited_like_px4() -> None:
    veh = hovering()
    p = veh.airframe.inner_loop
    veh.set_setpoint((30.0, 40.0, 10.0), 50.0)
    vx, vy, vz = veh.setpoint.vel_enu_mps
    assert math.hypot(vx, vy) == pytest.approx(p.vel_xy_max_mps) and vx / vy == pytest.approx(0.75)
    assert vz == p.vel_up_max_mps and veh.setpoint.yaw_rate_radps == p.rate_max_radps[2]
    veh.set_setpoint((0.0, 0.0, -10.0), -50.0)
    assert veh.setpoint.vel_enu_mps[2] == -p.vel_down_max_mps


def test_state_arrays_and_frames() -> None:
    veh = SimVehicle(get_airframe("indoor"))
    veh.reset((1.0, 2.0, 3.0), 1.0, hovering=True)
    st = veh.state
    assert st.t_s == 0.0
    assert st.pos_enu_m.shape == (3,) and st.quat_enu_xyzw.shape == (4,) and st.rotor_radps.shape == (4,)
    assert np.allclose(st.quat_enu_xyzw, euler_to_quat(0.0, 0.0, 1.0))
    assert veh.euler_rad == pytest.approx((0.0, 0.0, 1.0))
    assert veh.armed and not veh.landed


@pytest.mark.parametrize("name", AIRFRAME_NAMES)
def test_random_abuse_never_breaks_the_state(name: str) -> None:
    """Random setpoints, disturbances at the protocol's limits, arming and odd step sizes."""
    rng = np.random.default_rng(17)
    veh = SimVehicle(get_airframe(name), seed=17)
    veh.reset()
    veh.arm()
    axes = ("x", "y", "z", "yaw")
    for k in range(240):
        if k % 6 == 0:
            c = int(rng.integers(0, 8))
            if c < 3:
                veh.set_setpoint(tuple(rng.uniform(-6.0, 6.0, 3)), float(rng.uniform(-4.0, 4.0)))
            elif c == 3:
                veh.apply_impulse(axes[int(rng.integers(0, 4))], float(rng.uniform(-10.0, 10.0)))
            elif c == 4:
                veh.add_force(
                    axes[int(rng.integers(0, 4))], float(rng.uniform(-50.0, 50.0)), float(rng.uniform(0, 2))
                )
            elif c == 5:
                level = ("none", "light", "moderate", "severe")[int(rng.integers(0, 4))]
                veh.set_wind(
                    float(rng.uniform(0, 30)), float(rng.uniform(-360, 360)), level, float(rng.uniform(0, 3))
                )
            elif c == 6:
                veh.clear_disturbances()
            elif rng.random() < 0.3:
                veh.disarm()
            else:
                veh.arm()
        veh.step(float(rng.uniform(0.001, 0.2)))
        st = veh.state
        flat = np.concatenate(
            [st.pos_enu_m, st.vel_enu_mps, st.quat_enu_xyzw, st.omega_body_radps, st.rotor_radps]
        )
        assert np.all(np.isfinite(flat))
        assert st.pos_enu_m[2] >= 0.0
        assert np.linalg.norm(st.quat_enu_xyzw) == pytest.approx(1.0, abs=1e-9)
        assert np.abs(st.omega_body_radps).max() <= MAX_BODY_RATE_RADPS
        assert np.all(st.rotor_radps >= 0.0) and np.all(st.rotor_radps <= veh.airframe.rotor_max_radps + 1e-9)
