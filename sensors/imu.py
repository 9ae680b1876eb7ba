"""IMU specification and synthesis (simulation side).

Continuous-time noise model (the Kalibr / GTSAM convention):
- white noise densities ``gyro_noise_rad_s_rthz`` (rad/s/sqrt(Hz)) and
  ``accel_noise_m_s2_rthz`` (m/s^2/sqrt(Hz)); a sample averaged over ``dt`` has
  standard deviation ``density / sqrt(dt)``;
- bias random walks ``gyro_bias_rw_rad_s2_rthz`` (rad/s^2/sqrt(Hz)) and
  ``accel_bias_rw_m_s3_rthz`` (m/s^3/sqrt(Hz)): ``b += rw * sqrt(dt) * N(0, 1)``;
- turn-on bias 1-sigma ``gyro_bias_sigma_rad_s``, ``accel_bias_sigma_m_s2``.

Specific force: ``f = R^T (a_world - g)`` with ``g = (0, 0, -9.81)`` m/s^2 (docs/design.md), so an
IMU at rest reads +9.81 on its up axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .errors import InputError
from .frames import so3_log
from .records import ImuSample
from .trajectory import Trajectory

INTERVAL_AVERAGE = "interval_average"  # a sample is the mean over the interval it closes
INSTANTANEOUS = "instantaneous"  # a sample is the rate at its time
IMU_SEMANTICS = (INTERVAL_AVERAGE, INSTANTANEOUS)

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
    # measurement ranges: a sample beyond them is no measurement (clipped, or corrupt) and
    # is refused; defaults of a consumer MEMS part (+-2000 deg/s, +-24 g)
    gyro_range_rad_s: float = 2000.0 * _DEG
    accel_range_m_s2: float = 24.0 * _G0

    def in_range(self, gyro_rad_s, accel_m_s2) -> bool:
        """Every axis of a (finite) sample within the measurement ranges."""
        # on Python floats: a node checks every sample, and numpy's reductions on 3-vectors
        # cost ~10x this
        g, a = np.asarray(gyro_rad_s).tolist(), np.asarray(accel_m_s2).tolist()
        return max(map(abs, g)) <= self.gyro_range_rad_s and (
            max(map(abs, a)) <= self.accel_range_m_s2
        )

    def in_range_rows(self, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray) -> np.ndarray:
        """:meth:`in_range` of each row of ``(N, 3)`` arrays at once (a batch, a log)."""
        g = np.abs(gyro_rad_s).max(axis=1) <= self.gyro_range_rad_s
        return g & (np.abs(accel_m_s2).max(axis=1) <= self.accel_range_m_s2)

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
class ImuErrors:
    """Sensor errors beyond white noise and bias random walk, as a datasheet lists them.

    - ``noise_factor``: the white noise and the bias random walk this many times the
      spec's (a datasheet's figures are typical, for a part at rest on a bench: a mounted
      one's are often 3-10x);

    - vibration (rotors, motors): a sinusoid of ``vibration_hz`` on every axis (phases drawn
      per axis), ``vibration_accel_m_s2`` / ``vibration_gyro_rad_s`` amplitude - a real
      motion of micrometre amplitude, which an IMU samples (and aliases) as it is;
    - bias instability: a first-order Gauss-Markov bias of 1-sigma ``bias_instability_*``
      and correlation time ``bias_instability_tau_s``, on top of the random walk;
    - ``scale_factor`` (relative, 1-sigma per axis) and ``misalignment_rad`` (1-sigma per
      off-diagonal entry): the sensed vector is ``(I + S + M) u``, drawn once per run;
    - a firmware's low-pass filter (the Crazyflie's ``lpf2p``: a 2nd-order Butterworth of
      cutoff ``lowpass_gyro_hz`` / ``lowpass_accel_hz``, 0: none) run on instantaneous
      samples at ``lowpass_rate_hz``, then decimated to the output rate: the output lags
      the motion by the filter's group delay (:func:`butterworth2_delay_s`).
    None of these but the filter's lag (``FusionConfig.imu_lag_*``) is in the estimators'
    model."""

    noise_factor: float = 1.0
    vibration_hz: float = 0.0
    vibration_accel_m_s2: float = 0.0
    vibration_gyro_rad_s: float = 0.0
    bias_instability_gyro_rad_s: float = 0.0
    bias_instability_accel_m_s2: float = 0.0
    bias_instability_tau_s: float = 30.0
    scale_factor: float = 0.0
    misalignment_rad: float = 0.0
    lowpass_gyro_hz: float = 0.0
    lowpass_accel_hz: float = 0.0
    lowpass_rate_hz: float = 1000.0

    def __post_init__(self):
        if not (math.isfinite(self.noise_factor) and self.noise_factor > 0):
            raise InputError(f"noise_factor must be a positive number, got {self.noise_factor!r}")

    @property
    def filtered(self) -> bool:
        return self.lowpass_gyro_hz > 0 or self.lowpass_accel_hz > 0

    @property
    def lag_s(self) -> tuple[float, float]:
        """The filters' (gyro, accelerometer) group delays (:func:`butterworth2_delay_s`)."""
        return butterworth2_delay_s(self.lowpass_gyro_hz), butterworth2_delay_s(
            self.lowpass_accel_hz
        )


def butterworth2_delay_s(cutoff_hz: float) -> float:
    """The low-frequency group delay of a 2nd-order Butterworth low-pass of cutoff
    ``f_c``: ``H(s) = w_c^2 / (s^2 + sqrt(2) w_c s + w_c^2)``, ``tau = sqrt(2) / w_c``
    (``w_c = 2 pi f_c``): 7.50 ms at 30 Hz, 2.81 ms at 80 Hz. 0 for no filter."""
    return 0.0 if cutoff_hz <= 0 else math.sqrt(2.0) / (2.0 * math.pi * cutoff_hz)


def undelay(
    t_s: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    gyro_delay_s: float,
    accel_delay_s: float,
    max_step_s: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A filtered IMU's samples ``(t, gyro, accel)`` (N,), (N, 3), (N, 3) moved back to the
    motion they show: a filter of group delay ``tau`` outputs at ``t`` the motion of
    ``t - tau`` (to first order), so the sample is restamped ``t - tau_g`` and its
    accelerometer taken from ``t - tau_g + tau_a``, interpolated linearly between the two
    samples around it (the gyro and the accelerometer are sampled together, their filters
    differ). Where the next sample is more than ``max_step_s`` away (a gap, the end) the
    sample's own accelerometer is kept. The error left (the filter's departure from a pure
    delay, the interpolation) is :func:`lumenpose.fusion.imu.lag_covariance`'s to cover."""
    t = np.asarray(t_s, float)
    gyro, accel = np.asarray(gyro, float), np.asarray(accel, float)
    shift = accel_delay_s - gyro_delay_s
    out = accel.copy()
    if len(t) > 1 and shift != 0.0:
        k = np.searchsorted(t, t + shift, side="right") - 1  # the sample at or before
        k = np.clip(k, 0, len(t) - 2)
        f = (t + shift - t[k]) / (t[k + 1] - t[k])
        ok = (t[k + 1] - t[k] <= max_step_s) & (f >= 0.0) & (f <= 1.0)
        mix = accel[k] + f[:, None] * (accel[k + 1] - accel[k])
        out[ok] = mix[ok]
    return t - gyro_delay_s, gyro, out


def _lowpass(series: ImuSeries, errors: ImuErrors, rate_hz: float) -> ImuSeries:
    """``series`` (at ``errors.lowpass_rate_hz``) through the filters, each started at
    its steady state on the first sample, decimated to ``rate_hz``."""
    from scipy.signal import butter, lfilter, lfilter_zi

    fs = errors.lowpass_rate_hz
    step = int(round(fs / rate_hz))
    if step < 1 or abs(step * rate_hz - fs) > 1e-6 * fs:
        raise InputError(f"lowpass_rate_hz {fs:g} must be a multiple of rate_hz {rate_hz:g}")
    gyro = np.array([s.gyro_rad_s for s in series.samples])
    acc = np.array([s.accel_m_s2 for s in series.samples])

    def filt(u: np.ndarray, cutoff_hz: float) -> np.ndarray:
        if cutoff_hz <= 0:
            return u
        if not cutoff_hz < fs / 2:
            raise InputError(f"lowpass cutoff {cutoff_hz:g} Hz must be below {fs / 2:g} Hz")
        b, a = butter(2, cutoff_hz, fs=fs)
        zi = lfilter_zi(b, a)[:, None] * u[0]
        return lfilter(b, a, u, axis=0, zi=zi)[0]

    gyro, acc = filt(gyro, errors.lowpass_gyro_hz), filt(acc, errors.lowpass_accel_hz)
    keep = np.arange(step - 1, len(series.samples), step)
    samples = [ImuSample(series.t_s[k], gyro[k], acc[k]) for k in keep]
    return ImuSeries(samples, series.t_s[keep], series.gyro_bias[keep], series.accel_bias[keep])


@dataclass(frozen=True)
class ImuSeries:
    samples: list[ImuSample]
    t_s: np.ndarray
    gyro_bias: np.ndarray  # (N, 3) true bias at each sample
    accel_bias: np.ndarray


def _sensitivity(errors: ImuErrors, rng: np.random.Generator) -> np.ndarray:
    off = rng.normal(0.0, errors.misalignment_rad, (3, 3)) * (1.0 - np.eye(3))
    return np.eye(3) + np.diag(rng.normal(0.0, errors.scale_factor, 3)) + off


def _vibration(errors: ImuErrors, phases: np.ndarray, t0: float, t1: float, average: bool):
    """Vibration ``(accel, gyro)`` at ``t1`` (instantaneous) or averaged over [t0, t1]."""
    if errors.vibration_hz <= 0:
        return 0.0, 0.0
    w = 2 * np.pi * errors.vibration_hz
    if average:
        u = (np.cos(w * t0 + phases) - np.cos(w * t1 + phases)) / (w * (t1 - t0))
    else:
        u = np.sin(w * t1 + phases)
    return errors.vibration_accel_m_s2 * u[0], errors.vibration_gyro_rad_s * u[1]


def synthesize_imu(
    trajectory: Trajectory,
    spec: ImuSpec,
    rate_hz: float,
    duration_s: float,
    rng: np.random.Generator,
    t0_s: float = 0.0,
    semantics: str = INTERVAL_AVERAGE,
    errors: ImuErrors | None = None,
) -> ImuSeries:
    """IMU samples at ``rate_hz`` from ``t0_s``.

    ``interval_average`` (an integrating IMU): each sample is the exact coning/sculling-
    compensated increment over the interval it closes, divided by ``dt``: ``gyro =
    Log(R_s^T R_e) / dt`` and ``accel = R_s^T ((v_e - v_s) / dt - g)`` (s, e: interval
    start and end). Integrated with the rotation at the interval start (GTSAM's scheme),
    these reproduce the true rotation and velocity exactly; position to O(dt^3).
    ``instantaneous`` (what most IMUs and ROS ``sensor_msgs/Imu`` deliver): the body rate
    and ``R^T (a - g)`` at the sample's time. Then biases, white noise and ``errors``;
    with a low-pass filter (``errors.filtered``) the samples are made instantaneous at
    ``errors.lowpass_rate_hz`` (``spec``'s noise density there), filtered and decimated
    (``semantics`` must then be instantaneous: a filtered sample is no interval average)."""
    if not (rate_hz > 0 and duration_s > 0):
        raise InputError("rate_hz and duration_s must be positive")
    if semantics not in IMU_SEMANTICS:
        raise InputError(f"semantics must be one of {IMU_SEMANTICS}, got {semantics!r}")
    if errors is not None and errors.filtered:
        if semantics != INSTANTANEOUS:
            raise InputError("a low-pass filtered IMU gives instantaneous samples")
        raw = replace(errors, lowpass_gyro_hz=0.0, lowpass_accel_hz=0.0)
        fine = synthesize_imu(trajectory, spec, errors.lowpass_rate_hz, duration_s, rng,
                              t0_s, INSTANTANEOUS, raw)  # fmt: skip
        return _lowpass(fine, errors, rate_hz)
    average = semantics == INTERVAL_AVERAGE
    dt = 1.0 / rate_hz
    n = int(round(duration_s * rate_hz))
    bg = rng.normal(0.0, spec.gyro_bias_sigma_rad_s, 3)
    ba = rng.normal(0.0, spec.accel_bias_sigma_m_s2, 3)
    # the errors draw from their own stream (spawned: rng's own draws stay as they were)
    erng = rng.spawn(1)[0]
    errors = errors or ImuErrors()
    Sg, Sa = _sensitivity(errors, erng), _sensitivity(errors, erng)
    phases = erng.uniform(0.0, 2 * np.pi, (2, 3))
    decay = np.exp(-dt / errors.bias_instability_tau_s)
    gm_g, gm_a = np.zeros(3), np.zeros(3)
    gm_step = np.sqrt(1.0 - decay**2)
    unstable = errors.bias_instability_gyro_rad_s > 0 or errors.bias_instability_accel_m_s2 > 0
    samples, times, BG, BA = [], np.empty(n), np.empty((n, 3)), np.empty((n, 3))
    k = errors.noise_factor
    sg = k * spec.gyro_noise_rad_s_rthz / np.sqrt(dt)
    sa = k * spec.accel_noise_m_s2_rthz / np.sqrt(dt)
    rw_g = k * spec.gyro_bias_rw_rad_s2_rthz * np.sqrt(dt)
    rw_a = k * spec.accel_bias_rw_m_s3_rthz * np.sqrt(dt)
    prev = trajectory.state(t0_s)
    for k in range(n):
        t = t0_s + (k + 1) * dt
        cur = trajectory.state(t)
        bg = bg + rw_g * rng.normal(size=3)
        ba = ba + rw_a * rng.normal(size=3)
        if unstable:
            e = gm_step * erng.normal(size=6)
            gm_g = decay * gm_g + errors.bias_instability_gyro_rad_s * e[:3]
            gm_a = decay * gm_a + errors.bias_instability_accel_m_s2 * e[3:]
        if average:
            w = so3_log(prev.R.T @ cur.R) / dt
            f = prev.R.T @ ((cur.v_m_s - prev.v_m_s) / dt - G_WORLD)
        else:
            w = cur.omega_body_rad_s
            f = cur.R.T @ (cur.a_m_s2 - G_WORLD)
        va, vg = _vibration(errors, phases, t - dt, t, average)
        gyro = Sg @ (w + vg) + bg + gm_g + sg * rng.normal(size=3)
        acc = Sa @ (f + va) + ba + gm_a + sa * rng.normal(size=3)
        prev = cur
        samples.append(ImuSample(t, gyro, acc))
        times[k], BG[k], BA[k] = t, bg + gm_g, ba + gm_a
    return ImuSeries(samples, times, BG, BA)
