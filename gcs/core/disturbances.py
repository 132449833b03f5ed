"""A flight's own disturbances: the schedule (``gcs fly --disturb``, ``[[disturbances]]``) and the
command-side model (``gcs disturb --target command``). Pure: no I/O, time passed in.

**Schedule.** ``t=20 impulse z -0.4``, ``t=5 force yaw 0.02 10``, ``t=30 wind 2 90 20 moderate``,
``t=40 clear``; any of them may end with ``target=command``. ``t`` is the trajectory's time (s since
tracking started, the ``t`` column of samples.parquet); a disturbance is due at the first tick at or
after it, in the tracking phase. Words: ``impulse AXIS VALUE``, ``force AXIS VALUE DURATION_S``,
``wind SPEED_MPS DIRECTION_DEG [DURATION_S] [TURBULENCE]`` (no duration: until cleared), ``clear``.
Axes and directions are ENU world, units as in :class:`gcs.wire.simproto.Disturbance`.

**Command-side disturbances.** With ``--target command`` (a real vehicle has no simulated physics
to push) the ground station adds a velocity offset to the commands it sends, after the control law
and before the speed limits and the geofence (which still hold). The offset is what the same push
would do to the SITL's indoor airframe (0.55 kg; velocity loop time constants 0.27 s horizontal,
0.21 s vertical, yaw-rate loop 0.09 s on I_zz = 7.03e-3 kg m^2; linear drag 0.23 N/(m/s)):

* ``impulse AXIS V``: an offset of V (m/s, or rad/s on yaw) that decays linearly to zero over
  :data:`IMPULSE_DECAY_S` (0.5 s) — the velocity kick of the plant's impulse, given back by its
  velocity loop in about that time;
* ``force AXIS F DURATION``: a constant offset of ``F * FORCE_GAIN[axis]`` for the duration —
  tau / m (0.49 (m/s)/N horizontally, 0.38 (m/s)/N vertically) or tau / I_zz (12.8 (rad/s)/(N m))
  on yaw: the velocity a force of F pushes the vehicle to before its velocity loop answers;
* ``wind SPEED DIR [DURATION]``: a constant horizontal offset of ``SPEED * WIND_GAIN`` (0.11) toward
  DIR: the drag force 0.23 N/(m/s) times SPEED through the same tau / m. Turbulence is not modelled
  on the command side (refused);
* ``clear``: removes every offset.

The ground station refuses ``--target command`` requests from other processes unless ``gcs fly``
was started with ``--allow-command-disturb``; its own schedule needs no permission.
"""

from __future__ import annotations

import math
import shlex
from dataclasses import dataclass, field
from typing import Any

from gcs.wire import simproto
from gcs.wire.errors import UserFacingError

IMPULSE_DECAY_S = 0.5
_MASS_KG, _IZZ_KGM2 = 0.55, 7.03e-3
_TAU_XY_S, _TAU_Z_S, _TAU_YAW_S = 0.27, 0.21, 0.09
_DRAG_XY = 0.23
#: Velocity offset per unit force: (m/s)/N on x, y, z; (rad/s)/(N m) on yaw.
FORCE_GAIN: dict[str, float] = {"x": _TAU_XY_S / _MASS_KG, "y": _TAU_XY_S / _MASS_KG, "z": _TAU_Z_S / _MASS_KG,
                                "yaw": _TAU_YAW_S / _IZZ_KGM2}
#: Horizontal velocity offset per m/s of wind, (m/s)/(m/s).
WIND_GAIN = _DRAG_XY * _TAU_XY_S / _MASS_KG
TARGETS: tuple[str, ...] = ("plant", "command")
CHANNELS: tuple[str, ...] = ("x", "y", "z", "yaw")


class DisturbScheduleError(UserFacingError, ValueError):
    """A scheduled disturbance that cannot be parsed or is out of range."""


@dataclass(frozen=True)
class ScheduledDisturbance:
    """One scheduled disturbance: due at trajectory time ``t_s``, sent to ``target``."""

    t_s: float
    dist: simproto.Disturbance
    target: str = "plant"

    def describe(self) -> str:
        return f"t={self.t_s:g} {describe(self.dist)}" + (" [command]" if self.target == "command" else "")


def describe(d: simproto.Disturbance) -> str:
    """A short human form: ``impulse z -0.4``, ``force yaw 0.02 for 10 s``, ``wind 2 m/s toward 90 deg``."""
    if d.kind == "impulse":
        return f"impulse {d.axis} {d.value:g}"
    if d.kind == "force":
        return f"force {d.axis} {d.value:g} for {d.duration_s:g} s"
    if d.kind == "wind":
        dur = f" for {d.duration_s:g} s" if d.duration_s is not None else ""
        turb = f", {d.turbulence} turbulence" if d.turbulence != "none" else ""
        return f"wind {d.speed_mps:g} m/s toward {d.direction_deg:g} deg{turb}{dur}"
    return "clear"


def _number(spec: str, word: str, what: str) -> float:
    try:
        v = float(word)
    except ValueError:
        raise DisturbScheduleError(f"--disturb {spec!r}: {what} {word!r} is not a number") from None
    if not math.isfinite(v):
        raise DisturbScheduleError(f"--disturb {spec!r}: {what} must be finite, not {word!r}")
    return v


def parse_schedule_item(spec: str) -> dict[str, Any]:
    """``"t=20 impulse z -0.4"`` -> the ``[[disturbances]]`` table it stands for (validated)."""
    words = shlex.split(spec)
    target = "plant"
    rest = []
    for w in words:
        if w.startswith("target="):
            target = w.partition("=")[2]
        else:
            rest.append(w)
    if target not in TARGETS:
        raise DisturbScheduleError(f"--disturb {spec!r}: target {target!r} must be plant or command")
    if not rest or not rest[0].startswith("t="):
        raise DisturbScheduleError(f"--disturb {spec!r} must start with t=SECONDS (e.g. \"t=20 impulse z -0.4\")")
    t_s = _number(spec, rest[0][2:], "t")
    kind, args = (rest[1], rest[2:]) if len(rest) > 1 else ("", [])
    item: dict[str, Any] = {"t_s": t_s, "kind": kind, "target": target}
    usage = {"impulse": "impulse AXIS VALUE", "force": "force AXIS VALUE DURATION_S",
             "wind": "wind SPEED_MPS DIRECTION_DEG [DURATION_S] [TURBULENCE]", "clear": "clear"}
    if kind not in usage:
        raise DisturbScheduleError(f"--disturb {spec!r}: kind {kind!r} must be one of impulse, force, wind, clear")
    n_args = {"impulse": (2, 2), "force": (3, 3), "wind": (2, 4), "clear": (0, 0)}[kind]
    if not n_args[0] <= len(args) <= n_args[1]:
        raise DisturbScheduleError(f"--disturb {spec!r}: expected t=SECONDS {usage[kind]}")
    if kind in ("impulse", "force"):
        item["axis"] = args[0]
        item["value"] = _number(spec, args[1], "value")
        if kind == "force":
            item["duration_s"] = _number(spec, args[2], "duration")
    elif kind == "wind":
        item["speed_mps"] = _number(spec, args[0], "speed")
        item["direction_deg"] = _number(spec, args[1], "direction")
        for w in args[2:]:
            if w in simproto.TURBULENCE_LEVELS:
                item["turbulence"] = w
            else:
                item["duration_s"] = _number(spec, w, "duration")
    try:
        to_scheduled(item)
    except DisturbScheduleError as exc:
        raise DisturbScheduleError(f"--disturb {spec!r}: {exc}") from None
    return item


def to_scheduled(item: Any, index: int = 0) -> ScheduledDisturbance:
    """A ``[[disturbances]]`` entry (a mapping or an object with the same attributes) as a validated
    :class:`ScheduledDisturbance`; its request carries ``id = "schedule-<index>"``, ``source = "schedule"``."""
    get: Any = item.get if isinstance(item, dict) else (lambda k, d=None: getattr(item, k, d))
    target = get("target", "plant") or "plant"
    dist = simproto.Disturbance(
        kind=get("kind"), axis=get("axis"), value=get("value"), duration_s=get("duration_s"),
        speed_mps=get("speed_mps"), direction_deg=get("direction_deg"), turbulence=get("turbulence", "none") or "none",
        id=f"schedule-{index}", source="schedule")
    try:
        dist.validate()
        if target == "command":
            check_command_side(dist)
    except simproto.DisturbanceError as exc:
        raise DisturbScheduleError(str(exc)) from None
    t_s = get("t_s")
    if not isinstance(t_s, int | float) or isinstance(t_s, bool) or not math.isfinite(t_s) or t_s < 0:
        raise DisturbScheduleError(f"t_s={t_s!r} must be a finite time >= 0 s (trajectory time)")
    return ScheduledDisturbance(float(t_s), dist, target)


def check_command_side(dist: simproto.Disturbance) -> None:
    """Refuse what the command-side model cannot represent (raises :class:`gcs.wire.simproto.DisturbanceError`)."""
    if dist.kind == "wind" and dist.turbulence != "none":
        raise simproto.DisturbanceError(
            f"turbulence={dist.turbulence!r} is not modelled on --target command (steady wind only); "
            "use --turbulence none, or the plant target")


@dataclass
class _Offset:
    kind: str
    vec: tuple[float, float, float, float]  # x, y, z (m/s), yaw (rad/s)
    t0_s: float
    until_s: float  # inf: until cleared


@dataclass
class CommandDisturber:
    """The command-side disturbances in effect (see the module docstring). Time in s, any monotonic clock."""

    active: list[_Offset] = field(default_factory=list)
    applied: int = 0

    def apply(self, dist: simproto.Disturbance, now_s: float) -> None:
        """Start ``dist`` at ``now_s`` (raises :class:`gcs.wire.simproto.DisturbanceError` for what the
        model refuses)."""
        dist.validate()
        check_command_side(dist)
        self.applied += 1
        if dist.kind == "clear":
            self.active.clear()
            return
        vec = [0.0, 0.0, 0.0, 0.0]
        if dist.kind in ("impulse", "force"):
            assert dist.axis is not None and dist.value is not None
            i = CHANNELS.index(dist.axis)
            vec[i] = float(dist.value) * (1.0 if dist.kind == "impulse" else FORCE_GAIN[dist.axis])
            until = now_s + (IMPULSE_DECAY_S if dist.kind == "impulse" else float(dist.duration_s or 0.0))
        else:
            assert dist.speed_mps is not None and dist.direction_deg is not None
            a = math.radians(float(dist.direction_deg))
            s = float(dist.speed_mps) * WIND_GAIN
            vec[0], vec[1] = s * math.cos(a), s * math.sin(a)
            until = now_s + float(dist.duration_s) if dist.duration_s is not None else math.inf
            self.active = [o for o in self.active if o.kind != "wind"]  # a new wind replaces the old
        self.active.append(_Offset(dist.kind, (vec[0], vec[1], vec[2], vec[3]), now_s, until))

    def offset(self, now_s: float) -> dict[str, float]:
        """The velocity offset by channel at ``now_s``: x, y, z in m/s (ENU), yaw in rad/s."""
        self.active = [o for o in self.active if now_s < o.until_s]
        out = dict.fromkeys(CHANNELS, 0.0)
        for o in self.active:
            w = 1.0
            if o.kind == "impulse":
                w = max(0.0, 1.0 - (now_s - o.t0_s) / IMPULSE_DECAY_S)
            for ch, v in zip(CHANNELS, o.vec, strict=True):
                out[ch] += w * v
        return out

    @property
    def any_active(self) -> bool:
        return bool(self.active)
