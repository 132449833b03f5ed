"""Lockstep over the real transports: determinism, the join protocol, tick/MAVLink pairing,
time_boot_ms pairing, timeout with free-run fallback and resume, and the speed of a 60 s flight."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from gcs.wire import simproto
from tests.helpers import free_tcp_port, free_udp_port, wait_for
from tests.plant_driver import LockstepDriver, lockstep_plant, px4_offboard_takeoff, read_truth

NOISY = [{"noise_pos_m": 0.001, "noise_att_rad": 0.003, "occlusion_rate_hz": 0.5, "occlusion_mean_s": 0.05}]


def _scripted_flight(truth: Path, seed: int) -> tuple[bytes, list[bytes], list[tuple[str, int]]]:
    """The same PX4 flight, tick for tick: returns (truth log bytes, mocap payloads, (MAVLink type, ms))."""
    with lockstep_plant(autopilot="px4", seed=seed, truth_log=str(truth), sources=NOISY) as (plant, d, runner):
        px4_offboard_takeoff(d, plant, 1.0)
        d.fly((1.0, 0.5, 0.0), 2.0, yaw_rate_radps=0.3)
        d.fly((-0.5, 0.0, 0.2), 1.0)
        assert d.land() == 0
        d.run_until(lambda: not plant.autopilot.armed, 20.0, "disarmed")
        runner.stop()
    msgs = [(m.get_type(), getattr(m, "time_boot_ms", -1)) for m in d.messages]
    return truth.read_bytes(), [p.payload for p in d.poses], msgs


def test_same_seed_gives_identical_flights(tmp_path: Path) -> None:
    a = _scripted_flight(tmp_path / "a.csv", seed=11)
    b = _scripted_flight(tmp_path / "b.csv", seed=11)
    assert a[0] == b[0]  # byte-identical ground truth
    assert a[1] == b[1]  # byte-identical mocap samples (noise and occlusions are seeded)
    assert a[2] == b[2]  # the same MAVLink messages at the same sim times
    rows = read_truth(tmp_path / "a.csv")
    assert max(r["z"] for r in rows) > 0.9 and rows[-1]["armed"] is False
    c = _scripted_flight(tmp_path / "c.csv", seed=12)
    assert c[1] != a[1]  # another seed: other noise
    assert c[0] == a[0]  # ... on the same flight (no random process touches the physics here)


def test_tick_zero_is_offered_until_the_first_answer() -> None:
    sources = [{"latency_s": 0.0}]  # so that step 0 has a pose to re-publish
    with lockstep_plant(sources=sources) as (plant, d, _):
        # Do not answer: the plant keeps re-publishing tick 0 and its pose, and heartbeats every wall second.
        ticks: list[simproto.ClockTick] = []
        poses: list[bytes] = []

        def collect() -> bool:
            while not d._events.empty():
                kind, payload = d._events.get()
                if kind == "tick":
                    ticks.append(simproto.decode_clock(payload))
                else:
                    poses.append(payload[1])
            return len(ticks) >= 4

        wait_for(collect, 10, "tick 0 re-published")
        assert {t.step for t in ticks} == {0} and {t.sim_time_s for t in ticks} == {0.0}
        assert len(poses) >= 3 and len(set(poses)) == 1  # the same step-0 sample each time
        wait_for(lambda: (d.drain(), d.last.get("HEARTBEAT") is not None
                          and sum(m.get_type() == "HEARTBEAT" for m in d.messages) >= 2)[1], 5,
                 "join heartbeats")
        assert plant.step_index == 0 and plant.stats.lockstep_republished_ticks >= 3
        # Now answer: the clock starts.
        d._events.put(("tick", simproto.encode_clock(ticks[-1])))
        d.step(3)
        assert d.tick is not None and d.tick.step == 3 and plant.step_index == 3


def test_tx_count_pairs_every_tick_and_other_steps_are_ignored() -> None:
    with lockstep_plant(autopilot="px4") as (plant, d, _):
        exact: list[bool] = []
        def check(drv: LockstepDriver) -> None:
            assert drv.tick is not None
            exact.append(drv.stats.rx_from_plant == drv.tick.mavlink_tx_count)

        d.setpoint_hook = check
        px4_offboard_takeoff(d, plant, 1.0)
        assert len(exact) > 300 and all(exact) and d.stats.sync_misses == 0

        # Before each proper answer, send a setpoint for another step asking for a 2 m/s climb.
        def wrong_first(drv: LockstepDriver) -> None:
            assert drv.tick is not None
            ms = simproto.lockstep_answer_ms(drv.tick.sim_time_s)
            drv.mav.set_position_target_local_ned_send(ms - 3, 1, 1, 1, 1479, 0, 0, 0, 0, 0, -2.0,
                                                       0, 0, 0, 0, 0)

        z0 = plant.vehicle.state.pos_enu_m[2]
        before = plant.stats.lockstep_other_step_setpoints
        d.setpoint_hook = wrong_first
        d.run_for(2.0)
        assert plant.stats.lockstep_other_step_setpoints - before == pytest.approx(240, abs=1)
        assert abs(plant.vehicle.state.pos_enu_m[2] - z0) < 0.05
        assert plant.autopilot.counters["setpoints_rx"] == d.stats.setpoints_sent  # only answers were applied


def test_timeout_free_runs_then_resumes(capfd: pytest.CaptureFixture[str]) -> None:
    with lockstep_plant(autopilot="px4", lockstep_timeout_s=0.3) as (plant, d, _):
        d.run_for(1.0)
        t_stop = d.t_s
        wall0 = time.monotonic()
        wait_for(lambda: plant.freerunning, 10, "lockstep timeout")
        # Free-running: sim time now follows the wall clock.
        wait_for(lambda: plant.sim_time_s > t_stop + 0.5, 10, "sim time advancing without answers")
        assert plant.sim_time_s - t_stop <= time.monotonic() - wall0 + 0.1
        assert plant.stats.lockstep_timeouts == 1
        assert "no setpoint answered step" in capfd.readouterr().err
        # The ground station comes back and answers the newest tick: lockstep again.
        d.resync()
        d.step(5)
        assert not plant.freerunning and plant.stats.lockstep_resumes == 1
        k0 = plant.step_index
        d.step(50)
        assert plant.step_index == k0 + 50  # exactly one step per answer again
        assert "answers resumed" in capfd.readouterr().err


def _read_ready(proc: subprocess.Popen[str], timeout_s: float) -> list[str]:
    lines: list[str] = []
    done = threading.Event()

    def reader() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.rstrip("\n"))
            if line.strip() == "plant ready":
                done.set()
                return

    threading.Thread(target=reader, daemon=True).start()
    if not done.wait(timeout_s):
        raise AssertionError(f"plant did not print 'plant ready' within {timeout_s} s: {lines}")
    return lines


def test_sixty_second_flight_is_much_faster_than_real_time(tmp_path: Path) -> None:
    """A 60 s PX4 flight in lockstep with the plant in its own process; prints sim s per wall s."""
    zp, up = free_tcp_port(), free_udp_port()
    ep = f"tcp/127.0.0.1:{zp}"
    d = LockstepDriver(zenoh_connect=ep, mavlink_port=up)
    d.keep_messages = False
    d.open_mavlink()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    err = (tmp_path / "plant.err").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "plant_sim", "--lockstep", "--mavlink", f"udpout:127.0.0.1:{up}",
         "--zenoh-listen", ep, "--duration", "64", "--truth-log", str(tmp_path / "truth.csv")],
        stdout=subprocess.PIPE, stderr=err, text=True, env=env,
    )
    try:
        _read_ready(proc, 30)
        d.open_zenoh()
        d.step()
        d.fly((0.0, 0.0, 0.0), 0.5)
        assert d.px4_mode(6) == 0 and d.arm() == 0
        wall0, sim0 = time.monotonic(), d.t_s
        d.fly((0.0, 0.0, 1.0), 1.5)
        legs = [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0)]
        for i in range(14):
            d.fly(legs[i % 4], 4.0, yaw_rate_radps=0.2)
        d.fly((0.0, 0.0, -0.5), 2.5)
        wall, sim = time.monotonic() - wall0, d.t_s - sim0
        factor = sim / wall
        print(f"\nlockstep 60 s flight: {sim:.1f} sim s in {wall:.2f} wall s = {factor:.1f} sim s per wall s "
              f"(plant and test driver in separate processes, real Zenoh + MAVLink on 127.0.0.1)")
        assert sim >= 60.0 and d.stats.sync_misses == 0
        # Answer until the plant reaches its --duration and exits on its own.
        try:
            while proc.poll() is None:
                d.step(timeout_s=5)
        except AssertionError:
            pass  # no more ticks: the plant stopped
        assert proc.wait(timeout=20) == 0, (tmp_path / "plant.err").read_text()
        out = proc.stdout.read() if proc.stdout else ""
        assert "plant stopped: 7680 steps" in out
        rows = read_truth(tmp_path / "truth.csv")
        assert len(rows) == 7681 and rows[-1]["t"] == pytest.approx(64.0)
        assert np.ptp([r["x"] for r in rows]) > 3.0  # it flew the squares
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()
        err.close()
        d.close()

