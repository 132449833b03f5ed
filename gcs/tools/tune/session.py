"""``gcs tune``, the parts with I/O: fly the identification manoeuvre, read its recording, fit, design,
and write the gain file with its plots.

The manoeuvre is a flight like ``gcs fly``'s (:class:`gcs.runtime.flight.Flight`): the same connections,
pre-flight checks, limits, geofence, failsafes and recording, and Ctrl-C lands. Its trajectory is
a hover at the hover point for the manoeuvre's length; its laws are PID with the paper's gains
(Table 2: model-free, and known to hold a quadrotor), holding the vehicle while the manoeuvre
(:mod:`gcs.tools.tune.manoeuvre`) adds doublets to their commands. Nothing is fitted unless the flight
completed and every channel's segment is whole; a broken manoeuvre is refused with its reason,
with the vehicle already landed by the flight itself.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gcs.core.config import FlightConfig, config_from_dict, toml_dumps
from gcs.tools.tune.design import ChannelDesign, design_channel
from gcs.tools.tune.ident import (
    ChannelData,
    ChannelModel,
    FitError,
    check_fit,
    fit_channel,
    model_output,
    noise_level,
)
from gcs.tools.tune.manoeuvre import CHANNEL_ORDER, Manoeuvre
from gcs.wire.errors import UserFacingError

LAWS: tuple[str, ...] = ("hodfc", "pid", "adrc")
#: The recording of a tune flight says so in metrics.json ("tune": {...}); --from reads it back.
TUNE_META_KEY = "tune"
#: Margin kept from the geofence's faces around the manoeuvre, m.
FENCE_MARGIN_M = 0.3


class TuneError(UserFacingError, ValueError):
    """The manoeuvre cannot be flown here, or its data cannot be used; the message says why."""


@dataclass
class TuneResult:
    """What a tune gave: per channel the model and the design; the gain file and its plots."""

    models: dict[str, ChannelModel]
    designs: dict[str, ChannelDesign]
    record_dir: Path
    out: Path
    plots: list[Path]
    data: dict[str, Any]


def manoeuvre_config(base: FlightConfig, manoeuvre: Manoeuvre) -> FlightConfig:
    """The manoeuvre's flight: ``base``'s vehicle, connections, mocap, limits, geofence, failsafes and
    loop; PID with the paper's gains; a hover at the geofence's centre at the take-off height for
    the manoeuvre's length. Raises :class:`TuneError` when the manoeuvre does not fit the geofence
    or the limits."""
    lo, hi = base.geofence.min_enu_m, base.geofence.max_enu_m
    h = base.flight.takeoff_height_m
    centre = (0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]))
    for i, ch in enumerate(("x", "y", "z")):
        here = centre[i] if i < 2 else h
        reach = manoeuvre.excursion(ch) + FENCE_MARGIN_M
        if here - reach < lo[i] or here + reach > hi[i]:
            raise TuneError(
                f"the {ch} doublets move the vehicle up to {manoeuvre.excursion(ch):.2f} m from its hover point "
                f"({ch} = {here:.2f} m), which with a {FENCE_MARGIN_M:g} m margin leaves the geofence "
                f"{lo[i]:g}..{hi[i]:g} m: give a smaller --amplitude, a larger geofence"
                + (" or a take-off height nearer its middle (flight.takeoff_height_m)" if ch == "z" else ""))
    limits = {"x": base.limits.max_xy_speed_mps, "y": base.limits.max_xy_speed_mps,
              "z": base.limits.max_z_speed_mps, "yaw": base.limits.max_yaw_rate_radps}
    for ch in manoeuvre.channels:
        if manoeuvre.amplitude(ch) > 0.7 * limits[ch]:
            raise TuneError(f"the {ch} doublets ({manoeuvre.amplitude(ch):g}) would run into the speed limit "
                            f"{limits[ch]:g}: give a smaller --amplitude or raise the limit in [limits]")
    data = base.resolved_dict()
    data.update({"controller": "pid", "gains": {}, "gain_set": "paper (holding for the manoeuvre)", "tune": {},
                 "disturbances": []})
    data["trajectory"] = {"name": "hover", "params": {"x_m": centre[0], "y_m": centre[1], "height_m": h},
                          "duration_s": manoeuvre.duration_s}
    return config_from_dict(data)


def read_samples(path: Path) -> dict[str, np.ndarray]:
    """samples.parquet as columns."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    return {c: np.asarray(table.column(c).to_numpy(zero_copy_only=False)) for c in table.column_names}


def segments(samples: Mapping[str, np.ndarray], manoeuvre: Manoeuvre) -> tuple[dict[str, ChannelData],
                                                                              dict[str, float]]:
    """Each channel's segment of the recording (trajectory time, the command sent, the measured
    output; yaw unwrapped) and each channel's noise (m, rad) over the lead hold. Raises
    :class:`FitError` naming the channel and the time when a segment is broken (a tick without a
    pose or without control: mocap lost, a failsafe hold, the flight ended early)."""
    t = np.asarray(samples["t"], dtype=np.float64)
    track = np.asarray(samples["phase"]) == "track"
    if not track.any():
        raise FitError("the recording has no tracking phase: the manoeuvre was never flown")
    columns = {"x": samples["x"], "y": samples["y"], "z": samples["z"], "yaw": samples["yaw"]}
    lead0, lead1 = manoeuvre.lead
    lead = track & (t >= lead0) & (t < lead1)
    out: dict[str, ChannelData] = {}
    noise: dict[str, float] = {}
    for ch in manoeuvre.channels:
        y_all = np.asarray(columns[ch], dtype=np.float64)
        lead_y = y_all[lead]
        lead_y = lead_y[np.isfinite(lead_y)]
        noise[ch] = noise_level(np.unwrap(lead_y) if ch == "yaw" else lead_y) if lead_y.size else math.nan
        t0, t1 = manoeuvre.segments[ch]
        sel = (t >= t0) & (t < t1)
        in_track = sel & track
        if not in_track.any() or float(t[in_track][-1]) < t1 - 0.5:
            last = float(t[track][-1]) if track.any() else math.nan
            raise FitError(f"tune {ch}: the manoeuvre ended at t = {last:.1f} s, before this channel's part "
                           f"({t0:.1f} .. {t1:.1f} s) was flown")
        bad = sel & ~(track & (np.asarray(samples["output"]) == "control") & np.isfinite(y_all)
                      & np.isfinite(np.asarray(samples[f"u_{ch}"], dtype=np.float64)))
        if bad.any():
            when = float(t[np.flatnonzero(bad)[0]])
            phase = str(np.asarray(samples["phase"])[np.flatnonzero(bad)[0]])
            raise FitError(f"tune {ch}: the manoeuvre was broken at t = {when:.2f} s (phase {phase}: the mocap was "
                           "lost or the vehicle held); nothing was fitted. Check the mocap's view of the vehicle "
                           "and run gcs tune again")
        y = np.unwrap(y_all[sel]) if ch == "yaw" else y_all[sel]
        out[ch] = ChannelData(ch, t[sel], np.asarray(samples[f"u_{ch}"], dtype=np.float64)[sel], y)
    return out, noise


def identify(samples: Mapping[str, np.ndarray], manoeuvre: Manoeuvre) -> dict[str, ChannelModel]:
    """A checked model per channel (:func:`gcs.tools.tune.ident.fit_channel`, :func:`check_fit`)."""
    data, noise = segments(samples, manoeuvre)
    models: dict[str, ChannelModel] = {}
    for ch, d in data.items():
        model = fit_channel(d, noise=noise[ch])
        check_fit(model)
        models[ch] = model
    return models


def design(models: Mapping[str, ChannelModel], *, rate_hz: float,
           bandwidth_radps: float | None = None) -> dict[str, ChannelDesign]:
    """:func:`gcs.tools.tune.design.design_channel` for every channel; a refusal becomes a :class:`TuneError`."""
    from gcs.tools.tune.design import DesignError

    out = {}
    for ch, m in models.items():
        try:
            out[ch] = design_channel(m, rate_hz=rate_hz, bandwidth_radps=bandwidth_radps)
        except DesignError as exc:
            raise TuneError(str(exc)) from None
    return out


def gain_file_data(models: Mapping[str, ChannelModel], designs: Mapping[str, ChannelDesign],
                   controllers: Sequence[str], meta: Mapping[str, Any]) -> dict[str, Any]:
    """The gain file's tables: ``[gains.<law>.<channel>]`` for each law designed, and ``[tune]`` with
    the identified model, fit quality, bandwidth and predicted poles per channel (``meta``: what was
    tuned, where and when)."""
    gains: dict[str, Any] = {law: {ch: _plain(designs[ch].gains[law]) for ch in CHANNEL_ORDER if ch in designs}
                             for law in controllers}
    tune: dict[str, Any] = dict(meta)
    tune["model"] = {ch: _plain(m.as_dict()) for ch, m in models.items()}
    tune["design"] = {ch: _plain(d.as_dict()) for ch, d in designs.items()}
    return {"gain_set": f"tuned by gcs tune ({meta.get('vehicle_description', 'this vehicle')})", "gains": gains,
            "tune": tune}


def _plain(v: Any) -> Any:
    """JSON/TOML-friendly: floats rounded to 6 significant digits, NaN left out."""
    if isinstance(v, Mapping):
        return {k: _plain(x) for k, x in v.items() if not (isinstance(x, float) and not math.isfinite(x))}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, float):
        return float(f"{v:.6g}")
    return v


def write_gain_file(path: Path, data: Mapping[str, Any], header: str) -> Path:
    """Write the gain file (refusing to replace an existing file) and check that it loads as a
    flight configuration."""
    path = Path(path)
    if path.exists():
        raise TuneError(f"{path} exists already; give another --out (gcs tune never replaces a file)")
    text = header + toml_dumps(data)
    from gcs.core.config import load_config

    parent = path.parent
    if not parent.is_dir():
        raise TuneError(f"--out {path}: the folder {parent} does not exist")
    tmp = parent / f".{path.name}.partial"
    tmp.write_text(text, encoding="utf-8")
    try:
        load_config(tmp)
    except Exception:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(path)
    return path


def header_lines(meta: Mapping[str, Any]) -> str:
    """The comment at the top of a gain file."""
    return ("# Gains made by `gcs tune` for one vehicle: fly them with\n"
            "#     gcs fly --config THIS_FILE ...     or     gcs fly --gains THIS_FILE ...\n"
            f"# Tuned {meta.get('created_utc', '')} on {meta.get('vehicle_description', 'a vehicle')}.\n"
            "# [gains.<controller>.<channel>] are each law's parameters (controllers/); [tune] is the model\n"
            "# they were designed from (gcs/tools/tune/ident.py) and the design (gcs/tools/tune/design.py).\n\n")


def plot_fits(path: Path, data: Mapping[str, ChannelData], models: Mapping[str, ChannelModel]) -> Path:
    """One figure: per channel, the measured output and the model's, and the command (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chans = [ch for ch in CHANNEL_ORDER if ch in models]
    fig, axes = plt.subplots(len(chans), 1, figsize=(9, 2.6 * len(chans)), squeeze=False)
    for ax, ch in zip(axes[:, 0], chans, strict=True):
        d, m = data[ch], models[ch]
        unit = "rad" if ch == "yaw" else "m"
        ax.plot(d.t_s, d.y, color="black", lw=1.2, label="measured")
        ax.plot(d.t_s, model_output(m, d), color="tab:orange", lw=1.0, ls="--",
                label=f"model: K {m.gain:.2f}, lag {m.lag_s:.3f} s, delay {m.delay_s * 1000:.0f} ms, R² {m.r2:.3f}")
        ax.set_ylabel(f"{ch} ({unit})")
        twin = ax.twinx()
        twin.step(d.t_s, d.u, where="post", color="tab:blue", lw=0.8, alpha=0.6)
        twin.set_ylabel(f"u_{ch} ({unit}/s)", color="tab:blue")
        ax.legend(loc="upper left", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("trajectory time (s)")
    fig.suptitle("gcs tune: measured vs model")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fit_and_write(record_dir: Path, manoeuvre: Manoeuvre, *, out: Path, controllers: Sequence[str],
                  rate_hz: float, bandwidth_radps: float | None, meta: Mapping[str, Any]) -> TuneResult:
    """Identify from the manoeuvre's recording, design, write ``out`` and the fit plot beside it
    (``<out stem>-fit.png``)."""
    samples = read_samples(Path(record_dir) / "samples.parquet")
    data, _ = segments(samples, manoeuvre)
    models = identify(samples, manoeuvre)
    designs = design(models, rate_hz=rate_hz, bandwidth_radps=bandwidth_radps)
    file_data = gain_file_data(models, designs, controllers, meta)
    plot = Path(out).with_name(Path(out).stem + "-fit.png")
    if plot.exists():
        raise TuneError(f"{plot} exists already; give another --out (gcs tune never replaces a file)")
    write_gain_file(Path(out), file_data, header_lines(meta))
    plot_fits(plot, data, models)
    return TuneResult(models, designs, Path(record_dir), Path(out), [plot], file_data)


def tune_meta(cfg: FlightConfig, manoeuvre: Manoeuvre, *, description: str, record_dir: Path) -> dict[str, Any]:
    """``[tune]``'s header keys: when, what, the manoeuvre and the recording it came from."""
    return {"created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "vehicle": cfg.vehicle, "vehicle_description": description, "rate_hz": cfg.loop.rate_hz,
            "loop_mode": cfg.loop.mode, "amplitude_scale": manoeuvre.scale, "recording": str(record_dir)}


def recording_meta(cfg: FlightConfig, manoeuvre: Manoeuvre, description: str,
                   sim: Mapping[str, Any] | None) -> dict[str, Any]:
    """What the manoeuvre's recording keeps in metrics.json (``tune``, and ``sim`` with ``--sim``), so
    that ``gcs tune --from`` can fit it again."""
    out: dict[str, Any] = {TUNE_META_KEY: {"amplitude_scale": manoeuvre.scale, "channels": list(manoeuvre.channels),
                                           "vehicle": cfg.vehicle, "vehicle_description": description}}
    if sim:
        out["sim"] = dict(sim)
    return out


def recorded_meta(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """``[tune]``'s header keys for a gain file fitted again from a recording (``gcs tune --from``)."""
    info = dict(metrics.get(TUNE_META_KEY) or {})
    return {"created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "vehicle": info.get("vehicle", metrics.get("vehicle")),
            "vehicle_description": info.get("vehicle_description", "the recorded vehicle"),
            "rate_hz": metrics.get("rate_hz"), "loop_mode": metrics.get("loop_mode"),
            "amplitude_scale": info.get("amplitude_scale"), **({"sim": metrics["sim"]} if "sim" in metrics else {})}


def recorded_manoeuvre(record_dir: Path) -> tuple[Manoeuvre, dict[str, Any]]:
    """The manoeuvre a tune recording flew (from its metrics.json) and that file's content; a
    :class:`TuneError` for a folder that is not a finished tune recording."""
    path = Path(record_dir) / "metrics.json"
    try:
        metrics = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise TuneError(f"{record_dir} is not a recording (no metrics.json)") from None
    except (OSError, ValueError) as exc:
        raise TuneError(f"{path} cannot be read: {exc}") from None
    info = metrics.get(TUNE_META_KEY) if isinstance(metrics, dict) else None
    if not isinstance(info, dict) or "amplitude_scale" not in info:
        raise TuneError(f"{record_dir} is not a gcs tune recording (its metrics.json has no 'tune' table)")
    channels = tuple(info.get("channels", CHANNEL_ORDER))
    return Manoeuvre(float(info["amplitude_scale"]), channels), metrics


def describe_vehicle(cfg: FlightConfig, sim: Mapping[str, Any] | None) -> str:
    """A few words on what was tuned: the SITL's airframe and autopilot, or the vehicle and its link."""
    if sim:
        return f"SITL {sim.get('airframe', 'indoor')} airframe, {sim.get('autopilot', 'px4')}" + (
            ", lockstep" if sim.get("lockstep") else "")
    return f"vehicle {cfg.vehicle} via {cfg.mavlink.connection}"


LogFn = Callable[[str, str], None]
