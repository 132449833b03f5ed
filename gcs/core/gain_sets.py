"""Which gains a flight flies: ``--gains paper|tuned|FILE.toml`` and the SITL's default.

* ``paper`` — the paper's Tables 1 and 2 exactly (HODFC, PID; ADRC, which the paper does not test,
  its defaults in ``controllers/defaults.py``), no feed-forward for HODFC and PID.
* ``tuned`` — the gain file ``gcs tune --sim --lockstep`` made for the SITL airframe flown, shipped
  in ``gcs/data/tuned/<airframe>.toml`` (SITL only: a real vehicle needs its own ``gcs tune``).
* ``FILE.toml`` — a gain file (``[gains.<controller>.<channel>]``, as ``gcs tune`` writes; any
  configuration file's ``[gains]`` works).

Without ``--gains``: ``gcs fly --sim`` flies the shipped tuned gains of its airframe, unless the
configuration sets gains of its own or names its gain set (``gain_set``); a real vehicle flies the configuration's gains (default: the
paper's) until ``gcs tune`` has made its own.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from gcs.core.config import ConfigError, FlightConfig, config_from_dict, read_toml
from gcs.wire.errors import UserFacingError

PAPER = "paper"
TUNED = "tuned"
TUNED_DIR = Path(__file__).parent.parent / "data" / "tuned"  # gcs/data/tuned
PAPER_DESCRIPTION = "paper (Tables 1-2; ADRC: its defaults)"


class GainSetError(UserFacingError, ValueError):
    """A gain set that cannot be used (no such file, no gains in it, none shipped for the airframe)."""


def shipped_tuned(airframe: str) -> Path | None:
    """The shipped gain file of a SITL airframe, if there is one."""
    path = TUNED_DIR / f"{airframe}.toml"
    return path if path.is_file() else None


def load_gain_file(path: Path) -> dict[str, Any]:
    """A gain file's ``gains``, ``tune`` and ``gain_set`` (only those keys), or :class:`GainSetError`."""
    try:
        data = read_toml(Path(path))
    except ConfigError as exc:
        raise GainSetError(f"--gains {path}: {exc}") from None
    gains = data.get("gains")
    if not isinstance(gains, dict) or not gains:
        raise GainSetError(f"--gains {path}: the file has no [gains] tables (gcs tune writes [gains.<controller>."
                           "<channel>]; or give 'paper' or 'tuned')")
    out: dict[str, Any] = {"gains": gains}
    if isinstance(data.get("tune"), dict):
        out["tune"] = data["tune"]
    out["gain_set"] = f"{data.get('gain_set', 'gain file')}: {path}"
    return out


def with_gain_set(cfg: FlightConfig, spec: str | None, *, sim_airframe: str | None) -> FlightConfig:
    """``cfg`` flying the gain set ``spec`` (see the module docstring); ``sim_airframe``: the SITL
    airframe with ``--sim``, None for a real vehicle."""
    data = cfg.resolved_dict()
    if spec is None:
        if sim_airframe is None or cfg.gains or cfg.gain_set is not None:
            return cfg
        path = shipped_tuned(sim_airframe)
        if path is None:
            return cfg
        spec_data = load_gain_file(path)
        spec_data["gain_set"] = f"tuned for the SITL '{sim_airframe}' airframe ({path.name})"
    elif spec.strip().lower() == PAPER:
        spec_data = {"gains": {}, "tune": {}, "gain_set": PAPER_DESCRIPTION}
    elif spec.strip().lower() == TUNED:
        if sim_airframe is None:
            raise GainSetError("--gains tuned is the SITL airframes' shipped gains: it needs --sim (for a real "
                               "vehicle run gcs tune and give its file: --gains FILE.toml)")
        path = shipped_tuned(sim_airframe)
        if path is None:
            raise GainSetError(f"no tuned gains are shipped for the airframe {sim_airframe!r}; make them with "
                               f"gcs tune --sim --lockstep --airframe {sim_airframe} --out FILE.toml")
        spec_data = load_gain_file(path)
        spec_data["gain_set"] = f"tuned for the SITL '{sim_airframe}' airframe ({path.name})"
    else:
        path = Path(spec).expanduser()
        if not path.is_file():
            raise GainSetError(f"--gains {spec!r}: no such file (give paper, tuned or a gain file written by "
                               "gcs tune)")
        spec_data = load_gain_file(path)
    data["gains"] = spec_data["gains"]
    data["tune"] = spec_data.get("tune", {})
    data["gain_set"] = spec_data["gain_set"]
    return config_from_dict(data)
