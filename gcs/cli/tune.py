"""``gcs tune``: fly the identification manoeuvre, fit a model per channel, design the gains of every
law to one bandwidth per channel, and write them as a configuration ``gcs fly --config`` and
``gcs experiment --gains`` accept. The work is in :mod:`gcs.tools.tune`; this module is the command line.
"""

from __future__ import annotations

import signal
import sys
from contextlib import ExitStack
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.live import Live
from rich.table import Table
from rich.text import Text

from gcs.cli.fly import Autopilot, FlyUsageError, _Interrupts, build_config

_LAW_CHOICES = ("hodfc", "pid", "adrc", "all")


def tune(
    out: Annotated[Path, typer.Option("--out", help="The gain file to write (TOML; never replaced). A plot of the "
                                                    "fits goes beside it as <name>-fit.png.")],
    controller: Annotated[str, typer.Option("--controller", help="Which laws to design: hodfc, pid, adrc or all.")]
    = "all",
    sim: Annotated[bool, typer.Option("--sim", help="Tune the SITL plant, started as a child process.")] = False,
    lockstep: Annotated[bool, typer.Option("--lockstep", help="With --sim: in lockstep (deterministic).")] = False,
    airframe: Annotated[str | None, typer.Option("--airframe", help="With --sim: the airframe. (default: indoor)")]
    = None,
    autopilot: Annotated[Autopilot | None, typer.Option("--autopilot", help="With --sim: px4 or ardupilot. "
                                                                           "(default: px4)")] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="With --sim: the plant's seed. (default: 0)")] = None,
    mavlink: Annotated[str | None, typer.Option("--mavlink", help="MAVLink connection, pymavlink syntax. "
                                                                  "(default: udpin:127.0.0.1:14550)")] = None,
    mocap_key: Annotated[list[str] | None, typer.Option("--mocap-key", help="Mocap source key (repeatable). "
                                                                            "(default: vrpn_mocap/VEHICLE/pose)")]
    = None,
    zenoh_connect: Annotated[list[str] | None, typer.Option("--zenoh-connect", help="Zenoh endpoint to connect to "
                                                                                    "(repeatable). (default: "
                                                                                    "tcp/127.0.0.1:7447)")] = None,
    config: Annotated[Path | None, typer.Option("--config", help="Flight configuration TOML: connections, mocap, "
                                                                 "limits, geofence, failsafes, take-off height.")]
    = None,
    bandwidth: Annotated[float | None, typer.Option("--bandwidth", min=0.05, max=50.0,
                                                    help="Design every channel for this bandwidth, rad/s, instead "
                                                         "of the largest the delay and the noise allow.")] = None,
    amplitude: Annotated[float, typer.Option("--amplitude", min=0.05, max=3.0,
                                             help="Scale of the manoeuvre's doublets (1: 0.3 m/s horizontally, "
                                                  "0.2 m/s vertically, 0.5 rad/s in yaw).")] = 1.0,
    record: Annotated[Path | None, typer.Option("--record", help="Record the manoeuvre into DIR. (default: a new "
                                                                 "folder under recordings/)")] = None,
    from_recording: Annotated[Path | None, typer.Option("--from", help="Fly nothing: fit and design from the "
                                                                       "recording of an earlier gcs tune.")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No live progress line and no event log.")] = False,
) -> None:
    """Identify the vehicle, then design the gains: take off, hold, fly velocity doublets on z, yaw,
    x and y (within the limits and the geofence), land; fit gain, lag and delay per channel; design
    HODFC, PID and ADRC to one bandwidth per channel; write FILE.toml.

    Works on a real vehicle exactly as on the SITL: the same connections, pre-flight checks, limits,
    geofence and failsafes as gcs fly, and Ctrl-C lands. Exit 0 only when the gain file was written.
    """
    from gcs.runtime.flight import FlightInterrupted

    holder = _Interrupts()
    previous = signal.signal(signal.SIGINT, holder.on_sigint)
    try:
        _tune(holder, out=out, controller=controller, sim=sim, lockstep=lockstep, airframe=airframe,
              autopilot=autopilot, seed=seed, mavlink=mavlink, mocap_key=mocap_key, zenoh_connect=zenoh_connect,
              config=config, bandwidth=bandwidth, amplitude=amplitude, record=record, from_recording=from_recording,
              quiet=quiet)
    except KeyboardInterrupt:
        raise FlightInterrupted("Ctrl-C before the manoeuvre started: stopped; nothing was commanded") from None
    finally:
        signal.signal(signal.SIGINT, previous)


def _laws(controller: str) -> tuple[str, ...]:
    name = controller.strip().lower()
    if name not in _LAW_CHOICES:
        raise FlyUsageError(f"--controller {controller!r} must be one of {', '.join(_LAW_CHOICES)}")
    return ("hodfc", "pid", "adrc") if name == "all" else (name,)


def _check_out(out: Path) -> None:
    from gcs.tools.tune.session import TuneError

    if out.exists():
        raise TuneError(f"--out {out} exists already; give another name (gcs tune never replaces a file)")
    if not out.parent.is_dir():
        raise TuneError(f"--out {out}: the folder {out.parent} does not exist")
    plot = out.with_name(out.stem + "-fit.png")
    if plot.exists():
        raise TuneError(f"{plot} exists already; give another --out (gcs tune never replaces a file)")


def _tune(holder: _Interrupts, *, out: Path, controller: str, sim: bool, lockstep: bool, airframe: str | None,
          autopilot: Autopilot | None, seed: int | None, mavlink: str | None, mocap_key: list[str] | None,
          zenoh_connect: list[str] | None, config: Path | None, bandwidth: float | None, amplitude: float,
          record: Path | None, from_recording: Path | None, quiet: bool) -> None:
    from gcs.tools.tune.manoeuvre import Manoeuvre
    from gcs.tools.tune.session import (
        describe_vehicle,
        fit_and_write,
        manoeuvre_config,
        recorded_manoeuvre,
        recorded_meta,
        tune_meta,
    )

    laws = _laws(controller)
    _check_out(out)
    console = Console()
    if from_recording is not None:
        if sim or lockstep or mavlink or mocap_key or zenoh_connect or record is not None:
            raise FlyUsageError("--from fits an earlier recording: it flies nothing, so the connection and --sim "
                                "options do not apply")
        manoeuvre, metrics = recorded_manoeuvre(from_recording)
        rate = float(metrics.get("rate_hz") or 120.0)
        meta = {**recorded_meta(metrics), "recording": str(from_recording)}
        result = fit_and_write(from_recording, manoeuvre, out=out, controllers=laws, rate_hz=rate,
                               bandwidth_radps=bandwidth, meta=meta)
        _print(console, result, laws)
        return
    if not sim and (autopilot is not None or airframe is not None or seed is not None):
        raise FlyUsageError("--autopilot, --airframe and --seed describe the SITL plant: they need --sim")
    manoeuvre = Manoeuvre(amplitude)
    base = build_config(config=config, controller=None, traj=None, duration=None, traj_param=None, mavlink=mavlink,
                        mocap_key=mocap_key, zenoh_connect=zenoh_connect, zenoh_listen=None, viewer=None,
                        viewer_url=None, record=record, vehicle=None, loop_mode=None, sim=sim, lockstep=lockstep)
    cfg = manoeuvre_config(base, manoeuvre)
    from gcs.record.recorder import default_run_dir

    record_dir = Path(cfg.record.dir) if cfg.record.dir is not None else default_run_dir(
        cfg.record.root, "tune", cfg.vehicle)
    sim_info = _fly_manoeuvre(holder, cfg, manoeuvre, record_dir=record_dir, sim=sim, lockstep=lockstep,
                              overrides={"autopilot": autopilot.value if autopilot else None, "airframe": airframe,
                                         "seed": seed}, quiet=quiet)
    meta = tune_meta(cfg, manoeuvre, description=describe_vehicle(cfg, sim_info), record_dir=record_dir)
    result = fit_and_write(record_dir, manoeuvre, out=out, controllers=laws, rate_hz=cfg.loop.rate_hz,
                           bandwidth_radps=bandwidth, meta=meta)
    _print(console, result, laws)


def _fly_manoeuvre(holder: _Interrupts, cfg: Any, manoeuvre: Any, *, record_dir: Path, sim: bool, lockstep: bool,
                   overrides: dict[str, Any], quiet: bool) -> dict[str, Any] | None:
    """Fly the manoeuvre (a :class:`gcs.runtime.flight.Flight` with the manoeuvre as its excitation); the
    plant's settings with ``--sim``. Raises the flight's own error when it did not complete (it has
    landed the vehicle, or left it holding after a second Ctrl-C)."""
    from gcs.core.sequencer import Flavour
    from gcs.runtime.flight import Flight

    err = Console(stderr=True)
    show_progress = not quiet and err.is_terminal
    child = None
    expected = None
    sim_info: dict[str, Any] | None = None
    if sim:
        from gcs.io.sim_child import TRUTH_FILE, SimChild, plant_config_for_flight

        plant_cfg = plant_config_for_flight(cfg, lockstep=lockstep, truth_log=record_dir / TRUTH_FILE,
                                            overrides=overrides)
        expected = Flavour(plant_cfg["autopilot"])
        child = SimChild(plant_cfg)
        sim_info = {k: plant_cfg.get(k) for k in ("autopilot", "airframe", "seed", "lockstep")}
    from gcs.tools.tune.session import describe_vehicle, recording_meta

    meta: dict[str, Any] = recording_meta(cfg, manoeuvre, describe_vehicle(cfg, sim_info), sim_info)
    live: Live | None = None

    def log(kind: str, line: str) -> None:
        if quiet:
            return
        style = {"error": "bold red", "abort": "bold red", "warning": "yellow", "failsafe": "yellow"}.get(kind, "")
        (live.console if live is not None else err).print(Text(line, style=style))

    def progress(line: str) -> None:
        if live is not None:
            live.update(Text(line), refresh=True)

    flight = Flight(cfg, record_dir=record_dir, expected_flavour=expected, log=log,
                    progress=progress if show_progress else None,
                    plant_alive=(lambda: child.alive) if child is not None else None,
                    plant_stderr=child.stderr_tail if child is not None else None, meta=meta,
                    excitation=manoeuvre)
    if not quiet:
        where = f"the SITL plant{' (lockstep)' if lockstep else ''}" if sim else cfg.mavlink.connection
        err.print(f"tune: the manoeuvre takes {manoeuvre.duration_s:.0f} s of doublets on "
                  f"{', '.join(manoeuvre.channels)} at {cfg.trajectory.params['height_m']:.2f} m, held by PID "
                  f"with the paper's gains, via {where}; recording to {record_dir}")
    holder.attach(flight)
    record_dir.mkdir(parents=True, exist_ok=True)

    def start_plant() -> None:
        if child is not None:
            child.start()

    with ExitStack() as stack:
        if child is not None:
            stack.callback(child.stop)
        if show_progress:
            live = stack.enter_context(Live(Text(""), console=err, auto_refresh=False, transient=True))
        result = flight.run(start_plant=start_plant if child is not None else None)
    result.raise_if_not_completed()
    return sim_info


def _print(console: Console, result: Any, laws: tuple[str, ...]) -> None:
    from gcs.tools.tune.manoeuvre import CHANNEL_ORDER

    chans = [ch for ch in CHANNEL_ORDER if ch in result.models]
    model = Table(title="identified: speed / command = K e^(-L s) / ((tau1 s + 1)(tau2 s + 1))", title_justify="left")
    for col in ("channel", "K", "tau1 s", "tau2 s", "L ms", "R²", "noise"):
        model.add_column(col, justify="left" if col == "channel" else "right")
    for ch in chans:
        m = result.models[ch]
        noise = f"{m.noise * 1000:.2f} {'mrad' if ch == 'yaw' else 'mm'}"
        model.add_row(ch, f"{m.gain:.3f}", f"{m.tau_s:.3f}", f"{m.tau2_s:.3f}", f"{m.delay_s * 1000:.1f}",
                      f"{m.r2:.3f}", noise)
    console.print(model)
    design = Table(title="designed: bandwidth, placed poles, phase margin (deg) and noise per tick",
                   title_justify="left")
    for col in ("channel", "rad/s", "poles 1/s", *(f"{law} PM" for law in laws), *(f"{law} du" for law in laws)):
        design.add_column(col, justify="left" if col in ("channel", "poles 1/s") else "right")
    for ch in chans:
        d = result.designs[ch]
        poles = ", ".join(f"{p.real:.2f}{p.imag:+.2f}j" if abs(p.imag) > 1e-9 else f"{p.real:.2f}" for p in d.poles)
        design.add_row(ch, f"{d.bandwidth_radps:g}", poles, *(f"{d.phase_margin_deg[law]:.0f}" for law in laws),
                       *(f"{d.noise_du[law]:.4f}" for law in laws))
    console.print(design)
    for law in laws:
        gains = Table(title=f"{law} gains", title_justify="left")
        gains.add_column("channel")
        gains.add_column("parameters")
        for ch in chans:
            g = result.designs[ch].gains[law]
            gains.add_row(ch, ", ".join(f"{k} = {_fmt(v)}" for k, v in g.items()))
        console.print(gains)
    console.print(f"wrote {result.out} and {result.plots[0]} (from the recording {result.record_dir})", soft_wrap=True)
    console.print(f"fly them: gcs fly --config {result.out} ...", soft_wrap=True)
    sys.stdout.flush()


def _fmt(v: Any) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
