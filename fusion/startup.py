"""Start-up: the first state from a small IMU-aided graph over the first records.

Every record before the start goes to :class:`GraphInitializer`. Once its optical records
span ``init_window_s`` (a restart: ``restart_window_s``) and an IMU sample closes the last
of them, it tries:

1. **Hypotheses** for the pose at the window's start, from the records of its first
   ``init_window_s``, as if the agent had stood still: CCD, the one-stage ML snapshot
   (seed 000) seeded by triangulation where anchors are read by three units, and by the
   gravity-levelled solve (:func:`~lumenpose.fusion.snapshot.ccd_levelled_pose`, the up
   axis from the mean specific force) where they are not; PSD, PnP on each emitter's mean
   impact point (seed 001). Distinct local minima are kept: a symmetric layout seen from
   its centre has two yaws that fit equally well.
2. **A graph** per hypothesis (:func:`~lumenpose.fusion.factors.build_batch_graph`): a
   state per optical record, IMU factors between them, the hypothesis as a loose prior on
   the first state (``init_motion_sigma_*``, ``init_velocity_sigma_m_s``, the IMU's
   turn-on bias sigmas), initial values dead-reckoned from it. Levenberg-Marquardt
   without a robust kernel first (far from the solution a redescending kernel mutes every
   reading; Marquardt's diagonal damping, and a solve that does not converge starts
   nothing), then the readings' noise scale from their own residuals (their factors'
   ``2 E / (n - 6)`` over the ``n`` scalar readings; the prior's residual is no evidence of
   it) and a second solve with it, the Cauchy kernel (``robust_k``) and the prior centred
   on the first solve's first state. Where the ML snapshot is singular (a few anchors,
   none read by three units), a gravity-levelled seed is itself a hypothesis.
3. **Acceptance**: the best graph beats every other hypothesis by ``AMBIGUITY_CHI2`` (in
   units of its noise scale), and the last state's marginal covariance is within
   ``init_max_sigma_m``, ``init_max_sigma_rad`` and ``init_max_sigma_m_s`` (the data, not
   the prior, determine it). The filter then starts at the last state with that marginal
   covariance and the noise scale; the records after it are handed back
   (:meth:`GraphInitializer.handover`).

Otherwise the window grows with the records (up to ``init_max_window_s``, then slides) and
the next try waits ``window / 2`` of new data: a start or restart never uses a window that
cannot determine the state. Without IMU samples the snapshot alone starts the filter, its
covariance widened by the motion sigmas, as if the agent were at rest.
"""

from __future__ import annotations

import bisect
from collections import Counter
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from lumenpose.sensors.frames import so3_log
from lumenpose.sensors.imu import GRAVITY_M_S2
from lumenpose.sensors.records import (
    ImuSample,
    time_order,
)

from .config import FusionConfig
from .errors import DegenerateGeometryError
from .factors import build_batch_graph, state_marginals
from .imu import bias_prior_sigmas
from .models import models_for
from .models.base import Snapshot, SnapshotContext
from .results import EstimatedTrajectory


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


class GraphInitializer:
    """Feed every record before the start; :meth:`add` returns the
    :class:`InitialState` once the start-up graph determines it (module docstring)."""

    OUTLIER_SIGMA = 8.0  # snapshot: a detection this far off the robust scale is dropped
    AMBIGUITY_CHI2 = 25.0  # the best hypothesis must beat the next by this (x noise scale)
    MAX_HYPOTHESES = 3
    LM_ITERATIONS = 300
    #: a solve has converged once an iteration lowers the cost by less than this fraction
    #: (GTSAM's default 1e-5 let a restart's graph creep 140 iterations for a chi2 change
    #: of 0.4, at ~2 ms each, in the node's loop; 1e-4 halves that; 1e-3 left a restart
    #: 1.4 mm off: test_a_restart_waits_for_a_window_that_determines_the_state)
    LM_RELATIVE_TOL = 1e-4

    #: an IMU sample beyond these says the agent moves (a first start then takes the
    #: restart's parameters): rotation rate, and specific force off gravity
    MOVING_RAD_S = 0.5
    MOVING_M_S2 = 2.0

    def __init__(self, config: FusionConfig, restart: bool = False):
        """``restart``, or an IMU sample that shows motion (a node that joins an agent in
        flight): the agent may be moving fast, so a short first window
        (``restart_window_s``) and wide velocity and motion sigmas; else the first
        start's (``init_*``: a snapshot over 0.2 s of a 2 m/s, 200 deg/s flight is 0.4 m
        and 40 degrees off, and its graphs cost seconds to fail)."""
        self.config = config = config.with_stations_fixed()
        self._models = models_for(config)
        self.moving = False
        self._params(restart)
        self.optical: list = []  # in time order
        self.imu: list[ImuSample] = []  # in time order
        self.result: InitialState | None = None
        self.failures: Counter = Counter()  # why a try did not start: its cause
        self._next_try_s = -np.inf
        self.last_failure = ""

    def _params(self, moving: bool) -> None:
        c = self.config
        self.moving = moving
        if moving:
            self.window_s = c.restart_window_s
            self.velocity_sigma = c.restart_velocity_sigma_m_s
            self.motion_sigmas = (c.restart_motion_sigma_rad, c.restart_motion_sigma_m)
        else:
            self.window_s = c.init_window_s
            self.velocity_sigma = c.init_velocity_sigma_m_s
            self.motion_sigmas = (c.init_motion_sigma_rad, c.init_motion_sigma_m)

    # -- feeding -------------------------------------------------------------------------
    def add(self, record) -> InitialState | None:
        """Take one record (any order); the start-up state once determined, else None."""
        if isinstance(record, ImuSample):
            if not self.moving and self._shows_motion(record):
                self._params(moving=True)
            _insort(self.imu, record)
        else:
            _insort(self.optical, record)
        self._slide()
        if not self._due(record):
            return None
        try:
            self.result = self._solve()
        except (DegenerateGeometryError, np.linalg.LinAlgError, ValueError, RuntimeError) as e:
            self.failures[type(e).__name__] += 1
            self.last_failure = str(e)
            return None
        return self.result

    def handover(self) -> tuple[ImuSample | None, list]:
        """After a start: the newest IMU sample at or before the start (the filter's
        cursor holds it) and the records after the start, in time order."""
        assert self.result is not None
        t = self.result.t_s
        held = [s for s in self.imu if s.t_s <= t]
        later = [r for r in self.imu + self.optical if r.t_s > t]
        return (held[-1] if held else None), sorted(later, key=time_order)

    def _shows_motion(self, s: ImuSample) -> bool:
        return bool(
            np.linalg.norm(s.gyro_rad_s) > self.MOVING_RAD_S
            or abs(np.linalg.norm(s.accel_m_s2) - GRAVITY_M_S2) > self.MOVING_M_S2
        )

    def _slide(self) -> None:
        newest = max(r[-1].t_s for r in (self.optical, self.imu) if r)
        edge = newest - self.config.init_max_window_s
        while self.optical and self.optical[0].t_s < edge:
            self.optical.pop(0)
        while len(self.imu) > 1 and self.imu[1].t_s < edge:
            self.imu.pop(0)  # keep one sample before the window: the first state's

    def _due(self, record) -> bool:
        """A try: the window is long enough, the last try's wait is over, and the last
        optical record is closed by an IMU sample (or the IMU is in a gap: none to wait
        for)."""
        opt = self.optical
        if not opt or opt[-1].t_s - opt[0].t_s < self.window_s or opt[-1].t_s < self._next_try_s:
            return False
        if isinstance(record, ImuSample):
            return record.t_s > opt[-1].t_s and record is self.imu[-1]
        return not self.imu or record.t_s - self.imu[-1].t_s > self.config.imu_gap_s

    # -- solving -------------------------------------------------------------------------
    def _solve(self) -> InitialState:
        """The start from the shortest window ending at the newest optical record that
        determines it: ``window_s``, doubled while not, up to every record held."""
        opt = self.optical
        self._next_try_s = opt[-1].t_s + self.window_s
        if not self.imu or self.imu[-1].t_s < opt[0].t_s:  # no IMU: the snapshot, at rest
            return self._at_rest()
        # the optical records the IMU covers (it may lag behind them), and the IMU up to
        # the sample that closes the last of them: what arrived later (records late, or
        # early) must not change the start
        opt = [r for r in opt if r.t_s < self.imu[-1].t_s]
        if not opt or opt[-1].t_s - opt[0].t_s < self.window_s:
            raise DegenerateGeometryError("start-up: the IMU does not cover the window yet")
        t_last = opt[-1].t_s
        closing = next(i for i, s in enumerate(self.imu) if s.t_s > t_last)
        imu = self.imu[: closing + 1]
        span = t_last - opt[0].t_s
        w = self.window_s
        while True:
            self._next_try_s = self.optical[-1].t_s + max(self.window_s, 0.25 * w)
            try:
                return self._solve_window(imu, [r for r in opt if r.t_s >= t_last - w])
            except DegenerateGeometryError:
                if w >= span:
                    raise
            w = min(2.0 * w, span)

    def _solve_window(self, imu: list[ImuSample], opt: list) -> InitialState:
        t0 = self._first_state_time(imu, opt[0].t_s)
        opt = [r for r in opt if r.t_s > t0]
        if not opt:
            raise DegenerateGeometryError("start-up: no optical record after the first state")
        rtype, hyps = self._hypotheses_from_start(imu, t0, opt)
        opt = [r for r in opt if type(r) is rtype]  # the others join once the filter runs
        recs = sorted([s for s in imu if s.t_s >= t0] + opt, key=time_order)
        model = self._models[rtype]
        solved = sorted((self._graph(model, h, t0, recs, opt) for h in hyps), key=lambda g: g[0])
        cost, init = solved[0][0], solved[0][1]
        scale = max(init.noise_scales.values(), default=1.0)
        if len(solved) > 1 and solved[1][0] - cost < self.AMBIGUITY_CHI2 * scale:
            raise DegenerateGeometryError("start-up: two poses fit the window equally well")
        self._check_determined(init.P)
        return init

    def _hypotheses_from_start(self, imu, t0: float, opt: list) -> tuple[type, list[Snapshot]]:
        """Hypotheses from the window's first ``window_s`` of records, doubled until a
        snapshot fits (few detections, or none triangulable, in a short stretch)."""
        w = self.window_s
        while True:
            first = [r for r in opt if r.t_s <= opt[0].t_s + w]
            up = self._up_body([s for s in imu if t0 <= s.t_s <= first[-1].t_s])
            try:
                return self._hypotheses(first, up)
            except DegenerateGeometryError:
                if len(first) == len(opt):
                    raise
            w *= 2.0

    def _first_state_time(self, imu: list[ImuSample], t_first: float) -> float:
        """The first state's time: the newest IMU sample at or before the first optical
        record ``t_first``, else the first sample (the records before it are left out)."""
        before = [s.t_s for s in imu if s.t_s <= t_first]
        return before[-1] if before else imu[0].t_s

    def _up_body(self, imu: list[ImuSample]) -> np.ndarray | None:
        """The world's up axis in the body frame: the mean specific force, normalised."""
        if not imu:
            return None
        f = np.mean([s.accel_m_s2 for s in imu], axis=0)
        return f / max(np.linalg.norm(f), 1e-12)

    def _hypotheses(self, records, up) -> tuple[type, list[Snapshot]]:
        """``(record type, sensor poses)``: the snapshots of the first sensor kind (in the
        registry's order) that has records in ``records`` and a snapshot solver
        (``MeasurementModel.snapshots``): distinct local minima, best first, at most
        ``MAX_HYPOTHESES``."""
        ctx = SnapshotContext(up, self.motion_sigmas, self.MAX_HYPOTHESES, self.OUTLIER_SIGMA)
        for rtype, model in self._models.items():
            mine = [r for r in records if type(r) is rtype]
            if mine and model.starts:
                hyps = model.snapshots(mine, ctx)
                break
        else:
            raise DegenerateGeometryError("no records of a sensor the filter can start from")
        distinct: list[Snapshot] = []
        for h in sorted(hyps, key=lambda h: h.cost):
            if all(not _same_pose(h, d) for d in distinct):
                distinct.append(h)
        return rtype, distinct[: self.MAX_HYPOTHESES]

    def _graph(self, model, h: Snapshot, t0: float, recs: list, opt: list):
        """``(cost, InitialState)`` of the start-up graph from hypothesis ``h``; the cost
        is the first (Gaussian, unscaled) solve's ``2 E``, comparable across hypotheses.

        The noise scale is the readings' own: their factors' ``2 E`` over ``n - 6`` (the
        pose they determine). The prior's residual is left out of it: a snapshot of a
        moving agent is off by up to speed x window (0.4 m at 2 m/s over 30 ms of
        records, 8 prior sigmas), which says nothing about the readings' noise. For the
        same reason the second solve centres the pose and velocity prior on the first
        solve's first state, so the snapshot's error does not pull the start."""
        c = self.config
        R_b, p_b = self._body_pose(model, h.R, h.t)
        times = [t0] + [r.t_s for r in opt]
        gauss = replace(c, robust_k=None)
        graph, values, times = build_batch_graph(
            gauss, recs, self._seed(times, R_b, p_b, np.zeros(3)), gated=False
        )
        if len(times) < 2:
            raise DegenerateGeometryError("start-up: no optical record after the first state")
        values = self._optimise(graph, _dead_reckoned(graph, values))
        cost = 2.0 * graph.error(values)
        kind = model.kind
        n = sum(self._models[type(r)].readings(r) for r in opt if r.t_s <= times[-1])
        scale = max(1.0, _readings_cost(graph, values) / max(n - 6, 1)) if c.adapt_noise else 1.0
        x0 = values.atPose3(X(0))
        seed = self._seed(times, x0.rotation().matrix(), x0.translation(), values.atVector(V(0)))
        graph, _, times = build_batch_graph(c, recs, seed, gated=False, scales={kind: scale})
        values = self._optimise(graph, values)
        k = len(times) - 1
        P = state_marginals(graph, values, k + 1)[k]
        nav = gtsam.NavState(values.atPose3(X(k)), values.atVector(V(k)))
        return cost, InitialState(times[-1], nav, values.atConstantBias(B(k)), P, {kind: scale})

    def _seed(self, times: list[float], R_b, p_b, v) -> EstimatedTrajectory:
        """A state per time at one pose and velocity, the first with the start-up prior."""
        tr = EstimatedTrajectory()
        nan = np.full((15, 15), np.nan)
        for k, t in enumerate(times):
            tr.append(t, R_b, p_b, v, np.zeros(6), self._prior() if k == 0 else nan)
        return tr

    def _optimise(self, graph, values) -> gtsam.Values:
        """Levenberg-Marquardt with Marquardt's diagonal damping (the states mix radians,
        metres, m/s and biases over a few milliseconds: without it 100 iterations often
        stop short of the minimum). A solve that has not converged in ``LM_ITERATIONS``
        does not start the filter."""
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.LM_ITERATIONS)
        params.setRelativeErrorTol(self.LM_RELATIVE_TOL)
        params.setDiagonalDamping(True)
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        out = optimizer.optimize()
        if optimizer.iterations() >= self.LM_ITERATIONS:
            raise DegenerateGeometryError(
                f"start-up: the graph did not converge in {self.LM_ITERATIONS} iterations"
            )
        return out

    def _check_determined(self, P: np.ndarray) -> None:
        """The last state's marginal within the thresholds: the data determine it."""
        c = self.config
        worst = [np.sqrt(np.linalg.eigvalsh(P[i : i + 3, i : i + 3]).max()) for i in (0, 3, 6)]
        limits = (c.init_max_sigma_rad, c.init_max_sigma_m, c.init_max_sigma_m_s)
        over = [w > lim for w, lim in zip(worst, limits, strict=True)]
        if not all(np.isfinite(worst)) or any(over):
            raise DegenerateGeometryError(
                "start-up: the window does not determine the state (sigma "
                f"{worst[0]:.3g} rad, {worst[1]:.3g} m, {worst[2]:.3g} m/s)"
            )

    def _prior(self) -> np.ndarray:
        """The first state's prior: the snapshot taken as the pose at the window's start."""
        P = np.zeros((15, 15))
        P[0:3, 0:3] = self.motion_sigmas[0] ** 2 * np.eye(3)
        P[3:6, 3:6] = self.motion_sigmas[1] ** 2 * np.eye(3)
        P[6:9, 6:9] = self.velocity_sigma**2 * np.eye(3)
        P[9:15, 9:15] = np.diag(bias_prior_sigmas(self.config.imu) ** 2)
        return P

    @staticmethod
    def _body_pose(model, R_s: np.ndarray, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``world_T_body = world_T_sensor * sensor_T_body``, the sensor ``model``'s."""
        R_bs, t_bs = model.R_bs, model.t_bs
        R_b = R_s @ R_bs.T
        return R_b, t_s - R_b @ t_bs

    def _at_rest(self) -> InitialState:
        """No IMU in the window: the snapshot of every record, its covariance scaled by the
        residuals and widened by the prior's motion sigmas, at rest at the last record."""
        rtype, hyps = self._hypotheses(self.optical, None)
        h = hyps[0]
        scale = max(1.0, h.cost / max(1, h.n - 6))
        model = self._models[rtype]
        R_b, p_b = self._body_pose(model, h.R, h.t)
        Ad = model.body_P_sensor.AdjointMap()
        P = self._prior()
        P[:6, :6] += scale * Ad @ h.covariance @ Ad.T  # sensor -> body tangent
        nav = gtsam.NavState(gtsam.Pose3(gtsam.Rot3(R_b), p_b), np.zeros(3))
        kind = model.kind
        bias = gtsam.imuBias.ConstantBias()
        return InitialState(self.optical[-1].t_s, nav, bias, P, {kind: scale})


def _insort(records: list, record) -> None:
    if not records or records[-1].t_s <= record.t_s:
        records.append(record)
    else:
        bisect.insort(records, record, key=lambda r: r.t_s)


def _same_pose(a: Snapshot, b: Snapshot) -> bool:
    """Within 1 deg and 1 cm: the same local minimum."""
    angle = float(np.linalg.norm(so3_log(a.R.T @ b.R)))
    return angle < np.deg2rad(1.0) and float(np.linalg.norm(a.t - b.t)) < 0.01


def _readings_cost(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> float:
    """``2 E`` of the optical factors alone: every factor but the priors and the IMU's."""
    total = 0.0
    for i in range(graph.size()):
        f = graph.at(i)
        if not (isinstance(f, gtsam.CombinedImuFactor) or type(f).__name__.startswith("Prior")):
            total += 2.0 * f.error(values)
    return total


def _dead_reckoned(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> gtsam.Values:
    """``values`` with every state after the first predicted through its IMU factor from
    the one before (at the bias guess): initial values that follow the motion."""
    out = gtsam.Values(values)
    for i in range(graph.size()):
        f = graph.at(i)
        if not isinstance(f, gtsam.CombinedImuFactor):
            continue
        k = gtsam.Symbol(f.keys()[2]).index()
        prev = gtsam.NavState(out.atPose3(X(k - 1)), out.atVector(V(k - 1)))
        nav = f.preintegratedMeasurements().predict(prev, out.atConstantBias(B(k - 1)))
        out.update(X(k), nav.pose())
        out.update(V(k), nav.velocity())
    return out
