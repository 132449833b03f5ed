"""Steady wind plus Dryden turbulence (MIL-F-8785C, low-altitude form), seeded and pure.

The wind velocity (world ENU, m/s) enters the dynamics through drag on the air-relative
velocity, so a hovering vehicle in wind is pushed downwind until its velocity loop leans into it.

Turbulence model (MIL-F-8785C, 3.7.3, altitude h < 1000 ft, in feet as the standard writes it):

* intensities ``sigma_w = 0.1 W20`` and ``sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4``;
* scales ``L_w = h`` and ``L_u = L_v = h / (0.177 + 0.000823 h)^1.2``;
* spectra: longitudinal first order ``H_u(s) = sigma_u sqrt(2 L_u / (pi V)) / (1 + (L_u / V) s)``,
  lateral and vertical ``H(s) = sigma sqrt(L / (pi V)) (1 + sqrt(3) (L / V) s) / (1 + (L / V) s)^2``.

``W20`` (the wind 20 ft above ground) sets the level, with the standard's values: light 15 kt,
moderate 30 kt, severe 45 kt. Indoor flight is below the standard's 10 ft floor, so the
reference height is fixed at ``h = 10 ft``; the filters are then time-invariant except for the
convection speed ``V`` (Taylor's frozen-turbulence hypothesis), which is the vehicle's speed
relative to the mean wind, floored at :data:`MIN_CONVECTION_SPEED_MPS` so that a vehicle
hovering in still air still sees a finite correlation time. The resulting numbers:

=========  =========  ===========  ===========  ==================
level      W20 (m/s)  sigma_u,v    sigma_w      L_u = L_v, L_w
=========  =========  ===========  ===========  ==================
light       7.72      1.51 m/s     0.77 m/s     23.0 m, 3.05 m
moderate   15.43      3.03 m/s     1.54 m/s     23.0 m, 3.05 m
severe     23.15      4.54 m/s     2.31 m/s     23.0 m, 3.05 m
=========  =========  ===========  ===========  ==================

Discretisation (step ``dt``, ``T = L / V``, ``a = exp(-dt / T)``, unit-variance white noise ``n_k``):
the first-order part is the exact Ornstein-Uhlenbeck update ``p <- a p + sqrt(1 - a^2) n_k``
(unit variance, correlation time ``T``); the lateral/vertical lead-lag is ``r <- a r + (1 - a) p``,
``y = (sqrt(3) p + (1 - sqrt(3)) r) / sqrt(2)``, which has unit variance and the Dryden shape.
The components are ``u`` along the mean wind direction, ``v`` to its left, ``w`` up, each
scaled by its sigma. Filter states start from their stationary distribution, so statistics
hold from the first sample. Noise comes from a ``numpy.random.Generator`` seeded per vehicle
and is drawn in blocks (one draw per 256 steps) to keep the per-step cost small.
:class:`~plant_sim.vehicle.SimVehicle` advances the turbulence at 240 Hz (its shortest time
scale, ``L_w / V``, is 0.3 s even at 10 m/s) and holds it over the physics substeps.
"""

from __future__ import annotations

import math

import numpy as np

TURBULENCE_LEVELS: tuple[str, ...] = ("none", "light", "moderate", "severe")
KNOT_MPS = 0.514444
FT_M = 0.3048
REFERENCE_HEIGHT_FT = 10.0
MIN_CONVECTION_SPEED_MPS = 1.0
_W20_KT = {"none": 0.0, "light": 15.0, "moderate": 30.0, "severe": 45.0}
_SQRT3 = math.sqrt(3.0)
_INV_SQRT2 = math.sqrt(0.5)
_BLOCK = 256


def dryden_parameters(level: str) -> tuple[float, float, float, float]:
    """``(sigma_uv_mps, sigma_w_mps, L_uv_m, L_w_m)`` of the MIL-F-8785C low-altitude model at 10 ft.

    ``level`` is one of :data:`TURBULENCE_LEVELS`; anything else is a ``ValueError``.
    """
    if level not in _W20_KT:
        raise ValueError(f"turbulence={level!r} must be one of {', '.join(TURBULENCE_LEVELS)}")
    h = REFERENCE_HEIGHT_FT
    sigma_w = 0.1 * _W20_KT[level] * KNOT_MPS
    base = 0.177 + 0.000823 * h
    sigma_uv = sigma_w / base**0.4
    l_uv = h / base**1.2 * FT_M
    l_w = h * FT_M
    return sigma_uv, sigma_w, l_uv, l_w


class Wind:
    """Steady wind toward ``direction_deg`` (counter-clockwise from +x east) plus Dryden turbulence.

    :meth:`sample` advances the turbulence by ``dt_s`` and returns the wind velocity (ENU, m/s).
    Deterministic for a given generator state and call sequence.
    """

    def __init__(
        self, speed_mps: float, direction_deg: float, turbulence: str, rng: np.random.Generator
    ) -> None:
        for name, v in (("speed_mps", speed_mps), ("direction_deg", direction_deg)):
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"{name}={v!r} must be a finite number")
        if speed_mps < 0.0:
            raise ValueError(f"speed_mps={speed_mps!r} must be >= 0")
        self.speed_mps = float(speed_mps)
        self.direction_deg = float(direction_deg)
        self.turbulence = turbulence
        self.sigma_uv_mps, self.sigma_w_mps, self.length_uv_m, self.length_w_m = dryden_parameters(turbulence)
        d = math.radians(direction_deg)
        self._cx, self._cy = math.cos(d), math.sin(d)
        self.mean_enu_mps = (self.speed_mps * self._cx, self.speed_mps * self._cy, 0.0)
        self._rng = rng
        self._noise: list[float] = []
        self._k = 0
        self._active = turbulence != "none"
        if self._active:
            z = rng.standard_normal(5)
            self._pu = float(z[0])
            self._pv = float(z[1])
            self._rv = 0.5 * self._pv + 0.5 * float(z[2])
            self._pw = float(z[3])
            self._rw = 0.5 * self._pw + 0.5 * float(z[4])
        else:
            self._pu = self._pv = self._rv = self._pw = self._rw = 0.0
        self.gust_uvw_mps = self._gust()

    def _gust(self) -> tuple[float, float, float]:
        if not self._active:
            return (0.0, 0.0, 0.0)
        gv = (_SQRT3 * self._pv + (1.0 - _SQRT3) * self._rv) * _INV_SQRT2
        gw = (_SQRT3 * self._pw + (1.0 - _SQRT3) * self._rw) * _INV_SQRT2
        return (self.sigma_uv_mps * self._pu, self.sigma_uv_mps * gv, self.sigma_w_mps * gw)

    def sample(self, dt_s: float, airspeed_mps: float) -> tuple[float, float, float]:
        """Advance ``dt_s`` s and return the wind (ENU, m/s).

        ``airspeed_mps`` is the vehicle's speed relative to the mean wind (the convection speed).
        """
        if self._active and dt_s > 0.0:
            v = max(airspeed_mps, MIN_CONVECTION_SPEED_MPS)
            a_uv = math.exp(-dt_s * v / self.length_uv_m)
            a_w = math.exp(-dt_s * v / self.length_w_m)
            k = self._k
            if k + 3 > len(self._noise):
                self._noise = self._rng.standard_normal(3 * _BLOCK).tolist()
                k = 0
            n = self._noise
            self._k = k + 3
            b_uv = math.sqrt(1.0 - a_uv * a_uv)
            b_w = math.sqrt(1.0 - a_w * a_w)
            self._rv = a_uv * self._rv + (1.0 - a_uv) * self._pv
            self._rw = a_w * self._rw + (1.0 - a_w) * self._pw
            self._pu = a_uv * self._pu + b_uv * n[k]
            self._pv = a_uv * self._pv + b_uv * n[k + 1]
            self._pw = a_w * self._pw + b_w * n[k + 2]
            self.gust_uvw_mps = self._gust()
        return self.current_enu_mps()

    def current_enu_mps(self) -> tuple[float, float, float]:
        """The wind now (mean plus the current gust), ENU m/s, without advancing the turbulence."""
        gu, gv, gw = self.gust_uvw_mps
        cx, cy = self._cx, self._cy
        return (
            self.mean_enu_mps[0] + cx * gu - cy * gv,
            self.mean_enu_mps[1] + cy * gu + cx * gv,
            gw,
        )
