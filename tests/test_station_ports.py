"""The station owns its ports: two ``gcs fly --sim`` on the default ports cannot both fly (the second
is refused in one sentence and the first flies on, undisturbed), and no second program can bind the
station's MAVLink ``udpin`` port, before or during a flight (pymavlink's own udpin sets
SO_REUSEADDR, with which a second program could share the port and take the vehicle's traffic).

Real processes, real sockets on 127.0.0.1; the lockstep flights are deterministic, so "undisturbed"
is checked against the same flight flown alone."""

from __future__ import annotations

import errno
import json
import os
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest

# Before anything imports pymavlink: the station's link selects MAVLink 2 first.
from gcs.io.mavlink_link import MavlinkLink, MavlinkPortInUse, mavutil
from tests.helpers import free_tcp_port, free_udp_port, reap, wait_for

ENV = {**{k: v for k, v in os.environ.items() if k != "GCS_DEBUG"}, "COLUMNS": "200", "NO_COLOR": "1"}
#: The defaults of gcs fly --sim: MAVLink udpin, the plant's Zenoh, the command-disturbance endpoint.
DEFAULT_UDP = 14550
DEFAULT_TCP = (7447, 7448)


def _events(rec: Path) -> list[dict[str, Any]]:
    path = rec / "events.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _samples(rec: Path) -> dict[str, np.ndarray]:
    table = pq.read_table(rec / "samples.parquet")
    return {n: np.asarray(table.column(n).to_numpy(zero_copy_only=False)) for n in table.column_names}


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _tcp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen[str]]]:
    started: list[subprocess.Popen[str]] = []
    try:
        yield started
    finally:
        for p in started:
            reap(p)


def _fly(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "gcs", "fly", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            stdin=subprocess.DEVNULL, text=True, env=ENV)


PLAN = ("--sim", "--lockstep", "--traj", "sine-z", "--duration", "6", "--seed", "3", "--quiet", "--viewer", "none")


@pytest.mark.e2e
def test_two_flights_on_the_default_ports_the_second_is_refused_and_the_first_flies_on(
        tmp_path: Path, procs: list[subprocess.Popen[str]]) -> None:
    # Other flights on this machine may hold the default ports for a while: wait for them (a deadline
    # fails the test, it never skips).
    wait_for(lambda: _udp_free(DEFAULT_UDP) and all(_tcp_free(p) for p in DEFAULT_TCP), 300.0,
             "the default ports 14550/udp, 7447/tcp and 7448/tcp to be free")
    first_rec, second_rec, alone_rec = tmp_path / "first", tmp_path / "second", tmp_path / "alone"
    first = _fly(*PLAN, "--record", str(first_rec))
    procs.append(first)

    def tracking() -> bool:
        assert first.poll() is None, f"the first flight ended early: {first.poll()}"
        return any(e["kind"] == "phase" and "-> track" in e["text"] for e in _events(first_rec))

    wait_for(tracking, 180.0, "the first flight to track", poll_s=0.05)
    second = subprocess.run([sys.executable, "-m", "gcs", "fly", *PLAN, "--record", str(second_rec)],
                            capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL, env=ENV)
    assert second.returncode == 4, second.stderr
    lines = second.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: another program (another gcs fly --sim or gcs sim?) "
                                                   "holds the ports this flight needs"), second.stderr
    assert "--mavlink udpin:127.0.0.1:PORT" in lines[0] and "--zenoh-connect tcp/127.0.0.1:PORT" in lines[0]
    assert "Traceback" not in second.stdout + second.stderr and second.stdout == ""
    assert not second_rec.exists(), "the refused flight left a folder"
    out, err = first.communicate(timeout=240)
    assert first.returncode == 0, err
    # Undisturbed: bit for bit the flight it is when flown alone (lockstep, same plan and seed).
    alone = subprocess.run([sys.executable, "-m", "gcs", "fly", *PLAN, "--record", str(alone_rec),
                            "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}",
                            "--zenoh-connect", f"tcp/127.0.0.1:{free_tcp_port()}", "--disturb-endpoint", "none"],
                           capture_output=True, text=True, timeout=240, stdin=subprocess.DEVNULL, env=ENV)
    assert alone.returncode == 0, alone.stderr
    a, b = _samples(first_rec), _samples(alone_rec)
    assert len(a["t"]) == len(b["t"])
    for col in ("t", "x", "y", "z", "yaw", "u_x", "u_y", "u_z", "u_yaw"):
        assert np.array_equal(a[col], b[col], equal_nan=True), f"{col} differs from the flight flown alone"
    metrics = json.loads((first_rec / "metrics.json").read_text())
    assert metrics["status"] == "completed" and metrics["loop"]["lockstep_sync_miss"] == 0
    assert metrics["counters"]["mavlink"].get("rx_ignored_other_source", 0) == 0


@pytest.mark.e2e
def test_a_second_program_cannot_bind_the_stations_mavlink_port_during_a_flight(
        tmp_path: Path, procs: list[subprocess.Popen[str]]) -> None:
    port = free_udp_port()
    rec = tmp_path / "rec"
    flight = _fly("--sim", "--lockstep", "--traj", "hover", "--duration", "4", "--quiet", "--record", str(rec),
                  "--mavlink", f"udpin:127.0.0.1:{port}", "--zenoh-connect", f"tcp/127.0.0.1:{free_tcp_port()}",
                  "--disturb-endpoint", "none")
    procs.append(flight)
    wait_for(lambda: flight.poll() is None and any("-> track" in e["text"] for e in _events(rec)), 180.0,
             "the flight to track", poll_s=0.05)
    # A socket bound as pymavlink binds udpin (SO_REUSEADDR; pymavlink's own constructor would leak
    # its socket when the bind fails), and one asking for SO_REUSEPORT too: neither gets the port.
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        with pytest.raises(OSError) as taken:
            s.bind(("127.0.0.1", port))
        assert taken.value.errno == errno.EADDRINUSE
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        with pytest.raises(OSError) as again:
            s.bind(("127.0.0.1", port))
        assert again.value.errno == errno.EADDRINUSE
    out, err = flight.communicate(timeout=240)
    assert flight.returncode == 0, err
    metrics = json.loads((rec / "metrics.json").read_text())
    assert metrics["status"] == "completed" and metrics["outcome"] == "completed"


@pytest.mark.e2e
def test_a_mavlink_port_another_program_holds_is_refused_at_start(tmp_path: Path) -> None:
    port = free_udp_port()
    other = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")  # e.g. a script, or QGroundControl
    try:
        proc = subprocess.run([sys.executable, "-m", "gcs", "fly", "--sim", "--lockstep", "--record",
                               str(tmp_path / "rec"), "--mavlink", f"udpin:127.0.0.1:{port}",
                               "--zenoh-connect", f"tcp/127.0.0.1:{free_tcp_port()}", "--disturb-endpoint", "none"],
                              capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL, env=ENV)
    finally:
        other.close()
    assert proc.returncode == 4, proc.stderr
    assert proc.stderr.splitlines() == [f"error: another program (another gcs fly --sim or gcs sim?) holds the ports "
                                        f"this flight needs: MAVLink udpin:127.0.0.1:{port} (move it with --mavlink "
                                        "udpin:127.0.0.1:PORT)"]
    assert not (tmp_path / "rec").exists()


def test_the_link_refuses_a_taken_port_and_holds_its_own() -> None:
    """MavlinkLink itself (what the pre-flight check stands in front of): a port taken by pymavlink's
    udpin is refused; while the link holds its port no pymavlink udpin can take it, and it still
    hears the vehicle and answers it."""
    port = free_udp_port()
    other = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    try:
        with pytest.raises(MavlinkPortInUse, match="--mavlink udpin:127.0.0.1:PORT") as refused:
            MavlinkLink(f"udpin:127.0.0.1:{port}").open()
        assert refused.value.exit_code == 4
    finally:
        other.close()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}").open()
    vehicle = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # as pymavlink binds udpin
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            with pytest.raises(OSError):
                s.bind(("127.0.0.1", port))
        vehicle.mav.heartbeat_send(2, 12, 0, 0, 0)  # quadrotor, PX4
        wait_for(lambda: bool(link.poll()) or link.vehicle_found, 5.0, "the vehicle's heartbeat")
        assert link.target_system == 1
        link.send_heartbeat()
        got: list[Any] = []
        wait_for(lambda: bool(got.append(vehicle.recv_match(type="HEARTBEAT", blocking=False)) or got[-1]), 5.0,
                 "the station's heartbeat at the vehicle")
    finally:
        vehicle.close()
        link.close()


def test_a_plant_that_cannot_listen_says_why_in_one_sentence_naming_the_flights_option(tmp_path: Path) -> None:
    """Behind gcs fly's own check (a port taken between the check and the plant's start): the plant's
    one-line error, with the option of gcs fly that moves it, and nothing of its stderr besides."""
    from gcs.io.sim_child import PlantPortInUse, SimChild
    from gcs.wire.zenoh_conf import as_options, open_session

    port = free_tcp_port()
    other = open_session(as_options(listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        child = SimChild({"zenoh_listen": [f"tcp/127.0.0.1:{port}"], "mavlink": f"udpout:127.0.0.1:{free_udp_port()}"})
        with pytest.raises(PlantPortInUse) as refused:
            child.start()
    finally:
        other.close()
    assert str(refused.value) == (f"the SITL plant cannot listen on tcp/127.0.0.1:{port}, where this flight's Zenoh "
                                  "connects: the port is in use by another program (another gcs fly --sim or gcs "
                                  "sim?); give this flight another with --zenoh-connect tcp/127.0.0.1:PORT")
    assert refused.value.exit_code == 4 and child.returncode is not None
