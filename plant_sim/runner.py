"""The plant's main loop: physics + autopilot + MAVLink + mocap + disturbances, in real time or lockstep.

``Plant(cfg)`` builds everything; ``open()`` opens the Zenoh session and the MAVLink
link (nothing touches the network before), ``run(stop)`` loops until ``stop`` is set or
``duration_s`` of sim time has passed, ``close()`` flushes the truth log and closes
the sessions. It is also a context manager.

Clock modes (docs/PROTOCOL.md "Lockstep"):

* real time: step ``k`` is due at ``wall0 + k / rate_hz`` on ``time.monotonic``; a step
  that starts after its deadline counts an overrun (far behind, the schedule is reset
  instead of bursting to catch up). MAVLink messages are handled while waiting.
* lockstep: the plant is the clock master. At step ``k`` it sends the telemetry due,
  publishes the mocap samples delivered in ``(t_{k-1}, t_k]`` and then the clock tick
  ``(k, t_k, mavlink_tx_count)`` on the same Zenoh session, then handles MAVLink in
  arrival order until the setpoint with ``time_boot_ms == round(t_k * 1000)`` arrives,
  applies it and integrates to ``t_{k+1}``. Before the first answer it re-publishes tick
  0 and its poses every 100 ms of wall time and sends HEARTBEAT every wall second.
  After ``lockstep_timeout_s`` of wall time without the answer it says so on stderr,
  counts it and free-runs at real time (still publishing ticks) until a setpoint answers
  one of the recent ticks, then returns to lockstep.

Every step also writes one truth-log row (docs/PROTOCOL.md "Ground truth").
"""

from __future__ import annotations

import contextlib
import math
import select
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from gcs.wire import simproto
from gcs.wire.frames import quat_to_euler
from gcs.wire.zenoh_conf import as_options, open_session
from plant_sim.airframes import get_airframe
from plant_sim.autopilot import Autopilot, make_autopilot
from plant_sim.config import PlantConfig, load_signing_key
from plant_sim.disturb_server import DisturbServer
from plant_sim.mavlink_endpoint import IncomingSetpoint, MavlinkEndpoint
from plant_sim.mocap import MocapEmulator
from plant_sim.vehicle import SimVehicle

TRUTH_HEADER = "t,x,y,z,roll,pitch,yaw,vx,vy,vz,armed,mode,landed"
_REPUBLISH_S = 0.1
_JOIN_HEARTBEAT_S = 1.0
_MAX_POLL_WAIT_S = 0.1
_RESYNC_AFTER_STEPS = 10  # real time: this far behind, restart the schedule instead of bursting
_RESUME_WINDOW = 256  # free-run: an answer to any of the last this many ticks resumes lockstep


class TruthLog:
    """CSV of the true state once per I/O step, flushed every sim second and on close."""

    def __init__(self, path: Path, rate_hz: float) -> None:
        self.path = path
        self._flush_every = max(1, round(rate_hz))
        self._fh: TextIO | None = None
        self._rows = 0

    def open(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.path.open("w", encoding="utf-8", newline="\n")
        self._fh.write(TRUTH_HEADER + "\n")

    def row(self, t_s: float, veh: SimVehicle, ap: Autopilot) -> None:
        assert self._fh is not None
        s = veh.state
        roll, pitch, yaw = quat_to_euler(s.quat_enu_xyzw)
        p, v = s.pos_enu_m, s.vel_enu_mps
        vals = (t_s, p[0], p[1], p[2], roll, pitch, yaw, v[0], v[1], v[2])
        self._fh.write(
            ",".join(f"{float(x):.9g}" for x in vals) + f",{int(ap.armed)},{ap.mode},{int(veh.landed)}\n"
        )
        self._rows += 1
        if self._rows % self._flush_every == 0:
            self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.flush()
            self._fh.close()
            self._fh = None


@dataclass
class RunStats:
    """What a run did; ``sim_per_wall`` is sim seconds per wall second."""

    steps: int = 0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    overruns: int = 0
    lockstep_timeouts: int = 0
    lockstep_resumes: int = 0
    lockstep_other_step_setpoints: int = 0
    lockstep_republished_ticks: int = 0
    counters: dict[str, int] = field(default_factory=dict)

    @property
    def sim_per_wall(self) -> float:
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else math.inf


class Plant:
    """The SITL plant. See the module docstring for the loop and the clock modes."""

    def __init__(self, cfg: PlantConfig, *, log: Callable[[str], None] | None = None) -> None:
        self.cfg = cfg
        self._log = log if log is not None else (lambda line: print(line, file=sys.stderr, flush=True))
        self.dt_s = 1.0 / cfg.rate_hz
        self.vehicle = SimVehicle(get_airframe(cfg.airframe), physics_rate_hz=cfg.physics_rate_hz, seed=cfg.seed)
        self.vehicle.reset(cfg.initial_pos_enu_m, cfg.initial_yaw_rad, hovering=cfg.initial_pos_enu_m[2] > 0.0)
        self.autopilot = make_autopilot(cfg.autopilot, self.vehicle, cfg.px4, cfg.ardupilot)
        key = load_signing_key(cfg.signing_key) if cfg.signing_key is not None else None
        self.endpoint = MavlinkEndpoint(cfg.mavlink, self.autopilot, signing_key=key, system_id=cfg.system_id)
        self.mocap = MocapEmulator(list(cfg.sources), cfg.vehicle, cfg.seed, self.dt_s)
        self.truth = TruthLog(cfg.truth_log, cfg.rate_hz) if cfg.truth_log is not None else None
        self.stats = RunStats()
        self.step_index = 0
        self.sim_time_s = 0.0
        self.freerunning = False
        self._session: Any = None
        self._own_session = True
        self._pubs: dict[str, Any] = {}
        self._clock_pub: Any = None
        self.disturb: DisturbServer | None = None
        self._answered_once = False
        self._step0_payloads: list[tuple[str, bytes]] = []
        self._recent_tick_ms: deque[int] = deque(maxlen=_RESUME_WINDOW)

    # --- lifecycle ------------------------------------------------------------------

    def open(self, session: Any = None) -> None:
        """Open the Zenoh session, declare publishers and the disturbance queryable, open MAVLink.

        ``session``: a Zenoh session the caller owns (a fleet shares one among its vehicles); the
        plant then declares its publishers on it and leaves it open on :meth:`close`. ``None``:
        the plant opens its own from ``zenoh_listen``/``zenoh_connect``/``zenoh_extra``.
        """
        cfg = self.cfg
        try:
            if session is not None:
                self._session, self._own_session = session, False
            else:
                self._session = open_session(as_options(connect=cfg.zenoh_connect, listen=cfg.zenoh_listen,
                                                        extra=cfg.zenoh_extra))
                self._own_session = True
            import zenoh

            # Same reliability, priority and (no) batching for every publisher, so that poses put
            # before a tick arrive before it; BLOCK so a lockstep tick is never dropped.
            opts: dict[str, Any] = {"congestion_control": zenoh.CongestionControl.BLOCK, "express": True}
            for src in self.mocap.sources:
                self._pubs[src.key] = self._session.declare_publisher(src.key, **opts)
            if cfg.lockstep:
                self._clock_pub = self._session.declare_publisher(simproto.clock_key(cfg.vehicle), **opts)
            self.disturb = DisturbServer(self._session, cfg.vehicle)
            self.disturb.open()
            self.endpoint.open()
            if self.truth is not None:
                self.truth.open()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Flush the truth log and close everything (idempotent)."""
        if self.truth is not None:
            self.truth.close()
        with contextlib.suppress(Exception):
            self.endpoint.close()
        if self.disturb is not None:
            with contextlib.suppress(Exception):
                self.disturb.close()
            self.disturb = None
        for pub in list(self._pubs.values()) + ([self._clock_pub] if self._clock_pub is not None else []):
            with contextlib.suppress(Exception):
                pub.undeclare()
        self._pubs.clear()
        self._clock_pub = None
        if self._session is not None:
            if self._own_session:
                with contextlib.suppress(Exception):
                    self._session.close()
            self._session = None

    def __enter__(self) -> Plant:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def describe(self) -> list[str]:
        """Human lines: where the plant listens and what it publishes."""
        cfg = self.cfg
        lines = [
            f"plant: {cfg.autopilot} autopilot, airframe {cfg.airframe}, vehicle {cfg.vehicle}, seed {cfg.seed}, "
            f"{cfg.rate_hz:g} Hz I/O, {cfg.physics_rate_hz:g} Hz physics, "
            + ("lockstep" if cfg.lockstep else "real time"),
            f"zenoh: listen {', '.join(cfg.zenoh_listen) or '-'}; connect {', '.join(cfg.zenoh_connect) or '-'}",
            f"mavlink: {cfg.mavlink} (system {cfg.system_id}, component 1"
            + (", signed)" if cfg.signing_key is not None else ")"),
        ]
        for src in self.mocap.sources:
            c = src.cfg
            lines.append(
                f"mocap: {src.key} PoseStamped {c.frame} {c.rate_hz:g} Hz, noise {c.noise_pos_m:g} m / "
                f"{c.noise_att_rad:g} rad, latency {c.latency_s * 1000:g} ms, clock offset {c.clock_offset_s:g} s"
            )
        if cfg.lockstep:
            lines.append(f"clock: {simproto.clock_key(cfg.vehicle)} (lockstep, timeout {cfg.lockstep_timeout_s:g} s)")
        lines.append(
            f"disturbances: queryable {simproto.disturb_key(cfg.vehicle)}, events {simproto.events_key(cfg.vehicle)}"
        )
        if self.truth is not None:
            lines.append(f"truth log: {self.truth.path}")
        return lines

    # --- the loop ------------------------------------------------------------------------

    def run(self, stop: threading.Event | None = None) -> RunStats:
        """Run until ``stop`` is set or ``duration_s`` sim seconds have passed; returns the stats."""
        stop = stop if stop is not None else threading.Event()
        cfg = self.cfg
        wall_start = time.monotonic()
        wall0 = wall_start
        last_k = round(cfg.duration_s * cfg.rate_hz) if cfg.duration_s is not None else None
        k = self.step_index
        try:
            while not stop.is_set():
                t = k / cfg.rate_hz
                self.step_index, self.sim_time_s = k, t
                payloads = self._outputs(k, t)
                if last_k is not None and k >= last_k:
                    self._truth_row(t)
                    break
                lockstep = cfg.lockstep and not self.freerunning
                if cfg.lockstep:
                    self._publish_tick(k, t)
                # After the tick: in lockstep the ground station computes its answer meanwhile.
                self._truth_row(t)
                if lockstep:
                    if k == 0 and not self._answered_once:
                        self._step0_payloads = payloads
                    if not self._lockstep_wait(k, t, stop):
                        if stop.is_set():
                            break
                        wall0 = time.monotonic() - k * self.dt_s  # free-run from here
                else:
                    self._service(t, None)
                if self.disturb is not None:
                    self.disturb.apply_pending(self.vehicle, t, k)
                self.autopilot.update(t)
                self.vehicle.step(self.dt_s)
                k += 1
                self.stats.steps += 1
                if not cfg.lockstep or self.freerunning:
                    wall0 = self._pace(wall0, k, stop)
        finally:
            self.stats.sim_time_s = self.sim_time_s
            self.stats.wall_time_s = time.monotonic() - wall_start
            self.stats.counters = self.counters()
            if self.truth is not None:
                self.truth.close()
        return self.stats

    def counters(self) -> dict[str, int]:
        """Every counter of the plant, flattened (endpoint, autopilot, disturbances, mocap, loop)."""
        out: dict[str, int] = {}
        out.update({f"mavlink.{k}": v for k, v in self.endpoint.counters.items()})
        out["mavlink.tx"] = self.endpoint.tx_count
        out.update({f"autopilot.{k}": v for k, v in self.autopilot.counters.items()})
        if self.disturb is not None:
            out.update({f"disturb.{k}": v for k, v in self.disturb.counters.items()})
        for key, st in self.mocap.stats().items():
            out[f"mocap.{key}.published"] = st.published
            out[f"mocap.{key}.dropped_dropout"] = st.dropped_dropout
            out[f"mocap.{key}.dropped_occlusion"] = st.dropped_occlusion
        s = self.stats
        out.update(
            {
                "loop.steps": s.steps,
                "loop.overruns": s.overruns,
                "lockstep.timeouts": s.lockstep_timeouts,
                "lockstep.resumes": s.lockstep_resumes,
                "lockstep.other_step_setpoints": s.lockstep_other_step_setpoints,
                "lockstep.republished_ticks": s.lockstep_republished_ticks,
            }
        )
        return out

    # --- pieces of a step -----------------------------------------------------------------

    def _outputs(self, k: int, t: float) -> list[tuple[str, bytes]]:
        """What the plant sends for the state at ``t_k`` before its tick: telemetry and mocap."""
        st = self.vehicle.state
        self.endpoint.send_telemetry(st, t, st.omega_body_radps)
        self.mocap.record(t, st.pos_enu_m, st.quat_enu_xyzw)
        payloads = self.mocap.deliveries(t)
        for key, payload in payloads:
            self._pubs[key].put(payload)
        return payloads

    def _truth_row(self, t: float) -> None:
        """The truth-log row of the state at ``t`` (nothing changes it between the outputs and here)."""
        if self.truth is not None:
            self.truth.row(t, self.vehicle, self.autopilot)

    def _publish_tick(self, k: int, t: float) -> None:
        self._clock_pub.put(simproto.encode_clock(simproto.ClockTick(k, t, self.endpoint.tx_count)))
        self._recent_tick_ms.append(simproto.lockstep_answer_ms(t))

    def _wait_readable(self, timeout_s: float) -> None:
        if timeout_s <= 0.0:
            return
        with contextlib.suppress(OSError, ValueError):
            select.select([self.endpoint.fileno()], [], [], min(timeout_s, _MAX_POLL_WAIT_S))

    def _lockstep_wait(self, k: int, t: float, stop: threading.Event) -> bool:
        """Handle MAVLink until the answer to tick ``k``; False on timeout (now free-running) or stop."""
        want = simproto.lockstep_answer_ms(t)
        now = time.monotonic()
        deadline = now + self.cfg.lockstep_timeout_s
        next_republish = now + _REPUBLISH_S
        next_heartbeat = now + _JOIN_HEARTBEAT_S
        while not stop.is_set():
            r = self.endpoint.poll(t)
            if isinstance(r, IncomingSetpoint):
                if r.time_boot_ms == want:
                    if r.setpoint is not None:
                        self.autopilot.setpoint(r.setpoint, t)
                    self._answered_once = True
                    return True
                self.stats.lockstep_other_step_setpoints += 1
                continue
            if r is not None:
                continue
            now = time.monotonic()
            if not self._answered_once:
                # Nobody has joined yet: keep offering tick 0 so a late ground station can.
                if now >= next_heartbeat:
                    self.endpoint.send_heartbeat()
                    next_heartbeat = now + _JOIN_HEARTBEAT_S
                if now >= next_republish:
                    for key, payload in self._step0_payloads:
                        self._pubs[key].put(payload)
                    self._publish_tick(k, t)
                    self.stats.lockstep_republished_ticks += 1
                    next_republish = now + _REPUBLISH_S
                self._wait_readable(min(next_heartbeat, next_republish) - now)
                continue
            if now >= deadline:
                self.stats.lockstep_timeouts += 1
                self.freerunning = True
                self._log(
                    f"plant: lockstep: no setpoint answered step {k} (t = {t:.3f} s) within "
                    f"{self.cfg.lockstep_timeout_s:g} s wall; free-running at real time until answers resume"
                )
                return False
            self._wait_readable(deadline - now)
        return False

    def _handle_realtime_setpoint(self, r: IncomingSetpoint, t: float) -> None:
        if r.setpoint is not None:
            self.autopilot.setpoint(r.setpoint, t)
        if self.freerunning and r.time_boot_ms in self._recent_tick_ms:
            self.freerunning = False
            self.stats.lockstep_resumes += 1
            self._log(f"plant: lockstep: answers resumed at t = {t:.3f} s; back in lockstep")

    def _service(self, t: float, until_wall: float | None) -> None:
        """Handle MAVLink at sim time ``t``: what is waiting now, or until ``until_wall`` (monotonic)."""
        while True:
            r = self.endpoint.poll(t)
            if isinstance(r, IncomingSetpoint):
                self._handle_realtime_setpoint(r, t)
                if self.cfg.lockstep and not self.freerunning:
                    return
                continue
            if r is not None:
                continue
            if until_wall is None:
                return
            remaining = until_wall - time.monotonic()
            if remaining <= 0.0:
                return
            self._wait_readable(remaining)

    def _pace(self, wall0: float, k: int, stop: threading.Event) -> float:
        """Real time: wait for step ``k``'s wall deadline, handling MAVLink meanwhile; returns wall0."""
        due = wall0 + k * self.dt_s
        now = time.monotonic()
        if now > due:
            self.stats.overruns += 1
            if now - due > _RESYNC_AFTER_STEPS * self.dt_s:
                wall0 = now - k * self.dt_s  # far behind: restart the schedule rather than burst
                self.mocap.add_clock_slip(now - due)  # the mocap clock runs on wall time
            self._service(k * self.dt_s, None)
            return wall0
        self._service(k * self.dt_s, due)
        return wall0
