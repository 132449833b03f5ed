"""``gcs experiment``: fly a suite of scenarios for several controllers and seeds in lockstep SITL and
write the paper-style report: ``report.md``, ``results.json`` and PNG figures (Figs. 8-18 style).

A *scenario file* (TOML; the built-in ``paper`` suite is ``gcs/data/scenarios/paper.toml``, whose
header documents the format) lists scenarios: a flight configuration (any :class:`gcs.core.config.FlightConfig`
keys: trajectory, flight phases, ``[[disturbances]]``, ``[sim]``...), a tracking duration, the metric
channels to tabulate and, optionally, the paper's own numbers to compare with. Every scenario is
flown for every controller and every seed ``0..N-1``; all controllers fly the same seeds, so they see
the same mocap noise and the same disturbances at the same times.

Each flight is a child process, ``python -m gcs fly --sim --lockstep --config FLIGHT.toml --quiet``,
with its own free MAVLink (UDP) and Zenoh (TCP) ports on 127.0.0.1, so ``jobs`` flights run side by
side and a failing flight cannot take the others down. Its recording stays in
``OUT/runs/<scenario>/<controller>_seed<k>/`` (``gcs fly``'s files, plus ``experiment_flight.toml``,
the configuration it was given, and ``fly.out`` / ``fly.err``, its console output).

Metrics are recomputed from each flight's ``samples.parquet`` with :func:`gcs.core.flight_metrics.compute_metrics`
(the paper's eqs. 26-28 over the tracking phase) and checked against its ``metrics.json``. A flight
that failed (non-zero exit, a tracking phase shorter than planned, scheduled disturbances that left
no trace) is reported as failed with its error sentence, never dropped.

An experiment flies into a new (or empty) folder only: one that holds another experiment, or other
files, is refused (:func:`check_out_dir`). ``report_only`` rebuilds the outputs of an experiment
folder (``results.json`` of format ``gcs-experiment``) only from recordings of the suite and options
asked for, and never replaces a report with one that counts fewer completed flights
(:func:`check_report_only`, :func:`check_not_worse`).

Public API::

    suite = load_suite(resolve_suite("paper"))
    specs = plan_runs(suite, controllers=("hodfc", "pid"), seeds=2, out_dir=Path("out"), short=True)
    result = run_experiment(suite, specs, out_dir=Path("out"), jobs=2)   # flies, analyses, writes
    result.results      # the content of results.json
    result.failed       # the failed runs

Units: positions m (ENU), yaw rad, times s; MAE in m or rad, IAE in (m or rad) s, ITAE in (m or rad) s^2.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from controllers.batch import wrap_pi
from gcs.io.sim_child import child_setup
from gcs.record.recordings import EXPERIMENT_FORMAT, format_fields
from gcs.wire.errors import UserFacingError, did_you_mean
from gcs.wire.ports import free_port

CONTROLLERS: tuple[str, ...] = ("hodfc", "pid", "adrc")
METRICS: tuple[str, ...] = ("mae", "iae", "itae")
METRIC_CHANNELS: tuple[str, ...] = ("z", "yaw", "x", "y", "xy")
UNITS = {"x": "m", "y": "m", "z": "m", "yaw": "rad", "xy": "m"}
#: Improvement ratios "numerator / denominator": > 1 means the denominator did better. The first is
#: the paper's "PID / HODFC".
RATIO_PAIRS: tuple[tuple[str, str], ...] = (("pid", "hodfc"), ("pid", "adrc"), ("hodfc", "adrc"))
BUILTIN_SUITES: dict[str, Path] = {"paper": Path(__file__).parent.parent / "data" / "scenarios" / "paper.toml"}
FLIGHT_CONFIG_FILE = "experiment_flight.toml"
#: Keys the runner sets for every flight; a scenario file may not set them.
RUNNER_KEYS: tuple[str, ...] = (
    "controller", "record", "viewer", "viewer_url", "loop.mode", "trajectory.duration_s",
    "mavlink.connection", "zenoh.connect", "zenoh.listen", "sim.seed", "sim.lockstep", "sim.truth_log",
    "sim.mavlink", "sim.zenoh_listen", "sim.zenoh_connect", "sim.duration_s",
)
#: A flight must track at least this share of its planned samples to count.
MIN_TRACK_SHARE = 0.98
#: A printed ratio that differs from the one its values give by more than this (relative) is flagged.
PRINTED_RATIO_TOL = 0.005
#: A flight refused because another program took one of its ports meanwhile (gcs fly's sentences).
_ADDRESS_IN_USE = re.compile(r"holds the ports this flight needs|the port is in use|address already in use|"
                             r"os error 98", re.IGNORECASE)


class ScenarioError(UserFacingError, ValueError):
    """A scenario file that cannot be flown; the message names the file and the key."""


class ExperimentFailed(UserFacingError, RuntimeError):
    """Some flights of an experiment failed (the report lists them)."""

    exit_code = 3


class ExperimentInterrupted(UserFacingError, RuntimeError):
    """Ctrl-C during an experiment: the flights in the air were stopped; the report shows what ran."""

    exit_code = 130


# --- the scenario file -------------------------------------------------------------------------------

_STRICT = ConfigDict(extra="forbid", frozen=True)
MetricChannel = Literal["z", "yaw", "x", "y", "xy"]


class MetricTriple(BaseModel):
    """MAE (m or rad), IAE (... s), ITAE (... s^2) of one channel."""

    model_config = _STRICT

    mae: float = Field(ge=0.0, allow_inf_nan=False)
    iae: float = Field(ge=0.0, allow_inf_nan=False)
    itae: float = Field(ge=0.0, allow_inf_nan=False)

    def as_dict(self) -> dict[str, float]:
        return {"mae": self.mae, "iae": self.iae, "itae": self.itae}


class PaperRow(BaseModel):
    """The paper's own numbers for a scenario's headline channel (``channel``, default the first)."""

    model_config = _STRICT

    row: str = Field(min_length=1)
    channel: MetricChannel | None = None
    hodfc: MetricTriple | None = None
    pid: MetricTriple | None = None
    adrc: MetricTriple | None = None
    #: The PID / HODFC ratios as the paper prints them (checked against its own values).
    printed_ratio: MetricTriple | None = None


class Scenario(BaseModel):
    """One scenario: what to fly (``config``), for how long, and what to tabulate."""

    model_config = _STRICT

    id: str = Field(pattern=r"^[a-z0-9][a-z0-9_-]{0,39}$")
    title: str = ""
    figures: str = ""
    table: str = ""
    #: Length of the tracking phase, s.
    duration_s: float = Field(gt=0.0, le=3600.0, allow_inf_nan=False)
    #: Metric channels to tabulate; the first is the headline (and the paper's, by default).
    channels: list[MetricChannel] = Field(min_length=1)
    #: Wait here before t = 0 instead of the trajectory's own start (ENU m, rad).
    start_pos_enu_m: tuple[float, float, float] | None = None
    start_yaw_rad: float | None = Field(default=None, allow_inf_nan=False)
    #: Flight configuration keys (gcs/data/default.toml) on top of the file's [defaults].
    config: dict[str, Any] = Field(default_factory=dict)
    paper: PaperRow | None = None

    @field_validator("channels")
    @classmethod
    def _unique(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError("lists a channel twice")
        return v

    @field_validator("start_pos_enu_m")
    @classmethod
    def _finite(cls, v: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
        if v is not None and not all(math.isfinite(c) for c in v):
            raise ValueError("must be three finite numbers (ENU m)")
        return v

    @property
    def paper_channel(self) -> str:
        return self.paper.channel if self.paper is not None and self.paper.channel else self.channels[0]


class ShortSpec(BaseModel):
    """What ``--short`` flies: these scenarios, each for ``duration_s``."""

    model_config = _STRICT

    scenarios: list[str] = Field(min_length=1)
    duration_s: float = Field(default=10.0, gt=0.0, le=3600.0, allow_inf_nan=False)


class SuiteModel(BaseModel):
    """A scenario file."""

    model_config = _STRICT

    title: str = ""
    about: str = ""
    defaults: dict[str, Any] = Field(default_factory=dict)
    short: ShortSpec | None = None
    scenarios: list[Scenario] = Field(min_length=1)

    @model_validator(mode="after")
    def _check_ids(self) -> SuiteModel:
        ids = [s.id for s in self.scenarios]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"scenario id {dup[0]!r} is used twice; each scenario needs its own id")
        if self.short is not None:
            for i, name in enumerate(self.short.scenarios):
                if name not in ids:
                    raise ValueError(f"short.scenarios[{i}] = {name!r} is not a scenario of this file "
                                     f"(scenarios: {', '.join(ids)})")
        return self


@dataclass(frozen=True)
class Suite:
    """A loaded scenario file: ``model`` plus where it came from (``name``: 'paper' or the file stem)."""

    path: Path
    name: str
    model: SuiteModel

    @property
    def scenarios(self) -> list[Scenario]:
        return list(self.model.scenarios)

    def scenario(self, scenario_id: str) -> Scenario:
        for s in self.model.scenarios:
            if s.id == scenario_id:
                return s
        raise ScenarioError(f"{self.path}: no scenario {scenario_id!r} (scenarios: "
                            f"{', '.join(s.id for s in self.model.scenarios)})")


def resolve_suite(name_or_path: str | Path) -> Path:
    """``"paper"`` -> the built-in suite file; anything else is a path to a scenario file."""
    if str(name_or_path) in BUILTIN_SUITES:
        return BUILTIN_SUITES[str(name_or_path)]
    return Path(name_or_path)


def _loc(loc: Sequence[int | str]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else ("." if out else "") + str(part)
    return out


def _suite_sentences(path: Path, data: Mapping[str, Any], exc: ValidationError) -> list[str]:
    out = []
    for err in exc.errors(include_url=False):
        loc = tuple(err.get("loc", ()))
        key = _loc(loc)
        where = key
        if len(loc) >= 2 and loc[0] == "scenarios" and isinstance(loc[1], int):
            scen = (data.get("scenarios") or [None] * (loc[1] + 1))[loc[1]]
            sid = scen.get("id") if isinstance(scen, dict) else None
            if isinstance(sid, str):
                where = f"{key} (scenario {sid!r})"
        etype = err.get("type", "")
        if etype == "extra_forbidden":
            out.append(f"{path}: unknown key {key!r}")
        elif etype == "missing":
            out.append(f"{path}: {where} is required")
        else:
            msg = str(err.get("msg", etype))
            msg = re.sub(r"^(Value error|Assertion failed), ", "", msg)
            if loc:
                out.append(f"{path}: {where} = {err.get('input')!r}: {msg[:1].lower()}{msg[1:]}")
            else:
                out.append(f"{path}: {msg[:1].lower()}{msg[1:]}")
    return out or [f"{path}: {exc}"]


def load_suite(path: Path, *, name: str | None = None) -> Suite:
    """Read and check a scenario file. Raises :class:`ScenarioError` naming the file and the key.

    Checks the file's structure here; each scenario's flight configuration is checked by
    :func:`plan_runs` (it needs the controllers and the output folder)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(f"scenario file {str(path)!r} not found (give a .toml file, or 'paper' for the "
                            "built-in suite)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"cannot read scenario file {str(path)!r}: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path} is not valid TOML: {exc}") from None
    try:
        model = SuiteModel.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError("\n".join(_suite_sentences(path, data, exc))) from None
    for i, scen in enumerate(model.scenarios):
        for key in RUNNER_KEYS:
            if _has_dotted(scen.config, key):
                raise ScenarioError(_runner_key_sentence(path, f"scenarios[{i}].config.{key}", scen.id, key))
    for key in RUNNER_KEYS:
        if _has_dotted(model.defaults, key):
            raise ScenarioError(_runner_key_sentence(path, f"defaults.{key}", None, key))
    builtin = {v.resolve(): k for k, v in BUILTIN_SUITES.items()}
    return Suite(path=path, name=name or builtin.get(path.resolve(), path.stem), model=model)


def _runner_key_sentence(path: Path, full_key: str, scenario_id: str | None, key: str) -> str:
    how = {"controller": "choose controllers with --controllers", "trajectory.duration_s": "use the scenario's "
           "duration_s", "sim.seed": "choose seeds with --seeds", "record": "recordings go to OUT/runs/"}
    hint = how.get(key, "the runner sets it for every flight")
    sc = f" (scenario {scenario_id!r})" if scenario_id else ""
    return f"{path}: {full_key}{sc} is set by the experiment runner; {hint}"


def _has_dotted(data: Mapping[str, Any], dotted: str) -> bool:
    node: Any = data
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return False
        node = node[part]
    return True


def _merge(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    """``top`` over ``base``, tables merged key by key, everything else (lists too) replaced."""
    out = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in base.items()}
    for k, v in top.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


# --- planning -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunSpec:
    """One flight of the experiment. ``config`` is the FlightConfig data without the per-flight ports."""

    scenario: Scenario
    controller: str
    seed: int
    run_dir: Path
    duration_s: float
    config: dict[str, Any]
    #: The scheduled disturbances that fall inside the tracking phase: ``(t_s, description)``.
    disturbances: tuple[tuple[float, str], ...] = ()
    #: Where scheduled forces and winds with a duration stop inside the tracking phase (for the plots).
    disturbance_ends: tuple[tuple[float, str], ...] = ()

    @property
    def label(self) -> str:
        return f"{self.scenario.id}/{self.controller}/seed{self.seed}"


def parse_controllers(text: str | Sequence[str]) -> tuple[str, ...]:
    """``"hodfc,pid"`` -> ``("hodfc", "pid")``; unknown or repeated names are a ScenarioError."""
    items = [c.strip().lower() for c in (text.split(",") if isinstance(text, str) else text)]
    items = [c for c in items if c]
    if not items:
        raise ScenarioError("--controllers is empty; give some of " + ", ".join(CONTROLLERS))
    for c in items:
        if c not in CONTROLLERS:
            raise ScenarioError(f"--controllers: unknown controller {c!r}{did_you_mean(c, CONTROLLERS)} "
                                f"(known: {', '.join(CONTROLLERS)})")
    if len(set(items)) != len(items):
        raise ScenarioError(f"--controllers lists a controller twice: {','.join(items)}")
    return tuple(items)


def selected_scenarios(suite: Suite, *, short: bool, only: Sequence[str] | None = None) -> list[tuple[Scenario, float]]:
    """``(scenario, tracking duration s)`` to fly: all, or ``only`` these ids (in the file's order), or
    with ``short`` and no ``only`` the ``[short]`` ones (default the first two); ``short`` shortens each
    to the ``[short]`` duration (default 10 s)."""
    spec = suite.model.short
    dur = spec.duration_s if spec is not None else 10.0
    if only:
        for sid in only:
            suite.scenario(sid)  # names the unknown one
        chosen = [s for s in suite.scenarios if s.id in set(only)]
    elif short:
        names = spec.scenarios if spec is not None else [s.id for s in suite.scenarios[:2]]
        chosen = [s for s in suite.scenarios if s.id in names]
    else:
        chosen = suite.scenarios
    return [(s, min(dur, s.duration_s) if short else s.duration_s) for s in chosen]


def _config_problem(path: Path, where: str, exc: Exception) -> ScenarioError:
    problems = getattr(exc, "problems", None) or [str(exc)]
    lines = [f"{path}: {where}: {re.sub(r'^config: ', '', str(p))}" for p in problems]
    return ScenarioError("\n".join(lines))


def flight_data(suite: Suite, scenario: Scenario, *, controller: str, seed: int, duration_s: float,
                run_dir: Path, airframe: str | None = None, gains: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The FlightConfig data of one flight, without ports: [defaults], the scenario's config, then
    the runner's keys (a start-pose override becomes ``trajectory.start_pos_enu_m`` /
    ``start_yaw_rad``). ``airframe`` (``--airframe``) replaces ``sim.airframe``; ``gains`` (a
    :func:`table_gains` result: ``gains``, ``gain_set``, ``tune``) replaces the gains, else the
    scenario's own gains fly, else the paper's. Disturbances due at or after ``duration_s`` are left
    out (they would never fire)."""
    from gcs.core.gain_sets import PAPER_DESCRIPTION

    data = _merge(suite.model.defaults, scenario.config)
    data["controller"] = controller
    if gains is not None:
        if "gains" in data:
            raise ScenarioError(f"{suite.path}: scenario {scenario.id!r} sets [gains] of its own; --gains would "
                                "replace them: give one or the other")
        data.update({"gains": dict(gains["gains"]), "gain_set": gains["gain_set"], "tune": dict(gains.get("tune") or {})})
    elif "gains" not in data:
        data["gain_set"] = PAPER_DESCRIPTION  # the paper's gains, not the SITL's tuned default
    traj = dict(data.get("trajectory") or {})
    traj["duration_s"] = float(duration_s)
    if scenario.start_pos_enu_m is not None:
        traj["start_pos_enu_m"] = list(scenario.start_pos_enu_m)
    if scenario.start_yaw_rad is not None:
        traj["start_yaw_rad"] = float(scenario.start_yaw_rad)
    data["trajectory"] = traj
    data["viewer"] = "none"
    data["loop"] = {**dict(data.get("loop") or {}), "mode": "lockstep"}
    data["record"] = {"dir": str(run_dir)}
    data["sim"] = {**dict(data.get("sim") or {}), "seed": int(seed)}
    if airframe is not None:
        data["sim"]["airframe"] = airframe
    if "disturbances" in data:
        data["disturbances"] = [d for d in data["disturbances"]
                                if not (isinstance(d, Mapping) and isinstance(d.get("t_s"), int | float)
                                        and d["t_s"] >= duration_s)]
        if not data["disturbances"]:
            del data["disturbances"]
    return data


def _check_flight(path: Path, where: str, data: Mapping[str, Any]) -> Any:
    """Validate flight data as ``gcs fly --sim --lockstep`` will (FlightConfig, the plant's config, the
    plan against the geofence); returns the FlightConfig."""
    from gcs.core.config import config_from_dict
    from gcs.core.control import check_plan
    from gcs.io.sim_child import plant_config_for_flight
    from gcs.wire.errors import FlightAborted

    probe = _merge(data, {"mavlink": {"connection": "udpin:127.0.0.1:14550"},
                          "zenoh": {"connect": ["tcp/127.0.0.1:7447"]}})
    try:
        cfg = config_from_dict(probe)
        plant_config_for_flight(cfg, lockstep=True, truth_log=None)
        traj = cfg.trajectory.build()
        check_plan(traj, float(cfg.trajectory.duration_s or traj.default_duration_s), cfg)
    except (ValueError, FlightAborted) as exc:
        raise _config_problem(path, where, exc) from None
    return cfg


def _describe_disturbances(data: Mapping[str, Any]) -> tuple[tuple[float, str], ...]:
    """``(t_s, description)`` of the flight's scheduled disturbances, in time order."""
    from gcs.core.disturbances import to_scheduled

    out = []
    for i, d in enumerate(data.get("disturbances") or []):
        sd = to_scheduled(d, i)
        out.append((sd.t_s, sd.describe()))
    return tuple(sorted(out, key=lambda x: x[0]))


def _disturbance_ends(data: Mapping[str, Any], duration_s: float) -> tuple[tuple[float, str], ...]:
    """``(t_s, "end of ...")`` where a scheduled force or wind with a duration stops, inside the track."""
    out = []
    for d in data.get("disturbances") or []:
        if d.get("kind") in ("force", "wind") and isinstance(d.get("duration_s"), int | float):
            end = float(d["t_s"]) + float(d["duration_s"])
            if end < duration_s:
                out.append((end, f"end of {d['kind']}"))
    return tuple(sorted(out))


def check_airframe(name: str | None) -> str | None:
    """``--airframe``: one of the plant's airframes (``plant_sim.airframes.AIRFRAME_NAMES``) or None."""
    from plant_sim.airframes import AIRFRAME_NAMES

    if name is not None and name not in AIRFRAME_NAMES:
        raise ScenarioError(f"--airframe: unknown airframe {name!r} (known: {', '.join(AIRFRAME_NAMES)})")
    return name


FEEDFORWARD = ("on", "off")


def table_gains(spec: str, airframe: str | None, feedforward: str | None = None) -> dict[str, Any]:
    """The gain set ``spec`` (``paper``, ``tuned``: the airframe's shipped ``gcs tune`` file, or a gain
    file) for flights on ``airframe``, as ``gains``, ``gain_set`` and ``tune``; ``feedforward`` "off"
    takes every law's feed-forward away (kff = 0, no lead), "on" gives every law kff = 1 (keeping a
    lead the file has), None keeps the set's own."""
    from gcs.core.config import config_from_dict
    from gcs.core.gain_sets import GainSetError, with_gain_set
    from plant_sim.airframes import DEFAULT_AIRFRAME

    try:
        cfg = with_gain_set(config_from_dict({"controller": "hodfc"}), spec, sim_airframe=airframe or DEFAULT_AIRFRAME)
    except GainSetError as exc:
        raise ScenarioError(str(exc)) from None
    gains: dict[str, Any] = {}
    for law in CONTROLLERS:
        table = cfg.gains_for(law)
        if feedforward is not None:
            table = {ch: dict(table.get(ch, {})) for ch in ("z", "yaw", "x", "y")}
            for params in table.values():
                params["kff"] = 1.0 if feedforward == "on" else 0.0
                if law != "adrc" and feedforward == "off":
                    params["tff_s"] = 0.0
        if table:
            gains[law] = table
    gain_set = cfg.describe_gains() + ("" if feedforward is None else f", feed-forward {feedforward}")
    return {"gains": gains, "gain_set": gain_set, "tune": dict(cfg.tune)}


@dataclass(frozen=True)
class Table:
    """One headline table of an experiment: every scenario flown on ``airframe`` with the gain set
    ``gains`` (``paper``, ``tuned`` or a file); None: what the scenario file says (its ``[sim]``
    airframe, its ``[gains]``), else the plant's default airframe and the paper's gains. ``id``
    names its folder when there are several."""

    id: str
    title: str
    airframe: str | None
    gains: str | None
    feedforward: str | None = None


def plan_tables(airframe: str | None, gains: str | None, feedforward: str | None = None, *,
                paper_suite: bool = True) -> list[Table]:
    """The headline tables to fly. For the paper's suite without ``--airframe`` and ``--gains``: three
    (the paper's gains on the default SITL, the paper's gains on the ``paper`` platform, every
    controller tuned by ``gcs tune`` on that platform with its feed-forward); with either of them,
    or for a user's own scenario file: the one table they name (the default airframe, the paper's
    gains, or what the scenario file sets, for what is left out)."""
    from plant_sim.airframes import DEFAULT_AIRFRAME

    check_airframe(airframe)
    if feedforward is not None and feedforward not in FEEDFORWARD:
        raise ScenarioError(f"--feedforward {feedforward!r} must be on or off")
    if not paper_suite and airframe is None and gains is None:
        return [Table("scenarios", "the scenario file's plant and gains", None, None, feedforward)]
    if airframe is None and gains is None:
        return [Table("paper-gains_indoor", f"the paper's gains on the default SITL (`{DEFAULT_AIRFRAME}`)",
                      DEFAULT_AIRFRAME, "paper", feedforward),
                Table("paper-gains_paper", "the paper's gains on the `paper` platform", "paper", "paper", feedforward),
                Table("tuned_paper", "every controller tuned by gcs tune on the `paper` platform, with feed-forward",
                      "paper", "tuned", feedforward)]
    af = airframe or DEFAULT_AIRFRAME
    g = gains or "paper"
    what = {"paper": "the paper's gains", "tuned": "every controller tuned by gcs tune"}.get(g.lower(), f"the gains of {g}")
    return [Table(f"{g.lower() if g.lower() in ('paper', 'tuned') else 'file'}_{af}", f"{what} on `{af}`", af, g,
                  feedforward)]


def plan_runs(suite: Suite, *, controllers: Sequence[str], seeds: int, out_dir: Path, short: bool = False,
              only: Sequence[str] | None = None, airframe: str | None = None,
              gains: Mapping[str, Any] | None = None) -> list[RunSpec]:
    """Every flight of the experiment, checked before anything flies (a bad scenario is a
    :class:`ScenarioError` naming the file, the scenario and the key). Writes nothing. ``airframe``
    and ``gains``: the plant's airframe and the gain set of every flight (:func:`flight_data`)."""
    if seeds < 1:
        raise ScenarioError(f"--seeds = {seeds}: must be >= 1")
    check_airframe(airframe)
    controllers = parse_controllers(controllers)
    out_dir = Path(out_dir).resolve()
    specs: list[RunSpec] = []
    for scenario, duration in selected_scenarios(suite, short=short, only=only):
        idx = suite.scenarios.index(scenario)
        where = f"scenarios[{idx}] (scenario {scenario.id!r}) config"
        scen_dir = out_dir / "runs" / scenario.id
        for controller in controllers:
            _check_flight(suite.path, where, flight_data(suite, scenario, controller=controller, seed=0,
                                                          duration_s=duration, run_dir=scen_dir / "probe",
                                                          airframe=airframe, gains=gains))
        for seed in range(seeds):
            for controller in controllers:
                run_dir = scen_dir / f"{controller}_seed{seed}"
                data = flight_data(suite, scenario, controller=controller, seed=seed, duration_s=duration,
                                   run_dir=run_dir, airframe=airframe, gains=gains)
                specs.append(RunSpec(scenario, controller, seed, run_dir, float(duration), data,
                                     _describe_disturbances(data), _disturbance_ends(data, duration)))
    if not specs:
        raise ScenarioError(f"{suite.path}: nothing to fly (no scenario selected)")
    return specs


# --- flying -----------------------------------------------------------------------------------------


@dataclass
class RunOutcome:
    """What one flight gave. ``status``: ``ok``, ``failed``, ``interrupted`` or ``not run``."""

    spec: RunSpec
    status: str = "not run"
    error: str | None = None
    exit_code: int | None = None
    wall_s: float = 0.0
    #: Recomputed from samples.parquet: channel -> {mae, iae, itae} (None where no samples).
    metrics: dict[str, dict[str, float | None]] = field(default_factory=dict)
    #: metrics.json's own "metrics" section.
    metrics_file: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    track_s: float = 0.0
    disturbances_heard: int = 0
    #: Heard minus scheduled time of each disturbance, s (empty when the recording cannot tell).
    disturbance_delays_s: list[float] = field(default_factory=list)
    loop: dict[str, Any] = field(default_factory=dict)
    attempts: int = 0

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def _error_sentence(stderr: str, exit_code: int | None) -> str:
    """The ``error: ...`` sentence ``gcs fly`` printed (its CLI's one-line failure), else the tail."""
    lines = [ln.rstrip() for ln in stderr.splitlines()]
    for i, ln in enumerate(lines):
        if ln.startswith("error:"):
            rest = [ln[len("error:"):].strip()]
            # A multi-line message (e.g. the plant's stderr tail) continues until a blank line.
            for more in lines[i + 1:i + 6]:
                if not more.strip():
                    break
                rest.append(more.strip())
            return " ".join(rest)
    tail = [ln for ln in lines if ln.strip()][-3:]
    if tail:
        return f"gcs fly exited with code {exit_code}: " + " | ".join(tail)
    return f"gcs fly exited with code {exit_code} and printed nothing on stderr"


class FlightRunner:
    """Flies :class:`RunSpec` s as ``gcs fly`` child processes; :meth:`stop` ends the running ones.

    ``timeout_s``: wall seconds one flight may take (``None``: from its planned sim time, generously:
    the lockstep plant runs 1-3x real time on a 2-core machine). ``python``: the interpreter to run
    ``-m gcs fly`` with.
    """

    def __init__(self, *, timeout_s: float | None = None, python: str = sys.executable) -> None:
        self.timeout_s = timeout_s
        self.python = python
        self._procs: set[subprocess.Popen[bytes]] = set()
        self._lock = threading.Lock()
        self._stopping = threading.Event()

    def timeout_for(self, spec: RunSpec) -> float:
        if self.timeout_s is not None:
            return self.timeout_s
        return 120.0 + 4.0 * (spec.duration_s + 40.0)

    @property
    def stopping(self) -> bool:
        """True once :meth:`stop` was called."""
        return self._stopping.is_set()

    def stop(self) -> None:
        """Stop every running flight (SIGINT: it lands; SIGKILL after 20 s) and refuse new ones."""
        self._stopping.set()
        with self._lock:
            procs = list(self._procs)
        for p in procs:
            _signal(p, signal.SIGINT)

    def fly(self, spec: RunSpec) -> RunOutcome:
        """Fly one spec (retried once with new ports if a port was taken meanwhile) and check it."""
        out = RunOutcome(spec)
        if self._stopping.is_set():
            return out
        if spec.run_dir.exists():  # check_out_dir keeps this from happening in gcs experiment
            out.status, out.error = "failed", (f"{spec.run_dir} exists already: an experiment never flies over "
                                               "another flight's folder")
            return out
        spec.run_dir.mkdir(parents=True)
        t0 = time.monotonic()
        for attempt in (1, 2):
            out.attempts = attempt
            rc, err = self._fly_once(spec)
            if rc == 0 or self._stopping.is_set() or attempt == 2 or not _ADDRESS_IN_USE.search(err):
                break
            for name in os.listdir(spec.run_dir):  # the clash left a partial folder behind
                p = spec.run_dir / name
                if p.is_dir():
                    shutil.rmtree(p)
                else:
                    p.unlink()
        out.wall_s = time.monotonic() - t0
        out.exit_code = rc
        if self._stopping.is_set() and rc != 0:
            out.status, out.error = "interrupted", "stopped by Ctrl-C"
            return out
        if rc != 0:
            out.status, out.error = "failed", err
            return out
        check_recording(out)
        return out

    def _fly_once(self, spec: RunSpec) -> tuple[int | None, str]:
        from gcs.core.config import toml_dumps

        data = _merge(spec.config, {"mavlink": {"connection": f"udpin:127.0.0.1:{free_port('udp')}"},
                                    "zenoh": {"connect": [f"tcp/127.0.0.1:{free_port('tcp')}"]}})
        cfg_path = spec.run_dir / FLIGHT_CONFIG_FILE
        cfg_path.write_text(f"# {spec.label}: written by gcs experiment\n" + toml_dumps(data), encoding="utf-8")
        # No command-disturbance endpoint: scheduled disturbances need none, and parallel flights
        # would otherwise all try to listen on the default one.
        cmd = [self.python, "-m", "gcs", "fly", "--sim", "--lockstep", "--config", str(cfg_path), "--quiet",
               "--disturb-endpoint", "none"]
        # Wide lines: the CLI's one-sentence errors then arrive on one line each.
        env = {**os.environ, "COLUMNS": "500", "PYTHONUNBUFFERED": "1"}
        out_path, err_path = spec.run_dir / "fly.out", spec.run_dir / "fly.err"
        with open(out_path, "wb") as fout, open(err_path, "wb") as ferr:
            try:
                proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=fout, stderr=ferr,
                                        env=env, preexec_fn=child_setup)
            except OSError as exc:
                return None, f"cannot start {' '.join(cmd)}: {exc}"
            with self._lock:
                self._procs.add(proc)
            try:
                timeout = self.timeout_for(spec)
                try:
                    rc = proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    _signal(proc, signal.SIGINT)
                    try:
                        proc.wait(20.0)
                    except subprocess.TimeoutExpired:
                        _signal(proc, signal.SIGKILL)
                        proc.wait()
                    return -1, (f"the flight did not finish within {timeout:.0f} s of wall time "
                                f"(stopped; see {err_path})")
                if self._stopping.is_set() and rc != 0:
                    return rc, "stopped by Ctrl-C"
            finally:
                with self._lock:
                    self._procs.discard(proc)
                if proc.poll() is None:
                    _signal(proc, signal.SIGKILL)
                    proc.wait()
        err = err_path.read_text(encoding="utf-8", errors="replace")
        return rc, ("" if rc == 0 else _error_sentence(err, rc))


def _signal(proc: subprocess.Popen[bytes], sig: int) -> None:
    try:
        proc.send_signal(sig)
    except ProcessLookupError:
        pass


def _disturbances_heard(run: Any, t_end_s: float) -> list[float] | int:
    """The tracking-phase times (s) at which a recording shows the disturbances it heard (the samples'
    ``disturbance`` column: one non-empty cell per disturbance, at the tick it was heard), or, for a
    recording without that column, only how many events.jsonl lines of kind ``disturbance`` it has."""
    from gcs.tools.report import disturbance_marks

    if "disturbance" in run.columns:
        return [t for t, _ in disturbance_marks(run) if -1e-6 <= t <= t_end_s + 1e-6]
    n = 0
    events = run.path / "events.jsonl"
    if events.exists():
        for line in events.read_text(encoding="utf-8", errors="replace").splitlines():
            try:
                ev = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(ev, dict) and ev.get("kind") == "disturbance":
                n += 1
    return n


#: A disturbance heard later than this after its scheduled time (s) is reported: in lockstep it is
#: due at the first tick at or after its time and acknowledged on the next one.
LATE_AFTER_S = 2.5 / 120.0


def check_recording(out: RunOutcome) -> None:
    """Read a completed flight's folder into ``out``: metrics recomputed from samples.parquet and
    compared with metrics.json, the tracked time, the disturbances heard. Sets ``status``."""
    from gcs.core.flight_metrics import compute_metrics
    from gcs.tools.report import ReportError, load_run

    spec = out.spec
    try:
        run = load_run(spec.run_dir)
    except ReportError as exc:
        out.status, out.error = "failed", f"the flight exited 0 but its recording cannot be read: {exc}"
        return
    meta = run.meta
    out.metrics_file = dict(meta.get("metrics") or {})
    out.loop = {k: (meta.get("loop") or {}).get(k) for k in ("sim_time_s", "wall_time_s", "speedup",
                                                            "lockstep_sync_miss", "overruns", "ticks")}
    rate = float(meta.get("rate_hz", 120.0))
    out.metrics = dict(compute_metrics(run.columns, rate))
    phase = run.columns.get("phase")
    n_track = int(sum(1 for p in phase if p == "track")) if phase is not None else 0
    out.track_s = n_track / rate
    for ch, vals in out.metrics_file.items():
        mine = out.metrics.get(ch) or {}
        for m in METRICS:
            a, b = (vals or {}).get(m), mine.get(m)
            if a is None and b is None:
                continue
            if a is None or b is None or not math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12):
                out.warnings.append(f"metrics.json {ch}.{m} = {a} but samples.parquet gives {b}")
    if meta.get("outcome") not in (None, "completed"):
        out.status = "failed"
        out.error = f"the flight ended {meta.get('outcome')}: {meta.get('outcome_message', '')}"
        return
    if run.status.state != "completed":  # in progress, or its station stopped without closing it
        out.status, out.error = "failed", f"its recording is {run.status.describe()}"
        return
    if n_track < MIN_TRACK_SHARE * spec.duration_s * rate:
        out.status = "failed"
        out.error = f"tracked only {out.track_s:.2f} s of the planned {spec.duration_s:g} s"
        return
    heard = _disturbances_heard(run, spec.duration_s)
    if isinstance(heard, list):
        out.disturbances_heard = len(heard)
        if len(heard) == len(spec.disturbances):
            out.disturbance_delays_s = [h - t for h, (t, _) in zip(sorted(heard), spec.disturbances, strict=True)]
            late = [d for d in out.disturbance_delays_s if d > LATE_AFTER_S]
            if late:
                out.warnings.append(f"{len(late)} of {len(heard)} disturbances were applied late, by up to "
                                    f"{max(late) * 1000:.0f} ms (scheduled vs heard in samples.parquet)")
    else:
        out.disturbances_heard = heard
    if spec.disturbances and out.disturbances_heard == 0:
        out.status = "failed"
        out.error = (f"none of its {len(spec.disturbances)} scheduled disturbances shows in samples.parquet or "
                     "events.jsonl (does this gcs fly apply [[disturbances]]?)")
        return
    if spec.disturbances and out.disturbances_heard < len(spec.disturbances):
        out.warnings.append(f"{out.disturbances_heard} of {len(spec.disturbances)} scheduled disturbances "
                            "show in the recording")
    sync = out.loop.get("lockstep_sync_miss")
    if isinstance(sync, int) and sync > 0:
        out.warnings.append(f"{sync} lockstep sync misses (the machine was too busy to keep the step exact)")
    out.status = "ok"


def reload_outcome(spec: RunSpec) -> RunOutcome:
    """A flight's outcome from the folder an earlier run left (for ``--report-only``): checked like a
    fresh one if it has metrics.json, failed with its recorded error if it only has ``fly.err``, else
    ``not run``."""
    out = RunOutcome(spec)
    if (spec.run_dir / "metrics.json").exists():
        check_recording(out)
        out.wall_s = float(out.loop.get("wall_time_s") or 0.0)
    elif (spec.run_dir / "fly.err").exists():
        out.status = "failed"
        out.error = _error_sentence((spec.run_dir / "fly.err").read_text(encoding="utf-8", errors="replace"), None)
    return out


EventFn = Callable[[str, RunSpec, RunOutcome | None], None]


def fly_all(specs: Sequence[RunSpec], *, jobs: int = 1, runner: FlightRunner | None = None,
            on_event: EventFn | None = None) -> tuple[list[RunOutcome], bool]:
    """Fly every spec, ``jobs`` at a time (longest first, so the pool drains evenly). Returns the
    outcomes in ``specs`` order and whether Ctrl-C stopped the experiment (then unflown specs are
    ``not run`` and the flights in the air ``interrupted``)."""
    if jobs < 1:
        raise ScenarioError(f"--jobs = {jobs}: must be >= 1")
    runner = runner or FlightRunner()
    order = sorted(range(len(specs)), key=lambda i: -specs[i].duration_s)
    outcomes: list[RunOutcome | None] = [None] * len(specs)
    interrupted = False

    def job(i: int) -> RunOutcome:
        spec = specs[i]
        if on_event is not None and not runner.stopping:
            on_event("start", spec, None)
        res = runner.fly(spec)
        if on_event is not None:
            on_event("done", spec, res)
        return res

    pool = ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="flight")
    futures: dict[Future[RunOutcome], int] = {}
    try:
        for i in order:
            futures[pool.submit(job, i)] = i
        pending = set(futures)
        while pending:
            # A short wait, so that Ctrl-C reaches this thread promptly.
            done, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
            for f in done:
                outcomes[futures[f]] = f.result()
    except KeyboardInterrupt:
        interrupted = True
        runner.stop()
        for f in futures:
            f.cancel()
        for f, i in futures.items():
            if not f.cancelled():
                try:
                    outcomes[i] = f.result()
                except Exception as exc:  # a bug in the runner thread: report it as the flight's failure
                    outcomes[i] = RunOutcome(specs[i], status="failed", error=f"{type(exc).__name__}: {exc}")
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return [o if o is not None else RunOutcome(specs[i]) for i, o in enumerate(outcomes)], interrupted


# --- analysis ---------------------------------------------------------------------------------------


def _stats(values: Sequence[float | None]) -> dict[str, Any] | None:
    ok = [float(v) for v in values if v is not None and math.isfinite(v)]
    if not ok:
        return None
    arr = np.array(ok)
    return {"mean": float(arr.mean()), "std": float(arr.std(ddof=1)) if arr.size > 1 else 0.0,
            "min": float(arr.min()), "max": float(arr.max()), "n": int(arr.size), "values": list(values)}


def _ratio(num: float | None, den: float | None) -> float | None:
    if num is None or den is None or not den > 0.0 or not math.isfinite(num):
        return None
    return float(num / den)


def _ordering(hodfc: Sequence[float | None], pid: Sequence[float | None]) -> str:
    """The paper's claim 'HODFC < PID' in the simulation, from the per-seed values (paired: seed k of
    both flew the same noise and disturbances): ``held`` / ``reversed`` by the means, with
    ``(not on every seed)`` when some seed's pair disagrees; ``n/a`` without a complete pair."""
    pairs = [(h, p) for h, p in zip(hodfc, pid, strict=True) if h is not None and p is not None]
    if not pairs:
        return "n/a"
    mh = sum(h for h, _ in pairs) / len(pairs)
    mp = sum(p for _, p in pairs) / len(pairs)
    if mh == mp:
        return "tie"
    verdict = "held" if mh < mp else "reversed"
    agree = all((h < p) == (mh < mp) for h, p in pairs)
    return verdict if agree else f"{verdict} (not on every seed)"


def analyse(suite: Suite, specs: Sequence[RunSpec], outcomes: Sequence[RunOutcome], *, controllers: Sequence[str],
            seeds: int, short: bool, out_dir: Path, interrupted: bool = False,
            started_utc: str | None = None, wall_s: float | None = None, jobs: int = 1) -> dict[str, Any]:
    """results.json: every run, and per scenario the statistics over seeds, ratios, the paper's numbers
    and whether the paper's ordering held. Reads nothing but the git commit (:func:`code_version`)."""
    runs = []
    for o in outcomes:
        runs.append({
            "scenario": o.spec.scenario.id, "controller": o.spec.controller, "seed": o.spec.seed,
            "dir": os.path.relpath(o.spec.run_dir, out_dir), "status": o.status, "error": o.error,
            "exit_code": o.exit_code, "wall_s": o.wall_s, "track_s": o.track_s, "metrics": o.metrics,
            "warnings": o.warnings, "disturbances_scheduled": len(o.spec.disturbances),
            "disturbances_heard": o.disturbances_heard, "disturbance_delays_s": o.disturbance_delays_s, "loop": o.loop, "attempts": o.attempts,
        })
    scen_out: dict[str, Any] = {}
    seen: list[str] = []
    for s in specs:
        if s.scenario.id not in seen:
            seen.append(s.scenario.id)
    for sid in seen:
        scenario = next(s.scenario for s in specs if s.scenario.id == sid)
        mine = [o for o in outcomes if o.spec.scenario.id == sid]
        duration = mine[0].spec.duration_s
        stats: dict[str, dict[str, dict[str, Any]]] = {}
        per_seed: dict[str, dict[str, dict[str, list[float | None]]]] = {}
        for ch in scenario.channels:
            stats[ch], per_seed[ch] = {}, {}
            for ctl in controllers:
                per_seed[ch][ctl] = {}
                stats[ch][ctl] = {}
                for m in METRICS:
                    vals: list[float | None] = []
                    for k in range(seeds):
                        run = next((x for x in mine if x.spec.controller == ctl and x.spec.seed == k), None)
                        v = (run.metrics.get(ch) or {}).get(m) if run is not None and run.ok else None
                        vals.append(v)
                    per_seed[ch][ctl][m] = vals
                    stats[ch][ctl][m] = _stats(vals)
        ratios: dict[str, dict[str, dict[str, Any]]] = {}
        for num, den in RATIO_PAIRS:
            if num not in controllers or den not in controllers:
                continue
            key = f"{num}/{den}"
            ratios[key] = {}
            for ch in scenario.channels:
                ratios[key][ch] = {}
                for m in METRICS:
                    sn, sd = stats[ch][num][m], stats[ch][den][m]
                    seedwise = [_ratio(a, b) for a, b in zip(per_seed[ch][num][m], per_seed[ch][den][m], strict=True)]
                    okr = [r for r in seedwise if r is not None]
                    ratios[key][ch][m] = {
                        "value": _ratio(sn["mean"] if sn else None, sd["mean"] if sd else None),
                        "per_seed": seedwise, "min": min(okr) if okr else None, "max": max(okr) if okr else None}
        ordering: dict[str, dict[str, str]] = {}
        if "hodfc" in controllers and "pid" in controllers:
            for ch in scenario.channels:
                ordering[ch] = {m: _ordering(per_seed[ch]["hodfc"][m], per_seed[ch]["pid"][m]) for m in METRICS}
        paper: dict[str, Any] | None = None
        if scenario.paper is not None:
            p = scenario.paper
            values = {c: getattr(p, c).as_dict() for c in CONTROLLERS if getattr(p, c) is not None}
            from_values = ({m: _ratio(values["pid"][m], values["hodfc"][m]) for m in METRICS}
                           if "pid" in values and "hodfc" in values else None)
            printed = p.printed_ratio.as_dict() if p.printed_ratio is not None else None
            mismatch = {}
            if printed is not None and from_values is not None:
                for m in METRICS:
                    fv = from_values[m]
                    mismatch[m] = fv is not None and abs(printed[m] - fv) > PRINTED_RATIO_TOL * fv
            paper = {"row": p.row, "channel": scenario.paper_channel, "values": values,
                     "ratio_from_values": from_values, "printed_ratio": printed, "printed_mismatch": mismatch}
        scen_out[sid] = {
            "title": scenario.title, "figures": scenario.figures, "table": scenario.table,
            "duration_s": duration, "channels": list(scenario.channels), "headline": scenario.channels[0],
            "disturbances": [{"t_s": t, "what": d} for t, d in mine[0].spec.disturbances],
            "disturbance_ends": [{"t_s": t, "what": d} for t, d in mine[0].spec.disturbance_ends],
            "disturbance_delay_max_s": max((d for o in mine for d in o.disturbance_delays_s), default=None),
            "stats": stats, "ratios": ratios, "ordering": ordering, "paper": paper,
            "runs": {"ok": sum(o.ok for o in mine), "total": len(mine)},
        }
    failed = [r for r in runs if r["status"] != "ok"]
    airframes = sorted({flight_airframe(s) for s in specs})
    gain_sets = sorted({str(s.config.get("gain_set") or "the scenario's") for s in specs})
    return {
        "suite": suite.name, "suite_file": str(suite.path), "title": suite.model.title, "about": suite.model.about,
        "airframe": ", ".join(airframes), "gain_set": "; ".join(gain_sets),
        "controllers": list(controllers), "seeds": list(range(seeds)), "short": short, "jobs": jobs,
        "started_utc": started_utc, "wall_s": wall_s, "interrupted": interrupted,
        "plant_overridden": bool(suite.model.defaults.get("sim"))
        or any(bool(s.scenario.config.get("sim")) for s in specs),
        "runs_total": len(runs), "runs_failed": len(failed), "code": code_version(), "scenarios": scen_out,
        "runs": runs, "figures": {},
    }


def flight_airframe(spec: RunSpec) -> str:
    """The plant airframe a flight flies: its ``sim.airframe``, else the plant's default."""
    from plant_sim.airframes import DEFAULT_AIRFRAME

    return str((spec.config.get("sim") or {}).get("airframe", DEFAULT_AIRFRAME))


# --- figures ----------------------------------------------------------------------------------------

#: The paper draws HODFC red and PID blue against a black reference.
COLOURS = {"hodfc": "tab:red", "pid": "tab:blue", "adrc": "tab:green"}
_TIME_CHANNELS = {"z": ("z_ref", "z", "u_z", "m", "m/s"), "yaw": ("yaw_ref", "yaw", "u_yaw", "rad", "rad/s"),
                  "x": ("x_ref", "x", "u_x", "m", "m/s"), "y": ("y_ref", "y", "u_y", "m", "m/s")}


def _track(run: Any) -> dict[str, np.ndarray]:
    c = run.columns
    sel = np.array([p == "track" for p in c["phase"]], dtype=bool)
    return {k: np.asarray(v)[sel] for k, v in c.items() if k != "phase"}


def plot_scenario(scenario_id: str, title: str, channels: Sequence[str], outcomes: Sequence[RunOutcome],
                  fig_dir: Path, disturbances: Sequence[tuple[float, str]] = ()) -> list[tuple[str, Path]]:
    """PNG figures of one scenario from the given runs (one per controller, usually seed 0): per time
    channel reference vs actual, error and control output (3 panels); for ``xy`` the path in the
    plane and in 3D. Returns ``(caption, path)``. Scheduled disturbances are dotted lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gcs.tools.report import load_run

    runs = []
    for o in outcomes:
        if o.ok:
            runs.append((o.spec.controller, _track(load_run(o.spec.run_dir))))
    if not runs:
        return []
    fig_dir.mkdir(parents=True, exist_ok=True)
    written: list[tuple[str, Path]] = []
    for ch in channels:
        if ch == "xy":
            written += _plot_plane(scenario_id, title, runs, fig_dir, plt)
            continue
        ref, act, cmd, unit, cunit = _TIME_CHANNELS[ch]
        fig, axes = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
        # The reference on top (zorder): a controller that tracks well would hide it.
        axes[0].plot(runs[0][1]["t"], runs[0][1][ref], "k--", lw=1.1, label="reference", zorder=5)
        for ctl, c in runs:
            err = c[ref] - c[act]
            if ch == "yaw":
                err = wrap_pi(err)
            col = COLOURS.get(ctl)
            axes[0].plot(c["t"], c[act], color=col, lw=1.0, label=ctl.upper())
            axes[1].plot(c["t"], err, color=col, lw=1.0, label=ctl.upper())
            axes[2].plot(c["t"], c[cmd], color=col, lw=1.0, label=ctl.upper())
        for t, what in disturbances:
            for ax in axes:
                ax.axvline(t, color="0.4", ls=":", lw=1.0)
            axes[0].annotate(what, (t, 0.97), xycoords=("data", "axes fraction"), xytext=(-3, 0),
                             textcoords="offset points", fontsize=7, rotation=90, va="top", ha="right", color="0.3")
        axes[0].set_ylabel(f"{ch} [{unit}]")
        axes[1].set_ylabel(f"error {ch}_r - {ch} [{unit}]")
        axes[2].set_ylabel(f"command u_{ch} [{cunit}]")
        axes[2].set_xlabel("t [s] (tracking phase)")
        axes[0].set_title(f"{scenario_id}: {title}", fontsize=9)
        for ax in axes:
            ax.grid(True, alpha=0.3)
        axes[0].legend(fontsize=8, loc="best")
        fig.tight_layout()
        p = fig_dir / f"{scenario_id}_{ch}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        written.append((f"{ch}: reference vs actual, error, control output", p))
    return written


def _plot_plane(scenario_id: str, title: str, runs: Sequence[tuple[str, dict[str, np.ndarray]]], fig_dir: Path,
                plt: Any) -> list[tuple[str, Path]]:
    c0 = runs[0][1]
    fig, ax = plt.subplots(figsize=(6.5, 6.5))
    ax.plot(c0["x_ref"], c0["y_ref"], "k--", lw=1.1, label="reference", zorder=5)
    for ctl, c in runs:
        ax.plot(c["x"], c["y"], color=COLOURS.get(ctl), lw=1.0, label=ctl.upper())
        ax.plot(c["x"][:1], c["y"][:1], "o", color=COLOURS.get(ctl), ms=4)
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{scenario_id}: the path in the x-y plane", fontsize=9)
    fig.tight_layout()
    p_xy = fig_dir / f"{scenario_id}_xy.png"
    fig.savefig(p_xy, dpi=100)
    plt.close(fig)
    fig = plt.figure(figsize=(7, 6))
    ax3 = fig.add_subplot(111, projection="3d")
    ax3.plot(c0["x_ref"], c0["y_ref"], c0["z_ref"], "k--", lw=1.1, label="reference", zorder=5)
    for ctl, c in runs:
        ax3.plot(c["x"], c["y"], c["z"], color=COLOURS.get(ctl), lw=1.0, label=ctl.upper())
    ax3.set_xlabel("x [m]")
    ax3.set_ylabel("y [m]")
    ax3.set_zlabel("z [m]")
    ax3.legend(fontsize=8)
    ax3.set_title(f"{scenario_id}: 3D path", fontsize=9)
    fig.tight_layout()
    p_3d = fig_dir / f"{scenario_id}_3d.png"
    fig.savefig(p_3d, dpi=100)
    plt.close(fig)
    return [("the path in the x-y plane", p_xy), ("the path in 3D", p_3d)]


# --- the report ---------------------------------------------------------------------------------------


def fmt(v: float | None) -> str:
    """A metric or ratio as the paper prints them (4 decimals; 1 decimal from 1000 on)."""
    if v is None or not math.isfinite(v):
        return "—"
    return f"{v:.1f}" if abs(v) >= 1000 else f"{v:.4f}"


def fmt_spread(v: float) -> str:
    """A standard deviation: like :func:`fmt`, but two significant digits when it would print as 0.0000."""
    return f"{v:.1e}" if 0.0 < abs(v) < 5e-5 else fmt(v)


def _cell(st: dict[str, Any] | None) -> str:
    if st is None:
        return "no result"
    if st["n"] > 1:
        return f"{fmt(st['mean'])} ± {fmt_spread(st['std'])}"
    return fmt(st["mean"])


def _ratio_cell(r: dict[str, Any] | None) -> str:
    if r is None or r.get("value") is None:
        return "—"
    n = sum(1 for v in r["per_seed"] if v is not None)
    if n > 1:
        return f"{fmt(r['value'])} ({fmt(r['min'])}–{fmt(r['max'])})"
    return fmt(r["value"])


#: What the report's caveat says of the plant, per airframe (``--airframe``).
PLANT_WORDS: dict[str, str] = {
    "indoor": "the default `indoor` airframe, a 0.55 kg Hummingbird-like quadrotor behind a PX4-like\n"
              "semi-autopilot (velocity and yaw-rate loops; it also holds the yaw angle itself), with mocap noise of\n"
              "0.3 mm / 2 mrad and 4 ms latency, in lockstep at 120 Hz",
    "heavy": "the `heavy` airframe, a 1.8 kg x500-like quadrotor with slow motors behind a PX4-like\n"
             "semi-autopilot, with mocap noise of 0.3 mm / 2 mrad and 4 ms latency, in lockstep at 120 Hz",
    "paper": "the `paper` platform: the indoor airframe's physics behind a semi-autopilot that is scaled,\n"
             "slower and delayed, with a hover wobble and the paper's mocap, calibrated so that PID with Table 2's\n"
             "gains reproduces the paper's PID column (plant_sim/README.md); HODFC took no part in the fit, so its\n"
             "numbers with Table 1 test the model",
}


def honesty_note(plant_overridden: bool, airframe: str = "indoor", gain_set: str = "paper") -> str:
    """The report's opening caveat. ``plant_overridden``: some scenario sets ``[sim]`` keys;
    ``airframe`` and ``gain_set``: what the flights flew."""
    plant = ("the plant is configured by the scenario file's [sim] tables (each flight's experiment_flight.toml "
             "has them), the same for every controller" if plant_overridden else
             "the plant is that airframe's configuration, the same for every controller")
    words = PLANT_WORDS.get(airframe, f"the `{airframe}` airframe(s) (plant_sim/README.md)")
    if gain_set.startswith("paper"):
        gains = ("The headline table uses the paper's gains unchanged (Table 1 for HODFC, Table 2 for PID); ADRC "
                 "is not in the paper and uses the project's default (controllers/defaults.py).")
    else:
        gains = (f"The gains are {gain_set}: each controller designed by gcs tune from the model it identified on "
                 "this plant, to the same bandwidth per channel (each flight's config.toml has the [tune] table).")
    return f"""\
**Read this first.** These numbers come from the project's software-in-the-loop plant, not from the
paper's ZY-B/P quadrotor: {words}. Absolute values and even orderings can differ from the paper's,
and the report says where. {gains} Nothing in the simulator was tuned to make a controller win:
{plant}, and every controller flies the same seeds (same mocap noise) with the same disturbances
scheduled at the same times (each scenario says if some were applied late). Where the paper leaves
a choice open (start state, disturbance sizes and times) the scenario file says what was chosen and
why. Improvement ratios are computed from the values ("PID/HODFC" > 1: HODFC better), never copied."""


def render_report(results: Mapping[str, Any]) -> str:
    """report.md from results.json's content (so the two always agree)."""
    ctls = list(results["controllers"])
    seeds = results["seeds"]
    lines = [f"# {results.get('title') or 'Experiment ' + results['suite']}", "",
             f"Airframe `{results.get('airframe') or 'indoor'}`; gains: {results.get('gain_set') or 'paper'}.", ""]
    if results.get("about"):
        lines += [results["about"], ""]
    when = results.get("started_utc") or "?"
    wall = results.get("wall_s")
    lines += [f"Suite `{results['suite']}` (`{results['suite_file']}`), controllers {', '.join(ctls)}, "
              f"seeds {', '.join(str(s) for s in seeds)}{', short version' if results['short'] else ''}; "
              f"started {when}" + (f", {wall / 60:.1f} min wall with --jobs {results.get('jobs', 1)}" if wall else "")
              + f". {results['runs_total'] - results['runs_failed']} of {results['runs_total']} flights completed.",
              ""]
    code = results.get("code")
    if code:
        dirty = code.get("dirty_files") or []
        lines += [f"Code: commit `{code['commit'][:12]}`" + (f" with {len(dirty)} uncommitted file(s): "
                                                            + ", ".join(f"`{f}`" for f in dirty) if dirty else "")
                  + ". Figures show seed 0.", ""]
    if results.get("interrupted"):
        lines += ["**Interrupted (Ctrl-C): flights that did not run are listed as such.**", ""]
    lines += [honesty_note(bool(results.get("plant_overridden")), str(results.get("airframe") or "indoor"),
                           str(results.get("gain_set") or "paper")), ""]
    if len(seeds) > 1:
        lines += [f"With {len(seeds)} seeds each cell is mean ± sample standard deviation over the seeds; a ratio "
                  "is the ratio of the means, with the range of the per-seed ratios in brackets.", ""]
    lines += _headline(results, ctls)
    lines += _failures(results)
    for sid, sc in results["scenarios"].items():
        lines += _scenario_section(sid, sc, ctls, results.get("figures", {}).get(sid, []))
    lines += _run_list(results)
    return "\n".join(lines) + "\n"


def _headline(results: Mapping[str, Any], ctls: Sequence[str]) -> list[str]:
    pairs = [f"{a}/{b}" for a, b in RATIO_PAIRS if a in ctls and b in ctls]
    head = ["scenario", "metric", *[c.upper() for c in ctls], *[p.upper() for p in pairs]]
    paper_cols = "pid/hodfc" in pairs
    if paper_cols:
        head += ["paper PID/HODFC", "paper's ordering (HODFC < PID)"]
    lines = [f"## Headline: every scenario, {'paper gains' if str(results.get('gain_set', 'paper')).startswith('paper') else 'tuned gains'}", "",
             "The headline channel of each scenario (z for height, yaw for yaw, the planar distance xy for the "
             "circle), over the tracking phase. Ratios > 1 mean the second controller did better. "
             "\"paper PID/HODFC\" is computed from the paper's own values.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for sid, sc in results["scenarios"].items():
        ch = sc["headline"]
        for m in METRICS:
            row = [f"{sid} ({ch})" if m == "mae" else "", m.upper()]
            row += [_cell(sc["stats"][ch][c][m]) for c in ctls]
            row += [_ratio_cell(sc["ratios"][p][ch][m]) for p in pairs]
            if paper_cols:
                paper = sc.get("paper")
                pv = (paper.get("ratio_from_values") or {}).get(m) if paper and paper["channel"] == ch else None
                row += [fmt(pv), sc["ordering"].get(ch, {}).get(m, "n/a")]
            lines.append("| " + " | ".join(row) + " |")
    return [*lines, ""]


def _failures(results: Mapping[str, Any]) -> list[str]:
    bad = [r for r in results["runs"] if r["status"] != "ok"]
    if not bad:
        return []
    lines = [f"## Failed flights ({len(bad)})", "", "| flight | status | error |", "|---|---|---|"]
    for r in bad:
        err = (r.get("error") or "").replace("|", "\\|").replace("\n", " ")
        lines.append(f"| {r['scenario']}/{r['controller']}/seed{r['seed']} (`{r['dir']}`) | {r['status']} | {err} |")
    return [*lines, ""]


def _scenario_section(sid: str, sc: Mapping[str, Any], ctls: Sequence[str], figures: Sequence[Mapping[str, str]]) -> list[str]:
    where = ", ".join(x for x in (sc.get("figures"), sc.get("table")) if x)
    lines = [f"## {sid}: {sc.get('title', '')}" + (f" ({where})" if where else ""), "",
             f"Tracking phase {sc['duration_s']:g} s; {sc['runs']['ok']} of {sc['runs']['total']} flights completed."]
    if sc["disturbances"]:
        lines.append("Disturbances (track-phase time): " + "; ".join(d["what"] for d in sc["disturbances"]) + ".")
        late = sc.get("disturbance_delay_max_s")
        if isinstance(late, int | float) and late > LATE_AFTER_S:
            lines.append(f"**Not exactly repeatable:** some flights heard their disturbances up to {late * 1000:.0f} ms "
                         "after the scheduled time (gcs fly sends them off the lockstep clock; see the flights' notes), "
                         "so the controllers did not all get them at the same instant.")
    lines.append("")
    paper: Mapping[str, Any] = sc.get("paper") or {}
    pairs = [f"{a}/{b}" for a, b in RATIO_PAIRS if a in ctls and b in ctls]
    for ch in sc["channels"]:
        with_paper = bool(paper) and paper["channel"] == ch
        head = ["controller", f"MAE [{UNITS[ch]}]", f"IAE [{UNITS[ch]}·s]", f"ITAE [{UNITS[ch]}·s²]"]
        if with_paper:
            head += ["paper MAE", "paper IAE", "paper ITAE"]
        title = f"**{ch}**" + (f" — the paper's row \"{paper['row']}\"" if with_paper else "")
        lines += [title, "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for c in ctls:
            row = [c.upper(), *[_cell(sc["stats"][ch][c][m]) for m in METRICS]]
            if with_paper:
                pv = paper["values"].get(c)
                row += [fmt(pv[m]) if pv else "—" for m in METRICS]
            lines.append("| " + " | ".join(row) + " |")
        for p in pairs:
            row = [f"ratio {p.upper()}", *[_ratio_cell(sc["ratios"][p][ch][m]) for m in METRICS]]
            if with_paper:
                fv = paper.get("ratio_from_values") if p == "pid/hodfc" else None
                row += [fmt(fv[m]) if fv else "—" for m in METRICS]
            lines.append("| " + " | ".join(row) + " |")
        if with_paper and paper.get("printed_ratio"):
            row = ["paper's printed PID/HODFC", "", "", ""]
            row += [fmt(paper["printed_ratio"][m]) + (" (!)" if paper["printed_mismatch"].get(m) else "")
                    for m in METRICS]
            lines.append("| " + " | ".join(row) + " |")
        if ch in sc["ordering"]:
            lines += ["", "Paper's ordering HODFC < PID: " + ", ".join(f"{m.upper()} {sc['ordering'][ch][m]}"
                                                                    for m in METRICS) + "."]
        if with_paper:
            for m, bad in (paper.get("printed_mismatch") or {}).items():
                if bad:
                    lines += ["", f"(!) The paper prints {fmt(paper['printed_ratio'][m])} as the {m.upper()} ratio, "
                                  f"but its own values give {fmt(paper['values']['pid'][m])} / "
                                  f"{fmt(paper['values']['hodfc'][m])} = {fmt(paper['ratio_from_values'][m])}; "
                                  "the tables here use the ratio computed from the values."]
        lines.append("")
    for fig in figures:
        lines += [f"![{sid} {fig['caption']}]({fig['path']})", ""]
    return lines


def _run_list(results: Mapping[str, Any]) -> list[str]:
    lines = ["## Flights", "", "Every flight's recording (samples.parquet, metrics.json, flight.rrd, truth.csv, "
             "config.toml, events.jsonl) is in its folder; `gcs report DIR...` and `gcs replay DIR` read them.", "",
             "| flight | status | wall s | sim speed | notes |", "|---|---|---|---|---|"]
    for r in results["runs"]:
        speed = (r.get("loop") or {}).get("speedup")
        notes = "; ".join([*(r.get("warnings") or []), *([r["error"]] if r.get("error") else [])])
        notes = notes.replace("|", "\\|").replace("\n", " ")
        lines.append(f"| `{r['dir']}` | {r['status']} | {r['wall_s']:.1f} | "
                     f"{f'{speed:.1f}x' if isinstance(speed, int | float) else '—'} | {notes} |")
    return [*lines, ""]


# --- the whole experiment ------------------------------------------------------------------------------


@dataclass
class ExperimentResult:
    out_dir: Path
    results: dict[str, Any]
    outcomes: list[RunOutcome]
    interrupted: bool

    @property
    def failed(self) -> list[RunOutcome]:
        return [o for o in self.outcomes if not o.ok]

    @property
    def report_path(self) -> Path:
        return self.out_dir / "report.md"


def write_outputs(suite: Suite, specs: Sequence[RunSpec], outcomes: Sequence[RunOutcome], *, out_dir: Path,
                  controllers: Sequence[str], seeds: int, short: bool, interrupted: bool = False,
                  started_utc: str | None = None, wall_s: float | None = None, jobs: int = 1) -> dict[str, Any]:
    """Analyse, draw the figures (from each scenario's first seed), write results.json and report.md."""
    out_dir = Path(out_dir).resolve()
    results = analyse(suite, specs, outcomes, controllers=controllers, seeds=seeds, short=short, out_dir=out_dir,
                      interrupted=interrupted, started_utc=started_utc, wall_s=wall_s, jobs=jobs)
    fig_dir = out_dir / "figures"
    for sid, sc in results["scenarios"].items():
        first = [o for o in outcomes if o.spec.scenario.id == sid and o.spec.seed == 0]
        figs = plot_scenario(sid, sc["title"], sc["channels"], first, fig_dir,
                             [(d["t_s"], d["what"]) for d in sc["disturbances"] + sc["disturbance_ends"]])
        results["figures"][sid] = [{"caption": cap, "path": os.path.relpath(p, out_dir)} for cap, p in figs]
    out_dir.mkdir(parents=True, exist_ok=True)
    results = {**format_fields(EXPERIMENT_FORMAT), **results}
    (out_dir / "results.json").write_text(json.dumps(results, indent=1, default=_json_default) + "\n",
                                          encoding="utf-8")
    (out_dir / "report.md").write_text(render_report(results), encoding="utf-8")
    return results


def code_version() -> dict[str, Any] | None:
    """``{"commit", "dirty_files"}`` of the git checkout this package runs from (None: not a checkout),
    so that a results.json says which code produced it."""
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=10, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty_files": sorted(ln[3:] for ln in status.splitlines() if ln.strip())}


def _json_default(v: Any) -> Any:
    if isinstance(v, np.floating | np.integer):
        return v.item()
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"cannot write {type(v).__name__} to JSON")


def run_experiment(suite: Suite, specs: Sequence[RunSpec], *, out_dir: Path, controllers: Sequence[str],
                   seeds: int, short: bool = False, jobs: int = 1, runner: FlightRunner | None = None,
                   on_event: EventFn | None = None, report_only: bool = False) -> ExperimentResult:
    """Fly ``specs`` (from :func:`plan_runs`), then write report.md, results.json and the figures
    into ``out_dir``. Does not raise for failed flights (see :attr:`ExperimentResult.failed`).

    ``report_only``: fly nothing; rebuild the outputs from the recordings already in ``out_dir``
    (keeping the earlier results.json's start time, wall time and jobs)."""
    started: str | None = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    t0 = time.monotonic()
    if report_only:
        prev = check_report_only(suite, specs, out_dir=Path(out_dir), controllers=controllers, seeds=seeds,
                                 short=short)
        outcomes, interrupted = [reload_outcome(s) for s in specs], False
        check_not_worse(prev, outcomes, Path(out_dir))
        started, wall, jobs = prev.get("started_utc"), prev.get("wall_s"), int(prev.get("jobs") or jobs)
        walls = {r.get("dir"): r.get("wall_s") for r in prev.get("runs", []) if isinstance(r, dict)}
        for o in outcomes:
            w = walls.get(os.path.relpath(o.spec.run_dir, Path(out_dir).resolve()))
            if isinstance(w, int | float):
                o.wall_s = float(w)
    else:
        outcomes, interrupted = fly_all(specs, jobs=jobs, runner=runner, on_event=on_event)
        wall = time.monotonic() - t0
    results = write_outputs(suite, specs, outcomes, out_dir=out_dir, controllers=controllers, seeds=seeds,
                            short=short, interrupted=interrupted, started_utc=started, wall_s=wall, jobs=jobs)
    return ExperimentResult(Path(out_dir).resolve(), results, list(outcomes), interrupted)


class ExperimentFolderError(UserFacingError, ValueError):
    """An --out folder that the command must not write into, or whose recordings are not what was asked."""


def check_out_dir(out_dir: Path) -> None:
    """An experiment flies into a new or empty folder only: never over another experiment's flights
    (report.md, results.json, runs/), nor into a folder of other files."""
    from gcs.record.recordings import kind_of

    out_dir = Path(out_dir)
    kind = kind_of(out_dir)
    if kind in ("missing", "empty"):
        if kind == "missing":
            probe = out_dir.parent
            while not probe.exists() and probe.parent != probe:
                probe = probe.parent
            if not probe.is_dir():
                raise ExperimentFolderError(f"cannot make --out {out_dir}: {probe} is a file, not a folder")
        return
    if kind == "file":
        raise ExperimentFolderError(f"--out {out_dir} is a file, not a folder")
    if kind == "experiment":
        raise ExperimentFolderError(f"--out {out_dir} holds an experiment already (results.json, runs/): an "
                                    "experiment never flies over another; give a new --out, or add --report-only to "
                                    "redraw its report from its recordings")
    raise ExperimentFolderError(f"--out {out_dir} is not empty (and holds no experiment): give a new or empty folder")


def _missing_out(out_dir: Path) -> ExperimentFolderError:
    return ExperimentFolderError(f"--out {out_dir} does not exist: --report-only redraws the report of an "
                                 "experiment folder")


def check_tables_folder(out_dir: Path, tables: Sequence[Table]) -> None:
    """Before ``--report-only`` redraws several tables: ``out_dir`` holds at least one of their folders
    (``OUT/<table.id>/``). Raises :class:`ExperimentFolderError` saying what the folder is instead."""
    from gcs.record.recordings import kind_of

    out_dir = Path(out_dir)
    if kind_of(out_dir) == "missing":
        raise _missing_out(out_dir)
    if any((out_dir / t.id).is_dir() for t in tables):
        return
    if (out_dir / "results.json").is_file():
        raise ExperimentFolderError(f"--out {out_dir} holds one table, not the {len(tables)} tables: give the "
                                    "--airframe and --gains it flew")
    raise ExperimentFolderError(f"--out {out_dir} holds no experiment (no results.json) and none of the tables' "
                                f"folders ({', '.join(t.id for t in tables)}): --report-only redraws the report "
                                "of an experiment folder")


def check_report_only(suite: Suite, specs: Sequence[RunSpec], *, out_dir: Path, controllers: Sequence[str],
                      seeds: int, short: bool) -> dict[str, Any]:
    """Before ``--report-only`` reads or writes anything: ``out_dir`` is an experiment (its
    results.json, of format ``gcs-experiment``), of the suite, controllers, seeds and ``--short``
    asked for, and every planned flight that it holds was flown with the configuration the plan gives
    it now. Returns the existing results.json. Raises :class:`ExperimentFolderError` naming what differs."""
    from gcs.core.config import toml_dumps
    from gcs.record.recordings import NotARecording, check_format, kind_of, read_json_object

    out_dir = Path(out_dir)
    kind = kind_of(out_dir)
    if kind == "missing":
        raise _missing_out(out_dir)
    results = out_dir / "results.json"
    if not results.is_file():
        raise ExperimentFolderError(f"--out {out_dir} holds no experiment (no results.json): --report-only redraws "
                                    "the report of an experiment folder")
    try:
        prev = read_json_object(results)
        check_format(prev, results, EXPERIMENT_FORMAT)
    except NotARecording as exc:
        raise ExperimentFolderError(str(exc)) from None
    if "format" not in prev and not isinstance(prev.get("runs"), list):  # written before the format key: by its keys
        raise ExperimentFolderError(f"{results} is not a gcs experiment's results (no format, no runs)")
    differ: list[str] = []
    if prev.get("suite") not in (None, suite.name):
        differ.append(f"it is of the suite {prev.get('suite')!r}, not {suite.name!r}")
    if isinstance(prev.get("short"), bool) and prev["short"] != short:
        differ.append("it is a --short run: add --short" if prev["short"] else "it is a full run: leave out --short")
    if isinstance(prev.get("controllers"), list) and list(prev["controllers"]) != list(controllers):
        differ.append(f"it flew --controllers {','.join(map(str, prev['controllers']))}, not {','.join(controllers)}")
    if isinstance(prev.get("seeds"), list) and len(prev["seeds"]) != seeds:
        differ.append(f"it flew --seeds {len(prev['seeds'])}, not {seeds}")
    if isinstance(prev.get("scenarios"), dict):
        had, asked = sorted(prev["scenarios"]), sorted({s.scenario.id for s in specs})
        if had != asked and not differ:
            differ.append(f"it holds the scenarios {', '.join(had)}, not {', '.join(asked)} (--scenario)")
    if differ:
        raise ExperimentFolderError(f"--report-only: the recordings in {out_dir} are not the experiment asked for: "
                                    + "; ".join(differ))
    present = 0
    for spec in specs:
        flown = spec.run_dir / FLIGHT_CONFIG_FILE
        if not flown.is_file():
            continue
        present += 1
        try:
            data = tomllib.loads(flown.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ExperimentFolderError(f"--report-only: {flown} cannot be read: {exc}") from None
        # As the runner writes it (TOML leaves out what is None).
        want = _comparable(tomllib.loads(toml_dumps(spec.config)))
        data = _comparable(data)
        if data != want:
            keys = sorted(k for k in set(data) | set(want) if data.get(k) != want.get(k))
            raise ExperimentFolderError(f"--report-only: {spec.label} in {out_dir} was flown with another "
                                        f"configuration than the one asked for ({', '.join(keys)} differ)")
    if not present:
        scenarios = ", ".join(sorted({s.scenario.id for s in specs}))
        raise ExperimentFolderError(f"--report-only: {out_dir} holds none of the {len(specs)} flight(s) of {scenarios} "
                                    "asked for")
    return prev


def _comparable(flight: Mapping[str, Any]) -> dict[str, Any]:
    """A flight's configuration without what says only where it ran: its ports and its recording folder
    (an experiment folder may have been moved)."""
    out = {k: v for k, v in flight.items() if k != "record"}
    for section, keys in (("mavlink", ("connection",)), ("zenoh", ("connect", "listen"))):
        rest = {k: v for k, v in dict(out.pop(section, None) or {}).items() if k not in keys}
        if rest:
            out[section] = rest
    return out


def check_not_worse(prev: Mapping[str, Any], outcomes: Sequence[RunOutcome], out_dir: Path) -> None:
    """Refuse to replace a report whose results.json counts more completed flights than the recordings
    give now (a recording removed or damaged since): the better report is kept, nothing is written."""
    runs = prev.get("runs")
    if not isinstance(runs, list):
        return
    before = sum(1 for r in runs if isinstance(r, dict) and r.get("status") == "ok")
    now = sum(1 for o in outcomes if o.ok)
    if now < before:
        lost = [o.spec.label for o in outcomes if not o.ok]
        raise ExperimentFolderError(f"--report-only: the recordings in {out_dir} give {now} completed flight(s) where "
                                    f"its report counts {before} (not ok now: {', '.join(lost[:5])}"
                                    f"{', ...' if len(lost) > 5 else ''}): the report is not replaced")


def default_out_dir(suite_name: str, short: bool, now_utc: datetime | None = None) -> Path:
    """``experiments/<UTC yyyymmddTHHMMSSZ>_<suite>[_short]`` (``-2``, ``-3``... if taken)."""
    now = now_utc or datetime.now(UTC)
    base = f"{now:%Y%m%dT%H%M%SZ}_{re.sub(r'[^A-Za-z0-9._-]+', '-', suite_name)}{'_short' if short else ''}"
    cand, n = Path("experiments") / base, 2
    while cand.exists():
        cand, n = Path("experiments") / f"{base}-{n}", n + 1
    return cand


def headline_rows(results: Mapping[str, Any]) -> Iterable[list[str]]:
    """Rows (scenario, metric, one cell per controller, PID/HODFC, ordering) for a terminal table."""
    ctls = results["controllers"]
    for sid, sc in results["scenarios"].items():
        ch = sc["headline"]
        for m in METRICS:
            r = (sc["ratios"].get("pid/hodfc") or {}).get(ch, {}).get(m)
            yield [f"{sid} ({ch})" if m == "mae" else "", m.upper(), *[_cell(sc["stats"][ch][c][m]) for c in ctls],
                   _ratio_cell(r), sc["ordering"].get(ch, {}).get(m, "n/a")]


# --- several headline tables: one experiment folder each, one report over them -------------------

#: The paper's tracking scenarios (the reference moves): HODFC against ADRC is judged on these.
TRACKING_SCENARIOS: tuple[str, ...] = ("sine-height", "sine-yaw", "circle")
#: Agreement asked of the `paper` platform: PID with Table 2 within this of the paper's MAE, HODFC
#: with Table 1 within the second (it is not fitted).
PID_AGREEMENT, HODFC_AGREEMENT = 0.25, 0.35


def _mae(sc: Mapping[str, Any], ch: str, ctl: str) -> float | None:
    st = ((sc.get("stats") or {}).get(ch) or {}).get(ctl) or {}
    mae = st.get("mae") if isinstance(st, Mapping) else None
    return float(mae["mean"]) if isinstance(mae, Mapping) and mae.get("mean") is not None else None


def _paper_mae(sc: Mapping[str, Any], ctl: str) -> float | None:
    paper = sc.get("paper") or {}
    v = (paper.get("values") or {}).get(ctl)
    return float(v["mae"]) if v else None


def _circle_axes_mae(sc: Mapping[str, Any], ctl: str) -> float | None:
    """The mean of the x and y MAE of a planar headline (the paper's circle reading per axis)."""
    ex, ey = _mae(sc, "x", ctl), _mae(sc, "y", ctl)
    return None if ex is None or ey is None else 0.5 * (ex + ey)


def table_rows(results: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Per scenario (and, for a planar headline, per axis too) the MAE of each controller, the paper's,
    and whether HODFC < PID held, for the headline table of a set of tables."""
    ctls = list(results["controllers"])
    rows: list[dict[str, Any]] = []
    for sid, sc in results["scenarios"].items():
        ch = sc["headline"]
        paper = {c: _paper_mae(sc, c) for c in ("hodfc", "pid")}
        channels = [ch]
        if ch == "xy":
            # The paper's circle metric is ambiguous: its 0.324 m is nearer the per-axis errors.
            channels += [c for c in ("x", "y") if c in sc["channels"]]
        for c in channels:
            mae = {ctl: _mae(sc, c, ctl) for ctl in ctls}
            rows.append({"scenario": sid, "channel": c, "headline": c == ch, "mae": mae, "paper": paper,
                         "ordering": (sc.get("ordering") or {}).get(c, {}).get("mae", "n/a")})
        if ch == "xy" and all(c in sc["channels"] for c in ("x", "y")):
            mean = {ctl: _circle_axes_mae(sc, ctl) for ctl in ctls}
            rows.append({"scenario": sid, "channel": "mean of x, y", "headline": False, "mae": mean, "paper": paper,
                         "ordering": "n/a"})
    return rows


def _rel(sim: float | None, paper: float | None) -> float | None:
    return None if sim is None or paper is None or paper == 0 else sim / paper - 1.0


TIE = 0.02
"""Two MAE within this fraction of the larger are a tie in a table's reading: seeds differ by more."""


def _tied(a: float | None, b: float | None) -> bool:
    return a is not None and b is not None and abs(a - b) <= TIE * max(abs(a), abs(b))


def reading(table: Table, results: Mapping[str, Any]) -> list[str]:
    """The table's honest reading: what its numbers say, in sentences, computed from them. MAE within
    :data:`TIE` of each other count as a tie, not as an ordering."""
    ctls = list(results["controllers"])
    scen = results["scenarios"]
    out: list[str] = []
    if "hodfc" in ctls and "pid" in ctls:
        maes = {sid: (_mae(sc, sc["headline"], "hodfc"), _mae(sc, sc["headline"], "pid")) for sid, sc in scen.items()}
        ties = [sid for sid, (h, p) in maes.items() if _tied(h, p)]
        held = [sid for sid, sc in scen.items() if sid not in ties and str(
            (sc.get("ordering") or {}).get(sc["headline"], {}).get("mae", "")).startswith("held")]
        rev = [sid for sid in scen if sid not in held and sid not in ties]
        cells = [(sid, m) for sid, sc in scen.items() for m in METRICS
                 if str((sc.get("ordering") or {}).get(sc["headline"], {}).get(m, "")).startswith("held")]
        out.append(f"HODFC beats PID in MAE in {len(held)} of {len(scen)} scenarios"
                   + (f", ties with it (within {TIE * 100:.0f} %) in {', '.join(ties)}" if ties else "")
                   + (f", loses in {', '.join(rev)}" if rev else "")
                   + f"; the paper's ordering holds in {len(cells)} of {3 * len(scen)} MAE/IAE/ITAE cells.")
        if table.gains != "paper" and len(ties) * 2 >= len(scen):
            out.append("Tuned, HODFC and PID are the same loop: gcs tune places the same poles for both "
                       "(HODFC's PID form), so their differences are the seeds'.")
    if table.gains == "paper" and table.airframe == "paper":
        for ctl, tol in (("pid", PID_AGREEMENT), ("hodfc", HODFC_AGREEMENT)):
            if ctl not in ctls:
                continue
            rels = {sid: _rel(_mae(sc, sc["headline"], ctl), _paper_mae(sc, ctl)) for sid, sc in scen.items()}
            inside = [sid for sid, r in rels.items() if r is not None and abs(r) <= tol]
            outside = []
            for sid, r in rels.items():
                if r is None or abs(r) <= tol:
                    continue
                axes = (_rel(_circle_axes_mae(scen[sid], ctl), _paper_mae(scen[sid], ctl))
                        if scen[sid]["headline"] == "xy" else None)
                outside.append(f"{sid} {r * 100:+.0f} %" + (f" (planar; per axis {axes * 100:+.0f} %)"
                                                           if axes is not None else ""))
            what = "calibrated on it" if ctl == "pid" else "not fitted: a test of the platform model"
            out.append(f"{ctl.upper()} ({what}) is within ±{tol * 100:.0f} % of the paper's MAE in {len(inside)} of "
                       f"{len(rels)} scenarios" + (f"; outside: {', '.join(outside)}" if outside else "") + ".")
    if table.gains != "paper" and "hodfc" in ctls and "adrc" in ctls:
        tracked = [sid for sid in TRACKING_SCENARIOS if sid in scen]
        pairs = {sid: (_mae(scen[sid], scen[sid]["headline"], "hodfc"), _mae(scen[sid], scen[sid]["headline"], "adrc"))
                 for sid in tracked}
        worse = [sid for sid, (h, a) in pairs.items() if not _tied(h, a) and (h or 0.0) > (a or math.inf)]
        if tracked:
            out.append(f"On the tracking scenarios ({', '.join(tracked)}) HODFC's MAE is at or below ADRC's "
                       + ("in every one (a tie counts as at)." if not worse else f"except in {', '.join(worse)}: "
                          "ADRC's observer estimates the autopilot's lag as a disturbance, HODFC's feed-forward "
                          "inverts the lag's model; where the model is off the observer can win."))
    if table.gains != "paper" and "static-height" in scen and "hodfc" in ctls and "pid" in ctls:
        h, p = _mae(scen["static-height"], "z", "hodfc"), _mae(scen["static-height"], "z", "pid")
        if h is not None and p is not None:
            out.append(f"Static height: HODFC {h:.4f} m against PID {p:.4f} m (the same placed poles; HODFC's "
                       "restart keeps the step's proportional share and its clamp anti-windup the climb limit).")
    if table.gains == "paper" and table.airframe != "paper":
        out.append("The default SITL's semi-autopilot is kinder than the paper's platform (a unity-gain velocity loop "
                   "of 0.2-0.3 s, 4 ms of mocap latency), so PID's static steps come out better than the paper's and "
                   "the paper's ordering can reverse there; Table 1's x/y gains put HODFC's slow closed-loop poles at "
                   "-0.19 and -0.57 rad/s on a velocity-commanded plant, so it lags the circle.")
    return out


def render_tables_report(title: str, entries: Sequence[tuple[Table, Mapping[str, Any], str]]) -> str:
    """The report over several tables: one headline table per (airframe, gain set), MAE of the headline
    channel (per axis too for the circle) beside the paper's values, with each table's reading; the
    full tables, figures and flights are in each table's own report (``rel/report.md``)."""
    lines = [f"# {title}", "", "Three headline tables of the same scenarios: the paper's gains on the default SITL, "
             "the paper's gains on the `paper` platform (calibrated on PID), and every controller tuned by "
             "`gcs tune` on that platform. Each table's own report has IAE and ITAE, the ratios, the figures and "
             "every flight.", ""]
    for i, (table, results, rel) in enumerate(entries, start=1):
        ctls = list(results["controllers"])
        lines += [f"## {i}. {table.title[0].upper() + table.title[1:]}", "",
                  f"Airframe `{results.get('airframe')}`, gains: {results.get('gain_set')}; "
                  f"{results['runs_total'] - results['runs_failed']} of {results['runs_total']} flights completed. "
                  f"Full report: [{rel}/report.md]({rel}/report.md).", ""]
        head = ["scenario (channel)", *[f"{c.upper()} MAE" for c in ctls], "paper HODFC", "paper PID"]
        if table.airframe == "paper" and table.gains == "paper":
            head += ["HODFC vs paper", "PID vs paper"]
        head += ["HODFC < PID"]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for row in table_rows(results):
            cells = [f"{row['scenario']} ({row['channel']})" if row["headline"] else f"↳ {row['channel']}"]
            cells += [fmt(row["mae"].get(c)) for c in ctls]
            cells += [fmt(row["paper"]["hodfc"]), fmt(row["paper"]["pid"])]
            if table.airframe == "paper" and table.gains == "paper":
                for c in ("hodfc", "pid"):
                    r = _rel(row["mae"].get(c), row["paper"][c])
                    cells.append("—" if r is None else f"{r * 100:+.0f} %")
            tie = row["ordering"] != "n/a" and _tied(row["mae"].get("hodfc"), row["mae"].get("pid"))
            cells.append(f"tie (within {TIE * 100:.0f} %)" if tie else str(row["ordering"]))
            lines.append("| " + " | ".join(cells) + " |")
        lines += ["", "**Reading.** " + " ".join(reading(table, results)), ""]
    return "\n".join(lines) + "\n"


def write_tables_outputs(out_dir: Path, title: str,
                         entries: Sequence[tuple[Table, Mapping[str, Any], str]]) -> Path:
    """The report over several tables (report.md) and its index (results.json: each table's id,
    airframe, gain set, folder and headline rows)."""
    out_dir = Path(out_dir)
    index = {**format_fields(EXPERIMENT_FORMAT), "title": title, "tables": [
        {"id": t.id, "title": t.title, "airframe": t.airframe, "gains": t.gains, "feedforward": t.feedforward,
         "gain_set": r.get("gain_set"), "dir": rel, "runs_total": r["runs_total"], "runs_failed": r["runs_failed"],
         "rows": table_rows(r), "reading": reading(t, r)} for t, r, rel in entries]}
    (out_dir / "results.json").write_text(json.dumps(index, indent=1, default=_json_default) + "\n", encoding="utf-8")
    path = out_dir / "report.md"
    path.write_text(render_tables_report(title, entries), encoding="utf-8")
    return path
