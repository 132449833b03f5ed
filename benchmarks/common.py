"""What every benchmark shares: the result record, statistics, the machine, the runner and its table.

A benchmark returns a :class:`BenchResult`: measurements (each with the value of every
repeat, so the table shows the best and the spread), targets (benchmarks/README.md's, with the measured
value and whether it was met) and notes (what was measured how, and the bottlenecks).
:func:`run_benchmarks` adds the machine and the load average before and after (other work
on the machine skews the figures: compare runs taken at a low load), writes
``<out>/<name>.json`` and prints a rich table per benchmark.
"""

from __future__ import annotations

import importlib
import json
import math
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from benchmarks import NAMES

#: The repository root (benchmarks/ is a folder of the source checkout, not an installed package).
REPO_ROOT = Path(__file__).resolve().parents[1]
SCHEMA = "hodfc-gcs-bench/1"


class BenchError(RuntimeError):
    """A benchmark could not run (a helper process failed, a flight did not complete)."""


@dataclass
class Measurement:
    """One figure, measured ``len(runs)`` times. ``better`` says which way is good ("lower"/"higher")."""

    case: str
    metric: str
    unit: str
    runs: list[float]
    better: str = "lower"
    detail: dict[str, Any] = field(default_factory=dict)

    @property
    def best(self) -> float:
        finite = [v for v in self.runs if math.isfinite(v)]
        if not finite:
            return math.nan
        return min(finite) if self.better == "lower" else max(finite)

    @property
    def spread(self) -> tuple[float, float]:
        finite = [v for v in self.runs if math.isfinite(v)]
        return (min(finite), max(finite)) if finite else (math.nan, math.nan)

    def as_dict(self) -> dict[str, Any]:
        lo, hi = self.spread
        return {"case": self.case, "metric": self.metric, "unit": self.unit, "better": self.better,
                "best": self.best, "min": lo, "max": hi, "runs": list(self.runs), "detail": self.detail}


@dataclass
class Target:
    """A target: ``value`` compared with ``limit`` (``kind`` "max": value < limit is met,
    "min": value >= limit is met)."""

    name: str
    value: float
    limit: float
    unit: str
    kind: str = "max"
    note: str = ""

    @property
    def met(self) -> bool:
        if not math.isfinite(self.value):
            return False
        return self.value < self.limit if self.kind == "max" else self.value >= self.limit

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "met": self.met}


@dataclass
class BenchResult:
    name: str
    title: str
    measurements: list[Measurement] = field(default_factory=list)
    targets: list[Target] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def add(self, case: str, metric: str, unit: str, runs: Sequence[float], *, better: str = "lower",
            **detail: Any) -> Measurement:
        m = Measurement(case, metric, unit, [float(v) for v in runs], better, dict(detail))
        self.measurements.append(m)
        return m

    def find(self, case: str, metric: str) -> Measurement:
        for m in self.measurements:
            if m.case == case and m.metric == metric:
                return m
        raise KeyError((case, metric))


@dataclass
class BenchContext:
    """What a benchmark is given. ``quick``: a short run that only proves it works (smoke tests);
    ``repeats``: how often each figure is measured; ``work_dir``: scratch space for recordings."""

    quick: bool
    repeats: int
    work_dir: Path
    log: Callable[[str], None]
    python: str = sys.executable

    def env(self) -> dict[str, str]:
        """The environment for helper processes: this checkout importable, no colour codes."""
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), *filter(None, [env.get("PYTHONPATH")])])
        env.setdefault("COLUMNS", "200")
        return env


# --- statistics ---------------------------------------------------------------------------------

def percentile(values: Sequence[float], q: float) -> float:
    """The ``q``-th percentile (0..100) with linear interpolation (numpy's default); NaN if empty."""
    import numpy as np

    if len(values) == 0:
        return math.nan
    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


def summary_ms(values_s: Sequence[float]) -> dict[str, float]:
    """p50, p99, max and the count of durations given in seconds, as milliseconds."""
    return {"p50_ms": percentile(values_s, 50) * 1e3, "p99_ms": percentile(values_s, 99) * 1e3,
            "max_ms": (max(values_s) * 1e3) if values_s else math.nan, "n": float(len(values_s))}


# --- the machine ---------------------------------------------------------------------------------

def machine() -> dict[str, Any]:
    """nproc, the CPU model (lscpu), Python and the key library versions."""
    info: dict[str, Any] = {"nproc": os.cpu_count(), "python": platform.python_version(),
                            "platform": platform.platform(), "implementation": platform.python_implementation()}
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10, check=False).stdout
        lines = {k.strip(): v.strip() for k, _, v in (ln.partition(":") for ln in out.splitlines()) if v}
        for key in ("Model name", "CPU(s)", "Thread(s) per core", "Core(s) per socket", "Hypervisor vendor",
                    "L2 cache", "L3 cache"):
            if key in lines:
                info[f"lscpu {key}"] = lines[key]
    except (OSError, subprocess.SubprocessError):
        info["lscpu"] = "unavailable"
    for mod in ("numpy", "zenoh", "pymavlink", "rerun"):
        try:
            from importlib.metadata import version

            dist = {"zenoh": "eclipse-zenoh", "rerun": "rerun-sdk"}.get(mod, mod)
            info[f"{mod} version"] = version(dist)
        except Exception:  # not installed or no metadata: leave it out
            pass
    return info


def cpu_times() -> tuple[int, int]:
    """(total, idle) jiffies of all cores since boot, from /proc/stat ((0, 0) where unavailable)."""
    try:
        with open("/proc/stat", encoding="ascii") as fh:
            vals = [int(v) for v in fh.readline().split()[1:]]
        return sum(vals), vals[3] + (vals[4] if len(vals) > 4 else 0)
    except (OSError, ValueError, IndexError):
        return 0, 0


def busy_between(before: tuple[int, int], after: tuple[int, int]) -> float:
    """The share of all cores busy between two :func:`cpu_times` samples (NaN if unknown)."""
    total, idle = after[0] - before[0], after[1] - before[1]
    return 1.0 - idle / total if total > 0 else math.nan


def cpu_busy_share(window_s: float = 1.0) -> float:
    """The share of all cores busy over ``window_s`` (from /proc/stat; NaN where unavailable)."""
    t0 = cpu_times()
    time.sleep(window_s)
    return busy_between(t0, cpu_times())


def wait_until_quiet(max_wait_s: float, busy_limit: float = 0.25, log: Callable[[str], None] | None = None) -> float:
    """Wait up to ``max_wait_s`` for the machine's busy share to fall below ``busy_limit``; the last share."""
    deadline = time.monotonic() + max_wait_s
    busy = cpu_busy_share()
    while busy >= busy_limit and time.monotonic() < deadline:
        if log is not None:
            log(f"machine {100 * busy:.0f} % busy; waiting for < {100 * busy_limit:.0f} %")
        time.sleep(4.0)
        busy = cpu_busy_share()
    return busy


def load_average() -> list[float]:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return []


# --- running and reporting -------------------------------------------------------------------------

def _module(name: str) -> Any:
    return importlib.import_module(f"benchmarks.bench_{name}")


def run_one(name: str, ctx: BenchContext, *, wait_idle_s: float = 0.0) -> dict[str, Any]:
    """Run benchmark ``name``; the JSON-ready record (``error`` set instead of figures if it failed).

    ``wait_idle_s``: first wait up to this long for the machine to be quiet (< 25 % busy)."""
    mod = _module(name)
    busy = wait_until_quiet(wait_idle_s, log=ctx.log) if wait_idle_s > 0 else cpu_busy_share()
    started = datetime.now(UTC)
    load_before = load_average()
    t0 = time.monotonic()
    record: dict[str, Any] = {"schema": SCHEMA, "benchmark": name, "title": mod.TITLE, "quick": ctx.quick,
                              "repeats": ctx.repeats, "started_utc": started.isoformat(timespec="seconds"),
                              "machine": machine(), "load_avg_before": load_before,
                              "cpu_busy_before": round(busy, 3) if math.isfinite(busy) else None}
    try:
        result: BenchResult = mod.run(ctx)
    except Exception as exc:
        record.update(error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc(),
                      measurements=[], targets=[], notes=[])
    else:
        record.update(measurements=[m.as_dict() for m in result.measurements],
                      targets=[t.as_dict() for t in result.targets], notes=list(result.notes))
    record["duration_s"] = round(time.monotonic() - t0, 3)
    record["load_avg_after"] = load_average()
    return record


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    return obj


def write_record(record: dict[str, Any], out_dir: Path) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{record['benchmark']}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(_json_safe(record), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def fmt(v: Any) -> str:
    """A figure as the tables show it: about three significant digits; "-" for none."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, float):
        a = abs(v)
        if a >= 1000:
            return f"{v:,.0f}"
        if a >= 100:
            return f"{v:.0f}"
        if a >= 10:
            return f"{v:.1f}"
        if a >= 1:
            return f"{v:.2f}"
        return f"{v:.3f}"
    return str(v)


def print_record(record: dict[str, Any], console: Console) -> None:
    title = f"{record['benchmark']}: {record['title']}" + (" (quick)" if record.get("quick") else "")
    if record.get("error"):
        console.print(f"[bold red]{title}: failed[/] {record['error']}", soft_wrap=True)
        return
    table = Table(title=title, title_justify="left")
    for col, justify in (("case", "left"), ("metric", "left"), ("best", "right"), ("spread", "right"),
                         ("unit", "left")):
        table.add_column(col, justify=justify)  # type: ignore[arg-type]
    for m in record["measurements"]:
        runs = [v for v in m["runs"] if v is not None and math.isfinite(v)]
        spread = f"{fmt(m['min'])}-{fmt(m['max'])}" if len(runs) > 1 else ""
        table.add_row(m["case"], m["metric"], fmt(m["best"]), spread, m["unit"])
    console.print(table)
    if record["targets"]:
        tt = Table(title_justify="left", show_header=True)
        tt.add_column("target")
        tt.add_column("measured", justify="right")
        tt.add_column("limit", justify="right")
        tt.add_column("met")
        for t in record["targets"]:
            op = "<" if t["kind"] == "max" else ">="
            tt.add_row(t["name"], f"{fmt(t['value'])} {t['unit']}", f"{op} {fmt(t['limit'])} {t['unit']}",
                       "[green]yes[/]" if t["met"] else "[red]no[/]")
        console.print(tt)
    for note in record["notes"]:
        console.print(f"  - {note}", soft_wrap=True, highlight=False)
    busy = record.get("cpu_busy_before")
    console.print(f"  machine {'-' if busy is None else f'{100 * busy:.0f} %'} busy before; load average before "
                  f"{record['load_avg_before']}, after {record['load_avg_after']}; {record['duration_s']:.1f} s",
                  highlight=False)


def run_benchmarks(names: Sequence[str], *, quick: bool, out_dir: Path, repeats: int | None = None,
                   console: Console | None = None, wait_idle_s: float = 0.0) -> list[dict[str, Any]]:
    """Run ``names`` (default order :data:`benchmarks.NAMES`), write their JSON, print their tables."""
    console = console if console is not None else Console()
    unknown = [n for n in names if n not in NAMES]
    if unknown:
        raise ValueError(f"unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(NAMES)}")
    reps = repeats if repeats is not None else (1 if quick else 3)
    records = []
    with tempfile.TemporaryDirectory(prefix="gcs-bench-") as tmp:
        for name in names:
            ctx = BenchContext(quick=quick, repeats=reps, work_dir=Path(tmp) / name,
                               log=lambda line: console.print(f"[dim]{line}[/]", highlight=False))
            ctx.work_dir.mkdir(parents=True)
            console.print(f"[bold]running {name}[/] ({'quick' if quick else f'{reps} repeats'}) ...")
            record = run_one(name, ctx, wait_idle_s=wait_idle_s)
            record["json"] = str(write_record(record, out_dir))
            print_record(record, console)
            records.append(record)
    return records


# --- helper processes ----------------------------------------------------------------------------

class Helper:
    """A child process that prints ``ready_line`` when it is up; always stopped (SIGTERM, then SIGKILL).

    Use as a context manager. ``lines`` keeps its stdout; stderr goes to a file in ``log_dir``.
    """

    def __init__(self, cmd: Sequence[str], ready_line: str, ctx: BenchContext, *, name: str,
                 ready_timeout_s: float = 60.0) -> None:
        self.cmd = list(cmd)
        self.ready_line = ready_line
        self.ctx = ctx
        self.name = name
        self.ready_timeout_s = ready_timeout_s
        self.proc: subprocess.Popen[str] | None = None
        self.lines: list[str] = []
        self._ready = threading.Event()
        self._stderr_path = ctx.work_dir / f"{name}.stderr"

    def __enter__(self) -> Helper:
        self._stderr = self._stderr_path.open("w", encoding="utf-8")
        self.proc = subprocess.Popen(self.cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=self._stderr, text=True, bufsize=1, env=self.ctx.env(),
                                     cwd=str(REPO_ROOT))
        reader = threading.Thread(target=self._read, name=f"{self.name}-stdout", daemon=True)
        reader.start()
        deadline = time.monotonic() + self.ready_timeout_s
        try:
            while not self._ready.wait(0.05):
                if self.proc.poll() is not None:
                    raise BenchError(f"{self.name} exited with code {self.proc.returncode} before it was ready: "
                                     f"{self.stderr_tail()}")
                if time.monotonic() > deadline:
                    raise BenchError(f"{self.name} did not print {self.ready_line!r} within "
                                     f"{self.ready_timeout_s:g} s: {self.stderr_tail()}")
        except BaseException:
            self.stop()
            raise
        return self

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            if self.ready_line in line:
                self._ready.set()

    def stderr_tail(self, n: int = 8) -> str:
        try:
            return " | ".join(self._stderr_path.read_text(encoding="utf-8", errors="replace").strip()
                              .splitlines()[-n:])
        except OSError:
            return ""

    def stop(self, timeout_s: float = 5.0) -> int | None:
        proc = self.proc
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout_s)
        if proc.stdout is not None:
            proc.stdout.close()
        self._stderr.close()
        return proc.returncode

    def __exit__(self, *exc: object) -> None:
        self.stop()


def proc_cpu_s(pid: int) -> float:
    """User + system CPU time of process ``pid`` (all its threads, not its children), s."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        stat = fh.read()
    fields = stat[stat.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
