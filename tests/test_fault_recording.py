"""The disk fills up under a flight: the flight still flies safely (asserted from the plant's
truth.csv), what was written stays readable, and the operator is told.

"Disk full" is made with RLIMIT_FSIZE on the ground station only (``preexec_fn``): every write that
would grow a file past the limit fails with EFBIG (Python ignores SIGXFSZ), as ENOSPC would. A
read-only folder does not work here (the suite runs as root, which writes anyway) and a tiny
tmpfs needs mount privileges; the limit is per process, so the plant runs as its own process with
its truth log unaffected. (``gcs fly`` killed with SIGKILL: tests/test_fault_setpoints.py.)"""

from __future__ import annotations

import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from tests.test_fault_tools import PlantProc, plants  # noqa: F401  (fixture)
from tests.test_fly_e2e import read_truth

FILE_LIMIT_BYTES = 96 * 1024  # samples.parquet passes this within a few seconds of flight


def _limit_file_size() -> None:  # pragma: no cover - runs in the child between fork and exec
    resource.setrlimit(resource.RLIMIT_FSIZE, (FILE_LIMIT_BYTES, FILE_LIMIT_BYTES))


def _fly_on_a_full_disk(tmp_path: Path, plants: list[PlantProc]) -> tuple[subprocess.CompletedProcess[str],  # noqa: F811
                                                                           Path, Path]:
    plant = PlantProc(tmp_path, {"lockstep": True})
    plants.append(plant)
    rec = tmp_path / "rec"
    cmd = [sys.executable, "-m", "gcs", "fly", "--mavlink", plant.gcs_mavlink, "--zenoh-connect", plant.zenoh_endpoint,
           "--loop-mode", "lockstep", "--viewer", "none", "--record", str(rec), "--quiet", "--traj", "hover",
           "--duration", "8"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, stdin=subprocess.DEVNULL,
                          preexec_fn=_limit_file_size)
    plant.stop()
    return subprocess.CompletedProcess(proc.args, proc.returncode, " ".join(proc.stdout.split()),
                                       " ".join(proc.stderr.split())), rec, plant.truth


@pytest.mark.e2e
def test_a_full_disk_does_not_stop_the_flight(tmp_path: Path, plants: list[PlantProc]) -> None:  # noqa: F811
    proc, rec, truth_path = _fly_on_a_full_disk(tmp_path, plants)
    assert "Traceback" not in proc.stderr
    assert proc.returncode == 0, proc.stderr
    truth = read_truth(truth_path)
    flying = truth["z"] > 0.9
    assert flying.sum() > 8 * 120, "the flight did not fly its hover"
    w = (truth["t"] > truth["t"][flying][0] + 8.0) & flying
    assert float(np.max(np.hypot(truth["x"][w], truth["y"][w]))) < 0.03
    assert truth["landed"][-1] == 1.0 and truth["armed"][-1] == 0.0
    # What was written before the disk filled is whole: samples.parquet is the last complete rewrite.
    table = pq.read_table(rec / "samples.parquet")
    assert 0 < table.num_rows < int(flying.sum())
    assert (rec / "samples.parquet").stat().st_size <= FILE_LIMIT_BYTES


@pytest.mark.e2e
def test_a_full_disk_is_shown_to_the_operator(tmp_path: Path, plants: list[PlantProc]) -> None:  # noqa: F811
    proc, _, _ = _fly_on_a_full_disk(tmp_path, plants)
    # Even with --quiet (no event log): the summary says the recording is incomplete and why.
    said = (proc.stdout + " " + proc.stderr).lower()
    assert "recording" in said and "error" in said, said
    assert "samples.parquet" in said and ("file too large" in said or "no space" in said), said
