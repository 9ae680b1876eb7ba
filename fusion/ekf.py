"""Error-state EKF: IMU preintegration between optical epochs, one update per reading.

State: ``gtsam.NavState`` (pose, world velocity) + ``gtsam.imuBias.ConstantBias``; error
state (15) in GTSAM's tangent order ``[omega, p, v, b_acc, b_gyro]`` - ``Pose3`` local
coordinates (body-frame increments), world-frame velocity (the ``CombinedImuFactor``'s
velocity variable), bias in ``ConstantBias`` order (docs/design.md: Frames). The order is
NavState's; the velocity increment is world-frame here so that the EKF and the factor
graphs share one tangent space, and ``P`` is comparable to GTSAM marginals.

Predict (:meth:`EkfEstimator._predict`). IMU samples go into the compiled preintegration
(:mod:`lumenpose.fusion.propagation`, GTSAM's ``PreintegratedCombinedMeasurements``
written once as a kernel); at an optical epoch ``j``

    x_j = predict(x_i),     P_j = Phi P_i Phi^T + Q

with ``(Phi, Q)`` from :func:`lumenpose.fusion.propagation.transition`, equal to the
linearised ``CombinedImuFactor`` the smoothers use (tested against GTSAM's, and the
covariance algebra against filterpy's ``kalman.predict``), so the filter and the graphs
share one IMU model.

Update (:meth:`EkfEstimator._update`). The record's measurement model
(:mod:`lumenpose.fusion.models`) gives its rows ``z, h, H, R`` in blocks (a CCD unit: one
row, a PSD emitter: two). Each block passes its own chi-square gate first,

    y = z - h,   S = H P H^T + R,   y^T S^-1 y <= chi2(dof, gate_probability),

rejects counted per sensor and anchor; the blocks that pass make one Joseph-form update
(:func:`lumenpose.fusion.update.joseph_update`)

    K = P H^T S^-1,   dx = K y,   P <- (I - K H) P (I - K H)^T + K R K^T,

which for this linearisation is the result of sequential scalar updates, a surveyed
anchor's error correlating the rows as it should; iterated (IEKF) while the prior is wide.
The error state is injected, ``x <- x [+] dx`` (``Pose3.retract``, velocity and bias
added), and reset to zero.

Sensor-IMU time offsets (OpenVINS's camera-IMU ``t_d``). Each sensor's reading stamped
``t`` was taken at ``t + td`` on the IMU's clock, ``td`` its own
(:class:`~lumenpose.sensors.agent.SensorSetup`): stated (``time_offset_s``) or, for one
sensor (``estimate_time_offset``), a 16th error state ``td``. The epoch stays at the stamp;
the reading is predicted at the pose there, extrapolated by ``td`` on the IMU's rates
(:meth:`EkfEstimator._reading_pose`),

    R' = R Exp(omega td + omega' td^2 / 2),   p' = p + v td + a td^2 / 2,

``omega`` the bias-corrected gyro and ``omega'`` its slope, as the IMU integration takes
them (:class:`~lumenpose.fusion.imu.ImuCursor`), ``a = R (f - b_a) + g``; its Jacobian
``J`` maps the error state ``[dtheta, dp, dv, dtd]`` to the reading pose's tangent, so a
model's rows ``H6`` become ``H6 J`` (a stated ``td``: the first nine columns), and the one
sample's noise is added to ``R``. The estimated ``td`` is a random walk
(``time_offset_walk_s_sqrt_s``) from a prior ``N(time_offset_s, time_offset_sigma_s^2)``;
a restart keeps the estimate, with the prior's sigma. The batch smoother moves that
sensor's records by this filter's ``td``, the others' by their stated one; the fixed-lag
smoother takes the stated offsets only.

Lighthouse stations (``FusionConfig.station_sigma_m`` / ``station_sigma_rad`` > 0, as the
batch refines them). Each station's pose is 6 more error states ``[dtheta, do]`` after the
others, the station perturbed as ``(R_st Exp(dtheta), o + R_st do)``, from a prior of those
sigmas about the configured pose; constant (no process noise); a sweep's rows gain
``H_S = [(g x s)^T, -g^T]`` (:mod:`lumenpose.fusion.models.lighthouse_sweep`). A restart
keeps the stations' estimate and its covariance (their correlation with the rest dropped).
An iterated update relinearises the body pose only (``H_S`` from the first linearisation).

Anchors (``FusionConfig.estimate_anchors``, with ``anchor_sigma_m > 0``). Each anchor's
world position is 3 more error states after the stations', from a prior of
``anchor_sigma_m`` about its surveyed position; constant. A reading's rows gain its
model's ``H_anchor`` in its anchor's columns, and ``R`` no longer carries the survey error
(without the states it does: ``sigma^2 H_a H_a^T``). The states turn a survey error, a
bias per anchor, into something the filter learns, as the smoothers' anchor variables do;
the cost is ``O((15 + 3 N)^2)`` per update. A restart keeps them as it keeps the stations.

Mountings (a sensor's ``mounting_sigma_rad`` / ``mounting_sigma_m`` > 0). Its
``body_T_sensor`` is 6 more error states ``[dtheta, dt]`` (on the right, sensor frame),
from a prior of those sigmas about the stated mounting ``M0``; constant. Its model keeps
predicting through ``M0``, given the body pose ``B D`` (``D = M_hat M0^-1``) for ``B``:
its rows ``H'`` become ``H' Ad(D^-1)`` in the pose's columns and ``H' Ad(M0)`` in the
mounting's (:class:`~lumenpose.fusion.blocks.Mountings`). Observable as the extrinsics of
a camera-IMU filter are: through rotation of the body, a lever arm through angular rate
and acceleration; a hover leaves them at their prior. A restart keeps them as the stations.

Noise (:mod:`lumenpose.fusion.adaptive`). Each sensor's ``R`` is scaled by a factor
``lambda`` (seeded by the start-up's residuals) and the IMU's ``Q`` by ``q``; a window of
every update's blocks (innovation, prediction covariance ``H P H^T``, ``lambda R``) tells
the two apart, as variance components with Student-t weights: a stated sigma too small
costs accuracy in proportion, not divergence, and an IMU noisier than its datasheet is
not blamed on the readings. ``q`` is kept across a restart (the IMU is the same). With
``FusionConfig.noise_scale_per_anchor`` each (sensor, anchor) has its own ``lambda``,
seeded by the sensor's start-up scale: one dim or reflected anchor is then weighted down
alone. The sensor's scale is then the median of its anchors' (the bound test below acts on
it).

Restarts, only on evidence that persists and never in the ``restart_holdoff_s`` after a
(re)start: a run of at least ``reset_after_rejects`` gate rejects lasting ``divergence_s``
(diverged), a noise scale driven to its bound ``noise_scale_max`` (unexplained: no noise
level explains the innovations, the state is wrong), or a prior wider than
``lost_sigma_m`` at an update (lost, after a long blackout), or a state that is no longer
finite (non-finite: an update on a prior metres wide). The filter starts again from
a start-up graph (:mod:`lumenpose.fusion.startup`), counted in ``counters.resets`` and by
cause in ``counters.restart_causes``.

Late records (:class:`lumenpose.fusion.ordering.ReplayHistory`). A record older than the
newest rolls the filter back to the checkpoint before it and re-fuses everything after it
in time order, restarting where time order would: the result is the in-order run's, to the
last bit (tested), and the late record is counted as it would have been. Older than the
history: :class:`LateRecordError` (counted). "Newest" is the newest record fused: an
optical record waiting for the IMU sample that closes its interval is not yet fused, so
the samples before it that arrive after it are in order, not late.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np
from scipy.linalg import block_diag

from lumenpose.sensors.errors import InputError, LumenposeError
from lumenpose.sensors.frames import skew
from lumenpose.sensors.records import ImuSample, batch_arrays

from . import chi2, epochs, propagation, update
from .adaptive import NoiseScale, NoiseSplit
from .blocks import Anchors, Mountings, Stations, TimeOffset, blocks_for
from .config import FusionConfig
from .errors import UnknownAnchorError
from .health import AnchorStatus, EkfCounters, Health
from .imu import (
    C_GAPS,
    C_T,
    ImuCursor,
    gap_covariance,
    lag_covariance,
    noise_densities,
    preintegration_params,
    scale_error_covariance_of,
    start_cursor,
)
from .models import EkfRows, models_for
from .replay import Replay
from .results import EstimatedTrajectory
from .startup import GraphInitializer, InitialState
from .state import CORE, POSE, StateLayout

_CORE = StateLayout(CORE)  # StateNow's covariance: the core's navigation blocks
_POSE_BLOCK = slice(_CORE.slice("attitude").start, _CORE.slice("position").stop)
_POSITION = _CORE.slice("position")
_ZERO3 = np.zeros(3)
#: run() hands the IMU samples between two detections on as one batch from this many on:
#: the arrays cost about what one-by-one costs for ~8 samples (a CCD flight at 1 kHz has ~5
#: between its detections, a PSD flight ~25; benchmarks/fusion_speed.py)
_BATCH_MIN = 8
_KEEP_MAX_HISTORIES = 10  # records kept at most this many history_s (an optical blackout)


@dataclass(frozen=True, slots=True)
class StateNow:
    """The filter's state at one instant ``t_s``: attitude ``world_R_body``, position (m),
    world velocity (m/s) and the covariance of ``[dtheta, dp, dv]`` (9 x 9; the error
    state's tangent: body-frame rotation and position, world velocity)."""

    t_s: float
    R: np.ndarray
    p_m: np.ndarray
    v_m_s: np.ndarray
    cov: np.ndarray

    @property
    def pose_cov(self) -> np.ndarray:
        """The ``[omega, p]`` block (6 x 6): ``Pose3``'s tangent order."""
        return self.cov[_POSE_BLOCK, _POSE_BLOCK]

    @property
    def position_sigma_m(self) -> float:
        """The root of the position covariance's trace (m)."""
        c, i = self.cov, _POSITION.start  # element sums: numpy's trace of a view costs 10x
        return math.sqrt(c[i, i] + c[i + 1, i + 1] + c[i + 2, i + 2])


@dataclass(frozen=True, slots=True)
class BatchResult:
    """What :meth:`EkfEstimator.process_batch` did with each sample of a batch:
    ``states[i]`` the state after sample ``i`` (with ``states=True``; None where it was not
    fused or the filter had not started), ``refused`` the ``(index, error)`` of each sample
    it refused (counted, as :meth:`EkfEstimator.process` counts them)."""

    states: list | None
    refused: list


@dataclass(slots=True)
class FilterState:
    """Everything the filter's next step depends on; a checkpoint is a copy of it.

    ``R, p, v, b`` the nominal state at the epoch ``t_s`` (attitude ``world_R_body``,
    position and world velocity, m and m/s, bias ``[b_acc, b_gyro]``), ``P`` its
    error-state covariance (arrays replaced, never mutated); ``imu`` how far the IMU is
    integrated since the epoch (into the preintegration) and the IMU gap in it;
    ``scales`` each sensor's noise scale; ``consecutive_rejects`` the run of gate
    rejects, since ``t_first_reject_s``."""

    t_s: float
    R: np.ndarray
    p: np.ndarray
    v: np.ndarray
    b: np.ndarray
    P: np.ndarray
    imu: ImuCursor
    #: per sensor kind (:mod:`lumenpose.fusion.adaptive`), and per (kind, anchor) id
    scales: dict[str | tuple[str, int], NoiseScale]
    #: the window that moves them, and the IMU's process-noise scale ``q``
    noise: NoiseSplit
    t_started_s: float  # the (re)start's time: no divergence is declared in its hold-off
    consecutive_rejects: int = 0
    t_first_reject_s: float = math.inf  # the run of rejects began here
    td_s: float = 0.0  # the optical-IMU time offset (the 16th state, when estimated)
    #: the Lighthouse stations' estimates, by id (when refined: their 6 states each)
    stations: dict = field(default_factory=dict)
    #: the anchors' positions, by id (when refined: their 3 states each)
    anchors: dict = field(default_factory=dict)
    #: the estimated sensors' mountings ``body_T_sensor``, by kind (6 states each)
    mountings: dict = field(default_factory=dict)

    @property
    def nav(self) -> gtsam.NavState:
        return gtsam.NavState(gtsam.Pose3(gtsam.Rot3(self.R), self.p), self.v)

    @property
    def bias(self) -> gtsam.imuBias.ConstantBias:
        return gtsam.imuBias.ConstantBias(self.b[0:3], self.b[3:6])

    def copy(self) -> FilterState:
        return FilterState(
            self.t_s, self.R, self.p, self.v, self.b, self.P, self.imu.copy(),
            {k: v.copy() for k, v in self.scales.items()}, self.noise.copy(), self.t_started_s,
            self.consecutive_rejects, self.t_first_reject_s, self.td_s, dict(self.stations),
            dict(self.anchors), dict(self.mountings),
        )  # fmt: skip


class EkfEstimator:
    """Real-time estimator. ``process(record)`` in any order; ``trajectory()`` at epochs;
    :meth:`predict_now` the state at the newest IMU sample."""

    def __init__(
        self,
        config: FusionConfig,
        initial: InitialState | None = None,
        record_imu_rate: bool = False,
        on_epoch=None,
        record_innovations: bool = False,
    ):
        """``on_epoch``, if given, is called with ``(record, index)`` for each epoch as it is
        made (not in replays): the optical record (None: the filter started there) and its
        index in :meth:`trajectory`. ``record_innovations``: :attr:`innovations` gets
        ``(t_s, key, innovation, test_ratio)`` of every usable block gated (not in replays):
        ``key`` its ``(sensor, anchor)``, the innovation ``z - h`` (a 1-row block) or its
        norm, the ratio of its NIS to the gate's threshold (> 1: rejected)."""
        self.config = config
        self._on_epoch = on_epoch
        self.params = preintegration_params(config.imu, config.integration_sigma)
        self._noise = noise_densities(config.imu, config.integration_sigma)
        #: the IMU-gap model's sigmas (gyro rad/s, accel m/s^2): fusion.imu.gap_covariance
        self._gap_sig = np.array([config.gap_gyro_sigma_rad_s, config.gap_accel_sigma_m_s2])
        self._g = np.asarray(self.params.n_gravity, dtype=float)
        self.x: FilterState  # the state, from the start (``_start``) on
        #: counters, each anchor's status, the restart evidence (:mod:`~.health`)
        self.health = Health(config)
        self._mask: np.ndarray | None = None  # readings of the current epoch that passed
        self.refused: list[tuple[object, Exception]] = []
        self.innovations: list[tuple] | None = [] if record_innovations else None
        self.traj = EstimatedTrajectory()
        self.imu_rate: list[tuple[float, gtsam.NavState]] | None = [] if record_imu_rate else None
        self._gate = {
            1: chi2.ppf(config.gate_probability, 1),
            2: chi2.ppf(config.gate_probability, 2),
        }
        self._models = models_for(config)  # record type -> its measurement model
        refined = sorted(config.lighthouse.stations) if (
            config.lighthouse is not None and config.refines_stations) else []  # fmt: skip
        positions = config.layout.positions_by_id()
        anchors = sorted(positions) if config.estimate_anchors else []
        #: the error state's blocks (:mod:`lumenpose.fusion.state`)
        estimated = config.offset_estimated
        setups = [config.require(m.kind) for m in self._models.values()]
        mounted = [s.kind for s in setups if s.estimates_mounting]
        self.layout = L = StateLayout.for_filter(estimated is not None, refined, anchors,
                                                 sorted(mounted))  # fmt: skip
        #: the optional blocks this configuration has, each a component (:mod:`~.blocks`)
        self.blocks = blocks_for(config, L, positions)
        self._offset = next((b for b in self.blocks if isinstance(b, TimeOffset)), None)
        self._mount = next((b for b in self.blocks if isinstance(b, Mountings)), None)
        self._pos0 = L.slice("position").start
        #: what the blocks keep across a restart, by field (None: the first start)
        self._kept: dict | None = None
        self._q_kept = 1.0  # the IMU's process-noise scale, kept too: the IMU is the same
        #: each sensor's clock, by kind: ``(cols, td)``, the columns its rows measure (the
        #: pose; with a stated time offset ``td`` the velocity too, the reading pose being
        #: extrapolated; with the estimated one, the offset: ``td`` None, the state's)
        self._clocks: dict[str, tuple[np.ndarray, float | None]] = {}
        for m in self._models.values():
            setup = config.require(m.kind)
            if setup.estimate_time_offset:
                self._clocks[m.kind] = (L.cols(*POSE, "velocity", "time_offset"), None)
            elif setup.time_offset_s != 0.0:
                self._clocks[m.kind] = (L.cols(*POSE, "velocity"), setup.time_offset_s)
            else:
                self._clocks[m.kind] = (L.cols(*POSE), 0.0)
        #: late records (:mod:`~.replay`); its ``gate`` is :attr:`replay_gate`
        self.replay = Replay(config.history_s, _KEEP_MAX_HISTORIES * config.history_s,
                             self.health)  # fmt: skip
        self._init = GraphInitializer(config)
        self._waiting: deque = deque()  # optical records waiting for the IMU to cover them
        self.initialized = False
        self._t_last = -np.inf
        self._last_optical = False
        if initial is not None:
            self._start(initial)

    # -- public --------------------------------------------------------------------------
    def process(self, record) -> None:
        """Fuse one record. Raises ``InputError``, ``UnknownAnchorError`` or
        ``LateRecordError`` for records it cannot use (after counting them)."""
        if type(record) is ImuSample:
            self._check_range(record)
            if self.initialized and not self._is_late(record):
                self._integrate_imu(record)  # the common case, checked cheaply first
                self._remember(record)
                return
        self._validate(record)
        if not self.initialized:
            self._bootstrap(record)
            return
        if self._is_late(record):
            self._late(record)
            return
        self._apply(record)
        self._remember(record)

    def process_batch(self, t_s, gyro_rad_s, accel_m_s2, states: bool = False) -> BatchResult:
        """Fuse IMU samples given as arrays, ``t (N,)``, ``gyro (N, 3)``, ``accel (N, 3)``,
        in one call (a wire batch): the result of :meth:`process` on each in turn, to the
        last bit (tested), where a run of samples in time order after the newest record
        and before the next detection waiting for the IMU integrates in one compiled call.
        ``states``: also the state after each sample (:meth:`state_now` there). A batch
        with non-finite values or the wrong shapes raises ``InputError`` (nothing fused);
        a sample beyond the IMU's range is refused alone (:attr:`BatchResult.refused`)."""
        t, g, a = batch_arrays(t_s, gyro_rad_s, accel_m_s2)
        make = ImuSample.checked_in_bulk
        samples = [make(t[i], g[i], a[i]) for i in range(t.size)]
        return self._process_samples(samples, t, g, a, states)

    def _process_samples(self, samples, t, g, a, states: bool) -> BatchResult:
        """:meth:`process_batch` on ``samples`` and the same samples as arrays."""
        n = t.size
        out: list | None = [None] * n if states else None
        refused = []
        ok = self.config.imu.in_range_rows(g, a)
        i = 0
        while i < n:
            k = self._run_end(t, ok, i)
            if k > i:
                self._integrate_run(samples, t, g, a, i, k, out)
                i = k
                continue
            try:
                self.process(samples[i])  # the one-sample path: its rules, its errors
            except LumenposeError as exc:
                refused.append((i, exc))
            else:
                if out is not None and self.initialized:
                    out[i] = self.state_now()
            i += 1
        return BatchResult(out, refused)

    def _run_end(self, t: np.ndarray, ok: np.ndarray, i: int) -> int:
        """The end ``k`` of the run of samples from ``i`` that :meth:`_integrate_run` takes
        (``k == i``: none): in range, in time order after the newest record fused and
        before the first detection waiting for the IMU (its closing sample, and everything
        else, goes through :meth:`process`)."""
        if not self.initialized or self.imu_rate is not None:
            return i
        limit = self._waiting[0].t_s if self._waiting else math.inf
        return propagation.run_end(t, ok, i, max(self._t_last, self.x.imu.t_s), limit)

    def _integrate_run(self, samples, t, g, a, i: int, k: int, out: list | None) -> None:
        """Integrate samples ``i..k-1`` in one compiled call (:meth:`_run_end`'s run), as
        :meth:`_integrate_imu` would one by one; remember them for replays."""
        x = self.x
        cur = x.imu
        gaps = cur.gaps
        rows = np.empty((k - i if out is not None else 0, 96))
        propagation.integrate_samples(self._pim, cur.s, t[i:k], a[i:k], g[i:k], self._noise,
                                      x.R, x.p, x.v, self._g, x.P, self._gap_sig, rows)  # fmt: skip
        health = self.health
        health.count("imu", k - i)
        if cur.gaps != gaps:
            health.count("imu_gaps", cur.gaps - gaps)
        self._last_optical = False
        self._t_last = float(t[k - 1])
        self.replay.history.remember_samples(samples[i:k], self._t_last)
        if out is not None:
            for j, r in enumerate(rows):
                out[i + j] = StateNow(float(t[i + j]), r[0:9].reshape(3, 3), r[9:12],
                                      r[12:15], r[15:].reshape(9, 9))  # fmt: skip

    def _is_late(self, record) -> bool:
        """Older than the newest record, or an IMU sample at the time of an optical record
        already fused (in time order the IMU sample comes first)."""
        return record.t_s < self._t_last or (
            record.t_s == self._t_last and type(record) is ImuSample and self._last_optical
        )

    def run(self, records, strict: bool = False) -> EstimatedTrajectory:
        """Process a sequence. ``strict=False``: a refused record is counted in
        ``self.refused`` (with its error) and the run goes on, as a node would. The IMU
        samples between two detections go in as one batch (:meth:`process_batch`) where
        there are at least ``_BATCH_MIN`` of them."""
        run: list = []
        for r in records:
            if type(r) is ImuSample:
                run.append(r)
                continue
            if run:
                self._run_samples(run, strict)
                run = []
            self._process_or_refuse(r, strict)
        if run:
            self._run_samples(run, strict)
        self.flush()
        return self.trajectory()

    def _process_or_refuse(self, r, strict: bool) -> None:
        try:
            self.process(r)
        except LumenposeError as exc:
            if strict:
                raise
            self.refused.append((r, exc))

    def _run_samples(self, run: list, strict: bool) -> None:
        if len(run) < _BATCH_MIN:  # too few to pay for the arrays: one by one
            for r in run:
                self._process_or_refuse(r, strict)
            return
        t = np.fromiter((s.t_s for s in run), float, len(run))
        g = np.array([s.gyro_rad_s for s in run])
        a = np.array([s.accel_m_s2 for s in run])
        refused = self._process_samples(run, t, g, a, False).refused
        if refused and strict:
            raise refused[0][1]
        self.refused.extend((run[i], exc) for i, exc in refused)

    def flush(self) -> None:
        """Fuse the optical records still waiting for the IMU sample after them (the end
        of the data), on the newest sample held."""
        if self.initialized:
            self._fuse_waiting(None)

    def trajectory(self) -> EstimatedTrajectory:
        return self.traj

    @property
    def counters(self) -> EkfCounters:
        return self.health.counters

    @property
    def status(self) -> dict[tuple[str, int], AnchorStatus]:
        """Each (sensor, anchor)'s innovation statistics."""
        return self.health.status

    @property
    def replay_gate(self) -> Callable[[Any, int], bool] | None:
        """Called with a late record and the number of records its replay would re-fuse,
        before the replay; False skips it (counted in ``counters.replays_skipped``,
        :class:`~.errors.LateRecordError`): the fusion node's budget."""
        return self.replay.gate

    @replay_gate.setter
    def replay_gate(self, gate) -> None:
        self.replay.gate = gate

    @property
    def nav(self) -> gtsam.NavState:
        return self.x.nav

    @property
    def bias(self) -> gtsam.imuBias.ConstantBias:
        return self.x.bias

    @property
    def P(self) -> np.ndarray:
        return self.x.P

    @property
    def t_now_s(self) -> float:
        """The time of :meth:`predict_now`: the newest IMU sample's, or the newest epoch's
        if an optical record came after it (a late IMU sample fused by a replay leaves the
        state there, not at its own time)."""
        return self.x.imu.t_s

    @property
    def t_imu_s(self) -> float:
        """The newest IMU sample's time (-inf before the start): an optical record more than
        ``imu_gap_s`` after it is fused on the held sample, as across an IMU gap."""
        return self.x.imu.t_real_s if self.initialized else -math.inf

    def predict_now(self) -> gtsam.NavState:
        """The state at :attr:`t_now_s`: the epoch state with the IMU integrated since."""
        s = self.state_now()
        return gtsam.NavState(gtsam.Pose3(gtsam.Rot3(s.R), s.p_m), s.v_m_s)

    def state_now(self) -> StateNow:
        """The state and its covariance at :attr:`t_now_s`, one instant: the epoch's with
        the IMU integrated since (``P_now = Phi P Phi^T + Q`` over it, an IMU gap's noise
        included)."""
        x = self.x
        s = propagation.state_at_end(self._pim, x.R, x.p, x.v, self._g, x.P, x.imu.gap_s,
                                     self._gap_sig)  # fmt: skip
        return StateNow(x.imu.t_s, s[0:9].reshape(3, 3), s[9:12], s[12:15], s[15:].reshape(9, 9))

    # -- start-up ------------------------------------------------------------------------
    def _bootstrap(self, record) -> None:
        """Before the start every record goes to the start-up graph; once it determines the
        state, the filter starts there and takes the records after it."""
        init = self._init.add(record)
        if init is None:
            return
        held, later = self._init.handover()
        self._start(init, held)
        for r in later:  # newer than the start: part of the flight after it
            if not self.initialized:  # restarted by one of them
                self._bootstrap(r)
                continue
            self._apply(r)
            self._remember(r)

    def _start(self, init: InitialState, held: ImuSample | None = None) -> None:
        """The filter at ``init``, its IMU cursor holding ``held`` (the newest sample
        before the start; None: none yet)."""
        t = init.t_s
        cursor = start_cursor(self.config, t, held)
        scales = {
            m.kind: self._new_scale(m, init.noise_scales.get(m.kind, 1.0))
            for m in self._models.values()
        }
        values: dict[str, Any] = {"td_s": 0.0}
        cov = []
        for blk in self.blocks:  # their estimates: as configured, or kept by a restart
            kept = None if self._kept is None else self._kept[blk.field]
            values[blk.field], c = blk.start(kept)
            cov.append(c)
        P = _embed(np.array(init.P, dtype=float), block_diag(*cov) if cov else np.zeros((0, 0)))
        if self._mount is not None:
            self._mount.widen(P, values["mountings"], self.layout.cols(*POSE))
        pose = init.nav.pose()
        R, p = pose.rotation().matrix(), np.asarray(pose.translation(), dtype=float)
        v, b = np.asarray(init.nav.velocity(), dtype=float), np.asarray(init.bias.vector())
        # a scale per anchor sees a share of the blocks: a longer window, looked at as often
        w = self.config.noise_window * (4 if self.config.noise_scale_per_anchor else 1)
        noise = NoiseSplit(w, every=w // 8, q=self._q_kept)
        self.x = FilterState(t, R, p, v, b, P, cursor, scales, noise, t, **values)
        self._pim = propagation.new_buffer(b)
        self._t_last = t
        self.health.cause = None
        self.initialized = True
        self._record_epoch()
        self._checkpoint()
        if self._on_epoch is not None and self.health.counting:
            self._on_epoch((None, len(self.traj) - 1))

    def _with_kept_mountings(self) -> FusionConfig:
        """The configuration with each estimated mounting at the estimate a restart keeps
        (the start-up graph places the body through them)."""
        kept, _ = (self._kept or {}).get("mountings", ({}, None))
        return self.config.with_mountings(kept)

    def _new_scale(self, model, value: float) -> NoiseScale:
        """The kind's noise scale, from ``value`` (the start-up's) but never below its
        sensor's ``noise_scale`` (1: as stated)."""
        c = self.config
        floor = min(c.require(model.kind).noise_scale, c.noise_scale_max)
        scale = NoiseScale(model.dof, lambda_max=c.noise_scale_max, floor=floor)
        if c.adapt_noise:
            scale.value = min(max(floor, value), c.noise_scale_max)
        return scale

    @property
    def time_offset_s(self) -> tuple[float, float]:
        """``(td, sigma)``: the estimated sensor's time offset (``config.offset_estimated``)
        and its sigma, s; ``(0, 0)`` when none is estimated (each sensor's stated offset is
        its own: ``SensorSetup.time_offset_s``)."""
        b = self._offset
        if b is None:
            return 0.0, 0.0
        if not self.initialized:
            return (b.value0 if self._kept is None else self._kept[b.field]), 0.0
        return self.x.td_s, b.sigma(self.x.P)

    @property
    def noise_scales(self) -> dict[str, float]:
        """Each sensor kind's current noise scale (``R_eff = scale * R``; with a scale per
        anchor, the median of its anchors')."""
        if not self.initialized:
            return {}
        return {m.kind: self._sensor_scale(m.kind) for m in self._models.values()}

    @property
    def process_noise_scale(self) -> float:
        """The IMU's process-noise scale ``q`` (``Q_eff = q Q``, ``>= 1``), which the
        innovations move apart from the readings' scales (:mod:`~.adaptive`)."""
        return self.x.noise.q if self.initialized else self._q_kept

    def set_noise(self, scales: dict[str, float], q: float) -> None:
        """Hold each sensor kind's reading scale at ``scales[kind]`` and the process-noise
        scale at ``q`` (``>= 1``), as another estimator judged them: for a filter with
        ``adapt_noise`` off (the fixed-lag smoother's, which judges its own window), kept
        across restarts as its own would be."""
        self._q_kept = max(float(q), 1.0)
        if not self.initialized:
            return
        self.x.noise.q = self._q_kept
        for key, scale in self.x.scales.items():
            kind = key[0] if isinstance(key, tuple) else key
            if kind in scales:
                scale.value = min(max(scale.floor, scales[kind]), scale.lambda_max)

    @property
    def anchor_noise_scales(self) -> dict[tuple[str, int], float]:
        """``(sensor, anchor) -> scale``, with ``FusionConfig.noise_scale_per_anchor``."""
        if not self.initialized:
            return {}
        return {k: v.value for k, v in self.x.scales.items() if isinstance(k, tuple)}

    def _sensor_scale(self, kind: str) -> float:
        scales = self.x.scales
        if self.config.noise_scale_per_anchor:
            own = [v.value for k, v in scales.items() if isinstance(k, tuple) and k[0] == kind]
            if own:
                return float(np.median(own))
        return scales[kind].value

    def _block_scales(self, model, keys: list) -> tuple[list, list[NoiseScale]]:
        """Each block's noise scale and its key: its sensor's, or
        (``noise_scale_per_anchor``) its anchor's, which starts at its sensor's start-up
        scale the first time it is seen."""
        scales = self.x.scales
        if not self.config.noise_scale_per_anchor:
            return [model.kind] * len(keys), [scales[model.kind]] * len(keys)
        for key in keys:
            if key not in scales:
                scales[key] = self._new_scale(model, scales[model.kind].value)
        return list(keys), [scales[key] for key in keys]

    # -- validation ----------------------------------------------------------------------
    def _check_range(self, s: ImuSample) -> None:
        """A sample beyond the IMU's measurement range (``ImuSpec.gyro_range_rad_s``,
        ``accel_range_m_s2``) is clipped or corrupt: refused (``InputError``), counted."""
        imu = self.config.imu
        if not imu.in_range(s.gyro_rad_s, s.accel_m_s2):
            self.health.count("out_of_range")
            raise InputError(
                f"IMU sample at t={s.t_s} beyond the IMU's range "
                f"(gyro {imu.gyro_range_rad_s:.3g} rad/s, accel {imu.accel_range_m_s2:.3g} m/s^2)"
            )

    def _validate(self, record) -> None:
        if type(record) is ImuSample:
            return
        model = self._models.get(type(record))
        if model is None:
            raise InputError(
                f"unsupported record {type(record).__name__}: no sensor of this configuration "
                f"makes it ({', '.join(t.__name__ for t in self._models) or 'none'} do)"
            )
        try:
            model.check(record)
        except UnknownAnchorError:
            self.health.count("unknown_anchor")
            raise

    # -- record handling -----------------------------------------------------------------
    def _apply(self, record) -> None:
        """An optical record is an epoch where the epoch rule places it (:mod:`lumenpose
        .fusion.epochs`): it waits for the IMU sample that covers its time, unless the IMU
        is in a gap; an IMU sample fuses the records that waited for it."""
        if isinstance(record, ImuSample):
            self._integrate_imu(record)
            return
        cur = self.x.imu
        where = epochs.placement(record.t_s, cur.t_s, cur.t_real_s, self.config.imu_gap_s)
        if where == epochs.WAIT:
            # not yet fused: the IMU samples before it that arrive after it (another key,
            # delivered a little later) are still in time order, not late
            bisect.insort(self._waiting, record, key=_time)
            return
        self._last_optical = True
        self._t_last = max(self._t_last, record.t_s)
        if where == epochs.NOW:
            self._epoch(record)
        else:  # no IMU to wait for: a gap
            self._fuse_waiting(None)
            self._fuse_or_start(record, None)

    def _fuse_waiting(self, closing: ImuSample | None) -> None:
        """Fuse the records waiting for the IMU up to ``closing`` (the sample after them;
        None: all, on the held sample)."""
        w = self._waiting
        while w and (closing is None or w[0].t_s <= closing.t_s):
            self._fuse_or_start(w.popleft(), closing)

    def _fuse_or_start(self, record, closing: ImuSample | None) -> None:
        if not self.initialized:  # an epoch before restarted the filter
            self._bootstrap(record)
            return
        # in a replay, the late record itself is counted (records, readings, rejects,
        # status) as it would have been in time order, when its closing sample is re-fused
        with self.replay.fusing(record):
            self._epoch(record, closing)

    def _epoch(self, record, closing: ImuSample | None = None) -> None:
        """Predict to the record's time, update with it, checkpoint."""
        self._predict(record.t_s, closing)
        if self.health.lost(self.x, self._pos_sigma_m(), record.t_s):
            # a long blackout (no IMU, no optical): the prior is too wide for any
            # linearised update to be trusted - start again from a start-up graph
            self._restart("lost")
            self._bootstrap(record)
            return
        model = self._models[type(record)]
        self.health.count_optical(model.kind)
        self._update(model, record)
        propagation.reset(self._pim, self.x.b)  # empty, with the updated bias
        if not self._finite():
            self.health.cause = "non-finite"  # nothing after it could be trusted, or noticed
        if self.health.cause:  # in a replay too: the rest of it starts the new filter
            self._restart(self.health.cause)
            return
        self._record_epoch()
        self._checkpoint()
        if self._on_epoch is not None and self.health.counting:
            self._on_epoch((record, len(self.traj) - 1))

    def _restart(self, cause: str) -> None:
        """The state is lost (``cause``: "diverged", "lost"): start again from a start-up
        graph (:class:`~lumenpose.fusion.startup.GraphInitializer`)."""
        self.health.restarted(cause)
        self._kept = {blk.field: blk.keep(self.x) for blk in self.blocks}
        self._q_kept = self.x.noise.q
        self.initialized = False
        self._init = GraphInitializer(self._with_kept_mountings(), restart=True)
        self.replay.history.clear()

    def _integrate_imu(self, s: ImuSample) -> None:
        """Fuse the optical records waiting for ``s`` (each at its own time inside the
        interval ``s`` closes), then integrate up to ``s``."""
        self._last_optical = False
        self.health.count("imu")
        if s.t_s <= self.x.imu.s[C_T]:
            self.health.count("duplicates")
            return
        if self._waiting:
            self._fuse_waiting(s)
            if not self.initialized:  # restarted by one of them
                self._bootstrap(s)
                return
        self._integrate_to(s.t_s, s)
        if s.t_s > self._t_last:
            self._t_last = s.t_s
        if self.imu_rate is not None and self.health.counting:
            self.imu_rate.append((s.t_s, self.predict_now()))

    def _integrate_to(self, t_s: float, closing: ImuSample | None) -> None:
        c = self.x.imu.s  # the cursor's state: its gap count read raw (a sample's path)
        gaps = c[C_GAPS]
        if closing is None:
            propagation.advance(self._pim, c, t_s, False, 0.0, _ZERO3, _ZERO3, self._noise)
        else:
            propagation.advance(self._pim, c, t_s, True, closing.t_s, closing.accel_m_s2,
                                closing.gyro_rad_s, self._noise)  # fmt: skip
        if c[C_GAPS] != gaps:
            self.health.count("imu_gaps", int(c[C_GAPS] - gaps))

    def _predict(self, t_s: float, closing: ImuSample | None = None) -> None:
        """To the epoch ``t_s``: the IMU integrated up to it (``closing``: the sample whose
        interval holds ``t_s``; None: the newest held), then ``x <- pim.predict(x)``,
        ``P <- Phi P Phi^T + Q`` (plus the gap's noise across an IMU gap), and the PIM
        emptied for the next interval."""
        if t_s > self.x.imu.t_s:
            self._integrate_to(t_s, closing)
        pim = self._pim
        T = pim[propagation.DT]
        if T <= 0:
            return
        x, c = self.x, self.config
        R_j, p_j, v_j, F, Q = propagation.transition(pim, x.R, x.p, x.v, self._g)
        if c.gyro_scale_sigma > 0 or c.accel_scale_sigma > 0:
            dth = float(np.linalg.norm(pim[propagation.ZETA : propagation.ZETA + 3]))
            dv = float(np.linalg.norm(pim[propagation.ZETA + 6 : propagation.ZETA + 9]))
            Q = Q + scale_error_covariance_of(dth, dv, T, c.gyro_scale_sigma, c.accel_scale_sigma)
        if x.noise.q != 1.0:  # the IMU's process-noise scale (:mod:`~.adaptive`)
            Q = Q * x.noise.q
        lag = x.imu.take_lag()
        if lag != (0.0, 0.0):
            Q = Q + lag_covariance(lag, T)
        gap_s = x.imu.take_gap()
        if gap_s > 0:
            # across an IMU gap the held sample is no gyro/accelerometer measurement: the
            # biases do not act on that part of the prediction, and optical updates must not
            # explain the hold's error as a bias (they would, through Phi's bias columns)
            held = min(1.0, gap_s / T)
            F[self.layout.nav, self.layout.bias] *= 1.0 - held
            Q = Q + gap_covariance(gap_s, c.gap_gyro_sigma_rad_s, c.gap_accel_sigma_m_s2)
        # td a random walk, stations and anchors constant: none is moved by the IMU, so
        # with F = diag(F15, I) only their cross-covariance moves, F15 P[15, rest]
        P = propagation.propagate_covariance(x.P, F, Q)
        for blk in self.blocks:
            blk.walk(P, T)
        x.P, x.R, x.p, x.v, x.t_s = P, R_j, p_j, v_j, t_s
        propagation.reset(pim, x.b)

    # -- updates -------------------------------------------------------------------------
    def _reading_pose(self, R: np.ndarray, p: np.ndarray, v: np.ndarray, td_s: float,
                      n_cols: int):  # fmt: skip
        """``(R', p', J)``: the body pose a reading stamped at the epoch was taken at, and
        ``J`` (6 x n_cols), the derivative of its tangent by the error state's first
        ``n_cols`` of ``[dtheta, dp, dv, dtd]`` (the sensor's clock's columns: 6, 9 or 10).
        With no time offset (not estimated, stated 0: 6 columns) it is the epoch's pose,
        ``J = None`` (I).

        With one, the pose ``td`` later on the IMU's rates (module docstring), to first
        order in the error state ``d = [dtheta, dp, dv, dtd]`` (``C = R^T R' = Exp(phi)``,
        ``J_r`` its right Jacobian, ``f_b = f - b_a``):

            dtheta' = C^T dtheta + J_r(phi) (omega + omega' td) dtd
            dp'     = C^T dp - (td^2 / 2) C^T [f_b]x dtheta + td R'^T dv + R'^T (v + a td) dtd

        (the biases' terms, ``-td`` times their error, are left out: ``< 1e-6`` of a
        reading for ``|td| <= 10 ms``). The rates are one sample's, noisy: see
        :meth:`_extrapolation_covariance`."""
        if n_cols == 6:
            return R, p, None
        cur, b = self.x.imu, self.x.b
        f, w, w_dot = cur.rate if cur.rate is not None else (cur.accel, cur.gyro, np.zeros(3))
        omega = w - b[3:6]
        f_b = f - b[0:3]
        a = R @ f_b + self._g
        phi = omega * td_s + 0.5 * td_s * td_s * w_dot
        C = gtsam.Rot3.Expmap(phi).matrix()
        R1 = R @ C
        p1 = p + v * td_s + 0.5 * td_s * td_s * a
        J = np.zeros((6, 10))
        J[0:3, 0:3] = C.T
        J[3:6, 0:3] = (-0.5 * td_s * td_s) * C.T @ skew(f_b)
        J[3:6, 3:6] = C.T
        J[3:6, 6:9] = td_s * R1.T
        J[0:3, 9] = gtsam.Rot3.ExpmapDerivative(phi) @ (omega + w_dot * td_s)
        J[3:6, 9] = R1.T @ (v + a * td_s)
        return R1, p1, J[:, :n_cols]

    def _extrapolation_covariance(self, td_s: float) -> np.ndarray:
        """The covariance (6 x 6, reading pose tangent) the sample's white noise gives the
        extrapolation by ``td``: ``td^2`` times the gyro's per-sample variance ``N_g^2 /
        dt`` (``N_g`` the noise density, ``dt`` the sample interval), and ``(td^2 / 2)^2``
        times the accelerometer's. At 200 Hz and ``td`` = 5 ms a BMI088-class gyro gives
        ~2e-5 rad: more than a 1 um reading resolves at a metre."""
        dt = self.x.imu.interval_s
        if not dt > 0.0:
            dt = self.config.imu_gap_s
        imu = self.config.imu
        var_rot = (td_s * imu.gyro_noise_rad_s_rthz) ** 2 / dt
        var_pos = (0.5 * td_s * td_s * imu.accel_noise_m_s2_rthz) ** 2 / dt
        return np.diag([var_rot] * 3 + [var_pos] * 3)

    def _update(self, model, record) -> None:
        """The record's rows (its model's :meth:`ekf_rows`, at the reading's pose): each
        block gated on its own, the blocks that pass in one Joseph update, each block's
        ``R`` times its noise scale. Sets the epoch's accepted mask."""
        x = self.x
        pose_cols, td_stated = self._clocks[model.kind]
        td = x.td_s if td_stated is None else td_stated
        R1, p1, J = self._reading_pose(x.R, x.p, x.v, td, len(pose_cols))
        shift = None if self._mount is None else self._mount.shift(model, x.mountings)
        kwargs, taking = {}, []  # the blocks that take part: their values into the rows
        for blk in self.blocks:
            args = blk.rows(model, record, getattr(x, blk.field))
            if args is not None:
                kwargs.update(args)
                taking.append(blk)
        if shift is not None:  # the model sees B D for B (Mountings): B D M0 = B M_hat
            R1, p1 = _shifted(R1, p1, shift)
            taking.append(self._mount)
        rows = model.ekf_rows(record, R1, p1, **kwargs)
        cols, H_extra = pose_cols, None
        if taking:  # the rows in the blocks' columns, after the pose's, by the model's H
            parts = [b.extra_rows(model, record, R1, p1, getattr(x, b.field), rows) for b in taking]
            H_extra = np.hstack([h for h, _ in parts])
            cols = np.concatenate([pose_cols] + [c for _, c in parts])
        if shift is not None:
            rows.H = rows.H @ shift[2]  # by the (reading's) body pose: H' Ad(D^-1)
        if J is not None:
            rows.R = rows.R + rows.H @ self._extrapolation_covariance(td) @ rows.H.T
            rows.H = rows.H @ J
        self._mask = np.zeros(rows.n_items, dtype=bool)
        if rows.items.size == 0:
            return
        for key, usable in zip(rows.keys, rows.usable.tolist(), strict=True):
            if not usable:  # behind the sensor, or not finite
                self.health.count("behind_sensor")
                self.health.block(key, False, np.nan, np.inf, record.t_s)
        scale_keys, scales = self._block_scales(model, rows.keys)
        clock = (len(pose_cols), td_stated, None if shift is None else model)
        self._mask[rows.items] = self._gate_and_update(rows, record.t_s, (scale_keys, scales),
                                                       cols, H_extra, clock)  # fmt: skip

    def _gate_and_update(self, rows: EkfRows, t_s: float, block_scales: tuple,
                         cols: np.ndarray, H_extra: np.ndarray | None,
                         clock: tuple) -> np.ndarray:  # fmt: skip
        """Gate, then update; returns which blocks were accepted.

        Gate: each block of ``dof`` rows on its own, ``y^T S^-1 y <= chi2(dof, p)`` with
        its marginal ``S = H P H^T + lambda R`` (``block_scales``: each block's scale key and
        ``lambda``, its sensor's or its anchor's; the blocks, passed or not, go to the
        noise split, :mod:`~.adaptive`); rejects are counted, and a
        run of them lasting ``divergence_s`` after the start's hold-off declares
        divergence. Update: the blocks that pass, in one Joseph form
        (:func:`lumenpose.fusion.update.joseph_update`; the rows are zero but in the
        columns ``cols``: optical readings measure the pose, and the time offset; with
        ``H_extra``, the rows in a refined station's or in the anchors' columns, after
        them); ``clock``: the sensor's ``(pose columns, stated td or None, its model if its
        mounting is estimated)``, for the iterated update's repredictions."""
        dof = rows.dof
        y = rows.z - rows.h
        scale_keys, scales = block_scales
        one = scales[0] if all(s is scales[0] for s in scales) else None  # a sensor's
        if one is not None:
            Rm = rows.R if one.value == 1.0 else one.value * rows.R
        else:  # blocks of different anchors: D R D, D = diag(sqrt(lambda)) per row
            d = np.sqrt(np.repeat([s.value for s in scales], dof))
            Rm = rows.R * np.outer(d, d)
        H = rows.H if H_extra is None else np.hstack([rows.H, H_extra])
        iterate = self._pos_sigma_m() > self.config.iterate_above_m  # of the prior
        threshold = self._gate[dof]
        nis, ok, dx, P, pred = update.gated_update(self.x.P, H, cols, y, Rm, dof, threshold,
                                                   rows.usable)  # fmt: skip
        ratios = nis / threshold
        innov = np.abs(y) if dof == 1 else np.hypot(y[0::2], y[1::2])
        if self.innovations is not None and self.health.counting:
            signed = y if dof == 1 else innov
            blocks_all = zip(rows.keys, signed, ratios, rows.usable, strict=True)
            self.innovations.extend((t_s, k, float(v), float(r)) for k, v, r, u in blocks_all if u)
        x = self.x
        self.health.gate_outcome(x, rows.keys, rows.usable.tolist(), ok.tolist(),
                                 innov.tolist(), ratios.tolist(), t_s)  # fmt: skip
        if self.config.adapt_noise:
            x.noise.observe(y, pred, dof, scale_keys, rows.usable, x.scales)
            # a scale at its bound: no noise level explains these innovations, the state
            # is wrong (a confident start on a wrong hypothesis grows it there in ~1 s,
            # while the readings it still accepts keep the run of rejects short); with a
            # scale per anchor, the sensor's median (one anchor's readings can be wrong)
            per_anchor = self.config.noise_scale_per_anchor
            level = self._sensor_scale(rows.keys[0][0]) if per_anchor else scales[0].value
            self.health.noise_level(x, level, t_s)
        n_ok = int(np.count_nonzero(ok))
        if n_ok == 0:
            return ok
        if iterate:
            idx = None if n_ok == ok.size else np.flatnonzero(np.repeat(ok, dof))
            dx, P = self._iterated(rows, idx, Rm, cols, H_extra, dx, P, clock)
        self.x.P = P
        self._inject(dx)
        self.health.count("readings_fused", n_ok)
        return ok

    def _iterated(self, rows: EkfRows, idx, R: np.ndarray, cols: np.ndarray,
                  H_extra: np.ndarray | None, dx: np.ndarray, P: np.ndarray,
                  clock: tuple):  # fmt: skip
        """``(dx, P+)`` of the update with the rows ``idx`` (None: all) and noise ``R``,
        iterated from its first step ``(dx, P)`` (IEKF, while the prior position sigma
        exceeds ``config.iterate_above_m``: after a gap, at start-up, a 1 um reading is more
        precise than the model's linearisation is then accurate): relinearised at the
        updated state, with the prior kept, ``h <- h(x_i) - H_i dx_i``."""
        pick = (lambda a: a) if idx is None else (lambda a: a[idx])
        z = pick(rows.z)
        E = None if H_extra is None else pick(H_extra)
        n_cols, td_stated, mounted = clock
        mount = None if mounted is None else self._mount
        if mount is not None:  # its rows are the last six of H_extra's (_update)
            assert E is not None
            E, m_cols = E[:, :-6], cols[-6:]
        Rm = R if idx is None else R[np.ix_(idx, idx)]
        P0 = self.x.P
        for _ in range(1, self.config.iterations_max):
            Rr, p, v, _, fields = self._retract(dx)
            td = fields["td_s"] if td_stated is None else td_stated
            R1, p1, J = self._reading_pose(Rr, p, v, td, n_cols)
            if mount is not None:  # the mounting at the iterate too: its prior is wide
                shift = mount.shift(mounted, fields["mountings"])
                R1, p1 = _shifted(R1, p1, shift)
            h, H = map(pick, rows.repredict(R1, p1))  # the station at the prior
            if not (np.isfinite(h).all() and np.isfinite(H).all()):
                break  # a reading the iterate cannot predict (behind, a plane missed)
            extra = [] if E is None else [E]
            if mount is not None:
                H_m = mount.mounting_rows(mounted, H)
                h = h - H_m @ dx[m_cols]
                H = H @ shift[2]
                extra.append(H_m)
            if J is not None:
                H = H @ J
            h = h - H @ dx[cols[:n_cols]]  # the prediction at the prior mean, linearised at dx
            H = np.hstack([H, *extra])
            new, P = update.joseph_update(P0, H, cols, z - h, Rm)
            step, dx = new - dx, new
            if np.abs(step[0:6]).max() < 1e-7:
                break
        return dx, P

    def _finite(self) -> bool:
        """The state and its covariance are finite (a NaN compares false with every
        threshold: it would pass every test after it, forever)."""
        x = self.x
        return math.isfinite(x.P.trace() + x.p[0] + x.p[1] + x.p[2] + x.v[0] + x.R[0, 0])

    def _pos_sigma_m(self) -> float:
        """The prior's largest position sigma (body axes), m."""
        P = self.x.P
        i = self._pos0
        return math.sqrt(max(P[i, i], P[i + 1, i + 1], P[i + 2, i + 2]))

    def _retract(self, dx: np.ndarray):
        """``(R, p, v, b, fields) = x [+] dx``, ``fields`` the blocks' values by field (and
        ``td_s``, estimated or not)."""
        x = self.x
        R, p, v, b = propagation.retract(x.R, x.p, x.v, x.b, dx)
        new = {"td_s": x.td_s}
        for blk in self.blocks:
            new[blk.field] = blk.retract(getattr(x, blk.field), dx)
        return R, p, v, b, new

    def _inject(self, dx: np.ndarray) -> None:
        """``x <- x [+] dx``; the error state is zero again (the PIM takes the new bias when
        it is emptied after the epoch)."""
        x = self.x
        x.R, x.p, x.v, x.b, fields = self._retract(dx)
        for name, value in fields.items():
            setattr(x, name, value)

    @property
    def stations(self) -> dict:
        """The refined Lighthouse stations: id to ``(BaseStation, 6x6 covariance in
        [dtheta, do])``; empty when they are not refined."""
        if not self.initialized:
            return {}
        return self._refined(Stations)

    @property
    def anchors(self) -> dict:
        """The refined anchors: id to ``(position (3,), 3x3 covariance)``, world frame, m;
        empty when they are not refined (``FusionConfig.estimate_anchors``)."""
        if not self.initialized:
            return {}
        return self._refined(Anchors)

    @property
    def mountings(self) -> dict:
        """The estimated mountings: sensor kind to ``(Mounting, 6x6 covariance in
        [dtheta, dt])`` (sensor frame, on the right of ``body_T_sensor``); empty when none
        is estimated (:attr:`~lumenpose.sensors.agent.SensorSetup.estimates_mounting`)."""
        if not self.initialized:
            return {}
        return self._refined(Mountings)

    def _refined(self, kind) -> dict:
        """Id to ``(estimate, covariance)`` of each block of the component ``kind``."""
        for blk in self.blocks:
            if isinstance(blk, kind):
                value, P = getattr(self.x, blk.field), self.x.P
                return {i: (value[i], P[np.ix_(c, c)].copy()) for i, c in blk.cols_of.items()}
        return {}

    # -- history -------------------------------------------------------------------------
    def _record_epoch(self) -> None:
        x = self.x
        n = self.layout.n_core
        self.traj.append(x.t_s, x.R, x.p, x.v, x.b, x.P[:n, :n], self._mask)
        self._mask = None

    def _checkpoint(self) -> None:
        self.replay.history.checkpoint(self.x.copy(), self._t_last)

    def _remember(self, record) -> None:
        self.replay.history.remember(record, self._t_last)

    def _late(self, record) -> None:
        """Fuse a record older than the newest at its own time: back to the checkpoint
        before it, then every record after that again, in time order (the in-order run's
        result, to the last bit). Where the replay's own decisions restart the filter
        (divergence, or lost), the records after that one start the new filter."""
        cp, records = self.replay.rewind(record)
        self.x = cp.copy()  # a copy: the checkpoint stays as it was
        self._waiting.clear()  # they are in the history, after the checkpoint
        # rejects seen before the late record arrived were decided on a state without it:
        # the replay decides again, and only its decisions can declare divergence
        self.health.cause = None
        propagation.reset(self._pim, self.x.b)
        self.traj.truncate_after(cp.t_s)
        self._t_last = cp.t_s
        restarted = False
        with self.replay.run(record):
            for r in records:
                restarted = restarted or not self.initialized
                with self.replay.fusing(r):
                    if not restarted:
                        self._apply(r)  # already in the history
                        continue
                    try:
                        self.process(r)  # into the new filter's (emptied) history
                    except LumenposeError:
                        pass  # accepted when it arrived; a start-up refusal is no news


def _time(record) -> float:
    return record.t_s


def _shifted(R: np.ndarray, p: np.ndarray, shift: tuple) -> tuple[np.ndarray, np.ndarray]:
    """The body pose ``B D`` a model with its stated mounting is given for ``B``
    (:class:`~lumenpose.fusion.blocks.Mountings`; ``shift = (R_D, t_D, Ad(D^-1))``)."""
    R_D, t_D, _ = shift
    return R @ R_D, p + R @ t_D


def _embed(A: np.ndarray, extra: np.ndarray) -> np.ndarray:
    """The core states' covariance ``A`` with the block ``extra`` of the states after them
    (the time offset, the stations, the anchors) on the diagonal, uncorrelated with them."""
    n, k = len(A), len(extra)
    out = np.zeros((n + k, n + k))
    out[:n, :n] = A
    out[n:, n:] = extra
    return out
