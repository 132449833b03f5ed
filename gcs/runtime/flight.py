"""The flight loop: mocap in -> fusion -> sequencer -> reference -> four channel laws -> limits ->
MAVLink out, once per tick, plus recording, failsafes and the operator's Ctrl-C.

One thread runs the loop. Zenoh callbacks (mocap samples, lockstep clock ticks) only put items on a
thread-safe queue; the loop takes them off, stamps them with the flight clock and decides when a
tick runs. Three clocks (``loop.mode``):

* ``lockstep`` — the SITL plant is the clock master (docs/PROTOCOL.md, Lockstep): the flight clock
  is the sim time of the last tick on ``sim/<vehicle>/clock``; a mocap sample published for step
  ``k`` (before tick ``k``) counts as arriving at ``t_k``. On tick ``k`` the loop drains MAVLink until it has
  received the plant's ``mavlink_tx_count`` messages (0.5 s wall deadline, then a counted
  ``lockstep_sync_miss``), runs once, and sends exactly one setpoint with
  ``time_boot_ms = round(t_k * 1000)`` — zero velocity when it is not controlling — after any
  commands, heartbeat and odometry. A repeated tick is answered by resending that setpoint. No tick
  for ``wall_watchdog_s`` (5 s) of wall time aborts the flight.
* ``mocap`` — a tick on each new sample of the primary (most trusted) source, on the monotonic
  clock; when the primary is silent, on any source's sample, and without any sample on a fallback
  timer, so that the failsafes still run.
* ``timer`` — a fixed-rate monotonic timer, ``next += period``; a tick that starts more than one
  period late is an overrun (counted), and the schedule skips ahead instead of bursting.

Per tick: the sequencer decides what to send (none, zero velocity, or the laws) and where to go
(:attr:`gcs.core.sequencer.Sequencer.reference`); :class:`gcs.core.control.ControlCore` runs the four channel laws, then
the limits (horizontal speed as a vector, vertical speed, yaw rate, and the geofence: at or beyond a
face of the box, no command further out), reports the limited command back to each law
(``law.applied``), and the command is converted ENU -> NED with :mod:`gcs.wire.frames`. A NaN never
reaches the wire (the link refuses it; the laws never return one). Each tick measures the latency
from the newest mocap sample's arrival (monotonic clock) to the setpoint leaving, and every tick is
recorded (:class:`gcs.record.recorder.FlightRecorder`, :class:`gcs.record.rerun_log.RerunLog`).

Disturbances (docs/PROTOCOL.md, :mod:`gcs.core.disturbances`): the flight hears every disturbance the plant
applies (``sim/<vehicle>/events``, whoever sent it) and logs it as an event and in the samples'
``disturbance`` column (the description, at the tick it was heard); it sends its scheduled ones
(``[[disturbances]]``, ``--disturb``) at their trajectory time, to the plant from a background
thread (in lockstep the plant answers only after the next setpoint) or into its own commands; and
it answers ``gcs disturb --target command`` on ``gcs/<vehicle>/disturb`` — with a refusal unless
started with ``allow_command_disturb``. A command-side disturbance is a velocity offset added to
the laws' output before the limits and the geofence; the laws are told their own share only.

The dashboard (:mod:`gcs.record.rerun_log`) gets every tick, the loop's latency and overruns, the fusion's
health per source at about 10 Hz (:data:`HEALTH_PERIOD_S`), the geofence and every event; what that
costs is measured and written to metrics.json (``rerun``: µs per tick in the loop and in the writer).

One time base for the operator: the flight clock, seconds since it started (the first tick), the
samples' ``time_s`` column. The console, events.jsonl (``time_s``) and the dashboard's event log
stamp every event with it, and once tracking has started also with the trajectory time ``t``.
``samples.parquet`` column ``t`` is seconds since the trajectory started. Before the tracking phase
it is negative and counts towards the sequencer's planned start (exact from the approach on; during
take-off an estimate that may move), so it is not a clock to read events by; ``clock_s`` is the
flight clock's raw reading (in lockstep the plant's sim time, as in its acknowledgements).
"""

from __future__ import annotations

import gc
import json
import math
import queue
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from gcs.core.config import CHANNELS, FlightConfig
from gcs.core.control import (
    FLEET_LAW_DT_GRID_S,
    LAW_DT_GRID_S,
    ZERO_COMMAND,
    CommandEnu,
    ControlCore,
    RefPose,
    check_plan,
    law_step_s,
)
from gcs.core.fusion import REJECTION_TEXT, FusedPose, Fusion, RejectReason
from gcs.core.sequencer import (
    Flavour,
    HoldRef,
    Outcome,
    Output,
    Phase,
    PoseView,
    RampRef,
    Say,
    SendCommand,
    Sequencer,
    SequencerConfig,
    TrackRef,
)
from gcs.wire import frames, simproto
from gcs.wire.errors import FlightAborted

LOCKSTEP_DRAIN_DEADLINE_S = 0.5
WALL_WATCHDOG_S = 5.0
# Without any mocap sample, mocap mode still ticks this many periods after the last tick.
MOCAP_FALLBACK_PERIODS = 1.5
# The queue is polled at least this often (s of wall time) so Ctrl-C and watchdogs are prompt.
_POLL_S = 0.05
_PROGRESS_PERIOD_S = 0.2
#: Fusion health goes to the dashboard this often (s of flight clock).
HEALTH_PERIOD_S = 0.1
#: A kind of mocap rejection (source, reason) is shown at once, then summed at most this often, s
#: (monotonic): a source sending garbage at 120 Hz must not drown the event log.
REJECTION_EVENT_PERIOD_S = 1.0
#: Recording write errors are shown at most this often, s (monotonic): showing one writes
#: events.jsonl, which fails too on a full disk.
RECORDING_ERROR_EVENT_PERIOD_S = 5.0


class FlightInterrupted(FlightAborted):
    """The operator stopped the flight with Ctrl-C (the vehicle was landed or left holding)."""

    exit_code = 130


# --- the loop --------------------------------------------------------------------------------------


class _InOrderSession:
    """A Zenoh session as the subscriber adapters see it, whose subscriber callbacks run directly on
    Zenoh's network thread (``Callback(..., indirect=False)``) instead of one Python thread per
    subscriber (zenoh-python's default). Only then do a step's poses reach the queue before the
    step's clock tick, as the plant publishes them (docs/PROTOCOL.md, Lockstep 1): with a thread per
    subscriber a pose can reach the queue after its step's tick, and a lockstep flight would not
    repeat.
    """

    def __init__(self, session: Any) -> None:
        self._session = session

    def declare_subscriber(self, key: str, handler: Any, **kw: Any) -> Any:
        import zenoh

        if callable(handler) and not isinstance(handler, zenoh.handlers.Callback):
            handler = zenoh.handlers.Callback(handler, indirect=False)
        return self._session.declare_subscriber(key, handler, **kw)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._session, name)


class Excitation(Protocol):
    """Something added to the commands in the tracking phase (``gcs tune``'s manoeuvre)."""

    def offset(self, t_s: float) -> Mapping[str, float] | None:
        """The offset by channel (m/s, rad/s) at trajectory time ``t_s``; None: nothing."""


@dataclass(frozen=True, slots=True)
class LawStep:
    """What the laws take this tick: reference, fused pose (ENU m, rad), step ``dt_s`` (s), whether
    they restart first (``reset``, bumpless on this reference and pose), whether a new reference
    segment starts (``restart_ref``: the reference side restarts on it, :meth:`gcs.core.control.ControlCore.restart_reference`)
    and a command-side disturbance by channel (m/s, rad/s; None: none)."""

    ref: RefPose
    pos_enu_m: tuple[float, float, float]
    yaw_rad: float
    dt_s: float
    reset: bool
    offset: Mapping[str, float] | None
    restart_ref: bool = False


@dataclass(slots=True)
class PendingTick:
    """A tick between :meth:`Flight.tick_begin` and :meth:`Flight.tick_end`. ``cmd``: what is sent
    (None: nothing, or zero velocity in lockstep); ``law``: set when the laws must step first."""

    now: float
    started_mono: float
    fused: FusedPose | None
    ref: RefPose
    pose_age_s: float
    dt_tick_s: float
    cmd: CommandEnu | None
    law: LawStep | None


@dataclass
class FlightResult:
    """What a flight ended with. ``metrics`` is metrics.json's content."""

    outcome: Outcome
    message: str
    record_dir: Path
    metrics: dict[str, Any]
    sim_time_s: float | None = None
    wall_time_s: float = 0.0

    @property
    def completed(self) -> bool:
        return self.outcome is Outcome.COMPLETED

    def raise_if_not_completed(self) -> None:
        if self.outcome is Outcome.COMPLETED:
            return
        if self.outcome in (Outcome.INTERRUPTED, Outcome.HELD):
            raise FlightInterrupted(self.message)
        raise FlightAborted(self.message)


class Flight:
    """One flight. Build it (pure: no sockets), then :meth:`run` it once.

    ``record_dir``: the folder for the flight's files. ``expected_flavour``: refuse a vehicle of
    the other autopilot. ``log``: where phase changes and events are printed (``None``: nowhere).
    ``progress``: a callable given a one-line status about 5 times a second (``None``: none).
    ``plant_alive``/``plant_stderr``: for ``--sim``, so a plant that dies mid-flight ends it.
    """

    def __init__(self, cfg: FlightConfig, *, record_dir: Path, expected_flavour: Flavour | None = None,
                 log: Callable[[str, str], None] | None = None, progress: Callable[[str], None] | None = None,
                 plant_alive: Callable[[], bool] | None = None, plant_stderr: Callable[[], str] | None = None,
                 meta: Mapping[str, Any] | None = None, wall_watchdog_s: float = WALL_WATCHDOG_S,
                 allow_command_disturb: bool = False, command_disturb_endpoint: str | None = None,
                 entity_prefix: str = "", recording_id: str | None = None, blueprint: Any = None,
                 claim_owner: bool = True, excitation: Excitation | None = None) -> None:
        from gcs.core.disturbances import CommandDisturber, to_scheduled

        self.cfg = cfg
        self.record_dir = Path(record_dir)
        self.mode = cfg.loop.mode
        self.period_s = 1.0 / cfg.loop.rate_hz
        # With its start pose override, the vehicle's formation offset and time shift (a fleet's
        # place; zero for one vehicle).
        self.traj = cfg.trajectory.build()
        #: Fleet dashboard: entity paths under ``/<entity_prefix>/...``, one shared recording id, the
        #: fleet's blueprint (gcs.record.rerun_log.RerunLog; "" / None / None: one vehicle, at the root).
        self.entity_prefix = entity_prefix
        self.recording_id = recording_id
        self.blueprint = blueprint
        #: Declare the Zenoh ownership token gcs/<vehicle>/owner/<station> and refuse a vehicle that
        #: another station's token already claims (docs/PROTOCOL.md, Ownership).
        self.claim_owner = claim_owner
        self._owner: Any = None
        self.duration_s = float(cfg.trajectory.duration_s or self.traj.default_duration_s)
        check_plan(self.traj, self.duration_s, cfg)
        start_pos, start_yaw = self.traj.start_pose()
        self.seq_cfg = SequencerConfig(
            start_pos_enu_m=(float(start_pos[0]), float(start_pos[1]), float(start_pos[2])),
            start_yaw_rad=float(start_yaw), track_duration_s=self.duration_s,
            takeoff_height_m=cfg.flight.takeoff_height_m, takeoff_speed_mps=cfg.flight.takeoff_speed_mps,
            approach_speed_mps=cfg.flight.approach_speed_mps,
            approach_yaw_rate_radps=min(0.5, cfg.limits.max_yaw_rate_radps),
            settle_s=cfg.flight.settle_s, land_timeout_s=cfg.flight.land_timeout_s,
            command_timeout_s=cfg.mavlink.command_timeout_s, command_retries=cfg.mavlink.command_retries,
            heartbeat_timeout_s=cfg.mavlink.heartbeat_timeout_s, mocap_timeout_s=cfg.mavlink.heartbeat_timeout_s,
            hold_after_s=cfg.failsafe.hold_after_s, land_after_s=cfg.failsafe.land_after_s,
            link_description=cfg.mavlink.connection, expected_flavour=expected_flavour)
        self.core = ControlCore.build(cfg.controller, cfg.gains_for(), cfg.limits, cfg.geofence)
        self.fusion = Fusion(cfg.sources, cfg.fusion)
        # Mocap mode ticks on the most trusted source (the fusion's first choice).
        self.primary = min(range(len(cfg.sources)), key=lambda i: (cfg.sources[i].sigma_m, i))
        self.log = log
        self.progress = progress
        self.plant_alive = plant_alive
        self.plant_stderr = plant_stderr
        self.meta = dict(meta or {})
        self.wall_watchdog_s = wall_watchdog_s
        #: Whether ``gcs disturb --target command`` from another process may add to the commands.
        self.allow_command_disturb = allow_command_disturb
        #: Where the command-disturbance queryable also listens (None: only the flight's endpoints).
        self.command_disturb_endpoint = command_disturb_endpoint
        self.schedule = sorted((to_scheduled(d, i) for i, d in enumerate(cfg.disturbances)), key=lambda s: s.t_s)
        self.disturber = CommandDisturber()
        #: Added to the commands in the tracking phase, like a command-side disturbance (the laws are
        #: told their own share only): ``gcs tune``'s identification manoeuvre (gcs.tools.tune.manoeuvre).
        self.excitation = excitation
        self.seq: Sequencer | None = None
        self.counters: dict[str, int] = {}
        self._q: queue.SimpleQueue[tuple[Any, ...]] = queue.SimpleQueue()
        self._interrupts = 0
        self._interrupts_handled = 0
        self._ran = False
        self._closed = False
        self._wall0 = 0.0
        self._wall_s = 0.0
        self._metrics: dict[str, Any] = {}
        self._link_obj: Any = None  # the link, even if it failed to open (closed at close())
        self._session: Any = None  # the flight's own Zenoh sessions (None: shared, not closed here)
        self._disturb_session: Any = None
        self._subs: list[Any] = []
        #: The Rerun writer's flush period, s (None: RerunLog's default); a big fleet flushes less often.
        self.rerun_batch_s: float | None = None
        #: A fleet's shared writer threads for the recorder and the Rerun log (gcs.record.writer_pool;
        #: None: a thread of their own).
        self.writer_pool: Any = None
        self.rerun_pool: Any = None
        #: Driven by gcs.runtime.fleet_loop (one thread for many vehicles): the driver counts overruns.
        self.shared_loop = False
        #: Set by that driver for one tick when the link has nothing to read (the poll is skipped).
        self.link_quiet = False
        #: Set by that driver in real time: the mocap subscribers are its channels, not callbacks.
        self.mocap_hub: Any = None
        #: True once the loop runs (Ctrl-C then lands instead of stopping the start-up).
        self.loop_started = False
        # loop state
        self._mono0 = 0.0
        self._last_tick_now: float | None = None
        self._last_tick_mono = 0.0  # when the last tick ran (monotonic)
        self._last_clock_mono = 0.0  # when the lockstep clock last advanced (monotonic)
        self._repeats_at_progress = 0
        self._last_sample_mono: float | None = None  # newest accepted sample (monotonic)
        self._latency_from_mono: float | None = None
        self._last_primary_mono = -math.inf
        self._last_fused_seq = -1
        self._last_law_t: float | None = None
        self._law_segment: object = None  # the sequencer's reference the laws last stepped on
        self._prev_output = Output.NONE
        self._last_cmd = ZERO_COMMAND
        self._last_setpoint: tuple[int, tuple[float, float, float], float] | None = None
        self._next_odometry_s = -math.inf
        self._overruns = 0
        self._ticks = 0
        # lockstep state
        self._last_step: int | None = None
        self._newest_clock_step = -1  # newest tick step heard (Zenoh thread)
        self._backlog_reported_mono = -math.inf  # when skipping a backlog was last reported
        self._backlog_resync = False  # the next drain re-baselines at once (a backlog was skipped)
        self._sim_t: float | None = None
        self._step_samples: list[tuple[int, bytes, float]] = []  # poses waiting for their tick
        self._rx_offset = 0
        self._sync_misses = 0
        self._first_sim_t: float | None = None
        self._next_timer_mono = 0.0
        self._last_progress_mono = -math.inf
        self._last_plant_check = 0.0
        self._link: Any = None
        self._recorder: Any = None
        self._rerun: Any = None
        self._law_errors = 0
        self._tick_info: simproto.ClockTick | None = None
        # disturbances and the dashboard
        self._side_q: queue.SimpleQueue[tuple[Any, ...]] = queue.SimpleQueue()
        self._next_scheduled = 0
        self._marks: list[str] = []
        self._command_disturbed = False
        self._cmd_server: Any = None
        self._plant_sender: Any = None
        self._next_health_s = -math.inf
        self._rerun_s = 0.0  # time the loop spent handing data to the Rerun log (s)
        # bad input and recording problems shown to the operator (rate-limited)
        self._rejections_unshown: dict[tuple[int, str], int] = {}
        self._rejection_shown_mono: dict[tuple[int, str], float] = {}
        self._recording_errors_seen = 0
        self._recording_error_shown_mono = -math.inf

    # --- inputs from other threads (Zenoh callbacks, signal handlers) ------------------------------

    def on_sample(self, idx: int, payload: bytes) -> None:
        """Zenoh thread: a mocap payload of source ``idx``."""
        self._q.put(("pose", idx, payload, time.monotonic()))

    def on_clock(self, tick: simproto.ClockTick) -> None:
        """Zenoh thread: a lockstep clock tick."""
        # Noted before queuing: the loop, seeing a newer tick noted than the one it takes, knows
        # it is behind (e.g. the process was stopped) and skips to the newest.
        self._newest_clock_step = max(self._newest_clock_step, tick.step)
        self._q.put(("clock", tick, time.monotonic()))

    def on_plant_event(self, obj: dict[str, Any]) -> None:
        """Zenoh thread: an event of the plant (the acknowledgement of an applied disturbance)."""
        self._side_q.put(("plant_event", obj))

    def on_scheduled_result(self, dist: simproto.Disturbance, ack: dict[str, Any] | None, error: str | None) -> None:
        """Sender thread: the plant's answer to a scheduled disturbance."""
        self._side_q.put(("scheduled_result", dist, ack, error))

    def interrupt(self) -> None:
        """Ctrl-C (signal-safe): the first lands under control, the second holds position and exits."""
        self._interrupts += 1

    # --- running ------------------------------------------------------------------------------------

    def run(self, *, start_plant: Callable[[], None] | None = None) -> FlightResult:
        """Fly. Opens the MAVLink link, then calls ``start_plant`` (``--sim``), then opens Zenoh and
        the recording; always closes them. Returns the outcome; raises :class:`FlightAborted` only
        when the flight could not start at all (link, Zenoh, recording folder)."""
        self._claim_run()
        try:
            self.open_link()
            if start_plant is not None:
                start_plant()
            self.open_rest()
            self._mono0 = time.monotonic()
            self._loop()
        finally:
            self.close()
        return self.result()

    # The steps of run(), for a driver that flies many vehicles in one thread (gcs.runtime.fleet_loop):
    # open_link() for every vehicle, then the plant, then open_rest() for every vehicle, then
    # ticks (take_item / tick_begin / tick_end), then close() and result().

    def _claim_run(self) -> None:
        if self._ran:
            raise RuntimeError("a Flight runs once")
        self._ran = True
        self._wall0 = time.monotonic()

    def open_link(self) -> None:
        """Open the MAVLink link (before the plant starts, so that none of its messages is missed)."""
        from gcs.io.mavlink_link import MavlinkLink, load_signing_key

        if not self._ran:
            self._claim_run()
        cfg = self.cfg
        key = load_signing_key(cfg.mavlink.signing_key) if cfg.mavlink.signing_key is not None else None
        link = MavlinkLink(cfg.mavlink.connection, source_system=cfg.mavlink.source_system,
                           source_component=cfg.mavlink.source_component, target_system=cfg.mavlink.target_system,
                           signing_key=key)
        # Kept before open(), so that close() closes a link that failed half-way too.
        self._link_obj = link
        link.open()
        self._link = link

    def open_rest(self, *, session: Any = None, command_session: Any = None) -> None:
        """Open Zenoh, the ownership claim, the recording, the subscribers and the disturbance
        endpoints. ``session``/``command_session``: Zenoh sessions shared with other vehicles (a
        fleet; they stay open at :meth:`close`), else the flight opens its own."""
        from gcs.io.disturb_zenoh import CommandDisturbServer, PlantDisturbSender, open_command_session
        from gcs.io.mocap_zenoh import ClockSubscriber, EventSubscriber, MocapSubscriber
        from gcs.record.recorder import FlightRecorder
        from gcs.record.rerun_log import RerunLog
        from gcs.wire.zenoh_conf import open_session

        cfg = self.cfg
        if session is None:
            session = open_session(cfg.zenoh.options())
            self._session = session
        if self.claim_owner:
            from gcs.io.ownership import claim_vehicle

            # Before anything is recorded or sent: two stations must never command one vehicle.
            self._owner = claim_vehicle(session, cfg.vehicle)
        fleet_kw: dict[str, Any] = {}
        if self.entity_prefix:
            fleet_kw["entity_prefix"] = self.entity_prefix
        if self.blueprint is not None:
            fleet_kw["blueprint"] = self.blueprint
        if self.rerun_batch_s is not None:
            fleet_kw["batch_s"] = self.rerun_batch_s
        if self.rerun_pool is not None:
            fleet_kw["pool"] = self.rerun_pool
        self._rerun = RerunLog(self.record_dir / "flight.rrd", mode=cfg.viewer, url=cfg.viewer_url,
                               recording_id=self.recording_id or self.record_dir.name,
                               controller=cfg.controller, sources=[s.label for s in cfg.sources],
                               # A fleet's vehicles share one recording: one name for all of them.
                               recording_name=(f"{cfg.controller} {cfg.trajectory.name} fleet ({self.recording_id})"
                                               if self.recording_id else
                                               f"{cfg.controller} {cfg.trajectory.name} ({self.record_dir.name})"),
                               **fleet_kw)
        meta = {"controller": cfg.controller, "trajectory": cfg.trajectory.name, "duration_s": self.duration_s,
                "rate_hz": cfg.loop.rate_hz, "vehicle": cfg.vehicle, "loop_mode": self.mode,
                "gain_set": cfg.describe_gains(),
                "gains": {ch: law.params for ch, law in self.core.laws.items()}, **self.meta}
        recorder = FlightRecorder(self.record_dir, meta=meta, config=cfg.resolved_dict(), rerun=self._rerun,
                                  pool=self.writer_pool)
        recorder.open()
        self._recorder = recorder
        self._say_raw("config", f"{cfg.controller} gains: {cfg.describe_gains()}")
        self._rerun.log_reference_path(self.traj.path(self.duration_s))
        lo, hi = cfg.geofence.min_enu_m, cfg.geofence.max_enu_m
        self._rerun.log_geofence(lo, hi)
        self._say_raw("geofence", "geofence " + ", ".join(f"{a} {lo[i]:g}..{hi[i]:g} m"
                                                           for i, a in enumerate("xyz")))
        for problem in self._rerun.viewer_problems:
            self._say_raw("warning", f"viewer: {problem}")
        if self._rerun.web_url:
            self._say_raw("viewer", f"Rerun web viewer at {self._rerun.web_url}")
        elif self._rerun.viewer_url:
            self._say_raw("viewer", f"streaming to the Rerun viewer at {self._rerun.viewer_url}")
        ordered = _InOrderSession(session)
        # A real-time fleet's loop takes the poses from Zenoh's channels (gcs.runtime.fleet_loop.ChannelHub).
        mocap_session = self.mocap_hub.session(session) if self.mocap_hub is not None else ordered
        self._subs.append(MocapSubscriber(mocap_session, [s.key for s in cfg.sources], self.on_sample))
        if self.mode == "lockstep":
            self._subs.append(ClockSubscriber(ordered, cfg.vehicle, self.on_clock))
        # On the in-order session too: the plant publishes an applied disturbance before the clock
        # tick of its step, so the loop hears it on that tick (PROTOCOL, Lockstep 1).
        self._subs.append(EventSubscriber(ordered, cfg.vehicle, self.on_plant_event))
        if command_session is None:
            command_session, problem = open_command_session(cfg.zenoh.options(), self.command_disturb_endpoint)
            self._disturb_session = command_session
            if problem is not None:
                self._say_raw("warning", problem)
        else:
            problem = None
        self._cmd_server = CommandDisturbServer(command_session, cfg.vehicle, allowed=self.allow_command_disturb)
        self._cmd_server.open()
        if self.command_disturb_endpoint is not None and problem is None and self.allow_command_disturb:
            # A refusal is said when a request is refused (_disturbances), not in advance.
            self._say_raw("config", f"gcs disturb --target command: allowed, on {self.command_disturb_endpoint}")
        if any(s.target == "plant" for s in self.schedule):
            self._plant_sender = PlantDisturbSender(session, cfg.vehicle, self.on_scheduled_result)
            self._plant_sender.open()
        for s in self.schedule:
            self._say_raw("config", f"scheduled disturbance: {s.describe()}")

    def close(self) -> None:
        """Close whatever was opened (idempotent): the disturbance endpoints, the subscribers, the
        ownership claim, the flight's own Zenoh sessions, the recording (metrics.json) and the link."""
        if self._closed:
            return
        self._closed = True
        if self._cmd_server is not None:
            self._cmd_server.close()
        if self._plant_sender is not None:
            self._plant_sender.close()
        for sub in reversed(self._subs):
            sub.close()
        if self._owner is not None:
            self._owner.close()
        for sess in (self._disturb_session, self._session):
            if sess is not None:
                try:
                    sess.close()
                except Exception:  # closing a session that lost its peer; nothing to release
                    pass
        self._wall_s = time.monotonic() - self._wall0
        link = self._link_obj
        if self._recorder is not None:
            self._metrics = self._recorder.close(self._extra_metrics(link, self._wall_s))
        if link is not None:
            link.close()

    def result(self) -> FlightResult:
        """How the flight ended (after :meth:`close`)."""
        seq = self.seq
        outcome = seq.outcome if seq is not None and seq.outcome is not None else Outcome.ABORTED
        message = seq.message if seq is not None else "the flight did not start"
        sim_t = None
        if self._sim_t is not None and self._first_sim_t is not None:
            sim_t = self._sim_t - self._first_sim_t
        return FlightResult(outcome, message, self.record_dir, self._metrics, sim_time_s=sim_t,
                            wall_time_s=self._wall_s)

    def _extra_metrics(self, link: Any, wall_s: float) -> dict[str, Any]:
        seq = self.seq
        loop: dict[str, Any] = {"overruns": self._overruns, "mode": self.mode}
        if self.mode == "lockstep":
            loop["lockstep_sync_miss"] = self._sync_misses
            if self._sim_t is not None and self._first_sim_t is not None and wall_s > 0:
                sim = self._sim_t - self._first_sim_t
                loop["sim_time_s"] = sim
                loop["wall_time_s"] = wall_s
                loop["speedup"] = sim / wall_s
        now = self._last_tick_now if self._last_tick_now is not None else 0.0
        health = []
        for h in self.fusion.health(now):
            health.append({"name": h.name, "key": h.key, "accepted": h.accepted, "rejected": h.rejected,
                           "settling": h.settling,
                           "reanchors": h.reanchors, "excluded": h.excluded})
        return {
            "loop": loop,
            "outcome": seq.outcome.value if seq is not None and seq.outcome is not None else "aborted",
            "outcome_message": seq.message if seq is not None else "the flight did not start",
            "flavour": seq.flavour.value if seq is not None and seq.flavour is not None else None,
            "counters": {"flight": dict(self.counters), "sequencer": dict(seq.counters) if seq else {},
                         "limits": dict(self.core.counters), "mavlink": dict(link.counters)},
            "sources": health,
            "rerun": self._rerun_cost(),
            "disturbances": {"command_requests": dict(self._cmd_server.counters) if self._cmd_server else {},
                             "command_applied": self.disturber.applied,
                             "scheduled": len(self.schedule), "scheduled_sent": self._next_scheduled},
        }

    def _rerun_cost(self) -> dict[str, Any]:
        """What the dashboard cost: µs per tick in the loop (queuing) and in the writer thread."""
        rr = self._rerun
        ticks = max(1, self._ticks)
        if rr is None:
            return {}
        return {"loop_us_per_tick": self._rerun_s / ticks * 1e6, "writer_us_per_tick": rr.write_s / ticks * 1e6,
                "dropped": rr.dropped, "failures": rr.failures}

    def _loop(self) -> None:
        # Everything built so far (modules, sessions, laws) lives for the whole flight: move it out
        # of the collector's way, so that a full collection cannot stall a tick for tens of ms.
        gc.collect()
        gc.freeze()
        self.loop_started = True
        self._next_timer_mono = time.monotonic()
        self._last_tick_mono = self._last_clock_mono = time.monotonic()
        try:
            while True:
                self.handle_interrupts()
                if self.seq is not None and self.seq.finished:
                    return
                now = self._wait_tick()
                if now is None:
                    continue
                self._tick(now)
                if self.seq is not None and self.seq.finished:
                    return
        except Exception as exc:
            self._emergency_land(exc)
            raise
        finally:
            self._flush_rejections()

    def _emergency_land(self, exc: Exception) -> None:
        """A bug in the loop: ask the autopilot to land (best effort) before the error propagates."""
        from gcs.core.sequencer import AIRBORNE_PHASES, MAV_CMD_NAV_LAND

        seq = self.seq
        text = f"internal error {type(exc).__name__}: {exc}"
        try:
            if seq is not None and seq.phase in AIRBORNE_PHASES and self._link is not None:
                self._link.send_command_long(MAV_CMD_NAV_LAND, ())
                text += "; sent NAV_LAND"
            self._say_raw("error", text)
        except Exception:  # already failing; the original error is what matters
            pass

    def handle_interrupts(self) -> None:
        while self._interrupts_handled < self._interrupts:
            self._interrupts_handled += 1
            t = self._last_tick_now if self._last_tick_now is not None else 0.0
            if self.seq is None:
                self.seq = Sequencer(self.seq_cfg, t)
            if self._interrupts_handled == 1:
                acts = self.seq.request_land(t)
            else:
                acts = self.seq.request_hold_exit(t)
            self._carry_out(t, acts)

    # --- clocks -------------------------------------------------------------------------------------

    def _wait_tick(self) -> float | None:
        if self.mode == "lockstep":
            return self._wait_lockstep()
        if self.mode == "timer":
            return self._wait_timer()
        return self._wait_mocap()

    def _get(self, timeout_s: float) -> tuple[Any, ...] | None:
        try:
            return self._q.get(timeout=max(0.0, min(timeout_s, _POLL_S)))
        except queue.Empty:
            return None

    def _absorb_sample(self, idx: int, payload: bytes, arrival_s: float, mono: float) -> bool:
        reason = self.fusion.add_sample(idx, arrival_s, payload)
        if reason is RejectReason.SETTLING:  # not a rejection (gcs.core.fusion, "timing baseline"): not shown
            self._count("mocap_settling")
            return False
        if reason is not None:
            self._count(f"mocap_rejected_{reason.value}")
            self._show_rejection(idx, reason.value, mono)
            return False
        self._last_sample_mono = mono if self._last_sample_mono is None else max(self._last_sample_mono, mono)
        if idx == self.primary:
            self._last_primary_mono = mono
        return True

    def _show_rejection(self, idx: int, reason: str, mono: float) -> None:
        """An event for a rejected mocap sample: the first of its kind at once, then the count of
        the rest at most every :data:`REJECTION_EVENT_PERIOD_S` (and at the end of the flight)."""
        key = (idx, reason)
        unshown = self._rejections_unshown.get(key, 0) + 1
        last = self._rejection_shown_mono.get(key)
        if last is not None and mono - last < REJECTION_EVENT_PERIOD_S:
            self._rejections_unshown[key] = unshown
            return
        self._rejections_unshown[key] = 0
        self._rejection_shown_mono[key] = mono
        self._say_raw("warning", self._rejection_text(idx, reason, unshown, first=last is None))

    def _rejection_text(self, idx: int, reason: str, n: int, *, first: bool) -> str:
        src = self.cfg.sources[idx]
        total = self.counters.get(f"mocap_rejected_{reason}", 0)
        what = REJECTION_TEXT.get(reason, reason)
        head = f"mocap: rejected a sample of {src.label!r} ({src.key}): {reason} ({what})"
        if first:
            return head
        return f"{head}; {n} since the last report, {total} of this kind in all"

    def _flush_rejections(self) -> None:
        """Show the rejections counted since their last event (the flight is ending)."""
        for (idx, reason), n in sorted(self._rejections_unshown.items()):
            if n:
                self._say_raw("warning", self._rejection_text(idx, reason, n, first=False))
        self._rejections_unshown.clear()

    def _check_recording(self) -> None:
        """Show new recording write errors (full disk, unwritable folder): the flight goes on, the
        operator must know the recording is incomplete. Rate-limited; events.jsonl may fail too."""
        rec = self._recorder
        if rec is None or rec.write_errors == self._recording_errors_seen:
            return
        mono = time.monotonic()
        if mono - self._recording_error_shown_mono < RECORDING_ERROR_EVENT_PERIOD_S:
            return
        self._recording_error_shown_mono = mono
        self._recording_errors_seen = rec.write_errors
        latest = rec.errors[-1] if rec.errors else "unknown"
        self._say_raw("error", f"recording error ({rec.write_errors} so far; the flight goes on, the recording "
                               f"is incomplete): {latest}")

    def _wait_lockstep(self) -> float | None:
        item = self._get(_POLL_S)
        mono = time.monotonic()
        if item is None:
            self.check_watchdogs(mono)
            return None
        return self.take_lockstep(item, mono)

    def take_lockstep(self, item: tuple[Any, ...], mono: float) -> float | None:
        """One item of the queue in lockstep: a pose waits for its step's tick; a clock tick
        returns the flight clock of the tick to run now (None: nothing to run)."""
        if item[0] == "pose":
            # Published for the coming step: it counts as arriving at that step's time (PROTOCOL 2).
            _, idx, payload, arrived = item
            self._step_samples.append((idx, payload, arrived))
            return None
        _, tick, arrived = item
        samples, self._step_samples = self._step_samples, []
        for idx, payload, at in samples:
            self._absorb_sample(idx, payload, tick.sim_time_s, at)
        if tick.step < self._newest_clock_step and (self._last_step is None or tick.step > self._last_step):
            # A backlog of ticks (this process was stopped or starved while the plant free-ran):
            # answering each in turn would fly the vehicle seconds behind the plant on stale
            # poses. Take its poses at their own time, answer only the newest tick.
            self._count("lockstep_backlog_ticks_skipped")
            if mono - self._backlog_reported_mono >= REJECTION_EVENT_PERIOD_S:  # not every catch-up
                self._backlog_reported_mono = mono
                self._say_raw("warning", f"behind the plant's clock (step {tick.step}, newest {self._newest_clock_step}):"
                                         " skipping to the newest tick "
                                         f"({self.counters['lockstep_backlog_ticks_skipped']} skipped in all)")
            self._last_clock_mono = mono
            self._backlog_resync = True
            return None
        if self._last_step is not None and tick.step == self._last_step:
            self._count("lockstep_repeated_tick")
            # Read MAVLink too: a udpin link learns where to send only from a received datagram,
            # and at start-up the plant's first messages can all have gone before we listened;
            # its join heartbeats (1 Hz) then wait in the socket, and without this read every
            # re-sent answer went nowhere (the plant re-sent tick 0 until the watchdog fired).
            self._absorb_link_events()
            self._resend_last_setpoint()
            return None
        if self._last_step is not None and tick.step < self._last_step:
            self._count("lockstep_old_tick")
            return None
        # The watchdog counts progress: a plant re-sending one tick (e.g. it rejects our setpoints)
        # is as stuck as a silent one.
        self._last_clock_mono = mono
        self._repeats_at_progress = self.counters.get("lockstep_repeated_tick", 0)
        self._last_step = tick.step
        self._sim_t = tick.sim_time_s
        if self._first_sim_t is None:
            self._first_sim_t = tick.sim_time_s
        self._tick_info = tick
        return float(tick.sim_time_s)

    def _absorb_link_events(self) -> None:
        """MAVLink read between ticks, its events handed to the sequencer at the last tick's time."""
        events = self._link.poll()
        if not events or self.seq is None or self._last_tick_now is None:
            return
        now = self._last_tick_now
        acts: list[Any] = []
        for ev in events:
            acts += self.seq.on_event(now, ev)
        self._carry_out(now, acts)

    def _wait_mocap(self) -> float | None:
        fallback = self._last_tick_mono + MOCAP_FALLBACK_PERIODS * self.period_s
        item = self._get(fallback - time.monotonic())
        if item is None:
            mono = time.monotonic()
            self.check_watchdogs(mono)
            return mono - self._mono0 if mono >= fallback else None
        # Take everything queued, so that a loop that fell behind ticks once on the newest data
        # instead of on each stale sample in turn.
        trigger = False
        while item is not None:
            trigger = self.take_mocap(item) or trigger
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                item = None
        mono = time.monotonic()
        if trigger and mono - self._last_tick_mono >= 0.5 * self.period_s:
            return mono - self._mono0
        return None

    def take_mocap(self, item: tuple[Any, ...]) -> bool:
        """One item of the queue in mocap mode: True if it should trigger a tick (an accepted
        sample of the primary source, or of any source while the primary is silent)."""
        if item[0] != "pose":
            return False
        _, idx, payload, arrived = item
        primary_silent = arrived - self._last_primary_mono > MOCAP_FALLBACK_PERIODS * self.period_s
        if self._absorb_sample(idx, payload, arrived - self._mono0, arrived):
            return bool(idx == self.primary or primary_silent)
        return False

    def take_timer(self, item: tuple[Any, ...]) -> None:
        """One item of the queue in timer mode: a sample is fused at once; the timer decides the ticks."""
        if item[0] == "pose":
            _, idx, payload, arrived = item
            self._absorb_sample(idx, payload, arrived - self._mono0, arrived)

    def _wait_timer(self) -> float | None:
        mono = time.monotonic()
        if mono >= self._next_timer_mono:
            if mono - self._next_timer_mono > self.period_s:
                self._overruns += 1
            self._next_timer_mono += self.period_s
            if self._next_timer_mono <= mono:  # far behind: skip ahead rather than burst
                self._next_timer_mono = mono + self.period_s
            return mono - self._mono0
        item = self._get(self._next_timer_mono - mono)
        if item is not None:
            self.take_timer(item)
        self.check_watchdogs(time.monotonic())
        return None

    def check_watchdogs(self, mono: float) -> None:
        if mono - self._last_plant_check >= 0.5 and self.plant_alive is not None:
            self._last_plant_check = mono
            if not self.plant_alive():
                tail = self.plant_stderr() if self.plant_stderr is not None else ""
                self._abort("the SITL plant exited during the flight" + (f"; its stderr ends with:\n{tail}"
                                                                          if tail else ""))
                return
        if self.mode == "lockstep" and mono - self._last_clock_mono > self.wall_watchdog_s:
            if self._last_step is None:
                self._abort(f"no lockstep clock tick from the plant on {simproto.clock_key(self.cfg.vehicle)} for "
                            f"{self.wall_watchdog_s:g} s of wall time (is it running with lockstep = true?)")
            elif self.counters.get("lockstep_repeated_tick", 0) > self._repeats_at_progress:
                self._abort(f"the lockstep clock is stuck at step {self._last_step}: the plant keeps re-sending it "
                            f"and has not taken a setpoint for {self.wall_watchdog_s:g} s of wall time (does it "
                            "reject our MAVLink, e.g. a different signing key?)")
            else:
                self._abort(f"the lockstep clock stopped: no tick from the plant on "
                            f"{simproto.clock_key(self.cfg.vehicle)} for {self.wall_watchdog_s:g} s of wall time")

    def _abort(self, message: str) -> None:
        t = self._last_tick_now if self._last_tick_now is not None else 0.0
        if self.seq is None:
            self.seq = Sequencer(self.seq_cfg, t)
        self._carry_out(t, self.seq.abort(t, message))

    # --- one tick ------------------------------------------------------------------------------------

    def _tick(self, now: float) -> None:
        pending = self.tick_begin(now)
        step = pending.law
        if step is not None:
            try:
                if step.reset:
                    self.core.reset(step.ref, step.pos_enu_m, step.yaw_rad)
                elif step.restart_ref:
                    self.core.restart_reference(step.ref)
                cmd = self.core.step(step.ref, step.pos_enu_m, step.yaw_rad, step.dt_s, step.offset)
            except ValueError as exc:  # controllers.ControllerInputError: refuse the tick, never send garbage
                cmd = self.law_refused(exc)
            else:
                cmd = self.law_done(step, cmd)
            pending.cmd = cmd
        self.tick_end(pending)

    def tick_begin(self, now: float) -> PendingTick:
        """The first half of a tick: MAVLink in, fusion, the sequencer, disturbances, the reference
        and what to command. When the laws must step (``law`` is set) the caller steps them (one
        vehicle: :meth:`_tick`; a fleet: one batch for all, :mod:`gcs.runtime.fleet_loop`) and reports with
        :meth:`law_done` / :meth:`law_refused` before :meth:`tick_end`."""
        started = self._last_tick_mono = time.monotonic()
        link = self._link
        if self.seq is None:
            self.seq = Sequencer(self.seq_cfg, now)
            self._event(now, "flight", f"flight clock started ({self.mode} mode, {self.cfg.loop.rate_hz:g} Hz)")
        seq = self.seq
        dt_tick = now - self._last_tick_now if self._last_tick_now is not None else self.period_s
        self._last_tick_now = now
        self._ticks += 1
        if self.mode == "lockstep" and self._tick_info is not None:
            events = self._drain(self._tick_info.mavlink_tx_count)
        elif self.link_quiet:
            events = []  # a fleet's poller saw nothing to read on the link (gcs.runtime.fleet_loop)
        else:
            events = link.poll()
        self.link_quiet = False
        acts: list[Any] = []
        for ev in events:
            acts += seq.on_event(now, ev)
        fused = self.fusion.fuse(now)
        new_pose = fused is not None and fused.seq != self._last_fused_seq
        pose_age = fused.age_s if fused is not None else self.fusion.last_pose_age(now)
        view = None
        if fused is not None:
            p = fused.pos_enu_m
            view = PoseView((float(p[0]), float(p[1]), float(p[2])), float(fused.yaw_rad))
        ready, detail = True, ""
        if seq.phase is Phase.PREFLIGHT:
            ready, detail = self._mocap_ready(now)
        acts += seq.tick(now, view, pose_age, ready, detail)
        self._carry_out(now, acts)
        self._disturbances(now)

        ref = self._reference(now, view)
        planned = self._command_plan(now, seq.output, ref, fused, new_pose)
        if fused is not None:
            self._last_fused_seq = fused.seq
        self._prev_output = seq.output
        if isinstance(planned, LawStep):
            return PendingTick(now, started, fused, ref, pose_age, dt_tick, None, planned)
        return PendingTick(now, started, fused, ref, pose_age, dt_tick, planned, None)

    def tick_end(self, pending: PendingTick) -> None:
        """The second half of a tick: heartbeat, odometry, the setpoint, latency, recording, progress."""
        now, cmd, fused = pending.now, pending.cmd, pending.fused
        self._link.maybe_send_heartbeat(now)
        self._maybe_odometry(now, fused)
        if cmd is not None:
            self._send_setpoint(now, cmd)
        elif self.mode == "lockstep":
            self._send_setpoint(now, ZERO_COMMAND)  # the plant advances on exactly one setpoint per tick
        sent_mono = time.monotonic()
        latency_ms = math.nan
        if self._last_sample_mono is not None and self._last_sample_mono != self._latency_from_mono:
            latency_ms = (sent_mono - self._last_sample_mono) * 1000.0
            self._latency_from_mono = self._last_sample_mono
        if sent_mono - pending.started_mono > self.period_s and self.mode != "timer" and not self.shared_loop:
            self._overruns += 1
        self._record(now, fused, pending.ref, cmd, latency_ms, pending.pose_age_s, pending.dt_tick_s)
        self._maybe_progress(now, fused, pending.ref)

    def _drain(self, tx_count: int) -> list[Any]:
        """Receive MAVLink until the plant's ``tx_count`` messages are in (wall deadline)."""
        link = self._link
        sysid = self.cfg.mavlink.target_system or link.target_system or 1
        need = tx_count - self._rx_offset
        events: list[Any] = link.poll()
        if self._backlog_resync:
            # Right after skipping a backlog the plant free-ran: what it sent meanwhile is in or
            # lost, and waiting out the deadline for the lost part would stall the plant past its
            # lockstep timeout again (and again). Re-baseline at once instead.
            self._backlog_resync = False
            short = need - link.rx_count(sysid)
            if short > 0:
                self._count("lockstep_backlog_resync")
                self._rx_offset += short
            return events
        deadline = time.monotonic() + LOCKSTEP_DRAIN_DEADLINE_S
        while link.rx_count(sysid) < need:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                # Lost datagrams (or messages sent before we listened): count and re-baseline.
                self._sync_misses += 1
                self._rx_offset += need - link.rx_count(sysid)
                break
            link.wait_readable(min(remaining, 0.05))
            events += link.poll()
        return events

    def _mocap_ready(self, now: float) -> tuple[bool, str]:
        bad = []
        for h in self.fusion.health(now):
            if not h.healthy:
                age = "never" if math.isinf(h.age_s) else f"{h.age_s:.2f} s ago"
                rej = ", ".join(f"{k} {v}" for k, v in h.rejected.items()) or "none"
                bad.append(f"source {h.name!r}: {h.accepted} samples accepted (last {age}), rejected: {rej}")
        return not bad, "; ".join(bad)

    def _reference(self, now: float, view: PoseView | None) -> RefPose:
        seq = self.seq
        assert seq is not None
        ref = seq.reference
        if isinstance(ref, TrackRef):
            return RefPose.from_sample(self.traj.sample(now - ref.t0_s))
        if isinstance(ref, RampRef):
            pos, yaw = ref.at(now)
            vel, yaw_rate, acc, yaw_acc = ref.derivatives_at(now)
            return RefPose(pos, yaw, vel, yaw_rate, acc, yaw_acc)
        if isinstance(ref, HoldRef):
            pos, yaw = ref.at(now)
            return RefPose(pos, yaw)
        if view is not None:
            return RefPose(view.pos_enu_m, view.yaw_rad)
        return RefPose((math.nan, math.nan, math.nan), math.nan)

    def _command_plan(self, now: float, output: Output, ref: RefPose, fused: FusedPose | None,
                      new_pose: bool) -> CommandEnu | LawStep | None:
        """What this tick commands: nothing (None), a command decided without the laws (zero, the
        last one riding through), or a :class:`LawStep` for the laws to take. Changes no law state
        (a restart sets the laws' clock; the laws themselves restart when they take the step)."""
        if output is Output.NONE:
            self._last_law_t = None
            return None
        if output is Output.ZERO:
            self._last_law_t = None
            self._last_cmd = ZERO_COMMAND
            return ZERO_COMMAND
        if fused is None:
            # Between the fusion's staleness limit and the hold failsafe: ride through on the last command.
            self._count("ride_through_ticks")
            return self._last_cmd
        p = fused.pos_enu_m
        pos = (float(p[0]), float(p[1]), float(p[2]))
        reset = self._prev_output is not Output.CONTROL or self._last_law_t is None
        if not reset and not new_pose:
            return self._last_cmd
        if self.shared_loop and self.mode != "lockstep":
            # A real-time fleet: the laws' clock is the flight clock on FLEET_LAW_DT_GRID_S itself, so
            # every vehicle ticking in the same passes steps by bit-for-bit the same dt and the batch
            # takes one step length for all (a dt per vehicle costs it a step matrix per vehicle).
            g = FLEET_LAW_DT_GRID_S
            now_q = round(now / g) * g
            if reset:  # a bumpless restart, one (gridded) period after the laws' clock
                self._last_law_t = now_q - round(self.period_s / g) * g
            assert self._last_law_t is not None
            dt = now_q - self._last_law_t
        else:
            if reset:  # a bumpless restart on this tick's reference and pose, one period after the laws' clock
                self._last_law_t = now - self.period_s
            assert self._last_law_t is not None
            # Lockstep steps are exact already; in real time the step goes on the grid.
            dt = law_step_s(self._last_law_t, now, grid_s=None if self.mode == "lockstep" else LAW_DT_GRID_S)
        if dt <= 0.0:
            return self._last_cmd
        offset = self.disturber.offset(now) if self.disturber.any_active else None
        if self.excitation is not None and self.seq is not None and self.seq.phase is Phase.TRACK:
            push = self.excitation.offset(self._t_traj(now))
            if push:
                offset = {ch: (offset or {}).get(ch, 0.0) + push.get(ch, 0.0) for ch in CHANNELS}
        # Each reference segment (take-off ramp, approach, hold, the trajectory) starts the laws'
        # reference differentiators anew on its own value and derivatives (ChannelLaw.restart_reference).
        segment = self.seq.reference if self.seq is not None else None
        restart_ref = not reset and segment is not self._law_segment
        self._law_segment = segment
        return LawStep(ref, pos, float(fused.yaw_rad), dt, reset, offset, restart_ref)

    def law_done(self, step: LawStep, cmd: CommandEnu) -> CommandEnu:
        """The laws took ``step`` and the limits gave ``cmd``: the laws' clock moves on."""
        assert self._last_law_t is not None and self._last_tick_now is not None
        # In real time the laws' clock moves by the rounded steps: within half a grid step of now.
        self._last_law_t = self._last_tick_now if self.mode == "lockstep" else self._last_law_t + step.dt_s
        self._last_cmd = cmd
        return cmd

    def law_refused(self, exc: Exception) -> CommandEnu:
        """The laws refused their input (controllers.ControllerInputError): zero velocity this tick,
        a bumpless restart on the next; said for the first three."""
        self._law_errors += 1
        self._count("law_errors")
        if self._law_errors <= 3:
            self._say_raw("error", f"control law refused its input: {exc}; sending zero velocity")
        self._last_law_t = None
        self._last_cmd = ZERO_COMMAND
        return ZERO_COMMAND

    # --- disturbances ---------------------------------------------------------------------------------

    def _disturbances(self, now: float) -> None:
        """What arrived since the last tick (plant events, answers, command requests) and what is due."""
        # empty() first: an exception per tick for an empty queue cost more than the rest of this.
        while not self._side_q.empty():  # this thread is the only one taking from it
            item = self._side_q.get_nowait()
            if item[0] == "plant_event":
                self._plant_event(now, item[1])
            else:
                _, dist, ack, error = item
                if error is not None:
                    from gcs.core.disturbances import describe

                    self._event(now, "warning", f"scheduled {describe(dist)}: {error}")
        seq = self.seq
        assert seq is not None
        controlling = seq.output is Output.CONTROL
        if self._cmd_server is not None:
            for reason in self._cmd_server.take_refusals():
                self._event(now, "warning", f"refused a gcs disturb --target command request: {reason}")
            for dist, query in self._cmd_server.take():
                if not controlling:
                    self._cmd_server.nack(query, f"the flight is not controlling the vehicle now (phase "
                                                 f"{seq.phase.value}): there is no command to add it to")
                    continue
                self._apply_command_disturbance(now, dist)
                step = self._tick_info.step if self.mode == "lockstep" and self._tick_info is not None else self._ticks
                self._cmd_server.ack(query, dist, sim_time_s=now, step=step, flight_time_s=now - seq.t0_s)
        while (self._next_scheduled < len(self.schedule) and seq.phase is Phase.TRACK
               and self._t_traj(now) >= self.schedule[self._next_scheduled].t_s):
            due = self.schedule[self._next_scheduled]
            self._next_scheduled += 1
            if due.target == "command":
                self._apply_command_disturbance(now, due.dist)
            elif self._plant_sender is not None:
                self._plant_sender.send(due.dist)
                self._event(now, "disturbance", f"sent to the plant: {due.describe()}")

    def _apply_command_disturbance(self, now: float, dist: simproto.Disturbance) -> None:
        from gcs.core.disturbances import describe

        try:
            self.disturber.apply(dist, now)
        except simproto.DisturbanceError as exc:  # validated before; kept so a bad one never stops the loop
            self._event(now, "warning", f"command-side {describe(dist)} refused: {exc}")
            return
        self._command_disturbed = True
        text = f"{describe(dist)} added to the commands [{dist.source or 'unknown'}]"
        self._marks.append(f"{describe(dist)} [command, {dist.source or 'unknown'}]")
        self._event(now, "disturbance", text)

    def _plant_event(self, now: float, ack: dict[str, Any]) -> None:
        from gcs.core.disturbances import describe

        if not ack.get("ok"):
            self._event(now, "warning", f"the plant refused a disturbance: {ack.get('error', 'no reason given')}")
            return
        try:
            dist = simproto.Disturbance.from_json(json.dumps({k: v for k, v in ack.items()
                                                              if k in simproto.Disturbance.__dataclass_fields__}))
        except simproto.DisturbanceError as exc:
            self._count("plant_events_bad")
            self._event(now, "warning", f"a plant event that is not a disturbance: {exc}")
            return
        raw_t = ack.get("sim_time_s")
        sim_ok = isinstance(raw_t, int | float) and not isinstance(raw_t, bool) and math.isfinite(raw_t)
        sim_t = float(raw_t) if sim_ok and raw_t is not None else math.nan
        where = f" at sim time {sim_t:.3f} s (step {ack.get('step', '?')})" if sim_ok else ""
        self._marks.append(f"{describe(dist)} [plant, {dist.source or 'unknown'}]")
        # In lockstep the flight clock is the sim clock: the event is logged when it took effect.
        when = sim_t if sim_ok and self.mode == "lockstep" else now
        self._event(when, "disturbance", f"{describe(dist)} applied by the plant{where} [{dist.source or 'unknown'}]")

    def _time_boot_ms(self, now: float) -> int:
        if self.mode == "lockstep":
            return simproto.lockstep_answer_ms(now)
        return int(now * 1000.0)

    def _send_setpoint(self, now: float, cmd: CommandEnu) -> None:
        from gcs.io.mavlink_link import NonFiniteValue

        vel_ned, yaw_rate_ned = cmd.to_ned()
        ms = self._time_boot_ms(now)
        try:
            self._link.send_velocity_ned(ms, vel_ned, yaw_rate_ned)
        except NonFiniteValue:
            self._count("setpoint_refused_nonfinite")
            vel_ned, yaw_rate_ned = (0.0, 0.0, 0.0), 0.0
            self._link.send_velocity_ned(ms, vel_ned, yaw_rate_ned)
        self._last_setpoint = (ms, vel_ned, yaw_rate_ned)

    def _resend_last_setpoint(self) -> None:
        if self._last_setpoint is not None:
            ms, vel, rate = self._last_setpoint
            self._link.send_velocity_ned(ms, vel, rate)
            self._count("lockstep_resent")

    def _maybe_odometry(self, now: float, fused: FusedPose | None) -> None:
        mode = self.cfg.mavlink.odometry
        if mode == "none" or fused is None or now < self._next_odometry_s:
            return
        from gcs.io.mavlink_link import NonFiniteValue

        period = 1.0 / self.cfg.mavlink.odometry_rate_hz
        self._next_odometry_s = max(self._next_odometry_s + period, now + 0.5 * period)
        sigma = min(s.sigma_m for s in self.cfg.sources)
        try:
            if mode == "odometry":
                self._link.send_odometry(int(now * 1e6), fused.pos_enu_m, fused.quat_enu_xyzw, pos_sigma_m=sigma)
            else:
                self._link.send_vision_position_estimate(int(now * 1e6), fused.pos_enu_m, fused.quat_enu_xyzw,
                                                         pos_sigma_m=sigma)
        except NonFiniteValue:
            self._count("odometry_refused_nonfinite")

    # --- actions, recording, progress ---------------------------------------------------------------

    def _carry_out(self, now: float, actions: list[Any]) -> None:
        for a in actions:
            if isinstance(a, SendCommand):
                if self._link is not None and self._link.is_open:
                    self._link.send_command_long(a.command, a.params, a.confirmation)
                self._event(now, "command", f"sent: {a.label}" + (f" (retry {a.confirmation})"
                                                                     if a.confirmation else ""))
            elif isinstance(a, Say):
                kind = {"error": "error", "warn": "warning"}.get(a.level, a.kind)
                if a.kind == "outcome" and a.level == "error":
                    kind = "abort"
                self._event(now, kind, a.text)

    def _event(self, now: float, kind: str, text: str) -> None:
        """An event at flight-clock time ``now``: to events.jsonl, the dashboard's event log and the
        console, each stamped with the flight clock (s since it started: ``time_s``, as the samples'
        column), and with the trajectory time ``t`` beside it once tracking has started."""
        seq = self.seq
        clock_s = max(0.0, now - seq.t0_s) if seq is not None else 0.0
        t = self._t_traj(now)
        tracking = seq is not None and seq.track_end_s is not None
        if self._recorder is not None:
            self._recorder.log_event(t, kind, text, time_s=clock_s, t_known=tracking)
        if self.log is not None:
            self.log(kind, f"{clock_s:7.2f} s  " + (f"(t {t:+.2f} s)  " if tracking else "") + text)

    def _say_raw(self, kind: str, text: str) -> None:
        self._event(self._last_tick_now if self._last_tick_now is not None else 0.0, kind, text)

    def _t_traj(self, now: float) -> float:
        seq = self.seq
        if seq is None:
            return 0.0
        return now - seq.planned_track_start_s(now)

    def _record(self, now: float, fused: FusedPose | None, ref: RefPose, cmd: CommandEnu | None,
                latency_ms: float, pose_age_s: float, dt_tick: float) -> None:
        seq = self.seq
        assert seq is not None
        t = self._t_traj(now)
        nan = math.nan
        if fused is not None:
            p = fused.pos_enu_m
            x, y, z, yaw, stamp = float(p[0]), float(p[1]), float(p[2]), float(fused.yaw_rad), fused.stamp_s
        else:
            x = y = z = yaw = stamp = nan
        u = cmd.by_channel() if cmd is not None else dict.fromkeys(CHANNELS, nan)
        row = {
            "t": t, "stamp": stamp, "x": x, "y": y, "z": z, "yaw": yaw,
            "x_ref": ref.pos_enu_m[0], "y_ref": ref.pos_enu_m[1], "z_ref": ref.pos_enu_m[2], "yaw_ref": ref.yaw_rad,
            "u_x": u["x"], "u_y": u["y"], "u_z": u["z"], "u_yaw": u["yaw"], "phase": seq.phase.value,
            "time_s": now - seq.t0_s, "clock_s": now, "latency_ms": latency_ms,
            "pose_age_ms": pose_age_s * 1000.0 if math.isfinite(pose_age_s) else nan,
            "output": seq.output.value, "dt_ms": dt_tick * 1000.0,
            "sources_used": float(len(fused.sources_used)) if fused is not None else 0.0,
        }
        if seq.output is Output.CONTROL and self.core.raw:
            for ch in CHANNELS:
                row[f"u_raw_{ch}"] = self.core.raw[ch]
        if self._command_disturbed:
            # Columns appear with the first command-side disturbance (earlier rows read NaN).
            off = self.disturber.offset(now) if seq.output is Output.CONTROL else dict.fromkeys(CHANNELS, 0.0)
            for ch in CHANNELS:
                row[f"u_dist_{ch}"] = off[ch]
        if self._marks:
            row["disturbance"] = "; ".join(self._marks)
            self._marks.clear()
        self._recorder.log_tick(row)
        self._check_recording()
        started = time.perf_counter()
        self._rerun.log_tick(t, fused, ref, u, loop=(latency_ms, self._overruns))
        if now >= self._next_health_s:
            self._next_health_s = now + HEALTH_PERIOD_S
            self._rerun.log_health(t, self.fusion.health(now))
        self._rerun_s += time.perf_counter() - started

    def _maybe_progress(self, now: float, fused: FusedPose | None, ref: RefPose) -> None:
        if self.progress is None:
            return
        mono = time.monotonic()
        if mono - self._last_progress_mono < _PROGRESS_PERIOD_S:
            return
        self._last_progress_mono = mono
        seq = self.seq
        assert seq is not None
        parts = [f"{seq.phase.value:<13}"]
        if seq.phase is Phase.TRACK and seq.track_end_s is not None:
            parts.append(f"{max(0.0, seq.track_end_s - now):5.1f} s left")
        else:
            parts.append(f"t {self._t_traj(now):+7.1f} s")
        if fused is not None and all(math.isfinite(v) for v in ref.pos_enu_m):
            p = fused.pos_enu_m
            exy = math.hypot(ref.pos_enu_m[0] - p[0], ref.pos_enu_m[1] - p[1])
            ez = ref.pos_enu_m[2] - p[2]
            eyaw = frames.wrap_pi(ref.yaw_rad - fused.yaw_rad)
            parts.append(f"err xy {exy * 100:5.1f} cm  z {ez * 100:+5.1f} cm  yaw {math.degrees(eyaw):+5.1f} deg")
        else:
            parts.append("no pose")
        if self.mode == "lockstep" and self._first_sim_t is not None:
            wall = mono - self._mono0
            if wall > 0:
                parts.append(f"x{(now - self._first_sim_t) / wall:.1f} real time")
        self.progress("  ".join(parts))

    def _count(self, name: str) -> None:
        self.counters[name] = self.counters.get(name, 0) + 1


def recording_problems(metrics: Mapping[str, Any]) -> list[str]:
    """Lines for the flight summary when the recording is incomplete (write errors: full disk,
    unwritable folder); empty when it is whole. Printed even with ``--quiet``."""
    errors = list(metrics.get("recorder_errors") or [])
    if not errors:
        return []
    lines = [f"recording incomplete: {len(errors)}{'+' if len(errors) >= 20 else ''} write error(s); "
             f"the flight itself was not affected. First: {errors[0]}"]
    if len(errors) > 1:
        lines.append(f"last recording error: {errors[-1]}")
    return lines


def summary_rows(metrics: Mapping[str, Any]) -> list[tuple[str, str, str, str]]:
    """(channel, MAE, IAE, ITAE) strings for the summary table, in the paper's units (m / rad)."""
    rows = []
    m = metrics.get("metrics", {}) or {}
    for ch in ("x", "y", "z", "yaw", "xy"):
        vals = m.get(ch) or {}

        def fmt(v: Any) -> str:
            return "-" if v is None or not isinstance(v, int | float) or not math.isfinite(v) else f"{v:.4f}"

        rows.append((ch, fmt(vals.get("mae")), fmt(vals.get("iae")), fmt(vals.get("itae"))))
    return rows
