"""Airframe parameter sets for the SITL quadrotor: physics (the paper's eq. 1 and 2) and the semi-autopilot tune.

Every number has its unit beside it and its source in the comment; ``plant_sim/README.md``
has the same tables in prose. Frames: body FLU (x forward, y left, z up), world ENU.

The paper's ZY-B/P quadrotor parameters are unknown (its section 4 says so), so the first two
sets here are published models of the same class of vehicle, the third is fitted to the paper and the
fourth is a vehicle ``gcs tune`` was not developed on:

* ``indoor`` (default): a 0.55 kg, 0.17 m-arm indoor quadrotor built on the AscTec Hummingbird
  parameter set shipped with RotorPy (``rotorpy/vehicles/hummingbird_params.py``: inertia, c_T,
  c_M, arm), with the mass raised by mocap markers and a larger battery, fast motors (30 ms).
* ``heavy``: a 1.8 kg, 0.25 m-arm quadrotor built on PX4's Gazebo ``x500`` model (inertia, c_T,
  momentConstant, maxRotVelocity), with deliberately slow motors (80 ms) and more drag, so that
  the ground station's model independence can be shown on a plant that differs in every term.
* ``paper``: the paper's platform as its PID numbers describe it: ``indoor``'s physics (with a
  fitted yaw inertia) behind a delayed, scaled, slower semi-autopilot with a pure yaw-rate loop,
  a hover wobble and the paper's mocap, calibrated so that PID with Table 2's gains reproduces the
  paper's PID column (``gcs/experiment/calibrate_paper.py``; plant_sim/README.md, "The paper platform").
* ``micro``: a 0.25 kg, 0.08 m-arm micro quadrotor on 3" props behind a slow velocity loop and a long
  command path (80 ms delay, gain 1.15, 0.12 s shaping): other mass, lag and delay than the rest.

Every airframe can use the command path (``InnerLoopParams.cmd_*``, ``yaw_hold``), the hover wobble
(:class:`HoverWobble`) and mocap defaults (:class:`MocapDefaults`); their defaults are the ideal path,
no wobble and the mocap source's own defaults, which is what ``indoor`` and ``heavy`` have.

``get_airframe(name)`` returns one of them; an unknown name is a ``ValueError`` listing the names.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

GRAVITY_MPS2 = 9.80665
"""Standard gravity, m/s^2 (acts along -z in ENU)."""

AIRFRAME_NAMES: tuple[str, ...] = ("indoor", "heavy", "paper", "micro")
DEFAULT_AIRFRAME = "indoor"


def _check_vec(name: str, v: tuple[float, ...], n: int, lo: float, hi: float) -> None:
    if len(v) != n:
        raise ValueError(f"{name} must have {n} components, got {len(v)}")
    for c in v:
        _check(name, c, lo, hi)


def _check(name: str, v: float, lo: float, hi: float) -> None:
    if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v) or not lo <= v <= hi:
        raise ValueError(f"{name}={v!r} must be a finite number in [{lo}, {hi}]")


@dataclass(frozen=True)
class InnerLoopParams:
    """The semi-autopilot tune (PX4-style cascade, see ``plant_sim/inner_loop.py``).

    Gains are expressed as accelerations so that one structure serves every airframe:
    velocity gains map m/s of error to m/s^2 of demanded acceleration, attitude gains map
    rad of error to rad/s of rate setpoint, rate gains map rad/s of error to rad/s^2 of
    angular acceleration (multiplied by the airframe inertia to get N*m).

    ``tau_*_s`` are the closed-loop time constants this tune produces on its airframe,
    measured as the 63 % rise time of a setpoint step from hover (the tests re-measure them):
    each command channel behaves like a first-order lag with that time constant.
    """

    # velocity loop, world ENU, PX4 MPC_XY_VEL_*_ACC / MPC_Z_VEL_*_ACC analogues
    vel_xy_p: float  # 1/s
    vel_xy_i: float  # 1/s^2
    vel_xy_d: float  # dimensionless (s * 1/s): m/s^2 per m/s^2 of measured acceleration
    vel_z_p: float  # 1/s
    vel_z_i: float  # 1/s^2
    vel_int_xy_max_mps2: float  # integrator clamp, m/s^2
    vel_int_z_max_mps2: float  # integrator clamp, m/s^2
    vel_xy_max_mps: float  # horizontal setpoint magnitude limit (PX4 MPC_XY_VEL_MAX), m/s
    vel_up_max_mps: float  # climb setpoint limit (MPC_Z_VEL_MAX_UP), m/s
    vel_down_max_mps: float  # descent setpoint limit (MPC_Z_VEL_MAX_DN), m/s
    tilt_max_rad: float  # thrust vector tilt limit (PX4 MPC_TILTMAX_AIR), rad
    thrust_min_norm: float  # collective thrust floor in flight, fraction of max thrust (MPC_THR_MIN)
    thrust_max_norm: float  # collective thrust ceiling, fraction of max thrust (MPC_THR_MAX)
    # attitude loop (PX4 MC_ROLL_P / MC_PITCH_P / MC_YAW_P), 1/s
    att_p: tuple[float, float, float]
    # body rate limits (MC_ROLLRATE_MAX ...), rad/s
    rate_max_radps: tuple[float, float, float]
    # rate loop (MC_ROLLRATE_P/I/D ... as angular accelerations), per body axis FLU
    rate_p: tuple[float, float, float]  # 1/s
    rate_i: tuple[float, float, float]  # 1/s^2
    rate_d: tuple[float, float, float]  # dimensionless
    rate_int_max_radps2: float  # rate integrator clamp, rad/s^2
    yaw_err_max_rad: float  # the integrated yaw setpoint never leads the yaw by more than this, rad
    takeoff_vz_mps: float  # a landed vehicle spools up only for a climb setpoint above this, m/s
    outer_rate_hz: float  # rate of the velocity and attitude loops; the rate loop runs every physics step
    # documented closed-loop behaviour (63 % rise time of a step from hover)
    tau_vel_xy_s: float
    tau_vel_z_s: float
    tau_yaw_rate_s: float
    # --- the command path: how the semi-autopilot receives and follows the station's setpoint ------
    # The defaults are an ideal path: the setpoint drives the velocity loop at once, unscaled, and the
    # yaw is held. Order: delay, then gain, then lag (see plant_sim/inner_loop.py).
    cmd_delay_s: float = 0.0  # transport delay of every setpoint (radio link, the autopilot's scheduling), s
    cmd_gain_xy: float = 1.0  # horizontal velocity flown per velocity commanded, m/s per m/s
    cmd_gain_z: float = 1.0  # vertical velocity flown per velocity commanded, m/s per m/s
    cmd_gain_yaw: float = 1.0  # yaw rate flown per yaw rate commanded, rad/s per rad/s
    cmd_tau_xy_s: float = 0.0  # first-order lag (input shaping) of the horizontal setpoint, s (0: none)
    cmd_tau_z_s: float = 0.0  # first-order lag of the vertical setpoint, s (0: none)
    cmd_tau_yaw_s: float = 0.0  # first-order lag of the yaw-rate setpoint, s (0: none)
    # True: the yaw setpoint integrates the commanded rate and the attitude loop holds it (PX4 offboard,
    # ArduPilot guided); False: a pure yaw-rate loop (the rate setpoint is the command; nothing holds
    # the heading, so a push on the yaw stays until the station corrects it).
    yaw_hold: bool = True

    def __post_init__(self) -> None:
        for name in ("vel_xy_p", "vel_z_p"):
            _check(name, getattr(self, name), 0.01, 100.0)
        for name in ("vel_xy_i", "vel_z_i", "vel_xy_d"):
            _check(name, getattr(self, name), 0.0, 100.0)
        _check("vel_int_xy_max_mps2", self.vel_int_xy_max_mps2, 0.0, 50.0)
        _check("vel_int_z_max_mps2", self.vel_int_z_max_mps2, 0.0, 50.0)
        _check("vel_xy_max_mps", self.vel_xy_max_mps, 0.1, 50.0)
        _check("vel_up_max_mps", self.vel_up_max_mps, 0.1, 20.0)
        _check("vel_down_max_mps", self.vel_down_max_mps, 0.1, 20.0)
        _check("tilt_max_rad", self.tilt_max_rad, 0.01, math.radians(89.0))
        _check("thrust_min_norm", self.thrust_min_norm, 0.0, 0.5)
        _check("thrust_max_norm", self.thrust_max_norm, self.thrust_min_norm, 1.0)
        _check_vec("att_p", self.att_p, 3, 0.01, 100.0)
        _check_vec("rate_max_radps", self.rate_max_radps, 3, 0.01, 50.0)
        _check_vec("rate_p", self.rate_p, 3, 0.01, 1000.0)
        _check_vec("rate_i", self.rate_i, 3, 0.0, 10000.0)
        _check_vec("rate_d", self.rate_d, 3, 0.0, 10.0)
        _check("rate_int_max_radps2", self.rate_int_max_radps2, 0.0, 1000.0)
        _check("yaw_err_max_rad", self.yaw_err_max_rad, 0.01, math.pi)
        _check("takeoff_vz_mps", self.takeoff_vz_mps, 0.0, 5.0)
        _check("outer_rate_hz", self.outer_rate_hz, 10.0, 10000.0)
        for name in ("tau_vel_xy_s", "tau_vel_z_s", "tau_yaw_rate_s"):
            _check(name, getattr(self, name), 0.001, 10.0)
        _check("cmd_delay_s", self.cmd_delay_s, 0.0, 1.0)
        for name in ("cmd_gain_xy", "cmd_gain_z", "cmd_gain_yaw"):
            _check(name, getattr(self, name), 0.05, 20.0)
        for name in ("cmd_tau_xy_s", "cmd_tau_z_s", "cmd_tau_yaw_s"):
            _check(name, getattr(self, name), 0.0, 10.0)
        if not isinstance(self.yaw_hold, bool):
            raise ValueError(f"yaw_hold={self.yaw_hold!r} must be True or False")

    @property
    def ideal_command_path(self) -> bool:
        """True when the command path is the default one: no delay, unit gains, no lags, the yaw held."""
        return (
            self.cmd_delay_s == 0.0
            and self.cmd_gain_xy == 1.0
            and self.cmd_gain_z == 1.0
            and self.cmd_gain_yaw == 1.0
            and self.cmd_tau_xy_s == 0.0
            and self.cmd_tau_z_s == 0.0
            and self.cmd_tau_yaw_s == 0.0
            and self.yaw_hold
        )


@dataclass(frozen=True)
class HoverWobble:
    """A low-frequency disturbance acting on the vehicle while it flies: its hover is never quite still.

    Rotor speed jitter, battery sag and the room's recirculating downwash move a real vehicle by
    millimetres at fractions of a hertz even in still air. The plant models that as an external
    acceleration on each world axis (ENU x, y, z) and an angular acceleration about world +z, each an
    independent first-order Gauss-Markov process (Ornstein-Uhlenbeck: coloured noise with the
    standard deviations below and correlation time ``tau_s``, flat spectrum below ``1 / (2 pi tau_s)``
    Hz). It acts as a force ``m a`` (N) and a torque ``I_z alpha`` (N m) while the vehicle is armed and
    off the floor, never on the ground. Zero standard deviations (the default) switch it off.
    """

    accel_xy_mps2: float = 0.0  # standard deviation of the horizontal acceleration, per world axis, m/s^2
    accel_z_mps2: float = 0.0  # standard deviation of the vertical acceleration, m/s^2
    yaw_accel_radps2: float = 0.0  # standard deviation of the angular acceleration about world +z, rad/s^2
    tau_s: float = 1.0  # correlation time of every component, s

    def __post_init__(self) -> None:
        _check("wobble.accel_xy_mps2", self.accel_xy_mps2, 0.0, 10.0)
        _check("wobble.accel_z_mps2", self.accel_z_mps2, 0.0, 10.0)
        _check("wobble.yaw_accel_radps2", self.yaw_accel_radps2, 0.0, 100.0)
        _check("wobble.tau_s", self.tau_s, 0.01, 100.0)

    @property
    def active(self) -> bool:
        return self.accel_xy_mps2 > 0.0 or self.accel_z_mps2 > 0.0 or self.yaw_accel_radps2 > 0.0


@dataclass(frozen=True)
class MocapDefaults:
    """The camera system an airframe is flown with by default: what a mocap source of the plant gets for
    the keys its configuration leaves out (``plant_sim.config.SourceConfig`` names and units)."""

    noise_pos_m: float  # position white noise, standard deviation per axis, m
    noise_att_rad: float  # attitude white noise, standard deviation per axis, rad
    latency_s: float  # delay from exposure to delivery, s

    def __post_init__(self) -> None:
        _check("mocap.noise_pos_m", self.noise_pos_m, 0.0, 1.0)
        _check("mocap.noise_att_rad", self.noise_att_rad, 0.0, 0.5)
        _check("mocap.latency_s", self.latency_s, 0.0, 1.0)

    def as_source_keys(self) -> dict[str, float]:
        return {"noise_pos_m": self.noise_pos_m, "noise_att_rad": self.noise_att_rad, "latency_s": self.latency_s}


@dataclass(frozen=True)
class Airframe:
    """One quadrotor: the constants of the paper's eq. (1) and (2) plus rotor and contact data.

    Rotor numbering and geometry follow the paper's eq. (2) (X configuration): rotor 1
    front-left, 2 front-right, 3 rear-right, 4 rear-left, each at ``arm_length_m`` from the
    centre on the diagonals. Rotors 1 and 3 spin counter-clockwise seen from above (their
    reaction torque yaws the body clockwise), 2 and 4 clockwise.
    """

    name: str
    description: str
    source: str
    mass_kg: float
    inertia_kgm2: tuple[float, float, float]  # (I_x, I_y, I_z), principal, body FLU
    arm_length_m: float  # l in eq. (2): centre to rotor axis
    c_t: float  # lift coefficient c_T, N/(rad/s)^2 per rotor
    c_m: float  # reaction-torque coefficient c_M, N*m/(rad/s)^2 per rotor
    rotor_tau_s: float  # first-order rotor speed lag time constant, s
    rotor_idle_radps: float  # omega_min: rotor speed when armed at zero thrust command, rad/s
    rotor_max_radps: float  # omega_max, rad/s
    rotor_inertia_kgm2: float  # J_r of one rotor (propeller + motor bell) about its spin axis
    drag_lin: tuple[
        float, float, float
    ]  # (k1, k2, k3): translational drag on air-relative velocity, world ENU, N/(m/s)
    drag_rot: tuple[float, float, float]  # (k4, k5, k6): rotational drag on body rates FLU, N*m/(rad/s)
    inner_loop: InnerLoopParams = field(repr=False)
    # In-flight disturbance of the airframe in its room (default: none).
    wobble: HoverWobble = field(default_factory=HoverWobble, repr=False)
    # The mocap a source gets by default with this airframe (None: SourceConfig's own defaults).
    mocap: MocapDefaults | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        _check("mass_kg", self.mass_kg, 0.01, 100.0)
        _check_vec("inertia_kgm2", self.inertia_kgm2, 3, 1e-7, 100.0)
        _check("arm_length_m", self.arm_length_m, 0.01, 5.0)
        _check("c_t", self.c_t, 1e-12, 1.0)
        _check("c_m", self.c_m, 1e-14, 1.0)
        _check("rotor_tau_s", self.rotor_tau_s, 1e-4, 1.0)
        _check("rotor_max_radps", self.rotor_max_radps, 1.0, 1e5)
        _check("rotor_idle_radps", self.rotor_idle_radps, 0.0, self.rotor_max_radps)
        _check("rotor_inertia_kgm2", self.rotor_inertia_kgm2, 0.0, 1.0)
        _check_vec("drag_lin", self.drag_lin, 3, 0.0, 100.0)
        _check_vec("drag_rot", self.drag_rot, 3, 0.0, 100.0)
        if self.max_thrust_n <= self.mass_kg * GRAVITY_MPS2:
            raise ValueError(
                f"airframe {self.name!r}: max thrust {self.max_thrust_n:.2f} N does not exceed the weight "
                f"{self.mass_kg * GRAVITY_MPS2:.2f} N"
            )

    @property
    def max_thrust_n(self) -> float:
        """Collective thrust with all rotors at omega_max, N."""
        return 4.0 * self.c_t * self.rotor_max_radps**2

    @property
    def hover_rotor_radps(self) -> float:
        """Rotor speed at which the four rotors carry the weight, rad/s."""
        return math.sqrt(self.mass_kg * GRAVITY_MPS2 / (4.0 * self.c_t))

    @property
    def hover_thrust_norm(self) -> float:
        """Hover collective thrust as a fraction of max thrust (PX4's MPC_THR_HOVER)."""
        return self.mass_kg * GRAVITY_MPS2 / self.max_thrust_n

    def with_inner_loop(self, **changes: float | tuple[float, float, float]) -> Airframe:
        """A copy with some inner-loop parameters changed (validated like the originals)."""
        return replace(self, inner_loop=replace(self.inner_loop, **changes))  # type: ignore[arg-type]


# --- the airframes -------------------------------------------------------------------

_INDOOR = Airframe(
    name="indoor",
    description="small indoor quadrotor, 0.55 kg, 0.17 m arm, fast motors (AscTec-Hummingbird class)",
    source=(
        "RotorPy hummingbird_params.py (AscTec Hummingbird: inertia, c_T = k_eta, c_M = k_m, arm d = 0.17 m); "
        "drag k1..k3 linearised at hover from its rotor-drag k_d = 1.19e-4 and inflow k_z = 2.32e-4 kg/rad"
    ),
    # 0.50 kg Hummingbird + mocap markers and a larger battery.
    mass_kg=0.55,
    # RotorPy Hummingbird: Ixx 3.65e-3, Iyy 3.68e-3, Izz 7.03e-3 kg m^2.
    inertia_kgm2=(3.65e-3, 3.68e-3, 7.03e-3),
    arm_length_m=0.17,
    # RotorPy Hummingbird k_eta = 5.57e-6 N/(rad/s)^2, k_m = 1.36e-7 N m/(rad/s)^2.
    c_t=5.57e-6,
    c_m=1.36e-7,
    # Small brushless motors on 8" props respond in tens of ms (RotorPy uses 5 ms, PX4 x500 12.5/25 ms
    # up/down); 30 ms includes ESC filtering, as the task brief sets.
    rotor_tau_s=0.03,
    # PX4 idles armed motors at ~10-15 % throttle; 150 rad/s gives 0.5 N (9 % of the weight).
    rotor_idle_radps=150.0,
    # 950 rad/s (~9100 rpm): max thrust 20.1 N, thrust-to-weight 3.7 (hover at 493 rad/s).
    rotor_max_radps=950.0,
    # 8" (0.2 m) 5 g propeller as a thin rod m L^2 / 12 = 1.7e-5, plus the motor bell ~2e-6 kg m^2.
    rotor_inertia_kgm2=1.9e-5,
    # Rotor drag k_d * sum(omega_hover) = 1.19e-4 * 4 * 493 = 0.23 N/(m/s) horizontally; inflow
    # k_z * 4 * 493 = 0.46 N/(m/s) vertically (RotorPy Hummingbird coefficients at hover).
    drag_lin=(0.23, 0.23, 0.46),
    # Rotational damping: order-of-magnitude estimate (I/k of 3.5-5 s), far slower than the rate loop.
    drag_rot=(1.0e-3, 1.0e-3, 1.4e-3),
    inner_loop=InnerLoopParams(
        vel_xy_p=4.5,
        vel_xy_i=1.9,
        vel_xy_d=0.0,
        vel_z_p=5.0,
        vel_z_i=4.2,
        vel_int_xy_max_mps2=3.0,
        vel_int_z_max_mps2=4.0,
        vel_xy_max_mps=5.0,
        vel_up_max_mps=3.0,
        vel_down_max_mps=1.5,
        tilt_max_rad=math.radians(35.0),
        thrust_min_norm=0.08,
        thrust_max_norm=0.9,
        att_p=(10.0, 10.0, 12.0),
        rate_max_radps=(math.radians(220.0), math.radians(220.0), math.radians(200.0)),
        rate_p=(50.0, 50.0, 30.0),
        rate_i=(20.0, 20.0, 10.0),
        rate_d=(0.9, 0.9, 0.0),
        rate_int_max_radps2=20.0,
        yaw_err_max_rad=0.6,
        takeoff_vz_mps=0.1,
        outer_rate_hz=240.0,
        tau_vel_xy_s=0.27,
        tau_vel_z_s=0.21,
        tau_yaw_rate_s=0.09,
    ),
)

_HEAVY = Airframe(
    name="heavy",
    description="1.8 kg quadrotor, 0.25 m arm, slow motors, more drag (PX4 x500 class)",
    source=(
        "PX4 Gazebo x500 model (base_link inertia 0.0217/0.0217/0.040 kg m^2, motorConstant 8.54858e-6, "
        "momentConstant 0.016 m, maxRotVelocity 1000 rad/s, motors at (+-0.174, +-0.174) m); "
        "mass, motor lag and drag chosen to differ from 'indoor'"
    ),
    # x500 model is 2.0 kg; 1.8 kg is the frame kit with a 4S battery and no payload.
    mass_kg=1.8,
    inertia_kgm2=(0.0217, 0.0217, 0.040),
    # x500 motor positions (0.174, 0.174) m -> 0.246 m from the centre.
    arm_length_m=0.246,
    c_t=8.54858e-6,
    # momentConstant 0.016 m times motorConstant.
    c_m=0.016 * 8.54858e-6,
    # Deliberately slow: large props on low-kV motors behind filtered ESCs (x500 itself: 12.5/25 ms).
    rotor_tau_s=0.08,
    rotor_idle_radps=100.0,
    # x500 maxRotVelocity; max thrust 34.2 N, thrust-to-weight 1.94 (hover at 718 rad/s).
    rotor_max_radps=1000.0,
    # 10" propeller ~12 g as a rod m L^2 / 12 plus bell: ~7e-5 kg m^2.
    rotor_inertia_kgm2=7.0e-5,
    # Larger frame and props: rotor drag scaled with sum(omega_hover) and disc area (estimate).
    drag_lin=(0.55, 0.55, 0.9),
    drag_rot=(8.0e-3, 8.0e-3, 1.2e-2),
    inner_loop=InnerLoopParams(
        vel_xy_p=3.2,
        vel_xy_i=0.98,
        vel_xy_d=0.0,
        vel_z_p=4.0,
        vel_z_i=2.0,
        vel_int_xy_max_mps2=3.0,
        vel_int_z_max_mps2=4.0,
        vel_xy_max_mps=5.0,
        vel_up_max_mps=3.0,
        vel_down_max_mps=1.5,
        tilt_max_rad=math.radians(35.0),
        thrust_min_norm=0.08,
        thrust_max_norm=0.95,
        att_p=(6.5, 6.5, 8.0),
        rate_max_radps=(math.radians(180.0), math.radians(180.0), math.radians(120.0)),
        rate_p=(50.0, 50.0, 20.0),
        rate_i=(8.0, 8.0, 4.0),
        rate_d=(2.0, 2.0, 0.0),
        rate_int_max_radps2=10.0,
        yaw_err_max_rad=0.6,
        takeoff_vz_mps=0.1,
        outer_rate_hz=240.0,
        tau_vel_xy_s=0.38,
        tau_vel_z_s=0.28,
        tau_yaw_rate_s=0.13,
    ),
)

# The paper's platform, fitted by gcs/experiment/calibrate_paper.py (python -m gcs.experiment.calibrate_paper --fit
# --seeds 2 --jobs 2) so that PID with Table 2's gains gives the paper's PID column (Tables 3-5); the
# values are the fit's, to 3 significant figures. Everything not set here is indoor's. plant_sim/README.md,
# "The paper platform", has what each is fitted to and the residuals.
_PAPER = replace(
    _INDOOR,
    name="paper",
    description="the paper's platform: indoor's physics behind a delayed, scaled, slower semi-autopilot "
    "with a pure yaw-rate loop, a hover wobble and the paper's mocap",
    source=(
        "indoor (RotorPy Hummingbird) physics with a fitted yaw inertia; semi-autopilot, wobble and mocap "
        "attitude noise fitted to the paper's PID column, Tables 3-5 (gcs/experiment/calibrate_paper.py)"
    ),
    # Fitted to the four yaw scenarios: the fan's torque against the pokes' rate kicks (2.2 x indoor's).
    inertia_kgm2=(3.65e-3, 3.68e-3, 0.0154),
    inner_loop=replace(
        _INDOOR.inner_loop,
        # Fitted to the three height scenarios (the pen's kick is given back over ~1/P s); I = P k3 / m.
        vel_z_p=1.17,
        vel_z_i=1.17 * 0.46 / 0.55,
        # The yaw rate loop's I, fitted to the yaw scenarios (with no heading hold it is what turns a
        # pushed vehicle back, over rate_p / rate_i = 6.5 s).
        rate_i=(20.0, 20.0, 4.65),
        # Chosen from a grid (0.03 to 0.15 s): the PID column barely sees it (plant_sim/README.md).
        cmd_delay_s=0.03,
        # Fitted: the circle (read per axis), the three height and the four yaw scenarios.
        cmd_gain_xy=0.835,
        cmd_gain_z=0.469,
        cmd_gain_yaw=0.869,
        # No heading hold: with one, the autopilot turns a pen's yaw poke back before the station sees
        # it (indoor: PID poke-yaw MAE 0.0025 rad against the paper's 0.0291).
        yaw_hold=False,
        # Measured (63 % rise of the gain-scaled step from hover, delay included).
        tau_vel_xy_s=0.29,
        tau_vel_z_s=0.89,
        tau_yaw_rate_s=0.048,
    ),
    # Fitted to the height scenarios (the floor of a hover); correlation time fixed at 2 s.
    wobble=HoverWobble(accel_z_mps2=0.0185, tau_s=2.0),
    # Attitude noise fitted to the yaw scenarios; latency fixed at 10 ms (an 8-camera optical system over a
    # switch); position noise indoor's default 0.3 mm (no PID number resolves it).
    mocap=MocapDefaults(noise_pos_m=0.0003, noise_att_rad=0.0011, latency_s=0.01),
)

# A vehicle gcs tune was not developed on: a third of indoor's mass on 3" props, a slower velocity loop
# behind a long, scaled and shaped command path (a radio link and a companion computer's scheduling).
_MICRO = Airframe(
    name="micro",
    description="0.25 kg micro quadrotor, 0.08 m arm, 3\" props, a slow and delayed command path",
    source=(
        "3-inch micro class: mass, inertia (uniform-plate estimate), c_T and c_M scaled from static-thrust "
        "tables of 1404 motors on 3\" props (0.7 N per motor at 2900 rad/s); semi-autopilot tune and "
        "command path chosen to differ from every other airframe (80 ms delay, 1.15 gain, 0.12 s shaping)"
    ),
    mass_kg=0.25,
    # A 0.16 m-diagonal plate of 0.25 kg with the battery on top: m (a^2 + b^2) / 12 with a = b = 0.12 m.
    inertia_kgm2=(3.0e-4, 3.0e-4, 5.5e-4),
    arm_length_m=0.08,
    # 0.7 N at 2900 rad/s: c_T = 0.7 / 2900^2; c_M / c_T = 0.012 m (3" props are flat and light).
    c_t=8.3e-8,
    c_m=0.012 * 8.3e-8,
    # Small motors on light props: 20 ms including the ESC's filter.
    rotor_tau_s=0.02,
    rotor_idle_radps=400.0,
    # 4200 rad/s (~40000 rpm): max thrust 5.9 N, thrust-to-weight 2.4 (hover at 2720 rad/s).
    rotor_max_radps=4200.0,
    # 3" (0.076 m) 2 g propeller as a rod m L^2 / 12 ~ 1e-6, plus the bell.
    rotor_inertia_kgm2=1.5e-6,
    # Rotor drag scaled from indoor's by sum(omega_hover) and disc area (estimate).
    drag_lin=(0.06, 0.06, 0.12),
    drag_rot=(1.0e-4, 1.0e-4, 1.5e-4),
    inner_loop=replace(
        _INDOOR.inner_loop,
        vel_xy_p=3.0,
        vel_xy_i=1.0,
        vel_z_p=3.5,
        vel_z_i=2.0,
        tilt_max_rad=math.radians(30.0),
        thrust_max_norm=0.95,
        rate_i=(15.0, 15.0, 8.0),
        cmd_delay_s=0.08,
        cmd_gain_xy=1.15,
        cmd_gain_z=0.9,
        cmd_gain_yaw=1.1,
        cmd_tau_xy_s=0.12,
        cmd_tau_z_s=0.05,
        cmd_tau_yaw_s=0.05,
        # Measured (63 % rise of the gain-scaled step from hover, delay included).
        tau_vel_xy_s=0.56,
        tau_vel_z_s=0.417,
        tau_yaw_rate_s=0.226,
    ),
)

_AIRFRAMES: dict[str, Airframe] = {a.name: a for a in (_INDOOR, _HEAVY, _PAPER, _MICRO)}


def get_airframe(name: str = DEFAULT_AIRFRAME) -> Airframe:
    """The airframe called ``name`` (one of :data:`AIRFRAME_NAMES`); anything else is a ``ValueError``."""
    try:
        return _AIRFRAMES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown airframe {name!r}; allowed: {', '.join(AIRFRAME_NAMES)}") from None
