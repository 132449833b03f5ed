"""The 6-DOF rigid-body and rotor model (the paper's eq. 1 and 2), in ENU world / FLU body, integrated by RK4.

Pure numerics on plain Python floats: a fixed 120 Hz I/O step is 8 RK4 substeps, and at that
size float arithmetic is several times faster than numpy's per-call overhead.

State vector (17 floats, :data:`STATE_SIZE`), in this order:

====== =========================================== ==========
index  quantity                                    unit/frame
====== =========================================== ==========
0-2    position                                    m, world ENU
3-5    velocity                                    m/s, world ENU
6-9    attitude quaternion (x, y, z, w)            body FLU -> world ENU
10-12  body rates (p, q, r)                        rad/s, body FLU
13-16  rotor speeds omega_1..omega_4               rad/s (>= 0)
====== =========================================== ==========

Input vector (11 floats): rotor speed commands (4, rad/s), external force (3, N, world ENU),
external torque about world +z (1, N*m), wind velocity (3, m/s, world ENU).

Equations (``m`` mass, ``R`` the attitude matrix, ``e3`` = (0, 0, 1), ``K`` = diag(k1, k2, k3)):

* ``F = c_T * sum(omega_i^2)``, thrust along body +z;
* ``m dv/dt = F R e3 - K (v - v_wind) - m g e3 + F_ext``;
* ``tau = (a (T1 - T2 - T3 + T4), -a (T1 + T2 - T3 - T4), -c_M (w1^2 - w2^2 + w3^2 - w4^2))`` with
  ``T_i = c_T w_i^2`` and ``a = (sqrt(2)/2) l`` — eq. (2) with the pitch and yaw signs of FRD -> FLU;
* ``I dw/dt = tau - diag(k4, k5, k6) w - w x (I w + h) - dh/dt + R^T (0, 0, tau_ext)`` with the rotor
  angular momentum ``h = J_r (w1 - w2 + w3 - w4) e3`` (rotors 1 and 3 spin about body +z);
* ``dq/dt = q (x) (w, 0) / 2``; ``d omega_i/dt = (omega_cmd_i - omega_i) / tau_m``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from plant_sim.airframes import GRAVITY_MPS2, Airframe

STATE_SIZE = 17
INPUT_SIZE = 11
MAX_BODY_RATE_RADPS = 60.0
"""Numerical guard: body rates are clamped to +-60 rad/s (~10 rev/s) after each step.

A quadrotor never gets there under its own control; only an absurd external torque (say
50 N m on a 0.55 kg vehicle) would, and beyond ~2.8 rad per substep RK4 itself goes unstable.
"""

Derivative = Callable[[Sequence[float], Sequence[float]], list[float]]


def make_derivative(af: Airframe) -> Derivative:
    """The right-hand side ``f(state, input) -> d state / dt`` for airframe ``af`` (lists of floats)."""
    inv_m = 1.0 / af.mass_kg
    g = GRAVITY_MPS2
    ix, iy, iz = af.inertia_kgm2
    inv_ix, inv_iy, inv_iz = 1.0 / ix, 1.0 / iy, 1.0 / iz
    c_t = af.c_t
    c_m = af.c_m
    a = math.sqrt(0.5) * af.arm_length_m
    a_ct = a * c_t
    k1, k2, k3 = af.drag_lin
    k4, k5, k6 = af.drag_rot
    jr = af.rotor_inertia_kgm2
    inv_tau = 1.0 / af.rotor_tau_s

    def f(s: Sequence[float], u: Sequence[float]) -> list[float]:
        (_, _, _, vx, vy, vz, qx, qy, qz, qw, p, q, r, w1, w2, w3, w4) = s
        (c1, c2, c3, c4, fx, fy, fz, tz_ext, wx, wy, wz) = u
        s1, s2, s3, s4 = w1 * w1, w2 * w2, w3 * w3, w4 * w4
        thrust = c_t * (s1 + s2 + s3 + s4)
        # Third column of R (body z in world) carries the thrust.
        r13 = 2.0 * (qx * qz + qw * qy)
        r23 = 2.0 * (qy * qz - qw * qx)
        r33 = 1.0 - 2.0 * (qx * qx + qy * qy)
        ax = (thrust * r13 - k1 * (vx - wx) + fx) * inv_m
        ay = (thrust * r23 - k2 * (vy - wy) + fy) * inv_m
        az = (thrust * r33 - k3 * (vz - wz) + fz) * inv_m - g
        # Rotor lag and the rotor angular momentum about body +z.
        d1 = (c1 - w1) * inv_tau
        d2 = (c2 - w2) * inv_tau
        d3 = (c3 - w3) * inv_tau
        d4 = (c4 - w4) * inv_tau
        h = jr * (w1 - w2 + w3 - w4)
        h_dot = jr * (d1 - d2 + d3 - d4)
        tx = a_ct * (s1 - s2 - s3 + s4) - k4 * p
        ty = -a_ct * (s1 + s2 - s3 - s4) - k5 * q
        tz = -c_m * (s1 - s2 + s3 - s4) - k6 * r - h_dot
        if tz_ext != 0.0:
            # World-z torque seen in the body: third row of R.
            tx += tz_ext * 2.0 * (qx * qz - qw * qy)
            ty += tz_ext * 2.0 * (qy * qz + qw * qx)
            tz += tz_ext * r33
        lz = iz * r + h
        p_dot = (tx - (q * lz - r * iy * q)) * inv_ix
        q_dot = (ty - (r * ix * p - p * lz)) * inv_iy
        r_dot = (tz - (iy - ix) * p * q) * inv_iz
        return [
            vx,
            vy,
            vz,
            ax,
            ay,
            az,
            0.5 * (qw * p + qy * r - qz * q),
            0.5 * (qw * q + qz * p - qx * r),
            0.5 * (qw * r + qx * q - qy * p),
            -0.5 * (qx * p + qy * q + qz * r),
            p_dot,
            q_dot,
            r_dot,
            d1,
            d2,
            d3,
            d4,
        ]

    return f


def rk4_step(f: Derivative, s: list[float], u: Sequence[float], h: float) -> list[float]:
    """One classical RK4 step of length ``h`` s with the input held; the quaternion is renormalised."""
    hh = 0.5 * h
    k1 = f(s, u)
    k2 = f([x + hh * d for x, d in zip(s, k1, strict=True)], u)
    k3 = f([x + hh * d for x, d in zip(s, k2, strict=True)], u)
    k4 = f([x + h * d for x, d in zip(s, k3, strict=True)], u)
    h6 = h / 6.0
    out = [x + h6 * (a + 2.0 * (b + c) + d) for x, a, b, c, d in zip(s, k1, k2, k3, k4, strict=True)]
    qx, qy, qz, qw = out[6], out[7], out[8], out[9]
    n = 1.0 / math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    out[6], out[7], out[8], out[9] = qx * n, qy * n, qz * n, qw * n
    return out


Stepper = Callable[[Sequence[float], Sequence[float], float], list[float]]


def make_stepper(af: Airframe) -> Stepper:
    """A fast ``step(state, input, h) -> state`` for airframe ``af``: the production integrator.

    The rotor lag is linear with its command held over the step, so the rotor speeds are
    advanced exactly (``omega(t) = c + (omega_0 - c) exp(-t / tau_m)``) and evaluated at the RK4
    stage times; the 13 rigid-body states (position, velocity, quaternion, rates) are
    integrated by classical RK4 with those rotor speeds. Same equations as
    :func:`make_derivative`; it agrees with :func:`rk4_step` on the full 17-state system to
    integration accuracy, at about half the cost (scalar code, no per-stage lists).
    The quaternion is renormalised and the body rates kept within :data:`MAX_BODY_RATE_RADPS`
    after the step.
    """
    inv_m = 1.0 / af.mass_kg
    g = GRAVITY_MPS2
    ix, iy, iz = af.inertia_kgm2
    inv_ix, inv_iy, inv_iz = 1.0 / ix, 1.0 / iy, 1.0 / iz
    iy_m_ix = iy - ix
    c_t = af.c_t
    c_m = af.c_m
    a_ct = math.sqrt(0.5) * af.arm_length_m * c_t
    k1, k2, k3 = af.drag_lin
    k4, k5, k6 = af.drag_rot
    k1m, k2m, k3m = k1 * inv_m, k2 * inv_m, k3 * inv_m
    jr = af.rotor_inertia_kgm2
    tau = af.rotor_tau_s
    inv_tau = 1.0 / tau
    exp = math.exp
    sqrt = math.sqrt
    w_lim = MAX_BODY_RATE_RADPS
    cache = [-1.0, 0.0]  # last substep length and its exp(-h / (2 tau_m))

    def clamp(w: float) -> float:
        return w_lim if w > w_lim else (-w_lim if w < -w_lim else w)

    def deriv(
        vx: float, vy: float, vz: float, qx: float, qy: float, qz: float, qw: float,
        p: float, q: float, r: float,
        thrust: float, tx: float, ty: float, tz: float, hm: float,
        bx: float, by: float, bz: float, tz_ext: float,
    ) -> tuple[float, float, float, float, float, float, float, float, float, float]:  # fmt: skip
        r33 = 1.0 - 2.0 * (qx * qx + qy * qy)
        tm = thrust * inv_m
        tx -= k4 * p
        ty -= k5 * q
        tz -= k6 * r
        if tz_ext != 0.0:
            tx += tz_ext * 2.0 * (qx * qz - qw * qy)
            ty += tz_ext * 2.0 * (qy * qz + qw * qx)
            tz += tz_ext * r33
        lz = iz * r + hm
        return (
            tm * 2.0 * (qx * qz + qw * qy) - k1m * vx + bx,
            tm * 2.0 * (qy * qz - qw * qx) - k2m * vy + by,
            tm * r33 - k3m * vz + bz,
            0.5 * (qw * p + qy * r - qz * q),
            0.5 * (qw * q + qz * p - qx * r),
            0.5 * (qw * r + qx * q - qy * p),
            -0.5 * (qx * p + qy * q + qz * r),
            (tx - (q * lz - r * iy * q)) * inv_ix,
            (ty - (r * ix * p - p * lz)) * inv_iy,
            (tz - iy_m_ix * p * q) * inv_iz,
        )

    def step(s: Sequence[float], u: Sequence[float], h: float) -> list[float]:
        (px, py, pz, vx, vy, vz, qx, qy, qz, qw, p, q, r, o1, o2, o3, o4) = s
        (c1, c2, c3, c4, fx, fy, fz, tz_ext, wx, wy, wz) = u
        # Everything in the acceleration that does not depend on the state: force, wind drag, gravity.
        bx = (fx + k1 * wx) * inv_m
        by = (fy + k2 * wy) * inv_m
        bz = (fz + k3 * wz) * inv_m - g
        if h != cache[0]:
            cache[0], cache[1] = h, exp(-0.5 * h * inv_tau)
        e_half = cache[1]
        e_full = e_half * e_half
        # Rotor speeds at the stage times t, t + h/2, t + h (exact solution of the lag), and
        # from them thrust, body torques and rotor momentum (eq. 2 in FLU).
        m1, m2, m3, m4 = (
            c1 + (o1 - c1) * e_half, c2 + (o2 - c2) * e_half, c3 + (o3 - c3) * e_half, c4 + (o4 - c4) * e_half,
        )  # fmt: skip
        n1, n2, n3, n4 = (
            c1 + (o1 - c1) * e_full, c2 + (o2 - c2) * e_full, c3 + (o3 - c3) * e_full, c4 + (o4 - c4) * e_full,
        )  # fmt: skip
        # The rotor angular acceleration (c - o) / tau_m decays like (c - o) itself.
        hd = jr * inv_tau * ((c1 - o1) - (c2 - o2) + (c3 - o3) - (c4 - o4))
        s1, s2, s3, s4 = o1 * o1, o2 * o2, o3 * o3, o4 * o4
        t0, x0, y0 = c_t * (s1 + s2 + s3 + s4), a_ct * (s1 - s2 - s3 + s4), -a_ct * (s1 + s2 - s3 - s4)
        z0, h0 = -c_m * (s1 - s2 + s3 - s4) - hd, jr * (o1 - o2 + o3 - o4)
        s1, s2, s3, s4 = m1 * m1, m2 * m2, m3 * m3, m4 * m4
        tm_, xm, ym = c_t * (s1 + s2 + s3 + s4), a_ct * (s1 - s2 - s3 + s4), -a_ct * (s1 + s2 - s3 - s4)
        zm, hm_ = -c_m * (s1 - s2 + s3 - s4) - hd * e_half, jr * (m1 - m2 + m3 - m4)
        s1, s2, s3, s4 = n1 * n1, n2 * n2, n3 * n3, n4 * n4
        t1, x1, y1 = c_t * (s1 + s2 + s3 + s4), a_ct * (s1 - s2 - s3 + s4), -a_ct * (s1 + s2 - s3 - s4)
        z1, h1 = -c_m * (s1 - s2 + s3 - s4) - hd * e_full, jr * (n1 - n2 + n3 - n4)
        hh = 0.5 * h
        ax1, ay1, az1, dx1, dy1, dz1, dw1, dp1, dq1, dr1 = deriv(
            vx, vy, vz, qx, qy, qz, qw, p, q, r, t0, x0, y0, z0, h0, bx, by, bz, tz_ext
        )
        v2x, v2y, v2z = vx + hh * ax1, vy + hh * ay1, vz + hh * az1
        ax2, ay2, az2, dx2, dy2, dz2, dw2, dp2, dq2, dr2 = deriv(
            v2x, v2y, v2z, qx + hh * dx1, qy + hh * dy1, qz + hh * dz1, qw + hh * dw1,
            p + hh * dp1, q + hh * dq1, r + hh * dr1, tm_, xm, ym, zm, hm_, bx, by, bz, tz_ext,
        )  # fmt: skip
        v3x, v3y, v3z = vx + hh * ax2, vy + hh * ay2, vz + hh * az2
        ax3, ay3, az3, dx3, dy3, dz3, dw3, dp3, dq3, dr3 = deriv(
            v3x, v3y, v3z, qx + hh * dx2, qy + hh * dy2, qz + hh * dz2, qw + hh * dw2,
            p + hh * dp2, q + hh * dq2, r + hh * dr2, tm_, xm, ym, zm, hm_, bx, by, bz, tz_ext,
        )  # fmt: skip
        v4x, v4y, v4z = vx + h * ax3, vy + h * ay3, vz + h * az3
        ax4, ay4, az4, dx4, dy4, dz4, dw4, dp4, dq4, dr4 = deriv(
            v4x, v4y, v4z, qx + h * dx3, qy + h * dy3, qz + h * dz3, qw + h * dw3,
            p + h * dp3, q + h * dq3, r + h * dr3, t1, x1, y1, z1, h1, bx, by, bz, tz_ext,
        )  # fmt: skip
        h6 = h / 6.0
        nqx = qx + h6 * (dx1 + 2.0 * (dx2 + dx3) + dx4)
        nqy = qy + h6 * (dy1 + 2.0 * (dy2 + dy3) + dy4)
        nqz = qz + h6 * (dz1 + 2.0 * (dz2 + dz3) + dz4)
        nqw = qw + h6 * (dw1 + 2.0 * (dw2 + dw3) + dw4)
        nrm = 1.0 / sqrt(nqx * nqx + nqy * nqy + nqz * nqz + nqw * nqw)
        return [
            px + h6 * (vx + 2.0 * (v2x + v3x) + v4x),
            py + h6 * (vy + 2.0 * (v2y + v3y) + v4y),
            pz + h6 * (vz + 2.0 * (v2z + v3z) + v4z),
            vx + h6 * (ax1 + 2.0 * (ax2 + ax3) + ax4),
            vy + h6 * (ay1 + 2.0 * (ay2 + ay3) + ay4),
            vz + h6 * (az1 + 2.0 * (az2 + az3) + az4),
            nqx * nrm,
            nqy * nrm,
            nqz * nrm,
            nqw * nrm,
            clamp(p + h6 * (dp1 + 2.0 * (dp2 + dp3) + dp4)),
            clamp(q + h6 * (dq1 + 2.0 * (dq2 + dq3) + dq4)),
            clamp(r + h6 * (dr1 + 2.0 * (dr2 + dr3) + dr4)),
            n1,
            n2,
            n3,
            n4,
        ]

    return step


def ground_contact(af: Airframe, s: list[float], u: Sequence[float]) -> bool:
    """Apply the floor at z = 0 to state ``s`` in place; True when the vehicle rests on it.

    Below or at the floor the height is clamped to 0 and downward velocity removed. If the
    net vertical force (thrust, drag, external force, weight) does not lift the vehicle, it
    rests: friction removes horizontal velocity, the body is set level (keeping its yaw) and
    all body rates stop. Otherwise (a lift-off) only the clamp applies.
    """
    if s[2] > 0.0:
        return False
    s[2] = 0.0
    if s[5] < 0.0:
        s[5] = 0.0
    qx, qy, qz, qw = s[6], s[7], s[8], s[9]
    w1, w2, w3, w4 = s[13], s[14], s[15], s[16]
    thrust = af.c_t * (w1 * w1 + w2 * w2 + w3 * w3 + w4 * w4)
    r33 = 1.0 - 2.0 * (qx * qx + qy * qy)
    fz_net = thrust * r33 - af.drag_lin[2] * (s[5] - u[10]) + u[6] - af.mass_kg * GRAVITY_MPS2
    if fz_net > 0.0:
        return False
    s[3] = 0.0
    s[4] = 0.0
    s[5] = 0.0
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    s[6] = 0.0
    s[7] = 0.0
    s[8] = math.sin(0.5 * yaw)
    s[9] = math.cos(0.5 * yaw)
    s[10] = 0.0
    s[11] = 0.0
    s[12] = 0.0
    return True
