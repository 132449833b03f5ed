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

from gcs.errors import UserFacingError
from gcs.simproto import DEFAULT_VEHICLE, default_mocap_key
from gcs.zenoh_conf import DEFAULT_ENDPOINT, ZenohConfigError, check_endpoint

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
    airframe: str = Field("indoor", description="Airframe parameter set (plant_sim.airframes.AIRFRAME_NAMES).")
    seed: int = Field(0, ge=0, le=2**63 - 1, description="Seed of every random process (noise, occlusion, wind).")
    rate_hz: float = Field(120.0, gt=0.0, le=1000.0, description="I/O (lockstep) rate, Hz.")
    physics_rate_hz: float = Field(960.0, ge=500.0, le=20000.0, description="Physics integration rate, Hz.")
    lockstep: bool = Field(False, description="Be the clock master and wait for the ground station each step.")
    lockstep_timeout_s: float = Field(
        5.0, gt=0.0, le=3600.0, description="Wall seconds without an answer before free-running."
    )
    mavlink: str = Field(DEFAULT_MAVLINK, description="pymavlink connection string of the autopilot link.")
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


def _format_error(exc: ValidationError, model: type[BaseModel]) -> str:
    """One sentence per problem: key, value, what is allowed."""
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "(config)"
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
            msg = str(err["msg"]).removeprefix("Value error, ")
            if err["loc"]:
                parts.append(f"{loc} = {err['input']!r} is not allowed: {msg}")
            else:
                parts.append(msg)
    return "plant config: " + "; ".join(parts)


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
