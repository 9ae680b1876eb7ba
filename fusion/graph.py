"""GTSAM factor graphs: an online fixed-lag smoother and an offline batch smoother.

Both place a state per optical record, joined by IMU factors, as
:mod:`lumenpose.fusion.factors` builds them; the records come at 40-500 Hz, which keeps a
1 s window at 40-500 states. In the fixed-lag smoother an anchor key is re-stamped
whenever observed and replaced by a fresh key (a new "generation") after half a lag unseen,
so no factor ever lands on a marginalised key.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import replace
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, L, V, X

from lumenpose.sensors import registry
from lumenpose.sensors.records import ImuSample, time_order

from . import components
from .components import IMU
from .config import FusionConfig
from .continuous import poses_at
from .ekf import EkfEstimator
from .epochs import GAP, WAIT, EpochReport, epoch_times, placement
from .errors import LateRecordError, NotConvergedError
from .factors import EpochImu, Factors, append_state, build_batch_graph, state_marginals
from .models import models_for
from .models.lighthouse_sweep import CALIBRATION_SYMBOL, STATION_SYMBOL
from .ordering import ReorderWindow
from .results import EstimatedTrajectory
from .startup import InitialState

#: the batch solves again while a noise scale its residuals give moves by more than this
NOISE_TOL = 0.1


class BatchEstimator:
    """Offline Levenberg-Marquardt over a whole record list, initialised by the EKF.

    Its noise is its own: each sensor's reading-noise scale and the IMU's process-noise
    scale are estimated from the solved graph's residuals
    (:func:`lumenpose.fusion.components.estimate`) and the graph is solved again with
    them, until none moves by more than ``NOISE_TOL`` or ``noise_rounds`` solves are made
    (2 by default: on real logs a third changed no figure; the EKF's scales are only the first
    guess: its innovations see the IMU's error and the readings' through the filter's
    covariance, the graph its residuals).

    Each sensor's time offset (stated, or the one the EKF estimated) moves its records to
    ``t + td`` before the graph is built: the states are at the instants the readings were
    taken, initialised by the EKF's epochs moved by their records' ``td``
    (:func:`_moved_by`). An estimated mounting (``SensorSetup.estimates_mounting``) is the
    EKF's estimate in the graph, held there (:attr:`mountings`); the fixed-lag smoother
    takes the stated mountings."""

    def __init__(
        self,
        config: FusionConfig,
        initial: InitialState | None = None,
        max_iterations: int = 20,
        covariances: bool = True,
        gated: bool = False,
        noise_rounds: int = 2,
    ):
        """``gated``: only the readings the EKF's gate accepted get factors; by default
        every reading does, and the graph's robust kernel (``robust_k``) judges them
        against the graph's own estimate. ``noise_rounds``: at most this many solves,
        each but the first with the noise scales the previous one's residuals give
        (1: the EKF's scales, as they are)."""
        if not (isinstance(noise_rounds, int) and noise_rounds >= 1):
            raise ValueError(f"noise_rounds must be an int >= 1, got {noise_rounds!r}")
        self.config = config
        self.gated = gated
        self.initial = initial
        self.max_iterations = max_iterations
        self.covariances = covariances
        self.records: list = []
        self.traj = EstimatedTrajectory()  # the last run's
        self.result: gtsam.Values | None = None
        self.graph: gtsam.NonlinearFactorGraph | None = None
        self.iterations = 0
        self.error_initial = self.error_final = float("nan")
        #: the last run's states and the records it left out, by reason
        self.report = EpochReport()
        #: refined Lighthouse stations: key -> (6, 6) marginal, tangent [rotation, origin]
        self.station_covariances: dict[int, np.ndarray] = {}
        #: the EKF pass's estimated mountings, kind to (Mounting, 6x6), after :meth:`run`
        self.mountings: dict = {}
        #: how many times the graph was built and solved, the last time with the noise
        #: scales its predecessor's residuals gave (:mod:`~.components`)
        self.max_noise_rounds = noise_rounds
        self.noise_rounds = 0
        #: the last run's reading-noise scale per sensor kind and the IMU's process-noise
        #: scale: the graph's own, from its residuals
        self.noise_scales: dict[str, float] = {}
        self.process_noise_scale = 1.0
        #: each noise group's redundancy at the last estimate (how much data judged it)
        self.noise_redundancy: dict[str, float] = {}

    def process(self, record) -> None:
        self.records.append(record)

    def run(self, records=None, stage=None) -> EstimatedTrajectory:
        """Smooth every record given so far. ``stage(name)``, if given, is called as each
        stage starts: ``"ekf"`` (initial pass), then per noise round ``"graph"``, ``"lm"``
        and ``"noise"`` (the variance components), ``"marginals"``."""
        stage = stage or (lambda _name: None)
        if records is not None:
            self.records.extend(records)
        recs = sorted(self.records, key=time_order)
        stage("ekf")
        # the initial guess and the noise scales: the EKF on the same configuration (with
        # the stations refined as well: taken as given, their error inflates the scales it
        # hands over - a seeded test's sweep calibration ends 1.3 mm off instead of 0.3)
        ekf = self._ekf_pass(self.config, recs)
        offsets = time_offsets(self.config, ekf.time_offset_s[0])
        self.mountings = ekf.mountings  # the graph takes them as given
        config = self.config.with_mountings({k: M for k, (M, _) in self.mountings.items()})
        init_traj = ekf.trajectory()
        if not len(init_traj):  # (a log cut short: its agent's first fractions of a second)
            optical = [r.t_s for r in recs if type(r) is not ImuSample]
            span = f"{optical[0]:.3f}-{optical[-1]:.3f} s" if optical else "none"
            raise NotConvergedError(
                f"the EKF never started on these records ({len(recs)} records, "
                f"{len(optical)} optical: {span}): no initial guess to smooth"
            )
        if any(offsets.values()):
            td_at = {r.t_s: offsets[type(r)] for r in recs if type(r) in offsets}
            recs = sorted(shifted(recs, offsets), key=time_order)
            init_traj = _moved_by(init_traj, td_at)
        # the states are the records' own (the epoch rule), from the EKF's start on; the
        # EKF gives their initial values and the first guess of the noise scales
        times = epoch_times(recs, init_traj.t_s[0], models_for(self.config), self.config)
        init = initial_at(init_traj, times)
        floors = {m.kind: config.require(m.kind).noise_scale for m in models_for(config).values()}
        scales = {k: max(v, floors[k]) for k, v in ekf.noise_scales.items() if k in floors}
        scales[IMU] = max(ekf.process_noise_scale, 1.0)
        start = None
        for n_round in range(1, self.max_noise_rounds + 1):
            self.noise_rounds = n_round
            stage("graph")
            labels: list = []
            self.report = EpochReport()
            graph, values, times = build_batch_graph(
                config, recs, init, gated=self.gated, scales=scales, q=scales[IMU],
                report=self.report, labels=labels,
            )  # fmt: skip
            stage("lm")
            self.error_initial = graph.error(values)
            result = self._solve(graph, values if start is None else start)
            self.noise_scales = {k: v for k, v in scales.items() if k != IMU}
            self.process_noise_scale = scales[IMU]
            if n_round == self.max_noise_rounds:
                break
            stage("noise")
            own = components.estimate(graph, result, labels, scales, floors)
            self.noise_redundancy = own.redundancy
            moved = max((abs(math.log(v / scales[k])) for k, v in own.scales.items()), default=0)
            if moved < math.log(1.0 + NOISE_TOL):
                break
            scales, start = {**scales, **own.scales}, result
        self.error_final = graph.error(result)
        self.graph = graph
        traj = EstimatedTrajectory()
        covs = None
        if self.covariances:
            stage("marginals")
            covs = state_marginals(graph, result, len(times))
        for k, t in enumerate(times):
            cov = covs[k] if covs is not None else np.full((15, 15), np.nan)
            append_state(traj, t, result, k, cov)
        self._ekf_initial = init_traj
        self.traj = traj
        return traj

    def _solve(self, graph, values) -> gtsam.Values:
        """Levenberg-Marquardt; with stations refined, Gauss-Newton with their poses (and
        their calibration) eliminated last, and their marginals. The solution is also
        :attr:`result`."""
        if self.config.refines_stations:
            last = (ord(STATION_SYMBOL), ord(CALIBRATION_SYMBOL))
            stations = [k for k in values.keys() if gtsam.symbolChr(k) in last]
            result, self.iterations = gauss_newton(
                graph, values, self.max_iterations, last=stations
            )
            self.station_covariances = root_marginals(graph, result, stations)
        else:
            params = gtsam.LevenbergMarquardtParams()
            params.setMaxIterations(self.max_iterations)
            opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
            result, self.iterations = opt.optimize(), opt.iterations()
        self.result = result
        return result

    def _ekf_pass(self, config: FusionConfig, recs) -> EkfEstimator:
        ekf = EkfEstimator(config, self.initial)
        ekf.run(recs)  # a record it refuses is counted (``ekf.refused``), not fatal
        return ekf

    def poses_at(self, times) -> EstimatedTrajectory:
        """The pose at each of ``times`` between the smoothed states (after :meth:`run`):
        IMU prediction from the neighbouring states, :func:`~.continuous.poses_at`."""
        return poses_at(self.traj, self.records, self.config, times)


class FixedLagEstimator:
    """Online ``IncrementalFixedLagSmoother`` over the last ``lag_s`` seconds.

    Its states are the records' own, by the epoch rule (:mod:`lumenpose.fusion.epochs`;
    :attr:`report` counts the records that are none). An EKF runs alongside on the same
    records: it supplies the start-up, the initial guess of each new state, and the state to
    restart from if the smoother fails (an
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

    Each sensor's stated ``time_offset_s`` moves its records to ``t + td`` as they come (the
    EKF alongside then has none); the smoother estimates no offset
    (``estimate_time_offset`` is the EKF's alone).
    """

    def __init__(
        self,
        config: FusionConfig,
        initial: InitialState | None = None,
        covariance_every: int = 200,
        record_online: bool = False,
    ):
        self.config = config
        self.F = Factors(config.with_stations_fixed())
        self.covariance_every = covariance_every  # pose marginal of every N-th state; 0: none
        self.record_online = record_online
        self._first_unharvested = 0
        self._window_t = -np.inf  # the smoother's newest (stepped) timestamp
        self._epochs: list[tuple] = []  # (record, index) of the epochs the EKF just made
        self._offsets = time_offsets(config, None)
        # the EKF alongside takes the window's noise (it adapts none of its own: its
        # innovations would judge the noise the window judges, twice, and on a hand-held
        # Lighthouse log its own split put the smoother 300 mm off where this is 19 mm)
        ekf_config = replace(config, adapt_noise=False, sensors=tuple(
            replace(s, time_offset_s=0.0, estimate_time_offset=False) for s in config.sensors
        ))  # fmt: skip
        self.ekf = EkfEstimator(ekf_config, initial, on_epoch=self._epochs.append)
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
        self._waiting: deque = deque()  # optical records waiting for the IMU (the rule)
        self._ekf_index: dict[int, int] = {}  # id(record) -> the EKF's epoch of it
        #: the smoother's states and the optical records that are none, by reason
        self.report = EpochReport()
        #: the window's own noise scales (sensor kinds and IMU), judged every
        #: ``noise_every_s`` of data from its residuals; {} until the first window
        self.noise_every_s = max(config.lag_s, 1.0)
        self._noise: dict[str, float] = {}
        self._next_noise_t = -np.inf
        self.noise_skipped = 0  # windows whose noise could not be judged
        self._tags: dict[int, str | None] = {}  # iSAM2 factor index -> noise group
        self._floors = {m.kind: config.require(m.kind).noise_scale for m in self.F.models.values()}

    # -- public --------------------------------------------------------------------------
    def process(self, record) -> None:
        if self._offsets:
            record = at_instant(record, self._offsets)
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

    def poses_at(self, times, records) -> EstimatedTrajectory:
        """The pose at each of ``times`` between the smoothed states of :meth:`trajectory`
        from the IMU samples among ``records`` (the smoother keeps none):
        :func:`~.continuous.poses_at`."""
        return poses_at(self.trajectory(), records, self.config, times)

    def trajectory(self) -> EstimatedTrajectory:
        self._keep_window()
        traj = EstimatedTrajectory()
        for k in sorted(k for k, s in self._smoothed.items() if s is not None):
            t, (R, p, v, b, cov) = self._smoothed[k]
            traj.append(t, R, p, v, b, cov)
        return traj

    # -- internals -----------------------------------------------------------------------
    def _apply(self, r) -> None:
        """The record to the EKF alongside, then to the smoother's own states by the epoch
        rule (:mod:`lumenpose.fusion.epochs`): an optical record waits for the IMU sample
        that closes its interval (``r``), unless the IMU is in a gap. The EKF gives each
        state its initial value, its epoch of the same record (the same rule), and the
        start and every restart; a record it made no epoch of (refused, in its start-up) is
        no state, counted in :attr:`report`."""
        self._t_applied = r.t_s
        try:
            self.ekf.process(r)
        finally:
            made, self._epochs[:] = list(self._epochs), []
        for record, i in made:
            if self._last is None:
                # no IMU sample yet: a state would hang on an IMU factor of zero length, an
                # indeterminate system; the graph starts at the first epoch after one
                continue
            if record is None or self._smoother is None:  # the EKF (re)started there
                self._reset_from_ekf(i)
            else:
                self._ekf_index[id(record)] = i
        if type(r) is ImuSample:
            self._add_waiting(r)
            if self._smoother is not None:
                self._imu.add(r)
            self._last = r
            return
        if self._smoother is None:
            self.report.before_start += 1
            return
        cur = self._imu.cursor
        where = placement(r.t_s, cur.t_s, cur.t_real_s, self.config.imu_gap_s)
        if where == GAP:
            self._add_waiting(None)  # the records waiting before it, on the held sample
        self._waiting.append(r)
        if where != WAIT:
            self._add_waiting(None)

    def _add_waiting(self, closing: ImuSample | None) -> None:
        """A state for each record waiting for ``closing`` (the IMU sample after it; None:
        all, on the held sample)."""
        while self._waiting and (closing is None or self._waiting[0].t_s <= closing.t_s):
            rec = self._waiting.popleft()
            i = self._ekf_index.pop(id(rec), None)
            if self._smoother is None or i is None:
                self.report.not_in_epochs += 1  # the EKF alongside has no value for it
                continue
            self.report.optical += 1
            self._add_state(rec, i, closing)

    def flush(self) -> None:
        for r, _ in self._window.flush():
            self._apply(r)
        self.ekf.flush()  # the epochs still waiting for an IMU sample, on the held one
        made, self._epochs[:] = list(self._epochs), []
        for record, i in made:
            if record is not None:
                self._ekf_index[id(record)] = i
        self._add_waiting(None)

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
        self._tags = {}  # the new smoother numbers its factors from 0
        self.report.not_in_epochs += len(self._waiting)  # before the new start: none
        self._waiting.clear()
        self._ekf_index.clear()
        self.report.states += 1
        nav, bias, P = self._ekf_epoch(i)
        self._k += 1
        k, t = self._k, self.ekf.trajectory().t_s[i]
        self._times[k] = t
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for f in self.F.priors(nav, bias, P, k):
            graph.add(f)
        values.insert(X(k), nav.pose())
        values.insert(V(k), nav.velocity())
        values.insert(B(k), bias)
        stamps = dict.fromkeys((X(k), V(k), B(k)), self._stamp(t))
        self._window_t = -np.inf
        self._anchor_keys: dict[tuple[str, int], tuple[int, float]] = {}
        self._generation = getattr(self, "_generation", 0) + 1
        self._smoother.update(graph, values, stamps)
        self._imu = EpochImu(self.F, t, self._last)
        self._bias_i = bias
        self._record_online(k, t)

    def _own_noise(self, t: float) -> None:
        """The window's noise scales from its own residuals (:mod:`~.components`, the
        factors of the marginalised past held fixed), for the factors added from now on."""
        self._next_noise_t = t + self.noise_every_s
        factors, tags = gtsam.NonlinearFactorGraph(), []
        window = self._smoother.getFactors()
        live: dict[int, str | None] = {}
        for i in range(window.size()):
            if (f := window.at(i)) is not None:
                factors.add(f)
                tags.append(live.setdefault(i, self._tags.get(i)))
        self._tags = live  # the marginalised factors' tags go (a long run's would pile up)
        scales = self._noise or {**self.ekf.noise_scales, IMU: self.ekf.process_noise_scale}
        try:
            own = components.estimate(
                factors, self._smoother.calculateEstimate(), tags, scales, self._floors,
                max_iterations=4,
            )  # fmt: skip
        except (RuntimeError, ValueError):  # an indeterminate window: judged next time
            self.noise_skipped += 1
            return
        self._noise = {**scales, **own.scales}
        self.ekf.set_noise(self._noise, self._noise[IMU])

    @property
    def noise_scales(self) -> dict[str, float]:
        """Each sensor kind's reading-noise scale in the newest factors: the window's own
        (:meth:`_own_noise`), or the stated one until the first window is judged."""
        scales = self._noise or self.ekf.noise_scales
        return {k: v for k, v in scales.items() if k != IMU}

    @property
    def process_noise_scale(self) -> float:
        """The IMU's process-noise scale in the newest IMU factors (as :attr:`noise_scales`)."""
        return self._noise[IMU] if self._noise else self.ekf.process_noise_scale

    def _anchor_key(self, model, aid: int, t: float, graph, values, stamps, tags) -> int:
        if self.config.anchor_sigma_m > 0:  # surveyed anchors: one shared key per anchor
            prev = self._anchor_keys.get((model.kind, aid))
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
            values.insert(key, model.anchor_value(aid))
            graph.add(model.anchor_prior(key, aid))
            tags.append(None)
        self._anchor_keys[(model.kind, aid)] = (key, t)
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
        self.report.states += 1
        k, t = self._k, r.t_s
        self._times[k] = t
        graph, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
        scales = self._noise or {**self.ekf.noise_scales, IMU: self.ekf.process_noise_scale}
        graph.add(self.F.imu(k, *self._imu.pim_to(t, self._bias_i, closing), q=scales[IMU]))
        tags = [IMU]
        nav, bias, _ = self._ekf_epoch(i)
        values.insert(X(k), nav.pose())
        values.insert(V(k), nav.velocity())
        values.insert(B(k), bias)
        stamps.update(dict.fromkeys((X(k), V(k), B(k)), self._stamp(t)))
        at = (nav.pose().rotation().matrix(), nav.pose().translation())
        kind = self.F.models[type(r)].kind
        for f in self.F.optical(  # every reading: the robust kernel judges them
            r, X(k), lambda m, a: self._anchor_key(m, a, t, graph, values, stamps, tags),
            None, scales, at,
        ):  # fmt: skip
            graph.add(f)
            tags.append(kind)
        self._harvest(stamps[X(k)])
        try:
            self._smoother.update(graph, values, stamps)
            new = self._smoother.getISAM2Result().getNewFactorsIndices()
            self._tags.update(zip(new, tags, strict=True))
            self._record_online(k, t)  # solves the window: may raise as well
            if t >= self._next_noise_t:
                self._own_noise(t)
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


def gauss_newton(graph, values, max_iterations: int, last=(), rel_tol: float = 1e-6):
    """``(values, iterations)``: Gauss-Newton written out (linearise, solve by QR, retract),
    the step halved while it raises the error, until the error falls by less than
    ``rel_tol``; the keys ``last`` eliminated last (COLAMD constrained).

    For the graphs with refined Lighthouse stations: two ``Pose3`` joined to every state
    by Python factors. In that graph GTSAM's own optimizers took 14x this loop's time
    for the same iterations and result (30 s of flight: 20.8 s against 1.5 s; cause not
    traced); Cholesky called the system indeterminant (the stations are weakly
    determined: only the IMU fixes the frame's scale), QR solves it."""
    ordering = _ordering_last(graph, last)
    error = graph.error(values)
    it = 0
    while it < max_iterations:
        it += 1
        step = graph.linearize(values).optimize(ordering, gtsam.EliminateQR)
        for _ in range(8):
            trial = values.retract(step)
            new = graph.error(trial)
            if new <= error:
                break
            step = step.scale(0.5)
        else:
            break  # no step lowers the error: at the minimum
        values, done = trial, error - new <= rel_tol * error
        error = new
        if done:
            break
    return values, it


def initial_at(tr: EstimatedTrajectory, times) -> EstimatedTrajectory:
    """Initial values at ``times`` (sorted, from ``tr``'s first epoch on) from the epochs of
    ``tr``: at a time ``tr`` has an epoch at, that epoch (the k-th of several at one time
    for its k-th state there), with its accepted readings; elsewhere (a record the EKF made
    no epoch of: fused in a start-up after a restart) the newest epoch before it, with no
    accepted mask (every reading used, the robust kernel judges)."""
    t_tr = np.asarray(tr.t_s)
    out = EstimatedTrajectory()
    used: dict[float, int] = {}
    for t in times:
        lo = int(np.searchsorted(t_tr, t, side="left"))
        hi = int(np.searchsorted(t_tr, t, side="right"))
        nth = used.get(t, 0)
        if lo + nth < hi:  # an epoch at this time
            i, acc = lo + nth, tr.accepted[lo + nth]
            used[t] = nth + 1
        else:
            i, acc = max(hi - 1, 0), None
        out.append(t, tr.R[i], tr.p_m[i], tr.v_m_s[i], tr.bias[i], tr.cov[i], acc)
    return out


def _moved_by(tr: EstimatedTrajectory, td_at: dict[float, float]) -> EstimatedTrajectory:
    """The EKF's epochs as initial values of the states at their readings' instants, each
    ``td`` later (``td_at``: a stamp's record's offset; 0 elsewhere): positions moved on by
    ``v td`` (first order), the rest as they are; the graph's iterations remove what that
    leaves (``|omega| td`` of attitude)."""
    out = EstimatedTrajectory()
    for k in range(len(tr)):
        td = td_at.get(float(tr.t_s[k]), 0.0)
        out.append(tr.t_s[k] + td, tr.R[k], tr.p_m[k] + tr.v_m_s[k] * td, tr.v_m_s[k],
                   tr.bias[k], tr.cov[k], tr.accepted[k])  # fmt: skip
    return out


def root_marginals(graph, values, keys) -> dict:
    """The marginal covariance of each of ``keys`` at ``values``: QR elimination with them
    last (COLAMD constrained), then ``(R^T R)^-1`` of the root clique's ``R`` - the joint
    information of the root's variables (``keys`` and whatever COLAMD put beside them),
    every other one eliminated. (GTSAM's ``marginalCovariance`` on the same tree calls it
    indeterminate with the sweep calibration, and on a hand-held log with 0.5 s optical
    gaps.) Empty if ``keys`` are not all in the root."""
    tree = graph.linearize(values).eliminateMultifrontal(
        _ordering_last(graph, keys), gtsam.EliminateQR
    )
    roots = tree.roots()
    if len(roots) != 1:
        return {}
    cond = roots[0].conditional()  # the root: no parents, every key a frontal one
    frontals = list(cond.keys())
    if not set(keys) <= set(frontals):
        return {}
    Rinv = np.linalg.inv(cond.R())
    C = Rinv @ Rinv.T
    dims = values.dims()  # each key's tangent dimension
    out, at = {}, 0
    for k in frontals:
        if k in keys:
            out[k] = C[at : at + dims[k], at : at + dims[k]]
        at += dims[k]
    return out


def _ordering_last(graph, keys) -> gtsam.Ordering:
    return gtsam.Ordering.ColamdConstrainedLastNonlinearFactorGraph(
        graph, gtsam.KeyVector(list(keys))
    )


def time_offsets(config: FusionConfig, estimated_s: float | None) -> dict[type, float]:
    """``{record type: td}`` of the sensors whose offset is not 0: each its stated
    ``time_offset_s``, the estimated one's ``estimated_s`` (None: its stated one too)."""
    out = {}
    for s in config.sensors:
        td = estimated_s if s.estimate_time_offset and estimated_s is not None else s.time_offset_s
        if td != 0.0:
            out[registry.get(s.kind).record_type] = td
    return out


def at_instant(record, offsets: dict[type, float]):
    """A sensor's ``record`` moved to ``t + td`` (its IMU-clock instant; ``offsets``:
    :func:`time_offsets`); an IMU sample, or a sensor without an offset, as it is."""
    td = offsets.get(type(record), 0.0)
    return record if td == 0.0 else replace(record, t_s=record.t_s + td)


def shifted(records, offsets: dict[type, float]) -> list:
    """:func:`at_instant` of each of ``records``."""
    return [at_instant(r, offsets) for r in records]
