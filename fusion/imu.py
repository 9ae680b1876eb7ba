"""IMU preintegration set-up (GTSAM) from a :class:`lumenpose.sensors.imu.ImuSpec`.

GTSAM's covariances are continuous-time densities squared: gyroscope (rad/s)^2/Hz,
accelerometer (m/s^2)^2/Hz, bias random walks per second. ``MakeSharedU(9.81)``: z-up
world with gravity 9.81 m/s^2 along -z (docs/design.md).
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
from numba import njit

from lumenpose.sensors.imu import GRAVITY_M_S2, INSTANTANEOUS, ImuSpec

_FLOOR = 1e-12  # a perfect IMU still needs a positive-definite factor


def noise_densities(spec: ImuSpec, integration_sigma: float = 1e-5) -> np.ndarray:
    """``[gyro, accel, integration, bias_acc, bias_gyro]``: the IMU's covariance densities
    per axis (isotropic), floored - GTSAM's preintegration parameters and the EKF's compiled
    preintegration (:mod:`lumenpose.fusion.propagation`) both take these."""
    return np.array(
        [
            max(spec.gyro_noise_rad_s_rthz**2, _FLOOR),
            max(spec.accel_noise_m_s2_rthz**2, _FLOOR),
            integration_sigma**2,
            max(spec.accel_bias_rw_m_s3_rthz**2, _FLOOR),
            max(spec.gyro_bias_rw_rad_s2_rthz**2, _FLOOR),
        ]
    )


def preintegration_params(spec: ImuSpec, integration_sigma: float = 1e-5):
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(GRAVITY_M_S2)
    q_g, q_a, q_i, q_ba, q_bg = noise_densities(spec, integration_sigma)
    I3 = np.eye(3)
    p.setGyroscopeCovariance(q_g * I3)
    p.setAccelerometerCovariance(q_a * I3)
    p.setBiasOmegaCovariance(q_bg * I3)
    p.setBiasAccCovariance(q_ba * I3)
    p.setIntegrationCovariance(q_i * I3)
    return p


def bias_prior_sigmas(spec: ImuSpec) -> np.ndarray:
    """1-sigma of the turn-on bias in GTSAM's ConstantBias order ``[acc (3), gyro (3)]``."""
    return np.array(
        [max(spec.accel_bias_sigma_m_s2, 1e-6)] * 3 + [max(spec.gyro_bias_sigma_rad_s, 1e-7)] * 3
    )


# the cursor's state array (ImuCursor.s)
C_T, C_A, C_W, C_TREAL, C_INST, C_IMU_GAP, C_GAP_S, C_IN_GAP, C_GAPS = 0, 1, 4, 7, 8, 9, 10, 11, 12
C_INTERVAL, C_HAS_RATE, C_RA, C_RW, C_RWD, C_LAG_S, C_LAG_VAR = 13, 14, 15, 18, 21, 24, 26
C_SIZE = 28


class ImuCursor:
    """How far an estimator has integrated the IMU, and what it integrates next.

    A preintegration takes constant ``(accel, gyro)`` over each segment ``[t0, t1]``. What
    that constant is depends on what a sample means (``FusionConfig.imu_semantics``):

    - ``interval_average`` (an integrating IMU, our simulator): the sample at ``t_k`` is the
      average over ``(t_{k-1}, t_k]``, so every segment inside that interval takes sample
      ``k``'s value - the sample that *closes* the interval, not the one before it;
    - ``instantaneous`` (most real IMUs, ROS ``sensor_msgs/Imu``): the sample is the rate at
      ``t_k``; between samples the rate is linear, and a segment takes the mean of its
      end values (trapezoid), ``u(t) = u_{k-1} + (t - t_{k-1}) / (t_k - t_{k-1}) (u_k -
      u_{k-1})``.

    Either way an epoch inside an IMU interval needs the sample after it: the estimators
    make the epoch when that sample arrives (``closing``). Without one (an IMU gap, the end
    of the data) the newest value is held (``closing=None``), and the part more than
    ``imu_gap_s`` after the newest real sample is counted as a gap (:func:`gap_part_s`).

    ``accel, gyro``: the IMU's value at ``t_s`` (instantaneous) or the newest sample's
    (interval average); ``t_real_s`` the newest real sample's time, ``interval_s`` the
    interval it closed; ``gap_s`` the gap seconds since the last :meth:`take_gap`; ``gaps``
    the gaps entered so far. ``rate`` is ``(accel, gyro, d gyro / dt)`` at ``t_s`` as the
    integration took them (the interval's value; the interpolated value and its slope).
    """

    __slots__ = ("s",)

    def __init__(self, t_s: float, accel, gyro, t_real_s: float, instantaneous: bool = False,
                 imu_gap_s: float = 0.05, lag_s: tuple = (0.0, 0.0), state=None):  # fmt: skip
        if state is not None:
            self.s = state
            return
        s = self.s = np.zeros(C_SIZE)
        s[C_T], s[C_TREAL], s[C_INST], s[C_IMU_GAP] = t_s, t_real_s, instantaneous, imu_gap_s
        s[C_A : C_A + 3], s[C_W : C_W + 3] = accel, gyro
        s[C_INTERVAL] = math.nan
        s[C_LAG_S : C_LAG_S + 2] = lag_s

    def copy(self) -> ImuCursor:
        return ImuCursor(0.0, None, None, 0.0, state=self.s.copy())

    t_s = property(lambda self: float(self.s[C_T]))
    t_real_s = property(lambda self: float(self.s[C_TREAL]))
    accel = property(lambda self: self.s[C_A : C_A + 3].copy())
    gyro = property(lambda self: self.s[C_W : C_W + 3].copy())
    instantaneous = property(lambda self: bool(self.s[C_INST]))
    imu_gap_s = property(lambda self: float(self.s[C_IMU_GAP]))
    gap_s = property(lambda self: float(self.s[C_GAP_S]))
    in_gap = property(lambda self: bool(self.s[C_IN_GAP]))
    gaps = property(lambda self: int(self.s[C_GAPS]))
    interval_s = property(lambda self: float(self.s[C_INTERVAL]))
    lag_s = property(lambda self: (float(self.s[C_LAG_S]), float(self.s[C_LAG_S + 1])))
    lag_var = property(lambda self: (float(self.s[C_LAG_VAR]), float(self.s[C_LAG_VAR + 1])))

    @property
    def rate(self) -> tuple | None:
        s = self.s
        if not s[C_HAS_RATE]:
            return None
        return s[C_RA : C_RA + 3].copy(), s[C_RW : C_RW + 3].copy(), s[C_RWD : C_RWD + 3].copy()

    def segment_to(self, t1_s: float, closing=None) -> tuple[np.ndarray, np.ndarray, float]:
        """``(accel, gyro, dt)`` to integrate from ``t_s`` to ``t1_s > t_s``, and move
        there. ``closing``: the first sample at or after ``t1_s``, or None to hold."""
        if closing is None:
            return segment(self.s, t1_s, False, 0.0, _ZERO3, _ZERO3)
        return segment(self.s, t1_s, True, closing.t_s, closing.accel_m_s2, closing.gyro_rad_s)

    def take_lag(self) -> tuple[float, float]:
        """The lag's (gyro, accel) variances accumulated since the last call."""
        v = self.lag_var
        self.s[C_LAG_VAR : C_LAG_VAR + 2] = 0.0
        return v

    def take_gap(self) -> float:
        """The gap seconds accumulated since the last call."""
        g = float(self.s[C_GAP_S])
        self.s[C_GAP_S] = 0.0
        return g


_ZERO3 = np.zeros(3)


@njit(cache=True)
def segment(s, t1, has_closing, ct, ca, cw):
    """:meth:`ImuCursor.segment_to` on the state array ``s``: ``(accel, gyro, dt)`` from
    ``s[C_T]`` to ``t1``; the closing sample ``(ct, ca, cw)`` if ``has_closing``."""
    t0 = s[C_T]
    dt = t1 - t0
    g = max(0.0, t1 - max(t0, s[C_TREAL] + s[C_IMU_GAP]))  # gap_part_s
    if g > 0:
        if s[C_IN_GAP] == 0.0:
            s[C_GAPS] += 1.0
        s[C_IN_GAP] = 1.0
        s[C_GAP_S] += g
    if has_closing and (s[C_LAG_S] != 0.0 or s[C_LAG_S + 1] != 0.0):
        _add_lag(s, ct, ca, cw, dt)
    a0, w0 = s[C_A : C_A + 3].copy(), s[C_W : C_W + 3].copy()
    s[C_HAS_RATE] = 1.0
    s[C_RWD : C_RWD + 3] = 0.0
    if not has_closing:  # held: the rate is the held value
        a, w = a0, w0
    elif s[C_INST] == 0.0:  # the closing sample's value over its interval
        a, w = ca.copy(), cw.copy()
    else:  # linear between the samples: the rate at t1 interpolated, with its slope
        f = dt / (ct - t0)
        a1 = a0 + f * (ca - a0)
        w1 = w0 + f * (cw - w0)
        s[C_RWD : C_RWD + 3] = (cw - w0) / (ct - t0)
        a, w = _midpoint_segment(a0, w0, a1, w1, dt)
        s[C_A : C_A + 3], s[C_W : C_W + 3] = a1, w1
    if s[C_INST] == 0.0:  # the rate the integration took
        s[C_RA : C_RA + 3], s[C_RW : C_RW + 3] = a, w
    else:
        s[C_RA : C_RA + 3], s[C_RW : C_RW + 3] = s[C_A : C_A + 3], s[C_W : C_W + 3]
    s[C_T] = t1
    if has_closing and t1 >= ct:
        s[C_A : C_A + 3], s[C_W : C_W + 3] = ca, cw
        s[C_INTERVAL] = ct - s[C_TREAL]
        s[C_TREAL] = ct
        s[C_IN_GAP] = 0.0
    return a, w, dt


@njit(cache=True)
def segments_of(s, t, accel, gyro):
    """The segments ``[accel, gyro, dt]`` (k, 7) of the samples ``t (N,), accel, gyro (N,
    3)`` after the cursor ``s`` (each closing its own interval, :func:`segment`); a sample
    at or before the cursor's time makes none."""
    out = np.empty((t.shape[0], 7))
    m = 0
    for i in range(t.shape[0]):
        if t[i] > s[C_T]:
            a, w, dt = segment(s, t[i], True, t[i], accel[i], gyro[i])
            out[m, 0:3] = a
            out[m, 3:6] = w
            out[m, 6] = dt
            m += 1
    return out[:m]


@njit(cache=True)
def _add_lag(s, ct, ca, cw, dt):
    """The lag's variances over a segment of ``dt`` toward the closing sample: the rate of
    change ``u_dot`` (the slope to it) gives the error ``tau u_dot``, taken as white with
    that sigma per sample interval ``T``: density ``(tau |u_dot|)^2 T``, times ``dt``."""
    T = ct - s[C_TREAL]
    span = ct - s[C_T] if s[C_INST] != 0.0 else T
    if not (T > 0 and span > 0):
        return
    k = T * dt / (span * span)
    dw, da = cw - s[C_W : C_W + 3], ca - s[C_A : C_A + 3]
    tg, ta = s[C_LAG_S], s[C_LAG_S + 1]
    s[C_LAG_VAR] += k * tg * tg * (dw @ dw)
    s[C_LAG_VAR + 1] += k * ta * ta * (da @ da)


@njit(cache=True)
def _midpoint_segment(a0, w0, a1, w1, dt: float):
    """The constant ``(accel, gyro)`` that integrates like rates linear from ``(a0, w0)``
    to ``(a1, w1)`` over ``dt``, to O(dt^3), in GTSAM's scheme (each segment's force
    rotated by the attitude at its start). With ``phi(t) = w0 t + (w1 - w0) t^2 / (2 dt)``
    the rotation since the segment start:

        rotation (coning):  w = (w0 + w1) / 2 + (w0 x w1) dt / 12
        velocity (sculling): int R(t) f(t) dt = dt [(a0 + a1) / 2
            + dt (w0 x a0 / 2 + w0 x da / 3 + dw x a0 / 6 + dw x da / 8)] + O(dt^3),

    ``dw = w1 - w0``, ``da = a1 - a0``. Without the terms an instantaneous IMU at 100 Hz on
    a 200 deg/s flight carries ~0.2 m/s^2 of error. Compiled: a segment per IMU sample and
    per epoch, 2.5 us against numpy's 90 on 3-vectors."""
    dw, da = w1 - w0, a1 - a0
    w = 0.5 * (w0 + w1) + np.cross(w0, w1) * (dt / 12.0)
    scull = np.cross(w0, 0.5 * a0 + da / 3.0) + np.cross(dw, a0 / 6.0 + da / 8.0)
    return 0.5 * (a0 + a1) + dt * scull, w


def start_cursor(config, t_s: float, last=None) -> ImuCursor:
    """A cursor at ``t_s`` for ``config`` (a :class:`~lumenpose.fusion.config.FusionConfig`),
    holding the newest sample before it (``last``; None: zeros, as if at ``t_s``)."""
    a, w = (_ZERO3, _ZERO3) if last is None else (last.accel_m_s2, last.gyro_rad_s)
    t_real = t_s if last is None else last.t_s
    inst = config.imu_semantics == INSTANTANEOUS
    lag = (config.imu_lag_gyro_s, config.imu_lag_accel_s)
    return ImuCursor(t_s, a, w, t_real, inst, config.imu_gap_s, lag_s=lag)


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


def lag_covariance(lag_var: tuple, dt: float) -> np.ndarray:
    """The process noise of a filtered IMU's lag over an interval ``dt``, in the
    preintegration's order ``[theta, p, v, b_acc, b_gyro]`` (15x15). A low-pass filter
    delays its output by ``tau`` (:func:`lumenpose.sensors.imu.butterworth2_delay_s`), so a
    sample is wrong by ``tau u_dot`` to first order: nothing under hover, ~1 m/s^2 when a
    hand swings the IMU (jerk ~100 m/s^3, ``tau`` = 7.5 ms at 30 Hz), far above the noise
    density the IMU shows at rest. The optical-IMU time offset takes the delay common to
    all samples; this is the error left around it. White with ``(tau |u_dot|)^2 T`` density
    (``T`` the sample interval), ``lag_var = (v_g, v_a)`` its integral over the interval
    (:meth:`ImuCursor.take_lag`): ``v_g I`` on the rotation, ``v_a I`` on the velocity,
    ``v_a dt^2 / 3 I`` on the position. Isotropic: the same in the body and the world
    frame (the EKF adds it to ``Q``, the smoothers to the IMU factor's covariance)."""
    vg, va = lag_var
    return np.diag(np.repeat([vg, va * dt * dt / 3.0, va, 0.0, 0.0], 3))


def scale_error_covariance(pim, gyro_scale_sigma: float, accel_scale_sigma: float) -> np.ndarray:
    """:func:`scale_error_covariance_of` a GTSAM PIM (the smoothers')."""
    dth = float(np.linalg.norm(gtsam.Rot3.Logmap(pim.deltaRij())))
    dv = float(np.linalg.norm(pim.deltaVij()))
    return scale_error_covariance_of(dth, dv, pim.deltaTij(), gyro_scale_sigma, accel_scale_sigma)


def scale_error_covariance_of(
    dtheta_rad: float, dv_m_s: float, dt_s: float, gyro_scale_sigma: float,
    accel_scale_sigma: float,
) -> np.ndarray:  # fmt: skip
    """Process noise of the IMU's unmodelled scale-factor and misalignment errors over a
    preintegration of rotation ``|dtheta|``, integrated specific force ``|dv|`` and length
    ``dt``, in its order ``[theta, p, v, b_acc, b_gyro]`` (15x15): an error of relative
    sigma ``s`` on each sensed increment, ``s^2 |dtheta|^2 I`` on the rotation and
    ``s^2 |dv|^2 I`` on the velocity, ``dt^2 / 3`` of that on the position. A datasheet's
    0.3 % gyro scale error on a 200 deg/s flight is ~10 mrad/s that no bias random walk
    follows; white over an epoch (ms between optical updates) it is bounded, and isotropic
    (the same in the body and the world frame)."""
    Q = np.zeros((15, 15))
    if gyro_scale_sigma <= 0 and accel_scale_sigma <= 0:
        return Q
    Q[0:3, 0:3] = (gyro_scale_sigma * dtheta_rad) ** 2 * np.eye(3)
    qv = (accel_scale_sigma * dv_m_s) ** 2
    Q[3:6, 3:6] = qv * dt_s * dt_s / 3.0 * np.eye(3)
    Q[6:9, 6:9] = qv * np.eye(3)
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
    do the smoothers' IMU factors (``lumenpose.fusion.factors.Factors.imu``).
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
