"""A model per control channel, fitted to the commands the station sent and the motion mocap measured.

Behind a semi-autopilot each channel is "speed command -> speed -> position" (the paper's Fig. 2):

    v(s) = K e^{-L s} / ((tau1 s + 1)(tau2 s + 1)) u(s),    y(s) = v(s) / s,

with u the command (m/s on x, y, z; rad/s on yaw), y the measured position (m) or yaw (rad),
K the command gain, tau1 >= tau2 the lags (s; tau2 = 0: first order) and L the dead time (s):
transport, mocap latency and whatever part of the autopilot's cascade a lag does not capture.
First order plus dead time is the model of record; the second lag is kept when the data wants it
(it lowers the fit's residual by more than :data:`SECOND_LAG_GAIN`).

The fit is an output-error least-squares fit on the *position*, where mocap noise is white and no
differentiation amplifies it: for given (tau1, tau2, L) the position is linear in (K, y0, c), with y0
the start position and c a constant drift (a biased velocity estimate, a steady draught), so those
are solved exactly inside (variable projection) and only the lags and the delay are searched
(``scipy.optimize.least_squares``, several starts). The command is held from its tick to the next
(as the autopilot holds a setpoint); the model is integrated on a grid :data:`OVERSAMPLE` times finer
than the ticks, with the delayed command averaged over each fine step, so the residual is continuous
in L and a delay is found to a fraction of a tick.

Fit quality is judged on the *velocity*, which a wrong lag or delay spoils even when the positions
agree: R^2 of the model's velocity against the measured one, both differentiated from positions and
smoothed alike over :data:`SMOOTH_S`. A fit below :data:`MIN_R2`, or on fewer than :data:`MIN_SAMPLES`
samples, is refused by :func:`check_fit` with a sentence that says what to change.

The noise of each channel (m or rad, 1 sigma) is estimated from second differences of the measured
output over a hold, where the motion between three ticks is far below the noise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from gcs.wire.errors import UserFacingError

F64 = NDArray[np.float64]

#: The model is integrated on a grid this many times finer than the ticks.
OVERSAMPLE = 4
#: Measured and modelled velocities are smoothed over this window before R^2, s.
SMOOTH_S = 0.05
#: Fits with a velocity R^2 below this are refused.
MIN_R2 = 0.9
#: Fewer samples than this in a channel's segment are refused (2.5 s at 120 Hz).
MIN_SAMPLES = 300
#: A second lag is kept when it lowers the position RMSE by more than this fraction.
SECOND_LAG_GAIN = 0.1
_BOUNDS_TAU = (0.005, 5.0)
_BOUNDS_DELAY = (0.0, 0.5)
UNITS = {"x": "m", "y": "m", "z": "m", "yaw": "rad"}


class FitError(UserFacingError, ValueError):
    """Data a model cannot be fitted to, or a fit too poor to design from; the message says what to do."""


@dataclass(frozen=True)
class ChannelData:
    """One channel's identification segment: flight clock ``t_s`` (s, increasing), the command
    ``u`` sent at each tick (held until the next; m/s, rad/s on yaw) and the measured output ``y``
    (m; rad on yaw, unwrapped), each (N,)."""

    channel: str
    t_s: F64
    u: F64
    y: F64


@dataclass(frozen=True)
class ChannelModel:
    """The fitted model of one channel (see the module docstring) and how well it fits.

    ``gain`` (per unit of command), ``tau_s`` and ``tau2_s`` (s; ``tau2_s = 0``: first order),
    ``delay_s`` (s); ``r2`` the velocity R^2; ``rmse`` the position residual (m or rad);
    ``samples`` how many ticks were fitted; ``noise`` the output noise (1 sigma, m or rad, NaN
    when not measured)."""

    channel: str
    gain: float
    tau_s: float
    tau2_s: float
    delay_s: float
    r2: float
    rmse: float
    samples: int
    noise: float = math.nan
    first_order_rmse: float = math.nan

    @property
    def order(self) -> int:
        """1 (first order plus dead time) or 2 (two lags plus dead time)."""
        return 2 if self.tau2_s > 0.0 else 1

    @property
    def lag_s(self) -> float:
        """The total lag tau1 + tau2 (s): the speed's time constant to first order."""
        return self.tau_s + self.tau2_s

    def rise_time_s(self, fraction: float = 1.0 - math.exp(-1.0)) -> float:
        """When the speed's step response first reaches ``fraction`` of its final value, s (delay
        included; the default 63.2 % is the airframes' documented closed-loop time constant)."""
        if self.tau2_s <= 0.0:
            return self.delay_s - self.tau_s * math.log(1.0 - fraction)
        t = np.linspace(0.0, 20.0 * self.lag_s, 20001)
        a, b = self.tau_s, self.tau2_s
        if abs(a - b) < 1e-9 * a:
            resp = 1.0 - (1.0 + t / a) * np.exp(-t / a)
        else:
            resp = 1.0 - (a * np.exp(-t / a) - b * np.exp(-t / b)) / (a - b)
        k = int(np.searchsorted(resp, fraction))
        return self.delay_s + float(t[min(k, len(t) - 1)])

    def speed_response(self, w_radps: F64) -> NDArray[np.complex128]:
        """v/u at the angular frequencies ``w_radps`` (rad/s)."""
        s = 1j * np.asarray(w_radps, dtype=np.float64)
        out = self.gain * np.exp(-self.delay_s * s) / ((self.tau_s * s + 1.0) * (self.tau2_s * s + 1.0))
        return np.asarray(out, dtype=np.complex128)

    def as_dict(self) -> dict[str, float | int]:
        """For the ``[tune.model.<channel>]`` table (units in the keys)."""
        return {"gain": self.gain, "tau_s": self.tau_s, "tau2_s": self.tau2_s, "delay_s": self.delay_s,
                "order": self.order, "r2": self.r2, f"rmse_{UNITS[self.channel]}": self.rmse,
                f"noise_{UNITS[self.channel]}": self.noise, "samples": self.samples,
                "rise_time_s": self.rise_time_s()}


@dataclass
class _Problem:
    """The segment on the fine grid, and what the residual needs."""

    data: ChannelData
    t0: float
    h: float
    grid: F64
    cum_u: F64  # the command's integral at the tick times (piecewise linear between)
    tk: F64
    basis: F64 = field(init=False)

    def __post_init__(self) -> None:
        t = self.tk - self.t0
        self.basis = np.column_stack((np.ones_like(t), t))


def _problem(data: ChannelData) -> _Problem:
    t = np.asarray(data.t_s, dtype=np.float64)
    u = np.asarray(data.u, dtype=np.float64)
    dt = np.diff(t)
    h = float(np.median(dt)) / OVERSAMPLE
    t0 = float(t[0])
    grid = t0 + h * np.arange(int(math.ceil((t[-1] - t0) / h)) + 2)
    cum = np.concatenate(([0.0], np.cumsum(u[:-1] * dt)))
    return _Problem(data, t0, h, grid, cum, t)


def _cum_at(p: _Problem, times: F64) -> F64:
    """The command's integral at ``times``: held at u[0] before the first tick, at u[-1] after the last."""
    u = p.data.u
    inside = np.interp(times, p.tk, p.cum_u)
    before = times < p.tk[0]
    after = times > p.tk[-1]
    out: F64 = np.where(before, (times - p.tk[0]) * u[0], np.where(after, p.cum_u[-1] + (times - p.tk[-1]) * u[-1],
                                                                    inside))
    return out


def _lag(x: F64, tau: float, h: float) -> F64:
    """A unit-gain lag of time constant ``tau`` on the fine grid, input held over each step, at rest first."""
    from scipy.signal import lfilter

    a = math.exp(-h / tau)
    out: F64 = lfilter([0.0, 1.0 - a], [1.0, -a], x)
    return out


def _unit_position(p: _Problem, tau1: float, tau2: float, delay: float) -> tuple[F64, F64]:
    """(position, speed) at the ticks of the model with K = 1 and zero start."""
    h = p.h
    w = (_cum_at(p, p.grid + h - delay) - _cum_at(p, p.grid - delay)) / h  # the delayed command, averaged
    v = _lag(w, tau1, h)
    if tau2 > 0.0:
        v = _lag(0.5 * (v + np.concatenate((v[1:], v[-1:]))), tau2, h)
    pos = np.concatenate(([0.0], np.cumsum(0.5 * h * (v[1:] + v[:-1]))))
    return np.interp(p.tk, p.grid, pos), np.interp(p.tk, p.grid, v)


def _solve_linear(p: _Problem, phi: F64) -> tuple[F64, F64]:
    """(K, y0, c) by least squares for y = K phi + y0 + c (t - t0); and the residual."""
    design = np.column_stack((phi, p.basis))
    coef, *_ = np.linalg.lstsq(design, p.data.y, rcond=None)
    return np.asarray(coef, dtype=np.float64), np.asarray(p.data.y - design @ coef, dtype=np.float64)


def _fit(p: _Problem, order: int, starts: Sequence[Sequence[float]]) -> tuple[F64, F64, float]:
    """Best (params (tau1[, tau2], L), linear coef, rmse) over the starts."""
    from scipy.optimize import least_squares

    def params(x: F64) -> tuple[float, float, float]:
        if order == 1:
            return math.exp(x[0]), 0.0, float(x[1])
        tau1 = math.exp(x[0])
        return tau1, tau1 * (1.0 / (1.0 + math.exp(-x[1]))), float(x[2])  # tau2 in (0, tau1)

    def residual(x: F64) -> F64:
        tau1, tau2, delay = params(x)
        phi, _ = _unit_position(p, tau1, tau2, delay)
        return _solve_linear(p, phi)[1]

    lo_tau, hi_tau = math.log(_BOUNDS_TAU[0]), math.log(_BOUNDS_TAU[1])
    if order == 1:
        bounds = ([lo_tau, _BOUNDS_DELAY[0]], [hi_tau, _BOUNDS_DELAY[1]])
    else:
        bounds = ([lo_tau, -6.0, _BOUNDS_DELAY[0]], [hi_tau, 6.0, _BOUNDS_DELAY[1]])
    best: tuple[F64, F64, float] | None = None
    for start in starts:
        x0 = np.clip(np.asarray(start, dtype=np.float64), np.array(bounds[0]) + 1e-9, np.array(bounds[1]) - 1e-9)
        sol = least_squares(residual, x0, bounds=bounds, x_scale="jac", diff_step=1e-4, max_nfev=400)
        tau1, tau2, delay = params(sol.x)
        phi, _ = _unit_position(p, tau1, tau2, delay)
        coef, res = _solve_linear(p, phi)
        rmse = float(np.sqrt(np.mean(res**2)))
        if best is None or rmse < best[2]:
            best = (np.array([tau1, tau2, delay]), coef, rmse)
    assert best is not None
    return best


def _smoothed_speed(t: F64, y: F64) -> F64:
    """Centred differences over about :data:`SMOOTH_S` (fewer at the ends)."""
    dt = float(np.median(np.diff(t)))
    half = max(1, round(SMOOTH_S / dt / 2))
    n = len(y)
    lo = np.clip(np.arange(n) - half, 0, n - 1)
    hi = np.clip(np.arange(n) + half, 0, n - 1)
    out: F64 = (y[hi] - y[lo]) / np.maximum(t[hi] - t[lo], 1e-9)
    return out


def noise_level(y: F64) -> float:
    """The output's white-noise sigma from second differences (a hold: the motion over three ticks
    is far below the noise): std(y[k+1] - 2 y[k] + y[k-1]) / sqrt(6), with a robust spread."""
    d2 = np.diff(np.asarray(y, dtype=np.float64), 2)
    if d2.size < 10:
        return math.nan
    mad = float(np.median(np.abs(d2 - np.median(d2))))
    return 1.4826 * mad / math.sqrt(6.0)


def fit_channel(data: ChannelData, *, noise: float = math.nan) -> ChannelModel:
    """Fit the model to one channel's segment (see the module docstring). Raises :class:`FitError`
    when the segment is unusable (too short, not finite, no excitation); check the quality with
    :func:`check_fit`."""
    ch = data.channel
    t, u, y = (np.asarray(a, dtype=np.float64) for a in (data.t_s, data.u, data.y))
    if not (t.shape == u.shape == y.shape) or t.ndim != 1:
        raise FitError(f"tune {ch}: the time, command and measurement columns differ in length")
    if len(t) < MIN_SAMPLES:
        raise FitError(f"tune {ch}: {len(t)} samples in the manoeuvre, at least {MIN_SAMPLES} are needed "
                       "(was the mocap lost, or the manoeuvre cut short?)")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise FitError(f"tune {ch}: the manoeuvre has ticks without a pose or a command (mocap lost or "
                       "the vehicle held); fly it again with the mocap in view")
    if np.any(np.diff(t) <= 0.0):
        raise FitError(f"tune {ch}: the sample times do not increase")
    if float(np.ptp(u)) < 1e-3:
        raise FitError(f"tune {ch}: the command hardly changed during the manoeuvre (range {np.ptp(u):.2g}); "
                       "nothing to identify (is the channel limited to zero?)")
    p = _problem(ChannelData(ch, t, u, y))
    starts1 = [(math.log(tau), 0.02) for tau in (0.05, 0.15, 0.4, 1.0)]
    x1, coef1, rmse1 = _fit(p, 1, starts1)
    tau1, _, delay1 = (float(v) for v in x1)
    starts2 = [(math.log(0.8 * tau1), -1.0, max(0.0, delay1 - 0.01)),
               (math.log(0.6 * tau1), 0.0, max(0.0, delay1 - 0.03))]
    x2, coef2, rmse2 = _fit(p, 2, starts2)
    use_second = rmse2 < (1.0 - SECOND_LAG_GAIN) * rmse1 and x2[1] > 2.0 * p.h
    x, coef, rmse = (x2, coef2, rmse2) if use_second else (np.array([tau1, 0.0, delay1]), coef1, rmse1)
    gain = float(coef[0])
    phi, _ = _unit_position(p, float(x[0]), float(x[1]), float(x[2]))
    model_y = gain * phi + coef[1] + coef[2] * (t - t[0])
    v_meas = _smoothed_speed(t, y)
    v_model = _smoothed_speed(t, model_y)
    ss = float(np.sum((v_meas - np.mean(v_meas)) ** 2))
    r2 = 1.0 - float(np.sum((v_meas - v_model) ** 2)) / ss if ss > 0.0 else 0.0
    return ChannelModel(ch, gain, float(x[0]), float(x[1]), float(x[2]), r2, rmse, len(t), noise, rmse1)


def model_output(model: ChannelModel, data: ChannelData) -> F64:
    """The fitted model's output along ``data`` (its start position and drift fitted again), for plots."""
    p = _problem(data)
    phi, _ = _unit_position(p, model.tau_s, model.tau2_s, model.delay_s)
    coef, *_ = np.linalg.lstsq(p.basis, p.data.y - model.gain * phi, rcond=None)
    out: F64 = model.gain * phi + p.basis @ coef
    return out


def check_fit(model: ChannelModel) -> None:
    """Refuse a model too poor to design from, with what to change."""
    ch = model.channel
    if model.samples < MIN_SAMPLES:
        raise FitError(f"tune {ch}: only {model.samples} samples; fly the manoeuvre again with the mocap in view")
    if not model.r2 >= MIN_R2:
        raise FitError(
            f"tune {ch}: the model explains the measured speed poorly (R^2 = {model.r2:.2f}, at least {MIN_R2} "
            f"needed): the response is not a velocity loop's (gain {model.gain:.2f}, lag {model.lag_s:.2f} s, "
            f"delay {model.delay_s * 1000:.0f} ms). Check that the autopilot is in its velocity mode and the "
            "mocap frame is right, or give the manoeuvre more room (--amplitude)")
    if not 0.1 <= model.gain <= 10.0:
        raise FitError(f"tune {ch}: the identified command gain {model.gain:.2f} is implausible (a commanded "
                       "1 m/s should give 0.1 .. 10 m/s); check the mocap source's frame and the MAVLink frame")
