"""benchmarks/README.md's figures, written from the JSON records ``gcs bench`` leaves in its ``--out``.

:func:`write_readme` replaces what lies between :data:`BEGIN` and :data:`END` in the README with
one section per benchmark found (``<name>.json`` in the results folder, in :data:`benchmarks.NAMES`'
order): when and on what it ran, its measurements (best and spread), its targets and its notes.
The rest of the README is left as it is. ``gcs bench --write-readme`` calls it.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from benchmarks import NAMES
from benchmarks.common import SCHEMA, fmt

BEGIN = "<!-- BEGIN FIGURES: written by `gcs bench --write-readme` from bench-results/*.json; do not edit by hand -->"
END = "<!-- END FIGURES -->"
#: The machine fields shown, in this order, with their labels.
_MACHINE = (("nproc", "nproc"), ("lscpu Model name", "CPU"), ("lscpu Hypervisor vendor", "hypervisor"),
            ("lscpu Thread(s) per core", "threads per core"), ("python", "Python"),
            ("numpy version", "numpy"), ("zenoh version", "eclipse-zenoh"), ("pymavlink version", "pymavlink"),
            ("rerun version", "rerun-sdk"), ("platform", "platform"))


class ReadmeError(ValueError):
    """No results to write, a record that is not a ``gcs bench`` record, or a README without the markers."""


def load_records(results_dir: Path) -> list[dict[str, Any]]:
    """The records in ``results_dir`` (``<name>.json`` for each known benchmark that has one), in run order."""
    records = []
    for name in NAMES:
        path = results_dir / f"{name}.json"
        if not path.is_file():
            continue
        try:
            rec = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ReadmeError(f"{path}: not readable as JSON ({exc})") from None
        if not isinstance(rec, dict) or rec.get("schema") != SCHEMA or rec.get("benchmark") != name:
            raise ReadmeError(f"{path}: not a gcs bench record of {name!r} (schema {SCHEMA})")
        records.append(rec)
    if not records:
        raise ReadmeError(f"no benchmark results in {results_dir} (run gcs bench first; it writes <name>.json there)")
    return records


def machine_text(machine: dict[str, Any]) -> str:
    """One line: the machine fields of a record that are known."""
    return "; ".join(f"{label} {machine[key]}" for key, label in _MACHINE if machine.get(key) not in (None, ""))


def _loads(loads: Any) -> str:
    return " / ".join(f"{v:.2f}" for v in loads) if isinstance(loads, list) and loads else "?"


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def record_section(rec: dict[str, Any], number: int, show_machine: bool) -> list[str]:
    """The Markdown of one record."""
    out = [f"### {number}. {rec['benchmark']}: {_cell(rec['title'])}", ""]
    busy = rec.get("cpu_busy_before")
    reps = int(rec["repeats"])
    started = str(rec.get("started_utc", "?")).replace("T", " ").replace("+00:00", " UTC")
    out.append(f"Run {started}, {rec.get('duration_s', math.nan):.0f} s; "
               + (f"{reps} repeats: the best and the spread" if reps > 1 else "1 repeat")
               + f"; the machine {'?' if busy is None else f'{100 * busy:.0f} %'} busy before, load average "
               f"{_loads(rec.get('load_avg_before'))} before and {_loads(rec.get('load_avg_after'))} after.")
    if rec.get("quick"):
        out.append("**A quick run** (`--quick`): it proves the benchmark runs; its figures are not worth comparing.")
    if show_machine:
        out.append(f"Machine: {machine_text(rec.get('machine', {}))}.")
    out.append("")
    if rec.get("error"):
        out += [f"Failed: {_cell(str(rec['error']))}", ""]
        return out
    out += ["| case | metric | best | spread | unit |", "|---|---|---:|---:|---|"]
    for m in rec["measurements"]:
        runs = [v for v in m["runs"] if v is not None and math.isfinite(v)]
        spread = f"{fmt(m['min'])} - {fmt(m['max'])}" if len(runs) > 1 else ""
        out.append(f"| {_cell(m['case'])} | {_cell(m['metric'])} | {fmt(m['best'])} | {spread} | {m['unit']} |")
    out.append("")
    if rec["targets"]:
        out += ["| target | measured | limit | met |", "|---|---:|---:|---|"]
        for t in rec["targets"]:
            op = "<" if t["kind"] == "max" else ">="
            out.append(f"| {_cell(t['name'])} | {fmt(t['value'])} {t['unit']} | {op} {fmt(t['limit'])} "
                       f"{t['unit']} | {'yes' if t['met'] else '**no**'} |")
        out.append("")
    out += [f"* {note}" for note in rec["notes"]]
    if rec["notes"]:
        out.append("")
    return out


def figures(records: list[dict[str, Any]]) -> str:
    """The generated block, markers included."""
    machines = [rec.get("machine", {}) for rec in records]
    one_machine = all(m == machines[0] for m in machines)
    lines = [BEGIN, "", "## Figures", ""]
    if one_machine:
        lines += [f"Machine: {machine_text(machines[0])}.", ""]
    for rec in records:
        lines += record_section(rec, NAMES.index(rec["benchmark"]) + 1, show_machine=not one_machine)
    missing = [n for n in NAMES if n not in {r["benchmark"] for r in records}]
    if missing:
        lines += [f"Not in these results: {', '.join(missing)}.", ""]
    lines.append(END)
    return "\n".join(lines)


def write_readme(results_dir: Path, readme: Path) -> Path:
    """Replace the figures block of ``readme`` with the records in ``results_dir``; the README."""
    records = load_records(results_dir)
    try:
        text = readme.read_text(encoding="utf-8")
    except OSError as exc:
        raise ReadmeError(f"cannot read {readme}: {exc}") from None
    start, end = text.find(BEGIN), text.find(END)
    if start < 0 or end < start:
        raise ReadmeError(f"{readme} has no figures block (a line {BEGIN!r}, later a line {END!r})")
    new = text[:start] + figures(records) + text[end + len(END):]
    tmp = readme.with_name(readme.name + ".tmp")
    tmp.write_text(new, encoding="utf-8")
    os.replace(tmp, readme)
    return readme
