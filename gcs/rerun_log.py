"""The flight's Rerun stream: always saved to ``flight.rrd``, optionally shown live.

One :class:`RerunLog` per flight, on its own ``rerun.RecordingStream`` (never the
global one). It never raises into the caller: the public methods only queue
data; a background thread builds Arrow batches and hands them to Rerun every
``batch_s`` (0.1 s), which keeps the control loop's cost per tick to a few
microseconds (Rerun's per-call overhead is ~0.1 ms, too much for 16 series at
120 Hz). Failures are caught, counted (``failures``, ``errors``) and after
:data:`MAX_FAILURES` in a row the log disables itself. The queues are bounded
(:data:`MAX_QUEUED`): if the writer falls behind (a stalled viewer), new data is
dropped and counted in ``dropped`` rather than growing memory without end.

The entity layout, the series styles and the blueprint are documented in
:mod:`gcs.dashboard`; the blueprint is sent on the stream at :meth:`RerunLog.open`, so the live
viewer and the saved file open on the same layout.

What the flight loop calls (all thread-safe, never raising, a few microseconds each):

* :meth:`RerunLog.log_tick` — once per control tick: reference, pose and command (``channels/...``,
  ``world/vehicle``, the flown path);
* :meth:`RerunLog.log_health` — at ~10 Hz: ``gcs.fusion.Fusion.health(now)`` (``health/<source>/...``);
* :meth:`RerunLog.log_loop` — per tick: latency and the overrun count (``loop/...``);
* :meth:`RerunLog.log_event` — connection, modes, arming, take-off, disturbances, failsafes, landing;
* :meth:`RerunLog.log_reference_path`, :meth:`RerunLog.log_geofence` — once, before the flight.

Timelines: ``flight_time`` (duration, s since the trajectory started: the
``t_s`` passed in) and ``wall_time`` (timestamp, when the call was made).

Fleets (issue 8): ``entity_prefix="vehicles/<name>"`` puts every entity this log writes under
``/vehicles/<name>/...`` (the single-vehicle layout one level down; ``""`` is the layout at the root),
names the series after the vehicle ("z drone1 hodfc") and colours them by
:func:`gcs.dashboard.vehicle_color`. A fleet's logs share one ``recording_id`` (the fleet folder's
name) and ``application_id`` and pass ``blueprint=gcs.dashboard.fleet_blueprint(names)`` (``None``:
the single-vehicle :func:`gcs.dashboard.make_blueprint`), so a viewer opening all the vehicles'
flight.rrd files, or receiving all their streams, shows ONE recording.

Memory: the streamed flight.rrd has no RRD footer (:func:`streaming_file_sink`; Rerun would keep the
footer's per-chunk manifest in memory for the whole flight); the compaction at ``close`` writes one.
A file without a footer (a flight still running, or killed) reads with ``read_rrd(path).stream()``.

Viewer modes: ``none`` (file only), ``spawn`` (start a native viewer on the
URL's port, default 9876, and stream to it), ``serve`` (host a gRPC server
bound to 127.0.0.1 only, ``viewer_url`` its address, plus the web viewer for a
browser, also on 127.0.0.1 only: ``web_url`` is the page to open; the web viewer
is a child process, stopped by ``close``), ``connect`` (stream to
a running viewer at ``url``, default ``rerun+http://127.0.0.1:9876/proxy``). A
viewer that cannot be reached (``connect`` probes the port first, 0.5 s) leaves
the file sink working; the problem is in ``errors``.

``close`` flushes (waiting at most ``timeout_s`` for a slow viewer), then
rewrites flight.rrd with its chunks merged (about 4x smaller; ``rerun rrd optimize`` in a child
process, so the recording's passage through memory does not stay in the station's heap; through a
temporary file, so the streamed file survives if that fails), blueprint and footer included.

Cost, measured on the 2-core CI machine at 120 Hz: in a lockstep circle flight (``gcs fly`` writes
the figures to metrics.json, ``rerun``) ~20 us per tick in the loop and ~0.09 ms per tick amortised
in the writer thread (about 1 % of one core); fed synthetically with ticks paced like the loop's,
~30 us in the caller (log_tick ~25 us, log_loop ~4 us, log_health every 12th tick ~1.5 us per tick)
and ~0.15 ms in the writer. tests/test_dashboard.py prints the figures of an unpaced burst (higher:
the caller then competes with the writer for the GIL).
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike

from gcs import dashboard

ViewerMode = Literal["none", "spawn", "serve", "connect"]
VIEWER_MODES: tuple[str, ...] = ("none", "spawn", "serve", "connect")
CHANNELS: tuple[str, ...] = dashboard.CHANNELS
SERIES: tuple[str, ...] = ("ref", "actual", "error", "cmd")
DEFAULT_PORT = 9876
MAX_FAILURES = 5
#: ``serve``: history the gRPC server keeps for late-joining viewers (oldest dropped beyond it).
SERVER_MEMORY_LIMIT = "128MiB"
#: The compaction child's deadline, s, plus 1 s per MB of the streamed file.
COMPACT_TIMEOUT_S = 60.0
#: Items each queue may hold before new ones are dropped (about 80 s of ticks at 120 Hz).
MAX_QUEUED = 10_000
#: Event kinds shown as warnings / errors in the viewer's event log.
WARN_KINDS = frozenset({"failsafe", "warning", "disturbance"})
ERROR_KINDS = frozenset({"error", "abort"})
#: The airframe drawn at world/vehicle: half sizes of its body box (m) and the heading arrow length (m).
BODY_HALF_SIZE_M = (0.12, 0.12, 0.03)
HEADING_ARROW_M = 0.35
_PORT_RE = re.compile(r"^rerun(\+https?)?://[^/:]+:(\d+)(/.*)?$")
_PREFIX_RE = re.compile(r"^[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*$")


class _PrefixedStream:
    """A ``rerun.RecordingStream`` whose ``log`` and ``send_columns`` put every entity under ``root``
    (``/vehicles/<name>``): a fleet vehicle's RerunLog, and the style helpers it calls, write the
    single-vehicle layout one level down. Everything else goes to the stream unchanged."""

    def __init__(self, rec: Any, root: str) -> None:
        self._rec = rec
        self._root = root

    def _path(self, entity: str) -> str:
        return f"{self._root}/{entity.lstrip('/')}"

    def log(self, entity: str, *args: Any, **kwargs: Any) -> None:
        self._rec.log(self._path(entity), *args, **kwargs)

    def send_columns(self, entity: str, *args: Any, **kwargs: Any) -> None:
        self._rec.send_columns(self._path(entity), *args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._rec, name)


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


class _Health(Protocol):
    """What :meth:`RerunLog.log_health` reads from a source's health (a :class:`gcs.fusion.SourceHealth`)."""

    @property
    def name(self) -> str: ...
    @property
    def rate_hz(self) -> float: ...
    @property
    def age_s(self) -> float: ...
    @property
    def rejected(self) -> Mapping[str, int]: ...


@dataclass(slots=True)
class _Tick:
    t_s: float
    wall_ns: int
    values: tuple[float, ...]  # CHANNELS x SERIES, channel-major
    pos: tuple[float, float, float] | None
    quat: tuple[float, float, float, float] | None
    ref_pos: tuple[float, float, float]
    scalars: Mapping[str, float] | None


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _component_field(entity: str, archetype: str, field: str, component_type: str, value_type: Any) -> Any:
    import pyarrow as pa

    return pa.field(f"{entity}:{archetype}:{field}", pa.list_(value_type), metadata={
        "rerun:entity_path": entity,
        "rerun:archetype": f"rerun.archetypes.{archetype}",
        "rerun:component": f"{archetype}:{field}",
        "rerun:component_type": f"rerun.components.{component_type}",
    })


def _scalar_field(entity: str) -> Any:
    import pyarrow as pa

    return _component_field(entity, "Scalars", "scalars", "Scalar", pa.float64())


def _rgba(rgb: tuple[int, int, int]) -> int:
    return (rgb[0] << 24) | (rgb[1] << 16) | (rgb[2] << 8) | 0xFF


def streaming_file_sink(path: Path) -> Any:
    """The flight's ``rerun.FileSink``: without an RRD footer. Rerun keeps the footer's manifest (about
    450 B of metadata per chunk, some 20 chunks per 0.1 s batch) in memory until the sink closes, which
    grew a flight's memory by ~0.3 MiB per second without bound; :meth:`RerunLog.close` writes the
    compacted file with its footer. (Rerun logs one warning line that the stream has no manifest.)"""
    import rerun as rr

    return rr.FileSink(str(path), write_footer=False)


def read_rrd(path: Path) -> Any:
    """A ``rerun.chunk.RrdReader`` of ``path`` without the warning Rerun gives for a file without a
    footer (a flight still streaming, or killed: the footer is only written by the compaction at
    ``close``). Read such a file with ``.stream()``; ``.store()`` needs the footer."""
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*no footer.*")
        return RrdReader(path)


def _host_port(url: str) -> tuple[str, int]:
    m = re.match(r"^rerun(?:\+https?)?://([^/:]+):(\d+)", url)
    return (m.group(1), int(m.group(2))) if m else ("127.0.0.1", DEFAULT_PORT)


def _port_of(url: str | None) -> int:
    if url:
        m = _PORT_RE.match(url)
        if m:
            return int(m.group(2))
    return DEFAULT_PORT


def viewer_executable() -> str | None:
    """The ``rerun`` binary shipped with rerun-sdk (not its Python wrapper, so that stopping the
    process stops the viewer), else ``rerun`` on the PATH; ``None`` if there is neither."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin:
        exe = Path(spec.origin).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if exe.is_file():
            return str(exe)
    return shutil.which("rerun")


def web_viewer_url(web_port: int, grpc_port: int, *, renderer: str | None = None) -> str:
    """The page of a web viewer hosted on 127.0.0.1:``web_port`` that opens the gRPC server on ``grpc_port``."""
    src = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
    return f"http://127.0.0.1:{web_port}/?url={src}" + (f"&renderer={renderer}" if renderer else "")


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _finite3(v: Any) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{a.tolist()} is not three finite numbers")
    return float(a[0]), float(a[1]), float(a[2])


class RerunLog:
    """The Rerun side of one flight. See the module docstring.

    ``RerunLog(path, mode=..., url=..., application_id=..., recording_id=..., controller=...,
    sources=..., recording_name=...)`` does no I/O; :meth:`open` creates the stream, the file sink
    at ``path`` and the viewer sink, and sends the blueprint and the series styles. ``controller``
    picks the flight's colour and series names (:mod:`gcs.dashboard`); ``sources`` are the mocap
    sources' names for the health views; ``recording_name`` is what the viewer lists the recording
    as. Calls made before ``open`` or after ``close`` are dropped and counted in ``dropped``.
    ``FlightRecorder.open`` opens a RerunLog it is given and ``FlightRecorder.close`` closes it.
    """

    def __init__(
        self,
        path: Path,
        *,
        mode: ViewerMode = "none",
        url: str | None = None,
        application_id: str = "hodfc-gcs",
        recording_id: str | None = None,
        controller: str | None = None,
        sources: Sequence[str] = (),
        recording_name: str | None = None,
        web_port: int | None = None,
        entity_prefix: str = "",
        blueprint: Any = None,
        batch_s: float = 0.1,
        path_rate_hz: float = 10.0,
        path_log_s: float = 0.5,
        max_path_points: int = 2000,
        compact_on_close: bool = True,
    ) -> None:
        if mode not in VIEWER_MODES:
            raise ValueError(f"viewer mode {mode!r} must be one of {', '.join(VIEWER_MODES)}")
        prefix = str(entity_prefix).strip("/")
        if prefix and not _PREFIX_RE.match(prefix):
            raise ValueError(f"entity_prefix {entity_prefix!r} must be entity-path parts of letters, digits, "
                             "'_' and '-' separated by '/' (e.g. 'vehicles/drone1')")
        self.path = Path(path)
        #: Where this log's entities go: "" (the single-vehicle layout at the root) or e.g.
        #: ``vehicles/drone1`` (a fleet: every entity under ``/vehicles/drone1/...``).
        self.entity_prefix = prefix
        self._root = f"/{prefix}" if prefix else ""
        # A fleet vehicle's series are named and coloured for the vehicle (its last path part).
        self.label: str | None = None
        self.color: dashboard.Rgb | None = None
        if prefix:
            name = prefix.rsplit("/", 1)[-1]
            self.label = f"{name} {controller}" if controller else name
            self.color = dashboard.vehicle_color(name)
        self.mode = mode
        self.url = url
        self.application_id = application_id
        self.recording_id = recording_id
        self.controller = controller
        self.sources = tuple(sources)
        self.recording_name = recording_name
        self.web_port = web_port
        self.batch_s = batch_s
        self.path_rate_hz = path_rate_hz
        self.path_log_s = path_log_s
        self.compact_on_close = compact_on_close
        self.max_path_points = max(2, max_path_points)
        #: Time the writer thread spent in Rerun calls, s (the background cost of logging).
        self.write_s = 0.0
        #: The address a viewer can open (serve/spawn/connect), once open.
        self.viewer_url: str | None = None
        #: ``serve``: the page a browser opens (the web viewer on 127.0.0.1), once open.
        self.web_url: str | None = None
        self._web_viewer: subprocess.Popen[bytes] | None = None
        self.errors: list[str] = []
        self.failures = 0
        self.dropped = 0
        self.ticks_logged = 0
        self.enabled = False
        self._rec: Any = None
        self._blueprint: Any = blueprint
        self._out: Any = None  # the stream the writer logs to (prefixed in a fleet)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._ticks: list[_Tick] = []
        self._events: list[tuple[float, int, str, str]] = []
        self._series: list[tuple[str, float, int, float]] = []  # entity, t_s, wall_ns, value
        self._static: list[tuple[str, Any]] = []
        self._stop = False
        self._thread: threading.Thread | None = None
        self._consecutive_failures = 0
        self._path_pts: list[tuple[float, float, float]] = []
        self._path_next_t = -math.inf
        self._path_dt = 1.0 / path_rate_hz if path_rate_hz > 0 else 0.0
        self._ref_next_t = -math.inf
        self._path_dirty = False
        self._path_logged_t = -math.inf
        self._path_last: _Tick | None = None
        self._base_fields: list[Any] | None = None
        self._health_parts: dict[str, str] = {}
        self._styled = False

    # --- lifecycle ---------------------------------------------------------------

    def open(self) -> None:
        """Create the recording stream and its sinks, send the blueprint and styles, start the writer.
        Never raises."""
        if self._rec is not None:
            return
        try:
            import rerun as rr

            self.path.parent.mkdir(parents=True, exist_ok=True)
            rec = rr.RecordingStream(self.application_id, recording_id=self.recording_id)
            sinks: list[Any] = [streaming_file_sink(self.path)]
            viewer_sink = self._viewer_sink(rr, rec)
            if viewer_sink is not None:
                sinks.append(viewer_sink)
            try:
                rec.set_sinks(*sinks)
            except Exception as exc:
                self._error(f"viewer sink ({self.mode}) failed, recording to the file only: {exc}")
                rec.set_sinks(sinks[0])
            self._rec = rec
            self._out = _PrefixedStream(rec, self._root) if self._root else rec
        except Exception as exc:
            self._error(f"cannot open the Rerun recording {self.path}: {exc}")
            return
        try:
            if self._blueprint is None:
                self._blueprint = dashboard.make_blueprint(self.sources)
            self._rec.send_blueprint(self._blueprint)
            if self.recording_name:
                self._rec.send_recording_name(self.recording_name)
            log_styles(self._out, self.controller, self.color, label=self.label)
        except Exception as exc:  # the data still records without a layout
            self._error(f"the dashboard blueprint or styles could not be sent: {exc}")
        self.enabled = True
        self._thread = threading.Thread(target=self._run, name="rerun-log", daemon=True)
        self._thread.start()

    def _viewer_sink(self, rr: Any, rec: Any) -> Any:
        if self.mode == "none":
            return None
        try:
            if self.mode == "serve":
                port = _port_of(self.url)
                # The server keeps the stream for viewers that join late; bounded so that a long
                # flight does not grow the station's memory by that history (Rerun's default is 1 GiB).
                sink = rr.GrpcServerSink(bind_ip="127.0.0.1", port=port, server_memory_limit=SERVER_MEMORY_LIMIT)
                self.viewer_url = str(sink.uri)
                self._start_web_viewer(port)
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

    def _start_web_viewer(self, grpc_port: int) -> None:
        """Host the web viewer's page for a browser (a ``rerun --serve-web`` child bound to 127.0.0.1:
        rerun's in-process web host cannot be bound to loopback only)."""
        exe = viewer_executable()
        if exe is None:
            self._error("no rerun binary to host the web viewer; connect a viewer to " + str(self.viewer_url))
            return
        port = self.web_port or _free_tcp_port()
        try:
            self._web_viewer = subprocess.Popen(
                [exe, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(port),
                 f"rerun+http://127.0.0.1:{grpc_port}/proxy"],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True)
        except OSError as exc:
            self._error(f"cannot start the web viewer ({exe}): {exc}")
            return
        self.web_url = web_viewer_url(port, grpc_port)

    def _stop_web_viewer(self) -> None:
        proc, self._web_viewer = self._web_viewer, None
        if proc is None or proc.poll() is not None:
            return
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(5.0)
        except (OSError, subprocess.TimeoutExpired):
            with contextlib.suppress(OSError):
                os.killpg(proc.pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(5.0)

    def close(self, timeout_s: float = 3.0) -> None:
        """Write out everything queued, flush and close the file; stop the web viewer (``serve``).
        Idempotent; never raises."""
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
        self._stop_web_viewer()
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
        """Merge the many small per-batch chunks (about 4x smaller file, faster to open) and give the file
        its RRD footer.

        Done by ``rerun rrd optimize`` in a child process (the rerun-sdk's binary): the whole recording
        passes through memory, ~100 MiB after ten minutes of flight, which would otherwise stay in the
        station's own heap after the flight. Without the binary, in this process. Written to a temporary
        file and moved over flight.rrd, so the streamed file stays intact if this fails.
        """
        tmp = self.path.with_name(f".{self.path.name}.compact")
        try:
            exe = viewer_executable()
            if exe is not None:
                self._compact_in_child(exe, tmp)
            else:
                self._compact_here(recording_id, tmp)
            os.replace(tmp, self.path)
        except Exception as exc:
            self._error(f"compacting {self.path} failed (the streamed file is kept): {exc}")
            with contextlib.suppress(OSError):
                tmp.unlink()

    def _compact_in_child(self, exe: str, tmp: Path) -> None:
        # A deadline that grows with the file (about 1 s per MB streamed on a busy 2-core machine).
        timeout_s = COMPACT_TIMEOUT_S + self.path.stat().st_size / 1e6
        proc = subprocess.run([exe, "rrd", "optimize", "--profile", "live", str(self.path), "-o", str(tmp)],
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              timeout=timeout_s, check=False)
        if proc.returncode != 0 or not tmp.is_file():
            last = (proc.stderr or b"").decode("utf-8", "replace").strip().splitlines()[-1:]
            raise RuntimeError(f"rerun rrd optimize exited with {proc.returncode}: {' '.join(last)}")

    def _compact_here(self, recording_id: str, tmp: Path) -> None:
        import rerun as rr
        from rerun.chunk import OptimizationProfile

        store = read_rrd(self.path).stream().collect(optimize=OptimizationProfile.LIVE)
        # send_properties=False: the merged store already holds the flight's own properties.
        out = rr.RecordingStream(self.application_id, recording_id=recording_id, send_properties=False)
        try:
            out.set_sinks(rr.FileSink(str(tmp)))
            if self._blueprint is not None:
                out.send_blueprint(self._blueprint)
            out.send_chunks(store)
            out.flush(timeout_sec=10.0)
        finally:
            out.disconnect()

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
        ``telemetry/<name>``. Costs a few microseconds; never raises.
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
            tick = _Tick(float(t_s), time.time_ns(), tuple(values), pos, quat, (refs["x"], refs["y"], refs["z"]),
                         dict(scalars) if scalars else None)
        except Exception as exc:
            self._error(f"log_tick: bad input: {exc}")
            return
        with self._lock:
            if not self.enabled or len(self._ticks) >= MAX_QUEUED:
                self.dropped += 1
                return
            self._ticks.append(tick)

    def log_health(self, t_s: float, health: Sequence[_Health]) -> None:
        """Fusion health per source at ``t_s`` (a list of :class:`gcs.fusion.SourceHealth`; call it at
        about 10 Hz): ``health/<source>/rate_hz`` (Hz), ``age_ms`` (ms; a source never heard from is
        not plotted) and ``rejected`` (all rejections so far). ``<source>`` is the source's name as
        :func:`gcs.dashboard.entity_part` spells it. Never raises."""
        if not self.enabled:
            with self._lock:
                self.dropped += 1
            return
        wall = time.time_ns()
        items: list[tuple[str, float, int, float]] = []
        try:
            for h in health:
                part = self._health_parts.get(h.name)
                if part is None:
                    part = self._health_parts[h.name] = dashboard.entity_part(h.name)
                    self._queue_static(f"health/{part}", ("health_style", (h.name, len(self._health_parts) - 1)))
                base = f"health/{part}"
                items.append((f"{base}/rate_hz", float(t_s), wall, float(h.rate_hz)))
                if math.isfinite(h.age_s):
                    items.append((f"{base}/age_ms", float(t_s), wall, float(h.age_s) * 1000.0))
                items.append((f"{base}/rejected", float(t_s), wall, float(sum(h.rejected.values()))))
        except Exception as exc:
            self._error(f"log_health: bad input: {exc}")
            return
        self._queue_series(items)

    def log_loop(self, t_s: float, latency_ms: float, overruns: int) -> None:
        """The loop at ``t_s``: ``loop/latency_ms`` (newest pose's arrival to setpoint sent, ms; NaN —
        no new pose this tick — is not plotted) and ``loop/overruns`` (count so far). Never raises."""
        wall = time.time_ns()
        try:
            items = [("loop/overruns", float(t_s), wall, float(overruns))]
            if math.isfinite(latency_ms):
                items.append(("loop/latency_ms", float(t_s), wall, float(latency_ms)))
        except (TypeError, ValueError) as exc:
            self._error(f"log_loop: bad input: {exc}")
            return
        self._queue_series(items)

    def log_reference_path(self, points_enu_m: ArrayLike) -> None:
        """The full planned path, (N, 3) ENU m, as a static line strip. Never raises."""
        try:
            pts = np.asarray(points_enu_m, dtype=np.float32).reshape(-1, 3)
        except Exception as exc:
            self._error(f"log_reference_path: bad input: {exc}")
            return
        self._queue_static("world/path/reference", ("strip", pts))

    def log_geofence(self, min_enu_m: ArrayLike, max_enu_m: ArrayLike) -> None:
        """The geofence, an ENU box from ``min_enu_m`` to ``max_enu_m`` (m), as a static wireframe
        box at ``world/geofence``. Never raises."""
        try:
            lo, hi = _finite3(min_enu_m), _finite3(max_enu_m)
            if not all(a < b for a, b in zip(lo, hi, strict=True)):
                raise ValueError(f"min {lo} must be below max {hi} on every axis")
        except Exception as exc:
            self._error(f"log_geofence: bad input: {exc}")
            return
        self._queue_static("world/geofence", ("box", (lo, hi)))

    def log_event(self, t_s: float, kind: str, text: str) -> None:
        """A TextLog under ``events`` at ``t_s``: "kind: text"; kinds in :data:`WARN_KINDS` at level
        WARN, in :data:`ERROR_KINDS` at ERROR, the rest INFO. Never raises."""
        with self._lock:
            if not self.enabled or len(self._events) >= MAX_QUEUED:
                self.dropped += 1
                return
            t = float(t_s) if isinstance(t_s, int | float) and math.isfinite(t_s) else 0.0
            self._events.append((t, time.time_ns(), str(kind), str(text)))

    def _queue_series(self, items: list[tuple[str, float, int, float]]) -> None:
        with self._lock:
            if not self.enabled or len(self._series) >= MAX_QUEUED:
                self.dropped += 1
                return
            self._series.extend(items)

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
                series, self._series = self._series, []
                static, self._static = self._static, []
                stop = self._stop
            if self.enabled and (ticks or events or series or static or (stop and self._path_dirty)):
                started = time.perf_counter()
                self._write(ticks, events, series, static, final=stop)
                self.write_s += time.perf_counter() - started
            if stop:
                return

    def _write(self, ticks: list[_Tick], events: list[tuple[float, int, str, str]],
               series: list[tuple[str, float, int, float]], static: list[tuple[str, Any]],
               final: bool = False) -> None:
        import rerun as rr

        rec = self._out
        try:
            for entity, (kind, data) in static:
                if kind == "strip":
                    rec.log(entity, rr.LineStrips3D([data], radii=0.006, colors=[dashboard.REFERENCE_COLOR]),
                            static=True)
                elif kind == "box":
                    lo, hi = data
                    # radii < 0: line width in UI points, the same near the camera and far from it.
                    rec.log(entity, rr.Boxes3D(mins=[lo], sizes=[[b - a for a, b in zip(lo, hi, strict=True)]],
                                               colors=[dashboard.GEOFENCE_COLOR], radii=-1.0,
                                               fill_mode="MajorWireframe"),
                            static=True)
                elif kind == "health_style":
                    log_health_styles(rec, entity, *data, label=self.label)
            if ticks:
                self._write_ticks(rr, rec, ticks)
            if series:
                self._write_series(rr, rec, series)
            if final:
                self._log_path(rr, rec)
            for t_s, wall_ns, kind, text in events:
                rec.set_time("flight_time", duration=t_s)
                rec.set_time("wall_time", timestamp=np.datetime64(wall_ns, "ns"))
                level = "ERROR" if kind in ERROR_KINDS else "WARN" if kind in WARN_KINDS else "INFO"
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

    @staticmethod
    def _indexes(rr: Any, t_s: Sequence[float], wall_ns: Sequence[int]) -> list[Any]:
        return [rr.TimeColumn("flight_time", duration=np.asarray(t_s, dtype=np.float64)),
                rr.TimeColumn("wall_time", timestamp=np.asarray(wall_ns, dtype="datetime64[ns]"))]

    def _write_series(self, rr: Any, rec: Any, series: list[tuple[str, float, int, float]]) -> None:
        by_entity: dict[str, tuple[list[float], list[int], list[float]]] = {}
        for entity, t_s, wall_ns, value in series:
            ts, ws, vs = by_entity.setdefault(entity, ([], [], []))
            ts.append(t_s)
            ws.append(wall_ns)
            vs.append(value)
        for entity, (ts, ws, vs) in by_entity.items():
            rec.send_columns(entity, indexes=self._indexes(rr, ts, ws),
                             columns=rr.Scalars.columns(scalars=np.asarray(vs, dtype=np.float64)))

    def _write_ticks(self, rr: Any, rec: Any, ticks: list[_Tick]) -> None:
        import pyarrow as pa

        n = len(ticks)
        t_ns = np.fromiter((round(k.t_s * 1e9) for k in ticks), dtype=np.int64, count=n)
        wall = np.fromiter((k.wall_ns for k in ticks), dtype=np.int64, count=n)
        vals = np.array([k.values for k in ticks], dtype=np.float64).T  # (16, n)
        offsets = pa.array(np.arange(n + 1, dtype=np.int32))
        if self._base_fields is None:
            self._base_fields = [pa.field("flight_time", pa.duration("ns")), pa.field("wall_time", pa.timestamp("ns"))]
            self._base_fields += [_scalar_field(f"{self._root}/channels/{ch}/{s}") for ch in CHANNELS
                                  for s in SERIES]
        fields = list(self._base_fields)
        arrays: list[Any] = [pa.array(t_ns, pa.duration("ns")), pa.array(wall, pa.timestamp("ns"))]
        arrays += [pa.ListArray.from_arrays(offsets, pa.array(row)) for row in vals]
        extra_names = sorted({name for k in ticks if k.scalars for name in k.scalars})
        for name in extra_names:
            fields.append(_scalar_field(f"{self._root}/telemetry/{name}"))
            col = np.array([float(k.scalars.get(name, math.nan)) if k.scalars else math.nan for k in ticks])
            arrays.append(pa.ListArray.from_arrays(offsets, pa.array(col)))
        if not self._styled:
            # The series styles ride in the first batch's first row (null in the others) rather than
            # as static rows of their own: each channel entity holds exactly one row per tick.
            self._styled = True
            self._add_styles(pa, fields, arrays, n)
        rec.send_record_batch(pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields)),
                              index=["flight_time", "wall_time"])
        self.ticks_logged += n

        # The reference marker, decimated like the flown path.
        marks = []
        for k in ticks:
            if k.t_s >= self._ref_next_t and all(math.isfinite(c) for c in k.ref_pos):
                marks.append(k)
                self._ref_next_t = k.t_s + self._path_dt
        if marks:
            rec.send_columns("world/reference_point",
                             indexes=self._indexes(rr, [k.t_s for k in marks], [k.wall_ns for k in marks]),
                             columns=rr.Points3D.columns(positions=[k.ref_pos for k in marks]))

        posed = [k for k in ticks if k.pos is not None and k.quat is not None]
        if posed:
            rec.send_columns(
                "world/vehicle",
                indexes=self._indexes(rr, [k.t_s for k in posed], [k.wall_ns for k in posed]),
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
                self._path_last = k
                # Every path_log_s of flight time, however many ticks a batch holds, so that a
                # replay scrubbed to time t shows the path flown until t.
                if k.t_s - self._path_logged_t >= self.path_log_s:
                    self._log_path(rr, rec)

    def _add_styles(self, pa: Any, fields: list[Any], arrays: list[Any], n: int) -> None:
        rgb = self.color or dashboard.controller_color(self.controller)
        pad = [None] * (n - 1)
        for ch in CHANNELS:
            names = dashboard.series_names(ch, self.label or self.controller)
            for s in SERIES:
                entity = f"{self._root}/channels/{ch}/{s}"
                ref = s == "ref"
                color = _rgba(dashboard.REFERENCE_COLOR if ref else rgb)
                width = dashboard.REFERENCE_WIDTH if ref else dashboard.ACTUAL_WIDTH
                for field, ctype, vtype, value in (("colors", "Color", pa.uint32(), color),
                                                   ("names", "Name", pa.string(), names[s]),
                                                   ("widths", "StrokeWidth", pa.float32(), width)):
                    fields.append(_component_field(entity, "SeriesLines", field, ctype, vtype))
                    arrays.append(pa.array([[value], *pad], type=pa.list_(vtype)))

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


def log_styles(rec: Any, controller: str | None, color: dashboard.Rgb | None = None, *,
               suffix: str = "", label: str | None = None, channels: bool = False) -> None:
    """Static styles of one flight's entities (:mod:`gcs.dashboard`): the ENU view coordinates, the
    vehicle's body axes (``world/vehicle/axes``), heading arrow and body box, the colours of the flown
    path and of the reference marker; with ``channels`` also the series names and colours (a live
    flight sends those with its first ticks instead, see :meth:`RerunLog._add_styles`).

    ``color`` overrides the controller's colour; ``suffix`` is a run tag (``gcs replay`` overlays put
    each run's world under ``world/<tag>/`` and its series under ``channels/<ch>/<series>/<tag>``);
    ``label`` replaces the controller in the series names. Raises what Rerun raises (callers catch it).
    """
    import rerun as rr

    rgb = color or dashboard.controller_color(controller)
    who = label or controller
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    if channels:
        for ch in CHANNELS:
            names = dashboard.series_names(ch, who)
            for s in SERIES:
                ref = s == "ref"
                rec.log(f"channels/{ch}/{s}" + (f"/{suffix}" if suffix else ""),
                        rr.SeriesLines(colors=[dashboard.REFERENCE_COLOR if ref else rgb], names=[names[s]],
                                       widths=[dashboard.REFERENCE_WIDTH if ref else dashboard.ACTUAL_WIDTH]),
                        static=True)
    world = f"world/{suffix}/" if suffix else "world/"
    rec.log(f"{world}vehicle/axes", rr.TransformAxes3D(0.25), static=True)
    rec.log(f"{world}vehicle/heading", rr.Arrows3D(vectors=[[HEADING_ARROW_M, 0.0, 0.0]], colors=[rgb],
                                                    radii=0.012), static=True)
    rec.log(f"{world}vehicle/body", rr.Boxes3D(half_sizes=[BODY_HALF_SIZE_M], colors=[rgb], fill_mode="Solid"),
            static=True)
    # Only the colour and width, never the strip itself: static data would hide the temporal strips.
    rec.log(f"{world}path/actual", rr.LineStrips3D.from_fields(colors=[rgb], radii=[0.008]), static=True)
    rec.log(f"{world}reference_point", rr.Points3D.from_fields(colors=[dashboard.REFERENCE_COLOR], radii=[0.03]),
            static=True)
    tag = f"/{suffix}" if suffix else ""
    rec.log(f"loop/latency_ms{tag}", rr.SeriesLines(colors=[rgb], names=[f"latency {who or 'flight'}"]), static=True)
    rec.log(f"loop/overruns{tag}", rr.SeriesLines(colors=[rgb], names=[f"overruns {who or 'flight'}"]), static=True)


def log_health_styles(rec: Any, base: str, name: str, index: int, *, suffix: str = "",
                      label: str | None = None, color: dashboard.Rgb | None = None) -> None:
    """Static names and colours of one source's health lines under ``base`` (``health/<part>``):
    the source's name (plus ``label`` in overlays), the colour of its position in the configuration
    (or ``color``)."""
    import rerun as rr

    rgb = color or dashboard.source_color(index)
    tag = f"/{suffix}" if suffix else ""
    for q, _title in dashboard.HEALTH_SERIES:
        rec.log(f"{base}/{q}{tag}", rr.SeriesLines(colors=[rgb], names=[f"{name} {label}" if label else name]),
                static=True)
