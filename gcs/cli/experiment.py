"""``gcs experiment``: the paper's Tables 3-5 and Figs. 8-18 (``gcs experiment paper``), or a user's own
scenario file (``gcs experiment my_scenarios.toml``), flown in lockstep SITL for several controllers
and seeds, with a report. The work is in :mod:`gcs.experiment.suites`; this module is the command line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from gcs.wire.console import exit_codes_epilog

#: The ``Exit codes`` section of the command's help.
EXIT_CODES = exit_codes_epilog(0, 2, 3, 130, notes={
    0: "every flight completed; the report is written",
    2: "a bad scenario file or option, an --out that holds another experiment or other files, or (--report-only) "
       "recordings that are not the experiment asked for or would make a worse report; nothing was written",
    3: "some flights failed (the report lists them)",
    130: "Ctrl-C: the flights in the air were landed; the report shows what ran"})


def experiment(
    suite: Annotated[str, typer.Argument(help="'paper' (the built-in suite: the paper's Section 4) or a scenario file "
                                              "(.toml, see gcs/data/scenarios/paper.toml for the format).")],
    controllers: Annotated[str, typer.Option("--controllers", help="Comma-separated controllers to compare.")]
    = "hodfc,pid,adrc",
    seeds: Annotated[int, typer.Option("--seeds", min=1, help="Fly every scenario with seeds 0..N-1 (the same "
                                                              "seeds for every controller).")] = 1,
    out: Annotated[Path | None, typer.Option("--out", help="Output folder for report.md, results.json, figures/ "
                                                           "and runs/. (default: experiments/<UTC time>_<suite>)")]
    = None,
    jobs: Annotated[int, typer.Option("--jobs", min=1, help="Flights in parallel (each is a ground station and "
                                                            "a plant process).")] = 1,
    short: Annotated[bool, typer.Option("--short", help="The scenario file's short selection (paper: two scenarios, "
                                                        "10 s each), for CI and a quick look.")] = False,
    scenario: Annotated[list[str] | None, typer.Option("--scenario", help="Fly only this scenario id "
                                                                          "(repeatable).")] = None,
    report_only: Annotated[bool, typer.Option("--report-only", help="Fly nothing: rebuild report.md, results.json "
                                                                    "and figures/ from the recordings in --out.")]
    = False,
    flight_timeout: Annotated[float | None, typer.Option("--flight-timeout", min=1.0,
                                                         help="Wall seconds one flight may take. (default: "
                                                              "120 + 4 x its planned sim time)")] = None,
    airframe: Annotated[str | None, typer.Option("--airframe", metavar="NAME",
                                                 help="Fly one table on this SITL airframe (indoor, heavy, paper, "
                                                      "...). (default: the three tables; see above)")] = None,
    gains: Annotated[str | None, typer.Option("--gains", metavar="SET",
                                              help="Fly one table with this gain set: paper (Tables 1-2), tuned "
                                                   "(the airframe's gcs tune file) or a gain file. (default: the "
                                                   "three tables)")] = None,
    feedforward: Annotated[str | None, typer.Option("--feedforward", metavar="on|off",
                                                    help="Every law with (kff = 1) or without a reference "
                                                         "feed-forward, whatever the gain set says. (default: the "
                                                         "gain set's own)")] = None,
) -> None:
    """Fly every scenario for every controller and seed headless in lockstep SITL; write report.md
    (the paper's tables side by side with the simulation's), results.json and PNG figures.

    Without --airframe and --gains it flies three headline tables, each in its own folder under
    --out, with one report over them: the paper's gains on the default SITL, the paper's gains on
    the `paper` platform, and every controller tuned by gcs tune on that platform. Either option
    flies the one table it names. Exits non-zero if any flight failed (the report lists it with its
    error)."""
    from gcs.experiment import suites as ex

    loaded = ex.load_suite(ex.resolve_suite(suite))
    ctls = ex.parse_controllers(controllers)
    tables = ex.plan_tables(airframe, gains, feedforward.lower() if feedforward else None,
                            paper_suite=loaded.path == ex.BUILTIN_SUITES["paper"])
    if report_only and out is None:
        raise ex.ScenarioError("--report-only needs --out DIR (the folder of an earlier experiment)")
    out_dir = out if out is not None else ex.default_out_dir(loaded.name, short)
    if not report_only:
        ex.check_out_dir(out_dir)
    elif len(tables) > 1:
        ex.check_tables_folder(Path(out_dir), tables)
    plans = []
    for t in tables:
        sub = Path(out_dir) if len(tables) == 1 else Path(out_dir) / t.id
        table_gains = None if t.gains is None else ex.table_gains(t.gains, t.airframe, t.feedforward)
        plans.append((t, sub, ex.plan_runs(loaded, controllers=ctls, seeds=seeds, out_dir=sub, short=short,
                                           only=scenario, airframe=t.airframe, gains=table_gains)))
    specs = [spec for _, _, table_specs in plans for spec in table_specs]
    err = Console(stderr=True)
    n_scen = len({s.scenario.id for s in specs})
    def n(k: int, word: str) -> str:
        return f"{k} {word}{'' if k == 1 else 's'}"

    doing = "report from the recordings in" if report_only else f"{jobs} at a time, into"
    header = (f"experiment {escape(loaded.name)}: {n(len(specs), 'flight')} ({n(len(tables), 'table')} x "
              f"{n(n_scen, 'scenario')} x {n(len(ctls), 'controller')} x {n(seeds, 'seed')}), {doing} "
              f"{escape(str(out_dir))}")
    if not report_only:  # --report-only says it once its checks passed: a refusal is the only line
        err.print(header, soft_wrap=True)
    running: list[str] = []
    progress = Progress(TextColumn("[bold]flights"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                        TextColumn("eta"), TimeRemainingColumn(), TextColumn("{task.description}"),
                        console=err, transient=False)
    task = progress.add_task("", total=len(specs))

    def on_event(kind: str, spec: Any, outcome: Any) -> None:
        if kind == "start":
            running.append(spec.label)
        else:
            if spec.label in running:
                running.remove(spec.label)
            if outcome.ok:
                speed = outcome.loop.get("speedup")
                extra = f", {speed:.1f}x real time" if isinstance(speed, int | float) else ""
                progress.console.print(f"[green]ok[/]     {escape(spec.label)}  {outcome.wall_s:.0f} s wall{extra}",
                                       soft_wrap=True)
            else:
                progress.console.print(f"[bold red]{escape(outcome.status)}[/] {escape(spec.label)}: "
                                       f"{escape(outcome.error or '')}", soft_wrap=True)
            progress.advance(task)
        progress.update(task, description=("flying " + ", ".join(running)) if running else "")

    runner = ex.FlightRunner(timeout_s=flight_timeout)
    results = []
    if report_only:
        for t, sub, table_specs in plans:
            results.append((t, ex.run_experiment(loaded, table_specs, out_dir=sub, controllers=ctls, seeds=seeds,
                                                 short=short, jobs=jobs, report_only=True)))
        err.print(header, soft_wrap=True)
    else:
        with progress:
            for t, sub, table_specs in plans:
                result = ex.run_experiment(loaded, table_specs, out_dir=sub, controllers=ctls, seeds=seeds,
                                           short=short, jobs=jobs, runner=runner, on_event=on_event)
                results.append((t, result))
                if result.interrupted:
                    break
    for t, result in results:
        _print_headline(Console(), result.results, t.title if len(tables) > 1 else None)
    report_path = results[-1][1].report_path
    if len(tables) > 1:
        report_path = ex.write_tables_outputs(Path(out_dir), loaded.model.title or f"Experiment {loaded.name}",
                                              [(t, r.results, t.id) for t, r in results])
    Console().print(f"report: {report_path}", soft_wrap=True, markup=False, highlight=False)
    failed = [o for _, r in results for o in r.failed]
    if any(r.interrupted for _, r in results):
        raise ex.ExperimentInterrupted(f"interrupted: {len(failed)} of {len(specs)} flights did not complete; "
                                       f"the report of what ran is {report_path}")
    if failed:
        first = failed[0]
        raise ex.ExperimentFailed(f"{len(failed)} of {len(specs)} flights failed (first: {first.spec.label}: "
                                  f"{first.error}); the report lists them: {report_path}")


def _print_headline(console: Console, results: dict[str, Any], title: str | None = None) -> None:
    from gcs.experiment import suites as ex

    what = title or f"{results.get('airframe', 'indoor')}, gains: {results.get('gain_set', 'paper')}"
    table = Table(title=f"Headline ({what}): MAE / IAE / ITAE of each scenario's headline channel",
                  title_justify="left")
    table.add_column("scenario")
    table.add_column("metric")
    for c in results["controllers"]:
        table.add_column(c.upper(), justify="right")
    table.add_column("PID/HODFC", justify="right")
    table.add_column("HODFC < PID?")
    for row in ex.headline_rows(results):
        table.add_row(*(escape(c) for c in row))
    console.print(table)
