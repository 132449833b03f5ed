"""The link's direct MAVLink 2 framing (gcs.io.mavlink_link._send_fast) puts exactly the bytes on the
wire that pymavlink's own senders do, over a real UDP socket, and a receiver decodes them."""

from __future__ import annotations

import math
import socket
from collections.abc import Iterator

import pytest

from gcs.io.mavlink_link import MavlinkLink, _mav, mavutil
from tests.helpers import free_udp_port


@pytest.fixture
def pair() -> Iterator[tuple[MavlinkLink, socket.socket]]:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", free_udp_port()))
    rx.settimeout(2.0)
    link = MavlinkLink(f"udpout:127.0.0.1:{rx.getsockname()[1]}", target_system=7)
    link.open()
    try:
        yield link, rx
    finally:
        link.close()
        rx.close()


def _reference(link: MavlinkLink, send: str, *args: object) -> bytes:
    """The frame pymavlink builds for the same message at the same sequence number (not sent)."""
    mav = link._conn.mav  # type: ignore[union-attr]
    msg = getattr(mav, send.replace("_send", "_encode"))(*args)
    buf: bytes = msg.pack(mav)
    return buf


@pytest.mark.parametrize("vel, rate", [((0.5, -0.25, 0.125), 0.3), ((0.0, 0.0, 0.0), 0.0),
                                       ((-1.5, 2.0, -0.75), -1.2)])
def test_setpoint_frames_are_pymavlink_s_bytes(pair: tuple[MavlinkLink, socket.socket],
                                               vel: tuple[float, float, float], rate: float) -> None:
    link, rx = pair
    for ms in (0, 123_456, 2**32 - 1):
        expected = _reference(link, "set_position_target_local_ned_send", ms, 7, link.target_component,
                              _mav.MAV_FRAME_LOCAL_NED, 1479, 0.0, 0.0, 0.0, *vel, 0.0, 0.0, 0.0, 0.0, rate)
        link.send_velocity_ned(ms, vel, rate)
        got = rx.recv(512)
        assert got == expected
        parsed = mavutil.mavlink.MAVLink(None).parse_char(got)
        assert parsed.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and parsed.time_boot_ms == ms
        assert (parsed.vx, parsed.vy, parsed.vz) == pytest.approx(vel) and parsed.type_mask == 1479


def test_odometry_frames_are_pymavlink_s_bytes_and_the_sequence_runs_on(pair: tuple[MavlinkLink, socket.socket]) -> None:
    from gcs.wire import frames

    link, rx = pair
    mav = link._conn.mav  # type: ignore[union-attr]
    seqs = []
    for k in range(300):  # past the 8-bit sequence's wrap
        pos = (0.1 * k, -0.2, 1.0 + 0.001 * k)
        yaw = 0.01 * k
        quat = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
        q_ned = frames.quat_enu_flu_to_ned_frd(quat)
        n, e, d = frames.enu_to_ned(pos)
        from gcs.io.mavlink_link import _odometry_covariances

        cov = _odometry_covariances(0.002, 0.01, 1.0e4)
        expected = _reference(link, "odometry_send", 1_000_000 + k, _mav.MAV_FRAME_LOCAL_NED, _mav.MAV_FRAME_BODY_FRD,
                              n, e, d, [q_ned[3], q_ned[0], q_ned[1], q_ned[2]], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                              list(cov[:21]), list(cov[21:]), 0, _mav.MAV_ESTIMATOR_TYPE_VISION, 100)
        seqs.append(mav.seq)
        link.send_odometry(1_000_000 + k, pos, quat, pos_sigma_m=0.002)
        assert rx.recv(512) == expected
    assert seqs[:3] == [0, 1, 2] and seqs[256] == 0 and link.counters["tx_odometry"] == 300


def test_a_non_finite_pose_is_refused_and_nothing_is_sent(pair: tuple[MavlinkLink, socket.socket]) -> None:
    from gcs.io.mavlink_link import NonFiniteValue

    link, rx = pair
    with pytest.raises(NonFiniteValue):
        link.send_odometry(1, (math.nan, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0))
    with pytest.raises(NonFiniteValue):
        link.send_velocity_ned(1, (0.0, math.inf, 0.0), 0.0)
    rx.settimeout(0.2)
    with pytest.raises(socket.timeout):
        rx.recv(512)
    assert link.counters["tx_refused_nonfinite"] == 2
