"""A small ground station for tests: answers the plant's lockstep ticks over real Zenoh + MAVLink.

Reusable by any test that needs to fly the SITL plant in lockstep without the real
ground station: it subscribes to ``sim/V/clock`` and the mocap keys, listens for the
plant with ``udpin:127.0.0.1:PORT`` (pymavlink), and on every tick it

1. drains MAVLink until it has received the tick's ``mavlink_tx_count`` messages from
   the plant (wall deadline 0.5 s, then counts a ``sync_miss``);
2. sends the commands queued for this tick, a HEARTBEAT when one is due (1 Hz, sim time);
3. sends exactly one SET_POSITION_TARGET_LOCAL_NED with ``time_boot_ms = round(t_k * 1000)``.

A repeated tick is answered by resending the last setpoint (docs/PROTOCOL.md).
Mocap samples published before tick ``k`` get arrival time ``t_k``.

Velocities are given in ENU (m/s) and converted to NED here, as the real ground station does.
"""

from __future__ import annotations

import math
import os
import queue
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil

from gcs.wire import simproto
from gcs.wire.cdr import PoseStamped, decode_pose_stamped
from gcs.wire.frames import enu_to_ned, yaw_rate_enu_to_ned
from gcs.wire.zenoh_conf import as_options, open_session

mavlink = mavutil.mavlink
VEL_YAWRATE_MASK = 1479  # 0x05C7: vx, vy, vz and yaw_rate used


@dataclass
class Pose:
    """A mocap sample as the driver saw it: arrival = the sim time of the tick that followed it."""

    key: str
    arrival_s: float
    payload: bytes
    pose: PoseStamped


@dataclass
class DriverStats:
    ticks: int = 0
    repeated_ticks: int = 0
    sync_misses: int = 0
    rx_from_plant: int = 0
    setpoints_sent: int = 0


@dataclass
class _Cmd:
    command: int
    params: tuple[float, ...]
    kind: str = "long"  # long | set_mode_msg
    base_mode: int = 0
    custom_mode: int = 0


@dataclass
class Setpoint:
    vel_enu_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rate_radps: float = 0.0
    # raw overrides for tests of the plant's validation (NED values, as sent)
    type_mask: int = VEL_YAWRATE_MASK
    frame: int = mavlink.MAV_FRAME_LOCAL_NED
    raw_ned: dict[str, float] = field(default_factory=dict)


class LockstepDriver:
    """Drive a lockstep plant. ``open()`` (or ``open_mavlink()`` then ``open_zenoh()``), ``close()``."""

    def __init__(
        self,
        *,
        zenoh_connect: str,
        mavlink_port: int,
        vehicle: str = simproto.DEFAULT_VEHICLE,
        mocap_keys: Sequence[str] = (),
        signing_key: bytes | None = None,
        system_id: int = 245,
        component_id: int = 190,
    ) -> None:
        self.zenoh_connect = zenoh_connect
        self.mavlink_port = mavlink_port
        self.vehicle = vehicle
        self.mocap_keys = list(mocap_keys) or [simproto.default_mocap_key(vehicle)]
        self.signing_key = signing_key
        self.system_id = system_id
        self.component_id = component_id
        self.stats = DriverStats()
        self.setpoint = Setpoint()
        self.poses: list[Pose] = []
        self.messages: list[Any] = []  # every message from the plant, in order
        self.acks: list[Any] = []
        self.statustexts: list[str] = []
        self.last: dict[str, Any] = {}
        self.tick: simproto.ClockTick | None = None
        self.keep_messages = True
        self._events: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._pending_poses: list[tuple[str, bytes]] = []
        self._queued: list[_Cmd] = []
        self._session: Any = None
        self._subs: list[Any] = []
        self._conn: Any = None
        self._last_answered: int | None = None
        self._last_answered_ms = 0
        self._held: simproto.ClockTick | None = None
        self._next_heartbeat_s = 0.0
        self.setpoint_hook: Callable[[LockstepDriver], None] | None = None

    # --- lifecycle ------------------------------------------------------------------

    def open_mavlink(self) -> None:
        conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{self.mavlink_port}", source_system=self.system_id, source_component=self.component_id
        )
        if self.signing_key is not None:
            conn.setup_signing(self.signing_key, sign_outgoing=True)
        self._conn = conn

    def open_zenoh(self) -> None:
        import zenoh

        self._session = open_session(as_options(connect=[self.zenoh_connect]))

        def on_pose(s: Any) -> None:
            self._events.put(("pose", (str(s.key_expr), s.payload.to_bytes())))

        def on_tick(s: Any) -> None:
            self._events.put(("tick", s.payload.to_bytes()))

        # indirect=False: run the callbacks on Zenoh's network thread, in wire order. With the default
        # (one Python thread per subscriber) a pose put before its tick is often seen after it.
        for key in self.mocap_keys:
            self._subs.append(self._session.declare_subscriber(key, zenoh.handlers.Callback(on_pose, indirect=False)))
        self._subs.append(
            self._session.declare_subscriber(
                simproto.clock_key(self.vehicle), zenoh.handlers.Callback(on_tick, indirect=False)
            )
        )

    def open(self) -> None:
        self.open_mavlink()
        self.open_zenoh()

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        self._subs.clear()
        if self._session is not None:
            self._session.close()
            self._session = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> LockstepDriver:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def t_s(self) -> float:
        return self.tick.sim_time_s if self.tick is not None else 0.0

    @property
    def mav(self) -> Any:
        return self._conn.mav

    # --- MAVLink in ----------------------------------------------------------------------

    def _take(self, msg: Any) -> None:
        if msg.get_type() == "BAD_DATA":
            return
        if msg.get_srcSystem() != 1 or msg.get_srcComponent() != 1:
            return
        self.stats.rx_from_plant += 1
        kind = msg.get_type()
        self.last[kind] = msg
        if self.keep_messages:
            self.messages.append(msg)
        if kind == "COMMAND_ACK":
            self.acks.append(msg)
        elif kind == "STATUSTEXT":
            self.statustexts.append(str(msg.text))

    def drain(self, until_count: int | None = None, deadline_s: float = 0.5) -> bool:
        """Read the plant's MAVLink; with ``until_count``, until that many were received in total."""
        end = time.monotonic() + deadline_s
        while True:
            msg = self._conn.recv_msg()
            if msg is not None:
                self._take(msg)
                continue
            if until_count is None or self.stats.rx_from_plant >= until_count:
                return True
            if time.monotonic() > end:
                return False
            self._conn.select(0.01)

    # --- stepping ------------------------------------------------------------------------

    def _next_tick(self, timeout_s: float) -> simproto.ClockTick:
        end = time.monotonic() + timeout_s
        while True:
            remaining = end - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f"no clock tick from the plant within {timeout_s} s")
            try:
                kind, payload = self._events.get(timeout=remaining)
            except queue.Empty:
                continue
            if kind == "pose":
                self._pending_poses.append(payload)
                continue
            return simproto.decode_clock(payload)

    def _receive_tick(self, timeout_s: float) -> simproto.ClockTick:
        """The next new tick, with its poses and the plant's MAVLink drained up to its tx count."""
        while True:
            tick = self._next_tick(timeout_s)
            if self._last_answered is not None and tick.step <= self._last_answered:
                self.stats.repeated_ticks += 1
                self._send_setpoint(self._last_answered_ms)
                continue
            break
        self.stats.ticks += 1
        for key, payload in self._pending_poses:
            self.poses.append(Pose(key, tick.sim_time_s, payload, decode_pose_stamped(payload)))
        self._pending_poses.clear()
        if not self.drain(tick.mavlink_tx_count):
            # Lost datagrams never arrive: count the miss and re-base on the plant's count.
            self.stats.sync_misses += 1
            self.stats.rx_from_plant = tick.mavlink_tx_count
        return tick

    def sync(self, timeout_s: float = 10.0) -> simproto.ClockTick:
        """Wait for the next tick without answering it: the plant is then frozen at that tick's state."""
        if self._held is None:
            self._held = self._receive_tick(timeout_s)
            self.tick = self._held
        return self._held

    def resync(self, timeout_s: float = 10.0) -> simproto.ClockTick:
        """After a pause: drop queued ticks but the newest (keeping their poses), and hold that one."""
        self._held = None
        newest: bytes | None = None
        end = time.monotonic() + timeout_s
        while newest is None or not self._events.empty():
            try:
                kind, payload = self._events.get(timeout=max(0.01, end - time.monotonic()))
            except queue.Empty:
                if time.monotonic() > end:
                    raise AssertionError(f"no clock tick from the plant within {timeout_s} s") from None
                continue
            if kind == "pose":
                self._pending_poses.append(payload)
            else:
                newest = payload
        self._events.put(("tick", newest))
        return self.sync(timeout_s)

    def step(self, n: int = 1, timeout_s: float = 10.0) -> simproto.ClockTick:
        """Answer ``n`` ticks with the current :attr:`setpoint`, then wait for the next one (held).

        When it returns, the plant waits at the held tick: its state can be read consistently.
        """
        for _ in range(n):
            tick = self.sync(timeout_s)
            self._held = None
            if self.setpoint_hook is not None:
                self.setpoint_hook(self)
            for cmd in self._queued:
                self._send_cmd(cmd)
            self._queued.clear()
            if tick.sim_time_s + 1e-9 >= self._next_heartbeat_s:
                self.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                self._next_heartbeat_s = tick.sim_time_s + 1.0
            ms = simproto.lockstep_answer_ms(tick.sim_time_s)
            self._send_setpoint(ms)
            self._last_answered = tick.step
            self._last_answered_ms = ms
            self.sync(timeout_s)
        assert self.tick is not None
        return self.tick

    def _send_setpoint(self, ms: int) -> None:
        sp = self.setpoint
        v = enu_to_ned(sp.vel_enu_mps)
        f = {
            "x": 0.0, "y": 0.0, "z": 0.0, "vx": float(v[0]), "vy": float(v[1]), "vz": float(v[2]),
            "afx": 0.0, "afy": 0.0, "afz": 0.0, "yaw": 0.0, "yaw_rate": yaw_rate_enu_to_ned(sp.yaw_rate_radps),
        }
        f.update(sp.raw_ned)
        self.mav.set_position_target_local_ned_send(
            ms & 0xFFFFFFFF, 1, 1, sp.frame, sp.type_mask,
            f["x"], f["y"], f["z"], f["vx"], f["vy"], f["vz"], f["afx"], f["afy"], f["afz"], f["yaw"], f["yaw_rate"],
        )
        self.stats.setpoints_sent += 1

    def _send_cmd(self, cmd: _Cmd) -> None:
        if cmd.kind == "set_mode_msg":
            self.mav.set_mode_send(1, cmd.base_mode, cmd.custom_mode)
            return
        p = list(cmd.params) + [0.0] * (7 - len(cmd.params))
        self.mav.command_long_send(1, 1, cmd.command, 0, *p)

    def run_for(self, sim_s: float) -> None:
        """Answer ticks for ``sim_s`` seconds of sim time with the current setpoint."""
        t_end = self.t_s + sim_s
        while self.t_s < t_end - 1e-9:
            self.step()

    def run_until(self, cond: Callable[[], bool], max_sim_s: float, what: str) -> None:
        """Answer ticks until ``cond()``; fails the test after ``max_sim_s`` of sim time."""
        t_end = self.t_s + max_sim_s
        while not cond():
            if self.t_s > t_end:
                raise AssertionError(f"not {what} within {max_sim_s} s of sim time (t = {self.t_s:.2f} s)")
            self.step()

    # --- commands --------------------------------------------------------------------------

    def command(self, command: int, *params: float, max_steps: int = 60) -> int:
        """Send a COMMAND_LONG with the next answer and step until its COMMAND_ACK; returns the result."""
        return self._await_ack(_Cmd(command, tuple(float(p) for p in params)), command, max_steps)

    def set_mode_message(self, base_mode: int, custom_mode: int, ack_command: int, max_steps: int = 60) -> int:
        return self._await_ack(
            _Cmd(0, (), kind="set_mode_msg", base_mode=base_mode, custom_mode=custom_mode), ack_command, max_steps
        )

    def _await_ack(self, cmd: _Cmd, ack_command: int, max_steps: int) -> int:
        n0 = len(self.acks)
        self._queued.append(cmd)
        for _ in range(max_steps):
            self.step()
            for ack in self.acks[n0:]:
                if ack.command == ack_command:
                    return int(ack.result)
        raise AssertionError(f"no COMMAND_ACK for command {ack_command} within {max_steps} steps")

    def arm(self) -> int:
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def px4_mode(self, main: int, sub: int = 0) -> int:
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, main, sub)

    def ardupilot_mode(self, mode: int) -> int:
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mode)

    def takeoff(self, alt_m: float) -> int:
        return self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, alt_m)

    def land(self) -> int:
        return self.command(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)

    def fly(self, vel_enu_mps: tuple[float, float, float], sim_s: float, yaw_rate_radps: float = 0.0) -> None:
        self.setpoint = Setpoint(vel_enu_mps, yaw_rate_radps)
        self.run_for(sim_s)


# --- an in-process plant with a driver, for integration tests ------------------------------


class PlantThread:
    """Runs ``Plant.run`` on a thread; ``stop()`` ends it and re-raises what the loop raised."""

    def __init__(self, plant: Any) -> None:
        import threading

        self.plant = plant
        self.stop_event = threading.Event()
        self.error: BaseException | None = None
        self.stats: Any = None
        self._started = False
        self._thread = threading.Thread(target=self._run, name="plant", daemon=True)

    def _run(self) -> None:
        try:
            self.stats = self.plant.run(self.stop_event)
        except BaseException as exc:  # surfaced by stop()
            self.error = exc

    def start(self) -> None:
        self._thread.start()
        self._started = True

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def stop(self) -> None:
        self.stop_event.set()
        if not self._started:
            return
        self._thread.join(timeout=30)
        if self._thread.is_alive():
            raise AssertionError("plant thread did not stop within 30 s")
        if self.error is not None:
            raise self.error


@contextmanager
def lockstep_plant(
    driver_signing_key: bytes | None = None, **overrides: Any
) -> Iterator[tuple[Any, LockstepDriver, PlantThread]]:
    """A lockstep plant on free loopback ports (in this process, on a thread) and a driver for it.

    ``overrides`` are PlantConfig fields. Everything is closed on exit, even on failure.
    """
    from plant_sim.config import make_config
    from plant_sim.runner import Plant
    from tests.helpers import free_tcp_port, free_udp_port

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    port = free_udp_port()
    data = {"lockstep": True, "mavlink": f"udpout:127.0.0.1:{port}", "zenoh_listen": [ep], **overrides}
    cfg = make_config(data)
    plant = Plant(cfg)
    keys = [s.resolved_key(cfg.vehicle) for s in cfg.sources]
    driver = LockstepDriver(
        zenoh_connect=ep, mavlink_port=port, vehicle=cfg.vehicle, mocap_keys=keys, signing_key=driver_signing_key
    )
    runner = PlantThread(plant)
    try:
        plant.open()
        driver.open()
        runner.start()
        yield plant, driver, runner
    finally:
        try:
            runner.stop()
        finally:
            driver.close()
            plant.close()


def px4_offboard_takeoff(d: LockstepDriver, plant: Any, alt_m: float = 1.5) -> None:
    """PX4 sequence: stream, OFFBOARD, arm, climb at 1 m/s to ``alt_m``, settle 1 s."""
    d.setpoint = Setpoint()
    d.run_for(0.5)
    assert d.px4_mode(6) == mavlink.MAV_RESULT_ACCEPTED
    assert d.arm() == mavlink.MAV_RESULT_ACCEPTED
    d.setpoint = Setpoint((0.0, 0.0, 1.0))
    d.run_until(lambda: plant.vehicle.state.pos_enu_m[2] >= alt_m - 0.05, 15.0, f"climbed to {alt_m} m")
    d.setpoint = Setpoint()
    d.run_for(1.0)


def ardupilot_guided_takeoff(d: LockstepDriver, plant: Any, alt_m: float = 1.5) -> None:
    """ArduPilot sequence: GUIDED, arm, NAV_TAKEOFF to ``alt_m``, wait until the takeoff completes."""
    d.setpoint = Setpoint()
    assert d.ardupilot_mode(4) == mavlink.MAV_RESULT_ACCEPTED
    assert d.arm() == mavlink.MAV_RESULT_ACCEPTED
    assert d.takeoff(alt_m) == mavlink.MAV_RESULT_ACCEPTED
    d.run_until(
        lambda: plant.autopilot.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR, 20.0, "takeoff complete"
    )


def read_truth(path: Any) -> list[dict[str, Any]]:
    """The plant's truth-log CSV as dicts: floats, ``armed``/``landed`` as bool, ``mode`` as str."""
    import csv

    rows: list[dict[str, Any]] = []
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            row: dict[str, Any] = {k: float(v) for k, v in r.items() if k not in ("armed", "mode", "landed")}
            row["armed"] = r["armed"] == "1"
            row["landed"] = r["landed"] == "1"
            row["mode"] = r["mode"]
            rows.append(row)
    return rows
