"""gcs disturb against real Zenoh sessions: acknowledged, refused, and nobody listening."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator

import pytest

from gcs.cli.disturb import DisturbError, NoAnswer, Target, send_disturbance
from gcs.wire import simproto
from gcs.wire.zenoh_conf import as_options, open_session
from tests.helpers import free_tcp_port


@pytest.fixture
def receiver() -> Iterator[tuple[str, list[simproto.Disturbance], list[bool]]]:
    """A Zenoh peer listening on a free port with a queryable on sim/drone1/disturb.

    It answers like the plant does: validates the request and acknowledges, or refuses.
    ``refuse`` is a one-element list the test flips to make it refuse.
    """
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = open_session(as_options(listen=[ep]))
    seen: list[simproto.Disturbance] = []
    refuse = [False]

    def on_query(query: object) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""  # type: ignore[attr-defined]
        if refuse[0]:
            query.reply(query.key_expr, simproto.nack_json("vehicle not flying"))  # type: ignore[attr-defined]
            return
        dist = simproto.Disturbance.from_json(payload)
        seen.append(dist)
        query.reply(query.key_expr, simproto.ack_json(dist, sim_time_s=12.5, step=1500))  # type: ignore[attr-defined]

    queryable = session.declare_queryable(simproto.disturb_key("drone1"), on_query)
    try:
        yield ep, seen, refuse
    finally:
        queryable.undeclare()
        session.close()


def test_acknowledged_with_sim_time(receiver: tuple[str, list[simproto.Disturbance], list[bool]]) -> None:
    ep, seen, _ = receiver
    ack = send_disturbance(simproto.Disturbance(kind="impulse", axis="z", value=-0.4), connect=[ep], timeout_s=10)
    assert ack["ok"] is True and ack["sim_time_s"] == 12.5 and ack["step"] == 1500
    assert len(seen) == 1 and seen[0].axis == "z" and seen[0].value == -0.4


def test_refusal_is_reported_in_words(receiver: tuple[str, list[simproto.Disturbance], list[bool]]) -> None:
    ep, _, refuse = receiver
    refuse[0] = True
    with pytest.raises(DisturbError, match="vehicle not flying"):
        send_disturbance(simproto.Disturbance(kind="clear"), connect=[ep], timeout_s=10)


def test_nobody_listening_fails_within_deadline() -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with pytest.raises(NoAnswer, match="nothing answered on sim/drone1/disturb"):
        send_disturbance(simproto.Disturbance(kind="clear"), connect=[ep], timeout_s=0.5)


def test_command_target_uses_the_ground_station_key() -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with pytest.raises(NoAnswer, match="gcs/drone1/disturb"):
        send_disturbance(simproto.Disturbance(kind="clear"), connect=[ep], target=Target.command, timeout_s=0.3)


def test_invalid_request_is_refused_before_sending() -> None:
    with pytest.raises(simproto.DisturbanceError, match="axis"):
        send_disturbance(simproto.Disturbance(kind="impulse", axis="w", value=1.0), timeout_s=0.3)


def test_cli_no_plant_clear_sentence_and_nonzero_exit() -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = subprocess.run(
        [sys.executable, "-m", "gcs", "disturb", "impulse", "--axis", "z", "--value", "-0.4",
         "--zenoh-connect", ep, "--timeout", "0.5"],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 4  # as `gcs disturb --help` says
    assert "nothing answered" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_cli_acknowledged(receiver: tuple[str, list[simproto.Disturbance], list[bool]]) -> None:
    ep, seen, _ = receiver
    proc = subprocess.run(
        [sys.executable, "-m", "gcs", "disturb", "wind", "--speed", "2", "--direction", "90",
         "--turbulence", "light", "--duration", "5", "--zenoh-connect", ep, "--timeout", "15"],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert "applied at sim time 12.500 s" in proc.stdout
    assert seen and seen[0].kind == "wind" and seen[0].turbulence == "light" and seen[0].direction_deg == 90
