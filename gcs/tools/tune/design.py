"""Gains for HODFC, PID and ADRC from an identified channel model, to one bandwidth per channel.

The design model is the identified one (:mod:`gcs.tools.tune.ident`) with its lags and its delay lumped
into one lag, tau = tau1 + tau2 + L (e^{-Ls} ~ 1 / (L s + 1): the same mean delay): a command gain K,
a lag tau and the integrator from speed to position, P(s) = K / (s (tau s + 1)). HODFC is u = (1 + λ/s)(k2 e + k1 ė) + kff ṙ with k3 = 0 (the second
derivative of the measured position is mostly noise; the paper drops it on yaw and height for the
same reason). On P its closed loop has the characteristic polynomial

    tau s^3 + (1 + K k1) s^2 + K (k1 λ + k2) s + K k2 λ,

and the poles are placed at a real pole -q and a pair of natural frequency ω (the bandwidth) and
damping ζ = :data:`DAMPING`:  tau (s + q)(s^2 + 2ζω s + ω^2). That is three equations for k1, k2,
λ and q: q = max(ω, 1/tau - 2ζω) (never slower than the pair; no faster than the plant allows
without derivative action, because k1 multiplies the differentiator's noise), then
k1 = (tau (q + 2ζω) - 1) / K (at least :data:`K1_MIN`), and k2, λ solve
k2 λ = q ω^2 tau / K, k1 λ + k2 = (2ζω q + ω^2) tau / K. Both roots of that quadratic give the
same loop; the smaller λ is taken, so that k2 carries the proportional action and û, the filter,
is the slow part (the paper's λ = 15..30 puts nearly all of it into λ k1). The tuned HODFC uses
the "clamp" anti-windup (``controllers.hodfc``): its commands reach the speed limits at every
large step, and the paper's filter anti-windup then holds the saturated command in û.

The feed-forward u_ff = kff (ṙ + tff_s r̈) with kff = min(1, 1/K) and the lead tff_s = tau inverts
the design model: e / r = (tau s + 1 - kff K (tff_s s + 1)) s^2 / (characteristic polynomial), zero
on P itself; what remains is the identified model's difference from P (two lags and a delay for one
lag), a term in ω^2 that the feedback then divides by its loop gain at the reference's frequency.

PID gets the same polynomial: kp = k2 + λ k1, ki = λ k2, kd = k1, with the derivative on the error
(``d_weight = 1``, so its reference path is HODFC's), a derivative filter a decade above the
bandwidth, and the same feed-forward. ADRC (first order) gets b0 = K, ω_c = ω and the feed-forward
kff (no lead: its observer takes the lag, and a lead counts it twice); its observer bandwidth ω_o
is the largest of :data:`ADRC_OBSERVER_RATIOS` x ω_c that keeps the phase margin, else the one
with the most margin (a first-order observer fights a lagged plant when it is much faster than
1/tau: on this project's airframes no ratio reaches the margin HODFC keeps, which the tune's table
and the experiment report show).

The bandwidth (unless given) is the largest on :data:`BANDWIDTHS` whose designs keep, on the full
identified model (both lags, the delay, the zero-order hold and HOD dynamics), a phase margin of at
least :data:`MIN_PHASE_MARGIN_DEG` and whose commands, fed the measured mocap noise, change per tick
by less than :data:`NOISE_BUDGET` (1 sigma; m/s, rad/s on yaw), each checked by running the
controllers' own code on noise. The HOD's zero ``a`` is chosen with the bandwidth: the slowest HOD
(``a = max(2, ω)``, the least noise) whose phase margin holds; a fifth-order HOD tracks a signal of
frequency ω < a with a relative error below 2 % (its error transfer is s^5 / (s^5 + L (s + a)^4)).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controllers import make_law
from controllers.hod import hod_gains
from gcs.tools.tune.ident import ChannelModel

F64 = NDArray[np.float64]

DAMPING = 0.8
K1_MIN = 0.01
MIN_PHASE_MARGIN_DEG = 45.0
#: Largest per-tick change of the command that mocap noise alone may cause (1 sigma): m/s on x, y,
#: z; rad/s on yaw.
NOISE_BUDGET = 0.015
#: Candidate bandwidths, rad/s (the search takes the largest that meets the margins).
BANDWIDTHS: tuple[float, ...] = (0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0, 2.25, 2.5, 2.75, 3.0, 3.5, 4.0, 4.5, 5.0,
                                 6.0, 7.0, 8.0)
ADRC_OBSERVER_RATIOS: tuple[float, ...] = (4.0, 3.0, 2.0, 1.5, 1.0)
_NOISE_TICKS = 2400


class DesignError(ValueError):
    """No bandwidth meets the margins (the model or the noise leaves no room)."""


@dataclass(frozen=True)
class ChannelDesign:
    """The gains of every law for one channel, the bandwidth they were made for and what is predicted.

    ``gains[law]`` is a ``make_law`` parameter table; ``poles`` the placed closed-loop poles (1/s)
    of HODFC and PID on the design model; ``phase_margin_deg[law]`` and ``noise_du[law]`` (the
    per-tick command change that mocap noise alone causes, 1 sigma) on the full identified model."""

    channel: str
    bandwidth_radps: float
    damping: float
    gains: dict[str, dict[str, Any]]
    poles: tuple[complex, ...]
    phase_margin_deg: dict[str, float]
    noise_du: dict[str, float]
    chosen_by: str = "margins"
    rejected: tuple[str, ...] = field(default=())

    def as_dict(self) -> dict[str, Any]:
        """For the ``[tune.design.<channel>]`` table."""
        return {"bandwidth_radps": self.bandwidth_radps, "damping": self.damping, "chosen_by": self.chosen_by,
                "poles_re": [p.real for p in self.poles], "poles_im": [p.imag for p in self.poles],
                "phase_margin_deg": dict(self.phase_margin_deg), "noise_du": dict(self.noise_du)}


def place_hodfc(gain: float, tau_s: float, omega: float, *, zeta: float = DAMPING, a: float = 4.0,
                kff: float | None = None) -> tuple[dict[str, Any], tuple[complex, ...]]:
    """HODFC parameters placing the poles of the design loop (see the module docstring) and the poles."""
    k = gain
    q = max(omega, 1.0 / tau_s - 2.0 * zeta * omega)
    k1 = max(K1_MIN / k, (tau_s * (q + 2.0 * zeta * omega) - 1.0) / k)
    q = (1.0 + k * k1) / tau_s - 2.0 * zeta * omega
    b = (2.0 * zeta * omega * q + omega * omega) * tau_s / k
    c = q * omega * omega * tau_s / k
    disc = b * b - 4.0 * k1 * c
    lam = (b - math.sqrt(disc)) / (2.0 * k1) if disc >= 0.0 else b / (2.0 * k1)
    k2 = c / lam
    ff = min(1.0, 1.0 / k) if kff is None else kff
    params = {"k": [k2, k1, 0.0], "a": a, "lam": lam, "kff": ff, "tff_s": min(2.0, tau_s), "anti_windup": "clamp"}
    poly = [tau_s, 1.0 + k * k1, k * (k1 * lam + k2), k * k2 * lam]
    poles = tuple(sorted((complex(r) for r in np.roots(poly)), key=lambda z: (z.real, z.imag)))
    return params, poles


def pid_from_hodfc(params: Mapping[str, Any], omega: float) -> dict[str, Any]:
    """The PID with HODFC's loop: kp = k2 + λ k1, ki = λ k2, kd = k1 (derivative on the error)."""
    k2, k1, _ = params["k"]
    lam = params["lam"]
    return {"kp": k2 + lam * k1, "ki": lam * k2, "kd": k1, "d_weight": 1.0, "tf_s": 0.1 / omega,
            "kff": params["kff"], "tff_s": params["tff_s"]}


def adrc_for(gain: float, omega: float, ratio: float, kff: float) -> dict[str, Any]:
    """First-order ADRC with b0 = K, ω_c = ω, ω_o = ratio ω."""
    return {"b0": gain, "omega_c": omega, "omega_o": ratio * omega, "kff": kff, "a_ref": max(2.0, omega)}


# --- frequency responses on the identified model ----------------------------------------------------


def _hod_responses(a: float, order: int, w: F64) -> tuple[NDArray[np.complex128], NDArray[np.complex128]]:
    """(x1 / y, ẏ_hat / y) of the HOD (eqs. 6-7, restraint expired) at frequencies ``w`` (rad/s)."""
    gains = hod_gains(a, order)
    n = order
    a_mat = np.diag(np.ones(n - 1), 1)
    a_mat[:, 0] -= gains
    t0 = np.empty(len(w), dtype=np.complex128)
    t1 = np.empty(len(w), dtype=np.complex128)
    eye = np.eye(n)
    for i, wi in enumerate(w):
        x = np.linalg.solve(1j * wi * eye - a_mat, gains)
        t0[i] = x[0]
        t1[i] = x[1] + gains[0] * (1.0 - x[0])
    return t0, t1


def _controller_response(law: str, params: Mapping[str, Any], w: F64, dt_s: float) -> NDArray[np.complex128]:
    """u / (-y): the feedback path of the law's continuous-time equivalent at ``w``."""
    s = 1j * w
    if law == "hodfc":
        k2, k1, _ = params["k"]
        t0, t1 = _hod_responses(float(params["a"]), int(params.get("order", 5)), w)
        out: NDArray[np.complex128] = (1.0 + params["lam"] / s) * (k2 * t0 + k1 * t1)
        return out
    if law == "pid":
        deriv = s / (params["tf_s"] * s + 1.0)
        return np.asarray(params["kp"] + params["ki"] / s + params["kd"] * deriv, dtype=np.complex128)
    b1, b2 = 2.0 * params["omega_o"], params["omega_o"] ** 2
    wc = params["omega_c"]
    return np.asarray(((wc * b1 + b2) * s + wc * b2) / (params["b0"] * s * (s + b1 + wc)), dtype=np.complex128)


def phase_margin_deg(model: ChannelModel, law: str, params: Mapping[str, Any], dt_s: float) -> float:
    """The loop's phase margin (degrees) on the identified model, with the zero-order hold's half tick
    of delay; -inf when the loop has no gain crossover or a negative margin."""
    w = np.logspace(-2, math.log10(0.99 * math.pi / dt_s), 3000)
    s = 1j * w
    plant = model.speed_response(w) * np.exp(-0.5 * dt_s * s) / s
    loop = _controller_response(law, params, w, dt_s) * plant
    mag = np.abs(loop)
    above = mag >= 1.0
    cross = np.flatnonzero(above[:-1] & ~above[1:])
    if cross.size == 0:
        return -math.inf
    # The margin at the last crossover (the loops are type 2: two integrators, -180 deg at low
    # frequency, lifted by the controller's zeros through the crossover).
    pm = 180.0 + math.degrees(float(np.angle(loop[int(cross[-1])])))
    return (pm + 180.0) % 360.0 - 180.0


def noise_du(law: str, channel: str, params: Mapping[str, Any], noise: float, dt_s: float) -> float:
    """The per-tick command change (1 sigma) the law makes of white measurement noise ``noise`` alone,
    by running the law's own code on it (reference at rest)."""
    if not (math.isfinite(noise) and noise > 0.0):
        return 0.0
    law_obj = make_law(law, channel, dict(params))
    rng = np.random.default_rng(12345)
    y = rng.normal(0.0, noise, _NOISE_TICKS)
    law_obj.reset(0.0, 0.0)
    u = np.array([law_obj.update(0.0, float(v), dt_s, ref_rate=0.0) for v in y])
    return float(np.std(np.diff(u[_NOISE_TICKS // 4:])))


def design_channel(model: ChannelModel, *, rate_hz: float = 120.0, bandwidth_radps: float | None = None,
                   noise: float | None = None, budget: float = NOISE_BUDGET) -> ChannelDesign:
    """The three laws' gains for ``model``'s channel (see the module docstring).

    ``bandwidth_radps`` fixes ω (``gcs tune --bandwidth``); ``noise`` overrides the model's noise
    (m or rad). Raises :class:`DesignError` when no bandwidth keeps the margins."""
    dt = 1.0 / rate_hz
    sigma = model.noise if noise is None else noise
    tau = model.lag_s + model.delay_s
    kff = min(1.0, 1.0 / model.gain)
    candidates = [bandwidth_radps] if bandwidth_radps is not None else sorted(BANDWIDTHS, reverse=True)
    rejected: list[str] = []
    for omega in candidates:
        found = _try_bandwidth(model, omega, tau, kff, sigma, dt, budget, forced=bandwidth_radps is not None)
        if isinstance(found, ChannelDesign):
            return found if not rejected else ChannelDesign(**{**found.__dict__, "rejected": tuple(rejected)})
        rejected.append(found)
    raise DesignError(f"tune {model.channel}: no bandwidth from {min(BANDWIDTHS):g} rad/s up keeps a "
                      f"{MIN_PHASE_MARGIN_DEG:g} deg phase margin and the noise budget ({rejected[-1]}); "
                      "the delay or the mocap noise leaves no room")


def _try_bandwidth(model: ChannelModel, omega: float, tau: float, kff: float, sigma: float, dt: float,
                   budget: float, *, forced: bool) -> ChannelDesign | str:
    why = ""
    for a in sorted({max(2.0, omega), max(2.0, 1.5 * omega), max(2.0, 2.0 * omega)}):
        hodfc, poles = place_hodfc(model.gain, tau, omega, a=a, kff=kff)
        pm = {"hodfc": phase_margin_deg(model, "hodfc", hodfc, dt)}
        if pm["hodfc"] < MIN_PHASE_MARGIN_DEG and not forced:
            why = f"{omega:g} rad/s: phase margin {pm['hodfc']:.0f} deg"
            continue
        du = {"hodfc": noise_du("hodfc", model.channel, hodfc, sigma, dt)}
        if du["hodfc"] > budget and not forced:
            why = f"{omega:g} rad/s: noise moves the command {du['hodfc']:.3f} per tick"
            continue
        pid = pid_from_hodfc(hodfc, omega)
        pm["pid"] = phase_margin_deg(model, "pid", pid, dt)
        du["pid"] = noise_du("pid", model.channel, pid, sigma, dt)
        adrc, pm["adrc"] = _adrc(model, omega, kff, dt)
        du["adrc"] = noise_du("adrc", model.channel, adrc, sigma, dt)
        return ChannelDesign(model.channel, omega, DAMPING, {"hodfc": hodfc, "pid": pid, "adrc": adrc}, poles,
                             pm, du, "given" if forced else "margins")
    return why


def _adrc(model: ChannelModel, omega: float, kff: float, dt: float) -> tuple[dict[str, Any], float]:
    best: tuple[dict[str, Any], float] | None = None
    for ratio in ADRC_OBSERVER_RATIOS:
        params = adrc_for(model.gain, omega, ratio, kff)
        pm = phase_margin_deg(model, "adrc", params, dt)
        if pm >= MIN_PHASE_MARGIN_DEG:
            return params, pm
        if best is None or pm > best[1]:
            best = (params, pm)
    assert best is not None
    return best


def design_all(models: Sequence[ChannelModel], **kw: Any) -> dict[str, ChannelDesign]:
    """:func:`design_channel` for each model, by channel."""
    return {m.channel: design_channel(m, **kw) for m in models}
