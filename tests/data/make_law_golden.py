"""Writes law_golden.npz: the paper's laws (Tables 1 and 2, the ADRC defaults) on recorded inputs.

tests/test_controllers_golden.py holds the laws to these outputs bit for bit, so that what is added
to the laws (the reference feed-forward, the reference restart) leaves the paper's law exactly as it
is. Run it only when the paper's law itself is meant to change: ``python tests/data/make_law_golden.py``.

Inputs per channel (z, yaw, x, y; 900 ticks at about 120 Hz): references that step, ramp and
oscillate (yaw through +-pi), measurements that follow them with noise, step lengths that jitter,
and the caller's limits (+-0.35) reported back with ``applied``, which drives the anti-windup paths.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from controllers import CHANNELS, make_law
from controllers.angles import wrap_pi
from controllers.batch import make_batch

TICKS = 900
OUT = Path(__file__).with_name("law_golden.npz")


def inputs() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(20261221)
    t = np.cumsum(np.full(TICKS, 1.0 / 120.0) + rng.uniform(-0.002, 0.002, TICKS))
    dt = np.diff(np.concatenate(([0.0], t)))
    ref = np.empty((TICKS, 4))
    ref[:, 0] = np.where(t < 4.0, 0.4, 0.7) + 0.2 * np.sin(0.4 * t) * (t > 8.0)
    ref[:, 1] = [wrap_pi(0.9 * v) for v in t]
    ref[:, 2] = 1.8 * np.sin(0.4 * t)
    ref[:, 3] = 1.8 * np.cos(0.4 * t)
    meas = ref + rng.normal(0.0, 0.02, ref.shape) - 0.3 * np.exp(-t)[:, None]
    meas[:, 1] = [wrap_pi(v) for v in meas[:, 1]]
    rate = np.empty((TICKS, 4))
    rate[:, 0] = 0.08 * np.cos(0.4 * t) * (t > 8.0)
    rate[:, 1] = 0.9
    rate[:, 2] = 0.72 * np.cos(0.4 * t)
    rate[:, 3] = -0.72 * np.sin(0.4 * t)
    return {"t": t, "dt": dt, "ref": ref, "meas": meas, "ref_rate": rate}


def run(name: str, data: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(scalar outputs, batched outputs of two vehicles), each (TICKS, ...)."""
    laws = [make_law(name, ch) for ch in CHANNELS]
    batch = make_batch(name, 2)
    scalar = np.empty((TICKS, 4))
    batched = np.empty((TICKS, 2, 4))
    for k in range(TICKS):
        r, m, dt = data["ref"][k], data["meas"][k], float(data["dt"][k])
        for j, law in enumerate(laws):
            scalar[k, j] = law.update(float(r[j]), float(m[j]), dt)
            law.applied(max(-0.35, min(0.35, scalar[k, j])))
        rr = np.stack((r, r + 0.01 * math.sin(k)))
        mm = np.stack((m, m))
        batched[k] = batch.update(rr, mm, dt)
        batch.applied(np.clip(batched[k], -0.35, 0.35))
    return scalar, batched


def main() -> None:
    data = inputs()
    out = dict(data)
    for name in ("hodfc", "pid", "adrc"):
        out[f"{name}_scalar"], out[f"{name}_batch"] = run(name, data)
    np.savez_compressed(OUT, **out)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
