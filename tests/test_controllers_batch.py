"""controllers.batch: N vehicles x 4 channels in one call give the outputs of N x 4 scalar laws."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pytest

from controllers import (
    CHANNELS,
    ControllerInputError,
    ControllerParamError,
    InvalidTimeStep,
    NonFiniteInput,
    make_law,
)
from controllers.batch import BatchLaw, batch_from_laws, make_batch, wrap_pi
from controllers.law import ChannelLaw

H = 1.0 / 120.0
LAWS = ("hodfc", "pid", "adrc")
TOL = 1e-12

# Per-vehicle parameter sets that exercise several parameter groups (different HOD orders and
# zeros, observer bandwidths), output limits and the derivative weight.
HETERO: dict[str, list[dict[str, dict[str, Any]]]] = {
    "hodfc": [{}, {"z": {"order": 3, "a": 4.0}, "x": {"u_min": -0.3, "u_max": 0.3}},
              {"yaw": {"order": 6, "lam": 40.0}, "y": {"k": [0.02, 0.1, 0.0]}}, {}],
    "pid": [{}, {"z": {"d_weight": 1.0, "u_max": 0.4}}, {"x": {"ki": 0.0}, "yaw": {"tt_s": 0.5}}, {}],
    "adrc": [{}, {"z": {"omega_o": 9.0, "a_ref": 3.0}}, {"x": {"b0": 1.3, "u_min": -0.2}, "y": {"kff": 0.5}}, {}],
}


def _scalar(name: str, overrides: Sequence[Mapping[str, Mapping[str, Any]]]) -> list[list[ChannelLaw]]:
    return [[make_law(name, ch, dict(ov.get(ch, {}))) for ch in CHANNELS] for ov in overrides]


def _signals(k: int, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) references and noisy measurements; the yaw reference ramps through +-pi."""
    t = k * H
    ref = np.empty((n, 4))
    for i in range(n):
        ref[i] = (1.0 + 0.3 * math.sin(0.4 * t + i), wrap_pi_scalar(0.9 * t + i),
                  1.8 * math.sin(0.4 * t + i), 1.8 * math.cos(0.4 * t + i))
    meas = ref + rng.normal(0.0, 0.05, ref.shape)
    meas[:, 1] = [wrap_pi_scalar(v) for v in meas[:, 1]]
    return ref, meas


def wrap_pi_scalar(a: float) -> float:
    return float(wrap_pi(np.array([a]))[0])


def _run_pair(name: str, overrides: Sequence[Mapping[str, Mapping[str, Any]]], ticks: int, seed: int,
              *, masks: bool, jitter: bool) -> float:
    """Drive a batch and its scalar twins with the same inputs; the largest output difference."""
    rng = np.random.default_rng(seed)
    n = len(overrides)
    scalar = _scalar(name, overrides)
    batch = make_batch(name, n, overrides=list(overrides))
    worst = 0.0
    for k in range(ticks):
        ref, meas = _signals(k, n, rng)
        dt: float | np.ndarray = H
        if jitter and k % 7 == 3:
            dt = H + float(rng.uniform(-0.003, 0.003))
        if jitter and k % 11 == 5:
            dt = H + rng.uniform(-0.002, 0.002, n)  # one step length per vehicle
        mask = rng.random(n) > 0.2 if masks else np.ones(n, dtype=bool)
        u_b = batch.update(ref, meas, dt, mask=mask if masks else None)
        u_s = np.empty((n, 4))
        for i in range(n):
            dt_i = float(dt[i]) if isinstance(dt, np.ndarray) else dt
            for j in range(4):
                law = scalar[i][j]
                u_s[i, j] = law.update(ref[i, j], meas[i, j], dt_i) if mask[i] else law.u_applied
        worst = max(worst, float(np.max(np.abs(u_b - u_s))))
        sent = np.clip(u_s, -0.35, 0.35)  # the caller's limits: exercises the anti-windup feedback
        for i in range(n):
            if mask[i]:
                for j in range(4):
                    scalar[i][j].applied(sent[i, j])
        batch.applied(sent, mask=mask if masks else None)
        held = np.array([[law.u_applied for law in row] for row in scalar])
        assert np.max(np.abs(batch.u_applied - held)) <= TOL
    return worst


@pytest.mark.parametrize("name", LAWS)
def test_batch_equals_scalar_laws_default_gains(name: str) -> None:
    assert _run_pair(name, [{}] * 3, 600, seed=1, masks=False, jitter=False) <= TOL


@pytest.mark.parametrize("name", LAWS)
def test_batch_equals_scalar_laws_with_masks_jitter_and_mixed_parameters(name: str) -> None:
    assert _run_pair(name, HETERO[name], 900, seed=2, masks=True, jitter=True) <= TOL


@pytest.mark.parametrize("name", LAWS)
def test_reset_matches_scalar_reset(name: str) -> None:
    rng = np.random.default_rng(3)
    scalar = _scalar(name, [{}, {}])
    batch = make_batch(name, 2)
    for k in range(300):
        ref, meas = _signals(k, 2, rng)
        if k == 150:
            u0 = np.array([[0.1, -0.05, 0.2, 0.0], [0.0, 0.0, 0.0, 0.0]])
            batch.reset(ref, meas, u0=u0, mask=np.array([True, False]))
            for j in range(4):
                scalar[0][j].reset(ref[0, j], meas[0, j], u0=float(u0[0, j]))
        u_b = batch.update(ref, meas, H)
        u_s = np.array([[law.update(ref[i, j], meas[i, j], H) for j, law in enumerate(row)]
                        for i, row in enumerate(scalar)])
        assert np.max(np.abs(u_b - u_s)) <= TOL


@pytest.mark.parametrize("name", LAWS)
def test_refused_input_names_the_loop_and_changes_nothing(name: str) -> None:
    rng = np.random.default_rng(4)
    scalar = _scalar(name, [{}] * 3)
    batch = make_batch(name, 3)
    for k in range(400):
        ref, meas = _signals(k, 3, rng)
        if k == 200:
            bad = meas.copy()
            bad[2, 1] = math.nan
            with pytest.raises(NonFiniteInput, match=r"vehicle 2 channel 'yaw'"):
                batch.update(ref, bad, H)
            assert batch.valid(ref, bad).tolist() == [True, True, False]
            huge = ref.copy()
            huge[0, 3] = 2e6
            with pytest.raises(ControllerInputError, match=r"vehicle 0 channel 'y'.*1e\+06"):
                batch.update(huge, meas, H)
            with pytest.raises(InvalidTimeStep):
                batch.update(ref, meas, 0.0)
            with pytest.raises(NonFiniteInput, match="vehicle 1"):
                batch.update(ref, meas, np.array([H, math.inf, H]))
            with pytest.raises(NonFiniteInput, match="vehicle 0 channel 'z'"):
                batch.applied(np.full((3, 4), math.nan))
            # The bad vehicle masked out, the others go on.
            u_b = batch.update(ref, bad, H, mask=np.array([True, True, False]))
            for i in range(2):
                for j in range(4):
                    assert abs(u_b[i, j] - scalar[i][j].update(ref[i, j], meas[i, j], H)) <= TOL
            assert np.max(np.abs(u_b[2] - [law.u_applied for law in scalar[2]])) <= TOL
            continue
        u_b = batch.update(ref, meas, H)
        u_s = np.array([[law.update(ref[i, j], meas[i, j], H) for j, law in enumerate(row)]
                        for i, row in enumerate(scalar)])
        assert np.max(np.abs(u_b - u_s)) <= TOL


def test_shapes_masks_and_construction_errors() -> None:
    batch = make_batch("hodfc", 2)
    assert batch.shape == (2, 4) and batch.channels == CHANNELS
    with pytest.raises(ControllerInputError, match=r"expected shape \(2, 4\)"):
        batch.update(np.zeros((3, 4)), np.zeros((2, 4)), H)
    with pytest.raises(ControllerInputError, match="2 booleans"):
        batch.update(np.zeros((2, 4)), np.zeros((2, 4)), H, mask=np.array([1, 0]))
    with pytest.raises(ControllerInputError, match="one per vehicle"):
        batch.update(np.zeros((2, 4)), np.zeros((2, 4)), np.array([H, H, H]))
    with pytest.raises(ControllerParamError, match="must be one of"):
        make_batch("lqr", 2)
    with pytest.raises(ControllerParamError, match="3 mappings for 2 vehicles"):
        make_batch("pid", 2, overrides=[{}, {}, {}])
    with pytest.raises(ControllerParamError, match=r"hodfc.lam"):
        make_batch("hodfc", 2, overrides={"z": {"lam": -1.0}})
    mixed = [[make_law("pid", "z")], [make_law("hodfc", "z")]]
    with pytest.raises(ControllerParamError, match="got a hodfc law on vehicle 1"):
        batch_from_laws(mixed)
    with pytest.raises(ControllerParamError, match="same channels"):
        batch_from_laws([[make_law("pid", "z")], [make_law("pid", "x")]])


def test_batch_from_laws_takes_parameters_not_state() -> None:
    used = make_law("pid", "x", {"kp": 1.3})
    for _ in range(50):
        used.update(1.0, 0.0, H)
    batch = batch_from_laws([[used]])
    fresh = make_law("pid", "x", {"kp": 1.3})
    assert isinstance(batch, BatchLaw) and batch.shape == (1, 1)
    u = batch.update(np.array([[1.0]]), np.array([[0.0]]), H)
    assert abs(float(u[0, 0]) - fresh.update(1.0, 0.0, H)) <= TOL


def test_wrap_pi_matches_the_scalar_wrap() -> None:
    from controllers import wrap_pi as scalar_wrap

    values = np.concatenate([np.linspace(-20.0, 20.0, 4001), [math.pi, -math.pi, 0.0, 3 * math.pi]])
    assert np.array_equal(wrap_pi(values), np.array([scalar_wrap(float(v)) for v in values]))
    small = np.linspace(-3.0, 3.0, 101)
    assert np.array_equal(wrap_pi(small), np.array([scalar_wrap(float(v)) for v in small]))
