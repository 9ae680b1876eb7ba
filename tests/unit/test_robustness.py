"""The estimators outside the matched regime: noise scale, IMU errors, robust smoothers."""

from collections import deque
from dataclasses import replace

import numpy as np
import pytest

from lumenpose.fusion.adaptive import NoiseScale, NoiseSplit
from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.fusion.evaluation import ate
from lumenpose.fusion.graph import BatchEstimator
from lumenpose.fusion.numerical import numerical_jacobian
from lumenpose.sensors import faults
from lumenpose.sensors.errors import InputError
from lumenpose.sensors.frames import so3_exp, so3_log
from lumenpose.sensors.imu import INSTANTANEOUS, ImuErrors
from lumenpose.sensors.layouts import ceiling_grid
from lumenpose.sensors.records import ImuSample
from lumenpose.sensors.scenario import CcdSchedule, preset, simulate

T0, T1 = 4.0, 6.9


def _closed_loop(alpha, beta, dof=1, outliers=0.0, n_looks=200, seed=0):
    """Blocks whose prediction covariance ``a`` and reading covariance ``b`` are
    understated ``alpha`` and ``beta`` times, fed to a NoiseSplit as a filter would: its
    ``A = q a`` (the process-noise scale inflating the prediction), ``B = lambda b``;
    returns the split and the reading scale."""
    rng = np.random.default_rng(seed)
    split, scales = NoiseSplit(), {"ccd": NoiseScale(dof)}
    for _ in range(n_looks):
        n = 25
        a = rng.uniform(0.2, 4.0, n)  # the prediction's share of S from ~0.2 to ~0.8
        y = rng.normal(size=(n, dof)) * np.sqrt(alpha * a + beta)[:, None]
        y[rng.random(n) < outliers] *= 1e3
        AB = np.zeros((n, 6))  # [H P H^T, lambda R] packed, as gated_update gives them
        AB[:, 0] = split.q * a
        AB[:, 3] = scales["ccd"].value
        if dof == 2:
            AB[:, 2], AB[:, 5] = AB[:, 0], AB[:, 3]
        split.observe(y.ravel(), AB, dof, ["ccd"] * n, np.ones(n, bool), scales)
    return split, scales["ccd"].value


@pytest.mark.parametrize("dof", [1, 2])
def test_the_noise_split_tells_the_imus_noise_from_the_readings(dof):
    """Matched: neither scale moves, nor with 5 % gross outliers (the Student-t weights);
    the prediction understated 9x: the process-noise scale finds it and the readings keep
    theirs; the readings 30x noisier than stated (900 in variance): their scale finds it
    and the IMU keeps its own; both at once: each finds its own. (Here the prediction's
    share does not grow with the readings' scale, as a filter's does: both at once only
    while neither dwarfs the other.)"""
    for outliers in (0.0, 0.05):
        split, lam = _closed_loop(1.0, 1.0, dof, outliers)
        assert split.q == 1.0 and lam == 1.0, (outliers, split.q, lam)
    split, lam = _closed_loop(9.0, 1.0, dof)
    assert 9 / 1.6 < split.q < 9 * 1.6 and lam < 1.4
    split, lam = _closed_loop(1.0, 900.0, dof)
    assert split.q < 1.4 and 900 / 1.6 < lam < 900 * 1.6
    split, lam = _closed_loop(9.0, 16.0, dof)
    assert 9 / 2 < split.q < 9 * 2 and 16 / 2 < lam < 16 * 2


def test_a_window_that_cannot_tell_the_two_apart_moves_neither_alone():
    """Every block with the same share of prediction and reading: the split is not
    identified, and its standard errors keep either scale from taking the blame alone."""
    rng = np.random.default_rng(1)
    split, scales = NoiseSplit(), {"ccd": NoiseScale(1)}
    for _ in range(100):
        n = 25
        y = rng.normal(size=n) * np.sqrt(2.0)  # matched: a = b = 1, S = 2
        AB = np.zeros((n, 6))
        AB[:, 0], AB[:, 3] = split.q, scales["ccd"].value
        split.observe(y, AB, 1, ["ccd"] * n, np.ones(n, bool), scales)
    assert split.q == 1.0 and scales["ccd"].value == 1.0


@pytest.mark.long  # three 12 s flights through the EKF, ~10 s: make test-long
def test_the_ekf_blames_the_imu_or_the_readings_whichever_is_noisier():
    """The IMU 5x noisier than its datasheet (25x in variance): the process-noise scale
    takes it (> 8) and the readings keep the start-up's scale (~1.6), the track stays near the
    matched one and consistent (the reading scale alone: ~440, 2.5 mm, NEES 60); the
    readings 10x noisier than stated: their scale takes it (> 50), the IMU keeps its
    own; both at once: each its own."""

    def run(**imu):
        kw = {"imu_rate_hz": 200.0, "imu_semantics": INSTANTANEOUS}
        if "noise" in imu:
            kw["imu_errors"] = ImuErrors(noise_factor=imu["noise"])
        kw["ccd"] = CcdSchedule(true_sigma_factor=imu.get("sigma", 1.0))
        sc = simulate(preset("flight", "ccd", 12.0, **kw), seed=1)
        ekf = EkfEstimator(FusionConfig.from_scenario(sc))
        acc = ate(ekf.run(sc.records), sc.truth_at, 4.0, 11.9)
        assert ekf.counters.resets == 0 and acc.nees_mean < 9.0
        return ekf.process_noise_scale, ekf.noise_scales["ccd"], acc.pos_rmse_m

    q, lam, imu_rmse = run(noise=5.0)
    assert q > 8.0 and lam < 2.0 and imu_rmse < 1e-3, (q, lam, imu_rmse)
    q, lam, _ = run(sigma=10.0)
    assert q < 1.4 and lam > 50.0, (q, lam)
    q, lam, _ = run(noise=5.0, sigma=10.0)
    assert q > 5.0 and lam > 50.0, (q, lam)


@pytest.fixture(scope="module")
def grid_flight_sigma_x30():
    grid = ceiling_grid(0.5, 7.0, 4.0, (-1.0, -1.0))
    cfg = preset(
        "flight", "ccd", 7.0, imu_rate_hz=200.0, imu_semantics=INSTANTANEOUS, layout=grid,
        ccd=CcdSchedule(slot_s=1e-3, true_sigma_factor=30.0),
    )  # fmt: skip
    return simulate(cfg, seed=1)


@pytest.mark.long  # suite time: 8 s and its own flight; adaptive noise stays in make test
def test_a_stated_sigma_30x_too_small_costs_accuracy_not_divergence(grid_flight_sigma_x30):
    """Readings 30x noisier than stated on a 0.5 m ceiling grid, 200 Hz IMU: with its
    noise scale the EKF keeps the track and stays consistent; with the scale fixed at the
    stated sigma it rejects the readings, coasts and restarts."""
    sc = grid_flight_sigma_x30
    cfg = FusionConfig.from_scenario(sc)
    ekf = EkfEstimator(cfg)
    acc = ate(ekf.run(sc.records), sc.truth_at, T0, T1)
    assert ekf.counters.resets == 0 and acc.pos_rmse_m < 3e-3
    assert acc.nees_mean < 12.0  # within 2x the pose's 6 dof
    assert 300 < ekf.noise_scales["ccd"] < 3000  # ~ 30^2
    fixed = EkfEstimator(replace(cfg, adapt_noise=False))
    for r in sc.records:  # until its first restart: what follows is more of the same
        fixed.process(r)
        if fixed.counters.resets:
            break
    else:
        bad = ate(fixed.trajectory(), sc.truth_at, T0, T1)
        assert bad.pos_rmse_m > 10 * acc.pos_rmse_m


@pytest.mark.long  # ~3 s of CPU: make test-long (make test stays in 4 min)
def test_a_stated_imu_scale_error_keeps_the_filter_consistent():
    """A datasheet's 0.3 % gyro/accelerometer scale error on a 200 deg/s flight: stated
    (``gyro_scale_sigma``), the EKF is sub-millimetre and consistent; unstated, the
    process-noise scale takes it up (q > 4; before it, the EKF was 4x off at a NEES of 30)
    and the track stays within 1.5x of the stated one, consistent."""
    errors = ImuErrors(scale_factor=3e-3)
    sc = simulate(preset("flight", "ccd", 7.0, imu_rate_hz=200.0, imu_errors=errors), seed=1)
    ekf = EkfEstimator(FusionConfig.from_scenario(sc))
    unstated = ate(ekf.run(sc.records), sc.truth_at, T0, T1)
    cfg = FusionConfig.from_scenario(sc, gyro_scale_sigma=3e-3, accel_scale_sigma=3e-3)
    stated = ate(EkfEstimator(cfg).run(sc.records), sc.truth_at, T0, T1)
    assert stated.pos_rmse_m < 0.6e-3 and stated.nees_mean < 9.0
    assert ekf.process_noise_scale > 4.0 and ekf.noise_scales["ccd"] < 1.4
    assert unstated.pos_rmse_m < 1.5 * stated.pos_rmse_m and unstated.nees_mean < 9.0


@pytest.mark.long
def test_the_batch_rejects_outliers_on_its_own():
    """5 % gross outliers and no gate before the graph: the Cauchy kernel against the
    graph's own estimate leaves the batch at its clean accuracy (Huber: ~14 mm)."""
    sc = simulate(preset("flight", "ccd", 7.0), seed=2)
    cfg = FusionConfig.from_scenario(sc)
    recs, _ = faults.outliers(sc.records, 0.05, np.random.default_rng(2), sc.layout.ids)
    clean = ate(BatchEstimator(cfg, covariances=False).run(sc.records), sc.truth_at, T0, T1)
    dirty = ate(BatchEstimator(cfg, covariances=False).run(recs), sc.truth_at, T0, T1)
    assert dirty.pos_rmse_m < 1.3 * clean.pos_rmse_m < 0.15e-3


@pytest.fixture(scope="module")
def flight_clock_5ms():
    """The 200 Hz instantaneous-IMU flight with optical stamps 5 ms late."""
    cfg = preset(
        "flight", "ccd", 7.0, imu_rate_hz=200.0, imu_semantics=INSTANTANEOUS,
        clock_offset_s=5e-3,
    )  # fmt: skip
    return simulate(cfg, seed=1)


@pytest.mark.long  # ~5 s of CPU: make test-long (make test stays in 4 min)
def test_the_time_offset_state_finds_a_5_ms_offset(flight_clock_5ms):
    """Readings stamped 5 ms after they were taken on a 2 m/s, 200 deg/s flight: the
    time-offset state finds td = -5 ms to 0.1 ms and the track is as good as without the
    offset (0.15 mm), consistent; without it the EKF is off by centimetres. The batch,
    on the EKF's td, is at its matched accuracy (0.08 mm)."""
    sc = flight_clock_5ms
    cfg = FusionConfig.from_scenario(sc).with_sensor("ccd", estimate_time_offset=True)
    ekf = EkfEstimator(cfg)
    acc = ate(ekf.run(sc.records), sc.truth_at, T0, T1)
    td, sigma = ekf.time_offset_s
    assert abs(td + 5e-3) < 1e-4 and 5e-6 < sigma < 1e-4
    assert abs(td + 5e-3) < 5 * sigma
    assert ekf.counters.resets == 0 and acc.pos_rmse_m < 0.3e-3 and acc.nees_mean < 9.0
    plain = ate(EkfEstimator(FusionConfig.from_scenario(sc)).run(sc.records), sc.truth_at, T0, T1)
    assert plain.pos_rmse_m > 10e-3
    batch = ate(BatchEstimator(cfg, covariances=False).run(sc.records), sc.truth_at, T0, T1)
    assert batch.pos_rmse_m < 0.15e-3  # its states at the readings' instants, by the EKF's td


def test_the_time_offset_jacobian_is_the_numerical_derivative(flight_clock_5ms):
    """``_reading_pose``'s ``J``: the reading pose's tangent against the error state
    ``[dtheta, dp, dv, dtd]``, by central differences on a mid-flight state."""
    sc = flight_clock_5ms
    ekf = EkfEstimator(FusionConfig.from_scenario(sc).with_sensor("ccd", estimate_time_offset=True))
    for r in sc.records:
        ekf.process(r)
        if r.t_s > 3.0 and ekf._waiting == deque() and not isinstance(r, ImuSample):
            break
    x, td = ekf.x, -4e-3
    R1, p1, J = ekf._reading_pose(x.R, x.p, x.v, td, 10)

    def tangent(d):
        Rd, pd, _ = ekf._reading_pose(x.R @ so3_exp(d[0:3]), x.p + x.R @ d[3:6], x.v + d[6:9],
                                      td + d[9], 10)  # fmt: skip
        return np.r_[so3_log(R1.T @ Rd), R1.T @ (pd - p1)]

    Jn = numerical_jacobian(tangent, np.zeros(10), 1e-7)
    assert J.shape == (6, 10)
    assert np.allclose(J, Jn, atol=1e-8 * np.abs(Jn).max())


@pytest.mark.long
def test_the_anchor_states_learn_a_2_mm_survey_error():
    """Every anchor 2 mm (per coordinate, the stated sigma) off its surveyed position: the
    EKF that widens ``R`` by the survey error takes a constant bias per anchor as white
    noise (over 1 mm, NEES over 12); with the anchor states it learns them (under 0.6 mm,
    NEES within its 95 % range), the anchors to under half their survey error, each
    within its covariance."""
    cfg = preset(
        "flight", "ccd", 10.0, imu_rate_hz=200.0, imu_semantics=INSTANTANEOUS,
        anchor_error_m=2e-3,
    )  # fmt: skip
    sc = simulate(cfg, seed=1)
    widened = FusionConfig.from_scenario(sc, anchor_sigma_m=2e-3)
    plain = ate(EkfEstimator(widened).run(sc.records), sc.truth_at, 4.0, 9.9)
    assert plain.pos_rmse_m > 1e-3 and plain.nees_mean > 12.0
    ekf = EkfEstimator(replace(widened, estimate_anchors=True))
    acc = ate(ekf.run(sc.records), sc.truth_at, 4.0, 9.9)
    assert ekf.counters.resets == 0
    assert acc.pos_rmse_m < 0.6e-3 and 3.0 < acc.nees_mean < 9.0
    surveyed, true = sc.layout.positions_by_id(), sc.true_layout.positions_by_id()
    seen = [a for a, (x, _) in ekf.anchors.items() if np.any(x != surveyed[a])]
    assert len(seen) >= 20
    err = np.array([np.linalg.norm(ekf.anchors[a][0] - true[a]) for a in seen])
    was = np.array([np.linalg.norm(surveyed[a] - true[a]) for a in seen])
    assert err.mean() < 0.5 * was.mean()
    nees = [(ekf.anchors[a][0] - true[a]) @ np.linalg.solve(ekf.anchors[a][1],
            ekf.anchors[a][0] - true[a]) for a in seen]  # fmt: skip
    assert np.mean(nees) < 3.0 * 1.5


@pytest.mark.long
def test_a_noise_scale_per_anchor_finds_the_noisy_ones():
    """Four of the 36 anchors read with 10x the stated sigma (100x the variance): one
    scale for the sensor follows the median anchor, so the four are over-weighted and the
    gate throws out their readings (261 rejects); a scale per anchor finds them (a longer
    window: each anchor has a share of it) and the others near 1, and the track is better
    and consistent (84 rejects)."""
    noisy = ((1, 10.0), (10, 10.0), (19, 10.0), (28, 10.0))
    cfg = preset(
        "flight", "ccd", 12.0, imu_rate_hz=200.0, imu_semantics=INSTANTANEOUS,
        ccd=CcdSchedule(noisy_anchors=noisy),
    )  # fmt: skip
    sc = simulate(cfg, seed=1)
    one = EkfEstimator(FusionConfig.from_scenario(sc))
    acc_one = ate(one.run(sc.records), sc.truth_at, 4.0, 11.9)
    per = EkfEstimator(FusionConfig.from_scenario(sc, noise_scale_per_anchor=True))
    acc = ate(per.run(sc.records), sc.truth_at, 4.0, 11.9)
    assert per.counters.resets == 0
    assert acc.pos_rmse_m < 0.85 * acc_one.pos_rmse_m and acc.nees_mean < 6.0
    assert per.counters.gate_rejects < 0.4 * one.counters.gate_rejects
    scales = per.anchor_noise_scales
    bad = [scales[("ccd", a)] for a, _ in noisy]
    others = np.median([v for (_, a), v in scales.items() if a not in dict(noisy)])
    # three found (~80-95 of 100); the fourth, 23 blocks in the window, keeps the start-up's
    # seed (9): too few to move it by three standard errors
    assert sorted(bad)[1] > 20.0 and min(bad) > 5.0 * others


def test_anchor_states_need_a_survey_sigma():
    sc = simulate(preset("hover", "ccd", 0.2), seed=1)
    with pytest.raises(InputError, match="anchor_sigma_m > 0"):
        FusionConfig.from_scenario(sc, estimate_anchors=True)
    with pytest.raises(InputError, match="anchor_sigma_m > 0"):
        FusionConfig.from_scenario(sc, estimate_anchors=True, anchor_sigma_m=float("nan"))
    lh = simulate(preset("hover", "lighthouse", 0.2), seed=1)
    with pytest.raises(InputError, match="no CCD or PSD sensor"):
        FusionConfig.from_scenario(lh, estimate_anchors=True, anchor_sigma_m=1e-3)
