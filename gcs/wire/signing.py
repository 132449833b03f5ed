"""MAVLink 2 signing: the guard both ends install on their pymavlink connection."""

from __future__ import annotations

from typing import Any


def guard_signing_timestamps(mav_obj: Any) -> None:
    """Make a forged signature unable to lock a sender out.

    pymavlink's ``check_signature`` stores a stream's timestamp *before* it checks the signature,
    so one message with a wrong signature and a far-future timestamp, claiming to be the other end
    (any of the 256 link ids), would make every later genuine message of that end fail as a replay.
    ``mav_obj`` (a connection's ``.mav``, signing set up) gets a ``check_signature`` that leaves the
    stored timestamp as it was when a check fails. Call it once per connection, after
    ``setup_signing``."""
    check = mav_obj.check_signature

    def guarded(msgbuf: Any, src_system: int, src_component: int) -> bool:
        stamps = mav_obj.signing.stream_timestamps
        key = (msgbuf[-13], src_system, src_component)
        before = stamps.get(key)
        ok = bool(check(msgbuf, src_system, src_component))
        if not ok:
            if before is None:
                stamps.pop(key, None)
            else:
                stamps[key] = before
        return ok

    mav_obj.check_signature = guarded
