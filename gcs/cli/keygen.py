"""``gcs keygen``: a new MAVLink 2 signing key file.

The file holds 64 hexadecimal digits (the 32-byte secret) and a newline, the form that
:func:`gcs.io.mavlink_link.load_signing_key` and :func:`plant_sim.config.load_signing_key` read
as the key itself (anything else in such a file is taken as a passphrase and hashed). Give the
same file to the ground station (``mavlink.signing_key``) and to the vehicle (the SITL plant's
``signing_key``; for PX4 or ArduPilot, set the same 32 bytes with MAVProxy's ``signing setup`` or
QGroundControl). The secret comes from :func:`secrets.token_bytes` (the OS's CSPRNG).

The file is created with mode 0600 and never overwritten unless ``--force`` is given, so a
lab's key cannot be replaced by accident; without ``--out`` the key is printed on stdout.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Annotated

import typer

from gcs.wire.console import exit_codes_epilog
from gcs.wire.errors import UserFacingError

KEY_BYTES = 32


class KeygenError(UserFacingError, OSError):
    """The key file cannot be written (exists, or the folder is not writable)."""


def new_key_hex() -> str:
    """A fresh 32-byte secret as 64 lowercase hex digits."""
    return secrets.token_bytes(KEY_BYTES).hex()


def write_key_file(path: Path, key_hex: str, *, force: bool = False) -> None:
    """Write ``key_hex`` and a newline to ``path`` with mode 0600 (owner read/write only).

    Raises :class:`KeygenError` if the file exists (unless ``force``) or cannot be written.
    """
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise KeygenError(f"{str(path)!r} exists; keep it, or pass --force to replace it "
                          "(every vehicle and ground station using it then needs the new key)") from None
    except OSError as exc:
        raise KeygenError(f"cannot create the key file {str(path)!r}: {exc.strerror or exc}") from None
    try:
        # O_CREAT's mode is masked by the umask and ignored for an existing file: set it explicitly.
        os.fchmod(fd, 0o600)
        os.write(fd, (key_hex + "\n").encode("ascii"))
    except OSError as exc:
        raise KeygenError(f"cannot write the key file {str(path)!r}: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


#: The ``Exit codes`` section of the command's help.
EXIT_CODES = exit_codes_epilog(0, 2, notes={2: "FILE exists (without --force) or cannot be written"})


def keygen(
    out: Annotated[Path | None, typer.Option("--out", metavar="FILE", help="Write the key to FILE (mode 0600). (default: print it)")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace FILE if it exists.")] = False,
) -> None:
    """Make a MAVLink 2 signing key: 64 hex digits for `mavlink.signing_key` (gcs) and `signing_key` (plant)."""
    key = new_key_hex()
    if out is None:
        typer.echo(key)
        return
    write_key_file(out, key, force=force)
    typer.echo(f"wrote a MAVLink 2 signing key to {out} (mode 0600); use it as mavlink.signing_key in the "
               "flight config and as signing_key in the plant config", err=True)
