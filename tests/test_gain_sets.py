"""Which gains a flight flies: --gains paper|tuned|FILE and the SITL's default (gcs.core.gain_sets)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from controllers.defaults import PAPER_HODFC
from gcs.core.config import load_config
from gcs.core.gain_sets import PAPER_DESCRIPTION, TUNED_DIR, GainSetError, shipped_tuned, with_gain_set
from tests.test_fly_e2e import run_fly


def test_paper_is_tables_1_and_2_exactly() -> None:
    cfg = with_gain_set(load_config(None, {"gains.z.a": 3.0}), "paper", sim_airframe="indoor")
    assert cfg.gains == {} and cfg.gains_for() == {} and cfg.describe_gains() == PAPER_DESCRIPTION
    assert with_gain_set(load_config(None), "PAPER", sim_airframe=None).gains == {}


def test_the_sim_flies_its_airframes_tuned_gains_unless_the_config_has_its_own() -> None:
    cfg = with_gain_set(load_config(None), None, sim_airframe="heavy")
    assert cfg.gains_for("hodfc")["x"]["kff"] > 0.9 and "heavy" in cfg.describe_gains()
    own = load_config(None, {"gains.z.a": 3.0})
    assert with_gain_set(own, None, sim_airframe="indoor") is own
    real = load_config(None)
    assert with_gain_set(real, None, sim_airframe=None) is real  # a real vehicle: the paper's until tuned
    assert real.describe_gains() == "paper"
    assert shipped_tuned("indoor") == TUNED_DIR / "indoor.toml" and shipped_tuned("nope") is None


def test_a_gain_file_and_its_refusals(tmp_path: Path) -> None:
    f = tmp_path / "mine.toml"
    f.write_text('gain_set = "my tune"\n[gains.pid.z]\nkp = 3.0\nki = 0.5\nkd = 0.1\n')
    cfg = with_gain_set(load_config(None, {"controller": "pid"}), str(f), sim_airframe=None)
    assert cfg.gains_for() == {"z": {"kp": 3.0, "ki": 0.5, "kd": 0.1}}
    assert cfg.describe_gains() == f"my tune: {f}"
    with pytest.raises(GainSetError, match="no such file"):
        with_gain_set(load_config(None), str(tmp_path / "missing.toml"), sim_airframe=None)
    empty = tmp_path / "empty.toml"
    empty.write_text("[limits]\nmax_xy_speed_mps = 0.5\n")
    with pytest.raises(GainSetError, match="no \\[gains\\] tables"):
        with_gain_set(load_config(None), str(empty), sim_airframe=None)
    with pytest.raises(GainSetError, match="needs --sim"):
        with_gain_set(load_config(None), "tuned", sim_airframe=None)
    bad = tmp_path / "bad.toml"
    bad.write_text("[gains.hodfc.z]\na = -1.0\n")
    with pytest.raises(ValueError, match="gains.hodfc.z.a = -1"):
        with_gain_set(load_config(None), str(bad), sim_airframe=None)


@pytest.mark.e2e
def test_the_flight_says_which_gains_flew(tmp_path: Path) -> None:
    rec = tmp_path / "paper"
    proc = run_fly(rec, "--sim", "--lockstep", "--traj", "hover", "--duration", "2", "--gains", "paper")
    assert proc.returncode == 0, proc.stderr
    assert f"gains: {PAPER_DESCRIPTION}" in proc.stdout
    metrics = json.loads((rec / "metrics.json").read_text())
    assert metrics["gain_set"] == PAPER_DESCRIPTION
    assert metrics["gains"]["x"]["k"] == list(PAPER_HODFC["x"]["k"]) and metrics["gains"]["x"]["kff"] == 0.0
    events = [json.loads(line) for line in (rec / "events.jsonl").read_text().splitlines()]
    assert any(e["text"] == f"hodfc gains: {PAPER_DESCRIPTION}" for e in events)
    rec = tmp_path / "tuned"
    proc = run_fly(rec, "--sim", "--lockstep", "--traj", "hover", "--duration", "2")
    assert proc.returncode == 0, proc.stderr
    assert json.loads((rec / "metrics.json").read_text())["gain_set"] == \
        "tuned for the SITL 'indoor' airframe (indoor.toml)"
    proc = run_fly(tmp_path / "x", "--traj", "hover", "--gains", "tuned")
    assert proc.returncode == 2 and "--gains tuned is the SITL airframes' shipped gains" in proc.stderr
