"""Who owns which vehicle when several ground stations share Zenoh (docs/PROTOCOL.md, Ownership).

A flying station declares the Zenoh liveliness token ``gcs/<vehicle>/owner/<station zid>`` for each
vehicle it flies and, before it records or sends anything, refuses a vehicle for which another
station's token is alive (:func:`claim_vehicle`; a fleet claims all its vehicles with one query,
:func:`claim_vehicles`). Liveliness tokens vanish with their session, so a crashed station releases
its vehicles. ``session`` is an open ``zenoh.Session``; the functions block for at most
``timeout_s`` of wall time (the query's answers).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from gcs.wire.errors import FlightAborted

#: How long a station waits for the answers to its ownership query, s (wall). A router answers
#: from its token table at once; the deadline only matters when a peer never answers.
OWNER_QUERY_TIMEOUT_S = 2.0


def owner_key(vehicle: str, station: str) -> str:
    """The liveliness token a station holds while it flies ``vehicle``: ``gcs/<vehicle>/owner/<station>``."""
    return f"gcs/{vehicle}/owner/{station}"


def owner_pattern(vehicle: str) -> str:
    """Every station's token for ``vehicle``: ``gcs/<vehicle>/owner/*``."""
    return f"gcs/{vehicle}/owner/*"


class VehicleOwned(FlightAborted):
    """Another ground station already flies this vehicle: refused before anything was sent."""


class OwnerClaim:
    """A held ownership token; :meth:`close` (idempotent) releases it (so does closing the session)."""

    def __init__(self, token: Any, key: str) -> None:
        self.token = token
        self.key = key

    def close(self) -> None:
        token, self.token = self.token, None
        if token is not None:
            try:
                token.undeclare()
            except Exception:  # the session is already closed: the token went with it
                pass


def claim_vehicle(session: Any, vehicle: str, *, timeout_s: float = OWNER_QUERY_TIMEOUT_S) -> OwnerClaim:
    """Declare this station's ownership token for ``vehicle``, then refuse if any other is alive.

    The token is declared *before* the query, on the same session, so of two stations starting at
    once at least one sees the other (the router registers each token before it answers that
    station's query); each then refuses, which is safe — two stations never both command the
    vehicle. Raises :class:`VehicleOwned` naming the other token.
    """
    claim = claim_vehicles(session, [vehicle], timeout_s=timeout_s)[vehicle]
    if isinstance(claim, VehicleOwned):
        raise claim
    return claim


def claim_vehicles(session: Any, vehicles: Sequence[str], *,
                   timeout_s: float = OWNER_QUERY_TIMEOUT_S) -> dict[str, OwnerClaim | VehicleOwned]:
    """:func:`claim_vehicle` for many vehicles at once (one query for all of them, so a fleet of 50
    does not wait 50 query round trips): each vehicle's claim, or the refusal naming the other
    station's token. Tokens of refused vehicles are released. As there, every token is declared
    before the query."""
    station = str(session.info.zid())
    tokens = {v: session.liveliness().declare_token(owner_key(v, station)) for v in vehicles}
    try:
        pattern = owner_pattern(vehicles[0]) if len(vehicles) == 1 else "gcs/*/owner/*"
        replies = session.liveliness().get(pattern, timeout=timeout_s)
        alive = {str(r.ok.key_expr) for r in replies if r.ok is not None}
    except BaseException:
        for token in tokens.values():
            token.undeclare()
        raise
    out: dict[str, OwnerClaim | VehicleOwned] = {}
    for v, token in tokens.items():
        mine = owner_key(v, station)
        others = sorted(k for k in alive if k.startswith(f"gcs/{v}/owner/") and k != mine)
        if others:
            token.undeclare()
            out[v] = VehicleOwned(
                f"vehicle {v!r} is already flown by another ground station (its Zenoh liveliness token "
                f"{others[0]} is alive): refused before arming; two stations must never command one vehicle")
        else:
            out[v] = OwnerClaim(token, mine)
    return out
