"""The ``paper`` platform's calibration (gcs.experiment.calibrate_paper): the parameter plumbing, the metric the
paper's circle row is compared with, and the committed preset, flown in process with PID and Table 2's gains,
against the paper's PID column."""

from __future__ import annotations

import math

import pytest

from gcs.experiment import calibrate_paper as cp
from plant_sim.airframes import get_airframe

#: The target of the calibration: each MAE within this of the paper's.
TOLERANCE = 0.25


def test_with_values_sets_what_current_values_reads() -> None:
    af = get_airframe("paper")
    values = {"cmd_delay_s": 0.07, "cmd_gain_xy": 0.9, "cmd_gain_z": 0.5, "vel_z_p": 2.0, "wobble_z": 0.03,
              "cmd_gain_yaw": 0.8, "rate_i_yaw": 6.0, "inertia_z": 0.012, "wobble_yaw": 0.2, "noise_att_rad": 0.0015}
    moved = cp.with_values(af, values)
    got = cp.current_values(moved)
    assert {k: got[k] for k in values} == pytest.approx(values, rel=1e-12)
    # The vertical integral gain follows the P gain by the drag-cancelling rule, I = P k3 / m.
    assert moved.inner_loop.vel_z_i == pytest.approx(2.0 * af.drag_lin[2] / af.mass_kg, rel=1e-12)
    assert moved.mass_kg == af.mass_kg and moved.inner_loop.rate_p == af.inner_loop.rate_p
    with pytest.raises(ValueError, match="unknown calibration parameter 'mass'"):
        cp.with_values(af, {"mass": 1.0})
    # Every fitted parameter has a start, inside its bounds.
    for _, params in cp.GROUPS.values():
        for p in params:
            assert p.lo < cp.START[p.name] < p.hi, p.name


def test_the_circle_row_is_compared_per_axis_or_as_the_planar_distance() -> None:
    m = {"x.mae": 0.6, "x.iae": 60.0, "x.itae": 3000.0, "y.mae": 0.8, "y.iae": 80.0, "y.itae": 4000.0,
         "xy.mae": 1.1, "xy.iae": 110.0, "xy.itae": 5500.0}
    assert cp.compared("circle", m, "axes") == pytest.approx({"mae": 0.7, "iae": 70.0, "itae": 3500.0})
    assert cp.compared("circle", m, "xy") == {"mae": 1.1, "iae": 110.0, "itae": 5500.0}
    z = {"x.mae": 0.01, "x.iae": 0.6, "x.itae": 1.0, "z.mae": 0.02, "z.iae": 1.2, "z.itae": 9.0}
    assert cp.compared("static-height", z, "axes") == {"mae": 0.02, "iae": 1.2, "itae": 9.0}
    ours = {"circle": {"mae": 0.72 * math.e, "iae": 0.0, "itae": 3328.2}}
    paper = {"circle": {"mae": 0.72, "iae": 71.96, "itae": 3328.2}}
    assert cp.residuals(ours, paper) == pytest.approx([1.0, 0.0])


def test_the_preset_reproduces_the_papers_pid_column_in_process() -> None:
    """PID with Table 2 on the committed preset, every scenario of the paper suite (seed 0, in process):
    each MAE within 25 % of the paper's (the circle read per axis, see cp.CIRCLE_READINGS). The
    committed figures (lockstep, seeds 0-2) are in plant_sim/README.md."""
    ours = cp.fly_suite(get_airframe("paper"), list(cp.paper_values()), seeds=1)
    paper = cp.paper_values()
    ratios = {sid: ours[sid]["mae"] / paper[sid]["mae"] for sid in paper}
    assert set(ratios) == {"static-height", "static-yaw", "sine-height", "sine-yaw", "circle", "poke-height",
                           "poke-yaw", "wind-yaw"}
    assert all(abs(r - 1.0) <= TOLERANCE for r in ratios.values()), ratios
