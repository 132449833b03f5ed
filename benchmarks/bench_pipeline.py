"""Benchmark 2: pipeline latency, a pose published on Zenoh -> the SET_POSITION_TARGET datagram on the
wire, at 120 Hz real time, 1 vehicle, measured from outside the ground station process.

The station: ``gcs fly`` (mocap loop mode, hover) as its own process, flying ``plant_sim`` in
real time. This process sits between them and is the only clock that matters:

* the plant publishes its mocap poses on a private key; this process re-publishes each one on
  the key ``gcs fly`` subscribes to, noting the time of the put (the pose "published");
* the plant's MAVLink goes through a UDP proxy here; every SET_POSITION_TARGET_LOCAL_NED the
  station sends is timestamped on arrival (the setpoint "on the wire") and forwarded.

Each setpoint is matched to the newest pose put before it (``gcs fly`` ticks once per new pose
and sends one setpoint per tick); a setpoint with no new pose since the previous one (a fallback
tick) is left out. The floor is measured the same way with the bare transports
(:func:`benchmarks.transport.paced`: the echo peer answers every pose with one setpoint), and
the station's own overhead is the difference (and the ratio) of the two.
"""

from __future__ import annotations

import bisect
import json
import select
import socket
import subprocess
import time
from typing import Any

from benchmarks import transport
from benchmarks.common import BenchContext, BenchError, BenchResult, Helper, Target, free_port, percentile
from benchmarks.peers import SET_POSITION_TARGET_LOCAL_NED, mavlink2_msgid

NAME = "pipeline"
TITLE = "pose on Zenoh -> setpoint on the wire, 120 Hz real time, 1 vehicle"
RATE_HZ = 120.0
VEHICLE = "drone1"
STATION_KEY = f"vrpn_mocap/{VEHICLE}/pose"
RAW_KEY = f"bench/raw/{VEHICLE}/pose"


def match_latencies(pose_times: list[float], setpoint_times: list[float], skip_s: float) -> tuple[list[float], int]:
    """Latency of each setpoint after the newest pose before it (s); also the count left out (no new pose)."""
    out: list[float] = []
    skipped = 0
    last_j = -1
    start = (setpoint_times[0] + skip_s) if setpoint_times else 0.0
    for t in setpoint_times:
        j = bisect.bisect_right(pose_times, t) - 1
        if j < 0 or j == last_j:
            skipped += 1
            continue
        last_j = j
        if t >= start:
            out.append(t - pose_times[j])
    return out, skipped


def station_run(ctx: BenchContext, track_s: float, tag: str) -> dict[str, Any]:
    """One real-time ``gcs fly`` hover against ``plant_sim``, observed from here."""
    import zenoh

    from gcs.zenoh_conf import as_options, open_session
    from plant_sim.config import make_config, to_toml

    zport = free_port(socket.SOCK_STREAM)
    gcs_port, plant_side = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    endpoint = f"tcp/127.0.0.1:{zport}"
    pose_times: list[float] = []
    sp_times: list[float] = []
    s_plant = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s_plant.bind(("127.0.0.1", plant_side))
    s_gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s_gcs.bind(("127.0.0.1", 0))
    session = open_session(as_options(listen=[endpoint]))
    gcs_proc: subprocess.Popen[str] | None = None
    record = ctx.work_dir / f"station-{tag}"
    try:
        pub = session.declare_publisher(STATION_KEY, congestion_control=zenoh.CongestionControl.BLOCK, express=True)

        def relay(sample: Any) -> None:
            payload = sample.payload.to_bytes()
            pose_times.append(time.monotonic())
            pub.put(payload)

        sub = session.declare_subscriber(RAW_KEY, zenoh.handlers.Callback(relay, indirect=False))
        plant_cfg = make_config({"vehicle": VEHICLE, "autopilot": "px4", "lockstep": False, "rate_hz": RATE_HZ,
                                 "mavlink": f"udpout:127.0.0.1:{plant_side}", "zenoh_listen": [],
                                 "zenoh_connect": [endpoint], "sources": [{"key": RAW_KEY}], "seed": 0})
        cfg_path = ctx.work_dir / f"plant-{tag}.toml"
        cfg_path.write_text(to_toml(plant_cfg), encoding="utf-8")
        with Helper([ctx.python, "-m", "plant_sim", "--config", str(cfg_path)], "plant ready", ctx,
                    name=f"plant-{tag}"):
            cmd = [ctx.python, "-m", "gcs", "fly", "--controller", "hodfc", "--traj", "hover",
                   "--duration", f"{track_s:g}", "--mavlink", f"udpin:127.0.0.1:{gcs_port}",
                   "--zenoh-connect", endpoint, "--mocap-key", STATION_KEY, "--viewer", "none",
                   "--record", str(record), "--quiet"]
            gcs_proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True, env=ctx.env())
            plant_addr = None
            deadline = time.monotonic() + track_s + 180.0
            while gcs_proc.poll() is None:
                if time.monotonic() > deadline:
                    raise BenchError("gcs fly did not finish its hover in time")
                ready, _, _ = select.select([s_plant, s_gcs], [], [], 0.05)
                for s in ready:
                    if s is s_gcs:
                        data = s_gcs.recv(4096)
                        if mavlink2_msgid(data) == SET_POSITION_TARGET_LOCAL_NED:
                            sp_times.append(time.monotonic())
                        if plant_addr is not None:
                            s_plant.sendto(data, plant_addr)
                    else:
                        data, plant_addr = s_plant.recvfrom(4096)
                        s_gcs.sendto(data, ("127.0.0.1", gcs_port))
            out, err = gcs_proc.communicate(timeout=30)
            if gcs_proc.returncode != 0:
                raise BenchError(f"gcs fly exited {gcs_proc.returncode}: {err.strip()[-400:]}")
        sub.undeclare()
        pub.undeclare()
    finally:
        if gcs_proc is not None and gcs_proc.poll() is None:
            gcs_proc.kill()
            gcs_proc.communicate(timeout=10)
        session.close()
        s_plant.close()
        s_gcs.close()
    lat, skipped = match_latencies(sorted(pose_times), sp_times, skip_s=1.0)
    inside = json.loads((record / "metrics.json").read_text(encoding="utf-8"))["loop"]
    return {"latency_s": lat, "skipped": skipped, "poses": len(pose_times), "setpoints": len(sp_times),
            "inside_ms": inside.get("latency_ms", {}), "overruns": inside.get("overruns", 0)}


def run(ctx: BenchContext) -> BenchResult:
    res = BenchResult(NAME, TITLE)
    floor_n = 240 if ctx.quick else 1200
    track_s = 1.0 if ctx.quick else 20.0
    floors: list[list[float]] = []
    lost: list[int] = []
    stations: list[dict[str, Any]] = []
    for rep in range(ctx.repeats):
        with transport.echo_transport(ctx) as tr:
            lat, n_lost = transport.paced(tr, floor_n, RATE_HZ)
        floors.append(lat)
        lost.append(n_lost)
        stations.append(station_run(ctx, track_s, str(rep)))
    qs = (("p50", 50.0), ("p99", 99.0))
    for label, q in qs:
        res.add("floor: Zenoh -> echo process -> UDP", label, "ms", [percentile(f, q) * 1e3 for f in floors])
    res.add("floor: Zenoh -> echo process -> UDP", "max", "ms", [max(f) * 1e3 for f in floors])
    res.add("floor: Zenoh -> echo process -> UDP", "poses without answer", "count", lost)
    for label, q in qs:
        res.add("station: gcs fly (mocap mode, HODFC)", label, "ms",
                [percentile(s["latency_s"], q) * 1e3 for s in stations])
    res.add("station: gcs fly (mocap mode, HODFC)", "max", "ms", [max(s["latency_s"]) * 1e3 for s in stations])
    res.add("station: gcs fly (mocap mode, HODFC)", "setpoints matched", "count",
            [len(s["latency_s"]) for s in stations], better="higher")
    res.add("station: gcs fly (mocap mode, HODFC)", "setpoints without a new pose", "count",
            [s["skipped"] for s in stations])
    for label in ("p50", "p99", "max"):
        res.add("station's own view (metrics.json arrival -> sent)", label, "ms",
                [float(s["inside_ms"].get(label) or float("nan")) for s in stations])
    for label, q in (*qs, ("max", 100.0)):
        diffs, ratios = [], []
        for f, s in zip(floors, stations, strict=True):
            st = percentile(s["latency_s"], q) * 1e3
            fl = percentile(f, q) * 1e3
            diffs.append(st - fl)
            ratios.append(st / fl if fl > 0 else float("nan"))
        res.add("station overhead (station - floor)", label, "ms", diffs)
        res.add("station / floor", label, "ratio", ratios)
    # Best against best: a repeat whose floor caught a hiccup would otherwise show a negative overhead.
    st99 = res.find("station: gcs fly (mocap mode, HODFC)", "p99").best
    fl99 = res.find("floor: Zenoh -> echo process -> UDP", "p99").best
    res.targets.append(Target("station overhead p99, 1 vehicle", st99 - fl99, 0.5, "ms",
                              note="best station p99 minus best floor p99 over the repeats"))
    st50 = res.find("station: gcs fly (mocap mode, HODFC)", "p50").best
    fl50 = res.find("floor: Zenoh -> echo process -> UDP", "p50").best
    res.notes.append(f"best against best: p50 {st50:.2f} ms vs floor {fl50:.2f} ms (+{st50 - fl50:.2f} ms, "
                     f"x{st50 / fl50:.1f}); p99 {st99:.2f} vs {fl99:.2f} ms (+{st99 - fl99:.2f} ms)")
    res.notes.append(f"floor: {floor_n} poses at 120 Hz per repeat; station: a hover tracked for {track_s:g} s "
                     "(plus take-off and landing), setpoints of the first second left out; "
                     f"{ctx.repeats} repeats")
    return res
