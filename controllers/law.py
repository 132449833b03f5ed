"""The interface every channel law shares, so the ground station runs four channels per tick
without knowing which law each holds.

A tick is ``u = law.update(y_ref, y, dt_s)``: ``dt_s`` (s, > 0, may vary) is the time since
the previous tick, i.e. how long the previously applied command was held. The caller then
may report what it really sent after its own limits with ``law.applied(u_sent)``; if it does
not, the returned ``u`` counts as applied. The applied value is what the law's integrating
part sees over the next interval (HODFC's control filter, PID's back-calculation, ADRC's
observer), which is what keeps them from winding up under saturation.

The reference may come with its rate and acceleration, ``update(..., ref_rate=r_dot,
ref_acc=r_ddot)`` (m/s and m/s^2, or rad/s and rad/s^2): the trajectory's analytic derivatives,
which a law's reference feed-forward (``kff``, ``tff_s``: a two-degree-of-freedom law) uses
instead of estimating them. ``restart_reference`` starts the
reference side of a law anew at the start of a trajectory segment (the paper starts its
differentiators with the experiment), leaving the measurement side and the integrating part
running.

Inputs are refused (``ControllerInputError`` subclasses, all ValueError) before any state
changes: NaN/inf -> ``NonFiniteInput``, dt <= 0 -> ``InvalidTimeStep``, a magnitude above
``MAX_INPUT`` -> ``ControllerInputError``. A returned command is always finite.

Units: per the paper's semi-autopilot structure the command is a speed, the output a
position: z -> vertical speed m/s, yaw -> yaw rate rad/s, x/y -> world-frame (ENU) speed
m/s. On the yaw channel errors are wrapped to (-pi, pi] and the signals fed to
differentiators and observers are unwrapped, so crossing +-pi is a small step, not 2*pi.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

from controllers import params as P
from controllers.angles import Unwrapper, wrap_pi
from controllers.errors import ControllerInputError, NonFiniteInput

# Inputs beyond this magnitude (m, rad, m/s) are not positions or commands of a vehicle in a
# lab; refusing them keeps every internal product far from overflow.
MAX_INPUT = 1e6

Commit = Callable[[], None]


def checked_input(what: str, value: float) -> float:
    """A runtime input as float: finite (NonFiniteInput) and within +-MAX_INPUT (ControllerInputError)."""
    v = P.finite_input(what, value)
    if abs(v) > MAX_INPUT:
        raise ControllerInputError(f"{what} = {value}: must be within +-{MAX_INPUT:g}")
    return v


class ChannelLaw(abc.ABC):
    """One SISO channel: reference and measured position in, speed command out."""

    name: ClassVar[str]

    def __init__(self, channel: str, u_min: float | None, u_max: float | None) -> None:
        self._channel = P.channel(self.name, channel)
        self._u_min, self._u_max = P.limits(self.name, u_min, u_max)
        self._wrap = self._channel == "yaw"
        self._ref_unwrap = Unwrapper(self._wrap)
        self._meas_unwrap = Unwrapper(self._wrap)
        self._u_applied = 0.0
        self._ready = False

    # --- what the caller sees --------------------------------------------------------

    @property
    def channel(self) -> str:
        """ "z", "yaw", "x" or "y"."""
        return self._channel

    @property
    def wrap_error(self) -> bool:
        """True on the yaw channel: position errors are wrapped to (-pi, pi]."""
        return self._wrap

    @property
    def u_limits(self) -> tuple[float | None, float | None]:
        """The law's own output limits (u_min, u_max); None = no limit (the caller limits)."""
        return self._u_min, self._u_max

    @property
    def u_applied(self) -> float:
        """The command taken as applied since the last tick (m/s or rad/s)."""
        return self._u_applied

    @property
    @abc.abstractmethod
    def params(self) -> dict[str, Any]:
        """The resolved parameters, JSON-friendly; ``make_law(name, channel, params)`` rebuilds the law."""

    @property
    @abc.abstractmethod
    def diagnostics(self) -> dict[str, float]:
        """Internal signals of the last tick (errors, estimates, filter states) for telemetry."""

    def update(self, y_ref: float, y: float, dt_s: float, *, ref_rate: float | None = None,
               ref_acc: float | None = None) -> float:
        """One tick: the command for reference ``y_ref`` and measurement ``y``, ``dt_s`` after the last.

        ``ref_rate``, ``ref_acc``: the reference's rate and acceleration at this tick (m/s and m/s^2,
        rad/s and rad/s^2), e.g. the trajectory's analytic derivatives; ``None``: the law estimates
        them where it needs them (its reference HOD). Only the feed-forward uses them (``kff``,
        ``tff_s``), so with ``kff = 0`` they change nothing. The first tick after construction starts
        the law as ``reset(y_ref, y)`` would.
        """
        r = checked_input(f"{self.name}.update y_ref", y_ref)
        m = checked_input(f"{self.name}.update y", y)
        rate = None if ref_rate is None else checked_input(f"{self.name}.update ref_rate", ref_rate)
        acc = None if ref_acc is None else checked_input(f"{self.name}.update ref_acc", ref_acc)
        dt = P.time_step(dt_s)
        if not self._ready:
            self.reset(r, m)
        r_u = self._ref_unwrap.peek(r)
        m_u = self._meas_unwrap.peek(m)
        u_raw, commit = self._step(r_u, m_u, dt, rate, acc)
        u = self._clip(u_raw)
        if not math.isfinite(u):
            raise NonFiniteInput(f"{self.name}.update: the command overflowed (y_ref = {y_ref}, y = {y})")
        commit()
        self._ref_unwrap.commit(r_u)
        self._meas_unwrap.commit(m_u)
        self._u_applied = u
        return u

    def applied(self, u_applied: float) -> None:
        """Report the command actually sent after the caller's limits (m/s or rad/s)."""
        self._u_applied = checked_input(f"{self.name}.applied u", u_applied)

    def reset(self, y_ref0: float, y0: float, *, u0: float = 0.0, ref_rate: float = 0.0,
              ref_acc: float = 0.0) -> None:
        """Bumpless restart on reference ``y_ref0`` and measurement ``y0``.

        The measurement's differentiator restarts at rest on ``y0``, the reference's on ``y_ref0``
        with its rate and acceleration ``ref_rate``/``ref_acc`` (units/s, units/s^2; default 0: at
        rest; see :meth:`restart_reference`); the integrating part (HODFC filter, PID integrator,
        ADRC disturbance estimate) restarts so that a zero error gives the command ``u0``
        (default 0: hover under a velocity-command autopilot).
        """
        r = checked_input(f"{self.name}.reset y_ref0", y_ref0)
        m = checked_input(f"{self.name}.reset y0", y0)
        u = self._clip(checked_input(f"{self.name}.reset u0", u0))
        rate = checked_input(f"{self.name}.reset ref_rate", ref_rate)
        acc = checked_input(f"{self.name}.reset ref_acc", ref_acc)
        r_u = self._ref_unwrap.reset(r)
        self._reset(r_u, self._meas_unwrap.reset(m), u)
        if rate != 0.0 or acc != 0.0:
            self._restart_reference(r_u, rate, acc)
        self._u_applied = u
        self._ready = True

    def restart_reference(self, y_ref0: float, *, ref_rate: float = 0.0, ref_acc: float = 0.0) -> None:
        """A new reference segment starts at ``y_ref0`` (with rate ``ref_rate`` and acceleration
        ``ref_acc``, units/s and units/s^2, when known): the start of a trajectory.

        The reference HOD (HODFC, ADRC) restarts on the reference's value and derivatives and its
        restraint sigma counts from now, as in the paper, where both HODs start with the
        experiment: fed a step into a HOD that has run for minutes, the eq. (13) HOD's overshoot
        becomes a command that first goes the wrong way. The measurement HOD, the control filter
        and the integrators keep running; HODFC's filter takes what an exact differentiator would
        leave of a jump (λ k1 Δ; not the derivative kick). PID forgets the previous reference (no
        derivative kick through ``d_weight``). Before the first tick it changes nothing: the first
        tick starts the whole law (:meth:`reset`).
        """
        r = checked_input(f"{self.name}.restart_reference y_ref0", y_ref0)
        rate = checked_input(f"{self.name}.restart_reference ref_rate", ref_rate)
        acc = checked_input(f"{self.name}.restart_reference ref_acc", ref_acc)
        if not self._ready:
            return
        r_u = self._ref_unwrap.peek(r)
        self._restart_reference(r_u, rate, acc)
        self._ref_unwrap.commit(r_u)

    # --- what a law implements -------------------------------------------------------

    @abc.abstractmethod
    def _step(self, y_ref: float, y: float, dt_s: float, ref_rate: float | None,
              ref_acc: float | None) -> tuple[float, Commit]:
        """The unclipped command and a callable that commits the new state.

        ``y_ref``/``y`` are unwrapped on the yaw channel; ``ref_rate``/``ref_acc`` are the caller's
        reference derivatives or None; ``self._u_applied`` is the command held over the interval
        that just ended. Must not change state itself.
        """

    @abc.abstractmethod
    def _reset(self, y_ref0: float, y0: float, u0: float) -> None: ...

    @abc.abstractmethod
    def _restart_reference(self, y_ref0: float, ref_rate: float, ref_acc: float) -> None:
        """Restart the reference side on ``y_ref0`` (unwrapped on yaw) and its derivatives."""

    # --- shared helpers --------------------------------------------------------------

    def _error(self, y_ref: float, y: float) -> float:
        """Position error reference - measured, wrapped to (-pi, pi] on yaw."""
        e = y_ref - y
        return wrap_pi(e) if self._wrap else e

    def _clip(self, u: float) -> float:
        if self._u_min is not None and u < self._u_min:
            return self._u_min
        if self._u_max is not None and u > self._u_max:
            return self._u_max
        return u

    def _base_params(self) -> dict[str, Any]:
        return {"u_min": self._u_min, "u_max": self._u_max}

    @classmethod
    def _checked_params(cls, given: Mapping[str, Any], allowed: tuple[str, ...]) -> dict[str, Any]:
        P.check_keys(cls.name, given, allowed)
        return dict(given)


def feedforward_weights(law: str, kff: object, tff_s: object) -> tuple[float, float]:
    """The feed-forward parameters every law shares, checked: ``kff`` in [0, 1] (0: none, the paper's
    HODFC and PID) and ``tff_s`` in [0, 2] s, the lead of u_ff = kff (r_dot + tff_s r_ddot)."""
    k = P.real(law, "kff", kff, lo=0.0, lo_open=False, hi=1.0, hint="reference feed-forward weight; 0: none")
    t = P.real(law, "tff_s", tff_s, lo=0.0, lo_open=False, hi=2.0,
               hint="feed-forward lead, s: the plant's lag and delay the feed-forward makes up for")
    return k, t
