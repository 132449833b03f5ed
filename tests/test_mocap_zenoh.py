"""gcs.io.mocap_zenoh over real Zenoh sessions on loopback (one listens, one connects)."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from gcs.core.config import FusionConfig, SourceConfig
from gcs.core.fusion import Fusion
from gcs.io.mocap_zenoh import ClockSubscriber, EventSubscriber, MocapKeyError, MocapSubscriber
from gcs.wire import simproto
from gcs.wire.cdr import decode_pose_stamped, encode_pose_stamped
from gcs.wire.zenoh_conf import as_options, open_session
from tests.helpers import free_tcp_port, wait_for

RMW_KEY = "0/vrpn_mocap/drone2/pose/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_" + "ab" * 32
RMW_ATTACHMENT = bytes(range(33))  # rmw_zenoh: sequence number, timestamp, publisher GID


@pytest.fixture
def sessions() -> Iterator[tuple[Any, Any]]:
    """(plant_like, gcs_like): the first listens on a free loopback port, the second connects."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    listener = open_session(as_options(listen=[ep]))
    try:
        connector = open_session(as_options(connect=[ep]))
        try:
            yield listener, connector
        finally:
            connector.close()
    finally:
        listener.close()


class Collector:
    def __init__(self) -> None:
        self.items: list[Any] = []
        self.lock = threading.Lock()

    def __call__(self, *args: Any) -> None:
        with self.lock:
            self.items.append(args if len(args) > 1 else args[0])

    def __len__(self) -> int:
        with self.lock:
            return len(self.items)


def put_until(pub_session: Any, key: str, payload: bytes, cond: Any, what: str, **kw: Any) -> None:
    """Publish repeatedly until ``cond()``: the subscription reaches the publisher asynchronously."""
    def attempt() -> bool:
        if cond():
            return True
        pub_session.put(key, payload, **kw)
        return bool(cond())

    wait_for(attempt, 10.0, what, poll_s=0.02)


def test_mocap_keys_plain_and_rmw_wildcard(sessions: tuple[Any, Any]) -> None:
    plant, gcs = sessions
    got = Collector()
    sub = MocapSubscriber(gcs, ["vrpn_mocap/drone1/pose", "*/vrpn_mocap/drone2/pose/**"], got)
    try:
        p1 = encode_pose_stamped(1.5, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0))
        p2 = encode_pose_stamped(2.5, (4.0, 5.0, 6.0), (0.0, 0.0, 0.0, 1.0))
        put_until(plant, "vrpn_mocap/drone1/pose", p1, lambda: sub.received[0] > 0, "the plain key")
        put_until(plant, RMW_KEY, p2, lambda: sub.received[1] > 0, "the rmw_zenoh key",
                  attachment=RMW_ATTACHMENT)
        with got.lock:
            items = list(got.items)
        assert {(i, data) for i, data in items} == {(0, p1), (1, p2)}
        assert all(isinstance(data, bytes) for _, data in items)
        # the attachment does not leak into the payload
        assert decode_pose_stamped(next(d for i, d in items if i == 1)).position == (4.0, 5.0, 6.0)
        assert sub.keys == ("vrpn_mocap/drone1/pose", "*/vrpn_mocap/drone2/pose/**")
        assert sub.callback_errors == 0
    finally:
        sub.close()


def test_zenoh_to_fusion(sessions: tuple[Any, Any]) -> None:
    plant, gcs = sessions
    fusion = Fusion([SourceConfig(key="vrpn_mocap/drone1/pose")], FusionConfig())
    t0 = time.monotonic()
    with MocapSubscriber(gcs, ["vrpn_mocap/drone1/pose"],
                         lambda i, data: fusion.add_sample(i, time.monotonic() - t0, data)) as sub:
        stamp = [1e6]

        def publish_and_check() -> bool:
            stamp[0] += 0.01
            plant.put("vrpn_mocap/drone1/pose", encode_pose_stamped(stamp[0], (0.5, -0.5, 1.0), (0, 0, 0, 1)))
            return fusion.health(time.monotonic() - t0)[0].accepted >= 5

        wait_for(publish_and_check, 10.0, "five accepted poses", poll_s=0.01)
        pose = fusion.fuse(time.monotonic() - t0)
        assert pose is not None and pose.pos_enu_m.tolist() == [0.5, -0.5, 1.0]
        assert sub.received[0] >= 5


def test_callback_errors_are_counted_and_delivery_goes_on(sessions: tuple[Any, Any]) -> None:
    plant, gcs = sessions
    calls = Collector()

    def flaky(idx: int, data: bytes) -> None:
        calls(idx, data)
        if len(calls) == 1:
            raise RuntimeError("boom")

    with MocapSubscriber(gcs, ["m/pose"], flaky) as sub:
        put_until(plant, "m/pose", b"x", lambda: len(calls) >= 3, "three deliveries")
        assert sub.callback_errors == 1 and sub.last_callback_error == "RuntimeError: boom"


def test_bad_key_expression() -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    s = open_session(as_options(listen=[ep]))
    try:
        with pytest.raises(MocapKeyError, match="'a//b'"):
            MocapSubscriber(s, ["ok/key", "a//b"], lambda i, d: None)
    finally:
        s.close()


def test_close_stops_delivery(sessions: tuple[Any, Any]) -> None:
    plant, gcs = sessions
    a, b = Collector(), Collector()
    sub_a = MocapSubscriber(gcs, ["a/pose"], a)
    sub_b = MocapSubscriber(gcs, ["b/pose"], b)
    try:
        put_until(plant, "a/pose", b"1", lambda: len(a) > 0, "a")
        sub_a.close()
        sub_a.close()  # idempotent
        n = len(a)
        # Samples on a/pose after the close, each followed by one on b/pose: once b has
        # several, a would have had its own too.
        def both() -> bool:
            plant.put("a/pose", b"late")
            plant.put("b/pose", b"2")
            return len(b) >= 3

        wait_for(both, 10.0, "samples on b/pose", poll_s=0.02)
        assert len(a) == n
    finally:
        sub_a.close()
        sub_b.close()


def test_clock_ticks_and_bad_payloads(sessions: tuple[Any, Any]) -> None:
    plant, gcs = sessions
    ticks = Collector()
    with ClockSubscriber(gcs, "drone1", ticks) as sub:
        assert sub.key == simproto.clock_key("drone1")
        tick = simproto.ClockTick(step=42, sim_time_s=0.35, mavlink_tx_count=7)
        put_until(plant, sub.key, simproto.encode_clock(tick), lambda: sub.received > 0, "a tick")
        assert ticks.items[0] == tick
        put_until(plant, sub.key, b"short", lambda: sub.bad > 0, "a bad tick")
        assert "24" in (sub.last_bad or "")
        nan_tick = simproto.encode_clock(simproto.ClockTick(1, float("nan"), 0))
        bad_before = sub.bad
        put_until(plant, sub.key, nan_tick, lambda: sub.bad > bad_before, "a NaN tick")
        assert all(isinstance(t, simproto.ClockTick) for t in ticks.items)


def test_events(sessions: tuple[Any, Any]) -> None:
    plant, gcs = sessions
    events = Collector()
    with EventSubscriber(gcs, "drone1", events) as sub:
        assert sub.key == "sim/drone1/events"
        ack = {"ok": True, "kind": "impulse", "axis": "z", "value": -0.4, "sim_time_s": 3.0, "step": 360}
        put_until(plant, sub.key, json.dumps(ack).encode(), lambda: sub.received > 0, "an event")
        assert events.items[0] == ack
        put_until(plant, sub.key, b"{not json", lambda: sub.bad >= 1, "bad JSON")
        put_until(plant, sub.key, b"[1, 2]", lambda: sub.bad >= 2, "a JSON list")
        assert "JSON object" in (sub.last_bad or "")
        assert sub.received == len(events)
