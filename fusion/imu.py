"""IMU preintegration set-up (GTSAM) from a :class:`lumenpose.sensors.imu.ImuSpec`.

GTSAM's covariances are continuous-time densities squared: gyroscope (rad/s)^2/Hz,
accelerometer (m/s^2)^2/Hz, bias random walks per second. ``MakeSharedU(9.81)``: z-up
world with gravity 9.81 m/s^2 along -z (DESIGN.md).
"""

from __future__ import annotations

import gtsam
import numpy as np
from numba import njit

from lumenpose.sensors.imu import GRAVITY_M_S2, ImuSpec

_FLOOR = 1e-12  # a perfect IMU still needs a positive-definite factor


def preintegration_params(spec: ImuSpec, integration_sigma: float = 1e-5):
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(GRAVITY_M_S2)
    I3 = np.eye(3)
    p.setGyroscopeCovariance(max(spec.gyro_noise_rad_s_rthz**2, _FLOOR) * I3)
    p.setAccelerometerCovariance(max(spec.accel_noise_m_s2_rthz**2, _FLOOR) * I3)
    p.setBiasOmegaCovariance(max(spec.gyro_bias_rw_rad_s2_rthz**2, _FLOOR) * I3)
    p.setBiasAccCovariance(max(spec.accel_bias_rw_m_s3_rthz**2, _FLOOR) * I3)
    p.setIntegrationCovariance(integration_sigma**2 * I3)
    return p


def bias_prior_sigmas(spec: ImuSpec) -> np.ndarray:
    """1-sigma of the turn-on bias in GTSAM's ConstantBias order ``[acc (3), gyro (3)]``."""
    return np.array(
        [max(spec.accel_bias_sigma_m_s2, 1e-6)] * 3 + [max(spec.gyro_bias_sigma_rad_s, 1e-7)] * 3
    )


def gap_part_s(t0_s: float, t1_s: float, t_real_s: float, imu_gap_s: float) -> float:
    """The part of ``[t0, t1]`` integrated on a held sample more than ``imu_gap_s`` after
    the last real IMU sample ``t_real``: an IMU gap, where the hold is no measurement."""
    return max(0.0, t1_s - max(t0_s, t_real_s + imu_gap_s))


def gap_covariance(gap_s: float, gyro_sigma_rad_s: float, accel_sigma_m_s2: float) -> np.ndarray:
    """The process noise of ``gap_s`` seconds of an IMU gap, in the preintegration's order
    ``[theta, p, v, b_acc, b_gyro]`` (15x15): a random rotation rate and a random
    acceleration of the given sigmas, ``sigma_g^2 g I``, ``sigma_a^2 g^3 / 3 I``,
    ``sigma_a^2 g I``. Isotropic, so the same in the body and the world frame: the EKF adds
    it to ``Q``, the smoothers to the IMU factor's covariance - one gap model."""
    Q = np.zeros((15, 15))
    Q[0:3, 0:3] = gyro_sigma_rad_s**2 * gap_s * np.eye(3)
    Q[3:6, 3:6] = accel_sigma_m_s2**2 * gap_s**3 / 3.0 * np.eye(3)
    Q[6:9, 6:9] = accel_sigma_m_s2**2 * gap_s * np.eye(3)
    return Q


def epoch_transition(
    pim, nav: gtsam.NavState, bias: gtsam.imuBias.ConstantBias
) -> tuple[gtsam.NavState, np.ndarray, np.ndarray]:
    """Nominal state at ``j`` and ``(Phi, Q)`` of the 15-dim error state over the PIM.

    Error state ``[dtheta, dp (body), dv (world), db_acc, db_gyro]``. ``pim.predict`` fills
    its own Jacobians: ``H1 = d nav_j / d nav_i`` and ``H2 = d nav_j / d bias`` in
    ``NavState``'s tangent ``[dtheta, dp, dv]``, all body-frame; the bias columns are the
    preintegration's first-order bias corrections (Forster et al. 2017, eq. 44). Our
    velocity error is in the world frame (``dv_w = R dv_body``), so

        Phi[0:9, 0:9]  = T_j H1 T_i^-1,   Phi[0:9, 9:15] = T_j H2,   T = diag(I, I, R)

    and the biases are random walks (identity block). ``Q`` is the PIM's
    ``residualCovariance`` (the preintegration covariance in the factor's residual
    coordinates, order ``[theta, p, v, b_acc, b_gyro]``) with the velocity block taken to
    the world frame. The same ``(Phi, Q)`` as linearising GTSAM's ``CombinedImuFactor``
    (:func:`factor_transition`, tested) without building a factor - except that the built-in
    factor's noise model loses every off-diagonal entry when all are below 1e-9 (GTSAM's
    "smart" diagonal test, absolute), as they are over a few ms; ``Q`` keeps them, and so
    do the smoothers' IMU factors (``lumenpose.fusion.graph._Factors.imu``).
    """
    H1 = np.empty((9, 9), order="F")  # column-major: GTSAM writes into the buffers
    H2 = np.empty((9, 6), order="F")
    nav_j = pim.predict(nav, bias, H1, H2)
    Phi, Q = _to_world_velocity(
        H1, H2, pim.residualCovariance(), nav.attitude().matrix(), nav_j.attitude().matrix()
    )
    return nav_j, Phi, Q


@njit(cache=True)
def _to_world_velocity(H1, H2, Q, R_i, R_j):
    """``Phi`` from ``(H1, H2)`` and ``Q`` with the velocity rows/columns in world frame:
    ``Phi = T_j [H1, H2] T_i^-1``, ``Q = T_j Q T_j^T``, ``T = diag(I, I, R, I, I)``."""
    Phi = np.eye(15)
    Phi[0:9, 0:6] = H1[:, 0:6]
    Phi[0:9, 9:15] = H2
    for r in range(9):  # dv_body_i = R_i^T dv_w_i
        for c in range(3):
            Phi[r, 6 + c] = H1[r, 6] * R_i[c, 0] + H1[r, 7] * R_i[c, 1] + H1[r, 8] * R_i[c, 2]
    Phi[6:9, :] = _rotate_rows(R_j, Phi[6:9, :])  # dv_w_j = R_j dv_body_j
    Qw = np.empty((15, 15))
    Qw[:, :] = Q
    Qw[6:9, :] = _rotate_rows(R_j, Qw[6:9, :])
    Qw[:, 6:9] = _rotate_rows(R_j, Qw[:, 6:9].T).T
    return Phi, Qw


@njit(cache=True)
def _rotate_rows(R, M):
    """``R @ M`` for a (3, n) block ``M``."""
    out = np.empty((3, M.shape[1]))
    for r in range(3):
        for c in range(M.shape[1]):
            out[r, c] = R[r, 0] * M[0, c] + R[r, 1] * M[1, c] + R[r, 2] * M[2, c]
    return out


def factor_transition(
    pim, nav: gtsam.NavState, bias: gtsam.imuBias.ConstantBias
) -> tuple[gtsam.NavState, np.ndarray, np.ndarray]:
    """Reference for :func:`epoch_transition`: ``CombinedImuFactor`` linearised at the
    prediction. With whitened ``A_i dx_i + A_j dx_j = n``: ``Phi = -A_j^-1 A_i``,
    ``Q = A_j^-1 A_j^-T``. Exact, and slow (it builds ``Values`` and a factor)."""
    from gtsam.symbol_shorthand import B, V, X

    nav_j = pim.predict(nav, bias)
    f = gtsam.CombinedImuFactor(X(0), V(0), X(1), V(1), B(0), B(1), pim)
    vals = gtsam.Values()
    vals.insert(X(0), nav.pose())
    vals.insert(V(0), nav.velocity())
    vals.insert(X(1), nav_j.pose())
    vals.insert(V(1), nav_j.velocity())
    vals.insert(B(0), bias)
    vals.insert(B(1), bias)
    A, _ = f.linearize(vals).jacobian()  # columns X0 V0 X1 V1 B0 B1 (6 3 6 3 6 6)
    Ai = np.hstack([A[:, 0:9], A[:, 18:24]])
    Aj = np.hstack([A[:, 9:18], A[:, 24:30]])
    Aj_inv = np.linalg.inv(Aj)
    return nav_j, -Aj_inv @ Ai, Aj_inv @ Aj_inv.T
