"""MAVLink 2 signing end to end: ``gcs keygen`` makes the key file, both ends read it the same way,
a signed SITL flight flies, and during it a client without the key (unsigned, or signed with
another key) cannot command the vehicle: its disarm, mode change and setpoints change nothing in
the plant's truth.csv. (tests/test_flight_failsafes.py: a plant with another key is never heard;
tests/test_plant_mavlink.py: unsigned and badly signed commands are counted at the plant.)"""

from __future__ import annotations

import os
import re
import stat
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs.io import mavlink_link
from gcs.io.mavlink_link import mavutil
from plant_sim import config as plant_config
from tests.test_fault_tools import children_of, mavlink_udp_port
from tests.test_flight_failsafes import Flying, flying  # noqa: F401  (fixture)
from tests.test_fly_e2e import read_samples, read_truth

mav = mavutil.mavlink


def _gcs(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gcs", *args], capture_output=True, text=True, timeout=60,
                          stdin=subprocess.DEVNULL, env={**os.environ, "COLUMNS": "300"})


def test_keygen_prints_a_fresh_key() -> None:
    a, b = _gcs("keygen"), _gcs("keygen")
    assert a.returncode == 0 and b.returncode == 0
    assert re.fullmatch(r"[0-9a-f]{64}\n", a.stdout) and a.stdout != b.stdout


def test_keygen_file_is_private_read_alike_by_both_ends_and_never_overwritten(tmp_path: Path) -> None:
    key = tmp_path / "lab.key"
    proc = _gcs("keygen", "--out", str(key))
    assert proc.returncode == 0, proc.stderr
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    secret = mavlink_link.load_signing_key(key)
    assert len(secret) == 32 and plant_config.load_signing_key(key) == secret
    assert key.read_text() == secret.hex() + "\n"
    again = _gcs("keygen", "--out", str(key))
    assert again.returncode == 2 and "exists" in again.stderr and "--force" in again.stderr
    assert mavlink_link.load_signing_key(key) == secret
    forced = _gcs("keygen", "--out", str(key), "--force")
    assert forced.returncode == 0 and mavlink_link.load_signing_key(key) != secret
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    missing_dir = _gcs("keygen", "--out", str(tmp_path / "no" / "such" / "dir.key"))
    assert missing_dir.returncode == 2 and "cannot create the key file" in missing_dir.stderr


class Intruder:
    """A ground station on the lab network without the right key (``key`` None: unsigned)."""

    def __init__(self, plant_port: int, key: bytes | None, sysid: int) -> None:
        self.conn: Any = mavutil.mavlink_connection(f"udpout:127.0.0.1:{plant_port}", source_system=sysid,
                                                    source_component=190)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)

    def attack(self, step_ms: range) -> None:
        m = self.conn.mav
        # Force-disarm in the air (21196 = the "force" magic), take over in POSCTL, land...
        m.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
        m.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3, 0, 0, 0, 0, 0)
        m.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4 << 16 | 6 << 24)
        m.command_long_send(1, 1, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
        # ... and setpoints for the coming lockstep steps: 2 m/s down and east.
        for ms in step_ms:
            m.set_position_target_local_ned_send(ms, 1, 1, mav.MAV_FRAME_LOCAL_NED, 1479, 0, 0, 0,
                                                 0.0, 2.0, 2.0, 0, 0, 0, 0, 0)

    def close(self) -> None:
        self.conn.close()


@pytest.mark.e2e
@pytest.mark.parametrize("signed", [True, False], ids=["signed", "unsigned-control"])
def test_a_signed_flight_ignores_unsigned_and_wrongly_signed_commands(tmp_path: Path, flying: list[Flying],  # noqa: F811
                                                                     signed: bool) -> None:
    # The unsigned control run shows the attack is real: without signing it takes the vehicle.
    key = tmp_path / "lab.key"
    assert _gcs("keygen", "--out", str(key)).returncode == 0
    cfg = tmp_path / "signed.toml"
    cfg.write_text(f'[mavlink]\nsigning_key = "{key}"\n' if signed else "")
    rec = tmp_path / "rec"
    f = Flying(rec, "--sim", "--lockstep", "--config", str(cfg), "--traj", "hover", "--duration", "6")
    flying.append(f)
    f.wait_event("approach -> track", 120.0)
    (plant,) = children_of(f.proc.pid)
    port = mavlink_udp_port(plant)
    intruders = [Intruder(port, None, 246), Intruder(port, os.urandom(32), 247)]
    try:
        # Waves of a few dozen messages: enough to take over an unsigned vehicle many times, not a
        # volume flood (thousands of datagrams overflow the plant's UDP receive buffer and drop
        # our own setpoint with them; no signing helps against that, see docs/SECURITY.md).
        for _ in range(10):
            if f.proc.poll() is not None:
                break
            truth = read_truth(rec / "truth.csv")
            now_ms = int(round(float(truth["t"][-1]) * 1000))
            for intruder in intruders:
                intruder.attack(range(now_ms, now_ms + 400, 25))
            time.sleep(0.2)  # a pause between waves of the attack, not a synchronisation
        code = f.finish(120.0)
    finally:
        for intruder in intruders:
            intruder.close()
    if not signed:
        assert code == 3 and "without being asked" in f.stderr, f.stderr
        truth = read_truth(rec / "truth.csv")
        disarmed_in_the_air = bool(np.any((truth["armed"] == 0.0) & (truth["z"] > 0.3)))
        assert disarmed_in_the_air or set(truth["mode"]) & {"POSCTL", "AUTO.LAND"}, set(truth["mode"])
        return
    assert code == 0, f.stderr
    truth, s = read_truth(rec / "truth.csv"), read_samples(rec / "samples.parquet")
    track = s["phase"] == "track"
    t0, t1 = float(s["time_s"][track].min()), float(s["time_s"][track].max())
    w = (truth["t"] > t0) & (truth["t"] < t1)
    # Nothing of theirs took effect: same mode, armed, on the spot, at height.
    assert set(truth["mode"][w]) == {"OFFBOARD"} and np.all(truth["armed"][w] == 1.0)
    assert float(np.max(np.hypot(truth["x"][w], truth["y"][w]))) < 0.03
    assert float(np.max(np.abs(truth["z"][w] - 1.0))) < 0.03
    assert truth["landed"][-1] == 1.0 and truth["armed"][-1] == 0.0  # landed by us, at the end


def _forged_signed(sysid: int, compid: int, timestamp: int) -> list[bytes]:
    """Signed HEARTBEATs from ``sysid``/``compid`` with a far-future signing timestamp, signed with a
    key nobody has, one per signing link id (0..255): what an attacker who can reach the port but
    has not the key can send without knowing anything else."""
    out = []
    for link_id in range(256):
        forger: Any = mavutil.mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        forger.signing.secret_key = os.urandom(32)
        forger.signing.sign_outgoing = True
        forger.signing.timestamp = timestamp
        forger.signing.link_id = link_id
        out.append(bytes(forger.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(forger)))
    return out


FAR_FUTURE = 2**47  # 10 us units since 2015: thousands of years ahead


def test_a_forged_signature_cannot_lock_the_ground_station_out_of_the_plant() -> None:
    # pymavlink records a stream's signing timestamp *before* it checks the signature, so one
    # forged message claiming to be the ground station with a far-future timestamp made the plant
    # reject every real message of the ground station afterwards as a replay.
    import socket

    from plant_sim.airframes import get_airframe
    from plant_sim.autopilot import make_autopilot
    from plant_sim.config import make_config
    from plant_sim.mavlink_endpoint import IncomingSetpoint, MavlinkEndpoint
    from plant_sim.vehicle import SimVehicle
    from tests.helpers import free_udp_port, wait_for

    key = os.urandom(32)
    cfg = make_config({})
    gcs_port = free_udp_port()
    ep = MavlinkEndpoint(f"udpout:127.0.0.1:{gcs_port}", make_autopilot("px4", SimVehicle(get_airframe("indoor")),
                                                                        cfg.px4, cfg.ardupilot), signing_key=key)
    ep.open()
    gcs: Any = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=245, source_component=190)
    gcs.setup_signing(key, sign_outgoing=True)
    try:
        ep.send_heartbeat()
        assert gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0) is not None
        plant_port = int(ep._conn.port.getsockname()[1])
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            for forged in _forged_signed(245, 190, FAR_FUTURE):
                raw.sendto(forged, ("127.0.0.1", plant_port))
        wait_for(lambda: ep.poll(0.0) is not None and ep.counters.get("rejected_bad_signature", 0) == 256, 5.0,
                 "the forged messages rejected", poll_s=0.0)
        got: list[int] = []
        for k in range(5):
            gcs.mav.set_position_target_local_ned_send(k, 1, 1, mav.MAV_FRAME_LOCAL_NED, 1479,
                                                       0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)

        def polled() -> bool:
            r = ep.poll(0.0)
            if isinstance(r, IncomingSetpoint):
                got.append(r.time_boot_ms)
            return len(got) == 5

        wait_for(polled, 5.0, "the ground station's signed setpoints after the forgery", poll_s=0.0)
        assert got == [0, 1, 2, 3, 4]
    finally:
        gcs.close()
        ep.close()


def test_a_forged_signature_cannot_lock_the_vehicle_out_of_the_ground_station() -> None:
    import socket

    from gcs.core.sequencer import VehicleHeartbeat
    from gcs.io.mavlink_link import MavlinkLink
    from tests.helpers import free_udp_port, wait_for

    key = os.urandom(32)
    port = free_udp_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", signing_key=key).open()
    veh: Any = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    veh.setup_signing(key, sign_outgoing=True)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            for forged in _forged_signed(1, 1, FAR_FUTURE):
                raw.sendto(forged, ("127.0.0.1", port))
        heard: list[Any] = []

        def vehicle_heard() -> bool:
            veh.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, mav.MAV_STATE_STANDBY)
            heard.extend(e for e in link.poll() if isinstance(e, VehicleHeartbeat))
            return len(heard) >= 3

        wait_for(vehicle_heard, 5.0, "the vehicle's signed heartbeats after the forgery", poll_s=0.05)
    finally:
        veh.close()
        link.close()
