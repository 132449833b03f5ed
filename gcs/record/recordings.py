"""What a folder holds, told by its files and their format version: a flight recording, a fleet
recording, an experiment, a folder of recordings, or none of these.

Every reader (``gcs runs``, ``report``, ``replay``, ``experiment --report-only``) asks this module
before it reads, and before it writes anything; ``gcs fly --record`` asks it before recording, so
that no flight overwrites or mixes with another.

* A flight recording's ``metrics.json`` carries ``"format": "gcs-recording"``, ``"format_version"``
  and a ``"status"``: ``"in progress"`` from the moment the recording opens (with the station's
  ``pid`` and ``host``), then ``"completed"`` or ``"aborted"`` (with its ``"reason"``) when it closes.
  A recording left ``in progress`` by a station that is gone (killed, or the machine went down) reads
  as ``unfinished``. Recordings made before these keys existed (no ``format``) read by their outcome.
* A fleet recording's ``fleet.json`` carries ``"format": "gcs-fleet"`` and the same status keys.
* An experiment's ``results.json`` carries ``"format": "gcs-experiment"``.

A file whose ``format_version`` is newer than :data:`FORMAT_VERSION` is refused (made by a newer
gcs), never half-read.
"""

from __future__ import annotations

import json
import os
import socket
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from gcs.wire.errors import UserFacingError

FORMAT_VERSION = 1
RECORDING_FORMAT = "gcs-recording"
FLEET_FORMAT = "gcs-fleet"
EXPERIMENT_FORMAT = "gcs-experiment"

METRICS_FILE = "metrics.json"
FLEET_FILE = "fleet.json"
RESULTS_FILE = "results.json"
#: The files a flight writes into its folder (truth.csv is the SITL plant's, with ``--sim``).
RECORDING_FILES: tuple[str, ...] = ("metrics.json", "samples.parquet", "events.jsonl", "config.json",
                                    "config.toml", "flight.rrd", "truth.csv")

IN_PROGRESS = "in progress"
COMPLETED = "completed"
ABORTED = "aborted"
#: ``in progress`` in the file, but the station that wrote it is gone.
UNFINISHED = "unfinished"
STATUSES: tuple[str, ...] = (COMPLETED, ABORTED, IN_PROGRESS, UNFINISHED)


class NotARecording(UserFacingError, ValueError):
    """A folder that is not what the command reads (a recording, a fleet, an experiment), or a file
    in it of another format or of a newer format version."""


def format_fields(fmt: str) -> dict[str, Any]:
    """``{"format": fmt, "format_version": FORMAT_VERSION}``: the first keys of a file of ``fmt``."""
    return {"format": fmt, "format_version": FORMAT_VERSION}


def in_progress_fields() -> dict[str, Any]:
    """What a recording says while it is written: its status, and which process on which host writes
    it (so that a reader can tell a running flight from one whose station is gone)."""
    return {"status": IN_PROGRESS, "started_utc": datetime.now(UTC).isoformat(timespec="seconds"),
            "pid": os.getpid(), "host": socket.gethostname()}


def final_status(outcome: str | None, message: str | None) -> dict[str, Any]:
    """``{"status": "completed"}``, or ``{"status": "aborted", "reason": ...}`` for any other outcome."""
    if outcome in (None, COMPLETED):
        return {"status": COMPLETED}
    return {"status": ABORTED, "reason": message or str(outcome)}


def check_format(data: Mapping[str, Any], path: Path, fmt: str) -> None:
    """Refuse ``data`` (read from ``path``) if it declares another format, or a newer version of
    ``fmt`` than this gcs reads. A file without ``format`` is one written before the key existed."""
    found = data.get("format")
    if found is None:
        return
    if found != fmt:
        raise NotARecording(f"{path} is a {found!r} file, not a {fmt!r} one")
    version = data.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise NotARecording(f"{path} has no valid format_version ({version!r})")
    if version > FORMAT_VERSION:
        raise NotARecording(f"{path} is format version {version}, newer than this gcs reads ({FORMAT_VERSION}): "
                            "upgrade gcs to read it")


def read_json_object(path: Path) -> dict[str, Any]:
    """A JSON file holding an object, or :class:`NotARecording` saying why not (one sentence)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise NotARecording(f"{path} cannot be read: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise NotARecording(f"{path} cannot be read as JSON: {exc}") from None
    if not isinstance(data, dict):
        raise NotARecording(f"{path} does not hold a JSON object")
    return data


def _alive(pid: Any, host: Any) -> bool:
    """Whether process ``pid`` on ``host`` may still be writing (another host: assumed so)."""
    if host != socket.gethostname():
        return True
    if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: it exists
        return True
    return True


@dataclass(frozen=True)
class Status:
    """A recording's state (one of :data:`STATUSES`) and, when aborted or unfinished, why."""

    state: str
    reason: str = ""

    def describe(self) -> str:
        return f"{self.state}: {self.reason}" if self.reason else self.state


def status_of(data: Mapping[str, Any] | None) -> Status:
    """The status a recording's metrics.json (or a fleet's fleet.json) gives; ``None`` (no such file):
    unfinished. Files from before the status key: by their ``outcome``."""
    if data is None:
        return Status(UNFINISHED, "no metrics.json: the station stopped before it wrote one")
    state = data.get("status")
    if state == IN_PROGRESS:
        if _alive(data.get("pid"), data.get("host")):
            return Status(IN_PROGRESS)
        return Status(UNFINISHED, f"the station (pid {data.get('pid')}) stopped without closing it")
    if state in (COMPLETED, ABORTED):
        return Status(str(state), str(data.get("reason") or "") if state == ABORTED else "")
    outcome = data.get("outcome")
    if outcome is None and "completed" in data and isinstance(data.get("completed"), bool):  # an older fleet.json
        outcome = COMPLETED if data["completed"] else ABORTED
    if outcome in (None, COMPLETED):
        return Status(COMPLETED)
    return Status(ABORTED, str(data.get("outcome_message") or outcome))


def looks_like_recording(path: Path) -> bool:
    """Whether ``path`` holds a flight recording's files (metrics.json or samples.parquet)."""
    return (path / METRICS_FILE).is_file() or (path / "samples.parquet").is_file()


def holds_flight_files(path: Path) -> list[str]:
    """The recording files (of a flight, or fleet.json) already in ``path``, in :data:`RECORDING_FILES` order."""
    if not path.is_dir():
        return []
    return [n for n in (*RECORDING_FILES, FLEET_FILE) if (path / n).exists()]


def kind_of(path: Path) -> str:
    """``"recording"``, ``"fleet"``, ``"experiment"``, ``"recordings"`` (a folder holding recordings
    or fleets, such as ``recordings/``), ``"empty"``, ``"other"`` (a folder of other files),
    ``"missing"`` or ``"file"``. By the files alone; the readers then check the formats."""
    path = Path(path)
    if not path.exists():
        return "missing"
    if not path.is_dir():
        return "file"
    if looks_like_recording(path):
        return "recording"
    if (path / FLEET_FILE).is_file():
        return "fleet"
    if (path / RESULTS_FILE).is_file() or (path / "runs").is_dir() and (path / "report.md").is_file():
        return "experiment"
    try:
        entries = list(path.iterdir())
    except OSError:
        return "other"
    if not entries:
        return "empty"
    if any(e.is_dir() and (looks_like_recording(e) or (e / FLEET_FILE).is_file()) for e in entries):
        return "recordings"
    return "other"


def not_a_recording_message(path: Path, *, wanted: str = "a flight's (or a fleet's) recording folder") -> str:
    """Why ``path`` is not what a reader wanted, in one sentence naming what it is."""
    kind = kind_of(path)
    if kind == "missing":
        return f"{path} does not exist: give {wanted}"
    if kind == "file":
        return f"{path} is a file, not a folder: give {wanted}"
    if kind == "empty":
        return f"{path} is an empty folder, not a recording: give {wanted}"
    if kind == "recordings":
        n = sum(1 for e in path.iterdir() if e.is_dir() and (looks_like_recording(e) or (e / FLEET_FILE).is_file()))
        return (f"{path} is a folder of {n} recording(s), not one recording: give one of them "
                f"(`gcs runs {path}` lists them)")
    if kind == "experiment":
        return f"{path} is an experiment, not a recording: its flights are in {path / 'runs'}"
    return f"{path} holds no gcs recording (no metrics.json or samples.parquet): give {wanted}"
