"""Building Zenoh session configs: peer mode, multicast scouting off, explicit endpoints.

The only module (with the adapters that call it) that knows Zenoh's config keys.
Defaults are loopback only (INTERFACES.md): a plant, bridge or router listens on
``tcp/127.0.0.1:7447``; the ground station and the disturbance CLI connect.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from gcs.wire.errors import EnvironmentProblem, UserFacingError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class ZenohConfigError(UserFacingError, ValueError):
    """An endpoint or Zenoh option that cannot be used."""


def check_endpoint(ep: str) -> str:
    """Validate a Zenoh locator such as ``tcp/127.0.0.1:7447``; returns it unchanged."""
    proto, sep, rest = ep.partition("/")
    if not sep or proto not in {"tcp", "udp", "tls", "quic", "ws", "unixsock-stream"} or not rest:
        raise ZenohConfigError(
            f"Zenoh endpoint {ep!r} is not of the form PROTO/HOST:PORT (e.g. tcp/127.0.0.1:7447)"
        )
    if proto != "unixsock-stream":
        host, colon, port = rest.split("#", 1)[0].rpartition(":")
        if not colon or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ZenohConfigError(f"Zenoh endpoint {ep!r} needs HOST:PORT with a port in 1..65535")
    return ep


@dataclass(frozen=True)
class ZenohOptions:
    """What a process needs to open its Zenoh session.

    ``extra`` holds further config keys as Zenoh's JSON5 paths (e.g.
    ``{"transport/auth/usrpwd/user": "gcs"}``) for TLS, auth or LAN scouting,
    which are documented options and never defaults.
    """

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    mode: str = "peer"
    multicast_scouting: bool = False
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for ep in (*self.connect, *self.listen):
            check_endpoint(ep)
        if self.mode not in {"peer", "client", "router"}:
            raise ZenohConfigError(f"Zenoh mode {self.mode!r} is not one of peer, client, router")


def as_options(connect: Sequence[str] = (), listen: Sequence[str] = (), **kw: Any) -> ZenohOptions:
    return ZenohOptions(connect=tuple(connect), listen=tuple(listen), **kw)


def build_config(opts: ZenohOptions) -> Any:
    """A ``zenoh.Config`` for ``opts``. Imports zenoh lazily so the core stays importable without it."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(opts.mode))
    conf.insert_json5("scouting/multicast/enabled", "true" if opts.multicast_scouting else "false")
    # Gossip scouting would advertise our locators to peers; explicit endpoints only.
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
    for key, value in opts.extra.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


class ZenohPortInUse(EnvironmentProblem):
    """An endpoint the session must listen on is taken by another program. ``endpoint`` names it;
    ``hint`` says which option moves it (callers add theirs with :meth:`with_hint`)."""

    def __init__(self, endpoint: str, hint: str = "") -> None:
        self.endpoint = endpoint
        self.hint = hint
        super().__init__(f"cannot listen on {endpoint}: the port is in use by another program"
                         + (f" ({hint})" if hint else ""))

    def with_hint(self, hint: str) -> ZenohPortInUse:
        """The same error with ``hint``, e.g. "another gcs sim? give this one --zenoh-listen tcp/...:PORT"."""
        return ZenohPortInUse(self.endpoint, hint)


_IN_USE = re.compile(r"address already in use|address in use|os error 98", re.IGNORECASE)
_TAKEN_ENDPOINT = re.compile(r"bound to ((?:tcp|udp|tls|quic|ws)/[^\s:]+:\d+)")


def open_session(opts: ZenohOptions) -> Any:
    """Open a Zenoh session; the caller closes it (``session.close()``). A listen endpoint that is
    taken is :class:`ZenohPortInUse`; any other failure a :class:`ZenohConfigError` with Zenoh's
    sentence (without the source locations of its build)."""
    import zenoh

    try:
        return zenoh.open(build_config(opts))
    except zenoh.ZError as exc:
        text = str(exc)
        if _IN_USE.search(text):
            found = _TAKEN_ENDPOINT.search(text)
            raise ZenohPortInUse(found.group(1) if found else ", ".join(opts.listen)) from None
        plain = re.sub(r" at /\S+\.rs:\d+\.?", "", text).strip()
        where = ", ".join(opts.listen or opts.connect) or "no endpoints"
        raise ZenohConfigError(f"cannot open a Zenoh session ({where}): {plain}") from None
