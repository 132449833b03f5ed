"""gcs.core.sequencer: the flight state machine, driven by a scripted vehicle (pure, deterministic), plus
one run over real MAVLink (gcs.io.mavlink_link) against a scripted pymavlink vehicle endpoint."""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest

from gcs.core.sequencer import (
    APM_GUIDED,
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_PX4,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_NAV_LAND,
    MAV_CMD_NAV_TAKEOFF,
    MAV_LANDED_STATE_IN_AIR,
    MAV_LANDED_STATE_ON_GROUND,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_MAIN_POSCTL,
    PX4_STREAM_BEFORE_OFFBOARD_S,
    PX4_SUB_AUTO_LAND,
    PX4_SUB_AUTO_LOITER,
    CommandAck,
    Flavour,
    HoldRef,
    LandedState,
    Outcome,
    Output,
    Phase,
    PoseView,
    RampRef,
    Say,
    SendCommand,
    Sequencer,
    SequencerConfig,
    StatusText,
    TrackRef,
    VehicleHeartbeat,
    mode_name,
    px4_mode,
    ramp_duration_s,
)

DT = 1.0 / 120.0
START = (1.0, 0.5, 1.2)


@dataclass
class ScriptedVehicle:
    """A pure stand-in for an autopilot: answers commands like PX4 or ArduPilot and moves its height.

    ``refuse`` maps a command to the MAV_RESULT it answers; ``silent`` lists commands it never
    acknowledges; ``temp_reject`` counts how many times it answers TEMPORARILY_REJECTED first.
    """

    flavour: Flavour
    pos: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    yaw: float = 0.0
    armed: bool = False
    custom_mode: int = 0
    refuse: dict[int, int] = field(default_factory=dict)
    silent: set[int] = field(default_factory=set)
    temp_reject: dict[int, int] = field(default_factory=dict)
    auto_disarm: bool = True
    climbing_to: float | None = None
    landing: bool = False
    on_ground_s: float = 0.0
    commands: list[tuple[float, SendCommand]] = field(default_factory=list)
    pending: list[Any] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.custom_mode = px4_mode(PX4_MAIN_POSCTL) if self.flavour is Flavour.PX4 else 0

    @property
    def autopilot(self) -> int:
        return MAV_AUTOPILOT_PX4 if self.flavour is Flavour.PX4 else MAV_AUTOPILOT_ARDUPILOTMEGA

    def heartbeat(self) -> VehicleHeartbeat:
        return VehicleHeartbeat(self.autopilot, 2, MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0,
                                self.custom_mode, 4)

    def handle(self, t: float, cmd: SendCommand) -> None:
        self.commands.append((t, cmd))
        c = cmd.command
        if c in self.silent:
            return
        if self.temp_reject.get(c, 0) > 0:
            self.temp_reject[c] -= 1
            self.pending.append(CommandAck(c, MAV_RESULT_TEMPORARILY_REJECTED))
            return
        if c in self.refuse:
            self.pending.append(StatusText(4, "Arming denied: not ready"))
            self.pending.append(CommandAck(c, self.refuse[c]))
            return
        if c == MAV_CMD_DO_SET_MODE:
            if self.flavour is Flavour.PX4:
                self.custom_mode = px4_mode(int(cmd.params[1]), int(cmd.params[2]))
            else:
                self.custom_mode = int(cmd.params[1])
        elif c == MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = cmd.params[0] == 1.0
        elif c == MAV_CMD_NAV_TAKEOFF:
            self.climbing_to = cmd.params[6]
        elif c == MAV_CMD_NAV_LAND:
            self.landing = True
            self.custom_mode = (px4_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND) if self.flavour is Flavour.PX4
                                else 9)
        self.pending.append(CommandAck(c, MAV_RESULT_ACCEPTED))

    def step(self, seq: Sequencer, t: float, dt: float) -> None:
        """Move for one tick: track the reference when controlled, climb/land on its own otherwise."""
        if not self.armed:
            return
        if self.landing:
            self.pos[2] = max(0.0, self.pos[2] - 0.7 * dt)
            if self.pos[2] == 0.0:
                self.on_ground_s += dt
                if self.auto_disarm and self.on_ground_s > 0.5:
                    self.armed = False
            return
        if self.climbing_to is not None and seq.output is Output.NONE:
            self.pos[2] = min(self.climbing_to, self.pos[2] + 1.0 * dt)
            return
        if seq.output is Output.CONTROL and seq.reference is not None:
            ref = seq.reference
            if isinstance(ref, TrackRef):
                pos, yaw = START, 0.0
            else:
                pos, yaw = ref.at(t)
            self.pos, self.yaw = list(pos), yaw  # perfect tracking

    def landed_state(self) -> LandedState:
        return LandedState(MAV_LANDED_STATE_ON_GROUND if self.pos[2] <= 0.0 else MAV_LANDED_STATE_IN_AIR)


def cfg(**kw: Any) -> SequencerConfig:
    base: dict[str, Any] = dict(start_pos_enu_m=START, start_yaw_rad=0.0, track_duration_s=5.0,
                                takeoff_height_m=1.0, takeoff_speed_mps=0.5, approach_speed_mps=0.5,
                                settle_s=0.5, land_timeout_s=20.0, command_timeout_s=1.0, command_retries=2,
                                heartbeat_timeout_s=3.0, mocap_timeout_s=3.0)
    base.update(kw)
    return SequencerConfig(**base)


@dataclass
class Run:
    seq: Sequencer
    veh: ScriptedVehicle
    phases: list[tuple[float, Phase]]
    outputs: list[tuple[float, Phase, Output]]
    says: list[Say]
    t: float


def fly(veh: ScriptedVehicle, c: SequencerConfig | None = None, t0: float = 1000.0, max_s: float = 120.0,
        mocap: Callable[[float], bool] = lambda t: True, heartbeats: Callable[[float], bool] = lambda t: True,
        hook: Callable[[float, Sequencer, ScriptedVehicle], None] | None = None) -> Run:
    """Tick the sequencer at 120 Hz from flight-clock time ``t0`` until done."""
    seq = Sequencer(c or cfg(), t0)
    phases: list[tuple[float, Phase]] = [(t0, seq.phase)]
    outputs: list[tuple[float, Phase, Output]] = []
    says: list[Say] = []
    t, last_hb, last_pose_t = t0, -math.inf, -math.inf
    n = 0
    while not seq.finished and t - t0 < max_s:
        acts: list[Any] = []
        if heartbeats(t - t0) and t - last_hb >= 0.25:
            acts += seq.on_event(t, veh.heartbeat())
            acts += seq.on_event(t, veh.landed_state())
            last_hb = t
        for ev in veh.pending:
            acts += seq.on_event(t, ev)
        veh.pending.clear()
        if hook is not None:
            hook(t - t0, seq, veh)
        ok = mocap(t - t0)
        if ok:
            last_pose_t = t
        pose = PoseView((veh.pos[0], veh.pos[1], veh.pos[2]), veh.yaw) if ok else None
        acts += seq.tick(t, pose, t - last_pose_t, mocap_ready=ok, mocap_detail="source 'k': 0 samples")
        for a in acts:
            if isinstance(a, SendCommand):
                veh.handle(t, a)
            else:
                says.append(a)
        if seq.phase is not phases[-1][1]:
            phases.append((t, seq.phase))
        outputs.append((t, seq.phase, seq.output))
        veh.step(seq, t, DT)
        n += 1
        t = t0 + n * DT
    return Run(seq, veh, phases, outputs, says, t)


def _order(run: Run) -> list[Phase]:
    return [p for _, p in run.phases]


def test_px4_sequence_streams_first_then_offboard_then_arm_and_flies_the_takeoff_itself() -> None:
    run = fly(ScriptedVehicle(Flavour.PX4))
    assert run.seq.outcome is Outcome.COMPLETED, run.seq.message
    assert _order(run) == [Phase.PREFLIGHT, Phase.ARMING, Phase.TAKEOFF, Phase.APPROACH, Phase.TRACK,
                           Phase.LAND, Phase.LANDED, Phase.DONE]
    cmds = [(t, c.command) for t, c in run.veh.commands]
    assert [c for _, c in cmds] == [MAV_CMD_DO_SET_MODE, MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_NAV_LAND]
    mode_cmd = run.veh.commands[0][1]
    assert mode_cmd.params[:3] == (1.0, float(PX4_MAIN_OFFBOARD), 0.0)
    # Zero-velocity setpoints streamed for at least 0.5 s before OFFBOARD was asked for.
    streaming = [t for t, ph, out in run.outputs if out is Output.ZERO and t <= cmds[0][0]]
    assert streaming and cmds[0][0] - streaming[0] >= PX4_STREAM_BEFORE_OFFBOARD_S - 1e-9
    assert run.veh.commands[1][1].params[0] == 1.0  # arm
    # No NAV_TAKEOFF for PX4: the ground station ramps the height reference under control.
    assert all(out is Output.CONTROL for _, ph, out in run.outputs if ph in (Phase.TAKEOFF, Phase.APPROACH,
                                                                             Phase.TRACK))
    t_track = next(t for t, p in run.phases if p is Phase.TRACK)
    t_land = next(t for t, p in run.phases if p is Phase.LAND)
    assert t_land - t_track == pytest.approx(5.0, abs=DT)
    assert not run.veh.armed and run.veh.pos[2] == 0.0


def test_ardupilot_sequence_guided_arm_takeoff_then_velocity_control() -> None:
    run = fly(ScriptedVehicle(Flavour.ARDUPILOT), cfg(takeoff_height_m=1.3))
    assert run.seq.outcome is Outcome.COMPLETED, run.seq.message
    cmds = [c for _, c in run.veh.commands]
    assert [c.command for c in cmds] == [MAV_CMD_DO_SET_MODE, MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_NAV_TAKEOFF,
                                         MAV_CMD_NAV_LAND]
    assert cmds[0].params[:2] == (1.0, float(APM_GUIDED))
    assert cmds[2].params[6] == 1.3
    takeoff = [(t, out) for t, ph, out in run.outputs if ph is Phase.TAKEOFF]
    # While ArduPilot climbs on its own, no velocity setpoints; afterwards the laws fly.
    assert takeoff[0][1] is Output.NONE and takeoff[-1][1] is Output.CONTROL
    assert all(out is Output.CONTROL for _, ph, out in run.outputs if ph in (Phase.APPROACH, Phase.TRACK))
    assert Phase.TRACK in _order(run)


def test_refused_arm_is_one_sentence_with_the_result_and_the_vehicles_reason() -> None:
    run = fly(ScriptedVehicle(Flavour.PX4, refuse={MAV_CMD_COMPONENT_ARM_DISARM: MAV_RESULT_DENIED}))
    assert run.seq.outcome is Outcome.ABORTED
    assert run.seq.message == ("the vehicle refused to arm: MAV_RESULT_DENIED "
                               "(vehicle says: Arming denied: not ready)")
    assert Phase.TAKEOFF not in _order(run)
    assert run.seq.output is Output.NONE


def test_refused_mode_aborts() -> None:
    run = fly(ScriptedVehicle(Flavour.ARDUPILOT, refuse={MAV_CMD_DO_SET_MODE: MAV_RESULT_DENIED}))
    assert run.seq.outcome is Outcome.ABORTED
    assert run.seq.message.startswith("the vehicle refused to switch to GUIDED: MAV_RESULT_DENIED")


def test_unacknowledged_command_is_retried_then_aborts_in_flight_clock_time() -> None:
    run = fly(ScriptedVehicle(Flavour.PX4, silent={MAV_CMD_DO_SET_MODE}), cfg(command_retries=2))
    sent = [(t, c) for t, c in run.veh.commands if c.command == MAV_CMD_DO_SET_MODE]
    assert len(sent) == 3 and [c.confirmation for _, c in sent] == [0, 1, 2]
    # Deadlines are flight-clock seconds: one command_timeout_s between attempts.
    assert sent[1][0] - sent[0][0] == pytest.approx(1.0, abs=DT)
    assert run.seq.outcome is Outcome.ABORTED
    assert "did not acknowledge the command to switch to OFFBOARD within 1 s (3 attempts)" in run.seq.message


def test_temporarily_rejected_is_retried_and_then_accepted() -> None:
    veh = ScriptedVehicle(Flavour.PX4, temp_reject={MAV_CMD_DO_SET_MODE: 1})
    run = fly(veh)
    assert run.seq.outcome is Outcome.COMPLETED, run.seq.message
    assert sum(c.command == MAV_CMD_DO_SET_MODE for _, c in veh.commands) == 2


def test_no_heartbeat_is_a_clear_error() -> None:
    run = fly(ScriptedVehicle(Flavour.PX4), cfg(link_description="udpin:127.0.0.1:14550"),
              heartbeats=lambda t: False)
    assert run.seq.outcome is Outcome.ABORTED
    assert run.seq.message == "no heartbeat from a vehicle within 3 s on udpin:127.0.0.1:14550"
    assert run.t - 1000.0 == pytest.approx(3.0, abs=2 * DT)
    assert run.veh.commands == []


def test_no_mocap_is_a_clear_error() -> None:
    run = fly(ScriptedVehicle(Flavour.PX4), mocap=lambda t: False)
    assert run.seq.outcome is Outcome.ABORTED
    assert run.seq.message.startswith("no healthy mocap within 3 s: source 'k': 0 samples")
    assert run.veh.commands == []


def test_wrong_flavour_and_already_armed_are_refused_before_anything_is_sent() -> None:
    run = fly(ScriptedVehicle(Flavour.ARDUPILOT), cfg(expected_flavour=Flavour.PX4))
    assert run.seq.outcome is Outcome.ABORTED and "runs ardupilot, but px4 was asked for" in run.seq.message
    veh = ScriptedVehicle(Flavour.PX4)
    veh.armed = True
    run = fly(veh)
    assert run.seq.outcome is Outcome.ABORTED and "already armed" in run.seq.message
    assert veh.commands == []


def test_pilot_takeover_stops_all_commanding() -> None:
    def takeover(t: float, seq: Sequencer, veh: ScriptedVehicle) -> None:
        if seq.phase is Phase.TRACK and t > 8.0 and veh.custom_mode == px4_mode(PX4_MAIN_OFFBOARD):
            veh.custom_mode = px4_mode(PX4_MAIN_POSCTL)  # the pilot flips the switch in QGC

    run = fly(ScriptedVehicle(Flavour.PX4), cfg(track_duration_s=30.0), hook=takeover)
    assert run.seq.outcome is Outcome.ABORTED
    assert run.seq.message == ("the vehicle left OFFBOARD for POSCTL without being asked (a pilot or the "
                               "autopilot's failsafe took over); the ground station stopped commanding")
    assert run.seq.output is Output.NONE
    assert [c.command for _, c in run.veh.commands] == [MAV_CMD_DO_SET_MODE, MAV_CMD_COMPONENT_ARM_DISARM]


def test_mocap_loss_holds_then_resumes() -> None:
    lost = (9.0, 9.5)  # 0.5 s: past hold_after_s, before land_after_s

    run = fly(ScriptedVehicle(Flavour.PX4), cfg(track_duration_s=10.0),
              mocap=lambda t: not lost[0] <= t < lost[1])
    assert run.seq.outcome is Outcome.COMPLETED, run.seq.message
    order = _order(run)
    i = order.index(Phase.HOLD)
    assert order[i - 1] in (Phase.APPROACH, Phase.TRACK) and order[i + 1] is order[i - 1]
    hold = [(t, out) for t, ph, out in run.outputs if ph is Phase.HOLD]
    assert all(out is Output.ZERO for _, out in hold)
    # Hold began hold_after_s (0.1 s) after the last pose.
    assert hold[0][0] - 1000.0 - lost[0] == pytest.approx(0.1, abs=2 * DT)
    assert run.seq.counters["failsafe_hold"] == 1 and run.seq.counters["failsafe_resume"] == 1


def test_mocap_loss_longer_than_land_after_lands() -> None:
    run = fly(ScriptedVehicle(Flavour.PX4), cfg(track_duration_s=30.0), mocap=lambda t: t < 12.0)
    assert run.seq.outcome is Outcome.FAILSAFE
    assert run.seq.message == "mocap lost for more than 1 s: landed by the failsafe"
    order = _order(run)
    assert order[-4:] == [Phase.HOLD, Phase.FAILSAFE_LAND, Phase.LANDED, Phase.DONE]
    t_hold = next(t for t, p in run.phases if p is Phase.HOLD)
    t_land = next(t for t, p in run.phases if p is Phase.FAILSAFE_LAND)
    assert t_land - 1000.0 - 12.0 == pytest.approx(1.0, abs=2 * DT)
    assert t_hold < t_land
    assert run.veh.commands[-1][1].command == MAV_CMD_NAV_LAND and not run.veh.armed


def test_ctrl_c_lands_under_control_and_a_second_one_holds_and_exits() -> None:
    def first(t: float, seq: Sequencer, veh: ScriptedVehicle) -> None:
        if seq.phase is Phase.TRACK and t > 7.0 and seq.outcome is None and not veh.landing:
            for a in seq.request_land(1000.0 + t):
                assert not isinstance(a, SendCommand) or a.command == MAV_CMD_NAV_LAND
                if isinstance(a, SendCommand):
                    veh.handle(1000.0 + t, a)

    run = fly(ScriptedVehicle(Flavour.PX4), cfg(track_duration_s=30.0), hook=first)
    assert run.seq.outcome is Outcome.INTERRUPTED
    assert "landed before the trajectory ended" in run.seq.message
    assert not run.veh.armed and run.veh.pos[2] == 0.0

    seq = Sequencer(cfg(), 0.0)
    seq.on_event(0.0, VehicleHeartbeat(MAV_AUTOPILOT_PX4, 2, MAV_MODE_FLAG_SAFETY_ARMED,
                                       px4_mode(PX4_MAIN_OFFBOARD), 4))
    seq.phase = Phase.TRACK
    acts = seq.request_land(1.0)
    assert any(isinstance(a, SendCommand) and a.command == MAV_CMD_NAV_LAND for a in acts)
    acts = seq.request_hold_exit(1.5)
    cmd = next(a for a in acts if isinstance(a, SendCommand))
    assert cmd.command == MAV_CMD_DO_SET_MODE
    assert cmd.params[1:3] == (float(PX4_MAIN_AUTO), float(PX4_SUB_AUTO_LOITER))
    assert seq.finished and seq.outcome is Outcome.HELD and "AUTO.LOITER" in seq.message


def test_ctrl_c_before_takeoff_ends_without_arming() -> None:
    seq = Sequencer(cfg(), 0.0)
    seq.request_land(0.5)
    assert seq.finished and seq.outcome is Outcome.INTERRUPTED and "before takeoff" in seq.message


def test_ctrl_c_while_the_arm_command_is_out_disarms() -> None:
    def stop_when_arming(t: float, seq: Sequencer, veh: ScriptedVehicle) -> None:
        if seq.outcome is None and any(c.command == MAV_CMD_COMPONENT_ARM_DISARM for _, c in veh.commands):
            for a in seq.request_land(1000.0 + t):
                if isinstance(a, SendCommand):
                    veh.handle(1000.0 + t, a)

    veh = ScriptedVehicle(Flavour.PX4)
    run = fly(veh, hook=stop_when_arming)
    assert run.seq.outcome is Outcome.INTERRUPTED and "before takeoff" in run.seq.message
    assert [c.command for _, c in veh.commands][-2:] == [MAV_CMD_COMPONENT_ARM_DISARM] * 2
    assert veh.commands[-1][1].params[0] == 0.0 and not veh.armed


def test_heartbeat_lost_in_flight_aborts() -> None:
    stop_at: list[float] = []

    def hb(t: float) -> bool:
        return not stop_at or t < stop_at[0]

    def watch(t: float, seq: Sequencer, veh: ScriptedVehicle) -> None:
        if seq.phase is Phase.TRACK and not stop_at:
            stop_at.append(t)

    run = fly(ScriptedVehicle(Flavour.PX4), cfg(track_duration_s=30.0), heartbeats=hb, hook=watch)
    assert run.seq.outcome is Outcome.ABORTED
    assert run.seq.message.startswith("lost the vehicle's heartbeat for 3.")


def test_no_auto_disarm_means_we_disarm_after_touchdown() -> None:
    veh = ScriptedVehicle(Flavour.PX4, auto_disarm=False)
    run = fly(veh)
    assert run.seq.outcome is Outcome.COMPLETED, run.seq.message
    assert [c.command for _, c in veh.commands][-2:] == [MAV_CMD_NAV_LAND, MAV_CMD_COMPONENT_ARM_DISARM]
    assert veh.commands[-1][1].params[0] == 0.0


def test_ramp_reference_is_smooth_and_ends_where_it_should() -> None:
    ramp = RampRef(10.0, 4.0, (0.0, 0.0, 0.0), (1.0, -2.0, 1.0), 0.0, 1.0)
    assert ramp.at(9.0) == ((0.0, 0.0, 0.0), 0.0)
    assert ramp.at(10.0) == ((0.0, 0.0, 0.0), 0.0)
    assert ramp.at(14.0) == ((1.0, -2.0, 1.0), 1.0)
    assert ramp.at(99.0) == ((1.0, -2.0, 1.0), 1.0)
    mid, yaw = ramp.at(12.0)
    assert mid == pytest.approx((0.5, -1.0, 0.5)) and yaw == pytest.approx(0.5)
    # Zero velocity at both ends, and the peak speed is what ramp_duration_s promised.
    h = 1e-4
    for t in (10.0 + h, 14.0 - h):
        v = (ramp.at(t + h)[0][2] - ramp.at(t - h)[0][2]) / (2 * h)
        assert abs(v) < 1e-3
    d = ramp_duration_s(1.0, 0.5)
    r = RampRef(0.0, d, (0, 0, 0), (0, 0, 1.0), 0, 0)
    vmax = max((r.at(t + 1e-4)[0][2] - r.at(t)[0][2]) / 1e-4 for t in [i * d / 200 for i in range(200)])
    assert vmax == pytest.approx(0.5, rel=1e-2)


def test_approach_ends_at_the_trajectory_start_and_yaw_takes_the_short_way() -> None:
    seq = Sequencer(cfg(start_yaw_rad=3.0), 0.0)
    seq.flavour = Flavour.PX4
    seq.phase = Phase.TAKEOFF
    seq._start_approach(5.0, PoseView((0.0, 0.0, 1.0), -3.0))
    ref = seq.reference
    assert isinstance(ref, RampRef)
    assert ref.to_pos_enu_m == START
    # From -3 rad to +3 rad the short way is -0.28 rad, not +6 rad.
    assert ref.to_yaw_rad == pytest.approx(3.0 - 2 * math.pi)
    assert isinstance(seq.reference, RampRef)
    seq._approach(ref.end_s)
    assert isinstance(seq.reference, HoldRef) and seq.reference.pos_enu_m == START


def test_mode_names() -> None:
    assert mode_name(Flavour.PX4, px4_mode(PX4_MAIN_OFFBOARD)) == "OFFBOARD"
    assert mode_name(Flavour.PX4, px4_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)) == "AUTO.LOITER"
    assert mode_name(Flavour.ARDUPILOT, APM_GUIDED) == "GUIDED"
    assert mode_name(None, 7) == "custom mode 7"


# --- over real MAVLink: the sequencer + MavlinkLink against a scripted pymavlink vehicle ---------------


class MavlinkVehicle:
    """A scripted PX4-like vehicle on a real pymavlink UDP endpoint, in a thread (acks, modes, arming)."""

    def __init__(self, port: int, deny_arm: bool = False) -> None:
        from gcs.io.mavlink_link import mavutil  # pymavlink with MAVLink 2 selected

        self.mav = mavutil.mavlink
        self.conn: Any = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.deny_arm = deny_arm
        self.armed = False
        self.custom_mode = px4_mode(PX4_MAIN_POSCTL)
        self.setpoints = 0
        self.commands: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> MavlinkVehicle:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.conn.close()

    def _run(self) -> None:
        import time

        m = self.mav
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                base = m.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
                self.conn.mav.heartbeat_send(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4,
                                             base | m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, self.custom_mode,
                                             m.MAV_STATE_STANDBY)
                next_hb = now + 0.05
            msg = self.conn.recv_match(blocking=True, timeout=0.01)
            if msg is None:
                continue
            if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                self.setpoints += 1
            elif msg.get_type() == "COMMAND_LONG":
                self.commands.append(msg.command)
                result = m.MAV_RESULT_ACCEPTED
                if msg.command == m.MAV_CMD_DO_SET_MODE:
                    if self.setpoints < 2:
                        result = m.MAV_RESULT_DENIED  # PX4: no OFFBOARD without a setpoint stream
                    else:
                        self.custom_mode = px4_mode(int(msg.param2), int(msg.param3))
                elif msg.command == m.MAV_CMD_COMPONENT_ARM_DISARM:
                    if self.deny_arm:
                        self.conn.mav.statustext_send(m.MAV_SEVERITY_CRITICAL, b"Arming denied: safety switch")
                        result = m.MAV_RESULT_DENIED
                    else:
                        self.armed = msg.param1 == 1.0
                self.conn.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(),
                                               msg.get_srcComponent())


@pytest.fixture
def wire() -> Iterator[Callable[[bool], tuple[Any, MavlinkVehicle]]]:
    from gcs.io.mavlink_link import MavlinkLink
    from tests.helpers import free_udp_port

    made: list[tuple[Any, MavlinkVehicle]] = []

    def make(deny_arm: bool) -> tuple[Any, MavlinkVehicle]:
        port = free_udp_port()
        link = MavlinkLink(f"udpin:127.0.0.1:{port}").open()
        veh = MavlinkVehicle(port, deny_arm=deny_arm).start()
        made.append((link, veh))
        return link, veh

    try:
        yield make
    finally:
        for link, veh in made:
            veh.stop()
            link.close()


def _drive_until(seq: Sequencer, link: Any, until: Callable[[], bool], wall_s: float = 10.0) -> None:
    """The loop in miniature: poll the link, tick at ~100 Hz on a flight clock, carry out actions."""
    import time

    t0 = time.monotonic()
    while not until():
        now = time.monotonic() - t0
        assert now < wall_s, f"still in {seq.phase} after {wall_s} s"
        acts = []
        for ev in link.poll():
            acts += seq.on_event(now, ev)
        acts += seq.tick(now, PoseView((0.0, 0.0, 0.0), 0.0), 0.0)
        if seq.output is not Output.NONE:
            link.send_velocity_ned(int(now * 1000), (0.0, 0.0, 0.0), 0.0)
        for a in acts:
            if isinstance(a, SendCommand):
                link.send_command_long(a.command, a.params, a.confirmation)
        link.maybe_send_heartbeat(now)
        link.wait_readable(0.01)


def test_px4_arming_over_real_mavlink(wire: Callable[[bool], tuple[Any, MavlinkVehicle]]) -> None:
    link, veh = wire(False)
    seq = Sequencer(cfg(), 0.0)
    _drive_until(seq, link, lambda: seq.phase is Phase.TAKEOFF or seq.finished)
    assert seq.phase is Phase.TAKEOFF, seq.message
    assert veh.armed and veh.custom_mode == px4_mode(PX4_MAIN_OFFBOARD)
    assert veh.commands == [MAV_CMD_DO_SET_MODE, MAV_CMD_COMPONENT_ARM_DISARM]
    assert seq.flavour is Flavour.PX4


def test_refused_arm_over_real_mavlink(wire: Callable[[bool], tuple[Any, MavlinkVehicle]]) -> None:
    link, veh = wire(True)
    seq = Sequencer(cfg(), 0.0)
    _drive_until(seq, link, lambda: seq.finished)
    assert seq.outcome is Outcome.ABORTED
    assert seq.message == ("the vehicle refused to arm: MAV_RESULT_DENIED "
                           "(vehicle says: Arming denied: safety switch)")
    assert not veh.armed
