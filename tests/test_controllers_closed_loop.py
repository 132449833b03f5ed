"""The laws in closed loop with toy plants they never see, at 120 Hz with 0.5 mm measurement noise.

Each plant is a "speed command -> position" channel like the paper's semi-autopilot, but with
what a real one adds and the laws are not told about:

* ``drift``: a double integrator driven through a velocity-command inner loop of unknown
  gain kv (1/s), plus an unknown state- and time-dependent acceleration
  f(p, v, t) = 0.5 + 0.4 sin p - 0.3 v|v| + 0.2 sin 1.3t; the step disturbance adds 1 m/s^2.
* ``lag``: a first-order velocity lag (time constant tau) with unknown gain g; the step
  disturbance is a 0.3 m/s drift (wind) on the position.

Every law runs with its channel defaults (for HODFC Table 1's height gains) on every plant,
tracks 1 + 0.5 sin(0.4 t) from rest at 0 and gets the step disturbance at t = 16 s.
The tolerances are the measured figures (noted) with margin; the pattern asserted beyond
the numbers is model independence: the error after the disturbance returns to the
tracking level without any change of gains.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from controllers import ChannelLaw, make_law

H = 1.0 / 120.0
SUBSTEPS = 2
T_END = 32.0
T_DIST = 16.0

Deriv = Callable[[float, float, float, float, float], tuple[float, float]]


def drift_plant(kv: float) -> Deriv:
    def f(t: float, p: float, v: float, u: float, d: float) -> tuple[float, float]:
        acc = kv * (u - v) + 0.5 + 0.4 * math.sin(p) - 0.3 * v * abs(v) + 0.2 * math.sin(1.3 * t) + d
        return v, acc

    return f


def lag_plant(gain: float, tau_s: float) -> Deriv:
    def f(t: float, p: float, v: float, u: float, d: float) -> tuple[float, float]:
        return v + d, (gain * u - v) / tau_s

    return f


PLANTS: dict[str, tuple[Deriv, float]] = {
    "drift kv=5": (drift_plant(5.0), 1.0),
    "drift kv=2": (drift_plant(2.0), 1.0),
    "lag g=0.6 tau=0.3": (lag_plant(0.6, 0.3), 0.3),
    "lag g=1.5 tau=0.3": (lag_plant(1.5, 0.3), 0.3),
    "lag g=1 tau=0.1": (lag_plant(1.0, 0.1), 0.3),
}


def reference(t: float) -> float:
    return 1.0 + 0.5 * math.sin(0.4 * t)


def simulate(
    law: ChannelLaw,
    plant: Deriv,
    d_step: float,
    *,
    ref: Callable[[float], float] = reference,
    t_end: float = T_END,
    u_limit: float | None = None,
    report_applied: bool = True,
    seed: int = 0,
) -> np.ndarray:
    """Rows (t, y_ref - y_true, u_applied) per tick; RK4 plant at 240 Hz, command held over the tick."""
    rng = np.random.default_rng(seed)
    noise = 0.5e-3 * rng.standard_normal(int(round(t_end / H)) + 1)
    p, v, u, t = 0.0, 0.0, 0.0, 0.0
    law.reset(ref(0.0), 0.0)
    rows = []
    hs = H / SUBSTEPS
    for k in range(1, int(round(t_end / H)) + 1):
        d = d_step if t >= T_DIST else 0.0
        for _ in range(SUBSTEPS):
            k1 = plant(t, p, v, u, d)
            k2 = plant(t + hs / 2, p + hs / 2 * k1[0], v + hs / 2 * k1[1], u, d)
            k3 = plant(t + hs / 2, p + hs / 2 * k2[0], v + hs / 2 * k2[1], u, d)
            k4 = plant(t + hs, p + hs * k3[0], v + hs * k3[1], u, d)
            p += hs / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            v += hs / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            t += hs
        t = k * H
        u = law.update(ref(t), p + float(noise[k]), H)
        assert math.isfinite(u)
        if u_limit is not None:
            u = min(max(u, -u_limit), u_limit)
            if report_applied:
                law.applied(u)
        rows.append((t, ref(t) - p, u))
    return np.array(rows)


def figures(rows: np.ndarray) -> tuple[float, float, float]:
    """(max |e| tracking 8-16 s, max |e| after the disturbance, max |e| 26-32 s)."""
    t, e = rows[:, 0], np.abs(rows[:, 1])
    return float(e[(t >= 8) & (t < T_DIST)].max()), float(e[t >= T_DIST].max()), float(e[t >= 26].max())


# Measured (track, peak after the disturbance, recovered), m. HODFC on every plant (the
# paper's claim); ADRC and PID on a few, as references. For scale: the reference moves at
# up to 0.2 m/s; HODFC's error is the lag its Table 1 gains allow (|s^2/(1.2 s^2 + 3.1 s
# + 1.5)| * 0.5 m = 0.044 m at 0.4 rad/s on a pure integrator), ADRC's is smaller because it
# feeds the reference rate forward with gain 1.
MEASURED = {
    ("hodfc", "drift kv=5"): (0.065, 0.069, 0.063),
    ("hodfc", "drift kv=2"): (0.103, 0.185, 0.110),
    ("hodfc", "lag g=0.6 tau=0.3"): (0.085, 0.147, 0.085),
    ("hodfc", "lag g=1.5 tau=0.3"): (0.032, 0.075, 0.031),
    ("hodfc", "lag g=1 tau=0.1"): (0.048, 0.073, 0.048),
    ("adrc", "drift kv=5"): (0.014, 0.058, 0.013),
    ("adrc", "drift kv=2"): (0.132, 0.156, 0.051),
    ("adrc", "lag g=0.6 tau=0.3"): (0.015, 0.148, 0.014),
    ("pid", "drift kv=5"): (0.161, 0.180, 0.108),
    ("pid", "lag g=0.6 tau=0.3"): (0.214, 0.315, 0.197),
}


@pytest.mark.parametrize(("law_name", "plant_name"), list(MEASURED))
def test_tracks_a_sine_and_rejects_a_step_disturbance(law_name: str, plant_name: str) -> None:
    plant, d_step = PLANTS[plant_name]
    rows = simulate(make_law(law_name, "z"), plant, d_step)
    track, peak, recovered = figures(rows)
    m_track, m_peak, m_rec = MEASURED[(law_name, plant_name)]
    assert track <= 1.3 * m_track + 2e-3, (track, m_track)
    assert peak <= 1.3 * m_peak + 2e-3, (peak, m_peak)
    assert recovered <= 1.3 * m_rec + 2e-3, (recovered, m_rec)


@pytest.mark.parametrize("plant_name", list(PLANTS))
def test_hodfc_is_model_independent(plant_name: str) -> None:
    """10 s after the step disturbance HODFC's error is what it is without any disturbance
    (same window, same noise), on every plant, with Table 1's height gains unchanged."""
    plant, d_step = PLANTS[plant_name]
    recovered = figures(simulate(make_law("hodfc", "z"), plant, d_step))[2]
    calm = figures(simulate(make_law("hodfc", "z"), plant, 0.0))[2]
    assert recovered <= 1.1 * calm + 2e-3, (recovered, calm)


# --- saturation: the applied command is what keeps the integrating parts from winding up ---

# Measured on a 2 m height step, integrator + 0.1 s lag, caller clipping |u| <= 0.25 m/s:
# (overshoot, max |e| after 12 s) in m, with the clipped command reported / not reported.
# Not reported, each law believes the plant got the unlimited command: HODFC's filter and
# PID's integrator integrate what never happened, ADRC's observer mistakes the missing
# command for a disturbance.
SATURATED_STEP = {
    "hodfc": ((0.000, 0.012), (1.027, 1.027)),
    "pid": ((0.004, 0.004), (0.704, 0.678)),
    "adrc": ((0.000, 0.000), (1.647, 1.647)),
}


def saturated_step(law: ChannelLaw, *, report: bool, u_limit: float | None = 0.25) -> np.ndarray:
    return simulate(
        law, lag_plant(1.0, 0.1), 0.0, ref=lambda t: 2.0, t_end=25.0, u_limit=u_limit, report_applied=report
    )


def overshoot_and_late_error(rows: np.ndarray) -> tuple[float, float]:
    t, e = rows[:, 0], rows[:, 1]  # e = 2 m - position
    return float(-e.min()), float(np.abs(e[t >= 12.0]).max())


@pytest.mark.parametrize("law_name", list(SATURATED_STEP))
def test_reporting_the_applied_command_prevents_windup(law_name: str) -> None:
    (good_over, good_late), (naive_over, naive_late) = SATURATED_STEP[law_name]
    over, late = overshoot_and_late_error(saturated_step(make_law(law_name, "z"), report=True))
    assert over <= good_over + 0.01 and late <= 1.3 * good_late + 0.005, (over, late)
    over, late = overshoot_and_late_error(saturated_step(make_law(law_name, "z"), report=False))
    assert over >= 0.7 * naive_over and late >= 0.7 * naive_late, (over, late)


def test_a_laws_own_limits_count_as_applied() -> None:
    """With u_min/u_max set on the law, not calling applied() is the same as reporting."""
    own = saturated_step(make_law("pid", "z", {"u_min": -0.25, "u_max": 0.25}), report=False, u_limit=None)
    reported = saturated_step(make_law("pid", "z"), report=True)
    np.testing.assert_array_equal(own, reported)
    assert np.abs(own[:, 2]).max() == 0.25
