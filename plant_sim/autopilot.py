"""The autopilot's mode logic, PX4 and ArduPilot flavours: modes, arming, takeoff, land, failsafes.

Pure: no MAVLink import, no clock read. Time (sim seconds) is passed into every call.
The MAVLink endpoint turns messages into calls here and the replies here into
messages; the runner calls :meth:`Autopilot.update` once per I/O step, which sets the
semi-autopilot's velocity + yaw-rate setpoint on the vehicle (``SimVehicle.set_setpoint``).

Position hold, takeoff and landing are computed from the vehicle's true state with a
P loop that produces velocity setpoints (there is no separate estimator: indoors the
real autopilots fuse the very mocap pose the plant emits).

Frames: ENU world (x east, y north, z up), yaw about +z from +x (rad), yaw rate
counter-clockwise positive (rad/s). NED exists only in the MAVLink endpoint.

The MAVLink numbers below (commands, results, states, mode numbers) are fixed by the
MAVLink ``common.xml``, PX4's ``px4_custom_mode.h`` and ArduCopter's ``mode.h``; the
test suite cross-checks them against pymavlink.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike

from controllers.angles import wrap_pi
from gcs.wire.frames import yaw_from_quat
from plant_sim.config import ArduPilotParams, Px4Params

# --- MAVLink numbers (common.xml) ----------------------------------------------------


class MavCmd(enum.IntEnum):
    NAV_RETURN_TO_LAUNCH = 20
    NAV_LAND = 21
    NAV_TAKEOFF = 22
    DO_SET_MODE = 176
    COMPONENT_ARM_DISARM = 400
    SET_MESSAGE_INTERVAL = 511
    REQUEST_MESSAGE = 512
    REQUEST_AUTOPILOT_CAPABILITIES = 520


class MavResult(enum.IntEnum):
    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class LandedState(enum.IntEnum):
    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class MavState(enum.IntEnum):
    STANDBY = 3
    ACTIVE = 4
    CRITICAL = 5


class Severity(enum.IntEnum):
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6


class ModeFlag(enum.IntFlag):
    CUSTOM_MODE_ENABLED = 1
    AUTO_ENABLED = 4
    GUIDED_ENABLED = 8
    STABILIZE_ENABLED = 16
    MANUAL_INPUT_ENABLED = 64
    SAFETY_ARMED = 128


MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
FORCE_MAGIC = 21196
"""COMPONENT_ARM_DISARM param2 that forces arming/disarming (e.g. disarm in the air)."""


# --- what the autopilot drives and what it is given ------------------------------------


class StateLike(Protocol):
    @property
    def t_s(self) -> float: ...
    @property
    def pos_enu_m(self) -> ArrayLike: ...
    @property
    def vel_enu_mps(self) -> ArrayLike: ...
    @property
    def quat_enu_xyzw(self) -> ArrayLike: ...


class VehicleLike(Protocol):
    """The part of ``plant_sim.vehicle.SimVehicle`` the autopilot uses."""

    @property
    def state(self) -> StateLike: ...
    @property
    def landed(self) -> bool: ...
    @property
    def armed(self) -> bool: ...
    def arm(self) -> None: ...
    def disarm(self) -> None: ...
    def set_setpoint(self, vel_enu_mps: Sequence[float], yaw_rate_radps: float) -> None: ...


Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Setpoint:
    """A ground-station target, already converted from NED at the MAVLink edge.

    ``frame="local"``: ``pos_m`` and ``vel_mps`` are ENU world (m, m/s).
    ``frame="body"``: they are in the heading frame (x forward, y left, z up), rotated by
    the vehicle's current yaw when applied; ``pos_m`` is then an offset from the current
    position and ``yaw_rad`` an offset from the current heading (as ArduPilot treats
    BODY_NED). In the local frame ``yaw_rad`` is an absolute ENU heading. ``yaw_rate_radps``
    is ENU (counter-clockwise positive) in both. ``None`` marks a field the type_mask
    leaves unused.
    """

    frame: Literal["local", "body"]
    pos_m: Vec3 | None = None
    vel_mps: Vec3 | None = None
    yaw_rad: float | None = None
    yaw_rate_radps: float | None = None


@dataclass(frozen=True, slots=True)
class _Target:
    """A setpoint resolved into the world frame at the time it was applied."""

    pos_enu_m: Vec3 | None
    vel_enu_mps: Vec3 | None
    yaw_rad: float | None
    yaw_rate_radps: float | None


@dataclass(frozen=True, slots=True)
class CommandReply:
    result: MavResult
    text: str = ""


class _Behaviour(enum.Enum):
    """What the vehicle is doing; modes map onto these."""

    IDLE = "idle"  # disarmed / no motion commanded
    HOLD = "hold"
    TAKEOFF = "takeoff"
    LAND = "land"
    EXTERNAL = "external"  # following the ground station's setpoints


@dataclass(frozen=True, slots=True)
class _Limits:
    vel_xy_mps: float
    vel_up_mps: float
    vel_down_mps: float
    yaw_rate_radps: float
    pos_xy_p: float
    pos_z_p: float
    yaw_p: float


_TAKEOFF_ACCEPT_M = 0.1  # takeoff complete within this of the target altitude (PX4 NAV_ACC_RAD-like)
_STREAM_WINDOW_S = 0.5


class Autopilot:
    """Common machinery: hold / takeoff / land behaviours, auto-disarm, STATUSTEXT queue, counters.

    Subclasses own the mode table and the rules (:class:`Px4Autopilot`, :class:`ArduPilotAutopilot`).
    """

    flavour: str = ""
    autopilot_type: int = 0

    def __init__(self, vehicle: VehicleLike, limits: _Limits) -> None:
        self.vehicle = vehicle
        self._lim = limits
        self.counters: dict[str, int] = {}
        self._texts: list[tuple[Severity, str]] = []
        self._behaviour = _Behaviour.IDLE
        self._hold_pos: Vec3 = (0.0, 0.0, 0.0)
        self._hold_yaw = 0.0
        self._takeoff_alt_m = 0.0
        self._target: _Target | None = None
        self._last_setpoint_t: float | None = None
        self._setpoint_times: deque[float] = deque(maxlen=64)
        self._armed_t = 0.0
        self._airborne_since_arm = False
        self._landed_since: float | None = None
        self._failsafe = False
        self._now = 0.0

    # --- state the endpoint reports ----------------------------------------------

    @property
    def mode(self) -> str:
        """The flavour's name of the current mode (as the truth log writes it)."""
        raise NotImplementedError

    @property
    def custom_mode(self) -> int:
        raise NotImplementedError

    @property
    def base_mode(self) -> int:
        raise NotImplementedError

    @property
    def armed(self) -> bool:
        return self.vehicle.armed

    @property
    def failsafe(self) -> bool:
        return self._failsafe

    @property
    def system_status(self) -> int:
        if self._failsafe and self.armed:
            return int(MavState.CRITICAL)
        return int(MavState.ACTIVE if self.armed else MavState.STANDBY)

    @property
    def landed_state(self) -> int:
        if not self.armed:
            return int(LandedState.ON_GROUND)
        if self._behaviour is _Behaviour.TAKEOFF:
            return int(LandedState.TAKEOFF)
        if self.vehicle.landed:
            return int(LandedState.ON_GROUND)
        if self._behaviour is _Behaviour.LAND:
            return int(LandedState.LANDING)
        return int(LandedState.IN_AIR)

    def pop_statustexts(self) -> list[tuple[Severity, str]]:
        """STATUSTEXT messages (severity, text <= 50 chars) queued since the last call."""
        out, self._texts = self._texts, []
        return out

    def _say(self, severity: Severity, text: str) -> None:
        self._texts.append((severity, text[:50]))

    def _count(self, name: str) -> None:
        self.counters[name] = self.counters.get(name, 0) + 1

    # --- inputs --------------------------------------------------------------------

    def command(self, cmd: int, params: Sequence[float], t_s: float) -> CommandReply:
        """A COMMAND_LONG / COMMAND_INT (params 1..7). Always returns a reply to acknowledge."""
        self._now = t_s
        self._count("commands_rx")
        p = [float(x) for x in params] + [math.nan] * (7 - len(params))
        if cmd == MavCmd.COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]) or p[0] not in (0.0, 1.0):
                return self._refuse(MavResult.DENIED, f"Arm/disarm: param1 {p[0]} is not 0 or 1")
            force = p[1] == FORCE_MAGIC
            return self._arm(t_s, force) if p[0] == 1.0 else self._disarm(t_s, force)
        if cmd == MavCmd.DO_SET_MODE:
            return self._do_set_mode(p, t_s)
        if cmd == MavCmd.NAV_TAKEOFF:
            return self._takeoff_cmd(p[6], t_s)
        if cmd == MavCmd.NAV_LAND:
            return self._land_cmd(t_s)
        self._count("commands_unsupported")
        return CommandReply(MavResult.UNSUPPORTED)

    def set_mode_message(self, base_mode: int, custom_mode: int, t_s: float) -> CommandReply:
        """The SET_MODE message (base mode flags and the full 32-bit custom mode)."""
        self._now = t_s
        return self._set_mode_bits(base_mode, custom_mode, t_s)

    def setpoint(self, sp: Setpoint, t_s: float) -> bool:
        """A validated ground-station setpoint; returns whether it now drives the vehicle."""
        self._now = t_s
        self._count("setpoints_rx")
        return self._accept_setpoint(sp, t_s)

    def update(self, t_s: float) -> None:
        """One I/O step: timers, failsafes, mode transitions, then the vehicle setpoint."""
        self._now = t_s
        self._tick_rules(t_s)
        self._auto_disarm(t_s)
        vel, rate = self._command(t_s)
        self.vehicle.set_setpoint(
            vel_enu_mps=(float(vel[0]), float(vel[1]), float(vel[2])), yaw_rate_radps=float(rate)
        )

    # --- flavour hooks ---------------------------------------------------------------

    def _arm(self, t_s: float, force: bool) -> CommandReply:
        raise NotImplementedError

    def _do_set_mode(self, p: list[float], t_s: float) -> CommandReply:
        raise NotImplementedError

    def _set_mode_bits(self, base_mode: int, custom_mode: int, t_s: float) -> CommandReply:
        raise NotImplementedError

    def _takeoff_cmd(self, alt_m: float, t_s: float) -> CommandReply:
        raise NotImplementedError

    def _land_cmd(self, t_s: float) -> CommandReply:
        raise NotImplementedError

    def _accept_setpoint(self, sp: Setpoint, t_s: float) -> bool:
        raise NotImplementedError

    def _tick_rules(self, t_s: float) -> None:
        raise NotImplementedError

    def _disarm_after_touchdown_s(self) -> float:
        raise NotImplementedError

    def _disarm_preflight_s(self) -> float:
        raise NotImplementedError

    def _on_disarmed(self) -> None:
        """Called after any disarm (flavours reset their flight state)."""

    # --- shared behaviour ----------------------------------------------------------

    def _refuse(self, result: MavResult, text: str, severity: Severity = Severity.CRITICAL) -> CommandReply:
        self._count("commands_refused")
        self._say(severity, text)
        return CommandReply(result, text)

    def _pos_yaw(self) -> tuple[np.ndarray, float]:
        s = self.vehicle.state
        return np.asarray(s.pos_enu_m, dtype=np.float64), yaw_from_quat(s.quat_enu_xyzw)

    def _enter_hold(self) -> None:
        pos, yaw = self._pos_yaw()
        self._hold_pos = (float(pos[0]), float(pos[1]), float(pos[2]))
        self._hold_yaw = yaw
        self._behaviour = _Behaviour.HOLD

    def _enter_takeoff(self, alt_m: float) -> None:
        self._enter_hold()
        self._takeoff_alt_m = alt_m
        self._behaviour = _Behaviour.TAKEOFF

    def _enter_land(self) -> None:
        self._enter_hold()
        self._behaviour = _Behaviour.LAND

    def _do_arm(self, t_s: float) -> None:
        self.vehicle.arm()
        self._armed_t = t_s
        self._airborne_since_arm = False
        self._landed_since = None
        self._say(Severity.INFO, "Armed")

    def _do_disarm(self, reason: str) -> None:
        self.vehicle.disarm()
        self._landed_since = None
        self._say(Severity.INFO, f"Disarmed{': ' + reason if reason else ''}")
        self._on_disarmed()

    def _disarm(self, t_s: float, force: bool) -> CommandReply:
        if not self.armed:
            return CommandReply(MavResult.ACCEPTED)
        if not self.vehicle.landed and not force:
            return self._refuse(self._refusal_result(), "Disarming denied: not landed")
        self._do_disarm("by command" if self.vehicle.landed else "forced in flight")
        return CommandReply(MavResult.ACCEPTED)

    def _refusal_result(self) -> MavResult:
        return MavResult.DENIED

    def _stream_ok(self, t_s: float, min_rate_hz: float) -> bool:
        """Setpoints received faster than ``min_rate_hz`` over the last 0.5 s (sim time)."""
        n = sum(1 for t in self._setpoint_times if t_s - _STREAM_WINDOW_S < t <= t_s)
        return n > min_rate_hz * _STREAM_WINDOW_S

    def _resolve(self, sp: Setpoint) -> _Target:
        if sp.frame == "local":
            return _Target(sp.pos_m, sp.vel_mps, sp.yaw_rad, sp.yaw_rate_radps)
        pos, yaw = self._pos_yaw()
        c, s = math.cos(yaw), math.sin(yaw)

        def rot(v: Vec3) -> Vec3:
            return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])

        p = None
        if sp.pos_m is not None:
            off = rot(sp.pos_m)
            p = (float(pos[0]) + off[0], float(pos[1]) + off[1], float(pos[2]) + off[2])
        v = rot(sp.vel_mps) if sp.vel_mps is not None else None
        y = wrap_pi(yaw + sp.yaw_rad) if sp.yaw_rad is not None else None
        return _Target(p, v, y, sp.yaw_rate_radps)

    def _auto_disarm(self, t_s: float) -> None:
        if not self.armed:
            return
        landed = self.vehicle.landed
        if not landed:
            self._airborne_since_arm = True
            self._landed_since = None
            return
        if self._landed_since is None:
            self._landed_since = t_s
        if self._behaviour is _Behaviour.TAKEOFF:
            return
        if self._airborne_since_arm or self._behaviour is _Behaviour.LAND:
            if t_s - self._landed_since >= self._disarm_after_touchdown_s():
                self._do_disarm("landed")
        else:
            limit = self._disarm_preflight_s()
            if limit > 0.0 and t_s - self._armed_t >= limit:
                self._do_disarm("no takeoff")

    # The per-step path below is plain floats: numpy's per-call overhead on 3-vectors cost more
    # than the arithmetic (the results are the same operations on the same numbers).

    def _pos_yaw_floats(self) -> tuple[Vec3, float]:
        s = self.vehicle.state
        x, y, z = np.asarray(s.pos_enu_m, dtype=np.float64).tolist()
        return (x, y, z), yaw_from_quat(s.quat_enu_xyzw)

    def _clip(self, v: Vec3, rate: float) -> tuple[Vec3, float]:
        lim = self._lim
        vx, vy, vz = v
        h = math.hypot(vx, vy)
        if h > lim.vel_xy_mps:
            k = lim.vel_xy_mps / h
            vx, vy = vx * k, vy * k
        vz = min(max(vz, -lim.vel_down_mps), lim.vel_up_mps)
        return (vx, vy, vz), min(max(rate, -lim.yaw_rate_radps), lim.yaw_rate_radps)

    def _hold_cmd(self, pos: Vec3, yaw: float, target: Vec3, yaw_t: float) -> tuple[Vec3, float]:
        lim = self._lim
        v = (lim.pos_xy_p * (target[0] - pos[0]), lim.pos_xy_p * (target[1] - pos[1]),
             lim.pos_z_p * (target[2] - pos[2]))
        return v, lim.yaw_p * wrap_pi(yaw_t - yaw)

    def _command(self, t_s: float) -> tuple[Vec3, float]:
        """The velocity (ENU m/s) and yaw-rate (rad/s) setpoint for the current behaviour."""
        zero = (0.0, 0.0, 0.0)
        if not self.armed:
            return zero, 0.0
        b = self._behaviour
        if b is _Behaviour.IDLE:
            return zero, 0.0
        pos, yaw = self._pos_yaw_floats()
        if b is _Behaviour.HOLD:
            v, r = self._hold_cmd(pos, yaw, self._hold_pos, self._hold_yaw)
        elif b is _Behaviour.TAKEOFF:
            target = (self._hold_pos[0], self._hold_pos[1], self._takeoff_alt_m)
            v, r = self._hold_cmd(pos, yaw, target, self._hold_yaw)
            v = (v[0], v[1], min(v[2], self._takeoff_speed_mps()))
            if abs(self._takeoff_alt_m - pos[2]) < _TAKEOFF_ACCEPT_M:
                self._takeoff_done(t_s)
        elif b is _Behaviour.LAND:
            v, r = self._hold_cmd(pos, yaw, self._hold_pos, self._hold_yaw)
            v = (v[0], v[1], -self._land_speed_mps())
        else:
            v, r = self._external_cmd(pos, yaw)
        return self._clip(v, r)

    def _external_cmd(self, pos: Vec3, yaw: float) -> tuple[Vec3, float]:
        tgt = self._target
        if tgt is None:
            return self._hold_cmd(pos, yaw, self._hold_pos, self._hold_yaw)
        lim = self._lim
        if tgt.pos_enu_m is not None:
            tp = tgt.pos_enu_m
            v = (lim.pos_xy_p * (tp[0] - pos[0]), lim.pos_xy_p * (tp[1] - pos[1]), lim.pos_z_p * (tp[2] - pos[2]))
            if tgt.vel_enu_mps is not None:
                tv = tgt.vel_enu_mps
                v = (v[0] + tv[0], v[1] + tv[1], v[2] + tv[2])
        elif tgt.vel_enu_mps is not None:
            tv = tgt.vel_enu_mps
            v = (float(tv[0]), float(tv[1]), float(tv[2]))
        else:
            v = (0.0, 0.0, 0.0)
        if tgt.yaw_rad is not None:
            r = lim.yaw_p * wrap_pi(tgt.yaw_rad - yaw)
        elif tgt.yaw_rate_radps is not None:
            r = tgt.yaw_rate_radps
        else:
            r = 0.0
        return v, r

    def _takeoff_speed_mps(self) -> float:
        raise NotImplementedError

    def _land_speed_mps(self) -> float:
        raise NotImplementedError

    def _takeoff_done(self, t_s: float) -> None:
        raise NotImplementedError


# --- PX4 -------------------------------------------------------------------------------


class Px4Main(enum.IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class Px4Auto(enum.IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 custom_mode: main mode in bits 16-23, sub mode in bits 24-31."""
    return (main & 0xFF) << 16 | (sub & 0xFF) << 24


_PX4_NAMES: dict[tuple[int, int], str] = {
    (Px4Main.ALTCTL, 0): "ALTCTL",
    (Px4Main.POSCTL, 0): "POSCTL",
    (Px4Main.OFFBOARD, 0): "OFFBOARD",
    (Px4Main.AUTO, Px4Auto.TAKEOFF): "AUTO.TAKEOFF",
    (Px4Main.AUTO, Px4Auto.LOITER): "AUTO.LOITER",
    (Px4Main.AUTO, Px4Auto.LAND): "AUTO.LAND",
}
_PX4_HUMAN = {
    "ALTCTL": "Altitude",
    "POSCTL": "Position",
    "OFFBOARD": "Offboard",
    "AUTO.TAKEOFF": "Takeoff",
    "AUTO.LOITER": "Hold",
    "AUTO.LAND": "Land",
    "MANUAL": "Manual",
    "STABILIZED": "Stabilized",
    "ACRO": "Acro",
    "AUTO.MISSION": "Mission",
    "AUTO.RTL": "Return",
}
_PX4_UNAVAILABLE: dict[tuple[int, int], str] = {
    (Px4Main.MANUAL, 0): "MANUAL",
    (Px4Main.STABILIZED, 0): "STABILIZED",
    (Px4Main.ACRO, 0): "ACRO",
    (Px4Main.AUTO, Px4Auto.MISSION): "AUTO.MISSION",
    (Px4Main.AUTO, Px4Auto.RTL): "AUTO.RTL",
}


class Px4Autopilot(Autopilot):
    """PX4 multicopter: OFFBOARD needs a live stream, offboard loss holds then lands, auto-disarm.

    Simplifications (documented in plant_sim/RUNNING.md): POSCTL and ALTCTL behave as a
    position hold (sticks centred; there is no RC); NAV_TAKEOFF param7 is the height
    above the local origin (indoors there is no AMSL), NaN meaning MIS_TAKEOFF_ALT above
    the current position; modes that need RC or GPS are refused.
    """

    flavour = "px4"
    autopilot_type = MAV_AUTOPILOT_PX4

    def __init__(self, vehicle: VehicleLike, params: Px4Params) -> None:
        super().__init__(
            vehicle,
            _Limits(
                params.max_vel_xy_mps,
                params.max_vel_up_mps,
                params.max_vel_down_mps,
                params.max_yaw_rate_radps,
                params.pos_xy_p_per_s,
                params.pos_z_p_per_s,
                params.yaw_p_per_s,
            ),
        )
        self.p = params
        # PX4 boots into Hold when it has a position estimate and no RC.
        self._mode = "AUTO.LOITER"
        self._failsafe_land_at: float | None = None
        self._enter_hold()

    @property
    def mode(self) -> str:
        return self._mode

    @property
    def custom_mode(self) -> int:
        for (main, sub), name in _PX4_NAMES.items():
            if name == self._mode:
                return px4_custom_mode(main, sub)
        raise AssertionError(self._mode)

    @property
    def base_mode(self) -> int:
        f = ModeFlag.CUSTOM_MODE_ENABLED | ModeFlag.STABILIZE_ENABLED | ModeFlag.GUIDED_ENABLED
        if self._mode.startswith("AUTO") or self._mode == "OFFBOARD":
            f |= ModeFlag.AUTO_ENABLED
        else:
            f |= ModeFlag.MANUAL_INPUT_ENABLED
        if self.armed:
            f |= ModeFlag.SAFETY_ARMED
        return int(f)

    def _refusal_result(self) -> MavResult:
        return MavResult.TEMPORARILY_REJECTED

    def _takeoff_speed_mps(self) -> float:
        return self.p.takeoff_speed_mps

    def _land_speed_mps(self) -> float:
        return self.p.land_speed_mps

    def _disarm_after_touchdown_s(self) -> float:
        return self.p.disarm_land_s

    def _disarm_preflight_s(self) -> float:
        return self.p.disarm_preflight_s

    def _set(self, name: str) -> None:
        """Enter a mode (the caller has checked it is allowed)."""
        if name != self._mode:
            self._say(Severity.INFO, f"{_PX4_HUMAN[name]} mode")
        self._mode = name
        self._failsafe = False
        self._failsafe_land_at = None
        if name == "OFFBOARD":
            self._enter_hold()  # until the first setpoint is applied: hold where we are
            self._behaviour = _Behaviour.EXTERNAL
        elif name == "AUTO.TAKEOFF":
            self._start_takeoff(math.nan)
        elif name == "AUTO.LAND":
            self._enter_land()
        else:
            self._enter_hold()

    def _start_takeoff(self, alt_m: float) -> None:
        pos, _ = self._pos_yaw()
        alt = float(pos[2]) + self.p.takeoff_alt_m if not math.isfinite(alt_m) else alt_m
        self._enter_takeoff(alt)

    def _takeoff_done(self, t_s: float) -> None:
        self._say(Severity.INFO, "Takeoff complete, holding")
        self._set("AUTO.LOITER")

    def _switch(self, main: int, sub: int, t_s: float) -> CommandReply:
        key = (main, sub if main == Px4Main.AUTO else 0)
        name = _PX4_NAMES.get(key)
        if name is None:
            unavailable = _PX4_UNAVAILABLE.get(key)
            if unavailable is None:
                return self._refuse(MavResult.DENIED, f"Unknown mode {main}.{sub}")
            return self._refuse(
                MavResult.TEMPORARILY_REJECTED, f"Switching to {_PX4_HUMAN[unavailable]} is currently not available"
            )
        if name == "OFFBOARD" and not self._stream_ok(t_s, self.p.offboard_min_rate_hz):
            self._count("offboard_refused_no_stream")
            return self._refuse(MavResult.TEMPORARILY_REJECTED, "Switching to Offboard is currently not available")
        if name == "AUTO.TAKEOFF" and self.armed and not self.vehicle.landed:
            # Already flying: PX4 treats this as "hold here".
            name = "AUTO.LOITER"
        self._set(name)
        return CommandReply(MavResult.ACCEPTED)

    def _do_set_mode(self, p: list[float], t_s: float) -> CommandReply:
        if not all(math.isfinite(x) for x in p[:3]):
            return self._refuse(MavResult.DENIED, "Set mode: non-finite parameter")
        if not int(p[0]) & ModeFlag.CUSTOM_MODE_ENABLED:
            return self._refuse(MavResult.DENIED, "Set mode: custom mode flag not set")
        return self._switch(int(p[1]), int(p[2]), t_s)

    def _set_mode_bits(self, base_mode: int, custom_mode: int, t_s: float) -> CommandReply:
        if not base_mode & ModeFlag.CUSTOM_MODE_ENABLED:
            return self._refuse(MavResult.DENIED, "Set mode: custom mode flag not set")
        return self._switch((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF, t_s)

    def _arm(self, t_s: float, force: bool) -> CommandReply:
        if self.armed:
            return CommandReply(MavResult.ACCEPTED)
        if not force:
            if not self.vehicle.landed:
                return self._refuse(MavResult.TEMPORARILY_REJECTED, "Arming denied: not landed")
            if self._mode == "AUTO.LAND":
                return self._refuse(MavResult.TEMPORARILY_REJECTED, "Arming denied: Land mode is not armable")
            if self._mode == "OFFBOARD" and not self._stream_ok(t_s, self.p.offboard_min_rate_hz):
                return self._refuse(MavResult.TEMPORARILY_REJECTED, "Arming denied: no offboard signal")
        self._do_arm(t_s)
        if self._mode == "AUTO.TAKEOFF":
            self._start_takeoff(math.nan)
        elif self._behaviour is not _Behaviour.EXTERNAL:
            self._enter_hold()
        return CommandReply(MavResult.ACCEPTED)

    def _takeoff_cmd(self, alt_m: float, t_s: float) -> CommandReply:
        if not self.armed:
            return self._refuse(MavResult.TEMPORARILY_REJECTED, "Takeoff denied: disarmed")
        if not self.vehicle.landed:
            return self._refuse(MavResult.TEMPORARILY_REJECTED, "Takeoff denied: already flying")
        pos, _ = self._pos_yaw()
        if math.isfinite(alt_m) and alt_m <= float(pos[2]) + _TAKEOFF_ACCEPT_M:
            return self._refuse(MavResult.DENIED, f"Takeoff denied: altitude {alt_m:.2f} m too low")
        self._set("AUTO.TAKEOFF")
        self._start_takeoff(alt_m)
        return CommandReply(MavResult.ACCEPTED)

    def _land_cmd(self, t_s: float) -> CommandReply:
        self._set("AUTO.LAND")
        return CommandReply(MavResult.ACCEPTED)

    def _accept_setpoint(self, sp: Setpoint, t_s: float) -> bool:
        self._setpoint_times.append(t_s)
        self._last_setpoint_t = t_s
        self._target = self._resolve(sp)
        if self._mode != "OFFBOARD":
            self._count("setpoints_not_offboard")
            return False
        self._behaviour = _Behaviour.EXTERNAL
        return True

    def _tick_rules(self, t_s: float) -> None:
        if self._mode == "OFFBOARD":
            last = self._last_setpoint_t
            if last is None or t_s - last > self.p.com_of_loss_t_s:
                self._count("failsafe_offboard_loss")
                self._set("AUTO.LOITER")
                if self.armed:
                    self._failsafe = True
                    self._failsafe_land_at = t_s + self.p.hold_before_land_s
                    self._say(Severity.CRITICAL, "Failsafe: offboard control lost, holding")
                else:
                    self._say(Severity.WARNING, "Offboard control lost")
        elif self._failsafe_land_at is not None and t_s >= self._failsafe_land_at:
            self._set("AUTO.LAND")
            self._failsafe = True
            self._say(Severity.CRITICAL, "Failsafe: landing")

    def _on_disarmed(self) -> None:
        self._failsafe = False
        self._failsafe_land_at = None
        if self._behaviour is not _Behaviour.EXTERNAL:
            self._enter_hold()


# --- ArduPilot Copter ---------------------------------------------------------------


class CopterMode(enum.IntEnum):
    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    CIRCLE = 7
    LAND = 9
    DRIFT = 11
    SPORT = 13
    FLIP = 14
    AUTOTUNE = 15
    POSHOLD = 16
    BRAKE = 17
    THROW = 18
    SMART_RTL = 21


_COPTER_SUPPORTED = {
    CopterMode.STABILIZE,
    CopterMode.ALT_HOLD,
    CopterMode.GUIDED,
    CopterMode.LOITER,
    CopterMode.LAND,
    CopterMode.POSHOLD,
    CopterMode.BRAKE,
}
_COPTER_ARMABLE = {CopterMode.STABILIZE, CopterMode.ALT_HOLD, CopterMode.GUIDED, CopterMode.LOITER, CopterMode.POSHOLD}


class ArduPilotAutopilot(Autopilot):
    """ArduPilot Copter: GUIDED needs NAV_TAKEOFF before velocity control; GUID_TIMEOUT stops it.

    Simplifications: STABILIZE, ALT_HOLD, LOITER, POSHOLD and BRAKE behave as a
    position hold (there is no RC; sticks centred); NAV_TAKEOFF param7 is the height above
    the local origin, m. Velocity / position setpoints during the guided takeoff climb
    are ignored (counted) so a ground station streaming zero velocity does not abort it.
    """

    flavour = "ardupilot"
    autopilot_type = MAV_AUTOPILOT_ARDUPILOTMEGA

    def __init__(self, vehicle: VehicleLike, params: ArduPilotParams) -> None:
        super().__init__(
            vehicle,
            _Limits(
                params.max_vel_xy_mps,
                params.max_vel_up_mps,
                params.max_vel_down_mps,
                params.max_yaw_rate_radps,
                params.pos_xy_p_per_s,
                params.pos_z_p_per_s,
                params.yaw_p_per_s,
            ),
        )
        self.p = params
        # Boots in STABILIZE; a plant started in the air (hovering) is in LOITER.
        self._mode = CopterMode.LOITER if vehicle.armed else CopterMode.STABILIZE
        self._guided_timed_out = False
        self._enter_hold()

    @property
    def mode(self) -> str:
        return self._mode.name

    @property
    def custom_mode(self) -> int:
        return int(self._mode)

    @property
    def base_mode(self) -> int:
        f = ModeFlag.CUSTOM_MODE_ENABLED | ModeFlag.STABILIZE_ENABLED | ModeFlag.MANUAL_INPUT_ENABLED
        if self._mode in (CopterMode.GUIDED, CopterMode.LAND):
            f |= ModeFlag.GUIDED_ENABLED | ModeFlag.AUTO_ENABLED
        if self.armed:
            f |= ModeFlag.SAFETY_ARMED
        return int(f)

    def _refusal_result(self) -> MavResult:
        return MavResult.FAILED

    def _takeoff_speed_mps(self) -> float:
        return self.p.takeoff_speed_mps

    def _land_speed_mps(self) -> float:
        return self.p.land_speed_mps

    def _disarm_after_touchdown_s(self) -> float:
        return self.p.land_disarm_s if self._mode == CopterMode.LAND else self.p.disarm_delay_s or math.inf

    def _disarm_preflight_s(self) -> float:
        return self.p.disarm_delay_s

    def _set(self, mode: CopterMode) -> None:
        if mode != self._mode:
            self._say(Severity.INFO, f"Mode {mode.name}")
        self._mode = mode
        self._guided_timed_out = False
        self._target = None
        if mode == CopterMode.LAND:
            self._enter_land()
        else:
            self._enter_hold()

    def _switch(self, mode_number: int) -> CommandReply:
        try:
            mode = CopterMode(mode_number)
        except ValueError:
            return self._refuse(MavResult.FAILED, f"Flight mode change failed: unknown mode {mode_number}")
        if mode not in _COPTER_SUPPORTED:
            return self._refuse(MavResult.FAILED, f"Flight mode change failed: {mode.name} not available")
        self._set(mode)
        return CommandReply(MavResult.ACCEPTED)

    def _do_set_mode(self, p: list[float], t_s: float) -> CommandReply:
        if not all(math.isfinite(x) for x in p[:2]):
            return self._refuse(MavResult.FAILED, "Flight mode change failed: non-finite parameter")
        if not int(p[0]) & ModeFlag.CUSTOM_MODE_ENABLED:
            return self._refuse(MavResult.FAILED, "Flight mode change failed: custom mode flag not set")
        return self._switch(int(p[1]))

    def _set_mode_bits(self, base_mode: int, custom_mode: int, t_s: float) -> CommandReply:
        if not base_mode & ModeFlag.CUSTOM_MODE_ENABLED:
            return self._refuse(MavResult.FAILED, "Flight mode change failed: custom mode flag not set")
        return self._switch(custom_mode)

    def _arm(self, t_s: float, force: bool) -> CommandReply:
        if self.armed:
            return CommandReply(MavResult.ACCEPTED)
        if not force:
            if not self.vehicle.landed:
                return self._refuse(MavResult.FAILED, "Arm: vehicle is not on the ground")
            if self._mode not in _COPTER_ARMABLE:
                return self._refuse(MavResult.FAILED, "Arm: Mode not armable")
        self._do_arm(t_s)
        self._enter_hold()
        self._behaviour = _Behaviour.IDLE if self._mode == CopterMode.GUIDED else _Behaviour.HOLD
        return CommandReply(MavResult.ACCEPTED)

    def _takeoff_cmd(self, alt_m: float, t_s: float) -> CommandReply:
        if self._mode != CopterMode.GUIDED:
            return self._refuse(MavResult.FAILED, f"Takeoff: not in GUIDED (mode {self._mode.name})")
        if not self.armed:
            return self._refuse(MavResult.FAILED, "Takeoff: motors not armed")
        if not self.vehicle.landed or self._behaviour is _Behaviour.TAKEOFF:
            return self._refuse(MavResult.FAILED, "Takeoff: already flying")
        pos, _ = self._pos_yaw()
        if not math.isfinite(alt_m) or alt_m <= float(pos[2]) + _TAKEOFF_ACCEPT_M or alt_m > 100.0:
            return self._refuse(MavResult.FAILED, f"Takeoff: altitude {alt_m} m out of range (0.1, 100]")
        self._target = None
        self._guided_timed_out = False
        self._enter_takeoff(alt_m)
        self._say(Severity.INFO, f"Takeoff to {alt_m:.2f} m")
        return CommandReply(MavResult.ACCEPTED)

    def _takeoff_done(self, t_s: float) -> None:
        self._say(Severity.INFO, "Takeoff complete")
        self._enter_hold()
        self._behaviour = _Behaviour.EXTERNAL  # guided: hold until velocity/position commands arrive
        self._target = None
        self._last_setpoint_t = None

    def _land_cmd(self, t_s: float) -> CommandReply:
        self._set(CopterMode.LAND)
        return CommandReply(MavResult.ACCEPTED)

    def _accept_setpoint(self, sp: Setpoint, t_s: float) -> bool:
        if self._mode != CopterMode.GUIDED:
            self._count("setpoints_ignored_mode")
            return False
        if not self.armed:
            self._count("setpoints_ignored_disarmed")
            return False
        if self._behaviour is _Behaviour.TAKEOFF:
            self._count("setpoints_ignored_takeoff")
            return False
        if self.vehicle.landed:
            self._count("setpoints_ignored_landed")
            return False
        self._target = self._resolve(sp)
        self._last_setpoint_t = t_s
        self._setpoint_times.append(t_s)
        self._behaviour = _Behaviour.EXTERNAL
        if self._guided_timed_out:
            self._guided_timed_out = False
        return True

    def _tick_rules(self, t_s: float) -> None:
        if self._mode != CopterMode.GUIDED or self._behaviour is not _Behaviour.EXTERNAL:
            return
        tgt, last = self._target, self._last_setpoint_t
        if tgt is None or last is None or tgt.pos_enu_m is not None:
            return  # position targets are held indefinitely, as in ArduPilot
        if t_s - last > self.p.guid_timeout_s:
            self._count("guided_timeouts")
            self._guided_timed_out = True
            self._target = None
            self._enter_hold()
            self._behaviour = _Behaviour.EXTERNAL
            self._say(Severity.WARNING, "GUIDED: velocity command timeout, stopping")

    def _on_disarmed(self) -> None:
        self._target = None
        self._last_setpoint_t = None
        self._enter_hold()
        if self._mode == CopterMode.GUIDED:
            self._behaviour = _Behaviour.IDLE


def make_autopilot(flavour: str, vehicle: VehicleLike, px4: Px4Params, ardupilot: ArduPilotParams) -> Autopilot:
    if flavour == "px4":
        return Px4Autopilot(vehicle, px4)
    if flavour == "ardupilot":
        return ArduPilotAutopilot(vehicle, ardupilot)
    raise ValueError(f"autopilot flavour {flavour!r} must be px4 or ardupilot")
