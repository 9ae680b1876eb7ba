"""EKF, fixed-lag and batch estimators on simulated trajectories with ground truth."""

from dataclasses import replace

import numpy as np
import pytest

from lumenpose.fusion import update
from lumenpose.fusion.baselines import dead_reckoning, sequential_snapshot
from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.fusion.errors import LateRecordError, UnknownAnchorError
from lumenpose.fusion.evaluation import ate, bound_rms, cramer_rao, filtering_bound, nees_band, rpe
from lumenpose.fusion.graph import BatchEstimator, FixedLagEstimator
from lumenpose.fusion.results import read_tum
from lumenpose.fusion.startup import InitialState
from lumenpose.sensors import faults
from lumenpose.sensors.errors import InputError
from lumenpose.sensors.records import CcdDetection, ImuSample
from lumenpose.sensors.scenario import PsdSchedule, preset, simulate


@pytest.fixture(scope="module")
def hover_ccd():
    sc = simulate(preset("hover", "ccd", 4.0), seed=5)
    cfg = FusionConfig.from_scenario(sc)
    return sc, cfg, EkfEstimator(cfg).run(sc.records)


@pytest.fixture(scope="module")
def flight_ccd():
    sc = simulate(preset("flight", "ccd", 6.0), seed=6)
    cfg = FusionConfig.from_scenario(sc)
    return sc, cfg, EkfEstimator(cfg).run(sc.records)


def test_ekf_starts_from_a_snapshot_and_tracks_a_hover_to_sub_mm(hover_ccd):
    sc, _, tr = hover_ccd
    assert tr.t_s[0] < 0.3  # started within the 0.2 s snapshot window
    acc = ate(tr, sc.truth_at, t_min_s=1.0)
    assert acc.pos_rmse_m < 0.3e-3 and np.rad2deg(acc.att_rmse_rad) < 0.01
    assert 3.0 < acc.nees_mean < 10.0  # 6 dof


def test_ekf_is_consistent_over_monte_carlo_runs():
    n, nees = 4, []
    for seed in range(n):
        sc = simulate(preset("walk", "psd", 3.0), seed=100 + seed)
        tr = EkfEstimator(FusionConfig.from_scenario(sc)).run(sc.records)
        nees.append(ate(tr, sc.truth_at, 1.0).nees_mean)
    lo, hi = nees_band(n)
    # time-averaged NEES of each run near 6; the average over runs inside a wide band
    assert 0.6 * lo < np.mean(nees) < 1.4 * hi


def test_one_emitter_at_a_time_still_gives_full_6dof_on_a_fast_flight():
    cfg = preset("flight", "psd", 6.0, psd=PsdSchedule(mode="sequential"))
    sc = simulate(cfg, seed=7)
    config = FusionConfig.from_scenario(sc)
    init = _truth_init(sc, 0.5)
    tr = EkfEstimator(config, init).run([r for r in sc.records if r.t_s >= 0.5])
    acc = ate(tr, sc.truth_at, 2.0)
    assert acc.pos_mean_m < 5e-3  # paper's 4-emitter PnP: 48.7 mm with all four in view
    assert np.rad2deg(acc.att_rmse_rad) < 0.2


def _truth_init(sc, t0, sig=(1e-3, 1e-3, 1e-3, 5e-3, 5e-3, 5e-3, 0.05, 0.05, 0.05)):
    from lumenpose.fusion.imu import bias_prior_sigmas
    from lumenpose.fusion.startup import initial_state_from_truth

    R, p, v, *_ = sc.truth_at(t0)
    return initial_state_from_truth(t0, R, p, v, [*sig, *bias_prior_sigmas(sc.config.imu)])


def test_out_of_order_records_give_the_same_trajectory_as_in_order(flight_ccd):
    sc, cfg, tr = flight_ccd
    shuffled = faults.delay(sc.records, 0.2, 0.03, np.random.default_rng(1), after_s=0.5)
    assert shuffled != sc.records
    ekf = EkfEstimator(cfg)
    tr2 = ekf.run(shuffled)
    assert ekf.counters.replays > 10 and ekf.counters.late_refused == 0
    assert len(tr2) == len(tr)
    assert np.abs(tr2.positions - tr.positions).max() < 1e-9


@pytest.mark.parametrize("late_s", [0.01, 0.05, 0.15])
def test_every_optical_record_late_gives_the_in_order_trajectory(flight_ccd, late_s):
    """Every detection arrives behind the IMU samples of the next ``late_s`` (a camera
    pipeline slower than the IMU's): each one is fused by a replay, and the result is the
    in-order run exactly, the IMU samples newer than the records that started the filter
    included."""
    sc, cfg, tr = flight_ccd
    late = sorted(sc.records, key=lambda r: r.t_s + (0.0 if type(r) is ImuSample else late_s))
    ekf = EkfEstimator(cfg)
    tl = ekf.run(late)
    assert ekf.counters.replays > 0.95 * sum(type(r) is CcdDetection for r in sc.records)
    assert len(tl) == len(tr) and np.array_equal(tl.positions, tr.positions)


@pytest.mark.long  # 5-7 s a case: make test-long
@pytest.mark.parametrize("late_s", [0.05, 0.15])
def test_a_filter_lost_in_a_replay_restarts_as_in_time_order(late_s):
    """Across a 0.5 s IMU gap at 200 deg/s the PSD filter's prior grows past
    ``lost_sigma_m`` and it restarts (once: the restart's hold-off keeps the new filter
    from restarting again while it converges), in time order, to 2.1 mm after 7 s. With every
    optical record late those restarts are found inside replays: the filter restarts at
    the same record and the rest of the replay starts the new one, as in time order; and
    a replay across the flight's 0.6 s without optical records (longer than
    ``history_s``) has its IMU samples. The result is the in-order run exactly."""
    sc = simulate(preset("flight", "psd", 10.0), seed=8)
    gap = faults.imu_gap(sc.records, 5.0, 0.5)
    cfg = FusionConfig.from_scenario(sc)
    ref = EkfEstimator(cfg)
    tr = ref.run(gap)
    assert ref.counters.restart_causes == {"lost": 1} == {"lost": ref.counters.resets}
    assert ate(tr, sc.truth_at, 7.0).pos_rmse_m < 3e-3
    t_opt = np.array([r.t_s for r in gap if type(r) is not ImuSample])
    assert np.diff(t_opt[t_opt > 7.0]).max() > cfg.history_s  # the blackout
    late = sorted(gap, key=lambda r: r.t_s + (0.0 if type(r) is ImuSample else late_s))
    ekf = EkfEstimator(cfg)
    tl = ekf.run(late)
    assert ekf.counters.replays > 700
    assert len(tl) == len(tr) and np.array_equal(tl.positions, tr.positions)
    for c in ("resets", "psd", "readings_fused", "gate_rejects", "late_refused"):
        assert getattr(ekf.counters, c) == getattr(ref.counters, c), c  # the late one counted


@pytest.mark.long  # ~30 s a case: make test-long
@pytest.mark.parametrize("late_s", [0.05, 0.15])
def test_gate_rejects_found_in_replays_restart_the_filter_as_in_time_order(flight_ccd, late_s):
    """0.8 s of 2 mm multipath on every CCD reading, the noise scale fixed: in time order
    the gate rejects them, the filter declares divergence once the run has lasted
    ``divergence_s`` and restarts. With every detection late that is decided inside
    replays; restarted there, with the rest of the replay starting the new filter, the
    result is the in-order run exactly."""
    sc, cfg, _ = flight_ccd
    cfg = replace(cfg, adapt_noise=False)
    win = [r for r in sc.records if 3.0 <= r.t_s < 3.8]
    bad, _ = faults.outliers(win, 1.0, np.random.default_rng(3), sc.layout.ids, 2e-3)
    after = [r for r in sc.records if 3.8 <= r.t_s < 4.6]  # the new filter starts ~4.0 s
    recs = [r for r in sc.records if r.t_s < 3.0] + bad + after
    ref = EkfEstimator(cfg)
    tr = ref.run(recs)
    assert ref.counters.restart_causes["diverged"] >= 1
    late = sorted(recs, key=lambda r: r.t_s + (0.0 if type(r) is ImuSample else late_s))
    ekf = EkfEstimator(cfg)
    tl = ekf.run(late)
    assert ekf.counters.resets == ref.counters.resets and ekf.counters.replays > 400
    assert len(tl) == len(tr) and np.array_equal(tl.positions, tr.positions)


def test_a_state_that_is_no_longer_finite_restarts_the_filter(flight_ccd):
    """A NaN compares false with every threshold, so a filter whose state went non-finite
    (seen on a hand-held Lighthouse log, from an iterated update) would pass every test
    after it and publish NaN forever. It restarts instead, counted as "non-finite", and
    every epoch it records is finite."""
    sc, cfg, _ = flight_ccd
    ekf = EkfEstimator(cfg)
    for r in sc.records:
        ekf.process(r)
        if r.t_s > 3.0 and ekf.initialized and not isinstance(r, ImuSample):
            break
    ekf.x.P = np.full_like(ekf.x.P, np.nan)  # as a numerical failure would leave it
    tr = ekf.run([r for r in sc.records if r.t_s > ekf.x.t_s])
    assert ekf.counters.restart_causes["non-finite"] == 1
    assert np.isfinite(ekf.trajectory().positions).all() and len(tr) > 100
    assert ate(tr, sc.truth_at, 4.5).pos_rmse_m < 1e-3


def test_an_iterate_that_cannot_be_predicted_keeps_the_last_step(flight_ccd):
    """The iterated update relinearises at each iterate; where a reading cannot be
    predicted there (behind the sensor, a light plane missed: NaN rows) it keeps the last
    finite step instead of updating with NaN."""
    sc, cfg, _ = flight_ccd
    ekf = EkfEstimator(replace(cfg, iterate_above_m=0.0))  # every update iterates
    for r in sc.records:
        ekf.process(r)
        if r.t_s > 1.0 and ekf.initialized and not isinstance(r, ImuSample):
            break
    det = next(r for r in sc.records if isinstance(r, CcdDetection) and r.t_s > ekf.x.t_s)
    model = ekf._models[CcdDetection]
    pose = ekf.x.nav.pose()
    rows = model.ekf_rows(det, pose.rotation().matrix(), pose.translation())
    first = rows.repredict
    rows.repredict = lambda R, t: tuple(np.full_like(a, np.nan) for a in first(R, t))
    P0 = ekf.x.P
    cols, td = ekf._clocks["ccd"]  # the pose's columns: no time offset
    dx1, P1 = update.joseph_update(P0, rows.H, cols, rows.z - rows.h, rows.R)
    dx, P = ekf._iterated(rows, None, rows.R, cols, None, dx1, P1, (len(cols), td, None))
    assert np.isfinite(dx).all() and np.isfinite(P).all()
    np.testing.assert_array_equal(dx, dx1)  # the first step's update, kept
    assert P.trace() < P0.trace()


def test_a_replay_needing_records_no_longer_kept_is_refused():
    """Records are kept back to the oldest checkpoint, at most 10 x ``history_s``: after an
    optical blackout longer than that, a late record whose replay would start before the
    blackout is refused (counted) instead of fused on a zero-order hold; the next in-order
    detections are fused as usual."""
    sc = simulate(preset("hover", "ccd", 4.0), seed=5)
    dark = [r for r in sc.records if type(r) is ImuSample or not 1.5 < r.t_s < 2.7]
    first = next(r for r in dark if type(r) is not ImuSample and r.t_s >= 2.7)
    before = [r for r in dark if r.t_s < first.t_s + 0.02 and r is not first]
    after = [r for r in dark if r.t_s >= first.t_s + 0.02]
    # history 0.2 s: the 1.2 s blackout's records are kept (at most 2 s): exact, as in order
    cfg = replace(FusionConfig.from_scenario(sc), history_s=0.2)
    ekf = EkfEstimator(cfg)
    ekf.run(before)
    ekf.process(first)
    ekf.run(after)
    assert ekf.counters.replays == 1 and ekf.counters.resets == 0  # not lost: dead reckoning
    assert np.array_equal(ekf.trajectory().positions, EkfEstimator(cfg).run(dark).positions)
    # history 0.1 s: kept at most 1 s, less than the blackout: refused
    ekf = EkfEstimator(replace(cfg, history_s=0.1))
    ekf.run(before)
    with pytest.raises(LateRecordError, match="older than the records kept"):
        ekf.process(first)
    assert ekf.counters.late_refused == 1 and ekf.counters.replays == 0
    ekf.run(after)
    assert ate(ekf.trajectory(), sc.truth_at, 3.0).pos_rmse_m < 1e-3


def test_records_older_than_the_horizon_are_refused_and_counted(flight_ccd):
    sc, cfg, _ = flight_ccd
    ekf = EkfEstimator(cfg)
    recs = [r for r in sc.records if r.t_s < 2.0]
    ekf.run(recs)
    old = next(r for r in recs if isinstance(r, CcdDetection) and r.t_s > 1.0)
    with pytest.raises(LateRecordError, match="older than the history horizon"):
        ekf.process(old)
    assert ekf.counters.late_refused == 1
    ekf.run([r for r in sc.records if 2.0 <= r.t_s < 2.5])  # and it keeps going
    assert ekf.trajectory().t_s[-1] > 2.4


def test_unknown_anchor_and_bad_shapes_raise_precise_errors_and_are_counted(hover_ccd):
    sc, cfg, _ = hover_ccd
    ekf = EkfEstimator(cfg)
    ekf.run([r for r in sc.records if r.t_s < 1.0])
    with pytest.raises(UnknownAnchorError, match="anchor id 99"):
        ekf.process(CcdDetection(1.0, 99, [0.07, np.nan, np.nan, np.nan]))
    with pytest.raises(InputError, match="3 readings, the sensor has 4"):
        ekf.process(CcdDetection(1.0, 1, [0.07, 0.07, 0.07]))
    with pytest.raises(InputError, match="unsupported record"):
        ekf.process("not a record")
    assert ekf.counters.unknown_anchor == 1
    ekf.run([r for r in sc.records if 1.0 <= r.t_s < 2.0])
    assert ate(ekf.trajectory(), sc.truth_at, 1.0).pos_rmse_m < 0.5e-3


def test_dead_unit_and_dropped_detections_cost_little(flight_ccd):
    sc, cfg, tr = flight_ccd
    ref = ate(tr, sc.truth_at, 3.0).pos_rmse_m
    dead = EkfEstimator(cfg).run(faults.kill_unit(sc.records, 2))
    dropped = EkfEstimator(cfg).run(faults.drop_optical(sc.records, 0.3, np.random.default_rng(2)))
    assert ate(dead, sc.truth_at, 3.0).pos_rmse_m < 2.0 * ref
    assert ate(dropped, sc.truth_at, 3.0).pos_rmse_m < 2.0 * ref


def test_outliers_are_rejected_by_the_gate(flight_ccd):
    sc, cfg, tr = flight_ccd
    recs, bad = faults.outliers(sc.records, 0.05, np.random.default_rng(3), sc.layout.ids)
    ekf = EkfEstimator(cfg)
    out = ekf.run(recs)
    n_bad_readings = sum(int(recs[i].valid.sum()) for i in bad)
    assert ekf.counters.gate_rejects >= 0.7 * n_bad_readings
    assert ekf.counters.resets == 0
    ref = ate(tr, sc.truth_at, 3.0).pos_rmse_m
    assert ate(out, sc.truth_at, 3.0).pos_rmse_m < 2.0 * ref


def test_one_bad_unit_in_a_detection_is_rejected_alone(flight_ccd):
    """Per-unit gating inside the stacked update: a 50-sigma error on one unit's reading
    rejects that unit only; the detection's other readings are fused."""
    sc, cfg, _ = flight_ccd
    recs = list(sc.records)
    k = next(
        i
        for i, r in enumerate(recs)
        if isinstance(r, CcdDetection) and r.t_s > 3.0 and r.valid.all()
    )
    d = recs[k]
    readings = d.readings_m.copy()
    readings[1] += 50 * d.sigma_m
    recs[k] = CcdDetection(d.t_s, d.anchor_id, readings, d.sigma_m)
    ekf = EkfEstimator(cfg)
    out = ekf.run(recs[: k + 1])
    assert out.accepted[-1].tolist() == [True, False, True, True]
    st = ekf.status[("ccd", d.anchor_id)]
    assert st.last_test_ratio < 1.0 and st.rejected >= 1


@pytest.mark.long  # ~3 s of CPU: make test-long (make test stays in 4 min)
def test_half_second_imu_gap_is_bridged_and_the_error_recovers():
    # walking pace: the zero-order hold across the gap plus gap noise keeps the filter
    sc = simulate(preset("walk", "ccd", 6.0), seed=8)
    cfg = FusionConfig.from_scenario(sc)
    ekf = EkfEstimator(cfg)
    tr = ekf.run(faults.imu_gap(sc.records, 4.0, 0.5))
    assert ekf.counters.imu_gaps == 1 and ekf.counters.resets == 0
    during = ate(tr, sc.truth_at, 4.0)
    assert during.pos_max_m < 0.05 and during.nees_mean < 15  # consistent while blind
    assert ate(tr, sc.truth_at, 5.0).pos_rmse_m < 0.5e-3


@pytest.mark.long  # 5-7 s a case: make test-long
@pytest.mark.parametrize("sensor", ["ccd", "psd"])
def test_half_second_imu_gap_in_a_200_deg_s_flight(sensor):
    """The hold across the gap decouples the biases (no bias explains the hold's error) and
    the updates iterate while the prior is wide: the CCD filter rides through the gap; the
    PSD's bearings cannot hold attitude for 0.5 s at 200 deg/s, the filter diverges and
    restarts from a short in-motion snapshot."""
    sc = simulate(preset("flight", sensor, 10.0), seed=8)
    ekf = EkfEstimator(FusionConfig.from_scenario(sc))
    tr = ekf.run(faults.imu_gap(sc.records, 5.0, 0.5))
    assert ekf.counters.imu_gaps == 1
    before = ate(tr, sc.truth_at, 3.0)
    after = ate(tr, sc.truth_at, 7.0)
    if sensor == "ccd":
        assert ekf.counters.resets == 0
        assert ate(tr, sc.truth_at, 5.0).pos_max_m < 0.05  # during the gap
        assert after.pos_rmse_m < 0.5e-3
        # the batch models the gap as the EKF does (hold + gap noise): no 0.1 m excursion
        gap = ate(
            BatchEstimator(ekf.config).run(faults.imu_gap(sc.records, 5.0, 0.5)), sc.truth_at, 4.0
        )
        assert gap.pos_max_m < 0.02  # (its NEES is high: the gap noise is tuned on the walk)
    else:
        assert ekf.counters.resets <= 2
        assert after.pos_rmse_m < 5e-3
    assert before.n > after.n > 0


@pytest.mark.long  # 5-7 s a case: make test-long
@pytest.mark.parametrize("t_gap", [1.5, 2.13, 3.6, 5.49])
def test_a_blackout_of_every_record_restarts_from_a_snapshot_and_recovers(t_gap):
    """1.5 s with neither IMU nor optical records (a crashed publisher): the prior grows to
    metres, no linearised update can be trusted, the filter starts again (these times
    failed before the lost_sigma_m check: 0.1 to 1.9 m off for good)."""
    sc = simulate(preset("hover", "ccd", 9.0), seed=1)
    ekf = EkfEstimator(FusionConfig.from_scenario(sc))
    tr = ekf.run([r for r in sc.records if r.t_s < t_gap or r.t_s >= t_gap + 1.5])
    assert ekf.counters.resets >= 1
    assert ate(tr, sc.truth_at, t_gap + 2.5).pos_rmse_m < 1e-3


def test_batch_is_better_than_the_ekf_and_near_the_cramer_rao_bound(hover_ccd):
    sc, cfg, tr = hover_ccd
    b = BatchEstimator(cfg)
    tb = b.run(sc.records)
    assert b.error_final < b.error_initial
    # the joint 15x15 marginal is laid out [pose, velocity, bias] as requested
    import gtsam
    from gtsam.symbol_shorthand import B, V, X

    m = gtsam.Marginals(b.graph, b.result)
    for key, sl in ((X(7), slice(0, 6)), (V(7), slice(6, 9)), (B(7), slice(9, 15))):
        ref = m.marginalCovariance(key)
        assert np.allclose(tb.cov[7][sl, sl], ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
    crb = cramer_rao(cfg, sc.records, tr.t_s, sc.truth_at, tr.cov[0])
    bp, _ = bound_rms(crb, 1.0)
    eb, ee = ate(tb, sc.truth_at, 1.0), ate(tr, sc.truth_at, 1.0)
    assert eb.pos_rmse_m < ee.pos_rmse_m
    assert 0.6 < eb.pos_rmse_m / bp < 1.5  # one 4 s run; the benchmark has the MC figure
    assert 3.0 < eb.nees_mean < 10.0
    # the EKF sits at the filtering bound, which lies above the smoothing bound: the
    # filter/smoother gap, not the filter, is why the EKF is ~2x the batch CRB
    fp, _ = bound_rms(filtering_bound(preset("hover", "ccd", 4.0), 5, cfg), 1.0)
    assert 0.7 < ee.pos_rmse_m / fp < 1.4
    assert fp > 1.4 * bp


def test_fixed_lag_smoother_beats_the_ekf_and_covers_every_state(hover_ccd):
    sc, cfg, tr = hover_ccd
    fl = FixedLagEstimator(cfg)
    tl = fl.run(sc.records)
    assert len(tl) == len(tr) and fl.resets == 0
    assert ate(tl, sc.truth_at, 1.0).pos_rmse_m < ate(tr, sc.truth_at, 1.0).pos_rmse_m


@pytest.mark.long
def test_fixed_lag_window_in_steps_keeps_every_state_smoothed_over_the_full_lag(flight_ccd):
    """0.1 s steps against marginalising one state per update (lag_step_s = 0): each
    state is still taken just before it leaves, so the two agree to ~1 um - far closer
    than either is to the EKF's estimate (a state taken early would be EKF-like)."""
    sc, cfg, tr = flight_ccd
    stepped = FixedLagEstimator(cfg).run(sc.records)
    per_state = FixedLagEstimator(replace(cfg, lag_step_s=0.0)).run(sc.records)
    assert len(stepped) == len(per_state) == len(tr)
    d = np.linalg.norm(stepped.positions - per_state.positions, axis=1)
    d_ekf = np.linalg.norm(stepped.positions - tr.positions, axis=1)
    assert np.median(d) < 5e-6 and np.median(d) < 0.05 * np.median(d_ekf)


@pytest.mark.long  # ~3 s of CPU: make test-long (make test stays in 4 min)
def test_fixed_lag_starts_its_graph_at_the_first_imu_sample(hover_ccd):
    """Detections before any IMU sample: the EKF starts from them, the graph waits (a state
    then would hang on a zero-length IMU factor: GTSAM's indeterminate system)."""
    sc, cfg, _ = hover_ccd
    recs = [r for r in sc.records if not (isinstance(r, ImuSample) and r.t_s < 0.5)]
    fl = FixedLagEstimator(cfg, record_online=True)
    tl = fl.run(recs)
    assert fl.resets == 0 and fl.ekf.trajectory().t_s[0] < 0.5
    assert fl.online.t_s[0] >= 0.5 and tl.t_s[0] >= 0.5
    assert ate(tl, sc.truth_at, 1.0).pos_rmse_m < 1e-3


def test_fixed_lag_refuses_records_behind_its_reorder_window(hover_ccd):
    sc, cfg, _ = hover_ccd
    fl = FixedLagEstimator(cfg)
    recs = [r for r in sc.records if r.t_s < 1.0]
    for r in recs:
        fl.process(r)
    with pytest.raises(LateRecordError):
        fl.process(next(r for r in recs if isinstance(r, CcdDetection) and r.t_s > 0.5))
    assert fl.late_refused == 1


@pytest.mark.long  # ~5 s of CPU: make test-long (make test stays in 4 min)
def test_baselines_snapshot_is_far_worse_than_fusion_when_moving(flight_ccd):
    sc, cfg, tr = flight_ccd
    snap = sequential_snapshot(cfg, sc.records)
    assert len(snap) > 100
    assert ate(snap, sc.truth_at, 3.0).pos_rmse_m > 10 * ate(tr, sc.truth_at, 3.0).pos_rmse_m
    init = _truth_init(sc, 3.0)
    dr = dead_reckoning(cfg, [r for r in sc.records if r.t_s >= 3.0], init)
    assert ate(dr, sc.truth_at).pos_max_m > 0.01  # drifts


def test_evaluation_of_the_truth_is_zero_and_tum_round_trips(tmp_path, hover_ccd):
    sc, _, tr = hover_ccd
    from lumenpose.fusion.evaluation import truth_trajectory

    tt = truth_trajectory(tr.t_s, sc.truth_at, np.eye(15))
    assert ate(tt, sc.truth_at).pos_rmse_m == 0.0
    assert rpe(tt, sc.truth_at, 0.5) == (0.0, 0.0)
    assert rpe(tr, sc.truth_at, 0.5)[0] > 0
    path = tmp_path / "t.tum"
    tr.to_tum(path)
    t, p, R = read_tum(path)
    assert np.allclose(t, tr.times) and np.allclose(p, tr.positions, atol=1e-9)
    assert np.allclose(R, np.asarray(tr.R), atol=1e-8)
    lo, hi = nees_band(10)
    assert lo < 6 < hi


def test_initial_state_can_be_given_explicitly(hover_ccd):
    sc, cfg, _ = hover_ccd
    init = _truth_init(sc, 0.5)
    assert isinstance(init, InitialState)
    tr = EkfEstimator(cfg, init).run([r for r in sc.records if r.t_s >= 0.5])
    assert tr.t_s[0] == 0.5
    assert ate(tr, sc.truth_at, 1.0).pos_rmse_m < 0.3e-3


@pytest.mark.long  # ~4 s of CPU: make test-long (make test stays in 4 min)
def test_a_state_reported_after_an_imu_gap_is_as_uncertain_as_the_gap_made_it():
    """1.5 s with no record at all in a 2 m/s, 200 deg/s flight (a publisher that crashed
    and came back): the held sample takes the state metres off. The states reported at the
    first IMU samples after it, before any optical record (the node publishes one per
    sample), carry the gap model's noise, so their NEES stays plausible and the node
    withholds them as lost; they were 7 mm confident, 5 m off."""
    sc = simulate(preset("flight", "ccd", 8.0), 1)
    ekf = EkfEstimator(FusionConfig.from_scenario(sc))
    after = []
    for r in (r for r in sc.records if r.t_s <= 5.0 or r.t_s >= 6.5):
        ekf.process(r)
        if r.t_s >= 6.5:
            if not isinstance(r, ImuSample):
                break
            after.append(ekf.state_now())  # (process_batch's states: the compiled path)
    batch = EkfEstimator(FusionConfig.from_scenario(sc))
    batch.run([r for r in sc.records if r.t_s <= 5.0])
    imu = [
        r for r in sc.records if isinstance(r, ImuSample) and 6.5 <= r.t_s < after[-1].t_s + 1e-9
    ]
    t, g, a = (np.array([getattr(s, f) for s in imu]) for f in ("t_s", "gyro_rad_s", "accel_m_s2"))
    fast = batch.process_batch(t, g, a, states=True).states
    assert after and len(fast) == len(after)
    for st in (*after, *fast):
        e = st.p_m - sc.truth_at(st.t_s)[1]
        P = st.pose_cov[3:6, 3:6]
        assert np.sqrt(np.trace(P)) > 1.0 and np.linalg.norm(e) > 1.0  # metres, both
        assert e @ np.linalg.solve(P, e) < 16.3  # chi2(3) at 99.9 %
