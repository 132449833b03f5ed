"""The Rerun blueprint of the live dashboard and of replays: one layout, so the first view is useful.

Entity layout (logged by :mod:`gcs.rerun_log`):

* ``world/...``            3D: reference path, flown path, vehicle pose with heading, geofence box
* ``channels/<ch>/ref|actual|error|cmd``  per channel z, yaw, x, y (m or rad; commands m/s or rad/s)
* ``health/<source>/...``  fusion health per mocap source (rate, age, rejections)
* ``loop/...``             loop latency (ms) and overruns
* ``events``               text log: connection, modes, arming, takeoff, disturbances, failsafes, landing
"""

from __future__ import annotations

from typing import Any

CHANNEL_TITLES: tuple[tuple[str, str], ...] = (
    ("z", "height z [m] / u_T [m/s]"),
    ("yaw", "yaw ψ [rad] / u_ψ [rad/s]"),
    ("x", "x east [m] / u_x [m/s]"),
    ("y", "y north [m] / u_y [m/s]"),
)


def make_blueprint() -> Any:
    """3D on the left; the four channels stacked on the right (linked by the shared timeline);
    health, loop latency and the event log below."""
    import rerun.blueprint as rrb

    channels = rrb.Vertical(
        *(rrb.TimeSeriesView(origin=f"channels/{ch}", name=title) for ch, title in CHANNEL_TITLES),
        name="channels",
    )
    bottom = rrb.Horizontal(
        rrb.TimeSeriesView(origin="health", name="fusion health per source"),
        rrb.TimeSeriesView(origin="loop", name="loop latency [ms] and overruns"),
        rrb.TextLogView(origin="events", name="events"),
    )
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(rrb.Spatial3DView(origin="world", name="3D (ENU)"), channels, column_shares=[2, 3]),
            bottom,
            row_shares=[3, 1],
        ),
        collapse_panels=True,
    )
