"""What ``gcs replay`` opens: saved flights in the Rerun viewer, on the dashboard's layout (the
command line is :mod:`gcs.cli.replay`).

``gcs replay RUN`` opens ``RUN/flight.rrd`` with the blueprint of :func:`gcs.record.dashboard.make_blueprint`
(saved as an ``.rbl`` file next to it and passed to the viewer, so the layout is the live one even
for a recording that carries none). ``gcs replay RUN_A RUN_B`` overlays two flights in the same
plots: it writes one recording holding both runs, each run's series one level down
(``channels/z/actual/a_hodfc``, ``channels/z/actual/b_pid``; its 3D items under ``world/a_hodfc/``),
named and coloured per run (the controller's colour; a second run of the same controller gets
another), aligned on ``flight_time`` (both start their trajectory at 0). ``--separate`` instead opens
the two recordings side by side in the viewer's recording list, one shown at a time.

The viewer is the ``rerun`` binary of the rerun-sdk install: native by default; ``--serve`` hosts the
web viewer on 127.0.0.1 only and prints the URL to open in a browser; ``--print-command`` prints what
would be launched (after writing the blueprint and overlay files) and exits, for scripts and tests.
Generated files go to ``RUN_A/replay/`` (``--out`` to choose; a temporary folder when that is not
writable), and only once every folder given is checked to be a recording or a fleet
(:mod:`gcs.record.recordings`): a folder of other files is refused, nothing written into it.

``gcs replay FLEET`` (a fleet recording's folder: fleet.json and one recording per vehicle) opens every
vehicle's flight.rrd together as ONE recording on :func:`gcs.record.dashboard.fleet_blueprint`: the vehicles'
files already share a recording id with their entities under ``/vehicles/<name>/`` and are opened as
they are; files that do not (recorded one vehicle per recording) are first merged into
``FLEET/replay/fleet.rrd`` with each vehicle's entities moved under ``/vehicles/<name>/``.
``gcs replay FLEET/drone1`` opens one vehicle's file on the fleet layout for it; two fleet vehicles
(``gcs replay FLEET/drone1 FLEET/drone2``) overlay like any two flights (their prefix taken off).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gcs.record import dashboard
from gcs.record.rerun_log import ViewerUnavailable, read_rrd, web_viewer_url
from gcs.wire.errors import UserFacingError
from gcs.wire.ports import free_port

RRD_FILE = "flight.rrd"
BLUEPRINT_FILE = "dashboard.rbl"
APPLICATION_ID = "hodfc-gcs"


class ReplayError(UserFacingError, ValueError):
    """A run folder without a readable flight.rrd."""


_WANTED = "a flight's recording folder (see `gcs runs`)"


@dataclass(frozen=True)
class ReplayRun:
    """One saved flight: its folder, ``flight.rrd``, and what metrics.json/config.json say about it."""

    path: Path
    rrd: Path
    controller: str
    trajectory: str

    @property
    def name(self) -> str:
        return self.path.name


def load_replay_run(path: Path) -> ReplayRun:
    """Check ``path`` is a flight folder with a readable ``flight.rrd`` (raises :class:`ReplayError`)."""
    import json

    from gcs.record.recordings import (
        RECORDING_FORMAT,
        NotARecording,
        check_format,
        looks_like_recording,
        not_a_recording_message,
        read_json_object,
    )

    path = Path(path)
    if not path.is_dir():
        raise ReplayError(not_a_recording_message(path, wanted=_WANTED))
    if (path / "metrics.json").is_file():
        try:
            check_format(read_json_object(path / "metrics.json"), path / "metrics.json", RECORDING_FORMAT)
        except NotARecording as exc:
            raise ReplayError(str(exc)) from None
    rrd = path / RRD_FILE
    if not rrd.is_file() and not looks_like_recording(path):
        raise ReplayError(not_a_recording_message(path, wanted=_WANTED))
    if not rrd.is_file():
        raise ReplayError(f"{path} has no {RRD_FILE}: not a flight recording, or one made without Rerun")
    try:
        if not read_rrd(rrd).recordings():
            raise ReplayError(f"{rrd} holds no recording")
    except ReplayError:
        raise
    except Exception as exc:  # rerun raises several types for damaged or foreign files
        raise ReplayError(f"{rrd} cannot be read as a Rerun recording: {exc}") from None
    meta: dict[str, Any] = {}
    for name in ("metrics.json", "config.json"):
        try:
            meta = json.loads((path / name).read_text())
            break
        except (OSError, ValueError):
            continue
    controller = str(meta.get("controller", "?"))
    traj = meta.get("trajectory", "?")
    trajectory = str(traj.get("name", "?") if isinstance(traj, dict) else traj)
    return ReplayRun(path, rrd, controller, trajectory)


def viewer_executable() -> str:
    """The ``rerun`` binary of the rerun-sdk install (:func:`gcs.record.rerun_log.viewer_executable`)."""
    from gcs.record.rerun_log import viewer_executable as find

    exe = find()
    if exe is None:
        raise ViewerUnavailable("the Rerun viewer is not installed beside gcs nor on the PATH (it comes with rerun-sdk: "
                            "pip install rerun-sdk)")
    return exe


def run_tags(runs: Sequence[ReplayRun]) -> list[str]:
    """One entity-path tag per run: ``a_hodfc``, ``b_pid``, ..."""
    return [f"{chr(ord('a') + i)}_{dashboard.entity_part(r.controller.lower())}" for i, r in enumerate(runs)]


def run_colors(runs: Sequence[ReplayRun]) -> list[dashboard.Rgb]:
    """Each run's colour: its controller's, or an alternate one when an earlier run has that colour."""
    used: list[dashboard.Rgb] = []
    spare = list(dashboard.ALTERNATE_COLORS)
    for r in runs:
        c = dashboard.controller_color(r.controller)
        if c in used:
            c = spare.pop(0) if spare else c
        used.append(c)
    return used


def overlay_path(entity: str, tag: str) -> str | None:
    """Where an entity of one run goes in an overlay (``None``: dropped, the overlay has its own).

    ``/world`` (view coordinates) stays; ``/world/X`` -> ``/world/<tag>/X``; ``/__properties`` is
    dropped; anything else moves one level down: ``/channels/z/actual`` -> ``/channels/z/actual/<tag>``.
    """
    e = "/" + entity.strip("/")
    if e.startswith("/__properties"):
        return None
    if e == "/world":
        return e
    if e.startswith("/world/"):
        return f"/world/{tag}/{e[len('/world/'):]}"
    return f"{e}/{tag}"


def vehicle_of(entity_paths: Sequence[str]) -> str | None:
    """The fleet vehicle a recording belongs to, when all its entities sit under ``/vehicles/<name>/``
    (a fleet flight's per-vehicle flight.rrd), else ``None`` (the single-vehicle layout)."""
    own = [str(p) for p in entity_paths if not str(p).startswith("/__properties")]
    names = dashboard.vehicles_in(own)
    if len(names) != 1:
        return None
    root = dashboard.vehicle_root(names[0])
    return names[0] if all(p == root or p.startswith(root + "/") for p in own) else None


def _unprefixed(entity: str, vehicle: str | None) -> str:
    """``/vehicles/<vehicle>/channels/z/ref`` -> ``/channels/z/ref`` (unchanged without a vehicle)."""
    e = "/" + str(entity).strip("/")
    if vehicle is None:
        return e
    root = dashboard.vehicle_root(vehicle)
    return (e[len(root):] or "/") if e == root or e.startswith(root + "/") else e


def write_overlay(runs: Sequence[ReplayRun], out: Path, *, blueprint: Any,
                  vehicles: Sequence[str | None] | None = None) -> Path:
    """Write one recording holding every run (see the module docstring) to ``out``; returns it.
    ``vehicles``: per run, the fleet vehicle whose ``/vehicles/<name>/`` prefix its entities carry
    (:func:`vehicle_of`; taken off so that the runs overlay in the single-vehicle layout)."""
    import rerun as rr

    from gcs.record.rerun_log import log_health_styles, log_styles

    tags, colors = run_tags(runs), run_colors(runs)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    rec = rr.RecordingStream(APPLICATION_ID, recording_id="overlay-" + "-vs-".join(r.name for r in runs))
    try:
        rec.set_sinks(rr.FileSink(str(tmp)))
        rec.send_blueprint(blueprint)
        rec.send_recording_name(" vs ".join(f"{r.controller} {r.trajectory} ({t[0].upper()})"
                                            for r, t in zip(runs, tags, strict=True)))
        prefixes = list(vehicles) if vehicles is not None else [None] * len(runs)
        for run, tag, color, vehicle in zip(runs, tags, colors, prefixes, strict=True):
            label = f"{run.controller} {tag[0].upper()}"
            sources: list[str] = []
            chunks = []
            for chunk in read_rrd(run.rrd).stream():
                entity = _unprefixed(chunk.entity_path, vehicle)
                if run is not runs[0] and entity == "/world":
                    continue
                target = overlay_path(entity, tag)
                if target is None:
                    continue
                chunks.append(chunk.with_entity_path(target))
                bits = entity.strip("/").split("/")
                if len(bits) == 3 and bits[0] == "health" and bits[1] not in sources:
                    sources.append(bits[1])
            rec.send_chunks(chunks)
            # Static styles win over the runs' own (temporal) ones: names and colours per run.
            log_styles(rec, run.controller, color, suffix=tag, label=label, channels=True)
            for part in sources:
                log_health_styles(rec, f"health/{part}", part, 0, suffix=tag, label=label, color=color)
        rec.flush(timeout_sec=30.0)
    except Exception as exc:
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise ReplayError(f"cannot write the overlay recording {out}: {exc}") from None
    rec.disconnect()
    os.replace(tmp, out)
    return out


def _sources(rrd: Path) -> list[str]:
    try:
        paths = _entity_paths(rrd)
        vehicle = vehicle_of(paths)
        return dashboard.sources_in([_unprefixed(p, vehicle) for p in paths])
    except Exception:  # a damaged recording still replays, on the generic health view
        return []


def _vehicle(rrd: Path) -> str | None:
    try:
        return vehicle_of(_entity_paths(rrd))
    except Exception:
        return None


def _entity_paths(rrd: Path) -> list[str]:
    reader = read_rrd(rrd)
    try:
        return [str(p) for p in reader.store().schema().entity_paths()]
    except RuntimeError:  # no footer (a killed flight): read the chunks instead
        return sorted({str(c.entity_path) for c in reader.stream()})


def _is_fleet_laid_out(runs: Sequence[ReplayRun], names: Sequence[str]) -> bool:
    """Whether the vehicles' files already form one recording: one recording id, each vehicle's entities
    under ``/vehicles/<name>/`` (what a fleet flight's RerunLogs write)."""
    ids = set()
    for run, name in zip(runs, names, strict=True):
        ids |= {(e.application_id, e.recording_id) for e in read_rrd(run.rrd).recordings()}
        root = dashboard.vehicle_root(name)
        own = [p for p in _entity_paths(run.rrd) if not p.startswith("/__properties")]
        if not own or not all(p == root or p.startswith(root + "/") for p in own):
            return False
    return len(ids) == 1


def write_fleet_recording(runs: Sequence[ReplayRun], names: Sequence[str], out: Path, *, recording_id: str,
                          blueprint: Any) -> Path:
    """One recording of a fleet whose vehicles were recorded separately: each vehicle's chunks moved under
    ``/vehicles/<name>/`` (already-prefixed chunks kept where they are)."""
    import rerun as rr

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    try:
        rec.set_sinks(rr.FileSink(str(tmp)))
        rec.send_blueprint(blueprint)
        rec.send_recording_name(f"fleet {recording_id}: {', '.join(names)}")
        for run, name in zip(runs, names, strict=True):
            root = dashboard.vehicle_root(name)
            chunks = []
            for chunk in read_rrd(run.rrd).stream():
                e = "/" + str(chunk.entity_path).strip("/")
                if e.startswith("/__properties"):
                    continue
                chunks.append(chunk if e == root or e.startswith(root + "/") else chunk.with_entity_path(root + e))
            rec.send_chunks(chunks)
        rec.flush(timeout_sec=30.0)
    except Exception as exc:
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise ReplayError(f"cannot write the fleet recording {out}: {exc}") from None
    rec.disconnect()
    os.replace(tmp, out)
    return out


def plan_fleet_replay(path: Path, *, serve: bool = False, out: Path | None = None, web_port: int | None = None,
                      grpc_port: int | None = None) -> ReplayPlan:
    """The viewer command for a fleet recording's folder (see the module docstring). Vehicles without a
    flight.rrd (a vehicle whose flight never started) are left out; none at all is a :class:`ReplayError`."""
    from gcs.tools.report import ReportError, fleet_members

    try:
        members = fleet_members(path)
    except ReportError as exc:
        raise ReplayError(str(exc)) from None
    if members is None:
        raise ReplayError(f"{path} is not a fleet recording")
    runs: list[ReplayRun] = []
    names: list[str] = []
    for m in members:
        if (m.path / RRD_FILE).is_file():
            runs.append(load_replay_run(m.path))
            names.append(m.name)
    if not runs:
        raise ReplayError(f"{path} is a fleet recording but none of its vehicles has a {RRD_FILE}")
    exe = viewer_executable()
    folder = _writable_dir(out if out is not None else Path(path) / "replay")
    blueprint = dashboard.fleet_blueprint(names)
    rbl = folder / BLUEPRINT_FILE
    try:
        blueprint.save(APPLICATION_ID, str(rbl))
    except Exception as exc:
        raise ReplayError(f"cannot write the blueprint {rbl}: {exc}") from None
    if _is_fleet_laid_out(runs, names):
        files = [r.rrd for r in runs]
    else:
        files = [write_fleet_recording(runs, names, folder / "fleet.rrd", recording_id=Path(path).resolve().name,
                                       blueprint=blueprint)]
    files.append(rbl)
    return _viewer_plan(exe, files, serve=serve, web_port=web_port, grpc_port=grpc_port)


def _viewer_plan(exe: str, files: list[Path], *, serve: bool, web_port: int | None,
                 grpc_port: int | None) -> ReplayPlan:
    if not serve:
        return ReplayPlan([exe, *map(str, files)], files)
    wp = web_port if web_port else free_port("tcp")
    gp = grpc_port if grpc_port else free_port("tcp")
    cmd = [exe, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(wp), "--port", str(gp),
           *map(str, files)]
    return ReplayPlan(cmd, files, web_viewer_url(wp, gp))


def _writable_dir(preferred: Path) -> Path:
    try:
        preferred.mkdir(parents=True, exist_ok=True)
        probe = preferred / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
        return preferred
    except OSError:
        return Path(tempfile.mkdtemp(prefix="gcs-replay-"))


@dataclass(frozen=True)
class ReplayPlan:
    """What ``gcs replay`` launches: the viewer command, the files it opens, and (``--serve``) the URL."""

    command: list[str]
    files: list[Path]
    url: str | None = None


def check_replay_paths(paths: Sequence[Path]) -> str:
    """What ``gcs replay`` is given, checked before anything is written: ``"fleet"`` (one fleet folder)
    or ``"recordings"`` (one or two flight folders); :class:`ReplayError` otherwise."""
    from gcs.record.recordings import kind_of, not_a_recording_message

    kinds = [kind_of(Path(p)) for p in paths]
    if kinds == ["fleet"]:
        return "fleet"
    if not 1 <= len(paths) <= 2:
        raise ReplayError(f"give one or two flight folders, not {len(paths)}")
    for p, kind in zip(paths, kinds, strict=True):
        if kind == "fleet":
            raise ReplayError(f"{p} is a fleet recording: it is replayed on its own (all its vehicles together), "
                              "or give its vehicles' folders")
        if kind != "recording":
            raise ReplayError(not_a_recording_message(Path(p), wanted=_WANTED))
    return "recordings"


def plan_replay(paths: Sequence[Path], *, serve: bool = False, separate: bool = False, out: Path | None = None,
                web_port: int | None = None, grpc_port: int | None = None) -> ReplayPlan:
    """Check the runs, write the blueprint (and the overlay), and build the viewer command. One fleet
    recording's folder: :func:`plan_fleet_replay`."""
    if check_replay_paths(paths) == "fleet":
        return plan_fleet_replay(Path(paths[0]), serve=serve, out=out, web_port=web_port, grpc_port=grpc_port)
    runs = [load_replay_run(p) for p in paths]
    if len(runs) == 2 and runs[0].path.resolve() == runs[1].path.resolve():
        raise ReplayError(f"{runs[0].path} is given twice: give two different flights to overlay")
    exe = viewer_executable()
    folder = _writable_dir(out if out is not None else runs[0].path / "replay")
    sources: list[str] = []
    for r in runs:
        sources += [s for s in _sources(r.rrd) if s not in sources]
    overlay = len(runs) == 2 and not separate
    vehicles = [_vehicle(r.rrd) for r in runs]
    if not overlay and all(vehicles):
        # One vehicle of a fleet (its entities under /vehicles/<name>/): the fleet layout for it.
        names = list(dict.fromkeys(v for v in vehicles if v))
        blueprint = dashboard.fleet_blueprint(names)
    else:
        blueprint = dashboard.make_blueprint(sources, overlay=overlay)
    rbl = folder / BLUEPRINT_FILE
    try:
        blueprint.save(APPLICATION_ID, str(rbl))
    except Exception as exc:
        raise ReplayError(f"cannot write the blueprint {rbl}: {exc}") from None
    if overlay:
        files = [write_overlay(runs, folder / f"overlay_{runs[0].name}_vs_{runs[1].name}.rrd", blueprint=blueprint,
                               vehicles=vehicles)]
    else:
        files = [r.rrd for r in runs]
    files.append(rbl)
    return _viewer_plan(exe, files, serve=serve, web_port=web_port, grpc_port=grpc_port)
