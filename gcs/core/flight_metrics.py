"""The numbers of metrics.json, computed from a flight's samples (INTERFACES.md, paper eqs. 26-28).

Both the recorder (at the end of a flight) and anyone re-reading
``samples.parquet`` use :func:`compute_metrics`, so the file and a recomputation
agree exactly.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from controllers import metrics
from controllers.batch import wrap_pi

CHANNELS: tuple[str, ...] = ("x", "y", "z", "yaw")
METRIC_KEYS: tuple[str, ...] = ("mae", "iae", "itae")
TRACK_PHASE = "track"


def _column(data: pa.Table | Mapping[str, Any], name: str) -> NDArray[Any]:
    if isinstance(data, pa.Table):
        if name not in data.column_names:
            raise KeyError(f"samples have no column {name!r}")
        return np.asarray(data.column(name).to_numpy(zero_copy_only=False))
    if name not in data:
        raise KeyError(f"samples have no column {name!r}")
    return np.asarray(data[name])


def _floats(data: pa.Table | Mapping[str, Any], name: str) -> NDArray[np.float64]:
    col = _column(data, name)
    try:
        return col.astype(np.float64)
    except (TypeError, ValueError):
        # None in an object column: treat as missing.
        return np.array([np.nan if v is None else float(v) for v in col], dtype=np.float64)


def _summary(t: NDArray[np.float64], err: NDArray[np.float64], dt_s: float) -> dict[str, float | None]:
    ok = np.isfinite(err) & np.isfinite(t)
    if not np.any(ok):
        return dict.fromkeys(METRIC_KEYS)
    return metrics.summary(t[ok], err[ok], dt_s)  # type: ignore[return-value]


def compute_metrics(table: pa.Table | Mapping[str, Any], rate_hz: float) -> dict[str, dict[str, float | None]]:
    """The ``"metrics"`` section of metrics.json.

    ``table`` has the samples columns of INTERFACES.md (``t``, ``x y z yaw``,
    ``x_ref y_ref z_ref yaw_ref``, ``phase``; ENU m, rad). Only rows with
    ``phase == "track"`` count; ``t`` (s since the trajectory started) weights
    ITAE; every sample stands for ``1 / rate_hz`` s (the paper's fixed-rate sums).
    The yaw error is wrapped to (-pi, pi]; ``xy`` is the planar distance
    sqrt(e_x^2 + e_y^2). Rows whose error is not finite (no pose that tick) are
    left out of that channel. A channel without any row gives ``None`` values.

    Returns ``{"x"|"y"|"z"|"yaw"|"xy": {"mae", "iae", "itae"}}`` (m or rad; IAE
    times s, ITAE times s^2).
    """
    if not rate_hz > 0.0:
        raise ValueError(f"rate_hz = {rate_hz} must be > 0")
    dt_s = 1.0 / rate_hz
    phase = _column(table, "phase")
    track = np.array([p == TRACK_PHASE for p in phase], dtype=bool)
    t = _floats(table, "t")[track]
    errors: dict[str, NDArray[np.float64]] = {}
    for ch in CHANNELS:
        err = _floats(table, f"{ch}_ref")[track] - _floats(table, ch)[track]
        errors[ch] = wrap_pi(err) if ch == "yaw" else err
    out = {ch: _summary(t, errors[ch], dt_s) for ch in CHANNELS}
    ex, ey = errors["x"], errors["y"]
    both = np.isfinite(ex) & np.isfinite(ey)
    exy = np.full(ex.shape, np.nan)
    if np.any(both):
        exy[both] = metrics.planar(ex[both], ey[both])
    out["xy"] = _summary(t, exy, dt_s)
    return out


def loop_stats(latency_ms: NDArray[np.float64] | Any, overruns: int, ticks: int) -> dict[str, Any]:
    """The ``"loop"`` section: ``{"ticks", "overruns", "latency_ms": {"p50", "p99", "max"}}``.

    ``latency_ms``: pose arrival -> setpoint sent, per tick, ms; NaN entries (ticks
    without a pose) are left out; none left gives ``None`` values.
    """
    lat = np.asarray(latency_ms, dtype=np.float64).ravel()
    lat = lat[np.isfinite(lat)]
    if lat.size:
        stats: dict[str, float | None] = {
            "p50": float(np.percentile(lat, 50)),
            "p99": float(np.percentile(lat, 99)),
            "max": float(np.max(lat)),
        }
    else:
        stats = {"p50": None, "p99": None, "max": None}
    return {"ticks": int(ticks), "overruns": int(overruns), "latency_ms": stats}
