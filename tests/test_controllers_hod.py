"""HOD (eqs. 6-15): gains, stability, accuracy at 120 Hz, restraint, discrete vs continuous, FOH vs ZOH.

The accuracy tolerances are the figures this implementation measured (noted beside each)
with about 1.5x margin; the discrete-vs-continuous tolerance is the first-order-hold
interpolation error predicted from theory, so a wrong discretisation cannot hide in it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from controllers import HOD, ControllerParamError, InvalidTimeStep, NonFiniteInput, hod_gains
from controllers.hod import Hold, restraint

RATE_HZ = 120.0
H = 1.0 / RATE_HZ
T_SETTLED = 10.0  # s: the slow HOD modes (near -0.67 a) have died out by then for a >= 2


def _run(hod: HOD, z: np.ndarray, dts: np.ndarray) -> np.ndarray:
    hod.reset(float(z[0]))
    return np.array([hod.update(float(z[k]), float(dts[k - 1])) for k in range(1, len(z))])


def _errors(
    a: float, offset: float, amp: float, noise_m: float = 0.0, hold: Hold = "foh"
) -> tuple[float, ...]:
    """RMS and max error of zdot_hat, zddot_hat on offset + amp sin(0.4 t), 40 s at 120 Hz, t > 10 s."""
    rng = np.random.default_rng(20240501)
    t = np.arange(int(40.0 * RATE_HZ) + 1) * H
    z = offset + amp * np.sin(0.4 * t) + noise_m * rng.standard_normal(t.size)
    zd = 0.4 * amp * np.cos(0.4 * t)
    zdd = -0.16 * amp * np.sin(0.4 * t)
    est = _run(HOD(a=a, hold=hold), z, np.full(t.size - 1, H))
    keep = t[1:] >= T_SETTLED
    e1 = est[keep, 1] - zd[1:][keep]
    e2 = est[keep, 2] - zdd[1:][keep]
    return _rms(e1), float(np.abs(e1).max()), _rms(e2), float(np.abs(e2).max())


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e**2)))


# --- gains and stability -----------------------------------------------------------------


def test_gains_match_eq12_and_eq13_for_a3() -> None:
    hod = HOD(a=3.0, order=5, beta=100.0)
    big_l = 5**5 * 3.0 / 4**4  # eq. (12)
    assert big_l == pytest.approx(36.6, abs=0.05)  # the paper's "L ≈ 36.6"
    # eq. (13): l_i = L C(4, i-1) 3^(i-1) = L * [1, 4*3, 6*9, 4*27, 81]
    expected = big_l * np.array([1.0, 12.0, 54.0, 108.0, 81.0])
    np.testing.assert_allclose(hod.gains, expected, rtol=1e-14)
    np.testing.assert_allclose(hod.gains, [36.62109375, 439.453125, 1977.5390625, 3955.078125, 2966.30859375])


@pytest.mark.parametrize("order", [3, 4, 5, 6])
@pytest.mark.parametrize("a", [2.0, 3.0, 5.0, 7.0, 12.5, 20.0, 30.0])
def test_double_root_at_breakaway_and_hurwitz(a: float, order: int) -> None:
    gains = hod_gains(a, order)
    poly = np.concatenate([[1.0], gains])  # s^n0 + l1 s^(n0-1) + ... + l_n0
    s0 = -order * a
    scale = np.abs(poly) @ np.abs(s0) ** np.arange(order, -1, -1)
    # A double root at -n0 a: the polynomial and its derivative both vanish there.
    assert abs(np.polyval(poly, s0)) < 1e-12 * scale
    assert abs(np.polyval(np.polyder(poly), s0)) < 1e-12 * scale / abs(s0)
    roots = np.roots(poly)
    assert np.all(roots.real < 0.0), roots
    # The open-loop zeros are all at -a (eq. 10): l_i = L C(n0-1, i-1) a^(i-1).
    np.testing.assert_allclose(np.poly(np.full(order - 1, -a)) * gains[0], gains, rtol=1e-12)


@pytest.mark.parametrize("a", [2.0, 5.0, 30.0, 100.0])
def test_stable_for_any_step_length(a: float) -> None:
    """Exact discretisation: from a bad start, any mix of step lengths decays to the input."""
    rng = np.random.default_rng(7)
    hod = HOD(a=a)
    hod.reset(-3.0)
    for _ in range(3000):
        out = hod.update(1.0, float(rng.choice([H / 4, H, 3 * H, 0.05, 0.5])))
        assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out, [1.0, 0.0, 0.0], atol=1e-6)  # roundoff: l2 = 4.9e5 at a = 100
    # x_i carries a^(i-1) (x_5 ~ 1e8 * metres at a = 100): compare in that scale
    np.testing.assert_allclose(hod.state / a ** np.arange(5), [1.0, 0.0, 0.0, 0.0, 0.0], atol=1e-12)


# --- accuracy at 120 Hz ------------------------------------------------------------------

# Measured (RMS zdot, max zdot, RMS zddot, max zddot) after 10 s, noise-free, 120 Hz:
#   sin(0.4 t):           a=3: 2.5e-5, 3.5e-5, 3.2e-4, 4.5e-4   a=5: 4.0e-5, 5.7e-5, 8.1e-4, 1.1e-3
#                         a=7: 5.6e-5, 7.9e-5, 1.6e-3, 2.2e-3
#   1 + 0.3 sin(0.4 t):   a=3: 7.5e-6, 1.1e-5, 9.7e-5, 1.4e-4   a=5: 1.2e-5, 1.7e-5, 2.4e-4, 3.4e-4
#                         a=7: 1.7e-5, 2.4e-5, 4.7e-4, 6.6e-4
# (m/s and m/s^2, against amplitudes 0.4 / 0.16 and 0.12 / 0.048). What is left is the
# linear interpolation of the input, ~ l1 dt^2/12 |zddot| for zdot.
CLEAN_TOLERANCES = {
    (3.0, 0.0, 1.0): (4e-5, 6e-5, 5e-4, 7e-4),
    (5.0, 0.0, 1.0): (6e-5, 9e-5, 1.2e-3, 1.7e-3),
    (7.0, 0.0, 1.0): (9e-5, 1.2e-4, 2.4e-3, 3.3e-3),
    (3.0, 1.0, 0.3): (1.2e-5, 1.6e-5, 1.5e-4, 2.1e-4),
    (5.0, 1.0, 0.3): (1.8e-5, 2.6e-5, 3.6e-4, 5.1e-4),
    (7.0, 1.0, 0.3): (2.6e-5, 3.6e-5, 7.1e-4, 1.0e-3),
}


@pytest.mark.parametrize(("a", "offset", "amp"), list(CLEAN_TOLERANCES))
def test_accuracy_noise_free(a: float, offset: float, amp: float) -> None:
    got = _errors(a, offset, amp)
    tol = CLEAN_TOLERANCES[(a, offset, amp)]
    assert all(g <= t for g, t in zip(got, tol, strict=True)), (got, tol)


# Measured on 1 + 0.3 sin(0.4 t) + 0.5 mm white noise (seeded), after 10 s:
#   a=3: RMS zdot 0.018, max 0.056; RMS zddot 0.21, max 0.70
#   a=5: RMS zdot 0.028, max 0.097; RMS zddot 0.56, max 2.0
#   a=7: RMS zdot 0.038, max 0.13;  RMS zddot 1.06, max 3.8
# Noise dominates: zdot_hat feeds z through with gain l1 (= 36.6, 61, 85), so its noise is
# about l1 * 0.5 mm; zddot_hat's gain l2 (439, 1221, 2393) makes the second derivative of a
# 0.5 mm-noisy 120 Hz signal unusable beyond a few rad/s of bandwidth, which is why Table 1
# puts k3 = 0 on height and yaw.
NOISY_TOLERANCES = {
    3.0: (0.027, 0.085, 0.32, 1.05),
    5.0: (0.043, 0.15, 0.85, 3.0),
    7.0: (0.058, 0.2, 1.6, 5.7),
}


@pytest.mark.parametrize("a", list(NOISY_TOLERANCES))
def test_accuracy_with_half_millimetre_noise(a: float) -> None:
    got = _errors(a, 1.0, 0.3, noise_m=0.5e-3)
    tol = NOISY_TOLERANCES[a]
    assert all(g <= t for g, t in zip(got, tol, strict=True)), (got, tol)
    # and the noise floor is what the direct feed-through predicts: l1 * sigma within a factor 1.5
    assert got[0] == pytest.approx(HOD(a).gains[0] * 0.5e-3, rel=0.5)


def test_foh_beats_zoh_by_three_orders_of_magnitude() -> None:
    """z = 1 + 0.3 sin(0.4 t) at a = 5: ZOH lags half a sample."""
    foh = _errors(5.0, 1.0, 0.3, hold="foh")
    zoh = _errors(5.0, 1.0, 0.3, hold="zoh")
    # measured: RMS zdot error FOH 1.2e-5 m/s, ZOH 2.3e-2 m/s (ratio ~1900);
    #           RMS zddot error FOH 2.4e-4 m/s^2, ZOH 0.46 m/s^2 (ratio ~1900)
    assert zoh[0] / foh[0] > 1000.0
    assert zoh[2] / foh[2] > 1000.0
    # The ZOH error is the predicted half-sample lag through the feed-through: l1 * 0.12 * dt/2 peak.
    l1 = HOD(5.0).gains[0]
    assert zoh[1] == pytest.approx(l1 * 0.12 * H / 2, rel=0.2)


def test_jittery_step_lengths_keep_accuracy_and_bound_the_cache() -> None:
    rng = np.random.default_rng(11)
    dts = H * (1.0 + 0.3 * (2.0 * rng.random(4800) - 1.0))
    t = np.concatenate([[0.0], np.cumsum(dts)])
    z = 1.0 + 0.3 * np.sin(0.4 * t)
    hod = HOD(a=5.0)
    est = _run(hod, z, dts)
    keep = t[1:] >= T_SETTLED
    err = np.abs(est[keep, 1] - 0.12 * np.cos(0.4 * t[1:][keep]))
    assert err.max() < 4e-5  # measured 2.7e-5 (fixed dt: 1.7e-5; the worst dt is 1.3 H)
    assert hod.cached_steps == 256  # 4800 distinct step lengths, LRU-bounded cache


# --- restraint (eq. 15): no peaking at start ---------------------------------------------


@pytest.mark.parametrize("a", [2.0, 3.0, 5.0, 7.0, 30.0])
def test_restraint_stops_the_start_up_peak(a: float) -> None:
    def first_peak(beta: float) -> float:
        hod = HOD(a=a, beta=beta)
        hod.reset(0.0)
        return max(abs(float(hod.update(1.0, H)[1])) for _ in range(12))  # 1 m step, first 0.1 s

    restrained = first_peak(100.0)
    unrestrained = first_peak(1e6)  # sigma ~ 1 from the first sample
    # measured restrained peaks 1.84, 1.33, 1.20, 1.32, 0.50 m/s; unrestrained 23, 33, 52, 68, 143 m/s
    assert restrained < 2.0
    assert unrestrained > 10.0 * restrained


def test_restraint_functions() -> None:
    assert restraint(0.0, 100.0, 1) == 0.0
    assert restraint(0.1, 100.0, 1) == pytest.approx((1 - math.exp(-1.0)) / (1 + math.exp(-1.0)))
    assert restraint(0.3, 100.0, 2) == pytest.approx((1 - math.exp(-0.81)) / (1 + math.exp(-0.81)))
    assert restraint(2.0, 100.0, 2) == pytest.approx(1.0, abs=1e-12)


# --- discrete vs continuous --------------------------------------------------------------


def _chirp(t: np.ndarray | float, dur_s: float) -> np.ndarray:
    """0.2 m chirp sweeping 0.05 Hz -> 1 Hz over dur_s."""
    amp, f0, f1 = 0.2, 0.05, 1.0
    tt = np.asarray(t)
    return amp * np.sin(2.0 * np.pi * (f0 * tt + (f1 - f0) * tt**2 / (2.0 * dur_s)))


@pytest.mark.parametrize(
    ("a", "jitter", "dur_s"), [(2.0, 0.0, 20.0), (5.0, 0.0, 20.0), (5.0, 0.3, 20.0), (30.0, 0.3, 5.0)]
)
def test_discrete_matches_continuous_on_a_chirp(a: float, jitter: float, dur_s: float) -> None:
    """eq. (6) integrated by DOP853 on the true chirp vs the discrete HOD fed its samples.

    The only expected difference is the FOH's linear interpolation of the input, whose mean
    over a step is dt^2/12 zddot: through the feed-through gains that predicts at most
    [1, l1, l2] * dt_max^2 / 12 * max|zddot| for [z_hat, zdot_hat, zddot_hat]. Measured at
    a = 5, fixed dt: 4.5e-5 m, 2.7e-3 m/s, 5.7e-2 m/s^2, i.e. 0.98-1.0 of the prediction
    (worst over the cases here: 1.2 of it). The ODE solver's own error (rtol 1e-9) is below
    1e-7 of these. The a = 30 case is shorter only because the explicit solver is slow there.
    """
    rng = np.random.default_rng(3)
    n = int(dur_s * RATE_HZ)
    dts = H * (1.0 + jitter * (2.0 * rng.random(n) - 1.0))
    tk = np.concatenate([[0.0], np.cumsum(dts)])
    gains = hod_gains(a)
    a_mat = np.diag(np.ones(4), 1)
    a_mat[:, 0] -= gains

    def rhs(t: float, x: np.ndarray) -> np.ndarray:
        out: np.ndarray = a_mat @ x + gains * float(_chirp(t, dur_s))
        return out

    # atol per state in its natural scale (x_i ~ a^(i-1) * metres)
    sol = solve_ivp(
        rhs, (0.0, tk[-1]), np.zeros(5), method="DOP853", t_eval=tk, rtol=1e-9, atol=1e-11 * a ** np.arange(5)
    )
    assert sol.success
    x = sol.y.T
    z = _chirp(tk, dur_s)
    s1 = np.array([restraint(t, 100.0, 1) for t in tk])
    s2 = np.array([restraint(t, 100.0, 2) for t in tk])
    cont = np.stack(
        [x[:, 0], (x[:, 1] + gains[0] * (z - x[:, 0])) * s1, (x[:, 2] + gains[1] * (z - x[:, 0])) * s2],
        axis=1,
    )
    disc = _run(HOD(a=a), z, dts)
    zdd_max = 0.2 * (2.0 * np.pi * 1.0) ** 2
    bound = 1.5 * dts.max() ** 2 / 12.0 * zdd_max * np.array([1.0, gains[0], gains[1]])
    diff = np.abs(disc - cont[1:]).max(axis=0)
    assert np.all(diff <= bound), (diff, bound)
    # and the agreement is not vacuous: the signals are much larger than the bound
    assert np.all(np.abs(cont[1:]).max(axis=0)[:2] > 10.0 * bound[:2])


# --- interface details -------------------------------------------------------------------


def test_first_update_without_reset_starts_at_rest() -> None:
    hod = HOD(a=5.0)
    out = hod.update(2.5, H)
    np.testing.assert_allclose(out, [2.5, 0.0, 0.0], atol=1e-12)
    assert hod.time_s == pytest.approx(H)


def test_refused_inputs_leave_the_state_untouched() -> None:
    a, b = HOD(a=5.0), HOD(a=5.0)
    for hod in (a, b):
        hod.reset(0.0)
    for k in range(1, 50):
        z = math.sin(0.4 * k * H)
        a.update(z, H)
        b.update(z, H)
        if k == 20:
            with pytest.raises(NonFiniteInput):
                a.update(math.nan, H)
            with pytest.raises(NonFiniteInput):
                a.update(0.0, math.inf)
            with pytest.raises(InvalidTimeStep):
                a.update(0.0, 0.0)
            with pytest.raises(InvalidTimeStep):
                a.update(0.0, -H)
    np.testing.assert_array_equal(a.update(0.1, H), b.update(0.1, H))


def test_twin_shares_the_cache_but_not_the_state() -> None:
    a = HOD(a=7.0)
    b = a.twin()
    a.reset(1.0)
    b.reset(-1.0)
    a.update(1.0, H)
    b.update(-1.0, H)
    assert a.cached_steps == b.cached_steps == 1
    assert a.state[0] == pytest.approx(1.0) and b.state[0] == pytest.approx(-1.0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"a": -1.0}, "hod.a = -1: must be in (0, 100] (the paper uses 2..30)"),
        ({"a": 0.0}, "hod.a = 0: must be in (0, 100]"),
        ({"a": math.nan}, "hod.a = nan"),
        ({"order": 2}, "hod.order = 2: must be an integer in [3, 10]"),
        ({"beta": 0.0}, "hod.beta = 0: must be in (0, 1000000]"),
        ({"hold": "cubic"}, "hod.hold = 'cubic': must be 'foh' or 'zoh'"),
    ],
)
def test_parameter_errors_name_key_value_and_range(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ControllerParamError) as info:
        HOD(**kwargs)  # type: ignore[arg-type]
    assert str(info.value).startswith(message)
    assert isinstance(info.value, ValueError)
