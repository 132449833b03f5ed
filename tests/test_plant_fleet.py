"""A fleet plant (N vehicles in one process) over the real transports, in lockstep.

Three ground-station stand-ins (``tests.plant_driver.LockstepDriver``, one per vehicle, each on its
own thread) fly three vehicles of ONE plant: each arms, takes off and flies its own setpoints; the
truth logs show independent motion. Also: each vehicle's clock is its own (an unanswered vehicle
does not hold the others), MAVLink system ids per vehicle, a vehicle whose loop raises stops the
fleet (in process and as ``plant-sim``, exit 1), and SIGTERM / SIGINT / SimChild.stop close
everything. ``test_lockstep_speed_*`` print sim s per wall s for 1, 3 and 10 vehicles.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from gcs.io.sim_child import SimChild
from gcs.wire import simproto
from gcs.wire.zenoh_conf import as_options, open_session
from plant_sim.config import FleetConfig, fleet_to_toml, make_fleet_config
from plant_sim.fleet import Fleet, FleetOpenError, FleetVehicleFailed
from tests.helpers import free_tcp_port, free_udp_port, wait_for
from tests.plant_driver import LockstepDriver, Setpoint, mavlink, px4_offboard_takeoff, read_truth

BIN = Path(sys.executable).parent


class FleetDriver(LockstepDriver):
    """A :class:`LockstepDriver` for a plant speaking as ``plant_system_id`` (the base assumes 1).

    Messages from any other system id are counted in ``foreign`` (a fleet's links must not mix).
    """

    def __init__(self, *, plant_system_id: int, **kw: Any) -> None:
        super().__init__(**kw)
        self.plant_system_id = plant_system_id
        self.foreign = 0

    def _take(self, msg: Any) -> None:
        if msg.get_type() == "BAD_DATA":
            return
        if msg.get_srcSystem() != self.plant_system_id or msg.get_srcComponent() != 1:
            if msg.get_srcSystem() != self.system_id:
                self.foreign += 1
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

    def _send_setpoint(self, ms: int) -> None:
        from gcs.wire.frames import enu_to_ned, yaw_rate_enu_to_ned

        sp = self.setpoint
        v = enu_to_ned(sp.vel_enu_mps)
        self.mav.set_position_target_local_ned_send(
            ms & 0xFFFFFFFF, self.plant_system_id, 1, sp.frame, sp.type_mask,
            0.0, 0.0, 0.0, float(v[0]), float(v[1]), float(v[2]), 0.0, 0.0, 0.0, 0.0,
            yaw_rate_enu_to_ned(sp.yaw_rate_radps),
        )
        self.stats.setpoints_sent += 1

    def _send_cmd(self, cmd: Any) -> None:
        p = list(cmd.params) + [0.0] * (7 - len(cmd.params))
        self.mav.command_long_send(self.plant_system_id, 1, cmd.command, 0, *p)


class FleetThread:
    """Runs ``Fleet.run`` on a thread; ``stop()`` ends it and re-raises what it raised."""

    def __init__(self, fleet: Fleet) -> None:
        self.fleet = fleet
        self.stop_event = threading.Event()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="fleet", daemon=True)
        self._started = False

    def _run(self) -> None:
        try:
            self.fleet.run(self.stop_event)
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
        if self._started:
            self._thread.join(60)
            assert not self._thread.is_alive(), "fleet thread did not stop within 60 s"
        if self.error is not None:
            raise self.error


def _fleet_data(n: int, ep: str, ports: list[int], tmp_path: Path | None, **top: Any) -> dict[str, Any]:
    data: dict[str, Any] = {"lockstep": True, "zenoh_listen": [ep], **top}
    if tmp_path is not None:
        data["truth_log"] = str(tmp_path / "truth_{vehicle}.csv")
    data["vehicle"] = [
        {"vehicle": f"drone{i + 1}", "mavlink": f"udpout:127.0.0.1:{ports[i]}",
         "initial_pos_enu_m": [2.0 * i, 0.0, 0.0]}
        for i in range(n)
    ]
    return data


def _drivers(cfg: FleetConfig, ep: str) -> list[FleetDriver]:
    return [
        FleetDriver(zenoh_connect=ep, mavlink_port=int(v.mavlink.rsplit(":", 1)[1]), vehicle=v.vehicle,
                    mocap_keys=[s.resolved_key(v.vehicle) for s in v.sources], plant_system_id=v.system_id)
        for v in cfg.vehicles
    ]


@contextmanager
def fleet_plant(n: int, tmp_path: Path | None, **top: Any) -> Iterator[tuple[Fleet, list[FleetDriver], FleetThread]]:
    """An N-vehicle lockstep fleet in this process (on a thread) and one driver per vehicle."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = make_fleet_config(_fleet_data(n, ep, [free_udp_port() for _ in range(n)], tmp_path, **top))
    fleet = Fleet(cfg)
    drivers = _drivers(cfg, ep)
    runner = FleetThread(fleet)
    try:
        # The stations' udpin sockets before the plant's udpout sockets: a plant socket bound to an
        # ephemeral port could otherwise take a port free_udp_port() handed out (a datagram thief).
        for d in drivers:
            d.open_mavlink()
        fleet.open()
        for d in drivers:
            d.open_zenoh()
        runner.start()
        yield fleet, drivers, runner
    finally:
        try:
            runner.stop()
        finally:
            for d in drivers:
                d.close()
            fleet.close()


def _in_threads(jobs: dict[str, Callable[[], None]]) -> None:
    """Run each job on its own thread; re-raise the first failure (naming its vehicle)."""
    errors: dict[str, BaseException] = {}

    def wrap(name: str, job: Callable[[], None]) -> None:
        try:
            job()
        except BaseException as exc:
            errors[name] = exc

    threads = [threading.Thread(target=wrap, args=(n, j), name=f"driver-{n}", daemon=True) for n, j in jobs.items()]
    for th in threads:
        th.start()
    for th in threads:
        th.join(90)
    assert not any(th.is_alive() for th in threads), "a driver thread did not finish within 90 s"
    for name, exc in errors.items():
        raise AssertionError(f"vehicle {name}: {exc!r}") from exc


# --- flying three vehicles -----------------------------------------------------------------------

# Per vehicle: take-off height (m), then a velocity (ENU m/s) and a yaw rate (rad/s) for 2 s.
PLANS = {
    "drone1": (1.0, (0.6, 0.0, 0.0), 0.0),
    "drone2": (1.5, (0.0, 0.6, 0.0), 0.0),
    "drone3": (2.0, (0.0, 0.0, 0.0), 0.5),
}


def test_three_vehicles_take_off_and_fly_their_own_setpoints(tmp_path: Path) -> None:
    with fleet_plant(3, tmp_path) as (fleet, drivers, runner):

        def flight(d: FleetDriver) -> Callable[[], None]:
            alt, vel, yaw_rate = PLANS[d.vehicle]

            def run() -> None:
                plant = fleet.plants[d.vehicle]
                px4_offboard_takeoff(d, plant, alt)
                d.fly(vel, 2.0, yaw_rate_radps=yaw_rate)
                d.setpoint = Setpoint()
                d.run_for(0.5)

            return run

        _in_threads({d.vehicle: flight(d) for d in drivers})
        for i, d in enumerate(drivers):
            # Each link carried its own vehicle only, speaking as system index + 1.
            assert d.foreign == 0 and d.stats.rx_from_plant > 0
            assert d.last["HEARTBEAT"].get_srcSystem() == i + 1
            assert d.stats.sync_misses == 0
            # Its mocap: only its own key, at its own position.
            assert {p.key for p in d.poses} == {f"vrpn_mocap/{d.vehicle}/pose"}
            assert abs(d.poses[-1].pose.position[0] - fleet.plants[d.vehicle].vehicle.state.pos_enu_m[0]) < 0.05
        runner.stop()
        counters = {name: p.counters() for name, p in fleet.plants.items()}
    for name in PLANS:
        assert counters[name]["lockstep.timeouts"] == 0
    rows = {name: read_truth(tmp_path / f"truth_{name}.csv") for name in PLANS}
    start = {name: (r[0]["x"], r[0]["y"]) for name, r in rows.items()}
    assert start == {"drone1": (0.0, 0.0), "drone2": (2.0, 0.0), "drone3": (4.0, 0.0)}
    for name, (alt, vel, yaw_rate) in PLANS.items():
        r = rows[name]
        assert all(row["armed"] for row in r[-10:]), name
        top = max(row["z"] for row in r)
        assert alt - 0.1 < top < alt + 0.4, (name, top)
        dx, dy = r[-1]["x"] - r[0]["x"], r[-1]["y"] - r[0]["y"]
        # 2 s at 0.6 m/s on its own axis (minus the velocity loop's rise), nothing on the other.
        assert (dx > 0.8) == (vel[0] > 0) and (dy > 0.8) == (vel[1] > 0), (name, dx, dy)
        assert abs(dx) < 0.2 or vel[0] > 0, (name, dx)
        assert abs(dy) < 0.2 or vel[1] > 0, (name, dy)
        turned = abs(r[-1]["yaw"] - r[0]["yaw"])
        assert (turned > 0.5) == (yaw_rate > 0), (name, turned)
    # The clocks are independent: each vehicle's truth log ends at its own last step.
    assert all(len(r) > 400 for r in rows.values())


def test_each_vehicle_has_its_own_clock(tmp_path: Path) -> None:
    with fleet_plant(3, None) as (fleet, drivers, _):
        d1, d2, d3 = drivers
        _in_threads({"drone1": lambda: d1.run_for(1.0), "drone3": lambda: d3.run_for(0.5)})
        # drone2 was never answered: it still waits at tick 0 and keeps offering it; the others ran.
        assert fleet.plants["drone1"].step_index == 120 and fleet.plants["drone3"].step_index == 60
        assert fleet.plants["drone2"].step_index == 0
        wait_for(lambda: fleet.plants["drone2"].stats.lockstep_republished_ticks >= 2, 10, "drone2 re-offers tick 0")
        d2.run_for(0.25)
        assert fleet.plants["drone2"].step_index == 30 and fleet.plants["drone1"].step_index == 120


# --- failing loud and closing ------------------------------------------------------------------


def test_a_vehicle_that_raises_stops_the_fleet_in_process() -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = make_fleet_config(_fleet_data(3, ep, [free_udp_port() for _ in range(3)], None, lockstep=False))
    lines: list[str] = []
    fleet = Fleet(cfg, log=lines.append)
    bad = fleet.plants["drone2"]
    original = bad.autopilot.update

    def faulty(t_s: float) -> None:
        if t_s >= 0.1:
            raise RuntimeError("injected fault")
        original(t_s)

    bad.autopilot.update = faulty  # type: ignore[method-assign]
    with fleet:
        with pytest.raises(FleetVehicleFailed, match=r"vehicle drone2 failed \(RuntimeError: injected fault\)") as ei:
            fleet.run(threading.Event())
    assert ei.value.vehicle == "drone2" and ei.value.exit_code != 0
    assert any(line.startswith("plant drone2: its loop raised") and "injected fault" in line for line in lines)
    assert not [th.name for th in threading.enumerate() if th.name.startswith("plant-drone")]
    # The healthy vehicles ran and were stopped (not left running); the failed one has no stats.
    assert set(fleet.stats.vehicles) == {"drone1", "drone3"}
    assert all(st.steps > 0 for st in fleet.stats.vehicles.values())


def test_a_vehicle_that_cannot_open_is_named_and_nothing_stays_open(tmp_path: Path) -> None:
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    data = _fleet_data(3, ep, [free_udp_port() for _ in range(3)], None)
    (tmp_path / "a_file").write_text("", encoding="utf-8")
    data["vehicle"][1]["truth_log"] = str(tmp_path / "a_file" / "truth.csv")  # under a file: cannot be made
    fleet = Fleet(make_fleet_config(data))
    with pytest.raises(FleetOpenError, match=r"^plant: vehicle drone2 cannot open: .*a_file"):
        fleet.open()
    assert fleet._session is None and all(p.endpoint._conn is None for p in fleet.plants.values())
    wait_for(lambda: _port_free(port), 10, "the shared session's listen port released")


def _start(args: list[str]) -> subprocess.Popen[str]:
    env = {**os.environ, "COLUMNS": "200", "TERM": "dumb", "NO_COLOR": "1"}
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.communicate(timeout=30)


def _wait_ready(proc: subprocess.Popen[str], timeout_s: float = 60) -> list[str]:
    lines: list[str] = []
    done = threading.Event()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.rstrip("\n"))
            if line.startswith("plant ready"):
                done.set()
                return
        done.set()

    threading.Thread(target=read, daemon=True).start()
    assert done.wait(timeout_s) and lines and lines[-1] == "plant ready", lines
    return lines


def test_a_vehicle_that_raises_ends_plant_sim_with_exit_1(tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = make_fleet_config(_fleet_data(3, ep, [free_udp_port() for _ in range(3)], tmp_path, lockstep=False))
    path = tmp_path / "fleet.toml"
    path.write_text(fleet_to_toml(cfg), encoding="utf-8")
    # Fault injection in the real process: drone3's truth row raises after 0.2 s of sim time.
    code = (
        "import sys, plant_sim.runner as r\n"
        "orig = r.Plant._truth_row\n"
        "def bad(self, t):\n"
        "    if self.cfg.vehicle == 'drone3' and t > 0.2:\n"
        "        raise OSError(28, 'No space left on device')\n"
        "    orig(self, t)\n"
        "r.Plant._truth_row = bad\n"
        f"sys.argv = ['plant-sim', '--config', {str(path)!r}]\n"
        "from plant_sim.cli import main\n"
        "main()\n"
    )
    proc = _start([sys.executable, "-c", code])
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        _stop(proc)
    assert proc.returncode == 1, (out, err)
    assert "plant ready" in out
    assert "plant drone3: its loop raised" in err and "No space left on device" in err
    assert "error: plant: vehicle drone3 failed (OSError" in " ".join(err.split())
    # The others wrote their truth up to the stop (flushed on close), then stopped.
    for name in ("drone1", "drone2"):
        assert len(read_truth(tmp_path / f"truth_{name}.csv")) > 0


def _heard(conn: Any, system_id: int, timeout_s: float) -> bool:
    """A HEARTBEAT from ``system_id`` arrives on ``conn`` (the plant sends one every wall second)."""
    msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=timeout_s)
    return msg is not None and msg.get_srcSystem() == system_id


def _ticks_on_all_clocks(ep: str, names: list[str], timeout_s: float) -> dict[str, int]:
    """Count clock ticks per vehicle until each has at least one (the plant re-offers tick 0)."""
    seen: dict[str, int] = {n: 0 for n in names}
    lock = threading.Lock()
    session = open_session(as_options(connect=[ep]))
    subs = []
    try:
        for n in names:
            def cb(s: Any, n: str = n) -> None:
                if simproto.decode_clock(s.payload.to_bytes()).step == 0:
                    with lock:
                        seen[n] += 1
            subs.append(session.declare_subscriber(simproto.clock_key(n), cb))
        wait_for(lambda: all(v > 0 for v in seen.values()), timeout_s, f"ticks on every clock of {names}")
    finally:
        for sub in subs:
            sub.undeclare()
        session.close()
    return seen


def _port_free(port: int) -> bool:
    """No listener holds ``port`` (SO_REUSEADDR, as a listener binds: the closed session's connections
    may linger in TIME_WAIT, which is not a listener)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_every_vehicle_and_closes_everything(tmp_path: Path, sig: signal.Signals) -> None:
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    udp = [free_udp_port() for _ in range(3)]
    cfg = make_fleet_config(_fleet_data(3, ep, udp, tmp_path))
    path = tmp_path / "fleet.toml"
    path.write_text(fleet_to_toml(cfg), encoding="utf-8")
    from pymavlink import mavutil

    # Bound before the plant starts (see fleet_plant), as a ground station's udpin would be.
    links = [mavutil.mavlink_connection(f"udpin:127.0.0.1:{p}", source_system=245, source_component=190)
             for p in udp]
    proc = _start([str(BIN / "gcs"), "sim", "--config", str(path)])
    try:
        lines = _wait_ready(proc)
        assert lines[0].startswith("fleet: 3 vehicles (drone1, drone2, drone3)")
        assert sum(line.endswith("(system 2, component 1)") for line in lines) == 1
        _ticks_on_all_clocks(ep, cfg.names, 20)
        for i, link in enumerate(links):
            assert _heard(link, i + 1, 10), f"no heartbeat from drone{i + 1}"
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    finally:
        _stop(proc)
        for link in links:
            link.close()
    assert proc.returncode == 0, err
    for name in cfg.names:
        assert f"plant {name} stopped: 0 steps" in out, out  # lockstep, never answered: still at step 0
        rows = read_truth(tmp_path / f"truth_{name}.csv")
        assert len(rows) == 1 and rows[0]["t"] == 0.0  # written and flushed on close
    assert _port_free(port)  # the shared Zenoh session's listener is gone with the process


def test_sim_child_runs_a_fleet_and_stops_it(tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    udp = [free_udp_port() for _ in range(3)]
    cfg = make_fleet_config(_fleet_data(3, ep, udp, tmp_path))
    child = SimChild({"zenoh_listen": [ep], "vehicle": [v.model_dump(mode="json", exclude={"zenoh_listen",
                      "zenoh_connect", "zenoh_extra"}) for v in cfg.vehicles]})
    with child:
        assert child.alive and sum("plant ready" in line for line in child.stdout_lines) == 1
        _ticks_on_all_clocks(ep, cfg.names, 20)
    assert child.returncode == 0 and not child.alive
    assert all((tmp_path / f"truth_{n}.csv").exists() for n in cfg.names)


# --- speed ----------------------------------------------------------------------------------------


def _speed(n: int, sim_s: float, tmp_path: Path) -> None:
    """Plant in its own process (SimChild, as gcs fly --sim), one driver thread per vehicle here.

    Each vehicle: stream 0.5 s, OFFBOARD, arm, climb 1 s at 1 m/s, then fly at 0.5 m/s to ``sim_s``.
    Prints sim seconds per wall second (per vehicle, and vehicle-seconds per wall second).
    """
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    udp = [free_udp_port() for _ in range(n)]
    cfg = make_fleet_config(_fleet_data(n, ep, udp, None))
    drivers = _drivers(cfg, ep)
    child = SimChild({"zenoh_listen": [ep], "vehicle": [v.model_dump(mode="json", exclude={"zenoh_listen",
                      "zenoh_connect", "zenoh_extra"}) for v in cfg.vehicles]})
    try:
        # The stations' udpin sockets first (see fleet_plant), so that no join heartbeat is lost and
        # every tick's MAVLink count matches.
        for d in drivers:
            d.keep_messages = False
            d.open_mavlink()
        child.start()
        for d in drivers:
            d.open_zenoh()
        for d in drivers:
            d.sync(30)
        walls: dict[str, float] = {}

        def flight(d: FleetDriver) -> Callable[[], None]:
            def run() -> None:
                t0 = time.monotonic()
                d.run_for(0.5)
                assert d.px4_mode(6) == mavlink.MAV_RESULT_ACCEPTED
                assert d.arm() == mavlink.MAV_RESULT_ACCEPTED
                d.fly((0.0, 0.0, 1.0), 1.0)
                d.fly((0.5, 0.0, 0.0), sim_s - d.t_s)
                walls[d.vehicle] = time.monotonic() - t0

            return run

        t0 = time.monotonic()
        _in_threads({d.vehicle: flight(d) for d in drivers})
        wall = time.monotonic() - t0
        assert all(d.stats.sync_misses == 0 for d in drivers), [(d.vehicle, d.stats) for d in drivers]
        assert all(d.last["LOCAL_POSITION_NED"].z < -0.5 for d in drivers)  # NED: every vehicle is up
    finally:
        for d in drivers:
            d.close()
        child.stop()
    sim = sum(d.t_s for d in drivers) / n
    print(f"\nfleet lockstep speed, {n} vehicle(s): {sim:.2f} sim s each in {wall:.2f} wall s = "
          f"{sim / wall:.2f} sim s per wall s per vehicle, {n * sim / wall:.2f} vehicle-sim-s per wall s "
          f"(plant process + {n} driver threads in the test process; slowest vehicle "
          f"{max(walls.values()):.2f} s wall)")


def test_lockstep_speed_1_vehicle(tmp_path: Path) -> None:
    _speed(1, 6.0, tmp_path)


def test_lockstep_speed_3_vehicles(tmp_path: Path) -> None:
    _speed(3, 4.0, tmp_path)


def test_lockstep_speed_10_vehicles(tmp_path: Path) -> None:
    _speed(10, 2.5, tmp_path)
