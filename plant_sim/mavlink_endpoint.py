"""The plant's MAVLink side: it looks like a PX4 or ArduPilot flight controller to the ground station.

The only plant module that imports pymavlink. It sends HEARTBEAT and telemetry on
sim time, answers every COMMAND_LONG / COMMAND_INT with COMMAND_ACK, turns
SET_POSITION_TARGET_LOCAL_NED into ENU :class:`~plant_sim.autopilot.Setpoint` objects
(or counted rejections), counts ODOMETRY / VISION_POSITION_ESTIMATE and, with a
signing key, rejects unsigned or wrongly signed messages (counted).

NED exists only here: incoming NED is converted with :mod:`gcs.wire.frames`, outgoing
telemetry is converted from the vehicle's ENU/FLU truth.

Telemetry rates (sim time, adjustable with MAV_CMD_SET_MESSAGE_INTERVAL):
HEARTBEAT 1 Hz, ATTITUDE 50 Hz, LOCAL_POSITION_NED 30 Hz, EXTENDED_SYS_STATE 5 Hz,
SYS_STATUS 1 Hz. ``time_boot_ms`` is sim time.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pymavlink import mavutil

from gcs.wire.errors import UserFacingError
from gcs.wire.frames import (
    enu_to_ned,
    ned_to_enu,
    quat_enu_flu_to_ned_frd,
    quat_to_euler,
    yaw_ned_to_enu,
)
from gcs.wire.signing import guard_signing_timestamps
from plant_sim.autopilot import Autopilot, MavCmd, MavResult, Setpoint, StateLike

mavlink = mavutil.mavlink

# POSITION_TARGET_TYPEMASK bits
_POS_BITS = 0b111
_VEL_BITS = 0b111 << 3
_ACC_BITS = 0b111 << 6
_FORCE_BIT = 1 << 9
_YAW_BIT = 1 << 10
_YAW_RATE_BIT = 1 << 11
_KNOWN_BITS = (1 << 12) - 1

_FRAMES: dict[int, Literal["local", "body"]] = {
    mavlink.MAV_FRAME_LOCAL_NED: "local",
    mavlink.MAV_FRAME_BODY_NED: "body",
}

DEFAULT_INTERVALS_S: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 1.0 / 50.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0 / 30.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0 / 5.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
}

_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
)
_BATTERY_MV = 12600  # a 3S pack at rest; the plant has no battery model
# flight_sw_version: major << 24 | minor << 16 | patch << 8 | 255 (release)
_SW_VERSION = {"px4": (1 << 24) | (14 << 16) | (0 << 8) | 255, "ardupilot": (4 << 24) | (5 << 16) | (0 << 8) | 255}
_CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
)


class MavlinkEndpointError(UserFacingError, RuntimeError):
    """The MAVLink connection string could not be opened."""


@dataclass(frozen=True, slots=True)
class IncomingSetpoint:
    """A SET_POSITION_TARGET_LOCAL_NED addressed to us: ``setpoint`` is None when it was rejected."""

    time_boot_ms: int
    setpoint: Setpoint | None
    reason: str = ""


Handled = Literal["handled"]
PollResult = IncomingSetpoint | Handled | None


@dataclass
class _Stream:
    interval_s: float
    next_t_s: float = 0.0


@dataclass
class EndpointStats:
    counters: dict[str, int] = field(default_factory=dict)

    def inc(self, name: str, n: int = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + n


def parse_setpoint(
    frame: int, type_mask: int, pos_ned: tuple[float, float, float], vel_ned: tuple[float, float, float],
    acc_ned: tuple[float, float, float], yaw_ned: float, yaw_rate_ned: float,
) -> Setpoint | str:
    """SET_POSITION_TARGET_LOCAL_NED fields -> an ENU :class:`Setpoint`, or the rejection reason.

    Supported: frame LOCAL_NED or BODY_NED; position all-used or all-ignored, velocity
    all-used or all-ignored (at least one used), acceleration and force ignored, yaw and
    yaw rate each used or not (yaw wins when both are). Every used field must be finite.
    Reasons are counter names: ``unsupported_frame``, ``unsupported_mask``, ``nonfinite``.
    """
    kind = _FRAMES.get(frame)
    if kind is None:
        return "unsupported_frame"
    m = type_mask
    if m & ~_KNOWN_BITS or m & _FORCE_BIT or (m & _ACC_BITS) != _ACC_BITS:
        return "unsupported_mask"
    pos_bits, vel_bits = m & _POS_BITS, m & _VEL_BITS
    if pos_bits not in (0, _POS_BITS) or vel_bits not in (0, _VEL_BITS):
        return "unsupported_mask"
    use_pos, use_vel = pos_bits == 0, vel_bits == 0
    if not use_pos and not use_vel:
        return "unsupported_mask"
    use_yaw, use_rate = not m & _YAW_BIT, not m & _YAW_RATE_BIT
    used: list[float] = []
    if use_pos:
        used += pos_ned
    if use_vel:
        used += vel_ned
    if use_yaw:
        used.append(yaw_ned)
    if use_rate:
        used.append(yaw_rate_ned)
    if not all(math.isfinite(v) for v in used):
        return "nonfinite"

    def conv(v: tuple[float, float, float]) -> tuple[float, float, float]:
        if kind == "local":
            e = ned_to_enu(v)
            return (float(e[0]), float(e[1]), float(e[2]))
        # BODY_NED is (forward, right, down) in the heading frame -> (forward, left, up)
        return (float(v[0]), -float(v[1]), -float(v[2]))

    yaw: float | None = None
    if use_yaw:
        yaw = yaw_ned_to_enu(yaw_ned) if kind == "local" else -yaw_ned  # body: a heading offset
    return Setpoint(
        frame=kind,
        pos_m=conv(pos_ned) if use_pos else None,
        vel_mps=conv(vel_ned) if use_vel else None,
        yaw_rad=yaw,
        yaw_rate_radps=-yaw_rate_ned if use_rate and not use_yaw else None,
    )


def _bind_loopback_udpout(conn: Any) -> None:
    """Bind a ``udpout:`` socket whose destination is on loopback to 127.0.0.1 (ephemeral port).

    pymavlink leaves a udpout socket unbound, so the kernel binds it to 0.0.0.0 at the first
    send and the plant would take MAVLink (commands, setpoints) from every interface. Sending
    to a loopback address needs no other interface, so bind to loopback before that happens.
    """
    import ipaddress
    import socket

    dest = getattr(conn, "destination_addr", None)
    if not isinstance(conn, mavutil.mavudp) or conn.udp_server or dest is None:
        return
    try:
        loopback = ipaddress.ip_address(socket.gethostbyname(dest[0])).is_loopback
    except (OSError, ValueError):
        return
    if loopback:
        conn.port.bind(("127.0.0.1", 0))


class MavlinkEndpoint:
    """One MAVLink link to the ground station, speaking for ``system_id`` (default 1), component 1.

    ``open()`` creates the socket (never the constructor); ``close()`` releases it.
    ``tx_count`` is the number of MAVLink messages sent so far (the lockstep clock
    carries it). ``counters`` names every rejection and every message class received.
    """

    def __init__(
        self,
        connection: str,
        autopilot: Autopilot,
        *,
        signing_key: bytes | None = None,
        system_id: int = 1,
        component_id: int = 1,
    ) -> None:
        self.connection = connection
        self.autopilot = autopilot
        self.signing_key = signing_key
        self.system_id = system_id
        self.component_id = component_id
        self.tx_count = 0
        self.stats = EndpointStats()
        self._conn: Any = None
        self._datagram_open = False
        self._streams = {mid: _Stream(iv) for mid, iv in DEFAULT_INTERVALS_S.items()}
        self.last_odometry: Any = None

    @property
    def counters(self) -> dict[str, int]:
        return self.stats.counters

    # --- lifecycle ----------------------------------------------------------------

    def open(self) -> None:
        try:
            conn = mavutil.mavlink_connection(
                self.connection, source_system=self.system_id, source_component=self.component_id
            )
        except (OSError, ValueError) as exc:
            raise MavlinkEndpointError(f"cannot open MAVLink connection {self.connection!r}: {exc}") from exc
        conn.mav.robust_parsing = True
        _bind_loopback_udpout(conn)
        if self.signing_key is not None:
            # No allow_unsigned_callback: every unsigned or badly signed message is rejected.
            conn.setup_signing(self.signing_key, sign_outgoing=True)
            guard_signing_timestamps(conn.mav)
        self._conn = conn

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> MavlinkEndpoint:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def fileno(self) -> int:
        """The socket to wait on with ``select``."""
        return int(self._conn.fd if self._conn.fd is not None else self._conn.port.fileno())

    # --- sending ----------------------------------------------------------------------

    def _send(self, msg: Any) -> None:
        self._conn.mav.send(msg)
        self.tx_count += 1

    def send_heartbeat(self) -> None:
        ap = self.autopilot
        self._send(
            self._conn.mav.heartbeat_encode(
                mavlink.MAV_TYPE_QUADROTOR, ap.autopilot_type, ap.base_mode, ap.custom_mode, ap.system_status
            )
        )

    def send_statustexts(self) -> None:
        for severity, text in self.autopilot.pop_statustexts():
            self._send(self._conn.mav.statustext_encode(int(severity), text.encode("utf-8")[:50]))

    def send_telemetry(self, state: StateLike, t_s: float, omega_body_flu_radps: Any) -> None:
        """Send every stream due at sim time ``t_s`` (and queued STATUSTEXT)."""
        self.send_statustexts()
        ms = int(round(t_s * 1000.0))
        for mid, st in self._streams.items():
            if st.interval_s <= 0.0 or t_s + 1e-9 < st.next_t_s:
                continue
            st.next_t_s += st.interval_s
            if st.next_t_s <= t_s:  # fell behind (interval shorter than the I/O period)
                st.next_t_s = t_s + st.interval_s
            self._send_stream(mid, state, ms, omega_body_flu_radps)

    def _send_stream(self, mid: int, state: StateLike, ms: int, omega: Any) -> None:
        mav = self._conn.mav
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            self.send_heartbeat()
        elif mid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            q_ned = quat_enu_flu_to_ned_frd(state.quat_enu_xyzw)
            roll, pitch, yaw = quat_to_euler(q_ned)
            w = np.asarray(omega, dtype=np.float64)
            # body FLU -> FRD: (p, q, r) -> (p, -q, -r)
            self._send(mav.attitude_encode(ms, roll, pitch, yaw, float(w[0]), float(-w[1]), float(-w[2])))
        elif mid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p = enu_to_ned(state.pos_enu_m)
            v = enu_to_ned(state.vel_enu_mps)
            self._send(mav.local_position_ned_encode(ms, *(float(c) for c in p), *(float(c) for c in v)))
        elif mid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self._send(mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, self.autopilot.landed_state))
        elif mid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            self._send(
                mav.sys_status_encode(_SENSORS, _SENSORS, _SENSORS, 250, _BATTERY_MV, -1, -1, 0, 0, 0, 0, 0, 0)
            )

    def _send_ack(self, command: int, result: int, msg: Any) -> None:
        self._send(
            self._conn.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        )

    def _send_autopilot_version(self) -> None:
        self._send(
            self._conn.mav.autopilot_version_encode(
                _CAPABILITIES, _SW_VERSION[self.autopilot.flavour], 0, 0, 0,
                b"\x00" * 8, b"\x00" * 8, b"\x00" * 8, 0, 0, self.system_id,
            )
        )

    # --- receiving --------------------------------------------------------------------

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        if target_system not in (0, self.system_id):
            return False
        return target_component is None or target_component in (0, self.component_id)

    def _recv(self) -> Any:
        """The next message; ``"handled"`` when a datagram held no whole frame (more may wait).

        Over UDP a datagram holds whole frames: it is parsed to its end before the next is read,
        and bytes left that do not complete a frame are dropped (counted ``partial_frames_dropped``),
        so garbage or a forged header cannot swallow the datagrams that follow (pymavlink's stream
        parser would keep them)."""
        conn = self._conn
        if not isinstance(conn, mavutil.mavudp):
            return conn.recv_msg()
        parser = conn.mav
        if self._datagram_open:
            msg = parser.parse_char(b"")
            if msg is not None:
                conn.post_message(msg)
                return msg
            self._datagram_open = False
            if parser.buf_len():
                parser.buf = bytearray()
                parser.buf_index = 0
                parser.expected_length = mavlink.HEADER_LEN_V1 + 2
                self.stats.inc("partial_frames_dropped")
        before = parser.total_bytes_received
        msg = conn.recv_msg()
        self._datagram_open = parser.total_bytes_received != before
        if msg is None and self._datagram_open:
            return "handled"
        return msg

    def poll(self, t_s: float) -> PollResult:
        """Handle at most one incoming message at sim time ``t_s``.

        Returns None when nothing was waiting, an :class:`IncomingSetpoint` for a
        SET_POSITION_TARGET_LOCAL_NED addressed to us (the caller decides whether to
        apply it), else ``"handled"`` (commands are acknowledged here, at once).
        """
        msg = self._recv()
        if msg is None:
            return None
        if msg == "handled":
            return "handled"
        kind = msg.get_type()
        st = self.stats
        if kind == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "signature" in reason:
                data = bytes(msg.data)
                signed = len(data) > 2 and data[0] == 0xFD and data[2] & 0x01
                st.inc("rejected_bad_signature" if signed else "rejected_unsigned")
            else:
                st.inc("bad_data")
            return "handled"
        st.inc(f"rx_{kind.lower()}")
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            if not self._for_us(msg.target_system, msg.target_component):
                st.inc("not_for_us")
                return "handled"
            sp = parse_setpoint(
                msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
                (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate,
            )
            if isinstance(sp, str):
                st.inc(f"setpoint_rejected_{sp}")
                return IncomingSetpoint(int(msg.time_boot_ms), None, sp)
            return IncomingSetpoint(int(msg.time_boot_ms), sp)
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if not self._for_us(msg.target_system, msg.target_component):
                st.inc("not_for_us")
                return "handled"
            if kind == "COMMAND_LONG":
                params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
            else:
                params = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
            result = self._command(int(msg.command), params, t_s)
            self._send_ack(int(msg.command), result, msg)
            self.send_statustexts()
            if msg.command in (MavCmd.REQUEST_AUTOPILOT_CAPABILITIES,) or (
                msg.command == MavCmd.REQUEST_MESSAGE and result == MavResult.ACCEPTED
            ):
                self._answer_request(int(params[0]) if msg.command == MavCmd.REQUEST_MESSAGE else 148)
            return "handled"
        if kind == "SET_MODE":
            if not self._for_us(msg.target_system):
                st.inc("not_for_us")
                return "handled"
            reply = self.autopilot.set_mode_message(int(msg.base_mode), int(msg.custom_mode), t_s)
            # PX4 acknowledges SET_MODE as DO_SET_MODE; ArduPilot with the message id (11).
            ack_cmd = MavCmd.DO_SET_MODE if self.autopilot.flavour == "px4" else mavlink.MAVLINK_MSG_ID_SET_MODE
            self._send_ack(int(ack_cmd), int(reply.result), msg)
            self.send_statustexts()
            return "handled"
        if kind == "ODOMETRY":
            self.last_odometry = msg
            if not all(math.isfinite(v) for v in (msg.x, msg.y, msg.z, *msg.q)):
                st.inc("odometry_nonfinite")
            return "handled"
        if kind == "VISION_POSITION_ESTIMATE":
            self.last_odometry = msg
            if not all(math.isfinite(v) for v in (msg.x, msg.y, msg.z, msg.roll, msg.pitch, msg.yaw)):
                st.inc("vision_position_nonfinite")
            return "handled"
        return "handled"

    def _command(self, cmd: int, params: list[float], t_s: float) -> int:
        if cmd == MavCmd.SET_MESSAGE_INTERVAL:
            return self._set_interval(params, t_s)
        if cmd == MavCmd.REQUEST_MESSAGE:
            mid = params[0]
            ok = math.isfinite(mid) and (int(mid) in self._streams or int(mid) == 148)
            return int(MavResult.ACCEPTED if ok else MavResult.UNSUPPORTED)
        if cmd == MavCmd.REQUEST_AUTOPILOT_CAPABILITIES:
            return int(MavResult.ACCEPTED)
        return int(self.autopilot.command(cmd, params, t_s).result)

    def _set_interval(self, params: list[float], t_s: float) -> int:
        mid, interval_us = params[0], params[1]
        if not (math.isfinite(mid) and math.isfinite(interval_us)) or int(mid) not in self._streams:
            return int(MavResult.UNSUPPORTED)
        st = self._streams[int(mid)]
        if interval_us == -1:
            st.interval_s = 0.0
        elif interval_us == 0:
            st.interval_s = DEFAULT_INTERVALS_S[int(mid)]
        elif interval_us < 1000 or interval_us > 60e6:
            return int(MavResult.DENIED)
        else:
            st.interval_s = interval_us * 1e-6
        st.next_t_s = t_s
        return int(MavResult.ACCEPTED)

    def _answer_request(self, mid: int) -> None:
        if mid == 148:
            self._send_autopilot_version()
        elif mid in self._streams:
            self._streams[mid].next_t_s = 0.0  # sent with the next telemetry call
