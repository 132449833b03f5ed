"""Every socket that takes traffic binds loopback by default: ``gcs fly --sim`` and its SITL plant
are inspected from /proc mid-flight (not from what they say they do)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.test_fault_tools import Sock, children_of, sockets_of
from tests.test_flight_failsafes import Flying, flying  # noqa: F401  (fixture)

LOOPBACK = {"127.0.0.1", "::1"}


def _exposed(socks: list[Sock]) -> list[Sock]:
    return [s for s in socks if s.listening and s.local_ip not in LOOPBACK]


@pytest.mark.e2e
@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "real-time"])
def test_nothing_listens_beyond_loopback_during_a_flight(tmp_path: Path, flying: list[Flying],  # noqa: F811
                                                         lockstep: bool) -> None:
    rec = tmp_path / "rec"
    f = Flying(rec, "--sim", *(["--lockstep"] if lockstep else []), "--traj", "hover", "--duration", "30")
    flying.append(f)
    # In the air: every session (Zenoh, MAVLink both ways, recording) is open and has carried traffic.
    f.wait_event("approach -> track", 120.0)
    (plant,) = children_of(f.proc.pid)
    gcs_socks, plant_socks = sockets_of(f.proc.pid), sockets_of(plant)
    args = [str(a) for a in f.proc.args]  # type: ignore[union-attr]
    mav_port = int(args[args.index("--mavlink") + 1].rsplit(":", 1)[1])
    zenoh_port = int(args[args.index("--zenoh-connect") + 1].rsplit(":", 1)[1])
    # The sockets we expect are there (so the check below looks at the real thing) ...
    assert any(s.proto == "udp" and s.local_port == mav_port and s.local_ip == "127.0.0.1" for s in gcs_socks)
    assert any(s.proto == "tcp" and s.listening and s.local_port == zenoh_port for s in plant_socks)
    assert any(s.proto.startswith("udp") and s.local_port != 0 for s in plant_socks), "the plant's MAVLink socket"
    # ... and none of them, nor any other, takes traffic from another interface.
    assert _exposed(gcs_socks) == [], f"gcs fly listens beyond loopback: {_exposed(gcs_socks)}"
    assert _exposed(plant_socks) == [], f"the plant listens beyond loopback: {_exposed(plant_socks)}"
    # Connections only to loopback peers, too.
    for s in gcs_socks + plant_socks:
        if s.proto.startswith("tcp") and s.state != "0A":
            assert s.remote_ip in LOOPBACK | {"0.0.0.0", "::"}, s
