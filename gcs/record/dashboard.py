"""The dashboard's look, in one place: the Rerun blueprint (layout) and the series styles.

The live viewer, the saved ``flight.rrd`` and ``gcs replay`` all use :func:`make_blueprint`, so the
first view is useful without clicking: the 3D view on the left; on the right one row per channel (z, yaw, x, y: reference vs actual, error, control output), their time axes linked,
and along the bottom the event log, fusion health per source and the loop's latency and overruns.

Entity layout (logged by :class:`gcs.record.rerun_log.RerunLog`; ENU world frame, SI units):

* ``world``                    view coordinates: right-handed, z up (ENU)
* ``world/path/reference``     static line strip: the planned path (m)
* ``world/path/actual``        line strip: the flown path so far (m), 10 Hz points
* ``world/reference_point``    point: where the reference is now (m), 10 Hz
* ``world/vehicle``            Transform3D per tick: position (m) and attitude (quaternion x y z w);
  its body axes (x red forward, y green left, z blue up) and ``world/vehicle/heading`` (an arrow
  along body +x) show the heading; ``world/vehicle/body`` a box the size of the airframe
* ``world/geofence``           static wireframe box: the configured geofence (m)
* ``channels/<ch>/ref|actual|error|cmd``  for ch in z, yaw, x, y: Scalars per tick. ref, actual and
  error = ref - actual in m (rad for yaw, error wrapped to (-pi, pi]); cmd the applied ENU velocity
  command in m/s (yaw rate in rad/s)
* ``health/<source>/rate_hz|age_ms|rejected``  per mocap source, ~10 Hz: accepted-sample rate (Hz),
  age of the newest accepted sample (ms), rejections so far (count, all reasons)
* ``loop/latency_ms``          per tick with a new pose: newest pose's arrival to setpoint sent (ms)
* ``loop/overruns``            per tick: ticks that overran their period so far (count)
* ``telemetry/<name>``         any extra per-tick scalar the flight passes (not in the layout)
* ``events``                   TextLog: connection, mode changes, arming, take-off, disturbances,
  failsafes, landing (level WARN for failsafes/warnings/disturbances, ERROR for errors/aborts)

Timelines: ``flight_time`` (s since the trajectory started; negative before it) and ``wall_time``.

Styles stay the same across flights: the reference is a thin grey line; a flight's own series
(actual, error, command, flown path, heading arrow) take its controller's colour (HODFC orange, PID
blue, ADRC green), so two recordings of different controllers open together are told apart at a
glance. Series are named after the channel and the controller ("z hodfc"), units in view titles.

A fleet (:func:`fleet_blueprint`) has every vehicle's entities of the list above under
``/vehicles/<name>/`` (one recording for the whole fleet), one 3-D view of all of them, one tab of
channel plots per vehicle, each vehicle in its own colour (:func:`vehicle_color`).

``gcs replay RUN_A RUN_B`` overlays flights by moving each run's series one level down
(``channels/z/actual`` -> ``channels/z/actual/<run tag>``); the views select ``$origin/actual/**``
etc., so the same blueprint shows one flight or several.
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Sequence
from typing import Any

#: (channel, quantity title with unit, command title with unit)
CHANNEL_TITLES: tuple[tuple[str, str, str], ...] = (
    ("z", "height z [m]", "u_T vertical speed [m/s]"),
    ("yaw", "yaw ψ [rad]", "u_ψ yaw rate [rad/s]"),
    ("x", "x east [m]", "u_x [m/s]"),
    ("y", "y north [m]", "u_y [m/s]"),
)
CHANNELS: tuple[str, ...] = tuple(ch for ch, _, _ in CHANNEL_TITLES)
UNITS: dict[str, tuple[str, str]] = {"z": ("m", "m/s"), "yaw": ("rad", "rad/s"), "x": ("m", "m/s"),
                                     "y": ("m", "m/s")}
#: (quantity, view title) of the health views, one line per source in each.
HEALTH_SERIES: tuple[tuple[str, str], ...] = (
    ("rate_hz", "mocap rate [Hz]"),
    ("age_ms", "pose age [ms]"),
    ("rejected", "rejected [count]"),
)

Rgb = tuple[int, int, int]
#: A flight's colour, by controller (on the viewer's dark background).
CONTROLLER_COLORS: dict[str, Rgb] = {"hodfc": (255, 140, 30), "pid": (60, 150, 255), "adrc": (70, 200, 90)}
OTHER_COLOR: Rgb = (190, 120, 255)
#: Colours for further runs of a controller already shown (overlays of two HODFC flights).
ALTERNATE_COLORS: tuple[Rgb, ...] = ((255, 90, 160), (0, 210, 210), (230, 220, 60), (160, 160, 255))
#: Health lines, by the source's position in the configuration.
SOURCE_COLORS: tuple[Rgb, ...] = ((150, 90, 220), (0, 170, 170), (200, 170, 0), (220, 80, 120))
REFERENCE_COLOR: Rgb = (170, 170, 170)
GEOFENCE_COLOR: Rgb = (230, 60, 60)
REFERENCE_WIDTH = 1.5
ACTUAL_WIDTH = 2.0


#: A fleet's vehicles, by their number (drone1 the first colour, drone2 the second, ...).
VEHICLE_COLORS: tuple[Rgb, ...] = ((255, 140, 30), (60, 150, 255), (70, 200, 90), (255, 90, 160),
                                   (0, 210, 210), (230, 220, 60), (190, 120, 255), (240, 80, 60))


def vehicle_color(name: str) -> Rgb:
    """A fleet vehicle's colour, fixed by its name: the trailing number picks it (``drone1`` the first of
    :data:`VEHICLE_COLORS`), other names a stable hash of the name."""
    m = re.search(r"(\d+)$", name)
    index = int(m.group(1)) - 1 if m else zlib.crc32(name.encode("utf-8"))
    return VEHICLE_COLORS[index % len(VEHICLE_COLORS)]


def controller_color(controller: str | None) -> Rgb:
    """The colour of a flight flown with ``controller`` (fixed, so it is the same in every recording)."""
    return CONTROLLER_COLORS.get((controller or "").lower(), OTHER_COLOR)


def entity_part(name: str) -> str:
    """A source name as one entity-path part: characters other than letters, digits, ``_`` and ``-``
    become ``_`` (a mocap key ``vrpn_mocap/drone1/pose`` -> ``vrpn_mocap_drone1_pose``)."""
    part = re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_")
    return part or "source"


def source_color(index: int) -> Rgb:
    """The colour of the ``index``-th mocap source's health lines."""
    return SOURCE_COLORS[index % len(SOURCE_COLORS)]


def series_names(channel: str, controller: str | None) -> dict[str, str]:
    """The legend names of one channel's four series (the same in every recording of a controller)."""
    who = controller or "flight"
    return {"ref": f"{channel} reference", "actual": f"{channel} {who}", "error": f"{channel} error {who}",
            "cmd": f"u_{channel} {who}"}


def make_blueprint(sources: Sequence[str] = (), *, overlay: bool = False) -> Any:
    """The dashboard layout (a ``rerun.blueprint.Blueprint``).

    ``sources``: the mocap sources' names (as given to :meth:`gcs.record.rerun_log.RerunLog.log_health`);
    with them the health row has one view per quantity listing every source, without them a single
    view of everything under ``health``. ``overlay``: several runs in one recording (``gcs replay
    RUN_A RUN_B``): the event log shows which run an event belongs to.
    """
    import rerun.blueprint as rrb
    import rerun.blueprint.encodings as rrbe

    linked = rrb.TimeAxis(link=rrb.components.LinkAxis.LinkToGlobal)

    def series_view(name: str, contents: list[str], *, legend: bool = False) -> Any:
        return rrb.TimeSeriesView(name=name, origin="/", contents=contents, axis_x=linked,
                                  plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop, visible=legend))

    rows = []
    for ch, title, cmd_title in CHANNEL_TITLES:
        base = f"/channels/{ch}"
        unit = UNITS[ch][0]
        rows.append(rrb.Horizontal(
            series_view(f"{title}: reference vs actual", [f"+ {base}/ref/**", f"+ {base}/actual/**"], legend=True),
            series_view(f"{ch} error [{unit}]", [f"+ {base}/error/**"]),
            series_view(cmd_title, [f"+ {base}/cmd/**"]),
            column_shares=[2, 1, 1],
            name=f"channel {ch}",
        ))
    parts = [entity_part(s) for s in sources]
    if parts:
        health = [series_view(title, [f"+ /health/{p}/{q}/**" for p in parts], legend=len(parts) > 1)
                  for q, title in HEALTH_SERIES]
    else:
        health = [series_view("fusion health per source", ["+ /health/**"], legend=True)]
    health += [series_view("loop latency [ms]", ["+ /loop/latency_ms/**"]),
               series_view("overruns [count]", ["+ /loop/overruns/**"])]
    left = rrb.Spatial3DView(
        origin="/world", name="3D (ENU, m)",
        eye_controls=rrb.EyeControls3D(position=(3.2, -4.6, 3.4), look_target=(0.0, 0.0, 0.9),
                                       eye_up=(0.0, 0.0, 1.0)),
    )
    events = rrb.TextLogView(origin="/events", name="events", columns=rrb.TextLogColumns(text_log_columns=[
        rrbe.TextLogColumn("EntityPath", visible=overlay), rrbe.TextLogColumn("LogLevel"),
        rrbe.TextLogColumn("Body")]))
    bottom = rrb.Horizontal(events, *health,
                            column_shares=[4.0] + [1.5] * len(health), name="events and health")
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(left, rrb.Vertical(*rows, name="channels"), column_shares=[2, 3]),
            bottom,
            row_shares=[4, 1.2],
        ),
        rrb.TimePanel(timeline="flight_time", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        auto_views=False,
    )


FLEET_ROOT = "/vehicles"
#: Up to this many vehicles, the fleet layout has a tab per vehicle; beyond, every vehicle in one
#: plot per channel (:func:`fleet_blueprint`).
FLEET_TABS_MAX = 8


def vehicle_root(name: str) -> str:
    """Where a fleet vehicle's entities go: ``/vehicles/<name>`` (its RerunLog's ``entity_prefix``)."""
    return f"{FLEET_ROOT}/{entity_part(name)}"


def fleet_blueprint(vehicles: Sequence[str]) -> Any:
    """The layout of a fleet's one recording (every vehicle's RerunLog writes the single-vehicle layout
    under :func:`vehicle_root`): on the left ONE 3-D view of the whole fleet (every vehicle's pose, body,
    flown and planned path, the geofence; ENU, m), below it the events of every vehicle (the entity
    column names the vehicle); on the right one tab per vehicle with its channel plots (z, yaw, x, y:
    reference vs actual, error, command, time axes linked across every tab), its fusion health and its
    loop latency; beyond :data:`FLEET_TABS_MAX` vehicles, instead of the tabs, every vehicle's error
    and command in one plot per channel, and every vehicle's latency and health. ``vehicles``: the
    fleet's names in order (at least one, each once).
    """
    import rerun.blueprint as rrb
    import rerun.blueprint.encodings as rrbe

    names = [str(v) for v in vehicles]
    if not names:
        raise ValueError("fleet_blueprint: give at least one vehicle name")
    if len(set(names)) != len(names):
        raise ValueError(f"fleet_blueprint: vehicle names must be unique, got {names}")
    linked = rrb.TimeAxis(link=rrb.components.LinkAxis.LinkToGlobal)

    def series_view(name: str, contents: list[str], *, legend: bool = False) -> Any:
        return rrb.TimeSeriesView(name=name, origin="/", contents=contents, axis_x=linked,
                                  plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop, visible=legend))

    if len(names) > FLEET_TABS_MAX:
        right = _fleet_overview(names, series_view)
    else:
        right = rrb.Tabs(*_vehicle_tabs(names, series_view), name="vehicles")
    world = rrb.Spatial3DView(
        origin=FLEET_ROOT, name=f"fleet of {len(names)} (ENU, m)",
        contents=[f"+ {vehicle_root(v)}/world/**" for v in names],
        eye_controls=rrb.EyeControls3D(position=(4.5, -6.5, 4.8), look_target=(0.0, 0.0, 0.9),
                                       eye_up=(0.0, 0.0, 1.0)),
    )
    events = rrb.TextLogView(origin=FLEET_ROOT, name="events (all vehicles)",
                             contents=[f"+ {vehicle_root(v)}/events" for v in names],
                             columns=rrb.TextLogColumns(text_log_columns=[
                                 rrbe.TextLogColumn("EntityPath", visible=True), rrbe.TextLogColumn("LogLevel"),
                                 rrbe.TextLogColumn("Body")]))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(world, events, row_shares=[3, 1], name="fleet"),
            right,
            column_shares=[2, 3],
        ),
        rrb.TimePanel(timeline="flight_time", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        auto_views=False,
    )


def _fleet_overview(names: Sequence[str], series_view: Any) -> Any:
    """A big fleet's right-hand side: per channel every vehicle's error and command in one plot
    each, then every vehicle's loop latency and fusion health. A tab per vehicle would be 15 views
    per vehicle: 750 for 50 vehicles, which takes Rerun about a second per stream to build and the
    viewer long to lay out; any one vehicle's full layout is ``gcs replay <fleet dir>/<vehicle>``."""
    import rerun.blueprint as rrb

    rows = []
    for ch, _title, cmd_title in CHANNEL_TITLES:
        unit = UNITS[ch][0]
        rows.append(rrb.Horizontal(
            series_view(f"{ch} error, every vehicle [{unit}]",
                        [f"+ {vehicle_root(v)}/channels/{ch}/error/**" for v in names]),
            series_view(f"{cmd_title}, every vehicle", [f"+ {vehicle_root(v)}/channels/{ch}/cmd/**" for v in names]),
            name=f"channel {ch}, every vehicle",
        ))
    rows.append(rrb.Horizontal(
        series_view("loop latency [ms], every vehicle", [f"+ {vehicle_root(v)}/loop/latency_ms/**" for v in names]),
        series_view("fusion health, every vehicle", [f"+ {vehicle_root(v)}/health/**" for v in names]),
        name="health and loop, every vehicle",
    ))
    return rrb.Vertical(*rows, name=f"{len(names)} vehicles")


def _vehicle_tabs(names: Sequence[str], series_view: Any) -> list[Any]:
    """A small fleet's right-hand side: one tab per vehicle with its whole single-vehicle layout."""
    import rerun.blueprint as rrb

    tabs = []
    for v in names:
        root = vehicle_root(v)
        rows = []
        for ch, title, cmd_title in CHANNEL_TITLES:
            base = f"{root}/channels/{ch}"
            unit = UNITS[ch][0]
            rows.append(rrb.Horizontal(
                series_view(f"{v} {title}", [f"+ {base}/ref/**", f"+ {base}/actual/**"], legend=True),
                series_view(f"{v} {ch} error [{unit}]", [f"+ {base}/error/**"]),
                series_view(f"{v} {cmd_title}", [f"+ {base}/cmd/**"]),
                column_shares=[2, 1, 1], name=f"{v} channel {ch}",
            ))
        rows.append(rrb.Horizontal(
            series_view(f"{v} fusion health", [f"+ {root}/health/**"], legend=True),
            series_view(f"{v} loop latency [ms]", [f"+ {root}/loop/latency_ms/**"]),
            series_view(f"{v} overruns [count]", [f"+ {root}/loop/overruns/**"]),
            name=f"{v} health and loop",
        ))
        tabs.append(rrb.Vertical(*rows, name=v))
    return tabs


def vehicles_in(entity_paths: Sequence[str]) -> list[str]:
    """The vehicle names found under ``/vehicles/`` in a recording's entity paths, in first-seen order."""
    out: list[str] = []
    for p in entity_paths:
        bits = str(p).strip("/").split("/")
        if len(bits) >= 2 and "/" + bits[0] == FLEET_ROOT and bits[1] not in out:
            out.append(bits[1])
    return out


def sources_in(entity_paths: Sequence[str]) -> list[str]:
    """The source parts found under ``/health/`` in a recording's entity paths (for replays)."""
    out: list[str] = []
    for p in entity_paths:
        bits = str(p).strip("/").split("/")
        if len(bits) >= 3 and bits[0] == "health" and bits[1] not in out:
            out.append(bits[1])
    return out
