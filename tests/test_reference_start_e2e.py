"""The reference starts with the trajectory: at a reference step the command never goes the wrong
way (beyond the noise level), with the paper's gains and with the tuned ones. Lockstep SITL flights
(``gcs fly`` against the plant), asserted from samples.parquet."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.test_fly_e2e import read_samples, run_fly

NOISE_LEVEL = {"z": 0.02, "y": 0.02, "yaw": 0.02}  # m/s, m/s, rad/s


def wrong_way(samples: dict[str, np.ndarray], ch: str, window_s: float) -> tuple[float, float]:
    """(step size, the largest command against it) from the start of tracking until half the step
    is covered or ``window_s`` has passed."""
    track = np.flatnonzero(samples["phase"] == "track")
    t, y, ref, u = (samples[k][track] for k in ("t", ch, f"{ch}_ref", f"u_{ch}"))
    step = float(ref[1] - y[0])
    covered = (y - y[0]) * np.sign(step)
    half = np.flatnonzero(covered >= 0.5 * abs(step))
    end = min(int(half[0]) if half.size else len(t), int(np.searchsorted(t, window_s)))
    against = -u[:end] * np.sign(step)
    return step, max(0.0, float(against.max()))


CASES = [
    # (name, trajectory options, channel, window): the paper's static height (from a 0.1 m hover
    # to 0.7 m), its circle flown from hover at the origin (a 1.8 m step in y), the yaw step.
    ("static-height", ["--traj", "step-z", "--traj-param", "start_height_m=0.1", "--traj-param", "height_m=0.7"],
     "z", 1.0, "[flight]\ntakeoff_height_m = 0.1\n"),
    ("circle-start", ["--traj", "circle"], "y", 0.3, "[trajectory]\nstart_pos_enu_m = [0.0, 0.0, 1.0]\n"),
    ("static-yaw", ["--traj", "step-yaw", "--traj-param", "yaw_rad=0.2"], "yaw", 1.0, ""),
]


@pytest.mark.e2e
@pytest.mark.parametrize("gains", ["paper", "tuned"])
@pytest.mark.parametrize(("name", "traj", "ch", "window_s", "config"), CASES, ids=[c[0] for c in CASES])
def test_no_wrong_way_command_at_a_reference_step(tmp_path: Path, gains: str, name: str, traj: list[str], ch: str,
                                                  window_s: float, config: str) -> None:
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(config)
    rec = tmp_path / "rec"
    proc = run_fly(rec, "--sim", "--lockstep", "--config", str(cfg), "--gains", gains, *traj, "--duration", "3")
    assert proc.returncode == 0, proc.stderr
    step, against = wrong_way(read_samples(rec / "samples.parquet"), ch, window_s)
    assert abs(step) > 0.15, step
    assert against <= NOISE_LEVEL[ch], f"{name} with {gains} gains: the command opposed the step by {against:.3f}"
