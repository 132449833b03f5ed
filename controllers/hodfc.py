"""High-order differential feedback control (HODFC), the paper's eqs. (16)-(25), with an optional
reference feed-forward (a two-degree-of-freedom HODFC).

    u = K̄ · ê + û + u_ff,    K̄ = [k2, k1, k3],    ê = [e1, e2, e3],         (eq. 25, + u_ff)
    û = λ / (s + λ) · (u_applied - u_ff),    u_ff = kff (ṙ + tff_s r̈)         (eq. 21)

ê holds the HOD estimates of reference minus measured position and its first two
derivatives (one HOD on each signal). k1 > 0 and k2 > 0 are required; k3 weighs the
second-derivative error (the paper sets it to 0 on yaw and height, whose second derivatives
are mostly noise).

Why no model is needed: u - û = K̄ê, and λ/(s+λ) makes û the recent past of u, so û
absorbs whatever command the plant needed to hold its current state (the unknown
f(·) of eq. 3 and any disturbance), and K̄ê only has to steer the error. Equivalently
u = (1 + λ/s) K̄ê: a PID on the error, Kp = k2 + λ k1, Ki = λ k2, Kd = k1 + λ k3, plus k3 ë,
whose integral acts on what the plant really got.

The closed loop. The paper's eq. (17) gives the error dynamics s^2 + k1 s + k2 of its model
eq. (3), where the command is an acceleration. Behind a semi-autopilot (Section 3.1) the
command is a *speed*: on ẏ = u the error obeys

    k3 s^3 + (1 + k1 + λ k3) s^2 + (k2 + λ k1) s + λ k2 = 0,

which for λ -> ∞ (eq. 24's limit) becomes k3 s^2 + k1 s + k2. Table 1's x gains put the
poles of that limit at -1.2358 and -0.1615 rad/s, the paper's own λ1, λ2 (the 0.05 "scale" is
k3, the leading coefficient), and with λ = 25 the cubic's slow poles are -0.19 and -0.57 rad/s:
a vehicle that lags a moving reference by seconds. The reference enters only through ê, so
every metre per second the reference moves is an error before it is a command.

The feed-forward. ``kff`` (0..1, default 0: the paper's law exactly) adds
u_ff = kff (ṙ + tff_s r̈), the reference's rate led by ``tff_s`` seconds of its acceleration (the
trajectory's analytic derivatives when the caller passes ``ref_rate``/``ref_acc``, else the
reference HOD's estimates), so the command leads the error instead of following it: on ẏ = u
with kff = 1 the error no longer sees the reference at all, and on a plant with a lag T,
tff_s = T takes the lag's first-order share of the error away too (1 + T s inverts 1/(T s + 1)
to first order). The control filter is fed the feedback share only (u_applied - u_ff), so û
does not integrate the feed-forward and the law without feed-forward is unchanged.

The filter is discretised exactly for a command held constant between ticks,
û_{k+1} = e^{-λ dt} û_k + (1 - e^{-λ dt}) (u_applied_k - u_ff_k), and is fed the command
actually applied after the caller's limits: under saturation û stays at the saturated value
instead of winding up (the filter's natural anti-windup, ``anti_windup = "filter"``, the paper's).
Unlimited, that update is û_{k+1} = û_k + (1 - e^{-λ dt}) K̄ê_k: û integrates K̄ê. So after a
long saturated climb û holds the saturated command, and at zero error the command is still that:
an overshoot. ``anti_windup = "clamp"`` (conditional integration) integrates, on the ticks after
a limited command, only the derivative share, û_{k+1} = û_k + (1 - e^{-λ dt})(k1 ê2 + k3 ê3)_k:
what the vehicle's motion takes off (λ k1 ∫ė2 is Kp's λ k1 share) goes on, the integral of the
position error λ k2 ∫ê1 stops, as a PID's back-calculation stops its integrator.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from controllers import params as P
from controllers.hod import HOD
from controllers.law import ChannelLaw, Commit, feedforward_weights

_LAW = "hodfc"
#: A command counts as limited when what was applied differs from it by more than this (m/s, rad/s).
LIMITED_TOL = 1e-9


def _check_gains(k: object) -> tuple[float, float, float]:
    k2, k1, k3 = P.vector(_LAW, "k", k, 3)
    gains = [k2, k1, k3]
    if not k1 > 0.0:
        raise P.fail(_LAW, "k", gains, "k1 (the second entry) must be > 0 so that the closed-loop polynomial is Hurwitz")
    if not k2 > 0.0:
        raise P.fail(_LAW, "k", gains, "k2 (the first entry) must be > 0 so that the closed-loop polynomial is Hurwitz")
    if k3 < 0.0:
        raise P.fail(_LAW, "k", gains, "k3 (the third entry) must be >= 0")
    if max(gains) > 1e3:
        raise P.fail(_LAW, "k", gains, "each entry must be <= 1000 (Table 1 uses <= 0.2)")
    return k2, k1, k3


def gains_from_poles(poles: Sequence[complex | float], scale: float = 1.0) -> tuple[float, float]:
    """(k2, k1) = scale * (s1 s2, -(s1 + s2)) for poles s1, s2 of s^2 + k1 s + k2 (eq. 17's pole placement).

    The poles are locations in the s-plane: two negative reals, or a complex-conjugate pair
    with negative real part (e.g. Table 1's x gains come from s = -1.2358, -0.1615 and a
    scale of 0.05). The scale is the paper's "reduce K̄ by an equivalent multiple". On a
    velocity-commanded plant these are the closed-loop poles only in the limit λ -> ∞ with
    k3 = scale (see the module docstring); ``gcs tune`` places the poles of the real loop.
    """
    sc = P.real(_LAW, "scale", scale, lo=0.0, hi=1e3)
    if isinstance(poles, (str, bytes)) or len(poles) != 2:
        raise P.fail(_LAW, "poles", poles, "must be two pole locations s1, s2")
    s1, s2 = (complex(p) for p in poles)
    if not all(math.isfinite(v) for s in (s1, s2) for v in (s.real, s.imag)):
        raise P.fail(_LAW, "poles", list(poles), "must be finite")
    if not (s1.real < 0.0 and s2.real < 0.0):
        raise P.fail(_LAW, "poles", list(poles), "must have negative real parts (left half plane)")
    if abs(s1.imag + s2.imag) > 1e-12 * max(1.0, abs(s1), abs(s2)):
        raise P.fail(_LAW, "poles", list(poles), "must be real or a complex-conjugate pair")
    return sc * (s1 * s2).real, -sc * (s1 + s2).real


class HODFC(ChannelLaw):
    """HODFC on one channel.

    ``k`` = K̄ = [k2, k1, k3] in Table 1's order (per m, per m/s, per m/s^2 of error, giving
    m/s of command; rad for yaw). ``a`` is both HODs' zero location (1/s), ``lam`` the
    control filter's λ (1/s), ``kff`` the reference feed-forward weight (0..1; 0 is the paper's
    law) and ``tff_s`` its lead (s), ``anti_windup`` "filter" (the paper's) or "clamp" (see the module
    docstring), ``order``/``beta`` the HODs' n0 and restraint β.
    ``u_min``/``u_max`` optional own output limits (None: the caller limits and reports
    through ``applied``).
    """

    name = _LAW
    PARAM_KEYS = ("k", "a", "lam", "kff", "tff_s", "anti_windup", "order", "beta", "u_min", "u_max")
    ANTI_WINDUP = ("filter", "clamp")
    # Alternative to "k" in from_params: K̄ from poles (see gains_from_poles).
    POLE_KEYS = ("poles", "scale", "k3")

    def __init__(
        self,
        k: Sequence[float],
        a: float,
        lam: float,
        *,
        channel: str = "z",
        kff: float = 0.0,
        tff_s: float = 0.0,
        anti_windup: str = "filter",
        order: int = 5,
        beta: float = 100.0,
        u_min: float | None = None,
        u_max: float | None = None,
    ) -> None:
        super().__init__(channel, u_min, u_max)
        self._k = _check_gains(k)
        self._kff, self._tff = feedforward_weights(_LAW, kff, tff_s)
        if anti_windup not in self.ANTI_WINDUP:
            raise P.fail(_LAW, "anti_windup", anti_windup, "must be 'filter' (the paper's) or 'clamp'")
        self._clamp = anti_windup == "clamp"
        a_ = P.real(_LAW, "a", a, lo=0.0, hi=100.0, hint="the paper uses 2..30")
        self._lam = P.real(_LAW, "lam", lam, lo=0.0, hi=1000.0, hint="the paper uses 5..50")
        order_ = P.integer(_LAW, "order", order, lo=3, hi=10)
        beta_ = P.real(_LAW, "beta", beta, lo=0.0, hi=1e6, hint="the paper uses 100")
        self._hod_ref = HOD(a_, order_, beta_)
        self._hod_meas = self._hod_ref.twin()
        self._u_hat = 0.0
        self._ff = 0.0  # kff · ṙ of the last tick: the feed-forward share of the applied command
        self._u_raw = 0.0  # the last command before any limit (anti_windup = "clamp")
        self._e_hat = (0.0, 0.0, 0.0)

    @classmethod
    def from_poles(
        cls,
        poles: Sequence[complex | float],
        a: float,
        lam: float,
        *,
        scale: float = 1.0,
        k3: float = 0.0,
        channel: str = "z",
        kff: float = 0.0,
        tff_s: float = 0.0,
        anti_windup: str = "filter",
        order: int = 5,
        beta: float = 100.0,
        u_min: float | None = None,
        u_max: float | None = None,
    ) -> HODFC:
        """HODFC with K̄ = [scale s1 s2, -scale (s1 + s2), k3] from closed-loop poles s1, s2."""
        k2, k1 = gains_from_poles(poles, scale)
        return cls((k2, k1, k3), a, lam, channel=channel, kff=kff, tff_s=tff_s, anti_windup=anti_windup,
                   order=order, beta=beta, u_min=u_min, u_max=u_max)

    @classmethod
    def from_params(cls, channel: str, params: Mapping[str, Any]) -> HODFC:
        """Build from a parameter mapping: PARAM_KEYS, with "k" or ("poles", "scale", "k3")."""
        p = cls._checked_params(params, cls.PARAM_KEYS + cls.POLE_KEYS)
        pole_keys = [key for key in cls.POLE_KEYS if key in p]
        if "poles" in p:
            if "k" in p:
                raise P.fail(_LAW, "poles", p["poles"], "give either k or poles, not both")
            k3 = P.real(_LAW, "k3", p.pop("k3", 0.0), lo=0.0, lo_open=False, hi=1e3)
            k2, k1 = gains_from_poles(p.pop("poles"), p.pop("scale", 1.0))
            p["k"] = (k2, k1, k3)
        elif pole_keys:
            raise P.fail(_LAW, pole_keys[0], p[pole_keys[0]], "is only used together with poles")
        for key in ("k", "a", "lam"):
            if key not in p:
                raise P.fail(_LAW, key, None, "is required")
        return cls(p.pop("k"), p.pop("a"), p.pop("lam"), channel=channel, **p)

    @property
    def k(self) -> tuple[float, float, float]:
        """K̄ = (k2, k1, k3)."""
        return self._k

    @property
    def lam(self) -> float:
        return self._lam

    @property
    def kff(self) -> float:
        """The reference feed-forward weight f (0: the paper's law)."""
        return self._kff

    @property
    def tff_s(self) -> float:
        """The feed-forward's lead, s."""
        return self._tff

    @property
    def anti_windup(self) -> str:
        """"filter" (the paper's) or "clamp"."""
        return "clamp" if self._clamp else "filter"

    @property
    def hods(self) -> tuple[HOD, HOD]:
        """(reference HOD, measurement HOD); read them, do not feed them."""
        return self._hod_ref, self._hod_meas

    @property
    def params(self) -> dict[str, Any]:
        h = self._hod_ref
        return {
            "k": list(self._k),
            "a": h.a,
            "lam": self._lam,
            "kff": self._kff,
            "tff_s": self._tff,
            "anti_windup": self.anti_windup,
            "order": h.order,
            "beta": h.beta,
            **self._base_params(),
        }

    @property
    def diagnostics(self) -> dict[str, float]:
        e1, e2, e3 = self._e_hat
        return {"e1": e1, "e2": e2, "e3": e3, "u_hat": self._u_hat, "u_ff": self._ff}

    def _reset(self, y_ref0: float, y0: float, u0: float) -> None:
        self._hod_ref.reset(y_ref0)
        self._hod_meas.reset(y0)
        self._u_hat = u0
        self._ff = 0.0
        self._u_raw = u0
        self._e_hat = (self._error(y_ref0, y0), 0.0, 0.0)

    def _restart_reference(self, y_ref0: float, ref_rate: float, ref_acc: float) -> None:
        # A jump of the reference (the new segment's start against the reference HOD's estimate)
        # keeps what an exact differentiator would have made of it, less the impulses: through
        # (1 + λ/s) k1 ė, a step Δ leaves λ k1 Δ in the filter (the proportional share Kp = k2 + λ k1
        # holds for the step, as in the PID with the same loop); the impulse k1 Δ δ(t), the
        # derivative kick, is what the restart leaves out. A continuous reference jumps by ~0.
        jump = y_ref0 - float(self._hod_ref.state[0])
        self._u_hat += self._lam * self._k[1] * jump
        self._hod_ref.reset(y_ref0, rate=ref_rate, acc=ref_acc)

    def _step(self, y_ref: float, y: float, dt_s: float, ref_rate: float | None,
              ref_acc: float | None) -> tuple[float, Commit]:
        # The filter first absorbs the command held over the interval that just ended, less its
        # feed-forward share (kff = 0: the applied command itself).
        decay = math.exp(-self._lam * dt_s)
        if self._clamp and abs(self._u_applied - self._u_raw) > LIMITED_TOL:
            # The last command was limited: only the derivative share of K̄ê goes on (docstring).
            _, e2, e3 = self._e_hat
            u_hat = self._u_hat + (1.0 - decay) * (self._k[1] * e2 + self._k[2] * e3)
        else:
            held = self._u_applied - self._ff if self._kff else self._u_applied
            u_hat = decay * self._u_hat + (1.0 - decay) * held
        ref = self._hod_ref.propose(y_ref, dt_s)
        meas = self._hod_meas.propose(y, dt_s)
        r_est, y_est = ref.values, meas.values
        e_hat = (self._error(r_est[0], y_est[0]), r_est[1] - y_est[1], r_est[2] - y_est[2])
        k2, k1, k3 = self._k
        u = k2 * e_hat[0] + k1 * e_hat[1] + k3 * e_hat[2] + u_hat
        ff = 0.0
        if self._kff:
            rate = r_est[1] if ref_rate is None else ref_rate
            if self._tff:
                rate += self._tff * (r_est[2] if ref_acc is None else ref_acc)
            ff = self._kff * rate
            u += ff

        def commit() -> None:
            self._hod_ref.accept(ref)
            self._hod_meas.accept(meas)
            self._u_hat = u_hat
            self._ff = ff
            self._u_raw = u
            self._e_hat = e_hat

        return u, commit
