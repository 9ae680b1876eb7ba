"""Rotations, frames and the CCD paper's Euler convention.

Conventions (docs/design.md): ``world_T_body`` maps body points to the world, ``X = R x + t``
(seed 000 Eq. 8, same as ``gtsam.Pose3``); a world point in the sensor frame is
``R^T (X - t)``. Tangent order is GTSAM's: ``[omega, v]`` with the right perturbation
``R <- R Exp(omega)``, ``t <- t + R v``.

The CCD paper (seed 000) defines "clockwise positive" elementary rotations (Eqs. 4-6)::

    Rx(a) = [[1, 0, 0], [0, cos a, sin a], [0, -sin a, cos a]]
    Ry(b) = [[cos b, 0, -sin b], [0, 1, 0], [sin b, 0, cos b]]
    Rz(g) = [[cos g, sin g, 0], [-sin g, cos g, 0], [0, 0, 1]]

and ``R = Ry(beta) Rx(alpha) Rz(gamma)`` (Eq. 7), with alpha pitch, beta roll, gamma yaw.
That ``R`` is the paper's ``world_R_sensor`` (checked against its Tables 2, 4 and 6).
"""

from __future__ import annotations

import math

import numpy as np

from ._check import as_rotation
from .errors import InputError


def skew(w) -> np.ndarray:
    """The cross-product matrix ``[w]x`` with ``[w]x v = w x v``."""
    x, y, z = np.asarray(w, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` of 3-vectors (..., 3), written out: the same numbers as ``np.cross``, to
    the bit, without its axis handling (~10 us a call, the most of the Lighthouse rows'
    and the IMU segments' time)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def so3_exp(w) -> np.ndarray:
    """``Exp(w)``: the rotation matrix of the rotation vector ``w`` (rad), Rodrigues'
    formula ``I + sin(t)/t K + (1 - cos t)/t^2 K^2`` with ``K = [w]x``, ``t = |w|``."""
    w = np.asarray(w, dtype=float)
    th2 = float(w @ w)
    K = skew(w)
    if th2 < 1e-16:  # second order: below 1e-24 relative
        return np.eye(3) + K + 0.5 * K @ K
    th = np.sqrt(th2)
    return np.eye(3) + (np.sin(th) / th) * K + ((1.0 - np.cos(th)) / th2) * K @ K


def so3_log(R) -> np.ndarray:
    """``Log(R)``: the rotation vector ``w`` (rad, ``|w| <= pi``) with ``Exp(w) = R``.

    Through the unit quaternion (:func:`quat_wxyz`, ``q_w >= 0``): ``theta = 2 atan2(|q_v|,
    q_w)``, ``w = theta q_v / |q_v|`` - exact near 0 and, on any axis, near pi (where the
    trace-and-antisymmetric-part formula loses the axis)."""
    qw, qx, qy, qz = quat_wxyz(R).tolist()
    n = math.sqrt(qx * qx + qy * qy + qz * qz)
    f = 2.0 / qw if n < 1e-8 else 2.0 * math.atan2(n, qw) / n  # 2/q_w: theta/n to O(n^2)
    return np.array([f * qx, f * qy, f * qz])


def quat_wxyz(R) -> np.ndarray:
    """The unit quaternion ``[w, x, y, z]`` (``w >= 0``) of a rotation matrix: Shepperd's
    method, which takes the largest of ``|w|, |x|, |y|, |z|`` from the diagonal and the
    others from the off-diagonal sums, so it is exact for every rotation. The one
    matrix-to-quaternion conversion (wire, TUM files, the log)."""
    (a, b, c), (d, e, f), (g, h, i) = np.asarray(R, dtype=float).tolist()
    tr = a + e + i
    if tr >= a and tr >= e and tr >= i:  # |w| largest
        r = math.sqrt(1.0 + tr)
        s = 0.5 / r
        q = (0.5 * r, (h - f) * s, (c - g) * s, (d - b) * s)
    elif a >= e and a >= i:  # |x|
        r = math.sqrt(1.0 + a - e - i)
        s = 0.5 / r
        q = ((h - f) * s, 0.5 * r, (b + d) * s, (c + g) * s)
    elif e >= i:  # |y|
        r = math.sqrt(1.0 - a + e - i)
        s = 0.5 / r
        q = ((c - g) * s, (b + d) * s, 0.5 * r, (f + h) * s)
    else:  # |z|
        r = math.sqrt(1.0 - a - e + i)
        s = 0.5 / r
        q = ((d - b) * s, (c + g) * s, (f + h) * s, 0.5 * r)
    n = math.copysign(math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), q[0])
    return np.array((q[0] / n, q[1] / n, q[2] / n, q[3] / n))  # unit, w >= 0


def quat_wxyz_to_matrix(q) -> np.ndarray:
    """The rotation matrix of a quaternion ``[w, x, y, z]`` (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_angle(R_a, R_b) -> float:
    """Geodesic angle (rad) between two rotations, ``|Log(R_a^T R_b)|``."""
    return float(np.linalg.norm(so3_log(np.asarray(R_a).T @ np.asarray(R_b))))


def rot_x(angle_rad: float) -> np.ndarray:
    """Standard right-handed (counter-clockwise positive) rotation about x."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def paper_euler_to_matrix(alpha: float, beta: float, gamma: float) -> np.ndarray:
    """``R = Ry(beta) Rx(alpha) Rz(gamma)`` with the paper's clockwise matrices (Eqs. 4-7).

    The paper's clockwise ``Rx(a)`` is the standard ``rot_x(-a)``, and so on, hence the
    signs below. Angles in radians; returns ``world_R_sensor``.
    """
    for name, v in (("alpha", alpha), ("beta", beta), ("gamma", gamma)):
        if not np.isfinite(v):
            raise InputError(f"{name} must be finite, got {v!r}")
    return rot_y(-beta) @ rot_x(-alpha) @ rot_z(-gamma)


def matrix_to_paper_euler(R) -> tuple[float, float, float]:
    """Inverse of :func:`paper_euler_to_matrix`: ``(alpha, beta, gamma)`` in radians.

    Eq. 7 gives ``R[2,3] = sin a``, ``R[1,3] = -cos a sin b``, ``R[3,3] = cos a cos b``,
    ``R[2,1] = -cos a sin g``, ``R[2,2] = cos a cos g`` (1-based), so
    ``alpha = asin(R[2,3])``, ``beta = -atan2(R[1,3], R[3,3])``,
    ``gamma = -atan2(R[2,1], R[2,2])``. The paper writes ``atan`` of the ratio; ``atan2``
    is the same on |beta|, |gamma| < 90 deg and also right outside it (its P4 has
    gamma = -125 deg). Exact for |alpha| < 90 deg; at alpha = +-90 deg (gimbal lock) beta
    and gamma are not separable and gamma is returned as 0.
    """
    R = as_rotation(R)
    alpha = float(np.arcsin(np.clip(R[1, 2], -1.0, 1.0)))
    ca = np.cos(alpha)
    if ca < 1e-12:
        # gimbal lock: R = Ry(b) Rx(+-90) Rz(g) depends on b -+ g only; put it all in beta
        beta = float(np.arctan2(R[2, 0], R[0, 0]))
        return alpha, beta, 0.0
    beta = float(-np.arctan2(R[0, 2], R[2, 2]))
    gamma = float(-np.arctan2(R[1, 0], R[1, 1]))
    return alpha, beta, gamma


def transform_to(R, t, points_world) -> np.ndarray:
    """Points in the frame of the pose ``(R, t)``: ``R^T (X - t)``, row-wise, shape (N, 3)."""
    return (np.asarray(points_world, dtype=float) - np.asarray(t, dtype=float)) @ np.asarray(R)


def transform_from(R, t, points_local) -> np.ndarray:
    """World points of local points: ``R x + t``, row-wise, shape (N, 3)."""
    return np.asarray(points_local, dtype=float) @ np.asarray(R).T + np.asarray(t, dtype=float)
