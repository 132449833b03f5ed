"""Shared tools of the fault-injection and security suites (tests/test_fault_*.py,
tests/test_security_*.py, tests/test_soak.py), and the tests of those tools.

* :func:`sockets_of` reads a process's sockets from ``/proc`` (``/proc/PID/fd`` links to
  ``socket:[INODE]``, matched against ``/proc/net/{tcp,tcp6,udp,udp6}``), so tests can see what a
  process listens on without trusting its own description;
* :func:`children_of` finds a process's children (the SITL plant of ``gcs fly --sim``);
* :func:`mavlink_udp_port` is the UDP port of a process's MAVLink socket, so a test can play a
  second ground station (QGroundControl through a router) talking to the plant;
* :class:`PlantProc` runs the SITL plant on its own (``python -m plant_sim --config``), for faults
  that must outlive the ground station (its ``--sim`` child dies with it);
* :func:`rss_kib` samples a process's resident memory.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.helpers import free_tcp_port, free_udp_port, wait_for

TCP_LISTEN = "0A"


@dataclass(frozen=True)
class Sock:
    """One socket of a process: ``proto`` tcp/tcp6/udp/udp6, local and remote address, TCP state (hex)."""

    proto: str
    local_ip: str
    local_port: int
    remote_ip: str
    remote_port: int
    state: str

    @property
    def listening(self) -> bool:
        """A TCP listener, or a bound UDP socket (UDP has no listen state: a bound socket takes datagrams)."""
        return self.state == TCP_LISTEN if self.proto.startswith("tcp") else self.local_port != 0


def _hex_ip(text: str) -> str:
    raw = bytes.fromhex(text)
    if len(raw) == 4:
        return socket.inet_ntop(socket.AF_INET, raw[::-1])
    # /proc prints IPv6 as four host-order 32-bit words.
    words = b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4))
    return socket.inet_ntop(socket.AF_INET6, words)


def _socket_inodes(pid: int) -> set[int]:
    inodes: set[int] = set()
    fd_dir = Path(f"/proc/{pid}/fd")
    for fd in fd_dir.iterdir():
        try:
            target = os.readlink(fd)
        except OSError:  # closed while we looked
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[8:-1]))
    return inodes


def sockets_of(pid: int) -> list[Sock]:
    """Every TCP/UDP socket (IPv4 and IPv6) the process ``pid`` holds open."""
    inodes = _socket_inodes(pid)
    out: list[Sock] = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        path = Path(f"/proc/{pid}/net/{proto}")
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            f = line.split()
            if int(f[9]) not in inodes:
                continue
            lip, lport = f[1].split(":")
            rip, rport = f[2].split(":")
            out.append(Sock(proto, _hex_ip(lip), int(lport, 16), _hex_ip(rip), int(rport, 16), f[3]))
    return out


def children_of(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(c) for c in path.read_text().split()] if path.exists() else []


def mavlink_udp_port(pid: int) -> int:
    """The local port of the (only) UDP socket of process ``pid`` that is bound to a port."""
    udp = [s for s in sockets_of(pid) if s.proto.startswith("udp") and s.local_port != 0]
    assert len(udp) == 1, f"process {pid} has UDP sockets {udp}"
    return udp[0].local_port


def rss_kib(pid: int) -> int:
    """Resident set size of ``pid`` in KiB (``VmRSS`` of /proc/PID/status)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for {pid}")


def gone(pid: int) -> bool:
    """The process has exited (or is a zombie waiting for its parent)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


class PlantProc:
    """The SITL plant as its own process (not a child of ``gcs fly``), always stopped at the end.

    ``config`` are PlantConfig fields on top of: free Zenoh and MAVLink ports (``zenoh_endpoint``,
    ``gcs_mavlink`` is what the ground station passes to ``--mavlink``) and a truth log at
    ``truth``.
    """

    def __init__(self, tmp: Path, config: Mapping[str, Any]) -> None:
        from plant_sim.config import make_config, to_toml

        udp, tcp = free_udp_port(), free_tcp_port()
        self.zenoh_endpoint = f"tcp/127.0.0.1:{tcp}"
        self.gcs_mavlink = f"udpin:127.0.0.1:{udp}"
        self.truth = tmp / "truth.csv"
        data = {"mavlink": f"udpout:127.0.0.1:{udp}", "zenoh_listen": [self.zenoh_endpoint],
                "truth_log": str(self.truth), **config}
        self.config_path = tmp / "plant.toml"
        self.config_path.write_text(to_toml(make_config(data)))
        self.stderr_path = tmp / "plant.stderr"
        self.stdout = ""  # what the plant printed after "plant ready" (its summary and counters), once stopped
        self._stopped = False
        self._stderr = self.stderr_path.open("w")
        try:
            self.proc = subprocess.Popen([sys.executable, "-m", "plant_sim", "--config", str(self.config_path)],
                                         stdout=subprocess.PIPE, stderr=self._stderr, stdin=subprocess.DEVNULL,
                                         text=True)
        except BaseException:
            self._stderr.close()
            raise
        try:
            assert self.proc.stdout is not None
            for line in self.proc.stdout:
                if "plant ready" in line:
                    break
            else:
                raise AssertionError(f"the plant exited before it was ready: {self.stderr_path.read_text()}")
        except BaseException:
            # Not handed to the ``plants`` fixture yet: stop it here, or its pipe leaks.
            self.stop()
            raise

    def stop(self) -> None:
        """SIGTERM (the plant prints its summary and stops), SIGKILL after 10 s; reads what it printed
        into :attr:`stdout`. Idempotent."""
        if self._stopped:
            return
        self._stopped = True
        try:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
            try:
                out, _ = self.proc.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                out, _ = self.proc.communicate(timeout=10)
            self.stdout = out or ""
        finally:
            if self.proc.stdout is not None:
                self.proc.stdout.close()
            self._stderr.close()

    def counters(self) -> dict[str, int]:
        """The plant's ``counters:`` line (non-zero counters, e.g. ``disturb.applied``), once stopped."""
        assert self._stopped, "the plant prints its counters when it stops"
        for line in self.stdout.splitlines():
            if line.startswith("counters:"):
                items = [kv.split("=") for kv in line[len("counters:"):].split(",") if "=" in kv]
                return {k.strip(): int(v) for k, v in items}
        return {}


@pytest.fixture
def plants(tmp_path: Path) -> Iterator[list[PlantProc]]:
    started: list[PlantProc] = []
    try:
        yield started
    finally:
        for p in started:
            p.stop()


# --- the tools' own tests ---------------------------------------------------------------------------


def test_sockets_of_sees_a_listener_and_a_bound_udp_socket() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as t, socket.socket(socket.AF_INET,
                                                                                socket.SOCK_DGRAM) as u:
        t.bind(("127.0.0.1", 0))
        t.listen()
        u.bind(("0.0.0.0", 0))
        socks = sockets_of(os.getpid())
        listeners = {(s.proto, s.local_ip, s.local_port) for s in socks if s.listening}
        assert ("tcp", "127.0.0.1", t.getsockname()[1]) in listeners
        assert ("udp", "0.0.0.0", u.getsockname()[1]) in listeners


def test_the_suites_leak_check_names_a_file_left_open_in_a_reference_cycle(tmp_path: Path) -> None:
    from tests.conftest import collect_leaked_files

    assert collect_leaked_files() == []
    path = tmp_path / "left-open.txt"
    cycle: dict[str, Any] = {"file": path.open("w")}
    cycle["self"] = cycle  # only the garbage collector frees it, some time later
    del cycle
    leaks = collect_leaked_files()  # closes it: nothing is left for a later test
    assert len(leaks) == 1 and "unclosed file" in leaks[0] and str(path) in leaks[0], leaks


def test_flying_close_leaves_no_pipe_open_when_gcs_fly_ended_on_its_own(tmp_path: Path) -> None:
    import warnings

    from tests.conftest import collect_leaked_files
    from tests.test_flight_failsafes import Flying

    f = Flying(tmp_path / "rec", "--traj", "hover", "--duration", "-3")  # refused at once, exit 2
    assert f.proc.wait(60) == 2
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ResourceWarning)
        f.close()
        del f  # the last reference: a pipe still open is closed (and warned about) here
        leaks = [str(w.message) for w in caught if issubclass(w.category, ResourceWarning)]
        leaks += collect_leaked_files()
    assert leaks == []


def test_plant_proc_starts_and_stops(tmp_path: Path, plants: list[PlantProc]) -> None:
    p = PlantProc(tmp_path, {"duration_s": 0.5})
    plants.append(p)
    wait_for(lambda: p.proc.poll() is not None, 30.0, "the plant to end after its duration")
    assert p.proc.returncode == 0 and p.truth.read_text().startswith("t,x,y,z")
    p.stop()
    assert "plant stopped: 60 steps" in p.stdout  # 0.5 s at 120 Hz
    assert p.counters().get("disturb.received", 0) == 0
