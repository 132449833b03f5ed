"""Bad configuration and command lines are refused before anything flies, in one sentence naming the
key, the value and what is allowed: unknown keys, out-of-range limits and gains, unstable HOD /
HODFC choices (a <= 0, non-Hurwitz gains, right-half-plane poles), bad plant ([sim]) settings.
Plus a property: any value at any key is either accepted or refused with such a sentence, never a
traceback. (tests/test_gcs_config.py covers the loader itself.)"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.core.config import ConfigError, load_config

REFUSED: list[tuple[dict[str, Any], list[str]]] = [
    ({"bogus": 1}, ["unknown key 'bogus'", "known: vehicle"]),
    ({"limits.max_speed": 1.0}, ["unknown key 'limits.max_speed'", "max_xy_speed_mps"]),
    ({"gains.z.bogus": 1}, ["unknown key 'gains.z.bogus'", "known: a,"]),
    ({"limits.max_xy_speed_mps": 50.0}, ["limits.max_xy_speed_mps = 50.0", "<= 20.0"]),
    ({"limits.max_yaw_rate_radps": -1.0}, ["limits.max_yaw_rate_radps = -1.0", "> 0.0"]),
    ({"loop.rate_hz": 5.0}, ["loop.rate_hz = 5.0", ">= 20.0", "<= 500.0"]),
    # HOD: the differentiator's zero must be in the left half plane (a > 0).
    ({"gains.z.a": 0.0}, ["gains.z.a = 0.0", "(0, 100]"]),
    ({"gains.yaw.a": -5.0}, ["gains.yaw.a = -5.0", "(0, 100]"]),
    # HODFC: s^2 + k1 s + k2 must be Hurwitz.
    ({"gains.z.k": [0.1, -0.2, 0.0]}, ["gains.z.k = [0.1, -0.2, 0.0]", "k1", "Hurwitz"]),
    ({"gains.x.k": [0.0, 0.07, 0.05]}, ["gains.x.k = [0.0, 0.07, 0.05]", "k2", "Hurwitz"]),
    ({"gains.x.k": [0.01, 0.07, -0.05]}, ["gains.x.k", "k3", ">= 0"]),
    ({"gains.y.poles": [0.5, -1.0]}, ["gains.y.poles = [0.5, -1.0]", "negative real parts"]),
    ({"gains.z.lam": -3.0}, ["gains.z.lam = -3.0", "(0, 1000]"]),
    ({"controller": "pid", "gains.z.kp": -1.0}, ["gains.z.kp = -1.0", "[0, 1000]"]),
    ({"controller": "adrc", "gains.z.b0": 0.0}, ["gains.z.b0 = 0.0", "(0, 1000]"]),
    ({"failsafe.hold_after_s": 2.0, "failsafe.land_after_s": 1.0}, ["failsafe.land_after_s = 1.0", "> hold_after_s"]),
    ({"geofence.min_enu_m": [3.0, -3.0, 0.0]}, ["geofence.min_enu_m[0] = 3.0", "< max_enu_m[0]"]),
    ({"fusion.quat_norm_tol": 1.5}, ["fusion.quat_norm_tol = 1.5", "< 1.0"]),
    ({"mavlink.connection": "udp://nowhere"}, ["mavlink.connection = 'udp://nowhere'", "udpin:127.0.0.1:14550"]),
    ({"zenoh.connect": ["tcp/127.0.0.1"]}, ["tcp/127.0.0.1", "HOST:PORT"]),
]


@pytest.mark.parametrize(("overrides", "needles"), REFUSED, ids=[next(iter(o)) for o, _ in REFUSED])
def test_refused_with_key_value_and_range(overrides: dict[str, Any], needles: list[str]) -> None:
    with pytest.raises(ConfigError) as exc:
        load_config(None, overrides)
    text = str(exc.value)
    for needle in needles:
        assert needle in text, f"{needle!r} not in {text!r}"
    assert "Traceback" not in text and "\n" not in text.strip()  # one sentence per problem, one problem here


def _fly(tmp: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "300"}
    proc = subprocess.run([sys.executable, "-m", "gcs", "fly", "--record", str(tmp / "rec"), "--quiet", *args],
                          capture_output=True, text=True, timeout=120, env=env, stdin=subprocess.DEVNULL)
    return subprocess.CompletedProcess(proc.args, proc.returncode, proc.stdout, " ".join(proc.stderr.split()))


@pytest.mark.parametrize(("toml", "needles"), [
    ("[gains]\nz = { a = -1.0 }\n", ["gains.z.a = -1.0", "(0, 100]"]),
    ("[gains]\nx = { k = [0.01, -0.07, 0.05] }\n", ["gains.x.k", "Hurwitz"]),
    ("[limits]\nmax_z_speed_mps = 99\n", ["limits.max_z_speed_mps = 99", "<= 10.0"]),
    ("[fusion]\nmax_jump = 1\n", ["unknown key 'fusion.max_jump'"]),
    # The plant's table is checked as well, before the plant starts.
    ("[sim]\nbogus = 1\n", ["unknown key 'bogus'"]),
    ("[sim.px4]\ncom_of_loss_t_s = -1\n", ["px4.com_of_loss_t_s = -1"]),
])
def test_gcs_fly_refuses_a_bad_config_before_anything_starts(tmp_path: Path, toml: str, needles: list[str]) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text(toml)
    proc = _fly(tmp_path, "--sim", "--lockstep", "--config", str(cfg), "--traj", "hover")
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("error: ") and "Traceback" not in proc.stderr
    for needle in needles:
        assert needle in proc.stderr, f"{needle!r} not in {proc.stderr!r}"
    assert not (tmp_path / "rec").exists(), "a recording was started for a refused config"


def test_gcs_fly_refuses_bad_options(tmp_path: Path) -> None:
    proc = _fly(tmp_path, "--traj", "hover", "--duration", "-3")
    assert proc.returncode == 2 and "trajectory.duration_s = -3.0" in proc.stderr and "> 0" in proc.stderr
    proc = _fly(tmp_path, "--traj", "circle", "--traj-param", "radius_m=-1")
    assert proc.returncode == 2 and "radius_m" in proc.stderr and "Traceback" not in proc.stderr
    proc = _fly(tmp_path, "--traj", "hover", "--zenoh-connect", "tcp/0.0.0.0")
    assert proc.returncode == 2 and "HOST:PORT" in proc.stderr


_KEYS = ["limits.max_xy_speed_mps", "limits.max_z_speed_mps", "loop.rate_hz", "fusion.max_jump_m",
         "fusion.stale_after_s", "failsafe.hold_after_s", "failsafe.land_after_s", "gains.z.a", "gains.z.lam",
         "gains.x.k", "gains.yaw.k", "gains.y.poles", "flight.takeoff_height_m", "geofence.max_enu_m",
         "mavlink.command_retries", "trajectory.duration_s", "controller", "vehicle"]
_VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6), st.text(max_size=8),
                    st.booleans(), st.lists(st.floats(allow_nan=True), max_size=4), st.none())


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(_KEYS), _VALUES)
def test_any_value_is_accepted_or_refused_in_words(key: str, value: Any) -> None:
    try:
        cfg = load_config(None, {key: value})
    except ConfigError as exc:
        assert exc.problems and all(p.startswith("config: ") for p in exc.problems)
        return
    # Accepted: then every number in the configuration is finite.
    def numbers(v: Any) -> list[float]:
        if isinstance(v, dict):
            return [x for item in v.values() for x in numbers(item)]
        if isinstance(v, list):
            return [x for item in v for x in numbers(item)]
        return [float(v)] if isinstance(v, int | float) and not isinstance(v, bool) else []

    assert all(math.isfinite(x) for x in numbers(cfg.resolved_dict())), (key, value)
