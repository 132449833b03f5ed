"""Reference trajectories with analytic derivatives, in ENU (x east, y north, z up), metres and radians.

``make_trajectory(name, params)`` builds one; ``traj.sample(t_s)`` gives the
reference at ``t_s`` seconds since the tracking phase started (t_s >= 0), with
velocity and acceleration from closed-form derivatives (a cubic Hermite
interpolant for ``csv:PATH``). Before t = 0 the vehicle hovers at
``traj.start_pose()``.

Trajectories and their parameters (defaults from the paper where it gives them):

=============  ==============================================================================
``hover``      hold ``(x_m, y_m, height_m)`` = (0, 0, 1.0), ``yaw_rad`` = 0. 30 s.
``step-z``     start at ``start_height_m`` = 0.4, step to ``height_m`` = 0.7 at t = 0
               (paper: z_r = 0.7 m). Also ``x_m``, ``y_m``, ``yaw_rad``. 60 s.
``step-yaw``   at ``height_m`` = 1.0, yaw from ``start_yaw_rad`` = 0 to ``yaw_rad`` = 0.2 at
               t = 0 (paper: psi_r = 0.2 rad). Also ``x_m``, ``y_m``. 60 s.
``sine-z``     z = ``height_m`` + ``amplitude_m`` sin(``omega_radps`` t) = 1 + 0.3 sin 0.4t
               (paper). Also ``x_m``, ``y_m``, ``yaw_rad``. 60 s.
``sine-yaw``   yaw = ``yaw_rad`` + ``amplitude_rad`` sin(``omega_radps`` t) = 0.25 sin 0.5t
               (paper), at ``height_m`` = 1.0. Also ``x_m``, ``y_m``. 60 s.
``circle``     x = cx + r sin(w t), y = cy + r cos(w t), z = h with ``radius_m`` = 1.8,
               ``omega_radps`` = 0.4, ``height_m`` = 1.0 (paper), ``center_x_m`` = ``center_y_m``
               = 0, ``yaw_rad`` = 0. 100 s (paper).
``figure8``    lemniscate of Gerono: x = cx + a sin(w t), y = cy + (a/2) sin(2 w t), z = h with
               ``radius_m`` (a) = 1.5, ``omega_radps`` = 0.4, ``height_m`` = 1.0, ``center_x_m``,
               ``center_y_m``, ``yaw_rad``. Two laps: 4 pi / w = 31.4 s.
``helix``      the circle (``radius_m`` = 1.5, ``omega_radps`` = 0.4) while z climbs smoothly
               from ``height_m`` = 0.7 to ``height_m + climb_m`` (1.7 m) and back:
               z = h + climb (1 - cos(``climb_omega_radps`` t)) / 2, climb_omega = 0.1 rad/s;
               ``center_x_m``, ``center_y_m``, ``yaw_rad``. One climb and descent: 62.8 s.
``csv:PATH``   a user's file with header ``t,x,y,z`` or ``t,x,y,z,yaw`` (s, m, m, m, rad; ENU);
               ``#`` comment lines and blank lines are skipped. A cubic Hermite interpolant
               through the rows (tangents by finite differences of the neighbours, zero at the
               first and last row so the vehicle starts and ends at rest); held at the first
               row before its t and at the last row after it; yaw is unwrapped. Default
               duration: the last t. No parameters.
=============  ==============================================================================

Any unknown name or parameter is a :class:`TrajectoryError` listing what is allowed.
"""

from __future__ import annotations

import csv
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np
from numpy.typing import NDArray

from gcs.wire.errors import UserFacingError

Vec = NDArray[np.float64]
_NO_PARAMS: Mapping[str, float] = MappingProxyType({})


class TrajectoryError(UserFacingError, ValueError):
    """An unknown trajectory, parameter, or an unusable CSV file.

    ``param`` is the offending parameter (``"name"`` for the trajectory's name,
    ``"params.<p>"`` for a parameter), ``value`` its value and ``reason`` the
    sentence without the prefix, so the config can name the key.
    """

    def __init__(self, message: str, *, param: str | None = None, value: object = None, reason: str = "") -> None:
        super().__init__(message)
        self.param = param
        self.value = value
        self.reason = reason or message


@dataclass(frozen=True, slots=True)
class RefSample:
    """The reference at one instant. ENU, SI units; yaw about +z from +x (rad, continuous)."""

    t_s: float
    pos_enu_m: Vec  # (3,)
    vel_enu_mps: Vec  # (3,)
    acc_enu_mps2: Vec  # (3,)
    yaw_rad: float
    yaw_rate_radps: float
    yaw_acc_radps2: float

    def channel(self, name: str) -> float:
        """The reference of one control channel: ``"x"``, ``"y"``, ``"z"`` (m) or ``"yaw"`` (rad)."""
        if name == "yaw":
            return self.yaw_rad
        return float(self.pos_enu_m["xyz".index(name)])


def _ref(t_s: float, p: tuple[float, float, float], v: tuple[float, float, float],
         a: tuple[float, float, float], yaw: float, yaw_rate: float, yaw_acc: float) -> RefSample:
    return RefSample(
        t_s=float(t_s),
        pos_enu_m=np.array(p, dtype=np.float64),
        vel_enu_mps=np.array(v, dtype=np.float64),
        acc_enu_mps2=np.array(a, dtype=np.float64),
        yaw_rad=float(yaw),
        yaw_rate_radps=float(yaw_rate),
        yaw_acc_radps2=float(yaw_acc),
    )


class Trajectory(ABC):
    """A reference trajectory.

    * ``name``: as given to :func:`make_trajectory`;
    * ``default_duration_s``: how long the tracking phase lasts unless the config says otherwise;
    * ``params``: every parameter with its value (defaults filled in);
    * :meth:`sample`: the reference at ``t_s >= 0`` (negative times are treated as 0);
    * :meth:`start_pose`: where the vehicle hovers before t = 0.
    """

    name: str
    default_duration_s: float
    params: Mapping[str, float]

    @abstractmethod
    def sample(self, t_s: float) -> RefSample:
        """The reference at ``t_s`` seconds since tracking started, with analytic derivatives."""

    def start_pose(self) -> tuple[Vec, float]:
        """``(pos_enu_m (3,), yaw_rad)`` to hover at before t = 0 (default: ``sample(0)``)."""
        s = self.sample(0.0)
        return s.pos_enu_m.copy(), s.yaw_rad

    def path(self, duration_s: float | None = None, dt_s: float = 0.05) -> Vec:
        """Positions (N, 3) ENU m at ``dt_s`` spacing over ``[0, duration_s]`` (e.g. to draw the plan)."""
        dur = self.default_duration_s if duration_s is None else duration_s
        n = max(2, int(math.ceil(dur / dt_s)) + 1)
        ts = np.linspace(0.0, dur, n)
        return np.array([self.sample(float(t)).pos_enu_m for t in ts])

    def extent(self, duration_s: float | None = None) -> tuple[Vec, Vec]:
        """``(min_enu_m, max_enu_m)`` of the path and the start pose (e.g. for a geofence check)."""
        pts = np.vstack([self.path(duration_s, 0.02), self.start_pose()[0][None, :]])
        return pts.min(axis=0), pts.max(axis=0)


# --- parameter handling -------------------------------------------------------------

# kind: "pos" (> 0) or "any" (finite)
_Spec = dict[str, tuple[float, str]]


def _resolve(name: str, spec: _Spec, given: Mapping[str, float]) -> dict[str, float]:
    unknown = sorted(set(given) - set(spec))
    if unknown:
        allowed = ", ".join(spec) if spec else "none"
        raise TrajectoryError(
            f"trajectory {name}: unknown parameter {unknown[0]!r} (allowed: {allowed})",
            param=f"params.{unknown[0]}", value=given[unknown[0]],
            reason=f"unknown parameter for {name} (allowed: {allowed})",
        )
    out: dict[str, float] = {}
    for key, (default, kind) in spec.items():
        raw = given.get(key, default)
        if isinstance(raw, bool) or not isinstance(raw, int | float):
            raise TrajectoryError(f"trajectory {name}: {key} = {raw!r}: must be a number",
                                  param=f"params.{key}", value=raw, reason="must be a number")
        val = float(raw)
        if not math.isfinite(val):
            raise TrajectoryError(f"trajectory {name}: {key} = {val}: must be finite",
                                  param=f"params.{key}", value=val, reason="must be finite")
        if kind == "pos" and val <= 0.0:
            raise TrajectoryError(f"trajectory {name}: {key} = {val}: must be > 0",
                                  param=f"params.{key}", value=val, reason="must be > 0")
        out[key] = val
    return out


_XY = {"x_m": (0.0, "any"), "y_m": (0.0, "any")}
_CENTER = {"center_x_m": (0.0, "any"), "center_y_m": (0.0, "any")}


class _Analytic(Trajectory):
    SPEC: _Spec = {}
    DURATION_S = 60.0

    def __init__(self, name: str, params: Mapping[str, float]) -> None:
        self.name = name
        self.params = _resolve(name, self.SPEC, params)
        self.default_duration_s = self._duration()

    def _duration(self) -> float:
        return self.DURATION_S

    def _p(self, key: str) -> float:
        return self.params[key]


class Hover(_Analytic):
    SPEC = {"height_m": (1.0, "pos"), **_XY, "yaw_rad": (0.0, "any")}
    DURATION_S = 30.0

    def sample(self, t_s: float) -> RefSample:
        p = (self._p("x_m"), self._p("y_m"), self._p("height_m"))
        return _ref(max(t_s, 0.0), p, (0, 0, 0), (0, 0, 0), self._p("yaw_rad"), 0.0, 0.0)


class StepZ(_Analytic):
    SPEC = {"start_height_m": (0.4, "pos"), "height_m": (0.7, "pos"), **_XY, "yaw_rad": (0.0, "any")}

    def sample(self, t_s: float) -> RefSample:
        p = (self._p("x_m"), self._p("y_m"), self._p("height_m"))
        return _ref(max(t_s, 0.0), p, (0, 0, 0), (0, 0, 0), self._p("yaw_rad"), 0.0, 0.0)

    def start_pose(self) -> tuple[Vec, float]:
        return np.array([self._p("x_m"), self._p("y_m"), self._p("start_height_m")]), self._p("yaw_rad")


class StepYaw(_Analytic):
    SPEC = {"start_yaw_rad": (0.0, "any"), "yaw_rad": (0.2, "any"), "height_m": (1.0, "pos"), **_XY}

    def sample(self, t_s: float) -> RefSample:
        p = (self._p("x_m"), self._p("y_m"), self._p("height_m"))
        return _ref(max(t_s, 0.0), p, (0, 0, 0), (0, 0, 0), self._p("yaw_rad"), 0.0, 0.0)

    def start_pose(self) -> tuple[Vec, float]:
        return np.array([self._p("x_m"), self._p("y_m"), self._p("height_m")]), self._p("start_yaw_rad")


class SineZ(_Analytic):
    SPEC = {"height_m": (1.0, "pos"), "amplitude_m": (0.3, "any"), "omega_radps": (0.4, "any"),
            **_XY, "yaw_rad": (0.0, "any")}

    def sample(self, t_s: float) -> RefSample:
        t = max(t_s, 0.0)
        a, w = self._p("amplitude_m"), self._p("omega_radps")
        z = self._p("height_m") + a * math.sin(w * t)
        vz = a * w * math.cos(w * t)
        az = -a * w * w * math.sin(w * t)
        return _ref(t, (self._p("x_m"), self._p("y_m"), z), (0, 0, vz), (0, 0, az), self._p("yaw_rad"), 0.0, 0.0)


class SineYaw(_Analytic):
    SPEC = {"amplitude_rad": (0.25, "any"), "omega_radps": (0.5, "any"), "yaw_rad": (0.0, "any"),
            "height_m": (1.0, "pos"), **_XY}

    def sample(self, t_s: float) -> RefSample:
        t = max(t_s, 0.0)
        a, w = self._p("amplitude_rad"), self._p("omega_radps")
        yaw = self._p("yaw_rad") + a * math.sin(w * t)
        p = (self._p("x_m"), self._p("y_m"), self._p("height_m"))
        return _ref(t, p, (0, 0, 0), (0, 0, 0), yaw, a * w * math.cos(w * t), -a * w * w * math.sin(w * t))


class Circle(_Analytic):
    SPEC = {"radius_m": (1.8, "pos"), "omega_radps": (0.4, "any"), "height_m": (1.0, "pos"),
            **_CENTER, "yaw_rad": (0.0, "any")}
    DURATION_S = 100.0

    def _xy(self, t: float) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
        r, w = self._p("radius_m"), self._p("omega_radps")
        s, c = math.sin(w * t), math.cos(w * t)
        return (
            (self._p("center_x_m") + r * s, self._p("center_y_m") + r * c),
            (r * w * c, -r * w * s),
            (-r * w * w * s, -r * w * w * c),
        )

    def _z(self, t: float) -> tuple[float, float, float]:
        return self._p("height_m"), 0.0, 0.0

    def sample(self, t_s: float) -> RefSample:
        t = max(t_s, 0.0)
        (x, y), (vx, vy), (ax, ay) = self._xy(t)
        z, vz, az = self._z(t)
        return _ref(t, (x, y, z), (vx, vy, vz), (ax, ay, az), self._p("yaw_rad"), 0.0, 0.0)


class Helix(Circle):
    SPEC = {"radius_m": (1.5, "pos"), "omega_radps": (0.4, "any"), "height_m": (0.7, "pos"),
            "climb_m": (1.0, "any"), "climb_omega_radps": (0.1, "any"), **_CENTER, "yaw_rad": (0.0, "any")}

    def _duration(self) -> float:
        wz = abs(self._p("climb_omega_radps"))
        return 2.0 * math.pi / wz if wz > 0 else 60.0

    def _z(self, t: float) -> tuple[float, float, float]:
        c, wz = self._p("climb_m"), self._p("climb_omega_radps")
        return (
            self._p("height_m") + 0.5 * c * (1.0 - math.cos(wz * t)),
            0.5 * c * wz * math.sin(wz * t),
            0.5 * c * wz * wz * math.cos(wz * t),
        )


class Figure8(_Analytic):
    SPEC = {"radius_m": (1.5, "pos"), "omega_radps": (0.4, "any"), "height_m": (1.0, "pos"),
            **_CENTER, "yaw_rad": (0.0, "any")}

    def _duration(self) -> float:
        w = abs(self._p("omega_radps"))
        return 4.0 * math.pi / w if w > 0 else 60.0

    def sample(self, t_s: float) -> RefSample:
        t = max(t_s, 0.0)
        a, w = self._p("radius_m"), self._p("omega_radps")
        s1, c1 = math.sin(w * t), math.cos(w * t)
        s2, c2 = math.sin(2 * w * t), math.cos(2 * w * t)
        x = self._p("center_x_m") + a * s1
        y = self._p("center_y_m") + 0.5 * a * s2
        return _ref(
            t, (x, y, self._p("height_m")),
            (a * w * c1, a * w * c2, 0.0),
            (-a * w * w * s1, -2.0 * a * w * w * s2, 0.0),
            self._p("yaw_rad"), 0.0, 0.0,
        )


# --- csv:PATH -------------------------------------------------------------------------


class CsvTrajectory(Trajectory):
    """Rows ``t,x,y,z[,yaw]`` through a cubic Hermite interpolant; see the module docstring."""

    def __init__(self, name: str, path: Path, params: Mapping[str, float]) -> None:
        _resolve(name, {}, params)
        self.name = name
        self.params = {}
        self.path_file = path
        t, vals = _read_csv(name, path)
        self._t = t
        self._v = vals  # (N, 4): x, y, z, yaw (unwrapped)
        n = len(t)
        tangents = np.zeros_like(vals)
        if n > 2:
            tangents[1:-1] = (vals[2:] - vals[:-2]) / (t[2:] - t[:-2])[:, None]
        self._m = tangents
        self.default_duration_s = float(t[-1])

    def sample(self, t_s: float) -> RefSample:
        t = max(float(t_s), 0.0)
        ts, v = self._t, self._v
        zero = (0.0, 0.0, 0.0)
        if t <= ts[0] or t >= ts[-1]:
            row = v[0] if t <= ts[0] else v[-1]
            return _ref(t, (row[0], row[1], row[2]), zero, zero, row[3], 0.0, 0.0)
        i = int(np.searchsorted(ts, t, side="right")) - 1
        h = ts[i + 1] - ts[i]
        s = (t - ts[i]) / h
        p0, p1 = v[i], v[i + 1]
        m0, m1 = self._m[i] * h, self._m[i + 1] * h
        s2, s3 = s * s, s * s * s
        pos = (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * m0 + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * m1
        vel = ((6 * s2 - 6 * s) * p0 + (3 * s2 - 4 * s + 1) * m0 + (-6 * s2 + 6 * s) * p1 + (3 * s2 - 2 * s) * m1) / h
        acc = ((12 * s - 6) * p0 + (6 * s - 4) * m0 + (-12 * s + 6) * p1 + (6 * s - 2) * m1) / (h * h)
        return RefSample(
            t_s=t, pos_enu_m=pos[:3].copy(), vel_enu_mps=vel[:3].copy(), acc_enu_mps2=acc[:3].copy(),
            yaw_rad=float(pos[3]), yaw_rate_radps=float(vel[3]), yaw_acc_radps2=float(acc[3]),
        )

    def start_pose(self) -> tuple[Vec, float]:
        return self._v[0, :3].copy(), float(self._v[0, 3])


def _read_csv(name: str, path: Path) -> tuple[Vec, Vec]:
    def fail(why: str) -> TrajectoryError:
        return TrajectoryError(f"trajectory {name}: {why}", param="name", value=name, reason=why)

    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise fail(f"file {str(path)!r} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise fail(f"cannot read {str(path)!r}: {exc}") from None
    rows = [(i + 1, r) for i, r in enumerate(csv.reader(text.splitlines()))
            if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
    if not rows:
        raise fail(f"{path} is empty; expected a header t,x,y,z[,yaw] and at least two rows")
    line, header = rows[0]
    cols = [c.strip().lower() for c in header]
    if cols not in (["t", "x", "y", "z"], ["t", "x", "y", "z", "yaw"]):
        raise fail(f"{path} line {line}: header {','.join(header)!r} must be t,x,y,z or t,x,y,z,yaw")
    data = []
    for line, r in rows[1:]:
        if len(r) != len(cols):
            raise fail(f"{path} line {line}: {len(r)} values, the header has {len(cols)}")
        try:
            vals = [float(c) for c in r]
        except ValueError:
            raise fail(f"{path} line {line}: {','.join(r)!r} is not all numbers") from None
        if not all(math.isfinite(x) for x in vals):
            raise fail(f"{path} line {line}: NaN or infinite value")
        if len(vals) == 4:
            vals.append(0.0)
        data.append(vals)
    if len(data) < 2:
        raise fail(f"{path} needs at least two rows after the header, has {len(data)}")
    arr = np.array(data, dtype=np.float64)
    t = arr[:, 0]
    if t[0] < 0.0:
        raise fail(f"{path} line {rows[1][0]}: t = {t[0]} must be >= 0 (s since tracking starts)")
    bad = np.nonzero(np.diff(t) <= 0.0)[0]
    if bad.size:
        k = int(bad[0]) + 1
        raise fail(f"{path} line {rows[k + 1][0]}: t = {t[k]} is not after the previous t = {t[k - 1]}")
    vals_out = arr[:, 1:5].copy()
    vals_out[:, 3] = np.unwrap(vals_out[:, 3])
    return t.copy(), vals_out


# --- registry -------------------------------------------------------------------------

_ANALYTIC: dict[str, type[_Analytic]] = {
    "hover": Hover,
    "step-z": StepZ,
    "step-yaw": StepYaw,
    "sine-z": SineZ,
    "sine-yaw": SineYaw,
    "circle": Circle,
    "figure8": Figure8,
    "helix": Helix,
}
TRAJECTORY_NAMES: tuple[str, ...] = (*_ANALYTIC, "csv:PATH")


def trajectory_params(name: str) -> dict[str, float]:
    """The parameters of an analytic trajectory with their defaults (``{}`` for csv:PATH)."""
    if name.startswith("csv:"):
        return {}
    if name not in _ANALYTIC:
        raise _unknown(name)
    return {k: d for k, (d, _) in _ANALYTIC[name].SPEC.items()}


def _unknown(name: str) -> TrajectoryError:
    from gcs.wire.errors import did_you_mean

    known = ", ".join(TRAJECTORY_NAMES)
    hint = did_you_mean(name, [n for n in TRAJECTORY_NAMES if n != "csv:PATH"])
    return TrajectoryError(f"unknown trajectory {name!r}{hint} (known: {known})", param="name", value=name,
                           reason=f"unknown trajectory{hint} (known: {known})")


def make_trajectory(name: str, params: Mapping[str, float] = _NO_PARAMS) -> Trajectory:
    """Build a trajectory by name with parameter overrides (see the module docstring).

    Raises :class:`TrajectoryError` for an unknown name or parameter, a parameter
    out of range, or an unusable CSV file.
    """
    if name.startswith("csv:"):
        path = name[4:]
        if not path:
            raise TrajectoryError("trajectory csv:PATH needs a file path, e.g. csv:waypoints.csv",
                                  param="name", value=name, reason="csv:PATH needs a file path")
        return CsvTrajectory(name, Path(path).expanduser(), params)
    cls = _ANALYTIC.get(name)
    if cls is None:
        raise _unknown(name)
    return cls(name, params)


# --- formation: one shared trajectory, flown offset in space and shifted in time -----------------


class Formation(Trajectory):
    """``base`` flown ``time_shift_s`` ahead and moved by ``offset_enu_m`` (ENU, m): the reference
    at ``t_s`` is ``base.sample(t_s + time_shift_s)`` with ``offset_enu_m`` added to the position
    (velocity, acceleration and yaw unchanged). A fleet spreads its vehicles with it: offsets for
    a formation, time shifts to space vehicles along one closed path. Same name, parameters and
    default duration as ``base``."""

    def __init__(self, base: Trajectory, offset_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 time_shift_s: float = 0.0) -> None:
        if len(offset_enu_m) != 3 or not all(math.isfinite(c) for c in offset_enu_m):
            raise TrajectoryError(f"offset_enu_m = {list(offset_enu_m)!r} must be three finite numbers (m)",
                                  param="offset_enu_m", value=list(offset_enu_m),
                                  reason="must be three finite numbers (m)")
        if not (math.isfinite(time_shift_s) and time_shift_s >= 0.0):
            raise TrajectoryError(f"time_shift_s = {time_shift_s!r} must be a finite number >= 0 (s)",
                                  param="time_shift_s", value=time_shift_s,
                                  reason="must be a finite number >= 0 (s)")
        self.base = base
        self.offset_enu_m = np.array(offset_enu_m, dtype=np.float64)
        self.time_shift_s = float(time_shift_s)
        self.name = base.name
        self.default_duration_s = base.default_duration_s
        self.params = base.params

    def sample(self, t_s: float) -> RefSample:
        s = self.base.sample(max(0.0, float(t_s)) + self.time_shift_s)
        return RefSample(t_s=float(t_s), pos_enu_m=s.pos_enu_m + self.offset_enu_m, vel_enu_mps=s.vel_enu_mps,
                         acc_enu_mps2=s.acc_enu_mps2, yaw_rad=s.yaw_rad, yaw_rate_radps=s.yaw_rate_radps,
                         yaw_acc_radps2=s.yaw_acc_radps2)

    def start_pose(self) -> tuple[Vec, float]:
        if self.time_shift_s == 0.0:
            # The base's own hover point (step trajectories start elsewhere than sample(0)).
            pos, yaw = self.base.start_pose()
            return pos + self.offset_enu_m, yaw
        s = self.sample(0.0)
        return s.pos_enu_m.copy(), s.yaw_rad


class StartedFrom(Trajectory):
    """``base`` with another hover pose before t = 0: the vehicle waits at ``start_pos_enu_m`` (ENU m)
    with ``start_yaw_rad`` and at t = 0 the reference is ``base.sample(0)``, so the jump between the
    two is part of the flight (the paper's circle, flown from hover at the origin while its reference
    starts at (0, 1.8 m)). Sampling, name, parameters and duration are ``base``'s; a new reference
    segment starts at t = 0, and the laws restart their reference differentiators there on the
    trajectory's own value and derivatives."""

    def __init__(self, base: Trajectory, start_pos_enu_m: tuple[float, float, float] | None = None,
                 start_yaw_rad: float | None = None) -> None:
        own_pos, own_yaw = base.start_pose()
        pos = own_pos if start_pos_enu_m is None else np.array(start_pos_enu_m, dtype=np.float64)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise TrajectoryError(f"start_pos_enu_m = {list(start_pos_enu_m or ())!r} must be three finite numbers (m)",
                                  param="start_pos_enu_m", value=start_pos_enu_m,
                                  reason="must be three finite numbers (m)")
        yaw = own_yaw if start_yaw_rad is None else float(start_yaw_rad)
        if not math.isfinite(yaw):
            raise TrajectoryError(f"start_yaw_rad = {start_yaw_rad!r} must be a finite number (rad)",
                                  param="start_yaw_rad", value=start_yaw_rad, reason="must be a finite number (rad)")
        self.base = base
        self._start = (pos, yaw)
        self.name = base.name
        self.default_duration_s = base.default_duration_s
        self.params = base.params

    def sample(self, t_s: float) -> RefSample:
        return self.base.sample(t_s)

    def start_pose(self) -> tuple[Vec, float]:
        return self._start[0].copy(), self._start[1]


def with_start_pose(base: Trajectory, start_pos_enu_m: tuple[float, float, float] | None = None,
                    start_yaw_rad: float | None = None) -> Trajectory:
    """``base`` itself without an override, else :class:`StartedFrom` of it."""
    if start_pos_enu_m is None and start_yaw_rad is None:
        return base
    return StartedFrom(base, start_pos_enu_m, start_yaw_rad)


def in_formation(base: Trajectory, offset_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 time_shift_s: float = 0.0) -> Trajectory:
    """``base`` itself when there is no offset and no shift, else :class:`Formation` of it."""
    if time_shift_s == 0.0 and all(c == 0.0 for c in offset_enu_m):
        return base
    return Formation(base, offset_enu_m, time_shift_s)


def period_s(traj: Trajectory) -> float | None:
    """The lap time of a closed path (circle, helix's circle, figure8): ``2 pi / omega_radps``;
    ``None`` for a trajectory that is not periodic in the plane."""
    if traj.name in ("circle", "helix", "figure8"):
        omega = float(traj.params.get("omega_radps", 0.0))
        if omega > 0.0:
            return 2.0 * math.pi / omega
    return None


class FormationError(UserFacingError, ValueError):
    """The vehicles do not fit in the box with the clearance asked for."""


def formation_slots(traj: Trajectory, duration_s: float, n: int, box_min_enu_m: tuple[float, float, float],
                    box_max_enu_m: tuple[float, float, float],
                    clearance_m: float) -> list[tuple[tuple[float, float, float], float]]:
    """Places for ``n`` vehicles flying ``traj``: ``(offset_enu_m, time_shift_s)`` per vehicle.

    A closed path (circle, helix, figure-8) on which vehicles a lap / n apart in time never come
    closer than ``clearance_m`` (checked over a lap) spreads them along the one path: it needs no
    more room than one vehicle. Anything else (hover, steps, sines, a figure-8 flown by two, whose
    halves cross in the middle, a CSV path) is flown side by side: a grid of copies
    of the path, ``clearance_m`` apart from path edge to path edge, kept as near the original place
    as the box (ENU m) allows; the most compact grid that fits wins. Raises :class:`FormationError`
    naming the room needed and the room there is.
    """
    if n < 1:
        raise FormationError(f"a formation needs at least one vehicle, not {n}")
    if not (math.isfinite(clearance_m) and clearance_m > 0.0):
        raise FormationError(f"the spacing {clearance_m!r} m must be a finite number > 0")
    zero = (0.0, 0.0, 0.0)
    if n == 1:
        return [(zero, 0.0)]
    lap = period_s(traj)
    if lap is not None:
        shifts = [i * lap / n for i in range(n)]
        if min_separation_m(traj, shifts, lap) >= clearance_m:
            return [(zero, sh) for sh in shifts]
    lo, hi = traj.extent(duration_s)
    size = [float(hi[i] - lo[i]) for i in range(2)]
    pitch = [size[i] + clearance_m for i in range(2)]
    # Offsets keeping the path inside the box, per axis: [box_min - lo, box_max - hi].
    room = [(box_min_enu_m[i] - float(lo[i]), box_max_enu_m[i] - float(hi[i])) for i in range(2)]
    best: tuple[int, float, int] | None = None
    for cols in range(1, n + 1):
        rows = -(-n // cols)
        spans = ((cols - 1) * pitch[0], (rows - 1) * pitch[1])
        if all(spans[i] <= room[i][1] - room[i][0] + 1e-9 for i in range(2)):
            score = (rows, max(spans), cols)  # a row is easiest to watch; then the smallest block
            if best is None or score < best:
                best = score
    if best is None:
        raise FormationError(
            f"{n} vehicles flying {traj.name} {clearance_m:g} m apart do not fit in the geofence: one path "
            f"takes {size[0]:.2f} x {size[1]:.2f} m (x, y) of the box's {box_max_enu_m[0] - box_min_enu_m[0]:g} x "
            f"{box_max_enu_m[1] - box_min_enu_m[1]:g} m (give a smaller spacing, fewer vehicles or a larger geofence)")
    rows, _, cols = best
    centre = []
    for i, count in enumerate((cols, rows)):
        half = (count - 1) * pitch[i] / 2.0
        # Centred on the original place, moved the least that keeps every copy in the box.
        centre.append(min(max(0.0, room[i][0] + half), room[i][1] - half))
    out: list[tuple[tuple[float, float, float], float]] = []
    for k in range(n):
        r, c = divmod(k, cols)
        x = centre[0] + (c - (cols - 1) / 2.0) * pitch[0]
        y = centre[1] - (r - (rows - 1) / 2.0) * pitch[1]
        out.append(((round(x, 6) + 0.0, round(y, 6) + 0.0, 0.0), 0.0))
    return out


def min_separation_m(traj: Trajectory, time_shifts_s: list[float], lap_s: float, dt_s: float = 0.02) -> float:
    """The closest any two vehicles come (3-D, m) over one lap when each flies ``traj`` shifted by its
    time shift (sampled every ``dt_s``)."""
    ts = np.arange(0.0, lap_s, dt_s)
    paths = [np.array([traj.sample(float(t) + sh).pos_enu_m for t in ts]) for sh in time_shifts_s]
    best = math.inf
    for i in range(len(paths)):
        for j in range(i + 1, len(paths)):
            best = min(best, float(np.min(np.linalg.norm(paths[i] - paths[j], axis=1))))
    return best
