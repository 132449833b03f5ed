"""Default parameters per channel, in one place. Keys are the laws' parameter names.

PAPER_HODFC and PAPER_PID are the paper's Tables 1 and 2, verbatim. The mappings are
read-only; copy one (``dict(PAPER_PID["z"])``) to change it, or pass overrides to
``make_law``.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

from controllers.params import CHANNELS

__all__ = ["CHANNELS", "DEFAULT_ADRC", "PAPER_HODFC", "PAPER_PID", "PAPER_X_POLES", "PAPER_X_POLE_SCALE"]


def _frozen(table: dict[str, dict[str, Any]]) -> Mapping[str, Mapping[str, Any]]:
    return MappingProxyType({ch: MappingProxyType(table[ch]) for ch in CHANNELS})


# Table 1, "The values of parameters of the HODFC": K̄ = [k2, k1, k3], a, λ per channel.
#            Yaw              Height          x Position          y Position
#   K̄   [0.07, 0.12, 0]  [0.1, 0.2, 0]  [0.01, 0.07, 0.05]  [0.01, 0.07, 0.05]
#   a          5                7               5                   5
#   λ         30               15              25                  25
PAPER_HODFC: Mapping[str, Mapping[str, Any]] = _frozen(
    {
        "yaw": {"k": (0.07, 0.12, 0.0), "a": 5.0, "lam": 30.0},
        "z": {"k": (0.1, 0.2, 0.0), "a": 7.0, "lam": 15.0},
        "x": {"k": (0.01, 0.07, 0.05), "a": 5.0, "lam": 25.0},
        "y": {"k": (0.01, 0.07, 0.05), "a": 5.0, "lam": 25.0},
    }
)

# Section 4: "the pole of gain of the x position is selected as λ1 = -1.2358, λ2 = -0.1615
# ... the value of K can then be obtained by scaling the gain multiple". A scale of 0.05
# turns these poles into Table 1's x gains [0.01, 0.07] (0.00998, 0.0699).
PAPER_X_POLES: tuple[float, float] = (-1.2358, -0.1615)
PAPER_X_POLE_SCALE = 0.05

# Table 2, "The values of parameters of the proportional-integral-derivative (PID)".
#          Yaw   Height   x Position   y Position
#   Kp     1     2        0.8          0.8
#   Ki     0.2   0.2      0.04         0.04
#   Kd     0.05  0.01     0.18         0.18
PAPER_PID: Mapping[str, Mapping[str, Any]] = _frozen(
    {
        "yaw": {"kp": 1.0, "ki": 0.2, "kd": 0.05},
        "z": {"kp": 2.0, "ki": 0.2, "kd": 0.01},
        "x": {"kp": 0.8, "ki": 0.04, "kd": 0.18},
        "y": {"kp": 0.8, "ki": 0.04, "kd": 0.18},
    }
)

# Not from the paper (it did not compare ADRC). Chosen on the toy plants of
# tests/test_controllers_closed_loop.py (integrator + 0.1..0.5 s velocity lag, gain 0.6..1.5,
# 0.5 mm noise): ω_c = 1.5 rad/s is about the faster closed-loop pole Table 1's height gains
# give on an integrator plant (s = -0.65, -1.93); ω_o = 4 ω_c keeps the observer faster than
# the loop yet slow enough for the mocap noise, and stays well damped up to a 0.5 s
# autopilot lag (ω_o = 8 on yaw already rang there). The same on every channel: each is
# "speed command -> position" to the law.
DEFAULT_ADRC: Mapping[str, Mapping[str, Any]] = _frozen(
    {ch: {"omega_o": 6.0, "omega_c": 1.5, "b0": 1.0} for ch in CHANNELS}
)
