"""A flight's own disturbances: the schedule parser and the command-side model (gcs.disturbances),
and their Zenoh edge (gcs.disturb_zenoh) against real Zenoh sessions on 127.0.0.1 and the real
``gcs disturb`` client."""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from typing import Any

import pytest

from gcs import simproto
from gcs.disturb_cli import DisturbError, Target, send_disturbance
from gcs.disturb_zenoh import REFUSED_WITHOUT_FLAG, CommandDisturbServer, PlantDisturbSender
from gcs.disturbances import (
    FORCE_GAIN,
    IMPULSE_DECAY_S,
    WIND_GAIN,
    CommandDisturber,
    DisturbScheduleError,
    parse_schedule_item,
    to_scheduled,
)
from gcs.zenoh_conf import as_options, open_session
from tests.helpers import free_tcp_port, wait_for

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
