"""The SITL plant and the ground station's control core in one process, without transports.

For sweeps and tuning (and benchmark 4's in-process figure): per 120 Hz step the same parts as a
lockstep ``gcs fly --sim`` run, minus Zenoh and MAVLink — the mocap emulator encodes its
PoseStamped payloads, ``gcs.core.fusion.Fusion`` decodes and fuses them, the reference comes from
``gcs.core.trajectories``, ``gcs.core.control.ControlCore`` runs the four channel laws with the flight's
limits and geofence, and the ENU command goes straight to the autopilot
(``plant_sim.autopilot``) as an external setpoint; then the physics integrate one step
(``plant_sim.vehicle.SimVehicle``, RK4 at the plant's physics rate).

What it leaves out: take-off, approach and landing (the vehicle starts hovering at the
trajectory's start pose, as a flight reaches it after its approach), the sequencer's
failsafes, recording and telemetry. The flight's scheduled plant disturbances (``[[disturbances]]``
with ``target = "plant"``) are applied to the vehicle at the first tracking step at or after their
time, as the plant applies what a lockstep flight sends it. The plant's parameters (airframe, physics rate, seed,
mocap sources, autopilot) are those ``gcs fly --sim`` would give its plant
(``gcs.io.sim_child.plant_config_for_flight``), so a configuration tuned here flies the same there.

    from gcs.core.config import load_config
    from gcs.experiment.inprocess import fly_inprocess
    result = fly_inprocess(load_config(None, {"controller": "pid", "trajectory.name": "circle"}))
    result.speedup, result.metrics["xy"]["mae"]

Frames: ENU world, yaw about +z (rad); commands m/s and rad/s.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gcs.core.config import FlightConfig
from plant_sim.airframes import Airframe
from plant_sim.autopilot import MavCmd, Setpoint, make_autopilot
from plant_sim.config import make_config
from plant_sim.disturb_server import apply_disturbance
from plant_sim.mocap import MocapEmulator
from plant_sim.vehicle import SimVehicle

#: Setpoints streamed in the autopilot's hold before the switch to external control (PX4 wants
#: a live stream before OFFBOARD), s of sim time.
PREROLL_S = 0.6
_EXTERNAL_MODE = {"px4": (1.0, 6.0, 0.0), "ardupilot": (1.0, 4.0)}  # OFFBOARD, GUIDED


class InProcessError(RuntimeError):
    """The run could not start (the autopilot refused external control) or the loop failed."""


@dataclass
class InProcessResult:
    """One in-process flight. Times in s; ``metrics`` per channel ("x", "y", "z", "yaw", "xy") the
    paper's MAE / IAE / ITAE (m, rad) over the tracking time; ``samples`` the per-step arrays
    (``t``, ``x``..``yaw``, ``x_ref``..``yaw_ref``, ``u_x``..``u_yaw``) when asked for."""

    controller: str
    trajectory: str
    steps: int
    sim_time_s: float
    wall_time_s: float
    metrics: dict[str, dict[str, float | None]]
    counters: dict[str, int] = field(default_factory=dict)
    samples: dict[str, np.ndarray] | None = None

    @property
    def speedup(self) -> float:
        """Sim seconds per wall second."""
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else math.inf


def fly_inprocess(cfg: FlightConfig, *, duration_s: float | None = None, keep_samples: bool = False,
                  sim: dict[str, Any] | None = None, airframe: Airframe | None = None) -> InProcessResult:
    """Fly ``cfg``'s trajectory for ``duration_s`` (default: the configuration's) in process.

    ``sim``: plant settings on top of what ``gcs fly --sim`` would use (the ``[sim]`` table's keys,
    e.g. ``{"seed": 3, "airframe": "heavy"}``). ``airframe``: fly this parameter set instead of the
    named one (a candidate in a sweep or a calibration; the mocap sources are still the plant
    configuration's).
    """
    from gcs.core.control import ControlCore, RefPose, check_plan
    from gcs.core.disturbances import to_scheduled
    from gcs.core.fusion import Fusion
    from gcs.io.sim_child import plant_config_for_flight
    traj = cfg.trajectory.build()
    track_s = float(duration_s if duration_s is not None else cfg.trajectory.duration_s or traj.default_duration_s)
    check_plan(traj, track_s, cfg)
    plant = make_config(plant_config_for_flight(cfg, lockstep=True, truth_log=None, overrides=sim))
    rate = cfg.loop.rate_hz
    dt = 1.0 / rate
    start_pos, start_yaw = traj.start_pose()
    hold = RefPose((float(start_pos[0]), float(start_pos[1]), float(start_pos[2])), float(start_yaw))
    af = airframe if airframe is not None else _airframe(plant.airframe)
    veh = SimVehicle(af, physics_rate_hz=plant.physics_rate_hz, seed=plant.seed)
    veh.reset((float(start_pos[0]), float(start_pos[1]), float(start_pos[2])), float(start_yaw), hovering=True)
    ap = make_autopilot(plant.autopilot, veh, plant.px4, plant.ardupilot)
    mocap = MocapEmulator(list(plant.sources), plant.vehicle, plant.seed, dt)
    source_of = {src.key: i for i, src in enumerate(mocap.sources)}
    # Each emulated source feeds the flight source with the same key (plant_config_for_flight keeps them).
    flight_idx = {key: next((j for j, s in enumerate(cfg.sources) if s.key == key), 0) for key in source_of}
    fusion = Fusion(cfg.sources, cfg.fusion)
    core = ControlCore.build(cfg.controller, cfg.gains_for(), cfg.limits, cfg.geofence)
    schedule = sorted((sd for sd in (to_scheduled(d, i) for i, d in enumerate(cfg.disturbances))
                       if sd.target == "plant"), key=lambda sd: sd.t_s)

    preroll = max(1, round(PREROLL_S * rate))
    steps = preroll + round(track_s * rate) + 1
    cols = ("t", "x", "y", "z", "yaw", "x_ref", "y_ref", "z_ref", "yaw_ref", "u_x", "u_y", "u_z", "u_yaw")
    rec = np.full((steps - preroll, len(cols)), np.nan)
    counters = {"no_pose_ticks": 0, "law_errors": 0, "disturbances_applied": 0}
    zero = Setpoint("local", vel_mps=(0.0, 0.0, 0.0), yaw_rate_radps=0.0)
    last_law_t: float | None = None
    wall0 = time.perf_counter()
    for k in range(steps):
        t = k * dt
        st = veh.state
        mocap.record(t, st.pos_enu_m, st.quat_enu_xyzw)
        for key, payload in mocap.deliveries(t):
            fusion.add_sample(flight_idx[key], t, payload)
        fused = fusion.fuse(t)
        if k < preroll:
            ap.setpoint(zero, t)
            if k == preroll - 1:
                reply = ap.command(MavCmd.DO_SET_MODE, _EXTERNAL_MODE[plant.autopilot], t)
                if reply.result != 0:
                    raise InProcessError(f"the {plant.autopilot} autopilot refused external control: {reply.text}")
        else:
            tt = t - preroll * dt
            while schedule and schedule[0].t_s <= tt + 1e-9:
                apply_disturbance(veh, schedule.pop(0).dist)
                counters["disturbances_applied"] += 1
            ref = RefPose.from_sample(traj.sample(tt))
            rp = ref.pos_enu_m
            row = rec[k - preroll]
            row[0], row[5:9] = tt, (rp[0], rp[1], rp[2], ref.yaw_rad)
            if fused is None:
                counters["no_pose_ticks"] += 1
                ap.setpoint(zero, t)
            else:
                p = fused.pos_enu_m
                row[1:5] = (p[0], p[1], p[2], fused.yaw_rad)
                try:
                    if last_law_t is None:
                        # As in a flight: the laws were holding the start pose, and the trajectory
                        # is a new reference segment (a jump when the start pose is elsewhere).
                        core.reset(hold, p, fused.yaw_rad)
                        core.restart_reference(ref)
                        last_law_t = t - dt
                    cmd = core.step(ref, p, fused.yaw_rad, t - last_law_t)
                    last_law_t = t
                except ValueError:  # controllers.ControllerInputError: refuse the tick, as gcs fly does
                    counters["law_errors"] += 1
                    last_law_t = None
                    ap.setpoint(zero, t)
                else:
                    v = cmd.vel_enu_mps
                    row[9:13] = (v[0], v[1], v[2], cmd.yaw_rate_radps)
                    ap.setpoint(Setpoint("local", vel_mps=v, yaw_rate_radps=cmd.yaw_rate_radps), t)
        ap.update(t)
        veh.step(dt)
    wall = time.perf_counter() - wall0
    counters.update({f"autopilot.{k}": v for k, v in ap.counters.items()})
    counters.update({f"limits.{k}": v for k, v in core.counters.items()})
    samples = {c: rec[:, i].copy() for i, c in enumerate(cols)}
    return InProcessResult(cfg.controller, cfg.trajectory.name, steps, steps * dt, wall, _metrics(samples, rate),
                           counters, samples if keep_samples else None)


def _airframe(name: str) -> Any:
    from plant_sim.airframes import get_airframe

    return get_airframe(name)


def _metrics(s: dict[str, np.ndarray], rate_hz: float) -> dict[str, dict[str, float | None]]:
    from gcs.core.flight_metrics import compute_metrics

    return compute_metrics({**s, "phase": np.full(len(s["t"]), "track")}, rate_hz)
