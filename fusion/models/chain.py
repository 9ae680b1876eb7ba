"""A world point seen from a sensor on a body: ``p_s = R_bs^T (R^T (X - t) - t_bs)``.

Perturbations (GTSAM's, right-hand): body pose ``(R Exp(w), t + R v)`` -> ``[w, v]``;
extrinsic ``body_T_sensor`` likewise; anchor ``X + dX``. With ``p_b = R^T (X - t)``::

    d p_s / d[w, v]_body   = R_bs^T [ [p_b]x , -I ]
    d p_s / d[w, v]_ext    =        [ [p_s]x , -I ]
    d p_s / d X            = R_bs^T R^T
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sensors.frames import skew


@dataclass(frozen=True)
class PointInSensor:
    p_s: np.ndarray  # (3,) point in the sensor frame
    J_pose: np.ndarray  # (3, 6) w.r.t. world_T_body [w, v]
    J_extrinsic: np.ndarray  # (3, 6) w.r.t. body_T_sensor [w, v]
    J_anchor: np.ndarray  # (3, 3) w.r.t. the anchor's world position


def point_in_sensor(
    R: np.ndarray, t: np.ndarray, R_bs: np.ndarray, t_bs: np.ndarray, X: np.ndarray
) -> PointInSensor:
    p_b = R.T @ (X - t)
    p_s = R_bs.T @ (p_b - t_bs)
    J_b = np.hstack([skew(p_b), -np.eye(3)])
    J_pose = R_bs.T @ J_b
    J_ext = np.hstack([skew(p_s), -np.eye(3)])
    return PointInSensor(p_s, J_pose, J_ext, R_bs.T @ R.T)
