"""Calibrate the ``paper`` platform (``plant_sim.airframes``) to the paper's PID column, Tables 3-5.

The paper's ZY-B/P quadrotor and its semi-autopilot are unknown, but its PID (Table 2's gains) flew
eight scenarios whose MAE / IAE / ITAE it prints. This script fits the plant parameters those numbers
depend on (:data:`GROUPS`: the command gains, the vertical velocity loop, the yaw rate loop's
integrator, the yaw inertia, the hover wobble, the mocap attitude noise; the command delay from a
grid) so that PID with Table 2 on the plant gives them. HODFC takes no part.

How: every scenario of ``gcs/data/scenarios/paper.toml`` is flown with PID in process
(:func:`gcs.experiment.inprocess.fly_inprocess`: the same plant, mocap emulator, fusion and control core as
a lockstep ``gcs fly --sim``, minus the transports, take-off and approach) on seeds ``0..seeds-1``,
and ``scipy.optimize.least_squares`` (log-scaled parameters within bounds) minimises the log ratios
of the mean MAE to the paper's (weight 1) and of the mean ITAE to the paper's (weight
:data:`ITAE_WEIGHT`: it says where in time the error lies, e.g. a transient against a floor). The
channels are fitted one group at a time, each with the scenarios it governs, from :data:`START`
(indoor's values, not the committed preset), for each command delay of a grid (the delay is shared
by every channel); the delay with the smallest total cost wins. The circle is compared per axis
(:data:`CIRCLE_READINGS` says why). One plant for every scenario.

    python -m gcs.experiment.calibrate_paper --fit --seeds 2 --jobs 2   # the fit (46 min on 2 busy cores); prints the values
    python -m gcs.experiment.calibrate_paper --jobs 2                   # the committed preset against the paper, per scenario
    python -m gcs.experiment.calibrate_paper --controller hodfc         # the same for HODFC: the model's test
    python -m gcs.experiment.calibrate_paper --fit --groups yaw --delays 0.03   # one group, one delay

What the fit leaves fixed, and why, is in plant_sim/README.md ("The paper platform"), with the
committed figures: those come from ``gcs experiment paper --airframe paper`` (lockstep, real
transports), not from this script.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from plant_sim.airframes import Airframe, get_airframe

#: Weight of the ITAE log ratio beside the MAE's (1) in the least-squares cost.
ITAE_WEIGHT = 0.2
#: How the paper's circle row ("Spatial plane trajectory", 0.7197 m for PID) is read: "axes", the mean of
#: the x and y errors' MAE (default), or "xy", the planar distance. The paper does not say. Read as the
#: planar distance, PID needs a horizontal command gain of about 1.6, on which Table 1's HODFC (whose
#: x/y loop gain stays about 1.3 x that gain up to high frequency) is unstable, while the paper flew it;
#: read per axis, the gain is about 0.85, in line with the other channels' (plant_sim/README.md).
CIRCLE_READINGS: tuple[str, ...] = ("axes", "xy")
#: Where every fit starts: the indoor airframe's semi-autopilot and mocap (unit gains, its vertical
#: velocity loop, its yaw rate loop and inertia, 2 mrad), with a small wobble (log-scaled parameters
#: cannot start at zero). The fit does not start from the committed preset, so it does not depend on it.
START: dict[str, float] = {
    "cmd_gain_xy": 1.0, "cmd_gain_z": 1.0, "vel_z_p": 5.0, "wobble_z": 0.01,
    "cmd_gain_yaw": 1.0, "rate_i_yaw": 10.0, "inertia_z": 7.03e-3, "wobble_yaw": 0.01, "noise_att_rad": 0.002,
}
#: Command delays (s) the fit tries; each is a full fit of every group. The PID column barely sees the
#: delay (the total cost moves by 12 % from 0 to 0.15 s, under 2 % below 0.03 s), so the grid spans what
#: a Wi-Fi command link to an autopilot that reads its input at ~50 Hz has: 30 ms and up.
DEFAULT_DELAYS_S: tuple[float, ...] = (0.03, 0.06, 0.1, 0.15)


@dataclass(frozen=True)
class FitParameter:
    """One fitted plant parameter: its name in :func:`with_values`, bounds and what it is."""

    name: str
    lo: float
    hi: float
    meaning: str


#: Per channel group: the scenarios it governs and the parameters fitted to them.
GROUPS: dict[str, tuple[tuple[str, ...], tuple[FitParameter, ...]]] = {
    "xy": (("circle",), (FitParameter("cmd_gain_xy", 0.3, 3.0, "horizontal command gain, m/s per m/s"),)),
    "z": (
        ("static-height", "sine-height", "poke-height"),
        (
            FitParameter("cmd_gain_z", 0.1, 2.0, "vertical command gain, m/s per m/s"),
            FitParameter("vel_z_p", 0.5, 8.0, "vertical velocity loop P gain, 1/s (I = P k3 / m)"),
            FitParameter("wobble_z", 0.001, 1.0, "hover wobble, vertical acceleration std, m/s^2"),
        ),
    ),
    "yaw": (
        ("static-yaw", "sine-yaw", "poke-yaw", "wind-yaw"),
        (
            FitParameter("cmd_gain_yaw", 0.2, 3.0, "yaw-rate command gain, rad/s per rad/s"),
            FitParameter("rate_i_yaw", 0.5, 200.0, "yaw rate loop I gain, 1/s^2 (rad/s^2 per rad of rate error integrated)"),
            FitParameter("inertia_z", 2e-3, 5e-2, "yaw moment of inertia I_z, kg m^2"),
            FitParameter("wobble_yaw", 1e-4, 5.0, "hover wobble, yaw angular acceleration std, rad/s^2"),
            FitParameter("noise_att_rad", 2e-4, 5e-3, "mocap attitude noise std, rad"),
        ),
    ),
}


def with_values(af: Airframe, values: Mapping[str, float]) -> Airframe:
    """``af`` with the named parameters of :data:`GROUPS` (and ``cmd_delay_s``) set.

    ``vel_z_p`` also sets ``vel_z_i = vel_z_p k3 / m``, the integral gain that cancels the drag pole
    (the rule every airframe's velocity loop follows)."""
    il = af.inner_loop
    wob = af.wobble
    inertia = af.inertia_kgm2
    mocap = af.mocap
    for name, v in values.items():
        v = float(v)
        if name in ("cmd_delay_s", "cmd_gain_xy", "cmd_gain_z", "cmd_gain_yaw", "cmd_tau_xy_s", "cmd_tau_z_s",
                    "cmd_tau_yaw_s"):
            il = replace(il, **{name: v})  # type: ignore[arg-type]  # every one of these is a float field
        elif name == "vel_z_p":
            il = replace(il, vel_z_p=v, vel_z_i=v * af.drag_lin[2] / af.mass_kg)
        elif name == "rate_p_yaw":
            il = replace(il, rate_p=(il.rate_p[0], il.rate_p[1], v))
        elif name == "rate_i_yaw":
            il = replace(il, rate_i=(il.rate_i[0], il.rate_i[1], v))
        elif name == "wobble_z":
            wob = replace(wob, accel_z_mps2=v)
        elif name == "wobble_yaw":
            wob = replace(wob, yaw_accel_radps2=v)
        elif name == "wobble_tau_s":
            wob = replace(wob, tau_s=v)
        elif name == "inertia_z":
            inertia = (af.inertia_kgm2[0], af.inertia_kgm2[1], v)
        elif name in ("noise_att_rad", "noise_pos_m", "latency_s"):
            if mocap is None:
                raise ValueError(f"{af.name} has no mocap defaults to set {name} in")
            mocap = replace(mocap, **{name: v})
        else:
            raise ValueError(f"unknown calibration parameter {name!r}")
    return replace(af, inner_loop=il, wobble=wob, inertia_kgm2=inertia, mocap=mocap)


def current_values(af: Airframe) -> dict[str, float]:
    """The values of every fitted parameter (and the delay) in ``af``."""
    il, wob = af.inner_loop, af.wobble
    return {
        "cmd_delay_s": il.cmd_delay_s, "cmd_gain_xy": il.cmd_gain_xy, "cmd_gain_z": il.cmd_gain_z,
        "vel_z_p": il.vel_z_p, "wobble_z": wob.accel_z_mps2, "cmd_gain_yaw": il.cmd_gain_yaw,
        "rate_p_yaw": il.rate_p[2], "rate_i_yaw": il.rate_i[2], "wobble_yaw": wob.yaw_accel_radps2,
        "inertia_z": af.inertia_kgm2[2],
        **(af.mocap.as_source_keys() if af.mocap is not None else {}),
    }


# --- flying the suite in process ------------------------------------------------------------------


def _flight_configs(controller: str, seed: int, only: Iterable[str], tmp: Path) -> list[tuple[Any, Any]]:
    """``(scenario, FlightConfig)`` of the paper suite's scenarios in ``only``, as ``gcs experiment`` plans them."""
    from gcs.core.config import config_from_dict
    from gcs.experiment import suites as ex

    suite = ex.load_suite(ex.resolve_suite("paper"))
    wanted = set(only)
    out = []
    for sc in suite.scenarios:
        if sc.id not in wanted:
            continue
        # The paper's gains (the suite's default) on the paper airframe (the physics come from fly_inprocess's).
        data = ex.flight_data(suite, sc, controller=controller, seed=seed, duration_s=sc.duration_s,
                              run_dir=tmp / "run", airframe="paper")
        # Ports are never opened in process; any valid pair will do.
        data["mavlink"] = {"connection": "udpin:127.0.0.1:14550"}
        data["zenoh"] = {"connect": ["tcp/127.0.0.1:7447"]}
        out.append((sc, config_from_dict(data)))
    return out


def _fly_one(job: tuple[Airframe, str, int, str]) -> tuple[str, int, dict[str, float]]:
    af, controller, seed, sid = job
    from gcs.experiment.inprocess import fly_inprocess

    with tempfile.TemporaryDirectory(prefix="calibrate-paper-") as tmp:
        ((sc, cfg),) = _flight_configs(controller, seed, (sid,), Path(tmp))
        # The candidate's mocap, in the sources the plant would publish for this flight.
        mocap = af.mocap.as_source_keys() if af.mocap is not None else {}
        sources = [{"key": s.key, "frame": s.frame, **mocap} for s in cfg.sources]
        r = fly_inprocess(cfg, duration_s=sc.duration_s, airframe=af, sim={"sources": sources})
    head = sc.channels[0]
    m = r.metrics
    out = {f"{ch}.{k}": float(m[ch][k]) for ch in ("x", "y", head) for k in ("mae", "iae", "itae")}  # type: ignore[arg-type]
    return sid, seed, out


def compared(sid: str, metrics: Mapping[str, float], circle_reading: str = "axes") -> dict[str, float]:
    """The MAE / IAE / ITAE compared with the paper's row: the headline channel's, except on the circle
    with ``circle_reading = "axes"``: the mean of the x and y errors' (see :data:`CIRCLE_READINGS`)."""
    if sid == "circle" and circle_reading == "axes":
        return {k: 0.5 * (metrics[f"x.{k}"] + metrics[f"y.{k}"]) for k in ("mae", "iae", "itae")}
    head = "xy" if sid == "circle" else next(c for c in ("z", "yaw") if f"{c}.mae" in metrics)
    return {k: metrics[f"{head}.{k}"] for k in ("mae", "iae", "itae")}


def fly_suite(af: Airframe, scenarios: Sequence[str], *, controller: str = "pid", seeds: int = 1,
              pool: ProcessPoolExecutor | None = None, circle_reading: str = "axes") -> dict[str, dict[str, float]]:
    """Mean MAE / IAE / ITAE per scenario over seeds ``0..seeds-1`` (as :func:`compared` picks them),
    flown in process on ``af``."""
    jobs = [(af, controller, k, sid) for sid in scenarios for k in range(seeds)]
    results = list(pool.map(_fly_one, jobs)) if pool is not None else [_fly_one(j) for j in jobs]
    out: dict[str, dict[str, float]] = {}
    for sid in scenarios:
        mine = [compared(sid, m, circle_reading) for s, _, m in results if s == sid]
        out[sid] = {k: sum(m[k] for m in mine) / len(mine) for k in ("mae", "iae", "itae")}
    return out


def paper_values(controller: str = "pid") -> dict[str, dict[str, float]]:
    """The paper's headline MAE / IAE / ITAE per scenario (``[scenarios.paper]`` of paper.toml)."""
    from gcs.experiment import suites as ex

    suite = ex.load_suite(ex.resolve_suite("paper"))
    out = {}
    for sc in suite.scenarios:
        row = getattr(sc.paper, controller) if sc.paper is not None else None
        if row is not None:
            out[sc.id] = row.as_dict()
    return out


def residuals(ours: Mapping[str, Mapping[str, float]], paper: Mapping[str, Mapping[str, float]]) -> list[float]:
    """``log(ours / paper)`` of the MAE and, weighted by :data:`ITAE_WEIGHT`, of the ITAE, per scenario."""
    out = []
    for sid, m in ours.items():
        out.append(math.log(m["mae"] / paper[sid]["mae"]))
        out.append(ITAE_WEIGHT * math.log(m["itae"] / paper[sid]["itae"]))
    return out


# --- the fit --------------------------------------------------------------------------------------------


@dataclass
class GroupFit:
    """One group's fitted values, its cost (half the sum of squared residuals) and metrics per scenario."""

    group: str
    values: dict[str, float]
    cost: float
    metrics: dict[str, dict[str, float]]


def fit_group(af: Airframe, group: str, *, seeds: int, pool: ProcessPoolExecutor | None,
              circle_reading: str = "axes", log: Any = print) -> GroupFit:
    """Least squares over one group's parameters (log-scaled, within bounds), the rest of ``af`` fixed."""
    import numpy as np
    from scipy.optimize import least_squares

    scenarios, params = GROUPS[group]
    paper = paper_values()
    start = current_values(af)
    x0 = np.array([math.log(min(max(start[p.name], p.lo * 1.001), p.hi * 0.999)) for p in params])
    lo = np.array([math.log(p.lo) for p in params])
    hi = np.array([math.log(p.hi) for p in params])
    seen: dict[tuple[float, ...], tuple[list[float], dict[str, dict[str, float]]]] = {}

    def evaluate(x: Any) -> list[float]:
        key = tuple(round(float(v), 12) for v in x)
        if key not in seen:
            cand = with_values(af, {p.name: math.exp(v) for p, v in zip(params, x, strict=True)})
            ours = fly_suite(cand, scenarios, seeds=seeds, pool=pool, circle_reading=circle_reading)
            seen[key] = (residuals(ours, paper), ours)
            log(f"  {group}: " + ", ".join(f"{p.name}={math.exp(v):.4g}" for p, v in zip(params, x, strict=True))
                + f"  cost={0.5 * sum(r * r for r in seen[key][0]):.4f}")
        return seen[key][0]

    res = least_squares(evaluate, x0, bounds=(lo, hi), diff_step=0.03, x_scale=1.0, xtol=1e-3, ftol=1e-3,
                        max_nfev=60)
    values = {p.name: math.exp(float(v)) for p, v in zip(params, res.x, strict=True)}
    r = evaluate(res.x)  # flown already (cached), unless the optimiser stopped on an untried point
    ours = seen[tuple(round(float(v), 12) for v in res.x)][1]
    return GroupFit(group, values, 0.5 * sum(v * v for v in r), ours)


def fit(delays_s: Sequence[float], *, seeds: int, jobs: int, groups: Sequence[str] = tuple(GROUPS),
        circle_reading: str = "axes", log: Any = print) -> tuple[float, dict[str, float], dict[str, dict[str, float]]]:
    """The ``groups`` for every delay, each from :data:`START` (the other groups keep the preset's
    values); returns (best delay, its values, its metrics per scenario)."""
    best: tuple[float, float, dict[str, float], dict[str, dict[str, float]]] | None = None
    pool = ProcessPoolExecutor(jobs) if jobs > 1 else None
    try:
        start = {p.name: START[p.name] for g in groups for p in GROUPS[g][1]}
        for delay in delays_s:
            af = with_values(get_airframe("paper"), {**start, "cmd_delay_s": delay})
            total = 0.0
            values: dict[str, float] = {"cmd_delay_s": delay}
            metrics: dict[str, dict[str, float]] = {}
            for group in groups:
                log(f"delay {delay:g} s, group {group}:")
                g = fit_group(af, group, seeds=seeds, pool=pool, circle_reading=circle_reading, log=log)
                af = with_values(af, g.values)
                values.update(g.values)
                metrics.update(g.metrics)
                total += g.cost
            log(f"delay {delay:g} s: total cost {total:.4f}")
            if best is None or total < best[0]:
                best = (total, delay, values, metrics)
    finally:
        if pool is not None:
            pool.shutdown()
    assert best is not None
    return best[1], best[2], best[3]


def table(ours: Mapping[str, Mapping[str, float]], paper: Mapping[str, Mapping[str, float]]) -> list[str]:
    lines = [f"{'scenario':14s} {'ours MAE':>9s} {'paper MAE':>9s} {'ratio':>6s} {'ours ITAE':>10s} "
             f"{'paper ITAE':>10s} {'ratio':>6s}"]
    for sid, m in ours.items():
        p = paper[sid]
        lines.append(f"{sid:14s} {m['mae']:9.4f} {p['mae']:9.4f} {m['mae'] / p['mae']:6.3f} {m['itae']:10.2f} "
                     f"{p['itae']:10.2f} {m['itae'] / p['itae']:6.3f}")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gcs.experiment.calibrate_paper", description=__doc__.split("\n\n")[0])
    ap.add_argument("--fit", action="store_true", help="fit the parameters (else: fly the preset and compare)")
    ap.add_argument("--seeds", type=int, default=1, help="seeds 0..N-1 per scenario (default 1)")
    ap.add_argument("--jobs", type=int, default=1, help="flights in parallel (processes; default 1)")
    ap.add_argument("--delays", default=",".join(f"{d:g}" for d in DEFAULT_DELAYS_S),
                    help="command delays to try, s, comma-separated")
    ap.add_argument("--groups", default=",".join(GROUPS), help="with --fit: the channel groups to fit "
                    f"(default {','.join(GROUPS)}; the others keep the preset's values)")
    ap.add_argument("--circle-reading", default="axes", choices=CIRCLE_READINGS,
                    help="the paper's circle MAE as the mean per-axis error (axes, default) or the planar distance")
    ap.add_argument("--controller", default="pid", choices=("pid", "hodfc"),
                    help="without --fit: the controller to fly (hodfc: the model's test)")
    args = ap.parse_args(argv)
    t0 = time.monotonic()
    if args.fit:
        delays = [float(d) for d in args.delays.split(",") if d.strip()]
        groups = [g for g in args.groups.split(",") if g.strip()]
        delay, values, ours = fit(delays, seeds=args.seeds, jobs=args.jobs, groups=groups,
                                  circle_reading=args.circle_reading)
        print(f"\nbest: cmd_delay_s = {delay:g}")
        for k, v in values.items():
            print(f"  {k} = {v:.4g}")
    else:
        scen = list(paper_values(args.controller))
        if args.jobs > 1:
            with ProcessPoolExecutor(args.jobs) as pool:
                ours = fly_suite(get_airframe("paper"), scen, controller=args.controller, seeds=args.seeds, pool=pool,
                                 circle_reading=args.circle_reading)
        else:
            ours = fly_suite(get_airframe("paper"), scen, controller=args.controller, seeds=args.seeds,
                             circle_reading=args.circle_reading)
    print()
    print("\n".join(table(ours, paper_values(args.controller))))
    print(f"({time.monotonic() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
