"""PSD impact-point model: emitter ``X`` seen by the PSD camera on the body.

    z = pi(p_s) = (f p_x / p_z + c_x, f p_y / p_z + c_y),   p_s from lumenpose.fusion.models.chain

(seed 001 Eq. 3; undistorted impact points). Jacobians are ``d pi / d p_s`` times the chain's.
The GTSAM equivalent is the built-in ``GenericProjectionFactorCal3_S2`` with
``K = (f, f, 0, c_x, c_y)`` and the sensor as the camera (:func:`builtin_factor`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from lumenpose.sensors.psd import PsdCamera
from lumenpose.sensors.records import PsdObservation

from .base import EkfRows, MeasurementModel, Snapshot, anchor_covariance, check_anchors
from .chain import chain_row, point_in_sensor, robust_noise
from .registry import register


@dataclass(frozen=True)
class ImpactPrediction:
    z_m: np.ndarray  # (2,)
    H_pose: np.ndarray  # (2, 6)
    H_extrinsic: np.ndarray  # (2, 6)
    H_anchor: np.ndarray  # (2, 3)
    in_front: bool
    p_s: np.ndarray


def predict(camera: PsdCamera, R, t, R_bs, t_bs, X) -> ImpactPrediction:
    c = point_in_sensor(R, t, R_bs, t_bs, X)
    front = bool(c.p_s[2] > 1e-9)
    p = c.p_s if front else np.array([c.p_s[0], c.p_s[1], 1e-9])
    z = camera.project(p[None])[0]
    dpi = camera.jacobian(p[None])[0]
    return ImpactPrediction(z, dpi @ c.J_pose, dpi @ c.J_extrinsic, dpi @ c.J_anchor, front, c.p_s)


def predict_stack(
    camera: PsdCamera, R, t, R_bs, t_bs, X: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fast path for the filter: the impact points of emitters ``X`` (n, 3) at once
    (compiled). Returns ``(z (2n,), H_pose (2n, 6), H_anchor (2n, 3), in_front (n,))``,
    rows ``[x_0, y_0, x_1, ...]``. With ``d pi / d p_s = (f / p_z) [[1, 0, -x_n],
    [0, 1, -y_n]]`` (``x_n = p_x / p_z``) and ``g_r = R_bs (d pi_r / d p_s)^T``:
    ``H_pose = [g x p_b, -g]``, ``H_anchor = g^T R^T`` - the same numbers as
    :func:`predict` (tested)."""
    return _stack_kernel(
        camera.focal_length_m, camera.cx_m, camera.cy_m, R, t, R_bs, t_bs,
        np.ascontiguousarray(X, dtype=float),
    )  # fmt: skip


@njit(cache=True)
def _stack_kernel(f, cx, cy, R, t, R_bs, t_bs, X):
    n = X.shape[0]
    z = np.empty(2 * n)
    H = np.empty((2 * n, 6))
    Ha = np.empty((2 * n, 3))
    front = np.empty(n, dtype=np.bool_)
    c = np.array([cx, cy])
    for j in range(n):
        p_b = R.T @ (X[j] - t)
        p_s = R_bs.T @ (p_b - t_bs)
        front[j] = p_s[2] > 1e-9
        pz = p_s[2] if front[j] else 1e-9  # behind the lens: reported, never fused
        for m in range(2):
            r = 2 * j + m
            xn = p_s[m] / pz
            z[r] = f * xn + c[m]
            dpi = np.zeros(3)
            dpi[m] = f / pz
            dpi[2] = -f * xn / pz
            chain_row(dpi, R, R_bs, p_b, H[r], Ha[r])
    return z, H, Ha, front


def builtin_factor(
    camera: PsdCamera,
    z_m: np.ndarray,
    cov_m2: np.ndarray,
    pose_key: int,
    anchor_key: int,
    body_P_sensor,
    robust_k: float | None = None,
):
    import gtsam

    K = gtsam.Cal3_S2(camera.focal_length_m, camera.focal_length_m, 0.0, camera.cx_m, camera.cy_m)
    noise = robust_noise(
        gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov_m2, dtype=float)), robust_k
    )
    return gtsam.GenericProjectionFactorCal3_S2(
        gtsam.Point2(*z_m), noise, pose_key, anchor_key, K, body_P_sensor
    )


@register
class PsdImpactModel(MeasurementModel):
    """Everything the estimators need of a :class:`PsdObservation`: two rows (and one
    factor) per emitter seen."""

    record_type = PsdObservation
    kind = "psd"
    dof = 2  # rows per gated block: one emitter's impact point
    starts = True

    def __init__(self, config):
        super().__init__(config)
        self.camera = config.require_psd()

    @classmethod
    def of(cls, config) -> PsdImpactModel | None:
        return None if config.psd_camera is None else cls(config)

    def snapshots(self, psd: list[PsdObservation], ctx) -> list[Snapshot]:
        """PnP (seed 001) on each emitter's mean impact point over the window."""
        from ..snapshot import pnp

        acc: dict[int, list] = {}
        for r in psd:
            for i, m in zip(r.emitter_ids, r.impacts_m, strict=True):
                acc.setdefault(int(i), []).append(m)
        ids = sorted(acc)
        E = np.array([self.positions[i] for i in ids])
        M = np.array([np.mean(acc[i], axis=0) for i in ids])
        sigma = float(np.sqrt(np.mean([r.covariances_m2[:, 0, 0].mean() for r in psd])))
        sol = pnp(E, M, self.camera, sigma_m=sigma, full=True)
        return [Snapshot(sol.R, sol.t, sol.cost, 2 * len(ids), sol.covariance)]

    def check(self, obs: PsdObservation) -> None:
        check_anchors(obs.emitter_ids.tolist(), self.positions)

    def anchor_ids(self, obs: PsdObservation) -> list[int]:
        return [int(i) for i in obs.emitter_ids]

    def readings(self, obs: PsdObservation) -> int:
        """The window's scalar readings: two per emitter's impact point."""
        return 2 * len(obs.emitter_ids)

    def ekf_rows(self, obs: PsdObservation, R: np.ndarray, t: np.ndarray,
                 anchors: dict | None = None) -> EkfRows:  # fmt: skip
        """The rows at body pose ``(R, t)``; ``anchors``: the emitters' positions as the
        EKF refines them (their survey error is then in its state, not in ``R``)."""
        ids = self.anchor_ids(obs)
        where = self.positions if anchors is None else anchors
        X = np.array([where[i] for i in ids]).reshape(-1, 3)

        def repredict(R, t):
            z_hat, H, _, _ = predict_stack(self.camera, R, t, self.R_bs, self.t_bs, X)
            return z_hat, H

        z_hat, H, H_anchor, front = predict_stack(self.camera, R, t, self.R_bs, self.t_bs, X)
        Rm = anchor_covariance(H_anchor, 0.0 if anchors is not None else self.anchor_sigma_m)
        for j in range(len(ids)):
            Rm[2 * j : 2 * j + 2, 2 * j : 2 * j + 2] += obs.covariances_m2[j]
        keys = [(self.kind, i) for i in ids]
        n = len(ids)
        return EkfRows(
            obs.impacts_m.ravel(), z_hat, H, Rm, front, keys, 2, np.arange(n), n, repredict,
            H_anchor,
        )  # fmt: skip

    def factors(
        self,
        obs: PsdObservation,
        pose_key: int,
        anchor_key,
        accepted=None,
        noise_scale=1.0,
        at=None,
    ) -> list:
        """A factor per emitter (``accepted``: the emitters to use; None: all); the stated
        covariance times ``noise_scale``."""
        use = np.ones(len(obs.emitter_ids), bool) if accepted is None else accepted
        return [
            builtin_factor(
                self.camera,
                m,
                noise_scale * cov,
                pose_key,
                anchor_key(int(eid)),
                self.body_P_sensor,
                self.robust_k,
            )  # fmt: skip
            for eid, m, cov, ok in zip(
                obs.emitter_ids, obs.impacts_m, obs.covariances_m2, use, strict=True
            )
            if ok
        ]
