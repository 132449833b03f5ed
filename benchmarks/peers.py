"""Helper processes of the benchmarks (``python -m benchmarks.peers MODE ...``).

* ``echo`` — the bare transport floor: a minimal Zenoh -> UDP echo in Python. It subscribes to
  one key per vehicle (``--key K --reply-port P`` pairs, repeatable; callbacks on Zenoh's receive
  thread, as ``gcs fly`` does), decodes each PoseStamped with ``gcs.wire.cdr`` and answers with one
  MAVLink 2 SET_POSITION_TARGET_LOCAL_NED datagram to that key's port whose ``time_boot_ms`` is
  the pose's stamp in ms, so the sender can match answers to poses exactly. This is what a ground
  station must do at the least per pose; everything ``gcs fly`` does beyond it is the station's
  own overhead.
* ``busy`` — one process spinning on a core for ``--seconds`` (the "other core loaded" case).

Each prints one line ``<mode> ready`` on stdout when it is up and stops on SIGTERM/SIGINT or
after ``--seconds`` of wall time (every loop here is bounded).
"""

from __future__ import annotations

import argparse
import signal
import socket
import struct
import sys
import threading
from typing import Any

#: MAVLink message id of SET_POSITION_TARGET_LOCAL_NED.
SET_POSITION_TARGET_LOCAL_NED = 84
#: MAVLink message id of COMMAND_LONG (the only message a stand-in vehicle parses with pymavlink).
COMMAND_LONG = 76
_MAV2_MAGIC = 0xFD


def mavlink2_msgid(datagram: bytes) -> int | None:
    """The message id of a MAVLink 2 frame at the start of ``datagram`` (None if it is not one)."""
    if len(datagram) < 12 or datagram[0] != _MAV2_MAGIC:
        return None
    return datagram[7] | datagram[8] << 8 | datagram[9] << 16


def setpoint_time_boot_ms(datagram: bytes) -> int | None:
    """``time_boot_ms`` of a MAVLink 2 SET_POSITION_TARGET_LOCAL_NED frame (its payload's first field)."""
    if mavlink2_msgid(datagram) != SET_POSITION_TARGET_LOCAL_NED or datagram[1] < 4:
        return None
    return int(struct.unpack_from("<I", datagram, 10)[0])


def setpoint_encoder() -> Any:
    """A callable ``(time_boot_ms) -> bytes``: one zero-velocity SET_POSITION_TARGET_LOCAL_NED frame,
    packed by pymavlink as the ground station packs its setpoints (MAVLink 2, type_mask 1479)."""
    from gcs.io.mavlink_link import VELOCITY_YAW_RATE_TYPE_MASK, mavutil

    mav = mavutil.mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
    frame = mavutil.mavlink.MAV_FRAME_LOCAL_NED

    def encode(time_boot_ms: int) -> bytes:
        msg = mav.set_position_target_local_ned_encode(
            time_boot_ms & 0xFFFFFFFF, 1, 1, frame, VELOCITY_YAW_RATE_TYPE_MASK,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        return bytes(msg.pack(mav))

    return encode


def _stop_event(seconds: float) -> threading.Event:
    stop = threading.Event()

    def handler(_signum: int, _frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    timer = threading.Timer(seconds, stop.set)
    timer.daemon = True
    timer.start()
    return stop


def echo(connect: str, keys: list[str], reply_ports: list[int], seconds: float) -> int:
    """Answer every PoseStamped on ``keys[i]`` with one setpoint datagram to ``reply_ports[i]``."""
    import zenoh

    from gcs.wire import cdr
    from gcs.wire.zenoh_conf import as_options, open_session

    if len(keys) != len(reply_ports) or not keys:
        raise SystemExit("echo: give one --reply-port per --key")
    encode = setpoint_encoder()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    counts = {"answered": 0, "bad": 0}

    def answer_to(port: int) -> Any:
        target = ("127.0.0.1", port)

        def on_sample(sample: Any) -> None:
            try:
                pose = cdr.decode_pose_stamped(sample.payload.to_bytes())
            except ValueError:
                counts["bad"] += 1
                return
            sock.sendto(encode(pose.stamp_sec * 1000 + pose.stamp_nanosec // 1_000_000), target)
            counts["answered"] += 1

        return on_sample

    stop = _stop_event(seconds)
    session = open_session(as_options(connect=[connect]))
    try:
        subs = [session.declare_subscriber(key, zenoh.handlers.Callback(answer_to(port), indirect=False))
                for key, port in zip(keys, reply_ports, strict=True)]
        print("echo ready", flush=True)
        stop.wait()
        for sub in subs:
            sub.undeclare()
    finally:
        session.close()
        sock.close()
    print(f"echo answered {counts['answered']}, bad {counts['bad']}", flush=True)
    return 0


def busy(seconds: float) -> int:
    stop = _stop_event(seconds)
    print("busy ready", flush=True)
    x = 0
    while not stop.is_set():
        for _ in range(10_000):
            x += 1
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.peers", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="mode", required=True)
    e = sub.add_parser("echo", help="Zenoh PoseStamped in -> one SET_POSITION_TARGET_LOCAL_NED over UDP out")
    e.add_argument("--connect", required=True, help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447")
    e.add_argument("--key", required=True, action="append", help="key to answer (repeatable: one per vehicle)")
    e.add_argument("--reply-port", type=int, required=True, action="append",
                   help="UDP port on 127.0.0.1 to answer the matching --key's poses to (repeatable)")
    e.add_argument("--seconds", type=float, default=600.0, help="stop after this much wall time")
    b = sub.add_parser("busy", help="spin one core")
    b.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args(argv)
    if args.mode == "echo":
        return echo(args.connect, list(args.key), list(args.reply_port), args.seconds)
    return busy(args.seconds)


if __name__ == "__main__":
    sys.exit(main())
