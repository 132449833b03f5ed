"""The identification manoeuvre: velocity doublets on one channel at a time, added to the commands of
a holding law. Pure: time passed in.

Per channel, in the order z, yaw, x, y (height first: it is checked before anything moves sideways),
after a :data:`LEAD_S` hold at the start of tracking (where the mocap noise is measured):

    +A for LONG_S, -A for LONG_S   (a doublet: out and back; its long steps show the gain and lag)
    hold for GAP_S
    +A for SHORT_S, -A for SHORT_S (a short doublet: its corners show the delay)
    hold for TAIL_S                (the holding law brings the vehicle back)

A is :data:`AMPLITUDE` per channel times ``scale`` (m/s on x, y, z; rad/s on yaw). The holding law
(the flight's own, with the paper's PID gains during ``gcs tune``) keeps the vehicle near its hover
point; it is told its own share of the command only, as for a command-side disturbance, and the
fit uses the whole command sent. On a vehicle whose command gain is K, a doublet moves the channel
by about K A LONG_S and back: :meth:`Manoeuvre.excursion` is what the geofence check uses.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from gcs.core.config import CHANNELS

CHANNEL_ORDER: tuple[str, ...] = CHANNELS
#: Doublet amplitude per channel at scale 1: m/s, rad/s on yaw.
AMPLITUDE: Mapping[str, float] = {"z": 0.2, "yaw": 0.5, "x": 0.3, "y": 0.3}
LEAD_S = 2.0
LONG_S = 1.5
GAP_S = 1.0
SHORT_S = 0.5
TAIL_S = 2.0
#: A fitted segment starts this long before its channel's first pulse (the command is still zero).
PRE_S = 0.3
#: The geofence check allows for a command gain up to this (a vehicle that moves more than asked).
GAIN_ALLOWANCE = 1.5


@dataclass(frozen=True)
class Pulse:
    """The excitation ``value`` on ``channel`` over [t0_s, t0_s + duration_s) of trajectory time."""

    channel: str
    t0_s: float
    duration_s: float
    value: float


class Manoeuvre:
    """The schedule of doublets (see the module docstring); ``scale`` multiplies every amplitude."""

    def __init__(self, scale: float = 1.0, channels: tuple[str, ...] = CHANNEL_ORDER) -> None:
        if not 0.05 <= scale <= 3.0:
            raise ValueError(f"the manoeuvre amplitude scale {scale!r} must be in [0.05, 3]")
        unknown = [c for c in channels if c not in AMPLITUDE]
        if unknown or not channels:
            raise ValueError(f"channels {list(channels)!r} must be some of {', '.join(CHANNEL_ORDER)}")
        self.scale = float(scale)
        self.channels = tuple(channels)
        pulses: list[Pulse] = []
        segments: dict[str, tuple[float, float]] = {}
        t = LEAD_S
        for ch in self.channels:
            a = AMPLITUDE[ch] * self.scale
            start = t
            for value, dur in ((a, LONG_S), (-a, LONG_S), (0.0, GAP_S), (a, SHORT_S), (-a, SHORT_S)):
                if value:
                    pulses.append(Pulse(ch, t, dur, value))
                t += dur
            t += TAIL_S
            segments[ch] = (start - PRE_S, t)
        self.pulses = tuple(pulses)
        self.segments = segments
        self.duration_s = t

    def amplitude(self, channel: str) -> float:
        """The doublets' amplitude on ``channel`` (m/s, rad/s on yaw)."""
        return AMPLITUDE[channel] * self.scale

    def offset(self, t_s: float) -> dict[str, float] | None:
        """The excitation at trajectory time ``t_s`` by channel (None outside every pulse)."""
        for p in self.pulses:
            if p.t0_s <= t_s < p.t0_s + p.duration_s:
                return {p.channel: p.value}
        return None

    def excursion(self, channel: str) -> float:
        """How far a doublet moves ``channel`` from its hover point at most (m, rad), allowing for a
        command gain up to :data:`GAIN_ALLOWANCE`."""
        return GAIN_ALLOWANCE * self.amplitude(channel) * LONG_S

    @property
    def lead(self) -> tuple[float, float]:
        """The hold before the first pulse, trajectory time (s): where the noise is measured."""
        return 0.2, LEAD_S - 0.1
