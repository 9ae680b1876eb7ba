"""Snapshot pose solvers: the papers' methods and the maximum-likelihood ones beside them.

All solvers return ``(R, t)`` with ``X_world = R x_sensor + t`` (seed 000 Eq. 8, the same
as ``gtsam.Pose3``), SI units. Degenerate input raises
:class:`~lumenpose.fusion.errors.DegenerateGeometryError` or
:class:`~lumenpose.sensors.errors.InputError`.

CCD sensor (seed 000):
- :func:`rodrigues_transform` - the paper's Rodrigues (Cayley) transform, Eqs. 9-19, 25.
- :func:`svd_transform` - Horn/Umeyama closed form (least squares, any rotation angle).
- :func:`ccd_ml_pose` - one-stage maximum likelihood from the raw readings (Gauss-Newton).
- :func:`ccd_levelled_poses` - its seeds from the planes and the up axis (nothing triangulable).

PSD receiver (seed 001, Sec. 3):
- :func:`psd_one_emitter` (Eqs. 4-7), :func:`psd_two_emitters` (Eqs. 8-13),
- :func:`pnp` - DLT (homography for coplanar emitters) refined by Gauss-Newton (the CPC role).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lumenpose.sensors._check import as_points, as_rotation, finite_scalar
from lumenpose.sensors.errors import InputError
from lumenpose.sensors.frames import rot_z, skew, so3_exp, transform_to
from lumenpose.sensors.lccd import LinearCcdSensor
from lumenpose.sensors.psd import PsdCamera

from .errors import DegenerateGeometryError, NotConvergedError

# ---------------------------------------------------------------------------------------------
# point-set registration (CCD paper Sec. 3)
# ---------------------------------------------------------------------------------------------


def _pair_check(world_pts, sensor_pts) -> tuple[np.ndarray, np.ndarray]:
    W = as_points(world_pts, "world_pts")
    S = as_points(sensor_pts, "sensor_pts")
    if W.shape != S.shape:
        raise InputError(f"world_pts {W.shape} and sensor_pts {S.shape} must match")
    if len(W) < 3:
        raise DegenerateGeometryError(f"a 3-D registration needs >= 3 points, got {len(W)}")
    for name, P in (("world_pts", W), ("sensor_pts", S)):
        sv = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
        if sv[1] < 1e-9 * max(sv[0], 1e-300) or sv[0] < 1e-12:
            raise DegenerateGeometryError(
                f"{name} are collinear or coincident; the rotation about their line is unobservable"
            )
    return W, S


def cayley(a: float, b: float, c: float) -> np.ndarray:
    """``R = (I - S)^-1 (I + S)`` with the paper's ``S = [[0,-c,-b],[c,0,-a],[b,a,0]]``
    (Eqs. 9-10). ``S`` is antisymmetric, so ``R`` is a rotation (never by 180 deg)."""
    S = np.array([[0.0, -c, -b], [c, 0.0, -a], [b, a, 0.0]])
    eye = np.eye(3)
    return np.linalg.solve(eye - S, eye + S)


def rodrigues_transform(world_pts, sensor_pts) -> tuple[np.ndarray, np.ndarray]:
    """The paper's Rodrigues transform: ``(R, t)`` with ``world = R sensor + t``.

    Differences to the first point eliminate ``t`` (Eq. 11); ``(I - S) dX = (I + S) dx``
    (Eq. 12) is linear in ``(a, b, c)``; rows per point ``j`` (Eq. 13, with
    ``W = dX + dx``)::

        [ 0    -W_z  -W_y ]           [ dX_x - dx_x ]
        [-W_z   0     W_x ] [a b c] = [ dX_y - dx_y ]
        [ W_y   W_x   0   ]           [ dX_z - dx_z ]

    stacked for j = 2..n (Eqs. 16-18; Eq. 15's third row repeats ``x12 + X12`` in its last
    column by a typo, Eq. 13 is the correct row) and solved by least squares (Eq. 19). Then
    ``R`` by Eq. 10 and ``t = mean(X) - R mean(x)`` (Eq. 25).

    Limits of the method, kept as the paper has them: rotations near 180 deg are not
    representable by the Cayley parameters, and the linear system weights the points by
    their distance from the first one, so it is not the least-squares pose (see
    :func:`svd_transform` and :func:`ccd_ml_pose`).
    """
    W, S = _pair_check(world_pts, sensor_pts)
    dX = W[1:] - W[0]
    dx = S[1:] - S[0]
    w = dX + dx
    A = np.zeros((3 * len(w), 3))
    A[0::3, 1], A[0::3, 2] = -w[:, 2], -w[:, 1]
    A[1::3, 0], A[1::3, 2] = -w[:, 2], w[:, 0]
    A[2::3, 0], A[2::3, 1] = w[:, 1], w[:, 0]
    L = (dX - dx).reshape(-1)
    if np.linalg.matrix_rank(A, tol=1e-12 * np.abs(A).max()) < 3:
        raise DegenerateGeometryError(
            "Rodrigues system is singular (rotation near 180 deg or degenerate points)"
        )
    abc = np.linalg.solve(A.T @ A, A.T @ L)  # Eq. 19
    R = cayley(*abc)
    t = W.mean(axis=0) - R @ S.mean(axis=0)  # Eq. 25
    return R, t


def svd_transform(world_pts, sensor_pts, weights=None) -> tuple[np.ndarray, np.ndarray]:
    """Horn/Umeyama least-squares rigid transform (no scale): ``world = R sensor + t``."""
    W, S = _pair_check(world_pts, sensor_pts)
    w = np.ones(len(W)) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (len(W),) or np.any(~np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise InputError("weights must be non-negative, finite, one per point")
    w = w / w.sum()
    mw, ms = w @ W, w @ S
    H = (S - ms).T @ (w[:, None] * (W - mw))
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, mw - R @ ms


# ---------------------------------------------------------------------------------------------
# Gauss-Newton on a pose (right perturbation [omega, v], GTSAM order)
# ---------------------------------------------------------------------------------------------


def point_pose_jacobian(p_sensor: np.ndarray) -> np.ndarray:
    """d (R^T (X - t)) / d [omega, v] for ``R <- R Exp(omega)``, ``t <- t + R v``: (N, 3, 6).

    ``[ [p]x , -I ]`` row-wise, as ``gtsam.Pose3.transformTo``'s pose Jacobian.
    """
    p = np.atleast_2d(p_sensor)
    J = np.zeros((len(p), 3, 6))
    J[:, 0, 1], J[:, 0, 2] = -p[:, 2], p[:, 1]
    J[:, 1, 0], J[:, 1, 2] = p[:, 2], -p[:, 0]
    J[:, 2, 0], J[:, 2, 1] = -p[:, 1], p[:, 0]
    J[:, :, 3:] = -np.eye(3)
    return J


def retract(R: np.ndarray, t: np.ndarray, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First-order Pose3 retraction: ``R Exp(omega)``, ``t + R v``."""
    return R @ so3_exp(xi[:3]), t + R @ xi[3:]


@dataclass(frozen=True)
class PoseSolution:
    """A snapshot pose with its covariance in the ``[omega, v]`` tangent space (rad, m)."""

    R: np.ndarray
    t: np.ndarray
    covariance: np.ndarray  # (6, 6)
    iterations: int
    cost: float  # whitened squared residual norm at the solution

    def position_covariance_world(self) -> np.ndarray:
        """Covariance (m^2) of ``t`` in world axes: ``R Sigma_vv R^T``."""
        return self.R @ self.covariance[3:, 3:] @ self.R.T


def _gauss_newton(residual_jac, R, t, max_iter: int, tol: float):
    """Levenberg-damped Gauss-Newton; ``residual_jac(R, t) -> (r whitened, J whitened)``."""
    r, J = residual_jac(R, t)
    cost = float(r @ r)
    lam = 1e-9
    for it in range(1, max_iter + 1):
        H = J.T @ J
        g = -J.T @ r  # minimise |r + J xi|^2
        while True:
            try:
                xi = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-30), g)
            except np.linalg.LinAlgError:
                raise DegenerateGeometryError(
                    "normal equations are singular: the pose is "
                    "unobservable from these measurements"
                ) from None
            Rn, tn = retract(R, t, xi)
            rn, Jn = residual_jac(Rn, tn)
            cn = float(rn @ rn)
            if np.isfinite(cn) and cn <= cost * (1 + 1e-12):
                break
            lam *= 10.0
            if lam > 1e12:
                return R, t, J, cost, it
        R, t, r, J, lam = Rn, tn, rn, Jn, max(lam / 10.0, 1e-12)
        step = float(np.linalg.norm(xi))
        cost_old, cost = cost, cn
        if step < tol or cost_old - cost < 1e-14 * max(cost_old, 1e-300):
            return R, t, J, cost, it
    return R, t, J, cost, max_iter


def _solution(R, t, J, cost, it) -> PoseSolution:
    H = J.T @ J
    if np.linalg.cond(H) > 1e14:
        raise DegenerateGeometryError("information matrix is singular: pose unobservable")
    return PoseSolution(R, t, np.linalg.inv(H), it, cost)


# ---------------------------------------------------------------------------------------------
# CCD: one-stage maximum likelihood from the readings
# ---------------------------------------------------------------------------------------------


def ccd_residuals(sensor: LinearCcdSensor, R, t, anchors_world, readings_m, sigma_m):
    """Whitened reading residuals and their Jacobian w.r.t. ``[omega, v]`` over finite readings.

    ``r = (u - h(R^T (X - t))) / sigma``; ``dr/dxi = -(dh/dp)(dp/dxi) / sigma``.
    """
    p = transform_to(R, t, anchors_world)  # (N, 3)
    pred = sensor.project_raw(p)  # (N, U)
    Jp = sensor.jacobian(p)  # (N, U, 3)
    Jx = point_pose_jacobian(p)  # (N, 3, 6)
    Jpose = np.einsum("nuk,nkj->nuj", Jp, Jx)  # (N, U, 6)
    m = np.isfinite(readings_m)
    sig = np.broadcast_to(sigma_m, readings_m.shape)[m]
    r = (readings_m[m] - pred[m]) / sig
    return r, -Jpose[m] / sig[:, None]


def ccd_ml_pose(
    sensor: LinearCcdSensor,
    anchors_world,
    readings_m,
    sigma_m: float | np.ndarray = 1e-6,
    init: tuple[np.ndarray, np.ndarray] | None = None,
    max_iter: int = 30,
    tol: float = 1e-12,
) -> PoseSolution:
    """Maximum-likelihood sensor pose from the raw readings of >= 3 anchors.

    ``readings_m`` is (N, U) with NaN for units that did not read an anchor. Seeded by the
    two-stage solution (triangulate each anchor, then :func:`svd_transform`) unless ``init``
    is given, then Gauss-Newton on the reading residuals — the estimator seed 000 should
    have used: it weights every reading by its own noise instead of treating triangulated
    points as equally precise in all directions (their depth is ~20x worse than x/y).
    """
    X = as_points(anchors_world, "anchors_world")
    U = np.asarray(readings_m, dtype=float)
    if U.ndim != 2 or U.shape != (len(X), sensor.n_units):
        raise InputError(f"readings_m must have shape ({len(X)}, {sensor.n_units}), got {U.shape}")
    if np.any(np.isinf(U)):
        raise InputError("readings_m has infinite values (use NaN for a missing reading)")
    if init is None:
        pts, idx = [], []
        sig_rows = np.broadcast_to(np.asarray(sigma_m, dtype=float), U.shape)
        for k in range(len(X)):
            if np.isfinite(U[k]).sum() >= 3:
                pts.append(sensor.triangulate(U[k], sig_rows[k]).point_m)
                idx.append(k)
        if len(idx) < 3:
            raise DegenerateGeometryError(f"need >= 3 anchors read by >= 3 units, got {len(idx)}")
        R0, t0 = svd_transform(X[idx], np.array(pts))
    else:
        R0, t0 = as_rotation(init[0], "init R"), np.asarray(init[1], dtype=float)
    if np.isfinite(U).sum() < 6:
        raise DegenerateGeometryError("a 6-DoF pose needs >= 6 readings")

    def rj(R, t):
        return ccd_residuals(sensor, R, t, X, U, sigma_m)

    return _solution(*_gauss_newton(rj, R0, t0, max_iter, tol))


def ccd_levelled_poses(
    sensor: LinearCcdSensor, anchors_world, readings_m, up_sensor, candidates: int = 1
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Sensor poses ``(R, t)`` from >= 5 readings and the world's up axis in the sensor
    frame (the accelerometer's specific force at rest): seeds for :func:`ccd_ml_pose`
    where no anchor is read by three units, so nothing can be triangulated. The best
    ``candidates`` local minima over the yaw, best first (a symmetric layout seen from its
    centre fits two yaws equally well).

    Each reading is a plane ``n . x_s = d`` of the sensor frame (``Odiu.plane``), and
    ``x_s = M X + w`` with ``M = R^T``, ``w = -R^T t``. With the up axis ``a = M e_z``
    known, ``M = [m1, m2, a]``, ``m1 = c b1 + s b2``, ``m2 = a x m1 = c b2 - s b1`` for a
    basis ``b1 _|_ a``, ``b2 = a x b1``, and each plane is linear in ``(c, s, w)``::

        c (X_x n.b1 + X_y n.b2) + s (X_x n.b2 - X_y n.b1) + n.w = d - X_z n.a

    with ``(c, s) = (cos psi, sin psi)``, the yaw. ``w`` is eliminated by least squares for
    each ``psi`` and the residual's minima over ``psi`` found on a 0.1 deg grid (the unit circle
    constraint matters: without it anchors at one height leave a scale unobservable). Tilt
    errors of the up axis (motion in the window) go into the seed, not the refined pose.
    """
    X = as_points(anchors_world, "anchors_world")
    U = np.asarray(readings_m, dtype=float)
    if U.shape != (len(X), sensor.n_units):
        raise InputError(f"readings_m must have shape ({len(X)}, {sensor.n_units}), got {U.shape}")
    a = np.asarray(up_sensor, dtype=float).reshape(3)
    if not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-9:
        raise InputError("up_sensor must be a finite non-zero vector")
    a = a / np.linalg.norm(a)
    b1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(a, b1)
    rows, rhs = [], []
    for Xk, Uk in zip(X, U, strict=True):
        for _, n, d in sensor.planes(Uk):
            rows.append([Xk[0] * n @ b1 + Xk[1] * n @ b2, Xk[0] * n @ b2 - Xk[1] * n @ b1, *n])
            rhs.append(d - Xk[2] * n @ a)
    A, y = np.array(rows).reshape(-1, 5), np.array(rhs)
    scale = max(float(np.abs(A).max()), 1e-300) if len(A) else 1.0
    if len(A) < 5 or np.linalg.matrix_rank(A[:, 2:], tol=1e-9 * scale) < 3:
        raise DegenerateGeometryError(
            f"a levelled CCD pose needs >= 5 independent reading planes, got {len(A)}"
        )
    # residual of every yaw on the grid after w's least squares: Q^T (y - c A_c - s A_s)
    Q = np.linalg.qr(A[:, 2:])[0]

    def off(v):
        return v - Q @ (Q.T @ v)

    yr, cr, sr = off(y), off(A[:, 0]), off(A[:, 1])
    psi = np.deg2rad(np.arange(0.0, 360.0, 0.1))
    res = yr[None, :] - np.cos(psi)[:, None] * cr[None, :] - np.sin(psi)[:, None] * sr[None, :]
    f = np.einsum("ij,ij->i", res, res)
    minima = np.flatnonzero((f <= np.roll(f, 1)) & (f < np.roll(f, -1)))
    out = []
    for i in minima[np.argsort(f[minima])][:candidates]:
        c, s = np.cos(psi[i]), np.sin(psi[i])
        w = np.linalg.lstsq(A[:, 2:], y - A[:, 0] * c - A[:, 1] * s, rcond=None)[0]
        m1 = c * b1 + s * b2
        R = np.column_stack([m1, np.cross(a, m1), a]).T  # M = R^T = [m1, m2, a]
        out.append((R, -R @ w))
    return out


def ccd_two_stage(
    sensor: LinearCcdSensor,
    anchors_world,
    readings_m,
    method: str = "rodrigues",
    sigma_m: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's pipeline: triangulate every anchor read by >= 3 units, then register.

    ``method`` is ``"rodrigues"`` (the paper) or ``"svd"``.
    """
    X = as_points(anchors_world, "anchors_world")
    U = np.asarray(readings_m, dtype=float)
    pts, idx = [], []
    for k in range(len(X)):
        if np.isfinite(U[k]).sum() >= 3:
            pts.append(sensor.triangulate(U[k], sigma_m).point_m)
            idx.append(k)
    solver = {"rodrigues": rodrigues_transform, "svd": svd_transform}.get(method)
    if solver is None:
        raise InputError(f"method must be 'rodrigues' or 'svd', got {method!r}")
    if len(idx) < 3:
        raise DegenerateGeometryError(f"need >= 3 anchors read by >= 3 units, got {len(idx)}")
    return solver(X[idx], np.array(pts))


def ccd_fisher(sensor: LinearCcdSensor, R, t, anchors_world, sigma_m: float) -> np.ndarray:
    """Fisher information (6x6, ``[omega, v]``) of the valid readings of ``anchors_world``
    at the true pose; its inverse is the Cramer-Rao bound of any unbiased snapshot estimator."""
    X = as_points(anchors_world, "anchors_world")
    p = transform_to(R, t, X)
    _, valid = sensor.project(p)
    U = np.where(valid, sensor.project_raw(p), np.nan)
    _, J = ccd_residuals(sensor, R, t, X, U, sigma_m)
    return J.T @ J


# ---------------------------------------------------------------------------------------------
# PSD (seed 001 Sec. 3)
# ---------------------------------------------------------------------------------------------


def psd_one_emitter(camera: PsdCamera, emitter_world, impact_m, R, receiver_z_m: float):
    """Position from one emitter with known ``R`` (world_R_sensor) and receiver height.

    The ray ``q = R b`` with ``b = ((x - c_x)/f, (y - c_y)/f, 1)`` (Eq. 5 with the sign of
    our +z-up sensor frame) gives ``X_r = X_e - s q`` with ``s = (Z_e - Z_r) / q_z``
    (Eqs. 6-7). Returns the receiver position (3,).
    """
    Xe = as_points(emitter_world, "emitter_world")[0]
    m = as_points(impact_m, "impact_m", 2)[0]
    R = as_rotation(R)
    z_r = finite_scalar(receiver_z_m, "receiver_z_m")
    b = np.array(
        [
            (m[0] - camera.cx_m) / camera.focal_length_m,
            (m[1] - camera.cy_m) / camera.focal_length_m,
            1.0,
        ]
    )
    q = R @ b
    if abs(q[2]) < 1e-12:
        raise DegenerateGeometryError("the ray to the emitter is parallel to the motion plane")
    s = (Xe[2] - z_r) / q[2]
    if s <= 0:
        raise DegenerateGeometryError("the emitter would be behind the receiver")
    return Xe - s * q


def psd_two_emitters(
    camera: PsdCamera, emitters_world, impacts_m, height_m: float | None = None
) -> tuple[np.ndarray, np.ndarray, float]:
    """Planar motion, level receiver: yaw from two emitters, height computed or known.

    ``theta = atan2(dY_e, dX_e) - atan2(dy_i, dx_i)`` (Eqs. 8-10); ``H = f d12 / p12``
    (Eq. 12) unless ``height_m`` is given; position from emitter 1 with ``s = H / q_z``
    (Eqs. 11, 13). Returns ``(R, t, H)`` with ``R = Rz(theta)``.
    """
    E = as_points(emitters_world, "emitters_world")
    M = as_points(impacts_m, "impacts_m", 2)
    if len(E) != 2 or len(M) != 2:
        raise InputError("psd_two_emitters takes exactly two emitters and two impact points")
    dE, dM = E[0] - E[1], M[0] - M[1]
    d12, p12 = float(np.hypot(*dE[:2])), float(np.hypot(*dM))
    if d12 < 1e-9 or p12 < 1e-12:
        raise DegenerateGeometryError("the two emitters (or their impact points) coincide")
    theta = np.arctan2(dE[1], dE[0]) - np.arctan2(dM[1], dM[0])  # Eqs. 8-10
    R = rot_z(theta)
    H = (
        camera.focal_length_m * d12 / p12
        if height_m is None
        else finite_scalar(height_m, "height_m")
    )
    z_r = E[:, 2].mean() - H  # emitters assumed coplanar (seed 001 Sec. 4)
    t = psd_one_emitter(camera, E[0], M[0], R, z_r)
    return R, t, float(H)


def psd_residuals(camera: PsdCamera, R, t, emitters_world, impacts_m, sigma_m):
    """Whitened impact residuals and their ``[omega, v]`` Jacobian (undistorted impacts)."""
    p = transform_to(R, t, emitters_world)
    pred = camera.project(p)
    J = np.einsum("nik,nkj->nij", camera.jacobian(p), point_pose_jacobian(p))
    r = (impacts_m - pred).reshape(-1) / sigma_m
    return r, -J.reshape(-1, 6) / sigma_m


def _dlt_pose(camera: PsdCamera, E: np.ndarray, M: np.ndarray):
    """Initial pose by DLT: homography for (near-)coplanar emitters, 3x4 DLT otherwise."""
    f = camera.focal_length_m
    mn = np.column_stack([(M[:, 0] - camera.cx_m) / f, (M[:, 1] - camera.cy_m) / f])
    c = E.mean(axis=0)
    _, sv, Vt = np.linalg.svd(E - c)
    coplanar = sv[2] < 0.02 * sv[0] or len(E) < 6
    if coplanar:
        if len(E) < 4:
            raise DegenerateGeometryError("DLT needs >= 4 emitters (a homography)")
        if sv[1] < 1e-6 * sv[0]:
            raise DegenerateGeometryError("emitters are collinear")
        B = Vt.T  # world_R_plane (columns: plane axes, normal)
        if np.linalg.det(B) < 0:
            B[:, 2] = -B[:, 2]
        uv = (E - c) @ B[:, :2]
        rows = []
        for (u, v), (x, y) in zip(uv, mn, strict=True):
            rows.append([u, v, 1, 0, 0, 0, -x * u, -x * v, -x])
            rows.append([0, 0, 0, u, v, 1, -y * u, -y * v, -y])
        Hm = np.linalg.svd(np.array(rows))[2][-1].reshape(3, 3)
        # Hm ~ [r1 r2 t'] with sensor_R_plane = [r1 r2 r3], t' = plane origin in sensor frame
        Hm = Hm * (2.0 / (np.linalg.norm(Hm[:, 0]) + np.linalg.norm(Hm[:, 1])))
        if Hm[2, 2] < 0:  # the plane origin must be in front (+z)
            Hm = -Hm
        Rsp = np.column_stack([Hm[:, 0], Hm[:, 1], np.cross(Hm[:, 0], Hm[:, 1])])
        Us, _, Vts = np.linalg.svd(Rsp)
        Rsp = Us @ np.diag([1, 1, np.sign(np.linalg.det(Us @ Vts))]) @ Vts
        t_sp = Hm[:, 2]
        # world = B plane + c ; sensor = Rsp plane + t_sp  =>  world = B Rsp^T (sensor - t_sp) + c
        R = B @ Rsp.T
        t = c - R @ t_sp
        return R, t
    rows = []
    for X, (x, y) in zip(E - c, mn, strict=True):
        Xh = [*X, 1.0]
        rows.append([*Xh, 0, 0, 0, 0, *(-x * np.array(Xh))])
        rows.append([0, 0, 0, 0, *Xh, *(-y * np.array(Xh))])
    P = np.linalg.svd(np.array(rows))[2][-1].reshape(3, 4)
    P = P / np.cbrt(np.linalg.det(P[:, :3]))
    U_, _, Vt_ = np.linalg.svd(P[:, :3])
    Rcs = U_ @ Vt_  # sensor_R_world
    scale = 3.0 / np.sum(np.linalg.svd(P[:, :3], compute_uv=False))
    tcs = P[:, 3] * scale
    R = Rcs.T
    t = c - R @ tcs
    return R, t


def pnp(
    world_pts,
    impact_m,
    camera: PsdCamera,
    sigma_m: float = 6.9e-6,
    init: tuple[np.ndarray, np.ndarray] | None = None,
    max_iter: int = 50,
    full: bool = False,
):
    """Receiver pose from >= 4 emitters and their undistorted impact points.

    DLT gives an initialisation free of any prior (a homography when the emitters are
    coplanar, as on a ceiling; the 3x4 DLT for >= 6 non-coplanar ones); Gauss-Newton on
    the impact residuals refines it (the role of CamPoseCalib in seed 001). With ``init``
    three emitters suffice (P3P is otherwise ambiguous). Returns ``(R, t)``, or the
    :class:`PoseSolution` with ``full=True``.
    """
    E = as_points(world_pts, "world_pts")
    M = as_points(impact_m, "impact_m", 2)
    if len(E) != len(M):
        raise InputError(f"world_pts ({len(E)}) and impact_m ({len(M)}) must have equal length")
    if init is None:
        if len(E) < 4:
            raise DegenerateGeometryError(
                f"PnP without an initial guess needs >= 4 emitters, got {len(E)}"
            )
        R0, t0 = _dlt_pose(camera, E, M)
    else:
        if len(E) < 3:
            raise DegenerateGeometryError(f"PnP needs >= 3 emitters, got {len(E)}")
        R0, t0 = as_rotation(init[0], "init R"), np.asarray(init[1], dtype=float)

    def rj(R, t):
        return psd_residuals(camera, R, t, E, M, sigma_m)

    sol = _solution(*_gauss_newton(rj, R0, t0, max_iter, 1e-12))
    if not np.all(transform_to(sol.R, sol.t, E)[:, 2] > 0):
        raise NotConvergedError("PnP converged to a pose with emitters behind the receiver")
    return sol if full else (sol.R, sol.t)


def psd_fisher(camera: PsdCamera, R, t, emitters_world, sigma_m: float) -> np.ndarray:
    """Fisher information (6x6, ``[omega, v]``) of the impact points at the true pose."""
    E = as_points(emitters_world, "emitters_world")
    M = camera.project(transform_to(R, t, E))
    _, J = psd_residuals(camera, R, t, E, M, sigma_m)
    return J.T @ J


__all__ = [
    "PoseSolution",
    "ccd_fisher",
    "ccd_ml_pose",
    "ccd_residuals",
    "ccd_two_stage",
    "cayley",
    "pnp",
    "point_pose_jacobian",
    "psd_fisher",
    "psd_one_emitter",
    "psd_residuals",
    "psd_two_emitters",
    "retract",
    "rodrigues_transform",
    "skew",
    "svd_transform",
]
