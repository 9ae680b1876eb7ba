"""Error-state EKF: IMU preintegration between optical epochs, one update per reading.

State: ``gtsam.NavState`` (pose, world velocity) + ``gtsam.imuBias.ConstantBias``; error
state (15) in GTSAM's tangent order ``[omega, p, v, b_acc, b_gyro]`` - ``Pose3`` local
coordinates (body-frame increments), world-frame velocity (the ``CombinedImuFactor``'s
velocity variable), bias in ``ConstantBias`` order. (DESIGN.md says "NavState tangent":
the order is NavState's; the velocity increment is world-frame here so that the EKF and
the factor graphs share one tangent space, and ``P`` is comparable to GTSAM marginals.)

Propagation. IMU samples go into a ``PreintegratedCombinedMeasurements`` (C++, ~2 us each).
At an optical epoch the nominal state is ``pim.predict`` and ``P <- Phi P Phi^T + Q`` with
``(Phi, Q)`` from :func:`lumenpose.fusion.imu.epoch_transition`: GTSAM's own prediction Jacobians,
equal to the linearised ``CombinedImuFactor`` the smoothers use (tested), so the filter and
the graphs share one IMU model; filterpy's ``kalman.predict`` does the covariance algebra.

Update. A CCD detection gives one row per valid unit (a dead unit is simply absent), a PSD
observation two rows per emitter, predicted for all at once by the models' compiled
``predict_stack``. Each unit (emitter) passes its own chi-square gate first (NIS against
its marginal innovation covariance > chi2(dof, ``gate_probability``): rejected and counted
per sensor and anchor); the rows that pass make one Joseph-form update
(:func:`lumenpose.fusion.update.joseph_update`: filterpy's ``kalman.update`` algebra at rank k,
compiled - the same numbers, tested, at an eighth of the cost). For this linearisation that
is the result of sequential scalar updates, and a surveyed anchor's error correlates the
rows as it should. The error state is injected into the nominal state (``Pose3.retract``)
and reset.

Late and out-of-order records. A checkpoint per epoch is kept for ``history_s`` (and the
newest one before that), the records back to the oldest checkpoint (at most 10 x
``history_s``: an optical blackout); a record older than the newest one rolls the filter
back to the last checkpoint before it and re-fuses everything after it in time order,
restarting where time order would (divergence, or a prior too wide) with the rest of the
replay starting the new filter. The result is the in-order run's, to the last bit (tested
with every optical record 10-150 ms late). Older than the oldest checkpoint, or needing
records no longer kept: :class:`LateRecordError` (counted).
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass

import gtsam
import numpy as np
from filterpy import kalman
from scipy.stats import chi2

from lumenpose.sensors.errors import InputError, LumenposeError
from lumenpose.sensors.records import CcdDetection, ImuSample, PsdObservation

from . import update
from .config import FusionConfig
from .imu import Preintegration, epoch_transition, preintegration_params
from .models import ccd_reading, psd_impact
from .results import EstimatedTrajectory
from .startup import InitialState, SnapshotInitializer

_ZERO15 = np.zeros(15)


_KEEP_MAX_HISTORIES = 10  # records kept at most this many history_s (an optical blackout)


class LateRecordError(LumenposeError, ValueError):
    """A record older than the estimator's history horizon."""


class UnknownAnchorError(LumenposeError, KeyError):
    """A record names an anchor/emitter id that is not in the layout."""


@dataclass
class AnchorStatus:
    """Innovation statistics of one (sensor, anchor) pair."""

    accepted: int = 0
    rejected: int = 0
    last_innovation: float = float("nan")  # m (CCD) or norm in m (PSD)
    last_test_ratio: float = float("nan")  # NIS / gate threshold (> 1: rejected)
    last_fusion_t_s: float = float("nan")


@dataclass
class EkfCounters:
    imu: int = 0
    ccd: int = 0
    psd: int = 0
    readings_fused: int = 0
    gate_rejects: int = 0
    behind_sensor: int = 0
    late_refused: int = 0
    replays: int = 0
    unknown_anchor: int = 0
    imu_gaps: int = 0
    duplicates: int = 0
    resets: int = 0  # divergence detected (consecutive gate rejects): re-started


@dataclass(slots=True)
class _Checkpoint:
    t_s: float
    nav: gtsam.NavState
    bias: gtsam.imuBias.ConstantBias
    P: np.ndarray
    t_imu: float
    last_imu: tuple  # (accel, gyro) arrays, or process_imu_values's 7 floats
    n_epochs: int
    t_imu_real: float
    in_gap: bool
    consecutive_rejects: int


def _kind(record) -> int:
    """History order at equal times: IMU (0) before an optical record (1)."""
    return 0 if type(record) is ImuSample else 1


def _buffered(record, seq: int) -> tuple[float, int, int, object]:
    """History entry ``(t_s, kind, seq, record)``: sorts by time, IMU (kind 0) before an
    optical record at the same time, then arrival (``seq`` is unique: records never compare)."""
    return (record.t_s, _kind(record), seq, record)


class EkfEstimator:
    """Real-time estimator. ``process(record)`` in any order; ``trajectory()`` at epochs.

    ``mirror_imu=True`` (a live node asking for :meth:`predict_now_matrix` after every IMU
    sample): the PIM is fed lazily and its mean mirrored in compiled code, so that state
    costs no GTSAM call (:class:`lumenpose.fusion.imu.Preintegration`); same numbers either way."""

    def __init__(
        self,
        config: FusionConfig,
        initial: InitialState | None = None,
        record_imu_rate: bool = False,
        mirror_imu: bool = False,
    ):
        self.config = config
        self.mirror_imu = mirror_imu
        self.params = preintegration_params(config.imu, config.integration_sigma)
        self._P = np.zeros((15, 15))  # error-state covariance; replaced, never mutated
        self.counters = EkfCounters()
        self._mask: np.ndarray | None = None  # readings of the current epoch that passed
        self.refused: list[tuple[object, Exception]] = []
        self.status: dict[tuple[str, int], AnchorStatus] = {}
        self.traj = EstimatedTrajectory()
        self.imu_rate: list[tuple[float, gtsam.NavState]] | None = [] if record_imu_rate else None
        self._gate = {
            1: chi2.ppf(config.gate_probability, 1),
            2: chi2.ppf(config.gate_probability, 2),
        }
        lay = config.layout
        self._positions = {int(i): lay.positions_m[k] for k, i in enumerate(lay.ids)}
        self._R_bs = np.asarray(config.body_R_sensor, float)
        self._t_bs = np.asarray(config.body_t_sensor_m, float)
        self._buffer: deque[tuple[float, int, int, object]] = deque()
        self._buffer_from = -np.inf  # every record after this time is in the buffer
        self._keep_s = config.history_s + 0.1  # records kept at least this long
        self._checkpoints: deque[_Checkpoint] = deque()
        self._seq = 0
        self._replaying = False
        self._init = SnapshotInitializer(config)
        if config.ccd_sensor is not None:
            self._units = ccd_reading.UnitStack.of(config.ccd_sensor.units)
            self._all_units = np.arange(config.ccd_sensor.n_units)
        self._pre_init_imu: deque[ImuSample] = deque()  # samples seen before the start
        self.initialized = False
        self._t_last = -np.inf
        self._last_optical = False
        if initial is not None:
            self._start(initial)

    # -- public --------------------------------------------------------------------------
    def process(self, record) -> None:
        """Fuse one record. Raises ``InputError``, ``UnknownAnchorError`` or
        ``LateRecordError`` for records it cannot use (after counting them)."""
        if type(record) is ImuSample and self.initialized and not self._is_late(record):
            self._integrate_imu(record)  # the common case, checked cheaply first
            self._last_optical = False
            self._remember(record)
            return
        if not isinstance(record, ImuSample | CcdDetection | PsdObservation):
            raise InputError(f"unsupported record type {type(record).__name__}")
        self._validate(record)
        if not self.initialized:
            self._bootstrap(record)
            return
        if self._is_late(record):
            self._late(record)
            return
        self._apply(record)
        self._remember(record)

    def process_imu_values(self, v: tuple) -> None:
        """Fuse one IMU sample given as the wire's floats ``v = (t_s, gyro_rad_s (3),
        accel_m_s2 (3))``: :meth:`process` of that :class:`ImuSample`, same numbers, same
        errors. With ``mirror_imu``, an in-order sample (the live node's common case) takes
        one compiled call and no arrays: the mean, the queue row and the pose at IMU rate
        (:meth:`predict_now_matrix`) at once."""
        t = v[0] if len(v) == 7 else None  # else ImuSample.of_values refuses it, below
        if (
            t is not None
            and self.mirror_imu
            and self.initialized
            and self.imu_rate is None
            and t > self._t_last  # in order
            and t > self._t_imu  # dt > 0
            and t <= self._t_imu_real + self.config.imu_gap_s  # no gap to note
        ):
            if not self._pim.integrate_values(v, t - self._t_imu):
                raise InputError(f"IMU sample at t={t} has non-finite values")
            self.counters.imu += 1
            self._t_imu_real = self._t_imu = self._t_last = t
            self._in_gap = False
            self._last_imu = v  # the held sample, as floats (_held_imu)
            self._last_optical = False
            self._keep(t, 0, v)  # kept as floats: a replay makes the record
            return
        self.process(ImuSample.of_values(v))

    def _is_late(self, record) -> bool:
        """Older than the newest record, or an IMU sample at the time of an optical record
        already fused (in time order the IMU sample comes first)."""
        return record.t_s < self._t_last or (
            record.t_s == self._t_last and type(record) is ImuSample and self._last_optical
        )

    def run(self, records, strict: bool = False) -> EstimatedTrajectory:
        """Process a sequence. ``strict=False``: a refused record is counted in
        ``self.refused`` (with its error) and the run goes on, as a node would."""
        for r in records:
            try:
                self.process(r)
            except LumenposeError as exc:
                if strict:
                    raise
                self.refused.append((r, exc))
        return self.trajectory()

    def trajectory(self) -> EstimatedTrajectory:
        return self.traj

    @property
    def nav(self) -> gtsam.NavState:
        return self._nav

    @property
    def bias(self) -> gtsam.imuBias.ConstantBias:
        return self._bias

    @property
    def P(self) -> np.ndarray:
        return self._P

    @property
    def t_now_s(self) -> float:
        """The time of :meth:`predict_now`: the newest IMU sample's, or the newest epoch's
        if an optical record came after it (a late IMU sample fused by a replay leaves the
        state there, not at its own time)."""
        return self._t_imu

    def predict_now(self) -> gtsam.NavState:
        """The state at the newest IMU time (epoch state + preintegrated IMU)."""
        return self._pim.pim.predict(self._nav, self._bias)

    def predict_now_matrix(self) -> np.ndarray:
        """``predict_now().matrix()`` (5x5, ``[[R, p, v], [0, 1, 0], [0, 0, 1]]``): the
        node's pose at IMU rate. With ``mirror_imu``, from the compiled mirror of the PIM's
        mean without a GTSAM call, into a buffer that the next call overwrites."""
        return self._pim.predict_matrix()

    # -- start-up ------------------------------------------------------------------------
    def _bootstrap(self, record) -> None:
        pre = self._pre_init_imu
        if isinstance(record, ImuSample):
            pre.append(record)
            while pre[0].t_s < record.t_s - self.config.history_s:
                pre.popleft()
            return
        init = self._init.add(record)
        if init is None:
            return
        self._start(init)
        samples = sorted(pre, key=lambda s: s.t_s)
        pre.clear()
        before = [s for s in samples if s.t_s <= init.t_s]
        if before:  # the newest sample before the start: held into the first epoch
            self._last_imu = (before[-1].accel_m_s2, before[-1].gyro_rad_s)
        for s in samples[len(before) :]:
            # newer than the records that started the filter, which came late: they are
            # part of the flight after the start (dropping them once left the filter a
            # ZOH behind, and with every optical record late it never caught up)
            self._integrate_imu(s)
            self._remember(s)

    def _start(self, init: InitialState) -> None:
        self._nav, self._bias = init.nav, init.bias
        self._P = np.array(init.P, dtype=float)
        self._pim = Preintegration(self.params, self._nav, self._bias, self.mirror_imu)
        self._t_epoch = self._t_imu = self._t_last = init.t_s
        self._last_imu = (np.zeros(3), np.zeros(3))
        self._gap_s = 0.0
        self._t_imu_real = init.t_s
        self._in_gap = False
        self._consecutive_rejects = 0
        self._diverged = False
        self.initialized = True
        self._record_epoch()
        self._checkpoint()

    # -- validation ----------------------------------------------------------------------
    def _validate(self, record) -> None:
        if isinstance(record, CcdDetection):
            if self.config.ccd_sensor is None:
                raise InputError("CCD detection but no ccd_sensor configured")
            if record.readings_m.shape != (self.config.ccd_sensor.n_units,):
                raise InputError(
                    f"CCD detection has {record.readings_m.size} readings, the "
                    f"sensor has {self.config.ccd_sensor.n_units} units"
                )
            ids = [record.anchor_id]
        elif isinstance(record, PsdObservation):
            if self.config.psd_camera is None:
                raise InputError("PSD observation but no psd_camera configured")
            ids = record.emitter_ids.tolist()
        else:
            return
        for i in ids:
            if i not in self._positions:
                self.counters.unknown_anchor += 1
                raise UnknownAnchorError(f"anchor id {i} is not in the layout")

    # -- record handling -----------------------------------------------------------------
    def _apply(self, record) -> None:
        if isinstance(record, ImuSample):
            self._integrate_imu(record)
            self._last_optical = False
            return
        self._last_optical = True
        self._propagate_to(record.t_s)
        if self._pos_sigma_m() > self.config.lost_sigma_m:
            # a long blackout (no IMU, no optical): the prior is too wide for any
            # linearised update to be trusted - start again from a snapshot
            self._restart()
            self._bootstrap(record)
            return
        if isinstance(record, CcdDetection):
            self.counters.ccd += not self._replaying
            self._update_ccd(record)
        else:
            self.counters.psd += not self._replaying
            self._update_psd(record)
        self._pim.reset(self._nav, self._bias)  # empty PIM, state and bias after the updates
        self._t_last = max(self._t_last, record.t_s)
        if self._diverged:  # in a replay too: the rest of it starts the new filter
            self._restart()
            return
        self._record_epoch()
        self._checkpoint()

    def _restart(self) -> None:
        """Every reading rejected for a while: the state is lost. Start again from a snapshot."""
        self.counters.resets += 1
        self.initialized = False
        self._init = SnapshotInitializer(self.config, restart=True)
        self._checkpoints.clear()
        self._buffer.clear()
        self._buffer_from = -np.inf  # every record after this time is in the buffer
        self._pre_init_imu.clear()

    def _integrate_imu(self, s: ImuSample) -> None:
        dt = s.t_s - self._t_imu
        self.counters.imu += not self._replaying
        if dt <= 0:
            self.counters.duplicates += not self._replaying
            return
        if s.t_s > self._t_imu_real + self.config.imu_gap_s:
            self._note_gap(self._t_imu, s.t_s)
        self._pim.integrate(s.accel_m_s2, s.gyro_rad_s, dt)
        self._t_imu_real = s.t_s
        self._in_gap = False
        self._t_imu = s.t_s
        if s.t_s > self._t_last:
            self._t_last = s.t_s
        self._last_imu = (s.accel_m_s2, s.gyro_rad_s)
        if self.imu_rate is not None and not self._replaying:
            self.imu_rate.append((s.t_s, self._pim.pim.predict(self._nav, self._bias)))

    def _propagate_to(self, t_s: float) -> None:
        dt = t_s - self._t_imu
        if dt > 0:  # zero-order hold of the newest IMU sample up to the epoch
            self._note_gap(self._t_imu, t_s)
            self._pim.integrate(*self._held_imu(), dt)
            self._t_imu = t_s
        if self._pim.delta_t_s <= 0:
            return
        nav_j, F, Q = epoch_transition(self._pim.pim, self._nav, self._bias)
        if self._gap_s > 0:
            # across an IMU gap the held sample is no gyro/accelerometer measurement: the
            # biases do not act on that part of the prediction, and optical updates must not
            # explain the hold's error as a bias (they would, through Phi's bias columns)
            held = min(1.0, self._gap_s / self._pim.delta_t_s)
            F[0:9, 9:15] *= 1.0 - held
            Q = Q + self._gap_noise(self._gap_s)
            self._gap_s = 0.0
        _, self._P = kalman.predict(_ZERO15, self._P, F, Q)  # filterpy: F P F^T + Q
        self._nav = nav_j
        self._t_epoch = t_s
        self._pim.reset(self._nav, self._bias)

    def _held_imu(self) -> tuple[np.ndarray, np.ndarray]:
        """The newest IMU sample's ``(accel, gyro)`` (held to an epoch after it)."""
        held = self._last_imu
        if len(held) == 7:  # process_imu_values's floats
            return np.array(held[4:7]), np.array(held[1:4])
        return held

    def _note_gap(self, t0: float, t1: float) -> None:
        """Accumulate the part of [t0, t1] lying more than ``imu_gap_s`` after the last
        real IMU sample: integrated by zero-order hold, it gets extra process noise."""
        start = max(t0, self._t_imu_real + self.config.imu_gap_s)
        if t1 > start:
            if not self._in_gap:
                self._in_gap = True
                self.counters.imu_gaps += not self._replaying
            self._gap_s += t1 - start

    def _gap_noise(self, g: float) -> np.ndarray:
        c = self.config
        Q = np.zeros((15, 15))
        Q[0:3, 0:3] = c.gap_gyro_sigma_rad_s**2 * g * np.eye(3)
        Q[3:6, 3:6] = c.gap_accel_sigma_m_s2**2 * g**3 / 3.0 * np.eye(3)
        Q[6:9, 6:9] = c.gap_accel_sigma_m_s2**2 * g * np.eye(3)
        return Q

    # -- updates -------------------------------------------------------------------------
    def _pose_rt(self) -> tuple[np.ndarray, np.ndarray]:
        pose = self._nav.pose()
        return pose.rotation().matrix(), pose.translation()

    def _anchor_cov(self, H_anchor: np.ndarray) -> np.ndarray:
        """Rows' covariance from the anchor's survey error (correlated across rows)."""
        s = self.config.anchor_sigma_m
        if s == 0.0:
            return np.zeros((len(H_anchor), len(H_anchor)))
        return (s * s) * (H_anchor @ H_anchor.T)

    def _update_ccd(self, det: CcdDetection) -> None:
        """One row per valid unit (a dead unit is absent), each gated on its own; the rows
        that pass make one Joseph update (the sequential scalar updates' result to first
        order, and a surveyed anchor's error correlates the rows as it should)."""
        key = ("ccd", det.anchor_id)
        every = bool(det.valid.all())
        rows = self._all_units if every else np.flatnonzero(det.valid)
        if rows.size == 0:
            self._mask = np.zeros(len(det.readings_m), dtype=bool)
            return
        Xa = self._positions[det.anchor_id]

        def model(R, t):
            return ccd_reading.predict_stack(self._units, rows, R, t, self._R_bs, self._t_bs, Xa)

        z_hat, H6, H_anchor, front = model(*self._pose_rt())
        Rm = self._anchor_cov(H_anchor)
        Rm.flat[:: rows.size + 1] += det.sigma_m**2
        usable = front  # False also for a non-finite prediction
        if not usable.all():
            for _ in range(int(np.count_nonzero(~usable))):
                self.counters.behind_sensor += 1
                self._status(key, False, np.nan, np.inf, det.t_s)
        z = det.readings_m if every else det.readings_m[rows]
        ok = self._fuse(z, z_hat, H6, Rm, usable, [key] * rows.size, 1, det.t_s, model)
        if every:
            self._mask = ok
        else:
            self._mask = np.zeros(len(det.readings_m), dtype=bool)
            self._mask[rows] = ok

    def _update_psd(self, obs: PsdObservation) -> None:
        """Two rows per emitter, gated per emitter; the emitters that pass: one update."""
        cam = self.config.psd_camera
        n = len(obs.emitter_ids)
        keys = [("psd", int(e)) for e in obs.emitter_ids]
        X = np.array([self._positions[int(e)] for e in obs.emitter_ids])

        def model(R, t):
            return psd_impact.predict_stack(cam, R, t, self._R_bs, self._t_bs, X)

        z_hat, H6, H_anchor, usable = model(*self._pose_rt())
        Rm = self._anchor_cov(H_anchor)
        for j in range(n):
            Rm[2 * j : 2 * j + 2, 2 * j : 2 * j + 2] += obs.covariances_m2[j]
            if not usable[j]:
                self.counters.behind_sensor += 1
                self._status(keys[j], False, np.nan, np.inf, obs.t_s)
        z = obs.impacts_m.ravel()
        self._mask = self._fuse(z, z_hat, H6, Rm, usable, keys, 2, obs.t_s, model)

    def _fuse(self, z, h, H6, Rm, usable, keys, dof: int, t_s: float, model) -> np.ndarray:
        """Gate each block of ``dof`` rows (NIS against its own marginal ``S``), then one
        Joseph update with the blocks that pass (:mod:`lumenpose.fusion.update`; the rows are
        ``[H6, 0]``: optical readings measure the pose alone). Returns the accepted blocks.

        ``model(R, t) -> (h, H6, H_anchor, front)`` re-predicts the rows at another pose:
        while the prior position sigma exceeds ``config.iterate_above_m`` (after a gap, at
        start-up) the update is iterated (IEKF), relinearising at the updated state - a
        1 um reading is then more precise than the model's linearisation is accurate."""
        y = z - h
        ratios = update.block_nis(self._P, H6, y, Rm, dof) / self._gate[dof]
        innov = np.abs(y) if dof == 1 else np.hypot(y[0::2], y[1::2])
        ok = usable & (ratios <= 1.0)
        oks = ok.tolist()
        blocks = zip(keys, usable.tolist(), oks, innov.tolist(), ratios.tolist(), strict=True)
        for key, u, good, inn, ratio in blocks:
            if not u:
                continue
            self._status(key, good, inn, ratio, t_s)
            if good:
                self._consecutive_rejects = 0
                continue
            self.counters.gate_rejects += not self._replaying
            self._consecutive_rejects += 1
            if self._consecutive_rejects >= self.config.reset_after_rejects:
                self._diverged = True
        n_ok = sum(oks)
        if n_ok == 0:
            return ok
        idx = None
        if n_ok < len(oks):
            idx = np.flatnonzero(np.repeat(ok, dof))
            z, h, H6, Rm = z[idx], h[idx], H6[idx], Rm[idx][:, idx]
        iterate = self._pos_sigma_m() > self.config.iterate_above_m
        P0 = self._P
        dx, self._P = update.joseph_update(P0, H6, z - h, Rm)
        for _ in range(1, self.config.iterations_max if iterate else 1):
            # relinearise at the updated state; the prior stays (P0, mean dx = 0)
            nav, _ = self._retract(dx)
            pose = nav.pose()
            h, H6, _, _ = model(pose.rotation().matrix(), pose.translation())
            if idx is not None:
                h, H6 = h[idx], H6[idx]
            h = h - H6 @ dx[0:6]  # the prediction at the prior mean, linearised at dx
            new, self._P = update.joseph_update(P0, H6, z - h, Rm)
            step, dx = new - dx, new
            if np.abs(step[0:6]).max() < 1e-7:
                break
        self._inject(dx)
        if not self._replaying:
            self.counters.readings_fused += n_ok
        return ok

    def _pos_sigma_m(self) -> float:
        """The prior's largest position sigma (body axes), m."""
        P = self._P
        return math.sqrt(max(P[3, 3], P[4, 4], P[5, 5]))

    def _retract(self, dx: np.ndarray):
        pose = self._nav.pose().retract(dx[0:6])
        return gtsam.NavState(pose, self._nav.velocity() + dx[6:9]), self._bias.retract(dx[9:15])

    def _inject(self, dx: np.ndarray) -> None:
        self._nav, self._bias = self._retract(dx)  # the PIM takes the new bias after the epoch

    def _status(self, key, ok: bool, innov: float, ratio: float, t_s: float) -> None:
        st = self.status.get(key)
        if st is None:
            st = self.status[key] = AnchorStatus()
        if not self._replaying:
            if ok:
                st.accepted += 1
            else:
                st.rejected += 1
        st.last_innovation, st.last_test_ratio = innov, ratio
        if ok:
            st.last_fusion_t_s = t_s

    # -- history -------------------------------------------------------------------------
    def _record_epoch(self) -> None:
        pose = self._nav.pose()
        self.traj.append(
            self._t_epoch,
            pose.rotation().matrix(),
            pose.translation(),
            self._nav.velocity(),
            self._bias.vector(),
            self._P,
            self._mask,
        )
        self._mask = None

    def _checkpoint(self) -> None:
        self._checkpoints.append(
            _Checkpoint(
                self._t_epoch,
                self._nav,
                self._bias,
                self._P,
                self._t_imu,
                self._last_imu,
                len(self.traj),
                self._t_imu_real,
                self._in_gap,
                self._consecutive_rejects,
            )
        )
        horizon = self._t_last - self.config.history_s
        while len(self._checkpoints) > 1 and self._checkpoints[1].t_s < horizon:
            self._checkpoints.popleft()

    def _remember(self, record) -> None:
        self._keep(record.t_s, _kind(record), record)

    def _keep(self, t_s: float, kind: int, item) -> None:
        """Into the history: ``(t_s, kind, seq, item)`` (:func:`_buffered`), then prune."""
        self._seq += 1
        self._buffer.append((t_s, kind, self._seq, item))
        if self._buffer[0][0] < self._t_last - self._keep_s:
            self._prune_buffer()

    def _prune_buffer(self) -> None:
        """Drop the records no replay can need: a replay starts at the newest checkpoint
        before the late record and re-fuses everything after it, and the oldest checkpoint
        kept is the newest one before the horizon - after an optical blackout longer than
        ``history_s`` that is the one before the blackout (dropping by the horizon alone,
        such a replay once ran on a zero-order hold: 121 mm off). Kept at most
        ``_KEEP_MAX_HISTORIES`` histories; a replay needing more is refused (:meth:`_late`)."""
        t = self._t_last
        horizon = t - self._keep_s
        cp0 = self._checkpoints[0].t_s
        if cp0 < horizon:
            horizon = max(cp0, t - _KEEP_MAX_HISTORIES * self.config.history_s)
        buf = self._buffer
        while buf[0][0] < horizon:
            self._buffer_from = buf.popleft()[0]

    def _late(self, record) -> None:
        cps = self._checkpoints
        if not cps or record.t_s < cps[0].t_s:
            self.counters.late_refused += 1
            raise LateRecordError(
                f"record at t={record.t_s:.6f} s is older than the history "
                f"horizon (oldest checkpoint {cps[0].t_s if cps else None})"
            )
        times = [c.t_s for c in cps]
        if isinstance(record, ImuSample):  # it belongs before an epoch at the same time
            k = bisect.bisect_left(times, record.t_s) - 1
        else:
            k = bisect.bisect_right(times, record.t_s) - 1
        if k < 0:
            self.counters.late_refused += 1
            raise LateRecordError(
                f"record at t={record.t_s:.6f} s precedes the oldest checkpoint ({times[0]:.6f} s)"
            )
        cp = cps[k]
        if cp.t_s < self._buffer_from:  # the records after it are no longer all kept
            self.counters.late_refused += 1
            raise LateRecordError(
                f"record at t={record.t_s:.6f} s needs a replay from {cp.t_s:.6f} s (the "
                f"checkpoint before it), older than the records kept ({self._buffer_from:.6f} s)"
            )
        while len(cps) > k + 1:
            cps.pop()
        self._nav, self._bias, self._P = cp.nav, cp.bias, cp.P
        self._t_epoch, self._t_imu, self._last_imu = cp.t_s, cp.t_imu, cp.last_imu
        self._t_imu_real, self._in_gap, self._gap_s = cp.t_imu_real, cp.in_gap, 0.0
        # rejects seen before the late record arrived were decided on a state without it:
        # the replay decides again, and only its decisions can declare divergence
        self._consecutive_rejects, self._diverged = cp.consecutive_rejects, False
        self._pim.reset(self._nav, self._bias)
        self.traj.truncate_after(cp.t_s)
        self._seq += 1
        late_seq = self._seq
        # the buffer is in fusion (= time) order: what follows the checkpoint is its tail
        items = [_buffered(record, late_seq)]
        while self._buffer and self._buffer[-1][0] > cp.t_s:
            items.append(self._buffer.pop())
        items.sort()
        self._buffer.extend(items)
        self._t_last = cp.t_s
        replaying, restarted = self._replaying, False
        self.counters.replays += 1
        try:
            for b in items:
                r = ImuSample.of_values(b[3]) if type(b[3]) is tuple else b[3]
                # the others were counted when they arrived (records, readings, rejects);
                # the late record is counted here, as it is fused, as in time order
                self._replaying = replaying or b[2] != late_seq
                restarted = restarted or not self.initialized
                if not restarted:
                    self._apply(r)  # already in the buffer
                    continue
                # the replay's own decisions restarted the filter (divergence, or lost):
                # as in time order, the records after that one start the new filter and
                # go into its (emptied) buffer
                try:
                    self.process(r)
                except LumenposeError:
                    pass  # accepted when it arrived; a start-up refusal is no news
        finally:
            self._replaying = replaying
