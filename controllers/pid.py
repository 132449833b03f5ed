"""PID, the paper's comparison law (Table 2 gains), made fit for a real loop, with the same
optional reference feed-forward as HODFC.

    u = kp e + I + kd D + kff ṙ,   e = y_ref - y (wrapped on yaw)
    D = s / (tf_s s + 1) · (d_weight y_ref - y)       filtered derivative, on the measurement by default
    dI/dt = ki e + (u_applied - v) / tt_s              back-calculation anti-windup

``v`` is the unlimited PID output and ``u_applied`` what the plant got (the law's own
``u_min``/``u_max`` clip, then whatever the caller reports through ``applied``). While the
command is limited, the back-calculation term bleeds the integrator towards the value that
just reaches the limit instead of letting it integrate the error (Åström & Hägglund, *Advanced
PID Control*, 2006, §3.5). The default tracking time is their rule tt = sqrt(Ti Td)
(Ti = kp/ki, Td = kd/kp), or Ti/2 when kd = 0. One departure: the bleed only moves I towards
zero, never past it. With Table 2's gains the P term alone saturates a 0.25 m/s limit for
any error above 12 cm; the textbook form then drives I to u_limit - kp e (-3.75 for a 2 m
step on height), which unwinds at ki e, i.e. over Ti = 10-20 s (measured: 3 cm short of a
2 m step after 40 s; with the zero bound, within 2 cm after 8.3 s, 4 mm overshoot).

Discretisation, per tick of length dt: the derivative filter is exact for a measurement
linear between samples, D_k = e^{-dt/tf} D_{k-1} + (1 - e^{-dt/tf}) Δ(d_weight y_ref - y)/dt; the
integral is a backward-Euler sum of ki e, and the back-calculation uses the exact decay
factor (1 - e^{-dt/tt}), so no dt can make it overshoot.

The derivative acts on the measurement (d_weight = 0) so a reference step gives no
derivative kick; d_weight = 1 differentiates the error, which helps a moving reference.

``kff`` (0..1, default 0: the paper's PID) and ``tff_s`` add HODFC's feed-forward,
kff (ṙ + tff_s r̈): the caller's ``ref_rate``/``ref_acc`` (the trajectory's analytic
derivatives), else the reference's slope and the slope's slope, each filtered like the
derivative. The feed-forward is part of the unlimited output v, so the back-calculation still
sees only what the limits took away.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from controllers import params as P
from controllers.law import ChannelLaw, Commit, feedforward_weights

_LAW = "pid"


class PID(ChannelLaw):
    """PID on one channel; gains in command units per m (or rad) of error, per m, per m/s."""

    name = _LAW
    PARAM_KEYS = ("kp", "ki", "kd", "tf_s", "tt_s", "d_weight", "kff", "tff_s", "u_min", "u_max")

    def __init__(
        self,
        kp: float,
        ki: float,
        kd: float,
        *,
        channel: str = "z",
        tf_s: float = 0.02,
        tt_s: float | None = None,
        d_weight: float = 0.0,
        kff: float = 0.0,
        tff_s: float = 0.0,
        u_min: float | None = None,
        u_max: float | None = None,
    ) -> None:
        super().__init__(channel, u_min, u_max)
        self._kp = P.real(_LAW, "kp", kp, lo=0.0, lo_open=False, hi=1e3, hint="Table 2 uses 0.8..2")
        self._ki = P.real(_LAW, "ki", ki, lo=0.0, lo_open=False, hi=1e3, hint="Table 2 uses 0.04..0.2")
        self._kd = P.real(_LAW, "kd", kd, lo=0.0, lo_open=False, hi=1e3, hint="Table 2 uses 0.01..0.18")
        if self._kp == 0.0 and self._ki == 0.0 and self._kd == 0.0:
            raise P.fail(_LAW, "kp", self._kp, "at least one of kp, ki, kd must be > 0")
        self._tf_s = P.real(_LAW, "tf_s", tf_s, lo=0.0, hi=10.0, hint="derivative filter time constant, s")
        self._tt_given = tt_s is not None
        if tt_s is not None:
            self._tt_s = P.real(_LAW, "tt_s", tt_s, lo=0.0, hi=1e3, hint="back-calculation time constant, s")
        else:
            self._tt_s = self._default_tracking_time()
        self._d_weight = P.real(_LAW, "d_weight", d_weight, lo=0.0, lo_open=False, hi=1.0)
        self._kff, self._tff = feedforward_weights(_LAW, kff, tff_s)
        self._ref_deriv = 0.0  # the reference's filtered slope (feed-forward without ref_rate)
        self._ref_deriv2 = 0.0  # and the slope's (without ref_acc)
        self._integral = 0.0
        self._deriv = 0.0
        self._prev_ref = 0.0
        self._prev_meas = 0.0
        self._prev_v = 0.0
        self._terms = (0.0, 0.0, 0.0)

    def _default_tracking_time(self) -> float:
        if self._ki == 0.0:
            return 1.0  # no integrator: the value is never used
        ti = self._kp / self._ki if self._kp > 0.0 else 1.0 / self._ki
        if self._kd > 0.0 and self._kp > 0.0:
            return math.sqrt(ti * self._kd / self._kp)
        return 0.5 * ti

    @classmethod
    def from_params(cls, channel: str, params: Mapping[str, Any]) -> PID:
        p = cls._checked_params(params, cls.PARAM_KEYS)
        for key in ("kp", "ki", "kd"):
            if key not in p:
                raise P.fail(_LAW, key, None, "is required")
        return cls(p.pop("kp"), p.pop("ki"), p.pop("kd"), channel=channel, **p)

    @property
    def gains(self) -> tuple[float, float, float]:
        """(kp, ki, kd)."""
        return self._kp, self._ki, self._kd

    @property
    def tt_s(self) -> float:
        """The back-calculation tracking time constant in use, s."""
        return self._tt_s

    @property
    def params(self) -> dict[str, Any]:
        return {
            "kp": self._kp,
            "ki": self._ki,
            "kd": self._kd,
            "tf_s": self._tf_s,
            "tt_s": self._tt_s if self._tt_given else None,
            "d_weight": self._d_weight,
            "kff": self._kff,
            "tff_s": self._tff,
            **self._base_params(),
        }

    @property
    def diagnostics(self) -> dict[str, float]:
        p, i, d = self._terms
        return {"p": p, "i": i, "d": d}

    def _reset(self, y_ref0: float, y0: float, u0: float) -> None:
        self._integral = u0 if self._ki > 0.0 else 0.0
        self._deriv = 0.0
        self._prev_ref = y_ref0
        self._prev_meas = y0
        self._prev_v = u0
        self._ref_deriv = 0.0
        self._ref_deriv2 = 0.0
        self._terms = (self._kp * self._error(y_ref0, y0), self._integral, 0.0)

    def _restart_reference(self, y_ref0: float, ref_rate: float, ref_acc: float) -> None:
        self._prev_ref = y_ref0
        self._ref_deriv = ref_rate
        self._ref_deriv2 = ref_acc

    def _step(self, y_ref: float, y: float, dt_s: float, ref_rate: float | None,
              ref_acc: float | None) -> tuple[float, Commit]:
        e = self._error(y_ref, y)
        integral = 0.0
        if self._ki > 0.0:
            bleed = -math.expm1(-dt_s / self._tt_s)
            integral = self._integral + self._ki * e * dt_s
            # Back-calculation unwinds what the integrator stored, towards zero and no further:
            # when the P term alone exceeds the limit, the textbook form would drive I to
            # u_limit - kp e, a large value of the opposite sign that then takes ~Ti to unwind.
            correction = bleed * (self._u_applied - self._prev_v)
            integral += min(max(correction, min(-integral, 0.0)), max(-integral, 0.0))
        slope = (self._d_weight * (y_ref - self._prev_ref) - (y - self._prev_meas)) / dt_s
        keep = math.exp(-dt_s / self._tf_s)
        deriv = keep * self._deriv + (1.0 - keep) * slope
        terms = (self._kp * e, integral, self._kd * deriv)
        v = terms[0] + terms[1] + terms[2]
        ref_deriv, ref_deriv2 = self._ref_deriv, self._ref_deriv2
        if self._kff:
            ref_deriv = keep * ref_deriv + (1.0 - keep) * (y_ref - self._prev_ref) / dt_s
            rate = ref_deriv if ref_rate is None else ref_rate
            if self._tff:
                ref_deriv2 = keep * ref_deriv2 + (1.0 - keep) * (ref_deriv - self._ref_deriv) / dt_s
                rate += self._tff * (ref_deriv2 if ref_acc is None else ref_acc)
            v += self._kff * rate

        def commit() -> None:
            self._integral = integral
            self._deriv = deriv
            self._ref_deriv = ref_deriv
            self._ref_deriv2 = ref_deriv2
            self._prev_ref = y_ref
            self._prev_meas = y
            self._prev_v = v
            self._terms = terms

        return v, commit
