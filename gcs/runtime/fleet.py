"""Many vehicles from one ground station, and who owns which vehicle when several stations share Zenoh.

:class:`FleetFlight` flies a fleet (``gcs.core.config.load_fleet`` / ``build_fleet``: one
:class:`gcs.core.config.FlightConfig` per vehicle) as one :class:`gcs.runtime.flight.Flight` per vehicle, each
with its own MAVLink link, all driven by one thread (:class:`gcs.runtime.fleet_loop.FleetLoop`: every
vehicle's laws stepped in one batch) on one shared Zenoh session, their recorders and Rerun logs
flushed by two shared writer threads (:mod:`gcs.record.writer_pool`). The vehicles are independent: one that fails (link lost, mocap lost, refused) fails safe on its own exactly as a
single flight does, and the others go on. :meth:`FleetFlight.interrupt` (signal-safe) passes the
operator's Ctrl-C to every flight: the first lands them all, a second leaves them all holding and
ends. With ``sim`` one ``plant_sim`` process simulates every vehicle
(:func:`gcs.io.sim_child.plant_config_for_fleet`); it starts once every vehicle's MAVLink link is
open, so that no vehicle misses the plant's first messages. The fleet claims every vehicle's
ownership token with one query (:func:`gcs.io.ownership.claim_vehicles`).

Recording (docs/FLEET.md): ``<record_dir>/fleet.json`` (written ``in progress`` when the vehicles'
flights start, then with the status, the vehicles, each one's outcome and headline metrics) and one
ordinary single-vehicle recording per vehicle in ``<record_dir>/<vehicle>/``, so
``gcs report`` / ``gcs replay`` work on each unchanged. The dashboard: every vehicle's Rerun log
writes under ``/vehicles/<name>/...`` with one shared recording id (the fleet folder's name), so a
viewer merges them into one recording laid out by ``gcs.record.dashboard.fleet_blueprint``.

Ownership (docs/PROTOCOL.md, Ownership): before it records or sends anything the fleet holds every
vehicle's ownership token (:func:`gcs.io.ownership.claim_vehicles`); a vehicle another station
owns is refused on its own.
"""

from __future__ import annotations

import json
import math
import os
import re
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gcs.core.config import FlightConfig
from gcs.io.ownership import OwnerClaim, VehicleOwned, claim_vehicles
from gcs.record.recordings import FLEET_FORMAT, final_status, format_fields, in_progress_fields
from gcs.wire.errors import FlightAborted, UserFacingError

FLEET_FILE = "fleet.json"
_PROGRESS_PERIOD_S = 0.2


# --- flying a fleet ------------------------------------------------------------------------------


@dataclass
class VehicleResult:
    """How one vehicle of a fleet ended. ``outcome``: a :class:`gcs.core.sequencer.Outcome` value, or
    ``"aborted"`` when its flight could not start (``message`` says why)."""

    name: str
    record_dir: Path
    outcome: str
    message: str
    metrics: dict[str, Any] = field(default_factory=dict)

    @property
    def completed(self) -> bool:
        return self.outcome == "completed"

    @property
    def interrupted(self) -> bool:
        return self.outcome in ("interrupted", "held")

    def headline(self) -> dict[str, Any]:
        """fleet.json's entry: outcome, message, folder and the MAE per channel (m, rad) and loop figures."""
        m = self.metrics.get("metrics") or {}
        loop = self.metrics.get("loop") or {}
        mae = {ch: (m.get(ch) or {}).get("mae") for ch in ("x", "y", "z", "yaw", "xy")}
        return {"outcome": self.outcome, "message": self.message, "record_dir": self.record_dir.name,
                "mae": mae, "ticks": loop.get("ticks"), "duration_s": self.metrics.get("duration_s")}


@dataclass
class FleetResult:
    """Every vehicle's result, in fleet order."""

    record_dir: Path
    vehicles: list[VehicleResult]

    @property
    def completed(self) -> bool:
        return all(v.completed for v in self.vehicles)

    def raise_if_not_completed(self) -> None:
        """:class:`FlightInterrupted` (exit 130) if Ctrl-C ended any vehicle, else
        :class:`FlightAborted` naming every vehicle that did not complete."""
        from gcs.runtime.flight import FlightInterrupted

        failed = [v for v in self.vehicles if not v.completed]
        if not failed:
            return
        text = (f"{len(failed)} of {len(self.vehicles)} vehicles did not complete: "
                + "; ".join(f"{v.name} {v.outcome} ({v.message})" for v in failed))
        if any(v.interrupted for v in failed):
            raise FlightInterrupted(text)
        raise FlightAborted(text)


class FleetFlight:
    """A fleet flight. Build it (pure: no sockets; the plans are checked), then :meth:`run` it once.

    ``flights``: one config per vehicle (names unique). ``record_dir``: the fleet's folder.
    ``sim``/``lockstep``/``sim_overrides``: start one SITL plant for all vehicles
    (``sim_overrides``: the CLI's ``autopilot``, ``airframe``, ``seed``). ``log(vehicle, kind, line)``
    and ``progress(line)`` (one compact line for all vehicles, about 5 Hz) as for a single flight.
    """

    def __init__(self, flights: Sequence[FlightConfig], *, record_dir: Path, sim: bool = False,
                 lockstep: bool = False, sim_overrides: Mapping[str, Any] | None = None,
                 log: Callable[[str, str, str], None] | None = None, progress: Callable[[str], None] | None = None,
                 meta: Mapping[str, Any] | None = None, allow_command_disturb: bool = False,
                 claim_owner: bool = True) -> None:
        from gcs.core.sequencer import Flavour
        from gcs.runtime.flight import Flight

        if not flights:
            raise FlightAborted("a fleet needs at least one vehicle")
        self.configs = list(flights)
        self.names = [c.vehicle for c in self.configs]
        if len(set(self.names)) != len(self.names):
            raise FlightAborted(f"vehicle names must be unique in a fleet: {', '.join(self.names)}")
        self.record_dir = Path(record_dir)
        self.sim = sim
        self.lockstep = lockstep
        self.log = log
        self.progress = progress
        self._lines: dict[str, str] = {}
        self._progress_lock = threading.Lock()
        self._last_progress = -math.inf
        self.plant_config: dict[str, Any] | None = None
        flavours: list[Flavour | None] = [None] * len(self.configs)
        sim_meta: list[dict[str, Any]] = [{} for _ in self.configs]
        if sim:
            from gcs.io.sim_child import TRUTH_FILE, plant_config_for_fleet

            ov = {k: v for k, v in (sim_overrides or {}).items() if v is not None}
            self.plant_config = plant_config_for_fleet(
                self.configs, lockstep=lockstep, truth_logs=[self.vehicle_dir(n) / TRUTH_FILE for n in self.names],
                overrides=ov)
            entries = self.plant_config.get("vehicle")
            for i in range(len(self.configs)):
                entry = entries[i] if isinstance(entries, list) and i < len(entries) else {}
                flavours[i] = Flavour(entry.get("autopilot", self.plant_config.get("autopilot", "px4")))
                # As a single --sim flight records it: which plant this vehicle flew against.
                sim_meta[i] = {"sim": {k: entry.get(k, self.plant_config.get(k))
                                       for k in ("autopilot", "airframe", "seed", "lockstep")}}
        self.blueprint, prefixes = self._dashboard()
        self.recording_id = self.record_dir.name
        self.flights: list[Flight] = []
        viewer_url = self.configs[0].viewer_url or "rerun+http://127.0.0.1:9876/proxy"
        for i, cfg in enumerate(self.configs):
            if i > 0 and cfg.viewer in ("spawn", "serve"):
                # One viewer for the fleet: the first vehicle's log spawns or serves it, the others join.
                cfg = cfg.model_copy(update={"viewer": "connect", "viewer_url": viewer_url})
            name = cfg.vehicle
            # Its recorded config.toml says where its own recording is, as a single flight's does.
            cfg = cfg.model_copy(update={"record": cfg.record.model_copy(update={"dir": self.vehicle_dir(name)})})
            try:
                flight = Flight(cfg, record_dir=self.vehicle_dir(name), expected_flavour=flavours[i],
                                log=self._vehicle_log(name), progress=self._vehicle_progress(name),
                                meta={**dict(meta or {}), **sim_meta[i],
                                      "fleet": {"vehicles": self.names, "index": i}},
                                allow_command_disturb=allow_command_disturb, command_disturb_endpoint=None,
                                entity_prefix=prefixes[i], recording_id=self.recording_id if prefixes[i] else None,
                                # The fleet claims its vehicles in one query (claim_vehicles).
                                blueprint=self.blueprint, claim_owner=False)
            except FlightAborted as exc:
                raise FlightAborted(f"vehicle {name!r}: {exc}") from None
            self.flights.append(flight)
        self.claim_owner = claim_owner
        #: The shared loop's figures once run (also in fleet.json ``loop``).
        self.loop_stats: dict[str, Any] = {}
        self._ran = False

    def _dashboard(self) -> tuple[Any, list[str]]:
        """The fleet blueprint and per-vehicle entity prefixes (none for a fleet of one: the
        single-vehicle layout)."""
        from gcs.record.dashboard import fleet_blueprint

        if len(self.names) == 1:
            return None, [""]
        return fleet_blueprint(self.names), [f"vehicles/{n}" for n in self.names]

    def vehicle_dir(self, name: str) -> Path:
        return self.record_dir / name

    @property
    def duration_s(self) -> float:
        return max(f.duration_s for f in self.flights)

    @property
    def loop_started(self) -> bool:
        return any(f.loop_started for f in self.flights)

    def interrupt(self) -> None:
        """Ctrl-C (signal-safe: only counts): the first lands every vehicle, the second holds and exits."""
        for f in self.flights:
            f.interrupt()

    # --- callbacks from the vehicles' threads ------------------------------------------------------

    def _vehicle_log(self, name: str) -> Callable[[str, str], None] | None:
        if self.log is None:
            return None
        outer = self.log

        def log(kind: str, line: str) -> None:
            outer(name, kind, line)

        return log

    def _vehicle_progress(self, name: str) -> Callable[[str], None] | None:
        if self.progress is None:
            return None

        def progress(line: str) -> None:
            with self._progress_lock:
                self._lines[name] = compact_progress(line)
                mono = time.monotonic()
                if mono - self._last_progress < _PROGRESS_PERIOD_S:
                    return
                self._last_progress = mono
                text = " | ".join(f"{n} {self._lines.get(n, 'starting')}" for n in self.names)
            if self.progress is not None:
                self.progress(text)

        return progress

    # --- running ------------------------------------------------------------------------------------

    def run(self) -> FleetResult:
        """Fly every vehicle from this thread (:class:`gcs.runtime.fleet_loop.FleetLoop`); returns when all
        have ended. Writes fleet.json. Raises :class:`FlightAborted` only when the plant or the
        fleet's Zenoh session could not be started (then no vehicle was commanded)."""
        from gcs.io.disturb_zenoh import open_command_session
        from gcs.runtime.fleet_loop import FleetLoop
        from gcs.wire.zenoh_conf import open_session

        if self._ran:
            raise RuntimeError("a FleetFlight runs once")
        self._ran = True
        for name in self.names:
            self.vehicle_dir(name).mkdir(parents=True, exist_ok=True)
        n = len(self.flights)
        results: list[VehicleResult | None] = [None] * n
        loop = FleetLoop(self.flights)
        from gcs.record.writer_pool import WriterPool

        # One writer thread for every vehicle's recorder (gcs.record.writer_pool), and the Rerun logs
        # flush less often the bigger the fleet: a thread each and 10 flushes a second each
        # cost more than the control of 50 vehicles.
        pool = WriterPool("fleet-recorders").start() if n > 1 else None
        rerun_pool = WriterPool("fleet-rerun", duty=0.5).start() if n > 1 else None
        for f in self.flights:
            f.writer_pool = pool
            f.rerun_pool = rerun_pool
            if n > 1:
                f.rerun_batch_s = rerun_batch_s(n)
        child: Any = None
        session = command_session = None
        claims: dict[str, OwnerClaim | VehicleOwned] = {}
        live: list[int] = []
        try:
            # Every link first, then the plant: no vehicle misses the plant's first messages.
            for i, f in enumerate(self.flights):
                try:
                    f.open_link()
                    live.append(i)
                except UserFacingError as exc:  # its port is taken, a bad key: this vehicle only
                    self._aborted(results, i, str(exc))
            if self.plant_config is not None:
                from gcs.io.sim_child import SimChild

                if not live:
                    raise FlightAborted("no vehicle's flight got as far as starting the plant")
                child = SimChild(self.plant_config)
                child.start()
                for f in self.flights:
                    f.plant_alive = lambda: bool(child.alive)
                    f.plant_stderr = child.stderr_tail
            # One Zenoh session (and one for the command-disturbance queryables) for the whole fleet.
            options = self.configs[0].zenoh.options()
            session = open_session(options)
            command_session, _problem = open_command_session(options, None)
            if self.claim_owner:
                claims = claim_vehicles(session, [self.names[i] for i in live])
            # The vehicles' recordings open next: from now on the folder is a fleet recording.
            write_fleet_start(self.record_dir, self.names)
            # One clock origin for every vehicle, before any subscriber exists (FleetLoop.run).
            mono0 = time.monotonic()
            for i in live:
                self.flights[i]._mono0 = mono0
            for i in list(live):
                f = self.flights[i]
                claim = claims.get(self.names[i])
                try:
                    if isinstance(claim, VehicleOwned):
                        raise claim
                    f.open_rest(session=session, command_session=command_session)
                except UserFacingError as exc:  # owned by another station, an unwritable folder
                    live.remove(i)
                    self._aborted(results, i, str(exc))
                    f.close()
            loop.run(live, mono0=mono0)
        finally:
            for f in self.flights:
                try:
                    f.close()
                except Exception as exc:  # one vehicle's files must not keep the others open
                    if self.log is not None:
                        self.log(f.cfg.vehicle, "error", f"closing failed: {type(exc).__name__}: {exc}")
            for claim in claims.values():
                if isinstance(claim, OwnerClaim):
                    claim.close()
            for sess in (command_session, session):
                if sess is not None:
                    try:
                        sess.close()
                    except Exception:  # closing a session that lost its peer; nothing to release
                        pass
            for p in (pool, rerun_pool):
                if p is not None:
                    p.close()
            if child is not None:
                # After every flight: the plant's truth logs are complete once it has stopped.
                child.stop()
        for i in live:
            name = self.names[i]
            if i in loop.failures:
                self._aborted(results, i, loop.failures[i], kind="error")
                continue
            res = self.flights[i].result()
            results[i] = VehicleResult(name, self.vehicle_dir(name), res.outcome.value, res.message, res.metrics)
        out = FleetResult(self.record_dir, [r if r is not None else
                                            VehicleResult(self.names[i], self.vehicle_dir(self.names[i]), "aborted",
                                                          "the flight did not start")
                                            for i, r in enumerate(results)])
        self.loop_stats = loop.stats()
        write_fleet_json(out, loop=self.loop_stats)
        return out

    def _aborted(self, results: list[VehicleResult | None], i: int, message: str, *, kind: str = "abort") -> None:
        name = self.names[i]
        results[i] = VehicleResult(name, self.vehicle_dir(name), "aborted", message)
        if self.log is not None:
            self.log(name, kind, message)


def rerun_batch_s(n_vehicles: int) -> float:
    """How often each vehicle's Rerun log is flushed in a fleet of ``n_vehicles``, s: 0.1 s (the
    single-flight default) up to 5 vehicles, then longer, up to 1 s from 50 vehicles on. A flush
    costs Rerun per chunk (about 26 per vehicle), not per tick, so a vehicle's dashboard costs about
    a fifth as much at 1 s as at 0.1 s (``gcs bench logging`` measures both), and 50 vehicles at 1 s
    take about a quarter of a core; the live plots then move once a second."""
    return min(1.0, 0.1 * max(1, math.ceil(n_vehicles / 5)))


def compact_progress(line: str) -> str:
    """A single flight's progress line (gcs.runtime.flight) in a few words for the fleet's one line:
    ``"track 3.2 s left xy 1.0 cm"``, ``"approach t -1.5 s"``."""
    words = line.split()
    if not words:
        return "starting"
    out = [words[0]]
    left = re.search(r"([\d.]+) s left", line)
    clock = re.search(r"\bt\s+([+-]?[\d.]+) s", line)
    if left:
        out.append(f"{left.group(1)} s left")
    elif clock:
        out.append(f"t {clock.group(1)} s")
    err = re.search(r"err xy\s+([\d.]+) cm", line)
    if err:
        out.append(f"xy {err.group(1)} cm")
    return " ".join(out)


def write_fleet_start(record_dir: Path, names: Sequence[str]) -> Path:
    """``<record_dir>/fleet.json`` as the fleet's flights start: its format, ``"status": "in progress"``
    (:mod:`gcs.record.recordings`) and the vehicles in order; :func:`write_fleet_json` replaces it at the end."""
    data = {**format_fields(FLEET_FORMAT), **in_progress_fields(), "vehicles": list(names), "results": {}}
    return _write_atomic(Path(record_dir) / FLEET_FILE, data)


def write_fleet_json(result: FleetResult, *, loop: Mapping[str, Any] | None = None) -> Path:
    """``<record_dir>/fleet.json``: its format and status (completed when every vehicle completed, else
    aborted with how many did not), the vehicles in order, whether all completed, each one's headline
    and (``loop``) the shared loop's figures: passes, vehicle ticks, overruns, batched law calls."""
    failed = [v.name for v in result.vehicles if not v.completed]
    status = final_status(None if not failed else "aborted",
                          f"{len(failed)} of {len(result.vehicles)} vehicles did not complete ({', '.join(failed)})")
    data: dict[str, Any] = {**format_fields(FLEET_FORMAT), **status, "vehicles": [v.name for v in result.vehicles],
                            "completed": result.completed, "results": {v.name: v.headline() for v in result.vehicles}}
    if loop is not None:
        data["loop"] = dict(loop)
    return _write_atomic(result.record_dir / FLEET_FILE, data)


def _write_atomic(path: Path, data: Mapping[str, Any]) -> Path:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def read_fleet_json(record_dir: Path) -> dict[str, Any]:
    """fleet.json of a fleet recording."""
    data: dict[str, Any] = json.loads((Path(record_dir) / FLEET_FILE).read_text(encoding="utf-8"))
    return data
