"""PID: Table 2 gains, integral action, filtered derivative, bumpless reset.

Anti-windup under saturation (against the naive PID that is not told): test_controllers_closed_loop.py.
"""

from __future__ import annotations

import math

import pytest

from controllers import PID, make_law
from controllers.defaults import PAPER_PID

H = 1.0 / 120.0


def test_table2_gains_are_the_defaults() -> None:
    table2 = {"z": (2.0, 0.2, 0.01), "yaw": (1.0, 0.2, 0.05), "x": (0.8, 0.04, 0.18), "y": (0.8, 0.04, 0.18)}
    for ch, gains in table2.items():
        law = make_law("pid", ch)
        assert isinstance(law, PID)
        assert law.gains == gains
    assert dict(PAPER_PID["z"]) == {"kp": 2.0, "ki": 0.2, "kd": 0.01}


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
