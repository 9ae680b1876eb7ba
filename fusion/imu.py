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
    (:func:`factor_transition`, tested) at a fifth of the cost - except that the built-in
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


# -- the EKF's PIM, optionally fed lazily with its mean mirrored at IMU rate ------------------
class Preintegration:
    """GTSAM's ``PreintegratedCombinedMeasurements`` from an epoch state (``reset``), with
    the state at the newest IMU time as a matrix (:meth:`predict_matrix`).

    ``mirror=False``: samples go straight into the PIM and ``predict_matrix`` is GTSAM's
    ``predict``. ``mirror=True`` (a live node, which wants that state after every sample):
    per sample only a queue append and a compiled mirror of the PIM's mean - GTSAM's
    ``TangentPreintegration`` update of ``[theta, p, v]`` (Forster et al. 2017, eq. 38,
    on the tangent space as GTSAM 4.3 does it; tested equal), :func:`_tangent_step` - so
    the state costs no GTSAM call. The PIM (mean, covariance, bias Jacobians) integrates
    the queue, in the same order and so to the same numbers, when something asks for it
    (:attr:`pim`: an epoch, a replay). Live, after a 1 ms sleep each GTSAM call costs ~10x
    its hot time in cache misses; the queue at the epoch runs hot. Offline the mirror is
    only extra work (~10 % of the EKF's time), hence the option."""

    _FLUSH_AT = 256  # queued samples: a long optical blackout stays bounded

    def __init__(
        self, params, nav: gtsam.NavState, bias: gtsam.imuBias.ConstantBias, mirror: bool = False
    ):
        self._pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
        self.mirror = mirror
        if not mirror:  # the PIM's own method: nothing in between
            self.integrate = self._pim.integrateMeasurement
        self._queue = np.empty((self._FLUSH_AT, 7))  # rows [accel, gyro, dt], in order
        self._n = 0  # queued rows
        self._mean = np.zeros(10)  # theta (3), p (3), v (3), delta t (s)
        self._gravity = np.asarray(params.n_gravity, float)
        self._M = np.empty((5, 5))  # the prediction, as NavState.matrix()
        self._M_fresh = False  # _M is the prediction for the current mean
        self.reset(nav, bias)

    def reset(self, nav: gtsam.NavState, bias: gtsam.imuBias.ConstantBias) -> None:
        """Empty, from the epoch state ``nav`` with bias ``bias`` (the PIM's bias hat)."""
        self._pim.resetIntegrationAndSetBias(bias)
        self._nav, self._bias = nav, bias
        if self.mirror:
            self._n = 0
            self._M_fresh = False
            self._mean[:] = 0.0
            self._bias_v = bias.vector()  # [acc, gyro]
            self._nav_M = nav.matrix()

    def integrate(self, accel_m_s2: np.ndarray, gyro_rad_s: np.ndarray, dt_s: float) -> None:
        """One IMU sample (``mirror=False``: this is ``pim.integrateMeasurement``)."""
        _queue_step(self._mean, self._queue, self._n, accel_m_s2, gyro_rad_s, dt_s, self._bias_v)
        self._M_fresh = False
        self._n += 1
        if self._n == self._FLUSH_AT:
            self._flush()

    def integrate_values(self, v: tuple, dt_s: float) -> bool:
        """One IMU sample as the wire's floats ``v = (t_s, gyro (3), accel (3))`` (mirror
        only), and the prediction after it (:meth:`predict_matrix`), in one compiled call:
        the live node's path. False (nothing done) if a value is not finite."""
        if not self.mirror:
            raise ValueError("integrate_values needs the mirror (mirror=True)")
        if not _queue_step_values(
            self._mean, self._queue, self._n, *v, dt_s, self._bias_v, self._nav_M,
            self._gravity, self._M,
        ):  # fmt: skip
            return False
        self._M_fresh = True
        self._n += 1
        if self._n == self._FLUSH_AT:
            self._flush()
        return True

    @property
    def pim(self):
        """The GTSAM PIM with every sample integrated."""
        if self._n:
            self._flush()
        return self._pim

    @property
    def delta_t_s(self) -> float:
        return self._mean[9] if self.mirror else self._pim.deltaTij()

    def predict_matrix(self) -> np.ndarray:
        """``pim.predict(nav, bias).matrix()`` for the reset's ``nav`` and ``bias``; with
        the mirror, computed by it into a 5x5 buffer that the next call overwrites."""
        if not self.mirror:
            return self._pim.predict(self._nav, self._bias).matrix()
        if not self._M_fresh:
            _tangent_predict(self._mean, self._nav_M, self._gravity, self._M)
            self._M_fresh = True
        return self._M

    def _flush(self) -> None:
        integrate = self._pim.integrateMeasurement
        for row in self._queue[: self._n]:
            integrate(row[0:3], row[3:6], row[6])
        self._n = 0


@njit(cache=True)
def _exp_so3(x, y, z, R):
    """Rodrigues: ``R = Exp([x, y, z])`` (3x3, in place)."""
    t2 = x * x + y * y + z * z
    if t2 < 1e-8:  # series to theta^4: below 1e-16 relative
        s = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        c = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
    else:
        t = np.sqrt(t2)
        s = np.sin(t) / t
        c = (1.0 - np.cos(t)) / t2
    R[0, 0] = 1.0 - c * (y * y + z * z)
    R[0, 1] = c * x * y - s * z
    R[0, 2] = c * x * z + s * y
    R[1, 0] = c * x * y + s * z
    R[1, 1] = 1.0 - c * (x * x + z * z)
    R[1, 2] = c * y * z - s * x
    R[2, 0] = c * x * z - s * y
    R[2, 1] = c * y * z + s * x
    R[2, 2] = 1.0 - c * (x * x + y * y)


@njit(cache=True)
def _tangent_step(m, ax, ay, az, gx, gy, gz, dt, bias):
    """One sample (accelerometer ``a``, gyro ``g``) into the preintegrated mean ``m =
    [theta, p, v, dt_ij]`` (GTSAM's ``TangentPreintegration::UpdatePreintegrated``): with
    ``a, w`` bias-corrected, ``R = Exp(theta)``,

        theta += Jr(theta)^-1 w dt,   p += v dt + R a dt^2 / 2,   v += R a dt,

    ``Jr^-1 = I + W/2 + (1/t^2 - (1 + cos t) / (2 t sin t)) W^2``, ``W = [theta]x``."""
    R = np.empty((3, 3))
    tx, ty, tz = m[0], m[1], m[2]
    _exp_so3(tx, ty, tz, R)
    a0, a1, a2 = ax - bias[0], ay - bias[1], az - bias[2]
    w0, w1, w2 = (gx - bias[3]) * dt, (gy - bias[4]) * dt, (gz - bias[5]) * dt
    h = 0.5 * dt * dt
    for i in range(3):
        an = R[i, 0] * a0 + R[i, 1] * a1 + R[i, 2] * a2
        m[3 + i] += m[6 + i] * dt + an * h
        m[6 + i] += an * dt
    t2 = tx * tx + ty * ty + tz * tz
    if t2 < 1e-6:  # series to theta^4
        d = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0
    else:
        t = np.sqrt(t2)
        d = 1.0 / t2 - (1.0 + np.cos(t)) / (2.0 * t * np.sin(t))
    # W w and W (W w) with W = [theta]x
    c0, c1, c2 = ty * w2 - tz * w1, tz * w0 - tx * w2, tx * w1 - ty * w0
    e0, e1, e2 = ty * c2 - tz * c1, tz * c0 - tx * c2, tx * c1 - ty * c0
    m[0] = tx + w0 + 0.5 * c0 + d * e0
    m[1] = ty + w1 + 0.5 * c1 + d * e1
    m[2] = tz + w2 + 0.5 * c2 + d * e2
    m[9] += dt


@njit(cache=True)
def _tangent_predict(m, N, g, out):
    """``NavState.matrix()`` of GTSAM's ``predict`` from the epoch state ``N`` (its matrix)
    with zero bias increment: ``R_j = R_i Exp(theta)``, ``p_j = p_i + R_i p + v_i T + g T^2
    / 2``, ``v_j = v_i + R_i v + g T`` (``T = dt_ij``)."""
    E = np.empty((3, 3))
    _exp_so3(m[0], m[1], m[2], E)
    T = m[9]
    for i in range(3):
        for j in range(3):
            out[i, j] = N[i, 0] * E[0, j] + N[i, 1] * E[1, j] + N[i, 2] * E[2, j]
        out[i, 3] = (
            N[i, 3]
            + N[i, 0] * m[3]
            + N[i, 1] * m[4]
            + N[i, 2] * m[5]
            + N[i, 4] * T
            + 0.5 * g[i] * T * T
        )
        out[i, 4] = N[i, 4] + N[i, 0] * m[6] + N[i, 1] * m[7] + N[i, 2] * m[8] + g[i] * T
    out[3:5, :] = 0.0
    out[3, 3] = out[4, 4] = 1.0


@njit(cache=True)
def _queue_row_step(m, q, n, ax, ay, az, gx, gy, gz, dt, bias):
    """Row ``n`` of the queue ``[accel, gyro, dt]``, then the mean's step."""
    q[n, 0], q[n, 1], q[n, 2] = ax, ay, az
    q[n, 3], q[n, 4], q[n, 5] = gx, gy, gz
    q[n, 6] = dt
    _tangent_step(m, ax, ay, az, gx, gy, gz, dt, bias)


@njit(cache=True)
def _queue_step(m, q, n, acc, gyro, dt, bias):
    """:func:`_queue_row_step` from arrays."""
    _queue_row_step(m, q, n, acc[0], acc[1], acc[2], gyro[0], gyro[1], gyro[2], dt, bias)


@njit(cache=True)
def _queue_step_values(m, q, n, t, gx, gy, gz, ax, ay, az, dt, bias, N, g, out):
    """:func:`_queue_row_step` from the wire's floats, then :func:`_tangent_predict` into
    ``out``; False (nothing written) if a value is not finite."""
    for x in (t, gx, gy, gz, ax, ay, az):
        if not np.isfinite(x):
            return False
    _queue_row_step(m, q, n, ax, ay, az, gx, gy, gz, dt, bias)
    _tangent_predict(m, N, g, out)
    return True
