"""The semi-autopilot (the paper's Fig. 2 inner loops), after PX4's multicopter position/attitude/rate controllers.

Input: a velocity setpoint (world ENU, m/s) and a yaw-rate setpoint (rad/s about world +z).
Output: four rotor speed commands (rad/s) in the paper's eq. (2) rotor order. Pure: time is
passed in, the state comes in as the 17-float vector of :mod:`plant_sim.dynamics`, and the
controller reads the true state (the plant has a perfect estimator).

Cascade, outer loops at ``outer_rate_hz`` (240 Hz by default), the rate loop at every call:

0. the command path (``InnerLoopParams.cmd_*``; the defaults are the ideal path and skip it): the
   setpoint is delayed by ``cmd_delay_s`` (a delay line on the sum of the steps, exact to one physics
   step; zero until the first setpoint is due), scaled per channel by ``cmd_gain_*`` and passed through
   a first-order lag ``cmd_tau_*_s`` at the outer-loop rate. The land detector sees the delayed,
   unscaled setpoint: the climb commanded;
1. velocity PID in the world frame: ``a_sp = Kp e_v + int(Ki e_v) - Kd dv/dt`` (PX4
   ``PositionControl::_velocityControl``), integrator clamped and frozen while its output
   saturates in the same direction (anti-windup);
2. acceleration -> thrust vector (PX4 ``_accelerationControl``): body z along ``(a_x, a_y, g)``,
   tilt limited to ``tilt_max_rad``, collective ``(g + a_z) / cos(tilt)`` scaled by the hover
   thrust (the hover-thrust feed-forward, MPC_THR_HOVER) and clamped to [thrust_min, thrust_max];
3. attitude setpoint from the thrust vector and the yaw setpoint, which integrates the
   yaw-rate setpoint and never leads the yaw by more than ``yaw_err_max_rad``;
4. attitude P control on the quaternion error with PX4's reduced-attitude split (tilt first,
   yaw weighted by ``K_yaw / K_roll``), rate setpoints clamped to ``rate_max_radps``. There is
   no yaw-rate feed-forward: the yaw rate then follows its setpoint like a first-order lag of
   time constant about ``1 / K_yaw``, which is what the ground station's yaw channel expects.
   Without ``yaw_hold`` the yaw setpoint is the current yaw (the attitude loop corrects only the
   tilt) and the commanded yaw rate, about world z, is added to the rate setpoint: a pure rate
   loop, which nothing but its integrator turns back after a push;
5. rate PID on body rates (FLU), D on the measured rate, integrator frozen on an axis the
   mixer had to scale; torque = inertia x angular acceleration;
6. mixer: the inverse of eq. (2) in thrust per rotor, with PX4-style desaturation — roll and
   pitch shift the collective (and are scaled only when they alone exceed the range), yaw gets
   what headroom is left;
7. rotor speed ``omega_i = sqrt(T_i / c_T)`` within [omega_idle, omega_max].

Landing is latched as PX4's land detector and takeoff logic do: when the plant reports a
resting ground contact and no climb setpoint above ``takeoff_vz_mps`` is given, the mode
becomes ``idle`` — rotors at idle speed, every integrator held at zero, the yaw setpoint
following the yaw — and stays so (a bump does not lift it off) until a climb setpoint above
``takeoff_vz_mps`` arrives. Disarmed, the commands are zero.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

from controllers.angles import wrap_pi
from plant_sim.airframes import GRAVITY_MPS2, Airframe


def _qmul(
    ax: float, ay: float, az: float, aw: float, bx: float, by: float, bz: float, bw: float
) -> tuple[float, float, float, float]:
    """Hamilton product a (x) b of quaternions in (x, y, z, w) order."""
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def _matrix_to_quat(
    m00: float, m01: float, m02: float, m10: float, m11: float, m12: float, m20: float, m21: float, m22: float
) -> tuple[float, float, float, float]:
    """Rotation matrix -> unit quaternion (x, y, z, w) (Shepperd), plain floats for speed."""
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q = ((m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s)
    elif m00 > m11 and m00 > m22:
        s = math.sqrt(1.0 + m00 - m11 - m22) * 2.0
        q = (0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s)
    elif m11 > m22:
        s = math.sqrt(1.0 + m11 - m00 - m22) * 2.0
        q = ((m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s)
    else:
        s = math.sqrt(1.0 + m22 - m00 - m11) * 2.0
        q = ((m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s)
    n = 1.0 / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] * n, q[1] * n, q[2] * n, q[3] * n)


class InnerLoop:
    """The semi-autopilot of one airframe. Call :meth:`update` once per physics step.

    Introspection (read-only by convention): ``params`` (the airframe's
    :class:`~plant_sim.airframes.InnerLoopParams`, with the documented time constants
    ``tau_vel_xy_s``, ``tau_vel_z_s``, ``tau_yaw_rate_s``), ``yaw_sp_rad``, ``thrust_sp_n``,
    ``body_z_sp`` (unit thrust direction, ENU), ``q_sp_xyzw``, ``rate_sp_radps`` (body FLU),
    ``vel_int_mps2`` (ENU), ``mode`` (``"disarmed"``, ``"idle"`` or ``"flight"``).
    """

    def __init__(self, airframe: Airframe) -> None:
        self.airframe = airframe
        self.params = airframe.inner_loop
        p = self.params
        af = airframe
        self._g = GRAVITY_MPS2
        self._t_max_n = af.max_thrust_n
        self._hover = af.hover_thrust_norm
        self._rotor_t_min = af.c_t * af.rotor_idle_radps**2
        self._rotor_t_max = af.c_t * af.rotor_max_radps**2
        self._inv_ct = 1.0 / af.c_t
        self._w_lo, self._w_hi = af.rotor_idle_radps, af.rotor_max_radps
        self._inv_4a = 1.0 / (4.0 * math.sqrt(0.5) * af.arm_length_m)
        self._inv_4k = af.c_t / (4.0 * af.c_m)
        self._tan_tilt = math.tan(p.tilt_max_rad)
        self._outer_period_s = 1.0 / p.outer_rate_hz
        kr, kp_, ky = p.att_p
        self._yaw_w = min(1.0, ky / kr)
        self._att_gain = (kr, kp_, ky / self._yaw_w)
        self._rate_gains = (p.rate_p[0], p.rate_p[1], p.rate_p[2], p.rate_d[0], p.rate_d[1])
        self._rate_i = p.rate_i
        self._rate_int_lim = p.rate_int_max_radps2
        self._inertia = af.inertia_kgm2
        # The command path (delay, gain, lag, yaw hold); skipped entirely when it is the ideal one.
        self._delay_s = p.cmd_delay_s
        self._gains = (p.cmd_gain_xy, p.cmd_gain_xy, p.cmd_gain_z, p.cmd_gain_yaw)
        self._taus_s = (p.cmd_tau_xy_s, p.cmd_tau_xy_s, p.cmd_tau_z_s, p.cmd_tau_yaw_s)
        self._shaped = self._gains != (1.0, 1.0, 1.0, 1.0) or self._taus_s != (0.0, 0.0, 0.0, 0.0)
        self._yaw_hold = p.yaw_hold
        self.reset(0.0)

    @property
    def tau_vel_xy_s(self) -> float:
        """Documented closed-loop time constant of the horizontal velocity channel (63 % rise time), s."""
        return self.params.tau_vel_xy_s

    @property
    def tau_vel_z_s(self) -> float:
        """Documented closed-loop time constant of the vertical velocity channel (63 % rise time), s."""
        return self.params.tau_vel_z_s

    @property
    def tau_yaw_rate_s(self) -> float:
        """Documented closed-loop time constant of the yaw rate channel (63 % rise time), s."""
        return self.params.tau_yaw_rate_s

    def reset(self, yaw_rad: float) -> None:
        """Forget every integrator and filter; the yaw setpoint starts at ``yaw_rad``."""
        self.mode = "disarmed"
        self.yaw_sp_rad = float(yaw_rad)
        self.thrust_sp_n = 0.0
        self.body_z_sp: tuple[float, float, float] = (0.0, 0.0, 1.0)
        self.q_sp_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
        self.rate_sp_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)
        # Delay line: (time received, (vx, vy, vz, yaw rate)); before anything is due the vehicle holds zero.
        self._clock_s = 0.0
        self._received: deque[tuple[float, tuple[float, float, float, float]]] = deque(
            [(-math.inf, (0.0, 0.0, 0.0, 0.0))]
        )
        self._reset_integrators()

    def _reset_integrators(self) -> None:
        self.vel_int_mps2 = [0.0, 0.0, 0.0]
        self._rate_int = [0.0, 0.0, 0.0]
        self._prev_vel: tuple[float, float, float] | None = None
        self._have_prev_rate = False
        self._prev_p = self._prev_q = 0.0
        self._outer_elapsed_s = math.inf  # run the outer loops on the next flight call
        self.saturated_rp = False
        self.saturated_yaw = False
        #: The setpoint the velocity and yaw loops follow after the command path (ENU m/s, rad/s).
        self.shaped_sp = [0.0, 0.0, 0.0, 0.0]

    def update(
        self,
        s: Sequence[float],
        vel_sp_enu_mps: Sequence[float],
        yaw_rate_sp_radps: float,
        armed: bool,
        on_ground: bool,
        dt_s: float,
    ) -> tuple[float, float, float, float]:
        """One controller step of ``dt_s`` s: state ``s`` (17 floats) -> rotor speed commands, rad/s.

        ``vel_sp_enu_mps`` and ``yaw_rate_sp_radps`` are the setpoint as sent; with a command delay
        the loops act on the one received ``cmd_delay_s`` earlier.
        """
        if self._delay_s > 0.0:
            vel_sp_enu_mps, yaw_rate_sp_radps = self._delayed(vel_sp_enu_mps, yaw_rate_sp_radps, dt_s)
        if not armed:
            if self.mode != "disarmed":
                self.reset(self._yaw(s))
            return (0.0, 0.0, 0.0, 0.0)
        # Land detector, latched like PX4's: once down, the vehicle idles until asked to climb,
        # so a bump on the ground does not turn into a hover a few centimetres up.
        climb = vel_sp_enu_mps[2] > self.params.takeoff_vz_mps
        if self.mode == "disarmed":
            self.mode = "idle" if on_ground else "flight"
        if self.mode == "flight" and on_ground and not climb:
            self.mode = "idle"
        elif self.mode == "idle" and climb:
            self.mode = "flight"
            self._reset_integrators()
        if self.mode == "idle":
            self._reset_integrators()
            self.yaw_sp_rad = self._yaw(s)
            self.thrust_sp_n = 0.0
            self.rate_sp_radps = (0.0, 0.0, 0.0)
            w = self.airframe.rotor_idle_radps
            return (w, w, w, w)
        self._outer_elapsed_s += dt_s
        if self._outer_elapsed_s >= self._outer_period_s - 1e-9:
            dt_outer = self._outer_elapsed_s if math.isfinite(self._outer_elapsed_s) else self._outer_period_s
            self._outer_elapsed_s = 0.0
            self._velocity_and_attitude(s, vel_sp_enu_mps, yaw_rate_sp_radps, dt_outer)
        return self._rates_and_mixer(s, dt_s)

    def _delayed(
        self, v: Sequence[float], r: float, dt: float
    ) -> tuple[tuple[float, float, float], float]:
        """The setpoint received ``cmd_delay_s`` ago (zero before the first one is due).

        The clock is the sum of the steps, so a setpoint held from time ``t`` drives the loops from
        the first step at or after ``t + cmd_delay_s``: the delay is exact to one physics step.
        """
        now = self._clock_s
        self._clock_s = now + dt
        q = self._received
        sp = (float(v[0]), float(v[1]), float(v[2]), float(r))
        if q[-1][1] != sp:
            q.append((now, sp))
        due = now - self._delay_s + 1e-9
        while len(q) > 1 and q[1][0] <= due:
            q.popleft()
        vx, vy, vz, rr = q[0][1]
        return (vx, vy, vz), rr

    def _shape(self, v: Sequence[float], r: float, dt: float) -> tuple[tuple[float, float, float], float]:
        """Gain then first-order lag per channel, exact for a setpoint held over ``dt`` (zero-order hold)."""
        f = self.shaped_sp
        target = (v[0], v[1], v[2], r)
        for i in range(4):
            goal = self._gains[i] * target[i]
            tau = self._taus_s[i]
            f[i] = goal if tau == 0.0 else f[i] - math.expm1(-dt / tau) * (goal - f[i])
        return (f[0], f[1], f[2]), f[3]

    @staticmethod
    def _yaw(s: Sequence[float]) -> float:
        qx, qy, qz, qw = s[6], s[7], s[8], s[9]
        return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))

    # --- outer loops: velocity -> thrust vector -> attitude -> rate setpoint ---------------

    def _velocity_and_attitude(
        self, s: Sequence[float], v_sp: Sequence[float], yaw_rate_sp: float, dt: float
    ) -> None:
        p = self.params
        g = self._g
        if self._shaped:
            v_sp, yaw_rate_sp = self._shape(v_sp, yaw_rate_sp, dt)
        vx, vy, vz = s[3], s[4], s[5]
        ex, ey, ez = v_sp[0] - vx, v_sp[1] - vy, v_sp[2] - vz
        if self._prev_vel is None or p.vel_xy_d == 0.0:
            dvx = dvy = 0.0
        else:
            dvx = (vx - self._prev_vel[0]) / dt
            dvy = (vy - self._prev_vel[1]) / dt
        self._prev_vel = (vx, vy, vz)
        vi = self.vel_int_mps2
        ax = p.vel_xy_p * ex + vi[0] - p.vel_xy_d * dvx
        ay = p.vel_xy_p * ey + vi[1] - p.vel_xy_d * dvy
        az = p.vel_z_p * ez + vi[2]

        # Thrust direction from the horizontal demand against gravity, tilt-limited.
        bx, by, bz = ax, ay, g
        horiz = math.sqrt(bx * bx + by * by)
        max_h = bz * self._tan_tilt
        tilt_limited = horiz > max_h
        if tilt_limited:
            k = max_h / horiz
            bx *= k
            by *= k
        n = 1.0 / math.sqrt(bx * bx + by * by + bz * bz)
        bx, by, bz = bx * n, by * n, bz * n
        u = (g + az) / bz * (self._hover / g)
        sat_hi = u >= p.thrust_max_norm
        sat_lo = u <= p.thrust_min_norm
        u = min(max(u, p.thrust_min_norm), p.thrust_max_norm)
        self.thrust_sp_n = u * self._t_max_n
        self.body_z_sp = (bx, by, bz)

        # Anti-windup: integrate only while the output is free to move the way the error asks.
        if not ((sat_hi and ez > 0.0) or (sat_lo and ez < 0.0)):
            lim = p.vel_int_z_max_mps2
            vi[2] = min(max(vi[2] + p.vel_z_i * ez * dt, -lim), lim)
        if not (tilt_limited and ex * ax + ey * ay > 0.0):
            ix = vi[0] + p.vel_xy_i * ex * dt
            iy = vi[1] + p.vel_xy_i * ey * dt
            mag = math.sqrt(ix * ix + iy * iy)
            lim = p.vel_int_xy_max_mps2
            if mag > lim:
                ix *= lim / mag
                iy *= lim / mag
            vi[0], vi[1] = ix, iy

        # Yaw setpoint integrates the yaw-rate setpoint and stays near the actual yaw; without yaw hold
        # it is the actual yaw (the attitude loop then corrects only the tilt).
        qx, qy, qz, qw = s[6], s[7], s[8], s[9]
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        if self._yaw_hold:
            err = wrap_pi(self.yaw_sp_rad + yaw_rate_sp * dt - yaw)
            err = min(max(err, -p.yaw_err_max_rad), p.yaw_err_max_rad)
            yaw_sp = wrap_pi(yaw + err)
        else:
            yaw_sp = yaw
        self.yaw_sp_rad = yaw_sp

        # Desired attitude: body z = thrust direction, body x in the heading's vertical plane (PX4 bodyzToAttitude).
        ycx, ycy = -math.sin(yaw_sp), math.cos(yaw_sp)
        xx, xy, xz = ycy * bz, -ycx * bz, ycx * by - ycy * bx
        n = 1.0 / math.sqrt(xx * xx + xy * xy + xz * xz)
        xx, xy, xz = xx * n, xy * n, xz * n
        yx, yy, yz = by * xz - bz * xy, bz * xx - bx * xz, bx * xy - by * xx
        dx, dy, dz, dw = _matrix_to_quat(xx, yx, bx, xy, yy, by, xz, yz, bz)
        self.q_sp_xyzw = (dx, dy, dz, dw)

        # PX4 AttitudeControl::update: reduced attitude (tilt) first, yaw weighted.
        ezx = 2.0 * (qx * qz + qw * qy)
        ezy = 2.0 * (qy * qz - qw * qx)
        ezz = 1.0 - 2.0 * (qx * qx + qy * qy)
        cx, cy, cz = ezy * bz - ezz * by, ezz * bx - ezx * bz, ezx * by - ezy * bx
        dot = ezx * bx + ezy * by + ezz * bz
        if dot > -0.999999:
            rx, ry, rz, rw = cx, cy, cz, 1.0 + dot
        else:
            # Opposite vectors: any axis perpendicular to e_z does; take one in the body's x-y plane.
            rx, ry, rz, rw = (
                1.0 - 2.0 * (qy * qy + qz * qz),
                2.0 * (qx * qy + qw * qz),
                2.0 * (qx * qz - qw * qy),
                0.0,
            )
        n = 1.0 / math.sqrt(rx * rx + ry * ry + rz * rz + rw * rw)
        rx, ry, rz, rw = _qmul(rx * n, ry * n, rz * n, rw * n, qx, qy, qz, qw)
        mx, my, mz, mw = _qmul(-rx, -ry, -rz, rw, dx, dy, dz, dw)
        if mw < 0.0:
            mx, my, mz, mw = -mx, -my, -mz, -mw
        mw = min(max(mw, -1.0), 1.0)
        mz = min(max(mz, -1.0), 1.0)
        yw = self._yaw_w
        dx, dy, dz, dw = _qmul(
            rx, ry, rz, rw, 0.0, 0.0, math.sin(yw * math.asin(mz)), math.cos(yw * math.acos(mw))
        )
        ex_, ey_, ez_, ew_ = _qmul(-qx, -qy, -qz, qw, dx, dy, dz, dw)
        if ew_ < 0.0:
            ex_, ey_, ez_ = -ex_, -ey_, -ez_
        kr, kp_, ky = self._att_gain
        mr, mp, my_ = p.rate_max_radps
        r0, r1, r2 = 2.0 * kr * ex_, 2.0 * kp_ * ey_, 2.0 * ky * ez_
        if not self._yaw_hold:
            # The commanded yaw rate is a rate about world +z: world z seen in the body (R's third row).
            r0 += yaw_rate_sp * 2.0 * (qx * qz - qw * qy)
            r1 += yaw_rate_sp * 2.0 * (qy * qz + qw * qx)
            r2 += yaw_rate_sp * (1.0 - 2.0 * (qx * qx + qy * qy))
        self.rate_sp_radps = (
            min(max(r0, -mr), mr),
            min(max(r1, -mp), mp),
            min(max(r2, -my_), my_),
        )

    # --- inner loop: rates -> torque -> mixer -> rotor speeds -------------------------------

    def _rates_and_mixer(self, s: Sequence[float], dt: float) -> tuple[float, float, float, float]:
        wp, wq, wr = s[10], s[11], s[12]
        spp, spq, spr = self.rate_sp_radps
        e0, e1, e2 = spp - wp, spq - wq, spr - wr
        if self._have_prev_rate:
            d0 = (wp - self._prev_p) / dt
            d1 = (wq - self._prev_q) / dt
        else:
            d0 = d1 = 0.0
            self._have_prev_rate = True
        self._prev_p, self._prev_q = wp, wq
        ri = self._rate_int
        kp0, kp1, kp2, kd0, kd1 = self._rate_gains
        a0 = kp0 * e0 + ri[0] - kd0 * d0
        a1 = kp1 * e1 + ri[1] - kd1 * d1
        a2 = kp2 * e2 + ri[2]
        lim = self._rate_int_lim
        ki0, ki1, ki2 = self._rate_i
        if not self.saturated_rp:
            x = ri[0] + ki0 * e0 * dt
            ri[0] = lim if x > lim else (-lim if x < -lim else x)
            x = ri[1] + ki1 * e1 * dt
            ri[1] = lim if x > lim else (-lim if x < -lim else x)
        if not self.saturated_yaw:
            x = ri[2] + ki2 * e2 * dt
            ri[2] = lim if x > lim else (-lim if x < -lim else x)
        ix, iy, iz = self._inertia
        return self.mix(self.thrust_sp_n, ix * a0, iy * a1, iz * a2)

    def mix(self, thrust_n: float, tx: float, ty: float, tz: float) -> tuple[float, float, float, float]:
        """Collective thrust (N) and body torques (N*m, FLU) -> rotor speed commands (rad/s), eq. (2) order.

        Per-rotor thrusts are ``T/4 + (rx - ry, -rx - ry, -rx + ry, rx + ry) + (-y, y, -y, y)``
        with ``rx = tau_x / 4a``, ``ry = tau_y / 4a``, ``y = tau_z c_T / (4 c_M)`` (eq. 2 inverted).
        Priorities as PX4's mixer: roll and pitch are kept by shifting the collective, scaled only
        when they alone exceed the rotor range; yaw is scaled into what is left. Rotor speeds are
        clamped to [omega_idle, omega_max]. Sets ``saturated_rp`` / ``saturated_yaw``.
        """
        t_min, t_max = self._rotor_t_min, self._rotor_t_max
        rx = tx * self._inv_4a
        ry = ty * self._inv_4a
        rz = tz * self._inv_4k
        # Roll/pitch spread: the largest rotor offset is |rx| + |ry| either way.
        half = (rx if rx >= 0.0 else -rx) + (ry if ry >= 0.0 else -ry)
        full = t_max - t_min
        self.saturated_rp = 2.0 * half > full
        if self.saturated_rp:
            k = full / (2.0 * half)
            rx *= k
            ry *= k
            half = 0.5 * full
        # Shift the collective as little as needed to fit roll and pitch (attitude before thrust).
        base = 0.25 * thrust_n
        if base < t_min + half:
            base = t_min + half
        elif base > t_max - half:
            base = t_max - half
        t1, t2, t3, t4 = base + rx - ry, base - rx - ry, base - rx + ry, base + rx + ry
        # Yaw last, scaled into the headroom that roll, pitch and thrust left: rotors 2 and 4 move by +y.
        if rz > 0.0:
            room = min(t_max - (t2 if t2 > t4 else t4), (t1 if t1 < t3 else t3) - t_min)
            self.saturated_yaw = room < rz
            y = rz if room >= rz else (room if room > 0.0 else 0.0)
        elif rz < 0.0:
            room = min((t2 if t2 < t4 else t4) - t_min, t_max - (t1 if t1 > t3 else t3))
            self.saturated_yaw = room < -rz
            y = rz if room >= -rz else (-room if room > 0.0 else 0.0)
        else:
            self.saturated_yaw = False
            y = 0.0
        inv_ct = self._inv_ct
        w_lo, w_hi = self._w_lo, self._w_hi
        out = []
        for t in (t1 - y, t2 + y, t3 - y, t4 + y):
            w = math.sqrt(t * inv_ct) if t > 0.0 else 0.0
            out.append(w_lo if w < w_lo else (w_hi if w > w_hi else w))
        return (out[0], out[1], out[2], out[3])
