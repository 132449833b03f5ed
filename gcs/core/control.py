"""The control core of one vehicle: the four channel laws, then the limits and the geofence.

Pure: no I/O and no clock reads; time comes in as ``dt_s``. Positions are ENU (m), yaw ENU (rad,
about +z from east), commands m/s and rad/s in the world ENU frame (:class:`CommandEnu`; NED only
at the MAVLink edge, :meth:`CommandEnu.to_ned`). Per tick :meth:`ControlCore.step` runs the four
``controllers.ChannelLaw`` s on the reference (:class:`RefPose`, with the trajectory's analytic
derivatives for the feed-forward), limits the command (horizontal speed as a vector, vertical speed,
yaw rate, then the geofence: at or beyond a face of the box, no command further out) and reports
the limited command back to each law (``law.applied``). :func:`check_plan` refuses a plan that
leaves the geofence before anything flies; :func:`law_step_s` is the laws' clock in real time.

The flight loop (:class:`gcs.runtime.flight.Flight`), the fleet loop
(:class:`gcs.runtime.fleet_loop.FleetLoop`, which steps the laws itself and calls
:meth:`ControlCore.finish`) and the in-process runner (:mod:`gcs.experiment.inprocess`) drive it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from gcs.core.config import CHANNELS, FlightConfig, GeofenceConfig, LimitsConfig
from gcs.core.trajectories import RefSample, Trajectory
from gcs.wire import frames
from gcs.wire.errors import FlightAborted

#: Real-time modes: the laws' step length is rounded to this grid, s (2^-17 s, about 7.6 us; a
#: 0.09 % change of an 8.33 ms step at most). A wall-clock dt is a new value every tick, and each
#: new value costs every channel's discretisation a matrix exponential (HODFC 0.69 ms of CPU a
#: tick instead of 0.12 ms); on the grid a jittering loop reuses a few hundred cached step lengths.
#: The law's clock advances by the rounded steps, so the rounding never accumulates.
LAW_DT_GRID_S = 2.0**-17
#: Real-time fleets: the laws' clock is the flight clock rounded to this grid, s (2^-14 s, 61 us: at
#: most 0.37 % of an 8.33 ms step, never accumulating), coarse enough that a jittering loop's step
#: lengths stay within the batched laws' cache of step matrices.
FLEET_LAW_DT_GRID_S = 2.0**-14


@dataclass(frozen=True, slots=True)
class CommandEnu:
    """A velocity command in the world ENU frame (m/s) and a yaw rate about +z (rad/s, CCW positive)."""

    vel_enu_mps: tuple[float, float, float]
    yaw_rate_radps: float

    def to_ned(self) -> tuple[tuple[float, float, float], float]:
        """``(vel_ned_mps (north, east, down), yaw_rate_ned_radps (clockwise positive))``."""
        return frames.enu_to_ned_floats(*self.vel_enu_mps), frames.yaw_rate_enu_to_ned(self.yaw_rate_radps)

    def by_channel(self) -> dict[str, float]:
        return {"x": self.vel_enu_mps[0], "y": self.vel_enu_mps[1], "z": self.vel_enu_mps[2],
                "yaw": self.yaw_rate_radps}


ZERO_COMMAND = CommandEnu((0.0, 0.0, 0.0), 0.0)

_ZERO3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class RefPose:
    """The reference of one tick: position (ENU m) and yaw (ENU rad), with their first and second
    derivatives (m/s, m/s^2, rad/s, rad/s^2; zero for a hold). The derivatives are the
    trajectory's analytic ones: they start the reference differentiators of a new segment
    (:meth:`ControlCore.restart_reference`) and drive the laws' feed-forward (``kff``)."""

    pos_enu_m: tuple[float, float, float]
    yaw_rad: float
    vel_enu_mps: tuple[float, float, float] = _ZERO3
    yaw_rate_radps: float = 0.0
    acc_enu_mps2: tuple[float, float, float] = _ZERO3
    yaw_acc_radps2: float = 0.0

    @classmethod
    def from_sample(cls, s: RefSample) -> RefPose:
        """From a trajectory sample (:meth:`gcs.core.trajectories.Trajectory.sample`)."""
        p, v, a = s.pos_enu_m, s.vel_enu_mps, s.acc_enu_mps2
        return cls((float(p[0]), float(p[1]), float(p[2])), float(s.yaw_rad),
                   (float(v[0]), float(v[1]), float(v[2])), float(s.yaw_rate_radps),
                   (float(a[0]), float(a[1]), float(a[2])), float(s.yaw_acc_radps2))

    def rates(self) -> dict[str, float]:
        """The first derivatives by channel (m/s, rad/s)."""
        v = self.vel_enu_mps
        return {"x": v[0], "y": v[1], "z": v[2], "yaw": self.yaw_rate_radps}

    def accelerations(self) -> dict[str, float]:
        """The second derivatives by channel (m/s^2, rad/s^2)."""
        a = self.acc_enu_mps2
        return {"x": a[0], "y": a[1], "z": a[2], "yaw": self.yaw_acc_radps2}


@dataclass
class ControlCore:
    """The four channel laws plus limits and geofence. Pure: time comes in as ``dt_s``.

    ``laws`` maps "z", "yaw", "x", "y" to a ``controllers.ChannelLaw``; positions ENU (m), yaw ENU (rad).
    """

    laws: Mapping[str, Any]
    limits: LimitsConfig
    geofence: GeofenceConfig
    counters: dict[str, int] = field(default_factory=dict)
    raw: dict[str, float] = field(default_factory=dict)

    @classmethod
    def build(cls, controller: str, gains: Mapping[Any, Mapping[str, Any]], limits: LimitsConfig,
              geofence: GeofenceConfig) -> ControlCore:
        from controllers import make_law

        laws = {ch: make_law(controller, ch, dict(gains.get(ch, {}))) for ch in CHANNELS}
        return cls(laws, limits, geofence)

    def reset(self, ref: RefPose, pos_enu_m: Any, yaw_rad: float) -> None:
        """Bumpless restart of every law on the reference (its differentiators on the reference's
        derivatives) and the measurement (at rest)."""
        refs, meas = _channels(ref.pos_enu_m, ref.yaw_rad), _channels(pos_enu_m, yaw_rad)
        rates, accs = ref.rates(), ref.accelerations()
        for ch, law in self.laws.items():
            law.reset(refs[ch], meas[ch], ref_rate=rates[ch], ref_acc=accs[ch])

    def restart_reference(self, ref: RefPose) -> None:
        """A new reference segment starts (the trajectory after the approach): every law's reference
        side restarts on it (``ChannelLaw.restart_reference``); the rest keeps running."""
        refs, rates, accs = _channels(ref.pos_enu_m, ref.yaw_rad), ref.rates(), ref.accelerations()
        for ch, law in self.laws.items():
            law.restart_reference(refs[ch], ref_rate=rates[ch], ref_acc=accs[ch])

    def step(self, ref: RefPose, pos_enu_m: Any, yaw_rad: float, dt_s: float,
             offset: Mapping[str, float] | None = None) -> CommandEnu:
        """One control tick: laws, then limits and geofence; the limited command is reported to the laws.

        The laws get the reference's analytic derivatives for their feed-forward. ``offset``: a
        command-side disturbance by channel (m/s, rad/s), added to the laws' output before the
        limits; each law is told the limited command minus the offset (its own share), so the
        disturbance acts on the loop like an outside push, not like the law's own output."""
        refs, meas = _channels(ref.pos_enu_m, ref.yaw_rad), _channels(pos_enu_m, yaw_rad)
        rates, accs = ref.rates(), ref.accelerations()
        u = {ch: float(self.laws[ch].update(refs[ch], meas[ch], dt_s, ref_rate=rates[ch], ref_acc=accs[ch]))
             for ch in CHANNELS}
        cmd, applied = self.finish(u, pos_enu_m, offset)
        for ch, value in applied.items():
            self.laws[ch].applied(value)
        return cmd

    def finish(self, u: Mapping[str, float], pos_enu_m: Any,
               offset: Mapping[str, float] | None = None) -> tuple[CommandEnu, dict[str, float]]:
        """The laws' raw output ``u`` by channel -> (the limited command, what each law is told it
        applied). The second half of :meth:`step`, for a caller that stepped the laws itself (a
        fleet steps every vehicle's laws in one batch: :mod:`gcs.runtime.fleet_loop`)."""
        self.raw = dict(u)
        off = {ch: float(offset.get(ch, 0.0)) for ch in CHANNELS} if offset else None
        cmd = self.limit({ch: u[ch] + off[ch] for ch in CHANNELS} if off else u, pos_enu_m)
        by = cmd.by_channel()
        applied = {ch: by[ch] - off[ch] for ch in CHANNELS} if off else by
        return cmd, applied

    def limit(self, u: Mapping[str, float], pos_enu_m: Any) -> CommandEnu:
        """Speed limits (horizontal as a vector, so the direction is kept), then the geofence."""
        lim = self.limits
        ux, uy = u["x"], u["y"]
        speed = math.hypot(ux, uy)
        if speed > lim.max_xy_speed_mps:
            s = lim.max_xy_speed_mps / speed
            ux, uy = ux * s, uy * s
            self._count("limit_xy")
        uz = _clamp(u["z"], lim.max_z_speed_mps)
        if uz != u["z"]:
            self._count("limit_z")
        uyaw = _clamp(u["yaw"], lim.max_yaw_rate_radps)
        if uyaw != u["yaw"]:
            self._count("limit_yaw")
        vel = [ux, uy, uz]
        lo, hi = self.geofence.min_enu_m, self.geofence.max_enu_m
        for i in range(3):
            p = float(pos_enu_m[i])
            if (p >= hi[i] and vel[i] > 0.0) or (p <= lo[i] and vel[i] < 0.0):
                vel[i] = 0.0
                self._count("geofence")
        return CommandEnu((vel[0], vel[1], vel[2]), uyaw)

    def _count(self, name: str) -> None:
        self.counters[name] = self.counters.get(name, 0) + 1


def law_step_s(last_s: float, now_s: float, *, grid_s: float | None) -> float:
    """The control laws' step from their clock ``last_s`` to ``now_s``, s: exact without a grid,
    else rounded to a multiple of ``grid_s`` (see :data:`LAW_DT_GRID_S`). Advancing the laws'
    clock by the returned step keeps it within ``grid_s / 2`` of ``now_s`` for ever."""
    dt = now_s - last_s
    if grid_s is None:
        return dt
    return round(dt / grid_s) * grid_s


def _clamp(v: float, m: float) -> float:
    return max(-m, min(m, v))


def _channels(pos: Any, yaw: float) -> dict[str, float]:
    return {"x": float(pos[0]), "y": float(pos[1]), "z": float(pos[2]), "yaw": float(yaw)}


def check_plan(traj: Trajectory, duration_s: float, cfg: FlightConfig) -> None:
    """Refuse, before anything is sent, a plan that leaves the geofence or the speed limits."""
    lo, hi = traj.extent(duration_s)
    box_lo, box_hi = cfg.geofence.min_enu_m, cfg.geofence.max_enu_m
    for i, axis in enumerate("xyz"):
        if lo[i] < box_lo[i] or hi[i] > box_hi[i]:
            raise FlightAborted(
                f"the trajectory {traj.name} spans {axis} = {lo[i]:.2f}..{hi[i]:.2f} m, outside the geofence "
                f"{box_lo[i]:g}..{box_hi[i]:g} m (geofence.min_enu_m / max_enu_m)")
    h = cfg.flight.takeoff_height_m
    if not box_lo[2] < h < box_hi[2]:
        raise FlightAborted(f"flight.takeoff_height_m = {h:g} m is outside the geofence height "
                            f"{box_lo[2]:g}..{box_hi[2]:g} m")
