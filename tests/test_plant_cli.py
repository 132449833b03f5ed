"""`gcs sim` / `plant-sim`: help, configuration errors in one sentence, and a real run stopped by a signal."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import tomllib
from collections.abc import Iterator
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import pytest
from pymavlink import mavutil

from gcs.wire import simproto
from gcs.wire.cdr import decode_pose_stamped
from gcs.wire.zenoh_conf import as_options, open_session
from plant_sim.config import (
    PlantConfig,
    PlantConfigError,
    fleet_to_toml,
    is_fleet,
    load_config,
    load_fleet_config,
    make_config,
    make_fleet_config,
    to_toml,
)
from plant_sim.runner import TRUTH_HEADER
from tests.helpers import free_tcp_port, free_udp_port, wait_for

BIN = Path(sys.executable).parent
DATA = Path(__file__).resolve().parents[1] / "plant_sim" / "data"
OPTIONS = [
    "--autopilot", "--airframe", "--vehicle", "--source", "--rate", "--physics-rate", "--mavlink",
    "--zenoh-listen", "--zenoh-connect", "--lockstep", "--lockstep-timeout", "--seed", "--duration",
    "--truth-log", "--signing-key", "--config", "--quiet",
]


def _run(args: list[str], exe: str = "gcs", timeout: float = 60) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "200", "TERM": "dumb", "NO_COLOR": "1"}
    return subprocess.run([str(BIN / exe), *args], capture_output=True, text=True, timeout=timeout, env=env)


@pytest.mark.parametrize("exe,args", [("gcs", ["sim", "--help"]), ("plant-sim", ["--help"])])
def test_help_documents_every_option(exe: str, args: list[str]) -> None:
    res = _run(args, exe)
    assert res.returncode == 0, res.stderr
    for opt in OPTIONS:
        assert opt in res.stdout, opt
    assert "plant ready" in res.stdout and "px4" in res.stdout and "ardupilot" in res.stdout


def test_every_option_has_help_text() -> None:
    from gcs.cli import command_tree

    cmd = command_tree().commands["sim"]
    for param in cmd.params:
        assert param.help and len(param.help) > 10, param.name


@pytest.mark.parametrize(
    "args,needles",
    [
        (["--rate", "5000"], ["rate_hz", "5000", "1000"]),
        (["--physics-rate", "100"], ["physics_rate_hz", "100", "500"]),
        (["--source", "key=a/b,rate_hz=-1"], ["sources.0.rate_hz", "-1", "greater than 0"]),
        (["--source", "bogus=1"], ["bogus", "allowed"]),
        (["--source", "frame=xyz"], ["frame", "xyz", "enu"]),
        (["--zenoh-listen", "tcp/127.0.0.1"], ["zenoh_listen", "HOST:PORT"]),
        (["--mavlink", "serial"], ["mavlink", "SCHEME:HOST:PORT"]),
        (["--airframe", "blimp"], ["airframe", "blimp", "indoor"]),
        (["--config", "/nonexistent/plant.toml"], ["does not exist"]),
    ],
)
def test_bad_config_is_one_clear_sentence(args: list[str], needles: list[str]) -> None:
    res = _run(["sim", *args])
    assert res.returncode == 2
    assert "Traceback" not in res.stderr and "Traceback" not in res.stdout
    err = " ".join(res.stderr.split())
    for n in needles:
        assert n in err, (n, err)
    assert "plant ready" not in res.stdout


def test_bad_config_file_key_and_nested_key(tmp_path: Path) -> None:
    f = tmp_path / "plant.toml"
    f.write_text('vehicle = "drone2"\nlockstep_timeout = 3\n[px4]\ncom_of_loss_t = 1.0\n')
    res = _run(["--config", str(f)], "plant-sim")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    err = " ".join(res.stderr.split())
    assert "unknown key 'lockstep_timeout'" in err and "lockstep_timeout_s" in err
    assert "unknown key 'px4.com_of_loss_t'" in err and "com_of_loss_t_s" in err
    f.write_text("vehicle = [\n")
    res = _run(["--config", str(f)], "plant-sim")
    assert res.returncode == 2 and "not valid TOML" in res.stderr


def test_config_round_trip_and_examples() -> None:
    fleets = 0
    for path in sorted(DATA.glob("*.toml")):
        if is_fleet(tomllib.loads(path.read_text(encoding="utf-8"))):
            fleet = load_fleet_config(path)
            assert make_fleet_config(tomllib.loads(fleet_to_toml(fleet))) == fleet, path
            fleets += 1
            continue
        cfg = load_config(path)
        assert make_config(tomllib.loads(to_toml(cfg))) == cfg, path
    assert fleets >= 1, "no fleet example in plant_sim/data"
    cfg = make_config({"vehicle": "v7", "sources": [], "duration_s": 3.5, "px4": {"com_of_loss_t_s": 0.5}})
    back = make_config(tomllib.loads(to_toml(cfg)))
    assert back == cfg and back.sources == [] and back.px4.com_of_loss_t_s == 0.5
    assert make_config({}).sources[0].resolved_key("drone1") == "vrpn_mocap/drone1/pose"
    with pytest.raises(PlantConfigError, match="share the key"):
        make_config({"sources": [{}, {"key": "vrpn_mocap/drone1/pose"}]})
    with pytest.raises(PlantConfigError, match=r"physics_rate_hz=600 must be >= rate_hz=1000"):
        make_config({"rate_hz": 1000, "physics_rate_hz": 600})
    # The field names the ground station writes are the documented ones.
    assert {"vehicle", "autopilot", "airframe", "seed", "rate_hz", "physics_rate_hz", "lockstep",
            "lockstep_timeout_s", "mavlink", "zenoh_listen", "zenoh_connect", "zenoh_extra", "sources", "initial_pos_enu_m",
            "initial_yaw_rad", "duration_s", "truth_log", "signing_key", "px4", "ardupilot", "system_id"} == set(
        PlantConfig.model_fields)


@pytest.fixture
def plant_proc(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[str], list[str], int, str, Path]]:
    """`plant-sim` in real time as ArduPilot, config file overridden on the command line."""
    port, ep = free_udp_port(), f"tcp/127.0.0.1:{free_tcp_port()}"
    truth = tmp_path / "truth.csv"
    cfg = tmp_path / "plant.toml"
    cfg.write_text('vehicle = "drone7"\nautopilot = "px4"\nseed = 3\n')
    proc = subprocess.Popen(
        [str(BIN / "plant-sim"), "--config", str(cfg), "--autopilot", "ardupilot", "--mavlink",
         f"udpout:127.0.0.1:{port}", "--zenoh-listen", ep, "--truth-log", str(truth),
         "--source", "key=optitrack/drone7/pose,frame=yup,rate_hz=100,clock_offset_s=1000"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    lines: list[str] = []

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.rstrip("\n"))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        yield proc, lines, port, ep, truth
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
        reader.join(timeout=5)
        for f in (proc.stdout, proc.stderr):
            if f is not None:
                f.close()


def test_runs_prints_ready_and_stops_cleanly_on_sigint(
    plant_proc: tuple[subprocess.Popen[str], list[str], int, str, Path],
) -> None:
    proc, lines, port, ep, truth = plant_proc
    client = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=245, source_component=190)
    try:
        wait_for(lambda: "plant ready" in lines, 30, "plant ready")
        text = "\n".join(lines)
        assert ep in text and "optitrack/drone7/pose" in text and f"udpout:127.0.0.1:{port}" in text
        assert "ardupilot" in text and "sim/drone7/disturb" in text and str(truth) in text
        hb = client.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
        assert hb is not None and hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        poses: list[bytes] = []
        session = open_session(as_options(connect=[ep]))
        try:
            sub = session.declare_subscriber("optitrack/drone7/pose", lambda s: poses.append(s.payload.to_bytes()))
            wait_for(lambda: len(poses) >= 20, 20, "mocap samples")
            sub.undeclare()
        finally:
            session.close()
        pose = decode_pose_stamped(poses[-1])
        assert pose.stamp_s > 1000.0 and pose.position[1] == pytest.approx(0.0, abs=0.01)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 0
        assert proc.stderr is not None and "Traceback" not in proc.stderr.read()
    finally:
        client.close()
    rows = truth.read_text().splitlines()
    assert rows[0] == TRUTH_HEADER and len(rows) > 10
    assert rows[-1].count(",") == TRUTH_HEADER.count(",") and rows[-1].endswith(",STABILIZE,1")
    wait_for(lambda: any(line.startswith("plant stopped:") for line in lines), 5, "summary line")


def test_sigterm_and_duration_end_cleanly(tmp_path: Path) -> None:
    port, ep = free_udp_port(), f"tcp/127.0.0.1:{free_tcp_port()}"
    res = _run(["sim", "--duration", "0.5", "--quiet", "--mavlink", f"udpout:127.0.0.1:{port}",
                "--zenoh-listen", ep, "--truth-log", str(tmp_path / "t.csv")])
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "plant ready"  # --quiet: only the line the ground station waits for
    assert len((tmp_path / "t.csv").read_text().splitlines()) == 1 + 61  # t = 0 .. 0.5 s at 120 Hz
    proc = subprocess.Popen([str(BIN / "gcs"), "sim", "--mavlink", f"udpout:127.0.0.1:{port}", "--zenoh-listen", ep,
                             "--lockstep", "--vehicle", "v2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert proc.stdout is not None
        seen = []
        for line in proc.stdout:
            seen.append(line)
            if line.strip() == "plant ready":
                break
        assert any(simproto.clock_key("v2") in line for line in seen)
        proc.send_signal(signal.SIGTERM)  # lockstep with nobody answering: still stops at once
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for f in (proc.stdout, proc.stderr):
            if f is not None:
                f.close()


def test_port_in_use_is_one_sentence() -> None:
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    holder = open_session(as_options(listen=[ep]))
    try:
        res = _run(["sim", "--duration", "0.2", "--zenoh-listen", ep, "--mavlink", f"udpout:127.0.0.1:{free_udp_port()}"])
    finally:
        holder.close()
    assert res.returncode != 0 and "Traceback" not in res.stderr
    assert res.returncode == 4 and res.stderr.splitlines() == [
        f"error: cannot listen on {ep}: the port is in use by another program (another gcs sim or gcs fly --sim? give "
        "this plant another with --zenoh-listen tcp/127.0.0.1:PORT)"]
