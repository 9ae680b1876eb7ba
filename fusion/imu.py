"""IMU preintegration set-up (GTSAM) from a :class:`sensors.imu.ImuSpec`.

GTSAM's covariances are continuous-time densities squared: gyroscope (rad/s)^2/Hz,
accelerometer (m/s^2)^2/Hz, bias random walks per second. ``MakeSharedU(9.81)``: z-up
world with gravity 9.81 m/s^2 along -z (DESIGN.md).
"""

from __future__ import annotations

import gtsam
import numpy as np

from sensors.imu import GRAVITY_M_S2, ImuSpec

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


def _skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v.tolist()
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


#: forward-difference steps of the bias columns: [acc m/s^2] * 3 + [gyro rad/s] * 3. The
#: preintegration's bias correction is linear in acc and Expmap-curved in gyro; at these
#: steps the truncation (~1e-7 relative) and round-off (~1e-9) errors are both negligible.
_BIAS_STEP = np.array([1e-3, 1e-3, 1e-3, 1e-4, 1e-4, 1e-4])
_BIAS_DELTAS = [
    gtsam.imuBias.ConstantBias(np.diag(_BIAS_STEP)[k, :3], np.diag(_BIAS_STEP)[k, 3:])
    for k in range(6)
]


def epoch_transition(
    pim, nav: gtsam.NavState, bias: gtsam.imuBias.ConstantBias
) -> tuple[gtsam.NavState, np.ndarray, np.ndarray]:
    """Nominal state at ``j`` and ``(Phi, Q)`` of the 15-dim error state over the PIM.

    Error state ``[dtheta, dp (body), dv (world), db_acc, db_gyro]``. With the PIM's deltas
    ``(dR, dp, dv)`` in frame ``i`` and ``R_j = R_i dR`` (GTSAM ``NavState`` prediction
    ``p_j = p_i + v_i dt + g dt^2/2 + R_i dp``, ``v_j = v_i + g dt + R_i dv``), first order:

        dtheta_j = dR^T dtheta_i                             + dR/dbg db_g
        dp_j     = dR^T (dp_i - [dp]x dtheta_i) + R_j^T dt dv_i + dR^T dP/db db
        dv_j     = dv_i - R_i [dv]x dtheta_i                  + R_i dV/db db

    The bias Jacobians ``dR/dbg, dP/db, dV/db`` are the preintegration's own (GTSAM keeps them
    but its Python wrapper does not expose them): read back by forward differences of
    ``pim.predict``, which applies exactly those first-order corrections. ``Q`` is the PIM's
    ``residualCovariance`` (the preintegration covariance in the factor's residual
    coordinates, order ``[theta, p, v, b_acc, b_gyro]``) with the velocity block taken to the
    world frame. The same ``(Phi, Q)`` as linearising GTSAM's ``CombinedImuFactor``
    (:func:`factor_transition`, tested) at a third of the cost - except that the factor's
    noise model loses every covariance entry when all are below 1e-9 (GTSAM's "smart"
    diagonal test, absolute), as they are over a few ms; ``Q`` keeps them.
    """
    nav_j = pim.predict(nav, bias)
    dt = pim.deltaTij()
    dR = pim.deltaRij().matrix()
    R_i = nav.attitude().matrix()
    R_j = R_i @ dR
    dRt = dR.T
    Phi = np.eye(15)
    Phi[0:3, 0:3] = dRt
    Phi[3:6, 0:3] = -dRt @ _skew(pim.deltaPij())
    Phi[3:6, 3:6] = dRt
    Phi[3:6, 6:9] = R_j.T * dt
    Phi[6:9, 0:3] = -R_i @ _skew(pim.deltaVij())
    D = np.array([nav_j.localCoordinates(pim.predict(nav, bias + d)) for d in _BIAS_DELTAS])
    D /= _BIAS_STEP[:, None]
    D[:, 6:9] = D[:, 6:9] @ R_j.T  # NavState's body-frame velocity increment -> world
    Phi[0:9, 9:15] = D.T
    Q = np.array(pim.residualCovariance())
    Q[6:9, :] = R_j @ Q[6:9, :]
    Q[:, 6:9] = Q[:, 6:9] @ R_j.T
    return nav_j, Phi, Q


def factor_transition(
    pim, nav: gtsam.NavState, bias: gtsam.imuBias.ConstantBias
) -> tuple[gtsam.NavState, np.ndarray, np.ndarray]:
    """Reference for :func:`epoch_transition`: ``CombinedImuFactor`` linearised at the
    prediction. With whitened ``A_i dx_i + A_j dx_j = n``: ``Phi = -A_j^-1 A_i``,
    ``Q = A_j^-1 A_j^-T``. Exact but ~120 us (building ``Values`` dominates)."""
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
