"""Continuous pose from a smoother's states: the pose at any time between two states, by IMU
prediction from the state before it, corrected towards the state after it.

Between states ``k`` and ``k+1`` (times ``t_k < t < t_k+1``) the IMU samples give, through
the estimators' own preintegration (:class:`~lumenpose.fusion.factors.EpochImu`, the same
segments and sample semantics), the prediction ``x_t = f(x_k)`` and on to
``x_k+1 = g(x_t)``, linearised in the EKF's 15-dim error state ``[dtheta, dp (body),
dv (world), db_acc, db_gyro]`` (:func:`~lumenpose.fusion.imu.epoch_transition`)::

    dx_t   = w1,              w1 ~ N(0, Q1)        (prediction noise k -> t)
    dx_k+1 = Phi2 dx_t + w2,  w2 ~ N(0, Q2)        (t -> k+1)

The smoothed ``x_k+1`` differs from the prediction by ``delta = x_k+1 [-] g(f(x_k))``;
conditioning on it (the Gaussian conditional of ``dx_t`` given ``dx_k+1 = delta``):

    dx_t = K delta,   K = Q1 Phi2^T (Phi2 Q1 Phi2^T + Q2)^-1

so that the output meets both states and never jumps at a state. The covariance is the
forward prediction's, ``Phi1 P_k Phi1^T + Q1`` (``P_k`` the state's marginal): an upper
bound, as it leaves out what the state after adds.
"""

from __future__ import annotations

import bisect

import gtsam
import numpy as np

from lumenpose.sensors.records import ImuSample

from .config import FusionConfig
from .factors import EpochImu, Factors
from .imu import epoch_transition
from .results import EstimatedTrajectory


def _nav(traj: EstimatedTrajectory, k: int):
    pose = gtsam.Pose3(gtsam.Rot3(traj.R[k]), traj.p_m[k])
    b = traj.bias[k]
    return gtsam.NavState(pose, traj.v_m_s[k]), gtsam.imuBias.ConstantBias(b[:3], b[3:])


def _local(nav: gtsam.NavState, bias, nav1: gtsam.NavState, bias1) -> np.ndarray:
    """``x1 [-] x`` in the error state (the inverse of the EKF's retraction)."""
    return np.concatenate(
        [
            nav.pose().localCoordinates(nav1.pose()),
            nav1.velocity() - nav.velocity(),
            bias1.vector() - bias.vector(),
        ]
    )


def _retract(nav: gtsam.NavState, bias, dx: np.ndarray):
    pose = nav.pose().retract(dx[0:6])
    return gtsam.NavState(pose, nav.velocity() + dx[6:9]), bias.retract(dx[9:15])


def poses_at(
    traj: EstimatedTrajectory, records, config: FusionConfig, times
) -> EstimatedTrajectory:
    """The pose (and velocity, bias, covariance) at each of ``times`` inside the span of
    ``traj``'s states, from the IMU samples among ``records`` (module docstring). A time
    at a state gives that state; times outside the span are left out."""
    t_states = np.asarray(traj.t_s)
    times = np.sort(np.asarray(times, dtype=float))
    times = times[(times >= t_states[0]) & (times <= t_states[-1])]
    imu = sorted((r for r in records if type(r) is ImuSample), key=lambda r: r.t_s)
    t_imu = [r.t_s for r in imu]
    F = Factors(config)
    out = EstimatedTrajectory()
    for k in np.unique(np.searchsorted(t_states, times, side="right") - 1):
        t0 = t_states[k]
        want = times[(times >= t0) & ((times < t_states[k + 1]) if k + 1 < len(traj) else True)]
        if k + 1 == len(traj):  # the last state itself
            out.append(t0, traj.R[k], traj.p_m[k], traj.v_m_s[k], traj.bias[k], traj.cov[k])
            continue
        _interval(out, traj, k, want, imu, t_imu, F)
    return out


def _interval(out, traj, k: int, want, imu, t_imu, F: Factors) -> None:
    """The poses at ``want`` (in ``[t_k, t_k+1)``) between states ``k`` and ``k+1``."""
    nav_k, bias = _nav(traj, k)
    t1 = traj.t_s[k + 1]
    i = bisect.bisect_right(t_imu, traj.t_s[k])  # the first sample after the state
    ep = EpochImu(F, traj.t_s[k], imu[i - 1] if i > 0 else None)
    nav, Phi, Q = nav_k, np.eye(15), np.zeros((15, 15))
    steps = []  # (t, nav_t, Phi1, Q1) from state k
    for t in [*want, t1]:
        if t > ep.cursor.t_s:
            while i < len(imu) and t_imu[i] < t:
                ep.add(imu[i])
                i += 1
            closing = imu[i] if i < len(imu) else None
            pim, *_ = ep.pim_to(t, bias, closing)
            nav, Phi_s, Q_s = epoch_transition(pim, nav, bias)
            Phi, Q = Phi_s @ Phi, Phi_s @ Q @ Phi_s.T + Q_s
        steps.append((t, nav, Phi, Q))
    _, nav_pred, Phi_all, Q_all = steps.pop()
    nav1, bias1 = _nav(traj, k + 1)
    delta = _local(nav_pred, bias, nav1, bias1)
    P_k = traj.cov[k]
    w = np.linalg.solve(Q_all, delta)  # Phi2 Q1 Phi2^T + Q2 = Q_all: the chain k -> k+1
    for t, nav_t, Phi1, Q1 in steps:
        Phi2 = Phi_all @ np.linalg.inv(Phi1)  # t -> k+1
        dx = Q1 @ Phi2.T @ w
        nav_c, bias_c = _retract(nav_t, bias, dx)
        cov = Phi1 @ P_k @ Phi1.T + Q1
        pose = nav_c.pose()
        out.append(t, pose.rotation().matrix(), pose.translation(), nav_c.velocity(),
                   bias_c.vector(), cov)  # fmt: skip
