"""gcs experiment's headline tables: which tables fly, their gain sets, and the report over them."""

from __future__ import annotations

from pathlib import Path

import pytest

from gcs.core.gain_sets import PAPER_DESCRIPTION
from gcs.experiment import suites as ex


def test_without_options_three_tables_fly_else_the_one_named() -> None:
    three = ex.plan_tables(None, None)
    assert [(t.airframe, t.gains) for t in three] == [("indoor", "paper"), ("paper", "paper"), ("paper", "tuned")]
    assert len({t.id for t in three}) == 3
    assert [(t.airframe, t.gains) for t in ex.plan_tables("heavy", None)] == [("heavy", "paper")]
    assert [(t.airframe, t.gains) for t in ex.plan_tables(None, "tuned")] == [("indoor", "tuned")]
    with pytest.raises(ex.ScenarioError, match="unknown airframe 'tiny'"):
        ex.plan_tables("tiny", None)
    with pytest.raises(ex.ScenarioError, match="--feedforward"):
        ex.plan_tables(None, None, "maybe")


def test_table_gains_and_the_feedforward_switch(tmp_path: Path) -> None:
    paper = ex.table_gains("paper", "indoor")
    assert paper == {"gains": {}, "gain_set": PAPER_DESCRIPTION, "tune": {}}
    tuned = ex.table_gains("tuned", "heavy")
    assert set(tuned["gains"]) == {"hodfc", "pid", "adrc"} and tuned["tune"]["model"]["x"]["gain"] > 0.5
    off = ex.table_gains("tuned", "heavy", "off")
    assert all(p["kff"] == 0.0 for law in off["gains"].values() for p in law.values())
    assert all(p["tff_s"] == 0.0 for law in ("hodfc", "pid") for p in off["gains"][law].values())
    assert off["gain_set"].endswith("feed-forward off")
    on = ex.table_gains("paper", "indoor", "on")
    assert on["gains"]["hodfc"]["x"] == {"kff": 1.0} and on["gains"]["adrc"]["z"] == {"kff": 1.0}
    with pytest.raises(ex.ScenarioError, match="no such file"):
        ex.table_gains(str(tmp_path / "none.toml"), "indoor")


def test_the_flights_carry_the_tables_airframe_and_gains(tmp_path: Path) -> None:
    suite = ex.load_suite(ex.resolve_suite("paper"))
    specs = ex.plan_runs(suite, controllers="hodfc", seeds=1, out_dir=tmp_path, short=True, airframe="heavy",
                         gains=ex.table_gains("tuned", "heavy"))
    for s in specs:
        assert s.config["sim"]["airframe"] == "heavy"
        assert s.config["gains"]["hodfc"]["x"]["anti_windup"] == "clamp"
        assert s.config["gain_set"].startswith("tuned for the SITL 'heavy'")
    plain = ex.plan_runs(suite, controllers="pid", seeds=1, out_dir=tmp_path, short=True)
    assert all(s.config["gain_set"] == PAPER_DESCRIPTION and "gains" not in s.config for s in plain)


def _results(maes: dict[str, dict[str, float]], paper: dict[str, dict[str, float]]) -> dict[str, object]:
    scen = {}
    for sid, per in maes.items():
        ch = "xy" if sid == "circle" else "z"
        chans = [ch, "x", "y"] if ch == "xy" else [ch]
        stats = {c: {ctl: {m: {"mean": v * (1.0 if c == ch else 0.6)} for m in ex.METRICS} for ctl, v in per.items()}
                 for c in chans}
        order = {c: {m: "held" if per["hodfc"] < per["pid"] else "reversed" for m in ex.METRICS} for c in chans}
        scen[sid] = {"headline": ch, "channels": chans, "stats": stats, "ordering": order,
                     "paper": {"channel": ch, "values": {c: {"mae": v} for c, v in paper[sid].items()}}}
    return {"controllers": ["hodfc", "pid", "adrc"], "scenarios": scen, "runs_total": 6, "runs_failed": 0,
            "airframe": "paper", "gain_set": PAPER_DESCRIPTION}


def test_the_report_over_tables_gives_per_axis_rows_and_an_honest_reading(tmp_path: Path) -> None:
    results = _results({"static-height": {"hodfc": 0.02, "pid": 0.028, "adrc": 0.025},
                        "circle": {"hodfc": 0.5, "pid": 0.7, "adrc": 0.1}},
                       {"static-height": {"hodfc": 0.0223, "pid": 0.0238}, "circle": {"hodfc": 0.3243, "pid": 0.7197}})
    table = ex.Table("paper-gains_paper", "the paper's gains on the `paper` platform", "paper", "paper")
    rows = ex.table_rows(results)
    assert [(r["scenario"], r["channel"]) for r in rows] == [
        ("static-height", "z"), ("circle", "xy"), ("circle", "x"), ("circle", "y"), ("circle", "mean of x, y")]
    assert rows[-1]["mae"]["hodfc"] == pytest.approx(0.3)
    text = " ".join(ex.reading(table, results))
    assert "HODFC beats PID in MAE in 2 of 2 scenarios" in text
    assert "PID (calibrated on it) is within ±25 % of the paper's MAE in 2 of 2 scenarios" in text
    assert "HODFC (not fitted: a test of the platform model) is within ±35 % of the paper's MAE in 1 of 2" in text
    assert "outside: circle +54 %" in text
    path = ex.write_tables_outputs(tmp_path, "t", [(table, results, "paper-gains_paper")])
    report = path.read_text()
    assert "| circle (xy) |" in report and "| ↳ mean of x, y |" in report and "+54 %" in report
    assert "[paper-gains_paper/report.md](paper-gains_paper/report.md)" in report
    tuned = ex.Table("tuned_paper", "tuned", "paper", "tuned")
    results["scenarios"]["circle"]["stats"]["xy"]["hodfc"]["mae"]["mean"] = 0.2  # type: ignore[index]
    assert "except in circle" in " ".join(ex.reading(tuned, results))


def test_a_difference_within_the_seeds_is_a_tie_not_an_ordering(tmp_path: Path) -> None:
    """Tuned HODFC and PID place the same poles: 1 % apart is a tie in the reading and the table."""
    results = _results({"static-yaw": {"hodfc": 0.00190, "pid": 0.00188, "adrc": 0.0017},
                        "circle": {"hodfc": 0.039, "pid": 0.0397, "adrc": 0.0390}},
                       {"static-yaw": {"hodfc": 0.0052, "pid": 0.0055}, "circle": {"hodfc": 0.3243, "pid": 0.7197}})
    tuned = ex.Table("tuned_paper", "tuned", "paper", "tuned")
    text = " ".join(ex.reading(tuned, results))
    assert "HODFC beats PID in MAE in 0 of 2 scenarios, ties with it (within 2 %) in static-yaw, circle" in text
    assert "the same loop" in text
    assert "at or below ADRC's in every one" in text  # 0.039 against 0.0390: a tie
    report = ex.write_tables_outputs(tmp_path, "t", [(tuned, results, "tuned_paper")]).read_text()
    assert "| static-yaw (z) |" in report and "tie (within 2 %)" in report and "reversed" not in report

