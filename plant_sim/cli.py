"""``gcs sim`` / ``plant-sim``: start the SITL plant standalone — one vehicle or a fleet.

One command function, :func:`sim`: ``gcs.cli`` registers it as ``gcs sim``, and a standalone
app runs it as the ``plant-sim`` console script (:func:`main`). Options build a
:class:`~plant_sim.config.PlantConfig`: ``--config FILE.toml`` first, then every option
given on the command line overrides it. A config with ``[[vehicle]]`` entries is a fleet
(:class:`~plant_sim.config.FleetConfig`, run by :class:`~plant_sim.fleet.Fleet`): the
options then override the top level and every vehicle (``--seed S`` gives vehicle i the
seed S + i; ``--vehicle`` and ``--mavlink`` name one vehicle and are refused). It prints
where it listens and what it publishes, then ``plant ready`` once Zenoh and MAVLink are
open (for every vehicle); SIGINT / SIGTERM stop it cleanly (truth logs flushed, sessions
closed, exit 0). A fleet vehicle whose loop raises stops the whole fleet (exit 1).
"""

from __future__ import annotations

import signal
import sys
import threading
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

from gcs.wire.console import exit_codes_epilog
from plant_sim.config import (
    PlantConfigError,
    SourceConfig,
    is_fleet,
    make_config,
    make_fleet_config,
    read_toml,
)

_SOURCE_FIELDS = tuple(SourceConfig.model_fields)


class Flavour(StrEnum):
    px4 = "px4"
    ardupilot = "ardupilot"


def parse_source(spec: str) -> dict[str, Any]:
    """``key=K,frame=enu,rate_hz=120,...`` -> a source dict (validated later by PlantConfig).

    Vectors use ``:`` (``bias_enu_m=0.01:0:0``), lists of windows ``;``
    (``dropouts=1.0:1.5;3:3.2``).
    """
    out: dict[str, Any] = {}
    for item in filter(None, (p.strip() for p in spec.split(","))):
        name, eq, value = item.partition("=")
        name = name.strip()
        if not eq:
            raise PlantConfigError(f"--source item {item!r} is not NAME=VALUE (names: {', '.join(_SOURCE_FIELDS)})")
        if name not in _SOURCE_FIELDS:
            raise PlantConfigError(f"--source has unknown field {name!r} (allowed: {', '.join(_SOURCE_FIELDS)})")
        try:
            if name == "bias_enu_m":
                out[name] = [float(c) for c in value.split(":")]
            elif name == "dropouts":
                out[name] = [[float(c) for c in w.split(":")] for w in value.split(";") if w.strip()]
            else:
                out[name] = value.strip()
        except ValueError:
            raise PlantConfigError(f"--source field {name}={value!r} is not a number list") from None
    return out


_ONE_VEHICLE_OPTIONS = {"vehicle": "--vehicle", "mavlink": "--mavlink"}


def build_config_dict(config: Path | None, overrides: dict[str, Any]) -> dict[str, Any]:
    """The config file's data with the command line's overrides applied (``None`` values skipped).

    In a fleet (``[[vehicle]]`` entries) an override replaces the key at the top level and in
    every entry, so that it holds for every vehicle; ``--vehicle``/``--mavlink`` are refused.
    """
    data = read_toml(config) if config is not None else {}
    fleet = is_fleet(data)
    for k, v in overrides.items():
        if v is None:
            continue
        if fleet and k in _ONE_VEHICLE_OPTIONS:
            raise PlantConfigError(
                f"{_ONE_VEHICLE_OPTIONS[k]} names one vehicle, but {config} is a fleet: set {k} in each "
                "[[vehicle]] entry instead")
        if k in ("px4", "ardupilot"):
            data[k] = {**data.get(k, {}), **v}
        else:
            data[k] = v
        if fleet:
            for entry in data["vehicle"]:
                if not isinstance(entry, dict):
                    continue  # make_fleet_config names it
                if k in ("px4", "ardupilot") and isinstance(entry.get(k), dict):
                    entry[k] = {**entry[k], **v}
                else:
                    entry.pop(k, None)
    return data


def sim(
    autopilot: Annotated[
        Flavour | None, typer.Option("--autopilot", help="Autopilot flavour: px4 or ardupilot. (default: px4)")
    ] = None,
    airframe: Annotated[
        str | None, typer.Option("--airframe", help="Airframe name: indoor (default), heavy or paper (the paper's "
                                            "platform: plant_sim/README.md).")
    ] = None,
    vehicle: Annotated[
        str | None, typer.Option("--vehicle", help="Vehicle name, the key prefix sim/NAME/... (default: drone1)")
    ] = None,
    source: Annotated[
        list[str] | None,
        typer.Option(
            "--source",
            help="A mocap source (repeatable; replaces the config's sources): comma-separated NAME=VALUE of "
            "key, frame (enu|ned|yup), frame_id, rate_hz, noise_pos_m, noise_att_rad, latency_s, clock_offset_s, "
            "bias_enu_m (X:Y:Z), dropouts (T0:T1;T0:T1), occlusion_rate_hz, occlusion_mean_s. E.g. "
            "key=vrpn_mocap/drone1/pose,frame=enu,rate_hz=120,noise_pos_m=0.0005,latency_s=0.004. "
            "(default: vrpn_mocap/VEHICLE/pose, enu, 120 Hz, 0.3 mm, 0.002 rad, 4 ms)",
        ),
    ] = None,
    rate: Annotated[float | None, typer.Option("--rate", help="I/O (lockstep) rate, Hz. (default: 120)")] = None,
    physics_rate: Annotated[
        float | None, typer.Option("--physics-rate", help="Physics integration rate, Hz. (default: 960)")
    ] = None,
    mavlink: Annotated[
        str | None,
        typer.Option("--mavlink", help="MAVLink connection (pymavlink syntax). (default: udpout:127.0.0.1:14550)"),
    ] = None,
    zenoh_listen: Annotated[
        list[str] | None,
        typer.Option("--zenoh-listen", help="Zenoh endpoint to listen on (repeatable). (default: tcp/127.0.0.1:7447)"),
    ] = None,
    zenoh_connect: Annotated[
        list[str] | None, typer.Option("--zenoh-connect", help="Zenoh endpoint to connect to (repeatable).")
    ] = None,
    lockstep: Annotated[
        bool | None,
        typer.Option(
            "--lockstep/--no-lockstep",
            help="Lockstep: be the clock master on sim/VEHICLE/clock and wait for the ground station's "
            "setpoint every step (docs/PROTOCOL.md). (default: real time)",
        ),
    ] = None,
    lockstep_timeout: Annotated[
        float | None,
        typer.Option(
            "--lockstep-timeout", help="Wall seconds without an answer before free-running at real time. (default: 5)"
        ),
    ] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Seed of all randomness (same seed, same flight). (default: 0)")] = None,
    duration: Annotated[
        float | None, typer.Option("--duration", help="Stop after this many sim seconds. (default: until stopped)")
    ] = None,
    truth_log: Annotated[
        Path | None,
        typer.Option(
            "--truth-log",
            help="Write the true state to this CSV once per step. In a fleet, {vehicle} in the path becomes "
            "each vehicle's name (e.g. truth_{vehicle}.csv).",
        ),
    ] = None,
    signing_key: Annotated[
        Path | None,
        typer.Option(
            "--signing-key",
            help="MAVLink 2 signing key file (64 hex digits, or a passphrase whose SHA-256 is the key); "
            "unsigned or wrongly signed messages are then rejected.",
        ),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(
            "--config",
            help="A PlantConfig TOML file; the options above override it. A file with [[vehicle]] entries is a "
            "fleet: N vehicles in this one process (one Zenoh session, a thread and a MAVLink link each; "
            "top-level keys are every vehicle's defaults).",
        ),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="Print only 'plant ready' and errors.")] = False,
) -> None:
    """Run the SITL plant: a quadrotor that speaks MAVLink like PX4/ArduPilot and publishes mocap over Zenoh.

    One vehicle, or a fleet: a --config file with [[vehicle]] entries simulates every vehicle in this
    process, each with its own MAVLink link, mocap keys and lockstep clock sim/NAME/clock.
    It prints where it listens and what it publishes, then `plant ready` once Zenoh and MAVLink are open
    (for every vehicle). Ctrl-C (or SIGTERM) stops it cleanly.
    """
    overrides: dict[str, Any] = {
        "autopilot": autopilot.value if autopilot is not None else None,
        "airframe": airframe,
        "vehicle": vehicle,
        "sources": [parse_source(s) for s in source] if source else None,
        "rate_hz": rate,
        "physics_rate_hz": physics_rate,
        "mavlink": mavlink,
        "zenoh_listen": list(zenoh_listen) if zenoh_listen else None,
        "zenoh_connect": list(zenoh_connect) if zenoh_connect else None,
        "lockstep": lockstep,
        "lockstep_timeout_s": lockstep_timeout,
        "seed": seed,
        "duration_s": duration,
        "truth_log": str(truth_log) if truth_log is not None else None,
        "signing_key": str(signing_key) if signing_key is not None else None,
    }
    data = build_config_dict(config, overrides)
    if zenoh_connect and "zenoh_listen" not in data:
        # Connecting to a router/bridge (often on the default port): do not also claim the default listen port.
        data["zenoh_listen"] = []
    if is_fleet(data):
        _run_fleet(data, quiet)
    else:
        _run_one(data, quiet)


def _printer(quiet: bool) -> Any:
    def out(line: str) -> None:
        if not quiet:
            print(line, flush=True)

    return out


def _signals_to(stop: threading.Event) -> dict[int, Any]:
    def _stop(signum: int, frame: Any) -> None:
        stop.set()

    return {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}


def _restore(previous: dict[int, Any]) -> None:
    for s, h in previous.items():
        signal.signal(s, h)


def _stats_line(stats: Any) -> str:
    return (
        f"{stats.steps} steps, {stats.sim_time_s:.3f} s sim in {stats.wall_time_s:.3f} s wall "
        f"({stats.sim_per_wall:.2f}x), overruns {stats.overruns}, lockstep timeouts {stats.lockstep_timeouts}"
    )


#: What moves a plant off a port another program holds.
PORT_HINT = "another gcs sim or gcs fly --sim? give this plant another with --zenoh-listen tcp/127.0.0.1:PORT"


def _open(plant: Any) -> None:
    from gcs.wire.zenoh_conf import ZenohPortInUse

    try:
        plant.open()
    except ZenohPortInUse as exc:
        raise exc.with_hint(PORT_HINT) from None


def _run_one(data: dict[str, Any], quiet: bool) -> None:
    cfg = make_config(data)

    from plant_sim.runner import Plant

    out = _printer(quiet)
    plant = Plant(cfg)
    stop = threading.Event()
    previous = _signals_to(stop)
    try:
        _open(plant)
        for line in plant.describe():
            out(line)
        print("plant ready", flush=True)
        stats = plant.run(stop)
    finally:
        plant.close()
        _restore(previous)
    out("plant stopped: " + _stats_line(stats))
    if not quiet:
        nonzero = {k: v for k, v in sorted(stats.counters.items()) if v}
        out("counters: " + ", ".join(f"{k}={v}" for k, v in nonzero.items()))


def _run_fleet(data: dict[str, Any], quiet: bool) -> None:
    cfg = make_fleet_config(data)

    from plant_sim.fleet import Fleet

    out = _printer(quiet)
    fleet = Fleet(cfg)
    stop = threading.Event()
    previous = _signals_to(stop)
    try:
        _open(fleet)
        for line in fleet.describe():
            out(line)
        print("plant ready", flush=True)
        stats = fleet.run(stop)
    finally:
        fleet.close()
        _restore(previous)
    for name, st in stats.vehicles.items():
        out(f"plant {name} stopped: " + _stats_line(st))
        if not quiet:
            nonzero = {k: v for k, v in sorted(st.counters.items()) if v}
            out(f"{name} counters: " + ", ".join(f"{k}={v}" for k, v in nonzero.items()))


#: Exit codes of `gcs sim` / `plant-sim` (as its --help lists them).
SIM_EXIT_CODES = exit_codes_epilog(0, 1, 2, 4, notes={
    0: "stopped by Ctrl-C or SIGTERM (or --duration reached), cleanly",
    1: "a fleet vehicle's loop failed (every vehicle was stopped), or a bug",
    4: "a port it must listen on is in use (--zenoh-listen, --mavlink)"})

_standalone = typer.Typer(
    name="plant-sim",
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
    context_settings={"help_option_names": ["-h", "--help"], "token_normalize_func": str.lower},
    help=sim.__doc__,
)
_standalone.command(epilog=SIM_EXIT_CODES)(sim)


def main() -> None:
    """The ``plant-sim`` console script: the same command as ``gcs sim``, with the same errors."""
    import typer.main

    from gcs.wire.console import debug_from, polish, run

    args = sys.argv[1:]
    debug = debug_from(args)
    command = typer.main.get_command(_standalone)
    polish(command)
    sys.exit(run(command, args, prog_name="plant-sim", debug=debug))
