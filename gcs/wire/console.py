"""The conventions both console programs (``gcs`` and ``plant-sim``) share: help and errors.

:func:`run` runs a click command as a console script does: every error a user can cause
(:class:`gcs.wire.errors.UserFacingError`) becomes one line on stderr and the exit code of
:data:`gcs.wire.errors.EXIT_CODES`; a click usage error becomes one sentence (exit 2); anything else is
an internal error (exit 1). ``--debug``, anywhere on the command line (:func:`debug_from`), or
``GCS_DEBUG=1`` adds the traceback. :func:`polish` gives every command the same help conventions:
plain text (no markup: ``[[vehicle]]`` prints as written), plain metavars, one way of writing
defaults; :func:`exit_codes_epilog` writes a command's ``Exit codes`` section.
"""

from __future__ import annotations

import enum
import os
import re
import sys
import traceback
from collections.abc import Iterable
from typing import Any

import typer

from gcs.wire.errors import (
    EXIT_CODES,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_USAGE,
    UserFacingError,
    did_you_mean,
)

#: ``--debug ...`` (anywhere on the line) or this variable set to 1: tracebacks with the errors.
DEBUG_ENV = "GCS_DEBUG"


def exit_codes_epilog(*codes: int, notes: dict[int, str] | None = None) -> str:
    """An ``Exit codes`` section for a command's help: each code with its meaning (``notes`` for a
    command's own wording). Click keeps a paragraph that starts with ``\\b`` as it is written."""
    import textwrap

    lines = ["\b", "Exit codes:"]
    for code in codes:
        text = (notes or {}).get(code, EXIT_CODES[code])
        lines += textwrap.wrap(text, width=76, initial_indent=f"  {code:<4} ", subsequent_indent=" " * 7)
    return "\n".join(lines)


def debug_from(args: list[str]) -> bool:
    """Take ``--debug`` out of ``args`` wherever it is; True if it was there or GCS_DEBUG=1."""
    found = "--debug" in args
    while "--debug" in args:
        args.remove("--debug")
    return found or os.environ.get(DEBUG_ENV, "") not in ("", "0")


# --- the same help conventions for every command -------------------------------------------------

_METAVARS = {"str": "TEXT", "float": "FLOAT", "int": "INTEGER", "path": "PATH", "file": "FILE", "directory": "DIR"}


def _plain_metavar(param: Any, ctx: Any) -> str | None:
    """``TEXT``, ``FLOAT``, ``PATH``, ``hodfc|pid|adrc``: the value's kind, without Python's type
    syntax (``<list[str]>``); repeatable options say so in their help."""
    try:
        shown = str(param.display_type(ctx))
    except Exception:  # a parameter type without a display form: leave it to typer
        return None
    inner = shown.strip("<>")
    inner = re.sub(r"^list\[(.*)\]$", r"\1", inner)
    inner = re.sub(r" range$", "", inner)
    if "|" in inner:
        return inner
    return _METAVARS.get(inner, inner.upper())


def _default_text(value: Any) -> str | None:
    if value is None or value is False or value == [] or value == ():
        return None
    if isinstance(value, enum.Enum):
        value = value.value
    if isinstance(value, list | tuple):
        return ", ".join(str(v.value if isinstance(v, enum.Enum) else v) for v in value)
    return str(value)


def _plain_argument(param: Any) -> None:
    """An argument shown as ``SUITE`` / ``RUN...`` (``[ROOT]`` when optional) in the usage line and in
    its help, without typer's ``{SUITE}`` and ``<list[Path]>``; its default written as options' are."""
    name = (param.metavar or param.name.upper()).removesuffix("...")
    shown = name + ("..." if param.nargs == -1 else "")
    usage = shown if param.required else f"[{shown}]"
    param.metavar = shown
    # typer draws these three itself (not click's metavar); the instance's own answers replace them.
    param.display_type_rich = lambda ctx: None
    param._rich_display_name = lambda: shown
    param._usage_display_name = lambda: usage
    default = _default_text(param.default)
    if default is not None and "(default:" not in (param.help or ""):
        param.help = f"{(param.help or '').rstrip()} (default: {default})".strip()
    param.show_default = False


def _click() -> Any:
    """The click typer runs on: its own copy (typer 0.29 vendors it), else the click package."""
    try:
        from typer import _click as click
    except ImportError:  # typer releases that depend on click instead
        import click  # type: ignore[no-redef]
    return click


def polish(command: Any, ctx: Any = None) -> None:
    """Give ``command`` and its subcommands the conventions of the module docstring: plain metavars,
    defaults written ``(default: X)`` at the end of the help (never typer's ``[default: X]``)."""
    click = _click()
    ctx = ctx or click.Context(command, info_name=command.name)
    for param in getattr(command, "params", []):
        if param.param_type_name == "argument":
            _plain_argument(param)
            continue
        if param.param_type_name != "option" or getattr(param, "is_flag", False):
            continue
        if param.name in ("help", "version"):
            continue
        if param.metavar is None:
            param.metavar = _plain_metavar(param, ctx)
        help_text = param.help or ""
        if "(default:" not in help_text and param.show_default is not False:
            shown = _default_text(param.default)
            if shown is not None:
                param.help = f"{help_text.rstrip()} (default: {shown})".strip()
        param.show_default = False
    for sub in getattr(command, "commands", {}).values():
        polish(sub, click.Context(sub, info_name=sub.name, parent=ctx))


def print_error(message: str) -> None:
    """``error: <message>`` on stderr, unwrapped (one line per line of the message; a user's mistake
    is one sentence), red on a terminal."""
    color = sys.stderr.isatty() and "NO_COLOR" not in os.environ
    head = "\x1b[1;31merror:\x1b[0m" if color else "error:"
    sys.stderr.write(f"{head} {message.strip()}\n")
    sys.stderr.flush()


def usage_message(exc: Any) -> str:
    """A click usage error (unknown option, bad value, missing argument) as one sentence: click's
    message without pydantic's ``Value error,`` prefix, with a "did you mean" for a mistyped choice,
    and the command's help to look at."""
    msg = " ".join(str(exc.format_message()).split())
    msg = re.sub(r"\b(Value error|Assertion failed), ", "", msg)
    msg = re.sub(r"^Invalid value for '([^']+)': ", r"\1: ", msg)
    msg = re.sub(r"\bInput should be\b", "must be", msg)
    msg = re.sub(r", unable to parse string as an? \w+", "", msg)
    bad = re.search(r"'([^']*)' is not one of ((?:'[^']*'(?:, )?)+)\.?", msg)
    if bad:
        choices = re.findall(r"'([^']*)'", bad.group(2))
        msg = msg[:bad.start()] + f"{bad.group(1)!r} is not one of {', '.join(choices)}" + \
            did_you_mean(bad.group(1), choices) + msg[bad.end():]
    ctx = getattr(exc, "ctx", None)
    where = f"; see {ctx.command_path} --help" if ctx is not None else ""
    return f"{msg.rstrip('.')}{where}"


def run(command: Any, args: Iterable[str], *, prog_name: str, debug: bool = False) -> int:
    """Run a click command as the console scripts do; returns the exit code (errors printed)."""
    click = _click()

    try:
        rc = command.main(args=list(args), prog_name=prog_name, standalone_mode=False)
    except UserFacingError as exc:
        if debug:
            traceback.print_exc()
        print_error(str(exc))
        return exc.exit_code
    except (typer.Abort, KeyboardInterrupt):
        print_error("stopped by Ctrl-C")
        return EXIT_INTERRUPTED
    except click.exceptions.NoArgsIsHelpError as exc:  # `gcs disturb` alone: its help, not an error
        typer.echo(exc.ctx.get_help())
        return EXIT_OK
    except click.exceptions.ClickException as exc:
        if debug:
            traceback.print_exc()
        print_error(usage_message(exc))
        return exc.exit_code if exc.exit_code else EXIT_USAGE
    except BrokenPipeError:  # `gcs runs | head`
        return EXIT_OK
    except Exception as exc:
        if debug:
            traceback.print_exc()
        print_error(f"internal error: {type(exc).__name__}: {' '.join(str(exc).split())} "
                    f"(a bug; run again with --debug for the traceback)")
        return EXIT_INTERNAL
    # Non-standalone click returns a command's exit code (e.g. 130 for Ctrl-C) instead of exiting.
    return rc if isinstance(rc, int) else EXIT_OK

