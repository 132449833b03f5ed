"""``gcs report`` and ``gcs runs``: the paper's tables and figures from saved flights.

Metrics are recomputed from ``samples.parquet`` (never copied from metrics.json),
so a report is also a check of the recording. With several runs the first is the
baseline and each other run gets the improvement ratio ``run / baseline`` per
metric, the paper's "PID / HODFC" when the baseline is the HODFC flight.

A fleet recording (``gcs fly --vehicles N`` or a ``[[vehicle]]`` config: ``fleet.json`` plus one
ordinary recording per vehicle in ``<fleet>/<vehicle>/``) is reported vehicle by vehicle, then in
one fleet table (outcome, xy / z / yaw MAE per vehicle). The vehicles are those fleet.json lists, or,
without it, the sub-folders holding a recording (:func:`fleet_members`).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from gcs.cli import app
from gcs.errors import UserFacingError

CHANNELS: tuple[str, ...] = ("x", "y", "z", "yaw", "xy")
METRICS: tuple[str, ...] = ("mae", "iae", "itae")
UNITS = {"x": "m", "y": "m", "z": "m", "yaw": "rad", "xy": "m"}


class ReportError(UserFacingError, ValueError):
    """A run folder that cannot be read."""


@dataclass
class Run:
    path: Path
    meta: dict[str, Any]
    columns: dict[str, np.ndarray]

    @property
    def label(self) -> str:
        return f"{self.meta.get('controller', '?')} {self.meta.get('trajectory', '?')} ({self.path.name})"

    @property
    def rate_hz(self) -> float:
        return float(self.meta.get("rate_hz", 120.0))


#: The samples columns a report needs (INTERFACES.md).
REQUIRED_COLUMNS: tuple[str, ...] = ("t", "x", "y", "z", "yaw", "x_ref", "y_ref", "z_ref", "yaw_ref",
                                     "u_x", "u_y", "u_z", "u_yaw", "phase")
FLEET_FILE = "fleet.json"


def load_run(path: Path) -> Run:
    """Read a flight folder (samples.parquet required, metrics.json optional: a killed flight has none)."""
    import pyarrow.parquet as pq

    if not path.is_dir():
        raise ReportError(f"{path} is not a folder: give a flight's (or a fleet's) recording folder")
    samples = path / "samples.parquet"
    if not samples.exists():
        raise ReportError(f"{path} has no samples.parquet: not a flight recording (nor a fleet recording: "
                          f"no {FLEET_FILE} and no vehicle folders with recordings)")
    try:
        table = pq.read_table(samples)
    except Exception as exc:  # pyarrow raises several types for damaged files
        raise ReportError(f"{samples} cannot be read: {exc}") from None
    missing = [c for c in REQUIRED_COLUMNS if c not in table.column_names]
    if missing:
        raise ReportError(f"{samples} lacks the column(s) {', '.join(missing)}: not a gcs flight's samples")
    columns = {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}
    meta: dict[str, Any] = {}
    mpath = path / "metrics.json"
    if mpath.exists():
        try:
            meta = json.loads(mpath.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ReportError(f"{mpath} is not valid JSON: {exc}") from None
        if not isinstance(meta, dict):
            raise ReportError(f"{mpath} does not hold a JSON object: not a gcs flight's metrics")
    else:
        meta = {"controller": "?", "trajectory": "?", "incomplete": True}
        cfg = path / "config.json"
        if cfg.exists():
            try:
                c = json.loads(cfg.read_text())
                meta.update(controller=c.get("controller", "?"),
                            trajectory=(c.get("trajectory") or {}).get("name", "?"),
                            rate_hz=(c.get("loop") or {}).get("rate_hz", 120.0))
            except (json.JSONDecodeError, AttributeError):
                pass
    return Run(path, meta, columns)


# --- fleets --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FleetMember:
    """One vehicle of a fleet recording: its name, its recording folder and (from fleet.json) how it ended."""

    name: str
    path: Path
    outcome: str | None = None


def _natural_key(name: str) -> list[Any]:
    """drone2 before drone10."""
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


def _is_recording(path: Path) -> bool:
    return (path / "samples.parquet").is_file() or (path / "metrics.json").is_file()


def fleet_members(path: Path) -> list[FleetMember] | None:
    """The vehicles of the fleet recording at ``path``, in fleet order, or ``None`` if ``path`` is not one.

    With ``fleet.json`` (written by the fleet flight: ``{"vehicles": [names], "results": {name:
    {"outcome", "record_dir", ...}}}``) its vehicles in its order; without it (a fleet station killed
    before writing it), the sub-folders holding a recording, in natural order. A folder that is itself
    a flight recording is not a fleet. Raises :class:`ReportError` for an unreadable fleet.json."""
    path = Path(path)
    if not path.is_dir() or _is_recording(path):
        return None
    fj = path / FLEET_FILE
    if fj.is_file():
        try:
            data = json.loads(fj.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ReportError(f"{fj} cannot be read as JSON: {exc}") from None
        names = data.get("vehicles") if isinstance(data, dict) else None
        if not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names):
            raise ReportError(f"{fj} has no \"vehicles\" list of names: not a gcs fleet recording")
        raw = data.get("results")
        results: dict[str, Any] = raw if isinstance(raw, dict) else {}
        members = []
        for name in names:
            entry = results.get(name)
            res: dict[str, Any] = entry if isinstance(entry, dict) else {}
            folder = str(res["record_dir"]) if isinstance(res.get("record_dir"), str) else name
            outcome = str(res["outcome"]) if isinstance(res.get("outcome"), str) else None
            members.append(FleetMember(name, path / Path(folder).name, outcome))
        return members
    subs = sorted((d for d in path.iterdir() if d.is_dir() and _is_recording(d)), key=lambda d: _natural_key(d.name))
    return [FleetMember(d.name, d) for d in subs] or None


def _outcome(member: FleetMember, run: Run | None) -> str:
    if member.outcome:
        return member.outcome
    if run is None:
        return "no samples"
    if run.meta.get("incomplete"):
        return "incomplete"
    return str(run.meta.get("outcome", "?"))


def fleet_table(members: Sequence[FleetMember], runs: Sequence[Run | None],
                results: Sequence[dict[str, dict[str, float | None]] | None]) -> Table:
    """One row per vehicle: outcome and the xy / z / yaw MAE (recomputed from its samples; m, m, rad)."""
    table = Table(title=f"Fleet of {len(members)} (track phase only; MAE, paper eq. 26)")
    for col in ("vehicle", "controller", "outcome", "xy MAE m", "z MAE m", "yaw MAE rad", "ticks"):
        table.add_column(col, justify="right" if "MAE" in col or col == "ticks" else "left")
    for member, run, res in zip(members, runs, results, strict=True):
        def mae(ch: str, res: dict[str, dict[str, float | None]] | None = res) -> str:
            return _fmt((res or {}).get(ch, {}).get("mae"))

        ticks = str(len(run.columns["t"])) if run is not None else "-"
        controller = str(run.meta.get("controller", "?")) if run is not None else "?"
        table.add_row(member.name, controller, _outcome(member, run), mae("xy"), mae("z"), mae("yaw"), ticks)
    return table


def report_fleet(path: Path, members: Sequence[FleetMember], *, console: Console, plots: Path | None,
                 no_plots: bool, json_out: Path | None) -> None:
    """``gcs report FLEET``: each vehicle's table (and plots in ``<vehicle>/report``, or ``plots/<vehicle>``),
    then the fleet table. A vehicle without a readable recording is a row that says so, not an error."""
    runs: list[Run | None] = []
    results: list[dict[str, dict[str, float | None]] | None] = []
    problems: list[str] = []
    for m in members:
        try:
            run = load_run(m.path)
            res = recompute(run)
        except ReportError as exc:
            problems.append(f"{m.name}: {exc}")
            runs.append(None)
            results.append(None)
            continue
        runs.append(run)
        results.append(res)
        console.rule(f"{m.name}", style="dim")
        table = metrics_table([run], [res])
        table.title = f"{m.name}: tracking metrics (track phase only; paper eqs. 26-28)"
        console.print(table)
        if run.meta.get("incomplete"):
            console.print(f"[yellow]note:[/] {run.path} has no metrics.json (the flight did not finish); "
                          "metrics are from the samples that were saved")
        for tm, text in disturbance_marks(run):
            console.print(f"disturbance at t = {tm:.3f} s in {m.name}: {text}", soft_wrap=True, markup=False,
                          highlight=False)
        if not no_plots:
            for p in plot_runs([run], (plots / m.name) if plots else (run.path / "report")):
                console.print(f"wrote {p}")
    if all(r is None for r in runs):
        raise ReportError(f"{path} is a fleet recording but none of its vehicles has readable samples: "
                          + "; ".join(problems))
    console.rule(f"fleet {path.name}", style="dim")
    console.print(fleet_table(members, runs, results))
    for problem in problems:
        console.print(f"[yellow]note:[/] {problem}", soft_wrap=True, highlight=False)
    if json_out is not None:
        json_out.write_text(json.dumps({m.name: {"path": str(m.path), "outcome": _outcome(m, r), "metrics": res}
                                        for m, r, res in zip(members, runs, results, strict=True)}, indent=2))


def disturbance_marks(run: Run) -> list[tuple[float, str]]:
    """``(t, text)`` of every disturbance the flight heard (the samples' ``disturbance`` column: the
    description at the tick it was heard, empty elsewhere), in time order."""
    col = run.columns.get("disturbance")
    if col is None or "t" not in run.columns:
        return []
    t = run.columns["t"]
    return [(float(t[i]), str(v)) for i, v in enumerate(col) if isinstance(v, str) and v]


def recompute(run: Run) -> dict[str, dict[str, float | None]]:
    from gcs.flight_metrics import compute_metrics

    return dict(compute_metrics(run.columns, run.rate_hz))


def _fmt(v: float | None) -> str:
    if v is None or not math.isfinite(v):
        return "-"
    return f"{v:.4g}" if abs(v) < 1000 else f"{v:.4e}"


def _ratio(value: float | None, base: float | None) -> float:
    if value is None or base is None or not base > 0:
        return float("nan")
    return value / base


def metrics_table(runs: Sequence[Run], results: Sequence[dict[str, dict[str, float | None]]]) -> Table:
    table = Table(title="Tracking metrics (track phase only; paper eqs. 26-28)")
    table.add_column("channel")
    table.add_column("run")
    for m in METRICS:
        table.add_column(m.upper(), justify="right")
    for ch in CHANNELS:
        base = results[0].get(ch)
        for i, (run, res) in enumerate(zip(runs, results, strict=True)):
            vals = res.get(ch)
            if vals is None:
                continue
            table.add_row(f"{ch} [{UNITS[ch]}]" if i == 0 else "", run.label, *(_fmt(vals[m]) for m in METRICS))
            if i > 0 and base is not None:
                ratios = [_ratio(vals[m], base[m]) for m in METRICS]
                table.add_row("", f"  ratio {run.meta.get('controller', '?')}/{runs[0].meta.get('controller', '?')}",
                              *(_fmt(r) for r in ratios), style="bold")
    return table


def plot_runs(runs: Sequence[Run], out_dir: Path) -> list[Path]:
    """PNG figures: per channel reference vs actual, error and control output; the xy path. The
    disturbances each run heard are marked (dotted lines at their time; crosses on the path)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for ch, ref, act, cmd, unit in (("z", "z_ref", "z", "u_z", "m"), ("yaw", "yaw_ref", "yaw", "u_yaw", "rad"),
                                    ("x", "x_ref", "x", "u_x", "m"), ("y", "y_ref", "y", "u_y", "m")):
        fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
        for k, run in enumerate(runs):
            c = run.columns
            if act not in c:
                continue
            t = c["t"]
            if k == 0:
                axes[0].plot(t, c[ref], "k--", lw=1.2, label="reference")
            err = c[ref] - c[act]
            if ch == "yaw":
                err = (err + np.pi) % (2 * np.pi) - np.pi
            line = axes[0].plot(t, c[act], lw=1.0, label=run.label)[0]
            axes[1].plot(t, err, lw=1.0, label=run.label)
            axes[2].plot(t, c[cmd], lw=1.0, label=run.label)
            for j, (tm, text) in enumerate(disturbance_marks(run)):
                for ax in axes:
                    ax.axvline(tm, color=line.get_color(), ls=":", lw=1.0,
                               label=f"disturbance ({run.meta.get('controller', '?')})" if ax is axes[0] and j == 0
                               else None)
                axes[0].annotate(text, (tm, 0.97), xycoords=("data", "axes fraction"), fontsize=7, rotation=90,
                                 va="top", ha="right", color=line.get_color())
        axes[0].set_ylabel(f"{ch} [{unit}]")
        axes[1].set_ylabel(f"error [{unit}]")
        axes[2].set_ylabel(f"command [{unit}/s]")
        axes[2].set_xlabel("t [s]")
        for ax in axes:
            ax.grid(True, alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.tight_layout()
        p = out_dir / f"{ch}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    fig, ax = plt.subplots(figsize=(6, 6))
    for k, run in enumerate(runs):
        c = run.columns
        if k == 0:
            ax.plot(c["x_ref"], c["y_ref"], "k--", lw=1.2, label="reference")
        line = ax.plot(c["x"], c["y"], lw=1.0, label=run.label)[0]
        for tm, _text in disturbance_marks(run):
            i = int(np.searchsorted(c["t"], tm))
            if i < len(c["t"]):
                ax.plot(c["x"][i], c["y"][i], marker="x", ms=8, color=line.get_color())
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    p = out_dir / "xy.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)
    return written


@app.command()
def report(
    runs: Annotated[list[Path], typer.Argument(help="Flight folders; the first is the baseline for ratios.")],
    plots: Annotated[Path | None, typer.Option("--plots", help="Folder for PNG plots (default: RUN/report).")] = None,
    no_plots: Annotated[bool, typer.Option("--no-plots", help="Only print the table.")] = False,
    json_out: Annotated[Path | None, typer.Option("--json", help="Also write the recomputed metrics here.")] = None,
) -> None:
    """Recompute MAE/IAE/ITAE per channel from samples.parquet, print the paper-style table, write plots.
    A fleet's folder gets each vehicle's table and a fleet table."""
    fleets = [fleet_members(p) for p in runs]
    if any(f is not None for f in fleets):
        if len(runs) != 1:
            raise ReportError("a fleet recording is reported on its own: give its folder alone")
        members = fleets[0]
        assert members is not None
        report_fleet(runs[0], members, console=Console(), plots=plots, no_plots=no_plots, json_out=json_out)
        return
    loaded = [load_run(p) for p in runs]
    results = [recompute(r) for r in loaded]
    console = Console()
    console.print(metrics_table(loaded, results))
    for run in loaded:
        if run.meta.get("incomplete"):
            console.print(f"[yellow]note:[/] {run.path} has no metrics.json (the flight did not finish); "
                          "metrics are from the samples that were saved")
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


@app.command("runs")
def list_runs(
    root: Annotated[Path, typer.Argument(help="Folder holding flight folders.")] = Path("recordings"),
) -> None:
    """List recorded flights: time, controller, trajectory, duration and headline errors."""
    if not root.is_dir():
        raise ReportError(f"{root} is not a folder")
    table = Table(title=f"Flights in {root}")
    for col in ("folder", "controller", "trajectory", "duration s", "xy MAE m", "z MAE m", "yaw MAE rad", "status"):
        table.add_column(col)
    count = 0
    folders: list[tuple[str, Path]] = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        if _is_recording(d):
            folders.append((d.name, d))
            continue
        try:
            members = fleet_members(d)
        except ReportError:
            members = None
        # A fleet's vehicles are listed as <fleet>/<vehicle>, each one a flight of its own.
        folders += [(f"{d.name}/{m.name}", m.path) for m in members or () if _is_recording(m.path)]
    for label, d in folders:
        mpath = d / "metrics.json"
        count += 1
        try:
            m = json.loads(mpath.read_text()) if mpath.exists() else {}
        except json.JSONDecodeError:
            m = {}
        mm = m.get("metrics", {})

        def mae(ch: str, mm: dict[str, Any] = mm) -> str:
            return _fmt(float(mm[ch]["mae"])) if ch in mm else "-"

        table.add_row(label, str(m.get("controller", "?")), str(m.get("trajectory", "?")),
                      _fmt(float(m.get("duration_s", float("nan")))), mae("xy"), mae("z"), mae("yaw"),
                      str(m.get("status", "complete" if m else "incomplete")))
    Console().print(table if count else f"no flights in {root}")


# `gcs replay` (gcs.replay) is registered with the report commands it belongs with.
from gcs import replay as _replay  # noqa: E402,F401
