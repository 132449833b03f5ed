"""One thread flying many vehicles: the fleet's control loop.

Each vehicle keeps its own :class:`gcs.runtime.flight.Flight` — sequencer, fusion, failsafes, MAVLink
link, recording — exactly as when it flies alone; only the loop is shared. One thread takes every
vehicle's queued input (mocap samples, lockstep clock ticks) off one queue, decides which
vehicles tick now, runs the first half of their ticks (:meth:`gcs.runtime.flight.Flight.tick_begin`),
steps the control laws of all of them in one call per controller (:class:`BatchControl`,
``controllers.batch``: its cost barely grows with the number of vehicles, where the scalar laws'
grows with each one), applies each vehicle's limits and geofence, and runs the second halves
(:meth:`gcs.runtime.flight.Flight.tick_end`: setpoint out, recording). One thread rather than one per
vehicle: threads flying vehicles side by side spend most of their time handing the GIL to each
other.

When each vehicle ticks is the vehicle's own loop mode (``loop.mode``, the same for the whole
fleet):

* ``lockstep`` — on its own clock tick from the plant (each vehicle of a ``plant_sim`` fleet has
  its own clock); the items of a vehicle that already has a tick to run wait for the next pass, so
  every vehicle sees its inputs in the order it would alone (the same flight, tick for tick);
* ``mocap`` — on a new sample of its primary source (or the fallback timer), as alone;
* ``timer`` — one fixed-rate timer for every vehicle (``next += period``; a pass starting more than
  a period late is an overrun of every vehicle, and the schedule skips ahead).

What runs in one pass is batched; a vehicle whose tick comes a moment later runs in the next pass.
Vehicles end independently; an ended vehicle's recording is closed on a background thread so the
others' ticks do not wait for its files. A bug in one vehicle's tick lands that vehicle (NAV_LAND,
as a single flight does) and ends it; the others fly on.

The laws in a batch give the scalar laws' outputs to rounding (controllers/batch.py; the tests
hold them within 1e-12), so a vehicle flies the same flight in a fleet as alone.
"""

from __future__ import annotations

import gc
import queue
import select
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from gcs.core.config import CHANNELS
from gcs.core.control import CommandEnu
from gcs.runtime.flight import MOCAP_FALLBACK_PERIODS, Flight, LawStep, PendingTick
from gcs.wire.errors import FlightAborted

#: The queue is polled at least this often (s of wall time), so Ctrl-C and the watchdogs are prompt.
POLL_S = 0.05
#: The interpreter's thread switch interval while a fleet flies, s (see FleetLoop.run).
SWITCH_INTERVAL_S = 0.0005
#: Real-time fleets: how often the loop takes the mocap samples waiting in Zenoh's channels, s.
CHANNEL_POLL_S = 0.0005
#: Samples each mocap subscriber's ring channel holds (the oldest goes when it is full).
CHANNEL_CAPACITY = 64
#: Mocap mode: how long the vehicles triggered by one mocap frame wait for the rest of it, s.
GATHER_S = 0.001
#: Every vehicle's watchdogs (plant alive, lockstep clock) are checked this often, s (wall).
WATCHDOG_PERIOD_S = 0.05


class _TaggedQueue:
    """What one flight's Zenoh callbacks put on, tagged with the flight's index, on the fleet's one queue."""

    __slots__ = ("_put", "_i")

    def __init__(self, shared: queue.SimpleQueue[tuple[int, tuple[Any, ...]]], i: int) -> None:
        self._put = shared.put
        self._i = i

    def put(self, item: tuple[Any, ...]) -> None:
        self._put((self._i, item))


class ChannelHub:
    """Mocap subscribers whose samples wait in Zenoh's own queues until the loop takes them.

    In a real-time fleet (``mocap`` and ``timer`` modes) every mocap subscriber is declared with a
    :class:`zenoh.handlers.RingChannel` instead of a Python callback, and the loop drains all of
    them every :data:`CHANNEL_POLL_S` (:meth:`drain`, calling each subscriber's own handler). A
    callback needs the GIL for every sample on Zenoh's thread; with 50 vehicles (6000 samples a
    second) and a busy loop, callbacks on Zenoh's thread delay delivery by a tenth of a second at
    p99, a Python thread per subscriber (zenoh-python's default) by seconds, and channels drained
    every 0.5 ms by milliseconds (benchmarks/README.md has the figures). A ring drops its
    oldest sample when full (:data:`CHANNEL_CAPACITY`, about half a second at 120 Hz): a loop that
    fell that far behind wants the newest poses, and a full FIFO would stall Zenoh for every vehicle.
    Lockstep keeps callbacks: there a step's poses must reach the loop before the step's clock tick.
    """

    def __init__(self) -> None:
        self._pairs: tuple[tuple[Any, Callable[[Any], None]], ...] = ()
        self._lock = threading.Lock()
        self.drained = 0

    def session(self, session: Any) -> Any:
        """``session`` as the subscriber adapters see it: declare_subscriber makes a channel here."""
        return _ChannelSession(session, self)

    def add(self, sub: Any, handler: Callable[[Any], None]) -> None:
        with self._lock:
            self._pairs = (*self._pairs, (sub, handler))

    def _drop(self, sub: Any) -> None:
        with self._lock:
            self._pairs = tuple(p for p in self._pairs if p[0] is not sub)

    def drain(self) -> int:
        """Hand every waiting sample to its subscriber's handler; how many there were."""
        n = 0
        for sub, handler in self._pairs:
            while True:
                try:
                    sample = sub.try_recv()
                except Exception:  # undeclared (its vehicle ended): forget it
                    self._drop(sub)
                    break
                if sample is None:
                    break
                n += 1
                handler(sample)
        self.drained += n
        return n


class _ChannelSession:
    """A Zenoh session whose ``declare_subscriber`` puts the samples in a ring channel of the hub."""

    def __init__(self, session: Any, hub: ChannelHub) -> None:
        self._session = session
        self._hub = hub

    def declare_subscriber(self, key: str, handler: Any, **kw: Any) -> Any:
        import zenoh

        sub = self._session.declare_subscriber(key, zenoh.handlers.RingChannel(CHANNEL_CAPACITY), **kw)
        self._hub.add(sub, handler)
        return sub

    def __getattr__(self, name: str) -> Any:
        return getattr(self._session, name)


class BatchControl:
    """The control laws of many flights, stepped in one batch per controller.

    Built from the flights' own scalar laws (their parameters; ``controllers.batch.batch_from_laws``).
    :meth:`step` takes the ticks whose laws must step this pass and fills each one's command:
    restarts (``LawStep.reset``) and refused inputs per vehicle as :meth:`Flight._tick` does alone,
    then one ``update`` of every stepped vehicle, then each vehicle's limits and geofence
    (``ControlCore.finish``), then one ``applied`` with what the limits let through.
    """

    def __init__(self, flights: Sequence[Flight]) -> None:
        from controllers.batch import batch_from_laws

        self.flights = list(flights)
        groups: dict[str, list[int]] = {}
        for i, f in enumerate(self.flights):
            groups.setdefault(f.cfg.controller, []).append(i)
        #: controller -> (batch law, the flights' indices in it)
        self.groups: dict[str, tuple[Any, list[int]]] = {}
        #: flight index -> (controller, row in its batch)
        self.row: dict[int, tuple[str, int]] = {}
        for name, idx in groups.items():
            batch = batch_from_laws([[self.flights[i].core.laws[ch] for ch in CHANNELS] for i in idx])
            self.groups[name] = (batch, idx)
            for r, i in enumerate(idx):
                self.row[i] = (name, r)
        self.calls = 0

    def step(self, work: Sequence[tuple[int, PendingTick]]) -> None:
        """Step the laws of every ``(flight index, pending tick)`` in ``work`` (each with ``law`` set)."""
        by_group: dict[str, list[tuple[int, int, PendingTick]]] = {}
        for i, pending in work:
            name, r = self.row[i]
            by_group.setdefault(name, []).append((i, r, pending))
        for name, items in by_group.items():
            batch, idx = self.groups[name]
            self._step_group(batch, len(idx), items)

    def _step_group(self, batch: Any, n: int, items: list[tuple[int, int, PendingTick]]) -> None:
        from controllers.errors import ControllerInputError

        r_arr = np.zeros((n, 4))
        m_arr = np.zeros((n, 4))
        rate = np.zeros((n, 4))
        acc = np.zeros((n, 4))
        dt = np.ones(n)
        mask = np.zeros(n, dtype=bool)
        reset = np.zeros(n, dtype=bool)
        restart = np.zeros(n, dtype=bool)
        for _i, r, pending in items:
            s = pending.law
            assert s is not None
            ref, p = s.ref, s.pos_enu_m
            rp, rv, ra = ref.pos_enu_m, ref.vel_enu_mps, ref.acc_enu_mps2
            # Columns in CHANNELS order: z, yaw, x, y.
            r_arr[r] = (rp[2], ref.yaw_rad, rp[0], rp[1])
            rate[r] = (rv[2], ref.yaw_rate_radps, rv[0], rv[1])
            acc[r] = (ra[2], ref.yaw_acc_radps2, ra[0], ra[1])
            m_arr[r] = (p[2], s.yaw_rad, p[0], p[1])
            dt[r] = s.dt_s
            mask[r] = True
            reset[r] = s.reset
            restart[r] = s.restart_ref
        good = batch.valid(r_arr, m_arr, dt)
        for i, r, pending in items:
            if not good[r]:
                # The laws refuse this vehicle's input, as its scalar laws would: zero this tick.
                mask[r] = reset[r] = restart[r] = False
                try:
                    _raise_input_error(pending.law)
                except ControllerInputError as exc:
                    pending.cmd = self.flights[i].law_refused(exc)
        if not mask.any():
            return
        self.calls += 1
        arrays = (r_arr, m_arr, rate, acc, dt)
        try:
            self._step_masked(batch, arrays, mask, reset, restart)
            u = batch.update(r_arr, m_arr, dt, ref_rate=rate, ref_acc=acc, mask=mask)
        except ValueError:
            # An overflow in one vehicle's laws (valid() passed its input): find it, one vehicle at
            # a time, so that the others still get their commands this tick.
            self._step_one_by_one(batch, n, items, arrays, mask, reset, restart)
            return
        self._finish(batch, items, u, mask)

    @staticmethod
    def _step_masked(batch: Any, arrays: tuple[Any, ...], mask: Any, reset: Any, restart: Any) -> None:
        """The restarts before the step: bumpless resets, then new reference segments."""
        r_arr, m_arr, rate, acc, _ = arrays
        if reset.any():
            batch.reset(r_arr, m_arr, ref_rate=rate, ref_acc=acc, mask=reset & mask)
        if restart.any():
            batch.restart_reference(r_arr, ref_rate=rate, ref_acc=acc, mask=restart & mask)

    def _step_one_by_one(self, batch: Any, n: int, items: list[tuple[int, int, PendingTick]],
                         arrays: tuple[Any, ...], mask: Any, reset: Any, restart: Any) -> None:
        r_arr, m_arr, rate, acc, dt = arrays
        for i, r, pending in items:
            if not mask[r]:
                continue
            one = np.zeros(n, dtype=bool)
            one[r] = True
            try:
                self._step_masked(batch, arrays, one, reset, restart)
                u = batch.update(r_arr, m_arr, dt, ref_rate=rate, ref_acc=acc, mask=one)
            except ValueError as exc:
                pending.cmd = self.flights[i].law_refused(exc)
                continue
            self._finish(batch, [(i, r, pending)], u, one)

    def _finish(self, batch: Any, items: list[tuple[int, int, PendingTick]], u: Any, mask: Any) -> None:
        applied = u.copy()
        for i, r, pending in items:
            if not mask[r]:
                continue
            s = pending.law
            assert s is not None
            row = u[r]
            raw = {"z": float(row[0]), "yaw": float(row[1]), "x": float(row[2]), "y": float(row[3])}
            flight = self.flights[i]
            cmd, told = flight.core.finish(raw, s.pos_enu_m, s.offset)
            applied[r] = (told["z"], told["yaw"], told["x"], told["y"])
            pending.cmd = flight.law_done(s, cmd)
        batch.applied(applied, mask=mask)


def _raise_input_error(step: LawStep | None) -> None:
    """Raise the error the scalar laws give for this step's input, by their own checks (the batch
    only says which vehicle): each channel's reference and measurement, then the step length."""
    from controllers.errors import ControllerInputError
    from controllers.law import checked_input
    from controllers.params import time_step

    assert step is not None
    (rx, ry, rz), (mx, my, mz) = step.ref.pos_enu_m, step.pos_enu_m
    for what, v in (("x_ref", rx), ("y_ref", ry), ("z_ref", rz), ("yaw_ref", step.ref.yaw_rad),
                    ("x", mx), ("y", my), ("z", mz), ("yaw", step.yaw_rad)):
        checked_input(what, v)
    time_step(step.dt_s)
    raise ControllerInputError(f"the batched laws refused the input (dt_s = {step.dt_s})")  # they agree; kept safe


class FleetLoop:
    """Fly ``flights`` (each opened: :meth:`Flight.open_link` and :meth:`Flight.open_rest`) from this
    thread until every one has ended. See the module docstring.

    """

    def __init__(self, flights: Sequence[Flight]) -> None:
        if not flights:
            raise FlightAborted("a fleet loop needs at least one vehicle")
        modes = {f.mode for f in flights}
        rates = {f.period_s for f in flights}
        if len(modes) != 1 or len(rates) != 1:
            raise FlightAborted("every vehicle of a fleet needs the same [loop] mode and rate_hz: "
                                + ", ".join(f"{f.cfg.vehicle} {f.mode} {f.cfg.loop.rate_hz:g} Hz" for f in flights))
        self.flights = list(flights)
        self.mode = flights[0].mode
        self.period_s = flights[0].period_s
        self.control = BatchControl(self.flights)
        self._q: queue.SimpleQueue[tuple[int, tuple[Any, ...]]] = queue.SimpleQueue()
        #: Real-time fleets: the mocap subscribers' channels. None in lockstep (callbacks keep the
        #: order) and for one vehicle (its callbacks never queue behind other vehicles' samples, and
        #: the 0.5 ms polling would add up to half a millisecond to its latency).
        self.hub: ChannelHub | None = None if self.mode == "lockstep" or len(self.flights) == 1 else ChannelHub()
        for i, f in enumerate(self.flights):
            f._q = _TaggedQueue(self._q, i)  # type: ignore[assignment]
            f.shared_loop = True
            f.mocap_hub = self.hub
        #: Flight index -> why it ended in an internal error (the others flew on).
        self.failures: dict[int, str] = {}
        self.passes = 0
        self.ticks = 0
        self.overruns = 0
        #: CPU time of the loop thread, s: the ticks' first halves, the batched laws, the second
        #: halves (in passes), and taking the input (the queue, the channels, the samples' fusion).
        self.cpu_s = {"begin": 0.0, "laws": 0.0, "end": 0.0, "input": 0.0}
        self._deferred: dict[int, list[tuple[Any, ...]]] = {}
        # Mocap mode: vehicles whose new sample wants a tick, gathered since (monotonic s).
        self._armed: set[int] = set()
        self._gather_since: float | None = None
        self._closer_q: queue.SimpleQueue[int | None] = queue.SimpleQueue()
        self._closer: threading.Thread | None = None

    # --- the loop ----------------------------------------------------------------------------------

    def run(self, active: Sequence[int] | None = None, *, mono0: float | None = None) -> None:
        """Fly the flights ``active`` (default: all) until each has ended; returns once every ended
        flight's recording is closed. Flights not in ``active`` are left alone. ``mono0``: the
        flights' clock origin (monotonic s; default now). Set it before the subscribers are
        declared, so that samples queued while other vehicles were being opened carry true arrival
        times (their arrival minus stamp is the source's delay, which the fusion learns from)."""
        live = list(range(len(self.flights))) if active is None else list(active)
        self._closer = threading.Thread(target=self._close_ended, name="fleet-closer", daemon=True)
        self._closer.start()
        # Every mocap sample reaches Python on Zenoh's thread, which needs the GIL for it: with the
        # default 5 ms switch interval a busy loop lets it in some 200 times a second, and 50
        # vehicles send 6000 samples a second (their delay then grows until the fusion rejects
        # them as late). A shorter interval serves them within a fraction of a tick.
        switch = sys.getswitchinterval()
        sys.setswitchinterval(min(switch, SWITCH_INTERVAL_S))
        try:
            self._run(live, time.monotonic() if mono0 is None else mono0)
        finally:
            sys.setswitchinterval(switch)
            self._closer_q.put(None)
            self._closer.join()

    def _run(self, live: list[int], mono0: float) -> None:
        # As a single flight does: what lives for the whole flight is moved out of the collector's way.
        gc.collect()
        gc.freeze()
        start = time.monotonic()
        for i in live:
            f = self.flights[i]
            f._mono0 = mono0
            f._next_timer_mono = start
            f._last_tick_mono = f._last_clock_mono = start
            f.loop_started = True
        next_timer = start
        next_watchdogs = start
        while live:
            for i in list(live):
                f = self.flights[i]
                self._guard(i, f.handle_interrupts)
                if self._ended(i):
                    live.remove(i)
            if not live:
                return
            mono = time.monotonic()
            timeout = POLL_S
            if self.mode == "timer":
                timeout = min(timeout, next_timer - mono)
            elif self.mode == "mocap":
                timeout = min([timeout] + [self.flights[i]._last_tick_mono + MOCAP_FALLBACK_PERIODS * self.period_s
                                           - mono for i in live])
                if self._gather_since is not None:
                    timeout = min(timeout, self._gather_since + GATHER_S - mono)
            ready: dict[int, float] = {}
            triggers: set[int] = set()
            self._take_deferred(ready)
            if self.hub is not None:
                # The poses wait in Zenoh's channels: look every CHANNEL_POLL_S.
                timeout = min(timeout, CHANNEL_POLL_S)
            if not ready:
                try:
                    self._dispatch(*self._q.get(timeout=max(0.0, timeout)), ready, triggers)
                except queue.Empty:
                    pass
            cpu0 = time.thread_time()
            if self.hub is not None:
                self.hub.drain()
            while True:
                try:
                    self._dispatch(*self._q.get_nowait(), ready, triggers)
                except queue.Empty:
                    break
            self.cpu_s["input"] += time.thread_time() - cpu0
            mono = time.monotonic()
            if self.mode == "timer" and mono >= next_timer:
                if mono - next_timer > self.period_s:
                    self._overrun(live)
                next_timer += self.period_s
                if next_timer <= mono:  # far behind: skip ahead rather than burst
                    next_timer = mono + self.period_s
                for i in live:
                    ready[i] = mono - mono0
            elif self.mode == "mocap":
                self._gather(live, triggers, ready, mono, mono - mono0)
            if mono >= next_watchdogs:
                next_watchdogs = mono + WATCHDOG_PERIOD_S
                for i in live:
                    self._guard(i, self.flights[i].check_watchdogs, mono)
            ticks = [(i, now) for i, now in ready.items() if i in live and not self._ended(i)]
            if ticks:
                self._pass(ticks)
            for i in list(live):
                if self._ended(i):
                    live.remove(i)

    def _gather(self, live: list[int], triggers: set[int], ready: dict[int, float], mono: float, now: float) -> None:
        """Mocap mode: which vehicles tick now. A mocap system publishes every body of a camera frame
        at once, so the samples of one frame arrive within a millisecond or so; the vehicles
        triggered by them wait for each other (until every vehicle is in, or :data:`GATHER_S` after
        the first) and tick in ONE pass: the same flight clock, the same law step for all, one
        batch. Ticking each as its sample came split a frame over several passes, and vehicles
        stepping by different dts cost the batch a step matrix per vehicle (13 of 20 vehicles: 0.2
        -> 0.9 ms). The fallback timer ticks a vehicle without samples, as alone."""
        half = 0.5 * self.period_s
        for i in triggers:
            if mono - self.flights[i]._last_tick_mono >= half:  # as alone: at most one tick per half period
                self._armed.add(i)
        self._armed.intersection_update(live)
        if self._armed and self._gather_since is None:
            self._gather_since = mono
        due = self._gather_since is not None and (len(self._armed) == len(live)
                                                  or mono - self._gather_since >= GATHER_S)
        fallback = MOCAP_FALLBACK_PERIODS * self.period_s
        for i in live:
            if (due and i in self._armed) or mono - self.flights[i]._last_tick_mono >= fallback:
                ready[i] = now
        if due:
            self._armed.clear()
            self._gather_since = None

    def _dispatch(self, i: int, item: tuple[Any, ...], ready: dict[int, float], triggers: set[int]) -> None:
        f = self.flights[i]
        if self.mode == "lockstep":
            if i in ready:
                # A tick is waiting to run: this vehicle's later items come after it, as alone.
                self._deferred.setdefault(i, []).append(item)
                return
            now = self._guard(i, f.take_lockstep, item, time.monotonic())
            if now is not None:
                ready[i] = now
        elif self.mode == "mocap":
            if self._guard(i, f.take_mocap, item):
                triggers.add(i)
        else:
            self._guard(i, f.take_timer, item)

    def _take_deferred(self, ready: dict[int, float]) -> None:
        """The items that waited behind a tick in the last pass, each vehicle's in order."""
        if not self._deferred:
            return
        deferred, self._deferred = self._deferred, {}
        for i, items in deferred.items():
            for k, item in enumerate(items):
                if i in ready:
                    self._deferred.setdefault(i, []).extend(items[k:])
                    break
                self._dispatch(i, item, ready, set())

    def _pass(self, ticks: list[tuple[int, float]]) -> None:
        """The ticks that run now: first halves, the laws in one batch, second halves."""
        started = time.monotonic()
        cpu0 = time.thread_time()
        self.passes += 1
        self.ticks += len(ticks)
        if self.mode != "lockstep":
            self._mark_quiet_links(ticks)
        pending: list[tuple[int, PendingTick]] = []
        for i, now in ticks:
            f = self.flights[i]
            p = self._guard(i, f.tick_begin, now)
            if p is not None:
                pending.append((i, p))
        cpu1 = time.thread_time()
        work = [(i, p) for i, p in pending if p.law is not None]
        if work:
            try:
                self.control.step(work)
            except Exception as exc:  # a bug in the batch: every vehicle in it lands
                for i, _p in work:
                    self._fail(i, exc)
        cpu2 = time.thread_time()
        self.cpu_s["begin"] += cpu1 - cpu0
        self.cpu_s["laws"] += cpu2 - cpu1
        for i, p in pending:
            if i in self.failures:
                continue
            if p.law is not None and p.cmd is None:  # the batch gave it nothing (cannot happen)
                p.cmd = CommandEnu((0.0, 0.0, 0.0), 0.0)
            self._guard(i, self.flights[i].tick_end, p)
        self.cpu_s["end"] += time.thread_time() - cpu2
        if self.mode != "timer" and time.monotonic() - started > self.period_s:
            self._overrun([i for i, _ in ticks])

    def _mark_quiet_links(self, ticks: list[tuple[int, float]]) -> None:
        """One poll(2) over the ticking vehicles' MAVLink sockets: a link with nothing to read skips
        its poll this tick (most of 50 links, most ticks; a poll that finds nothing still costs the
        parser's Python)."""
        fds: dict[int, Flight] = {}
        for i, _now in ticks:
            f = self.flights[i]
            fd = f._link.quiet_fileno() if f._link is not None else None
            if fd is not None:
                fds[fd] = f
        if not fds:
            return
        poller = select.poll()
        for fd in fds:
            poller.register(fd, select.POLLIN)
        readable = {fd for fd, _ev in poller.poll(0)}
        for fd, f in fds.items():
            f.link_quiet = fd not in readable

    def stats(self) -> dict[str, Any]:
        """The loop's figures: passes, vehicle ticks, overruns, batched law calls, ticks per pass and
        the loop thread's CPU per vehicle tick (µs) by part."""
        per = {f"{k}_us": v / self.ticks * 1e6 if self.ticks else None for k, v in self.cpu_s.items()}
        return {"passes": self.passes, "ticks": self.ticks, "overruns": self.overruns,
                "law_batches": self.control.calls, "ticks_per_pass": self.ticks / self.passes if self.passes else None,
                "cpu_per_vehicle_tick": per,
                "channel_samples": self.hub.drained if self.hub is not None else None}

    def _overrun(self, flights: Sequence[int]) -> None:
        self.overruns += 1
        for i in flights:
            self.flights[i]._overruns += 1

    # --- ending ------------------------------------------------------------------------------------

    def _ended(self, i: int) -> bool:
        """Whether flight ``i`` has ended; the first time, its closing is handed to the closer thread."""
        f = self.flights[i]
        done = i in self.failures or (f.seq is not None and f.seq.finished)
        if done and not getattr(f, "_fleet_closing", False):
            f._fleet_closing = True  # type: ignore[attr-defined]
            f._flush_rejections()
            self._closer_q.put(i)
        return done

    def _close_ended(self) -> None:
        while True:
            i = self._closer_q.get()
            if i is None:
                return
            try:
                self.flights[i].close()
            except Exception as exc:  # one vehicle's files must not stop the others' closing
                self.failures.setdefault(i, f"closing failed: {type(exc).__name__}: {exc}")

    def _guard(self, i: int, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)`` for flight ``i``; a bug in it lands that vehicle and ends it (None returned)."""
        if i in self.failures:
            return None
        try:
            return fn(*args)
        except Exception as exc:
            self._fail(i, exc)
            return None

    def _fail(self, i: int, exc: Exception) -> None:
        f = self.flights[i]
        self.failures[i] = f"internal error {type(exc).__name__}: {exc}"
        f._emergency_land(exc)
