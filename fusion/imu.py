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
