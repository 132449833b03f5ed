"""Benchmark 2: pipeline latency, a pose published on Zenoh -> the SET_POSITION_TARGET datagram on the
wire, at 120 Hz real time, for 1, 10 and 50 vehicles, measured from outside the ground station process.

**1 vehicle, real plant.** The station: ``gcs fly`` (mocap loop mode, hover) as its own process,
flying ``plant_sim`` in real time. This process sits between them and is the only clock that
matters:

* the plant publishes its mocap poses on a private key; this process re-publishes each one on
  the key ``gcs fly`` subscribes to, noting the time of the put (the pose "published");
* the plant's MAVLink goes through a UDP proxy here; every SET_POSITION_TARGET_LOCAL_NED the
  station sends is timestamped on arrival (the setpoint "on the wire") and forwarded.

Each setpoint is matched to the newest pose put before it (``gcs fly`` ticks once per new pose
and sends one setpoint per tick); a setpoint with no new pose since the previous one (a fallback
tick) is left out. The floor is measured the same way with the bare transports
(:func:`benchmarks.transport.paced`: the echo peer answers every pose with one setpoint), and
the station's own overhead is the difference (and the ratio) of the two.

**N vehicles, stand-in.** The plant cannot simulate 10 or 50 vehicles in real time on 2 cores, so
this process stands in for them (:class:`StandInFleet`, one thread): N scripted PX4-like vehicles
on real MAVLink 2 over UDP (:class:`StandInVehicle`: heartbeat and EXTENDED_SYS_STATE at 10 Hz,
every command acknowledged, disarmed shortly after LAND), each held still at its hover pose, and
N PoseStamped streams at 120 Hz on ``vrpn_mocap/<name>/pose``. The station is one ``gcs fly``
process with a ``[[vehicle]]`` configuration (one MAVLink port per vehicle). Each put is stamped
just before it (CLOCK_REALTIME) and each setpoint datagram by the kernel as it reaches our socket
(``SO_TIMESTAMPNS``, the same clock), so this process's own scheduling does not lengthen the
figures. Latencies count over the window in which every vehicle tracks. The floor for N is the
same streams answered by the echo peer (one subscriber per vehicle), measured by the same code.
(quick mode: N = 1 and 3 instead of 1, 10 and 50.)
"""

from __future__ import annotations

import bisect
import json
import math
import re
import select
import selectors
import socket
import struct
import subprocess
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks import transport
from benchmarks.common import (
    REPO_ROOT,
    BenchContext,
    BenchError,
    BenchResult,
    Helper,
    Target,
    percentile,
    proc_cpu_s,
)
from benchmarks.peers import (
    COMMAND_LONG,
    SET_POSITION_TARGET_LOCAL_NED,
    mavlink2_msgid,
    setpoint_time_boot_ms,
)
from gcs.wire.ports import free_port

NAME = "pipeline"
TITLE = "pose on Zenoh -> setpoint on the wire, 120 Hz real time, 1, 10 and 50 vehicles"
RATE_HZ = 120.0
VEHICLE = "drone1"
STATION_KEY = f"vrpn_mocap/{VEHICLE}/pose"
RAW_KEY = f"bench/raw/{VEHICLE}/pose"


def match_latencies(pose_times: list[float], setpoint_times: list[float], skip_s: float) -> tuple[list[float], int]:
    """Latency of each setpoint after the newest pose before it (s); also the count left out (no new pose)."""
    out: list[float] = []
    skipped = 0
    last_j = -1
    start = (setpoint_times[0] + skip_s) if setpoint_times else 0.0
    for t in setpoint_times:
        j = bisect.bisect_right(pose_times, t) - 1
        if j < 0 or j == last_j:
            skipped += 1
            continue
        last_j = j
        if t >= start:
            out.append(t - pose_times[j])
    return out, skipped


def station_run(ctx: BenchContext, track_s: float, tag: str) -> dict[str, Any]:
    """One real-time ``gcs fly`` hover against ``plant_sim``, observed from here."""
    import zenoh

    from gcs.wire.zenoh_conf import as_options, open_session
    from plant_sim.config import make_config, to_toml

    zport = free_port("tcp")
    gcs_port, plant_side = free_port("udp"), free_port("udp")
    endpoint = f"tcp/127.0.0.1:{zport}"
    pose_times: list[float] = []
    sp_times: list[float] = []
    s_plant = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s_plant.bind(("127.0.0.1", plant_side))
    s_gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s_gcs.bind(("127.0.0.1", 0))
    session = open_session(as_options(listen=[endpoint]))
    gcs_proc: subprocess.Popen[str] | None = None
    record = ctx.work_dir / f"station-{tag}"
    try:
        pub = session.declare_publisher(STATION_KEY, congestion_control=zenoh.CongestionControl.BLOCK, express=True)

        def relay(sample: Any) -> None:
            payload = sample.payload.to_bytes()
            pose_times.append(time.monotonic())
            pub.put(payload)

        sub = session.declare_subscriber(RAW_KEY, zenoh.handlers.Callback(relay, indirect=False))
        plant_cfg = make_config({"vehicle": VEHICLE, "autopilot": "px4", "lockstep": False, "rate_hz": RATE_HZ,
                                 "mavlink": f"udpout:127.0.0.1:{plant_side}", "zenoh_listen": [],
                                 "zenoh_connect": [endpoint], "sources": [{"key": RAW_KEY}], "seed": 0})
        cfg_path = ctx.work_dir / f"plant-{tag}.toml"
        cfg_path.write_text(to_toml(plant_cfg), encoding="utf-8")
        with Helper([ctx.python, "-m", "plant_sim", "--config", str(cfg_path)], "plant ready", ctx,
                    name=f"plant-{tag}"):
            cmd = [ctx.python, "-m", "gcs", "fly", "--controller", "hodfc", "--traj", "hover",
                   "--duration", f"{track_s:g}", "--mavlink", f"udpin:127.0.0.1:{gcs_port}",
                   "--zenoh-connect", endpoint, "--mocap-key", STATION_KEY, "--viewer", "none",
                   "--record", str(record), "--disturb-endpoint", "none", "--quiet"]
            gcs_proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True, env=ctx.env())
            plant_addr = None
            deadline = time.monotonic() + track_s + 180.0
            while gcs_proc.poll() is None:
                if time.monotonic() > deadline:
                    raise BenchError("gcs fly did not finish its hover in time")
                ready, _, _ = select.select([s_plant, s_gcs], [], [], 0.05)
                for s in ready:
                    if s is s_gcs:
                        data = s_gcs.recv(4096)
                        if mavlink2_msgid(data) == SET_POSITION_TARGET_LOCAL_NED:
                            sp_times.append(time.monotonic())
                        if plant_addr is not None:
                            s_plant.sendto(data, plant_addr)
                    else:
                        data, plant_addr = s_plant.recvfrom(4096)
                        s_gcs.sendto(data, ("127.0.0.1", gcs_port))
            out, err = gcs_proc.communicate(timeout=30)
            if gcs_proc.returncode != 0:
                raise BenchError(f"gcs fly exited {gcs_proc.returncode}: {err.strip()[-400:]}")
        sub.undeclare()
        pub.undeclare()
    finally:
        if gcs_proc is not None and gcs_proc.poll() is None:
            gcs_proc.kill()
            gcs_proc.communicate(timeout=10)
        session.close()
        s_plant.close()
        s_gcs.close()
    lat, skipped = match_latencies(sorted(pose_times), sp_times, skip_s=1.0)
    inside = json.loads((record / "metrics.json").read_text(encoding="utf-8"))["loop"]
    return {"latency_s": lat, "skipped": skipped, "poses": len(pose_times), "setpoints": len(sp_times),
            "inside_ms": inside.get("latency_ms", {}), "overruns": inside.get("overruns", 0)}


# --- many vehicles: the stand-in fleet --------------------------------------------------------------

#: Linux's SO_TIMESTAMPNS / SCM_TIMESTAMPNS (the same number; Python's socket module does not name it):
#: the kernel stamps each datagram with CLOCK_REALTIME as it is queued on our socket.
SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("qq")
#: The mocap clock of the stand-in's poses (a lab's clock, far from ours), s.
MOCAP_STAMP0_S = 1.7e9
#: The stand-in vehicles' HEARTBEAT and EXTENDED_SYS_STATE rate, Hz (PX4's to a ground station).
STANDIN_TELEMETRY_HZ = 10.0
#: How long after MAV_CMD_NAV_LAND a stand-in vehicle disarms (it "lands" where it is), s.
STANDIN_DISARM_AFTER_LAND_S = 0.3
_PX4_LOITER = 4 << 16 | 3 << 24
_PX4_LAND = 4 << 16 | 6 << 24
_PHASE_RE = re.compile(r"^\[(?P<name>[A-Za-z0-9_\-]+)\].*?\b(?P<old>[a-z_]+) -> (?P<new>[a-z_]+)\b")


class _DatagramOut:
    """pymavlink's ``file`` for one stand-in vehicle: every packed message is one datagram to the station."""

    def __init__(self, sock: socket.socket, addr: tuple[str, int]) -> None:
        self.sock = sock
        self.addr = addr
        self.errors = 0

    def write(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.addr)
        except OSError:  # the station is not listening yet (or any more): a vehicle keeps beating
            self.errors += 1


class StandInVehicle:
    """One scripted PX4-like vehicle on real MAVLink 2 over UDP, held still at ``pos_enu_m``.

    It sends HEARTBEAT (MAV_AUTOPILOT_PX4, its mode and armed flag) and EXTENDED_SYS_STATE at
    :data:`STANDIN_TELEMETRY_HZ` to ``station_port`` on 127.0.0.1, accepts every COMMAND_LONG with
    a COMMAND_ACK (DO_SET_MODE sets the PX4 custom mode, ARM_DISARM arms, NAV_LAND switches to
    AUTO.LAND and disarms :data:`STANDIN_DISARM_AFTER_LAND_S` later) and stamps every
    SET_POSITION_TARGET_LOCAL_NED it receives with the kernel's receive time (CLOCK_REALTIME ns)
    and its ``time_boot_ms``, read from the raw bytes (only COMMAND_LONG goes through pymavlink's
    parser).
    ``pos_enu_m`` (ENU m) and ``quat_xyzw`` (ENU, order x, y, z, w) are the pose its mocap stream reports.
    """

    def __init__(self, name: str, station_port: int, pos_enu_m: tuple[float, float, float],
                 quat_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)) -> None:
        self.name = name
        self.key = f"vrpn_mocap/{name}/pose"
        self.station_port = station_port
        self.pos_enu_m = pos_enu_m
        self.quat_xyzw = quat_xyzw
        self.sock: socket.socket | None = None
        self.kernel_stamps = False
        self.armed = False
        self.mode = _PX4_LOITER
        self.disarm_at_mono: float | None = None
        self.next_telemetry_mono = 0.0
        #: CLOCK_REALTIME ns just before the put of each pose, by pose tick (1, 2, ...).
        self.put_ns: dict[int, int] = {}
        #: Every SET_POSITION_TARGET_LOCAL_NED received: (kernel receive stamp, CLOCK_REALTIME ns; time_boot_ms).
        self.setpoints: list[tuple[int, int]] = []
        self.commands: list[int] = []
        self.bad_datagrams = 0
        self._mav: Any = None
        self._m: Any = None
        self._out: _DatagramOut | None = None

    @property
    def port(self) -> int:
        assert self.sock is not None
        return int(self.sock.getsockname()[1])

    def open(self) -> None:
        from gcs.io.mavlink_link import mavutil

        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            self.kernel_stamps = True
        except OSError:  # not Linux: stamp on reading instead (later by our own scheduling delay)
            self.kernel_stamps = False
        self.sock = sock
        self._m = mavutil.mavlink
        self._out = _DatagramOut(sock, ("127.0.0.1", self.station_port))
        self._mav = mavutil.mavlink.MAVLink(self._out, srcSystem=1, srcComponent=1)

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()

    def telemetry(self, now_mono: float) -> None:
        """HEARTBEAT + EXTENDED_SYS_STATE, and the disarm that follows a LAND."""
        m = self._m
        if self.disarm_at_mono is not None and now_mono >= self.disarm_at_mono:
            self.armed, self.disarm_at_mono = False, None
        base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (m.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        self._mav.heartbeat_send(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, base, self.mode, m.MAV_STATE_ACTIVE)
        self._mav.extended_sys_state_send(
            0, m.MAV_LANDED_STATE_IN_AIR if self.armed else m.MAV_LANDED_STATE_ON_GROUND)

    def drain(self, now_mono: float) -> None:
        """Read every datagram waiting on the socket."""
        assert self.sock is not None
        while True:
            try:
                data, anc, _flags, _addr = self.sock.recvmsg(4096, socket.CMSG_SPACE(_TIMESPEC.size))
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable reported on a later read
                self.bad_datagrams += 1
                continue
            stamp_ns = None
            for level, kind, payload in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack_from(payload)
                    stamp_ns = sec * 1_000_000_000 + nsec
            if stamp_ns is None:
                stamp_ns = time.time_ns()
            msgid = mavlink2_msgid(data)
            if msgid == SET_POSITION_TARGET_LOCAL_NED:
                ms = setpoint_time_boot_ms(data)
                if ms is None:
                    self.bad_datagrams += 1
                else:
                    self.setpoints.append((stamp_ns, ms))
            elif msgid == COMMAND_LONG:
                self._command(data, now_mono)

    def _command(self, data: bytes, now_mono: float) -> None:
        m = self._m
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:  # pymavlink raises its own error types for a bad frame
            self.bad_datagrams += 1
            return
        for msg in msgs:
            if msg.get_type() != "COMMAND_LONG":
                continue
            self.commands.append(int(msg.command))
            if msg.command == m.MAV_CMD_DO_SET_MODE:
                self.mode = int(msg.param2) << 16 | int(msg.param3) << 24
            elif msg.command == m.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = msg.param1 == 1.0
            elif msg.command == m.MAV_CMD_NAV_LAND:
                self.mode = _PX4_LAND
                self.disarm_at_mono = now_mono + STANDIN_DISARM_AFTER_LAND_S
            self._mav.command_ack_send(msg.command, m.MAV_RESULT_ACCEPTED, 0, 0, msg.get_srcSystem(),
                                       msg.get_srcComponent())


class StandInFleet:
    """N stand-in vehicles and their N mocap streams, all served by one thread of the measuring process.

    :meth:`run` paces the poses at ``rate_hz`` on a fixed grid of the monotonic clock (slot ``k``
    due at the first run's start + (k - 1) / rate; slots that fall a whole period behind are
    counted in ``late_ticks`` and skipped, never burst): slot ``k`` puts one PoseStamped per vehicle
    on ``vrpn_mocap/<name>/pose`` stamped :func:`tick_stamp_s` (a mocap clock of its own that keeps
    pace with the grid), noting CLOCK_REALTIME (ns) just before each put. Between ticks it
    reads the vehicles' sockets and sends their telemetry (if ``telemetry``). One thread, so that no
    lock or GIL hand-over sits between a pose and its time stamp; setpoints carry the kernel's
    receive stamp, so a late read here does not lengthen them.
    """

    def __init__(self, vehicles: Sequence[StandInVehicle], endpoint: str, *, rate_hz: float = RATE_HZ,
                 telemetry: bool = True) -> None:
        self.vehicles = list(vehicles)
        self.endpoint = endpoint
        self.rate_hz = rate_hz
        self.telemetry = telemetry
        self.ticks = 0
        self.late_ticks = 0
        #: Pose tick by its stamp in whole ms mod 2**32 (what the echo peer answers in time_boot_ms).
        self.tick_of_ms: dict[int, int] = {}
        self._origin: float | None = None
        self._last_slot = 0
        self._session: Any = None
        self._pubs: list[Any] = []
        self._sel: selectors.BaseSelector | None = None

    def __enter__(self) -> StandInFleet:
        import zenoh

        from gcs.wire.zenoh_conf import as_options, open_session

        try:
            for v in self.vehicles:
                v.open()
            self._sel = selectors.DefaultSelector()
            for v in self.vehicles:
                assert v.sock is not None
                self._sel.register(v.sock, selectors.EVENT_READ, v)
            self._session = open_session(as_options(listen=[self.endpoint]))
            # As the plant publishes: reliable, blocking, unbatched.
            self._pubs = [self._session.declare_publisher(v.key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                          express=True) for v in self.vehicles]
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for pub in self._pubs:
            try:
                pub.undeclare()
            except Exception:  # the session is closing anyway
                pass
        self._pubs = []
        if self._session is not None:
            self._session.close()
            self._session = None
        if self._sel is not None:
            self._sel.close()
            self._sel = None
        for v in self.vehicles:
            v.close()

    @property
    def kernel_stamps(self) -> bool:
        return all(v.kernel_stamps for v in self.vehicles)

    def clear(self) -> None:
        """Forget the stamps so far (after a warm-up)."""
        for v in self.vehicles:
            v.put_ns.clear()
            v.setpoints.clear()

    def run(self, done: Callable[[], bool], timeout_s: float, *, every_100ms: Callable[[], None] | None = None
            ) -> bool:
        """Serve until ``done()`` (checked every loop) or ``timeout_s`` of wall time; whether ``done()``.
        ``every_100ms`` is called about every 0.1 s between ticks (e.g. to sample a process's CPU time)."""
        from gcs.wire.cdr import encode_pose_stamped

        assert self._sel is not None
        period = 1.0 / self.rate_hz
        telemetry_period = 1.0 / STANDIN_TELEMETRY_HZ
        n = len(self.vehicles)
        start = time.monotonic()
        for i, v in enumerate(self.vehicles):  # spread the vehicles' telemetry over its period
            v.next_telemetry_mono = start + telemetry_period * i / n
        if self._origin is None:
            self._origin = start
        origin = self._origin
        # Slot k is due at origin + (k - 1) * period and carries that time as its stamp (a camera's
        # capture clock): a skipped slot leaves a gap in the stamps rather than slowing their clock.
        next_slot = max(self._last_slot + 1, int((start - origin) / period) + 1)
        next_pose = origin + (next_slot - 1) * period
        next_hook = start
        deadline = start + timeout_s
        while not done():
            now = time.monotonic()
            if now > deadline:
                return False
            if every_100ms is not None and now >= next_hook:
                every_100ms()
                next_hook = now + 0.1
            if now >= next_pose:
                self.ticks += 1
                k = self._last_slot = next_slot
                stamp_s = tick_stamp_s(k, self.rate_hz)
                self.tick_of_ms[stamp_ms(stamp_s)] = k
                for v, pub in zip(self.vehicles, self._pubs, strict=True):
                    payload = encode_pose_stamped(stamp_s, v.pos_enu_m, v.quat_xyzw)
                    v.put_ns[k] = time.time_ns()
                    pub.put(payload)
                now = time.monotonic()
                next_slot = k + 1
                current = int((now - origin) / period) + 1  # the latest slot that is due
                if current > next_slot:  # a whole period behind: skip ahead rather than burst
                    self.late_ticks += current - next_slot
                    next_slot = current
                next_pose = origin + (next_slot - 1) * period
            wake = next_pose
            if self.telemetry:
                for v in self.vehicles:
                    if now >= v.next_telemetry_mono:
                        v.telemetry(now)
                        v.next_telemetry_mono += telemetry_period
                    wake = min(wake, v.next_telemetry_mono)
            for key, _ in self._sel.select(max(0.0, wake - time.monotonic())):
                key.data.drain(time.monotonic())
        return True


def grid_offsets(n: int, *, half_width_m: float = 2.5, max_spacing_m: float = 1.0) -> list[tuple[float, float]]:
    """``n`` (x, y) offsets (ENU m) on a centred square grid inside ``±half_width_m``, at most
    ``max_spacing_m`` apart: the stand-in fleet's formation (inside the default geofence ±3 m)."""
    if n < 1:
        raise ValueError(f"n = {n}: need at least one vehicle")
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    spacing = min(max_spacing_m, 2 * half_width_m / max(cols - 1, 1))
    out = []
    for i in range(n):
        r, c = divmod(i, cols)
        out.append(((c - (cols - 1) / 2) * spacing, (r - (rows - 1) / 2) * spacing))
    return out


def fleet_toml(ports: Sequence[int], endpoint: str, track_s: float, *, controller: str = "hodfc") -> str:
    """A ``gcs fly`` fleet configuration: ``len(ports)`` vehicles drone1.. hovering on a grid
    (:func:`grid_offsets`), vehicle ``i`` on ``udpin:127.0.0.1:ports[i]``, mocap mode at 120 Hz."""
    lines = [f'controller = "{controller}"', 'viewer = "none"', "",
             "[trajectory]", 'name = "hover"', f"duration_s = {track_s!r}", "",
             "[zenoh]", f'connect = ["{endpoint}"]', "",
             "[loop]", 'mode = "mocap"', f"rate_hz = {RATE_HZ!r}", "",
             "[flight]", "settle_s = 0.5", ""]
    for i, ((x, y), port) in enumerate(zip(grid_offsets(len(ports)), ports, strict=True)):
        lines += ["[[vehicle]]", f'name = "drone{i + 1}"', f"offset_enu_m = [{x!r}, {y!r}, 0.0]",
                  f'mavlink = {{ connection = "udpin:127.0.0.1:{port}" }}', ""]
    return "\n".join(lines)


def tick_stamp_s(k: int, rate_hz: float = RATE_HZ) -> float:
    """The mocap stamp of the stand-in's pose tick ``k`` (s): :data:`MOCAP_STAMP0_S` + k / rate."""
    return MOCAP_STAMP0_S + k / rate_hz


def tick_of_stamp(stamp_s: float, rate_hz: float = RATE_HZ) -> int:
    """The pose tick whose stamp is ``stamp_s`` (inverse of :func:`tick_stamp_s`)."""
    return round((stamp_s - MOCAP_STAMP0_S) * rate_hz)


def stamp_ms(stamp_s: float) -> int:
    """A stamp in whole ms mod 2**32, as the echo peer packs it into ``time_boot_ms``."""
    from gcs.wire.cdr import stamp_from_seconds

    sec, nsec = stamp_from_seconds(stamp_s)
    return (sec * 1000 + nsec // 1_000_000) & 0xFFFFFFFF


def window_latencies(put_ns: Mapping[int, int], answers: Sequence[tuple[int, int | None]],
                     window_ns: tuple[int, int]) -> tuple[list[float], int, int, int]:
    """Exact pose -> setpoint latencies of one vehicle over a window.

    ``put_ns``: pose tick -> put time; ``answers``: (receive time, the pose tick the setpoint was
    computed from, or None if unknown) in arrival order; times CLOCK_REALTIME ns. Answers to poses
    missing from ``put_ns`` (put before the record began) are ignored. Each pose put
    inside ``window_ns`` counts once, answered by the first setpoint computed from it (whenever it
    arrives). Returns the latencies (s), the setpoints arriving in the window that reuse an answered
    pose (ticks without a new pose), those whose pose is unknown, and the poses put in the window.
    """
    lo, hi = window_ns
    out: list[float] = []
    seen: set[int] = set()
    reused = unknown = 0
    for t, k in answers:
        inside = lo <= t <= hi
        if k is None:
            unknown += inside
            continue
        if k not in put_ns:  # a pose put before the record started (a warm-up's): not ours to count
            continue
        if k in seen:
            reused += inside
            continue
        seen.add(k)
        if lo <= put_ns[k] <= hi:
            out.append((t - put_ns[k]) * 1e-9)
    poses = sum(1 for ns in put_ns.values() if lo <= ns <= hi)
    return out, reused, unknown, poses


@dataclass
class FleetRun:
    """What one stand-in measurement gave: latencies over all vehicles (s), counts, and for a
    station run its loop figures, CPU share and outcomes."""

    n: int
    latency_s: list[float]
    setpoints: int
    skipped: int
    unknown: int
    poses: int
    window_s: float
    min_rate_hz: float
    mean_rate_hz: float
    late_ticks: int
    kernel_stamps: bool
    overruns: int = 0
    inside_p99_ms: float = math.nan
    cpu_share: float = math.nan
    completed: int = 0
    tracked: int = 0
    holds: int = 0
    window: str = "all"
    #: This (the measuring) process's CPU share of one core over the window: what the stand-in cost.
    measurer_cpu_share: float = math.nan
    #: The longest gap between two pose slots put inside the window, ms (the measurer's own health).
    max_put_gap_ms: float = math.nan

    @property
    def matched_per_pose(self) -> float:
        return len(self.latency_s) / self.poses if self.poses else math.nan


def _summarise(fleet: StandInFleet, window_ns: tuple[int, int], n: int,
               tick_of: Callable[[StandInVehicle, int], int | None]) -> FleetRun:
    """All vehicles over ``window_ns``; ``tick_of(vehicle, time_boot_ms)``: the pose tick a setpoint used."""
    lat: list[float] = []
    skipped = unknown = poses = setpoints = 0
    rates = []
    lo, hi = window_ns
    window_s = (hi - lo) * 1e-9
    if window_s <= 0:
        raise BenchError("the measurement window is empty")
    for v in fleet.vehicles:
        answers = [(t, tick_of(v, ms)) for t, ms in sorted(v.setpoints)]
        got, sk, unk, po = window_latencies(v.put_ns, answers, window_ns)
        lat += got
        skipped += sk
        unknown += unk
        poses += po
        in_window = sum(1 for t, _ in answers if lo <= t <= hi)
        setpoints += in_window
        rates.append(in_window / window_s)
    puts = sorted(t for t in fleet.vehicles[0].put_ns.values() if lo <= t <= hi)
    gap_ms = max((b - a for a, b in zip(puts, puts[1:], strict=False)), default=0) * 1e-6
    return FleetRun(n, lat, setpoints, skipped, unknown, poses, window_s, min(rates), sum(rates) / len(rates),
                    fleet.late_ticks, fleet.kernel_stamps, max_put_gap_ms=gap_ms)


def fleet_floor_run(ctx: BenchContext, n: int, floor_s: float, tag: str) -> FleetRun:
    """The transport floor for ``n`` vehicles: the same stand-in streams answered by the echo peer
    (one Zenoh session, one subscriber per vehicle, one setpoint datagram per pose)."""
    zport = free_port("tcp")
    endpoint = f"tcp/127.0.0.1:{zport}"
    vehicles = [StandInVehicle(f"drone{i + 1}", 0, (x, y, 1.0)) for i, (x, y) in enumerate(grid_offsets(n))]
    with StandInFleet(vehicles, endpoint, telemetry=False) as fleet:
        cmd = [ctx.python, "-m", "benchmarks.peers", "echo", "--connect", endpoint, "--seconds", "900"]
        for v in vehicles:
            cmd += ["--key", v.key, "--reply-port", str(v.port)]
        with Helper(cmd, "echo ready", ctx, name=f"echo-{tag}"):
            # The subscribers' declarations reach us a little after "ready": publish until all answer.
            if not fleet.run(lambda: all(v.setpoints for v in vehicles), 30.0):
                raise BenchError(f"the echo peer did not answer all {n} streams within 30 s")
            fleet.run(lambda: False, 0.2)  # the warm-up answers in flight
            fleet.clear()
            t0 = time.time_ns()
            fleet.run(lambda: False, floor_s)
            t1 = time.time_ns()
            fleet.run(lambda: False, 0.2)  # the last answers
    # The echo answers with the pose's stamp in time_boot_ms: every answer names its pose exactly.
    return _summarise(fleet, (t0, t1), n, lambda _v, ms: fleet.tick_of_ms.get(ms))


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def fleet_station_run(ctx: BenchContext, n: int, track_s: float, tag: str) -> FleetRun:
    """One ``gcs fly`` process flying ``n`` stand-in vehicles ([[vehicle]] config, mocap mode,
    hover, --viewer none), observed from here over the window in which every vehicle tracks
    (from the last one's ``-> track`` to the first one's ``track ->`` in its event log); the
    station's CPU share (``/proc/PID/stat``, all its threads) over the same window."""
    from gcs.core.config import ConfigError, load_fleet

    zport = free_port("tcp")
    endpoint = f"tcp/127.0.0.1:{zport}"
    ports = [free_port("udp") for _ in range(n)]
    cfg_path = ctx.work_dir / f"fleet-{tag}.toml"
    cfg_path.write_text(fleet_toml(ports, endpoint, track_s), encoding="utf-8")
    try:
        configs = load_fleet(cfg_path)
    except ConfigError as exc:
        raise BenchError(f"gcs.core.config refuses the {n}-vehicle fleet: {exc}") from None
    vehicles = []
    for cfg, port in zip(configs, ports, strict=True):
        pos, _yaw = cfg.trajectory.build().start_pose()  # hover: yaw 0, the identity quaternion
        vehicles.append(StandInVehicle(cfg.vehicle, port, (float(pos[0]), float(pos[1]), float(pos[2]))))
    record = ctx.work_dir / f"fleet-{tag}"
    cmd = [ctx.python, "-m", "gcs", "fly", "--config", str(cfg_path), "--record", str(record), "--viewer", "none"]
    names = {v.name for v in vehicles}
    entered: dict[str, int] = {}
    left: dict[str, int] = {}
    # (CLOCK_REALTIME ns, the station's CPU time s, this process's CPU time s), every 0.1 s
    cpu: list[tuple[int, float, float]] = []
    holds = [0]
    err_path = ctx.work_dir / f"fleet-{tag}.stderr"
    with StandInFleet(vehicles, endpoint) as fleet, err_path.open("w", encoding="utf-8") as err_file, \
            (ctx.work_dir / f"fleet-{tag}.stdout").open("w", encoding="utf-8") as out_file:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out_file, stderr=subprocess.PIPE,
                                text=True, env=ctx.env(), cwd=str(REPO_ROOT))

        def watch() -> None:
            assert proc.stderr is not None
            for line in proc.stderr:
                err_file.write(line)
                m = _PHASE_RE.match(line)
                if m is None or m["name"] not in names:
                    continue
                if m["new"] == "track":
                    entered.setdefault(m["name"], time.time_ns())
                elif m["old"] == "track":
                    # The last exit counts: a vehicle that drops to hold (mocap late) and resumes is
                    # still flown, and those ticks belong in the figures.
                    left[m["name"]] = time.time_ns()
                    holds[0] += m["new"] == "hold"

        def sample_cpu() -> None:
            c = _cpu_or_nan(proc.pid)
            if math.isfinite(c):
                cpu.append((time.time_ns(), c, time.process_time()))

        reader = threading.Thread(target=watch, name=f"fleet-{tag}-stderr", daemon=True)
        reader.start()
        try:
            finished = fleet.run(lambda: proc.poll() is not None, track_s + 120.0 + 2.0 * n, every_100ms=sample_cpu)
            if not finished:
                raise BenchError(f"gcs fly with {n} vehicles did not finish in time")
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(10)
            reader.join(5.0)
            if proc.stderr is not None:
                proc.stderr.close()
    # The window: from the last vehicle's first entry into tracking to the first vehicle's last exit
    # from it; a vehicle that failed before (a failsafe) still counts in the figures: its poses go
    # unanswered once it is down.
    t0 = max(entered.values(), default=0)
    t1 = min((left.get(name, time.time_ns()) for name in entered), default=0)
    window = "joint tracking"
    if not entered or t1 - t0 < 200_000_000:
        # No joint tracking (vehicles failed, or reached tracking too far apart): the span in which
        # the station commanded every vehicle, from this side's record, so that a station which
        # cannot fly the fleet still shows what it did.
        firsts = [min(t for t, _ in v.setpoints) for v in vehicles if v.setpoints]
        lasts = [max(t for t, _ in v.setpoints) for v in vehicles if v.setpoints]
        t0, t1 = (max(firsts), min(lasts)) if len(firsts) == n else (0, 0)
        window = "every vehicle commanded (no joint tracking)"
        if t1 - t0 < 200_000_000 and firsts:
            # Not even that (vehicles failed while others were still starting): the whole flight,
            # from the first setpoint to the last; the counts show how much of it was answered.
            t0, t1 = min(firsts), max(lasts)
            window = "the whole flight (the station never commanded every vehicle at once)"
    inside_cpu = [sample for sample in cpu if t0 <= sample[0] <= t1]
    if t1 <= t0 or len(inside_cpu) < 2:
        tail = " | ".join(err_path.read_text(encoding="utf-8", errors="replace").strip().splitlines()[-6:])
        raise BenchError(f"gcs fly with {n} vehicles (exit {proc.returncode}) sent no setpoints to measure; "
                         f"its stderr ends: {tail}")
    (c_t0, c0, m0), (c_t1, c1, m1) = inside_cpu[0], inside_cpu[-1]
    # Which pose each setpoint was computed from: the station's own record of the tick that sent it
    # (samples.parquet: clock_s, whose int(ms) is the setpoint's time_boot_ms, and the pose's stamp).
    used = {v.name: pose_ticks_by_time_boot_ms(record / v.name / "samples.parquet") for v in vehicles}
    run = _summarise(fleet, (t0, t1), n, lambda v, ms: used[v.name].get(ms))
    run.cpu_share = (c1 - c0) / ((c_t1 - c_t0) * 1e-9)
    run.measurer_cpu_share = (m1 - m0) / ((c_t1 - c_t0) * 1e-9)
    run.tracked = len(entered)
    run.holds = holds[0]
    run.window = window
    fleet_json = _read_json(record / "fleet.json")
    results = fleet_json.get("results") or {}
    run.completed = sum(1 for r in results.values() if isinstance(r, dict) and r.get("outcome") == "completed")
    inside = []
    for v in vehicles:
        loop = _read_json(record / v.name / "metrics.json").get("loop") or {}
        run.overruns += int(loop.get("overruns") or 0)
        p99 = (loop.get("latency_ms") or {}).get("p99")
        if isinstance(p99, int | float):
            inside.append(float(p99))
    run.inside_p99_ms = max(inside) if inside else math.nan
    return run


def pose_ticks_by_time_boot_ms(samples: Path) -> dict[int, int]:
    """From a flight's samples.parquet: each tick's setpoint ``time_boot_ms`` (``int(clock_s * 1000)``,
    as ``gcs.runtime.flight`` stamps it outside lockstep) -> the stand-in pose tick its pose came from."""
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(samples, columns=["clock_s", "stamp"])
    except (OSError, ValueError, KeyError):
        return {}
    out: dict[int, int] = {}
    for clock_s, stamp in zip(table.column("clock_s").to_pylist(), table.column("stamp").to_pylist(), strict=True):
        if isinstance(clock_s, float) and isinstance(stamp, float) and math.isfinite(clock_s) and math.isfinite(stamp):
            out[int(clock_s * 1000.0) & 0xFFFFFFFF] = tick_of_stamp(stamp)
    return out


def _cpu_or_nan(pid: int) -> float:
    try:
        return proc_cpu_s(pid)
    except OSError:  # the process is gone
        return math.nan


def run(ctx: BenchContext) -> BenchResult:
    res = BenchResult(NAME, TITLE)
    floor_n = 240 if ctx.quick else 1200
    track_s = 1.0 if ctx.quick else 20.0
    floors: list[list[float]] = []
    lost: list[int] = []
    stations: list[dict[str, Any]] = []
    for rep in range(ctx.repeats):
        with transport.echo_transport(ctx) as tr:
            lat, n_lost = transport.paced(tr, floor_n, RATE_HZ)
        floors.append(lat)
        lost.append(n_lost)
        stations.append(station_run(ctx, track_s, str(rep)))
    qs = (("p50", 50.0), ("p99", 99.0))
    for label, q in qs:
        res.add("floor: Zenoh -> echo process -> UDP", label, "ms", [percentile(f, q) * 1e3 for f in floors])
    res.add("floor: Zenoh -> echo process -> UDP", "max", "ms", [max(f) * 1e3 for f in floors])
    res.add("floor: Zenoh -> echo process -> UDP", "poses without answer", "count", lost)
    for label, q in qs:
        res.add("station: gcs fly (mocap mode, HODFC)", label, "ms",
                [percentile(s["latency_s"], q) * 1e3 for s in stations])
    res.add("station: gcs fly (mocap mode, HODFC)", "max", "ms", [max(s["latency_s"]) * 1e3 for s in stations])
    res.add("station: gcs fly (mocap mode, HODFC)", "setpoints matched", "count",
            [len(s["latency_s"]) for s in stations], better="higher")
    res.add("station: gcs fly (mocap mode, HODFC)", "setpoints without a new pose", "count",
            [s["skipped"] for s in stations])
    for label in ("p50", "p99", "max"):
        res.add("station's own view (metrics.json arrival -> sent)", label, "ms",
                [float(s["inside_ms"].get(label) or float("nan")) for s in stations])
    for label, q in (*qs, ("max", 100.0)):
        diffs, ratios = [], []
        for f, s in zip(floors, stations, strict=True):
            st = percentile(s["latency_s"], q) * 1e3
            fl = percentile(f, q) * 1e3
            diffs.append(st - fl)
            ratios.append(st / fl if fl > 0 else float("nan"))
        res.add("station overhead (station - floor)", label, "ms", diffs)
        res.add("station / floor", label, "ratio", ratios)
    # Best against best: a repeat whose floor caught a hiccup would otherwise show a negative overhead.
    st99 = res.find("station: gcs fly (mocap mode, HODFC)", "p99").best
    fl99 = res.find("floor: Zenoh -> echo process -> UDP", "p99").best
    res.targets.append(Target("station overhead p99, 1 vehicle", st99 - fl99, 0.5, "ms",
                              note="best station p99 minus best floor p99 over the repeats"))
    st50 = res.find("station: gcs fly (mocap mode, HODFC)", "p50").best
    fl50 = res.find("floor: Zenoh -> echo process -> UDP", "p50").best
    res.notes.append(f"best against best: p50 {st50:.2f} ms vs floor {fl50:.2f} ms (+{st50 - fl50:.2f} ms, "
                     f"x{st50 / fl50:.1f}); p99 {st99:.2f} vs {fl99:.2f} ms (+{st99 - fl99:.2f} ms)")
    res.notes.append(f"1 vehicle, real plant: floor {floor_n} poses at 120 Hz per repeat; station: a hover tracked "
                     f"for {track_s:g} s (plus take-off and landing), setpoints of the first second left out; "
                     f"{ctx.repeats} repeats")
    fleet_measurements(ctx, res)
    return res


def vehicles_text(n: int) -> str:
    """"1 vehicle", "3 vehicles"."""
    return f"{n} vehicle{'s' if n != 1 else ''}"


def fleet_case(kind: str, n: int) -> str:
    """The table's case name of a stand-in fleet figure: ``kind`` "floor" or "station"."""
    if kind == "floor":
        return f"floor, {vehicles_text(n)}: Zenoh -> echo process -> UDP"
    return f"station, {vehicles_text(n)}: one gcs fly (fleet config), stand-in vehicles"


def fleet_sizes(quick: bool) -> tuple[int, ...]:
    """The stand-in fleet sizes: 1, 10 and 50 vehicles (quick mode: 1 and 3)."""
    return (1, 3) if quick else (1, 10, 50)


def measurable_sizes(sizes: Sequence[int]) -> tuple[list[int], dict[int, str]]:
    """The sizes one ``gcs fly`` accepts, plus its own maximum in place of any it refuses, and why
    each refused size was refused (``gcs.core.config.MAX_FLEET``)."""
    from gcs.core.config import MAX_FLEET

    out: list[int] = []
    refused: dict[int, str] = {}
    for n in sizes:
        m = n
        if n > MAX_FLEET:
            refused[n] = (f"gcs.core.config takes at most {MAX_FLEET} vehicles per ground station (MAX_FLEET): "
                          f"{MAX_FLEET} measured instead")
            m = MAX_FLEET
        if m not in out:
            out.append(m)
    return out, refused


#: Tracking time of the stand-in fleets, s: long enough that every vehicle tracks together for a
#: while although a fleet's vehicles reach tracking some seconds apart.
FLEET_TRACK_S = 20.0
QUICK_FLEET_TRACK_S = 2.0


#: A fleet "holds 120 Hz" when its slowest vehicle's setpoint rate is at least this share of it.
HOLD_RATE_SHARE = 0.95


def fleet_measurements(ctx: BenchContext, res: BenchResult) -> None:
    """The stand-in runs for every fleet size: floor, station, overhead, rate, targets."""
    asked = fleet_sizes(ctx.quick)
    sizes, refused = measurable_sizes(asked)
    track_s = QUICK_FLEET_TRACK_S if ctx.quick else FLEET_TRACK_S
    floor_s = 2.0 if ctx.quick else 10.0
    qs = (("p50", 50.0), ("p99", 99.0), ("max", 100.0))
    biggest = max(sizes)
    for n, why in refused.items():
        res.notes.append(f"{vehicles_text(n)} (stand-in): NOT MEASURED: {why}")
        res.targets.append(Target(f"station overhead p99, {vehicles_text(n)} (stand-in)", math.nan, 3.0, "ms",
                                  note=f"not measured: {why}"))
    for n in sizes:
        floors: list[FleetRun] = []
        stations: list[FleetRun] = []
        for rep in range(ctx.repeats):
            # A repeat that could not run is said, and the others still count.
            try:
                floor = fleet_floor_run(ctx, n, floor_s, f"{n}-{rep}")
                station = fleet_station_run(ctx, n, track_s, f"{n}-{rep}")
            except BenchError as exc:
                res.notes.append(f"{vehicles_text(n)} (stand-in), repeat {rep + 1}: NOT MEASURED: {exc}")
                continue
            floors.append(floor)
            stations.append(station)
        if not stations:
            if n == biggest or n == 1:
                res.targets.append(Target(f"station overhead p99, {vehicles_text(n)} (stand-in)",
                                          math.nan, 0.5 if n == 1 else 3.0, "ms", note="could not run (see notes)"))
            continue
        fcase, scase = fleet_case("floor", n), fleet_case("station", n)
        for label, q in qs:
            res.add(fcase, label, "ms", [percentile(f.latency_s, q) * 1e3 for f in floors])
        res.add(fcase, "answers per pose", "ratio", [f.matched_per_pose for f in floors], better="higher")
        for label, q in qs:
            res.add(scase, label, "ms", [percentile(s.latency_s, q) * 1e3 for s in stations])
        res.add(scase, "setpoints matched per pose", "ratio", [s.matched_per_pose for s in stations],
                better="higher")
        res.add(scase, "setpoints without a new pose", "count", [s.skipped for s in stations])
        res.add(scase, "setpoints from no known pose (none fresh in the station)", "count", [s.unknown for s in stations])
        res.add(scase, "slowest vehicle's setpoint rate", "Hz", [s.min_rate_hz for s in stations], better="higher")
        res.add(scase, "mean setpoint rate per vehicle", "Hz", [s.mean_rate_hz for s in stations], better="higher")
        res.add(scase, "loop overruns (all vehicles, whole flight)", "count", [s.overruns for s in stations])
        res.add(scase, "station's own view p99 (worst vehicle)", "ms", [s.inside_p99_ms for s in stations])
        res.add(scase, "CPU share of one core (tracking)", "%", [100 * s.cpu_share for s in stations])
        res.add(scase, "vehicles that reached tracking", "count", [s.tracked for s in stations], better="higher")
        res.add(scase, "vehicles completed", "count", [s.completed for s in stations], better="higher")
        # The measurer's own health: pose slots it fell a whole period behind on (skipped, not burst).
        res.add(fcase, "pose slots skipped by the measurer", "count", [f.late_ticks for f in floors])
        res.add(scase, "pose slots skipped by the measurer", "count", [s.late_ticks for s in stations])
        res.add(fcase, "longest gap between poses put (measurer)", "ms", [f.max_put_gap_ms for f in floors])
        res.add(scase, "longest gap between poses put (measurer)", "ms", [s.max_put_gap_ms for s in stations])
        res.add(scase, "track -> hold episodes (mocap late in the station)", "count", [s.holds for s in stations])
        res.add(scase, "the measurer's own CPU share (stand-in, this process)", "%",
                [100 * s.measurer_cpu_share for s in stations])
        for label, q in qs:
            res.add(f"station overhead, {vehicles_text(n)} (station - floor)", label, "ms",
                    [(percentile(s.latency_s, q) - percentile(f.latency_s, q)) * 1e3
                     for f, s in zip(floors, stations, strict=True)])
        st99 = res.find(scase, "p99").best
        fl99 = res.find(fcase, "p99").best
        limit = 0.5 if n == 1 else 3.0 if n == biggest else None
        if limit is not None:
            what = ""
            if n == biggest and n != 50:
                what = " (quick mode: the target is for 50)" if ctx.quick else " (the target is for 50)"
            res.targets.append(Target(f"station overhead p99, {vehicles_text(n)} (stand-in){what}",
                                      st99 - fl99, limit, "ms",
                                      note="best station p99 minus best floor p99 over the repeats"))
        slowest = res.find(scase, "slowest vehicle's setpoint rate").best
        res.targets.append(Target(f"holds {RATE_HZ:g} Hz with {vehicles_text(n)} (slowest vehicle's setpoint rate)",
                                  slowest, HOLD_RATE_SHARE * RATE_HZ, "Hz", kind="min",
                                  note=f"at least {100 * HOLD_RATE_SHARE:.0f} % of {RATE_HZ:g} Hz while all track"))
        stamps = "kernel receive stamps (SO_TIMESTAMPNS)" if all(s.kernel_stamps for s in stations) \
            else "stamps on reading (no kernel stamps here)"
        windows = "; ".join(f"{s.window_s:.1f} s of {s.window}" for s in stations)
        res.notes.append(
            f"{vehicles_text(n)} (stand-in): p99 {st99:.2f} ms vs floor {fl99:.2f} ms (+{st99 - fl99:.2f} ms); "
            f"slowest vehicle {slowest:.1f} Hz; windows: {windows}; "
            f"vehicles completed {', '.join(str(s.completed) for s in stations)} of {n}; {stamps}")
    res.notes.append(
        f"stand-in fleets of {', '.join(str(n) for n in sizes)} vehicles"
        + (" (quick mode: 1 and 3 instead of 1, 10 and 50)" if ctx.quick else "")
        + f": a hover tracked {track_s:g} s, floor {floor_s:g} s, {ctx.repeats} repeats; the vehicles and "
        "the pose streams are served by one thread of this measuring process (benchmarks/README.md)")
