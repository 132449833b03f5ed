"""The flight configuration: typed, validated, loaded from TOML with dotted-key overrides.

Every section is a frozen pydantic model that forbids unknown keys, so a typo in
a lab's TOML file is an error that names the key instead of a silently ignored
setting. :func:`load_config` is the only entry point the CLI needs::

    cfg = load_config(Path("lab.toml"), {"loop.rate_hz": 100, "controller": "pid"})

Problems come back as one :class:`ConfigError` holding one sentence per problem,
each naming the dotted key, the value and what is allowed, e.g.
``config: limits.max_xy_speed_mps = -1.0: must be > 0``.

``gcs/data/default.toml`` is a commented example holding every key with its
default; :meth:`FlightConfig.resolved_dict` / :func:`toml_dumps` write the
configuration a flight actually used into its recording, loadable again with
``gcs fly --config``.

Units are in the key names (``_m``, ``_mps``, ``_radps``, ``_s``, ``_hz``);
positions are ENU (x east, y north, z up), metres.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from gcs import simproto
from gcs.errors import UserFacingError
from gcs.zenoh_conf import DEFAULT_ENDPOINT, ZenohOptions, check_endpoint

ControllerName = Literal["hodfc", "pid", "adrc"]
Channel = Literal["z", "yaw", "x", "y"]
CHANNELS: tuple[str, ...] = ("z", "yaw", "x", "y")

_MODEL_CONFIG = ConfigDict(extra="forbid", frozen=True)
_NO_OVERRIDES: Mapping[str, Any] = MappingProxyType({})


class _FieldProblems(ValueError):
    """Raised by a section's cross-field check: ``items`` are (key inside the section, value, reason)."""

    def __init__(self, items: list[tuple[str, Any, str]]) -> None:
        super().__init__("; ".join(f"{k} = {v!r}: {r}" for k, v, r in items))
        self.items = items


class ConfigError(UserFacingError, ValueError):
    """A configuration that cannot be flown. ``problems`` holds one sentence per problem."""

    def __init__(self, problems: list[str] | str) -> None:
        self.problems: list[str] = [problems] if isinstance(problems, str) else list(problems)
        super().__init__("\n".join(self.problems))


# --- sections ------------------------------------------------------------------


class TrajectoryConfig(BaseModel):
    """Which reference to track (see :mod:`gcs.trajectories` for names and parameters)."""

    model_config = _MODEL_CONFIG

    name: str = "hover"
    #: Length of the tracking phase, s. ``None``: the trajectory's own default.
    duration_s: float | None = Field(default=None, gt=0.0, allow_inf_nan=False)
    #: Trajectory parameters by name (radius_m, omega_radps, height_m, ...).
    params: dict[str, float] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _check_trajectory(self) -> TrajectoryConfig:
        # Building it checks the name and every parameter; the error lists what is allowed.
        from gcs.trajectories import make_trajectory

        make_trajectory(self.name, self.params)
        return self


class SourceConfig(BaseModel):
    """One mocap source: a Zenoh key expression carrying PoseStamped CDR.

    The pose is converted from ``frame`` to ENU (:func:`gcs.frames.source_to_enu`),
    then the source's world frame is aligned to ours:
    ``p_enu = Rz(yaw_offset_rad) @ p + offset_enu_m`` and
    ``q_enu = qz(yaw_offset_rad) * q`` (quaternions x, y, z, w).
    ``sigma_m`` is the source's position noise (1 sigma, m); the fusion weights
    it by ``1 / sigma_m**2``.
    """

    model_config = _MODEL_CONFIG

    key: str = Field(min_length=1)
    frame: Literal["enu", "ned", "yup"] = "enu"
    sigma_m: float = Field(default=0.001, gt=0.0, allow_inf_nan=False)
    offset_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_offset_rad: float = Field(default=0.0, ge=-math.pi, le=math.pi)
    #: Display name in health reports; ``None``: the key.
    name: str | None = None

    @field_validator("offset_enu_m")
    @classmethod
    def _finite_offset(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(c) for c in v):
            raise ValueError("must be three finite numbers (m)")
        return v

    @property
    def label(self) -> str:
        """``name`` if given, else the key."""
        return self.name if self.name is not None else self.key


_CONNECTION_RE = re.compile(r"^(udpin|udpout|udp|udpbcast|tcp|tcpin):[^:]+:\d{1,5}$")


class MavlinkConfig(BaseModel):
    """The MAVLink link to the autopilot (pymavlink connection strings)."""

    model_config = _MODEL_CONFIG

    #: ``udpin:HOST:PORT`` (we listen), ``udpout:``, ``tcp:``, ``tcpin:``, or a serial
    #: device such as ``/dev/ttyACM0,921600``.
    connection: str = "udpin:127.0.0.1:14550"
    source_system: int = Field(default=245, ge=1, le=255)
    source_component: int = Field(default=190, ge=1, le=255)
    #: System id to command; ``None``: the first autopilot heard.
    target_system: int | None = Field(default=None, ge=1, le=255)
    odometry: Literal["odometry", "vision_position_estimate", "none"] = "odometry"
    odometry_rate_hz: float = Field(default=30.0, ge=30.0, le=50.0)
    command_timeout_s: float = Field(default=1.0, gt=0.0, le=30.0)
    command_retries: int = Field(default=3, ge=0, le=20)
    heartbeat_timeout_s: float = Field(default=5.0, gt=0.0, le=120.0)
    #: File holding the MAVLink 2 signing secret; ``None``: unsigned.
    signing_key: Path | None = None

    @field_validator("connection")
    @classmethod
    def _check_connection(cls, v: str) -> str:
        if _CONNECTION_RE.match(v) or v.startswith(("/dev/", "COM")):
            return v
        raise ValueError(
            "must be a pymavlink connection string such as udpin:127.0.0.1:14550, "
            "udpout:HOST:PORT, tcp:HOST:PORT or a serial device /dev/ttyACM0,921600"
        )


class ZenohSection(BaseModel):
    """Zenoh session endpoints. Peer mode, multicast scouting off (see :mod:`gcs.zenoh_conf`).

    ``extra`` holds further Zenoh config keys by JSON5 path (TLS, auth, LAN
    scouting): e.g. ``{"scouting/multicast/enabled" = true}``.
    """

    model_config = _MODEL_CONFIG

    connect: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT])
    listen: list[str] = Field(default_factory=list)
    extra: dict[str, Any] = Field(default_factory=dict)

    @field_validator("connect", "listen")
    @classmethod
    def _check_endpoints(cls, v: list[str]) -> list[str]:
        for ep in v:
            check_endpoint(ep)
        return v

    def options(self) -> ZenohOptions:
        """The options for :func:`gcs.zenoh_conf.open_session`."""
        return ZenohOptions(connect=tuple(self.connect), listen=tuple(self.listen), extra=dict(self.extra))


class LoopConfig(BaseModel):
    """The control loop. ``mocap``: tick on each fused mocap frame; ``timer``: fixed-rate
    monotonic timer; ``lockstep``: tick on the plant's clock (SITL only)."""

    model_config = _MODEL_CONFIG

    rate_hz: float = Field(default=120.0, ge=20.0, le=500.0)
    mode: Literal["mocap", "timer", "lockstep"] = "mocap"


class LimitsConfig(BaseModel):
    """Output limits applied to every command (the limited command is what the laws are fed)."""

    model_config = _MODEL_CONFIG

    max_xy_speed_mps: float = Field(default=1.0, gt=0.0, le=20.0)
    max_z_speed_mps: float = Field(default=0.7, gt=0.0, le=10.0)
    max_yaw_rate_radps: float = Field(default=1.0, gt=0.0, le=10.0)


class GeofenceConfig(BaseModel):
    """An ENU box (m) the vehicle must stay in; the ground station lands when it leaves."""

    model_config = _MODEL_CONFIG

    min_enu_m: tuple[float, float, float] = (-3.0, -3.0, 0.0)
    max_enu_m: tuple[float, float, float] = (3.0, 3.0, 2.5)

    @model_validator(mode="after")
    def _check_box(self) -> GeofenceConfig:
        problems = []
        for i, axis in enumerate("xyz"):
            lo, hi = self.min_enu_m[i], self.max_enu_m[i]
            if not (math.isfinite(lo) and math.isfinite(hi)):
                problems.append((f"min_enu_m[{i}]", lo, f"the {axis} bounds must be finite"))
            elif lo >= hi:
                problems.append((f"min_enu_m[{i}]", lo, f"must be < max_enu_m[{i}] = {hi} ({axis} axis)"))
        if problems:
            raise _FieldProblems(problems)
        return self


class FailsafeConfig(BaseModel):
    """Mocap loss: after ``hold_after_s`` without a pose, zero-velocity hold; after
    ``land_after_s``, land."""

    model_config = _MODEL_CONFIG

    hold_after_s: float = Field(default=0.1, gt=0.0, le=10.0)
    land_after_s: float = Field(default=1.0, gt=0.0, le=60.0)

    @model_validator(mode="after")
    def _check_order(self) -> FailsafeConfig:
        if self.land_after_s <= self.hold_after_s:
            raise _FieldProblems([("land_after_s", self.land_after_s, f"must be > hold_after_s = {self.hold_after_s}")])
        return self


class FusionConfig(BaseModel):
    """Mocap fusion (see :class:`gcs.fusion.Fusion` for what each threshold does)."""

    model_config = _MODEL_CONFIG

    #: A source whose last accepted sample arrived longer ago than this is not used, s.
    stale_after_s: float = Field(default=0.05, gt=0.0, le=5.0)
    #: Largest position change from the prediction accepted per 0.1 s of stamp spacing, m.
    max_jump_m: float = Field(default=0.5, gt=0.0, le=100.0)
    #: Largest yaw change accepted per 0.1 s of stamp spacing, rad.
    max_yaw_jump_rad: float = Field(default=0.5, gt=0.0, le=math.pi)
    #: Quaternions whose norm is off 1 by more than this are rejected (smaller: normalised).
    quat_norm_tol: float = Field(default=0.05, gt=0.0, lt=1.0)
    #: Sustained arrival rate above which samples are dropped (burst protection), Hz.
    max_rate_hz: float = Field(default=1200.0, gt=0.0, le=100000.0)
    #: After this many consecutive, mutually consistent rejections (jump or out of
    #: order), the source re-anchors on the new data (a real relocation or a mocap clock reset).
    reanchor_after: int = Field(default=5, ge=1, le=1000)


class FlightPhaseConfig(BaseModel):
    """The flight sequence around the tracking phase."""

    model_config = _MODEL_CONFIG

    takeoff_height_m: float = Field(default=1.0, gt=0.0, le=10.0)
    takeoff_speed_mps: float = Field(default=0.4, gt=0.0, le=5.0)
    approach_speed_mps: float = Field(default=0.4, gt=0.0, le=5.0)
    settle_s: float = Field(default=1.0, ge=0.0, le=60.0)
    land_timeout_s: float = Field(default=20.0, gt=0.0, le=600.0)


class RecordConfig(BaseModel):
    """Where the flight is recorded: ``dir`` directly, else a new folder under ``root``."""

    model_config = _MODEL_CONFIG

    dir: Path | None = None
    root: Path = Path("recordings")


class DisturbanceConfig(BaseModel):
    """One scheduled disturbance (``[[disturbances]]``; ``gcs fly --disturb "t=20 impulse z -0.4"`` adds
    one). ``t_s`` is trajectory time (s since tracking started, >= 0); the other fields are those of a
    ``gcs disturb`` request (ENU world, :class:`gcs.simproto.Disturbance`: impulse ``axis``/``value``
    m/s or rad/s; force ``axis``/``value`` N or N m for ``duration_s``; wind ``speed_mps`` toward
    ``direction_deg`` with ``turbulence`` for ``duration_s`` or until cleared; clear). ``target``:
    ``"plant"`` (the SITL's physics) or ``"command"`` (added to the commands sent, see
    :mod:`gcs.disturbances`)."""

    model_config = _MODEL_CONFIG

    t_s: float = Field(ge=0.0, allow_inf_nan=False)
    kind: Literal["impulse", "force", "wind", "clear"]
    axis: Channel | None = None
    value: float | None = Field(default=None, allow_inf_nan=False)
    duration_s: float | None = Field(default=None, ge=0.0, allow_inf_nan=False)
    speed_mps: float | None = Field(default=None, ge=0.0, allow_inf_nan=False)
    direction_deg: float | None = Field(default=None, allow_inf_nan=False)
    turbulence: Literal["none", "light", "moderate", "severe"] = "none"
    target: Literal["plant", "command"] = "plant"

    @model_validator(mode="after")
    def _check_request(self) -> DisturbanceConfig:
        from gcs.disturbances import DisturbScheduleError, to_scheduled

        try:
            to_scheduled(self)
        except DisturbScheduleError as exc:
            raise _FieldProblems([("kind", self.kind, str(exc))]) from None
        return self


class FlightConfig(BaseModel):
    """Everything a flight needs. Build with :func:`load_config`."""

    model_config = _MODEL_CONFIG

    vehicle: str = Field(default=simproto.DEFAULT_VEHICLE, min_length=1, pattern=r"^[A-Za-z0-9_\-]+$")
    controller: ControllerName = "hodfc"
    #: Per-channel gain overrides for the chosen controller, e.g. ``{"z": {"a": 3.0}}``;
    #: checked by building each law with ``controllers.make_law``.
    gains: dict[Channel, dict[str, Any]] = Field(default_factory=dict)
    trajectory: TrajectoryConfig = Field(default_factory=TrajectoryConfig)
    #: Mocap sources; default: one ENU source on ``vrpn_mocap/<vehicle>/pose``.
    sources: list[SourceConfig] = Field(default_factory=list)
    mavlink: MavlinkConfig = Field(default_factory=MavlinkConfig)
    zenoh: ZenohSection = Field(default_factory=ZenohSection)
    loop: LoopConfig = Field(default_factory=LoopConfig)
    limits: LimitsConfig = Field(default_factory=LimitsConfig)
    geofence: GeofenceConfig = Field(default_factory=GeofenceConfig)
    failsafe: FailsafeConfig = Field(default_factory=FailsafeConfig)
    fusion: FusionConfig = Field(default_factory=FusionConfig)
    flight: FlightPhaseConfig = Field(default_factory=FlightPhaseConfig)
    record: RecordConfig = Field(default_factory=RecordConfig)
    viewer: Literal["none", "spawn", "serve", "connect"] = "none"
    #: gRPC URL for ``viewer = "connect"`` (default ``rerun+http://127.0.0.1:9876/proxy``)
    #: or the port to use for spawn/serve (``rerun+http://127.0.0.1:PORT/proxy``).
    viewer_url: str | None = None
    #: Passed to the SITL plant with ``--sim`` (validated there against plant_sim's PlantConfig).
    sim: dict[str, Any] = Field(default_factory=dict)
    #: Disturbances at fixed trajectory times, for repeatable rejection experiments.
    disturbances: list[DisturbanceConfig] = Field(default_factory=list)

    @field_validator("viewer_url")
    @classmethod
    def _check_viewer_url(cls, v: str | None) -> str | None:
        if v is not None and not re.match(r"^rerun(\+https?)?://[^/:]+:\d{1,5}(/.*)?$", v):
            raise ValueError("must be a Rerun gRPC URL such as rerun+http://127.0.0.1:9876/proxy")
        return v

    @model_validator(mode="before")
    @classmethod
    def _default_sources(cls, data: Any) -> Any:
        if isinstance(data, dict) and "sources" not in data:
            vehicle = data.get("vehicle", simproto.DEFAULT_VEHICLE)
            if isinstance(vehicle, str):
                data = {**data, "sources": [{"key": simproto.default_mocap_key(vehicle)}]}
        return data

    @field_validator("sources")
    @classmethod
    def _at_least_one_source(cls, v: list[SourceConfig]) -> list[SourceConfig]:
        if not v:
            raise ValueError("at least one mocap source is needed")
        return v

    @model_validator(mode="after")
    def _check_gains(self) -> FlightConfig:
        problems = _gain_problems(self.controller, self.gains)
        if problems:
            # Raised as ConfigError directly: load_config passes it through unchanged.
            raise ConfigError(problems)
        return self

    def resolved_dict(self) -> dict[str, Any]:
        """Every setting, defaults included, as plain JSON-able values (paths as strings).

        ``load_config`` of the TOML form of this dict (:func:`toml_dumps`) gives back an
        equal configuration.
        """
        out: dict[str, Any] = json.loads(self.model_dump_json())
        return out


def _gain_problems(controller: str, gains: Mapping[Channel, Mapping[str, Any]]) -> list[str]:
    if not gains:
        return []
    from controllers import make_law

    problems: list[str] = []
    for channel, overrides in gains.items():
        try:
            make_law(controller, channel, dict(overrides))
        except ValueError as exc:  # ControllerParamError is a ValueError
            problems.append(_gain_sentence(channel, overrides, exc))
        except TypeError as exc:
            problems.append(f"config: gains.{channel} = {dict(overrides)!r}: {exc}")
    return problems


def _gain_sentence(channel: str, overrides: Mapping[str, Any], exc: ValueError) -> str:
    """Rephrase a ControllerParamError so it names the config key ``gains.<channel>.<param>``."""
    msg = str(exc)
    unknown = re.match(r"^\w+: unknown parameter '([^']+)'; allowed: (.*)$", msg)
    if unknown:
        return f"config: unknown key 'gains.{channel}.{unknown.group(1)}' (known: {unknown.group(2)})"
    ranged = re.match(r"^\w+\.(\w+) = .*?: (.*)$", msg)
    if ranged and ranged.group(1) in overrides:
        param = ranged.group(1)
        return f"config: gains.{channel}.{param} = {_fmt_value(overrides[param])}: {ranged.group(2)}"
    for name in overrides:
        # Otherwise name the first override the message mentions.
        if re.search(rf"\b{re.escape(str(name))}\b", msg):
            return f"config: gains.{channel}.{name} = {_fmt_value(overrides[name])}: {msg}"
    return f"config: gains.{channel} = {_fmt_value(dict(overrides))}: {msg}"


# --- loading -------------------------------------------------------------------


def load_config(path: Path | None, overrides: Mapping[str, Any] = _NO_OVERRIDES) -> FlightConfig:
    """Read ``path`` (TOML; ``None``: defaults only), apply ``overrides``, validate.

    ``overrides`` maps dotted keys to values, applied on top of the file in order:
    ``{"loop.rate_hz": 100, "controller": "pid", "sources": [{"key": "k"}]}``.
    A digit component indexes a list (``"sources.0.sigma_m"``). A value of ``None``
    means "not given" and is skipped, so a CLI can pass its options as they are.

    Raises :class:`ConfigError` (one sentence per problem, naming the dotted key).
    """
    data: dict[str, Any] = {}
    if path is not None:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError(f"config: file {str(path)!r} not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"config: cannot read {str(path)!r}: {exc}") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config: {str(path)!r} is not valid TOML: {exc}") from None
    for dotted, value in overrides.items():
        if value is None:
            continue
        _set_dotted(data, dotted, value)
    return config_from_dict(data)


def config_from_dict(data: Mapping[str, Any]) -> FlightConfig:
    """Validate a plain dict (as TOML gives it) into a :class:`FlightConfig`."""
    try:
        return FlightConfig.model_validate(dict(data))
    except ValidationError as exc:
        raise ConfigError(_sentences(exc)) from None


def _set_dotted(data: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    if not dotted or any(p == "" for p in parts):
        raise ConfigError(f"config: override key {dotted!r} is not a dotted key such as loop.rate_hz")
    node: Any = data
    for i, part in enumerate(parts[:-1]):
        where = ".".join(parts[: i + 1])
        if isinstance(node, list):
            idx = _list_index(node, part, dotted)
            node = node[idx]
            continue
        if not isinstance(node, dict):
            raise ConfigError(f"config: override {dotted!r}: {where} is not a table")
        if part not in node:
            if part == "sources" and i == 0:
                # Overriding one field of the default source: start from it.
                vehicle = data.get("vehicle", simproto.DEFAULT_VEHICLE)
                node[part] = [{"key": simproto.default_mocap_key(str(vehicle))}]
            else:
                node[part] = {}
        node = node[part]
    last = parts[-1]
    if isinstance(node, list):
        node[_list_index(node, last, dotted)] = value
    elif isinstance(node, dict):
        node[last] = value
    else:
        raise ConfigError(f"config: override {dotted!r}: {'.'.join(parts[:-1])} is not a table")


def _list_index(node: list[Any], part: str, dotted: str) -> int:
    if not part.isdigit() or int(part) >= len(node):
        raise ConfigError(f"config: override {dotted!r}: index {part!r} out of range 0..{len(node) - 1}")
    return int(part)


# --- turning pydantic's errors into sentences ------------------------------------


def _loc_str(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


def _model_at(loc: tuple[int | str, ...]) -> type[BaseModel] | None:
    """The model class whose field set applies at ``loc`` (for listing known keys)."""
    model: Any = FlightConfig
    for part in loc:
        if isinstance(part, int):
            continue
        field = model.model_fields.get(part) if isinstance(model, type) and issubclass(model, BaseModel) else None
        if field is None:
            return None
        ann = field.annotation
        inner = _unwrap_model(ann)
        if inner is None:
            return None
        model = inner
    return model if isinstance(model, type) and issubclass(model, BaseModel) else None


def _unwrap_model(ann: Any) -> type[BaseModel] | None:
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return ann
    for arg in getattr(ann, "__args__", ()) or ():
        found = _unwrap_model(arg)
        if found is not None:
            return found
    return None


_BOUND_WORDS = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}
_BOUND_TYPES = {"greater_than": "gt", "greater_than_equal": "ge", "less_than": "lt", "less_than_equal": "le"}


def _fmt_value(v: Any) -> str:
    if isinstance(v, str):
        return repr(v)
    if isinstance(v, Path):
        return repr(str(v))
    return json.dumps(v, default=str) if isinstance(v, list | dict | bool) or v is None else repr(v)


def _sentences(exc: ValidationError) -> list[str]:
    problems: list[str] = []
    for err in exc.errors(include_url=False):
        loc = tuple(err.get("loc", ()))
        etype = err.get("type", "")
        ctx = err.get("ctx") or {}
        key = _loc_str(loc)
        if etype == "extra_forbidden":
            parent = _model_at(loc[:-1])
            known = ", ".join(parent.model_fields) if parent is not None else "?"
            problems.append(f"config: unknown key {key!r} (known: {known})")
            continue
        if etype == "missing":
            if loc and isinstance(loc[-1], int):
                problems.append(f"config: {_loc_str(loc[:-1])} = {_fmt_value(err.get('input'))}: "
                                f"too few values (item [{loc[-1]}] is missing)")
            else:
                problems.append(f"config: {key} is required")
            continue
        value = err.get("input")
        if etype in _BOUND_TYPES:
            op = _BOUND_TYPES[etype]
            what = f"must be {_BOUND_WORDS[op]} {ctx.get(op)}"
            bounds = _field_bounds(loc)
            if bounds:
                what += f" (allowed: {bounds})"
        elif etype in ("literal_error", "enum"):
            what = f"must be one of {ctx.get('expected', '?')}"
        elif etype == "value_error":
            cause = ctx.get("error")
            if isinstance(cause, ConfigError):
                problems.extend(cause.problems)
                continue
            if isinstance(cause, _FieldProblems):
                for sub_key, sub_value, sub_reason in cause.items:
                    where = f"{key}.{sub_key}" if key else sub_key
                    problems.append(f"config: {where} = {_fmt_value(sub_value)}: {sub_reason}")
                continue
            param = getattr(cause, "param", None)
            reason = getattr(cause, "reason", None)
            if isinstance(param, str) and isinstance(reason, str):
                # A TrajectoryError: name the parameter inside the section.
                sub = (*loc, *param.split("."))
                problems.append(f"config: {_loc_str(sub)} = {_fmt_value(getattr(cause, 'value', None))}: {reason}")
                continue
            what = str(cause) if cause is not None else str(err.get("msg", ""))
        elif etype in ("finite_number",):
            what = "must be a finite number"
        elif etype.endswith("_parsing") or etype.endswith("_type"):
            what = f"{err.get('msg', 'wrong type')[0].lower()}{err.get('msg', 'wrong type')[1:]}"
            what = what.replace("input should be", "must be")
        elif etype == "string_pattern_mismatch":
            what = f"must match {ctx.get('pattern')}"
        elif etype == "string_too_short":
            what = "must not be empty"
        elif etype in ("too_long", "too_short"):
            what = f"wrong number of values ({err.get('msg', '')})"
        else:
            what = err.get("msg", etype)
        if loc and loc[-1] == "[key]":
            problems.append(f"config: unknown key {_loc_str(loc[:-1])!r}: {what}")
        elif key:
            problems.append(f"config: {key} = {_fmt_value(value)}: {what}")
        else:
            problems.append(f"config: {what}")
    return problems or [f"config: {exc}"]


def _field_bounds(loc: tuple[int | str, ...]) -> str:
    if not loc or not isinstance(loc[-1], str):
        return ""
    parent = _model_at(loc[:-1])
    if parent is None or loc[-1] not in parent.model_fields:
        return ""
    parts = []
    for meta in parent.model_fields[loc[-1]].metadata:
        for attr, word in _BOUND_WORDS.items():
            bound = getattr(meta, attr, None)
            if bound is not None:
                parts.append(f"{word} {bound}")
    return " and ".join(parts) if len(parts) > 1 else ""


# --- writing TOML ----------------------------------------------------------------


def toml_dumps(data: Mapping[str, Any]) -> str:
    """A plain dict (as :meth:`FlightConfig.resolved_dict` gives) as TOML.

    ``None`` values are left out (every optional key defaults to ``None``), so
    ``load_config`` of the result gives back the same configuration.
    """
    lines: list[str] = []
    _emit_table(lines, [], data)
    return "\n".join(lines).lstrip("\n") + "\n"


def _is_table(v: Any) -> bool:
    return isinstance(v, Mapping)


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, Mapping) for x in v)


def _emit_table(lines: list[str], path: list[str], table: Mapping[str, Any]) -> None:
    scalars = [(k, v) for k, v in table.items() if v is not None and not _is_table(v) and not _is_table_array(v)]
    for k, v in scalars:
        lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for k, v in table.items():
        if _is_table(v):
            sub = [*path, k]
            lines.append("")
            lines.append(f"[{'.'.join(_toml_key(p) for p in sub)}]")
            _emit_table(lines, sub, v)
        elif _is_table_array(v):
            sub = [*path, k]
            for item in v:
                lines.append("")
                lines.append(f"[[{'.'.join(_toml_key(p) for p in sub)}]]")
                _emit_table(lines, sub, item)


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_\-]+", k) else json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str | Path):
        return json.dumps(str(v))
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v if x is not None) + "]"
    if isinstance(v, Mapping):
        inner = ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items() if x is not None)
        return "{" + inner + "}"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")
