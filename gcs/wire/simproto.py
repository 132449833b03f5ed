"""The wire protocol between the ground station, the disturbance CLI and the SITL plant.

Only what crosses a process boundary lives here (key layout, payload formats);
docs/PROTOCOL.md is the prose version. Pure: no Zenoh import.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import asdict, dataclass
from typing import Any, Literal

DEFAULT_VEHICLE = "drone1"
AXES: tuple[str, ...] = ("x", "y", "z", "yaw")
TURBULENCE_LEVELS: tuple[str, ...] = ("none", "light", "moderate", "severe")


def default_mocap_key(vehicle: str = DEFAULT_VEHICLE) -> str:
    """The key a VRPN mocap driver's ``/vrpn_mocap/<body>/pose`` topic has over zenoh-bridge-ros2dds."""
    return f"vrpn_mocap/{vehicle}/pose"


def clock_key(vehicle: str = DEFAULT_VEHICLE) -> str:
    """Lockstep clock ticks published by the plant (see :func:`encode_clock`)."""
    return f"sim/{vehicle}/clock"


def disturb_key(vehicle: str = DEFAULT_VEHICLE) -> str:
    """Queryable on the plant: a disturbance request in, an acknowledgement out."""
    return f"sim/{vehicle}/disturb"


def events_key(vehicle: str = DEFAULT_VEHICLE) -> str:
    """The plant publishes every applied disturbance (the acknowledgement JSON) here."""
    return f"sim/{vehicle}/events"


def command_disturb_key(vehicle: str = DEFAULT_VEHICLE) -> str:
    """Queryable on a flying ground station: disturbance added to its commands (``--target command``)."""
    return f"gcs/{vehicle}/disturb"


# --- lockstep clock ------------------------------------------------------------

_CLOCK = struct.Struct("<QdQ")


@dataclass(frozen=True, slots=True)
class ClockTick:
    """One lockstep tick: the plant is at ``sim_time_s`` and has sent ``mavlink_tx_count`` MAVLink
    messages so far, so the ground station can drain exactly those before it answers (determinism)."""

    step: int
    sim_time_s: float
    mavlink_tx_count: int


def encode_clock(tick: ClockTick) -> bytes:
    """Clock payload: little-endian uint64 step, float64 sim time (s), uint64 MAVLink tx count. 24 bytes."""
    return _CLOCK.pack(tick.step, tick.sim_time_s, tick.mavlink_tx_count)


def decode_clock(payload: bytes) -> ClockTick:
    if len(payload) != _CLOCK.size:
        raise ValueError(f"clock payload is {len(payload)} bytes, expected {_CLOCK.size}")
    step, t, n = _CLOCK.unpack(payload)
    if not math.isfinite(t):
        raise ValueError("clock sim time is not finite")
    return ClockTick(int(step), float(t), int(n))


def lockstep_answer_ms(sim_time_s: float) -> int:
    """The ``time_boot_ms`` a ground station puts in the setpoint that answers the tick at ``sim_time_s``."""
    return int(round(sim_time_s * 1000.0))


# --- disturbances ----------------------------------------------------------------

Kind = Literal["impulse", "force", "wind", "clear"]


class DisturbanceError(ValueError):
    """A disturbance request that is malformed or out of range."""


@dataclass(frozen=True)
class Disturbance:
    """One disturbance request. Axes and directions are in the ENU world frame.

    * impulse: instantaneous change of velocity, ``value`` m/s on x/y/z or rad/s on yaw (the paper's pen).
    * force: ``value`` N on x/y/z or N*m on yaw, held for ``duration_s`` (the paper's fan).
    * wind: steady wind of ``speed_mps`` blowing *toward* ``direction_deg`` (counter-clockwise from +x/east),
      plus Dryden turbulence of the given level, for ``duration_s`` (None: until cleared).
    * clear: removes every active force and wind.
    """

    kind: Kind
    axis: str | None = None
    value: float | None = None
    duration_s: float | None = None
    speed_mps: float | None = None
    direction_deg: float | None = None
    turbulence: str = "none"
    id: str = ""
    source: str = ""

    def to_json(self) -> bytes:
        return json.dumps({k: v for k, v in asdict(self).items() if v is not None}).encode()

    @staticmethod
    def from_json(payload: bytes | str) -> Disturbance:
        try:
            d = json.loads(payload)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DisturbanceError(f"disturbance request is not JSON: {exc}") from exc
        if not isinstance(d, dict):
            raise DisturbanceError("disturbance request must be a JSON object")
        known = set(Disturbance.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise DisturbanceError(f"unknown disturbance field(s): {', '.join(unknown)}")
        try:
            dist = Disturbance(**d)
        except TypeError as exc:
            raise DisturbanceError(str(exc)) from exc
        dist.validate()
        return dist

    def validate(self) -> None:
        def finite(name: str, v: Any, lo: float, hi: float) -> None:
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v) or not lo <= v <= hi:
                raise DisturbanceError(f"{name}={v!r} must be a finite number in [{lo}, {hi}]")

        if self.kind == "impulse":
            if self.axis not in AXES:
                raise DisturbanceError(f"axis={self.axis!r} must be one of {', '.join(AXES)}")
            finite("value", self.value, -10.0, 10.0)
        elif self.kind == "force":
            if self.axis not in AXES:
                raise DisturbanceError(f"axis={self.axis!r} must be one of {', '.join(AXES)}")
            finite("value", self.value, -50.0, 50.0)
            finite("duration_s", self.duration_s, 0.0, 3600.0)
        elif self.kind == "wind":
            finite("speed_mps", self.speed_mps, 0.0, 30.0)
            finite("direction_deg", self.direction_deg, -360.0, 360.0)
            if self.turbulence not in TURBULENCE_LEVELS:
                raise DisturbanceError(f"turbulence={self.turbulence!r} must be one of {', '.join(TURBULENCE_LEVELS)}")
            if self.duration_s is not None:
                finite("duration_s", self.duration_s, 0.0, 3600.0)
        elif self.kind != "clear":
            raise DisturbanceError(f"kind={self.kind!r} must be one of impulse, force, wind, clear")


def ack_json(dist: Disturbance, sim_time_s: float, step: int) -> bytes:
    """The plant's acknowledgement (also published on :func:`events_key`)."""
    body = {k: v for k, v in asdict(dist).items() if v is not None}
    body.update(ok=True, sim_time_s=sim_time_s, step=step)
    return json.dumps(body).encode()


def nack_json(error: str, request: str = "") -> bytes:
    return json.dumps({"ok": False, "error": error, "request": request}).encode()
