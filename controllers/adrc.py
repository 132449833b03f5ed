"""Linear active disturbance rejection control (Gao 2003 bandwidth parameterisation), first order.

Z. Gao, "Scaling and bandwidth-parameterization based controller tuning", ACC 2003.

Model seen by the law: dy/dt = b0 u + f, with f the total disturbance (everything that is
not b0 u). Why first order: each channel's command is a *speed* set-point to the
semi-autopilot, whose own velocity loop makes command -> speed a stable, fast lag; from
command to position the plant is an integrator plus that lag. A second-order ADRC
(y'' = b u + f, 3rd-order ESO) would need b = the autopilot's velocity-loop bandwidth and
would fight that loop; the first-order form puts the lag into f, where the observer
estimates and cancels it, and needs only b0 ~ 1 (a commanded m/s becomes ~1 m/s).

Extended state observer (2nd order), gains from the observer bandwidth ω_o (both poles at -ω_o):

    dz1/dt = z2 + b0 u + 2 ω_o (y - z1),   dz2/dt = ω_o^2 (y - z1),

control with controller bandwidth ω_c (the closed loop is dy/dt ≈ ω_c (y_ref - y) + kff dy_ref/dt):

    u = (ω_c e + kff dy_ref/dt - z2) / b0,   e = y_ref - z1 (wrapped on yaw).

dy_ref/dt is the caller's ``ref_rate`` (the trajectory's analytic derivative) when given, else
a HOD on the reference (``a_ref``), the same differentiator HODFC uses, so the laws see the same
reference information. ``kff`` (0..1, default 1) weighs it: 0 turns the feed-forward off, for
comparisons with the paper's laws without one. HODFC's and PID's lead ``tff_s`` has no place
here: the observer already estimates what the autopilot's lag does to the speed, and a lead on
top counts it twice (the tests show the error growing fourfold). The observer is discretised exactly
(matrix exponential) with u held over the tick and y linear between samples; the held u is
the *applied* command, so under saturation the observer keeps modelling the true plant
input and z2 does not wind up.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controllers import params as P
from controllers.discretise import FohDiscretiser
from controllers.hod import HOD
from controllers.law import ChannelLaw, Commit, feedforward_weights

_LAW = "adrc"


class ADRC(ChannelLaw):
    """First-order linear ADRC on one channel (ω_o, ω_c in rad/s, b0 in (m/s)/(m/s) or 1)."""

    name = _LAW
    PARAM_KEYS = ("omega_o", "omega_c", "b0", "kff", "a_ref", "u_min", "u_max")

    def __init__(
        self,
        omega_o: float,
        omega_c: float,
        b0: float = 1.0,
        *,
        channel: str = "z",
        kff: float = 1.0,
        a_ref: float = 5.0,
        u_min: float | None = None,
        u_max: float | None = None,
    ) -> None:
        super().__init__(channel, u_min, u_max)
        self._omega_o = P.real(
            _LAW, "omega_o", omega_o, lo=0.0, hi=1000.0, hint="rad/s, typically 3..10 x omega_c"
        )
        self._omega_c = P.real(_LAW, "omega_c", omega_c, lo=0.0, hi=1000.0, hint="rad/s")
        self._b0 = P.real(
            _LAW, "b0", b0, lo=0.0, hi=1e3, hint="command-to-speed gain, ~1 for a velocity autopilot"
        )
        self._kff, _ = feedforward_weights(_LAW, kff, 0.0)
        a_ref_ = P.real(
            _LAW, "a_ref", a_ref, lo=0.0, hi=100.0, hint="HOD zero location for the reference rate, 1/s"
        )
        wo, b = self._omega_o, self._b0
        a_mat = np.array([[-2.0 * wo, 1.0], [-(wo**2), 0.0]])
        b_mat = np.array([[b, 2.0 * wo], [0.0, wo**2]])  # inputs: [u, y]
        self._eso = FohDiscretiser(a_mat, b_mat)
        self._hod_ref = HOD(a_ref_)
        self._z = np.zeros(2)
        self._prev_meas = 0.0
        self._last = (0.0, 0.0)

    @classmethod
    def from_params(cls, channel: str, params: Mapping[str, Any]) -> ADRC:
        p = cls._checked_params(params, cls.PARAM_KEYS)
        for key in ("omega_o", "omega_c"):
            if key not in p:
                raise P.fail(_LAW, key, None, "is required")
        return cls(p.pop("omega_o"), p.pop("omega_c"), channel=channel, **p)

    @property
    def params(self) -> dict[str, Any]:
        return {
            "omega_o": self._omega_o,
            "omega_c": self._omega_c,
            "b0": self._b0,
            "kff": self._kff,
            "a_ref": self._hod_ref.a,
            **self._base_params(),
        }

    def eso_matrices(self, dt_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(Ad, Bd0, Bd1) of the observer for one step of ``dt_s`` s (shared, read-only), inputs
        ``[u, y]``: ``z_{k+1} = Ad z_k + Bd0 [u, y_k] + Bd1 [u, y_{k+1}]`` (``controllers.batch``)."""
        return self._eso.matrices(P.time_step(dt_s))

    @property
    def diagnostics(self) -> dict[str, float]:
        """z1 (estimated output), z2 (estimated total disturbance, output units/s), e, ref rate."""
        e, rate = self._last
        return {"z1": float(self._z[0]), "z2": float(self._z[1]), "e": e, "ref_rate": rate}

    def _reset(self, y_ref0: float, y0: float, u0: float) -> None:
        # z2 = -b0 u0 makes the zero-error command u0 (bumpless).
        self._z = np.array([y0, -self._b0 * u0])
        self._prev_meas = y0
        self._hod_ref.reset(y_ref0)
        self._last = (self._error(y_ref0, y0), 0.0)

    def _restart_reference(self, y_ref0: float, ref_rate: float, ref_acc: float) -> None:
        self._hod_ref.reset(y_ref0, rate=ref_rate, acc=ref_acc)

    def _step(self, y_ref: float, y: float, dt_s: float, ref_rate: float | None,
              ref_acc: float | None) -> tuple[float, Commit]:
        ad, bd0, bd1 = self._eso.matrices(dt_s)
        u_held = self._u_applied
        z = ad @ self._z + bd0 @ np.array([u_held, self._prev_meas]) + bd1 @ np.array([u_held, y])
        ref = self._hod_ref.propose(y_ref, dt_s)
        rate = ref.values[1] if ref_rate is None else ref_rate
        e = self._error(y_ref, float(z[0]))
        u = (self._omega_c * e + self._kff * rate - float(z[1])) / self._b0

        def commit() -> None:
            self._z = z
            self._prev_meas = y
            self._hod_ref.accept(ref)
            self._last = (e, rate)

        return u, commit
