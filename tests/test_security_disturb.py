"""``gcs disturb`` end to end against a SITL flight: it targets the plant's physics by default; adding a
disturbance to the commands a vehicle receives needs ``--target command`` and is refused unless the
flight was started with ``--allow-command-disturb``. Asserted from the CLI's exit and words, the
flight's recording and the plant's truth.csv. (tests/test_disturb_flight.py covers the pieces.)"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import free_tcp_port
from tests.test_flight_failsafes import Flying, flying  # noqa: F401  (fixture)
from tests.test_fly_e2e import events, read_samples, read_truth


def _disturb(*args: str) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([sys.executable, "-m", "gcs", "disturb", *args], capture_output=True, text=True,
                          timeout=60, stdin=subprocess.DEVNULL, env={**os.environ, "COLUMNS": "300"})
    return subprocess.CompletedProcess(proc.args, proc.returncode, " ".join(proc.stdout.split()),
                                       " ".join(proc.stderr.split()))


@pytest.mark.e2e
@pytest.mark.parametrize("allowed", [False, True], ids=["not-allowed", "allowed"])
def test_command_disturbances_need_the_flights_consent(tmp_path: Path, flying: list[Flying],  # noqa: F811
                                                       allowed: bool) -> None:
    cmd_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    rec = tmp_path / "rec"
    f = Flying(rec, "--sim", "--lockstep", "--traj", "hover", "--duration", "25", "--disturb-endpoint", cmd_ep,
               *(["--allow-command-disturb"] if allowed else []))
    flying.append(f)
    f.wait_event("approach -> track", 120.0)
    args = [str(a) for a in f.proc.args]  # type: ignore[union-attr]
    plant_ep = args[args.index("--zenoh-connect") + 1]

    # The default target is the plant: a kick of the SITL's physics, acknowledged with its sim time.
    to_plant = _disturb("impulse", "--axis", "x", "--value", "0.3", "--zenoh-connect", plant_ep)
    assert to_plant.returncode == 0, to_plant.stderr
    assert "acknowledged: impulse applied at sim time" in to_plant.stdout and "[plant]" in to_plant.stdout

    to_commands = _disturb("impulse", "--axis", "z", "--value", "-0.4", "--target", "command",
                           "--zenoh-connect", cmd_ep)
    if allowed:
        assert to_commands.returncode == 0, to_commands.stderr
        assert "[command]" in to_commands.stdout
    else:
        assert to_commands.returncode != 0
        assert "refused" in to_commands.stderr and "--allow-command-disturb" in to_commands.stderr
        assert "Traceback" not in to_commands.stderr
    assert f.finish(120.0) == 0, f.stderr

    texts = [e["text"] for e in events(rec)]
    assert any("applied by the plant" in t for t in texts), texts
    s = read_samples(rec / "samples.parquet")
    truth = read_truth(rec / "truth.csv")
    track = s["phase"] == "track"
    # The plant's kick shows in the truth (east, +x) whether or not command disturbances are allowed.
    assert float(np.max(truth["vx"][truth["t"] > float(s["time_s"][track].min())])) > 0.2
    if "disturbance" in s:
        heard = [str(v) for v in s["disturbance"] if isinstance(v, str) and v]
        assert any("impulse" in h for h in heard)
    # Without consent the commands carry no offset: never a vertical kick beyond what the laws ask.
    if not allowed:
        raw = s["u_raw_z"][track & (s["output"] == "control")]
        sent = s["u_z"][track & (s["output"] == "control")]
        assert np.allclose(sent, np.clip(raw, -0.7, 0.7), atol=1e-9)
