"""The flight's state machine: pre-flight checks, the PX4 / ArduPilot sequences, takeoff, approach,
tracking, landing and the failsafes. Pure: no I/O, no clock reads, no pymavlink.

The flight loop (``gcs/runtime/flight.py``) feeds it two kinds of input, both stamped with the flight
clock ``t_s`` (seconds; sim time in lockstep, monotonic time otherwise):

* events parsed from the vehicle's MAVLink traffic (:class:`VehicleHeartbeat`,
  :class:`CommandAck`, :class:`LandedState`, :class:`StatusText`) via :meth:`Sequencer.on_event`;
* one :meth:`Sequencer.tick` per control tick with the fused pose (ENU, m, rad) or ``None``.

Each call returns *actions* (:class:`SendCommand`, :class:`Say`) for the loop to carry out. The loop
also reads, every tick, :attr:`Sequencer.output` (what kind of setpoint to send: none, zero
velocity, or the control laws) and :attr:`Sequencer.reference` (where the laws should take the
vehicle). Every command waits for its COMMAND_ACK with a deadline in flight-clock time and is
retried; a refusal ends the flight with one sentence (:attr:`Sequencer.outcome`).

Sequences (../shared/INTERFACES.md):

* PX4: stream zero-velocity setpoints, ``DO_SET_MODE`` OFFBOARD (custom main mode 6), arm; the
  ground station then flies the takeoff itself by ramping its height reference.
* ArduPilot: ``DO_SET_MODE`` GUIDED (4), arm, ``NAV_TAKEOFF`` to the takeoff height, wait until
  the height is reached (mocap), then velocity control.
* Both land with ``NAV_LAND`` and wait for the vehicle to be on the ground and disarmed.

A mode change nobody here asked for (a pilot taking over in QGroundControl, or the autopilot's own
failsafe) stops all commanding at once and ends the flight with a sentence saying so.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

# --- MAVLink numbers used here (the link's tests check them against pymavlink) -------------------

MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
MAV_RESULT_IN_PROGRESS = 5
MAV_RESULT_CANCELLED = 6
MAV_RESULT_NAMES: dict[int, str] = {
    0: "MAV_RESULT_ACCEPTED",
    1: "MAV_RESULT_TEMPORARILY_REJECTED",
    2: "MAV_RESULT_DENIED",
    3: "MAV_RESULT_UNSUPPORTED",
    4: "MAV_RESULT_FAILED",
    5: "MAV_RESULT_IN_PROGRESS",
    6: "MAV_RESULT_CANCELLED",  # newer MAVLink; not in every pymavlink
    7: "MAV_RESULT_COMMAND_LONG_ONLY",
    8: "MAV_RESULT_COMMAND_INT_ONLY",
}

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1

MAV_LANDED_STATE_UNDEFINED = 0
MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2

# PX4 custom_mode: main mode in bits 16-23, sub mode in bits 24-31 (docs/PROTOCOL.md).
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_OFFBOARD = 6
PX4_SUB_AUTO_LOITER = 3
PX4_SUB_AUTO_LAND = 6
_PX4_MAIN_NAMES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
                   7: "STABILIZED", 8: "RATTITUDE"}
_PX4_AUTO_SUB_NAMES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
                       8: "FOLLOW_TARGET", 9: "PRECLAND"}

# ArduPilot Copter custom_mode numbers.
APM_STABILIZE = 0
APM_GUIDED = 4
APM_LOITER = 5
APM_LAND = 9
_APM_NAMES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
              7: "CIRCLE", 9: "LAND", 16: "POSHOLD", 17: "BRAKE", 20: "GUIDED_NOGPS"}

# PX4 refuses OFFBOARD without a live setpoint stream (> 2 Hz); stream this long first.
PX4_STREAM_BEFORE_OFFBOARD_S = 0.5
# Height tolerance for "takeoff height reached" (m).
TAKEOFF_TOLERANCE_M = 0.10
# Once on the ground, how long to wait for the autopilot's auto-disarm before disarming ourselves (s).
AUTO_DISARM_WAIT_S = 4.0


class Flavour(enum.StrEnum):
    PX4 = "px4"
    ARDUPILOT = "ardupilot"


class Phase(enum.StrEnum):
    PREFLIGHT = "preflight"
    ARMING = "arming"
    TAKEOFF = "takeoff"
    APPROACH = "approach"
    TRACK = "track"
    LAND = "land"
    LANDED = "landed"
    DONE = "done"
    HOLD = "hold"
    FAILSAFE_LAND = "failsafe_land"


AIRBORNE_PHASES = frozenset({Phase.TAKEOFF, Phase.APPROACH, Phase.TRACK, Phase.HOLD})


class Output(enum.StrEnum):
    """What kind of velocity setpoint the loop sends this tick."""

    NONE = "none"  # none: the autopilot flies on its own (ArduPilot NAV_TAKEOFF, landing, after a takeover)
    ZERO = "zero"  # zero velocity and yaw rate (PX4's pre-OFFBOARD stream, the mocap-loss hold)
    CONTROL = "control"  # the four channel laws on :attr:`Sequencer.reference`


class Outcome(enum.StrEnum):
    COMPLETED = "completed"  # tracked for the whole duration and landed
    ABORTED = "aborted"  # refused command, no heartbeat, no mocap, takeover...
    FAILSAFE = "failsafe"  # mocap lost, landed by the failsafe
    INTERRUPTED = "interrupted"  # Ctrl-C: landed under control
    HELD = "held"  # second Ctrl-C: left the vehicle holding position


# --- inputs ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class VehicleHeartbeat:
    """HEARTBEAT of the vehicle's autopilot component."""

    autopilot: int
    mav_type: int
    base_mode: int
    custom_mode: int
    system_status: int

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)


@dataclass(frozen=True, slots=True)
class CommandAck:
    command: int
    result: int


@dataclass(frozen=True, slots=True)
class LandedState:
    """EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE)."""

    landed_state: int


@dataclass(frozen=True, slots=True)
class StatusText:
    severity: int
    text: str


VehicleEvent = VehicleHeartbeat | CommandAck | LandedState | StatusText


@dataclass(frozen=True, slots=True)
class PoseView:
    """The fused pose as the sequencer needs it: position ENU (m), yaw about +z from east (rad, unwrapped)."""

    pos_enu_m: tuple[float, float, float]
    yaw_rad: float


# --- outputs --------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SendCommand:
    """A COMMAND_LONG for the loop to send to the vehicle (params 1..7; ``confirmation`` counts retries)."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    label: str
    confirmation: int = 0


@dataclass(frozen=True, slots=True)
class Say:
    """A sentence for the operator and the recording's event log."""

    text: str
    level: str = "info"  # info | warn | error
    kind: str = "phase"


Action = SendCommand | Say


@dataclass(frozen=True, slots=True)
class HoldRef:
    """Stay at ``pos_enu_m`` (m) with heading ``yaw_rad`` (ENU, rad)."""

    pos_enu_m: tuple[float, float, float]
    yaw_rad: float

    def at(self, t_s: float) -> tuple[tuple[float, float, float], float]:
        return self.pos_enu_m, self.yaw_rad


@dataclass(frozen=True, slots=True)
class RampRef:
    """A smooth move from one pose to another over ``[t0_s, t0_s + duration_s]``.

    The profile is the quintic ``10 s^3 - 15 s^4 + 6 s^5`` (zero velocity and acceleration at both
    ends), so switching from a hold to a ramp to the trajectory does not kick the laws.
    Positions ENU (m), yaw rad (unwrapped: the ramp follows the shorter way round).
    """

    t0_s: float
    duration_s: float
    from_pos_enu_m: tuple[float, float, float]
    to_pos_enu_m: tuple[float, float, float]
    from_yaw_rad: float
    to_yaw_rad: float

    def at(self, t_s: float) -> tuple[tuple[float, float, float], float]:
        s = 1.0 if self.duration_s <= 0.0 else min(max((t_s - self.t0_s) / self.duration_s, 0.0), 1.0)
        b = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
        p0, p1 = self.from_pos_enu_m, self.to_pos_enu_m
        pos = (p0[0] + b * (p1[0] - p0[0]), p0[1] + b * (p1[1] - p0[1]), p0[2] + b * (p1[2] - p0[2]))
        return pos, self.from_yaw_rad + b * (self.to_yaw_rad - self.from_yaw_rad)

    def derivatives_at(self, t_s: float) -> tuple[tuple[float, float, float], float, tuple[float, float, float],
                                                  float]:
        """``(vel_enu_mps, yaw_rate_radps, acc_enu_mps2, yaw_acc_radps2)`` of the profile at ``t_s``:
        b'(s) = 30 s^2 (1 - s)^2 / T and b''(s) = 60 s (1 - s) (1 - 2 s) / T^2; zero outside the ramp."""
        if self.duration_s <= 0.0 or not self.t0_s < t_s < self.end_s:
            zero = (0.0, 0.0, 0.0)
            return zero, 0.0, zero, 0.0
        d = self.duration_s
        s = (t_s - self.t0_s) / d
        b1 = 30.0 * s * s * (1.0 - s) * (1.0 - s) / d
        b2 = 60.0 * s * (1.0 - s) * (1.0 - 2.0 * s) / (d * d)
        p0, p1 = self.from_pos_enu_m, self.to_pos_enu_m
        dp = (p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2])
        dyaw = self.to_yaw_rad - self.from_yaw_rad
        return ((b1 * dp[0], b1 * dp[1], b1 * dp[2]), b1 * dyaw, (b2 * dp[0], b2 * dp[1], b2 * dp[2]), b2 * dyaw)

    @property
    def end_s(self) -> float:
        return self.t0_s + self.duration_s


@dataclass(frozen=True, slots=True)
class TrackRef:
    """Follow the trajectory: the reference is ``trajectory.sample(t_s - t0_s)``."""

    t0_s: float


Reference = HoldRef | RampRef | TrackRef

# Peak speed of the quintic profile is 1.875 * distance / duration.
_QUINTIC_PEAK = 1.875


def ramp_duration_s(distance: float, peak_speed: float, minimum_s: float = 0.5) -> float:
    """The duration of a quintic ramp over ``distance`` whose peak speed is ``peak_speed``."""
    if peak_speed <= 0.0:
        return minimum_s
    return max(minimum_s, _QUINTIC_PEAK * abs(distance) / peak_speed)


def unwrap_near(target_rad: float, near_rad: float) -> float:
    """``target_rad`` shifted by a multiple of 2 pi to lie within pi of ``near_rad``."""
    return near_rad + math.remainder(target_rad - near_rad, 2.0 * math.pi)


def mode_name(flavour: Flavour | None, custom_mode: int) -> str:
    """A readable name for a HEARTBEAT custom_mode (e.g. ``OFFBOARD``, ``AUTO.LOITER``, ``GUIDED``)."""
    if flavour is Flavour.PX4:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        name = _PX4_MAIN_NAMES.get(main, f"main {main}")
        if main == PX4_MAIN_AUTO:
            name += "." + _PX4_AUTO_SUB_NAMES.get(sub, f"sub {sub}")
        return name
    if flavour is Flavour.ARDUPILOT:
        return _APM_NAMES.get(custom_mode, f"mode {custom_mode}")
    return f"custom mode {custom_mode}"


def px4_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class SequencerConfig:
    """Everything the state machine needs, in SI units. Positions ENU (m), yaw ENU (rad)."""

    start_pos_enu_m: tuple[float, float, float]
    start_yaw_rad: float
    track_duration_s: float
    takeoff_height_m: float = 1.0
    takeoff_speed_mps: float = 0.5
    approach_speed_mps: float = 0.5
    approach_yaw_rate_radps: float = 0.5
    settle_s: float = 1.0
    land_timeout_s: float = 20.0
    command_timeout_s: float = 1.0
    command_retries: int = 3
    heartbeat_timeout_s: float = 5.0
    mocap_timeout_s: float = 5.0
    hold_after_s: float = 0.1
    land_after_s: float = 1.0
    link_description: str = "the MAVLink connection"
    expected_flavour: Flavour | None = None


@dataclass
class _Pending:
    command: int
    params: tuple[float, float, float, float, float, float, float]
    label: str
    purpose: str
    attempts: int
    deadline_s: float


@dataclass
class _Wait:
    """Waiting for the vehicle to show a state (mode, armed) after an accepted command."""

    what: str
    deadline_s: float


class Sequencer:
    """The flight's state machine; see the module docstring. Build one per flight.

    ``t0_s`` is the flight-clock time the flight starts (pre-flight deadlines count from it).
    """

    def __init__(self, cfg: SequencerConfig, t0_s: float) -> None:
        self.cfg = cfg
        self.t0_s = t0_s
        self.phase = Phase.PREFLIGHT
        self.phase_since_s = t0_s
        self.output = Output.NONE
        self.reference: Reference | None = None
        self.outcome: Outcome | None = None
        self.message = ""
        self.flavour: Flavour | None = None
        self.heartbeat: VehicleHeartbeat | None = None
        self.landed_state = MAV_LANDED_STATE_UNDEFINED
        self.track_end_s: float | None = None
        self.counters: dict[str, int] = {}
        self._pending: _Pending | None = None
        self._wait: _Wait | None = None
        self._step = ""
        self._step_since_s = t0_s
        self._expected_mode: int | None = None
        self._last_hb_s: float | None = None
        self._last_pose: PoseView | None = None
        self._resume_phase: Phase | None = None
        self._resume_ref: Reference | None = None
        self._on_ground_since_s: float | None = None
        self._last_status: tuple[float, str] | None = None
        self._ended_by: Outcome | None = None
        self._end_message = ""
        self._actions: list[Action] = []

    # --- public inputs -------------------------------------------------------------------------

    @property
    def finished(self) -> bool:
        return self.phase is Phase.DONE

    @property
    def commanding(self) -> bool:
        """False once the ground station must not send anything but heartbeats (takeover, done)."""
        return self.phase is not Phase.DONE

    def on_event(self, t_s: float, event: VehicleEvent) -> list[Action]:
        """Absorb one parsed MAVLink event from the vehicle."""
        if isinstance(event, VehicleHeartbeat):
            self._on_heartbeat(t_s, event)
        elif isinstance(event, CommandAck):
            self._on_ack(t_s, event)
        elif isinstance(event, LandedState):
            self.landed_state = event.landed_state
        elif isinstance(event, StatusText):
            self._last_status = (t_s, event.text)
        return self._flush()

    def tick(self, t_s: float, pose: PoseView | None, pose_age_s: float,
             mocap_ready: bool = True, mocap_detail: str = "") -> list[Action]:
        """One control tick. ``pose`` is the fused pose (or None); ``pose_age_s`` its age (s, inf if
        none); ``mocap_ready`` whether every source is healthy (checked before takeoff)."""
        if pose is not None:
            self._last_pose = pose
        if self.phase is Phase.DONE:
            return self._flush()
        self._check_heartbeat_lost(t_s)
        self._check_pending(t_s)
        if not self.finished:  # the checks above may have ended the flight
            self._run_phase(t_s, pose, pose_age_s, mocap_ready, mocap_detail)
        return self._flush()

    def request_land(self, t_s: float, reason: str = "Ctrl-C") -> list[Action]:
        """The operator asked to stop (first Ctrl-C): land under control, then end the flight."""
        if self.phase is Phase.DONE:
            return self._flush()
        if self.phase in (Phase.LAND, Phase.FAILSAFE_LAND, Phase.LANDED):
            self._say(f"{reason}: already landing", kind="operator")
            if self._ended_by is None:
                self._ended_by, self._end_message = Outcome.INTERRUPTED, f"{reason}: landed before the trajectory ended"
            return self._flush()
        armed = self.heartbeat is not None and self.heartbeat.armed
        if self.phase is Phase.PREFLIGHT or not armed:
            arm_sent = self.phase is Phase.ARMING and self._step == "arm"
            self._finish(t_s, Outcome.INTERRUPTED, f"{reason}: stopped before takeoff")
            if arm_sent:
                # The arm command may be taking effect as we stop: do not leave it armed on the ground.
                self._actions.append(SendCommand(MAV_CMD_COMPONENT_ARM_DISARM, _p(0.0), "disarm"))
            return self._flush()
        self._say(f"{reason}: landing under control (press Ctrl-C again to hold position and exit)",
                  level="warn", kind="operator")
        self._ended_by, self._end_message = Outcome.INTERRUPTED, f"{reason}: landed before the trajectory ended"
        self._begin_land(t_s, Phase.LAND)
        return self._flush()

    def request_hold_exit(self, t_s: float) -> list[Action]:
        """Second Ctrl-C: ask the autopilot to hold position in its own mode and end now."""
        if self.phase is Phase.DONE:
            return self._flush()
        armed = self.heartbeat is not None and self.heartbeat.armed
        if armed and self.flavour is not None:
            if self.flavour is Flavour.PX4:
                params = _p(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
                name = "AUTO.LOITER"
            else:
                params = _p(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, APM_LOITER)
                name = "LOITER"
            self._actions.append(SendCommand(MAV_CMD_DO_SET_MODE, params, f"switch to {name}"))
            msg = (f"second Ctrl-C: asked the vehicle to hold position in {name} and exited; "
                   "the autopilot flies it now")
        else:
            msg = "second Ctrl-C: exited"
        self._finish(t_s, Outcome.HELD, msg)
        return self._flush()

    def abort(self, t_s: float, message: str) -> list[Action]:
        """End the flight from outside (e.g. the lockstep clock stopped). Commands nothing more."""
        if self.phase is not Phase.DONE:
            self._finish(t_s, Outcome.ABORTED, message)
        return self._flush()

    # --- events --------------------------------------------------------------------------------

    def _on_heartbeat(self, t_s: float, hb: VehicleHeartbeat) -> None:
        prev = self.heartbeat
        self.heartbeat, self._last_hb_s = hb, t_s
        if self.flavour is None:
            self.flavour = (Flavour.ARDUPILOT if hb.autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA
                            else Flavour.PX4 if hb.autopilot == MAV_AUTOPILOT_PX4 else None)
        if self.phase is Phase.DONE:
            return
        if prev is not None and prev.custom_mode != hb.custom_mode:
            self._say(f"vehicle mode {mode_name(self.flavour, prev.custom_mode)} -> "
                      f"{mode_name(self.flavour, hb.custom_mode)}", kind="vehicle")
        if prev is not None and prev.armed != hb.armed:
            self._say("vehicle armed" if hb.armed else "vehicle disarmed", kind="vehicle")
        # A mode we did not ask for: someone else flies the vehicle now.
        if self._expected_mode is not None and not self._same_mode(hb.custom_mode, self._expected_mode):
            expected = mode_name(self.flavour, self._expected_mode)
            now = mode_name(self.flavour, hb.custom_mode)
            self._finish(t_s, Outcome.ABORTED,
                         f"the vehicle left {expected} for {now} without being asked (a pilot or the "
                         "autopilot's failsafe took over); the ground station stopped commanding")
            return
        if self.phase in AIRBORNE_PHASES and prev is not None and prev.armed and not hb.armed:
            self._finish(t_s, Outcome.ABORTED,
                         f"the vehicle disarmed during {self.phase.value} without being asked; "
                         "the ground station stopped commanding")

    def _on_ack(self, t_s: float, ack: CommandAck) -> None:
        p = self._pending
        if p is None or ack.command != p.command:
            self._count("ack_unexpected")
            return
        name = MAV_RESULT_NAMES.get(ack.result, f"MAV_RESULT {ack.result}")
        if ack.result == MAV_RESULT_ACCEPTED:
            self._pending = None
            self._accepted(t_s, p.purpose)
        elif ack.result == MAV_RESULT_IN_PROGRESS:
            p.deadline_s = t_s + self.cfg.command_timeout_s
        elif ack.result == MAV_RESULT_TEMPORARILY_REJECTED and p.attempts <= self.cfg.command_retries:
            # Try again at the deadline (e.g. PX4 not yet ready for OFFBOARD).
            self._count("ack_temporarily_rejected")
        else:
            self._pending = None
            self._refused(t_s, p, name)

    def _refused(self, t_s: float, p: _Pending, result_name: str) -> None:
        detail = ""
        if self._last_status is not None and t_s - self._last_status[0] <= 3.0:
            detail = f" (vehicle says: {self._last_status[1]})"
        msg = f"the vehicle refused to {p.label}: {result_name}{detail}"
        if p.purpose in ("land", "disarm"):
            # Nothing safer to do from here: leave the vehicle to its autopilot.
            msg += "; the ground station stopped commanding"
        self._finish(t_s, Outcome.ABORTED, msg)

    # --- commands --------------------------------------------------------------------------------

    def _command(self, t_s: float, command: int, params: tuple[float, float, float, float, float, float, float],
                 label: str, purpose: str) -> None:
        self._pending = _Pending(command, params, label, purpose, 1, t_s + self.cfg.command_timeout_s)
        self._actions.append(SendCommand(command, params, label))
        self._count("commands_sent")

    def _check_pending(self, t_s: float) -> None:
        p = self._pending
        if p is None or t_s < p.deadline_s:
            return
        if p.attempts <= self.cfg.command_retries:
            p.attempts += 1
            p.deadline_s = t_s + self.cfg.command_timeout_s
            self._actions.append(SendCommand(p.command, p.params, p.label, confirmation=p.attempts - 1))
            self._count("command_retries")
            return
        self._pending = None
        self._finish(t_s, Outcome.ABORTED,
                     f"the vehicle did not acknowledge the command to {p.label} within "
                     f"{self.cfg.command_timeout_s:g} s ({p.attempts} attempts)")

    def _accepted(self, t_s: float, purpose: str) -> None:
        timeout = self.cfg.command_timeout_s * (self.cfg.command_retries + 1)
        if purpose == "mode":
            self._wait = _Wait("mode", t_s + timeout)
        elif purpose == "arm":
            self._wait = _Wait("armed", t_s + timeout)
        elif purpose == "takeoff":
            self._wait = None
        elif purpose in ("land", "disarm"):
            self._wait = None

    # --- phases ------------------------------------------------------------------------------------

    def _set_phase(self, t_s: float, phase: Phase, note: str = "") -> None:
        if phase is self.phase:
            return
        old = self.phase
        self.phase, self.phase_since_s = phase, t_s
        self._say(f"{old.value} -> {phase.value}" + (f": {note}" if note else ""))

    def _set_step(self, t_s: float, step: str) -> None:
        self._step, self._step_since_s = step, t_s

    def _run_phase(self, t_s: float, pose: PoseView | None, pose_age_s: float, mocap_ready: bool,
                   mocap_detail: str) -> None:
        ph = self.phase
        if ph is Phase.PREFLIGHT:
            self._preflight(t_s, pose, mocap_ready, mocap_detail)
        elif ph is Phase.ARMING:
            self._arming(t_s, pose, pose_age_s)
        elif ph in (Phase.TAKEOFF, Phase.APPROACH, Phase.TRACK):
            if self._mocap_failsafe(t_s, pose_age_s):
                return
            if ph is Phase.TAKEOFF:
                self._takeoff(t_s, pose)
            elif ph is Phase.APPROACH:
                self._approach(t_s)
            else:
                self._track(t_s)
        elif ph is Phase.HOLD:
            self._hold(t_s, pose, pose_age_s)
        elif ph in (Phase.LAND, Phase.FAILSAFE_LAND):
            self._landing(t_s, pose)
        elif ph is Phase.LANDED:
            self._finish(t_s, self._ended_by or Outcome.COMPLETED, self._end_message or "flight completed")

    def _preflight(self, t_s: float, pose: PoseView | None, mocap_ready: bool, mocap_detail: str) -> None:
        waited = t_s - self.t0_s
        hb = self.heartbeat
        if hb is None:
            if waited > self.cfg.heartbeat_timeout_s:
                self._finish(t_s, Outcome.ABORTED,
                             f"no heartbeat from a vehicle within {self.cfg.heartbeat_timeout_s:g} s on "
                             f"{self.cfg.link_description}")
            return
        if self.flavour is None:
            self._finish(t_s, Outcome.ABORTED,
                         f"the vehicle's autopilot (MAV_AUTOPILOT {hb.autopilot}) is neither PX4 nor ArduPilot")
            return
        if self.cfg.expected_flavour is not None and self.flavour is not self.cfg.expected_flavour:
            self._finish(t_s, Outcome.ABORTED,
                         f"the vehicle runs {self.flavour.value}, but {self.cfg.expected_flavour.value} "
                         "was asked for")
            return
        if hb.armed:
            self._finish(t_s, Outcome.ABORTED,
                         "the vehicle is already armed; land and disarm it before starting a flight")
            return
        if not mocap_ready or pose is None:
            if waited > self.cfg.mocap_timeout_s:
                self._finish(t_s, Outcome.ABORTED,
                             f"no healthy mocap within {self.cfg.mocap_timeout_s:g} s: {mocap_detail or 'no pose'}")
            return
        self._say(f"pre-flight checks passed: {self.flavour.value} vehicle in "
                  f"{mode_name(self.flavour, hb.custom_mode)}, mocap healthy", kind="preflight")
        self._set_phase(t_s, Phase.ARMING)
        self.reference = HoldRef(pose.pos_enu_m, pose.yaw_rad)
        if self.flavour is Flavour.PX4:
            self.output = Output.ZERO
            self._set_step(t_s, "stream")
        else:
            self.output = Output.NONE
            self._set_step(t_s, "mode")
            self._command(t_s, MAV_CMD_DO_SET_MODE, _p(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, APM_GUIDED),
                          "switch to GUIDED", "mode")

    def _same_mode(self, a: int, b: int) -> bool:
        if self.flavour is Flavour.PX4:  # only the main and sub mode bytes carry meaning
            return (a >> 16) & 0xFFFF == (b >> 16) & 0xFFFF
        return a == b

    def _target_mode(self) -> int:
        return px4_mode(PX4_MAIN_OFFBOARD) if self.flavour is Flavour.PX4 else APM_GUIDED

    def _arming(self, t_s: float, pose: PoseView | None, pose_age_s: float) -> None:
        if pose_age_s > self.cfg.land_after_s:
            self._finish(t_s, Outcome.ABORTED,
                         f"mocap lost for {pose_age_s:.1f} s before takeoff; the flight did not start")
            if self.heartbeat is not None and self.heartbeat.armed:
                self._actions.append(SendCommand(MAV_CMD_COMPONENT_ARM_DISARM, _p(0.0), "disarm"))
            return
        if self._pending is not None:
            return
        hb = self.heartbeat
        assert hb is not None
        if self._step == "stream":
            if t_s - self._step_since_s >= PX4_STREAM_BEFORE_OFFBOARD_S:
                self._set_step(t_s, "mode")
                self._command(t_s, MAV_CMD_DO_SET_MODE,
                              _p(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_OFFBOARD, 0.0),
                              "switch to OFFBOARD", "mode")
            return
        if self._step == "mode":
            if self._same_mode(hb.custom_mode, self._target_mode()):
                self._expected_mode = hb.custom_mode
                self._set_step(t_s, "arm")
                self._command(t_s, MAV_CMD_COMPONENT_ARM_DISARM, _p(1.0), "arm", "arm")
            elif self._wait is not None and t_s > self._wait.deadline_s:
                self._finish(t_s, Outcome.ABORTED,
                             f"the vehicle accepted the switch to {mode_name(self.flavour, self._target_mode())} "
                             f"but still reports {mode_name(self.flavour, hb.custom_mode)}")
            return
        if self._step == "arm":
            if hb.armed:
                self._wait = None
                self._start_takeoff(t_s, pose)
            elif self._wait is not None and t_s > self._wait.deadline_s:
                self._finish(t_s, Outcome.ABORTED, "the vehicle accepted the arm command but did not arm")

    def _start_takeoff(self, t_s: float, pose: PoseView | None) -> None:
        p = pose or self._last_pose
        assert p is not None
        x, y, z = p.pos_enu_m
        h = self.cfg.takeoff_height_m
        self._set_phase(t_s, Phase.TAKEOFF, f"to {h:.2f} m")
        if self.flavour is Flavour.PX4:
            # The ground station flies the takeoff: a smooth ramp of the height reference.
            self.output = Output.CONTROL
            dur = ramp_duration_s(h - z, self.cfg.takeoff_speed_mps)
            self.reference = RampRef(t_s, dur, (x, y, z), (x, y, h), p.yaw_rad, p.yaw_rad)
            self._set_step(t_s, "climb")
        else:
            self.output = Output.NONE
            self.reference = HoldRef((x, y, h), p.yaw_rad)
            self._set_step(t_s, "takeoff_cmd")
            self._command(t_s, MAV_CMD_NAV_TAKEOFF, _p(0, 0, 0, 0, 0, 0, h), f"take off to {h:.2f} m", "takeoff")

    def _takeoff_deadline_s(self) -> float:
        climb = ramp_duration_s(self.cfg.takeoff_height_m, self.cfg.takeoff_speed_mps)
        return 2.0 * climb + self.cfg.settle_s + 10.0

    def _takeoff(self, t_s: float, pose: PoseView | None) -> None:
        if self._pending is not None:
            return
        h = self.cfg.takeoff_height_m
        z = pose.pos_enu_m[2] if pose is not None else -math.inf
        reached = z >= h - TAKEOFF_TOLERANCE_M
        ramp_done = not isinstance(self.reference, RampRef) or t_s >= self.reference.end_s
        if self._step in ("climb", "takeoff_cmd"):
            if reached and ramp_done:
                self._set_step(t_s, "settle")
                if self.flavour is Flavour.ARDUPILOT:
                    # NAV_TAKEOFF is done: the laws take over, from where the vehicle is.
                    assert pose is not None
                    self.output = Output.CONTROL
                    self.reference = HoldRef((pose.pos_enu_m[0], pose.pos_enu_m[1], h), pose.yaw_rad)
            elif t_s - self.phase_since_s > self._takeoff_deadline_s():
                self._ended_by = Outcome.ABORTED
                self._end_message = (f"the vehicle did not reach the takeoff height {h:.2f} m within "
                                     f"{self._takeoff_deadline_s():.0f} s (at {z:.2f} m); landed")
                self._say(self._end_message, level="error", kind="failsafe")
                self._begin_land(t_s, Phase.LAND)
            return
        if self._step == "settle" and t_s - self._step_since_s >= self.cfg.settle_s:
            self._start_approach(t_s, pose)

    def _start_approach(self, t_s: float, pose: PoseView | None) -> None:
        p = pose or self._last_pose
        assert p is not None
        start = self.cfg.start_pos_enu_m
        dist = math.dist(p.pos_enu_m, start)
        to_yaw = unwrap_near(self.cfg.start_yaw_rad, p.yaw_rad)
        dur = max(ramp_duration_s(dist, self.cfg.approach_speed_mps),
                  ramp_duration_s(to_yaw - p.yaw_rad, self.cfg.approach_yaw_rate_radps))
        self._set_phase(t_s, Phase.APPROACH, f"{dist:.2f} m to the trajectory start in {dur:.1f} s")
        self.output = Output.CONTROL
        self.reference = RampRef(t_s, dur, p.pos_enu_m, start, p.yaw_rad, to_yaw)
        self._set_step(t_s, "move")

    def _approach(self, t_s: float) -> None:
        ref = self.reference
        if self._step == "move" and isinstance(ref, RampRef) and t_s >= ref.end_s:
            self.reference = HoldRef(ref.to_pos_enu_m, ref.to_yaw_rad)
            self._set_step(t_s, "settle")
        elif self._step == "settle" and t_s - self._step_since_s >= self.cfg.settle_s:
            self._set_phase(t_s, Phase.TRACK, f"for {self.cfg.track_duration_s:g} s")
            self.reference = TrackRef(t_s)
            self.track_end_s = t_s + self.cfg.track_duration_s

    def planned_track_start_s(self, t_s: float) -> float:
        """When tracking starts (flight clock, s): exact from the approach on, else an estimate
        from the remaining plan (climb, settle, approach, settle) that may move as the flight goes."""
        ref = self.reference
        if self.track_end_s is not None:
            return self.track_end_s - self.cfg.track_duration_s
        settle = self.cfg.settle_s
        if self.phase is Phase.APPROACH:
            settle_from = ref.end_s if isinstance(ref, RampRef) else self._step_since_s
            return max(t_s, settle_from + settle)
        start = self.cfg.start_pos_enu_m
        h = self.cfg.takeoff_height_m
        p = self._last_pose
        here = p.pos_enu_m if p is not None else (start[0], start[1], 0.0)
        approach = ramp_duration_s(math.dist((here[0], here[1], h), start), self.cfg.approach_speed_mps)
        if self.phase is Phase.TAKEOFF and isinstance(ref, RampRef):
            climb_end = max(t_s, ref.end_s)
        else:
            climb_end = t_s + ramp_duration_s(h - here[2], self.cfg.takeoff_speed_mps)
        return climb_end + settle + approach + settle

    def _track(self, t_s: float) -> None:
        if self.track_end_s is not None and t_s >= self.track_end_s:
            self._begin_land(t_s, Phase.LAND)

    def _mocap_failsafe(self, t_s: float, pose_age_s: float) -> bool:
        if pose_age_s <= self.cfg.hold_after_s:
            return False
        self._resume_phase = self.phase
        self._set_phase(t_s, Phase.HOLD, f"mocap lost for {pose_age_s * 1000:.0f} ms, holding (zero velocity)")
        self._count("failsafe_hold")
        self.output = Output.ZERO
        if self._last_pose is not None:
            self._resume_ref = self.reference
            self.reference = HoldRef(self._last_pose.pos_enu_m, self._last_pose.yaw_rad)
        return True

    def _hold(self, t_s: float, pose: PoseView | None, pose_age_s: float) -> None:
        if pose_age_s > self.cfg.land_after_s:
            self._ended_by = Outcome.FAILSAFE
            self._end_message = f"mocap lost for more than {self.cfg.land_after_s:g} s: landed by the failsafe"
            self._say(self._end_message, level="error", kind="failsafe")
            self._begin_land(t_s, Phase.FAILSAFE_LAND)
            return
        if pose_age_s <= self.cfg.hold_after_s and pose is not None:
            resume = self._resume_phase or Phase.TRACK
            self._say(f"mocap back after {t_s - self.phase_since_s:.2f} s: resuming {resume.value}",
                      kind="failsafe")
            self._count("failsafe_resume")
            if resume is Phase.TRACK:
                self._set_phase(t_s, Phase.TRACK)
                self.reference = self._resume_ref
                self.output = Output.CONTROL
            elif resume is Phase.APPROACH:
                self.phase = Phase.HOLD
                self._start_approach(t_s, pose)
            else:
                # Re-plan the climb from where the vehicle is now.
                self.phase = Phase.HOLD
                self._set_phase(t_s, Phase.TAKEOFF)
                x, y, z = pose.pos_enu_m
                h = self.cfg.takeoff_height_m
                self.output = Output.CONTROL
                self.reference = RampRef(t_s, ramp_duration_s(h - z, self.cfg.takeoff_speed_mps),
                                         (x, y, z), (x, y, h), pose.yaw_rad, pose.yaw_rad)
                self._set_step(t_s, "climb")

    def _begin_land(self, t_s: float, phase: Phase) -> None:
        self._set_phase(t_s, phase)
        self._expected_mode = None  # the autopilot switches to its land mode
        self._wait = None
        self.output = Output.NONE
        p = self._last_pose
        if p is not None:
            self.reference = HoldRef((p.pos_enu_m[0], p.pos_enu_m[1], 0.0), p.yaw_rad)
        self._on_ground_since_s = None
        self._set_step(t_s, "land_cmd")
        self._command(t_s, MAV_CMD_NAV_LAND, _p(), "land", "land")

    def _landing(self, t_s: float, pose: PoseView | None) -> None:
        hb = self.heartbeat
        if hb is not None and not hb.armed:
            self._set_phase(t_s, Phase.LANDED, "on the ground and disarmed")  # DONE on the next tick
            return
        if self._pending is not None:
            return
        on_ground = self.landed_state == MAV_LANDED_STATE_ON_GROUND
        if on_ground:
            if self._on_ground_since_s is None:
                self._on_ground_since_s = t_s
            elif self._step != "disarm" and t_s - self._on_ground_since_s >= AUTO_DISARM_WAIT_S:
                self._set_step(t_s, "disarm")
                self._command(t_s, MAV_CMD_COMPONENT_ARM_DISARM, _p(0.0), "disarm", "disarm")
        else:
            self._on_ground_since_s = None
        if t_s - self.phase_since_s > self.cfg.land_timeout_s:
            self._finish(t_s, Outcome.ABORTED,
                         f"the vehicle did not land and disarm within {self.cfg.land_timeout_s:g} s of the "
                         "land command")

    def _check_heartbeat_lost(self, t_s: float) -> None:
        if self._last_hb_s is None or self.phase is Phase.PREFLIGHT:
            return
        if t_s - self._last_hb_s > self.cfg.heartbeat_timeout_s:
            self._finish(t_s, Outcome.ABORTED,
                         f"lost the vehicle's heartbeat for {t_s - self._last_hb_s:.1f} s during "
                         f"{self.phase.value}; its own failsafe is in charge")

    def _finish(self, t_s: float, outcome: Outcome, message: str) -> None:
        self.outcome, self.message = outcome, message
        self._pending, self._wait, self._expected_mode = None, None, None
        self.output = Output.NONE
        self._set_phase(t_s, Phase.DONE)
        level = "info" if outcome is Outcome.COMPLETED else "error"
        self._say(message, level=level, kind="outcome")

    # --- helpers --------------------------------------------------------------------------------

    def _say(self, text: str, level: str = "info", kind: str = "phase") -> None:
        self._actions.append(Say(text, level, kind))

    def _count(self, name: str) -> None:
        self.counters[name] = self.counters.get(name, 0) + 1

    def _flush(self) -> list[Action]:
        out, self._actions = self._actions, []
        return out


def _p(*values: float) -> tuple[float, float, float, float, float, float, float]:
    """COMMAND_LONG params 1..7, zero-filled."""
    v = [float(x) for x in values] + [0.0] * (7 - len(values))
    return (v[0], v[1], v[2], v[3], v[4], v[5], v[6])
