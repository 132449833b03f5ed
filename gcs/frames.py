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

Vec = NDArray[np.float64]
SourceFrame = Literal["enu", "ned", "yup"]
SOURCE_FRAMES: tuple[str, ...] = ("enu", "ned", "yup")

# Axis permutations into ENU. NED -> ENU is a reflection (det -1) and so is
# FRD -> FLU; applied on both sides of an attitude they give a proper rotation.
# Y-up -> ENU is a proper rotation, used for the world and the body alike.
_R_ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_R_ENU_FROM_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
_R_FLU_FROM_FRD = np.diag([1.0, -1.0, -1.0])


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    a = math.fmod(angle_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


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

def quat_to_matrix(q_xyzw: ArrayLike) -> Vec:
    """Unit quaternion (x, y, z, w) -> 3x3 rotation matrix (body -> world)."""
    x, y, z, w = (float(c) for c in np.asarray(q_xyzw, dtype=np.float64))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(r: ArrayLike) -> Vec:
    """3x3 rotation matrix -> unit quaternion (x, y, z, w) with w >= 0 (Shepperd's method)."""
    m = np.asarray(r, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        w = 0.25 * s
        x = (m[2, 1] - m[1, 2]) / s
        y = (m[0, 2] - m[2, 0]) / s
        z = (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2.0
        w = (m[2, 1] - m[1, 2]) / s
        x = 0.25 * s
        y = (m[0, 1] + m[1, 0]) / s
        z = (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2.0
        w = (m[0, 2] - m[2, 0]) / s
        x = (m[0, 1] + m[1, 0]) / s
        y = 0.25 * s
        z = (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2.0
        w = (m[1, 0] - m[0, 1]) / s
        x = (m[0, 2] + m[2, 0]) / s
        y = (m[1, 2] + m[2, 1]) / s
        z = 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0.0 else q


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
    x, y, z, w = (float(c) for c in np.asarray(q_xyzw, dtype=np.float64))
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    sinp = max(-1.0, min(1.0, 2 * (w * y - z * x)))
    pitch = math.asin(sinp)
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def yaw_from_quat(q_xyzw: ArrayLike) -> float:
    """Heading about the world +z axis of a quaternion (x, y, z, w), rad in (-pi, pi]."""
    x, y, z, w = (float(c) for c in np.asarray(q_xyzw, dtype=np.float64))
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_ned_frd_to_enu_flu(q_ned_frd: ArrayLike) -> Vec:
    """Attitude as NED world / FRD body (PX4) -> ENU world / FLU body (ROS)."""
    r = _R_ENU_FROM_NED @ quat_to_matrix(q_ned_frd) @ _R_FLU_FROM_FRD
    return matrix_to_quat(r)


def quat_enu_flu_to_ned_frd(q_enu_flu: ArrayLike) -> Vec:
    """Attitude as ENU/FLU -> NED/FRD; inverse of :func:`quat_ned_frd_to_enu_flu`."""
    r = _R_ENU_FROM_NED.T @ quat_to_matrix(q_enu_flu) @ _R_FLU_FROM_FRD.T
    return matrix_to_quat(r)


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
