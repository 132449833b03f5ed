"""The high-order differentiator (HOD) of the paper, eqs. (6)-(15), discretised exactly.

Continuous form (eq. 6, any order n0 >= 3): for i = 1..n0, with x_{n0+1} = 0,

    dx_i/dt = x_{i+1} + l_i (z - x_1),

with the one-parameter gains of eqs. (12)-(13)

    L = n0^n0 a / (n0-1)^(n0-1),   l_i = L C(n0-1, i-1) a^(i-1),

which put a double closed-loop pole at the root-locus breakaway point s = -n0 a and the
open-loop zeros at -a. The restrained observation of eq. (14)-(15) is

    z_hat = x_1,
    zdot_hat = (x_2 + l_1 (z - x_1)) sigma_1(t),   zddot_hat = (x_3 + l_2 (z - x_1)) sigma_2(t),
    sigma_i(t) = (1 - exp(-beta t^(2i))) / (1 + exp(-beta t^(2i))),  t = time since reset.

Discretisation. Forward Euler is stable only while n0 a dt < 2 (the fast poles sit at
-n0 a: a < 48 at 120 Hz for n0 = 5, a < 24 at 60 Hz) and its local error is O(dt).
Holding z constant between samples (zero-order hold) is exact for a staircase input, but
the mocap signal is not a staircase: x_1 then lags the signal by half a sample and the
feed-through l_1 (z - x_1) turns that lag into a derivative error of about
l_1 zdot dt / 2, orders of magnitude above what the continuous HOD achieves. So the input is
taken as linear between samples (first-order hold) and the step is the exact solution of
eq. (6) for that input, via one matrix exponential per step length (see
``controllers.discretise``). That is exact for ramps, stable for every a > 0 and every
dt > 0 (the eigenvalues of e^{A dt} are e^{p dt}, |.| < 1), and its remaining error is the
interpolation error of the input, O(dt^2 zddot).

Internally the state is scaled, x~_i = x_i / a^(i-1): then A~ = a N and B~ = a b with N and b
independent of a, so the matrix exponential sees a well-balanced a*dt*N instead of entries
spanning ten orders of magnitude (l_5 = 3e8 for a = 30).
"""

from __future__ import annotations

import math
import operator
from collections import OrderedDict
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from controllers import params as P
from controllers.discretise import FohDiscretiser
from controllers.errors import NonFiniteInput

Hold = Literal["foh", "zoh"]


def hod_gains(a: float, order: int = 5) -> NDArray[np.float64]:
    """The gains l_1..l_n0 of eq. (13) for zero location -a (a > 0) and order n0."""
    n = order
    big_l = n**n * a / (n - 1) ** (n - 1)
    return np.array([big_l * math.comb(n - 1, i) * a**i for i in range(n)], dtype=np.float64)


def restraint(t_s: float, beta: float, i: int) -> float:
    """sigma_i(t) of eq. (15): (1 - e^{-beta t^{2i}}) / (1 + e^{-beta t^{2i}}) = tanh(beta t^{2i} / 2)."""
    return math.tanh(0.5 * beta * t_s ** (2 * i))


# tanh(x) is exactly 1.0 in double precision from x = 19.1 on: past this the restraint is skipped.
_TANH_ONE = 20.0
_FloatStep = tuple[tuple[tuple[float, ...], ...], tuple[float, ...], tuple[float, ...]]


class _FloatSteps:
    """The discretiser's step matrices as Python floats, per step length, at most ``cache_size`` of
    them, the least recently used dropped first (as in the discretiser).

    One HOD step is five dot products of five numbers: in plain floats that costs a fraction of
    numpy's per-call overhead on arrays this small. Shared by twin HODs like the discretiser.
    """

    def __init__(self, disc: FohDiscretiser, hold: Hold, cache_size: int = 256) -> None:
        self.disc = disc
        self._hold = hold
        self._size = cache_size
        self._cache: OrderedDict[float, _FloatStep] = OrderedDict()

    def get(self, dt_s: float) -> _FloatStep:
        key = round(dt_s, 12)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        ad, bd0, bd1 = self.disc.matrices(dt_s)
        rows = tuple(tuple(r) for r in ad.tolist())
        if self._hold == "foh":
            step: _FloatStep = (rows, tuple(bd0[:, 0].tolist()), tuple(bd1[:, 0].tolist()))
        else:
            step = (rows, tuple((bd0[:, 0] + bd1[:, 0]).tolist()), (0.0,) * len(rows))  # see propose
        self._cache[key] = step
        if len(self._cache) > self._size:
            self._cache.popitem(last=False)
        return step


class HOD:
    """One scalar HOD: feed it samples of z, read [z_hat, zdot_hat, zddot_hat].

    Units follow the input: for z in m the outputs are m, m/s, m/s^2. ``a`` (1/s) sets the
    bandwidth (zeros at -a, double pole at -order*a); ``beta`` (1/s^2) the restraint of the
    start-up peak. ``hold`` is "foh" (default, input linear between samples) or "zoh"
    (input held at the previous sample; kept for comparison, not for use).
    """

    def __init__(self, a: float = 3.0, order: int = 5, beta: float = 100.0, *, hold: Hold = "foh") -> None:
        self._a = P.real("hod", "a", a, lo=0.0, hi=100.0, hint="the paper uses 2..30")
        self._order = P.integer("hod", "order", order, lo=3, hi=10)
        self._beta = P.real("hod", "beta", beta, lo=0.0, hi=1e6, hint="the paper uses 100")
        if hold not in ("foh", "zoh"):
            raise P.fail("hod", "hold", hold, "must be 'foh' or 'zoh'")
        self._hold: Hold = hold
        n = self._order
        self._gains = hod_gains(self._a, n)
        self._gains.setflags(write=False)
        self._l1, self._l2 = float(self._gains[0]), float(self._gains[1])
        self._a2 = self._a**2
        # Scaled coordinates x~_i = x_i / a^(i-1) (see the module docstring).
        self._scale = self._a ** np.arange(n, dtype=np.float64)
        lam0 = n**n / (n - 1) ** (n - 1)
        coeff = np.array([lam0 * math.comb(n - 1, i) for i in range(n)])
        a_mat = np.diag(np.ones(n - 1), 1)
        a_mat[:, 0] = -coeff
        self._disc = FohDiscretiser(self._a * a_mat, self._a * coeff[:, None])
        self._steps = _FloatSteps(self._disc, hold)
        self._x: list[float] = [0.0] * n
        self._z_prev = 0.0
        self._t_s = 0.0
        self._ready = False

    def twin(self) -> HOD:
        """A fresh HOD with the same parameters sharing this one's discretisation cache.

        An HODFC runs two HODs (reference and measurement) on the same ticks; sharing the
        cache computes each step length's matrix exponential once for both.
        """
        other = HOD(self._a, self._order, self._beta, hold=self._hold)
        other._disc = self._disc
        other._steps = self._steps
        return other

    @property
    def a(self) -> float:
        return self._a

    @property
    def order(self) -> int:
        return self._order

    @property
    def beta(self) -> float:
        return self._beta

    @property
    def gains(self) -> NDArray[np.float64]:
        """l_1..l_n0 of eq. (13) (read-only array)."""
        return self._gains

    @property
    def state(self) -> NDArray[np.float64]:
        """x_1..x_n0 of eq. (6), in the input's units times s^-(i-1) (a copy)."""
        out: NDArray[np.float64] = np.array(self._x) * self._scale
        return out

    @property
    def time_s(self) -> float:
        """Time since the last reset, s (the t of the restraint functions)."""
        return self._t_s

    @property
    def cached_steps(self) -> int:
        """How many step lengths the discretisation cache holds."""
        return self._disc.cached_steps

    def step_matrices(self, dt_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(Ad, Bd0, Bd1) of one step of ``dt_s`` s in the scaled coordinates (shared, read-only):
        ``x~_{k+1} = Ad x~_k + Bd0 z_k + Bd1 z_{k+1}``. For code that steps many HODs at once
        (``controllers.batch``) and must take exactly the steps this HOD takes."""
        return self._disc.matrices(P.time_step(dt_s))

    def reset(self, z0: float, *, rate: float = 0.0, acc: float = 0.0) -> None:
        """Restart on ``z0`` with the signal's first two derivatives ``rate`` and ``acc`` (input
        units per s and per s^2; default 0: at rest): x = [z0, rate, acc, 0, ..., 0], t = 0.

        x_i = z^(i-1) is the state eq. (6) holds while it tracks a polynomial of degree < n0
        exactly (then every l_i (z - x_1) term is zero), so a HOD restarted on a signal's known
        derivatives starts where it would be had it been running all along, and its estimates
        have no start-up transient to restrain. The restraint sigma_i (eq. 15) counts from here
        all the same, as at the start of the paper's experiments.
        """
        z = P.finite_input("hod.reset z0", z0)
        zdot = P.finite_input("hod.reset rate", rate)
        zddot = P.finite_input("hod.reset acc", acc)
        x = self._at_rest(z)
        # Scaled coordinates x~_i = x_i / a^(i-1) (see the module docstring).
        x[1] = zdot / self._a
        x[2] = zddot / self._a2
        self._x = x
        self._z_prev = z
        self._t_s = 0.0
        self._ready = True

    def update(self, z: float, dt_s: float) -> NDArray[np.float64]:
        """Absorb sample ``z`` taken ``dt_s`` (> 0) seconds after the previous one.

        Returns [z_hat, zdot_hat, zddot_hat] (eq. 14) at the new sample's time. The first
        sample after construction (without reset) starts the HOD at rest on it. A NaN/inf
        sample raises NonFiniteInput and leaves the state untouched.
        """
        step = self.propose(z, dt_s)
        self.accept(step)
        return step.estimates.copy()

    def propose(self, z: float, dt_s: float) -> HodStep:
        """The step ``update`` would take, without taking it (see ``accept``).

        A law running two HODs proposes both steps and accepts them only when both (and
        its own arithmetic) succeeded, so a refused input never leaves them out of step.
        """
        zk = P.finite_input("hod z", z)
        dt = P.time_step(dt_s)
        if self._ready:
            x0, z_prev, t0 = self._x, self._z_prev, self._t_s
        else:
            x0, z_prev, t0 = self._at_rest(zk), zk, 0.0
        rows, b0, b1 = self._steps.get(dt)
        # x = Ad x0 + Bd0 z_prev + Bd1 z in plain floats, each dot product summed left to right
        # (zoh: b0 holds Bd0 + Bd1 and b1 is zero, so its term adds exactly nothing).
        if len(x0) == 5:  # the paper's order, written out
            c0, c1, c2, c3, c4 = x0
            x = [r[0] * c0 + r[1] * c1 + r[2] * c2 + r[3] * c3 + r[4] * c4 + p * z_prev + q * zk
                 for r, p, q in zip(rows, b0, b1, strict=True)]
        else:
            mul = operator.mul
            x = [sum(map(mul, r, x0)) + p * z_prev + q * zk for r, p, q in zip(rows, b0, b1, strict=True)]
        t = t0 + dt
        values = self._observe(x, zk, t)
        # A finite sum means every state is finite; only a non-finite one needs the exact test.
        if not math.isfinite(sum(x)) and not all(map(math.isfinite, x)):
            raise NonFiniteInput(f"hod z = {z}: too large, the estimates overflow")
        out = np.array(values)
        out.setflags(write=False)
        return HodStep(self, x, zk, t, out, values)

    def accept(self, step: HodStep) -> None:
        """Take a step proposed by this HOD from its current state."""
        if step.hod is not self:
            raise ValueError("HOD.accept: the step was proposed by another HOD")
        self._x, self._z_prev, self._t_s, self._ready = step.x, step.z, step.t_s, True

    def _at_rest(self, z: float) -> list[float]:
        # x~_1 = x_1 = z; the derivative states are zero
        return [z] + [0.0] * (self._order - 1)

    def _observe(self, x: list[float], z: float, t_s: float) -> tuple[float, float, float]:
        x1, x2, x3 = x[0], x[1], x[2]
        innov = z - x1
        zdot = self._a * x2 + self._l1 * innov
        zddot = self._a2 * x3 + self._l2 * innov
        # restraint(t_s, beta, i), skipped where it is exactly 1 (after the start-up).
        s1 = 0.5 * self._beta * t_s ** 2
        if s1 < _TANH_ONE:
            zdot *= math.tanh(s1)
        s2 = 0.5 * self._beta * t_s ** 4
        if s2 < _TANH_ONE:
            zddot *= math.tanh(s2)
        return (x1, zdot, zddot)


class HodStep(NamedTuple):
    """One proposed HOD step: the new (scaled) state, sample, time and estimates (as a read-only
    array and as floats)."""

    hod: HOD
    x: list[float]
    z: float
    t_s: float
    estimates: NDArray[np.float64]
    values: tuple[float, float, float]
