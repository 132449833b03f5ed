"""MAVLink faults and bad input: a pilot taking over from QGroundControl mid-flight (a second
pymavlink client commanding the SITL plant), garbage and other systems' traffic on the ground
station's port during a flight, and vehicles that refuse, ignore or never act on the arm command.

SITL outcomes are asserted from the plant's truth.csv; the scripted vehicles are real pymavlink
peers on loopback UDP, driven by the real flight loop."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs.io.mavlink_link import mavutil
from tests.helpers import free_tcp_port, free_udp_port, wait_for
from tests.test_fault_tools import children_of, mavlink_udp_port
from tests.test_flight_failsafes import Flying, flying  # noqa: F401  (fixture)
from tests.test_fly_e2e import events, read_samples, read_truth

mav = mavutil.mavlink
QGC_SYSID = 255
POSCTL = 3 << 16


def _metrics(rec: Path) -> dict[str, Any]:
    import json

    out: dict[str, Any] = json.loads((rec / "metrics.json").read_text())
    return out


class Qgc:
    """A second ground station (QGroundControl's system id 255) sending to the plant's MAVLink socket."""

    def __init__(self, plant_port: int) -> None:
        self.conn: Any = mavutil.mavlink_connection(f"udpout:127.0.0.1:{plant_port}", source_system=QGC_SYSID,
                                                    source_component=mav.MAV_COMP_ID_MISSIONPLANNER)

    def close(self) -> None:
        self.conn.close()


# The pilot's mode per flavour: PX4 Position (POSCTL), ArduPilot LOITER; (custom_mode, DO_SET_MODE
# param2, param3, name in truth.csv, what the ground station had asked for).
PILOT_MODES = {
    "px4": (POSCTL, 3.0, 0.0, "POSCTL", "OFFBOARD"),
    "ardupilot": (5, 5.0, 0.0, "LOITER", "GUIDED"),
}


@pytest.mark.e2e
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
@pytest.mark.parametrize("how", ["DO_SET_MODE", "SET_MODE"])
def test_pilot_takes_over_in_qgc_and_the_ground_station_stops_commanding(
        tmp_path: Path, flying: list[Flying], how: str, autopilot: str) -> None:  # noqa: F811
    custom_mode, param2, param3, pilot_mode, ours = PILOT_MODES[autopilot]
    rec = tmp_path / "rec"
    f = Flying(rec, "--sim", "--lockstep", "--autopilot", autopilot, "--traj", "circle", "--duration", "30")
    flying.append(f)
    f.wait_event("approach -> track", 120.0)
    (plant,) = children_of(f.proc.pid)
    qgc = Qgc(mavlink_udp_port(plant))
    try:
        # The pilot switches to a mode of their own: the ground station must let go at once.
        if how == "DO_SET_MODE":
            qgc.conn.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                           param2, param3, 0, 0, 0, 0)
        else:
            qgc.conn.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode)
        code = f.finish(120.0)
    finally:
        qgc.close()
    assert code == 3, f.stderr
    assert (f"the vehicle left {ours} for {pilot_mode} without being asked (a pilot or the autopilot's failsafe "
            "took over); the ground station stopped commanding") in f.stderr
    assert "Traceback" not in f.stderr
    texts = [e["text"] for e in events(rec)]
    took_over = next(i for i, t in enumerate(texts) if f"left {ours} for {pilot_mode}" in t)
    # Nothing was commanded after the takeover: no land, no mode change of ours, no disarm.
    assert not [t for t in texts[took_over:] if t.startswith("sent:")], texts[took_over:]
    s = read_samples(rec / "samples.parquet")
    assert s["phase"][-1] == "done" and s["output"][-1] == "none"
    truth = read_truth(rec / "truth.csv")
    after = truth["mode"] == pilot_mode
    assert after.any() and np.all(after[np.argmax(after):]), f"the plant left {pilot_mode} again"
    # The pilot has it: still armed and flying when the plant was stopped, held by the pilot's mode.
    assert truth["armed"][-1] == 1.0 and truth["z"][-1] > 0.7
    assert not {"AUTO.LAND", "LAND"} & set(truth["mode"])


@pytest.mark.e2e
def test_garbage_and_other_systems_on_the_gcs_port_during_a_flight(tmp_path: Path, flying: list[Flying]) -> None:  # noqa: F811
    rec = tmp_path / "rec"
    f = Flying(rec, "--sim", "--lockstep", "--traj", "hover", "--duration", "6")
    flying.append(f)
    f.wait_event("approach -> track", 120.0)
    args = [str(a) for a in f.proc.args]  # type: ignore[union-attr]
    gcs_port = int(args[args.index("--mavlink") + 1].rsplit(":", 1)[1])
    other: Any = mavutil.mavlink_connection(f"udpout:127.0.0.1:{gcs_port}", source_system=7, source_component=1)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            for k in range(30):
                raw.sendto(bytes((k * 37 + i) % 256 for i in range(64 + k)), ("127.0.0.1", gcs_port))
                raw.sendto(b"\xfd\xff" + b"\x00" * 20, ("127.0.0.1", gcs_port))
                # Another vehicle (system 7) and a third ground station's acknowledgements.
                other.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                                         mav.MAV_MODE_FLAG_SAFETY_ARMED, POSCTL, mav.MAV_STATE_ACTIVE)
                other.mav.command_ack_send(mav.MAV_CMD_NAV_LAND, mav.MAV_RESULT_DENIED, 0, 0, 245, 190)
                other.mav.statustext_send(mav.MAV_SEVERITY_EMERGENCY, b"not your vehicle")
            wait_for(lambda: f.proc.poll() is None, 1.0, "gcs fly still flying")
        code = f.finish(120.0)
    finally:
        other.close()
    assert code == 0, f.stderr
    m = _metrics(rec)
    link = m["counters"]["mavlink"]
    assert link.get("rx_bad_data", 0) >= 10
    assert link.get("rx_ignored_other_source", 0) >= 60  # system 7's heartbeats, acks and texts
    truth = read_truth(rec / "truth.csv")
    assert truth["landed"][-1] == 1.0 and truth["armed"][-1] == 0.0
    assert "POSCTL" not in set(truth["mode"])  # system 7's mode never became ours


FORGED_HEADER = b"\xfd\xff" + b"\x00" * 20  # a MAVLink 2 header claiming a 255-byte payload


@pytest.mark.parametrize("garbage", ["forged_header", "random_bytes"])
def test_garbage_datagrams_do_not_swallow_the_vehicles_messages(garbage: str) -> None:
    # pymavlink parses UDP as a byte stream: before the link parsed each datagram on its own, one
    # forged header before every heartbeat hid all of them (0 of 30 heard), random bytes 25 of 30.
    from gcs.io.mavlink_link import MavlinkLink

    port = free_udp_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}").open()
    veh: Any = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            for k in range(30):
                junk = FORGED_HEADER if garbage == "forged_header" else bytes((k * 37 + i) % 256 for i in range(64 + k))
                raw.sendto(junk, ("127.0.0.1", port))
                veh.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, mav.MAV_STATE_STANDBY)
        heard: list[Any] = []

        def all_heard() -> bool:
            heard.extend(link.poll())
            return len(heard) >= 30

        wait_for(all_heard, 5.0, "30 heartbeats")
        assert len(heard) == 30 and link.rx_count(1) == 30
        assert link.counters.get("rx_partial_frames_dropped", 0) >= (30 if garbage == "forged_header" else 1)
    finally:
        veh.close()
        link.close()


def test_garbage_datagrams_do_not_swallow_setpoints_at_the_plant() -> None:
    # The same at the plant's endpoint: a lockstep plant must still get the setpoint of its step.
    from plant_sim.airframes import get_airframe
    from plant_sim.autopilot import make_autopilot
    from plant_sim.config import make_config
    from plant_sim.mavlink_endpoint import IncomingSetpoint, MavlinkEndpoint
    from plant_sim.vehicle import SimVehicle

    cfg = make_config({})
    veh = SimVehicle(get_airframe("indoor"), physics_rate_hz=960.0, seed=0)
    gcs_port = free_udp_port()
    ep = MavlinkEndpoint(f"udpout:127.0.0.1:{gcs_port}", make_autopilot("px4", veh, cfg.px4, cfg.ardupilot))
    ep.open()
    gcs: Any = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=245, source_component=190)
    try:
        ep.send_heartbeat()  # binds the plant's socket; the ground station learns its address
        assert gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0) is not None
        plant_port = int(ep._conn.port.getsockname()[1])
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            for k in range(20):
                raw.sendto(FORGED_HEADER, ("127.0.0.1", plant_port))
                gcs.mav.set_position_target_local_ned_send(k, 1, 1, mav.MAV_FRAME_LOCAL_NED, 1479,
                                                           0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        got: list[int] = []

        def polled() -> bool:
            r = ep.poll(0.0)
            if isinstance(r, IncomingSetpoint):
                got.append(r.time_boot_ms)
            return len(got) == 20

        wait_for(polled, 5.0, "20 setpoints at the plant", poll_s=0.0)
        assert got == list(range(20)) and ep.counters["partial_frames_dropped"] == 20
    finally:
        gcs.close()
        ep.close()


# --- vehicles that do not arm ------------------------------------------------------------------------


class StubbornPx4:
    """A PX4-like vehicle on pymavlink UDP that handles the arm command its own way: ``accept``
    (acknowledged, never armed), ``deny`` (MAV_RESULT_DENIED with a STATUSTEXT reason), or ``silent``
    (no acknowledgement at all); and the OFFBOARD mode command: ``accept``, ``deny`` (DENIED) or
    ``busy`` (TEMPORARILY_REJECTED the first time, as PX4 before it has seen a setpoint stream)."""

    def __init__(self, port: int, arm: str, mode: str = "accept") -> None:
        self.conn: Any = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.arm = arm
        self.mode_answer = mode  # "accept", "deny" or "busy" (TEMPORARILY_REJECTED once, then accepted)
        self.mode_requests = 0
        self.mode = 4 << 16 | 3 << 24
        self.arm_requests = 0
        self.moving_setpoints = 0
        self.commands: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self.conn.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                                             mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, self.mode, mav.MAV_STATE_STANDBY)
                next_hb = now + 0.1
            msg = self.conn.recv_match(blocking=True, timeout=0.01)
            if msg is None:
                continue
            if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                if abs(msg.vx) + abs(msg.vy) + abs(msg.vz) + abs(msg.yaw_rate) > 0.0:
                    self.moving_setpoints += 1
            elif msg.get_type() == "COMMAND_LONG":
                self.commands.append(int(msg.command))
                result = mav.MAV_RESULT_ACCEPTED
                if msg.command == mav.MAV_CMD_DO_SET_MODE:
                    self.mode_requests += 1
                    if self.mode_answer == "deny":
                        result = mav.MAV_RESULT_DENIED
                    elif self.mode_answer == "busy" and self.mode_requests == 1:
                        result = mav.MAV_RESULT_TEMPORARILY_REJECTED
                    else:
                        self.mode = int(msg.param2) << 16 | int(msg.param3) << 24
                elif msg.command == mav.MAV_CMD_COMPONENT_ARM_DISARM and msg.param1 == 1.0:
                    self.arm_requests += 1
                    if self.arm == "silent":
                        continue
                    if self.arm == "deny":
                        self.conn.mav.statustext_send(mav.MAV_SEVERITY_CRITICAL, b"Arming denied: throttle not low")
                        result = mav.MAV_RESULT_DENIED
                self.conn.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.conn.close()


@pytest.fixture
def stubborn() -> Iterator[list[Any]]:
    started: list[Any] = []
    try:
        yield started
    finally:
        for s in started:
            s.stop()


@pytest.mark.parametrize(("arm", "message", "attempts"), [
    ("accept", "the vehicle accepted the arm command but did not arm", 1),
    ("deny", "the vehicle refused to arm: MAV_RESULT_DENIED (vehicle says: Arming denied: throttle not low)", 1),
    ("silent", "the vehicle did not acknowledge the command to arm within 0.3 s (3 attempts)", 3),
])
def test_a_vehicle_that_never_arms_ends_the_flight_before_anything_moves(
        tmp_path: Path, stubborn: list[Any], arm: str, message: str, attempts: int) -> None:
    from gcs.core.config import load_config
    from gcs.core.sequencer import Outcome
    from gcs.runtime.flight import Flight
    from tests.test_flight_frames import FixedMocap

    udp, tcp = free_udp_port(), free_tcp_port()
    ep, key = f"tcp/127.0.0.1:{tcp}", "vrpn_mocap/drone1/pose"
    mocap = FixedMocap(ep, key, "enu", (0.0, 0.0, 0.0), 0.0).start()
    stubborn.append(mocap)
    veh = StubbornPx4(udp, arm)
    stubborn.append(veh)
    cfg = load_config(None, {"trajectory.name": "hover", "trajectory.duration_s": 5.0,
                             "mavlink.connection": f"udpin:127.0.0.1:{udp}", "zenoh.connect": [ep],
                             "mavlink.command_timeout_s": 0.3, "mavlink.command_retries": 2})
    result = Flight(cfg, record_dir=tmp_path / "rec").run()
    assert result.outcome is Outcome.ABORTED
    assert result.message == message
    assert veh.arm_requests == attempts
    # Zero-velocity stream only (PX4 needs it before OFFBOARD): nothing that would move a vehicle.
    assert veh.moving_setpoints == 0
    assert mav.MAV_CMD_NAV_TAKEOFF not in veh.commands
    assert any(message in e["text"] for e in events(tmp_path / "rec"))


@pytest.mark.parametrize(("mode", "arm", "message", "mode_requests", "arm_requests"), [
    # A refused mode change ends the flight before the arm command is ever sent.
    ("deny", "accept", "the vehicle refused to switch to OFFBOARD: MAV_RESULT_DENIED", 1, 0),
    # TEMPORARILY_REJECTED is retried (PX4 wants a setpoint stream first); the retry is taken and
    # the sequence goes on to arm (refused here, so that nothing flies).
    ("busy", "deny", "the vehicle refused to arm: MAV_RESULT_DENIED (vehicle says: Arming denied: throttle not low)",
     2, 1),
])
def test_command_ack_refusals_end_the_flight_in_words_before_anything_moves(
        tmp_path: Path, stubborn: list[Any], mode: str, arm: str, message: str, mode_requests: int,
        arm_requests: int) -> None:
    from gcs.core.config import load_config
    from gcs.core.sequencer import Outcome
    from gcs.runtime.flight import Flight
    from tests.test_flight_frames import FixedMocap

    udp, tcp = free_udp_port(), free_tcp_port()
    ep, key = f"tcp/127.0.0.1:{tcp}", "vrpn_mocap/drone1/pose"
    mocap = FixedMocap(ep, key, "enu", (0.0, 0.0, 0.0), 0.0).start()
    stubborn.append(mocap)
    veh = StubbornPx4(udp, arm, mode)
    stubborn.append(veh)
    cfg = load_config(None, {"trajectory.name": "hover", "trajectory.duration_s": 5.0,
                             "mavlink.connection": f"udpin:127.0.0.1:{udp}", "zenoh.connect": [ep],
                             "mavlink.command_timeout_s": 0.3, "mavlink.command_retries": 2})
    result = Flight(cfg, record_dir=tmp_path / "rec").run()
    assert result.outcome is Outcome.ABORTED
    assert result.message == message
    assert veh.mode_requests == mode_requests and veh.arm_requests == arm_requests
    assert veh.moving_setpoints == 0
    assert mav.MAV_CMD_NAV_TAKEOFF not in veh.commands
    assert any(message in e["text"] for e in events(tmp_path / "rec"))
