"""``gcs fly``: fly a trajectory with HODFC, PID or ADRC — a real vehicle, or the SITL plant with ``--sim``.

Options build a :class:`gcs.core.config.FlightConfig` (``--config FILE.toml`` first, then the options on
top); ``--sim`` starts ``plant_sim`` as a child process with matching endpoints and stops it
afterwards. A completed flight exits 0 and prints a summary table; anything else (no heartbeat, no
mocap, a refused command, a failsafe landing, Ctrl-C) prints one sentence and exits non-zero.
"""

from __future__ import annotations

import math
import signal
import sys
from collections.abc import Sequence
from contextlib import ExitStack
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.live import Live
from rich.table import Table
from rich.text import Text

from gcs.core.config import MAX_FLEET, FlightConfig, load_config
from gcs.core.sequencer import Flavour
from gcs.io.disturb_zenoh import DEFAULT_COMMAND_ENDPOINT
from gcs.wire.console import exit_codes_epilog
from gcs.wire.errors import EnvironmentProblem, UserFacingError
from gcs.wire.zenoh_conf import check_endpoint

#: Without --duration or trajectory.duration_s: periodic trajectories fly two laps.
_TWO_LAPS = {"circle"}


class FlyUsageError(UserFacingError, ValueError):
    """Options that do not fit together."""


class Controller(StrEnum):
    hodfc = "hodfc"
    pid = "pid"
    adrc = "adrc"


class Autopilot(StrEnum):
    px4 = "px4"
    ardupilot = "ardupilot"


class LoopMode(StrEnum):
    mocap = "mocap"
    timer = "timer"
    lockstep = "lockstep"


def _traj_params(items: list[str] | None) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise FlyUsageError(f"--traj-param {item!r} must look like NAME=VALUE (e.g. radius_m=1.5)")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise FlyUsageError(f"--traj-param {item!r}: {value!r} is not a number") from None
    return out


def _viewer(viewer: str | None, viewer_url: str | None) -> tuple[str | None, str | None]:
    if viewer is None:
        return None, viewer_url
    if viewer.startswith("rerun"):
        return "connect", viewer
    mode, sep, url = viewer.partition("=")
    if mode not in ("spawn", "serve", "connect", "none"):
        raise FlyUsageError(f"--viewer {viewer!r} must be spawn, serve, connect (with --viewer-url URL or "
                            "connect=URL), none, or a rerun+http:// URL")
    return mode, (url if sep else viewer_url)


def default_duration_s(name: str, params: dict[str, float], traj_default_s: float) -> float:
    """The tracking time when none is given: two laps of a circle (2 x 2 pi / omega), else the
    trajectory's own default."""
    if name in _TWO_LAPS:
        from gcs.core.trajectories import make_trajectory

        omega = float(make_trajectory(name, params).params.get("omega_radps", 0.0))
        if omega > 0:
            return 2.0 * 2.0 * math.pi / omega
    return traj_default_s


def build_config(*, config: Path | None, controller: str | None, traj: str | None, duration: float | None,
                 traj_param: list[str] | None, mavlink: str | None, mocap_key: list[str] | None,
                 zenoh_connect: list[str] | None, zenoh_listen: list[str] | None, viewer: str | None,
                 viewer_url: str | None, record: Path | None, vehicle: str | None, loop_mode: str | None,
                 sim: bool, lockstep: bool, disturb: list[str] | None = None) -> FlightConfig:
    """The flight's configuration: the TOML file, then the command-line options on top (``disturb``:
    ``--disturb`` items, added after the file's ``[[disturbances]]``)."""
    if lockstep and not sim:
        raise FlyUsageError("--lockstep needs --sim (for an external lockstep plant use --loop-mode lockstep)")
    if lockstep and loop_mode not in (None, "lockstep"):
        raise FlyUsageError(f"--lockstep runs the loop on the plant's clock; --loop-mode {loop_mode} contradicts it")
    vmode, vurl = _viewer(viewer, viewer_url)
    overrides: dict[str, Any] = {
        "vehicle": vehicle,
        "controller": controller,
        "trajectory.name": traj,
        "trajectory.duration_s": duration,
        "mavlink.connection": mavlink,
        "zenoh.connect": list(zenoh_connect) if zenoh_connect else None,
        "zenoh.listen": list(zenoh_listen) if zenoh_listen else None,
        "viewer": vmode,
        "viewer_url": vurl,
        "record.dir": str(record) if record is not None else None,
        "loop.mode": "lockstep" if lockstep else loop_mode,
    }
    if traj is not None and _file_trajectory_name(config) not in (None, traj):
        # Another trajectory than the file's: start from its own parameters, not the file's.
        overrides["trajectory.params"] = {}
    for name, value in _traj_params(traj_param).items():
        overrides[f"trajectory.params.{name}"] = value
    cfg = load_config(config, overrides)
    if disturb:
        from gcs.core.disturbances import parse_schedule_item

        parsed = [parse_schedule_item(spec) for spec in disturb]
        overrides["disturbances"] = [d.model_dump(mode="json", exclude_none=True) for d in cfg.disturbances] + parsed
        cfg = load_config(config, overrides)
    if mocap_key:
        # Keep each source's frame and trust from the file; replace its key.
        sources = []
        for i, key in enumerate(mocap_key):
            base = cfg.sources[i].model_dump(mode="json") if i < len(cfg.sources) else {}
            sources.append({**base, "key": key})
        overrides["sources"] = sources
        cfg = load_config(config, overrides)
    if cfg.trajectory.duration_s is None:
        from gcs.core.trajectories import make_trajectory

        t = make_trajectory(cfg.trajectory.name, cfg.trajectory.params)
        overrides["trajectory.duration_s"] = default_duration_s(cfg.trajectory.name, dict(cfg.trajectory.params),
                                                               t.default_duration_s)
        cfg = load_config(config, overrides)
    return cfg


def with_record_dir(cfg: FlightConfig, *, suffix: bool) -> FlightConfig:
    """``cfg`` with its recording folder checked before anything starts (:func:`gcs.record.recorder.prepare_record_dir`:
    ``record.dir`` must not hold a recording already, or with ``suffix`` becomes ``DIR-2``, ...;
    ``record.root`` must be a writable folder to be). Raises :class:`gcs.record.recorder.RecorderError`."""
    from gcs.record.recorder import check_record_root, prepare_record_dir

    if cfg.record.dir is None:
        if suffix:
            raise FlyUsageError("--record-suffix chooses DIR-2 when --record DIR holds a recording: it needs --record")
        check_record_root(cfg.record.root)
        return cfg
    chosen = prepare_record_dir(Path(cfg.record.dir), suffix=suffix)
    if chosen == Path(cfg.record.dir):
        return cfg
    return cfg.model_copy(update={"record": cfg.record.model_copy(update={"dir": chosen})})


def check_environment(cfgs: Sequence[FlightConfig], *, sim: bool) -> None:
    """What this machine must give the flight (every vehicle's, for a fleet), checked before anything is
    opened, sent or recorded (:class:`gcs.wire.errors.EnvironmentProblem`, one sentence naming the options to
    change): the ports it will own (each MAVLink ``udpin`` port; with ``--sim`` the Zenoh ports the
    plant listens on; its own ``--zenoh-listen``), then the viewer (:func:`gcs.record.rerun_log.ensure_viewer`,
    which starts a spawned one)."""
    from gcs.io.mavlink_link import udp_port_taken

    cfg = cfgs[0]
    taken: list[str] = []
    for c in cfgs:
        if udp_port_taken(c.mavlink.connection):
            host = c.mavlink.connection.split(":", 1)[1].rsplit(":", 1)[0]
            where = "--mavlink" if len(cfgs) == 1 else f"{c.vehicle}'s mavlink.connection"
            taken.append(f"MAVLink {c.mavlink.connection} (move it with {where} udpin:{host}:PORT)")
    if sim:
        taken += [f"Zenoh {ep}, where its SITL plant listens (move it with --zenoh-connect {ep.rsplit(':', 1)[0]}:PORT)"
                  for ep in cfg.zenoh.connect if _tcp_port_taken(ep)]
    taken += [f"Zenoh {ep} (move it with --zenoh-listen)" for ep in cfg.zenoh.listen if _tcp_port_taken(ep)]
    if taken:
        who = "another gcs fly --sim or gcs sim" if sim else "another gcs fly, QGroundControl, MAVProxy"
        raise EnvironmentProblem(f"another program ({who}?) holds the ports this flight needs: {'; '.join(taken)}")
    from gcs.record.rerun_log import ensure_viewer

    ensure_viewer(cfg.viewer, cfg.viewer_url)


def _tcp_port_taken(endpoint: str) -> bool:
    """Whether a ``tcp/HOST:PORT`` endpoint is held by a listener (other protocols: not checked here;
    the session says so when it opens)."""
    import errno
    import socket

    proto, _, rest = endpoint.partition("/")
    host, _, port = rest.split("#", 1)[0].rpartition(":")
    if proto != "tcp" or not port.isdigit():
        return False
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        # As a listener binds (SO_REUSEADDR): only another listener makes this fail, not TIME_WAIT.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host.strip("[]"), int(port)))
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


def _is_fleet_file(config: Path | None) -> bool:
    """Whether the config file has [[vehicle]] tables (unreadable: no; load_fleet/load_config say why)."""
    if config is None:
        return False
    from gcs.core.config import ConfigError, is_fleet_data, read_toml

    try:
        return is_fleet_data(read_toml(config))
    except ConfigError:
        return False


def build_fleet_configs(*, config: Path | None, vehicles: int | None, spacing: float | None, controller: str | None,
                        traj: str | None, duration: float | None, traj_param: list[str] | None, mavlink: str | None,
                        mocap_key: list[str] | None, zenoh_connect: list[str] | None, zenoh_listen: list[str] | None,
                        viewer: str | None, viewer_url: str | None, record: Path | None, vehicle: str | None,
                        loop_mode: str | None, sim: bool, lockstep: bool,
                        disturb: list[str] | None = None) -> list[FlightConfig]:
    """A fleet's per-vehicle configurations: the file's [[vehicle]] tables, or ``--vehicles N`` built
    from the single-vehicle configuration (:func:`gcs.core.config.build_fleet`). The shared options
    apply to every vehicle; options that name one vehicle's link or keys are refused for a fleet file."""
    from gcs.core.config import build_fleet, load_fleet

    if _is_fleet_file(config):
        if vehicles is not None:
            raise FlyUsageError(f"--vehicles builds a fleet, but {config} already is one ([[vehicle]] tables): "
                                "give one or the other")
        for given, opt in ((vehicle, "--vehicle"), (mavlink, "--mavlink"), (mocap_key, "--mocap-key")):
            if given:
                raise FlyUsageError(f"{opt} names one vehicle's setting, but {config} is a fleet: set it in its "
                                    "[[vehicle]] table")
        # The shared options through the single-vehicle path first (usage checks, trajectory, disturbances).
        base = build_config(config=None, controller=controller, traj=traj, duration=duration, traj_param=traj_param,
                            mavlink=None, mocap_key=None, zenoh_connect=zenoh_connect, zenoh_listen=zenoh_listen,
                            viewer=viewer, viewer_url=viewer_url, record=record, vehicle=None, loop_mode=loop_mode,
                            sim=sim, lockstep=lockstep, disturb=disturb)
        vmode, vurl = _viewer(viewer, viewer_url)
        overrides: dict[str, Any] = {
            "controller": controller, "trajectory.name": traj, "trajectory.duration_s": duration,
            "zenoh.connect": list(zenoh_connect) if zenoh_connect else None,
            "zenoh.listen": list(zenoh_listen) if zenoh_listen else None, "viewer": vmode, "viewer_url": vurl,
            "record.dir": str(record) if record is not None else None,
            "loop.mode": "lockstep" if lockstep else loop_mode,
        }
        if traj is not None and _file_trajectory_name(config) not in (None, traj):
            overrides["trajectory.params"] = {}
        for name, value in _traj_params(traj_param).items():
            overrides[f"trajectory.params.{name}"] = value
        if disturb:
            overrides["disturbances"] = [d.model_dump(mode="json", exclude_none=True) for d in base.disturbances]
        fleet = load_fleet(config, overrides)
        if fleet[0].trajectory.duration_s is None:
            t = fleet[0].trajectory
            from gcs.core.trajectories import make_trajectory

            overrides["trajectory.duration_s"] = default_duration_s(
                t.name, dict(t.params), make_trajectory(t.name, t.params).default_duration_s)
            fleet = load_fleet(config, overrides)
        return fleet
    assert vehicles is not None
    if vehicle is not None:
        raise FlyUsageError("--vehicles N names the vehicles drone1..droneN: --vehicle contradicts it")
    base = build_config(config=config, controller=controller, traj=traj, duration=duration, traj_param=traj_param,
                        mavlink=mavlink, mocap_key=mocap_key, zenoh_connect=zenoh_connect, zenoh_listen=zenoh_listen,
                        viewer=viewer, viewer_url=viewer_url, record=record, vehicle=None, loop_mode=loop_mode,
                        sim=sim, lockstep=lockstep, disturb=disturb)
    return build_fleet(base, vehicles, spacing_m=spacing)


def print_fleet_summary(console: Console, result: Any, cfg: FlightConfig) -> None:
    """One row per vehicle: outcome, MAE per channel (m, rad), ticks and its recording folder."""
    table = Table(title=f"{cfg.controller} on {cfg.trajectory.name}, {len(result.vehicles)} vehicles: "
                        f"{'all completed' if result.completed else 'NOT all completed'}", title_justify="left")
    for col, right in (("vehicle", False), ("outcome", False), ("xy MAE (m)", True), ("z MAE (m)", True),
                       ("yaw MAE (rad)", True), ("ticks", True)):
        table.add_column(col, justify="right" if right else "left")

    def fmt(v: Any) -> str:
        return "-" if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v) else f"{v:.4f}"

    for v in result.vehicles:
        h = v.headline()
        mae = h["mae"]
        outcome = Text(v.outcome, style="" if v.completed else "bold red")
        table.add_row(v.name, outcome, fmt(mae["xy"]), fmt(mae["z"]), fmt(mae["yaw"]),
                      str(h["ticks"]) if h["ticks"] is not None else "-")
    console.print(table)
    for v in result.vehicles:
        if not v.completed:
            console.print(Text(f"{v.name}: {v.message}", style="bold red"), soft_wrap=True)
    console.print(f"recording: {result.record_dir} (fleet.json; one folder per vehicle)", soft_wrap=True)


def _fly_fleet(holder: _Interrupts, fleet: list[FlightConfig], *, sim: bool, lockstep: bool, quiet: bool,
               allow_command_disturb: bool, sim_overrides: dict[str, Any], record_suffix: bool = False) -> None:
    from gcs.record.recorder import default_run_dir, remove_unused_record_dir
    from gcs.runtime.fleet import FleetFlight

    cfg = fleet[0]
    if cfg.record.dir is not None:
        chosen = with_record_dir(cfg, suffix=record_suffix)
        if chosen.record.dir != cfg.record.dir:
            fleet = [f.model_copy(update={"record": f.record.model_copy(update={"dir": chosen.record.dir})})
                     for f in fleet]
            cfg = fleet[0]
    else:
        with_record_dir(cfg, suffix=record_suffix)
    record_dir = Path(cfg.record.dir) if cfg.record.dir is not None else default_run_dir(
        cfg.record.root, cfg.controller, f"{cfg.trajectory.name}_x{len(fleet)}")
    out = Console()
    err = Console(stderr=True)
    show_progress = not quiet and err.is_terminal
    live: Live | None = None

    plain = not err.is_terminal

    def log(name: str, kind: str, line: str) -> None:
        if quiet:
            return
        if plain:
            # To a file or pipe: one plain line each, unwrapped. rich's rendering costs about a
            # millisecond a line, in the thread that flies every vehicle; a fleet of 50 under
            # stress logs hundreds of lines a second.
            sys.stderr.write(f"[{name}] {line}\n")
            return
        style = {"error": "bold red", "abort": "bold red", "warning": "yellow", "failsafe": "yellow",
                 "disturbance": "magenta"}.get(kind, "")
        (live.console if live is not None else err).print(Text(f"[{name}] {line}", style=style))

    def progress(line: str) -> None:
        if live is not None:
            live.update(Text(line), refresh=True)

    flight = FleetFlight(fleet, record_dir=record_dir, sim=sim, lockstep=lockstep, sim_overrides=sim_overrides,
                         log=log, progress=progress if show_progress else None,
                         allow_command_disturb=allow_command_disturb)
    check_environment(fleet, sim=sim)
    if not quiet:
        where = f"one SITL plant{' (lockstep)' if lockstep else ''}" if sim else "their own MAVLink links"
        err.print(f"flying {len(fleet)} vehicles ({', '.join(flight.names)}) on {cfg.trajectory.name} for "
                  f"{flight.duration_s:g} s with {cfg.controller} via {where}; recording to {record_dir}")
    holder.attach(flight)
    created = not record_dir.exists()
    with ExitStack() as stack:
        if created:
            stack.callback(remove_unused_record_dir, record_dir)
        if show_progress:
            live = stack.enter_context(Live(Text(""), console=err, auto_refresh=False, transient=True))
        result = flight.run()
    print_fleet_summary(out, result, cfg)
    sys.stdout.flush()
    result.raise_if_not_completed()


def _sim_airframe(cfg: FlightConfig, option: str | None) -> str:
    """The airframe ``--sim`` flies: ``--airframe``, else the config's ``[sim] airframe``, else the plant's default."""
    from plant_sim.airframes import DEFAULT_AIRFRAME

    return option or str(cfg.sim.get("airframe") or DEFAULT_AIRFRAME)


def _file_trajectory_name(config: Path | None) -> str | None:
    """The trajectory name a config file sets (None: none, or the file is unreadable: load_config says why)."""
    if config is None:
        return None
    import tomllib

    try:
        data = tomllib.loads(Path(config).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None
    name = data.get("trajectory", {}).get("name") if isinstance(data.get("trajectory"), dict) else None
    return name if isinstance(name, str) else None


def print_summary(console: Console, result: Any, cfg: FlightConfig) -> None:
    """The metrics table (MAE/IAE/ITAE per channel and xy), loop figures and the recording folder."""
    from gcs.runtime.flight import summary_rows

    m = result.metrics
    tracked = any(v is not None for v in ((m.get("metrics") or {}).get("xy") or {}).values())
    if tracked:
        table = Table(title=f"{cfg.controller} on {cfg.trajectory.name}: {result.outcome.value}",
                      title_justify="left")
        table.add_column("channel")
        table.add_column("MAE", justify="right")
        table.add_column("IAE", justify="right")
        table.add_column("ITAE", justify="right")
        units = {"x": "m", "y": "m", "z": "m", "yaw": "rad", "xy": "m"}
        for ch, mae, iae, itae in summary_rows(m):
            table.add_row(f"{ch} ({units[ch]})", mae, iae, itae)
        console.print(table)
    else:
        console.print(f"{cfg.controller} on {cfg.trajectory.name}: {result.outcome.value}, no tracking phase to score")
    console.print(f"gains: {cfg.describe_gains()}", soft_wrap=True)
    loop = m.get("loop", {}) or {}
    lat = loop.get("latency_ms", {}) or {}

    def ms(v: Any) -> str:
        return "-" if v is None else f"{v:.2f}"

    console.print(f"loop: {loop.get('ticks', 0)} ticks at {cfg.loop.rate_hz:g} Hz ({cfg.loop.mode}), "
                  f"overruns {loop.get('overruns', 0)}; pose->setpoint latency p50 {ms(lat.get('p50'))} ms, "
                  f"p99 {ms(lat.get('p99'))} ms, max {ms(lat.get('max'))} ms", soft_wrap=True)
    if "speedup" in loop:
        console.print(f"lockstep: {loop['sim_time_s']:.1f} s sim in {loop['wall_time_s']:.1f} s wall "
                      f"({loop['speedup']:.1f}x real time), sync misses {loop.get('lockstep_sync_miss', 0)}",
                      soft_wrap=True)
    console.print(f"recording: {result.record_dir}", soft_wrap=True)
    from gcs.runtime.flight import recording_problems

    for line in recording_problems(m):
        console.print(Text(line, style="bold red"), soft_wrap=True)


#: The ``Exit codes`` section of the command's help.
EXIT_CODES = exit_codes_epilog(0, 2, 3, 4, 130, notes={
    0: "the flight completed (every vehicle's, for a fleet)",
    2: "bad option or config file, a --record folder that holds a recording or cannot be made; nothing was "
       "sent or recorded",
    3: "the flight could not start or did not complete (no heartbeat, no mocap, refused command, failsafe)",
    4: "a port is in use (MAVLink, Zenoh, the viewer's), no display or viewer for --viewer; nothing was sent",
    130: "Ctrl-C: landed under control (or, a second Ctrl-C, left holding)"})


def fly(
    controller: Annotated[Controller | None, typer.Option("--controller", help="Control law for all four channels. (default: hodfc)")] = None,
    traj: Annotated[str | None, typer.Option("--traj", help="Trajectory: hover, step-z, step-yaw, sine-z, sine-yaw, circle, figure8, helix or csv:PATH. (default: hover)")] = None,
    duration: Annotated[float | None, typer.Option("--duration", help="Tracking time, s. (default: two laps of a circle, else the trajectory's own)")] = None,
    traj_param: Annotated[list[str] | None, typer.Option("--traj-param", help="Trajectory parameter NAME=VALUE (repeatable), e.g. radius_m=1.5.")] = None,
    sim: Annotated[bool, typer.Option("--sim", help="Start the SITL plant as a child process with matching endpoints.")] = False,
    lockstep: Annotated[bool, typer.Option("--lockstep", help="With --sim: run plant and loop in lockstep (deterministic, faster than real time).")] = False,
    autopilot: Annotated[Autopilot | None, typer.Option("--autopilot", help="With --sim: the autopilot flavour to emulate. (default: px4)")] = None,
    airframe: Annotated[str | None, typer.Option("--airframe", help="With --sim: airframe parameter set (indoor, heavy). (default: indoor)")] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="With --sim: seed of the plant's randomness. (default: 0)")] = None,
    mavlink: Annotated[str | None, typer.Option("--mavlink", help="MAVLink connection, pymavlink syntax. (default: udpin:127.0.0.1:14550)")] = None,
    mocap_key: Annotated[list[str] | None, typer.Option("--mocap-key", help="Mocap source key expression (repeatable: one per source). (default: vrpn_mocap/VEHICLE/pose)")] = None,
    zenoh_connect: Annotated[list[str] | None, typer.Option("--zenoh-connect", help="Zenoh endpoint to connect to (repeatable). (default: tcp/127.0.0.1:7447)")] = None,
    zenoh_listen: Annotated[list[str] | None, typer.Option("--zenoh-listen", help="Zenoh endpoint to listen on (repeatable).")] = None,
    viewer: Annotated[str | None, typer.Option("--viewer", help="Rerun viewer: spawn, serve, connect (URL via --viewer-url or connect=URL, or give the URL), none. (default: none)")] = None,
    viewer_url: Annotated[str | None, typer.Option("--viewer-url", help="Viewer URL for --viewer connect (or the port to use for spawn/serve).")] = None,
    record: Annotated[Path | None, typer.Option("--record", metavar="DIR", help="Write the flight's files directly into DIR; refused if DIR holds a recording already. (default: a new folder under recordings/)")] = None,
    record_suffix: Annotated[bool, typer.Option("--record-suffix", help="With --record DIR: if DIR holds a recording already, record into DIR-2 (DIR-3, ...) instead of refusing.")] = False,
    config: Annotated[Path | None, typer.Option("--config", metavar="FILE", help="Flight configuration TOML (gcs/data/default.toml lists every key); options override it.")] = None,
    vehicle: Annotated[str | None, typer.Option("--vehicle", help="Vehicle name (default mocap key vrpn_mocap/NAME/pose). (default: drone1)")] = None,
    loop_mode: Annotated[LoopMode | None, typer.Option("--loop-mode", help="Tick on each mocap frame, on a fixed-rate timer, or on the plant's lockstep clock. (default: mocap; lockstep with --sim --lockstep)")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No live progress line and no event log; the summary still prints.")] = False,
    disturb: Annotated[list[str] | None, typer.Option("--disturb", help="Scheduled disturbance at trajectory time t (repeatable): \"t=20 impulse z -0.4\", \"t=5 force yaw 0.02 10\", \"t=30 wind 2 90 20 moderate\", \"t=40 clear\"; add target=command to add it to the commands sent.")] = None,
    allow_command_disturb: Annotated[bool, typer.Option("--allow-command-disturb", help="Let `gcs disturb --target command` add disturbances to the commands this flight sends (refused otherwise).")] = False,
    disturb_endpoint: Annotated[str, typer.Option("--disturb-endpoint", help="Zenoh endpoint this flight listens on for `gcs disturb --target command` (none: only its --zenoh endpoints).")] = DEFAULT_COMMAND_ENDPOINT,
    vehicles: Annotated[int | None, typer.Option("--vehicles", min=1, max=MAX_FLEET, help="Fly N vehicles drone1..droneN (MAVLink ports 14550..14550+N-1, or --mavlink's port up) in a formation inside the geofence; with --sim one plant simulates them all. (default: one vehicle, or the config's [[vehicle]] tables)")] = None,
    spacing: Annotated[float | None, typer.Option("--spacing", help="With --vehicles: clearance between neighbouring vehicles' paths, m. (default: 1.0)")] = None,
    gains: Annotated[str | None, typer.Option("--gains", help="Gain set: paper (Tables 1-2 exactly), tuned (the SITL airframe's, made by gcs tune) or a gain file from gcs tune. (default: with --sim tuned, unless the config sets gains; else the config's, the paper's by default)")] = None,
) -> None:
    """Fly a trajectory: connect, pre-flight checks, arm, take off, approach the start, track, land, record.

    Exit 0 only for a completed flight. Ctrl-C lands under control; a second Ctrl-C leaves the vehicle
    holding position and exits.
    """
    from gcs.runtime.flight import FlightInterrupted

    holder = _Interrupts()
    # Signal-safe: the handler only counts and passes the count on (Flight.interrupt counts too);
    # the start-up checks it between its steps and the loop acts on it. Raising from the handler
    # could land anywhere, e.g. inside the clean-up of a half-started plant or viewer.
    previous = signal.signal(signal.SIGINT, holder.on_sigint)
    try:
        _fly(holder, controller=controller, traj=traj, duration=duration, traj_param=traj_param, sim=sim,
             lockstep=lockstep, autopilot=autopilot, airframe=airframe, seed=seed, mavlink=mavlink,
             mocap_key=mocap_key, zenoh_connect=zenoh_connect, zenoh_listen=zenoh_listen, viewer=viewer,
             viewer_url=viewer_url, record=record, config=config, vehicle=vehicle, loop_mode=loop_mode, quiet=quiet,
             disturb=disturb, allow_command_disturb=allow_command_disturb, disturb_endpoint=disturb_endpoint,
             vehicles=vehicles, spacing=spacing, record_suffix=record_suffix, gains=gains)
    except KeyboardInterrupt:  # a Ctrl-C that arrived before this handler was installed
        raise FlightInterrupted("Ctrl-C before the flight started: stopped; nothing was commanded") from None
    finally:
        signal.signal(signal.SIGINT, previous)


class _Interrupts:
    """The operator's Ctrl-C presses, and the flight (or fleet) to pass them to once it exists."""

    def __init__(self) -> None:
        self.count = 0
        self.target: Any = None

    def on_sigint(self, _signum: int, _frame: Any) -> None:
        self.count += 1
        target = self.target
        if target is not None:
            target.interrupt()

    def attach(self, target: Any) -> None:
        """From now on Ctrl-C goes to ``target``; stop here if it was pressed before (nothing sent yet)."""
        from gcs.runtime.flight import FlightInterrupted

        self.target = target
        if self.count:
            raise FlightInterrupted("Ctrl-C before the flight started: stopped; nothing was commanded")


def _fly(holder: _Interrupts, *, controller: Controller | None, traj: str | None, duration: float | None,
         traj_param: list[str] | None, sim: bool, lockstep: bool, autopilot: Autopilot | None, airframe: str | None,
         seed: int | None, mavlink: str | None, mocap_key: list[str] | None, zenoh_connect: list[str] | None,
         zenoh_listen: list[str] | None, viewer: str | None, viewer_url: str | None, record: Path | None,
         config: Path | None, vehicle: str | None, loop_mode: LoopMode | None, quiet: bool,
         disturb: list[str] | None = None, allow_command_disturb: bool = False,
         disturb_endpoint: str = "none", vehicles: int | None = None, spacing: float | None = None,
         record_suffix: bool = False, gains: str | None = None) -> None:
    from gcs.core.gain_sets import with_gain_set
    from gcs.record.recorder import default_run_dir, remove_unused_record_dir
    from gcs.runtime.flight import Flight

    if not sim and (autopilot is not None or airframe is not None or seed is not None):
        raise FlyUsageError("--autopilot, --airframe and --seed describe the SITL plant: they need --sim")
    if spacing is not None and vehicles is None:
        raise FlyUsageError("--spacing places the vehicles of --vehicles N: it needs --vehicles")
    if vehicles is not None or _is_fleet_file(config):
        fleet = build_fleet_configs(
            config=config, vehicles=vehicles, spacing=spacing, controller=controller.value if controller else None,
            traj=traj, duration=duration, traj_param=traj_param, mavlink=mavlink, mocap_key=mocap_key,
            zenoh_connect=zenoh_connect, zenoh_listen=zenoh_listen, viewer=viewer, viewer_url=viewer_url,
            record=record, vehicle=vehicle, loop_mode=loop_mode.value if loop_mode else None, sim=sim,
            lockstep=lockstep, disturb=disturb)
        fleet = [with_gain_set(f, gains, sim_airframe=_sim_airframe(f, airframe) if sim else None) for f in fleet]
        _fly_fleet(holder, fleet, sim=sim, lockstep=lockstep, quiet=quiet, allow_command_disturb=allow_command_disturb,
                   sim_overrides={"autopilot": autopilot.value if autopilot else None, "airframe": airframe,
                                  "seed": seed}, record_suffix=record_suffix)
        return
    cfg = build_config(config=config, controller=controller.value if controller else None, traj=traj,
                       duration=duration, traj_param=traj_param, mavlink=mavlink, mocap_key=mocap_key,
                       zenoh_connect=zenoh_connect, zenoh_listen=zenoh_listen, viewer=viewer, viewer_url=viewer_url,
                       record=record, vehicle=vehicle, loop_mode=loop_mode.value if loop_mode else None,
                       sim=sim, lockstep=lockstep, disturb=disturb)
    cfg = with_gain_set(cfg, gains, sim_airframe=_sim_airframe(cfg, airframe) if sim else None)
    cfg = with_record_dir(cfg, suffix=record_suffix)
    record_dir = cfg.record.dir if cfg.record.dir is not None else default_run_dir(
        cfg.record.root, cfg.controller, cfg.trajectory.name)

    out = Console()
    err = Console(stderr=True)
    show_progress = not quiet and err.is_terminal
    expected = Flavour(autopilot.value) if autopilot is not None else None
    child = None
    meta: dict[str, Any] = {}
    if sim:
        from gcs.io.sim_child import TRUTH_FILE, SimChild, plant_config_for_flight

        plant_cfg = plant_config_for_flight(
            cfg, lockstep=lockstep, truth_log=Path(record_dir) / TRUTH_FILE,
            overrides={"autopilot": autopilot.value if autopilot else None, "airframe": airframe, "seed": seed})
        expected = Flavour(plant_cfg["autopilot"])
        child = SimChild(plant_cfg)
        meta["sim"] = {k: plant_cfg.get(k) for k in ("autopilot", "airframe", "seed", "lockstep")}

    live: Live | None = None

    def log(kind: str, line: str) -> None:
        if quiet:
            return
        style = {"error": "bold red", "abort": "bold red", "warning": "yellow", "failsafe": "yellow",
                 "disturbance": "magenta"}.get(kind, "")
        (live.console if live is not None else err).print(Text(line, style=style))

    def progress(line: str) -> None:
        if live is not None:
            live.update(Text(line), refresh=True)

    flight = Flight(cfg, record_dir=Path(record_dir), expected_flavour=expected, log=log,
                    progress=progress if show_progress else None,
                    plant_alive=(lambda: child.alive) if child is not None else None,
                    plant_stderr=child.stderr_tail if child is not None else None, meta=meta,
                    allow_command_disturb=allow_command_disturb,
                    command_disturb_endpoint=None if disturb_endpoint == "none" else check_endpoint(disturb_endpoint))
    # The plan is accepted (Flight checks it): now what the machine must give it, before a word is printed.
    check_environment([cfg], sim=sim)
    if not quiet:
        where = f"SITL plant ({expected.value if expected else 'px4'}{', lockstep' if lockstep else ''})" if sim \
            else cfg.mavlink.connection
        err.print(f"flying {cfg.trajectory.name} for {flight.duration_s:g} s with {cfg.controller} "
                  f"(gains: {cfg.describe_gains()}) via {where}; recording to {record_dir}")

    holder.attach(flight)
    # Created only once the plan is accepted; the plant writes truth.csv into it from its first step.
    created = not Path(record_dir).exists()
    Path(record_dir).mkdir(parents=True, exist_ok=True)

    def start_plant() -> None:
        if child is not None:
            child.start()  # Ctrl-C meanwhile is counted; the loop stops before takeoff

    with ExitStack() as stack:
        if created:
            # A flight that never opened its recording (a port in use, a plant that did not start)
            # leaves no folder behind.
            stack.callback(remove_unused_record_dir, Path(record_dir))
        if child is not None:
            stack.callback(child.stop)
        if show_progress:
            live = stack.enter_context(Live(Text(""), console=err, auto_refresh=False, transient=True))
        result = flight.run(start_plant=start_plant if child is not None else None)
    # The plant has stopped here: its truth log is complete.
    print_summary(out, result, cfg)
    sys.stdout.flush()
    result.raise_if_not_completed()
