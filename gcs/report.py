"""``gcs report`` and ``gcs runs``: the paper's tables and figures from saved flights.

Metrics are recomputed from ``samples.parquet`` (never copied from metrics.json),
so a report is also a check of the recording. With several runs the first is the
baseline and each other run gets the improvement ratio ``run / baseline`` per
metric, the paper's "PID / HODFC" when the baseline is the HODFC flight.
"""

from __future__ import annotations

import json
import math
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


def load_run(path: Path) -> Run:
    """Read a flight folder (samples.parquet required, metrics.json optional: a killed flight has none)."""
    import pyarrow.parquet as pq

    if not path.is_dir():
        raise ReportError(f"{path} is not a flight folder")
    samples = path / "samples.parquet"
    if not samples.exists():
        raise ReportError(f"{path} has no samples.parquet: not a flight recording")
    try:
        table = pq.read_table(samples)
    except Exception as exc:  # pyarrow raises several types for damaged files
        raise ReportError(f"{samples} cannot be read: {exc}") from exc
    columns = {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}
    meta: dict[str, Any] = {}
    mpath = path / "metrics.json"
    if mpath.exists():
        try:
            meta = json.loads(mpath.read_text())
        except json.JSONDecodeError as exc:
            raise ReportError(f"{mpath} is not valid JSON: {exc}") from exc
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
    """Recompute MAE/IAE/ITAE per channel from samples.parquet, print the paper-style table, write plots."""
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
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        mpath = d / "metrics.json"
        if not (d / "samples.parquet").exists() and not mpath.exists():
            continue
        count += 1
        try:
            m = json.loads(mpath.read_text()) if mpath.exists() else {}
        except json.JSONDecodeError:
            m = {}
        mm = m.get("metrics", {})

        def mae(ch: str, mm: dict[str, Any] = mm) -> str:
            return _fmt(float(mm[ch]["mae"])) if ch in mm else "-"

        table.add_row(d.name, str(m.get("controller", "?")), str(m.get("trajectory", "?")),
                      _fmt(float(m.get("duration_s", float("nan")))), mae("xy"), mae("z"), mae("yaw"),
                      str(m.get("status", "complete" if m else "incomplete")))
    Console().print(table if count else f"no flights in {root}")


# `gcs replay` (gcs.replay) is registered with the report commands it belongs with.
from gcs import replay as _replay  # noqa: E402,F401
