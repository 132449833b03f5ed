"""Recordings are never overwritten, carry their status, and read on one clock.

* ``--record`` onto an existing recording is refused and leaves it byte-identical; ``--record-suffix``
  records into ``DIR-2`` instead.
* ``gcs runs`` lists completed, aborted, in-progress and unfinished recordings side by side: real
  ``gcs fly`` processes, one still flying while it is listed, one killed with SIGKILL.
* The console, events.jsonl and the dashboard's event log stamp events with one flight clock
  (``time_s``, never decreasing), with the trajectory time beside it once tracking started; a clean
  start-up says nothing alarming (no mocap rejections, no refusals).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.helpers import free_tcp_port, free_udp_port, reap, tree_state, wait_for

pytestmark = pytest.mark.e2e
ENV = {**{k: v for k, v in os.environ.items() if k != "GCS_DEBUG"}, "COLUMNS": "250", "NO_COLOR": "1"}


def _ports() -> list[str]:
    return ["--mavlink", f"udpin:127.0.0.1:{free_udp_port()}", "--zenoh-connect", f"tcp/127.0.0.1:{free_tcp_port()}",
            "--disturb-endpoint", "none"]


def gcs(*args: str, timeout_s: float = 240.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gcs", *args], capture_output=True, text=True, timeout=timeout_s,
                          env=ENV, stdin=subprocess.DEVNULL)


def _events(rec: Path) -> list[dict[str, Any]]:
    path = rec / "events.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def _metrics(rec: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((rec / "metrics.json").read_text())
    return data


@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen[str]]]:
    started: list[subprocess.Popen[str]] = []
    try:
        yield started
    finally:
        for p in started:
            reap(p)


def test_record_onto_a_recording_is_refused_and_leaves_it_byte_identical(tmp_path: Path) -> None:
    rec = tmp_path / "run"
    first = gcs("fly", "--sim", "--lockstep", "--traj", "hover", "--duration", "1", "--quiet", "--record", str(rec),
                *_ports())
    assert first.returncode == 0, first.stderr
    before = tree_state(tmp_path)
    again = gcs("fly", "--sim", "--lockstep", "--traj", "circle", "--duration", "1", "--quiet", "--record", str(rec),
                *_ports())
    assert again.returncode == 2
    assert again.stderr.splitlines() == [
        f"error: {rec} holds a recording already (metrics.json, samples.parquet, events.jsonl, config.json, "
        "config.toml, flight.rrd, truth.csv); a recording is never overwritten: give another --record folder, or "
        "add --record-suffix to record into run-2"]
    assert tree_state(tmp_path) == before
    # --record-suffix: the next free DIR-N, the old recording still untouched.
    suffixed = gcs("fly", "--sim", "--lockstep", "--traj", "circle", "--duration", "1", "--quiet", "--record",
                   str(rec), "--record-suffix", *_ports())
    assert suffixed.returncode == 0, suffixed.stderr
    assert f"recording: {tmp_path / 'run-2'}" in " ".join(suffixed.stdout.split())
    assert {k: v for k, v in tree_state(tmp_path).items() if not k.startswith(str(tmp_path / "run-2"))} == before
    new = _metrics(tmp_path / "run-2")
    assert new["trajectory"] == "circle" and new["status"] == "completed"
    assert json.loads((tmp_path / "run-2" / "config.json").read_text())["record"]["dir"] == str(tmp_path / "run-2")
    assert _metrics(rec)["trajectory"] == "hover"
    # Each flight wrote its own events only: none of the second's went into the first's events.jsonl.
    assert all("circle" not in e["text"] for e in _events(rec))


def _row(stdout: str, folder: str) -> list[str]:
    rows = [line for line in stdout.splitlines() if line.strip("│| ").startswith(folder + " ")]
    assert len(rows) == 1, f"no single row for {folder} in:\n{stdout}"
    return [c.strip() for c in rows[0].replace("│", "|").split("|") if c.strip()]


def test_runs_lists_completed_aborted_in_progress_and_unfinished_side_by_side(
        tmp_path: Path, procs: list[subprocess.Popen[str]]) -> None:
    root = tmp_path / "recordings"
    done = gcs("fly", "--sim", "--lockstep", "--traj", "hover", "--duration", "1", "--quiet",
               "--record", str(root / "a_completed"), *_ports())
    assert done.returncode == 0, done.stderr
    impatient = tmp_path / "impatient.toml"
    impatient.write_text("[mavlink]\nheartbeat_timeout_s = 1.0\n")
    nobody = gcs("fly", "--config", str(impatient), "--quiet", "--record", str(root / "b_aborted"), *_ports())
    assert nobody.returncode == 3 and "no heartbeat" in nobody.stderr
    flying = subprocess.Popen([sys.executable, "-m", "gcs", "fly", "--sim", "--lockstep", "--traj", "hover",
                               "--duration", "120", "--quiet", "--record", str(root / "c_flying"), *_ports()],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
                              stdin=subprocess.DEVNULL)
    procs.append(flying)
    killed = subprocess.Popen([sys.executable, "-m", "gcs", "fly", "--sim", "--lockstep", "--traj", "hover",
                               "--duration", "120", "--quiet", "--record", str(root / "d_killed"), *_ports()],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
                              stdin=subprocess.DEVNULL)
    procs.append(killed)
    for proc, folder in ((flying, "c_flying"), (killed, "d_killed")):
        def tracking(proc: subprocess.Popen[str] = proc, folder: str = folder) -> bool:
            assert proc.poll() is None, f"{folder} ended early"
            return any("-> track" in e["text"] for e in _events(root / folder))

        wait_for(tracking, 180.0, f"{folder} to track", poll_s=0.05)
    killed.kill()  # no clean-up at all: its metrics.json still says in progress
    killed.wait(30)
    listing = gcs("runs", str(root))
    assert listing.returncode == 0, listing.stderr
    assert _row(listing.stdout, "a_completed")[-1] == "completed"
    assert _row(listing.stdout, "b_aborted")[-1].startswith("aborted: no heartbeat from a vehicle within 1 s")
    assert _row(listing.stdout, "c_flying")[-1] == "in progress"
    assert _row(listing.stdout, "d_killed")[-1] == f"unfinished: the station (pid {killed.pid}) stopped without " \
        "closing it"
    # Each row has its own numbers: the completed flight's MAE, none yet for the others.
    completed = _metrics(root / "a_completed")
    assert _row(listing.stdout, "a_completed")[4] == f"{completed['metrics']['xy']['mae']:.4g}"
    assert _row(listing.stdout, "c_flying")[4] == "-"
    # The flight in progress, stopped with Ctrl-C, lands and closes its recording: aborted, and why.
    flying.send_signal(signal.SIGINT)
    out, err = flying.communicate(timeout=180)
    assert flying.returncode == 130, err
    after = gcs("runs", str(root))
    assert _row(after.stdout, "c_flying")[-1].startswith("aborted: Ctrl-C")
    # gcs report says the same under its table; gcs replay opens any of them.
    note = gcs("report", str(root / "d_killed"), "--no-plots")
    assert note.returncode == 0, note.stderr
    assert f"note: {root / 'd_killed'} is unfinished: the flight did not finish" in " ".join(note.stdout.split())
    assert gcs("replay", str(root / "c_flying"), "--print-command", "--out", str(tmp_path / "replay")).returncode == 0


def test_one_flight_clock_for_console_events_and_dashboard_and_a_quiet_start(tmp_path: Path) -> None:
    """A real-time flight (mocap mode: where start-up bursts of late samples came from), printed."""
    from rerun.chunk import RrdReader

    rec = tmp_path / "rec"
    proc = gcs("fly", "--sim", "--traj", "hover", "--duration", "2", "--record", str(rec), *_ports())
    assert proc.returncode == 0, proc.stderr
    events = _events(rec)
    clock = [e["time_s"] for e in events]
    assert clock == sorted(clock) and clock[0] == 0.0, clock
    track = next(i for i, e in enumerate(events) if e["kind"] == "phase" and "-> track" in e["text"])
    assert all(e["t"] is None for e in events[:track]), events[:track]
    assert all(isinstance(e["t"], float) for e in events[track:]) and events[track]["t"] == pytest.approx(0.0, abs=1e-9)
    # The console prints each event at the same flight-clock time (2 decimals), t beside it once tracking.
    console = [line for line in proc.stderr.splitlines() if re.match(r"^\s+\d+\.\d\d s  ", line)]
    assert len(console) == len(events), (console, events)
    for line, e in zip(console, events, strict=True):
        head = f"{e['time_s']:7.2f} s  " + (f"(t {e['t']:+.2f} s)  " if e["t"] is not None else "")
        assert line.startswith(head) and e["text"][:40] in " ".join(proc.stderr.split()), (line, e)
    # The dashboard's event log: the same stamp in front of each line.
    texts = [str(v[0]) for c in RrdReader(rec / "flight.rrd").store().stream() if c.entity_path == "/events"
             for n in c.to_record_batch().schema.names if n.endswith("TextLog:text")
             for v in c.to_record_batch().column(n).to_pylist()]
    for e in events:
        assert f"{e['time_s']:.2f} s  {e['kind']}: {e['text']}" in texts, e
    # A clean start says nothing alarming: no mocap rejections while the fusion forms its baseline, and no
    # refusal when nobody asked for anything.
    ready = next(i for i, e in enumerate(events) if "pre-flight checks passed" in e["text"])
    assert not [e for e in events[:ready] if e["kind"] in ("warning", "error")], events[:ready]
    assert "rejected" not in proc.stderr.split("pre-flight checks passed")[0] and "refused" not in proc.stderr
    source = _metrics(rec)["sources"][0]
    assert set(source) >= {"accepted", "rejected", "settling"}
