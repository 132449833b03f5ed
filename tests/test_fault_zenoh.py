"""A Zenoh router between the plant and the ground station restarts mid-flight (as a lab's zenohd or
bridge would after a crash or an update): both sessions lose their transport, reconnect, and the
flight holds on the mocap loss and resumes; a router that stays down longer than
``failsafe.land_after_s`` makes it land by the failsafe (MAVLink needs no Zenoh). Real time (the plant's own process, not lockstep: its clock ticks would
stop with the router too), asserted from the plant's truth.csv.

The router is a Python Zenoh session in router mode in its own process; ``down``/``up`` on its
stdin close its session and open a new one on the same endpoint. The restart test keeps it down
until the station has seen the outage (an instant restart can be shorter than the 0.1 s hold
threshold when both clients reconnect at once), then both sessions must reconnect
(``connect/retry``)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.helpers import free_tcp_port, reap, wait_for
from tests.test_fault_tools import PlantProc, plants  # noqa: F401  (fixture)
from tests.test_fly_e2e import events, read_samples, read_truth

_ROUTER = textwrap.dedent("""
    import sys, time
    from gcs.wire.zenoh_conf import as_options, open_session
    endpoint = sys.argv[1]
    session = open_session(as_options(listen=[endpoint], mode="router"))
    print("router ready", flush=True)
    for line in sys.stdin:
        cmd = line.strip()
        if cmd in ("restart", "down") and session is not None:
            session.close()
            session = None
        if cmd in ("restart", "up") and session is None:
            session = open_session(as_options(listen=[endpoint], mode="router"))
        print({"restart": "router restarted", "down": "router down", "up": "router up"}.get(cmd, "?"), flush=True)
    if session is not None:
        session.close()
""")

# Reconnect quickly (zenoh's default first retry is after 1 s); the whole object, as zenoh has no
# default one to insert single fields into.
RECONNECT = {"connect/retry": {"period_init_ms": 100, "period_max_ms": 200, "period_increase_factor": 1}}
# Both ends are clients of the router: a router does not forward between peers that, with gossip
# scouting off, never learn of each other.
CLIENT = {"mode": "client", **RECONNECT}


class Router:
    def __init__(self, endpoint: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", _ROUTER, endpoint], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        try:
            self._expect("router ready")
        except BaseException:
            self.stop()  # not in the ``routers`` fixture yet
            raise

    def _expect(self, text: str) -> None:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        assert text in line, f"router said {line!r}"

    def _say(self, cmd: str, answer: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()
        self._expect(answer)

    def restart(self) -> None:
        """Close the router's session and open a new one on the same endpoint at once."""
        self._say("restart", "router restarted")

    def down(self) -> None:
        """Close the router's session (its process stays, for :meth:`up`)."""
        self._say("down", "router down")

    def up(self) -> None:
        self._say("up", "router up")

    def stop(self) -> None:
        """End of stdin ends the router; SIGKILL after 10 s. Both pipes are closed either way."""
        if self.proc.poll() is None and self.proc.stdin is not None and not self.proc.stdin.closed:
            self.proc.stdin.close()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        elif self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        for stream in (self.proc.stdin, self.proc.stdout):
            if stream is not None:
                stream.close()


@pytest.fixture
def routers() -> Iterator[list[Router]]:
    started: list[Router] = []
    try:
        yield started
    finally:
        for r in started:
            r.stop()


def _toml_table(d: dict[str, Any]) -> str:
    def value(v: Any) -> str:
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"
        return json.dumps(v)

    return "\n".join(f"{json.dumps(k)} = {value(v)}" for k, v in d.items())


@pytest.mark.e2e
def test_router_restart_mid_flight_holds_then_resumes(tmp_path: Path, plants: list[PlantProc],  # noqa: F811
                                                      routers: list[Router]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = Router(endpoint)
    routers.append(router)
    plant = PlantProc(tmp_path, {"zenoh_listen": [], "zenoh_connect": [endpoint], "zenoh_extra": CLIENT})
    plants.append(plant)
    cfg = tmp_path / "flight.toml"
    cfg.write_text(f"[failsafe]\nland_after_s = 4.0\n\n[zenoh.extra]\n{_toml_table(CLIENT)}\n")
    rec = tmp_path / "rec"
    cmd = [sys.executable, "-m", "gcs", "fly", "--mavlink", plant.gcs_mavlink, "--zenoh-connect", endpoint,
           "--config", str(cfg), "--viewer", "none", "--record", str(rec), "--quiet", "--traj", "hover",
           "--duration", "12"]
    gcs = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = ""
    try:
        wait_for(lambda: gcs.poll() is None and any("approach -> track" in e["text"] for e in events(rec)), 120.0,
                 "the tracking phase", poll_s=0.1)
        # Down until the station has seen the outage (a restart at once can be shorter than the
        # 0.1 s hold threshold when both clients reconnect within it), then up again.
        router.down()
        try:
            wait_for(lambda: gcs.poll() is None and any(e["text"].startswith("track -> hold") for e in events(rec)),
                     60.0, "the hold on the mocap outage", poll_s=0.05)
        finally:
            router.up()
        _, err = gcs.communicate(timeout=120)
    finally:
        reap(gcs)
    plant.stop()
    err = " ".join(err.split())
    assert gcs.returncode == 0, err
    s, truth = read_samples(rec / "samples.parquet"), read_truth(plant.truth)
    runs = [p for i, p in enumerate(s["phase"]) if i == 0 or p != s["phase"][i - 1]]
    # The outage was seen (the mocap stopped), held through, and tracking resumed.
    i = runs.index("track")
    assert runs[i:i + 3] == ["track", "hold", "track"] and runs[-3:] == ["land", "landed", "done"], runs
    assert any("mocap back after" in e["text"] for e in events(rec))
    hold = s["phase"] == "hold"
    assert np.all(s["u_x"][hold] == 0.0) and np.all(s["u_z"][hold] == 0.0)
    # Held in place through the outage (true position), landed at the end.
    flying = (truth["z"] > 0.9) & (truth["armed"] == 1.0)
    assert float(np.max(np.hypot(truth["x"][flying], truth["y"][flying]))) < 0.1
    assert truth["landed"][-1] == 1.0 and truth["armed"][-1] == 0.0


@pytest.mark.e2e
def test_router_down_longer_than_land_after_lands_by_the_failsafe(tmp_path: Path, plants: list[PlantProc],  # noqa: F811
                                                                  routers: list[Router]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = Router(endpoint)
    routers.append(router)
    plant = PlantProc(tmp_path, {"zenoh_listen": [], "zenoh_connect": [endpoint], "zenoh_extra": CLIENT})
    plants.append(plant)
    cfg = tmp_path / "flight.toml"
    cfg.write_text(f"[failsafe]\nland_after_s = 1.5\n\n[zenoh.extra]\n{_toml_table(CLIENT)}\n")
    rec = tmp_path / "rec"
    cmd = [sys.executable, "-m", "gcs", "fly", "--mavlink", plant.gcs_mavlink, "--zenoh-connect", endpoint,
           "--config", str(cfg), "--viewer", "none", "--record", str(rec), "--quiet", "--traj", "hover",
           "--duration", "30"]
    gcs = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = ""
    try:
        wait_for(lambda: gcs.poll() is None and any("approach -> track" in e["text"] for e in events(rec)), 120.0,
                 "the tracking phase", poll_s=0.1)
        router.down()
        # No mocap: hold, then land by the failsafe over MAVLink, while the router is still down.
        wait_for(lambda: any("failsafe_land" in e["text"] for e in events(rec)), 60.0, "the failsafe landing",
                 poll_s=0.1)
        _, err = gcs.communicate(timeout=120)
        router.up()
    finally:
        reap(gcs)
    plant.stop()
    err = " ".join(err.split())
    assert gcs.returncode == 3, err
    assert "landed by the failsafe" in err and "Traceback" not in err
    s, truth = read_samples(rec / "samples.parquet"), read_truth(plant.truth)
    runs = [p for i, p in enumerate(s["phase"]) if i == 0 or p != s["phase"][i - 1]]
    assert runs[-5:] == ["track", "hold", "failsafe_land", "landed", "done"], runs
    # From the plant's truth: it landed where it hovered, and disarmed.
    assert truth["landed"][-1] == 1.0 and truth["armed"][-1] == 0.0 and truth["z"][-1] < 0.05
    flying = truth["z"] > 0.5
    assert float(np.max(np.hypot(truth["x"][flying], truth["y"][flying]))) < 0.15
    assert float(np.hypot(truth["x"][-1], truth["y"][-1])) < 0.15
