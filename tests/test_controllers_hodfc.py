"""HODFC (eqs. 16-25): the law as written, its exact control filter, gains from poles, natural anti-windup."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers import HOD, HODFC, ControllerParamError, gains_from_poles, make_law
from controllers.defaults import PAPER_HODFC, PAPER_X_POLE_SCALE, PAPER_X_POLES

H = 1.0 / 120.0


def test_table1_is_the_default() -> None:
    expected = {
        "yaw": ((0.07, 0.12, 0.0), 5.0, 30.0),
        "z": ((0.1, 0.2, 0.0), 7.0, 15.0),
        "x": ((0.01, 0.07, 0.05), 5.0, 25.0),
        "y": ((0.01, 0.07, 0.05), 5.0, 25.0),
    }
    for ch, (k, a, lam) in expected.items():
        assert PAPER_HODFC[ch] == {"k": k, "a": a, "lam": lam}
        law = make_law("hodfc", ch)
        assert isinstance(law, HODFC)
        assert law.k == k and law.lam == lam and law.hods[0].a == a and law.hods[1].a == a


def test_gains_from_the_papers_x_poles_reproduce_table1() -> None:
    k2, k1 = gains_from_poles(PAPER_X_POLES, PAPER_X_POLE_SCALE)
    assert (round(k2, 2), round(k1, 2)) == (0.01, 0.07)  # Table 1 x: [0.01, 0.07, 0.05]
    assert k1 == pytest.approx(0.05 * (1.2358 + 0.1615))
    assert k2 == pytest.approx(0.05 * 1.2358 * 0.1615)
    law = make_law("hodfc", "x", {"poles": list(PAPER_X_POLES), "scale": PAPER_X_POLE_SCALE})
    assert law.params["k"] == pytest.approx([k2, k1, 0.05])  # k3 stays Table 1's
    # a complex pair: Table 1's height gains are s^2 + 0.2 s + 0.1, poles -0.1 +- 0.3j
    assert gains_from_poles([complex(-0.1, 0.3), complex(-0.1, -0.3)]) == pytest.approx((0.1, 0.2))
    law = HODFC.from_poles([-2.0, -3.0], a=5.0, lam=20.0, scale=0.1, k3=0.01)
    assert law.k == pytest.approx((0.6, 0.5, 0.01))


def test_command_is_kbar_times_hod_errors_plus_filtered_applied_command() -> None:
    """eq. (25) against an independent evaluation with two bare HODs and the exact filter."""
    law = HODFC((0.1, 0.2, 0.05), a=7.0, lam=15.0)
    hr, hm = HOD(7.0), HOD(7.0)
    law.reset(1.0, 0.0)
    hr.reset(1.0)
    hm.reset(0.0)
    rng = np.random.default_rng(5)
    u_hat = 0.0
    u_applied = 0.0
    for k in range(1, 400):
        dt = H * (1.0 + 0.2 * (rng.random() - 0.5))
        r = 1.0 + 0.2 * math.sin(0.5 * k * H)
        y = 0.9 * math.sin(0.3 * k * H)
        u_hat = math.exp(-15.0 * dt) * u_hat + (1.0 - math.exp(-15.0 * dt)) * u_applied
        e = hr.update(r, dt) - hm.update(y, dt)
        expected = 0.1 * e[0] + 0.2 * e[1] + 0.05 * e[2] + u_hat
        u = law.update(r, y, dt)
        assert u == pytest.approx(expected, rel=1e-12, abs=1e-14)
        u_applied = max(min(u, 0.3), -0.3) if k % 3 else u  # sometimes limited, sometimes not
        if k % 3:
            law.applied(u_applied)


def test_control_filter_is_the_exact_first_order_lag() -> None:
    """With zero error the command is û, which follows the held applied command as 1 - e^{-λ t}."""
    law = HODFC((0.1, 0.2, 0.0), a=7.0, lam=15.0)
    law.reset(0.0, 0.0)
    law.applied(1.0)
    t = 0.0
    for dt in [H, H, 2 * H, 0.5 * H, 0.1, H]:
        u = law.update(0.0, 0.0, dt)
        law.applied(1.0)
        t += dt
        assert u == pytest.approx(1.0 - math.exp(-15.0 * t), rel=1e-13)
        assert law.diagnostics["u_hat"] == u


def test_reset_u0_is_bumpless() -> None:
    law = make_law("hodfc", "z")
    law.reset(1.0, 1.0, u0=0.2)
    assert law.update(1.0, 1.0, H) == pytest.approx(0.2)


@pytest.mark.parametrize(
    ("k", "message"),
    [
        (
            (0.1, -0.2, 0.0),
            "hodfc.k = [0.1, -0.2, 0]: k1 (the second entry) must be > 0 so that the closed-loop polynomial is Hurwitz",
        ),
        ((0.1, 0.0, 0.0), "hodfc.k = [0.1, 0, 0]: k1 (the second entry) must be > 0"),
        ((0.0, 0.2, 0.0), "hodfc.k = [0, 0.2, 0]: k2 (the first entry) must be > 0"),
        ((0.1, 0.2, -0.01), "hodfc.k = [0.1, 0.2, -0.01]: k3 (the third entry) must be >= 0"),
        ((0.1, 0.2), "hodfc.k = [0.1, 0.2]: must be a list of 3 finite numbers"),
    ],
)
def test_non_hurwitz_gains_are_refused(k: tuple[float, ...], message: str) -> None:
    with pytest.raises(ControllerParamError) as info:
        HODFC(k, a=5.0, lam=20.0)
    assert str(info.value).startswith(message)


def test_pole_parameters_are_checked() -> None:
    with pytest.raises(
        ControllerParamError, match=r"hodfc.poles = \[0.5, -1\]: must have negative real parts"
    ):
        gains_from_poles([0.5, -1.0])
    with pytest.raises(ControllerParamError, match="complex-conjugate pair"):
        gains_from_poles([complex(-1, 1), complex(-1, 2)])
    with pytest.raises(ControllerParamError, match="give either k or poles"):
        make_law("hodfc", "z", {"poles": [-1, -2], "k": [0.1, 0.2, 0]})
    with pytest.raises(ControllerParamError, match="hodfc.scale = 0.05: is only used together with poles"):
        make_law("hodfc", "z", {"scale": 0.05})
    with pytest.raises(ControllerParamError, match=r"hodfc.scale = -1: must be in \(0, 1000\]"):
        make_law("hodfc", "z", {"poles": [-1, -2], "scale": -1})
