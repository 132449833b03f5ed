"""Disturbances: the schedule parser and the command-side model (gcs.core.disturbances), their Zenoh
edge (gcs.io.disturb_zenoh) against real Zenoh sessions on 127.0.0.1 and the real ``gcs disturb``
client, and end to end: ``gcs fly --sim --lockstep`` poked by ``gcs disturb`` subprocesses, checked
from the flight's samples.parquet, events.jsonl, metrics.json and flight.rrd."""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from rerun.chunk import RrdReader

from gcs.cli.disturb import DisturbError, Target, send_disturbance
from gcs.core.disturbances import (
    FORCE_GAIN,
    IMPULSE_DECAY_S,
    WIND_GAIN,
    CommandDisturber,
    DisturbScheduleError,
    parse_schedule_item,
    to_scheduled,
)
from gcs.io.disturb_zenoh import REFUSED_WITHOUT_FLAG, CommandDisturbServer, PlantDisturbSender
from gcs.wire import simproto
from gcs.wire.zenoh_conf import as_options, open_session
from tests.helpers import free_tcp_port, free_udp_port, wait_for

# --- the schedule ---------------------------------------------------------------------------------


@pytest.mark.parametrize(("spec", "item"), [
    ("t=20 impulse z -0.4", {"t_s": 20.0, "kind": "impulse", "axis": "z", "value": -0.4, "target": "plant"}),
    ("t=5 force yaw 0.02 10", {"t_s": 5.0, "kind": "force", "axis": "yaw", "value": 0.02, "duration_s": 10.0,
                               "target": "plant"}),
    ("t=30 wind 2 90 20 moderate", {"t_s": 30.0, "kind": "wind", "speed_mps": 2.0, "direction_deg": 90.0,
                                    "duration_s": 20.0, "turbulence": "moderate", "target": "plant"}),
    ("t=30 wind 2 90", {"t_s": 30.0, "kind": "wind", "speed_mps": 2.0, "direction_deg": 90.0, "target": "plant"}),
    ("t=40 clear target=command", {"t_s": 40.0, "kind": "clear", "target": "command"}),
])
def test_schedule_items_parse(spec: str, item: dict[str, Any]) -> None:
    assert parse_schedule_item(spec) == item
    s = to_scheduled(item, 3)
    assert s.t_s == item["t_s"] and s.target == item["target"] and s.dist.id == "schedule-3"


@pytest.mark.parametrize(("spec", "message"), [
    ("impulse z -0.4", "must start with t=SECONDS"),
    ("t=x impulse z 1", "t 'x' is not a number"),
    ("t=-1 impulse z 1", "t_s=-1.0 must be a finite time >= 0 s"),
    ("t=2 impluse z 1", "kind 'impluse' must be one of impulse, force, wind, clear"),
    ("t=2 impulse z", "expected t=SECONDS impulse AXIS VALUE"),
    ("t=2 impulse w 1", "axis='w' must be one of x, y, z, yaw"),
    ("t=2 force z 100 1", "value=100.0 must be a finite number in [-50.0, 50.0]"),
    ("t=2 impulse z 1 target=fan", "target 'fan' must be plant or command"),
    ("t=2 wind 2 90 severe target=command", "turbulence='severe' is not modelled on --target command"),
    ("t=2 impulse z nan", "value must be finite"),
])
def test_schedule_errors_name_the_problem(spec: str, message: str) -> None:
    with pytest.raises(DisturbScheduleError) as exc:
        parse_schedule_item(spec)
    assert message in str(exc.value) and spec in str(exc.value)


# --- the command-side model ------------------------------------------------------------------------


def test_impulse_decays_linearly_over_half_a_second() -> None:
    d = CommandDisturber()
    d.apply(simproto.Disturbance(kind="impulse", axis="z", value=-0.4), 10.0)
    assert d.offset(10.0)["z"] == pytest.approx(-0.4)
    assert d.offset(10.0 + IMPULSE_DECAY_S / 2)["z"] == pytest.approx(-0.2)
    assert d.offset(10.0 + IMPULSE_DECAY_S)["z"] == 0.0
    assert not d.any_active


def test_force_and_wind_offsets_and_clear() -> None:
    d = CommandDisturber()
    d.apply(simproto.Disturbance(kind="force", axis="yaw", value=0.02, duration_s=10.0), 0.0)
    d.apply(simproto.Disturbance(kind="wind", speed_mps=2.0, direction_deg=90.0), 1.0)
    off = d.offset(5.0)
    assert off["yaw"] == pytest.approx(0.02 * FORCE_GAIN["yaw"]) and 0.2 < off["yaw"] < 0.3
    assert off["x"] == pytest.approx(0.0, abs=1e-12) and off["y"] == pytest.approx(2.0 * WIND_GAIN)
    d.apply(simproto.Disturbance(kind="wind", speed_mps=1.0, direction_deg=180.0), 6.0)  # replaces the wind
    assert d.offset(7.0)["x"] == pytest.approx(-WIND_GAIN) and d.offset(7.0)["y"] == pytest.approx(0.0, abs=1e-12)
    assert d.offset(10.5)["yaw"] == 0.0  # the force's 10 s are over
    d.apply(simproto.Disturbance(kind="clear"), 11.0)
    assert d.offset(11.0) == {"x": 0.0, "y": 0.0, "z": 0.0, "yaw": 0.0}
    assert FORCE_GAIN["x"] == pytest.approx(0.27 / 0.55) and WIND_GAIN == pytest.approx(0.23 * 0.27 / 0.55)
    with pytest.raises(simproto.DisturbanceError, match="not modelled"):
        d.apply(simproto.Disturbance(kind="wind", speed_mps=1.0, direction_deg=0.0, turbulence="light"), 12.0)
    assert all(math.isfinite(v) for v in d.offset(12.0).values())


# --- the Zenoh edge ----------------------------------------------------------------------------------


@pytest.fixture
def flight_session() -> Iterator[tuple[str, Any]]:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = open_session(as_options(listen=[ep]))
    try:
        yield ep, session
    finally:
        session.close()


def test_command_target_is_refused_without_the_flag(flight_session: tuple[str, Any]) -> None:
    ep, session = flight_session
    server = CommandDisturbServer(session, "drone1", allowed=False)
    server.open()
    try:
        with pytest.raises(DisturbError) as exc:
            send_disturbance(simproto.Disturbance(kind="impulse", axis="x", value=0.3), connect=[ep],
                             target=Target.command, timeout_s=10)
        assert REFUSED_WITHOUT_FLAG in str(exc.value) and "gcs/drone1/disturb refused" in str(exc.value)
        assert server.counters == {"received": 1, "applied": 0, "refused": 1}
        assert server.take() == []
    finally:
        server.close()


def test_command_target_is_queued_for_the_loop_and_acknowledged(flight_session: tuple[str, Any]) -> None:
    ep, session = flight_session
    server = CommandDisturbServer(session, "drone1", allowed=True)
    server.open()
    disturber = CommandDisturber()
    stop = threading.Event()

    def loop() -> None:  # the flight loop's part: take, apply at this tick's time, reply
        while not stop.is_set():
            for dist, query in server.take():
                disturber.apply(dist, 42.0)
                server.ack(query, dist, sim_time_s=42.0, step=5040)
            stop.wait(0.005)

    t = threading.Thread(target=loop)
    t.start()
    try:
        ack = send_disturbance(simproto.Disturbance(kind="impulse", axis="x", value=0.3, id="k1"), connect=[ep],
                               target=Target.command, timeout_s=10)
        assert ack["ok"] is True and ack["sim_time_s"] == 42.0 and ack["step"] == 5040
        assert ack["target"] == "command" and ack["id"] == "k1"
        assert disturber.offset(42.0)["x"] == pytest.approx(0.3)
        # What the model cannot do is refused on Zenoh's thread, with the reason.
        with pytest.raises(DisturbError, match="not modelled on --target command"):
            send_disturbance(simproto.Disturbance(kind="wind", speed_mps=1.0, direction_deg=0.0, turbulence="severe"),
                             connect=[ep], target=Target.command, timeout_s=10)
    finally:
        stop.set()
        t.join(5)
        server.close()
    assert server.counters == {"received": 2, "applied": 1, "refused": 1}


def test_closing_refuses_what_is_still_queued(flight_session: tuple[str, Any]) -> None:
    ep, session = flight_session
    server = CommandDisturbServer(session, "drone1", allowed=True)
    server.open()
    result: list[BaseException | dict[str, Any]] = []

    def ask() -> None:
        try:
            result.append(send_disturbance(simproto.Disturbance(kind="clear"), connect=[ep], target=Target.command,
                                           timeout_s=10))
        except DisturbError as exc:
            result.append(exc)

    t = threading.Thread(target=ask)
    t.start()
    try:
        wait_for(lambda: server.counters["received"] == 1, 10.0, "the request to arrive")
    finally:
        server.close()
        t.join(15)
    assert len(result) == 1 and isinstance(result[0], DisturbError)
    assert "the flight ended before the disturbance was applied" in str(result[0])


def test_plant_sender_reports_acks_and_silence(flight_session: tuple[str, Any]) -> None:
    ep, plant = flight_session  # here the listening session plays the plant
    seen: list[simproto.Disturbance] = []

    def on_query(query: Any) -> None:
        dist = simproto.Disturbance.from_json(query.payload.to_bytes())
        seen.append(dist)
        query.reply(query.key_expr, simproto.ack_json(dist, sim_time_s=3.25, step=390))

    queryable = plant.declare_queryable(simproto.disturb_key("drone1"), on_query)
    gcs = open_session(as_options(connect=[ep]))
    results: list[tuple[simproto.Disturbance, dict[str, Any] | None, str | None]] = []
    sender = PlantDisturbSender(gcs, "drone1", lambda d, a, e: results.append((d, a, e)), timeout_s=2.0)
    other = PlantDisturbSender(gcs, "nobody", lambda d, a, e: results.append((d, a, e)), timeout_s=0.5)
    sender.open()
    other.open()
    try:
        wait_for(lambda: _routed(gcs, simproto.disturb_key("drone1")), 10.0, "the plant's queryable to be routed")
        sender.send(simproto.Disturbance(kind="impulse", axis="z", value=-0.4, id="s0", source="schedule"))
        other.send(simproto.Disturbance(kind="clear"))
        wait_for(lambda: len(results) == 2, 10.0, "both results")
    finally:
        sender.close()
        other.close()
        queryable.undeclare()
        gcs.close()
    by_id = {d.id: (a, e) for d, a, e in results}
    ack, err = by_id["s0"]
    assert err is None and ack is not None and ack["sim_time_s"] == 3.25 and ack["source"] == "schedule"
    ack, err = by_id[""]
    assert ack is None and err == "no plant answered on sim/nobody/disturb within 0.5 s"
    assert [d.id for d in seen] == ["s0"]


def _routed(session: Any, key: str) -> bool:
    querier = session.declare_querier(key)
    try:
        return bool(querier.matching_status.matching)
    finally:
        querier.undeclare()


# --- end to end: gcs fly --sim --lockstep, poked with gcs disturb ------------------------------------

FLY_TIMEOUT_S = 240.0
#: After a -0.5 m/s vertical kick the height error must fall back under this bound (m) ...
RECOVERED_Z_M = 0.02
#: ... within this much sim time after the kick (s), and stay under it to the end of tracking.
RECOVERY_S = 3.0
#: The flight hears a plant's acknowledgement (sim/V/events) on the tick after the step it took
#: effect at: the plant publishes it before that step's clock tick, and the flight subscribes in
#: order (s, one tick plus rounding) ...
HEARD_WITHIN_S = 1.5 / 120
#: ... and a scheduled plant disturbance takes effect this soon after it is due (s). Usually on the
#: next step; but the request and the event cross threads and Zenoh while lockstep runs at a few
#: times real time, so a busy machine's scheduling delays show up as sim time.
SCHEDULED_WITHIN_S = 0.5


@dataclass
class LiveFlight:
    """A ``gcs fly --sim --lockstep`` subprocess: its plant's Zenoh endpoint and the flight's own
    endpoint for ``--target command``."""

    proc: subprocess.Popen[str]
    rec: Path
    zenoh: str
    command_zenoh: str

    def events(self) -> list[dict[str, Any]]:
        path = self.rec / "events.jsonl"
        if not path.exists():
            return []
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]

    def tracking(self) -> bool:
        return any(e["kind"] == "phase" and re.search(r"-> track\b", e["text"]) for e in self.events())


@contextlib.contextmanager
def lockstep_flight(rec: Path, *extra: str) -> Iterator[LiveFlight]:
    zenoh, command_zenoh = f"tcp/127.0.0.1:{free_tcp_port()}", f"tcp/127.0.0.1:{free_tcp_port()}"
    cmd = [sys.executable, "-m", "gcs", "fly", "--sim", "--lockstep", "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}",
           "--zenoh-connect", zenoh, "--disturb-endpoint", command_zenoh, "--viewer", "none", "--record", str(rec),
           "--quiet", *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
                            env={**os.environ, "COLUMNS": "200"})
    try:
        yield LiveFlight(proc, rec, zenoh, command_zenoh)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # lands the vehicle; the plant child is stopped by gcs fly
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def disturb_cli(zenoh: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gcs", "disturb", *args, "--zenoh-connect", zenoh, "--timeout", "10"],
                          capture_output=True, text=True, timeout=60)


def finish(flight: LiveFlight) -> tuple[str, str]:
    out, err = flight.proc.communicate(timeout=FLY_TIMEOUT_S)
    assert flight.proc.returncode == 0, f"gcs fly exit {flight.proc.returncode}\n{out}\n{err}"
    return out, err


def samples(rec: Path) -> dict[str, np.ndarray]:
    table = pq.read_table(rec / "samples.parquet")
    return {n: np.asarray(table.column(n).to_numpy(zero_copy_only=False)) for n in table.column_names}


def marks(s: dict[str, np.ndarray]) -> list[tuple[int, str]]:
    return [(i, str(v)) for i, v in enumerate(s["disturbance"]) if isinstance(v, str)]


@pytest.fixture(scope="module")
def poked(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One lockstep hover flight allowing command disturbances, poked from the CLI during tracking:
    a plant impulse z -0.5 m/s, then a command-side impulse x 0.3 m/s."""
    rec = tmp_path_factory.mktemp("poked") / "rec"
    with lockstep_flight(rec, "--traj", "hover", "--duration", "24", "--allow-command-disturb") as flight:
        wait_for(flight.tracking, 120.0, "the flight to reach the tracking phase")
        plant = disturb_cli(flight.zenoh, "impulse", "--axis", "z", "--value", "-0.5")
        command = disturb_cli(flight.command_zenoh, "impulse", "--axis", "x", "--value", "0.3", "--target", "command")
        out, err = finish(flight)
    return {"rec": rec, "plant": plant, "command": command, "stdout": out, "stderr": err}


def _ack_time(proc: subprocess.CompletedProcess[str], clock: str = "sim time") -> float:
    """The time the acknowledgement gives: the plant's sim time, or a flight's own flight time."""
    m = re.search(rf"applied at {clock} ([0-9.]+) s \((step|tick) (\d+)\)", proc.stdout)
    assert proc.returncode == 0 and m, f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    return float(m.group(1))


@pytest.mark.e2e
def test_plant_disturbance_is_acknowledged_recorded_and_recovered(poked: dict[str, Any]) -> None:
    t_ack = _ack_time(poked["plant"])
    assert "[plant]" in poked["plant"].stdout
    s = samples(poked["rec"])
    plant_marks = [(i, m) for i, m in marks(s) if m == "impulse z -0.5 [plant, cli]"]
    assert len(plant_marks) == 1, marks(s)
    i = plant_marks[0][0]
    # Heard soon after the sim time the plant applied it (lockstep: the flight clock is the sim clock).
    assert 0.0 <= s["clock_s"][i] - t_ack <= HEARD_WITHIN_S, (s["clock_s"][i], t_ack)
    assert s["phase"][i] == "track"
    ev = [e for e in _events(poked["rec"]) if e["kind"] == "disturbance" and "applied by the plant" in e["text"]]
    assert len(ev) == 1 and f"at sim time {t_ack:.3f} s" in ev[0]["text"]
    assert 0.0 <= s["t"][i] - ev[0]["t"] <= HEARD_WITHIN_S
    # The kick shows, then the height error is back under the bound within RECOVERY_S and stays there.
    track = s["phase"] == "track"
    ez = np.abs(s["z_ref"] - s["z"])
    clock = s["clock_s"]
    after = track & (clock >= t_ack)
    kicked = after & (clock <= t_ack + 1.0)
    assert ez[kicked].max() > 1.5 * RECOVERED_Z_M, ez[kicked].max()
    late = after & (clock >= t_ack + RECOVERY_S)
    assert late.sum() > 120 and ez[late].max() < RECOVERED_Z_M, ez[late].max()
    # And the dashboard recording has it in its event log.
    texts = [v[0] for c in RrdReader(poked["rec"] / "flight.rrd").store().stream() if c.entity_path == "/events"
             for n in c.to_record_batch().schema.names if n.endswith("TextLog:text")
             for v in c.to_record_batch().column(n).to_pylist()]
    # Stamped with the flight clock, as the console and events.jsonl stamp it.
    ev_time = [e["time_s"] for e in _events(poked["rec"]) if "impulse z -0.5 applied by the plant" in e["text"]]
    assert any(t.startswith(f"{ev_time[0]:.2f} s  disturbance: impulse z -0.5 applied by the plant") for t in texts), texts


@pytest.mark.e2e
def test_command_target_is_applied_with_the_flag(poked: dict[str, Any]) -> None:
    t_ack = _ack_time(poked["command"], "flight time")  # the flight answers on its own clock
    assert "[command]" in poked["command"].stdout
    s = samples(poked["rec"])
    cmd_marks = [i for i, m in marks(s) if m == "impulse x 0.3 [command, cli]"]
    assert len(cmd_marks) == 1, marks(s)
    i = cmd_marks[0]
    assert s["time_s"][i] == pytest.approx(t_ack, abs=0.0006)  # applied and recorded on the same tick (the CLI prints ms)
    # The offset decays linearly over 0.5 s; the command sent carries it; the laws' share does not.
    t = s["time_s"]
    assert s["u_dist_x"][i] == pytest.approx(0.3, abs=0.3 / 60 + 1e-9)
    gone = t >= t[i] + 0.5 + 1 / 120
    assert np.all(s["u_dist_x"][gone] == 0.0)
    window = (t >= t[i]) & (t < t[i] + 0.5)
    assert np.allclose(s["u_x"][window], s["u_raw_x"][window] + s["u_dist_x"][window], atol=1e-9)
    # The vehicle was pushed east, and came back.
    ex = s["x"] - s["x_ref"]
    assert ex[(t >= t[i]) & (t <= t[i] + 1.0)].max() > 0.02
    metrics = json.loads((poked["rec"] / "metrics.json").read_text())
    assert metrics["disturbances"]["command_requests"] == {"received": 1, "applied": 1, "refused": 0}


@pytest.mark.e2e
def test_report_and_replay_on_the_poked_flight(poked: dict[str, Any], tmp_path: Path) -> None:
    rec = poked["rec"]
    out = tmp_path / "m.json"
    proc = subprocess.run([sys.executable, "-m", "gcs", "report", str(rec), "--json", str(out), "--plots",
                           str(tmp_path / "plots")], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "COLUMNS": "200"})
    assert proc.returncode == 0, proc.stderr
    saved = json.loads((rec / "metrics.json").read_text())["metrics"]
    recomputed = json.loads(out.read_text())[str(rec)]
    for ch in ("x", "y", "z", "yaw", "xy"):
        for m in ("mae", "iae", "itae"):
            assert recomputed[ch][m] == pytest.approx(saved[ch][m], rel=1e-9), (ch, m)
    assert "impulse z -0.5 [plant, cli]" in proc.stdout and "impulse x 0.3 [command, cli]" in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "gcs", "replay", str(rec), "--out", str(tmp_path / "replay"),
                           "--print-command"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split()[1:] == [str(rec / "flight.rrd"), str(tmp_path / "replay" / "dashboard.rbl")]
    # The dashboard's cost was measured and nothing was lost.
    cost = json.loads((rec / "metrics.json").read_text())["rerun"]
    assert cost["dropped"] == 0 and cost["failures"] == 0
    assert 0.0 < cost["loop_us_per_tick"] and 0.0 < cost["writer_us_per_tick"]
    # The live flight logged the documented dashboard entities.
    entities = {str(p) for p in RrdReader(rec / "flight.rrd").store().schema().entity_paths()}
    expected = {f"/channels/{ch}/{s}" for ch in ("z", "yaw", "x", "y") for s in ("ref", "actual", "error", "cmd")}
    expected |= {"/world/vehicle", "/world/geofence", "/world/path/reference", "/world/path/actual", "/events",
                 "/loop/latency_ms", "/loop/overruns", "/health/vrpn_mocap_drone1_pose/rate_hz",
                 "/health/vrpn_mocap_drone1_pose/age_ms", "/health/vrpn_mocap_drone1_pose/rejected"}
    assert expected <= entities, expected - entities
    rows = {}
    for c in RrdReader(rec / "flight.rrd").store().stream():
        if not c.is_static:
            rows[c.entity_path] = rows.get(c.entity_path, 0) + c.num_rows
    n = len(samples(rec)["t"])
    assert rows["/channels/z/ref"] == n and rows["/loop/overruns"] == n
    assert 0.08 * n / 1.2 <= rows["/health/vrpn_mocap_drone1_pose/rate_hz"] <= n / 12 + 2  # ~10 Hz of 120 Hz ticks


@pytest.mark.e2e
def test_command_target_refused_without_the_flag_and_the_schedule_applies(tmp_path: Path) -> None:
    cfg = tmp_path / "flight.toml"
    cfg.write_text('[[disturbances]]\nt_s = 6.0\nkind = "force"\naxis = "yaw"\nvalue = 0.02\nduration_s = 1.0\n')
    rec = tmp_path / "rec"
    with lockstep_flight(rec, "--config", str(cfg), "--traj", "hover", "--duration", "16",
                         "--disturb", "t=2 impulse z -0.4", "--disturb", "t=4 impulse y 0.3 target=command") as flight:
        wait_for(flight.tracking, 120.0, "the flight to reach the tracking phase")
        refused = disturb_cli(flight.command_zenoh, "impulse", "--axis", "x", "--value", "0.3", "--target", "command")
        finish(flight)
    assert refused.returncode != 0 and "Traceback" not in refused.stderr
    err = " ".join(refused.stderr.split())
    assert "gcs/drone1/disturb refused the disturbance" in err and "--allow-command-disturb" in err, err
    s = samples(rec)
    got = {m: float(s["t"][i]) for i, m in marks(s)}
    assert set(got) == {"impulse z -0.4 [plant, schedule]", "impulse y 0.3 [command, schedule]",
                        "force yaw 0.02 for 1 s [plant, schedule]"}, got
    # Each at its trajectory time: a command-side one on the first tick at or after it; a plant one
    # takes effect (the event's time: the plant's step) soon after, and is heard soon after that.
    assert 4.0 <= got["impulse y 0.3 [command, schedule]"] <= 4.0 + 1 / 120 + 1e-9
    applied = {e["text"].split(" applied by the plant")[0]: e["t"] for e in _events(rec)
               if e["kind"] == "disturbance" and " applied by the plant" in e["text"]}
    for due, what in ((2.0, "impulse z -0.4"), (6.0, "force yaw 0.02 for 1 s")):
        assert due <= applied[what] <= due + SCHEDULED_WITHIN_S, (what, applied[what])
        assert 0.0 <= got[f"{what} [plant, schedule]"] - applied[what] <= HEARD_WITHIN_S
    metrics = json.loads((rec / "metrics.json").read_text())
    assert metrics["disturbances"]["command_requests"] == {"received": 1, "applied": 0, "refused": 1}
    assert metrics["disturbances"]["scheduled"] == metrics["disturbances"]["scheduled_sent"] == 3
    # The recording's configuration flies the same schedule again.
    import tomllib

    again = tomllib.loads((rec / "config.toml").read_text())["disturbances"]
    assert [(d["t_s"], d["kind"], d.get("target")) for d in again] == [
        (6.0, "force", "plant"), (2.0, "impulse", "plant"), (4.0, "impulse", "command")]


def _events(rec: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (rec / "events.jsonl").read_text().splitlines() if line.strip()]


def test_command_session_falls_back_when_its_port_is_taken(flight_session: tuple[str, Any]) -> None:
    from gcs.io.disturb_zenoh import open_command_session

    taken, _ = flight_session
    session, problem = open_command_session(as_options(), taken)
    try:
        assert problem is not None and f"cannot listen on {taken}" in problem and "in use" in problem
    finally:
        session.close()
    free = f"tcp/127.0.0.1:{free_tcp_port()}"
    session, problem = open_command_session(as_options(), free)
    try:
        assert problem is None
        server = CommandDisturbServer(session, "drone1", allowed=False)
        server.open()
        with pytest.raises(DisturbError, match="--allow-command-disturb"):
            send_disturbance(simproto.Disturbance(kind="clear"), connect=[free], target=Target.command, timeout_s=10)
        server.close()
    finally:
        session.close()


def test_command_session_leaves_the_flights_own_listeners_alone(flight_session: tuple[str, Any]) -> None:
    """``gcs fly --zenoh-listen X``: the main session holds X; the command session must not listen on it."""
    from gcs.io.disturb_zenoh import open_command_session

    held, _ = flight_session
    session, problem = open_command_session(as_options(listen=[held]), f"tcp/127.0.0.1:{free_tcp_port()}")
    session.close()
    assert problem is None
