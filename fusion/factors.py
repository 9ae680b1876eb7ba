"""How records become GTSAM factors: one definition for every graph of the project.

A state ``X(k), V(k), B(k)`` (pose, world velocity, IMU bias) per optical record, joined by
``CombinedImuFactor`` (IMU preintegration, bias random walk). Every record is then fused at
its own time exactly, with no interpolation model.

Optical factors are GTSAM built-ins (docs/design.md: Python CustomFactors are far slower):
each CCD reading is a ``GenericProjectionFactorCal3_S2`` of its 1-D pinhole with the second
image coordinate unweighted, each PSD impact point the same factor with the PSD's
intrinsics (``lumenpose.fusion.models``; exactness is tested). Anchors are ``Point3``
variables pinned by tight ``PriorFactorPoint3`` (sigma ``max(anchor_sigma_m, 1e-7)``).
Optical factors carry a Cauchy kernel (``robust_k``) against outliers.

Used by the smoothers (:mod:`lumenpose.fusion.graph`) and by the start-up graph
(:mod:`lumenpose.fusion.startup`).
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from lumenpose.sensors.records import CcdDetection, ImuSample

from .components import IMU
from .config import FusionConfig
from .epochs import GAP, WAIT, EpochReport, accepts, clipped, placement
from .imu import (
    gap_covariance,
    lag_covariance,
    preintegration_params,
    scale_error_covariance,
    segments_of,
    start_cursor,
)
from .marginals import NotAChainError, chain_marginals
from .models import models_for
from .models.ccd_reading import CcdReadingModel
from .results import EstimatedTrajectory


class Factors:
    """Builds the factors of one configuration (shared by both smoothers)."""

    def __init__(self, config: FusionConfig, custom_ccd: bool = False):
        self.config = config
        self.params = preintegration_params(config.imu, config.integration_sigma)
        self.models = models_for(config)
        #: each kind's stated noise scale (SensorSetup.noise_scale), looked up per record
        self._stated = {m.kind: config.require(m.kind).noise_scale for m in self.models.values()}
        if custom_ccd and CcdDetection in self.models:  # Python CustomFactors (benchmarks)
            self.models[CcdDetection] = CcdReadingModel(config, custom_factors=True)

    def priors(self, nav: gtsam.NavState, bias, P: np.ndarray, k: int = 0) -> list:
        """Priors on state ``k``: ``nav``, ``bias`` with the (15, 15) covariance ``P``'s
        diagonal blocks."""
        return [
            gtsam.PriorFactorPose3(
                X(k), nav.pose(), gtsam.noiseModel.Gaussian.Covariance(P[0:6, 0:6])
            ),
            gtsam.PriorFactorVector(
                V(k), nav.velocity(), gtsam.noiseModel.Gaussian.Covariance(P[6:9, 6:9])
            ),
            gtsam.PriorFactorConstantBias(
                B(k), bias, gtsam.noiseModel.Gaussian.Covariance(P[9:15, 9:15])
            ),
        ]

    def imu(self, k: int, pim, gap_s: float = 0.0, lag_var: tuple = (0.0, 0.0), q: float = 1.0):
        """``CombinedImuFactor`` with the PIM's full covariance plus the unmodelled scale
        errors' (:func:`~lumenpose.fusion.imu.scale_error_covariance`), plus the IMU gap's noise
        for ``gap_s`` seconds of held sample (:func:`~lumenpose.fusion.imu.gap_covariance`,
        as the EKF adds it), plus a filtered IMU's lag's (``lag_var``,
        :func:`~lumenpose.fusion.imu.lag_covariance`); the PIM's share times the
        process-noise scale ``q`` (the EKF's ``Q_eff = q Q``). GTSAM's constructor takes a "smart"
        Gaussian, which turns Diagonal when every off-diagonal entry is below 1e-9
        (absolute), as over a few ms of IMU: the theta-p-v correlations were lost (docs/design.md
        pitfall); this keeps them."""
        c = self.config
        f = gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim)
        cov = q * pim.residualCovariance()
        cov = cov + scale_error_covariance(pim, c.gyro_scale_sigma, c.accel_scale_sigma)
        if gap_s > 0:
            cov = cov + gap_covariance(gap_s, c.gap_gyro_sigma_rad_s, c.gap_accel_sigma_m_s2)
        if lag_var != (0.0, 0.0):
            cov = cov + lag_covariance(lag_var, pim.deltaTij())
        return f.cloneWithNewNoiseModel(gtsam.noiseModel.Gaussian.Covariance(cov, False))

    def optical(self, record, pose_key: int, anchor_key, accepted=None, scales=None,
                at=None) -> list:  # fmt: skip
        """Factors of one optical record, by its model; ``anchor_key(model, anchor_id) ->
        key`` (the graph adds the model's anchor variable the first time);
        ``accepted``: the readings to use (None: all); ``scales``: each sensor kind's
        noise scale (:mod:`lumenpose.fusion.adaptive`; None, or a kind not in it: its
        sensor's ``noise_scale``, 1 as stated); ``at``: the body pose ``(R, t)`` of the
        state's initial value (a model may weigh by it)."""
        model = self.models[type(record)]
        stated = self._stated[model.kind]
        scale = stated if scales is None else scales.get(model.kind, stated)
        keys = None if anchor_key is None else (lambda aid: anchor_key(model, aid))
        return model.factors(record, pose_key, keys, accepted, scale, at=at)


class EpochImu:
    """The IMU samples of one epoch -> its PIM and the IMU gap in it, through the EKF's
    :class:`~lumenpose.fusion.imu.ImuCursor` (the same segments, the same gap seconds,
    whose noise goes into the factor: a hold is no IMU measurement). The samples added
    are cut into segments in one compiled call (:func:`~lumenpose.fusion.imu.segments_of`)
    when the cursor or the PIM is next asked for."""

    def __init__(self, F: Factors, t_s: float, last: ImuSample | None = None):
        self.F = F
        self._cursor = start_cursor(F.config, t_s, last)
        self.has_imu = last is not None
        self.segments: list[np.ndarray] = []  # (k, 7) each: [accel, gyro, dt] per segment
        self._added: list[ImuSample] = []

    @property
    def cursor(self):
        """The cursor, every sample added integrated into it."""
        self._cut()
        return self._cursor

    def add(self, r: ImuSample) -> None:
        self._added.append(r)
        self.has_imu = True

    def _cut(self) -> None:
        added = self._added
        if not added:
            return
        self._added = []
        t = np.fromiter((r.t_s for r in added), float, len(added))
        a = np.array([r.accel_m_s2 for r in added])
        w = np.array([r.gyro_rad_s for r in added])
        self.segments.append(segments_of(self._cursor.s, t, a, w))

    def pim_to(
        self, t_s: float, bias, closing: ImuSample | None = None
    ) -> tuple[gtsam.PreintegratedCombinedMeasurements, float, tuple[float, float]]:
        """``(pim, gap_s, lag_var)``: the epoch's PIM up to ``t_s`` (``closing``: the sample
        whose interval holds it; None: hold the newest), its gap seconds and its lag's
        variances (:meth:`Factors.imu`'s arguments); the next epoch starts empty."""
        cur = self.cursor
        if t_s > cur.t_s and self.has_imu:
            a, g, dt = cur.segment_to(t_s, closing)
            self.segments.append(np.concatenate([a, g, [dt]])[None])
        pim = gtsam.PreintegratedCombinedMeasurements(self.F.params, bias)
        for segs in self.segments:
            for row in segs.tolist():  # Python floats: cheaper to slice than array rows
                pim.integrateMeasurement(row[0:3], row[3:6], row[6])
        self.segments = []
        return pim, cur.take_gap(), cur.take_lag()


def append_state(traj: EstimatedTrajectory, t, values: gtsam.Values, k: int, cov) -> None:
    pose = values.atPose3(X(k))
    traj.append(
        t,
        pose.rotation().matrix(),
        pose.translation(),
        values.atVector(V(k)),
        values.atConstantBias(B(k)).vector(),
        cov,
    )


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
    report: EpochReport | None = None,
    q: float = 1.0,
    labels: list | None = None,
):
    """Graph and values: a state at each epoch of ``tr``, by the epoch rule
    (:mod:`lumenpose.fusion.epochs`) over the records ``recs`` (sorted).

    ``tr`` gives the states' times (the first: the start; each later one an optical
    record's stamp, :func:`~lumenpose.fusion.epochs.epoch_times`), their initial values and
    (epoch 0) the prior: initial values from the EKF for the batch, a hypothesis for the
    start-up graph, the truth for the CRB. ``gated``: only the readings ``tr.accepted``
    marks get factors (else every reading, and the robust kernel alone judges them).
    ``scales``: each sensor's noise scale; ``q``: the IMU's process-noise scale.
    ``custom_ccd``: CCD readings as Python CustomFactors instead of the built-in
    equivalent. ``report``, if given, counts the states made and every record left out,
    by reason (:class:`EpochReport`). ``labels``, if given, gets each factor's noise group
    in graph order: its sensor kind, :data:`~lumenpose.fusion.components.IMU`, or None
    (priors: fixed weight), as :func:`lumenpose.fusion.components.estimate` takes them.
    """
    F = Factors(config, custom_ccd)
    report = EpochReport() if report is None else report
    times = list(tr.t_s)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    nav0 = gtsam.NavState(gtsam.Pose3(gtsam.Rot3(tr.R[0]), tr.p_m[0]), tr.v_m_s[0])
    bias0 = gtsam.imuBias.ConstantBias(tr.bias[0][:3], tr.bias[0][3:])
    tags = [] if labels is None else labels

    def add(f, tag) -> None:
        graph.add(f)
        tags.append(tag)

    for f in F.priors(nav0, bias0, tr.cov[0]):
        add(f, None)
    for k in range(len(times)):
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3(tr.R[k]), tr.p_m[k]))
        values.insert(V(k), tr.v_m_s[k])
        values.insert(B(k), gtsam.imuBias.ConstantBias(tr.bias[k][:3], tr.bias[k][3:]))

    def key(model, aid: int) -> int:
        k = model.anchor_symbol(aid)
        if not values.exists(k):
            values.insert(k, model.anchor_value(aid))
            add(model.anchor_prior(k, aid), None)
            for key_x, value, prior in model.anchor_extras(aid):
                values.insert(key_x, value)
                add(prior, None)
        return k

    k, last = 0, None
    for r in recs:  # the newest IMU sample at or before the start is held into the first
        if r.t_s > times[0]:  # epoch, as the EKF holds it (an instantaneous IMU's rate
            break  # at the start is that sample's)
        if type(r) is ImuSample and config.imu.in_range(r.gyro_rad_s, r.accel_m_s2):
            last = r
    imu = EpochImu(F, times[0], last)
    waiting: list = []  # states waiting for the IMU sample after them (rule 2)

    def add_epochs(closing: ImuSample | None) -> None:
        nonlocal k
        for r in waiting:
            bias = gtsam.imuBias.ConstantBias(tr.bias[k][:3], tr.bias[k][3:])
            k += 1
            add(F.imu(k, *imu.pim_to(r.t_s, bias, closing), q=q), IMU)
            acc = tr.accepted[k] if gated and k < len(tr.accepted) else None
            kind = F.models[type(r)].kind
            for f in F.optical(r, X(k), key, acc, scales, at=(tr.R[k], tr.p_m[k])):
                add(f, kind)
        waiting.clear()

    out_of_range = clipped(recs, config.imu)
    for r in recs:
        is_imu = type(r) is ImuSample
        if r.t_s < times[0] or (r.t_s == times[0] and not is_imu):
            report.before_start += not is_imu
            continue
        if (id(r) in out_of_range) if is_imu else not accepts(F.models, config, r):
            report.refused += 1
            continue
        if is_imu:
            if waiting and r.t_s > imu.cursor.t_s:
                add_epochs(r)
            imu.add(r)
            continue
        j = k + len(waiting) + 1
        if j >= len(times) or abs(r.t_s - times[j]) > 1e-12:
            report.not_in_epochs += 1  # the caller's epochs have no state here
            continue
        report.optical += 1
        cur = imu.cursor
        where = placement(r.t_s, cur.t_s, cur.t_real_s, config.imu_gap_s)
        if where == GAP:
            add_epochs(None)  # the records waiting before it, on the held sample
        waiting.append(r)
        if where != WAIT:
            add_epochs(None)
    add_epochs(None)
    report.states = k + 1
    return graph, values, times[: k + 1]
