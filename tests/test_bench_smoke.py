"""``gcs bench``: each benchmark runs in --quick mode and writes a valid JSON record.

These prove the benchmarks work end to end (real Zenoh, MAVLink, plant and ``gcs fly`` processes);
they assert nothing about the figures' size: timing depends on the machine and its load.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from benchmarks import NAMES
from benchmarks.bench_pipeline import fleet_case, match_latencies
from benchmarks.common import REPO_ROOT, SCHEMA
from benchmarks.peers import (
    SET_POSITION_TARGET_LOCAL_NED,
    mavlink2_msgid,
    setpoint_encoder,
    setpoint_time_boot_ms,
)

BENCH_TIMEOUT_S = 280.0


def run_bench(out: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "200"}
    return subprocess.run([sys.executable, "-m", "gcs", "bench", *args, "--out", str(out)], capture_output=True,
                          text=True, timeout=BENCH_TIMEOUT_S, env=env, stdin=subprocess.DEVNULL)


def _number_or_none(v: Any) -> bool:
    return v is None or (isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v))


def check_record(path: Path, name: str) -> dict[str, Any]:
    rec: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    assert rec["schema"] == SCHEMA and rec["benchmark"] == name and rec["quick"] is True
    assert "error" not in rec, rec.get("traceback")
    assert isinstance(rec["machine"]["nproc"], int) and rec["machine"]["python"]
    assert rec["measurements"], "no measurement"
    for m in rec["measurements"]:
        assert {"case", "metric", "unit", "best", "min", "max", "runs", "better"} <= set(m)
        assert m["case"] and m["metric"] and isinstance(m["unit"], str) and m["better"] in ("lower", "higher")
        assert len(m["runs"]) == rec["repeats"] == 1
        assert all(_number_or_none(v) for v in (m["best"], m["min"], m["max"], *m["runs"]))
    for t in rec["targets"]:
        assert isinstance(t["met"], bool) and t["kind"] in ("max", "min") and _number_or_none(t["value"])
        assert _number_or_none(t["limit"]) and t["limit"] is not None
    assert all(isinstance(n, str) for n in rec["notes"])
    return rec


@pytest.mark.e2e
@pytest.mark.parametrize("name", NAMES)
def test_each_benchmark_runs_quick_and_writes_json(name: str, tmp_path: Path) -> None:
    proc = run_bench(tmp_path, name, "--quick")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    rec = check_record(tmp_path / f"{name}.json", name)
    assert f"{name}:" in proc.stdout  # the table was printed
    cases = {m["case"] for m in rec["measurements"]}
    expected = {
        "controllers": {"hodfc scalar, 4 laws", "hodfc batched N=50", "fusion, 1 vehicle 1 source"},
        "pipeline": {"floor: Zenoh -> echo process -> UDP", "station: gcs fly (mocap mode, HODFC)",
                     # quick mode: stand-in fleets of 1 and 3 instead of 1, 10 and 50
                     *(fleet_case(kind, n) for kind in ("floor", "station") for n in (1, 3))},
        "jitter": {"idle", "other core loaded"},
        "lockstep": {"transport ceiling", "gcs fly --sim --lockstep (real transports)",
                     "in-process (gcs.experiment.inprocess, no transports)"},
        "logging": {"RerunLog.log_tick (caller)", "gcs fly --sim, hover, tracking phase",
                    "gcs fly, 1 stand-in vehicle, tracking phase", "gcs fly, 3 stand-in vehicles, tracking phase"},
    }[name]
    assert expected <= cases, rec["notes"]
    assert not [n for n in rec["notes"] if "NOT MEASURED" in n]
    if name in ("pipeline", "lockstep"):
        counted = {m["metric"]: m["best"] for m in rec["measurements"]
                   if m["case"].startswith(("station:", "gcs fly --sim --lockstep"))}
        assert counted.get("setpoints matched", 1) > 0 and counted.get("sim time flown", 1) > 0
    if name in ("pipeline", "logging"):
        assert any("quick mode: 1 and 3 instead of 1, 10 and 50" in n or "quick mode: 3 instead of 50" in n
                   for n in rec["notes"])
        fleet = {(m["case"], m["metric"]): m["best"] for m in rec["measurements"] if "stand-in" in m["case"]}
        rates = [v for (case, metric), v in fleet.items() if metric == "slowest vehicle's setpoint rate"]
        assert rates and all(v > 0 for v in rates)  # every stand-in vehicle got setpoints while tracking
    if name == "pipeline":
        for n in (1, 3):
            case = fleet_case("station", n)
            assert fleet[(case, "vehicles that reached tracking")] == n
            assert fleet[(case, "setpoints matched per pose")] > 0
            assert fleet[(case, "CPU share of one core (tracking)")] > 0
        targets = {t["name"] for t in rec["targets"]}
        assert "station overhead p99, 3 vehicles (stand-in) (quick mode: the target is for 50)" in targets
        assert "holds 120 Hz with 3 vehicles (slowest vehicle's setpoint rate)" in targets


@pytest.mark.e2e
def test_write_readme_puts_each_record_between_the_markers_and_nothing_else(tmp_path: Path) -> None:
    """gcs bench NAME --write-readme runs the benchmark, then writes its record (machine, date,
    measurements, targets, notes) into the README's figures block; the rest of the file is kept.
    Without results, or without the block, it refuses in one sentence and changes nothing."""
    from benchmarks.readme import BEGIN, END

    readme = tmp_path / "README.md"
    original = (REPO_ROOT / "benchmarks" / "README.md").read_text(encoding="utf-8")
    readme.write_text(original, encoding="utf-8")
    out = tmp_path / "results"
    proc = run_bench(out, "controllers", "--quick", "--write-readme", "--readme", str(readme))
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    rec = check_record(out / "controllers.json", "controllers")
    text = readme.read_text(encoding="utf-8")
    head, _, rest = text.partition(BEGIN)
    block, _, tail = rest.partition(END)
    assert head == original.partition(BEGIN)[0] and tail == original.partition(END)[2]
    assert "### 1. controllers:" in block and "**A quick run**" in block
    assert f"nproc {rec['machine']['nproc']}" in block and rec["machine"]["python"] in block
    assert rec["started_utc"][:10] in block
    for m in rec["measurements"]:
        assert f"| {m['case']} | {m['metric']} |" in block
    assert "controller + fusion, 50 vehicles (HODFC)" in block
    assert "Not in these results: pipeline, jitter, lockstep, logging." in block

    for args, why in ((("--write-readme", "--readme", str(readme)), "no benchmark results"),
                      (("--write-readme", "--readme", str(tmp_path / "x.md")), "cannot read")):
        before = readme.read_text(encoding="utf-8")
        proc = run_bench(tmp_path / "empty" if why == "no benchmark results" else out, *args)
        assert proc.returncode == 2 and why in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
        assert readme.read_text(encoding="utf-8") == before
    unmarked = tmp_path / "plain.md"
    unmarked.write_text("# no figures here\n", encoding="utf-8")
    proc = run_bench(out, "--write-readme", "--readme", str(unmarked))
    assert proc.returncode == 2 and "has no figures block" in proc.stderr
    assert unmarked.read_text(encoding="utf-8") == "# no figures here\n"


def test_unknown_benchmark_is_one_sentence_and_nonzero(tmp_path: Path) -> None:
    proc = run_bench(tmp_path, "nonsense", "--quick")
    assert proc.returncode != 0
    assert "unknown benchmark" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "nonsense.json").exists()


def test_setpoint_frames_round_trip_through_the_capture_parser() -> None:
    frame = setpoint_encoder()(123_456)
    assert mavlink2_msgid(frame) == SET_POSITION_TARGET_LOCAL_NED
    assert setpoint_time_boot_ms(frame) == 123_456
    assert mavlink2_msgid(b"\xfe" + frame[1:]) is None  # not MAVLink 2
    assert setpoint_time_boot_ms(b"\x00\x01") is None


def test_latency_matching_takes_the_newest_pose_and_skips_repeats() -> None:
    poses = [0.0, 1.0, 2.0, 3.0]
    setpoints = [0.25, 1.5, 1.75, 3.5, 3.6]
    lat, skipped = match_latencies(poses, setpoints, skip_s=0.0)
    assert lat == [0.25, 0.5, 0.5] and skipped == 2
    lat, skipped = match_latencies(poses, [-1.0, 2.5], skip_s=0.0)
    assert lat == [0.5] and skipped == 1
