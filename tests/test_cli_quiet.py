"""`gcs fly --quiet` prints nothing on stderr for a clean flight: in particular not Rerun's
per-flight warning about flight.rrd being streamed without a footer (on purpose: the footer's
chunk index grows without bound in memory; it is written when the flight closes)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import free_tcp_port, free_udp_port


@pytest.mark.e2e
def test_a_quiet_clean_flight_says_nothing_on_stderr(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "RUST_LOG"}
    cmd = [sys.executable, "-m", "gcs", "fly", "--sim", "--lockstep", "--traj", "hover", "--duration", "1",
           "--quiet", "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}",
           "--zenoh-connect", f"tcp/127.0.0.1:{free_tcp_port()}", "--disturb-endpoint", "none",
           "--record", str(tmp_path / "rec")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, stdin=subprocess.DEVNULL, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip() == "", proc.stderr
    # The footer the streamed file lacked is written at close: the recording is complete.
    assert (tmp_path / "rec" / "flight.rrd").stat().st_size > 0
