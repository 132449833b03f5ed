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
from typing import TYPE_CHECKING, Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from gcs.wire import simproto
from gcs.wire.errors import UserFacingError, did_you_mean
from gcs.wire.zenoh_conf import DEFAULT_ENDPOINT, ZenohOptions, check_endpoint

if TYPE_CHECKING:
    from gcs.core.trajectories import Trajectory

ControllerName = Literal["hodfc", "pid", "adrc"]
#: The control channels in controllers.CHANNELS's order (spelled here, not imported: the
#: configuration loads without numpy, which every command's start would otherwise pay for).
Channel = Literal["z", "yaw", "x", "y"]
CHANNELS: tuple[str, ...] = get_args(Channel)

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
    """Which reference to track (see :mod:`gcs.core.trajectories` for names and parameters)."""

    model_config = _MODEL_CONFIG

    name: str = "hover"
    #: Length of the tracking phase, s. ``None``: the trajectory's own default.
    duration_s: float | None = Field(default=None, gt=0.0, allow_inf_nan=False)
    #: Trajectory parameters by name (radius_m, omega_radps, height_m, ...).
    params: dict[str, float] = Field(default_factory=dict)
    #: Added to every reference position, ENU m (a fleet vehicle's place in the formation).
    offset_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: The trajectory is flown this much ahead, s (spreads a fleet's vehicles along one closed path).
    time_shift_s: float = Field(default=0.0, ge=0.0, le=1e6, allow_inf_nan=False)
    #: Wait at this pose before t = 0 instead of the trajectory's own start (ENU m, rad; ``None``:
    #: the trajectory's): the jump to the trajectory at t = 0 is then part of the flight.
    start_pos_enu_m: tuple[float, float, float] | None = None
    start_yaw_rad: float | None = Field(default=None, allow_inf_nan=False)

    @field_validator("offset_enu_m", "start_pos_enu_m")
    @classmethod
    def _finite_offset(cls, v: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
        if v is not None and not all(math.isfinite(c) for c in v):
            raise ValueError("must be three finite numbers (m)")
        return v

    @model_validator(mode="after")
    def _check_trajectory(self) -> TrajectoryConfig:
        # Building it checks the name and every parameter; the error lists what is allowed.
        self.build()
        return self

    def build(self) -> Trajectory:
        """The trajectory to fly: ``name`` with ``params``, waiting at ``start_pos_enu_m`` /
        ``start_yaw_rad`` when given (:func:`gcs.core.trajectories.with_start_pose`), moved by
        ``offset_enu_m`` and shifted by ``time_shift_s`` (:func:`gcs.core.trajectories.in_formation`)."""
        from gcs.core.trajectories import in_formation, make_trajectory, with_start_pose

        base = with_start_pose(make_trajectory(self.name, self.params), self.start_pos_enu_m, self.start_yaw_rad)
        return in_formation(base, self.offset_enu_m, self.time_shift_s)


class SourceConfig(BaseModel):
    """One mocap source: a Zenoh key expression carrying PoseStamped CDR.

    The pose is converted from ``frame`` to ENU (:func:`gcs.wire.frames.source_to_enu`),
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
    """Zenoh session endpoints. Peer mode, multicast scouting off (see :mod:`gcs.wire.zenoh_conf`).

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
        """The options for :func:`gcs.wire.zenoh_conf.open_session`."""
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
    """Mocap fusion (see :class:`gcs.core.fusion.Fusion` for what each threshold does)."""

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
    ``gcs disturb`` request (ENU world, :class:`gcs.wire.simproto.Disturbance`: impulse ``axis``/``value``
    m/s or rad/s; force ``axis``/``value`` N or N m for ``duration_s``; wind ``speed_mps`` toward
    ``direction_deg`` with ``turbulence`` for ``duration_s`` or until cleared; clear). ``target``:
    ``"plant"`` (the SITL's physics) or ``"command"`` (added to the commands sent, see
    :mod:`gcs.core.disturbances`)."""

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
        from gcs.core.disturbances import DisturbScheduleError, to_scheduled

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
    #: Gain overrides on top of the controllers' defaults (the paper's Tables 1-2), checked by
    #: building each law with ``controllers.make_law``. Two forms, which may be combined: a gain set
    #: per controller, ``{"hodfc": {"z": {"a": 3.0}}, "pid": {...}}`` (what ``gcs tune`` writes), and
    #: per-channel overrides for the chosen controller, ``{"z": {"a": 3.0}}``, applied on top.
    gains: dict[str, dict[str, Any]] = Field(default_factory=dict)
    #: Which gain set the flight uses, in words, for the flight summary and metrics.json (``gcs fly
    #: --gains`` sets it: "paper", "tuned: <file>", ...); ``None``: said from ``gains`` itself.
    gain_set: str | None = None
    #: What ``gcs tune`` identified and designed (model, fit quality, bandwidth, predicted poles per
    #: channel); kept with the gains it made so that a recording says where its gains came from.
    tune: dict[str, Any] = Field(default_factory=dict)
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

    def gains_for(self, controller: str | None = None) -> dict[str, dict[str, Any]]:
        """The per-channel parameter overrides of ``controller`` (default: the chosen one): its
        gain set ``gains.<controller>.<channel>``, then, for the chosen controller, the channel
        tables ``gains.<channel>`` on top."""
        name = self.controller if controller is None else controller
        out = {ch: dict(p) for ch, p in self.gains.get(name, {}).items()}
        if name == self.controller:
            for ch in CHANNELS:
                if ch in self.gains:
                    out[ch] = {**out.get(ch, {}), **self.gains[ch]}
        return out

    def describe_gains(self) -> str:
        """The gain set in words: ``gain_set`` when given, else "the paper's (Tables 1-2)" without
        overrides, "the configuration's" with them."""
        if self.gain_set is not None:
            return self.gain_set
        return "the configuration's" if self.gains_for() else "paper"

    def resolved_dict(self) -> dict[str, Any]:
        """Every setting, defaults included, as plain JSON-able values (paths as strings).

        ``load_config`` of the TOML form of this dict (:func:`toml_dumps`) gives back an
        equal configuration.
        """
        out: dict[str, Any] = json.loads(self.model_dump_json())
        return out


_CONTROLLER_NAMES: tuple[str, ...] = ("hodfc", "pid", "adrc")
_GAIN_KEYS = "must be one of 'z', 'yaw', 'x' or 'y' (the chosen controller's channels) or 'hodfc', 'pid' or 'adrc' " \
             "(a controller's gain set)"


def _gain_problems(controller: str, gains: Mapping[str, Mapping[str, Any]]) -> list[str]:
    if not gains:
        return []
    from controllers import make_law

    problems: list[str] = []
    tables: list[tuple[str, str, str, Mapping[str, Any]]] = []  # (key prefix, law, channel, overrides)
    for key, value in gains.items():
        if key in CHANNELS:
            tables.append((f"gains.{key}", controller, key, value))
        elif key in _CONTROLLER_NAMES:
            for ch, params in value.items():
                if ch not in CHANNELS:
                    problems.append(f"config: unknown key 'gains.{key}.{ch}': must be one of 'z', 'yaw', 'x' or 'y'")
                elif not isinstance(params, Mapping):
                    problems.append(f"config: gains.{key}.{ch} = {_fmt_value(params)}: must be a table of "
                                    f"{key} parameters")
                else:
                    tables.append((f"gains.{key}.{ch}", key, ch, params))
        else:
            problems.append(f"config: unknown key 'gains.{key}': {_GAIN_KEYS}")
    for prefix, law, channel, overrides in tables:
        try:
            make_law(law, channel, dict(overrides))
        except ValueError as exc:  # ControllerParamError is a ValueError
            problems.append(_gain_sentence(prefix, overrides, exc))
        except TypeError as exc:
            problems.append(f"config: {prefix} = {dict(overrides)!r}: {exc}")
    return problems


def _gain_sentence(prefix: str, overrides: Mapping[str, Any], exc: ValueError) -> str:
    """Rephrase a ControllerParamError so it names the config key ``<prefix>.<param>`` (``gains.z.a``,
    ``gains.pid.x.kp``)."""
    msg = str(exc)
    unknown = re.match(r"^\w+: unknown parameter '([^']+)'; allowed: (.*)$", msg)
    if unknown:
        return f"config: unknown key '{prefix}.{unknown.group(1)}' (known: {unknown.group(2)})"
    ranged = re.match(r"^\w+\.(\w+) = .*?: (.*)$", msg)
    if ranged and ranged.group(1) in overrides:
        param = ranged.group(1)
        return f"config: {prefix}.{param} = {_fmt_value(overrides[param])}: {ranged.group(2)}"
    for name in overrides:
        # Otherwise name the first override the message mentions.
        if re.search(rf"\b{re.escape(str(name))}\b", msg):
            return f"config: {prefix}.{name} = {_fmt_value(overrides[name])}: {msg}"
    return f"config: {prefix} = {_fmt_value(dict(overrides))}: {msg}"


# --- loading -------------------------------------------------------------------


def load_config(path: Path | None, overrides: Mapping[str, Any] = _NO_OVERRIDES) -> FlightConfig:
    """Read ``path`` (TOML; ``None``: defaults only), apply ``overrides``, validate.

    ``overrides`` maps dotted keys to values, applied on top of the file in order:
    ``{"loop.rate_hz": 100, "controller": "pid", "sources": [{"key": "k"}]}``.
    A digit component indexes a list (``"sources.0.sigma_m"``). A value of ``None``
    means "not given" and is skipped, so a CLI can pass its options as they are.

    Raises :class:`ConfigError` (one sentence per problem, naming the dotted key).
    """
    data = read_toml(path)
    for dotted, value in overrides.items():
        if value is None:
            continue
        _set_dotted(data, dotted, value)
    return config_from_dict(data)


def config_from_dict(data: Mapping[str, Any]) -> FlightConfig:
    """Validate a plain dict (as TOML gives it) into a :class:`FlightConfig`."""
    if isinstance(data.get("vehicle"), list):
        raise ConfigError("config: [[vehicle]] tables make this a fleet configuration: load it with "
                          "gcs.core.config.load_fleet (gcs fly does)")
    try:
        return FlightConfig.model_validate(dict(data))
    except ValidationError as exc:
        raise ConfigError(_sentences(exc)) from None


# --- fleets: [[vehicle]] ------------------------------------------------------------------------

#: ``gcs fly --vehicles N``: the clearance between neighbouring vehicles' paths, m.
DEFAULT_SPACING_M = 1.0
#: The most vehicles one ground station process flies (one loop for all: gcs.runtime.fleet_loop). 50
#: stand-in vehicles fly at about 60 Hz each on the 2-core benchmark machine (README, Performance);
#: beyond that, split the fleet across station processes (docs/FLEET.md).
MAX_FLEET = 64
_NAME_RE = r"^[A-Za-z0-9_\-]+$"


class FleetVehicleConfig(BaseModel):
    """One ``[[vehicle]]`` entry of a fleet configuration; everything else is shared from the top level.

    ``offset_enu_m`` (ENU m) is added to the shared trajectory and ``time_shift_s`` (s, >= 0) flies
    it that much ahead (into ``trajectory.offset_enu_m`` / ``time_shift_s`` of the vehicle's
    :class:`FlightConfig`); ``mavlink`` overrides single keys of ``[mavlink]`` (the connection must
    differ per vehicle); ``sources`` replaces the default source ``vrpn_mocap/<name>/pose``;
    ``sim`` overrides keys of ``[sim]`` for this vehicle's plant (initial_pos_enu_m, seed, ...).
    """

    model_config = _MODEL_CONFIG

    name: str = Field(min_length=1, pattern=_NAME_RE)
    offset_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    time_shift_s: float = Field(default=0.0, ge=0.0, le=1e6, allow_inf_nan=False)
    mavlink: dict[str, Any] = Field(default_factory=dict)
    sources: list[dict[str, Any]] | None = None
    sim: dict[str, Any] = Field(default_factory=dict)

    @field_validator("offset_enu_m")
    @classmethod
    def _finite_offset(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(c) for c in v):
            raise ValueError("must be three finite numbers (m)")
        return v


def is_fleet_data(data: Mapping[str, Any]) -> bool:
    """Whether TOML data describes a fleet (``[[vehicle]]`` tables instead of ``vehicle = "name"``)."""
    return isinstance(data.get("vehicle"), list)


def read_toml(path: Path | None) -> dict[str, Any]:
    """A configuration file's data (``None``: empty), or :class:`ConfigError` saying why not."""
    if path is None:
        return {}
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config: file {str(path)!r} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config: cannot read {str(path)!r}: {exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config: {str(path)!r} is not valid TOML: {exc}") from None


def load_fleet(path: Path | None, overrides: Mapping[str, Any] = _NO_OVERRIDES) -> list[FlightConfig]:
    """The per-vehicle configurations of a fleet file (``[[vehicle]]`` tables), ``overrides`` applied
    to the shared top level first (as :func:`load_config`). A file without ``[[vehicle]]`` gives one
    configuration, as :func:`load_config` does. Each :class:`FlightConfig`'s ``vehicle`` is the name.

    Raises :class:`ConfigError`; a problem of one vehicle names it, e.g.
    ``config: vehicle[1].mavlink.connection = 'udpin:127.0.0.1:14550': the connection of vehicle[0]
    ('drone1') already; every vehicle needs its own``.
    """
    data = read_toml(path)
    for dotted, value in overrides.items():
        if value is not None:
            _set_dotted(data, dotted, value)
    if not is_fleet_data(data):
        return [config_from_dict(data)]
    return fleet_from_dict(data)


def fleet_from_dict(data: Mapping[str, Any]) -> list[FlightConfig]:
    """Validate fleet data (top-level shared keys plus a ``vehicle`` list of tables)."""
    shared = {k: v for k, v in data.items() if k != "vehicle"}
    entries = data.get("vehicle")
    problems: list[str] = []
    if not isinstance(entries, list) or not entries or not all(isinstance(e, Mapping) for e in entries):
        raise ConfigError("config: vehicle must be a string (one vehicle) or [[vehicle]] tables (a fleet) with "
                          "at least one entry")
    if len(entries) > MAX_FLEET:
        raise ConfigError(f"config: vehicle has {len(entries)} entries: at most {MAX_FLEET} vehicles per ground station")
    if "sources" in shared:
        problems.append("config: sources: in a fleet configuration the mocap sources are per vehicle "
                        "([[vehicle]] sources = [...]; default vrpn_mocap/<name>/pose)")
    # The shared part alone, so that its problems are said once rather than once per vehicle.
    try:
        FlightConfig.model_validate({**shared, "vehicle": "fleet"})
    except ValidationError as exc:
        problems.extend(_sentences(exc))
    except ConfigError as exc:
        problems.extend(exc.problems)
    if problems:
        raise ConfigError(problems)
    flights: list[FlightConfig] = []
    for i, raw in enumerate(entries):
        where = f"vehicle[{i}]"
        known = FleetVehicleConfig.model_fields
        unknown = [k for k in raw if k not in known]
        if unknown:
            problems.extend(f"config: unknown key '{where}.{k}' (known: {', '.join(known)})" for k in unknown)
            continue
        try:
            entry = FleetVehicleConfig.model_validate(dict(raw))
        except ValidationError as exc:
            problems.extend(s.replace("config: ", f"config: {where}.", 1) for s in _sentences(exc))
            continue
        merged = vehicle_data(shared, entry)
        try:
            flights.append(FlightConfig.model_validate(merged))
        except ValidationError as exc:
            problems.extend(_vehicle_sentence(s, where, entry) for s in _sentences(exc))
        except ConfigError as exc:
            problems.extend(exc.problems)
    if problems:
        raise ConfigError(problems)
    problems = fleet_problems(flights)
    if problems:
        raise ConfigError(problems)
    return [_on_the_floor_below_start(f) for f in flights]


def _on_the_floor_below_start(cfg: FlightConfig) -> FlightConfig:
    """A simulated fleet vehicle starts under its own start point unless its ``sim`` says where."""
    if "initial_pos_enu_m" in cfg.sim:
        return cfg
    start = cfg.trajectory.build().start_pose()[0]
    return cfg.model_copy(update={"sim": {**cfg.sim, "initial_pos_enu_m": [float(start[0]), float(start[1]), 0.0]}})


def vehicle_data(shared: Mapping[str, Any], entry: FleetVehicleConfig) -> dict[str, Any]:
    """The plain data of one vehicle's :class:`FlightConfig`: the shared keys with the entry's on top."""
    out: dict[str, Any] = json.loads(json.dumps(dict(shared), default=str))
    out["vehicle"] = entry.name
    traj = dict(out.get("trajectory") or {})
    base_off = traj.get("offset_enu_m", (0.0, 0.0, 0.0))
    if isinstance(base_off, list | tuple) and len(base_off) == 3 and all(isinstance(c, int | float) for c in base_off):
        traj["offset_enu_m"] = [float(b) + o for b, o in zip(base_off, entry.offset_enu_m, strict=True)]
    else:
        traj["offset_enu_m"] = base_off  # invalid: the shared check has said why
    traj["time_shift_s"] = float(traj.get("time_shift_s", 0.0) or 0.0) + entry.time_shift_s
    out["trajectory"] = traj
    if entry.mavlink:
        out["mavlink"] = {**dict(out.get("mavlink") or {}), **entry.mavlink}
    if entry.sources is not None:
        out["sources"] = list(entry.sources)
    else:
        out.pop("sources", None)
    if entry.sim:
        out["sim"] = _deep_merge(dict(out.get("sim") or {}), entry.sim)
    return out


def _deep_merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in top.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


def _vehicle_sentence(sentence: str, where: str, entry: FleetVehicleConfig) -> str:
    """Name the ``[[vehicle]]`` entry in a problem with a key the entry set."""
    own = [f"mavlink.{k}" for k in entry.mavlink] + [f"sim.{k}" for k in entry.sim]
    if entry.sources is not None:
        own.append("sources")
    renames = {"trajectory.offset_enu_m": "offset_enu_m", "trajectory.time_shift_s": "time_shift_s"}
    for prefix in ("config: ", "config: unknown key '"):
        if not sentence.startswith(prefix):
            continue
        key = sentence[len(prefix):]
        for old, new in renames.items():
            if key.startswith(old) and (entry.offset_enu_m != (0.0, 0.0, 0.0) or entry.time_shift_s):
                return f"{prefix}{where}.{new}{key[len(old):]} (vehicle {entry.name!r})"
        for k in own:
            if key.startswith(k) and key[len(k):len(k) + 1] in ("", " ", ".", "[", "'"):
                return f"{prefix}{where}.{key} (vehicle {entry.name!r})"
    return f"{sentence} (vehicle {entry.name!r})"


def _mavlink_endpoint(connection: str) -> str:
    """The connection as compared between vehicles (``udp`` is ``udpin``; host names lower-cased)."""
    scheme, _, rest = connection.partition(":")
    scheme = {"udp": "udpin"}.get(scheme, scheme)
    return f"{scheme}:{rest.lower()}"


def fleet_problems(flights: list[FlightConfig]) -> list[str]:
    """What keeps these vehicles from flying together: a name, MAVLink connection or mocap key used
    twice, or a vehicle whose formation place takes it out of the geofence. One sentence each,
    naming ``vehicle[i]`` and the vehicle."""
    problems: list[str] = []
    names: dict[str, int] = {}
    links: dict[str, int] = {}
    keys: dict[str, int] = {}
    for i, f in enumerate(flights):
        where = f"vehicle[{i}]"
        if f.vehicle in names:
            j = names[f.vehicle]
            problems.append(f"config: {where}.name = {f.vehicle!r}: the name of vehicle[{j}] already; names must "
                            "be unique")
        names.setdefault(f.vehicle, i)
        link = _mavlink_endpoint(f.mavlink.connection)
        if link in links:
            j = links[link]
            problems.append(f"config: {where}.mavlink.connection = {f.mavlink.connection!r}: the connection of "
                            f"vehicle[{j}] ({flights[j].vehicle!r}) already; every vehicle needs its own")
        links.setdefault(link, i)
        for s in f.sources:
            other = next((j for k, j in keys.items() if j != i and _keys_meet(k, s.key)), None)
            if other is not None:
                problems.append(f"config: {where}.sources key = {s.key!r}: also a mocap source of vehicle[{other}] "
                                f"({flights[other].vehicle!r}); one vehicle's poses must not steer another")
            keys.setdefault(s.key, i)
        problems.extend(geofence_problems(f, where))
    return problems


def _keys_meet(a: str, b: str) -> bool:
    if a == b:
        return True
    if not any(c in a + b for c in "*$"):
        return False
    try:
        import zenoh

        return bool(zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b)))
    except Exception:  # an invalid key expression is refused where the subscriber is declared
        return False


def geofence_problems(cfg: FlightConfig, where: str = "") -> list[str]:
    """The vehicle's trajectory (with its formation offset and time shift) leaving the geofence."""
    traj = cfg.trajectory.build()
    duration = cfg.trajectory.duration_s or traj.default_duration_s
    lo, hi = traj.extent(duration)
    box_lo, box_hi = cfg.geofence.min_enu_m, cfg.geofence.max_enu_m
    tr = cfg.trajectory
    shifted = tr.offset_enu_m != (0.0, 0.0, 0.0) or tr.time_shift_s != 0.0
    key = (f"{where}.offset_enu_m" if where else "trajectory.offset_enu_m") if shifted else "trajectory"
    value = _fmt_value(list(tr.offset_enu_m)) if shifted else repr(tr.name)
    out = []
    for i, axis in enumerate("xyz"):
        if lo[i] < box_lo[i] - 1e-9 or hi[i] > box_hi[i] + 1e-9:
            out.append(f"config: {key} = {value}: vehicle {cfg.vehicle!r} would fly {tr.name} over {axis} = "
                       f"{lo[i]:.2f}..{hi[i]:.2f} m, outside the geofence {box_lo[i]:g}..{box_hi[i]:g} m "
                       "(geofence.min_enu_m / max_enu_m)")
    return out


def build_fleet(base: FlightConfig, n: int, *, spacing_m: float | None = None) -> list[FlightConfig]:
    """``gcs fly --vehicles N``: ``n`` vehicles ``drone1..droneN`` flying ``base``'s trajectory.

    Vehicle ``i`` (0-based) uses ``base``'s MAVLink connection with the port plus ``i``
    (``udpin:127.0.0.1:14550..14550+n-1`` by default), mocap key ``vrpn_mocap/drone<i+1>/pose``
    (or ``base``'s keys with its vehicle name replaced), and a place in a formation that fits the
    geofence (:func:`gcs.core.trajectories.formation_slots`, ``spacing_m`` clear between paths, default
    :data:`DEFAULT_SPACING_M`). With ``--sim`` each plant vehicle starts on the floor under its
    own start point (``sim.initial_pos_enu_m``) with its own seed (``sim.seed`` + i).
    """
    from gcs.core.trajectories import FormationError, formation_slots

    if not 1 <= n <= MAX_FLEET:
        raise ConfigError(f"config: --vehicles {n}: must be 1..{MAX_FLEET}")
    scheme, _, rest = base.mavlink.connection.partition(":")
    host, _, port_text = rest.rpartition(":")
    if not port_text.isdigit() or not host:
        raise ConfigError(f"config: mavlink.connection = {base.mavlink.connection!r}: --vehicles needs a "
                          "SCHEME:HOST:PORT connection (one port per vehicle), not a serial device")
    port0 = int(port_text)
    if port0 + n - 1 > 65535:
        raise ConfigError(f"config: mavlink.connection = {base.mavlink.connection!r}: ports {port0}..{port0 + n - 1} "
                          "run past 65535")
    traj = base.trajectory.build()
    duration = base.trajectory.duration_s or traj.default_duration_s
    try:
        slots = formation_slots(traj, duration, n, base.geofence.min_enu_m, base.geofence.max_enu_m,
                                DEFAULT_SPACING_M if spacing_m is None else spacing_m)
    except FormationError as exc:
        raise ConfigError(f"config: --vehicles {n}: {exc}") from None
    shared = base.resolved_dict()
    shared.pop("sources", None)
    default_keys = [simproto.default_mocap_key(base.vehicle)]
    flights: list[FlightConfig] = []
    for i, (offset, shift) in enumerate(slots):
        name = f"drone{i + 1}"
        if [s.key for s in base.sources] == default_keys:
            sources = None
        else:
            sources = [{**s.model_dump(mode="json", exclude_none=True),
                        "key": "/".join(name if part == base.vehicle else part for part in s.key.split("/"))}
                       for s in base.sources]
        entry = FleetVehicleConfig(name=name, offset_enu_m=offset, time_shift_s=shift,
                                   mavlink={"connection": f"{scheme}:{host}:{port0 + i}"}, sources=sources)
        data = vehicle_data(shared, entry)
        start = FlightConfig.model_validate(data).trajectory.build().start_pose()[0]
        sim = dict(data.get("sim") or {})
        sim["initial_pos_enu_m"] = [float(start[0]), float(start[1]), 0.0]  # under its start point
        sim["seed"] = int(base.sim.get("seed", 0)) + i
        data["sim"] = sim
        try:
            flights.append(FlightConfig.model_validate(data))
        except ValidationError as exc:
            raise ConfigError(_sentences(exc)) from None
    problems = fleet_problems(flights)
    if problems:
        raise ConfigError(problems)
    return flights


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
            expected = str(ctx.get("expected", "?"))
            what = f"must be one of {expected}"
            if isinstance(value, str):
                what += did_you_mean(value, re.findall(r"'([^']*)'", expected))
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
            what = str(cause) if cause is not None else re.sub(r"^Value error, ", "", str(err.get("msg", "")))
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
            what = re.sub(r"^(Value error|Assertion failed), ", "", str(err.get("msg", etype)))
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
