"""The simulated vehicle: airframe physics, semi-autopilot, ground, disturbances and wind, stepped in sim time.

``SimVehicle`` is what the plant's runner drives: it sets a velocity + yaw-rate setpoint (the
semi-autopilot's input, world ENU), steps the physics by the I/O period, and reads the true
state. Pure and deterministic: no clock, no I/O; the only randomness (turbulence) comes from a
``numpy.random.Generator`` seeded by ``seed`` and re-seeded by :meth:`SimVehicle.reset`.

Frames: world ENU, body FLU, quaternions (x, y, z, w) rotating body -> world.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs.wire.frames import quat_to_euler
from plant_sim.airframes import Airframe, HoverWobble, get_airframe
from plant_sim.dynamics import STATE_SIZE, ground_contact, make_stepper
from plant_sim.inner_loop import InnerLoop
from plant_sim.wind import TURBULENCE_LEVELS, Wind

AXES: tuple[str, ...] = ("x", "y", "z", "yaw")
MIN_PHYSICS_RATE_HZ = 500.0
MAX_PHYSICS_RATE_HZ = 20000.0
LANDED_HEIGHT_M = 0.005
"""At or below this height and not climbing, the vehicle counts as landed."""
LANDED_CLIMB_MPS = 0.01
WIND_RATE_HZ = 240.0
"""Rate at which the turbulence and the hover wobble are advanced (the steady wind is exact at every substep)."""
_WOBBLE_STREAM = 0x776F62626C65  # "wobble": its own random stream, independent of the turbulence's
_WOBBLE_BLOCK = 256


@dataclass(frozen=True)
class VehicleState:
    """True state at ``t_s`` (sim time, s).

    ``pos_enu_m`` (3,) m and ``vel_enu_mps`` (3,) m/s in world ENU; ``quat_enu_xyzw`` (4,) the
    attitude, body FLU -> world ENU, order (x, y, z, w); ``omega_body_radps`` (3,) body rates in
    FLU; ``rotor_radps`` (4,) rotor speeds in the paper's eq. (2) order (front-left,
    front-right, rear-right, rear-left).
    """

    t_s: float
    pos_enu_m: NDArray[np.float64]
    vel_enu_mps: NDArray[np.float64]
    quat_enu_xyzw: NDArray[np.float64]
    omega_body_radps: NDArray[np.float64]
    rotor_radps: NDArray[np.float64]


@dataclass(frozen=True)
class Setpoint:
    """The semi-autopilot's target as applied (after its limits): velocity world ENU m/s, yaw rate rad/s."""

    vel_enu_mps: tuple[float, float, float]
    yaw_rate_radps: float


@dataclass
class _Force:
    axis: str
    value: float
    start_s: float
    end_s: float


@dataclass
class _WindEntry:
    wind: Wind
    start_s: float
    end_s: float | None


class _Wobble:
    """The airframe's hover wobble (:class:`~plant_sim.airframes.HoverWobble`): four independent unit
    Ornstein-Uhlenbeck processes, started from their stationary distribution, scaled to the force
    (N, world ENU x, y, z) and torque (N m about world +z) they exert. :meth:`advance` is exact for
    any step: ``p <- a p + sqrt(1 - a^2) n`` with ``a = exp(-dt / tau)``."""

    def __init__(self, wobble: HoverWobble, mass_kg: float, inertia_z_kgm2: float, rng: np.random.Generator) -> None:
        self._tau_s = wobble.tau_s
        self._scale = (
            mass_kg * wobble.accel_xy_mps2,
            mass_kg * wobble.accel_xy_mps2,
            mass_kg * wobble.accel_z_mps2,
            inertia_z_kgm2 * wobble.yaw_accel_radps2,
        )
        self._rng = rng
        self._p = rng.standard_normal(4).tolist()
        self._noise: list[float] = []
        self._k = 0
        self.force = self._force()

    def _force(self) -> tuple[float, float, float, float]:
        p, c = self._p, self._scale
        return (c[0] * p[0], c[1] * p[1], c[2] * p[2], c[3] * p[3])

    def advance(self, dt_s: float) -> tuple[float, float, float, float]:
        """Advance ``dt_s`` s; the force and torque now ``(fx, fy, fz, tz)``, N and N m."""
        a = math.exp(-dt_s / self._tau_s)
        b = math.sqrt(1.0 - a * a)
        k = self._k
        if k + 4 > len(self._noise):
            self._noise = self._rng.standard_normal(4 * _WOBBLE_BLOCK).tolist()
            k = 0
        n, p = self._noise, self._p
        for i in range(4):
            p[i] = a * p[i] + b * n[k + i]
        self._k = k + 4
        self.force = self._force()
        return self.force


def _finite(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
        raise ValueError(f"{name}={v!r} must be a finite number")
    f = float(v)
    if not math.isfinite(f):
        raise ValueError(f"{name}={v!r} must be a finite number")
    return f


def _vec3(name: str, v: Sequence[float]) -> tuple[float, float, float]:
    try:
        items = list(v)
    except TypeError:
        raise ValueError(f"{name}={v!r} must be 3 finite numbers") from None
    if len(items) != 3:
        raise ValueError(f"{name}={v!r} must be 3 finite numbers")
    return (_finite(name, items[0]), _finite(name, items[1]), _finite(name, items[2]))


def _axis(axis: Any) -> str:
    if axis not in AXES:
        raise ValueError(f"axis={axis!r} must be one of {', '.join(AXES)}")
    return str(axis)


class SimVehicle:
    """One simulated quadrotor with its semi-autopilot.

    ``SimVehicle(get_airframe("indoor"), physics_rate_hz=960.0, seed=0)``; :meth:`step` integrates
    with fixed RK4 substeps of at most ``1 / physics_rate_hz`` s (``physics_rate_hz`` in
    [500, 20000]). The semi-autopilot (``inner_loop``) runs its rate loop every substep.
    """

    def __init__(
        self, airframe: Airframe | None = None, physics_rate_hz: float = 960.0, seed: int = 0
    ) -> None:
        self.airframe = airframe if airframe is not None else get_airframe()
        rate = _finite("physics_rate_hz", physics_rate_hz)
        if not MIN_PHYSICS_RATE_HZ <= rate <= MAX_PHYSICS_RATE_HZ:
            raise ValueError(
                f"physics_rate_hz={physics_rate_hz!r} must be in [{MIN_PHYSICS_RATE_HZ:g}, {MAX_PHYSICS_RATE_HZ:g}]"
            )
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed={seed!r} must be a non-negative integer")
        self.physics_rate_hz = rate
        self.seed = int(seed)
        self._h = 1.0 / rate
        self._stepper = make_stepper(self.airframe)
        self.inner_loop = InnerLoop(self.airframe)
        self.reset()

    # --- lifecycle -----------------------------------------------------------------------

    def reset(
        self, pos_enu_m: Sequence[float] = (0.0, 0.0, 0.0), yaw_rad: float = 0.0, *, hovering: bool = False
    ) -> None:
        """Put the vehicle at ``pos_enu_m`` (m, ENU) level with heading ``yaw_rad``, at rest, t = 0.

        Disarmed with rotors stopped, unless ``hovering`` (which needs z > 0): then armed with
        the rotors at hover speed and a zero setpoint, as if it had been flying there. Clears
        the disturbances and re-seeds the turbulence generator.
        """
        x, y, z = _vec3("pos_enu_m", pos_enu_m)
        yaw = _finite("yaw_rad", yaw_rad)
        if z < 0.0:
            raise ValueError(f"pos_enu_m z={z!r} must be >= 0 (the floor is z = 0)")
        if hovering and z <= 0.0:
            raise ValueError("hovering=True needs a start height z > 0")
        w = self.airframe.hover_rotor_radps if hovering else 0.0
        s = [0.0] * STATE_SIZE
        s[0], s[1], s[2] = x, y, z
        s[8], s[9] = math.sin(0.5 * yaw), math.cos(0.5 * yaw)
        s[13] = s[14] = s[15] = s[16] = w
        self._s = s
        self._state: VehicleState | None = None
        self._t_s = 0.0
        self._armed = hovering
        self._on_ground = z <= 0.0
        self._sp = Setpoint((0.0, 0.0, 0.0), 0.0)
        self._forces: list[_Force] = []
        self._wind: _WindEntry | None = None
        self._wind_enu = (0.0, 0.0, 0.0)
        self._wind_elapsed_s = 0.0
        self._wind_period_s = 1.0 / WIND_RATE_HZ
        self._rng = np.random.default_rng(self.seed)
        wob = self.airframe.wobble
        self._wobble: _Wobble | None = None
        if wob.active:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, _WOBBLE_STREAM]))
            self._wobble = _Wobble(wob, self.airframe.mass_kg, self.airframe.inertia_kgm2[2], rng)
        self._wobble_elapsed_s = 0.0
        self.inner_loop.reset(yaw)

    def arm(self) -> None:
        self._armed = True

    def disarm(self) -> None:
        """Stop commanding the rotors: they spin down and, in the air, the vehicle falls to the floor."""
        self._armed = False

    @property
    def armed(self) -> bool:
        return self._armed

    # --- commands ----------------------------------------------------------------------------

    def set_setpoint(
        self, vel_enu_mps: Sequence[float] = (0.0, 0.0, 0.0), yaw_rate_radps: float = 0.0
    ) -> None:
        """Target velocity (world ENU, m/s) and yaw rate (rad/s about +z) for the semi-autopilot.

        Limited to the airframe's ``vel_xy_max_mps`` (horizontal magnitude), ``vel_up_max_mps`` /
        ``vel_down_max_mps`` and the yaw rate limit. A non-finite or malformed value is a
        ``ValueError`` and the previous setpoint stays.
        """
        vx, vy, vz = _vec3("vel_enu_mps", vel_enu_mps)
        r = _finite("yaw_rate_radps", yaw_rate_radps)
        p = self.airframe.inner_loop
        h = math.hypot(vx, vy)
        if h > p.vel_xy_max_mps:
            vx, vy = vx * p.vel_xy_max_mps / h, vy * p.vel_xy_max_mps / h
        vz = min(max(vz, -p.vel_down_max_mps), p.vel_up_max_mps)
        rmax = p.rate_max_radps[2]
        r = min(max(r, -rmax), rmax)
        self._sp = Setpoint((vx, vy, vz), r)

    @property
    def setpoint(self) -> Setpoint:
        return self._sp

    # --- integration ---------------------------------------------------------------------------

    def step(self, dt_s: float) -> None:
        """Advance ``dt_s`` s (finite, > 0, <= 60) in ``ceil(dt_s * physics_rate_hz)`` equal RK4 substeps."""
        dt = _finite("dt_s", dt_s)
        if not 0.0 < dt <= 60.0:
            raise ValueError(f"dt_s={dt_s!r} must be in (0, 60]")
        n = max(1, math.ceil(dt / self._h - 1e-9))
        h = dt / n
        stepper = self._stepper
        af = self.airframe
        loop = self.inner_loop
        sp_v = self._sp.vel_enu_mps
        sp_r = self._sp.yaw_rate_radps
        s = self._s
        t0 = self._t_s
        wobble = self._wobble
        for i in range(n):
            t = t0 + i * h
            fx, fy, fz, tz = self._external(t)
            if wobble is not None:
                self._wobble_elapsed_s += h
                if self._wobble_elapsed_s >= self._wind_period_s - 1e-9:
                    wobble.advance(self._wobble_elapsed_s)
                    self._wobble_elapsed_s = 0.0
                if self._armed and not self._on_ground:
                    bx, by, bz, bt = wobble.force
                    fx, fy, fz, tz = fx + bx, fy + by, fz + bz, tz + bt
            wx, wy, wz = self._sample_wind(t, h, s)
            c1, c2, c3, c4 = loop.update(s, sp_v, sp_r, self._armed, self._on_ground, h)
            u = (c1, c2, c3, c4, fx, fy, fz, tz, wx, wy, wz)
            s = stepper(s, u, h)
            self._on_ground = ground_contact(af, s, u)
        self._s = s
        self._state = None
        self._t_s = t0 + dt

    def _external(self, t: float) -> tuple[float, float, float, float]:
        if not self._forces:
            return (0.0, 0.0, 0.0, 0.0)
        # A force acts on every substep that starts before its end time.
        self._forces = [fo for fo in self._forces if t < fo.end_s - 1e-12]
        fx = fy = fz = tz = 0.0
        for fo in self._forces:
            if fo.axis == "x":
                fx += fo.value
            elif fo.axis == "y":
                fy += fo.value
            elif fo.axis == "z":
                fz += fo.value
            else:
                tz += fo.value
        return (fx, fy, fz, tz)

    def _sample_wind(self, t: float, h: float, s: list[float]) -> tuple[float, float, float]:
        entry = self._wind
        if entry is None:
            return (0.0, 0.0, 0.0)
        if entry.end_s is not None and t >= entry.end_s - 1e-12:
            self._wind = None
            self._wind_enu = (0.0, 0.0, 0.0)
            return self._wind_enu
        # The turbulence is resampled at WIND_RATE_HZ (held in between): its spectrum ends far below that.
        self._wind_elapsed_s += h
        if self._wind_elapsed_s >= self._wind_period_s - 1e-9:
            mx, my, _ = entry.wind.mean_enu_mps
            airspeed = math.sqrt((s[3] - mx) ** 2 + (s[4] - my) ** 2 + s[5] ** 2)
            self._wind_enu = entry.wind.sample(self._wind_elapsed_s, airspeed)
            self._wind_elapsed_s = 0.0
        return self._wind_enu

    # --- disturbances --------------------------------------------------------------------------

    def apply_impulse(self, axis: str, value: float) -> None:
        """Instantaneous velocity change: ``value`` m/s along ENU x/y/z, or rad/s of yaw rate about world +z."""
        ax = _axis(axis)
        v = _finite("value", value)
        s = self._s
        self._state = None
        if ax == "yaw":
            qx, qy, qz, qw = s[6], s[7], s[8], s[9]
            # World +z expressed in the body: the third row of R.
            s[10] += v * 2.0 * (qx * qz - qw * qy)
            s[11] += v * 2.0 * (qy * qz + qw * qx)
            s[12] += v * (1.0 - 2.0 * (qx * qx + qy * qy))
        else:
            s[3 + "xyz".index(ax)] += v
        if s[5] > 0.0:
            self._on_ground = False

    def add_force(self, axis: str, value: float, duration_s: float) -> None:
        """External force ``value`` N along ENU x/y/z, or torque N*m about world +z (``"yaw"``), for ``duration_s`` s.

        Forces overlap and add; each ends on its own after its duration (sim time).
        """
        ax = _axis(axis)
        v = _finite("value", value)
        d = _finite("duration_s", duration_s)
        if d < 0.0:
            raise ValueError(f"duration_s={duration_s!r} must be >= 0")
        self._forces.append(_Force(ax, v, self._t_s, self._t_s + d))

    def set_wind(
        self,
        speed_mps: float,
        direction_deg: float,
        turbulence: str = "none",
        duration_s: float | None = None,
    ) -> None:
        """Steady wind of ``speed_mps`` blowing toward ``direction_deg`` (ccw from +x east) plus Dryden turbulence.

        ``turbulence`` is one of ``none``, ``light``, ``moderate``, ``severe``. It replaces any
        previous wind and lasts ``duration_s`` s of sim time, or until cleared when None.
        """
        sp = _finite("speed_mps", speed_mps)
        if sp < 0.0:
            raise ValueError(f"speed_mps={speed_mps!r} must be >= 0")
        dr = _finite("direction_deg", direction_deg)
        if turbulence not in TURBULENCE_LEVELS:
            raise ValueError(f"turbulence={turbulence!r} must be one of {', '.join(TURBULENCE_LEVELS)}")
        end: float | None = None
        if duration_s is not None:
            d = _finite("duration_s", duration_s)
            if d < 0.0:
                raise ValueError(f"duration_s={duration_s!r} must be >= 0")
            end = self._t_s + d
        wind = Wind(sp, dr, turbulence, self._rng)
        self._wind = _WindEntry(wind, self._t_s, end)
        self._wind_enu = wind.current_enu_mps()
        self._wind_elapsed_s = 0.0

    def clear_disturbances(self) -> None:
        """Remove every active force and the wind."""
        self._forces = []
        self._wind = None
        self._wind_enu = (0.0, 0.0, 0.0)

    @property
    def active_disturbances(self) -> list[dict[str, Any]]:
        """The forces and wind still acting, as dicts (``remaining_s`` None = until cleared)."""
        t = self._t_s
        out: list[dict[str, Any]] = [
            {"kind": "force", "axis": fo.axis, "value": fo.value, "remaining_s": fo.end_s - t}
            for fo in self._forces
            if t < fo.end_s - 1e-12
        ]
        w = self._wind
        if w is not None and (w.end_s is None or t < w.end_s - 1e-12):
            out.append(
                {
                    "kind": "wind",
                    "speed_mps": w.wind.speed_mps,
                    "direction_deg": w.wind.direction_deg,
                    "turbulence": w.wind.turbulence,
                    "remaining_s": None if w.end_s is None else w.end_s - t,
                }
            )
        return out

    # --- state ---------------------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Sim time since :meth:`reset`, s."""
        return self._t_s

    @property
    def state(self) -> VehicleState:
        """The true state now. Built once per step and shared by every reader (the runner reads it
        for telemetry, mocap, the truth log and the autopilot), so its arrays are read-only."""
        if self._state is None:
            s = self._s
            arrays = [np.array(s[0:3]), np.array(s[3:6]), np.array(s[6:10]), np.array(s[10:13]), np.array(s[13:17])]
            for a in arrays:
                a.setflags(write=False)
            self._state = VehicleState(self._t_s, *arrays)
        return self._state

    @property
    def euler_rad(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) rad, Z-Y-X convention, ENU/FLU."""
        return quat_to_euler(self._s[6:10])

    @property
    def wobble_force(self) -> tuple[float, float, float, float]:
        """The hover wobble's force (N, ENU x, y, z) and torque (N m about +z) now; zeros without one.
        It acts only while the vehicle is armed and off the floor."""
        return self._wobble.force if self._wobble is not None else (0.0, 0.0, 0.0, 0.0)

    @property
    def wind_enu_mps(self) -> tuple[float, float, float]:
        """The wind velocity (ENU, m/s) acting during the last substep."""
        return self._wind_enu

    @property
    def landed(self) -> bool:
        """Resting on the floor: height <= 5 mm and not climbing (vz <= 0.01 m/s)."""
        return self._s[2] <= LANDED_HEIGHT_M and self._s[5] <= LANDED_CLIMB_MPS
