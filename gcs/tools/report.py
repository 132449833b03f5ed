"""What ``gcs report`` and ``gcs runs`` show: the paper's tables and figures from saved flights
(the command lines are :mod:`gcs.cli.report`).

Metrics are recomputed from ``samples.parquet`` (never copied from metrics.json),
so a report is also a check of the recording. With several runs the first is the
baseline and each other run gets the improvement ratio ``run / baseline`` per
metric, the paper's "PID / HODFC" when the baseline is the HODFC flight.

A fleet recording (``gcs fly --vehicles N`` or a ``[[vehicle]]`` config: ``fleet.json`` plus one
ordinary recording per vehicle in ``<fleet>/<vehicle>/``) is reported vehicle by vehicle, then in
one fleet table (outcome, xy / z / yaw MAE per vehicle). The vehicles are those fleet.json lists
(:func:`fleet_members`; the fleet writes it when its flights start).

Every folder is checked before anything is read or written (:mod:`gcs.record.recordings`: a recording or a
fleet by its files and format version); a recording's status (completed, aborted and why, in
progress, unfinished) is said beside its numbers. Runs compared in one table must have flown the
same trajectory for the same time (``--force`` compares them anyway): a ratio between a 10 s and a
20 s flight, or a circle and a hover, says nothing about the controllers.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from controllers.batch import wrap_pi
from gcs.record.recordings import (
    COMPLETED,
    FLEET_FORMAT,
    RECORDING_FORMAT,
    NotARecording,
    Status,
    check_format,
    looks_like_recording,
    not_a_recording_message,
    read_json_object,
    status_of,
)
from gcs.wire.errors import UserFacingError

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
    status: Status = Status(COMPLETED)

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


def read_metrics(path: Path) -> dict[str, Any] | None:
    """A recording's metrics.json, format checked (None: it has none). :class:`ReportError` if it is
    not a gcs recording's (not JSON, another format, a newer format version)."""
    mpath = Path(path) / "metrics.json"
    if not mpath.exists():
        return None
    try:
        meta = read_json_object(mpath)
        check_format(meta, mpath, RECORDING_FORMAT)
    except NotARecording as exc:
        raise ReportError(str(exc)) from None
    return meta


def load_run(path: Path) -> Run:
    """Read a flight folder (samples.parquet required, metrics.json optional: a killed flight has none)."""
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_dir() or not looks_like_recording(path):
        raise ReportError(not_a_recording_message(path))
    checked = read_metrics(path)
    status = status_of(checked)
    samples = path / "samples.parquet"
    if not samples.exists():
        why = f" (it is {status.describe()})" if checked is not None else ""
        raise ReportError(f"{path} has no samples.parquet: the flight recorded no tick to report{why}")
    try:
        table = pq.read_table(samples)
    except Exception as exc:  # pyarrow raises several types for damaged files
        raise ReportError(f"{samples} cannot be read: {exc}") from None
    missing = [c for c in REQUIRED_COLUMNS if c not in table.column_names]
    if missing:
        raise ReportError(f"{samples} lacks the column(s) {', '.join(missing)}: not a gcs flight's samples")
    columns = {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}
    meta: dict[str, Any] = {}
    if checked is not None:
        meta = checked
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
    return Run(path, meta, columns, status)


# --- fleets --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FleetMember:
    """One vehicle of a fleet recording: its name, its recording folder and (from fleet.json) how it ended."""

    name: str
    path: Path
    outcome: str | None = None


def is_recording(path: Path) -> bool:
    return looks_like_recording(path)


def fleet_members(path: Path) -> list[FleetMember] | None:
    """The vehicles of the fleet recording at ``path``, in fleet order, or ``None`` if ``path`` is not one.

    A fleet is a folder with ``fleet.json`` (written by the fleet flight when its vehicles' flights
    start, ``"status": "in progress"``, and again at the end: ``{"vehicles": [names], "results":
    {name: {"outcome", "record_dir", ...}}}``): its vehicles in its order. A folder that is itself a
    flight recording is not a fleet. Raises :class:`ReportError` for an unreadable fleet.json (or one
    of another format or a newer version)."""
    path = Path(path)
    if not path.is_dir() or is_recording(path):
        return None
    fj = path / FLEET_FILE
    if fj.is_file():
        try:
            data = read_json_object(fj)
            check_format(data, fj, FLEET_FORMAT)
        except NotARecording as exc:
            raise ReportError(str(exc)) from None
        names = data.get("vehicles")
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
    return None


def _outcome(member: FleetMember, run: Run | None) -> str:
    if member.outcome:
        return member.outcome
    if run is None:
        return "no samples"
    if run.status.state != COMPLETED:
        return run.status.state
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
        status_note(console, run)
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


def status_note(console: Console, run: Run) -> None:
    """A line under the table when the recording is not a completed flight's."""
    state = run.status
    if state.state == COMPLETED:
        return
    what = {"aborted": "the flight was aborted", "in progress": "the flight is still being recorded",
            "unfinished": "the flight did not finish"}.get(state.state, state.state)
    why = f" ({state.reason})" if state.reason else ""
    console.print(f"note: {run.path} is {state.state}: {what}{why}; metrics are from the samples that were "
                  "saved", soft_wrap=True, markup=False, highlight=False)


#: Durations that differ by less than this (s) are the same (one 120 Hz tick and rounding).
SAME_DURATION_S = 0.02


def trajectory_of(run: Run) -> tuple[str, dict[str, Any]]:
    """The trajectory a run flew: its name, and its parameters from config.json (``{}`` if unknown)."""
    name = str(run.meta.get("trajectory", "?"))
    params: dict[str, Any] = {}
    try:
        cfg = json.loads((run.path / "config.json").read_text(encoding="utf-8"))
        traj = cfg.get("trajectory") if isinstance(cfg, dict) else None
        if isinstance(traj, dict) and isinstance(traj.get("params"), dict):
            params = dict(traj["params"])
            if name == "?" and isinstance(traj.get("name"), str):
                name = traj["name"]
    except (OSError, ValueError):
        pass
    return name, params


def duration_of(run: Run) -> float | None:
    """How long the run tracked, s: metrics.json's ``duration_s`` (the plan), else the samples' track span."""
    d = run.meta.get("duration_s")
    if isinstance(d, int | float) and not isinstance(d, bool) and math.isfinite(d):
        return float(d)
    t, phase = run.columns.get("t"), run.columns.get("phase")
    if t is None or phase is None:
        return None
    mask = np.array([p == "track" for p in phase], dtype=bool)
    return float(np.nanmax(t[mask]) - np.nanmin(t[mask]) + 1.0 / run.rate_hz) if mask.any() else None


def comparison_problems(runs: Sequence[Run]) -> list[str]:
    """Why the runs' ratios would compare unlike with unlike: another trajectory, other parameters or
    another duration than the first (the baseline). Empty when they are comparable."""
    problems: list[str] = []
    base = runs[0]
    b_name, b_params = trajectory_of(base)
    b_dur = duration_of(base)
    for run in runs[1:]:
        name, params = trajectory_of(run)
        if name != b_name:
            problems.append(f"{run.path.name} flew {name}, {base.path.name} flew {b_name}")
        elif params and b_params and params != b_params:
            diff = sorted(k for k in set(params) | set(b_params) if params.get(k) != b_params.get(k))
            problems.append(f"{run.path.name} flew {name} with other parameters than {base.path.name} "
                            f"({', '.join(diff)})")
        dur = duration_of(run)
        if dur is not None and b_dur is not None and abs(dur - b_dur) > SAME_DURATION_S:
            problems.append(f"{run.path.name} tracked {dur:g} s, {base.path.name} {b_dur:g} s")
    return problems


def disturbance_marks(run: Run) -> list[tuple[float, str]]:
    """``(t, text)`` of every disturbance the flight heard (the samples' ``disturbance`` column: the
    description at the tick it was heard, empty elsewhere), in time order."""
    col = run.columns.get("disturbance")
    if col is None or "t" not in run.columns:
        return []
    t = run.columns["t"]
    return [(float(t[i]), str(v)) for i, v in enumerate(col) if isinstance(v, str) and v]


def recompute(run: Run) -> dict[str, dict[str, float | None]]:
    from gcs.core.flight_metrics import compute_metrics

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
                err = wrap_pi(err)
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


def _number(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) else None


def run_row(label: str, folder: Path) -> list[str]:
    """One line of `gcs runs`: folder, controller, trajectory, duration, xy / z / yaw MAE, status.
    Never raises: an unreadable recording is a row that says so."""
    try:
        m = read_metrics(folder)
    except ReportError as exc:
        return [label, "?", "?", "-", "-", "-", "-", f"unreadable: {exc}"]
    st = status_of(m)
    m = m or {}
    raw = m.get("metrics")
    mm: dict[str, Any] = raw if isinstance(raw, dict) else {}

    def mae(ch: str) -> str:
        vals = mm.get(ch)
        return _fmt(_number(vals.get("mae"))) if isinstance(vals, dict) else "-"

    status = st.describe()
    if len(status) > 70:
        status = status[:69] + "…"
    return [label, str(m.get("controller", "?")), str(m.get("trajectory", "?")), _fmt(_number(m.get("duration_s"))),
            mae("xy"), mae("z"), mae("yaw"), status]
