"""The in-process flight (gcs.experiment.inprocess): the flight's scheduled plant disturbances reach the vehicle at
their time, and a parameter set given as an object is the one flown."""

from __future__ import annotations

import numpy as np

from gcs.core.config import FlightConfig, load_config
from gcs.experiment.inprocess import fly_inprocess
from plant_sim.airframes import get_airframe


def hover_config(**extra: object) -> FlightConfig:
    return load_config(None, {"controller": "pid", "trajectory.name": "hover",
                              "trajectory.params": {"height_m": 1.0}, **extra})


def test_a_scheduled_impulse_hits_the_vehicle_at_its_time() -> None:
    cfg = hover_config(disturbances=[{"t_s": 1.0, "kind": "impulse", "axis": "z", "value": -0.5},
                                     {"t_s": 2.0, "kind": "impulse", "axis": "z", "value": 0.3,
                                      "target": "command"}])
    r = fly_inprocess(cfg, duration_s=3.0, keep_samples=True)
    assert r.counters["disturbances_applied"] == 1  # the command-side one is the station's, not the plant's
    s = r.samples
    assert s is not None
    err = s["z_ref"] - s["z"]
    before, after = s["t"] < 1.0, (s["t"] > 1.0) & (s["t"] < 1.5)
    assert np.nanmax(np.abs(err[before])) < 0.005
    # Half a metre per second down: the height drops by centimetres before the loops catch it.
    assert np.nanmax(err[after]) > 0.03
    i = int(np.argmax(s["t"] > 1.0 + 1e-9))
    assert s["z"][i + 1] < s["z"][i - 1]  # the next pose already falls


def test_an_airframe_object_is_flown_instead_of_the_named_one() -> None:
    cfg = load_config(None, {"controller": "pid", "trajectory.name": "step-z",
                             "trajectory.params": {"start_height_m": 0.5, "height_m": 1.0}})
    named = fly_inprocess(cfg, duration_s=4.0, sim={"airframe": "indoor"})
    slow = fly_inprocess(cfg, duration_s=4.0, sim={"airframe": "indoor"},
                         airframe=get_airframe("indoor").with_inner_loop(cmd_gain_z=0.5))
    same = fly_inprocess(cfg, duration_s=4.0, airframe=get_airframe("indoor"))
    assert same.metrics == named.metrics
    # Half the climb rate per command: the 0.5 m step takes longer, so the error is larger.
    assert slow.metrics["z"]["mae"] > 1.2 * named.metrics["z"]["mae"]
