"""gcs.core.config: loading, overrides, and errors that name the key, the value and the range."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from pydantic import BaseModel

from gcs.core import config as C
from gcs.core.config import ConfigError, FlightConfig, load_config, toml_dumps
from gcs.wire.errors import UserFacingError
from gcs.wire.zenoh_conf import ZenohOptions

DEFAULT_TOML = Path(C.__file__).parents[1] / "data" / "default.toml"  # gcs/data/default.toml


def problems(overrides: dict[str, object], path: Path | None = None) -> list[str]:
    with pytest.raises(ConfigError) as exc:
        load_config(path, overrides)
    return exc.value.problems


def test_defaults() -> None:
    cfg = load_config(None)
    assert cfg.vehicle == "drone1" and cfg.controller == "hodfc"
    assert [s.key for s in cfg.sources] == ["vrpn_mocap/drone1/pose"]
    assert cfg.sources[0].frame == "enu" and cfg.sources[0].sigma_m == 0.001
    assert cfg.sources[0].label == "vrpn_mocap/drone1/pose"
    assert cfg.mavlink.connection == "udpin:127.0.0.1:14550"
    assert (cfg.mavlink.source_system, cfg.mavlink.source_component) == (245, 190)
    assert cfg.loop.rate_hz == 120.0 and cfg.loop.mode == "mocap"
    assert cfg.zenoh.options() == ZenohOptions(connect=("tcp/127.0.0.1:7447",))
    assert cfg.trajectory.name == "hover" and cfg.trajectory.duration_s is None
    assert cfg.failsafe.hold_after_s < cfg.failsafe.land_after_s
    assert cfg.record.root == Path("recordings") and cfg.record.dir is None
    assert cfg.viewer == "none"


def test_channels_are_the_laws_channels_in_their_order() -> None:
    """The configuration spells the channel names itself (it loads without numpy): they are
    controllers.CHANNELS, in that order, the order of every recording's columns."""
    import controllers

    assert C.CHANNELS == controllers.CHANNELS == ("z", "yaw", "x", "y")


def test_default_source_follows_the_vehicle() -> None:
    assert load_config(None, {"vehicle": "cf2"}).sources[0].key == "vrpn_mocap/cf2/pose"


def test_models_are_frozen_and_forbid_extras() -> None:
    cfg = load_config(None)
    with pytest.raises(ValueError, match="frozen"):
        cfg.loop.rate_hz = 10.0

    def walk(model: type[BaseModel]) -> None:
        assert model.model_config.get("extra") == "forbid", model
        assert model.model_config.get("frozen") is True, model
        for f in model.model_fields.values():
            sub = C._unwrap_model(f.annotation)
            if sub is not None:
                walk(sub)

    walk(FlightConfig)


def test_file_then_overrides(tmp_path: Path) -> None:
    p = tmp_path / "lab.toml"
    p.write_text(
        'controller = "pid"\n[loop]\nrate_hz = 200\nmode = "timer"\n'
        '[[sources]]\nkey = "a/pose"\nsigma_m = 0.002\n[[sources]]\nkey = "b/pose"\nframe = "yup"\n'
    )
    cfg = load_config(p, {"loop.rate_hz": 100, "sources.1.sigma_m": 0.01, "trajectory.duration_s": None,
                          "trajectory.params.radius_m": 1.0, "trajectory.name": "circle"})
    assert cfg.controller == "pid"
    assert cfg.loop.rate_hz == 100 and cfg.loop.mode == "timer"
    assert [(s.key, s.frame, s.sigma_m) for s in cfg.sources] == [("a/pose", "enu", 0.002), ("b/pose", "yup", 0.01)]
    assert cfg.trajectory.name == "circle" and cfg.trajectory.params == {"radius_m": 1.0}
    assert cfg.trajectory.duration_s is None  # None overrides mean "not given"


def test_override_replaces_sources_list() -> None:
    cfg = load_config(None, {"sources": [{"key": "x/pose"}, {"key": "*/y/pose/**", "frame": "ned"}]})
    assert [s.key for s in cfg.sources] == ["x/pose", "*/y/pose/**"]
    cfg = load_config(None, {"sources.0.frame": "ned"})  # a field of the default source
    assert cfg.sources[0].key == "vrpn_mocap/drone1/pose" and cfg.sources[0].frame == "ned"


def test_overrides_mapping_is_not_mutated() -> None:
    ov = {"loop.rate_hz": 100}
    load_config(None, ov)
    assert ov == {"loop.rate_hz": 100}


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [
        ({"limits.max_xy_speed_mps": -1.0}, "config: limits.max_xy_speed_mps = -1.0: must be > 0"),
        ({"limits.max_speed": 1}, "config: unknown key 'limits.max_speed' (known: max_xy_speed_mps, "
                                  "max_z_speed_mps, max_yaw_rate_radps)"),
        ({"colour": "red"}, "config: unknown key 'colour' (known: vehicle, controller, gains"),
        ({"controller": "lqr"}, "config: controller = 'lqr': must be one of 'hodfc', 'pid' or 'adrc'"),
        ({"loop.rate_hz": 1000}, "config: loop.rate_hz = 1000: must be <= 500"),
        ({"loop.rate_hz": 10}, "config: loop.rate_hz = 10: must be >= 20"),
        ({"loop.rate_hz": "fast"}, "config: loop.rate_hz = 'fast': must be a valid number"),
        ({"loop.mode": "free"}, "config: loop.mode = 'free': must be one of 'mocap', 'timer' or 'lockstep'"),
        ({"mavlink.source_system": 0}, "config: mavlink.source_system = 0: must be >= 1"),
        ({"mavlink.odometry_rate_hz": 60}, "config: mavlink.odometry_rate_hz = 60: must be <= 50"),
        ({"mavlink.connection": "radio"}, "config: mavlink.connection = 'radio': must be a pymavlink connection"),
        ({"zenoh.connect": ["tcp/127.0.0.1"]}, "config: zenoh.connect = [\"tcp/127.0.0.1\"]: Zenoh endpoint"),
        ({"zenoh.listen": ["bogus"]}, "config: zenoh.listen = [\"bogus\"]: Zenoh endpoint 'bogus'"),
        ({"geofence.min_enu_m": [5, 0, 0]}, "config: geofence.min_enu_m[0] = 5.0: must be < max_enu_m[0] = 3.0"),
        ({"geofence.max_enu_m": [3, 3]}, "config: geofence.max_enu_m = [3, 3]: too few values"),
        ({"failsafe.land_after_s": 0.05}, "config: failsafe.land_after_s = 0.05: must be > hold_after_s = 0.1"),
        ({"fusion.quat_norm_tol": 1.5}, "config: fusion.quat_norm_tol = 1.5: must be < 1"),
        ({"fusion.stale_after_s": 0}, "config: fusion.stale_after_s = 0: must be > 0"),
        ({"sources": []}, "config: sources = []: at least one mocap source is needed"),
        ({"sources.0.sigma_m": 0}, "config: sources[0].sigma_m = 0: must be > 0"),
        ({"sources.0.frame": "zup"}, "config: sources[0].frame = 'zup': must be one of 'enu', 'ned' or 'yup'"),
        ({"sources": [{"frame": "enu"}]}, "config: sources[0].key is required"),
        ({"vehicle": "my drone"}, "config: vehicle = 'my drone': must match"),
        ({"viewer": "web"}, "config: viewer = 'web': must be one of 'none', 'spawn', 'serve' or 'connect'"),
        ({"trajectory.name": "square"}, "config: trajectory.name = 'square': unknown trajectory (known: hover,"),
        ({"trajectory.name": "circle", "trajectory.params.radius_m": -1},
         "config: trajectory.params.radius_m = -1.0: must be > 0"),
        ({"trajectory.params.speed": 1}, "config: trajectory.params.speed = 1.0: unknown parameter for hover "
                                         "(allowed: height_m, x_m, y_m, yaw_rad)"),
        ({"trajectory.duration_s": -5}, "config: trajectory.duration_s = -5: must be > 0"),
        ({"gains.q": {}}, "config: unknown key 'gains.q': must be one of 'z', 'yaw', 'x' or 'y'"),
        ({"viewer_url": "http://x"}, "config: viewer_url = 'http://x': must be a Rerun gRPC URL"),
    ],
)
def test_one_sentence_per_problem(overrides: dict[str, object], expected: str) -> None:
    found = problems(overrides)
    assert len(found) == 1, found
    assert found[0].startswith(expected), found[0]


def test_range_is_named_when_bounded_on_both_sides() -> None:
    assert problems({"loop.rate_hz": 1000}) == [
        "config: loop.rate_hz = 1000: must be <= 500.0 (allowed: >= 20.0 and <= 500.0)"]


def test_several_problems_are_all_reported() -> None:
    found = problems({"loop.rate_hz": 1, "limits.max_z_speed_mps": -1, "controller": "x"})
    assert len(found) == 3
    assert {p.split(" = ")[0] for p in found} == {"config: loop.rate_hz", "config: limits.max_z_speed_mps",
                                                  "config: controller"}


def test_config_error_is_user_facing_value_error() -> None:
    with pytest.raises(ConfigError) as exc:
        load_config(None, {"loop.rate_hz": 1})
    assert isinstance(exc.value, UserFacingError) and isinstance(exc.value, ValueError)
    assert "\n" not in str(exc.value)


def test_gains_are_checked_by_building_the_law() -> None:
    cfg = load_config(None, {"gains.z.a": 3.0})
    assert cfg.gains == {"z": {"a": 3.0}}
    assert problems({"gains.z.a": -1}) == ["config: gains.z.a = -1: must be in (0, 100] (the paper uses 2..30)"]
    found = problems({"gains.yaw.kp": 1.0})  # a PID gain given to HODFC
    assert found[0].startswith("config: unknown key 'gains.yaw.kp' (known: a, ")
    assert load_config(None, {"controller": "pid", "gains.x.kp": 1.5}).gains == {"x": {"kp": 1.5}}
    found = problems({"controller": "pid", "gains.x.kp": -3})
    assert found[0].startswith("config: gains.x.kp = -3: must be in [0, ")


def test_bad_files(tmp_path: Path) -> None:
    assert problems({}, tmp_path / "missing.toml") == [f"config: file {str(tmp_path / 'missing.toml')!r} not found"]
    bad = tmp_path / "bad.toml"
    bad.write_text("[loop\nrate_hz = 1")
    assert problems({}, bad)[0].startswith(f"config: {str(bad)!r} is not valid TOML")
    typo = tmp_path / "typo.toml"
    typo.write_text("[limit]\nmax_xy_speed_mps = 1.0\n")
    assert problems({}, typo)[0].startswith("config: unknown key 'limit' (known: ")


def test_bad_override_keys() -> None:
    assert problems({"loop..rate_hz": 1})[0].startswith("config: override key 'loop..rate_hz' is not a dotted key")
    assert problems({"vehicle": "d", "vehicle.name": "x"})[0] == "config: override 'vehicle.name': vehicle is not a table"
    assert problems({"vehicle.name": "x"})[0] == 'config: vehicle = {"name": "x"}: must be a valid string'
    assert problems({"sources.5.key": "x"})[0].startswith("config: override 'sources.5.key': index '5' out of range")


def test_default_toml_is_the_defaults_and_names_every_key() -> None:
    assert load_config(DEFAULT_TOML) == load_config(None)
    text = DEFAULT_TOML.read_text()

    def walk(model: type[BaseModel], section: str) -> None:
        for name, f in model.model_fields.items():
            sub = C._unwrap_model(f.annotation)
            header = f"{section}.{name}" if section else name
            if sub is not None or getattr(f.annotation, "__origin__", None) is dict:
                assert re.search(rf"^#? ?\[\[?{re.escape(header)}\]\]?\s*$", text, re.M), f"no [{header}] table"
                if sub is not None:
                    walk(sub, header)
            else:
                assert re.search(rf"^#? ?{re.escape(name)} = ", text, re.M), f"{section}.{name} not in default.toml"

    walk(FlightConfig, "")


def test_resolved_dict_round_trips_through_toml(tmp_path: Path) -> None:
    cfg = load_config(None, {
        "controller": "adrc", "trajectory.name": "circle", "trajectory.duration_s": 12.5,
        "trajectory.params": {"radius_m": 1.2}, "sources": [{"key": "a", "name": "opti", "frame": "yup"},
                                                           {"key": "b", "sigma_m": 0.01}],
        "mavlink.signing_key": "/tmp/key", "record.dir": str(tmp_path), "zenoh.extra": {"a/b": True},
        "sim": {"airframe": "heavy", "seed": 3}, "viewer": "connect", "viewer_url": "rerun+http://127.0.0.1:1/proxy",
    })
    d = cfg.resolved_dict()
    json.dumps(d)  # plain JSON-able
    assert d["record"]["dir"] == str(tmp_path) and d["sources"][0]["name"] == "opti"
    p = tmp_path / "config.toml"
    p.write_text(toml_dumps(d))
    assert load_config(p) == cfg
    assert C.config_from_dict(d) == cfg


def test_toml_dumps_quotes_odd_keys() -> None:
    text = toml_dumps({"a": {"b/c": 1, "d": [1.5, 2.0], "e": "x\"y", "f": None}})
    import tomllib

    assert tomllib.loads(text) == {"a": {"b/c": 1, "d": [1.5, 2.0], "e": "x\"y"}}
