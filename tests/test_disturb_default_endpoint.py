"""`gcs disturb --target command` without --zenoh-connect goes to a flight's default command
endpoint (tcp/127.0.0.1:7448, where `gcs fly` listens unless --disturb-endpoint says otherwise),
not the plant's 7447 (the SITL plant, a Zenoh peer, would not forward the query to the flight).
The route itself (CLI -> flight's command endpoint -> refusal or acknowledgement) is flown end to
end in tests/test_security_disturb.py and tests/test_disturb_flight.py on free ports."""

from __future__ import annotations

from gcs.cli.disturb import Target, connect_endpoints
from gcs.io.disturb_zenoh import DEFAULT_COMMAND_ENDPOINT
from gcs.wire.zenoh_conf import DEFAULT_ENDPOINT


def test_each_target_has_its_own_default() -> None:
    assert connect_endpoints(Target.plant, None, None) == [DEFAULT_ENDPOINT]
    assert connect_endpoints(Target.command, None, None) == [DEFAULT_COMMAND_ENDPOINT]
    assert DEFAULT_ENDPOINT != DEFAULT_COMMAND_ENDPOINT


def test_given_endpoints_win_and_listening_alone_connects_nowhere() -> None:
    ep = "tcp/127.0.0.1:17000"
    assert connect_endpoints(Target.command, [ep], None) == [ep]
    assert connect_endpoints(Target.plant, [ep], ["tcp/127.0.0.1:17001"]) == [ep]
    assert connect_endpoints(Target.command, None, ["tcp/127.0.0.1:17001"]) == []
