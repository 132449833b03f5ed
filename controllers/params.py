"""Parameter checking shared by the laws: one sentence per refusal, naming key, value and range."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

from controllers.errors import ControllerParamError, InvalidTimeStep, NonFiniteInput

CHANNELS: tuple[str, ...] = ("z", "yaw", "x", "y")


def _fmt(value: object) -> str:
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    return repr(value) if isinstance(value, str) else str(value)


def fail(law: str, key: str, value: object, rule: str) -> ControllerParamError:
    """The error for ``law.key = value`` breaking ``rule`` (e.g. "must be > 0 (the paper uses 2..30)")."""
    return ControllerParamError(f"{law}.{key} = {_fmt(value)}: {rule}")


def real(
    law: str,
    key: str,
    value: object,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = True,
    hi_open: bool = False,
    hint: str = "",
) -> float:
    """``value`` as a finite float within the bounds, else ControllerParamError.

    Bounds are open or closed as flagged; a ``None`` bound is no bound. ``hint`` is added in
    parentheses after the range, e.g. "the paper uses 2..30".
    """
    lo_s = "(" if lo_open else "["
    hi_s = ")" if hi_open else "]"
    if lo is not None and hi is not None:
        rng = f"must be in {lo_s}{_fmt(float(lo))}, {_fmt(float(hi))}{hi_s}"
    elif lo is not None:
        rng = f"must be {'>' if lo_open else '>='} {_fmt(float(lo))}"
    elif hi is not None:
        rng = f"must be {'<' if hi_open else '<='} {_fmt(float(hi))}"
    else:
        rng = "must be a finite number"
    if hint:
        rng += f" ({hint})"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        kind = rng if lo is None and hi is None else "must be a number " + rng.removeprefix("must be ")
        raise fail(law, key, value, kind)
    v = float(value)
    if not math.isfinite(v):
        raise fail(law, key, value, rng)
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise fail(law, key, value, rng)
    if hi is not None and (v >= hi if hi_open else v > hi):
        raise fail(law, key, value, rng)
    return v


def integer(law: str, key: str, value: object, *, lo: int, hi: int) -> int:
    """``value`` as an int in [lo, hi] (a float with an integral value is accepted)."""
    rule = f"must be an integer in [{lo}, {hi}]"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise fail(law, key, value, rule)
    if isinstance(value, float) and not (math.isfinite(value) and value.is_integer()):
        raise fail(law, key, value, rule)
    v = int(value)
    if not lo <= v <= hi:
        raise fail(law, key, value, rule)
    return v


def vector(law: str, key: str, value: object, length: int) -> tuple[float, ...]:
    """``value`` as a tuple of ``length`` finite floats."""
    rule = f"must be a list of {length} finite numbers"
    if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
        raise fail(law, key, value, rule)
    items = list(value)
    if len(items) != length or any(
        isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)) for v in items
    ):
        raise fail(law, key, items, rule)
    return tuple(float(v) for v in items)


def limits(law: str, u_min: object, u_max: object) -> tuple[float | None, float | None]:
    """Optional output limits; when both are given ``u_min < u_max``."""
    lo = None if u_min is None else real(law, "u_min", u_min, hint="or None for no limit")
    hi = None if u_max is None else real(law, "u_max", u_max, hint="or None for no limit")
    if lo is not None and hi is not None and not lo < hi:
        raise fail(law, "u_min", lo, f"must be < u_max = {_fmt(hi)}")
    return lo, hi


def channel(law: str, value: object) -> str:
    if value not in CHANNELS:
        raise fail(law, "channel", value, "must be one of " + ", ".join(repr(c) for c in CHANNELS))
    return str(value)


def check_keys(law: str, given: Mapping[str, Any], allowed: Iterable[str]) -> None:
    """Refuse keys a law does not have, listing the ones it has."""
    allowed_set = set(allowed)
    unknown = sorted(k for k in given if k not in allowed_set)
    if unknown:
        raise ControllerParamError(
            f"{law}: unknown parameter{'s' if len(unknown) > 1 else ''} "
            + ", ".join(repr(k) for k in unknown)
            + "; allowed: "
            + ", ".join(sorted(allowed_set))
        )


def finite_input(what: str, value: float) -> float:
    """A runtime input as float, refusing NaN/inf (NonFiniteInput) without touching state."""
    v = float(value)
    if not math.isfinite(v):
        raise NonFiniteInput(f"{what} = {value}: must be finite")
    return v


def time_step(dt_s: float) -> float:
    """A runtime time step, s: finite and > 0."""
    dt = finite_input("dt_s", dt_s)
    if dt <= 0.0:
        raise InvalidTimeStep(f"dt_s = {dt_s}: must be > 0 s")
    return dt
