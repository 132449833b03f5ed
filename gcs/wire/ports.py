"""Free loopback ports, for the processes the station and its tools start and talk to.

One registry per process: a port handed out once is never handed out again, so that two callers
asking before either has bound cannot get the same one. Thread-safe.
"""

from __future__ import annotations

import random
import socket
import threading
from typing import Literal

PortKind = Literal["tcp", "udp"]

_lock = threading.Lock()
_handed_out: set[tuple[str, int]] = set()
_rng = random.Random()


def free_port(kind: PortKind, *, port_range: tuple[int, int] | None = None) -> int:
    """A 127.0.0.1 port of ``kind`` that was free when asked and that this process has not handed
    out before.

    Without ``port_range`` the kernel picks it (bind to port 0): an ephemeral port, which any
    socket that binds automatically (a ``udpout`` sender, a client's connection) may take before
    the caller binds it. ``port_range`` ``(lo, hi)``: a port drawn at random from ``lo <= port <
    hi`` instead; a range below the kernel's ephemeral one avoids that race. Raises ``OSError``
    if no port is found."""
    stype = socket.SOCK_STREAM if kind == "tcp" else socket.SOCK_DGRAM
    with _lock:
        for _ in range(50 if port_range is None else 1000):
            want = 0 if port_range is None else _rng.randrange(*port_range)
            if (kind, want) in _handed_out:
                continue
            with socket.socket(socket.AF_INET, stype) as s:
                try:
                    s.bind(("127.0.0.1", want))
                except OSError:
                    if port_range is None:
                        raise
                    continue
                port = int(s.getsockname()[1])
            if (kind, port) not in _handed_out:
                _handed_out.add((kind, port))
                return port
    where = "" if port_range is None else f" in {port_range[0]}..{port_range[1] - 1}"
    raise OSError(f"no free {kind} port on 127.0.0.1{where}")
