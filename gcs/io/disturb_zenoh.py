"""The flight's Zenoh edge for disturbances (docs/PROTOCOL.md "Disturbances").

* :func:`open_command_session` — the session that queryable lives on: the flight's own endpoints
  (reachable through a router or bridge) plus a listening loopback endpoint,
  :data:`DEFAULT_COMMAND_ENDPOINT` by default, because the SITL plant is a Zenoh peer that does not
  forward between the ground station and the CLI (``gcs disturb --target command --zenoh-connect
  tcp/127.0.0.1:7448``).
* :class:`CommandDisturbServer` — the queryable on ``gcs/V/disturb`` that ``gcs disturb --target
  command`` asks. Always declared, so that a flight started without ``--allow-command-disturb``
  answers with a clear refusal instead of leaving the CLI to time out. Requests are validated on
  Zenoh's thread and queued; the flight loop takes them (:meth:`CommandDisturbServer.take`) at its
  next tick, applies them and replies (:meth:`CommandDisturbServer.ack` / :meth:`nack`) — the reply
  carries the flight-clock time it took effect, as the plant's carries its sim time. Nothing here
  blocks Zenoh's thread or the loop.
* :class:`PlantDisturbSender` — sends the flight's scheduled plant disturbances to ``sim/V/disturb``.
  The query leaves from the caller's thread (``session.get`` only sends; 0.1 ms), so in lockstep it
  is on its way before the tick's setpoint and the plant applies it at the start of its next step;
  the answer is awaited on a background thread, because the plant answers only after it steps,
  which needs the loop's next setpoint. Results come back through a callback (on that thread).

Both use a Zenoh session the caller owns and must outlive them.
"""

from __future__ import annotations

import json
import queue
import threading
from collections.abc import Callable
from typing import Any

from gcs.core.disturbances import check_command_side
from gcs.wire import simproto

#: Where a flight listens for ``gcs disturb --target command`` by default (the plant has 7447).
DEFAULT_COMMAND_ENDPOINT = "tcp/127.0.0.1:7448"

REFUSED_WITHOUT_FLAG = ("this flight was started without --allow-command-disturb, so it does not add "
                        "disturbances to its commands (restart gcs fly with --allow-command-disturb)")


def open_command_session(options: Any, listen: str | None) -> tuple[Any, str | None]:
    """A Zenoh session for the command-disturbance queryable: it connects where the flight's
    :class:`gcs.wire.zenoh_conf.ZenohOptions` connect (its listen endpoints belong to the flight's main
    session) and listens on ``listen``. Returns ``(session, problem)``: if ``listen`` cannot be
    opened (the port is taken by another flight) the session is opened without it and ``problem``
    says so in one sentence. Raises :class:`gcs.wire.zenoh_conf.ZenohConfigError` only if the flight's
    own endpoints fail."""
    from dataclasses import replace

    from gcs.wire.zenoh_conf import ZenohConfigError, ZenohPortInUse, open_session

    connect_only = replace(options, listen=())
    if listen is None:
        return open_session(connect_only), None
    try:
        return open_session(replace(connect_only, listen=(listen,))), None
    except (ZenohConfigError, ZenohPortInUse) as exc:
        why = ("the port is in use, by another flight? (give each its own --disturb-endpoint)"
               if isinstance(exc, ZenohPortInUse) else str(exc).splitlines()[0][:160])
        problem = (f"cannot listen on {listen} for gcs disturb --target command: {why}; reachable only "
                   "through the flight's own Zenoh endpoints")
    return open_session(connect_only), problem


class CommandDisturbServer:
    """The flight's ``--target command`` queryable. ``open()`` declares it; ``close()`` refuses what is
    still queued and undeclares it. ``counters``: received, applied, refused."""

    def __init__(self, session: Any, vehicle: str, *, allowed: bool) -> None:
        self._session = session
        self.key = simproto.command_disturb_key(vehicle)
        self.allowed = allowed
        self._pending: queue.SimpleQueue[tuple[simproto.Disturbance, Any]] = queue.SimpleQueue()
        #: Why each request was refused, for the flight to say (take_refusals).
        self._refusals: queue.SimpleQueue[str] = queue.SimpleQueue()
        self._queryable: Any = None
        self._lock = threading.Lock()
        self.counters: dict[str, int] = {"received": 0, "applied": 0, "refused": 0}

    def open(self) -> None:
        import zenoh

        # Run on Zenoh's own thread (the handler only queues the query): zenoh-python's default
        # gives every queryable a Python thread of its own, which in a fleet of 50 is 50 threads
        # waking to contend for the GIL with the control loop.
        self._queryable = self._session.declare_queryable(self.key,
                                                          zenoh.handlers.Callback(self._on_query, indirect=False))

    def close(self, reason: str = "the flight ended before the disturbance was applied") -> None:
        q, self._queryable = self._queryable, None
        if q is not None:
            try:
                q.undeclare()
            except Exception:  # the session may already be closing; nothing left to release
                pass
        for _dist, query in self.take():
            self.nack(query, reason)

    def _count(self, name: str) -> None:
        with self._lock:
            self.counters[name] += 1

    def _on_query(self, query: Any) -> None:
        # Zenoh's thread: validate and queue, never wait for the loop.
        try:
            self._count("received")
            raw = query.payload.to_bytes() if query.payload is not None else b""
            if not self.allowed:
                self.nack(query, REFUSED_WITHOUT_FLAG, raw)
                return
            try:
                dist = simproto.Disturbance.from_json(raw)
                check_command_side(dist)
            except simproto.DisturbanceError as exc:
                self.nack(query, str(exc), raw)
                return
            self._pending.put((dist, query))
        except Exception:  # a reply on a closing session; the querier then times out by itself
            pass

    def take(self) -> list[tuple[simproto.Disturbance, Any]]:
        """Every request queued since the last call (the loop's thread)."""
        out = []
        while not self._pending.empty():  # the loop's thread is the only one taking from it
            out.append(self._pending.get_nowait())
        return out

    def take_refusals(self) -> list[str]:
        """Why each request refused since the last call was refused (the loop's thread)."""
        out = []
        while not self._refusals.empty():  # the loop's thread is the only one taking from it
            out.append(self._refusals.get_nowait())
        return out

    def ack(self, query: Any, dist: simproto.Disturbance, *, sim_time_s: float, step: int,
            flight_time_s: float | None = None) -> None:
        """Reply that ``dist`` took effect at flight-clock time ``sim_time_s`` (tick ``step``);
        ``flight_time_s``: the same instant as the flight's console and events.jsonl stamp it (s since
        its clock started)."""
        body = json.loads(simproto.ack_json(dist, sim_time_s=sim_time_s, step=step))
        body["target"] = "command"
        if flight_time_s is not None:
            body["flight_time_s"] = flight_time_s
        self._count("applied")
        self._reply(query, json.dumps(body).encode())

    def nack(self, query: Any, error: str, raw: bytes = b"") -> None:
        self._count("refused")
        self._refusals.put(error)
        self._reply(query, simproto.nack_json(error, raw.decode("utf-8", "replace")[:200]))

    @staticmethod
    def _reply(query: Any, body: bytes) -> None:
        try:
            query.reply(query.key_expr, body)
        finally:
            query.drop()


#: ``on_result(dist, ack, error)``: the acknowledgement dict, or ``None`` and one sentence why not.
ResultCallback = Callable[[simproto.Disturbance, dict[str, Any] | None, str | None], None]


class PlantDisturbSender:
    """Sends disturbance requests to the plant's queryable from its own thread (see the module docstring)."""

    def __init__(self, session: Any, vehicle: str, on_result: ResultCallback, *, timeout_s: float = 5.0) -> None:
        self._session = session
        self.key = simproto.disturb_key(vehicle)
        self._on_result = on_result
        self.timeout_s = timeout_s
        self._q: queue.SimpleQueue[tuple[simproto.Disturbance, Any, str | None] | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None

    def open(self) -> None:
        self._thread = threading.Thread(target=self._run, name="disturb-sender", daemon=True)
        self._thread.start()

    def send(self, dist: simproto.Disturbance) -> None:
        """Send one request now (returns at once); its answer is awaited on the sender's thread."""
        try:
            replies = self._session.get(self.key, payload=dist.to_json(), timeout=self.timeout_s)
        except Exception as exc:
            self._q.put((dist, None, f"sending to {self.key} failed: {exc}"))
            return
        self._q.put((dist, replies, None))

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop after the request in flight (waiting at most ``timeout_s``); queued ones are dropped."""
        self._q.put(None)
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            dist, replies, error = item
            ack = None
            if error is None:
                ack, error = self._answer(replies)
            try:
                self._on_result(dist, ack, error)
            except Exception:  # the flight's callback only queues; never let it kill this thread
                pass

    def _answer(self, handler: Any) -> tuple[dict[str, Any] | None, str | None]:
        try:
            replies = list(handler)
        except Exception as exc:
            return None, f"waiting for {self.key} failed: {exc}"
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                body = json.loads(reply.ok.payload.to_bytes())
            except (ValueError, UnicodeDecodeError):
                continue
            if isinstance(body, dict) and body.get("ok"):
                return body, None
            if isinstance(body, dict):
                return None, f"the plant refused it: {body.get('error', 'no reason given')}"
        return None, f"no plant answered on {self.key} within {self.timeout_s:g} s"
