"""``gcs disturb``: poke a flying vehicle from another terminal (the paper's pen and fan).

Requests go over Zenoh to the plant's queryable (``sim/V/disturb``) or, with
``--target command``, to a flying ground station that was started allowing it
(``gcs/V/disturb``). The command prints the acknowledgement with the sim time the
disturbance took effect, or fails with one clear sentence when nothing answers.
"""

from __future__ import annotations

import json
import time
import uuid
from enum import StrEnum
from typing import Annotated, Any

import typer

from gcs.io.disturb_zenoh import DEFAULT_COMMAND_ENDPOINT
from gcs.wire import simproto
from gcs.wire.console import exit_codes_epilog
from gcs.wire.errors import EXIT_FAILED, EnvironmentProblem, UserFacingError
from gcs.wire.zenoh_conf import DEFAULT_ENDPOINT, as_options, open_session


class DisturbError(UserFacingError, RuntimeError):
    """The receiver refused the request (exit 3)."""

    exit_code = EXIT_FAILED


class NoAnswer(EnvironmentProblem):
    """Nothing answered the request before the timeout (exit 4): no plant or flight reachable."""


class Target(StrEnum):
    plant = "plant"
    command = "command"


class Turbulence(StrEnum):
    none = "none"
    light = "light"
    moderate = "moderate"
    severe = "severe"


class Axis(StrEnum):
    x = "x"
    y = "y"
    z = "z"
    yaw = "yaw"


#: The exit codes of every `gcs disturb` command (its --help lists them).
DISTURB_EXIT_CODES = exit_codes_epilog(0, 2, 3, 4, notes={
    0: "acknowledged: the disturbance took effect",
    2: "a bad value or option; nothing was sent",
    3: "the receiver refused it (a flight without --allow-command-disturb, a value it does not take)",
    4: "nothing answered before --timeout (no plant or flight reachable), or the --zenoh-listen port is in use"})

disturb_app = typer.Typer(
    help="Inject a disturbance into a flying vehicle (SITL plant by default).\n\n"
    "Axes and directions are in the ENU world frame. Each request is acknowledged with the sim time "
    "it took effect; with no answer before --timeout the command fails (exit 4); a refusal exits 3.",
    no_args_is_help=True,
    epilog=DISTURB_EXIT_CODES,
)

VehicleOpt = Annotated[str, typer.Option("--vehicle", help="Vehicle name (the key prefix sim/NAME/...).")]
ConnectOpt = Annotated[
    list[str] | None,
    typer.Option("--zenoh-connect", help=f"Zenoh endpoint to connect to (repeatable). Default {DEFAULT_ENDPOINT} (the plant), "
                      f"or {DEFAULT_COMMAND_ENDPOINT} with --target command (the flight's own endpoint)."),
]
ListenOpt = Annotated[list[str] | None, typer.Option("--zenoh-listen", help="Zenoh endpoint to listen on (repeatable).")]
TargetOpt = Annotated[
    Target,
    typer.Option(
        "--target",
        help="plant: the SITL plant's physics. command: added by a flying `gcs fly` to the commands it sends "
        "(refused unless that flight was started with --allow-command-disturb).",
    ),
]
TimeoutOpt = Annotated[float, typer.Option("--timeout", min=0.1, help="Seconds to wait for the acknowledgement.")]


def connect_endpoints(target: Target, connect: list[str] | None, listen: list[str] | None) -> list[str]:
    """Where the CLI connects: the given endpoints; none if it only listens; else the default of
    the target. The flight's command queryable listens on its own loopback endpoint (the SITL plant,
    a Zenoh peer, does not forward between the flight and this CLI), so --target command defaults
    to :data:`DEFAULT_COMMAND_ENDPOINT`, the plant to :data:`DEFAULT_ENDPOINT`."""
    if connect:
        return list(connect)
    if listen:
        return []
    return [DEFAULT_ENDPOINT if target is Target.plant else DEFAULT_COMMAND_ENDPOINT]


def send_disturbance(
    dist: simproto.Disturbance,
    *,
    vehicle: str = simproto.DEFAULT_VEHICLE,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    target: Target = Target.plant,
    timeout_s: float = 3.0,
) -> dict[str, Any]:
    """Send one request and return the acknowledgement (raises :class:`DisturbError`)."""
    dist.validate()
    key = simproto.disturb_key(vehicle) if target is Target.plant else simproto.command_disturb_key(vehicle)
    eps = connect_endpoints(target, connect, listen)
    deadline = time.monotonic() + timeout_s
    session = open_session(as_options(connect=eps, listen=list(listen or [])))
    try:
        querier = session.declare_querier(key, timeout=max(0.1, timeout_s))
        try:
            # Wait until a queryable is routed to us: a get sent before that reaches nobody, and
            # retrying a get could apply an impulse twice.
            while not querier.matching_status.matching:
                if time.monotonic() > deadline:
                    raise NoAnswer(
                        f"nothing answered on {key} within {timeout_s:g} s: is the "
                        f"{'plant (gcs sim / gcs fly --sim)' if target is Target.plant else 'flight (gcs fly)'} "
                        f"running and reachable at {', '.join(eps or list(listen or []))}?"
                    )
                time.sleep(0.01)
            replies = list(querier.get(payload=dist.to_json()))
        finally:
            querier.undeclare()
    finally:
        session.close()
    for reply in replies:
        if reply.ok is None:
            continue
        try:
            body = json.loads(reply.ok.payload.to_bytes())
        except (json.JSONDecodeError, UnicodeDecodeError):
            continue
        if not body.get("ok"):
            raise DisturbError(f"{key} refused the disturbance: {body.get('error', 'no reason given')}")
        return dict(body)
    raise NoAnswer(f"no acknowledgement on {key} within {timeout_s:g} s (the receiver is there but did not answer)")


def _run(dist: simproto.Disturbance, vehicle: str, connect: list[str] | None, listen: list[str] | None,
         target: Target, timeout_s: float) -> None:
    try:
        dist.validate()
    except simproto.DisturbanceError as exc:
        raise typer.BadParameter(str(exc)) from exc
    ack = send_disturbance(dist, vehicle=vehicle, connect=connect, listen=listen, target=target, timeout_s=timeout_s)
    flight_t = ack.get("flight_time_s")
    if isinstance(flight_t, int | float) and not isinstance(flight_t, bool):
        # A flight's answer: on its own clock, the time its console and events.jsonl show.
        typer.echo(f"acknowledged: {dist.kind} applied at flight time {flight_t:.3f} s (tick {ack.get('step', '?')}) "
                   f"on {vehicle} [{target.value}]")
        return
    typer.echo(f"acknowledged: {dist.kind} applied at sim time {ack.get('sim_time_s', float('nan')):.3f} s "
               f"(step {ack.get('step', '?')}) on {vehicle} [{target.value}]")


def _new_id() -> str:
    return uuid.uuid4().hex[:12]


@disturb_app.command(epilog=DISTURB_EXIT_CODES)
def impulse(
    axis: Annotated[Axis, typer.Option("--axis", help="x, y, z (m/s) or yaw (rad/s).")],
    value: Annotated[float, typer.Option("--value", help="Velocity change: m/s, or rad/s for yaw.")],
    vehicle: VehicleOpt = simproto.DEFAULT_VEHICLE,
    zenoh_connect: ConnectOpt = None,
    zenoh_listen: ListenOpt = None,
    target: TargetOpt = Target.plant,
    timeout: TimeoutOpt = 3.0,
) -> None:
    """A velocity kick (the paper's pen poke)."""
    _run(simproto.Disturbance(kind="impulse", axis=axis.value, value=value, id=_new_id(), source="cli"),
         vehicle, zenoh_connect, zenoh_listen, target, timeout)


@disturb_app.command(epilog=DISTURB_EXIT_CODES)
def force(
    axis: Annotated[Axis, typer.Option("--axis", help="x, y, z (N) or yaw (N*m about world z).")],
    value: Annotated[float, typer.Option("--value", help="Force in N, or torque in N*m for yaw.")],
    duration: Annotated[float, typer.Option("--duration", min=0.0, help="How long it acts, s.")],
    vehicle: VehicleOpt = simproto.DEFAULT_VEHICLE,
    zenoh_connect: ConnectOpt = None,
    zenoh_listen: ListenOpt = None,
    target: TargetOpt = Target.plant,
    timeout: TimeoutOpt = 3.0,
) -> None:
    """A force or torque held for a while (the paper's fan on yaw)."""
    _run(simproto.Disturbance(kind="force", axis=axis.value, value=value, duration_s=duration, id=_new_id(),
                              source="cli"), vehicle, zenoh_connect, zenoh_listen, target, timeout)


@disturb_app.command(epilog=DISTURB_EXIT_CODES)
def wind(
    speed: Annotated[float, typer.Option("--speed", min=0.0, help="Steady wind speed, m/s.")],
    direction: Annotated[float, typer.Option("--direction", help="Direction the air moves toward, degrees "
                                                                 "counter-clockwise from +x (east).")],
    duration: Annotated[float | None, typer.Option("--duration", min=0.0, help="Seconds; default until cleared.")] = None,
    turbulence: Annotated[Turbulence, typer.Option("--turbulence", help="Dryden turbulence level.")] = Turbulence.none,
    vehicle: VehicleOpt = simproto.DEFAULT_VEHICLE,
    zenoh_connect: ConnectOpt = None,
    zenoh_listen: ListenOpt = None,
    target: TargetOpt = Target.plant,
    timeout: TimeoutOpt = 3.0,
) -> None:
    """Steady wind plus turbulence, coupled through drag."""
    _run(simproto.Disturbance(kind="wind", speed_mps=speed, direction_deg=direction, duration_s=duration,
                              turbulence=turbulence.value, id=_new_id(), source="cli"),
         vehicle, zenoh_connect, zenoh_listen, target, timeout)


@disturb_app.command(epilog=DISTURB_EXIT_CODES)
def clear(
    vehicle: VehicleOpt = simproto.DEFAULT_VEHICLE,
    zenoh_connect: ConnectOpt = None,
    zenoh_listen: ListenOpt = None,
    target: TargetOpt = Target.plant,
    timeout: TimeoutOpt = 3.0,
) -> None:
    """Remove every active force and wind."""
    _run(simproto.Disturbance(kind="clear", id=_new_id(), source="cli"), vehicle, zenoh_connect, zenoh_listen,
         target, timeout)
