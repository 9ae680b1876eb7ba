"""IMU specification and synthesis (simulation side).

Continuous-time noise model (the Kalibr / GTSAM convention):
- white noise densities ``gyro_noise_rad_s_rthz`` (rad/s/sqrt(Hz)) and
  ``accel_noise_m_s2_rthz`` (m/s^2/sqrt(Hz)); a sample averaged over ``dt`` has
  standard deviation ``density / sqrt(dt)``;
- bias random walks ``gyro_bias_rw_rad_s2_rthz`` (rad/s^2/sqrt(Hz)) and
  ``accel_bias_rw_m_s3_rthz`` (m/s^3/sqrt(Hz)): ``b += rw * sqrt(dt) * N(0, 1)``;
- turn-on bias 1-sigma ``gyro_bias_sigma_rad_s``, ``accel_bias_sigma_m_s2``.

Specific force: ``f = R^T (a_world - g)`` with ``g = (0, 0, -9.81)`` m/s^2 (DESIGN.md), so an
IMU at rest reads +9.81 on its up axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .frames import so3_log
from .records import ImuSample
from .trajectory import Trajectory

GRAVITY_M_S2 = 9.81  # one source for the whole project
G_WORLD = np.array([0.0, 0.0, -GRAVITY_M_S2])
_DEG = np.pi / 180.0
_G0 = 9.80665  # datasheet "g"


@dataclass(frozen=True)
class ImuSpec:
    gyro_noise_rad_s_rthz: float
    accel_noise_m_s2_rthz: float
    gyro_bias_rw_rad_s2_rthz: float
    accel_bias_rw_m_s3_rthz: float
    gyro_bias_sigma_rad_s: float = 0.0
    accel_bias_sigma_m_s2: float = 0.0
    name: str = "custom"

    @classmethod
    def bmi088(cls) -> ImuSpec:
        """Consumer MEMS (Bosch BMI088, datasheet BST-BMI088-DS001): gyro rate noise
        0.014 deg/s/sqrt(Hz), accel noise 175 ug/sqrt(Hz) (+-3 g). The datasheet gives no
        bias random walk; we use OpenVINS' defaults for this class (2e-5 rad/s^2/sqrt(Hz),
        3e-3 m/s^3/sqrt(Hz)) and turn-on biases of 0.5 deg/s and 20 mg (after calibration)."""
        return cls(
            0.014 * _DEG, 175e-6 * _G0, 2e-5, 3e-3, 0.5 * _DEG, 0.02 * _G0, name="BMI088-class"
        )

    @classmethod
    def adis16470(cls) -> ImuSpec:
        """Industrial MEMS (Analog Devices ADIS16470, datasheet Rev. C): angle random walk
        0.34 deg/sqrt(h) (= 0.34/60 deg/s/sqrt(Hz)), velocity random walk 0.037 m/s/sqrt(h)
        (= 0.037/60 m/s^2/sqrt(Hz)); in-run bias stability 8 deg/h and 13 ug, turned into
        random walks over a 100 s correlation time; turn-on biases 0.1 deg/s and 2 mg."""
        tau = 100.0
        return cls(
            (0.34 / 60.0) * _DEG,
            0.037 / 60.0,
            (8.0 / 3600.0) * _DEG / np.sqrt(tau),
            13e-6 * _G0 / np.sqrt(tau),
            0.1 * _DEG,
            2e-3 * _G0,
            name="ADIS16470-class",
        )

    @classmethod
    def ideal(cls) -> ImuSpec:
        return cls(0.0, 0.0, 0.0, 0.0, name="ideal")


@dataclass(frozen=True)
class ImuSeries:
    samples: list[ImuSample]
    t_s: np.ndarray
    gyro_bias: np.ndarray  # (N, 3) true bias at each sample
    accel_bias: np.ndarray


def synthesize_imu(
    trajectory: Trajectory,
    spec: ImuSpec,
    rate_hz: float,
    duration_s: float,
    rng: np.random.Generator,
    t0_s: float = 0.0,
) -> ImuSeries:
    """IMU samples at ``rate_hz`` from ``t0_s``, as an integrating IMU reports them.

    Each sample is the exact coning/sculling-compensated increment over the interval it
    closes, divided by ``dt``: ``gyro = Log(R_s^T R_e) / dt`` and
    ``accel = R_s^T ((v_e - v_s) / dt - g)`` (s, e: interval start and end), plus biases and
    white noise. Integrated with the rotation at the interval start (GTSAM's scheme), these
    reproduce the true rotation and velocity exactly; position to O(dt^3)."""
    if not (rate_hz > 0 and duration_s > 0):
        raise InputError("rate_hz and duration_s must be positive")
    dt = 1.0 / rate_hz
    n = int(round(duration_s * rate_hz))
    bg = rng.normal(0.0, spec.gyro_bias_sigma_rad_s, 3)
    ba = rng.normal(0.0, spec.accel_bias_sigma_m_s2, 3)
    samples, times, BG, BA = [], np.empty(n), np.empty((n, 3)), np.empty((n, 3))
    sg = spec.gyro_noise_rad_s_rthz / np.sqrt(dt)
    sa = spec.accel_noise_m_s2_rthz / np.sqrt(dt)
    prev = trajectory.state(t0_s)
    for k in range(n):
        t = t0_s + (k + 1) * dt
        cur = trajectory.state(t)
        bg = bg + spec.gyro_bias_rw_rad_s2_rthz * np.sqrt(dt) * rng.normal(size=3)
        ba = ba + spec.accel_bias_rw_m_s3_rthz * np.sqrt(dt) * rng.normal(size=3)
        gyro = so3_log(prev.R.T @ cur.R) / dt + bg + sg * rng.normal(size=3)
        acc = prev.R.T @ ((cur.v_m_s - prev.v_m_s) / dt - G_WORLD) + ba + sa * rng.normal(size=3)
        prev = cur
        samples.append(ImuSample(t, gyro, acc))
        times[k], BG[k], BA[k] = t, bg, ba
    return ImuSeries(samples, times, BG, BA)
