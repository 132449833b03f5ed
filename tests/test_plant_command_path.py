"""The semi-autopilot's command path and the hover wobble (plant_sim.inner_loop, plant_sim.vehicle), against
ground truth: a command delay of D s delays the response by D, a gain scales it, a lag is the documented
first-order step, a yaw without heading hold stays where it is pushed, and the wobble is the coloured noise
it says it is, acting only in flight. Also the airframe's mocap defaults (plant_sim.config)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gcs.wire.frames import quat_to_matrix
from plant_sim.airframes import AIRFRAME_NAMES, Airframe, HoverWobble, get_airframe
from plant_sim.config import PlantConfigError, make_config
from plant_sim.vehicle import SimVehicle, _Wobble

IO_S = 1.0 / 120.0


def still(af: Airframe) -> Airframe:
    """``af`` without its hover wobble (for properties of the loops themselves)."""
    return dataclasses.replace(af, wobble=HoverWobble())


def hovering(af: Airframe, seed: int = 0, settle_s: float = 0.5) -> SimVehicle:
    veh = SimVehicle(af, seed=seed)
    veh.reset((0.0, 0.0, 2.0), 0.0, hovering=True)
    veh.step(settle_s)
    return veh


def response(veh: SimVehicle, vel: tuple[float, float, float], rate: float, t_s: float) -> np.ndarray:
    """Rows (t since the step, vx, vy, vz, world yaw rate, yaw) every I/O step after setting the setpoint."""
    veh.set_setpoint(vel, rate)
    t0 = veh.t_s
    rows = []
    for _ in range(round(t_s / IO_S)):
        veh.step(IO_S)
        st = veh.state
        wz = float((quat_to_matrix(st.quat_enu_xyzw) @ st.omega_body_radps)[2])
        rows.append((veh.t_s - t0, *st.vel_enu_mps, wz, veh.euler_rad[2]))
    return np.array(rows)


def test_indoor_and_heavy_have_the_ideal_command_path_and_no_wobble() -> None:
    for name in ("indoor", "heavy"):
        af = get_airframe(name)
        assert af.inner_loop.ideal_command_path and not af.wobble.active and af.mocap is None
    paper = get_airframe("paper").inner_loop
    assert not paper.ideal_command_path and "paper" in AIRFRAME_NAMES


@pytest.mark.parametrize("delay_s", [0.05, 0.125])
def test_a_command_delay_shifts_the_response_by_exactly_the_delay(delay_s: float) -> None:
    base = get_airframe("indoor")
    late = base.with_inner_loop(cmd_delay_s=delay_s)
    a, b = hovering(base), hovering(late)
    ra = response(a, (0.4, -0.3, 0.2), 0.5, 1.5)
    rb = response(b, (0.4, -0.3, 0.2), 0.5, 1.5)
    shift = round(delay_s / IO_S)
    # Before the delay has passed, the delayed vehicle has not moved at all (it still holds zero).
    assert np.abs(rb[: shift - 1, 1:5]).max() < 1e-9
    assert np.abs(ra[shift, 1:5]).max() > 0.02
    # Afterwards it is the undelayed response, D later (the hover it starts from is at rest).
    assert np.allclose(rb[shift:, 1:5], ra[:-shift, 1:5], atol=1e-9)


@pytest.mark.parametrize(("channel", "gain"), [("z", 0.5), ("xy", 1.6), ("yaw", 0.75)])
def test_a_command_gain_scales_the_steady_response(channel: str, gain: float) -> None:
    af = get_airframe("indoor").with_inner_loop(**{f"cmd_gain_{channel}": gain})
    cmd = {"z": ((0.0, 0.0, 0.4), 0.0), "xy": ((0.3, -0.2, 0.0), 0.0), "yaw": ((0.0, 0.0, 0.0), 0.6)}[channel]
    r = response(hovering(af), cmd[0], cmd[1], 3.0)
    flown = r[-1, 1:5]
    assert flown == pytest.approx([gain * c for c in (*cmd[0], cmd[1])], abs=0.01)


def test_a_command_lag_is_a_first_order_step_on_the_setpoint() -> None:
    tau = 0.4
    af = get_airframe("indoor").with_inner_loop(cmd_tau_z_s=tau, cmd_gain_z=0.5)
    veh = hovering(af)
    veh.set_setpoint((0.0, 0.0, 0.6), 0.0)
    period = 1.0 / af.inner_loop.outer_rate_hz
    for k in range(1, 241):
        veh.step(period)
        # The shaped setpoint the velocity loop follows, after each outer-loop update (one per period):
        # the exact first-order response to the gain-scaled step, sampled every period.
        expected = 0.5 * 0.6 * (1.0 - math.exp(-k * period / tau))
        assert veh.inner_loop.shaped_sp[2] == pytest.approx(expected, rel=1e-9, abs=1e-12)
    # The vehicle follows: the velocity lags the shaped setpoint by about the loop's own time constant.
    t = veh.t_s - 0.5
    loop_tau = af.inner_loop.tau_vel_z_s
    lagged = 0.3 * (1.0 - (tau * math.exp(-t / tau) - loop_tau * math.exp(-t / loop_tau)) / (tau - loop_tau))
    assert veh.state.vel_enu_mps[2] == pytest.approx(lagged, abs=0.02)


def test_without_yaw_hold_a_push_on_the_yaw_stays() -> None:
    af = still(get_airframe("indoor"))
    held = hovering(af)
    free = hovering(af.with_inner_loop(yaw_hold=False))
    yaws = {}
    for name, veh in (("held", held), ("free", free)):
        veh.apply_impulse("yaw", 3.0)
        yaws[name] = response(veh, (0.0, 0.0, 0.0), 0.0, 5.0)[:, 5]
    peak = yaws["free"].max()
    assert peak > 0.1
    # The heading hold turns the vehicle back within a second; without it only the rate loop's
    # integrator gives some of the angle back, slowly (over rate_p / rate_i = 3 s on this tune).
    assert np.abs(yaws["held"][120:]).max() < 0.1 * yaws["held"].max()
    assert yaws["free"][-1] > 0.4 * peak
    assert np.all(np.diff(yaws["free"][120:]) <= 0.0)  # still turning back, never past


def test_without_yaw_hold_the_commanded_rate_is_flown() -> None:
    af = still(get_airframe("indoor")).with_inner_loop(yaw_hold=False, cmd_gain_yaw=0.8)
    r = response(hovering(af), (0.0, 0.0, 0.0), 0.5, 3.0)
    assert r[-1, 4] == pytest.approx(0.4, abs=0.01)
    assert np.abs(r[-1, 1:4]).max() < 0.01


def test_the_paper_platform_documents_its_step_response() -> None:
    """The documented tau_* of ``paper`` are its 63 % rise times (delay, lag and loop together) of the
    gain-scaled step, as for the other airframes (tests/test_plant_inner_loop.py measures those)."""
    af = still(get_airframe("paper"))
    p = af.inner_loop
    cases = [((1.0, 0.0, 0.0), 0.0, 1, p.cmd_gain_xy, p.tau_vel_xy_s),
             ((0.0, 0.0, 0.5), 0.0, 3, p.cmd_gain_z, p.tau_vel_z_s),
             ((0.0, 0.0, 0.0), 0.5, 4, p.cmd_gain_yaw, p.tau_yaw_rate_s)]
    for vel, rate, col, gain, tau in cases:
        r = response(hovering(af), vel, rate, 6.0)
        y = r[:, col] / (gain * (rate if col == 4 else max(vel, key=abs)))
        i = int(np.argmax(y >= 1.0 - math.exp(-1.0)))
        t63 = float(r[i - 1, 0] + (1.0 - math.exp(-1.0) - y[i - 1]) / (y[i] - y[i - 1]) * IO_S)
        assert t63 == pytest.approx(tau, rel=0.15), (col, t63, tau)
        assert y[-1] == pytest.approx(1.0, abs=0.03)


# --- the hover wobble -------------------------------------------------------------------------------


def test_the_wobble_is_coloured_noise_with_its_documented_spread_and_correlation_time() -> None:
    wob = HoverWobble(accel_xy_mps2=0.2, accel_z_mps2=0.05, yaw_accel_radps2=0.8, tau_s=0.5)
    mass, izz = 0.55, 7.0e-3
    proc = _Wobble(wob, mass, izz, np.random.default_rng(4))
    dt = 1.0 / 240.0
    f = np.array([proc.advance(dt) for _ in range(240 * 600)])  # 10 min of the process
    std = f.std(axis=0)
    want = np.array([mass * 0.2, mass * 0.2, mass * 0.05, izz * 0.8])
    assert std == pytest.approx(want, rel=0.12)
    lag = round(wob.tau_s / dt)
    for i in range(4):
        x = f[:, i] - f[:, i].mean()
        rho = float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))
        assert rho == pytest.approx(math.exp(-1.0), abs=0.08)
    assert abs(np.corrcoef(f[:, 0], f[:, 2])[0, 1]) < 0.1  # independent components


def test_the_wobble_pushes_a_flying_vehicle_by_its_force_and_never_one_on_the_floor() -> None:
    quiet = still(get_airframe("indoor"))
    shaky = dataclasses.replace(quiet, wobble=HoverWobble(accel_z_mps2=0.3, accel_xy_mps2=0.3, tau_s=5.0))
    a, b = SimVehicle(quiet, seed=9), SimVehicle(shaky, seed=9)
    for veh in (a, b):
        veh.reset((0.0, 0.0, 1.0), 0.0, hovering=True)
    force = np.array(b.wobble_force[:3])
    assert np.abs(force).max() > 0.0
    a.step(IO_S / 8)  # one physics substep: the inner loop has not yet answered the push
    b.step(IO_S / 8)
    dv = b.state.vel_enu_mps - a.state.vel_enu_mps
    assert dv == pytest.approx(force / shaky.mass_kg * IO_S / 8, rel=1e-3, abs=1e-9)
    # On the floor, armed and idling, it does nothing.
    for veh in (a, b):
        veh.reset((0.0, 0.0, 0.0), 0.0)
        veh.arm()
        veh.set_setpoint((0.0, 0.0, 0.0), 0.0)
        veh.step(2.0)
    assert np.array_equal(a.state.pos_enu_m, b.state.pos_enu_m) and b.state.pos_enu_m[2] == 0.0


def test_the_wobble_is_seeded_and_independent_of_the_turbulence_stream() -> None:
    af = dataclasses.replace(get_airframe("indoor"), wobble=HoverWobble(accel_z_mps2=0.05, yaw_accel_radps2=0.1))

    def run(seed: int, turbulence: str) -> np.ndarray:
        veh = hovering(af, seed=seed, settle_s=0.1)
        veh.set_wind(0.0, 0.0, turbulence, None)
        forces = []
        for _ in range(240):
            veh.step(IO_S)
            forces.append(veh.wobble_force)
        return np.array(forces)

    assert np.array_equal(run(3, "none"), run(3, "none"))
    assert np.array_equal(run(3, "none"), run(3, "light"))  # the turbulence draws from its own stream
    assert not np.array_equal(run(3, "none"), run(4, "none"))


def test_wobble_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="wobble.tau_s"):
        HoverWobble(tau_s=0.0)
    with pytest.raises(ValueError, match="cmd_delay_s"):
        get_airframe("indoor").with_inner_loop(cmd_delay_s=-0.1)
    with pytest.raises(ValueError, match="cmd_gain_z"):
        get_airframe("indoor").with_inner_loop(cmd_gain_z=0.0)


# --- the airframe's mocap defaults -------------------------------------------------------------------


def test_an_airframe_with_mocap_defaults_sets_what_sources_leave_out() -> None:
    mocap = get_airframe("paper").mocap
    assert mocap is not None
    default = make_config({"airframe": "paper"})
    (src,) = default.sources
    assert (src.noise_pos_m, src.noise_att_rad, src.latency_s) == (mocap.noise_pos_m, mocap.noise_att_rad,
                                                                   mocap.latency_s)
    given = make_config({"airframe": "paper", "sources": [{"key": "a/pose", "latency_s": 0.02}, {"key": "b/pose"}]})
    assert given.sources[0].latency_s == 0.02 and given.sources[0].noise_att_rad == mocap.noise_att_rad
    assert given.sources[1].latency_s == mocap.latency_s
    assert make_config({"airframe": "paper", "sources": []}).sources == []
    # The other airframes keep SourceConfig's own defaults.
    (plain,) = make_config({"airframe": "indoor"}).sources
    assert (plain.noise_att_rad, plain.latency_s) == (0.002, 0.004)
    with pytest.raises(PlantConfigError, match="airframe"):
        make_config({"airframe": "nope"})
