"""Small test utilities shared by the suite: free loopback ports and condition waits."""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable
from pathlib import Path

from gcs.wire.ports import free_port

#: Ports handed to tests come from below the kernel's ephemeral range (32768-60999 here; see
#: /proc/sys/net/ipv4/ip_local_port_range). A port taken with bind(0) is an ephemeral one: until
#: the test's process binds it, any socket that autobinds (a plant's udpout, a Zenoh client's
#: connection) may get the same number, and then a plant's heartbeats to "the station" arrive at
#: its own socket (pymavlink binds with SO_REUSEADDR): a flaky "no MAVLink at all".
_PORT_RANGE = (20000, 32000)


def free_tcp_port() -> int:
    """A free TCP port on 127.0.0.1, outside the ephemeral range, not handed out before."""
    return free_port("tcp", port_range=_PORT_RANGE)


def free_udp_port() -> int:
    """A free UDP port on 127.0.0.1, outside the ephemeral range, not handed out before."""
    return free_port("udp", port_range=_PORT_RANGE)


def reap(proc: subprocess.Popen[str]) -> None:
    """Kill ``proc`` if it still runs, and read and close its pipes also when it ended on its own
    (a test failing before it called communicate()): the GC would otherwise close them later."""
    if proc.poll() is None:
        proc.kill()
    if any(p is not None and not p.closed for p in (proc.stdout, proc.stderr)):
        proc.communicate(timeout=30)


def wait_for(cond: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.01) -> None:
    """Poll ``cond`` until true; fail the test (never skip) after ``timeout_s`` of wall time."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def tree_state(*roots: Path) -> dict[str, str]:
    """Every file and folder under ``roots``: relative path -> SHA-256 of the file's bytes (``"dir"``
    for a folder), so that two states compare equal only if nothing was written, added or removed."""
    import hashlib

    state: dict[str, str] = {}
    for root in roots:
        if not root.exists():
            state[str(root)] = "missing"
            continue
        if root.is_file():
            state[str(root)] = hashlib.sha256(root.read_bytes()).hexdigest()
            continue
        for path in sorted(root.rglob("*")):
            key = str(path)
            state[key] = "dir" if path.is_dir() else hashlib.sha256(path.read_bytes()).hexdigest()
    return state
