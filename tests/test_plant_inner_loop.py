"""The semi-autopilot (plant_sim.inner_loop) on the plant: time constants, limits, mixer, takeoff and landing."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gcs.wire.frames import quat_to_matrix
from plant_sim.airframes import AIRFRAME_NAMES, Airframe, HoverWobble, get_airframe
from plant_sim.inner_loop import InnerLoop
from plant_sim.vehicle import SimVehicle

RISE_TOLERANCE = 0.15  # the measured 63 % rise time is within 15 % of the documented time constant
DT = 1.0 / 480.0


def still(name: str) -> Airframe:
    """The airframe without its hover wobble: these tests are about the loops (the wobble has its own,
    tests/test_plant_command_path.py)."""
    return dataclasses.replace(get_airframe(name), wobble=HoverWobble())


def hovering(name: str) -> SimVehicle:
    veh = SimVehicle(still(name))
    veh.reset((0.0, 0.0, 2.0), 0.0, hovering=True)
    veh.step(0.25)
    return veh


def world_yaw_rate(veh: SimVehicle) -> float:
    st = veh.state
    return float((quat_to_matrix(st.quat_enu_xyzw) @ st.omega_body_radps)[2])


def step_response(
    veh: SimVehicle, channel: str, amplitude: float, t_end_s: float = 3.0
) -> tuple[np.ndarray, np.ndarray]:
    vel = [0.0, 0.0, 0.0]
    rate = 0.0
    if channel == "yaw":
        rate = amplitude
    else:
        vel["xyz".index(channel)] = amplitude
    veh.set_setpoint(vel, rate)
    t0 = veh.t_s
    ts, ys = (
        [0.0],
        [world_yaw_rate(veh) if channel == "yaw" else float(veh.state.vel_enu_mps["xyz".index(channel)])],
    )
    for _ in range(round(t_end_s / DT)):
        veh.step(DT)
        ts.append(veh.t_s - t0)
        ys.append(
            world_yaw_rate(veh) if channel == "yaw" else float(veh.state.vel_enu_mps["xyz".index(channel)])
        )
    return np.array(ts), np.array(ys) / amplitude


def rise_time(ts: np.ndarray, ys: np.ndarray, level: float) -> float:
    """First time the normalised response reaches ``level``, linearly interpolated."""
    i = int(np.argmax(ys >= level))
    assert ys[i] >= level, "the response never reached the level"
    return float(ts[i - 1] + (level - ys[i - 1]) / (ys[i] - ys[i - 1]) * (ts[i] - ts[i - 1]))


@pytest.mark.parametrize("name", AIRFRAME_NAMES)
@pytest.mark.parametrize(
    ("channel", "amplitude"), [("x", 1.0), ("y", -1.0), ("z", 0.5), ("z", -0.5), ("yaw", 1.0), ("yaw", -0.8)]
)
def test_setpoint_step_is_tracked_with_the_documented_time_constant(
    name: str, channel: str, amplitude: float
) -> None:
    veh = hovering(name)
    params = veh.airframe.inner_loop
    tau = {
        "x": params.tau_vel_xy_s,
        "y": params.tau_vel_xy_s,
        "z": params.tau_vel_z_s,
        "yaw": params.tau_yaw_rate_s,
    }[channel]
    gain = {"x": params.cmd_gain_xy, "y": params.cmd_gain_xy, "z": params.cmd_gain_z, "yaw": params.cmd_gain_yaw}[channel]
    assert veh.inner_loop.tau_vel_xy_s == params.tau_vel_xy_s
    ts, ys = step_response(veh, channel, amplitude)
    ys = ys / gain  # the response to the step the command gain makes of it
    t63 = rise_time(ts, ys, 1.0 - math.exp(-1.0))
    assert t63 == pytest.approx(tau, rel=RISE_TOLERANCE)
    assert ys.max() < 1.1  # well damped
    assert ys[-1] == pytest.approx(1.0, abs=0.03)  # no steady-state error (the integrators beat the drag)
    # The other velocity channels stay put.
    st = veh.state
    others = [i for i in range(3) if channel == "yaw" or i != "xyz".index(channel)]
    assert np.abs(st.vel_enu_mps[others]).max() < 0.03


@pytest.mark.parametrize("name", AIRFRAME_NAMES)
@pytest.mark.parametrize("vel", [(5.0, 0.0, 0.0), (-3.0, 3.0, 0.0), (0.0, -5.0, 1.0)])
def test_tilt_limit_holds_for_a_large_velocity_step(name: str, vel: tuple[float, float, float]) -> None:
    veh = hovering(name)
    tilt_max = veh.airframe.inner_loop.tilt_max_rad
    rate_max = np.array(veh.airframe.inner_loop.rate_max_radps)
    veh.set_setpoint(vel, 0.0)
    worst_sp = worst = 0.0
    for _ in range(round(1.5 / DT)):
        veh.step(DT)
        worst_sp = max(worst_sp, math.acos(min(1.0, veh.inner_loop.body_z_sp[2])))
        r = quat_to_matrix(veh.state.quat_enu_xyzw)
        worst = max(worst, math.acos(min(1.0, r[2, 2])))
        assert np.all(np.abs(veh.inner_loop.rate_sp_radps) <= rate_max + 1e-12)
    assert worst_sp <= tilt_max + 1e-9
    assert worst_sp > tilt_max - 1e-6  # the step was large enough to hit the limit
    assert worst <= tilt_max + math.radians(0.75)  # the attitude loop barely overshoots its setpoint


@pytest.mark.parametrize("name", AIRFRAME_NAMES)
def test_hover_holds_position(name: str) -> None:
    veh = SimVehicle(still(name))
    veh.reset((0.5, -0.5, 1.0), 0.7, hovering=True)
    veh.step(2.0)
    st = veh.state
    assert np.allclose(st.pos_enu_m, (0.5, -0.5, 1.0), atol=1e-3)
    assert veh.euler_rad[2] == pytest.approx(0.7, abs=1e-3)
    assert veh.inner_loop.mode == "flight"


@pytest.mark.parametrize("name", AIRFRAME_NAMES)
def test_takeoff_hover_and_landing(name: str) -> None:
    veh = SimVehicle(still(name))
    up = 1.0 / veh.airframe.inner_loop.cmd_gain_z  # commanded m/s per m/s flown
    settle = 4.0 * veh.airframe.inner_loop.tau_vel_z_s  # s for the vertical velocity to settle
    veh.reset()
    veh.arm()
    veh.set_setpoint((0.5, 0.0, 0.0), 0.3)  # no climb: stays on the ground, idling
    for _ in range(240):
        veh.step(1.0 / 120.0)
        assert veh.state.pos_enu_m[2] == 0.0
    assert veh.landed and veh.inner_loop.mode == "idle"
    assert np.allclose(veh.state.rotor_radps, veh.airframe.rotor_idle_radps)
    veh.apply_impulse("z", 0.5)  # a bump does not start a flight
    veh.step(1.0)
    assert veh.landed and veh.inner_loop.mode == "idle"
    veh.set_setpoint((0.0, 0.0, 0.6 * up), 0.0)
    veh.step(0.7 + settle)
    assert not veh.landed and veh.state.pos_enu_m[2] > 0.5
    veh.set_setpoint((0.0, 0.0, 0.0), 0.0)
    veh.step(0.7 + settle)
    assert abs(veh.state.vel_enu_mps[2]) < 0.02
    veh.set_setpoint((0.0, 0.0, -0.5 * up), 0.0)
    veh.step(3.2 + settle)
    assert veh.landed and veh.inner_loop.mode == "idle" and veh.state.pos_enu_m[2] == 0.0
    veh.disarm()
    veh.step(1.0)
    assert veh.inner_loop.mode == "disarmed" and np.all(veh.state.rotor_radps < 1.0)


def test_arm_with_zero_setpoint_stays_on_the_ground() -> None:
    veh = SimVehicle(get_airframe("indoor"))
    veh.reset((0.0, 0.0, 0.0), 0.0)
    veh.arm()
    veh.set_setpoint((0.0, 0.0, 0.0), 0.0)
    veh.step(3.0)
    assert veh.landed and veh.armed and veh.state.pos_enu_m[2] == 0.0


def eq2_flu(af: Airframe, rotors: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """Thrust and FLU torques of rotor speeds, straight from eq. (2) with FRD -> FLU signs."""
    s = [w * w for w in rotors]
    a = math.sqrt(0.5) * af.arm_length_m
    return (
        af.c_t * sum(s),
        a * af.c_t * (s[0] - s[1] - s[2] + s[3]),
        -a * af.c_t * (s[0] + s[1] - s[2] - s[3]),
        -af.c_m * (s[0] - s[1] + s[2] - s[3]),
    )


@pytest.mark.parametrize("name", AIRFRAME_NAMES)
def test_mixer_inverts_eq2_when_unsaturated(name: str) -> None:
    af = get_airframe(name)
    loop = InnerLoop(af)
    rng = np.random.default_rng(1)
    weight = af.mass_kg * 9.80665
    for _ in range(50):
        demand = (
            weight * rng.uniform(0.8, 1.2),
            *rng.uniform(-0.05, 0.05, 2) * af.mass_kg,
            rng.uniform(-0.01, 0.01) * af.mass_kg,
        )
        rotors = loop.mix(*demand)
        assert not loop.saturated_rp and not loop.saturated_yaw
        assert np.allclose(eq2_flu(af, rotors), demand, rtol=1e-9, atol=1e-12)


def test_mixer_gives_up_yaw_before_thrust_roll_and_pitch() -> None:
    af = get_airframe("indoor")
    loop = InnerLoop(af)
    weight = af.mass_kg * 9.80665
    rotors = loop.mix(weight, 0.05, -0.03, 1.0)  # a yaw demand far beyond what the rotors can give
    assert loop.saturated_yaw and not loop.saturated_rp
    thrust, tx, ty, tz = eq2_flu(af, rotors)
    assert (thrust, tx, ty) == pytest.approx((weight, 0.05, -0.03), rel=1e-9)
    assert 0.0 < tz < 1.0
    assert min(rotors) >= af.rotor_idle_radps - 1e-9 and max(rotors) <= af.rotor_max_radps + 1e-9
    # A roll demand beyond the range is scaled, never beyond the rotor limits; the collective gives way.
    rotors = loop.mix(weight, 5.0, 0.0, 0.0)
    assert loop.saturated_rp
    assert min(rotors) == pytest.approx(af.rotor_idle_radps) and max(rotors) == pytest.approx(
        af.rotor_max_radps
    )
    assert eq2_flu(af, rotors)[1] > 0.0


def test_yaw_setpoint_integrates_and_never_runs_away() -> None:
    veh = hovering("indoor")
    veh.add_force("yaw", -0.13, 3.0)  # a torque beyond the rotors' yaw authority (~0.12 N m)
    veh.set_setpoint((0.0, 0.0, 0.0), 1.0)
    for _ in range(240):
        veh.step(1.0 / 120.0)
        lead = (veh.inner_loop.yaw_sp_rad - veh.euler_rad[2] + math.pi) % (2 * math.pi) - math.pi
        # The clamp acts at each outer-loop update; in between the yaw moves on by at most r / 240 Hz.
        slack = abs(world_yaw_rate(veh)) / veh.airframe.inner_loop.outer_rate_hz + 0.01
        assert abs(lead) <= veh.airframe.inner_loop.yaw_err_max_rad + slack
    assert world_yaw_rate(veh) < -0.5  # it really was overpowered
    veh.clear_disturbances()
    veh.step(2.0)
    assert world_yaw_rate(veh) == pytest.approx(1.0, abs=0.02)
