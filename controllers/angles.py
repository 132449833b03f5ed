"""Angle wrapping for the yaw channel (controllers must not depend on ``gcs``)."""

from __future__ import annotations

import math

_PI = math.pi
_TWO_PI = 2.0 * math.pi
_fmod = math.fmod  # a module global: wrap_pi runs on every yaw sample of every vehicle


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to (-pi, pi], rad."""
    a = _fmod(angle_rad + _PI, _TWO_PI)
    if a <= 0.0:
        a += _TWO_PI
    return a - _PI


class Unwrapper:
    """Turn a wrapped angle sequence into a continuous one, rad.

    A differentiator fed a raw yaw that jumps from +pi to -pi would see a 2*pi step and
    report a huge rate; fed the unwrapped sequence it sees the true, smooth motion. Each new
    sample is placed within pi of the previous unwrapped value.
    """

    __slots__ = ("_enabled", "_last")

    def __init__(self, enabled: bool) -> None:
        self._enabled = enabled
        self._last: float | None = None

    def reset(self, angle_rad: float) -> float:
        self._last = angle_rad
        return angle_rad

    def peek(self, angle_rad: float) -> float:
        """The unwrapped value of ``angle_rad`` without committing it."""
        if not self._enabled or self._last is None:
            return angle_rad
        return self._last + wrap_pi(angle_rad - self._last)

    def commit(self, unwrapped_rad: float) -> None:
        self._last = unwrapped_rad
