"""PID: Table 2 gains, back-calculation anti-windup under saturation, filtered derivative, bumpless reset."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers import PID, make_law
from controllers.defaults import PAPER_PID

H = 1.0 / 120.0


def step_under_limit(law: PID, *, report: bool, limit: float = 0.25, t_end: float = 30.0) -> np.ndarray:
    """2 m step on an integrator with a 0.1 s velocity lag; the caller clips |u| <= limit."""
    p, v, rows = 0.0, 0.0, []
    law.reset(2.0, 0.0)
    u = 0.0
    for k in range(1, int(t_end / H) + 1):
        for _ in range(2):  # exact enough: 240 Hz Euler on a 0.1 s lag
            p += H / 2 * v
            v += H / 2 * (u - v) / 0.1
        u = law.update(2.0, p, H)
        u = min(max(u, -limit), limit)
        if report:
            law.applied(u)
        rows.append((k * H, p, u))
    return np.array(rows)


def test_table2_gains_are_the_defaults() -> None:
    table2 = {"z": (2.0, 0.2, 0.01), "yaw": (1.0, 0.2, 0.05), "x": (0.8, 0.04, 0.18), "y": (0.8, 0.04, 0.18)}
    for ch, gains in table2.items():
        law = make_law("pid", ch)
        assert isinstance(law, PID)
        assert law.gains == gains
    assert dict(PAPER_PID["z"]) == {"kp": 2.0, "ki": 0.2, "kd": 0.01}


def test_back_calculation_prevents_windup_where_a_naive_pid_overshoots() -> None:
    """Same law and gains; the naive one never hears of the saturation (its integrator
    integrates the whole error), the other reports the applied command."""
    good = step_under_limit(PID(2.0, 0.2, 0.01), report=True)
    naive = step_under_limit(PID(2.0, 0.2, 0.01), report=False)
    good_over = good[:, 1].max() - 2.0
    naive_over = naive[:, 1].max() - 2.0
    # measured: overshoot 4 mm vs 0.70 m; within 2 cm from 8.3 s on vs not by 30 s
    assert good_over < 0.02
    assert naive_over > 0.5
    late = good[:, 0] >= 12.0
    assert np.abs(good[late, 1] - 2.0).max() < 0.02
    assert np.abs(naive[late, 1] - 2.0).max() > 0.3


def test_own_output_limits_are_taken_as_applied() -> None:
    """With u_min/u_max set on the law, not calling applied() gives the anti-windup result."""
    own = step_under_limit(PID(2.0, 0.2, 0.01, u_min=-0.25, u_max=0.25), report=False, t_end=10.0)
    reported = step_under_limit(PID(2.0, 0.2, 0.01), report=True, t_end=10.0)
    np.testing.assert_allclose(own, reported, atol=1e-12)
    assert np.abs(own[:, 2]).max() <= 0.25


def test_integral_action_removes_a_constant_disturbance() -> None:
    law = PID(2.0, 0.2, 0.01)
    y = 0.0
    law.reset(1.0, y)
    u = 0.0
    for _ in range(int(60 / H)):
        y += H * (u - 0.15)  # unknown 0.15 m/s drift
        u = law.update(1.0, y, H)
    assert abs(1.0 - y) < 1e-3  # P alone would leave 0.15 / 2 = 7.5 cm
    assert law.diagnostics["i"] == pytest.approx(0.15, rel=0.02)


def test_derivative_is_filtered_and_exact_for_a_ramp() -> None:
    """Measurement y = 0.3 t: D = -kd * 0.3 * (1 - e^{-t/tf}) exactly at every tick (FOH-exact filter)."""
    kd, tf = 0.5, 0.05
    law = PID(0.0, 0.0, kd, tf_s=tf)
    law.reset(0.0, 0.0)
    for k in range(1, 60):
        law.update(0.0, 0.3 * k * H, H)
        t = k * H
        assert law.diagnostics["d"] == pytest.approx(-kd * 0.3 * (1.0 - math.exp(-t / tf)), rel=1e-12)


def test_no_derivative_kick_on_a_reference_step_unless_weighted() -> None:
    on_meas = PID(1.0, 0.0, 0.5)
    on_err = PID(1.0, 0.0, 0.5, d_weight=1.0)
    for law in (on_meas, on_err):
        law.reset(0.0, 0.0)
    assert on_meas.update(1.0, 0.0, H) == pytest.approx(1.0)  # P only
    kicked = on_err.update(1.0, 0.0, H)
    assert kicked == pytest.approx(1.0 + 0.5 * (1.0 - math.exp(-H / 0.02)) / H)


def test_bumpless_reset_continues_from_u0() -> None:
    law = PID(2.0, 0.2, 0.01)
    for _ in range(100):
        law.update(1.0, 0.0, H)  # wind it up
    law.reset(0.5, 0.5, u0=0.3)
    assert law.update(0.5, 0.5, H) == pytest.approx(0.3)
    law.reset(0.5, 0.5)
    assert law.update(0.5, 0.5, H) == 0.0


def test_default_tracking_time_is_astrom_rule() -> None:
    assert PID(2.0, 0.2, 0.01).tt_s == pytest.approx(math.sqrt((2.0 / 0.2) * (0.01 / 2.0)))
    assert PID(2.0, 0.2, 0.0).tt_s == pytest.approx(0.5 * 10.0)
    assert PID(2.0, 0.2, 0.01, tt_s=0.7).tt_s == 0.7
