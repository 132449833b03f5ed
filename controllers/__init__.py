"""Control laws for the four channels of a velocity-commanded quadrotor: pure numerics.

No I/O, no clock reads, no globals: time enters as ``dt_s`` of each update.

* ``HOD`` — the paper's high-order differentiator (eqs. 6-15), exact first-order-hold step.
* ``HODFC`` — high-order differential feedback control (eqs. 16-25).
* ``PID`` — Table 2's comparison law with filtered derivative and back-calculation.
* ``ADRC`` — first-order linear ADRC (Gao 2003), a third law.
* ``make_law(name, channel, overrides)`` — a law with the channel defaults of
  ``controllers.defaults``; all laws share the ``ChannelLaw`` interface.
* ``metrics`` — MAE, IAE, ITAE (eqs. 26-28) and the planar error.
"""

from __future__ import annotations

from controllers import metrics
from controllers.adrc import ADRC
from controllers.angles import wrap_pi
from controllers.errors import ControllerInputError, ControllerParamError, InvalidTimeStep, NonFiniteInput
from controllers.factory import LAW_NAMES, make_law
from controllers.hod import HOD, hod_gains
from controllers.hodfc import HODFC, gains_from_poles
from controllers.law import ChannelLaw
from controllers.params import CHANNELS
from controllers.pid import PID

__all__ = [
    "ADRC",
    "CHANNELS",
    "HOD",
    "HODFC",
    "LAW_NAMES",
    "PID",
    "ChannelLaw",
    "ControllerInputError",
    "ControllerParamError",
    "InvalidTimeStep",
    "NonFiniteInput",
    "gains_from_poles",
    "hod_gains",
    "make_law",
    "metrics",
    "wrap_pi",
]
