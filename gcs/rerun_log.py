"""The flight's Rerun stream: always saved to ``flight.rrd``, optionally shown live.

One :class:`RerunLog` per flight, on its own ``rerun.RecordingStream`` (never the
global one). It never raises into the caller: the public methods only queue
data; a background thread builds Arrow batches and hands them to Rerun every
``batch_s`` (0.1 s), which keeps the control loop's cost per tick to a few
microseconds (Rerun's per-call overhead is ~0.1 ms, too much for 16 series at
120 Hz). Failures are caught, counted (``failures``, ``errors``) and after
:data:`MAX_FAILURES` in a row the log disables itself.

Timelines: ``flight_time`` (duration, s since the trajectory started: the
``t_s`` passed in) and ``wall_time`` (timestamp, when ``log_tick`` was called).

Entities:

* ``channels/<ch>/ref``, ``/actual``, ``/error``, ``/cmd`` for ch in z, yaw, x, y:
  Scalars per tick (m or rad; error = ref - actual, yaw wrapped to [-pi, pi);
  cmd: the ENU velocity command m/s, or yaw rate rad/s);
* ``telemetry/<name>``: Scalars of the extra per-tick values passed in ``scalars``;
* ``world/vehicle``: Transform3D (ENU translation m, quaternion x y z w) per tick with a pose;
* ``world/path/actual``: LineStrips3D of the flown path, points decimated to
  ``path_rate_hz`` (10 Hz), the whole strip re-logged every ``path_log_s``
  (0.5 s) of flight time and at the end (at most ``max_path_points`` points:
  beyond, every other point is dropped, so the file grows linearly);
* ``world/path/reference``: static LineStrips3D of the full planned path;
* ``events``: TextLog.

Viewer modes: ``none`` (file only), ``spawn`` (start a native viewer on the
URL's port, default 9876, and stream to it), ``serve`` (host a gRPC server
bound to 127.0.0.1 only; ``viewer_url`` gives the address), ``connect`` (stream to
a running viewer at ``url``, default ``rerun+http://127.0.0.1:9876/proxy``). A
viewer that cannot be reached (``connect`` probes the port first, 0.5 s) leaves
the file sink working; the problem is in ``errors``.

``close`` flushes (waiting at most ``timeout_s`` for a slow viewer), then
rewrites flight.rrd with its chunks merged (about 4x smaller; through a
temporary file, so the streamed file survives if that fails).

Cost, measured on the 2-core CI machine at 120 Hz: ~15 us per ``log_tick`` in the
caller; ~0.2 ms per tick amortised in the writer thread (about 2.5 % of one core).
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import socket
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike

ViewerMode = Literal["none", "spawn", "serve", "connect"]
VIEWER_MODES: tuple[str, ...] = ("none", "spawn", "serve", "connect")
CHANNELS: tuple[str, ...] = ("z", "yaw", "x", "y")
SERIES: tuple[str, ...] = ("ref", "actual", "error", "cmd")
DEFAULT_PORT = 9876
MAX_FAILURES = 5
_PORT_RE = re.compile(r"^rerun(\+https?)?://[^/:]+:(\d+)(/.*)?$")


class _Pose(Protocol):
    """What :meth:`RerunLog.log_tick` reads from a pose (a :class:`gcs.fusion.FusedPose`)."""

    @property
    def pos_enu_m(self) -> Any: ...
    @property
    def quat_enu_xyzw(self) -> Any: ...
    @property
    def yaw_rad(self) -> float: ...


class _Ref(Protocol):
    """What :meth:`RerunLog.log_tick` reads from a reference (a :class:`gcs.trajectories.RefSample`)."""

    @property
    def pos_enu_m(self) -> Any: ...
    @property
    def yaw_rad(self) -> float: ...


@dataclass(slots=True)
class _Tick:
    t_s: float
    wall_ns: int
    values: tuple[float, ...]  # CHANNELS x SERIES, channel-major
    pos: tuple[float, float, float] | None
    quat: tuple[float, float, float, float] | None
    scalars: Mapping[str, float] | None


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _scalar_field(entity: str) -> Any:
    import pyarrow as pa

    return pa.field(f"{entity}:Scalars:scalars", pa.list_(pa.float64()), metadata={
        "rerun:entity_path": entity,
        "rerun:archetype": "rerun.archetypes.Scalars",
        "rerun:component": "Scalars:scalars",
        "rerun:component_type": "rerun.components.Scalar",
    })


def _host_port(url: str) -> tuple[str, int]:
    m = re.match(r"^rerun(?:\+https?)?://([^/:]+):(\d+)", url)
    return (m.group(1), int(m.group(2))) if m else ("127.0.0.1", DEFAULT_PORT)


def _port_of(url: str | None) -> int:
    if url:
        m = _PORT_RE.match(url)
        if m:
            return int(m.group(2))
    return DEFAULT_PORT


class RerunLog:
    """The Rerun side of one flight. See the module docstring.

    ``RerunLog(path, mode=..., url=..., application_id=..., recording_id=...)``
    does no I/O; :meth:`open` creates the stream, the file sink at ``path`` and the
    viewer sink. Calls made before ``open`` or after ``close`` are dropped and
    counted in ``dropped``. ``FlightRecorder.open`` opens a RerunLog it is given
    and ``FlightRecorder.close`` closes it.
    """

    def __init__(
        self,
        path: Path,
        *,
        mode: ViewerMode = "none",
        url: str | None = None,
        application_id: str = "hodfc-gcs",
        recording_id: str | None = None,
        batch_s: float = 0.1,
        path_rate_hz: float = 10.0,
        path_log_s: float = 0.5,
        max_path_points: int = 2000,
        compact_on_close: bool = True,
    ) -> None:
        if mode not in VIEWER_MODES:
            raise ValueError(f"viewer mode {mode!r} must be one of {', '.join(VIEWER_MODES)}")
        self.path = Path(path)
        self.mode = mode
        self.url = url
        self.application_id = application_id
        self.recording_id = recording_id
        self.batch_s = batch_s
        self.path_rate_hz = path_rate_hz
        self.path_log_s = path_log_s
        self.compact_on_close = compact_on_close
        self.max_path_points = max(2, max_path_points)
        #: Time the writer thread spent in Rerun calls, s (the background cost of logging).
        self.write_s = 0.0
        #: The address a viewer can open (serve/spawn/connect), once open.
        self.viewer_url: str | None = None
        self.errors: list[str] = []
        self.failures = 0
        self.dropped = 0
        self.ticks_logged = 0
        self.enabled = False
        self._rec: Any = None
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._ticks: list[_Tick] = []
        self._events: list[tuple[float, int, str, str]] = []
        self._static: list[tuple[str, Any]] = []
        self._stop = False
        self._thread: threading.Thread | None = None
        self._consecutive_failures = 0
        self._path_pts: list[tuple[float, float, float]] = []
        self._path_next_t = -math.inf
        self._path_dt = 1.0 / path_rate_hz if path_rate_hz > 0 else 0.0
        self._path_dirty = False
        self._path_logged_t = -math.inf
        self._path_last: _Tick | None = None
        self._base_fields: list[Any] | None = None

    # --- lifecycle ---------------------------------------------------------------

    def open(self) -> None:
        """Create the recording stream and its sinks; start the writer thread. Never raises."""
        if self._rec is not None:
            return
        try:
            import rerun as rr

            self.path.parent.mkdir(parents=True, exist_ok=True)
            rec = rr.RecordingStream(self.application_id, recording_id=self.recording_id)
            sinks: list[Any] = [rr.FileSink(str(self.path))]
            viewer_sink = self._viewer_sink(rr, rec)
            if viewer_sink is not None:
                sinks.append(viewer_sink)
            try:
                rec.set_sinks(*sinks)
            except Exception as exc:
                self._error(f"viewer sink ({self.mode}) failed, recording to the file only: {exc}")
                rec.set_sinks(sinks[0])
            self._rec = rec
        except Exception as exc:
            self._error(f"cannot open the Rerun recording {self.path}: {exc}")
            return
        self.enabled = True
        self._thread = threading.Thread(target=self._run, name="rerun-log", daemon=True)
        self._thread.start()

    def _viewer_sink(self, rr: Any, rec: Any) -> Any:
        if self.mode == "none":
            return None
        try:
            if self.mode == "serve":
                sink = rr.GrpcServerSink(bind_ip="127.0.0.1", port=_port_of(self.url))
                self.viewer_url = str(sink.uri)
                return sink
            if self.mode == "spawn":
                port = _port_of(self.url)
                rec.spawn(port=port, connect=False)
                self.viewer_url = f"rerun+http://127.0.0.1:{port}/proxy"
                return rr.GrpcSink(self.viewer_url)
            self.viewer_url = self.url or f"rerun+http://127.0.0.1:{DEFAULT_PORT}/proxy"
            # Rerun's gRPC client would block set_sinks for 5 s and then log errors for the
            # rest of the flight; a quick TCP probe turns a missing viewer into one clear message.
            host, port = _host_port(self.viewer_url)
            try:
                socket.create_connection((host, port), timeout=0.5).close()
            except OSError as exc:
                self._error(f"no Rerun viewer at {self.viewer_url} ({exc.strerror or exc}); "
                            "recording to the file only")
                return None
            return rr.GrpcSink(self.viewer_url)
        except Exception as exc:
            self._error(f"viewer ({self.mode}) unavailable, recording to the file only: {exc}")
            return None

    def close(self, timeout_s: float = 3.0) -> None:
        """Write out everything queued, flush and close the file. Idempotent; never raises."""
        thread = self._thread
        with self._wake:
            self._stop = True
            self._wake.notify_all()
        if thread is not None:
            thread.join(timeout_s)
            if thread.is_alive():
                self._error(f"the Rerun writer did not finish within {timeout_s} s")
        self._thread = None
        rec, self._rec = self._rec, None
        self.enabled = False
        if rec is not None:
            try:
                rec.flush(timeout_sec=timeout_s)
                recording_id = str(rec.get_recording_id())
                rec.disconnect()
            except Exception as exc:
                self._error(f"closing the Rerun recording failed: {exc}")
                return
            if self.compact_on_close:
                self._compact(recording_id)

    def _compact(self, recording_id: str) -> None:
        """Merge the many small per-batch chunks (about 4x smaller file, faster to open).

        Written to a temporary file and moved over flight.rrd, so the streamed file
        stays intact if this fails. Skipped when the file holds a blueprint (it would be lost).
        """
        tmp = self.path.with_name(f".{self.path.name}.compact")
        try:
            from rerun.chunk import OptimizationProfile, RrdReader

            reader = RrdReader(self.path)
            if reader.blueprints():
                return
            store = reader.store().stream().collect(optimize=OptimizationProfile.LIVE)
            store.write_rrd(tmp, application_id=self.application_id, recording_id=recording_id)
            os.replace(tmp, self.path)
        except Exception as exc:
            self._error(f"compacting {self.path} failed (the streamed file is kept): {exc}")
            with contextlib.suppress(OSError):
                tmp.unlink()

    def __enter__(self) -> RerunLog:
        self.open()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # --- what the flight logs ------------------------------------------------------

    def log_tick(
        self,
        t_s: float,
        pose: _Pose | None,
        ref: _Ref,
        u: Mapping[str, float],
        *,
        scalars: Mapping[str, float] | None = None,
    ) -> None:
        """One control tick at ``t_s`` (s since the trajectory started).

        ``pose``: the fused pose used (``None``: no pose this tick; actual/error are
        NaN and the vehicle is not moved); ``ref``: the reference sample; ``u``: the
        applied command by channel (``"x"``, ``"y"``, ``"z"`` m/s ENU, ``"yaw"`` rad/s;
        missing channels are NaN); ``scalars``: extra values logged under
        ``telemetry/<name>`` (e.g. ``latency_ms``). Costs a few microseconds; never raises.
        """
        try:
            if pose is not None:
                p = np.asarray(pose.pos_enu_m, dtype=np.float64)
                q = np.asarray(pose.quat_enu_xyzw, dtype=np.float64)
                actual = {"x": float(p[0]), "y": float(p[1]), "z": float(p[2]), "yaw": float(pose.yaw_rad)}
                pos: tuple[float, float, float] | None = (float(p[0]), float(p[1]), float(p[2]))
                quat: tuple[float, float, float, float] | None = (float(q[0]), float(q[1]), float(q[2]),
                                                                  float(q[3]))
            else:
                actual = dict.fromkeys(CHANNELS, math.nan)
                pos = quat = None
            rp = ref.pos_enu_m
            refs = {"x": float(rp[0]), "y": float(rp[1]), "z": float(rp[2]), "yaw": float(ref.yaw_rad)}
            values: list[float] = []
            for ch in CHANNELS:
                err = refs[ch] - actual[ch]
                if ch == "yaw":
                    err = _wrap(err)
                values += (refs[ch], actual[ch], err, float(u.get(ch, math.nan)))
            tick = _Tick(float(t_s), time.time_ns(), tuple(values), pos, quat,
                         dict(scalars) if scalars else None)
        except Exception as exc:
            self._error(f"log_tick: bad input: {exc}")
            return
        with self._lock:
            if not self.enabled:
                self.dropped += 1
                return
            self._ticks.append(tick)

    def log_reference_path(self, points_enu_m: ArrayLike) -> None:
        """The full planned path, (N, 3) ENU m, as a static line strip. Never raises."""
        try:
            pts = np.asarray(points_enu_m, dtype=np.float32).reshape(-1, 3)
        except Exception as exc:
            self._error(f"log_reference_path: bad input: {exc}")
            return
        self._queue_static("world/path/reference", ("strip", pts))

    def log_event(self, t_s: float, kind: str, text: str) -> None:
        """A TextLog under ``events`` at ``t_s`` ("kind: text"; failsafe/error kinds as WARN/ERROR)."""
        with self._lock:
            if not self.enabled:
                self.dropped += 1
                return
            self._events.append((float(t_s), time.time_ns(), str(kind), str(text)))

    def _queue_static(self, entity: str, item: Any) -> None:
        with self._lock:
            if not self.enabled:
                self.dropped += 1
                return
            self._static.append((entity, item))

    # --- the writer thread ------------------------------------------------------------

    def _run(self) -> None:
        while True:
            with self._wake:
                if not self._stop:
                    self._wake.wait(self.batch_s)
                ticks, self._ticks = self._ticks, []
                events, self._events = self._events, []
                static, self._static = self._static, []
                stop = self._stop
            if self.enabled and (ticks or events or static or (stop and self._path_dirty)):
                started = time.perf_counter()
                self._write(ticks, events, static, final=stop)
                self.write_s += time.perf_counter() - started
            if stop:
                return

    def _write(self, ticks: list[_Tick], events: list[tuple[float, int, str, str]],
               static: list[tuple[str, Any]], final: bool = False) -> None:
        import rerun as rr

        rec = self._rec
        try:
            for entity, (_kind, pts) in static:
                rec.log(entity, rr.LineStrips3D([pts]), static=True)
            if ticks:
                self._write_ticks(rr, rec, ticks)
            if final:
                self._log_path(rr, rec)
            for t_s, wall_ns, kind, text in events:
                rec.set_time("flight_time", duration=t_s)
                rec.set_time("wall_time", timestamp=np.datetime64(wall_ns, "ns"))
                level = "ERROR" if kind in ("error", "abort") else "WARN" if kind in ("failsafe", "warning") else "INFO"
                rec.log("events", rr.TextLog(f"{kind}: {text}", level=level))
            self._consecutive_failures = 0
        except Exception as exc:
            self.failures += 1
            self._consecutive_failures += 1
            self._error(f"Rerun write failed: {type(exc).__name__}: {exc}")
            if self._consecutive_failures >= MAX_FAILURES:
                self._error(f"Rerun logging disabled after {MAX_FAILURES} failures in a row")
                with self._lock:
                    self.enabled = False

    def _write_ticks(self, rr: Any, rec: Any, ticks: list[_Tick]) -> None:
        import pyarrow as pa

        n = len(ticks)
        t_ns = np.fromiter((round(k.t_s * 1e9) for k in ticks), dtype=np.int64, count=n)
        wall = np.fromiter((k.wall_ns for k in ticks), dtype=np.int64, count=n)
        vals = np.array([k.values for k in ticks], dtype=np.float64).T  # (16, n)
        offsets = pa.array(np.arange(n + 1, dtype=np.int32))
        if self._base_fields is None:
            self._base_fields = [pa.field("flight_time", pa.duration("ns")), pa.field("wall_time", pa.timestamp("ns"))]
            self._base_fields += [_scalar_field(f"/channels/{ch}/{s}") for ch in CHANNELS for s in SERIES]
        fields = list(self._base_fields)
        arrays: list[Any] = [pa.array(t_ns, pa.duration("ns")), pa.array(wall, pa.timestamp("ns"))]
        arrays += [pa.ListArray.from_arrays(offsets, pa.array(row)) for row in vals]
        extra_names = sorted({name for k in ticks if k.scalars for name in k.scalars})
        for name in extra_names:
            fields.append(_scalar_field(f"/telemetry/{name}"))
            col = np.array([float(k.scalars.get(name, math.nan)) if k.scalars else math.nan for k in ticks])
            arrays.append(pa.ListArray.from_arrays(offsets, pa.array(col)))
        rec.send_record_batch(pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields)),
                              index=["flight_time", "wall_time"])
        self.ticks_logged += n

        posed = [k for k in ticks if k.pos is not None and k.quat is not None]
        if posed:
            rec.send_columns(
                "world/vehicle",
                indexes=[rr.TimeColumn("flight_time", duration=[k.t_s for k in posed]),
                         rr.TimeColumn("wall_time", timestamp=np.array([k.wall_ns for k in posed],
                                                                      dtype="datetime64[ns]"))],
                columns=rr.Transform3D.columns(translation=[k.pos for k in posed],
                                               quaternion=[k.quat for k in posed]),
            )
            for k in posed:
                if k.t_s >= self._path_next_t and k.pos is not None:
                    self._path_pts.append(k.pos)
                    self._path_next_t = k.t_s + self._path_dt
                    self._path_dirty = True
            if len(self._path_pts) > self.max_path_points:
                self._path_pts = self._path_pts[::2]
                self._path_dt *= 2.0
            self._path_last = posed[-1]
            if self._path_last.t_s - self._path_logged_t >= self.path_log_s:
                self._log_path(rr, rec)

    def _log_path(self, rr: Any, rec: Any) -> None:
        last = self._path_last
        if not self._path_dirty or last is None:
            return
        self._path_logged_t = last.t_s
        rec.set_time("flight_time", duration=last.t_s)
        rec.set_time("wall_time", timestamp=np.datetime64(last.wall_ns, "ns"))
        rec.log("world/path/actual", rr.LineStrips3D([np.array(self._path_pts, dtype=np.float32)]))
        self._path_dirty = False

    def _error(self, msg: str) -> None:
        with self._lock:
            if len(self.errors) < 100:
                self.errors.append(msg)
