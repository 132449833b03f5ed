"""The paper's laws stay the paper's: their outputs are pinned bit for bit to recorded ones.

``tests/data/law_golden.npz`` holds inputs and the outputs of the laws with their default parameters
(Tables 1 and 2, the ADRC defaults), written by ``tests/data/make_law_golden.py`` from the paper's
laws without a reference feed-forward. With ``kff = 0`` (the paper's HODFC and PID) a reference
rate given to the laws must change nothing, scalar or batched.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from controllers import CHANNELS, make_law
from controllers.batch import make_batch

GOLDEN = np.load(Path(__file__).parent / "data" / "law_golden.npz")
TICKS = len(GOLDEN["t"])


@pytest.mark.parametrize("name", ["hodfc", "pid", "adrc"])
def test_default_laws_give_the_recorded_outputs_bit_for_bit(name: str) -> None:
    # HODFC and PID (kff = 0) are given the reference rate, which they must ignore; ADRC's default
    # feed-forward uses its own reference HOD when it is not given one.
    with_rate = name != "adrc"
    laws = [make_law(name, ch) for ch in CHANNELS]
    batch = make_batch(name, 2)
    want_s, want_b = GOLDEN[f"{name}_scalar"], GOLDEN[f"{name}_batch"]
    for k in range(TICKS):
        r, m, dt, rate = GOLDEN["ref"][k], GOLDEN["meas"][k], float(GOLDEN["dt"][k]), GOLDEN["ref_rate"][k]
        for j, law in enumerate(laws):
            u = law.update(float(r[j]), float(m[j]), dt, ref_rate=float(rate[j]) if with_rate else None)
            assert u == want_s[k, j] or (math.isnan(u) and math.isnan(want_s[k, j])), (k, CHANNELS[j])
            law.applied(max(-0.35, min(0.35, u)))
        rr = np.stack((r, r + 0.01 * math.sin(k)))
        u_b = batch.update(rr, np.stack((m, m)), dt, ref_rate=np.stack((rate, rate)) if with_rate else None)
        assert np.array_equal(u_b, want_b[k]), k
        batch.applied(np.clip(u_b, -0.35, 0.35))
