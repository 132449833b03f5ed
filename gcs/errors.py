"""The base of every error a user can cause (bad config, no heartbeat, no mocap, refused command).

The CLI turns these into one clear sentence and a non-zero exit, never a traceback.
Subclasses also subclass a builtin (ValueError, RuntimeError, ...) so callers can catch either.
"""

from __future__ import annotations


class UserFacingError(Exception):
    """An expected failure with a message fit to print as it is."""

    exit_code: int = 2


class FlightAborted(UserFacingError, RuntimeError):
    """The flight could not start or complete (no heartbeat, refused arm, lost link...)."""

    exit_code = 3
