"""The flight's files: gcs.core.flight_metrics, gcs.record.recorder and gcs.record.rerun_log (read back from disk)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from rerun.chunk import RrdReader

from controllers import metrics as cm
from gcs.core.config import load_config
from gcs.core.flight_metrics import compute_metrics, loop_stats
from gcs.core.fusion import FusedPose
from gcs.core.trajectories import make_trajectory
from gcs.record.recorder import CORE_COLUMNS, FlightRecorder, RecorderError, default_run_dir
from gcs.record.rerun_log import RerunLog
from tests.helpers import free_tcp_port, wait_for

RATE = 120.0
DT = 1.0 / RATE


def rows(n: int, phase: str = "track", err: tuple[float, float, float, float] = (0.1, -0.2, 0.05, 0.02),
         t0: float = 0.0) -> list[dict[str, Any]]:
    out = []
    for k in range(n):
        t = t0 + k * DT
        out.append({
            "t": t, "stamp": 1e6 + t, "x": 1.0 - err[0], "y": 2.0 - err[1], "z": 1.0 - err[2], "yaw": 0.3 - err[3],
            "x_ref": 1.0, "y_ref": 2.0, "z_ref": 1.0, "yaw_ref": 0.3,
            "u_x": 0.1, "u_y": 0.0, "u_z": -0.05, "u_yaw": 0.0, "phase": phase,
            "latency_ms": 0.5 + 0.001 * k,
        })
    return out


def columns(rs: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    return {k: np.array([r[k] for r in rs]) for k in rs[0]}


# --- flight_metrics ---------------------------------------------------------------------


def test_metrics_of_constant_errors() -> None:
    data = rows(240)
    m = compute_metrics(columns(data), RATE)
    t = np.arange(240) * DT
    for ch, e in zip(("x", "y", "z", "yaw"), (0.1, -0.2, 0.05, 0.02), strict=True):
        assert m[ch]["mae"] == pytest.approx(abs(e))
        assert m[ch]["iae"] == pytest.approx(abs(e) * 240 * DT)
        assert m[ch]["itae"] == pytest.approx(float(np.sum(t * abs(e) * DT)))
    assert m["xy"]["mae"] == pytest.approx(math.hypot(0.1, 0.2))
    assert m["xy"] == pytest.approx(cm.summary(t, cm.planar(np.full(240, 0.1), np.full(240, -0.2)), DT))


def test_metrics_use_the_track_phase_only_and_table_input() -> None:
    data = rows(60, "takeoff", err=(5, 5, 5, 1)) + rows(120, "track") + rows(60, "land", err=(3, 3, 3, 1), t0=1.0)
    m = compute_metrics(columns(data), RATE)
    assert m["x"]["mae"] == pytest.approx(0.1) and m["z"]["mae"] == pytest.approx(0.05)
    assert compute_metrics(pa.table(columns(data)), RATE) == m


def test_yaw_error_is_wrapped() -> None:
    data = rows(10)
    for r in data:
        r["yaw_ref"], r["yaw"] = 3.1, -3.1
    m = compute_metrics(columns(data), RATE)
    assert m["yaw"]["mae"] == pytest.approx(2 * math.pi - 6.2)


def test_metrics_skip_rows_without_a_pose_and_empty_phases() -> None:
    data = rows(10)
    data[3]["x"] = math.nan
    m = compute_metrics(columns(data), RATE)
    assert m["x"]["mae"] == pytest.approx(0.1) and m["x"]["iae"] == pytest.approx(0.1 * 9 * DT)
    assert m["y"]["iae"] == pytest.approx(0.2 * 10 * DT)
    assert m["xy"]["iae"] == pytest.approx(math.hypot(0.1, 0.2) * 9 * DT)
    empty = compute_metrics(columns(rows(5, "takeoff")), RATE)
    assert empty["z"] == {"mae": None, "iae": None, "itae": None}
    with pytest.raises(KeyError, match="phase"):
        compute_metrics({"t": np.zeros(1)}, RATE)


def test_loop_stats() -> None:
    lat = np.concatenate([np.linspace(0.1, 1.0, 100), [np.nan, 50.0]])
    s = loop_stats(lat, overruns=2, ticks=102)
    assert s["ticks"] == 102 and s["overruns"] == 2
    assert s["latency_ms"]["p50"] == pytest.approx(float(np.percentile(lat[~np.isnan(lat)], 50)))
    assert s["latency_ms"]["max"] == 50.0
    assert loop_stats(np.array([np.nan]), 0, 1)["latency_ms"] == {"p50": None, "p99": None, "max": None}


# --- recorder ---------------------------------------------------------------------------


def test_default_run_dir(tmp_path: Path) -> None:
    now = datetime(2026, 3, 4, 5, 6, 7, tzinfo=UTC)
    d = default_run_dir(tmp_path, "hodfc", "circle", now)
    assert d == tmp_path / "20260304T050607Z_hodfc_circle"
    d.mkdir()
    assert default_run_dir(tmp_path, "hodfc", "circle", now).name == "20260304T050607Z_hodfc_circle-2"
    assert default_run_dir(tmp_path, "pid", "csv:/data/lab/wp.csv", now).name == "20260304T050607Z_pid_csv-wp"


@pytest.fixture
def meta() -> dict[str, Any]:
    return {"controller": "hodfc", "trajectory": "circle", "rate_hz": RATE, "vehicle": "drone1"}


def test_recording_files(tmp_path: Path, meta: dict[str, Any]) -> None:
    cfg = load_config(None, {"trajectory.name": "circle", "controller": "hodfc"})
    out = tmp_path / "run"
    rec = FlightRecorder(out, meta=meta, config=cfg.resolved_dict(), flush_interval_s=0.05)
    rec.open()
    try:
        assert json.loads((out / "config.json").read_text()) == cfg.resolved_dict()
        assert load_config(out / "config.toml") == cfg
        for r in rows(30, "takeoff", err=(1, 1, 1, 0.1)):
            rec.log_tick(r)
        rec.log_event(0.0, "phase", "track")
        for r in rows(240):
            r["src0_age_ms"] = 1.0
            rec.log_tick(r)
        rec.log_tick({"t": 2.0, "phase": "land"})  # missing values become NaN
        # the background writer publishes samples.parquet while the flight goes on
        wait_for(lambda: rec.samples_written == 271, 10.0, "the periodic samples.parquet")
        assert pq.read_table(out / "samples.parquet").num_rows == 271
    finally:
        result = rec.close({"loop": {"overruns": 3}, "sources": [{"name": "opti", "accepted": 1}]})
    table = pq.read_table(out / "samples.parquet")
    assert table.column_names[: len(CORE_COLUMNS)] == list(CORE_COLUMNS)
    assert table.column_names[len(CORE_COLUMNS):] == ["latency_ms", "src0_age_ms"]
    assert table.schema.field("phase").type == pa.string() and table.schema.field("x").type == pa.float64()
    assert table.num_rows == 271 and math.isnan(table.column("x")[270].as_py())
    assert table.column("src0_age_ms").to_pylist()[:30] == [None] * 30 or all(
        math.isnan(v) for v in table.column("src0_age_ms").to_pylist()[:30])
    saved = json.loads((out / "metrics.json").read_text())
    assert saved == result
    for k, v in meta.items():
        assert saved[k] == v
    assert saved["metrics"] == compute_metrics(table, RATE)  # recomputed from the file: identical
    assert saved["metrics"]["x"]["mae"] == pytest.approx(0.1)
    assert saved["loop"]["ticks"] == 271 and saved["loop"]["overruns"] == 3
    assert saved["loop"]["latency_ms"]["max"] == pytest.approx(0.5 + 0.239)
    assert saved["duration_s"] == pytest.approx(240 * DT)
    assert saved["sources"] == [{"name": "opti", "accepted": 1}]
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    assert [(e["t"], e["kind"], e["text"]) for e in events] == [(0.0, "phase", "track")]
    assert not [p for p in os.listdir(out) if p.endswith(".tmp")]
    assert rec.errors == [] and rec.write_errors == 0
    assert rec.close() is result  # idempotent


def test_open_fails_clearly_for_an_unusable_folder(tmp_path: Path, meta: dict[str, Any]) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    rec = FlightRecorder(blocker / "run", meta=meta, config={})
    with pytest.raises(RecorderError, match=r"cannot write the recording to '.*file/run'"):
        rec.open()
    assert isinstance(RecorderError("x"), OSError)


def test_write_failures_during_flight_never_raise(tmp_path: Path, meta: dict[str, Any]) -> None:
    out = tmp_path / "run"
    rec = FlightRecorder(out, meta=meta, config={"a": 1})
    rec.open()
    for r in rows(10):
        rec.log_tick(r)
    rec.log_tick({"t": 1.0, "x": "not a number", "phase": "track"})
    # the folder disappears under the recorder (disk unplugged, cleaned up by someone)
    for p in out.iterdir():
        p.unlink()
    out.rmdir()
    rec.log_event(0.1, "note", "still flying")
    assert rec.flush() is False
    result = rec.close({})
    assert result["metrics"]["x"]["mae"] == pytest.approx(0.1)
    assert rec.write_errors >= 3
    assert any("not a number" in e for e in rec.errors)
    assert any("samples.parquet" in e for e in rec.errors)


_KILL_CHILD = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from gcs.record.recorder import FlightRecorder
    rec = FlightRecorder(Path(sys.argv[1]), meta={"rate_hz": 120.0}, config={}, flush_interval_s=0.1)
    rec.open()
    k = 0
    while True:
        rec.log_tick({"t": k / 120.0, "x": float(k), "phase": "track"})
        k += 1
        if k % 12 == 0:
            time.sleep(0.01)
""")


def test_kill_9_leaves_a_readable_samples_file(tmp_path: Path) -> None:
    out = tmp_path / "run"
    child = subprocess.Popen([sys.executable, "-c", _KILL_CHILD, str(out)], cwd=Path(__file__).parents[1])
    try:
        def enough() -> bool:
            try:
                return bool(pq.read_table(out / "samples.parquet").num_rows > 500)
            except (OSError, pa.ArrowInvalid):
                return False

        wait_for(enough, 60.0, "the child to write samples.parquet")
        # Kill while it keeps writing (no clean-up runs): the file is the last complete rewrite.
        os.kill(child.pid, signal.SIGKILL)
        child.wait(10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(10)
    table = pq.read_table(out / "samples.parquet")
    x = table.column("x").to_numpy()
    assert table.num_rows > 500 and np.array_equal(x, np.arange(len(x), dtype=float))


# --- rerun ------------------------------------------------------------------------------------


def entity_rows(path: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for chunk in RrdReader(path).store().stream():
        counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts


def fake_ticks(n: int, without_pose: set[int] | None = None) -> Iterator[tuple[float, FusedPose | None, Any]]:
    traj = make_trajectory("circle")
    for k in range(n):
        t = k * DT
        ref = traj.sample(t)
        pose = None if without_pose and k in without_pose else FusedPose(
            t_s=t, stamp_s=t, pos_enu_m=ref.pos_enu_m + 0.01, quat_enu_xyzw=np.array([0, 0, 0.0998, 0.995]),
            yaw_rad=0.2, age_s=0.0, sources_used=(0,), seq=k)
        yield t, pose, ref


def test_rerun_recording_reads_back(tmp_path: Path) -> None:
    path = tmp_path / "flight.rrd"
    log = RerunLog(path, recording_id="test-flight", batch_s=0.05)
    log.open()
    n, missing = 300, {10, 11, 12}
    cost = 0.0
    try:
        log.log_reference_path(make_trajectory("circle").path(10.0))
        for t, pose, ref in fake_ticks(n, missing):
            started = time.perf_counter()
            log.log_tick(t, pose, ref, {"x": 0.1, "y": -0.1, "z": 0.0, "yaw": 0.05}, scalars={"latency_ms": 0.4})
            cost += time.perf_counter() - started
        log.log_event(1.0, "phase", "track")
        log.log_event(2.0, "failsafe", "mocap lost")
    finally:
        log.close()
    assert log.errors == [] and log.failures == 0
    print(f"\nrerun log_tick: {cost / n * 1e6:.1f} us/tick in the caller, "
          f"{log.write_s / n * 1e6:.1f} us/tick in the writer thread")
    schema = RrdReader(path).store().schema()
    paths = set(schema.entity_paths())
    expected = {f"/channels/{ch}/{s}" for ch in ("z", "yaw", "x", "y") for s in ("ref", "actual", "error", "cmd")}
    assert expected | {"/world/vehicle", "/world/path/actual", "/world/path/reference", "/events",
                       "/telemetry/latency_ms"} <= paths
    counts = entity_rows(path)
    for entity in expected | {"/telemetry/latency_ms"}:
        assert counts[entity] == n, entity
    assert counts["/world/vehicle"] == n - len(missing)
    assert counts["/events"] == 2 and counts["/world/path/reference"] == 1
    assert 1 <= counts["/world/path/actual"] <= n
    assert {c.name for c in schema.index_columns()} >= {"flight_time", "wall_time"}


def test_rerun_values_and_error_sign(tmp_path: Path) -> None:
    path = tmp_path / "flight.rrd"
    log = RerunLog(path, recording_id="values")
    log.open()
    ticks = list(fake_ticks(20))
    for t, pose, ref in ticks:
        log.log_tick(t, pose, ref, {"x": 0.25})
    log.close()
    values: dict[str, list[float]] = {}
    for chunk in RrdReader(path).store().stream():
        rb = chunk.to_record_batch()
        for name in rb.schema.names:
            if name.endswith("Scalars:scalars"):
                values.setdefault(chunk.entity_path, []).extend(v[0] for v in rb.column(name).to_pylist())
    assert values["/channels/x/error"] == pytest.approx([-0.01] * 20)  # ref - actual
    assert values["/channels/x/cmd"] == pytest.approx([0.25] * 20)
    assert all(math.isnan(v) for v in values["/channels/yaw/cmd"])
    assert values["/channels/z/actual"] == pytest.approx([1.01] * 20)


def test_rerun_never_raises(tmp_path: Path) -> None:
    log = RerunLog(tmp_path / "f.rrd")
    traj = make_trajectory("hover")
    log.log_tick(0.0, None, traj.sample(0.0), {})  # before open: dropped
    assert log.dropped == 1
    log.open()
    bad = FusedPose(0.0, 0.0, np.zeros(1), np.zeros(4), 0.0, 0.0, (0,), 1)
    log.log_tick(0.0, bad, traj.sample(0.0), {})
    log.log_reference_path("not points")
    log.close()
    log.close()
    assert len(log.errors) == 2 and all("bad input" in e for e in log.errors)
    with pytest.raises(ValueError, match="viewer mode"):
        RerunLog(tmp_path / "g.rrd", mode="web")  # type: ignore[arg-type]


def _listening(port: int) -> list[str]:
    hosts = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as fh:
            for line in fh.readlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                addr, p = local.split(":")
                if state == "0A" and int(p, 16) == port:
                    hosts.append(addr)
    return hosts


def test_serve_binds_loopback_only_and_connect_survives_no_viewer(tmp_path: Path) -> None:
    port = free_tcp_port()
    served = RerunLog(tmp_path / "a.rrd", mode="serve", url=f"rerun+http://127.0.0.1:{port}/proxy")
    served.open()
    try:
        wait_for(lambda: bool(_listening(port)), 10.0, "the Rerun gRPC server")
        assert _listening(port) == ["0100007F"]  # 127.0.0.1, nothing on 0.0.0.0 or ::
        assert served.viewer_url is not None and str(port) in served.viewer_url
        # a second stream connects to it as a viewer would (gRPC client), and to a dead port
        dead = RerunLog(tmp_path / "b.rrd", mode="connect", url=f"rerun+http://127.0.0.1:{free_tcp_port()}/proxy")
        live = RerunLog(tmp_path / "c.rrd", mode="connect", url=served.viewer_url)
        for lg in (dead, live):
            lg.open()
            for t, pose, ref in fake_ticks(30):
                lg.log_tick(t, pose, ref, {})
            lg.close()
            assert entity_rows(lg.path)["/channels/z/ref"] == 30  # the file is complete either way
        assert live.errors == [] and live.viewer_problems == []
        # A viewer that does not answer is no recording error: the file is whole.
        assert dead.errors == [] and dead.viewer_url is None
        assert len(dead.viewer_problems) == 1
        assert dead.viewer_problems[0].startswith("no Rerun viewer answers at rerun+http://127.0.0.1:")
    finally:
        served.close()


def test_recorder_drives_the_rerun_log(tmp_path: Path, meta: dict[str, Any]) -> None:
    out = tmp_path / "run"
    log = RerunLog(out / "flight.rrd", recording_id="rec")
    rec = FlightRecorder(out, meta=meta, config={}, rerun=log)
    rec.open()
    assert log.enabled
    for t, pose, ref in fake_ticks(50):
        log.log_tick(t, pose, ref, {})
        rec.log_tick({"t": t, "phase": "track", "x": 0.0, "x_ref": 0.0, "y": 0.0, "y_ref": 0.0,
                      "z": 1.0, "z_ref": 1.0, "yaw": 0.0, "yaw_ref": 0.0})
    rec.log_event(0.2, "phase", "land")
    rec.close()
    assert not log.enabled
    counts = entity_rows(out / "flight.rrd")
    assert counts["/events"] == 1 and counts["/channels/yaw/actual"] == 50
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "config.toml", "events.jsonl", "flight.rrd",
                                                     "metrics.json", "samples.parquet"]


# --- long flights: memory ------------------------------------------------------------------


def test_rows_are_stored_in_chunks_a_rewrite_never_copies(tmp_path: Path, meta: dict[str, Any]) -> None:
    """The once-a-second rewrite reads the full chunks in place (the same objects, their Arrow form
    built once) and copies only the open chunk: its cost in memory does not grow with the flight."""
    from gcs.record.recorder import CHUNK_ROWS

    out = tmp_path / "run"
    rec = FlightRecorder(out, meta=meta, config={}, flush_interval_s=3600.0)
    rec.open()
    try:
        n = 2 * CHUNK_ROWS + 100
        for k, r in enumerate(rows(n)):
            if k == CHUNK_ROWS + 7:
                r["late"] = 1.5  # a column first seen in the second chunk
            rec.log_tick(r)
        cols = rec._cols
        snap1 = cols.snapshot()[1]
        snap2 = cols.snapshot()[1]
        for name in ("t", "x", "phase", "late"):
            assert len(snap1[name]) == 3 and [len(c) for c in snap1[name]] == [CHUNK_ROWS, CHUNK_ROWS, 100]
            assert snap1[name][0] is snap2[name][0] and snap1[name][1] is snap2[name][1]  # shared, not copied
            assert snap1[name][2] is not cols.open[name]  # the open chunk is copied (it is still written)
        a1, a2 = cols.arrow(snap1), cols.arrow(snap2)

        def address(col: pa.ChunkedArray, j: int) -> int:
            return int(col.chunk(j).buffers()[-1].address)

        # Arrow reads the float chunk's own memory; string chunks are converted once.
        assert address(a1["x"], 0) == address(a2["x"], 0) == snap1["x"][0].buffer_info()[0]
        assert address(a1["phase"], 1) == address(a2["phase"], 1)
        assert address(a1["x"], 2) != address(a2["x"], 2)  # the open chunk's copies
        assert rec.flush()
    finally:
        rec.close()
    table = pq.read_table(out / "samples.parquet")
    assert table.num_rows == n
    assert np.allclose(np.diff(table.column("t").to_numpy()), DT)
    late = table.column("late").to_numpy()
    assert np.isnan(late[: CHUNK_ROWS + 7]).all() and np.isnan(late[CHUNK_ROWS + 8:]).all()
    assert late[CHUNK_ROWS + 7] == 1.5
    assert set(table.column("phase").to_pylist()) == {"track"}


def test_a_row_without_some_columns_reads_nan_and_null_there_across_chunks() -> None:
    """Each row writes only its own columns (the chunks start as NaN / null): a column a row lacks
    reads NaN (numbers) or null (text) in that row, also in chunks opened after the column's first."""
    from gcs.record.recorder import CHUNK_ROWS, _Columns

    cols = _Columns()
    n = CHUNK_ROWS + 50
    for k in range(n):
        row: dict[str, Any] = {"t": float(k), "phase": "track"}
        if k % 3 == 0:
            row["x"] = k * 0.5
            row["note"] = f"n{k}"
        if k == 10:
            row["x"] = 7  # an int is stored as a number too
        cols.append(row)
    _n, snap = cols.snapshot()
    table = cols.arrow(snap)
    x = table["x"].to_numpy()
    note = table["note"].to_pylist()
    for k in range(n):
        if k == 10:
            assert x[k] == 7.0 and note[k] is None
        elif k % 3 == 0:
            assert x[k] == k * 0.5 and note[k] == f"n{k}"
        else:
            assert math.isnan(x[k]) and note[k] is None
    assert cols.append({"t": 1.0, "x": "abc"}) == ["column 'x': 'abc' is not a number"]


def test_flight_rrd_streams_without_a_footer_and_closes_with_one(tmp_path: Path) -> None:
    """While streaming, flight.rrd has no footer (Rerun's footer manifest keeps metadata of every chunk
    in memory until the sink closes, ~0.3 MiB per flight second); the compacted file written at close has
    one, and the streamed file reads back chunk by chunk, as after a crash."""
    from rerun_bindings import check_for_rrd_footer

    from gcs.record.rerun_log import read_rrd

    path = tmp_path / "flight.rrd"
    log = RerunLog(path, recording_id="footer", batch_s=0.02)
    log.open()
    try:
        for t, pose, ref in fake_ticks(60):
            log.log_tick(t, pose, ref, {})
        wait_for(lambda: log.ticks_logged == 60, 10.0, "the writer to send the ticks")
        log._rec.flush(timeout_sec=10.0)
        assert not check_for_rrd_footer(path)
        streamed = sum(c.num_rows for c in read_rrd(path).stream() if c.entity_path == "/channels/z/ref")
        assert streamed == 60
    finally:
        log.close()
    assert log.errors == []
    assert check_for_rrd_footer(path)
    assert entity_rows(path)["/channels/z/ref"] == 60


_CHUNKS_CHILD = textwrap.dedent("""
    import os, sys
    import rerun as rr
    from gcs.record.rerun_log import streaming_file_sink
    from tests.test_fault_tools import rss_kib

    rec = rr.RecordingStream("hodfc-gcs-test", recording_id="chunks")
    sink = streaming_file_sink(sys.argv[1]) if sys.argv[2] == "flight" else rr.FileSink(sys.argv[1])
    rec.set_sinks(sink)

    def send(k0, n):
        for k in range(k0, k0 + n):
            rec.send_columns("/c", indexes=[rr.TimeColumn("flight_time", duration=[k / 120.0])],
                             columns=rr.Scalars.columns(scalars=[float(k)]))
            if k % 200 == 0:  # as a flight does (a batch at a time): no backlog, only what is kept
                rec.flush(timeout_sec=60.0)
        rec.flush(timeout_sec=60.0)

    send(0, 5000)  # warm-up: allocator pools, the encoder's buffers
    before = rss_kib(os.getpid())
    send(5000, 40000)
    print((rss_kib(os.getpid()) - before) / 1024.0)
    rec.disconnect()
""")


def test_the_streaming_file_sink_keeps_no_memory_per_chunk(tmp_path: Path) -> None:
    """40 000 chunks (three minutes of a flight's ~20 chunks per 0.1 s batch) through the flight's file
    sink, in a fresh process: its RSS does not grow with them. The control, Rerun's default sink with a
    footer, grows by the manifest it keeps (~13 MiB here), so the measurement can tell."""
    growth: dict[str, float] = {}
    for kind in ("flight", "footer"):
        proc = subprocess.run([sys.executable, "-c", _CHUNKS_CHILD, str(tmp_path / f"{kind}.rrd"), kind],
                              capture_output=True, text=True, timeout=240, cwd=Path(__file__).parents[1])
        assert proc.returncode == 0, proc.stderr
        growth[kind] = float(proc.stdout.split()[-1])
    print(f"\nRSS growth over 40 000 chunks: {growth['flight']:.1f} MiB without a footer, "
          f"{growth['footer']:.1f} MiB with one")
    assert growth["flight"] < 3.0
    assert growth["footer"] > 6.0
