"""Evaluation against ground truth: ATE, RPE, NEES and the Cramer-Rao bound.

Errors use the estimators' tangent (GTSAM's right perturbation): for an estimate
``(R, p)`` of the truth ``(R_t, p_t)``, ``e = [Log(R_t^T R), R_t^T (p - p_t)]``; the world
frame is fixed by the anchors, so no alignment is applied (absolute errors).

The Cramer-Rao bound is the batch graph (the same factors, Gaussian noise, no robust kernel)
linearised at the truth: its marginal pose covariances bound any unbiased smoother's; a
filter, which sees only the past, cannot reach them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from lumenpose.fusion import chi2
from lumenpose.sensors.frames import so3_log
from lumenpose.sensors.records import Record, time_order

from .config import FusionConfig
from .factors import build_batch_graph, state_marginals
from .results import EstimatedTrajectory

TruthFn = Callable[[float], tuple]  # t -> (R, p, v, gyro_bias, accel_bias)


def pose_error(R_true, p_true, R, p) -> np.ndarray:
    """``[dtheta, dp]`` (6,) of pose ``(R, p)`` against the truth, in the truth's body
    frame: the ``Pose3`` tangent every covariance here is in (to first order)."""
    return np.concatenate([so3_log(R_true.T @ R), R_true.T @ (p - p_true)])


def pose_errors(
    traj: EstimatedTrajectory, truth: TruthFn, t_min_s: float = -np.inf, t_max_s: float = np.inf
):
    """``(t (N,), e (N, 6), cov (N, 6, 6))`` for epochs in ``[t_min_s, t_max_s]``."""
    ts, es, cs = [], [], []
    for t, R, p, c in zip(traj.t_s, traj.R, traj.p_m, traj.cov, strict=True):
        if t < t_min_s or t > t_max_s:
            continue
        Rt, pt = truth(t)[:2]
        es.append(pose_error(Rt, pt, R, p))
        ts.append(t)
        cs.append(np.asarray(c)[:6, :6] if np.ndim(c) == 2 else np.full((6, 6), np.nan))
    return np.asarray(ts), np.asarray(es).reshape(-1, 6), np.asarray(cs).reshape(-1, 6, 6)


@dataclass(frozen=True)
class Accuracy:
    n: int
    pos_rmse_m: float
    att_rmse_rad: float
    pos_mean_m: float
    pos_max_m: float
    nees_mean: float  # pose NEES (6 dof) averaged over epochs with a covariance
    nees_n: int


def ate(
    traj: EstimatedTrajectory, truth: TruthFn, t_min_s: float = -np.inf, t_max_s: float = np.inf
) -> Accuracy:
    """Absolute trajectory error (RMSE of position and attitude) and the mean pose NEES,
    over the epochs in ``[t_min_s, t_max_s]`` (``t_max_s``: where the truth ends)."""
    _, e, c = pose_errors(traj, truth, t_min_s, t_max_s)
    if len(e) == 0:
        return Accuracy(0, np.nan, np.nan, np.nan, np.nan, np.nan, 0)
    pos = np.linalg.norm(e[:, 3:], axis=1)
    att = np.linalg.norm(e[:, :3], axis=1)
    ok = np.all(np.isfinite(c.reshape(len(c), -1)), axis=1)
    nees = []
    for ei, ci in zip(e[ok], c[ok], strict=True):
        try:
            nees.append(float(ei @ np.linalg.solve(ci, ei)))
        except np.linalg.LinAlgError:
            continue
    return Accuracy(
        len(e),
        float(np.sqrt(np.mean(pos**2))),
        float(np.sqrt(np.mean(att**2))),
        float(pos.mean()),
        float(pos.max()),
        float(np.mean(nees)) if nees else np.nan,
        len(nees),
    )


def rpe(
    traj: EstimatedTrajectory, truth: TruthFn, delta_s: float = 1.0, t_min_s: float = -np.inf
) -> tuple[float, float]:
    """Relative pose error over ``delta_s``: RMSE of translation (m) and rotation (rad) of
    ``(T_t,i^-1 T_t,j)^-1 (T_i^-1 T_j)`` for epoch pairs ``delta_s`` apart."""
    t = traj.times
    keep = np.flatnonzero(t >= t_min_s)
    tr_e, rot_e = [], []
    for i in keep:
        j = int(np.searchsorted(t, t[i] + delta_s))
        if j >= len(t):
            break
        Ri, pi, Rj, pj = traj.R[i], traj.p_m[i], traj.R[j], traj.p_m[j]
        Rti, pti = truth(t[i])[:2]
        Rtj, ptj = truth(t[j])[:2]
        dR, dp = Ri.T @ Rj, Ri.T @ (pj - pi)
        dRt, dpt = Rti.T @ Rtj, Rti.T @ (ptj - pti)
        tr_e.append(np.linalg.norm(dp - dpt))
        rot_e.append(np.linalg.norm(so3_log(dRt.T @ dR)))
    if not tr_e:
        return np.nan, np.nan
    return float(np.sqrt(np.mean(np.square(tr_e)))), float(np.sqrt(np.mean(np.square(rot_e))))


def nees_band(n_runs: int, dof: int = 6, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided band of the NEES averaged over ``n_runs`` Monte-Carlo runs at one epoch."""
    a = (1 - probability) / 2
    return float(chi2.ppf(a, dof * n_runs)) / n_runs, float(chi2.ppf(1 - a, dof * n_runs)) / n_runs


def truth_trajectory(times, truth: TruthFn, P0: np.ndarray) -> EstimatedTrajectory:
    """The truth at ``times`` as a trajectory (``P0`` as the covariance of epoch 0)."""
    tr = EstimatedTrajectory()
    for k, t in enumerate(times):
        R, p, v, bg, ba = truth(t)
        tr.append(t, R, p, v, np.concatenate([ba, bg]), P0 if k == 0 else np.full((15, 15), np.nan))
    return tr


def cramer_rao(
    config: FusionConfig, records, times, truth: TruthFn, P0: np.ndarray
) -> EstimatedTrajectory:
    """CRB trajectory: the truth at ``times`` with the batch graph's marginal pose
    covariances linearised at the truth (Gaussian factors, prior ``P0`` on epoch 0)."""
    cfg = replace(config, robust_k=None)
    recs = sorted(records, key=time_order)
    tt = truth_trajectory(times, truth, P0)
    graph, values, used = build_batch_graph(cfg, recs, tt, gated=False)
    covs = state_marginals(graph, values, len(used))
    out = EstimatedTrajectory()
    for k, t in enumerate(used):
        cov = np.zeros((15, 15))
        cov[:6, :6] = covs[k][:6, :6]  # the pose block of the joint marginal
        out.append(t, tt.R[k], tt.p_m[k], tt.v_m_s[k], tt.bias[k], cov)
    return out


def bound_rms(crb: EstimatedTrajectory, t_min_s: float = -np.inf) -> tuple[float, float]:
    """RMS position (m) and attitude (rad) sigma of a CRB trajectory: the RMSE floor."""
    t = crb.times
    C = crb.pose_covariances()[t >= t_min_s]
    return (
        float(np.sqrt(np.mean(np.trace(C[:, 3:, 3:], axis1=1, axis2=2)))),
        float(np.sqrt(np.mean(np.trace(C[:, :3, :3], axis1=1, axis2=2)))),
    )


def filtering_bound(scenario_config, seed: int, config: FusionConfig) -> EstimatedTrajectory:
    """The causal bound: the EKF's covariance recursion along the truth.

    The scenario is simulated again with a perfect IMU and every optical value replaced by
    its exact prediction at the true pose; the EKF, started at the truth (sigmas as the
    snapshot start-up's), then sees zero innovations, linearises at the truth, and its ``P``
    is the Kalman posterior of the system linearised along the truth - the filtering
    Cramer-Rao bound (Gaussian case; Tichavsky, Muravchik & Nehorai 1998) of any estimator
    that uses only past records. :func:`cramer_rao` (the batch graph) is the smoothing
    bound, which a filter cannot reach: the EKF's RMSE is judged against this one."""
    from lumenpose.sensors import registry
    from lumenpose.sensors.imu import ImuSpec
    from lumenpose.sensors.records import ImuSample
    from lumenpose.sensors.scenario import simulate

    from .ekf import EkfEstimator
    from .imu import bias_prior_sigmas
    from .startup import initial_state_from_truth

    sc = simulate(replace(scenario_config, imu=ImuSpec.ideal()), seed)
    exact: list[Record] = []
    for r in sc.records:  # each reading as its kind predicts it at the true pose
        if isinstance(r, ImuSample):
            exact.append(r)
            continue
        kind = registry.of_record(r)
        if kind is None or kind.exact is None:
            raise TypeError(f"{type(r).__name__}: its kind has no noise-free reading")
        exact.append(kind.exact(r, sc, *scenario_config.trajectory.pose(r.t_s)))
    t0 = next(r.t_s for r in exact if not isinstance(r, ImuSample))
    st = scenario_config.trajectory.state(t0)
    c = config
    sig = np.r_[
        [c.init_motion_sigma_rad] * 3,
        [c.init_motion_sigma_m] * 3,
        [c.init_velocity_sigma_m_s] * 3,
        bias_prior_sigmas(c.imu),
    ]
    ekf = EkfEstimator(c, initial_state_from_truth(t0, st.R, st.p_m, st.v_m_s, sig))
    return ekf.run([r for r in exact if r.t_s > t0])
