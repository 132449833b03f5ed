"""The channel laws vectorised across vehicles and channels: N vehicles x C channels per call.

A station flying many vehicles runs 4 SISO loops per vehicle per tick. Called one by one,
the scalar laws cost tens of microseconds each, almost all of it Python and numpy call
overhead on tiny arrays; here one call steps every loop with a fixed number of numpy
operations on arrays of all loops, so the cost barely grows with N.

Each batch law gives, loop by loop, the outputs of the scalar law it mirrors
(``controllers.hodfc.HODFC``, ``controllers.pid.PID``, ``controllers.adrc.ADRC``) fed the same
inputs, to rounding (the tests hold them within 1e-12): the same discretisation matrices
(taken from the scalar classes' own discretisers), the same arithmetic, the same yaw wrapping
and unwrapping, the same first-tick start, output clip and anti-windup feedback::

    batch = make_batch("hodfc", n_vehicles=50)              # Table 1 gains on every vehicle
    u = batch.update(y_ref, y, dt_s)                        # (N, 4) in, (N, 4) out
    batch.applied(u_sent)                                   # after the caller's limits

Arrays are ``(N, C)`` with the columns in ``batch.channels`` order (default "z", "yaw",
"x", "y"): positions in m (yaw in rad) in, speed commands in m/s (rad/s) out, as the scalar
laws. ``dt_s`` (s) is one step length for all vehicles or one per vehicle (shape ``(N,)``).
``ref_rate`` and ``ref_acc`` (``(N, C)``, m/s and m/s^2 or rad/s and rad/s^2, optional) are the
references' derivatives for the feed-forward (``kff``, ``tff_s``), as the scalar laws' arguments; :meth:`BatchLaw.restart_reference` is the scalar
``restart_reference`` for the vehicles of a mask.
``mask`` (``(N,)`` bools) steps only some vehicles: the others keep their state and get
their last applied command back (a vehicle without a new pose this tick). Refused inputs
(NaN/inf, a magnitude above ``MAX_INPUT``, dt <= 0) of a stepped vehicle raise the scalar
laws' errors, naming vehicle and channel, before any state changes; :meth:`BatchLaw.valid`
tells which vehicles' inputs would be accepted, so a caller can mask the bad ones out.

How it stays cheap: the loops are kept internally sorted by parameter group (loops whose
HOD or observer has the same parameters share one step matrix), so the linear step of a
group is one matrix product over a contiguous slice; the step matrices and filter factors
are cached per step length, as the scalar laws cache theirs.
"""

from __future__ import annotations

import abc
import math
from collections import OrderedDict
from collections.abc import Callable, Hashable, Mapping, Sequence
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers import params as P
from controllers.adrc import ADRC
from controllers.errors import ControllerInputError, ControllerParamError, InvalidTimeStep, NonFiniteInput
from controllers.factory import LAW_NAMES, make_law
from controllers.hod import HOD
from controllers.hodfc import HODFC, LIMITED_TOL
from controllers.law import MAX_INPUT, ChannelLaw
from controllers.pid import PID

F64 = NDArray[np.float64]
Mask = NDArray[np.bool_]
Commit = Callable[[Mask | None], None]
_PI = math.pi
_TWO_PI = 2.0 * math.pi
# tanh(x) is exactly 1.0 in double precision from x = 19.1 on (math and numpy alike).
_TANH_ONE = 20.0
# Step lengths cached per parameter group: a real-time fleet's jittering loop (gcs.runtime.flight's
# FLEET_LAW_DT_GRID_S) visits about a hundred.
_CACHE_SIZE = 256


def wrap_pi(angle_rad: F64) -> F64:
    """Element-wise wrap to (-pi, pi], rad: the arithmetic of ``controllers.angles.wrap_pi``."""
    y = angle_rad + _PI
    if y.size and float(y.min()) > 0.0 and float(y.max()) < _TWO_PI:
        # fmod(y, 2 pi) is y itself here (fmod is exact); skipping it is the common, cheap case.
        inside: F64 = y - _PI
        return inside
    a = np.fmod(y, _TWO_PI)
    out: F64 = np.where(a <= 0.0, a + _TWO_PI, a) - _PI
    return out


def _all_within(a: F64, bound: float) -> bool:
    """Every element finite and within +-bound (a cheap sufficient test first: one dot product)."""
    if float(a @ a) <= bound * bound:  # False for NaN and inf
        return True
    return bool((np.abs(a) <= bound).all())


def _key(dt_s: float) -> float:
    # The scalar discretisers' cache key: step lengths equal to 1e-12 s are one.
    return round(dt_s, 12)


def _runs(ids: Sequence[int]) -> list[tuple[slice, int]]:
    """(slice, id) of each run of equal ids."""
    out: list[tuple[slice, int]] = []
    start = 0
    for i in range(1, len(ids) + 1):
        if i == len(ids) or ids[i] != ids[start]:
            out.append((slice(start, i), ids[start]))
            start = i
    return out


def _group_ids(keys: Sequence[Hashable]) -> list[int]:
    seen: dict[Hashable, int] = {}
    return [seen.setdefault(k, len(seen)) for k in keys]


class _LruCache:
    """Values per step length (key :func:`_key`), at most ``_CACHE_SIZE`` of them: a jittery clock's
    memory stays bounded, as in the scalar caches, and the least recently used is dropped first."""

    def __init__(self) -> None:
        self._d: OrderedDict[float, Any] = OrderedDict()

    def get(self, key: float) -> Any:
        """The value for ``key``, now the most recently used; None if there is none."""
        value = self._d.get(key)
        if value is not None:
            self._d.move_to_end(key)
        return value

    def put(self, key: float, value: Any) -> None:
        self._d[key] = value
        if len(self._d) > _CACHE_SIZE:
            self._d.popitem(last=False)


class _HodBank:
    """HODs stepped together, ``k`` per loop (loops in internal order), with loop-wise parameters.

    State ``x`` (M, k, n) in the HOD's scaled coordinates, padded with zeros to the largest
    order n (the padded rows and columns of the step matrices are zero, so padding stays zero).
    One step: ``x+ = [x, z_prev, z] @ [Ad | Bd0 | Bd1]^T`` per parameter group.
    """

    def __init__(self, hods: Sequence[HOD], k: int) -> None:
        ids = _group_ids([(h.a, h.order, h.beta) for h in hods])
        self._protos: dict[int, HOD] = {}
        for g, h in zip(ids, hods, strict=True):
            self._protos.setdefault(g, HOD(h.a, h.order, h.beta))
        self._runs = _runs(ids)
        self._ids = np.array(ids, dtype=np.intp)
        self.m, self.k = len(hods), k
        self.n = max(h.order for h in hods)
        col = (self.m, 1)
        self.a = np.array([h.a for h in hods]).reshape(col)
        self.a2 = self.a**2
        self.l1 = np.array([float(h.gains[0]) for h in hods]).reshape(col)
        self.l2 = np.array([float(h.gains[1]) for h in hods]).reshape(col)
        self.half_beta = 0.5 * np.array([h.beta for h in hods]).reshape(col)
        self._hb_min = float(self.half_beta.min())
        self._started = False  # every loop past the start-up: the restraints are exactly 1
        self.x = np.zeros((self.m, k, self.n))
        self.z_prev = np.zeros((self.m, k))
        self.t_s = np.zeros((self.m, k))  # per HOD: a reference HOD restarts on its own
        self._cache = _LruCache()

    def _group_matrix(self, g: int, dt_s: float) -> F64:
        """[Ad | Bd0 | Bd1]^T of group ``g``, padded: (n + 2, n)."""
        h = self._protos[g]
        ad, bd0, bd1 = h.step_matrices(dt_s)
        o, n = h.order, self.n
        gt = np.zeros((n + 2, n))
        gt[:o, :o] = ad.T
        gt[n, :o] = bd0[:, 0]
        gt[n + 1, :o] = bd1[:, 0]
        return gt

    def reset(self, rows: Mask, z0: F64) -> None:
        """At rest on ``z0`` (M, k) for the loops in ``rows``: x = [z0, 0, ...], t = 0."""
        self.x[rows] = 0.0
        self.x[rows, :, 0] = z0[rows]
        self.z_prev[rows] = z0[rows]
        self.t_s[rows] = 0.0
        self._started = False

    def restart(self, rows: Mask, col: int, z0: F64, rate: F64, acc: F64) -> None:
        """HOD ``col`` of the loops in ``rows`` restarts on ``z0`` with derivatives ``rate``, ``acc``
        (each (M,)): x = [z0, rate, acc, 0, ...] in scaled coordinates, t = 0 (``HOD.reset``)."""
        a = self.a[:, 0]
        self.x[rows, col] = 0.0
        self.x[rows, col, 0] = z0[rows]
        self.x[rows, col, 1] = (rate / a)[rows]
        self.x[rows, col, 2] = (acc / self.a2[:, 0])[rows]
        self.z_prev[rows, col] = z0[rows]
        self.t_s[rows, col] = 0.0
        self._started = False

    def propose(self, z: F64, dt: float | F64) -> tuple[F64, F64, F64, F64, F64]:
        """The step every HOD would take from sample ``z`` (M, k) after ``dt`` (s, scalar or (M, 1)):
        (x, t, z_hat, zdot_hat, zddot_hat), t and the estimates (M, k)."""
        n = self.n
        v = np.concatenate((self.x, self.z_prev[:, :, None], z[:, :, None]), axis=2)
        if isinstance(dt, float):
            mats = self._cache.get(_key(dt))
            if mats is None:
                mats = [(s, self._group_matrix(g, dt)) for s, g in self._runs]
                self._cache.put(_key(dt), mats)
            if len(mats) == 1:
                x = (v.reshape(-1, n + 2) @ mats[0][1]).reshape(self.m, self.k, n)
            else:
                x = np.empty((self.m, self.k, n))
                for s, gt in mats:
                    x[s] = (v[s].reshape(-1, n + 2) @ gt).reshape(-1, self.k, n)
        else:
            flat = dt[:, 0]
            gts = np.empty((self.m, n + 2, n))
            for value in np.unique(flat):
                rows = flat == value
                for g in np.unique(self._ids[rows]):
                    sel = rows & (self._ids == g)
                    gts[sel] = self._group_matrix(int(g), float(value))
            x = np.einsum("mkj,mji->mki", v, gts)
        t = self.t_s + dt
        x1 = x[:, :, 0]
        innov = z - x1
        zdot = self.a * x[:, :, 1] + self.l1 * innov
        zddot = self.a2 * x[:, :, 2] + self.l2 * innov
        # The restraint of eq. (15); once every loop is past the start-up it is exactly 1.
        if not self._started:
            t_min = float(t.min())
            if self._hb_min * t_min * t_min < _TANH_ONE:
                zdot = zdot * np.tanh(self.half_beta * t**2)
            if self._hb_min * t_min**4 < _TANH_ONE:
                zddot = zddot * np.tanh(self.half_beta * t**4)
        return x, t, x1, zdot, zddot

    def accept(self, rows: Mask | None, x: F64, z: F64, t: F64) -> None:
        if rows is None:
            self.x[...] = x
            self.z_prev[...] = z
            self.t_s[...] = t
        else:
            self.x[rows] = x[rows]
            self.z_prev[rows] = z[rows]
            self.t_s[rows] = t[rows]
        if not self._started:
            t_min = float(self.t_s.min())
            self._started = min(self._hb_min * t_min * t_min, self._hb_min * t_min**4) >= _TANH_ONE


class BatchLaw(abc.ABC):
    """``n_vehicles`` x ``len(channels)`` loops of one law. See the module docstring."""

    name: ClassVar[str]

    def __init__(self, laws: Sequence[Sequence[ChannelLaw]]) -> None:
        rows = [list(r) for r in laws]
        if not rows or not rows[0]:
            raise ControllerParamError(f"{self.name} batch: needs at least one vehicle and one channel")
        channels = tuple(law.channel for law in rows[0])
        for i, r in enumerate(rows):
            if tuple(law.channel for law in r) != channels:
                raise ControllerParamError(
                    f"{self.name} batch: vehicle {i} has channels {[law.channel for law in r]}, "
                    f"vehicle 0 has {list(channels)}; every vehicle needs the same channels in the same order")
            for law in r:
                if law.name != self.name:
                    raise ControllerParamError(f"{self.name} batch: got a {law.name} law on vehicle {i}")
        self.channels: tuple[str, ...] = channels
        self.n_vehicles = len(rows)
        ext = [law for r in rows for law in r]  # vehicle-major, as the (N, C) arrays flatten
        self._m = len(ext)
        # Internal order: sorted by parameter group, so each group is a contiguous slice.
        # Within a group the yaw loops come together, so the angle wrapping works on slices.
        keys = [(self._group_key(law), law.wrap_error) for law in ext]
        order = sorted(range(self._m), key=lambda i: (keys[i], i))
        self._perm = np.array(order, dtype=np.intp)
        self._inv = np.argsort(self._perm)
        flat = [ext[i] for i in order]
        self._wrap = np.array([law.wrap_error for law in flat])
        self._any_wrap = bool(self._wrap.any())
        self._wrap_runs = [sl for sl, w in _runs([int(law.wrap_error) for law in flat]) if w]
        lo = [law.u_limits[0] for law in flat]
        hi = [law.u_limits[1] for law in flat]
        self._u_min = np.array([-np.inf if v is None else v for v in lo])
        self._u_max = np.array([np.inf if v is None else v for v in hi])
        self._limited = any(v is not None for v in lo + hi)
        self._ref_last = np.zeros(self._m)
        self._meas_last = np.zeros(self._m)
        self._u_applied = np.zeros(self._m)
        self._ready = np.zeros(self._m, dtype=bool)
        self._all_ready = False
        self._setup(flat)

    # --- what the caller sees --------------------------------------------------------

    @property
    def shape(self) -> tuple[int, int]:
        """(n_vehicles, channels) of every input and output array."""
        return self.n_vehicles, len(self.channels)

    @property
    def u_applied(self) -> F64:
        """The commands taken as applied since the last tick, (N, C) (a copy)."""
        return self._out(self._u_applied)

    def valid(self, y_ref: ArrayLike, y: ArrayLike, dt_s: ArrayLike | None = None) -> Mask:
        """(N,) True where every channel's inputs (and the vehicle's dt) would be accepted."""
        r, m = self._in(y_ref, "y_ref"), self._in(y, "y")
        ok = (np.abs(r) <= MAX_INPUT) & (np.abs(m) <= MAX_INPUT)  # False for NaN and inf too
        good = np.asarray(ok[self._inv].reshape(self.shape).all(axis=1), dtype=bool)
        if dt_s is not None:
            dt = self._dt_vehicles(dt_s)
            good &= np.isfinite(dt) & (dt > 0.0)
        return good

    def update(self, y_ref: ArrayLike, y: ArrayLike, dt_s: ArrayLike, *, ref_rate: ArrayLike | None = None,
               ref_acc: ArrayLike | None = None, mask: ArrayLike | None = None) -> F64:
        """One tick of the vehicles in ``mask`` (default: all): the (N, C) commands.

        ``ref_rate``/``ref_acc``: the references' (N, C) derivatives for the feed-forward (None:
        estimated, as the scalar laws do). Vehicles not in ``mask`` are untouched and get their last
        applied commands back. A loop's first tick after construction starts it as
        ``reset(y_ref, y)`` would.
        """
        r, m = self._in(y_ref, "y_ref"), self._in(y, "y")
        rate = None if ref_rate is None else self._in(ref_rate, "ref_rate")
        acc = None if ref_acc is None else self._in(ref_acc, "ref_acc")
        loops = self._loops(mask)
        dt = self._dt(dt_s, loops)
        given = tuple((f"update {w}", a) for w, a in (("ref_rate", rate), ("ref_acc", acc)) if a is not None)
        self._check(loops, (("update y_ref", r), ("update y", m), *given))
        if loops is not None:
            # Loops not stepped compute on harmless stand-ins; their results are dropped.
            r = np.where(loops, r, self._ref_last)
            m = np.where(loops, m, self._meas_last)
        if not self._all_ready:
            fresh = ~self._ready if loops is None else loops & ~self._ready
            if fresh.any():
                self._reset_loops(fresh, r, m, self._clip(np.zeros(self._m)))
            self._all_ready = bool(self._ready.all())
        # Yaw: each sample placed within pi of the last (r and m are this call's own arrays).
        for sl in self._wrap_runs:
            last_r, last_m = self._ref_last[sl], self._meas_last[sl]
            r[sl] = last_r + wrap_pi(r[sl] - last_r)
            m[sl] = last_m + wrap_pi(m[sl] - last_m)
        u_raw, commit = self._step(r, m, dt, loops, rate, acc)
        u = self._clip(u_raw) if self._limited else u_raw
        if not _all_within(u if loops is None else u[loops], math.inf):
            bad = ~np.isfinite(u) if loops is None else loops & ~np.isfinite(u)
            raise NonFiniteInput(f"{self.name} batch {self._where(bad)}: the command overflowed")
        commit(loops)
        if loops is None:
            self._ref_last[...] = r
            self._meas_last[...] = m
            self._u_applied[...] = u
        else:
            self._ref_last[loops] = r[loops]
            self._meas_last[loops] = m[loops]
            self._u_applied[loops] = u[loops]
        return self._out(self._u_applied)

    def applied(self, u_applied: ArrayLike, *, mask: ArrayLike | None = None) -> None:
        """Report the (N, C) commands actually sent after the caller's limits (m/s or rad/s)."""
        u = self._in(u_applied, "u_applied")
        loops = self._loops(mask)
        self._check(loops, (("applied u", u),))
        if loops is None:
            self._u_applied[...] = u
        else:
            self._u_applied[loops] = u[loops]

    def reset(self, y_ref0: ArrayLike, y0: ArrayLike, *, u0: ArrayLike = 0.0, ref_rate: ArrayLike = 0.0,
              ref_acc: ArrayLike = 0.0, mask: ArrayLike | None = None) -> None:
        """Bumpless restart of the vehicles in ``mask`` (default: all) on (N, C) references and
        measurements; a zero error then gives the command ``u0`` (clipped to the law's limits).
        ``ref_rate``/``ref_acc``: the references' derivatives the reference HODs restart on
        (the scalar laws' ``reset``)."""
        r, m, u = self._in(y_ref0, "y_ref0"), self._in(y0, "y0"), self._in(u0, "u0")
        rate, acc = self._in(ref_rate, "ref_rate"), self._in(ref_acc, "ref_acc")
        loops = self._loops(mask)
        self._check(loops, (("reset y_ref0", r), ("reset y0", m), ("reset u0", u), ("reset ref_rate", rate),
                            ("reset ref_acc", acc)))
        rows = np.ones(self._m, dtype=bool) if loops is None else loops
        self._reset_loops(rows, r, m, self._clip(u))
        moving = rows & ((rate != 0.0) | (acc != 0.0))
        if moving.any():
            self._restart_ref_state(moving, r, rate, acc)
        self._all_ready = bool(self._ready.all())

    def restart_reference(self, y_ref0: ArrayLike, *, ref_rate: ArrayLike = 0.0, ref_acc: ArrayLike = 0.0,
                          mask: ArrayLike | None = None) -> None:
        """A new reference segment for the vehicles in ``mask`` (default: all), as the scalar laws'
        ``restart_reference``: (N, C) references and their rates and accelerations. Loops that have
        not ticked yet are left alone (their first tick starts them)."""
        r = self._in(y_ref0, "y_ref0")
        rate, acc = self._in(ref_rate, "ref_rate"), self._in(ref_acc, "ref_acc")
        loops = self._loops(mask)
        self._check(loops, (("restart_reference y_ref0", r), ("restart_reference ref_rate", rate),
                            ("restart_reference ref_acc", acc)))
        rows = self._ready.copy() if loops is None else loops & self._ready
        for sl in self._wrap_runs:  # yaw: placed within pi of the last reference, as update does
            last = self._ref_last[sl]
            r[sl] = last + wrap_pi(r[sl] - last)
        self._restart_ref_state(rows, r, rate, acc)
        self._ref_last[rows] = r[rows]

    # --- what a batch law implements -----------------------------------------------------

    @staticmethod
    def _group_key(law: ChannelLaw) -> Hashable:
        """Loops with equal keys share step matrices; they are kept next to each other."""
        return ()

    @abc.abstractmethod
    def _setup(self, laws: Sequence[ChannelLaw]) -> None:
        """Per-loop parameter arrays from the scalar laws, in internal order."""

    @abc.abstractmethod
    def _reset_state(self, rows: Mask, r: F64, m: F64, u0: F64) -> None: ...

    @abc.abstractmethod
    def _restart_ref_state(self, rows: Mask, r: F64, rate: F64, acc: F64) -> None:
        """The reference side of ``rows`` restarts on ``r`` (unwrapped on yaw), ``rate``, ``acc``."""

    @abc.abstractmethod
    def _step(self, r: F64, m: F64, dt: float | F64, loops: Mask | None, rate: F64 | None,
              acc: F64 | None) -> tuple[F64, Commit]:
        """Unclipped commands (M,) of every loop (``r``, ``m`` unwrapped on yaw; ``dt`` s, a float
        or (M,); ``rate``, ``acc`` the caller's reference derivatives or None) and ``commit(rows)``
        that stores the new state of ``rows`` (None: all). Changes no state itself; ``loops``
        (None: all) are the loops stepped, for error checks."""

    # --- shared helpers -----------------------------------------------------------------

    def _reset_loops(self, rows: Mask, r: F64, m: F64, u0: F64) -> None:
        self._reset_state(rows, r, m, u0)
        self._ref_last[rows] = r[rows]
        self._meas_last[rows] = m[rows]
        self._u_applied[rows] = u0[rows]
        self._ready[rows] = True

    def _error(self, r: F64, m: F64) -> F64:
        """Reference minus measured, wrapped to (-pi, pi] on the yaw loops."""
        e: F64 = r - m
        for sl in self._wrap_runs:
            e[sl] = wrap_pi(e[sl])
        return e

    def _clip(self, u: F64) -> F64:
        out: F64 = np.minimum(np.maximum(u, self._u_min), self._u_max)
        return out

    def _in(self, value: ArrayLike, what: str) -> F64:
        """An (N, C) input (or anything broadcasting to it) as a fresh (M,) array in internal order."""
        a = np.asarray(value, dtype=np.float64)
        if a.shape != self.shape:
            try:
                a = np.broadcast_to(a, self.shape)
            except ValueError:
                raise ControllerInputError(
                    f"{self.name} batch {what}: expected shape {self.shape} (vehicles, channels), got "
                    f"{a.shape}") from None
        out: F64 = a.reshape(-1)[self._perm]
        return out

    def _out(self, u: F64) -> F64:
        out: F64 = u[self._inv].reshape(self.shape)
        return out

    def _dt_vehicles(self, dt_s: ArrayLike) -> F64:
        try:
            return np.broadcast_to(np.asarray(dt_s, dtype=np.float64), (self.n_vehicles,)).copy()
        except ValueError:
            raise ControllerInputError(
                f"{self.name} batch dt_s: expected one value or {self.n_vehicles} (one per vehicle), got "
                f"shape {np.shape(dt_s)}") from None

    def _dt(self, dt_s: ArrayLike, loops: Mask | None) -> float | F64:
        """The step length: a float when one for all (the fast path), else (M,) in internal order."""
        if isinstance(dt_s, int | float) and not isinstance(dt_s, bool):
            dt = float(dt_s)
            if not (math.isfinite(dt) and dt > 0.0):
                cls = InvalidTimeStep if math.isfinite(dt) else NonFiniteInput
                raise cls(f"{self.name} batch: dt_s = {dt_s}: must be finite and > 0 s")
            return dt
        per = self._dt_vehicles(dt_s)
        act = np.ones(self.n_vehicles, dtype=bool) if loops is None else \
            loops[self._inv].reshape(self.shape)[:, 0]
        bad = act & ~(np.isfinite(per) & (per > 0.0))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            cls = InvalidTimeStep if math.isfinite(per[i]) else NonFiniteInput
            raise cls(f"{self.name} batch vehicle {i}: dt_s = {per[i]}: must be finite and > 0 s")
        per = np.where(act, per, 1.0)
        if bool(np.all(per == per[0])):
            return float(per[0])
        out: F64 = np.repeat(per, len(self.channels))[self._perm]
        return out

    def _loops(self, mask: ArrayLike | None) -> Mask | None:
        """The per-vehicle mask as per-loop booleans in internal order (None: every loop)."""
        if mask is None:
            return None
        mk = np.asarray(mask)
        if mk.shape != (self.n_vehicles,) or mk.dtype != np.bool_:
            raise ControllerInputError(
                f"{self.name} batch mask: expected {self.n_vehicles} booleans (one per vehicle), got "
                f"{mk.dtype} of shape {mk.shape}")
        if mk.all():
            return None
        out: Mask = np.repeat(mk, len(self.channels))[self._perm]
        return out

    def _first(self, bad: Mask) -> int:
        """The internal index of the flagged loop that comes first in (vehicle, channel) order."""
        idx = np.flatnonzero(bad)
        return int(idx[np.argmin(self._perm[idx])])

    def _where(self, bad: Mask) -> str:
        i = int(self._perm[self._first(bad)])
        c = len(self.channels)
        return f"vehicle {i // c} channel {self.channels[i % c]!r}"

    def _check(self, loops: Mask | None, arrays: Sequence[tuple[str, F64]]) -> None:
        """Refuse NaN/inf and magnitudes above MAX_INPUT in the stepped loops, naming the first."""
        for what, a in arrays:
            if _all_within(a if loops is None else a[loops], MAX_INPUT):
                continue
            scope = np.ones(self._m, dtype=bool) if loops is None else loops
            nonfinite = scope & ~np.isfinite(a)
            if nonfinite.any():
                i = self._first(nonfinite)
                raise NonFiniteInput(f"{self.name} batch {self._where(nonfinite)}: {what} = {a[i]}: must be finite")
            big = scope & (np.abs(a) > MAX_INPUT)
            i = self._first(big)
            raise ControllerInputError(
                f"{self.name} batch {self._where(big)}: {what} = {a[i]}: must be within +-{MAX_INPUT:g}")


class BatchHODFC(BatchLaw):
    """HODFC (``controllers.hodfc``) on every loop: u = K̄ ê + λ/(s+λ) u_applied (eqs. 21, 25)."""

    name = "hodfc"

    @staticmethod
    def _group_key(law: ChannelLaw) -> Hashable:
        h = law.hods[0] if isinstance(law, HODFC) else None
        return (h.a, h.order, h.beta) if h is not None else ()

    def _setup(self, laws: Sequence[ChannelLaw]) -> None:
        hodfc = [law for law in laws if isinstance(law, HODFC)]
        self._k2 = np.array([law.k[0] for law in hodfc])
        self._k1 = np.array([law.k[1] for law in hodfc])
        self._k3 = np.array([law.k[2] for law in hodfc])
        self._neg_lam = -np.array([law.lam for law in hodfc])
        self._kff = np.array([law.kff for law in hodfc])
        self._tff = np.array([law.tff_s for law in hodfc])
        self._any_ff = bool(self._kff.any())
        self._any_lead = bool((self._kff * self._tff).any())
        self._clamp = np.array([law.anti_windup == "clamp" for law in hodfc])
        self._any_clamp = bool(self._clamp.any())
        # HOD column 0 differentiates the reference, column 1 the measurement (same parameters).
        self._hods = _HodBank([law.hods[0] for law in hodfc], k=2)
        self._u_hat = np.zeros(self._m)
        self._ff = np.zeros(self._m)  # the feed-forward of the last tick per loop
        self._u_raw = np.zeros(self._m)  # the last command before any limit (anti_windup = "clamp")
        self._e_prev = np.zeros((self._m, 2))  # the last tick's (ê2, ê3)
        self._decay = _LruCache()

    @property
    def u_hat(self) -> F64:
        """The control filter's output û per loop, (N, C) (m/s or rad/s)."""
        return self._out(self._u_hat)

    def _reset_state(self, rows: Mask, r: F64, m: F64, u0: F64) -> None:
        z = np.empty((self._m, 2))
        z[:, 0], z[:, 1] = r, m
        self._hods.reset(rows, z)
        self._u_hat[rows] = u0[rows]
        self._ff[rows] = 0.0
        self._u_raw[rows] = u0[rows]
        self._e_prev[rows] = 0.0

    def _restart_ref_state(self, rows: Mask, r: F64, rate: F64, acc: F64) -> None:
        # The jump's share an exact differentiator would leave in the filter (HODFC._restart_reference).
        jump = r - self._hods.x[:, 0, 0]
        self._u_hat[rows] += (-self._neg_lam * self._k1 * jump)[rows]
        self._hods.restart(rows, 0, r, rate, acc)

    def _step(self, r: F64, m: F64, dt: float | F64, loops: Mask | None, rate: F64 | None,
              acc: F64 | None) -> tuple[F64, Commit]:
        # The filter first absorbs the command held over the interval that just ended, less its
        # feed-forward share.
        if isinstance(dt, float):
            factors = self._decay.get(_key(dt))
            if factors is None:
                decay = np.exp(self._neg_lam * dt)
                factors = (decay, 1.0 - decay)
                self._decay.put(_key(dt), factors)
            decay, rest = factors
        else:
            decay = np.exp(self._neg_lam * dt)
            rest = 1.0 - decay
        u_hat = decay * self._u_hat + rest * (self._u_applied - self._ff if self._any_ff else self._u_applied)
        if self._any_clamp:
            # After a limited command only the derivative share goes on (HODFC's anti_windup = "clamp").
            limited = self._clamp & (np.abs(self._u_applied - self._u_raw) > LIMITED_TOL)
            if limited.any():
                share = self._u_hat + rest * (self._k1 * self._e_prev[:, 0] + self._k3 * self._e_prev[:, 1])
                u_hat = np.where(limited, share, u_hat)
        z = np.empty((self._m, 2))
        z[:, 0], z[:, 1] = r, m
        x, t, est0, est1, est2 = self._hods.propose(z, dt if isinstance(dt, float) else dt[:, None])
        if not math.isfinite(float(x.sum())):  # sums of the bounded states stay far from overflow
            finite = np.asarray(np.isfinite(x).all(axis=(1, 2)), dtype=bool)
            bad = ~finite if loops is None else loops & ~finite
            if bad.any():
                    raise NonFiniteInput(f"hodfc batch {self._where(bad)}: too large, the estimates overflow")
        e0 = self._error(est0[:, 0], est0[:, 1])
        e1 = est1[:, 0] - est1[:, 1]
        e2 = est2[:, 0] - est2[:, 1]
        u = self._k2 * e0 + self._k1 * e1 + self._k3 * e2 + u_hat
        ff = self._ff
        if self._any_ff:
            lead = est1[:, 0] if rate is None else rate
            if self._any_lead:
                lead = lead + self._tff * (est2[:, 0] if acc is None else acc)
            ff = self._kff * lead
            u = u + ff

        def commit(rows: Mask | None) -> None:
            self._hods.accept(rows, x, z, t)
            sel: Any = Ellipsis if rows is None else rows
            self._u_hat[sel] = u_hat[sel]
            if self._any_ff:
                self._ff[sel] = ff[sel]
            if self._any_clamp:
                self._u_raw[sel] = u[sel]
                self._e_prev[sel, 0] = e1[sel]
                self._e_prev[sel, 1] = e2[sel]

        return u, commit


class BatchPID(BatchLaw):
    """PID (``controllers.pid``) on every loop: filtered derivative, back-calculation anti-windup."""

    name = "pid"

    def _setup(self, laws: Sequence[ChannelLaw]) -> None:
        pid = [law for law in laws if isinstance(law, PID)]
        self._kp = np.array([law.gains[0] for law in pid])
        self._ki = np.array([law.gains[1] for law in pid])
        self._kd = np.array([law.gains[2] for law in pid])
        self._has_i = self._ki > 0.0
        self._all_i = bool(self._has_i.all())
        self._tt = np.array([law.tt_s for law in pid])
        self._tf = np.array([float(law.params["tf_s"]) for law in pid])
        self._dw = np.array([float(law.params["d_weight"]) for law in pid])
        self._kff = np.array([float(law.params["kff"]) for law in pid])
        self._tff = np.array([float(law.params["tff_s"]) for law in pid])
        self._any_ff = bool(self._kff.any())
        self._any_lead = bool((self._kff * self._tff).any())
        self._ref_deriv = np.zeros(self._m)
        self._ref_deriv2 = np.zeros(self._m)
        self._integral = np.zeros(self._m)
        self._deriv = np.zeros(self._m)
        self._prev_ref = np.zeros(self._m)
        self._prev_meas = np.zeros(self._m)
        self._prev_v = np.zeros(self._m)
        self._factors = _LruCache()

    def _reset_state(self, rows: Mask, r: F64, m: F64, u0: F64) -> None:
        self._integral[rows] = np.where(self._has_i, u0, 0.0)[rows]
        self._deriv[rows] = 0.0
        self._prev_ref[rows] = r[rows]
        self._prev_meas[rows] = m[rows]
        self._prev_v[rows] = u0[rows]
        self._ref_deriv[rows] = 0.0
        self._ref_deriv2[rows] = 0.0

    def _restart_ref_state(self, rows: Mask, r: F64, rate: F64, acc: F64) -> None:
        self._prev_ref[rows] = r[rows]
        self._ref_deriv[rows] = rate[rows]
        self._ref_deriv2[rows] = acc[rows]

    def _step(self, r: F64, m: F64, dt: float | F64, loops: Mask | None, rate: F64 | None,
              acc: F64 | None) -> tuple[F64, Commit]:
        factors = self._factors.get(_key(dt)) if isinstance(dt, float) else None
        if factors is None:
            # The back-calculation bleed 1 - e^{-dt/tt} and the derivative filter's e^{-dt/tf}.
            factors = (-np.expm1(-dt / self._tt), np.exp(-dt / self._tf))
            if isinstance(dt, float):
                self._factors.put(_key(dt), factors)
        bleed, keep = factors
        e = self._error(r, m)
        integral = self._integral + self._ki * e * dt
        correction = bleed * (self._u_applied - self._prev_v)
        neg = -integral
        integral = integral + np.minimum(np.maximum(correction, np.minimum(neg, 0.0)), np.maximum(neg, 0.0))
        if not self._all_i:
            integral = np.where(self._has_i, integral, 0.0)
        slope = (self._dw * (r - self._prev_ref) - (m - self._prev_meas)) / dt
        deriv = keep * self._deriv + (1.0 - keep) * slope
        v = self._kp * e + integral + self._kd * deriv
        ref_deriv, ref_deriv2 = self._ref_deriv, self._ref_deriv2
        if self._any_ff:
            ref_deriv = keep * ref_deriv + (1.0 - keep) * (r - self._prev_ref) / dt
            lead = ref_deriv if rate is None else rate
            if self._any_lead:
                ref_deriv2 = keep * ref_deriv2 + (1.0 - keep) * (ref_deriv - self._ref_deriv) / dt
                lead = lead + self._tff * (ref_deriv2 if acc is None else acc)
            v = v + self._kff * lead

        def commit(rows: Mask | None) -> None:
            sel: Any = Ellipsis if rows is None else rows
            if self._any_ff:
                self._ref_deriv[sel] = ref_deriv[sel]
                self._ref_deriv2[sel] = ref_deriv2[sel]
            self._integral[sel] = integral[sel]
            self._deriv[sel] = deriv[sel]
            self._prev_ref[sel] = r[sel]
            self._prev_meas[sel] = m[sel]
            self._prev_v[sel] = v[sel]

        return v, commit


class BatchADRC(BatchLaw):
    """First-order linear ADRC (``controllers.adrc``) on every loop: 2nd-order ESO, HOD on the reference."""

    name = "adrc"

    @staticmethod
    def _group_key(law: ChannelLaw) -> Hashable:
        p = law.params
        return (float(p["omega_o"]), float(p["b0"]), float(p["a_ref"]))

    def _setup(self, laws: Sequence[ChannelLaw]) -> None:
        adrc = [law for law in laws if isinstance(law, ADRC)]
        p = [law.params for law in adrc]
        self._wc = np.array([float(q["omega_c"]) for q in p])
        self._b0 = np.array([float(q["b0"]) for q in p])
        self._kff = np.array([float(q["kff"]) for q in p])
        ids = _group_ids([(float(q["omega_o"]), float(q["b0"])) for q in p])
        self._protos: dict[int, ADRC] = {}
        for g, law in zip(ids, adrc, strict=True):
            self._protos.setdefault(g, law)
        self._eso_runs = _runs(ids)
        self._eso_ids = np.array(ids, dtype=np.intp)
        self._eso_cache = _LruCache()
        self._hods = _HodBank([HOD(float(q["a_ref"])) for q in p], k=1)
        self._z = np.zeros((self._m, 2))
        self._prev_meas = np.zeros(self._m)

    def _eso_matrix(self, g: int, dt_s: float) -> F64:
        """[Ad | Bd0 | Bd1]^T of observer group ``g`` for inputs [z1, z2, u, y_prev, u, y]: (6, 2)."""
        ad, bd0, bd1 = self._protos[g].eso_matrices(dt_s)
        out: F64 = np.concatenate((ad, bd0, bd1), axis=1).T
        return out

    def _reset_state(self, rows: Mask, r: F64, m: F64, u0: F64) -> None:
        self._z[rows, 0] = m[rows]
        self._z[rows, 1] = (-self._b0 * u0)[rows]
        self._prev_meas[rows] = m[rows]
        self._hods.reset(rows, r[:, None])

    def _restart_ref_state(self, rows: Mask, r: F64, rate: F64, acc: F64) -> None:
        self._hods.restart(rows, 0, r, rate, acc)

    def _step(self, r: F64, m: F64, dt: float | F64, loops: Mask | None, rate: F64 | None,
              acc: F64 | None) -> tuple[F64, Commit]:
        v = np.empty((self._m, 6))
        v[:, :2] = self._z
        v[:, 2] = self._u_applied
        v[:, 3] = self._prev_meas
        v[:, 4] = self._u_applied
        v[:, 5] = m
        if isinstance(dt, float):
            mats = self._eso_cache.get(_key(dt))
            if mats is None:
                mats = [(s, self._eso_matrix(g, dt)) for s, g in self._eso_runs]
                self._eso_cache.put(_key(dt), mats)
            if len(mats) == 1:
                z = v @ mats[0][1]
            else:
                z = np.empty((self._m, 2))
                for s, gt in mats:
                    z[s] = v[s] @ gt
        else:
            gts = np.empty((self._m, 6, 2))
            for value in np.unique(dt):
                rows = dt == value
                for g in np.unique(self._eso_ids[rows]):
                    sel = rows & (self._eso_ids == g)
                    gts[sel] = self._eso_matrix(int(g), float(value))
            z = np.einsum("mj,mji->mi", v, gts)
        x, t, _, rate_k, _ = self._hods.propose(r[:, None], dt if isinstance(dt, float) else dt[:, None])
        if not math.isfinite(float(x.sum())):  # sums of the bounded states stay far from overflow
            finite = np.asarray(np.isfinite(x).all(axis=(1, 2)), dtype=bool)
            bad = ~finite if loops is None else loops & ~finite
            if bad.any():
                    raise NonFiniteInput(f"adrc batch {self._where(bad)}: too large, the estimates overflow")
        e = self._error(r, z[:, 0])
        u = (self._wc * e + self._kff * (rate_k[:, 0] if rate is None else rate) - z[:, 1]) / self._b0

        def commit(rows: Mask | None) -> None:
            self._hods.accept(rows, x, r[:, None], t)
            if rows is None:
                self._z[...] = z
                self._prev_meas[...] = m
            else:
                self._z[rows] = z[rows]
                self._prev_meas[rows] = m[rows]

        return u, commit


_BATCH: dict[str, type[BatchLaw]] = {"hodfc": BatchHODFC, "pid": BatchPID, "adrc": BatchADRC}


def make_batch(name: str, n_vehicles: int, channels: Sequence[str] = P.CHANNELS,
               overrides: Mapping[str, Mapping[str, Any]] | Sequence[Mapping[str, Mapping[str, Any]]] | None = None,
               ) -> BatchLaw:
    """``n_vehicles`` x ``channels`` loops of law ``name`` ("hodfc", "pid", "adrc").

    Parameters as ``make_law``: the channel defaults, then ``overrides`` — one mapping
    ``{channel: {param: value}}`` for every vehicle, or a sequence of such mappings, one per
    vehicle. Each loop's parameters are validated by building its scalar law.
    """
    if name not in LAW_NAMES:
        raise ControllerParamError(f"law = {name!r}: must be one of " + ", ".join(repr(n) for n in LAW_NAMES))
    n = P.integer(f"{name} batch", "n_vehicles", n_vehicles, lo=1, hi=100_000)
    if overrides is None or isinstance(overrides, Mapping):
        per_vehicle: list[Mapping[str, Mapping[str, Any]]] = [overrides or {}] * n
    else:
        per_vehicle = list(overrides)
        if len(per_vehicle) != n:
            raise ControllerParamError(
                f"{name} batch overrides: {len(per_vehicle)} mappings for {n} vehicles; give one per vehicle "
                "or a single mapping for all")
    laws = [[make_law(name, ch, dict(ov.get(ch, {}))) for ch in channels] for ov in per_vehicle]
    return _BATCH[name](laws)


def batch_from_laws(laws: Sequence[Sequence[ChannelLaw]]) -> BatchLaw:
    """A batch with the parameters (not the state) of the scalar laws ``laws[vehicle][channel]``."""
    first = laws[0][0] if laws and laws[0] else None
    if first is None:
        raise ControllerParamError("batch_from_laws: needs at least one vehicle and one channel")
    return _BATCH[first.name](laws)
