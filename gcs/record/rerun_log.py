"""The flight's Rerun stream: always saved to ``flight.rrd``, optionally shown live.

One :class:`RerunLog` per flight, on its own ``rerun.RecordingStream`` (never the
global one). It never raises into the caller: the public methods only queue
tuples of numbers; a background thread checks them, builds Arrow record batches
with numpy and hands each flush to Rerun in one ``send_chunks`` call every
``batch_s`` (0.1 s), which keeps the control loop's cost per tick to a few
microseconds (one ``rec.log`` is ~0.1 ms, too much for 16 series at 120 Hz).
Malformed input is rejected, counted by call in ``rejected`` and named in
``errors``. Failures are caught, counted (``failures``, ``errors``) and after
:data:`MAX_FAILURES` in a row the log disables itself. The queues are bounded
(:data:`MAX_QUEUED`): if the writer falls behind (a stalled viewer), new data is
dropped and counted in ``dropped`` rather than growing memory without end.

The entity layout, the series styles and the blueprint are documented in
:mod:`gcs.record.dashboard`; the blueprint is sent on the stream at :meth:`RerunLog.open`, so the live
viewer and the saved file open on the same layout.

What the flight loop calls (all thread-safe, never raising, a few microseconds each):

* :meth:`RerunLog.log_tick` — once per control tick: reference, pose and command (``channels/...``,
  ``world/vehicle``, the flown path);
* :meth:`RerunLog.log_health` — at ~10 Hz: ``gcs.core.fusion.Fusion.health(now)`` (``health/<source>/...``);
* :meth:`RerunLog.log_loop` — per tick: latency and the overrun count (``loop/...``), or
  ``log_tick(..., loop=(latency_ms, overruns))``, one call instead of two;
* :meth:`RerunLog.log_event` — connection, modes, arming, take-off, disturbances, failsafes, landing;
* :meth:`RerunLog.log_reference_path`, :meth:`RerunLog.log_geofence` — once, before the flight.

Timelines: ``flight_time`` (duration, s since the trajectory started: the
``t_s`` passed in) and ``wall_time`` (timestamp, when the call was made). An
event's line starts with the flight clock the console and events.jsonl stamp it
with (``log_event(..., clock_s=...)``: ``12.58 s  phase: track -> land``).

Fleets: ``entity_prefix="vehicles/<name>"`` puts every entity this log writes under
``/vehicles/<name>/...`` (the single-vehicle layout one level down; ``""`` is the layout at the root),
names the series after the vehicle ("z drone1 hodfc") and colours them by
:func:`gcs.record.dashboard.vehicle_color`. A fleet's logs share one ``recording_id`` (the fleet folder's
name) and ``application_id`` and pass ``blueprint=gcs.record.dashboard.fleet_blueprint(names)`` (``None``:
the single-vehicle :func:`gcs.record.dashboard.make_blueprint`), so a viewer opening all the vehicles'
flight.rrd files, or receiving all their streams, shows ONE recording.

Memory: the streamed flight.rrd has no RRD footer (:func:`streaming_file_sink`; Rerun would keep the
footer's per-chunk manifest in memory for the whole flight); the compaction at ``close`` writes one.
A file without a footer (a flight still running, or killed) reads with ``read_rrd(path).stream()``.

Viewer modes: ``none`` (file only), ``spawn`` (start a native viewer on the
URL's port, default 9876, and stream to it), ``serve`` (host a gRPC server
bound to 127.0.0.1 only, ``viewer_url`` its address, plus the web viewer for a
browser, also on 127.0.0.1 only: ``web_url`` is the page to open; the web viewer
is a child process, stopped by ``close``), ``connect`` (stream to
a running viewer at ``url``, default ``rerun+http://127.0.0.1:9876/proxy``).
:func:`ensure_viewer` tells before a flight whether the mode can work here (a
display and the ``rerun`` executable for ``spawn``, whose viewer it starts then,
a free port for ``serve``, a viewer that answers for ``connect``); a viewer that
still cannot be reached at ``open`` leaves the file sink working, the problem in
``viewer_problems`` (the recording is whole: ``errors`` are the recording's own).

``close`` flushes (waiting at most ``timeout_s`` for a slow viewer), then
rewrites flight.rrd with its chunks merged (about 4x smaller; ``rerun rrd optimize`` in a child
process, so the recording's passage through memory does not stay in the station's heap; through a
temporary file, so the streamed file survives if that fails), blueprint and footer included.

Cost: the caller's share is a few microseconds a tick (the rows are queued, not logged). The
writer's is set by Rerun's cost per chunk, one per entity and flush (about 26: 16 channel series,
2 loop, 3 per mocap source, vehicle, reference marker, path), in this thread and in Rerun's own,
plus the Python of each flush; so it shrinks with ``batch_s``, hardly with the rows, and a fleet of
many vehicles wants ``batch_s`` near 1 s (the live view then lags by up to a second). ``gcs bench
logging`` measures both (benchmarks/README.md). ``write_s`` is the writer's wall time (GIL waits
included), ``write_cpu_s`` its CPU time.
"""

from __future__ import annotations

import collections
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
import tempfile
import threading
import time
import urllib.parse
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike

from controllers.batch import wrap_pi
from gcs.record import dashboard
from gcs.record.writer_pool import WriterPool
from gcs.wire.errors import EnvironmentProblem
from gcs.wire.ports import free_port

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
    """What :meth:`RerunLog.log_tick` reads from a pose (a :class:`gcs.core.fusion.FusedPose`)."""

    @property
    def pos_enu_m(self) -> Any: ...
    @property
    def quat_enu_xyzw(self) -> Any: ...
    @property
    def yaw_rad(self) -> float: ...


class _Ref(Protocol):
    """What :meth:`RerunLog.log_tick` reads from a reference (a :class:`gcs.core.trajectories.RefSample`)."""

    @property
    def pos_enu_m(self) -> Any: ...
    @property
    def yaw_rad(self) -> float: ...


class _Health(Protocol):
    """What :meth:`RerunLog.log_health` reads from a source's health (a :class:`gcs.core.fusion.SourceHealth`)."""

    @property
    def name(self) -> str: ...
    @property
    def rate_hz(self) -> float: ...
    @property
    def age_s(self) -> float: ...
    @property
    def rejected(self) -> Mapping[str, int]: ...


#: One queued tick (:meth:`RerunLog.log_tick`), a flat tuple of numbers so that the caller builds no
#: array and no dict: flight time s, wall ns since open, reference x y z (ENU m) and yaw (rad), pose
#: x y z yaw, quaternion x y z w (ENU, body FLU -> world), command x y z (m/s) yaw (rad/s).
_ROW_T, _ROW_WALL, _ROW_REF, _ROW_POSE, _ROW_QUAT, _ROW_CMD, _ROW_LEN = 0, 1, 2, 6, 10, 14, 18
#: The tick row's column of each channel of CHANNELS in the (x, y, z, yaw) blocks above.
_CHANNEL_COL = tuple("xyzw".index("w" if ch == "yaw" else ch) for ch in CHANNELS)
#: The column of each channel series (CHANNELS x SERIES, channel-major) in a tick row extended by the
#: four errors (x, y, z, yaw at _ROW_LEN..): ref, actual, error, cmd.
_SERIES_COL = tuple(col for c in _CHANNEL_COL for col in (_ROW_REF + c, _ROW_POSE + c, _ROW_LEN + c, _ROW_CMD + c))
_NO_POSE = (math.nan,) * 8
_INDEX = ["flight_time", "wall_time"]


def _component_field(entity: str, archetype: str, field: str, component_type: str, value_type: Any, *,
                     as_list: bool = True) -> Any:
    """The Arrow field of one component column of ``entity`` in a record batch for
    ``send_record_batch`` (the metadata names the entity, so one batch holds several entities).
    ``as_list=False``: the column holds one plain value per row, which Rerun wraps as a one-element
    list (cheaper to build than a ListArray)."""
    import pyarrow as pa

    return pa.field(f"{entity}:{archetype}:{field}", pa.list_(value_type) if as_list else value_type, metadata={
        "rerun:entity_path": entity,
        "rerun:archetype": f"rerun.archetypes.{archetype}",
        "rerun:component": f"{archetype}:{field}",
        "rerun:component_type": f"rerun.components.{component_type}",
    })


def _scalar_field(entity: str, *, as_list: bool = True) -> Any:
    import pyarrow as pa

    return _component_field(entity, "Scalars", "scalars", "Scalar", pa.float64(), as_list=as_list)


def _vec_type(pa: Any, size: int) -> Any:
    """Rerun's Vec3D / Quaternion datatype: ``size`` non-null float32."""
    return pa.list_(pa.field("item", pa.float32(), nullable=False), size)


def _drain(queue: collections.deque[Any]) -> list[Any]:
    """What ``queue`` holds now, popped (a thread appending meanwhile leaves its item for the next drain)."""
    return [queue.popleft() for _ in range(len(queue))]


def _rgba(rgb: tuple[int, int, int]) -> int:
    return (rgb[0] << 24) | (rgb[1] << 16) | (rgb[2] << 8) | 0xFF


def streaming_file_sink(path: Path) -> Any:
    """The flight's ``rerun.FileSink``: without an RRD footer. Rerun keeps the footer's manifest (about
    450 B of metadata per chunk, some 20 chunks per 0.1 s batch) in memory until the sink closes, which
    would grow a flight's memory by ~0.3 MiB per second without bound; :meth:`RerunLog.close` writes the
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
    """The ``rerun`` viewer: the binary shipped with this interpreter's rerun-sdk (not its Python
    wrapper, so that stopping the process stops the viewer), else a ``rerun`` installed beside this
    interpreter or beside the running ``gcs`` (a virtualenv's ``bin/``, used without activating it),
    else ``rerun`` on the PATH; ``None`` if there is none."""
    name = "rerun.exe" if sys.platform.startswith("win") else "rerun"
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin:
        exe = Path(spec.origin).parent / name
        if exe.is_file():
            return str(exe)
    for folder in (Path(sys.executable).parent, Path(sys.argv[0]).absolute().parent if sys.argv[0] else None):
        if folder is not None and (folder / name).is_file() and os.access(folder / name, os.X_OK):
            return str(folder / name)
    return shutil.which("rerun")


class ViewerUnavailable(EnvironmentProblem):
    """``--viewer`` asks for something this machine cannot give now: a window without a display, a
    viewer that does not answer, a port that is taken, no ``rerun`` executable."""


#: Wall seconds a spawned viewer may take to listen (it starts slowly on a busy 2-core machine).
SPAWN_TIMEOUT_S = 30.0
#: ... and must then stay up this long to count as started (its window opens after it listens).
SPAWN_SETTLE_S = 2.5
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def has_display() -> bool:
    """Whether a native window can open: on Linux and the BSDs a display is set and answers (its
    Wayland socket, or its X server: the local socket, or TCP 6000 + N for ``host:N``)."""
    return display_problem() is None


def display_problem() -> str | None:
    """Why no native window can open here, in words (None: it can, as far as a socket tells)."""
    if not sys.platform.startswith(("linux", "freebsd", "openbsd", "netbsd")):
        return None
    wayland, x11 = os.environ.get("WAYLAND_DISPLAY"), os.environ.get("DISPLAY")
    if not wayland and not x11:
        return "there is no display (DISPLAY and WAYLAND_DISPLAY are not set)"
    if wayland:
        path = Path(wayland) if wayland.startswith("/") else Path(os.environ.get("XDG_RUNTIME_DIR", "/run/user")) / wayland
        if _unix_answers(str(path)):
            return None
    if x11 and _x11_answers(x11):
        return None
    shown = ", ".join(f"{k}={v}" for k, v in (("WAYLAND_DISPLAY", wayland), ("DISPLAY", x11)) if v)
    return f"there is no display ({shown} set, but nothing answers there)"


def _unix_answers(path: str) -> bool:
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(0.5)
            s.connect(path)
    except OSError:
        return False
    return True


def _x11_answers(display: str) -> bool:
    """Whether the X server of ``display`` (``[host]:N[.screen]``) accepts a connection."""
    m = re.match(r"^(?P<host>[^:]*):(?P<n>\d+)(\.\d+)?$", display)
    if m is None:
        return False
    host, n = m.group("host"), int(m.group("n"))
    if host in ("", "unix"):
        sock = f"/tmp/.X11-unix/X{n}"
        return _unix_answers(sock) or (sys.platform.startswith("linux") and _unix_answers("\0" + sock))
    return _answers(host, 6000 + n)


def _answers(host: str, port: int, timeout_s: float = 0.5) -> bool:
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError:
        return False
    return True


def _bindable(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


_SERVE_INSTEAD = "use --viewer serve and open the URL it prints in a browser"


def ensure_viewer(mode: str, url: str | None) -> None:
    """What ``--viewer mode`` needs, checked (and for ``spawn`` started) before a flight starts;
    :class:`ViewerUnavailable` with one sentence saying what to do otherwise.

    ``spawn``: a viewer already answering on the URL's port (it is used), else a display and the
    ``rerun`` executable (:func:`viewer_executable`), and the viewer is started now
    (:func:`spawn_viewer`: a window that cannot open is found here, not mid-flight); ``serve``: the
    ``rerun`` executable (it hosts the web viewer) and the URL's port free on 127.0.0.1;
    ``connect``: a viewer that answers."""
    if mode == "none":
        return
    if mode == "connect":
        target = url or f"rerun+http://127.0.0.1:{DEFAULT_PORT}/proxy"
        host, port = _host_port(target)
        if not _answers(host, port):
            raise ViewerUnavailable(f"no Rerun viewer answers at {target}: start one there (rerun --bind 127.0.0.1 "
                                    f"--port {port}), or {_SERVE_INSTEAD}")
        return
    port = _port_of(url)
    if mode == "spawn":
        if _answers("127.0.0.1", port):
            return  # a viewer is up on that port already: the flight streams to it
        problem = display_problem()
        if problem is not None:
            raise ViewerUnavailable(f"--viewer spawn opens a window, but {problem}: {_SERVE_INSTEAD}")
        if viewer_executable() is None:
            raise ViewerUnavailable(f"--viewer spawn needs the rerun viewer, which is not installed beside gcs "
                                    f"({Path(sys.executable).parent}) nor on the PATH: pip install rerun-sdk, "
                                    "or --viewer none")
        if not _bindable(port):
            raise ViewerUnavailable(f"--viewer spawn: port {port} on 127.0.0.1 is taken by another program: "
                                    "give the viewer another with --viewer-url rerun+http://127.0.0.1:PORT/proxy")
        spawn_viewer(port)
        return
    if mode == "serve":
        if viewer_executable() is None:
            raise ViewerUnavailable(f"--viewer serve hosts the web viewer with the rerun executable, which is not "
                                    f"installed beside gcs ({Path(sys.executable).parent}) nor on the PATH: "
                                    "pip install rerun-sdk, or --viewer none")
        if not _bindable(port):
            raise ViewerUnavailable(f"--viewer serve: port {port} on 127.0.0.1 is in use (a viewer, or another "
                                    "flight serving?): give this one another with --viewer-url "
                                    "rerun+http://127.0.0.1:PORT/proxy")


def spawn_viewer(port: int) -> None:
    """Start the native viewer listening on 127.0.0.1:``port`` and wait (at most :data:`SPAWN_TIMEOUT_S`)
    until it accepts connections. Detached: it stays open after the flight, for the operator to
    close. Its output goes to a temporary file (read for the reason when it fails; a viewer without
    a display prints a screenful). Raises :class:`ViewerUnavailable`."""
    exe = viewer_executable()
    if exe is None:
        raise ViewerUnavailable("the rerun viewer is not installed (pip install rerun-sdk)")
    log = tempfile.TemporaryFile()
    try:
        proc = subprocess.Popen([exe, "--bind", "127.0.0.1", "--port", str(port), "--memory-limit", "75%",
                                 "--expect-data-soon"], stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                start_new_session=True)
    except OSError as exc:
        log.close()
        raise ViewerUnavailable(f"cannot start the rerun viewer ({exe}): {exc.strerror or exc}") from None
    deadline = time.monotonic() + SPAWN_TIMEOUT_S
    settled: float | None = None
    try:
        # Up once it listens and is still running a moment later: the viewer listens before it opens
        # its window, and a window that cannot open ends it then.
        while settled is None or time.monotonic() < settled:
            if settled is None and _answers("127.0.0.1", port, 0.2):
                settled = time.monotonic() + SPAWN_SETTLE_S
            if proc.poll() is not None:
                log.seek(0)
                lines = [_ANSI.sub("", ln).strip() for ln in log.read().decode("utf-8", "replace").splitlines()]
                last = next((ln for ln in reversed(lines) if ln), "no output")
                last = re.sub(r" at /\S+\.rs:\d+:?", "", last)  # the viewer's build paths say nothing here
                raise ViewerUnavailable(f"the rerun viewer exited with code {proc.returncode} at start ({last[:200]}); "
                                        f"{_SERVE_INSTEAD}")
            if time.monotonic() > deadline:
                with contextlib.suppress(OSError):
                    os.killpg(proc.pid, signal.SIGTERM)
                raise ViewerUnavailable(f"the rerun viewer did not listen on 127.0.0.1:{port} within "
                                        f"{SPAWN_TIMEOUT_S:g} s; {_SERVE_INSTEAD}")
            time.sleep(0.05)
    finally:
        log.close()
    _DETACHED.append(proc)


#: Viewers started by :func:`spawn_viewer`: left running for the operator (kept here so that they are
#: not reaped as forgotten children).
_DETACHED: list[subprocess.Popen[bytes]] = []


def web_viewer_url(web_port: int, grpc_port: int, *, renderer: str | None = None) -> str:
    """The page of a web viewer hosted on 127.0.0.1:``web_port`` that opens the gRPC server on ``grpc_port``."""
    src = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
    return f"http://127.0.0.1:{web_port}/?url={src}" + (f"&renderer={renderer}" if renderer else "")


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
    picks the flight's colour and series names (:mod:`gcs.record.dashboard`); ``sources`` are the mocap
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
        pool: WriterPool | None = None,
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
        self._channel_entities = [f"{self._root}/channels/{ch}/{s}" for ch in CHANNELS for s in SERIES]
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
        #: Flush on this shared writer thread instead of one of our own (a fleet: gcs.record.writer_pool).
        self.pool = pool
        self._pool_id: int | None = None
        self.max_path_points = max(2, max_path_points)
        #: Time the writer thread spent in Rerun calls, s (the background cost of logging).
        self.write_s = 0.0
        #: The address a viewer can open (serve/spawn/connect), once open.
        self.viewer_url: str | None = None
        #: ``serve``: the page a browser opens (the web viewer on 127.0.0.1), once open.
        self.web_url: str | None = None
        self._web_viewer: subprocess.Popen[bytes] | None = None
        self.errors: list[str] = []
        #: Why the live viewer is not shown (the file records regardless); see :func:`ensure_viewer`.
        self.viewer_problems: list[str] = []
        self.failures = 0
        self.dropped = 0
        self.ticks_logged = 0
        self.enabled = False
        self._rec: Any = None
        self._blueprint: Any = blueprint
        self._out: Any = None  # the stream the writer logs to (prefixed in a fleet)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        #: Time the writer thread was on a CPU, s (``write_s`` less the waits for the GIL and locks).
        self.write_cpu_s = 0.0
        #: Queued items the writer turned away as malformed (a non-number, a NaN flight time), by call;
        #: each also leaves a "bad input" line in ``errors``.
        self.rejected: dict[str, int] = {}
        # The per-tick queues: deques, whose append and popleft are atomic, so that the loop appends
        # without taking the lock (a lock costs ~4 us in a loop that sleeps between ticks: cold caches);
        # the writer pops what it finds. The rare queues below swap under the lock.
        self._ticks: collections.deque[tuple[Any, ...]] = collections.deque()  # _ROW_* layout
        #: t_s, wall ns since open, scalars
        self._telemetry: collections.deque[tuple[Any, int, dict[str, float]]] = collections.deque()
        #: t_s, wall ns since open, latency_ms, overruns
        self._loops: collections.deque[tuple[Any, int, Any, Any]] = collections.deque()
        self._events: list[tuple[float, int, str, str]] = []
        self._series: list[tuple[str, float, int, float]] = []  # entity, t_s, wall_ns, value
        self._static: list[tuple[str, Any]] = []
        self._wall0_ns = time.time_ns()  # the wall clock of the queued rows counts from here (exact in a float64)
        self._stop = False
        self._thread: threading.Thread | None = None
        self._consecutive_failures = 0
        # The flown path's points (ENU m), decimated: a preallocated buffer, so that a snapshot is one copy
        # (converting a list of up to max_path_points tuples takes ~0.4 ms per snapshot).
        self._path_pts = np.empty((self.max_path_points + 1, 3), dtype=np.float32)
        self._path_n = 0
        self._path_next_t = -math.inf
        self._path_dt = 1.0 / path_rate_hz if path_rate_hz > 0 else 0.0
        self._ref_dt = self._path_dt
        self._ref_next_t = -math.inf
        self._path_dirty = False
        self._path_logged_t = -math.inf
        self._path_last: tuple[float, int] | None = None  # flight time s and wall ns of the newest point
        self._fields: dict[tuple[str, str], Any] = {}  # (entity, component) -> Arrow field
        self._schemas: dict[tuple[str, ...], list[Any]] = {}  # column names -> the batch's fields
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
                self._viewer_problem(f"viewer sink ({self.mode}) failed, recording to the file only: {exc}")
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
        if self.pool is not None:
            # A fleet: flushed on the shared writer thread, not on a thread of its own.
            self._pool_id = self.pool.add(f"rerun {self.path.parent.name}", self._pool_flush, self.batch_s)
            return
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
                if not _answers("127.0.0.1", port):
                    spawn_viewer(port)
                self.viewer_url = f"rerun+http://127.0.0.1:{port}/proxy"
                return rr.GrpcSink(self.viewer_url)
            url = self.url or f"rerun+http://127.0.0.1:{DEFAULT_PORT}/proxy"
            # Rerun's gRPC client would block set_sinks for 5 s and then log errors for the
            # rest of the flight; a quick TCP probe turns a missing viewer into one clear message.
            host, port = _host_port(url)
            if not _answers(host, port):
                self._viewer_problem(f"no Rerun viewer answers at {url}; recording to the file only")
                return None
            self.viewer_url = url
            return rr.GrpcSink(url)
        except Exception as exc:
            self._viewer_problem(f"viewer ({self.mode}) unavailable, recording to the file only: {exc}")
            return None

    def _start_web_viewer(self, grpc_port: int) -> None:
        """Host the web viewer's page for a browser (a ``rerun --serve-web`` child bound to 127.0.0.1:
        rerun's in-process web host cannot be bound to loopback only)."""
        exe = viewer_executable()
        if exe is None:
            self._viewer_problem("no rerun binary to host the web viewer; connect a viewer to " + str(self.viewer_url))
            return
        port = self.web_port or free_port("tcp")
        try:
            self._web_viewer = subprocess.Popen(
                [exe, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(port),
                 f"rerun+http://127.0.0.1:{grpc_port}/proxy"],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True)
        except OSError as exc:
            self._viewer_problem(f"cannot start the web viewer ({exe}): {exc}")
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
        if self.pool is not None and self._pool_id is not None:
            self.pool.remove(self._pool_id)  # never called again: the last flush is ours
            self._pool_id = None
            if self.enabled:
                self._flush_once()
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
        loop: tuple[float, int] | None = None,
    ) -> None:
        """One control tick at ``t_s`` (s since the trajectory started).

        ``pose``: the fused pose used (``None``: no pose this tick; actual/error are
        NaN and the vehicle is not moved); ``ref``: the reference sample; ``u``: the
        applied command by channel (``"x"``, ``"y"``, ``"z"`` m/s ENU, ``"yaw"`` rad/s;
        missing channels are NaN); ``scalars``: extra values logged under
        ``telemetry/<name>``; ``loop``: ``(latency_ms, overruns)``, the same as a
        :meth:`log_loop` call at ``t_s`` (one lock and one clock read fewer). Never raises.

        A few microseconds (more for a lone vehicle whose loop sleeps between ticks, its caches cold,
        than for vehicles logged back to back): it only reads the numbers into one flat tuple and
        queues it; the writer thread checks them (a row that is not numbers, or has a NaN time, is
        rejected and counted in ``rejected["log_tick"]``) and derives the errors.
        """
        try:
            rp = ref.pos_enu_m
            get = u.get
            wall = time.time_ns() - self._wall0_ns
            if pose is None:
                row: tuple[Any, ...] = (t_s, wall, rp[0], rp[1], rp[2], ref.yaw_rad, *_NO_POSE,
                                        get("x", math.nan), get("y", math.nan), get("z", math.nan),
                                        get("yaw", math.nan))
            else:
                p, q = pose.pos_enu_m, pose.quat_enu_xyzw
                row = (t_s, wall, rp[0], rp[1], rp[2], ref.yaw_rad, p[0], p[1], p[2], pose.yaw_rad,
                       q[0], q[1], q[2], q[3], get("x", math.nan), get("y", math.nan), get("z", math.nan),
                       get("yaw", math.nan))
            extra = dict(scalars) if scalars else None
        except Exception as exc:
            self._reject("log_tick", exc)
            return
        loop_row = None
        if loop is not None:
            try:
                loop_row = (t_s, wall, *loop)  # a wrong length or a non-number: rejected by the writer
            except TypeError as exc:
                self._reject("log_loop", exc)
        if not self.enabled or len(self._ticks) >= MAX_QUEUED:
            self._drop()
            return
        self._ticks.append(row)
        if extra:
            self._telemetry.append((t_s, wall, extra))
        if loop_row is not None:
            if len(self._loops) >= MAX_QUEUED:
                self._drop()
            else:
                self._loops.append(loop_row)

    def log_health(self, t_s: float, health: Sequence[_Health]) -> None:
        """Fusion health per source at ``t_s`` (a list of :class:`gcs.core.fusion.SourceHealth`; call it at
        about 10 Hz): ``health/<source>/rate_hz`` (Hz), ``age_ms`` (ms; a source never heard from is
        not plotted) and ``rejected`` (all rejections so far). ``<source>`` is the source's name as
        :func:`gcs.record.dashboard.entity_part` spells it. Never raises."""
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
            self._reject("log_health", exc)
            return
        self._queue_series(items)

    def log_loop(self, t_s: float, latency_ms: float, overruns: int) -> None:
        """The loop at ``t_s``: ``loop/latency_ms`` (newest pose's arrival to setpoint sent, ms; NaN —
        no new pose this tick — is not plotted) and ``loop/overruns`` (count so far). A microsecond or two
        (queued as it comes; the writer rejects what is not a number, counted in ``rejected["log_loop"]``).
        Never raises."""
        if not self.enabled or len(self._loops) >= MAX_QUEUED:
            self._drop()
            return
        self._loops.append((t_s, time.time_ns() - self._wall0_ns, latency_ms, overruns))

    def _drop(self) -> None:
        with self._lock:
            self.dropped += 1

    def log_reference_path(self, points_enu_m: ArrayLike) -> None:
        """The full planned path, (N, 3) ENU m, as a static line strip. Never raises."""
        try:
            pts = np.asarray(points_enu_m, dtype=np.float32).reshape(-1, 3)
        except Exception as exc:
            self._reject("log_reference_path", exc)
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
            self._reject("log_geofence", exc)
            return
        self._queue_static("world/geofence", ("box", (lo, hi)))

    def log_event(self, t_s: float, kind: str, text: str, *, clock_s: float | None = None) -> None:
        """A TextLog under ``events`` at ``t_s``: "kind: text", or with ``clock_s`` (the flight clock,
        as the console and events.jsonl stamp the event) "12.60 s  kind: text"; kinds in
        :data:`WARN_KINDS` at level WARN, in :data:`ERROR_KINDS` at ERROR, the rest INFO. Never raises."""
        with self._lock:
            if not self.enabled or len(self._events) >= MAX_QUEUED:
                self.dropped += 1
                return
            t = float(t_s) if isinstance(t_s, int | float) and math.isfinite(t_s) else 0.0
            line = f"{kind}: {text}"
            if isinstance(clock_s, int | float) and math.isfinite(clock_s):
                line = f"{clock_s:.2f} s  {line}"
            self._events.append((t, time.time_ns(), str(kind), line))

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
        while not self._flush_once(wait=True):
            pass

    def _pool_flush(self) -> float:
        """One turn on a shared writer thread (gcs.record.writer_pool); when to come back, s."""
        self._flush_once()
        return self.batch_s

    def _flush_once(self, *, wait: bool = False) -> bool:
        """Write what is queued (after waiting ``batch_s`` unless stopped, with ``wait``); True once stopped."""
        with self._wake:
            if wait and not self._stop:
                self._wake.wait(self.batch_s)
            ticks = _drain(self._ticks)
            telemetry = _drain(self._telemetry)
            loops = _drain(self._loops)
            events, self._events = self._events, []
            series, self._series = self._series, []
            static, self._static = self._static, []
            stop = self._stop
        if self.enabled and (ticks or telemetry or loops or events or series or static
                             or (stop and self._path_dirty)):
            started, cpu = time.perf_counter(), time.thread_time()
            self._write(ticks, telemetry, loops, events, series, static, final=stop)
            self.write_cpu_s += time.thread_time() - cpu
            self.write_s += time.perf_counter() - started
        return stop

    def _write(self, ticks: list[tuple[Any, ...]], telemetry: list[tuple[Any, int, dict[str, float]]],
               loops: list[tuple[Any, int, Any, Any]], events: list[tuple[float, int, str, str]],
               series: list[tuple[str, float, int, float]], static: list[tuple[str, Any]],
               final: bool = False) -> None:
        """One flush. Everything temporal goes out as Arrow record batches whose columns name their
        entities, turned into chunks and handed to Rerun in ONE ``send_chunks`` call: Rerun's cost is
        per chunk (one per entity and flush, ~20 us in this thread and ~40 us in its own threads),
        the Python cost per call. Only the rare static items and events use ``rec.log``."""
        import pyarrow as pa
        import rerun as rr
        from rerun.chunk import Chunk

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
            batches: list[Any] = []
            paths: list[tuple[float, int, Any]] = []
            if ticks or loops:
                self._tick_batches(pa, ticks, loops, batches, paths)
            if telemetry:
                self._telemetry_batch(pa, telemetry, batches)
            if series:
                self._series_batches(pa, series, batches)
            if final:
                self._path_snapshot(paths)
            if paths:
                self._path_batch(pa, paths, batches)
            if batches:
                rec.send_chunks([c for b in batches for c in Chunk.from_record_batch(b, index=_INDEX)])
            for t_s, wall_ns, kind, line in events:
                rec.set_time("flight_time", duration=t_s)
                rec.set_time("wall_time", timestamp=np.datetime64(wall_ns, "ns"))
                level = "ERROR" if kind in ERROR_KINDS else "WARN" if kind in WARN_KINDS else "INFO"
                rec.log("events", rr.TextLog(line, level=level))
            self._consecutive_failures = 0
        except Exception as exc:
            self.failures += 1
            self._consecutive_failures += 1
            self._error(f"Rerun write failed: {type(exc).__name__}: {exc}")
            if self._consecutive_failures >= MAX_FAILURES:
                self._error(f"Rerun logging disabled after {MAX_FAILURES} failures in a row")
                with self._lock:
                    self.enabled = False

    # --- building the record batches ------------------------------------------------------

    def _reject(self, call: str, why: object) -> None:
        """Count one malformed input of ``call`` and say why in ``errors`` (either thread)."""
        with self._lock:
            self.rejected[call] = self.rejected.get(call, 0) + 1
            if len(self.errors) < 100:
                self.errors.append(f"{call}: bad input: {why}")

    def _rows(self, call: str, items: Sequence[tuple[Any, ...]], width: int) -> Any:
        """The queued rows as an (n, ``width``) float64 array; rows that are not ``width`` numbers or
        whose flight time (column 0) is not finite are rejected (counted, named in ``errors``)."""
        try:
            m = np.array(items, dtype=np.float64)
            if m.shape != (len(items), width):
                raise ValueError("ragged rows")
        except (TypeError, ValueError):  # some row is bad: find it, keep the others
            good = []
            for item in items:
                try:
                    r = np.array(item, dtype=np.float64)
                    if r.shape != (width,):
                        raise ValueError(f"{r.size} values where {width} are expected")
                except (TypeError, ValueError) as exc:
                    self._reject(call, exc)
                    continue
                good.append(r)
            m = np.array(good, dtype=np.float64).reshape(-1, width)
        finite_t = np.isfinite(m[:, 0])
        if not finite_t.all():
            for t in m[~finite_t, 0].tolist():
                self._reject(call, f"flight time {t} s is not finite")
            m = m[finite_t]
        return m

    def _field(self, entity: str, kind: str) -> Any:
        """The cached Arrow field of one plain (one value per row) component column of ``entity``:
        ``kind`` is "scalar", "translation", "quaternion", "position" or "strip"."""
        key = (entity, kind)
        field = self._fields.get(key)
        if field is None:
            import pyarrow as pa

            vec3 = _vec_type(pa, 3)
            archetype, name, ctype, vtype = {
                "scalar": ("Scalars", "scalars", "Scalar", pa.float64()),
                "translation": ("Transform3D", "translation", "Translation3D", vec3),
                "quaternion": ("Transform3D", "quaternion", "RotationQuat", _vec_type(pa, 4)),
                "position": ("Points3D", "positions", "Position3D", vec3),
                "strip": ("LineStrips3D", "strips", "LineStrip3D", pa.list_(pa.field("item", vec3, nullable=False))),
            }[kind]
            # A strip is itself a list: Rerun would read a plain column of strips as rows of points.
            field = self._fields[key] = _component_field(entity, archetype, name, ctype, vtype,
                                                         as_list=kind == "strip")
        return field

    def _batch(self, pa: Any, t_s: Any, wall_ns: Any, cols: list[tuple[Any, Any]]) -> Any:
        """A record batch of ``cols`` (field, array) on the two timelines: ``t_s`` flight time (s,
        float64 array) and ``wall_ns`` (ns since the epoch, int64 array)."""
        key = tuple(f.name for f, _ in cols)
        fields = self._schemas.get(key)
        if fields is None:
            if len(self._schemas) > 256:  # column sets vary only with telemetry names; stay bounded
                self._schemas.clear()
            fields = self._schemas[key] = [pa.field("flight_time", pa.duration("ns")),
                                           pa.field("wall_time", pa.timestamp("ns"))] + [f for f, _ in cols]
        n = len(t_s)
        t_ns = np.ascontiguousarray(np.rint(np.asarray(t_s) * 1e9), dtype=np.int64)
        wall = np.ascontiguousarray(wall_ns, dtype=np.int64)
        arrays = [pa.Array.from_buffers(pa.duration("ns"), n, [None, pa.py_buffer(t_ns)]),
                  pa.Array.from_buffers(pa.timestamp("ns"), n, [None, pa.py_buffer(wall)])]
        # Through a StructArray: a third cheaper than RecordBatch.from_arrays with a schema (its checks).
        return pa.RecordBatch.from_struct_array(pa.StructArray.from_arrays(arrays + [a for _, a in cols],
                                                                           fields=fields))

    def _scalar_cols(self, pa: Any, entities: Sequence[str], values: Any) -> list[tuple[Any, Any]]:
        """Scalar columns of ``entities`` from ``values`` (len(entities), n), one Arrow array sliced."""
        n = values.shape[1]
        flat = pa.array(np.ascontiguousarray(values, dtype=np.float64).ravel())
        return [(self._field(e, "scalar"), flat.slice(i * n, n)) for i, e in enumerate(entities)]

    def _vec_col(self, pa: Any, entity: str, kind: str, v: Any) -> tuple[Any, Any]:
        size = v.shape[1]
        arr = pa.FixedSizeListArray.from_arrays(pa.array(np.ascontiguousarray(v, dtype=np.float32).ravel()),
                                                type=_vec_type(pa, size))
        return self._field(entity, kind), arr

    def _tick_batches(self, pa: Any, ticks: list[tuple[Any, ...]], loops: list[tuple[Any, int, Any, Any]],
                      batches: list[Any], paths: list[tuple[float, int, Any]]) -> None:
        """The channels, the loop series, the vehicle's transform and the reference marker of the
        queued ticks: one record batch for the rows every tick has, plus one per sparse entity."""
        root = self._root
        m = self._rows("log_tick", ticks, _ROW_LEN) if ticks else np.empty((0, _ROW_LEN))
        lm = self._rows("log_loop", loops, 4) if loops else np.empty((0, 4))
        n = len(m)
        t = m[:, _ROW_T]
        wall = m[:, _ROW_WALL].astype(np.int64) + self._wall0_ns
        loop_wall = lm[:, 1].astype(np.int64) + self._wall0_ns
        # log_loop follows log_tick with the same time: the loop series then share the ticks' rows.
        aligned = n > 0 and len(lm) == n and bool(np.array_equal(lm[:, 0], t))
        latency_ok = np.isfinite(lm[:, 2])  # NaN (no new pose this tick) is not plotted
        entities = list(self._channel_entities)
        parts = [m, m[:, _ROW_REF:_ROW_REF + 4] - m[:, _ROW_POSE:_ROW_POSE + 4]]  # the rows and their errors
        parts[1][:, 3] = wrap_pi(parts[1][:, 3])
        order = list(_SERIES_COL)
        if aligned:
            entities.append(f"{root}/loop/overruns")
            parts.append(lm[:, 3:4])
            order.append(_ROW_LEN + 4)
            if latency_ok.all():
                entities.append(f"{root}/loop/latency_ms")
                parts.append(lm[:, 2:3])
                order.append(_ROW_LEN + 5)
        elif len(lm):
            batches.append(self._batch(pa, lm[:, 0], loop_wall,
                                       self._scalar_cols(pa, [f"{root}/loop/overruns"], lm[:, 3][None, :])))
        if len(lm) and not (aligned and latency_ok.all()) and latency_ok.any():
            batches.append(self._batch(pa, lm[latency_ok, 0], loop_wall[latency_ok],
                                       self._scalar_cols(pa, [f"{root}/loop/latency_ms"],
                                                         lm[latency_ok, 2][None, :])))
        if not n:
            return
        # One gather puts every scalar series in entity order: (n, series) -> (series, n).
        cols = self._scalar_cols(pa, entities, np.concatenate(parts, axis=1)[:, order].T)
        pos = m[:, _ROW_POSE:_ROW_POSE + 3]
        quat = m[:, _ROW_QUAT:_ROW_QUAT + 4]
        posed = np.isfinite(pos).all(axis=1) & np.isfinite(quat).all(axis=1)  # else the vehicle stays put
        vehicle = f"{root}/world/vehicle"
        if posed.all():
            cols += [self._vec_col(pa, vehicle, "translation", pos), self._vec_col(pa, vehicle, "quaternion", quat)]
        elif posed.any():
            batches.append(self._batch(pa, t[posed], wall[posed],
                                       [self._vec_col(pa, vehicle, "translation", pos[posed]),
                                        self._vec_col(pa, vehicle, "quaternion", quat[posed])]))
        if not self._styled:
            # The series styles ride in the first batch's first row (null in the others) rather than
            # as static rows of their own: each channel entity holds exactly one row per tick.
            self._styled = True
            cols += self._style_cols(pa, n)
        batches.append(self._batch(pa, t, wall, cols))
        self.ticks_logged += n

        # The reference marker, decimated to path_rate_hz.
        ref_pos = m[:, _ROW_REF:_ROW_REF + 3]
        marks = []
        finite_ref: Any = np.isfinite(ref_pos).all(axis=1)
        for i, (t_i, ok) in enumerate(zip(t.tolist(), finite_ref.tolist(), strict=True)):
            if ok and t_i >= self._ref_next_t:
                marks.append(i)
                self._ref_next_t = t_i + self._ref_dt
        if marks:
            batches.append(self._batch(pa, t[marks], wall[marks],
                                       [self._vec_col(pa, f"{root}/world/reference_point", "position",
                                                      ref_pos[marks])]))
        # The flown path, decimated likewise, and re-logged every path_log_s of flight time however
        # many ticks a flush holds, so that a replay scrubbed to time t shows the path flown until t.
        for t_i, w_i, p_i in zip(t[posed].tolist(), wall[posed].tolist(), pos[posed].tolist(), strict=True):
            if t_i >= self._path_next_t:
                self._path_pts[self._path_n] = p_i
                self._path_n += 1
                self._path_next_t = t_i + self._path_dt
                self._path_dirty = True
                if self._path_n > self.max_path_points:
                    kept = self._path_pts[:self._path_n:2].copy()
                    self._path_n = len(kept)
                    self._path_pts[:self._path_n] = kept
                    self._path_dt *= 2.0
            self._path_last = (t_i, w_i)
            if t_i - self._path_logged_t >= self.path_log_s:
                self._path_snapshot(paths)

    def _style_cols(self, pa: Any, n: int) -> list[tuple[Any, Any]]:
        rgb = self.color or dashboard.controller_color(self.controller)
        pad = [None] * (n - 1)
        cols: list[tuple[Any, Any]] = []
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
                    cols.append((_component_field(entity, "SeriesLines", field, ctype, vtype),
                                 pa.array([[value], *pad], type=pa.list_(vtype))))
        return cols

    def _path_snapshot(self, paths: list[tuple[float, int, Any]]) -> None:
        """Queue the flown path so far (one LineStrips3D row at the newest point's time) if it grew."""
        last = self._path_last
        if not self._path_dirty or last is None:
            return
        self._path_logged_t = last[0]
        paths.append((last[0], last[1], self._path_pts[:self._path_n].copy()))
        self._path_dirty = False

    def _path_batch(self, pa: Any, paths: list[tuple[float, int, Any]], batches: list[Any]) -> None:
        vec3 = _vec_type(pa, 3)
        pts = np.concatenate([p for _, _, p in paths])
        offsets = np.concatenate(([0], np.cumsum([len(p) for _, _, p in paths]))).astype(np.int32)
        strips = pa.ListArray.from_arrays(pa.array(offsets), pa.FixedSizeListArray.from_arrays(
            pa.array(pts.ravel()), type=vec3), type=pa.list_(pa.field("item", vec3, nullable=False)))
        one_each = pa.array(np.arange(len(paths) + 1, dtype=np.int32))  # one strip per row
        strips = pa.ListArray.from_arrays(one_each, strips)
        batches.append(self._batch(pa, np.array([t for t, _, _ in paths]), np.array([w for _, w, _ in paths]),
                                   [(self._field(f"{self._root}/world/path/actual", "strip"), strips)]))

    def _telemetry_batch(self, pa: Any, telemetry: list[tuple[Any, int, dict[str, float]]],
                         batches: list[Any]) -> None:
        names = sorted({name for _, _, sc in telemetry for name in sc})
        good: list[tuple[float, int, list[float]]] = []
        for t_s, wall, sc in telemetry:
            try:
                t = float(t_s)
                if not math.isfinite(t):
                    raise ValueError(f"flight time {t} s is not finite")
                good.append((t, wall, [float(sc.get(name, math.nan)) for name in names]))
            except (TypeError, ValueError) as exc:
                self._reject("log_tick", f"scalars: {exc}")
        if not good:
            return
        values = np.array([v for _, _, v in good], dtype=np.float64).T
        batches.append(self._batch(pa, np.array([t for t, _, _ in good]),
                                   np.array([w for _, w, _ in good], dtype=np.int64) + self._wall0_ns,
                                   self._scalar_cols(pa, [f"{self._root}/telemetry/{name}" for name in names],
                                                     values)))

    def _series_batches(self, pa: Any, series: list[tuple[str, float, int, float]], batches: list[Any]) -> None:
        """The health series: one record batch per set of entities logged at the same times."""
        by_entity: dict[str, tuple[list[float], list[int], list[float]]] = {}
        for entity, t_s, wall_ns, value in series:
            if not math.isfinite(t_s):
                self._reject("log_health", f"flight time {t_s} s is not finite")
                continue
            ts, ws, vs = by_entity.setdefault(entity, ([], [], []))
            ts.append(t_s)
            ws.append(wall_ns)
            vs.append(value)
        groups: dict[tuple[tuple[float, ...], tuple[int, ...]], list[str]] = {}
        for entity, (ts, ws, _vs) in by_entity.items():
            groups.setdefault((tuple(ts), tuple(ws)), []).append(entity)
        for (times, walls), entities in groups.items():
            values = np.array([by_entity[e][2] for e in entities], dtype=np.float64)
            batches.append(self._batch(pa, np.array(times), np.array(walls, dtype=np.int64),
                                       self._scalar_cols(pa, [self._path_of(e) for e in entities], values)))

    def _path_of(self, entity: str) -> str:
        """The full entity path of a layout path (``health/...``): under the fleet prefix, if any."""
        return f"{self._root}/{entity}" if self._root else f"/{entity}"

    def _error(self, msg: str) -> None:
        with self._lock:
            if len(self.errors) < 100:
                self.errors.append(msg)

    def _viewer_problem(self, msg: str) -> None:
        """A live viewer that cannot be shown: the recording itself is whole (not in ``errors``)."""
        with self._lock:
            if len(self.viewer_problems) < 20:
                self.viewer_problems.append(msg)


def log_styles(rec: Any, controller: str | None, color: dashboard.Rgb | None = None, *,
               suffix: str = "", label: str | None = None, channels: bool = False) -> None:
    """Static styles of one flight's entities (:mod:`gcs.record.dashboard`): the ENU view coordinates, the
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
