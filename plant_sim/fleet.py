"""Many vehicles in one plant process: one :class:`~plant_sim.runner.Plant` per vehicle, one thread each.

``Fleet(cfg)`` builds a plant per :class:`~plant_sim.config.FleetConfig` vehicle (nothing touches
the network); ``open()`` opens ONE Zenoh session from the fleet's endpoints and opens every plant
on it (publishers, disturbance queryable, MAVLink link, truth log); ``run(stop)`` runs every
plant's loop on its own thread until ``stop`` is set or every vehicle reached ``duration_s``;
``close()`` closes the plants, then the session. It is also a context manager.

The vehicles do not interact: each has its own lockstep clock ``sim/<vehicle>/clock``, its own
MAVLink link, mocap keys, disturbance queryable and truth log, so one vehicle's ground station
never holds up another's (their sim times may differ by a few steps, or by much when one
ground station is slow or absent).

Fail loud: when one vehicle's loop raises, the fleet logs it naming the vehicle (with the
traceback), stops every other vehicle and raises :class:`FleetVehicleFailed` — a half-alive
plant would confuse the ground stations and the tests driving it.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from gcs.wire.errors import UserFacingError
from gcs.wire.zenoh_conf import as_options, open_session
from plant_sim.config import FleetConfig
from plant_sim.runner import Plant, RunStats

_JOIN_POLL_S = 0.1
_STOP_JOIN_S = 30.0


class FleetOpenError(UserFacingError, RuntimeError):
    """One vehicle's plant could not be opened (MAVLink link, truth log, ...); nothing was left open."""


class FleetVehicleFailed(UserFacingError, RuntimeError):
    """One vehicle's plant loop raised; the fleet stopped every vehicle. ``vehicle`` names it."""

    exit_code = 1

    def __init__(self, vehicle: str, error: BaseException) -> None:
        super().__init__(f"plant: vehicle {vehicle} failed ({type(error).__name__}: {error}); "
                         "stopped every vehicle of the fleet")
        self.vehicle = vehicle
        self.error = error


@dataclass
class FleetStats:
    """Per-vehicle run stats (by name, in fleet order) and the fleet's wall time, s."""

    vehicles: dict[str, RunStats] = field(default_factory=dict)
    wall_time_s: float = 0.0

    @property
    def sim_per_wall(self) -> dict[str, float]:
        """Sim seconds per wall second, per vehicle."""
        return {name: st.sim_per_wall for name, st in self.vehicles.items()}


class Fleet:
    """N plants on one Zenoh session, each run on its own thread. See the module docstring."""

    def __init__(self, cfg: FleetConfig, *, log: Callable[[str], None] | None = None) -> None:
        self.cfg = cfg
        self._log = log if log is not None else (lambda line: print(line, file=sys.stderr, flush=True))
        self.plants: dict[str, Plant] = {
            v.vehicle: Plant(v, log=self._vehicle_log(v.vehicle)) for v in cfg.vehicles
        }
        self._session: Any = None
        self.stats = FleetStats()

    def _vehicle_log(self, name: str) -> Callable[[str], None]:
        def log(line: str) -> None:
            # The plant's lines start "plant: ..."; say which vehicle's plant.
            rest = line.removeprefix("plant:")
            self._log(f"plant {name}:{rest}" if rest != line else f"plant {name}: {line}")

        return log

    # --- lifecycle ----------------------------------------------------------------------

    def open(self) -> None:
        """Open the shared Zenoh session and every vehicle's plant on it (all or none).

        A vehicle that cannot open is :class:`FleetOpenError` naming it (the others are closed).
        """
        cfg = self.cfg
        try:
            self._session = open_session(as_options(connect=cfg.zenoh_connect, listen=cfg.zenoh_listen,
                                                    extra=cfg.zenoh_extra))
            for name, plant in self.plants.items():
                try:
                    plant.open(self._session)
                except (UserFacingError, OSError) as exc:
                    detail = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
                    where = f" ({exc.filename})" if isinstance(exc, OSError) and exc.filename else ""
                    raise FleetOpenError(f"plant: vehicle {name} cannot open: {detail}{where}") from exc
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Close every plant (truth logs flushed), then the session (idempotent)."""
        for plant in self.plants.values():
            with contextlib.suppress(Exception):
                plant.close()
        if self._session is not None:
            with contextlib.suppress(Exception):
                self._session.close()
            self._session = None

    def __enter__(self) -> Fleet:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def describe(self) -> list[str]:
        """Human lines: the shared session, then each vehicle's plant lines prefixed with its name."""
        cfg = self.cfg
        lines = [
            f"fleet: {len(cfg.vehicles)} vehicles ({', '.join(cfg.names)}) in one process, one Zenoh session",
            f"zenoh: listen {', '.join(cfg.zenoh_listen) or '-'}; connect {', '.join(cfg.zenoh_connect) or '-'}",
        ]
        for name, plant in self.plants.items():
            lines.extend(f"{name}: {line}" for line in plant.describe() if not line.startswith("zenoh:"))
        return lines

    # --- running ------------------------------------------------------------------------

    def run(self, stop: threading.Event | None = None) -> FleetStats:
        """Run every plant on its own thread until ``stop`` is set or all reached ``duration_s``.

        The calling thread only watches (so it keeps handling signals). Raises
        :class:`FleetVehicleFailed` when a vehicle's loop raised, after stopping the others.
        """
        stop = stop if stop is not None else threading.Event()
        inner = threading.Event()  # the plants' stop: set on ``stop`` or on a failure
        errors: dict[str, BaseException] = {}
        lock = threading.Lock()
        wall_start = time.monotonic()

        def body(name: str, plant: Plant) -> None:
            try:
                self.stats.vehicles[name] = plant.run(inner)
            except BaseException as exc:
                with lock:
                    errors.setdefault(name, exc)
                self._log(f"plant {name}: its loop raised, stopping the fleet:\n"
                          + "".join(traceback.format_exception(exc)).rstrip())
                inner.set()

        threads = [
            threading.Thread(target=body, args=(name, plant), name=f"plant-{name}", daemon=True)
            for name, plant in self.plants.items()
        ]
        try:
            for th in threads:
                th.start()
            while any(th.is_alive() for th in threads):
                if stop.wait(_JOIN_POLL_S):
                    break
                if inner.is_set():
                    break
        finally:
            inner.set()
            deadline = time.monotonic() + _STOP_JOIN_S
            for th in threads:
                th.join(max(0.0, deadline - time.monotonic()))
            self.stats.wall_time_s = time.monotonic() - wall_start
            # Keep fleet order in the stats (threads finish in any order).
            self.stats.vehicles = {n: self.stats.vehicles[n] for n in self.plants if n in self.stats.vehicles}
        stuck = [th.name for th in threads if th.is_alive()]
        if errors:
            name = next(n for n in self.plants if n in errors)
            raise FleetVehicleFailed(name, errors[name])
        if stuck:
            raise RuntimeError(f"plant threads did not stop within {_STOP_JOIN_S:g} s: {', '.join(stuck)}")
        return self.stats
