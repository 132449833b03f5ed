"""The plant's configuration: one typed, validated object, loadable from TOML.

``PlantConfig`` is the contract between the ground station (``gcs fly --sim``
writes one as TOML) and the plant (``gcs sim --config FILE``). Its field names are
stable; every field is documented below with its unit and allowed range. An
unknown key or an out-of-range value is a :class:`PlantConfigError` naming the
key, the value and what is allowed.

Frames: positions and offsets are ENU world (x east, y north, z up), metres;
yaw is ENU (about +z from +x), radians. Times are sim seconds.

Example (``plant_sim/data/px4_two_sources.toml`` has more)::

    vehicle = "drone1"
    autopilot = "px4"
    lockstep = true
    [[sources]]
    key = "vrpn_mocap/drone1/pose"
    rate_hz = 120
"""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from gcs.wire.errors import UserFacingError
from gcs.wire.simproto import DEFAULT_VEHICLE, default_mocap_key
from gcs.wire.zenoh_conf import DEFAULT_ENDPOINT, ZenohConfigError, check_endpoint

DEFAULT_MAVLINK = "udpout:127.0.0.1:14550"
_MAVLINK_SCHEMES = ("udpout", "udpin", "udp", "tcp", "tcpin")
_VEHICLE_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
# A concrete Zenoh key (publishers cannot put on wildcards): chunks of safe characters.
_KEY_CHUNK_RE = re.compile(r"^[A-Za-z0-9_\-.:@=+,~%]+$")


class PlantConfigError(UserFacingError, ValueError):
    """A plant configuration that cannot be used; the message names key, value and allowed range."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


def _finite(name: str, v: float) -> float:
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite")
    return v


class SourceConfig(_Model):
    """One emulated mocap source (one camera system or one rigid-body tracker)."""

    key: str | None = Field(
        None, description="Zenoh key to publish on; default vrpn_mocap/<vehicle>/pose (no leading slash)."
    )
    frame: Literal["enu", "ned", "yup"] = Field("enu", description="Output frame: enu, ned or yup (Motive Y-up).")
    frame_id: str = Field("world", max_length=255, description="header.frame_id of every PoseStamped.")
    rate_hz: float = Field(120.0, gt=0.0, le=1000.0, description="Sample rate, Hz (sim time).")
    noise_pos_m: float = Field(0.0003, ge=0.0, le=1.0, description="Position white noise std dev per axis, m.")
    noise_att_rad: float = Field(0.002, ge=0.0, le=0.5, description="Attitude noise std dev per axis, rad.")
    latency_s: float = Field(0.004, ge=0.0, le=1.0, description="Delay from exposure to delivery, s.")
    latency_growth_s_per_s: float = Field(
        0.0, ge=0.0, le=0.5,
        description="Fault injection: the delay grows by this much per sim second (latency_s + growth * t), s/s.",
    )
    clock_offset_s: float = Field(
        0.0, ge=0.0, le=2.0e9, description="Mocap clock = sim time + this, s (header.stamp)."
    )
    bias_enu_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="Constant position bias (calibration error), ENU m, each in [-10, 10]."
    )
    dropouts: list[tuple[float, float]] = Field(
        default_factory=list, description="Sim-time windows [t0, t1) with no samples, s."
    )
    occlusion_rate_hz: float = Field(
        0.0, ge=0.0, le=10.0, description="Mean rate of random occlusion bursts (Poisson), 1/s."
    )
    occlusion_mean_s: float = Field(0.1, gt=0.0, le=10.0, description="Mean occlusion burst length (exponential), s.")

    @field_validator("key")
    @classmethod
    def _key(cls, v: str | None) -> str | None:
        if v is None:
            return v
        chunks = v.split("/")
        if not v or any(not c or not _KEY_CHUNK_RE.match(c) for c in chunks):
            raise ValueError(
                "must be a concrete Zenoh key such as vrpn_mocap/drone1/pose (no leading or trailing '/', "
                "no empty chunk, no wildcard '*', '$', '?' or '#')"
            )
        return v

    @field_validator("bias_enu_m")
    @classmethod
    def _bias(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        for c in v:
            if not math.isfinite(c) or abs(c) > 10.0:
                raise ValueError("each component must be finite and in [-10, 10] m")
        return v

    @field_validator("dropouts")
    @classmethod
    def _dropouts(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        for t0, t1 in v:
            if not (math.isfinite(t0) and math.isfinite(t1) and 0.0 <= t0 < t1):
                raise ValueError(f"window [{t0}, {t1}] must satisfy 0 <= t0 < t1 (finite sim seconds)")
        return v

    def resolved_key(self, vehicle: str) -> str:
        return self.key if self.key is not None else default_mocap_key(vehicle)


class Px4Params(_Model):
    """PX4 behaviour; names follow PX4 parameters (COM_OF_LOSS_T, MPC_LAND_SPEED, ...)."""

    com_of_loss_t_s: float = Field(1.0, gt=0.0, le=60.0, description="COM_OF_LOSS_T: offboard setpoint loss, s.")
    hold_before_land_s: float = Field(
        5.0, ge=0.0, le=120.0, description="COM_FAIL_ACT_T: failsafe hold (AUTO.LOITER) before AUTO.LAND, s."
    )
    offboard_min_rate_hz: float = Field(
        2.0, gt=0.0, le=100.0, description="OFFBOARD needs setpoints faster than this over the last 0.5 s, Hz."
    )
    takeoff_alt_m: float = Field(2.5, gt=0.0, le=100.0, description="MIS_TAKEOFF_ALT: NAV_TAKEOFF default, m.")
    takeoff_speed_mps: float = Field(1.5, gt=0.0, le=5.0, description="MPC_TKO_SPEED, m/s.")
    land_speed_mps: float = Field(0.7, gt=0.0, le=3.0, description="MPC_LAND_SPEED, m/s.")
    disarm_land_s: float = Field(2.0, ge=0.0, le=60.0, description="COM_DISARM_LAND: disarm after landing, s.")
    disarm_preflight_s: float = Field(
        10.0, ge=0.0, le=600.0, description="COM_DISARM_PRFLT: disarm when armed but not taken off, s (0 = never)."
    )
    max_vel_xy_mps: float = Field(12.0, gt=0.0, le=30.0, description="MPC_XY_VEL_MAX, m/s.")
    max_vel_up_mps: float = Field(3.0, gt=0.0, le=10.0, description="MPC_Z_VEL_MAX_UP, m/s.")
    max_vel_down_mps: float = Field(1.5, gt=0.0, le=10.0, description="MPC_Z_VEL_MAX_DN, m/s.")
    max_yaw_rate_radps: float = Field(3.49, gt=0.0, le=20.0, description="MC_YAWRATE_MAX, rad/s.")
    pos_xy_p_per_s: float = Field(0.95, gt=0.0, le=10.0, description="MPC_XY_P: position hold gain, 1/s.")
    pos_z_p_per_s: float = Field(1.0, gt=0.0, le=10.0, description="MPC_Z_P, 1/s.")
    yaw_p_per_s: float = Field(2.8, gt=0.0, le=20.0, description="MC_YAW_P: heading hold gain, 1/s.")


class ArduPilotParams(_Model):
    """ArduPilot Copter behaviour; names follow its parameters (GUID_TIMEOUT, LAND_SPEED, ...)."""

    guid_timeout_s: float = Field(3.0, gt=0.0, le=60.0, description="GUID_TIMEOUT: GUIDED velocity timeout, s.")
    takeoff_speed_mps: float = Field(2.5, gt=0.0, le=5.0, description="WPNAV_SPEED_UP (guided takeoff), m/s.")
    land_speed_mps: float = Field(0.5, gt=0.0, le=3.0, description="LAND_SPEED, m/s.")
    land_disarm_s: float = Field(1.0, ge=0.0, le=60.0, description="LAND mode: disarm after touchdown, s.")
    disarm_delay_s: float = Field(
        10.0, ge=0.0, le=600.0, description="DISARM_DELAY: disarm when landed in other modes, s (0 = never)."
    )
    max_vel_xy_mps: float = Field(10.0, gt=0.0, le=30.0, description="WPNAV_SPEED limit on velocity commands, m/s.")
    max_vel_up_mps: float = Field(2.5, gt=0.0, le=10.0, description="WPNAV_SPEED_UP, m/s.")
    max_vel_down_mps: float = Field(1.5, gt=0.0, le=10.0, description="WPNAV_SPEED_DN, m/s.")
    max_yaw_rate_radps: float = Field(3.5, gt=0.0, le=20.0, description="PILOT_Y_RATE, rad/s.")
    pos_xy_p_per_s: float = Field(1.0, gt=0.0, le=10.0, description="PSC_POSXY_P: position hold gain, 1/s.")
    pos_z_p_per_s: float = Field(1.0, gt=0.0, le=10.0, description="PSC_POSZ_P, 1/s.")
    yaw_p_per_s: float = Field(4.5, gt=0.0, le=20.0, description="ATC_ANG_YAW_P: heading hold gain, 1/s.")


class PlantConfig(_Model):
    """Everything ``gcs sim`` / ``plant-sim`` needs. Field names are a stable interface."""

    vehicle: str = Field(DEFAULT_VEHICLE, description="Vehicle name: key prefix sim/<vehicle>/...")
    autopilot: Literal["px4", "ardupilot"] = Field("px4", description="Autopilot flavour to emulate.")
    airframe: str = Field(
        "indoor",
        description="Airframe parameter set (plant_sim.airframes.AIRFRAME_NAMES); an airframe with mocap "
        "defaults (paper) also sets the noise and latency of every source that leaves them out.",
    )
    seed: int = Field(0, ge=0, le=2**63 - 1, description="Seed of every random process (noise, occlusion, wind).")
    rate_hz: float = Field(120.0, gt=0.0, le=1000.0, description="I/O (lockstep) rate, Hz.")
    physics_rate_hz: float = Field(960.0, ge=500.0, le=20000.0, description="Physics integration rate, Hz.")
    lockstep: bool = Field(False, description="Be the clock master and wait for the ground station each step.")
    lockstep_timeout_s: float = Field(
        5.0, gt=0.0, le=3600.0, description="Wall seconds without an answer before free-running."
    )
    mavlink: str = Field(DEFAULT_MAVLINK, description="pymavlink connection string of the autopilot link.")
    system_id: int = Field(
        1, ge=1, le=255,
        description="MAVLink system id the vehicle speaks as (component 1); in a fleet default index + 1.",
    )
    zenoh_listen: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT], description="Zenoh listen endpoints.")
    zenoh_connect: list[str] = Field(default_factory=list, description="Zenoh connect endpoints.")
    zenoh_extra: dict[str, Any] = Field(
        default_factory=dict,
        description="Further Zenoh config keys by JSON5 path, e.g. transport/auth/usrpwd/dictionary_file or "
        "transport/link/tls/listen_certificate (docs/SECURITY.md); the same as the ground station's zenoh.extra.",
    )
    sources: list[SourceConfig] = Field(
        default_factory=lambda: [SourceConfig.model_validate({})], description="Mocap sources (empty: no mocap)."
    )
    initial_pos_enu_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="Start position, ENU m (|x|, |y| <= 1000, z on the floor = 0 .. 100)."
    )
    initial_yaw_rad: float = Field(0.0, ge=-2 * math.pi, le=2 * math.pi, description="Start heading, ENU rad.")
    duration_s: float | None = Field(None, gt=0.0, description="Stop after this many sim seconds (None: run on).")
    truth_log: Path | None = Field(None, description="CSV ground-truth log path (docs/PROTOCOL.md 'Ground truth').")
    signing_key: Path | None = Field(
        None, description="MAVLink 2 signing key file: 64 hex digits, or a passphrase (key = SHA-256 of it)."
    )
    px4: Px4Params = Field(default_factory=lambda: Px4Params.model_validate({}))
    ardupilot: ArduPilotParams = Field(default_factory=lambda: ArduPilotParams.model_validate({}))

    @field_validator("vehicle")
    @classmethod
    def _vehicle(cls, v: str) -> str:
        if not _VEHICLE_RE.match(v):
            raise ValueError("must be 1-64 characters of letters, digits, '_' or '-'")
        return v

    @model_validator(mode="before")
    @classmethod
    def _airframe_mocap(cls, data: Any) -> Any:
        """Sources take the airframe's mocap defaults (``Airframe.mocap``: noise, latency) for the keys
        they leave out; keys a source sets win. Without ``sources`` that is the one default source."""
        from plant_sim.airframes import get_airframe

        if not isinstance(data, dict) or not isinstance(data.get("airframe"), str):
            return data
        try:
            mocap = get_airframe(data["airframe"]).mocap
        except ValueError:
            return data  # the airframe field's validator names the problem
        sources = data.get("sources", [{}])
        if mocap is None or not isinstance(sources, list):
            return data
        keys = mocap.as_source_keys()
        return {**data, "sources": [{**keys, **src} if isinstance(src, dict) else src for src in sources]}

    @field_validator("airframe")
    @classmethod
    def _airframe(cls, v: str) -> str:
        from plant_sim.airframes import AIRFRAME_NAMES

        if v not in AIRFRAME_NAMES:
            raise ValueError(f"must be one of {', '.join(AIRFRAME_NAMES)}")
        return v

    @field_validator("mavlink")
    @classmethod
    def _mavlink(cls, v: str) -> str:
        scheme, _, rest = v.partition(":")
        host, _, port = rest.rpartition(":")
        if scheme not in _MAVLINK_SCHEMES or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(
                f"must be SCHEME:HOST:PORT with SCHEME one of {', '.join(_MAVLINK_SCHEMES)} and a port in "
                "1..65535 (e.g. udpout:127.0.0.1:14550)"
            )
        return v

    @field_validator("zenoh_listen", "zenoh_connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for ep in v:
            try:
                check_endpoint(ep)
            except ZenohConfigError as exc:
                raise ValueError(str(exc)) from exc
        return v

    @field_validator("initial_pos_enu_m")
    @classmethod
    def _initial_pos(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        x, y, z = v
        if not all(math.isfinite(c) for c in v) or abs(x) > 1000 or abs(y) > 1000 or not 0.0 <= z <= 100.0:
            raise ValueError("needs finite |x|, |y| <= 1000 m and 0 <= z <= 100 m")
        return v

    @model_validator(mode="after")
    def _cross(self) -> PlantConfig:
        if self.physics_rate_hz < self.rate_hz:
            raise ValueError(
                f"physics_rate_hz={self.physics_rate_hz:g} must be >= rate_hz={self.rate_hz:g}"
            )
        if not self.zenoh_listen and not self.zenoh_connect:
            raise ValueError("zenoh_listen and zenoh_connect are both empty: the plant would reach nobody")
        keys = [s.resolved_key(self.vehicle) for s in self.sources]
        dup = sorted({k for k in keys if keys.count(k) > 1})
        if dup:
            raise ValueError(f"sources share the key(s) {', '.join(dup)}; each source needs its own key")
        return self

    @property
    def io_period_s(self) -> float:
        return 1.0 / self.rate_hz


def _format_error(exc: ValidationError, model: type[BaseModel], *, prefix: str = "") -> str:
    """One sentence per problem: key, value, what is allowed. ``prefix`` (``vehicle[2]``) leads every key."""
    parts = []
    for err in exc.errors():
        loc = ".".join([prefix] * bool(prefix) + [str(p) for p in err["loc"]]) or "(config)"
        if err["type"] == "extra_forbidden":
            parent: Any = model
            for p in err["loc"][:-1]:
                field = parent.model_fields.get(str(p)) if isinstance(p, str) else None
                ann = field.annotation if field is not None else None
                inner = getattr(ann, "__args__", (ann,))
                parent = next((a for a in inner if isinstance(a, type) and issubclass(a, BaseModel)), parent)
            allowed = ", ".join(parent.model_fields)
            parts.append(f"unknown key {loc!r} (allowed here: {allowed})")
        else:
            msg = str(err["msg"]).removeprefix("Value error, ").replace("Input should be", "must be")
            if err["loc"]:
                parts.append(f"{loc} = {err['input']!r} is not allowed: {msg}")
            elif prefix:
                parts.append(f"{prefix}: {msg}")
            else:
                parts.append(msg)
    return "; ".join(parts) if prefix else "plant config: " + "; ".join(parts)


def make_config(data: dict[str, Any]) -> PlantConfig:
    """Validate a plain dict (e.g. parsed TOML with CLI overrides applied). Raises :class:`PlantConfigError`."""
    try:
        return PlantConfig.model_validate(data)
    except ValidationError as exc:
        raise PlantConfigError(_format_error(exc, PlantConfig)) from None


def read_toml(path: Path) -> dict[str, Any]:
    """Parse a TOML file into a dict (not yet validated). Raises :class:`PlantConfigError`."""
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise PlantConfigError(f"plant config file {str(path)!r} does not exist") from None
    except OSError as exc:
        raise PlantConfigError(f"cannot read plant config file {str(path)!r}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise PlantConfigError(f"plant config file {str(path)!r} is not valid TOML: {exc}") from None


def load_config(path: Path) -> PlantConfig:
    """Read and validate a PlantConfig TOML file."""
    return make_config(read_toml(path))


def to_toml(cfg: PlantConfig) -> str:
    """Serialise a config as TOML (what ``gcs fly --sim`` hands the plant); ``load_config`` reads it back."""
    data = cfg.model_dump(mode="json", exclude_none=True)
    lines: list[str] = []
    tables: list[str] = []
    for k, v in data.items():
        if isinstance(v, dict):
            tables.append(f"\n[{k}]")
            tables.extend(f"{_toml_key(kk)} = {_toml_value(vv)}" for kk, vv in v.items())
        elif k == "sources":
            for src in v:
                tables.append("\n[[sources]]")
                tables.extend(f"{kk} = {_toml_value(vv)}" for kk, vv in src.items())
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    if not data["sources"]:
        lines.append("sources = []")
    return "\n".join(lines + tables) + "\n"


def _toml_key(k: str) -> str:
    """A bare TOML key, or a quoted one (zenoh_extra's keys are JSON5 paths with '/')."""
    import json

    return k if re.fullmatch(r"[A-Za-z0-9_\-]+", k) else json.dumps(k)


def _toml_value(v: Any) -> str:
    import json

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):  # a zenoh_extra value such as connect/retry = {period_init_ms = 100, ...}
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def load_signing_key(path: Path) -> bytes:
    """The 32-byte MAVLink 2 secret key from a file: 64 hex digits, else SHA-256 of the passphrase (as MAVProxy)."""
    import hashlib

    try:
        text = path.read_text(encoding="utf-8").strip()
    except FileNotFoundError:
        raise PlantConfigError(f"signing_key file {str(path)!r} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PlantConfigError(f"signing_key file {str(path)!r} cannot be read as text: {exc}") from None
    if not text:
        raise PlantConfigError(f"signing_key file {str(path)!r} is empty; it needs 64 hex digits or a passphrase")
    if re.fullmatch(r"[0-9A-Fa-f]{64}", text):
        return bytes.fromhex(text)
    return hashlib.sha256(text.encode("utf-8")).digest()


# --- a fleet: many vehicles in one plant process ---------------------------------------------

#: Keys every vehicle of a fleet shares because the fleet has one Zenoh session.
FLEET_SHARED_KEYS = ("zenoh_listen", "zenoh_connect", "zenoh_extra")
#: Tables of a vehicle entry merged key by key into the top level's (the rest replace).
_MERGED_TABLES = ("px4", "ardupilot")
VEHICLE_PLACEHOLDER = "{vehicle}"


class FleetConfig(_Model):
    """N vehicles simulated in one process (``[[vehicle]]`` entries in the TOML).

    ``vehicles`` are complete :class:`PlantConfig` objects, each with its own name, MAVLink
    connection, mocap keys, truth log, seed and system id; ``zenoh_*`` are the one session's
    endpoints (every vehicle carries the same values). Build it with :func:`make_fleet_config`.
    """

    vehicles: list[PlantConfig] = Field(min_length=1, description="The vehicles, in [[vehicle]] order.")
    zenoh_listen: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT])
    zenoh_connect: list[str] = Field(default_factory=list)
    zenoh_extra: dict[str, Any] = Field(default_factory=dict)

    @property
    def names(self) -> list[str]:
        return [v.vehicle for v in self.vehicles]


def is_fleet(data: dict[str, Any]) -> bool:
    """True when plain config data is a fleet (``vehicle`` is an array of tables, not a name)."""
    return isinstance(data.get("vehicle"), list)


def _endpoint_of(connection: str) -> tuple[str, str]:
    """(host, port) of a MAVLink connection string; localhost and 127.0.0.1 are one host."""
    _, _, rest = connection.partition(":")
    host, _, port = rest.rpartition(":")
    return ("127.0.0.1" if host in ("localhost", "127.0.0.1") else host), port


def make_fleet_config(data: dict[str, Any]) -> FleetConfig:
    """Validate fleet data: top-level keys are every vehicle's defaults, ``vehicle`` the entries.

    Each ``[[vehicle]]`` entry is a partial :class:`PlantConfig` with a required ``vehicle``
    name; ``px4``/``ardupilot`` tables merge key by key into the top level's, every other key
    replaces it. Defaults per vehicle: ``seed`` = top-level seed + index, ``system_id`` =
    index + 1, sources without a key publish on ``vrpn_mocap/<name>/pose``, and
    ``{vehicle}`` in a ``truth_log`` path becomes the name. The Zenoh keys
    (:data:`FLEET_SHARED_KEYS`) are top-level only (one session). Names, MAVLink endpoints
    (host and port), mocap keys and truth logs must be unique across vehicles. Errors are one
    :class:`PlantConfigError` naming e.g. ``vehicle[2].mavlink``, the value and what is allowed.
    """
    entries = data.get("vehicle")
    if not isinstance(entries, list) or not entries:
        raise PlantConfigError("plant config: 'vehicle' must be a non-empty array of tables ([[vehicle]]) in a fleet")
    base = {k: v for k, v in data.items() if k != "vehicle"}
    base_cfg = make_config(base)  # top-level problems are named as such, once
    base_seed = base_cfg.seed
    vehicles: list[PlantConfig] = []
    problems: list[str] = []
    for i, entry in enumerate(entries):
        where = f"vehicle[{i}]"
        if not isinstance(entry, dict):
            problems.append(f"{where} = {entry!r} is not allowed: each [[vehicle]] must be a table")
            continue
        if "vehicle" not in entry:
            problems.append(f"{where} has no 'vehicle' name: each [[vehicle]] needs vehicle = \"NAME\"")
            continue
        shared = [k for k in FLEET_SHARED_KEYS if k in entry]
        if shared:
            problems.append(
                f"{where}.{shared[0]} is not allowed per vehicle: the fleet shares one Zenoh session, "
                "set it at the top level")
            continue
        merged: dict[str, Any] = dict(base)
        for k, v in entry.items():
            if k in _MERGED_TABLES and isinstance(v, dict) and isinstance(base.get(k), dict):
                merged[k] = {**base[k], **v}
            else:
                merged[k] = v
        merged.setdefault("system_id", i + 1)
        if "seed" not in entry:
            merged["seed"] = base_seed + i
        if isinstance(merged.get("truth_log"), str | Path):
            merged["truth_log"] = str(merged["truth_log"]).replace(VEHICLE_PLACEHOLDER, str(entry["vehicle"]))
        try:
            vehicles.append(PlantConfig.model_validate(merged))
        except ValidationError as exc:
            problems.append(_format_error(exc, PlantConfig, prefix=where))
    if problems:
        raise PlantConfigError("plant config: " + "; ".join(problems))
    _check_unique(vehicles)
    return FleetConfig(vehicles=vehicles, zenoh_listen=base_cfg.zenoh_listen, zenoh_connect=base_cfg.zenoh_connect,
                       zenoh_extra=base_cfg.zenoh_extra)


def _check_unique(vehicles: list[PlantConfig]) -> None:
    """Names, MAVLink endpoints, mocap keys and truth logs: one vehicle each."""
    seen: dict[tuple[str, Any], int] = {}
    problems: list[str] = []

    def claim(kind: str, value: Any, i: int, field_name: str, shown: Any, allowed: str) -> None:
        j = seen.setdefault((kind, value), i)
        if j != i:
            problems.append(f"vehicle[{i}].{field_name} = {shown!r} is not allowed: vehicle[{j}] "
                            f"({vehicles[j].vehicle}) has it too; {allowed}")

    for i, v in enumerate(vehicles):
        claim("name", v.vehicle, i, "vehicle", v.vehicle, "each vehicle needs its own name")
        claim("mavlink", _endpoint_of(v.mavlink), i, "mavlink", v.mavlink,
              "each vehicle needs its own MAVLink host:port")
        for n, src in enumerate(v.sources):
            key = src.resolved_key(v.vehicle)
            claim("mocap", key, i, f"sources[{n}].key", key, "each vehicle needs its own mocap keys")
        if v.truth_log is not None:
            claim("truth", v.truth_log.resolve(), i, "truth_log", str(v.truth_log),
                  f"each vehicle needs its own file (put {VEHICLE_PLACEHOLDER} in a shared path)")
    if problems:
        raise PlantConfigError("plant config: " + "; ".join(problems))


def load_fleet_config(path: Path) -> FleetConfig:
    """Read and validate a fleet TOML file (``[[vehicle]]`` entries)."""
    return make_fleet_config(read_toml(path))


def fleet_to_data(fleet: FleetConfig) -> dict[str, Any]:
    """Fleet config as plain TOML-able data, every vehicle complete (``make_fleet_config`` reads it back)."""
    vehicles = []
    for v in fleet.vehicles:
        d = v.model_dump(mode="json", exclude_none=True)
        for k in FLEET_SHARED_KEYS:
            d.pop(k, None)
        vehicles.append(d)
    shared = fleet.model_dump(mode="json", include=set(FLEET_SHARED_KEYS))
    return {**shared, "vehicle": vehicles}


def fleet_to_toml(fleet: FleetConfig) -> str:
    """Serialise a fleet as TOML: the shared Zenoh keys, then one ``[[vehicle]]`` per vehicle.

    Tables inside a vehicle (``px4``, ``ardupilot``, ``sources``) are written inline.
    """
    data = fleet_to_data(fleet)
    lines = [f"{k} = {_toml_value(data[k])}" for k in FLEET_SHARED_KEYS if k != "zenoh_extra"]
    if data["zenoh_extra"]:
        lines.append("\n[zenoh_extra]")
        lines.extend(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in data["zenoh_extra"].items())
    for v in data["vehicle"]:
        lines.append("\n[[vehicle]]")
        lines.extend(f"{k} = {_toml_value(x)}" for k, x in v.items())
    return "\n".join(lines) + "\n"
