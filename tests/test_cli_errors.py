"""Every ``gcs`` command, given each mistake a user can make (and each environment it cannot use), as a
real subprocess: the documented exit code, exactly one line on stderr (``error: ...``) saying what
is wrong and what to do, no traceback anywhere, nothing on stdout, and nothing changed on disk (a
checksum of every file and folder under the test's world, before and after).

The world is made of real recordings (``gcs fly --sim --lockstep`` flights, an aborted flight with no
vehicle listening, a ``gcs experiment --short`` run), other people's files, an empty folder and a
plain file. Ports are taken by real programs: a pymavlink ``udpin`` socket (SO_REUSEADDR, as
QGroundControl-like tools bind), a Zenoh session listening, a flight's command-disturbance
queryable that refuses. Nothing is mocked.

The exit codes each command's ``--help`` lists are checked against this table
(:func:`test_every_exit_code_a_help_lists_is_true`).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from tests.helpers import free_tcp_port, free_udp_port, tree_state

pytestmark = pytest.mark.e2e

#: No display (the CI machine has none; a developer's is taken away): the viewer checks are exercised.
ENV = {**{k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "GCS_DEBUG")},
       "COLUMNS": "200", "NO_COLOR": "1"}


def gcs(*args: str, timeout_s: float = 240.0, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gcs", *args], capture_output=True, text=True, timeout=timeout_s,
                          env={**ENV, **(env or {})}, stdin=subprocess.DEVNULL)


def _ports() -> list[str]:
    return ["--mavlink", f"udpin:127.0.0.1:{free_udp_port()}", "--zenoh-connect", f"tcp/127.0.0.1:{free_tcp_port()}",
            "--disturb-endpoint", "none"]


@dataclass
class World:
    root: Path
    paths: dict[str, Path] = field(default_factory=dict)

    def __getitem__(self, name: str) -> str:
        return str(self.paths[name])


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> World:
    root = tmp_path_factory.mktemp("world")
    w = World(root)
    recs = root / "recordings"
    recs.mkdir()
    for name, duration in (("hover1", "1"), ("hover2", "2")):
        proc = gcs("fly", "--sim", "--lockstep", "--traj", "hover", "--duration", duration, "--quiet",
                   "--record", str(recs / name), *_ports())
        assert proc.returncode == 0, proc.stderr
        w.paths[name] = recs / name
    # A flight with nothing listening: aborted ("no heartbeat"), its recording says so.
    cfg = root / "impatient.toml"
    cfg.write_text("[mavlink]\nheartbeat_timeout_s = 1.0\n")
    proc = gcs("fly", "--config", str(cfg), "--quiet", "--record", str(recs / "aborted"), *_ports())
    assert proc.returncode == 3 and "no heartbeat" in proc.stderr, proc.stderr
    w.paths["aborted"] = recs / "aborted"
    (recs / "README.txt").write_text("the lab's notes, not a recording\n")
    w.paths["recordings"] = recs
    foreign = root / "foreign"
    (foreign / "sub").mkdir(parents=True)
    (foreign / "notes.md").write_text("# someone else's notes\n")
    (foreign / "data.csv").write_text("t,x\n0,1\n")
    (foreign / "sub" / "readme.txt").write_text("keep\n")
    w.paths["foreign"] = foreign
    (root / "empty").mkdir()
    w.paths["empty"] = root / "empty"
    (root / "afile.txt").write_text("a plain file\n")
    w.paths["afile"] = root / "afile.txt"
    w.paths["missing"] = root / "no-such-folder"
    (root / "key.hex").write_text("ab" * 32 + "\n")
    w.paths["key"] = root / "key.hex"
    (root / "bad_controller.toml").write_text('controller = "hodfx"\n')
    w.paths["bad_controller"] = root / "bad_controller.toml"
    (root / "not_toml.toml").write_text("controller = [[[\n")
    w.paths["not_toml"] = root / "not_toml.toml"
    exp = root / "experiment"
    proc = gcs("experiment", "paper", "--short", "--controllers", "hodfc", "--gains", "paper", "--jobs", "2",
               "--out", str(exp), timeout_s=600.0)
    assert proc.returncode == 0, proc.stderr
    w.paths["experiment"] = exp
    # The same experiment after one of its flights lost its samples: its report must not get worse.
    damaged = root / "experiment_damaged"
    shutil.copytree(exp, damaged)
    (damaged / "runs" / "circle" / "hodfc_seed0" / "samples.parquet").unlink()
    w.paths["experiment_damaged"] = damaged
    return w


# --- programs holding what a command needs --------------------------------------------------------------


@contextlib.contextmanager
def mavlink_port_taken(w: World) -> Iterator[None]:
    """Another program on the station's MAVLink port, bound as pymavlink binds udpin (SO_REUSEADDR)."""
    from pymavlink import mavutil

    port = free_udp_port()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    w.paths["taken_udp"] = Path(str(port))
    try:
        yield
    finally:
        conn.close()


@contextlib.contextmanager
def zenoh_port_taken(w: World) -> Iterator[None]:
    """A Zenoh session listening where the command wants to listen (another plant, another router)."""
    from gcs.wire.zenoh_conf import as_options, open_session

    port = free_tcp_port()
    session = open_session(as_options(listen=[f"tcp/127.0.0.1:{port}"]))
    w.paths["taken_tcp"] = Path(str(port))
    try:
        yield
    finally:
        session.close()


@contextlib.contextmanager
def refusing_flight(w: World) -> Iterator[None]:
    """A flight's command-disturbance queryable, started without --allow-command-disturb."""
    from gcs.io.disturb_zenoh import CommandDisturbServer
    from gcs.wire.zenoh_conf import as_options, open_session

    port = free_tcp_port()
    session = open_session(as_options(listen=[f"tcp/127.0.0.1:{port}"]))
    server = CommandDisturbServer(session, "drone1", allowed=False)
    server.open()
    w.paths["refusing"] = Path(str(port))
    try:
        yield
    finally:
        server.close()
        session.close()


@contextlib.contextmanager
def not_an_x_server(w: World) -> Iterator[None]:
    """A display that answers but is no X server (a stale forwarded DISPLAY): the viewer's window
    cannot open, and it says so only once started."""
    import socket
    import threading

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", free_tcp_port()))
        s.listen()
        s.settimeout(0.1)
        w.paths["x_port"] = Path(str(s.getsockname()[1]))
        stop = threading.Event()

        def hang_up() -> None:  # every client is let in and dropped at once
            while not stop.is_set():
                try:
                    conn, _ = s.accept()
                except OSError:
                    continue
                conn.close()

        t = threading.Thread(target=hang_up, daemon=True)
        t.start()
        try:
            yield
        finally:
            stop.set()
            t.join(5)


@dataclass(frozen=True)
class Case:
    id: str
    args: Callable[[World], list[str]]
    code: int
    says: str
    hold: Callable[[World], Any] | None = None
    env: Callable[[World], dict[str, str]] | None = None


def P(w: World, name: str) -> str:
    return w[name]


CASES: list[Case] = [
    # gcs (the group) and gcs version
    Case("gcs-unknown-command", lambda w: ["flyy"], 2, "No such command 'flyy'"),
    Case("version-extra-argument", lambda w: ["version", "now"], 2, "unexpected extra argument"),
    # gcs fly: the command line
    Case("fly-controller-typo", lambda w: ["fly", "--controller", "pdi"], 2, "'pdi' is not one of hodfc, pid, adrc "
         "(did you mean 'pid'?)"),
    Case("fly-trajectory-typo", lambda w: ["fly", "--traj", "circel"], 2, "unknown trajectory (did you mean 'circle'?)"),
    Case("fly-duration-not-a-number", lambda w: ["fly", "--duration", "abc"], 2, "--duration: must be a valid number"),
    Case("fly-negative-duration", lambda w: ["fly", "--duration", "-1"], 2, "trajectory.duration_s = -1.0: must be > 0"),
    Case("fly-unknown-option", lambda w: ["fly", "--recrod", "x"], 2, "No such option: --recrod"),
    Case("fly-lockstep-without-sim", lambda w: ["fly", "--lockstep"], 2, "--lockstep needs --sim"),
    Case("fly-bad-viewer", lambda w: ["fly", "--viewer", "bogus"], 2, "--viewer 'bogus' must be spawn, serve"),
    Case("fly-bad-mavlink", lambda w: ["fly", "--mavlink", "foo:bar"], 2, "must be a pymavlink connection string"),
    Case("fly-bad-zenoh-endpoint", lambda w: ["fly", "--zenoh-connect", "tcp/127.0.0.1"], 2, "needs HOST:PORT"),
    Case("fly-bad-traj-param", lambda w: ["fly", "--traj-param", "radius_m=abc"], 2, "'abc' is not a number"),
    Case("fly-vehicles-zero", lambda w: ["fly", "--vehicles", "0"], 2, "--vehicles: must be greater than or equal to 1"),
    Case("fly-config-missing", lambda w: ["fly", "--config", P(w, "missing") + ".toml"], 2, "not found"),
    Case("fly-config-not-toml", lambda w: ["fly", "--config", P(w, "not_toml")], 2, "not valid TOML"),
    Case("fly-config-controller-typo", lambda w: ["fly", "--config", P(w, "bad_controller")], 2,
         "controller = 'hodfx': must be one of 'hodfc', 'pid' or 'adrc' (did you mean 'hodfc'?)"),
    Case("fly-plan-outside-geofence", lambda w: ["fly", "--traj", "circle", "--traj-param", "radius_m=5", *_ports()],
         3, "outside the geofence"),
    # gcs fly: the recording folder
    Case("fly-record-onto-a-recording", lambda w: ["fly", "--sim", "--lockstep", "--record", P(w, "hover1"),
                                                   *_ports()], 2,
         "holds a recording already (metrics.json, samples.parquet, events.jsonl"),
    Case("fly-record-onto-an-aborted-recording", lambda w: ["fly", "--record", P(w, "aborted")], 2,
         "a recording is never overwritten"),
    Case("fly-record-under-a-file", lambda w: ["fly", "--record", P(w, "afile") + "/run1"], 2,
         "afile.txt is a file, not a folder"),
    Case("fly-record-is-a-file", lambda w: ["fly", "--record", P(w, "afile")], 2, "it is a file, not a folder"),
    Case("fly-record-suffix-without-record", lambda w: ["fly", "--record-suffix"], 2, "it needs --record"),
    Case("fly-fleet-record-onto-a-recording", lambda w: ["fly", "--vehicles", "2", "--record", P(w, "hover2")], 2,
         "holds a recording already"),
    # gcs fly: ports and viewers
    Case("fly-mavlink-port-taken", lambda w: ["fly", "--mavlink", f"udpin:127.0.0.1:{P(w, 'taken_udp')}",
                                              "--zenoh-connect", f"tcp/127.0.0.1:{free_tcp_port()}"], 4,
         "holds the ports this flight needs: MAVLink", mavlink_port_taken),
    Case("fly-sim-zenoh-port-taken", lambda w: ["fly", "--sim", "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}",
                                                "--zenoh-connect", f"tcp/127.0.0.1:{P(w, 'taken_tcp')}"], 4,
         "where its SITL plant listens (move it with --zenoh-connect tcp/127.0.0.1:PORT)", zenoh_port_taken),
    Case("fly-zenoh-listen-taken", lambda w: ["fly", "--zenoh-listen", f"tcp/127.0.0.1:{P(w, 'taken_tcp')}",
                                              *_ports()], 4, "(move it with --zenoh-listen)", zenoh_port_taken),
    Case("fly-viewer-spawn-without-display", lambda w: ["fly", "--viewer", "spawn", *_ports()], 4,
         "there is no display (DISPLAY and WAYLAND_DISPLAY are not set): use --viewer serve"),
    Case("fly-viewer-spawn-display-unreachable", lambda w: ["fly", "--viewer", "spawn", "--viewer-url",
                                                            f"rerun+http://127.0.0.1:{free_tcp_port()}/proxy", *_ports()],
         4, "--viewer spawn opens a window, but there is no display (DISPLAY=:77 set, but nothing answers there): "
         "use --viewer serve", env=lambda w: {"DISPLAY": ":77"}),
    Case("fly-viewer-spawn-window-cannot-open", lambda w: ["fly", "--viewer", "spawn", "--viewer-url",
                                                           f"rerun+http://127.0.0.1:{free_tcp_port()}/proxy", *_ports()],
         4, "the rerun viewer exited with code 1 at start (Error: winit EventLoopError: os error", hold=not_an_x_server,
         env=lambda w: {"DISPLAY": f"127.0.0.1:{int(P(w, 'x_port')) - 6000}"}),
    Case("fly-viewer-url-nothing-listening", lambda w: ["fly", "--viewer", f"rerun+http://127.0.0.1:{free_tcp_port()}"
                                                        "/proxy", *_ports()], 4,
         "no Rerun viewer answers at rerun+http://127.0.0.1:"),
    Case("fly-viewer-serve-port-taken", lambda w: ["fly", "--viewer", "serve", "--viewer-url",
                                                   f"rerun+http://127.0.0.1:{P(w, 'taken_tcp')}/proxy", *_ports()],
         4, "--viewer serve: port", zenoh_port_taken),
    # gcs sim
    Case("sim-autopilot-typo", lambda w: ["sim", "--autopilot", "px5"], 2, "'px5' is not one of px4, ardupilot"),
    Case("sim-rate-out-of-range", lambda w: ["sim", "--rate", "5000"], 2, "rate_hz"),
    Case("sim-config-missing", lambda w: ["sim", "--config", P(w, "missing") + ".toml"], 2, "does not exist"),
    Case("sim-zenoh-port-taken", lambda w: ["sim", "--zenoh-listen", f"tcp/127.0.0.1:{P(w, 'taken_tcp')}",
                                            "--mavlink", f"udpout:127.0.0.1:{free_udp_port()}"], 4,
         "the port is in use by another program (another gcs sim or gcs fly --sim? give this plant another with "
         "--zenoh-listen", zenoh_port_taken),
    # gcs disturb
    Case("disturb-axis-typo", lambda w: ["disturb", "impulse", "--axis", "q", "--value", "1"], 2,
         "'q' is not one of x, y, z, yaw"),
    Case("disturb-value-missing", lambda w: ["disturb", "impulse", "--axis", "z"], 2, "Missing option '--value'"),
    Case("disturb-timeout-too-small", lambda w: ["disturb", "clear", "--timeout", "0"], 2, "--timeout"),
    Case("disturb-nothing-answers", lambda w: ["disturb", "impulse", "--axis", "z", "--value", "-0.4",
                                               "--zenoh-connect", f"tcp/127.0.0.1:{free_tcp_port()}",
                                               "--timeout", "0.5"], 4, "nothing answered on sim/drone1/disturb"),
    Case("disturb-command-refused", lambda w: ["disturb", "impulse", "--axis", "x", "--value", "0.3", "--target",
                                               "command", "--zenoh-connect",
                                               f"tcp/127.0.0.1:{P(w, 'refusing')}", "--timeout", "10"], 3,
         "refused the disturbance", refusing_flight),
    # gcs report
    Case("report-missing", lambda w: ["report", P(w, "missing")], 2, "does not exist"),
    Case("report-a-file", lambda w: ["report", P(w, "afile")], 2, "is a file, not a folder"),
    Case("report-empty-folder", lambda w: ["report", P(w, "empty")], 2, "is an empty folder, not a recording"),
    Case("report-the-recordings-root", lambda w: ["report", P(w, "recordings")], 2,
         "is a folder of 3 recording(s), not one recording"),
    Case("report-other-peoples-files", lambda w: ["report", P(w, "foreign")], 2, "holds no gcs recording"),
    Case("report-an-experiment", lambda w: ["report", P(w, "experiment")], 2, "is an experiment, not a recording"),
    Case("report-different-durations", lambda w: ["report", P(w, "hover1"), P(w, "hover2")], 2,
         "hover2 tracked 2 s, hover1 1 s: their ratios would compare unlike with unlike"),
    Case("report-the-same-run-twice", lambda w: ["report", P(w, "hover1"), P(w, "hover1")], 2, "given twice"),
    Case("report-json-into-a-folder", lambda w: ["report", P(w, "hover1"), "--json", P(w, "empty")], 2,
         "is a folder: give a file name"),
    Case("report-plots-into-a-file", lambda w: ["report", P(w, "hover1"), "--plots", P(w, "afile")], 2,
         "is a file, not a folder"),
    # gcs runs
    Case("runs-missing", lambda w: ["runs", P(w, "missing")], 2, "does not exist"),
    Case("runs-a-file", lambda w: ["runs", P(w, "afile")], 2, "is a file, not a folder"),
    # gcs replay
    Case("replay-the-recordings-root", lambda w: ["replay", P(w, "recordings"), "--print-command"], 2,
         "is a folder of 3 recording(s)"),
    Case("replay-other-peoples-files", lambda w: ["replay", P(w, "foreign"), "--print-command"], 2,
         "holds no gcs recording"),
    Case("replay-empty-folder", lambda w: ["replay", P(w, "empty"), "--print-command"], 2, "is an empty folder"),
    Case("replay-three-runs", lambda w: ["replay", P(w, "hover1"), P(w, "hover2"), P(w, "aborted"),
                                         "--print-command"], 2, "give one or two flight folders, not 3"),
    Case("replay-native-viewer-without-display", lambda w: ["replay", P(w, "hover1")], 4,
         "there is no display (DISPLAY and WAYLAND_DISPLAY are not set): add --serve"),
    # gcs experiment
    Case("experiment-unknown-suite", lambda w: ["experiment", "papr"], 2, "scenario file 'papr' not found"),
    Case("experiment-controller-typo", lambda w: ["experiment", "paper", "--controllers", "hodfc,pdi"], 2,
         "unknown controller 'pdi' (did you mean 'pid'?)"),
    Case("experiment-out-is-a-file", lambda w: ["experiment", "paper", "--short", "--out", P(w, "afile")], 2,
         "is a file, not a folder"),
    Case("experiment-out-of-other-files", lambda w: ["experiment", "paper", "--short", "--out", P(w, "foreign")], 2,
         "is not empty (and holds no experiment)"),
    Case("experiment-out-holds-an-experiment", lambda w: ["experiment", "paper", "--short", "--out",
                                                          P(w, "experiment")], 2,
         "holds an experiment already (results.json, runs/)"),
    Case("experiment-report-only-without-out", lambda w: ["experiment", "paper", "--report-only"], 2,
         "--report-only needs --out"),
    Case("experiment-report-only-missing-folder", lambda w: ["experiment", "paper", "--report-only", "--out",
                                                             P(w, "missing")], 2, "does not exist"),
    Case("experiment-report-only-empty-folder", lambda w: ["experiment", "paper", "--report-only", "--out",
                                                           P(w, "empty")], 2, "holds no experiment (no results.json)"),
    Case("experiment-report-only-three-tables-on-one", lambda w: ["experiment", "paper", "--short", "--controllers",
                                                                  "hodfc", "--report-only", "--out",
                                                                  P(w, "experiment")], 2,
         "holds one table, not the 3 tables: give the --airframe and --gains it flew"),
    Case("experiment-report-only-full-on-a-short-run", lambda w: ["experiment", "paper", "--controllers", "hodfc",
                                                                  "--gains", "paper", "--report-only", "--out",
                                                                  P(w, "experiment")], 2,
         "it is a --short run: add --short"),
    Case("experiment-report-only-other-controllers", lambda w: ["experiment", "paper", "--short", "--report-only",
                                                                "--gains", "paper", "--out", P(w, "experiment")], 2,
         "it flew --controllers hodfc, not hodfc,pid,adrc"),
    Case("experiment-report-only-other-seeds", lambda w: ["experiment", "paper", "--short", "--controllers", "hodfc",
                                                          "--gains", "paper", "--seeds", "2", "--report-only", "--out",
                                                          P(w, "experiment")], 2, "it flew --seeds 1, not 2"),
    Case("experiment-report-only-would-be-worse", lambda w: ["experiment", "paper", "--short", "--controllers",
                                                             "hodfc", "--gains", "paper", "--report-only", "--out",
                                                             P(w, "experiment_damaged")], 2,
         "give 1 completed flight(s) where its report counts 2 (not ok now: circle/hodfc/seed0): the report is not "
         "replaced"),
    # gcs keygen, gcs bench
    Case("keygen-file-exists", lambda w: ["keygen", "--out", P(w, "key")], 2, "exists; keep it, or pass --force"),
    Case("bench-unknown-name", lambda w: ["bench", "lockstp"], 2, "unknown benchmark(s) lockstp (did you mean "
         "'lockstep'?)"),
    Case("bench-out-is-a-file", lambda w: ["bench", "jitter", "--out", P(w, "afile")], 2, "is a file"),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_a_mistake_is_one_line_an_exit_code_and_nothing_on_disk(world: World, case: Case) -> None:
    with case.hold(world) if case.hold is not None else contextlib.nullcontext():
        args = case.args(world)
        before = tree_state(world.root)
        proc = gcs(*args, env=case.env(world) if case.env is not None else None)
        after = tree_state(world.root)
    assert proc.returncode == case.code, (args, proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stdout + proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), (args, proc.stderr)
    assert case.says in lines[0], (case.says, lines[0])
    assert proc.stdout == "", proc.stdout
    changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
    assert not changed, f"{args} changed {changed}"


def test_debug_shows_the_traceback_with_the_same_error(world: World) -> None:
    proc = gcs("--debug", "report", world["foreign"])
    assert proc.returncode == 2 and "Traceback (most recent call last)" in proc.stderr
    assert proc.stderr.rstrip().splitlines()[-1].startswith("error: ")
    anywhere = gcs("report", world["foreign"], "--debug")
    assert anywhere.returncode == 2 and "Traceback" in anywhere.stderr


# --- --help tells the truth ------------------------------------------------------------------------------

#: Codes a help lists that this table does not provoke, and the test that does.
ELSEWHERE: dict[tuple[str, int], str] = {
    ("fly", 130): "tests/test_flight_failsafes.py::test_ctrl_c_lands_and_disarms",
    ("experiment", 3): "tests/test_experiment.py::test_user_scenario_file_with_a_failing_flight",
    ("experiment", 130): "a Ctrl-C of an experiment (FlightRunner.stop, tests/test_experiment.py)",
    ("sim", 1): "tests/test_plant_fleet.py (a fleet vehicle whose loop raises)",
    ("bench", 1): "a benchmark that fails on the machine (its JSON says why); not provoked here",
}


def _command_of(args: list[str]) -> str:
    if args[0] == "disturb":
        return f"disturb {args[1]}"
    return args[0] if args[0] in _COMMANDS else "gcs"


_COMMANDS = ("fly", "sim", "disturb", "report", "runs", "replay", "experiment", "keygen", "bench", "version")


def _listed_codes(*command: str) -> set[int]:
    proc = gcs(*command, "--help") if command else gcs("--help")
    assert proc.returncode == 0, proc.stderr
    block = proc.stdout.split("Exit codes:", 1)
    assert len(block) == 2, f"gcs {' '.join(command)} --help lists no exit codes"
    return {int(m) for m in re.findall(r"^\s+(\d+)\s{2,}\S", block[1], flags=re.MULTILINE)}


def test_every_exit_code_a_help_lists_is_true(world: World) -> None:
    provoked: dict[str, set[int]] = {}
    for case in CASES:
        with case.hold(world) if case.hold is not None else contextlib.nullcontext():
            provoked.setdefault(_command_of(case.args(world)), set()).add(case.code)
    for command in ("fly", "sim", "disturb impulse", "disturb force", "disturb wind", "disturb clear", "report",
                    "runs", "replay", "experiment", "keygen", "bench", "version"):
        listed = _listed_codes(*command.split())
        mine = provoked.get(command, set())
        # What the table provokes, the help lists ...
        assert mine <= listed, (command, mine, listed)
        # ... and every error the help lists is provoked here or by the test named.
        if command.startswith("disturb"):
            mine = provoked["disturb impulse"] | provoked.get(command, set())
        for code in listed - mine - {0}:
            assert (command.split()[0], code) in ELSEWHERE, f"gcs {command} --help lists exit {code}; nothing tests it"
    assert _listed_codes() == {0, 1, 2, 3, 4, 130}
    # The group's own mistakes are usage errors.
    assert provoked["gcs"] == {2}


def test_help_conventions() -> None:
    """-h and --help, bare gcs shows help (exit 0), --version, plain metavars, one way of writing
    defaults, [[vehicle]] printed as written, case-insensitive choices."""
    from gcs import __version__

    bare = gcs()
    assert bare.returncode == 0 and "Usage: gcs [OPTIONS] COMMAND" in bare.stdout and bare.stderr == ""
    assert gcs("-h").stdout.strip() == gcs("--help").stdout.strip() == bare.stdout.strip()
    version = gcs("--version")
    assert version.returncode == 0 and version.stdout.strip() == f"gcs {__version__}"
    disturb = gcs("disturb")
    assert disturb.returncode == 0 and "impulse" in disturb.stdout
    for command in _COMMANDS:
        args = [command, "impulse"] if command == "disturb" else [command]
        text = gcs(*args, "-h").stdout
        assert text.startswith(f"Usage: gcs {' '.join(args)}"), text[:200]
        # No <bool>, <list[str]> (number ranges such as [1<=x<=64] are not types).
        assert "<" not in re.sub(r"<name>|<UTC time>|<suite>|\[[^\]]*[<>]=[^\]]*\]", "", text), (command, text)
        assert "[default:" not in text and "Default:" not in text, (command, text)
    assert "the config's [[vehicle]] tables" in gcs("fly", "-h").stdout
    assert "[[vehicle]] entries" in gcs("sim", "-h").stdout
    # HODFC as the README writes it: accepted (refused only later, for the plan, with exit 3).
    upper = gcs("fly", "--controller", "HODFC", "--traj", "circle", "--traj-param", "radius_m=5", *_ports())
    assert upper.returncode == 3 and "outside the geofence" in upper.stderr


def test_the_rerun_viewer_is_found_beside_gcs_with_the_venv_not_on_the_path(tmp_path: Path) -> None:
    """As the README runs it (.venv/bin/gcs, the virtualenv not activated): `--viewer serve` finds the
    rerun executable installed beside gcs, hosts the web viewer, and the recording is whole."""
    import json

    port = free_tcp_port()
    env = {**ENV, "PATH": "/usr/bin:/bin"}
    rec = tmp_path / "rec"
    proc = subprocess.run([sys.executable, "-m", "gcs", "fly", "--sim", "--lockstep", "--traj", "hover", "--duration",
                           "1", "--viewer", "serve", "--viewer-url", f"rerun+http://127.0.0.1:{port}/proxy",
                           "--record", str(rec), *_ports()], capture_output=True, text=True, timeout=240, env=env,
                          stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr
    assert "Rerun web viewer at http://127.0.0.1:" in proc.stderr
    assert "recording incomplete" not in proc.stdout and "viewer:" not in proc.stderr
    metrics = json.loads((rec / "metrics.json").read_text())
    assert metrics["status"] == "completed" and "recorder_errors" not in metrics
