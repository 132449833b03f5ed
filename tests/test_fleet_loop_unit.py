"""gcs.runtime.fleet_loop without a network: which vehicles tick together (mocap frames gathered), the
fleet's law clock (one dt for vehicles ticking in the same passes), and the batched laws against
each vehicle's own scalar laws. Flights build without sockets."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from gcs.core.config import build_fleet, load_config
from gcs.core.control import FLEET_LAW_DT_GRID_S, ControlCore, RefPose
from gcs.core.fusion import FusedPose
from gcs.core.sequencer import Output
from gcs.runtime.fleet import FleetFlight
from gcs.runtime.fleet_loop import GATHER_S, BatchControl, FleetLoop
from gcs.runtime.flight import LawStep, PendingTick


def _loop(tmp_path: Path, n: int, **overrides: object) -> FleetLoop:
    cfgs = build_fleet(load_config(None, {"trajectory.duration_s": 5.0, "loop.mode": "mocap", **overrides}), n)
    return FleetLoop(FleetFlight(cfgs, record_dir=tmp_path / "r").flights)


def test_the_vehicles_of_one_mocap_frame_tick_in_one_pass(tmp_path: Path) -> None:
    loop = _loop(tmp_path, 3)
    period = loop.period_s
    t0 = 100.0
    for f in loop.flights:
        f._last_tick_mono = t0 - 0.8 * period  # ticked last frame: no fallback due yet
    live = [0, 1, 2]
    ready: dict[int, float] = {}
    loop._gather(live, {0}, ready, t0, 7.0)  # the frame's first sample: wait for the others
    assert ready == {}
    loop._gather(live, {2}, ready, t0 + 0.0002, 7.0002)
    assert ready == {}
    loop._gather(live, {1}, ready, t0 + 0.0004, 7.0004)  # every vehicle in: all tick, one clock
    assert ready == {0: 7.0004, 1: 7.0004, 2: 7.0004}


def test_a_vehicle_missing_from_the_frame_does_not_hold_the_others_back(tmp_path: Path) -> None:
    loop = _loop(tmp_path, 3)
    t0 = 50.0
    for f in loop.flights:
        f._last_tick_mono = t0 - 0.8 * loop.period_s
    ready: dict[int, float] = {}
    loop._gather([0, 1, 2], {0, 1}, ready, t0, 1.0)
    assert ready == {}
    loop._gather([0, 1, 2], set(), ready, t0 + 0.5 * GATHER_S, 1.0005)
    assert ready == {}
    loop._gather([0, 1, 2], set(), ready, t0 + 1.01 * GATHER_S, 1.001)
    assert ready == {0: 1.001, 1: 1.001}
    for i in ready:  # they ticked (tick_begin notes when)
        loop.flights[i]._last_tick_mono = t0 + 1.01 * GATHER_S
    # ... and the silent one ticks on its fallback timer, 1.5 periods after its last tick.
    ready = {}
    loop._gather([0, 1, 2], set(), ready, t0 + 0.71 * loop.period_s, 2.0)
    assert ready == {2: 2.0}
    # A second sample within half a period of a vehicle's last tick does not tick it again.
    loop.flights[0]._last_tick_mono = t0
    ready = {}
    loop._gather([0], {0}, ready, t0 + 0.2 * loop.period_s, 3.0)
    assert ready == {} and loop._gather_since is None


def _pose(seq: int, z: float = 1.0) -> FusedPose:
    return FusedPose(0.0, 0.0, np.array([0.1, -0.2, z]), np.array([0.0, 0.0, 0.0, 1.0]), 0.05, 0.0, (0,), seq)


def test_vehicles_ticking_in_the_same_passes_step_by_the_same_dt_on_the_fleet_grid(tmp_path: Path) -> None:
    loop = _loop(tmp_path, 2)
    a, b = loop.flights
    ref = RefPose((0.0, 0.0, 1.0), 0.0)
    rng = np.random.default_rng(3)
    now, seq = 10.0, 0
    dts = []
    for k in range(300):
        now += loop.period_s + float(rng.normal(0.0, 4e-4))  # a jittering real-time loop
        seq += 1
        steps = []
        for f in (a, b):
            if k < 5 and f is b:  # b starts controlling later: its own bumpless restart
                f._prev_output = Output.ZERO
                continue
            f._last_tick_now = now
            s = f._command_plan(now, Output.CONTROL, ref, _pose(seq), True)
            assert isinstance(s, LawStep)
            f.law_done(s, ControlCore.build("hodfc", {}, f.cfg.limits, f.cfg.geofence).limit(
                {"x": 0.0, "y": 0.0, "z": 0.0, "yaw": 0.0}, s.pos_enu_m))
            f._prev_output = Output.CONTROL
            steps.append(s.dt_s)
        if k > 5:  # after b's own restart tick (which steps one nominal period)
            assert steps[0] == steps[1]  # bit for bit: one step length for the batch
            dts.append(steps[0])
    g = FLEET_LAW_DT_GRID_S
    assert all(d / g == round(d / g) for d in dts)
    # The laws' clock is the flight clock on the grid: never more than half a grid step off.
    assert abs(a._last_law_t - now) <= g / 2 and abs(b._last_law_t - now) <= g / 2  # type: ignore[operator]
    assert len(set(dts)) < 100  # within the batched laws' step matrix cache


@pytest.mark.parametrize("controller", ["hodfc", "pid", "adrc"])
def test_the_batch_gives_each_vehicle_what_its_own_scalar_laws_give(tmp_path: Path, controller: str) -> None:
    """Three vehicles, some skipping passes, restarting or starting a new reference segment, one with
    a command-side disturbance, moving references with a feed-forward, commands often at the limits:
    BatchControl's commands are ControlCore.step's on each vehicle's own copy of its scalar laws."""
    ff = {controller: {ch: {"kff": 0.8} for ch in ("x", "y", "z", "yaw")}}
    cfgs = build_fleet(load_config(None, {"controller": controller, "trajectory.duration_s": 5.0, "gains": ff}), 3)
    flights = FleetFlight(cfgs, record_dir=tmp_path / "r").flights
    cores = [ControlCore.build(controller, f.cfg.gains_for(), f.cfg.limits, f.cfg.geofence) for f in flights]
    control = BatchControl(flights)
    rng = np.random.default_rng(7)
    dt = 1 / 120
    limited = 0
    for k in range(200):
        work: list[tuple[int, PendingTick]] = []
        expected = {}
        for i, f in enumerate(flights):
            if k % 7 == i + 1:  # each vehicle skips some passes
                continue
            reset = k == 0 or (i == 1 and k == 100)
            restart = not reset and (i == 0 and k in (80, 150))
            vel = (float(rng.normal(0, 0.3)), 0.1, 0.0)
            ref = RefPose((float(rng.normal(0, 1)), 0.5, 1.0), float(rng.normal(0, 0.3)), vel,
                          float(rng.normal(0, 0.2)), (0.0, -0.1, 0.05), 0.0)
            pos = (float(rng.normal(0, 0.5)), 0.4, 1.0 + float(rng.normal(0, 0.2)))
            yaw = float(rng.normal(0, 0.3))
            offset = {"x": 0.3} if i == 2 and 50 <= k < 60 else None
            f._last_tick_now = k * dt
            f._last_law_t = f._last_tick_now - dt
            step = LawStep(ref, pos, yaw, dt, reset, offset, restart)
            work.append((i, PendingTick(0.0, 0.0, None, ref, 0.0, dt, None, step)))
            if reset:
                cores[i].reset(ref, pos, yaw)
            elif restart:
                cores[i].restart_reference(ref)
            expected[i] = cores[i].step(ref, pos, yaw, dt, offset)
        control.step(work)
        for i, p in work:
            assert p.cmd is not None
            got = (*p.cmd.vel_enu_mps, p.cmd.yaw_rate_radps)
            want = (*expected[i].vel_enu_mps, expected[i].yaw_rate_radps)
            assert got == pytest.approx(want, abs=1e-9), (k, i)
            limited += abs(math.hypot(got[0], got[1]) - flights[i].cfg.limits.max_xy_speed_mps) < 1e-9
    assert control.calls == 200 and limited > 0  # the limits were exercised too


def test_a_vehicle_whose_input_the_laws_refuse_gets_zero_and_the_others_their_commands(tmp_path: Path) -> None:
    cfgs = build_fleet(load_config(None, {"trajectory.duration_s": 5.0}), 2)
    flights = FleetFlight(cfgs, record_dir=tmp_path / "r").flights
    control = BatchControl(flights)
    ref = RefPose((0.0, 0.0, 1.0), 0.0)
    work = []
    for i, pos in enumerate(((0.1, 0.0, 1.0), (math.nan, 0.0, 1.0))):
        f = flights[i]
        f._last_tick_now, f._last_law_t = 1.0, 1.0 - 1 / 120
        work.append((i, PendingTick(0.0, 0.0, None, ref, 0.0, 1 / 120, None, LawStep(ref, pos, 0.0, 1 / 120, True, None))))
    control.step(work)
    good, bad = work[0][1].cmd, work[1][1].cmd
    assert good is not None and good.vel_enu_mps[0] < 0.0  # back towards x = 0
    assert bad is not None and bad.vel_enu_mps == (0.0, 0.0, 0.0) and bad.yaw_rate_radps == 0.0
    assert flights[1].counters["law_errors"] == 1 and flights[1]._last_law_t is None
    assert "law_errors" not in flights[0].counters
