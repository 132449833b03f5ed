"""Unit tests of the autopilot mode state machines (PX4 and ArduPilot) against a tiny kinematic vehicle.

The fake vehicle is only for these mode-logic tests; every integration test flies the real SimVehicle.
Time is sim time, passed in.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pytest

from plant_sim.autopilot import (
    ArduPilotAutopilot,
    Autopilot,
    LandedState,
    MavCmd,
    MavResult,
    MavState,
    Px4Autopilot,
    Setpoint,
    px4_custom_mode,
)
from plant_sim.config import ArduPilotParams, Px4Params

DT = 1.0 / 120.0


@dataclass
class _State:
    t_s: float
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    quat_enu_xyzw: np.ndarray


class KinematicVehicle:
    """Velocity follows the setpoint at once; the floor is z = 0; no thrust when disarmed (it falls)."""

    def __init__(self, yaw_rad: float = 0.0) -> None:
        self.t = 0.0
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.yaw = yaw_rad
        self.yaw_rate = 0.0
        self._armed = False
        self.sp = (np.zeros(3), 0.0)

    @property
    def state(self) -> _State:
        q = np.array([0.0, 0.0, math.sin(self.yaw / 2), math.cos(self.yaw / 2)])
        return _State(self.t, self.pos.copy(), self.vel.copy(), q)

    @property
    def landed(self) -> bool:
        return bool(self.pos[2] <= 0.005 and self.vel[2] <= 0.01)

    @property
    def armed(self) -> bool:
        return self._armed

    def arm(self) -> None:
        self._armed = True

    def disarm(self) -> None:
        self._armed = False

    def set_setpoint(self, vel_enu_mps: Sequence[float], yaw_rate_radps: float) -> None:
        assert all(math.isfinite(v) for v in vel_enu_mps) and math.isfinite(yaw_rate_radps)
        self.sp = (np.asarray(vel_enu_mps, dtype=float), float(yaw_rate_radps))

    def step(self, dt: float) -> None:
        v, r = self.sp
        self.vel = v.copy() if self._armed else np.array([0.0, 0.0, -1.0])
        self.yaw_rate = r if self._armed else 0.0
        self.pos = self.pos + self.vel * dt
        if self.pos[2] <= 0.0:
            self.pos[2] = 0.0
            self.vel[2] = max(self.vel[2], 0.0) if self._armed and v[2] > 0 else 0.0
        self.yaw += self.yaw_rate * dt
        self.t += dt


class Sim:
    """Steps an autopilot and the kinematic vehicle on the 120 Hz I/O grid."""

    def __init__(self, ap: Autopilot, veh: KinematicVehicle) -> None:
        self.ap, self.veh, self.k = ap, veh, 0

    @property
    def t(self) -> float:
        return self.k * DT

    def run(self, seconds: float, sp: Setpoint | None = None) -> None:
        for _ in range(round(seconds / DT)):
            if sp is not None:
                self.ap.setpoint(sp, self.t)
            self.ap.update(self.t)
            self.veh.step(DT)
            self.k += 1

    def cmd(self, cmd: int, *params: float) -> MavResult:
        return self.ap.command(cmd, list(params), self.t).result


def px4() -> Sim:
    veh = KinematicVehicle()
    return Sim(Px4Autopilot(veh, Px4Params.model_validate({"hold_before_land_s": 2.0})), veh)


def ardu() -> Sim:
    veh = KinematicVehicle()
    return Sim(ArduPilotAutopilot(veh, ArduPilotParams.model_validate({})), veh)


VEL0 = Setpoint("local", vel_mps=(0.0, 0.0, 0.0), yaw_rate_radps=0.0)
UP = Setpoint("local", vel_mps=(0.0, 0.0, 1.0), yaw_rate_radps=0.0)
OFFBOARD = (MavCmd.DO_SET_MODE, 1, 6, 0)


def test_px4_offboard_needs_more_than_2hz_over_half_a_second() -> None:
    s = px4()
    assert s.cmd(*OFFBOARD) == MavResult.TEMPORARILY_REJECTED
    s.ap.setpoint(VEL0, s.t)
    assert s.cmd(*OFFBOARD) == MavResult.TEMPORARILY_REJECTED  # one setpoint is not a stream
    # 2 Hz exactly: one per 0.5 s window -> refused.
    for _ in range(3):
        s.run(0.5)
        s.ap.setpoint(VEL0, s.t)
    assert s.cmd(*OFFBOARD) == MavResult.TEMPORARILY_REJECTED
    # 4 Hz: accepted.
    for _ in range(3):
        s.run(0.25)
        s.ap.setpoint(VEL0, s.t)
    assert s.cmd(*OFFBOARD) == MavResult.ACCEPTED and s.ap.mode == "OFFBOARD"
    assert s.ap.custom_mode == px4_custom_mode(6) == 6 << 16
    assert any("Offboard" in text for _, text in s.ap.pop_statustexts())


def test_px4_offboard_loss_holds_then_lands_then_disarms() -> None:
    s = px4()
    s.run(0.5, VEL0)
    assert s.cmd(*OFFBOARD) == 0 and s.cmd(MavCmd.COMPONENT_ARM_DISARM, 1) == 0
    s.run(2.0, UP)
    assert s.veh.pos[2] == pytest.approx(2.0, abs=0.05)
    t_last = s.t - DT
    while s.ap.mode == "OFFBOARD":
        s.run(DT)
    assert s.t - t_last == pytest.approx(1.0 + 2 * DT, abs=DT)  # COM_OF_LOSS_T = 1 s
    assert s.ap.mode == "AUTO.LOITER" and s.ap.failsafe and s.ap.system_status == MavState.CRITICAL
    z_hold = s.veh.pos[2]
    s.run(1.9)
    assert s.ap.mode == "AUTO.LOITER" and s.veh.pos[2] == pytest.approx(z_hold, abs=0.02)
    s.run(0.2)
    assert s.ap.mode == "AUTO.LAND" and s.ap.landed_state == LandedState.LANDING
    z_land = s.veh.pos[2]
    s.run(2.0)
    assert z_land - s.veh.pos[2] == pytest.approx(1.4, abs=1e-6)  # MPC_LAND_SPEED 0.7 m/s
    for _ in range(1200):
        if s.veh.landed:
            break
        s.run(DT)
    assert s.veh.landed and s.ap.armed and s.ap.landed_state == LandedState.ON_GROUND
    s.run(1.95)
    assert s.ap.armed  # COM_DISARM_LAND = 2 s after touchdown
    s.run(0.1)
    assert not s.ap.armed and s.ap.system_status == MavState.STANDBY
    texts = " ".join(t for _, t in s.ap.pop_statustexts())
    assert "offboard control lost" in texts and "landing" in texts and "Disarmed" in texts


def test_px4_arming_rules_and_preflight_disarm() -> None:
    s = px4()
    assert s.cmd(MavCmd.NAV_LAND) == 0 and s.ap.mode == "AUTO.LAND"
    assert s.cmd(MavCmd.COMPONENT_ARM_DISARM, 1) == MavResult.TEMPORARILY_REJECTED  # Land is not armable
    assert s.cmd(MavCmd.DO_SET_MODE, 1, 4, 3) == 0  # AUTO.LOITER
    assert s.cmd(MavCmd.DO_SET_MODE, 1, 1, 0) == MavResult.TEMPORARILY_REJECTED  # MANUAL needs RC
    assert s.cmd(MavCmd.DO_SET_MODE, 1, 42, 0) == MavResult.DENIED
    assert s.cmd(MavCmd.DO_SET_MODE, 0, 6, 0) == MavResult.DENIED  # no custom-mode flag
    assert s.cmd(MavCmd.COMPONENT_ARM_DISARM, math.nan) == MavResult.DENIED
    assert s.cmd(MavCmd.COMPONENT_ARM_DISARM, 1) == 0
    s.run(9.9)
    assert s.ap.armed
    s.run(0.2)
    assert not s.ap.armed  # COM_DISARM_PRFLT = 10 s without takeoff
    assert s.cmd(9999) == MavResult.UNSUPPORTED


def test_px4_takeoff_then_hold_and_no_disarm_in_flight() -> None:
    s = px4()
    assert s.cmd(MavCmd.NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 1.5) == MavResult.TEMPORARILY_REJECTED
    assert s.cmd(MavCmd.COMPONENT_ARM_DISARM, 1) == 0
    assert s.cmd(MavCmd.NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 1.5) == 0
    s.run(0.1)
    assert s.ap.landed_state == LandedState.TAKEOFF
    s.run(6.0)
    assert s.ap.mode == "AUTO.LOITER" and s.ap.landed_state == LandedState.IN_AIR
    assert s.veh.pos[2] == pytest.approx(1.5, abs=0.11)
    assert s.cmd(MavCmd.COMPONENT_ARM_DISARM, 0) == MavResult.TEMPORARILY_REJECTED
    assert s.cmd(MavCmd.COMPONENT_ARM_DISARM, 0, 21196) == 0  # forced
    assert not s.ap.armed


def test_px4_body_frame_setpoint_is_rotated_by_yaw() -> None:
    veh = KinematicVehicle(yaw_rad=math.pi / 2)
    s = Sim(Px4Autopilot(veh, Px4Params.model_validate({})), veh)
    s.run(0.5, VEL0)
    assert s.cmd(*OFFBOARD) == 0 and s.cmd(MavCmd.COMPONENT_ARM_DISARM, 1) == 0
    s.run(1.0, UP)
    fwd = Setpoint("body", vel_mps=(1.0, 0.0, 0.0), yaw_rate_radps=0.0)
    s.run(0.1, fwd)
    assert s.veh.sp[0] == pytest.approx((0.0, 1.0, 0.0), abs=1e-9)  # forward = north when facing north
    left = Setpoint("body", vel_mps=(0.0, 1.0, 0.0), yaw_rate_radps=0.0)
    s.run(0.1, left)
    assert s.veh.sp[0] == pytest.approx((-1.0, 0.0, 0.0), abs=1e-9)  # left = west
    fast = Setpoint("local", vel_mps=(30.0, 0.0, -9.0), yaw_rate_radps=9.0)
    s.run(0.1, fast)
    v, r = s.veh.sp
    assert v == pytest.approx((12.0, 0.0, -1.5)) and r == pytest.approx(3.49)  # MPC_*_VEL_MAX, MC_YAWRATE_MAX


def test_ardupilot_takeoff_gates_velocity_control() -> None:
    s = ardu()
    assert s.ap.mode == "STABILIZE" and s.ap.custom_mode == 0
    assert s.cmd(MavCmd.DO_SET_MODE, 1, 4) == 0 and s.ap.mode == "GUIDED"
    assert s.cmd(MavCmd.NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0) == MavResult.FAILED  # not armed
    assert s.cmd(MavCmd.COMPONENT_ARM_DISARM, 1) == 0
    s.run(1.0, UP)
    assert s.veh.landed and s.ap.counters["setpoints_ignored_landed"] == 120
    assert s.cmd(MavCmd.NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0) == 0
    s.run(0.5, VEL0)  # a ground station streaming zero velocity must not abort the climb
    assert s.ap.landed_state == LandedState.TAKEOFF and s.veh.vel[2] > 1.0
    assert s.ap.counters["setpoints_ignored_takeoff"] == 60
    s.run(4.0)
    assert s.ap.landed_state == LandedState.IN_AIR and s.veh.pos[2] == pytest.approx(2.0, abs=0.11)
    east = Setpoint("local", vel_mps=(1.0, 0.0, 0.0), yaw_rate_radps=0.0)
    s.run(1.0, east)
    assert s.veh.vel[0] == pytest.approx(1.0)
    # GUID_TIMEOUT: 3 s after the last velocity command it stops and holds.
    t_last = s.t - DT
    while s.ap.counters.get("guided_timeouts", 0) == 0:
        s.run(DT)
    assert s.t - t_last == pytest.approx(3.0 + 2 * DT, abs=DT)
    assert s.ap.mode == "GUIDED"
    s.run(3.0)
    assert abs(s.veh.vel[0]) < 0.1
    assert s.cmd(MavCmd.NAV_LAND) == 0 and s.ap.mode == "LAND" and s.ap.custom_mode == 9
    s.run(0.5)
    assert s.veh.vel[2] == pytest.approx(-0.5)  # LAND_SPEED
    s.run(6.0)
    assert not s.ap.armed  # disarmed after touchdown
    assert s.cmd(MavCmd.COMPONENT_ARM_DISARM, 1) == MavResult.FAILED  # LAND is not armable


def test_ardupilot_mode_table_and_position_targets() -> None:
    s = ardu()
    for mode in (1, 3, 6, 7, 11, 13, 14, 15, 18, 21, 99):
        assert s.cmd(MavCmd.DO_SET_MODE, 1, mode) == MavResult.FAILED, mode
    for mode in (0, 2, 5, 16, 17, 9, 4):
        assert s.cmd(MavCmd.DO_SET_MODE, 1, mode) == 0, mode
    assert s.ap.set_mode_message(0, 4, s.t).result == MavResult.FAILED  # custom-mode flag missing
    assert s.cmd(MavCmd.COMPONENT_ARM_DISARM, 1) == 0
    assert s.cmd(MavCmd.NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0) == 0
    s.run(5.0)
    target = Setpoint("local", pos_m=(2.0, -1.0, 1.5), yaw_rad=1.0)
    s.run(8.0, target)
    assert s.veh.pos == pytest.approx((2.0, -1.0, 1.5), abs=0.02)
    assert s.veh.yaw == pytest.approx(1.0, abs=0.01)
    s.run(5.0)  # position targets do not time out
    assert s.ap.counters.get("guided_timeouts", 0) == 0 and s.veh.pos == pytest.approx((2.0, -1.0, 1.5), abs=0.02)


def test_statustexts_fit_and_base_mode_flags() -> None:
    s = ardu()
    s.cmd(MavCmd.DO_SET_MODE, 1, 12345678)
    s.cmd(MavCmd.COMPONENT_ARM_DISARM, 1)
    texts = s.ap.pop_statustexts()
    assert texts and all(len(t.encode()) <= 50 for _, t in texts)
    assert s.ap.base_mode & 128 and s.ap.base_mode & 1  # armed, custom mode enabled
    p = px4()
    assert not p.ap.base_mode & 128 and p.ap.base_mode & 1
