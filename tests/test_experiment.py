"""``gcs experiment``: scenario files, planning, the analysis and report, and end to end the short paper
suite and a user's own scenario file, each a real ``gcs experiment`` process flying real lockstep SITL
flights (``gcs fly --sim --lockstep`` children on free loopback ports)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs.core.flight_metrics import compute_metrics
from gcs.core.trajectories import make_trajectory
from gcs.experiment import suites as ex
from gcs.tools.report import load_run

PAPER_IDS = ["static-height", "static-yaw", "sine-height", "sine-yaw", "circle", "poke-height", "poke-yaw", "wind-yaw"]
EXPERIMENT_TIMEOUT_S = 280.0


def run_cli(*args: str, timeout_s: float = EXPERIMENT_TIMEOUT_S) -> subprocess.CompletedProcess[str]:
    """``python -m gcs ARGS`` to its end. On the deadline it gets SIGINT (it then stops its flights),
    then SIGKILL, and the test fails; either way nothing is left running."""
    env = {**os.environ, "COLUMNS": "200"}
    proc = subprocess.Popen([sys.executable, "-m", "gcs", *args], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        try:
            out, err = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
        raise AssertionError(f"gcs {' '.join(args)} did not finish within {timeout_s} s; stderr:\n{err}") from None
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


# --- the scenario file ------------------------------------------------------------------------------


def test_builtin_paper_suite_plans_every_flight(tmp_path: Path) -> None:
    suite = ex.load_suite(ex.resolve_suite("paper"))
    assert suite.name == "paper"
    assert [s.id for s in suite.scenarios] == PAPER_IDS
    assert all(s.paper is not None for s in suite.scenarios)
    specs = ex.plan_runs(suite, controllers=("hodfc", "pid", "adrc"), seeds=2, out_dir=tmp_path)
    assert len(specs) == 8 * 3 * 2
    assert len({s.run_dir for s in specs}) == len(specs)
    by = {(s.scenario.id, s.controller, s.seed): s for s in specs}
    circle = by[("circle", "pid", 1)]
    assert circle.run_dir == tmp_path.resolve() / "runs" / "circle" / "pid_seed1"
    assert circle.config["sim"]["seed"] == 1 and circle.config["controller"] == "pid"
    assert circle.config["loop"]["mode"] == "lockstep" and circle.duration_s == 100.0
    assert circle.config["trajectory"]["name"] == "circle"
    assert circle.config["trajectory"]["start_pos_enu_m"] == [0.0, 0.0, 1.0]
    # Every controller gets the same disturbances on the same seed.
    pokes = {c: by[("poke-yaw", c, 0)].disturbances for c in ("hodfc", "pid", "adrc")}
    assert pokes["hodfc"] == pokes["pid"] == pokes["adrc"] and len(pokes["pid"]) == 3
    assert by[("wind-yaw", "hodfc", 0)].disturbance_ends == ((40.0, "end of force"),)
    short = ex.plan_runs(suite, controllers="hodfc,pid", seeds=1, out_dir=tmp_path, short=True)
    assert [(s.scenario.id, s.controller, s.duration_s) for s in short] == [
        ("static-height", "hodfc", 10.0), ("static-height", "pid", 10.0), ("circle", "hodfc", 10.0),
        ("circle", "pid", 10.0)]


def test_start_pose_override_waits_there_and_flies_the_trajectory_itself() -> None:
    """A scenario's start pose becomes the flight's trajectory.start_pos_enu_m: the vehicle waits there
    and the reference from t = 0 is the trajectory with its analytic derivatives (a new segment)."""
    from gcs.core.config import config_from_dict

    suite = ex.load_suite(ex.resolve_suite("paper"))
    scen = next(s for s in suite.scenarios if s.id == "circle")
    data = ex.flight_data(suite, scen, controller="hodfc", seed=0, duration_s=100.0, run_dir=Path("unused"))
    traj = config_from_dict(data).trajectory.build()
    circle = make_trajectory("circle", {"radius_m": 1.8, "omega_radps": 0.4})
    pos, yaw = traj.start_pose()
    assert list(pos) == [0.0, 0.0, 1.0] and yaw == 0.0
    for t in (0.0, 1.0 / 120.0, 12.3, 100.0):
        s, c = traj.sample(t), circle.sample(t)
        assert np.array_equal(s.pos_enu_m, c.pos_enu_m) and np.array_equal(s.vel_enu_mps, c.vel_enu_mps)


BASE = """
[[scenarios]]
id = "a"
duration_s = 5.0
channels = ["z"]
[scenarios.config.trajectory]
name = "hover"
"""


@pytest.mark.parametrize(("text", "expected"), [
    ("scenarioz = 1\n" + BASE, "unknown key 'scenarioz'"),
    (BASE.replace("duration_s = 5.0", "durration_s = 5.0"), "unknown key 'scenarios[0].durration_s'"),
    (BASE.replace("duration_s = 5.0", ""), "scenarios[0].duration_s (scenario 'a') is required"),
    (BASE.replace('["z"]', '["h"]'), "scenarios[0].channels[0] (scenario 'a') = 'h'"),
    (BASE + "[scenarios.config.limits]\nmax_xy_speed_mps = -1.0\n",
     "scenario 'a') config: limits.max_xy_speed_mps = -1.0: must be > 0"),
    (BASE + "[scenarios.config.flight]\ntakeof_height_m = 0.5\n", "unknown key 'flight.takeof_height_m'"),
    (BASE.replace('name = "hover"', 'name = "hover"\nparams = { radius_m = 2.0 }'),
     "trajectory.params.radius_m = 2.0: unknown parameter for hover"),
    (BASE.replace('name = "hover"', 'name = "circle"\nparams = { radius_m = 5.0 }'), "outside the geofence"),
    (BASE + "[scenarios.config.sim]\nairframe = \"blimp\"\n", "airframe"),
    (BASE + "[scenarios.config]\ncontroller = \"pid\"\n",
     "scenarios[0].config.controller (scenario 'a') is set by the experiment runner; choose controllers with "
     "--controllers"),
    (BASE + "[scenarios.config.sim]\nseed = 3\n", "scenarios[0].config.sim.seed (scenario 'a') is set by the"),
    ("[short]\nscenarios = [\"nope\"]\n" + BASE, "short.scenarios[0] = 'nope' is not a scenario of this file"),
    (BASE + BASE, "scenario id 'a' is used twice"),
    (BASE + "[[scenarios.config.disturbances]]\nt_s = 1.0\nkind = \"impulse\"\naxis = \"z\"\nvalue = 99.0\n",
     "disturbances[0].kind"),
    ("[[scenarios]\nid = 'a'\n", "is not valid TOML"),
])
def test_bad_scenario_file_names_the_key(tmp_path: Path, text: str, expected: str) -> None:
    path = write(tmp_path / "bad.toml", text)
    with pytest.raises(ex.ScenarioError) as info:
        suite = ex.load_suite(path)
        ex.plan_runs(suite, controllers=("hodfc", "pid"), seeds=1, out_dir=tmp_path / "out")
    msg = str(info.value)
    assert expected in msg, msg
    assert str(path) in msg


def test_bad_scenario_file_on_the_command_line_is_one_sentence(tmp_path: Path) -> None:
    path = write(tmp_path / "lab.toml", BASE.replace("duration_s = 5.0", "duration_s = -5.0"))
    proc = run_cli("experiment", str(path), "--out", str(tmp_path / "out"), timeout_s=60)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "error:" in proc.stderr and "scenarios[0].duration_s (scenario 'a') = -5.0" in " ".join(proc.stderr.split())
    assert not (tmp_path / "out" / "runs").exists()  # nothing flew
    missing = run_cli("experiment", str(tmp_path / "nope.toml"), timeout_s=60)
    assert missing.returncode == 2 and "not found" in missing.stderr and "Traceback" not in missing.stderr


def test_controllers_option_is_checked() -> None:
    assert ex.parse_controllers("HODFC, pid") == ("hodfc", "pid")
    with pytest.raises(ex.ScenarioError, match="unknown controller 'lqr'"):
        ex.parse_controllers("hodfc,lqr")
    with pytest.raises(ex.ScenarioError, match="twice"):
        ex.parse_controllers("pid,pid")


def test_error_sentence_is_the_cli_error_line() -> None:
    err = "flying hover...\nerror: mocap lost for more than 1 s: landed by the failsafe\n"
    assert ex._error_sentence(err, 3) == "mocap lost for more than 1 s: landed by the failsafe"
    assert ex._error_sentence("Traceback\n  boom\nKeyError: 'x'\n", 1) == \
        "gcs fly exited with code 1: Traceback |   boom | KeyError: 'x'"


# --- the analysis and the report (from outcomes built by hand: no flights) ------------------------


def _outcome(spec: ex.RunSpec, z_mae: float, *, ok: bool = True) -> ex.RunOutcome:
    metrics: dict[str, dict[str, float | None]] = {ch: {"mae": z_mae, "iae": z_mae * spec.duration_s, "itae": z_mae * spec.duration_s ** 2 / 2}
               for ch in ("x", "y", "z", "yaw", "xy")}
    if ok:
        return ex.RunOutcome(spec, status="ok", metrics=metrics, track_s=spec.duration_s)
    return ex.RunOutcome(spec, status="failed", error="the SITL plant exited during the flight")


def test_analysis_statistics_ratios_and_the_papers_printed_ratio(tmp_path: Path) -> None:
    suite = ex.load_suite(ex.resolve_suite("paper"))
    specs = ex.plan_runs(suite, controllers=("hodfc", "pid"), seeds=2, out_dir=tmp_path, short=True)
    values = {("hodfc", 0): 0.010, ("hodfc", 1): 0.020, ("pid", 0): 0.030, ("pid", 1): 0.050}
    outcomes = [_outcome(s, values[(s.controller, s.seed)], ok=not (s.scenario.id == "circle" and s.controller == "pid"
                                                                  and s.seed == 1)) for s in specs]
    res = ex.analyse(suite, specs, outcomes, controllers=("hodfc", "pid"), seeds=2, short=True, out_dir=tmp_path)
    st = res["scenarios"]["static-height"]
    z = st["stats"]["z"]
    assert z["hodfc"]["mae"]["mean"] == pytest.approx(0.015)
    assert z["hodfc"]["mae"]["std"] == pytest.approx(math.sqrt(2) * 0.005)
    assert z["pid"]["iae"]["values"] == [pytest.approx(0.3), pytest.approx(0.5)]
    r = st["ratios"]["pid/hodfc"]["z"]["mae"]
    assert r["value"] == pytest.approx(0.04 / 0.015)
    assert r["per_seed"] == [pytest.approx(3.0), pytest.approx(2.5)]
    assert st["ordering"]["z"] == {"mae": "held", "iae": "held", "itae": "held"}
    # Paired by seed: seed 0 of HODFC against seed 0 of PID.
    assert ex._ordering([0.010, 0.020], [0.030, 0.015]) == "held (not on every seed)"
    assert ex._ordering([0.010, 0.040], [0.030, 0.015]) == "reversed (not on every seed)"
    assert ex._ordering([0.020, None], [0.010, 0.030]) == "reversed"
    assert ex._ordering([None], [0.010]) == "n/a"
    paper = st["paper"]
    assert paper["ratio_from_values"]["mae"] == pytest.approx(0.0238 / 0.0223)
    assert paper["printed_mismatch"] == {"mae": True, "iae": False, "itae": False}
    assert res["scenarios"]["circle"]["paper"]["printed_mismatch"] == {"mae": False, "iae": False, "itae": False}
    # A failed seed is left out of the statistics, never silently: it is a failed run.
    circle_pid = res["scenarios"]["circle"]["stats"]["xy"]["pid"]["mae"]
    assert circle_pid["n"] == 1 and circle_pid["values"] == [pytest.approx(0.03), None]
    assert res["runs_failed"] == 1 and res["scenarios"]["circle"]["runs"] == {"ok": 3, "total": 4}
    report = ex.render_report(res)
    assert "1.6073 (!)" in report and "0.0238 / 0.0223 = 1.0673" in report
    assert "## Failed flights (1)" in report and "the SITL plant exited during the flight" in report
    assert f"{ex.fmt(0.015)} ± {ex.fmt_spread(math.sqrt(2) * 0.005)}" in report
    assert "Nothing in the simulator was tuned" in " ".join(report.split())


# --- end to end -------------------------------------------------------------------------------------


def _close(a: Any, b: Any) -> bool:
    return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)


@pytest.mark.e2e
def test_short_paper_suite_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "paper"
    proc = run_cli("experiment", "paper", "--short", "--controllers", "hodfc,pid", "--jobs", "2", "--out", str(out),
                   "--gains", "paper")
    assert proc.returncode == 0, proc.stderr
    assert "report:" in proc.stdout and "flights" in proc.stderr
    results = json.loads((out / "results.json").read_text())
    assert results["airframe"] == "indoor" and results["gain_set"].startswith("paper")
    report = (out / "report.md").read_text()
    assert results["runs_total"] == 4 and results["runs_failed"] == 0
    assert {(r["scenario"], r["controller"]) for r in results["runs"]} == {
        (s, c) for s in ("static-height", "circle") for c in ("hodfc", "pid")}
    for r in results["runs"]:
        run_dir = out / r["dir"]
        assert r["status"] == "ok" and r["track_s"] == pytest.approx(10.0, abs=0.02)
        for name in ("samples.parquet", "metrics.json", "flight.rrd", "truth.csv", "config.toml", "events.jsonl",
                     ex.FLIGHT_CONFIG_FILE):
            assert (run_dir / name).exists(), f"{run_dir} has no {name}"
        own = json.loads((run_dir / "metrics.json").read_text())
        assert own["controller"] == r["controller"] and own["sim"]["seed"] == 0
        run = load_run(run_dir)
        fresh = compute_metrics(run.columns, float(own["rate_hz"]))
        for ch in ("x", "y", "z", "yaw", "xy"):
            for m in ex.METRICS:
                assert _close(r["metrics"][ch][m], own["metrics"][ch][m]), (r["dir"], ch, m)
                assert _close(r["metrics"][ch][m], fresh[ch][m]), (r["dir"], ch, m)
    for sid, sc in results["scenarios"].items():
        head = sc["headline"]
        by = {r["controller"]: r for r in results["runs"] if r["scenario"] == sid}
        for m in ex.METRICS:
            h, p = by["hodfc"]["metrics"][head][m], by["pid"]["metrics"][head][m]
            assert _close(sc["stats"][head]["hodfc"][m]["mean"], h)
            assert _close(sc["ratios"]["pid/hodfc"][head][m]["value"], p / h)
            assert sc["ordering"][head][m] == ("held" if h < p else "reversed")
            # The report shows the very numbers of results.json.
            assert f"| {ex.fmt(h)} |" in report and f"| {ex.fmt(p / h)} |" in report
        for fig in results["figures"][sid]:
            assert (out / fig["path"]).stat().st_size > 10_000
            assert f"]({fig['path']})" in report
    assert sorted(Path(f["path"]).name for f in results["figures"]["circle"]) == [
        "circle_3d.png", "circle_x.png", "circle_xy.png", "circle_y.png"]
    # The circle starts from hover at the origin while the reference starts at (0, 1.8): the jump is flown.
    circle = load_run(out / "runs" / "circle" / "hodfc_seed0").columns
    track = [i for i, ph in enumerate(circle["phase"]) if ph == "track"]
    first = track[0]
    assert abs(circle["x"][first]) < 0.05 and abs(circle["y"][first]) < 0.05
    assert circle["y_ref"][first + 1] == pytest.approx(1.8, abs=1e-3)
    assert "1.6073 (!)" in report and "Read this first" in report


@pytest.mark.e2e
def test_user_scenario_file_with_a_failing_flight(tmp_path: Path) -> None:
    path = write(tmp_path / "lab.toml", """
title = "my lab's checks"
[[scenarios]]
id = "hover-poke"
duration_s = 4.0
channels = ["yaw", "z"]
start_pos_enu_m = [0.5, 0.0, 1.0]
[scenarios.config.trajectory]
name = "hover"
[[scenarios.config.disturbances]]
t_s = 1.0
kind = "impulse"
axis = "yaw"
value = 2.0

# The mocap goes dark during the track: the flight lands by the failsafe and must be reported failed.
[[scenarios]]
id = "blind"
duration_s = 4.0
channels = ["z"]
[scenarios.config.trajectory]
name = "hover"
[[scenarios.config.sim.sources]]
key = "vrpn_mocap/drone1/pose"
dropouts = [[6.0, 60.0]]
""")
    out = tmp_path / "lab"
    proc = run_cli("experiment", str(path), "--controllers", "pid", "--jobs", "2", "--out", str(out))
    assert proc.returncode == 3, proc.stderr
    stderr = " ".join(proc.stderr.split())
    assert "1 of 2 flights failed (first: blind/pid/seed0: mocap lost" in stderr
    results = json.loads((out / "results.json").read_text())
    assert results["title"] == "my lab's checks" and results["controllers"] == ["pid"]
    runs = {r["scenario"]: r for r in results["runs"]}
    assert runs["blind"]["status"] == "failed" and "mocap lost" in runs["blind"]["error"]
    good = runs["hover-poke"]
    assert good["status"] == "ok" and good["disturbances_heard"] == 1
    first = load_run(out / good["dir"]).columns
    i = next(i for i, ph in enumerate(first["phase"]) if ph == "track")
    # Waited at the overridden start pose (0.5, 0, 1) before t = 0; from t = 0 the hover's own
    # reference (0, 0, 1): the jump is the first tick of the tracking phase.
    assert first["x_ref"][i - 1] == pytest.approx(0.5) and first["x"][i] > 0.3
    assert first["x_ref"][i] == pytest.approx(0.0)
    report = (out / "report.md").read_text()
    assert "## Failed flights (1)" in report and runs["blind"]["error"] in report
    assert results["scenarios"]["blind"]["stats"]["z"]["pid"]["mae"] is None
    # --report-only rebuilds the same numbers from the recordings, flying nothing.
    again = run_cli("experiment", str(path), "--controllers", "pid", "--out", str(out), "--report-only", timeout_s=120)
    assert again.returncode == 3
    rebuilt = json.loads((out / "results.json").read_text())
    assert rebuilt["scenarios"]["hover-poke"]["stats"] == results["scenarios"]["hover-poke"]["stats"]
    assert rebuilt["started_utc"] == results["started_utc"]
    assert [r["status"] for r in rebuilt["runs"]] == [r["status"] for r in results["runs"]]


@pytest.mark.e2e
def test_the_paper_suite_flies_three_headline_tables_by_default(tmp_path: Path) -> None:
    """No --airframe, no --gains: the paper's gains on the default SITL and on the `paper` platform,
    and the tuned gains on that platform; one experiment folder each and a report over them."""
    out = tmp_path / "three"
    proc = run_cli("experiment", "paper", "--short", "--controllers", "hodfc,pid", "--jobs", "2", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    index = json.loads((out / "results.json").read_text())
    assert [(t["airframe"], t["gains"]) for t in index["tables"]] == [
        ("indoor", "paper"), ("paper", "paper"), ("paper", "tuned")]
    report = (out / "report.md").read_text()
    for t in index["tables"]:
        sub = json.loads((out / t["dir"] / "results.json").read_text())
        assert sub["runs_failed"] == 0 and sub["airframe"] == t["airframe"]
        for r in sub["runs"]:
            own = json.loads((out / t["dir"] / r["dir"] / "metrics.json").read_text())
            assert own["sim"]["airframe"] == t["airframe"]
            assert own["gain_set"] == sub["gain_set"]
        assert f"({t['dir']}/report.md)" in report and t["reading"][0] in report
    assert index["tables"][2]["gain_set"].startswith("tuned for the SITL 'paper' airframe")
    rows = index["tables"][0]["rows"]
    assert [(r["scenario"], r["channel"]) for r in rows] == [
        ("static-height", "z"), ("circle", "xy"), ("circle", "x"), ("circle", "y"), ("circle", "mean of x, y")]
    again = run_cli("experiment", "paper", "--short", "--controllers", "hodfc,pid", "--out", str(out), "--report-only",
                    timeout_s=120)
    assert again.returncode == 0, again.stderr
    assert (out / "report.md").read_text() == report
