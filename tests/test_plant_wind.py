"""Wind and Dryden turbulence (plant_sim.wind) alone and acting on the vehicle through drag."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_sim.airframes import AIRFRAME_NAMES, get_airframe
from plant_sim.vehicle import SimVehicle
from plant_sim.wind import TURBULENCE_LEVELS, Wind, dryden_parameters


def test_dryden_parameters_follow_mil_f_8785c_at_10_ft() -> None:
    s_uv, s_w, l_uv, l_w = dryden_parameters("light")
    # W20 = 15 kt: sigma_w = 0.1 W20; sigma_u = sigma_w / (0.177 + 0.000823 h)^0.4; L_u = h / (...)^1.2, h = 10 ft.
    assert s_w == pytest.approx(0.1 * 15 * 0.514444)
    assert s_uv == pytest.approx(s_w / (0.177 + 0.00823) ** 0.4)
    assert (s_uv, s_w, l_uv, l_w) == pytest.approx((1.515, 0.772, 23.05, 3.048), abs=0.005)
    for k, level in ((2.0, "moderate"), (3.0, "severe")):
        s = dryden_parameters(level)
        assert s[:2] == pytest.approx((k * s_uv, k * s_w))
        assert s[2:] == pytest.approx((l_uv, l_w))
    assert dryden_parameters("none")[:2] == (0.0, 0.0)
    with pytest.raises(ValueError, match="none, light, moderate, severe"):
        dryden_parameters("gale")
    assert TURBULENCE_LEVELS == ("none", "light", "moderate", "severe")


def test_steady_wind_blows_toward_its_direction() -> None:
    w = Wind(2.0, 90.0, "none", np.random.default_rng(0))
    assert w.sample(0.01, 0.0) == pytest.approx((0.0, 2.0, 0.0), abs=1e-12)
    w = Wind(3.0, 225.0, "none", np.random.default_rng(0))
    assert w.sample(0.01, 0.0) == pytest.approx((-3.0 / math.sqrt(2), -3.0 / math.sqrt(2), 0.0))


def autocorrelation(x: np.ndarray, lag: int) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))


@pytest.mark.parametrize("level", ["light", "moderate", "severe"])
def test_turbulence_statistics_match_the_level(level: str) -> None:
    speed, direction = 10.0, 30.0
    dt, n = 0.02, 100_000  # 2000 s: ~900 correlation times of u at V = 10 m/s
    wind = Wind(speed, direction, level, np.random.default_rng(11))
    samples = np.array([wind.sample(dt, speed) for _ in range(n)])
    d = math.radians(direction)
    gust = samples - np.array([speed * math.cos(d), speed * math.sin(d), 0.0])
    u = gust[:, 0] * math.cos(d) + gust[:, 1] * math.sin(d)
    v = -gust[:, 0] * math.sin(d) + gust[:, 1] * math.cos(d)
    w = gust[:, 2]
    s_uv, s_w, l_uv, l_w = dryden_parameters(level)
    assert np.std(u) == pytest.approx(s_uv, rel=0.1)
    assert np.std(v) == pytest.approx(s_uv, rel=0.1)
    assert np.std(w) == pytest.approx(s_w, rel=0.1)
    assert abs(np.mean(u)) < 0.2 * s_uv and abs(np.mean(w)) < 0.1 * s_w
    # Correlation at one time scale T = L / V: exp(-1) for the first-order u filter,
    # (1 - 1/2) exp(-1) for the Dryden lateral/vertical shape.
    t_u, t_w = l_uv / speed, l_w / speed
    assert autocorrelation(u, round(t_u / dt)) == pytest.approx(math.exp(-1.0), abs=0.08)
    assert autocorrelation(w, round(t_w / dt)) == pytest.approx(0.5 * math.exp(-1.0), abs=0.05)
    assert abs(np.corrcoef(u, w)[0, 1]) < 0.1


def hovering(name: str = "indoor", seed: int = 0) -> SimVehicle:
    veh = SimVehicle(get_airframe(name), seed=seed)
    veh.reset((0.0, 0.0, 1.0), 0.0, hovering=True)
    veh.step(0.25)
    return veh


@pytest.mark.parametrize("name", AIRFRAME_NAMES)
@pytest.mark.parametrize(("direction_deg", "axis", "sign"), [(0.0, 0, 1.0), (90.0, 1, 1.0), (180.0, 0, -1.0)])
def test_wind_pushes_the_hovering_vehicle_downwind(
    name: str, direction_deg: float, axis: int, sign: float
) -> None:
    veh = hovering(name)
    start = veh.state.pos_enu_m.copy()
    veh.set_setpoint((0.0, 0.0, 0.0), 0.0)
    veh.set_wind(2.0, direction_deg, "none", None)
    peak_v = 0.0
    for _ in range(120):
        veh.step(1.0 / 120.0)
        peak_v = max(peak_v, sign * float(veh.state.vel_enu_mps[axis]))
    # Drifting downwind at first, before the velocity integrator has leaned the vehicle into the wind.
    assert peak_v > 0.1
    veh.step(5.0)
    st = veh.state
    displacement = st.pos_enu_m - start
    assert sign * displacement[axis] > 0.15
    assert abs(displacement[1 - axis]) < 0.01 and abs(displacement[2]) < 0.02
    assert abs(st.vel_enu_mps[axis]) < 0.05  # the integrator has taken the drift out of the velocity
    # Leaning into the wind: the thrust has an upwind component.
    thrust_dir = st.quat_enu_xyzw  # body z in world from the quaternion (x, y, z, w)
    x, y, z, w = thrust_dir
    body_z = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
    assert sign * body_z[axis] < -0.03
    assert veh.wind_enu_mps[axis] == pytest.approx(2.0 * sign, abs=1e-9)


def test_wind_duration_and_clear() -> None:
    veh = hovering()
    veh.set_wind(3.0, 45.0, "light", 1.0)
    (entry,) = veh.active_disturbances
    assert (
        entry["kind"] == "wind"
        and entry["turbulence"] == "light"
        and entry["remaining_s"] == pytest.approx(1.0)
    )
    veh.step(0.5)
    assert np.linalg.norm(veh.wind_enu_mps) > 0.5
    veh.step(0.51)
    assert veh.active_disturbances == [] and veh.wind_enu_mps == (0.0, 0.0, 0.0)
    veh.set_wind(3.0, 45.0, "none", None)
    veh.step(10.0)
    assert veh.active_disturbances[0]["remaining_s"] is None
    veh.clear_disturbances()
    assert veh.active_disturbances == [] and veh.wind_enu_mps == (0.0, 0.0, 0.0)


def test_turbulence_shakes_the_vehicle_more_with_the_level() -> None:
    spread = {}
    for level in ("none", "light", "severe"):
        veh = hovering(seed=3)
        veh.set_wind(1.0, 0.0, level, None)
        vel = []
        for _ in range(4 * 120):
            veh.step(1.0 / 120.0)
            vel.append(veh.state.vel_enu_mps.copy())
        spread[level] = float(np.std(np.array(vel)[120:], axis=0).sum())
    assert spread["none"] < spread["light"] < spread["severe"]
    assert spread["light"] > 5.0 * spread["none"]


def _run(seed: int) -> tuple[np.ndarray, ...]:
    veh = hovering("heavy", seed=seed)
    veh.set_wind(2.0, 60.0, "moderate", None)
    veh.set_setpoint((0.3, -0.2, 0.1), 0.2)
    for _ in range(5 * 120):
        veh.step(1.0 / 120.0)
    st = veh.state
    return st.pos_enu_m, st.vel_enu_mps, st.quat_enu_xyzw, st.omega_body_radps, st.rotor_radps


def test_same_seed_same_flight_different_seed_different_flight() -> None:
    a, b, c = _run(42), _run(42), _run(43)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], c[0])


def test_reset_reseeds_the_turbulence() -> None:
    veh = SimVehicle(get_airframe("indoor"), seed=9)
    runs = []
    for _ in range(2):
        veh.reset((0.0, 0.0, 1.0), 0.0, hovering=True)
        veh.set_wind(1.0, 0.0, "severe", None)
        veh.step(2.0)
        runs.append(veh.state.pos_enu_m)
    assert np.array_equal(runs[0], runs[1])
