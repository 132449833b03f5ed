"""Disturbances over Zenoh: each kind is acknowledged with its step and sim time, published on the
events key, and changes the trajectory the way it should (ENU world frame).

The vehicle hovers in PX4 AUTO.LOITER (position hold), so a disturbance shows as a transient
displacement that the hold then removes. Requests go through ``gcs disturb``'s own sender.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from gcs.cli.disturb import DisturbError, send_disturbance
from gcs.wire import simproto
from gcs.wire.frames import yaw_from_quat
from gcs.wire.zenoh_conf import as_options, open_session
from tests.plant_driver import LockstepDriver, lockstep_plant


@dataclass
class Sample:
    t: float
    step: int
    pos: np.ndarray
    vel: np.ndarray
    yaw: float
    omega: np.ndarray


@contextmanager
def hovering() -> Iterator[tuple[Any, LockstepDriver, list[Sample], list[dict[str, Any]]]]:
    """A PX4 plant hovering at 1.2 m in AUTO.LOITER; samples of the truth at every tick; events seen."""
    with lockstep_plant(autopilot="px4") as (plant, d, _):
        samples: list[Sample] = []

        def record(drv: LockstepDriver) -> None:
            s = plant.vehicle.state
            assert drv.tick is not None
            samples.append(Sample(drv.tick.sim_time_s, drv.tick.step, s.pos_enu_m.copy(), s.vel_enu_mps.copy(),
                                  yaw_from_quat(s.quat_enu_xyzw), s.omega_body_radps.copy()))

        d.step()
        assert d.arm() == 0 and d.takeoff(1.2) == 0
        d.run_until(lambda: plant.autopilot.mode == "AUTO.LOITER", 15.0, "takeoff complete")
        d.run_for(2.0)
        d.setpoint_hook = record
        events: list[dict[str, Any]] = []
        ep = plant.cfg.zenoh_listen[0]
        listener = open_session(as_options(connect=[ep]))
        sub = listener.declare_subscriber(simproto.events_key("drone1"),
                                          lambda s: events.append(json.loads(s.payload.to_bytes())))
        try:
            d.run_for(0.2)
            yield plant, d, samples, events
        finally:
            sub.undeclare()
            listener.close()


def disturb(plant: Any, d: LockstepDriver, request: dict[str, Any]) -> dict[str, Any]:
    """Send a request from another session (as `gcs disturb` does) while the driver keeps answering ticks."""
    result: dict[str, Any] = {}

    def send() -> None:
        try:
            result["ack"] = send_disturbance(simproto.Disturbance(**request), connect=[plant.cfg.zenoh_listen[0]],
                                             timeout_s=20.0)
        except DisturbError as exc:
            result["error"] = exc

    th = threading.Thread(target=send)
    th.start()
    try:
        d.run_until(lambda: not th.is_alive(), 60.0, "the disturbance acknowledged")
    finally:
        th.join(timeout=30)
    if "error" in result:
        raise result["error"]
    return dict(result["ack"])


def _at(samples: list[Sample], step: int) -> Sample:
    return next(s for s in samples if s.step == step)


def _window(samples: list[Sample], t0: float, t1: float) -> list[Sample]:
    return [s for s in samples if t0 <= s.t <= t1]


def test_impulse_z_kicks_vertical_velocity() -> None:
    with hovering() as (plant, d, samples, events):
        ack = disturb(plant, d, {"kind": "impulse", "axis": "z", "value": -0.4, "id": "pen-1", "source": "test"})
        k = ack["step"]
        assert ack["ok"] is True and ack["id"] == "pen-1" and ack["axis"] == "z" and ack["value"] == -0.4
        assert ack["sim_time_s"] == pytest.approx(k / 120.0)
        assert plant.disturb.applied[-1][0] == k
        d.run_for(3.0)
        before, after = _at(samples, k), _at(samples, k + 1)
        # Applied at the start of step k: one step later vz has dropped by the kick (the hold has barely reacted).
        assert after.vel[2] - before.vel[2] == pytest.approx(-0.4, abs=0.06)
        dip = min(s.pos[2] for s in _window(samples, after.t, after.t + 1.0))
        assert before.pos[2] - dip > 0.03
        assert samples[-1].pos[2] == pytest.approx(before.pos[2], abs=0.03)  # the hold recovers
        assert events and events[-1] == ack  # the same acknowledgement on sim/drone1/events


def test_impulse_yaw_spins_counter_clockwise() -> None:
    with hovering() as (plant, d, samples, _):
        ack = disturb(plant, d, {"kind": "impulse", "axis": "yaw", "value": 0.8})
        d.run_for(3.0)
        k = ack["step"]
        # The rate loop damps the kick within a step (yaw rate P 30 /s), so one step later it is a fraction
        # of 0.8 rad/s but clearly counter-clockwise; the heading swings positive before the hold returns it.
        assert _at(samples, k + 1).omega[2] - _at(samples, k).omega[2] > 0.15
        y0 = _at(samples, k).yaw
        peak = max(math.remainder(s.yaw - y0, 2 * math.pi) for s in _window(samples, ack["sim_time_s"], 99))
        assert peak > 0.002
        assert abs(math.remainder(samples[-1].yaw - y0, 2 * math.pi)) < 0.05  # heading hold brings it back


def test_force_x_pushes_east_for_its_duration() -> None:
    with hovering() as (plant, d, samples, _):
        ack = disturb(plant, d, {"kind": "force", "axis": "x", "value": 1.0, "duration_s": 2.0})
        t0 = ack["sim_time_s"]
        x0 = _at(samples, ack["step"]).pos[0]
        d.run_for(1.0)
        assert plant.vehicle.active_disturbances and plant.vehicle.active_disturbances[0]["axis"] == "x"
        d.run_for(6.0)
        during = _window(samples, t0, t0 + 2.0)
        peak = max(s.pos[0] for s in during) - x0
        assert peak > 0.05
        assert max(abs(s.pos[1] - during[0].pos[1]) for s in during) < 0.02  # east, not north
        assert not plant.vehicle.active_disturbances  # it ended after 2 s
        # The hold pulls it back (the velocity integrator that fought the push overshoots a little).
        assert abs(samples[-1].pos[0] - x0) < 0.5 * peak


def test_force_yaw_torque_turns_the_heading() -> None:
    with hovering() as (plant, d, samples, _):
        ack = disturb(plant, d, {"kind": "force", "axis": "yaw", "value": 0.02, "duration_s": 2.0})
        d.run_for(4.0)
        y0 = _at(samples, ack["step"]).yaw
        during = _window(samples, ack["sim_time_s"], ack["sim_time_s"] + 2.0)
        # A counter-clockwise torque against the heading hold: first a positive heading error, until the
        # rate loop's integrator takes the torque (and then overshoots slightly).
        err = [math.remainder(s.yaw - y0, 2 * math.pi) for s in during]
        assert max(err) > 0.002
        assert min(err[: len(err) // 4]) > -1e-4


def test_wind_blows_toward_its_direction_and_clear_stops_it() -> None:
    with hovering() as (plant, d, samples, events):
        ack = disturb(plant, d, {"kind": "wind", "speed_mps": 3.0, "direction_deg": 90.0,
                                 "turbulence": "moderate"})
        assert ack["turbulence"] == "moderate" and ack["direction_deg"] == 90.0
        p0 = _at(samples, ack["step"]).pos
        d.run_for(3.0)
        during = _window(samples, ack["sim_time_s"], ack["sim_time_s"] + 3.0)
        # Toward 90 deg = north (+y ENU): the vehicle is pushed north, and the gusts shake it.
        assert max(s.pos[1] for s in during) - p0[1] > 0.03
        assert np.std([s.vel[0] for s in during]) > 1e-3
        assert any(w["kind"] == "wind" for w in plant.vehicle.active_disturbances)
        clear = disturb(plant, d, {"kind": "clear"})
        assert clear["ok"] is True and clear["kind"] == "clear"
        assert plant.vehicle.active_disturbances == [] and plant.vehicle.wind_enu_mps == (0.0, 0.0, 0.0)
        d.run_for(6.0)
        # Calm again: settling back on the hold point.
        assert np.linalg.norm(samples[-1].pos - p0) < 0.15 and np.linalg.norm(samples[-1].vel) < 0.06
        assert [e["kind"] for e in events] == ["wind", "clear"]


def test_clear_ends_a_long_force_early() -> None:
    with hovering() as (plant, d, samples, _):
        disturb(plant, d, {"kind": "force", "axis": "y", "value": -1.0, "duration_s": 600.0})
        d.run_for(1.0)
        y_pushed = samples[-1].pos[1]
        ack = disturb(plant, d, {"kind": "clear"})
        d.run_for(6.0)
        assert plant.vehicle.active_disturbances == []
        assert samples[-1].pos[1] > y_pushed + 0.03  # back toward the hold point once the push is gone
        assert ack["step"] > 0


def test_bad_request_is_refused_in_words_and_published() -> None:
    with hovering() as (plant, d, _, events):
        with pytest.raises(DisturbError, match="axis"):
            # Bypass the sender's own validation: the plant must refuse it by itself.
            ep = plant.cfg.zenoh_listen[0]
            s = open_session(as_options(connect=[ep]))
            try:
                querier = s.declare_querier(simproto.disturb_key("drone1"), timeout=10.0)
                import time

                deadline = time.monotonic() + 10
                while not querier.matching_status.matching and time.monotonic() < deadline:
                    d.step()
                replies = list(querier.get(payload=b'{"kind": "impulse", "axis": "w", "value": 1}'))
                body = json.loads(replies[0].ok.payload.to_bytes())
                querier.undeclare()
            finally:
                s.close()
            assert body["ok"] is False
            raise DisturbError(body["error"])
        d.step(3)
        assert plant.disturb.counters["refused"] == 1 and plant.disturb.counters["applied"] == 0
        assert events and events[-1]["ok"] is False and "axis" in events[-1]["error"]
