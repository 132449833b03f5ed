"""``make_law``: a channel's law from its name, the channel defaults and overrides."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from controllers import params as P
from controllers.adrc import ADRC
from controllers.defaults import DEFAULT_ADRC, PAPER_HODFC, PAPER_PID
from controllers.errors import ControllerParamError
from controllers.hodfc import HODFC
from controllers.law import ChannelLaw
from controllers.pid import PID

LAW_NAMES: tuple[str, ...] = ("hodfc", "pid", "adrc")

_DEFAULTS: dict[str, Mapping[str, Mapping[str, Any]]] = {
    "hodfc": PAPER_HODFC,
    "pid": PAPER_PID,
    "adrc": DEFAULT_ADRC,
}


def make_law(name: str, channel: str, overrides: Mapping[str, Any] | None = None) -> ChannelLaw:
    """The law ``name`` ("hodfc", "pid", "adrc") for ``channel`` ("z", "yaw", "x", "y").

    Starts from the channel's defaults (``controllers.defaults``: Tables 1 and 2 for HODFC
    and PID) and applies ``overrides`` (parameter names of that law, e.g. {"a": 7, "lam": 15}
    or {"kp": 1.5}; for HODFC {"poles": [s1, s2], "scale": ..., "k3": ...} replaces "k").
    Unknown names, keys or out-of-range values raise ControllerParamError.
    """
    if name not in LAW_NAMES:
        raise ControllerParamError(f"law = {name!r}: must be one of " + ", ".join(repr(n) for n in LAW_NAMES))
    ch = P.channel(name, channel)
    params = dict(_DEFAULTS[name][ch])
    extra = dict(overrides or {})
    if name == "hodfc" and "poles" in extra:
        params.pop("k", None)
        params.setdefault("k3", PAPER_HODFC[ch]["k"][2])
    params.update(extra)
    if name == "hodfc":
        return HODFC.from_params(ch, params)
    if name == "pid":
        return PID.from_params(ch, params)
    return ADRC.from_params(ch, params)
