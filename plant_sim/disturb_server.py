"""Disturbances over Zenoh: a queryable on ``sim/V/disturb``, acknowledgements on ``sim/V/events``.

A request (``gcs.wire.simproto.Disturbance`` JSON, ENU world) is validated in the Zenoh
callback; a malformed one is refused at once (``nack_json``). A valid one is queued
and applied by the runner at the start of the next step (:meth:`DisturbServer.apply_pending`),
which then replies ``ack_json`` with that step's sim time and number. Every reply is
also published on the events key. docs/PROTOCOL.md "Disturbances" is the contract.
"""

from __future__ import annotations

import queue
import threading
from typing import Any, Protocol

from gcs.wire import simproto


class DisturbableVehicle(Protocol):
    def apply_impulse(self, axis: str, value: float) -> None: ...
    def add_force(self, axis: str, value: float, duration_s: float) -> None: ...
    def set_wind(
        self, speed_mps: float, direction_deg: float, turbulence: str = "none", duration_s: float | None = None
    ) -> None: ...
    def clear_disturbances(self) -> None: ...


def apply_disturbance(vehicle: DisturbableVehicle, dist: simproto.Disturbance) -> None:
    """Apply one validated request to the vehicle (ENU world)."""
    if dist.kind == "impulse":
        assert dist.axis is not None and dist.value is not None
        vehicle.apply_impulse(dist.axis, float(dist.value))
    elif dist.kind == "force":
        assert dist.axis is not None and dist.value is not None and dist.duration_s is not None
        vehicle.add_force(dist.axis, float(dist.value), float(dist.duration_s))
    elif dist.kind == "wind":
        assert dist.speed_mps is not None and dist.direction_deg is not None
        vehicle.set_wind(
            float(dist.speed_mps),
            float(dist.direction_deg),
            dist.turbulence,
            None if dist.duration_s is None else float(dist.duration_s),
        )
    else:
        vehicle.clear_disturbances()


class DisturbServer:
    """The plant's disturbance queryable. ``open()`` declares it on a session the caller owns."""

    def __init__(self, session: Any, vehicle_name: str) -> None:
        self._session = session
        self.key = simproto.disturb_key(vehicle_name)
        self.events_key = simproto.events_key(vehicle_name)
        self._pending: queue.Queue[tuple[simproto.Disturbance, Any]] = queue.Queue()
        self._queryable: Any = None
        self._events: Any = None
        self._lock = threading.Lock()
        self.counters: dict[str, int] = {"received": 0, "applied": 0, "refused": 0}
        self.applied: list[tuple[int, float, simproto.Disturbance]] = []

    def open(self) -> None:
        self._events = self._session.declare_publisher(self.events_key)
        self._queryable = self._session.declare_queryable(self.key, self._on_query)

    def close(self) -> None:
        if self._queryable is not None:
            self._queryable.undeclare()
            self._queryable = None
        # Queries still waiting get a refusal rather than a timeout.
        while True:
            try:
                _, query = self._pending.get_nowait()
            except queue.Empty:
                break
            self._reply(query, simproto.nack_json("plant stopped before the next step"))
        if self._events is not None:
            self._events.undeclare()
            self._events = None

    def _count(self, name: str) -> None:
        with self._lock:
            self.counters[name] += 1

    def _reply(self, query: Any, body: bytes) -> None:
        try:
            query.reply(query.key_expr, body)
        finally:
            query.drop()
        if self._events is not None:
            self._events.put(body)

    def _on_query(self, query: Any) -> None:
        # Runs on a Zenoh thread: validate here, apply on the plant's thread.
        self._count("received")
        raw = query.payload.to_bytes() if query.payload is not None else b""
        try:
            dist = simproto.Disturbance.from_json(raw)
        except simproto.DisturbanceError as exc:
            self._count("refused")
            self._reply(query, simproto.nack_json(str(exc), raw.decode("utf-8", "replace")[:200]))
            return
        self._pending.put((dist, query))

    def apply_pending(self, vehicle: DisturbableVehicle, sim_time_s: float, step: int) -> int:
        """Apply every queued request now (start of step ``step`` at ``sim_time_s``); returns how many."""
        n = 0
        while True:
            try:
                dist, query = self._pending.get_nowait()
            except queue.Empty:
                return n
            try:
                apply_disturbance(vehicle, dist)
            except ValueError as exc:  # the vehicle's own range checks
                self._count("refused")
                self._reply(query, simproto.nack_json(str(exc), dist.to_json().decode()))
                continue
            self._count("applied")
            self.applied.append((step, sim_time_s, dist))
            self._reply(query, simproto.ack_json(dist, sim_time_s=sim_time_s, step=step))
            n += 1
