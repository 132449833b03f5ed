"""Every frame and quaternion-order conversion of the project, in one place.

Conventions (INTERFACES.md):

* World frame of mocap and trajectories: ENU (x east, y north, z up, REP-103),
  body frame FLU (x forward, y left, z up). Yaw is about +z from +x, rad.
* MAVLink local frame: NED, body frame FRD.
  ``(n, e, d) = (y_enu, x_enu, -z_enu)``, ``yaw_ned = pi/2 - yaw_enu``,
  ``yaw_rate_ned = -yaw_rate_enu``.
* Mocap source frames: ``enu``; ``ned`` (NED world, FRD body); ``yup``
  (OptiTrack Motive's default: ``x_enu = x, y_enu = -z, z_enu = y``, with the
  rigid body defined aligned with the Y-up world, so its body axes map the same
  way and an identity pose stays an identity pose).
* Quaternions are stored as ROS orders them: ``(x, y, z, w)``, unit norm,
  active rotation from body to world.

All functions are pure and accept/return numpy arrays of float64.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers.angles import wrap_pi as wrap_pi  # an angle wrapped to (-pi, pi], rad; re-exported

Vec = NDArray[np.float64]
SourceFrame = Literal["enu", "ned", "yup"]
SOURCE_FRAMES: tuple[str, ...] = ("enu", "ned", "yup")

# Axis permutations into ENU. NED -> ENU is a reflection (det -1) and so is
# FRD -> FLU; applied on both sides of an attitude they give a proper rotation.
# Y-up -> ENU is a proper rotation, used for the world and the body alike.
_R_ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_R_ENU_FROM_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
_R_FLU_FROM_FRD = np.diag([1.0, -1.0, -1.0])


# --- positions, velocities, yaw: ENU <-> NED ---------------------------------

def enu_to_ned(vec_enu: ArrayLike) -> Vec:
    """Position or velocity ENU -> NED: (n, e, d) = (y, x, -z)."""
    v = np.asarray(vec_enu, dtype=np.float64)
    return np.array([v[1], v[0], -v[2]])


def ned_to_enu(vec_ned: ArrayLike) -> Vec:
    """Position or velocity NED -> ENU: (x, y, z) = (e, n, -d)."""
    v = np.asarray(vec_ned, dtype=np.float64)
    return np.array([v[1], v[0], -v[2]])


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Heading ENU (from east, counter-clockwise) -> NED (from north, clockwise), wrapped."""
    return wrap_pi(math.pi / 2.0 - yaw_enu_rad)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """Heading NED -> ENU, wrapped. The map is its own inverse."""
    return wrap_pi(math.pi / 2.0 - yaw_ned_rad)


def yaw_rate_enu_to_ned(yaw_rate_enu_radps: float) -> float:
    return -yaw_rate_enu_radps


def yaw_rate_ned_to_enu(yaw_rate_ned_radps: float) -> float:
    return -yaw_rate_ned_radps


# --- quaternions (x, y, z, w) and rotation matrices --------------------------

def _quat4(q_xyzw: ArrayLike) -> tuple[float, float, float, float]:
    """(x, y, z, w) as Python floats (a ValueError unless exactly four numbers)."""
    x, y, z, w = np.asarray(q_xyzw, dtype=np.float64).tolist()
    return x, y, z, w


def _rot(x: float, y: float, z: float, w: float) -> tuple[float, float, float, float, float, float, float, float, float]:
    """The rotation matrix of a unit quaternion, row by row, in plain floats (numpy's per-call cost
    dominates at this size)."""
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


def quat_to_matrix(q_xyzw: ArrayLike) -> Vec:
    """Unit quaternion (x, y, z, w) -> 3x3 rotation matrix (body -> world)."""
    m = _rot(*_quat4(q_xyzw))
    return np.array([m[0:3], m[3:6], m[6:9]])


def _shepperd(m00: float, m01: float, m02: float, m10: float, m11: float, m12: float, m20: float, m21: float,
              m22: float) -> tuple[float, float, float, float]:
    """Rotation matrix entries -> unit quaternion (x, y, z, w) with w >= 0 (Shepperd's method), floats."""
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        w = 0.25 * s
        x = (m21 - m12) / s
        y = (m02 - m20) / s
        z = (m10 - m01) / s
    elif m00 > m11 and m00 > m22:
        s = math.sqrt(1.0 + m00 - m11 - m22) * 2.0
        w = (m21 - m12) / s
        x = 0.25 * s
        y = (m01 + m10) / s
        z = (m02 + m20) / s
    elif m11 > m22:
        s = math.sqrt(1.0 + m11 - m00 - m22) * 2.0
        w = (m02 - m20) / s
        x = (m01 + m10) / s
        y = 0.25 * s
        z = (m12 + m21) / s
    else:
        s = math.sqrt(1.0 + m22 - m00 - m11) * 2.0
        w = (m10 - m01) / s
        x = (m02 + m20) / s
        y = (m12 + m21) / s
        z = 0.25 * s
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return (-x, -y, -z, -w) if w < 0.0 else (x, y, z, w)


def matrix_to_quat(r: ArrayLike) -> Vec:
    """3x3 rotation matrix -> unit quaternion (x, y, z, w) with w >= 0 (Shepperd's method)."""
    m = np.asarray(r, dtype=np.float64)
    if m.shape != (3, 3):
        raise ValueError(f"matrix_to_quat needs a 3x3 matrix, got shape {m.shape}")
    (a, b, c), (d, e, f), (g, h, i) = m.tolist()
    return np.array(_shepperd(a, b, c, d, e, f, g, h, i))


def euler_to_quat(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Vec:
    """Intrinsic Z-Y-X (yaw, pitch, roll) Euler angles -> quaternion (x, y, z, w)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return np.array(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ]
    )


def quat_to_euler(q_xyzw: ArrayLike) -> tuple[float, float, float]:
    """Quaternion (x, y, z, w) -> (roll, pitch, yaw) rad, Z-Y-X convention."""
    x, y, z, w = _quat4(q_xyzw)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    sinp = max(-1.0, min(1.0, 2 * (w * y - z * x)))
    pitch = math.asin(sinp)
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def yaw_from_quat(q_xyzw: ArrayLike) -> float:
    """Heading about the world +z axis of a quaternion (x, y, z, w), rad in (-pi, pi]."""
    x, y, z, w = _quat4(q_xyzw)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_ned_frd_to_enu_flu(q_ned_frd: ArrayLike) -> Vec:
    """Attitude as NED world / FRD body (PX4) -> ENU world / FLU body (ROS)."""
    # R_ENU<-NED R R_FLU<-FRD: swap the first two rows and negate the third, then negate columns 2, 3.
    m = _rot(*_quat4(q_ned_frd))
    return np.array(_shepperd(m[3], -m[4], -m[5], m[0], -m[1], -m[2], -m[6], m[7], m[8]))


def quat_enu_flu_to_ned_frd(q_enu_flu: ArrayLike) -> Vec:
    """Attitude as ENU/FLU -> NED/FRD; inverse of :func:`quat_ned_frd_to_enu_flu`."""
    # The same permutation: both axis maps are their own inverses (and transposes).
    m = _rot(*_quat4(q_enu_flu))
    return np.array(_shepperd(m[3], -m[4], -m[5], m[0], -m[1], -m[2], -m[6], m[7], m[8]))


def enu_to_ned_floats(x: float, y: float, z: float) -> tuple[float, float, float]:
    """:func:`enu_to_ned` in plain floats (for per-tick senders, where numpy's per-call cost dominates)."""
    return y, x, -z


def quat_enu_flu_to_ned_frd_floats(x: float, y: float, z: float, w: float) -> tuple[float, float, float, float]:
    """:func:`quat_enu_flu_to_ned_frd` in plain floats: (x, y, z, w) in, (x, y, z, w) out."""
    m = _rot(x, y, z, w)
    q = _shepperd(m[3], -m[4], -m[5], m[0], -m[1], -m[2], -m[6], m[7], m[8])
    return q[0], q[1], q[2], q[3]


# --- mocap source frames -> ENU ----------------------------------------------

def source_to_enu(pos_src_m: ArrayLike, q_src_xyzw: ArrayLike, frame: str) -> tuple[Vec, Vec]:
    """A pose as a mocap source reports it -> (pos_enu_m, q_enu_xyzw).

    ``frame`` is one of :data:`SOURCE_FRAMES`; anything else is a ``ValueError``.
    """
    p = np.asarray(pos_src_m, dtype=np.float64)
    q = np.asarray(q_src_xyzw, dtype=np.float64)
    if frame == "enu":
        return p.copy(), q.copy()
    if frame == "ned":
        return ned_to_enu(p), quat_ned_frd_to_enu_flu(q)
    if frame == "yup":
        r = _R_ENU_FROM_YUP @ quat_to_matrix(q) @ _R_ENU_FROM_YUP.T
        return _R_ENU_FROM_YUP @ p, matrix_to_quat(r)
    raise ValueError(f"unknown source frame {frame!r}; allowed: {', '.join(SOURCE_FRAMES)}")


Pos3 = tuple[float, float, float]
Quat4 = tuple[float, float, float, float]


def source_to_enu_floats(pos_src_m: Pos3, q_src_xyzw: Quat4, frame: str) -> tuple[Pos3, Quat4]:
    """:func:`source_to_enu` on plain floats (the fusion's per-sample path, where numpy's per-call
    cost on 3- and 4-vectors is most of the work). ``q_src_xyzw`` must be a unit quaternion; the
    result is the same rotation (for ``ned``/``yup`` with w >= 0, as :func:`source_to_enu`)."""
    x, y, z = pos_src_m
    if frame == "enu":
        return (x, y, z), q_src_xyzw
    m = _rot(*q_src_xyzw)
    if frame == "ned":
        # As quat_ned_frd_to_enu_flu: swap the first two rows, negate the third, negate columns 2, 3.
        return (y, x, -z), _shepperd(m[3], -m[4], -m[5], m[0], -m[1], -m[2], -m[6], m[7], m[8])
    if frame == "yup":
        # R r R^T with R = _R_ENU_FROM_YUP: entries (i, j) = s_i s_j r[p_i][p_j], p = (0, 2, 1), s = (1, -1, 1).
        return (x, -z, y), _shepperd(m[0], -m[2], m[1], -m[6], m[8], -m[7], m[3], -m[5], m[4])
    raise ValueError(f"unknown source frame {frame!r}; allowed: {', '.join(SOURCE_FRAMES)}")


def enu_to_source(pos_enu_m: ArrayLike, q_enu_xyzw: ArrayLike, frame: str) -> tuple[Vec, Vec]:
    """Inverse of :func:`source_to_enu` (what a camera system in ``frame`` would publish)."""
    p = np.asarray(pos_enu_m, dtype=np.float64)
    q = np.asarray(q_enu_xyzw, dtype=np.float64)
    if frame == "enu":
        return p.copy(), q.copy()
    if frame == "ned":
        return enu_to_ned(p), quat_enu_flu_to_ned_frd(q)
    if frame == "yup":
        r = _R_ENU_FROM_YUP.T @ quat_to_matrix(q) @ _R_ENU_FROM_YUP
        return _R_ENU_FROM_YUP.T @ p, matrix_to_quat(r)
    raise ValueError(f"unknown source frame {frame!r}; allowed: {', '.join(SOURCE_FRAMES)}")
