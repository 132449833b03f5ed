"""gcs.wire: a leaf the station and the plant share, and its free-port helper on real sockets."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading

import pytest

from gcs.wire.ports import PortKind, free_port


def test_the_wire_package_imports_nothing_else_of_the_station_or_the_plant() -> None:
    code = ("import sys, pkgutil, importlib, gcs.wire;"
            "[importlib.import_module('gcs.wire.' + m.name) for m in pkgutil.iter_modules(gcs.wire.__path__)];"
            "import json; print(json.dumps(sorted(m for m in sys.modules"
            " if m.split('.')[0] in ('gcs', 'controllers', 'plant_sim'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    loaded = json.loads(out.stdout)
    assert {"gcs.wire.signing", "gcs.wire.ports", "gcs.wire.frames", "gcs.wire.errors"} <= set(loaded)
    assert [m for m in loaded if m != "gcs" and not m.startswith("gcs.wire")
            and m.split(".")[0] != "controllers"] == []  # controllers: a leaf too (the one wrap_pi)


@pytest.mark.parametrize("kind", ["tcp", "udp"])
def test_free_ports_are_free_and_never_handed_out_twice(kind: PortKind) -> None:
    stype = socket.SOCK_STREAM if kind == "tcp" else socket.SOCK_DGRAM
    ports = [free_port(kind) for _ in range(20)] + [free_port(kind, port_range=(20000, 32000)) for _ in range(20)]
    assert len(set(ports)) == len(ports)
    assert all(20000 <= p < 32000 for p in ports[20:])
    for port in ports:
        with socket.socket(socket.AF_INET, stype) as s:
            s.bind(("127.0.0.1", port))  # free when handed out, and nobody else has it


def test_threads_asking_at_once_get_distinct_ports() -> None:
    got: list[int] = []
    lock = threading.Lock()

    def ask() -> None:
        ports = [free_port("udp", port_range=(20000, 32000)) for _ in range(25)]
        with lock:
            got.extend(ports)

    threads = [threading.Thread(target=ask) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30.0)
    assert len(got) == 100 and len(set(got)) == 100


def test_a_range_without_a_free_port_is_an_oserror() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        with pytest.raises(OSError, match="no free tcp port"):
            free_port("tcp", port_range=(port, port + 1))
