"""The base of every error a user can cause (bad config, no heartbeat, no mocap, refused command).

The CLI turns these into one clear sentence and a non-zero exit, never a traceback (``--debug``
adds it). Subclasses also subclass a builtin (ValueError, RuntimeError, ...) so callers can catch
either. The exit codes are the same for every ``gcs`` command (:data:`EXIT_CODES`).
"""

from __future__ import annotations

from collections.abc import Sequence

#: Exit codes of every ``gcs`` command, as ``gcs --help`` and each command's ``--help`` list them.
EXIT_OK = 0
#: A bug: an unexpected error (one line; ``--debug`` shows the traceback).
EXIT_INTERNAL = 1
#: The command line, a config or scenario file, or a folder given is wrong; nothing was done.
EXIT_USAGE = 2
#: The flight (or an experiment's flights) could not start or did not complete; a request was refused.
EXIT_FAILED = 3
#: The environment cannot be used: a port in use, no display, no viewer, nothing answering.
EXIT_ENVIRONMENT = 4
#: Stopped by Ctrl-C.
EXIT_INTERRUPTED = 130

EXIT_CODES: dict[int, str] = {
    EXIT_OK: "done",
    EXIT_INTERNAL: "internal error (a bug; --debug shows the traceback)",
    EXIT_USAGE: "bad command line, config file or folder; nothing was done",
    EXIT_FAILED: "the flight failed or a request was refused",
    EXIT_ENVIRONMENT: "environment: a port in use, no display, no viewer, nothing answering",
    EXIT_INTERRUPTED: "stopped by Ctrl-C",
}


class UserFacingError(Exception):
    """An expected failure with a message fit to print as it is."""

    exit_code: int = EXIT_USAGE


class FlightAborted(UserFacingError, RuntimeError):
    """The flight could not start or complete (no heartbeat, refused arm, lost link...)."""

    exit_code = EXIT_FAILED


class EnvironmentProblem(UserFacingError, OSError):
    """Something the command needs is not there or is taken: a port another program holds, no
    display for a viewer window, no ``rerun`` executable, a viewer or receiver that does not answer.
    The message names what to change (usually an option)."""

    exit_code = EXIT_ENVIRONMENT


def did_you_mean(word: str, choices: Sequence[str]) -> str:
    """`` (did you mean 'circle'?)`` for a mistyped ``word``, or ``""`` when nothing is close."""
    import difflib

    close = difflib.get_close_matches(word.lower(), [c.lower() for c in choices], n=1, cutoff=0.6)
    if not close:
        return ""
    original = next(c for c in choices if c.lower() == close[0])
    return f" (did you mean {original!r}?)"
