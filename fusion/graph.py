"""GTSAM factor graphs: an online fixed-lag smoother and an offline batch smoother.

State placement: **a state per optical record** (CCD detection or PSD window), joined by
``CombinedImuFactor`` (IMU preintegration, bias random walk). Every record is then fused at
its own time exactly, with no interpolation model; the records come at 40-200 Hz, which
keeps a 1 s window at 40-200 states.

Optical factors are GTSAM built-ins (DESIGN.md: Python CustomFactors are far slower):
each CCD reading is a ``GenericProjectionFactorCal3_S2`` of its 1-D pinhole with the second
image coordinate unweighted, each PSD impact point the same factor with the PSD's
intrinsics (``lumenpose.fusion.models``; exactness is tested). Anchors are ``Point3``
variables pinned by tight ``PriorFactorPoint3`` (sigma ``max(anchor_sigma_m, 1e-7)``); in the
fixed-lag smoother an anchor key is re-stamped whenever observed and replaced by a fresh key
(a new "generation") after half a lag unseen, so no factor ever lands on a marginalised key.
Optical factors carry a Cauchy kernel (``robust_k``) against outliers.
"""

from __future__ import annotations

import math
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, L, V, X

from lumenpose.sensors.records import CcdDetection, ImuSample, time_order

from .config import FusionConfig
from .ekf import EkfEstimator
from .errors import LateRecordError
from .imu import gap_covariance, preintegration_params, scale_error_covariance, start_cursor
from .marginals import NotAChainError, chain_marginals
from .models import models_for
from .models.ccd_reading import CcdReadingModel
from .ordering import ReorderWindow
from .results import EstimatedTrajectory
from .startup import InitialState


class _Factors:
    """Builds the factors of one configuration (shared by both smoothers)."""

    def __init__(self, config: FusionConfig, custom_ccd: bool = False):
        self.config = config
        self.params = preintegration_params(config.imu, config.integration_sigma)
        self.models = models_for(config)
        if custom_ccd and CcdDetection in self.models:  # Python CustomFactors (benchmarks)
            self.models[CcdDetection] = CcdReadingModel(config, custom_factors=True)
        s = max(config.anchor_sigma_m, config.anchor_sigma_floor_m)
        self.anchor_noise = gtsam.noiseModel.Isotropic.Sigma(3, s)

    def priors(self, init: InitialState, k: int = 0) -> list:
        P = init.P
        return [
            gtsam.PriorFactorPose3(
                X(k), init.nav.pose(), gtsam.noiseModel.Gaussian.Covariance(P[0:6, 0:6])
            ),
            gtsam.PriorFactorVector(
                V(k), init.nav.velocity(), gtsam.noiseModel.Gaussian.Covariance(P[6:9, 6:9])
            ),
            gtsam.PriorFactorConstantBias(
                B(k), init.bias, gtsam.noiseModel.Gaussian.Covariance(P[9:15, 9:15])
            ),
        ]

    def imu(self, k: int, pim, gap_s: float = 0.0):
        """``CombinedImuFactor`` with the PIM's full covariance plus the unmodelled scale
        errors' (:func:`~lumenpose.fusion.imu.scale_error_covariance`), plus the IMU gap's noise
        for ``gap_s`` seconds of held sample (:func:`~lumenpose.fusion.imu.gap_covariance`,
        as the EKF adds it). GTSAM's constructor takes a "smart" Gaussian, which turns
        Diagonal when every off-diagonal entry is below 1e-9 (absolute), as over a few ms of
        IMU: the theta-p-v correlations were lost (DESIGN.md pitfall); this keeps them."""
        c = self.config
        f = gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim)
        cov = pim.residualCovariance()
        cov = cov + scale_error_covariance(pim, c.gyro_scale_sigma, c.accel_scale_sigma)
        if gap_s > 0:
            cov = cov + gap_covariance(gap_s, c.gap_gyro_sigma_rad_s, c.gap_accel_sigma_m_s2)
        return f.cloneWithNewNoiseModel(gtsam.noiseModel.Gaussian.Covariance(cov, False))

    def optical(self, record, pose_key: int, anchor_key, accepted=None, scales=None) -> list:
        """Factors of one optical record, by its model; ``anchor_key(anchor_id) -> key``;
        ``accepted``: the readings to use (None: all); ``scales``: each sensor kind's
        noise scale (:mod:`lumenpose.fusion.adaptive`; None: as stated)."""
        model = self.models[type(record)]
        scale = 1.0 if scales is None else scales.get(model.kind, 1.0)
        return model.factors(record, pose_key, anchor_key, accepted, scale)

    def anchor_prior(self, key: int, anchor_id: int):
        return gtsam.PriorFactorPoint3(
            key, self.config.layout.position(anchor_id), self.anchor_noise
        )


class _EpochImu:
    """The IMU samples of one epoch -> its PIM and the IMU gap in it, through the EKF's
    :class:`~lumenpose.fusion.imu.ImuCursor` (the same segments, the same gap seconds,
    whose noise goes into the factor: a hold is no IMU measurement)."""

    def __init__(self, F: _Factors, t_s: float, last: ImuSample | None = None):
        self.F = F
        self.cursor = start_cursor(F.config, t_s, last)
        self.has_imu = last is not None
        self.segments: list[tuple] = []

    def add(self, r: ImuSample) -> None:
        if r.t_s > self.cursor.t_s:
            self.segments.append(self.cursor.segment_to(r.t_s, r))
        self.has_imu = True

    def pim_to(self, t_s: float, bias, closing: ImuSample | None = None):
        """The epoch's PIM up to ``t_s`` (``closing``: the sample whose interval holds it;
        None: hold the newest) and its gap seconds; the next epoch starts empty."""
        if t_s > self.cursor.t_s and self.has_imu:
            self.segments.append(self.cursor.segment_to(t_s, closing))
        pim = gtsam.PreintegratedCombinedMeasurements(self.F.params, bias)
        for a, g, dt in self.segments:
            pim.integrateMeasurement(a, g, dt)
        self.segments = []
        return pim, self.cursor.take_gap()


def _append_state(traj: EstimatedTrajectory, t, values: gtsam.Values, k: int, cov) -> None:
    pose = values.atPose3(X(k))
    traj.append(
        t,
        pose.rotation().matrix(),
        pose.translation(),
        values.atVector(V(k)),
        values.atConstantBias(B(k)).vector(),
        cov,
    )


class BatchEstimator:
    """Offline Levenberg-Marquardt over a whole record list, initialised by the EKF."""

    def __init__(
        self,
        config: FusionConfig,
        initial: InitialState | None = None,
        max_iterations: int = 20,
        covariances: bool = True,
        gated: bool = False,
    ):
        """``gated``: only the readings the EKF's gate accepted get factors; by default
        every reading does, and the graph's robust kernel (``robust_k``) judges them
        against the graph's own estimate."""
        self.config = config
        self.gated = gated
        self.initial = initial
        self.max_iterations = max_iterations
        self.covariances = covariances
        self.records: list = []
        self.result: gtsam.Values | None = None
        self.graph: gtsam.NonlinearFactorGraph | None = None
        self.iterations = 0
        self.error_initial = self.error_final = float("nan")

    def process(self, record) -> None:
        self.records.append(record)

    def run(self, records=None, stage=None) -> EstimatedTrajectory:
        """Smooth every record given so far. ``stage(name)``, if given, is called as each
        stage starts: ``"ekf"`` (initial pass), ``"graph"``, ``"lm"``, ``"marginals"``."""
        stage = stage or (lambda _name: None)
        if records is not None:
            self.records.extend(records)
        recs = sorted(self.records, key=time_order)
        stage("ekf")
        ekf = EkfEstimator(self.config, self.initial)
        for r in recs:
            ekf.process(r)
        init_traj = ekf.trajectory()
        stage("graph")
        graph, values, times = build_batch_graph(
            self.config, recs, init_traj, gated=self.gated, scales=ekf.noise_scales
        )
        stage("lm")
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.max_iterations)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        self.error_initial = graph.error(values)
        self.result = opt.optimize()
        self.iterations = opt.iterations()
        self.error_final = graph.error(self.result)
        self.graph = graph
        traj = EstimatedTrajectory()
        covs = None
        if self.covariances:
            stage("marginals")
            covs = state_marginals(graph, self.result, len(times))
        for k, t in enumerate(times):
            cov = covs[k] if covs is not None else np.full((15, 15), np.nan)
            _append_state(traj, t, self.result, k, cov)
        self._ekf_initial = init_traj
        return traj


def state_marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n: int):
    """``(n, 15, 15)`` joint marginal covariances of ``[X(k), V(k), B(k)]``: in one sweep
    along the chain (:func:`lumenpose.fusion.marginals.chain_marginals`), or from GTSAM's
    ``Marginals`` for a graph that is no chain."""
    try:
        return chain_marginals(graph, values, n)
    except NotAChainError:
        return gtsam_state_marginals(graph, values, range(n))


def gtsam_state_marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, ks):
    """The joint marginals of ``[X(k), V(k), B(k)]`` for each ``k`` in ``ks`` from GTSAM's
    ``Marginals``, one query per state: the general way, and the sweep's reference."""
    marg = gtsam.Marginals(graph, values)
    keys = (gtsam.KeyVector([X(k), V(k), B(k)]) for k in ks)
    return np.array([marg.jointMarginalCovariance(kv).fullMatrix() for kv in keys])


def build_batch_graph(
    config: FusionConfig,
    recs,
    tr: EstimatedTrajectory,
    gated: bool = True,
    custom_ccd: bool = False,
    scales: dict | None = None,
):
    """Graph and values: a state per epoch of ``tr`` (an EKF run, or the truth for the CRB).

    ``tr`` gives the epoch times, the values, and (epoch 0) the prior; ``recs`` are sorted.
    ``gated``: only the readings the EKF's chi-square gate accepted get factors (else
    every reading, and the robust kernel alone judges them). ``scales``: each sensor's
    noise scale (the EKF's estimate). ``custom_ccd``: CCD readings as Python
    CustomFactors instead of the built-in equivalent.
    """
    F = _Factors(config, custom_ccd)
    times = list(tr.t_s)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    init = InitialState(
        times[0],
        gtsam.NavState(gtsam.Pose3(gtsam.Rot3(tr.R[0]), tr.p_m[0]), tr.v_m_s[0]),
        gtsam.imuBias.ConstantBias(tr.bias[0][:3], tr.bias[0][3:]),
        tr.cov[0],
    )
    for f in F.priors(init):
        graph.add(f)
    for k in range(len(times)):
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3(tr.R[k]), tr.p_m[k]))
        values.insert(V(k), tr.v_m_s[k])
        values.insert(B(k), gtsam.imuBias.ConstantBias(tr.bias[k][:3], tr.bias[k][3:]))
    anchors: set[int] = set()

    def key(aid: int) -> int:
        if aid not in anchors:
            anchors.add(aid)
            values.insert(L(aid), config.layout.position(aid))
            graph.add(F.anchor_prior(L(aid), aid))
        return L(aid)

    k, last = 0, None
    for r in recs:  # the newest IMU sample before the start is held into the first epoch
        if r.t_s >= times[0]:
            break
        if isinstance(r, ImuSample):
            last = r
    imu = _EpochImu(F, times[0], last)
    waiting: list = []  # epochs waiting for the IMU sample after them (as in the EKF)

    def add_epochs(closing: ImuSample | None) -> None:
        nonlocal k
        for r in waiting:
            bias = gtsam.imuBias.ConstantBias(tr.bias[k][:3], tr.bias[k][3:])
            k += 1
            graph.add(F.imu(k, *imu.pim_to(r.t_s, bias, closing)))
            acc = tr.accepted[k] if gated and k < len(tr.accepted) else None
            for f in F.optical(r, X(k), key, acc, scales):
                graph.add(f)
        waiting.clear()

    for r in recs:
        if r.t_s < times[0] or (r.t_s == times[0] and not isinstance(r, ImuSample)):
            continue
        if isinstance(r, ImuSample):
            if r.t_s > imu.cursor.t_s:
                add_epochs(r)
            imu.add(r)
            continue
        j = k + len(waiting) + 1
        if j >= len(times) or abs(r.t_s - times[j]) > 1e-12:
            continue  # an optical record the EKF did not make an epoch of
        waiting.append(r)
        if r.t_s - imu.cursor.t_real_s > config.imu_gap_s:
            add_epochs(None)  # an IMU gap: the EKF did not wait either
    add_epochs(None)
    return graph, values, times[: k + 1]


class FixedLagEstimator:
    """Online ``IncrementalFixedLagSmoother`` over the last ``lag_s`` seconds.

    An EKF runs alongside on the same records: it supplies the start-up, the initial guess
    of each new state, and the state to restart from if the smoother fails (an
    "Indeterminant linear system" poisons it; counted in ``resets``). Records wait
    ``reorder_s`` (a :class:`~lumenpose.fusion.ordering.ReorderWindow`) so that slightly
    out-of-order ones are inserted in time order; older ones raise
    :class:`~lumenpose.fusion.errors.LateRecordError`.

    The window moves in steps of ``config.lag_step_s``: every timestamp handed to the
    smoother is rounded down to a multiple of it, so states leave in bunches once a step
    instead of one per update: GTSAM's smoother re-eliminates the whole window whenever it
    marginalises (it orders the leaving keys first). Same estimates; the speed-up is in
    ``benchmarks/fusion_speed.py``.

    ``trajectory()`` gives each state's estimate as it leaves the window (taken just before
    the update that marginalises it: smoothed over the full lag; states still in the window
    at their newest estimate); ``online`` has the estimate of each state when it was added.
    """

    def __init__(
        self,
        config: FusionConfig,
        initial: InitialState | None = None,
        covariance_every: int = 200,
        record_online: bool = False,
    ):
        self.config = config
        self.F = _Factors(config)
        self.covariance_every = covariance_every  # pose marginal of every N-th state; 0: none
        self.record_online = record_online
        self._first_unharvested = 0
        self._window_t = -np.inf  # the smoother's newest (stepped) timestamp
        self._epochs: list[tuple] = []  # (record, index) of the epochs the EKF just made
        self.ekf = EkfEstimator(config, initial, on_epoch=self._epochs.append)
        self.online = EstimatedTrajectory()
        self._smoothed: dict[int, tuple] = {}
        self._window = ReorderWindow(config.reorder_s)
        self._t_applied = -np.inf
        self.resets = 0
        self.late_refused = 0
        self._k = -1
        self._times: dict[int, float] = {}
        self._smoother: Any = None  # a gtsam.IncrementalFixedLagSmoother once started
        self._last: ImuSample | None = None  # the newest IMU sample applied

    # -- public --------------------------------------------------------------------------
    def process(self, record) -> None:
        if record.t_s < self._t_applied:
            self.late_refused += 1
            raise LateRecordError(
                f"record at t={record.t_s:.6f} s arrived after the smoother "
                f"passed t={self._t_applied:.6f} s"
            )
        for r, _ in self._window.push(record):
            self._apply(r)

    def run(self, records) -> EstimatedTrajectory:
        for r in records:
            self.process(r)
        self.flush()
        return self.trajectory()

    def trajectory(self) -> EstimatedTrajectory:
        self._keep_window()
        traj = EstimatedTrajectory()
        for k in sorted(k for k, s in self._smoothed.items() if s is not None):
            t, (R, p, v, b, cov) = self._smoothed[k]
            traj.append(t, R, p, v, b, cov)
        return traj

    # -- internals -----------------------------------------------------------------------
    def _apply(self, r) -> None:
        """The record to the EKF; a state for each epoch it made (an IMU sample makes the
        epochs that waited for it, ``r`` closing their interval)."""
        self._t_applied = r.t_s
        try:
            self.ekf.process(r)
        finally:
            epochs, self._epochs[:] = list(self._epochs), []
        closing = r if isinstance(r, ImuSample) else None
        for record, i in epochs:
            if self._last is None:
                # no IMU sample yet: a state would hang on an IMU factor of zero length, an
                # indeterminate system; the graph starts at the first epoch after one
                continue
            if record is None or self._smoother is None:  # the EKF (re)started there
                self._reset_from_ekf(i)
            else:
                self._add_state(record, i, closing)
        if closing is not None:
            if self._smoother is not None:
                self._imu.add(r)
            self._last = r

    def flush(self) -> None:
        for r, _ in self._window.flush():
            self._apply(r)
        self.ekf.flush()  # the epochs still waiting for an IMU sample, on the held one
        epochs, self._epochs[:] = list(self._epochs), []
        for record, i in epochs:
            if record is not None and self._smoother is not None:
                self._add_state(record, i, None)

    def _keep_window(self) -> None:
        """Store the newest estimate of every state still in the window."""
        if self._smoother is None:
            return
        try:
            est = self._smoother.calculateEstimate()
        except RuntimeError:
            return
        for k in range(self._first_unharvested, self._k + 1):
            if k not in self._smoothed and est.exists(X(k)):
                self._smoothed[k] = (self._times[k], self._snapshot(est, k))
        self._first_unharvested = self._k + 1

    def _reset_from_ekf(self, i: int = -1) -> None:
        """A new graph at the EKF's epoch ``i``, its prior the EKF's state there."""
        self._keep_window()
        lag = self.config.lag_s
        isam = gtsam.ISAM2Params()
        isam.setFactorization(self.config.isam2_factorization)
        isam.relinearizeSkip = self.config.isam2_relinearize_skip
        isam.setRelinearizeThreshold(self.config.isam2_relinearize_threshold)
        gn = gtsam.ISAM2GaussNewtonParams()
        gn.setWildfireThreshold(self.config.isam2_wildfire_threshold)
        isam.setOptimizationParams(gn)
        self._smoother = gtsam.IncrementalFixedLagSmoother(lag, isam)
        nav, bias, P = self._ekf_epoch(i)
        self._k += 1
        k, t = self._k, self.ekf.trajectory().t_s[i]
        self._times[k] = t
        init = InitialState(t, nav, bias, P)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for f in self.F.priors(init, k):
            graph.add(f)
        values.insert(X(k), init.nav.pose())
        values.insert(V(k), init.nav.velocity())
        values.insert(B(k), init.bias)
        stamps = dict.fromkeys((X(k), V(k), B(k)), self._stamp(t))
        self._window_t = -np.inf
        self._anchor_keys: dict[int, tuple[int, float]] = {}
        self._generation = getattr(self, "_generation", 0) + 1
        self._smoother.update(graph, values, stamps)
        self._imu = _EpochImu(self.F, t, self._last)
        self._bias_i = init.bias
        self._record_online(k, t)

    def _anchor_key(self, aid: int, t: float, graph, values, stamps) -> int:
        if self.config.anchor_sigma_m > 0:  # surveyed anchors: one shared key per anchor
            prev = self._anchor_keys.get(aid)
            new = prev is None or t - prev[1] > 0.5 * self.config.lag_s
            if prev is None or new:
                self._generation += 1
                key = L(self._generation * 1000 + aid)
            else:
                key = prev[0]
        else:  # known anchors: a leaf key per observation keeps the graph a chain
            self._generation += 1
            key, new = L(self._generation * 1000 + aid), True
        if new:
            values.insert(key, self.config.layout.position(aid))
            graph.add(self.F.anchor_prior(key, aid))
        self._anchor_keys[aid] = (key, t)
        stamps[key] = self._stamp(t)
        return key

    def _stamp(self, t: float) -> float:
        """The timestamp the smoother sees: ``t`` rounded down to a ``lag_step_s`` multiple."""
        q = self.config.lag_step_s
        return math.floor(t / q) * q if q > 0 else t

    def _ekf_epoch(self, i: int):
        """``(NavState, ConstantBias, P)`` of the EKF's epoch ``i``."""
        tr = self.ekf.trajectory()
        pose = gtsam.Pose3(gtsam.Rot3(tr.R[i]), tr.p_m[i])
        bias = gtsam.imuBias.ConstantBias(tr.bias[i][:3], tr.bias[i][3:])
        return gtsam.NavState(pose, tr.v_m_s[i]), bias, np.array(tr.cov[i], dtype=float)

    def _add_state(self, r, i: int, closing: ImuSample | None) -> None:
        """A state for the EKF's epoch ``i`` (of record ``r``): its IMU factor (``closing``:
        the sample after it), its optical factors, the EKF's estimate as initial guess."""
        self._k += 1
        k, t = self._k, r.t_s
        self._times[k] = t
        graph, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
        graph.add(self.F.imu(k, *self._imu.pim_to(t, self._bias_i, closing)))
        nav, bias, _ = self._ekf_epoch(i)
        scales = self.ekf.noise_scales
        values.insert(X(k), nav.pose())
        values.insert(V(k), nav.velocity())
        values.insert(B(k), bias)
        stamps.update(dict.fromkeys((X(k), V(k), B(k)), self._stamp(t)))
        for f in self.F.optical(  # every reading: the robust kernel judges them
            r, X(k), lambda a: self._anchor_key(a, t, graph, values, stamps), None, scales
        ):
            graph.add(f)
        self._harvest(stamps[X(k)])
        try:
            self._smoother.update(graph, values, stamps)
            self._record_online(k, t)  # solves the window: may raise as well
        except RuntimeError as exc:
            self.resets += 1
            self.last_error = str(exc)
            self._reset_from_ekf(i)
            return
        self._bias_i = bias

    def _harvest(self, stamp: float) -> None:
        """Before an update that moves the window, keep the estimates of the states it will
        marginalise (the smoother drops keys stamped before ``newest - lag_s``; the test
        here takes a hair more, so none is missed to rounding)."""
        if stamp <= self._window_t:
            return
        self._window_t = stamp
        edge = stamp - self.config.lag_s + 1e-9
        due = []
        for j in range(self._first_unharvested, self._k):
            if self._stamp(self._times[j]) > edge:
                break
            if j not in self._smoothed:
                due.append(j)
        if not due:
            return
        try:
            est = self._smoother.calculateEstimate()
        except RuntimeError:
            return
        for j in due:
            if est.exists(X(j)):
                self._smoothed[j] = (self._times[j], self._snapshot(est, j))
        self._first_unharvested = due[-1] + 1

    def _snapshot(self, est: gtsam.Values, k: int):
        """``(R, p, v, bias, cov)`` of state ``k``; cov: pose block of every N-th state."""
        cov = np.full((15, 15), np.nan)
        n = self.covariance_every
        if n and k % n == 0:
            try:
                cov[0:6, 0:6] = self._smoother.marginalCovariance(X(k))
            except RuntimeError:
                pass
        pose = est.atPose3(X(k))
        return (
            pose.rotation().matrix(),
            pose.translation(),
            est.atVector(V(k)),
            est.atConstantBias(B(k)).vector(),
            cov,
        )

    def _record_online(self, k: int, t: float) -> None:
        if not self.record_online:
            return
        pose = self._smoother.calculateEstimatePose3(X(k))
        self.online.append(
            t,
            pose.rotation().matrix(),
            pose.translation(),
            np.full(3, np.nan),
            np.full(6, np.nan),
            np.full((15, 15), np.nan),
        )
