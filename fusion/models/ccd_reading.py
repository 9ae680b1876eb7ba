"""CCD reading model: one unit ``u`` of the linear-CCD sensor reading one anchor ``X``.

    z = h_u(p_s),   p_s = R_bs^T (R^T (X - t) - t_bs)             (fusion.models.chain)

with ``h_u`` the ODIU's plane-crossing reading (``sensors.lccd``; paper geometry
``u1 = 75 - 50 (p_x - 75)/(p_z - 50)`` mm). The Jacobian rows are ``dh/dp_s`` times the
chain's Jacobians. The same prediction feeds the EKF's scalar update and the GTSAM factor:
a CCD unit is a 1-D pinhole (camera at the lens axis, optical axis along the unit's
``optical_axis``, image x along ``-axis``), so :func:`unit_camera` builds the built-in
``GenericProjectionFactorCal3_S2`` equivalent whose first image coordinate is exactly ``h_u``
(tested); :func:`custom_factor` is the Python ``CustomFactor`` on the same model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sensors.lccd import Odiu

from .chain import point_in_sensor, robust_noise

#: sigma of the built-in factor's second image coordinate, which the 1-D pinhole does not
#: measure. A zero precision is exact but makes ISAM2's Cholesky report an indeterminate
#: system; 1 km leaves a weight ~1e-18 of the reading's.
UNWEIGHTED_SIGMA_M = 1e3


@dataclass(frozen=True)
class ReadingPrediction:
    z_m: float
    H_pose: np.ndarray  # (6,)
    H_extrinsic: np.ndarray  # (6,)
    H_anchor: np.ndarray  # (3,)
    in_front: bool
    p_s: np.ndarray


def predict(unit: Odiu, R, t, R_bs, t_bs, X) -> ReadingPrediction:
    """Reading (m) of ``unit`` and its Jacobians at body pose ``(R, t)``."""
    c = point_in_sensor(R, t, R_bs, t_bs, X)
    p = c.p_s[None]
    z = float(unit.reading_raw(p)[0])
    dh = unit.reading_jacobian(p)[0]
    return ReadingPrediction(
        z, dh @ c.J_pose, dh @ c.J_extrinsic, dh @ c.J_anchor, bool(unit.in_front(p)[0]), c.p_s
    )


def predict_pose(unit: Odiu, R, t, R_bs, t_bs, X) -> tuple[float, np.ndarray, bool]:
    """Fast path for the filter: ``(z, H_pose (6,), in_front)`` only.

    With ``g = R_bs dh/dp_s`` (row vector ``dh R_bs^T``), ``H_pose = [g x p_b, -g]`` because
    ``g^T [p_b]x = (g x p_b)^T`` - the same Jacobian as :func:`predict` (tested)."""
    p_b = R.T @ (X - t)
    p_s = R_bs.T @ (p_b - t_bs)
    z, dh, front = unit.reading_and_jacobian_1(p_s)
    g = R_bs @ dh
    H = np.empty(6)
    H[0] = g[1] * p_b[2] - g[2] * p_b[1]
    H[1] = g[2] * p_b[0] - g[0] * p_b[2]
    H[2] = g[0] * p_b[1] - g[1] * p_b[0]
    H[3:] = -g
    return z, H, front


def unit_camera(unit: Odiu):
    """``(sensor_P_camera (gtsam.Pose3), gtsam.Cal3_S2)`` of the 1-D pinhole equivalent.

    Camera origin on the lens axis, ``z_c = optical_axis``, ``x_c = -axis``,
    ``y_c = z_c x x_c``; ``K = [[f, 0, a.e], [0, f, 0], [0, 0, 1]]``, so
    ``u_cam = f x_c / z_c + a.e = a.e - f (p - a).e / (p - a).o`` = the reading.
    """
    import gtsam

    z_c = unit.optical_axis
    x_c = -unit.axis
    y_c = np.cross(z_c, x_c)
    R_sc = np.column_stack([x_c, y_c, z_c])
    f = unit.focal_length_m
    K = gtsam.Cal3_S2(f, f, 0.0, float(unit.lens_a @ unit.axis), 0.0)
    return gtsam.Pose3(gtsam.Rot3(R_sc), unit.lens_a), K


def builtin_factor(
    unit: Odiu,
    z_m: float,
    sigma_m: float,
    pose_key: int,
    anchor_key: int,
    body_P_sensor,
    robust_k: float | None = None,
    camera=None,
):
    """Exact built-in CCD-reading factor: a projection factor whose second image
    coordinate carries no weight (sigma ``UNWEIGHTED_SIGMA_M``). ``camera``: a cached
    :func:`unit_camera` result."""
    import gtsam

    s_P_c, K = unit_camera(unit) if camera is None else camera
    noise = robust_noise(
        gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_m, UNWEIGHTED_SIGMA_M])), robust_k
    )
    return gtsam.GenericProjectionFactorCal3_S2(
        gtsam.Point2(z_m, 0.0), noise, pose_key, anchor_key, K, body_P_sensor.compose(s_P_c)
    )


def custom_factor(
    unit: Odiu,
    z_m: float,
    sigma_m: float,
    pose_key: int,
    anchor_key: int,
    R_bs: np.ndarray,
    t_bs: np.ndarray,
    robust_k: float | None = None,
):
    """The same factor as a Python ``gtsam.CustomFactor`` (slower; for comparison)."""
    import gtsam

    noise = robust_noise(gtsam.noiseModel.Isotropic.Sigma(1, sigma_m), robust_k)

    def error(this, values, H):
        pose = values.atPose3(pose_key)
        X = values.atPoint3(anchor_key)
        pr = predict(unit, pose.rotation().matrix(), pose.translation(), R_bs, t_bs, X)
        if H is not None:
            H[0] = pr.H_pose[None, :]
            H[1] = pr.H_anchor[None, :]
        return np.array([pr.z_m - z_m])

    return gtsam.CustomFactor(noise, [pose_key, anchor_key], error)
