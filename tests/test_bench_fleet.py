"""The many-vehicle stand-in of benchmarks 2 and 5 (``benchmarks.bench_pipeline``).

The stand-in vehicles are what the station's sequencer talks to in the 10- and 50-vehicle
benchmarks, so they are tested here as a ground station sees them: a real pymavlink ``udpin``
link on 127.0.0.1 hears their heartbeats, commands them and sends setpoints; a real Zenoh
subscriber receives their pose streams; the floor runs the real echo peer process. Nothing here
asserts a duration: only counts, orders and values.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from benchmarks.bench_pipeline import (
    MOCAP_STAMP0_S,
    StandInFleet,
    StandInVehicle,
    fleet_floor_run,
    fleet_toml,
    grid_offsets,
    measurable_sizes,
    stamp_ms,
    tick_of_stamp,
    tick_stamp_s,
    window_latencies,
)
from benchmarks.common import BenchContext
from gcs.core.config import load_fleet
from gcs.wire import cdr
from tests.helpers import free_tcp_port, free_udp_port, wait_for


def test_grid_offsets_are_distinct_inside_the_box_and_at_most_a_metre_apart() -> None:
    for n in (1, 2, 3, 10, 50):
        offs = grid_offsets(n)
        assert len(offs) == n == len(set(offs))
        assert all(abs(x) <= 2.5 + 1e-9 and abs(y) <= 2.5 + 1e-9 for x, y in offs)
        if n > 1:
            nearest = min(math.dist(a, b) for i, a in enumerate(offs) for b in offs[i + 1:])
            assert 0.5 <= nearest <= 1.0 + 1e-9
    assert grid_offsets(1) == [(0.0, 0.0)]
    with pytest.raises(ValueError):
        grid_offsets(0)


def test_fleet_toml_is_a_valid_fleet_with_one_port_per_vehicle(tmp_path: Path) -> None:
    ports = [free_udp_port() for _ in range(3)]
    path = tmp_path / "fleet.toml"
    path.write_text(fleet_toml(ports, "tcp/127.0.0.1:7999", 4.0), encoding="utf-8")
    fleet = load_fleet(path)
    assert [f.vehicle for f in fleet] == ["drone1", "drone2", "drone3"]
    assert [f.mavlink.connection for f in fleet] == [f"udpin:127.0.0.1:{p}" for p in ports]
    assert [s.key for f in fleet for s in f.sources] == [f"vrpn_mocap/drone{i}/pose" for i in (1, 2, 3)]
    assert all(f.loop.mode == "mocap" and f.loop.rate_hz == 120.0 and f.trajectory.name == "hover" for f in fleet)
    starts = [tuple(float(c) for c in f.trajectory.build().start_pose()[0]) for f in fleet]
    assert starts == [(x, y, 1.0) for x, y in grid_offsets(3)]


def test_window_latencies_count_each_pose_once_from_its_first_setpoint() -> None:
    ms = 1_000_000
    puts = {1: 0, 2: 10 * ms, 3: 20 * ms, 4: 30 * ms}
    # (arrival, pose tick used): poses 0 and 99 were never put here (a warm-up's: ignored); pose 1
    # is before the window; pose 2 is answered twice (the second a
    # tick without a new pose); one setpoint names no known pose; pose 3's answer is 12 ms late,
    # after pose 4 was put (exact matching does not shorten it); pose 4 is never answered.
    answers = [(1 * ms, 0), (2 * ms, 1), (12 * ms, 2), (13 * ms, 2), (14 * ms, None), (32 * ms, 3), (33 * ms, 99)]
    lat, reused, unknown, poses = window_latencies(puts, answers, (5 * ms, 35 * ms))
    assert lat == pytest.approx([0.002, 0.012]) and reused == 1 and unknown == 1 and poses == 3
    lat, reused, unknown, poses = window_latencies(puts, [], (0, 40 * ms))
    assert lat == [] and reused == unknown == 0 and poses == 4


def test_pose_ticks_round_trip_through_stamps_and_echo_milliseconds() -> None:
    for k in (1, 2, 119, 120, 121, 10_000, 123_457):
        s = tick_stamp_s(k)
        assert tick_of_stamp(s) == k
        assert tick_of_stamp(cdr.decode_pose_stamped(cdr.encode_pose_stamped(s, (0, 0, 1), (0, 0, 0, 1))).stamp_s) == k
    # Distinct ms for consecutive ticks: the echo's answers name their pose without ambiguity.
    assert len({stamp_ms(tick_stamp_s(k)) for k in range(1, 5000)}) == 4999


class _Station:
    """A ground station's side of one stand-in vehicle: pymavlink udpin on 127.0.0.1."""

    def __init__(self, port: int) -> None:
        from gcs.io.mavlink_link import mavutil

        self.m = mavutil.mavlink
        self.conn: Any = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=245,
                                                    source_component=190)
        self.heartbeats: list[Any] = []
        self.sys_states: list[int] = []
        self.acks: list[tuple[int, int]] = []

    def pump(self) -> None:
        while (msg := self.conn.recv_match(blocking=False)) is not None:
            kind = msg.get_type()
            if kind == "HEARTBEAT":
                self.heartbeats.append(msg)
            elif kind == "EXTENDED_SYS_STATE":
                self.sys_states.append(msg.landed_state)
            elif kind == "COMMAND_ACK":
                self.acks.append((msg.command, msg.result))

    def command(self, command: int, *params: float) -> None:
        p = [*params, *[0.0] * (7 - len(params))]
        self.conn.mav.command_long_send(1, 1, command, 0, *p)

    def wait(self, cond: Any, what: str) -> None:
        def ready() -> bool:
            self.pump()
            return bool(cond())

        wait_for(ready, 10.0, what)


@pytest.fixture
def served_fleet() -> Iterator[tuple[StandInFleet, list[_Station]]]:
    stations: list[_Station] = []
    fleet: StandInFleet | None = None
    stop = threading.Event()
    thread: threading.Thread | None = None
    try:
        ports = [free_udp_port() for _ in range(2)]
        stations = [_Station(p) for p in ports]
        vehicles = [StandInVehicle(f"drone{i + 1}", p, (0.5 * i, -0.25, 1.0)) for i, p in enumerate(ports)]
        fleet = StandInFleet(vehicles, f"tcp/127.0.0.1:{free_tcp_port()}").__enter__()
        thread = threading.Thread(target=fleet.run, args=(stop.is_set, 120.0), daemon=True)
        thread.start()
        yield fleet, stations
    finally:
        stop.set()
        if thread is not None:
            thread.join(10.0)
        if fleet is not None:
            fleet.close()
        for st in stations:
            st.conn.close()


def test_stand_in_vehicles_act_as_px4_for_the_station_and_stamp_its_setpoints(
        served_fleet: tuple[StandInFleet, list[_Station]]) -> None:
    fleet, stations = served_fleet
    st, other = stations
    m = st.m
    st.wait(lambda: len(st.heartbeats) >= 2 and st.sys_states, "heartbeats and EXTENDED_SYS_STATE")
    hb = st.heartbeats[-1]
    assert hb.autopilot == m.MAV_AUTOPILOT_PX4 and hb.type == m.MAV_TYPE_QUADROTOR
    assert not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED and st.sys_states[-1] == m.MAV_LANDED_STATE_ON_GROUND

    st.command(m.MAV_CMD_DO_SET_MODE, 1, 6)  # OFFBOARD
    st.wait(lambda: (m.MAV_CMD_DO_SET_MODE, m.MAV_RESULT_ACCEPTED) in st.acks, "the mode change's ack")
    st.wait(lambda: st.heartbeats[-1].custom_mode == 6 << 16, "a heartbeat in OFFBOARD")
    st.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    st.wait(lambda: st.heartbeats[-1].base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
            and st.sys_states[-1] == m.MAV_LANDED_STATE_IN_AIR, "an armed heartbeat, in the air")

    veh = fleet.vehicles[0]
    before = time.time_ns()
    for k in range(5):
        st.conn.mav.set_position_target_local_ned_send(k, 1, 1, m.MAV_FRAME_LOCAL_NED, 1479,
                                                       0, 0, 0, 0.1, 0, 0, 0, 0, 0, 0, 0)
    wait_for(lambda: len(veh.setpoints) >= 5, 10.0, "the five setpoints stamped")
    after = time.time_ns()
    stamps = [t for t, _ in veh.setpoints[:5]]
    assert [ms for _, ms in veh.setpoints[:5]] == [0, 1, 2, 3, 4]
    assert veh.kernel_stamps and stamps == sorted(stamps) and before <= stamps[0] and stamps[-1] <= after
    assert not fleet.vehicles[1].setpoints  # each vehicle has its own link

    st.command(m.MAV_CMD_NAV_LAND)
    st.wait(lambda: (m.MAV_CMD_NAV_LAND, m.MAV_RESULT_ACCEPTED) in st.acks, "the land command's ack")
    st.wait(lambda: not st.heartbeats[-1].base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
            and st.heartbeats[-1].custom_mode == 4 << 16 | 6 << 24, "disarmed in AUTO.LAND after landing")
    assert veh.commands == [m.MAV_CMD_DO_SET_MODE, m.MAV_CMD_COMPONENT_ARM_DISARM, m.MAV_CMD_NAV_LAND]
    other.wait(lambda: other.heartbeats, "the second vehicle's heartbeat")
    assert not other.heartbeats[-1].base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED  # untouched by the first's commands


def test_stand_in_pose_streams_carry_each_vehicles_hover_pose_with_rising_stamps() -> None:
    import zenoh

    from gcs.wire.zenoh_conf import as_options, open_session

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    vehicles = [StandInVehicle(f"drone{i + 1}", free_udp_port(), (float(i), 2.0, 1.0)) for i in range(3)]
    got: dict[str, list[cdr.PoseStamped]] = {v.key: [] for v in vehicles}

    def on_sample(sample: Any) -> None:
        got[str(sample.key_expr)].append(cdr.decode_pose_stamped(sample.payload.to_bytes()))

    with StandInFleet(vehicles, endpoint, telemetry=False) as fleet:
        session = open_session(as_options(connect=[endpoint]))
        try:
            sub = session.declare_subscriber("vrpn_mocap/*/pose", zenoh.handlers.Callback(on_sample, indirect=False))
            done = fleet.run(lambda: all(len(v) >= 10 for v in got.values()), 30.0)
            sub.undeclare()
        finally:
            session.close()
    assert done, {k: len(v) for k, v in got.items()}
    for v in vehicles:
        poses = got[v.key]
        assert all(p.position == v.pos_enu_m and p.orientation_xyzw == (0.0, 0.0, 0.0, 1.0) for p in poses)
        stamps = [p.stamp_s for p in poses]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps) and stamps[0] > MOCAP_STAMP0_S
        assert len(v.put_ns) >= len(poses)  # every pose received was stamped when put
    assert fleet.ticks >= 10 and all(len(v.put_ns) == fleet.ticks for v in vehicles)


def test_the_floor_for_n_vehicles_answers_every_pose_of_every_stream(tmp_path: Path) -> None:
    ctx = BenchContext(quick=True, repeats=1, work_dir=tmp_path, log=lambda _line: None)
    run = fleet_floor_run(ctx, 3, 1.0, "test")
    assert run.n == 3 and run.poses >= 3
    # The echo answers each pose exactly once, naming it by its stamp.
    assert run.matched_per_pose > 0.95 and run.skipped == 0 and run.unknown == 0
    assert all(0.0 < x < 1.0 and math.isfinite(x) for x in run.latency_s)
    assert run.kernel_stamps and run.min_rate_hz > 0.0


def test_sizes_beyond_the_configs_maximum_are_reported_and_the_maximum_measured_instead(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import gcs.core.config

    monkeypatch.setattr(gcs.core.config, "MAX_FLEET", 16)
    sizes, refused = measurable_sizes((1, 10, 50))
    assert sizes == [1, 10, 16] and list(refused) == [50] and "at most 16" in refused[50]
    sizes, refused = measurable_sizes((1, 16, 50))
    assert sizes == [1, 16] and list(refused) == [50]
    monkeypatch.setattr(gcs.core.config, "MAX_FLEET", 64)
    assert measurable_sizes((1, 10, 50)) == ([1, 10, 50], {})
