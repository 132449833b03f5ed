"""The plant's MAVLink side against a real pymavlink client over loopback UDP.

Flights run in lockstep through :mod:`tests.plant_driver` (real Zenoh clock + real
MAVLink); the refusal and signing tests use a plain real-time client. Outcomes are
asserted from the plant's true state and mode.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from pymavlink import mavutil

from gcs.wire.frames import quat_to_euler, yaw_from_quat
from plant_sim import autopilot as ap
from plant_sim.config import make_config
from plant_sim.runner import Plant
from tests.helpers import free_tcp_port, free_udp_port, wait_for
from tests.plant_driver import (
    PlantThread,
    Setpoint,
    ardupilot_guided_takeoff,
    lockstep_plant,
    px4_offboard_takeoff,
    read_truth,
)

mavlink = mavutil.mavlink


def _pos(plant: Plant) -> np.ndarray:
    return np.asarray(plant.vehicle.state.pos_enu_m)


def _fly_square(d: Any, plant: Plant, side_s: float = 2.0) -> list[np.ndarray]:
    """1 m/s east, north, west, south; returns the position at each corner."""
    corners = []
    for vel in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0)):
        d.fly(vel, side_s)
        corners.append(_pos(plant).copy())
    d.fly((0.0, 0.0, 0.0), 1.5)
    return corners


def _check_square(start: np.ndarray, corners: list[np.ndarray], side_m: float) -> None:
    east, ne, nw, back = (c - start for c in corners)
    # Each leg moves ~side_m along its axis (the velocity loop lags, so a little less), little across.
    assert east[0] == pytest.approx(side_m, abs=0.35) and abs(east[1]) < 0.1
    assert ne[1] == pytest.approx(side_m, abs=0.45) and ne[0] > east[0] - 0.1
    assert nw[0] == pytest.approx(0.0, abs=0.45) and nw[1] > side_m - 0.5
    assert np.hypot(back[0], back[1]) < 0.5
    for c in corners:
        assert abs(c[2] - start[2]) < 0.15  # height held while flying sideways


def _landed_states(d: Any) -> list[int]:
    """Distinct consecutive EXTENDED_SYS_STATE landed states the client saw."""
    out: list[int] = []
    for m in d.messages:
        if m.get_type() == "EXTENDED_SYS_STATE" and (not out or out[-1] != m.landed_state):
            out.append(m.landed_state)
    return out


def test_px4_arm_offboard_takeoff_square_land() -> None:
    with lockstep_plant(autopilot="px4") as (plant, d, _):
        d.step()
        hb = d.last["HEARTBEAT"]
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.type == mavlink.MAV_TYPE_QUADROTOR
        assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.system_status == mavlink.MAV_STATE_STANDBY
        px4_offboard_takeoff(d, plant, 1.5)
        assert plant.autopilot.mode == "OFFBOARD" and plant.autopilot.armed
        hb = d.last["HEARTBEAT"]
        assert hb.custom_mode == 6 << 16 and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.system_status == mavlink.MAV_STATE_ACTIVE

        start = _pos(plant).copy()
        corners = _fly_square(d, plant)
        _check_square(start, corners, 2.0)

        # Telemetry is the truth in NED: LOCAL_POSITION_NED (n, e, d) = (y, x, -z), ATTITUDE yaw = pi/2 - yaw_enu.
        d.step(5)
        lp, att = d.last["LOCAL_POSITION_NED"], d.last["ATTITUDE"]
        p = _pos(plant)
        assert (lp.x, lp.y, lp.z) == pytest.approx((p[1], p[0], -p[2]), abs=0.05)
        yaw_enu = yaw_from_quat(plant.vehicle.state.quat_enu_xyzw)
        assert math.remainder(att.yaw - (math.pi / 2 - yaw_enu), 2 * math.pi) == pytest.approx(0.0, abs=0.02)
        assert lp.time_boot_ms <= round(d.t_s * 1000) and abs(lp.time_boot_ms - d.t_s * 1000) < 50

        assert d.land() == mavlink.MAV_RESULT_ACCEPTED
        assert plant.autopilot.mode == "AUTO.LAND"
        z0, t0 = _pos(plant)[2], d.t_s
        d.run_for(1.0)
        # AUTO.LAND descends at MPC_LAND_SPEED (0.7 m/s) holding xy.
        assert (z0 - _pos(plant)[2]) / (d.t_s - t0) == pytest.approx(0.7, abs=0.15)
        d.run_until(lambda: not plant.autopilot.armed, 20.0, "auto-disarmed after landing")
        assert plant.vehicle.landed and abs(_pos(plant)[2]) < 0.01
        assert np.hypot(*(_pos(plant)[:2] - corners[-1][:2])) < 0.3
        d.run_for(1.1)
        assert not d.last["HEARTBEAT"].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert _landed_states(d) == [
            mavlink.MAV_LANDED_STATE_ON_GROUND,
            mavlink.MAV_LANDED_STATE_IN_AIR,
            mavlink.MAV_LANDED_STATE_LANDING,
            mavlink.MAV_LANDED_STATE_ON_GROUND,
        ]
        assert any("Disarmed" in t for t in d.statustexts)


def test_ardupilot_guided_takeoff_square_land() -> None:
    with lockstep_plant(autopilot="ardupilot") as (plant, d, _):
        d.step()
        assert d.last["HEARTBEAT"].autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert d.ardupilot_mode(4) == mavlink.MAV_RESULT_ACCEPTED
        assert d.arm() == mavlink.MAV_RESULT_ACCEPTED
        # Velocity before NAV_TAKEOFF: ignored and counted, the vehicle stays on the floor.
        d.fly((0.0, 0.0, 1.0), 1.0)
        assert plant.vehicle.landed and plant.autopilot.counters["setpoints_ignored_landed"] >= 100
        assert d.takeoff(1.5) == mavlink.MAV_RESULT_ACCEPTED
        d.setpoint = Setpoint()
        d.step(10)
        assert plant.autopilot.landed_state == mavlink.MAV_LANDED_STATE_TAKEOFF
        d.run_until(
            lambda: plant.autopilot.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR, 20.0, "takeoff complete"
        )
        assert _pos(plant)[2] == pytest.approx(1.5, abs=0.12)
        assert plant.autopilot.mode == "GUIDED"
        assert d.last["HEARTBEAT"].custom_mode == 4

        start = _pos(plant).copy()
        corners = _fly_square(d, plant)
        _check_square(start, corners, 2.0)

        # LAND by mode (9), as ArduPilot users do; NAV_LAND is tested for PX4 and below.
        assert d.ardupilot_mode(9) == mavlink.MAV_RESULT_ACCEPTED
        z0, t0 = _pos(plant)[2], d.t_s
        d.run_for(1.0)
        assert (z0 - _pos(plant)[2]) / (d.t_s - t0) == pytest.approx(0.5, abs=0.15)  # LAND_SPEED
        d.run_until(lambda: not plant.autopilot.armed, 20.0, "disarmed after landing")
        assert plant.vehicle.landed and plant.autopilot.mode == "LAND"
        d.step(30)
        seen = _landed_states(d)
        assert seen[:3] == [
            mavlink.MAV_LANDED_STATE_ON_GROUND,
            mavlink.MAV_LANDED_STATE_TAKEOFF,
            mavlink.MAV_LANDED_STATE_IN_AIR,
        ]
        assert seen[-2:] == [mavlink.MAV_LANDED_STATE_LANDING, mavlink.MAV_LANDED_STATE_ON_GROUND]


def test_ardupilot_nav_land_set_mode_message_and_command_int() -> None:
    with lockstep_plant(autopilot="ardupilot") as (plant, d, _):
        d.step()
        # SET_MODE message: ArduPilot acknowledges it with the message id (11).
        assert d.set_mode_message(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, ack_command=11) == 0
        assert plant.autopilot.mode == "GUIDED"
        assert d.arm() == 0
        # NAV_TAKEOFF as COMMAND_INT (z = altitude) works too.
        n0 = len(d.acks)
        d.mav.command_int_send(1, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_CMD_NAV_TAKEOFF,
                               0, 0, 0, 0, 0, 0, 0, 0, 1.0)
        d.step(3)
        assert [(a.command, a.result) for a in d.acks[n0:]] == [(mavlink.MAV_CMD_NAV_TAKEOFF, 0)]
        d.run_until(lambda: plant.autopilot.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR, 20.0, "in air")
        assert d.land() == 0
        assert plant.autopilot.mode == "LAND"
        d.run_until(lambda: not plant.autopilot.armed, 20.0, "disarmed")


def test_takeoff_refusals_and_unknown_command_are_acknowledged() -> None:
    with lockstep_plant(autopilot="ardupilot") as (plant, d, _):
        d.step()
        # Takeoff outside GUIDED and disarmed: FAILED, with a STATUSTEXT saying why.
        assert d.takeoff(1.0) == mavlink.MAV_RESULT_FAILED
        assert d.ardupilot_mode(4) == 0
        assert d.takeoff(1.0) == mavlink.MAV_RESULT_FAILED
        assert any("not armed" in t for t in d.statustexts)
        assert d.ardupilot_mode(3) == mavlink.MAV_RESULT_FAILED  # AUTO: no mission here
        assert d.ardupilot_mode(99) == mavlink.MAV_RESULT_FAILED
        assert d.command(31010) == mavlink.MAV_RESULT_UNSUPPORTED  # a user command nobody implements
        assert d.arm() == 0
        assert d.takeoff(math.nan) == mavlink.MAV_RESULT_FAILED
        assert d.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == 0  # disarm on the ground
        assert not plant.autopilot.armed
        assert plant.autopilot.counters["commands_refused"] >= 5


def test_px4_nav_takeoff_then_loiter_and_set_mode_message() -> None:
    with lockstep_plant(autopilot="px4") as (plant, d, _):
        d.step()
        assert d.takeoff(1.2) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # disarmed
        assert d.arm() == 0  # in AUTO.LOITER on the ground
        assert d.takeoff(1.2) == 0
        assert plant.autopilot.mode == "AUTO.TAKEOFF"
        d.step(5)
        assert plant.autopilot.landed_state == mavlink.MAV_LANDED_STATE_TAKEOFF
        d.run_until(lambda: plant.autopilot.mode == "AUTO.LOITER", 15.0, "takeoff complete")
        assert _pos(plant)[2] == pytest.approx(1.2, abs=0.12)
        hold = _pos(plant).copy()
        d.fly((1.0, 0.0, 0.0), 2.0)  # not OFFBOARD: setpoints do not move it
        assert np.linalg.norm(_pos(plant) - hold) < 0.1
        # SET_MODE message: PX4 acknowledges it as DO_SET_MODE.
        custom = ap.px4_custom_mode(ap.Px4Main.OFFBOARD)
        assert d.set_mode_message(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom, ack_command=176) == 0
        assert plant.autopilot.mode == "OFFBOARD"
        d.fly((1.0, 0.0, 0.0), 1.0)
        assert _pos(plant)[0] > hold[0] + 0.4
        assert d.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        assert plant.autopilot.armed  # no disarm in the air without force


def test_px4_offboard_loss_failsafe_holds_then_lands(tmp_path: Path) -> None:
    truth = tmp_path / "truth.csv"
    with lockstep_plant(autopilot="px4", lockstep_timeout_s=0.3, truth_log=str(truth),
                        px4={"hold_before_land_s": 1.5}) as (plant, d, runner):
        px4_offboard_takeoff(d, plant, 1.2)
        d.fly((0.5, 0.0, 0.0), 1.0)
        t_last = d.t_s
        # The ground station goes silent: the plant times out (wall), free-runs, and PX4's failsafe plays out.
        wait_for(lambda: plant.freerunning, 10, "lockstep timeout")
        wait_for(lambda: plant.autopilot.mode == "AUTO.LOITER", 10, "failsafe hold")
        assert plant.autopilot.failsafe and plant.autopilot.system_status == mavlink.MAV_STATE_CRITICAL
        wait_for(lambda: plant.autopilot.mode == "AUTO.LAND", 10, "failsafe land")
        wait_for(lambda: not plant.autopilot.armed, 20, "disarmed after the failsafe landing")
        runner.stop()
        assert plant.stats.lockstep_timeouts == 1
        assert plant.autopilot.counters["failsafe_offboard_loss"] == 1
    rows = read_truth(truth)
    t_hold = next(r["t"] for r in rows if r["mode"] == "AUTO.LOITER" and r["t"] > 1.0)
    t_land = next(r["t"] for r in rows if r["mode"] == "AUTO.LAND")
    # COM_OF_LOSS_T = 1 s after the last setpoint (sim time), then 1.5 s of hold, then land.
    assert t_hold - t_last == pytest.approx(1.0, abs=2.5 / 120)
    assert t_land - t_hold == pytest.approx(1.5, abs=2.5 / 120)
    hold = [r for r in rows if t_hold + 1.0 <= r["t"] < t_land]
    assert max(abs(r["vx"]) for r in hold) < 0.15  # holding position, not still flying east
    landed = [r for r in rows if r["t"] > t_land and r["landed"]]
    assert landed and abs(landed[-1]["z"]) < 0.01


def test_ardupilot_guided_timeout_stops(tmp_path: Path) -> None:
    truth = tmp_path / "truth.csv"
    with lockstep_plant(autopilot="ardupilot", lockstep_timeout_s=0.3, truth_log=str(truth)) as (plant, d, runner):
        ardupilot_guided_takeoff(d, plant, 1.2)
        d.fly((1.0, 0.0, 0.0), 1.5)
        t_last = d.t_s
        wait_for(lambda: plant.freerunning, 10, "lockstep timeout")
        wait_for(lambda: plant.autopilot.counters.get("guided_timeouts", 0) == 1, 10, "GUID_TIMEOUT")
        wait_for(lambda: plant.sim_time_s > t_last + 5.5, 10, "two more seconds")
        runner.stop()
        assert plant.autopilot.mode == "GUIDED" and plant.autopilot.armed
    rows = read_truth(truth)
    before = [r for r in rows if t_last + 1.0 <= r["t"] <= t_last + 2.9]
    after = [r for r in rows if t_last + 5.0 <= r["t"]]
    # Until GUID_TIMEOUT (3 s) the last velocity command still applies; then it stops and holds.
    assert min(r["vx"] for r in before) > 0.8
    assert max(abs(r["vx"]) for r in after) < 0.1
    assert abs(after[-1]["z"] - 1.2) < 0.15


def test_bad_setpoints_rejected_counted_never_applied() -> None:
    with lockstep_plant(autopilot="px4") as (plant, d, _):
        px4_offboard_takeoff(d, plant, 1.0)
        d.fly((0.5, 0.0, 0.0), 1.0)
        c = plant.endpoint.counters
        cases = [
            (Setpoint((0, 0, 0), raw_ned={"vx": math.nan}), "setpoint_rejected_nonfinite"),
            (Setpoint((0, 0, 0), raw_ned={"yaw_rate": math.inf}), "setpoint_rejected_nonfinite"),
            (Setpoint((0, 0, 0), type_mask=0), "setpoint_rejected_unsupported_mask"),  # accelerations used
            (Setpoint((0, 0, 0), type_mask=1479 | 0b111000), "setpoint_rejected_unsupported_mask"),  # nothing
            (Setpoint((0, 0, 0), type_mask=1479 & ~0b001), "setpoint_rejected_unsupported_mask"),  # x only
            (Setpoint((0, 0, 0), type_mask=1479 | 1 << 12), "setpoint_rejected_unsupported_mask"),
            (Setpoint((0, 0, 0), frame=mavlink.MAV_FRAME_GLOBAL), "setpoint_rejected_unsupported_frame"),
        ]
        for sp, counter in cases:
            before = c.get(counter, 0)
            vx_before = plant.vehicle.setpoint.vel_enu_mps[0]
            d.setpoint = sp
            d.step(6)
            assert c.get(counter, 0) == before + 6, counter
            # The previous command (0.5 m/s east) still drives the vehicle; nothing non-finite got through.
            assert plant.vehicle.setpoint.vel_enu_mps[0] == pytest.approx(vx_before, abs=0.05)
            assert all(math.isfinite(v) for v in plant.vehicle.setpoint.vel_enu_mps)
        # NaN in an *ignored* field is fine (PX4 and MAVSDK send that).
        d.setpoint = Setpoint((0, 0, 0), raw_ned={"x": math.nan, "afx": math.nan})
        d.step(3)
        assert plant.vehicle.setpoint.vel_enu_mps[0] == pytest.approx(0.0, abs=1e-9)
        assert np.all(np.isfinite(plant.vehicle.state.pos_enu_m))


def test_body_ned_frame_is_yaw_rotated_and_position_targets_work() -> None:
    # Facing north (ENU yaw pi/2): BODY_NED forward is +y ENU, BODY_NED right is +x ENU (east).
    with lockstep_plant(autopilot="px4", initial_yaw_rad=math.pi / 2) as (plant, d, _):
        px4_offboard_takeoff(d, plant, 1.0)
        p0 = _pos(plant).copy()
        d.setpoint = Setpoint(frame=mavlink.MAV_FRAME_BODY_NED, raw_ned={"vx": 1.0, "vy": 0.0, "vz": 0.0})
        d.run_for(1.5)
        dp = _pos(plant) - p0
        assert dp[1] > 0.8 and abs(dp[0]) < 0.1
        assert plant.vehicle.state.vel_enu_mps == pytest.approx((0.0, 1.0, 0.0), abs=0.1)
        d.setpoint = Setpoint(frame=mavlink.MAV_FRAME_BODY_NED, raw_ned={"vx": 0.0, "vy": 1.0, "vz": 0.0})
        d.run_for(1.5)
        assert plant.vehicle.state.vel_enu_mps == pytest.approx((1.0, 0.0, 0.0), abs=0.1)
        # A LOCAL_NED position + yaw target (mask: use x, y, z and yaw): flies there and turns.
        target_ned = (p0[1] + 1.0, p0[0] - 0.5, -1.5)
        mask = 0b111_111 << 3 | 1 << 11  # position and yaw used; velocity, acceleration, yaw rate ignored
        d.setpoint = Setpoint(type_mask=mask, raw_ned={"x": target_ned[0], "y": target_ned[1],
                                                        "z": target_ned[2], "yaw": 0.0})
        d.run_for(8.0)
        p = _pos(plant)
        assert (p[1], p[0], -p[2]) == pytest.approx(target_ned, abs=0.1)
        # NED yaw 0 (north) is ENU yaw pi/2.
        assert yaw_from_quat(plant.vehicle.state.quat_enu_xyzw) == pytest.approx(math.pi / 2, abs=0.05)
        d.setpoint = Setpoint(type_mask=mask, raw_ned={"x": target_ned[0], "y": target_ned[1],
                                                        "z": target_ned[2], "yaw": math.pi / 2})
        d.run_for(4.0)
        assert yaw_from_quat(plant.vehicle.state.quat_enu_xyzw) == pytest.approx(0.0, abs=0.05)  # east


def test_yaw_rate_sign_and_telemetry_rates() -> None:
    with lockstep_plant(autopilot="px4") as (plant, d, _):
        px4_offboard_takeoff(d, plant, 1.0)
        n0 = len(d.messages)
        t0 = d.t_s
        d.fly((0.0, 0.0, 0.0), 4.0, yaw_rate_radps=0.5)  # ENU +0.5 rad/s: counter-clockwise seen from above
        d.step()
        span = d.t_s - t0
        yaw = yaw_from_quat(plant.vehicle.state.quat_enu_xyzw)
        assert 0.5 * (span - 0.5) < yaw < 0.5 * span
        att = d.last["ATTITUDE"]
        assert att.yawspeed == pytest.approx(-0.5, abs=0.05)  # NED/FRD: clockwise positive
        roll, pitch, _ = quat_to_euler(plant.vehicle.state.quat_enu_xyzw)
        assert abs(att.roll) < 0.05 and abs(att.pitch) < 0.05 and abs(roll) < 0.05 and abs(pitch) < 0.05
        counts: dict[str, int] = {}
        for m in d.messages[n0:]:
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
        rates = {k: v / span for k, v in counts.items()}
        assert rates["HEARTBEAT"] == pytest.approx(1.0, abs=0.3)
        assert rates["SYS_STATUS"] == pytest.approx(1.0, abs=0.3)
        assert rates["ATTITUDE"] == pytest.approx(50.0, rel=0.05)
        assert rates["LOCAL_POSITION_NED"] == pytest.approx(30.0, rel=0.05)
        assert rates["EXTENDED_SYS_STATE"] == pytest.approx(5.0, rel=0.1)
        sys_status = d.last["SYS_STATUS"]
        assert sys_status.voltage_battery > 10000 and sys_status.onboard_control_sensors_health != 0


def test_message_interval_and_autopilot_version() -> None:
    with lockstep_plant(autopilot="ardupilot") as (plant, d, _):
        d.step()
        assert d.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 100_000) == 0
        n0, t0 = len(d.messages), d.t_s
        d.run_for(3.0)
        n_att = sum(1 for m in d.messages[n0:] if m.get_type() == "ATTITUDE")
        assert n_att / (d.t_s - t0) == pytest.approx(10.0, rel=0.1)
        assert d.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
        d.step(2)
        v = d.last["AUTOPILOT_VERSION"]
        assert v.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert v.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        assert v.flight_sw_version >> 24 == 4  # ArduPilot 4.x
        assert d.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == mavlink.MAV_RESULT_UNSUPPORTED


def test_odometry_and_vision_estimates_are_counted() -> None:
    with lockstep_plant(autopilot="px4") as (plant, d, _):
        d.step()
        for _ in range(5):
            d.mav.odometry_send(0, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, 0, 0, 0,
                                [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [math.nan] * 21, [math.nan] * 21)
            d.mav.vision_position_estimate_send(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            d.step()
        d.step(2)
        assert plant.endpoint.counters["rx_odometry"] == 5
        assert plant.endpoint.counters["rx_vision_position_estimate"] == 5
        assert "odometry_nonfinite" not in plant.endpoint.counters


def test_mavlink_constants_match_pymavlink() -> None:
    """The pure autopilot module spells MAVLink numbers itself; they must be MAVLink's."""
    for e in ap.MavCmd:
        assert getattr(mavlink, f"MAV_CMD_{e.name}") == e.value
    for r in ap.MavResult:
        assert getattr(mavlink, f"MAV_RESULT_{r.name}") == r.value
    for s in ap.LandedState:
        assert getattr(mavlink, f"MAV_LANDED_STATE_{s.name}") == s.value
    for st in ap.MavState:
        assert getattr(mavlink, f"MAV_STATE_{st.name}") == st.value
    for sev in ap.Severity:
        assert getattr(mavlink, f"MAV_SEVERITY_{sev.name}") == sev.value
    for flag in ap.ModeFlag:
        assert getattr(mavlink, f"MAV_MODE_FLAG_{flag.name}") == flag.value
    assert ap.MAV_AUTOPILOT_PX4 == mavlink.MAV_AUTOPILOT_PX4
    assert ap.MAV_AUTOPILOT_ARDUPILOTMEGA == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert ap.px4_custom_mode(4, 3) == (4 << 16) | (3 << 24)


# --- real-time plant with a plain pymavlink client --------------------------------------------


@contextmanager
def realtime_plant(**overrides: Any) -> Iterator[tuple[Plant, Any, PlantThread]]:
    """A real-time plant on a thread and a pymavlink client listening for it on a free UDP port."""
    port = free_udp_port()
    cfg = make_config({"mavlink": f"udpout:127.0.0.1:{port}", "zenoh_listen": [f"tcp/127.0.0.1:{free_tcp_port()}"],
                       "sources": [], **overrides})
    plant = Plant(cfg)
    client = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=245, source_component=190)
    runner = PlantThread(plant)
    try:
        plant.open()
        runner.start()
        yield plant, client, runner
    finally:
        try:
            runner.stop()
        finally:
            client.close()
            plant.close()


def _wait_msg(client: Any, kind: str, timeout_s: float = 5.0, cond: Any = None) -> Any:
    msg = client.recv_match(type=kind, blocking=True, timeout=timeout_s,
                            condition=None)
    deadline = time.monotonic() + timeout_s
    while msg is not None and cond is not None and not cond(msg):
        if time.monotonic() > deadline:
            return None
        msg = client.recv_match(type=kind, blocking=True, timeout=max(0.01, deadline - time.monotonic()))
    return msg


def _ack(client: Any, command: int, timeout_s: float = 5.0) -> Any:
    return _wait_msg(client, "COMMAND_ACK", timeout_s, cond=lambda m: m.command == command)


def test_px4_refuses_offboard_without_a_stream_real_time() -> None:
    with realtime_plant(autopilot="px4") as (plant, client, _):
        assert _wait_msg(client, "HEARTBEAT") is not None
        client.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
        ack = _ack(client, mavlink.MAV_CMD_DO_SET_MODE)
        assert ack is not None and ack.result in (mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_DENIED)
        assert plant.autopilot.mode == "AUTO.LOITER"
        assert plant.autopilot.counters["offboard_refused_no_stream"] == 1
        text = _wait_msg(client, "STATUSTEXT", cond=lambda m: "Offboard" in m.text)
        assert text is not None and text.severity <= mavlink.MAV_SEVERITY_WARNING
        # A single setpoint is not a stream (> 2 Hz over 0.5 s).
        client.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 1479,
                                                      0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        wait_for(lambda: plant.autopilot.counters.get("setpoints_rx", 0) == 1, 5, "setpoint received")
        client.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
        assert _ack(client, mavlink.MAV_CMD_DO_SET_MODE).result != mavlink.MAV_RESULT_ACCEPTED
        # Now stream at 20 Hz (wall = sim time here) until OFFBOARD is accepted.
        result = None
        deadline = time.monotonic() + 10.0
        n = 0
        while result != mavlink.MAV_RESULT_ACCEPTED and time.monotonic() < deadline:
            client.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 1479,
                                                          0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
            n += 1
            if n % 12 == 0:
                client.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
                ack = _ack(client, mavlink.MAV_CMD_DO_SET_MODE, 2.0)
                result = ack.result if ack is not None else None
            time.sleep(0.05)  # the stream's own pace (20 Hz), not a synchronisation
        assert result == mavlink.MAV_RESULT_ACCEPTED
        assert plant.autopilot.mode == "OFFBOARD"
        client.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert _ack(client, mavlink.MAV_CMD_COMPONENT_ARM_DISARM).result == mavlink.MAV_RESULT_ACCEPTED
        # Stream stops: COM_OF_LOSS_T later the failsafe takes over, counted and announced.
        wait_for(lambda: plant.autopilot.mode == "AUTO.LOITER", 5, "offboard loss failsafe")
        assert plant.autopilot.counters["failsafe_offboard_loss"] == 1
        assert plant.stats.overruns < plant.step_index / 2  # real time keeps up on this machine most of the time


def _signing_key() -> bytes:
    return bytes(range(32))


def test_signing_rejects_unsigned_and_wrongly_signed(tmp_path: Path) -> None:
    key_file = tmp_path / "key.txt"
    key_file.write_text(_signing_key().hex() + "\n")
    with realtime_plant(autopilot="px4", signing_key=str(key_file)) as (plant, client, _):
        hb = _wait_msg(client, "HEARTBEAT")
        assert hb is not None
        # Unsigned client: every command is rejected (counted), none acknowledged, none applied.
        for _ in range(3):
            client.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        wait_for(lambda: plant.endpoint.counters.get("rejected_unsigned", 0) >= 3, 5, "unsigned rejected")
        assert not plant.autopilot.armed and "rx_command_long" not in plant.endpoint.counters
        # Wrong key: rejected as a bad signature.
        client.setup_signing(bytes(32), sign_outgoing=True)
        client.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        wait_for(lambda: plant.endpoint.counters.get("rejected_bad_signature", 0) >= 1, 5, "bad signature rejected")
        assert not plant.autopilot.armed
        # Right key: accepted, and the plant's own messages are signed.
        client.setup_signing(_signing_key(), sign_outgoing=True)
        client.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = _ack(client, mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
        assert ack is not None and ack.result == 0 and plant.autopilot.armed
        assert client.mav.signing.goodsig_count > 0
