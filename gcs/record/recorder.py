"""Writes one flight's folder (INTERFACES.md; recordings/README.md describes the files).

``FlightRecorder`` keeps the per-tick rows in memory (typed columns) and a
background thread rewrites ``samples.parquet`` about once a second, atomically
(write a temporary file, then ``os.replace``), so a crash or ``kill -9`` loses
at most the last second and never leaves a half-written file. Events go to
``events.jsonl``, appended and flushed one line at a time. ``open`` writes
``metrics.json`` with ``"status": "in progress"`` (:mod:`gcs.record.recordings`);
``close`` writes the final ``samples.parquet``, ``metrics.json`` (``"completed"``
or ``"aborted"`` with the reason) and the configuration.

Only :meth:`FlightRecorder.open` raises (:class:`RecorderError`, before the
flight starts: the folder cannot be created or written, or it holds another
recording, which is never overwritten or appended to). Afterwards a
recorder failure must never crash the flight: every method catches its write
errors, counts them in ``write_errors`` and keeps the message in ``errors``.

Long flights: rewriting the whole table costs time proportional to its length;
the writer keeps that under ~20 % of one core by stretching its interval when a
rewrite takes longer than 0.2 s (flights of tens of minutes at 120 Hz). Memory
stays the rows themselves (~200 B per tick): the columns are stored in immutable
chunks that each rewrite reads in place (see :class:`_Columns`: copying whole
columns once a second would grow a long flight's memory), and Arrow's
allocator gives the encoder's buffers back after each rewrite.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import threading
import time
from array import array
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from gcs.core.config import toml_dumps
from gcs.core.flight_metrics import compute_metrics, loop_stats
from gcs.record.recordings import (
    RECORDING_FORMAT,
    final_status,
    format_fields,
    holds_flight_files,
    in_progress_fields,
)
from gcs.record.rerun_log import RerunLog
from gcs.record.writer_pool import WriterPool
from gcs.wire.errors import UserFacingError

SAMPLES_FILE = "samples.parquet"
METRICS_FILE = "metrics.json"
EVENTS_FILE = "events.jsonl"
CONFIG_JSON = "config.json"
CONFIG_TOML = "config.toml"
RRD_FILE = "flight.rrd"
#: The samples columns of INTERFACES.md, in file order; extras follow in first-seen order.
CORE_COLUMNS: tuple[str, ...] = (
    "t", "stamp", "x", "y", "z", "yaw", "x_ref", "y_ref", "z_ref", "yaw_ref",
    "u_x", "u_y", "u_z", "u_yaw", "phase",
)
STRING_COLUMNS: frozenset[str] = frozenset({"phase"})
FLUSH_INTERVAL_S = 1.0
# A rewrite may take this share of its interval before the interval is stretched.
_WRITER_DUTY = 0.2


class RecorderError(UserFacingError, OSError):
    """The recording folder cannot be created or written."""


def _slug(text: str) -> str:
    """A file-name-safe form of a trajectory or controller name (csv:/a/b.csv -> csv-b)."""
    if text.startswith("csv:"):
        text = "csv-" + Path(text[4:]).stem
    slug = re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-.")
    return slug or "flight"


def default_run_dir(root: Path, controller: str, trajectory: str, now_utc: datetime | None = None) -> Path:
    """``root / "<UTC yyyymmddTHHMMSSZ>_<controller>_<trajectory>"``; ``-2``, ``-3``... if taken.

    ``now_utc`` defaults to the current time (naive datetimes are taken as UTC).
    Does not create the folder.
    """
    now = now_utc or datetime.now(UTC)
    if now.tzinfo is not None:
        now = now.astimezone(UTC)
    base = f"{now:%Y%m%dT%H%M%SZ}_{_slug(controller)}_{_slug(trajectory)}"
    cand = Path(root) / base
    n = 2
    while cand.exists():
        cand = Path(root) / f"{base}-{n}"
        n += 1
    return cand


def _check_creatable(path: Path, what: str) -> None:
    """``path`` (a folder to be) can be made: every existing part of it is a folder, and the nearest
    existing one is writable. Raises :class:`RecorderError` naming the part that is in the way."""
    if path.exists() and not path.is_dir():
        raise RecorderError(f"cannot {what} {path}: it is a file, not a folder")
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise RecorderError(f"cannot {what} {path}: {probe} is a file, not a folder")
    if probe.is_dir() and not os.access(probe, os.W_OK | os.X_OK):
        raise RecorderError(f"cannot {what} {path}: {probe} is not writable")


def prepare_record_dir(path: Path, *, suffix: bool = False) -> Path:
    """The folder a flight records into, checked before anything starts (creates nothing).

    ``path`` must be a folder or not exist yet, under folders this process can write. A folder that
    holds a recording already (:func:`gcs.record.recordings.holds_flight_files`) is refused, or with
    ``suffix`` the first of ``path-2``, ``path-3``, ... that holds none is returned instead. Raises
    :class:`RecorderError` with one sentence."""
    path = Path(path)
    _check_creatable(path, "record into")
    taken = holds_flight_files(path)
    if not taken:
        return path
    if not suffix:
        raise RecorderError(f"{path} holds a recording already ({', '.join(taken)}); a recording is never "
                            f"overwritten: give another --record folder, or add --record-suffix to record into "
                            f"{path.name}-2")
    n = 2
    while True:
        cand = path.with_name(f"{path.name}-{n}")
        if not cand.exists() or (cand.is_dir() and not holds_flight_files(cand)):
            _check_creatable(cand, "record into")
            return cand
        n += 1


def check_record_root(root: Path) -> None:
    """The folder new recordings go under (``record.root``) can hold them (:class:`RecorderError`)."""
    _check_creatable(Path(root), "record under")


#: What a flight leaves in its folder before its recording opens: the plant's truth log.
_BEFORE_RECORDING = frozenset({"truth.csv"})


def remove_unused_record_dir(path: Path) -> bool:
    """Remove ``path`` (a folder this process created for a recording) if the recording never opened
    there: nothing in it but the plant's truth log and empty folders. Returns whether it was removed.
    A folder with a recording, or with anything else in it, is left as it is."""
    import shutil

    path = Path(path)
    if not path.is_dir():
        return False

    def unused(d: Path) -> bool:
        for e in d.iterdir():
            if e.is_dir() and not e.is_symlink():
                if not unused(e):
                    return False
            elif e.name not in _BEFORE_RECORDING:
                return False
        return True

    try:
        if not unused(path):
            return False
        shutil.rmtree(path)
    except OSError:
        return False
    return True


#: Rows per column chunk. A full chunk is never written to again, so each rewrite of samples.parquet
#: reads it without copying (and its Arrow form is built once); only the open chunk is copied.
CHUNK_ROWS = 4096


class _Columns:
    """Append-only typed columns in chunks of :data:`CHUNK_ROWS` rows: float64 in preallocated
    ``array('d')`` chunks, strings in lists.

    Why chunks: a snapshot of flat growing columns copies every row once a second, and those
    transient copies of ever larger blocks (hundreds of KiB per column after a few minutes) would
    grow the process's memory during long flights. Full chunks are immutable and shared with
    the Arrow table (zero-copy), so a snapshot costs one open chunk per column whatever the flight's
    length. The appends happen under the recorder's lock; :meth:`arrow` runs without it.
    """

    def __init__(self) -> None:
        self.n = 0
        self.order: list[str] = []
        self.is_string: dict[str, bool] = {}
        #: Full chunks per column (``array('d')`` or ``list``); never modified once here.
        self.full: dict[str, list[Any]] = {}
        #: The open chunk per column; ``self.n % CHUNK_ROWS`` of its rows are set.
        self.open: dict[str, Any] = {}
        # Arrow arrays of full chunks, built once by the writer: (column, chunk index) -> pa.Array.
        self._arrow_cache: dict[tuple[str, int], pa.Array] = {}

    @staticmethod
    def _new_chunk(is_string: bool) -> Any:
        return [None] * CHUNK_ROWS if is_string else array("d", [math.nan]) * CHUNK_ROWS

    def _add_column(self, name: str, is_string: bool) -> None:
        # Rows before the column existed read NaN / null: new chunks hold those already.
        self.is_string[name] = is_string
        self.full[name] = [self._new_chunk(is_string) for _ in range(self.n // CHUNK_ROWS)]
        self.open[name] = self._new_chunk(is_string)
        self.order.append(name)

    def append(self, row: Mapping[str, Any]) -> list[str]:
        """Append one row; returns problems (values that could not be stored as their column's type)."""
        problems: list[str] = []
        i = self.n % CHUNK_ROWS
        open_, is_string = self.open, self.is_string
        # Only the row's own columns are written: a chunk starts as NaN / null in every row, so a
        # column this row lacks already reads NaN here (a tick costs its own columns, not all).
        for name, v in row.items():
            col = open_.get(name)
            if col is None:
                self._add_column(name, name in STRING_COLUMNS or isinstance(v, str))
                col = open_[name]
            if is_string[name]:
                col[i] = None if v is None else str(v)
            elif type(v) is float:
                col[i] = v
            else:
                try:
                    col[i] = math.nan if v is None else float(v)
                except (TypeError, ValueError):
                    col[i] = math.nan
                    problems.append(f"column {name!r}: {v!r} is not a number")
        self.n += 1
        if self.n % CHUNK_ROWS == 0:
            for name, col in self.open.items():
                self.full[name].append(col)
                self.open[name] = self._new_chunk(self.is_string[name])
        return problems

    def snapshot(self) -> tuple[int, dict[str, list[Any]]]:
        """The first ``n`` rows of every column as chunk lists: the full chunks themselves (immutable)
        and a copy of the open chunk's rows. Called with the recorder's lock held; cheap."""
        n = self.n
        k = n % CHUNK_ROWS
        cols: dict[str, list[Any]] = {}
        for name in self.order:
            chunks = list(self.full[name])
            if k:
                chunks.append(self.open[name][:k])
            cols[name] = chunks
        return n, cols

    def arrow(self, cols: Mapping[str, list[Any]]) -> dict[str, pa.ChunkedArray]:
        """A snapshot's columns as Arrow chunked arrays (full chunks converted once and cached)."""
        out: dict[str, pa.ChunkedArray] = {}
        for name, chunks in cols.items():
            string = self.is_string[name]
            typ = pa.string() if string else pa.float64()
            parts = []
            for j, chunk in enumerate(chunks):
                full = len(chunk) == CHUNK_ROWS
                arr = self._arrow_cache.get((name, j)) if full else None
                if arr is None:
                    arr = pa.array(chunk, type=typ) if string else pa.array(np.frombuffer(chunk, dtype=np.float64))
                    if full:
                        self._arrow_cache[(name, j)] = arr
                parts.append(arr)
            out[name] = pa.chunked_array(parts, type=typ)
        return out


def _table(cols: Mapping[str, pa.ChunkedArray]) -> pa.Table:
    ordered = [c for c in CORE_COLUMNS if c in cols] + [c for c in cols if c not in CORE_COLUMNS]
    return pa.table({c: cols[c] for c in ordered})


class FlightRecorder:
    """One flight's files in ``out_dir``.

    * ``meta``: written at the top of metrics.json (``controller``, ``trajectory``,
      ``rate_hz``, ``vehicle``, ``duration_s``, ... as the flight knows them;
      ``rate_hz`` is also the metrics' sample period);
    * ``config``: the resolved configuration (``FlightConfig.resolved_dict()``),
      written at ``open`` as config.json and config.toml (re-flyable with ``--config``);
    * ``rerun``: the flight's :class:`RerunLog` or ``None``; ``open`` opens it,
      ``log_event`` forwards to it, ``close`` closes it. Ticks are *not* forwarded
      (``RerunLog.log_tick`` needs the attitude): the loop calls it directly.

    Usage: ``rec.open()``; per tick ``rec.log_tick(row)``; ``rec.log_event(t, kind, text)``;
    at the end ``metrics = rec.close(extra_metrics)``.
    """

    def __init__(
        self,
        out_dir: Path,
        *,
        meta: Mapping[str, Any],
        config: Mapping[str, Any],
        rerun: RerunLog | None = None,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        pool: WriterPool | None = None,
    ) -> None:
        self.out_dir = Path(out_dir)
        #: Flush on this shared thread instead of one of our own (a fleet: gcs.record.writer_pool).
        self.pool = pool
        self._pool_id: int | None = None
        self._pool_written = 0
        self.meta = dict(meta)
        self.config = dict(config)
        self.rerun = rerun
        self.flush_interval_s = flush_interval_s
        self.errors: list[str] = []
        self.write_errors = 0
        self.samples_written = 0
        self.metrics: dict[str, Any] | None = None
        self._cols = _Columns()
        self._lock = threading.Lock()
        self._io_lock = threading.Lock()
        self._wake = threading.Condition(threading.Lock())
        self._stop = False
        self._thread: threading.Thread | None = None
        self._events: Any = None
        self._opened = False
        self._closed = False
        self._bad_values = 0

    @property
    def rows(self) -> int:
        return self._cols.n

    # --- lifecycle ---------------------------------------------------------------

    def open(self) -> None:
        """Create the folder, check it is writable, write the config, start the writer.

        Raises :class:`RecorderError` with one sentence if the folder is unusable.
        """
        if self._opened:
            return
        # truth.csv is the SITL plant's, written into the folder from its first step, before this.
        taken = [n for n in holds_flight_files(self.out_dir) if n != "truth.csv"]
        if taken:
            raise RecorderError(f"{self.out_dir} holds a recording already ({', '.join(taken)}); "
                                "a recording is never overwritten: give another folder")
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            probe = self.out_dir / f".write-test-{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
            # "x": this flight's own file, never appended to another's.
            self._events = (self.out_dir / EVENTS_FILE).open("x", encoding="utf-8")
        except OSError as exc:
            raise RecorderError(f"cannot write the recording to {str(self.out_dir)!r}: "
                                f"{exc.strerror or exc}") from None
        self._opened = True
        # From now on the folder says what it is: a recording, in progress (until close).
        self._write_json(METRICS_FILE, {**format_fields(RECORDING_FORMAT), **in_progress_fields(), **self.meta})
        self._write_config()
        if self.rerun is not None:
            self.rerun.open()
            self.errors.extend(f"rerun: {e}" for e in self.rerun.errors)
        if self.pool is not None:
            self._pool_id = self.pool.add(f"recorder {self.out_dir.name}", self._pool_flush, self.flush_interval_s)
            return
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def __enter__(self) -> FlightRecorder:
        self.open()
        return self

    def __exit__(self, *_exc: object) -> None:
        if not self._closed:
            self.close()

    # --- per tick / per event -----------------------------------------------------

    def log_tick(self, row: Mapping[str, float | str | None]) -> None:
        """Append one row: the INTERFACES.md samples columns (``t, stamp, x, y, z, yaw,
        x_ref, y_ref, z_ref, yaw_ref, u_x, u_y, u_z, u_yaw, phase``) plus any extras
        (``latency_ms``, raw commands, source ages ...). Missing values become NaN
        (or null for strings). Never raises."""
        try:
            with self._lock:
                problems = self._cols.append(row)
        except Exception as exc:
            self._fail(f"log_tick: {exc}")
            return
        if problems:
            self._bad_values += len(problems)
            if self._bad_values <= 10:
                for p in problems:
                    self._fail(f"log_tick: {p}")

    def log_event(self, t_s: float, kind: str, text: str, *, time_s: float | None = None,
                  t_known: bool = True) -> None:
        """Append ``{"time_s": time_s, "t": t_s, "wall_time": ISO UTC, "kind", "text"}`` to
        events.jsonl (flushed) and forward it to the Rerun log (at ``t_s`` on its flight_time
        timeline, the text stamped with ``time_s``). ``time_s``: the flight clock, s since it started
        (left out when ``None``); ``t_s``: s since the trajectory started, written as ``null`` while
        it is only the planned estimate (``t_known`` false). Never raises."""
        record: dict[str, Any] = {} if time_s is None else {"time_s": time_s}
        record.update({"t": t_s if t_known and math.isfinite(t_s) else None,
                       "wall_time": datetime.now(UTC).isoformat(timespec="milliseconds"), "kind": kind, "text": text})
        line = json.dumps(record)
        try:
            with self._io_lock:
                if self._events is None:
                    raise OSError("the recorder is not open")
                self._events.write(line + "\n")
                self._events.flush()
        except (OSError, ValueError) as exc:
            self._fail(f"events.jsonl: {exc}")
        if self.rerun is not None:
            self.rerun.log_event(t_s, kind, text, clock_s=time_s)

    # --- writing -----------------------------------------------------------------

    def flush(self) -> bool:
        """Rewrite samples.parquet now (atomically). Returns False on a write error (counted)."""
        with self._lock:
            n, cols = self._cols.snapshot()
        try:
            table = _table(self._cols.arrow(cols))
            with self._io_lock:
                self._atomic(SAMPLES_FILE, lambda p: pq.write_table(table, p))
        except Exception as exc:
            self._fail(f"{SAMPLES_FILE}: {exc}")
            return False
        finally:
            # Hand the encoder's buffers back to the OS now: Arrow's allocator (mimalloc) would keep
            # them cached, each rewrite a little larger than the last.
            pa.default_memory_pool().release_unused()
        self.samples_written = n
        return True

    def _run(self) -> None:
        interval = self.flush_interval_s
        written = 0
        while True:
            with self._wake:
                if not self._stop:
                    self._wake.wait(interval)
                if self._stop:
                    return
            if self._cols.n == written:
                continue
            started = time.monotonic()
            if self.flush():
                written = self.samples_written
            took = time.monotonic() - started
            interval = max(self.flush_interval_s, took / _WRITER_DUTY)

    def _pool_flush(self) -> float:
        """One turn on the shared writer thread: rewrite the file if rows came; when to come back, s."""
        if self._cols.n == self._pool_written:
            return self.flush_interval_s
        started = time.monotonic()
        if self.flush():
            self._pool_written = self.samples_written
        return max(self.flush_interval_s, (time.monotonic() - started) / _WRITER_DUTY)

    def close(self, extra_metrics: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Stop the writer, write the final samples.parquet, metrics.json and config; close
        events.jsonl and the Rerun log. Returns the metrics dict (also in ``self.metrics``).

        metrics.json holds its format (:mod:`gcs.record.recordings`), ``meta``, ``"metrics"`` (:func:`gcs.core.flight_metrics.compute_metrics`
        over the track phase), ``"loop"`` (ticks = rows, overruns and the ``latency_ms``
        column's p50/p99/max) and ``extra_metrics`` merged in (a ``"loop"`` dict there
        updates the loop section, e.g. ``{"loop": {"overruns": 3}}``; any other key is
        added or replaces) and the ``"status"``: ``"completed"``, or ``"aborted"`` with a ``"reason"``
        when ``extra_metrics`` gives another ``"outcome"`` (its ``"outcome_message"``). Never raises;
        idempotent (a second call returns the same dict).
        """
        if self._closed and self.metrics is not None:
            return self.metrics
        self._closed = True
        with self._wake:
            self._stop = True
            self._wake.notify_all()
        if self._thread is not None:
            self._thread.join(30.0)
            self._thread = None
        if self.pool is not None and self._pool_id is not None:
            self.pool.remove(self._pool_id)
            self._pool_id = None
        metrics = self._build_metrics(dict(extra_metrics or {}))
        if self._opened:
            self.flush()
            self._write_json(METRICS_FILE, metrics)
            self._write_config()
            with self._io_lock:
                if self._events is not None:
                    with contextlib.suppress(OSError):
                        self._events.close()
                    self._events = None
        if self.rerun is not None:
            self.rerun.close()
            self.errors.extend(f"rerun: {e}" for e in self.rerun.errors if f"rerun: {e}" not in self.errors)
        self.metrics = metrics
        return metrics

    def _build_metrics(self, extra: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            n, snap = self._cols.snapshot()
        out: dict[str, Any] = {**format_fields(RECORDING_FORMAT), **self.meta}
        rate = float(self.meta.get("rate_hz", 0) or 0)
        table = _table(self._cols.arrow(snap))
        try:
            if n and "phase" in snap and rate > 0:
                out["metrics"] = compute_metrics(table, rate)
            else:
                out["metrics"] = {}
        except Exception as exc:
            self._fail(f"metrics: {exc}")
            out["metrics"] = {}
        latency = np.zeros(0)
        if n and "latency_ms" in snap and not self._cols.is_string["latency_ms"]:
            latency = table.column("latency_ms").to_numpy()
        loop = loop_stats(latency, 0, n)
        loop.update(extra.pop("loop", {}) or {})
        out["loop"] = loop
        if "duration_s" not in out:
            out["duration_s"] = self._tracked_s(table, rate)
        out.update(extra)
        out.update(final_status(out.get("outcome"), out.get("outcome_message")))
        if self.errors:
            out.setdefault("recorder_errors", list(self.errors[:20]))
        return out

    @staticmethod
    def _tracked_s(table: pa.Table, rate_hz: float) -> float:
        if "t" not in table.column_names or "phase" not in table.column_names or not table.num_rows:
            return 0.0
        t = table.column("t").to_numpy().astype(np.float64)
        mask = np.array([p == "track" for p in table.column("phase").to_pylist()])
        if not mask.any():
            return 0.0
        span = float(np.nanmax(t[mask]) - np.nanmin(t[mask]))
        return span + (1.0 / rate_hz if rate_hz > 0 else 0.0)

    def _write_config(self) -> None:
        self._write_json(CONFIG_JSON, self.config)
        try:
            text = toml_dumps(self.config)
            with self._io_lock:
                self._atomic(CONFIG_TOML, lambda p: Path(p).write_text(text, encoding="utf-8"))
        except Exception as exc:
            self._fail(f"{CONFIG_TOML}: {exc}")

    def _write_json(self, name: str, obj: Any) -> None:
        try:
            text = json.dumps(obj, indent=2, default=str, allow_nan=False)
        except ValueError:
            # NaN/inf are not JSON: write them as null rather than lose the file.
            text = json.dumps(_nan_to_none(obj), indent=2, default=str)
        try:
            with self._io_lock:
                self._atomic(name, lambda p: Path(p).write_text(text + "\n", encoding="utf-8"))
        except Exception as exc:
            self._fail(f"{name}: {exc}")

    def _atomic(self, name: str, write: Any) -> None:
        final = self.out_dir / name
        tmp = self.out_dir / f".{name}.tmp"
        write(str(tmp))
        os.replace(tmp, final)

    def _fail(self, msg: str) -> None:
        self.write_errors += 1
        if len(self.errors) < 100:
            self.errors.append(msg)


def _nan_to_none(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Mapping):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_nan_to_none(v) for v in obj]
    return obj
