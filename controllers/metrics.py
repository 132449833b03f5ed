"""The paper's error metrics, eqs. (26)-(28), for a sampled error signal.

    MAE  = (1/n) Σ |e_i|              (26)
    IAE  = ∫ |e(t)| dt  ≈ Σ |e_i| dt_i      (27)
    ITAE = ∫ t |e(t)| dt ≈ Σ t_i |e_i| dt_i  (28)

The integrals are rectangle sums over the samples, as at the paper's fixed 120 Hz: each
sample stands for the interval dt_i it was held (a scalar dt_s for a fixed rate, or one dt
per sample). Errors in m (or rad), times in s. The planar error of the xy pair is the
distance sqrt(e_x^2 + e_y^2), which is then summarised like any other error.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers.errors import NonFiniteInput

__all__ = ["iae", "itae", "mae", "planar", "summary"]


def _signal(name: str, values: ArrayLike) -> NDArray[np.float64]:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise ValueError(f"metrics: {name} must be one-dimensional, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise NonFiniteInput(f"metrics: {name} has {bad} NaN/inf sample(s)")
    return arr


def _steps(dt_s: ArrayLike, n: int) -> NDArray[np.float64]:
    dt = _signal("dt_s", dt_s)
    if dt.size == 1:
        dt = np.full(n, float(dt[0]))
    if dt.size != n:
        raise ValueError(f"metrics: dt_s has {dt.size} values for {n} samples (give one, or one per sample)")
    if np.any(dt <= 0.0):
        raise ValueError("metrics: dt_s must be > 0")
    return dt


def mae(err: ArrayLike) -> float:
    """Mean absolute error, eq. (26). An empty signal has no mean: ValueError."""
    e = _signal("err", err)
    if e.size == 0:
        raise ValueError("metrics: mae of an empty error signal is undefined")
    return float(np.mean(np.abs(e)))


def iae(err: ArrayLike, dt_s: ArrayLike) -> float:
    """Integral of absolute error, eq. (27), s·(error unit)."""
    e = _signal("err", err)
    return float(np.sum(np.abs(e) * _steps(dt_s, e.size)))


def itae(t_s: ArrayLike, err: ArrayLike, dt_s: ArrayLike) -> float:
    """Integral of time-weighted absolute error, eq. (28), s²·(error unit).

    ``t_s`` is each sample's time, measured from the start of the evaluated phase.
    """
    e = _signal("err", err)
    t = _signal("t_s", t_s)
    if t.size != e.size:
        raise ValueError(f"metrics: t_s has {t.size} values for {e.size} error samples")
    return float(np.sum(t * np.abs(e) * _steps(dt_s, e.size)))


def planar(ex: ArrayLike, ey: ArrayLike) -> NDArray[np.float64]:
    """The planar (xy) error sqrt(ex^2 + ey^2) per sample, m."""
    x = _signal("ex", ex)
    y = _signal("ey", ey)
    if x.size != y.size:
        raise ValueError(f"metrics: ex has {x.size} samples, ey {y.size}")
    out: NDArray[np.float64] = np.hypot(x, y)
    return out


def summary(t_s: ArrayLike, err: ArrayLike, dt_s: ArrayLike) -> dict[str, float]:
    """{"mae", "iae", "itae"} of one error signal (see the functions)."""
    return {"mae": mae(err), "iae": iae(err, dt_s), "itae": itae(t_s, err, dt_s)}
