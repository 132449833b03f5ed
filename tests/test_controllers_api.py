"""The shared ChannelLaw interface: make_law, parameter validation, refused inputs, yaw wrapping."""

from __future__ import annotations

import math
import subprocess
import sys
from typing import Any

import pytest

import controllers
from controllers import (
    ADRC,
    CHANNELS,
    HOD,
    HODFC,
    PID,
    ChannelLaw,
    ControllerInputError,
    ControllerParamError,
    InvalidTimeStep,
    NonFiniteInput,
    make_law,
    metrics,
    wrap_pi,
)
from controllers.defaults import DEFAULT_ADRC, PAPER_HODFC, PAPER_PID

H = 1.0 / 120.0
LAWS = ("hodfc", "pid", "adrc")
ALL = [(name, ch) for name in LAWS for ch in CHANNELS]


def test_public_api_names() -> None:
    assert CHANNELS == ("z", "yaw", "x", "y")
    for cls in (HODFC, PID, ADRC):
        assert issubclass(cls, ChannelLaw)
    assert callable(metrics.mae) and callable(HOD)
    assert issubclass(ControllerParamError, ValueError)
    assert issubclass(NonFiniteInput, ValueError) and issubclass(InvalidTimeStep, ControllerInputError)


@pytest.mark.parametrize(("name", "channel"), ALL)
def test_make_law_builds_every_law_for_every_channel(name: str, channel: str) -> None:
    law = make_law(name, channel)
    assert isinstance(law, ChannelLaw)
    assert law.name == name and law.channel == channel
    assert law.wrap_error is (channel == "yaw")
    # params round-trip: rebuilding from law.params gives the same parameters
    again = make_law(name, channel, law.params)
    assert again.params == law.params
    law.reset(0.0, 0.0)
    for k in range(1, 200):
        u = law.update(0.5, 0.4 * math.sin(k * H), H)
        assert math.isfinite(u)
    assert all(math.isfinite(v) for v in law.diagnostics.values())


def test_overrides_replace_defaults() -> None:
    law = make_law("hodfc", "z", {"k": [0.1, 0.2, 0.0], "a": 3, "lam": 20, "u_max": 1.0})
    assert law.params == {
        "k": [0.1, 0.2, 0.0],
        "a": 3.0,
        "lam": 20.0,
        "kff": 0.0,
        "tff_s": 0.0,
        "anti_windup": "filter",
        "order": 5,
        "beta": 100.0,
        "u_min": None,
        "u_max": 1.0,
    }
    assert make_law("pid", "x", {"kp": 1.5}).params["kp"] == 1.5
    assert make_law("adrc", "yaw", {"omega_c": 2.0, "b0": 0.8}).params["b0"] == 0.8
    assert make_law("pid", "z", {}).params["ki"] == 0.2


@pytest.mark.parametrize(
    ("name", "overrides", "message"),
    [
        ("hodfc", {"a": -1}, "hodfc.a = -1: must be in (0, 100] (the paper uses 2..30)"),
        ("hodfc", {"lam": 0}, "hodfc.lam = 0: must be in (0, 1000] (the paper uses 5..50)"),
        ("hodfc", {"a": "7"}, "hodfc.a = '7': must be a number in (0, 100] (the paper uses 2..30)"),
        ("hodfc", {"a": True}, "hodfc.a = True: must be a number in (0, 100]"),
        ("pid", {"u_min": "low"}, "pid.u_min = 'low': must be a finite number (or None for no limit)"),
        ("hodfc", {"order": 2.5}, "hodfc.order = 2.5: must be an integer in [3, 10]"),
        ("hodfc", {"alpha": 1}, "hodfc: unknown parameter 'alpha'; allowed: "),
        ("hodfc", {"k": [0.1, -0.2, 0]}, "hodfc.k = [0.1, -0.2, 0]: k1 (the second entry) must be > 0"),
        ("pid", {"kp": -1}, "pid.kp = -1: must be in [0, 1000] (Table 2 uses 0.8..2)"),
        ("pid", {"kp": 0, "ki": 0, "kd": 0}, "pid.kp = 0: at least one of kp, ki, kd must be > 0"),
        ("pid", {"tf_s": 0}, "pid.tf_s = 0: must be in (0, 10]"),
        ("pid", {"d_weight": 2}, "pid.d_weight = 2: must be in [0, 1]"),
        ("pid", {"u_min": 1, "u_max": 0.5}, "pid.u_min = 1: must be < u_max = 0.5"),
        ("pid", {"u_max": math.inf}, "pid.u_max = inf: must be a finite number (or None for no limit)"),
        ("pid", {"Kp": 1, "kj": 2}, "pid: unknown parameters 'Kp', 'kj'; allowed: "),
        ("adrc", {"omega_o": 0}, "adrc.omega_o = 0: must be in (0, 1000]"),
        ("adrc", {"b0": -1}, "adrc.b0 = -1: must be in (0, 1000]"),
        ("adrc", {"kff": 1.5}, "adrc.kff = 1.5: must be in [0, 1]"),
    ],
)
def test_bad_parameters_name_key_value_and_range(name: str, overrides: dict[str, Any], message: str) -> None:
    with pytest.raises(ControllerParamError) as info:
        make_law(name, "z", overrides)
    assert str(info.value).startswith(message), str(info.value)


def test_bad_law_or_channel() -> None:
    with pytest.raises(ControllerParamError, match="law = 'lqr': must be one of 'hodfc', 'pid', 'adrc'"):
        make_law("lqr", "z")
    with pytest.raises(
        ControllerParamError, match="pid.channel = 'roll': must be one of 'z', 'yaw', 'x', 'y'"
    ):
        make_law("pid", "roll")


def test_defaults_are_read_only() -> None:
    for table in (PAPER_HODFC, PAPER_PID, DEFAULT_ADRC):
        assert tuple(table) == CHANNELS
        with pytest.raises(TypeError):
            table["z"]["a"] = 1.0  # type: ignore[index]


@pytest.mark.parametrize("name", LAWS)
def test_refused_inputs_leave_the_law_untouched(name: str) -> None:
    """Bad samples are refused with a named error; the law then continues exactly as a twin that never saw them."""
    law, twin = make_law(name, "x"), make_law(name, "x")
    for each in (law, twin):
        each.reset(0.0, 0.0)
    for k in range(1, 120):
        r, y = 0.3 * math.sin(0.4 * k * H), 0.25 * math.sin(0.4 * k * H - 0.1)
        if k == 60:
            for bad in [(math.nan, y, H), (r, math.inf, H), (r, y, math.nan)]:
                with pytest.raises(NonFiniteInput):
                    law.update(*bad)
            for dt in (0.0, -H):
                with pytest.raises(InvalidTimeStep):
                    law.update(r, y, dt)
            with pytest.raises(ControllerInputError, match="within"):
                law.update(1e9, y, H)
            with pytest.raises(NonFiniteInput):
                law.applied(math.nan)
        u1, u2 = law.update(r, y, H), twin.update(r, y, H)
        assert u1 == u2
        u_sent = max(min(u1, 0.05), -0.05)
        law.applied(u_sent)
        twin.applied(u_sent)


@pytest.mark.parametrize("name", LAWS)
def test_yaw_error_is_wrapped(name: str) -> None:
    """Reference +3.1 rad, measurement -3.1 rad: 0.083 rad apart across +-pi, not 6.2."""
    yaw = make_law(name, "yaw")
    z = make_law(name, "z", yaw.params)  # same parameters, no wrapping
    yaw.reset(3.1, -3.1)
    z.reset(3.1 - 2.0 * math.pi, -3.1)  # the same geometry without wrapping
    for _ in range(30):
        u_yaw = yaw.update(3.1, -3.1, H)
        u_same = z.update(3.1 - 2.0 * math.pi, -3.1, H)
        assert u_yaw == pytest.approx(u_same, rel=1e-9, abs=1e-12)
    assert u_yaw < 0.0  # turn the short way: from -3.1 down through -pi to +3.1
    assert abs(u_yaw) < 0.5


@pytest.mark.parametrize("name", LAWS)
def test_yaw_crossing_pi_is_seamless(name: str) -> None:
    """Reference and vehicle turning through +-pi: the yaw law fed wrapped angles commands
    exactly what the same law without wrapping commands when fed the continuous angles."""
    yaw = make_law(name, "yaw")
    flat = make_law(name, "z", yaw.params)
    yaw.reset(2.8, 2.7)
    flat.reset(2.8, 2.7)
    for k in range(1, 600):
        ref = 2.8 + 0.5 * k * H
        meas = 2.7 + 0.45 * k * H + 0.01 * math.sin(3.0 * k * H)
        u_yaw = yaw.update(wrap_pi(ref), wrap_pi(meas), H)
        u_flat = flat.update(ref, meas, H)
        assert u_yaw == pytest.approx(u_flat, rel=1e-9, abs=1e-9), k
    assert wrap_pi(ref) < 0.0 and wrap_pi(meas) < 0.0  # both did wrap


def test_wrap_pi_range() -> None:
    assert wrap_pi(math.pi) == pytest.approx(math.pi)
    assert wrap_pi(-math.pi) == pytest.approx(math.pi)
    assert wrap_pi(6.2) == pytest.approx(6.2 - 2 * math.pi)
    assert wrap_pi(0.0) == 0.0
    assert wrap_pi(-3.0 * math.pi / 2) == pytest.approx(math.pi / 2)


def test_controllers_import_nothing_outside_numpy() -> None:
    """Pure numerics: no gcs, no I/O stacks, no scipy (a test-only dependency)."""
    code = (
        "import sys, controllers, controllers.defaults, controllers.metrics;"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('gcs', 'plant_sim', 'scipy', 'zenoh', 'pymavlink', 'rerun', 'socket')];"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == ""
    assert controllers.__all__  # and the package has a public surface
