"""Start-up: the first state from a snapshot solve of the first optical records.

Optical records are collected for ``init_window_s`` after the first one; the paper's
snapshot solvers then give the sensor pose as if the agent had stood still (CCD: one-stage
ML over every reading of the window; PSD: PnP on each emitter's mean impact point). The
body pose follows from ``body_T_sensor``. The covariance is the snapshot's, inflated by
``init_motion_sigma_m`` and ``init_motion_sigma_rad`` for motion during the window;
velocity starts at zero with ``init_velocity_sigma_m_s``, the biases at zero with the IMU's
turn-on sigmas. The start-up assumes the agent nearly at rest during the window; a restart
after divergence does not (shorter window, wide velocity and motion sigmas) and leaves the
rest to the iterated updates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from lumenpose.sensors.frames import transform_to
from lumenpose.sensors.records import CcdDetection, PsdObservation

from .config import FusionConfig
from .errors import DegenerateGeometryError
from .imu import bias_prior_sigmas
from .snapshot import ccd_ml_pose, pnp


@dataclass
class InitialState:
    t_s: float
    nav: gtsam.NavState
    bias: gtsam.imuBias.ConstantBias
    P: np.ndarray  # (15, 15), tangent [omega, p, v, b_acc, b_gyro]
    noise_scales: dict[str, float] = field(default_factory=dict)  # sensor kind -> scale


def initial_state_from_truth(t_s, R, p, v, P_diag_sigmas, bias=None) -> InitialState:
    """An explicit start (e.g. from another system); ``P_diag_sigmas`` has 15 entries."""
    b = gtsam.imuBias.ConstantBias() if bias is None else bias
    nav = gtsam.NavState(gtsam.Pose3(gtsam.Rot3(R), np.asarray(p, float)), np.asarray(v, float))
    return InitialState(float(t_s), nav, b, np.diag(np.asarray(P_diag_sigmas, float) ** 2))


class SnapshotInitializer:
    """Feed optical records; ``ready`` once a snapshot over the window succeeds."""

    OUTLIER_SIGMA = 8.0

    def __init__(self, config: FusionConfig, restart: bool = False):
        """``restart``: the agent may be moving fast (the filter lost it in flight): a
        short window (``restart_window_s``) and wide velocity and motion sigmas."""
        self.config = config
        if restart:
            self.window_s = config.restart_window_s
            self.velocity_sigma = config.restart_velocity_sigma_m_s
            self.motion_sigmas = (config.restart_motion_sigma_rad, config.restart_motion_sigma_m)
        else:
            self.window_s = config.init_window_s
            self.velocity_sigma = config.init_velocity_sigma_m_s
            self.motion_sigmas = (config.init_motion_sigma_rad, config.init_motion_sigma_m)
        self.records: list = []
        self.result: InitialState | None = None
        self.failures = 0

    def add(self, record) -> InitialState | None:
        self.records.append(record)
        t0 = self.records[0].t_s
        if record.t_s - t0 < self.window_s:
            return None
        try:
            self.result = self._solve(record.t_s)
        except (DegenerateGeometryError, np.linalg.LinAlgError, ValueError):
            self.failures += 1
            self.records = self.records[1:]  # slide the window
            return None
        return self.result

    def _solve(self, t_s: float) -> InitialState:
        cfg = self.config
        ccd = [r for r in self.records if isinstance(r, CcdDetection)]
        psd = [r for r in self.records if isinstance(r, PsdObservation)]
        if ccd and cfg.ccd_sensor is not None:
            X = np.array([cfg.layout.position(r.anchor_id) for r in ccd])
            U = np.array([r.readings_m for r in ccd])
            sig = np.array([[r.sigma_m] * U.shape[1] for r in ccd])
            sol, n = self._robust_ccd(X, U, sig)
            kind = "ccd"
        elif psd and cfg.psd_camera is not None:
            acc: dict[int, list] = {}
            for r in psd:
                for i, m in zip(r.emitter_ids, r.impacts_m, strict=True):
                    acc.setdefault(int(i), []).append(m)
            ids = sorted(acc)
            E = np.array([cfg.layout.position(i) for i in ids])
            M = np.array([np.mean(acc[i], axis=0) for i in ids])
            sigma = float(np.sqrt(np.mean([r.covariances_m2[:, 0, 0].mean() for r in psd])))
            sol = pnp(E, M, cfg.psd_camera, sigma_m=sigma, full=True)
            n, kind = 2 * len(ids), "psd"
        else:
            raise DegenerateGeometryError("no optical records for the configured sensor")
        # the readings' noise scale, as the residuals give it (a stated sigma too small,
        # motion in the window): it widens the snapshot's covariance and seeds the filter's
        # noise scale (lumenpose.fusion.adaptive)
        scale = max(1.0, sol.cost / max(1, n - 6))
        init = self._to_body(sol, t_s, scale)
        init.noise_scales[kind] = scale
        return init

    def _robust_ccd(self, X, U, sig, max_rounds: int = 5):
        """ML snapshot with outlier rejection: a detection whose worst whitened reading
        residual exceeds ``OUTLIER_SIGMA`` times the residuals' robust scale (MAD, at least
        1: motion in the window inflates every residual) is dropped and the pose solved
        again."""
        sensor = self.config.require_ccd()
        keep = np.ones(len(X), dtype=bool)
        for _ in range(max_rounds):
            sol = ccd_ml_pose(sensor, X[keep], U[keep], sig[keep])
            p = transform_to(sol.R, sol.t, X)
            r = np.abs(U - sensor.project_raw(p)) / sig
            worst = np.nanmax(np.where(np.isfinite(U), r, 0.0), axis=1)
            scale = max(1.0, 1.4826 * float(np.median(r[keep][np.isfinite(r[keep])])))
            bad = keep & (worst > self.OUTLIER_SIGMA * scale)
            if not bad.any():
                return sol, int(np.isfinite(U[keep]).sum())
            keep &= ~bad
        raise DegenerateGeometryError("start-up snapshot: too many outliers")

    def _to_body(self, sol, t_s: float, scale: float = 1.0) -> InitialState:
        cfg = self.config
        # body pose: world_T_body = world_T_sensor * sensor_T_body
        R_bs, t_bs = cfg.body_R_sensor, cfg.body_t_sensor_m
        R_b = sol.R @ R_bs.T
        t_b = sol.t - R_b @ t_bs
        P = np.zeros((15, 15))
        Ad = gtsam.Pose3(gtsam.Rot3(R_bs), t_bs).AdjointMap()  # sensor -> body tangent
        P[:6, :6] = 4.0 * scale * Ad @ sol.covariance @ Ad.T
        P[0:3, 0:3] += self.motion_sigmas[0] ** 2 * np.eye(3)
        P[3:6, 3:6] += self.motion_sigmas[1] ** 2 * np.eye(3)
        P[6:9, 6:9] = self.velocity_sigma**2 * np.eye(3)
        P[9:15, 9:15] = np.diag(bias_prior_sigmas(cfg.imu) ** 2)
        nav = gtsam.NavState(gtsam.Pose3(gtsam.Rot3(R_b), t_b), np.zeros(3))
        return InitialState(t_s, nav, gtsam.imuBias.ConstantBias(), P)
