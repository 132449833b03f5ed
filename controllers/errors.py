"""The errors the control laws raise; each subclasses ValueError so callers can catch either.

* ``ControllerParamError`` — a bad parameter (unknown key, out-of-range gain, non-Hurwitz
  gains). Raised at construction; the message names the parameter, the value and the
  allowed range, fit to print as it is.
* ``ControllerInputError`` — a bad runtime input to ``update``/``applied``; the law's state
  is left exactly as it was, so the caller can count the rejection and carry on.
  ``NonFiniteInput`` (NaN or inf) and ``InvalidTimeStep`` (dt <= 0) are its two kinds.
"""

from __future__ import annotations


class ControllerParamError(ValueError):
    """A control-law parameter is unknown or out of its allowed range."""


class ControllerInputError(ValueError):
    """A runtime input was refused; the law's state is unchanged."""


class NonFiniteInput(ControllerInputError):
    """A reference, measurement, applied command or time step was NaN or infinite."""


class InvalidTimeStep(ControllerInputError):
    """The time step passed to an update was not strictly positive."""
