"""ADRC: the observer estimates the total disturbance and cancels it, even with a wrong b0.

Tracking toy plants and saturation: tests/test_controllers_closed_loop.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers import ADRC, make_law
from controllers.defaults import DEFAULT_ADRC

H = 1.0 / 120.0


def test_defaults() -> None:
    for ch in ("z", "yaw", "x", "y"):
        assert DEFAULT_ADRC[ch] == {"omega_o": 6.0, "omega_c": 1.5, "b0": 1.0}
        assert make_law("adrc", ch).params["omega_o"] == 6.0


def test_observer_estimates_a_constant_disturbance_and_cancels_it() -> None:
    """Plant dy/dt = 1.0 u + 0.4 (unknown drift); ESO z2 -> 0.4 and the error -> 0."""
    law = ADRC(omega_o=6.0, omega_c=1.5)
    y, u = 0.0, 0.0
    law.reset(1.0, y)
    for _ in range(int(20 / H)):
        y += H * (u + 0.4)
        u = law.update(1.0, y, H)
    assert law.diagnostics["z2"] == pytest.approx(0.4, rel=1e-3)
    assert abs(1.0 - y) < 1e-4
    assert u == pytest.approx(-0.4, rel=1e-3)


def test_wrong_b0_only_slows_it_down() -> None:
    """b0 = 1 on a plant whose true gain is 1.8: still converges (the gain error is part of f)."""
    law = ADRC(omega_o=6.0, omega_c=1.5, b0=1.0)
    y, v, u = 0.0, 0.0, 0.0
    law.reset(0.5, y)
    errs = []
    for k in range(1, int(30 / H) + 1):
        for _ in range(2):
            y += H / 2 * v
            v += H / 2 * (1.8 * u - v) / 0.2
        ref = 0.5 + 0.3 * math.sin(0.4 * k * H)
        u = law.update(ref, y, H)
        errs.append(ref - y)
    late = np.abs(np.array(errs[int(10 / H) :]))
    assert late.max() < 0.008  # measured 0.0051


def test_reset_u0_is_bumpless() -> None:
    law = make_law("adrc", "x")
    law.reset(1.0, 1.0, u0=-0.2)
    assert law.update(1.0, 1.0, H) == pytest.approx(-0.2)
