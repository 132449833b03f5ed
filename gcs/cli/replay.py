"""``gcs replay``: the command line of :mod:`gcs.tools.replay` (saved flights in the Rerun viewer, on the
dashboard's layout)."""

from __future__ import annotations

import os
import shlex
import signal
import subprocess
from pathlib import Path
from typing import Annotated, Any

import typer

from gcs.record.rerun_log import ViewerUnavailable
from gcs.tools.replay import check_replay_paths, plan_replay
from gcs.wire.console import exit_codes_epilog

#: The ``Exit codes`` section of the command's help.
EXIT_CODES = exit_codes_epilog(0, 2, 4, notes={
    0: "the viewer was opened and closed (or --print-command printed it)",
    2: "a folder that is not a flight's or a fleet's recording, or no readable flight.rrd; nothing was written",
    4: "no rerun viewer installed, or the viewer failed"})


def replay(
    runs: Annotated[list[Path], typer.Argument(help="One flight folder, or two to overlay (e.g. HODFC vs PID), "
                                                    "or one fleet folder (all its vehicles together).")],
    serve: Annotated[bool, typer.Option("--serve", help="Host the web viewer on 127.0.0.1 and print its URL "
                                                        "instead of opening the native viewer.")] = False,
    separate: Annotated[bool, typer.Option("--separate", help="With two runs: open them as two recordings "
                                                              "instead of overlaying them.")] = False,
    web_port: Annotated[int | None, typer.Option("--web-port", min=1, max=65535,
                                                 help="With --serve: the web viewer's HTTP port. (default: a free port)")] = None,
    grpc_port: Annotated[int | None, typer.Option("--grpc-port", min=1, max=65535,
                                                  help="With --serve: the data server's port. (default: a free port)")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Folder for the blueprint and overlay files. "
                                                           "(default: RUN_A/replay)")] = None,
    print_command: Annotated[bool, typer.Option("--print-command", help="Print the viewer command and exit "
                                                                        "without launching it.")] = False,
) -> None:
    """Open saved flights in the Rerun viewer with the dashboard layout; two runs are overlaid."""
    from gcs.record.rerun_log import display_problem

    check_replay_paths(runs)
    problem = None if serve or print_command else display_problem()
    if problem is not None:  # checked before anything is written: no files for a window that cannot open
        raise ViewerUnavailable(f"the native Rerun viewer opens a window, but {problem}: add --serve and open the "
                                "URL it prints in a browser")
    plan = plan_replay(runs, serve=serve, separate=separate, out=out, web_port=web_port, grpc_port=grpc_port)
    if print_command:
        typer.echo(shlex.join(plan.command))
        if plan.url:
            typer.echo(plan.url)
        return
    if plan.url:
        typer.echo(f"serving {', '.join(str(f) for f in plan.files)}\nopen {plan.url} in a browser "
                   "(Ctrl-C stops the server)")
    proc = subprocess.Popen(plan.command, start_new_session=True)

    def on_term(_signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        rc = proc.wait()
    except KeyboardInterrupt:
        rc = 0
    finally:
        signal.signal(signal.SIGTERM, previous)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    if rc not in (0, -signal.SIGTERM):
        raise ViewerUnavailable(f"the Rerun viewer exited with status {rc} (command: {shlex.join(plan.command)})")
