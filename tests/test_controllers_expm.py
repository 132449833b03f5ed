"""The numpy-only matrix exponential and the first-order-hold discretisation, against an 80-digit
mpmath oracle and scipy."""

from __future__ import annotations

import mpmath
import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import quad_vec

from controllers.discretise import FohDiscretiser
from controllers.expm import expm
from controllers.hod import hod_gains


@pytest.mark.parametrize("scale", [0.0, 1e-6, 0.1, 1.0, 5.0, 30.0, 300.0])
def test_expm_matches_the_exact_exponential(scale: float) -> None:
    """Within 1e-12 (relative to the largest entry) of exp(a) computed with 80 significant digits.

    The oracle is mpmath rather than scipy: at scale 300 the entries reach 1e227 and two double
    precision implementations each within 1e-12 of the truth differ from each other by more."""
    rng = np.random.default_rng(int(scale * 1000) + 1)
    mpmath.mp.dps = 80
    for n in (1, 2, 5, 9):
        a = scale * rng.standard_normal((n, n))
        exact = np.array(mpmath.expm(mpmath.matrix(a.tolist())).tolist(), dtype=np.float64)
        got = expm(a)
        assert np.abs(got - exact).max() <= 1e-12 * max(1.0, np.abs(exact).max()), (n, scale)
        # and scipy agrees on the well-conditioned ones
        if scale <= 30.0:
            ref = scipy.linalg.expm(a)
            assert np.abs(got - ref).max() <= 1e-12 * max(1.0, np.abs(ref).max()), (n, scale)


def test_expm_of_known_matrices() -> None:
    np.testing.assert_allclose(expm(np.zeros((3, 3))), np.eye(3), atol=0)
    rot = expm(np.array([[0.0, -np.pi / 2], [np.pi / 2, 0.0]]))
    np.testing.assert_allclose(rot, [[0.0, -1.0], [1.0, 0.0]], atol=1e-15)
    # a Jordan block: exp([[l, 1], [0, l]] t) = e^{lt} [[1, t], [0, 1]]
    np.testing.assert_allclose(
        expm(np.array([[-2.0, 1.0], [0.0, -2.0]]) * 3.0), np.exp(-6.0) * np.array([[1.0, 3.0], [0.0, 1.0]])
    )


def test_expm_refuses_bad_input() -> None:
    with pytest.raises(ValueError, match="square"):
        expm(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="finite"):
        expm(np.array([[np.nan]]))


def test_foh_matrices_are_the_exact_integrals() -> None:
    """Ad = e^{Ah}, Bd1 = ∫ e^{A(h-τ)} B τ/h dτ, Bd0 + Bd1 = ∫ e^{Aτ} B dτ, by adaptive quadrature."""
    a_mat = np.diag(np.ones(4), 1)
    gains = hod_gains(30.0)  # the stiffest HOD of the paper's range, original coordinates
    a_mat[:, 0] -= gains
    b_mat = gains[:, None]
    h = 1.0 / 120.0
    ad, bd0, bd1 = FohDiscretiser(a_mat, b_mat).matrices(h)
    np.testing.assert_allclose(ad, scipy.linalg.expm(a_mat * h), rtol=1e-9, atol=1e-9 * np.abs(ad).max())
    g1, _ = quad_vec(
        lambda tau: scipy.linalg.expm(a_mat * (h - tau)) @ b_mat * (tau / h), 0.0, h, epsrel=1e-10
    )
    g0, _ = quad_vec(lambda tau: scipy.linalg.expm(a_mat * tau) @ b_mat, 0.0, h, epsrel=1e-10)
    np.testing.assert_allclose(bd1, g1, rtol=1e-7, atol=1e-10 * np.abs(g1).max())
    np.testing.assert_allclose(bd0 + bd1, g0, rtol=1e-7, atol=1e-10 * np.abs(g0).max())


def test_foh_is_exact_for_a_ramp() -> None:
    """For an input that really is linear, one FOH step equals the continuous solution."""
    a_mat = np.array([[0.0, 1.0], [-4.0, -0.4]])
    b_mat = np.array([[0.0], [1.0]])
    disc = FohDiscretiser(a_mat, b_mat)
    h = 0.37
    ad, bd0, bd1 = disc.matrices(h)
    x0 = np.array([0.3, -0.2])
    u0, u1 = 1.0, 2.5
    x1 = ad @ x0 + bd0[:, 0] * u0 + bd1[:, 0] * u1
    # continuous: augment the ramp u(t) = u0 + (u1-u0) t/h as two extra states
    aug = np.zeros((4, 4))
    aug[:2, :2] = a_mat
    aug[:2, 2] = b_mat[:, 0]
    aug[2, 3] = 1.0
    w = scipy.linalg.expm(aug * h) @ np.array([*x0, u0, (u1 - u0) / h])
    np.testing.assert_allclose(x1, w[:2], rtol=1e-13, atol=1e-14)


def test_cache_is_keyed_per_step_and_bounded() -> None:
    disc = FohDiscretiser(np.array([[-1.0]]), np.array([[1.0]]), cache_size=4)
    first = disc.matrices(0.01)
    assert disc.matrices(0.01) is first  # a hit returns the cached arrays
    assert disc.matrices(0.01 + 1e-14) is first  # round(dt, 12) is the key
    for k in range(10):
        disc.matrices(0.02 + k * 1e-3)
    assert disc.cached_steps == 4
    assert disc.matrices(0.01) is not first  # evicted (least recently used)
    with pytest.raises(ValueError):
        first[0][0, 0] = 1.0  # shared arrays are read-only


def test_step_caches_drop_the_least_recently_used() -> None:
    """The discretiser, the HOD's float steps and the batched laws' caches keep a step length that is
    used again, and drop the one used longest ago."""
    from controllers.batch import _CACHE_SIZE, _LruCache
    from controllers.hod import _FloatSteps

    disc = FohDiscretiser(np.array([[-1.0]]), np.array([[1.0]]), cache_size=3)
    steps = _FloatSteps(FohDiscretiser(np.array([[-1.0]]), np.array([[1.0]])), "foh", cache_size=3)
    for get in (disc.matrices, steps.get):
        a, b = get(0.01), get(0.02)
        get(0.03)
        assert get(0.01) is a  # a hit: 0.01 is now the most recently used
        get(0.04)  # full: drops 0.02, the least recently used
        assert get(0.01) is a and get(0.02) is not b
    cache = _LruCache()
    for k in range(_CACHE_SIZE):
        cache.put(float(k), str(k))
    assert cache.get(0.0) == "0"
    cache.put(-1.0, "new")
    assert cache.get(0.0) == "0" and cache.get(1.0) is None and cache.get(-1.0) == "new"
