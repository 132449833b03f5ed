"""The Zenoh edge of the ground station: mocap poses, the plant's lockstep clock and its events.

Thin adapters over an open Zenoh session (``gcs.wire.zenoh_conf.open_session``); the
session is the caller's and outlives them. Each declares its subscribers when
built and undeclares them in ``close()`` (also usable as context managers).
Callbacks run on Zenoh's own thread: keep them short (hand the data to the
control loop) and thread-safe. An exception raised by a callback is caught and
counted in ``callback_errors``, so it never kills Zenoh's thread; the last one
is kept in ``last_callback_error``.

Mocap payloads are passed on as raw bytes; decoding and validation are the
fusion's (:mod:`gcs.core.fusion`). rmw_zenoh publishes with a 33-byte attachment
(sequence number, timestamp, publisher GID): it is ignored, so a key expression
with wildcards (``*/vrpn_mocap/drone1/pose/**``) can match zenoh-bridge-ros2dds
and rmw_zenoh keys alike.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable, Sequence
from typing import Any, Self

from gcs.wire import simproto
from gcs.wire.errors import UserFacingError


class MocapKeyError(UserFacingError, ValueError):
    """A mocap key expression that Zenoh does not accept."""


class _Subscriptions:
    def __init__(self) -> None:
        self._subs: list[Any] = []
        self._lock = threading.Lock()
        self.callback_errors = 0
        self.last_callback_error: str | None = None
        self._closed = False

    def _declare(self, session: Any, key: str, handler: Callable[[Any], None]) -> None:
        import zenoh

        try:
            self._subs.append(session.declare_subscriber(key, handler))
        except zenoh.ZError as exc:
            self.close()
            raise MocapKeyError(f"cannot subscribe to Zenoh key expression {key!r}: {exc}") from None

    def _callback_failed(self, exc: BaseException) -> None:
        with self._lock:
            self.callback_errors += 1
            self.last_callback_error = f"{type(exc).__name__}: {exc}"

    def close(self) -> None:
        """Undeclare every subscriber (idempotent; errors on a closing session are ignored)."""
        subs, self._subs = self._subs, []
        self._closed = True
        for sub in subs:
            try:
                sub.undeclare()
            except Exception:  # the session may already be closed; nothing left to release
                pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class MocapSubscriber(_Subscriptions):
    """One Zenoh subscriber per mocap source key.

    ``on_sample(source_idx, payload)`` is called from Zenoh's thread for every
    sample on ``keys[source_idx]`` (``payload``: the raw CDR bytes). ``received[i]``
    counts the samples of source ``i``. Raises :class:`MocapKeyError` for a key
    expression Zenoh rejects.
    """

    def __init__(self, session: Any, keys: Sequence[str], on_sample: Callable[[int, bytes], object]) -> None:
        super().__init__()
        self.keys = tuple(keys)
        self.received = [0] * len(self.keys)
        self._on_sample = on_sample
        for idx, key in enumerate(self.keys):
            self._declare(session, key, self._handler(idx))

    def _handler(self, idx: int) -> Callable[[Any], None]:
        def handle(sample: Any) -> None:
            try:
                payload = sample.payload.to_bytes()
                with self._lock:
                    self.received[idx] += 1
                self._on_sample(idx, payload)
            except Exception as exc:
                self._callback_failed(exc)

        return handle


class ClockSubscriber(_Subscriptions):
    """The SITL plant's lockstep clock on ``sim/<vehicle>/clock``.

    ``on_tick(tick)`` gets each :class:`gcs.wire.simproto.ClockTick`; payloads that do
    not decode are counted in ``bad`` (and not passed on), good ones in ``received``.
    """

    def __init__(self, session: Any, vehicle: str, on_tick: Callable[[simproto.ClockTick], object]) -> None:
        super().__init__()
        self.key = simproto.clock_key(vehicle)
        self.received = 0
        self.bad = 0
        self.last_bad: str | None = None
        self._on_tick = on_tick
        self._declare(session, self.key, self._handle)

    def _handle(self, sample: Any) -> None:
        try:
            tick = simproto.decode_clock(sample.payload.to_bytes())
        except ValueError as exc:
            self.bad += 1
            self.last_bad = str(exc)
            return
        except Exception as exc:
            self._callback_failed(exc)
            return
        self.received += 1
        try:
            self._on_tick(tick)
        except Exception as exc:
            self._callback_failed(exc)


class EventSubscriber(_Subscriptions):
    """The plant's event stream on ``sim/<vehicle>/events`` (JSON objects, e.g. applied disturbances).

    ``on_event(obj)`` gets each decoded JSON object (a dict); anything else is
    counted in ``bad``.
    """

    def __init__(self, session: Any, vehicle: str, on_event: Callable[[dict[str, Any]], object]) -> None:
        super().__init__()
        self.key = simproto.events_key(vehicle)
        self.received = 0
        self.bad = 0
        self.last_bad: str | None = None
        self._on_event = on_event
        self._declare(session, self.key, self._handle)

    def _handle(self, sample: Any) -> None:
        try:
            obj = json.loads(sample.payload.to_bytes())
        except (ValueError, UnicodeDecodeError) as exc:
            self.bad += 1
            self.last_bad = f"not JSON: {exc}"
            return
        except Exception as exc:
            self._callback_failed(exc)
            return
        if not isinstance(obj, dict):
            self.bad += 1
            self.last_bad = f"expected a JSON object, got {type(obj).__name__}"
            return
        self.received += 1
        try:
            self._on_event(obj)
        except Exception as exc:
            self._callback_failed(exc)
