"""CCD reading model: one unit ``u`` of the linear-CCD sensor reading one anchor ``X``.

    z = h_u(p_s),   p_s = R_bs^T (R^T (X - t) - t_bs)             (lumenpose.fusion.models.chain)

with ``h_u`` the ODIU's plane-crossing reading (``lumenpose.sensors.lccd``; paper geometry
``u1 = 75 - 50 (p_x - 75)/(p_z - 50)`` mm). The Jacobian rows are ``dh/dp_s`` times the
chain's Jacobians. The same prediction feeds the EKF's scalar update and the GTSAM factor:
a CCD unit is a 1-D pinhole (camera at the lens axis, optical axis along the unit's
``optical_axis``, image x along ``-axis``), so :func:`unit_camera` builds the built-in
``GenericProjectionFactorCal3_S2`` equivalent whose first image coordinate is exactly ``h_u``
(tested); :func:`custom_factor` is the Python ``CustomFactor`` on the same model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from lumenpose.sensors.errors import InputError
from lumenpose.sensors.lccd import Odiu, odiu_gradient, odiu_reading
from lumenpose.sensors.records import CcdDetection

from ..errors import DegenerateGeometryError
from .base import EkfRows, MeasurementModel, Snapshot, anchor_covariance, check_anchors
from .chain import chain_row, point_in_sensor, robust_noise
from .registry import register

_reading = njit(cache=True)(odiu_reading)  # the sensor's own formulas, compiled
_gradient = njit(cache=True)(odiu_gradient)

#: sigma of the built-in factor's second image coordinate, which the 1-D pinhole does not
#: measure. A zero precision is exact but makes ISAM2's Cholesky report an indeterminate
#: system; 1 km leaves a weight ~1e-18 of the reading's.
UNWEIGHTED_SIGMA_M = 1e3


@dataclass(frozen=True)
class ReadingPrediction:
    z_m: float
    H_pose: np.ndarray  # (6,)
    H_extrinsic: np.ndarray  # (6,)
    H_anchor: np.ndarray  # (3,)
    in_front: bool
    p_s: np.ndarray


def predict(unit: Odiu, R, t, R_bs, t_bs, X) -> ReadingPrediction:
    """Reading (m) of ``unit`` and its Jacobians at body pose ``(R, t)``."""
    c = point_in_sensor(R, t, R_bs, t_bs, X)
    p = c.p_s[None]
    z = float(unit.reading_raw(p)[0])
    dh = unit.reading_jacobian(p)[0]
    return ReadingPrediction(
        z, dh @ c.J_pose, dh @ c.J_extrinsic, dh @ c.J_anchor, bool(unit.in_front(p)[0]), c.p_s
    )


@dataclass(frozen=True)
class UnitStack:
    """A sensor's units as arrays, to predict every reading of one detection at once."""

    lens_a: np.ndarray  # (n, 3) lens axis point a_u, m
    axis: np.ndarray  # (n, 3) CCD direction e_u
    optical_axis: np.ndarray  # (n, 3) o_u
    a_e: np.ndarray  # (n,) a_u . e_u, m
    focal_m: np.ndarray  # (n,)

    @classmethod
    def of(cls, units) -> UnitStack:
        return cls(
            np.array([u.lens_a for u in units]),
            np.array([u.axis for u in units]),
            np.array([u.optical_axis for u in units]),
            np.array([u.lens_a @ u.axis for u in units]),
            np.array([u.focal_length_m for u in units]),
        )


def predict_stack(
    stack: UnitStack, rows: np.ndarray, R, t, R_bs, t_bs, X
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fast path for the filter: readings of units ``rows`` at once (compiled).

    Returns ``(z (k,), H_pose (k, 6), H_anchor (k, 3), in_front (k,))``. Per unit, with
    ``q = p_s - a``, ``alpha = q.e``, ``gamma = q.o``: the sensor's
    :func:`~lumenpose.sensors.lccd.odiu_reading` and ``odiu_gradient``, through the chain
    (:func:`~lumenpose.fusion.models.chain.chain_row`) - the same numbers as :func:`predict`
    (tested). A unit behind
    its lens (``gamma <= 1e-9``, or not finite) is reported ``in_front = False``: never
    fused."""
    return _stack_kernel(
        stack.lens_a, stack.axis, stack.optical_axis, stack.a_e, stack.focal_m,
        np.asarray(rows, dtype=np.int64), R, t, R_bs, t_bs, X,
    )  # fmt: skip


@njit(cache=True)
def _stack_kernel(lens_a, axis, optical_axis, a_e, focal_m, rows, R, t, R_bs, t_bs, X):
    k = rows.shape[0]
    p_b = R.T @ (X - t)
    p_s = R_bs.T @ (p_b - t_bs)
    z = np.empty(k)
    H = np.empty((k, 6))
    Ha = np.empty((k, 3))
    front = np.empty(k, dtype=np.bool_)
    for r in range(k):
        u = rows[r]
        q = p_s - lens_a[u]
        alpha = q @ axis[u]
        gamma = q @ optical_axis[u]
        front[r] = gamma > 1e-9
        if not front[r]:
            gamma = 1.0  # behind the lens: reported, never fused
        z[r] = _reading(alpha, gamma, a_e[u], focal_m[u])
        dh = _gradient(alpha, gamma, axis[u], optical_axis[u], focal_m[u])
        chain_row(dh, R, R_bs, p_b, H[r], Ha[r])
    return z, H, Ha, front


def unit_camera(unit: Odiu):
    """``(sensor_P_camera (gtsam.Pose3), gtsam.Cal3_S2)`` of the 1-D pinhole equivalent.

    Camera origin on the lens axis, ``z_c = optical_axis``, ``x_c = -axis``,
    ``y_c = z_c x x_c``; ``K = [[f, 0, a.e], [0, f, 0], [0, 0, 1]]``, so
    ``u_cam = f x_c / z_c + a.e = a.e - f (p - a).e / (p - a).o`` = the reading.
    """
    import gtsam

    z_c = unit.optical_axis
    x_c = -np.asarray(unit.axis)  # set (not None) once the unit is built
    y_c = np.cross(z_c, x_c)
    R_sc = np.column_stack([x_c, y_c, z_c])
    f = unit.focal_length_m
    K = gtsam.Cal3_S2(f, f, 0.0, float(unit.lens_a @ unit.axis), 0.0)
    return gtsam.Pose3(gtsam.Rot3(R_sc), unit.lens_a), K


def builtin_factor(
    unit: Odiu,
    z_m: float,
    sigma_m: float,
    pose_key: int,
    anchor_key: int,
    body_P_sensor,
    robust_k: float | None = None,
    camera=None,
):
    """Exact built-in CCD-reading factor: a projection factor whose second image
    coordinate carries no weight (sigma ``UNWEIGHTED_SIGMA_M``). ``camera``: a cached
    :func:`unit_camera` result."""
    import gtsam

    s_P_c, K = unit_camera(unit) if camera is None else camera
    noise = robust_noise(
        gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_m, UNWEIGHTED_SIGMA_M])), robust_k
    )
    return gtsam.GenericProjectionFactorCal3_S2(
        gtsam.Point2(z_m, 0.0), noise, pose_key, anchor_key, K, body_P_sensor.compose(s_P_c)
    )


def custom_factor(
    unit: Odiu,
    z_m: float,
    sigma_m: float,
    pose_key: int,
    anchor_key: int,
    R_bs: np.ndarray,
    t_bs: np.ndarray,
    robust_k: float | None = None,
):
    """The same factor as a Python ``gtsam.CustomFactor`` (slower; for comparison)."""
    import gtsam

    noise = robust_noise(gtsam.noiseModel.Isotropic.Sigma(1, sigma_m), robust_k)

    def error(this, values, H):
        pose = values.atPose3(pose_key)
        X = values.atPoint3(anchor_key)
        pr = predict(unit, pose.rotation().matrix(), pose.translation(), R_bs, t_bs, X)
        if H is not None:
            H[0] = pr.H_pose[None, :]
            H[1] = pr.H_anchor[None, :]
        return np.array([pr.z_m - z_m])

    return gtsam.CustomFactor(noise, [pose_key, anchor_key], error)


@register
class CcdReadingModel(MeasurementModel):
    """Everything the estimators need of a :class:`CcdDetection`: one row (and one factor)
    per unit that read the anchor; a unit with no reading is absent."""

    record_type = CcdDetection
    kind = "ccd"
    dof = 1  # rows per gated block: one unit's reading
    starts = True

    def __init__(self, config, custom_factors: bool = False):
        super().__init__(config)
        self.sensor = config.require_ccd()
        self.stack = UnitStack.of(self.sensor.units)
        self.cameras = [unit_camera(u) for u in self.sensor.units]
        self.all_units = np.arange(self.sensor.n_units)
        self.custom_factors = custom_factors  # Python CustomFactors (benchmarks only)

    @classmethod
    def of(cls, config, **kw) -> CcdReadingModel | None:
        return None if config.ccd_sensor is None else cls(config, **kw)

    # -- the start-up's snapshot ---------------------------------------------------------
    def snapshots(self, ccd: list[CcdDetection], ctx) -> list[Snapshot]:
        """The ML snapshot (seed 000's triangulation) and, with gravity, the levelled
        poses (``ccd_levelled_poses``) each refined with outlier rejection."""
        from ..snapshot import ccd_levelled_poses

        X = np.array([self.positions[r.anchor_id] for r in ccd])
        U = np.array([r.readings_m for r in ccd])
        sig = np.array([[r.sigma_m] * U.shape[1] for r in ccd])
        seeds: list = [None]  # None: triangulation's seed inside ccd_ml_pose
        if ctx.up is not None:
            try:
                up = self.R_bs.T @ ctx.up  # in the sensor frame
                seeds += ccd_levelled_poses(self.sensor, X, U, up, ctx.max_hypotheses)
            except DegenerateGeometryError:
                pass
        out = []
        for seed in seeds:
            try:
                out.append(self._robust_snapshot(X, U, sig, seed, ctx.outlier_sigma))
            except (DegenerateGeometryError, np.linalg.LinAlgError):
                if seed is not None:  # the readings leave the snapshot singular, but
                    R0, t0 = seed
                    out.append(self._seed_snapshot(X, U, sig, R0, t0, ctx))  # not the graph
        if not out:
            raise DegenerateGeometryError("start-up: no CCD snapshot fits the window")
        return out

    def _robust_snapshot(self, X, U, sig, seed, outlier_sigma, max_rounds: int = 5) -> Snapshot:
        """ML snapshot with outlier rejection: a detection whose worst whitened reading
        residual exceeds ``outlier_sigma`` times the residuals' robust scale (MAD, at least
        1: motion in the window inflates every residual) is dropped and the pose solved
        again."""
        from lumenpose.sensors.frames import transform_to

        from ..snapshot import ccd_ml_pose

        keep = np.ones(len(X), dtype=bool)
        for _ in range(max_rounds):
            sol = ccd_ml_pose(self.sensor, X[keep], U[keep], sig[keep], init=seed)
            p = transform_to(sol.R, sol.t, X)
            r = np.abs(U - self.sensor.project_raw(p)) / sig
            worst = np.nanmax(np.where(np.isfinite(U), r, 0.0), axis=1)
            scale = max(1.0, 1.4826 * float(np.median(r[keep][np.isfinite(r[keep])])))
            bad = keep & (worst > outlier_sigma * scale)
            if not bad.any():
                n = int(np.isfinite(U[keep]).sum())
                return Snapshot(sol.R, sol.t, sol.cost, n, sol.covariance)
            keep &= ~bad
        raise DegenerateGeometryError("start-up snapshot: too many outliers")

    def _seed_snapshot(self, X, U, sig, R, t, ctx) -> Snapshot:
        """A levelled seed as it is, where the ML snapshot is singular (two or three
        anchors, none read by three units): gravity fixes the tilt, and the IMU in the
        graph the rest. Its covariance is the start-up prior's motion sigmas."""
        from lumenpose.sensors.frames import transform_to

        r = (U - self.sensor.project_raw(transform_to(R, t, X))) / sig
        ok = np.isfinite(r)
        cov = np.diag(np.repeat(np.square(ctx.motion_sigmas), 3))
        return Snapshot(R, t, float(np.sum(r[ok] ** 2)), int(ok.sum()), cov)

    def check(self, det: CcdDetection) -> None:
        if det.readings_m.shape != (self.sensor.n_units,):
            raise InputError(
                f"CCD detection has {det.readings_m.size} readings, the sensor has "
                f"{self.sensor.n_units} units"
            )
        check_anchors([det.anchor_id], self.positions)

    def anchor_ids(self, det: CcdDetection) -> list[int]:
        return [det.anchor_id]

    def readings(self, det: CcdDetection) -> int:
        """The detection's scalar readings: its valid units."""
        return int(det.valid.sum())

    def ekf_rows(self, det: CcdDetection, R: np.ndarray, t: np.ndarray,
                 anchors: dict | None = None) -> EkfRows:  # fmt: skip
        """The rows at body pose ``(R, t)``; ``anchors``: the anchors' positions as the
        EKF refines them (their survey error is then in its state, not in ``R``)."""
        valid = det.valid
        every = bool(valid.all())
        units = self.all_units if every else np.flatnonzero(valid)
        X = (self.positions if anchors is None else anchors)[det.anchor_id]

        def repredict(R, t):
            z_hat, H, _, _ = predict_stack(self.stack, units, R, t, self.R_bs, self.t_bs, X)
            return z_hat, H

        z_hat, H, H_anchor, front = predict_stack(self.stack, units, R, t, self.R_bs, self.t_bs, X)
        Rm = anchor_covariance(H_anchor, 0.0 if anchors is not None else self.anchor_sigma_m)
        Rm.flat[:: units.size + 1] += det.sigma_m**2
        z = det.readings_m if every else det.readings_m[units]
        key = (self.kind, det.anchor_id)
        return EkfRows(
            z, z_hat, H, Rm, front, [key] * units.size, 1, units, det.readings_m.size,
            repredict, H_anchor,
        )  # fmt: skip

    def factors(
        self,
        det: CcdDetection,
        pose_key: int,
        anchor_key,
        accepted=None,
        noise_scale=1.0,
        at=None,
    ) -> list:
        """A factor per reading (``accepted``: the readings to use; None: every valid
        one); ``anchor_key(anchor_id) -> key`` of the anchor's ``Point3``; the stated
        variance times ``noise_scale``."""
        use = det.valid if accepted is None else det.valid & accepted
        if not use.any():
            return []
        lk = anchor_key(det.anchor_id)
        sigma_m = det.sigma_m * math.sqrt(noise_scale)
        out = []
        for u in np.flatnonzero(use):
            z, unit = float(det.readings_m[u]), self.sensor.units[u]
            if self.custom_factors:
                out.append(
                    custom_factor(
                        unit, z, sigma_m, pose_key, lk, self.R_bs, self.t_bs, self.robust_k
                    )
                )
            else:
                out.append(
                    builtin_factor(
                        unit,
                        z,
                        sigma_m,
                        pose_key,
                        lk,
                        self.body_P_sensor,
                        self.robust_k,
                        camera=self.cameras[u],
                    )  # fmt: skip
                )
        return out
