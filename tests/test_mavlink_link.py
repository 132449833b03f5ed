"""gcs.io.mavlink_link against a real pymavlink peer over loopback UDP (the peer plays the vehicle,
a router forwarding other systems' traffic, and a second ground station)."""

from __future__ import annotations

import math
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs.core import sequencer
from gcs.core.sequencer import CommandAck, LandedState, StatusText, VehicleHeartbeat
from gcs.io.mavlink_link import (
    VELOCITY_YAW_RATE_TYPE_MASK,
    MavlinkLink,
    MavlinkLinkError,
    NonFiniteValue,
    load_signing_key,
    mavutil,  # pymavlink as the link loaded it: MAVLink 2 selected before the import
)
from gcs.wire import frames
from tests.helpers import free_udp_port, wait_for

mav = mavutil.mavlink


class Peer:
    """A pymavlink endpoint sending to the link's udpin port as system ``sysid``."""

    def __init__(self, port: int, sysid: int = 1, compid: int = 1, key: bytes | None = None) -> None:
        self.conn: Any = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid,
                                                    source_component=compid)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)

    def as_(self, sysid: int, compid: int) -> Any:
        self.conn.mav.srcSystem, self.conn.mav.srcComponent = sysid, compid
        return self.conn.mav

    def heartbeat(self, autopilot: int = mav.MAV_AUTOPILOT_PX4, mav_type: int = mav.MAV_TYPE_QUADROTOR,
                  base_mode: int = 0, custom_mode: int = 0) -> None:
        self.conn.mav.heartbeat_send(mav_type, autopilot, base_mode, custom_mode, mav.MAV_STATE_STANDBY)

    def recv(self, mtype: str, timeout_s: float = 2.0) -> Any:
        msg = self.conn.recv_match(type=mtype, blocking=True, timeout=timeout_s)
        assert msg is not None, f"the peer got no {mtype} within {timeout_s} s"
        return msg

    def close(self) -> None:
        self.conn.close()


@pytest.fixture
def link_and_peer() -> Iterator[tuple[MavlinkLink, Peer]]:
    port = free_udp_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}")
    link.open()
    peer = Peer(port)
    try:
        yield link, peer
    finally:
        peer.close()
        link.close()


def _events(link: MavlinkLink, pred: Any, what: str, timeout_s: float = 2.0) -> list[Any]:
    got: list[Any] = []

    def cond() -> bool:
        got.extend(link.poll())
        return any(pred(e) for e in got)

    wait_for(cond, timeout_s, what)
    return got


def _locked(link: MavlinkLink, peer: Peer) -> None:
    peer.heartbeat()
    _events(link, lambda e: isinstance(e, VehicleHeartbeat), "the vehicle heartbeat")


def test_sequencer_constants_match_pymavlink() -> None:
    for name in ("MAV_CMD_NAV_LAND", "MAV_CMD_NAV_TAKEOFF", "MAV_CMD_DO_SET_MODE", "MAV_CMD_COMPONENT_ARM_DISARM",
                 "MAV_RESULT_ACCEPTED", "MAV_RESULT_TEMPORARILY_REJECTED", "MAV_RESULT_DENIED",
                 "MAV_RESULT_UNSUPPORTED", "MAV_RESULT_FAILED", "MAV_RESULT_IN_PROGRESS",
                 "MAV_AUTOPILOT_ARDUPILOTMEGA", "MAV_AUTOPILOT_PX4", "MAV_MODE_FLAG_SAFETY_ARMED",
                 "MAV_MODE_FLAG_CUSTOM_MODE_ENABLED", "MAV_LANDED_STATE_ON_GROUND", "MAV_LANDED_STATE_IN_AIR"):
        assert getattr(sequencer, name) == getattr(mav, name), name
    known = {e.name: v for v, e in mav.enums["MAV_RESULT"].items() if not e.name.endswith("ENUM_END")}
    for name, value in known.items():
        assert sequencer.MAV_RESULT_NAMES[value] == name
    # 0x05C7: ignore position, acceleration and yaw; use velocity and yaw rate.
    ignore = (mav.POSITION_TARGET_TYPEMASK_X_IGNORE | mav.POSITION_TARGET_TYPEMASK_Y_IGNORE
              | mav.POSITION_TARGET_TYPEMASK_Z_IGNORE | mav.POSITION_TARGET_TYPEMASK_AX_IGNORE
              | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE | mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
              | mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE)
    assert ignore == VELOCITY_YAW_RATE_TYPE_MASK == 1479


def test_no_socket_before_open() -> None:
    link = MavlinkLink("udpin:127.0.0.1:1")
    assert not link.is_open
    with pytest.raises(MavlinkLinkError):
        link.poll()


def test_locks_onto_the_autopilot_and_ignores_other_traffic(link_and_peer: tuple[MavlinkLink, Peer]) -> None:
    link, peer = link_and_peer
    # What a router forwards before the vehicle speaks: QGC's heartbeat, a camera, a companion computer.
    peer.as_(255, 190).heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
    peer.as_(1, 100).heartbeat_send(mav.MAV_TYPE_CAMERA, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
    peer.as_(1, 191).heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_PX4, 0, 0, 0)
    wait_for(lambda: (link.poll() or True) and link.counters.get("rx_messages", 0) >= 3, 2.0, "3 messages")
    assert not link.vehicle_found
    # The autopilot.
    peer.as_(7, 1).heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                  mav.MAV_MODE_FLAG_SAFETY_ARMED, 4, mav.MAV_STATE_ACTIVE)
    evs = _events(link, lambda e: isinstance(e, VehicleHeartbeat), "the autopilot heartbeat")
    hb = next(e for e in evs if isinstance(e, VehicleHeartbeat))
    assert (link.target_system, link.target_component, link.autopilot) == (7, 1, mav.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert hb.armed and hb.custom_mode == 4 and hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    # Another vehicle, and another component of ours, after the lock: counted, not returned.
    peer.as_(8, 1).heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, 0)
    peer.as_(7, 100).statustext_send(mav.MAV_SEVERITY_INFO, b"camera says hi")
    peer.as_(7, 1).statustext_send(mav.MAV_SEVERITY_WARNING, b"Arming denied")
    evs = _events(link, lambda e: isinstance(e, StatusText), "the vehicle's STATUSTEXT")
    assert [e for e in evs if isinstance(e, StatusText)] == [StatusText(mav.MAV_SEVERITY_WARNING, "Arming denied")]
    assert not any(isinstance(e, VehicleHeartbeat) for e in evs)
    assert link.target_system == 7
    assert link.counters["rx_ignored_other_source"] >= 5
    assert link.rx_count(7) == 3 and link.rx_count(8) == 1 and link.rx_count(255) == 1
    assert link.rx_count() == link.rx_count(7)


def test_configured_target_system_is_the_only_one_locked(link_and_peer: tuple[MavlinkLink, Peer]) -> None:
    link, peer = link_and_peer
    link.target_system, link._fixed_target = 3, True
    peer.as_(2, 1).heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, 0)
    peer.as_(3, 1).heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, 0)
    _events(link, lambda e: isinstance(e, VehicleHeartbeat), "system 3's heartbeat")
    assert link.target_system == 3 and link.autopilot == mav.MAV_AUTOPILOT_PX4
    assert link.rx_count(2) == 1


def test_heartbeat_at_one_hertz_of_the_flight_clock(link_and_peer: tuple[MavlinkLink, Peer]) -> None:
    link, peer = link_and_peer
    _locked(link, peer)
    sent = [link.maybe_send_heartbeat(t) for t in (100.0, 100.4, 100.99, 101.0, 101.5, 102.01, 102.5)]
    assert sent == [True, False, False, True, False, True, False]
    hb = peer.recv("HEARTBEAT")
    assert hb.type == mav.MAV_TYPE_GCS and hb.autopilot == mav.MAV_AUTOPILOT_INVALID
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (245, 190)
    assert link.counters["tx_heartbeat"] == 3


def test_velocity_setpoint_fields_and_nan_never_on_the_wire(link_and_peer: tuple[MavlinkLink, Peer]) -> None:
    link, peer = link_and_peer
    _locked(link, peer)
    for bad in ((math.nan, 0.0, 0.0, 0.0), (0.0, math.inf, 0.0, 0.0), (0.0, 0.0, 0.0, -math.inf)):
        with pytest.raises(NonFiniteValue):
            link.send_velocity_ned(5, bad[:3], bad[3])
    assert link.counters["tx_refused_nonfinite"] == 3
    link.send_velocity_ned(1234, (0.25, -0.5, 0.125), -0.3)
    sp = peer.recv("SET_POSITION_TARGET_LOCAL_NED")
    # The first setpoint the vehicle sees is the finite one: the refused ones never left.
    assert sp.time_boot_ms == 1234
    assert (sp.vx, sp.vy, sp.vz, sp.yaw_rate) == pytest.approx((0.25, -0.5, 0.125, -0.3))
    assert sp.type_mask == 1479 and sp.coordinate_frame == mav.MAV_FRAME_LOCAL_NED
    assert (sp.target_system, sp.target_component) == (1, 1)
    assert link.counters["tx_setpoint"] == 1


def test_command_long_and_acks_for_us_only(link_and_peer: tuple[MavlinkLink, Peer]) -> None:
    link, peer = link_and_peer
    _locked(link, peer)
    link.send_command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), confirmation=2)
    cmd = peer.recv("COMMAND_LONG")
    assert cmd.command == mav.MAV_CMD_COMPONENT_ARM_DISARM and cmd.param1 == 1.0 and cmd.confirmation == 2
    assert (cmd.target_system, cmd.target_component) == (1, 1)
    with pytest.raises(NonFiniteValue):
        link.send_command_long(mav.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, math.nan))
    # An ack for QGroundControl (255), forwarded by a router, then ours.
    peer.as_(1, 1).command_ack_send(mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_RESULT_DENIED, 0, 0, 255, 190)
    peer.as_(1, 1).command_ack_send(mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_RESULT_ACCEPTED, 0, 0, 245, 190)
    evs = _events(link, lambda e: isinstance(e, CommandAck), "our COMMAND_ACK")
    acks = [e for e in evs if isinstance(e, CommandAck)]
    assert acks == [CommandAck(mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_RESULT_ACCEPTED)]
    assert link.counters["rx_ack_for_other_gcs"] == 1
    peer.as_(1, 1).extended_sys_state_send(0, mav.MAV_LANDED_STATE_IN_AIR)
    evs = _events(link, lambda e: isinstance(e, LandedState), "EXTENDED_SYS_STATE")
    assert LandedState(mav.MAV_LANDED_STATE_IN_AIR) in evs


def test_odometry_and_vision_estimate_are_ned(link_and_peer: tuple[MavlinkLink, Peer]) -> None:
    link, peer = link_and_peer
    _locked(link, peer)
    yaw_enu = 0.3  # 0.3 rad counter-clockwise from east
    q_enu = frames.euler_to_quat(0.0, 0.0, yaw_enu)
    link.send_odometry(5_000_000, (1.0, 2.0, 3.0), q_enu, vel_enu_mps=(0.5, 0.0, 0.0))
    odo = peer.recv("ODOMETRY")
    assert (odo.x, odo.y, odo.z) == pytest.approx((2.0, 1.0, -3.0))
    w, x, y, z = odo.q
    _, _, yaw_ned = frames.quat_to_euler((x, y, z, w))
    assert yaw_ned == pytest.approx(math.pi / 2 - yaw_enu)
    assert odo.frame_id == mav.MAV_FRAME_LOCAL_NED and odo.child_frame_id == mav.MAV_FRAME_BODY_FRD
    # 0.5 m/s east, seen from a body heading 0.3 rad left of east: forward cos, right... (FRD: y right).
    assert (odo.vx, odo.vy, odo.vz) == pytest.approx((0.5 * math.cos(yaw_enu), 0.5 * math.sin(yaw_enu), 0.0),
                                                     abs=1e-6)
    assert all(math.isfinite(v) for v in (*odo.pose_covariance, *odo.velocity_covariance))
    link.send_vision_position_estimate(6_000_000, (1.0, 2.0, 3.0), q_enu)
    vpe = peer.recv("VISION_POSITION_ESTIMATE")
    assert (vpe.x, vpe.y, vpe.z) == pytest.approx((2.0, 1.0, -3.0))
    assert vpe.yaw == pytest.approx(math.pi / 2 - yaw_enu) and vpe.roll == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(NonFiniteValue):
        link.send_odometry(1, (math.nan, 0.0, 0.0), q_enu)
    with pytest.raises(NonFiniteValue):
        link.send_vision_position_estimate(1, (0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0))


def test_garbage_bytes_are_counted_not_fatal(link_and_peer: tuple[MavlinkLink, Peer]) -> None:
    link, peer = link_and_peer
    port = int(link.connection.rsplit(":", 1)[1])
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for payload in (b"\xfd\x09garbage", bytes(range(256)), b"\xfe" * 300):
            s.sendto(payload, ("127.0.0.1", port))
    got: list[Any] = []

    def heard() -> bool:
        # A garbage datagram may swallow the next one while the parser resyncs, as on a real
        # link; the vehicle's next heartbeat (it sends one every second) gets through.
        peer.heartbeat()
        got.extend(link.poll())
        return any(isinstance(e, VehicleHeartbeat) for e in got)

    wait_for(heard, 2.0, "a heartbeat after garbage", poll_s=0.05)
    assert link.counters.get("rx_bad_data", 0) >= 1


def test_signing_key_file_formats(tmp_path: Path) -> None:
    hexkey = tmp_path / "hex.key"
    hexkey.write_text("ab" * 32 + "\n")
    assert load_signing_key(hexkey) == bytes([0xAB]) * 32
    phrase = tmp_path / "phrase.key"
    phrase.write_text("correct horse battery staple")
    key = load_signing_key(phrase)
    assert len(key) == 32 and key != load_signing_key(hexkey)
    (tmp_path / "empty.key").write_text("  ")
    with pytest.raises(MavlinkLinkError, match="empty"):
        load_signing_key(tmp_path / "empty.key")
    with pytest.raises(MavlinkLinkError, match="does not exist"):
        load_signing_key(tmp_path / "missing.key")


def test_signing_end_to_end() -> None:
    key, wrong = bytes(range(32)), bytes(range(1, 33))
    port = free_udp_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", signing_key=key)
    link.open()
    signed, unsigned, forged = Peer(port, key=key), Peer(port), Peer(port, key=wrong)
    try:
        unsigned.as_(2, 1).heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, 0)
        forged.as_(3, 1).heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, 0)
        signed.heartbeat()
        _events(link, lambda e: isinstance(e, VehicleHeartbeat), "the signed heartbeat")
        # Only the correctly signed vehicle was heard; the others never became the target.
        assert link.target_system == 1
        assert link.rx_count(2) == 0 and link.rx_count(3) == 0
        link.send_velocity_ned(10, (0.0, 0.0, 0.0), 0.0)
        # The signed peer checks our signature (pymavlink drops badly signed messages).
        sp = signed.recv("SET_POSITION_TARGET_LOCAL_NED")
        assert sp.get_signed()
    finally:
        for p in (signed, unsigned, forged):
            p.close()
        link.close()


def test_odometry_quaternion_round_trip_for_random_attitudes(link_and_peer: tuple[MavlinkLink, Peer]) -> None:
    link, peer = link_and_peer
    _locked(link, peer)
    rng = np.random.default_rng(4)
    for _ in range(5):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        link.send_odometry(1, (0.0, 0.0, 1.0), q)
        odo = peer.recv("ODOMETRY")
        w, x, y, z = odo.q
        back = frames.quat_ned_frd_to_enu_flu((x, y, z, w))
        # Same rotation (q and -q are one attitude); float32 on the wire.
        assert abs(float(np.dot(back, q))) == pytest.approx(1.0, abs=1e-6)
