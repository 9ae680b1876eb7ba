"""IMU propagation between epochs, compiled: the EKF's preintegration and its transition.

The EKF integrates every IMU segment here instead of in a GTSAM
``PreintegratedCombinedMeasurements`` (whose Python call alone costs more than the whole
segment does compiled); the smoothers keep GTSAM's, and the tests hold the two to each
other (:mod:`tests.unit.test_propagation`: the mean to 1e-15, the covariance to 1e-12
relative, the transition to :func:`lumenpose.fusion.imu.epoch_transition`).

Preintegration (Forster et al., "On-Manifold Preintegration for Real-Time Visual-Inertial
Odometry", IEEE T-RO 33(1), 2017, doi:10.1109/TRO.2016.2597321; in GTSAM's tangent form,
``TangentPreintegration``). With bias-corrected ``f = a - b_a``, ``w = omega - b_g``
constant over a segment ``dt`` and ``zeta = [theta, p, v]`` (``Delta R = Exp(theta)``):

    theta+ = theta + J_r(theta)^-1 w dt
    p+     = p + v dt + Exp(theta) f dt^2 / 2
    v+     = v + Exp(theta) f dt

with its Jacobians ``A = d zeta+ / d zeta``, ``B = d zeta+ / d f``, ``C = d zeta+ / d w``,
the bias Jacobians ``H_b <- A H_b - [B, C]`` (Forster Eq. 44's first-order correction),
and the 15 x 15 covariance of ``[zeta, b]``

    Sigma <- F Sigma F^T + G,   F = [[A, B, C], [0, I]],
    G = blocks ``C Q_g C^T / dt``, ``B Q_a B^T / dt`` (+ ``Q_int dt`` on p), ``Q_bias dt``.

Epoch transition (the EKF's error state ``[dtheta, dp (body), dv (world), db_a, db_g]``,
the bias reset to the estimate at every epoch so that the correction is zero). From
``x_i = (R, p, v)`` over ``T``:

    R_j = R Delta R,   p_j = p + v T + g T^2 / 2 + R Delta p,   v_j = v + g T + R Delta v

    dtheta_j = Delta R^T dtheta_i + J_r(theta) H_theta,g db_g
    dp_j     = Delta R^T (dp_i - [Delta p]x dtheta_i + H_p db) + T R_j^T dv_i
    dv_j     = dv_i - R [Delta v]x dtheta_i + R H_v db

``Q = D Sigma D^T`` with ``D = diag(J_r(theta), Delta R^T, R, -I, -I)``: the preintegration
noise in the error state's coordinates (GTSAM's ``residualCovariance`` with its velocity
rows in the world frame; its bias block is the negated state of the preintegration).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .imu import C_GAP_S, segment

#: the preintegration buffer (float64): time, zeta, bias Jacobians, covariance, bias
DT, ZETA, H_BA, H_BG, COV, BIAS, SIZE = 0, 1, 10, 37, 64, 289, 295


def new_buffer(bias: np.ndarray) -> np.ndarray:
    """An empty preintegration at ``bias`` (``[b_a, b_g]``, GTSAM's ConstantBias order)."""
    buf = np.zeros(SIZE)
    buf[BIAS : BIAS + 6] = bias
    return buf


@njit(cache=True, inline="always")
def _skew(v, out):
    out[0, 0] = 0.0
    out[0, 1] = -v[2]
    out[0, 2] = v[1]
    out[1, 0] = v[2]
    out[1, 1] = 0.0
    out[1, 2] = -v[0]
    out[2, 0] = -v[1]
    out[2, 1] = v[0]
    out[2, 2] = 0.0


@njit(cache=True, inline="always")
def _mm3(A, B, out):
    """``out = A B`` (3 x 3, written out: numba's ``@`` calls BLAS, slower at this size)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit(cache=True, inline="always")
def _mv3(A, x, out):
    for i in range(3):
        out[i] = A[i, 0] * x[0] + A[i, 1] * x[1] + A[i, 2] * x[2]


@njit(cache=True)
def _so3_coefficients(t2):
    """``(s, a, b, c2, da / t, db / t)`` at ``t^2 = |theta|^2``: ``Exp = I + s W + a W^2``,
    ``J_r = I - a W + b W^2``, ``J_r^-1 = I + W / 2 + c2 W^2`` (``W = [theta]x``,
    ``s = sin t / t``, ``a = (1 - cos t) / t^2``, ``b = (t - sin t) / t^3``,
    ``c2 = 1 / t^2 - (1 + cos t) / (2 t sin t)``) and ``a``'s and ``b``'s derivatives by
    ``t``, over ``t``; series below ``t = 0.01``."""
    if t2 < 1e-4:
        s = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        a = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
        b = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
        c2 = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0
        da_t = -1.0 / 12.0 + t2 / 180.0
        db_t = -1.0 / 60.0 + t2 / 1260.0
    else:
        t = math.sqrt(t2)
        st, ct = math.sin(t), math.cos(t)
        s = st / t
        a = (1.0 - ct) / t2
        b = (t - st) / (t2 * t)
        c2 = 1.0 / t2 - (1.0 + ct) / (2.0 * t * st)
        da_t = (t * st - 2.0 * (1.0 - ct)) / (t2 * t2)
        db_t = (1.0 - ct) / (t2 * t2) - 3.0 * (t - st) / (t2 * t2 * t)
    return s, a, b, c2, da_t, db_t


@njit(cache=True)
def so3_functions(theta):
    """``(Exp(theta), J_r(theta), J_r(theta)^-1)`` (:func:`_so3_coefficients`)."""
    t2 = theta[0] * theta[0] + theta[1] * theta[1] + theta[2] * theta[2]
    s, a, b, c2, _, _ = _so3_coefficients(t2)
    W = np.empty((3, 3))
    _skew(theta, W)
    W2 = np.empty((3, 3))
    _mm3(W, W, W2)
    Rot = np.empty((3, 3))
    Jr = np.empty((3, 3))
    Jri = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            e = 1.0 if i == j else 0.0
            Rot[i, j] = e + s * W[i, j] + a * W2[i, j]
            Jr[i, j] = e - a * W[i, j] + b * W2[i, j]
            Jri[i, j] = e + 0.5 * W[i, j] + c2 * W2[i, j]
    return Rot, Jr, Jri


@njit(cache=True)
def d_jr_times(theta, v):
    """``d (J_r(theta) v) / d theta`` (3 x 3) at fixed ``v``:
    ``a [v]x + b ((theta.v) I + theta v^T - 2 v theta^T) - W v (da/dt) theta^T / t
    + W^2 v (db/dt) theta^T / t``."""
    t2 = theta[0] * theta[0] + theta[1] * theta[1] + theta[2] * theta[2]
    _, a, b, _, da_t, db_t = _so3_coefficients(t2)
    W = np.empty((3, 3))
    _skew(theta, W)
    Wv = np.empty(3)
    _mv3(W, v, Wv)
    WWv = np.empty(3)
    _mv3(W, Wv, WWv)
    tv = theta[0] * v[0] + theta[1] * v[1] + theta[2] * v[2]
    out = np.empty((3, 3))
    _skew(v, out)
    for i in range(3):
        for j in range(3):
            d = tv if i == j else 0.0
            out[i, j] = (a * out[i, j] + b * (d + theta[i] * v[j] - 2.0 * v[i] * theta[j])
                         + (WWv[i] * db_t - Wv[i] * da_t) * theta[j])  # fmt: skip
    return out


@njit(cache=True)
def integrate(buf, accel, gyro, dt, noise):
    """Integrate one segment of constant measured ``(accel, gyro)`` over ``dt`` into
    ``buf`` (in place). ``noise``: ``[gyro, accel, integration, bias_acc, bias_gyro]``
    covariance densities (isotropic: per axis). A segment of no length (an epoch at a
    sample's own time, then the sample) changes nothing."""
    if not dt > 0.0:
        return
    f = np.empty(3)
    w = np.empty(3)
    theta = np.empty(3)
    v = np.empty(3)
    for i in range(3):
        f[i] = accel[i] - buf[BIAS + i]
        w[i] = gyro[i] - buf[BIAS + 3 + i]
        theta[i] = buf[ZETA + i]
        v[i] = buf[ZETA + 6 + i]
    Rot, Jr, Jri = so3_functions(theta)
    wt = np.empty(3)
    _mv3(Jri, w, wt)
    a_nav = np.empty(3)
    _mv3(Rot, f, a_nav)
    dt22 = 0.5 * dt * dt
    for i in range(3):
        buf[ZETA + i] += wt[i] * dt
        buf[ZETA + 3 + i] += v[i] * dt + a_nav[i] * dt22
        buf[ZETA + 6 + i] += a_nav[i] * dt
    buf[DT] += dt
    # F = d [zeta, b]+ / d [zeta, b] (rows 0..8; the bias rows are the identity):
    #   theta: [I - J_r^-1 D dt, 0, 0, 0, J_r^-1 dt]
    #   p:     [-X dt^2 / 2, I, I dt, R dt^2 / 2, 0],   v: [-X dt, 0, I, R dt, 0]
    # with D = d (J_r c) / d theta at c = J_r^-1 w, X = R [f]x J_r (d (R f) / d theta = -X)
    D = d_jr_times(theta, wt)
    Fth = np.empty((3, 3))
    _mm3(Jri, D, Fth)
    Sf = np.empty((3, 3))
    _skew(f, Sf)
    T2 = np.empty((3, 3))
    _mm3(Rot, Sf, T2)
    X = np.empty((3, 3))
    _mm3(T2, Jr, X)
    Ct = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            Fth[i, j] = (1.0 if i == j else 0.0) - Fth[i, j] * dt
            Ct[i, j] = Jri[i, j] * dt
    # bias Jacobians: H <- A H - [B, C] (A: F's first nine columns)
    for H0 in (H_BA, H_BG):
        H = buf[H0 : H0 + 27].copy().reshape(9, 3)
        Hn = _rows_f(Fth, X, Rot, Ct, dt, H, False)
        for i in range(3):
            for c in range(3):
                if H0 == H_BA:
                    Hn[3 + i, c] -= Rot[i, c] * dt22
                    Hn[6 + i, c] -= Rot[i, c] * dt
                else:
                    Hn[i, c] -= Ct[i, c]
        buf[H0 : H0 + 27] = Hn.ravel()
    # covariance: Sigma <- F Sigma F^T + G
    S = buf[COV : COV + 225].reshape(15, 15)
    M = _rows_f(Fth, X, Rot, Ct, dt, S, True)  # (F Sigma)[0:9, :]
    N = _rows_f(Fth, X, Rot, Ct, dt, M.T.copy(), True)  # (F Sigma F^T)[0:9, 0:9]^T
    for r in range(9):
        for c in range(9, 15):
            S[r, c] = M[r, c]
            S[c, r] = M[r, c]
        for c in range(9):
            S[r, c] = N[c, r]
    qg, qa, qi = noise[0] / dt, noise[1] / dt, noise[2] * dt
    for i in range(3):
        for j in range(3):  # C Q_g C^T, B Q_a B^T / dt (isotropic Q: products of the rows)
            cc = rr = 0.0
            for k in range(3):
                cc += Ct[i, k] * Ct[j, k]
                rr += Rot[i, k] * Rot[j, k]
            S[i, j] += qg * cc
            S[3 + i, 3 + j] += qa * rr * dt22 * dt22
            S[6 + i, 6 + j] += qa * rr * dt * dt
            S[3 + i, 6 + j] += qa * rr * dt22 * dt
            S[6 + j, 3 + i] += qa * rr * dt22 * dt
        S[3 + i, 3 + i] += qi
        S[9 + i, 9 + i] += noise[3] * dt
        S[12 + i, 12 + i] += noise[4] * dt


@njit(cache=True)
def _rows_f(Fth, X, Rot, Ct, dt, Y, bias_cols):
    """``F[0:9] Y`` for ``F`` of :func:`integrate` written by its blocks, ``Y`` (15, m)
    (``bias_cols``) or (9, m) (``F``'s first nine columns, ``A``)."""
    m = Y.shape[1]
    dt22 = 0.5 * dt * dt
    out = np.empty((9, m))
    for c in range(m):
        y0, y1, y2 = Y[0, c], Y[1, c], Y[2, c]
        for i in range(3):
            th = Fth[i, 0] * y0 + Fth[i, 1] * y1 + Fth[i, 2] * y2
            x = X[i, 0] * y0 + X[i, 1] * y1 + X[i, 2] * y2
            p = -x * dt22 + Y[3 + i, c] + dt * Y[6 + i, c]
            v = -x * dt + Y[6 + i, c]
            if bias_cols:
                th += Ct[i, 0] * Y[12, c] + Ct[i, 1] * Y[13, c] + Ct[i, 2] * Y[14, c]
                rb = Rot[i, 0] * Y[9, c] + Rot[i, 1] * Y[10, c] + Rot[i, 2] * Y[11, c]
                p += rb * dt22
                v += rb * dt
            out[i, c] = th
            out[3 + i, c] = p
            out[6 + i, c] = v
    return out


@njit(cache=True)
def transition(buf, R, p, v, g):
    """``(R_j, p_j, v_j, Phi, Q)`` over the preintegration: the module docstring's
    equations."""
    T = buf[DT]
    theta = buf[ZETA : ZETA + 3].copy()
    dp = buf[ZETA + 3 : ZETA + 6].copy()
    dv = buf[ZETA + 6 : ZETA + 9].copy()
    dR, Jr, _ = so3_functions(theta)
    R_j = R @ dR
    p_j = p + v * T + 0.5 * T * T * g + R @ dp
    v_j = v + g * T + R @ dv
    dRt = dR.T.copy()
    Hba = buf[H_BA : H_BA + 27].copy().reshape(9, 3)
    Hbg = buf[H_BG : H_BG + 27].copy().reshape(9, 3)
    S = np.empty((3, 3))
    Phi = np.eye(15)
    Phi[0:3, 0:3] = dRt
    Phi[0:3, 12:15] = Jr @ Hbg[0:3]
    _skew(dp, S)
    Phi[3:6, 0:3] = -(dRt @ S)
    Phi[3:6, 3:6] = dRt
    Phi[3:6, 6:9] = T * R_j.T
    Phi[3:6, 9:12] = dRt @ Hba[3:6]
    Phi[3:6, 12:15] = dRt @ Hbg[3:6]
    _skew(dv, S)
    Phi[6:9, 0:3] = -(R @ S)
    Phi[6:9, 9:12] = R @ Hba[6:9]
    Phi[6:9, 12:15] = R @ Hbg[6:9]
    D = np.zeros((15, 15))
    D[0:3, 0:3] = Jr
    D[3:6, 3:6] = dRt
    D[6:9, 6:9] = R
    for i in range(9, 15):
        D[i, i] = -1.0
    Sigma = buf[COV : COV + 225].copy().reshape(15, 15)
    Q = D @ Sigma @ D.T
    return R_j, p_j, v_j, Phi, Q


@njit(cache=True)
def propagate_covariance(P, Phi, Q):
    """``Phi P Phi^T + Q`` on the first 15 states of ``P`` (n x n); the states after them
    (time offset, stations, anchors: not moved by the IMU) keep their block, their
    cross-covariance becomes ``Phi P[:15, 15:]``. A new array, symmetric exactly."""
    n = P.shape[0]
    out = np.empty((n, n))
    P15 = P[:15, :15].copy()
    M = Phi @ P15 @ Phi.T + Q
    for i in range(15):
        for j in range(i, 15):
            s = 0.5 * (M[i, j] + M[j, i])
            out[i, j] = s
            out[j, i] = s
    if n > 15:
        X = Phi @ P[:15, 15:].copy()
        out[:15, 15:] = X
        out[15:, :15] = X.T
        out[15:, 15:] = P[15:, 15:]
    return out


@njit(cache=True)
def reset(buf, bias):
    """Empty ``buf``, at ``bias`` (in place)."""
    buf[:BIAS] = 0.0
    buf[BIAS : BIAS + 6] = bias


@njit(cache=True)
def retract(R, p, v, b, dx):
    """``x [+] dx`` of the 15 navigation and bias states: ``Pose3.retract``'s (the pose
    composed with ``Exp([dtheta, dp])``, ``R' = R Exp(dtheta)``, ``p' = p + R J_l(dtheta)
    dp``), the world velocity and the biases added."""
    E, Jr, _ = so3_functions(dx[0:3].copy())
    V = Jr.T.copy()  # J_l(theta) = J_r(theta)^T
    R2 = np.empty((3, 3))
    _mm3(R, E, R2)
    u = np.empty(3)
    _mv3(V, dx[3:6].copy(), u)
    w = np.empty(3)
    _mv3(R, u, w)
    return R2, p + w, v + dx[6:9], b + dx[9:15]


@njit(cache=True)
def state_at_end(buf, R, p, v, g, P, gap_s, gap_sig):
    """The state ``(R, p, v)`` and the covariance of its ``[dtheta, dp, dv]`` (9 x 9) at
    the end of the preintegration, packed in one array ``[R (9, row-major), p, v, P9 (81,
    row-major)]`` (one array back to Python: each array a compiled function returns costs
    about as much as its work here). ``gap_s``: the IMU gap in it so far (the cursor's),
    whose noise (:func:`lumenpose.fusion.imu.gap_covariance`, ``gap_sig`` = its gyro and
    accelerometer sigmas) the covariance includes, as the next epoch's prediction will: a
    state reported after a gap is as uncertain as the gap made it."""
    out = np.empty(96)
    if buf[DT] <= 0.0:
        R_j, p_j, v_j, P9 = R, p, v, P[:9, :9].copy()
    else:
        R_j, p_j, v_j, Phi, Q = transition(buf, R, p, v, g)
        P9 = propagate_covariance(P[:15, :15].copy(), Phi, Q)[:9, :9]
    if gap_s > 0.0:  # gap_covariance's [theta, p, v] blocks (isotropic)
        sg2, sa2 = gap_sig[0] * gap_sig[0], gap_sig[1] * gap_sig[1]
        for k in range(3):
            P9[k, k] += sg2 * gap_s
            P9[3 + k, 3 + k] += sa2 * gap_s * gap_s * gap_s / 3.0
            P9[6 + k, 6 + k] += sa2 * gap_s
    out[0:9] = R_j.ravel()
    out[9:12] = p_j
    out[12:15] = v_j
    for i in range(9):
        for j in range(9):
            out[15 + 9 * i + j] = 0.5 * (P9[i, j] + P9[j, i])
    return out


@njit(cache=True)
def integrate_samples(buf, cur, t, accel, gyro, noise, R, p, v, g, P, gap_sig, out):
    """Integrate the IMU samples ``t (N,), accel, gyro (N, 3)`` (each after the cursor's
    time ``cur[C_T]`` and the one before it) into ``buf``, each closing its own interval:
    the cursor's rule (:func:`lumenpose.fusion.imu.segment`) and :func:`integrate` per
    sample, in one call. If ``out`` has rows, row ``i`` is :func:`state_at_end` after
    sample ``i`` (from the epoch state ``R, p, v, P``; ``gap_sig``: the gap model's
    sigmas)."""
    for i in range(t.shape[0]):
        a, w, dt = segment(cur, t[i], True, t[i], accel[i], gyro[i])
        integrate(buf, a, w, dt, noise)
        if out.shape[0] > 0:
            out[i] = state_at_end(buf, R, p, v, g, P, cur[C_GAP_S], gap_sig)


@njit(cache=True)
def run_end(t, ok, i, t_after, t_before):
    """The end ``k`` of the run of samples from ``i`` that :func:`integrate_samples` may
    take (``k == i``: none): each ``ok`` (within the IMU's ranges), after ``t_after`` and
    the sample before it, before ``t_before``."""
    k, prev = i, t_after
    while k < t.shape[0] and ok[k] and prev < t[k] < t_before:
        prev = t[k]
        k += 1
    return k


@njit(cache=True)
def advance(buf, cur, t1, has_closing, ct, ca, cw, noise):
    """One segment: the cursor ``cur`` moved to ``t1`` by its rule
    (:func:`lumenpose.fusion.imu.segment`; the closing sample ``(ct, ca, cw)`` if
    ``has_closing``) and the segment integrated into ``buf``, in one call."""
    a, w, dt = segment(cur, t1, has_closing, ct, ca, cw)
    integrate(buf, a, w, dt, noise)
