"""MAE, IAE, ITAE (eqs. 26-28) and the planar error against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers import NonFiniteInput, metrics


def test_hand_computed_fixed_rate() -> None:
    err = [1.0, -2.0, 3.0, -4.0]
    t = [0.0, 0.5, 1.0, 1.5]
    assert metrics.mae(err) == 2.5  # (1 + 2 + 3 + 4) / 4
    assert metrics.iae(err, 0.5) == 5.0  # (1 + 2 + 3 + 4) * 0.5
    assert metrics.itae(t, err, 0.5) == 5.0  # (0*1 + 0.5*2 + 1*3 + 1.5*4) * 0.5
    assert metrics.summary(t, err, 0.5) == {"mae": 2.5, "iae": 5.0, "itae": 5.0}


def test_hand_computed_per_sample_steps() -> None:
    err = np.array([1.0, -2.0, 3.0, -4.0])
    dt = np.array([0.1, 0.2, 0.3, 0.4])
    t = np.array([0.0, 0.1, 0.3, 0.6])
    assert metrics.iae(err, dt) == pytest.approx(0.1 + 0.4 + 0.9 + 1.6)
    assert metrics.itae(t, err, dt) == pytest.approx(0.0 + 0.1 * 2 * 0.2 + 0.3 * 3 * 0.3 + 0.6 * 4 * 0.4)


def test_constant_error_at_120_hz_approaches_the_integrals() -> None:
    rate = 120.0
    t = np.arange(240) / rate  # 2 s
    e = np.full(t.size, 0.1)
    assert metrics.iae(e, 1 / rate) == pytest.approx(0.2)  # ∫0^2 0.1 dt
    # left rectangle sum of ∫0^2 0.1 t dt = 0.2: 0.1 * dt^2 * sum(i) = 0.1 * 239*240/2 / 120^2
    assert metrics.itae(t, e, 1 / rate) == pytest.approx(0.1 * 239 * 240 / 2 / rate**2)
    assert metrics.itae(t, e, 1 / rate) == pytest.approx(0.2, rel=0.005)


def test_planar_is_the_distance() -> None:
    np.testing.assert_array_equal(metrics.planar([3.0, 0.0, -1.0], [4.0, 2.0, 0.0]), [5.0, 2.0, 1.0])
    d = metrics.planar([0.03, -0.04], [0.04, 0.03])
    assert metrics.mae(d) == pytest.approx(0.05)


def test_refusals() -> None:
    with pytest.raises(NonFiniteInput, match="1 NaN/inf"):
        metrics.mae([0.1, math.nan])
    with pytest.raises(ValueError, match="empty"):
        metrics.mae([])
    assert metrics.iae([], 0.01) == 0.0
    with pytest.raises(ValueError, match="3 values for 2 samples"):
        metrics.iae([1.0, 2.0], [0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match="t_s has 1 values for 2"):
        metrics.itae([0.0], [1.0, 2.0], 0.1)
    with pytest.raises(ValueError, match="> 0"):
        metrics.iae([1.0], 0.0)
    with pytest.raises(ValueError, match="ex has 2 samples, ey 1"):
        metrics.planar([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="one-dimensional"):
        metrics.mae([[1.0, 2.0]])
