"""Frame signs from the mocap source to the MAVLink setpoint: a vehicle displaced +x (east) of its
reference is commanded toward -x (west, i.e. negative east in NED), +y (north) toward -y, above the
reference downward (positive NED down), and a heading left of the reference (positive ENU yaw) gets a
clockwise yaw rate (positive NED yaw rate) — for each source frame (enu, ned, yup) and every law.

The first part runs the real fusion and control core on CDR payloads; the second flies the real
flight loop over real Zenoh and MAVLink against a scripted PX4 vehicle and reads the setpoints off
the wire."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from gcs.core.config import FusionConfig, GeofenceConfig, LimitsConfig, SourceConfig, load_config
from gcs.core.control import ControlCore, RefPose
from gcs.core.fusion import Fusion
from gcs.core.sequencer import Outcome
from gcs.runtime.flight import Flight
from gcs.wire import cdr, frames
from tests.helpers import free_tcp_port, free_udp_port

FRAMES = ("enu", "ned", "yup")
LAWS = ("hodfc", "pid", "adrc")
REF_POS, REF_YAW = (0.0, 0.0, 1.0), 0.0


def _fused(frame: str, pos_enu: tuple[float, float, float], yaw_enu: float) -> Any:
    """The fused pose of one PoseStamped published by a source in ``frame``."""
    fusion = Fusion([SourceConfig.model_validate({"key": "k", "frame": frame})], FusionConfig())
    p_src, q_src = frames.enu_to_source(pos_enu, frames.euler_to_quat(0.0, 0.0, yaw_enu), frame)
    payload = cdr.encode_pose_stamped(12.5, tuple(p_src), tuple(q_src))
    assert fusion.add_sample(0, 1.0, payload) is None
    pose = fusion.fuse(1.0)
    assert pose is not None
    return pose


def _command_after_push(law: str, pos: Any, yaw: float) -> tuple[tuple[float, float, float], float]:
    """The vehicle sits at ``pos``/``yaw`` off the reference; the laws start there (as the loop's bumpless
    reset does when control begins): the NED command 0.1 s later.

    (Not a step of the measurement under a running law: HODFC's k3 term on the differentiators'
    estimate of such a step kicks the wrong way for about 0.3 s before it turns.)"""
    core = ControlCore.build(law, {}, LimitsConfig(), GeofenceConfig())
    ref = RefPose(REF_POS, REF_YAW)
    core.reset(ref, pos, yaw)
    cmd = None
    for _ in range(12):
        cmd = core.step(ref, pos, yaw, 1.0 / 120.0)
    assert cmd is not None
    return cmd.to_ned()


@pytest.mark.parametrize("frame", FRAMES)
@pytest.mark.parametrize("law", LAWS)
def test_displacement_is_commanded_back_in_ned(frame: str, law: str) -> None:
    # +x east: the command must point west, which is negative *east* in NED.
    pose = _fused(frame, (0.4, 0.0, 1.0), 0.0)
    assert pose.pos_enu_m == pytest.approx((0.4, 0.0, 1.0), abs=1e-9)
    (vn, ve, vd), r = _command_after_push(law, pose.pos_enu_m, pose.yaw_rad)
    assert ve < -1e-3 and abs(vn) < 1e-9 and abs(vd) < 1e-9 and abs(r) < 1e-9
    # +y north: negative north.
    pose = _fused(frame, (0.0, 0.4, 1.0), 0.0)
    (vn, ve, vd), r = _command_after_push(law, pose.pos_enu_m, pose.yaw_rad)
    assert vn < -1e-3 and abs(ve) < 1e-9
    # Too high (+z up): descend, which is positive NED down.
    pose = _fused(frame, (0.0, 0.0, 1.4), 0.0)
    (vn, ve, vd), r = _command_after_push(law, pose.pos_enu_m, pose.yaw_rad)
    assert vd > 1e-3 and abs(vn) < 1e-9 and abs(ve) < 1e-9
    # Heading 0.3 rad left (counter-clockwise) of the reference: turn clockwise, NED yaw rate > 0.
    pose = _fused(frame, (0.0, 0.0, 1.0), 0.3)
    assert pose.yaw_rad == pytest.approx(0.3, abs=1e-9)
    (vn, ve, vd), r = _command_after_push(law, pose.pos_enu_m, pose.yaw_rad)
    assert r > 1e-3 and abs(vn) < 1e-9 and abs(ve) < 1e-9


def test_limits_keep_direction_and_the_geofence_blocks_outward_commands() -> None:
    core = ControlCore.build("pid", {}, LimitsConfig(max_xy_speed_mps=1.0, max_z_speed_mps=0.5,
                                                     max_yaw_rate_radps=0.8),
                             GeofenceConfig(min_enu_m=(-1.0, -1.0, 0.0), max_enu_m=(1.0, 1.0, 2.0)))
    cmd = core.limit({"x": 3.0, "y": 4.0, "z": -2.0, "yaw": 5.0}, (0.0, 0.0, 1.0))
    assert cmd.vel_enu_mps == pytest.approx((0.6, 0.8, -0.5)) and cmd.yaw_rate_radps == pytest.approx(0.8)
    # At the +x face: no command further out, inward is fine; beyond the -y face likewise.
    cmd = core.limit({"x": 0.3, "y": -0.2, "z": 0.1, "yaw": 0.0}, (1.0, -1.2, 1.0))
    assert cmd.vel_enu_mps == (0.0, 0.0, 0.1)
    cmd = core.limit({"x": -0.3, "y": 0.2, "z": 0.1, "yaw": 0.0}, (1.0, -1.2, 1.0))
    assert cmd.vel_enu_mps == pytest.approx((-0.3, 0.2, 0.1))
    assert core.counters["geofence"] == 2 and core.counters["limit_xy"] == 1


# --- over the real transports -------------------------------------------------------------------


class ScriptedPx4:
    """A PX4-like vehicle on real pymavlink UDP: acks, OFFBOARD, arming, land (then disarms); it
    records every velocity setpoint it receives as (vn, ve, vd, yaw_rate_ned)."""

    def __init__(self, port: int) -> None:
        from gcs.io.mavlink_link import mavutil

        self.m = mavutil.mavlink
        self.conn: Any = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.armed = False
        self.mode = 4 << 16 | 3 << 24  # AUTO.LOITER
        self.setpoints: list[tuple[float, float, float, float]] = []
        self.commands: list[int] = []
        self.bad_mask = 0
        self._disarm_at: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> ScriptedPx4:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.conn.close()

    def _run(self) -> None:
        m = self.m
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self._disarm_at is not None and now >= self._disarm_at:
                self.armed, self._disarm_at = False, None
            if now >= next_hb:
                base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (m.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                self.conn.mav.heartbeat_send(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, base, self.mode,
                                             m.MAV_STATE_ACTIVE)
                self.conn.mav.extended_sys_state_send(0, m.MAV_LANDED_STATE_IN_AIR if self.armed
                                                      else m.MAV_LANDED_STATE_ON_GROUND)
                next_hb = now + 0.1
            msg = self.conn.recv_match(blocking=True, timeout=0.01)
            if msg is None:
                continue
            if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                if msg.type_mask != 1479 or msg.coordinate_frame != m.MAV_FRAME_LOCAL_NED:
                    self.bad_mask += 1
                self.setpoints.append((msg.vx, msg.vy, msg.vz, msg.yaw_rate))
            elif msg.get_type() == "COMMAND_LONG":
                self.commands.append(msg.command)
                if msg.command == m.MAV_CMD_DO_SET_MODE:
                    self.mode = int(msg.param2) << 16 | int(msg.param3) << 24
                elif msg.command == m.MAV_CMD_COMPONENT_ARM_DISARM:
                    self.armed = msg.param1 == 1.0
                elif msg.command == m.MAV_CMD_NAV_LAND:
                    self.mode = 4 << 16 | 6 << 24  # AUTO.LAND
                    self._disarm_at = time.monotonic() + 0.3
                self.conn.mav.command_ack_send(msg.command, m.MAV_RESULT_ACCEPTED, 0, 0, msg.get_srcSystem(),
                                               msg.get_srcComponent())


class FixedMocap:
    """A Zenoh peer (listening) publishing one fixed pose in a source frame at 120 Hz."""

    def __init__(self, endpoint: str, key: str, frame: str, pos_enu: tuple[float, float, float],
                 yaw_enu: float) -> None:
        from gcs.wire.zenoh_conf import as_options, open_session

        self.session = open_session(as_options(listen=[endpoint]))
        self.pub = self.session.declare_publisher(key)
        p, q = frames.enu_to_source(pos_enu, frames.euler_to_quat(0.0, 0.0, yaw_enu), frame)
        self.p = [float(v) for v in p]
        self.q = [float(v) for v in q]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> FixedMocap:
        self._thread.start()
        return self

    def _run(self) -> None:
        # A mocap clock of its own: far from ours, as in a real lab.
        t0 = time.monotonic()
        n = 0
        while not self._stop.is_set():
            n += 1
            self.pub.put(cdr.encode_pose_stamped(1.7e9 + n / 120.0, self.p, self.q))
            self._stop.wait(max(0.0, t0 + n / 120.0 - time.monotonic()))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.pub.undeclare()
        self.session.close()


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Any]:
    started: list[Any] = []

    def make(frame: str, loop_mode: str = "mocap") -> tuple[Any, ScriptedPx4]:
        udp, tcp = free_udp_port(), free_tcp_port()
        ep = f"tcp/127.0.0.1:{tcp}"
        key = "vrpn_mocap/drone1/pose"
        mocap = FixedMocap(ep, key, frame, (0.5, 0.0, 1.0), 0.3).start()
        started.append(mocap)
        veh = ScriptedPx4(udp).start()
        started.append(veh)
        cfg = load_config(None, {
            "trajectory.name": "hover", "trajectory.duration_s": 0.5,
            "sources": [{"key": key, "frame": frame}],
            "mavlink.connection": f"udpin:127.0.0.1:{udp}", "zenoh.connect": [ep],
            "flight.settle_s": 0.2, "loop.mode": loop_mode,
        })
        return cfg, veh

    try:
        yield make
    finally:
        for thing in reversed(started):
            thing.stop()


@pytest.mark.parametrize(("frame", "loop_mode"), [(f, "mocap") for f in FRAMES] + [("enu", "timer")])
def test_flight_loop_commands_back_toward_the_reference_on_the_wire(frame: str, loop_mode: str, rig: Any,
                                                                    tmp_path: Path) -> None:
    cfg, veh = rig(frame, loop_mode)
    # The vehicle hangs 0.5 m east of the hover point with its nose 0.3 rad left: approach takes it back.
    flight = Flight(cfg, record_dir=tmp_path / frame)
    result = flight.run()
    assert result.outcome is Outcome.COMPLETED, result.message
    sp = veh.setpoints
    assert len(sp) > 100 and veh.bad_mask == 0
    assert all(all(math.isfinite(v) for v in s) for s in sp)
    ve = [s[1] for s in sp]
    rate = [s[3] for s in sp]
    assert min(ve) < -0.02, "no westward (negative east) command"
    assert max(ve) < 0.005, f"an eastward command {max(ve)} m/s"
    assert max(rate) > 0.02, "no clockwise (positive NED) yaw-rate command"
    assert min(rate) > -0.005, f"a counter-clockwise command {min(rate)} rad/s"
    assert max(abs(s[0]) for s in sp) < 0.005 and max(abs(s[2]) for s in sp) < 0.02
    loop = result.metrics["loop"]
    assert loop["mode"] == loop_mode and loop["latency_ms"]["p50"] is not None
    # At most one tick per mocap frame (120 Hz) or timer period, never a burst (a slow machine
    # only lowers the rate, so this bound does not depend on its speed).
    ticks_per_s = loop["ticks"] / result.wall_time_s
    assert ticks_per_s < 130.0, f"{ticks_per_s:.0f} ticks per second"
