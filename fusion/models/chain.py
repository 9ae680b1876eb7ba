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
from numba import njit


@dataclass(frozen=True)
class PointInSensor:
    p_s: np.ndarray  # (3,) point in the sensor frame
    J_pose: np.ndarray  # (3, 6) w.r.t. world_T_body [w, v]
    J_extrinsic: np.ndarray  # (3, 6) w.r.t. body_T_sensor [w, v]
    J_anchor: np.ndarray  # (3, 3) w.r.t. the anchor's world position


@njit(cache=True)
def skew_minus_eye(p: np.ndarray) -> np.ndarray:
    """``d p / d[w, v] = [ [p]x , -I ]`` (3, 6) of a point ``p`` seen from a frame
    perturbed by ``(R Exp(w), t + R v)``: the one definition (compiled, as the filter's rows
    use it; callable from Python)."""
    M = np.zeros((3, 6))
    M[0, 1], M[0, 2] = -p[2], p[1]
    M[1, 0], M[1, 2] = p[2], -p[0]
    M[2, 0], M[2, 1] = -p[1], p[0]
    M[0, 3] = M[1, 4] = M[2, 5] = -1.0
    return M


def point_in_sensor(
    R: np.ndarray, t: np.ndarray, R_bs: np.ndarray, t_bs: np.ndarray, X: np.ndarray
) -> PointInSensor:
    p_b = R.T @ (X - t)
    p_s = R_bs.T @ (p_b - t_bs)
    J_pose = R_bs.T @ skew_minus_eye(p_b)
    return PointInSensor(p_s, J_pose, skew_minus_eye(p_s), R_bs.T @ R.T)


@njit(cache=True)
def chain_row(dz_dps, R, R_bs, p_b, H_row, Ha_row) -> None:
    """One measurement row through the chain (compiled, for the models' ``predict_stack``):
    with ``g = R_bs dz/dp_s`` (the row's gradient in the body frame) writes
    ``H_row = g^T [[p_b]x, -I]`` and ``Ha_row = g^T R^T``."""
    g = R_bs @ dz_dps
    M = skew_minus_eye(p_b)
    for c in range(6):  # g^T M written out: a BLAS call costs more than the row
        H_row[c] = g[0] * M[0, c] + g[1] * M[1, c] + g[2] * M[2, c]
    Ha_row[:] = R @ g


def robust_noise(base, robust_k: float | None):
    """``base`` wrapped in a Cauchy kernel of scale ``robust_k`` (whitened); None: as is.

    Redescending: a reading ``r`` sigma off weighs ``1 / (1 + (r / k)^2)``, so a gross
    outlier's pull on the estimate (``k^2 / r``) vanishes, where Huber's stays ``k`` sigma
    however far it is (5 % outliers on the flight: 14 mm for the batch with Huber). The
    smoothers judge every reading so, against their own estimate, with no gate before."""
    if robust_k is None:
        return base
    import gtsam

    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(robust_k), base)
