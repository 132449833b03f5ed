"""The bare transports, measured the way the ground station uses them: a PoseStamped published on
Zenoh, a separate Python process (``benchmarks.peers echo``) decoding it and answering one
SET_POSITION_TARGET_LOCAL_NED datagram over UDP, received here.

* :func:`ping_pong` — back to back, the next pose as soon as the answer is in: the round-trip
  time a lockstep step cannot beat (benchmark 4's ceiling);
* :func:`paced` — at a fixed rate (120 Hz), as a camera system publishes: the one-way floor of
  pose-published -> setpoint-on-the-wire latency (benchmark 2's floor).

Answers carry the pose's stamp (ms) in ``time_boot_ms``, so every answer is matched to its pose.
"""

from __future__ import annotations

import math
import select
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from benchmarks.common import BenchContext, BenchError, Helper
from benchmarks.peers import setpoint_time_boot_ms
from gcs.wire.ports import free_port

KEY = "bench/transport/pose"


@dataclass
class Transport:
    """An open publisher and the UDP socket the echo answers to."""

    session: Any
    publisher: Any
    sock: socket.socket

    def put_pose(self, stamp_ms: int) -> None:
        from gcs.wire.cdr import encode_pose_stamped

        self.publisher.put(encode_pose_stamped(stamp_ms / 1000.0, (1.0, 2.0, 1.0), (0.0, 0.0, 0.0, 1.0)))

    def wait_answer(self, timeout_s: float) -> int | None:
        """The ``time_boot_ms`` of the next answer, or None after ``timeout_s`` (wall)."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            ready, _, _ = select.select([self.sock], [], [], remaining)
            if ready:
                ms = setpoint_time_boot_ms(self.sock.recv(2048))
                if ms is not None:
                    return ms


@contextmanager
def echo_transport(ctx: BenchContext) -> Iterator[Transport]:
    """This process listens on Zenoh and UDP; the echo peer connects and answers; torn down after."""
    import zenoh

    from gcs.wire.zenoh_conf import as_options, open_session

    zport, uport = free_port("tcp"), free_port("udp")
    endpoint = f"tcp/127.0.0.1:{zport}"
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", uport))
    session = open_session(as_options(listen=[endpoint]))
    try:
        # As the plant publishes: reliable, blocking, unbatched.
        pub = session.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        cmd = [ctx.python, "-m", "benchmarks.peers", "echo", "--connect", endpoint, "--key", KEY,
               "--reply-port", str(uport), "--seconds", "900"]
        with Helper(cmd, "echo ready", ctx, name="echo"):
            tr = Transport(session, pub, sock)
            # The subscriber's declaration reaches us a little after "ready": publish until answered.
            deadline = time.monotonic() + 20.0
            while True:
                tr.put_pose(0)
                if tr.wait_answer(0.1) is not None:
                    break
                if time.monotonic() > deadline:
                    raise BenchError("the echo peer never answered")
            while tr.wait_answer(0.1) is not None:  # drain the warm-up answers
                pass
            yield tr
            pub.undeclare()
    finally:
        session.close()
        sock.close()


def ping_pong(tr: Transport, n: int, timeout_s: float = 2.0) -> list[float]:
    """``n`` round trips, s each (pose put -> its answer received)."""
    rtts = []
    for i in range(1, n + 1):
        ms = i * 8  # distinct stamps, whole ms
        t0 = time.perf_counter()
        tr.put_pose(ms)
        while True:
            got = tr.wait_answer(timeout_s)
            if got is None:
                raise BenchError(f"no answer to ping {i} within {timeout_s:g} s")
            if got == ms:
                break
        rtts.append(time.perf_counter() - t0)
    return rtts


def paced(tr: Transport, n: int, rate_hz: float = 120.0) -> tuple[list[float], int]:
    """``n`` poses at ``rate_hz`` (``next += period``); one-way latencies (s) and the count lost."""
    period = 1.0 / rate_hz
    sent: dict[int, float] = {}
    lat: list[float] = []
    nxt = time.monotonic()
    for i in range(1, n + 1):
        ms = i * 1000 // round(rate_hz) + 1_000_000  # distinct whole ms
        while (now := time.monotonic()) < nxt:
            got = tr.wait_answer(nxt - now)
            if got is not None and got in sent:
                lat.append(time.monotonic() - sent.pop(got))
        sent[ms] = time.monotonic()
        tr.put_pose(ms)
        nxt += period
    end = time.monotonic() + 0.5
    while sent and time.monotonic() < end:
        got = tr.wait_answer(end - time.monotonic())
        if got is not None and got in sent:
            lat.append(time.monotonic() - sent.pop(got))
    return lat, len(sent)


def ceiling_speedup(rtt_s: float, rate_hz: float = 120.0) -> float:
    """Sim seconds per wall second if a lockstep step cost only this round trip."""
    return (1.0 / rate_hz) / rtt_s if rtt_s > 0 else math.inf
