"""PSD impact-point model: emitter ``X`` seen by the PSD camera on the body.

    z = pi(p_s) = (f p_x / p_z + c_x, f p_y / p_z + c_y),   p_s from fusion.models.chain

(seed 001 Eq. 3; undistorted impact points). Jacobians are ``d pi / d p_s`` times the chain's.
The GTSAM equivalent is the built-in ``GenericProjectionFactorCal3_S2`` with
``K = (f, f, 0, c_x, c_y)`` and the sensor as the camera (:func:`builtin_factor`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sensors.psd import PsdCamera

from .chain import point_in_sensor, robust_noise


@dataclass(frozen=True)
class ImpactPrediction:
    z_m: np.ndarray  # (2,)
    H_pose: np.ndarray  # (2, 6)
    H_extrinsic: np.ndarray  # (2, 6)
    H_anchor: np.ndarray  # (2, 3)
    in_front: bool
    p_s: np.ndarray


def predict(camera: PsdCamera, R, t, R_bs, t_bs, X) -> ImpactPrediction:
    c = point_in_sensor(R, t, R_bs, t_bs, X)
    front = bool(c.p_s[2] > 1e-9)
    p = c.p_s if front else np.array([c.p_s[0], c.p_s[1], 1e-9])
    z = camera.project(p[None])[0]
    dpi = camera.jacobian(p[None])[0]
    return ImpactPrediction(z, dpi @ c.J_pose, dpi @ c.J_extrinsic, dpi @ c.J_anchor, front, c.p_s)


def builtin_factor(
    camera: PsdCamera,
    z_m: np.ndarray,
    cov_m2: np.ndarray,
    pose_key: int,
    anchor_key: int,
    body_P_sensor,
    robust_k: float | None = None,
):
    import gtsam

    K = gtsam.Cal3_S2(camera.focal_length_m, camera.focal_length_m, 0.0, camera.cx_m, camera.cy_m)
    noise = robust_noise(
        gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov_m2, dtype=float)), robust_k
    )
    return gtsam.GenericProjectionFactorCal3_S2(
        gtsam.Point2(*z_m), noise, pose_key, anchor_key, K, body_P_sensor
    )
