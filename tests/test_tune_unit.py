"""gcs tune's pure parts: the model fit against an independent simulation (scipy.signal.lsim with an
exact dead time), the pole placement, the margins, the manoeuvre and its checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from controllers import make_law
from gcs.core.config import load_config
from gcs.tools.tune.design import (
    DesignError,
    design_channel,
    phase_margin_deg,
    pid_from_hodfc,
    place_hodfc,
)
from gcs.tools.tune.ident import ChannelData, ChannelModel, FitError, check_fit, fit_channel, noise_level
from gcs.tools.tune.manoeuvre import CHANNEL_ORDER, LEAD_S, Manoeuvre
from gcs.tools.tune.session import TuneError, manoeuvre_config, segments

H = 1.0 / 120.0


def _measured(gain: float, tau1: float, tau2: float, delay: float, noise: float, seed: int = 1,
              channel: str = "x") -> ChannelData:
    """Position samples of K e^{-Ls} / ((tau1 s + 1)(tau2 s + 1)) / s driven by the manoeuvre's
    doublets (held between ticks), simulated by scipy on a 1 ms grid, with white noise."""
    m = Manoeuvre()
    t0, t1 = m.segments["x"]
    t = np.arange(t0, t1, H)
    u = np.array([(m.offset(tk) or {}).get("x", 0.0) for tk in t])
    fine = np.arange(t0, t1, 0.001)
    held = u[np.clip(np.searchsorted(t, fine - delay, side="right") - 1, 0, len(u) - 1)]
    held[fine - delay < t[0]] = 0.0
    den = np.polymul([tau1, 1.0], [tau2, 1.0]) if tau2 > 0 else np.array([tau1, 1.0])
    sys = signal.lti([gain], np.polymul(den, [1.0, 0.0]))
    _, y, _ = signal.lsim(sys, held, fine - fine[0])
    rng = np.random.default_rng(seed)
    pos = np.interp(t, fine, y) + 0.4 + rng.normal(0.0, noise, len(t))
    return ChannelData(channel, t, u, pos)


@pytest.mark.parametrize(("gain", "tau1", "tau2", "delay"), [(1.0, 0.27, 0.0, 0.02), (0.8, 0.15, 0.0, 0.06),
                                                             (1.2, 0.20, 0.06, 0.03)])
def test_the_fit_recovers_a_known_plant(gain: float, tau1: float, tau2: float, delay: float) -> None:
    data = _measured(gain, tau1, tau2, delay, noise=0.0003)
    m = fit_channel(data, noise=0.0003)
    check_fit(m)
    assert m.gain == pytest.approx(gain, rel=0.03)
    truth = ChannelModel("x", gain, tau1, tau2, delay, 1.0, 0.0, 1)
    # The step response's shape (10 % and 63 % rise) is what the fit must get right, whichever
    # order it keeps for the data.
    for frac in (0.1, 0.632):
        assert m.rise_time_s(frac) == pytest.approx(truth.rise_time_s(frac), rel=0.08, abs=0.005), frac
    if tau2 == 0.0:
        assert m.tau_s == pytest.approx(tau1, rel=0.08) and m.delay_s == pytest.approx(delay, abs=0.006)
    assert m.r2 > 0.99


def test_noise_is_measured_from_second_differences() -> None:
    rng = np.random.default_rng(3)
    t = np.arange(240) * H
    y = 1.0 + 0.002 * np.sin(0.7 * t) + rng.normal(0.0, 0.0005, t.size)
    assert noise_level(y) == pytest.approx(0.0005, rel=0.15)


def test_unusable_data_is_refused_with_what_to_do() -> None:
    good = _measured(1.0, 0.27, 0.0, 0.02, noise=0.0003)
    with pytest.raises(FitError, match="samples"):
        fit_channel(ChannelData("x", good.t_s[:100], good.u[:100], good.y[:100]))
    y = good.y.copy()
    y[400] = math.nan
    with pytest.raises(FitError, match="mocap lost"):
        fit_channel(ChannelData("x", good.t_s, good.u, y))
    with pytest.raises(FitError, match="hardly changed"):
        fit_channel(ChannelData("x", good.t_s, np.zeros_like(good.u), good.y))
    # a response that is not a velocity loop's: the output is noise
    rng = np.random.default_rng(5)
    m = fit_channel(ChannelData("x", good.t_s, good.u, rng.normal(0.0, 0.05, good.y.size)))
    with pytest.raises(FitError, match="R\\^2"):
        check_fit(m)


def test_pole_placement_gives_the_asked_poles_and_the_pid_the_same_loop() -> None:
    gain, tau, w, zeta = 1.1, 0.3, 2.5, 0.8
    params, poles = place_hodfc(gain, tau, w, zeta=zeta)
    k2, k1, _ = params["k"]
    lam = params["lam"]
    char = [tau, 1.0 + gain * k1, gain * (k1 * lam + k2), gain * k2 * lam]
    roots = sorted(np.roots(char), key=lambda z: (z.real, z.imag))
    assert np.allclose(roots, poles)
    pair = [p for p in poles if abs(p.imag) > 1e-9]
    assert abs(pair[0]) == pytest.approx(w, rel=1e-9) and -pair[0].real / abs(pair[0]) == pytest.approx(zeta)
    pid = pid_from_hodfc(params, w)
    assert pid["kp"] == pytest.approx(k2 + lam * k1) and pid["ki"] == pytest.approx(lam * k2)
    assert pid["kd"] == pytest.approx(k1) and pid["d_weight"] == 1.0
    assert params["kff"] == pytest.approx(1.0 / gain) and params["tff_s"] == pytest.approx(tau)
    make_law("hodfc", "x", params)  # the laws accept the designs
    make_law("pid", "x", pid)


def test_phase_margin_of_a_known_loop() -> None:
    """P on an integrator with a pure delay: K/s e^{-Ls} crosses over at w = K with PM = 90 deg - K L;
    the law here is PID with only kp (and tf/kd zero is refused, so a tiny kd)."""
    model = ChannelModel("x", 1.0, 1e-6, 0.0, 0.05, 1.0, 0.0, 1)
    pm = phase_margin_deg(model, "pid", {"kp": 2.0, "ki": 0.0, "kd": 0.0, "tf_s": 0.01}, 1e-5)
    assert pm == pytest.approx(90.0 - math.degrees(2.0 * 0.05), abs=0.5)


def test_the_bandwidth_is_the_largest_the_margins_allow() -> None:
    fast = ChannelModel("x", 1.0, 0.1, 0.05, 0.03, 0.99, 0.0003, 900, noise=0.0003)
    slow = ChannelModel("x", 1.0, 0.1, 0.05, 0.15, 0.99, 0.0003, 900, noise=0.0003)
    noisy = ChannelModel("x", 1.0, 0.1, 0.05, 0.03, 0.99, 0.0003, 900, noise=0.003)
    d_fast, d_slow, d_noisy = (design_channel(m) for m in (fast, slow, noisy))
    assert d_fast.bandwidth_radps > d_slow.bandwidth_radps  # more delay: less bandwidth
    assert d_fast.bandwidth_radps > d_noisy.bandwidth_radps  # more noise: less bandwidth
    for d in (d_fast, d_slow, d_noisy):
        assert d.phase_margin_deg["hodfc"] >= 45.0 and d.noise_du["hodfc"] <= 0.015
    forced = design_channel(fast, bandwidth_radps=1.0)
    assert forced.bandwidth_radps == 1.0 and forced.chosen_by == "given"
    with pytest.raises(DesignError, match="no bandwidth"):
        design_channel(ChannelModel("x", 1.0, 0.5, 0.2, 2.5, 0.99, 0.0003, 900, noise=0.0003))


def test_the_manoeuvre_schedule() -> None:
    m = Manoeuvre()
    assert m.offset(0.5) is None and m.offset(LEAD_S + 0.1) == {"z": 0.2}
    for ch in CHANNEL_ORDER:
        t0, t1 = m.segments[ch]
        inside = [m.offset(t) for t in np.arange(t0, t1, H)]
        assert all(o is None or set(o) == {ch} for o in inside)
        # each doublet returns: the excitation integrates to zero over the segment
        assert sum((o or {}).get(ch, 0.0) for o in inside) * H == pytest.approx(0.0, abs=0.02)
    assert m.duration_s == pytest.approx(m.segments["y"][1])
    with pytest.raises(ValueError, match="scale"):
        Manoeuvre(5.0)


def test_the_manoeuvre_must_fit_the_geofence_and_the_limits() -> None:
    base = load_config(None, {"geofence.min_enu_m": [-0.5, -3.0, 0.0], "geofence.max_enu_m": [0.5, 3.0, 2.5]})
    with pytest.raises(TuneError, match="geofence"):
        manoeuvre_config(base, Manoeuvre())
    assert manoeuvre_config(base, Manoeuvre(0.2)).trajectory.name == "hover"
    slow = load_config(None, {"limits.max_z_speed_mps": 0.2})
    with pytest.raises(TuneError, match="speed limit"):
        manoeuvre_config(slow, Manoeuvre())
    cfg = manoeuvre_config(load_config(None, {"controller": "adrc", "gains.z.omega_c": 2.0}), Manoeuvre())
    assert cfg.controller == "pid" and cfg.gains == {}  # held by the paper's PID


def test_a_broken_segment_is_refused_naming_the_channel_and_time() -> None:
    m = Manoeuvre()
    t = np.arange(0.0, m.duration_s + 1.0, H)
    n = len(t)
    samples = {"t": t, "phase": np.full(n, "track"), "output": np.full(n, "control"),
               **{c: np.zeros(n) for c in ("x", "y", "z", "yaw", "u_x", "u_y", "u_z", "u_yaw")}}
    samples["x"][np.searchsorted(t, m.segments["x"][0] + 1.0)] = math.nan
    with pytest.raises(FitError, match=r"tune x: the manoeuvre was broken at t = "):
        segments(samples, m)
    short = {k: v[: np.searchsorted(t, 10.0)] for k, v in samples.items()}
    with pytest.raises(FitError, match="ended at t = "):
        segments(short, m)
