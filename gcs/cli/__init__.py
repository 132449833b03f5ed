"""The ``gcs`` command: the app, its console script :func:`main`, and the list of its commands.

Every command is registered here, in :func:`build_app`, and nowhere else: a command module
(``gcs.cli.fly``, ``gcs.cli.report``, ...; ``plant_sim.cli`` for ``gcs sim``) defines its command
function and its ``Exit codes`` section and imports nothing of this package's ``__init__``. No
module of the project imports ``gcs.cli``; it is the top of the dependency graph
(docs/ARCHITECTURE.md).

:func:`main` runs the command tree with the conventions of :mod:`gcs.wire.console`: one line on
stderr and the exit code of :data:`gcs.wire.errors.EXIT_CODES` for every error a user can cause
(``--debug`` anywhere on the command line, or ``GCS_DEBUG=1``, adds the traceback), the same help
conventions for every command (plain metavars, ``(default: X)``, ``-h``, case-insensitive choices,
an ``Exit codes`` section).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from typing import Annotated, Any

import typer

from gcs import __version__
from gcs.wire.console import DEBUG_ENV, debug_from, exit_codes_epilog, polish, run
from gcs.wire.errors import EXIT_CODES, EXIT_OK

#: Rerun's log filter unless the user sets RUST_LOG: its warnings stay on, but not the file sink's
#: one per flight about flight.rrd being streamed without a footer (gcs.record.rerun_log does that on
#: purpose, to keep memory flat, and writes the footer when the flight closes).
RUST_LOG_DEFAULT = "warn,re_log_encoding::rrd::file_sink=error"


def _root(
    ctx: typer.Context,
    version: Annotated[bool, typer.Option("--version", is_eager=True, help="Print the version and exit.")] = False,
    debug: Annotated[bool, typer.Option("--debug", help="Show the traceback with an error (anywhere on the "
                                                        "command line; or GCS_DEBUG=1).")] = False,
) -> None:
    if version:
        typer.echo(f"gcs {__version__}")
        raise typer.Exit(EXIT_OK)
    if ctx.invoked_subcommand is None:
        typer.echo(ctx.get_help())
        raise typer.Exit(EXIT_OK)


def version() -> None:
    """Print the installed version."""
    typer.echo(f"gcs {__version__}")


def build_app() -> typer.Typer:
    """A new ``gcs`` app with every command registered, in the order ``gcs --help`` lists them
    (typer lists the command groups, ``gcs disturb``, after the commands)."""
    from gcs.cli import bench, disturb, experiment, fly, keygen, replay, report, tune
    from plant_sim import cli as sim

    app = typer.Typer(
        name="gcs",
        help="Ground control station for model-independent quadrotor control (HODFC, PID, ADRC).\n\n"
        "Mocap poses come in over Zenoh, velocity + yaw-rate setpoints go out over MAVLink at 120 Hz, "
        "every flight is recorded. `gcs fly --sim` flies the built-in SITL plant. `gcs COMMAND -h` "
        "explains each command.",
        add_completion=False,
        pretty_exceptions_enable=False,
        # Help is plain text: option help may quote TOML ([[vehicle]]) and paths, which markup would eat.
        rich_markup_mode=None,
        context_settings={"help_option_names": ["-h", "--help"],
                          # Choices, option names and commands in any case: --controller HODFC.
                          "token_normalize_func": str.lower},
    )
    app.callback(invoke_without_command=True, epilog=exit_codes_epilog(*EXIT_CODES))(_root)
    app.command("version", epilog=exit_codes_epilog(
        0, 2, notes={2: "an argument or option it does not take"}))(version)
    app.command("bench", epilog=bench.EXIT_CODES)(bench.bench)
    app.add_typer(disturb.disturb_app, name="disturb")
    app.command("experiment", epilog=experiment.EXIT_CODES)(experiment.experiment)
    app.command("fly", epilog=fly.EXIT_CODES)(fly.fly)
    app.command("keygen", epilog=keygen.EXIT_CODES)(keygen.keygen)
    app.command("report", epilog=report.REPORT_EXIT_CODES)(report.report)
    app.command("runs", epilog=report.RUNS_EXIT_CODES)(report.list_runs)
    app.command("replay", epilog=replay.EXIT_CODES)(replay.replay)
    app.command("tune")(tune.tune)
    app.command("sim", epilog=sim.SIM_EXIT_CODES)(sim.sim)
    return app


def command_tree() -> Any:
    """The ``gcs`` click command with every subcommand registered and :func:`~gcs.wire.console.polish` ed."""
    import typer.main

    cmd = typer.main.get_command(build_app())
    polish(cmd)
    return cmd


def main(argv: Sequence[str] | None = None) -> None:
    """The ``gcs`` console script (and ``python -m gcs``): exits with the command's exit code."""
    args = list(sys.argv[1:] if argv is None else argv)
    debug = debug_from(args)
    if debug:
        os.environ[DEBUG_ENV] = "1"  # the plant and the experiment's flights are gcs processes too
    # Before anything imports rerun: its logger reads RUST_LOG once.
    os.environ.setdefault("RUST_LOG", RUST_LOG_DEFAULT)
    sys.exit(run(command_tree(), args, prog_name="gcs", debug=debug))
