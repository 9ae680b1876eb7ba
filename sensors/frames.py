"""Rotations, frames and the CCD paper's Euler convention.

Conventions (DESIGN.md): ``world_T_body`` maps body points to the world, ``X = R x + t``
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

import numpy as np

from ._check import as_rotation
from .errors import InputError


def skew(w) -> np.ndarray:
    """The cross-product matrix ``[w]x`` with ``[w]x v = w x v``."""
    x, y, z = np.asarray(w, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(w) -> np.ndarray:
    """Rodrigues' formula ``Exp(w)`` for a rotation vector ``w`` (rad)."""
    w = np.asarray(w, dtype=float)
    th2 = float(w @ w)
    K = skew(w)
    if th2 < 1e-16:
        return np.eye(3) + K + 0.5 * K @ K
    th = np.sqrt(th2)
    return np.eye(3) + (np.sin(th) / th) * K + ((1.0 - np.cos(th)) / th2) * K @ K


def so3_log(R) -> np.ndarray:
    """Rotation vector ``w`` (rad) with ``Exp(w) = R``; exact near 0 and near pi."""
    R = np.asarray(R, dtype=float)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    th = float(np.arctan2(0.5 * np.linalg.norm(v), 0.5 * (np.trace(R) - 1.0)))
    if th < 1e-6:
        return 0.5 * v
    if np.pi - th < 1e-4:
        # near pi: axis from the symmetric part, sign from v
        B = 0.5 * (R + np.eye(3))
        k = int(np.argmax(np.diag(B)))
        axis = B[:, k] / np.sqrt(max(B[k, k], 1e-300))
        if axis @ v < 0:
            axis = -axis
        return th * axis / np.linalg.norm(axis)
    return th / (2.0 * np.sin(th)) * v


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
