"""The ``gcs`` command. Each subcommand lives in the module of its capability and is registered here."""

from __future__ import annotations

import os
import sys

import typer
from rich.console import Console
from rich.markup import escape

from gcs import __version__
from gcs.errors import UserFacingError

app = typer.Typer(
    name="gcs",
    help="Ground control station for model-independent quadrotor control (HODFC, PID, ADRC).\n\n"
    "Mocap poses come in over Zenoh, velocity + yaw-rate setpoints go out over MAVLink at 120 Hz, "
    "every flight is recorded. `gcs fly --sim` flies the built-in SITL plant.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.command()
def version() -> None:
    """Print the installed version."""
    typer.echo(f"gcs {__version__}")


def _register() -> None:
    # Subcommands register themselves on import; kept in one list so `gcs --help` shows them all.
    from gcs import bench_cli as _bench_cli  # noqa: F401
    from gcs import disturb_cli as _disturb_cli  # noqa: F401  (gcs disturb)
    from gcs import experiment_cli as _experiment_cli  # noqa: F401
    from gcs import fly_cli as _fly_cli  # noqa: F401
    from gcs import keygen_cli as _keygen_cli  # noqa: F401
    from gcs import report as _report  # noqa: F401  (gcs report, gcs runs)
    from gcs import tune_cli as _tune_cli  # noqa: F401
    from plant_sim import cli as _sim_cli  # noqa: F401  (gcs sim)


#: Rerun's log filter unless the user sets RUST_LOG: its warnings stay on, but not the file sink's
#: one per flight about flight.rrd being streamed without a footer (gcs.rerun_log does that on
#: purpose, to keep memory flat, and writes the footer when the flight closes).
RUST_LOG_DEFAULT = "warn,re_log_encoding::rrd::file_sink=error"


def main() -> None:
    # Before anything imports rerun: its logger reads RUST_LOG once.
    os.environ.setdefault("RUST_LOG", RUST_LOG_DEFAULT)
    _register()
    err = Console(stderr=True)
    try:
        rc = app(standalone_mode=False)
    except UserFacingError as exc:
        err.print(f"[bold red]error:[/] {escape(str(exc))}")
        sys.exit(exc.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        err.print("aborted")
        sys.exit(130)
    except SystemExit:
        raise
    except Exception as exc:
        # Usage errors (unknown option, bad value) arrive here in non-standalone mode. typer 0.29
        # vendors click privately, so recognise them by their interface rather than their class.
        show, code = getattr(exc, "show", None), getattr(exc, "exit_code", None)
        if callable(show) and isinstance(code, int):
            show()
            sys.exit(code)
        raise
    # Non-standalone click returns a command's exit code (e.g. 130 for Ctrl-C) instead of exiting.
    if isinstance(rc, int) and rc != 0:
        sys.exit(rc)
