"""The control laws' step length in real time (gcs.core.control.law_step_s): on a grid, so a jittering
loop reuses cached discretisations, and with the laws' clock never drifting from the loop's."""

from __future__ import annotations

import random

from controllers import make_law
from gcs.core.control import LAW_DT_GRID_S, law_step_s


def test_exact_without_a_grid() -> None:
    assert law_step_s(1.0, 1.0 + 1 / 120, grid_s=None) == (1.0 + 1 / 120) - 1.0


def test_steps_on_the_grid_never_drift_from_the_loop_clock() -> None:
    rnd = random.Random(7)
    now = last = 1000.0
    steps = set()
    for _ in range(20_000):
        now += 1 / 120 + rnd.gauss(0.0, 3e-4)
        dt = law_step_s(last, now, grid_s=LAW_DT_GRID_S)
        assert abs(dt / LAW_DT_GRID_S - round(dt / LAW_DT_GRID_S)) < 1e-6
        last += dt
        assert abs(last - now) <= LAW_DT_GRID_S / 2 + 1e-9
        steps.add(dt)
    # A 0.3 ms jitter spreads over ~±1 ms: a few hundred grid values, not 20 000 distinct steps.
    assert len(steps) < 400


def test_a_jittering_loop_on_the_grid_stays_within_the_discretisation_cache() -> None:
    rnd = random.Random(3)
    law = make_law("hodfc", "z", {})
    law.reset(1.0, 0.9)
    last = now = 0.0
    for _ in range(3000):
        now += 1 / 120 + rnd.gauss(0.0, 2e-4)
        dt = law_step_s(last, now, grid_s=LAW_DT_GRID_S)
        last += dt
        law.applied(max(-1.0, min(1.0, law.update(1.0, 0.9, dt))))
    cached = [v.cached_steps for v in vars(law).values() if hasattr(v, "cached_steps")]
    assert cached, "the HODFC law holds no HOD with a discretisation cache"
    # Every step length came from the grid: far fewer than the 256-entry LRU bound (which 3000
    # exact wall-clock steps would fill, recomputing a matrix exponential on every tick).
    assert max(cached) < 200
