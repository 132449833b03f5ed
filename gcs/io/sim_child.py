"""``gcs fly --sim``: the SITL plant as a child process with endpoints matching the flight's.

:func:`plant_config_for_flight` derives the plant's configuration (``plant_sim.config.PlantConfig``
fields) from the flight's: the plant listens on the Zenoh endpoints the ground station connects to,
sends MAVLink to the ground station's ``udpin`` port (or listens where it sends), publishes one
mocap source per flight source (same key and frame) unless ``[sim]`` in the flight config says
otherwise, and writes its ground truth into the flight's folder as ``truth.csv``.
:func:`plant_config_for_fleet` does the same for a fleet's per-vehicle flight configs and gives
one fleet plant configuration (``[[vehicle]]`` entries, one process, one Zenoh session).

:class:`SimChild` runs ``python -m plant_sim --config PLANT.toml`` (one vehicle or a fleet), waits
(with a deadline) for the line ``plant ready`` on its stdout (a fleet prints it once every vehicle is open), and always stops it — SIGTERM, then SIGKILL — also when
the flight raises. The child gets its own session so that the terminal's Ctrl-C reaches only the
ground station (which then lands the vehicle while the plant keeps simulating); on Linux it is
also told to terminate should the ground station die.
"""

from __future__ import annotations

import collections
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from gcs.wire.errors import EXIT_ENVIRONMENT, EnvironmentProblem, FlightAborted, UserFacingError

READY_LINE = "plant ready"
TRUTH_FILE = "truth.csv"


class SimConfigError(UserFacingError, ValueError):
    """The flight's settings cannot be turned into a plant configuration."""


class PlantPortInUse(EnvironmentProblem):
    """The plant could not start: a port it must listen on (Zenoh) is taken by another program."""


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_PORT_TAKEN = re.compile(r"cannot listen on (\S+): the port is in use")


_PEER_SCHEME = {"udpin": "udpout", "udpout": "udpin", "tcpin": "tcp", "tcp": "tcpin"}


def plant_mavlink_for(gcs_connection: str) -> str:
    """The plant's end of the ground station's MAVLink connection (``udpin:H:P`` -> ``udpout:H:P``)."""
    scheme, sep, rest = gcs_connection.partition(":")
    if not sep or scheme not in _PEER_SCHEME:
        raise SimConfigError(
            f"--sim needs a udpin:, udpout:, tcp: or tcpin: MAVLink connection, not {gcs_connection!r}")
    return f"{_PEER_SCHEME[scheme]}:{rest}"


def plant_config_for_flight(flight: Any, *, lockstep: bool, truth_log: Path | None,
                            overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The plant's configuration for a ``gcs.core.config.FlightConfig`` (as plain TOML-able data).

    Precedence: derived defaults < the flight config's ``[sim]`` table < ``overrides`` (the CLI's
    ``--autopilot``, ``--airframe``, ``--seed``; ``None`` values are skipped). Validated with
    ``plant_sim.config.make_config``, whose errors name the key.
    """
    from plant_sim.config import make_config

    sim = dict(flight.sim)
    data: dict[str, Any] = {
        "vehicle": flight.vehicle,
        "rate_hz": flight.loop.rate_hz,
        "lockstep": lockstep,
        "mavlink": plant_mavlink_for(flight.mavlink.connection),
        "zenoh_listen": list(flight.zenoh.connect),
        "zenoh_connect": list(flight.zenoh.listen),
    }
    if "sources" not in sim:
        srcs = []
        for s in flight.sources:
            if any(c in s.key for c in "*$?#"):
                raise SimConfigError(
                    f"mocap source key {s.key!r} is a pattern; with --sim give the plant concrete keys in "
                    "[[sim.sources]] (key = ...)")
            srcs.append({"key": s.key, "frame": s.frame})
        data["sources"] = srcs
    if flight.mavlink.signing_key is not None:
        data["signing_key"] = str(flight.mavlink.signing_key)
    if flight.mavlink.target_system is not None:
        # The station commands only that system id: the plant must speak as it.
        data["system_id"] = flight.mavlink.target_system
    if truth_log is not None:
        data["truth_log"] = str(truth_log)
    data.update(sim)
    for k, v in (overrides or {}).items():
        if v is not None:
            data[k] = v
    # Validate here, so that a bad [sim] table is one sentence before anything starts.
    return make_config(data).model_dump(mode="json", exclude_none=True)


def plant_config_for_fleet(flights: Sequence[Any], *, lockstep: bool, truth_logs: Sequence[Path | None],
                           overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """One fleet plant configuration (``[[vehicle]]`` data) for per-vehicle ``gcs.core.config.FlightConfig`` s.

    Each vehicle's entry is :func:`plant_config_for_flight` of its flight config (name, MAVLink peer
    end, sources, ``[sim]`` table, ``truth_logs[i]``), with two fleet defaults: the MAVLink
    ``system_id`` is index + 1 unless the flight's ``[sim]`` or ``mavlink.target_system`` fixes
    it, and the seeds are spread — when every vehicle would get the same seed S (from ``[sim]``
    or ``overrides["seed"]``), vehicle i gets S + i, so that their noise differs. The vehicles
    must share the Zenoh endpoints (one session); names, MAVLink endpoints, mocap keys and truth
    logs must be unique. Validated with ``plant_sim.config.make_fleet_config``; returns plain
    TOML-able data that :class:`SimChild` accepts.
    """
    from plant_sim.config import FLEET_SHARED_KEYS, PlantConfigError, fleet_to_data, make_fleet_config

    if not flights:
        raise SimConfigError("a fleet needs at least one vehicle")
    if len(truth_logs) != len(flights):
        raise SimConfigError(f"{len(flights)} vehicles but {len(truth_logs)} truth-log paths; give one per vehicle")
    ov = dict(overrides or {})
    seed_override = ov.pop("seed", None)
    entries: list[dict[str, Any]] = []
    for i, (flight, truth) in enumerate(zip(flights, truth_logs, strict=True)):
        entry = plant_config_for_flight(flight, lockstep=lockstep, truth_log=truth, overrides=ov)
        if "system_id" not in flight.sim and flight.mavlink.target_system is None:
            entry["system_id"] = i + 1
        if seed_override is not None:
            entry["seed"] = seed_override
        entries.append(entry)
    seeds = {e["seed"] for e in entries}
    if len(seeds) == 1:
        for i, e in enumerate(entries):
            e["seed"] += i
    shared = {k: entries[0].get(k, [] if k != "zenoh_extra" else {}) for k in FLEET_SHARED_KEYS}
    for e in entries:
        for k in FLEET_SHARED_KEYS:
            mine = e.pop(k, [] if k != "zenoh_extra" else {})
            if mine != shared[k]:
                raise SimConfigError(
                    f"vehicle {e['vehicle']} has plant {k} = {mine!r} but {entries[0]['vehicle']} has "
                    f"{shared[k]!r}: a fleet's plant shares one Zenoh session, so every vehicle needs the same "
                    "[zenoh] endpoints and extra settings")
    try:
        return fleet_to_data(make_fleet_config({**shared, "vehicle": entries}))
    except PlantConfigError as exc:
        raise SimConfigError(str(exc)) from None


def child_setup() -> None:  # pragma: no cover - runs in the child between fork and exec
    """``preexec_fn`` of a child the station starts (the plant, an experiment's flights): its own
    session, so that the terminal's Ctrl-C reaches only the parent, which stops the child itself
    (SIGINT, so that a flight lands); on Linux the child is sent SIGTERM should the parent die."""
    os.setsid()
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            pr_set_pdeathsig = 1
            libc.prctl(pr_set_pdeathsig, signal.SIGTERM)
        except OSError:
            pass


class SimChild:
    """The plant as a child process. Use as a context manager, or :meth:`start` / :meth:`stop`.

    ``plant_config``: PlantConfig data (see :func:`plant_config_for_flight`) or fleet data (see
    :func:`plant_config_for_fleet`); written as TOML to a temporary file. ``ready_timeout_s``: wall
    seconds to wait for ``plant ready`` (a fleet prints it once, when every vehicle is open).
    """

    def __init__(self, plant_config: Mapping[str, Any], *, ready_timeout_s: float = 60.0,
                 python: str = sys.executable, stop_timeout_s: float = 5.0) -> None:
        self.plant_config = dict(plant_config)
        self.ready_timeout_s = ready_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.python = python
        self.proc: subprocess.Popen[str] | None = None
        self.returncode: int | None = None
        self.stdout_lines: collections.deque[str] = collections.deque(maxlen=200)
        self._ready = threading.Event()
        self._reader: threading.Thread | None = None
        self._tmpdir: tempfile.TemporaryDirectory[str] | None = None
        self._stderr: IO[str] | None = None
        self.config_path: Path | None = None

    def start(self) -> SimChild:
        from plant_sim.config import fleet_to_toml, is_fleet, make_config, make_fleet_config, to_toml

        if is_fleet(self.plant_config):
            toml_text = fleet_to_toml(make_fleet_config(self.plant_config))
        else:
            toml_text = to_toml(make_config(self.plant_config))
        self._tmpdir = tempfile.TemporaryDirectory(prefix="gcs-sim-")
        self.config_path = Path(self._tmpdir.name) / "plant.toml"
        self.config_path.write_text(toml_text, encoding="utf-8")
        self._stderr = open(Path(self._tmpdir.name) / "plant.stderr", "w+", encoding="utf-8")
        cmd = [self.python, "-m", "plant_sim", "--config", str(self.config_path)]
        try:
            self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                         stderr=self._stderr, text=True, bufsize=1,
                                         preexec_fn=child_setup)
        except OSError as exc:
            self._cleanup_files()
            raise FlightAborted(f"cannot start the SITL plant ({' '.join(cmd)}): {exc}") from None
        self._reader = threading.Thread(target=self._read_stdout, name="plant-stdout", daemon=True)
        self._reader.start()
        try:
            self._wait_ready()
        except BaseException:
            self.stop()
            raise
        return self

    def _read_stdout(self) -> None:
        proc = self.proc
        assert proc is not None and proc.stdout is not None
        for line in proc.stdout:
            line = line.rstrip("\n")
            self.stdout_lines.append(line)
            if READY_LINE in line:
                self._ready.set()

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.ready_timeout_s
        proc = self.proc
        assert proc is not None
        while not self._ready.wait(0.05):
            code = proc.poll()
            if code is not None:
                raise self._start_error(code)
            if time.monotonic() > deadline:
                raise FlightAborted(f"the SITL plant did not print {READY_LINE!r} within "
                                    f"{self.ready_timeout_s:g} s" + self._stderr_suffix())

    def _start_error(self, code: int) -> UserFacingError:
        """Why the plant exited before it was ready, in one sentence: its own ``error:`` line (a port
        in use is named with the flight's option that moves it); else its exit code. With ``--debug``
        (GCS_DEBUG) its stderr follows."""
        sentence = self.error_sentence()
        debug = os.environ.get("GCS_DEBUG", "") not in ("", "0")
        tail = self._stderr_suffix() if debug or sentence is None else ""
        if sentence is not None:
            taken = _PORT_TAKEN.match(sentence)
            if taken:
                ep = taken.group(1)
                return PlantPortInUse(f"the SITL plant cannot listen on {ep}, where this flight's Zenoh connects: "
                                      "the port is in use by another program (another gcs fly --sim or gcs sim?); "
                                      f"give this flight another with --zenoh-connect {ep.rsplit(':', 1)[0]}:PORT"
                                      + tail)
            cls = PlantPortInUse if code == EXIT_ENVIRONMENT else FlightAborted
            return cls(f"the SITL plant could not start: {sentence}" + tail)
        return FlightAborted(f"the SITL plant exited with code {code} before it was ready" + tail)

    def error_sentence(self) -> str | None:
        """The ``error: ...`` line the plant printed on stderr (its CLI's one-line failure), or None."""
        for line in reversed(self.stderr_tail(50).splitlines()):
            plain = _ANSI.sub("", line).strip()
            if plain.startswith("error:"):
                return plain[len("error:"):].strip()
        return None

    def stderr_tail(self, lines: int = 15) -> str:
        if self._stderr is None:
            return ""
        try:
            self._stderr.flush()
            text = Path(self._stderr.name).read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        return "\n".join(text.strip().splitlines()[-lines:])

    def _stderr_suffix(self) -> str:
        tail = self.stderr_tail()
        return f"; its stderr ends with:\n{tail}" if tail else ""

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> int | None:
        """SIGTERM, wait ``stop_timeout_s``, then SIGKILL. Idempotent. Returns the exit code."""
        proc = self.proc
        if proc is not None and self.returncode is None:
            if proc.poll() is None:
                try:
                    proc.send_signal(signal.SIGTERM)
                    proc.wait(self.stop_timeout_s)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(self.stop_timeout_s)
                except ProcessLookupError:
                    pass
            self.returncode = proc.returncode
            if self._reader is not None:
                self._reader.join(2.0)
            if proc.stdout is not None:
                proc.stdout.close()
        self._cleanup_files()
        return self.returncode

    def _cleanup_files(self) -> None:
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None
        if self._tmpdir is not None:
            self._tmpdir.cleanup()
            self._tmpdir = None

    def __enter__(self) -> SimChild:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
