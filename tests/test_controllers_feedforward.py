"""The two-degree-of-freedom laws: the reference feed-forward (``kff``) and the reference restart.

The plant is what a semi-autopilot makes of each channel: the command is a speed, followed through a
first-order lag (``tau_s``), integrated exactly between ticks (zero-order hold) at 120 Hz.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers import CHANNELS, HOD, make_law
from controllers.batch import make_batch
from controllers.law import ChannelLaw

H = 1.0 / 120.0


class LaggedIntegrator:
    """dv/dt = (u - v) / tau, dy/dt = v; exact for u held over each tick."""

    def __init__(self, y0: float, tau_s: float) -> None:
        self.y, self.v, self.tau = y0, 0.0, tau_s

    def step(self, u: float, h: float = H) -> float:
        a = math.exp(-h / self.tau)
        # y(h) = y + u h + (v - u) tau (1 - a); v(h) = u + (v - u) a
        self.y += u * h + (self.v - u) * self.tau * (1.0 - a)
        self.v = u + (self.v - u) * a
        return self.y


def _fly(law: ChannelLaw, ref, rate, y0: float, seconds: float, tau_s: float = 0.05,
         restart_at: float | None = None, give_rate: bool = True,
         u_max: float = math.inf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, y, u) of ``law`` flying ``ref(t)`` (its rate ``rate(t)``, given to the law with
    ``give_rate``) on the lagged integrator, the command limited to ``u_max`` as a caller does."""
    plant = LaggedIntegrator(y0, tau_s)
    n = round(seconds / H)
    t = np.arange(n) * H
    ys, us = np.empty(n), np.empty(n)
    law.reset(ref(0.0), y0, ref_rate=rate(0.0))
    for k, tk in enumerate(t):
        if restart_at is not None and abs(tk - restart_at) < H / 2:
            law.restart_reference(ref(tk), ref_rate=rate(tk))
        ys[k] = plant.y
        u = law.update(ref(tk), plant.y, H, ref_rate=rate(tk) if give_rate else None)
        us[k] = max(-u_max, min(u_max, u))
        law.applied(us[k])
        plant.step(us[k])
    return t, ys, us


def _sine(t: float) -> float:
    return 1.0 + 0.3 * math.sin(0.4 * t)


def _sine_rate(t: float) -> float:
    return 0.12 * math.cos(0.4 * t)


@pytest.mark.parametrize("name", ["hodfc", "pid", "adrc"])
def test_feedforward_takes_away_the_tracking_lag(name: str) -> None:
    """On a sine the paper's HODFC and PID lag the reference; with kff = 1 the error shrinks more than
    tenfold. ADRC has had a feed-forward all along: kff = 0 switches it off."""
    err = {}
    for kff in (0.0, 1.0):
        law = make_law(name, "z", {"kff": kff})
        t, y, _ = _fly(law, _sine, _sine_rate, 1.0, 40.0)
        late = t > 20.0
        err[kff] = float(np.mean(np.abs(np.array([_sine(v) for v in t[late]]) - y[late])))
    assert err[1.0] < err[0.0] / 10.0, err


def test_hodfc_filter_takes_the_feedback_share_only() -> None:
    """û = λ/(s+λ)(u_applied - kff ṙ): with a perfect feed-forward on an ideal plant û stays near zero
    instead of following the command."""
    law = make_law("hodfc", "x", {"kff": 1.0})
    plant = LaggedIntegrator(1.8 * math.sin(0.0), 1e-6)
    law.reset(0.0, 0.0, ref_rate=0.72)
    u_hat = []
    for k in range(2400):
        tk = k * H
        u = law.update(1.8 * math.sin(0.4 * tk), plant.y, H, ref_rate=0.72 * math.cos(0.4 * tk))
        plant.step(u)
        u_hat.append(law.diagnostics["u_hat"])
    assert max(abs(v) for v in u_hat[600:]) < 0.01
    assert abs(law.diagnostics["u_ff"]) > 0.1  # and the command is the feed-forward


def test_without_ref_rate_the_laws_estimate_it() -> None:
    """No ``ref_rate``: HODFC and ADRC take the reference HOD's rate, PID the filtered slope; the
    feed-forward then still takes away most of the lag."""
    for name in ("hodfc", "pid", "adrc"):
        law = make_law(name, "z", {"kff": 1.0})
        plant = LaggedIntegrator(1.0, 0.05)
        law.reset(1.0, 1.0)
        errs = []
        for k in range(4800):
            tk = k * H
            u = law.update(_sine(tk), plant.y, H)
            plant.step(u)
            if tk > 20.0:
                errs.append(abs(_sine(tk) - plant.y))
        without = make_law(name, "z", {"kff": 0.0})
        t, y, _ = _fly(without, _sine, _sine_rate, 1.0, 40.0)
        no_ff = float(np.mean(np.abs(np.array([_sine(v) for v in t[t > 20.0]]) - y[t > 20.0])))
        assert float(np.mean(errs)) < no_ff / 5.0, name


def _step_ref(t: float) -> float:
    return 0.1 if t < 5.0 else 0.7


def _zero(t: float) -> float:
    return 0.0


@pytest.mark.parametrize("name", ["hodfc", "adrc"])
def test_a_step_into_a_running_reference_hod_goes_the_wrong_way_and_a_restart_does_not(name: str) -> None:
    """The eq. (13) HOD overshoots a step; stepped into HODs that have run for seconds (σ long
    expired), that overshoot becomes a command against the step. Restarted on the new reference
    (``restart_reference``), the reference HOD starts where the step goes and the command never
    opposes it."""
    def wrong_way(restart_at: float | None) -> float:
        law = make_law(name, "z")
        t, y, u = _fly(law, _step_ref, _zero, 0.1, 8.0, tau_s=0.2, restart_at=restart_at, give_rate=False,
                       u_max=0.7)
        rising = (t >= 5.0) & (y < 0.4)  # until half the step is covered
        return max(0.0, -float(u[rising].min()))

    assert wrong_way(None) > 0.05, "the step into the running HOD should give a wrong-way command"
    assert wrong_way(5.0) == 0.0


def test_hod_restarted_on_the_signal_derivatives_has_no_start_up_error() -> None:
    """Restarted at rest on a moving signal the HOD must first catch it; restarted on its value and
    derivatives it tracks from the first sample (and sigma still fades its derivatives in)."""
    w = 0.4
    sig = [1.8 * math.sin(w * k * H) for k in range(240)]
    rest, moving = HOD(5.0), HOD(5.0)
    rest.reset(0.0)
    moving.reset(0.0, rate=1.8 * w, acc=0.0)
    err_rest, err_moving = [], []
    for k in range(1, 240):
        est_r = rest.update(sig[k], H)
        est_m = moving.update(sig[k], H)
        err_rest.append(abs(est_r[0] - sig[k]))
        err_moving.append(abs(est_m[0] - sig[k]))
    assert max(err_moving) < 5e-5 and max(err_moving) < max(err_rest) / 100.0
    # past the restraint the derivative is the signal's
    assert moving.update(1.8 * math.sin(w * 240 * H), H)[1] == pytest.approx(1.8 * w * math.cos(w * 240 * H),
                                                                             abs=1e-3)


def test_restart_before_the_first_tick_changes_nothing() -> None:
    a, b = make_law("hodfc", "z"), make_law("hodfc", "z")
    a.restart_reference(0.5, ref_rate=1.0)
    assert a.update(0.5, 0.4, H) == b.update(0.5, 0.4, H)


def test_a_lead_on_the_feedforward_makes_up_for_the_plant_lag() -> None:
    """u_ff = kff (ṙ + tff_s r̈): on a plant with a 0.3 s lag, a lead of 0.3 s takes most of the
    remaining tracking error away (with the analytic derivatives and with the laws' own estimates).
    ADRC has no lead: its observer takes the lag already."""
    for name in ("hodfc", "pid"):
        err = {}
        for tff, give in ((0.0, True), (0.3, True), (0.3, False)):
            law = make_law(name, "z", {"kff": 1.0, "tff_s": tff})
            plant = LaggedIntegrator(1.0, 0.3)
            law.reset(1.0, 1.0, ref_rate=0.12)
            e = []
            for k in range(4800):
                tk = k * H
                u = law.update(_sine(tk), plant.y, H, ref_rate=_sine_rate(tk) if give else None,
                               ref_acc=-0.048 * math.sin(0.4 * tk) if give else None)
                plant.step(u)
                if tk > 20.0:
                    e.append(abs(_sine(tk) - plant.y))
            err[(tff, give)] = float(np.mean(e))
        assert err[(0.3, True)] < err[(0.0, True)] / 3.0, (name, err)
        assert err[(0.3, False)] < err[(0.0, True)] / 2.0, (name, err)


def test_feedforward_weight_is_checked() -> None:
    for name in ("hodfc", "pid", "adrc"):
        for bad in (-0.1, 1.5, math.nan):
            with pytest.raises(ValueError, match="kff"):
                make_law(name, "x", {"kff": bad})
        with pytest.raises(ValueError, match="tff_s" if name != "adrc" else "unknown parameter"):
            make_law(name, "x", {"tff_s": -0.1})
    with pytest.raises(ValueError, match="ref_rate"):
        make_law("hodfc", "x").update(0.0, 0.0, H, ref_rate=math.inf)


@pytest.mark.parametrize("name", ["hodfc", "pid", "adrc"])
def test_batch_equals_scalar_with_feedforward_rates_and_restarts(name: str) -> None:
    """The batched laws with kff > 0, reference rates (given for some ticks, estimated on others),
    reference restarts of some vehicles and masks give each loop the scalar law's output."""
    rng = np.random.default_rng(7)
    n = 3
    lead = {"tff_s": 0.3} if name != "adrc" else {}
    clamp = {"anti_windup": "clamp"} if name == "hodfc" else {}
    overrides = [{ch: {"kff": 1.0, **lead, **clamp} for ch in CHANNELS}, {"x": {"kff": 0.5, **clamp},
                                                                          "yaw": {"kff": 0.3}}, {}]
    scalar = [[make_law(name, ch, dict(ov.get(ch, {}))) for ch in CHANNELS] for ov in overrides]
    batch = make_batch(name, n, overrides=overrides)
    worst = 0.0
    for k in range(900):
        t = k * H
        ref = np.array([[0.7 + 0.3 * math.sin(0.4 * t + i), math.remainder(0.9 * t + i, 2 * math.pi),
                         1.8 * math.sin(0.4 * t + i), 1.8 * math.cos(0.4 * t + i)] for i in range(n)])
        rate = np.array([[0.12 * math.cos(0.4 * t + i), 0.9, 0.72 * math.cos(0.4 * t + i),
                          -0.72 * math.sin(0.4 * t + i)] for i in range(n)])
        acc = np.array([[-0.048 * math.sin(0.4 * t + i), 0.0, -0.288 * math.sin(0.4 * t + i),
                         -0.288 * math.cos(0.4 * t + i)] for i in range(n)])
        meas = ref + rng.normal(0.0, 0.02, ref.shape)
        meas[:, 1] = np.remainder(meas[:, 1] + math.pi, 2 * math.pi) - math.pi
        give = k % 5 != 0
        if k in (300, 600):
            who = np.array([True, False, k == 600])
            batch.restart_reference(ref, ref_rate=rate, ref_acc=-0.1 * ref, mask=who)
            for i in np.flatnonzero(who):
                for j, law in enumerate(scalar[i]):
                    law.restart_reference(ref[i, j], ref_rate=rate[i, j], ref_acc=-0.1 * ref[i, j])
        mask = rng.random(n) > 0.2
        u_b = batch.update(ref, meas, H, ref_rate=rate if give else None, ref_acc=acc if give else None, mask=mask)
        for i in range(n):
            for j, law in enumerate(scalar[i]):
                u_s = law.update(ref[i, j], meas[i, j], H, ref_rate=rate[i, j] if give else None,
                                 ref_acc=acc[i, j] if give else None) if mask[i] else law.u_applied
                worst = max(worst, abs(u_s - u_b[i, j]))
        sent = np.clip(u_b, -0.3, 0.3)  # often limited: the anti-windup paths run
        batch.applied(sent, mask=mask)
        for i in np.flatnonzero(mask):
            for j, law in enumerate(scalar[i]):
                law.applied(sent[i, j])
    assert worst <= 1e-12


def test_clamp_anti_windup_stops_the_saturated_overshoot() -> None:
    """A 0.6 m step at a 0.3 m/s limit with high gains: the paper's filter anti-windup holds the
    saturated command in û and overshoots; "clamp" integrates only the derivative share while the
    command is limited and overshoots less. Unlimited, the two are the same law."""
    gains = {"k": [3.9, 0.57, 0.0], "a": 3.0, "lam": 1.4}
    peak = {}
    for mode in ("filter", "clamp"):
        law = make_law("hodfc", "z", {**gains, "anti_windup": mode})
        t, y, u = _fly(law, _step_ref, _zero, 0.1, 12.0, tau_s=0.2, restart_at=5.0, u_max=0.3)
        peak[mode] = float(y.max()) - 0.7
    assert peak["clamp"] < 0.5 * peak["filter"], peak
    t_f, y_f, _ = _fly(make_law("hodfc", "z", gains), _sine, _sine_rate, 1.0, 10.0)
    t_c, y_c, _ = _fly(make_law("hodfc", "z", {**gains, "anti_windup": "clamp"}), _sine, _sine_rate, 1.0, 10.0)
    assert np.array_equal(y_f, y_c)
