"""Ownership tokens (gcs.io.ownership.claim_vehicle) on real Zenoh sessions joined by a router in this
process: a second station is refused a vehicle whose token is alive, gets it once the owner lets go
(or its session closes), and a claim never counts its own token."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from gcs.io.ownership import VehicleOwned, claim_vehicle, owner_key
from gcs.wire.zenoh_conf import as_options, open_session
from tests.helpers import free_tcp_port, wait_for


@pytest.fixture
def sessions() -> Iterator[tuple[Any, Any, Any]]:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    opened: list[Any] = []
    try:
        opened.append(open_session(as_options(listen=[ep], mode="router")))
        opened.append(open_session(as_options(connect=[ep], mode="client")))
        opened.append(open_session(as_options(connect=[ep], mode="client")))
        yield opened[0], opened[1], opened[2]
    finally:
        for s in reversed(opened):
            s.close()


def _refused(session: Any, vehicle: str) -> bool:
    try:
        claim_vehicle(session, vehicle, timeout_s=1.0).close()
    except VehicleOwned:
        return True
    return False


def test_a_second_station_is_refused_until_the_owner_lets_go(sessions: tuple[Any, Any, Any]) -> None:
    _, a, b = sessions
    claim = claim_vehicle(a, "drone1")
    assert claim.key == owner_key("drone1", str(a.info.zid()))
    # The token reaches the router in its own time (the query of a later station is what counts).
    wait_for(lambda: _refused(b, "drone1"), 10.0, "drone1's token at the router")
    with pytest.raises(VehicleOwned, match=r"vehicle 'drone1' is already flown by another ground station \(its "
                                           rf"Zenoh liveliness token {claim.key} is alive\): refused before arming"):
        claim_vehicle(b, "drone1")
    # Another vehicle is free; the owner's own token does not refuse the owner a second look.
    claim_vehicle(b, "drone2").close()
    claim.close()
    claim.close()  # idempotent
    wait_for(lambda: not _refused(b, "drone1"), 10.0, "drone1 released")


def test_a_closed_session_releases_its_vehicles(sessions: tuple[Any, Any, Any]) -> None:
    _, a, b = sessions
    held = claim_vehicle(a, "drone7")  # kept: a dropped zenoh token is undeclared
    wait_for(lambda: _refused(b, "drone7"), 10.0, "drone7's token at the router")
    a.close()  # e.g. the station crashed: its tokens go with its session
    wait_for(lambda: not _refused(b, "drone7"), 10.0, "drone7 released by the closed session")
    held.close()  # after its session: nothing left to release, and no error
