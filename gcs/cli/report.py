"""``gcs report`` and ``gcs runs``: the command lines of :mod:`gcs.tools.report` (the paper's tables and
figures from saved flights, and the list of recorded flights)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

from gcs.record.recordings import kind_of, not_a_recording_message
from gcs.tools.report import (
    ReportError,
    comparison_problems,
    disturbance_marks,
    fleet_members,
    is_recording,
    load_run,
    metrics_table,
    plot_runs,
    recompute,
    report_fleet,
    run_row,
    status_note,
)
from gcs.wire.console import exit_codes_epilog

#: The ``Exit codes`` section of the command's help.
REPORT_EXIT_CODES = exit_codes_epilog(0, 2, notes={
    2: "a folder that is not a recording or a fleet, runs of different trajectories or durations (without "
       "--force), an unwritable --plots or --json; nothing was written"})


def report(
    runs: Annotated[list[Path], typer.Argument(metavar="RUN", help="Flight folders (or one fleet folder); the first is the baseline for ratios.")],
    plots: Annotated[Path | None, typer.Option("--plots", metavar="DIR", help="Folder for PNG plots. (default: RUN/report)")] = None,
    no_plots: Annotated[bool, typer.Option("--no-plots", help="Only print the table.")] = False,
    json_out: Annotated[Path | None, typer.Option("--json", metavar="FILE", help="Also write the recomputed metrics here.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Compare runs of different trajectories or durations anyway.")] = False,
) -> None:
    """Recompute MAE/IAE/ITAE per channel from samples.parquet, print the paper-style table, write plots.
    A fleet's folder gets each vehicle's table and a fleet table. Runs compared must have flown the same
    trajectory for the same time (--force: compare anyway)."""
    for p in runs:
        if kind_of(p) not in ("recording", "fleet"):
            raise ReportError(not_a_recording_message(p))
    _check_outputs(plots, json_out)
    fleets = [fleet_members(p) for p in runs]
    if any(f is not None for f in fleets):
        if len(runs) != 1:
            raise ReportError("a fleet recording is reported on its own: give its folder alone")
        members = fleets[0]
        assert members is not None
        report_fleet(runs[0], members, console=Console(), plots=plots, no_plots=no_plots, json_out=json_out)
        return
    loaded = [load_run(p) for p in runs]
    if len(loaded) > 1 and len({r.path.resolve() for r in loaded}) < len(loaded):
        raise ReportError("a run is given twice: give different flights to compare")
    problems = comparison_problems(loaded) if len(loaded) > 1 else []
    if problems and not force:
        raise ReportError("the runs did not fly the same: " + "; ".join(problems) + ": their ratios would compare "
                          "unlike with unlike (give runs of the same trajectory and duration, or --force)")
    results = [recompute(r) for r in loaded]
    console = Console()
    console.print(metrics_table(loaded, results))
    for problem in problems:
        console.print(f"note: compared anyway (--force): {problem}", soft_wrap=True, markup=False, highlight=False)
    for run in loaded:
        status_note(console, run)
    for run in loaded:
        for tm, text in disturbance_marks(run):
            console.print(f"disturbance at t = {tm:.3f} s in {run.path.name}: {text}", soft_wrap=True, markup=False,
                          highlight=False)
    if json_out is not None:
        json_out.write_text(json.dumps({str(r.path): res for r, res in zip(loaded, results, strict=True)}, indent=2))
    if not no_plots:
        out = plots or (loaded[0].path / "report")
        for p in plot_runs(loaded, out):
            console.print(f"wrote {p}")


def _check_outputs(plots: Path | None, json_out: Path | None) -> None:
    """--plots and --json can be written, before anything is read (a mistyped path costs nothing)."""
    if plots is not None and plots.exists() and not plots.is_dir():
        raise ReportError(f"--plots {plots} is a file, not a folder")
    if json_out is not None:
        if json_out.is_dir():
            raise ReportError(f"--json {json_out} is a folder: give a file name")
        parent = json_out.parent if str(json_out.parent) else Path(".")
        if not parent.is_dir():
            raise ReportError(f"--json {json_out}: the folder {parent} does not exist")




#: The ``Exit codes`` section of the command's help.
RUNS_EXIT_CODES = exit_codes_epilog(0, 2, notes={2: "ROOT does not exist or is not a folder"})


def list_runs(
    root: Annotated[Path, typer.Argument(metavar="ROOT", help="Folder holding flight (and fleet) folders, or one of them.")] = Path("recordings"),
) -> None:
    """List recorded flights: time, controller, trajectory, duration, headline errors and status
    (completed; aborted and why; in progress; unfinished: its station stopped without closing it)."""
    kind = kind_of(root)
    if kind in ("missing", "file"):
        raise ReportError(not_a_recording_message(root, wanted="a folder of recordings (default: recordings)"))
    table = Table(title=f"Flights in {root}")
    for col in ("folder", "controller", "trajectory", "duration s", "xy MAE m", "z MAE m", "yaw MAE rad", "status"):
        table.add_column(col)
    folders: list[tuple[str, Path]] = []
    others = 0
    candidates = [root] if kind in ("recording", "fleet") else sorted(p for p in root.iterdir() if p.is_dir())
    for d in candidates:
        if is_recording(d):
            folders.append((d.name, d))
            continue
        try:
            members = fleet_members(d)
        except ReportError:
            members = None
        if members is None:
            others += 1
            continue
        # A fleet's vehicles are listed as <fleet>/<vehicle>, each one a flight of its own.
        folders += [(f"{d.name}/{m.name}", m.path) for m in members if is_recording(m.path)]
    for label, d in folders:
        table.add_row(*(Text(cell) for cell in run_row(label, d)))  # Text: a name with [brackets] is no markup
    console = Console()
    console.print(table if folders else f"no flights in {root}", markup=False, highlight=False)
    if others:
        console.print(f"({others} folder(s) in {root} hold no recording)", markup=False, highlight=False)


