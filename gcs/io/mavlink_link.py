"""The MAVLink adapter of the ground station: the only gcs module that imports pymavlink.

What it does (../shared/INTERFACES.md, docs/PROTOCOL.md):

* connects with a pymavlink connection string (``udpin:127.0.0.1:14550`` listens and answers to
  the address it heard from, on a port it owns: bound without ``SO_REUSEADDR``, so a second program
  cannot share it, and a port already taken is refused with :class:`MavlinkPortInUse`; ``udpout:``,
  ``tcp:``, serial devices work as pymavlink opens them) as system 245,
  component 190 by default — not QGroundControl's 255, so both can share a MAVLink router;
* locks onto the first *autopilot* it hears (a HEARTBEAT from component MAV_COMP_ID_AUTOPILOT1
  whose autopilot field is not MAV_AUTOPILOT_INVALID, and that is not another ground station), or
  onto a configured system id, and targets every command at it; traffic of other systems and
  components that a router forwards is counted and ignored;
* :meth:`MavlinkLink.poll` reads without blocking and returns the vehicle's messages as the
  sequencer's event types (HEARTBEAT, COMMAND_ACK addressed to us, EXTENDED_SYS_STATE, STATUSTEXT);
* sends HEARTBEAT (MAV_TYPE_GCS) once per second of the *flight* clock, velocity + yaw-rate
  setpoints (SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED, type_mask 1479), COMMAND_LONG,
  and the fused pose as ODOMETRY or VISION_POSITION_ESTIMATE (NED, converted with ``gcs.wire.frames``);
* never puts a non-finite number on the wire: such a send is refused, counted and raised as
  :class:`NonFiniteValue`;
* MAVLink 2 signing with a key file (64 hex digits, or a passphrase whose SHA-256 is the key, as
  MAVProxy and ``plant_sim`` read it);
* counts everything (:attr:`MavlinkLink.counters`) and the messages received per system id, which
  the lockstep drain compares with the plant's transmit count.

No socket is opened before :meth:`MavlinkLink.open`.
"""

from __future__ import annotations

import errno
import functools
import hashlib
import math
import os
import re
import struct
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, cast

from numpy.typing import ArrayLike

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil as mavutil  # re-exported: pymavlink with MAVLink 2 selected

from gcs.core.sequencer import CommandAck, LandedState, StatusText, VehicleEvent, VehicleHeartbeat
from gcs.wire import frames
from gcs.wire.errors import EnvironmentProblem, UserFacingError
from gcs.wire.signing import guard_signing_timestamps

_mav = mavutil.mavlink

#: Velocity (vx, vy, vz) and yaw rate used; position, acceleration and yaw ignored (0x05C7).
VELOCITY_YAW_RATE_TYPE_MASK = 1479
GCS_SYSTEM_ID = 245
GCS_COMPONENT_ID = 190
# Components that are not autopilots but may send HEARTBEATs with an autopilot field set.
_NOT_VEHICLE_TYPES = frozenset({_mav.MAV_TYPE_GCS, _mav.MAV_TYPE_ONBOARD_CONTROLLER, _mav.MAV_TYPE_GIMBAL,
                                _mav.MAV_TYPE_ADSB, _mav.MAV_TYPE_CAMERA})


class MavlinkLinkError(UserFacingError, RuntimeError):
    """The link cannot be opened or used (bad connection string, port taken, unreadable key)."""


class MavlinkPortInUse(EnvironmentProblem):
    """The station's ``udpin`` port is bound by another program: the station refuses to start."""


def _udp_listen_address(connection: str) -> str | None:
    """``HOST:PORT`` of a connection string on which the station listens for UDP (``udpin:``, and
    ``udp:``, which pymavlink opens as udpin), else None."""
    for prefix in ("udpin:", "udp:"):
        if connection.startswith(prefix):
            return connection[len(prefix):]
    return None


def udp_port_taken(connection: str) -> bool:
    """Whether the UDP port a station would listen on for ``connection`` (``udpin:``/``udp:``) is held
    by another socket: the check :class:`MavlinkLink` makes when it opens, made without keeping it."""
    import socket

    listen = _udp_listen_address(connection)
    if listen is None:
        return False
    host, _, port = listen.rpartition(":")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((host, int(port)))
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
        except ValueError:  # not a port number: the config check says so
            return False
    return False


class _ExclusiveUdpIn(mavutil.mavudp):  # type: ignore[misc]  # pymavlink is untyped
    """pymavlink's ``udpin`` socket without ``SO_REUSEADDR``: the station owns its port.

    pymavlink binds ``udpin`` with ``SO_REUSEADDR``, and on Linux two UDP sockets that both set it
    share a port, the newer one taking the datagrams: a second program (another ground station, a
    script) bound to the station's port silently took the vehicle's traffic. Without the option the
    bind fails when any socket holds the port, and any later bind of the port fails while the station
    holds it (EADDRINUSE either way). Everything else is pymavlink's ``mavudp``: the socket is made
    as for ``udpout`` (unbound), then bound here and switched to the server role."""

    def __init__(self, device: str, *, source_system: int, source_component: int) -> None:
        super().__init__(device, input=False, source_system=source_system, source_component=source_component)
        host, _, port = device.rpartition(":")
        try:
            self.port.bind((host, int(port)))
        except OSError:
            self.port.close()
            raise
        self.udp_server = True
        del self.destination_addr


class NonFiniteValue(ValueError):
    """A send with a NaN or infinite field was refused; nothing went on the wire."""


def load_signing_key(path: Path) -> bytes:
    """The 32-byte MAVLink 2 secret key in ``path``: 64 hex digits, else the SHA-256 of the text."""
    try:
        text = Path(path).read_text(encoding="utf-8").strip()
    except FileNotFoundError:
        raise MavlinkLinkError(f"mavlink.signing_key: file {str(path)!r} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MavlinkLinkError(f"mavlink.signing_key: cannot read {str(path)!r} as text: {exc}") from None
    if not text:
        raise MavlinkLinkError(f"mavlink.signing_key: file {str(path)!r} is empty; it needs 64 hex digits "
                               "or a passphrase")
    if re.fullmatch(r"[0-9A-Fa-f]{64}", text):
        return bytes.fromhex(text)
    return hashlib.sha256(text.encode("utf-8")).digest()


def _finite(values: Sequence[float]) -> bool:
    return all(math.isfinite(float(v)) for v in values)


try:  # pymavlink's own CRC when installed (a dependency); without it, pymavlink's slow path is used
    from fastcrc import crc16 as _crc16

    _MCRF4XX: Any = _crc16.mcrf4xx
except ImportError:  # pragma: no cover - fastcrc is a dependency
    _MCRF4XX = None
_V2_HEADER = struct.Struct("<BBBBBBBHB")
_CRC16 = struct.Struct("<H")
_SETPOINT = _mav.MAVLink_set_position_target_local_ned_message
_ODOMETRY = _mav.MAVLink_odometry_message


@functools.lru_cache(maxsize=64)
def _odometry_covariances(pos_sigma_m: float, att_sigma_rad: float, vel_var: float) -> tuple[float, ...]:
    """ODOMETRY's pose and velocity covariance upper triangles (21 + 21 values), cached: the same
    few sigmas every time, and building them would be most of a send's cost."""
    pv, av = pos_sigma_m ** 2, att_sigma_rad ** 2
    return (*_upper_triangle_diag([pv, pv, pv, av, av, av]),
            *_upper_triangle_diag([vel_var, vel_var, vel_var, 1.0e4, 1.0e4, 1.0e4]))


def _send_fast(mav: Any, msg_id: int, crc_extra: int, payload: bytes) -> bool:
    """Frame and send a MAVLink 2 message from its packed payload as pymavlink's ``MAVLink.send``
    would (the same bytes: zero bytes trimmed off the payload's end, this link's sequence number,
    CRC-16/MCRF4XX with the message's CRC extra), at a tenth of the cost of building pymavlink's
    message object. False (nothing sent) when pymavlink must do it: signing, a send callback."""
    if _MCRF4XX is None or mav.signing.sign_outgoing or mav.send_callback is not None:
        return False
    plen = len(payload)
    while plen > 1 and payload[plen - 1] == 0:
        plen -= 1
    frame = _V2_HEADER.pack(0xFD, plen, 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, msg_id & 0xFFFF,
                            msg_id >> 16) + payload[:plen]
    crc = _MCRF4XX(bytes((crc_extra,)), _MCRF4XX(memoryview(frame)[1:]))
    frame += _CRC16.pack(crc)
    mav.file.write(frame)
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(frame)
    return True


class MavlinkLink:
    """A MAVLink 2 link to one vehicle. Use as a context manager or call :meth:`open`/:meth:`close`.

    ``target_system``: command this system id only (``None``: the first autopilot heard).
    ``signing_key``: 32-byte secret; outgoing messages are signed, unsigned incoming ones rejected
    unless ``accept_unsigned`` is set.
    """

    def __init__(self, connection: str, *, source_system: int = GCS_SYSTEM_ID,
                 source_component: int = GCS_COMPONENT_ID, target_system: int | None = None,
                 signing_key: bytes | None = None, accept_unsigned: bool = False,
                 heartbeat_period_s: float = 1.0) -> None:
        if signing_key is not None and len(signing_key) != 32:
            raise MavlinkLinkError(f"a MAVLink 2 signing key has 32 bytes, not {len(signing_key)}")
        self.connection = connection
        self.source_system = source_system
        self.source_component = source_component
        self.target_system = target_system
        self._fixed_target = target_system is not None
        self.target_component = _mav.MAV_COMP_ID_AUTOPILOT1
        self.autopilot: int | None = None
        self.signing_key = signing_key
        self.accept_unsigned = accept_unsigned
        self.heartbeat_period_s = heartbeat_period_s
        self.counters: dict[str, int] = {}
        self._rx_by_sysid: dict[int, int] = {}
        self._conn: Any = None
        self._udp = False
        self._datagram_open = False
        self._next_heartbeat_s: float | None = None

    # --- lifecycle -------------------------------------------------------------------------------

    def open(self) -> MavlinkLink:
        if self._conn is not None:
            return self
        try:
            listen = _udp_listen_address(self.connection)
            if listen is not None:
                conn = _ExclusiveUdpIn(listen, source_system=self.source_system,
                                       source_component=self.source_component)
            else:
                conn = mavutil.mavlink_connection(self.connection, source_system=self.source_system,
                                                  source_component=self.source_component, autoreconnect=True)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                host, port = self.connection.split(":", 1)[1].rsplit(":", 1)
                raise MavlinkPortInUse(
                    f"the MAVLink port {host}:{port} ({self.connection}) is in use by another program (another "
                    f"gcs fly, QGroundControl, MAVProxy?): stop it, or give this flight another port with "
                    f"--mavlink udpin:{host}:PORT (and the vehicle or router the same)") from None
            raise MavlinkLinkError(f"cannot open the MAVLink connection {self.connection!r}: "
                                   f"{exc.strerror or exc}") from None
        except ValueError as exc:
            raise MavlinkLinkError(f"cannot open the MAVLink connection {self.connection!r}: {exc}") from None
        if self.signing_key is not None:
            allow = (lambda _mav_obj, _msg_id: True) if self.accept_unsigned else None
            conn.setup_signing(self.signing_key, sign_outgoing=True, allow_unsigned_callback=allow)
            guard_signing_timestamps(conn.mav)
        self._conn = conn
        self._udp = isinstance(conn, mavutil.mavudp)
        self._datagram_open = False
        return self

    def close(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            finally:
                self._conn = None

    def __enter__(self) -> MavlinkLink:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._conn is not None

    @property
    def vehicle_found(self) -> bool:
        return self.target_system is not None and self.autopilot is not None

    # --- receiving -------------------------------------------------------------------------------

    def rx_count(self, sysid: int | None = None) -> int:
        """Messages received from system ``sysid`` (default: the vehicle) since :meth:`open`."""
        sid = self.target_system if sysid is None else sysid
        return self._rx_by_sysid.get(sid, 0) if sid is not None else 0

    def wait_readable(self, timeout_s: float) -> None:
        """Block until the link has data or ``timeout_s`` (wall) passes."""
        conn = self._require()
        try:
            conn.select(timeout_s)
        except (OSError, ValueError):
            time.sleep(min(timeout_s, 0.001))

    def quiet_fileno(self) -> int | None:
        """The UDP socket's descriptor when nothing is half-read: a poller that sees it unreadable
        may skip :meth:`poll` (a fleet polls 50 links a tick; most have nothing). None: always poll
        (not UDP, not open, or frames of the last datagram still to parse)."""
        conn = self._conn
        if conn is None or not self._udp or self._datagram_open:
            return None
        try:
            fd: int = conn.port.fileno()
        except (AttributeError, OSError, ValueError):
            return None
        return fd

    def poll(self, max_messages: int = 10_000) -> list[VehicleEvent]:
        """Read every message waiting, without blocking; return the vehicle's as events."""
        conn = self._require()
        events: list[VehicleEvent] = []
        for _ in range(max_messages):
            try:
                msg, more = self._recv_udp(conn) if self._udp else (conn.recv_msg(), False)
            except (OSError, ValueError) as exc:  # a closed socket, or pymavlink giving up on bytes
                self._count("rx_errors")
                del exc
                break
            if msg is None:
                if more:  # a datagram without a whole frame: read on
                    continue
                break
            ev = self._absorb(msg)
            if ev is not None:
                events.append(ev)
        return events

    def _absorb(self, msg: Any) -> VehicleEvent | None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self._count("rx_bad_data")
            return None
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        self._rx_by_sysid[src_sys] = self._rx_by_sysid.get(src_sys, 0) + 1
        self._count("rx_messages")
        if mtype == "HEARTBEAT":
            if self.target_system is None or (self._fixed_target and self.autopilot is None
                                               and src_sys == self.target_system):
                if self._is_autopilot(msg, src_comp):
                    self.target_system, self.target_component = src_sys, src_comp
                    self.autopilot = int(msg.autopilot)
        if src_sys != self.target_system or src_comp != self.target_component:
            self._count("rx_ignored_other_source")
            return None
        if mtype == "HEARTBEAT":
            self._count("rx_heartbeat")
            return VehicleHeartbeat(int(msg.autopilot), int(msg.type), int(msg.base_mode), int(msg.custom_mode),
                                    int(msg.system_status))
        if mtype == "COMMAND_ACK":
            target = int(getattr(msg, "target_system", 0) or 0)
            if target not in (0, self.source_system):
                # An acknowledgement for another ground station (e.g. QGC) that a router forwarded.
                self._count("rx_ack_for_other_gcs")
                return None
            self._count("rx_command_ack")
            return CommandAck(int(msg.command), int(msg.result))
        if mtype == "EXTENDED_SYS_STATE":
            return LandedState(int(msg.landed_state))
        if mtype == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
            return StatusText(int(msg.severity), text.rstrip("\x00"))
        return None

    def _recv_udp(self, conn: Any) -> tuple[Any, bool]:
        """One message over UDP: ``(message or None, whether a datagram was read)``.

        Every datagram holds whole MAVLink frames, so it is parsed to its end before the next is
        read, and bytes left that do not complete a frame (garbage, or a forged header such as
        ``fd ff`` claiming a 255-byte payload) are dropped (counted ``rx_partial_frames_dropped``).
        pymavlink's stream parser keeps them and lets them swallow the datagrams that follow: one
        22-byte datagram, repeated, would hide every heartbeat of the vehicle."""
        parser = conn.mav
        if self._datagram_open:
            msg = parser.parse_char(b"")  # another frame of the datagram read last
            if msg is not None:
                conn.post_message(msg)
                return msg, True
            self._datagram_open = False
            if parser.buf_len():
                parser.buf = bytearray()
                parser.buf_index = 0
                parser.expected_length = _mav.HEADER_LEN_V1 + 2
                self._count("rx_partial_frames_dropped")
        before = parser.total_bytes_received
        msg = conn.recv_msg()
        read = parser.total_bytes_received != before
        self._datagram_open = read
        return msg, read

    @staticmethod
    def _is_autopilot(msg: Any, src_comp: int) -> bool:
        return (src_comp == _mav.MAV_COMP_ID_AUTOPILOT1 and int(msg.autopilot) != _mav.MAV_AUTOPILOT_INVALID
                and int(msg.type) not in _NOT_VEHICLE_TYPES)

    # --- sending ---------------------------------------------------------------------------------

    def maybe_send_heartbeat(self, now_s: float) -> bool:
        """Send HEARTBEAT if one is due at flight-clock time ``now_s`` (1 Hz); True if sent."""
        if self._next_heartbeat_s is not None and now_s < self._next_heartbeat_s:
            return False
        self.send_heartbeat()
        # Schedule on the period grid so that the rate holds whatever the tick spacing is.
        nxt = (self._next_heartbeat_s or now_s) + self.heartbeat_period_s
        self._next_heartbeat_s = nxt if nxt > now_s else now_s + self.heartbeat_period_s
        return True

    def send_heartbeat(self) -> None:
        conn = self._require()
        conn.mav.heartbeat_send(_mav.MAV_TYPE_GCS, _mav.MAV_AUTOPILOT_INVALID, 0, 0, _mav.MAV_STATE_ACTIVE)
        self._count("tx_heartbeat")

    def send_velocity_ned(self, time_boot_ms: int, vel_ned_mps: Sequence[float], yaw_rate_ned_radps: float) -> None:
        """SET_POSITION_TARGET_LOCAL_NED with velocity (north, east, down; m/s) and yaw rate (NED, rad/s:
        positive turns clockwise seen from above). Raises :class:`NonFiniteValue` (and sends nothing) if a
        value is not finite."""
        vn, ve, vd = (float(v) for v in vel_ned_mps)
        if not _finite((vn, ve, vd, yaw_rate_ned_radps)):
            self._count("tx_refused_nonfinite")
            raise NonFiniteValue(f"velocity setpoint ({vn}, {ve}, {vd}) m/s, yaw rate {yaw_rate_ned_radps} "
                                 "rad/s is not finite; not sent")
        conn = self._require()
        ms = int(time_boot_ms) & 0xFFFFFFFF
        rate = float(yaw_rate_ned_radps)
        # The payload in wire order (SET_POSITION_TARGET_LOCAL_NED's own packer).
        payload = _SETPOINT.unpacker.pack(ms, 0.0, 0.0, 0.0, vn, ve, vd, 0.0, 0.0, 0.0, 0.0, rate,
                                          VELOCITY_YAW_RATE_TYPE_MASK, self.target_system or 0,
                                          self.target_component, _mav.MAV_FRAME_LOCAL_NED)
        if not _send_fast(conn.mav, _SETPOINT.id, _SETPOINT.crc_extra, payload):
            conn.mav.set_position_target_local_ned_send(
                ms, self.target_system or 0, self.target_component, _mav.MAV_FRAME_LOCAL_NED,
                VELOCITY_YAW_RATE_TYPE_MASK, 0.0, 0.0, 0.0, vn, ve, vd, 0.0, 0.0, 0.0, 0.0, rate)
        self._count("tx_setpoint")

    def send_command_long(self, command: int, params: Sequence[float], confirmation: int = 0) -> None:
        """COMMAND_LONG to the vehicle; ``params`` are param1..7 (missing ones are 0)."""
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError(f"COMMAND_LONG takes 7 params, got {len(params)}")
        if not _finite(p):
            self._count("tx_refused_nonfinite")
            raise NonFiniteValue(f"command {command} params {p} are not all finite; not sent")
        conn = self._require()
        conn.mav.command_long_send(self.target_system or 0, self.target_component, int(command),
                                   int(confirmation) & 0xFF, *p)
        self._count("tx_command")

    def send_odometry(self, time_usec: int, pos_enu_m: ArrayLike, quat_enu_xyzw: ArrayLike,
                      vel_enu_mps: ArrayLike | None = None, pos_sigma_m: float = 0.001,
                      att_sigma_rad: float = 0.01, reset_counter: int = 0) -> None:
        """ODOMETRY (MAV_FRAME_LOCAL_NED pose of the MAV_FRAME_BODY_FRD body) from an ENU/FLU pose.

        ``quat_enu_xyzw`` is (x, y, z, w), body FLU -> world ENU; MAVLink's ``q`` is (w, x, y, z) of
        body FRD -> world NED. ``vel_enu_mps`` (world frame, m/s) is sent in the body frame as
        ODOMETRY defines it; when unknown it is sent as zero with a large variance (1e4 m^2/s^2)
        rather than NaN, because no NaN goes on the wire."""
        if vel_enu_mps is None:
            self._send_odometry_still(int(time_usec), pos_enu_m, quat_enu_xyzw, float(pos_sigma_m),
                                      float(att_sigma_rad), int(reset_counter))
            return
        pos_ned = frames.enu_to_ned(pos_enu_m)
        q_ned = frames.quat_enu_flu_to_ned_frd(quat_enu_xyzw)
        if vel_enu_mps is not None:
            r_world_from_body = frames.quat_to_matrix(q_ned)
            vel_body_frd = [float(v) for v in r_world_from_body.T @ frames.enu_to_ned(vel_enu_mps)]
            vel_var = (0.05) ** 2
        else:
            vel_body_frd = [0.0, 0.0, 0.0]
            vel_var = 1.0e4
        values = [*pos_ned, *q_ned, *vel_body_frd]
        if not _finite(values):
            self._count("tx_refused_nonfinite")
            raise NonFiniteValue("odometry pose is not finite; not sent")
        pv, av = pos_sigma_m ** 2, att_sigma_rad ** 2
        pose_cov = _upper_triangle_diag([pv, pv, pv, av, av, av])
        vel_cov = _upper_triangle_diag([vel_var, vel_var, vel_var, 1.0e4, 1.0e4, 1.0e4])
        conn = self._require()
        conn.mav.odometry_send(
            int(time_usec), _mav.MAV_FRAME_LOCAL_NED, _mav.MAV_FRAME_BODY_FRD,
            float(pos_ned[0]), float(pos_ned[1]), float(pos_ned[2]),
            [float(q_ned[3]), float(q_ned[0]), float(q_ned[1]), float(q_ned[2])],
            float(vel_body_frd[0]), float(vel_body_frd[1]), float(vel_body_frd[2]), 0.0, 0.0, 0.0,
            pose_cov, vel_cov, int(reset_counter) & 0xFF, _mav.MAV_ESTIMATOR_TYPE_VISION, 100)
        self._count("tx_odometry")

    def _send_odometry_still(self, time_usec: int, pos_enu_m: ArrayLike, quat_enu_xyzw: ArrayLike,
                             pos_sigma_m: float, att_sigma_rad: float, reset_counter: int) -> None:
        """:meth:`send_odometry` without a velocity (the flight's case, at 30-50 Hz per vehicle), in
        plain floats and packed directly: about a tenth of the cost of pymavlink's message object,
        which matters for a fleet."""
        px, py, pz = (float(v) for v in cast(Sequence[float], pos_enu_m))
        qx, qy, qz, qw = (float(v) for v in cast(Sequence[float], quat_enu_xyzw))
        n, e, d = frames.enu_to_ned_floats(px, py, pz)
        x, y, z, w = frames.quat_enu_flu_to_ned_frd_floats(qx, qy, qz, qw)
        if not _finite((n, e, d, x, y, z, w)):
            self._count("tx_refused_nonfinite")
            raise NonFiniteValue("odometry pose is not finite; not sent")
        conn = self._require()
        cov = _odometry_covariances(pos_sigma_m, att_sigma_rad, 1.0e4)
        payload = _ODOMETRY.unpacker.pack(
            time_usec, n, e, d, w, x, y, z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, *cov,
            _mav.MAV_FRAME_LOCAL_NED, _mav.MAV_FRAME_BODY_FRD, reset_counter & 0xFF, _mav.MAV_ESTIMATOR_TYPE_VISION, 100)
        if not _send_fast(conn.mav, _ODOMETRY.id, _ODOMETRY.crc_extra, payload):
            conn.mav.odometry_send(
                time_usec, _mav.MAV_FRAME_LOCAL_NED, _mav.MAV_FRAME_BODY_FRD, n, e, d, [w, x, y, z],
                0.0, 0.0, 0.0, 0.0, 0.0, 0.0, list(cov[:21]), list(cov[21:]), reset_counter & 0xFF,
                _mav.MAV_ESTIMATOR_TYPE_VISION, 100)
        self._count("tx_odometry")

    def send_vision_position_estimate(self, time_usec: int, pos_enu_m: ArrayLike,
                                      quat_enu_xyzw: ArrayLike, pos_sigma_m: float = 0.001,
                                      att_sigma_rad: float = 0.01, reset_counter: int = 0) -> None:
        """VISION_POSITION_ESTIMATE: NED position (m) and NED/FRD roll, pitch, yaw (rad) from an ENU/FLU pose."""
        pos_ned = frames.enu_to_ned(pos_enu_m)
        roll, pitch, yaw = frames.quat_to_euler(frames.quat_enu_flu_to_ned_frd(quat_enu_xyzw))
        values = [*pos_ned, roll, pitch, yaw]
        if not _finite(values):
            self._count("tx_refused_nonfinite")
            raise NonFiniteValue("vision position estimate is not finite; not sent")
        pv, av = pos_sigma_m ** 2, att_sigma_rad ** 2
        conn = self._require()
        conn.mav.vision_position_estimate_send(
            int(time_usec), float(pos_ned[0]), float(pos_ned[1]), float(pos_ned[2]), roll, pitch, yaw,
            _upper_triangle_diag([pv, pv, pv, av, av, av]), int(reset_counter) & 0xFF)
        self._count("tx_vision_position_estimate")

    # --- helpers ---------------------------------------------------------------------------------

    def _require(self) -> Any:
        if self._conn is None:
            raise MavlinkLinkError("the MAVLink link is not open (call open() first)")
        return self._conn

    def _count(self, name: str) -> None:
        self.counters[name] = self.counters.get(name, 0) + 1


def _upper_triangle_diag(diag: Sequence[float]) -> list[float]:
    """A 6x6 covariance with ``diag`` on its diagonal as MAVLink's 21-element row-major upper triangle."""
    return list(_upper_triangle_cached(tuple(float(v) for v in diag)))


@functools.lru_cache(maxsize=32)
def _upper_triangle_cached(diag: tuple[float, ...]) -> tuple[float, ...]:
    # The odometry covariances are the same every message (fixed sigmas): built once.
    out: list[float] = []
    for i in range(6):
        for j in range(i, 6):
            out.append(diag[i] if i == j else 0.0)
    return tuple(out)
