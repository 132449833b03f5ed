"""Exact discretisation of a linear system whose input is linear between samples (first-order hold).

For ``dx/dt = A x + B u`` with ``u`` moving linearly from ``u_k`` to ``u_{k+1}`` over a step
``h``, the state at the end of the step is exactly

    x_{k+1} = Ad x_k + Bd0 u_k + Bd1 u_{k+1},

with ``Ad = e^{Ah}``, ``Bd1 = ∫_0^h e^{A(h-τ)} B τ/h dτ`` and ``Bd0 = ∫_0^h e^{Aτ} B dτ - Bd1``,
all read off one matrix exponential of the augmented generator

    exp([[A h, B h, 0], [0, 0, I], [0, 0, 0]]) = [[Ad, Γ0, Γ1], [0, I, I], [0, 0, I]],

(Bd0 = Γ0 - Γ1, Bd1 = Γ1). A zero-order hold is the special case Bd = Γ0 = Bd0 + Bd1. The
result is cached per step length, so a fixed-rate loop computes it once and a jittery one a
few times.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
from numpy.typing import NDArray

from controllers.expm import expm

Matrices = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]


class FohDiscretiser:
    """(Ad, Bd0, Bd1) of ``dx/dt = A x + B u`` per step length ``dt_s``, LRU-cached.

    ``a_mat`` is n x n, ``b_mat`` is n x m. The cache key is ``round(dt_s, 12)`` and at most
    ``cache_size`` step lengths are kept (least recently used dropped first), so a loop whose
    time steps jitter cannot grow memory without bound.
    """

    def __init__(self, a_mat: NDArray[np.float64], b_mat: NDArray[np.float64], cache_size: int = 256) -> None:
        a = np.array(a_mat, dtype=np.float64)
        b = np.array(b_mat, dtype=np.float64)
        if b.ndim == 1:
            b = b[:, None]
        if a.ndim != 2 or a.shape[0] != a.shape[1] or b.shape[0] != a.shape[0]:
            raise ValueError(f"FohDiscretiser: A {a.shape} and B {b.shape} do not fit")
        if cache_size < 1:
            raise ValueError(f"FohDiscretiser: cache_size = {cache_size}: must be >= 1")
        self._a = a
        self._b = b
        self._cache_size = cache_size
        self._cache: OrderedDict[float, Matrices] = OrderedDict()

    @property
    def n_states(self) -> int:
        return int(self._a.shape[0])

    @property
    def n_inputs(self) -> int:
        return int(self._b.shape[1])

    @property
    def cached_steps(self) -> int:
        """How many step lengths are cached now (<= cache_size)."""
        return len(self._cache)

    def matrices(self, dt_s: float) -> Matrices:
        """(Ad, Bd0, Bd1) for a step of ``dt_s`` seconds (> 0). The arrays are shared: do not modify."""
        key = round(dt_s, 12)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        n, m = self._a.shape[0], self._b.shape[1]
        gen = np.zeros((n + 2 * m, n + 2 * m))
        gen[:n, :n] = self._a * dt_s
        gen[:n, n : n + m] = self._b * dt_s
        gen[n : n + m, n + m :] = np.eye(m)
        e = expm(gen)
        ad = e[:n, :n].copy()
        gamma0 = e[:n, n : n + m]
        gamma1 = e[:n, n + m :]
        mats: Matrices = (ad, gamma0 - gamma1, gamma1.copy())
        for arr in mats:
            arr.setflags(write=False)
        self._cache[key] = mats
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return mats
